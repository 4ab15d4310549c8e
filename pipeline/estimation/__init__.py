"""Estimation: solver options and default sigmas, the paper's closed forms (``stationary``,
``target``, ``tilt``), the method dispatch and intrinsic calibration. The factor graph is
the ``pipeline.estimation.graph`` subpackage (it needs gtsam).
"""

from pipeline.estimation._calibrate import (
    calibrate_corners,
    calibrate_images,
)
from pipeline.estimation._closed_forms import (
    METHODS,
    BoardPoses,
    board_pose_candidates,
    board_poses,
    capture_windows,
    empty_result,
    level_basis,
    solve,
    solve_translation,
    tilt_constrained_poses,
    tilt_increment_rvec,
    tilt_outliers,
    tilt_up_vectors,
    usable_corners,
)
from pipeline.estimation._options import (
    CORNER_SIGMA_PX,
    FOCAL_SIGMA_PX,
    K1_SIGMA,
    K2_SIGMA,
    P_SIGMA,
    PIER_ROTATION_SIGMA_DEG,
    PRINCIPAL_POINT_SIGMA_PX,
    SolveOptions,
)

__all__ = [
    "CORNER_SIGMA_PX",
    "FOCAL_SIGMA_PX",
    "K1_SIGMA",
    "K2_SIGMA",
    "METHODS",
    "PIER_ROTATION_SIGMA_DEG",
    "PRINCIPAL_POINT_SIGMA_PX",
    "P_SIGMA",
    "BoardPoses",
    "SolveOptions",
    "board_pose_candidates",
    "board_poses",
    "calibrate_corners",
    "calibrate_images",
    "capture_windows",
    "empty_result",
    "level_basis",
    "solve",
    "solve_translation",
    "tilt_constrained_poses",
    "tilt_increment_rvec",
    "tilt_outliers",
    "tilt_up_vectors",
    "usable_corners",
]
