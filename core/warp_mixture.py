"""Soft-split codes as a warp kernel: what ``PCD._mixture_dl`` sums, on warp's CPU or CUDA device.

A point coded by a mixture of L Gaussian pieces costs

    soft = -log2 sum_l 2^(-code_l),
    code_l = offset_l + 0.5 log2(e) (||(z - mean_l) V_l Λ_l^(-1/2)||² + tr(S Σ_l^(-1)) / w)

bits (``offset_l``: the piece's membership and normalisation, the same for every
point; the scatter term only with per-point scatter S). The kernel returns the
weighted sum of ``soft`` over a node's points, in float64; the pieces' model
bits stay on the host. Several nodes (segments of rows, each with its own
range of pieces) go through one launch: a CHOP level's soft splits at once.

One thread per row loops over the segment's pieces with a running minimum and
a rescaled sum of 2^(lo - code) (one pass, no (n, L) array). Rows are cut into
chunks that never straddle a segment; one block per chunk, its threads stride
over the chunk's rows and add their weighted codes in a fixed order, and one
block reduction gives the chunk's sum, so the result does not depend on
scheduling (no float atomics). The host adds the chunk sums of each segment.

The piece-side arithmetic (whitened axes A = V Λ^(-1/2), the precision matrix
for the scatter term) is done on the host once per piece: L × d² numbers.
"""
from __future__ import annotations

import math

import numpy as np

from .backend import import_warp, warp_device

wp = import_warp()
wp.set_module_options({"enable_backward": False})

BLOCK = 128  # threads per chunk on a GPU (warp's CPU device runs a block as one thread)
CUDA_CHUNK_ROWS = 1024  # rows per chunk (one block) on a GPU: 8 rows per thread
CPU_CHUNK_ROWS = 4096  # rows per chunk on warp's CPU device, whose threads run one after another
SCATTER_NONE, SCATTER_DIAG, SCATTER_FULL = 0, 1, 2
# PCD's soft splits of nodes with fewer point-piece codes (rows x pieces) than this stay on numpy: a
# call costs ~0.4 ms of uploads, launch and download on warp's CPU device here (a 200-row node with 2
# pieces: 430 us against numpy's 110 us), more than the numpy work of a small node.
MIN_DEVICE_CODES = 4096
FIXED_DIMS = tuple(range(1, 17))  # d with a kernel of their own (row in registers, unrolled loops)
KERNEL = "auto"  # "auto": the fixed-size kernel where there is one; "generic": always the runtime-d one (benchmarks)

_HALF_LOG2E = wp.constant(wp.float64(0.5 / math.log(2.0)))
_LN2 = wp.constant(wp.float64(math.log(2.0)))
_INV_LN2 = wp.constant(wp.float64(1.0 / math.log(2.0)))
_TINY_W = wp.constant(wp.float64(1.0e-300))
_INF = wp.constant(wp.float64(math.inf))


@wp.kernel
def _soft_code_kernel(Z: wp.array2d(dtype=wp.float64), w: wp.array(dtype=wp.float64),
                      S2: wp.array2d(dtype=wp.float64), S3: wp.array3d(dtype=wp.float64), s_mode: int,
                      P: wp.array(dtype=wp.float64), at_axes: int, at_prec: int, at_off: int,
                      I: wp.array(dtype=wp.int32), nc: int, has_rows: int, d: int,
                      chunk_sum: wp.array(dtype=wp.float64)):
    # One upload of floats P: means (L, d) from 0, whitened axes (L, d, d) from at_axes (P[at_axes +
    # (l d + k) d + j] is V[j, k] / sqrt(lam_k) of piece l: contiguous in j), precision matrices
    # (L, d, d), or their diagonals (L, d), from at_prec, code offsets (L,) from at_off. One upload
    # of ints I: per chunk c (nc of them) its start row I[c], end row I[nc + c], first piece
    # I[2 nc + c] and end piece I[3 nc + c]; with has_rows, row r is point I[4 nc + r] of Z (a
    # node's points, not gathered).
    c, lane = wp.tid()
    step = wp.block_dim()
    r = I[c] + lane
    r1 = I[nc + c]
    p0 = I[2 * nc + c]
    p1 = I[3 * nc + c]
    total = wp.float64(0.0)
    while r < r1:
        i = r
        if has_rows != 0:
            i = I[4 * nc + r]
        wr = w[i]
        inv_w = wp.float64(1.0) / wp.max(wr, _TINY_W)
        lo = _INF
        acc = wp.float64(0.0)  # sum over the pieces so far of 2^(lo - code)
        for l in range(p0, p1):
            maha = wp.float64(0.0)
            for k in range(d):
                y = wp.float64(0.0)
                for j in range(d):
                    y += (Z[i, j] - P[l * d + j]) * P[at_axes + (l * d + k) * d + j]
                maha += y * y
            if s_mode == SCATTER_DIAG:
                sc = wp.float64(0.0)
                for a in range(d):
                    sc += S2[i, a] * P[at_prec + l * d + a]
                maha += sc * inv_w
            elif s_mode == SCATTER_FULL:
                sc = wp.float64(0.0)
                for a in range(d):
                    for b in range(d):
                        sc += S3[i, a, b] * P[at_prec + (l * d + a) * d + b]
                maha += sc * inv_w
            code = P[at_off + l] + _HALF_LOG2E * maha
            if code < lo:
                acc = acc * wp.exp((code - lo) * _LN2) + wp.float64(1.0)
                lo = code
            else:
                acc += wp.exp((lo - code) * _LN2)
        total += wr * (lo - wp.log(acc) * _INV_LN2)
        r += step
    s = wp.tile_sum(wp.tile(total))
    if lane == 0:
        chunk_sum[c] = s[0]


_FIXED_KERNELS: dict = {}


def _fixed_kernel(D: int):
    """The kernel for exactly ``D`` dimensions: the row in registers, loops unrolled.

    The generic kernel reads ``Z[i, j] - means[l, j]`` again for every output axis
    (three loads per multiply-add); here the row minus the piece's mean is a vector
    of D registers and only the whitened axes are read (one broadcast load per
    multiply-add). Each D is a module of its own, built at its first use.
    """
    if D in _FIXED_KERNELS:
        return _FIXED_KERNELS[D]
    module = f"{__name__}_d{D}"
    wp.set_module_options({"enable_backward": False, "max_unroll": max(16, D)}, module=module)
    vec = wp.types.vector(length=D, dtype=wp.float64)

    @wp.kernel(enable_backward=False, module=module, name=f"soft_code_d{D}")
    def soft_code(Z: wp.array2d(dtype=wp.float64), w: wp.array(dtype=wp.float64),
                  S2: wp.array2d(dtype=wp.float64), S3: wp.array3d(dtype=wp.float64), s_mode: int,
                  P: wp.array(dtype=wp.float64), at_axes: int, at_prec: int, at_off: int,
                  I: wp.array(dtype=wp.int32), nc: int, has_rows: int, d: int,
                  chunk_sum: wp.array(dtype=wp.float64)):
        c, lane = wp.tid()
        step = wp.block_dim()
        r = I[c] + lane
        r1 = I[nc + c]
        p0 = I[2 * nc + c]
        p1 = I[3 * nc + c]
        total = wp.float64(0.0)
        while r < r1:
            i = r
            if has_rows != 0:
                i = I[4 * nc + r]
            wr = w[i]
            inv_w = wp.float64(1.0) / wp.max(wr, _TINY_W)
            z = vec()
            for j in range(wp.static(D)):
                z[j] = Z[i, j]
            lo = _INF
            acc = wp.float64(0.0)
            for l in range(p0, p1):
                t = vec()
                for j in range(wp.static(D)):
                    t[j] = z[j] - P[l * D + j]
                maha = wp.float64(0.0)
                for k in range(wp.static(D)):
                    y = wp.float64(0.0)
                    for j in range(wp.static(D)):
                        y += t[j] * P[at_axes + (l * D + k) * D + j]
                    maha += y * y
                if s_mode == SCATTER_DIAG:
                    sc = wp.float64(0.0)
                    for a in range(wp.static(D)):
                        sc += S2[i, a] * P[at_prec + l * D + a]
                    maha += sc * inv_w
                elif s_mode == SCATTER_FULL:
                    sc = wp.float64(0.0)
                    for a in range(d):
                        for b in range(d):
                            sc += S3[i, a, b] * P[at_prec + (l * d + a) * d + b]
                    maha += sc * inv_w
                code = P[at_off + l] + _HALF_LOG2E * maha
                if code < lo:
                    acc = acc * wp.exp((code - lo) * _LN2) + wp.float64(1.0)
                    lo = code
                else:
                    acc += wp.exp((lo - code) * _LN2)
            total += wr * (lo - wp.log(acc) * _INV_LN2)
            r += step
        s = wp.tile_sum(wp.tile(total))
        if lane == 0:
            chunk_sum[c] = s[0]

    _FIXED_KERNELS[D] = soft_code
    return soft_code


def kernel_for(d: int):
    """The kernel that codes d-dimensional points: a fixed-size one for d in FIXED_DIMS, else the generic one."""
    if KERNEL not in ("auto", "generic"):
        raise ValueError(f"KERNEL must be 'auto' or 'generic', got {KERNEL!r}")
    if KERNEL == "auto" and d in FIXED_DIMS:
        return _fixed_kernel(d)
    return _soft_code_kernel


_PLACEHOLDERS: dict = {}


def _placeholder(dev, ndim):
    """A (1,)*ndim float64 array for an unused argument, one per device (not an allocation per call)."""
    key = (str(dev), ndim)
    if key not in _PLACEHOLDERS:
        _PLACEHOLDERS[key] = wp.zeros((1,) * ndim, dtype=wp.float64, device=dev)
    return _PLACEHOLDERS[key]


def _float_array(x, name, shape=None):
    try:
        a = np.ascontiguousarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an array of numbers: {exc}") from None
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a


def _point_array(x, name, dev, check):
    """A float64 point array: a warp array on ``dev`` passes through (unchecked), numpy is checked and kept."""
    if isinstance(x, wp.array):
        if x.dtype != wp.float64:
            raise ValueError(f"{name} must have dtype float64, got {x.dtype.__name__}")
        if x.device != dev:
            raise ValueError(f"{name} is on {x.device}, the codes are computed on {dev}")
        if not x.is_contiguous:
            raise ValueError(f"{name} must be contiguous")
        return x
    a = _float_array(x, name)
    if check and not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinity")
    return a


def _offsets(x, total, name):
    try:
        o = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 1-D array of integers: {exc}") from None
    if o.ndim != 1 or len(o) < 2 or not np.issubdtype(o.dtype, np.integer):
        raise ValueError(f"{name} must be a 1-D integer array of at least 2 entries, got {o.dtype} {o.shape}")
    o = o.astype(np.int64)
    if o[0] != 0 or o[-1] != total or np.any(np.diff(o) < 0):
        raise ValueError(f"{name} must rise from 0 to {total} without decreasing; got {o[0]} ... {o[-1]}")
    return o


_RESIDENT: list = [None]  # one slot: (weak refs to the host arrays, their device copies, the device)


def resident_points(Z, weights, scatter=None, device: str = "auto"):
    """Device copies of a decomposition's point arrays, uploaded at the first call and reused while
    the same ``Z`` object comes back (a node's soft split then sends only its row indices).

    One slot for the process: other arrays replace it. The host arrays are held by weak
    reference (a finished fit's points are not kept alive; their device copy is, until the
    slot is replaced or :func:`release_resident` empties it). Every decomposition builds its
    ``Z`` afresh, so the identity of ``Z`` (with ``weights`` and ``scatter``) tells a new point
    set from the old one; arrays changed in place under the same ``Z`` are not noticed."""
    import weakref  # noqa: PLC0415

    dev = warp_device(device)
    slot = _RESIDENT[0]
    if slot is not None:
        refs, arrays, slot_dev = slot
        if (slot_dev == dev and refs[0]() is Z and refs[1]() is weights
                and (refs[2] is None if scatter is None else refs[2]() is scatter)):
            return arrays
    arrays = tuple(None if a is None else wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=wp.float64,
                                                   device=dev) for a in (Z, weights, scatter))
    refs = (weakref.ref(Z), weakref.ref(weights), None if scatter is None else weakref.ref(scatter))
    _RESIDENT[0] = (refs, arrays, dev)
    return arrays


def release_resident():
    """Free the device copies held by :func:`resident_points` and :func:`resident_neighbors`."""
    _RESIDENT[0] = None
    _RESIDENT_NEIGHBORS[0] = None


_RESIDENT_NEIGHBORS: list = [None]  # one slot: (weak ref to the host array, its int32 device copy, the device)


def resident_neighbors(neighbors, device: str = "auto"):
    """An int32 device copy of a k-NN graph's (n, k) neighbour indices, uploaded at the first call and
    reused while the same host array comes back (every reassignment round asks for it), as
    :func:`resident_points` keeps the points."""
    import weakref  # noqa: PLC0415

    dev = warp_device(device)
    slot = _RESIDENT_NEIGHBORS[0]
    if slot is not None and slot[2] == dev and slot[0]() is neighbors:
        return slot[1]
    nb = np.asarray(neighbors)
    if nb.ndim != 2 or not np.issubdtype(nb.dtype, np.integer):
        raise ValueError(f"neighbors must be a 2-D integer array (n, k), got {nb.dtype} {nb.shape}")
    if nb.shape[0] >= 2**31:
        raise ValueError(f"at most {2**31 - 1} points, got {nb.shape[0]}")
    arr = wp.array(np.ascontiguousarray(nb, dtype=np.int32), dtype=wp.int32, device=dev)
    _RESIDENT_NEIGHBORS[0] = (weakref.ref(neighbors), arr, dev)
    return arr


@wp.kernel
def _neighbor_candidates_kernel(labels: wp.array(dtype=wp.int32), nbrs: wp.array2d(dtype=wp.int32),
                                rows: wp.array(dtype=wp.int32), has_rows: int, cand: wp.array2d(dtype=wp.int32)):
    r, q = wp.tid()
    i = r
    if has_rows != 0:
        i = rows[r]
    if q == 0:
        cand[r, q] = labels[i]
    else:
        cand[r, q] = labels[nbrs[i, q - 1]]


def neighbor_candidates(labels, neighbors, rows=None, device: str = "auto"):
    """On the device, each row's candidate pieces for a reassignment: its own label, then its
    neighbours' (``labels`` (n,) ints, ``neighbors`` (n, k), host or int32 device arrays; ``rows``
    optional point indices): the (m, k + 1) int32 warp array that
    ``np.concatenate([labels[rows, None], labels[neighbors[rows]]], axis=1)`` holds, built without
    a host gather of m x k labels nor its upload, for :func:`shortest_codes`."""
    dev = warp_device(device)
    nb = neighbors if isinstance(neighbors, wp.array) else resident_neighbors(neighbors, device)
    n, k = int(nb.shape[0]), int(nb.shape[1])
    lab = np.asarray(labels)
    if lab.shape != (n,) or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be {n} integers (one per point of the graph), got {lab.dtype} {lab.shape}")
    if rows is not None:
        rows = np.asarray(rows)
        if rows.ndim != 1 or (rows.size and (rows.min() < 0 or rows.max() >= n)):
            raise ValueError(f"rows must be indices of the {n} points")
    m = n if rows is None else len(rows)
    cand = wp.empty((m, k + 1), dtype=wp.int32, device=dev)
    if m:
        rows_d = (wp.zeros(1, dtype=wp.int32, device=dev) if rows is None
                  else wp.array(rows.astype(np.int32), dtype=wp.int32, device=dev))
        wp.launch(_neighbor_candidates_kernel, dim=(m, k + 1),
                  inputs=[wp.array(lab.astype(np.int32), dtype=wp.int32, device=dev), nb, rows_d,
                          int(rows is not None), cand], device=dev)
    return cand


def piece_arrays(means, rotations, variances):
    """Whitened axes (L, d, d) with ``axes[l, k] = V_l[:, k] / sqrt(lam_lk)`` and precision matrices (L, d, d)."""
    inv_sqrt = 1.0 / np.sqrt(variances)
    axes = np.ascontiguousarray(np.swapaxes(rotations * inv_sqrt[:, None, :], 1, 2))
    prec = np.einsum("lak,lbk->lab", rotations * (1.0 / variances)[:, None, :], rotations)
    return axes, prec


def mixture_code_sums(Z, weights, means, rotations, variances, code_offsets, scatter=None, *, rows=None,
                      offsets=None, piece_offsets=None, device: str = "auto", check: bool = True) -> np.ndarray:
    """Weighted sums of the points' soft (mixture) codes, one per segment of rows.

    ``Z`` (n, d) points; ``weights`` (n,); ``scatter`` None, (n, d) (diagonals) or
    (n, d, d) (each point's own scatter). ``rows`` (m,) optional indices into Z:
    the rows coded are ``Z[rows]`` (a level's nodes, their points not gathered);
    without it, all n rows in order (m = n). ``offsets`` (n_seg + 1,) cuts the m
    rows into segments (default: one). Pieces: ``means`` (L, d), ``rotations``
    (L, d, d) with the axes in columns, ``variances`` (L, d) positive,
    ``code_offsets`` (L,) the point-independent bits of each piece's code
    (membership and normalisation); ``piece_offsets`` (n_seg + 1,) the pieces of
    each segment (default: all L for one segment). Returns (n_seg,) float64: per
    segment, the sum over its rows of ``w * -log2(sum_l 2^(-code_l))`` with
    ``code_l`` as ``PCD._codes`` gives it.

    ``Z``, ``weights`` and ``scatter`` may be float64 warp arrays already on the
    device (nothing is copied; they are not checked for NaN). ``check=False``
    skips the finiteness checks of numpy point arrays too (callers that validated
    their points); shapes and indices are always checked.
    """
    dev = warp_device(device)
    Z = _point_array(Z, "Z", dev, check)
    if Z.ndim != 2:
        raise ValueError(f"Z must be 2-D (n points, d dimensions), got shape {tuple(Z.shape)}")
    n, d = (int(v) for v in Z.shape)
    w = _point_array(weights, "weights", dev, False)
    if tuple(w.shape) != (n,):
        raise ValueError(f"weights must have shape ({n},), got {tuple(w.shape)}")
    if check and isinstance(w, np.ndarray) and not (np.all(np.isfinite(w)) and np.all(w >= 0)):
        raise ValueError("weights must be finite and >= 0")
    means = _float_array(means, "means")
    if means.ndim != 2 or means.shape[1] != d:
        raise ValueError(f"means must have shape (L, {d}), got {means.shape}")
    L = means.shape[0]
    rotations = _float_array(rotations, "rotations", (L, d, d))
    variances = _float_array(variances, "variances", (L, d))
    code_offsets = _float_array(code_offsets, "code_offsets", (L,))
    if rows is None:
        m = n
    else:
        rows = np.asarray(rows)
        if rows.ndim != 1 or not (np.issubdtype(rows.dtype, np.integer) or rows.size == 0):
            raise ValueError(f"rows must be a 1-D array of integer indices, got {rows.dtype} {rows.shape}")
        if rows.size and (rows.min() < 0 or rows.max() >= n):
            raise ValueError(f"rows must index the {n} points of Z (0 ... {n - 1})")
        m = len(rows)
    seg = _offsets([0, m] if offsets is None else offsets, m, "offsets")
    n_seg = len(seg) - 1
    pseg = _offsets([0, L] if piece_offsets is None else piece_offsets, L, "piece_offsets")
    if len(pseg) != n_seg + 1:
        raise ValueError(f"piece_offsets must have {n_seg + 1} entries (one range per segment), got {len(pseg)}")
    s_mode, S = SCATTER_NONE, None
    if scatter is not None:
        S = _point_array(scatter, "scatter", dev, check)
        if tuple(S.shape) == (n, d):
            s_mode = SCATTER_DIAG
        elif tuple(S.shape) == (n, d, d):
            s_mode = SCATTER_FULL
        else:
            raise ValueError(f"scatter must have shape ({n}, {d}) or ({n}, {d}, {d}), got {tuple(S.shape)}")
    for name, arr in (("means", means), ("rotations", rotations), ("code_offsets", code_offsets)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or infinity")
    if not (np.all(np.isfinite(variances)) and np.all(variances > 0)):
        raise ValueError("variances must be positive and finite")
    counts_rows = np.diff(seg)
    if np.any((counts_rows > 0) & (np.diff(pseg) == 0)):
        raise ValueError("a segment with rows has no pieces to code them")
    out = np.zeros(n_seg)
    if m == 0:
        return out
    if max(n, m, L) >= 2**31:
        raise ValueError(f"at most {2**31 - 1} points, rows and pieces, got {n}, {m} and {L}")
    axes, prec = piece_arrays(means, rotations, variances)
    if s_mode == SCATTER_DIAG:
        prec = np.diagonal(prec, axis1=1, axis2=2)
    elif s_mode == SCATTER_NONE:
        prec = prec[:0]
    # chunks never straddle a segment
    chunk = CUDA_CHUNK_ROWS if dev.is_cuda else CPU_CHUNK_ROWS
    counts = -(-counts_rows // chunk)
    first = np.concatenate(([0], np.cumsum(counts)))
    n_chunks = int(first[-1])
    cseg = np.repeat(np.arange(n_seg), counts)
    start = seg[cseg] + (np.arange(n_chunks) - first[cseg]) * chunk
    end = np.minimum(start + chunk, seg[cseg + 1])
    # two uploads for everything but the points: the pieces' floats, and the chunk table and rows
    P = np.concatenate([means.ravel(), axes.ravel(), prec.ravel(), code_offsets])
    at_axes, at_prec = L * d, L * d + L * d * d
    at_off = at_prec + prec.size
    I = np.concatenate([start, end, pseg[cseg], pseg[cseg + 1]] + ([] if rows is None else [rows])).astype(np.int32)

    def up(a, dtype=wp.float64):
        return a if isinstance(a, wp.array) else wp.array(a, dtype=dtype, device=dev)

    S2 = up(S) if s_mode == SCATTER_DIAG else _placeholder(dev, 2)
    S3 = up(S) if s_mode == SCATTER_FULL else _placeholder(dev, 3)
    sums = wp.empty(n_chunks, dtype=wp.float64, device=dev)
    wp.launch_tiled(kernel_for(d), dim=[n_chunks],
                    inputs=[up(Z), up(w), S2, S3, s_mode, up(P), at_axes, at_prec, at_off, up(I, wp.int32), n_chunks,
                            int(rows is not None), d, sums],
                    block_dim=BLOCK, device=dev)
    per_chunk = sums.numpy()
    nonempty = counts > 0
    out[nonempty] = np.add.reduceat(per_chunk, first[:-1][nonempty])
    return out


# ---------------------------------------------------------------------------------------------- reassignment

@wp.kernel
def _shortest_code_kernel(Z: wp.array2d(dtype=wp.float64), w: wp.array(dtype=wp.float64),
                          S2: wp.array2d(dtype=wp.float64), S3: wp.array3d(dtype=wp.float64), s_mode: int,
                          P: wp.array(dtype=wp.float64), at_axes: int, at_prec: int, at_off: int,
                          rows: wp.array(dtype=wp.int32), has_rows: int, cand: wp.array2d(dtype=wp.int32),
                          usable: wp.array(dtype=wp.int32), d: int,
                          choice: wp.array(dtype=wp.int32), bits: wp.array(dtype=wp.float64)):
    # Row r (point rows[r] with has_rows): the usable candidate piece that codes it in the fewest bits,
    # ties to the lowest piece index (as PCD._shortest_code, which visits pieces in increasing order
    # and replaces only on fewer bits); -1 and inf where no candidate is usable. P as in
    # _soft_code_kernel.
    r = wp.tid()
    i = r
    if has_rows != 0:
        i = rows[r]
    inv_w = wp.float64(1.0) / wp.max(w[i], _TINY_W)
    best = _INF
    best_p = int(-1)
    for q in range(cand.shape[1]):
        l = cand[r, q]
        if l < 0:
            continue
        if usable[l] == 0:
            continue
        maha = wp.float64(0.0)
        for k in range(d):
            y = wp.float64(0.0)
            for j in range(d):
                y += (Z[i, j] - P[l * d + j]) * P[at_axes + (l * d + k) * d + j]
            maha += y * y
        if s_mode == SCATTER_DIAG:
            sc = wp.float64(0.0)
            for a in range(d):
                sc += S2[i, a] * P[at_prec + l * d + a]
            maha += sc * inv_w
        elif s_mode == SCATTER_FULL:
            sc = wp.float64(0.0)
            for a in range(d):
                for b in range(d):
                    sc += S3[i, a, b] * P[at_prec + (l * d + a) * d + b]
            maha += sc * inv_w
        code = P[at_off + l] + _HALF_LOG2E * maha
        if code < best or (code == best and l < best_p):
            best = code
            best_p = l
    choice[r] = best_p
    bits[r] = best


def shortest_codes(Z, weights, means, rotations, variances, code_offsets, candidates, scatter=None, *,
                   usable=None, rows=None, device: str = "auto", check: bool = True):
    """Per row, the candidate piece that codes the point in the fewest bits: what
    ``PCD._shortest_code`` returns, ``(piece, bits)``, as one kernel.

    Points and pieces as for :func:`mixture_code_sums` (``rows`` (m,) optional indices into
    Z; ``Z``, ``weights``, ``scatter`` may be device-resident warp arrays). ``candidates``
    (m, k) piece indices per row (repeats allowed, -1 for none; an int32 warp array on the device,
    as :func:`neighbor_candidates` makes, passes unchecked); ``usable`` (L,) bool, pieces
    that may be chosen (default all). Returns ``choice`` (m,) int64, -1 where no candidate is
    usable, and ``bits`` (m,) float64, inf there. Ties go to the lower piece index; the
    kernel's codes equal numpy's to ~1e-15 relative, so two pieces closer than that may be
    ordered differently.
    """
    dev = warp_device(device)
    Z = _point_array(Z, "Z", dev, check)
    if Z.ndim != 2:
        raise ValueError(f"Z must be 2-D (n points, d dimensions), got shape {tuple(Z.shape)}")
    n, d = (int(v) for v in Z.shape)
    w = _point_array(weights, "weights", dev, False)
    if tuple(w.shape) != (n,):
        raise ValueError(f"weights must have shape ({n},), got {tuple(w.shape)}")
    if check and isinstance(w, np.ndarray) and not (np.all(np.isfinite(w)) and np.all(w >= 0)):
        raise ValueError("weights must be finite and >= 0")
    means = _float_array(means, "means")
    if means.ndim != 2 or means.shape[1] != d:
        raise ValueError(f"means must have shape (L, {d}), got {means.shape}")
    L = means.shape[0]
    rotations = _float_array(rotations, "rotations", (L, d, d))
    variances = _float_array(variances, "variances", (L, d))
    code_offsets = _float_array(code_offsets, "code_offsets", (L,))
    for name, arr in (("means", means), ("rotations", rotations), ("code_offsets", code_offsets)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or infinity")
    if not (np.all(np.isfinite(variances)) and np.all(variances > 0)):
        raise ValueError("variances must be positive and finite")
    if rows is not None:
        rows = np.asarray(rows)
        if rows.ndim != 1 or not (np.issubdtype(rows.dtype, np.integer) or rows.size == 0):
            raise ValueError(f"rows must be a 1-D array of integer indices, got {rows.dtype} {rows.shape}")
        if rows.size and (rows.min() < 0 or rows.max() >= n):
            raise ValueError(f"rows must index the {n} points of Z (0 ... {n - 1})")
    m = n if rows is None else len(rows)
    if isinstance(candidates, wp.array):  # built on the device (neighbor_candidates): shape and type only
        cand = candidates
        if cand.dtype != wp.int32 or cand.ndim != 2 or int(cand.shape[0]) != m:
            raise ValueError(f"device candidates must be an int32 warp array of shape ({m}, k), "
                             f"got {cand.dtype} {tuple(cand.shape)}")
    else:
        cand = np.asarray(candidates)
        if cand.ndim != 2 or cand.shape[0] != m or not (np.issubdtype(cand.dtype, np.integer) or cand.size == 0):
            raise ValueError(f"candidates must be an integer array of shape ({m}, k), got {cand.dtype} {cand.shape}")
        if cand.size and (cand.min() < -1 or cand.max() >= L):
            raise ValueError(f"candidates must be piece indices 0 ... {L - 1} (or -1 for none)")
    ok = np.ones(L, dtype=bool) if usable is None else np.asarray(usable)
    if ok.shape != (L,) or ok.dtype != bool:
        raise ValueError(f"usable must be a boolean array of shape ({L},), got {ok.dtype} {ok.shape}")
    s_mode, S = SCATTER_NONE, None
    if scatter is not None:
        S = _point_array(scatter, "scatter", dev, check)
        if tuple(S.shape) == (n, d):
            s_mode = SCATTER_DIAG
        elif tuple(S.shape) == (n, d, d):
            s_mode = SCATTER_FULL
        else:
            raise ValueError(f"scatter must have shape ({n}, {d}) or ({n}, {d}, {d}), got {tuple(S.shape)}")
    if m == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    if max(n, m, L) >= 2**31:
        raise ValueError(f"at most {2**31 - 1} points, rows and pieces, got {n}, {m} and {L}")
    if L == 0:
        return np.full(m, -1, dtype=np.int64), np.full(m, np.inf)
    axes, prec = piece_arrays(means, rotations, variances)
    if s_mode == SCATTER_DIAG:
        prec = np.diagonal(prec, axis1=1, axis2=2)
    elif s_mode == SCATTER_NONE:
        prec = prec[:0]
    P = np.concatenate([means.ravel(), axes.ravel(), prec.ravel(), code_offsets])
    at_axes, at_prec = L * d, L * d + L * d * d
    at_off = at_prec + prec.size

    def up(a, dtype=wp.float64):
        return a if isinstance(a, wp.array) else wp.array(a, dtype=dtype, device=dev)

    choice = wp.empty(m, dtype=wp.int32, device=dev)
    bits = wp.empty(m, dtype=wp.float64, device=dev)
    rows_d = wp.zeros(1, dtype=wp.int32, device=dev) if rows is None else up(rows.astype(np.int32), wp.int32)
    wp.launch(_shortest_code_kernel, dim=m,
              inputs=[up(Z), up(w), up(S) if s_mode == SCATTER_DIAG else _placeholder(dev, 2),
                      up(S) if s_mode == SCATTER_FULL else _placeholder(dev, 3), s_mode, up(P), at_axes, at_prec,
                      at_off, rows_d, int(rows is not None),
                      cand if isinstance(cand, wp.array) else up(np.ascontiguousarray(cand, dtype=np.int32), wp.int32),
                      up(ok.astype(np.int32), wp.int32), d, choice, bits],
              block_dim=BLOCK, device=dev)  # the module's one block size: another would build it again
    return choice.numpy().astype(np.int64), bits.numpy()
