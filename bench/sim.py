"""Simulator throughput and model faithfulness of the ColorMaze envs, next to PointMaze in the same run.

    .venv/bin/python -m classmap.bench.sim [--seconds 3] [--repeats 3] [--core 0] [--out bench/RESULTS_sim.md]

Rows (single process, pinned to one core with --core; best of --repeats timed windows, taken
round-robin over the rows):
  * ColorMaze (kinematic / wheeled robot, 16 rays, Medium maze): uniformly random default
    macro-actions (forward / left / right / back) with resets; "sim steps/s" counts MuJoCo steps (decisions x sim_steps_per_action), rays cast once per
    decision. Also the bare mj_step rate, the cost of one 16-ray cast, and the sim step rate that
    casting rays at every step would give.
  * an 8-env in-process vector of the kinematic ColorMaze (decisions/s summed over envs).
  * PointMaze_UMaze-v3 (gymnasium-robotics): bare env.step of the unwrapped env, and the adapted env
    (8 compass actions x 5 steps).
Faithfulness of the kinematic model: from the wheeled robot's state (pose and velocities copied over),
both models run the same random macro-action; the table gives the one-action pose differences, and the
drift after 50 open-loop actions from the same start.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import subprocess
import time
import warnings

import mujoco
import numpy as np

import classmap.sim_worker as sw
from classmap.sim_worker.robot_env import ColorMazeEnv


def _best_rates(fns: dict, seconds: float, repeats: int) -> dict:
    """Best of `repeats` windows of each fn(deadline) -> count, as count per second.

    Windows go round-robin over the rows, so load from other users of the machine hits every row
    alike and rows of one run stay comparable."""
    best = {name: 0.0 for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            n = fn(t0 + seconds)
            best[name] = max(best[name], n / (time.perf_counter() - t0))
    return best


def _env_decisions(env, seed=0):
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    n_actions = env.action_space.n

    def run(deadline):
        n = 0
        while True:
            for _ in range(50):  # check the clock every 50 decisions
                _, _, te, tr, _ = env.step(int(rng.integers(n_actions)))
                n += 1
                if te or tr:
                    env.reset()
            if time.perf_counter() > deadline:
                return n
    return run


def _vector_decisions(vec, seed=0):
    rng = np.random.default_rng(seed)
    vec.reset(seed=seed)
    n_actions = vec.single_action_space.n

    def run(deadline):
        n = 0
        while time.perf_counter() < deadline:
            vec.step(rng.integers(n_actions, size=vec.num_envs))
            n += vec.num_envs
        return n
    return run


def _bare_mj_step(model, data):
    def run(deadline):
        n = 0
        while time.perf_counter() < deadline:
            mujoco.mj_step(model, data, nstep=1000)
            n += 1000
        return n
    return run


def _ray_cast_us(env, n=20000) -> float:
    u = env.unwrapped
    x, y, th, _, _ = u.world.pose_velocity(u.data)
    t0 = time.perf_counter()
    for _ in range(n):
        u.rays.cast(u.data, x, y, th)
    return (time.perf_counter() - t0) / n * 1e6


def _pointmaze_bare(seed=0):
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env = gym.make("PointMaze_UMaze-v3").unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(1000, 2))

    def run(deadline):
        n = 0
        while time.perf_counter() < deadline:
            for a in actions:
                env.step(a)
            n += len(actions)
        return n
    return run


def faithfulness(n_actions: int = 300, drift_actions: int = 50, seed: int = 0) -> dict:
    """Kinematic vs wheeled: one-action pose error from synchronised states, and open-loop drift."""
    rng = np.random.default_rng(seed)
    # A goal no one can reach (radius 1 um) and no horizon: the envs only move robots here.
    common = dict(random_heading=False, max_episode_steps=10**6, goal_radius=1e-6)
    wheeled = ColorMazeEnv(maze="open", robot="wheeled", **common)
    kinematic = ColorMazeEnv(maze="open", robot="kinematic", **common)
    wheeled.reset(seed=seed, options={"reset_cell": (3, 3)})
    kinematic.reset(seed=seed, options={"reset_cell": (3, 3)})
    centre = wheeled.maze.cell_to_xy((3, 3))
    pos_err, head_err = [], []
    for _ in range(n_actions):
        x, y, th, v, w = wheeled.world.pose_velocity(wheeled.data)
        if math.hypot(x - centre[0], y - centre[1]) > 1.5:  # stay clear of walls: compare free motion
            wheeled.world.set_pose(wheeled.data, centre[0], centre[1], th)
            x, y, th, v, w = wheeled.world.pose_velocity(wheeled.data)
        kd = kinematic.data
        kinematic.world.set_pose(kd, x, y, th)
        kd.qvel[:3] = (v * math.cos(th), v * math.sin(th), w)
        mujoco.mj_forward(kinematic.world.model, kd)
        a = int(rng.integers(4))
        ow, *_ = wheeled.step(a)
        ok, *_ = kinematic.step(a)
        pos_err.append(math.hypot(ow[0] - ok[0], ow[1] - ok[1]))
        head_err.append(abs(math.remainder(math.atan2(ow[3], ow[2]) - math.atan2(ok[3], ok[2]), 2 * math.pi)))
    # The same in the Medium maze, walls and bumps included (no re-centring).
    wall_err = []
    w2 = ColorMazeEnv(maze="medium", robot="wheeled", **common)
    k2 = ColorMazeEnv(maze="medium", robot="kinematic", **common)
    w2.reset(seed=seed)
    k2.reset(seed=seed)
    bumps = 0
    for _ in range(n_actions):
        x, y, th, v, w = w2.world.pose_velocity(w2.data)
        k2.world.set_pose(k2.data, x, y, th)
        k2.data.qvel[:3] = (v * math.cos(th), v * math.sin(th), w)
        mujoco.mj_forward(k2.world.model, k2.data)
        a = int(rng.choice(4, p=[0.55, 0.2, 0.2, 0.05]))
        ow, _, _, _, info = w2.step(a)
        ok, *_ = k2.step(a)
        bumps += info["bumped"]
        wall_err.append(math.hypot(ow[0] - ok[0], ow[1] - ok[1]))
    # Open-loop drift from the same start, same actions, inside the open room.
    wheeled.reset(seed=seed, options={"reset_cell": (3, 3), "start_heading": 0.0})
    kinematic.reset(seed=seed, options={"reset_cell": (3, 3), "start_heading": 0.0})
    actions = rng.choice(4, size=drift_actions, p=[0.4, 0.25, 0.25, 0.1])
    for a in actions:
        ow, *_ = wheeled.step(int(a))
        ok, *_ = kinematic.step(int(a))
    drift_pos = math.hypot(ow[0] - ok[0], ow[1] - ok[1])
    drift_head = abs(math.remainder(math.atan2(ow[3], ow[2]) - math.atan2(ok[3], ok[2]), 2 * math.pi))
    return {"one_mean_mm": 1e3 * float(np.mean(pos_err)), "one_max_mm": 1e3 * float(np.max(pos_err)),
            "one_mean_deg": math.degrees(float(np.mean(head_err))), "one_max_deg": math.degrees(float(np.max(head_err))),
            "maze_mean_mm": 1e3 * float(np.mean(wall_err)), "maze_max_mm": 1e3 * float(np.max(wall_err)),
            "maze_bumps": int(bumps),
            "drift_mm": 1e3 * drift_pos, "drift_deg": math.degrees(drift_head), "n": n_actions,
            "drift_actions": drift_actions,
            "forward_m": kinematic.forward_speed * kinematic.control_period}


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown CPU"


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=3.0, help="length of one timed window")
    p.add_argument("--repeats", type=int, default=3, help="timed windows per row (best is reported)")
    p.add_argument("--core", type=int, default=None, help="pin this process to one CPU core")
    p.add_argument("--out", default=None, help="also write the markdown table to this file")
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.repeats < 1:
        raise SystemExit("--seconds must be > 0 and --repeats >= 1")
    if args.core is not None:
        os.sched_setaffinity(0, {args.core})
    warnings.filterwarnings("ignore")
    sec, rep = args.seconds, args.repeats
    rows = []

    envs = {robot: sw.make_env("classmap/ColorMaze_Medium-v0", robot=robot, num_rays=16).unwrapped
            for robot in ("kinematic", "wheeled")}
    fns = {}
    for robot, env in envs.items():
        fns[f"{robot} env"] = _env_decisions(env)
        data = env.world.new_data()  # a robot at the start cell, turning on the spot, for bare mj_step
        env.world.set_pose(data, *env.maze.cell_to_xy(env.default_reset_cell), 0.0)
        env.world.set_command(data, 0.0, 0.5)
        fns[f"{robot} bare"] = _bare_mj_step(env.world.model, data)
    vec = sw.make_vector("classmap/ColorMaze_Medium-v0", num_envs=8, seed=0)
    fns["vector"] = _vector_decisions(vec)
    fns["pointmaze bare"] = _pointmaze_bare()
    adapted = sw.make_env("PointMaze_UMaze-v3", max_episode_steps=10**6)
    fns["pointmaze adapted"] = _env_decisions(adapted)
    load_before = os.getloadavg()[0]
    rate = _best_rates(fns, sec, rep)
    load_after = os.getloadavg()[0]

    for robot, env in envs.items():
        k = env.sim_steps_per_action
        dec, bare = rate[f"{robot} env"], rate[f"{robot} bare"]
        cast_us = _ray_cast_us(env)
        per_step_rays = 1.0 / (1.0 / bare + cast_us * 1e-6)
        rows.append((f"ColorMaze Medium, {robot}, 16 rays, env.step", f"{dec * k:,.0f}", f"{dec:,.0f}", k,
                     f"timestep {env.world.timestep} s; bare mj_step {bare:,.0f}/s; one 16-ray cast "
                     f"{cast_us:.1f} us; rays at every step would give {per_step_rays:,.0f} steps/s"))
    dec = rate["vector"]
    rows.append(("ColorMaze Medium, kinematic, vector of 8 (one process)", f"{dec * vec.sim_steps_per_action:,.0f}",
                 f"{dec:,.0f}", vec.sim_steps_per_action, "summed over the 8 envs, SAME_STEP autoreset"))
    pm = rate["pointmaze bare"]
    rows.append(("PointMaze_UMaze-v3, unwrapped env.step (gymnasium-robotics)", f"{pm:,.0f}", f"{pm:,.0f}", 1,
                 "continuous action, no rays; 1 step = 1 decision"))
    dec = rate["pointmaze adapted"]
    rows.append(("PointMaze_UMaze-v3, adapted (8 compass x 5 steps)", f"{dec * 5:,.0f}", f"{dec:,.0f}", 5,
                 "through gym.make wrappers + CompassActions + WorkerAdapter"))

    f = faithfulness()
    lines = [
        f"Machine: {cpu_name()} ({os.cpu_count()} cores, shared), Python {platform.python_version()}, "
        f"mujoco {mujoco.__version__}; process pinned to core {args.core}." if args.core is not None else
        f"Machine: {cpu_name()} ({os.cpu_count()} cores, shared), Python {platform.python_version()}, "
        f"mujoco {mujoco.__version__}; single process, not pinned.",
        f"Load average (1 min) {load_before:.1f} before and {load_after:.1f} after the timed windows "
        "(other users of the machine). "
        f"Best of {rep} windows of {sec:g} s each. Command: `.venv/bin/python -m classmap.bench.sim"
        + (f" --core {args.core}" if args.core is not None else "") + f" --seconds {sec:g} --repeats {rep}`",
        "",
        "| env | sim steps/s | decisions/s | sim steps per decision | notes |",
        "|---|---:|---:|---:|---|",
    ]
    lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in rows]
    kin = rate["kinematic env"] * envs["kinematic"].sim_steps_per_action
    lines += [
        "",
        f"Target >= 20,000 simulator steps/s with 16 rays: {'met' if kin >= 20000 else 'NOT met'} by the default "
        f"(kinematic) robot, {kin:,.0f}/s = {kin / rate['pointmaze bare']:.1f}x PointMaze's bare rate in this run. "
        "Rays are cast once per decision (when the observation is emitted), which keeps it exact.",
    ]
    lines += [
        "",
        f"Kinematic vs wheeled robot, same macro-actions (forward {f['forward_m']:.2f} m, turn 45 deg, "
        "back 0.05 m in 0.5 s), free space:",
        "",
        "| measure | position | heading |",
        "|---|---:|---:|",
        f"| one action from synchronised state, mean over {f['n']} | {f['one_mean_mm']:.2f} mm | {f['one_mean_deg']:.2f} deg |",
        f"| one action, worst of {f['n']} | {f['one_max_mm']:.2f} mm | {f['one_max_deg']:.2f} deg |",
        f"| one action in the Medium maze, mean / worst of {f['n']} ({f['maze_bumps']} with a wall bump) | "
        f"{f['maze_mean_mm']:.2f} / {f['maze_max_mm']:.2f} mm | |",
        f"| open-loop drift after {f['drift_actions']} actions | {f['drift_mm']:.1f} mm | {f['drift_deg']:.2f} deg |",
    ]
    table = "\n".join(lines)
    print(table)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write("# Simulator benchmark (bench/sim.py)\n\n" + table + "\n")
    return table


if __name__ == "__main__":
    main()
