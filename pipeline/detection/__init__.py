"""Two-target checkerboard detection: target search, the tracker, corner refinement, burst
averaging and the luminance of a colour camera's mosaic, with corners in the contract's
canonical order.
"""

from pipeline.detection._board import (
    canonical_order,
    fit_homography,
)
from pipeline.detection._burst import (
    BurstAverage,
    affine_basis,
    average_burst,
    board_scale_sigma_px,
)
from pipeline.detection._mosaic import (
    DEFAULT_LUMINANCE,
    LUMINANCE_METHODS,
    luminance,
)
from pipeline.detection._search import (
    TargetDetection,
    TargetSpec,
    box_around,
    detect_target,
)
from pipeline.detection._track import (
    Tracker,
)

__all__ = [
    "DEFAULT_LUMINANCE",
    "LUMINANCE_METHODS",
    "BurstAverage",
    "TargetDetection",
    "TargetSpec",
    "Tracker",
    "affine_basis",
    "average_burst",
    "board_scale_sigma_px",
    "box_around",
    "canonical_order",
    "detect_target",
    "fit_homography",
    "luminance",
]
