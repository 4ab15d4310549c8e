"""Variance components (Helmert / Förstner) from least-squares residuals. Pure numpy / scipy.

A least-squares problem whose observations fall into groups (the corners of one board, the
tilt readings) with one unknown variance factor each: after a solve with the current sigmas,
group g's factor is ``c_g = v_gᵀ P_g v_g / r_g``, its weighted residual energy over its
redundancy ``r_g = n_g − tr(P_g A_g N⁻¹ A_gᵀ)`` (the share of the problem's redundancy its
observations carry; Σ r_g = n − u). Scaling each group's variance by ``c_g`` and solving again
converges to the maximum-likelihood variance components (Förstner 1979; Koch 1999, §3.6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

VCE_MAX_ROWS = 1500        # rows per group whose leverage is computed exactly; a random sample
                           # of this many estimates the trace of larger groups (unbiased)
VCE_CHUNK = 200            # right-hand sides per solve
DENSE_MAX_UNKNOWNS = 4000  # up to this many unknowns the scaled normal matrix is inverted densely
SPARSE_MAX_ROWS = 300      # beyond: rows sampled per group for the (sparse LU) leverage
VCE_TOL = 0.05             # iterate until every factor is within 5% of 1
VCE_MAX_ITER = 6


@dataclass(frozen=True)
class GroupFactor:
    """One group's variance factor: weighted residual energy ``vpv`` over redundancy ``r``
    (``n`` observations). ``factor`` = vpv / r, NaN when the group has no redundancy."""

    n: int
    vpv: float
    r: float

    @property
    def factor(self) -> float:
        return self.vpv / self.r if self.r > 0.5 else float("nan")


def variance_factors(A, b: np.ndarray, groups: np.ndarray, *, seed: int = 0,
                     max_rows: int = VCE_MAX_ROWS) -> dict[int, GroupFactor]:
    """Variance factor per group of a whitened least-squares problem at its solution.

    ``A`` (n, u) whitened Jacobian (dense or sparse), ``b`` (n,) whitened residuals at the
    solution, ``groups`` (n,) an integer label per row (< 0: a row whose variance is known,
    e.g. a prior; it still takes part in the redundancy). Columns without information are
    dropped; the normal matrix is scaled to a unit diagonal before it is factored."""
    A = sp.csc_matrix(A)
    b, groups = np.asarray(b, dtype=float), np.asarray(groups)
    N = (A.T @ A).tocsc()
    d = N.diagonal()
    keep = d > 0
    A, N, d = A[:, keep], N[keep][:, keep], d[keep]
    s = 1.0 / np.sqrt(d)
    S = sp.diags(s)
    Ns = (S @ N @ S).tocsc()
    if Ns.shape[0] <= DENSE_MAX_UNKNOWNS:       # dense Cholesky: far faster than SuperLU's solves
        try:
            factor = sla.cho_factor(Ns.toarray(), check_finite=False)

            def solve(rhs):
                return sla.cho_solve(factor, rhs, check_finite=False)
        except np.linalg.LinAlgError:            # not positive definite in floating point
            solve = spla.splu(Ns, permc_spec="MMD_AT_PLUS_A").solve
    else:
        solve = spla.splu(Ns, permc_spec="MMD_AT_PLUS_A").solve
        max_rows = min(max_rows, SPARSE_MAX_ROWS)
    As = (A @ S).tocsr()
    rng = np.random.default_rng(seed)
    out = {}
    for g in np.unique(groups[groups >= 0]):
        rows = np.flatnonzero(groups == g)
        sample = rows if len(rows) <= max_rows else np.sort(rng.choice(rows, max_rows, replace=False))
        lev = 0.0
        for k in range(0, len(sample), VCE_CHUNK):
            Ak = As[sample[k:k + VCE_CHUNK]]
            X = solve(Ak.T.toarray())
            lev += float(np.sum(Ak.toarray().T * X))
        lev *= len(rows) / len(sample)
        out[int(g)] = GroupFactor(n=len(rows), vpv=float(np.sum(b[rows] ** 2)), r=len(rows) - lev)
    return out


def estimate_variance_components(A: np.ndarray, y: np.ndarray, groups: np.ndarray,
                                 sigma0: dict[int, float], *, tol: float = VCE_TOL,
                                 max_iter: int = 50) -> tuple[dict[int, float], np.ndarray, int]:
    """Iterated variance components of the linear model ``y = A x + e``, e_g ~ N(0, σ_g²).

    ``sigma0`` the starting sigma per group. Returns (sigma per group, x, iterations)."""
    A, y, groups = np.asarray(A, dtype=float), np.asarray(y, dtype=float), np.asarray(groups)
    sigma = dict(sigma0)
    for it in range(1, max_iter + 1):
        w = np.array([1.0 / sigma[int(g)] for g in groups])
        Aw, yw = A * w[:, None], y * w
        x = np.linalg.lstsq(Aw, yw, rcond=None)[0]
        f = variance_factors(Aw, yw - Aw @ x, groups)
        for g, gf in f.items():
            if np.isfinite(gf.factor):
                sigma[g] *= np.sqrt(gf.factor)
        if all(abs(gf.factor - 1.0) < tol for gf in f.values() if np.isfinite(gf.factor)):
            return sigma, x, it
    return sigma, x, max_iter
