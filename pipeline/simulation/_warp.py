"""Quick exact renders of checkerboards through a homography, with corner truth, for detection tests.

Independent of the full simulator (pipeline/simulation/_render.py): each output pixel is the mean of
``ss`` × ``ss`` samples of an analytic checkerboard mapped through the inverse homography, so
corner truth is exact (pixel centres at integer coordinates, OpenCV convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core import Intrinsics, rot_x, rot_y, rot_z

LAB_INTRINSICS = Intrinsics(fx=10416.7, fy=10416.7, cx=1296.0, cy=1024.0)
FRAME_SHAPE = (2048, 2592)  # (H, W) of the paper's camera


@dataclass(frozen=True)
class SynthBoard:
    """A board to render: ``H_px_sq`` maps board coordinates in squares (inner corner (c, r) at
    (c, r)) to pixels; ``margin_sq`` is the white border beyond the outer squares."""

    H_px_sq: np.ndarray
    cols: int = 5
    rows: int = 4
    margin_sq: float = 0.75

    def corners_px(self) -> np.ndarray:
        """True inner corners (cols*rows, 2) in canonical order (index = row * cols + col)."""
        rr, cc = np.mgrid[0 : self.rows, 0 : self.cols]
        return apply_homography(self.H_px_sq, np.stack([cc.ravel(), rr.ravel()], 1).astype(float))

    def outline_px(self) -> np.ndarray:
        """Corners (4, 2) of the board including its margin, in pixels."""
        m = 1.0 + self.margin_sq
        box = np.array([[-m, -m], [self.cols - 1 + m, -m],
                        [self.cols - 1 + m, self.rows - 1 + m], [-m, self.rows - 1 + m]])
        return apply_homography(self.H_px_sq, box)


def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Map points (N, 2) through a 3×3 homography."""
    p = np.c_[xy, np.ones(len(xy))] @ np.asarray(H, dtype=float).T
    return p[:, :2] / p[:, 2:3]


def pose_homography(
    center_px: tuple[float, float], *, distance_mm: float = 9750.0, square_mm: float = 31.75,
    cols: int = 5, rows: int = 4, roll_deg: float = 0.0, yaw_deg: float = 0.0,
    pitch_deg: float = 0.0, intr: Intrinsics = LAB_INTRINSICS,
) -> np.ndarray:
    """Homography (squares -> px) of a board whose centre images at ``center_px``, seen by a pinhole."""
    R_cb = rot_z(np.radians(roll_deg)) @ rot_y(np.radians(yaw_deg)) @ rot_x(np.radians(pitch_deg))
    ray = np.array([(center_px[0] - intr.cx) / intr.fx, (center_px[1] - intr.cy) / intr.fy, 1.0])
    centre_b = np.array([(cols - 1) / 2, (rows - 1) / 2, 0.0]) * square_mm
    t_cb = ray * distance_mm - R_cb @ centre_b
    H = intr.K @ np.c_[R_cb[:, 0] * square_mm, R_cb[:, 1] * square_mm, t_cb]
    return H / H[2, 2]


def render_radiance(
    shape: tuple[int, int], boards: list[SynthBoard], *, black: float = 0.08, white: float = 0.85,
    background: float = 0.45, ss: int = 4, ss_edge: int = 24,
) -> np.ndarray:
    """Float32 image in [0, 1]: a flat background with the boards.

    Pixels are box-filtered with ``ss``×``ss`` samples, and those next to any change of the
    coarse image again with ``ss_edge``×``ss_edge`` (coarse supersampling alone biases corners
    by several 0.01 px, and misses edges that pass between its samples).
    """
    img = np.full(shape, background, dtype=np.float32)
    for b in boards:
        out = b.outline_px()
        x0, y0 = np.maximum(np.floor(out.min(0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(out.max(0)).astype(int) + 2, [shape[1], shape[0]])
        if x1 <= x0 or y1 <= y0:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1]
        val, inside = _box_samples(b, xs.ravel(), ys.ravel(), ss, black, white, background)
        coarse = val.mean(1).reshape(y1 - y0, x1 - x0)
        kernel = np.ones((3, 3), np.uint8)
        edge = (cv2.dilate(coarse, kernel) != cv2.erode(coarse, kernel)).ravel()  # near any change
        patch = val.mean(1)
        ex, ey = xs.ravel()[edge], ys.ravel()[edge]
        fine = np.empty(len(ex), dtype=np.float32)
        for i in range(0, len(ex), 2048):                  # bounded memory: 2048 px at a time
            v, _ = _box_samples(b, ex[i:i + 2048], ey[i:i + 2048], ss_edge, black, white, background)
            fine[i:i + 2048] = v.mean(1)
        patch[edge] = fine
        patch = patch.reshape(y1 - y0, x1 - x0)
        inside = inside.reshape(y1 - y0, x1 - x0)
        img[y0:y1, x0:x1] = np.where(inside, patch, img[y0:y1, x0:x1])
    return img


def _box_samples(
    b: SynthBoard, xs: np.ndarray, ys: np.ndarray, ss: int, black: float, white: float,
    background: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Radiance at ss×ss samples over each pixel (N, ss*ss), and whether the pixel touches the board."""
    offs = ((np.arange(ss) + 0.5) / ss - 0.5).astype(np.float32)
    ox, oy = np.meshgrid(offs, offs)
    sx = xs.astype(np.float32)[:, None] + ox.ravel()[None]
    sy = ys.astype(np.float32)[:, None] + oy.ravel()[None]
    Hi = np.linalg.inv(b.H_px_sq).astype(np.float32)
    wgt = Hi[2, 0] * sx + Hi[2, 1] * sy + Hi[2, 2]
    u = (Hi[0, 0] * sx + Hi[0, 1] * sy + Hi[0, 2]) / wgt
    v = (Hi[1, 0] * sx + Hi[1, 1] * sy + Hi[1, 2]) / wgt
    m = b.margin_sq
    on_board = (u > -1 - m) & (u < b.cols + m) & (v > -1 - m) & (v < b.rows + m)
    on_squares = (u > -1) & (u < b.cols) & (v > -1) & (v < b.rows)
    dark = (((np.floor(u) + np.floor(v)).astype(np.int32) & 1) == 0) & on_squares
    val = np.where(on_board, np.where(dark, np.float32(black), np.float32(white)),
                   np.float32(background))
    return val, on_board.any(1)


def to_uint8(
    radiance: np.ndarray, *, gain: float | np.ndarray = 1.0, noise_dn: float = 1.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Sensor model: radiance × gain × 255 plus Gaussian noise (DN), clipped to uint8."""
    rng = rng if rng is not None else np.random.default_rng(0)
    dn = radiance * np.asarray(gain, dtype=np.float32) * 255.0
    if noise_dn > 0:
        dn = dn + rng.normal(0.0, noise_dn, radiance.shape).astype(np.float32)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def two_board_scene(
    shift_px: tuple[float, float] = (0.0, 0.0), *, roll_deg: float = 0.0, moving_dx_px: float = 0.0,
) -> tuple[SynthBoard, SynthBoard]:
    """The lab layout: the moving board left of centre, the stationary one right, shifted together."""
    sx, sy = shift_px
    moving = SynthBoard(pose_homography((1100.0 + sx + moving_dx_px, 1000.0 + sy),
                                        roll_deg=roll_deg, yaw_deg=8.0, pitch_deg=-5.0))
    stationary = SynthBoard(pose_homography((1500.0 + sx, 1060.0 + sy), distance_mm=9850.0,
                                            roll_deg=roll_deg, yaw_deg=-6.0, pitch_deg=4.0))
    return moving, stationary
