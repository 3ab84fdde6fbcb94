"""The count policy's choice of actions (a real fitted ContextMap; no network): its act, with the one-state
path, chooses what the rule it had before this session chose, draw for draw, on fixed inputs."""
import numpy as np
import pytest

from classmap.services.policy_service import CountPolicy
from test_policy_observe_chunk import fitted_map


def reference_act(policy, states, mode):
    """CountPolicy's act before its one-state path (session 8's code, kept here as the reference)."""
    model = policy._model
    states = np.asarray(states, np.float64)
    n = len(states)
    signatures = model.signatures(states)
    q_table = model.q_explore if mode == "explore" else model.q_exploit
    n_sa = model.n_sa
    index = model.index
    rows = np.fromiter((index.get(sig, -1) for sig in signatures.tolist()), np.int64, n)
    known = (rows >= 0) & (rows < min(len(q_table), len(n_sa)))
    score = 1e-9 * policy.rng.random((n, policy.n_actions))
    if known.all():
        score += q_table[rows] - 1e-6 * n_sa[rows]
    elif known.any():
        k = rows[known]
        score[known] += q_table[k] - 1e-6 * n_sa[k]
    return score.argmax(1).astype(np.int64)


def trained_policies():
    cmap, batch = fitted_map(seed=3)
    policies = []
    for _ in range(2):  # two copies, the same seed: the same draws
        p = CountPolicy(3, seed=11, known_after=2)
        p.set_map(cmap)
        p.observe(*batch)
        p.replan()
        policies.append(p)
    return policies, batch


@pytest.mark.parametrize("mode", ["explore", "exploit"])
def test_act_chooses_as_before_on_fixed_states(mode):
    (new, old), (s, a, s2, r, d) = trained_policies()
    rng = np.random.default_rng(5)
    # states the map knows (its own), states around them, and states far from all of them (unknown rows)
    pool = np.concatenate([s[:200], s[:200] + rng.normal(0, 0.05, (200, 2)), rng.uniform(-3, 4, (100, 2))])
    chosen = []
    for i in range(len(pool)):
        one = pool[i:i + 1]
        got, want = new.act(one, mode), reference_act(old, one, mode)
        assert got.dtype == want.dtype == np.int64 and got.tolist() == want.tolist(), i
        chosen.append(int(got[0]))
    for n in (2, 5, 64):  # batches go through the rule as it was
        got, want = new.act(pool[:n], mode), reference_act(old, pool[:n], mode)
        assert got.tolist() == want.tolist()
    # the states were not all alike: known and unknown rows, more than one action chosen
    rows = [new._model.index.get(int(sig), -1) for sig in new._model.signatures(pool)]
    assert min(rows) == -1 and max(rows) >= 0
    assert len(set(chosen)) > 1
