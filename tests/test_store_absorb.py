"""PointStore absorption of exact repeats (ingest's one-row path).

Robots repeat states exactly (reset states, grid cells, a robot standing still);
the bench's publishers cycle the same batches. A repeat of a stored point must
take the one-row absorption path, not lose to the float32 noise of stored
duplicates' links and go through merge rounds (~4 cost rows per point).
"""
import numpy as np

from classmap.core.store import PointStore


def _store_full_of_duplicates(d=34, M=256, seed=0):
    rng = np.random.default_rng(seed)
    base = 20.0 * rng.normal(size=(M // 4, d))  # |x| ~ 100 eps: the GEMM's cancellation is visible
    store = PointStore(d, M, resolution=1.0, scatter="diagonal")
    for _ in range(8):  # 8 copies of each point: the store keeps zero-cost duplicate pairs
        store.add(base)
    return store, base


def test_exact_repeats_of_stored_points_are_absorbed():
    store, base = _store_full_of_duplicates()
    assert store.n_points == store.max_points
    before_w, before_mean = store.total_weight(), store.total_mean()
    take = store._absorb_chunk(base.copy(), np.ones(len(base)), None)[0]
    assert take.all(), f"{int((~take).sum())} of {len(take)} exact repeats missed absorption"
    # each repeat went into a stored point at its own location: totals stay exact
    assert store.total_weight() == before_w + len(base)
    np.testing.assert_allclose(store.total_mean(), (before_w * before_mean + base.sum(0)) / (before_w + len(base)),
                               rtol=1e-12, atol=1e-9)
    means = store.means_
    dist = np.sqrt(((base[:, None, :] - means[None, :, :]) ** 2).sum(-1)).min(1)
    assert dist.max() < 1e-9  # no stored point moved away from the repeated locations


def test_repeats_keep_totals_exact_through_add():
    store, base = _store_full_of_duplicates(seed=1)
    rng = np.random.default_rng(2)
    extra = np.vstack([base[rng.integers(0, len(base), 300)], 20.0 * rng.normal(size=(50, base.shape[1]))])
    all_points = np.vstack([np.repeat(base[None], 8, 0).reshape(-1, base.shape[1]), extra])
    store.add(extra)
    assert store.total_weight() == len(all_points)
    np.testing.assert_allclose(store.total_mean(), all_points.mean(0), rtol=1e-10, atol=1e-9)
    centred = all_points - all_points.mean(0)
    np.testing.assert_allclose(np.diag(store.total_scatter()), (centred ** 2).sum(0), rtol=1e-9)


def _stream_state(monkeypatch, rebuild_max, d, M, weights):
    import classmap.core.store as store_mod

    monkeypatch.setattr(store_mod, "_SCOL_REBUILD_MAX", rebuild_max)
    rng = np.random.default_rng(7)
    store = PointStore(d, M, resolution=0.1, chunk_size=64)
    X = rng.normal(size=(1200, d)) + 4.0 * rng.integers(0, 3, size=(1200, 1))
    for start in range(0, len(X), 100):
        w = None if weights is None else weights[start:start + 100]
        store.add(X[start:start + 100], sample_weight=w)
    return store


def test_scaled_columns_kept_or_rebuilt_give_the_same_store(monkeypatch):
    """Small stores rebuild absorption's scaled columns per chunk, large ones keep them
    up to date point by point: the costs, hence every merge, are the same bit for bit
    (unit weights, and weights that change between chunks so kept columns go stale)."""
    rng = np.random.default_rng(3)
    for weights in (None, np.repeat(rng.choice([1.0, 2.5], size=12), 100)):
        kept = _stream_state(monkeypatch, 0, 3, 60, weights)
        rebuilt = _stream_state(monkeypatch, 1 << 40, 3, 60, weights)
        assert kept._scol_kept and not rebuilt._scol_kept
        assert kept.n_merges > 1000 and kept.n_merges == rebuilt.n_merges
        a, b = kept.to_state(), rebuilt.to_state()
        for key in ("ids", "weights", "means", "scatters", "nn", "nn_cost", "lb", "stale"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
