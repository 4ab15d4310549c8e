"""Small shared types: pixel boxes and detection windows, the host clock, the config hash."""

from __future__ import annotations

import hashlib
import time
from typing import Annotated

from pydantic import AfterValidator

from pipeline.core._redact import redact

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


def config_hash(campaign_yaml: str | None) -> str:
    """First 16 hex digits of the SHA-256 of the campaign YAML text ('' when there is none):
    the ``config_hash`` provenance of every store group and result."""
    if campaign_yaml is None:
        return ""
    # of the redacted text: the same for a file and for the store's copy, and no secret's digest
    return hashlib.sha256(redact(campaign_yaml).encode("utf-8")).hexdigest()[:16]


# Colour cameras deliver a Bayer mosaic. `camera.color` in the campaign names it; the store
# records the 2×2 pattern of the mosaic's top-left pixels (the ``color_filter`` attribute of
# raw/<camera>), read row by row: "RGGB" is R G on row 0, G B on row 1.
COLOR_FILTERS: dict[str, str | None] = {
    "mono": None,
    "bayer_rg": "RGGB",
    "bayer_gr": "GRBG",
    "bayer_gb": "GBRG",
    "bayer_bg": "BGGR",
}


def color_filter_of(color: str) -> str | None:
    """The 2×2 pattern ("RGGB", ...) of a ``camera.color`` value; None for a mono camera."""
    try:
        return COLOR_FILTERS[color]
    except KeyError:
        known = ", ".join(COLOR_FILTERS)
        raise ValueError(f"unknown camera colour {color!r}; known: {known}") from None
