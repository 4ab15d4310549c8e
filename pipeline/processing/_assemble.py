"""Assembly of captures: the detections averaged per burst, their corner sigmas, and the tilt
and LVDT readings synchronised with each burst. Pure functions: records in, records out.

``assemble_captures`` is what a solve needs; ``pipeline.processing._steps.assemble`` is its
I/O shell (it reads the store).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pipeline.config import SLOW_SHIMMER_RATIO, Campaign
from pipeline.core import Board, CaptureData, Detections, FrameStatus, Quality, Series, UserError
from pipeline.detection import average_burst, corner_floor_px
from pipeline.processing._noise import TiltNoise, tilt_noise_from_series

PRIOR_DOF = 24           # weight (dof) of the campaign median in each capture's board-scale sigma
TILT_SIGMA_LOOSE = 5.0   # tilt.sigma_deg over this many times the readings' burst scatter (or
                         # under half of it): say so
ALLAN_PAD_US = 1_000_000          # tilt Allan deviation: readings this long (or 2 bursts) either side
TILT_SIGMA_FALLBACK_DEG = 0.005   # tilt.sigma_deg unset and no series dense enough to measure it
TILT_VARIABLES = ("tilt_x_deg", "tilt_y_deg", "temperature_c")


@dataclass(frozen=True, eq=False)
class AssembledCaptures:
    """A campaign ready to solve: the solvers' input ``data`` (one row per capture), the
    capture numbers (C,), the burst-mean sensor readings and frame counts ``synced`` (C,) that
    go into the results, and notes for the log and the graph's results."""

    data: CaptureData
    capture: np.ndarray
    synced: Mapping[str, np.ndarray]
    notes: tuple[str, ...] = ()
    tilt_noise: TiltNoise | None = None     # the sensor's own noise (its Allan deviation)


@dataclass(frozen=True, eq=False)
class BurstMeans:
    """The detections averaged per capture; C captures in increasing order.

    ``time_us`` (C,) mean frame time; ``window_us`` (C, 2) [t0, t1] the burst widened by half a
    frame period, over which sensor readings are averaged; per target ``corners_px`` (C, K, 2)
    NaN where missing, ``frame_board_sigma_px`` (C,) with ``board_dof`` (C,) degrees of
    freedom and ``frames_used_by`` (C,) frames averaged; ``frames_used``, ``frames_rejected``
    (C,) frames of the burst used by any target or by none; ``quality`` (C,) Quality.
    """

    capture: np.ndarray
    time_us: np.ndarray
    window_us: np.ndarray
    corners_px: dict[str, np.ndarray]
    frame_board_sigma_px: dict[str, np.ndarray]
    board_dof: dict[str, np.ndarray]
    frames_used_by: dict[str, np.ndarray]
    frames_used: np.ndarray
    frames_rejected: np.ndarray
    quality: np.ndarray


def shrunk_sigma_px(sigma_px: np.ndarray, dof: np.ndarray, prior_dof: int = PRIOR_DOF) -> np.ndarray:
    """Per-capture sigmas pulled toward the campaign's pooled one: (dof s² + dof0 s0²) / (dof + dof0).

    A 2- or 3-frame burst has 4-8 dof: its own sigma scatters by 25-35%, and weights that noisy
    make the sigmas' tails wrong. s0² is the dof-weighted mean of s² (unbiased; a median of s
    with 4 dof is 8% low). Captures without a scatter (one frame) get s0."""
    sigma_px, dof = np.asarray(sigma_px, dtype=float), np.asarray(dof, dtype=float)
    ok = np.isfinite(sigma_px) & (dof > 0)
    if not ok.any():
        return np.full(sigma_px.shape, np.nan)
    d = np.where(ok, dof, 0.0)
    s2 = np.where(ok, sigma_px, 0.0) ** 2
    s0_2 = float(np.sum(d * s2) / np.sum(d))
    return np.sqrt((d * s2 + prior_dof * s0_2) / (d + prior_dof))


def effective_corner_sigma_px(frame_board_sigma_px: np.ndarray, n_frames: np.ndarray,
                              slow_ratio: float = SLOW_SHIMMER_RATIO) -> np.ndarray:
    """The i.i.d. corner sigma (C,) the solvers should use for burst-mean corners.

    s √(1/n + ρ²): the board-scale per-frame sigma s averages down over n frames, the slow
    shimmer (ρ s) does not. The plain per-corner scatter made graph sigmas ~2.2× too small."""
    n = np.maximum(np.asarray(n_frames, dtype=float), 1.0)
    return np.asarray(frame_board_sigma_px, dtype=float) * np.sqrt(1.0 / n + slow_ratio**2)


def average_bursts(det: Detections, boards: Mapping[str, Board], burst_fps: float) -> BurstMeans:
    """Average each capture's frames per target (outlier frames rejected) and flag its quality."""
    names = list(det.targets)
    caps = np.unique(det.capture)
    C = len(caps)
    corners = {n: np.full((C, boards[n].n_corners, 2), np.nan) for n in names}
    frame_sigma = {n: np.full(C, np.nan) for n in names}
    board_dof = {n: np.zeros(C) for n in names}
    n_used = {n: np.zeros(C) for n in names}
    t_mean = np.zeros(C, dtype=np.int64)
    window = np.zeros((C, 2), dtype=np.int64)
    used = np.zeros(C, dtype=np.int16)
    rejected = np.zeros(C, dtype=np.int16)
    quality = np.full(C, int(Quality.OK), dtype=np.int8)
    half_period_us = int(0.5e6 / burst_fps)
    order = np.argsort(det.capture, kind="stable")
    bounds = np.append(np.searchsorted(det.capture[order], caps), len(order))
    for c in range(C):
        rows = order[bounds[c]: bounds[c + 1]]
        times = det.time_us[rows]
        t_mean[c] = int(times.mean())
        window[c] = times.min() - half_period_us, times.max() + half_period_us
        frame_used = np.zeros(len(rows), dtype=bool)
        for j, n in enumerate(names):
            status = det.status[rows, j]
            avg = average_burst(det.corners_px[rows, j, :boards[n].n_corners].astype(float), status)
            corners[n][c] = avg.mean
            frame_sigma[n][c], board_dof[n][c] = avg.frame_board_sigma_px, avg.board_dof
            n_used[n][c] = avg.n_used
            frame_used |= ~avg.rejected & (status <= FrameStatus.PARTIAL)
            if avg.n_used == 0:
                quality[c] = max(quality[c], Quality.MISSING_TARGET)
            elif avg.rejected.any() or (status != FrameStatus.OK).any():
                quality[c] = max(quality[c], Quality.DEGRADED)
        used[c] = frame_used.sum()
        rejected[c] = len(rows) - used[c]
        if (det.status[rows] == FrameStatus.UNREADABLE).all():
            quality[c] = Quality.UNREADABLE
    return BurstMeans(capture=caps, time_us=t_mean, window_us=window, corners_px=corners,
                      frame_board_sigma_px=frame_sigma, board_dof=board_dof, frames_used_by=n_used,
                      frames_used=used, frames_rejected=rejected, quality=quality)


def corner_sigmas_px(bursts: BurstMeans, slow_ratio: float = SLOW_SHIMMER_RATIO) -> dict[str, np.ndarray]:
    """Per target, the corner sigma (C,) of each capture: shrunk toward the campaign's, then
    floored by the slow shimmer no burst averages, and by the detector's own systematic error
    for the board's square size (``corner_floor_px``, 8-bit figures: common to a burst, added
    in quadrature; docs/detection.md)."""
    out = {}
    for n, s in bursts.frame_board_sigma_px.items():
        sigma = effective_corner_sigma_px(shrunk_sigma_px(s, bursts.board_dof[n]),
                                          bursts.frames_used_by[n], slow_ratio)
        floor = corner_floor_px(bursts.corners_px[n])
        out[n] = np.where(np.isfinite(floor), np.hypot(sigma, floor), sigma)
    return out


def burst_scatter_sigma_deg(t_us: np.ndarray, tilt_deg: np.ndarray, t0: np.ndarray,
                            t1: np.ndarray) -> float:
    """Median over captures of a burst-mean reading's white noise: the samples' scatter inside
    each window [t0, t1] over sqrt(n), both axes pooled; NaN if no window has 3 samples."""
    lo = np.searchsorted(t_us, t0, side="left")
    hi = np.searchsorted(t_us, t1, side="right")
    out = []
    for a, b in zip(lo, hi):
        w = tilt_deg[a:b]
        w = w[np.isfinite(w).all(axis=1)]
        if len(w) >= 3:
            out.append(np.sqrt(np.mean(np.var(w, axis=0, ddof=1)) / len(w)))
    return float(np.median(out)) if out else float("nan")


def tilt_sigma_note(configured_deg: float, scatter_deg: float) -> str | None:
    """A note when tilt.sigma_deg and the readings' own burst scatter disagree badly."""
    if not np.isfinite(scatter_deg) or scatter_deg <= 0:
        return None
    if configured_deg > TILT_SIGMA_LOOSE * scatter_deg:
        return (f"tilt.sigma_deg {configured_deg:g} deg is {configured_deg / scatter_deg:.0f}x the "
                f"burst-mean scatter of the readings ({scatter_deg:.2g} deg): the graph weighs the "
                "targets' pitch over the sensor's; set it to that scatter plus the sensor's slow "
                "drift between captures (docs/sensors.md)")
    if configured_deg < 0.5 * scatter_deg:     # a few samples per burst: a noisy scatter
        return (f"tilt.sigma_deg {configured_deg:g} deg is below the burst-mean scatter of the "
                f"readings ({scatter_deg:.2g} deg): the graph over-trusts the sensor")
    return None


def window_means(t_us: np.ndarray, values: Mapping[str, np.ndarray], t0: np.ndarray,
                 t1: np.ndarray) -> dict[str, np.ndarray]:
    """Mean of each series over [t0, t1] per capture (NaN where no sample falls inside)."""
    out = {k: np.full(len(t0), np.nan) for k in values}
    if len(t_us) == 0:
        return out
    lo = np.searchsorted(t_us, t0, side="left")
    hi = np.searchsorted(t_us, t1, side="right")
    for k, v in values.items():
        v = np.asarray(v, dtype=float)
        csum = np.concatenate([[0.0], np.cumsum(np.nan_to_num(v))])
        cnt = np.concatenate([[0], np.cumsum(np.isfinite(v))])
        n = cnt[hi] - cnt[lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            out[k] = np.where(n > 0, (csum[hi] - csum[lo]) / np.maximum(n, 1), np.nan)
    return out


def _tilt_deg(series: Series) -> np.ndarray:
    """(N, 2) tilt_x_deg, tilt_y_deg of a tilt series."""
    return np.stack([series.variables["tilt_x_deg"], series.variables["tilt_y_deg"]], axis=1)


def assemble_captures(det: Detections, campaign: Campaign, *, tilt: Series | None = None,
                      lvdt: Series | None = None, reference: int | None = None) -> AssembledCaptures:
    """Burst-average the detections per capture and synchronise tilt, temperature and LVDT.

    ``tilt`` and ``lvdt`` are the store's ``raw/tilt`` and ``raw/lvdt`` (None when absent);
    ``reference`` overrides the campaign's reference capture. No detections, a reference
    capture not among them or missing intrinsics is a UserError.
    """
    if not len(det):
        raise UserError("no detections to solve (no frames imported?)")
    caps = np.unique(det.capture)
    ref = campaign.reference_capture if reference is None else reference
    ref_pos = np.flatnonzero(caps == ref)
    if not len(ref_pos):
        raise UserError(f"reference capture {ref} is not in the store (captures {caps.min()}–{caps.max()})")
    cam = campaign.camera
    if cam.intrinsics is None:
        raise UserError("camera.intrinsics missing: calibrate first (docs/estimation.md)")

    names = list(det.targets)
    roles = campaign.roles()
    boards = {n: campaign.targets[n].board() for n in names}
    bursts = average_bursts(det, boards, cam.burst.fps)
    t0, t1 = bursts.window_us[:, 0], bursts.window_us[:, 1]
    synced: dict[str, np.ndarray] = {"frames_used": bursts.frames_used,
                                     "frames_rejected": bursts.frames_rejected}
    notes: list[str] = []
    tilt_deg, tilt_noise, tilt_sigma = None, None, TILT_SIGMA_FALLBACK_DEG
    if tilt is not None:
        synced.update(window_means(tilt.time_us, {k: tilt.variables[k] for k in TILT_VARIABLES
                                                  if k in tilt}, t0, t1))
        tilt_deg = np.stack([synced["tilt_x_deg"], synced["tilt_y_deg"]], axis=1)
        if campaign.tilt is not None:
            readings = _tilt_deg(tilt)
            pad = np.maximum(ALLAN_PAD_US, 2 * (t1 - t0))       # the readings around each burst
            tilt_noise = tilt_noise_from_series(
                tilt.time_us, readings, samples_per_window(tilt.time_us, t0, t1),
                (float(bursts.time_us.max() - bursts.time_us.min()) * 1e-6) if len(t0) else 0.0,
                windows_us=np.stack([t0 - pad, t1 + pad], axis=1))
            if campaign.tilt.sigma_deg is not None:
                tilt_sigma = campaign.tilt.sigma_deg
                scatter = burst_scatter_sigma_deg(tilt.time_us, readings, t0, t1)
                note = tilt_sigma_note(campaign.tilt.sigma_deg, scatter)
                if note:
                    notes.append(note)
            elif tilt_noise is not None:
                tilt_sigma = tilt_noise.sigma_deg
            else:
                notes.append(f"tilt.sigma_deg not set and the tilt series has too few dense "
                             f"segments for its Allan deviation: using {TILT_SIGMA_FALLBACK_DEG:g} deg")
    if lvdt is not None:
        synced["lvdt_mm"] = window_means(lvdt.time_us, {"d": lvdt.variables["displacement_mm"]},
                                         t0, t1)["d"]

    tilt_kw = {}
    if campaign.tilt is not None:
        tilt_kw = {"tilt_deg": tilt_deg, "tilt_sigma_deg": tilt_sigma,
                   "R_cs": campaign.tilt.R_cs, "temperature_c": synced.get("temperature_c")}
    data = CaptureData(
        time_us=bursts.time_us, corners_px=bursts.corners_px, boards=boards,
        roles={n: roles[n] for n in names}, intrinsics=cam.intrinsics.to_intrinsics(),
        reference=int(ref_pos[0]),
        corner_sigma_px=corner_sigmas_px(bursts, slow_shimmer_ratio(campaign)),
        intrinsics_sigma=cam.intrinsics_sigma, quality=bursts.quality, **tilt_kw,
    )
    return AssembledCaptures(data=data, capture=bursts.capture, synced=synced, notes=tuple(notes),
                             tilt_noise=tilt_noise)


def slow_shimmer_ratio(campaign: Campaign) -> float:
    """ρ of the corner sigmas: the campaign's, else the default start value (the graph's
    variance components then scale the sigmas)."""
    rho = campaign.processing.slow_shimmer_ratio
    return SLOW_SHIMMER_RATIO if rho is None else rho


def samples_per_window(t_us: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> float:
    """Median number of readings inside the capture windows [t0, t1] (what a burst mean averages)."""
    n = np.searchsorted(t_us, t1, side="right") - np.searchsorted(t_us, t0, side="left")
    n = n[n > 0]
    return float(np.median(n)) if len(n) else 1.0
