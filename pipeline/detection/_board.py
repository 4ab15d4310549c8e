"""Board geometry in the image: the canonical corner order of the contract (index = row * cols
+ col, cols to the right and rows down as seen from the camera), the board's homography from
grid indices to pixels, and the square size it implies. Pure functions on arrays.
"""

from __future__ import annotations

import cv2
import numpy as np

OUTLIER_PX = 0.35       # RANSAC's second, tighter inlier threshold for the homography fit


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
