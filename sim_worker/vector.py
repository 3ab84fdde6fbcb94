"""N environments stepped in one process behind Gymnasium's VectorEnv API.

For ColorMaze ids the N envs share one compiled MjModel (one MazeWorld) and each has its own MjData;
for any other id (adapted, see adapters.py) they are N independent envs.

Autoreset is SAME_STEP (gymnasium.vector.AutoresetMode.SAME_STEP): when env i ends at step t, the
obs returned for it at step t is already the first obs of its next episode, and infos carry
  infos["final_obs"][i]   the true last observation s' of the finished episode (object array,
                          mask infos["_final_obs"]), so (s, a, s') stays exact;
  infos["final_info"]     the finished step's info dict, batched (is_success, ...); the top-level
                          infos of a finished env are those of its new episode's reset, so read
                          success from infos["final_info"]["is_success"];
  infos["episode"]        {"r": return, "l": length in actions, "t": simulator steps}, mask "_episode".
next_observations(obs, infos) builds the s' array for a whole batch. Reset options given to reset()
are kept and used for the autoresets that follow (so a start/goal protocol holds for every episode).
"""

from __future__ import annotations

import numpy as np
import gymnasium as gym
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space


class InProcessVectorEnv(gym.vector.VectorEnv):
    """Steps a list of already built envs in a loop; SAME_STEP autoreset (module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, envs: list[gym.Env], seed: int | None = None):
        if not envs:
            raise ValueError("InProcessVectorEnv needs at least one env")
        first = envs[0]
        for e in envs[1:]:
            if e.observation_space != first.observation_space or e.action_space != first.action_space:
                raise ValueError("all envs of a vector must have the same observation and action spaces")
        if not isinstance(first.observation_space, spaces.Box) or len(first.observation_space.shape) != 1:
            raise ValueError(f"vector envs need a flat Box observation space, got {first.observation_space}; "
                             "wrap the env with classmap.sim_worker.adapters.WorkerAdapter")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise ValueError(f"seed must be an int or None, got {seed!r}")
        self.envs = list(envs)
        self.num_envs = len(envs)
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.spec = first.spec
        self.render_mode = None
        self._initial_seed = seed
        self._reset_options: dict | None = None
        dim = self.single_observation_space.shape[0]
        self._obs = np.zeros((self.num_envs, dim), dtype=self.single_observation_space.dtype)
        self._returns = np.zeros(self.num_envs)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)
        self._started = False
        self.closed = False

    @property
    def sim_steps_per_action(self) -> int:
        return int(self.envs[0].get_wrapper_attr("sim_steps_per_action"))

    def reset(self, *, seed=None, options: dict | None = None):
        if seed is None and not self._started:
            seed = self._initial_seed
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        elif isinstance(seed, (list, tuple)) and len(seed) == self.num_envs:
            seeds = list(seed)
        else:
            raise ValueError(f"seed must be None, an int or a list of {self.num_envs} seeds, got {seed!r}")
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be a dict, got {type(options).__name__}")
        infos: dict = {}
        results = [env.reset(seed=s, options=options) for env, s in zip(self.envs, seeds)]
        # Only now, once every env accepted them, keep the options for autoresets.
        self._reset_options = dict(options) if options else None
        for i, (obs, info) in enumerate(results):
            self._obs[i] = obs
            infos = self._add_info(infos, info, i)
        if seeds[0] is not None:
            self.action_space.seed(int(seeds[0]))
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self._started = True
        return self._obs.copy(), infos

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape[:1] != (self.num_envs,):
            raise ValueError(f"expected {self.num_envs} actions, got an array of shape {actions.shape}")
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        infos: dict = {}
        steps_per_action = self.sim_steps_per_action
        for i, env in enumerate(self.envs):
            obs, r, te, tr, info = env.step(actions[i])
            rewards[i], terminated[i], truncated[i] = r, te, tr
            self._returns[i] += r
            self._lengths[i] += 1
            if te or tr:
                episode = {"r": float(self._returns[i]), "l": int(self._lengths[i]),
                           "t": int(self._lengths[i]) * steps_per_action}
                infos = self._add_info(infos, {"final_obs": obs, "final_info": info, "episode": episode}, i)
                obs, info = env.reset(options=self._reset_options)
                self._returns[i] = 0.0
                self._lengths[i] = 0
            self._obs[i] = obs
            infos = self._add_info(infos, info, i)
        return self._obs.copy(), rewards, terminated, truncated, infos

    def close_extras(self, **kwargs):
        for env in self.envs:
            env.close()


def next_observations(obs: np.ndarray, infos: dict) -> np.ndarray:
    """The s' of every env for the step just taken: obs, with finished envs' rows set to final_obs."""
    next_obs = np.array(obs, copy=True)
    mask = infos.get("_final_obs")
    if mask is not None:
        for i in np.flatnonzero(mask):
            next_obs[i] = infos["final_obs"][i]
    return next_obs
