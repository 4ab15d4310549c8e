"""The leaf of the pipeline: frames and geometry, quality codes, measurement records, the
store's records, user errors, signal handling and small shared types. It imports nothing
else of the project.
"""

from pipeline.core._errors import (
    UserError,
)
from pipeline.core._geometry import (
    UP_WORLD,
    Board,
    Intrinsics,
    board_points_mm,
    displacement_eq18,
    distort_normalized,
    project_points,
    rot_x,
    rot_y,
    rot_z,
    rotation_matrix,
    rotation_vector,
    tilt_from_R_wc,
    tilt_from_up_camera,
    up_camera_from_tilt,
)
from pipeline.core._measurements import (
    DEFAULT_MOUNTING,
    CaptureData,
    MethodResult,
    merge_windows,
)
from pipeline.core._quality import (
    FrameStatus,
    Quality,
    flag_attrs,
)
from pipeline.core._records import (
    Detections,
    FrameIndex,
    Series,
)
from pipeline.core._redact import (
    RedactingFilter,
    is_secret_key,
    redact,
    redact_urls,
)
from pipeline.core._signals import (
    relay_signals,
)
from pipeline.core._types import (
    COLOR_FILTERS,
    PixelBox,
    Window,
    color_filter_of,
    config_hash,
    host_time_us,
)

__all__ = [
    "COLOR_FILTERS",
    "DEFAULT_MOUNTING",
    "UP_WORLD",
    "Board",
    "CaptureData",
    "Detections",
    "FrameIndex",
    "FrameStatus",
    "Intrinsics",
    "MethodResult",
    "PixelBox",
    "Quality",
    "RedactingFilter",
    "Series",
    "UserError",
    "Window",
    "board_points_mm",
    "color_filter_of",
    "config_hash",
    "displacement_eq18",
    "distort_normalized",
    "flag_attrs",
    "host_time_us",
    "is_secret_key",
    "merge_windows",
    "project_points",
    "redact",
    "redact_urls",
    "relay_signals",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_matrix",
    "rotation_vector",
    "tilt_from_R_wc",
    "tilt_from_up_camera",
    "up_camera_from_tilt",
]
