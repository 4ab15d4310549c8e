"""Intrinsic calibration from images of a checkerboard (Zhang's method through OpenCV).

``calibrate_images`` detects the board in each image and runs ``cv2.calibrateCameraExtended``,
which also returns the one-sigma of every intrinsic: these become the Cal3DS2 prior of the
graph (``CaptureData.intrinsics_sigma``), so the monitoring frames at 9.75 m, which barely see
focal length and principal point, refine them only within what the calibration allows.

A printed sheet is never quite flat: a 0.5 mm bow biased fx by 2% (8 sigma) in a flat fit. So
the board's shape is fitted too, in two steps, each kept only when an F-test says it explains the
residuals (``BOARD_RELEASE_P``): first a quadric sheet (``quadric_fit``: three heights, a bow
in x, in y and a twist, with the intrinsics and poses), then every corner free
(``cv2.calibrateCameraROExtended``, Strobl & Hirzinger 2011) over the quadric. The quadric comes
first because the free corners trade the principal point against the sheet's shape: on the
simulator's narrow 9-view calibrations they left cx, cy 20-95 px off (sigma 40-70), the quadric
5-16 px (sigma 8). On a flat board the flat fit stays, with its small principal-point sigma.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import optimize, stats

from pipeline.core import Intrinsics, board_points_mm

SUBPIX_WINDOW = (11, 11)
# A calibration is weak when it misses any of these (docs/estimation.md "Calibration at import"):
MIN_VIEWS = 8                  # usable images
MAX_RMS_PX = 1.0               # reprojection RMS
MIN_COVERAGE = 0.25            # share of the frame inside the union of the boards' corner hulls
COVERAGE_SCALE = 16            # the union is rasterized at 1/16 of the frame's resolution
MIN_TILT_SPREAD_DEG = 10.0     # median angle between the board normals of two views
# ... and then its sigmas are multiplied by CALIBRATION_INFLATION per problem found, and raised
# to at least the floor of each problem found (fx, fy relative to the focal length; the rest
# absolute: px, unitless). Views all at one attitude leave the focal length undetermined (seen:
# 51% and 76% off with a sigma of 0.1%), hence its floor of half the focal length.
CALIBRATION_INFLATION = 3.0
_WEAK = {"fx": 0.01, "fy": 0.01, "cx": 10.0, "cy": 10.0, "k1": 0.05, "k2": 0.5, "p1": 1e-3,
         "p2": 1e-3}
WEAK_SIGMA_FLOOR = {"views": _WEAK, "rms": _WEAK, "coverage": _WEAK,
                    "tilt": {**_WEAK, "fx": 0.5, "fy": 0.5, "cx": 50.0, "cy": 50.0}}
# The board's shape is released when the simpler fit's residuals are this unlikely (F-test of
# the released parameters: 3 quadric heights over the flat board, then 3N - 10 free coordinates
# of N corners over the quadric): a flat board stays flat but for 1 calibration in 1000.
BOARD_RELEASE_P = 1e-3
QUADRIC_HEIGHTS = 3            # x², xy, y² over the board's half-diagonal: a bow in x, y, a twist
MIN_RELEASE_VIEWS = 4          # fewer views cannot tell the board's shape from its poses
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


@dataclass(frozen=True)
class Calibration:
    """Intrinsics, their one-sigma (fx, fy, cx, cy, k1, k2, p1, p2, k3, and ``aspect``, the
    one-sigma of fx - fy, when the fit's covariance gives it), RMS, images used."""

    intrinsics: Intrinsics
    sigma: dict[str, float]
    rms_px: float
    image_size: tuple[int, int]
    used: tuple[str, ...]
    rejected: tuple[str, ...]
    coverage: float = float("nan")          # share of the frame the boards' corners span
    tilt_spread_deg: float = float("nan")   # median angle between two views' board normals
    board_released: bool = False            # the board's shape was estimated (not flat)
    board_bow_mm: float = 0.0               # largest out-of-plane corner of the estimated shape
    board_model: str = "flat"               # "flat", "quadric" or "points" (every corner free)


def coverage_fraction(corners_px: list[np.ndarray], image_size: tuple[int, int]) -> float:
    """Share of the frame (width, height) inside the union of the views' corner hulls: where the
    calibration saw the lens; distortion outside it is extrapolated."""
    width, height = image_size
    mask = np.zeros((-(-height // COVERAGE_SCALE), -(-width // COVERAGE_SCALE)), np.uint8)
    for c in corners_px:
        hull = cv2.convexHull(np.round(np.asarray(c) / COVERAGE_SCALE).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1)
    return float(mask.mean())


def tilt_spread_deg(rvecs: list[np.ndarray]) -> float:
    """Median angle (deg) between the board normals (camera frame) of two views: near 0 when every
    photograph shows the board at the same attitude, which leaves the focal length undetermined."""
    normals = np.array([cv2.Rodrigues(np.asarray(r, float))[0][:, 2] for r in rvecs])
    if len(normals) < 2:
        return 0.0
    cos = np.clip(normals @ normals.T, -1.0, 1.0)
    i, j = np.triu_indices(len(normals), k=1)
    return float(np.degrees(np.median(np.arccos(cos[i, j]))))


def calibration_problems(cal: Calibration) -> dict[str, str]:
    """What makes a calibration weak: {kind: short phrase} (kinds of WEAK_SIGMA_FLOOR); {} when
    it is sound."""
    problems = {}
    if len(cal.used) < MIN_VIEWS:
        problems["views"] = f"{len(cal.used)} usable images (need {MIN_VIEWS})"
    if not cal.rms_px <= MAX_RMS_PX:
        problems["rms"] = f"RMS {cal.rms_px:.2f} px (over {MAX_RMS_PX:g} px)"
    if not cal.coverage >= MIN_COVERAGE:
        problems["coverage"] = (f"boards cover {cal.coverage:.0%} of the frame "
                                f"(need {MIN_COVERAGE:.0%})")
    if not cal.tilt_spread_deg >= MIN_TILT_SPREAD_DEG:
        problems["tilt"] = (f"views tilted only {cal.tilt_spread_deg:.1f} deg apart "
                            f"(need {MIN_TILT_SPREAD_DEG:g})")
    return problems


def inflated_sigma(sigma: dict[str, float], intr: Intrinsics,
                   problems: Iterable[str]) -> dict[str, float]:
    """The sigmas stored for a calibration with these problem kinds: CALIBRATION_INFLATION per
    problem, at least each problem's WEAK_SIGMA_FLOOR (fx, fy: that share of the focal length).
    A sound calibration (no problem) keeps its own."""
    kinds = list(problems)
    if not kinds:
        return dict(sigma)
    # a weak calibration's fx - fy is no better known than fx and fy: drop its own sigma
    sigma = {k: v for k, v in sigma.items() if k != "aspect"}
    scale = {"fx": intr.fx, "fy": intr.fy}
    factor = CALIBRATION_INFLATION ** len(kinds)
    floor = {k: max(WEAK_SIGMA_FLOOR[kind].get(k, 0.0) for kind in kinds) * scale.get(k, 1.0)
             for k in sigma}
    return {k: max(v * factor, floor[k]) for k, v in sigma.items()}


def find_corners(gray: np.ndarray, cols: int, rows: int) -> np.ndarray | None:
    """Inner corners (N, 2) of a board on a *calibration* image (board fills the view).

    Classic detector + cornerSubPix as in OpenCV's sample; calibration images always show
    the board, so the classic detector's slow path on empty frames does not arise here.
    """
    ok, pts = cv2.findChessboardCorners(gray, (cols, rows),
                                        cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        ok, pts = cv2.findChessboardCornersSB(gray, (cols, rows), cv2.CALIB_CB_ACCURACY)
        return pts.reshape(-1, 2) if ok else None
    pts = cv2.cornerSubPix(gray, pts, SUBPIX_WINDOW, (-1, -1), SUBPIX_CRITERIA)
    return pts.reshape(-1, 2)


def calibrate_corners(
    corners_px: list[np.ndarray], cols: int, rows: int, square_mm: float,
    image_size: tuple[int, int], flags: int = 0,
) -> tuple[Intrinsics, dict[str, float], float]:
    """Zhang calibration from per-image corners: intrinsics, their sigmas and RMS (px)."""
    fit = _calibrate(corners_px, cols, rows, square_mm, image_size, flags)
    return fit.intrinsics, fit.sigma, fit.rms_px


@dataclass(frozen=True)
class _Fit:
    intrinsics: Intrinsics
    sigma: dict[str, float]
    rms_px: float
    rvecs: list
    board_model: str = "flat"
    board_bow_mm: float = 0.0
    tvecs: list | None = None

    @property
    def board_released(self) -> bool:
        return self.board_model != "flat"


def _calibrate(corners_px, cols, rows, square_mm, image_size, flags,
               release: bool | str | None = None) -> _Fit:
    """The flat fit, then the quadric sheet and the free corners when ``release_board`` prefers
    each over the one before (``release``: False for the flat fit, "quadric" or "points" (or
    True) to force one)."""
    obj = board_points_mm(cols, rows, square_mm).astype(np.float32)
    objs = [obj] * len(corners_px)
    imgs = [c.reshape(-1, 1, 2).astype(np.float32) for c in corners_px]
    flat = _fit(cv2.calibrateCameraExtended(objs, imgs, image_size, None, None, flags=flags))
    if release is False or len(corners_px) < MIN_RELEASE_VIEWS or len(obj) < 4:
        return flat
    corners, views = len(obj), len(corners_px)
    quad = quadric_fit(corners_px, obj, flat, flags)
    if quad is not None and release is None and not release_board(
            flat.rms_px, quad.rms_px, corners, views, flags, extra=QUADRIC_HEIGHTS, released=0):
        quad = None
    if release == "quadric":
        return quad or flat
    before = quad or flat
    try:
        out = cv2.calibrateCameraROExtended(objs, imgs, image_size, cols - 1, None, None,
                                            flags=flags)
    except cv2.error:
        return before
    released = _fit(out[:5] + out[6:7])
    if release is None and not release_board(
            before.rms_px, released.rms_px, corners, views, flags,
            extra=3 * corners - 7 - (QUADRIC_HEIGHTS if quad else 0),
            released=QUADRIC_HEIGHTS if quad else 0):
        return before
    new_obj = np.asarray(out[5], float).reshape(-1, 3)
    return _Fit(released.intrinsics, released.sigma, released.rms_px, released.rvecs, "points",
                float(np.max(np.abs(new_obj[:, 2]))))


_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_FIXED_BY = {"k1": cv2.CALIB_FIX_K1, "k2": cv2.CALIB_FIX_K2, "k3": cv2.CALIB_FIX_K3,
             "p1": cv2.CALIB_ZERO_TANGENT_DIST, "p2": cv2.CALIB_ZERO_TANGENT_DIST}
# flags quadric_fit reproduces; with any other (a fixed aspect, a fixed principal point...) the
# quadric sheet is not tried
_QUADRIC_FLAGS = cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST


def quadric_fit(corners_px: list[np.ndarray], obj_mm: np.ndarray, start: _Fit,
                flags: int = 0) -> _Fit | None:
    """Zhang's fit with the sheet a quadric: corner depth z = h1 x̂² + h2 x̂ŷ + h3 ŷ² (mm; x̂, ŷ the
    corner's position over the board's half-diagonal from its centre), jointly with the
    intrinsics and every view's pose, from the flat fit ``start`` (Levenberg-Marquardt, analytic
    Jacobian through cv2.projectPoints). Sigmas from the fit's covariance s²(JᵀJ)⁻¹, marginal over
    the poses and heights. None when ``flags`` hold what it does not reproduce, or it fails."""
    if flags & ~_QUADRIC_FLAGS or start.tvecs is None:
        return None
    obj = np.asarray(obj_mm, float)
    centre = obj[:, :2].mean(axis=0)
    half = float(np.max(np.linalg.norm(obj[:, :2] - centre, axis=1)))
    xy = (obj[:, :2] - centre) / half
    shape = np.stack([xy[:, 0] ** 2, xy[:, 0] * xy[:, 1], xy[:, 1] ** 2], axis=1)   # (N, 3)
    free = np.array([not (flags & _FIXED_BY.get(n, 0)) for n in _NAMES])
    views, n = len(corners_px), len(obj)
    i0 = start.intrinsics
    x0 = np.concatenate([np.array([i0.fx, i0.fy, i0.cx, i0.cy, *i0.dist[:5]])[free],
                         np.ravel([np.r_[np.ravel(r), np.ravel(t)]
                                   for r, t in zip(start.rvecs, start.tvecs)]),
                         np.zeros(QUADRIC_HEIGHTS)])
    n_in = int(free.sum())
    uv = np.concatenate([np.asarray(c, float).reshape(-1, 2) for c in corners_px]).ravel()

    def unpack(x):
        values = np.array([i0.fx, i0.fy, i0.cx, i0.cy, *i0.dist[:5]])
        values[free] = x[:n_in]                 # a fixed term keeps the flat fit's value
        K = np.array([[values[0], 0.0, values[2]], [0.0, values[1], values[3]], [0.0, 0.0, 1.0]])
        poses = x[n_in:n_in + 6 * views].reshape(views, 6)
        heights = x[n_in + 6 * views:]
        board = obj.copy()
        board[:, 2] = shape @ heights
        return values, K, poses, heights, board

    def project(x):
        values, K, poses, _, board = unpack(x)
        dist = values[4:9]
        pred = np.empty((views, n, 2))
        jac = np.zeros((views * n * 2, len(x)))
        for v in range(views):
            p, d = cv2.projectPoints(board, poses[v, :3], poses[v, 3:], K, dist)
            pred[v] = p.reshape(-1, 2)
            rows = slice(2 * n * v, 2 * n * (v + 1))
            # cv2 columns: rvec 3, tvec 3, fx fy, cx cy, k1 k2 p1 p2 k3
            jac[rows, :n_in] = d[:, 6:15][:, free]
            jac[rows, n_in + 6 * v:n_in + 6 * v + 6] = d[:, 0:6]
            R = cv2.Rodrigues(poses[v, :3])[0]
            d_t = d[:, 3:6].reshape(n, 2, 3)
            jac[rows, n_in + 6 * views:] = np.einsum("nij,j,nk->nik", d_t, R[:, 2],
                                                     shape).reshape(2 * n, QUADRIC_HEIGHTS)
        return pred.ravel() - uv, jac

    cache: dict[bytes, tuple] = {}

    def evaluated(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = project(x)
        return cache[key]

    try:
        sol = optimize.least_squares(lambda x: evaluated(x)[0], x0, jac=lambda x: evaluated(x)[1],
                                     method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12,
                                     max_nfev=200)
    except (ValueError, np.linalg.LinAlgError, cv2.error):
        return None
    residual, J = project(sol.x)
    dof = residual.size - sol.x.size
    if not sol.success or dof <= 0 or not np.all(np.isfinite(residual)):
        return None
    s2 = float(residual @ residual) / dof
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    values, _, poses, _, board = unpack(sol.x)
    sd = np.zeros(len(_NAMES))
    sd[free] = np.sqrt(np.clip(np.diag(cov)[:n_in], 0.0, None))
    intr = Intrinsics(*(float(v) for v in values[:4]), tuple(float(v) for v in values[4:9]))
    rms = float(np.sqrt(np.mean(residual.reshape(-1, 2) ** 2) * 2))
    sigma = dict(zip(_NAMES, (float(v) for v in sd)))
    # fx and fy are nearly one number (correlation ~0.97): their difference is known far better
    # than either, and the graph carries it as such (intrinsics_sigma.aspect)
    sigma["aspect"] = float(np.sqrt(max(cov[0, 0] + cov[1, 1] - 2.0 * cov[0, 1], 0.0)))
    return _Fit(intr, sigma, rms,
                [p[:3].reshape(3, 1) for p in poses], "quadric",
                float(np.ptp(board[:, 2])), [p[3:].reshape(3, 1) for p in poses])


def _fit(out) -> _Fit:
    """(rms, K, dist, rvecs, tvecs, std_intrinsics) of an OpenCV calibration as a _Fit."""
    rms, K, dist, rvecs, tvecs, std_in = out[:6]
    sigma = {n: float(s) for n, s in zip(_NAMES, std_in.ravel()[: len(_NAMES)])}
    intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                      tuple(float(x) for x in dist.ravel()[:5]))
    return _Fit(intr, sigma, float(rms), list(rvecs), tvecs=list(tvecs))


def release_board(rms_simple_px: float, rms_released_px: float, corners: int, views: int,
                  flags: int = 0, extra: int | None = None, released: int = 0) -> bool:
    """F-test: do the ``extra`` parameters of the richer sheet (default: the 3N - 7 free
    coordinates over a flat board) explain the simpler fit's residuals better than noise would
    (p < BOARD_RELEASE_P)? ``released``: sheet parameters the simpler fit already has. OpenCV's
    RMS is per corner (2-D error), so a fit's squared residual sum is RMS^2 * corners * views
    over 2 * corners * views numbers."""
    n_obs = 2 * corners * views
    intrinsics = 9 - sum(bool(flags & f) for f in (cv2.CALIB_FIX_K3, cv2.CALIB_FIX_K2,
                                                   cv2.CALIB_FIX_K1))
    extra = 3 * corners - 7 if extra is None else extra
    dof = n_obs - intrinsics - 6 * views - released - extra
    if dof <= 0 or not rms_released_px < rms_simple_px:
        return False
    rss_flat, rss_rel = (r ** 2 * corners * views for r in (rms_simple_px, rms_released_px))
    f_stat = ((rss_flat - rss_rel) / extra) / max(rss_rel / dof, 1e-300)
    return bool(stats.f.sf(f_stat, extra, dof) < BOARD_RELEASE_P)


def calibrate_images(folder: str | Path, cols: int, rows: int, square_mm: float = 1.0,
                     flags: int = 0,
                     prepare: Callable[[np.ndarray], np.ndarray] | None = None,
                     release: bool | str | None = None) -> Calibration:
    """Calibrate from every image in ``folder``; images without the board are listed as rejected.

    ``flags`` go to OpenCV (``cv2.CALIB_FIX_K3`` for a narrow lens: there k3 only trades off
    against k2, e.g. k3 = 367 with k2 = -4.8 on the simulator's 14° field of view). ``prepare``
    turns each image into the one corners are found on (a colour camera's mosaic into its
    luminance, same size). ``release``: None lets ``release_board`` decide whether the board's
    shape is estimated (a quadric sheet, then every corner free), False keeps it flat, "quadric"
    or "points" (True) forces that shape."""
    paths = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    corners, used, rejected, size = [], [], [], None
    for path in paths:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            rejected.append(path.name)
            continue
        size = size or (gray.shape[1], gray.shape[0])
        if prepare is not None:
            gray = np.clip(prepare(gray), 0, 255).astype(np.uint8)
        pts = find_corners(gray, cols, rows)
        if pts is None or (gray.shape[1], gray.shape[0]) != size:
            rejected.append(path.name)
            continue
        corners.append(pts)
        used.append(path.name)
    if len(corners) < 3:
        raise ValueError(f"board {cols}x{rows} found in {len(corners)} of {len(paths)} images "
                         "(need at least 3, better 8 or more)")
    try:
        fit = _calibrate(corners, cols, rows, square_mm, size, flags, release)
    except cv2.error as exc:
        raise ValueError(f"OpenCV could not calibrate from {len(corners)} images "
                         f"({str(exc).strip().splitlines()[-1]})") from None
    intr = fit.intrinsics
    values = [intr.fx, intr.fy, intr.cx, intr.cy, *intr.dist, *fit.sigma.values()]
    if not np.all(np.isfinite(values)) or intr.fx <= 0 or intr.fy <= 0:
        raise ValueError(f"calibration from {len(corners)} images gave no finite intrinsics")
    return Calibration(intr, fit.sigma, fit.rms_px, size, tuple(used), tuple(rejected),
                       coverage_fraction(corners, size), tilt_spread_deg(fit.rvecs),
                       fit.board_released, fit.board_bow_mm, fit.board_model)
