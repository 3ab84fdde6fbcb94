"""Streaming PCD against batch PCD and river's streaming clusterers, in one run.

Every data set of the clustering benchmark is streamed in one shuffled order
(seed 0), in batches of 1 and of 64, into ``PCD(max_points=M).partial_fit`` with
M = n/4 and M = n/10. Scored: ARI of ``predict`` on all points against labels0
(noise left out), next to batch PCD on the same data, and river's CluStream
(given the true k), DenStream and DBSTREAM (defaults) fed the same stream one
point at a time. river's defaults assume unit-scale data, so river is fed
z-scored coordinates (an advantage PCD does not get). Points/s are ingest
rates (partial_fit / learn_one), the final prediction excluded; a second rate
includes it (PCD's partial_fit defers its decomposition to the next read of
labels, so ingest alone is the store's rate; ``--eager`` reads labels after every
batch instead).

    python -m classmap.bench.stream [--data DIR] [--only sipu/jain,...] [--groups nonconvex,...]
        [--no-batch1] [--eager] [--no-river] [--results FILE]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .pcd_quality import find_data_dir, load, machine, read_catalogue


def run_pcd_stream(X, order, M, batch, eager=False):
    """Labels of every point after the stream, ingest rate, rate with the final labels.

    partial_fit defers the decomposition to the next read of a fitted attribute;
    ``eager`` reads ``labels_`` after every batch (a reader that always wants
    current labels), so the decomposition runs on every batch inside the ingest time.
    """
    from classmap.core import PCD

    m = PCD(max_points=M)
    t0 = time.perf_counter()
    for s in range(0, len(order), batch):
        m.partial_fit(X[order[s:s + batch]])
        if eager and m.n_stored_points_ >= 2:
            getattr(m, "labels_", None)  # absent while too little has been seen
    t1 = time.perf_counter()
    labels = m.predict(X)
    t2 = time.perf_counter()
    return labels, len(order) / (t1 - t0), len(order) / (t2 - t0), m


def run_river(name, X, order, k_true):
    from river import cluster

    mu, sd = X.mean(0), X.std(0)
    sd[sd == 0] = 1
    Xz = (X - mu) / sd
    if name == "clustream":
        model = cluster.CluStream(n_macro_clusters=k_true, seed=0)
    elif name == "denstream":
        model = cluster.DenStream()
    else:
        model = cluster.DBSTREAM()
    rows = [dict(enumerate(x)) for x in Xz]
    t0 = time.perf_counter()
    for i in order:
        model.learn_one(rows[i])
    t1 = time.perf_counter()
    try:
        labels = np.array([model.predict_one(r) for r in rows])
    except Exception:  # a model with no cluster yet
        labels = np.zeros(len(X), dtype=int)
    t2 = time.perf_counter()
    return labels, len(order) / (t1 - t0), len(order) / (t2 - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data")
    ap.add_argument("--only", help="comma-separated data set names")
    ap.add_argument("--groups", help="comma-separated groups (nonconvex, blobs, highdim)")
    ap.add_argument("--no-batch1", action="store_true", help="skip the one-point-at-a-time PCD streams")
    ap.add_argument("--eager", action="store_true",
                    help="also stream with labels_ read after every batch (decomposition inside the ingest time)")
    ap.add_argument("--no-river", action="store_true", help="skip river's clusterers")
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    args = ap.parse_args(argv)
    from sklearn.metrics import adjusted_rand_score

    from classmap.core import PCD

    data = find_data_dir(args.data)
    catalogue = read_catalogue(data)
    if args.only:
        keep = set(args.only.split(","))
        catalogue = [c for c in catalogue if c[0] in keep]
    if args.groups:
        keep = set(args.groups.split(","))
        catalogue = [c for c in catalogue if c[1] in keep]
    configs = [(4, 64, False), (10, 64, False)] + ([] if args.no_batch1 else [(4, 1, False), (10, 1, False)])
    if args.eager:
        configs += [(4, 64, True), (10, 64, True)]
    rivers = [] if args.no_river else ["clustream", "denstream", "dbstream"]
    pcd_cols = {f"pcd M=n/{f} b={b}" + (" eager" if e else ""): (f, b, e) for f, b, e in configs}
    columns = ["batch"] + list(pcd_cols) + rivers
    ari = {}
    rate = {}
    rate_all = {}
    print(f"{'data set':20s} " + " ".join(f"{c:>16s}" for c in columns), flush=True)
    dims = {}
    for name, group, pre in catalogue:
        X, y = load(data, name, pre)
        dims[name] = X.shape[1]
        keep = y > 0
        k_true = len(np.unique(y[keep]))
        order = np.random.default_rng(0).permutation(len(X))
        ari[(name, "batch")] = adjusted_rand_score(y[keep], PCD().fit(X).labels_[keep])
        for col, (f, b, e) in pcd_cols.items():
            lab, r, r_all, _ = run_pcd_stream(X, order, max(len(X) // f, 2), b, eager=e)
            ari[(name, col)] = adjusted_rand_score(y[keep], lab[keep])
            rate[(name, col)], rate_all[(name, col)] = r, r_all
        for rv in rivers:
            lab, r, r_all = run_river(rv, X, order, k_true)
            ari[(name, rv)] = adjusted_rand_score(y[keep], lab[keep])
            rate[(name, rv)], rate_all[(name, rv)] = r, r_all
        print(f"{name:20s} " + " ".join(f"{ari[(name, c)]:16.3f}" for c in columns), flush=True)

    groups = ["nonconvex", "blobs", "highdim"]
    names_in = {g: [n for n, gg, _ in catalogue if gg == g] for g in groups}
    groups = [g for g in groups if names_in[g]]
    command = " ".join(["python -m classmap.bench.stream"] + list(sys.argv[1:] if argv is None else argv))
    lines = [f"### Streaming PCD, {time.strftime('%Y-%m-%d %H:%M')}, {machine()}", "",
             f"Command: `{command}`. Mean ARI per group (labels0, noise left out); "
             "one shuffled order (seed 0); river fed z-scored data, CluStream given the true k. "
             "points/s: ingest (partial_fit / learn_one), median over data sets; with labels: ingest "
             "plus the labels of every point at the end (predict / predict_one), median over data sets.", "",
             "| method | " + " | ".join(groups) + " | points/s | points/s with labels |",
             "|---|" + "---|" * (len(groups) + 2)]
    for c in columns:
        means = [float(np.mean([ari[(n, c)] for n in names_in[g]])) for g in groups]
        r = "" if c == "batch" else f"{np.median([rate[(n, c)] for n, _, _ in catalogue]):,.0f}"
        r_all = "" if c == "batch" else f"{np.median([rate_all[(n, c)] for n, _, _ in catalogue]):,.0f}"
        lines.append(f"| {c} | " + " | ".join(f"{v:.3f}" for v in means) + f" | {r} | {r_all} |")
    lines.append("")
    low = [n for n, _, _ in catalogue if dims[n] <= 16]
    if low:
        lines.append(f"Ingest at d ≤ 16 ({len(low)} data sets), points/s, min / median: " + "; ".join(
            f"{c} {min(rate[(n, c)] for n in low):,.0f} / {np.median([rate[(n, c)] for n in low]):,.0f}"
            for c in columns if c != "batch"))
        lines.append("")
    lines.append("Targets (issue 4): streaming within 0.05 of batch PCD on each group's mean; "
                 "non-convex ≥ river's best + 0.2; a higher rate than every river clusterer.")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    with open(args.results, "a") as fh:
        fh.write("\n" + text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
