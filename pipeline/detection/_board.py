"""Board geometry in the image: the canonical corner order of the contract (index = row * cols
+ col, cols to the right and rows down as seen from the camera), the board's homography from
grid indices to pixels, the square size it implies, and whether the ring of squares around
the corners is the board's outer ring. Pure functions on arrays.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

OUTLIER_PX = 0.35       # RANSAC's second, tighter inlier threshold for the homography fit
SQUARE_SAMPLE_SQ = 0.3  # a square's level: median of a 5 × 5 lattice within ± this of its centre
RING_STEP_MIN = 0.25    # outer squares next to each other differ by at least this × the contrast ...
RING_SIDE_FAIL = 0.5    # ... or the side of the grid fails if more than this fraction of its pairs do not


def square_size_px(corners_px: np.ndarray, cols: int, rows: int) -> float:
    """Median distance between neighbouring found corners (pixels per square)."""
    g = corners_px.reshape(rows, cols, 2)
    d = np.concatenate([np.linalg.norm(np.diff(g, axis=1), axis=2).ravel(),
                        np.linalg.norm(np.diff(g, axis=0), axis=2).ravel()])
    d = d[np.isfinite(d)]
    return float(np.median(d)) if d.size else float("nan")


def canonical_grid(grid: np.ndarray, *, allow_transpose: bool) -> np.ndarray:
    """Reorder a grid (r, c, 2) so the column direction points right and the row direction down.

    Of the grid's symmetric relabelings (flips, 180°, and transposes when allowed or when the grid
    is square) keep the right-handed ones (x right, y down: a board seen from its front) and pick
    the one whose axes are closest to the image's x and y axes.
    """
    candidates = [grid, grid[::-1, ::-1], grid[:, ::-1], grid[::-1, :]]
    if allow_transpose or grid.shape[0] == grid.shape[1]:
        gt = grid.transpose(1, 0, 2)
        candidates += [gt, gt[::-1, ::-1], gt[:, ::-1], gt[::-1, :]]
    best, best_score = grid, -np.inf
    for g in candidates:
        u = np.nanmean(np.diff(g, axis=1).reshape(-1, 2), axis=0) if g.shape[1] > 1 else np.zeros(2)
        v = np.nanmean(np.diff(g, axis=0).reshape(-1, 2), axis=0) if g.shape[0] > 1 else np.zeros(2)
        if u[0] * v[1] - u[1] * v[0] <= 0:
            continue
        score = u[0] / np.linalg.norm(u) + v[1] / np.linalg.norm(v)
        if score > best_score:
            best, best_score = g, score
    return np.ascontiguousarray(best)


def canonical_order(corners_px: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """Corners (K, 2) in any order SB returns them (rows of ``cols``) -> canonical order."""
    return canonical_grid(np.asarray(corners_px, float).reshape(rows, cols, 2),
                          allow_transpose=False).reshape(-1, 2)


def grid_indices(cols: int, rows: int) -> np.ndarray:
    """Board coordinates in squares (K, 2) of the canonical corners: (col, row)."""
    rr, cc = np.mgrid[0:rows, 0:cols]
    return np.stack([cc.ravel(), rr.ravel()], 1).astype(np.float64)


def fit_homography(corners_px: np.ndarray, cols: int, rows: int) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust homography squares -> px from the found corners; (H, per-corner residual px)."""
    idx = grid_indices(cols, rows)
    ok = np.isfinite(corners_px[:, 0])
    res = np.full(len(idx), np.nan)
    if ok.sum() < 5:
        return None, res
    src, dst = idx[ok].astype(np.float32), corners_px[ok].astype(np.float32)
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 1.0)
    for threshold_px in (1.0, OUTLIER_PX):           # least squares on the inliers, then tighter
        if H is None:
            return None, res
        keep = np.linalg.norm(apply_homography(H, src) - dst, axis=1) < threshold_px
        if keep.sum() < 5:
            return None, res
        H, _ = cv2.findHomography(src[keep], dst[keep], 0)
    if H is None:
        return None, res
    res[ok] = np.linalg.norm(apply_homography(H, src) - dst, axis=1)
    return H, res


def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.c_[xy, np.ones(len(xy))] @ H.T
    return p[:, :2] / p[:, 2:3]


def fill_grid(corners_px: np.ndarray, cols: int, rows: int) -> np.ndarray | None:
    """All K corners predicted from the found ones through their homography (for search, not output)."""
    H, _ = fit_homography(corners_px, cols, rows)
    return None if H is None else apply_homography(H, grid_indices(cols, rows))


@lru_cache(maxsize=8)
def _square_samples(cols: int, rows: int) -> np.ndarray:
    """Board coordinates (rows + 1, cols + 1, 25, 2) of the 5 × 5 samples in every square."""
    t = np.linspace(-SQUARE_SAMPLE_SQ, SQUARE_SAMPLE_SQ, 5)
    du, dv = (a.ravel() for a in np.meshgrid(t, t))
    cc, rr = np.meshgrid(np.arange(cols + 1) - 0.5, np.arange(rows + 1) - 0.5)
    uv = np.stack([cc[..., None] + du, rr[..., None] + dv], -1)
    uv.flags.writeable = False
    return uv


@lru_cache(maxsize=8)
def _ring_pairs(cols: int, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Neighbouring squares along the four sides of a (rows + 1, cols + 1) array's border: flat
    indices a, b and the side (0 top, 1 bottom, 2 left, 3 right) of each pair."""
    idx = np.arange((rows + 1) * (cols + 1)).reshape(rows + 1, cols + 1)
    sides = (idx[0], idx[-1], idx[:, 0], idx[:, -1])
    a = np.concatenate([side[:-1] for side in sides])
    b = np.concatenate([side[1:] for side in sides])
    side = np.repeat(np.arange(4), [len(s) - 1 for s in sides])
    return a, b, side


def square_levels(image: np.ndarray, H: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """Level (rows + 1, cols + 1) of every square around and between the inner corners.

    Square (i, j) lies between corner rows i - 1 and i and corner columns j - 1 and j (the
    outermost ones are the board's outer ring); its level is the median of 25 pixels within
    ± 0.3 squares of its centre, NaN where they leave the image."""
    uv = _square_samples(cols, rows)
    xy = np.rint(apply_homography(H, uv.reshape(-1, 2))).astype(np.int64)
    h, w = image.shape[:2]
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    values = np.full(len(xy), np.nan)
    values[inside] = image[xy[inside, 1], xy[inside, 0]]
    values = np.sort(values.reshape(-1, uv.shape[2]), axis=1)   # NaN sort last
    levels = values[:, uv.shape[2] // 2]
    levels[np.isnan(values[:, -1])] = np.nan
    return levels.reshape(rows + 1, cols + 1)


def outer_ring_alternates(image: np.ndarray, H: np.ndarray, cols: int, rows: int) -> bool:
    """Whether the squares just outside the corners alternate dark and bright along every side.

    They are the board's outer squares if the corners are its inner corners. A grid shifted by
    a row has a side along the board's edge (SB takes the corners where the outer squares meet
    the margin): beyond it lies the margin or the wall, a flat run of "squares", and that side
    fails. A side fails if more than half of its neighbouring pairs step the wrong way or by
    less than a quarter of the contrast between the inner squares (an occluder on a corner
    spoils one or two pairs); squares off the image are not judged.
    """
    levels = square_levels(image, H, cols, rows)
    parity = np.add.outer(np.arange(rows + 1), np.arange(cols + 1)) % 2
    inner, inner_parity = levels[1:-1, 1:-1], parity[1:-1, 1:-1]
    even, odd = inner[inner_parity == 0], inner[inner_parity == 1]
    even, odd = even[np.isfinite(even)], odd[np.isfinite(odd)]
    if not (even.size and odd.size):
        return False
    contrast = float(np.median(even) - np.median(odd))
    if contrast == 0:
        return False
    signed = (np.where(parity == 0, 1.0, -1.0) * np.sign(contrast) * levels).ravel()  # bright > 0
    a, b, side = _ring_pairs(cols, rows)
    step = signed[a] + signed[b]                    # bright minus dark, for either order
    judged = np.isfinite(step)
    failed = judged & ~(step >= RING_STEP_MIN * abs(contrast))
    return bool(np.all(np.bincount(side[failed], minlength=4)
                       <= RING_SIDE_FAIL * np.bincount(side[judged], minlength=4)))
