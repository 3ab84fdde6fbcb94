"""CHOP's cut scan as warp kernels: the same contract as ``cutscan.cut_scan``.

Level-synchronous: every collection of one CHOP level, and several eigen-axes
at once, go through one set of launches; nothing loops over collections.
Per batch of axes the pipeline is

1. keys and sort. With ``KEYS = "f32"`` (the default) each (axis, point) pair
   gets its projection rounded to float32 (``-0.0`` and ``+0.0`` one key, as
   numpy's comparisons see them) and one stable radix sort by that key orders
   the rows up to runs of equal float32 keys (rounding is monotone). The
   float64 projections are gathered in that order; the first out-of-order pair
   of each run marks the run's start and one thread per marked run
   insertion-sorts it by the float64 value, stably, which gives the order of a
   stable float64 sort. A run longer than ``MAX_TIE_RUN`` that needs reordering
   (projections beyond float32's range, or clustered below its resolution)
   makes the scan redo itself with ``KEYS = "f64"``: a float64-key radix sort.
   Where there is more than one (axis, collection) segment, a second stable
   radix sort by the segment id over only the bits it needs follows. The two
   stable sorts give exactly ``np.lexsort((y, seg))``'s order, ties kept in
   input order.
2. gather: the weight and the projection of each sorted row, stored densely.
3. chunk sums: the sorted rows are cut into chunks that never straddle a
   segment; one thread per (chunk, group of G axes; G = 4 for d <= 4, else 8)
   sums ``w``, ``w·y`` and ``w·y² + s`` (first pass over the points). A group
   takes the interleaved columns g, g + n_groups, ..., so the group threads of
   one row (adjacent lanes) read adjacent columns.
4. chunk prefix: a two-level exclusive scan of the chunk sums (float64).
5. cost: one thread per (chunk, group) walks its rows again, carrying the
   prefix moments (second pass), and evaluates the diagonal-Gaussian DL of both
   sides at every row (sums of log2 variances as exact exponent sums plus one
   log2 of a mantissa product). With one group it keeps the chunk's first
   minimum; with several, each group writes its part of the log-determinant
   term, group 0 also the row's left weight, and a combine kernel (one block per
   chunk, threads on consecutive rows) adds them and reduces to the chunk's
   first minimum.
6. segmented argmin: the first minimum per segment, by two rounds of atomic
   minima (cost, then row index), which is deterministic.

The moment kernels are compiled for each group size, with and without
per-point scatter (no scatter registers where there is none) and with the
register caps in ``REGISTER_CAPS``; ``GROUP_OVERRIDE``, ``CUDA_MAX_REGISTERS``,
``CUDA_THREADS`` and ``KEYS`` select among them (bench/gpu_cutscan.py sweeps them).

Prefix sums restart per segment by subtracting the prefix at the segment's
first chunk, as the numpy reference does; the float64 error this adds is
eps times the mass before the segment, the same order as the reference's own.

Inputs may be numpy arrays or warp arrays already on the target device (then
nothing is copied). Bad inputs raise ValueError; non-finite or absurdly large
values found by the kernels raise ValueError after the scan.
"""
from __future__ import annotations

import math
import threading

import numpy as np

from .backend import import_warp, warp_device
from .cutscan import CutScanResult
from .dl import LOG2_2PIE, VAR_FLOOR

wp = import_warp()
wp.set_module_options({"enable_backward": False})  # no gradients needed; backward codegen fails for vec writes

GROUPS = (4, 8)  # compiled eigen-axes per thread (registers: 4 moment vectors of G float64); group_size(d) picks
GROUP_OVERRIDE: int | None = None  # force one of GROUPS (benchmarks)
REGISTER_CAPS = (128,)  # compiled register caps for the moment kernels (more threads per SM, some spills)
CUDA_MAX_REGISTERS: int | None = None  # one of REGISTER_CAPS, or None: the compiler's choice
KEYS = "f32"  # "f32": float32 radix sort + exact float64 fix-up of tied runs; "f64": float64 radix sort
MAX_TIE_RUN = 64  # longer runs of equal float32 keys that need reordering: the scan redoes itself with "f64"
F64_RESCANS = 0  # scans redone with "f64" keys (TIE_LONG), counted for tests and benchmarks
COMBINE_BLOCK = 256  # threads per chunk in the combine kernel: the module's block_dim (another size rebuilds it)
MAX_ABS = 1.0e150  # larger projections overflow w·y² in float64
ROWS_PER_BATCH = 1 << 24  # (axis, point) rows sorted together; bounds the scratch memory
STAGE_TIMES: dict | None = None  # set to a dict to get seconds per stage (synchronises: benchmarks only)
CUDA_THREADS = 65536  # threads the chunked kernels aim for on a GPU (an H100 holds ~270k)
CPU_CHUNK = 256  # rows per chunk on warp's CPU device, whose threads run one after another
# one collection: one axis per batch (no segment sort, no gather pass). Measured (H100, session 8): not
# faster (1M x 4: 3.05 vs 2.23 ms, more launches; 4M x 4: 6.42 vs 6.41 ms), so off
SINGLE_COLLECTION_AXIS_BATCHES = False
# several (axis, collection) segments per sort, float32 keys: the weights are read with the projections before
# the segment sort, which then moves positions in that order, so the pass after it reads the sorted arrays in
# order instead of Y and w at random rows again (the same rows and values, one random pass fewer)
GATHER_FROM_SORTED = True
SCRATCH_BYTES = 1 << 30  # per device: scan scratch kept between scans (grow-only per buffer); 0: fresh per scan

_F64 = wp.float64
_LOG2_2PIE = wp.constant(wp.float64(LOG2_2PIE))
_VAR_FLOOR = wp.constant(wp.float64(VAR_FLOOR))
_TINY = wp.constant(wp.float64(1.0e-300))
_HUGE = wp.constant(wp.float64(MAX_ABS))
_INF = wp.constant(wp.float64(math.inf))

BAD_Y, BAD_W, BAD_S = 1, 2, 4
BAD_M = 16  # moment sums beyond float64's range (weights × projections² too large)
TIE_LONG = 8  # a run of equal float32 keys too long to reorder in one thread
NO_ROW = 2**31 - 1


@wp.func
def _exp_mant(v: wp.float64):
    # v = m * 2^e with m in [1, 2), from the bits (v >= VAR_FLOOR > 0, so normal and positive).
    # Sums of log2 v as an exact integer sum of e plus one log2 of the product of the m's: no
    # overflow guard and no branch per axis (a product of G <= 8 mantissas stays below 2^8).
    # e = 1024 marks infinity, which the caller turns into an infinite side.
    b = wp.cast(v, wp.int64)
    e = int(b >> wp.int64(52)) - 1023
    m = wp.cast((b & wp.int64(0xFFFFFFFFFFFFF)) | wp.int64(0x3FF0000000000000), wp.float64)
    return e, m


@wp.func
def _side_base_l(W: wp.float64, d: int, lN: wp.float64):
    # DL of one side except its log-determinant term (see cutscan.side_cost), with one log2 of W:
    # log2(W/N) = log2 W - lN and log2 max(W, 1) = max(log2 W, 0). lN = log2 N comes from the caller,
    # computed once per thread (the cost kernel's rows took six float64 log2 each, now four).
    lw = wp.log2(wp.max(W, _TINY))
    return (W * (wp.float64(0.5) * wp.float64(d) * _LOG2_2PIE) - W * (lw - lN)
            + wp.float64(d) * wp.max(lw, wp.float64(0.0)) + wp.float64(0.5) * lN)


@wp.func
def _prefix(excl: wp.array2d(dtype=wp.float64), bx: wp.array2d(dtype=wp.float64), c: int, col: int, B: int):
    return excl[c, col] + bx[c // B, col]


@wp.kernel
def _keys_kernel(Y: wp.array2d(dtype=wp.float64), k0: int, n: int,
                 keys: wp.array(dtype=wp.float64), vals: wp.array(dtype=wp.int32)):
    t = wp.tid()
    a = t // n
    i = t - a * n
    y = Y[i, k0 + a]
    if y == wp.float64(0.0):
        y = wp.float64(0.0)  # -0.0 == +0.0 for numpy's lexsort: one key for both
    keys[t] = y
    vals[t] = t


@wp.func
def _segment_of(offsets: wp.array(dtype=wp.int32), n_seg: int, i: int):
    lo = int(0)
    hi = n_seg
    while hi - lo > 1:  # last segment whose start is <= i (empty segments repeat offsets)
        mid = (lo + hi) // 2
        if offsets[mid] <= i:
            lo = mid
        else:
            hi = mid
    return lo


@wp.kernel
def _segkey_kernel(vals: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32), n_seg: int, n: int,
                   keys: wp.array(dtype=wp.int32)):
    r = wp.tid()
    v = vals[r]
    a = v // n
    keys[r] = a * n_seg + _segment_of(offsets, n_seg, v - a * n)


@wp.kernel
def _gather_kernel(vals: wp.array(dtype=wp.int32), n: int, Y: wp.array2d(dtype=wp.float64), k0: int,
                   w: wp.array(dtype=wp.float64), idx: wp.array(dtype=wp.int32),
                   sw: wp.array(dtype=wp.float64), sy: wp.array(dtype=wp.float64), need_sy: int,
                   flags: wp.array(dtype=wp.int32)):
    r = wp.tid()
    v = vals[r]
    a = v // n
    i = v - a * n
    idx[r] = i
    wi = w[i]
    if not (wi >= wp.float64(0.0) and wi < _INF):
        wp.atomic_or(flags, 0, BAD_W)
    sw[r] = wi
    if need_sy != 0:
        sy[r] = Y[i, k0 + a]


@wp.kernel
def _segkey_pos_kernel(vals: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32), n_seg: int, n: int,
                       keys: wp.array(dtype=wp.int32), rows: wp.array(dtype=wp.int32)):
    # as _segkey_kernel, and the sorted (axis, row) ids move to ``rows`` while ``vals`` becomes the
    # positions 0..m-1 that the segment sort then carries
    r = wp.tid()
    v = vals[r]
    a = v // n
    keys[r] = a * n_seg + _segment_of(offsets, n_seg, v - a * n)
    rows[r] = v
    vals[r] = r


@wp.kernel
def _gather_sorted_kernel(pos: wp.array(dtype=wp.int32), rows: wp.array(dtype=wp.int32), n: int,
                          sy_in: wp.array(dtype=wp.float64), sw_in: wp.array(dtype=wp.float64),
                          idx: wp.array(dtype=wp.int32), sy: wp.array(dtype=wp.float64),
                          sw: wp.array(dtype=wp.float64)):
    # within one segment the positions rise (a stable sort of rows already in projection order)
    r = wp.tid()
    p = pos[r]
    v = rows[p]
    idx[r] = v - (v // n) * n
    sy[r] = sy_in[p]
    sw[r] = sw_in[p]


@wp.kernel
def _keys32_kernel(Y: wp.array2d(dtype=wp.float64), k0: int, n: int,
                   keys: wp.array(dtype=wp.float32), vals: wp.array(dtype=wp.int32)):
    # float32 keys: rounding is monotone (y1 < y2 gives k1 <= k2), so a stable float32 sort orders
    # the rows up to runs of equal keys, which _tie_* then order by the float64 value
    t = wp.tid()
    a = t // n
    i = t - a * n
    k = wp.float32(Y[i, k0 + a])
    if k == wp.float32(0.0):
        k = wp.float32(0.0)  # -0.0 and +0.0 (and values that round to either) are one key
    keys[t] = k
    vals[t] = t


@wp.kernel
def _pregather_kernel(vals: wp.array(dtype=wp.int32), n: int, Y: wp.array2d(dtype=wp.float64), k0: int,
                      w: wp.array(dtype=wp.float64), with_w: int,
                      sy: wp.array(dtype=wp.float64), sw: wp.array(dtype=wp.float64),
                      run_start: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32)):
    r = wp.tid()
    v = vals[r]
    a = v // n
    i = v - a * n
    sy[r] = Y[i, k0 + a]
    run_start[r] = 0  # cleared here, not by a launch of its own: _tie_mark_kernel sets it next
    if with_w != 0:
        wi = w[i]
        if not (wi >= wp.float64(0.0) and wi < _INF):
            wp.atomic_or(flags, 0, BAD_W)
        sw[r] = wi


@wp.kernel
def _tie_mark_kernel(keys: wp.array(dtype=wp.float32), sy: wp.array(dtype=wp.float64), m: int, max_run: int,
                     run_start: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32)):
    # Reads keys and values only: the first out-of-order pair of each run of equal float32 keys marks
    # the run's start (one writer per run; a plain store, no shared counter to contend for).
    r = wp.tid()
    if r + 1 >= m:
        return
    k = keys[r]
    if not (keys[r + 1] == k and sy[r] > sy[r + 1]):
        return
    s = r
    while s > 0 and keys[s - 1] == k:
        if sy[s - 1] > sy[s]:
            return  # an earlier pair of this run lists it
        s = s - 1
        if r - s >= max_run:
            wp.atomic_or(flags, 0, TIE_LONG)
            return
    run_start[s] = 1


@wp.kernel
def _tie_fix_kernel(keys: wp.array(dtype=wp.float32), sy: wp.array(dtype=wp.float64),
                    sw: wp.array(dtype=wp.float64), with_w: int, vals: wp.array(dtype=wp.int32), m: int,
                    run_start: wp.array(dtype=wp.int32), max_run: int, flags: wp.array(dtype=wp.int32)):
    # One thread per marked run: a stable insertion sort by the float64 value. The float32 sort kept
    # each run in input order, so the run ends up ordered by (value, input position), lexsort's order.
    s = wp.tid()
    if run_start[s] != 0:
        k = keys[s]
        e = s + 1
        long_run = int(0)
        while e < m and keys[e] == k:
            e = e + 1
            if e - s > max_run:
                long_run = 1
                break
        if long_run != 0:
            wp.atomic_or(flags, 0, TIE_LONG)
        else:
            for j in range(s + 1, e):
                y = sy[j]
                v = vals[j]
                wj = wp.float64(0.0)
                if with_w != 0:
                    wj = sw[j]
                q = j - 1
                while q >= s and sy[q] > y:
                    sy[q + 1] = sy[q]
                    vals[q + 1] = vals[q]
                    if with_w != 0:
                        sw[q + 1] = sw[q]
                    q = q - 1
                sy[q + 1] = y
                vals[q + 1] = v
                if with_w != 0:
                    sw[q + 1] = wj


_MOMENT_KERNELS: dict = {}
# The moment kernels live in a module of their own, launched with MOMENT_BLOCK threads per block:
# registers are granted per block, so at 256 threads a kernel of 129-255 registers runs one block
# (8 warps) per SM whatever its count; at 128 threads 160 registers give 12 warps, 128 give 16.
# (A module is built once per block size it is launched with: the main module stays at 256.)
MOMENTS_MODULE = __name__ + "_moments"
MOMENT_BLOCK = 128
wp.set_module_options({"enable_backward": False, "block_dim": MOMENT_BLOCK, "default_grid_stride": False},
                      module=MOMENTS_MODULE)


def _moment_kernels(G: int, has_s: bool, max_registers: int | None = None):
    """The chunk-sum and cost kernels for ``G`` eigen-axes per thread, with or without per-point scatter.

    Both are compile-time choices: the running moments are vectors of G float64, and without scatter
    there are no scatter loads or registers. Registers decide how many threads (and so how many rows
    in flight) an SM holds: the cost kernel with G = 8 and scatter registers had 255 plus spills.
    """
    key = (int(G), bool(has_s), max_registers)
    if key in _MOMENT_KERNELS:
        return _MOMENT_KERNELS[key]
    vec = wp.types.vector(length=G, dtype=wp.float64)

    @wp.func
    def row_of(A: wp.array2d(dtype=wp.float64), i: int, g: int, n_groups: int, d: int):
        # group g's columns of row i: g, g + n_groups, ... (zeros past column d). Interleaved, so the
        # group threads of one row (adjacent lanes) read adjacent columns: one cache line per load
        v = vec()
        for q in range(wp.static(G)):
            j = q * n_groups + g
            if j < d:
                v[q] = A[i, j]
        return v

    cap = f"_r{max_registers}" if max_registers else ""

    @wp.kernel(enable_backward=False, name=f"chunk_sums_g{G}_s{int(has_s)}{cap}", cuda_max_registers=max_registers,
               module=MOMENTS_MODULE)
    def chunk_sums(Y: wp.array2d(dtype=wp.float64), S: wp.array2d(dtype=wp.float64),
                   idx: wp.array(dtype=wp.int32), sw: wp.array(dtype=wp.float64),
                   ch_start: wp.array(dtype=wp.int32), ch_end: wp.array(dtype=wp.int32), d: int,
                   n_groups: int, sums: wp.array2d(dtype=wp.float64), flags: wp.array(dtype=wp.int32)):
        c, g = wp.tid()
        s1 = vec()
        s2 = vec()
        sW = wp.float64(0.0)
        bad = int(0)
        r0 = ch_start[c]
        r1 = ch_end[c]
        y1 = vec()
        s1n = vec()
        y2 = vec()
        s2n = vec()
        if r0 < r1:
            i1 = idx[r0]
            i2 = idx[wp.min(r0 + 1, r1 - 1)]
            y1 = row_of(Y, i1, g, n_groups, d)
            y2 = row_of(Y, i2, g, n_groups, d)
            if wp.static(has_s):
                s1n = row_of(S, i1, g, n_groups, d)
                s2n = row_of(S, i2, g, n_groups, d)
        for r in range(r0, r1):
            ycur = y1
            scur = s1n
            y1 = y2
            s1n = s2n
            # two rows' loads in flight before this row's arithmetic (the chunk's last row loads
            # itself again: no branch, so no select of whole vectors)
            inext = idx[wp.min(r + 2, r1 - 1)]
            y2 = row_of(Y, inext, g, n_groups, d)
            if wp.static(has_s):
                s2n = row_of(S, inext, g, n_groups, d)
            wr = sw[r]
            sW += wr
            for q in range(wp.static(G)):
                y = ycur[q]
                if not (wp.abs(y) <= _HUGE):
                    bad = bad | BAD_Y
                wy = wr * y
                m2 = wy * y
                if wp.static(has_s):
                    sv = scur[q]
                    if not (wp.abs(sv) <= _HUGE):
                        bad = bad | BAD_S
                    m2 = m2 + sv
                s1[q] = s1[q] + wy
                s2[q] = s2[q] + m2
        if not (wp.abs(sW) < _INF):
            bad = bad | BAD_M
        for q in range(wp.static(G)):
            if not (wp.abs(s1[q]) < _INF and wp.abs(s2[q]) < _INF):
                bad = bad | BAD_M
        if bad != 0:
            wp.atomic_or(flags, 0, bad)
        if g == 0:
            sums[c, 0] = sW
        for q in range(wp.static(G)):
            j = q * n_groups + g
            if j < d:
                sums[c, 1 + j] = s1[q]
                sums[c, 1 + d + j] = s2[q]

    @wp.kernel(enable_backward=False, name=f"cost_g{G}_s{int(has_s)}{cap}", cuda_max_registers=max_registers,
               module=MOMENTS_MODULE)
    def cost(Y: wp.array2d(dtype=wp.float64), S: wp.array2d(dtype=wp.float64),
             idx: wp.array(dtype=wp.int32), sw: wp.array(dtype=wp.float64), sy: wp.array(dtype=wp.float64),
             ch_start: wp.array(dtype=wp.int32), ch_end: wp.array(dtype=wp.int32),
             ch_first: wp.array(dtype=wp.int32), ch_last: wp.array(dtype=wp.int32),
             ch_vend: wp.array(dtype=wp.int32),
             sums: wp.array2d(dtype=wp.float64), excl: wp.array2d(dtype=wp.float64),
             bx: wp.array2d(dtype=wp.float64), B: int, d: int, n_groups: int,
             n_total: wp.float64, min_weight: wp.float64,
             partial: wp.array2d(dtype=wp.float64),
             ch_cost: wp.array(dtype=wp.float64), ch_row: wp.array(dtype=wp.int32),
             ch_lw: wp.array(dtype=wp.float64), flags: wp.array(dtype=wp.int32)):
        c, g = wp.tid()
        f = ch_first[c]
        last = ch_last[c]
        vend = ch_vend[c]
        pf = _prefix(excl, bx, f, 0, B)
        LW = _prefix(excl, bx, c, 0, B) - pf
        TW = _prefix(excl, bx, last, 0, B) + sums[last, 0] - pf
        L1 = vec()
        L2 = vec()
        T1 = vec()
        T2 = vec()
        for q in range(wp.static(G)):
            j = q * n_groups + g
            if j < d:
                p1 = _prefix(excl, bx, f, 1 + j, B)
                L1[q] = _prefix(excl, bx, c, 1 + j, B) - p1
                T1[q] = _prefix(excl, bx, last, 1 + j, B) + sums[last, 1 + j] - p1
                p2 = _prefix(excl, bx, f, 1 + d + j, B)
                L2[q] = _prefix(excl, bx, c, 1 + d + j, B) - p2
                T2[q] = _prefix(excl, bx, last, 1 + d + j, B) + sums[last, 1 + d + j] - p2
                if not (wp.abs(T1[q]) < _INF and wp.abs(T2[q]) < _INF):
                    wp.atomic_or(flags, 0, BAD_M)  # finite chunk sums whose total overflows
        best = _INF
        best_row = int(-1)
        best_lw = wp.float64(0.0)
        lN = wp.log2(n_total)
        one = wp.float64(1.0)
        half = wp.float64(0.5)
        r0 = ch_start[c]
        r1 = ch_end[c]
        ynext = vec()
        snext = vec()
        if r0 < r1:
            ynext = row_of(Y, idx[r0], g, n_groups, d)
            if wp.static(has_s):
                snext = row_of(S, idx[r0], g, n_groups, d)
        for r in range(r0, r1):
            ycur = ynext
            scur = snext
            inext = idx[wp.min(r + 1, r1 - 1)]  # next row's loads in flight while this row is evaluated
            ynext = row_of(Y, inext, g, n_groups, d)
            if wp.static(has_s):
                snext = row_of(S, inext, g, n_groups, d)
            wr = sw[r]
            LW = LW + wr
            RW = TW - LW
            invL = one / wp.max(LW, _TINY)  # two divisions per row, not four per axis: fp64 division is slow
            invR = one / wp.max(RW, _TINY)
            pl = one
            pr = one
            el = int(0)
            er = int(0)
            inf_l = int(0)
            inf_r = int(0)
            for q in range(wp.static(G)):
                j = q * n_groups + g
                if j < d:
                    y = ycur[q]
                    wy = wr * y
                    m2 = wy * y
                    if wp.static(has_s):
                        m2 = m2 + scur[q]
                    L1[q] = L1[q] + wy
                    L2[q] = L2[q] + m2
                    ml = L1[q] * invL
                    mr = (T1[q] - L1[q]) * invR
                    e, mt = _exp_mant(wp.max(L2[q] * invL - ml * ml, _VAR_FLOOR))
                    el += e
                    inf_l = inf_l | int(e == 1024)
                    pl = pl * mt
                    e, mt = _exp_mant(wp.max((T2[q] - L2[q]) * invR - mr * mr, _VAR_FLOOR))
                    er += e
                    inf_r = inf_r | int(e == 1024)
                    pr = pr * mt
            sl = wp.float64(el) + wp.log2(pl)
            sr = wp.float64(er) + wp.log2(pr)
            if inf_l != 0:
                sl = _INF
            if inf_r != 0:
                sr = _INF
            part = half * (LW * sl) + half * (RW * sr)
            if n_groups > 1:
                partial[r, g] = part
                if g == 0:
                    partial[r, n_groups] = LW  # the combine kernel then needs no running sum
            else:
                ok = r + 1 < vend
                if ok:
                    ok = sy[r + 1] > sy[r] and LW >= min_weight and RW >= min_weight
                if ok:
                    cval = part + _side_base_l(LW, d, lN) + _side_base_l(RW, d, lN)
                    if cval < best:
                        best = cval
                        best_row = r
                        best_lw = LW
        if n_groups == 1:
            ch_cost[c] = best
            ch_row[c] = best_row
            ch_lw[c] = best_lw

    _MOMENT_KERNELS[key] = (chunk_sums, cost)
    return chunk_sums, cost


for _g in GROUPS:  # every variant at import: one module build, not a rebuild at a variant's first use
    for _has_s in (False, True):
        _moment_kernels(_g, _has_s)
        for _cap in REGISTER_CAPS:
            _moment_kernels(_g, _has_s, _cap)


def group_size(d: int) -> int:
    """Eigen-axes per thread: 4 where d <= 4 (no padded registers), else 8."""
    if GROUP_OVERRIDE is not None:
        if GROUP_OVERRIDE not in GROUPS:
            raise ValueError(f"GROUP_OVERRIDE must be one of {GROUPS}, got {GROUP_OVERRIDE!r}")
        return GROUP_OVERRIDE
    return 4 if d <= 4 else 8


@wp.kernel
def _combine_kernel(sy: wp.array(dtype=wp.float64),
                    ch_start: wp.array(dtype=wp.int32), ch_end: wp.array(dtype=wp.int32),
                    ch_first: wp.array(dtype=wp.int32), ch_last: wp.array(dtype=wp.int32),
                    ch_vend: wp.array(dtype=wp.int32),
                    sums: wp.array2d(dtype=wp.float64), excl: wp.array2d(dtype=wp.float64),
                    bx: wp.array2d(dtype=wp.float64), B: int, d: int, n_groups: int,
                    n_total: wp.float64, min_weight: wp.float64, partial: wp.array2d(dtype=wp.float64),
                    ch_cost: wp.array(dtype=wp.float64), ch_row: wp.array(dtype=wp.int32),
                    ch_lw: wp.array(dtype=wp.float64)):
    # One block per chunk, its threads on consecutive rows (coalesced reads of the partial costs and
    # of LW, which the cost kernel stored); the first minimum by two block reductions (cost, then row).
    c, lane = wp.tid()
    step = wp.block_dim()  # 1 on warp's CPU device: one thread walks the chunk
    f = ch_first[c]
    last = ch_last[c]
    vend = ch_vend[c]
    pf = _prefix(excl, bx, f, 0, B)
    TW = _prefix(excl, bx, last, 0, B) + sums[last, 0] - pf
    best = _INF
    best_row = int(NO_ROW)
    lN = wp.log2(n_total)
    r = ch_start[c] + lane
    r1 = ch_end[c]
    while r < r1:
        LW = partial[r, n_groups]
        RW = TW - LW
        ok = r + 1 < vend
        if ok:
            ok = sy[r + 1] > sy[r] and LW >= min_weight and RW >= min_weight
        if ok:
            cval = _side_base_l(LW, d, lN) + _side_base_l(RW, d, lN)
            for g in range(n_groups):
                cval = cval + partial[r, g]
            if cval < best:  # rows in increasing order: the thread keeps its first minimum
                best = cval
                best_row = r
        r = r + step
    low = wp.tile_min(wp.tile(best))
    lowest = low[0]
    cand = int(NO_ROW)
    if best == lowest and best < _INF:
        cand = best_row
    first = wp.tile_min(wp.tile(cand))
    if lane == 0:
        row = first[0]
        if lowest < _INF and row != NO_ROW:
            ch_cost[c] = lowest
            ch_row[c] = row
            ch_lw[c] = partial[row, n_groups]
        else:
            ch_cost[c] = _INF
            ch_row[c] = -1
            ch_lw[c] = wp.float64(0.0)


@wp.func
def _exclusive_scan(src: wp.array2d(dtype=wp.float64), start: int, end: int, col: int,
                    dst: wp.array2d(dtype=wp.float64)) -> wp.float64:
    # dst[r, col] = src[start, col] + ... + src[r - 1, col] for r in start .. end - 1; returns the total
    run = wp.float64(0.0)
    c = start
    while c + 4 <= end:  # four loads in flight before the dependent adds
        v0 = src[c, col]
        v1 = src[c + 1, col]
        v2 = src[c + 2, col]
        v3 = src[c + 3, col]
        dst[c, col] = run
        run = run + v0
        dst[c + 1, col] = run
        run = run + v1
        dst[c + 2, col] = run
        run = run + v2
        dst[c + 3, col] = run
        run = run + v3
        c = c + 4
    while c < end:
        dst[c, col] = run
        run = run + src[c, col]
        c = c + 1
    return run


@wp.kernel
def _block_scan_kernel(sums: wp.array2d(dtype=wp.float64), n_chunks: int, B: int,
                       excl: wp.array2d(dtype=wp.float64), btot: wp.array2d(dtype=wp.float64)):
    b, col = wp.tid()
    btot[b, col] = _exclusive_scan(sums, b * B, wp.min(b * B + B, n_chunks), col, excl)


@wp.kernel
def _block_carry_kernel(btot: wp.array2d(dtype=wp.float64), n_blocks: int, bx: wp.array2d(dtype=wp.float64)):
    col = wp.tid()
    _exclusive_scan(btot, 0, n_blocks, col, bx)


@wp.kernel
def _seg_argmin_kernel(ch_cost: wp.array(dtype=wp.float64), ch_row: wp.array(dtype=wp.int32),
                       ch_lw: wp.array(dtype=wp.float64), seg_first: wp.array(dtype=wp.int32),
                       seg_count: wp.array(dtype=wp.int32), sy: wp.array(dtype=wp.float64), n_seg: int, d: int,
                       k0: int, out: wp.array(dtype=wp.float64)):
    # One block per (axis, collection) segment, its threads striding over the segment's chunks: the
    # first minimum (lowest cost, then lowest sorted row) by two block reductions, written for every
    # segment (no cut: cost inf, threshold and left weight 0), so the output needs no initialisation.
    # (Was: two fills, two rounds of atomic minima and a write kernel: five launches, now one.)
    v, lane = wp.tid()
    step = wp.block_dim()
    c = seg_first[v] + lane
    c1 = seg_first[v] + seg_count[v]
    best = _INF
    best_row = int(NO_ROW)
    best_c = int(-1)
    while c < c1:  # chunks in increasing order hold increasing rows: each thread keeps its first minimum
        cost = ch_cost[c]
        if cost < best:
            best = cost
            best_row = ch_row[c]
            best_c = c
        c = c + step
    low = wp.tile_min(wp.tile(best))
    lowest = low[0]
    cand = int(NO_ROW)
    if best == lowest and best < _INF:
        cand = best_row
    first = wp.tile_min(wp.tile(cand))
    row = first[0]
    a = v // n_seg
    s = v - a * n_seg
    at = s * d + k0 + a
    plane = n_seg * d
    if row != NO_ROW:
        if cand == row:  # the one thread holding the winning chunk (rows are distinct across chunks)
            out[at] = best
            out[plane + at] = sy[row]  # the low side's largest projection (as cut_scan)
            out[2 * plane + at] = ch_lw[best_c]
    elif lane == 0:
        out[at] = _INF
        out[plane + at] = wp.float64(0.0)
        out[2 * plane + at] = wp.float64(0.0)


@wp.kernel
def _chunk_table_kernel(seg_first: wp.array(dtype=wp.int32), seg_count: wp.array(dtype=wp.int32),
                        vstart: wp.array(dtype=wp.int32), lens: wp.array(dtype=wp.int32), n_vseg: int, chunk: int,
                        out: wp.array2d(dtype=wp.int32)):
    # chunk c's segment: the last one whose first chunk is <= c (empty segments share their first
    # chunk with the next segment, and the last of such a run is the one that holds chunks)
    c = wp.tid()
    lo = int(0)
    hi = n_vseg
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if seg_first[mid] <= c:
            lo = mid
        else:
            hi = mid
    f = seg_first[lo]
    start = vstart[lo] + (c - f) * chunk
    vend = vstart[lo] + lens[lo]
    out[0, c] = start
    out[1, c] = wp.min(start + chunk, vend)
    out[2, c] = f
    out[3, c] = f + seg_count[lo] - 1
    out[4, c] = vend


@wp.kernel
def _flags_out_kernel(flags: wp.array(dtype=wp.int32), at: int, out: wp.array(dtype=wp.float64)):
    # the error flags travel in the result's one download (a second download is a second round trip)
    out[at] = wp.float64(flags[0])


@wp.kernel
def _project_kernel(X: wp.array2d(dtype=wp.float64), means: wp.array2d(dtype=wp.float64),
                    V: wp.array3d(dtype=wp.float64), offsets: wp.array(dtype=wp.int32), n_seg: int, D: int,
                    Y: wp.array2d(dtype=wp.float64)):
    i, k = wp.tid()
    lo = int(0)
    hi = n_seg
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if offsets[mid] <= i:
            lo = mid
        else:
            hi = mid
    acc = wp.float64(0.0)
    for j in range(D):
        acc = acc + (X[i, j] - means[lo, j]) * V[lo, j, k]
    Y[i, k] = acc


@wp.kernel
def _project_scatter_kernel(Sfull: wp.array3d(dtype=wp.float64), V: wp.array3d(dtype=wp.float64),
                            offsets: wp.array(dtype=wp.int32), n_seg: int, D: int,
                            S: wp.array2d(dtype=wp.float64)):
    i, k = wp.tid()
    lo = int(0)
    hi = n_seg
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if offsets[mid] <= i:
            lo = mid
        else:
            hi = mid
    acc = wp.float64(0.0)
    for j in range(D):
        row = wp.float64(0.0)
        for m in range(D):
            row = row + Sfull[i, j, m] * V[lo, m, k]
        acc = acc + V[lo, j, k] * row
    S[i, k] = acc


@wp.kernel
def _project_rows_kernel(X: wp.array2d(dtype=wp.float64), rows: wp.array(dtype=wp.int32),
                         means: wp.array2d(dtype=wp.float64), V: wp.array3d(dtype=wp.float64),
                         offsets: wp.array(dtype=wp.int32), n_seg: int, D: int,
                         w: wp.array(dtype=wp.float64), Y: wp.array2d(dtype=wp.float64),
                         w_out: wp.array(dtype=wp.float64)):
    # row i of the level is point rows[i] of X, in collection lo: its projection on the collection's
    # axes about the collection's mean (and its weight, gathered once, by the thread of axis 0)
    i, k = wp.tid()
    lo = int(0)
    hi = n_seg
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if offsets[mid] <= i:
            lo = mid
        else:
            hi = mid
    p = rows[i]
    acc = wp.float64(0.0)
    for j in range(D):
        acc = acc + (X[p, j] - means[lo, j]) * V[lo, j, k]
    Y[i, k] = acc
    if k == 0:
        w_out[i] = w[p]


@wp.kernel
def _project_rows_scatter_kernel(S3: wp.array3d(dtype=wp.float64), S2: wp.array2d(dtype=wp.float64), full: int,
                                 rows: wp.array(dtype=wp.int32), V: wp.array3d(dtype=wp.float64),
                                 offsets: wp.array(dtype=wp.int32), n_seg: int, D: int,
                                 out: wp.array2d(dtype=wp.float64)):
    # diag(V^T S_p V)_k: the point's own scatter (a full matrix or its diagonal) along axis k
    i, k = wp.tid()
    lo = int(0)
    hi = n_seg
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if offsets[mid] <= i:
            lo = mid
        else:
            hi = mid
    p = rows[i]
    acc = wp.float64(0.0)
    if full != 0:
        for j in range(D):
            row = wp.float64(0.0)
            for m in range(D):
                row = row + S3[p, j, m] * V[lo, m, k]
            acc = acc + V[lo, j, k] * row
    else:
        for j in range(D):
            v = V[lo, j, k]
            acc = acc + S2[p, j] * v * v
    out[i, k] = acc


@wp.kernel
def _split_mask_kernel(Y: wp.array2d(dtype=wp.float64), offsets: wp.array(dtype=wp.int32), n_seg: int,
                       axis: wp.array(dtype=wp.int32), threshold: wp.array(dtype=wp.float64),
                       mask: wp.array(dtype=wp.uint8)):
    # 1 where the row lies on the low side of its collection's cut (y <= t, as CHOP splits), else 0;
    # collections with axis < 0 are not cut (all 0)
    i = wp.tid()
    lo = int(0)
    hi = n_seg
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if offsets[mid] <= i:
            lo = mid
        else:
            hi = mid
    a = axis[lo]
    m = wp.uint8(0)
    if a >= 0:
        if Y[i, a] <= threshold[lo]:
            m = wp.uint8(1)
    mask[i] = m


@wp.kernel
def _partition_kernel(low: wp.array(dtype=wp.int32), incl: wp.array(dtype=wp.int32), rows: wp.array(dtype=wp.int32),
                      offsets: wp.array(dtype=wp.int32), n_seg: int, m: int, out: wp.array(dtype=wp.int32)):
    # stable partition of each collection's rows: the low side first, then the high side; out[m + s]
    # is collection s's low count (one download brings both)
    r = wp.tid()
    lo = int(0)
    hi = n_seg
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if offsets[mid] <= r:
            lo = mid
        else:
            hi = mid
    start = offsets[lo]
    end = offsets[lo + 1]
    before = int(0)
    if start > 0:
        before = incl[start - 1]
    n_low = incl[end - 1] - before
    low_before = incl[r] - low[r] - before  # low rows of the collection ahead of r
    if low[r] != 0:
        out[start + low_before] = rows[r]
    else:
        out[start + n_low + (r - start - low_before)] = rows[r]
    if r == start:
        out[m + lo] = n_low


@wp.kernel
def _as_int_kernel(mask: wp.array(dtype=wp.uint8), out: wp.array(dtype=wp.int32)):
    r = wp.tid()
    out[r] = wp.int32(mask[r])


@wp.kernel
def _child_sums_kernel(X: wp.array2d(dtype=wp.float64), w: wp.array(dtype=wp.float64), rows: wp.array(dtype=wp.int32),
                       ch: wp.array2d(dtype=wp.int32), D: int, part: wp.array2d(dtype=wp.float64)):
    # chunk c's weight (column D) and weighted coordinate sums (columns 0 ... D-1); ch[0/1, c] its rows
    c, j = wp.tid()
    acc = wp.float64(0.0)
    for r in range(ch[0, c], ch[1, c]):
        p = rows[r]
        if j == D:
            acc += w[p]
        else:
            acc += w[p] * X[p, j]
    part[c, j] = acc


@wp.kernel
def _child_moments_kernel(X: wp.array2d(dtype=wp.float64), w: wp.array(dtype=wp.float64),
                          S3: wp.array3d(dtype=wp.float64), S2: wp.array2d(dtype=wp.float64), s_mode: int,
                          rows: wp.array(dtype=wp.int32), ch: wp.array2d(dtype=wp.int32),
                          mean: wp.array2d(dtype=wp.float64), pairs: wp.array2d(dtype=wp.int32),
                          part: wp.array2d(dtype=wp.float64)):
    # chunk c's centred second moment for the pair q = (a, b), a <= b, about its child's mean, plus
    # the points' own scatter (as weighted_stats: sum w (x - mean)(x - mean)^T + sum S)
    c, q = wp.tid()
    a = pairs[0, q]
    b = pairs[1, q]
    child = ch[2, c]
    ma = mean[child, a]
    mb = mean[child, b]
    acc = wp.float64(0.0)
    for r in range(ch[0, c], ch[1, c]):
        p = rows[r]
        acc += w[p] * (X[p, a] - ma) * (X[p, b] - mb)
        if s_mode == 2:
            acc += S3[p, a, b]
        elif s_mode == 1 and a == b:
            acc += S2[p, a]
    part[c, q] = acc


@wp.kernel
def _reduce_chunks_kernel(part: wp.array2d(dtype=wp.float64), first: wp.array(dtype=wp.int32),
                          count: wp.array(dtype=wp.int32), out: wp.array2d(dtype=wp.float64)):
    # per (child, column): its chunks' partial sums in chunk order (deterministic)
    g, j = wp.tid()
    acc = wp.float64(0.0)
    c0 = first[g]
    for c in range(c0, c0 + count[g]):
        acc += part[c, j]
    out[g, j] = acc


@wp.kernel
def _child_means_kernel(sums: wp.array2d(dtype=wp.float64), D: int, mean: wp.array2d(dtype=wp.float64)):
    g, j = wp.tid()
    W = sums[g, D]
    m = wp.float64(0.0)
    if W > wp.float64(0.0):
        m = sums[g, j] / W
    mean[g, j] = m


# ----------------------------------------------------------------------------------------------
# host side


def _as_device_array(a, shape, name, device, dtype=None):
    """A float64 (or ``dtype``) warp array on ``device``: warp arrays pass through, numpy is copied."""
    dtype = dtype or wp.float64
    if isinstance(a, wp.array):
        if a.dtype != dtype:
            raise ValueError(f"{name} must have dtype {dtype.__name__}, got {a.dtype.__name__}")
        if tuple(a.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(a.shape)}")
        if a.device != device:
            raise ValueError(f"{name} is on {a.device}, the scan runs on {device}")
        if not a.is_contiguous:
            raise ValueError(f"{name} must be contiguous")
        return a
    npdt = np.float64 if dtype == wp.float64 else np.int32
    try:
        arr = np.ascontiguousarray(np.asarray(a, dtype=npdt))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from exc
    if arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {arr.shape}")
    return wp.array(arr, dtype=dtype, device=device)


def _shape_of(a, name):
    if isinstance(a, wp.array):
        return tuple(a.shape)
    try:
        return np.shape(a)
    except Exception as exc:  # ragged input
        raise ValueError(f"{name} is not an array: {exc}") from exc


def _check_offsets(offsets, n):
    try:
        off = np.asarray(offsets.numpy() if isinstance(offsets, wp.array) else offsets)
    except Exception as exc:
        raise ValueError(f"offsets is not an array: {exc}") from exc
    if off.ndim != 1 or off.size < 1:
        raise ValueError("offsets must be a 1-D array of n_collections + 1 row indices")
    if not np.issubdtype(off.dtype, np.integer):
        if not np.all(np.isfinite(off)) or np.any(off != np.round(off)):
            raise ValueError("offsets must be integers")
    off = off.astype(np.int64)
    if off[0] != 0 or off[-1] != n:
        raise ValueError(f"offsets must start at 0 and end at n = {n}, got {off[0]} .. {off[-1]}")
    if np.any(np.diff(off) < 0):
        raise ValueError("offsets must be non-decreasing")
    return off


def _check_scalar(x, name, positive=False):
    try:
        v = float(x)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {x!r}") from exc
    if not math.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{name} must be finite{' and > 0' if positive else ''}, got {x!r}")
    return v


def _segment_table(off, n, n_axes, chunk):
    """Per (axis, collection) segment of the sorted rows: its first chunk, its number of chunks of at
    most ``chunk`` rows (chunks never straddle a segment), its first row and its length; and the
    number of chunks. ``_chunk_table_kernel`` turns it into the chunk table on the device."""
    lens = np.tile(np.diff(off), n_axes)
    n_seg = len(off) - 1
    vstart = np.repeat(np.arange(n_axes, dtype=np.int64) * n, n_seg) + np.tile(off[:-1], n_axes)
    counts = -(-lens // chunk)
    first = np.concatenate(([0], np.cumsum(counts)[:-1]))
    tab = {"seg_first": first, "seg_count": counts, "vstart": vstart, "lens": lens}
    return int(counts.sum()), {k: v.astype(np.int32) for k, v in tab.items()}


def _pick_sizes(m, n_groups, is_cuda):
    """Rows per chunk and chunks per scan block: enough threads to fill an H100, few serial steps."""
    if is_cuda:
        target = max(m * n_groups // CUDA_THREADS, 1)
        chunk = int(min(1024, max(8, 1 << (target.bit_length() - 1))))
    else:
        chunk = CPU_CHUNK
    return chunk


def warp_cut_scan(Y, weights, offsets, n_total: float, min_weight: float, scatter_diag=None,
                  device: str = "auto") -> CutScanResult:
    """Best cut per (collection, axis) of projected points, on warp's CPU or CUDA device.

    Same arguments and result as :func:`classmap.core.cutscan.cut_scan` (see its
    docstring), plus ``device``. ``Y`` (n, d), ``weights`` (n,) and
    ``scatter_diag`` (n, d) may be numpy arrays or float64 warp arrays already
    on the device. Returns numpy arrays of shape (n_collections, d).
    """
    dev = warp_device(device)
    shp = _shape_of(Y, "Y")
    if len(shp) != 2:
        raise ValueError(f"Y must be 2-D (n points, d axes), got shape {shp}")
    n, d = int(shp[0]), int(shp[1])
    Yd = _as_device_array(Y, (n, d), "Y", dev)
    wd = _as_device_array(weights, (n,), "weights", dev)
    Sd = None if scatter_diag is None else _as_device_array(scatter_diag, (n, d), "scatter_diag", dev)
    return _scan(Yd, wd, Sd, offsets, n_total, min_weight, dev)


def warp_project_and_scan(X, weights, offsets, means, eigvecs, n_total: float, min_weight: float,
                          scatter=None, device: str = "auto", return_projection: bool = False):
    """Project every collection's points on its own eigenvectors on the device, then scan.

    ``X`` (n, D) points in resolution units, contiguous per collection
    (``offsets``); ``means`` (n_collections, D); ``eigvecs`` (n_collections, D, K)
    with eigenvectors in columns (K ≤ D axes are scanned). ``scatter`` is either
    (n, K), each point's scatter already along the axes, or (n, D, D), each
    point's own scatter matrix, projected here. With ``return_projection`` the
    projected points (a numpy (n, K) array) come back too, to split by the cut.
    """
    dev = warp_device(device)
    shp = _shape_of(X, "X")
    if len(shp) != 2:
        raise ValueError(f"X must be 2-D (n points, D dimensions), got shape {shp}")
    n, D = int(shp[0]), int(shp[1])
    off = _check_offsets(offsets, n)
    n_seg = len(off) - 1
    vshp = _shape_of(eigvecs, "eigvecs")
    if len(vshp) != 3 or vshp[0] != n_seg or vshp[1] != D or not 0 <= vshp[2] <= D:
        raise ValueError(f"eigvecs must have shape ({n_seg}, {D}, K ≤ {D}), got {vshp}")
    K = int(vshp[2])
    Xd = _as_device_array(X, (n, D), "X", dev)
    Md = _as_device_array(means, (n_seg, D), "means", dev)
    Vd = _as_device_array(eigvecs, (n_seg, D, K), "eigvecs", dev)
    wd = _as_device_array(weights, (n,), "weights", dev)
    for name, arr in (("means", Md), ("eigvecs", Vd)):  # small: checked here; X is checked through Y
        if arr.size and not np.all(np.isfinite(arr.numpy())):
            raise ValueError(f"{name} contains NaN or infinity")
    Yd = wp.empty((n, K), dtype=wp.float64, device=dev)
    off32 = wp.array(off.astype(np.int32), dtype=wp.int32, device=dev)
    if n and K:
        wp.launch(_project_kernel, dim=(n, K), inputs=[Xd, Md, Vd, off32, n_seg, D, Yd], device=dev)
    Sd = None
    if scatter is not None:
        sshp = _shape_of(scatter, "scatter")
        if len(sshp) == 2:
            Sd = _as_device_array(scatter, (n, K), "scatter", dev)
        elif len(sshp) == 3:
            Sf = _as_device_array(scatter, (n, D, D), "scatter", dev)
            Sd = wp.empty((n, K), dtype=wp.float64, device=dev)
            if n and K:
                wp.launch(_project_scatter_kernel, dim=(n, K), inputs=[Sf, Vd, off32, n_seg, D, Sd], device=dev)
        else:
            raise ValueError(f"scatter must be (n, K) or (n, D, D), got shape {sshp}")
    result = _scan(Yd, wd, Sd, off, n_total, min_weight, dev)
    if return_projection:
        return result, Yd.numpy()
    return result


class DeviceLevel:
    """One CHOP level projected on the device: the scan's result and, kept on the device, the
    projections it was computed from (so the split uses the very values the cuts were chosen on)."""

    def __init__(self, result, Y, offsets, device, points=None):
        self.result, self.Y, self._off, self._dev = result, Y, offsets, device
        self._points = points  # (X, w, scatter or None, rows) on the device, for split()

    def low_side(self, axis, threshold) -> np.ndarray:
        """Boolean (m,): the level's rows on the low side (y <= t) of their collection's cut along
        ``axis[s]`` (an eigen-axis index, or -1 for a collection that is not cut) at ``threshold[s]``."""
        return self._mask(axis, threshold).numpy().astype(bool)

    def _mask(self, axis, threshold):
        n_seg = len(self._off) - 1
        axis = np.asarray(axis)
        threshold = np.asarray(threshold, dtype=np.float64)
        if axis.shape != (n_seg,) or threshold.shape != (n_seg,):
            raise ValueError(f"axis and threshold need one entry per collection ({n_seg}), "
                             f"got {axis.shape} and {threshold.shape}")
        K = int(self.Y.shape[1])
        if not np.issubdtype(axis.dtype, np.integer) or np.any((axis < -1) | (axis >= K)):
            raise ValueError(f"axis entries must be integers in -1 ... {K - 1}")
        if np.any(np.isnan(threshold[axis >= 0])):
            raise ValueError("threshold is NaN for a collection that is cut")
        m = int(self.Y.shape[0])
        mask = wp.empty(m, dtype=wp.uint8, device=self._dev)
        if m:
            wp.launch(_split_mask_kernel, dim=m,
                      inputs=[self.Y, wp.array(self._off.astype(np.int32), dtype=wp.int32, device=self._dev), n_seg,
                              wp.array(axis.astype(np.int32), dtype=wp.int32, device=self._dev),
                              wp.array(threshold, dtype=wp.float64, device=self._dev), mask], device=self._dev)
        return mask

    def split(self, axis, threshold):
        """Cut every collection (``axis[s]`` < 0: not cut, all its rows on the high side) and compute the
        children's statistics on the device. Returns ``(rows, n_low, weight, mean, cov)``: ``rows`` (m,) int32,
        the level's point indices with each collection's low side first, then its high side (stable);
        ``n_low`` (n_seg,); per child, low then high of each collection (2 n_seg of them), its weight,
        mean (D,) and covariance (D, D) with the points' own scatter, as ``pcd.weighted_stats`` gives
        them (to summation order; an empty child has weight 0, mean and covariance 0). The points are
        never gathered on the host: m int32 and O(n_seg D^2) numbers come down."""
        if self._points is None:
            raise ValueError("this level holds no points to split (made by warp_level_scan only)")
        X, w, S, rows_d = self._points
        dev = self._dev
        n_seg = len(self._off) - 1
        m = int(self.Y.shape[0])
        mask = self._mask(axis, threshold)
        low_d = wp.empty(m, dtype=wp.int32, device=dev)
        if m:
            wp.launch(_as_int_kernel, dim=m, inputs=[mask, low_d], device=dev)
        incl = wp.empty(max(m, 1), dtype=wp.int32, device=dev)
        packed = wp.empty(m + n_seg, dtype=wp.int32, device=dev)
        off32 = wp.array(self._off.astype(np.int32), dtype=wp.int32, device=dev)
        if m:
            wp.utils.array_scan(low_d, incl, inclusive=True)
            wp.launch(_partition_kernel, dim=m, inputs=[low_d, incl, rows_d, off32, n_seg, m, packed], device=dev)
        host = packed.numpy()
        new_rows, n_low = host[:m], host[m:].astype(np.int64)
        n_low[np.diff(self._off) == 0] = 0  # empty collections: nothing was written for them
        sizes = np.stack([n_low, np.diff(self._off) - n_low], axis=1).ravel()  # children, low then high
        # the children's rows are already on the device (packed's first m entries): not uploaded again
        weight, mean, cov = segment_stats(X, w, S, packed[:m] if m else new_rows, sizes, dev)
        # int32 as they came down: CHOP's nodes keep slices of it, and the next level's rows go up as int32
        # without a conversion (1M rows: an 8 MB copy each way per level fewer)
        return new_rows, n_low, weight, mean, cov

    def projection(self) -> np.ndarray:
        """The projected rows (m, K) as a numpy array (a download of m x K float64: for tests)."""
        return self.Y.numpy()


def segment_stats(X, w, S, rows, sizes, dev):
    """Weight, mean (D,) and covariance (D, D) with the points' own scatter of consecutive segments
    of ``rows`` (host int32/int64 indices into the device points ``X`` (n, D), ``w`` (n,), ``S``
    (n, D, D), (n, D) or None), segment g being the next ``sizes[g]`` rows: as
    ``pcd.weighted_stats`` gives them, to summation order (chunks of rows summed in order, then the
    chunks in order: deterministic). An empty segment has weight, mean and covariance 0. Only the
    row indices go up (none where ``rows`` is an int32 warp array on ``dev`` already) and
    O(segments D^2) numbers come down."""
    sizes = np.asarray(sizes, dtype=np.int64)
    n_child = len(sizes)
    D = int(X.shape[1])
    on_device = isinstance(rows, wp.array)
    if on_device and (rows.dtype != wp.int32 or rows.ndim != 1):
        raise ValueError(f"device rows must be a 1-D int32 warp array, got {rows.dtype} with {rows.ndim} dims")
    new_rows = rows if on_device else np.asarray(rows, dtype=np.int32)
    cstart = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.int64)
    chunk = 1024 if dev.is_cuda else 4096
    counts = -(-sizes // chunk)
    first = np.concatenate(([0], np.cumsum(counts)[:-1]))
    n_chunks = int(counts.sum())
    child_of = np.repeat(np.arange(n_child), counts)
    start = cstart[child_of] + (np.arange(n_chunks) - first[child_of]) * chunk
    end = np.minimum(start + chunk, cstart[child_of] + sizes[child_of])
    weight, mean, cov = np.zeros(n_child), np.zeros((n_child, D)), np.zeros((n_child, D, D))
    if n_chunks and D:
        ch = wp.array(np.stack([start, end, child_of]).astype(np.int32), dtype=wp.int32, device=dev)
        red = wp.array(np.stack([first, counts]).astype(np.int32), dtype=wp.int32, device=dev)
        rows_new = new_rows if on_device else wp.array(new_rows, dtype=wp.int32, device=dev)
        part = wp.empty((n_chunks, D + 1), dtype=wp.float64, device=dev)
        wp.launch(_child_sums_kernel, dim=(n_chunks, D + 1), inputs=[X, w, rows_new, ch, D, part], device=dev)
        sums = wp.empty((n_child, D + 1), dtype=wp.float64, device=dev)
        wp.launch(_reduce_chunks_kernel, dim=(n_child, D + 1), inputs=[part, red[0], red[1], sums], device=dev)
        means = wp.empty((n_child, D), dtype=wp.float64, device=dev)
        wp.launch(_child_means_kernel, dim=(n_child, D), inputs=[sums, D, means], device=dev)
        a, b = np.triu_indices(D)
        pairs = wp.array(np.stack([a, b]).astype(np.int32), dtype=wp.int32, device=dev)
        n_pairs = len(a)
        part2 = wp.empty((n_chunks, n_pairs), dtype=wp.float64, device=dev)
        s_mode = 0 if S is None else (2 if S.ndim == 3 else 1)
        S3 = S if s_mode == 2 else wp.zeros((1, 1, 1), dtype=wp.float64, device=dev)
        S2 = S if s_mode == 1 else wp.zeros((1, 1), dtype=wp.float64, device=dev)
        wp.launch(_child_moments_kernel, dim=(n_chunks, n_pairs),
                  inputs=[X, w, S3, S2, s_mode, rows_new, ch, means, pairs, part2], device=dev)
        moments = wp.empty((n_child, n_pairs), dtype=wp.float64, device=dev)
        wp.launch(_reduce_chunks_kernel, dim=(n_child, n_pairs), inputs=[part2, red[0], red[1], moments],
                  device=dev)
        s1, mo = sums.numpy(), moments.numpy()
        weight = s1[:, D]
        mean = np.divide(s1[:, :D], weight[:, None], out=np.zeros((n_child, D)), where=weight[:, None] > 0)
        M = np.zeros((n_child, D, D))
        M[:, a, b] = mo
        M[:, b, a] = mo
        cov = np.divide(M, weight[:, None, None], out=np.zeros_like(M), where=weight[:, None, None] > 0)
    return weight, mean, cov


def warp_level_scan(X, rows, offsets, means, eigvecs, weights, n_total: float, min_weight: float,
                    scatter=None, device: str = "auto") -> DeviceLevel:
    """A CHOP level without gathering its points on the host: project, scan, and keep the projections.

    ``X`` (N, D) all points, ``weights`` (N,) and ``scatter`` (None, (N, D) diagonals or
    (N, D, D) matrices: each point's own scatter) are best warp arrays already on the device
    (uploaded once per fit); numpy arrays are copied. ``rows`` (m,) the level's points,
    collection after collection (``offsets``, n_seg + 1 entries into ``rows``); ``means``
    (n_seg, D); ``eigvecs`` (n_seg, D, K), eigenvectors in columns. Per level the host sends
    m row indices and the collections' means and axes, and gets back the scan's result
    (n_seg x K) and, from :meth:`DeviceLevel.low_side`, one byte per row: instead of
    gathering, projecting and uploading m x K float64 and splitting on the host.
    Returns a :class:`DeviceLevel` whose ``result`` is what ``cut_scan`` returns for the
    projected rows.
    """
    dev = warp_device(device)
    shp = _shape_of(X, "X")
    if len(shp) != 2:
        raise ValueError(f"X must be 2-D (N points, D dimensions), got shape {shp}")
    N_all, D = int(shp[0]), int(shp[1])
    try:
        r = np.asarray(rows)
    except Exception as exc:
        raise ValueError(f"rows is not an array: {exc}") from exc
    if r.ndim != 1 or not (np.issubdtype(r.dtype, np.integer) or r.size == 0):
        raise ValueError(f"rows must be a 1-D array of point indices, got {r.dtype} {r.shape}")
    if r.size and (r.min() < 0 or r.max() >= N_all):
        raise ValueError(f"rows must index the {N_all} points of X")
    m = len(r)
    off = _check_offsets(offsets, m)
    n_seg = len(off) - 1
    vshp = _shape_of(eigvecs, "eigvecs")
    if len(vshp) != 3 or vshp[0] != n_seg or vshp[1] != D or not 0 <= vshp[2] <= D:
        raise ValueError(f"eigvecs must have shape ({n_seg}, {D}, K ≤ {D}), got {vshp}")
    K = int(vshp[2])
    Xd = _as_device_array(X, (N_all, D), "X", dev)
    wd = _as_device_array(weights, (N_all,), "weights", dev)
    Md = _as_device_array(means, (n_seg, D), "means", dev)
    Vd = _as_device_array(eigvecs, (n_seg, D, K), "eigvecs", dev)
    for name, arr in (("means", Md), ("eigvecs", Vd)):
        if arr.size and not np.all(np.isfinite(arr.numpy())):
            raise ValueError(f"{name} contains NaN or infinity")
    Yd = wp.empty((m, K), dtype=wp.float64, device=dev)
    wl = wp.empty(m, dtype=wp.float64, device=dev)
    rows_d = wp.array(r if r.dtype == np.int32 else r.astype(np.int32), dtype=wp.int32, device=dev)
    off32 = wp.array(off.astype(np.int32), dtype=wp.int32, device=dev)
    if m and K:
        wp.launch(_project_rows_kernel, dim=(m, K), inputs=[Xd, rows_d, Md, Vd, off32, n_seg, D, wd, Yd, wl],
                  device=dev)
    Sd = None
    if scatter is not None:
        sshp = _shape_of(scatter, "scatter")
        if sshp == (N_all, D, D):
            S3, S2, full = _as_device_array(scatter, sshp, "scatter", dev), wp.zeros((1, 1), dtype=wp.float64,
                                                                                      device=dev), 1
        elif sshp == (N_all, D):
            S3, S2, full = wp.zeros((1, 1, 1), dtype=wp.float64, device=dev), _as_device_array(
                scatter, sshp, "scatter", dev), 0
        else:
            raise ValueError(f"scatter must be ({N_all}, {D}) or ({N_all}, {D}, {D}), got shape {sshp}")
        Sd = wp.empty((m, K), dtype=wp.float64, device=dev)
        if m and K:
            wp.launch(_project_rows_scatter_kernel, dim=(m, K), inputs=[S3, S2, full, rows_d, Vd, off32, n_seg, D, Sd],
                      device=dev)
    S_keep = None
    if scatter is not None:
        S_keep = S3 if full else S2
    return DeviceLevel(_scan(Yd, wl, Sd, off, n_total, min_weight, dev), Yd, off, dev,
                       points=(Xd, wd, S_keep, rows_d))


_SCRATCH: dict = {}  # (device, name) -> flat warp array, kept between scans (see SCRATCH_BYTES)
_SCRATCH_LOCK = threading.Lock()  # one scan at a time uses the kept buffers; a concurrent one allocates


def release_scratch():
    """Free the device buffers the scans keep between calls (they are allocated again on demand)."""
    with _SCRATCH_LOCK:
        _SCRATCH.clear()


class _Scratch:
    """The scan's working arrays. With ``keep`` (the module lock held) they are views of flat buffers
    kept per (device, name) between scans, grown when a scan needs more, as long as the buffers kept
    on the device stay within ``SCRATCH_BYTES``; else (or without ``keep``) fresh ``wp.empty`` arrays.
    Nothing reads a scratch array before the scan writes it, so stale contents do not matter.

    Why: with CUDA's default mempool release threshold (0: freed memory goes back to the driver at every
    synchronisation) fresh arrays are mapped again for every scan. Measured on an H100 (session 8,
    bench/RESULTS_gpu.md): 1M x 4 3.02 -> 2.23 ms, 4M x 4 9.07 -> 6.41 ms; the old kernels with the
    release threshold raised (``--mempool-hold``) ran as fast, and these with ``SCRATCH_BYTES = 0`` as slow."""

    def __init__(self, dev, keep: bool):
        self.dev, self.keep = dev, keep

    def get(self, name, shape, dtype):
        shape = tuple(int(x) for x in shape)
        count = int(np.prod(shape))
        if not self.keep or count == 0:
            return wp.empty(shape, dtype=dtype, device=self.dev)
        key = (str(self.dev), name)
        buf = _SCRATCH.get(key)
        if buf is None or buf.dtype != dtype or buf.size < count:
            size = -(-count // 4096) * 4096
            held = sum(b.size * wp.types.type_size_in_bytes(b.dtype)
                       for k, b in _SCRATCH.items() if k[0] == key[0] and k != key)
            if held + size * wp.types.type_size_in_bytes(dtype) > SCRATCH_BYTES:
                return wp.empty(shape, dtype=dtype, device=self.dev)
            _SCRATCH.pop(key, None)  # freed (stream-ordered) before the larger one is taken
            buf = wp.empty(size, dtype=dtype, device=self.dev)
            _SCRATCH[key] = buf
        view = buf[:count]
        return view.reshape(shape) if len(shape) > 1 else view


def _float64_view(a, m):
    """The first ``m`` float64 of the bytes of ``a`` (a contiguous 4-byte array of at least 2m entries),
    without a copy: ``a`` keeps the memory alive (a scratch buffer or a local of the scan)."""
    assert a.is_contiguous and a.size * wp.types.type_size_in_bytes(a.dtype) >= 8 * m
    return wp.array(ptr=a.ptr, dtype=wp.float64, shape=(m,), device=a.device, copy=False)


def _scan(Yd, wd, Sd, offsets, n_total, min_weight, dev, keys_mode=None) -> CutScanResult:
    keep = SCRATCH_BYTES > 0 and _SCRATCH_LOCK.acquire(blocking=False)
    try:
        return _scan_impl(Yd, wd, Sd, offsets, n_total, min_weight, dev, keys_mode, _Scratch(dev, keep))
    finally:
        if keep:
            _SCRATCH_LOCK.release()


def _scan_impl(Yd, wd, Sd, offsets, n_total, min_weight, dev, keys_mode, scratch) -> CutScanResult:
    n, d = int(Yd.shape[0]), int(Yd.shape[1])
    off = _check_offsets(offsets, n)
    n_total = _check_scalar(n_total, "n_total", positive=True)
    min_weight = _check_scalar(min_weight, "min_weight")
    keys_mode = KEYS if keys_mode is None else keys_mode
    if keys_mode not in ("f32", "f64"):
        raise ValueError(f"KEYS must be 'f32' or 'f64', got {keys_mode!r}")
    n_seg = len(off) - 1
    cost = np.full((n_seg, d), np.inf)
    threshold = np.zeros((n_seg, d))
    left_weight = np.zeros((n_seg, d))
    if n == 0 or d == 0 or n_seg == 0:
        return CutScanResult(cost, threshold, left_weight)
    if n >= 2**31 // 2:
        raise ValueError(f"at most {2**30 - 1} points per scan, got {n}")
    is_cuda = dev.is_cuda
    G = group_size(d)
    n_groups = -(-d // G)
    if CUDA_MAX_REGISTERS is not None and CUDA_MAX_REGISTERS not in REGISTER_CAPS:
        raise ValueError(f"CUDA_MAX_REGISTERS must be None or one of {REGISTER_CAPS}, got {CUDA_MAX_REGISTERS!r}")
    chunk_sums_k, cost_k = _moment_kernels(G, Sd is not None, CUDA_MAX_REGISTERS)
    axes_per_batch = max(1, min(d, ROWS_PER_BATCH // n))
    if SINGLE_COLLECTION_AXIS_BATCHES and n_seg == 1:
        axes_per_batch = 1  # each batch is one segment: more, smaller batches (the 16M x d path)
    # cost, threshold, left weight (each n_seg x d) and the error flags: one download. Every entry is
    # written by the segmented argmin of its axis batch.
    sa = scratch.get
    out = sa("out", (3 * n_seg * d + 1,), wp.float64)
    flags = sa("flags", (1,), wp.int32)
    flags.zero_()
    off32 = wp.array(off.astype(np.int32), dtype=wp.int32, device=dev)
    S_arg = Sd if Sd is not None else sa("no_scatter", (1, 1), wp.float64)  # not read without scatter
    ncol = 1 + 2 * d
    m_max = axes_per_batch * n
    multi = n_seg > 1 or axes_per_batch > 1  # more than one (axis, collection) segment per sort
    from_sorted = multi and keys_mode == "f32" and GATHER_FROM_SORTED
    if keys_mode == "f32":
        keys = sa("keys32", (2 * m_max,), wp.float32)
        run_start = sa("run_start", (m_max,), wp.int32)
    else:
        keys = sa("keys64", (2 * m_max,), wp.float64)
    vals = sa("vals", (2 * m_max,), wp.int32)
    segkeys = sa("segkeys", (2 * m_max,), wp.int32) if multi else None
    idx = sa("idx", (m_max,), wp.int32) if multi else None
    sw = sa("sw", (m_max,), wp.float64)
    sy = sa("sy", (m_max,), wp.float64)
    partial = sa("partial", (m_max, n_groups + 1) if n_groups > 1 else (1, 1), wp.float64)
    tables = {}
    clock = _StageClock(dev, STAGE_TIMES)
    for k0 in range(0, d, axes_per_batch):
        A = min(axes_per_batch, d - k0)
        m = A * n
        if A not in tables:
            chunk = _pick_sizes(m, n_groups, is_cuda)
            n_chunks, seg_tab = _segment_table(off, n, A, chunk)
            B = max(8, int(math.isqrt(max(n_chunks, 1))))
            n_blocks = -(-n_chunks // B)
            # The segment table goes up (one upload of 4 x A·n_seg numbers) and the chunk table is built
            # from it on the device: host work and transfer per segment, not per chunk (a 1M x 4 scan
            # has 16k-64k chunks; building and uploading their table on the host cost about as much as
            # the whole kernel work of the scan).
            packed = wp.array(np.stack(list(seg_tab.values())), dtype=wp.int32, device=dev)
            dt = {k: packed[i] for i, k in enumerate(seg_tab)}
            slot = len(tables)  # a scan has at most two batch sizes (the last batch may have fewer axes)
            chunks = sa(f"chunks{slot}", (5, n_chunks), wp.int32)
            wp.launch(_chunk_table_kernel, dim=n_chunks,
                      inputs=[dt["seg_first"], dt["seg_count"], dt["vstart"], dt["lens"], A * n_seg, chunk, chunks],
                      device=dev)
            dt.update({k: chunks[i] for i, k in enumerate(("start", "end", "first", "last", "vend"))})
            sc = {"sums": sa(f"sums{slot}", (n_chunks, ncol), wp.float64),
                  "excl": sa(f"excl{slot}", (n_chunks, ncol), wp.float64),
                  "btot": sa(f"btot{slot}", (n_blocks, ncol), wp.float64),
                  "bx": sa(f"bx{slot}", (n_blocks, ncol), wp.float64),
                  "ch_cost": sa(f"ch_cost{slot}", (n_chunks,), wp.float64),
                  "ch_row": sa(f"ch_row{slot}", (n_chunks,), wp.int32),
                  "ch_lw": sa(f"ch_lw{slot}", (n_chunks,), wp.float64)}
            tables[A] = (n_chunks, B, n_blocks, dt, sc)
        n_chunks, B, n_blocks, dt, sc = tables[A]
        n_vseg = A * n_seg
        # 1. sort by (segment, projection): projection first, then a stable sort by segment id
        if keys_mode == "f32":
            wp.launch(_keys32_kernel, dim=m, inputs=[Yd, k0, n, keys, vals], device=dev)
            clock.mark("keys")
            wp.utils.radix_sort_pairs(keys, vals, m)
            clock.mark("sort")
            # float64 projections (and, for one segment, weights) in float32 order; runs of equal
            # float32 keys reordered by the float64 value
            with_w = int(n_vseg == 1 or from_sorted)
            wp.launch(_pregather_kernel, dim=m,
                      inputs=[vals, n, Yd, k0, wd, with_w, sy, sw, run_start, flags], device=dev)
            wp.launch(_tie_mark_kernel, dim=m, inputs=[keys, sy, m, MAX_TIE_RUN, run_start, flags], device=dev)
            wp.launch(_tie_fix_kernel, dim=m,
                      inputs=[keys, sy, sw, with_w, vals, m, run_start, MAX_TIE_RUN, flags], device=dev)
            clock.mark("ties")
        else:
            wp.launch(_keys_kernel, dim=m, inputs=[Yd, k0, n, keys, vals], device=dev)
            clock.mark("keys")
            wp.utils.radix_sort_pairs(keys, vals, m)
            clock.mark("sort")
        sw_b = sw
        if n_vseg > 1 and from_sorted:
            # run_start is free after the tie fix: it keeps the sorted row ids while the sort moves positions
            wp.launch(_segkey_pos_kernel, dim=m, inputs=[vals, off32, n_seg, n, segkeys, run_start], device=dev)
            wp.utils.radix_sort_pairs(segkeys, vals, m, 0, int(n_vseg - 1).bit_length())
            clock.mark("segment sort")
            # 2. dense sorted weights and projections, into the bytes of the float32 keys and the segment
            # keys, which nothing reads any more
            sy_b, sw_b = _float64_view(keys, m), _float64_view(segkeys, m)
            wp.launch(_gather_sorted_kernel, dim=m, inputs=[vals, run_start, n, sy, sw, idx, sy_b, sw_b], device=dev)
            clock.mark("gather")
            idx_b = idx
        elif n_vseg > 1:
            wp.launch(_segkey_kernel, dim=m, inputs=[vals, off32, n_seg, n, segkeys], device=dev)
            wp.utils.radix_sort_pairs(segkeys, vals, m, 0, int(n_vseg - 1).bit_length())
            clock.mark("segment sort")
            # 2. dense sorted weights and projections
            wp.launch(_gather_kernel, dim=m, inputs=[vals, n, Yd, k0, wd, idx, sw, sy, 1, flags], device=dev)
            clock.mark("gather")
            idx_b, sy_b = idx, sy
        elif keys_mode == "f32":
            idx_b, sy_b = vals, sy  # one axis, one collection: the sorted values are the row indices
        else:
            # one segment: the sorted keys are the sorted projections (-0.0 read as +0.0, equal for every use)
            wp.launch(_gather_kernel, dim=m, inputs=[vals, n, Yd, k0, wd, vals, sw, sy, 0, flags], device=dev)
            clock.mark("gather")
            idx_b, sy_b = vals, keys
        # (m = A * n > 0 rows: every batch has chunks, and its segmented argmin writes every output entry)
        # 3-4. chunk moments and their prefix
        wp.launch(chunk_sums_k, dim=(n_chunks, n_groups),
                  inputs=[Yd, S_arg, idx_b, sw_b, dt["start"], dt["end"], d, n_groups, sc["sums"], flags], device=dev)
        clock.mark("chunk sums")
        wp.launch(_block_scan_kernel, dim=(n_blocks, ncol), inputs=[sc["sums"], n_chunks, B, sc["excl"], sc["btot"]],
                  device=dev)
        wp.launch(_block_carry_kernel, dim=ncol, inputs=[sc["btot"], n_blocks, sc["bx"]], device=dev)
        clock.mark("chunk prefix")
        # 5. DL at every cut, first minimum per chunk
        common = [dt["start"], dt["end"], dt["first"], dt["last"], dt["vend"], sc["sums"], sc["excl"], sc["bx"],
                  B, d, n_groups, wp.float64(n_total), wp.float64(min_weight), partial,
                  sc["ch_cost"], sc["ch_row"], sc["ch_lw"]]
        wp.launch(cost_k, dim=(n_chunks, n_groups), inputs=[Yd, S_arg, idx_b, sw_b, sy_b] + common + [flags],
                  device=dev)
        if n_groups > 1:
            wp.launch_tiled(_combine_kernel, dim=[n_chunks], inputs=[sy_b] + common, block_dim=COMBINE_BLOCK,
                            device=dev)
        clock.mark("cost")
        # 6. segmented argmin (first minimum), then the outputs
        wp.launch_tiled(_seg_argmin_kernel, dim=[n_vseg],
                        inputs=[sc["ch_cost"], sc["ch_row"], sc["ch_lw"], dt["seg_first"], dt["seg_count"], sy_b,
                                n_seg, d, k0, out], block_dim=COMBINE_BLOCK, device=dev)
        clock.mark("argmin")
    wp.launch(_flags_out_kernel, dim=1, inputs=[flags, 3 * n_seg * d, out], device=dev)
    res = out.numpy()
    bad = int(res[-1])
    if bad & (BAD_Y | BAD_W | BAD_S | BAD_M):
        what = [name for bit, name in ((BAD_Y, "Y, the projected points (NaN, infinity or |y| > 1e150)"),
                                       (BAD_W, "weights (negative, NaN or infinity)"),
                                       (BAD_S, "scatter_diag (NaN, infinity or |s| > 1e150)"),
                                       (BAD_M, "weights and Y together (the sums of w·y² overflow float64)"))
                if bad & bit]
        raise ValueError("invalid values in " + " and ".join(what))
    if bad & TIE_LONG:
        # long runs of projections equal in float32 but not in float64 (huge or tightly clustered values):
        # the float32 order cannot be repaired in one thread per run, so sort by the float64 key instead
        global F64_RESCANS
        F64_RESCANS += 1
        return _scan(Yd, wd, Sd, off, n_total, min_weight, dev, keys_mode="f64")
    res = res[:-1].reshape(3, n_seg, d)
    return CutScanResult(res[0].copy(), res[1].copy(), res[2].copy())


class _StageClock:
    """Seconds per pipeline stage, summed over axis batches, when a dict is given; else free."""

    def __init__(self, dev, sink):
        self.dev, self.sink = dev, sink
        if sink is not None:
            import time  # noqa: PLC0415

            self._now = time.perf_counter
            wp.synchronize_device(dev)
            self.t = self._now()

    def mark(self, stage):
        if self.sink is None:
            return
        wp.synchronize_device(self.dev)
        t = self._now()
        self.sink[stage] = self.sink.get(stage, 0.0) + t - self.t
        self.t = t


def batched_eigh(covs):
    """Eigen-decomposition of many small symmetric matrices at once (host, numpy's batched LAPACK).

    ``covs`` (m, D, D) → eigenvalues (m, D) in decreasing order and eigenvectors
    (m, D, D) in matching columns, the order CHOP scans them in. On the H100
    host (16 cores, bench/RESULTS_gpu.md): 30 ms for 1,000 16×16 matrices,
    0.56 s for 1,000 64×64 ones; a device kernel (batched Jacobi) is not written.
    """
    c = np.asarray(covs, dtype=np.float64)
    if c.ndim != 3 or c.shape[1] != c.shape[2]:
        raise ValueError(f"covs must have shape (m, D, D), got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("covs contains NaN or infinity")
    lam, vec = np.linalg.eigh(c)
    return lam[:, ::-1].copy(), vec[:, :, ::-1].copy()
