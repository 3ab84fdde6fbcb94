"""The context map: where in state space each action has one consistent outcome.

Per action ``a``, every transition becomes one point
``z = [phi(s), s' - s, onehot(s'_categorical), r, done]`` (``phi``: the state's
features, see ``StateSpace``) in a bounded ``PointStore``; ``refit()`` decomposes
each action's stored points with PCD. A PCD collection is a *context* of that
action: a region of state space where the action's outcome is consistent.

- ``lookup(states)``: the context of a state for action ``a`` is the collection
  whose s-marginal (the mixture of its pieces' Gaussians restricted to phi(s),
  each piece weighted by its share) codes phi(s) in the fewest bits; the
  *margin* is how many more bits the runner-up collection needs (0 on a
  boundary, large deep inside a context, ``inf`` where the action has a single
  context). The *signature* of a state is the tuple of its contexts over all
  actions, given a small integer id.
- ``outcomes(a, c)``: exact pooled statistics of the stored points PCD put in
  context ``c`` (weights, means and scatters, so merges lose nothing): count,
  mean reward, done rate, a linear model of s' - s given phi(s), and which
  signatures follow (from each stored point's mean next state; stored points are
  tight in z, which includes s' - s, so their members share a next state closely).

Context ids are 0..n_contexts(a)-1 for the current ``version``; ``version`` grows
whenever ``refit()`` changes the contexts, and signature ids are renumbered then
(a planner re-keys on a version change).

``add()`` only validates, encodes and appends to a per-action buffer; the buffer
is compressed into the store in chunks, and PCD runs in ``refit()`` (every
``refit_every`` transitions, or when called).
"""
from __future__ import annotations

import contextlib
import hashlib
import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass

import msgpack
import numpy as np

from .pcd import scatter_sum
from .spaces import StateSpace
from .backend import single_threaded_blas
from .store import PointStore, limit_blas_to_one_thread

__all__ = ["ContextMap", "LookupResult", "SNAPSHOT_FORMAT_VERSION"]

SNAPSHOT_MAGIC = b"CLSMAPv\x00"
# 2: PointStore states carry refresh_budget and absorb (format 1 still reads: the defaults)
# 3: stores may keep diagonal scatters (params.scatter; formats 1-2 read as full)
SNAPSHOT_FORMAT_VERSION = 3
_READABLE_FORMATS = (1, 2, 3)
_HEADER = struct.Struct("<8sIQ")  # magic, format version, payload length
_DIGEST_BYTES = 32  # sha256 of the payload
_NDARRAY_EXT = 1
_LN2 = np.log(2.0)
_LOOKUP_CHUNK_ELEMENTS = 1 << 18  # pieces x states x features per lookup pass
_QUADRATIC_MAX_FEATURES = 64  # lookups by one GEMM of quadratic features up to here (see _build_lookup_tables)


def lse_cut(most_terms: int) -> float:
    """The shifted log term below which a log-sum-exp of at most ``most_terms`` terms, one of them
    exp(0) = 1, leaves a term out: all such terms together are below 2^-54, half an ulp of 1."""
    return -54.0 * math.log(2.0) - math.log(max(1, most_terms))


_EXP_FLOOR = -700.0  # shifted log densities below this add nothing to a log-sum-exp (see _collection_log_densities)


_BLAS_CHECK = threading.local()  # when this thread last found BLAS at one thread (time.monotonic)
_BLAS_CHECK_EVERY_S = 1.0
_NO_CONTEXT = contextlib.nullcontext()


def _one_blas_thread():
    """`single_threaded_blas()` for a lookup, or a no-op context where this thread found BLAS at one
    thread already within the last second (a serving process sets it once at start): that check,
    two look-ups through threadpoolctl, was ~18 us of a 94 us one-state lookup on the 16-core host.
    A count raised meanwhile is seen within a second (until then lookups run on it: slower, the
    same values)."""
    now = time.monotonic()
    if now - getattr(_BLAS_CHECK, "single_at", -_BLAS_CHECK_EVERY_S) < _BLAS_CHECK_EVERY_S:
        return _NO_CONTEXT
    ctx = single_threaded_blas()
    if isinstance(ctx, contextlib.nullcontext):
        _BLAS_CHECK.single_at = now
    return ctx


@dataclass(frozen=True)
class LookupResult:
    """``contexts`` (n, A) int, ``margins`` (n, A) bits, ``signatures`` (n,) int,
    ``signature_tuples``: {signature id: tuple of contexts} for the signatures present."""

    contexts: np.ndarray
    margins: np.ndarray
    signatures: np.ndarray
    signature_tuples: dict


def _pack_default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"cannot snapshot arrays of dtype {arr.dtype}")
        header = msgpack.packb([arr.dtype.str, list(arr.shape)])
        return msgpack.ExtType(_NDARRAY_EXT, header + arr.tobytes())
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot snapshot {type(obj).__name__}")


def _unpack_ext(code, data):
    if code != _NDARRAY_EXT:
        raise ValueError(f"unknown extension type {code} in snapshot")
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(data)
    dtype_str, shape = unpacker.unpack()
    offset = unpacker.tell()
    dtype = np.dtype(dtype_str)
    if dtype.kind not in "biuf":
        raise ValueError(f"snapshot array of dtype {dtype} is not allowed")
    count = int(np.prod(shape)) if shape else 1
    body = data[offset:]
    if len(body) != count * dtype.itemsize:
        raise ValueError("snapshot array has the wrong number of bytes")
    return np.frombuffer(body, dtype=dtype).reshape(shape).copy()


def _copied_arrays(value):
    """``value`` (dicts, lists, tuples, arrays, scalars) with every array copied."""
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, dict):
        return {k: _copied_arrays(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_copied_arrays(v) for v in value)
    return value


def _seal(magic: bytes, payload: dict) -> bytes:
    """magic, format version, msgpack payload, sha256 of the payload."""
    body = msgpack.packb(payload, default=_pack_default, use_bin_type=True)
    return _HEADER.pack(magic, SNAPSHOT_FORMAT_VERSION, len(body)) + body + hashlib.sha256(body).digest()


def _unseal(data, magic: bytes, what: str) -> dict:
    """The payload of ``_seal(magic, ...)`` bytes; ValueError saying what is wrong."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"{what} must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) < _HEADER.size + _DIGEST_BYTES:
        raise ValueError(f"not a {what} (too short)")
    found, fmt, length = _HEADER.unpack_from(data)
    if found != magic:
        raise ValueError(f"not a {what} (bad magic bytes)")
    if fmt not in _READABLE_FORMATS:
        raise ValueError(f"{what} format {fmt} is not supported (this code reads {list(_READABLE_FORMATS)})")
    if len(data) != _HEADER.size + length + _DIGEST_BYTES:
        raise ValueError(f"corrupt {what} (length mismatch)")
    body = memoryview(data)[_HEADER.size:_HEADER.size + length]  # a view: no copy of a large payload
    if hashlib.sha256(body).digest() != data[_HEADER.size + length:]:
        raise ValueError(f"corrupt {what} (checksum mismatch)")
    try:
        return msgpack.unpackb(body, ext_hook=_unpack_ext, raw=False, strict_map_key=True)
    except ValueError:
        raise
    except Exception as exc:  # malformed payload behind a valid checksum (foreign writer)
        raise ValueError(f"corrupt {what}: {exc!r}") from exc


class _ActionModel:
    """The fitted contexts of one action, in the arrays lookup and outcomes need."""

    def __init__(self, n_contexts, piece_collection, piece_log_weight, piece_mean, piece_chol_inv,
                 piece_log_norm, point_ids, point_context, ctx_weight, ctx_n_points, ctx_mean, ctx_scatter,
                 next_context, next_signature, next_weight):
        self.n_contexts = int(n_contexts)
        self.piece_collection = piece_collection      # (K,) context of each piece (sorted)
        self.piece_log_weight = piece_log_weight      # (K,) ln(w_k / W)
        self.piece_mean = piece_mean                  # (K, F) s-marginal means
        self.piece_chol_inv = piece_chol_inv          # (K, F, F) inverse Cholesky of s-marginal covariances
        self.piece_log_norm = piece_log_norm          # (K,) -0.5 ln det(2 pi Sigma)
        self.point_ids = point_ids                    # (m,) ids of the stored points at fit time
        self.point_context = point_context            # (m,) their context
        self.ctx_weight = ctx_weight                  # (C,)
        self.ctx_n_points = ctx_n_points              # (C,)
        self.ctx_mean = ctx_mean                      # (C, dz) pooled mean of z
        self.ctx_scatter = ctx_scatter                # (C, k, k) pooled scatter of z[:k] = [phi(s), s' - s]
        self.next_context = next_context              # (P,) context of each (context, next signature) pair
        self.next_signature = next_signature          # (P,)
        self.next_weight = next_weight                # (P,)

    _FIELDS = ("n_contexts", "piece_collection", "piece_log_weight", "piece_mean", "piece_chol_inv",
               "piece_log_norm", "point_ids", "point_context", "ctx_weight", "ctx_n_points", "ctx_mean",
               "ctx_scatter", "next_context", "next_signature", "next_weight")

    def to_state(self) -> dict:
        return {k: getattr(self, k) for k in self._FIELDS}

    @classmethod
    def from_state(cls, state: dict) -> "_ActionModel":
        return cls(**{k: state[k] for k in cls._FIELDS})


class _FlushThreads:
    """Flush workers on threads of this process (``ContextMap.set_flush_threads``): action a's
    buffers on thread a % k, in order; the stores stay the map's own."""

    remote = False

    def __init__(self, k: int):
        from concurrent.futures import ThreadPoolExecutor

        # The stores' GEMMs must run on one BLAS thread (the same results as the store's own
        # limit gives in the caller's thread, and k threads of OpenBLAS's pool each would
        # thrash); OpenBLAS ignores a thread count set from another thread, so the flush
        # threads cannot limit it themselves: it is limited here, for the whole process.
        limit_blas_to_one_thread()
        self.n_threads = k
        self._executors = [ThreadPoolExecutor(1, thread_name_prefix=f"contextmap-flush{i}") for i in range(k)]

    def submit(self, a: int, store, rows):
        return self._executors[a % self.n_threads].submit(store.add, rows)

    def close(self) -> None:
        for ex in self._executors:
            ex.shutdown(wait=True)


class ContextMap:
    """Contexts of each action of a declared ``StateSpace``, learned from transitions.

    Parameters
    ----------
    space : StateSpace
    max_points_per_action : int
        Cap of each action's PointStore (memory is flat once reached).
    refit_every : int or None
        Re-decompose after this many added transitions (``None``: only on ``refit()``).
    reward_resolution : float
        eps of the reward and done coordinates of z.
    seed : int
        Kept for reproducible decomposers; PCD itself is deterministic.
    decomposer : callable or None
        ``decomposer(epsilon) -> estimator`` with PCD's fit/piece API;
        default ``PCD(epsilon=epsilon)``.
    flush_size : int or None
        Buffered transitions per action before compressing into the store
        (default ``min(1024, max_points_per_action)``).
    scatter : {"auto", "full", "diagonal"}
        What each stored point keeps of its own scatter (see ``PointStore``).
        "auto": full up to ``FULL_SCATTER_MAX_FEATURES`` features of z, diagonal
        above (a 38-dimension coloured-maze space encodes to 206 features: full
        scatters would take 347 MB per action at 1024 points, diagonal 1.7 MB).
    flush_threads : int
        0 (default): a full buffer is compressed into its store inside ``add``.
        ``k > 0``: by ``k`` background threads (action ``a`` on thread ``a % k``, so each
        store gets its buffers in the same order), and ``add`` returns once the rows are
        buffered: the actions' stores absorb side by side and beside the caller (their
        GEMMs and large array loops run without the GIL). Every store gets exactly the
        same ``add`` calls either way, so the stores are the same bit for bit; whatever
        reads a store (refit, snapshot, stats, export) waits for its buffers first. See
        ``set_flush_threads``.
    """

    FULL_SCATTER_MAX_FEATURES = 32
    PIECE_POINTS = 8  # nodes lighter than this many stored points (mean weight) are not split (_make_decomposer)

    def __init__(self, space: StateSpace, max_points_per_action: int = 2048, refit_every: int | None = 20000,
                 reward_resolution: float = 0.1, seed: int = 0, decomposer=None, flush_size: int | None = None,
                 scatter: str = "auto", flush_threads: int = 0):
        if not isinstance(space, StateSpace):
            raise ValueError(f"space must be a StateSpace, got {type(space).__name__}")
        if int(max_points_per_action) != max_points_per_action or max_points_per_action < 2:
            raise ValueError(f"max_points_per_action must be an integer >= 2, got {max_points_per_action!r}")
        if refit_every is not None and (int(refit_every) != refit_every or refit_every < 1):
            raise ValueError(f"refit_every must be a positive integer or None, got {refit_every!r}")
        if not np.isfinite(reward_resolution) or reward_resolution <= 0:
            raise ValueError(f"reward_resolution must be finite and > 0, got {reward_resolution!r}")
        self.space = space
        self.max_points_per_action = int(max_points_per_action)
        self.refit_every = None if refit_every is None else int(refit_every)
        self.reward_resolution = float(reward_resolution)
        self.seed = int(seed)
        self.decomposer = decomposer
        self.flush_size = int(flush_size) if flush_size is not None else min(1024, self.max_points_per_action)
        if self.flush_size < 1:
            raise ValueError(f"flush_size must be >= 1, got {flush_size!r}")
        if scatter not in ("auto", *PointStore.SCATTER_MODES):
            raise ValueError(f"scatter must be 'auto', 'full' or 'diagonal', got {scatter!r}")
        self.scatter = scatter

        F = space.n_features
        n_change = len(space.change_dims)
        cat = space.categorical_dims
        n_cat_feat = sum(space.dims[i].n_categories for i in cat)
        self._n_features = F
        self._n_change = n_change
        self._dz = F + n_change + n_cat_feat + 2
        # z of an all-continuous space is [s, s' - s, r, done] (_encode's in-place path)
        self._z_is_plain = all(d.kind == "continuous" for d in space.dims)
        res = space.feature_resolution
        self.z_resolution = np.concatenate([
            res,
            np.array([space.dims[i].resolution for i in space.change_dims]),
            np.concatenate([np.full(space.dims[i].n_categories, space.dims[i].resolution) for i in cat])
            if len(cat) else np.zeros(0),
            [self.reward_resolution, self.reward_resolution],
        ])
        A = space.n_actions
        self.scatter_mode_ = (scatter if scatter != "auto" else
                              "full" if self._dz <= self.FULL_SCATTER_MAX_FEATURES else "diagonal")
        # background flushes (flush_threads): per action, the buffers handed to its thread and not
        # yet absorbed, oldest first, as (future, buffer); spare buffers to swap in
        self._workers = None
        self._remote_newer = [False] * A  # a remote flush worker's copy is ahead of ours (ours: None)
        self._local_newer = [False] * A  # ours changed since the remote worker got it
        self._inflight: list[deque] = [deque() for _ in range(A)]
        self._spare: list[list] = [[] for _ in range(A)]
        self._store_list = [PointStore(self._dz, self.max_points_per_action, resolution=self.z_resolution,
                                       scatter=self.scatter_mode_) for _ in range(A)]
        self._pending = [np.empty((self.flush_size, self._dz)) for _ in range(A)]
        self._n_pending = np.zeros(A, dtype=np.int64)
        self._models: list[_ActionModel | None] = [None] * A
        self._dirty = np.zeros(A, dtype=bool)  # stored points changed since the action's last fit
        self.version = 0
        self.n_transitions = 0
        self._since_refit = 0
        self._signatures: dict[tuple, int] = {}
        # new signature ids are handed out under this lock: two threads looking up at once (a policy's
        # act and observe threads do) must not give two tuples one id (both reading the same len)
        self._signature_lock = threading.Lock()
        self._build_lookup_tables()
        self.set_flush_threads(flush_threads)

    # ------------------------------------------------------- background flushes
    # Buffers handed to a flush worker and not yet absorbed, per action, beyond which ``add``
    # waits for the oldest: the backlog (and the caller's lead over the stores) stays bounded.
    MAX_INFLIGHT_FLUSHES = 2

    @property
    def flush_threads(self) -> int:
        """Threads absorbing the actions' buffers (``set_flush_threads``; 0 also with other workers)."""
        return getattr(self._workers, "n_threads", 0)

    @property
    def flush_workers(self):
        """What absorbs full buffers beside ``add``: None (``add`` itself), thread workers
        (``set_flush_threads``) or the workers given to ``set_flush_workers``."""
        return self._workers

    def set_flush_threads(self, k: int) -> None:
        """Compress full buffers into the stores on ``k`` background threads (0: inside ``add``,
        the default; see the class docstring). Waits for the current workers' work first."""
        if int(k) != k or k < 0:
            raise ValueError(f"flush_threads must be an integer >= 0, got {k!r}")
        k = min(int(k), self.space.n_actions)
        self.set_flush_workers(_FlushThreads(k) if k else None)

    def set_flush_workers(self, workers) -> None:
        """Hand full buffers to ``workers`` (None: compress them inside ``add``). Waits for the
        current workers first (and takes their stores back), then closes them.

        ``workers.submit(a, store, rows)`` returns a future (``done()``, ``result()``, which raises
        if the add failed) of ``store.add(rows)`` on action ``a``'s store, each action's in the order
        submitted. Workers with ``remote = True`` keep their own copy of each store (in another
        process, say): ``push(a, state)`` replaces it by ``PointStore.to_state()`` (sent before a
        submit whenever this map's copy changed, e.g. by a refit), ``pull(a)`` returns its state
        after everything submitted (this map then takes it as its store: whatever reads a store
        here waits for that), ``summary(a)`` a dict of its ``n_points``, ``total_weight``, ``nbytes``
        and ``next_id`` (for ``stats`` and ``adopt_contexts``, without the whole state), and
        ``close()`` ends them. The stores get the same ``add`` calls either way, so they are the
        same bit for bit (tests/test_context_map_flush_threads.py, tests/test_services_store_processes.py).
        """
        self.wait_for_flushes()
        old, self._workers = self._workers, None
        if old is not None:
            old.close()
        A = self.space.n_actions
        self._remote_newer = [False] * A
        # a remote worker starts without this map's stores: each is pushed before its first add there
        self._local_newer = [bool(getattr(workers, "remote", False))] * A
        self._workers = workers

    def close(self) -> None:
        """Stop the flush workers (the stores are taken back first); the map goes on without them."""
        self.set_flush_workers(None)

    def wait_for_flushes(self) -> None:
        """Return once every buffer handed to a flush worker is in its store, and this map holds
        every store as it is now (taken back from remote workers). RuntimeError if a background
        flush failed (the rows it held were validated by ``add``: a bug or out of memory, not bad
        data)."""
        for a in range(len(self._inflight)):
            self._wait_inflight(a, 0)
        if self._workers is not None and getattr(self._workers, "remote", False):
            for a in range(len(self._inflight)):
                self._take_back(a)

    def _take_back(self, a: int) -> None:
        if self._remote_newer[a]:
            self._store_list[a] = PointStore.from_state(self._workers.pull(a))
            self._remote_newer[a] = False

    def _wait_inflight(self, a: int, keep: int) -> None:
        """Wait until at most ``keep`` of action ``a``'s buffers are in flight (oldest first)."""
        q = self._inflight[a]
        while len(q) > keep or (q and q[0][0].done()):
            future, buf = q.popleft()
            try:
                future.result()
            except Exception as exc:
                raise RuntimeError(f"compressing a buffer of action {self.space.actions[a]!r} into its store "
                                   f"failed: {type(exc).__name__}: {exc}") from exc
            self._spare[a].append(buf)

    def _store_summary(self, a: int) -> dict:
        """n_points, total_weight, nbytes and next_id of action a's store as it is now, without
        taking it back from a remote worker."""
        self._wait_inflight(a, 0)
        if self._workers is not None and self._remote_newer[a]:
            return self._workers.summary(a)
        st = self._store_list[a]
        return {"n_points": st.n_points, "total_weight": st.total_weight(), "nbytes": st.nbytes,
                "next_id": int(st._next_id)}

    @property
    def _stores(self) -> list:
        """Every action's PointStore, once its background flushes are in (see ``flush_workers``)."""
        self.wait_for_flushes()
        return self._store_list

    @_stores.setter
    def _stores(self, stores: list) -> None:
        self.wait_for_flushes()
        self._store_list = stores
        self._local_newer = [self._workers is not None and getattr(self._workers, "remote", False)] * len(stores)

    # ------------------------------------------------------------ encoding
    def _encode(self, states, next_states, rewards, done) -> np.ndarray:
        sp = self.space
        if self._z_is_plain:
            # every dimension continuous: z = [s, s' - s, r, done] written in place, the same values as
            # the general path below without its per-dimension feature loop and its column copies
            n, d = states.shape
            z = np.empty((n, self._dz))
            z[:, :d] = states
            np.subtract(next_states, states, out=z[:, d:2 * d])
            z[:, 2 * d] = rewards
            z[:, 2 * d + 1] = done
            return z
        parts = [sp.features(states), sp.changes(states, next_states)]
        for i in sp.categorical_dims:
            n_cat = sp.dims[i].n_categories
            block = np.zeros((len(states), n_cat))
            block[np.arange(len(states)), next_states[:, i].astype(np.int64)] = 1.0
            parts.append(block)
        parts.append(rewards[:, None])
        parts.append(done[:, None].astype(np.float64))
        return np.concatenate(parts, axis=1)

    def _next_states_of(self, z: np.ndarray) -> np.ndarray:
        """Representative next state of z rows (e.g. stored point means)."""
        sp = self.space
        F, C = self._n_features, self._n_change
        s = sp.states_from_features(z[:, :F])
        nxt = s.copy()
        idx = sp.change_dims
        nxt[:, idx] = s[:, idx] + z[:, F:F + C]
        for k, i in enumerate(idx):
            if sp.dims[i].kind == "circular":
                nxt[:, i] = np.pi - np.mod(np.pi - nxt[:, i], 2 * np.pi)
        j = F + C
        for i in sp.categorical_dims:
            n_cat = sp.dims[i].n_categories
            nxt[:, i] = np.argmax(z[:, j:j + n_cat], axis=1)
            j += n_cat
        return nxt

    # ----------------------------------------------------------------- add
    def add(self, states, actions, next_states, rewards, done) -> int:
        """Add a batch of transitions; returns how many. Validates everything
        first: on a ValueError the map is unchanged. When this batch triggers the
        automatic refit (``refit_every``) and that fails, the RuntimeError comes
        after the batch was stored (it is not lost; do not resend it)."""
        self._refuse_if_serving("add transitions")
        sp = self.space
        states = sp.validate_states(states, "states")
        n = states.shape[0]
        next_states = sp.validate_states(next_states, "next_states")
        if next_states.shape[0] != n:
            raise ValueError(f"next_states has {next_states.shape[0]} rows, states has {n}")
        actions = sp.action_index(actions)
        if actions.shape != (n,):
            raise ValueError(f"actions must have shape ({n},), got {actions.shape}")
        try:
            rewards = np.asarray(rewards, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"rewards must be numeric: {exc}") from exc
        if rewards.shape != (n,):
            raise ValueError(f"rewards must have shape ({n},), got {rewards.shape}")
        if not np.all(np.isfinite(rewards)):
            raise ValueError(f"rewards has a non-finite value at index {int(np.argmax(~np.isfinite(rewards)))}")
        done_arr = np.asarray(done)
        if done_arr.shape != (n,):
            raise ValueError(f"done must have shape ({n},), got {done_arr.shape}")
        if done_arr.dtype != np.bool_:
            if done_arr.dtype.kind not in "iuf" or not np.all(np.isin(done_arr, (0, 1))):
                raise ValueError("done must be booleans (or 0/1)")
            done_arr = done_arr.astype(bool)
        if n == 0:
            return 0

        z = self._encode(states, next_states, rewards, done_arr)
        if self.space.n_actions == 1:
            self._append(0, z, None)
        else:
            # each action's rows in arrival order, gathered straight into its pending buffer
            order = np.argsort(actions, kind="stable")
            bounds = np.searchsorted(actions[order], np.arange(self.space.n_actions + 1))
            for a in range(self.space.n_actions):
                if bounds[a + 1] > bounds[a]:
                    self._append(a, z, order[bounds[a]:bounds[a + 1]])
        self.n_transitions += n
        self._since_refit += n
        if self.refit_every is not None and self._since_refit >= self.refit_every:
            self.refit()
        return n

    def _append(self, a: int, z: np.ndarray, rows: np.ndarray | None) -> None:
        """Buffer rows `rows` of z (all of z if None) for action a, flushing full buffers to its store."""
        total = len(z) if rows is None else len(rows)
        start = 0
        while start < total:
            buf = self._pending[a]  # (a background flush swaps in another buffer)
            k = int(self._n_pending[a])
            take = min(total - start, self.flush_size - k)
            if rows is None:
                buf[k:k + take] = z[start:start + take]
            else:
                # (mode="clip": the rows come from argsort, always valid; "raise" would buffer `out`)
                np.take(z, rows[start:start + take], axis=0, out=buf[k:k + take], mode="clip")
            self._n_pending[a] = k + take
            start += take
            if self._n_pending[a] == self.flush_size:
                if self._workers is None:
                    self._flush(a)
                else:
                    self._flush_in_background(a)

    def _flush(self, a: int) -> None:
        """Compress action a's buffer into its store now (after its background flushes)."""
        k = int(self._n_pending[a])
        if k:
            self._wait_inflight(a, 0)
            if self._workers is not None and getattr(self._workers, "remote", False):
                self._take_back(a)
                self._local_newer[a] = True
            self._store_list[a].add(self._pending[a][:k])
            self._n_pending[a] = 0
            self._dirty[a] = True

    def _flush_in_background(self, a: int) -> None:
        """Hand action a's buffer to its flush worker and buffer into a spare one."""
        k = int(self._n_pending[a])
        if not k:
            return
        buf = self._pending[a]
        workers = self._workers
        store = self._store_list[a]
        if getattr(workers, "remote", False):
            if self._local_newer[a]:
                self._wait_inflight(a, 0)
                workers.push(a, store.to_state())
                self._local_newer[a] = False
            # the worker's copy is the store now: this one is dropped (taken back when read)
            self._remote_newer[a] = True
            self._store_list[a] = store = None
        future = workers.submit(a, store, buf[:k])
        self._inflight[a].append((future, buf))
        self._pending[a] = self._spare[a].pop() if self._spare[a] else np.empty_like(buf)
        self._n_pending[a] = 0
        self._dirty[a] = True
        self._wait_inflight(a, self.MAX_INFLIGHT_FLUSHES)

    # --------------------------------------------------------------- refit
    def _make_decomposer(self):
        if self.decomposer is not None:
            return self.decomposer(self.z_resolution.copy())
        from .pcd import PCD
        # Nodes lighter than PIECE_POINTS stored points' mean weight are not split: the pieces (about
        # 2 x max_pieces at most) are bounded by the store's cap, not by the map's structure. CHOP holds
        # a (dz, dz) covariance per undecided node (it frees pruned subtrees as it grows), so this also
        # bounds a refit's memory (coloured maze, dz = 206, 1,024 points per action: the refit peak was
        # 677 -> 454 MB with the cap, and the refit process stayed under 270 MB with 74-84 contexts in
        # the session-7 soaks, bench/RESULTS_soak.md).
        return PCD(epsilon=self.z_resolution.copy(),
                   max_pieces=max(1, self.max_points_per_action // self.PIECE_POINTS))

    def refit(self) -> bool:
        """Flush buffers and re-decompose every action whose points changed.
        Returns whether the contexts changed (then ``version`` was bumped). If a
        decomposition fails, RuntimeError names the action and no context changes."""
        self._refuse_if_serving("refit")
        for a in range(self.space.n_actions):
            self._flush(a)
        self._since_refit = 0
        todo = [a for a in range(self.space.n_actions) if self._dirty[a]]
        if not todo:
            return False
        fitted = {}
        for a in todo:
            fitted[a] = self._fit_action(a)
        # commit only after every fit succeeded
        for a in todo:
            self._models[a] = fitted[a]
            self._dirty[a] = False
            self._stores[a].pop_changed()
            self._local_newer[a] = self._workers is not None and getattr(self._workers, "remote", False)
        self.version += 1
        self._signatures = {}
        self._build_lookup_tables()
        self._compute_next_signatures()
        return True

    _CONTEXTS_MAGIC = b"CLSCTXv\x00"

    def export_contexts(self) -> bytes:
        """The contexts alone (models, signatures, version; no stored points), for
        ``adopt_contexts`` on the map this one was copied from: what a refit process
        sends back (a fraction of a snapshot), with a sha256 like snapshots."""
        self._refuse_if_serving("export contexts")
        A = self.space.n_actions
        payload = {
            "space": self.space.to_dict(), "version": self.version, "n_transitions": self.n_transitions,
            "dirty": self._dirty, "next_ids": [int(self._store_summary(a)["next_id"]) for a in range(A)],
            "models": [None if m is None else m.to_state() for m in self._models],
            "signatures": self.signature_table(),
            "reward_resolution": self.reward_resolution,  # (for serving_copy; adopt_contexts ignores it)
        }
        return _seal(self._CONTEXTS_MAGIC, payload)

    _serving_only = False

    @classmethod
    def serving_copy(cls, data) -> "ContextMap":
        """A read-only map from ``export_contexts()`` bytes: ``lookup``, ``outcomes``,
        ``n_contexts``, ``signature_table`` and ``version`` as on the exporting map, without
        its stores (what a replica that answers queries needs; a fraction of a snapshot's
        memory). ``add``, ``refit``, ``snapshot`` and ``export_contexts`` raise ValueError.
        ValueError too if the bytes are foreign or corrupt."""
        p = _unseal(data, cls._CONTEXTS_MAGIC, "ContextMap contexts export")
        try:
            space = StateSpace.from_dict(p["space"])
            # smallest stores and buffers: a serving copy never adds
            cm = cls(space, max_points_per_action=2, refit_every=None, flush_size=1,
                     reward_resolution=float(p.get("reward_resolution", 0.1)))
            A = space.n_actions
            if len(p["models"]) != A:
                raise ValueError("exported contexts do not hold one model per action")
            cm._models = [None if m is None else _ActionModel.from_state(m) for m in p["models"]]
            cm._signatures = {tuple(int(c) for c in row): i for i, row in enumerate(p["signatures"])}
            cm.version = int(p["version"])
            cm.n_transitions = int(p["n_transitions"])
            cm._build_lookup_tables()
        except ValueError:
            raise
        except Exception as exc:  # malformed payload behind a valid checksum (foreign writer)
            raise ValueError(f"corrupt ContextMap contexts export: {exc!r}") from exc
        cm._serving_only = True
        return cm

    def _refuse_if_serving(self, what: str) -> None:
        if self._serving_only:
            raise ValueError(f"this is a serving copy (ContextMap.serving_copy: contexts only, no stores); "
                             f"it cannot {what}")

    def adopt_contexts(self, fitted) -> bool:
        """Take the contexts of ``fitted``: a copy of this map refitted elsewhere, or
        its ``export_contexts()`` bytes.

        A service refits a snapshot in another process while this map goes on
        ingesting; adopting keeps this map's stores (nothing is replayed or
        buffered, so memory stays flat however long the refit takes) and takes
        the copy's contexts, signatures and outcome statistics as of the copy's
        points. Actions whose points changed since the copy was taken stay due
        for the next refit. Returns whether the contexts changed; ValueError if
        ``fitted`` is not a refitted copy of this map.
        """
        if isinstance(fitted, ContextMap):
            fitted = fitted.export_contexts()
        p = _unseal(fitted, self._CONTEXTS_MAGIC, "ContextMap contexts export")
        if p["space"] != self.space.to_dict():
            raise ValueError("adopt_contexts needs a refitted copy of this map (same space)")
        if p["n_transitions"] > self.n_transitions:
            raise ValueError(f"the copy has seen {p['n_transitions']} transitions, this map only "
                             f"{self.n_transitions}: it is not a copy of this map")
        if p["version"] <= self.version:
            return False
        A = self.space.n_actions
        models = [None if m is None else _ActionModel.from_state(m) for m in p["models"]]
        if len(models) != A:
            raise ValueError("exported contexts do not hold one model per action")
        theirs_dirty = np.asarray(p["dirty"], dtype=bool).reshape(A)
        for a in range(A):
            # new points here since the copy (its refit flushed and fitted everything it had)
            self._dirty[a] = bool(theirs_dirty[a] or self._store_summary(a)["next_id"] != p["next_ids"][a]
                                  or self._n_pending[a] > 0)
        self._models = models
        self._signatures = {tuple(int(c) for c in row): i for i, row in enumerate(p["signatures"])}
        self.version = int(p["version"])
        self._since_refit = self.n_transitions - int(p["n_transitions"])
        self._build_lookup_tables()
        return True

    def _fit_action(self, a: int) -> _ActionModel:
        store = self._stores[a]
        Z = np.array(store.means_)
        w = np.array(store.weights_)
        S = np.array(store.scatters_)
        m = len(w)
        if m >= 2:
            est = self._make_decomposer()
            try:
                # one BLAS thread: PCD's matrices are small, and a multi-threaded BLAS
                # beside ingest threads on a busy machine made a refit 10x slower
                with single_threaded_blas():
                    est.fit(Z, sample_weight=w, point_scatter=S)
            except Exception as exc:  # name the action; the map itself stays as it was
                raise RuntimeError(f"decomposing action {self.space.actions[a]!r} ({m} stored points) failed: "
                                   f"{type(exc).__name__}: {exc}") from exc
            piece_w = np.asarray(est.piece_weights_, dtype=np.float64)
            piece_mu = np.asarray(est.piece_means_, dtype=np.float64)
            piece_cov = np.asarray(est.piece_covariances_, dtype=np.float64)
            piece_coll = np.asarray(est.piece_collection_, dtype=np.int64)
            labels = np.asarray(est.labels_, dtype=np.int64)
            n_ctx = int(est.n_clusters_)
        else:  # one point: one context, one piece
            piece_w = w.copy()
            piece_mu = Z.copy()
            piece_cov = (S / w[:, None, None]).copy() if S.ndim == 3 else (np.eye(S.shape[1]) * (S / w[:, None])[:, None, :])
            piece_coll = np.zeros(1, dtype=np.int64)
            labels = np.zeros(m, dtype=np.int64)
            n_ctx = 1

        # s-marginal of each piece, floored at eps^2/12 (a value known to +-eps/2)
        F = self._n_features
        eps_s = self.z_resolution[:F]
        cov_s = piece_cov[:, :F, :F] + np.diag(eps_s ** 2 / 12.0)
        chol = np.linalg.cholesky(cov_s)
        chol_inv = np.linalg.inv(chol)
        log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
        log_norm = -0.5 * (log_det + F * np.log(2 * np.pi))
        order = np.argsort(piece_coll, kind="stable")

        # exact pooled statistics of each context from its stored points
        dz = self._dz
        ctx_w = np.bincount(labels, weights=w, minlength=n_ctx)
        ctx_n = np.bincount(labels, minlength=n_ctx).astype(np.int64)
        ctx_mean = np.zeros((n_ctx, dz))
        np.add.at(ctx_mean, labels, Z * w[:, None])
        ctx_mean /= np.maximum(ctx_w, 1e-300)[:, None]
        # pooled scatter of [phi(s), s' - s] only: all that outcomes() uses (the one-hot
        # next categories, r and done would make it (dz, dz): 2.8x more in the coloured maze)
        k = self._n_features + self._n_change
        dev = Z[:, :k] - ctx_mean[labels, :k]
        Sk = S[:, :k] if S.ndim == 2 else S[:, :k, :k]
        ctx_scatter = np.zeros((n_ctx, k, k))
        # one (k, k) product per context: no (m, k, k) temporary
        for c in range(n_ctx):
            rows = np.flatnonzero(labels == c)
            if len(rows):
                dc = dev[rows]
                ctx_scatter[c] = (dc * w[rows, None]).T @ dc + scatter_sum(Sk[rows])
        return _ActionModel(
            n_contexts=n_ctx, piece_collection=piece_coll[order],
            piece_log_weight=np.log(piece_w[order] / piece_w.sum()), piece_mean=piece_mu[order][:, :F].copy(),
            piece_chol_inv=chol_inv[order], piece_log_norm=log_norm[order],
            point_ids=np.array(store.ids_), point_context=labels, ctx_weight=ctx_w, ctx_n_points=ctx_n,
            ctx_mean=ctx_mean, ctx_scatter=ctx_scatter, next_context=np.zeros(0, dtype=np.int64),
            next_signature=np.zeros(0, dtype=np.int64), next_weight=np.zeros(0))

    def _compute_next_signatures(self) -> None:
        """Which signature follows each context, from the stored points' mean next states."""
        for a, model in enumerate(self._models):
            if model is None:
                continue
            store = self._stores[a]
            nxt = self._next_states_of(np.array(store.means_))
            sig = self._lookup_validated(nxt).signatures
            n_sig = max(len(self._signatures), 1)
            key = model.point_context * n_sig + sig
            uniq, inv = np.unique(key, return_inverse=True)
            model.next_context = uniq // n_sig
            model.next_signature = uniq % n_sig
            model.next_weight = np.bincount(inv, weights=np.array(store.weights_), minlength=len(uniq))

    # -------------------------------------------------------------- lookup
    def _build_lookup_tables(self) -> None:
        """Stack every action's pieces so lookup is one batched pass."""
        A = self.space.n_actions
        means, chols, consts, segs, coll_action = [], [], [], [], []
        self._ctx_offset = np.zeros(A + 1, dtype=np.int64)
        self._fitted_actions = []
        k = 0
        c_total = 0
        for a in range(A):
            model = self._models[a]
            n_ctx = 1 if model is None else model.n_contexts
            self._ctx_offset[a + 1] = self._ctx_offset[a] + n_ctx
            if model is None:
                continue
            self._fitted_actions.append(a)
            means.append(model.piece_mean)
            chols.append(model.piece_chol_inv)
            consts.append(model.piece_log_weight + model.piece_log_norm)
            # start of each collection's run of pieces (pieces are sorted by collection)
            starts = np.searchsorted(model.piece_collection, np.arange(model.n_contexts))
            segs.append(starts + k)
            coll_action.append((a, c_total, c_total + model.n_contexts))
            k += len(model.piece_collection)
            c_total += model.n_contexts
        F = self._n_features
        self._lk_mean = np.concatenate(means) if means else np.zeros((0, F))
        self._lk_chol = np.concatenate(chols) if chols else np.zeros((0, F, F))
        self._lk_const = np.concatenate(consts) if consts else np.zeros(0)
        self._lk_seg = np.concatenate(segs) if segs else np.zeros(0, dtype=np.int64)
        # The models' piece arrays become views of the stacked tables (the same values): one
        # copy of the (K, F, F) inverse Cholesky factors, not two (83 KB a piece at F = 102).
        k = 0
        for a in self._fitted_actions:
            model = self._models[a]
            n_pieces = len(model.piece_collection)
            model.piece_mean = self._lk_mean[k:k + n_pieces]
            model.piece_chol_inv = self._lk_chol[k:k + n_pieces]
            k += n_pieces
        # Every piece's quadratic form as one matrix: (x - mu)' P (x - mu) = [x_i x_j (i <= j), x, 1] . q
        # with P = L'L (L = piece_chol_inv), so a lookup is one (n, F(F+1)/2 + F + 1) x (.., K) GEMM
        # instead of K small (n, F) x (F, F) products and a (K, n, F) temporary. Up to
        # _QUADRATIC_MAX_FEATURES features (the table has F(F+1)/2 + F + 1 rows per piece).
        K = len(self._lk_const)
        # collection of every piece: the max-shift of each collection's log-sum-exp
        coll_sizes = np.diff(np.r_[self._lk_seg, K])
        self._lk_piece_coll = np.repeat(np.arange(len(self._lk_seg)), coll_sizes)
        self._lk_lse_cut = lse_cut(int(coll_sizes.max()) if K else 1)
        self._lk_quad = None
        if K and F <= _QUADRATIC_MAX_FEATURES:
            L = self._lk_chol
            # P = L'L per piece: a batched matmul, 5x the speed of einsum "kji,kjl->kil" (0.4 vs 2.2 ms at
            # K 261, F 16), in every refit and every replica a policy installs
            P = np.matmul(L.transpose(0, 2, 1), L)
            iu = np.triu_indices(F)
            # About the pieces' common centre, not the origin: the expanded form cancels
            # x'Px against mu'Pmu, so it must not be taken far from where the pieces are.
            self._lk_centre = self._lk_mean.mean(axis=0)
            mu = self._lk_mean - self._lk_centre
            Pmu = np.einsum("kij,kj->ki", P, mu)
            quad = np.concatenate([
                (P[:, iu[0], iu[1]] * np.where(iu[0] == iu[1], 1.0, 2.0)).T,  # x_i x_j terms, i <= j
                -2.0 * Pmu.T,
                np.einsum("ki,ki->k", mu, Pmu)[None, :],
            ])
            # log density = const - q/2: the -1/2 and the constant (the feature 1's row) go into the
            # table, so the GEMM's output is the log densities, (K, b), pieces along rows
            quad *= -0.5
            quad[-1] += self._lk_const
            self._lk_quad = np.ascontiguousarray(quad.T)
            self._lk_iu = iu
        # Every action's collections in one (A, C_max) grid (-inf where an action has fewer), so the
        # best and runner-up context of all actions are a handful of array calls, not a loop per action.
        c_max = max([c1 - c0 for _, c0, c1 in coll_action], default=1)
        self._lk_grid = (A, c_max)
        self._lk_grid_pos = np.concatenate([a * c_max + np.arange(c1 - c0) for a, c0, c1 in coll_action]) \
            if coll_action else np.zeros(0, dtype=np.int64)
        # -inf, but 0 in the first cell of an unfitted action: its context is 0 with an infinite margin
        # (best 0 against -inf), as a fitted action's single context gets
        self._lk_grid_fill = np.full(A * c_max, -np.inf)
        self._lk_grid_fill[[a * c_max for a in range(A) if self._models[a] is None]] = 0.0
        self._lk_grid_rows = (np.arange(A) * c_max)[:, None]  # first grid row of each action
        self._lk_actions = np.arange(A)
        # phi(s) = s when every dimension is continuous: no per-dimension feature loop per lookup
        self._lk_phi_is_state = all(d.kind == "continuous" for d in self.space.dims)

    def lookup(self, states) -> LookupResult:
        """Context, margin (bits) and signature of each state (n, n_dims).

        It reads only the fitted tables (and records new signatures), which ``add`` never changes:
        one thread may look up while others add or look up (new signature ids are handed out under
        a lock); not while ``refit`` or ``adopt_contexts`` runs."""
        if not (self._lk_phi_is_state and type(states) is np.ndarray and states.dtype == np.float64
                and states.ndim == 2 and states.shape[1] == self._n_features and np.isfinite(states).all()):
            # (all-continuous float64 rows of the right width, finite: what validate_states checks for
            # such a space, without its per-dimension Python loops, ~10 us of a one-state lookup)
            states = self.space.validate_states(states, "states")
        return self._lookup_validated(states)

    def _lookup_validated(self, states: np.ndarray) -> LookupResult:
        n = states.shape[0]
        A = self.space.n_actions
        if not (len(self._lk_const) and n):
            contexts = np.zeros((n, A), dtype=np.int64)
            margins = np.full((n, A), np.inf)
        else:
            phi = states if self._lk_phi_is_state else self.space.features(states)
            K, F = self._lk_mean.shape
            if self._lk_quad is not None:
                step = max(1, _LOOKUP_CHUNK_ELEMENTS // max(self._lk_quad.shape))  # (K, Q) table
            else:
                step = max(1, _LOOKUP_CHUNK_ELEMENTS // max(1, K * F))  # bounds the (K, chunk, F) temporaries
            if step >= n:
                contexts, margins = self._best_contexts(phi)
            else:
                contexts = np.empty((n, A), dtype=np.int64)
                margins = np.empty((n, A))
                for lo in range(0, n, step):
                    hi = min(n, lo + step)
                    contexts[lo:hi], margins[lo:hi] = self._best_contexts(phi[lo:hi])
        sigs, tuples = self._signature_ids(contexts)
        return LookupResult(contexts=contexts, margins=margins, signatures=sigs, signature_tuples=tuples)

    def _best_contexts(self, phi: np.ndarray):
        """(b, A) best context and (b, A) margin in bits (best against runner-up) of phi rows."""
        if len(phi) == 1:
            return self._best_contexts_of_one(phi)
        # one BLAS thread: the GEMMs are small, and a multi-threaded OpenBLAS on a busy 2-core
        # machine made a 64-state lookup 3-6x slower than one thread
        with _one_blas_thread():
            coll = self._collection_log_densities(self._log_densities(phi))  # (C, b)
        b = len(phi)
        A, c_max = self._lk_grid
        # (A, c_max, b): states along the contiguous axis, so every reduction below is vectorised
        grid = np.empty((A * c_max, b))
        grid[:] = self._lk_grid_fill[:, None]
        grid[self._lk_grid_pos] = coll
        grid = grid.reshape(A, c_max, b)
        best = np.argmax(grid, axis=1)                                    # (A, b)
        top = grid.max(axis=1)
        # the best cell of every (action, state) to -inf: grid is a fresh array, reused for the runner-up
        grid.reshape(-1)[(self._lk_grid_rows + best) * b + np.arange(b)] = -np.inf
        margins = (top - grid.max(axis=1)) / _LN2
        return best.T, margins.T

    def _best_contexts_of_one(self, phi: np.ndarray):
        """`_best_contexts` of one row (an act query's state): the same products and sums (the same
        values), on 1-D arrays, with about a third fewer numpy calls (each a few us)."""
        with _one_blas_thread():
            log_p = self._log_densities(phi)[:, 0]
        coll = self._collection_log_densities(log_p)  # (C,)
        A, c_max = self._lk_grid
        grid = self._lk_grid_fill.copy()
        grid[self._lk_grid_pos] = coll
        grid = grid.reshape(A, c_max)
        best = grid.argmax(axis=1)  # (A,)
        at = self._lk_actions
        top = grid[at, best]
        grid[at, best] = -np.inf  # (a copy: the fill table stays as it was)
        margins = (top - grid.max(axis=1)) / _LN2
        return best[None, :], margins[None, :]

    def _log_densities(self, phi: np.ndarray) -> np.ndarray:
        """(K, b) log of each piece's weighted s-marginal density at each phi row."""
        if self._lk_quad is not None:
            F = phi.shape[1]
            iu = self._lk_iu
            nq = len(iu[0])
            x = (phi - self._lk_centre).T                                  # (F, b)
            feat = np.empty((nq + F + 1, len(phi)))
            np.multiply(x[iu[0]], x[iu[1]], out=feat[:nq])
            feat[nq:nq + F] = x
            feat[nq + F] = 1.0
            return self._lk_quad @ feat
        diff = phi[None, :, :] - self._lk_mean[:, None, :]                   # (K, b, F)
        y = np.matmul(diff, self._lk_chol.transpose(0, 2, 1))                 # (K, b, F)
        return self._lk_const[:, None] - 0.5 * np.einsum("kbf,kbf->kb", y, y)

    def _collection_log_densities(self, log_p: np.ndarray) -> np.ndarray:
        """(C, b) log-sum-exp of each collection's pieces from (K, b): shifted by the collection's
        max, then one exp, one segment sum and one log (np.logaddexp.reduceat is ~10x slower)."""
        seg = self._lk_seg
        top = np.maximum.reduceat(log_p, seg, axis=0)
        shifted = np.subtract(log_p, top[self._lk_piece_coll], out=log_p)
        # Only the pieces within _lk_lse_cut of their collection's best add to its sum: together the
        # others are below half an ulp of the best's own exp(0) = 1 (the sums as before, to one ulp).
        # numpy's exp without AVX-512 takes 12-25 ns a value, most of a 64-state lookup on such a CPU.
        near = shifted > self._lk_lse_cut
        if np.count_nonzero(near) * 4 < near.size:
            terms = np.zeros_like(shifted)
            terms[near] = np.exp(shifted[near])
        else:
            # Floored at -700 (exp 1e-304): exp of far-below-range values takes numpy's slow path.
            terms = np.exp(np.maximum(shifted, _EXP_FLOOR, out=shifted), out=shifted)
        return top + np.log(np.add.reduceat(terms, seg, axis=0))

    def _signature_ids(self, contexts: np.ndarray):
        n, A = contexts.shape
        if n == 0:
            return np.zeros(0, dtype=np.int64), {}
        if n == 1:  # one state (an act query): no sort
            t = tuple(contexts[0].tolist())
            sid = self._signatures.get(t)
            if sid is None:
                sid = self._new_signature_id(t)
            return np.array([sid], dtype=np.int64), {sid: t}
        radix = np.diff(self._ctx_offset)
        if float(np.prod(radix.astype(np.float64))) < 2 ** 62:
            mult = np.concatenate([[1], np.cumprod(radix[:-1])]).astype(np.int64)
            keys = contexts @ mult
            uniq, first, inv = np.unique(keys, return_index=True, return_inverse=True)
            rows = contexts[first]
        else:
            rows, inv = np.unique(contexts, axis=0, return_inverse=True)
        ids = np.empty(len(rows), dtype=np.int64)
        tuples = {}
        for r, row in enumerate(rows.tolist()):
            t = tuple(row)
            sid = self._signatures.get(t)
            if sid is None:
                sid = self._new_signature_id(t)
            ids[r] = sid
            tuples[sid] = t
        return ids[inv.reshape(-1)], tuples

    def _new_signature_id(self, t: tuple) -> int:
        """The id of signature t, a new one if no thread gave it one meanwhile."""
        with self._signature_lock:
            sid = self._signatures.get(t)
            if sid is None:
                sid = self._signatures[t] = len(self._signatures)
            return sid

    def signature_table(self) -> np.ndarray:
        """(n_signatures, A): the tuple of contexts of every signature id so far."""
        with self._signature_lock:  # (a lookup in another thread may add one meanwhile)
            items = list(self._signatures.items())
        table = np.zeros((len(items), self.space.n_actions), dtype=np.int64)
        for t, sid in items:
            table[sid] = t
        return table

    # ------------------------------------------------------------ outcomes
    def n_contexts(self, action=None) -> int:
        """Contexts of one action (id or name), or of all actions together."""
        counts = np.diff(self._ctx_offset)
        if action is None:
            return int(counts.sum())
        return int(counts[self._action_id(action)])

    def _action_id(self, action) -> int:
        return int(self.space.action_index(np.array([action]))[0])

    def outcomes(self, action, context: int) -> dict:
        """What is known of ``action`` in ``context``: count (weight of transitions),
        n_points (stored points), mean_reward, done_rate, next_signatures
        {signature id: weight}, mean_state, mean_change, and the linear model
        ``s' - s ~ coef @ phi(s) + intercept`` (coef (n_change, n_features)) with its
        residual covariance."""
        a = self._action_id(action)
        n_ctx = self.n_contexts(a)
        if int(context) != context or not 0 <= context < n_ctx:
            raise ValueError(f"action {self.space.actions[a]!r} has contexts 0..{n_ctx - 1}, got {context!r}")
        model = self._models[a]
        F, C = self._n_features, self._n_change
        if model is None:
            return {"count": 0.0, "n_points": 0, "mean_reward": float("nan"), "done_rate": float("nan"),
                    "next_signatures": {}, "mean_state": None, "mean_change": None, "model": None}
        c = int(context)
        W = float(model.ctx_weight[c])
        mean = model.ctx_mean[c]
        k = F + C  # maps before format 3 kept the whole (dz, dz) scatter: its leading block is this one
        cov = model.ctx_scatter[c][:k, :k] / max(W, 1e-300) + np.diag(self.z_resolution[:k] ** 2 / 12.0)
        s_idx = slice(0, F)
        d_idx = slice(F, F + C)
        css = cov[s_idx, s_idx]
        cds = cov[d_idx, s_idx]
        coef = np.linalg.solve(css, cds.T).T
        intercept = mean[d_idx] - coef @ mean[s_idx]
        resid = cov[d_idx, d_idx] - coef @ cds.T
        sel = model.next_context == c
        nxt = {int(s): float(wt) for s, wt in zip(model.next_signature[sel], model.next_weight[sel])}
        return {
            "count": W, "n_points": int(model.ctx_n_points[c]),
            "mean_reward": float(mean[-2]), "done_rate": float(mean[-1]),
            "next_signatures": nxt,
            "mean_state": self.space.states_from_features(mean[None, :F])[0],
            "mean_change": mean[d_idx].copy(),
            "model": {"coef": coef, "intercept": intercept, "residual_cov": resid},
        }

    def stats(self) -> dict:
        A = self.space.n_actions
        summaries = [self._store_summary(a) for a in range(A)]
        mem = (sum(s["nbytes"] for s in summaries) + sum(p.nbytes for p in self._pending)
               + sum(b.nbytes for spare in self._spare for b in spare))
        for model in self._models:
            if model is not None:
                mem += sum(v.nbytes for v in model.to_state().values() if isinstance(v, np.ndarray))
        return {
            "version": self.version,
            "transitions": self.n_transitions,
            "points_stored": [s["n_points"] for s in summaries],
            "points_pending": self._n_pending.tolist(),
            "weights": [s["total_weight"] + float(self._n_pending[a]) for a, s in enumerate(summaries)],
            "contexts": [self.n_contexts(a) for a in range(A)],
            "pieces": [0 if m is None else len(m.piece_collection) for m in self._models],
            "signatures": len(self._signatures),
            "memory_bytes": int(mem),
        }

    # ------------------------------------------------------------ snapshot
    def snapshot(self) -> bytes:
        """Bytes that ``ContextMap.restore`` turns back into an identical map
        (magic, format version, msgpack payload, sha256 checksum)."""
        return _seal(SNAPSHOT_MAGIC, self._snapshot_payload())

    def snapshot_later(self):
        """``snapshot()`` as of now, packed later: the map's state is copied now (a few ms) and the
        returned function packs and checksums that copy (the slow part: ~10x longer) when called,
        so a caller that locks the map around this call need not hold the lock while packing.
        Costs one copy of the state until the function is called and dropped."""
        payload = _copied_arrays(self._snapshot_payload())
        return lambda: _seal(SNAPSHOT_MAGIC, payload)

    def refit_handover(self):
        """What a refit elsewhere needs, as of now, packed later (like ``snapshot_later``):
        ``restore`` of the bytes, ``refit()`` and ``export_contexts()`` there give the contexts
        that ``adopt_contexts`` here takes, as with a full snapshot. The models of actions due
        for a refit (about to be replaced) and the signature table are left out: for a map
        whose every action has new points that is the stores alone, so neither this map's copy
        nor the refit process holds the old contexts (tens of MB on wide spaces). Not a
        snapshot: lookups on a map restored from it see those actions as unfitted."""
        payload = _copied_arrays(self._snapshot_payload(for_refit=True))
        return lambda: _seal(SNAPSHOT_MAGIC, payload)

    def _snapshot_payload(self, for_refit: bool = False) -> dict:
        """What a snapshot holds (``for_refit``: what ``refit_handover`` holds); its arrays are the
        map's own (views), not copies."""
        self._refuse_if_serving("be snapshot")
        if self.decomposer is not None:
            decomposer = "custom"
        else:
            decomposer = "pcd"
        payload = {
            "space": self.space.to_dict(),
            "params": {"max_points_per_action": self.max_points_per_action, "refit_every": self.refit_every,
                       "reward_resolution": self.reward_resolution, "seed": self.seed,
                       "flush_size": self.flush_size, "decomposer": decomposer, "scatter": self.scatter},
            "version": self.version, "n_transitions": self.n_transitions, "since_refit": self._since_refit,
            "stores": [s.to_state() for s in self._stores],
            "pending": [self._pending[a][: int(self._n_pending[a])] for a in range(self.space.n_actions)],
            "dirty": self._dirty,
            "models": [None if m is None or (for_refit and self._dirty[a]) else m.to_state()
                       for a, m in enumerate(self._models)],
            "signatures": (np.zeros((0, self.space.n_actions), dtype=np.int64) if for_refit
                           else self.signature_table()),
        }
        return payload

    @classmethod
    def restore(cls, data: bytes, decomposer=None) -> "ContextMap":
        """Rebuild a map from ``snapshot()`` bytes; ValueError if they are foreign or corrupt.
        A map built with a custom decomposer needs it passed again."""
        p = _unseal(data, SNAPSHOT_MAGIC, "ContextMap snapshot")
        try:
            space = StateSpace.from_dict(p["space"])
            params = p["params"]
            if params["decomposer"] == "custom" and decomposer is None:
                raise ValueError("this snapshot was made with a custom decomposer; pass it to restore()")
            cm = cls(space, max_points_per_action=params["max_points_per_action"],
                     refit_every=params["refit_every"], reward_resolution=params["reward_resolution"],
                     seed=params["seed"], decomposer=decomposer, flush_size=params["flush_size"],
                     scatter=params.get("scatter", "full"))  # format 1-2 maps had full scatters
            A = space.n_actions
            if len(p["stores"]) != A or len(p["pending"]) != A or len(p["models"]) != A:
                raise ValueError("snapshot does not hold one store per action")
            cm.version = int(p["version"])
            cm.n_transitions = int(p["n_transitions"])
            cm._since_refit = int(p["since_refit"])
            cm._stores = [PointStore.from_state(s) for s in p["stores"]]
            for a, pend in enumerate(p["pending"]):
                pend = np.asarray(pend, dtype=np.float64).reshape(-1, cm._dz)
                cm._pending[a][: len(pend)] = pend
                cm._n_pending[a] = len(pend)
            cm._dirty = np.asarray(p["dirty"], dtype=bool).reshape(A)
            cm._models = [None if m is None else _ActionModel.from_state(m) for m in p["models"]]
            cm._signatures = {tuple(int(c) for c in row): i for i, row in enumerate(p["signatures"])}
            cm._build_lookup_tables()
        except ValueError:
            raise
        except Exception as exc:  # malformed payload behind a valid checksum (foreign writer)
            raise ValueError(f"corrupt ContextMap snapshot: {exc!r}") from exc
        return cm
