"""The k-nearest-neighbour graph PCD builds once per fit (reassignment and linking use it).

``knn_graph(Z, k, device=..., workers=...)`` returns, for every point, its ``k``
nearest other points (int64 indices) and their Euclidean distances (float64),
nearest first.

The answer is defined exactly, so every device gives the same arrays bit for bit:
the squared distance of points i and m is the *canonical* float64 sum
``((0 + t_0²) + t_1²) + ...`` of ``t_c = Z[m, c] - Z[i, c]`` over the columns c, one
rounding per operation (``_squared_distances``); a row's neighbours are the ``k`` other
points smallest in (canonical squared distance, index), in that order. So ties
go to the lower index, and a point's duplicates are its neighbours, never
itself. (scipy's cKDTree on its own returns tied points in an unspecified order
and, for a duplicated point, sometimes the point itself instead of its twin.)

Two ways to find the candidates, both made exact by the same finish:

* ``device="cpu"``: scipy's cKDTree, queried for ``k + 2`` points (self and one
  beyond the ``k``-th).
* ``device="cuda"``, ``"auto"`` (with CUDA) and ``"warp-cpu"``: a warp kernel,
  float64, top ``KP`` per query kept in registers (``KP > k``). By default it is a
  pruned brute force: the points are put in locality order (Morton code on the
  top principal axes), cut into tiles of ``TILE`` consecutive points with their
  bounding boxes, and each query scans its own tile, then the others outward,
  skipping a tile whose box is farther than its current ``KP``-th candidate.
  ``TILE = None`` scans every point (the plain brute force). ``"warp-cpu"`` runs the same kernel on warp's
  CPU device, so CI tests it. ``k`` above ``MAX_WARP_K`` (32) runs the cKDTree
  path instead (``knn_path`` says which path a call takes). The brute force costs
  n² d: on warp's CPU device (one thread) it is for tests and small sets only, and
  at d <= 4 the 16-core cKDTree beat it on an H100 at 1M points (bench/RESULTS_gpu.md).

The finish (numpy after the tree, a warp kernel after the brute force) recomputes
the candidates' squared distances canonically and sorts them by (distance, index).
A row is exact when its ``k``-th canonical distance is below the search's bound
(the squared distance, in the search's own arithmetic, that every point it left
out reaches) by more than the rounding gap between the two arithmetics
(``_bound_rel``); every point not returned is then strictly farther. Rows that
fail this (exact ties at the boundary: duplicates, grids) are searched again
keeping more candidates (the kernel up to 64, then the tree), until the bound
clears or every point is a candidate.
"""

import math

import numpy as np
from scipy.spatial import cKDTree

DEVICES = ("cpu", "cuda", "auto", "warp-cpu")
MAX_WARP_K = 32  # the kernel keeps KP <= 64 candidates per query in registers; k + 1 <= 33 fits the first pass
MAX_ABS = 1.0e150  # a squared difference of larger coordinates overflows float64
_MAX_KP = 64  # most candidates per query a warp re-search keeps; rows still tied go to the tree
_QUERY_BATCH = 1 << 20  # queries per kernel launch (bounds the candidate arrays: 12 bytes x KP each)
_MAX_UNROLL = 64  # unroll the loops over columns and kept candidates (registers, not local memory)
CUDA_BLOCK_DIM = 128  # threads per block of the search kernel (~180 registers each at qpt 2)
SHAPE: tuple | None = None  # (queries per thread, points per step[, partial sums]): overrides _shape
TILE: int | None = 128  # points per tile of the pruned search; None or 0: the full brute force
# tiles per group of the pruned search: a query tests a group's box before its tiles' boxes, so far
# groups cost one box test instead of GROUP (at 1M points, 7,813 tiles: box tests were most of the
# work of a query whose neighbours lie in a few tiles); None or 0: every tile's box is tested
GROUP: int | None = 32
TILED_QPT: int | None = None  # queries per thread of the tiled search; None: _tiled_queries_per_thread's choice


def _bound_rel(d: int) -> float:
    # |search's d² - canonical d²| <= (d + 2) u d² for either order of summation and with or
    # without fused multiply-adds (u = 2^-53, all terms positive); 4x that, and never below 1e-12.
    return max(1.0e-12, 4.0 * (d + 2) * 2.0 ** -53)


_TINY = 1.0e-300  # absolute slack: squared distances this small are compared as ties (subnormal rounding)


def knn_path(k: int, device: str = "cpu") -> str:
    """Which search ``knn_graph(Z, k, device=device)`` runs: "ckdtree", "warp-cuda" or "warp-cpu"."""
    if not isinstance(device, str) or device not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {device!r}")
    if device == "cpu" or int(k) > MAX_WARP_K:
        return "ckdtree"
    if device == "warp-cpu":
        return "warp-cpu"
    from .backend import resolve_device
    return "warp-cuda" if resolve_device(device) == "cuda" else "ckdtree"


def knn_graph(Z: np.ndarray, k: int, *, device: str = "cpu", workers: int = 1):
    """Neighbours (n, k) int64 and distances (n, k) float64 of every row of ``Z``, self excluded.

    ``k`` is capped at ``n - 1``. ``workers`` is cKDTree's (-1: all cores); the
    warp kernels ignore it. Raises ValueError for a ``Z`` that is not 2-D with
    at least one column, non-finite or larger than 1e150 in absolute value, a
    ``k`` that is not a positive integer, or an unknown device.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or not (workers == -1 or workers >= 1):
        raise ValueError(f"workers must be -1 or a positive integer, got {workers!r}")
    path = knn_path(int(k), device)  # validates the device
    Z = np.asarray(Z, dtype=np.float64)
    if Z.ndim != 2 or Z.shape[1] < 1:
        raise ValueError(f"Z must be a 2-D array (n points, d >= 1 columns), got shape {Z.shape}")
    if Z.size and not np.isfinite(Z).all():
        raise ValueError("Z has NaN or infinite values")
    if Z.size and np.abs(Z).max() > MAX_ABS:
        raise ValueError(f"Z has values above {MAX_ABS:g} in absolute value (squared distances would overflow)")
    n = len(Z)
    k = min(int(k), n - 1)
    if k < 1:
        return np.empty((n, 0), dtype=np.int64), np.empty((n, 0))
    Z = np.ascontiguousarray(Z)
    if path != "ckdtree" and n >= 2 ** 31:
        raise ValueError(f"the warp k-NN kernels index points with int32: at most 2**31 - 1 points, got {n}")
    if path == "ckdtree":
        nb, d2 = _tree_search(Z, k, workers)
    else:
        nb, d2 = _warp_search(Z, k, "cuda" if path == "warp-cuda" else "cpu", workers)
    return nb, np.sqrt(d2)


# ---------------------------------------------------------------- the exact finish
def _squared_distances(Zt, rows, cand):
    """Canonical squared distances of ``rows[i]`` to ``cand[i, :]`` (``Zt`` = Z.T, contiguous).

    One numpy operation per step, so each is rounded once (no fused multiply-add):
    the value both devices agree on. Entries of ``cand`` below 0 get +inf.
    """
    acc = np.zeros(cand.shape)
    safe = np.where(cand >= 0, cand, 0)
    for col in Zt:
        t = col[safe]
        t -= col[rows][:, None]
        t *= t
        acc += t
    acc[cand < 0] = np.inf
    return acc


def _finish(Zt, rows, cand, bound_d2, k):
    """Exact top-``k`` of each row among its candidates, and which rows are proven exact.

    ``cand`` (m, c): candidate indices (-1 = none; the row's own index is dropped),
    ``bound_d2`` (m,): every point not among a row's candidates is at least this far
    (squared, in the search's arithmetic); +inf when the candidates are all points.
    Returns (neighbours (m, k), squared distances (m, k), exact (m,) bool).
    """
    m, c = cand.shape
    nb = np.empty((m, k), dtype=np.int64)
    d2k = np.empty((m, k))
    # The tree lists a point first among its own hits, unless a duplicate ties it: the
    # common rows drop column 0; the rest mask themselves out and are sorted below.
    first = cand[:, 0] == rows
    groups = [(np.flatnonzero(first), 1), (np.flatnonzero(~first), 0)]
    for at, skip in groups:
        if not len(at):
            continue
        cg, rg = cand[at, skip:], rows[at]
        if skip == 0:
            cg = np.where(cg == rg[:, None], -1, cg)
        d2 = _squared_distances(Zt, rg, cg)
        key = np.where(cg >= 0, cg, np.iinfo(np.int64).max)
        # the search's order is the canonical one but where ties or last-bit differences swap two
        in_order = ((d2[:, 1:] > d2[:, :-1]) | ((d2[:, 1:] == d2[:, :-1]) & (key[:, 1:] > key[:, :-1]))).all(axis=1)
        redo = np.flatnonzero(~in_order)
        if len(redo):
            order = np.lexsort((key[redo], d2[redo]), axis=-1)
            cg[redo] = np.take_along_axis(cg[redo], order, axis=1)
            d2[redo] = np.take_along_axis(d2[redo], order, axis=1)
        nb[at], d2k[at] = cg[:, :k], d2[:, :k]
    rel = _bound_rel(Zt.shape[0])
    exact = (nb[:, -1] >= 0) & (d2k[:, -1] * (1.0 + rel) + _TINY < bound_d2 * (1.0 - rel))
    return nb, d2k, exact


# ---------------------------------------------------------------- cKDTree candidates
def _tree_search(Z, k, workers, rows=None, tree=None):
    n = len(Z)
    Zt = np.ascontiguousarray(Z.T)
    tree = cKDTree(Z, leafsize=32, balanced_tree=False) if tree is None else tree
    # Queries in the tree's own order walk the same leaves one after another
    # (about 2x faster at 100k points than in input order).
    todo = tree.indices.astype(np.int64) if rows is None else np.asarray(rows, dtype=np.int64)
    nb_out = np.empty((n, k), dtype=np.int64)
    d2_out = np.empty((n, k))
    want = k + 2  # self, the k neighbours, and one more for the bound
    while len(todo):
        q = min(want, n)
        dist, cand = tree.query(Z[todo], k=q, workers=workers)
        dist, cand = dist.reshape(len(todo), q), cand.reshape(len(todo), q).astype(np.int64)
        bound = np.full(len(todo), np.inf) if q == n else dist[:, -1] ** 2
        nb, d2, exact = _finish(Zt, todo, cand, bound, k)
        nb_out[todo[exact]], d2_out[todo[exact]] = nb[exact], d2[exact]
        todo = todo[~exact]
        want *= 2
    return nb_out, d2_out


# ---------------------------------------------------------------- warp brute force
_kernels: dict = {}


def _padded_dim(d: int) -> int:
    # zero columns add exactly 0 to every squared distance; few distinct kernels to compile
    for p in (4, 8, 16, 32, 64):
        if d <= p:
            return p
    return 64 * math.ceil(d / 64)


def _kernel(dp: int, kp: int, qpt: int, rpt: int, sums: int):
    """Brute-force top-``kp`` kernel: ``dp`` columns (a multiple of 4), ``qpt`` queries per thread,
    ``rpt`` points per step of the scan, each distance summed in one chain (``sums=1``) or in
    four partial sums (``sums=4``: shorter FP64 dependency chains)."""
    key = (dp, kp, qpt, rpt, sums)
    if key in _kernels:
        return _kernels[key]
    from .backend import import_warp
    wp = import_warp()
    f64 = wp.float64
    qmat = wp.types.matrix(shape=(qpt, dp), dtype=f64)
    xmat = wp.types.matrix(shape=(rpt, dp), dtype=f64)
    dmat = wp.types.matrix(shape=(qpt, kp), dtype=f64)
    imat = wp.types.matrix(shape=(qpt, kp), dtype=wp.int32)
    ivec = wp.types.vector(length=qpt, dtype=wp.int32)
    inf = wp.constant(f64(math.inf))
    quads = dp // 4

    @wp.kernel(enable_backward=False, module="unique", module_options={"max_unroll": _MAX_UNROLL})
    def brute_knn(X: wp.array2d(dtype=f64), rows: wp.array(dtype=wp.int32), n_ref: int,
                  out_d2: wp.array2d(dtype=f64), out_nb: wp.array2d(dtype=wp.int32)):
        t = wp.tid()
        m = rows.shape[0]
        q = qmat()
        me = ivec()
        best = dmat()
        who = imat()
        for a in range(wp.static(qpt)):
            slot = wp.min(t * qpt + a, m - 1)  # a short last thread repeats its last query
            me[a] = rows[slot]
            for j in range(wp.static(dp)):
                q[a, j] = X[me[a], j]
            for s in range(wp.static(kp)):
                best[a, s] = inf
                who[a, s] = -1
        for r0 in range(0, n_ref, rpt):
            x = xmat()
            for b in range(wp.static(rpt)):
                rb = wp.min(r0 + b, n_ref - 1)
                for j in range(wp.static(dp)):
                    x[b, j] = X[rb, j]
            for b in range(wp.static(rpt)):  # points in index order: ties keep the lower index
                r = r0 + b
                for a in range(wp.static(qpt)):
                    # any order of summation will do: the finish recomputes the kept ones exactly
                    acc = f64(0.0)
                    if wp.static(sums == 1):
                        for j in range(wp.static(dp)):
                            e = q[a, j] - x[b, j]
                            acc = acc + e * e
                    else:
                        s0 = f64(0.0)
                        s1 = f64(0.0)
                        s2 = f64(0.0)
                        s3 = f64(0.0)
                        for u in range(wp.static(quads)):
                            e0 = q[a, 4 * u] - x[b, 4 * u]
                            e1 = q[a, 4 * u + 1] - x[b, 4 * u + 1]
                            e2 = q[a, 4 * u + 2] - x[b, 4 * u + 2]
                            e3 = q[a, 4 * u + 3] - x[b, 4 * u + 3]
                            s0 = s0 + e0 * e0
                            s1 = s1 + e1 * e1
                            s2 = s2 + e2 * e2
                            s3 = s3 + e3 * e3
                        acc = (s0 + s1) + (s2 + s3)
                    # strict <: of equal distances the lower index (seen first) stays ahead
                    if acc < best[a, kp - 1] and r != me[a] and r < n_ref:
                        carry_d = acc
                        carry_i = r
                        for s in range(wp.static(kp)):
                            take = carry_d < best[a, s]
                            old_d = best[a, s]
                            old_i = who[a, s]
                            best[a, s] = wp.where(take, carry_d, old_d)
                            who[a, s] = wp.where(take, carry_i, old_i)
                            carry_d = wp.where(take, old_d, carry_d)
                            carry_i = wp.where(take, old_i, carry_i)
        for a in range(wp.static(qpt)):
            slot = t * qpt + a
            if slot < m:
                for s in range(wp.static(kp)):
                    out_d2[slot, s] = best[a, s]
                    out_nb[slot, s] = who[a, s]

    _kernels[key] = brute_knn
    return brute_knn


_ADD_SQUARE = """
#if defined(__CUDA_ARCH__)
    return __dadd_rn(acc, __dmul_rn(t, t));
#else
    volatile double sq = t * t;
    return acc + sq;
#endif
"""


def _finish_kernel(dp: int, k: int):
    """The exact finish (see ``_finish``) as a kernel: one thread per query row.

    The squared distances are the canonical sum with one rounding per operation:
    ``__dmul_rn``/``__dadd_rn`` on CUDA (never fused into an fma), a volatile product
    on the CPU, so they equal numpy's bit for bit.
    """
    key = ("finish", dp, k)
    if key in _kernels:
        return _kernels[key]
    from .backend import import_warp
    wp = import_warp()
    f64 = wp.float64
    inf = wp.constant(f64(math.inf))
    tiny = wp.constant(f64(_TINY))

    @wp.func_native(_ADD_SQUARE)
    def add_square(acc: wp.float64, t: wp.float64) -> wp.float64: ...

    @wp.func
    def before(d_a: wp.float64, i_a: wp.int32, d_b: wp.float64, i_b: wp.int32):
        # (distance, index) order; an empty slot (-1) after every point
        if d_a < d_b:
            return True
        if d_a > d_b:
            return False
        if i_b < 0:
            return i_a >= 0
        return i_a >= 0 and i_a < i_b

    @wp.kernel(enable_backward=False, module="unique", module_options={"max_unroll": _MAX_UNROLL})
    def finish(X: wp.array2d(dtype=f64), rows: wp.array(dtype=wp.int32), cand: wp.array2d(dtype=wp.int32),
               cd2: wp.array2d(dtype=f64), n_cand: int, rel: f64, out_nb: wp.array2d(dtype=wp.int32),
               out_d2: wp.array2d(dtype=f64), exact: wp.array(dtype=wp.int32)):
        i = wp.tid()
        me = rows[i]
        bound = inf
        if cand[i, n_cand - 1] >= 0:
            bound = cd2[i, n_cand - 1]
        for s in range(n_cand):  # a runtime bound: a loop, not kp unrolled copies of the dp-term sum
            c = cand[i, s]
            v = inf
            if c >= 0:
                v = f64(0.0)
                for j in range(wp.static(dp)):
                    v = add_square(v, X[c, j] - X[me, j])
            cd2[i, s] = v
        for s in range(1, n_cand):  # insertion sort: the kernel's order is nearly canonical already
            j = s
            while j > 0 and before(cd2[i, j], cand[i, j], cd2[i, j - 1], cand[i, j - 1]):
                dj = cd2[i, j]
                cj = cand[i, j]
                cd2[i, j] = cd2[i, j - 1]
                cand[i, j] = cand[i, j - 1]
                cd2[i, j - 1] = dj
                cand[i, j - 1] = cj
                j -= 1
        for s in range(wp.static(k)):
            out_nb[i, s] = cand[i, s]
            out_d2[i, s] = cd2[i, s]
        last = cd2[i, k - 1]
        ok = 0
        if cand[i, k - 1] >= 0 and last * (f64(1.0) + rel) + tiny < bound * (f64(1.0) - rel):
            ok = 1
        exact[i] = ok

    _kernels[key] = finish
    return finish


def _shape(dp: int):
    """(queries per thread, points per step, partial sums) of the search kernel for ``dp`` columns."""
    if SHAPE is not None:
        return tuple(SHAPE) + (1,) * (3 - len(SHAPE))
    # Two queries share each loaded point (halves the loads) while their state fits in registers:
    # on an H100, 2x1 was the fastest of 1x1, 2x1 and 4x1 (4x1 spills; bench/RESULTS_gpu.md).
    return (2, 1, 1) if dp <= 16 else (1, 1, 1)


def _tiled_queries_per_thread(dp: int, kp: int) -> int:
    """Queries per thread of the tiled search (``TILED_QPT`` overrides)."""
    if TILED_QPT:
        return int(TILED_QPT)
    return 2 if dp <= 16 and kp <= 16 else 1


def _warp_search(Z, k, target, workers):
    from .backend import import_warp, warp_device
    wp = import_warp()
    device = warp_device(target)
    n, d = Z.shape
    dp = _padded_dim(d)
    if dp == d:
        Zp = Z
    else:
        Zp = np.zeros((n, dp))
        Zp[:, :d] = Z
    X = wp.array(Zp, dtype=wp.float64, device=device)
    tile = int(TILE) if TILE else 0
    if tile:
        # the search runs on the points in locality order (built on the device: at 1M x 16 the
        # host's order, gather and boxes took longer than the search); the finish, on the original rows
        group = int(GROUP) if GROUP else -(-n // tile)  # (GROUP None: one group of all tiles)
        ORDER, Xs, LO, HI, GLO, GHI = _device_tiles(Z, X, tile, group, device)
        order = ORDER.numpy().astype(np.int64)
        pos = np.empty(n, dtype=np.int64)
        pos[order] = np.arange(n)
    # every row's answer lands in place on the device; rows not proven exact are searched again
    NB = wp.empty((n, k), dtype=wp.int32, device=device)
    D2 = wp.empty((n, k), dtype=wp.float64, device=device)
    # Queries in locality order: the 32 threads of a warp then share a tile and need
    # nearly the same tiles (in input order a warp's union of needed tiles was most of them,
    # and on a GPU the tiled search ran slower than the full brute force).
    todo = order if tile else np.arange(n, dtype=np.int64)
    kp = 4 * math.ceil((k + 1) / 4)
    qpt, rpt, sums = _shape(dp)
    rel = _bound_rel(d)
    # a tile is skipped only when even its box, shrunk by the rounding of both
    # arithmetics (each within (d + 4) u of exact), is beyond the kp-th candidate
    shrink = 1.0 - 2.0 * rel
    place = _place_kernel(k)
    while len(todo):
        left = []
        for lo_q in range(0, len(todo), _QUERY_BATCH):
            batch = todo[lo_q:lo_q + _QUERY_BATCH]
            m = len(batch)
            rows = wp.array(batch.astype(np.int32), dtype=wp.int32, device=device)
            out_d2 = wp.empty((m, kp), dtype=wp.float64, device=device)
            out_nb = wp.empty((m, kp), dtype=wp.int32, device=device)
            if tile:
                tq = _tiled_queries_per_thread(dp, kp)
                search, to_original = _tiled_kernel(dp, kp, tile, tq)
                rows_s = wp.array(pos[batch].astype(np.int32), dtype=wp.int32, device=device)
                wp.launch(search, dim=(m + tq - 1) // tq, inputs=[Xs, LO, HI, GLO, GHI, rows_s, n, LO.shape[0], group,
                                                                  GLO.shape[0], shrink, out_d2, out_nb],
                          device=device, block_dim=CUDA_BLOCK_DIM if target == "cuda" else 256)
                wp.launch(to_original, dim=(m, kp), inputs=[ORDER, out_nb], device=device)
            else:
                wp.launch(_kernel(dp, kp, qpt, rpt, sums), dim=(m + qpt - 1) // qpt,
                          inputs=[X, rows, n, out_d2, out_nb], device=device,
                          block_dim=CUDA_BLOCK_DIM if target == "cuda" else 256)
            fin_nb = wp.empty((m, k), dtype=wp.int32, device=device)
            fin_d2 = wp.empty((m, k), dtype=wp.float64, device=device)
            fin_ok = wp.empty(m, dtype=wp.int32, device=device)
            wp.launch(_finish_kernel(dp, k), dim=m, device=device,
                      inputs=[X, rows, out_nb, out_d2, kp, rel, fin_nb, fin_d2, fin_ok])
            wp.launch(place, dim=m, inputs=[rows, fin_nb, fin_d2, fin_ok, NB, D2], device=device)
            left.append(batch[fin_ok.numpy() == 0])
        todo = np.concatenate(left)
        if tile:
            todo = todo[np.argsort(pos[todo], kind="stable")]
        if kp == _MAX_KP:
            break
        # the rows left have ties at their boundary: search them again keeping more candidates
        kp, qpt, rpt, sums = min(2 * kp, _MAX_KP), 1, 1, 1
    nb_out = NB.numpy().astype(np.int64)
    d2_out = D2.numpy()
    if len(todo):  # more than _MAX_KP points tie at these rows' boundary: the tree finds them all
        nb, d2 = _tree_search(Z, k, workers, rows=todo)
        nb_out[todo], d2_out[todo] = nb[todo], d2[todo]
    return nb_out, d2_out


def _place_kernel(k: int):
    """Copies each proven row's answer to its place (its original row) in the (n, k) results."""
    key = ("place", k)
    if key in _kernels:
        return _kernels[key]
    from .backend import import_warp
    wp = import_warp()
    f64 = wp.float64

    @wp.kernel(enable_backward=False, module="unique")
    def place(rows: wp.array(dtype=wp.int32), nb: wp.array2d(dtype=wp.int32), d2: wp.array2d(dtype=f64),
              ok: wp.array(dtype=wp.int32), NB: wp.array2d(dtype=wp.int32), D2: wp.array2d(dtype=f64)):
        i = wp.tid()
        if ok[i] != 0:
            r = rows[i]
            for s in range(wp.static(k)):
                NB[r, s] = nb[i, s]
                D2[r, s] = d2[i, s]

    _kernels[key] = place
    return place


# ---------------------------------------------------------------- warp tiled search (pruned brute force)
_ORDER_SAMPLE = 65536  # rows of the subsample that picks the device locality order's axes and range


def _device_tiles(Z, X, tile: int, group: int, device):
    """The tiled search's inputs, built on the device from the uploaded points ``X``: the
    locality order (the Morton code of each point's coordinates on the data's top three principal
    axes, which puts near points next to each other; the axes and the code's range come from a
    subsample of ``Z``: the order only decides what is skipped, never the answer), the points in
    that order, and the bounding boxes of their tiles and of groups of tiles."""
    from .backend import import_warp
    wp = import_warp()
    n, d = Z.shape
    dp = X.shape[1]
    m = min(d, 3)
    bits = 30 // m
    S = Z[::max(1, n // _ORDER_SAMPLE)]
    mean, axes = np.zeros(dp), np.zeros((dp, m))
    if d > m and len(S) > 1:
        mean[:d] = S.mean(axis=0)
        _, vecs = np.linalg.eigh(np.cov(S, rowvar=False))
        axes[:d] = vecs[:, ::-1][:, :m]
    else:
        axes[:m] = np.eye(m)
    P = (S - mean[:d]) @ axes[:d]
    lo, span = P.min(axis=0), np.ptp(P, axis=0)
    # the subsample's range, widened a little: the points beyond it fall into the edge cells
    lo, span = lo - 0.05 * span, 1.1 * span
    with np.errstate(divide="ignore", over="ignore"):
        scale = (1 << bits) / span
    scale[~np.isfinite(scale) | (span <= 0)] = 1.0
    kern = _tile_prep_kernels()
    keys = wp.empty(2 * n, dtype=wp.int32, device=device)
    vals = wp.empty(2 * n, dtype=wp.int32, device=device)
    arr = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=wp.float64, device=device)
    wp.launch(kern["morton"], dim=n, inputs=[X, arr(mean), arr(axes), arr(lo), arr(scale), m, bits,
                                             float((1 << bits) - 1), keys, vals], device=device)
    wp.utils.radix_sort_pairs(keys, vals, n, 0, m * bits)
    order = vals[:n]
    Xs = wp.empty((n, dp), dtype=wp.float64, device=device)
    wp.launch(kern["gather"], dim=(n, dp), inputs=[X, order, Xs], device=device)
    n_tiles = -(-n // tile)
    n_groups = -(-n_tiles // group)
    LO = wp.empty((n_tiles, dp), dtype=wp.float64, device=device)
    HI = wp.empty((n_tiles, dp), dtype=wp.float64, device=device)
    wp.launch(kern["boxes"], dim=(n_tiles, dp), inputs=[Xs, Xs, n, tile, LO, HI], device=device)
    GLO = wp.empty((n_groups, dp), dtype=wp.float64, device=device)
    GHI = wp.empty((n_groups, dp), dtype=wp.float64, device=device)
    wp.launch(kern["boxes"], dim=(n_groups, dp), inputs=[LO, HI, n_tiles, group, GLO, GHI], device=device)
    return order, Xs, LO, HI, GLO, GHI


def _tile_prep_kernels():
    if "tile_prep" in _kernels:
        return _kernels["tile_prep"]
    from .backend import import_warp
    wp = import_warp()
    f64 = wp.float64

    @wp.kernel(enable_backward=False, module="unique")
    def morton(X: wp.array2d(dtype=f64), mean: wp.array(dtype=f64), axes: wp.array2d(dtype=f64),
               lo: wp.array(dtype=f64), scale: wp.array(dtype=f64), m: int, bits: int, top: f64,
               keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32)):
        # the Morton code of point i's cells on the m axes: bit b of axis c at bit m b + (m - 1 - c)
        i = wp.tid()
        code = int(0)
        for c in range(m):
            p = f64(0.0)
            for j in range(X.shape[1]):
                p = p + (X[i, j] - mean[j]) * axes[j, c]
            f = (p - lo[c]) * scale[c]
            if not (f >= f64(0.0)):
                f = f64(0.0)
            cell = int(wp.min(f, top))
            for b in range(bits):
                code = code | (((cell >> b) & 1) << (m * b + (m - 1 - c)))
        keys[i] = code
        vals[i] = i

    @wp.kernel(enable_backward=False, module="unique")
    def gather(X: wp.array2d(dtype=f64), order: wp.array(dtype=wp.int32), Xs: wp.array2d(dtype=f64)):
        i, j = wp.tid()
        Xs[i, j] = X[order[i], j]

    @wp.kernel(enable_backward=False, module="unique")
    def boxes(A_lo: wp.array2d(dtype=f64), A_hi: wp.array2d(dtype=f64), n_rows: int, size: int,
              lo: wp.array2d(dtype=f64), hi: wp.array2d(dtype=f64)):
        # box b: the componentwise min of A_lo and max of A_hi over rows b size .. (b + 1) size
        b, j = wp.tid()
        start = b * size
        a = A_lo[start, j]
        z = A_hi[start, j]
        for r in range(start + 1, wp.min(start + size, n_rows)):
            a = wp.min(a, A_lo[r, j])
            z = wp.max(z, A_hi[r, j])
        lo[b, j] = a
        hi[b, j] = z

    _kernels["tile_prep"] = {"morton": morton, "gather": gather, "boxes": boxes}
    return _kernels["tile_prep"]


def _tiled_kernel(dp: int, kp: int, tile: int, qpt: int = 1):
    """Top-``kp`` search of ``qpt`` consecutive queries (in locality order) per thread over
    tiles of ``tile`` consecutive points (in locality order), taken in groups of ``group``
    consecutive tiles: the first query's own group first (from its own tile on), then the
    others outward in both directions. A group or tile whose bounding box is farther than
    every query's current ``kp``-th candidate is skipped (none of its points could enter
    any of them). Skipped points are farther than each query's bound, so the exact finish
    proves rows as it does after the full brute force. A thread's queries share each point
    they load (consecutive queries in locality order need nearly the same tiles)."""
    key = ("tiled", dp, kp, tile, qpt)
    if key in _kernels:
        return _kernels[key]
    from .backend import import_warp
    wp = import_warp()
    f64 = wp.float64
    qvec = wp.types.vector(length=dp, dtype=f64)
    qmat = wp.types.matrix(shape=(qpt, dp), dtype=f64)
    dmat = wp.types.matrix(shape=(qpt, kp), dtype=f64)
    imat = wp.types.matrix(shape=(qpt, kp), dtype=wp.int32)
    ivec = wp.types.vector(length=qpt, dtype=wp.int32)
    inf = wp.constant(f64(math.inf))
    quads = dp // 4
    T = wp.constant(tile)

    @wp.func
    def box_d2(lo: wp.array2d(dtype=f64), hi: wp.array2d(dtype=f64), b: int, q: qmat, a: int) -> f64:
        # squared distance from query a to box b (componentwise lo[b] .. hi[b])
        d2 = f64(0.0)
        for j in range(wp.static(dp)):
            g = wp.max(f64(0.0), wp.max(lo[b, j] - q[a, j], q[a, j] - hi[b, j]))
            d2 = d2 + g * g
        return d2

    @wp.func
    def beyond(lo: wp.array2d(dtype=f64), hi: wp.array2d(dtype=f64), b: int, q: qmat, best: dmat,
               shrink: f64) -> bool:
        # box b is farther than every query's kp-th candidate
        far = True
        for a in range(wp.static(qpt)):
            if box_d2(lo, hi, b, q, a) * shrink <= best[a, kp - 1]:
                far = False
        return far

    @wp.kernel(enable_backward=False, module="unique", module_options={"max_unroll": _MAX_UNROLL})
    def tiled_knn(X: wp.array2d(dtype=f64), lo: wp.array2d(dtype=f64), hi: wp.array2d(dtype=f64),
                  glo: wp.array2d(dtype=f64), ghi: wp.array2d(dtype=f64),
                  rows: wp.array(dtype=wp.int32), n_ref: int, n_tiles: int, group: int, n_groups: int,
                  shrink: f64, out_d2: wp.array2d(dtype=f64), out_nb: wp.array2d(dtype=wp.int32)):
        t = wp.tid()
        m = rows.shape[0]
        q = qmat()
        me = ivec()
        best = dmat()
        who = imat()
        for a in range(wp.static(qpt)):
            slot = wp.min(t * qpt + a, m - 1)  # a short last thread repeats its last query
            me[a] = rows[slot]
            for j in range(wp.static(dp)):
                q[a, j] = X[me[a], j]
            for s in range(wp.static(kp)):
                best[a, s] = inf
                who[a, s] = -1
        t0 = me[0] // T
        g0 = t0 // group
        # groups outward from the first query's own, both directions in turn; within a group its
        # tiles in order, the own group's from the query's own tile on (the bound shrinks soonest)
        for gstep in range(2 * n_groups):
            ghalf = (gstep + 1) // 2
            if g0 - ghalf < 0 and g0 + ghalf >= n_groups:
                break
            gl = g0 - ghalf
            if gstep % 2 == 1:
                gl = g0 + ghalf
            if gl < 0 or gl >= n_groups:
                continue
            # no point of the group's tiles is nearer than its box
            if beyond(glo, ghi, gl, q, best, shrink):
                continue
            t_lo = gl * group
            size = wp.min(t_lo + group, n_tiles) - t_lo
            offset = 0
            if gl == g0:
                offset = t0 - t_lo
            for tt in range(size):
                tl = t_lo + (tt + offset) % size
                if beyond(lo, hi, tl, q, best, shrink):
                    continue
                end = wp.min(tl * T + T, n_ref)
                for r in range(tl * T, end):
                    x = qvec()
                    for j in range(wp.static(dp)):
                        x[j] = X[r, j]
                    for a in range(wp.static(qpt)):
                        s0 = f64(0.0)
                        s1 = f64(0.0)
                        s2 = f64(0.0)
                        s3 = f64(0.0)
                        for u in range(wp.static(quads)):
                            e0 = q[a, 4 * u] - x[4 * u]
                            e1 = q[a, 4 * u + 1] - x[4 * u + 1]
                            e2 = q[a, 4 * u + 2] - x[4 * u + 2]
                            e3 = q[a, 4 * u + 3] - x[4 * u + 3]
                            s0 = s0 + e0 * e0
                            s1 = s1 + e1 * e1
                            s2 = s2 + e2 * e2
                            s3 = s3 + e3 * e3
                        acc = (s0 + s1) + (s2 + s3)
                        if acc < best[a, kp - 1] and r != me[a]:
                            carry_d = acc
                            carry_i = r
                            for s in range(wp.static(kp)):
                                take = carry_d < best[a, s]
                                old_d = best[a, s]
                                old_i = who[a, s]
                                best[a, s] = wp.where(take, carry_d, old_d)
                                who[a, s] = wp.where(take, carry_i, old_i)
                                carry_d = wp.where(take, old_d, carry_d)
                                carry_i = wp.where(take, old_i, carry_i)
        for a in range(wp.static(qpt)):
            slot = t * qpt + a
            if slot < m:
                for s in range(wp.static(kp)):
                    out_d2[slot, s] = best[a, s]
                    out_nb[slot, s] = who[a, s]

    @wp.kernel(enable_backward=False, module="unique")
    def to_original(order: wp.array(dtype=wp.int32), cand: wp.array2d(dtype=wp.int32)):
        i, s = wp.tid()
        c = cand[i, s]
        if c >= 0:
            cand[i, s] = order[c]

    _kernels[key] = (tiled_knn, to_original)
    return _kernels[key]
