"""The ``graph`` method: one GTSAM factor graph over all captures, with marginal covariances.

Frames (metres inside the graph, mm outside):
- L, the level frame: y down along the sensed gravity, origin at the (first) moving board's
  origin at the reference capture, x its x axis made horizontal (that frame without tilt);
- ``W_i = L T c_i``: camera pose per capture;
- ``H_b = b T L``: each stationary board's (constant) pose, seen from L;
- ``N_i = m_i T L``: the moving board's pose at capture i, inverted; ``N_ref`` is its
  reference pose and a BetweenFactor(N_ref, N_i) holds its rotation (translation-only
  structure) while leaving the translation free, so ``d_i = t(N_ref · N_i⁻¹)`` is the
  displacement in the moving board's frame at the reference capture.

Factors, all native: ``ProjectionFactorPPPCCal3DS2`` (camera ``N_i · W_i`` or ``H_b · W_i``,
board points on tight priors, shared Cal3DS2 on its calibration prior), one
``AttitudeFactorPose3`` per capture from the CX-1 (2 DOF), a yaw prior about gravity vs the
reference capture (the DOF the inclinometer cannot see), optional drift between-factors.
Plain least squares first, then Huber. The constant tilt offset / mounting correction of the
sensor is absorbed by the boards' tilts w.r.t. L (L is "the frame in which the sensor reads
level"). See
docs/estimation.md.

The parts, each importing only those before it (the ``graph-order`` import contract in
pyproject.toml): ``_keys`` (variables, units, gtsam values), ``_prepare`` (measurements and
closed-form start poses), ``_factors`` (factors, noise models, optimizer), ``_start`` (initial
values, coarse start), ``_conditioning`` (exact marginals where GTSAM's Cholesky gives up),
``_marginals`` (covariances), ``_incremental`` (iSAM2). This module runs the batch solve and
reads the result out; it re-exports the parts' public names. ``_windows`` splits long campaigns
into windows of this solve (the registry's entry point) and ``_crb`` builds on it.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from pipeline.core import (
    CaptureData,
    Intrinsics,
    MethodResult,
    Quality,
    project_points,
    rotation_vector,
)
from pipeline.estimation import (
    FOCAL_ATTR,
    INTRINSICS_ATTR,
    NOISE_ATTR,
    SolveOptions,
    empty_result,
    intrinsics_list,
    level_basis,
)
from pipeline.estimation.graph._conditioning import CalibrationSensitivity
from pipeline.estimation.graph._factors import (
    ASPECT_SIGMA_PX,
    NoiseModels,
    add_capture_factors,
    build_graph,
    cal_prior_information,
    noise_models,
    optimize,
)
from pipeline.estimation.graph._incremental import IncrementalGraph
from pipeline.estimation.graph._keys import (
    MM,
    UP_L,
    cal3ds2,
    cal_key,
    cam_key,
    intrinsics,
    mov_key,
    point_key,
    stat_key,
)
from pipeline.estimation.graph._marginals import (
    displacement_covariances,
    displacement_jacobian,
    marginals_with_retry,
    read_displacements,
    tightened_calibration,
)
from pipeline.estimation.graph._prepare import (
    Prepared,
    campaign_tilt_constrained,
    gauge_target,
    prepare,
)
from pipeline.estimation.graph._start import coarse_start, initial_values, level_rotation_in_board
from pipeline.estimation.graph._vce import (
    MIN_TILT_REDUNDANCY,
    TILT_GROUP,
    graph_variance_factors,
    scaled,
)

VCE_TOL = 0.05        # variance components: stop when every step's factor is within 5% of 1
VCE_MAX_ITER = 6
VCE_MAX_CAPTURES = 32  # larger campaigns: the variance components of this many spread captures

__all__ = [
    "MM",
    "IncrementalGraph",
    "NoiseModels",
    "Prepared",
    "add_capture_factors",
    "build_graph",
    "cal_key",
    "cal_prior_information",
    "cam_key",
    "campaign_tilt_constrained",
    "coarse_start",
    "displacement_covariances",
    "displacement_jacobian",
    "fill_result",
    "gauge_target",
    "initial_values",
    "level_rotation_in_board",
    "marginals_with_retry",
    "mov_key",
    "noise_models",
    "optimize",
    "point_key",
    "prepare",
    "reprojection_rms",
    "solve_graph",
    "stat_key",
    "tightened_calibration",
]


def solve_graph(data: CaptureData, options: SolveOptions | None = None) -> MethodResult:
    """Batch solve (LS, then Huber) with marginal sigmas; failures become NaN with a note."""

    options = options or SolveOptions()
    res = empty_result("graph", data)
    prep = prepare(data, options)
    res.notes.extend(prep.notes)
    res.quality[:] = prep.quality
    for n in prep.boards:
        res.corners_used[n] = prep.masks[n].sum(axis=1)
    ref = data.reference
    if gauge_target(prep) is None:
        res.notes.append(f"graph: reference capture {ref} lacks the stationary or every moving "
                         "target: all NaN")
        res.quality[:] = np.maximum(res.quality, int(Quality.SOLVER_FAILED))
        return res
    estimate = ((options.estimate_corner_sigma or options.estimate_tilt_sigma)
                and options.noise_factors is None)
    subset = None
    if estimate and data.n_captures > VCE_MAX_CAPTURES:
        # the variance components of a spread of captures (their cost grows with the graph),
        # then the whole campaign with those factors
        rows = np.union1d(np.round(np.linspace(0, data.n_captures - 1, VCE_MAX_CAPTURES)).astype(int),
                          [data.reference])
        sub = solve_graph(data.select(rows), replace(options, marginals=False))
        if NOISE_ATTR in sub.attrs:
            subset = {**json.loads(sub.attrs[NOISE_ATTR]), "captures": len(rows)}
            options = replace(options, noise_factors=subset["factors"])
            prep = replace(prep, options=options)
            estimate = False
    if options.noise_factors is not None:
        prep = _with_factors(prep, dict(options.noise_factors))
        record = _record(prep, options.noise_factors, 0, {}, held=subset is None)
        if subset is not None:
            record.update(iterations=subset["iterations"], groups=subset["groups"],
                          captures=subset["captures"])
        res.attrs[NOISE_ATTR] = json.dumps(record, sort_keys=True)
    try:
        robust = options.huber_k is not None
        values = initial_values(prep, prep.init)
        start = coarse_start(prep, values)
        values = values if start is None else start
        if estimate:
            prep, values, estimated = variance_components(prep, values)
            res.attrs[NOISE_ATTR] = json.dumps(estimated, sort_keys=True)
        elif start is None or not robust:     # plain least squares first: Huber starts near the optimum
            values = optimize(build_graph(prep, values, robust=False), values)
        graph = build_graph(prep, values, robust=robust)
        if robust:
            values = optimize(graph, values)
        if not np.isfinite(graph.error(values)):
            raise RuntimeError("non-finite error at the solution")
    except RuntimeError as exc:
        res.notes.append(f"graph: optimizer failed ({exc}): all NaN")
        res.quality[:] = np.maximum(res.quality, int(Quality.SOLVER_FAILED))
        return res
    disp, cov = read_displacements(prep, values)
    if options.marginals:
        disp, cov = marginals_with_retry(prep, values, graph, res.notes) or (disp, cov)
        if options.refine_intrinsics and not options.refine_only_aspect:
            cov, res.attrs[FOCAL_ATTR] = with_focal_share(prep, values, disp, cov)
        elif options.refine_intrinsics or options.carry_calibration:
            cov, res.attrs[FOCAL_ATTR] = with_calibration_share(prep, values, cov, robust, res.notes)
    intr = (intrinsics(values.atCal3DS2(cal_key()), data.intrinsics.dist[4])
            if values.exists(cal_key()) else data.intrinsics)
    res.attrs[INTRINSICS_ATTR] = intrinsics_list(intr)
    return fill_result(res, prep, values, disp, cov)


def _with_factors(prep: Prepared, factors: dict[str, float]) -> Prepared:
    tilt0 = prep.options.tilt_sigma_deg or prep.data.tilt_sigma_deg
    out, tilt = scaled(prep, factors, tilt0)
    return replace(out, options=replace(prep.options, tilt_sigma_deg=tilt))


def variance_components(prep: Prepared, values):
    """Iterated variance components (docs/estimation.md, "Noise model from the data"): plain
    least squares with the current sigmas, each group's factor from its residuals and
    redundancy, sigmas scaled, until every step is within 5% of 1 (at most 6 solves). The tilt
    factor is used only with enough redundancy and never below 1 (the sensor's own scatter is
    a floor). Returns (prep with the final sigmas, the least-squares values, a record)."""
    opts = prep.options
    groups = ([*prep.boards] if opts.estimate_corner_sigma else []) + \
        ([TILT_GROUP] if opts.estimate_tilt_sigma and prep.use_tilt else [])
    total = {g: 1.0 for g in groups}
    current, last, it = prep, {}, 0
    for it in range(1, VCE_MAX_ITER + 1):
        graph = build_graph(current, values, robust=False)
        values = optimize(graph, values)
        last = graph_variance_factors(graph, values, current)
        steps = {}
        for g in groups:
            f = last.get(g, {}).get("factor", float("nan"))
            if g == TILT_GROUP and last.get(g, {}).get("r", 0.0) < MIN_TILT_REDUNDANCY:
                f = float("nan")
            if np.isfinite(f) and f > 0:
                steps[g] = f
                total[g] *= f
        if TILT_GROUP in total:
            total[TILT_GROUP] = max(total[TILT_GROUP], 1.0)
        current = _with_factors(prep, total)
        if all(abs(f - 1.0) < VCE_TOL for f in steps.values()):
            break
    return current, values, _record(current, total, it, last)


def _record(prep: Prepared, factors: dict, iterations: int, groups: dict, held: bool = False) -> dict:
    """What the variance components gave, as plain values (the ``noise_estimate`` attribute)."""
    return {
        "factors": {g: float(f) for g, f in factors.items()}, "iterations": iterations,
        "held": held,
        "groups": {g: {k: float(v) for k, v in d.items()} for g, d in groups.items()},
        "corner_sigma_px_median": {n: float(np.nanmedian(s)) for n, s in prep.sigma_px.items()},
        "tilt_sigma_deg": float(prep.options.tilt_sigma_deg or prep.data.tilt_sigma_deg),
    }


def focal_sigma_px(data: CaptureData) -> float:
    """One-sigma of the mean focal length the graph holds at its calibration: the calibration's
    (mean of fx's and fy's sigmas), else the default prior's."""
    given = data.intrinsics_sigma or {}
    s = [float(given[k]) for k in ("fx", "fy") if given.get(k) is not None]
    return float(np.mean(s)) if s else ASPECT_SIGMA_PX


def with_focal_share(prep: Prepared, values, disp: dict, cov: dict) -> tuple[dict, float]:
    """The displacement covariances plus the focal length's share, and the focal sigma used.

    The graph holds the mean focal at its calibration (1 px prior: the monitoring frames carry
    no information on it, and a loose prior made the system singular), so its marginals omit
    it. A relative focal error ε scales every depth in the camera by 1 + ε with the image
    fixed: ``δd = ε a (aᵀ d)``, ``a`` the reference camera's optical axis in the board's frame."""
    data, ref = prep.data, prep.data.reference
    sigma_f = focal_sigma_px(data)
    eps = sigma_f / (0.5 * (data.intrinsics.fx + data.intrinsics.fy))
    if not values.exists(cam_key(ref)):
        return cov, sigma_f
    W_ref = values.atPose3(cam_key(ref))
    out = dict(cov)
    for j, m in enumerate(data.moving):
        if m not in cov or not values.exists(mov_key(j, ref)):
            continue
        a = _R_cm(W_ref, values, j, ref).T @ np.array([0.0, 0.0, 1.0])
        v = eps * (np.asarray(disp[m]) @ a)[:, None] * a[None, :]
        v[ref] = 0.0                        # the reference's displacement is 0 by definition
        out[m] = cov[m] + np.einsum("ci,cj->cij", v, v)
    return out, sigma_f


def with_calibration_share(prep: Prepared, values, cov: dict, robust: bool,
                           notes: list[str]) -> tuple[dict, float]:
    """The displacement covariances of a graph that holds K (or all of it but the aspect) at
    its calibration, plus the held part's share (``CalibrationSensitivity``): ``J X Σ_h Xᵀ Jᵀ``
    per capture, ``J`` the displacement's Jacobian, Σ_h the calibration's covariance with the
    mean focal's own sigma (so the focal share of :func:`with_focal_share` is in it). Returns
    it and the focal sigma used."""
    data, ref = prep.data, prep.data.reference
    sigma_f = focal_sigma_px(data)
    try:
        sens = CalibrationSensitivity(prep, values, robust)
    except RuntimeError as exc:
        notes.append(f"graph: calibration sensitivity failed ({exc}): sigmas omit the "
                     "calibration's uncertainty")
        return cov, sigma_f
    S_h = np.diag(sens.sigma_held**2)
    out = dict(cov)
    for j, m in enumerate(data.moving):
        if m not in cov or not values.exists(mov_key(j, ref)):
            continue
        N_ref = values.atPose3(mov_key(j, ref))
        share = np.zeros_like(cov[m])
        for i in range(data.n_captures):
            if i == ref or not values.exists(mov_key(j, i)):
                continue
            _, J = displacement_jacobian(N_ref, values.atPose3(mov_key(j, i)))
            D = J @ sens.rows([mov_key(j, ref), mov_key(j, i)]) / MM
            share[i] = D @ S_h @ D.T
        out[m] = cov[m] + share
    return out, sigma_f


def fill_result(res: MethodResult, prep: Prepared, values, disp, cov) -> MethodResult:
    """Displacements, sigmas, level frame, camera motion, residuals and tilt residuals."""
    data, ref = prep.data, prep.data.reference
    C = data.n_captures
    W = {i: values.atPose3(cam_key(i)) for i in range(C) if values.exists(cam_key(i))}
    for m in data.moving:
        res.displacement_mm[m] = disp[m]
        res.sigma_mm[m] = np.sqrt(np.clip(np.einsum("cii->ci", cov[m]), 0, None))
        bad = ~np.isfinite(disp[m]).all(axis=1)
        res.quality[bad & (res.quality <= Quality.DEGRADED)] = Quality.SOLVER_FAILED
    for i, Wi in W.items():
        rel = W[ref].between(Wi)
        res.camera_t_mm[i] = rel.translation() / MM
        res.camera_r_deg[i] = np.degrees(rotation_vector(rel.rotation().matrix()))
    res.reproj_rms_px = reprojection_rms(prep, values)
    if prep.use_tilt:
        down_cam = W[ref].rotation().matrix().T @ np.array([0.0, 1.0, 0.0])
        res.level_displacement_mm, res.level_sigma_mm = {}, {}
        for j, m in enumerate(data.moving):
            if not values.exists(mov_key(j, ref)):
                res.level_displacement_mm[m] = np.full((C, 3), np.nan)
                res.level_sigma_mm[m] = np.full((C, 3), np.nan)
                continue
            B = level_basis(_R_cm(W[ref], values, j, ref), down_cam)
            res.level_displacement_mm[m] = disp[m] @ B.T
            res.level_sigma_mm[m] = np.sqrt(np.clip(np.einsum("ij,cjk,ik->ci", B, cov[m], B), 0, None))
        tilt_res = np.full(C, np.nan)
        for i, Wi in W.items():
            if np.isfinite(prep.up_cam[i]).all():
                est = Wi.rotation().matrix().T @ UP_L
                tilt_res[i] = np.degrees(np.arccos(np.clip(est @ prep.up_cam[i], -1, 1)))
        res.extras["tilt_residual_deg"] = tilt_res
    return res


def _R_cm(W_ref, values, j: int, ref: int) -> np.ndarray:
    """Rotation of the moving board in the reference camera: (W_ref⁻¹ · N_ref⁻¹).R."""
    return W_ref.inverse().compose(values.atPose3(mov_key(j, ref)).inverse()).rotation().matrix()


def reprojection_rms(prep: Prepared, values) -> np.ndarray:
    """RMS (px) over every corner of every board used in each capture."""

    data = prep.data
    cal = values.atCal3DS2(cal_key()) if values.exists(cal_key()) else cal3ds2(data.intrinsics)
    k = cal.k()
    intr = Intrinsics(cal.fx(), cal.fy(), cal.px(), cal.py(), (k[0], k[1], k[2], k[3], 0.0))
    n_stat = len(data.stationary)
    C = data.n_captures
    sq, cnt = np.zeros(C), np.zeros(C)
    for i in range(C):
        if not values.exists(cam_key(i)):
            continue
        W = values.atPose3(cam_key(i))
        for b, n in enumerate(prep.boards):
            key = stat_key(b) if b < n_stat else mov_key(b - n_stat, i)
            mask = prep.masks[n][i]
            if not (values.exists(key) and mask.any()):
                continue
            cTb = values.atPose3(key).compose(W).inverse()
            proj = project_points(data.boards[n].points_mm[mask], cTb.rotation().matrix(),
                                  cTb.translation() / MM, intr)
            sq[i] += np.sum((proj - prep.corners[n][i][mask]) ** 2)
            cnt[i] += mask.sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, np.sqrt(sq / np.maximum(cnt, 1)), np.nan)
