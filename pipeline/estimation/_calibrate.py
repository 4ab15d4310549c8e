"""Intrinsic calibration from images of a checkerboard (Zhang's method through OpenCV).

``calibrate_images`` detects the board in each image and runs ``cv2.calibrateCameraExtended``,
which also returns the one-sigma of every intrinsic: these become the Cal3DS2 prior of the
graph (``CaptureData.intrinsics_sigma``), so the monitoring frames at 9.75 m, which barely see
focal length and principal point, refine them only within what the calibration allows.

A printed sheet is never quite flat: a 0.5 mm bow biased fx by 2% (8 sigma) in a flat fit. So
the board's shape is also released (``cv2.calibrateCameraROExtended``, Strobl & Hirzinger 2011)
and kept when an F-test says the shape explains the residuals (``BOARD_RELEASE_P``); on a flat
board the flat fit stays, with its smaller principal-point sigma.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import stats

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
# The board's shape is released when the flat fit's residuals are this unlikely (F-test of the
# 3N - 7 released coordinates of N corners): a flat board stays flat but for 1 calibration in 1000.
BOARD_RELEASE_P = 1e-3
MIN_RELEASE_VIEWS = 4          # fewer views cannot tell the board's shape from its poses
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


@dataclass(frozen=True)
class Calibration:
    """Intrinsics, their one-sigma (fx, fy, cx, cy, k1, k2, p1, p2, k3), RMS, images used."""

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
    board_released: bool = False
    board_bow_mm: float = 0.0


def _calibrate(corners_px, cols, rows, square_mm, image_size, flags,
               release: bool | None = None) -> _Fit:
    """The flat-board fit, or the released-board fit when ``release_board`` prefers it
    (``release``: True or False to force one)."""
    obj = board_points_mm(cols, rows, square_mm).astype(np.float32)
    objs = [obj] * len(corners_px)
    imgs = [c.reshape(-1, 1, 2).astype(np.float32) for c in corners_px]
    flat = _fit(cv2.calibrateCameraExtended(objs, imgs, image_size, None, None, flags=flags))
    if release is False or len(corners_px) < MIN_RELEASE_VIEWS or len(obj) < 4:
        return flat
    try:
        out = cv2.calibrateCameraROExtended(objs, imgs, image_size, cols - 1, None, None,
                                            flags=flags)
    except cv2.error:
        return flat
    released = _fit(out[:5] + out[6:7])
    if release is None and not release_board(flat.rms_px, released.rms_px, len(obj),
                                             len(corners_px), flags):
        return flat
    new_obj = np.asarray(out[5], float).reshape(-1, 3)
    return _Fit(released.intrinsics, released.sigma, released.rms_px, released.rvecs, True,
                float(np.max(np.abs(new_obj[:, 2]))))


def _fit(out) -> _Fit:
    """(rms, K, dist, rvecs, tvecs, std_intrinsics) of an OpenCV calibration as a _Fit."""
    rms, K, dist, rvecs, _, std_in = out[:6]
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    sigma = {n: float(s) for n, s in zip(names, std_in.ravel()[: len(names)])}
    intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                      tuple(float(x) for x in dist.ravel()[:5]))
    return _Fit(intr, sigma, float(rms), list(rvecs))


def release_board(rms_flat_px: float, rms_released_px: float, corners: int, views: int,
                  flags: int = 0) -> bool:
    """F-test: does releasing the board's 3N - 7 coordinates explain the flat fit's residuals
    better than noise would (p < BOARD_RELEASE_P)? OpenCV's RMS is per corner (2-D error), so
    a fit's squared residual sum is RMS^2 * corners * views over 2 * corners * views numbers."""
    n_obs = 2 * corners * views
    intrinsics = 9 - sum(bool(flags & f) for f in (cv2.CALIB_FIX_K3, cv2.CALIB_FIX_K2,
                                                   cv2.CALIB_FIX_K1))
    extra = 3 * corners - 7
    dof = n_obs - intrinsics - 6 * views - extra
    if dof <= 0 or not rms_released_px < rms_flat_px:
        return False
    rss_flat, rss_rel = (r ** 2 * corners * views for r in (rms_flat_px, rms_released_px))
    f_stat = ((rss_flat - rss_rel) / extra) / max(rss_rel / dof, 1e-300)
    return bool(stats.f.sf(f_stat, extra, dof) < BOARD_RELEASE_P)


def calibrate_images(folder: str | Path, cols: int, rows: int, square_mm: float = 1.0,
                     flags: int = 0,
                     prepare: Callable[[np.ndarray], np.ndarray] | None = None,
                     release: bool | None = None) -> Calibration:
    """Calibrate from every image in ``folder``; images without the board are listed as rejected.

    ``flags`` go to OpenCV (``cv2.CALIB_FIX_K3`` for a narrow lens: there k3 only trades off
    against k2, e.g. k3 = 367 with k2 = -4.8 on the simulator's 14° field of view). ``prepare``
    turns each image into the one corners are found on (a colour camera's mosaic into its
    luminance, same size). ``release``: None lets ``release_board`` decide whether the board's
    shape is estimated, True or False forces it."""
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
                       fit.board_released, fit.board_bow_mm)
