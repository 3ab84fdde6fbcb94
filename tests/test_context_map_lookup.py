"""ContextMap.lookup against a direct evaluation of its definition.

The context of a state for an action is the collection whose s-marginal (its pieces'
Gaussians, each weighted by its share) has the highest density at phi(s); the margin
is the log2 ratio to the runner-up. Here that is computed piece by piece with scipy's
multivariate normal and logsumexp from each model's means, covariances and weights,
independently of the lookup's quadratic-feature GEMM, its floored log-sum-exp and its
grid of every action's collections.
"""
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from classmap.core import context_map as context_map_module
from classmap.core.context_map import ContextMap
from classmap.core.spaces import Dimension, StateSpace


def direct_contexts(cm: ContextMap, states: np.ndarray):
    """(n, A) contexts and margins (bits) from the models' pieces, one Gaussian at a time."""
    phi = cm.space.features(np.asarray(states, np.float64))
    n, A = len(phi), cm.space.n_actions
    contexts = np.zeros((n, A), np.int64)
    margins = np.full((n, A), np.inf)
    for a, model in enumerate(cm._models):
        if model is None or model.n_contexts == 1:
            continue
        coll = np.full((n, model.n_contexts), -np.inf)
        for c in range(model.n_contexts):
            terms = []
            for k in np.flatnonzero(model.piece_collection == c):
                L = model.piece_chol_inv[k]                    # Sigma^-1 = L'L
                cov = np.linalg.inv(L.T @ L)
                terms.append(model.piece_log_weight[k] +
                             multivariate_normal(model.piece_mean[k], cov, allow_singular=False).logpdf(phi))
            coll[:, c] = logsumexp(np.reshape(terms, (len(terms), n)), axis=0)
        order = np.argsort(-coll, axis=1, kind="stable")
        contexts[:, a] = order[:, 0]
        top = np.take_along_axis(coll, order[:, :1], 1)[:, 0]
        second = np.take_along_axis(coll, order[:, 1:2], 1)[:, 0]
        margins[:, a] = (top - second) / np.log(2.0)
    return contexts, margins


def assert_matches_direct(cm: ContextMap, probe: np.ndarray):
    res = cm.lookup(probe)
    contexts, margins = direct_contexts(cm, probe)
    # a state within a rounding error of a boundary may go either way: none of these is
    close = np.isfinite(margins) & (margins < 1e-6)
    assert not close.any()
    np.testing.assert_array_equal(res.contexts, contexts)
    finite = np.isfinite(margins)
    np.testing.assert_array_equal(np.isfinite(res.margins), finite)
    # scipy's logpdf forms (x - mu)' Sigma^-1 (x - mu) by another route: agree to rounding
    np.testing.assert_allclose(res.margins[finite], margins[finite], rtol=1e-6, atol=1e-5)
    # a signature is the tuple of the state's contexts, one id per tuple
    table = cm.signature_table()
    np.testing.assert_array_equal(table[res.signatures], contexts)
    for sid, t in res.signature_tuples.items():
        assert tuple(table[sid]) == t
    return res


def _fit(space, s, a, ns, r, done, max_points=300):
    cm = ContextMap(space, max_points_per_action=max_points, refit_every=None)
    for lo in range(0, len(s), 256):
        sl = slice(lo, lo + 256)
        cm.add(s[sl], a[sl], ns[sl], r[sl], done[sl])
    assert cm.refit()
    return cm


@pytest.fixture(scope="module")
def wide_map():
    """16 continuous dims (the services benchmark's), 3 actions: six blobs of states (heavy-tailed, so
    a context takes several pieces), where each action moves dim 0 forward or back by blob."""
    rng = np.random.default_rng(2)
    n, d = 6000, 16
    centres = 3.0 * rng.normal(size=(6, d))
    blob = rng.integers(0, 6, n)
    s = centres[blob] + rng.gamma(1.0, size=(n, 1)) * rng.normal(size=(n, d))
    a = rng.integers(0, 3, n)
    ns = s.copy()
    ns[:, 0] += np.where((blob + a) % 2 == 0, 0.5, -0.5) + 0.01 * rng.normal(size=n)
    r = np.zeros(n)
    done = np.zeros(n, bool)
    cm = _fit(StateSpace(dims=[Dimension(f"s{i}", resolution=0.05) for i in range(d)],
                         actions=("a", "b", "c")), s, a, ns, r, done)
    assert min(cm.n_contexts(x) for x in range(3)) >= 2 and len(cm._lk_const) > sum(cm.n_contexts(x) for x in range(3))
    return cm


@pytest.fixture(scope="module")
def mixed_map():
    """Circular and categorical dims (phi(s) is not s), and one action never taken (unfitted)."""
    rng = np.random.default_rng(3)
    n = 3000
    heading = rng.uniform(-np.pi, np.pi, n)
    door = rng.integers(0, 2, n)
    x = rng.uniform(0, 10, n)
    s = np.c_[x, heading, door]
    a = rng.integers(0, 2, n)  # action 2 ("wait") never appears
    ns = s.copy()
    ns[:, 0] += np.where((a == 0) & (door == 1), 0.5, 0.0) + np.where(a == 1, np.cos(heading), 0.0)
    ns[:, 1] = np.mod(heading + 0.2 * (a == 1) + np.pi, 2 * np.pi) - np.pi
    r = np.zeros(n)
    done = np.zeros(n, bool)
    space = StateSpace(dims=(Dimension("x", resolution=0.05), Dimension("heading", kind="circular", resolution=0.02),
                             Dimension("door", kind="categorical", n_categories=2)),
                       actions=("push", "drive", "wait"))
    cm = _fit(space, s, a, ns, r, done)
    assert cm._models[2] is None and cm.n_contexts("push") >= 2
    return cm


def test_wide_lookup_matches_a_direct_evaluation(wide_map):
    rng = np.random.default_rng(7)
    probe = np.r_[3.0 * rng.normal(size=(300, 16)), 20.0 * rng.normal(size=(40, 16))]  # far ones too
    res = assert_matches_direct(wide_map, probe)
    # one state at a time (an act query) and act-sized batches give the same answers
    for i in range(0, len(probe), 17):
        one = wide_map.lookup(probe[i:i + 1])
        assert one.signatures[0] == res.signatures[i]
        np.testing.assert_array_equal(one.contexts[0], res.contexts[i])
        np.testing.assert_allclose(one.margins[0], res.margins[i], rtol=1e-12, atol=1e-9)  # BLAS blocking
    batch = wide_map.lookup(probe[:64])
    np.testing.assert_array_equal(batch.signatures, res.signatures[:64])
    np.testing.assert_allclose(batch.margins, res.margins[:64], rtol=1e-12, atol=1e-9)  # BLAS blocking


def test_mixed_lookup_matches_a_direct_evaluation(mixed_map):
    rng = np.random.default_rng(8)
    probe = np.c_[rng.uniform(-2, 12, 400), rng.uniform(-np.pi, np.pi, 400), rng.integers(0, 2, 400)]
    res = assert_matches_direct(mixed_map, probe)
    # the action never taken: context 0 everywhere, infinitely sure
    assert np.all(res.contexts[:, 2] == 0) and np.all(np.isinf(res.margins[:, 2]))
    for i in range(0, len(probe), 23):  # one state at a time (an act query): the same answers
        one = mixed_map.lookup(probe[i:i + 1])
        np.testing.assert_array_equal(one.contexts[0], res.contexts[i])
        np.testing.assert_allclose(one.margins[0], res.margins[i], rtol=1e-12, atol=1e-9)


def test_chunked_lookup_matches_a_direct_evaluation(wide_map, monkeypatch):
    """Large batches go through the lookup in chunks: the same answers as in one pass."""
    rng = np.random.default_rng(9)
    probe = 3.0 * rng.normal(size=(200, 16))
    whole = wide_map.lookup(probe)
    monkeypatch.setattr(context_map_module, "_LOOKUP_CHUNK_ELEMENTS", 7 * max(wide_map._lk_quad.shape))
    chunked = assert_matches_direct(wide_map, probe)  # 7 states per chunk
    np.testing.assert_array_equal(chunked.contexts, whole.contexts)
    np.testing.assert_allclose(chunked.margins, whole.margins, rtol=1e-12, atol=1e-9)  # BLAS blocking


def test_per_piece_lookup_above_the_quadratic_limit_matches_a_direct_evaluation(wide_map):
    """Spaces with more than _QUADRATIC_MAX_FEATURES features take the per-piece form."""
    rng = np.random.default_rng(10)
    probe = 3.0 * rng.normal(size=(100, 16))
    table, wide_map._lk_quad = wide_map._lk_quad, None
    try:
        assert_matches_direct(wide_map, probe)
    finally:
        wide_map._lk_quad = table


def test_lookup_refuses_bad_states_with_a_reason(wide_map):
    with pytest.raises(ValueError, match="shape"):
        wide_map.lookup(np.zeros((2, 15)))
    with pytest.raises(ValueError, match="non-finite"):
        wide_map.lookup(np.full((1, 16), np.nan))
    with pytest.raises(ValueError, match="numeric"):
        wide_map.lookup([["a"] * 16])


def test_snapshot_later_packs_the_map_as_it_was_when_called(mixed_map):
    """The map service copies the state under its lock and packs it outside: the bytes must be
    the snapshot of the moment of the call, whatever the map takes in afterwards."""
    cm = ContextMap.restore(mixed_map.snapshot())
    pack = cm.snapshot_later()
    expected = cm.snapshot()
    rng = np.random.default_rng(12)
    n = 2000  # past the pending buffers' flush (they are reused from their first row)
    s = np.c_[rng.uniform(0, 10, n), rng.uniform(-np.pi, np.pi, n), rng.integers(0, 2, n)]
    cm.add(s, rng.integers(0, 3, n), s, np.ones(n), np.zeros(n, bool))
    assert cm.snapshot() != expected
    assert pack() == expected
    assert ContextMap.restore(pack()).n_transitions == mixed_map.n_transitions


def test_collection_sums_leave_out_only_what_cannot_count():
    # the log-sum-exp of each collection skips terms below lse_cut (together < 2^-54 of the best's
    # own 1): against every term summed, the same to rounding, sparse and dense alike. Collections
    # of 1-60 pieces; the table's own cut for its largest
    from types import SimpleNamespace

    from classmap.core.context_map import lse_cut
    rng = np.random.default_rng(11)
    sizes = np.array([1, 60, 7, 33, 2, 60])
    seg = np.r_[0, np.cumsum(sizes)[:-1]]
    tables = SimpleNamespace(_lk_seg=seg, _lk_piece_coll=np.repeat(np.arange(len(sizes)), sizes),
                             _lk_lse_cut=lse_cut(int(sizes.max())))
    K = int(sizes.sum())
    for spread in (1.0, 20.0, 5000.0):  # nearly every term near its best, many, almost none
        log_p = rng.normal(size=(K, 64)) * spread - 300.0
        # the worst case for the cut: the terms just below it, as many as a collection holds
        log_p[seg[1]] = log_p[seg[1]:seg[1] + 60].max(axis=0) + 1.0
        log_p[seg[1] + 1:seg[1] + 60] = log_p[seg[1]] + tables._lk_lse_cut - 1e-9
        top = np.maximum.reduceat(log_p, seg, axis=0)
        want = top + np.log(np.add.reduceat(np.exp(log_p - top[tables._lk_piece_coll]), seg, axis=0))
        got = ContextMap._collection_log_densities(tables, log_p.copy())
        np.testing.assert_allclose(got, want, rtol=4e-16, atol=0)
        np.testing.assert_allclose(ContextMap._collection_log_densities(tables, log_p[:, 0].copy()), want[:, 0],
                                   rtol=4e-16)
