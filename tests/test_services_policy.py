"""The built-in count policy over a real ContextMap's signatures (no network)."""
import numpy as np
import pytest

from classmap.services.policy_service import CountPolicy

context_map = pytest.importorskip("classmap.core.context_map")
spaces = pytest.importorskip("classmap.core.spaces")


def bandit_map(n=400, seed=0):
    """One region of state space; 3 actions; only action 2 pays (and ends the episode)."""
    space = spaces.StateSpace(dims=[spaces.Dimension("x", "continuous", 0.1),
                                    spaces.Dimension("y", "continuous", 0.1)], actions=["a", "b", "c"])
    cmap = context_map.ContextMap(space, max_points_per_action=256, seed=seed)
    rng = np.random.default_rng(seed)
    s = rng.uniform(0, 1, size=(n, 2))
    a = rng.integers(0, 3, n)
    r = (a == 2).astype(float)
    s2 = np.clip(s + rng.normal(0, 0.01, size=s.shape), 0, 1)
    done = a == 2
    cmap.add(s, a, s2, r, done)
    cmap.refit()
    return cmap, (s, a, s2, r, done)


def test_exploit_takes_the_paying_action_explore_tries_the_untried():
    cmap, (s, a, s2, r, done) = bandit_map()
    policy = CountPolicy(3, known_after=3, seed=0)
    policy.set_map(cmap)
    # only actions 0 and 2 observed so far: explore must go for the untried action 1
    seen = a != 1
    policy.observe(s[seen], a[seen], s2[seen], r[seen], done[seen])
    policy.replan()
    probe = np.full((20, 2), 0.5)
    assert (policy.act(probe, "explore") == 1).all()
    assert (policy.act(probe, "exploit") == 2).all()
    # once 1 is known too (and pays nothing), explore has nothing left to try: it goes for the reward
    policy.observe(s[~seen], a[~seen], s2[~seen], r[~seen], done[~seen])
    policy.replan()
    assert (policy.act(probe, "explore") == 2).all()


def test_new_map_version_relabels_what_was_learned_and_checkpoint_round_trips():
    cmap, cols = bandit_map()
    policy = CountPolicy(3, seed=1)
    policy.observe(*cols)  # before any map: one abstract state for everything
    policy.replan()
    policy.set_map(cmap)  # relabel with the map's signatures
    probe = np.full((4, 2), 0.5)
    assert (policy.act(probe, "exploit") == 2).all()
    restored = CountPolicy(3, seed=2)
    restored.load_state(policy.state_bytes())
    restored.set_map(cmap)
    assert restored.observed == policy.observed
    assert (restored.act(probe, "exploit") == 2).all()
    with pytest.raises(ValueError, match="mode"):
        policy.act(probe, "greedy")
    with pytest.raises(ValueError, match="not a"):
        restored.load_state(b"\x80")
