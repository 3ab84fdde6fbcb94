"""`classmap up`: the embedded default, everything on this machine.

Starts a router, the context-map service, the policy service and N sim workers
as separate processes, prints live progress (transitions/s, contexts, episodes,
success rate), stops cleanly on Ctrl-C or after `--duration` (workers first, so
their last batches are acknowledged, then policy, map, router), and writes a
report folder: report.json (numbers), summary.txt, learning_curve.png and
contexts.png (the contexts of sampled states over the maze). The summary states
transitions sent (by the workers), applied (by the map) and lost.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

MODULES = {
    "router": "classmap.services.router",
    "map": "classmap.services.map_service",
    "policy": "classmap.services.policy_service",
    "worker": "classmap.sim_worker.worker",
}


def add_arguments(p) -> None:
    p.add_argument("--workers", type=int, default=2, help="sim worker processes")
    p.add_argument("--env", default="PointMaze_UMaze-v3", help="environment id for every worker")
    p.add_argument("--envs", type=int, default=4, help="environments per worker")
    p.add_argument("--duration", type=float, default=0.0, help="seconds to run (0: until Ctrl-C)")
    p.add_argument("--listen", default=None, help="router endpoint (default: a free 127.0.0.1 port)")
    p.add_argument("--map", default="default")
    p.add_argument("--report", default=None, help="report folder (default: ./classmap-report-<time>)")
    p.add_argument("--checkpoint", default=None, help="map checkpoint folder (default: report/checkpoint)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--refit-every", type=float, default=2.0, help="seconds between background refits")
    p.add_argument("--max-points-per-action", type=int, default=512,
                   help="map memory cap per action (smaller refits faster on few cores)")
    p.add_argument("--progress-every", type=float, default=1.0)
    p.add_argument("--drain-timeout", type=float, default=120.0,
                   help="on stop, seconds the workers wait for the map to apply what they sent")
    p.add_argument("--policy", choices=["counts", "class"], default="class",
                   help="policy service's policy: class (the CLASS agent) or counts (counts over the map's signatures)")
    p.add_argument("--quiet", action="store_true", help="no live progress lines")
    p.add_argument("--class-param", action="append", default=[], metavar="NAME=VALUE",
                   help="ClassAgent keyword for the class policy (repeatable, VALUE is JSON); without any, the "
                        "policy takes a robot's pose settings where the env declares x, y, cos_theta, sin_theta")


def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def peer_listen(router_endpoint: str) -> list[str]:
    """`--listen` for the policy and the workers that `up` starts beside a tcp router: zenoh peers
    on the router's host and a free port, linked to each other directly (an act query then skips
    the router's two hops); [] (clients) for any other router endpoint (tls/, with its rules)."""
    proto, _, address = router_endpoint.partition("/")
    host = address.rpartition(":")[0]
    if proto != "tcp" or not host:
        return []
    return ["--listen", f"tcp/{host}:0"]


def policy_params(args) -> list[str]:
    """The user's --class-param options, for the policy service (which picks a robot's pose settings
    from the declared space by itself: core.agent.settings_for_dims)."""
    out = []
    for item in args.class_param:
        out += ["--class-param", item]
    return out


def service_command(kind: str, *args: str) -> list[str]:
    """argv that runs one service process (module entry points avoid importing all subcommands)."""
    return [sys.executable, "-m", MODULES[kind], *args]


def stop_processes(procs: dict, names, sig=signal.SIGINT, timeout: float = 15.0) -> None:
    """Signal the named processes of `procs` (absent names skipped), wait up to
    `timeout` s for all of them together, and kill whichever is still running."""
    names = [n for n in names if procs.get(n) is not None]
    for n in names:
        if procs[n].poll() is None:
            procs[n].send_signal(sig)
    deadline = time.monotonic() + timeout
    for n in names:
        p = procs[n]
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


class Fleet:
    """The processes of one `up`, each in its own session so Ctrl-C reaches only us."""

    def __init__(self, log_dir: str):
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}
        os.makedirs(log_dir, exist_ok=True)

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(os.path.join(self.log_dir, f"{name}.log"), "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg", CLASSMAP_PARENT_PID=str(os.getpid()))
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
        log.close()
        self.procs[name] = proc
        return proc

    def stop(self, names, sig=signal.SIGINT, timeout: float = 15.0) -> None:
        stop_processes(self.procs, names, sig, timeout)

    def stop_all(self) -> None:
        workers = [n for n in self.procs if n.startswith("worker")]
        self.stop(workers, signal.SIGINT, timeout=20.0)
        self.stop(["policy"], signal.SIGTERM)
        self.stop(["map"], signal.SIGTERM, timeout=30.0)
        self.stop(["router"], signal.SIGTERM)


def wait_for_health(session, keys, service: str, timeout: float, procs=()) -> bool:
    from classmap.schemas import Health
    from classmap.sim_worker.client import RemoteError, query

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for p in procs:
            if p.poll() is not None:
                return False
        try:
            h = query(session, keys.health(service), None, Health, timeout=1.0)
        except RemoteError:
            h = None
        if h is not None and h.ready:
            return True
        time.sleep(0.1)
    return False


def progress_line(stats, t: float, live: int) -> str:
    sr = "-" if stats.success_rate_last20 is None else f"{stats.success_rate_last20:.0%}"
    return (f"[{t:6.1f}s] {stats.ingest_rate:9,.0f} transitions/s  applied {stats.transitions_applied:>9,}  "
            f"contexts {stats.n_contexts:>4}  v{stats.version:<3} episodes {stats.episodes:>5}  "
            f"success(20) {sr:>4}  workers {live}  rejected {stats.rejected_total}")


def _maze_for(env_id: str):
    try:
        from classmap.sim_worker import get_maze
    except ImportError:
        return None
    low = env_id.lower()
    for key in ("umaze", "medium", "large", "labyrinth", "open"):
        if key in low:
            try:
                return get_maze(key)
            except Exception:  # noqa: BLE001 - a plot without walls is still a plot
                return None
    if "colormaze" in low:
        try:
            return get_maze("labyrinth")
        except Exception:  # noqa: BLE001
            return None
    return None


def write_plots(report_dir: str, stats, snapshot, lookup, env_id: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np
    from matplotlib.figure import Figure

    written = []
    fig = Figure(figsize=(6, 3.5), dpi=100)
    ax = fig.add_subplot(111)
    curve = np.asarray(stats.learning_curve, float).reshape(-1, 3)
    if len(curve):
        ax.plot(curve[:, 0], curve[:, 2], color="tab:blue")
    ax.set_xlabel("transitions applied")
    ax.set_ylabel("success rate, last 20 episodes")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"{env_id}: {stats.episodes} episodes")
    fig.tight_layout()
    path = os.path.join(report_dir, "learning_curve.png")
    fig.savefig(path)
    written.append(path)

    if snapshot is not None and lookup is not None and len(snapshot.sample_states):
        fig = Figure(figsize=(6, 5), dpi=100)
        ax = fig.add_subplot(111)
        maze = _maze_for(env_id)
        if maze is not None:
            try:
                from classmap.sim_worker.render import draw_maze

                draw_maze(ax, maze)
            except Exception:  # noqa: BLE001
                pass
        xy = snapshot.sample_states[:, :2]
        sig = lookup.signatures
        _, codes = np.unique(sig, return_inverse=True)
        ax.scatter(xy[:, 0], xy[:, 1], c=codes, cmap="tab20", s=4, alpha=0.8)
        names = [d.name for d in snapshot.space.dims[:2]]
        ax.set_xlabel(names[0])
        if len(names) > 1:
            ax.set_ylabel(names[1])
        ax.set_title(f"abstract states (signatures) of {len(xy)} sampled states: "
                     f"{len(np.unique(sig))} distinct, map v{snapshot.version}", fontsize=8)
        fig.tight_layout()
        path = os.path.join(report_dir, "contexts.png")
        fig.savefig(path)
        written.append(path)
    return written


def run(args) -> int:
    import numpy as np

    from classmap.schemas import LookupReply, LookupRequest, MapKeys, SnapshotReply, Stats, encode
    from classmap.sim_worker.client import RemoteError, open_session, query

    from .status import live_workers

    if args.workers < 0:
        print("error: --workers must be >= 0", file=sys.stderr)
        return 2
    if args.class_param:
        if args.policy != "class":
            print("error: --class-param is for --policy class", file=sys.stderr)
            return 2
        from classmap.core.agent import ClassPolicy, params_from_strings

        try:
            ClassPolicy(2, **params_from_strings(args.class_param))
        except (TypeError, ValueError) as exc:
            print(f"error: --class-param: {exc}", file=sys.stderr)
            return 2
    report_dir = os.path.abspath(args.report or f"classmap-report-{time.strftime('%Y%m%d-%H%M%S')}")
    os.makedirs(report_dir, exist_ok=True)
    ckpt = args.checkpoint or os.path.join(report_dir, "checkpoint")
    endpoint = args.listen or free_endpoint()
    keys = MapKeys(args.map)
    fleet = Fleet(os.path.join(report_dir, "logs"))
    stop = {"now": False}

    def _sigint(signum, frame):
        stop["now"] = True

    old = signal.signal(signal.SIGINT, _sigint)
    signal.signal(signal.SIGTERM, _sigint)
    session = None
    t0 = time.monotonic()
    worker_summaries = {}
    base_applied: dict = {}
    try:
        fleet.start("router", service_command("router", "--listen", endpoint, "--map", args.map))
        session = open_session(endpoint)
        if not wait_for_health(session, keys, "router", 30.0, [fleet.procs["router"]]):
            print(f"error: the router did not come up on {endpoint} (see {fleet.log_dir}/router.log)",
                  file=sys.stderr)
            return 1
        fleet.start("map", service_command("map", "--connect", endpoint, "--map", args.map,
                                           "--checkpoint", ckpt, "--refit-every", str(args.refit_every),
                                           "--max-points-per-action", str(args.max_points_per_action),
                                           # a first refit of a few hundred points finds nothing
                                           "--refit-min-new", "2048",
                                           "--seed", str(args.seed)))
        fleet.start("policy", service_command("policy", "--connect", endpoint, "--map", args.map,
                                              "--name", "policy", "--seed", str(args.seed),
                                              "--policy", args.policy, *peer_listen(endpoint),
                                              "--checkpoint", ckpt, *policy_params(args)))
        if not wait_for_health(session, keys, "map", 60.0, [fleet.procs["map"]]):
            print(f"error: the map service did not come up (see {fleet.log_dir}/map.log)", file=sys.stderr)
            return 1
        # With a reused --checkpoint the map already counts earlier runs: report this run only.
        baseline = query(session, keys.stats, None, Stats, timeout=10.0)
        base_applied = {w: v.applied_transitions for w, v in (baseline.workers.items() if baseline else [])}
        summaries = {}
        for i in range(args.workers):
            name = f"worker-{i}"
            summaries[name] = os.path.join(report_dir, f"{name}.json")
            fleet.start(name, service_command(
                "worker", "--connect", endpoint, "--map", args.map, "--env", args.env,
                "--envs", str(args.envs), "--id", name, "--seed", str(args.seed + 1000 * i), *peer_listen(endpoint),
                "--summary", summaries[name], "--drain-timeout", str(args.drain_timeout)))
        print(f"classmap up: router {endpoint}, map '{args.map}', {args.workers} workers on {args.env}; "
              f"report in {report_dir}", flush=True)
        next_print = time.monotonic()
        t0 = time.monotonic()  # --duration counts from here: services up, workers launched
        while not stop["now"]:
            now = time.monotonic()
            if args.duration and now - t0 >= args.duration:
                break
            if now >= next_print:
                next_print = now + args.progress_every
                try:
                    stats = query(session, keys.stats, None, Stats, timeout=2.0)
                except RemoteError:
                    stats = None
                if stats is not None and not args.quiet:
                    live = len(live_workers(session, keys, timeout=1.0))
                    print(progress_line(stats, now - t0, live), flush=True)
            if fleet.procs["map"].poll() is not None:
                print("error: the map service exited (see its log)", file=sys.stderr)
                break
            time.sleep(0.05)
        # Workers first: they stop stepping, then wait (up to --drain-timeout) until
        # the map has applied and acknowledged every batch they sent.
        if not args.quiet:
            print(f"stopping: workers drain what the map has not applied yet (up to {args.drain_timeout:.0f} s)",
                  flush=True)
        fleet.stop([n for n in fleet.procs if n.startswith("worker")], signal.SIGINT,
                   timeout=args.drain_timeout + 15.0)
        for name, path in summaries.items():
            try:
                with open(path) as f:
                    worker_summaries[name] = json.loads(f.read())
            except (OSError, ValueError):
                worker_summaries[name] = None
        stats = query(session, keys.stats, None, Stats, timeout=5.0)
        snapshot = lookup = None
        try:
            snapshot = query(session, keys.snapshot, None, SnapshotReply, timeout=10.0)
            if snapshot is not None and len(snapshot.sample_states):
                lookup = query(session, keys.lookup,
                               encode(LookupRequest(states=np.asarray(snapshot.sample_states, float))),
                               LookupReply, timeout=30.0)
        except RemoteError:
            pass
    finally:
        if session is not None:
            session.close()
        fleet.stop_all()
        signal.signal(signal.SIGINT, old)

    if stats is None:
        print("error: no final stats from the map service", file=sys.stderr)
        return 1
    sent = 0
    applied = 0
    per_worker = {}
    for name in sorted(worker_summaries):
        ws = worker_summaries.get(name) or {}
        ms = stats.workers.get(name)
        w_applied = (ms.applied_transitions if ms else 0) - base_applied.get(name, 0)
        w_sent = ws.get("sent_transitions", w_applied)
        per_worker[name] = {"sent": w_sent, "applied": w_applied, "lost": w_sent - w_applied,
                            "duplicates": ms.duplicate_batches if ms else 0,
                            "rejected": ms.rejected if ms else 0,
                            "resent_batches": ws.get("resent_batches"),
                            "random_decisions": ws.get("random_decisions"),
                            "decisions": ws.get("decisions")}
        sent += w_sent
        applied += w_applied
    report = {
        "env": args.env, "workers": args.workers, "envs_per_worker": args.envs,
        "duration_s": time.monotonic() - t0, "endpoint": endpoint, "map": args.map,
        "transitions_sent": sent, "transitions_applied": applied, "transitions_lost": sent - applied,
        "rejected": stats.rejected_total, "episodes": stats.episodes,
        "success_rate_last20": stats.success_rate_last20, "contexts": stats.n_contexts,
        "contexts_per_action": stats.contexts_per_action, "map_version": stats.version,
        "refits": stats.refits, "memory_bytes": stats.memory_bytes, "per_worker": per_worker,
        "learning_curve": stats.learning_curve,
        "pids": {name: p.pid for name, p in fleet.procs.items()},
    }
    plots = write_plots(report_dir, stats, snapshot, lookup, args.env)
    report["plots"] = [os.path.basename(p) for p in plots]
    with open(os.path.join(report_dir, "report.json"), "w") as f:
        json.dump(report, f, indent=1)
    sr = "-" if stats.success_rate_last20 is None else f"{stats.success_rate_last20:.0%}"
    summary = (
        f"classmap up: {args.workers} workers x {args.envs} envs of {args.env}, "
        f"{report['duration_s']:.0f} s\n"
        f"transitions sent {sent:,}, applied {applied:,}, lost {sent - applied:,} "
        f"(rejected messages {stats.rejected_total})\n"
        f"episodes {stats.episodes}, success rate of the last 20: {sr}; contexts {stats.n_contexts} "
        f"{stats.contexts_per_action}, map version {stats.version} after {stats.refits} refits\n"
        f"report: {report_dir} ({', '.join(report['plots'] + ['report.json'])})")
    with open(os.path.join(report_dir, "summary.txt"), "w") as f:
        f.write(summary + "\n")
    print(summary, flush=True)
    return 0 if sent == applied else 1


if __name__ == "__main__":
    from classmap.services.cli import console_main

    console_main(["up", *sys.argv[1:]])
