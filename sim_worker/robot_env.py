"""ColorMaze: a differential-drive robot (Turtlebot3 Burger sized) in a MuJoCo maze with coloured walls.

World: one box geom per wall segment of a Maze (1 m cells, gymnasium-robotics' cell frame), walls
in geom group 0 with their palette colour. The MJCF is built in code.

Robots (``robot=``):
  * "kinematic" (default): a planar body (slide x, slide y, hinge yaw) carrying a sphere bumper of
    the Burger's footprint radius; three velocity servos on a body-frame site drive forward speed,
    yaw rate and hold lateral speed at zero. That is the unicycle kinematics of a diff drive, with a
    first-order response; no floor contacts, so one simulator step is cheap. bench/sim.py measures
    how far it departs from the wheeled model on the same macro-actions.
  * "wheeled": a free body on a floor with two driven wheels (radius 0.033 m, separation 0.160 m,
    velocity servos on the wheel hinges) and a frictionless caster, the same bumper.
Both bump into walls through MuJoCo contacts (sphere-box, which is exact for a disc in the plane).

Observation (float64, D = 6 + 2K): x, y, cos(theta), sin(theta) (odometry pose, noise-free: read
from the simulator), v, omega (body-frame forward speed and yaw rate), then K ray distances
(metres, max_range when nothing is hit) and K ray colours (palette index, 0 = nothing hit). Rays
start at angle 0 (ahead) and go counter-clockwise.

Actions: Discrete(4) macro-actions 0 forward, 1 turn left, 2 turn right, 3 back (a fixed distance or
angle, commanded as a constant (v, omega) for the control period), or with
``action_type="continuous"`` a Box(-1, 1, (2,)) of (v, omega) as fractions of the Burger's limits
(0.22 m/s, 2.84 rad/s), held for the control period. Each action runs
``sim_steps_per_action`` MuJoCo steps; the servos are the low-level controller.

Reward: +goal_reward and termination when the robot's centre is within goal_radius of the goal
cell's centre (tested at decision time), -bump_penalty when the bumper touched a wall during the
action (tested at every simulator step), -step_cost per action. Truncation after max_episode_steps
actions. info: is_success, bumped, cell (row, col), goal_cell, sim_steps.

Rays are cast once per action, at decision time (mj_multiRay, one call), which is when the
observation is emitted, so the observation is exact; nothing in between needs them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from .mazes import BENCHMARK_CELLS, NUM_COLORS, PALETTE, Maze, get_maze
from .rays import WALL_GROUP, RayRing

ROBOTS = ("kinematic", "wheeled")
ACTION_NAMES = ("forward", "left", "right", "back")
DEFAULT_TIMESTEP = {"kinematic": 0.01, "wheeled": 0.005}
DEFAULT_HORIZON = {"umaze": 500, "medium": 1000, "large": 2000, "labyrinth": 1500, "open": 500}
ROBOT_GROUP = 3
FLOOR_GROUP = 2


@dataclass(frozen=True)
class BurgerSpec:
    """Turtlebot3 Burger numbers (ROBOTIS e-manual) the models are built from."""

    wheel_radius: float = 0.033
    wheel_separation: float = 0.160
    footprint_radius: float = 0.105
    mass: float = 1.0
    max_speed: float = 0.22  # m/s
    max_turn_rate: float = 2.84  # rad/s
    lidar_height: float = 0.15  # bumper centre and ray origin above the floor
    response_time: float = 0.05  # s, time constant of the velocity servos


BURGER = BurgerSpec()
WALL_HEIGHT = 0.5


def _walls_xml(maze: Maze) -> str:
    parts = []
    for k, seg in enumerate(maze.segments):
        x0, x1, y0, y1 = maze.segment_box(seg)
        rgba = " ".join(f"{v:.3f}" for v in PALETTE[seg.color][1])
        parts.append(
            f'<geom name="wall{k}" type="box" pos="{(x0 + x1) / 2:.6f} {(y0 + y1) / 2:.6f} {WALL_HEIGHT / 2}" '
            f'size="{(x1 - x0) / 2:.6f} {(y1 - y0) / 2:.6f} {WALL_HEIGHT / 2}" rgba="{rgba}" '
            f'group="{WALL_GROUP}" contype="1" conaffinity="0"/>'
        )
    return "\n    ".join(parts)


def build_mjcf(maze: Maze, robot: str = "kinematic", timestep: float | None = None,
               spec: BurgerSpec = BURGER) -> str:
    """MJCF text of the maze with the chosen robot at the origin (reset() places it)."""
    if robot not in ROBOTS:
        raise ValueError(f"unknown robot {robot!r}; choose one of {ROBOTS}")
    dt = DEFAULT_TIMESTEP[robot] if timestep is None else float(timestep)
    # Collision bits: walls (contype 1) touch the bumper (conaffinity 1); the floor (contype 2)
    # touches wheels and caster (conaffinity 2); nothing else collides.
    bumper = (f'<geom name="bumper" type="sphere" size="{spec.footprint_radius}" pos="0 0 {{z}}" '
              f'group="{ROBOT_GROUP}" contype="0" conaffinity="1" rgba="0.2 0.2 0.2 1" {{mass}}/>')
    touch_site = (f'<site name="bumper_zone" type="cylinder" size="{spec.footprint_radius + 0.02} 0.06" '
                  f'pos="0 0 {{z}}" rgba="0 0 0 0"/>')
    if robot == "kinematic":
        m = spec.mass
        # Planar yaw inertia of a uniform disc of the footprint radius.
        izz = 0.5 * m * spec.footprint_radius ** 2
        kv_lin = m / spec.response_time
        kv_yaw = izz / spec.response_time
        body = f"""
    <body name="robot" pos="0 0 {spec.lidar_height}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{m}" diaginertia="{izz / 2} {izz / 2} {izz}"/>
      {bumper.format(z=0, mass='mass="0"')}
      {touch_site.format(z=0)}
      <site name="base" pos="0 0 0"/>
    </body>"""
        actuators = f"""
    <velocity name="forward" site="base" gear="1 0 0 0 0 0" kv="{kv_lin}"/>
    <velocity name="lateral" site="base" gear="0 1 0 0 0 0" kv="{kv_lin}"/>
    <velocity name="turn" site="base" gear="0 0 0 0 0 1" kv="{kv_yaw}"/>"""
        floor = ""
        gravity = "0 0 0"
    else:
        r, half_l = spec.wheel_radius, spec.wheel_separation / 2
        wheel_mass = 0.03
        chassis_mass = spec.mass - 2 * wheel_mass - 0.01
        # Gearbox inertia reflected to each wheel (a Dynamixel's rotor through ~258:1 is larger still);
        # without it the light wheels make the servo-contact loop chatter.
        armature = 0.001
        # Wheel servo gain giving the forward time constant of the kinematic model:
        # 2 kv (v_cmd - v) / r^2 drives mass m plus 2 armature / r^2  =>  kv = (m r^2 / 2 + armature) / tau.
        kv_wheel = (spec.mass * r ** 2 / 2 + armature) / spec.response_time
        wheel = ('<body name="wheel_{side}" pos="0 {y} {r}">'
                 '<joint name="wheel_{side}" type="hinge" axis="0 1 0" damping="0.0001" armature="{arm}"/>'
                 '<geom type="sphere" size="{r}" mass="{wm}" group="{g}" '
                 'contype="0" conaffinity="2" condim="3" friction="1.0 0.005 0.0001" rgba="0.1 0.1 0.1 1"/>'
                 '</body>')
        body = f"""
    <body name="robot" pos="0 0 0">
      <freejoint name="root"/>
      <geom name="chassis" type="cylinder" size="0.07 0.05" pos="-0.02 0 0.09" mass="{chassis_mass}"
            group="{ROBOT_GROUP}" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
      {bumper.format(z=spec.lidar_height, mass='mass="0"')}
      {touch_site.format(z=spec.lidar_height)}
      <geom name="caster" type="sphere" size="0.01" pos="-0.081 0 0.01" mass="0.01" group="{ROBOT_GROUP}"
            contype="0" conaffinity="2" condim="1" priority="1" rgba="0.5 0.5 0.5 1"/>
      <site name="base" pos="0 0 {spec.lidar_height}"/>
      {wheel.format(side="left", y=half_l, r=r, wm=wheel_mass, g=ROBOT_GROUP, arm=armature)}
      {wheel.format(side="right", y=-half_l, r=r, wm=wheel_mass, g=ROBOT_GROUP, arm=armature)}
    </body>"""
        actuators = f"""
    <velocity name="wheel_left" joint="wheel_left" kv="{kv_wheel}"/>
    <velocity name="wheel_right" joint="wheel_right" kv="{kv_wheel}"/>"""
        size = max(maze.width_m, maze.height_m)
        floor = (f'<geom name="floor" type="plane" size="{size} {size} 0.1" group="{FLOOR_GROUP}" '
                 f'contype="2" conaffinity="0" friction="1.0 0.005 0.0001" rgba="0.8 0.8 0.8 1"/>')
        gravity = "0 0 -9.81"
    return f"""<mujoco model="colormaze_{maze.name}_{robot}">
  <compiler angle="radian"/>
  <option timestep="{dt}" integrator="implicitfast" gravity="{gravity}"/>
  <worldbody>
    {floor}
    {_walls_xml(maze)}
    {body}
  </worldbody>
  <actuator>{actuators}
  </actuator>
  <sensor>
    <touch name="bump" site="bumper_zone"/>
  </sensor>
</mujoco>
"""


class MazeWorld:
    """A compiled maze + robot model and its lookup tables; read-only, so many MjData can share it."""

    def __init__(self, maze="labyrinth", robot: str = "kinematic", timestep: float | None = None,
                 spec: BurgerSpec = BURGER):
        self.maze = get_maze(maze)
        if robot not in ROBOTS:
            raise ValueError(f"unknown robot {robot!r}; choose one of {ROBOTS}")
        if timestep is not None:
            timestep = float(timestep)
            if not (np.isfinite(timestep) and 0 < timestep <= 0.05):
                raise ValueError(f"timestep must be in (0, 0.05] s, got {timestep!r}")
        self.robot = robot
        self.spec = spec
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.maze, robot, timestep, spec))
        m = self.model
        # geom id + 1 -> palette index (0 for "no hit" and for non-wall geoms).
        self.geom_color = np.zeros(m.ngeom + 1, dtype=np.int64)
        for k, seg in enumerate(self.maze.segments):
            self.geom_color[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"wall{k}") + 1] = seg.color
        self.touch_adr = int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "bump")])
        self.robot_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot")

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def new_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)

    # ---- state access, per robot model --------------------------------------------------------
    def set_pose(self, data: mujoco.MjData, x: float, y: float, heading: float) -> None:
        mujoco.mj_resetData(self.model, data)
        if self.robot == "kinematic":
            data.qpos[:3] = (x, y, heading)
        else:
            data.qpos[:3] = (x, y, 0.0)
            data.qpos[3:7] = (math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2))
        mujoco.mj_forward(self.model, data)

    def pose_velocity(self, data: mujoco.MjData) -> tuple[float, float, float, float, float]:
        """(x, y, heading, forward speed, yaw rate) from qpos/qvel, current right after mj_step."""
        q, dq = data.qpos, data.qvel
        if self.robot == "kinematic":
            x, y, th = q[0], q[1], q[2]
            v = math.cos(th) * dq[0] + math.sin(th) * dq[1]
            return float(x), float(y), float(th), float(v), float(dq[2])
        w, qx, qy, qz = q[3], q[4], q[5], q[6]
        th = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        v = math.cos(th) * dq[0] + math.sin(th) * dq[1]
        return float(q[0]), float(q[1]), th, v, float(dq[5])  # free joint: angular velocity in body frame

    def set_command(self, data: mujoco.MjData, v: float, omega: float) -> None:
        if self.robot == "kinematic":
            data.ctrl[0], data.ctrl[1], data.ctrl[2] = v, 0.0, omega
        else:
            r, half_l = self.spec.wheel_radius, self.spec.wheel_separation / 2
            data.ctrl[0] = (v - omega * half_l) / r  # left wheel (+y side)
            data.ctrl[1] = (v + omega * half_l) / r


def _positive(name: str, value, allow_zero: bool = False) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} finite number, got {value!r}")
    return value


class ColorMazeEnv(gym.Env):
    """Gymnasium env of the module docstring. Pass ``world=`` to share a compiled MazeWorld."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, maze="labyrinth", robot: str = "kinematic", action_type: str = "discrete",
                 num_rays: int = 16, max_range: float = 3.5, control_period: float = 0.5,
                 timestep: float | None = None, forward_distance: float = 0.1, back_distance: float = 0.05,
                 turn_angle: float = math.pi / 4, reset_cell=None, goal_cell=None, goal_radius: float = 0.45,
                 goal_reward: float = 1.0, bump_penalty: float = 0.1, step_cost: float = 0.0,
                 max_episode_steps: int | None = None, reset_noise: float = 0.0, random_heading: bool = True,
                 render_mode: str | None = None, world: MazeWorld | None = None):
        if world is None:
            world = MazeWorld(maze, robot, timestep)
        elif not isinstance(world, MazeWorld):
            raise ValueError(f"world must be a MazeWorld, got {type(world).__name__}")
        self.world = world
        self.maze = world.maze
        if action_type not in ("discrete", "continuous"):
            raise ValueError(f"action_type must be 'discrete' or 'continuous', got {action_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.action_type = action_type
        self.render_mode = render_mode
        spec = world.spec
        self.control_period = _positive("control_period", control_period)
        steps = self.control_period / world.timestep
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ValueError(f"control_period {control_period} s is not a whole number of {world.timestep} s steps")
        self.sim_steps_per_action = int(round(steps))
        self.forward_speed = _positive("forward_distance", forward_distance) / self.control_period
        self.back_speed = _positive("back_distance", back_distance) / self.control_period
        self.turn_rate = _positive("turn_angle", turn_angle) / self.control_period
        if max(self.forward_speed, self.back_speed) > spec.max_speed + 1e-9:
            raise ValueError(f"forward/back distance per {self.control_period} s exceeds the robot's "
                             f"{spec.max_speed} m/s")
        if self.turn_rate > spec.max_turn_rate + 1e-9:
            raise ValueError(f"turn_angle per {self.control_period} s exceeds the robot's {spec.max_turn_rate} rad/s")
        self.goal_radius = _positive("goal_radius", goal_radius)
        self.goal_reward = _positive("goal_reward", goal_reward, allow_zero=True)
        self.bump_penalty = _positive("bump_penalty", bump_penalty, allow_zero=True)
        self.step_cost = _positive("step_cost", step_cost, allow_zero=True)
        self.reset_noise = _positive("reset_noise", reset_noise, allow_zero=True)
        if self.reset_noise > 0.5 * self.maze.cell_size - spec.footprint_radius:
            raise ValueError(f"reset_noise {reset_noise} m would let the robot start inside a wall")
        self.random_heading = bool(random_heading)
        if max_episode_steps is None:
            max_episode_steps = DEFAULT_HORIZON.get(self.maze.name, 1000)
        if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)) \
                or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive int, got {max_episode_steps!r}")
        self.max_episode_steps = int(max_episode_steps)
        defaults = BENCHMARK_CELLS.get(self.maze.name, {})
        free = self.maze.free_cells()
        self.default_reset_cell = self.maze.validate_cell(
            reset_cell if reset_cell is not None else defaults.get("reset_cell", free[0]), "reset_cell")
        self.default_goal_cell = self.maze.validate_cell(
            goal_cell if goal_cell is not None else defaults.get("goal_cell", free[-1]), "goal_cell")
        self._check_start_goal(self.default_reset_cell, self.default_goal_cell)

        self.rays = RayRing(world.model, world.geom_color, num_rays, max_range, spec.lidar_height)
        self.data = world.new_data()
        k = self.rays.num_rays
        # Speeds are bounded (and clipped in _observe) well above the Burger's limits, which only a
        # collision transient could exceed.
        self._speed_bounds = (4.0 * spec.max_speed, 4.0 * spec.max_turn_rate)
        vb, wb = self._speed_bounds
        lo = np.concatenate([[-self.maze.width_m / 2, -self.maze.height_m / 2, -1.0, -1.0, -vb, -wb],
                             np.zeros(k), np.zeros(k)])
        hi = np.concatenate([[self.maze.width_m / 2, self.maze.height_m / 2, 1.0, 1.0, vb, wb],
                             np.full(k, self.rays.max_range), np.full(k, NUM_COLORS - 1)])
        self.observation_space = spaces.Box(lo, hi, dtype=np.float64)
        if action_type == "discrete":
            self.action_space = spaces.Discrete(len(ACTION_NAMES))
            self._commands = ((self.forward_speed, 0.0), (0.0, self.turn_rate), (0.0, -self.turn_rate),
                              (-self.back_speed, 0.0))
        else:
            self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.goal_cell = self.default_goal_cell
        self.goal_xy = self.maze.cell_to_xy(self.goal_cell)
        self.trail: list[tuple[float, float]] = []
        self._elapsed = 0
        self._needs_reset = True

    # ---- helpers ------------------------------------------------------------------------------
    def _check_start_goal(self, start, goal) -> None:
        if np.linalg.norm(self.maze.cell_to_xy(start) - self.maze.cell_to_xy(goal)) <= self.goal_radius:
            raise ValueError(f"reset_cell {start} lies in the goal region of goal_cell {goal}")
        if not self.maze.reachable(start, goal):
            raise ValueError(f"goal_cell {goal} cannot be reached from reset_cell {start} in maze {self.maze.name!r}")

    def _observe(self) -> np.ndarray:
        x, y, th, v, w = self.world.pose_velocity(self.data)
        dist, colors = self.rays.cast(self.data, x, y, th)
        obs = np.empty(self.observation_space.shape, dtype=np.float64)
        vb, wb = self._speed_bounds
        obs[:6] = (x, y, math.cos(th), math.sin(th), min(max(v, -vb), vb), min(max(w, -wb), wb))
        k = self.rays.num_rays
        obs[6:6 + k] = dist
        obs[6 + k:] = colors
        return obs

    def _info(self, obs: np.ndarray, success: bool, bumped: bool) -> dict:
        return {"is_success": success, "bumped": bumped, "cell": self.maze.xy_to_cell(obs[:2]),
                "goal_cell": self.goal_cell, "sim_steps": self._elapsed * self.sim_steps_per_action}

    # ---- Gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = {} if options is None else options
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict, got {type(options).__name__}")
        unknown = set(options) - {"reset_cell", "goal_cell", "start_heading"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: reset_cell, goal_cell, start_heading")
        start = options.get("reset_cell")
        goal = options.get("goal_cell")
        start = self.default_reset_cell if start is None else self.maze.validate_cell(start, "reset_cell")
        goal = self.default_goal_cell if goal is None else self.maze.validate_cell(goal, "goal_cell")
        self._check_start_goal(start, goal)
        heading = options.get("start_heading")
        if heading is not None:
            try:
                heading = float(heading)
            except (TypeError, ValueError):
                raise ValueError(f"start_heading must be an angle in radians, got {heading!r}") from None
            if not np.isfinite(heading):
                raise ValueError(f"start_heading must be finite, got {heading!r}")
        # Options are valid: only now touch the RNG and the state, so a rejected reset changes nothing.
        super().reset(seed=seed)
        self.goal_cell = goal
        self.goal_xy = self.maze.cell_to_xy(goal)
        xy = self.maze.cell_to_xy(start)
        if self.reset_noise > 0:
            xy = xy + self.np_random.uniform(-self.reset_noise, self.reset_noise, size=2)
        if heading is None:
            heading = float(self.np_random.uniform(-math.pi, math.pi)) if self.random_heading else 0.0
        self.world.set_pose(self.data, float(xy[0]), float(xy[1]), heading)
        self._elapsed = 0
        self._needs_reset = False
        obs = self._observe()
        self.trail = [(float(obs[0]), float(obs[1]))]
        return obs, self._info(obs, False, False)

    def command_for(self, action) -> tuple[float, float]:
        """(v m/s, omega rad/s) that an action commands for one control period."""
        if self.action_type == "discrete":
            if isinstance(action, (bool, np.bool_)):
                raise ValueError(f"action must be an int in [0, {len(ACTION_NAMES)}), got {action!r}")
            try:
                index = int(action)
            except (TypeError, ValueError):
                raise ValueError(f"action must be an int in [0, {len(ACTION_NAMES)}), got {action!r}") from None
            if index != action or not 0 <= index < len(ACTION_NAMES):
                raise ValueError(f"action must be an int in [0, {len(ACTION_NAMES)}), got {action!r}")
            return self._commands[index]
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"continuous action must be 2 finite numbers (v, omega) in [-1, 1], got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        return float(a[0]) * self.world.spec.max_speed, float(a[1]) * self.world.spec.max_turn_rate

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        v, w = self.command_for(action)
        m, d, touch = self.world.model, self.data, self.world.touch_adr
        self.world.set_command(d, v, w)
        bumped = False
        # Per-step contact test: a bump shorter than the control period still counts.
        for _ in range(self.sim_steps_per_action):
            mujoco.mj_step(m, d)
            if d.sensordata[touch] > 0.0:
                bumped = True
        self._elapsed += 1
        obs = self._observe()
        self.trail.append((float(obs[0]), float(obs[1])))
        success = bool(math.hypot(obs[0] - self.goal_xy[0], obs[1] - self.goal_xy[1]) <= self.goal_radius)
        reward = self.goal_reward * success - self.bump_penalty * bumped - self.step_cost
        terminated = success
        truncated = (not terminated) and self._elapsed >= self.max_episode_steps
        self._needs_reset = terminated or truncated
        return obs, float(reward), terminated, truncated, self._info(obs, success, bumped)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        from .render import render_rgb

        return render_rgb(self)

    # ---- description for the context-map service ---------------------------------------------
    def space_description(self) -> dict:
        dims = [
            {"name": "x", "kind": "continuous", "resolution": 0.01},
            {"name": "y", "kind": "continuous", "resolution": 0.01},
            {"name": "cos_theta", "kind": "continuous", "resolution": 0.01},
            {"name": "sin_theta", "kind": "continuous", "resolution": 0.01},
            {"name": "v", "kind": "continuous", "resolution": 0.005},
            {"name": "omega", "kind": "continuous", "resolution": 0.01},
        ]
        k = self.rays.num_rays
        dims += [{"name": f"ray{i}_dist", "kind": "continuous", "resolution": 0.01} for i in range(k)]
        # Colour values are palette indices, names in mazes.COLOR_NAMES (0 = nothing hit).
        dims += [{"name": f"ray{i}_color", "kind": "categorical", "resolution": 1.0} for i in range(k)]
        actions = list(ACTION_NAMES) if self.action_type == "discrete" else ["v", "omega"]
        return {"dims": dims, "actions": actions}
