"""Benchmark: the warp cut scan on a GPU against its memory floor, the numpy path and HDBSCAN.

    python -m classmap.bench.gpu_cutscan --sweep --pcd-n 0 --out /tmp/cutscan.md   # the table, config sweep
    python -m classmap.bench.gpu_cutscan --sizes 1M --dims 4                         # a quick look

The table is printed as it is measured and, with ``--out``, written there after
every line (bench/RESULTS_gpu.md is kept by hand: copy the rows in).

For n ∈ {1M, 4M, 16M} and d ∈ {4, 16, 64} (one collection, points already on
the device, all d eigen-axes scanned):

* scan: wall time of ``warp_cut_scan`` (min over repeats, after a warm-up that
  compiles the kernels);
* floor per axis: one radix sort of n (float64 key, int32 value) pairs, the sort
  the exact float64 order needs, plus two passes over the n×d points at the
  device-to-device copy bandwidth measured in the same run (= one copy of the
  n×d array, which reads and writes it once each). Every axis needs its own
  order, so the floor of a full scan is d times that; the table also shows the
  literal "one sort + two passes" for comparison. The floor keeps the float64
  sort of the issue's definition although the scan now sorts float32 keys and
  repairs the tied runs exactly (``warp_cutscan.KEYS``);
* with ``--sweep``, every config of ``--configs`` (axes per thread, register
  cap, thread target, keys) is timed per shape, checked against the default
  config's cuts, and the fastest is reported next to the default.

Then, on the same machine and in the same run: the numpy reference on 1M points
(same data, and a check that both pick the same cuts), scikit-learn HDBSCAN on
the largest subsample of 16-d blobs it finishes within the time budget, host
batched eigen-decompositions, and the full PCD fit of 1M × 16 blobs if
``PCD(device=...)`` exists.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import inspect
import math
import os
import platform
import subprocess
import sys
import time

import numpy as np


def parse_size(s: str) -> int:
    s = s.strip().upper()
    mult = {"K": 1_000, "M": 1_000_000}.get(s[-1], 1)
    base = s[:-1] if s[-1] in "KM" else s
    # 1M here means 2^20: the sizes are powers of two in spirit (16M × 64 × 8 B = 8 GiB)
    if s[-1] == "M":
        return int(float(base) * (1 << 20))
    return int(float(base) * mult)


def fmt_n(n: int) -> str:
    return f"{n / (1 << 20):g}M" if n >= 1 << 20 else f"{n / 1000:g}k"


def parse_configs(spec: str):
    """'G4,G8 x r0,r128 x t16k,t64k x f32' -> [(group or None, cap or None, threads, keys), ...]."""
    parts = [p.strip().split(",") for p in spec.split("x")]
    if len(parts) != 4:
        raise ValueError(f"--configs needs 4 'x'-separated lists (G, r, t, keys), got {spec!r}")
    gs, rs, ts, ks = parts
    out = []
    for g in gs:
        for r in rs:
            for t in ts:
                for k in ks:
                    g_, r_, t_ = int(g.strip()[1:]), int(r.strip()[1:]), t.strip()[1:]
                    threads = int(t_[:-1]) * 1024 if t_.endswith("k") else int(t_)
                    out.append((g_ or None, r_ or None, threads, k.strip()))
    return out


def timed(fn, sync, repeats: int):
    fn()  # warm-up: kernel compilation, allocator pools
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return min(times), times


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1M,4M,16M")
    ap.add_argument("--dims", default="4,16,64")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--numpy-n", default="1M", help="points for the numpy comparison ('0' to skip)")
    ap.add_argument("--numpy-dims", default="4,16")
    ap.add_argument("--hdbscan-budget", type=float, default=60.0, help="seconds; 0 skips HDBSCAN")
    ap.add_argument("--pcd-n", default="0.1M,1M", help="points for the PCD fits, comma-separated ('0' skips)")
    ap.add_argument("--pcd-timeout", type=float, default=120.0, help="seconds allowed per PCD fit")
    ap.add_argument("--device", default="cuda", choices=("cuda", "cpu"),
                    help="cpu: warp's CPU device, only to smoke-test this script with small sizes")
    ap.add_argument("--sweep", action="store_true",
                    help="per (n, d), also try every config of --configs and report the fastest")
    ap.add_argument("--configs", default="G4,G8 x r0,r128 x t16k,t64k,t256k x f32",
                    help="the sweep's grid: axes per thread (G0 = the module's rule), register cap (r0 = none), "
                         "thread target, keys (f32, f64), as 'x'-separated comma lists")
    ap.add_argument("--out", default=None, help="also write the table to this file (rewritten after every line)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="set a warp_cutscan module knob before measuring (e.g. SCRATCH_BYTES=0); repeatable")
    ap.add_argument("--mempool-hold", type=float, default=None, metavar="FRACTION",
                    help="set the device's mempool release threshold (fraction of memory) before measuring: "
                         "freed memory then stays mapped across synchronisations")
    ap.add_argument("--kernel-times", default="", metavar="N:D,...",
                    help="per shape (e.g. 1M:4,4M:4), the GPU time of each kernel of one scan (warp's CUDA "
                         "activity timing) next to the scan's wall time, for each thread target of --kt-threads")
    ap.add_argument("--kt-threads", default="16k,64k", help="thread targets for --kernel-times")
    ap.add_argument("--skip-table", action="store_true", help="only the fixed cost and --kernel-times")
    args = ap.parse_args(argv)

    from classmap.core import warp_cutscan as wcs
    from classmap.core.backend import import_warp, resolve_device
    from classmap.core.cutscan import cut_scan

    wp = import_warp()
    try:
        device = resolve_device(args.device)
    except ValueError as exc:
        print(f"{exc}: this benchmark measures a GPU (use --device cpu for a smoke test)", file=sys.stderr)
        return 2
    dev = wp.get_device("cuda:0" if device == "cuda" else "cpu")
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    for item in args.set:
        name, _, value = item.partition("=")
        old_value = getattr(wcs, name)
        setattr(wcs, name, type(old_value)(float(value)) if isinstance(old_value, (int, float)) else value)
    if args.mempool_hold is not None and dev.is_cuda:
        from classmap.core import backend

        backend.hold_cuda_memory(dev, args.mempool_hold)  # the library leaves it so (0: CUDA's default)
    card = dev.name
    mem = f"{dev.total_memory / 2**30:.0f} GiB" if dev.is_cuda else "host memory"
    lines = [f"# GPU cut scan benchmark\n",
             f"card: {card} ({mem}), warp {wp.__version__}, "
             f"numpy {np.__version__}, host {platform.processor() or platform.machine()} × {os.cpu_count()} cores; "
             f"date {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC\n",
             f"command: `python -m classmap.bench.gpu_cutscan {' '.join(argv if argv is not None else sys.argv[1:])}`\n",
             f"module: {wcs.__file__}\n"]

    def out(s=""):
        print(s, flush=True)
        lines.append(s)
        if args.out is None:
            return
        try:  # rewritten after every line: a run cut off by a time limit keeps what it measured
            with open(args.out, "w") as fh:
                fh.write("\n".join(lines) + "\n")
        except OSError:
            pass

    blobs = make_blob_kernel(wp)

    def device_points(n, d, seed=1):
        Y = wp.empty((n, d), dtype=wp.float64, device=dev)
        centres = wp.array(np.random.default_rng(seed).normal(scale=40.0, size=(4, d)), dtype=wp.float64, device=dev)
        wp.launch(blobs, dim=(n, d), inputs=[Y, centres, seed, d], device=dev)
        return Y

    def sort_time(n, key_dtype):
        keys_src = wp.array(np.random.default_rng(2).normal(size=2 * n).astype(
            np.float64 if key_dtype == wp.float64 else np.float32), dtype=key_dtype, device=dev)
        keys = wp.empty_like(keys_src)
        vals = wp.zeros(2 * n, dtype=wp.int32, device=dev)
        t_copy, _ = timed(lambda: wp.copy(keys, keys_src), sync, args.repeats)
        t_both, _ = timed(lambda: (wp.copy(keys, keys_src), wp.utils.radix_sort_pairs(keys, vals, n)), sync,
                          args.repeats)
        return max(t_both - t_copy, 0.0)

    sizes = [parse_size(s) for s in args.sizes.split(",") if s]
    dims = [int(s) for s in args.dims.split(",") if s]

    configs = parse_configs(args.configs) if args.sweep else [None]
    defaults = (wcs.GROUP_OVERRIDE, wcs.CUDA_MAX_REGISTERS, wcs.CUDA_THREADS, wcs.KEYS)

    def use(cfg):
        """Set the module's knobs to one config (None: the defaults it was imported with)."""
        g, cap, threads, keys = defaults if cfg is None else cfg
        wcs.GROUP_OVERRIDE, wcs.CUDA_MAX_REGISTERS, wcs.CUDA_THREADS, wcs.KEYS = g, cap, threads, keys

    def cfg_name(cfg):
        if cfg is None:
            return "default"
        g, cap, threads, keys = cfg
        return f"G{g or 'auto'}/r{cap or '-'}/t{threads // 1024}k/{keys}"

    if args.sweep:
        out("configs tried per shape (G: axes per thread, r: register cap, t: thread target, keys): "
            + ", ".join(cfg_name(c) for c in configs) + "; the table gives the fastest and the module default\n")

    # fixed cost: a scan with almost no work (host-side launches, allocations, transfers)
    Ys = device_points(1024, 4)
    ws = wp.full(1024, 1.0, dtype=wp.float64, device=dev)
    use(None)
    t_small, _ = timed(lambda: wcs.warp_cut_scan(Ys, ws, [0, 1024], 1024.0, 16.0, device=device), sync, 5)
    out(f"fixed cost: one scan of 1k x 4 points (default config) takes {t_small * 1e3:.3f} ms\n")
    del Ys, ws

    if args.kernel_times:
        out("## GPU time per kernel of one scan (warp's CUDA activity timing; cub's sort kernels are not "
            "recorded: they are in 'wall - recorded')\n")
        for shape in args.kernel_times.split(","):
            n_s, d_s = shape.split(":")
            n, d = parse_size(n_s), int(d_s)
            Y = device_points(n, d)
            w = wp.full(n, 1.0, dtype=wp.float64, device=dev)
            for t_s in args.kt_threads.split(","):
                threads = int(t_s[:-1]) * 1024 if t_s.endswith("k") else int(t_s)
                use((wcs.GROUP_OVERRIDE, wcs.CUDA_MAX_REGISTERS, threads, wcs.KEYS))
                scan = lambda: wcs.warp_cut_scan(Y, w, [0, n], float(n), 16.0, device=device)  # noqa: E731
                t_wall, _ = timed(scan, sync, args.repeats)
                wp.timing_begin(cuda_filter=wp.TIMING_ALL)
                scan()
                results = wp.timing_end()
                per = {}
                for r in results:
                    per[r.name] = per.get(r.name, (0, 0.0))
                    per[r.name] = (per[r.name][0] + 1, per[r.name][1] + r.elapsed)
                rec = sum(v[1] for v in per.values())
                out(f"{fmt_n(n)} x {d}, t{t_s}: wall {t_wall * 1e3:.3f} ms (min of {args.repeats}), recorded GPU "
                    f"{rec:.3f} ms in {sum(v[0] for v in per.values())} activities: " + "; ".join(
                        f"{k} {v[1]:.3f}" + (f" ({v[0]}x)" if v[0] > 1 else "")
                        for k, v in sorted(per.items(), key=lambda kv: -kv[1][1])))
            use(None)
            del Y, w
        out()
    if args.skip_table:
        sizes = []

    out("## One full cut scan of one collection (all d eigen-axes), points on the device\n")
    out("| n | d | scan (ms) | config | default config (ms) | per axis (ms) | sort f64 (ms) | sort f32 (ms) "
        "| copy n×d (ms, GB/s) | floor d×(sort+2 passes) (ms) | scan/floor | literal floor: 1 sort + 2 passes (ms) "
        "| scan/literal |")
    out("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    scan_ms = {}
    stage_rows = []
    sweep_rows = []
    for n in sizes:
        t_sort64 = sort_time(n, wp.float64)
        t_sort32 = sort_time(n, wp.float32)
        for d in dims:
            groups = -(-d // 4)
            rows = max(1, min(d, wcs.ROWS_PER_BATCH // n)) * n
            need = 2 * n * d * 8 + rows * (16 + 8 + 4 + 4 + 8 + 8 + 8 * (groups + 1) + 8) + (256 << 20)
            if dev.is_cuda and need > 0.9 * dev.free_memory:
                out(f"| {fmt_n(n)} | {d} | skipped: needs ~{need / 2**30:.1f} GiB, "
                    f"{dev.free_memory / 2**30:.1f} GiB free | | | | | | | | | | |")
                continue
            Y = device_points(n, d)
            w = wp.full(n, 1.0, dtype=wp.float64, device=dev)
            dst = wp.empty_like(Y)
            t_copy, _ = timed(lambda: wp.copy(dst, Y), sync, args.repeats)
            del dst
            bw = 2 * n * d * 8 / t_copy
            scan = lambda: wcs.warp_cut_scan(Y, w, [0, n], float(n), 16.0, device=device)  # noqa: E731
            use(None)
            t_default, _ = timed(scan, sync, args.repeats)
            reference = scan()
            best_t, best_cfg = t_default, None
            for cfg in configs:
                if cfg is None:
                    continue
                use(cfg)
                t, _ = timed(scan, sync, max(1, args.repeats - 1))
                got = scan()
                same = bool(np.array_equal(got.threshold, reference.threshold)
                            and np.allclose(got.cost, reference.cost, rtol=1e-9, atol=0))
                sweep_rows.append((n, d, cfg_name(cfg), t, same))
                print(f"sweep n={fmt_n(n)} d={d} {cfg_name(cfg)}: {t * 1e3:.2f} ms, same cuts as default: {same}",
                      flush=True)
                if t < best_t:
                    best_t, best_cfg = t, cfg
            t_scan = best_t
            floor_axis = t_sort64 + t_copy  # two passes of n×d·8 bytes at bw = one copy
            floor = d * floor_axis
            scan_ms[(n, d)] = t_scan * 1e3
            out(f"| {fmt_n(n)} | {d} | {t_scan * 1e3:.2f} | {cfg_name(best_cfg)} | {t_default * 1e3:.2f} | "
                f"{t_scan / d * 1e3:.3f} | {t_sort64 * 1e3:.3f} | "
                f"{t_sort32 * 1e3:.3f} | {t_copy * 1e3:.3f} ({bw / 1e9:.0f}) | {floor * 1e3:.2f} | "
                f"{t_scan / floor:.2f} | {floor_axis * 1e3:.3f} | {t_scan / floor_axis:.1f} |")
            use(best_cfg)
            wcs.STAGE_TIMES = {}
            scan()
            st, wcs.STAGE_TIMES = wcs.STAGE_TIMES, None
            stage_rows.append((n, d, cfg_name(best_cfg), st))
            use(None)
            del Y, w
    if stage_rows:
        out("\nWhere the time goes (one scan with the table's config, synchronised after every stage, "
            "so slightly slower in total):\n")
        stages = []
        for *_, st in stage_rows:
            stages += [k for k in st if k not in stages]
        out("| n | d | config | " + " | ".join(stages) + " |")
        out("|---|---|---|" + "---|" * len(stages))
        for n, d, name, st in stage_rows:
            out(f"| {fmt_n(n)} | {d} | {name} | " + " | ".join(f"{st.get(s, 0) * 1e3:.2f}" for s in stages) + " |")
    if sweep_rows:
        out("\nEvery config tried (ms; same cuts and costs to 1e-9 as the default config):\n")
        names = list(dict.fromkeys(r[2] for r in sweep_rows))
        out("| n | d | " + " | ".join(names) + " |")
        out("|---|---|" + "---|" * len(names))
        for n in sizes:
            for d in dims:
                cells = {r[2]: r for r in sweep_rows if r[0] == n and r[1] == d}
                if cells:
                    out(f"| {fmt_n(n)} | {d} | " + " | ".join(
                        f"{cells[k][3] * 1e3:.2f}{'' if cells[k][4] else ' (differs!)'}" if k in cells else ""
                        for k in names) + " |")
    use(None)

    # ---- numpy reference on the same data, same machine
    n_np = parse_size(args.numpy_n)
    if n_np:
        out(f"\n## numpy reference vs warp at n = {fmt_n(n_np)} (one collection, host arrays)\n")
        out("| n | d | numpy (s) | warp, points on device (ms) | warp from numpy incl. copies (ms) "
            "| speedup (device) | speedup (incl. copies) | same cuts | max rel. cost diff |")
        out("|---|---|---|---|---|---|---|---|---|")
        for d in [int(s) for s in args.numpy_dims.split(",") if s]:
            rng = np.random.default_rng(d)
            Yh = rng.normal(scale=40.0, size=(4, d))[rng.integers(0, 4, n_np)] + rng.normal(size=(n_np, d)) * 10.0
            Yh -= Yh.mean(axis=0)
            wh = np.ones(n_np)
            t0 = time.perf_counter()
            ref = cut_scan(Yh, wh, [0, n_np], float(n_np), 16.0)
            t_np = time.perf_counter() - t0
            got = None

            def host_call():
                nonlocal got
                got = wcs.warp_cut_scan(Yh, wh, [0, n_np], float(n_np), 16.0, device=device)

            t_host, _ = timed(host_call, sync, args.repeats)
            Yd = wp.array(Yh, dtype=wp.float64, device=dev)
            wd = wp.array(wh, dtype=wp.float64, device=dev)
            t_dev, _ = timed(lambda: wcs.warp_cut_scan(Yd, wd, [0, n_np], float(n_np), 16.0, device=device), sync,
                             args.repeats)
            same = bool(np.array_equal(ref.threshold, got.threshold))
            rel = float(np.max(np.abs(got.cost - ref.cost) / np.abs(ref.cost)))
            out(f"| {fmt_n(n_np)} | {d} | {t_np:.2f} | {t_dev * 1e3:.2f} | {t_host * 1e3:.2f} | "
                f"{t_np / t_dev:.0f}× | {t_np / t_host:.0f}× | {same} | {rel:.1e} |")
            del Yd, wd

    # ---- batched eigen-decompositions on the host (what CHOP needs per level)
    out("\n## Batched eigen-decomposition on the host (numpy.linalg.eigh, batched)\n")
    out("| matrices | D | ms |")
    out("|---|---|---|")
    for m, D in ((1000, 16), (10000, 16), (1000, 64)):
        A = np.random.default_rng(0).normal(size=(m, D, D))
        C = A @ A.transpose(0, 2, 1)
        t, _ = timed(lambda: wcs.batched_eigh(C), lambda: None, 2)
        out(f"| {m} | {D} | {t * 1e3:.1f} |")

    # ---- HDBSCAN on the largest subsample it finishes within the budget
    if args.hdbscan_budget > 0:
        out(f"\n## scikit-learn HDBSCAN on 16-d blobs (n_jobs=-1, {os.cpu_count()} cores), "
            f"budget {args.hdbscan_budget:.0f} s\n")
        try:
            from sklearn.cluster import HDBSCAN
        except ImportError as exc:
            out(f"scikit-learn not available here: {exc}")
        else:
            out("| n | seconds |")
            out("|---|---|")
            rng = np.random.default_rng(5)
            n_try, last = 10_000, None
            while True:
                X = rng.normal(scale=40.0, size=(8, 16))[rng.integers(0, 8, n_try)] + rng.normal(size=(n_try, 16)) * 5
                t0 = time.perf_counter()
                HDBSCAN(min_cluster_size=25, n_jobs=-1, copy=True).fit(X)
                t = time.perf_counter() - t0
                out(f"| {n_try // 1000}k | {t:.1f} |")
                last = (n_try, t)
                nxt = int(n_try * 1.5)
                if t * (nxt / n_try) ** 2 > args.hdbscan_budget:  # HDBSCAN scales ~n² here
                    break
                n_try = nxt
            out(f"\nlargest subsample within the budget: {last[0] // 1000}k points in {last[1]:.1f} s")

    # ---- full PCD fit, in a child process with a time limit (the fit is mostly host work)
    pcd_sizes = [parse_size(x) for x in args.pcd_n.split(",") if x and parse_size(x)]
    if pcd_sizes:
        from classmap.core.pcd import PCD
        out(f"\n## Full PCD fit of 16-d Gaussian blobs, PCD(device='{device}'), limit {args.pcd_timeout:.0f} s each\n")
        if "device" not in inspect.signature(PCD).parameters:
            out("PCD(device=...) does not exist yet in classmap.core.pcd: only the cut scan is reported.")
            pcd_sizes = []
        else:
            out("| n | fit (s) |")
            out("|---|---|")
        for n_pcd in pcd_sizes:
            code = ("import time, numpy as np\n"
                    "from classmap.core.pcd import PCD\n"
                    f"rng = np.random.default_rng(11); n = {n_pcd}\n"
                    "X = rng.normal(scale=30.0, size=(8, 16))[rng.integers(0, 8, n)] + rng.normal(size=(n, 16))\n"
                    f"PCD(device='{device}').fit(X[:20000])  # warm-up: kernel loading\n"
                    "t0 = time.perf_counter()\n"
                    f"PCD(device='{device}').fit(X)\n"
                    "print('FIT', time.perf_counter() - t0)\n")
            try:
                res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                     timeout=args.pcd_timeout)
                got = [ln for ln in res.stdout.splitlines() if ln.startswith("FIT ")]
                if got:
                    out(f"| {fmt_n(n_pcd)} | {float(got[0].split()[1]):.2f} |")
                else:
                    out(f"| {fmt_n(n_pcd)} | failed: {(res.stderr.strip().splitlines() or ['?'])[-1][:120]} |")
            except subprocess.TimeoutExpired:
                out(f"| {fmt_n(n_pcd)} | did not finish within {args.pcd_timeout:.0f} s |")
                break

    if args.out is not None:
        try:
            with open(args.out, "w") as fh:
                fh.write("\n".join(lines) + "\n")
            print(f"\nwrote {args.out}")
        except OSError as exc:
            print(f"could not write {args.out}: {exc}", file=sys.stderr)
    return 0


def make_blob_kernel(wp):
    @wp.kernel(enable_backward=False)
    def blobs(Y: wp.array2d(dtype=wp.float64), centres: wp.array2d(dtype=wp.float64), seed: int, d: int):
        i, j = wp.tid()
        st = wp.rand_init(seed, i * d + j)
        b = (i * 7919) % 4  # four blobs, interleaved
        Y[i, j] = centres[b, j] + wp.float64(10.0) * wp.float64(wp.randn(st))

    return blobs


if __name__ == "__main__":
    sys.exit(main())
