"""Top-down pictures of a maze and the robot's trail, drawn from the maze geometry with matplotlib Agg.

No OpenGL is needed: walls come from Maze.segments, the robot and its rays from the env's state.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless machines: never pick an interactive backend
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from .mazes import PALETTE, Maze


def draw_maze(ax, maze: Maze, trail=None, start_xy=None, goal_xy=None, goal_radius: float = 0.45,
              robot_pose=None, robot_radius: float = 0.105, rays=None, title: str | None = None) -> None:
    """Draw walls, goal region, trail (N x 2 world xy), robot (x, y, heading) and rays on an Axes.

    rays: optional (angles relative to heading, distances) to draw from the robot's pose.
    """
    for seg in maze.segments:
        x0, x1, y0, y1 = maze.segment_box(seg)
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=PALETTE[seg.color][1],
                               edgecolor="black", linewidth=0.5))
    if goal_xy is not None:
        ax.add_patch(Circle(goal_xy, goal_radius, facecolor=(0.2, 0.8, 0.2, 0.25), edgecolor="green",
                            linestyle="--", linewidth=1.0))
        ax.plot(*goal_xy, marker="*", color="green", markersize=12, label="goal")
    if trail is not None and len(trail) > 0:
        pts = np.asarray(trail, dtype=float)
        ax.plot(pts[:, 0], pts[:, 1], color="black", linewidth=1.2, alpha=0.8, label="trail")
    if start_xy is not None:
        ax.plot(*start_xy, marker="o", color="black", markersize=6, label="start")
    if robot_pose is not None:
        x, y, th = robot_pose
        if rays is not None:
            angles, dists = rays
            for a, dd in zip(angles, dists):
                ax.plot([x, x + dd * math.cos(th + a)], [y, y + dd * math.sin(th + a)],
                        color="grey", linewidth=0.5, alpha=0.7)
        ax.add_patch(Circle((x, y), robot_radius, facecolor="white", edgecolor="black", linewidth=1.0))
        ax.plot([x, x + robot_radius * math.cos(th)], [y, y + robot_radius * math.sin(th)], color="red")
    ax.set_xlim(-maze.width_m / 2, maze.width_m / 2)
    ax.set_ylim(-maze.height_m / 2, maze.height_m / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)


def _figure_for(env, dpi: int, size_per_cell: float = 0.5) -> Figure:
    u = env.unwrapped
    maze = u.maze
    fig = Figure(figsize=(max(2.0, maze.num_cols * size_per_cell), max(2.0, maze.num_rows * size_per_cell)), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    x, y, th, _, _ = u.world.pose_velocity(u.data)
    dist, _ = u.rays.cast(u.data, x, y, th)
    draw_maze(ax, maze, trail=u.trail, start_xy=u.trail[0] if u.trail else None, goal_xy=u.goal_xy,
              goal_radius=u.goal_radius, robot_pose=(x, y, th), robot_radius=u.world.spec.footprint_radius,
              rays=(u.rays.angles, dist))
    return fig


def render_rgb(env, dpi: int = 80) -> np.ndarray:
    """The env's current picture as an RGB uint8 array (H, W, 3)."""
    fig = _figure_for(env, dpi)
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[:, :, :3])


def save_topdown_png(env, path, dpi: int = 100, title: str | None = None) -> Path:
    """Write a PNG of a ColorMaze env (walls, goal, trail since the last reset, robot and rays)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"save_topdown_png writes PNG files; got {path.name!r}")
    fig = _figure_for(env, dpi, size_per_cell=0.6)
    if title:
        fig.axes[0].set_title(title, fontsize=9)
    fig.savefig(path, format="png")
    return path
