"""The graph's variables: their keys, the mm-to-metre unit, the level frame's up, and the
gtsam values built from the pipeline's arrays. Every other module of the graph builds on these.

Keys are GTSAM's symbol shorthands: ``C`` camera poses W_i, ``N`` the moving boards' poses
N_i, ``H`` the stationary boards' poses, ``P`` board points, ``K`` the calibration.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import C, H, K, N, P

from pipeline.core import Intrinsics

MM = 1e-3                       # metres per millimetre
UP_L = np.array([0.0, -1.0, 0.0])
CAPTURES_PER_TARGET = 1_000_000  # moving-board keys: N(target * this + capture)
CORNERS_PER_BOARD = 1000         # point keys: P(board * this + corner)
CAL_KEY_INDEX = 0


def cam_key(i: int) -> int:
    """W_i, the camera pose at capture i."""
    return C(i)


def mov_key(j: int, i: int) -> int:
    """N_i of moving target j: its pose at capture i, inverted."""
    return N(j * CAPTURES_PER_TARGET + i)


def stat_key(b: int) -> int:
    """H_b, stationary board b's constant pose seen from the level frame."""
    return H(b)


def point_key(b: int, k: int) -> int:
    """Corner k of board b (stationary boards first), on a tight prior."""
    return P(b * CORNERS_PER_BOARD + k)


def cal_key() -> int:
    """The shared Cal3DS2 calibration."""
    return K(CAL_KEY_INDEX)


def pose(R: np.ndarray, t_mm: np.ndarray) -> gtsam.Pose3:
    """A Pose3 from a rotation and a translation in mm."""
    return gtsam.Pose3(gtsam.Rot3(np.asarray(R, dtype=float)), np.asarray(t_mm, dtype=float) * MM)


def cal3ds2(intr: Intrinsics) -> gtsam.Cal3DS2:
    """Intrinsics as GTSAM's Cal3DS2 (no skew; OpenCV's k3 is folded into the corners)."""
    return gtsam.Cal3DS2(intr.fx, intr.fy, 0.0, intr.cx, intr.cy, *intr.dist[:4])


def intrinsics(cal: gtsam.Cal3DS2, k3: float) -> Intrinsics:
    """A Cal3DS2 back to Intrinsics; OpenCV's k3 (Cal3DS2 has none) is carried over."""
    k = cal.k()
    return Intrinsics(cal.fx(), cal.fy(), cal.px(), cal.py(), (k[0], k[1], k[2], k[3], k3))
