"""The k-NN graph: the warp brute-force kernels (warp's CPU device here; CUDA where marked gpu)
against scipy's cKDTree and against an exact numpy reference."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from classmap.core import PCD, backend
from classmap.core.knn import MAX_WARP_K, knn_graph, knn_path

pytestmark = pytest.mark.skipif(not backend.warp_available(), reason="warp-lang is not usable here")
HAS_CUDA = backend.cuda_available()


def exact_reference(Z, k):
    """Every pair's squared distance summed column by column (the contract's arithmetic),
    each row's k smallest by (distance, index), self left out."""
    n = len(Z)
    d2 = np.zeros((n, n))
    for col in Z.T:
        t = col[None, :] - col[:, None]
        d2 += t * t
    d2[np.arange(n), np.arange(n)] = np.inf
    idx = np.broadcast_to(np.arange(n), (n, n))
    order = np.lexsort((idx, d2), axis=-1)[:, :k]
    return order, np.sqrt(np.take_along_axis(d2, order, axis=1))


def assert_exact(Z, k, device="warp-cpu"):
    """knn_graph on `device` returns exactly the reference's neighbours and distances; returns them."""
    nb, dist = knn_graph(Z, k, device=device)
    ref_nb, ref_dist = exact_reference(Z, k)
    np.testing.assert_array_equal(nb, ref_nb)
    np.testing.assert_array_equal(dist, ref_dist)
    return nb, dist


def assert_matches_tree(Z, k, nb, dist):
    """Against a plain cKDTree query: distances to 1e-9; the same neighbours wherever the
    distance does not tie the k-th (tied ones may be any of the tied points)."""
    n = len(Z)
    qdist, qnb = cKDTree(Z).query(Z, k=k + 1)
    # the tree lists the point itself somewhere among its distance-0 hits, or (with k or more
    # duplicates) maybe not at all: drop it, or else the farthest hit
    keep = qnb != np.arange(n)[:, None]
    keep[keep.all(axis=1), -1] = False
    tdist, tnb = qdist[keep].reshape(n, k), qnb[keep].reshape(n, k)
    np.testing.assert_allclose(dist, tdist, rtol=1e-9, atol=1e-12)
    # the returned distances are the distances of the returned points, and no row lists itself
    np.testing.assert_allclose(dist, np.linalg.norm(Z[nb] - Z[:, None, :], axis=2), rtol=1e-9, atol=1e-12)
    assert not (nb == np.arange(n)[:, None]).any()
    assert all(len(set(row)) == k for row in nb)
    kth = dist[:, -1:] * (1 - 1e-9) - 1e-12
    for i in range(n):
        inner = set(nb[i][dist[i] < kth[i]])
        tree_inner = set(tnb[i][tdist[i] < kth[i]])
        assert inner == tree_inner, i


@pytest.mark.parametrize("d", [1, 2, 3, 4, 5, 8, 9, 12, 16])
def test_warp_cpu_equals_tree_on_random_data(d):
    rng = np.random.default_rng(10 + d)
    Z = rng.normal(size=(700, d)) * rng.uniform(0.1, 10.0, size=d)
    nb, dist = knn_graph(Z, 10, device="warp-cpu")
    assert nb.shape == (700, 10) and nb.dtype == np.int64 and dist.dtype == np.float64
    assert np.all(np.diff(dist, axis=1) >= 0)
    assert_matches_tree(Z, 10, nb, dist)
    # both devices return the one exact answer, bit for bit
    tnb, tdist = knn_graph(Z, 10, device="cpu", workers=2)
    np.testing.assert_array_equal(nb, tnb)
    np.testing.assert_array_equal(dist, tdist)


@pytest.mark.parametrize("device", ["cpu", "warp-cpu"])
def test_ties_and_duplicates_follow_the_lower_index(device):
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.arange(12.0), np.arange(12.0)), -1).reshape(-1, 2)  # many exact ties
    few = np.repeat(rng.normal(size=(5, 2)) * 30, 4, axis=0)  # 4 copies each (fewer than k)
    many = np.repeat(rng.normal(size=(1, 2)) * 30 + 100, 70, axis=0)  # 70 copies: more than any kernel pass keeps
    Z = np.concatenate([grid, few, many])[rng.permutation(144 + 20 + 70)]
    nb, dist = assert_exact(Z, 10, device=device)
    assert_matches_tree(Z, 10, nb, dist)


@pytest.mark.parametrize("device", ["cpu", "warp-cpu"])
def test_exact_reference_on_rounded_data(device):
    # 3-d points on a coarse lattice: ties at the k-th neighbour in most rows, in every dimension
    rng = np.random.default_rng(5)
    Z = np.round(rng.normal(size=(400, 3)) * 2) / 2
    for k in (1, 7, MAX_WARP_K):
        assert_exact(Z, k, device=device)


@pytest.mark.parametrize("shape", [(1, 1, 1), (4, 1, 1), (1, 3, 4), (2, 2, 4), (2, 1, 4)])
def test_every_kernel_shape_gives_the_same_answer(shape, monkeypatch):
    # queries per thread and points per step that do not divide n: the short last thread and step
    from classmap.core import knn
    monkeypatch.setattr(knn, "SHAPE", shape)
    Z = np.random.default_rng(9).normal(size=(203, 5))
    Z[7] = Z[200]
    assert_exact(Z, 6)


def _hard_sets():
    """Blobs, exact ties (a lattice), duplicates beyond any pass's kept candidates, and points
    far from the origin whose neighbours are close (rounding at the box test matters there)."""
    rng = np.random.default_rng(21)
    blobs = rng.normal(0, 8, (6, 5))[rng.integers(0, 6, 500)] + rng.normal(size=(500, 5))
    lattice = np.round(rng.normal(size=(300, 3)) * 2) / 2
    dup = np.concatenate([rng.normal(size=(200, 2)), np.repeat([[5.0, 5.0]], 70, axis=0)])
    far = 1e6 + rng.normal(size=(250, 4)) * 1e-3
    wide = rng.normal(size=(260, 16)) * rng.uniform(0.1, 10.0, size=16)
    return {"blobs": blobs, "lattice": lattice, "dup": dup[rng.permutation(270)], "far": far, "wide": wide}


@pytest.mark.parametrize("tile", [None, 1, 5, 32, 128])
@pytest.mark.parametrize("name", ["blobs", "lattice", "dup", "far", "wide"])
def test_tiled_search_gives_the_exact_answer(tile, name, monkeypatch):
    # tiles of 1-128 points (ragged last tile), against the exact reference: a tile skipped
    # wrongly would drop a true neighbour
    from classmap.core import knn
    monkeypatch.setattr(knn, "TILE", tile)
    assert_exact(_hard_sets()[name], 10)


@pytest.mark.parametrize("group", [None, 1, 3, 32])
@pytest.mark.parametrize("name", ["blobs", "lattice", "dup", "wide"])
def test_grouped_tiles_give_the_exact_answer(group, name, monkeypatch):
    # groups of 1-32 tiles of 5 points (a ragged last group and tile; None: one group of all),
    # against the exact reference: a group skipped wrongly would drop a true neighbour
    from classmap.core import knn
    monkeypatch.setattr(knn, "TILE", 5)
    monkeypatch.setattr(knn, "GROUP", group)
    assert_exact(_hard_sets()[name], 10)


@pytest.mark.parametrize("qpt", [1, 2, 3])
@pytest.mark.parametrize("name", ["blobs", "lattice", "dup", "far", "wide"])
def test_tiled_queries_per_thread_give_the_exact_answer(qpt, name, monkeypatch):
    # 1-3 queries per thread share a traversal (3 does not divide n: a short last thread); a
    # tile skipped for one query on the other's bound would drop a true neighbour
    from classmap.core import knn
    monkeypatch.setattr(knn, "TILE", 5)
    monkeypatch.setattr(knn, "GROUP", 3)
    monkeypatch.setattr(knn, "TILED_QPT", qpt)
    assert_exact(_hard_sets()[name], 10)


def test_device_locality_order_groups_near_points_and_boxes_hold_their_tiles():
    import warp as wp
    from classmap.core.knn import _device_tiles
    rng = np.random.default_rng(2)
    centres = rng.normal(0, 20, (8, 6))
    label = rng.integers(0, 8, 4000)
    Z = centres[label] + rng.normal(size=(4000, 6))
    Zp = np.zeros((4000, 8))
    Zp[:, :6] = Z
    X = wp.array(Zp, dtype=wp.float64, device="cpu")
    order, Xs, lo, hi, glo, ghi = (a.numpy() for a in _device_tiles(Z, X, 7, 3, "cpu"))
    assert np.array_equal(np.sort(order), np.arange(4000))
    # consecutive points in the order mostly share a blob (a random order: 1 in 8)
    assert (label[order][1:] == label[order][:-1]).mean() > 0.9
    np.testing.assert_array_equal(Xs, Zp[order])
    tiles = -(-4000 // 7)
    assert lo.shape == hi.shape == (tiles, 8) and glo.shape == (-(-tiles // 3), 8)
    for t in (0, 5, tiles - 1):  # the ragged last tile too
        np.testing.assert_array_equal(lo[t], Xs[7 * t:7 * t + 7].min(axis=0))
        np.testing.assert_array_equal(hi[t], Xs[7 * t:7 * t + 7].max(axis=0))
    np.testing.assert_array_equal(glo[-1], lo[3 * (len(glo) - 1):].min(axis=0))
    np.testing.assert_array_equal(ghi[1], hi[3:6].max(axis=0))
    # one point, and points on a line (one axis): still a permutation
    for W in (Z[:1], np.outer(np.arange(50.0), np.ones(6))):
        Wp = np.zeros((len(W), 8))
        Wp[:, :6] = W
        got = _device_tiles(W, wp.array(Wp, dtype=wp.float64, device="cpu"), 7, 3, "cpu")[0].numpy()
        assert np.array_equal(np.sort(got), np.arange(len(W)))


@pytest.mark.parametrize("device", ["cpu", "warp-cpu"])
def test_fewer_points_than_k(device):
    Z = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    nb, dist = knn_graph(Z, 10, device=device)
    assert nb.shape == (4, 3)
    np.testing.assert_array_equal(nb, [[2, 3, 1], [0, 2, 3], [3, 0, 1], [2, 0, 1]])
    np.testing.assert_allclose(dist[0], [1.0, 1.0, 3.0])
    nb, dist = knn_graph(Z[:1], 10, device=device)
    assert nb.shape == (1, 0) and dist.shape == (1, 0)
    nb, dist = knn_graph(np.empty((0, 3)), 5, device=device)
    assert nb.shape == (0, 0)


def test_k_above_the_kernel_limit_runs_the_tree():
    assert knn_path(MAX_WARP_K, "warp-cpu") == "warp-cpu"
    assert knn_path(MAX_WARP_K + 1, "warp-cpu") == "ckdtree"
    assert knn_path(10, "cpu") == "ckdtree"
    Z = np.random.default_rng(1).normal(size=(120, 3))
    assert_exact(Z, 40)


def test_more_columns_than_the_largest_padding():
    Z = np.random.default_rng(2).normal(size=(150, 70))
    assert_exact(Z, 5)


@pytest.mark.parametrize("device", ["cpu", "warp-cpu"])
def test_bad_input_is_a_value_error(device):
    good = np.random.default_rng(0).normal(size=(20, 3))
    nan = good.copy()
    nan[4, 1] = np.nan
    inf = good.copy()
    inf[0, 0] = -np.inf
    huge = good.copy()
    huge[3, 2] = 1e200
    for Z, what in [(nan, "NaN"), (inf, "NaN or infinite"), (huge, "above"), (good[:, 0], "2-D"),
                    (good[None], "2-D"), (np.empty((20, 0)), "2-D")]:
        with pytest.raises(ValueError, match=what):
            knn_graph(Z, 5, device=device)
    for k in (0, -3, 2.5, True, None):
        with pytest.raises(ValueError, match="k must be"):
            knn_graph(good, k, device=device)
    for workers in (0, -2, 1.5):
        with pytest.raises(ValueError, match="workers"):
            knn_graph(good, 5, device=device, workers=workers)
    with pytest.raises(ValueError, match="device"):
        knn_graph(good, 5, device="gpu")
    if not HAS_CUDA:
        with pytest.raises(ValueError, match="cuda"):
            knn_graph(good, 5, device="cuda")


def _clustering_sets():
    from classmap.bench.pcd_quality import find_data_dir, load, read_catalogue
    try:
        data = find_data_dir(None)
    except SystemExit:
        return None, {}
    return data, {name: pre for name, _, pre in read_catalogue(data)}


# small sets, three with tied or duplicated points (flame, pathbased, iris)
@pytest.mark.parametrize("name", ["sipu/flame", "sipu/pathbased", "other/iris", "fcps/hepta"])
def test_pcd_labels_unchanged_on_benchmark_sets(name):
    from classmap.bench.pcd_quality import load
    data, catalogue = _clustering_sets()
    if data is None or name not in catalogue:
        pytest.skip("the clustering benchmark data is not here")
    X, _ = load(data, name, catalogue[name])
    ref = PCD().fit(X)
    got = PCD(device="warp-cpu").fit(X)
    np.testing.assert_array_equal(got.labels_, ref.labels_)


def test_pcd_labels_unchanged_with_weights():
    rng = np.random.default_rng(4)
    X = np.concatenate([rng.normal(size=(150, 2)), rng.normal(size=(150, 2)) + 6])
    w = rng.integers(1, 6, size=300).astype(float)
    ref = PCD().fit(X, sample_weight=w)
    got = PCD(device="warp-cpu").fit(X, sample_weight=w)
    np.testing.assert_array_equal(got.labels_, ref.labels_)


@pytest.mark.gpu
@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device visible to warp")
def test_cuda_equals_tree_on_200k_points():
    rng = np.random.default_rng(7)
    centres = rng.normal(0.0, 6.0, (16, 16))
    Z = centres[rng.integers(0, 16, 200_000)] + rng.normal(size=(200_000, 16))
    nb, dist = knn_graph(Z, 10, device="cuda")
    tnb, tdist = knn_graph(Z, 10, device="cpu", workers=-1)
    np.testing.assert_array_equal(nb, tnb)
    np.testing.assert_array_equal(dist, tdist)
    sample = rng.choice(len(Z), 2000, replace=False)
    raw_dist, raw_nb = cKDTree(Z).query(Z[sample], k=11, workers=-1)
    np.testing.assert_allclose(dist[sample], raw_dist[:, 1:], rtol=1e-9)
    np.testing.assert_array_equal(np.sort(nb[sample], axis=1), np.sort(raw_nb[:, 1:], axis=1))
