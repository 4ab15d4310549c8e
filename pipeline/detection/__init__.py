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
from pipeline.detection._systematic import (
    corner_floor_px,
    square_px_of,
    systematic_floor_px,
)
from pipeline.detection._track import (
    Tracker,
)

# Recorded with the detections (store attrs ``detector_version``): bump it when a change to
# detection changes the corners it finds, so stored detections are known to be stale.
DETECTOR_VERSION = "2"   # 2: edge lines from column centroids (was a band TLS fit)

__all__ = [
    "DEFAULT_LUMINANCE",
    "DETECTOR_VERSION",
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
    "corner_floor_px",
    "detect_target",
    "fit_homography",
    "luminance",
    "square_px_of",
    "systematic_floor_px",
]
