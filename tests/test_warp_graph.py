"""Connected components of the kNN graph within pieces (core/warp_graph.py) against scipy."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from classmap.core import backend
from classmap.core.pcd import PCD

warp_graph = pytest.importorskip("classmap.core.warp_graph")

HAS_CUDA = backend.resolve_device("auto") == "cuda"
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device visible to warp")


def scipy_components(neighbors, piece_of):
    n, k = neighbors.shape
    inside = piece_of[:, None] == piece_of[neighbors]
    rows = np.repeat(np.arange(n), k)[inside.ravel()]
    G = csr_matrix((np.ones(len(rows)), (rows, neighbors[inside])), shape=(n, n))
    return connected_components(G, directed=True, connection="weak")


def graphs(rng):
    n = 3000
    local = (np.arange(n)[:, None] + rng.integers(-40, 40, (n, 6))) % n
    yield "local", local, rng.integers(0, 9, n)
    yield "random", rng.integers(0, n, (n, 4)), rng.integers(0, 3, n)
    chain = np.minimum(np.arange(n) + 1, n - 1)[:, None]  # one long path: deep trees before compression
    yield "chain", chain, np.zeros(n, dtype=np.int64)
    yield "reversed chain", np.maximum(np.arange(n) - 1, 0)[:, None], np.zeros(n, dtype=np.int64)
    yield "self loops", np.repeat(np.arange(n)[:, None], 3, axis=1), np.zeros(n, dtype=np.int64)
    yield "own pieces", local, np.arange(n)
    yield "two halves", local, (np.arange(n) >= n // 2).astype(np.int64)
    yield "one point", np.zeros((1, 2), dtype=np.int64), np.zeros(1, dtype=np.int64)


@pytest.mark.parametrize("case", range(8))
def test_piece_components_match_scipy(case):
    name, nb, piece = list(graphs(np.random.default_rng(3)))[case]
    ref_n, ref = scipy_components(nb, piece)
    got_n, got = warp_graph.piece_components(nb, piece, device="cpu")
    assert got_n == ref_n, name
    np.testing.assert_array_equal(got, ref)  # also numbered by first node


def test_piece_components_bad_input():
    nb = np.zeros((5, 2), dtype=np.int64)
    with pytest.raises(ValueError, match="2-D"):
        warp_graph.piece_components(nb[0], np.zeros(5), device="cpu")
    with pytest.raises(ValueError, match="piece_of must have shape"):
        warp_graph.piece_components(nb, np.zeros(4), device="cpu")
    with pytest.raises(ValueError, match="index the 5 points"):
        warp_graph.piece_components(nb + 5, np.zeros(5), device="cpu")
    assert warp_graph.piece_components(np.zeros((0, 3), dtype=np.int64), np.zeros(0), device="cpu")[0] == 0
    n_comp, labels = warp_graph.piece_components(np.zeros((4, 0), dtype=np.int64), np.zeros(4), device="cpu")
    assert n_comp == 4 and labels.tolist() == [0, 1, 2, 3]


def test_fit_connects_pieces_with_device_components(monkeypatch):
    """A warp-cpu fit whose `_connect` finds components with the union-find: numpy's labels and DL,
    and the same stray moves."""
    import classmap.core.pcd as pcd_module

    calls = []
    kernel = warp_graph.piece_components

    def counted(*args, **kwargs):
        calls.append(1)
        return kernel(*args, **kwargs)

    monkeypatch.setattr(warp_graph, "piece_components", counted)
    monkeypatch.setattr(pcd_module, "MIN_DEVICE_GRAPH_ROWS", 0)
    rng = np.random.default_rng(13)
    # a wide Gaussian beside tight blobs: its reassigned pieces take a point across a gap, which
    # `_connect` moves back
    X = np.concatenate([rng.normal(0, 1.0, (1500, 2)), rng.normal([3.2, 0], 0.15, (150, 2)),
                        rng.normal([0, 3.4], 0.15, (120, 2)), rng.normal([-3, -3], 0.2, (100, 2))])
    ref = PCD().fit(X)
    assert not calls
    dev = PCD(device="warp-cpu").fit(X)
    assert calls
    assert np.array_equal(ref.labels_, dev.labels_)
    assert dev.description_length_ == pytest.approx(ref.description_length_, rel=1e-9)
    moves = [[s.detail for s in m.history_ if s.kind == "connect"] for m in (ref, dev)]
    assert moves[0] == moves[1] and moves[0]  # a stray moved, on both paths


@pytest.mark.gpu
@needs_cuda
def test_cuda_piece_components_match_scipy():
    rng = np.random.default_rng(4)
    n = 400_000
    nb = (np.arange(n)[:, None] + rng.integers(-300, 300, (n, 10))) % n
    piece = rng.integers(0, 64, n)
    ref_n, ref = scipy_components(nb, piece)
    got_n, got = warp_graph.piece_components(nb, piece, device="cuda")
    assert got_n == ref_n
    np.testing.assert_array_equal(got, ref)
