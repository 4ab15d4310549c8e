"""Status codes stored with detections and quality flags stored with results (CF flag style)."""

from __future__ import annotations

from enum import IntEnum


class FrameStatus(IntEnum):
    """Per frame and target, stored in ``detections/status`` and ``raw/camera/status``."""

    OK = 0          # every corner found
    PARTIAL = 1     # some corners found with their correct indices, the rest NaN
    MISSING = 2     # target not found: corners NaN
    REJECTED = 3    # found, but disagreed with the rest of its burst (outlier)
    UNREADABLE = 4  # frame could not be read or was incomplete


class Quality(IntEnum):
    """Per capture, stored in ``results/<method>/quality``."""

    OK = 0
    DEGRADED = 1        # solved, but some frames or corners were dropped
    MISSING_TARGET = 2  # a needed target was not found in any frame of the capture: NaN
    FEW_CORNERS = 3     # too few corners for a pose: NaN
    SOLVER_FAILED = 4   # the optimizer did not converge or the system was singular: NaN
    NO_TILT = 5         # method needs tilt and none was synchronized with this capture: NaN
    UNREADABLE = 6      # no frame of the capture could be read: NaN


def flag_attrs(enum: type[IntEnum], long_name: str) -> dict:
    """CF attributes describing an IntEnum stored as int8."""
    return {
        "long_name": long_name,
        "units": "1",
        "flag_values": [int(m) for m in enum],
        "flag_meanings": " ".join(m.name.lower() for m in enum),
    }
