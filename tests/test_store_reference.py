"""PointStore against a direct implementation of its rules, and its internal invariants.

The store's fast paths (absorption's scaled columns, one broadcast division for
rows of equal weight, the column minima's first rows, partial sorts, slices for
new points, reused buffers) must not change what it stores. Checked here:

- with exact links (``refresh_budget=inf``, no absorption) the store equals a
  brute-force float64 implementation of the same greedy rule (each round merges
  the cheapest disjoint reciprocal nearest-neighbour pairs, as many as the cap
  needs) on small random streams, one point at a time and in batches;
- in the default mode, after every add: each link is a true pair cost, an
  exact (non-stale) link is its point's cheapest pair, a stale point's lower
  bound is below its cheapest pair, and the float32 mirror (and absorption's
  scaled columns) equals one rebuilt from the statistics;
- absorbed points land in their cheapest stored partner, and the grown points
  hold exactly the statistics of what was summed into them (several points per
  partner, weights and own scatters, full and diagonal scatters, d above and
  below the sparse group-sum threshold).
"""
import numpy as np
import pytest

from classmap.core.store import PointStore


# ---------------------------------------------------------------- reference
def _chan(a, b, diagonal):
    """Merge two (w, mean, scatter) triples (Chan's pairwise update)."""
    wa, ma, Sa = a
    wb, mb, Sb = b
    w = wa + wb
    diff = mb - ma
    outer = diff * diff if diagonal else np.outer(diff, diff)
    return w, ma + diff * (wb / w), Sa + Sb + (wa * wb / w) * outer


def _ward_costs(points, eps):
    W = np.array([p[0] for p in points])
    MU = np.array([p[1] for p in points]) / eps
    D2 = ((MU[:, None, :] - MU[None, :, :]) ** 2).sum(-1)
    C = D2 / (1.0 / W[:, None] + 1.0 / W[None, :])
    np.fill_diagonal(C, np.inf)
    return C


def reference_store(X, M, batch, weights=None, eps=1.0, diagonal=False):
    """Greedy Ward rounds, brute force in float64: after each batch, while over the
    cap, merge the cheapest disjoint reciprocal pairs (at most the excess)."""
    d = X.shape[1]
    weights = np.ones(len(X)) if weights is None else weights
    points = []
    for start in range(0, len(X), batch):
        for x, w in zip(X[start:start + batch], weights[start:start + batch]):
            points.append((float(w), x.astype(float), np.zeros(d) if diagonal else np.zeros((d, d))))
        while len(points) > M:
            need = len(points) - M
            C = _ward_costs(points, eps)
            nn = C.argmin(axis=1)
            pairs = [(C[i, nn[i]], i, int(nn[i])) for i in range(len(points)) if nn[nn[i]] == i and i < nn[i]]
            pairs.sort()
            chosen = pairs[:need]
            gone = set()
            for _, i, j in chosen:
                points[i] = _chan(points[i], points[j], diagonal)
                gone.add(j)
            points = [p for k, p in enumerate(points) if k not in gone]
    return points


def _sorted_stats(w, mu, S):
    order = np.lexsort(mu.T[::-1])
    return w[order], mu[order], S[order]


def _assert_same_points(store, points):
    w = np.array([p[0] for p in points])
    mu = np.array([p[1] for p in points])
    S = np.array([p[2] for p in points])
    assert store.n_points == len(points)
    sw, smu, sS = _sorted_stats(store.weights_.copy(), store.means_.copy(), store.scatters_.copy())
    rw, rmu, rS = _sorted_stats(w, mu, S)
    np.testing.assert_array_equal(sw, rw)
    np.testing.assert_allclose(smu, rmu, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sS, rS, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("d,seed", [(2, 0), (3, 1), (5, 2), (9, 3)])
def test_one_point_at_a_time_equals_brute_force_greedy_ward(d, seed):
    # one point over the cap per add: each round merges the globally cheapest pair
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(140, d)) * rng.uniform(0.5, 3.0, size=d)
    M = 30
    store = PointStore(d, M, chunk_size=64, refresh_budget=np.inf, absorb=False)
    for x in X:
        store.add(x[None])
    _assert_same_points(store, reference_store(X, M, 1))


def test_one_at_a_time_with_weights_resolution_and_diagonal_scatters():
    rng = np.random.default_rng(7)
    d = 4
    X = rng.normal(size=(120, d))
    w = rng.integers(1, 6, size=len(X)).astype(float)
    eps = np.array([0.5, 1.0, 2.0, 0.25])
    store = PointStore(d, 25, resolution=eps, refresh_budget=np.inf, absorb=False, scatter="diagonal")
    for x, wx in zip(X, w):
        store.add(x[None], sample_weight=[wx])
    _assert_same_points(store, reference_store(X, 25, 1, weights=w, eps=eps, diagonal=True))


def _true_reciprocal_pairs(store):
    st = store.to_state()
    C = _ward_costs([(w, mu, None) for w, mu in zip(st["weights"], st["means"])], store.resolution)
    nn = C.argmin(axis=1)
    return sorted((C[i, nn[i]], i, int(nn[i])) for i in range(len(nn)) if nn[nn[i]] == i and i < nn[i])


@pytest.mark.parametrize("d,batch,seed,M,n", [(2, 7, 1, 30, 160), (3, 16, 2, 30, 160), (5, 40, 4, 30, 160),
                                              (9, 25, 5, 30, 160), (3, 64, 6, 200, 900)])
def test_batched_exact_rounds_merge_the_cheapest_reciprocal_pairs(d, batch, seed, M, n):
    # A round merges a prefix of the true reciprocal pairs sorted by cost: at least the
    # cheapest one, at most the excess over the cap (fewer when the others are not
    # yet proven reciprocal; the next round continues from the merged state).
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)) * rng.uniform(0.5, 3.0, size=d)
    store = PointStore(d, M, chunk_size=64, refresh_budget=np.inf, absorb=False)
    choose = store._choose_pairs
    rounds = []

    def checked_choice():
        chosen = choose()
        true_pairs = _true_reciprocal_pairs(store)
        need = store.n_points - M
        assert 1 <= len(chosen) <= need
        got = sorted((int(min(i, j)), int(max(i, j))) for i, j in zip(chosen, store._nn[chosen]))
        want = sorted((i, j) for _, i, j in true_pairs[:len(chosen)])
        assert got == want
        rounds.append(len(chosen))
        return chosen

    store._choose_pairs = checked_choice
    for start in range(0, len(X), batch):
        store.add(X[start:start + batch])
    assert store.n_points == M and len(rounds) >= (len(X) - M) // batch
    w = store.weights_
    assert w.sum() == len(X)
    np.testing.assert_allclose(store.total_mean(), X.mean(axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(store.total_scatter(), (X - X.mean(0)).T @ (X - X.mean(0)), rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------- invariants
def _check_links_and_mirror(store):
    m = store.n_points
    st = store.to_state()
    C = _ward_costs([(w, mu, None) for w, mu in zip(st["weights"], st["means"])], store.resolution)
    nn, nn_cost, lb, stale = st["nn"], st["nn_cost"].astype(float), st["lb"].astype(float), st["stale"]
    # float32 selection: |x|^2 + |y|^2 - 2 x.y about the centred origin loses ~1e-7 of
    # |x|^2 + |y|^2 (eps units), divided by 1/w_i + 1/w_j like the cost itself
    pos = (st["means"] - store._origin) / store.resolution
    sq = (pos ** 2).sum(axis=1)
    inv = 1.0 / st["weights"]
    tol = 1e-5 * C + 1e-6 * (sq[:, None] + sq[None, :] + 1.0) / (inv[:, None] + inv[None, :])
    cheapest_at = C.argmin(axis=1)
    cheapest = C[np.arange(m), cheapest_at]
    slack = tol[np.arange(m), cheapest_at]
    assert np.all(nn != np.arange(m))
    finite = np.isfinite(nn_cost)
    # every finite link is the true cost of that pair
    link_true = C[np.arange(m), nn]
    assert np.all(np.abs(nn_cost - link_true)[finite] <= tol[np.arange(m), nn][finite])
    # an exact link is its point's cheapest pair; a lower bound never exceeds it
    assert np.all(nn_cost[~stale] <= (cheapest + slack)[~stale])
    assert np.all(lb <= cheapest + slack)
    # the float32 mirror is what the statistics give (bit for bit)
    fresh = PointStore.from_state(st)
    np.testing.assert_array_equal(store._aug_row[:m], fresh._aug_row[:m])
    np.testing.assert_array_equal(store._aug_colT[:, :m], fresh._aug_colT[:, :m])
    np.testing.assert_array_equal(store._inv_row[:m], fresh._inv_row[:m])
    np.testing.assert_array_equal(store._inv_colT[:, :m], fresh._inv_colT[:, :m])
    if store._scol_inv is not None:  # absorption's scaled columns follow every change
        scale_cols = (1.0 / (store._scol_inv + 1.0 / st["weights"])).astype(np.float32)
        np.testing.assert_array_equal(store._scol[:, :m], store._aug_colT[:, :m] * scale_cols)


@pytest.mark.parametrize("d,M,chunk,batch,scatter", [
    (2, 60, 64, 64, "full"),      # PCD's stream shape, small d
    (9, 80, 64, 16, "full"),
    (20, 120, 256, 200, "diagonal"),  # the context map's shape: many rows, many improving columns
    (18, 100, 128, 128, "full"),
])
def test_links_and_mirror_stay_consistent_in_the_default_mode(d, M, chunk, batch, scatter):
    rng = np.random.default_rng(d + M)
    centres = rng.normal(size=(6, d)) * 4
    store = PointStore(d, M, chunk_size=chunk, scatter=scatter)
    for step in range(12):
        X = centres[rng.integers(0, 6, batch)] + rng.normal(size=(batch, d))
        if step % 3 == 2:  # exact repeats of stored points (the absorption fast path)
            X[: batch // 2] = store.means_[rng.integers(0, store.n_points, batch // 2)]
        w = None if step % 4 != 3 else rng.uniform(0.5, 3.0, size=batch)
        store.add(X, sample_weight=w)
        assert store.n_points <= M
        _check_links_and_mirror(store)


# ---------------------------------------------------------------- absorption
@pytest.mark.parametrize("d,scatter,weighted", [(3, "full", False), (3, "diagonal", True), (20, "full", True),
                                                (20, "diagonal", False)])
def test_absorbed_points_go_to_their_cheapest_partner_with_exact_statistics(d, scatter, weighted):
    rng = np.random.default_rng(11 + d)
    M = 40
    centres = rng.normal(size=(M, d)) * 50.0  # far apart: the cheapest partner is unambiguous
    store = PointStore(d, M, chunk_size=64, scatter=scatter)
    store.add(centres)
    store.add(centres + 0.5 * rng.normal(size=centres.shape))  # full, each centre seen twice
    assert store.n_points == M
    before = store.to_state()
    # a chunk of points near a few stored points, several per partner
    targets = rng.integers(0, M, size=48)
    X = before["means"][targets] + 0.01 * rng.normal(size=(48, d))
    w = rng.uniform(0.5, 2.0, size=48) if weighted else np.ones(48)
    if scatter == "full":
        A = 0.01 * rng.normal(size=(48, d, d))
        own = A @ A.transpose(0, 2, 1)
    else:
        own = 0.01 * rng.uniform(size=(48, d))
    store.add(X, sample_weight=w if weighted else None, point_scatter=own)
    after = store.to_state()
    # nothing needed a merge round: every point was absorbed, the stored order is kept
    assert store.n_points == M
    np.testing.assert_array_equal(after["means"].shape, before["means"].shape)
    C = _ward_costs([(wk, mk, None) for wk, mk in zip(before["weights"], before["means"])], 1.0)
    partner = ((before["means"][None, :, :] - X[:, None, :]) ** 2).sum(-1)
    partner = (partner / (1.0 / w[:, None] + 1.0 / before["weights"][None, :])).argmin(axis=1)
    assert np.all(partner == targets)
    assert C.min() > 1.0  # the stored pairs cost far more than every absorption (~1e-3)
    diagonal = scatter == "diagonal"
    for k in range(M):
        group = np.flatnonzero(partner == k)
        expected = (before["weights"][k], before["means"][k], before["scatters"][k])
        for p in group:
            expected = _chan(expected, (w[p], X[p], own[p]), diagonal)
        if len(group):
            assert after["ids"][k] != before["ids"][k]  # a grown point is a new point
        else:
            assert after["ids"][k] == before["ids"][k]
        assert after["weights"][k] == pytest.approx(expected[0], rel=1e-14)
        np.testing.assert_allclose(after["means"][k], expected[1], rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(after["scatters"][k], expected[2], rtol=1e-10, atol=1e-10)
    _check_links_and_mirror(store)


def test_partial_sort_of_candidates_is_the_stable_sort():
    # the merge rounds take the k cheapest candidates (ties by position) through a
    # partition above 512 candidates: the same indices, in the same order
    from classmap.core.store import _smallest_stable

    rng = np.random.default_rng(3)
    for n, k in ((600, 1), (600, 40), (1000, 999), (2048, 300), (513, 512), (100, 10)):
        values = rng.integers(0, 50, size=n).astype(np.float32)  # many ties
        values[rng.integers(0, n, 5)] = np.inf
        np.testing.assert_array_equal(_smallest_stable(values, k), np.argsort(values, kind="stable")[:k])
        values = rng.random(n).astype(np.float32)
        np.testing.assert_array_equal(_smallest_stable(values, k), np.argsort(values, kind="stable")[:k])


def test_a_large_store_keeps_its_links_consistent():
    # above 512 reciprocal candidates (the partial sort) and with chunks of 256 rows
    # whose improving columns take the first-minimum path
    rng = np.random.default_rng(5)
    d, M = 3, 1800
    store = PointStore(d, M, chunk_size=256)
    store.add(rng.normal(size=(M, d)))
    for _ in range(3):
        store.add(rng.normal(size=(256, d)))
        assert store.n_points == M
    _check_links_and_mirror(store)
