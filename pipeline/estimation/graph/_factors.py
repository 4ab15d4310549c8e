"""The factors and their noise: the calibration prior, board points, the gauge, and per capture
reprojection, the rigid-rotation link, attitude, yaw and drift; then the batch optimizer.

Sigmas are named constants here; the measurement sigmas come from :class:`Prepared`.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import gtsam_unstable
import numpy as np

from pipeline.core import CaptureData
from pipeline.estimation import (
    FOCAL_SIGMA_PX,
    K1_SIGMA,
    K2_SIGMA,
    P_SIGMA,
    PIER_ROTATION_SIGMA_DEG,
    PRINCIPAL_POINT_SIGMA_PX,
    SolveOptions,
)
from pipeline.estimation.graph._keys import (
    MM,
    UP_L,
    cal3ds2,
    cal_key,
    cam_key,
    mov_key,
    point_key,
    stat_key,
)
from pipeline.estimation.graph._prepare import Prepared, gauge_target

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
ASPECT_SIGMA_PX = 20.0          # default calibration sigma of fx, fy (their difference is refined)


def cal_prior_information(data: CaptureData, options: SolveOptions) -> np.ndarray:
    """9×9 information of the Cal3DS2 prior (fx, fy, s, u0, v0, k1, k2, p1, p2).

    The monitoring frames carry no information on the common focal length (the Hessian's
    eigenvalue along it equals the prior's, and a 20 px sigma made the system singular:
    condition ~1e15, Cholesky failed, LM crawled), so the mean focal is held at its calibrated
    value (1 px). The aspect ratio fx − fy is another matter: a 0.4% aspect error makes square
    squares look foreshortened, i.e. tilts the boards by degrees; the boards' squareness
    measures it, so it keeps the calibration's sigma. With ``refine_only_aspect`` the principal
    point and distortion are held (their prior at the floors, ``CAL_SIGMA_FLOOR``).
    """
    sig = calibration_sigmas(data, options)
    if options.refine_only_aspect:
        sig[3:] = [CAL_SIGMA_FLOOR[k] for k in ("cx", "cy", "k1", "k2", "p1", "p2")]
    sig[0] = FOCAL_SIGMA_PX
    return CAL_COORDINATES.T @ np.diag(1.0 / sig**2) @ CAL_COORDINATES


# Cal3DS2's tangent (fx, fy, s, u0, v0, k1, k2, p1, p2) -> calibration coordinates (mean focal,
# fx − fy, s, u0, v0, k1, k2, p1, p2), in which the calibration's covariance is diagonal
CAL_COORDINATES = np.eye(9)
CAL_COORDINATES[:2, :2] = [[0.5, 0.5], [1.0, -1.0]]
ASPECT = 1                      # the index of fx − fy in those coordinates


def calibration_sigmas(data: CaptureData, options: SolveOptions) -> np.ndarray:
    """One-sigma of the intrinsics in calibration coordinates (``CAL_COORDINATES``: mean focal
    and fx − fy in px, skew exact, u0, v0 px, k1, k2, p1, p2): the campaign's calibration, else
    the defaults, floored (``CAL_SIGMA_FLOOR``). The mean focal has the mean of fx's and fy's
    sigmas (they move together); the aspect has the calibration's own sigma of fx − fy
    (``intrinsics_sigma.aspect``, from its covariance) when it gives one, else fx and fy are
    taken as independent: their root sum of squares. At least ``FOCAL_SIGMA_PX``."""
    given = {**(data.intrinsics_sigma or {}), **(options.intrinsics_sigma or {})}
    default = {"fx": ASPECT_SIGMA_PX, "fy": ASPECT_SIGMA_PX,
               "cx": PRINCIPAL_POINT_SIGMA_PX, "cy": PRINCIPAL_POINT_SIGMA_PX,
               "k1": K1_SIGMA, "k2": K2_SIGMA, "p1": P_SIGMA, "p2": P_SIGMA}
    s = {k: max(float(given.get(k, d)), CAL_SIGMA_FLOOR[k]) for k, d in default.items()}
    aspect = given.get("aspect")
    aspect = np.hypot(s["fx"], s["fy"]) if aspect is None else float(aspect)
    return np.array([0.5 * (s["fx"] + s["fy"]), max(aspect, FOCAL_SIGMA_PX),
                     SKEW_SIGMA, s["cx"], s["cy"], s["k1"], s["k2"], s["p1"], s["p2"]])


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
    cal = None if opts.refine_intrinsics else cal3ds2(data.intrinsics)
    return NoiseModels(pixel, rigid, tilt, yaw, drift, cal)


def build_graph(prep: Prepared, values, robust: bool):
    """The factor graph; ``values`` gives the keys present and the yaw-prior gravity axis."""
    data, ref = prep.data, prep.data.reference
    noise = gtsam.noiseModel
    g = gtsam.NonlinearFactorGraph()
    if prep.options.refine_intrinsics:
        g.add(gtsam.PriorFactorCal3DS2(cal_key(), cal3ds2(data.intrinsics), noise.Gaussian.Information(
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
    R_lc = values.atPose3(cam_key(ref)).rotation().matrix()
    gc = R_lc.T @ np.array([0.0, 1.0, 0.0])
    info = np.zeros((6, 6))
    info[:3, :3] = np.outer(gc, gc) / np.radians(opts.yaw_sigma_deg) ** 2 + 1e-6 * np.eye(3)
    info[3:, 3:] = 1e-6 * np.eye(3)
    return gtsam.noiseModel.Gaussian.Information(info)


def add_capture_factors(g, prep: Prepared, values, i: int, models: NoiseModels,
                        previous: int | None = None) -> None:
    """Reprojection of every board, rigid-rotation link, attitude, yaw and drift of capture i."""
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
                g.add(gtsam_unstable.ProjectionFactorPPPCCal3DS2(
                    prep.corners[n][i, k], model, pose_key, W, point_key(b, k), cal_key()))
            else:
                g.add(gtsam_unstable.ProjectionFactorPPPCal3DS2(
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


def optimize(graph, values):
    """Batch Powell's dogleg: LM crawled (40-80 iterations) along the weak common mode of the
    camera's yaw about the boards coupled with the intrinsics; dogleg needs ~15 (measured).
    Dogleg does not damp: on a nearly singular system it throws, and damped LM takes over."""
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
