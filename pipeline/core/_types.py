"""Small shared types: pixel boxes and detection windows, and the host clock."""

from __future__ import annotations

import time
from typing import Annotated

from pydantic import AfterValidator

Window = tuple[int, int, int, int]  # (x0, y0, x1, y1) pixels, end exclusive


def _check_box(v: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    if v[2] <= v[0] or v[3] <= v[1] or min(v) < 0:
        raise ValueError("expected [x0, y0, x1, y1] pixels with x1 > x0 ≥ 0 and y1 > y0 ≥ 0")
    return v


PixelBox = Annotated[tuple[int, int, int, int], AfterValidator(_check_box)]
"""A pixel box [x0, y0, x1, y1] (ROIs of targets and cameras), validated in config models."""


def host_time_us() -> int:
    """The acquisition clock: host wall time, int64 microseconds since the Unix epoch."""
    return time.time_ns() // 1000
