"""Checkerboard detection in a search window: sub-pixel corners in the contract's canonical order.

Pure functions on arrays (no I/O). ``detect_target`` finds one board in one window with
``cv2.findChessboardCornersSB`` (never the classic detector), orders the corners so that, as
seen from the camera, the ``cols`` direction points right and the ``rows`` direction down
(index = row * cols + col), drops corners that disagree with the board's homography, and
recovers a partly hidden board's visible corners when a position prediction names them.
Board geometry (canonical order, homography) is in :mod:`pipeline.detection._board`, tracking
over frames in :mod:`pipeline.detection._track`, burst averaging in
:mod:`pipeline.detection._burst`; see docs/detection.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.core import FrameStatus, Window
from pipeline.detection._board import (
    apply_homography,
    canonical_grid,
    fill_grid,
    fit_homography,
    grid_indices,
    outer_ring_alternates,
    square_size_px,
)
from pipeline.detection._refine import refine_grid

SB_FLAGS = cv2.CALIB_CB_ACCURACY   # SB's own sub-pixel mode (2× upsampling): used without refine
SB_LOCATE_FLAGS = 0                # fast SB, then refine_grid (more accurate than ACCURACY)
SB_RETRY_FLAGS = cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE
MIN_RANGE_DN = 16.0     # a window whose 1st–99th percentile spread is below this holds no board
DROP_MIN_PX = 0.1       # a corner is dropped beyond max(this, DROP_K_MAD robust sigmas) ...
DROP_K_MAD = 5.0        # ... of the board's homography residuals (SB extrapolates hidden corners)
MIN_PARTIAL_CORNERS = 6  # fewer trustworthy corners than this: the target is missing
PLACE_MAX_SQ = 0.35     # a sub-grid is placed only if it lies within this many squares of the prediction
PLACE_MARGIN_SQ = 0.3   # ... and every other placement is worse by at least this many squares

MAD_TO_SIGMA = 1.4826

@dataclass(frozen=True)
class TargetSpec:
    """One configured target: ``cols`` × ``rows`` inner corners, ROI in the reference capture."""

    name: str
    cols: int
    rows: int
    square_mm: float
    roi: Window | None = None
    role: str = "moving"

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows


@dataclass
class TargetDetection:
    """One target in one frame: corners (K, 2) canonical order, NaN where not found."""

    corners_px: np.ndarray
    status: FrameStatus
    residual_px: float              # RMS residual of a homography fit of the found corners
    window: Window                  # the search window finally used
    H_px_sq: np.ndarray | None = field(default=None, repr=False)  # board squares -> px

    def filled_px(self, cols: int, rows: int) -> np.ndarray | None:
        """All K corners through the board's homography (for prediction and masks, not output)."""
        if self.H_px_sq is None:
            return fill_grid(self.corners_px, cols, rows)
        return apply_homography(self.H_px_sq, grid_indices(cols, rows))

    @property
    def n_found(self) -> int:
        return int(np.isfinite(self.corners_px[:, 0]).sum())

    @property
    def usable(self) -> bool:
        return self.status in (FrameStatus.OK, FrameStatus.PARTIAL)


def missing(spec: TargetSpec, window: Window, status: FrameStatus = FrameStatus.MISSING):
    """A detection with every corner NaN (never the previous value)."""
    return TargetDetection(np.full((spec.n_corners, 2), np.nan), status, float("nan"), window)


def clip_window(window: Window, image_shape: tuple[int, ...]) -> Window:
    """The window clipped to the image (may become empty)."""
    h, w = image_shape[:2]
    x0, y0, x1, y1 = (int(np.rint(v)) for v in window)
    return max(x0, 0), max(y0, 0), min(max(x1, 0), w), min(max(y1, 0), h)


def box_around(points_px: np.ndarray, pad_px: float, image_shape: tuple[int, ...]) -> Window:
    """Bounding box of the finite points grown by ``pad_px``, clipped to the image."""
    p = points_px[np.isfinite(points_px[:, 0])]
    lo, hi = p.min(0) - pad_px, p.max(0) + pad_px
    return clip_window((np.floor(lo[0]), np.floor(lo[1]), np.ceil(hi[0]) + 1, np.ceil(hi[1]) + 1),
                       image_shape)


def has_contrast(patch: np.ndarray) -> bool:
    """False for flat (black, saturated, empty) patches, which cannot hold a board: skip SB."""
    sub = patch[::4, ::4]
    if sub.size < 16:
        return False
    lo, hi = np.percentile(sub, (1, 99))
    return bool(hi - lo >= MIN_RANGE_DN)


def as_gray8(image: np.ndarray) -> np.ndarray:
    """8-bit grayscale of a uint8 frame or a 10-, 12- or 16-bit one in uint16 (SB needs 8 bits).

    A uint16 frame is shifted by its used bits, so Mono12 (0–4095) keeps its contrast."""
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        shift = max(int(image.max()).bit_length() - 8, 0)
        return (image >> shift).astype(np.uint8)
    return np.clip(image, 0, 255).astype(np.uint8)


def find_grid(
    image: np.ndarray, window: Window, pattern: tuple[int, int], mask_boxes=(), *,
    flags: int = SB_FLAGS, larger: bool = False, scale: float = 1.0,
) -> np.ndarray | None:
    """SB inside ``window`` with ``mask_boxes`` painted flat: grid (r, c, 2) in image px, or None.

    With ``larger`` the pattern is a minimum and the largest visible grid is returned; with
    ``scale`` < 1 SB runs on a downscaled copy (a fraction of the time; corners to ~0.06 px).
    """
    x0, y0, x1, y1 = window
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None
    crop = image[y0:y1, x0:x1]
    if not has_contrast(crop):
        return None
    crop = np.ascontiguousarray(crop)
    masked = False
    for mx0, my0, mx1, my1 in mask_boxes:
        ax0, ay0 = max(mx0 - x0, 0), max(my0 - y0, 0)
        ax1, ay1 = min(mx1 - x0, x1 - x0), min(my1 - y0, y1 - y0)
        if ax1 > ax0 and ay1 > ay0:
            if not masked:
                crop, masked = crop.copy(), True
            crop[ay0:ay1, ax0:ax1] = np.median(crop[::4, ::4])
    if scale != 1.0:
        crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    if larger:
        ok, corners, meta = cv2.findChessboardCornersSBWithMeta(crop, pattern, flags | cv2.CALIB_CB_LARGER)
        shape = meta.shape[:2] if ok else None
    else:
        ok, corners = cv2.findChessboardCornersSB(crop, pattern, flags=flags)
        shape = (pattern[1], pattern[0])
    if not ok or corners is None or len(corners) != shape[0] * shape[1]:
        return None
    grid = corners.reshape(shape[0], shape[1], 2).astype(np.float64)
    return (grid + 0.5) / scale - 0.5 + [x0, y0]           # pixel centres at integers


def drop_threshold_px(residual_px: np.ndarray) -> float:
    """Residual beyond which a corner is not trusted: robust to the board's own noise level."""
    r = residual_px[np.isfinite(residual_px)]
    med = float(np.median(r)) if r.size else 0.0
    return max(DROP_MIN_PX, DROP_K_MAD * MAD_TO_SIGMA * med)


def validated(corners_px: np.ndarray, spec: TargetSpec, window: Window) -> TargetDetection:
    """Drop corners off the board's homography; OK if none dropped, PARTIAL if enough remain.

    The worst corner is tested against a homography fitted without it (so that it cannot pull
    the fit towards itself), repeatedly while it fails. The residuals' median stands for their
    scale (a half-normal's median is 0.67 σ, so 5 × 1.48 × median is about 5 σ).
    """
    out = np.asarray(corners_px, dtype=float).copy()
    H, res = fit_homography(out, spec.cols, spec.rows)
    while H is not None and np.isfinite(res).sum() > MIN_PARTIAL_CORNERS:
        worst = int(np.nanargmax(res))
        without = out.copy()
        without[worst] = np.nan
        H_wo, res_wo = fit_homography(without, spec.cols, spec.rows)
        if H_wo is None:
            break
        loo = float(np.linalg.norm(apply_homography(H_wo, grid_indices(spec.cols, spec.rows)[[worst]])
                                   - out[worst]))
        if loo <= drop_threshold_px(res_wo):
            break
        out, H, res = without, H_wo, res_wo
    if H is None:
        return missing(spec, window)
    keep = res <= drop_threshold_px(res)
    if keep.sum() < MIN_PARTIAL_CORNERS:
        return missing(spec, window)
    out[~keep] = np.nan
    status = FrameStatus.OK if keep.all() else FrameStatus.PARTIAL
    return TargetDetection(out, status, float(np.sqrt(np.mean(res[keep] ** 2))), window, H)


def place_subgrid(sub: np.ndarray, predicted_px: np.ndarray, cols: int, rows: int) -> np.ndarray | None:
    """Corners (K, 2) with a canonical sub-grid (r, c, 2) put at the indices the prediction names.

    Every placement of the sub-grid inside the board is compared with the predicted corners;
    the best is kept only if it is close and unambiguous (else None: indices unknown).
    """
    r, c = sub.shape[:2]
    if r > rows or c > cols:
        return None
    pred = predicted_px.reshape(rows, cols, 2)
    sq = square_size_px(predicted_px, cols, rows)
    errs = {}
    for dr in range(rows - r + 1):
        for dc in range(cols - c + 1):
            d = np.linalg.norm(sub - pred[dr:dr + r, dc:dc + c], axis=2)
            errs[(dr, dc)] = float(np.sqrt(np.nanmean(d**2)))
    ranked = sorted(errs, key=errs.get)
    best = errs[ranked[0]]
    if not np.isfinite(best) or best > PLACE_MAX_SQ * sq:
        return None
    if len(ranked) > 1 and errs[ranked[1]] - best < PLACE_MARGIN_SQ * sq:
        return None
    dr, dc = ranked[0]
    out = np.full((rows, cols, 2), np.nan)
    out[dr:dr + r, dc:dc + c] = sub
    return out.reshape(-1, 2)


def detect_target(
    image: np.ndarray, spec: TargetSpec, window: Window, mask_boxes=(), *,
    predicted_px: np.ndarray | None = None, refine: bool = True, retry: bool = False,
    locate_scale: float = 1.0,
) -> TargetDetection:
    """Find ``spec``'s board inside ``window`` (other boards masked): a TargetDetection.

    The full pattern first: fast SB then :func:`refine_grid` (or, with ``refine=False``, SB with
    CALIB_CB_ACCURACY), with ``retry`` again with EXHAUSTIVE and NORMALIZE (slow on failure);
    corners off the board's homography are dropped (PARTIAL). A grid whose outer ring of squares
    is not a checker pattern on every side is not the board (SB shifted it by a row onto the
    board's edge): SB's slow modes are tried once (a board is there, so they are not slow),
    and if they fail too the full pattern counts as not found. If the full pattern is not found and ``predicted_px`` (K, 2) gives the expected
    corners, the largest visible sub-grid is placed at the indices the prediction names
    (PARTIAL); otherwise MISSING. ``locate_scale`` < 1 first locates the board on a downscaled
    copy (the refinement needs only ~0.1 px).
    """
    gray = as_gray8(image)
    window = clip_window(window, gray.shape)
    pattern = (spec.cols, spec.rows)
    first = SB_LOCATE_FLAGS if refine else SB_FLAGS
    attempts = [(first, locate_scale)] if refine and locate_scale < 1.0 else []
    attempts += [(first, 1.0)] + ([(SB_RETRY_FLAGS, 1.0)] if retry else [])
    det = None
    while attempts:
        flags, scale = attempts.pop(0)
        grid = find_grid(gray, window, pattern, mask_boxes, flags=flags, scale=scale)
        if grid is None:
            continue
        grid = canonical_grid(grid, allow_transpose=False)
        fine = refine_grid(image, grid) if refine else grid     # full bit depth for the fit
        det = validated(fine.reshape(-1, 2), spec, window)
        if not det.usable or outer_ring_alternates(gray, det.H_px_sq, spec.cols, spec.rows):
            break
        det = missing(spec, window)     # a grid on the board's edge, not its inner corners: ...
        attempts = [] if flags == SB_RETRY_FLAGS else [(SB_RETRY_FLAGS, 1.0)]   # ... slow SB
    if det is not None and (det.usable or predicted_px is None):
        return det
    if predicted_px is None or not np.isfinite(predicted_px).all():
        return missing(spec, window)
    sub = find_grid(gray, window, (3, 3), mask_boxes, flags=first, larger=True)
    if sub is None:
        return missing(spec, window)
    sub = canonical_grid(sub, allow_transpose=True)
    expected_sq = square_size_px(predicted_px, spec.cols, spec.rows)
    if not abs(square_size_px(sub.reshape(-1, 2), sub.shape[1], sub.shape[0]) / expected_sq - 1) < 0.25:
        return missing(spec, window)                     # not this board's squares
    placed = place_subgrid(refine_grid(image, sub) if refine else sub, predicted_px,
                           spec.cols, spec.rows)
    return missing(spec, window) if placed is None else validated(placed, spec, window)
