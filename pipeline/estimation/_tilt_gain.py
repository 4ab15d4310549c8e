"""The tilt sensor's gain, estimated from the campaign itself (issue 10, item 3).

The stationary boards see the camera's pitch and roll change from capture to capture; the CX-1
reads the same change through its own errors: a scale error per axis, a cross-axis
sensitivity, a mounting misalignment about gravity (which mixes the two axes) and a bias. For
small angles all of these are one affine map of the camera's tilt seen through the nominal
mounting:

    reading_i = offset + G · tilt_i + noise,        G ≈ I (2×2), tilt_i in deg

``tilt_i`` comes from vision only: the reference capture's 'up' vector (from its reading)
carried to capture i by the stationary boards' rotation, ``R_cb_i · R_cb_refᵀ``. The fit is
least squares over the captures (each axis on [1, tilt_x, tilt_y]), once more without the
readings more than 5 robust sigmas off; G's covariance comes from the residual scatter.

The offset needs no correction (a constant tilt is absorbed by the boards' tilts w.r.t. the
level frame, docs/estimation.md); G does, once the campaign's tilt range has determined it: a
1% scale error on a 2° swing is 0.02°, four times the CX-1's burst noise. G is *applied*
(readings mapped back, ``corrected_tilt_deg``) only when it is determined to better than
``GAIN_SIGMA_MAX`` per element and differs from I by more than ``SIGNIFICANCE`` of its sigma;
otherwise the nominal mounting stands and the estimate is only reported. Pure functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core import CaptureData, tilt_from_up_camera, up_camera_from_tilt
from pipeline.estimation._closed_forms import BoardPoses, tilt_outliers

GAIN_SIGMA_MAX = 0.01       # one-sigma of a gain element below which G is determined
SIGNIFICANCE = 3.0          # |G - I| in sigmas above which the correction is applied
MIN_CAPTURES = 8
OUTLIER_SIGMAS = 5.0
TILT_GAIN_ATTR = "tilt_gain"    # a result attribute: the gain a solve estimated (JSON)


@dataclass(frozen=True)
class TiltGain:
    """``reading = offset_deg + gain · tilt`` fitted on ``n`` captures spanning ``span_deg``
    of camera tilt per axis; ``applied`` says whether the solve used G⁻¹ on the readings,
    ``reason`` why (or why not)."""

    gain: np.ndarray            # (2, 2)
    gain_sigma: np.ndarray      # (2, 2)
    offset_deg: np.ndarray      # (2,)
    residual_deg: float         # one-sigma scatter of a reading about the fit
    span_deg: np.ndarray        # (2,) max - min of the vision tilt per axis
    n: int
    applied: bool
    reason: str

    def as_dict(self) -> dict:
        sigma = [[round(float(v), 6) if np.isfinite(v) else None for v in row] for row in self.gain_sigma]
        return {"gain": self.gain.round(6).tolist(), "gain_sigma": sigma,      # None: undetermined
                "offset_deg": self.offset_deg.round(6).tolist(),
                "residual_deg": round(float(self.residual_deg), 6),
                "span_deg": self.span_deg.round(4).tolist(), "captures": self.n,
                "applied": self.applied, "reason": self.reason}

    @classmethod
    def from_dict(cls, d: dict) -> TiltGain:
        sigma = [[np.inf if v is None else v for v in row] for row in d["gain_sigma"]]
        return cls(np.asarray(d["gain"], float), np.asarray(sigma, float),
                   np.asarray(d["offset_deg"], float), float(d["residual_deg"]),
                   np.asarray(d["span_deg"], float), int(d["captures"]), bool(d["applied"]),
                   str(d["reason"]))


def vision_tilt_deg(data: CaptureData, stationary: dict[str, BoardPoses]) -> np.ndarray:
    """(C, 2) the CX-1 reading the camera's tilt would give through the nominal mounting, from
    the stationary boards' rotations relative to the reference capture (mean 'up' over the
    boards), anchored on the reference capture's reading; NaN where no board was solved."""
    C, ref = data.n_captures, data.reference
    out = np.full((C, 2), np.nan)
    if data.tilt_deg is None or not np.isfinite(data.tilt_deg[ref]).all():
        return out
    up_ref = up_camera_from_tilt(*data.tilt_deg[ref], data.R_cs)
    for i in range(C):
        ups = [p.R_cb[i] @ p.R_cb[ref].T @ up_ref for p in stationary.values()
               if p.ok(i) and p.ok(ref)]
        if ups:
            out[i] = tilt_from_up_camera(np.mean(ups, axis=0), data.R_cs)
    return out


def _fit(X: np.ndarray, Y: np.ndarray):
    coef, *_ = np.linalg.lstsq(X, Y, rcond=None)            # (3, 2): offset row, then G^T
    res = Y - X @ coef
    dof = max(len(Y) - X.shape[1], 1)
    s = float(np.sqrt((res**2).sum() / (2 * dof)))
    return coef, res, s


def fit_tilt_gain(vision_deg: np.ndarray, reading_deg: np.ndarray) -> TiltGain:
    """G, offset and their sigmas from per-capture vision tilts and burst-mean readings (deg);
    the decision to apply G (module docstring)."""
    vision_deg, reading_deg = np.asarray(vision_deg, float), np.asarray(reading_deg, float)
    ok = np.isfinite(vision_deg).all(axis=1) & np.isfinite(reading_deg).all(axis=1)
    ok &= ~tilt_outliers(reading_deg)
    n = int(ok.sum())
    span = (np.ptp(vision_deg[ok], axis=0) if n else np.zeros(2))
    nominal = {"gain": np.eye(2), "gain_sigma": np.full((2, 2), np.inf), "offset_deg": np.zeros(2),
                   "residual_deg": float("nan"), "span_deg": span, "n": n, "applied": False}
    if n < MIN_CAPTURES:
        return TiltGain(**nominal, reason=f"{n} captures with both a reading and the boards "
                                          f"(< {MIN_CAPTURES}): the nominal mounting is used")
    X = np.column_stack([np.ones(n), vision_deg[ok]])
    Y = reading_deg[ok]
    coef, res, s = _fit(X, Y)
    robust = 1.4826 * float(np.median(np.abs(res - np.median(res, axis=0))))
    keep = (np.abs(res) <= OUTLIER_SIGMAS * max(robust, 1e-9)).all(axis=1)
    if MIN_CAPTURES <= keep.sum() < n:
        X, Y = X[keep], Y[keep]
        coef, res, s = _fit(X, Y)
    try:
        cov = s**2 * np.linalg.inv(X.T @ X)                 # per axis, same design
    except np.linalg.LinAlgError:
        return TiltGain(**nominal, reason="the boards saw no tilt change: the nominal mounting is used")
    sig_row = np.sqrt(np.clip(np.diag(cov), 0.0, None))     # offset, d/dtilt_x, d/dtilt_y
    gain, gain_sigma = coef[1:].T, np.tile(sig_row[1:], (2, 1))
    offset = coef[0]
    worst_sigma = float(gain_sigma.max())
    z = float(np.max(np.abs(gain - np.eye(2)) / np.maximum(gain_sigma, 1e-12)))
    if worst_sigma > GAIN_SIGMA_MAX:
        applied, reason = False, (f"camera tilt range {span[0]:.3f} / {span[1]:.3f} deg determines "
                                  f"the gain to {worst_sigma:.3f} (> {GAIN_SIGMA_MAX}): "
                                  "the nominal mounting is used")
    elif z <= SIGNIFICANCE:
        applied, reason = False, (f"gain within {z:.1f} sigma of the nominal mounting "
                                  f"(sigma {worst_sigma:.4f}): the nominal mounting is used")
    else:
        applied, reason = True, (f"gain {np.round(gain, 4).tolist()} (sigma {worst_sigma:.4f}, "
                                 f"{z:.1f} sigma from the nominal mounting): readings corrected")
    return TiltGain(gain, gain_sigma, offset, s, span, len(Y), applied, reason)


def corrected_tilt_deg(tilt_deg: np.ndarray, gain: TiltGain) -> np.ndarray:
    """Readings mapped back through the fitted gain, ``G⁻¹ (reading − offset)``: the camera's tilt
    through the nominal mounting (unchanged when the gain is not applied)."""
    tilt_deg = np.asarray(tilt_deg, float)
    if not gain.applied:
        return tilt_deg
    return (np.linalg.solve(gain.gain, (tilt_deg - gain.offset_deg).T)).T


def estimate_tilt_gain(data: CaptureData, stationary: dict[str, BoardPoses]) -> TiltGain:
    """The campaign's tilt gain from its stationary boards' poses and its readings."""
    if data.tilt_deg is None:
        return fit_tilt_gain(np.full((data.n_captures, 2), np.nan), np.full((data.n_captures, 2), np.nan))
    return fit_tilt_gain(vision_tilt_deg(data, stationary), data.tilt_deg)
