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
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.estimate import (
    CORNER_SIGMA_PX,
    FOCAL_SIGMA_PX,
    K1_SIGMA,
    K2_SIGMA,
    P_SIGMA,
    PIER_ROTATION_SIGMA_DEG,
    PRINCIPAL_POINT_SIGMA_PX,
    BoardPoses,
    SolveOptions,
    _tilt_constrained,
    board_pose_candidates,
    board_poses,
    level_basis,
    tilt_up_vectors,
    usable_corners,
)
from pipeline.geometry import Intrinsics, distort_normalized, rotation_vector
from pipeline.measurements import CaptureData, MethodResult
from pipeline.quality import Quality

MM = 1e-3                       # metres per millimetre
POINT_SIGMA_M = 1e-6            # board points: known geometry, held by tight priors
GAUGE_SIGMA = 1e-6              # gauge of the level frame (origin, and yaw about gravity)
GAUGE_LOOSE_RAD = 1.0           # the board's tilt w.r.t. gravity: left to the attitude factors
RIGID_ROTATION_SIGMA_RAD = 1e-5  # the moving board translates only
FREE_TRANSLATION_M = 10.0       # displacement left free by the rigid-rotation factor
SKEW_SIGMA = 1e-6
# smallest calibration sigmas the prior accepts: a calibration reporting 0 (a simulator's exact
# term) must not make the prior's information infinite
CAL_SIGMA_FLOOR = {"fx": 0.1, "fy": 0.1, "cx": 0.1, "cy": 0.1, "k1": 1e-4, "k2": 1e-3,
                   "p1": 1e-6, "p2": 1e-6}
MARGINAL_RETRY_TIGHTEN = (0.3, 0.1)   # calibration-prior sigma factors tried when Marginals fail
ASPECT_SIGMA_PX = 20.0          # default calibration sigma of fx, fy (their difference is refined)
RELINEARIZE_THRESHOLD = 1e-2  # iSAM2: tangent-space change (m, rad) that triggers relinearization
RELINEARIZE_SKIP = 10
COARSE_CAPTURES = 64            # batch: solve about this many captures first (coarse_start)
UP_L = np.array([0.0, -1.0, 0.0])


def _g():
    import gtsam
    import gtsam_unstable

    return gtsam, gtsam_unstable


def cam_key(i: int) -> int:
    return _g()[0].symbol("c", i)


def mov_key(j: int, i: int) -> int:
    return _g()[0].symbol("n", j * 1_000_000 + i)


def stat_key(b: int) -> int:
    return _g()[0].symbol("h", b)


def point_key(b: int, k: int) -> int:
    return _g()[0].symbol("p", b * 1000 + k)


CAL_KEY_INDEX = 0


def cal_key() -> int:
    return _g()[0].symbol("k", CAL_KEY_INDEX)


@dataclass
class Prepared:
    """Measurements ready for the graph: masks, corrected corners, sigmas, closed-form poses."""

    data: CaptureData
    options: SolveOptions
    boards: list[str]                       # stationary first, then moving
    corners: dict[str, np.ndarray]          # (C,K,2) with the k3 term folded in
    masks: dict[str, np.ndarray]            # (C,K) usable corners (False for unusable boards)
    sigma_px: dict[str, np.ndarray]         # (C,)
    up_cam: np.ndarray                      # (C,3) NaN where no tilt (or tilt unused)
    included: np.ndarray                    # (C,) captures in the graph
    closed: dict                            # board -> BoardPoses (free closed-form poses)
    init: dict                              # board -> (R_cb, t_cb_mm): tilt-constrained if possible
    quality: np.ndarray
    notes: list[str] = field(default_factory=list)

    @property
    def use_tilt(self) -> bool:
        return bool(np.isfinite(self.up_cam).all(axis=1).any())


def _fold_k3(corners: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Cal3DS2 has no k3: re-express pixels as if distorted by (k1,k2,p1,p2) only."""
    if intr.dist[4] == 0.0:
        return corners
    import cv2

    flat = corners.reshape(-1, 2)
    ok = np.isfinite(flat).all(axis=1)
    out = np.full_like(flat, np.nan)
    xy = cv2.undistortPoints(flat[ok].reshape(-1, 1, 2), intr.K, intr.dist_array).reshape(-1, 2)
    four = Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, (*intr.dist[:4], 0.0))
    out[ok] = distort_normalized(xy, four)
    return out.reshape(corners.shape)


def prepare(data: CaptureData, options: SolveOptions) -> Prepared:
    """Select usable captures and corners, fold k3, gather sigmas and closed-form poses."""
    C = data.n_captures
    boards = [*data.stationary, *data.moving]
    quality = np.full(C, int(Quality.OK), dtype=np.int8)
    if data.quality is not None:
        np.maximum(quality, np.asarray(data.quality, dtype=np.int8), out=quality)
    notes: list[str] = []
    closed = {n: board_poses(data, n, options.min_corners) for n in boards}
    masks, corners, sigma = {}, {}, {}
    for n in boards:
        masks[n] = np.zeros((C, data.boards[n].n_corners), dtype=bool)
        for i in range(C):
            if closed[n].ok(i):
                masks[n][i] = closed[n].used[i]
        corners[n] = _fold_k3(np.asarray(data.corners_px[n], dtype=float), data.intrinsics)
        given = np.asarray(data.corner_sigma_px.get(n, np.full(C, np.nan)), dtype=float)
        default = options.corner_sigma_px or CORNER_SIGMA_PX
        known = np.isfinite(given) & (given > 0)
        sigma[n] = default if options.corner_sigma_px else np.where(known, given, default)
        sigma[n] = np.broadcast_to(sigma[n], (C,)).astype(float)
        notes.extend(closed[n].notes)
    s0 = data.stationary[0]
    included = masks[s0].any(axis=1)
    quality[~included] = np.maximum(quality[~included], closed[s0].quality[~included])
    for n in boards:
        for i in np.flatnonzero(included & ~masks[n].any(axis=1)):
            quality[i] = max(int(quality[i]), int(closed[n].quality[i]))
        partial = included & masks[n].any(axis=1) & ~masks[n].all(axis=1)
        quality[partial] = np.maximum(quality[partial], int(Quality.DEGRADED))
    up = tilt_up_vectors(data, notes) if options.use_tilt else np.full((C, 3), np.nan)
    if options.use_tilt and data.tilt_deg is None:
        notes.append("graph: no tilt data, solved without attitude factors")
    elif options.use_tilt:
        for i in np.flatnonzero(included & ~np.isfinite(up).all(axis=1)):
            quality[i] = max(int(quality[i]), int(Quality.DEGRADED))
            notes.append(f"capture {i}: no tilt reading, camera rotation from the targets only")
    init = {n: (p.R_cb, p.t_cb_mm) for n, p in closed.items()}
    if np.isfinite(up[data.reference]).all():
        for n in boards:
            tc = campaign_tilt_constrained(data, n, closed[n], up, options)
            R, t = tc.R_cb, tc.t_cb_mm
            ok = np.isfinite(t).all(axis=1)
            init[n] = (np.where(ok[:, None, None], R, closed[n].R_cb),
                       np.where(ok[:, None], t, closed[n].t_cb_mm))
    return Prepared(data, options, boards, corners, masks, sigma, up, included, closed, init,
                    quality, notes)


def campaign_tilt_constrained(data: CaptureData, name: str, free: BoardPoses, up: np.ndarray,
                              options: SolveOptions) -> BoardPoses:
    """Tilt-constrained poses from whichever IPPE solution at the reference capture fits the
    whole campaign best (least summed squared reprojection error over ~64 captures spread over the campaign).

    Every capture's initial rotation inherits the reference's, and the graph does not leave
    that basin: with the mirror solution (near-equal RMS at 9.75 m) it settles ~14 degrees off
    with the intrinsics bent to fit (k1 6 sigma, fx - fy 10 sigma from their prior).
    """
    ref = data.reference
    if not free.ok(ref):
        return _tilt_constrained(data, name, free, up, options)
    mask = free.used[ref]
    pts = data.boards[name].points_mm
    C = data.n_captures
    sample = np.union1d(np.arange(0, C, max(1, C // COARSE_CAPTURES)), [ref])
    best, best_cost = free, np.inf
    for R, t, _ in board_pose_candidates(pts[mask], data.corners_px[name][ref][mask], data.intrinsics):
        R_cb, t_cb = free.R_cb.copy(), free.t_cb_mm.copy()
        R_cb[ref], t_cb[ref] = R, t
        candidate = replace(free, R_cb=R_cb, t_cb_mm=t_cb)
        tc = _tilt_constrained(data, name, candidate, up, options, captures=sample)
        cost = float(np.nansum(tc.rms_px**2 * free.n_used))
        if cost < best_cost:
            best, best_cost = candidate, cost
    return _tilt_constrained(data, name, best, up, options)


# --- values ----------------------------------------------------------------------------------

def _pose(R: np.ndarray, t_mm: np.ndarray):
    gtsam = _g()[0]
    return gtsam.Pose3(gtsam.Rot3(np.asarray(R, dtype=float)), np.asarray(t_mm, dtype=float) * MM)


def level_rotation_in_board(R_cs_ref: np.ndarray, up_cam_ref: np.ndarray) -> np.ndarray:
    """R_sl: level-frame axes (y down, x = board x made horizontal) in the stationary board."""
    down_s = R_cs_ref.T @ (-up_cam_ref / np.linalg.norm(up_cam_ref))
    x = np.array([1.0, 0.0, 0.0]) - down_s[0] * down_s
    x /= np.linalg.norm(x)
    return np.stack([x, down_s, np.cross(x, down_s)], axis=1)


def gauge_target(prep: Prepared) -> int | None:
    """Index of the moving target whose reference pose anchors the level frame (None: none)."""
    ref = prep.data.reference
    if not prep.included[ref]:
        return None
    return next((j for j, m in enumerate(prep.data.moving) if prep.masks[m][ref].any()), None)


def initial_values(prep: Prepared, poses: dict[str, tuple[np.ndarray, np.ndarray]]):
    """Values from per-capture board poses in the camera (closed forms, or the truth for a CRB).

    The level frame L has its origin at the gauge target's origin at the reference capture and
    its x axis along that target's x made horizontal (L is that target's frame without tilt).
    """
    gtsam = _g()[0]
    data, ref = prep.data, prep.data.reference
    j0 = gauge_target(prep)
    m0 = data.moving[j0]
    R_cm, t_cm = poses[m0]
    R_ml = (level_rotation_in_board(R_cm[ref], prep.up_cam[ref])
            if np.isfinite(prep.up_cam[ref]).all() else np.eye(3))
    N0 = gtsam.Pose3(gtsam.Rot3(R_ml), np.zeros(3))
    W_ref = N0.inverse().compose(_pose(R_cm[ref], t_cm[ref]).inverse())
    v = gtsam.Values()
    s0 = data.stationary[0]
    R_cs, t_cs = poses[s0]
    H0 = W_ref.compose(_pose(R_cs[ref], t_cs[ref])).inverse()
    v.insert(stat_key(0), H0)
    W = {}
    for i in np.flatnonzero(prep.included):
        W[i] = H0.inverse().compose(_pose(R_cs[i], t_cs[i]).inverse())
        v.insert(cam_key(i), W[i])
    for b, n in enumerate(data.stationary[1:], start=1):
        R, t = poses[n]
        first = next((i for i in [ref, *W] if i in W and prep.masks[n][i].any()), None)
        if first is not None:
            v.insert(stat_key(b), W[first].compose(_pose(R[first], t[first])).inverse())
    for j, m in enumerate(data.moving):
        R, t = poses[m]
        if not prep.masks[m][ref].any():
            continue
        M_ref = W[ref].compose(_pose(R[ref], t[ref])) if j != j0 else N0.inverse()
        for i, W_i in W.items():
            if not prep.masks[m][i].any():
                continue
            M_i = W_i.compose(_pose(R[i], t[i])) if i != ref else M_ref
            if not prep.options.pier_rotation:
                M_i = gtsam.Pose3(M_ref.rotation(), M_i.translation())
            v.insert(mov_key(j, i), M_i.inverse())
    if prep.options.refine_intrinsics:
        v.insert(cal_key(), _cal3ds2(data.intrinsics))
    for b, n in enumerate(prep.boards):
        for k, p in enumerate(data.boards[n].points_mm):
            v.insert(point_key(b, k), p * MM)
    return v


def _four_term(intr: Intrinsics) -> Intrinsics:
    """The intrinsics the graph uses (k3 folded into the measurements)."""
    return Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, (*intr.dist[:4], 0.0))


def _cal3ds2(intr: Intrinsics):
    gtsam = _g()[0]
    return gtsam.Cal3DS2(intr.fx, intr.fy, 0.0, intr.cx, intr.cy, *intr.dist[:4])


def cal_prior_information(data: CaptureData, options: SolveOptions) -> np.ndarray:
    """9×9 information of the Cal3DS2 prior (fx, fy, s, u0, v0, k1, k2, p1, p2).

    The monitoring frames carry no information on the common focal length (the Hessian's
    eigenvalue along it equals the prior's, and a 20 px sigma made the system singular:
    condition ~1e15, Cholesky failed, LM crawled), so the mean focal is held at its calibrated
    value (1 px). The aspect ratio fx − fy is another matter: a 0.4% aspect error makes square
    squares look foreshortened, i.e. tilts the boards by degrees; the boards' squareness
    measures it, so it keeps the calibration's sigma.
    """
    given = {**(data.intrinsics_sigma or {}), **(options.intrinsics_sigma or {})}
    default = {"fx": ASPECT_SIGMA_PX, "fy": ASPECT_SIGMA_PX,
               "cx": PRINCIPAL_POINT_SIGMA_PX, "cy": PRINCIPAL_POINT_SIGMA_PX,
               "k1": K1_SIGMA, "k2": K2_SIGMA, "p1": P_SIGMA, "p2": P_SIGMA}
    s = {k: max(float(given.get(k, d)), CAL_SIGMA_FLOOR[k]) for k, d in default.items()}
    sig = np.array([1.0, 1.0, SKEW_SIGMA, s["cx"], s["cy"], s["k1"], s["k2"], s["p1"], s["p2"]])
    info = np.diag(1.0 / sig**2)
    J = np.array([[0.5, 0.5], [1.0, -1.0]])                 # (mean focal, fx − fy)
    sigma_diff = max(np.hypot(s["fx"], s["fy"]), FOCAL_SIGMA_PX)
    info[:2, :2] = J.T @ np.diag([1.0 / FOCAL_SIGMA_PX**2, 1.0 / sigma_diff**2]) @ J
    return info


# --- factors ---------------------------------------------------------------------------------

@dataclass
class NoiseModels:
    """The noise models shared by every capture's factors."""

    pixel: object       # callable sigma_px -> model
    rigid: object
    tilt: object
    yaw: object | None
    drift: object | None
    cal: object | None = None    # fixed Cal3DS2 when the intrinsics are not refined


def noise_models(prep: Prepared, values, robust: bool) -> NoiseModels:
    """Isotropic pixel noise per sigma, rigid-rotation link, attitude, yaw prior, drift."""
    gtsam = _g()[0]
    data, opts = prep.data, prep.options
    noise = gtsam.noiseModel
    huber = (noise.mEstimator.Huber.Create(opts.huber_k) if robust and opts.huber_k else None)

    def model(base):
        return noise.Robust.Create(huber, base) if huber is not None else base

    cache: dict[float, object] = {}

    def pixel(sigma: float):
        if sigma not in cache:
            cache[sigma] = model(noise.Isotropic.Sigma(2, float(sigma)))
        return cache[sigma]

    rot_sigma = (np.radians(PIER_ROTATION_SIGMA_DEG) if opts.pier_rotation
                 else RIGID_ROTATION_SIGMA_RAD)
    rigid = noise.Diagonal.Sigmas(np.array([rot_sigma] * 3 + [FREE_TRANSLATION_M] * 3))
    tilt = model(noise.Isotropic.Sigma(2, np.radians(opts.tilt_sigma_deg or data.tilt_sigma_deg)))
    yaw = _yaw_model(values, data.reference, opts) if prep.use_tilt else None
    drift = (noise.Diagonal.Sigmas(np.array([1.0] * 3 + [opts.drift_sigma_mm * MM] * 3))
             if opts.drift_sigma_mm else None)
    cal = None if opts.refine_intrinsics else _cal3ds2(data.intrinsics)
    return NoiseModels(pixel, rigid, tilt, yaw, drift, cal)


def build_graph(prep: Prepared, values, robust: bool):
    """The factor graph; ``values`` gives the keys present and the yaw-prior gravity axis."""
    gtsam = _g()[0]
    data, ref = prep.data, prep.data.reference
    noise = gtsam.noiseModel
    g = gtsam.NonlinearFactorGraph()
    if prep.options.refine_intrinsics:
        g.add(gtsam.PriorFactorCal3DS2(cal_key(), _cal3ds2(data.intrinsics), noise.Gaussian.Information(
            cal_prior_information(data, prep.options))))
    point_model = noise.Isotropic.Sigma(3, POINT_SIGMA_M)
    for b, n in enumerate(prep.boards):
        for k, p in enumerate(data.boards[n].points_mm):
            g.add(gtsam.PriorFactorPoint3(point_key(b, k), p * MM, point_model))
    gauge = mov_key(gauge_target(prep), ref)
    rot_gauge = [GAUGE_LOOSE_RAD, GAUGE_SIGMA, GAUGE_LOOSE_RAD] if prep.use_tilt else [GAUGE_SIGMA] * 3
    g.add(gtsam.PriorFactorPose3(gauge, values.atPose3(gauge),
                                 noise.Diagonal.Sigmas(np.array(rot_gauge + [GAUGE_SIGMA] * 3))))
    models = noise_models(prep, values, robust)
    previous = None
    for i in np.flatnonzero(prep.included):
        add_capture_factors(g, prep, values, i, models, previous)
        previous = i
    return g


def _yaw_model(values, ref: int, opts: SolveOptions):
    """Information only on rotation about gravity (in the reference camera's axes)."""
    if opts.yaw_sigma_deg is None or not values.exists(cam_key(ref)):
        return None
    gtsam = _g()[0]
    R_lc = values.atPose3(cam_key(ref)).rotation().matrix()
    gc = R_lc.T @ np.array([0.0, 1.0, 0.0])
    info = np.zeros((6, 6))
    info[:3, :3] = np.outer(gc, gc) / np.radians(opts.yaw_sigma_deg) ** 2 + 1e-6 * np.eye(3)
    info[3:, 3:] = 1e-6 * np.eye(3)
    return gtsam.noiseModel.Gaussian.Information(info)


def add_capture_factors(g, prep: Prepared, values, i: int, models: NoiseModels,
                        previous: int | None = None) -> None:
    """Reprojection of every board, rigid-rotation link, attitude, yaw and drift of capture i."""
    gtsam, gtsam_u = _g()
    data, ref = prep.data, prep.data.reference
    W = cam_key(i)
    n_stat = len(data.stationary)
    for b, n in enumerate(prep.boards):
        if b < n_stat:
            pose_key = stat_key(b)
        else:
            pose_key = mov_key(b - n_stat, i)
        if not values.exists(pose_key):
            continue
        model = models.pixel(prep.sigma_px[n][i])
        for k in np.flatnonzero(prep.masks[n][i]):
            if models.cal is None:
                g.add(gtsam_u.ProjectionFactorPPPCCal3DS2(
                    prep.corners[n][i, k], model, pose_key, W, point_key(b, k), cal_key()))
            else:
                g.add(gtsam_u.ProjectionFactorPPPCal3DS2(
                    prep.corners[n][i, k], model, pose_key, W, point_key(b, k), models.cal))
        if b >= n_stat and i != ref and values.exists(mov_key(b - n_stat, ref)):
            g.add(gtsam.BetweenFactorPose3(mov_key(b - n_stat, ref), pose_key, gtsam.Pose3(),
                                           models.rigid))
    if np.isfinite(prep.up_cam[i]).all():
        g.add(gtsam.AttitudeFactorPose3(W, gtsam.Unit3(UP_L), models.tilt, gtsam.Unit3(prep.up_cam[i])))
    if models.yaw is not None and i != ref:
        g.add(gtsam.BetweenFactorPose3(cam_key(ref), W, gtsam.Pose3(), models.yaw))
    if models.drift is not None and previous is not None:
        g.add(gtsam.BetweenFactorPose3(cam_key(previous), W, gtsam.Pose3(), models.drift))


# --- solve and read out ----------------------------------------------------------------------

def optimize(graph, values):
    """Batch Powell's dogleg: LM crawled (40-80 iterations) along the weak common mode of the
    camera's yaw about the boards coupled with the intrinsics; dogleg needs ~15 (measured).
    Dogleg does not damp: on a nearly singular system it throws, and damped LM takes over."""
    gtsam = _g()[0]
    params = gtsam.DoglegParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-6)
    try:
        return gtsam.DoglegOptimizer(graph, values, params).optimize()
    except RuntimeError:
        lm = gtsam.LevenbergMarquardtParams()
        lm.setDiagonalDamping(True)
        lm.setMaxIterations(200)
        lm.setRelativeErrorTol(1e-6)
        return gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()


def _copy_value(dst, src, key: int) -> None:
    """Insert src's value at key into dst (the graph's variables: poses, points, Cal3DS2)."""
    kind = chr(_g()[0].Symbol(key).chr())
    read = {"p": src.atPoint3, "k": src.atCal3DS2}.get(kind, src.atPose3)
    dst.insert(key, read(key))


def _capture_keys(prep: Prepared, i: int) -> list[int]:
    return [cam_key(i), *(mov_key(j, i) for j in range(len(prep.data.moving)))]


def coarse_start(prep: Prepared, values):
    """Values moved along the campaign's common modes by solving every k-th capture first
    (None for campaigns under 2 × COARSE_CAPTURES: they start from the closed forms).

    The closed forms leave every capture with the reference view's error in the boards'
    out-of-plane rotation (tens of mrad at 9.75 m); the graph removes it as one common mode
    (camera yaw and lateral position move together: 41 mrad and 0.40 m on longterm-6d), which
    dogleg walks in ~20 small steps of the whole 864-capture system. A ~64-capture subset walks
    the same steps at a fraction of the cost; each capture then takes the correction interpolated
    between its solved neighbours, and the full (Huber) solve needs 2-3 steps; a separate
    full least-squares stage before it reached the same optimum (1e-9 relative, 1e-6 mm).
    """
    idx = np.flatnonzero(prep.included)
    if len(idx) < 2 * COARSE_CAPTURES:
        return None
    ref = prep.data.reference
    subset = np.union1d(idx[:: len(idx) // COARSE_CAPTURES], [ref])
    included = np.zeros_like(prep.included)
    included[subset] = True
    sub_prep = replace(prep, included=included, options=replace(prep.options, drift_sigma_mm=None))
    per_capture = {k for i in idx for k in _capture_keys(prep, i)}
    kept = {k for i in subset for k in _capture_keys(prep, i)}
    gtsam = _g()[0]
    every_key = list(values.keys())
    sub_values = gtsam.Values()
    for k in every_key:
        if k not in per_capture or k in kept:
            _copy_value(sub_values, values, k)
    try:
        solved = optimize(build_graph(sub_prep, sub_values, robust=False), sub_values)
    except RuntimeError:        # the subset alone is degenerate: start the whole from the closed forms
        return None
    out = gtsam.Values()
    for k in every_key:
        if k not in per_capture:
            _copy_value(out, solved, k)
    for slot in range(1 + len(prep.data.moving)):
        keys = {i: _capture_keys(prep, i)[slot] for i in idx}
        solved_at = [s for s in subset if solved.exists(keys[s])]
        if not solved_at:
            continue
        deltas = np.array([values.atPose3(keys[s]).localCoordinates(solved.atPose3(keys[s]))
                           for s in solved_at])
        for i in idx:
            if values.exists(keys[i]):
                delta = np.array([np.interp(i, solved_at, d) for d in deltas.T])
                out.insert(keys[i], values.atPose3(keys[i]).retract(delta))
    return out


def displacement_jacobian(N_ref, N_i) -> tuple[np.ndarray, np.ndarray]:
    """d = t(N_ref · N_i⁻¹) (m) and its 3×12 Jacobian w.r.t. the tangent spaces [N_ref, N_i]."""
    R0 = N_ref.rotation().matrix()
    Ri = N_i.rotation().matrix()
    u = Ri.T @ N_i.translation()
    ux = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    d = N_ref.translation() - R0 @ u
    J = np.hstack([R0 @ ux, R0, -R0 @ ux, -R0])
    return d, J


def displacement_covariances(prep: Prepared, graph, values):
    """Displacement (C,3) mm and covariance (C,3,3) mm² per moving target from the marginals."""
    gtsam = _g()[0]
    marginals = gtsam.Marginals(graph, values)
    blocks = _marginal_blocks(marginals, prep, values)
    return _read_displacements(prep, values, blocks.__getitem__,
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


def _read_displacements(prep: Prepared, values, marginal_cov=None, joint_cov=None):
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


def solve_graph(data: CaptureData, options: SolveOptions | None = None) -> MethodResult:
    """Batch solve (LS, then Huber) with marginal sigmas; failures become NaN with a note."""
    from pipeline.estimate import _empty_result

    options = options or SolveOptions()
    res = _empty_result("graph", data)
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
    try:
        robust = options.huber_k is not None
        values = initial_values(prep, prep.init)
        start = coarse_start(prep, values)
        values = values if start is None else start
        if start is None or not robust:     # plain least squares first: Huber starts near the optimum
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
    disp, cov = _read_displacements(prep, values)
    if options.marginals:
        disp, cov = marginals_with_retry(prep, values, graph, res.notes) or (disp, cov)
    return fill_result(res, prep, values, disp, cov)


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
    loose calibration prior against very small pixel sigmas: condition ~1e15), retry with the
    calibration prior tightened and say so; None when every try failed."""
    try:
        return displacement_covariances(prep, graph, values)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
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
    from pipeline.geometry import project_points

    data = prep.data
    cal = values.atCal3DS2(cal_key()) if values.exists(cal_key()) else _cal3ds2(data.intrinsics)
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


# --- incremental (iSAM2) -------------------------------------------------------------------

class IncrementalGraph:
    """iSAM2 over a running campaign: a batch start, then :meth:`append` one capture at a time.

    The batch refines the intrinsics; iSAM2 then holds them at that estimate (fixed-K factors):
    with them free the system is too poorly conditioned for iSAM2's undamped steps. Re-run the
    batch (``solve_graph``) now and then to refine them again.
    """

    def __init__(self, data: CaptureData, options: SolveOptions | None = None):
        gtsam = _g()[0]
        options = options or SolveOptions()
        self.prep = prepare(data, options)
        if gauge_target(self.prep) is None:
            raise ValueError("the reference capture must show the stationary and a moving target")
        values = initial_values(self.prep, self.prep.init)
        values = optimize(build_graph(self.prep, values, robust=False), values)
        robust = options.huber_k is not None
        if robust:
            values = optimize(build_graph(self.prep, values, robust=True), values)
        if values.exists(cal_key()):
            cal = values.atCal3DS2(cal_key())
            k = cal.k()
            intr = Intrinsics(cal.fx(), cal.fy(), cal.px(), cal.py(),
                              (k[0], k[1], k[2], k[3], data.intrinsics.dist[4]))
            values.erase(cal_key())
            self.prep.data = replace(self.prep.data, intrinsics=intr)
        self.options = replace(options, refine_intrinsics=False)
        self.prep.options = self.options
        graph = build_graph(self.prep, values, robust=robust)
        self.models = noise_models(self.prep, values, robust=robust)
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = RELINEARIZE_SKIP
        params.setRelinearizeThreshold(RELINEARIZE_THRESHOLD)
        self.isam = gtsam.ISAM2(params)
        self.isam.update(graph, values)
        self.values = self.isam.calculateEstimate()
        self.last = int(np.flatnonzero(self.prep.included)[-1])

    @property
    def n_captures(self) -> int:
        return self.prep.data.n_captures

    def append(self, corners_px: dict[str, np.ndarray], tilt_deg=None, time_us: int = 0,
               corner_sigma_px: dict[str, float] | None = None):
        """Add one capture; returns ({target: d (3,) mm}, {target: sigma (3,) mm}), NaN if unusable."""
        gtsam = _g()[0]
        i = self._extend(corners_px, tilt_deg, time_us, corner_sigma_px or {})
        nan = {m: np.full(3, np.nan) for m in self.prep.data.moving}
        if not self.prep.included[i]:
            return nan, dict(nan)
        new = gtsam.Values()
        ref = self.prep.data.reference
        s0 = self.prep.data.stationary[0]
        W = self.values.atPose3(cam_key(self.last))
        R_cs, t_cs = self._pose(s0, self.values.atPose3(stat_key(0)), W)
        W = self.values.atPose3(stat_key(0)).inverse().compose(_pose(R_cs, t_cs).inverse())
        new.insert(cam_key(i), W)
        for j, m in enumerate(self.prep.data.moving):
            if not (self.prep.masks[m][i].any() and self.values.exists(mov_key(j, ref))):
                continue
            N_ref = self.values.atPose3(mov_key(j, ref))
            R, t = self._pose(m, N_ref, W)
            M_i = W.compose(_pose(R, t))
            new.insert(mov_key(j, i), gtsam.Pose3(N_ref.inverse().rotation(), M_i.translation()).inverse())
        g = gtsam.NonlinearFactorGraph()
        both = gtsam.Values(self.values)
        both.insert(new)
        add_capture_factors(g, self.prep, both, i, self.models, self.last)
        self.isam.update(g, new)
        self.values = self.isam.calculateEstimate()
        self.last = i
        disp, sig = {}, {}
        for j, m in enumerate(self.prep.data.moving):
            key = mov_key(j, i)
            if not self.values.exists(key):
                disp[m], sig[m] = nan[m], nan[m]
                continue
            d, J = displacement_jacobian(self.values.atPose3(mov_key(j, ref)), self.values.atPose3(key))
            S = self.isam.jointMarginalCovariance([mov_key(j, ref), key]).fullMatrix()
            disp[m] = d / MM
            sig[m] = np.sqrt(np.clip(np.diag(J @ S @ J.T), 0, None)) / MM
        return disp, sig

    def _pose(self, name: str, bTl, W_guess):
        """Pose of board ``name`` in the newest capture for the initial values: rotation from the
        current estimate turned by the tilt increment (yaw unchanged), translation re-solved."""
        from pipeline.estimate import solve_translation, tilt_increment_rvec
        from pipeline.geometry import rotation_matrix

        p, i, ref = self.prep, self.n_captures - 1, self.prep.data.reference
        W_ref = self.values.atPose3(cam_key(ref))
        R_cb_ref = bTl.compose(W_ref).inverse().rotation().matrix()
        R_cb = bTl.compose(W_guess).inverse().rotation().matrix()
        if np.isfinite(p.up_cam[i]).all() and np.isfinite(p.up_cam[ref]).all():
            R_cb = rotation_matrix(tilt_increment_rvec(p.up_cam[ref], p.up_cam[i])) @ R_cb_ref
        t0 = bTl.compose(W_guess).inverse().translation() / MM
        mask = p.masks[name][i]
        t, _ = solve_translation(p.data.boards[name].points_mm[mask], p.corners[name][i][mask],
                                 R_cb, t0, _four_term(p.data.intrinsics))
        return R_cb, t

    def _extend(self, corners_px, tilt_deg, time_us, corner_sigma_px) -> int:
        """Append one capture's measurements to the prepared arrays; returns its index."""
        from pipeline.geometry import up_camera_from_tilt

        p, data = self.prep, self.prep.data
        i = data.n_captures
        corners = {n: np.concatenate([data.corners_px[n], np.asarray(corners_px[n], float)[None]])
                   for n in p.boards}
        tilt = None if data.tilt_deg is None else np.concatenate(
            [data.tilt_deg, np.asarray(tilt_deg if tilt_deg is not None else [np.nan] * 2, float)[None]])
        p.data = replace(data, time_us=np.append(data.time_us, time_us), corners_px=corners,
                         tilt_deg=tilt, quality=None)
        for n in p.boards:
            mask, why = usable_corners(corners[n][i], data.boards[n].points_mm, self.options.min_corners)
            if why:
                mask = np.zeros_like(mask)
            p.masks[n] = np.concatenate([p.masks[n], mask[None]])
            p.corners[n] = np.concatenate([p.corners[n], _fold_k3(corners[n][i:], data.intrinsics)])
            default = self.options.corner_sigma_px or CORNER_SIGMA_PX
            p.sigma_px[n] = np.append(p.sigma_px[n], corner_sigma_px.get(n, default))
        up = np.full(3, np.nan)
        if self.options.use_tilt and tilt is not None and np.isfinite(tilt[i]).all():
            up = up_camera_from_tilt(*tilt[i], data.R_cs)
        p.up_cam = np.concatenate([p.up_cam, up[None]])
        p.included = np.append(p.included, p.masks[data.stationary[0]][i].any())
        return i
