"""classmap.sim_worker: MuJoCo mazes as Gymnasium environments and the worker that drives them.

    import classmap.sim_worker as sw          # registers classmap/ColorMaze-v0 and its variants
    env = sw.make_env("classmap/ColorMaze-v0", maze="umaze")
    vec = sw.make_vector("classmap/ColorMaze_Medium-v0", num_envs=8, seed=0)
    vec = sw.make_vector("PointMaze_UMaze-v3", num_envs=8, seed=0)   # adapted: 8 compass actions
    sw.describe_space(env)                    # dims/actions for the context-map service
"""

from __future__ import annotations

import gymnasium as gym

from .adapters import CompassActions, WorkerAdapter, describe_space, make_adapted
from .mazes import BENCHMARK_CELLS, LAYOUTS, Maze, get_maze
from .registration import COLOR_MAZE_IDS, is_color_maze, register_all
from .robot_env import ColorMazeEnv, MazeWorld
from .vector import InProcessVectorEnv, next_observations

register_all()

__all__ = [
    "BENCHMARK_CELLS", "COLOR_MAZE_IDS", "LAYOUTS", "ColorMazeEnv", "CompassActions", "InProcessVectorEnv",
    "Maze", "MazeWorld", "WorkerAdapter", "describe_space", "get_maze", "make_adapted", "make_env",
    "make_vector", "next_observations",
]


def _color_maze_kwargs(env_id: str, kwargs: dict) -> dict:
    merged = dict(gym.spec(env_id).kwargs)
    merged.update(kwargs)
    return merged


def make_env(env_id: str, **kwargs) -> gym.Env:
    """A ColorMaze env (kwargs: see ColorMazeEnv) or any installed Gymnasium id wrapped for a worker
    (kwargs go to gym.make, plus compass_repeat / include_goal / reset_options, see adapters)."""
    if not isinstance(env_id, str):
        raise ValueError(f"env_id must be a string, got {env_id!r}")
    if is_color_maze(env_id):
        return gym.make(env_id, **kwargs)
    return make_adapted(env_id, **kwargs)


def make_vector(env_id: str, num_envs: int, seed: int | None = None, **kwargs) -> InProcessVectorEnv:
    """num_envs envs in this process behind the VectorEnv API (SAME_STEP autoreset, see vector.py).

    ColorMaze ids share one compiled model; seed seeds env i with seed + i at the first reset."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
    if not isinstance(env_id, str):
        raise ValueError(f"env_id must be a string, got {env_id!r}")
    if is_color_maze(env_id):
        params = _color_maze_kwargs(env_id, kwargs)
        world = MazeWorld(params.pop("maze", "labyrinth"), params.pop("robot", "kinematic"),
                          params.pop("timestep", None))
        envs = [ColorMazeEnv(world=world, **params) for _ in range(num_envs)]
        for env in envs:
            env.spec = gym.spec(env_id)
    else:
        envs = [make_adapted(env_id, **kwargs) for _ in range(num_envs)]
    return InProcessVectorEnv(envs, seed=seed)
