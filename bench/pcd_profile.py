"""Where a PCD fit spends its time, stage by stage, as n grows.

    python -m classmap.bench.pcd_profile --n 10k,100k --d 8 [--device cpu|cuda] [--out FILE]

Fits PCD to Gaussian blobs (16 centres, unit spread, centres ~6 apart) and times
each stage of the fit: CHOP's growth (cut scans, and the host work around them),
the prune, the k-NN graph, reassignment, fragment repair, and the linking stages.
Each stage's line is printed as soon as it ends, so a fit stopped by a time limit
still shows where it was. The table ends with the growth exponent between sizes
(time ∝ n^a; n log n is a ≈ 1.1 over a decade).
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from classmap.core.pcd import PCD

STAGES = ("_chop", "_knn", "_reassign", "_repair", "_dissolve_light", "_connect", "_link", "_store")
# inside CHOP, timed without a line each: children's statistics, the prune's exact codes, soft splits
SUBSTAGES = ("_node_stats", "_node_exact_dl", "_soft_split_gain")


def parse_size(text: str) -> int:
    text = text.strip().lower()
    scale = {"k": 1_000, "m": 1_000_000}.get(text[-1:], 1)
    return int(float(text.rstrip("km")) * scale)


def blobs(n: int, d: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 6.0, (16, d))
    label = rng.integers(0, 16, n)
    return centres[label] + rng.normal(0.0, 1.0, (n, d)), label


class StageTimes:
    """Wraps a PCD's stage methods (on the instance only) to time them."""

    def __init__(self, model: PCD, echo):
        self.seconds: dict[str, float] = {}
        self.echo = echo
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
                    self.echo(f"    {name.strip('_'):15s} {dt:8.2f} s")
        setattr(model, name, timed)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="10k,30k,100k", help="sizes, comma-separated (k, M suffixes)")
    ap.add_argument("--d", type=int, default=8)
    ap.add_argument("--device", default="cpu", help="PCD(device=...): cpu, cuda, warp-cpu, auto")
    ap.add_argument("--n-jobs", type=int, default=-1, help="PCD(n_jobs=...) for the k-NN queries")
    ap.add_argument("--out", default=None, help="append the table (markdown) to this file")
    args = ap.parse_args(argv)
    sizes = [parse_size(x) for x in args.n.split(",") if x.strip()]

    def echo(line):
        print(line, flush=True)

    if args.device not in ("cpu",):
        # kernels load on first use: a small fit first, not timed
        PCD(device=args.device).fit(blobs(2000, args.d)[0])
    rows = []
    for n in sizes:
        X, _ = blobs(n, args.d)
        model = PCD(device=args.device, n_jobs=args.n_jobs)
        timer = StageTimes(model, echo)
        echo(f"n = {n:,}, d = {args.d}, device {args.device}")
        t0 = time.perf_counter()
        model.fit(X)
        total = time.perf_counter() - t0
        echo(f"  fit {total:.2f} s: {model.n_clusters_} clusters, {model.n_pieces_} pieces, "
             f"CHOP tree {model.chop_tree_size_} nodes, {timer.scan_rows / n:.1f} scanned rows per point")
        sec = timer.seconds
        echo(f"  inside CHOP: cut scans {timer.scan_seconds:.2f} s, child statistics "
             f"{sec.get('_node_stats', 0.0):.2f} s, prune codes {sec.get('_node_exact_dl', 0.0):.2f} s, "
             f"soft splits {sec.get('_soft_split_gain', 0.0):.2f} s")
        rows.append((n, total, dict(timer.seconds), timer.scan_seconds, timer.scan_rows / n,
                     model.n_clusters_, model.n_pieces_))
    lines = [f"\n### PCD fit by stage: {args.d}-d blobs (16 centres), device {args.device}\n",
             "| n | fit (s) | CHOP (s) | cut scans | child stats | prune codes | soft splits | k-NN (s) "
             "| reassign (s) | repair (s) | link stages (s) | store (s) | scanned rows / point | clusters "
             "| pieces | growth a |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    prev = None
    for n, total, sec, scan, rows_per, k, K in rows:
        link = sum(sec.get(s, 0.0) for s in ("_dissolve_light", "_connect", "_link"))
        grow = f"{np.log(total / prev[1]) / np.log(n / prev[0]):.2f}" if prev else ""
        lines.append(f"| {n:,} | {total:.2f} | {sec.get('_chop', 0.0):.2f} | {scan:.2f} | "
                     f"{sec.get('_node_stats', 0.0):.2f} | {sec.get('_node_exact_dl', 0.0):.2f} | "
                     f"{sec.get('_soft_split_gain', 0.0):.2f} | "
                     f"{sec.get('_knn', 0.0):.2f} | {sec.get('_reassign', 0.0):.2f} | {sec.get('_repair', 0.0):.2f} | "
                     f"{link:.2f} | {sec.get('_store', 0.0):.2f} | {rows_per:.1f} | {k} | {K} | {grow} |")
        prev = (n, total)
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "a") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
