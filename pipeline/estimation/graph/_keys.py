"""The graph's variables: their keys, the mm-to-metre unit, the level frame's up, and the
gtsam values built from the pipeline's arrays.

Everything else in ``pipeline/graph*.py`` builds on these; gtsam is imported on first use
(:func:`_g`), so ``import pipeline.estimation.graph._solve`` stays light.
"""

from __future__ import annotations

import numpy as np

from pipeline.core import Intrinsics

MM = 1e-3                       # metres per millimetre
UP_L = np.array([0.0, -1.0, 0.0])


def _g():
    import gtsam
    import gtsam_unstable

    return gtsam, gtsam_unstable


def cam_key(i: int) -> int:
    return _g()[0].symbol("c", i)


def mov_key(j: int, i: int) -> int:
    return _g()[0].symbol("n", j * 1_000_000 + i)


def stat_key(b: int) -> int:
    return _g()[0].symbol("h", b)


def point_key(b: int, k: int) -> int:
    return _g()[0].symbol("p", b * 1000 + k)


CAL_KEY_INDEX = 0


def cal_key() -> int:
    return _g()[0].symbol("k", CAL_KEY_INDEX)


def _pose(R: np.ndarray, t_mm: np.ndarray):
    gtsam = _g()[0]
    return gtsam.Pose3(gtsam.Rot3(np.asarray(R, dtype=float)), np.asarray(t_mm, dtype=float) * MM)


def _cal3ds2(intr: Intrinsics):
    gtsam = _g()[0]
    return gtsam.Cal3DS2(intr.fx, intr.fy, 0.0, intr.cx, intr.cy, *intr.dist[:4])


def _intrinsics(cal, k3: float) -> Intrinsics:
    """A Cal3DS2 back to Intrinsics; OpenCV's k3 (Cal3DS2 has none) is carried over."""
    k = cal.k()
    return Intrinsics(cal.fx(), cal.fy(), cal.px(), cal.py(), (k[0], k[1], k[2], k[3], k3))
