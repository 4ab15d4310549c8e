"""Uncertainty: displacements d_i = t(N_ref · N_i⁻¹) and their covariances from the graph's
marginals. When GTSAM's Cholesky finds the system indeterminate, the same covariances come from
the calibration eliminated by hand or a column-scaled sparse factorization
(``pipeline.estimation.graph._conditioning``); only if both fail is the calibration prior tightened (and
the result says so).
"""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np

from pipeline.core import CaptureData
from pipeline.estimation import SolveOptions
from pipeline.estimation.graph._conditioning import CalibrationSchurMarginals, EquilibratedMarginals
from pipeline.estimation.graph._factors import ASPECT_SIGMA_PX, build_graph, cal_prior_information
from pipeline.estimation.graph._keys import MM, mov_key
from pipeline.estimation.graph._prepare import Prepared, gauge_target

MARGINAL_RETRY_TIGHTEN = (0.3, 0.1)   # calibration-prior sigma factors tried when Marginals fail


def displacement_jacobian(N_ref, N_i) -> tuple[np.ndarray, np.ndarray]:
    """d = t(N_ref · N_i⁻¹) (m) and its 3×12 Jacobian w.r.t. the tangent spaces [N_ref, N_i]."""
    R0 = N_ref.rotation().matrix()
    Ri = N_i.rotation().matrix()
    u = Ri.T @ N_i.translation()
    ux = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    d = N_ref.translation() - R0 @ u
    J = np.hstack([R0 @ ux, R0, -R0 @ ux, -R0])
    return d, J


def displacement_covariances(prep: Prepared, graph, values, marginals=None):
    """Displacement (C,3) mm and covariance (C,3,3) mm² per moving target from the marginals
    (GTSAM's unless ``marginals`` gives others with the same interface)."""
    marginals = marginals if marginals is not None else gtsam.Marginals(graph, values)
    blocks = _marginal_blocks(marginals, prep, values)
    return read_displacements(prep, values, blocks.__getitem__,
                               lambda keys: marginals.jointMarginalCovariance(keys).fullMatrix())


MARGINAL_CHUNK = 24  # keys per joint-marginal call: one call per key costs ~15 ms, a chunk ~20


def _marginal_blocks(marginals, prep: Prepared, values) -> dict[int, np.ndarray]:
    """Diagonal 6×6 blocks of the gauge target's poses, from a few chunked joint marginals."""
    j0 = gauge_target(prep)
    keys = [mov_key(j0, i) for i in range(prep.data.n_captures)
            if i != prep.data.reference and values.exists(mov_key(j0, i))]
    out = {}
    for start in range(0, len(keys), MARGINAL_CHUNK):
        chunk = keys[start:start + MARGINAL_CHUNK]
        joint = marginals.jointMarginalCovariance(chunk)
        for k in chunk:
            out[k] = joint.at(k, k)
    return out


def read_displacements(prep: Prepared, values, marginal_cov=None, joint_cov=None):
    """d_i = t(N_ref · N_i⁻¹). For the gauge target N_ref's translation is fixed and its rotation
    equals N_i's (rigid), so Σ_d = R Σ_tt Rᵀ from one marginal; other targets use joint ones."""
    C, ref = prep.data.n_captures, prep.data.reference
    j0 = gauge_target(prep)
    disp, cov = {}, {}
    for j, m in enumerate(prep.data.moving):
        disp[m] = np.full((C, 3), np.nan)
        cov[m] = np.full((C, 3, 3), np.nan)
        if not values.exists(mov_key(j, ref)):
            continue
        N_ref = values.atPose3(mov_key(j, ref))
        for i in range(C):
            if not values.exists(mov_key(j, i)):
                continue
            d, J = displacement_jacobian(N_ref, values.atPose3(mov_key(j, i)))
            disp[m][i] = d / MM
            if i == ref:
                cov[m][i] = 0.0
            elif j == j0 and marginal_cov is not None and not prep.options.pier_rotation:
                R_i = values.atPose3(mov_key(j, i)).rotation().matrix()
                cov[m][i] = R_i @ marginal_cov(mov_key(j, i))[3:, 3:] @ R_i.T / MM**2
            elif joint_cov is not None:
                S = joint_cov([mov_key(j, ref), mov_key(j, i)])
                cov[m][i] = J @ S @ J.T / MM**2
    return disp, cov


def tightened_calibration(data: CaptureData, options: SolveOptions, factor: float) -> dict:
    """The calibration sigmas actually used by the prior, times ``factor``."""
    info = cal_prior_information(data, options)
    sig = 1.0 / np.sqrt(np.diag(info))
    names = ("fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2")
    out = {n: float(v) * factor for n, v in zip(names, sig) if n not in ("fx", "fy", "s")}
    given = {**(data.intrinsics_sigma or {}), **(options.intrinsics_sigma or {})}
    out.update({k: given.get(k, ASPECT_SIGMA_PX) * factor for k in ("fx", "fy")})
    return out


def marginals_with_retry(prep: Prepared, values, graph, notes: list[str]):
    """Marginal displacements and covariances; when Cholesky finds the system indeterminate (a
    loose calibration prior against very small pixel sigmas: condition ~1e15), the same
    covariances by ``CalibrationSchurMarginals``, else ``EquilibratedMarginals``; failing that, the calibration prior tightened
    (said in ``notes``); None when every try failed."""
    try:
        return displacement_covariances(prep, graph, values)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    robust = prep.options.huber_k is not None
    for fallback in (lambda: CalibrationSchurMarginals(prep, graph, values, robust),
                     lambda: EquilibratedMarginals(graph, values)):
        try:
            return displacement_covariances(prep, graph, values, fallback())
        except RuntimeError:
            continue
    for factor in MARGINAL_RETRY_TIGHTEN:
        opts = replace(prep.options, intrinsics_sigma=tightened_calibration(prep.data, prep.options, factor))
        prep2 = replace(prep, options=opts)
        try:
            out = displacement_covariances(prep2, build_graph(prep2, values, robust=opts.huber_k is not None),
                                           values)
        except RuntimeError:
            continue
        notes.append(f"graph: marginals indeterminate ({first}); sigmas with the calibration prior "
                     f"tightened x{factor} (they omit that much calibration uncertainty)")
        return out
    notes.append(f"graph: marginals failed ({first}): sigmas NaN")
    return None
