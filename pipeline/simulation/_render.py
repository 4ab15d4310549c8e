"""Frame renderer: inverse ray casting of planar checkerboards through a distorted pinhole.

Only the boards' pixel boxes are ray cast, with S x S supersampling and an analytic box
filter per sample (edges are anti-aliased exactly along the board axes); the rest of the
frame is a precomputed background texture. Atmospheric shimmer displaces the sampling
positions by a smooth random field; blur, light, shot and read noise follow.

Pixel convention (OpenCV): integer coordinates are pixel centres. Reflectances are in [0, 1].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core import Board, Intrinsics, distort_normalized
from pipeline.simulation._noise_profiles import NoiseProfile
from pipeline.simulation._site_errors import board_bow_mm, prism_terms

NO_PRISM = (0.0, 0.0, 0.0, 0.0)

BLACK = 0.05        # reflectance of a black square
WHITE = 0.90        # reflectance of a white square and of the printed margin
SHIMMER_MODES = 8   # plane waves per axis in the shimmer field
GRID_STEP_PX = 8    # node spacing of the interpolated undistortion map
BOW_ITERATIONS = 3  # fixed-point steps of a ray's hit on a bowed sheet (error ~ (w' slope)^3)


@dataclass(frozen=True)
class BoardInView:
    """A board, its pose in the camera (p_cam = R_cb p_board + t_cb_mm) and its white margin.

    Site errors (pipeline/simulation/_site_errors.py): the sheet is ``scale_xy`` times its nominal
    size about its centre (printing, expansion) and bowed by ``bow_mm`` along its z; a slow
    refraction moves its image by ``image_shift_px`` and scales it by ``1 + image_scale`` about
    ``image_centre_px``.
    """

    board: Board
    R_cb: np.ndarray
    t_cb_mm: np.ndarray
    margin_mm: float
    scale_xy: tuple[float, float] = (1.0, 1.0)
    bow_mm: float = 0.0
    image_shift_px: tuple[float, float] = (0.0, 0.0)
    image_scale: float = 0.0
    image_centre_px: tuple[float, float] = (0.0, 0.0)

    @property
    def centre_mm(self) -> tuple[float, float]:
        """Centre of the squares' region, board frame."""
        b = self.board
        return (b.cols - 1) / 2 * b.square_mm, (b.rows - 1) / 2 * b.square_mm

    @property
    def bow_radius_mm(self) -> float:
        """Half diagonal of the squares' region (where the bow is zero)."""
        b = self.board
        return float(np.hypot((b.cols + 1) / 2, (b.rows + 1) / 2) * b.square_mm)

    def physical_mm(self, p_mm: np.ndarray) -> np.ndarray:
        """Printed board points (N,3) where they physically are in the board frame (scale, bow)."""
        cx, cy = self.centre_mm
        out = np.array(p_mm, dtype=float)
        out[:, 0] = cx + (out[:, 0] - cx) * self.scale_xy[0]
        out[:, 1] = cy + (out[:, 1] - cy) * self.scale_xy[1]
        if self.bow_mm:
            out[:, 2] += board_bow_mm(out[:, 0], out[:, 1], (cx, cy), self.bow_radius_mm,
                                      self.bow_mm)
        return out


def undistort_normalized(uv_px: np.ndarray, intr: Intrinsics, iterations: int = 10,
                         prism=NO_PRISM) -> np.ndarray:
    """Pixels (N,2) to undistorted normalized coordinates (N,2), by fixed-point iteration.

    ``prism``: thin-prism terms s1..s4 beyond the 5-term model (a site error)."""
    k1, k2, p1, p2, k3 = intr.dist
    s1, s2, s3, s4 = prism
    xd = (uv_px[:, 0] - intr.cx) / intr.fx
    yd = (uv_px[:, 1] - intr.cy) / intr.fy
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        x = (xd - 2 * p1 * x * y - p2 * (r2 + 2 * x * x) - s1 * r2 - s2 * r2 * r2) / radial
        y = (yd - p1 * (r2 + 2 * y * y) - 2 * p2 * x * y - s3 * r2 - s4 * r2 * r2) / radial
    return np.stack([x, y], axis=1)


def distort_px(xy: np.ndarray, intr: Intrinsics, prism=NO_PRISM) -> np.ndarray:
    """Normalized points (N,2) to pixels through the 5-term model plus thin prism ``prism``."""
    if not any(prism):
        return distort_normalized(xy, intr)
    d = prism_terms(xy, prism)
    return distort_normalized(xy, intr) + d * [intr.fx, intr.fy]


def distortion_jacobian_px(xy: np.ndarray, intr: Intrinsics, prism=NO_PRISM) -> np.ndarray:
    """d(pixel)/d(normalized) of the distorted projection at normalized points (N,2): (N,2,2)."""
    k1, k2, p1, p2, k3 = intr.dist
    s1, s2, s3, s4 = prism
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    d_radial = k1 + 2 * k2 * r2 + 3 * k3 * r2**2
    J = np.empty((len(xy), 2, 2))
    J[:, 0, 0] = intr.fx * (radial + 2 * x * x * d_radial + 2 * p1 * y + 6 * p2 * x)
    J[:, 0, 1] = intr.fx * (2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y)
    J[:, 1, 0] = intr.fy * (2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y)
    J[:, 1, 1] = intr.fy * (radial + 2 * y * y * d_radial + 6 * p1 * y + 2 * p2 * x)
    if any(prism):
        gx, gy = s1 + 2 * s2 * r2, s3 + 2 * s4 * r2        # d(prism)/d(r2)
        J[:, 0, 0] += intr.fx * 2 * x * gx
        J[:, 0, 1] += intr.fx * 2 * y * gx
        J[:, 1, 0] += intr.fy * 2 * x * gy
        J[:, 1, 1] += intr.fy * 2 * y * gy
    return J


def sheet_outline_mm(board: Board, margin_mm: float) -> np.ndarray:
    """Points (N,3) on the edge of the printed sheet (squares plus margin), board frame."""
    s = board.square_mm
    x0, x1 = -s - margin_mm, board.cols * s + margin_mm
    y0, y1 = -s - margin_mm, board.rows * s + margin_mm
    t = np.linspace(0.0, 1.0, 9)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(9, x1), x1 - (x1 - x0) * t, np.full(9, x0)])
    ys = np.concatenate([np.full(9, y0), y0 + (y1 - y0) * t, np.full(9, y1), y1 - (y1 - y0) * t])
    return np.stack([xs, ys, np.zeros_like(xs)], axis=1)


def board_box_px(view: BoardInView, intr: Intrinsics, width: int, height: int,
                 pad_px: int, prism=NO_PRISM) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1), end exclusive, holding the sheet plus ``pad_px``, clipped."""
    outline = view.physical_mm(sheet_outline_mm(view.board, view.margin_mm))
    p_cam = outline @ view.R_cb.T + view.t_cb_mm
    uv = distort_px(p_cam[:, :2] / p_cam[:, 2:3], intr, prism)
    uv = uv + view.image_shift_px + view.image_scale * (uv - view.image_centre_px)
    x0 = int(np.floor(uv[:, 0].min())) - pad_px
    y0 = int(np.floor(uv[:, 1].min())) - pad_px
    x1 = int(np.ceil(uv[:, 0].max())) + pad_px + 1
    y1 = int(np.ceil(uv[:, 1].max())) + pad_px + 1
    return max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)


def shimmer_field(xs_px: np.ndarray, ys_px: np.ndarray, rng: np.random.Generator,
                  rms_px: float, wavelength_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Smooth random displacement (du, dv) on the grid ys x xs: a sum of random plane waves.

    Each axis gets ``SHIMMER_MODES`` waves of random direction, phase and wavelength around
    ``wavelength_px``; the RMS per axis over many frames is ``rms_px``.
    """
    shape = (len(ys_px), len(xs_px))
    if rms_px <= 0:
        return np.zeros(shape), np.zeros(shape)
    amplitude = rms_px * np.sqrt(2.0 / SHIMMER_MODES)
    fields = []
    for _ in range(2):
        field = np.zeros(shape)
        for _ in range(SHIMMER_MODES):
            lam = wavelength_px * np.exp(rng.normal(0.0, 0.4))
            ang, phase = rng.uniform(0, 2 * np.pi, size=2)
            kx, ky = 2 * np.pi / lam * np.cos(ang), 2 * np.pi / lam * np.sin(ang)
            ax, ay = kx * xs_px + phase, ky * ys_px
            field += amplitude * (np.outer(np.cos(ay), np.sin(ax))
                                  + np.outer(np.sin(ay), np.cos(ax)))
        fields.append(field)
    return fields[0], fields[1]


def _ramp(d_mm: np.ndarray, half_width_mm: float) -> np.ndarray:
    """Box-filtered step: the fraction of a sample footprint (half width given) past an edge.

    Modifies ``d_mm`` in place (callers pass temporaries).
    """
    d_mm *= 1.0 / (2 * half_width_mm)
    d_mm += 0.5
    return np.clip(d_mm, 0.0, 1.0, out=d_mm)


def _square_wave(t: np.ndarray, square_mm: float, half_width_mm: float, lines: int) -> np.ndarray:
    """Box-filtered (-1)^floor(t): +-1 inside squares, a ramp across the inner lines 0..lines-1.

    Beyond the outer lines the edge squares extend (the sheet's edge is handled by the caller).
    """
    k = np.clip(np.rint(t), 0.0, float(lines - 1))
    sign = 1 - 2 * (k.astype(np.int32) & 1)
    ramp = t - k
    ramp *= square_mm / half_width_mm
    return sign * np.clip(ramp, -1.0, 1.0, out=ramp)


def _sheet_reflectance(bx: np.ndarray, by: np.ndarray, board: Board, margin_mm: float,
                       hw_x: float, hw_y: float, background: np.ndarray) -> np.ndarray:
    """Reflectance of board points (mm): checker squares, white margin, background outside.

    Inside/outside along an axis uses the distance to the nearer edge: the two edges of a
    square region are never both within one sample footprint.
    """
    s = board.square_mm
    sx = _square_wave(bx / s, s, hw_x, board.cols)
    sy = _square_wave(by / s, s, hw_y, board.rows)
    dx = np.minimum(bx + s, board.cols * s - bx)      # distance inside the squares' region
    dy = np.minimum(by + s, board.rows * s - by)
    in_squares = _ramp(dx.copy(), hw_x) * _ramp(dy.copy(), hw_y)
    dx += margin_mm
    dy += margin_mm
    in_sheet = _ramp(dx, hw_x) * _ramp(dy, hw_y)
    black = in_squares * 0.5 * (1.0 + sx * sy)
    return background * (1.0 - in_sheet) + in_sheet * (WHITE - (WHITE - BLACK) * black)


def undistortion_grid(box: tuple[int, int, int, int], intr: Intrinsics, step_px: int = GRID_STEP_PX,
                      prism=NO_PRISM) -> tuple[np.ndarray, ...]:
    """Undistorted ray (nx, ny) and d(normalized)/d(pixel) at every pixel centre of ``box``.

    Computed exactly on nodes every ``step_px`` pixels and interpolated bilinearly: the map is
    so smooth (mild distortion) that the interpolation error is ~1e-5 px at 8 px spacing.
    Returns (nx, ny, dnx_du, dny_du, dnx_dv, dny_dv), each (h, w).
    """
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    gx = x0 + step_px * np.arange((w - 1) // step_px + 2, dtype=float)
    gy = y0 + step_px * np.arange((h - 1) // step_px + 2, dtype=float)
    GU, GV = np.meshgrid(gx, gy)
    n = undistort_normalized(np.stack([GU.ravel(), GV.ravel()], axis=1), intr, prism=prism)
    J_inv = _inv2x2(distortion_jacobian_px(n, intr, prism))
    nodes = [n[:, 0], n[:, 1], J_inv[:, 0, 0], J_inv[:, 1, 0], J_inv[:, 0, 1], J_inv[:, 1, 1]]
    return tuple(_bilinear(v.reshape(len(gy), len(gx)), step_px, h, w) for v in nodes)


def _bilinear(nodes: np.ndarray, step_px: int, h: int, w: int) -> np.ndarray:
    """Separable linear interpolation of node values (every ``step_px``) to an (h, w) pixel grid."""
    ix, fx = np.divmod(np.arange(w), step_px)
    iy, fy = np.divmod(np.arange(h), step_px)
    fx, fy = fx / step_px, (fy / step_px)[:, None]
    rows = nodes[:, ix] * (1 - fx) + nodes[:, ix + 1] * fx
    return rows[iy] * (1 - fy) + rows[iy + 1] * fy


def render_board_patch(view: BoardInView, intr: Intrinsics, box: tuple[int, int, int, int],
                       background: np.ndarray, supersample: int,
                       shimmer_px: tuple[np.ndarray, np.ndarray] | None = None,
                       prism=NO_PRISM) -> np.ndarray:
    """Reflectance (h, w) of the pixels in ``box`` seeing ``view``, background elsewhere.

    Each pixel averages S x S samples; a sample's ray is the undistorted ray of its pixel
    centre (plus shimmer) moved linearly by the local inverse distortion Jacobian, then
    intersected with the board plane through the inverse homography [r1 r2 t]^-1. A bowed
    sheet moves the hit point along the ray's slope in the board frame (a few fixed-point steps);
    a mis-scaled sheet maps the hit point back to printed coordinates about its centre.
    """
    x0, y0, x1, y1 = box
    nx, ny, nx_du, ny_du, nx_dv, ny_dv = undistortion_grid(box, intr, prism=prism)
    if shimmer_px is not None:
        du, dv = shimmer_px
        nx, ny = nx + nx_du * du + nx_dv * dv, ny + ny_du * du + ny_dv * dv
    H = np.linalg.inv(np.column_stack([view.R_cb[:, 0], view.R_cb[:, 1], view.t_cb_mm]))
    H = _printed_from_plane(view) @ H                                   # a mis-scaled sheet
    q0 = [H[k, 0] * nx + H[k, 1] * ny + H[k, 2] for k in range(3)]     # homogeneous board
    q_du = [H[k, 0] * nx_du + H[k, 1] * ny_du for k in range(3)]        # d q / d u
    q_dv = [H[k, 0] * nx_dv + H[k, 1] * ny_dv for k in range(3)]        # d q / d v
    cy, cx = (y1 - y0) // 2, (x1 - x0) // 2
    bx_du, bx_dv = _board_derivatives(*(np.array([q[k][cy, cx] for k in range(3)])
                                        for q in (q0, q_du, q_dv)))
    hw_x = (abs(bx_du[0]) + abs(bx_dv[0])) / (2 * supersample)
    hw_y = (abs(bx_du[1]) + abs(bx_dv[1])) / (2 * supersample)
    bg = background[y0:y1, x0:x1].astype(float)
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    acc = np.zeros_like(bg)
    bow = _bow_offset(view, nx, ny, q0) if view.bow_mm else None
    for a in offsets:
        for b in offsets:
            qx, qy, qw = (q0[k] + a * q_du[k] + b * q_dv[k] for k in range(3))
            bx, by = qx / qw, qy / qw
            if bow is not None:
                bx += bow[0]
                by += bow[1]
            acc += _sheet_reflectance(bx, by, view.board, view.margin_mm, hw_x, hw_y, bg)
    return (acc / supersample**2).astype(np.float32)


def _printed_from_plane(view: BoardInView) -> np.ndarray:
    """3x3 map of homogeneous board-plane points to printed coordinates: the sheet is
    ``scale_xy`` times its nominal size about its centre (identity for a true-size sheet)."""
    sx, sy = view.scale_xy
    cx, cy = view.centre_mm
    return np.array([[1 / sx, 0.0, cx * (1 - 1 / sx)], [0.0, 1 / sy, cy * (1 - 1 / sy)],
                     [0.0, 0.0, 1.0]])


def _bow_offset(view: BoardInView, nx: np.ndarray, ny: np.ndarray, q0: list) -> tuple:
    """Per pixel, where a bowed sheet moves the ray's hit (printed coordinates): hit = plane
    point + w(hit) * the ray's slope in the board frame, by a few fixed-point steps. The bow
    changes by microns within a pixel's footprint, so one offset serves all its samples."""
    sx, sy = view.scale_xy
    cx, cy = view.centre_mm
    R = view.R_cb
    dz = R[0, 2] * nx + R[1, 2] * ny + R[2, 2]
    slope_x = (R[0, 0] * nx + R[1, 0] * ny + R[2, 0]) / dz
    slope_y = (R[0, 1] * nx + R[1, 1] * ny + R[2, 1]) / dz
    px = cx + (q0[0] / q0[2] - cx) * sx                 # physical plane point, board frame
    py = cy + (q0[1] / q0[2] - cy) * sy
    hx, hy = px, py
    for _ in range(BOW_ITERATIONS):
        w = board_bow_mm(hx, hy, (cx, cy), view.bow_radius_mm, view.bow_mm)
        hx, hy = px + w * slope_x, py + w * slope_y
    return (hx - px) / sx, (hy - py) / sy


def _inv2x2(J: np.ndarray) -> np.ndarray:
    """Inverse of a stack of 2x2 matrices (N,2,2), closed form."""
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    out = np.empty_like(J)
    out[:, 0, 0], out[:, 1, 1] = J[:, 1, 1] / det, J[:, 0, 0] / det
    out[:, 0, 1], out[:, 1, 0] = -J[:, 0, 1] / det, -J[:, 1, 0] / det
    return out


def _board_derivatives(q: np.ndarray, q_du: np.ndarray, q_dv: np.ndarray):
    """d(bx, by)/du and d(bx, by)/dv (mm per pixel) of the dehomogenized board point."""
    b = q[:2] / q[2]
    return (q_du[:2] - b * q_du[2]) / q[2], (q_dv[:2] - b * q_dv[2]) / q[2]


def background_texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A wall-like reflectance (H, W) float32: smooth large-scale shading plus fine grain."""
    coarse = rng.uniform(0.25, 0.45, size=(9, 11)).astype(np.float32)
    smooth = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    grain = rng.normal(0.0, 0.02, size=(height // 4, width // 4)).astype(np.float32)
    grain = cv2.resize(grain, (width, height), interpolation=cv2.INTER_LINEAR)
    return np.clip(smooth + grain, 0.02, 0.95)


def vignette_map(width: int, height: int, strength: float) -> np.ndarray:
    """Relative illumination (H, W) float32 falling by ``strength`` at the frame corners."""
    xs = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / (width / 2)
    ys = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / (height / 2)
    r2 = (ys[:, None] ** 2 + xs[None, :] ** 2) / 2
    return (1.0 - strength * r2).astype(np.float32)


def expose(reflectance: np.ndarray, light: np.ndarray, profile: NoiseProfile,
           rng: np.random.Generator, bit_depth: int = 8) -> np.ndarray:
    """Sensor model: reflectance x relative light -> electrons, shot + read noise, DN, integers.

    ``light`` is the relative illumination map (1 = nominal at a white square); a white square
    at nominal light gives ``profile.white_dn`` on an 8-bit scale. 16 bits scales by 257.
    Fused OpenCV array operations keep a full frame at a few tens of milliseconds.
    """
    reflectance = np.asarray(reflectance, dtype=np.float32)
    light = np.asarray(light, dtype=np.float32)
    electrons = cv2.multiply(reflectance, light, scale=profile.signal_e / WHITE)
    if profile.shot_noise or profile.read_noise_e > 0:
        var = np.maximum(electrons, 0.0) if profile.shot_noise else np.zeros_like(electrons)
        var += np.float32(profile.read_noise_e**2)
        sigma = cv2.sqrt(var)
        unit = rng.standard_normal(electrons.shape, dtype=np.float32)
        cv2.accumulateProduct(sigma, unit, electrons)
    depth = 257.0 if bit_depth == 16 else 1.0
    scale = profile.white_dn / profile.signal_e * depth
    offset = profile.black_dn * depth
    np.maximum(electrons, np.float32(-offset / scale), out=electrons)   # no negative DN
    if bit_depth == 8:
        return cv2.convertScaleAbs(electrons, alpha=scale, beta=offset)    # rounds and saturates
    dn = electrons * np.float32(scale) + np.float32(offset)
    np.clip(dn, 0, 65535, out=dn)
    return np.rint(dn).astype(np.uint16)


def _refraction(view: BoardInView, xs: np.ndarray, ys: np.ndarray, du: np.ndarray,
                dv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Add the slow refraction's image shift and board-scale mode to a sampling displacement.

    The displacement is where a pixel's ray is bent from, so an image shifted by +s samples at
    -s (the shimmer's sign convention is immaterial, this one is not)."""
    (su, sv), k = view.image_shift_px, view.image_scale
    if not (su or sv or k):
        return du, dv
    cu, cv = view.image_centre_px
    du = du - su - k * (xs[None, :] - cu)
    dv = dv - sv - k * (ys[:, None] - cv)
    return du, dv


def reflectance_frame(views: Sequence[BoardInView], intr: Intrinsics, background: np.ndarray,
                      profile: NoiseProfile, rng: np.random.Generator,
                      capture_rng: np.random.Generator | None = None,
                      prism=NO_PRISM) -> np.ndarray:
    """The grey reflectance (H, W) float32 each pixel sees: the boards over the background, with
    shimmer and blur; :func:`expose` then adds light and noise (a colour camera's filter array
    comes between, pipeline/simulation/_cfa.py).

    ``rng`` draws this frame's shimmer (and then, in :func:`expose`, its noise); ``capture_rng``,
    made afresh from the same seed for every frame of a capture, draws the slow shimmer common
    to the whole burst.
    """
    height, width = background.shape
    reflectance = background.copy()
    blur = profile.blur_sigma_px
    pad = 3 + int(np.ceil(4 * blur))
    for view in views:
        box = board_box_px(view, intr, width, height, pad, prism)
        x0, y0, x1, y1 = box
        if x1 <= x0 or y1 <= y0:
            continue
        xs, ys = np.arange(x0, x1, dtype=float), np.arange(y0, y1, dtype=float)
        du, dv = shimmer_field(xs, ys, rng, profile.shimmer_px, profile.shimmer_wavelength_px)
        if capture_rng is not None and profile.shimmer_capture_px > 0:
            cu, cv = shimmer_field(xs, ys, capture_rng, profile.shimmer_capture_px,
                                   profile.shimmer_wavelength_px)
            du, dv = du + cu, dv + cv
        du, dv = _refraction(view, xs, ys, du, dv)
        shimmer = (du, dv) if np.any(du) or np.any(dv) else None
        patch = render_board_patch(view, intr, box, reflectance, profile.supersample, shimmer,
                                   prism)
        if blur > 0:
            patch = cv2.GaussianBlur(patch, (0, 0), blur, borderType=cv2.BORDER_REPLICATE)
        reflectance[y0:y1, x0:x1] = patch
    return reflectance
