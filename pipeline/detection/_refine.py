"""Sub-pixel corner refinement by fitting the two edge lines that cross at each corner.

Each inner corner of a checkerboard is where a row edge and a column edge cross. Around a
corner, both edges are straight to well below a hundredth of a pixel (lens distortion bends
them over hundreds of pixels, not over one square), so each is measured along the middle part
of the two squares' sides next to the corner (away from the X-junction itself, where the
gradient is ambiguous) and the corner is the two lines' intersection.

The default fit (``edge_fit="centroid"``) measures an edge closer to horizontal column by
column: the centroid of the signed y-derivative across the edge is exactly the edge's height
at that column on an image whose pixels integrate the light over their area, whatever the
blur and the sub-pixel phase (no pixel locking); a line is fitted to ~40 such centroids.
The earlier fit (``"tls"``, kept for comparison) was a gradient-weighted total-least-squares
line through a band of pixels, whose band edges cut the blurred edge at phase-dependent
places: ~0.005 px RMS on noise-free renders against ~0.001 px (benchmarks/detector_systematics.py).
"""

from __future__ import annotations

import cv2
import numpy as np

BAND_PX = 3.5          # half-width of the band around an edge line
ALONG = (0.2, 0.8)     # part of each square side used, as a fraction from the corner
MAX_SIDE_PX = 200.0    # larger squares are not refined (bounded work and memory)
CENTROID_HALF_PX = 4   # half-span of a column crossing an edge, for the centroid fit
EDGE_SPAN_WIDTHS = 3.5  # a column spans this many RMS widths of the edge's derivative each way
MAX_HALF_SIDE = 0.25   # ... but at most this fraction of a square's side (other edges beyond)
MAX_COLUMN_RESIDUAL_PX = 0.05  # a column's centroid this far off its line (and 5 robust sigmas) is dropped
MIN_CONTRAST = 0.5     # a column with less of the corner's median contrast does not see its edge
MIN_COVERAGE = 0.7     # an edge seen on fewer of its columns is hidden (the corner: NaN)
EDGE_FITS = ("centroid", "tls")


def gradient(gray: np.ndarray, window: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Sobel gradient (gx, gy) of the window in DN per pixel, float32."""
    x0, y0, x1, y1 = window
    f = gray[y0:y1, x0:x1].astype(np.float32)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return gx, gy


def refine_grid(gray: np.ndarray, grid: np.ndarray, *, edge_fit: str = "centroid") -> np.ndarray:
    """Refined corners of a canonical grid (r, c, 2) in image px; NaN where an edge is hidden.

    One pass from SB's corners (within ~0.05 px) is enough: the columns span the whole blurred
    edge around the predicted line. A blurred edge (RMS width of its derivative over
    CENTROID_HALF_PX / EDGE_SPAN_WIDTHS) is measured again with columns long enough for it.
    A corner whose row or column edge shows on fewer than MIN_COVERAGE of its columns (an
    occluder, the frame's border) is NaN, not SB's guess. ``edge_fit`` is one of EDGE_FITS
    (``"tls"`` leaves a failed corner as SB found it, as it did).
    """
    if edge_fit not in EDGE_FITS:
        raise ValueError(f"unknown edge_fit {edge_fit!r}; known: {', '.join(EDGE_FITS)}")
    rows, cols = grid.shape[:2]
    ext = _extended(grid)                                   # (r+2, c+2, 2) incl. outer squares
    p0 = grid.reshape(-1, 2).astype(np.float64)
    d_row = np.stack([ext[1:-1, :-2] - grid, ext[1:-1, 2:] - grid], 0).reshape(2, -1, 2)
    d_col = np.stack([ext[:-2, 1:-1] - grid, ext[2:, 1:-1] - grid], 0).reshape(2, -1, 2)
    sides = np.concatenate([np.linalg.norm(d_row, axis=2).ravel(), np.linalg.norm(d_col, axis=2).ravel()])
    if not np.isfinite(sides).all() or sides.max() > 2.0 * np.median(sides) or sides.max() > MAX_SIDE_PX:
        return grid.astype(np.float64)                     # not a plausible checkerboard grid
    R = int(np.ceil(sides.max() * ALONG[1] + BAND_PX + 1))                    # a band's reach
    reach = int(np.ceil(sides.max() * (ALONG[1] + MAX_HALF_SIDE) + BAND_PX + 1))  # a column's
    h, w = gray.shape[:2]
    lo, hi = np.floor(p0.min(0)) - reach - 2, np.ceil(p0.max(0)) + reach + 3
    window = (int(max(lo[0], 0)), int(max(lo[1], 0)), int(min(hi[0], w)), int(min(hi[1], h)))
    gx, gy = gradient(gray, window)
    if edge_fit == "tls":
        fits = [_fit_lines(_Patch(p0, d, R, window, gx.shape), gx, gy, d) for d in (d_row, d_col)]
    else:
        fits = [_fit_lines_centroid(p0, d, gx, gy, window) for d in (d_row, d_col)]
        half = int(np.ceil(EDGE_SPAN_WIDTHS * max(f[3] for f in fits)))
        half = min(half, int(MAX_HALF_SIDE * np.median(sides)))
        if half > CENTROID_HALF_PX:                        # a blurred edge: wider columns
            fits = [_fit_lines_centroid(p0, d, gx, gy, window, half) for d in (d_row, d_col)]
        fits = [f[:3] for f in fits]
    (na, da, fa), (nb, db, fb) = fits
    det = na[:, 0] * nb[:, 1] - na[:, 1] * nb[:, 0]
    ok = fa & fb & (np.abs(det) > 1e-6)
    safe = np.where(ok, det, 1.0)
    q = np.stack([(da * nb[:, 1] - db * na[:, 1]) / safe, (na[:, 0] * db - nb[:, 0] * da) / safe], 1)
    ok &= np.linalg.norm(q, axis=1) <= 2.0
    if edge_fit == "tls":
        return (p0 + np.where(ok[:, None], q, 0.0)).reshape(rows, cols, 2)
    return (p0 + np.where(ok[:, None], q, np.nan)).reshape(rows, cols, 2)   # not seen: NaN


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


def _row_median(v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median (N,) of each row of ``v`` (N, I) over its ``mask``ed entries (0 where none), by sorting."""
    n = mask.sum(1)
    srt = np.sort(np.where(mask, v, np.inf), axis=1)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[:, None], 1)[:, 0]
    hi = np.take_along_axis(srt, np.maximum(n // 2, 0)[:, None], 1)[:, 0]
    return np.where(n > 0, 0.5 * (lo + np.where(n > 1, hi, lo)), 0.0)


def _line_fit(x: np.ndarray, y: np.ndarray, w: np.ndarray):
    """Weighted least-squares lines y = a + b x per row of (N, I): a (N,), b (N,), ok (N,)."""
    sw = w.sum(1)
    ok = sw > 0
    sw = np.where(ok, sw, 1.0)
    mx, my = (w * x).sum(1) / sw, (w * y).sum(1) / sw
    var = (w * (x - mx[:, None]) ** 2).sum(1)
    ok &= var > 0
    b = np.where(ok, (w * (x - mx[:, None]) * (y - my[:, None])).sum(1) / np.where(ok, var, 1.0), 0.0)
    return my - b * mx, b, ok


def _light_trend(g: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The part of each column's derivative (..., J) that is the light's own gradient: linear
    between its two ends where they are flat (an end still on the edge's blurred tail, which
    falls by over half per pixel, counts as zero: taking it off would bias the centroid)."""
    ends = []
    for end, nxt in ((g[..., :1], g[..., 1:2]), (g[..., -1:], g[..., -2:-1])):
        ends.append(np.where(np.abs(end - nxt) < 0.5 * np.abs(end), end, 0.0))
    return ends[0] + (ends[1] - ends[0]) * t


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


def _fit_lines_centroid(p0, dirs, gx, gy, window, half_px=CENTROID_HALF_PX):
    """Edge line at every corner from gradient centroids across it, column by column.

    For a line closer to horizontal, each pixel column crossing the middle part of a side gives
    the centroid of the signed y-derivative over ±CENTROID_HALF_PX around the predicted line.
    On a box-sampled (pixel-area) image blurred by any PSF this centroid is exactly the line's
    height at that column (summation by parts: it is linear in the area under the column's
    profile), whatever the sub-pixel phase; the Sobel's [1 2 1] smoothing across columns
    averages heights of a straight line, which is the middle one. A line closer to vertical is
    measured row by row with the x-derivative. The line is then the least-squares fit of the
    centroids (weighted by each column's contrast), after taking off each column's linear trend
    between its two ends (a light gradient across the edge). ``half_px`` is the half-span of a column
    (it must hold the whole blurred edge); columns start at least that far from the corner.
    Returns unit normals (N, 2), offsets (N,) with n·p = d relative to ``p0``, ok (N,) and the
    edges' median RMS width (px, of the derivative profile across them).
    """
    N = len(p0)
    u = dirs[1] - dirs[0]
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    major = (np.abs(u[:, 1]) > np.abs(u[:, 0])).astype(int)   # 0: along x (columns), 1: along y
    minor = 1 - major
    idx = np.arange(N)
    um, un = u[idx, major], u[idx, minor]
    slope = un / um                                        # minor per major, |slope| <= 1
    lengths = np.linalg.norm(dirs, axis=2)                 # (2, N)
    sgn = np.sign(np.sum(dirs * u[None], axis=2))          # (2, N) which side is which
    R = int(np.ceil(np.max(lengths) * ALONG[1])) + 1
    S = int(half_px)
    i = np.arange(-R, R + 1)
    j = np.arange(-S, S + 1)
    p_major, p_minor = p0[idx, major], p0[idx, minor]
    m_abs = np.rint(p_major)[:, None] + i[None]            # (N, I) pixel column (or row)
    rel = m_abs - p_major[:, None]                         # major offset from the corner
    s_along = rel / um[:, None]                            # signed distance along u
    use = np.zeros(rel.shape, bool)
    for side in range(2):
        s = s_along * sgn[side][:, None]
        L = lengths[side][:, None]
        use |= (s >= np.maximum(ALONG[0] * L, S)) & (s <= ALONG[1] * L)
    expected = use.sum(1)
    centre = np.rint(p_minor[:, None] + rel * slope[:, None])        # (N, I)
    n_abs = centre[:, :, None] + j[None, None]                       # (N, I, J)
    x = np.where(major[:, None, None] == 0, m_abs[:, :, None], n_abs) - window[0]
    y = np.where(major[:, None, None] == 0, n_abs, m_abs[:, :, None]) - window[1]
    h, w = gx.shape
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    xi, yi = np.clip(x, 0, w - 1).astype(int), np.clip(y, 0, h - 1).astype(int)
    g = np.where(major[:, None, None] == 0, gy[yi, xi], gx[yi, xi]).astype(np.float64)
    g = np.where(inside, g, 0.0)
    g -= _light_trend(g, (j + S) / (2 * S))
    use &= inside.all(2)
    contrast = g.sum(2)                                               # signed step per column
    use &= np.abs(contrast) > MIN_CONTRAST * _row_median(np.abs(contrast), use)[:, None]  # no edge, or a shadow
    safe = np.where(use, contrast, 1.0)
    c = (g * (n_abs - p_minor[:, None, None])).sum(2) / safe          # minor offset from corner
    spread = (g * (n_abs - p_minor[:, None, None] - c[:, :, None]) ** 2).sum(2) / safe
    width = float(np.sqrt(np.nanmedian(np.where(use & (spread > 0), spread, np.nan)))) if use.any() else 0.0
    c = np.where(use, c, 0.0)
    a, b, ok = _line_fit(rel, c, np.where(use, np.abs(contrast), 0.0))
    res = np.abs(c - a[:, None] - b[:, None] * rel)
    use &= res <= np.maximum(MAX_COLUMN_RESIDUAL_PX, 5 * 1.4826 * _row_median(res, use)[:, None])  # occluder
    a, b, ok = _line_fit(rel, c, np.where(use, np.abs(contrast), 0.0))
    ok &= use.sum(1) >= np.maximum(6, MIN_COVERAGE * expected)                    # else: hidden
    norm = np.sqrt(1 + b**2)
    normal = np.zeros((N, 2))
    normal[idx, minor] = 1.0 / norm
    normal[idx, major] = -b / norm
    return normal, a / norm, ok, width
