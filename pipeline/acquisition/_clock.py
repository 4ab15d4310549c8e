"""The camera clock on the host clock: offset and drift fitted to (camera time, arrival) pairs.

Pure functions: ``fit_camera_clock`` gives a ``ClockMap``; ``frame_times_us`` stamps frames
with it. Used by the acquisition engine (pipeline/acquire.py), which keeps the pairs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from plugins.base import Frame

MAX_DRIFT = 1e-3               # |slope − 1| above this is not a clock (1000 ppm)
MAX_CLOCK_SCATTER_US = 20_000.0  # median lag above the envelope beyond this: not a usable clock
DRIFT_MIN_SPAN_S = 30.0        # fit the drift only over at least this much camera time
ENVELOPE_QUANTILE = 2.0        # percent: the offset follows the earliest arrivals
ENVELOPE_KEEP_PERCENT = 25.0   # refit the drift on the earliest quarter of arrivals ...
ENVELOPE_ITERATIONS = 2        # ... this many times (the lower envelope is a sharp line)


@dataclass(frozen=True)
class ClockMap:
    """host_us = host_ref_us + offset_us + slope × (camera_us − camera_ref_us)."""

    camera_ref_us: int
    host_ref_us: int
    offset_us: float
    slope: float
    rms_us: float              # scatter of arrivals about the envelope (latency jitter)
    n_pairs: int
    valid: bool
    reason: str = ""

    def to_host(self, camera_time_us) -> np.ndarray:
        """Host time (µs, int64) of camera timestamps."""
        dc = np.asarray(camera_time_us, dtype=np.int64) - self.camera_ref_us
        return self.host_ref_us + np.round(self.offset_us + self.slope * dc).astype(np.int64)

    @property
    def drift_ppm(self) -> float:
        return (self.slope - 1.0) * 1e6

    def attrs(self) -> dict:
        """JSON-able form stored in ``raw/<camera>`` attrs under ``clock_map``."""
        return {**dataclasses.asdict(self), "drift_ppm": self.drift_ppm,
                "model": "host_us = host_ref_us + offset_us + slope*(camera_us - camera_ref_us)"}


def fit_camera_clock(camera_time_us, host_time_us, *,
                     drift_min_span_s: float = DRIFT_MIN_SPAN_S) -> ClockMap:
    """Offset and drift of the camera clock from (camera time, host arrival) pairs.

    Arrival lags the camera's stamp by a transfer time plus a non-negative jitter, so the fit
    follows the lower envelope: least squares, refitted on the earliest quarter of arrivals,
    then the offset moved down to a low quantile of the residuals. Below
    ``drift_min_span_s`` of camera time the slope is 1 (drift is unobservable).
    """
    cam = np.asarray(camera_time_us, dtype=np.int64)
    host = np.asarray(host_time_us, dtype=np.int64)
    n = len(cam)
    if n == 0:
        return ClockMap(0, 0, 0.0, 1.0, np.nan, 0, False, "no camera timestamps")
    cam_ref, host_ref = int(cam[0]), int(host[0])
    dc = (cam - cam_ref).astype(np.float64)
    dh = (host - host_ref).astype(np.float64)
    span_s = (dc.max() - dc.min()) / 1e6
    if n >= 3 and span_s >= drift_min_span_s:
        keep = np.ones(n, dtype=bool)
        for _ in range(ENVELOPE_ITERATIONS + 1):
            intercept, slope = _line(dc[keep], dh[keep])
            residual = dh - (intercept + slope * dc)
            lower = residual <= np.percentile(residual, ENVELOPE_KEEP_PERCENT)
            if lower.sum() < 10:
                break
            keep = lower
    else:
        slope = 1.0
        intercept = float(np.mean(dh - dc))
    residual = dh - (intercept + slope * dc)
    floor = float(np.percentile(residual, ENVELOPE_QUANTILE))
    rms = float(np.sqrt(np.mean((residual - floor) ** 2)))
    # the median, not the RMS: one arrival late by 55 ms on a loaded host made a 5-pair fit
    # 'not a clock' and stamped that burst with arrivals (seen in CI)
    scatter = float(np.median(residual - floor))
    valid, reason = True, ""
    if not abs(slope - 1.0) <= MAX_DRIFT:
        valid, reason = False, f"slope {slope:.6g} is not a clock (>{MAX_DRIFT * 1e6:.0f} ppm)"
    elif not scatter <= MAX_CLOCK_SCATTER_US:
        valid, reason = False, f"arrival scatter {scatter / 1e3:.1f} ms about the fit"
    return ClockMap(cam_ref, host_ref, float(intercept + floor), float(slope), rms, n,
                    valid, reason)


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares (intercept, slope) of y over x, centred for conditioning."""
    xm, ym = x.mean(), y.mean()
    denom = float(np.sum((x - xm) ** 2))
    slope = float(np.sum((x - xm) * (y - ym)) / denom) if denom > 0 else 1.0
    return float(ym - slope * xm), slope


def frame_times_us(frames: list[Frame], clock: ClockMap | None) -> np.ndarray:
    """Each frame's host time: its mapped camera timestamp when the mapping holds, else arrival."""
    out = np.array([f.time_us for f in frames], dtype=np.int64)
    if clock is not None and clock.valid:
        cam = np.array([f.camera_time_us for f in frames], dtype=np.int64)
        has = cam >= 0
        out[has] = clock.to_host(cam[has])
    return out
