"""In-process vectors (shared model, SAME_STEP autoreset) and adapters of other Gymnasium ids."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import classmap.sim_worker as sw
from classmap.sim_worker.adapters import COMPASS_NAMES, CompassActions

CORRIDOR = ["RRRRRRR", "B.....G", "YYYYYYY"]


def test_color_maze_vector_shares_one_model_and_batches():
    vec = sw.make_vector("classmap/ColorMaze_UMaze-v0", num_envs=4, seed=0)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert len({id(e.world.model) for e in vec.envs}) == 1
    assert len({id(e.data) for e in vec.envs}) == 4
    obs, infos = vec.reset()
    assert obs.shape == (4, 38) and obs.dtype == np.float64
    assert vec.observation_space.contains(obs)
    obs, rew, term, trunc, infos = vec.step(np.array([0, 1, 2, 3]))
    assert obs.shape == (4, 38) and rew.shape == term.shape == trunc.shape == (4,)
    assert infos["_is_success"].all() and not infos["is_success"].any()
    assert vec.sim_steps_per_action == 50
    vec.close()


def test_vector_matches_single_envs_with_offset_seeds():
    vec = sw.make_vector("classmap/ColorMaze_Medium-v0", num_envs=3, seed=11)
    singles = [sw.make_env("classmap/ColorMaze_Medium-v0") for _ in range(3)]
    obs, _ = vec.reset()
    for i, env in enumerate(singles):
        o, _ = env.reset(seed=11 + i)
        np.testing.assert_array_equal(obs[i], o)
    rng = np.random.default_rng(0)
    for _ in range(20):
        actions = rng.integers(4, size=3)
        obs, rew, *_ = vec.step(actions)
        for i, env in enumerate(singles):
            o, r, *_ = env.step(int(actions[i]))
            np.testing.assert_array_equal(obs[i], o)
            assert rew[i] == r


def test_same_step_autoreset_exposes_final_obs_and_episode_stats():
    # env 0 reaches the goal 2 m ahead; env 1 spins in place until its horizon.
    vec = sw.make_vector("classmap/ColorMaze-v0", num_envs=2, seed=0, maze=CORRIDOR, reset_cell=(1, 1),
                         goal_cell=(1, 3), random_heading=False, max_episode_steps=30, step_cost=0.01)
    obs, _ = vec.reset()
    start = obs.copy()
    done_at = {}
    for t in range(1, 31):
        prev = obs
        obs, rew, term, trunc, infos = vec.step(np.array([0, 1]))
        if "_final_obs" in infos:
            nxt = sw.next_observations(obs, infos)
            for i in np.flatnonzero(infos["_final_obs"]):
                done_at[i] = t
                final = infos["final_obs"][i]
                assert not np.array_equal(final, obs[i])  # s' is the last state, obs the new start
                np.testing.assert_array_equal(obs[i], start[i])  # reset to the same start cell
                np.testing.assert_array_equal(nxt[i], final)
                assert infos["_episode"][i] and infos["episode"]["l"][i] == t
                assert infos["episode"]["t"][i] == t * 50
            for i in np.flatnonzero(~infos["_final_obs"]):
                np.testing.assert_array_equal(nxt[i], obs[i])
        if 0 in done_at and t == done_at[0]:
            assert term[0] and not trunc[0]
            assert infos["final_info"]["is_success"][0]
            assert infos["episode"]["r"][0] == pytest.approx(1.0 - 0.01 * t)
            assert prev[0][0] < infos["final_obs"][0][0]
    assert 15 <= done_at[0] <= 25  # 2 m at 0.1 m per action, minus the goal radius
    assert done_at[1] == 30
    assert not infos["final_info"]["is_success"][1]


def test_reset_options_hold_for_autoresets_and_bad_options_leave_vector_usable():
    vec = sw.make_vector("classmap/ColorMaze_UMaze-v0", num_envs=2, seed=0, max_episode_steps=2)
    obs, _ = vec.reset(options={"reset_cell": (1, 3)})
    xy = sw.get_maze("umaze").cell_to_xy((1, 3))
    np.testing.assert_allclose(obs[:, :2], [xy, xy])
    vec.step(np.array([1, 1]))
    obs, _, _, trunc, infos = vec.step(np.array([1, 1]))
    assert trunc.all()
    np.testing.assert_allclose(obs[:, :2], [xy, xy], atol=1e-12)  # autoreset kept the option
    with pytest.raises(ValueError, match="inside a wall"):
        vec.reset(options={"reset_cell": (2, 2)})
    obs, _ = vec.reset(seed=1)
    assert vec.observation_space.contains(obs)
    with pytest.raises(ValueError, match="expected 2 actions"):
        vec.step(np.array([0, 0, 0]))
    with pytest.raises(ValueError, match="num_envs"):
        sw.make_vector("classmap/ColorMaze-v0", num_envs=0)
    with pytest.raises(ValueError, match="unknown Gymnasium env id"):
        sw.make_vector("NoSuchEnv-v9", num_envs=2)
    with pytest.raises(ValueError, match="unknown maze"):
        sw.make_vector("classmap/ColorMaze-v0", num_envs=2, maze="mystery")


def test_pointmaze_adapter_compass_actions_and_protocol():
    env = sw.make_env("PointMaze_UMaze-v3")
    assert env.action_space == gym.spaces.Discrete(8)
    assert env.observation_space.shape == (4,) and env.observation_space.dtype == np.float64
    assert env.get_wrapper_attr("sim_steps_per_action") == 5
    obs, info = env.reset(seed=0)
    assert "is_success" in info
    # Protocol start cell (3, 1) is at (-1, -1) in PointMaze's frame; PointMaze adds +-0.25 noise.
    assert np.all(np.abs(obs[:2] - np.array([-1.0, -1.0])) <= 0.25 + 1e-9)
    goal = env.unwrapped.goal
    assert np.all(np.abs(goal - np.array([-1.0, 1.0])) <= 0.25 + 1e-9)
    y0 = obs[1]
    obs, r, term, trunc, info = env.step(COMPASS_NAMES.index("E"))
    assert obs[2] > 0 and abs(obs[3]) < 1e-9  # moving east only
    obs, *_ = env.step(COMPASS_NAMES.index("N"))
    assert obs[3] > 0 and obs[1] > y0
    assert sw.describe_space(env) == {
        "dims": [{"name": n, "kind": "continuous", "resolution": 0.01} for n in ("x", "y", "vx", "vy")],
        "actions": list(COMPASS_NAMES)}
    with pytest.raises(ValueError, match="compass action"):
        env.step(8)
    with pytest.raises(ValueError, match=r"reset_cell \(2, 1\) is inside a wall"):
        env.reset(options={"reset_cell": (2, 1), "goal_cell": (1, 1)})
    with pytest.raises(ValueError, match="outside the maze"):
        env.reset(options={"goal_cell": (7, 1)})


def test_pointmaze_adapter_passes_env_checker_and_reaches_goal():
    env = sw.make_env("PointMaze_UMaze-v3", reset_options={"reset_cell": (1, 2), "goal_cell": (1, 1)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # PointMaze's own infinite-bounds warnings
        check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    for _ in range(60):  # push west towards the goal one cell away
        obs, r, term, trunc, info = env.step(COMPASS_NAMES.index("W"))
        if term or trunc:
            break
    assert term and info["is_success"]


def test_pointmaze_vector_autoreset():
    vec = sw.make_vector("PointMaze_UMaze-v3", num_envs=3, seed=0, max_episode_steps=10)
    obs, infos = vec.reset()
    assert obs.shape == (3, 4)
    obs, _, _, trunc, infos = vec.step(np.zeros(3, dtype=np.int64))
    assert not trunc.any()
    obs, _, _, trunc, infos = vec.step(np.zeros(3, dtype=np.int64))
    assert trunc.all()  # 2 decisions x 5 steps = PointMaze's 10-step limit
    assert infos["_final_obs"].all() and infos["episode"]["t"].tolist() == [10, 10, 10]
    assert (infos["final_obs"][0][3] > 0) and obs[0][3] == 0.0  # moving north at the end; new episode at rest
    assert sw.describe_space(vec)["actions"] == list(COMPASS_NAMES)


def test_generic_adapter_for_other_ids():
    cart = sw.make_env("CartPole-v1")
    desc = sw.describe_space(cart)
    assert len(desc["dims"]) == 4 and desc["actions"] == ["a0", "a1"]
    obs, info = cart.reset(seed=0)
    assert obs.dtype == np.float64 and info["is_success"] is False
    lake = sw.make_vector("FrozenLake-v1", num_envs=2, seed=0)
    obs, _ = lake.reset()
    assert obs.shape == (2, 1)
    assert sw.describe_space(lake)["dims"] == [{"name": "obs", "kind": "categorical", "resolution": 1.0}]
    with pytest.raises(ValueError, match="Box action space"):
        CompassActions(gym.make("CartPole-v1"))
