"""Baseline agents of the learning benchmark (bench/learning.py): what CLASS is measured against.

Every agent has the harness's shape:

    agent.act(obs, greedy=False) -> int      # greedy=True: the learned policy, no exploration
    agent.observe(obs, action, reward, next_obs, terminated, truncated)
    agent.memory() -> int                     # table entries (or parameters) it holds

* RandomAgent: uniform actions.
* GridQLearning: tabular Q-learning on a uniform grid of the maze's free space (1 m = the maze's own
  cells, or 0.5 m), epsilon-greedy.
* GridRMax: model-based counts on the same grid (n(s,a), n(s,a,s'), reward sums) with R-max planning
  (value iteration; pairs tried fewer than `known_after` times are worth v_max).
* DQN (stable-baselines3 defaults) is driven by bench/learning.py itself (SB3 owns its loop).

The grid agents are told the maze's cell size and extent by a person (MazeGrid); CLASS is not.
On ColorMaze (a robot with a heading) the grid also bins the heading (8 bins by default), since
position alone does not say what "forward" does.
"""

from __future__ import annotations

import math

import numpy as np


class MazeGrid:
    """Uniform grid over the interior of a maze (the free cells' bounding box): state -> cell index.

    walls: (H, W) bool, True = wall, row 0 at the top (gymnasium-robotics' cell frame, origin at the
    map centre, x right, y up); cell_size: metres per maze cell; resolution: grid cell in metres;
    heading_bins: 0 for a point robot, else bins of the heading read from obs[2:4] as (cos, sin).
    """

    def __init__(self, walls, cell_size: float = 1.0, resolution: float = 1.0, heading_bins: int = 0):
        walls = np.asarray(walls, bool)
        if walls.ndim != 2 or walls.shape[0] < 3 or walls.shape[1] < 3:
            raise ValueError(f"walls must be a 2-D grid of at least 3x3 cells, got shape {walls.shape}")
        if not (cell_size > 0 and resolution > 0):
            raise ValueError("cell_size and resolution must be positive")
        if heading_bins < 0:
            raise ValueError("heading_bins must be >= 0")
        self.walls = walls
        self.cell_size = float(cell_size)
        self.resolution = float(resolution)
        self.heading_bins = int(heading_bins)
        H, W = walls.shape
        self.x0 = -W * cell_size / 2 + cell_size  # left edge of the interior (inside the outer wall)
        self.y0 = H * cell_size / 2 - cell_size   # top edge of the interior
        self.nx = int(round((W - 2) * cell_size / resolution))
        self.ny = int(round((H - 2) * cell_size / resolution))
        self.n_cells = self.nx * self.ny * max(1, self.heading_bins)

    def index(self, obs) -> int:
        obs = np.asarray(obs, np.float64)
        ix = min(max(int(math.floor((obs[0] - self.x0) / self.resolution)), 0), self.nx - 1)
        iy = min(max(int(math.floor((self.y0 - obs[1]) / self.resolution)), 0), self.ny - 1)
        cell = iy * self.nx + ix
        if self.heading_bins:
            theta = math.atan2(obs[3], obs[2]) % (2 * math.pi)
            hb = int(theta / (2 * math.pi) * self.heading_bins) % self.heading_bins
            cell = cell * self.heading_bins + hb
        return cell

    def maze_cell(self, obs) -> tuple[int, int]:
        """(row, col) of the maze cell under obs[:2] (for coverage counts)."""
        H, W = self.walls.shape
        col = int(math.floor((obs[0] + W * self.cell_size / 2) / self.cell_size))
        row = int(math.floor((H * self.cell_size / 2 - obs[1]) / self.cell_size))
        return min(max(row, 0), H - 1), min(max(col, 0), W - 1)


def maze_geometry(env) -> tuple[np.ndarray, float, int]:
    """(walls (H, W) bool, cell size in m, heading bins the grid baselines use) of a maze env."""
    u = env.unwrapped
    maze = getattr(u, "maze", None)
    if maze is not None and hasattr(maze, "maze_map"):  # gymnasium-robotics PointMaze / AntMaze
        walls = np.array([[c == 1 for c in row] for row in maze.maze_map], bool)
        return walls, float(maze.maze_size_scaling), 0
    if maze is not None and hasattr(maze, "walls") and hasattr(maze, "cell_size"):  # classmap ColorMaze
        return np.asarray(maze.walls, bool), float(maze.cell_size), 8
    raise ValueError(f"not a maze env: {type(u).__name__} has no maze layout")


class RandomAgent:
    name = "random"

    def __init__(self, n_actions: int, seed: int = 0):
        self.n_actions = int(n_actions)
        self.rng = np.random.default_rng(seed)

    def act(self, obs, greedy: bool = False) -> int:
        return int(self.rng.integers(self.n_actions))

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        pass

    def memory(self) -> int:
        return 0


class GridQLearning:
    """Tabular Q-learning on a MazeGrid: alpha 0.5, gamma 0.99, epsilon 0.1, Q initialised to 0.

    Zero initialisation with a sparse reward makes it a random walk until the first success, as in
    the textbook agent the anchors were measured with; ties go at random.
    """

    def __init__(self, grid: MazeGrid, n_actions: int, alpha: float = 0.5, gamma: float = 0.99,
                 epsilon: float = 0.1, seed: int = 0):
        self.grid = grid
        self.n_actions = int(n_actions)
        self.alpha, self.gamma, self.epsilon = float(alpha), float(gamma), float(epsilon)
        self.q = np.zeros((grid.n_cells, self.n_actions))
        self.rng = np.random.default_rng(seed)
        self.name = f"q-learning {grid.resolution:g} m"

    def _argmax(self, row: np.ndarray) -> int:
        best = np.flatnonzero(row == row.max())
        return int(best[self.rng.integers(len(best))])

    def act(self, obs, greedy: bool = False) -> int:
        if not greedy and self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.n_actions))
        return self._argmax(self.q[self.grid.index(obs)])

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        s, s2 = self.grid.index(obs), self.grid.index(next_obs)
        target = reward + (0.0 if terminated else self.gamma * self.q[s2].max())
        self.q[s, action] += self.alpha * (target - self.q[s, action])

    def memory(self) -> int:
        return int(self.q.size)


class GridRMax:
    """Model-based counts on a MazeGrid with R-max planning (value iteration, known after m tries).

    Replans after every transition that makes a pair known or reaches the goal, else every
    `replan_every` transitions. Transitions are kept sparse ((s, a, s') edges with counts) and
    value iteration is warm-started from the previous values, so a replan costs O(edges) per sweep.
    """

    def __init__(self, grid: MazeGrid, n_actions: int, gamma: float = 0.97, known_after: int = 3,
                 replan_every: int = 10, seed: int = 0):
        self.grid = grid
        self.n_actions = int(n_actions)
        self.gamma = float(gamma)
        self.known_after = int(known_after)
        self.replan_every = int(replan_every)
        S, A = grid.n_cells, self.n_actions
        self.n_sa = np.zeros((S, A))
        self.r_sa = np.zeros((S, A))
        self._edge_of: dict[tuple[int, int, int], int] = {}
        self._src = np.zeros(1024, np.int64)
        self._dst = np.zeros(1024, np.int64)
        self._cnt = np.zeros(1024)
        self._n_edges = 0
        self.q_explore = np.zeros((S, A))
        self.q_exploit = np.zeros((S, A))
        self._v = {True: np.zeros(S), False: np.zeros(S)}
        self.rng = np.random.default_rng(seed)
        self._since = 0
        self._last = -1
        self.name = f"r-max {grid.resolution:g} m"

    def plan(self, sweeps: int = 500, tol: float = 1e-5) -> None:
        S, A = self.n_sa.shape
        n = np.maximum(self.n_sa, 1.0)
        r_hat = self.r_sa / n
        k = self._n_edges
        src, dst, cnt = self._src[:k], self._dst[:k], self._cnt[:k]
        p = cnt / n.reshape(-1)[src]  # continuation probabilities (terminal mass is missing)
        v_max = 1.0 / (1.0 - self.gamma)
        unknown = self.n_sa < self.known_after
        for optimistic in (True, False):
            v = self._v[optimistic]
            for _ in range(sweeps):
                future = np.bincount(src, weights=p * v[dst], minlength=S * A).reshape(S, A)
                q = r_hat + self.gamma * future
                q = np.where(unknown, v_max, q) if optimistic else np.where(self.n_sa == 0, 0.0, q)
                v_new = q.max(1)
                delta = np.max(np.abs(v_new - v))
                v = v_new
                if delta < tol:
                    break
            self._v[optimistic] = v
            if optimistic:
                self.q_explore = q
            else:
                self.q_exploit = q
        self._since = 0

    def act(self, obs, greedy: bool = False) -> int:
        row = (self.q_exploit if greedy else self.q_explore)[self.grid.index(obs)]
        best = np.flatnonzero(row >= row.max() - 1e-9)
        # Ties keep the previous action: with momentum, one press from rest barely moves the point,
        # so random tie-breaking would "learn" that every action self-loops in the start cell.
        if self._last in best:
            return self._last
        self._last = int(best[self.rng.integers(len(best))])
        return self._last

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        s, s2 = self.grid.index(obs), self.grid.index(next_obs)
        self.n_sa[s, action] += 1
        self.r_sa[s, action] += reward
        if not terminated:
            key = (s, int(action), s2)
            e = self._edge_of.get(key)
            if e is None:
                e = self._edge_of[key] = self._n_edges
                if e == len(self._src):
                    self._src, self._dst, self._cnt = (np.concatenate([x, np.zeros_like(x)])
                                                       for x in (self._src, self._dst, self._cnt))
                self._src[e] = s * self.n_actions + int(action)
                self._dst[e] = s2
                self._n_edges += 1
            self._cnt[e] += 1
        self._since += 1
        if terminated or truncated:
            self._last = -1
        if self.n_sa[s, action] == self.known_after or reward > 0 or self._since >= self.replan_every:
            self.plan()

    def memory(self) -> int:
        return int(self.n_sa.size)


def make_baseline(name: str, env, seed: int = 0):
    """random | q1 | q05 | rmax1 | rmax05 for a maze env (grids from maze_geometry)."""
    n_actions = int(env.action_space.n)
    if name == "random":
        return RandomAgent(n_actions, seed)
    if name in ("q1", "q05", "rmax1", "rmax05"):
        walls, cell, heading_bins = maze_geometry(env)
        res = cell if name.endswith("1") else cell / 2
        grid = MazeGrid(walls, cell, res, heading_bins)
        if name.startswith("q"):
            return GridQLearning(grid, n_actions, seed=seed)
        return GridRMax(grid, n_actions, seed=seed)
    raise ValueError(f"unknown baseline {name!r}; choose random, q1, q05, rmax1, rmax05 (dqn runs in learning.py)")
