"""PCD: description lengths, CHOP, MERGE, the estimator API and bad input."""
import numpy as np
import pytest
from scipy import integrate, stats

from classmap.core import PCD
from classmap.core.datasets import make_blobs, make_yinyang
from classmap.core.dl import (MOMENT_CODE_MIN_VAR, exact_point_codes, gaussian_data_dl, log2_bin_probability,
                              moment_code_bits)
from classmap.services.pcd_demo import adjusted_rand


def test_bin_probability_matches_numerical_integration():
    for sigma in (0.3, 1.0, 7.5):
        for y in (0.0, 0.4, 2.0, -3.3, 9.0):
            p, _ = integrate.quad(lambda t: stats.norm.pdf(t, scale=sigma), y - 0.5, y + 0.5,
                                  epsabs=1e-300, epsrel=1e-12)
            assert log2_bin_probability(np.array(y), np.array(sigma)) == pytest.approx(np.log2(p), rel=1e-9)


def test_bin_probability_is_finite_far_in_the_tails():
    v = log2_bin_probability(np.array([60.0, -80.0]), np.array([1.0, 1.0]))
    assert np.all(np.isfinite(v)) and np.all(v < -2000)


def test_small_epsilon_closed_form_agrees_with_exact_code():
    rng = np.random.default_rng(0)
    lam = np.array([400.0, 90.0, 25.0])  # std 20, 9.5, 5 bins: small-ε regime
    Y = rng.normal(size=(20000, 3)) * np.sqrt(lam)
    cov = np.cov(Y.T, bias=True)
    lam, V = np.linalg.eigh(cov)
    exact = exact_point_codes((Y - Y.mean(0)) @ V, lam).sum()
    closed = gaussian_data_dl(len(Y), lam)
    assert exact == pytest.approx(closed, rel=2e-3)


@pytest.mark.parametrize("sigma", [8.0, 20.0, 300.0])
def test_moment_code_equals_the_exact_code_of_wide_pieces(sigma):
    """The prune codes large nodes from their moments: that must be the exact
    per-point code (not the small-eps closed form, which is off by the bin term)."""
    rng = np.random.default_rng(int(sigma))
    lam = (sigma * np.exp(rng.uniform(0.0, 1.0, 4))) ** 2
    assert lam.min() >= MOMENT_CODE_MIN_VAR
    Y = rng.normal(size=(4000, 4)) * np.sqrt(lam) * rng.uniform(0.7, 1.3, 4)  # not exactly lam
    Y -= Y.mean(axis=0)
    w = rng.uniform(0.5, 2.0, len(Y))
    exact = exact_point_codes(Y, lam, None, w).sum()
    moments = moment_code_bits(w.sum(), (w[:, None] * Y * Y).sum(axis=0), lam)
    assert abs(moments - exact) <= 1e-6 * len(Y) * 4  # bits: below 1e-6 per point and axis
    closed_form = float(gaussian_data_dl(w.sum(), lam))
    assert abs(closed_form - exact) > abs(moments - exact)


def test_one_gaussian_is_not_chopped():
    rng = np.random.default_rng(1)
    X = rng.multivariate_normal([0, 0], [[4, 1.5], [1.5, 1]], size=2000)
    m = PCD().fit(X)
    assert m.n_pieces_ == 1 and m.n_clusters_ == 1
    assert m.description_length_ == pytest.approx(m.null_description_length_)


def test_two_separated_gaussians_are_chopped_apart():
    X, y = make_blobs(1200, centers=[[0, 0], [9, 3]], cluster_std=1.0, random_state=2)
    m = PCD().fit(X)
    assert m.n_clusters_ == 2
    assert adjusted_rand(y, m.labels_) > 0.99
    assert m.description_length_ < m.null_description_length_


def test_severed_fragments_are_merged_back():
    """Two halves of one Gaussian, cut through its middle, become one piece again."""
    rng = np.random.default_rng(3)
    X = rng.normal(size=(3000, 2)) * [3.0, 1.0]
    m = PCD()
    m.fit(X)  # sets epsilon_, center_ and the other fitted scales
    Z = (X - m.center_) / m.epsilon_
    w = np.ones(len(X))
    halves = (X[:, 0] > 0.3).astype(np.int64)
    pieces = m._fit_pieces(Z, w, None, float(len(X)), halves)
    nb, _ = m._knn(Z, w)
    piece_of, merged = m._repair(Z, w, None, float(len(X)), halves, pieces, nb, [])
    assert len(merged) == 1 and set(piece_of) == {0}


def test_yinyang_is_separated():
    """The source paper's example: two interlocking C shapes (mean over seeds)."""
    scores = [adjusted_rand(y, PCD().fit(X).labels_)
              for X, y in (make_yinyang(1500, random_state=s) for s in range(5))]
    assert np.mean(scores) >= 0.95
    assert min(scores) >= 0.9


def test_yinyang_seeds_that_used_to_over_split():
    """Seed 9 gave 10 collections (ARI 0.27): a piece held a few points across the
    empty S band and bridged the two halves. Over seeds 5-9 the mean stays above
    0.9 (seed 7 still sheds two small collections: ARI 0.76)."""
    X, y = make_yinyang(1500, random_state=9)
    m = PCD().fit(X)
    assert m.n_clusters_ == 2
    assert adjusted_rand(y, m.labels_) > 0.9
    scores = [adjusted_rand(y, PCD().fit(X).labels_)
              for X, y in (make_yinyang(1500, random_state=s) for s in range(5, 10))]
    assert np.mean(scores) >= 0.9


def test_stray_part_of_a_piece_across_a_gap_joins_the_piece_beside_it():
    rng = np.random.default_rng(8)
    A = rng.normal(size=(300, 2))
    B = rng.normal(size=(300, 2)) + [12.0, 0.0]
    X = np.vstack([A, B])
    m = PCD().fit(X)
    Z = (X - m.center_) / m.epsilon_
    w = np.ones(len(X))
    N = float(len(X))
    piece_of = np.r_[np.zeros(300), np.ones(300)].astype(np.int64)
    stray = np.argsort(B[:, 0])[:6] + 300  # B's six points nearest A, handed to A's piece
    piece_of[stray] = 0
    pieces = m._fit_pieces(Z, w, None, N, piece_of)
    nb, _ = m._knn(Z, w)
    history = []
    fixed, fixed_pieces = m._connect(Z, w, None, N, piece_of, pieces, nb, history)
    assert np.array_equal(fixed, np.r_[np.zeros(300), np.ones(300)].astype(np.int64))
    assert [p.weight for p in fixed_pieces] == [300.0, 300.0]
    assert history[-1].kind == "connect" and history[-1].detail["moved"] == 6
    # a piece that is already one connected region is left alone
    again, _ = m._connect(Z, w, None, N, fixed, fixed_pieces, nb, [])
    assert np.array_equal(again, fixed)


def test_dense_cores_outlast_the_sparse_fringe_that_links_them():
    """Levels are densities (HDBSCAN's lambda): two dense pieces joined through two sparse
    fringe pieces, every link at the fringe's density, are two collections, because each
    core's points live on far above the links; the same chain with every piece as sparse
    as the fringe is one collection (the core levels are what splits it)."""
    from classmap.core.pcd import select_collections

    weights = np.array([300.0, 30.0, 30.0, 300.0])
    strength = {(0, 1): 0.3, (1, 2): 0.3, (2, 3): 0.3}

    def levels(core_level):
        return [(np.full(int(n), lv), np.ones(int(n))) for n, lv in zip(weights, (core_level, 0.35, 0.35, core_level))]

    two = select_collections(4, strength, weights, 50.0, allow_single_cluster=True, point_levels=levels(1.0))
    assert two[0] != two[3]
    assert len(set(two.tolist())) == 2  # the light fringe pieces join a core, not a collection of their own
    one = select_collections(4, strength, weights, 50.0, allow_single_cluster=True, point_levels=levels(0.35))
    assert len(set(one.tolist())) == 1


def test_compressed_data_decomposes_alike():
    """Pairs of nearest points replaced by one weighted point with its own scatter."""
    X, y = make_blobs(2000, centers=[[0, 0], [10, 0], [5, 8]], cluster_std=1.2, random_state=4)
    order = np.lexsort((X[:, 1], X[:, 0], y))  # pair points within a cluster, in a fixed order
    Xa, Xb = X[order[0::2]], X[order[1::2]]
    means = (Xa + Xb) / 2
    D = (Xa - Xb) / 2
    scatter = 2 * np.einsum("ni,nj->nij", D, D)
    full = PCD().fit(X)
    comp = PCD().fit(means, sample_weight=np.full(len(means), 2.0), point_scatter=scatter)
    assert comp.n_clusters_ == full.n_clusters_ == 3
    assert adjusted_rand(y[order[0::2]], comp.labels_) > 0.98
    # total weight and covariance are exact
    assert comp.total_weight_ == pytest.approx(len(X))


def test_estimator_api_and_determinism():
    X, _ = make_blobs(600, centers=3, random_state=5)
    m = PCD(n_neighbors=12)
    assert m.get_params()["n_neighbors"] == 12
    assert m.set_params(n_reassign=3) is m and m.n_reassign == 3
    with pytest.raises(ValueError, match="invalid parameter"):
        m.set_params(bogus=1)
    labels = m.fit_predict(X)
    again = PCD(n_neighbors=12, n_reassign=3).fit(X).labels_
    assert np.array_equal(labels, again)
    assert (m.predict(X) == labels).mean() > 0.97
    assert m.piece_means_.shape == (m.n_pieces_, 2)
    assert m.piece_covariances_.shape == (m.n_pieces_, 2, 2)
    assert m.piece_weights_.sum() == pytest.approx(600)
    assert m.piece_collection_.shape == (m.n_pieces_,)
    assert m.description_length_ > 0
    kinds = {s.kind for s in m.history_}
    assert {"chop", "collection"} <= kinds
    assert "PCD(" in repr(m)


def test_epsilon_barely_matters_on_blobs():
    X, y = make_blobs(1500, centers=4, cluster_std=1.0, random_state=6)
    base = PCD().fit(X)
    for scale in (0.1, 10.0):
        m = PCD(epsilon=base.epsilon_ * scale).fit(X)
        assert abs(adjusted_rand(y, m.labels_) - adjusted_rand(y, base.labels_)) <= 0.05


@pytest.mark.parametrize("X, kwargs, message", [
    (np.array([[0.0, 1.0], [np.nan, 2.0], [3.0, 4.0]]), {}, "NaN or Inf"),
    (np.array([[0.0, 1.0], [np.inf, 2.0], [3.0, 4.0]]), {}, "NaN or Inf"),
    (np.zeros((0, 2)), {}, "empty"),
    (np.arange(5.0), {}, "2-D"),
    (np.zeros((2, 2, 2)), {}, "2-D"),
    (np.ones((4, 2)), {"sample_weight": -np.ones(4)}, "non-negative"),
    (np.ones((4, 2)), {"sample_weight": np.ones(3)}, "shape"),
    (np.ones((1, 2)), {}, "at least 2"),
    ([["a", "b"], ["c", "d"]], {}, "numeric"),
    (np.ones((4, 2)), {"point_scatter": np.ones((4, 3))}, "point_scatter"),
    (np.ones((4, 2)), {"point_scatter": -np.ones((4, 2))}, "negative"),
])
def test_bad_input_raises_clear_error(X, kwargs, message):
    with pytest.raises(ValueError, match=message):
        PCD().fit(X, **kwargs)


def test_bad_parameters_and_unfitted_use_raise():
    X = np.random.default_rng(0).normal(size=(50, 2))
    with pytest.raises(ValueError, match="epsilon"):
        PCD(epsilon=-1.0).fit(X)
    with pytest.raises(ValueError, match="epsilon"):
        PCD(epsilon=[1.0, 2.0, 3.0]).fit(X)
    with pytest.raises(ValueError, match="family"):
        PCD(families=("cubic",)).fit(X)
    with pytest.raises(ValueError, match="n_jobs"):
        PCD(n_jobs=0).fit(X)
    # every thread count gives the same decomposition (the k-NN graph is exact)
    assert np.array_equal(PCD(n_jobs=2).fit(X).labels_, PCD().fit(X).labels_)
    with pytest.raises(ValueError, match="not fitted"):
        PCD().predict(X)
    m = PCD().fit(X)
    with pytest.raises(ValueError, match="features"):
        m.predict(np.ones((3, 5)))


def test_warp_cut_scans_give_the_same_decomposition():
    """PCD with its cut scans in warp kernels (warp's CPU device) decomposes as numpy does."""
    pytest.importorskip("warp")
    X, _ = make_yinyang(800, random_state=1)
    ref = PCD().fit(X)
    warp_fit = PCD(device="warp-cpu").fit(X)
    assert np.array_equal(ref.labels_, warp_fit.labels_)
    assert warp_fit.description_length_ == pytest.approx(ref.description_length_, rel=1e-9)
    with pytest.raises(ValueError, match="device"):
        PCD(device="tpu").fit(X)


def test_codes_of_several_pieces_at_once_match_one_by_one():
    """Soft splits code the points under many leaves in grouped passes (memory-bounded):
    every grouping gives the per-piece codes."""
    from classmap.core.pcd import Piece, weighted_stats
    rng = np.random.default_rng(3)
    Z = rng.normal(size=(3000, 5)) * 20 + 500
    w = rng.uniform(0.5, 2.0, len(Z))
    S = rng.uniform(0.0, 1.0, (len(Z), 5))
    basis = np.linalg.qr(rng.normal(size=(5, 5)))[0]
    parts = []
    for family in ("full", "diag", "spherical", "full"):
        idx = rng.choice(len(Z), 600, replace=False)
        W, mean, cov = weighted_stats(Z[idx], w[idx], S[idx])
        parts.append(Piece(W, mean, cov, family, basis))
    one_by_one = np.stack([PCD._codes(Z, w, S, p, 3000.0) for p in parts], axis=1)
    for max_temp in (1, 2 * 3000 * 5, 1 << 22):
        grouped = PCD._codes_of_parts(Z, w, S, parts, 3000.0, max_temp=max_temp)
        assert np.allclose(grouped, one_by_one, rtol=1e-12, atol=0.0)


def test_default_epsilon_in_threads_is_the_serial_one(monkeypatch):
    """Columns sorted in threads (large inputs) give the one-column-at-a-time resolution bit for
    bit: quantised, continuous, constant and two-valued columns."""
    import classmap.core.pcd as pcd_module

    rng = np.random.default_rng(5)
    X = rng.normal(size=(3000, 6))
    X[:, 1] = np.round(X[:, 1], 2)
    X[:, 2] = 7.0
    X[:, 3] = rng.integers(0, 2, 3000) * 0.5
    X[:, 5] = np.round(X[:, 5] * 100) / 3
    monkeypatch.setattr(pcd_module, "EPSILON_THREAD_ROWS", 10**12)
    serial = pcd_module.default_epsilon(X)
    monkeypatch.setattr(pcd_module, "EPSILON_THREAD_ROWS", 0)
    monkeypatch.setattr(pcd_module.os, "cpu_count", lambda: 4)
    threaded = pcd_module.default_epsilon(X)
    assert threaded.tobytes() == serial.tobytes()
    assert serial[2] == 1.0 and serial[3] == 0.5 and serial[1] == pytest.approx(0.01)


@pytest.mark.parametrize("K", [1, 7, 32767, 40000])
def test_rows_by_label_gives_each_labels_rows_in_order(K):
    """The one sort behind the piece statistics (16-bit radix keys where labels fit): label p's rows
    are np.flatnonzero(labels == p), empty labels included."""
    from classmap.core.pcd import _rows_by_label

    labels = np.random.default_rng(K).integers(0, K, 30000)
    labels[labels == K // 2] = 0  # an empty label in the middle (for K > 1)
    order, bounds = _rows_by_label(labels, K)
    assert len(bounds) == K + 1 and bounds[-1] == len(labels)
    for p in {0, K // 2, K - 1}:
        np.testing.assert_array_equal(order[bounds[p]:bounds[p + 1]], np.flatnonzero(labels == p))
    np.testing.assert_array_equal(order, np.argsort(labels, kind="stable"))


@pytest.mark.parametrize("d", [1, 3, 16])
def test_best_families_of_a_stack_are_best_family_of_each(d):
    """A CHOP level's children get their covariance families in one stacked call: the family
    best_family picks for each, with spherical, axis-aligned and rotated pieces among them."""
    from classmap.core.pcd import best_families, best_family

    rng = np.random.default_rng(d)
    m, families = 200, ("full", "diag", "spherical")
    A = rng.normal(size=(m, d, d))
    covs = A @ A.transpose(0, 2, 1) / d + np.eye(d) * rng.uniform(1e-6, 1, (m, 1, 1))
    covs[::7] = np.eye(d) * rng.uniform(0.1, 2)
    covs[1::9] = np.stack([np.diag(rng.uniform(0.1, 3, d)) for _ in range(len(covs[1::9]))])
    weights = rng.uniform(1, 5000, m)
    bases = np.linalg.qr(rng.normal(size=(m, d, d)))[0]
    bases[::5] = np.eye(d)
    got = best_families(weights, covs, 1e5, families, bases)
    assert got == [best_family(weights[i], covs[i], 1e5, families, bases[i])[1] for i in range(m)]
    if d > 1:
        assert set(got) == set(families)  # every family chosen somewhere: the comparison means something
    assert best_families(np.zeros(0), np.zeros((0, d, d)), 1e5, families, np.zeros((0, d, d))) == []
    # no bases: the diagonal family on the coordinate axes, as best_family with basis None
    assert best_families(weights, covs, 1e5, families, None) == [
        best_family(weights[i], covs[i], 1e5, families, None)[1] for i in range(m)]


def test_code_params_of_a_list_are_each_pieces_own():
    """The stacked eigendecomposition gives each piece's code_params() bit for bit, every family."""
    from classmap.core.pcd import Piece, code_params_of

    rng = np.random.default_rng(8)
    pieces = []
    for i in range(30):
        A = rng.normal(size=(5, 5))
        basis = np.linalg.qr(A)[0] if i % 2 else None
        pieces.append(Piece(1.0 + i, rng.normal(size=5), A @ A.T + 1e-3 * np.eye(5), ("full", "diag", "spherical")[i % 3],
                            basis))
    for (V, lam), piece in zip(code_params_of(pieces), pieces):
        V_ref, lam_ref = piece.code_params()
        assert V.tobytes() == V_ref.tobytes() and lam.tobytes() == lam_ref.tobytes()
    assert code_params_of([]) == []


def test_piece_members_and_adjacent_pairs_match_their_direct_definitions():
    # the one-sort members (as _link takes them) and the int64-keyed pair count against the definitions
    # they replace
    from classmap.core.pcd import _rows_by_label
    rng = np.random.default_rng(4)
    piece_of = rng.integers(0, 7, 500)
    piece_of[piece_of == 3] = 2  # a piece with no rows
    by_piece, bounds = _rows_by_label(piece_of, 7)
    for p in range(7):
        np.testing.assert_array_equal(by_piece[bounds[p]:bounds[p + 1]], np.flatnonzero(piece_of == p))
    neighbors = rng.integers(0, 500, (500, 6))
    pairs, counts = PCD()._adjacent_pairs(piece_of, neighbors)
    a, b = np.repeat(piece_of, 6), piece_of[neighbors.ravel()]
    m = a != b
    want, want_counts = np.unique(np.stack([np.minimum(a[m], b[m]), np.maximum(a[m], b[m])], axis=1), axis=0,
                                  return_counts=True)
    np.testing.assert_array_equal(pairs, want)
    np.testing.assert_array_equal(counts, want_counts)
    none, none_counts = PCD()._adjacent_pairs(np.zeros(500, dtype=np.int64), neighbors)
    assert none.shape == (0, 2) and none_counts.shape == (0,)
