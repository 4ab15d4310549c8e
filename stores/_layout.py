"""Names, attributes and codecs of the campaign store layout (docs/architecture.md)."""

from __future__ import annotations

import importlib.metadata
from datetime import UTC, datetime

import numpy as np
from zarr.codecs import BloscCodec, Crc32cCodec, ZstdCodec

from pipeline.core import config_hash

FORMAT = "hivbdm-campaign"
FORMAT_VERSION = 1
TIME_UNITS = "microseconds since 1970-01-01"
CALENDAR = "proleptic_gregorian"
SERIES_CHUNK = 8192        # samples per chunk of a time series (tilt at 10 Hz: ~14 min)
ROW_CHUNK = 4096           # rows per chunk of per-frame index arrays and events
DETECTION_CHUNK = 256      # frames per chunk of detections/corners_px

# Compressors by name; "zstd-1" is the default (fast; ratio is set by sensor noise anyway).
CODECS = {
    "zstd-1": lambda: [ZstdCodec(level=1)],
    "zstd-3": lambda: [ZstdCodec(level=3)],
    "blosc-lz4": lambda: [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle")],
    "blosc-zstd1": lambda: [BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle")],
    "none": lambda: None,
}
DEFAULT_CODEC = "zstd-1"
FRAME_CHECKSUM = "crc32c"  # frames end with a CRC32C of their stored bytes: a damaged chunk is
                           # an error on read, never pixels (groups created before: no checksum)


def frame_codecs(codec: str) -> list:
    """The bytes-to-bytes codecs of a frame chunk: the compressor, then the checksum."""
    return [*(CODECS[codec]() or []), Crc32cCodec()]

# (units, long_name) of the variables of the built-in sections.
KNOWN_VARIABLES = {
    "tilt_x_deg": ("deg", "inclination of the tilt sensor x axis above the horizontal"),
    "tilt_y_deg": ("deg", "inclination of the tilt sensor y axis above the horizontal"),
    "temperature_c": ("degC", "temperature reported by the sensor"),
    "displacement_mm": ("mm", "LVDT displacement"),
}

# Units implied by a name's suffix, for plugin variables declared without metadata.
SUFFIX_UNITS = {"_mm": "mm", "_deg": "deg", "_px": "pixel", "_c": "degC", "_s": "s",
                "_us": "us", "_hz": "Hz", "_v": "V", "_ma": "mA", "_pa": "Pa", "_rad": "rad"}


def time_attrs(long_name: str) -> dict:
    """Attributes that make xarray decode an int64 µs variable exactly to datetime64."""
    return {"units": TIME_UNITS, "calendar": CALENDAR, "long_name": long_name}


def package_version() -> str:
    """The installed hivbdm version (``0+unknown`` when run from an uninstalled tree)."""
    try:
        return importlib.metadata.version("hivbdm")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


def utc_now_iso() -> str:
    """Creation times in provenance: ISO 8601 UTC with a Z."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def provenance(campaign_yaml: str | None) -> dict:
    """Flat provenance attributes carried by every group (flat so NetCDF export keeps them)."""
    return {
        "package": "hivbdm",
        "package_version": package_version(),
        "created": utc_now_iso(),
        "config_hash": config_hash(campaign_yaml),
    }


def variable_attrs(name: str, declared: dict[str, tuple[str, str]] | None) -> dict:
    """``units`` and ``long_name`` of a series variable: declared, built-in or from its suffix."""
    if declared and name in declared:
        units, long_name = declared[name]
        return {"units": units, "long_name": long_name}
    if name in KNOWN_VARIABLES:
        units, long_name = KNOWN_VARIABLES[name]
        return {"units": units, "long_name": long_name}
    for suffix, units in SUFFIX_UNITS.items():
        if name.endswith(suffix):
            return {"units": units, "long_name": name.replace("_", " ")}
    raise ValueError(
        f"variable {name!r} has no (units, long_name): pass variables={{{name!r}: (units, long_name)}}"
    )


def as_time_us(value, n: int | None = None) -> np.ndarray:
    """Int64 µs since the epoch from ints or datetime64, broadcast to ``n`` rows if given."""
    arr = np.asarray(value)
    if np.issubdtype(arr.dtype, np.datetime64):
        arr = arr.astype("datetime64[us]").astype(np.int64)
    elif not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"time must be integer microseconds or datetime64, got {arr.dtype}")
    arr = arr.astype(np.int64)
    return per_row(arr, n) if n is not None else np.atleast_1d(arr)


def per_row(value, n: int, dtype=None) -> np.ndarray:
    """A (n,) array from a scalar or a length-n sequence; other lengths are errors."""
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim == 0:
        return np.full(n, arr, dtype=arr.dtype)
    if arr.shape != (n,):
        raise ValueError(f"expected {n} values, got shape {arr.shape}")
    return arr
