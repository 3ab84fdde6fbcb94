"""`classmap worker`: step N environments, ask the policy for actions, publish transitions.

A worker is a client of the services exactly as a robot would be: it imports
only `classmap.schemas`, zenoh and the environments of `classmap.sim_worker`.
It declares its space, holds a liveliness token, sends numbered batches that the
map acknowledges (see `client.MapClient`), and can be started before the router
or killed at any time. Without a policy answer it acts uniformly at random (and
counts it), so learning data keeps flowing while the policy service starts.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
import time

import numpy as np


def add_arguments(p) -> None:
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--env", default="classmap/ColorMaze-v0", help="environment id")
    p.add_argument("--envs", type=int, default=4, help="environments stepped in this process")
    p.add_argument("--map", default="default", help="name of the shared map")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="run as a zenoh peer accepting direct links here, e.g. tcp/127.0.0.1:0: its act "
                        "queries reach a policy started with --listen without the router's hops")
    p.add_argument("--id", default=None, help="worker id (default: host-pid)")
    p.add_argument("--batch", type=int, default=256, help="transitions per published batch")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--mode", choices=["explore", "exploit"], default="explore")
    p.add_argument("--duration", type=float, default=0.0, help="seconds to run (0: until signalled)")
    p.add_argument("--max-transitions", type=int, default=0, help="stop after this many (0: no limit)")
    p.add_argument("--summary", default=None, help="write the final counters as JSON to this file")
    p.add_argument("--act-timeout", type=float, default=1.0, help="seconds to wait for the policy")
    p.add_argument("--drain-timeout", type=float, default=60.0,
                   help="on stop, seconds to wait for the map to acknowledge every batch sent")


def make_envs(env_id: str, num_envs: int, seed: int | None):
    """(vector env, space dict) from the sim_worker environments, or any Gymnasium id."""
    try:
        from classmap.sim_worker import describe_space, make_vector  # the maze package
    except ImportError:
        make_vector = describe_space = None
    if make_vector is not None:
        envs = make_vector(env_id, num_envs, seed=seed)
        return envs, _with_category_counts(describe_space(envs), envs)
    import gymnasium as gym

    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync")
    return envs, _describe_generic(envs)


def _with_category_counts(space: dict, envs) -> dict:
    """Fill n_categories of categorical dims from the observation bounds when not given."""
    obs = getattr(envs, "single_observation_space", None)
    high = getattr(obs, "high", None)
    dims = []
    for i, d in enumerate(space["dims"]):
        d = dict(d)
        if d.get("kind") == "categorical" and "n_categories" not in d and "categories" not in d \
                and high is not None and i < high.size and np.isfinite(high.flat[i]):
            d["n_categories"] = int(round(float(high.flat[i]))) + 1
        dims.append(d)
    return {"dims": dims, "actions": list(space["actions"])}


def _describe_generic(envs) -> dict:
    """A space for a plain Gymnasium env with a Box observation and Discrete actions."""
    import gymnasium as gym

    obs = envs.single_observation_space
    act = envs.single_action_space
    if not isinstance(obs, gym.spaces.Box) or not isinstance(act, gym.spaces.Discrete):
        raise ValueError(f"{envs.spec.id if envs.spec else envs}: need Box observations and Discrete actions")
    dims = []
    for i in range(int(np.prod(obs.shape))):
        lo, hi = float(obs.low.flat[i]), float(obs.high.flat[i])
        res = (hi - lo) / 100.0 if np.isfinite(lo) and np.isfinite(hi) and hi > lo else 0.05
        dims.append({"name": f"obs{i}", "kind": "continuous", "resolution": res})
    return {"dims": dims, "actions": [f"a{i}" for i in range(int(act.n))]}


class TransitionBuffer:
    """Collects exact <s, a, s', r, done> rows across vector steps until a batch is full."""

    def __init__(self):
        self.parts: list[tuple] = []
        self.n = 0

    def add(self, s, a, s2, r, d):
        if len(a):
            self.parts.append((s, a, s2, r, d))
            self.n += len(a)

    def take(self):
        cols = [np.concatenate(c) for c in zip(*self.parts)]
        self.parts, self.n = [], 0
        return cols


def _info_flag(infos: dict, key: str, i: int) -> bool | None:
    if key in infos and infos.get(f"_{key}", np.ones(len(infos[key]), bool))[i]:
        return bool(infos[key][i])
    return None


def run_worker(args, stop: threading.Event) -> dict:
    from classmap.schemas import DimensionSpec, EpisodeSummary, SpaceDeclaration
    from classmap.sim_worker.client import MapClient, open_session

    worker_id = args.id or f"{socket.gethostname()}-{os.getpid()}".replace("/", "-")[:64]
    envs, space_dict = make_envs(args.env, args.envs, args.seed)
    n_actions = len(space_dict["actions"])
    space = SpaceDeclaration(
        map=args.map, sender=worker_id,
        dims=[DimensionSpec(**d) for d in space_dict["dims"]], actions=list(space_dict["actions"]))
    rng = np.random.default_rng(args.seed)
    # a client waits for the router if it is not up yet; a peer connects when it comes (declare_space retries)
    session = open_session(args.connect, listen=args.listen)
    client = MapClient(session, args.map, worker_id, act_timeout_s=args.act_timeout, stop_event=stop)
    summary = {"worker": worker_id, "env": args.env}
    try:
        client.declare_space(space, timeout=float("inf") if not args.duration else max(args.duration, 5.0),
                             stop=stop)
        client.wait_for_map(timeout=30.0)
        next_step_autoreset = str(getattr(envs, "metadata", {}).get("autoreset_mode", "NextStep")).lower() \
            .replace("_", "").endswith("nextstep")
        obs, _ = envs.reset(seed=args.seed)
        N = obs.shape[0]
        skip = np.zeros(N, bool)  # envs whose next step is an autoreset (NEXT_STEP mode)
        ep_len = np.zeros(N, int)
        ep_ret = np.zeros(N, float)
        buf = TransitionBuffer()
        episodes: list = []
        decisions = random_decisions = 0
        t_end = time.monotonic() + args.duration if args.duration else float("inf")
        while not stop.is_set() and time.monotonic() < t_end:
            if args.max_transitions and client.sent_transitions + buf.n >= args.max_transitions:
                break
            actions = client.act(obs, args.mode)
            if actions is None or actions.shape != (N,):
                actions = rng.integers(n_actions, size=N)
                random_decisions += N
            decisions += N
            next_obs, rewards, terminated, truncated, infos = envs.step(actions)
            done = np.logical_or(terminated, truncated)
            final_next = next_obs
            if not next_step_autoreset and "final_obs" in infos:  # SAME_STEP: obs is already reset
                final_next = next_obs.copy()
                for i in np.flatnonzero(infos.get("_final_obs", done)):
                    final_next[i] = infos["final_obs"][i]
            keep = ~skip
            buf.add(obs[keep].copy(), np.asarray(actions)[keep].astype(np.int64),
                    final_next[keep].copy(), np.asarray(rewards, float)[keep],
                    np.asarray(terminated, bool)[keep])
            ep_len[keep] += 1
            ep_ret[keep] += np.asarray(rewards, float)[keep]
            for i in np.flatnonzero(done & keep):
                # SAME_STEP autoreset: the top-level info already belongs to the next episode's
                # reset; the finished step's info is in final_info.
                success = None
                if "final_info" in infos:
                    success = _info_flag(infos["final_info"], "is_success", i)
                if success is None:
                    success = _info_flag(infos, "is_success", i)
                if success is None:
                    success = bool(terminated[i] and rewards[i] > 0)
                episodes.append(EpisodeSummary(length=int(ep_len[i]), episode_return=float(ep_ret[i]),
                                               success=bool(success)))
                ep_len[i] = 0
                ep_ret[i] = 0.0
            skip = done.copy() if next_step_autoreset else np.zeros(N, bool)
            obs = next_obs
            if buf.n >= args.batch:
                client.send(*buf.take(), episodes=episodes)
                episodes = []
            client.maintain()
        if buf.n or episodes:
            if buf.n:
                client.send(*buf.take(), episodes=episodes)
        summary["all_acked"] = client.flush(timeout=getattr(args, "drain_timeout", 60.0))
        summary.update(decisions=decisions, random_decisions=random_decisions)
    finally:
        summary.update(sent_transitions=client.sent_transitions, sent_batches=client.sent_batches,
                       resent_batches=client.resent_batches, acked_through=client.acked_through,
                       unacked_batches=client.unacked, policy_failures=client.policy_failures)
        client.close()
        session.close()
        envs.close()
    return summary


def run(args) -> int:
    stop = threading.Event()

    def _stop(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    parent = os.environ.get("CLASSMAP_PARENT_PID")  # set by `classmap up`: stop when it is gone
    if parent:
        def _watch():
            while not stop.wait(1.0):
                if os.getppid() != int(parent):
                    stop.set()

        threading.Thread(target=_watch, name="watch-parent", daemon=True).start()
    from classmap.sim_worker.client import RemoteError

    try:
        summary = run_worker(args, stop)
    except (TimeoutError, RemoteError) as exc:
        print(f"worker error: {exc}", file=sys.stderr, flush=True)
        return 1
    line = json.dumps(summary)
    print(line, flush=True)
    if args.summary:
        tmp = args.summary + ".tmp"
        with open(tmp, "w") as f:
            f.write(line + "\n")
        os.replace(tmp, args.summary)
    return 0 if summary.get("all_acked") else 1


if __name__ == "__main__":  # `classmap worker` without importing the services
    import argparse

    from classmap.schemas.process import run_then_exit

    def _main() -> int:
        parser = argparse.ArgumentParser(prog="classmap worker")
        add_arguments(parser)
        return run(parser.parse_args())

    run_then_exit(_main)
