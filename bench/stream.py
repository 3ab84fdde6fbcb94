"""Streaming PCD against batch PCD and river's streaming clusterers, in one run.

Every data set of the clustering benchmark is streamed in ``--orders`` shuffled
orders (seeds 0, 1, ...; default 3, so a verdict is not one order's luck), in
batches of 1 and of 64, into ``PCD(max_points=M).partial_fit`` with M = n/4 and
M = n/10. Scored: ARI of ``predict`` on all points against labels0 (noise left
out), averaged over the orders, next to batch PCD on the same data, and river's
CluStream (given the true k), DenStream and DBSTREAM fed the same streams one
point at a time. river's defaults assume unit-scale data, so river is fed
z-scored coordinates (an advantage PCD does not get).

DenStream's defaults (``n_samples_init=1000``, ``epsilon=0.02``) leave it in its
initial buffer on every set under 1,000 points (``learn_one`` only appends,
``predict_one`` answers 0: ARI 0 at a rate of ~1M points/s); the ``denstream`` rows
use ``DENSTREAM_SETTINGS``, the best of a small grid on six sets (same settings for
every set; ``--denstream-grid`` reruns that grid), and ``denstream defaults``
keeps the defaults for reference.

points/s are ingest rates (partial_fit / learn_one), the final labels excluded;
"with labels" includes them (PCD's partial_fit defers its decomposition to the
next read of labels, so ingest alone is the store's rate; ``--eager`` reads labels
after every batch instead). Lookup: µs per state of ``predict`` in batches of
1,024 once the decomposition is current. Memory: resident set (VmRSS) sampled
while one PCD stream of fresh draws (yin-yang; two 16-d Gaussians) runs far
past its cap with a reader every 64 batches.

    python -m classmap.bench.stream [--data DIR] [--sets sipu/jain,...] [--groups nonconvex,...]
        [--orders 3] [--no-batch1] [--eager] [--no-river] [--no-memory] [--memory-points 100000]
        [--results bench/RESULTS_stream.md]
    python -m classmap.bench.stream --ingest-only [--orders 3] [--no-batch1] [--sets ...]   # rates alone, minutes
    python -m classmap.bench.stream --denstream-grid
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

from .pcd_quality import find_data_dir, load, machine, read_catalogue
from .soak import own_rss_bytes

# Best mean ARI of the grid in ``denstream_grid`` (z-scored data; decaying_factor,
# epsilon, mu, beta, n_samples_init), the same for every set.
DENSTREAM_SETTINGS = dict(decaying_factor=0.25, epsilon=0.1, mu=5, beta=0.75, n_samples_init=100)
DENSTREAM_GRID_SETS = ("sipu/jain", "sipu/aggregation", "fcps/lsun", "sipu/r15", "uci/wine", "fcps/chainlink")
LOOKUP_BATCH = 1024
MEMORY_CAP = 1024


def lookup_us(model, X, batch=LOOKUP_BATCH, repeats=5, seed=0) -> float:
    """Best µs per state of ``predict`` on ``batch`` states drawn from ``X`` (with
    replacement, so small sets fill a batch too), the decomposition already current."""
    states = X[np.random.default_rng(seed).integers(0, len(X), size=batch)]
    model.predict(states)  # brings the decomposition up to date, untimed
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.predict(states)
        best = min(best, time.perf_counter() - t0)
    return best / batch * 1e6


def run_pcd_stream(X, order, M, batch, eager=False, labels=True):
    """Labels of every point after the stream, ingest rate, rate with the final labels.

    partial_fit defers the decomposition to the next read of a fitted attribute;
    ``eager`` reads ``labels_`` after every batch (a reader that always wants
    current labels), so the decomposition runs on every batch inside the ingest time.
    """
    from classmap.core import PCD

    m = PCD(max_points=M)
    # the batches are cut before the clock starts, as river's rows are made before its clock: the
    # rates are of partial_fit / learn_one, not of the benchmark's gathers (3 us a one-point gather here)
    batches = [X[order[s:s + batch]] for s in range(0, len(order), batch)]
    c0, t0 = time.process_time(), time.perf_counter()
    for B in batches:
        m.partial_fit(B)
        if eager and m.n_stored_points_ >= 2:
            getattr(m, "labels_", None)  # absent while too little has been seen
    # ingest ends when every point is in the store: partial_fit buffers up to 255
    # raw points, which would otherwise be compressed inside the first read
    m._stream_compress()
    c1, t1 = time.process_time(), time.perf_counter()
    n = len(order)
    if not labels:
        return None, (n / (t1 - t0), n / max(c1 - c0, 1e-9)), None, m
    labels = m.predict(X)
    c2, t2 = time.process_time(), time.perf_counter()
    return labels, (n / (t1 - t0), n / max(c1 - c0, 1e-9)), (n / (t2 - t0), n / max(c2 - c0, 1e-9)), m


def river_model(name, k_true):
    from river import cluster

    if name == "clustream":
        return cluster.CluStream(n_macro_clusters=k_true, seed=0)
    if name == "denstream":
        return cluster.DenStream(**DENSTREAM_SETTINGS)
    if name == "denstream defaults":
        return cluster.DenStream()
    return cluster.DBSTREAM()


def zscored_rows(X):
    mu, sd = X.mean(0), X.std(0)
    sd[sd == 0] = 1
    return [dict(enumerate(x)) for x in (X - mu) / sd]


def run_river(model, rows, order, labels=True):
    c0, t0 = time.process_time(), time.perf_counter()
    for i in order:
        model.learn_one(rows[i])
    c1, t1 = time.process_time(), time.perf_counter()
    if not labels:
        n = len(order)
        return None, (n / (t1 - t0), n / max(c1 - c0, 1e-9)), None
    try:
        labels = np.array([model.predict_one(r) for r in rows])
    except Exception:  # a model with no cluster yet
        labels = np.zeros(len(rows), dtype=int)
    c2, t2 = time.process_time(), time.perf_counter()
    n = len(order)
    return labels, (n / (t1 - t0), n / max(c1 - c0, 1e-9)), (n / (t2 - t0), n / max(c2 - c0, 1e-9))


def denstream_grid(data, catalogue) -> list[str]:
    """Mean ARI of DenStream settings on a few sets (seed-0 order, z-scored)."""
    from river import cluster
    from sklearn.metrics import adjusted_rand_score

    by_name = {c[0]: c for c in catalogue}
    sets = [s for s in DENSTREAM_GRID_SETS if s in by_name]
    loaded = []
    for n in sets:
        X, y = load(data, n, by_name[n][2])
        loaded.append((zscored_rows(X), y, np.random.default_rng(0).permutation(len(X))))
    grid = [None] + [dict(decaying_factor=lam, epsilon=eps, mu=mu, beta=0.75, n_samples_init=ni)
                     for lam, eps, mu, ni in itertools.product((0.01, 0.25), (0.05, 0.1, 0.25, 0.5), (2, 5, 10),
                                                               (100, 250))]
    lines = [f"DenStream grid (seed-0 order, z-scored; sets: {', '.join(sets)}): mean ARI", "",
             "| settings | " + " | ".join(sets) + " | mean |", "|---|" + "---|" * (len(sets) + 1)]
    for cfg in grid:
        scores = []
        for rows, y, order in loaded:
            labels, _, _ = run_river(cluster.DenStream() if cfg is None else cluster.DenStream(**cfg), rows, order)
            keep = y > 0
            scores.append(adjusted_rand_score(y[keep], labels[keep]))
        label = "defaults" if cfg is None else ", ".join(f"{k}={v}" for k, v in cfg.items())
        lines.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in scores) + f" | {np.mean(scores):.3f} |")
        print(lines[-1], flush=True)
    return lines


def yinyang_sampler(n, rng):
    from classmap.core.datasets import make_yinyang

    return make_yinyang(n, random_state=int(rng.integers(2 ** 31)))[0]


def gauss16_sampler(n, rng):
    """Two unit Gaussians in 16-d, 6 apart along the first axis."""
    X = rng.standard_normal((n, 16))
    X[:, 0] += 6.0 * rng.integers(0, 2, size=n)
    return X


def memory_run(sampler, M, n_points=100_000, batch=64, read_every=64, samples=20, seed=0) -> dict:
    """VmRSS while one PCD stream of fresh draws of ``sampler`` ingests ``n_points``
    past its cap of ``M``, with a reader of labels every ``read_every`` batches."""
    from classmap.core import PCD

    rng = np.random.default_rng(seed)
    m = PCD(max_points=M)
    rss, pieces = [], []
    n_batches = n_points // batch
    full_at = None
    t0 = time.perf_counter()
    for b in range(n_batches):
        m.partial_fit(sampler(batch, rng))
        if b % read_every == read_every - 1:
            m.labels_
        if full_at is None and m.n_stored_points_ >= M:
            full_at = b
            sample_every = max(1, (n_batches - b) // samples)
        if full_at is not None and b > full_at and (b - full_at) % sample_every == 0:
            rss.append(own_rss_bytes())
            pieces.append(m.n_pieces_)
    elapsed = time.perf_counter() - t0
    return {"points": n_batches * batch, "cap": M, "rss": rss, "pieces": pieces,
            "store_bytes": m._stream["store"].nbytes, "full_at": (full_at + 1) * batch, "seconds": elapsed,
            "refits": m.n_refits_}


def ingest_only(data, catalogue, n_orders, rivers=("denstream", "dbstream"), batch1=False) -> list[str]:
    """Ingest rates alone (no labels, no batch fits, no ARI): a minute where the full run
    takes an hour on a loaded box. CPU-time points/s of PCD's partial_fit (M = n/4, n/10,
    batches of 64, and with ``batch1`` batches of 1) and river's learn_one, the same shuffled
    streams, each set's median over orders, then the median over sets (as the full run's
    "points/s CPU")."""
    sizes = (64, 1) if batch1 else (64,)
    pcd_cols = [f"pcd M=n/{f} b={b}" for b in sizes for f in (4, 10)]
    cols = pcd_cols + list(rivers)
    rate = {c: [] for c in cols}
    dims = []
    lines = []
    for name, _, pre in catalogue:
        X, y = load(data, name, pre)
        dims.append(X.shape[1])
        k_true = len(np.unique(y[y > 0]))
        rows = zscored_rows(X)
        per = {c: [] for c in cols}
        for seed in range(n_orders):
            order = np.random.default_rng(seed).permutation(len(X))
            for b in sizes:
                for f in (4, 10):
                    _, r, _, _ = run_pcd_stream(X, order, max(len(X) // f, 2), b, labels=False)
                    per[f"pcd M=n/{f} b={b}"].append(r[1])
            for rv in rivers:
                _, r, _ = run_river(river_model(rv, k_true), rows, order, labels=False)
                per[rv].append(r[1])
        for c in cols:
            rate[c].append(float(np.median(per[c])))
        lines.append(f"| {name} | " + " | ".join(f"{rate[c][-1]:,.0f}" for c in cols) + " |")
        print(lines[-1], flush=True)
    med = {c: float(np.median(v)) for c, v in rate.items()}
    # the ingest target is on the sets with d <= 16
    low = [i for i, d in enumerate(dims) if d <= 16]
    med16 = {c: float(np.median([v[i] for i in low])) if low else float("nan") for c, v in rate.items()}
    head = [f"Ingest only, points/s of CPU time, median over {n_orders} order(s) per set:", "",
            "| data set | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    tail = ["| **median over sets** | " + " | ".join(f"**{med[c]:,.0f}**" for c in cols) + " |",
            f"| **median, d ≤ 16 ({len(low)} sets)** | " + " | ".join(f"**{med16[c]:,.0f}**" for c in cols) + " |",
            ""]
    for c in pcd_cols:
        beats = sum(r > max(rate[rv][i] for rv in rivers) for i, r in enumerate(rate[c]))
        tail.append(f"- {c}: " + ", ".join(f"{med[c] / med[rv]:.2f}x {rv}" for rv in rivers)
                    + f" (medians); faster than every river clusterer here on {beats} of {len(rate[c])} sets; "
                    + f"d ≤ 16: {med16[c]:,.0f} points/s, "
                    + ", ".join(f"{med16[c] / med16[rv]:.2f}x {rv}" for rv in rivers)
                    + (f"; ingest target (>= 50k points/s, d ≤ 16) {'met' if med16[c] >= 50_000 else 'missed'}"
                       if c.endswith("b=64") else ""))
    return head + lines + tail


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data")
    ap.add_argument("--sets", "--only", dest="sets", help="comma-separated data set names")
    ap.add_argument("--groups", help="comma-separated groups (nonconvex, blobs, highdim)")
    ap.add_argument("--orders", type=int, default=3, help="shuffled orders per data set (seeds 0..N-1)")
    ap.add_argument("--no-batch1", action="store_true", help="skip the one-point-at-a-time PCD streams")
    ap.add_argument("--eager", action="store_true",
                    help="also stream with labels_ read after every batch (decomposition inside the ingest time)")
    ap.add_argument("--no-river", action="store_true", help="skip river's clusterers")
    ap.add_argument("--no-memory", action="store_true", help="skip the resident-memory run")
    ap.add_argument("--memory-points", type=int, default=100_000)
    ap.add_argument("--denstream-grid", action="store_true", help="only run DenStream's settings grid")
    ap.add_argument("--ingest-only", action="store_true",
                    help="only the ingest rates (PCD b=64 and, unless --no-batch1, b=1, at n/4 and n/10, against DenStream and DBSTREAM)")
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS_stream.md")))
    args = ap.parse_args(argv)
    if args.orders < 1:
        raise SystemExit("--orders must be >= 1")
    from sklearn.metrics import adjusted_rand_score

    from classmap.core import PCD

    data = find_data_dir(args.data)
    catalogue = read_catalogue(data)
    command = " ".join(["python -m classmap.bench.stream"] + list(sys.argv[1:] if argv is None else argv))
    if args.denstream_grid:
        lines = denstream_grid(data, catalogue)
        with open(args.results, "a") as fh:
            fh.write(f"\n### DenStream settings, {time.strftime('%Y-%m-%d %H:%M')}, {machine()}\n\n"
                     f"Command: `{command}`.\n\n" + "\n".join(lines) + "\n")
        return 0
    if args.sets:
        keep = set(args.sets.split(","))
        unknown = keep - {c[0] for c in catalogue}
        if unknown:
            raise SystemExit(f"unknown data sets: {sorted(unknown)}")
        catalogue = [c for c in catalogue if c[0] in keep]
    if args.groups:
        keep = set(args.groups.split(","))
        catalogue = [c for c in catalogue if c[1] in keep]
    if args.ingest_only:
        lines = ingest_only(data, catalogue, args.orders, batch1=not args.no_batch1)
        with open(args.results, "a") as fh:
            fh.write(f"\n### Streaming ingest only, {time.strftime('%Y-%m-%d %H:%M')}, {machine()}\n\n"
                     f"Command: `{command}`.\n\n" + "\n".join(lines) + "\n")
        return 0
    configs = [(4, 64, False), (10, 64, False)] + ([] if args.no_batch1 else [(4, 1, False), (10, 1, False)])
    if args.eager:
        configs += [(4, 64, True), (10, 64, True)]
    rivers = [] if args.no_river else ["clustream", "denstream", "denstream defaults", "dbstream"]
    pcd_cols = {f"pcd M=n/{f} b={b}" + (" eager" if e else ""): (f, b, e) for f, b, e in configs}
    columns = ["batch"] + list(pcd_cols) + rivers
    # the memory runs first, in a fresh process: VmRSS then reflects the stream, not the
    # allocator's high-water mark after the data sets
    memory_lines = []
    if not args.no_memory:
        for label, sampler, d in (("yin-yang (d = 2)", yinyang_sampler, 2),
                                  ("two 16-d Gaussians", gauss16_sampler, 16)):
            mem = memory_run(sampler, MEMORY_CAP, n_points=args.memory_points)
            rss = np.array(mem["rss"]) / 2 ** 20
            half = len(rss) // 2
            memory_lines.append(
                f"Resident memory, {label}: {mem['points']:,} fresh points into PCD(max_points={mem['cap']:,}) in "
                f"batches of 64, labels read every 64 batches ({mem['refits']} relinks, "
                f"{mem['seconds']:.0f} s); cap reached after {mem['full_at']:,} points; {len(rss)} VmRSS samples "
                f"after it: first {rss[0]:.1f} MiB, min {rss.min():.1f}, max {rss.max():.1f}, last {rss[-1]:.1f} "
                f"(max - min {(rss.max() - rss.min()) * 1024:,.0f} KiB; second half {(rss[half:].max() - rss[half:].min()) * 1024:,.0f} KiB); "
                f"pieces {min(mem['pieces'])}-{max(mem['pieces'])} (at most the {mem['cap']:,} stored points); "
                f"the store's arrays {mem['store_bytes'] / 2 ** 20:.2f} MiB.")
            print(memory_lines[-1], flush=True)
        memory_lines.append("")
    ari, rate, rate_all, lookup = {}, {}, {}, {}
    orders = range(args.orders)
    print(f"{'data set':20s} " + " ".join(f"{c:>16s}" for c in columns), flush=True)
    dims = {}
    for name, group, pre in catalogue:
        X, y = load(data, name, pre)
        dims[name] = X.shape[1]
        keep = y > 0
        k_true = len(np.unique(y[keep]))
        perms = [np.random.default_rng(seed).permutation(len(X)) for seed in orders]
        ari[(name, "batch")] = [adjusted_rand_score(y[keep], PCD().fit(X).labels_[keep])]
        for col, (f, b, e) in pcd_cols.items():
            for order in perms:
                lab, r, r_all, model = run_pcd_stream(X, order, max(len(X) // f, 2), b, eager=e)
                ari.setdefault((name, col), []).append(adjusted_rand_score(y[keep], lab[keep]))
                rate.setdefault((name, col), []).append(r)
                rate_all.setdefault((name, col), []).append(r_all)
            lookup[(name, col)] = lookup_us(model, X)  # the last order's model
        rows = zscored_rows(X) if rivers else None
        for rv in rivers:
            for order in perms:
                lab, r, r_all = run_river(river_model(rv, k_true), rows, order)
                ari.setdefault((name, rv), []).append(adjusted_rand_score(y[keep], lab[keep]))
                rate.setdefault((name, rv), []).append(r)
                rate_all.setdefault((name, rv), []).append(r_all)
        print(f"{name:20s} " + " ".join(f"{np.mean(ari[(name, c)]):16.3f}" for c in columns), flush=True)

    groups = ["nonconvex", "blobs", "highdim"]
    names_in = {g: [n for n, gg, _ in catalogue if gg == g] for g in groups}
    groups = [g for g in groups if names_in[g]]
    names = [n for n, _, _ in catalogue]

    def med_rate(table, c, among=names, cpu=False):
        # each entry is (wall, CPU) points/s of one order
        return float(np.median([np.median([r[1 if cpu else 0] for r in table[(n, c)]]) for n in among]))

    lines = [f"### Streaming PCD, {time.strftime('%Y-%m-%d %H:%M')}, {machine()}", "",
             f"Command: `{command}`. Mean ARI per group (labels0, noise left out) over {args.orders} shuffled "
             f"order(s) (seeds 0-{args.orders - 1}); river fed z-scored data, CluStream given the true k, DenStream "
             f"with {DENSTREAM_SETTINGS} (`denstream defaults`: river's). points/s: ingest (partial_fit / learn_one), "
             "median over data sets of each set's median over orders, over wall-clock and over this process's CPU "
             "time (the machine is shared); with labels: ingest plus the labels of every "
             f"point at the end (predict / predict_one). Lookup: µs per state of PCD's predict in batches of "
             f"{LOOKUP_BATCH:,}, median / max over data sets.", "",
             "| method | " + " | ".join(groups) + " | points/s | points/s CPU | with labels | with labels CPU "
             "| lookup µs/state |",
             "|---|" + "---|" * (len(groups) + 5)]
    for c in columns:
        means = [float(np.mean([np.mean(ari[(n, c)]) for n in names_in[g]])) for g in groups]
        r = "" if c == "batch" else f"{med_rate(rate, c):,.0f} | {med_rate(rate, c, cpu=True):,.0f}"
        r_all = "" if c == "batch" else f"{med_rate(rate_all, c):,.0f} | {med_rate(rate_all, c, cpu=True):,.0f}"
        if c == "batch":
            r, r_all = " | ", " | "
        look = (f"{np.median([lookup[(n, c)] for n in names]):.2f} / {max(lookup[(n, c)] for n in names):.2f}"
                if c in pcd_cols else "")
        lines.append(f"| {c} | " + " | ".join(f"{v:.3f}" for v in means) + f" | {r} | {r_all} | {look} |")
    lines.append("")
    if args.orders > 1:
        lines.append("Per-order group means (non-convex first), each order's mean over the group's sets:")
        for c in columns[1:]:
            per = [[float(np.mean([ari[(n, c)][o] for n in names_in[g]])) for o in orders] for g in groups]
            lines.append(f"- {c}: " + "; ".join(f"{g} " + " / ".join(f"{v:.3f}" for v in p)
                                                   for g, p in zip(groups, per)))
        lines.append("")
    low = [n for n in names if dims[n] <= 16]
    if low:
        lines.append(f"Ingest at d ≤ 16 ({len(low)} data sets), points/s (wall; CPU), min / median: " + "; ".join(
            f"{c} {min(np.median([r[0] for r in rate[(n, c)]]) for n in low):,.0f} / {med_rate(rate, c, low):,.0f}; "
            f"{min(np.median([r[1] for r in rate[(n, c)]]) for n in low):,.0f} / {med_rate(rate, c, low, cpu=True):,.0f}"
            for c in columns if c != "batch"))
        lines.append("")
    if "dbstream" in rivers:
        ratios = "; ".join(f"{c} {med_rate(rate, c) / med_rate(rate, 'dbstream'):.2f}x ingest "
                           f"({med_rate(rate, c, cpu=True) / med_rate(rate, 'dbstream', cpu=True):.2f}x CPU), "
                           f"{med_rate(rate_all, c) / med_rate(rate_all, 'dbstream'):.2f}x with labels "
                           f"({med_rate(rate_all, c, cpu=True) / med_rate(rate_all, 'dbstream', cpu=True):.2f}x CPU)"
                           for c in pcd_cols)
        lines.append(f"Against DBSTREAM (medians above): {ratios}.")
        lines.append("")
    lines += memory_lines
    lines.append("Targets (issue 4): streaming within 0.05 of batch PCD on each group's mean; "
                 "non-convex ≥ river's best + 0.2; a higher rate than every river clusterer; ingest ≥ 50k points/s "
                 "(batches of 64, d ≤ 16); lookup ≤ 20 µs per state in batches; resident memory flat once the cap "
                 "is reached.")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    with open(args.results, "a") as fh:
        fh.write("\n" + text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
