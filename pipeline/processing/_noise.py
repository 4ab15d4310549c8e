"""The tilt sensor's noise from its own high-rate series: the white part of its Allan deviation
at the burst length, and the random-walk term it shows at longer averaging times. Pure functions.

A burst-mean reading's error is the sensor's white noise (and quantum) averaged over the
burst, which is what the Allan deviation at the burst's averaging time measures (for white
noise it equals the standard deviation of a τ-mean), plus whatever the bias does between
captures. The series is split into its dense segments (the readings around each burst);
within a segment the camera is still, so the true attitude does not enter.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

GAP_FACTOR = 1.5        # a step over this many median sample periods starts a new segment
MIN_SEGMENTS = 3        # fewer usable segments: no estimate



def segments(t_us: np.ndarray) -> list[np.ndarray]:
    """Index runs of a sorted time series sampled at its median period (gaps split them)."""
    t_us = np.asarray(t_us)
    if len(t_us) < 2:
        return [np.arange(len(t_us))]
    dt = np.diff(t_us)
    period = np.median(dt)
    cuts = np.flatnonzero(dt > GAP_FACTOR * period) + 1
    return np.split(np.arange(len(t_us)), cuts)


def allan_variance(x: np.ndarray, m: int) -> tuple[float, int]:
    """Overlapping Allan variance of a uniformly sampled (N,) or (N, k) series at m samples:
    half the mean squared difference of consecutive m-sample means, axes pooled; and the
    number of differences (0 when the series is shorter than 2m)."""
    x = np.asarray(x, dtype=float)
    x = x.reshape(len(x), -1)
    if m < 1 or len(x) < 2 * m:
        return float("nan"), 0
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    means = (c[m:] - c[:-m]) / m
    d = means[m:] - means[:-m]
    return float(0.5 * np.mean(d**2)), d.size


def pooled_allan_deviation(x: np.ndarray, parts: list[np.ndarray], m: int) -> float:
    """Allan deviation at m samples pooled over the segments (weighted by their differences)."""
    num = cnt = 0.0
    for idx in parts:
        v, n = allan_variance(x[idx], m)
        if n:
            num, cnt = num + v * n, cnt + n
    return float(np.sqrt(num / cnt)) if cnt else float("nan")


@dataclass(frozen=True)
class TiltNoise:
    """A burst-mean CX-1 reading's one-sigma (deg): ``sigma_deg`` = ``white_deg``, the white
    part of the Allan deviation at the burst's ``burst_samples``; ``walk_visible`` and
    ``walk_drift_deg`` the random-walk term of the fit (see :func:`tilt_noise_from_series`);
    ``sample_period_s``, ``segments`` used, ``adev_longest_deg`` at ``longest_samples``."""

    sigma_deg: float
    white_deg: float
    walk_drift_deg: float
    walk_visible: bool
    burst_samples: int
    sample_period_s: float
    segments: int
    adev_longest_deg: float
    longest_samples: int

    def as_dict(self) -> dict:
        return asdict(self)


def tilt_noise_from_series(t_us: np.ndarray, tilt_deg: np.ndarray, burst_samples: float,
                           span_s: float, windows_us: np.ndarray | None = None) -> TiltNoise | None:
    """The burst-mean tilt sigma from the sensor's own readings (both axes pooled).

    ``burst_samples`` readings per burst mean (the median count per capture window),
    ``span_s`` the campaign's length; ``windows_us`` (W, 2) [t0, t1] spans to use, one
    segment each (the readings around each burst, where the camera is still; a continuous
    stream has no gaps to split it), else the series' own dense runs. The Allan variance over averaging times of 1 sample to a
    third of the shortest segment is fitted by white noise plus a bias random walk,
    σ_A²(m) = a/m + c·m (least squares weighted by 1/σ_A², both terms ≥ 0). The white part
    at the burst length, √(a/m), is the burst mean's error. A rise at the longest averaging
    time (c·m > a/m/4 there: ``walk_visible``) is a bias random walk *or* the structure moving
    within a segment, which the series alone cannot tell apart; ``walk_drift_deg`` is what a
    walk would amount to over half the campaign, √(3c · span/period / 2), reported, not added
    (extrapolated from seconds to days it would swamp the white part on any segment holding a
    load step). None when fewer than 3 segments hold two bursts' worth of samples."""
    t_us = np.asarray(t_us)
    x = np.asarray(tilt_deg, dtype=float)
    ok = np.isfinite(x).all(axis=1)
    t_us, x = t_us[ok], x[ok]
    m = max(1, round(burst_samples))
    if windows_us is None:
        runs = segments(t_us)
    else:
        lo = np.searchsorted(t_us, np.asarray(windows_us)[:, 0], side="left")
        hi = np.searchsorted(t_us, np.asarray(windows_us)[:, 1], side="right")
        runs = [np.arange(a, b) for a, b in zip(lo, hi)]
    parts = [p for p in runs if len(p) >= 2 * m]
    if len(parts) < MIN_SEGMENTS:
        return None
    period_s = float(np.median(np.concatenate([np.diff(t_us[p]) for p in parts]))) * 1e-6
    longest = max(m, min(len(p) for p in parts) // 3)
    ms = np.unique(np.round(np.geomspace(1, longest, 12)).astype(int))
    avar = np.array([pooled_allan_deviation(x, parts, k) ** 2 for k in ms])
    good = np.isfinite(avar) & (avar > 0)
    a, c = _white_plus_walk(ms[good], avar[good])
    white = float(np.sqrt(a / m))
    visible = bool(c * longest > 0.25 * a / longest)
    drift = float(np.sqrt(3.0 * c * max(span_s, 0.0) / period_s / 2.0)) if visible else 0.0
    return TiltNoise(sigma_deg=white, white_deg=white, walk_drift_deg=drift, walk_visible=visible,
                     burst_samples=m, sample_period_s=period_s, segments=len(parts),
                     adev_longest_deg=float(np.sqrt(avar[-1])) if len(avar) else float("nan"),
                     longest_samples=int(longest))


def _white_plus_walk(m: np.ndarray, avar: np.ndarray) -> tuple[float, float]:
    """(a, c) ≥ 0 of σ_A²(m) = a/m + c·m, least squares in relative terms."""
    m, avar = np.asarray(m, dtype=float), np.asarray(avar, dtype=float)
    if len(m) == 1:
        return float(avar[0] * m[0]), 0.0
    X = np.stack([1.0 / m, m], axis=1) / avar[:, None]
    a, c = np.linalg.lstsq(X, np.ones_like(m), rcond=None)[0]
    if c < 0:           # no walk: white only
        return float(np.sum(1.0 / avar) / np.sum(1.0 / (m * avar**2))), 0.0
    if a < 0:
        return 0.0, float(np.sum(m / avar) / np.sum(m**2 / avar**2))
    return float(a), float(c)
