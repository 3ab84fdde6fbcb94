"""CHOP's cut scan, level-synchronous: the numpy reference implementation.

All collections of one CHOP level are scanned at once. Rows of ``Y`` are the
points of every collection, contiguous per collection (``offsets``), already
projected onto that collection's own eigenvectors (resolution units, centred on
the collection mean). For every collection and every eigen-axis k the scan
sorts the points by ``Y[:, k]``, prefix-sums the weighted moments
``[w, w·y, w·y² + s]`` (``s``: each stored point's own scatter along the axes)
and evaluates, at every cut between two distinct projection values, the cost

    DL(A) + DL(B),   DL(C) = W_C·[(d/2)·log2(2πe) + ½·Σ_j log2 max(var_j, 1/12)]
                             − W_C·log2(W_C / N) + ½·2d·log2 W_C + ½·log2 N

i.e. each side is coded by a Gaussian diagonal in the parent's eigenbasis (the
fast ranking of pcd.md §4; the chosen cut is then scored exactly by the caller).
Cuts leaving less than ``min_weight`` on either side are not allowed; ties are
never split. The best cut per (collection, axis) is returned.

``classmap.core.warp_cutscan`` implements the same contract as warp kernels and
must agree with this function (same cut, DL to 1e-9 relative).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dl import LOG2_2PIE, VAR_FLOOR


@dataclass
class CutScanResult:
    """Best cut per (collection, axis); arrays of shape (n_collections, d)."""

    cost: np.ndarray  # DL(A) + DL(B) in bits; +inf where no cut is allowed
    threshold: np.ndarray  # the low side's largest projection: a point goes low iff y <= threshold
    left_weight: np.ndarray  # weight on the low side of the cut


def side_cost(W, S1, S2, d: int, n_total: float):
    """Diagonal-Gaussian DL of one side from its prefix moments (vectorised)."""
    with np.errstate(all="ignore"):  # empty sides are masked out by the caller
        Wc = np.maximum(W, 1e-300)[..., None]
        var = S2 / Wc - (S1 / Wc) ** 2
        data = W * (0.5 * d * LOG2_2PIE + 0.5 * np.log2(np.maximum(var, VAR_FLOOR)).sum(axis=-1))
        member = -W * np.log2(np.maximum(W, 1e-300) / n_total)
        model = d * np.log2(np.maximum(W, 1.0)) + 0.5 * np.log2(n_total)
    return data + member + model


def cut_scan(Y: np.ndarray, weights: np.ndarray, offsets: np.ndarray, n_total: float,
             min_weight: float, scatter_diag: np.ndarray | None = None,
             n_axes: int | None = None) -> CutScanResult:
    """Scan every axis of every collection; see the module docstring.

    ``n_axes`` scans only the first axes (the leading eigenvectors); the others
    get cost +inf. Every side's DL still uses all d variances.
    """
    Y = np.asarray(Y, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    n, d = Y.shape
    offsets = np.asarray(offsets, dtype=np.int64)
    n_seg = len(offsets) - 1
    seg = np.repeat(np.arange(n_seg), np.diff(offsets))
    s2 = np.zeros_like(Y) if scatter_diag is None else np.asarray(scatter_diag, dtype=np.float64)
    cost = np.full((n_seg, d), np.inf)
    threshold = np.zeros((n_seg, d))
    left_weight = np.zeros((n_seg, d))
    if n == 0:
        return CutScanResult(cost, threshold, left_weight)
    wy, wy2 = w[:, None] * Y, w[:, None] * Y * Y + s2
    # Segment totals, to form the right side as total minus prefix.
    tot_w = np.add.reduceat(w, offsets[:-1]) if n_seg else np.zeros(0)
    tot_1 = np.add.reduceat(wy, offsets[:-1], axis=0)
    tot_2 = np.add.reduceat(wy2, offsets[:-1], axis=0)
    counts = np.diff(offsets)
    empty = counts == 0
    tot_w[empty], tot_1[empty], tot_2[empty] = 0.0, 0.0, 0.0
    # Sorted rows stay grouped by collection, in collection order, on every axis:
    # each row's collection totals (and the prefix before its collection) line up once.
    row_w, row_1, row_2 = tot_w[seg], tot_1[seg], tot_2[seg]
    before = offsets[:-1] - 1
    has_before = before >= 0
    before = np.maximum(before, 0)
    for k in range(d if n_axes is None else min(int(n_axes), d)):
        order = np.lexsort((Y[:, k], seg))  # by collection, then projection on axis k
        yk = Y[order, k]
        LW = np.cumsum(w[order])
        L1 = np.cumsum(wy[order], axis=0)
        L2 = np.cumsum(wy2[order], axis=0)
        if n_seg > 1:
            # Prefix sums restart at each collection: subtract what came before it.
            bw = np.where(has_before, LW[before], 0.0)
            b1 = np.where(has_before[:, None], L1[before], 0.0)
            b2 = np.where(has_before[:, None], L2[before], 0.0)
            LW -= np.repeat(bw, counts)
            L1 -= np.repeat(b1, counts, axis=0)
            L2 -= np.repeat(b2, counts, axis=0)
        RW, R1, R2 = row_w - LW, row_1 - L1, row_2 - L2
        total = side_cost(LW, L1, L2, d, n_total) + side_cost(RW, R1, R2, d, n_total)
        # A cut after row i is allowed when row i+1 is in the same collection and
        # has a strictly larger projection, and both sides are heavy enough.
        nxt = np.empty(n, dtype=bool)
        nxt[:-1] = (seg[1:] == seg[:-1]) & (yk[1:] > yk[:-1])
        nxt[-1] = False
        ok = nxt & (LW >= min_weight) & (RW >= min_weight)
        total = np.where(ok, total, np.inf)
        # Segmented argmin: the first minimum of each collection.
        nonempty = np.flatnonzero(~empty)
        seg_min = np.full(n_seg, np.inf)
        seg_min[nonempty] = np.minimum.reduceat(total, offsets[:-1][nonempty])
        hit = np.flatnonzero((total == seg_min[seg]) & np.isfinite(total))
        segs, first = np.unique(seg[hit], return_index=True)
        rows = hit[first]
        cost[segs, k] = total[rows]
        # The low side's largest projection, not the midpoint: where two
        # projections differ by rounding only, a midpoint can round onto the
        # larger one and leave a side empty.
        threshold[segs, k] = yk[rows]
        left_weight[segs, k] = LW[rows]
    return CutScanResult(cost, threshold, left_weight)
