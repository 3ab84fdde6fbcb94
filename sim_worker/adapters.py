"""Make any installed Gymnasium env id look like a ColorMaze env to a worker.

A worker needs: a flat float64 Box observation, Discrete (or Box) actions, info["is_success"],
``sim_steps_per_action`` (through env.get_wrapper_attr) and describe_space(env). WorkerAdapter
provides those for any env; CompassActions turns a continuous planar env (PointMaze) into 8
compass-direction macro-actions, each held for `repeat` simulator steps.

PointMaze ids get, unless overridden: continuing_task=False (reaching the goal ends the episode, as
in ColorMaze), the benchmark protocol's start/goal cells for UMaze and Medium as default reset
options, CompassActions(repeat=5), and only PointMaze's "observation" (x, y, vx, vy) as the state:
achieved_goal repeats x, y and desired_goal is constant under the protocol, and such degenerate
dimensions would only hurt a clustering of states. Pass include_goal=True to keep desired_goal.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .mazes import BENCHMARK_CELLS

COMPASS_NAMES = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
# Unit vectors, x east and y north (PointMaze's frame).
COMPASS_VECTORS = np.array([[math.sin(k * math.pi / 4), math.cos(k * math.pi / 4)] for k in range(8)])
POINTMAZE_PROTOCOL = {
    "PointMaze_UMaze": BENCHMARK_CELLS["umaze"],
    "PointMaze_Medium": BENCHMARK_CELLS["medium"],
}


class CompassActions(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Discrete(8) compass macro-actions for an env with a Box(2) planar action, held `repeat` steps.

    Rewards of the repeated steps are summed; the repeat stops early when the episode ends.
    """

    def __init__(self, env: gym.Env, repeat: int = 5, magnitude: float = 1.0):
        gym.utils.RecordConstructorArgs.__init__(self, repeat=repeat, magnitude=magnitude)
        gym.Wrapper.__init__(self, env)
        space = env.action_space
        if not isinstance(space, spaces.Box) or space.shape != (2,):
            raise ValueError(f"CompassActions needs a Box action space of shape (2,), got {space}")
        if isinstance(repeat, bool) or not isinstance(repeat, (int, np.integer)) or repeat < 1:
            raise ValueError(f"repeat must be a positive int, got {repeat!r}")
        magnitude = float(magnitude)
        if not (np.isfinite(magnitude) and magnitude > 0):
            raise ValueError(f"magnitude must be positive, got {magnitude!r}")
        self.repeat = int(repeat)
        self._actions = np.clip(COMPASS_VECTORS * magnitude, space.low, space.high).astype(space.dtype)
        self.action_space = spaces.Discrete(8)
        inner = 1
        try:
            inner = int(env.get_wrapper_attr("frame_skip"))
        except AttributeError:
            pass
        self.sim_steps_per_action = self.repeat * inner

    def step(self, action):
        if isinstance(action, (bool, np.bool_)) or int(action) != action or not 0 <= int(action) < 8:
            raise ValueError(f"compass action must be an int in [0, 8), got {action!r}")
        total = 0.0
        for _ in range(self.repeat):
            obs, r, terminated, truncated, info = self.env.step(self._actions[int(action)])
            total += float(r)
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info


def _flat_parts(space: spaces.Space, prefix: str = ""):
    """[(key path, space)] leaves of a (nested) Dict/Tuple space, in the space's own order."""
    if isinstance(space, spaces.Dict):
        out = []
        for key, sub in space.spaces.items():
            out += _flat_parts(sub, f"{prefix}{key}.")
        return out
    if isinstance(space, spaces.Tuple):
        out = []
        for k, sub in enumerate(space.spaces):
            out += _flat_parts(sub, f"{prefix}{k}.")
        return out
    return [(prefix.rstrip("."), space)]


def _leaf_dims(path: str, space: spaces.Space) -> list[dict]:
    label = path or "obs"
    if isinstance(space, spaces.Discrete):
        return [{"name": label, "kind": "categorical", "resolution": 1.0}]
    if isinstance(space, spaces.MultiBinary):
        return [{"name": f"{label}[{i}]", "kind": "categorical", "resolution": 1.0} for i in range(int(np.prod(space.shape)))]
    if isinstance(space, spaces.MultiDiscrete):
        return [{"name": f"{label}[{i}]", "kind": "categorical", "resolution": 1.0} for i in range(space.nvec.size)]
    if isinstance(space, spaces.Box):
        n = int(np.prod(space.shape))
        lo, hi = space.low.reshape(-1), space.high.reshape(-1)
        kind = "categorical" if np.issubdtype(space.dtype, np.integer) else "continuous"
        dims = []
        for i in range(n):
            if kind == "categorical":
                res = 1.0
            elif np.isfinite(lo[i]) and np.isfinite(hi[i]) and hi[i] > lo[i]:
                res = float(hi[i] - lo[i]) / 1000.0
            else:
                res = 0.01
            dims.append({"name": f"{label}[{i}]" if n > 1 else label, "kind": kind, "resolution": res})
        return dims
    raise ValueError(f"cannot describe observation space {space}")


def _flatten_value(space: spaces.Space, value) -> list[np.ndarray]:
    if isinstance(space, spaces.Dict):
        out = []
        for key, sub in space.spaces.items():
            out += _flatten_value(sub, value[key])
        return out
    if isinstance(space, spaces.Tuple):
        out = []
        for sub, v in zip(space.spaces, value):
            out += _flatten_value(sub, v)
        return out
    return [np.asarray(value, dtype=np.float64).reshape(-1)]


def _leaf_bounds(space: spaces.Space) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(space, spaces.Discrete):
        return np.array([space.start], float), np.array([space.start + space.n - 1], float)
    if isinstance(space, spaces.MultiDiscrete):
        return np.zeros(space.nvec.size), (space.nvec.reshape(-1) - 1).astype(float)
    if isinstance(space, spaces.MultiBinary):
        n = int(np.prod(space.shape))
        return np.zeros(n), np.ones(n)
    if isinstance(space, spaces.Box):
        return space.low.reshape(-1).astype(np.float64), space.high.reshape(-1).astype(np.float64)
    raise ValueError(f"cannot flatten observation space {space}")


def generic_description(observation_space: spaces.Space, action_space: spaces.Space, keys=None) -> dict:
    parts = _flat_parts(observation_space)
    if keys is not None:
        parts = [(p, s) for p, s in parts if p in keys]
    dims = []
    for path, leaf in parts:
        dims += _leaf_dims(path, leaf)
    if isinstance(action_space, spaces.Discrete):
        actions = [f"a{i}" for i in range(action_space.n)]
    elif isinstance(action_space, spaces.Box):
        actions = [f"u{i}" for i in range(int(np.prod(action_space.shape)))]
    else:
        raise ValueError(f"cannot describe action space {action_space}")
    return {"dims": dims, "actions": actions}


class WorkerAdapter(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Flat float64 observation, info["is_success"], default reset options and a space description.

    keys: which leaves of a Dict/Tuple observation to keep (paths as "observation", "desired_goal");
    None keeps all. dim_names / action_names override the generic names in space_description().
    """

    def __init__(self, env: gym.Env, keys=None, dim_names=None, action_names=None, reset_options=None,
                 sim_steps_per_action: int | None = None):
        gym.utils.RecordConstructorArgs.__init__(self, keys=keys, dim_names=dim_names, action_names=action_names,
                                                 reset_options=reset_options,
                                                 sim_steps_per_action=sim_steps_per_action)
        gym.Wrapper.__init__(self, env)
        parts = _flat_parts(env.observation_space)
        paths = [p for p, _ in parts]
        if keys is not None:
            unknown = set(keys) - set(paths)
            if unknown:
                raise ValueError(f"unknown observation keys {sorted(unknown)}; this env has {paths}")
        self._keep = [keys is None or p in keys for p in paths]
        lows, highs = zip(*[_leaf_bounds(s) for (p, s), k in zip(parts, self._keep) if k])
        self.observation_space = spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float64)
        self._description = generic_description(env.observation_space, env.action_space,
                                                keys=None if keys is None else set(keys))
        if dim_names is not None:
            if len(dim_names) != len(self._description["dims"]):
                raise ValueError(f"dim_names has {len(dim_names)} names for {len(self._description['dims'])} dims")
            for d, name in zip(self._description["dims"], dim_names):
                d["name"] = name
        if action_names is not None:
            if len(action_names) != len(self._description["actions"]):
                raise ValueError("action_names does not match the number of actions")
            self._description["actions"] = list(action_names)
        if reset_options is not None and not isinstance(reset_options, dict):
            raise ValueError(f"reset_options must be a dict, got {type(reset_options).__name__}")
        self.reset_options = dict(reset_options) if reset_options else None
        if sim_steps_per_action is None:
            try:
                sim_steps_per_action = int(env.get_wrapper_attr("sim_steps_per_action"))
            except AttributeError:
                try:
                    sim_steps_per_action = int(env.get_wrapper_attr("frame_skip"))
                except AttributeError:
                    sim_steps_per_action = 1
        self.sim_steps_per_action = int(sim_steps_per_action)

    def _flat(self, obs) -> np.ndarray:
        leaves = _flatten_value(self.env.observation_space, obs)
        return np.concatenate([v for v, k in zip(leaves, self._keep) if k])

    @staticmethod
    def _with_success(info: dict) -> dict:
        if "is_success" not in info:
            info = dict(info)
            info["is_success"] = bool(info.get("success", False))
        return info

    def _check_maze_cells(self, options) -> None:
        """gymnasium-robotics mazes only assert on bad cells; give a ValueError before anything moves."""
        maze = getattr(self.env.unwrapped, "maze", None)
        grid = getattr(maze, "maze_map", None)
        if not options or grid is None:
            return
        for key in ("reset_cell", "goal_cell"):
            cell = options.get(key)
            if cell is None:
                continue
            try:
                row, col = (int(v) for v in cell)
            except (TypeError, ValueError):
                raise ValueError(f"{key} must be a (row, col) pair of ints, got {cell!r}") from None
            if not (0 <= row < len(grid) and 0 <= col < len(grid[0])):
                raise ValueError(f"{key} {(row, col)} is outside the maze ({len(grid)} rows x {len(grid[0])} cols)")
            if grid[row][col] == 1:
                raise ValueError(f"{key} {(row, col)} is inside a wall")

    def reset(self, *, seed=None, options=None):
        if options is None:
            options = self.reset_options
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be a dict, got {type(options).__name__}")
        self._check_maze_cells(options)
        obs, info = self.env.reset(seed=seed, options=options)
        return self._flat(obs), self._with_success(info)

    def step(self, action):
        obs, r, terminated, truncated, info = self.env.step(action)
        return self._flat(obs), float(r), terminated, truncated, self._with_success(info)

    def space_description(self) -> dict:
        return {"dims": [dict(d) for d in self._description["dims"]],
                "actions": list(self._description["actions"])}


def _ensure_registered(env_id: str) -> None:
    if env_id in gym.registry:
        return
    if "Maze" in env_id or "Fetch" in env_id or "Adroit" in env_id or "Hand" in env_id:
        try:
            import gymnasium_robotics  # noqa: F401  (registers its ids on import)

            gym.register_envs(gymnasium_robotics)
        except ImportError:
            pass
    if env_id not in gym.registry:
        raise ValueError(f"unknown Gymnasium env id {env_id!r}: not registered (is its package installed?)")


def make_adapted(env_id: str, compass_repeat: int = 5, include_goal: bool = False, reset_options=None,
                 **kwargs) -> gym.Env:
    """gym.make(env_id) wrapped for a worker; PointMaze ids get the defaults of the module docstring."""
    _ensure_registered(env_id)
    base_name = env_id.split("/")[-1].rsplit("-v", 1)[0]
    if base_name.startswith("PointMaze"):
        kwargs.setdefault("continuing_task", False)
        env = gym.make(env_id, **kwargs)
        if reset_options is None:
            reset_options = POINTMAZE_PROTOCOL.get(base_name)
        env = CompassActions(env, repeat=compass_repeat)
        keys = ["observation", "desired_goal"] if include_goal else ["observation"]
        names = ["x", "y", "vx", "vy"] + (["goal_x", "goal_y"] if include_goal else [])
        return WorkerAdapter(env, keys=keys, dim_names=names, action_names=list(COMPASS_NAMES),
                             reset_options=reset_options)
    env = gym.make(env_id, **kwargs)
    return WorkerAdapter(env, reset_options=reset_options)


def describe_space(env) -> dict:
    """dims=[{name, kind, resolution}], actions=[names] of an env or vector env, for the context-map service."""
    if isinstance(env, gym.vector.VectorEnv) and hasattr(env, "envs"):
        env = env.envs[0]
    try:
        describe = env.get_wrapper_attr("space_description")
    except AttributeError:
        describe = None
    if callable(describe):
        return describe()
    return generic_description(env.observation_space, env.action_space)
