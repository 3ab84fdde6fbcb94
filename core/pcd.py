"""Principal Component Decomposition (PCD): MDL clustering by CHOP and MERGE.

The estimator follows ``shared/design/pcd.md``:

1. **CHOP, grow then prune.** Starting from the whole data set, every
   collection is cut by a hyperplane perpendicular to one of its covariance
   eigenvectors, at the position that minimises the description length (DL) of
   the two sides (``cutscan.cut_scan``, all collections of a level at once),
   down to a minimum piece size. The tree is then pruned bottom-up: a subtree is
   kept only where the total DL of its leaves is below its root's DL, each node
   coded by the cheapest covariance family (full, diagonal in its parent's
   eigenbasis, spherical) with the exact discretised-Gaussian code.
2. **Hard reassignment.** A few rounds of: each point to the piece (among its
   neighbours' pieces) that codes it in the fewest bits, then refit. Before
   linking, every piece is made one connected region of the kNN graph (a
   stray part across a gap goes to the neighbouring piece that codes it
   shortest).
3. **MERGE, fragment repair.** Two adjacent pieces are merged while one
   Gaussian describes their union in fewer bits than the two apart.
4. **MERGE, non-convex linking.** Pieces are linked by how dense the data stays
   across their common boundary (mutual-reachability distances of the points'
   k-nearest-neighbour graph), times how little the density dips between
   them. Levels are densities on one scale for the whole fit (HDBSCAN's
   lambda, the densest piece's median point at 1). The links form a
   hierarchy over the pieces; collections are chosen from it by their
   stability across levels (excess of mass, as HDBSCAN chooses clusters from
   its density tree, a lone piece living on as long as its points do), so no
   single threshold decides.

All statistics are weighted float64 sufficient statistics (weight, Σx, Σxxᵀ), so
a compressed data set (weighted points with their own scatter) decomposes like
the raw one.
"""
from __future__ import annotations

import heapq
import inspect
import itertools
import math
import os
from contextlib import nullcontext
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .backend import single_threaded_blas
from .cutscan import cut_scan
from .knn import knn_graph
from .dl import (
    FAMILIES,
    LOG2_2PI,
    LOG2E,
    MOMENT_CODE_MIN_VAR,
    exact_point_codes,
    family_eigenvalues,
    floored,
    gaussian_data_dl,
    membership_dl,
    model_dl,
    moment_code_bits,
    variances_along,
)

__all__ = ["PCD", "default_epsilon", "validate_points", "select_collections"]

# Fixed choices, each measured on the 31 benchmark data sets with one default for
# all (bench/RESULTS.md); none is tuned per data set.
LIGHT_FRACTION = 0.6  # pieces lighter than this times the median piece dissolve before linking
BRIDGE_WEIGHT = 3.0  # weight that must cross between two pieces for their boundary density to count
DEPTH_FACTOR = 4.0  # CHOP grows at most DEPTH_FACTOR * log2(N / min_piece_size) + 4 levels
SLIVER_RATIO = 16  # a cut's smaller side is a sliver when it has 1/SLIVER_RATIO of the points or fewer
# Nodes below this many points code their soft split on one BLAS thread (small GEMMs).
SMALL_GEMM_ROWS = 32768
# On a warp device, reassignment sums its pieces' statistics there from this many points up
# (below it the host's gathers are cheaper than the launches).
MIN_DEVICE_STATS_ROWS = 50_000
# On a warp device, `_connect` finds the kNN graph's components there from this many points up.
MIN_DEVICE_GRAPH_ROWS = 50_000
# Fragment repair codes its candidate pairs on a device in launches of about this many rows.
REPAIR_LAUNCH_ROWS = 1 << 23


# --------------------------------------------------------------------------- input checks

def validate_points(X, sample_weight=None, point_scatter=None, min_points: int = 1, name: str = "X"):
    """Check and convert inputs; raise ValueError saying what is wrong."""
    if X is None:
        raise ValueError(f"{name} is None; expected a 2-D array of shape (n_samples, n_features)")
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from None
    if X.ndim != 2:
        raise ValueError(
            f"{name} must be 2-D (n_samples, n_features); got {X.ndim}-D with shape {X.shape}"
            + (" (use X.reshape(-1, 1) for a single feature)" if X.ndim == 1 else ""))
    n, d = X.shape
    if n == 0:
        raise ValueError(f"{name} is empty: it has 0 samples")
    if d == 0:
        raise ValueError(f"{name} has 0 features")
    if n < min_points:
        raise ValueError(f"{name} has {n} samples; at least {min_points} are needed")
    bad = ~np.isfinite(X)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        raise ValueError(f"{name} contains NaN or Inf in {len(rows)} row(s), first at row {rows[0]}")
    if sample_weight is None:
        w = np.ones(n)
    else:
        w = np.asarray(sample_weight, dtype=np.float64)
        if w.ndim != 1 or w.shape[0] != n:
            raise ValueError(f"sample_weight must have shape ({n},) to match {name}; got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("sample_weight contains NaN or Inf")
        if (w < 0).any():
            raise ValueError(f"sample_weight must be non-negative; {int((w < 0).sum())} negative value(s)")
        if w.sum() <= 0:
            raise ValueError("sample_weight sums to zero: nothing to decompose")
    S = None
    if point_scatter is not None:
        S = np.asarray(point_scatter, dtype=np.float64)
        if S.shape not in ((n, d, d), (n, d)):
            raise ValueError(f"point_scatter must have shape ({n}, {d}, {d}) or, diagonal only, ({n}, {d}); "
                             f"got {S.shape}")
        if not np.all(np.isfinite(S)):
            raise ValueError("point_scatter contains NaN or Inf")
        diag = S if S.ndim == 2 else np.diagonal(S, axis1=1, axis2=2)
        if (diag < 0).any():
            raise ValueError("point_scatter must be positive semi-definite (negative diagonal entries)")
    return X, w, S


_FLOAT64 = np.dtype(np.float64)


def _unit_weight_rows(X, d: int):
    """``X`` as float64 rows if it is a non-empty, finite (n, d) array, else None.

    The lean check of a stream's later batches: anything it does not pass goes
    through :func:`validate_points`, which says what is wrong.
    """
    if not isinstance(X, np.ndarray) or X.dtype is not _FLOAT64:
        try:
            X = np.asarray(X, dtype=np.float64)
        except (TypeError, ValueError):
            return None
    if X.ndim != 2 or X.shape[1] != d or X.shape[0] == 0:
        return None
    # NaN and inf survive a sum (an overflowing sum of finite values only sends the
    # batch to the full check); a few values are checked faster in Python than by
    # two numpy calls (1.3 against 8.5 us for one 2-d point on the loaded box)
    if not (all(map(math.isfinite, itertools.chain.from_iterable(X.tolist()))) if X.size <= 64
            else math.isfinite(X.sum())):
        return None
    return X


# Own scatters of weighted points are (n, d, d) matrices or, from a diagonal
# PointStore, their (n, d) diagonals; these three helpers are the only places
# that tell the two layouts apart.

def scatter_sum(S) -> np.ndarray:
    """Sum of the points' own scatters as a (d, d) matrix."""
    total = S.sum(axis=0)
    return np.diag(total) if S.ndim == 2 else total


def scatter_in_axes(S, V) -> np.ndarray:
    """(n, k): diag(V^T S_i V), each point's own scatter along the columns of V."""
    if S.ndim == 2:
        return S @ (V * V)
    n, d, _ = S.shape
    if d > 16:  # a stack of matmuls, not a three-operand einsum (no BLAS)
        return ((S @ V) * V).sum(axis=-2)
    # diag(V^T S_i V)_k = sum_ab S_i[a, b] V[a, k] V[b, k]: one GEMM of the flattened
    # scatters with the columns' outer products (the stack of n small d x d matmuls
    # above was the largest single cost of decomposing a stream's store at d = 2-3;
    # one thread, n = 200, d = 2: 35 -> 5 us). Above d = 16 the GEMM is large enough
    # for OpenBLAS to thread it, which loses on a loaded machine: kept as it was.
    VV = (V[:, None, :] * V[None, :, :]).reshape(d * d, V.shape[1])
    return S.reshape(n, d * d) @ VV


def scatter_scaled(S, eps) -> np.ndarray:
    """Own scatters in units of eps (per-dimension resolution)."""
    return S / (eps * eps) if S.ndim == 2 else S / np.outer(eps, eps)


def default_epsilon(X: np.ndarray) -> np.ndarray:
    """The resolution the data shows: per dimension, the median gap between
    consecutive distinct values.

    For measured data this recovers the instrument's quantum (0.1 cm for iris);
    for continuous data it is the typical spacing of the sample, far below any
    cluster's spread. A constant dimension gets 1.
    """
    n, d = X.shape
    workers = min(d, os.cpu_count() or 1) if n >= EPSILON_THREAD_ROWS else 1
    if workers > 1:
        # one sort per column, and numpy's sorts release the GIL: the columns in threads
        # (a 1M x 16 fit spent 0.74 s here on one of the GPU host's 16 cores)
        from concurrent.futures import ThreadPoolExecutor  # noqa: PLC0415
        with ThreadPoolExecutor(workers) as pool:
            return np.array(list(pool.map(_column_epsilon, X.T)))
    return np.array([_column_epsilon(X[:, j]) for j in range(d)])


# default_epsilon sorts the columns in threads from this many rows up
EPSILON_THREAD_ROWS = 100_000


def _column_epsilon(col: np.ndarray) -> float:
    """One column's `default_epsilon`: the median gap between consecutive distinct values, or 1."""
    u = np.unique(col)
    return float(np.median(np.diff(u))) if len(u) > 1 else 1.0


# Fitted attributes that partial_fit leaves to be computed when first read.
_STREAM_PUBLISHED = frozenset((
    "labels_", "piece_labels_", "piece_collection_", "n_clusters_", "n_pieces_", "piece_weights_",
    "piece_means_", "piece_covariances_", "piece_families_", "piece_description_lengths_",
    "collection_description_lengths_", "description_length_", "null_description_length_",
    "total_weight_", "history_", "n_refits_", "_pieces", "_log2_total"))
_STREAM_RESOLUTION = frozenset(("epsilon_", "center_", "min_piece_size_"))
# A stream's store compresses raw points this many at a time: one chunk costs
# ~100 numpy calls whatever its size (one point at a time: ~300 us a point; 64 at
# a time: ~13 us). Chunks of 256 ran the store ~1.6x faster but changed the
# stream's ARIs (3 orders, M = n/4: blobs 0.829 -> 0.779, sipu/s4 collapsing to
# 4-5 collections; with the resolution from 256 points high-dim 0.687 -> 0.589).
STREAM_CHUNK = 64
# partial_fit buffers up to this many raw points and hands them to the store in
# one call (as STREAM_CHUNK-point chunks): the per-call costs are paid once.
STREAM_BUFFER = 256
# The stream's resolution (and centre) come from its first this many points,
# however they are batched (a one-point batch has no gaps to measure it from).
STREAM_RESOLUTION_POINTS = 64


def _stream_epsilon(X: np.ndarray) -> np.ndarray:
    """``default_epsilon(X)``, bit for bit, with every dimension at once: a stream's
    resolution from its first points (one sort of all columns instead of a unique and
    a median per dimension: ~0.3 ms of a d = 2 stream's few ms, 1.2 ms at d = 13).

    Sorted, a column's positive steps are the gaps between its consecutive distinct
    values (a difference of two distinct floats is never 0), in the same order as
    ``np.diff(np.unique(col))``; their median is the middle one, or the mean of the two
    middle ones, ``(a + b) / 2``, as ``np.median`` computes it. A constant column gets 1.
    """
    n, d = X.shape
    eps = np.ones(d)
    if n < 2:
        return eps
    gaps = np.diff(np.sort(X, axis=0), axis=0)
    positive = gaps > 0
    count = positive.sum(axis=0)
    gaps[~positive] = np.inf  # after the positive ones once sorted
    gaps.sort(axis=0)
    half = count // 2
    cols = np.arange(d)
    upper = gaps[np.minimum(half, n - 2), cols]
    lower = gaps[np.maximum(half - 1, 0), cols]
    med = np.where(count % 2 == 1, upper, (lower + upper) / 2)
    return np.where(count > 0, med, eps)


# --------------------------------------------------------------------------- statistics

_STATS_CHUNK = 8192  # rows per block of weighted_stats' scatter: its temporaries stay in cache


def weighted_stats(Z, w, S=None):
    """Weight, mean and covariance (with the points' own scatter) of a point set."""
    W = float(w.sum())
    mean = (w @ Z) / W
    # centred blocks (a 1M x 16 set's three full-size temporaries took 0.2 s on a 16-core host)
    M = np.zeros((Z.shape[1], Z.shape[1]))
    for lo in range(0, len(Z), _STATS_CHUNK):
        D = Z[lo:lo + _STATS_CHUNK] - mean
        M += (D * w[lo:lo + _STATS_CHUNK, None]).T @ D
    if S is not None:
        M = M + scatter_sum(S)
    return W, mean, M / W


@dataclass
class Piece:
    """One Gaussian piece: sufficient statistics and its coding family."""

    weight: float
    mean: np.ndarray
    cov: np.ndarray
    family: str = "full"
    basis: np.ndarray | None = None  # axes of the diagonal family

    def code_params(self):
        """(rotation, variances) with which the piece codes points."""
        d = len(self.mean)
        if self.family == "full":
            lam, V = np.linalg.eigh(self.cov)
            return V, floored(lam)
        if self.family == "diag":
            V = np.eye(d) if self.basis is None else self.basis
            return V, floored(family_eigenvalues(self.cov, "diag", V))
        lam = family_eigenvalues(self.cov, "spherical")
        return np.eye(d), floored(lam)


def _rows_by_label(labels, K):
    """(order, bounds): label p's rows, increasing as np.flatnonzero(labels == p) gives them, are
    ``order[bounds[p]:bounds[p + 1]]``; from one sort instead of K passes over every row."""
    labels = np.asarray(labels)
    # numpy sorts 16-bit integers stably by radix: the same order, ~3.5x faster than int64 at 1M rows
    keys = labels.astype(np.int16) if K <= np.iinfo(np.int16).max and (len(labels) == 0 or labels.min() >= 0) \
        else labels
    order = np.argsort(keys, kind="stable")
    return order, np.searchsorted(keys[order], np.arange(K + 1))


def _mixture_min_codes():
    """``warp_mixture.MIN_DEVICE_CODES``, read when used (tests lower it)."""
    from . import warp_mixture
    return warp_mixture.MIN_DEVICE_CODES


def best_families(weights, covs, n_total, families, bases):
    """`best_family` of m pieces at once: ``weights`` (m,), ``covs`` (m, d, d), ``bases`` (m, d, d)
    (the diagonal family's axes), or None (every piece's diagonal family on the coordinate axes).
    Returns the m family names. Each family's
    eigenvalues come from one stacked call (LAPACK and BLAS per matrix, as one piece at a time: the
    same numbers); the first cheapest family wins, as in `best_family`."""
    weights = np.asarray(weights, dtype=np.float64)
    m = len(weights)
    if m == 0:
        return []
    d = covs.shape[-1]
    costs = np.empty((len(families), m))
    for f, family in enumerate(families):
        lam = family_eigenvalues(covs, family, bases if family == "diag" else None)
        costs[f] = gaussian_data_dl(weights, lam) + model_dl(weights, n_total, d, family)
    return [families[f] for f in np.argmin(costs, axis=0)]


def code_params_of(pieces):
    """Each piece's ``code_params()``, the full-family ones' eigendecompositions in one stacked
    call (LAPACK per matrix: the same numbers as one piece at a time)."""
    params = [None] * len(pieces)
    full = [i for i, p in enumerate(pieces) if p.family == "full"]
    if full:
        lam, V = np.linalg.eigh(np.array([pieces[i].cov for i in full]))
        for i, lam_i, V_i in zip(full, floored(lam), V):
            params[i] = (V_i, lam_i)
    return [p.code_params() if q is None else q for p, q in zip(pieces, params)]


def best_family(W, cov, n_total, families, basis):
    """Cheapest covariance family (closed form data + model) for one piece."""
    d = cov.shape[0]
    best = (np.inf, "full")
    for family in families:
        lam = family_eigenvalues(cov, family, basis if family == "diag" else None)
        cost = float(gaussian_data_dl(W, lam) + model_dl(W, n_total, d, family))
        if cost < best[0]:
            best = (cost, family)
    return best


# --------------------------------------------------------------------------- the estimator

@dataclass
class _Node:
    idx: np.ndarray
    depth: int
    parent_basis: np.ndarray | None
    W: float = 0.0
    mean: np.ndarray | None = None
    cov: np.ndarray | None = None
    V: np.ndarray | None = None
    children: tuple | None = None
    cut: tuple | None = None  # (axis index, threshold in node's eigen coordinates)
    leaf_dl: float = np.inf
    family: str = "full"
    best_dl: float = np.inf
    keep_split: bool = False
    closed_dl: float = np.inf  # the node's closed-form code of its points (soft-split test)
    cut_axis: np.ndarray | None = None
    decided: bool = False  # best_dl final: a leaf, or a split whose subtree is decided


@dataclass
class Step:
    """One step of the decomposition history (for drawing and inspection)."""

    kind: str  # "chop", "reassign", "repair", "link", "collection"
    detail: dict = field(default_factory=dict)


class PCD:
    """Principal Component Decomposition: non-parametric MDL clustering.

    Parameters
    ----------
    epsilon : float, array of shape (n_features,) or None
        Resolution of each input dimension (the width of a code bin). ``None``
        derives it from the data (:func:`default_epsilon`, the median gap between
        consecutive distinct values per dimension); a scalar applies to every dimension.
        The result barely depends on it: ε only floors the variances at ε²/12.
    min_piece_size : float or None
        Smallest weight a CHOP piece may have; ``None`` means ``max(d + 2, 8)``.
    min_cluster_size : float or None
        Smallest weight a linked collection must have to be chosen on its own;
        ``None`` means ``max(3·min_piece_size, 1% of the total weight)``.
    n_neighbors : int
        Neighbours per point in the k-nearest-neighbour graph that defines which
        pieces are adjacent and how dense their boundary is.
    n_reassign : int
        Rounds of hard reassignment after CHOP.
    link : bool
        Link pieces into non-convex collections (step 4). ``False`` stops after
        fragment repair, so every collection is one Gaussian.
    families : tuple of str
        Covariance families a piece may choose by DL.
    max_pieces : int
        CHOP stops growing pieces lighter than ``total weight / max_pieces``,
        which bounds the work on very large inputs.
    max_points : int or None
        Memory cap of :meth:`partial_fit`: at most this many stored (weighted) points.
    rechop_fraction : float
        :meth:`partial_fit` re-decomposes a collection once it has gained this
        fraction of its weight since its last decomposition.
    max_scan_axes : int or None
        CHOP on the CPU looks for cuts along this many leading eigenvectors of
        each collection (``None``: all); the GPU kernels scan all of them.
    device : {"cpu", "cuda", "auto", "warp-cpu"}
        Where CHOP's cut scans run: ``"cpu"`` is the numpy reference,
        ``"cuda"`` the warp kernels on the GPU, ``"auto"`` the GPU when warp sees
        one and numpy otherwise, ``"warp-cpu"`` the same warp kernels on warp's
        CPU device (for testing them without a GPU).
    n_jobs : int or None
        Threads for the k-nearest-neighbour queries (scikit-learn's convention:
        ``None`` is 1, ``-1`` every core).
    progress : callable or None
        Called as ``progress(stage, done, total)`` during long fits.
    """

    _stream_decomposition = False  # True while partial_fit's store is being decomposed

    def __init__(self, epsilon=None, *, min_piece_size=None, min_cluster_size=None, n_neighbors=10,
                 n_reassign=5, link=True, families=FAMILIES, max_pieces=4096, max_points=None,
                 rechop_fraction=0.25, max_scan_axes=8, device="cpu", n_jobs=None, progress=None):
        self.epsilon = epsilon
        self.min_piece_size = min_piece_size
        self.min_cluster_size = min_cluster_size
        self.n_neighbors = n_neighbors
        self.n_reassign = n_reassign
        self.link = link
        self.families = families
        self.max_pieces = max_pieces
        self.max_points = max_points
        self.rechop_fraction = rechop_fraction
        self.max_scan_axes = max_scan_axes
        self.device = device
        self.n_jobs = n_jobs
        self.progress = progress

    # ---------------------------------------------------------------- sklearn plumbing
    @classmethod
    def _param_names(cls):
        sig = inspect.signature(cls.__init__)
        return [p for p in sig.parameters if p != "self"]

    def get_params(self, deep=True):
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params):
        valid = set(self._param_names())
        for key, value in params.items():
            if key not in valid:
                raise ValueError(f"invalid parameter {key!r} for PCD; valid: {sorted(valid)}")
            setattr(self, key, value)
        return self

    def __repr__(self):
        default = PCD.__new__(PCD)
        PCD.__init__(default)
        changed = {k: v for k, v in self.get_params().items()
                   if not (np.array_equal(v, getattr(default, k)) if isinstance(v, np.ndarray)
                           else v == getattr(default, k))}
        return "PCD(" + ", ".join(f"{k}={v!r}" for k, v in changed.items()) + ")"

    def _report(self, stage, done, total):
        if self.progress is not None:
            self.progress(stage, done, total)

    def _check_params(self):
        self._workers()
        if self.n_neighbors is None or int(self.n_neighbors) < 1:
            raise ValueError(f"n_neighbors must be a positive integer; got {self.n_neighbors!r}")
        if int(self.n_reassign) < 0:
            raise ValueError(f"n_reassign must be >= 0; got {self.n_reassign!r}")
        for f in self.families:
            if f not in FAMILIES:
                raise ValueError(f"unknown covariance family {f!r}; expected a subset of {FAMILIES}")
        if not self.families:
            raise ValueError("families must name at least one covariance family")
        if self.device not in ("cpu", "cuda", "auto", "warp-cpu"):
            raise ValueError(f"device must be 'cpu', 'cuda', 'auto' or 'warp-cpu'; got {self.device!r}")
        if int(self.max_pieces) < 1:
            raise ValueError(f"max_pieces must be >= 1; got {self.max_pieces!r}")

    def _resolve_epsilon(self, X):
        base = default_epsilon(X)
        if self.epsilon is None:
            return base
        eps = np.asarray(self.epsilon, dtype=np.float64)
        if eps.ndim == 0:
            if not np.isfinite(eps) or eps <= 0:
                raise ValueError(f"epsilon must be positive and finite; got {self.epsilon!r}")
            return np.full(X.shape[1], float(eps))
        if eps.shape != (X.shape[1],):
            raise ValueError(f"epsilon must be a scalar or have shape ({X.shape[1]},); got {eps.shape}")
        if not np.all(np.isfinite(eps)) or (eps <= 0).any():
            raise ValueError("epsilon must be positive and finite in every dimension")
        return eps.copy()

    # ---------------------------------------------------------------- fit
    def fit(self, X, y=None, sample_weight=None, point_scatter=None):
        """Decompose ``X`` (n_samples, n_features), optionally weighted.

        ``point_scatter`` (n, d, d): each weighted point's own scatter about its
        mean, for points that stand for several raw points; (n, d) gives only its
        diagonal (what a ``PointStore(scatter="diagonal")`` keeps).
        """
        self._check_params()
        X, w, S = validate_points(X, sample_weight, point_scatter)
        n, d = X.shape
        self.__dict__.pop("_stream", None)  # fit starts over (a later partial_fit starts a new stream)
        positive = w > 0
        if positive.sum() < 2:
            raise ValueError(f"X has {int(positive.sum())} point(s) with positive weight; at least 2 are needed")
        self.n_features_in_ = d
        self.epsilon_ = self._resolve_epsilon(X)
        self.center_ = (w @ X) / w.sum()
        Z = (X - self.center_) / self.epsilon_
        Sz = None if S is None else scatter_scaled(S, self.epsilon_)
        N = float(w.sum())
        m_min = float(self.min_piece_size) if self.min_piece_size is not None else float(max(d + 2, 8))
        if m_min <= 0:
            raise ValueError(f"min_piece_size must be positive; got {self.min_piece_size!r}")
        self.min_piece_size_ = m_min
        history: list[Step] = []

        try:
            piece_of, pieces = self._pieces_for(Z, w, Sz, N, m_min, history)
            self._finish(Z, w, Sz, N, m_min, piece_of, pieces, history)
        finally:
            self._knn_memo = None  # the graph of this fit's points only
        return self

    def _pieces_for(self, Z, w, S, N, m_min, history):
        """CHOP, hard reassignment and fragment repair of one point set."""
        # On a device the host's share of CHOP is many small eigen-decompositions and products
        # per node, which a multi-threaded BLAS slows: a 1M x 16 fit's CHOP on the 16-core
        # H200 host took 6.56 s, 3.92 s with OPENBLAS_NUM_THREADS=1 (session 10).
        with single_threaded_blas() if self._warp_target() is not None else nullcontext():
            piece_of = self._chop(Z, w, S, N, m_min, history)
        neighbors, _ = self._knn(Z, w)
        piece_of, pieces = self._reassign(Z, w, S, N, m_min, piece_of, neighbors, history)
        return self._repair(Z, w, S, N, piece_of, pieces, neighbors, history)

    def _finish(self, Z, w, S, N, m_min, piece_of, pieces, history):
        """Link the pieces into collections and store the fitted attributes."""
        self._report("knn graph", 0, 1)
        neighbors, distances = self._knn(Z, w)
        self._report("knn graph", 1, 1)
        if self.link and len(pieces) > 1:
            # The stages return new piece lists; each replaces the old one in place, so the
            # caller's reference does not keep the earlier pieces' d x d statistics alive
            # through the rest of the fit.
            piece_of, pieces[:] = self._dissolve_light(Z, w, S, N, piece_of, pieces, neighbors, history)
            piece_of, pieces[:] = self._connect(Z, w, S, N, piece_of, pieces, neighbors, history)
            collection_of_piece = self._link(Z, w, N, piece_of, pieces, neighbors, distances, m_min, history, S)
        else:
            collection_of_piece = np.arange(len(pieces))
        self._store(Z, w, S, N, piece_of, pieces, collection_of_piece, history)

    # ---------------------------------------------------------------- streaming
    def partial_fit(self, X, y=None, sample_weight=None):
        """Add a batch of points to a bounded, incrementally decomposed store.

        Points are compressed into a :class:`PointStore` of at most
        ``max_points`` weighted points (the two Ward-closest points merge into
        one carrying the sum of their statistics) in chunks of ``STREAM_CHUNK``
        (64) points; raw points wait in a buffer of fewer than ``STREAM_BUFFER``
        (256) points (the store takes whole chunks of it at once), which any read
        empties first. The stream's first
        ``STREAM_RESOLUTION_POINTS`` (64) points fix the resolution (``epsilon``,
        or the default derived from them) and the centre, however the stream is
        batched. The decomposition is
        lazy: it is brought up to date when a fitted attribute (``labels_``,
        ``n_clusters_``, ...) or :meth:`predict` is next read, as one update for
        all batches since the last read. The first update, and every one after
        the total weight grew by ``rechop_fraction`` since the last full one,
        decomposes the whole store; in between, each new stored point joins the
        piece that codes it shortest, a collection is re-decomposed (CHOP,
        reassignment, repair on its own stored points) only once the weight it
        gained since its last decomposition reaches ``rechop_fraction`` of its
        weight then, and links are re-evaluated among neighbouring pieces.
        ``labels_`` are those of the stored points; ``n_stored_points_``
        (current after every call) counts the store's points, not those
        waiting in the buffer.
        """
        # One-point batches are common: the per-call checks are kept lean after
        # the first call (unweighted, finite, same width) and the parameters that
        # only the decomposition uses are checked when it runs.
        st = self.__dict__.get("_stream")
        if (st is not None and sample_weight is None and type(X) is np.ndarray and X.dtype is _FLOAT64
                and X.shape == (1, st["d"])):
            # one float64 row (a robot's step): its values wait as a Python row, which is also the copy the
            # buffer needs; consecutive rows share one list, made an array when the buffer is compressed
            row = X.tolist()[0]
            if all(map(math.isfinite, row)):
                buf = st["buffer"]
                if buf and type(buf[-1][0]) is list:
                    buf[-1][0].append(row)
                else:
                    buf.append(([row], None))
                st["n_buffered"] += 1
                if st["n_buffered"] >= STREAM_BUFFER:
                    self._stream_compress(everything=False)
                return self._stream_pending(st)
        Xc = _unit_weight_rows(X, st["d"]) if (sample_weight is None and st is not None) else None
        if Xc is None:
            if st is None:
                self._check_params()
            X, w, _ = validate_points(X, sample_weight)
            d = X.shape[1]
            if st is not None and d != st["d"]:
                raise ValueError(f"X has {d} features; this PCD was fed {st['d']} so far")
            if st is None:
                if self.max_points is None or int(self.max_points) < 2:
                    raise ValueError(f"partial_fit needs max_points >= 2 (the memory cap); got {self.max_points!r}")
                self.n_features_in_ = d
                self.n_stored_points_ = 0
                # "published": fitted attributes may be set (by an earlier fit) and go stale now
                self._stream = st = {"store": None, "buffer": [], "n_buffered": 0, "published": True, "d": d,
                                     "piece_of_id": {}, "pieces": [], "base": []}
        else:
            X, w = Xc, None  # unit weights, made when the buffer is compressed
        st["buffer"].append((X, w))
        st["n_buffered"] += len(X)
        if st["n_buffered"] >= STREAM_BUFFER:
            self._stream_compress(everything=False)
        else:  # held past this call: a copy (the caller may reuse its array)
            st["buffer"][-1] = (X.copy(), None if w is None else w.copy())
        return self._stream_pending(st)

    def _stream_pending(self, st):
        # Lazy: the decomposition is brought up to date when a fitted attribute
        # (labels_, predict, ...) is next read, as one update for every batch
        # since the last read (the same schedule, so a reader after every batch
        # sees what an eager update would give).
        if st.get("published"):
            for name in _STREAM_PUBLISHED:
                self.__dict__.pop(name, None)
            st["published"] = False
        st["pending"] = True
        return self

    def _stream_compress(self, everything=True):
        """Move the buffered raw points into the store (created on the first call:
        the resolution and centre come from the first of these points).

        The store compresses them ``STREAM_CHUNK`` at a time; ``everything=False``
        (a full buffer) leaves the points past the last whole chunk buffered, so
        the store sees the same chunks however the stream is batched.
        """
        from .store import PointStore

        st = self._stream
        if not st["buffer"]:
            return
        # runs of one-row batches wait as lists of rows (partial_fit's lean path)
        st["buffer"] = [(np.array(x, dtype=np.float64), None) if type(x) is list else (x, w) for x, w in st["buffer"]]
        if len(st["buffer"]) == 1:
            X, w = st["buffer"][0]
        else:
            X = np.concatenate([x for x, _ in st["buffer"]])
            w = (np.concatenate([np.ones(len(x)) if v is None else v for x, v in st["buffer"]])
                 if any(v is not None for _, v in st["buffer"]) else None)
        take = len(X) if everything else len(X) - len(X) % STREAM_CHUNK
        rest = [] if take == len(X) else [(X[take:].copy(), None if w is None else w[take:].copy())]
        X, w = X[:take], None if w is None else w[:take]
        if st["store"] is None:
            d = X.shape[1]
            first = X[:STREAM_RESOLUTION_POINTS]
            wf = np.ones(len(first)) if w is None else w[:STREAM_RESOLUTION_POINTS]
            # (the default resolution computed as default_epsilon would, faster)
            self.epsilon_ = _stream_epsilon(first) if self.epsilon is None else self._resolve_epsilon(first)
            self.center_ = (wf @ first) / wf.sum() if wf.sum() > 0 else first.mean(axis=0)
            self.min_piece_size_ = (float(self.min_piece_size) if self.min_piece_size is not None
                                    else float(max(d + 2, 8)))
            st["store"] = PointStore(d, int(self.max_points), resolution=self.epsilon_, chunk_size=STREAM_CHUNK)
            # the store's float32 origin is the mean of its first add: the first chunk
            st["store"].add(X[:STREAM_CHUNK], None if w is None else w[:STREAM_CHUNK])
            X, w = X[STREAM_CHUNK:], None if w is None else w[STREAM_CHUNK:]
        if len(X):
            # one add for the whole buffer: the store's fixed costs per call (checks,
            # the one-thread BLAS limit, ~0.26 ms) are paid once per buffer, not per chunk
            st["store"].add(X, w)
        st["buffer"], st["n_buffered"] = rest, sum(len(x) for x, _ in rest)
        self.n_stored_points_ = st["store"].n_points

    def __getattr__(self, name):
        # Only reached for attributes that are not set: a stream's fitted
        # attributes while its decomposition is pending (and its resolution
        # while its first points are still buffered).
        st = self.__dict__.get("_stream")
        if name in _STREAM_PUBLISHED and st is not None and st.get("pending"):
            self._stream_flush()
            return getattr(self, name)
        if name in _STREAM_RESOLUTION and st is not None and st["store"] is None and st["buffer"]:
            self._stream_compress()
            return getattr(self, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _stream_flush(self):
        """Bring the stream's decomposition up to date with its store."""
        st = self._stream
        self._check_params()  # partial_fit checks them on a stream's first call only
        self._stream_compress()
        st["pending"] = False
        if st["store"] is None:
            return  # nothing but zero weights seen
        self._stream_decomposition = True
        try:
            # A store holds at most max_points points: its matrices are small, and a
            # multi-threaded OpenBLAS spends far longer waking threads than computing
            # (a 30 x 30 eigh: 15 ms on two threads of the shared 2-core box, 0.2 ms on one).
            with single_threaded_blas():
                self._stream_update()
            st["published"] = True
        except BaseException:
            st["pending"] = True
            raise
        finally:
            self._knn_memo = None
            self._stream_decomposition = False

    def _stream_update(self):
        st = self._stream
        store = st["store"]
        changes = store.pop_changed()
        for i in changes.removed_ids:
            st["piece_of_id"].pop(int(i), None)
        Z = (np.asarray(store.means_) - self.center_) / self.epsilon_
        w = np.asarray(store.weights_, dtype=np.float64)
        S = scatter_scaled(np.asarray(store.scatters_), self.epsilon_)
        ids = np.asarray(store.ids_)
        N = float(w.sum())
        m_min = self.min_piece_size_
        self.n_stored_points_ = len(ids)
        self.n_refits_ = st.get("n_refits", 0)
        if len(ids) < 2:
            return
        # Steps of this update only (the published history_ comes from the last
        # relink): a stream's steps kept across updates grew without bound.
        history: list[Step] = []
        if not st["pieces"] or N >= (1.0 + self.rechop_fraction) * st.get("full_weight", np.inf):
            # The whole store is re-decomposed each time the total weight has grown
            # by rechop_fraction (a geometric schedule: O(log n) times in a stream
            # of n points); in between only the collections that grew are.
            if w.sum() < 2 * m_min:
                return  # too little seen to decompose
            piece_of, pieces = self._pieces_for(Z, w, S, N, m_min, history)
            self._stream_set(ids, Z, w, S, N, piece_of, pieces, dirty=None)
            st["full_weight"] = N
            return
        # New stored points (observations and merge results) join their best piece.
        fresh = changes.indices
        pieces = st["pieces"]
        if len(fresh):
            codes = np.stack([self._codes(Z[fresh], w[fresh], S[fresh], p, N) for p in pieces], axis=1)
            best = np.argmin(codes, axis=1)
            for i, p in zip(ids[fresh], best):
                st["piece_of_id"][int(i)] = int(p)
        piece_of = np.array([st["piece_of_id"][int(i)] for i in ids], dtype=np.int64)
        coll = st["collection_of_piece"]
        # Weight a collection gained since its last decomposition (merges inside
        # the store move no weight between collections, so they do not count).
        now = np.bincount(coll[piece_of], weights=w, minlength=coll.max() + 1)
        base = np.bincount(coll, weights=st["base"], minlength=coll.max() + 1)
        dirty = np.flatnonzero(now - base >= self.rechop_fraction * np.maximum(base, 1e-300))
        # Piece statistics follow their points exactly, re-chopped or not.
        new_pieces, new_piece_of = [], np.full(len(ids), -1, dtype=np.int64)
        kept_coll, kept_base = [], []
        dirty_set = set(int(c) for c in dirty)
        for p in range(len(pieces)):
            if int(coll[p]) in dirty_set:
                continue
            idx = np.flatnonzero(piece_of == p)
            if len(idx) == 0:
                continue
            W, mean, cov = weighted_stats(Z[idx], w[idx], S[idx])
            new_piece_of[idx] = len(new_pieces)
            new_pieces.append(Piece(W, mean, cov, pieces[p].family, pieces[p].basis))
            kept_coll.append(coll[p])
            kept_base.append(st["base"][p])
        for c in dirty:
            idx = np.flatnonzero(coll[piece_of] == c)
            if len(idx) == 0:
                continue
            if w[idx].sum() < 2 * m_min or len(idx) < 2:
                sub_of = np.zeros(len(idx), dtype=np.int64)
                sub = self._fit_pieces(Z[idx], w[idx], S[idx], N, sub_of)
            else:
                sub_of, sub = self._pieces_for(Z[idx], w[idx], S[idx], N, m_min, history)
            new_piece_of[idx] = len(new_pieces) + sub_of
            new_pieces.extend(sub)
        if len(dirty) == 0:
            # nothing re-chopped: pieces keep their collections, only statistics moved
            st["pieces"] = new_pieces
            st["collection_of_piece"] = self._relabel(np.array(kept_coll, dtype=np.int64))
            st["base"] = np.array(kept_base)
            self._stream_publish(ids, Z, w, S, N, new_piece_of, new_pieces, st["collection_of_piece"])
            return
        self._stream_set(ids, Z, w, S, N, new_piece_of, new_pieces, dirty)

    def _stream_set(self, ids, Z, w, S, N, piece_of, pieces, dirty):
        """Relink all pieces after a (re-)decomposition and reset the gain counters."""
        st = self._stream
        history: list[Step] = []
        self._finish(Z, w, S, N, self.min_piece_size_, piece_of, pieces, history)
        st["pieces"] = list(self._pieces)
        st["piece_of_id"] = {int(i): int(p) for i, p in zip(ids, self.piece_labels_)}
        st["collection_of_piece"] = self.piece_collection_.copy()
        st["base"] = np.array([p.weight for p in st["pieces"]])
        st["n_refits"] = st.get("n_refits", 0) + 1
        self.n_refits_ = st["n_refits"]

    def _stream_publish(self, ids, Z, w, S, N, piece_of, pieces, collection_of_piece):
        """Fitted attributes from the current pieces, without relinking."""
        self._store(Z, w, S, N, piece_of, pieces, collection_of_piece, [], exact_dl=False)
        self._stream["piece_of_id"] = {int(i): int(p) for i, p in zip(ids, piece_of)}

    def fit_predict(self, X, y=None, sample_weight=None, point_scatter=None):
        return self.fit(X, sample_weight=sample_weight, point_scatter=point_scatter).labels_

    # ---------------------------------------------------------------- CHOP
    def _node_stats(self, node, Z, w, S, families, N, parent=None, sibling=None):
        idx = node.idx
        if parent is None:
            if len(idx) == len(Z):  # the root of a set with no zero weights: every row, no gathered copy
                node.W, node.mean, node.cov = weighted_stats(Z, w, S)
            else:
                node.W, node.mean, node.cov = weighted_stats(Z[idx], w[idx], None if S is None else S[idx])
        else:
            # parallel-axis theorem about the parent's mean: M_parent = M_node + W_node δ_node δ_nodeᵀ
            # + M_sibling + W_sibling δ_sibling δ_siblingᵀ, with δ = mean − parent mean
            W = parent.W - sibling.W
            if not W > 1e-9 * parent.W:  # the node holds (almost) nothing: no cancellation to trust
                node.W, node.mean, node.cov = weighted_stats(Z[idx], w[idx], None if S is None else S[idx])
            else:
                ds = sibling.mean - parent.mean
                dn = -(sibling.W / W) * ds
                M = parent.W * parent.cov - sibling.W * sibling.cov - sibling.W * np.outer(ds, ds) - W * np.outer(dn, dn)
                node.W, node.mean, node.cov = W, parent.mean + dn, 0.5 * (M + M.T) / W
        _, node.family = best_family(node.W, node.cov, N, families, node.parent_basis)

    @staticmethod
    def _node_axes(node):
        """The node's eigenvectors, decreasing eigenvalue order; computed only for nodes
        that are scanned (leaves never need them: half the eigendecompositions and
        half the (d, d) arrays of a deep tree in high d)."""
        if node.V is None:
            _, V = np.linalg.eigh(node.cov)
            node.V = V[:, ::-1]
        return node.V

    def _node_exact_dl(self, node, Z, w, S, N, params=None):
        piece = Piece(node.W, node.mean, node.cov, node.family, node.parent_basis)
        return self._exact_piece_dl(piece, Z, w, S, N, node.idx, params)

    def _exact_piece_dl(self, piece, Z, w, S, N, idx=None, params=None):
        """Exact DL of the piece coding its points (rows ``idx`` of Z, w, S; all rows if None);
        ``params``: the piece's ``code_params()`` if already computed."""
        V, lam = piece.code_params() if params is None else params
        if lam.min() >= MOMENT_CODE_MIN_VAR:
            # wide along every axis: the exact code follows from the piece's moments
            # (the piece's covariance already holds the points' own scatter); the
            # points are not even gathered
            Q = piece.weight * variances_along(piece.cov, V)
            data = moment_code_bits(piece.weight, Q, lam)
        else:
            Zp, wp = (Z, w) if idx is None else (Z[idx], w[idx])
            Sp = S if S is None or idx is None else S[idx]
            Y = (Zp - piece.mean) @ V
            sdiag = None if Sp is None else scatter_in_axes(Sp, V)
            data = float(exact_point_codes(Y, lam, sdiag, wp).sum())
        d = len(piece.mean)
        return data + float(model_dl(piece.weight, N, d, piece.family)) + float(membership_dl(piece.weight, N))

    def _cut_scanner(self):
        """The cut scan for this fit: numpy, or the warp kernels on a device.

        The numpy scan looks along the ``max_scan_axes`` leading eigenvectors
        only (its cost grows as d² per axis); the warp kernels scan them all.
        """
        if self.device == "cpu":
            return lambda *a, **k: cut_scan(*a, n_axes=self.max_scan_axes, **k)
        from .backend import resolve_device
        target = "cpu" if self.device == "warp-cpu" else resolve_device(self.device)
        if self.device == "auto" and target == "cpu":
            return lambda *a, **k: cut_scan(*a, n_axes=self.max_scan_axes, **k)
        from .warp_cutscan import warp_cut_scan
        return lambda *a, **k: warp_cut_scan(*a, device=target, **k)

    def _chop(self, Z, w, S, N, m_min, history):
        n, d = Z.shape
        scan = self._cut_scanner()
        families = tuple(self.families)
        grow_floor = max(2.0 * m_min, N / float(self.max_pieces))
        # A balanced tree down to pieces of m_min is log2(N / m_min) deep; cuts that
        # peel thin slivers off a collection's edge go deeper without finding structure.
        max_depth = int(np.ceil(DEPTH_FACTOR * np.log2(max(N / m_min, 2.0)))) + 4
        root = _Node(idx=np.flatnonzero(w > 0), depth=0, parent_basis=None)
        self._node_stats(root, Z, w, S, families, N)
        # The prune runs as the tree grows: a node is decided as soon as its whole subtree
        # is, which gives the decisions of a bottom-up pass (each depends on its subtree
        # only) while a pruned subtree's (d, d) statistics are freed at once instead of
        # all of them being held until the tree is complete.
        parent_of = {}
        n_nodes = 1
        frontier = [root]
        # On a warp device a level is projected, scanned and split there, from the points
        # uploaded once (`_grow_level_on_device`); the loop below is the numpy reference.
        device_level = self._warp_target()
        level = 0
        while frontier:
            self._report("chop", level, None)
            splittable = [nd for nd in frontier
                          if nd.W >= grow_floor and len(nd.idx) >= 2 and nd.depth < max_depth]
            finished = [nd for nd in frontier
                        if not (nd.W >= grow_floor and len(nd.idx) >= 2 and nd.depth < max_depth)]
            next_frontier = []
            if splittable and device_level is not None:
                n_nodes += self._grow_level_on_device(splittable, Z, w, S, N, m_min, families, device_level,
                                                      finished, next_frontier, parent_of)
            elif splittable:
                # Project each collection onto its eigenvectors; scan all at once.
                Ys, offsets, sdiags = [], [0], []
                for nd in splittable:
                    Ys.append((Z[nd.idx] - nd.mean) @ self._node_axes(nd))
                    if S is not None:
                        sdiags.append(scatter_in_axes(S[nd.idx], nd.V))
                    offsets.append(offsets[-1] + len(nd.idx))
                Y = np.concatenate(Ys)
                res = scan(Y, np.concatenate([w[nd.idx] for nd in splittable]), np.asarray(offsets),
                               N, m_min, np.concatenate(sdiags) if S is not None else None)
                for j, nd in enumerate(splittable):
                    k = int(np.argmin(res.cost[j]))
                    if not np.isfinite(res.cost[j, k]):
                        nd.V = None  # a leaf: its axes are not needed again
                        finished.append(nd)
                        continue
                    t = float(res.threshold[j, k])
                    y = Ys[j][:, k]
                    left, right = nd.idx[y <= t], nd.idx[y > t]
                    nd.cut = (k, t)
                    kids = [_Node(idx=part, depth=nd.depth + 1, parent_basis=nd.V) for part in (left, right)]
                    small = 0 if len(left) <= len(right) else 1
                    self._node_stats(kids[small], Z, w, S, families, N)
                    # Where the cut peels a sliver off a big node, the rest's statistics are
                    # the node's minus the sliver's: the cost of the sliver only. (Not for
                    # balanced cuts: there the difference of large moments could cancel.)
                    sliver = len(kids[small].idx) * SLIVER_RATIO <= len(nd.idx)
                    self._node_stats(kids[1 - small], Z, w, S, families, N,
                                     parent=nd if sliver else None, sibling=kids[small])
                    n_nodes += 2
                    self._attach_children(nd, kids, parent_of, next_frontier, Z, w, S, N)
                del Ys, Y, res
            leaf_params = code_params_of([self._as_piece(nd) for nd in finished])  # one stacked eigh
            for nd, params in zip(finished, leaf_params):
                nd.leaf_dl = self._node_exact_dl(nd, Z, w, S, N, params)
                nd.best_dl = nd.leaf_dl
                nd.decided = True
            # Decide every ancestor whose subtree is now complete, a generation at a time: the
            # nodes of one wave have disjoint subtrees, so their soft splits go to the device
            # together (each decision depends on its own subtree alone: the same tree as one
            # node at a time).
            wave = self._ready_parents(finished, parent_of)
            while wave:
                self._decide_splits(wave, Z, w, S, N, parent_of)
                wave = self._ready_parents(wave, parent_of)
            frontier = next_frontier
            level += 1
        piece_of = np.full(n, -1, dtype=np.int64)
        count = 0
        stack = [root]
        while stack:
            nd = stack.pop()
            if nd.children is not None and nd.keep_split:
                axis = nd.cut_axis
                history.append(Step("chop", {
                    "depth": nd.depth, "weight": nd.W, "axis": nd.cut[0],
                    # the cut plane in input coordinates: normal·x = offset
                    "normal": axis / self.epsilon_,
                    "offset": float(nd.cut[1] + nd.mean @ axis + (self.center_ / self.epsilon_) @ axis),
                    "dl_before": nd.leaf_dl, "dl_after": nd.best_dl,
                    "members": nd.idx.astype(np.int64, copy=False),  # (a device level's rows are int32)
                }))
                stack.extend(nd.children[::-1])
            else:
                piece_of[nd.idx] = count
                count += 1
        self.chop_tree_size_ = n_nodes
        return piece_of

    def _grow_level_on_device(self, splittable, Z, w, S, N, m_min, families, target, finished, next_frontier,
                              parent_of):
        """One CHOP level on a warp device: every splittable node's rows projected onto its
        eigenvectors, scanned, cut and their children's statistics computed there
        (`warp_cutscan.warp_level_scan`, `DeviceLevel.split`), from the points kept on the
        device for the whole fit: per level the row indices and the nodes' means and axes go
        up, the children's rows (int32) and statistics come down. The same cuts and children
        as the numpy loop (to rounding: projections and sums in another order). Appends the
        leaves to ``finished`` and the children to ``next_frontier``; returns the nodes made."""
        from . import warp_mixture
        from .warp_cutscan import warp_level_scan

        Xd, wd, Sd = warp_mixture.resident_points(Z, w, S, device=target)
        todo = [i for i, nd in enumerate(splittable) if nd.V is None]
        if todo:  # the levels' eigendecompositions in one batched call
            _, V = np.linalg.eigh(np.array([splittable[i].cov for i in todo]))
            for i, V_i in zip(todo, V):
                splittable[i].V = V_i[:, ::-1]
        sizes = np.array([len(nd.idx) for nd in splittable])
        offsets = np.concatenate(([0], np.cumsum(sizes)))
        level = warp_level_scan(Xd, np.concatenate([nd.idx for nd in splittable]), offsets,
                                np.array([nd.mean for nd in splittable]), np.array([nd.V for nd in splittable]),
                                wd, N, m_min, scatter=Sd, device=target)
        cost, threshold = level.result.cost, level.result.threshold
        best = np.argmin(cost, axis=1)
        at = np.arange(len(splittable))
        cut = np.isfinite(cost[at, best])
        rows, n_low, weight, mean, cov = level.split(np.where(cut, best, -1), np.where(cut, threshold[at, best], 0.0))
        split_nodes = []
        for j, nd in enumerate(splittable):
            if not cut[j]:
                nd.V = None  # a leaf: its axes are not needed again
                finished.append(nd)
                continue
            lo, mid, hi = offsets[j], offsets[j] + n_low[j], offsets[j + 1]
            nd.cut = (int(best[j]), float(threshold[j, best[j]]))
            kids = []
            for c, part in ((2 * j, rows[lo:mid]), (2 * j + 1, rows[mid:hi])):
                kid = _Node(idx=part, depth=nd.depth + 1, parent_basis=nd.V)
                kid.W, kid.mean, kid.cov = float(weight[c]), mean[c], cov[c]
                kids.append(kid)
            split_nodes.append((j, nd, kids))
        if split_nodes:  # every child's covariance family in one stacked call per family
            children = [2 * j + side for j, _, _ in split_nodes for side in (0, 1)]
            names = best_families(weight[children], cov[children], N, families,
                                  np.array([nd.V for _, nd, _ in split_nodes for _ in (0, 1)]))
            params = code_params_of([self._as_piece(nd) for _, nd, _ in split_nodes])
            for q, (_, nd, kids) in enumerate(split_nodes):
                kids[0].family, kids[1].family = names[2 * q], names[2 * q + 1]
                self._attach_children(nd, kids, parent_of, next_frontier, Z, w, S, N, params[q])
        return 2 * len(split_nodes)

    def _attach_children(self, nd, kids, parent_of, next_frontier, Z, w, S, N, params=None):
        """A split node's two children join the tree and the next level's frontier; the node
        keeps only what its decision needs (`_close_split`; ``params``: the node's
        ``code_params()`` if already computed)."""
        nd.children = tuple(kids)
        for kid in kids:
            parent_of[id(kid)] = nd
        next_frontier.extend(kids)
        self._close_split(nd, Z, w, S, N, params)

    def _as_piece(self, nd):
        return Piece(nd.W, nd.mean, nd.cov, nd.family, nd.parent_basis)

    def _close_split(self, nd, Z, w, S, N, params=None):
        """Once a node is split and both children have their statistics, its decision needs
        two numbers of it (its exact code and its closed-form code) and the history the
        cut's axis: compute them now and drop its (d, d) axes. (Its covariance stays while
        its parent is undecided: the parent's soft split may code with it.) A child of the
        diagonal family keeps the axes as its basis; the others drop their reference."""
        # one eigendecomposition for both codes
        V, lam = params = self._as_piece(nd).code_params() if params is None else params
        nd.leaf_dl = self._node_exact_dl(nd, Z, w, S, N, params)
        Q = nd.W * variances_along(nd.cov, V)
        nd.closed_dl = float(nd.W * self._code_offset(nd.W, lam, N) + 0.5 * LOG2E * (Q / lam).sum()
                             + model_dl(nd.W, N, Z.shape[1], nd.family))
        nd.cut_axis = nd.V[:, nd.cut[0]].copy()
        for kid in nd.children:
            if kid.family != "diag":
                kid.parent_basis = None
        nd.V = None

    @staticmethod
    def _ready_parents(nodes, parent_of):
        """The parents of ``nodes`` whose two children are decided (each once, in order)."""
        ready = {}
        for nd in nodes:
            up = parent_of.get(id(nd))
            if up is not None and id(up) not in ready and up.children[0].decided and up.children[1].decided:
                ready[id(up)] = up
        return list(ready.values())

    def _decide_splits(self, nodes, Z, w, S, N, parent_of):
        """Keep a split only where its leaves code shorter than the node (bottom-up: both
        children are decided). What the decision makes unneeded is freed: an unkept split's
        subtree (the node becomes a piece), and a kept split's children's covariances where
        they are kept splits too (only pieces are coded by the ancestors' soft splits)."""
        split_dl = [nd.children[0].best_dl + nd.children[1].best_dl for nd in nodes]
        # A split is also kept where the two children, as a mixture, code
        # the node's points shorter than one Gaussian: overlapping
        # Gaussians (or a uniform-looking region) are not one Gaussian
        # even where no hard cut pays its membership bits (pcd.md §4).
        unsure = [nd for nd, dl in zip(nodes, split_dl) if not dl < nd.leaf_dl]
        gains = dict(zip(map(id, unsure), self._soft_split_gains(unsure, Z, w, S, N)))
        for nd, dl in zip(nodes, split_dl):
            nd.keep_split = dl < nd.leaf_dl or gains[id(nd)] > 0
            nd.best_dl = min(dl, nd.leaf_dl)
            nd.decided = True
            for kid in nd.children:
                del parent_of[id(kid)]
            if nd.keep_split:
                for kid in nd.children:
                    if kid.children is not None:
                        kid.cov = None
            else:
                nd.children = None

    @staticmethod
    def _kept_leaves(nd, limit):
        """Leaves of the subtree as pruned so far (None past ``limit`` leaves)."""
        out, stack = [], [nd]
        while stack:
            x = stack.pop()
            if x.children is not None and (x is nd or x.keep_split):
                stack.extend(x.children)
            else:
                out.append(x)
                if len(out) > limit:
                    return None
        return out

    def _soft_split_gains(self, nodes, Z, w, S, N, limit=64):
        """Bits saved by coding each node's points with the leaves below it as a mixture
        (its two children alone when the subtree has more than ``limit`` leaves)."""
        gains = [0.0] * len(nodes)
        on_device = []
        target = self._warp_target()
        min_device_codes = _mixture_min_codes() if target is not None else math.inf
        for i, nd in enumerate(nodes):
            idx = nd.idx
            leaves = self._kept_leaves(nd, limit) or list(nd.children)
            parts = [self._as_piece(x) for x in leaves]
            # nd.closed_dl: the node's own closed-form code summed over its points (from its moments)
            if len(idx) * len(parts) >= min_device_codes:
                # the node as row indices into the decomposition's points, which the device keeps:
                # no host gather and upload of its rows (smaller nodes: numpy, below)
                on_device.append((i, idx, parts))
                continue
            Zs, ws = Z[idx], w[idx]
            Ss = None if S is None else S[idx]
            # Most nodes are small: their (rows x d) @ (d x pieces) products are over before a
            # multi-threaded BLAS has woken its threads (the soft splits of a 50k x 16 fit on the
            # loaded 2-core box: 4.39 -> 3.89 s).
            with single_threaded_blas() if len(idx) < SMALL_GEMM_ROWS else nullcontext():
                gains[i] = nd.closed_dl - self._mixture_dl(Zs, ws, Ss, parts, N)
        if on_device:
            from . import warp_mixture
            points = warp_mixture.resident_points(Z, w, S, device=target)
            dls = self._mixture_dls_on_device(points, [(idx, parts) for _, idx, parts in on_device], N, target)
            for (i, _, _), dl in zip(on_device, dls):
                gains[i] = nodes[i].closed_dl - dl
        return gains

    def _mixture_dl(self, Zs, ws, Ss, parts, N, device=None, rows=None):
        """DL of points coded by a mixture of pieces (soft membership), plus the pieces' models.

        ``rows``: the points are these rows of Zs, ws, Ss (then a decomposition's whole
        arrays, which a device fit keeps on the device, so only the indices go up). On a
        warp device (``device``; by default the fit's, as for the cut scans) one kernel
        sums the points' mixture codes (``warp_mixture.mixture_code_sums``: the same sum
        to ~1e-15 relative) unless the node is too small to pay for a launch
        (``warp_mixture.MIN_DEVICE_CODES``); the numpy path below is the reference."""
        d = Zs.shape[1]
        target = self._warp_target(device)
        if target is not None:
            from . import warp_mixture
            if (len(Zs) if rows is None else len(rows)) * len(parts) >= warp_mixture.MIN_DEVICE_CODES:
                points = ((Zs, ws, Ss) if rows is None
                          else warp_mixture.resident_points(Zs, ws, Ss, device=target))
                return self._mixture_dls_on_device(points, [(rows, parts)], N, target)[0]
        if rows is not None:
            Zs, ws, Ss = Zs[rows], ws[rows], None if Ss is None else Ss[rows]
        codes = self._codes_of_parts(Zs, ws, Ss, parts, N)
        lo = codes.min(axis=1)
        soft = lo - np.log2(np.exp2(lo[:, None] - codes).sum(axis=1))
        return float((ws * soft).sum() + sum(float(model_dl(p.weight, N, d, p.family)) for p in parts))

    def _mixture_dls_on_device(self, points, segments, N, target):
        """`_mixture_dl` of several point sets in one kernel launch: ``points`` (Z, w, S), host
        or device arrays; ``segments`` a list of (rows into them, or None for all; the pieces
        coding them). One batched eigendecomposition for every full-family piece, the segments'
        rows and pieces side by side (`warp_mixture.mixture_code_sums` sums each segment apart)."""
        from . import warp_mixture
        d = int(points[0].shape[1])
        parts = [p for _, seg_parts in segments for p in seg_parts]
        params = code_params_of(parts)
        lam = np.array([lam_p for _, lam_p in params])
        code_offsets = [self._code_offset(p.weight, lam_p, N) for p, lam_p in zip(parts, lam)]
        if len(segments) == 1:
            rows, offsets, piece_offsets = segments[0][0], None, None
        else:
            n = int(points[0].shape[0])
            rows_list = [np.arange(n) if r is None else np.asarray(r) for r, _ in segments]
            rows = np.concatenate(rows_list)
            offsets = np.concatenate(([0], np.cumsum([len(r) for r in rows_list])))
            piece_offsets = np.concatenate(([0], np.cumsum([len(seg_parts) for _, seg_parts in segments])))
        data = warp_mixture.mixture_code_sums(
            points[0], points[1], np.array([p.mean for p in parts]), np.array([V_p for V_p, _ in params]),
            lam, code_offsets, points[2], rows=rows, offsets=offsets, piece_offsets=piece_offsets,
            device=target, check=False)
        model_bits = [float(model_dl(p.weight, N, d, p.family)) for p in parts]
        out, at = [], 0
        for j, (_, seg_parts) in enumerate(segments):
            out.append(float(data[j] + sum(model_bits[at:at + len(seg_parts)])))
            at += len(seg_parts)
        return out

    # ---------------------------------------------------------------- kNN graph
    def _workers(self):
        if self.n_jobs is None:
            return 1
        jobs = int(self.n_jobs)
        if jobs == 0 or jobs < -1:
            raise ValueError(f"n_jobs must be None, -1 or a positive integer; got {self.n_jobs!r}")
        return jobs

    def _knn(self, Z, w):
        # One fit asks twice for the graph of the same points (reassignment, then
        # linking); it is the most expensive stage after CHOP at 100k points.
        memo = getattr(self, "_knn_memo", None)
        if memo is not None and memo[0] is Z:
            return memo[1]
        result = knn_graph(Z, self.n_neighbors, device=self.device, workers=self._workers())
        self._knn_memo = (Z, result)
        return result

    # ---------------------------------------------------------------- reassignment
    def _fit_pieces(self, Z, w, S, N, piece_of):
        """One piece per label of ``piece_of`` (None for an empty label)."""
        families = tuple(self.families)
        K = int(piece_of.max()) + 1
        pieces = []
        # each label's rows in increasing order (the same sums as np.flatnonzero(piece_of == p))
        by_label, bounds = _rows_by_label(piece_of, K)
        target = self._warp_target()
        if target is not None and len(Z) >= MIN_DEVICE_STATS_ROWS:
            return self._fit_pieces_on_device(Z, w, S, N, by_label, np.diff(bounds), target)
        for p in range(K):
            idx = by_label[bounds[p]:bounds[p + 1]]
            if len(idx) == 0 or w[idx].sum() <= 0:
                pieces.append(None)
                continue
            W, mean, cov = weighted_stats(Z[idx], w[idx], None if S is None else S[idx])
            _, family = best_family(W, cov, N, families, None)
            pieces.append(Piece(W, mean, cov, family, None))
        return pieces

    def _fit_pieces_on_device(self, Z, w, S, N, by_label, sizes, target):
        """`_fit_pieces` with every label's weight, mean and covariance summed on the device
        (`warp_cutscan.segment_stats` over the points it keeps): only the row order goes up and
        K (d + d^2) numbers come down, instead of K gathers of rows and products on the host
        (2.9 s of a 1M x 16 fit on the GPU host, session 10). The sums are in another order
        than `weighted_stats`' (to ~1e-15 relative)."""
        from . import warp_mixture
        from .backend import warp_device
        from .warp_cutscan import segment_stats
        points = warp_mixture.resident_points(Z, w, S, device=target)
        weight, mean, cov = segment_stats(points[0], points[1], points[2], by_label, sizes, warp_device(target))
        live = np.flatnonzero((sizes > 0) & (weight > 0))
        pieces = [None] * len(sizes)
        for p, family in zip(live, best_families(weight[live], cov[live], N, tuple(self.families), None)):
            pieces[p] = Piece(float(weight[p]), mean[p], cov[p], family, None)
        return pieces

    def _warp_target(self, device=None):
        """The warp device ("cuda" or "cpu") that a fit's device paths run on, or None for numpy."""
        device = self.device if device is None else device
        if device == "cpu":
            return None
        if device == "warp-cpu":
            return "cpu"
        from .backend import resolve_device
        return "cuda" if resolve_device(device) == "cuda" else None  # "auto" without a GPU: numpy

    def _shortest_code(self, Z, w, S, N, rows, cand, pieces, usable, labels=None, neighbors=None):
        """For each point of ``rows``, the piece among its candidates (the row of
        ``cand``) that codes it in the fewest bits; returns (piece, bits), with
        piece -1 and bits inf where no candidate is ``usable``. ``cand`` None: a
        point's candidates are its own label and its neighbours' (``labels`` (n,),
        ``neighbors`` (n, k)), gathered on the device in a device fit
        (``warp_mixture.neighbor_candidates``: no (rows x k + 1) host array per call).

        On a warp device one kernel codes every row against its candidates
        (``warp_mixture.shortest_codes``: the same choices, bits to ~1e-15 relative)
        from the decomposition's points kept on the device, unless there are too few
        codes to pay for a launch; the numpy loop over pieces below is the reference."""
        target = self._warp_target()
        if target is not None and usable.any():
            from . import warp_mixture
            n_codes = len(rows) * (neighbors.shape[1] + 1) if cand is None else cand.size
            if n_codes >= warp_mixture.MIN_DEVICE_CODES:
                stand_in = pieces[int(np.flatnonzero(usable)[0])]  # for empty labels: never usable
                live = [stand_in if p is None else p for p in pieces]
                params = [p.code_params() for p in live]
                lam = np.array([lam_p for _, lam_p in params])
                offsets = np.array([self._code_offset(p.weight, lam_p, N) for p, lam_p in zip(live, lam)])
                points = warp_mixture.resident_points(Z, w, S, device=target)
                everyone = len(rows) == len(Z) and (len(rows) == 0 or (rows[0] == 0 and rows[-1] == len(Z) - 1))
                if cand is None:
                    cand = warp_mixture.neighbor_candidates(labels, neighbors, rows=None if everyone else rows,
                                                            device=target)
                return warp_mixture.shortest_codes(
                    points[0], points[1], np.array([p.mean for p in live]), np.array([V for V, _ in params]),
                    lam, offsets, cand, points[2], usable=np.asarray(usable, bool),
                    rows=None if everyone else np.asarray(rows), device=target, check=False)
        if cand is None:
            cand = np.concatenate([labels[rows, None], labels[neighbors[rows]]], axis=1)
        best = np.full(len(rows), np.inf)
        choice = np.full(len(rows), -1, dtype=np.int64)
        for p in np.unique(cand):
            if not usable[p]:
                continue
            sub = np.flatnonzero((cand == p).any(axis=1))
            r = rows[sub]
            c = self._codes(Z[r], w[r], None if S is None else S[r], pieces[p], N)
            better = c < best[sub]
            best[sub[better]] = c[better]
            choice[sub[better]] = p
        return choice, best

    @staticmethod
    def _code_offset(weight, lam, N):
        """The part of a point's closed-form code that does not depend on the point:
        membership plus the Gaussian's normalisation (bits)."""
        return -np.log2(weight / N) + 0.5 * (len(lam) * LOG2_2PI + np.log2(lam).sum())

    @staticmethod
    def _codes(Zs, ws, Ss, piece, N, params=None):
        """Bits to code each point with ``piece`` (closed form, incl. membership);
        ``params``: the piece's ``code_params()`` if already computed."""
        V, lam = piece.code_params() if params is None else params
        Y = (Zs - piece.mean) @ V
        maha = (Y * Y / lam).sum(axis=1)
        if Ss is not None:
            maha = maha + (scatter_in_axes(Ss, V) / lam).sum(axis=1) / np.maximum(ws, 1e-300)
        return PCD._code_offset(piece.weight, lam, N) + 0.5 * LOG2E * maha

    @staticmethod
    def _codes_of_parts(Zs, ws, Ss, parts, N, max_temp=1 << 22):
        """(n, L): ``_codes`` of the points under each of L pieces, several pieces per pass
        over the points: one product with their axes side by side, about the points'
        centre (the pieces of one node lie around its mean: no cancellation). A pass
        holds at most ``max_temp`` floats (n x pieces x d) besides the result."""
        n, d = Zs.shape
        centre = Zs.mean(axis=0)
        Zc = Zs - centre
        inv_w = 1.0 / np.maximum(ws, 1e-300)
        out = np.empty((n, len(parts)))
        group = max(1, int(max_temp) // max(n * d, 1))
        for g0 in range(0, len(parts), group):
            chunk = parts[g0:g0 + group]
            params = [p.code_params() for p in chunk]
            Vs = np.concatenate([V for V, _ in params], axis=1)  # (d, g·d)
            lam = np.concatenate([lam for _, lam in params])
            shift = np.concatenate([(p.mean - centre) @ V for p, (V, _) in zip(chunk, params)])
            Y = Zc @ Vs
            Y -= shift
            np.square(Y, out=Y)
            Y /= lam
            maha = Y.reshape(n, len(chunk), d).sum(axis=2)
            if Ss is not None:
                sc = Ss @ (Vs * Vs) if Ss.ndim == 2 else np.concatenate(
                    [scatter_in_axes(Ss, V) for V, _ in params], axis=1)
                maha += (sc / lam).reshape(n, len(chunk), d).sum(axis=2) * inv_w[:, None]
            const = np.array([PCD._code_offset(p.weight, lam_p, N) for p, (_, lam_p) in zip(chunk, params)])
            out[:, g0:g0 + len(chunk)] = const + 0.5 * LOG2E * maha
        return out

    def _reassign(self, Z, w, S, N, m_min, piece_of, neighbors, history):
        pieces = self._fit_pieces(Z, w, S, N, piece_of)
        everyone = np.arange(len(Z))
        for it in range(int(self.n_reassign)):
            self._report("reassign", it, int(self.n_reassign))
            # each point's candidates: its piece and its neighbours' (built where the codes are computed)
            usable = np.array([p is not None for p in pieces])
            new, _ = self._shortest_code(Z, w, S, N, everyone, None, pieces, usable, piece_of, neighbors)
            # Pieces left lighter than the minimum dissolve into their neighbours.
            weight = np.bincount(new, weights=w, minlength=len(pieces))
            light = (weight > 0) & (weight < m_min)
            changed = int((new != piece_of).sum())
            if light.any():
                rows = np.flatnonzero(light[new])
                moved, bits = self._shortest_code(Z, w, S, N, rows, None, pieces, usable & ~light, piece_of,
                                                  neighbors)
                # where no neighbouring piece survived, the point keeps its old piece
                new[rows] = np.where(np.isfinite(bits), moved, piece_of[rows])
            piece_of = self._relabel(new)
            pieces = self._fit_pieces(Z, w, S, N, piece_of)
            history.append(Step("reassign", {"round": it, "moved": changed, "pieces": len(pieces)}))
            if changed == 0 and not light.any():
                break
        return piece_of, pieces

    @staticmethod
    def _canonical_collections(collection_of_piece, piece_of):
        """Collections numbered 0, 1, ... in the order of their first point (collections with no
        point after them): the numbering then follows from the partition alone, not from the
        order in which the link hierarchy met near-equal strengths (which rounding in another
        order, e.g. statistics summed on a device, can swap without changing the partition)."""
        coll = PCD._relabel(collection_of_piece)
        C = int(coll.max()) + 1 if len(coll) else 0
        first = np.full(C, len(piece_of), dtype=np.int64)
        if len(piece_of):
            np.minimum.at(first, coll[piece_of], np.arange(len(piece_of)))
        rank = np.empty(C, dtype=np.int64)
        rank[np.lexsort((np.arange(C), first))] = np.arange(C)
        return rank[coll]

    @staticmethod
    def _relabel(labels):
        """Labels renumbered 0, 1, ... in the order of their values (np.unique's inverse)."""
        labels = np.asarray(labels)
        if labels.size and labels.dtype.kind in "iu" and labels.min() >= 0 and labels.max() < 4 * labels.size + 1024:
            # small non-negative ints: a count per value instead of sorting every point
            present = np.bincount(labels) > 0
            return (np.cumsum(present) - 1)[labels].astype(np.int64)
        _, inv = np.unique(labels, return_inverse=True)
        return inv.reshape(-1).astype(np.int64)

    # ---------------------------------------------------------------- MERGE 1: fragment repair
    def _adjacent_pairs(self, piece_of, neighbors):
        a = np.repeat(piece_of, neighbors.shape[1])
        b = piece_of[neighbors.ravel()]
        m = a != b
        lo, hi = np.minimum(a[m], b[m]), np.maximum(a[m], b[m])
        if len(lo) == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
        # one int64 key per pair, in (lo, hi) order (np.unique of rows sorts structured views, slower)
        K = int(hi.max()) + 1
        keys, counts = np.unique(lo.astype(np.int64) * K + hi, return_counts=True)
        return np.stack([keys // K, keys % K], axis=1), counts

    def _piece_cost(self, piece, N):
        d = len(piece.mean)
        lam = family_eigenvalues(piece.cov, piece.family, piece.basis if piece.family == "diag" else None)
        return float(gaussian_data_dl(piece.weight, lam) + model_dl(piece.weight, N, d, piece.family)
                     + membership_dl(piece.weight, N))

    def _union(self, a: Piece, b: Piece, N):
        W = a.weight + b.weight
        mean = (a.weight * a.mean + b.weight * b.mean) / W
        da, db = a.mean - mean, b.mean - mean
        cov = (a.weight * (a.cov + np.outer(da, da)) + b.weight * (b.cov + np.outer(db, db))) / W
        _, family = best_family(W, cov, N, tuple(f for f in self.families if f != "diag"), None)
        return Piece(W, mean, cov, family, None)

    def _repair(self, Z, w, S, N, piece_of, pieces, neighbors, history):
        pairs, _ = self._adjacent_pairs(piece_of, neighbors)
        alive = [p is not None for p in pieces]
        by_piece, bounds = _rows_by_label(piece_of, len(pieces))
        members = {p: by_piece[bounds[p]:bounds[p + 1]] for p in range(len(pieces))}
        version = [0] * len(pieces)
        adj: dict[int, set] = {i: set() for i in range(len(pieces))}
        for i, j in pairs:
            adj[int(i)].add(int(j))
            adj[int(j)].add(int(i))
        heap = []
        d = Z.shape[1]

        target = self._warp_target()

        def deltas_of(pair_list):
            """Bits saved by one Gaussian for the union over each pair as a mixture, and the union.
            On a warp device all pairs' codes in one launch, over the points it keeps (the union
            as one piece is its own mixture: a segment of one piece sums the union's codes)."""
            unions = [self._union(pieces[i], pieces[j], N) for i, j in pair_list]
            rows = [np.concatenate([members[i], members[j]]) for i, j in pair_list]
            if target is not None and sum(map(len, rows)) >= _mixture_min_codes():
                from . import warp_mixture
                points = warp_mixture.resident_points(Z, w, S, device=target)
                dls, segments, held = [], [], 0
                for q, ((i, j), u, idx) in enumerate(zip(pair_list, unions, rows)):
                    segments += [(idx, [u]), (idx, [pieces[i], pieces[j]])]
                    held += 2 * len(idx)
                    if held >= REPAIR_LAUNCH_ROWS or q == len(pair_list) - 1:  # bounded index uploads
                        dls += self._mixture_dls_on_device(points, segments, N, target)
                        segments, held = [], 0
                return [(dls[2 * q] - dls[2 * q + 1], u) for q, u in enumerate(unions)]
            out = []
            for (i, j), u, idx in zip(pair_list, unions, rows):
                Zs, ws = Z[idx], w[idx]
                Ss = None if S is None else S[idx]
                one = float((ws * self._codes(Zs, ws, Ss, u, N)).sum() + model_dl(u.weight, N, d, u.family))
                out.append((one - self._mixture_dl(Zs, ws, Ss, [pieces[i], pieces[j]], N), u))
            return out

        def push(pair_list):
            for (i, j), (delta, _) in zip(pair_list, deltas_of(pair_list)):
                if delta < 0:
                    heapq.heappush(heap, (delta, i, j, version[i], version[j]))

        push([(int(i), int(j)) for i, j in pairs])
        parent = list(range(len(pieces)))
        while heap:
            delta, i, j, vi, vj = heapq.heappop(heap)
            if not (alive[i] and alive[j]) or vi != version[i] or vj != version[j]:
                continue  # stale entry
            u = self._union(pieces[i], pieces[j], N)
            # i absorbs j
            pieces[i] = u
            members[i] = np.concatenate([members[i], members[j]])
            version[i] += 1
            alive[j], pieces[j] = False, None
            parent[j] = i
            adj[i] |= adj[j]
            adj[i] -= {i, j}
            for k in adj[j]:
                adj[k].discard(j)
                if k != i:
                    adj[k].add(i)
            adj[j] = set()
            history.append(Step("repair", {"a": i, "b": j, "dl_delta": float(delta)}))
            push([(min(i, k), max(i, k)) for k in adj[i] if alive[k]])

        def find(x):
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        roots = np.array([find(p) for p in range(len(pieces))])
        piece_of = self._relabel(roots[piece_of])
        pieces = self._fit_pieces(Z, w, S, N, piece_of)
        return piece_of, pieces

    def _dissolve_light(self, Z, w, S, N, piece_of, pieces, neighbors, history):
        """Hand the points of pieces much lighter than the typical piece to the
        neighbouring piece that codes them shortest.

        Such pieces sit where two collections overlap or straggle; kept, they
        would bridge distinct collections in the link hierarchy.

        A stream's store holds lumps of ~N / M raw points each, so its k nearest
        stored points reach ~k·N / M raw points away, across gaps that k raw
        neighbours never cross: a small cluster on its own (sipu/aggregation's
        34-point ones, flame's) was handed to the cluster beside it. There a
        point's candidates are the pieces of the neighbours within k units of
        weight about it, the reach of a batch fit's k neighbours.
        """
        weights = np.array([p.weight for p in pieces])
        light = weights < LIGHT_FRACTION * np.median(weights)
        if not light.any() or light.all():
            return piece_of, pieces
        rows = np.flatnonzero(light[piece_of])
        cand = piece_of[neighbors[rows]]
        if self._stream_decomposition:
            near = self._within_weight(neighbors[rows], w, w[rows], float(neighbors.shape[1]))
            cand = np.where(near, cand, piece_of[rows][:, None])  # a light piece: never a candidate
        choice, bits = self._shortest_code(Z, w, S, N, rows, cand, pieces, ~light)
        moved = np.isfinite(bits)
        piece_of = piece_of.copy()
        piece_of[rows[moved]] = choice[moved]
        history.append(Step("dissolve", {"pieces": int(light.sum()), "moved": int(moved.sum())}))
        piece_of = self._relabel(piece_of)
        return piece_of, self._fit_pieces(Z, w, S, N, piece_of)

    @staticmethod
    def _within_weight(neighbors, w, own, target):
        """Mask (n, k) of the neighbours that lie within ``target`` units of weight about
        their point: the weight nearer than the neighbour, the point's own (``own``)
        included, is below ``target``; the nearest neighbour always is."""
        wn = w[neighbors]
        near = (own[:, None] + np.cumsum(wn, axis=1) - wn) < target
        near[:, 0] = True
        return near

    def _connect(self, Z, w, S, N, piece_of, pieces, neighbors, history, rounds=3):
        """Make every piece one connected region of the k-nearest-neighbour graph.

        Hard reassignment by code length can give a large piece a few points
        across an empty gap (a wide Gaussian codes them shorter than the small
        piece beside them); such a piece then bridges two collections in the
        link hierarchy. Each part of a piece that its own kNN edges do not reach
        from the piece's heaviest part moves, as a whole, to the neighbouring
        piece that codes it shortest.
        """
        n, k = neighbors.shape
        moved_total = 0
        indptr = np.zeros(n + 1, dtype=np.int64)
        target = self._warp_target()
        for _ in range(rounds):
            if target is not None and n >= MIN_DEVICE_GRAPH_ROWS:
                # union-find over the edges on the device (scipy: a float64 copy of the graph, its
                # transpose and a traversal on one core; the same numbering)
                from .warp_graph import piece_components
                n_comp, comp = piece_components(neighbors, piece_of, device=target)
            else:
                # the kNN rows are the graph's rows already: CSR straight from the mask (no COO sort;
                # components are numbered by their first node either way)
                inside = piece_of[:, None] == piece_of[neighbors]
                np.cumsum(inside.sum(axis=1), out=indptr[1:])
                G = csr_matrix((np.ones(int(indptr[-1]), dtype=np.int8), neighbors[inside], indptr), shape=(n, n))
                n_comp, comp = connected_components(G, directed=True, connection="weak")
            if n_comp == len(pieces):
                break  # one component per piece
            # the heaviest component of each piece stays; the others are strays
            cw = np.bincount(comp, weights=w, minlength=n_comp)
            comp_piece = np.empty(n_comp, dtype=np.int64)
            comp_piece[comp] = piece_of  # a component never leaves its piece
            order = np.lexsort((-cw, comp_piece))
            first_piece, first = np.unique(comp_piece[order], return_index=True)
            main = np.full(len(pieces), -1)
            main[first_piece] = order[first]
            stray = main[piece_of] != comp
            if not stray.any():
                break
            new = piece_of.copy()
            usable = np.array([p is not None for p in pieces])
            # each stray component's rows, ascending (a component is stray as a whole): one sort, not a pass
            # over all n rows per component
            stray_rows = np.flatnonzero(stray)
            by_comp = stray_rows[np.argsort(comp[stray_rows], kind="stable")]
            starts = np.flatnonzero(np.diff(comp[by_comp], prepend=-1))
            for rows in np.split(by_comp, starts[1:]):
                own = piece_of[rows[0]]
                cand = np.unique(piece_of[neighbors[rows]])
                cand = cand[(cand != own) & usable[cand]]
                if len(cand) == 0:
                    continue  # an island with no other piece around: it stays
                Ss = None if S is None else S[rows]
                bits = [float((w[rows] * self._codes(Z[rows], w[rows], Ss, pieces[q], N)).sum()) for q in cand]
                new[rows] = cand[int(np.argmin(bits))]
                moved_total += len(rows)
            if np.array_equal(new, piece_of):
                break
            piece_of = self._relabel(new)
            pieces = self._fit_pieces(Z, w, S, N, piece_of)
        if moved_total:
            history.append(Step("connect", {"moved": moved_total, "pieces": len(pieces)}))
        return piece_of, pieces

    # ---------------------------------------------------------------- MERGE 2: linking
    def _link(self, Z, w, N, piece_of, pieces, neighbors, distances, m_min, history, S=None):
        K = len(pieces)
        k = neighbors.shape[1]
        # Weighted core distance: distance at which the neighbourhood holds k units
        # of weight. A stream's store holds lumps of mean weight w̄ = N / M, and a
        # density read off the 2-3 lumps that hold k units is as noisy as one from
        # 2-3 raw points: there the target is k·sqrt(w̄) units (k·w̄, i.e. k lumps,
        # smoothed the small circles of yin-yang away at M = n/10; measured in
        # bench/RESULTS.md, streaming section). Batch fits, weighted or not, keep k
        # (the context map's refits of its stores too: its wall-world test fails
        # with the stream's rule).
        target = float(k)
        if self._stream_decomposition:
            target = k * max(1.0, float(w.sum()) / len(w)) ** 0.5
        if len(w) and w.min() == w.max():
            # equal weights: every row's cumulative weight is the same row (the same sums)
            cum = w[:1, None] + np.cumsum(np.full((1, k), w[0]), axis=1)
            reach = int(np.argmax(cum[0] >= min(target, cum[0, -1])))
            core = distances[:, reach].copy()
        else:
            cum = w[:, None] + np.cumsum(w[neighbors], axis=1)
            reach = np.argmax(cum >= min(target, cum[:, -1].min()), axis=1)
            core = distances[np.arange(len(Z)), reach]
        # Each piece's own density scale: the weighted median core distance of its points.
        ref = np.empty(K)
        by_piece, bounds = _rows_by_label(piece_of, K)
        members = [by_piece[bounds[p]:bounds[p + 1]] for p in range(K)]
        for p, idx in enumerate(members):
            c = core[idx]
            o = np.argsort(c)
            cw = np.cumsum(w[idx][o])
            ref[p] = c[o][np.searchsorted(cw, 0.5 * cw[-1])]
        # Levels are densities as HDBSCAN's lambda = 1 / distance, scaled so that the densest
        # piece's median point is at 1: a boundary's level is ``scale / its distance`` (at
        # most 1), a point's own level ``scale / its core distance`` (a core distance of 0,
        # k units of weight on one spot, counts as the smallest positive one). (Each boundary was
        # compared with the denser of its two pieces instead, so two sparse pieces in the
        # shared fringe of two overlapping blobs linked at about 1 and chained the blobs:
        # sipu/s4 0.258, s3 0.593; bench/RESULTS_pcd.md, session 7.)
        positive = ref[ref > 0]
        scale = float(positive.min()) if len(positive) else 1.0
        # Mutual reachability of every kNN edge that crosses between two pieces.
        b = neighbors.ravel()
        pb = piece_of[b]
        cross = np.flatnonzero(np.repeat(piece_of, k) != pb)  # (edge positions, row-major)
        a, b, pb = cross // k, b[cross], pb[cross]
        pa = piece_of[a]
        mrd = np.maximum(np.maximum(core[a], core[b]), distances.ravel()[cross])
        lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
        strength = {}
        if len(lo):
            order = np.lexsort((mrd, hi, lo))
            slo, shi, smrd = lo[order], hi[order], mrd[order]
            # an edge is as thick as the lighter of its two points
            sew = np.minimum(w[a], w[b])[order]
            first = np.ones(len(slo), dtype=bool)
            first[1:] = (slo[1:] != slo[:-1]) | (shi[1:] != shi[:-1])
            counts = np.diff(np.r_[np.flatnonzero(first), len(slo)])
            for (i0, c) in zip(np.flatnonzero(first), counts):
                li, hj = int(slo[i0]), int(shi[i0])
                # Boundary density: the third-smallest crossing mutual reachability
                # (one stray pair is no bridge), as a level on the fit's one scale ...
                # In weight: the crossing edge at which 3 units of weight cross
                # (the third edge for unit weights; a stored point of weight >= 3
                # is a bridge on its own).
                q = smrd[i0:i0 + c]
                third = min(int(np.searchsorted(np.cumsum(sew[i0:i0 + c]), BRIDGE_WEIGHT - 1e-9)), len(q) - 1)
                knn = min(1.0, scale / max(q[third], 1e-300))
                # ... times the density dip between them (sees gaps in high d,
                # where k-NN distances all look alike).
                dip = self._dip_strength(Z, w, members[li], members[hj], pieces[li], pieces[hj], S=S,
                                         peaks=self._stream_decomposition)
                strength[(li, hj)] = knn * dip
        for (i, j), s in strength.items():
            history.append(Step("link", {"a": i, "b": j, "strength": s}))
        weights = np.array([p.weight for p in pieces])
        # Three minimum pieces: with density levels a sparse uniform arc or ring of pieces about
        # 2 x min_piece_size heavy fell into one-piece collections (wut/smile's outer ring in a
        # 97% subsample, 0.95 -> 0.24; sipu/pathbased's arc); bench/RESULTS_pcd.md, session 7.
        mcs = (float(self.min_cluster_size) if self.min_cluster_size is not None
               else max(3.0 * m_min, 0.01 * N))
        # A piece lives on, after the level at which it is left alone, as long as its points
        # do, each to its own level: a dense core outlasts the sparse fringe that links it to
        # its neighbours, which is what lets overlapping blobs separate.
        resolved = core[core > 0]
        floor = float(resolved.min()) if len(resolved) else 1.0
        # A stream's boundaries are one or two pairs of stored points, each the mean of ~w̄
        # raw points: a link's level is that of typical boundary points, where a batch fit's
        # (the crossing edge that 3 units of weight reach, among many raw edges) is near its
        # best ones. The stored points' own levels are discounted to match, by w̄^-0.1 (1 for
        # raw points; 0.87 at M = n/4, 0.79 at n/10); else a piece of one band outlives
        # the links inside it and the band splits into arcs (fcps/chainlink at n/10, 6 orders:
        # 0.66 -> 0.93, 1.00 in 5 of 6). Non-convex n/4 0.789 -> 0.797, n/10 0.778 -> 0.795;
        # blobs n/10 0.879 -> 0.858 (bench/RESULTS_stream.md, session 8).
        own = max(1.0, N / len(w)) ** -0.1 if self._stream_decomposition else 1.0
        point_levels = [(own * scale / np.maximum(core[idx], floor), w[idx]) for idx in members]
        return select_collections(K, strength, weights, mcs, point_levels=point_levels)

    @staticmethod
    def _dip_strength(Z, w, ia, ib, pa, pb, grid=48, S=None, peaks=False):
        """How little the density dips between two pieces, in (0, 1].

        Both pieces' points are projected on their discriminant direction
        ``(Σa + Σb)⁻¹ (μb − μa)``; a weighted Gaussian kernel density (Silverman's
        bandwidth) of the projections is evaluated between the two projected
        means. The strength is the lowest density there over the lower of the two
        densities at the means: 1 where the data runs on across the boundary (two
        pieces of one band), near 0 where a gap separates them.

        ``peaks`` (a stream's store): the lowest density between the means over the
        lower of the two peaks on either side of it, each side's search reaching one
        standard deviation of its piece past its mean. A piece of two or three stored
        points far apart has its mean in the empty space between them, where the
        density is as low as in any gap: over the densities at the means a dense
        cluster of two stored points linked at 1 to the sparse piece beside it
        (graves/zigzag at max_points = n/10).
        """
        delta = pb.mean - pa.mean
        try:
            u = np.linalg.solve(pa.cov + pb.cov, delta)
        except np.linalg.LinAlgError:
            u = delta
        norm = np.linalg.norm(u)
        if not np.isfinite(norm) or norm == 0:
            return 1.0
        u = u / norm
        idx = np.concatenate([ia, ib])
        t = Z[idx] @ u
        wt = w[idx]
        W = wt.sum()
        mu = (wt @ t) / W
        sd = np.sqrt(max((wt @ (t - mu) ** 2) / W, 1e-300))
        q25, q75 = np.percentile(t, [25, 75])
        spread = min(sd, (q75 - q25) / 1.34) if q75 > q25 else sd
        h = 0.9 * spread * W ** (-0.2)
        if h <= 0:
            return 1.0
        ma, mb = pa.mean @ u, pb.mean @ u
        g = np.linspace(ma, mb, grid)
        if peaks:
            sa, sb = np.sqrt(max(u @ pa.cov @ u, 0.0)), np.sqrt(max(u @ pb.cov @ u, 0.0))
            ext = grid // 2
            g = np.r_[np.linspace(ma - sa, ma, ext, endpoint=False), g, np.linspace(mb, mb + sb, ext + 1)[1:]]
        if S is None:
            dens = (wt[None, :] * np.exp(-0.5 * ((g[:, None] - t[None, :]) / h) ** 2)).sum(axis=1)
        else:
            # A weighted point with own scatter is a small Gaussian, not a spike:
            # its kernel widens by its own variance along u (else the density of a
            # compressed store dips between every pair of its points).
            Si = S[idx]
            own = (Si @ (u * u)) if Si.ndim == 2 else (Si @ u) @ u
            var = h * h + np.maximum(own, 0.0) / wt
            dens = ((wt / np.sqrt(var))[None, :]
                    * np.exp(-0.5 * (g[:, None] - t[None, :]) ** 2 / var[None, :])).sum(axis=1)
        if peaks:
            ext = grid // 2
            inner = dens[ext:ext + grid]
            v = ext + int(np.argmin(inner))
            low = float(inner.min())
            top = min(float(dens[:v + 1].max()), float(dens[v:].max()))
        else:
            low = float(dens.min())
            top = min(dens[0], dens[-1])
        if top <= 0:
            return 0.0
        return float(min(1.0, low / top))

    # ---------------------------------------------------------------- results
    def _store(self, Z, w, S, N, piece_of, pieces, collection_of_piece, history, exact_dl=True):
        collection_of_piece = self._canonical_collections(collection_of_piece, piece_of)
        K = len(pieces)
        d = Z.shape[1]
        eps = self.epsilon_
        self.piece_labels_ = piece_of
        self.piece_collection_ = collection_of_piece
        self.labels_ = collection_of_piece[piece_of]
        self.n_clusters_ = int(collection_of_piece.max()) + 1 if K else 0
        self.n_pieces_ = K
        self.piece_weights_ = np.array([p.weight for p in pieces])
        self.piece_means_ = np.array([p.mean * eps + self.center_ for p in pieces])
        scale = np.outer(eps, eps)
        self.piece_covariances_ = np.empty((K, d, d))  # filled in place: no list of K temporaries
        for k, p in enumerate(pieces):
            np.multiply(p.cov, scale, out=self.piece_covariances_[k])
        self.piece_families_ = [p.family for p in pieces]
        self._pieces = pieces
        self._log2_total = float(np.log2(N))
        self.total_weight_ = N
        if exact_dl:
            piece_dl = np.empty(K)
            for p in range(K):
                idx = np.flatnonzero(piece_of == p)
                piece_dl[p] = self._exact_piece_dl(pieces[p], Z, w, S, N, idx)
            # Reference: one Gaussian for everything (what CHOP started from).
            W, mean, cov = weighted_stats(Z, w, S)
            self.null_description_length_ = self._exact_piece_dl(Piece(W, mean, cov, "full"), Z, w, S, N)
        else:  # between streaming decompositions: the closed form, cheap
            piece_dl = np.array([self._piece_cost(p, N) for p in pieces])
        self.piece_description_lengths_ = piece_dl
        self.collection_description_lengths_ = np.bincount(collection_of_piece, weights=piece_dl,
                                                           minlength=self.n_clusters_)
        self.description_length_ = float(piece_dl.sum())
        for c in range(self.n_clusters_):
            members = np.flatnonzero(collection_of_piece == c)
            history.append(Step("collection", {"collection": c, "pieces": members.tolist(),
                                               "weight": float(self.piece_weights_[members].sum()),
                                               "dl": float(self.collection_description_lengths_[c])}))
        self.history_ = history

    def _check_fitted(self):
        if not hasattr(self, "labels_"):
            raise ValueError("this PCD instance is not fitted yet; call fit() first")

    def piece_codes(self, X):
        """Bits to code each row of ``X`` with each piece: shape (n, n_pieces)."""
        self._check_fitted()
        X, _, _ = validate_points(X)
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"X has {X.shape[1]} features; this PCD was fitted with {self.n_features_in_}")
        Z = (X - self.center_) / self.epsilon_
        pieces = self._pieces
        out = np.empty((len(Z), len(pieces)))
        ones = np.ones(len(Z))
        params = self._piece_code_params()
        # A lookup's (rows x d) @ (d x d) products are small: a multi-threaded BLAS on a busy machine
        # waits for its threads longer than it computes (bench/stream.py's lookup of 1,024 states:
        # 1.4-1.6 us a state on a quiet 2-core box, up to 31 us at load 6 with two BLAS threads)
        with single_threaded_blas() if len(Z) <= SMALL_GEMM_ROWS else nullcontext():
            for p, (piece, prm) in enumerate(zip(pieces, params)):
                out[:, p] = self._codes(Z, ones, None, piece, self.total_weight_, prm)
        return out

    def _piece_code_params(self):
        """Every piece's ``code_params()``, computed once per decomposition: each is
        an eigendecomposition, which a lookup would otherwise redo on every call
        (a 30 x 30 eigh took 29 ms on two threads of the loaded 2-core box)."""
        pieces = self._pieces
        cached = self.__dict__.get("_code_params_cache")
        if cached is None or len(cached[0]) != len(pieces) or any(a is not b for a, b in zip(cached[0], pieces)):
            with single_threaded_blas():
                cached = (list(pieces), [p.code_params() for p in pieces])  # the list keeps the pieces alive
            self._code_params_cache = cached
        return cached[1]

    def predict(self, X):
        """Collection of the piece that codes each row of ``X`` in the fewest bits."""
        codes = self.piece_codes(X)
        return self.piece_collection_[np.argmin(codes, axis=1)]


def select_collections(K: int, strength: dict, weights: np.ndarray, min_cluster_size: float,
                       allow_single_cluster: bool = False, leaf_level: float = 1.0,
                       point_levels=None) -> np.ndarray:
    """Choose collections of pieces from the hierarchy of their links.

    Links are added strongest first (a maximum spanning forest, i.e. a
    dendrogram over pieces with levels in (0, 1]). Walking it from the top, a
    split counts only where both sides weigh at least ``min_cluster_size``;
    lighter parts fall out of the collection at that level. A collection's
    stability is Σ weight × (level it leaves − level it was born at).

    With ``point_levels`` (per piece: its points' own levels and weights, as
    HDBSCAN's lambda of each point), levels are absolute densities: a
    collection left with a single piece lives on as that piece's points do,
    each to its own level (Σ w·(level − birth) over the points above the
    birth), and no cap applies. This is what PCD's link uses (bench/RESULTS_pcd.md,
    session 7: a dense blob core outlasts the sparse fringe that joins it to
    the next blob).

    Without them, levels are relative link strengths, each
    capped at the collection's own inside level: the median strength of the
    links inside it (``leaf_level`` for a collection of a single piece, whose
    inside counts as about fully connected; just below 1, so a split must beat
    its parent clearly, not by a tie). The cap matters in uniform regions (a
    ring, a band), whose inside links scatter well below 1 by chance: there a
    sub-collection that sheds its light pieces down to one heavy piece counted
    that piece up to ``leaf_level``, which bought a split for every such
    scatter (the uniform ring of wut/smile fell into 16 collections in one of
    three 97% subsamples; with the cap it stays whole in all six tried). Collections are
    chosen bottom-up by excess of mass: children replace their parent when their
    summed stability is larger. Pieces that fell out join the collection they
    fell from.
    """
    # Kruskal, strongest link first.
    parent = list(range(K))
    node_weight = list(weights.astype(float))
    children: dict[int, tuple[int, int, float]] = {}
    comp = list(range(K))  # union-find root -> dendrogram node

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    next_id = K
    for (i, j), s in sorted(strength.items(), key=lambda kv: -kv[1]):
        ri, rj = find(i), find(j)
        if ri == rj:
            continue
        ni, nj = comp[ri], comp[rj]
        children[next_id] = (ni, nj, s)
        node_weight.append(node_weight[ni] + node_weight[nj])
        parent[rj] = ri
        comp[ri] = next_id
        next_id += 1
    tops = sorted({comp[find(i)] for i in range(K)})

    def leaves(node):
        out, stack = [], [node]
        while stack:
            x = stack.pop()
            if x < K:
                out.append(x)
            else:
                a, b, _ = children[x]
                stack.extend((a, b))
        return out

    # Condense: each condensed cluster = (birth level, its dendrogram node); walk down.
    clusters = []  # dicts: birth, stability, kids (condensed ids), pieces (all pieces it holds)
    fell_from = np.full(K, -1)

    def edges(node):
        out, stack = [], [node]
        while stack:
            x = stack.pop()
            if x >= K:
                a, b, s = children[x]
                out.append(s)
                stack.extend((a, b))
        return out

    def grow(node, birth):
        cid = len(clusters)
        clusters.append({"birth": birth, "stability": 0.0, "kids": [], "pieces": leaves(node)})
        # How connected the collection's own inside is: the median of its links
        # (a lone piece: leaf_level). Links weaker than that by chance alone do
        # not make a split worth more than the whole (capped below).
        inside = edges(node)
        if point_levels is not None:
            top = np.inf  # absolute levels: no cap (the points' own levels end a piece)
        else:
            top = float(np.median(inside)) if inside else leaf_level
        cur = node
        while True:
            if cur < K:  # a single piece stays to the collection's inside level
                if point_levels is not None:
                    lam, pw = point_levels[cur]
                    clusters[cid]["stability"] += float((pw * np.maximum(lam - birth, 0.0)).sum())
                else:
                    clusters[cid]["stability"] += node_weight[cur] * max(top - birth, 0.0)
                return cid
            a, b, s = children[cur]
            sc = max(min(s, top) - birth, 0.0)
            wa, wb = node_weight[a], node_weight[b]
            if wa >= min_cluster_size and wb >= min_cluster_size:
                clusters[cid]["stability"] += (wa + wb) * sc
                clusters[cid]["kids"] = [grow(a, s), grow(b, s)]
                return cid
            if wa < min_cluster_size and wb < min_cluster_size:
                clusters[cid]["stability"] += (wa + wb) * sc
                for p in leaves(cur):
                    fell_from[p] = cid
                return cid
            small, big = (a, b) if wa < wb else (b, a)
            clusters[cid]["stability"] += node_weight[small] * sc
            for p in leaves(small):
                fell_from[p] = cid
            cur = big

    top_ids = [grow(t, 0.0) for t in tops]

    def choose(cid):
        c = clusters[cid]
        if not c["kids"]:
            return c["stability"], [cid]
        total, chosen = 0.0, []
        for kid in c["kids"]:
            s, ch = choose(kid)
            total += s
            chosen += ch
        if total > c["stability"]:
            return total, chosen
        return c["stability"], [cid]

    selected = []
    for t in top_ids:
        kids = clusters[t]["kids"]
        if len(top_ids) == 1 and kids and not allow_single_cluster:
            # As HDBSCAN's default: one connected piece graph with a real split
            # is not taken whole; its best sub-collections are.
            for kid in kids:
                selected += choose(kid)[1]
        else:
            selected += choose(t)[1]
    label = np.full(K, -1)
    for lab, cid in enumerate(selected):
        label[clusters[cid]["pieces"]] = lab
    # Pieces that fell out above every selected cluster: give them the selected
    # cluster reached through their strongest links.
    return propagate_labels(label, strength)


def propagate_labels(label: np.ndarray, strength: dict) -> np.ndarray:
    """Give unlabelled pieces (-1) the label reached through their strongest links;
    pieces with no link to any labelled piece get labels of their own."""
    label = label.copy()
    if (label < 0).any():
        links = sorted(strength.items(), key=lambda kv: -kv[1])
        changed = True
        while changed and (label < 0).any():
            changed = False
            for (i, j), _ in links:
                if label[i] < 0 <= label[j]:
                    label[i] = label[j]
                    changed = True
                elif label[j] < 0 <= label[i]:
                    label[j] = label[i]
                    changed = True
        rest = np.flatnonzero(label < 0)
        label[rest] = label.max() + 1 + np.arange(len(rest))
    return label
