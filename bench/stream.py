"""Streaming PCD against batch PCD and river's streaming clusterers, in one run.

Every data set of the clustering benchmark is streamed in one shuffled order
(seed 0), in batches of 1 and of 64, into ``PCD(max_points=M).partial_fit`` with
M = n/4 and M = n/10. Scored: ARI of ``predict`` on all points against labels0
(noise left out), next to batch PCD on the same data, and river's CluStream
(given the true k), DenStream and DBSTREAM (defaults) fed the same stream one
point at a time. river's defaults assume unit-scale data, so river is fed
z-scored coordinates (an advantage PCD does not get). Points/s are ingest
rates (partial_fit / learn_one), the final prediction excluded.

    python -m classmap.bench.stream [--data DIR] [--only sipu/jain,...] [--no-batch1]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .pcd_quality import find_data_dir, load, machine, read_catalogue


def run_pcd_stream(X, order, M, batch):
    from classmap.core import PCD

    m = PCD(max_points=M)
    t0 = time.perf_counter()
    for s in range(0, len(order), batch):
        m.partial_fit(X[order[s:s + batch]])
    dt = time.perf_counter() - t0
    return m.predict(X), len(order) / dt, m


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
    dt = time.perf_counter() - t0
    try:
        labels = np.array([model.predict_one(r) for r in rows])
    except Exception:  # a model with no cluster yet
        labels = np.zeros(len(X), dtype=int)
    return labels, len(order) / dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data")
    ap.add_argument("--only", help="comma-separated data set names")
    ap.add_argument("--no-batch1", action="store_true", help="skip the one-point-at-a-time PCD streams")
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    args = ap.parse_args(argv)
    from sklearn.metrics import adjusted_rand_score

    from classmap.core import PCD

    data = find_data_dir(args.data)
    catalogue = read_catalogue(data)
    if args.only:
        keep = set(args.only.split(","))
        catalogue = [c for c in catalogue if c[0] in keep]
    configs = [(4, 64), (10, 64)] + ([] if args.no_batch1 else [(4, 1), (10, 1)])
    columns = ["batch"] + [f"pcd M=n/{f} b={b}" for f, b in configs] + ["clustream", "denstream", "dbstream"]
    ari = {}
    rate = {}
    print(f"{'data set':20s} " + " ".join(f"{c:>16s}" for c in columns), flush=True)
    for name, group, pre in catalogue:
        X, y = load(data, name, pre)
        keep = y > 0
        k_true = len(np.unique(y[keep]))
        order = np.random.default_rng(0).permutation(len(X))
        ari[(name, "batch")] = adjusted_rand_score(y[keep], PCD().fit(X).labels_[keep])
        for f, b in configs:
            lab, r, _ = run_pcd_stream(X, order, max(len(X) // f, 2), b)
            col = f"pcd M=n/{f} b={b}"
            ari[(name, col)] = adjusted_rand_score(y[keep], lab[keep])
            rate[(name, col)] = r
        for rv in ("clustream", "denstream", "dbstream"):
            lab, r = run_river(rv, X, order, k_true)
            ari[(name, rv)] = adjusted_rand_score(y[keep], lab[keep])
            rate[(name, rv)] = r
        print(f"{name:20s} " + " ".join(f"{ari[(name, c)]:16.3f}" for c in columns), flush=True)

    groups = ["nonconvex", "blobs", "highdim"]
    names_in = {g: [n for n, gg, _ in catalogue if gg == g] for g in groups}
    groups = [g for g in groups if names_in[g]]
    lines = [f"### Streaming PCD, {time.strftime('%Y-%m-%d')}, {machine()}", "",
             "Command: `python -m classmap.bench.stream`. Mean ARI per group (labels0, noise left out); "
             "one shuffled order (seed 0); river fed z-scored data, CluStream given the true k. "
             "Rate: points/s of ingest, median over data sets.", "",
             "| method | " + " | ".join(groups) + " | points/s |", "|---|" + "---|" * (len(groups) + 1)]
    for c in columns:
        means = [float(np.mean([ari[(n, c)] for n in names_in[g]])) for g in groups]
        r = "" if c == "batch" else f"{np.median([rate[(n, c)] for n, _, _ in catalogue]):,.0f}"
        lines.append(f"| {c} | " + " | ".join(f"{v:.3f}" for v in means) + f" | {r} |")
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
