"""Sub-pixel corner refinement by fitting the two edge lines that cross at each corner.

Each inner corner of a checkerboard is where a row edge and a column edge cross. Around a
corner, both edges are straight to well below a hundredth of a pixel (lens distortion bends
them over hundreds of pixels, not over one square), so each is fitted as a line to the image
gradient in a thin band along the two squares' sides next to the corner (away from the
X-junction itself, where the gradient is ambiguous), weighted by the gradient across the edge;
the corner is the intersection. This uses ~40 pixels of edge per line, is symmetric (no
bias from a symmetric blur) and costs about a millisecond per board.
"""

from __future__ import annotations

import cv2
import numpy as np

BAND_PX = 3.5          # half-width of the band around an edge line
ALONG = (0.2, 0.8)     # part of each square side used, as a fraction from the corner
MAX_SIDE_PX = 200.0    # larger squares are not refined (bounded work and memory)


def gradient(gray: np.ndarray, window: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Sobel gradient (gx, gy) of the window in DN per pixel, float32."""
    x0, y0, x1, y1 = window
    f = gray[y0:y1, x0:x1].astype(np.float32)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return gx, gy


def refine_grid(gray: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Refined corners of a canonical grid (r, c, 2) in image px; unchanged where a fit fails.

    One pass from SB's corners (within ~0.05 px) is enough: the band is wide enough that a
    second pass recentred on the refined corners changes them by < 0.001 px on our renders.
    """
    rows, cols = grid.shape[:2]
    ext = _extended(grid)                                   # (r+2, c+2, 2) incl. outer squares
    p0 = grid.reshape(-1, 2).astype(np.float64)
    d_row = np.stack([ext[1:-1, :-2] - grid, ext[1:-1, 2:] - grid], 0).reshape(2, -1, 2)
    d_col = np.stack([ext[:-2, 1:-1] - grid, ext[2:, 1:-1] - grid], 0).reshape(2, -1, 2)
    sides = np.concatenate([np.linalg.norm(d_row, axis=2).ravel(), np.linalg.norm(d_col, axis=2).ravel()])
    if not np.isfinite(sides).all() or sides.max() > 2.0 * np.median(sides) or sides.max() > MAX_SIDE_PX:
        return grid.astype(np.float64)                     # not a plausible checkerboard grid
    R = int(np.ceil(sides.max() * ALONG[1] + BAND_PX + 1))
    h, w = gray.shape[:2]
    lo, hi = np.floor(p0.min(0)) - R - 2, np.ceil(p0.max(0)) + R + 3
    window = (int(max(lo[0], 0)), int(max(lo[1], 0)), int(min(hi[0], w)), int(min(hi[1], h)))
    gx, gy = gradient(gray, window)
    fits = [_fit_lines(_Patch(p0, d, R, window, gx.shape), gx, gy, d) for d in (d_row, d_col)]
    (na, da, fa), (nb, db, fb) = fits
    det = na[:, 0] * nb[:, 1] - na[:, 1] * nb[:, 0]
    ok = fa & fb & (np.abs(det) > 1e-6)
    safe = np.where(ok, det, 1.0)
    q = np.stack([(da * nb[:, 1] - db * na[:, 1]) / safe, (na[:, 0] * db - nb[:, 0] * da) / safe], 1)
    ok &= np.linalg.norm(q, axis=1) <= 2.0
    return (p0 + np.where(ok[:, None], q, 0.0)).reshape(rows, cols, 2)


class _Patch:
    """Pixels around every corner that may lie near one family of edge lines (N, P).

    A strip along the family's mean direction, tall enough for the steepest line in it: a
    fifth of the work of a square patch for a board with little roll.
    """

    def __init__(self, p0, dirs, R, window, shape):
        u = dirs[1] - dirs[0]
        horizontal = abs(u[:, 0]).sum() >= abs(u[:, 1]).sum()
        a, b = (u[:, 0], u[:, 1]) if horizontal else (u[:, 1], u[:, 0])
        slope = float(np.max(np.abs(b) / np.maximum(np.abs(a), 1e-9)))
        S = int(min(R, np.ceil(BAND_PX * np.sqrt(1 + slope**2) + R * slope + 1)))
        o_long, o_short = np.mgrid[-R:R + 1, -S:S + 1]
        ox, oy = (o_long, o_short) if horizontal else (o_short, o_long)
        base = np.rint(p0).astype(int)
        self.rx = (ox.ravel()[None] + (base[:, :1] - p0[:, :1])).astype(np.float32)
        self.ry = (oy.ravel()[None] + (base[:, 1:] - p0[:, 1:])).astype(np.float32)
        self.xi = base[:, :1] + ox.ravel()[None] - window[0]
        self.yi = base[:, 1:] + oy.ravel()[None] - window[1]
        self.inside = (self.xi >= 0) & (self.xi < shape[1]) & (self.yi >= 0) & (self.yi < shape[0])


def _fit_lines(patch: _Patch, gx, gy, dirs):
    """Weighted total-least-squares edge line at every corner, in coordinates relative to it.

    Pixels within BAND_PX of the line along ``dirs`` (2, N, 2) and on the middle part of each
    side are weighted by |gradient · normal|. Returns unit normals (N, 2), offsets (N,) with
    n·p = d, and ok (N,).
    """
    rx, ry, xi, yi, inside = patch.rx, patch.ry, patch.xi, patch.yi, patch.inside
    N = len(rx)
    u = dirs[1] - dirs[0]
    u = (u / np.linalg.norm(u, axis=1, keepdims=True)).astype(np.float32)
    n = np.stack([-u[:, 1], u[:, 0]], 1)
    along = rx * u[:, :1] + ry * u[:, 1:]
    mask = inside & (np.abs(rx * n[:, :1] + ry * n[:, 1:]) <= BAND_PX)
    side = np.zeros_like(mask)
    for d in dirs:
        length = np.linalg.norm(d, axis=1)[:, None].astype(np.float32)
        s = along * np.sign(np.sum(d * u, axis=1))[:, None].astype(np.float32)
        side |= (s >= ALONG[0] * length) & (s <= ALONG[1] * length)
    k, j = np.nonzero(mask & side)
    x, y = rx[k, j].astype(np.float64), ry[k, j].astype(np.float64)
    gxs, gys = gx[yi[k, j], xi[k, j]], gy[yi[k, j], xi[k, j]]
    wts = np.abs(gxs * n[k, 0] + gys * n[k, 1]).astype(np.float64)
    sw = np.bincount(k, wts, N)
    ok = (np.bincount(k, minlength=N) >= 8) & (sw > 0)
    sw = np.where(ok, sw, 1.0)
    mx, my = np.bincount(k, wts * x, N) / sw, np.bincount(k, wts * y, N) / sw
    dx, dy = x - mx[k], y - my[k]
    cxx, cyy = np.bincount(k, wts * dx * dx, N), np.bincount(k, wts * dy * dy, N)
    cxy = np.bincount(k, wts * dx * dy, N)
    theta = 0.5 * np.arctan2(2 * cxy, cxx - cyy)               # direction of the edge
    normal = np.stack([-np.sin(theta), np.cos(theta)], 1)
    return normal, normal[:, 0] * mx + normal[:, 1] * my, ok


def _extended(grid: np.ndarray) -> np.ndarray:
    """The grid with one more row and column of outer-square corners on each side (homography)."""
    rows, cols = grid.shape[:2]
    rr, cc = np.mgrid[0:rows, 0:cols]
    src = np.stack([cc.ravel(), rr.ravel()], 1).astype(np.float32)
    H, _ = cv2.findHomography(src, grid.reshape(-1, 2).astype(np.float32), 0)
    er, ec = np.mgrid[-1:rows + 1, -1:cols + 1]
    pts = np.stack([ec.ravel(), er.ravel(), np.ones(er.size)], 1) @ H.T
    ext = (pts[:, :2] / pts[:, 2:3]).reshape(rows + 2, cols + 2, 2)
    ext[1:-1, 1:-1] = grid
    return ext
