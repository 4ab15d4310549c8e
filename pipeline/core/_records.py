"""What the campaign store hands out: typed, read-only records of committed rows.

``stores.CampaignStore`` returns these and the acquisition and processing rooms read them;
arrays inside are not copied (frozen means no rebinding, not read-only arrays). Comparison
is by identity (``eq=False``): arrays have no single truth value.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class FrameIndex:
    """The per-frame index of a camera section ``raw/<section>``, one row per committed frame.

    ``time_us`` (N,) int64 host time µs since the epoch; ``capture`` (N,) int64 burst number;
    ``status`` (N,) int8 FrameStatus; ``camera_time_us`` (N,) int64 camera timestamp (-1
    unknown); ``source`` (N,) str file the frame was imported from ('' when acquired).
    """

    section: str
    time_us: np.ndarray
    capture: np.ndarray
    status: np.ndarray
    camera_time_us: np.ndarray
    source: np.ndarray

    @classmethod
    def empty(cls, section: str) -> FrameIndex:
        """The index of a section without frames."""
        none = np.zeros(0, np.int64)
        return cls(section, time_us=none, capture=none, status=np.zeros(0, np.int8),
                   camera_time_us=none, source=np.zeros(0, str))

    def __len__(self) -> int:
        return len(self.time_us)

    def captures(self) -> np.ndarray:
        """Capture numbers with at least one frame, sorted."""
        return np.unique(self.capture) if len(self) else np.zeros(0, np.int64)


@dataclass(frozen=True, eq=False)
class Series:
    """Samples of a time-series section ``raw/<section>`` (tilt, lvdt, a plugin's).

    ``time_us`` (N,) int64 µs since the epoch; ``variables[name]`` (N,) per variable
    (``tilt_x_deg``, ``displacement_mm``...); ``units[name]`` its stored ``units`` attribute.
    """

    section: str
    time_us: np.ndarray
    variables: Mapping[str, np.ndarray]
    units: Mapping[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.time_us)

    def __contains__(self, name: str) -> bool:
        return name in self.variables


@dataclass(frozen=True, eq=False)
class Detections:
    """Board detections, one row per detected frame and one column per target.

    ``frame`` (N,) int64 index into ``raw/<camera_section>``; ``time_us``, ``capture`` (N,)
    int64 as in the frame index; ``corners_px`` (N, T, K, 2) float32 canonical order (x, y),
    NaN where missing; ``status`` (N, T) int8 FrameStatus; ``residual_px`` (N, T) float32 RMS
    board-fit residual. ``targets`` names the T columns.
    """

    targets: tuple[str, ...]
    frame: np.ndarray
    time_us: np.ndarray
    capture: np.ndarray
    corners_px: np.ndarray
    status: np.ndarray
    residual_px: np.ndarray
    camera_section: str = "camera"

    def __len__(self) -> int:
        return len(self.frame)
