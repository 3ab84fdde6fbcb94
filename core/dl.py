"""Description lengths (in bits) of Gaussian pieces, as PCD uses them.

All coordinates here are in *resolution units*: the caller divides each input
dimension by its resolution ε, so every bin is 1 wide. The code of a point is
then independent of ε except through the variance floor 1/12 (the variance of
a value known to ±ε/2), which keeps tiny or degenerate pieces finite.

Two forms of the data code:

* ``gaussian_data_dl``: the closed form that a small ε gives, from sufficient
  statistics only, ``W·[(d/2)·log2(2πe) + ½·log2 det Σ]``; used to search cuts.
* ``exact_point_codes``: the discretised-Gaussian code of each point,
  ``−log2 [Φ((y+½)/σ) − Φ((y−½)/σ)]`` per eigen-axis, evaluated in log space
  (reflected to the lower tail) so it stays finite far into the tails; used to
  report DLs and to accept or reject decompositions.

The rest of a piece's description: membership ``−W·log2(W/N)`` and the model
cost ``½·p·log2 W + ½·log2 N`` (BIC-style, p free parameters of the chosen
covariance family).
"""
from __future__ import annotations

import numpy as np
from scipy.special import log_ndtr

LOG2E = float(np.log2(np.e))
LOG2_2PIE = float(np.log2(2.0 * np.pi * np.e))
LOG2_2PI = float(np.log2(2.0 * np.pi))
VAR_FLOOR = 1.0 / 12.0  # variance of a value known to within ±1/2 bin

FAMILIES = ("full", "diag", "spherical")


def n_params(d: int, family: str) -> int:
    """Free parameters of one piece: mean plus its covariance family."""
    if family == "full":
        return d * (d + 3) // 2  # mean, eigenvalues, rotation
    if family == "diag":  # axes fixed by the parent's eigenbasis
        return 2 * d
    if family == "spherical":
        return d + 1
    raise ValueError(f"unknown covariance family {family!r}; expected one of {FAMILIES}")


def model_dl(weight, n_total: float, d: int, family: str = "full"):
    """Model cost of a piece of total weight ``weight`` among ``n_total``."""
    w = np.maximum(np.asarray(weight, dtype=np.float64), 1.0)
    return 0.5 * n_params(d, family) * np.log2(w) + 0.5 * np.log2(max(n_total, 1.0))


def membership_dl(weight, n_total: float):
    """Bits to say, for each of ``weight`` points, that it belongs to this piece."""
    w = np.asarray(weight, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = -w * np.log2(np.where(w > 0, w / n_total, 1.0))
    return out


def floored(eigenvalues):
    return np.maximum(eigenvalues, VAR_FLOOR)


def gaussian_data_dl(weight, eigenvalues):
    """Small-ε closed-form data code of ``weight`` points with these covariance eigenvalues.

    ``eigenvalues`` has the dimensions in its last axis; leading axes broadcast.
    """
    lam = floored(np.asarray(eigenvalues, dtype=np.float64))
    d = lam.shape[-1]
    return np.asarray(weight, dtype=np.float64) * (0.5 * d * LOG2_2PIE + 0.5 * np.log2(lam).sum(axis=-1))


def variances_along(cov, V):
    """diag(Vᵀ C V): the variance along each column of V."""
    # one matrix product: a three-operand einsum does not use BLAS (it was 37 of a
    # 50 s fit at d = 206, and ~56 us a call at d = 8)
    return ((cov @ V) * V).sum(axis=-2)


def family_eigenvalues(cov: np.ndarray, family: str, parent_basis: np.ndarray | None = None):
    """Variances that a piece of covariance ``cov`` has under a covariance family."""
    d = cov.shape[-1]
    if family == "full":
        return np.linalg.eigvalsh(cov)
    if family == "diag":
        if parent_basis is None:
            return np.diagonal(cov, axis1=-2, axis2=-1).copy()
        return variances_along(cov, parent_basis)
    if family == "spherical":
        tr = np.trace(cov, axis1=-2, axis2=-1)
        return np.repeat((tr / d)[..., None], d, axis=-1)
    raise ValueError(f"unknown covariance family {family!r}; expected one of {FAMILIES}")


def piece_dl(weight: float, cov: np.ndarray, n_total: float, families=FAMILIES,
             parent_basis: np.ndarray | None = None) -> tuple[float, str]:
    """Shortest closed-form DL (data + model + membership) of one piece over the families."""
    d = cov.shape[-1]
    best, best_family = np.inf, "full"
    for family in families:
        lam = family_eigenvalues(cov, family, parent_basis)
        total = float(gaussian_data_dl(weight, lam) + model_dl(weight, n_total, d, family))
        if total < best:
            best, best_family = total, family
    return best + float(membership_dl(weight, n_total)), best_family


def log2_bin_probability(y: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """log2 P(bin of width 1 around y) for a centred normal of std ``sigma``.

    Reflects to the lower tail, where ``log_ndtr`` keeps full precision, so the
    result is finite even 40 standard deviations out.
    """
    a = -np.abs(y)
    hi = log_ndtr((a + 0.5) / sigma)
    lo = log_ndtr((a - 0.5) / sigma)
    # log(exp(hi) - exp(lo)) = hi + log1p(-exp(lo - hi)); lo < hi always.
    return (hi + np.log1p(-np.exp(lo - hi))) * LOG2E


MOMENT_CODE_MIN_VAR = 64.0  # variances (in bins²) above which the exact code follows from moments


def moment_code_bits(weight, second_moments, eigenvalues):
    """Total exact data code (bits) of weighted points, from their moments alone.

    For a centred normal of variance λ ≥ ``MOMENT_CODE_MIN_VAR`` (σ ≥ 8 bins), the
    probability of a unit bin around y is φ(y)·(1 + (y²/λ − 1)/(24λ) + O(λ⁻²))
    (the midpoint rule's error term), so summed over points with Σ w = W and
    Σ w·y² = Q along an axis the code is

        W/2·log2(2πλ) + log2(e)·[Q/(2λ) − (Q/λ − W)/(24λ)]

    up to W·O(λ⁻²) bits: below 1e-6 bit per point and axis at σ = 8. It is what
    ``exact_point_codes(...).sum()`` gives, without touching the points (the
    prune of a deep CHOP tree codes every node, most of them large).
    ``second_moments`` (d,) are the Q along the axes (with the points' own
    scatter), ``eigenvalues`` (d,) the piece's variances along them.
    """
    lam = floored(np.asarray(eigenvalues, dtype=np.float64))
    Q = np.asarray(second_moments, dtype=np.float64)
    W = float(weight)
    per_axis = 0.5 * W * np.log2(2.0 * np.pi * lam) + LOG2E * (Q / (2.0 * lam) - (Q / lam - W) / (24.0 * lam))
    return float(per_axis.sum())


def exact_point_codes(Y: np.ndarray, eigenvalues: np.ndarray, scatter_diag: np.ndarray | None = None,
                      weights: np.ndarray | None = None) -> np.ndarray:
    """Exact discretised-Gaussian code (bits) of each (weighted) point.

    ``Y`` holds the points' offsets from the piece mean in the piece's eigenbasis,
    ``eigenvalues`` the piece's variances along those axes (floored here). A
    weighted point that stands for several raw points also carries its own
    scatter; its code is its weight times the code of its mean plus the
    quadratic term ``½·log2(e)·Σ_k s_k/λ_k`` of that scatter (exact in the small-ε limit).
    """
    lam = floored(np.asarray(eigenvalues, dtype=np.float64))
    sigma = np.sqrt(lam)
    bits = -log2_bin_probability(Y, sigma).sum(axis=1)
    if weights is not None:
        bits = bits * weights
    if scatter_diag is not None:
        bits = bits + 0.5 * LOG2E * (scatter_diag / lam).sum(axis=1)
    return bits
