"""Marginal covariances where GTSAM's Cholesky calls the graph indeterminate although it is not.

With pixel sigmas of 0.01–0.02 px, board points held to 1 µm and a calibration prior in pixels,
the information matrix JᵀJ reaches a condition number of ~1e15. Two exact ways around it, with
the accessors of ``gtsam.Marginals`` that ``pipeline.estimation.graph._marginals`` uses:

- ``CalibrationSchurMarginals``: GTSAM's marginals of the graph with the calibration K held at
  its estimate (they work: tested down to 0.001 px), plus K's share by the block inverse,
  ``Σ_LL = H_LL⁻¹ + X S⁻¹ Xᵀ`` with ``X = H_LL⁻¹ H_LK`` and ``S = H_KK − H_KL X`` (nine solves);
- ``EquilibratedMarginals``: the whole information matrix scaled to a unit diagonal (condition
  ~1e10) and factored by a sparse LU; one solve per tangent dimension asked for (slow on long
  campaigns: 864 captures 20 s), for graphs without K or if the first fails.

Both agree with GTSAM's Marginals to 1e-9 where those work (tests/test_graph.py).
"""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np

from pipeline.estimation.graph._factors import (
    ASPECT,
    CAL_COORDINATES,
    build_graph,
    cal_prior_information,
    calibration_sigmas,
)
from pipeline.estimation.graph._keys import cal3ds2, cal_key, intrinsics
from pipeline.estimation.graph._prepare import Prepared


class _Joint:
    """A joint covariance with the two accessors of ``gtsam.JointMarginal`` used here."""

    def __init__(self, keys: list[int], full: np.ndarray, dims: dict[int, int]):
        self._full, self._at = full, {}
        o = 0
        for k in keys:
            self._at[k] = slice(o, o + dims[k])
            o += dims[k]

    def at(self, a: int, b: int) -> np.ndarray:
        return self._full[self._at[a], self._at[b]]

    def fullMatrix(self) -> np.ndarray:  # gtsam's name
        return self._full


def whitened_information(graph, values):
    """(JᵀJ as a sparse CSC matrix, {key: column offset}, {key: dimension}) at ``values``."""
    import scipy.sparse as sp

    keys = sorted(values.keys())           # sparseJacobian_ numbers the columns in key order
    zero = values.zeroVectors()
    dims = {k: int(zero.at(k).shape[0]) for k in keys}
    starts = np.cumsum([0, *[dims[k] for k in keys]])
    offset = dict(zip(keys, starts[:-1].tolist()))
    n = int(starts[-1])
    rows, cols, vals = graph.linearize(values).sparseJacobian_()
    rows, cols = rows.astype(np.int64) - 1, cols.astype(np.int64) - 1
    keep = cols < n                         # the last column is the right-hand side
    J = sp.csc_matrix((vals[keep], (rows[keep], cols[keep])), shape=(int(rows.max()) + 1, n))
    return (J.T @ J).tocsc(), offset, dims


def _scaled_lu(info):
    """(LU of D·info·D, d) with D = diag(d) scaling info to a unit diagonal."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    diag = info.diagonal()
    if not np.all(diag > 0):
        raise RuntimeError("a variable without any factor")
    d = 1.0 / np.sqrt(diag)
    D = sp.diags(d)
    return splu((D @ info @ D).tocsc()), d


def _indices(keys: list[int], offset: dict[int, int], dims: dict[int, int]) -> np.ndarray:
    return np.concatenate([np.arange(offset[k], offset[k] + dims[k]) for k in keys])


class EquilibratedMarginals:
    """Joint marginal covariances from the graph's whitened Jacobian J at ``values``, its
    columns scaled to unit norm before a sparse LU of the information matrix.

    GTSAM's Marginals factor JᵀJ as it is. With pixel sigmas near 0.01 px, board points held
    to 1 µm and a calibration prior in pixels, its condition number passes 1e15 and Cholesky
    calls the system indeterminate although it is not: scaling the columns (D = diag of
    1/‖J_col‖) brings it to ~1e10 and Σ = D (D JᵀJ D)⁻¹ D is the same covariance (checked
    against GTSAM where both work, tests/test_graph.py). Tangent-space order per variable is
    GTSAM's ([rotation, translation] for poses).
    """

    def __init__(self, graph, values):
        info, self.offset, self.dims = whitened_information(graph, values)
        self._lu, self._d = _scaled_lu(info)
        self._n = info.shape[0]

    def _columns(self, keys: list[int]) -> np.ndarray:
        """Σ[:, keys]: n × Σdims."""
        idx = _indices(keys, self.offset, self.dims)
        rhs = np.zeros((self._n, len(idx)))
        rhs[idx, np.arange(len(idx))] = self._d[idx]
        out = self._d[:, None] * self._lu.solve(rhs)
        if not np.all(np.isfinite(out)):
            raise RuntimeError("equilibrated factorization is singular")
        return out[idx]

    def jointMarginalCovariance(self, keys: list[int]) -> _Joint:  # gtsam's name
        keys = list(keys)
        full = self._columns(keys)
        return _Joint(keys, 0.5 * (full + full.T), self.dims)


def _offsets_without_calibration(offset: dict[int, int], dims: dict[int, int]) -> dict[int, int]:
    """Column offsets of every variable but K once K's columns are taken out."""
    k0, kd = offset[cal_key()], dims[cal_key()]
    return {k: o - kd * (o > k0) for k, o in offset.items() if k != cal_key()}


def _with_fixed_calibration(prep: Prepared, values) -> Prepared:
    """``prep`` with K held at its estimate in ``values`` (OpenCV's k3, folded into the
    corners at preparation, is kept), as ``IncrementalGraph`` does."""
    intr = intrinsics(values.atCal3DS2(cal_key()), prep.data.intrinsics.dist[4])
    return replace(prep, data=replace(prep.data, intrinsics=intr),
                   options=replace(prep.options, refine_intrinsics=False))


class CalibrationSchurMarginals:
    """GTSAM's marginals with K fixed, plus K's share by the block inverse (see the module)."""

    def __init__(self, prep: Prepared, graph, values, robust: bool):
        if not values.exists(cal_key()):
            raise RuntimeError("no calibration variable to eliminate")
        fixed_values = gtsam.Values(values)
        fixed_values.erase(cal_key())
        fixed_graph = build_graph(_with_fixed_calibration(prep, values), fixed_values, robust)
        self._inner = gtsam.Marginals(fixed_graph, fixed_values)
        info, offset, self.dims = whitened_information(graph, values)
        k_idx = _indices([cal_key()], offset, self.dims)
        rest = np.setdiff1d(np.arange(info.shape[0]), k_idx)
        H_LL = info[rest][:, rest]
        H_LK = info[rest][:, k_idx].toarray()
        H_KK = info[k_idx][:, k_idx].toarray()
        lu, d = _scaled_lu(H_LL.tocsc())
        self._X = d[:, None] * lu.solve(d[:, None] * H_LK)
        S = H_KK - H_LK.T @ self._X
        try:
            self._S_inv = np.linalg.inv(0.5 * (S + S.T))
        except np.linalg.LinAlgError as exc:
            raise RuntimeError(f"calibration Schur complement: {exc}") from None
        if not (np.all(np.isfinite(self._X)) and np.all(np.isfinite(self._S_inv))):
            raise RuntimeError("calibration Schur complement is singular")
        self._offset = _offsets_without_calibration(offset, self.dims)

    def jointMarginalCovariance(self, keys: list[int]) -> _Joint:  # gtsam's name
        keys = list(keys)
        X = self._X[_indices(keys, self._offset, self.dims)]
        full = self._inner.jointMarginalCovariance(keys).fullMatrix() + X @ self._S_inv @ X.T
        return _Joint(keys, 0.5 * (full + full.T), self.dims)


class CalibrationSensitivity:
    """How the solution of a graph that holds (part of) K moves with the held part: with
    ``X = M⁻¹ N`` an error δh of the held intrinsics moves the variables by ``−X δh``, so the
    calibration's covariance Σ_h adds ``X Σ_h Xᵀ`` to theirs (a "consider" covariance: those
    intrinsics are not estimated from the monitoring frames, but their uncertainty is carried).

    Coordinates are the calibration's (``CAL_COORDINATES``: mean focal, fx − fy, skew, u0, v0,
    k1, k2, p1, p2), in which its covariance is diagonal. Held: all of them when the graph
    holds K, all but the aspect fx − fy with ``refine_only_aspect`` (that one is then solved
    with the rest, on its calibration prior). M and N come from the same graph with K a
    variable, its prior taken out: ``M`` the information of the solved variables (plus the
    aspect's prior), ``N`` their coupling with the held coordinates."""

    def __init__(self, prep: Prepared, values, robust: bool):
        import scipy.sparse as sp

        opts = replace(prep.options, refine_intrinsics=True)
        with_k = gtsam.Values(values)
        if not with_k.exists(cal_key()):
            with_k.insert(cal_key(), cal3ds2(prep.data.intrinsics))
        info, offset, self.dims = whitened_information(build_graph(replace(prep, options=opts), with_k,
                                                                   robust), with_k)
        k_idx = _indices([cal_key()], offset, self.dims)
        rest = np.setdiff1d(np.arange(info.shape[0]), k_idx)
        back = np.linalg.inv(CAL_COORDINATES)             # calibration coordinates -> tangent
        H_LK = info[rest][:, k_idx].toarray() @ back
        H_KK = back.T @ (info[k_idx][:, k_idx].toarray() - cal_prior_information(prep.data, opts)) @ back
        sigma = calibration_sigmas(prep.data, prep.options)
        free = [ASPECT] if prep.options.refine_intrinsics and prep.options.refine_only_aspect else []
        held = [c for c in range(9) if c not in free and c != 2]          # the skew is exact
        M = info[rest][:, rest]
        N = H_LK[:, held]
        if free:
            M = sp.bmat([[M, H_LK[:, free]],
                         [H_LK[:, free].T, H_KK[np.ix_(free, free)] + np.diag(1.0 / sigma[free] ** 2)]])
            N = np.vstack([N, H_KK[np.ix_(free, held)]])
        lu, d = _scaled_lu(sp.csc_matrix(M))
        self._X = (d[:, None] * lu.solve(d[:, None] * N))[:len(rest)]
        if not np.all(np.isfinite(self._X)):
            raise RuntimeError("calibration sensitivity is singular")
        self.sigma_held = sigma[held]
        self._offset = _offsets_without_calibration(offset, self.dims)

    def rows(self, keys: list[int]) -> np.ndarray:
        """X's rows of ``keys`` (their tangent spaces stacked, GTSAM's order): Σdims × held."""
        return self._X[_indices(list(keys), self._offset, self.dims)]
