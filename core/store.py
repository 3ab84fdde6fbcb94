"""A bounded store of weighted points with exact sufficient statistics.

Every stored point stands for a set of raw observations and carries their weight
``w``, mean ``mu`` and own scatter ``S = sum (x - mu)(x - mu)^T`` (float64).
When the store would exceed ``max_points``, the two points with the smallest
Ward cost ``w_i w_j / (w_i + w_j) * ||(mu_i - mu_j) / eps||^2`` are replaced by one
point holding the sum of their statistics (Chan's pairwise update), so the total
weight, mean and covariance of everything ever added are preserved exactly (up
to float64 rounding) however much the store compresses.

Mean + own scatter is the numerically stable form of (w, sum x, sum x x^T): the
raw second moment loses digits to cancellation once means are large.

Pair search: a maintained nearest-neighbour graph (each point's Ward-cheapest
partner and that cost) with Ward's reducibility doing the invalidation work.
For Ward, merging i and j into k gives, for every other l,
``cost(k, l) >= min(cost(i, l), cost(j, l))``, so a merge can only invalidate the
partner of points whose partner *was* i or j (their "orphans"); every other
point keeps a correct partner without being touched, and an orphan's old cost
stays a valid lower bound of its new cheapest cost. Per added batch:

- once the store is full, absorption first: one float32 cost row per new point
  against the stored points; a point whose Ward-cheapest stored partner is
  cheaper than every known stored pair (sequential Ward would merge it there
  before anything else) is summed into that partner (float64, about the
  partner's mean) with no merge round; the partner's and its pointers' links
  become stale with the bound reducibility gives. Typically 30-90% of points;
  the rest go through the steps below;
- one float32 cost row per new point against all m stored points (one GEMM of
  augmented coordinates gives the squared distances, a K=2 GEMM gives
  1/w_i + 1/w_j, one division), which also lets every stored point adopt a new
  point that is cheaper than its current partner (column minima);
- merge rounds: the cheapest disjoint *reciprocal* pairs are merged together.
  The globally cheapest pair is always reciprocal, so the first merge of a
  round is exactly the sequential greedy choice; with a reducible linkage,
  merging reciprocal pairs in parallel gives the same hierarchy as one pair at a
  time (Sumengen et al. 2023, "RAC"); stopping at the cap after a batch of
  merges costs a few percent of the Ward objective against one merge at a time
  (bench/RESULTS_contextmap.md, tests/test_store.py). Each merged point gets one row;
  orphans adopt their cheapest merged point provisionally ("stale", lazy
  invalidation) and are recomputed only when they sit in a chosen pair or their
  lower bound falls under the round's merge cost, up to ``refresh_budget`` rows
  per merge (``inf``: exact greedy rounds).

Cost: O(r m d) per batch with r ~ 4 rows per added point at the default budget
(the point, its merge, ~2 refreshed orphans), i.e. O(m d) per point and never an
O(m^2) search; every array is preallocated (cap + chunk rows) and the cost
matrices reuse scratch buffers, so resident memory is flat once the cap is
reached. Pair *selection* is float32 on coordinates centred at the first batch's
mean; the statistics are float64 throughout, so selection rounding can only
change which of two almost equally cheap pairs merges, never the preserved
totals.
"""
from __future__ import annotations

import itertools
import math
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import scipy.sparse as _sparse

try:  # optional, as in core.backend: keep OpenBLAS on one thread for the store's small GEMMs
    from threadpoolctl import ThreadpoolController as _ThreadpoolController
except ImportError:  # pragma: no cover - threadpoolctl is a dependency
    _ThreadpoolController = None

__all__ = ["PointStore", "StoreChanges", "limit_blas_to_one_thread"]

try:  # np.einsum without its Python wrapper (np.einsum(..., optimize=False) calls it): ~3 us a call
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - other numpy layouts
    _einsum = np.einsum

_BLAS_LIBS: list | None = None
# Stores with max_points * (dim + 5) up to this rebuild absorption's scaled columns
# per absorbed chunk instead of keeping them up to date (see PointStore._scol_kept).
_SCOL_REBUILD_MAX = 16384


class _OneBlasThread:
    """BLAS limited to one thread inside the block (what core.backend.single_threaded_blas
    gives), by each library's own get/set calls: ~5 us an add instead of ~40-70 us for
    threadpoolctl's limit(), which re-reads every library's info on each entry; a store
    of a streaming PCD enters it once per add (every 64-256 points)."""

    __slots__ = ("_restore",)

    def __enter__(self):
        global _BLAS_LIBS
        if _BLAS_LIBS is None:
            _BLAS_LIBS = ([] if _ThreadpoolController is None else
                          list(_ThreadpoolController().select(user_api="blas").lib_controllers))
        self._restore = []
        for lib in _BLAS_LIBS:
            n = lib.get_num_threads()
            if n is not None and n != 1:
                lib.set_num_threads(1)
                self._restore.append((lib, n))
        return self

    def __exit__(self, *exc):
        for lib, n in self._restore:
            lib.set_num_threads(n)
        return False

def limit_blas_to_one_thread() -> None:
    """Run BLAS on one thread from now on, process-wide (what ``_OneBlasThread`` gives inside its
    block), for stores that add on threads other than the one that loaded OpenBLAS: OpenBLAS
    0.3.31 ignores a thread count set there (the set returns, the count stays, and its GEMMs are
    split over its pool: other float32 roundings than the one-thread product). RuntimeError if a
    library still reports more than one thread afterwards (called from such a thread)."""
    global _BLAS_LIBS
    if _BLAS_LIBS is None:
        _BLAS_LIBS = ([] if _ThreadpoolController is None else
                      list(_ThreadpoolController().select(user_api="blas").lib_controllers))
    for lib in _BLAS_LIBS:
        if lib.get_num_threads() not in (None, 1):
            lib.set_num_threads(1)
    left = [lib.get_num_threads() for lib in _BLAS_LIBS if lib.get_num_threads() not in (None, 1)]
    if left:
        raise RuntimeError(f"BLAS still runs {left} threads after limiting it to one (OpenBLAS takes a thread "
                           "count only from the thread that loaded it: call this from the main thread)")


# State keys of to_state()/from_state(), in order.
_STATE_ARRAYS = ("weights", "means", "scatters", "ids", "nn", "nn_cost", "lb", "stale", "last_ids")


@dataclass(frozen=True)
class StoreChanges:
    """What changed in a store since the previous ``pop_changed()`` call.

    Stored points are immutable: a merge removes two ids and creates a new one.
    ``indices``/``ids``: current index and id of every point created since the
    last call (new observations and merge results); ``removed_ids``: ids that
    were stored at the last call and are gone now.
    """

    indices: np.ndarray
    ids: np.ndarray
    removed_ids: np.ndarray


# Row gathers of 2-d and 3-d arrays go through ``.take(rows, axis=0)``: the same
# values as ``a[rows]`` at a quarter of the cost for the store's small arrays
# (1.3 against 5.5 us for 24 rows of an (m, 2) array on the shared box); 1-d
# gathers keep ``a[rows]``, which is the cheaper of the two there.


def _row_records(a: np.ndarray) -> np.ndarray:
    """A 1-d view of a C-contiguous array's rows as opaque records (one per row): a merge
    round's row moves through it are 1-d fancy indexing, byte for byte the same as
    ``a[holes] = a[movers]`` (1.5 against 7.8 us for 10 rows of an (m, 4) float32 array
    in isolation; in the stream 1.00-1.05x, most at d = 9-16). Writing computed rows
    through a record view made per call was slower than ``a[rows] = values``."""
    return a.reshape(len(a), -1).view(np.dtype((np.void, a[0].nbytes))).reshape(-1)


def _as_positive_vector(value, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(dim, float(arr))
    if arr.shape != (dim,):
        raise ValueError(f"{name} must be a scalar or have shape ({dim},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name} must be finite and > 0, got {arr}")
    return arr


def _smallest_stable(values: np.ndarray, k: int) -> np.ndarray:
    """``np.argsort(values, kind="stable")[:k]``: the k smallest in ascending order,
    ties by position. Above a few hundred values a partition first (only the
    candidates up to the k-th value are sorted) is 2x faster than sorting all."""
    if k >= len(values) or len(values) < 512:
        return values.argsort(kind="stable")[:k]
    kth = np.partition(values, k - 1)[k - 1]
    sel = (values <= kth).nonzero()[0]  # every value below the k-th, and its ties, in order
    return sel[values[sel].argsort(kind="stable")[:k]]


class PointStore:
    """At most ``max_points`` weighted points with exact statistics.

    Parameters
    ----------
    dim : int
        Dimensionality of the points.
    max_points : int
        Cap on the number of stored points (>= 2).
    resolution : float or array (dim,), optional
        Per-dimension resolution eps; the Ward cost is measured in eps units.
        Default 1 in every dimension.
    chunk_size : int
        Large ``add`` calls are processed in chunks of this many points, which
        bounds the temporary cost matrices (chunk_size x max_points float32).
    refresh_budget : float
        Stale neighbour links recomputed per merge (see ``_choose_pairs``);
        ``inf`` gives the exact greedy choice of every round, at a cost that grows
        with hubness (high d, mixed weights); 2 keeps ~3-4 cost rows per point.
    absorb : bool
        Once the store is full, merge a new point straight into its Ward-cheapest
        stored partner when that pair is cheaper than every known stored pair
        (one cost row, no merge round; see ``_absorb``). Off with
        ``refresh_budget=inf`` (exact greedy rounds) or ``absorb=False``.
    scatter : {"full", "diagonal"}
        What each point keeps of its own scatter. "full": the (d, d) matrix, so
        totals and every subset's covariance are exact. "diagonal": its diagonal
        only, d numbers instead of d^2 (a 206-feature context map needs 1.7 MB per
        thousand points instead of 347 MB); weights, means, variances and the
        between-point part of every covariance stay exact, only the correlations
        *inside* merged points are dropped.
    """

    SCATTER_MODES = ("full", "diagonal")

    def __init__(self, dim: int, max_points: int, resolution=None, chunk_size: int = 256,
                 refresh_budget: float = 2.0, absorb: bool = True, scatter: str = "full"):
        if int(dim) != dim or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        if int(max_points) != max_points or max_points < 2:
            raise ValueError(f"max_points must be an integer >= 2, got {max_points!r}")
        if int(chunk_size) != chunk_size or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        self.dim = int(dim)
        self.max_points = int(max_points)
        self.chunk_size = int(chunk_size)
        if not refresh_budget >= 0:
            raise ValueError(f"refresh_budget must be >= 0, got {refresh_budget!r}")
        self.refresh_budget = float(refresh_budget)
        self.absorb = bool(absorb)
        if scatter not in self.SCATTER_MODES:
            raise ValueError(f"scatter must be one of {self.SCATTER_MODES}, got {scatter!r}")
        self.scatter = scatter
        self.resolution = (np.ones(self.dim) if resolution is None
                           else _as_positive_vector(resolution, self.dim, "resolution"))
        cap = self.max_points + self.chunk_size
        d = self.dim
        self._w = np.zeros(cap)
        self._mu = np.zeros((cap, d))
        self._S = np.zeros(self._scatter_shape(cap))
        self._ids = np.zeros(cap, dtype=np.int64)
        # pair-selection mirror of the statistics (float32, eps units, centred)
        # Augmented rows [x, 1, |x|^2] and columns [-2x, |y|^2, 1]: one GEMM gives
        # |x - y|^2 = |x|^2 + |y|^2 - 2 x.y directly (x: eps units, centred, float32).
        # Columns are stored transposed (feature-major), which makes the GEMM ~30% faster.
        self._aug_row = np.zeros((cap, d + 2), dtype=np.float32)
        self._aug_colT = np.zeros((d + 2, cap), dtype=np.float32)
        # [1/w_i, 1] . [1, 1/w_j] = 1/w_i + 1/w_j as a K=2 GEMM: 4x faster than a
        # broadcast add into the same buffer.
        self._inv_row = np.zeros((cap, 2), dtype=np.float32)
        self._inv_colT = np.zeros((2, cap), dtype=np.float32)
        # The constant entries are written once here: every later write touches only
        # the coordinates, |x|^2 and 1/w (and a moved point moves with its whole row).
        self._aug_row[:, d] = 1.0
        self._aug_colT[d + 1] = 1.0
        self._inv_row[:, 1] = 1.0
        self._inv_colT[0] = 1.0
        # Absorption's columns scaled by 1 / (1/w + 1/w_j) for new points of weight w,
        # kept up to date point by point for the last w seen (``_scol_inv`` = 1/w; None:
        # not built): a chunk's cost GEMM then needs no (d + 2, m) product first.
        self._scol = np.zeros((d + 2, cap), dtype=np.float32)
        self._scol_inv: float | None = None
        # Keeping them point by point costs ~6 numpy calls per mirror update (~3 per
        # chunk) and a column move per merge round; rebuilding them whole costs ~4
        # calls per absorbed chunk plus O(m d) arithmetic, less for small stores (a
        # PCD stream's M = n/10 of a few hundred points): there they are rebuilt.
        self._scol_kept = self.max_points * (d + 5) > _SCOL_REBUILD_MAX
        self._iota = np.arange(cap)  # a shared 0, 1, 2, ... (read-only use)
        self._mark = np.zeros(cap, dtype=np.int8)  # scratch flags, all 0 between calls
        self._bound = np.full(cap, np.inf, dtype=np.float32)  # scratch bounds, all inf between calls
        self._buf_a = self._buf_b = np.zeros(0, dtype=np.float32)
        self._sbuf_a = self._sbuf_b = np.zeros(self._scatter_shape(0))
        self._nn = np.zeros(cap, dtype=np.int64)
        self._nn_cost = np.full(cap, np.inf, dtype=np.float32)  # cost to _nn (exact unless stale)
        self._lb = np.full(cap, np.inf, dtype=np.float32)  # lower bound of the cheapest cost
        self._stale = np.zeros(cap, dtype=bool)
        self._set_derived()
        self._origin: np.ndarray | None = None
        self._m = 0
        self._next_id = 0
        self._n_merges = 0
        self._last_ids = np.zeros(0, dtype=np.int64)
        self._watermark = 0

    # Views into the store's own arrays (the row records, the scratch views) must keep
    # aliasing them: a copy or a pickle carries the arrays and rebuilds the views.
    _DERIVED = ("_mu_rec", "_S_rec", "_aug_row_rec", "_inv_row_rec", "_buf_views")

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k not in self._DERIVED}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._set_derived()

    def _set_derived(self) -> None:
        # row-record views (see _row_records) of the row-major arrays
        self._mu_rec = _row_records(self._mu)
        self._S_rec = _row_records(self._S)
        self._aug_row_rec = _row_records(self._aug_row)
        self._inv_row_rec = _row_records(self._inv_row)
        self._buf_views = {}  # (k, n) -> the two scratch buffers' (k, n) views

    def _scatter_shape(self, n: int) -> tuple:
        return (n, self.dim) if self.scatter == "diagonal" else (n, self.dim, self.dim)

    # ------------------------------------------------------------------ views
    @property
    def n_points(self) -> int:
        """Number of stored points (<= max_points)."""
        return self._m

    @property
    def n_merges(self) -> int:
        return self._n_merges

    def _view(self, arr: np.ndarray) -> np.ndarray:
        v = arr[: self._m]
        v.flags.writeable = False
        return v

    @property
    def weights_(self) -> np.ndarray:
        return self._view(self._w)

    @property
    def means_(self) -> np.ndarray:
        return self._view(self._mu)

    @property
    def scatters_(self) -> np.ndarray:
        """Own scatter of each stored point about its own mean: (m, d, d), or its
        diagonal (m, d) with ``scatter="diagonal"``."""
        return self._view(self._S)

    @property
    def ids_(self) -> np.ndarray:
        """Stable id of each stored point (a merge result gets a fresh id)."""
        return self._view(self._ids)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self._w, self._mu, self._S, self._ids, self._aug_row, self._aug_colT,
                                      self._inv_row, self._inv_colT, self._scol, self._nn, self._nn_cost, self._lb,
                                      self._stale, self._last_ids, self._iota, self._mark, self._bound))

    # ------------------------------------------------------------- totals
    def total_weight(self) -> float:
        return float(self._w[: self._m].sum())

    def total_mean(self) -> np.ndarray:
        m = self._m
        if m == 0:
            raise ValueError("the store is empty")
        w = self._w[:m]
        return (w @ self._mu[:m]) / w.sum()

    def total_scatter(self) -> np.ndarray:
        """Scatter of all raw points about their common mean (exact)."""
        m = self._m
        if m == 0:
            raise ValueError("the store is empty")
        w = self._w[:m]
        centred = self._mu[:m] - self.total_mean()
        own = self._S[:m].sum(axis=0)
        if self.scatter == "diagonal":
            own = np.diag(own)
        return own + (centred * w[:, None]).T @ centred

    def total_covariance(self) -> np.ndarray:
        """Weighted population covariance (divides by the total weight)."""
        return self.total_scatter() / self.total_weight()

    # ---------------------------------------------------------------- add
    def add(self, X, sample_weight=None, point_scatter=None) -> "PointStore":
        """Add points (n, dim); optional weights (n,) >= 0 and own scatters (n, dim, dim)
        or their diagonals (n, dim) (a diagonal store keeps only the diagonal).

        Everything is validated before anything is stored; a ValueError leaves
        the store unchanged. Zero-weight points carry nothing and are skipped.
        """
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.dim:
            raise ValueError(f"X must have shape (n, {self.dim}), got {X.shape}")
        n = X.shape[0]
        # a finite sum means every entry is finite (NaN and inf propagate); only a
        # sum that overflowed needs the entry-wise check
        if not np.isfinite(X.sum()) and not np.isfinite(X).all():
            raise ValueError(f"X contains NaN or infinite values (row {int(np.argwhere(~np.isfinite(X))[0, 0])})")
        if sample_weight is None:
            w = np.ones(n)
        else:
            w = np.asarray(sample_weight, dtype=np.float64)
            if w.shape != (n,):
                raise ValueError(f"sample_weight must have shape ({n},), got {w.shape}")
            if not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ValueError("sample_weight must be finite and >= 0")
        S = None if point_scatter is None else self._checked_scatter(point_scatter, n)
        unit = sample_weight is None
        if not unit:
            keep = w > 0
            if not keep.all():
                X, w = X[keep], w[keep]
                S = None if S is None else S[keep]
        if self._origin is None and len(X):
            self._origin = X.mean(axis=0)
        # OpenBLAS runs a GEMM of at most 2^18 multiply-adds on one thread anyway,
        # and entering the limit costs ~40 us a call: only large stores need it
        small = min(self.chunk_size, len(X)) * (self.max_points + self.chunk_size) * (self.dim + 2) <= 1 << 18
        with nullcontext() if small else _OneBlasThread():
            for start in range(0, len(X), self.chunk_size):
                stop = start + self.chunk_size
                self._add_chunk(X[start:stop], w[start:stop], None if S is None else S[start:stop], unit)
        return self

    def _checked_scatter(self, point_scatter, n: int) -> np.ndarray:
        """Validated own scatters in this store's layout."""
        d = self.dim
        S = np.asarray(point_scatter, dtype=np.float64)
        if S.shape not in ((n, d, d), (n, d)):
            raise ValueError(f"point_scatter must have shape ({n}, {d}, {d}) or ({n}, {d}), got {S.shape}")
        if not np.all(np.isfinite(S)):
            raise ValueError("point_scatter contains NaN or infinite values")
        if S.ndim == 3:
            scale = np.abs(S).max(axis=(1, 2)) if n else np.zeros(0)
            if np.any(np.abs(S - S.transpose(0, 2, 1)).max(axis=(1, 2), initial=0.0) > 1e-9 * (scale + 1e-300)):
                raise ValueError("point_scatter must be symmetric")
        diag = S if S.ndim == 2 else np.diagonal(S, axis1=1, axis2=2)
        if np.any(diag < 0):
            raise ValueError("point_scatter must be positive semi-definite (negative diagonal)")
        if self.scatter == "diagonal":
            return np.ascontiguousarray(diag)
        if S.ndim == 2:  # a diagonal scatter into a full store
            full = np.zeros((n, d, d))
            full[:, np.arange(d), np.arange(d)] = S
            return full
        return S

    def _augmented_rows(self, X: np.ndarray, parts: bool = False):
        """(n, d + 2) float32 rows [x, 1, |x|²] of points in resolution units about the
        origin: one side of the GEMM that gives all pair distances. ``parts``: also the
        float64 positions and squared norms they were rounded from (what ``_set_mirror``
        would compute for these points), as (row, pos, sq)."""
        pos = (X - self._origin) / self.resolution
        d = self.dim
        row = np.empty((len(X), d + 2), dtype=np.float32)
        row[:, :d] = pos
        row[:, d] = 1.0
        sq = _einsum("ij,ij->i", pos, pos)
        row[:, d + 1] = sq
        return (row, pos, sq) if parts else row

    def _set_mirror(self, idx, pos=None, sq=None, w=None) -> None:
        """Refresh the float32 pair-selection mirror of points ``idx`` (index array or slice).
        The constant entries (the 1s) were written at construction, so only the
        coordinates, |x|^2 and 1/w are written: about half the calls of building
        whole rows and columns (the values are the same: -2 x is exact either way).
        ``pos``, ``sq``: the points' float64 positions in resolution units about the
        origin and their squared norms, when the caller has them (the same values:
        new points' means are their coordinates); ``pos`` alone: their means;
        ``w``: their weights (``self._w[idx]``)."""
        d = self.dim
        if pos is None:
            pos = (self._mu[idx] - self._origin) / self.resolution
        elif sq is None:
            pos = (pos - self._origin) / self.resolution
        if sq is None:
            sq = _einsum("ij,ij->i", pos, pos)
        self._aug_row[idx, :d] = pos
        self._aug_row[idx, d + 1] = sq
        self._aug_colT[:d, idx] = pos.T * -2.0
        self._aug_colT[d, idx] = sq
        inv = 1.0 / (self._w[idx] if w is None else w)
        self._inv_row[idx, 0] = inv
        self._inv_colT[1, idx] = inv
        if self._scol_inv is not None:
            self._scol[:, idx] = self._aug_colT[:, idx] * (1.0 / (self._scol_inv + inv)).astype(np.float32)

    def _scratch(self, k: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Two reusable contiguous (k, n) float32 buffers (fresh large arrays would
        cost page faults on every call)."""
        views = self._buf_views.get((k, n))
        if views is None:
            if self._buf_a.size < k * n:
                self._buf_a = np.empty(k * n, dtype=np.float32)
                self._buf_b = np.empty(k * n, dtype=np.float32)
                self._buf_views.clear()
            elif len(self._buf_views) >= 512:  # a few hundred shapes recur; bound the memo
                self._buf_views.clear()
            views = self._buf_views[k, n] = (self._buf_a[: k * n].reshape(k, n), self._buf_b[: k * n].reshape(k, n))
        return views

    def _scatter_scratch(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Two reusable (n, d, d) (or (n, d)) float64 buffers for absorption (n <= chunk_size)."""
        if self._sbuf_a.shape[0] < n:
            self._sbuf_a = np.empty(self._scatter_shape(self.chunk_size))
            self._sbuf_b = np.empty(self._scatter_shape(self.chunk_size))
        return self._sbuf_a[:n], self._sbuf_b[:n]

    def _cost_rows(self, rows: np.ndarray, m: int, inv=None, block=None) -> np.ndarray:
        """Ward costs (len(rows), m) in float32; a point's cost to itself is inf.
        ``inv``: the rows' common 1/w (float32), when they share one weight;
        ``block``: ``rows`` as a slice when they are consecutive (no gather).
        The result lives in a scratch buffer, valid until the next call."""
        k = len(rows)
        src = rows if block is None else block
        G, H = self._scratch(k, m)
        A = self._aug_row[src] if block is not None else self._aug_row.take(rows, axis=0)
        np.matmul(A, self._aug_colT[:, :m], out=G)  # squared distances (may dip below 0)
        # w_i w_j / (w_i + w_j) = 1 / (1/w_i + 1/w_j)
        if inv is None:
            np.matmul(self._inv_row[src] if block is not None else self._inv_row.take(rows, axis=0),
                      self._inv_colT[:, :m], out=H)
            G /= H
        else:
            # one row 1/w + 1/w_j serves every row: the same float32 sums as the K=2
            # GEMM's 1/w_i * 1 + 1 * 1/w_j (each is one rounding of the exact sum), and
            # a broadcast division is 1.5-3x cheaper than that GEMM and a full division
            h = H[0]
            np.add(self._inv_colT[1, :m], inv, out=h)
            G /= h
        if block is None:
            G[self._iota[:k], rows] = np.inf
        else:  # rows m0, m0 + 1, ...: entries m0 + i (m + 1) of the row-major (k, m) block
            G.reshape(-1)[block.start::m + 1] = np.inf
        return G

    def _update_neighbours(self, rows: np.ndarray, m: int, inv=None, block=None) -> None:
        """Make ``rows`` exact; let every point adopt a cheaper partner among them.
        ``inv`` and ``block``: see ``_cost_rows``."""
        C = self._cost_rows(rows, m, inv, block)
        own = rows if block is None else block
        best = C.argmin(axis=1)
        self._nn[own] = best
        cost = C[self._iota[:len(rows)], best]
        np.maximum(cost, 0.0, out=cost)
        self._nn_cost[own] = cost
        self._lb[own] = cost
        self._stale[own] = False
        # column-wise argmin is strided and ~15x slower than min: take the min,
        # then the argmin only of the few columns that improve
        col_min = C.min(axis=0)
        better = (col_min < self._nn_cost[:m]).nonzero()[0]
        if len(better):
            k = len(rows)
            if k >= 96 and 3 * len(better) > m:
                # many improving columns of many rows: the first row holding each
                # column's minimum, from the (row-major) positions of the minima, is
                # 2x cheaper than the strided argmin of the gathered columns
                at = (C == col_min).ravel().nonzero()[0]
                first = np.full(m, k, dtype=np.int64)
                np.minimum.at(first, at % m, at // m)
                col_best = first[better]
            else:
                col_best = C.take(better, axis=1).argmin(axis=0)
            cost = np.maximum(col_min[better], 0.0)  # the minimum is the argmin's entry
            self._nn[better] = rows[col_best]
            self._nn_cost[better] = cost
            # below the lower bound means below every other partner: exact again
            exact = cost <= self._lb[better]
            better = better[exact]
            self._lb[better] = cost[exact]
            self._stale[better] = False

    def _pair_costs(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Ward cost of each pair (i[k], j[k]) from the float32 mirror (inf where i == j)."""
        d = self.dim
        diff = self._aug_row.take(i, axis=0)[:, :d] - self._aug_row.take(j, axis=0)[:, :d]
        sq = _einsum("ij,ij->i", diff, diff)
        inv = self._inv_row[i, 0] + self._inv_colT[1, j]
        cost = sq / inv
        cost[i == j] = np.inf
        return cost

    def _absorb_chunk(self, X: np.ndarray, w: np.ndarray, S: np.ndarray | None, equal: bool | None = None,
                      unit: bool = False):
        """Merge every new point whose Ward-cheapest stored partner costs no more than
        every known stored pair straight into that partner.

        For one point this is sequential Ward's choice (a tie with the cheapest
        stored pair is an equally greedy choice); for a chunk it is the
        batched-merge approximation the merge rounds make anyway (several points
        absorbed by one stored point are summed with its statistics at once). It
        costs one cost row per point instead of ~4 and no merge round.
        Statistics: float64, about the partner's old mean (no cancellation).
        Returns (mask of absorbed points, their number, the float64 positions and
        squared norms of the chunk's points for ``_set_mirror``).
        """
        m = self._m
        d = self.dim
        if equal is None:
            equal = bool((w == w[0]).all())
        row, pos, sq = self._augmented_rows(X, parts=True)
        G, H = self._scratch(len(X), m)
        if equal:
            # equal weights (the usual case: raw transitions): columns scaled by
            # 1 / (1/w + 1/w_j) and one GEMM gives the costs (no K=2 GEMM, no division)
            inv_w = 1.0 / w[0]
            if self._scol_inv != inv_w:  # always None when the columns are not kept
                scale = (1.0 / (inv_w + 1.0 / self._w[:m])).astype(np.float32)
                np.multiply(self._aug_colT[:, :m], scale, out=self._scol[:, :m])
                if self._scol_kept:
                    self._scol_inv = inv_w
            np.matmul(row, self._scol[:, :m], out=G)
        else:
            inv = np.empty((len(X), 2), dtype=np.float32)
            inv[:, 0] = 1.0 / w
            inv[:, 1] = 1.0
            np.matmul(row, self._aug_colT[:, :m], out=G)
            np.matmul(inv, self._inv_colT[:, :m], out=H)
            G /= H
        best = G.argmin(axis=1)
        # The chosen pair's cost again from the coordinate difference: the GEMM's
        # |x|^2 + |y|^2 - 2 x.y cancels digits (~1e-3 eps^2 at |x| ~ 20 eps), more than
        # a duplicate's true cost of 0, so an exact repeat of a stored point (a reset
        # state, a grid cell) lost to the noise of stored duplicates' links and took
        # the ~4-row merge path instead of one row.
        diff = row[:, :d] - self._aug_row.take(best, axis=0)[:, :d]
        cost = (_einsum("ij,ij->i", diff, diff)
                / ((inv_w if equal else 1.0 / w) + 1.0 / self._w[best])).astype(np.float32)
        # Sequential Ward would merge such a point before any stored pair: its pair
        # costs no more than every known link. (Absorbing down to the chunk's b-th
        # cheapest merge instead doubled the absorbed share but changed PCD's
        # contexts on the wall world of tests/test_context_map.py.)
        take = cost <= self._nn_cost[:m].min()
        P = take.nonzero()[0]
        if len(P) == 0:
            return take, 0, pos, sq
        # partners in ascending order (their new ids follow it), points of one partner together
        P = P[best[P].argsort(kind="stable")]
        K = best[P]
        n_p = len(P)
        new_group = np.empty(n_p, dtype=bool)
        new_group[0] = True
        np.not_equal(K[1:], K[:-1], out=new_group[1:])
        starts = new_group.nonzero()[0]
        tk = K[starts]
        n_k = len(tk)
        wp = w[P]
        y = X.take(P, axis=0) - self._mu.take(K, axis=0)
        wy = y if unit else y * wp[:, None]  # y * 1.0 is y
        w_old = self._w[tk]
        outer, acc = self._scatter_scratch(n_p)
        if self.scatter == "diagonal":  # own scatters keep the diagonal of each outer product
            def outer_product(a, b, out=None):
                return np.multiply(a, b, out=out)
        else:
            def outer_product(a, b, out=None):
                return np.multiply(a[:, :, None], b[:, None, :], out=out)
        if n_k == n_p:  # one point per partner (the usual case): Chan's rank-1 update
            ysum = wy
            w_new = w_old + wp
            outer_product(y * (wp * w_old / w_new)[:, None], y, out=outer)
            if S is not None:
                outer += S.take(P, axis=0)
            delta = outer
        else:
            wsum = np.add.reduceat(wp, starts)
            ysum = np.add.reduceat(wy, starts, axis=0)
            outer_product(wy, y, out=outer)
            if S is not None:
                outer += S.take(P, axis=0)
            if self.scatter == "diagonal" or self.dim <= 16:
                # (n, d) rows or small d x d blocks: a segment sum is cheap (d = 2:
                # 2 us against 230 us for building the sparse matrix below)
                delta = np.add.reduceat(outer, starts, axis=0)
            else:
                # group sums of (n, d, d) outer products as one sparse (groups x points)
                # product: faster than np.add.reduceat over them at large d (d = 34,
                # 256 points: 0.7 ms against 1.3-5 ms)
                group = np.cumsum(new_group) - 1
                member = _sparse.csr_matrix((np.ones(n_p), (group, self._iota[:n_p])), shape=(n_k, n_p))
                delta = (member @ outer.reshape(n_p, -1)).reshape((n_k,) + outer.shape[1:])
            w_new = w_old + wsum
            delta -= outer_product(ysum, ysum / w_new[:, None])
        # gather, add, scatter through a reused buffer (a fresh (n, d, d) temporary
        # per chunk costs more in page faults than the arithmetic)
        acc = acc[:n_k]
        self._S.take(tk, axis=0, out=acc)
        acc += delta
        self._S[tk] = acc
        mu_t = self._mu.take(tk, axis=0) + ysum / w_new[:, None]
        self._mu[tk] = mu_t
        self._w[tk] = w_new
        self._ids[tk] = np.arange(self._next_id, self._next_id + n_k)
        self._next_id += n_k
        self._n_merges += n_p
        self._set_mirror(tk, mu_t, None, w_new)
        # Links: by reducibility cost(k + P, l) >= min(cost(k, l), min_p cost(p, l))
        # and cost(p, l) >= cost(p, k), so the group's cheapest absorbed cost is a
        # lower bound for the grown point and for whoever pointed at it. Their link
        # costs are recomputed (a true pair cost, possibly no longer the cheapest:
        # stale, refreshed when a merge round depends on it).
        cmin = cost[P] if n_k == n_p else np.minimum.reduceat(cost[P], starts)
        nn = self._nn[:m]
        grown = self._mark[:m]
        grown[tk] = 1
        touched = (grown | grown[nn]).nonzero()[0]
        grown[tk] = 0
        bound = self._bound[:m]
        bound[tk] = cmin
        nn_t = nn[touched]
        lb_t = np.minimum(self._lb[touched], np.minimum(bound[touched], bound[nn_t]))
        bound[tk] = np.inf
        self._lb[touched] = lb_t
        link = self._pair_costs(touched, nn_t)
        self._nn_cost[touched] = link
        self._stale[touched] = link > lb_t
        return take, n_p, pos, sq

    def _add_chunk(self, X: np.ndarray, w: np.ndarray, S: np.ndarray | None, unit: bool) -> None:
        """``unit``: every weight is 1 (no sample_weight given)."""
        equal = unit or bool((w == w[0]).all())
        pos = sq = None
        if self.absorb and self._m >= self.max_points and not math.isinf(self.refresh_budget):
            take, n_taken, pos, sq = self._absorb_chunk(X, w, S, equal, unit)
            if n_taken == len(X):
                return
            if n_taken:
                keep = (~take).nonzero()[0]
                X, w, pos, sq = X.take(keep, axis=0), w[keep], pos.take(keep, axis=0), sq[keep]
                S = None if S is None else S.take(keep, axis=0)
        b = len(X)
        m0 = self._m
        new = slice(m0, m0 + b)
        self._w[new] = w
        self._mu[new] = X
        self._S[new] = 0.0 if S is None else S
        self._ids[new] = np.arange(self._next_id, self._next_id + b)
        self._next_id += b
        self._set_mirror(new, pos, sq, w)
        self._m = m = m0 + b
        if m >= 2:
            # sets the new points' links (nn, nn_cost, lb, stale) before reading any
            self._update_neighbours(self._iota[new], m, np.float32(1.0 / w[0]) if equal else None, new)
        else:  # the store's first point: no partner yet
            self._nn_cost[new] = np.inf
            self._lb[new] = np.inf
            self._stale[new] = False
        while self._m > self.max_points:
            self._merge_round()

    def _choose_pairs(self) -> np.ndarray:
        """The cheapest disjoint reciprocal pairs (at most m - max_points).

        Every link's cost is a true pair cost, but a stale point (an orphan of an
        earlier merge) only knows an upper bound (its provisional partner) and a
        lower bound (``_lb``) of its cheapest cost. Before committing, stale
        members of chosen pairs and stale points whose lower bound is below the
        costliest chosen pair are recomputed (lowest bound first), up to
        ``refresh_budget`` rows per merge; within that budget the choice is what
        an exact nearest-neighbour graph would give. Beyond it, a stale link is
        still a real pair, only possibly not that point's cheapest.
        """
        m = self._m
        need = m - self.max_points
        budget = self.refresh_budget * need  # may be inf
        # choose; refresh what the choice depends on; choose again (until nothing is
        # left to refresh when the budget is unlimited, so the choice is exact)
        unlimited = math.isinf(budget)
        attempts = itertools.count() if unlimited else range(2)
        for attempt in attempts:
            nn = self._nn[:m]
            cost = self._nn_cost[:m]
            stale = self._stale[:m]
            idx = self._iota[:m]
            cand = ((nn[nn] == idx) & (idx < nn)).nonzero()[0]
            if len(cand) == 0:  # float32 ties can leave no reciprocal pair
                return np.array([int(np.argmin(cost))])
            chosen = cand[_smallest_stable(cost[cand], need)]
            if budget < 1 or (attempt == 1 and not unlimited):
                return chosen
            refresh = stale & (self._lb[:m] < cost[chosen[-1]])
            refresh[chosen] = stale[chosen]  # refresh is a subset of stale: |= is =
            partners = nn[chosen]
            refresh[partners] = stale[partners]
            refresh = refresh.nonzero()[0]
            if len(refresh) == 0:
                return chosen
            if len(refresh) > budget:
                refresh = refresh[_smallest_stable(self._lb[refresh], int(budget))]
            budget -= len(refresh)
            self._update_neighbours(refresh, m)
        return chosen

    def _merge_round(self) -> None:
        I = self._choose_pairs()
        m = self._m
        nn = self._nn[:m]
        J = nn[I]
        k = len(I)

        # Chan's pairwise merge of (w, mean, scatter), float64
        wi, wj = self._w[I], self._w[J]
        wk = wi + wj
        mu_i = self._mu.take(I, axis=0)
        diff = self._mu.take(J, axis=0) - mu_i
        mu_k = mu_i + diff * (wj / wk)[:, None]
        self._mu[I] = mu_k
        # S_i + S_j + w_i w_j / w_k (diff diff^T), through reused buffers (fresh (k, d, d)
        # temporaries cost page faults at large d)
        acc, tmp = self._scatter_scratch(k)
        self._S.take(I, axis=0, out=acc)
        self._S.take(J, axis=0, out=tmp)
        acc += tmp
        if self.scatter == "diagonal":
            np.multiply(diff, diff, out=tmp)
            tmp *= (wi * wj / wk)[:, None]
        else:
            np.multiply(diff[:, :, None], diff[:, None, :], out=tmp)
            tmp *= (wi * wj / wk)[:, None, None]
        acc += tmp
        self._S[I] = acc
        self._w[I] = wk
        self._ids[I] = np.arange(self._next_id, self._next_id + k)
        self._next_id += k
        self._n_merges += k
        self._set_mirror(I, mu_k, None, wk)

        mark = self._mark[:m]  # 1: merged (I and J), 0: every other point
        mark[I] = 1
        mark[J] = 1
        # Orphans lost their partner. By Ward's reducibility their cheapest cost
        # can only have grown, so the old cost stays a valid lower bound (_lb);
        # they get a provisional partner below and are recomputed only if chosen
        # or if that bound comes under the merge threshold. (mark[nn] > mark: an
        # unmerged point whose partner merged.)
        orphans = (mark[nn] > mark).nonzero()[0]
        self._nn_cost[orphans] = np.inf
        self._stale[orphans] = True

        # remove J by moving the surviving tail points into the holes
        m_new = m - k
        holes = J[J < m_new]
        holes.sort()
        mark[I] = 0  # J alone is marked now
        movers = m_new + (mark[m_new:] == 0).nonzero()[0]
        mark[J] = 0
        if len(movers):
            for arr in (self._w, self._ids, self._nn, self._nn_cost, self._lb, self._stale,
                        self._mu_rec, self._S_rec, self._aug_row_rec, self._inv_row_rec):
                arr[holes] = arr[movers]
            for arr in (self._aug_colT, self._inv_colT) if self._scol_inv is None else \
                    (self._aug_colT, self._inv_colT, self._scol):
                arr[:, holes] = arr.take(movers, axis=1)
        remap = np.arange(m)
        remap[movers] = holes
        self._nn[:m_new] = remap[self._nn[:m_new]]
        self._m = m_new
        # exact rows for the merged points; orphans adopt their cheapest merged point
        self._update_neighbours(remap[I], m_new)

    # ------------------------------------------------------------ changes
    def pop_changed(self) -> StoreChanges:
        """Points created and ids removed since the previous call (see StoreChanges)."""
        ids_now = self._ids[: self._m].copy()
        fresh = ids_now >= self._watermark
        removed = np.setdiff1d(self._last_ids, ids_now, assume_unique=True)
        self._last_ids = ids_now
        self._watermark = self._next_id
        return StoreChanges(indices=np.flatnonzero(fresh), ids=ids_now[fresh], removed_ids=removed)

    # ---------------------------------------------------------- snapshot
    def to_state(self) -> dict:
        """Everything needed to continue exactly where this store is (plain arrays/scalars)."""
        m = self._m
        return {
            "dim": self.dim, "max_points": self.max_points, "chunk_size": self.chunk_size,
            "refresh_budget": self.refresh_budget, "absorb": self.absorb, "scatter": self.scatter,
            "resolution": self.resolution.copy(),
            "origin": None if self._origin is None else self._origin.copy(),
            "next_id": self._next_id, "n_merges": self._n_merges, "watermark": self._watermark,
            "weights": self._w[:m].copy(), "means": self._mu[:m].copy(), "scatters": self._S[:m].copy(),
            "ids": self._ids[:m].copy(), "nn": self._nn[:m].copy(), "nn_cost": self._nn_cost[:m].copy(),
            "lb": self._lb[:m].copy(), "stale": self._stale[:m].copy(),
            "last_ids": self._last_ids.copy(),
        }

    @classmethod
    def from_state(cls, state: dict) -> "PointStore":
        try:
            # refresh_budget / absorb: absent from states written before absorption existed
            store = cls(int(state["dim"]), int(state["max_points"]), resolution=state["resolution"],
                        chunk_size=int(state["chunk_size"]),
                        refresh_budget=float(state.get("refresh_budget", 2.0)),
                        absorb=bool(state.get("absorb", True)),
                        scatter=str(state.get("scatter", "full")))
            arrays = {k: np.asarray(state[k]) for k in _STATE_ARRAYS}
            m = len(arrays["weights"])
            d = store.dim
            shapes = {"weights": (m,), "means": (m, d), "scatters": store._scatter_shape(m), "ids": (m,), "nn": (m,),
                      "nn_cost": (m,), "lb": (m,), "stale": (m,)}
            for k, shape in shapes.items():
                if arrays[k].shape != shape:
                    raise ValueError(f"store state {k!r} has shape {arrays[k].shape}, expected {shape}")
            if m > store.max_points:
                raise ValueError("store state holds more points than its cap")
            if m and (arrays["nn"].min() < 0 or arrays["nn"].max() >= m):
                raise ValueError("store state has neighbour indices out of range")
            store._m = m
            store._w[:m] = arrays["weights"]
            store._mu[:m] = arrays["means"]
            store._S[:m] = arrays["scatters"]
            store._ids[:m] = arrays["ids"]
            store._nn[:m] = arrays["nn"]
            store._nn_cost[:m] = arrays["nn_cost"]
            store._lb[:m] = arrays["lb"]
            store._stale[:m] = arrays["stale"]
            store._last_ids = arrays["last_ids"].astype(np.int64)
            store._next_id = int(state["next_id"])
            store._n_merges = int(state["n_merges"])
            store._watermark = int(state["watermark"])
            if state["origin"] is not None:
                store._origin = np.asarray(state["origin"], dtype=np.float64).reshape(d)
            if m:
                if store._origin is None:
                    raise ValueError("store state has points but no origin")
                store._set_mirror(np.arange(m))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"invalid PointStore state: {exc!r}") from exc
        return store
