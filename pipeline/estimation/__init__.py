"""Estimation: solver options and default sigmas, the paper's closed forms (``stationary``,
``target``, ``tilt``), the method registry and dispatch, and intrinsic calibration. The factor
graph is the ``pipeline.estimation.graph`` subpackage (it needs gtsam; importing this package
does not import it).
"""

from pipeline.estimation._calibrate import (
    calibrate_corners,
    calibrate_images,
)
from pipeline.estimation._closed_forms import (
    BoardPoses,
    board_pose_candidates,
    board_poses,
    empty_result,
    level_basis,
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
    INTRINSICS_ATTR,
    K1_SIGMA,
    K2_SIGMA,
    P_SIGMA,
    PIER_ROTATION_SIGMA_DEG,
    PRINCIPAL_POINT_SIGMA_PX,
    SolveOptions,
    intrinsics_from_list,
    intrinsics_list,
)
from pipeline.estimation._registry import (
    Method,
    MissingDependencyError,
    UnknownMethodError,
    get_method,
    method_names,
    register_method,
    solve,
    solve_function,
    unregister_method,
)

__all__ = [
    "CORNER_SIGMA_PX",
    "FOCAL_SIGMA_PX",
    "INTRINSICS_ATTR",
    "K1_SIGMA",
    "K2_SIGMA",
    "PIER_ROTATION_SIGMA_DEG",
    "PRINCIPAL_POINT_SIGMA_PX",
    "P_SIGMA",
    "BoardPoses",
    "Method",
    "MissingDependencyError",
    "SolveOptions",
    "UnknownMethodError",
    "board_pose_candidates",
    "board_poses",
    "calibrate_corners",
    "calibrate_images",
    "empty_result",
    "get_method",
    "intrinsics_from_list",
    "intrinsics_list",
    "level_basis",
    "method_names",
    "register_method",
    "solve",
    "solve_function",
    "solve_translation",
    "tilt_constrained_poses",
    "tilt_increment_rvec",
    "tilt_outliers",
    "tilt_up_vectors",
    "unregister_method",
    "usable_corners",
]
