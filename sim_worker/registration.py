"""Gymnasium ids of the ColorMaze envs (registered by `import classmap.sim_worker`).

The horizon is the env's own ``max_episode_steps`` (in actions), not a TimeLimit wrapper, so the
in-process vector can build the same env without wrappers.
"""

from __future__ import annotations

import gymnasium as gym

ENTRY_POINT = "classmap.sim_worker.robot_env:ColorMazeEnv"

MACRO_ACTIONS = {"control_period": 2.0, "forward_distance": 0.4, "back_distance": 0.2}

#: id -> default kwargs; every kwarg of ColorMazeEnv (maze=, robot=, num_rays=, ...) can override them.
COLOR_MAZE_IDS: dict[str, dict] = {
    "classmap/ColorMaze-v0": {},  # the coloured labyrinth; pass maze= for another layout
    "classmap/ColorMaze_UMaze-v0": {"maze": "umaze"},
    "classmap/ColorMaze_Medium-v0": {"maze": "medium"},
    "classmap/ColorMaze_Large-v0": {"maze": "large"},
    "classmap/ColorMaze_Labyrinth-v0": {"maze": "labyrinth"},
    "classmap/ColorMazeContinuous-v0": {"action_type": "continuous"},
    # The learning benchmark's coloured mazes: macro-actions of 2 s (0.4 m forward, 0.2 m back, turns of
    # 45 degrees, within the robot's speed limits), so that a maze cell is a few decisions, not ten.
    "classmap/ColorMazeMacro_UMaze-v0": {"maze": "umaze", **MACRO_ACTIONS, "max_episode_steps": 150},
    "classmap/ColorMazeMacro_Medium-v0": {"maze": "medium", **MACRO_ACTIONS, "max_episode_steps": 300},
}


def register_all() -> None:
    for env_id, kwargs in COLOR_MAZE_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=ENTRY_POINT, kwargs=dict(kwargs))


def is_color_maze(env_id: str) -> bool:
    spec = gym.registry.get(env_id)
    return spec is not None and spec.entry_point == ENTRY_POINT
