"""The k-nearest-neighbour graph PCD builds once per fit (reassignment and linking use it).

``knn_graph(Z, k, device=..., workers=...)`` returns, for every point, its ``k``
nearest other points (int64 indices) and their Euclidean distances (float64),
nearest first. On the CPU it is scipy's cKDTree.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def knn_graph(Z: np.ndarray, k: int, *, device: str = "cpu", workers: int = 1):
    """Neighbours (n, k) int64 and distances (n, k) float64 of every row of ``Z``, self excluded."""
    Z = np.asarray(Z, dtype=np.float64)
    n = len(Z)
    k = min(int(k), n - 1)
    if k < 1:
        return np.empty((n, 0), dtype=np.int64), np.empty((n, 0))
    tree = cKDTree(Z, leafsize=32, balanced_tree=False)
    # Queries in the tree's own order walk the same leaves one after another
    # (about 2x faster at 100k points than in input order).
    order = tree.indices
    dist, nb = np.empty((n, k + 1)), np.empty((n, k + 1), dtype=np.int64)
    dist[order], nb[order] = tree.query(Z[order], k=k + 1, workers=workers)
    return nb[:, 1:].astype(np.int64), dist[:, 1:]
