"""Where a device fit's CHOP levels go: per level, its nodes, its rows and its wall time.

    python -m classmap.bench.pcd_levels --n 1M --d 16 --device cuda --out levels.md

A fit of the profile's Gaussian blobs (bench/pcd_profile.blobs) with `PCD._grow_level_on_device` and
`PCD._decide_splits` timed around; the table groups the levels by their rows. On the blob benchmark most
levels are sliver peels: the same nodes, each losing a few points a level (bench/RESULTS_gpu.md, session 11).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from classmap.bench.pcd_profile import blobs, parse_size
from classmap.core import PCD
from classmap.core import pcd as pcd_module


def profile_levels(n: int, d: int, device: str) -> dict:
    """Fit n x d blobs on ``device`` (a warp device: "cuda" or "warp-cpu") and time every CHOP level."""
    PCD(device=device).fit(blobs(2000, d)[0])  # kernels built, untimed
    X, _ = blobs(n, d)
    levels, waves = [], []
    grow, decide = pcd_module.PCD._grow_level_on_device, pcd_module.PCD._decide_splits

    def timed_grow(self, splittable, *args, **kwargs):
        t = time.perf_counter()
        out = grow(self, splittable, *args, **kwargs)
        levels.append((len(splittable), int(sum(len(nd.idx) for nd in splittable)), time.perf_counter() - t))
        return out

    def timed_decide(self, nodes, *args, **kwargs):
        t = time.perf_counter()
        out = decide(self, nodes, *args, **kwargs)
        waves.append((len(nodes), time.perf_counter() - t))
        return out

    pcd_module.PCD._grow_level_on_device, pcd_module.PCD._decide_splits = timed_grow, timed_decide
    try:
        model = PCD(device=device)
        t = time.perf_counter()
        model.fit(X)
        fit_s = time.perf_counter() - t
    finally:
        pcd_module.PCD._grow_level_on_device, pcd_module.PCD._decide_splits = grow, decide
    return {"n": n, "d": d, "device": device, "fit_s": fit_s, "pieces": int(model.n_pieces_),
            "levels": levels, "waves": waves}


def table(res: dict) -> str:
    lv = res["levels"]
    rows = np.array([r for _, r, _ in lv], dtype=float)
    secs = np.array([s for _, _, s in lv], dtype=float)
    lines = [f"fit {res['n']:,} x {res['d']} on {res['device']}: {res['fit_s']:.2f} s, {res['pieces']} pieces, "
             f"{len(lv)} device levels {secs.sum():.2f} s, split decisions {sum(s for _, s in res['waves']):.2f} s "
             f"in {len(res['waves'])} waves", "",
             "| level rows | levels | seconds | mean ms per level |", "|---|---|---|---|"]
    for lo, hi in ((0, 1e4), (1e4, 1e5), (1e5, 1e6), (1e6, np.inf)):
        sel = (rows >= lo) & (rows < hi)
        if sel.any():
            lines.append(f"| {lo:,.0f}-{hi:,.0f} | {int(sel.sum())} | {secs[sel].sum():.3f} | "
                         f"{1e3 * secs[sel].mean():.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="classmap.bench.pcd_levels", description=__doc__.splitlines()[0])
    p.add_argument("--n", default="200k", help="points (k, M suffixes)")
    p.add_argument("--d", type=int, default=16)
    p.add_argument("--device", default="cuda", choices=["cuda", "warp-cpu"])
    p.add_argument("--out", default=None, help="append the table (markdown) to this file")
    p.add_argument("--json", default=None, help="write every level's (nodes, rows, seconds) to this file")
    args = p.parse_args(argv)
    res = profile_levels(parse_size(args.n), args.d, args.device)
    text = table(res)
    print(text, flush=True)
    if args.out:
        with open(args.out, "a") as f:
            f.write(text + "\n\n")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
