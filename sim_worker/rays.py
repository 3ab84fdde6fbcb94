"""A ring of horizontal range rays, cast in one mujoco.mj_multiRay call.

Rays see only geom group 0 (the walls), so the robot never hits itself and the robot's own geom
poses need not be current: walls are static, and a cast needs only the ray origin and heading,
which the caller reads from qpos right after the last simulator step. That keeps the reading exact
at decision time without an extra mj_forward.
"""

from __future__ import annotations

import mujoco
import numpy as np

WALL_GROUP = 0


class RayRing:
    """K rays at angles 2*pi*k/K from the robot's heading (k = 0 straight ahead, counter-clockwise).

    cast() returns (distances[K] in metres, clipped to max_range when nothing is hit, colours[K] as
    palette indices, 0 = nothing hit within max_range).
    """

    def __init__(self, model: mujoco.MjModel, geom_color: np.ndarray, num_rays: int = 16,
                 max_range: float = 3.5, height: float = 0.15):
        if isinstance(num_rays, bool) or not isinstance(num_rays, (int, np.integer)) or num_rays < 1:
            raise ValueError(f"num_rays must be a positive int, got {num_rays!r}")
        max_range = float(max_range)
        if not np.isfinite(max_range) or max_range <= 0:
            raise ValueError(f"max_range must be a positive finite distance, got {max_range!r}")
        if geom_color.shape != (model.ngeom + 1,):
            raise ValueError("geom_color must have one entry per geom plus one for 'no hit' (index 0)")
        self.model = model
        self.num_rays = int(num_rays)
        self.max_range = max_range
        self.height = float(height)
        self.angles = 2.0 * np.pi * np.arange(self.num_rays) / self.num_rays
        self._cos = np.cos(self.angles)
        self._sin = np.sin(self.angles)
        self._geom_color = geom_color  # geom id + 1 -> palette index; [0] is "no hit"
        self._geomgroup = np.zeros(6, dtype=np.uint8)
        self._geomgroup[WALL_GROUP] = 1
        self._pnt = np.zeros(3)
        self._vec = np.zeros((self.num_rays, 3))
        self._geomid = np.zeros(self.num_rays, dtype=np.int32)
        self._dist = np.zeros(self.num_rays)

    def cast(self, data: mujoco.MjData, x: float, y: float, heading: float) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(heading), np.sin(heading)
        self._pnt[0], self._pnt[1], self._pnt[2] = x, y, self.height
        # Rotate the ring into the world frame: (cos(a+h), sin(a+h)).
        self._vec[:, 0] = c * self._cos - s * self._sin
        self._vec[:, 1] = s * self._cos + c * self._sin
        mujoco.mj_multiRay(self.model, data, self._pnt, self._vec.reshape(-1), self._geomgroup, 1, -1,
                           self._geomid, self._dist, None, self.num_rays, self.max_range)
        # The cutoff culls geoms by bounding volume only, so a hit beyond max_range can come back.
        hit = (self._geomid >= 0) & (self._dist <= self.max_range)
        dist = np.where(hit, self._dist, self.max_range)
        colors = np.where(hit, self._geom_color[self._geomid + 1], 0)
        return dist, colors
