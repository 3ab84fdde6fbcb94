"""ColorMaze env: Gymnasium conformance, determinism, contacts, rays, goal, options, rendering."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import classmap.sim_worker as sw
from classmap.sim_worker.mazes import COLOR_NAMES, Maze, get_maze
from classmap.sim_worker.render import render_rgb, save_topdown_png
from classmap.sim_worker.robot_env import BURGER, ColorMazeEnv

# A straight corridor, one colour per side: walls at x = -2.5 (blue), x = +2.5 (green),
# y = +0.5 (red), y = -0.5 (yellow); free cells (1, 1) .. (1, 5), centres x = -2 .. 2, y = 0.
CORRIDOR = [
    "RRRRRRR",
    "B.....G",
    "YYYYYYY",
]
RED, GREEN, BLUE, YELLOW = (COLOR_NAMES.index(c) for c in ("red", "green", "blue", "yellow"))
K = 16


def corridor_env(**kw) -> ColorMazeEnv:
    params = dict(maze=CORRIDOR, reset_cell=(1, 1), goal_cell=(1, 5), num_rays=K, max_range=10.0,
                  random_heading=False)
    params.update(kw)
    return ColorMazeEnv(**params)


def rays_of(obs, k=K):
    return obs[6:6 + k], obs[6 + k:6 + 2 * k]


@pytest.mark.parametrize("kw", [dict(), dict(action_type="continuous"), dict(robot="wheeled"),
                                dict(maze="umaze", num_rays=8)])
def test_env_checker_passes(kw):
    env = sw.make_env("classmap/ColorMaze-v0", render_mode="rgb_array", **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning is a failure
        check_env(env.unwrapped, skip_render_check=False)


def test_registered_ids_and_steps_per_action():
    for env_id in sw.COLOR_MAZE_IDS:
        env = sw.make_env(env_id)
        obs, info = env.reset(seed=1)
        assert obs.shape == (6 + 2 * K,) and obs.dtype == np.float64
        assert env.observation_space.contains(obs)
    env = sw.make_env("classmap/ColorMaze_Medium-v0")
    u = env.unwrapped
    assert u.maze.name == "medium"
    assert u.sim_steps_per_action == round(u.control_period / u.world.timestep) == 50
    env.reset(seed=0)
    _, _, _, _, info = env.step(0)
    assert info["sim_steps"] == 50
    assert sw.make_env("classmap/ColorMaze-v0", robot="wheeled").unwrapped.sim_steps_per_action == 100


def test_pointmaze_cells_and_protocol():
    import gymnasium_robotics.envs.maze.maps as maps

    for name, ref in (("umaze", maps.U_MAZE), ("medium", maps.MEDIUM_MAZE), ("large", maps.LARGE_MAZE)):
        assert get_maze(name).walls.tolist() == (np.array(ref) == 1).tolist()
    env = sw.make_env("classmap/ColorMaze_UMaze-v0")
    env.reset(seed=0)
    assert env.unwrapped.goal_cell == (1, 1)
    np.testing.assert_allclose(env.unwrapped.trail[0], get_maze("umaze").cell_to_xy((3, 1)))
    assert sw.make_env("classmap/ColorMaze_Medium-v0").unwrapped.default_goal_cell == (6, 6)
    assert sw.make_env("classmap/ColorMaze_Medium-v0").unwrapped.default_reset_cell == (1, 1)


@pytest.mark.parametrize("robot", ["kinematic", "wheeled"])
def test_same_seed_same_trajectory(robot):
    def run(seed):
        env = sw.make_env("classmap/ColorMaze_Medium-v0", robot=robot, reset_noise=0.1)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = [obs]
        for _ in range(30):
            obs, r, te, tr, _ = env.step(int(rng.integers(4)))
            out.append(np.append(obs, r))
            if te or tr:
                break
        return out

    a, b, c = run(3), run(3), run(4)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])  # another seed: another start heading / noise


@pytest.mark.parametrize("robot", ["kinematic", "wheeled"])
def test_driven_into_wall_stops_and_is_penalised(robot):
    env = corridor_env(robot=robot, bump_penalty=0.25, step_cost=0.01)
    obs, _ = env.reset(seed=0, options={"start_heading": math.pi})  # face the blue wall at x = -2.5
    wall_contact_x = -2.5 + BURGER.footprint_radius
    rewards, bumps, xs = [], [], []
    for _ in range(12):  # 12 x 0.1 m commanded, only 0.395 m free
        obs, r, te, tr, info = env.step(0)
        rewards.append(r), bumps.append(info["bumped"]), xs.append(obs[0])
        assert not te and not tr
    assert not bumps[0] and rewards[0] == pytest.approx(-0.01)
    assert all(bumps[-4:]) and rewards[-1] == pytest.approx(-0.26)
    # Stopped at the wall: no further progress, not through it (contact softness: a few mm).
    assert abs(xs[-1] - xs[-2]) < 1e-3
    assert wall_contact_x - 0.01 < xs[-1] < wall_contact_x + 0.01
    assert abs(obs[4]) < 0.02  # forward speed ~ 0 while pushing against the wall
    # Backing off clears the contact and the penalty.
    for _ in range(2):
        obs, r, _, _, info = env.step(3)
    assert not info["bumped"] and r == pytest.approx(-0.01)


def test_rays_distance_and_colour_in_corridor():
    env = corridor_env()
    obs, _ = env.reset(seed=0)
    dist, color = rays_of(obs)
    x, y = obs[0], obs[1]
    assert (x, y) == pytest.approx((-2.0, 0.0))
    # ahead (east), left (north), behind (west), right (south); ray k at 2*pi*k/16 ccw
    assert dist[0] == pytest.approx(4.5) and color[0] == GREEN
    assert dist[4] == pytest.approx(0.5) and color[4] == RED
    assert dist[8] == pytest.approx(0.5) and color[8] == BLUE
    assert dist[12] == pytest.approx(0.5) and color[12] == YELLOW
    assert dist[2] == pytest.approx(0.5 * math.sqrt(2)) and color[2] == RED
    assert dist[14] == pytest.approx(0.5 * math.sqrt(2)) and color[14] == YELLOW
    # Rays turn with the robot: facing north, ray 0 sees red, ray 4 (west) blue, ray 12 (east) green.
    obs, _ = env.reset(seed=0, options={"start_heading": math.pi / 2})
    dist, color = rays_of(obs)
    assert dist[0] == pytest.approx(0.5) and color[0] == RED
    assert dist[4] == pytest.approx(0.5) and color[4] == BLUE
    assert dist[12] == pytest.approx(4.5) and color[12] == GREEN
    # Exact at decision time: after moving, the rays agree with the pose in the same observation.
    env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(0)
    dist, color = rays_of(obs)
    heading = math.atan2(obs[3], obs[2])
    assert dist[8] == pytest.approx((obs[0] + 2.5) / math.cos(heading), abs=1e-9)
    assert dist[0] == pytest.approx((2.5 - obs[0]) / math.cos(heading), abs=1e-9)


def test_ray_beyond_range_reports_no_hit():
    env = corridor_env(max_range=2.0)
    obs, _ = env.reset(seed=0)
    dist, color = rays_of(obs)
    assert dist[0] == pytest.approx(2.0) and color[0] == 0  # green wall is 4.5 m away
    assert dist[8] == pytest.approx(0.5) and color[8] == BLUE


def test_goal_ends_episode_with_success():
    env = corridor_env(goal_cell=(1, 3), goal_reward=2.0)  # goal centre x = 0, 2 m ahead
    obs, info = env.reset(seed=0)
    assert info["is_success"] is False
    for n in range(40):
        obs, r, te, tr, info = env.step(0)
        if te:
            break
        assert r == 0.0 and info["is_success"] is False
    assert te and not tr and info["is_success"] is True and r == pytest.approx(2.0)
    assert abs(obs[0]) <= env.goal_radius
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)  # usable again
    env.step(0)


def test_truncation_at_horizon():
    env = corridor_env(max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(1)[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_macro_actions_and_continuous_commands():
    env = corridor_env(goal_cell=(1, 5))
    obs0, _ = env.reset(seed=0, options={"reset_cell": (1, 3)})
    obs1, *_ = env.step(0)
    assert 0.08 < obs1[0] - obs0[0] <= 0.1  # 0.1 m commanded, servo lag costs < 20 %
    obs2, *_ = env.step(1)
    assert math.atan2(obs2[3], obs2[2]) == pytest.approx(math.pi / 4, abs=0.1)
    cont = corridor_env(action_type="continuous")
    obs0, _ = cont.reset(seed=0, options={"reset_cell": (1, 3)})
    obs1, *_ = cont.step(np.array([1.0, 0.0], dtype=np.float32))
    assert 0.8 * 0.11 < obs1[0] - obs0[0] <= 0.11  # full speed 0.22 m/s for 0.5 s
    assert obs1[4] == pytest.approx(BURGER.max_speed, rel=0.05)


def test_wheeled_and_kinematic_models_agree_on_macro_actions():
    poses = {}
    for robot in ("kinematic", "wheeled"):
        env = sw.make_env("classmap/ColorMaze-v0", maze="open", robot=robot, random_heading=False)
        obs, _ = env.reset(seed=0)
        for a in (0, 0, 1, 0, 2, 3, 1, 1, 0):
            obs, *_ = env.step(a)
        poses[robot] = obs[:4]
    np.testing.assert_allclose(poses["kinematic"], poses["wheeled"], atol=0.03)


def test_bad_options_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown maze 'nope'"):
        sw.make_env("classmap/ColorMaze-v0", maze="nope")
    with pytest.raises(ValueError, match="unknown robot"):
        sw.make_env("classmap/ColorMaze-v0", robot="tank")
    with pytest.raises(ValueError, match="inside a wall"):
        sw.make_env("classmap/ColorMaze_UMaze-v0", reset_cell=(2, 1))
    env = sw.make_env("classmap/ColorMaze_UMaze-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"reset_cell \(0, 0\) is inside a wall"):
        env.reset(options={"reset_cell": (0, 0)})
    with pytest.raises(ValueError, match="goal_cell .* inside a wall"):
        env.reset(options={"goal_cell": (2, 2)})
    with pytest.raises(ValueError, match="outside maze"):
        env.reset(options={"reset_cell": (9, 1)})
    with pytest.raises(ValueError, match=r"\(row, col\) pair"):
        env.reset(options={"reset_cell": "a1"})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start": (3, 1)})
    with pytest.raises(ValueError, match="goal region"):
        env.reset(options={"reset_cell": (1, 1), "goal_cell": (1, 1)})
    # A rejected reset leaves the RNG alone: the twin that never saw it draws the same next start.
    twin_a, twin_b = sw.make_env("classmap/ColorMaze_UMaze-v0"), sw.make_env("classmap/ColorMaze_UMaze-v0")
    twin_a.reset(seed=5), twin_b.reset(seed=5)
    with pytest.raises(ValueError):
        twin_a.reset(seed=6, options={"reset_cell": (0, 0)})
    np.testing.assert_array_equal(twin_a.reset()[0], twin_b.reset()[0])
    # Nothing lost: a good reset still works and uses the defaults.
    obs, info = env.reset(seed=0)
    assert info["goal_cell"] == (1, 1) and env.observation_space.contains(obs)
    with pytest.raises(ValueError, match="action must be an int"):
        env.step(4)
    with pytest.raises(ValueError, match="action must be an int"):
        env.step(1.5)
    with pytest.raises(ValueError, match="num_rays"):
        sw.make_env("classmap/ColorMaze-v0", num_rays=0)
    with pytest.raises(ValueError, match="exceeds"):
        sw.make_env("classmap/ColorMaze-v0", forward_distance=0.5)
    with pytest.raises(ValueError, match="whole number"):
        sw.make_env("classmap/ColorMaze-v0", control_period=0.123)
    with pytest.raises(ValueError, match="cannot be reached"):
        ColorMazeEnv(maze=["#####", "#.#.#", "#####"], reset_cell=(1, 1), goal_cell=(1, 3))
    cont = sw.make_env("classmap/ColorMazeContinuous-v0")
    cont.reset(seed=0)
    with pytest.raises(ValueError, match="continuous action"):
        cont.step(np.array([np.nan, 0.0]))


@pytest.mark.parametrize("layout, message", [
    ([], "non-empty"),
    (["###", "#.#", "##"], "not rectangular"),
    (["#.#", "#.#", "###"], "enclosed"),
    (["###", "###"], "no free cell"),
    (["###", "#x#", "###"], "not a known cell"),
    ([[1, 1, 1], [1, 2, 1], [1, 1, 1]], "0 \\(free\\) or 1"),
])
def test_bad_layouts_raise(layout, message):
    with pytest.raises(ValueError, match=message):
        Maze(layout)


def test_segments_cover_walls_with_palette_colours():
    for name in ("umaze", "medium", "large", "labyrinth"):
        maze = get_maze(name)
        covered = np.zeros_like(maze.walls)
        for seg in maze.segments:
            assert maze.walls[seg.row0:seg.row1 + 1, seg.col0:seg.col1 + 1].all()
            assert 1 <= seg.color < len(COLOR_NAMES)
            covered[seg.row0:seg.row1 + 1, seg.col0:seg.col1 + 1] = True
        assert (covered == maze.walls).all()
    lab = get_maze("labyrinth")
    assert len({seg.color for seg in lab.segments}) == 4


def test_describe_space_matches_observation():
    env = sw.make_env("classmap/ColorMaze-v0")
    desc = sw.describe_space(env)
    assert len(desc["dims"]) == env.observation_space.shape[0]
    assert desc["actions"] == ["forward", "left", "right", "back"]
    kinds = [d["kind"] for d in desc["dims"]]
    assert kinds[:6 + K] == ["continuous"] * (6 + K) and kinds[6 + K:] == ["categorical"] * K
    assert desc["dims"][2]["name"] == "cos_theta" and all(d["resolution"] > 0 for d in desc["dims"])
    assert sw.describe_space(sw.make_env("classmap/ColorMazeContinuous-v0"))["actions"] == ["v", "omega"]


def test_top_down_png_and_rgb(tmp_path):
    env = sw.make_env("classmap/ColorMaze-v0", render_mode="rgb_array")
    env.reset(seed=0)
    for a in (0, 0, 1, 0, 0, 2, 0):
        env.step(a)
    path = save_topdown_png(env, tmp_path / "maze.png", title="labyrinth")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    assert np.array_equal(img, render_rgb(env))
    # The palette's red walls are in the picture.
    red = (img[:, :, 0] > 180) & (img[:, :, 1] < 90) & (img[:, :, 2] < 90)
    assert red.sum() > 100
    with pytest.raises(ValueError, match="PNG"):
        save_topdown_png(env, tmp_path / "maze.jpg")


def test_umaze_protocol_solved_by_a_scripted_plan():
    """(3, 1) -> (1, 1) around the U with the default macro-actions: 2 m east, north, west."""
    env = sw.make_env("classmap/ColorMaze_UMaze-v0")
    env.reset(seed=0, options={"start_heading": 0.0})
    plan = [0] * 20 + [1, 1] + [0] * 20 + [1, 1] + [0] * 25
    for n, action in enumerate(plan, start=1):
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated:
            break
    assert terminated and info["is_success"] and info["cell"] == (1, 1) and reward == 1.0
    assert 55 <= n <= 65 and info["sim_steps"] == n * 50
