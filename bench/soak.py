"""Soak: router, map, policy and 4 workers on the coloured maze for 10 minutes.

    .venv/bin/python -m classmap.bench.soak [--minutes 10] [--workers 4] [--out bench/soak-out]

Every `--every` seconds it samples each service's resident memory (VmRSS from
/proc, the map's refit child included) and the map's counters. At the end the
workers are stopped with SIGINT (they flush: every batch acknowledged) and their
summaries are compared with the map's per-worker counters. Verdicts: memory of
each service at the end <= 1.2 x its level after warm-up (the first quarter of
the run, at least 60 s), and zero loss (every worker's sent == applied, no gaps,
no rejects). Also reported: the refit child's share, and the ratio of the peaks
of the last and the first window after warm-up. Writes `soak.json` and
`soak.png` (rates and memory over time).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

ENV = "classmap/ColorMaze-v0"


def rss_parts(pid: int) -> tuple[int, int]:
    """Resident memory (bytes) of a process itself and of all its descendants (Linux /proc)."""
    own = descendants = 0
    stack = [(pid, True)]
    while stack:
        p, is_root = stack.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        if is_root:
                            own = int(line.split()[1]) * 1024
                        else:
                            descendants += int(line.split()[1]) * 1024
                        break
            for tid in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{tid}/children") as f:
                    stack.extend((int(c), False) for c in f.read().split())
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return own, descendants


def own_rss_bytes() -> int:
    """Resident memory (bytes) of this process alone (Linux /proc)."""
    return rss_parts(os.getpid())[0]


def rss_bytes(pid: int) -> int:
    """Resident memory of a process and its descendants (Linux /proc)."""
    return sum(rss_parts(pid))


def main(argv=None) -> int:
    from classmap.schemas import Health, MapKeys, Stats
    from classmap.services.up import free_endpoint, service_command, stop_processes
    from classmap.sim_worker.client import RemoteError, open_session, query

    p = argparse.ArgumentParser(prog="python -m classmap.bench.soak", description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--envs", type=int, default=2, help="environments per worker")
    p.add_argument("--env", default=ENV)
    p.add_argument("--every", type=float, default=5.0, help="seconds between samples")
    p.add_argument("--policy", choices=["counts", "class"], default="counts",
                   help="policy service's policy (the recorded runs used counts)")
    p.add_argument("--out", default="bench/soak-out")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    logs = os.path.join(args.out, "logs")
    os.makedirs(logs, exist_ok=True)
    endpoint = free_endpoint()
    keys = MapKeys("soak")
    procs: dict[str, subprocess.Popen] = {}

    def start(name, kind, *a):
        log = open(os.path.join(logs, f"{name}.log"), "wb")
        procs[name] = subprocess.Popen(service_command(kind, *a), stdout=log, stderr=subprocess.STDOUT,
                                       env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)

    def healthy(service):
        try:
            return query(session, keys.health(service), None, Health, timeout=1.0) is not None
        except RemoteError:
            return False

    def wait(pred, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred():
                return True
            time.sleep(0.2)
        raise SystemExit("timed out starting the services")

    samples = []
    session = None
    try:
        start("router", "router", "--listen", endpoint, "--map", "soak")
        session = open_session(endpoint)
        wait(lambda: healthy("router"), 60)
        start("map", "map", "--connect", endpoint, "--map", "soak", "--checkpoint", os.path.join(args.out, "ckpt"),
              "--checkpoint-every", "30", "--max-points-per-action", "1024")
        start("policy", "policy", "--connect", endpoint, "--map", "soak", "--name", "policy", "--policy", args.policy)
        wait(lambda: healthy("map"), 60)
        workers = [f"soak-w{i}" for i in range(args.workers)]
        for i, w in enumerate(workers):
            start(w, "worker", "--connect", endpoint, "--map", "soak", "--env", args.env, "--envs",
                  str(args.envs), "--id", w, "--seed", str(i), "--summary", os.path.join(args.out, f"{w}.json"))
        t0 = time.monotonic()
        end = t0 + args.minutes * 60
        while time.monotonic() < end:
            time.sleep(args.every)
            try:
                s = query(session, keys.stats, None, Stats, timeout=5.0)
            except RemoteError:
                s = None
            parts = {n: rss_parts(pr.pid) for n, pr in procs.items() if pr.poll() is None}
            # "rss" (what the verdict uses) counts each service with its children (the map's
            # refit process); "rss_children" says how much of it the children hold.
            row = {"t": time.monotonic() - t0,
                   "rss": {n: own + kids for n, (own, kids) in parts.items()},
                   "rss_children": {n: kids for n, (own, kids) in parts.items() if kids},
                   "dead": sorted(n for n, pr in procs.items() if pr.poll() is not None)}
            if s is not None:
                row.update(applied=s.transitions_applied, rate=s.ingest_rate, episodes=s.episodes,
                           contexts=s.n_contexts, refits=s.refits, map_memory=s.memory_bytes,
                           success=s.success_rate_last20)
            samples.append(row)
            with open(os.path.join(args.out, "samples.jsonl"), "a") as f:  # kept if we die
                f.write(json.dumps(row) + "\n")
            print(f"{row['t']:6.0f}s applied {row.get('applied')} rate {row.get('rate', 0):,.0f}/s "
                  f"contexts {row.get('contexts')} rss MB "
                  + " ".join(f"{n}={v / 1e6:.0f}" for n, v in row["rss"].items())
                  + "".join(f" ({n} children {v / 1e6:.0f})" for n, v in row["rss_children"].items()), flush=True)
        for w in workers:
            procs[w].send_signal(signal.SIGINT)
        codes = {w: procs[w].wait(120) for w in workers}
        summaries = {}
        for w in workers:
            with open(os.path.join(args.out, f"{w}.json")) as f:
                summaries[w] = json.load(f)
        # A map slower than its workers still holds queued batches when they exit (their flush
        # waits 15 s): wait, bounded, until it has applied what each one sent.
        deadline = time.monotonic() + 300
        while True:
            try:
                final = query(session, keys.stats, None, Stats, timeout=10.0)
            except RemoteError:
                final = None
            done = final is not None and all(
                w in final.workers and final.workers[w].applied_transitions >= summaries[w]["sent_transitions"]
                for w in workers)
            if done or time.monotonic() > deadline:
                break
            time.sleep(2.0)
        drain_s = 300 - (deadline - time.monotonic())
    finally:
        if session is not None:
            session.close()
        for name in ("policy", "map", "router"):  # in this order, each given 30 s
            stop_processes(procs, [name], signal.SIGTERM, timeout=30.0)
        for pr in procs.values():
            if pr.poll() is None:
                pr.kill()

    warm_t = max(60.0, 0.25 * args.minutes * 60)
    warm = [s for s in samples if s["t"] >= warm_t]
    memory = {}
    # Besides end / first sample after warm-up (the verdict), the peaks of the first and the
    # last `window_s` after warm-up: a process with a periodic job (the map's refit process
    # comes and goes) is compared at like phases there, and growth still shows.
    window_s = max(60.0, 0.2 * args.minutes * 60)
    t_end = samples[-1]["t"] if samples else 0.0
    for name in ("router", "map", "policy", *workers):
        series = [s["rss"][name] for s in warm if name in s["rss"]]
        if series:
            base = series[0]
            first = [s["rss"][name] for s in warm if name in s["rss"] and s["t"] < warm_t + window_s]
            last = [s["rss"][name] for s in warm if name in s["rss"] and s["t"] >= t_end - window_s]
            memory[name] = {"after_warmup_mb": base / 1e6, "end_mb": series[-1] / 1e6,
                            "max_mb": max(series) / 1e6, "ratio_end": series[-1] / base,
                            "ratio_max": max(series) / base,
                            "first_window_peak_mb": max(first) / 1e6, "last_window_peak_mb": max(last) / 1e6,
                            "ratio_window_peaks": max(last) / max(first)}
            kids = [s.get("rss_children", {}).get(name, 0) for s in warm if name in s["rss"]]
            if any(kids):
                memory[name]["children_after_warmup_mb"] = kids[0] / 1e6
                memory[name]["children_end_mb"] = kids[-1] / 1e6
                memory[name]["children_max_mb"] = max(kids) / 1e6
    loss = {}
    for w in workers:
        led = final.workers.get(w) if final is not None else None
        loss[w] = {"sent": summaries[w]["sent_transitions"], "applied": led.applied_transitions if led else 0,
                   "missing_batches": led.missing_batches if led else None,
                   "rejected": led.rejected if led else None, "exit_code": codes[w],
                   "all_acked": summaries[w].get("all_acked")}
    # (a worker exits 1 when its 15 s flush ends before the map acked everything; the map's
    # counters after the drain are what says whether anything was lost)
    zero_loss = all(v["sent"] == v["applied"] and v["missing_batches"] == 0 and v["rejected"] == 0
                    for v in loss.values())
    flat = all(m["ratio_end"] <= 1.2 for m in memory.values())
    zero_loss = zero_loss and final is not None
    result = {"minutes": args.minutes, "workers": args.workers, "env": args.env, "envs": args.envs,
              "map_answered_at_end": final is not None,
              "transitions_applied": final.transitions_applied if final else None,
              "episodes": final.episodes if final else None,
              "n_contexts": final.n_contexts if final else None, "refits": final.refits if final else None,
              "memory": memory, "loss": loss,
              "zero_loss": zero_loss, "memory_flat": flat, "warmup_s": warm_t, "window_s": window_s,
              "drain_s": drain_s,
              "samples": samples}
    with open(os.path.join(args.out, "soak.json"), "w") as f:
        json.dump(result, f, indent=1)
    _plot(samples, warm_t, os.path.join(args.out, "soak.png"))
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=1))
    return 0 if zero_loss and flat else 1


def plot_from_file(samples_jsonl: str, path: str, warm_t: float = 150.0) -> None:
    """Redraw the PNG from a run's samples.jsonl (e.g. after the run died)."""
    with open(samples_jsonl) as f:
        _plot([json.loads(line) for line in f if line.strip()], warm_t, path)


def _plot(samples, warm_t, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [s["t"] for s in samples]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    applied = [s.get("applied", float("nan")) for s in samples]
    rates = [(applied[i] - applied[i - 1]) / (t[i] - t[i - 1]) if i else float("nan") for i in range(len(t))]
    ax1.plot(t, rates, label="transitions applied / s (between samples)")
    ax1.plot(t, [s.get("rate", float("nan")) for s in samples], alpha=0.6, label="map's ingest_rate (5 s window)")
    ax1b = ax1.twinx()
    ax1b.plot(t, [s.get("episodes", float("nan")) for s in samples], "g--", alpha=0.6, label="episodes")
    ax1.set_ylabel("transitions / s")
    ax1b.set_ylabel("episodes (cumulative)")
    ax1.legend(loc="upper left")
    names = sorted({n for s in samples for n in s["rss"]})
    for n in names:
        ax2.plot(t, [s["rss"].get(n, float("nan")) / 1e6 for s in samples], label=n)
    for n in sorted({n for s in samples for n in s.get("rss_children", {})}):
        ax2.plot(t, [s.get("rss_children", {}).get(n, 0) / 1e6 for s in samples], ls="--",
                 label=f"{n}: its refit process (included above)")
    ax2.axvline(warm_t, color="k", ls=":", label="end of warm-up")
    ax2.set_ylabel("resident memory (MB)")
    ax2.set_xlabel("seconds")
    ax2.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
