"""Streaming PCD: partial_fit under a memory cap."""
import numpy as np
import pytest

from classmap.core import PCD
from classmap.core.datasets import make_yinyang
from classmap.services.pcd_demo import adjusted_rand


def stream(model, X, batch):
    for start in range(0, len(X), batch):
        model.partial_fit(X[start:start + batch])
        assert model.n_stored_points_ <= model.max_points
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
    stream(m, rng.normal(size=(2000, 2)) + [8.0, 0.0], 64)
    assert m.n_clusters_ == 2
    assert m.predict(np.array([[0.0, 0.0], [8.0, 0.0]])).tolist() in ([0, 1], [1, 0])


def test_stream_of_yinyang_matches_batch():
    X, y = make_yinyang(3000, random_state=0)
    scores, refits = [], []
    for seed in range(3):
        order = np.random.default_rng(seed).permutation(len(X))
        m = stream(PCD(max_points=750), X[order], 64)
        scores.append(adjusted_rand(y, m.predict(X)))
        refits.append(m.n_refits_)
    # a floor against regressions (bench/stream.py measures it against batch PCD)
    assert np.mean(scores) >= 0.8 and max(scores) >= 0.95
    assert max(refits) < 3000 // 64  # re-decomposes only when collections grew


def test_partial_fit_bad_input_raises_and_keeps_state():
    m = PCD(max_points=100)
    m.partial_fit(np.random.default_rng(4).normal(size=(50, 2)))
    before = m.n_stored_points_
    with pytest.raises(ValueError, match="features"):
        m.partial_fit(np.ones((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        m.partial_fit(np.array([[np.nan, 1.0]]))
    assert m.n_stored_points_ == before
    with pytest.raises(ValueError, match="max_points"):
        PCD().partial_fit(np.ones((3, 2)))
