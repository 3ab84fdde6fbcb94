"""Synthetic data sets for PCD (generators only; no file I/O)."""
from __future__ import annotations

import numpy as np

__all__ = ["make_yinyang", "make_blobs"]


def _distance_to_half_arc(P, center, radius, right: bool):
    """Distance from points to the right (or left) half of a circle."""
    D = P - center
    r = np.hypot(D[:, 0], D[:, 1])
    on_side = D[:, 0] >= 0 if right else D[:, 0] <= 0
    to_arc = np.abs(r - radius)
    ends = np.array([center + [0.0, radius], center - [0.0, radius]])
    to_ends = np.min(np.linalg.norm(P[:, None, :] - ends[None], axis=2), axis=1)
    return np.where(on_side, to_arc, to_ends)


def make_yinyang(n_samples: int = 1000, gap: float = 0.12, noise: float = 0.0, random_state=None):
    """Two interlocking C shapes: the two halves of a yin-yang disk.

    Points are uniform in the unit disk, split by the yin-yang's S curve (two
    half circles of radius 1/2), with a band of width ``gap`` around the S curve
    left empty so the halves can be told apart. Neither half is convex, and a
    straight cut cannot separate them: the example of the source paper.

    Returns ``X`` (n_samples, 2) and labels ``y`` in {0, 1}.
    """
    if n_samples < 2:
        raise ValueError(f"n_samples must be at least 2; got {n_samples}")
    if not (0 <= gap < 0.5):
        raise ValueError(f"gap must be in [0, 0.5); got {gap}")
    rng = np.random.default_rng(random_state)
    out = np.empty((0, 2))
    while len(out) < n_samples:
        P = rng.uniform(-1, 1, size=(2 * n_samples, 2))
        P = P[np.hypot(P[:, 0], P[:, 1]) <= 1.0]
        d_up = _distance_to_half_arc(P, np.array([0.0, 0.5]), 0.5, right=True)
        d_low = _distance_to_half_arc(P, np.array([0.0, -0.5]), 0.5, right=False)
        P = P[np.minimum(d_up, d_low) >= gap / 2]
        out = np.vstack([out, P])
    X = out[:n_samples]
    in_up = np.hypot(X[:, 0], X[:, 1] - 0.5) < 0.5
    in_low = np.hypot(X[:, 0], X[:, 1] + 0.5) < 0.5
    y = (((X[:, 0] < 0) | in_up) & ~in_low).astype(np.int64)
    if noise > 0:
        X = X + rng.normal(scale=noise, size=X.shape)
    return X, y


def make_blobs(n_samples: int = 1000, centers=3, n_features: int = 2, cluster_std: float = 1.0,
               center_box=(-10.0, 10.0), random_state=None):
    """Isotropic Gaussian blobs, as scikit-learn's generator (without depending on it)."""
    rng = np.random.default_rng(random_state)
    if np.isscalar(centers):
        centers = rng.uniform(center_box[0], center_box[1], size=(int(centers), n_features))
    centers = np.asarray(centers, dtype=np.float64)
    k = len(centers)
    sizes = np.full(k, n_samples // k)
    sizes[: n_samples % k] += 1
    X = np.vstack([c + rng.normal(scale=cluster_std, size=(s, centers.shape[1])) for c, s in zip(centers, sizes)])
    y = np.repeat(np.arange(k), sizes)
    return X, y
