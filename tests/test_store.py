"""PointStore: the cap, exact statistics under merges, the Ward choice, bad input."""
import numpy as np
import pytest

from classmap.core.store import PointStore


def _state_equal(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        va, vb = a[k], b[k]
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            if va is None or vb is None or not np.array_equal(np.asarray(va), np.asarray(vb)):
                return False
        elif va != vb:
            return False
    return True


def _reference_greedy(X, w, M, eps):
    """One-pair-at-a-time Ward merging with a full O(m^2) search (float64)."""
    pts = []  # (w, mean)
    for x, wi in zip(X, w):
        pts.append((wi, x.astype(np.float64)))
        if len(pts) > M:
            W = np.array([p[0] for p in pts])
            mu = np.array([p[1] for p in pts]) / eps
            D = ((mu[:, None] - mu[None]) ** 2).sum(-1)
            C = W[:, None] * W[None] / (W[:, None] + W[None]) * D
            np.fill_diagonal(C, np.inf)
            i, j = np.unravel_index(np.argmin(C), C.shape)
            wi_, wj_ = pts[i][0], pts[j][0]
            merged = (wi_ + wj_, (wi_ * pts[i][1] + wj_ * pts[j][1]) / (wi_ + wj_))
            pts = [p for k, p in enumerate(pts) if k not in (i, j)] + [merged]
    return np.array([p[0] for p in pts]), np.array([p[1] for p in pts])


@pytest.mark.parametrize("batch", [1, 7, 64, 600])
def test_never_exceeds_cap_and_preserves_totals_exactly(batch):
    rng = np.random.default_rng(batch)
    d, M = 6, 100
    X = rng.normal(size=(3000, d)) * np.array([1, 2, 3, 0.1, 10, 1]) + 1e3  # large offset: cancellation-prone
    w = rng.uniform(0.5, 3.0, size=len(X))
    store = PointStore(d, M, resolution=np.array([0.1, 0.2, 0.3, 0.01, 1.0, 0.1]))
    seen = 0
    for start in range(0, len(X), batch):
        store.add(X[start:start + batch], sample_weight=w[start:start + batch])
        seen += len(X[start:start + batch])
        assert store.n_points <= M
        assert store.n_points == min(seen, M)
    assert store.n_merges == len(X) - M
    assert store.total_weight() == pytest.approx(w.sum(), rel=1e-12)
    np.testing.assert_allclose(store.total_mean(), np.average(X, axis=0, weights=w), rtol=1e-12)
    np.testing.assert_allclose(store.total_covariance(), np.cov(X.T, aweights=w, bias=True), rtol=1e-9, atol=1e-12)
    # each stored point: positive weight, symmetric PSD own scatter
    S = store.scatters_
    np.testing.assert_allclose(S, S.transpose(0, 2, 1), atol=1e-9)
    assert np.linalg.eigvalsh(S).min() > -1e-8 * np.abs(S).max()


def test_merged_point_carries_the_sum_of_the_pair_statistics():
    # two heavy points 1.0 apart (Ward cost 5*5/10*1 = 2.5) and two light ones
    # 1.5 apart (cost 0.5*1.5^2 = 1.125): Ward merges the light pair, plain
    # nearest-distance would merge the heavy one.
    X = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [11.5, 0.0]])
    w = np.array([5.0, 5.0, 1.0, 1.0])
    S_in = np.zeros((4, 2, 2))
    S_in[2] = [[0.3, 0.1], [0.1, 0.2]]
    S_in[3] = [[0.5, 0.0], [0.0, 0.4]]
    store = PointStore(2, 3)
    store.add(X, sample_weight=w, point_scatter=S_in)
    assert store.n_points == 3
    merged = np.flatnonzero(store.weights_ == 2.0)
    assert len(merged) == 1
    k = merged[0]
    np.testing.assert_allclose(store.means_[k], [10.75, 0.0])
    d = X[3] - X[2]
    expected = S_in[2] + S_in[3] + 0.5 * np.outer(d, d)  # w_i w_j / (w_i + w_j) = 1/2
    np.testing.assert_allclose(store.scatters_[k], expected, rtol=1e-12)
    heavy = np.sort(store.means_[store.weights_ == 5.0][:, 0])
    np.testing.assert_array_equal(heavy, [0.0, 1.0])


def test_resolution_sets_the_units_of_the_ward_cost():
    # pair A differs by 1 in dim 0, pair B by 3 in dim 1; eps = (0.1, 1) makes A the costlier pair
    X = np.array([[0.0, 0.0], [1.0, 0.0], [50.0, 0.0], [50.0, 3.0]])
    coarse_y = PointStore(2, 3, resolution=np.array([0.1, 1.0]))
    coarse_y.add(X)
    assert sorted(map(tuple, np.round(coarse_y.means_, 6))) == [(0.0, 0.0), (1.0, 0.0), (50.0, 1.5)]
    uniform = PointStore(2, 3)
    uniform.add(X)
    assert sorted(map(tuple, np.round(uniform.means_, 6))) == [(0.5, 0.0), (50.0, 0.0), (50.0, 3.0)]


def test_one_at_a_time_matches_the_exhaustive_greedy_reference():
    rng = np.random.default_rng(7)
    d, M = 3, 40
    X = np.concatenate([rng.normal(size=(150, d)), rng.normal(size=(100, d)) * 0.3 + 4])
    rng.shuffle(X)
    w = rng.uniform(0.5, 2.0, size=len(X))
    eps = np.array([0.5, 1.0, 2.0])
    store = PointStore(d, M, resolution=eps, refresh_budget=np.inf)
    for x, wi in zip(X, w):
        store.add(x[None], sample_weight=[wi])
    ref_w, ref_mu = _reference_greedy(X, w, M, eps)
    got = np.lexsort(store.means_.T)
    want = np.lexsort(ref_mu.T)
    np.testing.assert_allclose(store.means_[got], ref_mu[want], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(store.weights_[got], ref_w[want], rtol=1e-12)


def test_batched_merging_stays_close_to_one_at_a_time_greedy():
    # batches merge the cheapest reciprocal pairs together: the Ward objective
    # (sum of own scatters, eps units) must stay near the one-at-a-time value
    # (measured 3-6% above it at this cap / batch ratio, 20% at M = 60)
    rng = np.random.default_rng(3)
    d, M = 4, 500
    X = np.sin(rng.normal(size=(4000, 2)) @ rng.normal(size=(2, d))) + 0.01 * rng.normal(size=(4000, d))
    one = PointStore(d, M, refresh_budget=np.inf)
    for x in X:
        one.add(x[None])
    batched = PointStore(d, M)
    for start in range(0, len(X), 64):
        batched.add(X[start:start + 64])
    objective = lambda s: np.trace(s.scatters_, axis1=1, axis2=2).sum()  # noqa: E731
    assert objective(batched) <= 1.10 * objective(one)


@pytest.mark.parametrize("bad", [
    dict(X=np.zeros((3, 4))),                                  # wrong dimensionality
    dict(X=np.zeros(3)),                                       # not 2-D
    dict(X=np.array([[0.0, np.nan, 0.0]])),                    # NaN
    dict(X=np.array([[0.0, np.inf, 0.0]])),                    # inf
    dict(X=np.zeros((2, 3)), sample_weight=[1.0, -1.0]),       # negative weight
    dict(X=np.zeros((2, 3)), sample_weight=[1.0]),             # weight shape
    dict(X=np.zeros((2, 3)), sample_weight=[1.0, np.nan]),     # NaN weight
    dict(X=np.zeros((2, 3)), point_scatter=np.zeros((2, 2, 2))),  # scatter shape
    dict(X=np.zeros((1, 3)), point_scatter=np.array([[[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]])),  # asymmetric
    dict(X=np.zeros((1, 3)), point_scatter=-np.eye(3)[None]),  # negative diagonal
])
def test_bad_input_raises_and_leaves_the_store_unchanged(bad):
    rng = np.random.default_rng(0)
    store = PointStore(3, 20)
    store.add(rng.normal(size=(50, 3)))
    before = store.to_state()
    with pytest.raises(ValueError):
        store.add(**bad)
    assert _state_equal(before, store.to_state())


def test_constructor_rejects_bad_parameters():
    for kwargs in (dict(dim=0, max_points=10), dict(dim=2, max_points=1), dict(dim=2, max_points=10, resolution=[1.0]),
                   dict(dim=2, max_points=10, resolution=[1.0, 0.0]), dict(dim=2, max_points=10, refresh_budget=-1)):
        with pytest.raises(ValueError):
            PointStore(**kwargs)


def test_zero_weight_points_are_skipped():
    store = PointStore(2, 10)
    store.add(np.array([[0.0, 0.0], [5.0, 5.0], [1.0, 1.0]]), sample_weight=[1.0, 0.0, 1.0])
    assert store.n_points == 2
    np.testing.assert_allclose(store.total_mean(), [0.5, 0.5])


def test_pop_changed_reports_new_and_removed_ids():
    rng = np.random.default_rng(1)
    store = PointStore(2, 10)
    store.add(rng.normal(size=(10, 2)))
    first = store.pop_changed()
    assert len(first.ids) == 10 and len(first.removed_ids) == 0
    np.testing.assert_array_equal(store.ids_[first.indices], first.ids)
    assert len(store.pop_changed().ids) == 0  # nothing happened since
    before = set(store.ids_.tolist())
    store.add(rng.normal(size=(3, 2)))
    ch = store.pop_changed()
    after = set(store.ids_.tolist())
    assert set(ch.removed_ids.tolist()) == before - after
    assert set(ch.ids.tolist()) == after - before
    np.testing.assert_array_equal(store.ids_[ch.indices], ch.ids)
    assert len(ch.removed_ids) >= 3  # three merges each remove at least one old id


def test_state_round_trip_continues_identically():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(900, 5))
    a = PointStore(5, 64, resolution=0.3)
    a.add(X[:500])
    b = PointStore.from_state(a.to_state())
    assert _state_equal(a.to_state(), b.to_state())
    for start in range(500, 900, 64):
        a.add(X[start:start + 64])
        b.add(X[start:start + 64])
    assert _state_equal(a.to_state(), b.to_state())


def test_views_are_read_only():
    store = PointStore(2, 5)
    store.add(np.ones((3, 2)))
    with pytest.raises(ValueError):
        store.weights_[0] = 7.0


@pytest.mark.parametrize("absorb", [True, False])
def test_absorption_keeps_totals_and_scatters_exact(absorb):
    # weighted points with own scatters, far past the cap, through both ingest paths
    rng = np.random.default_rng(11)
    d, M = 5, 60
    X = rng.normal(size=(2000, d)) * 3 + 500.0
    w = rng.uniform(0.2, 4.0, size=len(X))
    L = rng.normal(size=(len(X), d, d)) * 0.1
    S_in = L @ L.transpose(0, 2, 1)
    store = PointStore(d, M, resolution=0.5, absorb=absorb)
    for start in range(0, len(X), 128):
        sl = slice(start, start + 128)
        store.add(X[sl], sample_weight=w[sl], point_scatter=S_in[sl])
        assert store.n_points <= M
    assert store.n_merges == len(X) - M
    assert store.total_weight() == pytest.approx(w.sum(), rel=1e-12)
    mean = np.average(X, axis=0, weights=w)
    np.testing.assert_allclose(store.total_mean(), mean, rtol=1e-12)
    scatter = S_in.sum(axis=0) + ((X - mean) * w[:, None]).T @ (X - mean)
    np.testing.assert_allclose(store.total_scatter(), scatter, rtol=1e-9)
    S = store.scatters_
    np.testing.assert_allclose(S, S.transpose(0, 2, 1), atol=1e-9)
    assert np.linalg.eigvalsh(S).min() > -1e-8 * np.abs(S).max()


def test_a_point_next_to_a_stored_point_is_absorbed_into_it():
    # full store of 4 far-apart heavy points; a point 0.1 from one of them is
    # cheaper to merge there than any stored pair: it joins it, nothing else moves
    X = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    store = PointStore(2, 4)
    store.add(X, sample_weight=np.full(4, 9.0))
    ids_before = store.ids_.copy()
    store.add(np.array([[10.1, 10.0]]))
    assert store.n_points == 4 and store.n_merges == 1
    k = int(np.argmax(store.weights_))
    assert store.weights_[k] == 10.0
    np.testing.assert_allclose(store.means_[k], [10.01, 10.0])
    np.testing.assert_allclose(store.scatters_[k], [[9.0 * 0.01 / 10.0, 0.0], [0.0, 0.0]], atol=1e-15)
    # the grown point is a new point (fresh id); the other three are untouched
    assert len(set(store.ids_.tolist()) & set(ids_before.tolist())) == 3
    ch = store.pop_changed()
    assert len(ch.ids) == 4  # first call: all; changes since creation


def test_absorbing_stays_close_to_one_at_a_time_greedy():
    rng = np.random.default_rng(3)
    d, M = 4, 500
    X = np.sin(rng.normal(size=(4000, 2)) @ rng.normal(size=(2, d))) + 0.01 * rng.normal(size=(4000, d))
    one = PointStore(d, M, refresh_budget=np.inf)
    for x in X:
        one.add(x[None])
    absorbing = PointStore(d, M, absorb=True)
    plain = PointStore(d, M, absorb=False)
    for start in range(0, len(X), 256):
        absorbing.add(X[start:start + 256])
        plain.add(X[start:start + 256])
    objective = lambda s: np.trace(s.scatters_, axis1=1, axis2=2).sum()  # noqa: E731
    assert objective(absorbing) <= 1.10 * objective(one)
    np.testing.assert_allclose(absorbing.total_covariance(), plain.total_covariance(), rtol=1e-9, atol=1e-12)


def test_state_carries_the_ingest_options():
    store = PointStore(3, 10, refresh_budget=5.0, absorb=False)
    store.add(np.random.default_rng(0).normal(size=(30, 3)))
    back = PointStore.from_state(store.to_state())
    assert back.absorb is False and back.refresh_budget == 5.0
    old = store.to_state()
    del old["absorb"], old["refresh_budget"]  # a state written before these options existed
    assert PointStore.from_state(old).absorb is True


@pytest.mark.parametrize("absorb", [True, False])
def test_a_diagonal_store_keeps_the_diagonal_of_the_full_stores_statistics(absorb):
    rng = np.random.default_rng(21)
    d, M = 5, 80
    X = rng.normal(size=(2500, d)) @ rng.normal(size=(d, d)) + 50.0  # correlated features
    w = rng.uniform(0.5, 2.0, size=len(X))
    full = PointStore(d, M, absorb=absorb)
    diag = PointStore(d, M, absorb=absorb, scatter="diagonal")
    for start in range(0, len(X), 64):
        full.add(X[start:start + 64], sample_weight=w[start:start + 64])
        diag.add(X[start:start + 64], sample_weight=w[start:start + 64])
    # the pair choice never looks at the scatters: the same points, merged the same way
    np.testing.assert_array_equal(diag.weights_, full.weights_)
    np.testing.assert_allclose(diag.means_, full.means_, rtol=1e-12)
    assert diag.scatters_.shape == (M, d)
    np.testing.assert_allclose(diag.scatters_, np.diagonal(full.scatters_, axis1=1, axis2=2), rtol=1e-9)
    cov = np.cov(X.T, aweights=w, bias=True)
    np.testing.assert_allclose(np.diag(diag.total_covariance()), np.diag(cov), rtol=1e-9)
    # off the diagonal only the between-point part remains, most of the correlation
    off = ~np.eye(d, dtype=bool)
    got = diag.total_covariance()[off]
    assert np.abs(got - cov[off]).max() < 0.2 * np.abs(cov[off]).max()
    # full (n, d, d) scatters given to a diagonal store keep their diagonals
    S = np.stack([np.diag([1.0, 2, 3, 4, 5])] * 2) + 0.5
    one = PointStore(d, 4, scatter="diagonal").add(np.zeros((2, d)), point_scatter=S)
    np.testing.assert_allclose(one.scatters_, [[1.5, 2.5, 3.5, 4.5, 5.5]] * 2)
    st = diag.to_state()
    assert st["scatter"] == "diagonal"
    assert _state_equal(PointStore.from_state(st).to_state(), st)
    with pytest.raises(ValueError, match="negative"):
        PointStore(d, 4, scatter="diagonal").add(np.zeros((1, d)), point_scatter=-np.ones((1, d)))
    with pytest.raises(ValueError, match="scatter must be one of"):
        PointStore(d, 4, scatter="sparse")


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_store_continues_like_the_original(how):
    """A deep copy (or a pickle round-trip) of a store is a store of its own: fed the same
    points, it ends where the original ends, bit for bit, and leaves the original alone."""
    import copy
    import pickle

    rng = np.random.default_rng(8)
    a = PointStore(3, 40, resolution=0.1)
    b = PointStore(3, 40, resolution=0.1)
    for _ in range(6):  # past the cap: merge rounds move points
        X = rng.normal(size=(70, 3))
        a.add(X)
        b.add(X)
    c = copy.deepcopy(a) if how == "deepcopy" else pickle.loads(pickle.dumps(a))
    for _ in range(6):
        X, w = rng.normal(size=(70, 3)), rng.uniform(0.5, 2.0, 70)
        c.add(X, w)
        b.add(X, w)
    for k, v in b.to_state().items():
        v2 = c.to_state()[k]
        assert np.array_equal(v2, v) if isinstance(v, np.ndarray) else v2 == v, k
    assert a.n_merges < b.n_merges  # the original did not move with its copy
