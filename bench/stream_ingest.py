"""Streaming ingest of the bounded PointStore and the ContextMap: rates, resident memory, lookup.

    .venv/bin/python -m classmap.bench.stream_ingest [--quick] [--repeats 3] [--out bench/RESULTS_contextmap.md]
    .venv/bin/python -m classmap.bench.stream_ingest --ab REV [--repeats 5]   # old store (git REV) vs this one

Rows:
  * PointStore.add in batches of 64 once the store is full (every added point forces
    a merge), for a maze-like transition stream (64 point-mass agents in a 10 x 10 room
    with a wall, one batch = one step of all agents, so consecutive batches are
    correlated like a real stream) at d = 4 / 9 / 16, and i.i.d. 16-d Gaussian points
    (no structure: the worst case for nearest-neighbour hubness). Best of --repeats
    timed runs, each on a fresh store filled untimed first.
  * Resident memory (VmRSS from /proc/self/status) sampled while one store ingests
    far past its cap: flat once the cap is reached means max - min stays ~0.
  * ContextMap.add (4-D point-mass state, 8 compass actions, 1,024 points per action)
    in batches of 64 and 1,024 once the stores are full, refit_every=None: "buffer only"
    (validation, encoding, buffering) and "sustained" (compression into the stores too).
  * ContextMap.refit (PCD on every action) once, then lookup of 1,024 states per call.

``--ab REV``: core/store.py at git revision REV against the working tree's, on the same
streams in alternating runs (best CPU-time rate of each over --repeats), and whether
the two final stores are identical (ids, weights, neighbour links bit for bit; means
and scatters to float64 rounding): PCD's stream shape (sipu/s1, 64-point chunks),
bench rows' maze / i.i.d. shapes, and the context map's (34-dim z, diagonal scatters,
chunks of 256, adds of 1,024; a 33-dim full-scatter variant; the services bench's
cycled batches, which the store absorbs whole).
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from classmap.bench.soak import own_rss_bytes
from classmap.core.context_map import ContextMap
from classmap.core.spaces import Dimension, StateSpace
from classmap.core.store import PointStore

COMPASS = np.array([[np.cos(a), np.sin(a)] for a in np.arange(8) * np.pi / 4])


def maze_stream(n_steps: int, n_agents: int = 64, seed: int = 0):
    """(states, actions, next_states, rewards, done), each step of all agents in order."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.5, 4.5, size=(n_agents, 2))
    vel = np.zeros((n_agents, 2))
    goal = np.array([9.0, 9.0])
    out_s, out_a, out_ns, out_r, out_d = [], [], [], [], []
    for _ in range(n_steps):
        a = rng.integers(0, 8, size=n_agents)
        new_vel = 0.8 * vel + 0.5 * COMPASS[a] + 0.01 * rng.normal(size=(n_agents, 2))
        new_pos = pos + 0.1 * new_vel
        # room walls
        out = (new_pos < 0) | (new_pos > 10)
        new_pos = np.clip(new_pos, 0, 10)
        new_vel[out] = 0.0
        # inner wall at x = 5 with a gap at 4 < y < 6
        cross = ((pos[:, 0] < 5) != (new_pos[:, 0] < 5)) & ((new_pos[:, 1] < 4) | (new_pos[:, 1] > 6))
        new_pos[cross, 0] = pos[cross, 0]
        new_vel[cross, 0] = 0.0
        reached = np.linalg.norm(new_pos - goal, axis=1) < 0.5
        out_s.append(np.c_[pos, vel])
        out_a.append(a)
        out_ns.append(np.c_[new_pos, new_vel])
        out_r.append(reached.astype(float))
        out_d.append(reached)
        pos, vel = new_pos, new_vel
        if reached.any():  # reset finished agents
            pos[reached] = rng.uniform(0.5, 4.5, size=(int(reached.sum()), 2))
            vel[reached] = 0.0
    return (np.concatenate(out_s), np.concatenate(out_a), np.concatenate(out_ns), np.concatenate(out_r),
            np.concatenate(out_d))


def maze_points(n: int, d: int, seed: int = 0) -> np.ndarray:
    """z-like points from the maze stream: [s (4), s'-s (4), r, done, 6 distance features][:d]."""
    s, a, ns, r, done = maze_stream(-(-n // 64), seed=seed)
    x, y = s[:, 0], s[:, 1]
    feats = np.c_[x, 10 - x, y, 10 - y, np.abs(x - 5), np.hypot(x - 9, y - 9)]
    Z = np.c_[s, ns - s, r, done, feats]
    return Z[:n, :d]


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def store_rate(X: np.ndarray, M: int, batch: int, repeats: int, resolution,
               absorb: bool = True) -> tuple[float, float, float]:
    """Best points/s of PointStore.add once full (wall clock and process CPU time),
    and the mean merges per added point."""
    best_wall = best_cpu = 0.0
    merges = 0.0
    for _ in range(repeats):
        store = PointStore(X.shape[1], M, resolution=resolution, absorb=absorb)
        store.add(X[:M])
        n0 = store.n_merges
        t0, c0 = time.perf_counter(), time.process_time()
        for start in range(M, len(X), batch):
            store.add(X[start:start + batch])
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        best_wall = max(best_wall, (len(X) - M) / wall)
        best_cpu = max(best_cpu, (len(X) - M) / cpu)
        merges = (store.n_merges - n0) / (len(X) - M)
        assert store.n_points == M
    return best_wall, best_cpu, merges


def merge_quality(X: np.ndarray, M: int, batch: int = 64) -> dict:
    """Ward objective (sum of own-scatter traces, eps units) of the store after the
    stream: default batched merging vs. exact one-merge-at-a-time greedy."""
    def objective(store):
        return float(np.trace(store.scatters_, axis1=1, axis2=2).sum() / 0.05 ** 2)

    out = {}
    exact = PointStore(X.shape[1], M, resolution=0.05, refresh_budget=np.inf)
    for x in X:
        exact.add(x[None])
    out["one at a time, exact"] = objective(exact)
    for budget, absorb in ((0.0, False), (2.0, False), (np.inf, False), (2.0, True)):
        store = PointStore(X.shape[1], M, resolution=0.05, refresh_budget=budget, absorb=absorb)
        for start in range(0, len(X), batch):
            store.add(X[start:start + batch])
        name = f"batches of {batch}, refresh_budget={budget:g}" + (", absorption (default)" if absorb else "")
        out[name] = objective(store)
    return out


def memory_run(X: np.ndarray, M: int, batch: int = 64, samples: int = 20) -> dict:
    store = PointStore(X.shape[1], M, resolution=0.05)
    store.add(X[:M])
    store.add(X[M:M + 50 * batch])  # warm: every temporary has been allocated once
    start = M + 50 * batch
    every = max(1, (len(X) - start) // (batch * samples))
    rss = []
    for k, s0 in enumerate(range(start, len(X), batch)):
        store.add(X[s0:s0 + batch])
        if k % every == 0:
            rss.append(own_rss_bytes())
    return {"points": len(X), "cap": M, "d": X.shape[1], "rss_first": rss[0], "rss_min": min(rss),
            "rss_max": max(rss), "rss_last": rss[-1], "store_bytes": store.nbytes, "samples": len(rss)}


def context_map_rates(n_steps: int, batches, repeats: int, M: int):
    """ContextMap.add rates once every action's store is full: buffering only (a
    buffer larger than the timed stream), and sustained (default buffer, so the
    timed window includes compressing into the stores)."""
    space = StateSpace(dims=(Dimension("x", resolution=0.05), Dimension("y", resolution=0.05),
                             Dimension("vx", resolution=0.05), Dimension("vy", resolution=0.05)),
                       actions=tuple(f"dir{k}" for k in range(8)))
    s, a, ns, r, done = maze_stream(n_steps, seed=1)
    fill = 8 * M + 8 * 1024  # every action's store full before timing
    rates = {}
    cm = None
    for mode in ("buffer only", "sustained"):
        for batch in batches:
            best_wall = best_cpu = 0.0
            for _ in range(repeats):
                flush = len(s) if mode == "buffer only" else None
                cm = ContextMap(space, max_points_per_action=M, refit_every=None, flush_size=flush)
                cm.add(s[:fill], a[:fill], ns[:fill], r[:fill], done[:fill])
                for k in range(space.n_actions):
                    cm._flush(k)
                t0, c0 = time.perf_counter(), time.process_time()
                for start in range(fill, len(s), batch):
                    sl = slice(start, start + batch)
                    cm.add(s[sl], a[sl], ns[sl], r[sl], done[sl])
                if mode == "sustained":
                    for k in range(space.n_actions):  # what is still buffered is compressed too
                        cm._flush(k)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                best_wall = max(best_wall, (len(s) - fill) / wall)
                best_cpu = max(best_cpu, (len(s) - fill) / cpu)
            rates[(mode, batch)] = (best_wall, best_cpu)
    return space, cm, rates


def maze_stream_16d(n_steps: int, n_agents: int = 256, seed: int = 0):
    """The maze stream with 16-dim states: (x, y, vx, vy) and 12 smooth functions of
    them (a sensor-like embedding: 16 dims, intrinsic dimension 4)."""
    s, a, ns, r, done = maze_stream(n_steps, n_agents=n_agents, seed=seed)

    def embed(q):
        x, y, vx, vy = q.T
        return np.c_[q, x - 5, y - 5, np.hypot(x - 9, y - 9), np.abs(x - 5), np.sin(x), np.cos(x), np.sin(y),
                     np.cos(y), vx + vy, vx - vy, np.hypot(vx, vy), np.arctan2(vy, vx + 1e-9)]
    return embed(s), a, embed(ns), r, done


def iid_stream_16d(n: int, n_actions: int, seed: int = 0):
    """bench/services.py's synthetic batches: i.i.d. N(0, 1) 16-dim states, s' = s + 0.01 noise,
    N(0, 1) rewards, 1% done (no structure: the worst case for the point stores)."""
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, 16))
    return s, rng.integers(0, n_actions, n), s + 0.01 * rng.normal(size=s.shape), rng.normal(size=n), rng.random(n) < 0.01


def target_rates(n_timed: int, repeats: int, M: int = 2048, batch: int = 256, n_actions=(4, 8)):
    """The ingest target's configuration: ContextMap.add sustained (compression
    included), batches of 256, 16-dim states, M points per action, every store full
    before timing; the point stores' absorption on and off in the same run."""
    out = []
    for stream in ("maze, 16-dim embedding", "i.i.d. Gaussian (bench/services.py)"):
        for A in n_actions:
            space = StateSpace(dims=tuple(Dimension(f"s{i}", resolution=0.05) for i in range(16)),
                               actions=tuple(f"a{k}" for k in range(A)))
            fill = A * M + A * 1024
            n = fill + n_timed
            if stream.startswith("maze"):
                s, a, ns, r, done = maze_stream_16d(-(-n // 256), seed=3)
                a = a % A
            else:
                s, a, ns, r, done = iid_stream_16d(n, A, seed=3)
            for absorb in (False, True):
                best_wall = best_cpu = 0.0
                for _ in range(repeats):
                    cm = ContextMap(space, max_points_per_action=M, refit_every=None)
                    for store in cm._stores:
                        store.absorb = absorb
                    cm.add(s[:fill], a[:fill], ns[:fill], r[:fill], done[:fill])
                    for k in range(A):
                        cm._flush(k)
                    t0, c0 = time.perf_counter(), time.process_time()
                    for start in range(fill, n, batch):
                        sl = slice(start, start + batch)
                        cm.add(s[sl], a[sl], ns[sl], r[sl], done[sl])
                    for k in range(A):
                        cm._flush(k)
                    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                    best_wall = max(best_wall, (n - fill) / wall)
                    best_cpu = max(best_cpu, (n - fill) / cpu)
                    assert max(cm.stats()["points_stored"]) <= M
                out.append((stream, A, absorb, best_wall, best_cpu))
                print(f"target {stream} A={A} absorb={absorb}: {best_wall:,.0f} transitions/s wall, "
                      f"{best_cpu:,.0f} CPU", flush=True)
    return out


def target_lines(rows, M: int = 2048) -> list[str]:
    lines = [f"\n## ContextMap.add at the target's configuration (16-dim states, batches of 256, {M:,} points "
             "per action, stores full, compression included)\n",
             "| stream | actions | absorption | transitions/s (wall) | transitions/s (CPU) |",
             "|---|---:|---|---:|---:|"]
    for stream, A, absorb, wall, cpu in rows:
        lines.append(f"| {stream} | {A} | {'on' if absorb else 'off (before)'} | {wall:,.0f} | {cpu:,.0f} |")
    return lines


def cell_occupancy(sizes=(1, 2, 4, 8, 16), blocks=(1024, 8192)) -> list[str]:
    """Why there is no grid pre-aggregation in front of the stores: distinct cells of
    side h x eps among consecutive points of one action (maze stream z, d=10, and the
    16-dim streams' z, d=34). Points per cell ~1 means a cell map saves nothing."""
    s, a, ns, r, done = maze_stream(3000, seed=1)
    z_maze = np.c_[s, ns - s, r, done][a == 0]
    eps_maze = np.r_[np.full(8, 0.05), 0.1, 0.1]
    s, a, ns, r, done = maze_stream_16d(-(-40_000 // 256), seed=3)
    z_m16 = np.c_[s, ns - s, r, done][a % 4 == 0]
    s, a, ns, r, done = iid_stream_16d(40_000, 4, seed=3)
    z_iid = np.c_[s, ns - s, r, done][a == 0]
    eps_16 = np.r_[np.full(32, 0.05), 0.1, 0.1]
    lines = ["| stream (one action's z) | d | cell side | " + " | ".join(f"points per cell, {b:,} points" for b in blocks) + " |",
             "|---|---:|---:|" + "---:|" * len(blocks)]
    for name, z, eps in (("maze (4-dim states)", z_maze, eps_maze), ("maze, 16-dim embedding", z_m16, eps_16),
                         ("i.i.d. Gaussian 16-dim", z_iid, eps_16)):
        for h in sizes:
            keys = np.floor(z / (eps * h)).astype(np.int64)
            ratios = [f"{min(b, len(keys)) / len(np.unique(keys[:b], axis=0)):.2f}" for b in blocks]
            lines.append(f"| {name} | {z.shape[1]} | {h} eps | " + " | ".join(ratios) + " |")
    return lines


def lookup_rate(cm: ContextMap, space, n_states: int = 1024, repeats: int = 20) -> float:
    rng = np.random.default_rng(2)
    states = np.c_[rng.uniform(0, 10, size=(n_states, 2)), rng.normal(0, 1.5, size=(n_states, 2))]
    cm.lookup(states)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        cm.lookup(states)
        best = min(best, time.perf_counter() - t0)
    return best / n_states


def ab_workloads() -> dict:
    """Streams for the old-vs-new store comparison: name -> store settings and points."""
    out = {}
    from classmap.bench.pcd_quality import find_data_dir

    try:
        s1 = Path(find_data_dir(None)) / "sipu" / "s1.data.gz"
    except SystemExit:  # no clustering data here: the synthetic streams only
        s1 = None
    if s1 is not None and s1.exists():
        X = np.loadtxt(s1)
        X = X[np.random.default_rng(0).permutation(len(X))]
        out["sipu/s1 (PCD stream shape), d=2, M=1,250, adds of 64"] = dict(
            X=X, d=2, M=1250, res=X[:64].std(0).mean() / 10, chunk=64, batch=64, fill=1250)
        # the small stores of bench/stream.py's typical sets (n ~ 800: M = n/4, n/10)
        for M in (200, 80):
            out[f"sipu/s1 (PCD stream shape), d=2, M={M}, adds of 256"] = dict(
                X=X, d=2, M=M, res=X[:64].std(0).mean() / 10, chunk=64, batch=256, fill=M)
    for d in (4, 9, 16):
        out[f"maze stream, d={d}, M=2,048, adds of 64"] = dict(
            X=maze_points(2048 + 12000, d), d=d, M=2048, res=0.05, chunk=256, batch=64, fill=2048)
    out["i.i.d. Gaussian, d=16, M=2,048, adds of 64"] = dict(
        X=np.random.default_rng(0).normal(size=(2048 + 8000, 16)), d=16, M=2048, res=0.05, chunk=256, batch=64,
        fill=2048)
    eps = np.r_[np.full(32, 0.05), 0.1, 0.1]
    s, a, ns, r, done = iid_stream_16d(2048 * 4 + 12000, 4, seed=3)
    Z = np.c_[s, ns - s, r, done][a == 0]
    out["context map z, i.i.d., d=34 diagonal, M=2,048, chunks of 256, adds of 1,024"] = dict(
        X=Z, d=34, M=2048, res=eps, chunk=256, batch=1024, fill=2048, scatter="diagonal")
    out["context map z, i.i.d., d=33 full, M=2,048, adds of 64"] = dict(
        X=Z[:, :33], d=33, M=2048, res=eps[:33], chunk=64, batch=64, fill=2048)
    s, a, ns, r, done = maze_stream_16d(-(-(2048 * 4 + 12000) // 256), seed=3)
    Z = np.c_[s, ns - s, r, done][a % 4 == 0]
    out["context map z, maze 16-dim, d=34 diagonal, M=2,048, chunks of 256, adds of 1,024"] = dict(
        X=Z, d=34, M=2048, res=eps, chunk=256, batch=1024, fill=2048, scatter="diagonal")
    # bench/services.py's publisher: 8 batches of 256 cycled, so the full store absorbs repeats
    rng = np.random.default_rng(3)
    zs = []
    for _ in range(8):
        st = rng.normal(size=(256, 16)).astype(np.float32)
        act = rng.integers(0, 4, 256)
        nst = st + 0.01 * rng.normal(size=st.shape).astype(np.float32)
        rew = rng.normal(size=256).astype(np.float32)
        zs.append(np.c_[st, nst - st, rew, rng.random(256) < 0.01].astype(np.float64)[act == 0])
    out["services bench's cycled batches, d=34 diagonal, M=2,048, adds of 1,024"] = dict(
        X=np.concatenate(zs * 40), d=34, M=2048, res=eps, chunk=256, batch=1024, fill=4096, scatter="diagonal")
    return out


def _store_module_at(rev: str, tmpdir: str):
    """core/store.py as it was at git revision ``rev``, imported as a sibling module."""
    root = Path(__file__).resolve().parent.parent
    text = subprocess.run(["git", "show", f"{rev}:core/store.py"], cwd=root, check=True, capture_output=True,
                          text=True).stdout
    path = Path(tmpdir) / "store_at_rev.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("classmap.core._store_at_rev", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _timed_stream(store_cls, wl):
    store = store_cls(wl["d"], wl["M"], resolution=wl["res"], chunk_size=wl["chunk"],
                      scatter=wl.get("scatter", "full"))
    X, b = wl["X"], wl["batch"]
    store.add(X[:wl["fill"]])
    c0 = time.process_time()
    for start in range(wl["fill"], len(X), b):
        store.add(X[start:start + b])
    return store, (len(X) - wl["fill"]) / (time.process_time() - c0)


def _same_store(a, b) -> str:
    sa, sb = a.to_state(), b.to_state()
    bad = [k for k in ("ids", "nn", "stale", "weights", "nn_cost", "lb") if not np.array_equal(sa[k], sb[k])]
    bad += ["next_id/n_merges"] if (sa["next_id"], sa["n_merges"]) != (sb["next_id"], sb["n_merges"]) else []
    for k in ("means", "scatters"):
        rel = np.abs(sa[k] - sb[k]).max() / max(np.abs(sa[k]).max(), 1e-300)
        if rel > 1e-12:
            bad.append(f"{k} (rel. {rel:.1e})")
    return "identical" if not bad else "DIFFERENT: " + ", ".join(bad)


def ab_main(rev: str, repeats: int) -> list[str]:
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        old = _store_module_at(rev, tmp)
        rows = []
        for name, wl in ab_workloads().items():
            best_old = best_new = 0.0
            for _ in range(repeats):  # alternate, so both see the same minutes of a shared box
                s_old, r = _timed_stream(old.PointStore, wl)
                best_old = max(best_old, r)
                s_new, r = _timed_stream(PointStore, wl)
                best_new = max(best_new, r)
            same = _same_store(s_old, s_new)
            rows.append((name, best_old, best_new, same))
            print(f"{name}: {best_old:,.0f} -> {best_new:,.0f} points/s CPU ({best_new / best_old:.2f}x), {same}",
                  flush=True)
    lines = [f"Machine: {_cpu_name()} ({os.cpu_count()} cores), Python {platform.python_version()}, numpy "
             f"{np.__version__}; load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after. Command: "
             f"`python -m classmap.bench.stream_ingest --ab {rev} --repeats {repeats}` (store full, best CPU-time "
             "rate of each over the repeats, old and new alternating)\n",
             f"| stream | {rev} points/s (CPU) | working tree points/s (CPU) | new / old | final stores |",
             "|---|---:|---:|---:|---|"]
    for name, o, n, same in rows:
        lines.append(f"| {name} | {o:,.0f} | {n:,.0f} | {n / o:.2f}x | {same} |")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=None, help="write the markdown table here")
    parser.add_argument("--machine", default=None, help="machine description for the report")
    parser.add_argument("--target-only", action="store_true",
                        help="only the ContextMap.add target rows (16-dim states, batches of 256, M=2048)")
    parser.add_argument("--cells", action="store_true",
                        help="only the cell-occupancy table (why no grid pre-aggregation)")
    parser.add_argument("--target-transitions", type=int, default=40_000,
                        help="timed transitions per target row")
    parser.add_argument("--ab", metavar="REV", default=None,
                        help="only: core/store.py at git revision REV against the working tree's")
    args = parser.parse_args(argv)
    if args.ab:
        text = "\n".join(ab_main(args.ab, args.repeats)) + "\n"
        if args.out:
            with open(args.out, "w") as fh:
                fh.write(text)
        print(text)
        return 0
    if args.cells:
        print("\n".join(cell_occupancy()))
        return 0
    if args.target_only:
        rows = target_rates(args.target_transitions, args.repeats)
        text = "\n".join([f"Machine: {args.machine or _cpu_name()}; load average {os.getloadavg()[0]:.1f}. Command: "
                          f"`python -m classmap.bench.stream_ingest --target-only --repeats {args.repeats} "
                          f"--target-transitions {args.target_transitions}`"] + target_lines(rows)) + "\n"
        if args.out:
            with open(args.out, "w") as fh:
                fh.write(text)
        print(text)
        return 0

    n_after = 4_000 if args.quick else 20_000
    caps = (512, 1024) if args.quick else (1024, 2048, 4096)
    lines = []
    load0 = os.getloadavg()[0]
    cmd = "python -m classmap.bench.stream_ingest" + (" --quick" if args.quick else "") + f" --repeats {args.repeats}"
    machine = args.machine or f"{_cpu_name()} ({os.cpu_count()} cores)"

    rows = []
    for name, d in (("maze stream", 4), ("maze stream", 9), ("maze stream", 16), ("i.i.d. Gaussian", 16)):
        for M in caps:
            n = M + n_after
            X = maze_points(n, d) if name == "maze stream" else np.random.default_rng(0).normal(size=(n, d))
            wall0, cpu0, _ = store_rate(X, M, 64, args.repeats, resolution=0.05, absorb=False)
            wall, cpu, merges = store_rate(X, M, 64, args.repeats, resolution=0.05)
            rows.append((name, d, M, wall0, cpu0, wall, cpu, merges))
            print(f"store {name} d={d} M={M}: absorption off {wall0:,.0f} points/s wall, {cpu0:,.0f} CPU; "
                  f"on {wall:,.0f} wall, {cpu:,.0f} CPU ({merges:.2f} merges/point)", flush=True)

    quality = merge_quality(maze_points(1024 + (3000 if args.quick else 8000), 9), 1024)
    print(f"merge quality: {quality}", flush=True)

    mem = memory_run(maze_points(60_000 if args.quick else 300_000, 9), 2048)
    print(f"memory: {mem}", flush=True)

    steps = 400 if args.quick else 1000
    cm_cap = 512 if args.quick else 1024
    space, cm, cm_rates = context_map_rates(steps, (64, 1024), args.repeats, cm_cap)
    for (mode, b), (wall, cpu) in cm_rates.items():
        print(f"ContextMap.add {mode} batch {b}: {wall:,.0f} transitions/s wall, {cpu:,.0f} CPU", flush=True)
    t0, c0 = time.perf_counter(), time.process_time()
    refit_error = None
    try:
        cm.refit()
    except Exception as exc:  # report, do not hide: lookup then runs on the unfitted map
        refit_error = f"{type(exc).__name__}: {exc}"
    refit_s, refit_cpu = time.perf_counter() - t0, time.process_time() - c0
    look = lookup_rate(cm, space)
    print(f"refit {refit_s:.2f} s ({refit_error or 'ok'}), contexts {cm.stats()['contexts']}, "
          f"lookup {look * 1e6:.2f} us/state", flush=True)
    target = target_rates(10_000 if args.quick else args.target_transitions, args.repeats)
    load1 = os.getloadavg()[0]

    lines.append("# Stream ingest: PointStore and ContextMap (bench/stream_ingest.py)\n")
    lines.append(f"Machine: {machine}, Python {platform.python_version()}, numpy {np.__version__}. "
                 f"Load average (1 min) {load0:.1f} before, {load1:.1f} after. Command: `{cmd}`\n")
    lines.append("## PointStore.add, batches of 64, store full (every point forces a merge)\n")
    lines.append("Rates over wall-clock time and over this process's CPU time (the machine is shared: "
                 "CPU time is what an idle core would give).\n")
    lines.append("Absorption off = the store before this change (every point inserted, merge rounds); "
                 "on = the default (a point whose Ward-cheapest stored partner is cheaper than every known "
                 "stored pair is absorbed into it: one cost row, no merge round).\n")
    lines.append("| data | d | cap M | off: points/s (wall) | off: points/s (CPU) | on: points/s (wall) "
                 "| on: points/s (CPU) | merges per point |")
    lines.append("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, d, M, wall0, cpu0, wall, cpu, merges in rows:
        lines.append(f"| {name} | {d} | {M:,} | {wall0:,.0f} | {cpu0:,.0f} | {wall:,.0f} | {cpu:,.0f} | {merges:.2f} |")
    lines.append("\n## Merge quality: Ward objective after the stream (maze stream, d=9, cap 1,024)\n")
    lines.append("Sum over stored points of their own scatter's trace in eps units (what Ward merging "
                 "minimises greedily; lower is better).\n")
    lines.append("| merging | objective | vs. one at a time |")
    lines.append("|---|---:|---:|")
    ref = quality["one at a time, exact"]
    for name, v in quality.items():
        lines.append(f"| {name} | {v:,.0f} | {v / ref:.3f} |")
    lines.append("\n## Resident memory while ingesting past the cap\n")
    lines.append(f"{mem['points']:,} maze-stream points (d={mem['d']}) into a store capped at {mem['cap']:,}; "
                 f"{mem['samples']} samples of VmRSS after the cap was reached: first {mem['rss_first'] / 2**20:.1f} MiB, "
                 f"min {mem['rss_min'] / 2**20:.1f}, max {mem['rss_max'] / 2**20:.1f}, last {mem['rss_last'] / 2**20:.1f} MiB "
                 f"(max - min = {(mem['rss_max'] - mem['rss_min']) / 2**10:.0f} KiB); the store's arrays: "
                 f"{mem['store_bytes'] / 2**20:.2f} MiB.\n")
    lines.append(f"## ContextMap (4-D point mass, 8 actions, {cm_cap:,} points per action, stores full)\n")
    lines.append("| operation | wall | CPU |")
    lines.append("|---|---:|---:|")
    for (mode, b), (wall, cpu) in cm_rates.items():
        lines.append(f"| add, batches of {b}, {mode} | {wall:,.0f} transitions/s | {cpu:,.0f} transitions/s |")
    lines.append(f"| refit (PCD on 8 x {cm_cap:,} weighted points) | {refit_s:.2f} s | {refit_cpu:.2f} s"
                 f"{' - FAILED: ' + refit_error if refit_error else ''} |")
    lines.append(f"| lookup, 1,024 states per call | {look * 1e6:.2f} us/state | |")
    lines.append(f"\nContexts per action after the refit: {cm.stats()['contexts']}.")
    lines.extend(target_lines(target))
    lines.append("""
## Reading it

- Absorption (default once a store is full): each new point gets one cost row against the
  stored points; if its Ward-cheapest partner is cheaper than every known stored pair (so
  sequential Ward would merge it there first), its statistics are summed into that partner
  (Chan's update about the partner's mean, float64) with no merge round; the rest take the
  path below. It absorbs 30-90% of points (fewest on the correlated maze streams, where the
  cheapest stored pair is often two recent light points) and lowers the Ward objective.
- PointStore pair search: each stored point keeps its Ward-cheapest partner; a batch costs one
  float32 cost row (one augmented GEMM + one division) against all m stored points per new
  point, per merged point and per refreshed stale link (about 4 rows per point at the default
  refresh_budget=2), so a point costs O(m d): the rate falls with the cap, never with the
  stream's length. Ward's reducibility means a merge only invalidates the partners of points
  that pointed at the merged pair; those keep a lower bound and are recomputed lazily.
- i.i.d. Gaussian points in 16-d are the worst case (all distances alike, so new light points
  are everyone's cheapest partner and each merge orphans many points); transition streams have
  a low intrinsic dimension.
- Batched merging (cheapest reciprocal pairs together) against one merge at a time: see the
  merge-quality table (3-6% at m=500 in tests/test_store.py, 20% when a batch is as large as
  the cap).
- ContextMap.add itself only validates, encodes and buffers; the sustained rate is bounded by
  compressing into the per-action stores (the rate of the store rows above at d=10). Actions
  have independent stores, so compression parallelises over actions (processes or threads).
- Memory: every array is preallocated at cap + chunk size; the scratch cost buffers are reused.
""")
    text = "\n".join(lines) + "\n"
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
