"""Streaming PCD: partial_fit under a memory cap."""
import numpy as np
import pytest

from classmap.core import PCD
from classmap.core.pcd import Piece, weighted_stats
from classmap.core.datasets import make_yinyang
from classmap.services.pcd_demo import adjusted_rand


def stream(model, X, batch, read_every_batch=False):
    for start in range(0, len(X), batch):
        model.partial_fit(X[start:start + batch])
        assert model.n_stored_points_ <= model.max_points
        # hasattr reads labels_, which brings the decomposition up to date
        if read_every_batch and hasattr(model, "labels_"):
            assert len(model.labels_) == model.n_stored_points_
    return model


def test_store_never_exceeds_cap_and_keeps_total_weight():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(1500, 3))
    m = stream(PCD(max_points=200), X, 1)
    assert m.n_stored_points_ == 200
    assert m.piece_weights_.sum() == pytest.approx(1500)
    np.testing.assert_allclose((m.piece_weights_ @ m.piece_means_) / 1500, X.mean(axis=0), atol=1e-9)


def test_one_gaussian_stays_one_collection():
    X = np.random.default_rng(1).normal(size=(3000, 2)) * [2.0, 0.5]
    m = stream(PCD(max_points=400), X, 64)
    assert m.n_clusters_ == 1


def test_two_gaussians_arriving_one_after_the_other_become_two():
    rng = np.random.default_rng(2)
    m = PCD(max_points=400)
    stream(m, rng.normal(size=(2000, 2)), 64)
    assert m.n_clusters_ == 1
    # a lookup now keeps the pieces' code parameters: later pieces must replace them
    assert m.predict(np.array([[0.0, 0.0], [8.0, 0.0]])).tolist() == [0, 0]
    stream(m, rng.normal(size=(2000, 2)) + [8.0, 0.0], 64)
    assert m.n_clusters_ == 2
    assert m.predict(np.array([[0.0, 0.0], [8.0, 0.0]])).tolist() in ([0, 1], [1, 0])


def test_stream_of_yinyang_matches_batch():
    X, y = make_yinyang(3000, random_state=0)
    for read_every_batch in (False, True):
        scores, refits = [], []
        for seed in range(3):
            order = np.random.default_rng(seed).permutation(len(X))
            m = stream(PCD(max_points=750), X[order], 64, read_every_batch)
            scores.append(adjusted_rand(y, m.predict(X)))
            refits.append(m.n_refits_)
        # a floor against regressions (bench/stream.py measures it against batch PCD)
        assert np.mean(scores) >= 0.8 and max(scores) >= 0.95, (read_every_batch, scores)
        if read_every_batch:
            assert max(refits) < 3000 // 64  # re-decomposes only when collections grew
        else:
            assert refits == [1, 1, 1]  # one read: one decomposition of the store


def test_small_cluster_beside_a_big_one_keeps_its_own_collection():
    # At max_points = n/10 a stored point stands for ~10 raw points, so its 10 nearest
    # stored points reach ~100 raw points away; the light piece of the 40-point blob
    # was handed across the gap to the big blob beside it (2 collections, as
    # sipu/aggregation's small clusters were). Its candidates now lie within k units
    # of weight, as a batch fit's k neighbours do.
    for seed in range(3):
        rng = np.random.default_rng(seed)
        X = np.concatenate([rng.normal(size=(300, 2)), rng.normal(size=(300, 2)) + [0.0, 12.0],
                            rng.normal(size=(40, 2)) * 0.6 + [6.0, 0.0]])
        y = np.repeat([0, 1, 2], [300, 300, 40])
        order = rng.permutation(len(X))
        m = stream(PCD(max_points=len(X) // 10), X[order], 64)
        labels = m.predict(X)
        assert m.n_clusters_ == 3, seed
        assert adjusted_rand(y, labels) > 0.99, seed
        assert adjusted_rand(y, PCD().fit(X).labels_) > 0.99  # as batch PCD


def test_two_interlocked_rings_at_a_tenth_stay_two():
    # fcps/chainlink's shape: at max_points = n/10 a ring is ~10 pieces of a few stored points
    # each, whose links (one or two pairs of stored points per boundary) read as typical
    # boundary points; with the stored points' own levels undiscounted the pieces outlived
    # them and the rings split into arcs (6 seeds: 4 of 6 whole, mean ARI 0.87)
    scores = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        t, u = rng.uniform(0, 2 * np.pi, 500), rng.uniform(0, 2 * np.pi, 500)
        X = np.concatenate([np.c_[np.cos(t), np.sin(t), np.zeros(500)],
                            np.c_[1 + np.cos(u), np.zeros(500), np.sin(u)]])
        X += rng.normal(scale=0.15, size=X.shape)
        y = np.repeat([0, 1], 500)
        m = stream(PCD(max_points=100), X[rng.permutation(1000)], 64)
        scores.append(adjusted_rand(y, m.predict(X)))
    assert np.mean(scores) >= 0.93 and sum(s >= 0.99 for s in scores) >= 5, scores


def _lumps(centres, weights, sd):
    """Stored points on the x axis: weights and scatters (sd in both axes) as a store keeps them."""
    Z = np.array([[c, 0.0] for c in centres])
    w = np.array(weights, dtype=float)
    S = np.array([np.eye(2) * sd * sd * wi for wi in w])
    return Z, w, S


def _two_pieces(Z, w, S, ia, ib):
    return (Piece(*weighted_stats(Z[ia], w[ia], S[ia]), "full"),
            Piece(*weighted_stats(Z[ib], w[ib], S[ib]), "full"))


def test_stream_dip_compares_the_valley_with_the_pieces_peaks():
    # a dense cluster of two stored points, a gap of 25, then a sparse piece of two stored
    # points 24 apart: that piece's mean lies between its points, where the density is as
    # low as in the gap, so the valley over the densities at the means read as no dip at all
    Z, w, S = _lumps([-33.0, -29.0, -4.0, 20.0], [18, 32, 7, 6], 2.0)
    ia, ib = np.array([0, 1]), np.array([2, 3])
    pa, pb = _two_pieces(Z, w, S, ia, ib)
    assert PCD._dip_strength(Z, w, ia, ib, pa, pb, S=S) == pytest.approx(1.0)
    assert PCD._dip_strength(Z, w, ia, ib, pa, pb, S=S, peaks=True) < 0.6
    # a band of evenly spaced stored points cut in two: no dip either way
    Z, w, S = _lumps(np.arange(0.0, 40.0, 4.0), [10] * 10, 1.5)
    ia, ib = np.arange(5), np.arange(5, 10)
    pa, pb = _two_pieces(Z, w, S, ia, ib)
    assert PCD._dip_strength(Z, w, ia, ib, pa, pb, S=S) > 0.95
    assert PCD._dip_strength(Z, w, ia, ib, pa, pb, S=S, peaks=True) > 0.95


def test_fitted_attributes_follow_the_stream():
    rng = np.random.default_rng(5)
    m = PCD(max_points=300)
    m.partial_fit(rng.normal(size=(400, 2)))
    first = m.labels_
    assert len(first) == m.n_stored_points_ == 300
    assert m.piece_weights_.sum() == pytest.approx(400)
    m.partial_fit(rng.normal(size=(400, 2)) + [9.0, 0.0])
    # read after the second batch: the decomposition includes it, nothing stale
    assert m.piece_weights_.sum() == pytest.approx(800)
    assert len(m.labels_) == m.n_stored_points_ == 300
    assert m.n_clusters_ == 2
    assert m.predict(np.array([[0.0, 0.0], [9.0, 0.0]])).tolist() in ([0, 1], [1, 0])


def test_fit_after_partial_fit_starts_over():
    rng = np.random.default_rng(6)
    m = PCD(max_points=100)
    m.partial_fit(rng.normal(size=(500, 2)))
    X = rng.normal(size=(120, 2))
    m.fit(X)
    assert len(m.labels_) == 120 and m.total_weight_ == pytest.approx(120)
    m.partial_fit(rng.normal(size=(30, 2)))  # a new stream, not the old store
    assert m.total_weight_ == pytest.approx(30)  # a read: the buffered 30 enter the store
    assert m.n_stored_points_ == 30


def test_partial_fit_then_bad_fit_keeps_the_stream():
    m = PCD(max_points=100)
    m.partial_fit(np.random.default_rng(7).normal(size=(300, 2)))
    with pytest.raises(ValueError, match="NaN"):
        m.fit(np.array([[np.nan, 1.0], [0.0, 0.0]]))
    assert m.n_stored_points_ == 100 and m.total_weight_ == pytest.approx(300)


def test_dip_sees_lumps_with_their_scatter_as_one_band():
    # Ten lumps of weight 10^4 spaced one unit apart along x, each a uniform unit
    # segment (own variance 1/12): together a continuous band. Read as spikes
    # (the kernel's bandwidth is set by the total weight), the density dips
    # between lumps; read with their scatter, far less.
    centres = np.c_[np.arange(10.0), np.zeros(10)]
    w = np.full(10, 1e4)
    S = np.zeros((10, 2, 2))
    S[:, 0, 0] = 1e4 / 12.0
    S[:, 1, 1] = 1e4 * 0.01
    left, right = np.arange(5), np.arange(5, 10)
    pieces = []
    for idx in (left, right):
        W, mean, cov = weighted_stats(centres[idx], w[idx], S[idx])
        pieces.append(Piece(W, mean, cov))
    spikes = PCD._dip_strength(centres, w, left, right, pieces[0], pieces[1])
    lumps = PCD._dip_strength(centres, w, left, right, pieces[0], pieces[1], S=S)
    assert lumps > 0.75 and spikes < 0.5
    # diagonal scatters (a diagonal store) read the same
    diag = PCD._dip_strength(centres, w, left, right, pieces[0], pieces[1], S=S[:, [0, 1], [0, 1]])
    assert diag == pytest.approx(lumps)


def test_one_point_at_a_time_is_compressed_like_batches_of_64():
    X = np.random.default_rng(8).normal(size=(640, 2)) * [3.0, 1.0]
    ones = stream(PCD(max_points=100), X, 1)
    batches = stream(PCD(max_points=100), X, 64)
    np.testing.assert_array_equal(ones.epsilon_, batches.epsilon_)
    np.testing.assert_array_equal(ones.labels_, batches.labels_)
    np.testing.assert_allclose(ones.piece_means_, batches.piece_means_)
    # a read empties the buffer: the last 10 points count although fewer than 64
    m = stream(PCD(max_points=100), X[:650 - 10 - 6], 1)
    m.partial_fit(X[:10])
    assert m.total_weight_ == pytest.approx(644)


def test_mixed_batch_sizes_and_a_rejected_row_compress_like_batches_of_64():
    # one-row batches wait as rows of a list between array batches; a NaN row among them is refused
    # and loses nothing else
    X = np.random.default_rng(10).normal(size=(700, 3)) * [2.0, 1.0, 0.5]
    m = PCD(max_points=90)
    sizes = [1, 1, 1, 5, 1, 1, 64, 1, 2, 1, 1, 1, 30]
    s, k = 0, 0
    while s < len(X):
        b = sizes[k % len(sizes)]
        m.partial_fit(X[s:s + b])
        s, k = s + b, k + 1
        if k == 20:
            with pytest.raises(ValueError, match="NaN"):
                m.partial_fit(np.array([[0.0, np.nan, 1.0]]))
            with pytest.raises(ValueError, match="features"):
                m.partial_fit(np.zeros((1, 2)))
    ref = stream(PCD(max_points=90), X, 64)
    np.testing.assert_array_equal(m.labels_, ref.labels_)
    np.testing.assert_array_equal(m.piece_means_, ref.piece_means_)
    assert m.total_weight_ == ref.total_weight_ == 700


def test_buffered_points_are_copies():
    # one point at a time through one reused array (a common loop): the points
    # waiting in the buffer must keep their values
    X = np.random.default_rng(9).normal(size=(100, 2))
    m = PCD(max_points=50)
    row = np.empty((1, 2))
    for x in X:
        row[0] = x
        m.partial_fit(row)
    assert m.total_weight_ == pytest.approx(100)
    np.testing.assert_allclose(m.piece_weights_ @ m.piece_means_ / 100, X.mean(axis=0), atol=1e-12)


def test_partial_fit_bad_input_raises_and_keeps_state():
    m = PCD(max_points=100)
    m.partial_fit(np.random.default_rng(4).normal(size=(300, 2)))
    before = m.n_stored_points_
    assert before == 100
    with pytest.raises(ValueError, match="features"):
        m.partial_fit(np.ones((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        m.partial_fit(np.array([[np.nan, 1.0]]))
    assert m.n_stored_points_ == before
    assert m.total_weight_ == pytest.approx(300)
    # the same while points wait in the buffer
    m.partial_fit(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="features"):
        m.partial_fit(np.ones((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        m.partial_fit(np.array([[1.0, np.inf]]))
    with pytest.raises(ValueError, match="empty"):
        m.partial_fit(np.zeros((0, 2)))
    assert m.total_weight_ == pytest.approx(305)
    with pytest.raises(ValueError, match="max_points"):
        PCD().partial_fit(np.ones((3, 2)))


def test_resolution_comes_from_the_first_64_points_however_batched():
    X = np.random.default_rng(10).normal(size=(700, 2)) * [2.0, 0.3]
    ones = stream(PCD(max_points=100), X, 1)
    big_first = PCD(max_points=100)
    big_first.partial_fit(X[:300])
    stream(big_first, X[300:], 64)
    np.testing.assert_array_equal(ones.epsilon_, big_first.epsilon_)
    np.testing.assert_array_equal(ones.center_, big_first.center_)
    np.testing.assert_array_equal(ones.epsilon_, PCD()._resolve_epsilon(X[:64]))


def test_stream_state_stays_bounded_with_a_reader_after_every_batch():
    # what a stream keeps besides its store must not grow with the stream's length
    rng = np.random.default_rng(11)
    m = PCD(max_points=150)
    sizes = []
    for part in range(3):
        X = rng.normal(size=(1200, 2)) + [3.0 * (part % 2), 0.0]
        stream(m, X, 64, read_every_batch=True)
        sizes.append({k: len(v) for k, v in m._stream.items() if isinstance(v, (list, dict))})
    for s in sizes:
        assert all(n <= 150 + 64 for n in s.values()), s
    # nothing accumulates from one stretch to the next (a kept history of every
    # update's steps grew 10 -> 37 -> 51 entries here)
    assert all(sizes[-1][k] - sizes[0][k] <= 10 for k in sizes[-1]), sizes
    assert m.total_weight_ == pytest.approx(3600)


def test_bad_parameter_set_mid_stream_raises_at_the_read_and_keeps_the_stream():
    m = PCD(max_points=100)
    m.partial_fit(np.random.default_rng(12).normal(size=(300, 2)))
    m.set_params(n_neighbors=0)
    m.partial_fit(np.zeros((3, 2)))  # buffered: the decomposition's parameters are checked when it runs
    with pytest.raises(ValueError, match="n_neighbors"):
        m.labels_
    m.set_params(n_neighbors=10)
    assert m.total_weight_ == pytest.approx(303)


def test_stream_resolution_is_default_epsilon_bit_for_bit():
    """A stream's default resolution (all dimensions at once) is default_epsilon's, to the
    bit: continuous and measured columns, repeats, constant columns, -0.0 beside 0.0,
    subnormal gaps, odd and even gap counts, one row."""
    from classmap.core.pcd import _stream_epsilon, default_epsilon

    rng = np.random.default_rng(4)
    cases = [np.zeros((1, 3)), np.array([[0.0, -0.0], [-0.0, 0.0], [1.0, 2.0]])]
    for t in range(400):
        n, d = int(rng.integers(2, 70)), int(rng.integers(1, 6))
        X = rng.normal(size=(n, d))
        if t % 4 == 1:
            X = np.round(X * 10, 1)  # measured to 0.1: repeats, few distinct gaps
        elif t % 4 == 2:
            X = rng.integers(0, 3, size=(n, d)).astype(float)
            X[:, 0] = 7.0  # a constant column
        elif t % 4 == 3:
            X = X * 1e-310  # subnormal values and gaps
            X[rng.random((n, d)) < 0.3] = -0.0
        cases.append(X)
    for X in cases:
        assert _stream_epsilon(X).tobytes() == default_epsilon(X).tobytes(), X
    # and a stream fed with them takes it as its resolution
    X = np.round(rng.normal(size=(300, 2)) * 10, 1)
    model = PCD(max_points=50).partial_fit(X)
    np.testing.assert_array_equal(model.epsilon_, default_epsilon(X[:64]))
