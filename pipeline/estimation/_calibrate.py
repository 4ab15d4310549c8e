"""Intrinsic calibration from images of a checkerboard (Zhang's method through OpenCV).

``calibrate_images`` detects the board in each image and runs ``cv2.calibrateCameraExtended``,
which also returns the one-sigma of every intrinsic: these become the Cal3DS2 prior of the
graph (``CaptureData.intrinsics_sigma``), so the monitoring frames at 9.75 m, which barely see
focal length and principal point, refine them only within what the calibration allows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.core import Intrinsics, board_points_mm

SUBPIX_WINDOW = (11, 11)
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
    obj = board_points_mm(cols, rows, square_mm).astype(np.float32)
    objs = [obj] * len(corners_px)
    imgs = [c.reshape(-1, 1, 2).astype(np.float32) for c in corners_px]
    rms, K, dist, _, _, std_in, _, _ = cv2.calibrateCameraExtended(
        objs, imgs, image_size, None, None, flags=flags)
    d = dist.ravel()[:5]
    std = std_in.ravel()
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    sigma = {n: float(s) for n, s in zip(names, std[: len(names)])}
    intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                      tuple(float(x) for x in d))
    return intr, sigma, float(rms)


def calibrate_images(folder: str | Path, cols: int, rows: int, square_mm: float = 1.0,
                     flags: int = 0,
                     prepare: Callable[[np.ndarray], np.ndarray] | None = None) -> Calibration:
    """Calibrate from every image in ``folder``; images without the board are listed as rejected.

    ``flags`` go to OpenCV (``cv2.CALIB_FIX_K3`` for a narrow lens: there k3 only trades off
    against k2, e.g. k3 = 367 with k2 = -4.8 on the simulator's 14° field of view). ``prepare``
    turns each image into the one corners are found on (a colour camera's mosaic into its
    luminance, same size)."""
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
        raise ValueError(f"{folder}: board {cols}x{rows} found in {len(corners)} images; need 3")
    intr, sigma, rms = calibrate_corners(corners, cols, rows, square_mm, size, flags)
    return Calibration(intr, sigma, rms, size, tuple(used), tuple(rejected))
