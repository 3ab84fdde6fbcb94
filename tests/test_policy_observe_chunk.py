"""The count policy's observe chunk (a real ContextMap; no network)."""
import numpy as np
import pytest

from classmap.services.policy_service import CountPolicy

context_map = pytest.importorskip("classmap.core.context_map")
spaces = pytest.importorskip("classmap.core.spaces")


def fitted_map(n=600, seed=0):
    space = spaces.StateSpace(dims=[spaces.Dimension("x", "continuous", 0.1),
                                    spaces.Dimension("y", "continuous", 0.1)], actions=["a", "b", "c"])
    cmap = context_map.ContextMap(space, max_points_per_action=256, seed=seed)
    rng = np.random.default_rng(seed)
    s = np.concatenate([rng.uniform(0, 0.3, size=(n // 2, 2)), rng.uniform(0.7, 1, size=(n - n // 2, 2))])
    a = rng.integers(0, 3, n)
    r = (a == 2).astype(float)
    s2 = np.clip(s + rng.normal(0, 0.01, size=s.shape), 0, 1)
    cmap.add(s, a, s2, r, a == 2)
    cmap.refit()
    return cmap, (s, a, s2, r, a == 2)


def by_signature(model):
    """The counts keyed by map signature: (n_sa and r_sa per signature, edges between signatures)."""
    sig_of = {row: sig for sig, row in model.index.items()}
    sig_of[-1] = "terminal"
    rows = {sig: (model.n_sa[row].tolist(), np.round(model.r_sa[row], 9).tolist()) for sig, row in model.index.items()}
    edges = {(sig_of[i], j, sig_of[k]): c for (i, j, k), c in model.edges.items()}
    return rows, edges


@pytest.mark.parametrize("chunk", [1, 7, 64, 10_000])
def test_any_observe_chunk_counts_the_same(chunk):
    cmap, cols = fitted_map()
    reference = CountPolicy(3, seed=0)
    reference.set_map(cmap)
    reference.observe(*cols)
    policy = CountPolicy(3, seed=0, observe_chunk=chunk)
    policy.set_map(cmap)
    policy.observe(*cols)
    assert policy.observed == reference.observed == len(cols[1])
    # dense rows are numbered in the order signatures first appear (chunk by chunk): compare by signature
    assert by_signature(policy._model) == by_signature(reference._model)
    policy.replan()
    reference.replan()
    probe = cols[0][:50]
    np.testing.assert_array_equal(policy.act(probe, "exploit"), reference.act(probe, "exploit"))


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "64"])
def test_a_bad_observe_chunk_is_refused(bad):
    with pytest.raises(ValueError, match="observe_chunk"):
        CountPolicy(3, observe_chunk=bad)


def test_the_kept_transitions_are_the_last_buffer_size_ones_in_order():
    """Past its capacity the policy keeps exactly the last buffer_size transitions (across batch
    boundaries and wrap-arounds): a new map version counts them alone, as a fresh policy does."""
    cmap, cols = fitted_map(n=900)
    policy = CountPolicy(3, seed=0, buffer_size=250)
    policy.set_map(cmap)
    for lo in range(0, 900, 70):  # batches that straddle the ring's end
        policy.observe(*(c[lo:lo + 70] for c in cols))
    assert policy.observed == 900
    policy.set_map(cmap)  # relabel: only what is kept
    fresh = CountPolicy(3, seed=0)
    fresh.set_map(cmap)
    fresh.observe(*(c[-250:] for c in cols))
    assert by_signature(policy._model) == by_signature(fresh._model)
    import msgpack
    from classmap.schemas import array_from_wire
    kept = [array_from_wire(c) for c in msgpack.unpackb(policy.state_bytes(), raw=False)["columns"]]
    for k, c in zip(kept, cols):
        np.testing.assert_array_equal(k, c[-250:])
    one_big = CountPolicy(3, seed=0, buffer_size=250)  # one batch larger than the whole buffer
    one_big.set_map(cmap)
    one_big.observe(*cols)
    one_big.set_map(cmap)
    assert by_signature(one_big._model) == by_signature(fresh._model)


def test_kept_transitions_of_another_shape_are_refused_before_counting():
    policy = CountPolicy(3, seed=0, buffer_size=100)
    rng = np.random.default_rng(0)
    policy.observe(rng.normal(size=(5, 2)), np.zeros(5, int), rng.normal(size=(5, 2)), np.zeros(5), np.zeros(5, bool))
    with pytest.raises(ValueError, match="shape"):
        policy.observe(rng.normal(size=(5, 3)), np.zeros(5, int), rng.normal(size=(5, 3)), np.zeros(5),
                       np.zeros(5, bool))
    assert policy.observed == 5
    with pytest.raises(ValueError, match="buffer_size"):
        CountPolicy(3, buffer_size=0)


def test_relabelling_takes_at_most_its_share_of_a_core():
    """relabel_max_cpu 0.1: a new map version's relabelling (and plan) sleeps 9 s for each second of
    CPU it takes, so set_map lasts at least 10x its CPU (only a lower bound: a slow machine makes it
    longer, never shorter); it counts exactly what a policy relabelling at full speed counts."""
    import time

    cmap, cols = fitted_map(n=900)
    paced = CountPolicy(3, seed=0, relabel_max_cpu=0.1)
    full = CountPolicy(3, seed=0, relabel_max_cpu=1.0)
    for policy in (paced, full):
        policy.set_map(cmap)
        policy.observe(*cols)
    cpu_before = paced.relabel_cpu_seconds
    t0 = time.monotonic()
    paced.set_map(cmap)
    wall = time.monotonic() - t0
    cpu = paced.relabel_cpu_seconds - cpu_before
    assert cpu > 0 and wall >= cpu / 0.1 - 1e-3
    full.set_map(cmap)
    assert by_signature(paced._model) == by_signature(full._model)
    probe = cols[0][:50]
    np.testing.assert_array_equal(paced.act(probe, "exploit"), full.act(probe, "exploit"))
    for bad in (0.0, 1.5, -1, True):
        with pytest.raises(ValueError, match="relabel_max_cpu"):
            CountPolicy(3, relabel_max_cpu=bad)
