"""ClassAgent on real MuJoCo PointMaze (gymnasium-robotics through classmap's adapter)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium import spaces

import classmap.sim_worker as sw
from classmap.core.agent import ClassAgent, ClassPolicy, ContextTree
from classmap.sim_worker.adapters import COMPASS_NAMES

pytest.importorskip("gymnasium_robotics")
warnings.filterwarnings("ignore", message=".*infinite.*")

W, E = COMPASS_NAMES.index("W"), COMPASS_NAMES.index("E")
TRAIN_ACTIONS = 2000  # 10k env steps: the fixed budget on the fixed seed


def _unpaid_walks_on_a_line(east, west, reps=5):
    """(states, actions, next states, rewards) as lists: ``reps`` times every step of 0.1 east from
    x = 0, ..., 0.8 and back west, none paid: a 1-D line the agent knows both ways."""
    S, A, S2, R = [], [], [], []
    for _ in range(reps):
        for k in range(9):
            S.append(k / 10); A.append(east); S2.append((k + 1) / 10); R.append(0.0)
            S.append((k + 1) / 10); A.append(west); S2.append(k / 10); R.append(0.0)
    return S, A, S2, R


def _agent_on_a_line(east, west, paid, **params):
    """A ClassAgent on x in [-1, 2] with two actions that has observed `_unpaid_walks_on_a_line` and then
    the ``paid`` (state, action, next state, reward) steps, where a rewarded step ends its episode."""
    S, A, S2, R = _unpaid_walks_on_a_line(east, west)
    for s, a, s2, r in paid:
        S.append(s); A.append(a); S2.append(s2); R.append(r)
    R = np.array(R)
    agent = ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), seed=0, **params)
    agent.observe_batch(np.array(S)[:, None], np.array(A), np.array(S2)[:, None], R, R > 0)
    return agent


def _train(env, agent, actions, seed):
    successes = []
    obs, _ = env.reset(seed=seed)
    for _ in range(actions):
        a = agent.act(obs)
        nxt, r, term, trunc, info = env.step(a)
        agent.observe(obs, a, r, nxt, term, trunc)
        obs = nxt
        if term or trunc:
            successes.append(bool(info["is_success"]))
            obs, _ = env.reset()
    return successes


def _greedy_successes(env, agent, episodes, seed):
    wins = 0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        while True:
            obs, r, term, trunc, info = env.step(agent.act(obs, greedy=True))
            if term or trunc:
                wins += bool(info["is_success"])
                break
    return wins


@pytest.fixture(scope="module")
def trained():
    """The U-maze protocol, (3,1) -> (1,1): the agent knows neither the cell size nor the layout."""
    env = sw.make_env("PointMaze_UMaze-v3")
    agent = ClassAgent(env.observation_space, env.action_space, seed=0)
    successes = _train(env, agent, TRAIN_ACTIONS, seed=0)
    return env, agent, successes


def test_agent_learns_to_reach_the_goal_within_the_budget(trained):
    env, agent, successes = trained
    assert sum(successes) >= 10, f"only {sum(successes)} of {len(successes)} training episodes reached the goal"
    assert sum(successes[-10:]) >= 7, successes
    assert _greedy_successes(env, agent, 10, seed=500) >= 8
    assert 1 < agent.n_contexts <= 100  # it found structure, and little of it


def test_wall_blocks_the_action_that_pushes_into_it():
    """A random walk from the U-maze start: W pushes into the start cell's west wall."""
    env = sw.make_env("PointMaze_UMaze-v3")
    agent = ClassAgent(env.observation_space, env.action_space, mode="explore", seed=0)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(800):
        a = int(rng.integers(8))
        nxt, r, term, trunc, _ = env.step(a)
        agent.observe(obs, a, r, nxt, term, trunc)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    at_wall = np.array([-1.4, -1.0, 0.0, 0.0])  # at rest against the west wall (x = -1.5 + radius 0.1)
    in_open = np.array([-0.5, -1.0, 0.0, 0.0])  # the bottom corridor, nothing to the west for 0.9 m
    assert agent.tries(at_wall)[W] >= 1
    assert abs(agent.expected_change(at_wall, W)[0]) < 0.01  # blocked: W does not move it
    assert agent.expected_change(at_wall, E)[0] > 0.02        # E still moves it away from the wall
    assert agent.expected_change(in_open, W)[0] < -0.02       # W moves it where nothing is in the way
    assert agent.n_contexts > 1                               # and the walls cut the state space


def test_snapshot_restore_keeps_the_policy(trained):
    env, agent, _ = trained
    blob = agent.snapshot()
    copy = ClassAgent.restore(blob)
    assert copy.n_contexts == agent.n_contexts and copy.n_transitions == agent.n_transitions
    states = np.random.default_rng(1).uniform([-1.5, -1.5, -3, -3], [1.5, 1.5, 3, 3], size=(300, 4))
    np.testing.assert_array_equal(copy.act(states, greedy=True), agent.act(states, greedy=True))
    np.testing.assert_allclose(copy.q_values(states, greedy=False), agent.q_values(states, greedy=False))
    # Same random state too: the exploring policy continues identically on one stream.
    a = ClassAgent.restore(blob)
    b = ClassAgent.restore(blob)
    obs, _ = env.reset(seed=77)
    for _ in range(30):
        assert a.act(obs) == b.act(obs)
        action = a.act(obs)
        nxt, r, term, trunc, _ = env.step(action)
        a.observe(obs, action, r, nxt, term, trunc)
        b.observe(obs, action, r, nxt, term, trunc)
        obs = nxt
    assert copy.snapshot() == blob  # restoring changes nothing
    with pytest.raises(ValueError, match="checksum"):
        broken = bytearray(blob)
        broken[len(broken) // 2] ^= 0xFF
        ClassAgent.restore(bytes(broken))
    with pytest.raises(ValueError, match="snapshot"):
        ClassAgent.restore(b"not a snapshot at all")


def test_bad_input_raises_and_changes_nothing():
    box = spaces.Box(-np.inf, np.inf, (3,), np.float64)
    agent = ClassAgent(box, spaces.Discrete(4), seed=0)
    s = np.zeros(3)
    agent.observe(s, 1, 0.0, s + 0.1, False)
    before = agent.n_transitions
    for bad in [dict(observation=np.zeros(2)), dict(observation=np.array([np.nan, 0, 0])),
                dict(action=4), dict(action=-1), dict(action=1.5), dict(reward=np.inf),
                dict(next_observation=np.zeros((2, 3)))]:
        args = dict(observation=s, action=1, reward=0.0, next_observation=s, terminated=False)
        args.update(bad)
        with pytest.raises(ValueError):
            agent.observe(**args)
    assert agent.n_transitions == before
    with pytest.raises(ValueError, match="dimensions"):
        agent.act(np.zeros(5))
    with pytest.raises(ValueError, match="one row per transition"):
        agent.observe_batch(np.zeros((3, 3)), np.zeros(2, int), np.zeros((3, 3)), np.zeros(3), np.zeros(3, bool))
    with pytest.raises(ValueError, match="actions"):
        agent.observe_batch(np.zeros((2, 3)), np.array([0, 9]), np.zeros((2, 3)), np.zeros(2), np.zeros(2, bool))
    assert agent.n_transitions == before
    for kwargs in [dict(mode="dream"), dict(gamma=1.0), dict(known_after=0), dict(epsilon=-1.0),
                   dict(cut_dims=[7]), dict(cut_dims="some"), dict(optimism=0.0)]:
        with pytest.raises(ValueError):
            ClassAgent(box, spaces.Discrete(4), **kwargs)
    with pytest.raises(ValueError, match="Discrete"):
        ClassAgent(box, spaces.Box(-1, 1, (2,)))


def test_goal_less_mode_explores_and_policy_service_shape():
    env = sw.make_env("PointMaze_UMaze-v3")
    explorer = ClassAgent(env.observation_space, env.action_space, mode="explore", seed=0)
    _train(env, explorer, 600, seed=3)
    assert explorer.n_contexts >= 1
    # The policy service's pluggable shape: batches in, batches out, checkpoint bytes.
    policy = ClassPolicy(8, seed=0)
    states = np.random.default_rng(0).uniform(-1, 1, size=(64, 4))
    first = policy.act(states[:5], "explore")
    assert first.shape == (5,) and first.dtype == np.int64
    n = explorer.n_transitions
    policy.observe(explorer._S[:n], explorer._A[:n], explorer._S2[:n], explorer._R[:n], explorer._D[:n])
    assert policy.observed == n and policy.agent.n_transitions == n
    acts = policy.act(states, "exploit")
    assert acts.shape == (64,) and acts.min() >= 0 and acts.max() < 8
    with pytest.raises(ValueError, match="mode"):
        policy.act(states, "greedy")
    with pytest.raises(ValueError, match="dimensions"):
        policy.observe(np.zeros((2, 5)), np.zeros(2, int), np.zeros((2, 5)), np.zeros(2), np.zeros(2, bool))
    clone = ClassPolicy(8, seed=0)
    clone.load_state(policy.state_bytes())
    np.testing.assert_array_equal(clone.act(states, "exploit"), acts)
    with pytest.raises(ValueError, match="actions"):
        ClassPolicy(4).load_state(policy.state_bytes())


def test_class_policy_acts_while_it_learns():
    """act() answers from the published copy while observe() refits in another thread (the policy
    service calls them from different threads); the copy is consistent with the learner afterwards."""
    import threading

    env = sw.make_env("PointMaze_UMaze-v3")
    explorer = ClassAgent(env.observation_space, env.action_space, mode="explore", seed=0)
    _train(env, explorer, 800, seed=5)
    n = explorer.n_transitions
    S, A, S2, R, D = explorer._S[:n], explorer._A[:n], explorer._S2[:n], explorer._R[:n], explorer._D[:n]
    policy = ClassPolicy(8, seed=0)
    policy.observe(S[:40], A[:40], S2[:40], R[:40], D[:40])
    states = np.random.default_rng(1).uniform(-1, 1, size=(16, 4))
    errors, done = [], threading.Event()

    def learn():
        try:
            for i in range(40, n, 20):
                policy.observe(S[i:i + 20], A[i:i + 20], S2[i:i + 20], R[i:i + 20], D[i:i + 20])
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)
        finally:
            done.set()

    learner = threading.Thread(target=learn)
    learner.start()
    answered_while_busy = answered = 0
    while not done.is_set() and answered < 100_000:
        acts = policy.act(states, "explore")
        assert acts.shape == (16,) and acts.min() >= 0 and acts.max() < 8
        answered += 1
        answered_while_busy += policy.busy
    learner.join(timeout=120)
    assert not errors, errors
    assert not learner.is_alive()
    assert policy.agent.n_transitions == n and policy.agent.n_contexts >= 1
    assert answered_while_busy > 0  # acts did not wait for the refits
    np.testing.assert_array_equal(policy.act(states, "exploit"), policy.agent.act(states, greedy=True))


def test_state_dims_model_only_the_named_observation_dims():
    """An agent told state_dims acts exactly as one fed only those dims (the rest, here noise, is
    ignored), keeps that through snapshot/restore, and refuses bad dims with a clear error."""
    env = sw.make_env("PointMaze_UMaze-v3")
    rng = np.random.default_rng(0)
    wide = spaces.Box(np.r_[env.observation_space.low, -1.0, -1.0], np.r_[env.observation_space.high, 1.0, 1.0],
                      dtype=np.float64)
    narrow = ClassAgent(env.observation_space, env.action_space, seed=3)
    told = ClassAgent(wide, env.action_space, state_dims=[0, 1, 2, 3], seed=3)
    obs, _ = env.reset(seed=7)
    for t in range(300):
        noisy = np.r_[obs, rng.uniform(-1, 1, 2)]
        a = narrow.act(obs)
        assert told.act(noisy) == a
        nxt, r, term, trunc, _ = env.step(a)
        narrow.observe(obs, a, r, nxt, term, trunc)
        told.observe(noisy, a, r, np.r_[nxt, rng.uniform(-1, 1, 2)], term, trunc)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    assert told.n_contexts == narrow.n_contexts and told.dim == 4 and told.observation_dim == 6
    clone = ClassAgent.restore(told.snapshot())
    probe = np.c_[rng.uniform(-1, 1, (32, 4)), rng.uniform(-1, 1, (32, 2))]
    np.testing.assert_array_equal(clone.act(probe, greedy=True), told.act(probe, greedy=True))
    with pytest.raises(ValueError, match="dimensions"):
        told.act(obs)  # 4 dims: the agent observes 6
    for bad in ([], [0, 0], [6], [1.5]):
        with pytest.raises(ValueError, match="state_dims"):
            ClassAgent(wide, env.action_space, state_dims=bad)


def test_a_declared_robot_pose_picks_the_pose_settings():
    """The policy service gives the class agent ROBOT_POSE_SETTINGS where the declared dims start with
    the robot's pose: the names classmap's ColorMaze envs declare, not PointMaze's."""
    from classmap.core.agent import ROBOT_POSE_SETTINGS, settings_for_dims

    color = sw.make_env("classmap/ColorMazeMacro_UMaze-v0")
    names = [d["name"] for d in color.unwrapped.space_description()["dims"]]
    assert settings_for_dims(names) == ROBOT_POSE_SETTINGS
    assert ROBOT_POSE_SETTINGS["state_dims"] == [names.index(n) for n in ("x", "y", "cos_theta", "sin_theta")]
    assert settings_for_dims(["x", "y", "vx", "vy"]) == {}
    ClassPolicy(4, **settings_for_dims(names))  # valid settings


def test_a_cut_that_pays_only_with_the_cuts_below_it_is_kept():
    """Outcomes +-A by quadrant of (x, y), off-centre: one cut alone barely helps a constant model
    (each side stays mixed), the cuts below it separate the quadrants exactly. Judged cut by cut, the
    tree stopped at the root (one context, as on PointMaze Medium); grown then pruned, it finds them."""
    rng = np.random.default_rng(0)
    n, d = 2000, 12  # 12 state dims: leaves are constant models (no linear fit can absorb the pattern)
    X = rng.uniform(-1, 1, (n, d))
    quadrant_sign = np.where((X[:, 0] > 0) == (X[:, 1] > 0.2), 1.0, -1.0)
    Z = (10.0 * quadrant_sign + rng.normal(0, 1, n))[:, None]
    actions = np.zeros(n, np.int64)
    tree = ContextTree(n_actions=1, min_leaf=10, max_leaves=16, min_gain=0.25)
    Xn = (X - X.mean(0)) / X.std(0)
    P = tree._design(Xn, False)
    _, (root_gain, _, _) = tree._best_cut(Xn, P, Z, actions, False)
    assert root_gain == 0.0  # no single cut saves min_gain bits per point of its smaller side
    tree.fit(X, actions, Z)
    leaves = tree.apply(X)
    assert 4 <= tree.n_leaves <= 16
    # The contexts hold one quadrant's outcome each, but for slivers at the boundaries (the cuts are
    # placed among at most max_cuts candidate thresholds): 95% of the points lie in pure contexts.
    pure = [np.mean(quadrant_sign[leaves == leaf] == np.sign(quadrant_sign[leaves == leaf].sum()))
            >= 0.95 for leaf in range(tree.n_leaves)]
    assert np.isin(leaves, np.flatnonzero(pure)).mean() >= 0.95
    # cut_rule="each" judges every cut by itself: the growth stops at the root.
    assert ContextTree(n_actions=1, min_leaf=10, max_leaves=16, min_gain=0.25, cut_rule="each").fit(
        X, actions, Z).n_leaves == 1
    with pytest.raises(ValueError, match="cut_rule"):
        ContextTree(n_actions=1, cut_rule="greedy")


@pytest.mark.parametrize("support", [2.0, 0.0])
def test_an_action_tried_only_at_speed_is_unsure_at_rest(support):
    """Position x and velocity v; "push" was tried only at 5 m/s (where it stops the body), "wait" only
    at rest. Within `support` typical steps of no push, the push's model is not trusted at rest: its
    optimistic value is the maximum (explore it). support=0 trusts the context's model everywhere in
    the context (the behaviour before)."""
    rng = np.random.default_rng(0)
    n = 200
    x = rng.uniform(-1, 1, 2 * n)
    v = np.r_[np.zeros(n), rng.normal(5.0, 0.1, n)]
    actions = np.r_[np.ones(n, np.int64), np.zeros(n, np.int64)]  # 1 = wait (at rest), 0 = push (at speed)
    states = np.c_[x, v]
    change = np.c_[np.where(actions == 0, 0.05, 0.0), -v]  # push: a little forward, then stopped
    # cut_dims=[0]: x is the position (v, stopped by every push, changes by a linear function of itself, which
    # slow_rule "explained" would count as slow); explore_bonus off: the frontier of unsure pairs, as training's
    agent = ClassAgent(spaces.Box(-10, 10, (2,), np.float64), spaces.Discrete(2), mode="explore",
                       support=support, cut_dims=[0], explore_bonus=False, seed=0)
    agent.observe_batch(states, actions, states + change, np.zeros(2 * n), np.zeros(2 * n, bool))
    at_rest = np.array([0.0, 0.0])
    optimistic = agent.q_values(at_rest)[0]
    if support > 0:
        assert optimistic[0] == pytest.approx(agent.optimism)  # unsure: worth exploring
    else:
        assert optimistic[0] < agent.optimism  # trusted: the context's model says what it does
    with pytest.raises(ValueError, match="support"):
        ClassAgent(spaces.Box(-10, 10, (2,), np.float64), spaces.Discrete(2), support=-1.0)


@pytest.mark.parametrize("reward_model", ["near", "local", "context"])
def test_a_reward_seen_at_one_place_is_not_expected_across_its_context(reward_model):
    """Position x in [-1, 1], 18 transitions: too few for a cut (contexts hold >= 10), so one context.
    "east" paid once, at x = 0.9. "near" and "local" expect that reward only near x = 0.9; "context"
    (the robot's setting) lets the context's model spread it, so far from 0.9 it is not 0."""
    rng = np.random.default_rng(0)
    n = 18
    x = rng.uniform(-1, 1, n)
    actions = np.arange(n) % 2  # 0 = east (+0.02), 1 = west (-0.02)
    x[0] = 0.9
    nxt = x + np.where(actions == 0, 0.02, -0.02)
    rewards = np.zeros(n)
    rewards[0] = 1.0
    agent = ClassAgent(spaces.Box(-2, 2, (1,), np.float64), spaces.Discrete(2), reward_model=reward_model, seed=0)
    agent.observe_batch(x[:, None], actions, nxt[:, None], rewards, rewards > 0)
    assert agent.n_contexts == 1
    assert agent.expected_reward(np.array([0.9]), 0) > 0.05  # where it was seen
    far = agent.expected_reward(np.array([-0.8]), 0)
    if reward_model == "context":
        assert abs(far) > 1e-4
    else:
        assert far == 0.0
    with pytest.raises(ValueError, match="reward_model"):
        ClassAgent(spaces.Box(-2, 2, (1,), np.float64), spaces.Discrete(2), reward_model="everywhere")


@pytest.mark.parametrize("stay_pays", [False, True])
def test_a_reward_that_comes_some_of_the_times_does_not_pay_again_by_waiting(stay_pays):
    """x in [0, 1]. At x = 0 "west" pushes into a wall (x stays) and paid 3 of 10 times (a goal that
    moves from episode to episode); "east" moves +0.1 and always pays at x = 1 (10 steps away). A retry
    of the push is worth its reward alone (stay_pays=False): the greedy policy goes east. Counted as a
    retry every step (stay_pays=True: p / (1 - gamma (1 - p)), 0.95 for the 3 of 8 nearest tries, above
    gamma^9 = 0.76), it pushes the wall."""
    east, west = 0, 1
    S, A, S2, R = [], [], [], []
    for rep in range(5):
        for k in range(10):  # east from 0.0 .. 0.9; the step into x = 1.0 pays and ends
            S.append(k / 10); A.append(east); S2.append((k + 1) / 10); R.append(1.0 if k == 9 else 0.0)
        for k in range(1, 10):  # west moves back
            S.append(k / 10); A.append(west); S2.append((k - 1) / 10); R.append(0.0)
    for k in range(10):  # west at the wall: stays (the paid ones end a hair off, as real ones do), paid 3 of 10
        S.append(0.0); A.append(west); S2.append(0.001 if k < 3 else 0.0); R.append(1.0 if k < 3 else 0.0)
    S, S2, R = np.array(S)[:, None], np.array(S2)[:, None], np.array(R)
    # successors 1: the values above are a nearest-representative plan's (ROBOT_POSE_SETTINGS, where stay_pays is on)
    agent = ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), stay_pays=stay_pays, successors=1,
                       seed=0)
    agent.observe_batch(S, np.array(A), S2, R, R > 0)
    q = agent.q_values(np.array([0.0]), greedy=True)[0]
    assert q[west] == pytest.approx(0.3, abs=0.15) if not stay_pays else q[west] > 0.6
    assert agent.act(np.array([0.0]), greedy=True) == (east if not stay_pays else west)


@pytest.mark.parametrize("surprise", [0.5, 0.0])
def test_an_outcome_the_plan_did_not_expect_rebuilds_it_sooner(surprise):
    """x in [0, 1]: "east" moved +0.05 everywhere, 200 times; then a wall appears at x = 0.5 and five
    tries of east there stay put. With surprise on, the plan is rebuilt within surprise_replan_every (5)
    transitions and expects the stop; with it off, the plan keeps expecting +0.05 until replan_every (25)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, 200)
    actions = np.arange(200) % 2  # 0 = east, 1 = west
    nxt = x + np.where(actions == 0, 0.05, -0.05)
    agent = ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), surprise=surprise, seed=0)
    agent.observe_batch(x[:, None], actions, nxt[:, None], np.zeros(200), np.zeros(200, bool))
    here = np.array([0.5])
    assert agent.expected_change(here, 0)[0] == pytest.approx(0.05, abs=0.005)
    for _ in range(5):
        agent.observe(here, 0, 0.0, here, False)
    if surprise:
        assert agent.expected_change(here, 0)[0] < 0.035  # the stops are among the outcomes it expects from
    else:
        assert agent.expected_change(here, 0)[0] == pytest.approx(0.05, abs=0.005)
    with pytest.raises(ValueError, match="surprise"):
        ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), surprise=-1.0)


def _once_and_every_time():
    """x in [0, 1], steps of 0.1 both ways, 5 sweeps; a push at x = 1 ("east") pays all 5 times, one at
    x = 0 ("west") paid the one time it was tried."""
    east, west = 0, 1
    S, A, S2, R = [], [], [], []
    for rep in range(5):
        for k in range(10):
            S.append(k / 10); A.append(east); S2.append((k + 1) / 10); R.append(0.0)
        for k in range(1, 11):
            S.append(k / 10); A.append(west); S2.append((k - 1) / 10); R.append(0.0)
        S.append(1.0); A.append(east); S2.append(1.001); R.append(1.0)  # the push at x = 1 pays every time
    S.append(0.0); A.append(west); S2.append(-0.001); R.append(1.0)  # the push at x = 0, tried once, paid
    # (the paid pushes end a hair off: their terminal states are not the ones the moves reach)
    S, S2, R = np.array(S)[:, None], np.array(S2)[:, None], np.array(R)
    return S, np.array(A), S2, R


@pytest.mark.parametrize("reward_prior", [1.0, 0.0])
def test_a_reward_seen_once_counts_less_than_one_seen_every_time(reward_prior):
    """x in [0, 1], steps of 0.1 both ways, all known. A push into the wall at x = 0 ("west") paid the one
    time it was tried; a push at x = 1 ("east") paid all 5 times. From x = 0.3 the once-paid end is 4 steps
    away, the always-paid one 8. With reward_prior 1 (one outcome of nothing added to each mean) the push at
    x = 0 is worth 1/2 and the one at x = 1 5/6: the greedy policy goes east (gamma^7 5/6 = 0.67 against
    gamma^3 / 2 = 0.46). With the plain mean (0) both are worth 1 and the nearer one wins."""
    east, west = 0, 1
    S, A, S2, R = _once_and_every_time()
    # successors 1: the discounts above are a nearest-representative plan's (with 4, each step of 0.1 leaves about
    # a tenth of its value to the own representative's share, and the nearer end wins under both priors)
    agent = ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), reward_prior=reward_prior,
                       greedy_reward="plan", successors=1, seed=0)
    agent.observe_batch(S, A, S2, R, R > 0)
    once, every = agent.expected_reward(np.array([0.0]), west), agent.expected_reward(np.array([1.0]), east)
    if reward_prior:
        assert once == pytest.approx(0.5) and every == pytest.approx(5 / 6)
    else:
        assert once == pytest.approx(1.0) and every == pytest.approx(1.0)
    assert agent.act(np.array([0.3]), greedy=True) == (east if reward_prior else west)
    with pytest.raises(ValueError, match="reward_prior"):
        ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), reward_prior=-1.0)


@pytest.mark.parametrize("greedy_reward", ["local", "arrival", "plan"])
def test_the_greedy_policy_goes_where_the_reward_always_came(greedy_reward):
    """The data above, training's plain means (reward_prior 0): training's known way from x = 0.3 is the
    nearer push at x = 0. The greedy policy plans on its own rewards with greedy_prior 1 ("local": the
    action's tries, "arrival": where steps arrive): it goes east, to the push that paid every time;
    with "plan" it follows training's values (west). Training's choice is the same in all three."""
    east, west = 0, 1
    S, A, S2, R = _once_and_every_time()
    agent = ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), greedy_reward=greedy_reward,
                       greedy_prior=1.0, successors=1, seed=0)  # successors 1: as in the test above
    agent.observe_batch(S, A, S2, R, R > 0)
    here = np.array([0.3])
    assert agent.act(here, greedy=True) == (west if greedy_reward == "plan" else east)
    assert int(np.argmax(agent._q_from(agent._step(agent._check_states(here)), "exploit")[0])) == west
    assert agent.act(here, greedy=False) == west  # training follows its known way
    with pytest.raises(ValueError, match="greedy_reward"):
        ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), greedy_reward="somewhere")


@pytest.mark.parametrize("slow_rule", ["explained", "ratio"])
def test_a_position_that_moves_fast_along_a_corridor_is_still_a_slow_dim(slow_rule):
    """A point mass (x, y, vx, vy) in a long corridor along x, stopped by a wall at x = 0.8: it moves along
    x at speed (a big step for x's spread) and barely along y. Its change of x is its velocity times the
    step and its change of vx is the push, so the "explained" rule (what a linear model of the state
    explains of each dim's change) finds both positions slow, and the contexts cut at the wall along x.
    The "ratio" rule (mean |s' - s| over the spread, within slow_factor of the slowest) calls x fast
    (PointMaze UMaze seed 2, session 8: its contexts were bands of y alone) and cuts along y only."""
    rng = np.random.default_rng(0)
    n, dt = 3000, 0.2
    S = np.c_[rng.uniform(-1.5, 0.8, n), rng.uniform(-1, 1, n), rng.uniform(-5, 5, n), rng.uniform(-0.5, 0.5, n)]
    push = rng.choice([-1.0, 1.0], (n, 2)) * [1.0, 0.1]
    S2 = S + np.c_[S[:, 2:] * dt, push]
    wall = S2[:, 0] > 0.8
    S2[wall, 0], S2[wall, 2] = 0.8, 0.0
    actions = (push[:, 0] > 0).astype(np.int64) + 2 * (push[:, 1] > 0)
    # epsilon finer than the states' spacing (values closer than it are ties, which never split)
    agent = ClassAgent(spaces.Box(-10, 10, (4,), np.float64), spaces.Discrete(4), slow_rule=slow_rule, epsilon=1e-4,
                       seed=0)
    agent.observe_batch(S, actions, S2, np.zeros(n), np.zeros(n, bool))
    agent.refit()
    cut_dims = set(agent.tree.feature[agent.tree.feature >= 0].tolist())
    if slow_rule == "explained":
        assert agent.slow_dims().tolist() == [0, 1]
        assert 0 in cut_dims
        # the wall has a context of its own: near it and far from it along the corridor differ
        near, far = np.array([0.7, 0.0, 2.0, 0.0]), np.array([-1.2, 0.0, 2.0, 0.0])
        assert agent.contexts(near) != agent.contexts(far)
    else:
        assert agent.slow_dims().tolist() == [1]
        assert cut_dims <= {1}
    with pytest.raises(ValueError, match="slow_rule"):
        ClassAgent(spaces.Box(-10, 10, (4,), np.float64), spaces.Discrete(4), slow_rule="fastest")


def test_the_one_life_coverage_protocol_never_resets_where_the_episodic_one_does():
    """bench/learning.py's goal-less measurement on the corridor maze: "episodic" restarts at (1,1) at each
    1,000-step horizon, "one-life" is one episode of the whole budget (a random walk, 2,500 env steps)."""
    from classmap.bench.learning import run_coverage

    episodic = run_coverage("corridor", "random", 0, budget=2500, protocol="episodic")
    one_life = run_coverage("corridor", "random", 0, budget=2500, protocol="one-life")
    assert episodic["resets"] == 2 and one_life["resets"] == 0
    assert episodic["env_steps"] == one_life["env_steps"] == 2500
    assert 1 <= one_life["coverage_cells"] <= one_life["free_cells"] == 71
    assert one_life["curve"][-1] == (2500, one_life["coverage_cells"])
    with pytest.raises(ValueError, match="protocol"):
        run_coverage("corridor", "random", 0, budget=10, protocol="forever")


@pytest.mark.parametrize("ties", ["gap", "bins"])
def test_dense_states_leave_the_gap_rule_no_place_to_cut(ties):
    """3,000 states on [0, 1] at resolution 0.01 (neighbours ~0.0003 apart), outcome +-10 either side of
    x = 0.5: "gap" (values closer than the resolution to their neighbour never split) finds no place to cut,
    "bins" (values in one 0.01 cell never split) cuts at the step."""
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, (3000, 1))
    Z = np.where(X[:, :1] > 0.5, 10.0, -10.0) + rng.normal(0, 1, (3000, 1))
    tree = ContextTree(n_actions=1, min_leaf=10, max_leaves=8, min_gain=0.25, ties=ties)
    tree.fit(X, np.zeros(3000, np.int64), Z, resolution=np.array([0.01]))
    if ties == "gap":
        assert tree.n_leaves == 1
    else:
        assert tree.n_leaves >= 2
        assert tree.apply(np.array([[0.45]]))[0] != tree.apply(np.array([[0.55]]))[0]
    with pytest.raises(ValueError, match="ties"):
        ContextTree(n_actions=1, ties="never")


def test_the_goal_less_plan_heads_for_where_it_has_been_least():
    """x in [-1, 1], "left" / "right" move it by 0.05: 800 transitions of both in [-1, 0] (visited often),
    one pass to the right over [0, 1] (visited once). With the visit bonus (default), from x = -0.1 the
    goal-less plan goes right, towards the little-visited side, and values that more than going left."""
    rng = np.random.default_rng(0)
    x = np.r_[rng.uniform(-1, 0, 800), np.arange(0, 1, 0.05)]
    actions = np.r_[rng.integers(0, 2, 800), np.ones(20, np.int64)]  # 0 = left, 1 = right
    x2 = np.clip(x + np.where(actions == 1, 0.05, -0.05), -1, 1)
    agent = ClassAgent(spaces.Box(-1, 1, (1,), np.float64), spaces.Discrete(2), mode="explore", seed=0)
    agent.observe_batch(x[:, None], actions, x2[:, None], np.zeros(len(x)), np.zeros(len(x), bool))
    agent.refit()
    q = agent.q_values(np.array([-0.1]))[0]
    assert q[1] > q[0] + 0.1, q
    assert agent.act(np.array([-0.1])) == 1
    bonus = agent._visit_bonus(np.array([[-0.5], [0.5]]) * agent._planner["metric"])
    assert bonus[1] > 2 * bonus[0]  # a place passed once pays more than one passed often
    with pytest.raises(ValueError, match="explore_power"):
        ClassAgent(spaces.Box(-1, 1, (1,), np.float64), spaces.Discrete(2), explore_power=0.0)


def test_one_episode_of_the_corridor_lets_a_good_policy_visit_twice_a_random_walks_cells():
    """bench/learning.py's steered_reach: a policy told the corridor's cells, steering along it, visits
    >= 46 of the 13 x 13 corridor's 71 cells in one 1,000-step episode (random walks: 22.6 cells in 20
    such episodes), so the episodic protocol does not by itself forbid 2x a random walk there."""
    from classmap.bench.learning import steered_reach

    r = steered_reach("corridor", seed=0)
    assert r["corridor_cells"] == 71 and r["env_steps"] == 1000
    assert 46 <= r["steered_cells"] <= 71


@pytest.mark.parametrize("exploit_warm", [False, True])
def test_a_way_to_the_reward_that_is_gone_is_no_known_way(exploit_warm):
    """x in [0, 1], steps of 0.1 both ways; "east" from x = 0.905 paid and ended 3 times: a known way from
    x = 0.3. Then 40 tries of east at x = 0.9 pay nothing (the goal left): no way to a reward is known any
    more. Planned from zero (exploit_warm off), the known-way values are <= 0 everywhere, so training
    explores; warm-started from the old values (on), what no way supports any more decays by gamma per
    sweep until the sweeps stop (changes under their tolerance), and stays above 0: "a known way" from
    everywhere (PointMaze Medium seed 4, session 9: 99.7% of the states, median value 2e-12)."""
    east, west = 0, 1
    agent = _agent_on_a_line(east, west, [(0.905, east, 1.0, 1.0)] * 3, exploit_warm=exploit_warm)
    here = agent._check_states(np.array([0.3]))
    assert agent._q_from(agent._step(here), "exploit")[0].max() > 0.2  # east, east, ... pays
    agent.observe_batch(np.full((40, 1), 0.9), np.full(40, east), np.full((40, 1), 1.0), np.zeros(40),
                        np.zeros(40, bool))
    live = ~agent._planner["terminal"]
    if exploit_warm:
        assert agent._q_from(agent._step(here), "exploit")[0].max() > 0
    else:
        assert agent._planner["v_exploit"][live].max() <= 0
        assert agent._q_from(agent._step(here), "exploit")[0].max() <= 0


@pytest.mark.parametrize("reward_bonus", [True, False])
def test_before_a_reward_the_optimistic_plan_heads_for_where_it_has_been_least(reward_bonus):
    """Reward mode, no reward seen yet; x in [-1, 0] visited often (800 moves both ways), [0, 1] passed once
    each way, so every action was tried near every state and no pair is unsure. With reward_bonus the
    optimistic plan is worth the goal-less visit bonus on top of the rewards: from x = -0.1 it goes right.
    Without it, every pair is known and worth nothing: both actions tie (the plan does not lead anywhere)."""
    rng = np.random.default_rng(0)
    x = np.r_[rng.uniform(-1, 0, 800), np.arange(0, 1, 0.05), np.arange(1, 0, -0.05)]
    actions = np.r_[rng.integers(0, 2, 800), np.ones(20, np.int64), np.zeros(20, np.int64)]  # 0 = left, 1 = right
    x2 = np.clip(x + np.where(actions == 1, 0.05, -0.05), -1, 1)
    agent = ClassAgent(spaces.Box(-1, 1, (1,), np.float64), spaces.Discrete(2), reward_bonus=reward_bonus, seed=0)
    agent.observe_batch(x[:, None], actions, x2[:, None], np.zeros(len(x)), np.zeros(len(x), bool))
    agent.refit()
    q = agent.q_values(np.array([-0.1]))[0]
    if reward_bonus:
        assert q[1] > q[0] + 0.1, q
        assert agent.act(np.array([-0.1])) == 1
    else:
        assert q[1] == pytest.approx(q[0]), q
    assert agent.q_values(np.array([-0.1]), greedy=True)[0].max() <= 0  # the greedy plan knows no reward either


@pytest.mark.parametrize("successors", [4, 1])
def test_a_prediction_between_representatives_gets_a_value_between_theirs(successors):
    """x in [0, 1], steps of 0.1 both ways, "east" into x = 1 pays. From x = 0.31 and 0.34 east is predicted
    to reach 0.41 and 0.44: the same nearest representative (0.4). With successors 1 both are worth what 0.4
    is; with 4 the value is interpolated between the nearest representatives (0.4 and 0.5 mostly), so the
    prediction nearer 0.5 is worth more (and both more than east from 0.3, predicted to reach 0.4 itself)."""
    east, west = 0, 1
    S, A, S2, R = [], [], [], []
    for rep in range(5):
        for k in range(10):
            S.append(k / 10); A.append(east); S2.append((k + 1) / 10); R.append(1.0 if k == 9 else 0.0)
            if k:
                S.append(k / 10); A.append(west); S2.append((k - 1) / 10); R.append(0.0)
    S, S2, R = np.array(S)[:, None], np.array(S2)[:, None], np.array(R)
    agent = ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), successors=successors, seed=0)
    agent.observe_batch(S, np.array(A), S2, R, R > 0)
    q = agent._q_from(agent._step(agent._check_states(np.array([[0.31], [0.34], [0.3]]))), "exploit")[:, east]
    assert q.min() > 0.2  # a known way
    if successors == 1:
        assert q[0] == pytest.approx(q[1])
    else:
        assert q[2] < q[0] < q[1] - 0.01, q
    with pytest.raises(ValueError, match="successors"):
        ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), successors=0)


@pytest.mark.parametrize("episode_memory", [1.0, 0.0])
def test_a_reward_missed_in_this_episode_is_not_expected_again_in_it(episode_memory):
    """x in [0, 1], steps of 0.1 both ways; "east" from x = 0.9 paid (and ended) in 3 of 6 earlier tries: the
    goal is there some of the times. This episode east from 0.9 paid nothing, then the agent shuttled back in
    [0.5, 0.8]. With episode_memory, training's plan expects no reward where a step of this episode arrived
    without one, so from 0.8 it knows no way for the rest of the episode; once the episode ends, the way is
    known again. Without it, the way stays known within the episode (PointMaze UMaze, session 10: failed
    training episodes rode the top wall past the goal's usual place again and again until the horizon)."""
    east, west = 0, 1
    # replan_every 25: the plan moments this test was written with. (With 10, the last plan comes at a transition
    # where the context's model of east from x = 1.0, never tried there, predicts x = 1.1 at exactly one typical
    # step from this episode's unpaid arrival at 1.0, the edge of episode_memory 1's radius: it falls outside, and
    # that model's reward is a known way of 0.11 from 0.8.)
    agent = _agent_on_a_line(east, west, [(0.9, east, 1.0, 1.0 if rep % 2 else 0.0) for rep in range(6)],
                             episode_memory=episode_memory, replan_every=25)
    here = agent._check_states(np.array([0.8]))

    def known_way():
        return agent._q_from(agent._step(here, episode=True), "exploit")[0].max()

    assert known_way() > 0.2
    x = 0.5
    for _ in range(4):
        agent.observe(np.array([x]), east, 0.0, np.array([x + 0.1]), False)
        x = round(x + 0.1, 1)
    agent.observe(np.array([0.9]), east, 0.0, np.array([1.0]), False)  # the goal is not there this time
    agent.observe(np.array([1.0]), west, 0.0, np.array([0.9]), False)
    agent.observe(np.array([0.9]), west, 0.0, np.array([0.8]), False)
    x = 0.8
    for k in range(30):  # back and forth in [0.5, 0.8]: the plan is rebuilt meanwhile
        a = west if (k // 3) % 2 == 0 else east
        x2 = round(x - 0.1 if a == west else x + 0.1, 1)
        agent.observe(np.array([x]), a, 0.0, np.array([x2]), False)
        x = x2
    if episode_memory:
        assert known_way() <= 0  # training explores (the optimistic plan) from here instead
    else:
        assert known_way() > 0.2
    agent.observe(np.array([x]), east, 0.0, np.array([round(x + 0.1, 1)]), False, truncated=True)
    assert known_way() > 0.2  # a new episode: the goal may be there again
    blob = ClassAgent.restore(agent.snapshot())
    assert blob.episode_memory == episode_memory


@pytest.mark.parametrize("episode_memory", [None, 2.0])
def test_episode_memory_forgets_a_reward_within_one_typical_step_by_default(episode_memory):
    """x in [0, 1], steps of 0.1 both ways (the typical step); "east" from x = 0.9 paid (arriving at 1.0) in 3 of 6
    earlier tries. This episode shuttles in [0.55, 0.85], half a step off the earlier states: its arrivals come 0.15
    from where east from 0.9 arrives. The default radius (1 typical step, 0.1) leaves that reward expected in this
    episode, and from 0.8 the way there is known; with 2 (0.2, the default until session 13) it is forgotten."""
    east, west = 0, 1
    params = {} if episode_memory is None else {"episode_memory": episode_memory}
    agent = _agent_on_a_line(east, west, [(0.9, east, 1.0, 1.0 if rep % 2 else 0.0) for rep in range(6)], **params)
    assert agent.episode_memory == (1.0 if episode_memory is None else episode_memory)
    here = agent._check_states(np.array([0.8]))

    def known_way():
        return agent._q_from(agent._step(here, episode=True), "exploit")[0].max()

    def expected_reward():  # of east from 0.9 in this episode (training's plans)
        return agent._step(agent._check_states(np.array([0.9])), episode=True)[5][0, east]

    assert known_way() > 0.2 and expected_reward() > 0.2
    x = 0.55
    for k in range(30):  # east to 0.85, west to 0.55, ...: three replans meanwhile
        a = east if (k // 3) % 2 == 0 else west
        x2 = round(x + 0.1 if a == east else x - 0.1, 2)
        agent.observe(np.array([x]), a, 0.0, np.array([x2]), False)
        x = x2
    assert agent._planner.get("kd_episode") is not None  # the plan holds this episode's arrivals
    if episode_memory is None:
        assert expected_reward() > 0.2 and known_way() > 0.2
    else:
        assert expected_reward() == 0.0


@pytest.mark.parametrize("replan_every", [10, 25])
def test_an_expected_outcome_enters_the_plan_within_replan_every(replan_every):
    """x in [0, 1]: "east" moved +0.05 everywhere, 200 times; then 10 tries of east at x = 1.5, beyond the states
    seen, that move as the model predicts (no surprise). Until the plan is rebuilt the pair is unsure there (worth
    v_max to the optimistic plan); with the default replan_every (10) the tenth try rebuilds it, with 25 not yet."""
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, 200)
    actions = np.arange(200) % 2  # 0 = east, 1 = west
    nxt = x + np.where(actions == 0, 0.05, -0.05)
    kwargs = {} if replan_every == 10 else {"replan_every": replan_every}
    agent = ClassAgent(spaces.Box(-1, 3, (1,), np.float64), spaces.Discrete(2), seed=0, **kwargs)
    assert agent.replan_every == replan_every
    agent.observe_batch(x[:, None], actions, nxt[:, None], np.zeros(200), np.zeros(200, bool))
    there = np.array([1.5])
    assert agent.q_values(there)[0, 0] == pytest.approx(1.0)  # unsure: optimism's v_max
    for _ in range(10):
        agent.observe(there, 0, 0.0, there + 0.05, False)
    if replan_every == 10:
        assert agent.q_values(there)[0, 0] < 0.99  # known now: what east leads to, no reward seen anywhere
    else:
        assert agent.q_values(there)[0, 0] == pytest.approx(1.0)


@pytest.mark.parametrize("greedy_memory", [0.5, 0.0])
def test_the_greedy_policy_does_not_come_back_for_a_reward_missed_in_its_episode(greedy_memory):
    """x in [0, 1], steps of 0.1 both ways; "east" from x = 0.9 paid (and ended) in 3 of 6 earlier tries. The
    greedy policy knows the way east from 0.8. In this greedy episode (told its steps through observe_greedy,
    nothing learnt) east from 0.9 paid nothing: with greedy_memory its values are recomputed with the episode's
    arrivals, so from 0.8 the way east is no longer worth a reward in this episode, and again once the episode
    ends. Without it the greedy policy goes back east for the same reward (PointMaze Medium seed 5, session 11:
    greedy episodes cycled at rest against a wall next to the goal to the horizon). Radius 0.5 typical steps (the
    default): the arrivals before 1.0 lie a whole step from it (2 would forget the reward at 1.0 once at 0.9)."""
    east, west = 0, 1
    agent = _agent_on_a_line(east, west, [(0.9, east, 1.0, 1.0 if rep % 2 else 0.0) for rep in range(6)],
                             greedy_memory=greedy_memory)
    here = np.array([0.8])
    before = agent.q_values(here, greedy=True)[0]
    assert before[east] > 0.2 and agent.act(here, greedy=True) == east
    n, tries = agent.n_transitions, agent._tries.copy()
    x = 0.5
    while x < 0.95:  # this greedy episode: east from 0.5 to 1.0, the last step expected to pay and paying nothing
        a = agent.act(np.array([x]), greedy=True)
        assert a == east
        agent.observe_greedy(np.array([x]), a, 0.0, np.array([round(x + 0.1, 1)]), False)
        x = round(x + 0.1, 1)
    agent.observe_greedy(np.array([1.0]), west, 0.0, np.array([0.9]), False)
    assert agent.n_transitions == n and np.array_equal(agent._tries, tries)  # nothing learnt
    after = agent.q_values(here, greedy=True)[0]
    if greedy_memory:
        assert after[east] < 0.5 * before[east], (before, after)
    else:
        np.testing.assert_allclose(after, before)
    agent.observe_greedy(np.array([0.9]), west, 0.0, np.array([0.8]), False, truncated=True)
    np.testing.assert_allclose(agent.q_values(here, greedy=True)[0], before)  # a new episode: it may pay again
    assert ClassAgent.restore(agent.snapshot()).greedy_memory == greedy_memory
    with pytest.raises(ValueError, match="greedy_memory"):
        ClassAgent(spaces.Box(-1, 2, (1,), np.float64), spaces.Discrete(2), greedy_memory=-1)


@pytest.mark.parametrize("greedy_memory", [0.5, 0.0])
def test_the_greedy_policy_leaves_a_press_that_did_nothing(greedy_memory):
    """x in [0, 1], steps of 0.1 both ways, "east" from 0.9 paid: from 0.8 the greedy policy goes east. Told that
    in this greedy episode east from 0.8 stayed at 0.8 (a press against something it has not learnt), with
    greedy_memory it takes the other action there next (the same choice would repeat the same loop to the horizon);
    without, east again. A new episode forgets it."""
    east, west = 0, 1
    agent = _agent_on_a_line(east, west, [(0.9, east, 1.0, 1.0)] * 6, greedy_memory=greedy_memory)
    here = np.array([0.8])
    assert agent.act(here, greedy=True) == east
    agent.observe_greedy(here, east, 0.0, here.copy(), False)
    assert agent.act(here, greedy=True) == (west if greedy_memory else east)
    agent.observe_greedy(here, west, 0.0, here.copy(), False, truncated=True)
    assert agent.act(here, greedy=True) == east
