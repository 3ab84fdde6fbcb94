"""Where a PCD fit spends its time, stage by stage, as n grows.

    python -m classmap.bench.pcd_profile --n 10k,100k --d 8 [--device cpu|cuda] [--knn-device cpu] [--out FILE]
    python -m classmap.bench.pcd_profile --device cuda --n 100k,1M --d 16 --compare-soft-splits
    python -m classmap.bench.pcd_profile --mixture-only --device cuda --n 100k,1M --d 16 [--pieces 2,16,64]
    python -m classmap.bench.pcd_profile --level-only --device cuda --n 1M --d 16 [--segments 1,100,1000]
    python -m classmap.bench.pcd_profile --knn-only --n 100k,1M --dims 4,16 [--shapes 2x1,1x2] [--out FILE]

Fits PCD to Gaussian blobs (16 centres, unit spread, centres ~6 apart) and times
each stage of the fit: CHOP's growth (cut scans, and the host work around them),
the prune, the k-NN graph, reassignment, fragment repair, and the linking stages.
Each stage's line is printed as soon as it ends, so a fit stopped by a time limit
still shows where it was. The table ends with the growth exponent between sizes
(time ∝ n^a; n log n is a ≈ 1.1 over a decade). The k-NN line names the search
that ran (ckdtree, warp-cuda, warp-cpu); ``--knn-device cpu`` makes a fit on
another device build its graph with the cKDTree (the "before" of a comparison).

``--compare-soft-splits`` (a fit on a warp device): every soft split's mixture
code is also computed by the numpy reference on the same inputs, timed apart,
so one run gives the soft-split time with and without the device kernel on the
same machine (and the largest relative difference of the two); the fit time and
the soft-split column leave the reference's time out.

``--mixture-only`` times the soft-split kernel alone (``warp_mixture.mixture_code_sums``)
on blob points coded by L pieces fitted to them: the fixed-size and the generic
kernel against the numpy reference (``PCD._codes_of_parts`` and the log-sum),
and one node's rows cut into many segments, in one launch against one call per
segment (what a level-batched prune would save in per-call costs).

``--level-only`` times one CHOP level's growth step both ways: the host path
(gather each collection's points, project them on its axes, concatenate, upload,
scan, split the index lists) against ``warp_cutscan.warp_level_scan`` (points
resident on the device, only row indices go up, one byte per row comes back for
the split), for n rows in S collections.

``--knn-only`` times ``knn_graph`` alone on the same blobs: the warp kernel on
CUDA (for each ``--shapes`` QxR: Q queries per thread, R points per step) against the cKDTree on all host
cores, in one run, checks that both return the same arrays, and prints a table.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

from classmap.core import knn
from classmap.core.pcd import PCD

STAGES = ("_chop", "_knn", "_reassign", "_repair", "_dissolve_light", "_connect", "_link", "_store")
# inside CHOP, timed without a line each: children's statistics, the prune's exact codes, soft splits
SUBSTAGES = ("_node_stats", "_node_exact_dl", "_soft_split_gains")


def parse_size(text: str) -> int:
    text = text.strip().lower()
    scale = {"k": 1_000, "m": 1_000_000}.get(text[-1:], 1)
    return int(float(text.rstrip("km")) * scale)


def parse_shape(text: str):
    """QxR or QxRxS: queries per thread, points per step, partial sums per distance (1 or 4)."""
    parts = tuple(int(x) for x in text.strip().lower().split("x"))
    if len(parts) not in (2, 3) or min(parts) < 1 or (len(parts) == 3 and parts[2] not in (1, 4)):
        raise SystemExit(f"a kernel shape is QxR or QxRxS (S = 1 or 4), got {text!r}")
    return parts


def shape_name(shape) -> str:
    return "default" if shape is None else "x".join(str(v) for v in shape)


def blobs(n: int, d: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 6.0, (16, d))
    label = rng.integers(0, 16, n)
    return centres[label] + rng.normal(0.0, 1.0, (n, d)), label


class MixtureComparison:
    """Wraps ``model._soft_split_gains``: the fit's own path (the device kernel, a wave of nodes per
    launch) timed, then the numpy reference of every node of the wave on the same inputs, timed apart;
    keeps the largest relative difference of the mixture DLs. A bucket is a wave's point-piece codes."""

    def __init__(self, model: PCD):
        if not hasattr(model, "_soft_split_gains") or not hasattr(model, "_mixture_dls_on_device"):
            raise SystemExit("--compare-soft-splits: this PCD has no device soft splits to compare")
        from classmap.core import warp_mixture  # noqa: PLC0415
        # every node on the device (the fit's own threshold is left aside): the buckets below show
        # where the kernel starts to win, i.e. what MIN_DEVICE_CODES should be on this machine
        self.threshold = warp_mixture.MIN_DEVICE_CODES
        warp_mixture.MIN_DEVICE_CODES = 0
        self.calls = self.rows = self.codes = 0
        self.device_s = self.numpy_s = self.max_rel = 0.0
        self.buckets: dict[int, list] = {}  # log4 of point-piece codes -> [calls, device s, numpy s]
        own = model._soft_split_gains

        def compared(nodes, Z, w, S, N, **kwargs):
            if not nodes:  # a wave with no undecided split: nothing coded
                return own(nodes, Z, w, S, N, **kwargs)
            t0 = time.perf_counter()
            got = own(nodes, Z, w, S, N, **kwargs)
            t1 = time.perf_counter()
            parts = [[model._as_piece(x) for x in (model._kept_leaves(nd, 64) or list(nd.children))] for nd in nodes]
            ref = [model._mixture_dl(Z, w, S, p, N, device="cpu", rows=nd.idx) for nd, p in zip(nodes, parts)]
            t2 = time.perf_counter()
            rows = sum(len(nd.idx) for nd in nodes)
            codes = sum(len(nd.idx) * len(p) for nd, p in zip(nodes, parts))
            self.device_s += t1 - t0
            self.numpy_s += t2 - t1
            self.calls += 1
            self.rows += rows
            self.codes += codes
            b = self.buckets.setdefault(int(math.log(max(codes, 1), 4)), [0, 0.0, 0.0])
            b[0] += 1
            b[1] += t1 - t0
            b[2] += t2 - t1
            for nd, gain, dl in zip(nodes, got, ref):
                mixture = nd.closed_dl - gain
                self.max_rel = max(self.max_rel, abs(mixture - dl) / max(abs(dl), 1e-300))
            return got
        model._soft_split_gains = compared

    def restore(self):
        from classmap.core import warp_mixture  # noqa: PLC0415
        warp_mixture.MIN_DEVICE_CODES = self.threshold

    def hybrid(self):
        """(threshold, soft-split mixture seconds): numpy below the best power-of-4 threshold, device above."""
        best = (0, self.device_s)
        for k in sorted(self.buckets):
            below = sum(v[2] for b, v in self.buckets.items() if b < k)
            above = sum(v[1] for b, v in self.buckets.items() if b >= k)
            if below + above < best[1]:
                best = (4 ** k, below + above)
        top = max(self.buckets, default=0) + 1
        if self.numpy_s < best[1]:
            best = (4 ** top, self.numpy_s)
        return best

    def gather_seconds(self, d: int) -> float:
        """What gathering the coded rows on the host costs (as _soft_split_gains does per host node: Z[idx],
        w[idx]), from one timed gather of 1M random rows of a 1M x d array."""
        rng = np.random.default_rng(0)
        Z, w = rng.normal(size=(1_000_000, d)), rng.normal(size=1_000_000)
        idx = np.sort(rng.choice(1_000_000, 500_000, replace=False))
        t0 = time.perf_counter()
        Z[idx], w[idx]
        return (time.perf_counter() - t0) / len(idx) * self.rows

    def line(self) -> str:
        return (f"  soft-split mixture codes: {self.calls} calls, {self.rows / 1e6:.2f}M rows, "
                f"{self.codes / 1e6:.1f}M point-piece codes: device path {self.device_s:.2f} s, "
                f"numpy reference {self.numpy_s:.2f} s ({self.numpy_s / max(self.device_s, 1e-12):.1f}x), "
                f"largest relative difference {self.max_rel:.1e}")


class StageTimes:
    """Wraps a PCD's stage methods (on the instance only) to time them."""

    def __init__(self, model: PCD, echo, knn_device=None):
        self.seconds: dict[str, float] = {}
        self.echo = echo
        self.knn_path = knn.knn_path(model.n_neighbors, knn_device or model.device)
        for name in STAGES:
            self._wrap(model, name, echo=True)
        for name in SUBSTAGES:
            self._wrap(model, name, echo=False)
        self.scan_seconds = 0.0
        self.scan_rows = 0
        scanner = model._cut_scanner

        def timed_scanner():
            scan = scanner()

            def run(Y, *args, **kwargs):
                t0 = time.perf_counter()
                try:
                    return scan(Y, *args, **kwargs)
                finally:
                    self.scan_seconds += time.perf_counter() - t0
                    self.scan_rows += len(Y)
            return run
        model._cut_scanner = timed_scanner

    def _wrap(self, model, name, echo):
        method = getattr(model, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self.seconds[name] = self.seconds.get(name, 0.0) + dt
                if echo:
                    what = f"  ({self.knn_path})" if name == "_knn" else ""
                    self.echo(f"    {name.strip('_'):15s} {dt:8.2f} s{what}")
        setattr(model, name, timed)


def force_knn_device(model: PCD, device: str):
    """Make ``model`` build its k-NN graph on ``device`` (same memo as PCD._knn)."""
    def graph(Z, w):
        memo = getattr(model, "_knn_memo", None)
        if memo is not None and memo[0] is Z:
            return memo[1]
        result = knn.knn_graph(Z, model.n_neighbors, device=device, workers=model._workers())
        model._knn_memo = (Z, result)
        return result
    model._knn = graph


def knn_only(sizes, dims, qpts, k, out, echo, device="cuda", tree=True, tiles=(0, 128)) -> int:
    """knn_graph on CUDA (per kernel shape, ``qpts`` = [(Q, R) or None], for the full brute force,
    tile 0, and per tile size of the pruned search) against the cKDTree on all host cores.

    ``device="warp-cpu"`` runs the same kernels on warp's CPU device (a dry run of this bench).
    """
    variants = [(q, 0) for q in qpts] if 0 in tiles else []
    variants += [(None, t) for t in tiles if t]

    def name(v):
        return f"tile {v[1]}" if v[1] else f"brute {shape_name(v[0])}"

    def use(v):
        knn.SHAPE, knn.TILE = v[0], (v[1] or None)

    from classmap.core.backend import import_warp
    if device not in ("cuda", "warp-cpu"):
        raise SystemExit("--knn-only times the warp kernels: --device cuda (or warp-cpu for a dry run)")
    card = import_warp().get_device("cuda:0").name if device == "cuda" else "warp's CPU device"
    cores = os.cpu_count()
    echo(f"knn_graph, k = {k}: warp brute force and tiled search on {card} vs cKDTree (workers = all {cores} host cores)")
    rows = []
    for d in dims:
        for v in variants:  # compile each kernel once, untimed
            use(v)
            knn.knn_graph(blobs(3000, d)[0], k, device=device)
        for n in sizes:
            Z = blobs(n, d)[0]
            cuda_s, ref = {}, None
            for v in variants:
                use(v)
                best = np.inf
                for _ in range(2 if n <= 300_000 else 1):
                    t0 = time.perf_counter()
                    got = knn.knn_graph(Z, k, device=device)
                    best = min(best, time.perf_counter() - t0)
                cuda_s[v] = best
                if ref is not None and not (np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])):
                    raise SystemExit(f"{name(v)} differs from {name(variants[0])} at n={n}, d={d}")
                ref = got
                echo(f"  n = {n:,}, d = {d}: {device} ({name(v)}) {best:.3f} s")
            tree_s, same = math.nan, None
            if tree:
                t0 = time.perf_counter()
                got = knn.knn_graph(Z, k, device="cpu", workers=-1)
                tree_s = time.perf_counter() - t0
                same = bool(np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]))
                echo(f"  n = {n:,}, d = {d}: cKDTree {tree_s:.2f} s; same arrays: {same}")
            rows.append((n, d, cuda_s, tree_s, same))
    knn.SHAPE, knn.TILE = None, 128
    head = " | ".join(f"{device} {name(v)} (s)" for v in variants)
    lines = [f"\n### knn_graph (k = {k}): warp brute force and tiled search on {card} vs cKDTree on {cores} host cores\n",
             f"| n | d | {head} | cKDTree (s) | cKDTree / fastest | same arrays |",
             "|---|---|" + "---|" * len(variants) + "---|---|---|"]
    for n, d, cuda_s, tree_s, same in rows:
        fastest = min(cuda_s.values())
        cells = " | ".join(f"{cuda_s[v]:.3f}" for v in variants)
        lines.append(f"| {n:,} | {d} | {cells} | {tree_s:.2f} | {tree_s / fastest:.1f}x | "
                     f"{'not run' if same is None else 'yes' if same else 'NO'} |")
    text = "\n".join(lines)
    print(text)
    if out:
        with open(out, "a") as fh:
            fh.write(text + "\n")
    return 0 if all(r[-1] is not False for r in rows) else 1


def mixture_only(sizes, d, piece_counts, segment_counts, device, out, echo) -> int:
    """The soft-split kernel alone against the numpy reference, and batched segments against one call each."""
    from classmap.core import warp_mixture as wm
    from classmap.core.pcd import Piece, weighted_stats
    from classmap.core.backend import import_warp
    wp = import_warp()
    card = wp.get_device("cuda:0").name if device == "cuda" else "warp's CPU device"

    def inputs(Z, w, L, N, rng):
        parts = []
        for _ in range(L):
            idx = rng.choice(len(Z), min(len(Z), max(4 * d, len(Z) // L)), replace=False)
            parts.append(Piece(*weighted_stats(Z[idx], w[idx]), "full", None))
        params = [p.code_params() for p in parts]
        arrays = (np.array([p.mean for p in parts]), np.array([v for v, _ in params]),
                  np.array([lam for _, lam in params]),
                  np.array([PCD._code_offset(p.weight, lam, N) for p, (_, lam) in zip(parts, params)]))
        return parts, arrays

    def numpy_sum(Z, w, parts, N):
        codes = PCD._codes_of_parts(Z, w, None, parts, N)
        lo = codes.min(axis=1)
        return float((w * (lo - np.log2(np.exp2(lo[:, None] - codes).sum(axis=1)))).sum())

    def best_of(fn, reps):
        best, value = np.inf, None
        for _ in range(reps):
            t0 = time.perf_counter()
            value = fn()
            best = min(best, time.perf_counter() - t0)
        return best, value

    rng = np.random.default_rng(0)
    Zw, ww = blobs(4000, d)[0], np.ones(4000)
    for kernel in ("auto", "generic"):  # build both kernels, untimed
        wm.KERNEL = kernel
        wm.mixture_code_sums(Zw, ww, *inputs(Zw, ww, 2, 4000.0, rng)[1], device=device)
    echo(f"soft-split kernel on {card}, d = {d}")
    lines = [f"\n### Soft-split kernel alone (warp_mixture.mixture_code_sums), d = {d}, on {card}\n",
             "| n | pieces | numpy (s) | fixed-size kernel (s) | generic kernel (s) | speed-up (best kernel) "
             "| point-piece codes / s (best) | GFLOP/s (2d² per code) | rel. difference |",
             "|---|---|---|---|---|---|---|---|---|"]
    worst = 0.0
    for n in sizes:
        Z, w = blobs(n, d)[0], rng.uniform(0.5, 2.0, n)
        N = float(w.sum())
        for L in piece_counts:
            parts, arrays = inputs(Z, w, L, N, rng)
            reps = 3 if n * L <= 4_000_000 else 1
            t_np, ref = best_of(lambda: numpy_sum(Z, w, parts, N), 1 if n * L > 4_000_000 else 2)
            times = {}
            for kernel in ("auto", "generic"):
                wm.KERNEL = kernel
                times[kernel], got = best_of(lambda: wm.mixture_code_sums(Z, w, *arrays, device=device,
                                                                          check=False)[0], reps)
                worst = max(worst, abs(got - ref) / abs(ref))
            wm.KERNEL = "auto"
            fastest = min(times.values())
            fixed = f"{times['auto']:.4f}" if d in wm.FIXED_DIMS else "(none)"
            lines.append(f"| {n:,} | {L} | {t_np:.3f} | {fixed} | {times['generic']:.4f} | {t_np / fastest:.0f}x | "
                         f"{n * L / fastest:.2e} | {2.0 * d * d * n * L / fastest / 1e9:.0f} | {worst:.1e} |")
            echo(lines[-1])
    lines += ["", "One reassignment round (PCD._shortest_code: each point to the cheapest of its own and its "
              "10 neighbours' pieces, 16 pieces): numpy against warp_mixture.shortest_codes", "",
              "| n | numpy (s) | kernel (s) | speed-up | same choices |", "|---|---|---|---|---|"]
    for n in sizes:
        Z, w = blobs(n, d)[0], rng.uniform(0.5, 2.0, n)
        N = float(w.sum())
        parts, arrays = inputs(Z, w, 16, N, rng)
        cand = rng.integers(0, 16, size=(n, 11))
        usable = np.ones(16, dtype=bool)
        model = PCD()
        t_np, (ref_choice, _) = best_of(lambda: model._shortest_code(Z, w, None, N, np.arange(n), cand, parts,
                                                                     usable), 1)
        wm.shortest_codes(Z[:100], w[:100], *arrays, cand[:100], device=device)  # build, untimed
        t_k, (choice, _) = best_of(lambda: wm.shortest_codes(Z, w, *arrays, cand, device=device, check=False), 2)
        same = float(np.mean(choice == ref_choice))
        lines.append(f"| {n:,} | {t_np:.3f} | {t_k:.4f} | {t_np / t_k:.0f}x | {same:.6f} |")
        echo(lines[-1])
    lines += ["", f"One node's n rows cut into S segments of 8 pieces each: one launch for all (rows= index lists "
              f"into device-resident points) against one call per segment (the rows gathered on the host, "
              f"as PCD's per-node soft splits do)", "",
              "| n | segments | one launch (s) | one call per segment (s) | per-call cost (us) | same sums |",
              "|---|---|---|---|---|---|"]
    for n in sizes:
        Z, w = blobs(n, d)[0], rng.uniform(0.5, 2.0, n)
        N = float(w.sum())
        Zd = wp.array(Z, dtype=wp.float64, device=device if device == "cpu" else "cuda:0")
        wd = wp.array(w, dtype=wp.float64, device=Zd.device)
        for S in segment_counts:
            if S > n:
                continue
            perm = rng.permutation(n).astype(np.int32)
            offsets = np.linspace(0, n, S + 1).astype(np.int64)
            per = [inputs(Z[perm[a:b]], w[perm[a:b]], 8, N, rng)[1] for a, b in zip(offsets[:-1], offsets[1:])]
            stacked = [np.concatenate([x[k] for x in per]) for k in range(4)]
            t_one, batched = best_of(lambda: wm.mixture_code_sums(
                Zd, wd, *stacked, rows=perm, offsets=offsets, piece_offsets=np.arange(S + 1) * 8,
                device=device, check=False), 2)

            def each():
                return np.array([wm.mixture_code_sums(Z[perm[a:b]], w[perm[a:b]], *x, device=device, check=False)[0]
                                 for (a, b, x) in zip(offsets[:-1], offsets[1:], per)])
            t_each, single = best_of(each, 1 if S > 100 else 2)
            same = bool(np.allclose(batched, single, rtol=1e-12, atol=0))
            worst = max(worst, 0.0 if same else 1.0)
            lines.append(f"| {n:,} | {S:,} | {t_one:.4f} | {t_each:.4f} | {(t_each - t_one) / S * 1e6:.0f} | "
                         f"{'yes' if same else 'NO'} |")
            echo(lines[-1])
    text = "\n".join(lines)
    print(text)
    if out:
        with open(out, "a") as fh:
            fh.write(text + "\n")
    return 0 if worst <= 1e-9 else 1


def level_only(sizes, d, segment_counts, device, out, echo) -> int:
    """One CHOP level's growth (project, scan, split) from host arrays against device-resident points."""
    from classmap.core import warp_cutscan as wcs
    from classmap.core.backend import import_warp
    from classmap.core.pcd import weighted_stats
    wp = import_warp()
    dev = wp.get_device("cuda:0" if device == "cuda" else "cpu")
    card = dev.name if device == "cuda" else "warp's CPU device"
    rng = np.random.default_rng(3)
    lines = [f"\n### One CHOP level (project, scan, split, children's weight/mean/covariance): host path vs "
             f"device-resident points (warp_level_scan + DeviceLevel.split), d = {d}, on {card}\n",
             "| n | collections | host path (s) | of it gather + project + concat (s) | device path (s) "
             "| speed-up | same cut axes | max rel. cost difference |", "|---|---|---|---|---|---|---|---|"]
    worst_same = True
    for n in sizes:
        X = blobs(n, d)[0] * 20.0
        w = np.ones(n)
        Xd, wd = wp.array(X, dtype=wp.float64, device=dev), wp.array(w, dtype=wp.float64, device=dev)
        for S in segment_counts:
            rows = rng.permutation(n)
            off = np.linspace(0, n, S + 1).astype(np.int64)
            idx = [rows[a:b] for a, b in zip(off[:-1], off[1:])]
            means = np.array([X[i].mean(axis=0) for i in idx])
            vecs = np.array([np.linalg.eigh(np.cov(X[i].T))[1][:, ::-1] for i in idx])
            N = float(n)

            def host():
                t0 = time.perf_counter()
                Ys = [(X[i] - m) @ V for i, m, V in zip(idx, means, vecs)]
                Y = np.concatenate(Ys)
                t_proj = time.perf_counter() - t0
                res = wcs.warp_cut_scan(Y, np.concatenate([w[i] for i in idx]), off, N, 16.0, device=device)
                k = np.argmin(res.cost, axis=1)
                parts = [(i[y[:, a] <= t], i[y[:, a] > t]) for i, y, a, t in
                         zip(idx, Ys, k, res.threshold[np.arange(S), k])]
                stats = [weighted_stats(X[c], w[c]) for pair in parts for c in pair if len(c)]
                return res, stats, t_proj

            def on_device():
                level = wcs.warp_level_scan(Xd, rows, off, means, vecs, wd, N, 16.0, device=device)
                res = level.result
                k = np.argmin(res.cost, axis=1)
                new_rows, n_low, weight, mean, cov = level.split(k, res.threshold[np.arange(S), k])
                return res, (weight, mean)
            host(), on_device()  # warm-up
            best_h, best_d, proj = np.inf, np.inf, 0.0
            for _ in range(2):
                t0 = time.perf_counter()
                ref, _, t_proj = host()
                t1 = time.perf_counter()
                got, _ = on_device()
                t2 = time.perf_counter()
                if t1 - t0 < best_h:
                    best_h, proj = t1 - t0, t_proj
                best_d = min(best_d, t2 - t1)
            same = bool(np.array_equal(np.argmin(ref.cost, axis=1), np.argmin(got.cost, axis=1)))
            fin = np.isfinite(ref.cost)
            rel = float(np.max(np.abs(got.cost[fin] - ref.cost[fin]) / np.abs(ref.cost[fin]))) if fin.any() else 0.0
            worst_same &= same
            lines.append(f"| {n:,} | {S:,} | {best_h:.4f} | {proj:.4f} | {best_d:.4f} | {best_h / best_d:.1f}x | "
                         f"{'yes' if same else 'NO'} | {rel:.1e} |")
            echo(lines[-1])
    text = "\n".join(lines)
    print(text)
    if out:
        with open(out, "a") as fh:
            fh.write(text + "\n")
    return 0 if worst_same else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="10k,30k,100k", help="sizes, comma-separated (k, M suffixes)")
    ap.add_argument("--d", type=int, default=8)
    ap.add_argument("--device", default="cpu", help="PCD(device=...): cpu, cuda, warp-cpu, auto "
                    "(--knn-only: cuda, the default there, or warp-cpu)")
    ap.add_argument("--n-jobs", type=int, default=-1, help="PCD(n_jobs=...) for the k-NN queries")
    ap.add_argument("--knn-device", default=None, help="build the k-NN graph on this device instead (e.g. cpu)")
    ap.add_argument("--out", default=None, help="append the table (markdown) to this file")
    ap.add_argument("--knn-only", action="store_true", help="time knn_graph alone: cuda vs cKDTree")
    ap.add_argument("--level-only", action="store_true", help="time one CHOP level: host path vs device-resident")
    ap.add_argument("--mixture-only", action="store_true", help="time the soft-split kernel alone against numpy")
    ap.add_argument("--pieces", default="2,16,64", help="--mixture-only: pieces per node, comma-separated")
    ap.add_argument("--segments", default="1,100,1000", help="--mixture-only: segments per launch, comma-separated")
    ap.add_argument("--compare-soft-splits", action="store_true", help="a fit on a warp device also codes every "
                    "soft split with the numpy reference (timed apart): soft splits with and without the kernel")
    ap.add_argument("--dims", default="4,16", help="--knn-only: dimensions, comma-separated")
    ap.add_argument("--shapes", default="", help="--knn-only: kernel shapes QxR[xS] to try (Q queries per thread, "
                    "R points per step, S = 1 or 4 partial sums), comma-separated; --shape for a fit")
    ap.add_argument("--shape", default="", help="kernel shape QxR of the fit's k-NN search (default: knn's own)")
    ap.add_argument("--no-tree", action="store_true", help="--knn-only: skip the cKDTree reference")
    ap.add_argument("--tiles", default="0,128", help="--knn-only: tile sizes of the pruned search, comma-separated "
                    "(0: the full brute force, once per --shapes)")
    ap.add_argument("--k", type=int, default=10, help="--knn-only: neighbours per point")
    ap.add_argument("--mempool-hold", type=float, default=None, metavar="FRACTION",
                    help="set the CUDA device's mempool release threshold (fraction of its memory) instead of "
                         "the library's (core.backend.CUDA_MEMPOOL_HOLD); 0 is CUDA's default, which hands freed "
                         "memory back to the driver at each synchronisation")
    args = ap.parse_args(argv)
    sizes = [parse_size(x) for x in args.n.split(",") if x.strip()]
    if args.mempool_hold is not None:
        from classmap.core import backend

        wp = backend.import_warp()
        if not wp.is_cuda_available():
            raise SystemExit("--mempool-hold needs a CUDA device")
        backend.hold_cuda_memory(wp.get_device("cuda:0"), args.mempool_hold)  # the library leaves it so
        print(f"mempool release threshold of cuda:0: {args.mempool_hold:g} of its memory", flush=True)

    def echo(line):
        print(line, flush=True)

    if args.knn_only:
        dims = [int(x) for x in args.dims.split(",") if x.strip()]
        qpts = [parse_shape(x) for x in args.shapes.split(",") if x.strip()] or [None]
        return knn_only(sizes, dims, qpts, args.k, args.out, echo, "cuda" if args.device == "cpu" else args.device,
                        tree=not args.no_tree, tiles=[int(x) for x in args.tiles.split(",") if x.strip()])

    if args.level_only:
        if args.device not in ("cuda", "warp-cpu"):
            raise SystemExit("--level-only times the warp kernels: --device cuda (or warp-cpu for a dry run)")
        return level_only(sizes, args.d, [int(x) for x in args.segments.split(",") if x.strip()],
                          "cuda" if args.device == "cuda" else "cpu", args.out, echo)
    if args.mixture_only:
        if args.device not in ("cuda", "warp-cpu"):
            raise SystemExit("--mixture-only times the warp kernel: --device cuda (or warp-cpu for a dry run)")
        return mixture_only(sizes, args.d, [int(x) for x in args.pieces.split(",") if x.strip()],
                            [int(x) for x in args.segments.split(",") if x.strip()],
                            "cuda" if args.device == "cuda" else "cpu", args.out, echo)

    if args.shape:
        knn.SHAPE = parse_shape(args.shape)
    if args.compare_soft_splits and args.device == "cpu":
        raise SystemExit("--compare-soft-splits compares the device kernel with numpy: give --device cuda or warp-cpu")
    if args.device not in ("cpu",):
        # kernels load on first use: a small fit first, not timed
        PCD(device=args.device).fit(blobs(2000, args.d)[0])
    rows = []
    for n in sizes:
        X, _ = blobs(n, args.d)
        model = PCD(device=args.device, n_jobs=args.n_jobs)
        if args.knn_device:
            force_knn_device(model, args.knn_device)
        compare = MixtureComparison(model) if args.compare_soft_splits else None
        timer = StageTimes(model, echo, args.knn_device)
        echo(f"n = {n:,}, d = {args.d}, device {args.device}, k-NN graph by {timer.knn_path}")
        t0 = time.perf_counter()
        model.fit(X)
        total = time.perf_counter() - t0
        ref_s = 0.0
        if compare is not None:  # the reference's time is no part of the fit
            ref_s = compare.numpy_s
            total -= ref_s
            for name in ("_chop", "_soft_split_gains"):
                timer.seconds[name] -= ref_s
            compare.restore()
            echo(compare.line())
            echo(f"  soft splits without the kernel: {timer.seconds['_soft_split_gains'] + ref_s - compare.device_s:.2f}"
                 f" s (with it {timer.seconds['_soft_split_gains']:.2f} s)")
            compare.gather_s = compare.gather_seconds(args.d)
            echo(f"  of which the host gathers of the nodes' rows (Z[idx], w[idx]; estimated from a timed gather): "
                 f"{compare.gather_s:.2f} s")
        echo(f"  fit {total:.2f} s: {model.n_clusters_} clusters, {model.n_pieces_} pieces, "
             f"CHOP tree {model.chop_tree_size_} nodes, {timer.scan_rows / n:.1f} scanned rows per point")
        sec = timer.seconds
        echo(f"  inside CHOP: cut scans {timer.scan_seconds:.2f} s, child statistics "
             f"{sec.get('_node_stats', 0.0):.2f} s, prune codes {sec.get('_node_exact_dl', 0.0):.2f} s, "
             f"soft splits {sec.get('_soft_split_gains', 0.0):.2f} s")
        rows.append((n, total, dict(timer.seconds), timer.scan_seconds, timer.scan_rows / n,
                     model.n_clusters_, model.n_pieces_, compare))
    knn_by = knn.knn_path(10, args.knn_device or args.device)
    lines = [f"\n### PCD fit by stage: {args.d}-d blobs (16 centres), device {args.device}, k-NN by {knn_by}\n",
             "| n | fit (s) | CHOP (s) | cut scans | child stats | prune codes | soft splits | k-NN (s) "
             "| reassign (s) | repair (s) | link stages (s) | store (s) | scanned rows / point | clusters "
             "| pieces | growth a |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    prev = None
    for n, total, sec, scan, rows_per, k, K, _ in rows:
        link = sum(sec.get(s, 0.0) for s in ("_dissolve_light", "_connect", "_link"))
        grow = f"{np.log(total / prev[1]) / np.log(n / prev[0]):.2f}" if prev else ""
        lines.append(f"| {n:,} | {total:.2f} | {sec.get('_chop', 0.0):.2f} | {scan:.2f} | "
                     f"{sec.get('_node_stats', 0.0):.2f} | {sec.get('_node_exact_dl', 0.0):.2f} | "
                     f"{sec.get('_soft_split_gains', 0.0):.2f} | "
                     f"{sec.get('_knn', 0.0):.2f} | {sec.get('_reassign', 0.0):.2f} | {sec.get('_repair', 0.0):.2f} | "
                     f"{link:.2f} | {sec.get('_store', 0.0):.2f} | {rows_per:.1f} | {k} | {K} | {grow} |")
        prev = (n, total)
    if args.compare_soft_splits:
        lines += ["", "Soft splits with and without the device kernel (same fit, same inputs; the numpy reference "
                  "timed apart and left out of the table above):", "",
                  "| n | calls | rows coded (M) | point-piece codes (M) | mixture codes, device (s) "
                  "| mixture codes, numpy (s) | speed-up | soft splits with kernel (s) | soft splits without (s) "
                  "| host gathers in them, est. (s) | largest rel. difference |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for n, total, sec, *_, c in rows:
            soft = sec.get("_soft_split_gains", 0.0)
            lines.append(f"| {n:,} | {c.calls} | {c.rows / 1e6:.2f} | {c.codes / 1e6:.1f} | {c.device_s:.2f} | "
                         f"{c.numpy_s:.2f} | {c.numpy_s / max(c.device_s, 1e-12):.1f}x | {soft:.2f} | "
                         f"{soft - c.device_s + c.numpy_s:.2f} | {c.gather_s:.2f} | {c.max_rel:.1e} |")
        lines += ["", "By wave size (point-piece codes = rows x pieces of the nodes coded in one launch; every wave timed both ways):", "",
                  "| n | codes per wave | calls | device (s) | numpy (s) | device per call (us) | numpy per call (us) |",
                  "|---|---|---|---|---|---|---|"]
        for n, total, sec, *_, c in rows:
            for k in sorted(c.buckets):
                calls, dev_s, np_s = c.buckets[k]
                lines.append(f"| {n:,} | {4 ** k:,}-{4 ** (k + 1) - 1:,} | {calls} | {dev_s:.3f} | {np_s:.3f} | "
                             f"{dev_s / calls * 1e6:.0f} | {np_s / calls * 1e6:.0f} |")
            thr, secs = c.hybrid()
            lines.append(f"| {n:,} | best split: numpy below {thr:,} codes, device above | | {secs:.3f} | | | |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "a") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
