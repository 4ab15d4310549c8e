"""Frames, boards, projection and tilt: the conventions every other module shares.

Frames (see docs/architecture.md):
- camera frame: OpenCV, x right, y down, z forward, millimetres;
- board (target) frame: origin at the first inner corner, x along ``cols``, y along
  ``rows``, z = x × y (away from the camera for a board facing it);
- world frame W (simulator only): level, y down along gravity, z forward horizontal.

A pose ``(R_cb, t_cb_mm)`` maps board points into the camera: ``p_cam = R_cb @ p_board + t_cb``
(what ``cv2.solvePnP`` returns; the paper's R^{W}, T^{W}).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

UP_WORLD = np.array([0.0, -1.0, 0.0])  # world y points down along gravity


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera with Brown–Conrady distortion in OpenCV order (k1, k2, p1, p2, k3)."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> np.ndarray:
        return np.asarray(self.dist, dtype=float)


@dataclass(frozen=True)
class Board:
    """A checkerboard with ``cols`` × ``rows`` inner corners spaced ``square_mm``."""

    cols: int
    rows: int
    square_mm: float
    points_mm: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "points_mm", board_points_mm(self.cols, self.rows, self.square_mm))

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows


def board_points_mm(cols: int, rows: int, square_mm: float) -> np.ndarray:
    """Inner-corner coordinates in the board frame, canonical order: index = row * cols + col."""
    rr, cc = np.mgrid[0:rows, 0:cols]
    pts = np.zeros((rows * cols, 3))
    pts[:, 0] = cc.ravel() * square_mm
    pts[:, 1] = rr.ravel() * square_mm
    return pts


def rotation_matrix(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (rad) to matrix."""
    rvec = np.asarray(rvec, dtype=float).reshape(3)
    theta = np.linalg.norm(rvec)
    if theta < 1e-15:
        return np.eye(3) + skew(rvec)
    k = rvec / theta
    K = skew(k)
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Inverse Rodrigues: rotation matrix to rotation vector (rad)."""
    R = np.asarray(R, dtype=float)
    cos_t = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos_t)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-7:
        return w / 2
    if np.pi - theta < 1e-6:
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0))
        i = int(np.argmax(axis))
        axis[np.arange(3) != i] *= np.sign(R[i, np.arange(3) != i] + R[np.arange(3) != i, i])
        return axis / np.linalg.norm(axis) * theta
    return w * theta / (2 * np.sin(theta))


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = np.asarray(v, dtype=float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def project_points(
    points_mm: np.ndarray, R_cb: np.ndarray, t_cb_mm: np.ndarray, intr: Intrinsics
) -> np.ndarray:
    """Project board points (N,3) through pose and distorted pinhole: pixels (N,2)."""
    p_cam = points_mm @ np.asarray(R_cb).T + np.asarray(t_cb_mm).reshape(1, 3)
    return distort_normalized(p_cam[:, :2] / p_cam[:, 2:3], intr)


def distort_normalized(xy: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Apply Brown–Conrady distortion and intrinsics to normalized coordinates (N,2)."""
    k1, k2, p1, p2, k3 = intr.dist
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([intr.fx * xd + intr.cx, intr.fy * yd + intr.cy], axis=1)


def invert_pose(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=float)
    return R.T, -R.T @ np.asarray(t, dtype=float).reshape(3)


# --- tilt sensor -------------------------------------------------------------------------

def tilt_from_up_camera(up_cam: np.ndarray, R_cs: np.ndarray) -> tuple[float, float]:
    """CX-1 reading (tilt_x_deg, tilt_y_deg) for the 'up' unit vector seen in the camera frame.

    tilt_x is the angle of the sensor x axis above the horizontal plane (asin of up·x_s),
    tilt_y the same for the sensor y axis. ``R_cs`` maps sensor to camera: v_c = R_cs @ v_s.
    """
    up_s = np.asarray(R_cs, dtype=float).T @ (np.asarray(up_cam, dtype=float) / np.linalg.norm(up_cam))
    return float(np.degrees(np.arcsin(np.clip(up_s[0], -1, 1)))), float(
        np.degrees(np.arcsin(np.clip(up_s[1], -1, 1)))
    )


def tilt_from_R_wc(R_wc: np.ndarray, R_cs: np.ndarray) -> tuple[float, float]:
    """CX-1 reading for a camera whose orientation in the level world frame is R_wc (v_w = R_wc v_c)."""
    return tilt_from_up_camera(np.asarray(R_wc).T @ UP_WORLD, R_cs)


def up_camera_from_tilt(tilt_x_deg: float, tilt_y_deg: float, R_cs: np.ndarray) -> np.ndarray:
    """Unit 'up' vector in the camera frame from a CX-1 reading (sensor z assumed upward)."""
    sx, sy = np.sin(np.radians(tilt_x_deg)), np.sin(np.radians(tilt_y_deg))
    up_s = np.array([sx, sy, np.sqrt(max(1.0 - sx * sx - sy * sy, 0.0))])
    return np.asarray(R_cs, dtype=float) @ up_s


def displacement_eq18(
    R_m1: np.ndarray, t_m1: np.ndarray, R_s1: np.ndarray, t_s1: np.ndarray,
    R_mi: np.ndarray, t_mi: np.ndarray, R_si: np.ndarray, t_si: np.ndarray,
) -> np.ndarray:
    """Paper Eq. 18: moving-board origin displacement from capture 1 to i, in W_M(t1), mm."""
    p_stat = R_si.T @ (t_mi - t_si)            # origin of M at i in the stationary board frame
    p_cam1 = R_s1 @ p_stat + t_s1              # ... in the camera at the reference capture
    return R_m1.T @ (p_cam1 - t_m1)
