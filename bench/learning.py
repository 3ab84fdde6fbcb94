"""The learning benchmark: CLASS against the baselines, every agent in one run, same protocol.

Protocol (docs: ../shared/design/learning.md): PointMaze_UMaze-v3 (3,1)->(1,1) and
PointMaze_Medium-v3 (1,1)->(6,6) through classmap.sim_worker's adapter (8 compass actions, each
held 5 simulator steps, sparse reward 1 within 0.45 m of the goal, the episode ends there; horizon
300 / 600 simulator steps), and the coloured mazes (classmap/ColorMazeMacro_UMaze-v0 and _Medium-v0,
same cells: a wheeled robot with 4 macro-actions of 2 s = 200 simulator steps, horizon 150 / 300
actions; CLASS models the pose, see class_settings). "Env steps" are simulator steps
(sim_steps_per_action per action).

Per (env, agent, seed): train episode after episode until the success rate of the last 20 training
episodes first reaches 80% (a full window of 20 episodes is required) or the env-step budget runs
out; record the env steps and episodes at that moment, then the greedy policy's success over 100
fresh episodes (other seeds), and memory (contexts, or table entries / parameters).
Goal-less exploration (--coverage): maze cells visited after 20k env steps by CLASS's exploration
mode and by a random walk, under two protocols (--coverage-protocols): "episodic" (training's episodes:
its horizon, a reset to the start at each end) and "one-life" (one episode of 20k env steps from the
start, as a robot exploring without a goal lives; on the corridor maze a hand-steered policy covers
about 52 of its 71 cells in one 1,000-step episode, so the episodic protocol bounds every agent there).

    .venv/bin/python -m classmap.bench.learning --envs umaze medium --seeds 5 --jobs 2 \\
        --log /tmp/learning.log --json
    .venv/bin/python -m classmap.bench.learning --envs umaze --agents class rmax1 --seeds 3

Writes learning curves (PNG, --plot-dir) and appends a table to bench/RESULTS_learning.md
(--results, with the machine); --json prints every run as JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import deque
from datetime import datetime, timezone

import numpy as np

ENV_ALIASES = {
    "umaze": "PointMaze_UMaze-v3",
    "medium": "PointMaze_Medium-v3",
    "color-umaze": "classmap/ColorMazeMacro_UMaze-v0",
    "color-medium": "classmap/ColorMazeMacro_Medium-v0",
    "large": "PointMaze_Large-v3",
    "corridor": "PointMaze_Large-v3",  # its own map (ENV_KWARGS): a 13 x 13 serpentine corridor
    "corridor21": "PointMaze_Large-v3",  # a 21 x 21 serpentine corridor (199 cells)
}


def serpentine_maze(size: int = 13) -> list[list[int]]:
    """A size x size PointMaze map (1 = wall, outer wall included) of one corridor winding through the
    odd rows, joined at alternate ends: (size - 2) / 2 rows of size - 2 cells. The goal-less measurement's
    maze: at 13 x 13 a random walk visits ~31% of its 71 cells in 20k env steps (PointMaze Medium and
    Large: 88% / 75%), so visiting twice a random walk's cells is possible there."""
    if size < 5 or size % 2 == 0:
        raise ValueError(f"size must be odd and >= 5, got {size!r}")
    maze = [[1] * size for _ in range(size)]
    rows = list(range(1, size - 1, 2))
    for k, r in enumerate(rows):
        maze[r][1:size - 1] = [0] * (size - 2)
        if k + 1 < len(rows):
            maze[r + 1][size - 2 if k % 2 == 0 else 1] = 0
    return maze


def _serpentine_end(size: int) -> tuple[int, int]:
    n_rows = len(range(1, size - 1, 2))
    return size - 2, (1 if n_rows % 2 == 0 else size - 2)


CORRIDOR_SIZE = 13
# Reset options of aliases whose adapter has no protocol cells (PointMaze_Large: classmap's benchmark cells;
# the corridor: its two ends).
ENV_OPTIONS = {"large": {"reset_cell": (1, 1), "goal_cell": (7, 10)},
               "corridor": {"reset_cell": (1, 1), "goal_cell": _serpentine_end(CORRIDOR_SIZE)},
               "corridor21": {"reset_cell": (1, 1), "goal_cell": _serpentine_end(21)}}
# gym.make keywords of aliases built from a PointMaze id with a map of their own. Horizon 1,000 simulator
# steps (200 actions): PointMaze_Large's 800, a little more for the longer way.
# corridor21: the one-life protocol's maze (on the 13 x 13 one a random walk of one 20k-step life visits
# about half of the 71 cells, so twice its cells cannot be visited there).
ENV_KWARGS = {"corridor": {"maze_map": serpentine_maze(CORRIDOR_SIZE), "max_episode_steps": 1000},
              "corridor21": {"maze_map": serpentine_maze(21), "max_episode_steps": 1000}}
# Env steps are simulator steps: 200 per macro-action on the coloured mazes (5 on PointMaze).
DEFAULT_BUDGET = {"umaze": 60_000, "medium": 200_000, "color-umaze": 3_000_000, "color-medium": 8_000_000}
ALL_AGENTS = ("class", "random", "q1", "q05", "rmax1", "rmax05", "dqn")
WINDOW = 20
TARGET = 0.8
RESULTS_MD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "RESULTS_learning.md")


def class_settings(env, class_params: dict | None = None) -> dict:
    """CLASS's settings for an env: what its declared dims call for, as in the policy service
    (core.agent.settings_for_dims: a robot's pose on the coloured mazes, none on PointMaze),
    then the user's --class-param values."""
    from classmap.core.agent import settings_for_dims
    from classmap.sim_worker.adapters import describe_space

    names = [d["name"] for d in describe_space(env)["dims"]]
    return {**settings_for_dims(names), **(class_params or {})}


def make_env(env: str, max_episode_steps: int | None = None):
    """The env of an alias (or a Gymnasium id) through classmap.sim_worker's adapter; max_episode_steps
    replaces the alias's horizon (the goal-less measurement's one-life protocol)."""
    import classmap.sim_worker as sw

    kwargs = dict(ENV_KWARGS.get(env, {}))
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    if env in ENV_OPTIONS:
        return sw.make_env(ENV_ALIASES[env], reset_options=ENV_OPTIONS[env], **kwargs)
    return sw.make_env(ENV_ALIASES.get(env, env), **kwargs)


def make_agent(name: str, env, seed: int, class_params: dict | None = None):
    if name == "class":
        from classmap.core.agent import ClassAgent

        return _ClassHarness(ClassAgent(env.observation_space, env.action_space, seed=seed, **(class_params or {})))
    from .learning_baselines import make_baseline

    return make_baseline(name, env, seed)


class _ClassHarness:
    """ClassAgent in the harness's shape (act(obs, greedy), observe(..., truncated), memory())."""

    name = "class"

    def __init__(self, agent):
        self.agent = agent

    def act(self, obs, greedy: bool = False) -> int:
        return int(self.agent.act(obs, greedy=greedy))

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        self.agent.observe(obs, action, reward, next_obs, terminated, truncated=truncated)

    def observe_greedy(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        self.agent.observe_greedy(obs, action, reward, next_obs, terminated, truncated=truncated)

    def memory(self) -> int:
        return int(self.agent.n_contexts)

    def extra(self) -> dict:
        return {"n_contexts": int(self.agent.n_contexts), "n_signatures": int(self.agent.n_signatures)}


def greedy_success(env, act, episodes: int, seed: int, observe=None) -> float:
    """Success of the greedy policy act(obs) over fresh episodes; observe(obs, a, r, next_obs, terminated,
    truncated), where the agent has one (CLASS's observe_greedy), is told each step for its episode memory alone."""
    wins = 0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        while True:
            a = act(obs)
            nxt, r, term, trunc, info = env.step(a)
            if observe is not None:
                observe(obs, a, r, nxt, term, trunc)
            obs = nxt
            if term or trunc:
                wins += bool(info.get("is_success", False))
                break
    return wins / episodes


def run_one(env_name: str, agent_name: str, seed: int, budget: int, eval_episodes: int = 100,
            log=None, class_params: dict | None = None) -> dict:
    """Train one agent on one env with one seed under the protocol; see the module docstring."""
    if agent_name == "dqn":
        return run_dqn(env_name, seed, budget, eval_episodes, log)
    env = make_env(env_name)
    per_action = int(env.get_wrapper_attr("sim_steps_per_action"))
    agent = make_agent(agent_name, env, seed, class_settings(env, class_params))
    t0 = time.perf_counter()
    window: deque = deque(maxlen=WINDOW)
    curve = []  # (env steps at episode end, success)
    steps = episodes = 0
    reached = None
    obs, _ = env.reset(seed=seed)
    while steps < budget:
        a = agent.act(obs)
        nxt, r, term, trunc, info = env.step(a)
        agent.observe(obs, a, r, nxt, term, trunc)
        steps += per_action
        obs = nxt
        if term or trunc:
            episodes += 1
            ok = bool(info.get("is_success", False))
            window.append(ok)
            curve.append((steps, ok))
            if len(window) == WINDOW and sum(window) >= TARGET * WINDOW:
                reached = steps
                break
            obs, _ = env.reset()
    train_s = time.perf_counter() - t0
    eval_env = make_env(env_name)
    greedy = greedy_success(eval_env, lambda o: agent.act(o, greedy=True), eval_episodes, 10_000 + 1000 * seed,
                            observe=getattr(agent, "observe_greedy", None))
    out = {"env": env_name, "agent": agent_name, "seed": seed, "steps_to_80": reached, "episodes": episodes,
           "env_steps": steps, "greedy_success": greedy, "memory": agent.memory(), "train_s": train_s,
           "curve": curve}
    if hasattr(agent, "extra"):
        out.update(agent.extra())
    if log:
        log(f"{env_name} {agent_name} seed {seed}: steps_to_80={reached} episodes={episodes} "
            f"greedy={greedy:.2f} memory={out['memory']} ({train_s:.0f} s)")
    return out


def run_dqn(env_name: str, seed: int, budget: int, eval_episodes: int, log=None) -> dict:
    """stable-baselines3 DQN with its defaults; stops at the protocol's criterion or the budget."""
    try:
        from stable_baselines3 import DQN
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError:
        return {"env": env_name, "agent": "dqn", "seed": seed, "skipped": "stable-baselines3 not installed"}
    import gymnasium as gym
    import torch

    torch.set_num_threads(1)  # the benchmark runs several processes on a shared machine
    env = make_env(env_name)
    per_action = int(env.get_wrapper_attr("sim_steps_per_action"))
    record = {"window": deque(maxlen=WINDOW), "curve": [], "steps": 0, "reached": None, "episodes": 0}

    class Recorder(gym.Wrapper):
        def step(self, action):
            obs, r, term, trunc, info = self.env.step(action)
            record["steps"] += per_action
            if term or trunc:
                ok = bool(info.get("is_success", False))
                record["episodes"] += 1
                record["window"].append(ok)
                record["curve"].append((record["steps"], ok))
                if record["reached"] is None and len(record["window"]) == WINDOW \
                        and sum(record["window"]) >= TARGET * WINDOW:
                    record["reached"] = record["steps"]
            return obs, r, term, trunc, info

    class StopAtTarget(BaseCallback):
        def _on_step(self) -> bool:
            return record["reached"] is None

    wrapped = Recorder(env)
    t0 = time.perf_counter()
    model = DQN("MlpPolicy", wrapped, seed=seed, verbose=0, device="cpu")
    model.learn(total_timesteps=max(1, budget // per_action), callback=StopAtTarget())
    train_s = time.perf_counter() - t0
    eval_env = make_env(env_name)
    greedy = greedy_success(eval_env, lambda o: int(model.predict(o, deterministic=True)[0]), eval_episodes,
                            10_000 + 1000 * seed)
    params = sum(p.numel() for p in model.policy.q_net.parameters())
    out = {"env": env_name, "agent": "dqn", "seed": seed, "steps_to_80": record["reached"],
           "episodes": record["episodes"], "env_steps": record["steps"], "greedy_success": greedy,
           "memory": int(params), "train_s": train_s, "curve": record["curve"]}
    if log:
        log(f"{env_name} dqn seed {seed}: steps_to_80={record['reached']} episodes={record['episodes']} "
            f"greedy={greedy:.2f} ({train_s:.0f} s)")
    return out


COVERAGE_PROTOCOLS = ("episodic", "one-life")


def run_coverage(env_name: str, agent_name: str, seed: int, budget: int = 20_000, log=None,
                 class_params: dict | None = None, protocol: str = "episodic") -> dict:
    """Maze cells visited within `budget` env steps: CLASS's goal-less mode or a random walk.

    protocol "episodic": the training protocol's episodes (horizon, reset to the start cell at each end);
    "one-life": one episode of the whole budget from the start cell (a robot exploring without a goal is
    one long life; it is reset only where the env ends it, at the goal)."""
    from .learning_baselines import MazeGrid, RandomAgent, maze_geometry

    if protocol not in COVERAGE_PROTOCOLS:
        raise ValueError(f"protocol must be one of {COVERAGE_PROTOCOLS}, got {protocol!r}")
    env = make_env(env_name, max_episode_steps=budget + 1000 if protocol == "one-life" else None)
    per_action = int(env.get_wrapper_attr("sim_steps_per_action"))
    walls, cell, _ = maze_geometry(env)
    grid = MazeGrid(walls, cell)
    half = MazeGrid(walls, cell, cell / 2)
    if agent_name == "class":
        from classmap.core.agent import ClassAgent

        agent = _ClassHarness(ClassAgent(env.observation_space, env.action_space, seed=seed,
                                         **{**class_settings(env, class_params), "mode": "explore"}))
    elif agent_name == "random":
        agent = RandomAgent(int(env.action_space.n), seed)
    else:
        raise ValueError(f"coverage is measured for class and random, not {agent_name!r}")
    visited, visited_half = set(), set()
    steps = resets = 0
    obs, _ = env.reset(seed=seed)
    visited.add(grid.maze_cell(obs))
    visited_half.add(half.index(obs))
    curve = []  # (env steps, cells visited) every 500 env steps
    while steps < budget:
        a = agent.act(obs)
        nxt, r, term, trunc, info = env.step(a)
        agent.observe(obs, a, r, nxt, term, trunc)
        steps += per_action
        visited.add(grid.maze_cell(nxt))
        visited_half.add(half.index(nxt))
        if steps % 500 < per_action:
            curve.append((steps, len(visited)))
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
            resets += 1
            visited.add(grid.maze_cell(obs))
            visited_half.add(half.index(obs))
    free = int((~walls).sum())
    out = {"env": env_name, "agent": agent_name, "seed": seed, "coverage_cells": len(visited), "free_cells": free,
           "coverage_half_cells": len(visited_half), "env_steps": steps, "protocol": protocol,
           "resets": resets, "curve": curve}
    if log:
        log(f"coverage ({protocol}) {env_name} {agent_name} seed {seed}: {len(visited)}/{free} cells, "
            f"{len(visited_half)} half-size cells, {resets} resets")
    return out


def steered_reach(env_name: str = "corridor", seed: int = 0, lookahead: int = 2, damping: float = 0.1) -> dict:
    """Maze cells a hand-steered policy visits in one episode of the alias's horizon from its start cell:
    it follows the maze's corridor (cells in order from the start, told to it, as no agent is) with the
    compass action nearest (centre of the cell `lookahead` cells on along a straight stretch - position)
    - damping x velocity. What the episodic protocol lets any agent reach in one episode."""
    from classmap.sim_worker.adapters import COMPASS_VECTORS

    from .learning_baselines import MazeGrid, maze_geometry

    env = make_env(env_name)
    walls, cell, _ = maze_geometry(env)
    grid = MazeGrid(walls, cell)
    H, W = walls.shape
    obs, _ = env.reset(seed=seed)
    path = [grid.maze_cell(obs)]
    seen = set(path)
    while True:  # the corridor's cells in order (a maze of one corridor: each cell has one new neighbour)
        r, c = path[-1]
        nxt = [(r + dr, c + dc) for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0))
               if 0 <= r + dr < H and 0 <= c + dc < W and not walls[r + dr, c + dc] and (r + dr, c + dc) not in seen]
        if not nxt:
            break
        path.append(nxt[0])
        seen.add(nxt[0])
    index = {rc: i for i, rc in enumerate(path)}

    def centre(rc):
        return np.array([(rc[1] + 0.5) * cell - W * cell / 2, H * cell / 2 - (rc[0] + 0.5) * cell])

    visited, furthest, steps = {path[0]}, 0, 0
    while True:
        i = index.get(grid.maze_cell(obs), furthest)
        furthest = max(furthest, i)
        j = i + 1
        while j < min(len(path) - 1, i + lookahead) and (path[j + 1][0] == path[i][0] or path[j + 1][1] == path[i][1]):
            j += 1
        target = centre(path[min(j, len(path) - 1)])
        a = int(np.argmax(COMPASS_VECTORS @ ((target - obs[:2]) - damping * obs[2:4])))
        obs, r, term, trunc, info = env.step(a)
        steps += int(env.get_wrapper_attr("sim_steps_per_action"))
        visited.add(grid.maze_cell(obs))
        if term or trunc:
            break
    return {"env": env_name, "seed": seed, "steered_cells": len(visited), "corridor_cells": len(path),
            "env_steps": steps, "lookahead": lookahead, "damping": damping}


# ---------------------------------------------------------------------------------------------
def _job(args):
    kind, env_name, agent_name, seed, budget, eval_episodes, log_path, class_params, protocol = args
    log = _logger(log_path)
    try:
        if kind == "coverage":
            return run_coverage(env_name, agent_name, seed, budget, log, class_params, protocol)
        return run_one(env_name, agent_name, seed, budget, eval_episodes, log, class_params)
    except Exception as exc:  # noqa: BLE001  (one failed run must not lose the others)
        log(f"FAILED {kind} {env_name} {agent_name} seed {seed}: {exc!r}")
        return {"env": env_name, "agent": agent_name, "seed": seed, "kind": kind, "error": repr(exc)}


def _logger(path):
    def log(msg: str) -> None:
        line = f"{datetime.now(timezone.utc):%H:%M:%S} {msg}"
        print(line, file=sys.stderr, flush=True)
        if path:
            with open(path, "a") as f:
                f.write(line + "\n")
    return log


def summarise(runs: list[dict]) -> list[dict]:
    rows = []
    keys = sorted({(r["env"], r["agent"]) for r in runs if "steps_to_80" in r},
                  key=lambda k: (list(ENV_ALIASES).index(k[0]) if k[0] in ENV_ALIASES else 99,
                                 ALL_AGENTS.index(k[1]) if k[1] in ALL_AGENTS else 99))
    for env_name, agent in keys:
        # in seed order (runs arrive in the order they finish)
        rs = sorted((r for r in runs if r["env"] == env_name and r["agent"] == agent and "steps_to_80" in r),
                    key=lambda r: r["seed"])
        hit = [r["steps_to_80"] for r in rs if r["steps_to_80"] is not None]
        rows.append({
            "env": env_name, "agent": agent, "seeds": len(rs), "reached": len(hit),
            "mean_steps": float(np.mean(hit)) if hit else None,
            "per_seed": [r["steps_to_80"] for r in rs],
            "mean_episodes": float(np.mean([r["episodes"] for r in rs if r["steps_to_80"] is not None]))
            if hit else None,
            "greedy": float(np.mean([r["greedy_success"] for r in rs])),
            "memory": float(np.mean([r["memory"] for r in rs])),
            "budget": max(r["env_steps"] for r in rs),
            "train_s": float(np.mean([r["train_s"] for r in rs])),
        })
    return rows


def _k(v) -> str:
    return "—" if v is None else f"{v / 1000:.1f}k"


def markdown(rows: list[dict], coverage: list[dict], command: str, wall_s: float) -> str:
    now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    machine = f"{platform.node()}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, " \
              f"Python {platform.python_version()}"
    out = [f"\n## Learning benchmark, {now}\n", f"Machine: {machine}. Command: `{command}` ({wall_s:.0f} s).\n",
           "Env steps = simulator steps to 80% success of the last 20 training episodes (mean over the seeds "
           "that reached it, per seed in brackets, — = not within the budget); greedy = success of the greedy "
           "policy over 100 fresh episodes at that moment (or at the budget); memory = contexts (CLASS), table "
           "entries (grids), parameters (DQN).\n",
           "| env | agent | reached | env steps to 80% | per seed | episodes | greedy | memory | budget | s/run |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        per = ", ".join(_k(v) for v in r["per_seed"])
        eps = "—" if r["mean_episodes"] is None else f"{r['mean_episodes']:.0f}"
        out.append(f"| {r['env']} | {r['agent']} | {r['reached']}/{r['seeds']} | {_k(r['mean_steps'])} | {per} | "
                   f"{eps} | {r['greedy']:.2f} | {r['memory']:.0f} | {_k(r['budget'])} | {r['train_s']:.0f} |")
    if coverage:
        out += ["", "Goal-less exploration: maze cells (and 0.5 m cells) visited in 20k env steps, mean over seeds "
                "(per seed). Protocol \"episodic\": the training protocol's start and horizon (a reset at each "
                "episode's end); \"one-life\": one episode of 20k env steps from the start.", "",
                "| env | protocol | agent | cells visited | per seed | 0.5 m cells visited | free cells | class / random |",
                "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for env_name in sorted({c["env"] for c in coverage}):
            for protocol in COVERAGE_PROTOCOLS:
                means = {}
                for agent in ("class", "random"):
                    cs = sorted((c for c in coverage if c["env"] == env_name and c["agent"] == agent
                                 and c.get("protocol", "episodic") == protocol and "coverage_cells" in c),
                                key=lambda c: c["seed"])
                    if cs:
                        means[agent] = float(np.mean([c["coverage_cells"] for c in cs]))
                        ratio = f"{means['class'] / means['random']:.2f}x" if agent == "random" and "class" in means \
                            else ""
                        out.append(f"| {env_name} | {protocol} | {agent} | {means[agent]:.1f} | "
                                   f"{', '.join(str(c['coverage_cells']) for c in cs)} | "
                                   f"{np.mean([c['coverage_half_cells'] for c in cs]):.1f} | {cs[0]['free_cells']} | "
                                   f"{ratio} |")
    return "\n".join(out) + "\n"


def plot_curves(runs: list[dict], plot_dir: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    os.makedirs(plot_dir, exist_ok=True)
    for env_name in sorted({r["env"] for r in runs if "curve" in r}):
        fig, ax = plt.subplots(figsize=(7, 4))
        for agent in ALL_AGENTS:
            rs = [r for r in runs if r["env"] == env_name and r["agent"] == agent and r.get("curve")]
            for k, r in enumerate(rs):
                steps = np.array([c[0] for c in r["curve"]], float)
                ok = np.array([c[1] for c in r["curve"]], float)
                rate = np.array([ok[max(0, i - WINDOW + 1):i + 1].mean() for i in range(len(ok))])
                ax.plot(steps / 1000, rate, color=f"C{ALL_AGENTS.index(agent)}", alpha=0.7, lw=1,
                        label=agent if k == 0 else None)
        ax.axhline(TARGET, color="k", ls=":", lw=0.8)
        ax.set_xlabel("env steps (thousands)")
        ax.set_ylabel(f"success, last {WINDOW} episodes")
        ax.set_title(f"learning curves: {env_name}")
        ax.legend(fontsize=8)
        path = os.path.join(plot_dir, f"learning_{env_name.replace('/', '_')}.png")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_coverage(coverage: list[dict], plot_dir: str) -> list[str]:
    """Cells visited against env steps, per env: CLASS's goal-less mode and a random walk, each protocol."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    os.makedirs(plot_dir, exist_ok=True)
    for env_name in sorted({c["env"] for c in coverage if c.get("curve")}):
        fig, ax = plt.subplots(figsize=(7, 4))
        for pi, protocol in enumerate(COVERAGE_PROTOCOLS):
            for ai, agent in enumerate(("class", "random")):
                cs = [c for c in coverage if c["env"] == env_name and c["agent"] == agent and c.get("curve")
                      and c.get("protocol", "episodic") == protocol]
                for k, c in enumerate(cs):
                    steps, cells = zip(*c["curve"])
                    ax.plot(np.array(steps) / 1000, cells, color=f"C{ai}", ls="-" if pi == 0 else "--", alpha=0.7,
                            lw=1, label=f"{agent}, {protocol}" if k == 0 else None)
        free = next(c["free_cells"] for c in coverage if c["env"] == env_name)
        ax.axhline(free, color="k", ls=":", lw=0.8)
        ax.set_xlabel("env steps (thousands)")
        ax.set_ylabel("maze cells visited")
        ax.set_title(f"goal-less exploration: {env_name} ({free} free cells)")
        ax.legend(fontsize=8)
        path = os.path.join(plot_dir, f"coverage_{env_name.replace('/', '_')}.png")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m classmap.bench.learning", description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", nargs="+", default=["umaze", "medium"],
                   help=f"aliases {sorted(ENV_ALIASES)} or Gymnasium ids")
    p.add_argument("--agents", nargs="+", default=list(ALL_AGENTS), help=f"any of {ALL_AGENTS}")
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1")
    p.add_argument("--seed-list", type=int, nargs="+", default=None, help="these seeds instead of 0..N-1")
    p.add_argument("--budget", type=int, default=None, help="env steps per run (default per env)")
    p.add_argument("--dqn-budget", type=int, default=None, help="env steps per DQN run (default: --budget)")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--coverage", action="store_true", help="also measure goal-less exploration coverage")
    p.add_argument("--coverage-envs", nargs="+", default=None, help="envs for --coverage (default: --envs)")
    p.add_argument("--coverage-only", action="store_true",
                   help="only the goal-less coverage runs (implies --coverage), no training runs")
    p.add_argument("--coverage-protocols", nargs="+", default=list(COVERAGE_PROTOCOLS), choices=COVERAGE_PROTOCOLS,
                   help="goal-less protocols: episodic (training's horizon and resets), one-life (one 20k-step episode)")
    p.add_argument("--steered-reach", action="store_true",
                   help="no runs: cells a hand-steered policy visits in one episode of each --coverage-envs maze")
    p.add_argument("--jobs", type=int, default=2, help="parallel processes (the machine is shared)")
    p.add_argument("--log", default=None, help="append progress lines to this file")
    p.add_argument("--plot-dir", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "plots"))
    p.add_argument("--results", default=RESULTS_MD, help="markdown file the table is appended to")
    p.add_argument("--no-results", action="store_true", help="do not append to the results file")
    p.add_argument("--json", action="store_true", help="print all runs and the summary as JSON on stdout")
    p.add_argument("--runs-jsonl", default=None,
                   help="append each finished run to this JSON-lines file as it completes (nothing lost if stopped)")
    p.add_argument("--summarise", default=None, metavar="JSONL",
                   help="no runs: table, plots and results file from a --runs-jsonl file of an earlier run")
    p.add_argument("--class-param", action="append", default=[], metavar="NAME=VALUE",
                   help="ClassAgent keyword (repeatable), e.g. --class-param known_after=2 (VALUE is JSON)")
    args = p.parse_args(argv)
    from classmap.core.agent import params_from_strings

    try:
        class_params = params_from_strings(args.class_param)
    except ValueError as exc:
        p.error(f"--class-param: {exc}")
    for a in args.agents:
        if a not in ALL_AGENTS:
            p.error(f"unknown agent {a!r}; choose from {ALL_AGENTS}")
    if args.seeds < 1 or args.jobs < 1 or args.eval_episodes < 1:
        p.error("--seeds, --jobs and --eval-episodes must be >= 1")
    if args.seed_list is not None and (not args.seed_list or min(args.seed_list) < 0):
        p.error("--seed-list needs seeds >= 0")
    seeds = sorted(set(args.seed_list)) if args.seed_list is not None else list(range(args.seeds))
    if args.budget is not None and args.budget < 1:
        p.error("--budget must be positive")
    log = _logger(args.log)
    command = "python -m classmap.bench.learning " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.steered_reach:
        for env_name in args.coverage_envs or ["corridor"]:
            for s in seeds:
                r = steered_reach(env_name, s)
                print(f"{env_name} seed {s}: a hand-steered policy visits {r['steered_cells']} of "
                      f"{r['corridor_cells']} cells in one episode ({r['env_steps']} env steps)", file=sys.stderr)
        return 0
    if args.summarise:
        with open(args.summarise) as f:
            runs = [json.loads(line) for line in f if line.strip()]
        return _report(runs, args, command, wall=float("nan"))
    for e in ([] if args.coverage_only else args.envs) + (args.coverage_envs or []):
        make_env(e).close()  # unknown ids fail here, before any run starts
    args.coverage |= args.coverage_only
    jobs = []
    for env_name in ([] if args.coverage_only else args.envs):
        budget = args.budget or DEFAULT_BUDGET.get(env_name, 200_000)
        for agent in args.agents:
            b = (args.dqn_budget or budget) if agent == "dqn" else budget
            jobs += [("train", env_name, agent, s, b, args.eval_episodes, args.log, class_params, None)
                     for s in seeds]
    if args.coverage:
        for env_name in args.coverage_envs or args.envs:
            jobs += [("coverage", env_name, agent, s, 20_000, 0, args.log, class_params, protocol)
                     for protocol in args.coverage_protocols for agent in ("class", "random") for s in seeds]
    # Slow runs first so the pool stays busy to the end.
    order = {"dqn": 0, "q05": 1, "q1": 2, "random": 3, "rmax05": 4, "class": 5, "rmax1": 6}
    jobs.sort(key=lambda j: (j[0] != "train", order.get(j[2], 9)))
    log(f"{len(jobs)} runs on {args.jobs} processes")
    t0 = time.perf_counter()
    runs = []

    def keep(run):
        runs.append(run)
        if args.runs_jsonl:
            with open(args.runs_jsonl, "a") as f:
                f.write(json.dumps(run, default=lambda o: o.item() if hasattr(o, "item") else str(o)) + "\n")

    if args.jobs == 1:
        for j in jobs:
            keep(_job(j))
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.jobs) as pool:
            for run in pool.imap_unordered(_job, jobs):
                keep(run)
    return _report(runs, args, command, time.perf_counter() - t0)


def _report(runs, args, command, wall) -> int:
    train = [r for r in runs if "steps_to_80" in r]
    coverage = [r for r in runs if "coverage_cells" in r]
    rows = summarise(train)
    md = markdown(rows, coverage, command, wall)
    plots = plot_curves(train, args.plot_dir) if train else []
    plots += plot_coverage(coverage, args.plot_dir) if coverage else []
    if not args.no_results:
        with open(args.results, "a") as f:
            f.write(md)
    print(md, file=sys.stderr)
    if args.json:
        json.dump({"summary": rows, "coverage": coverage, "runs": runs, "plots": plots, "wall_s": wall},
                  sys.stdout, default=lambda o: o.item() if hasattr(o, "item") else str(o))
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
