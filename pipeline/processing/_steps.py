"""Processing steps on a campaign store: the I/O edges around the pure detect/solve/compose code.

Each function here is what one Prefect task does (pipeline/flows.py); they also run without
Prefect. Frames are streamed capture by capture, so memory does not grow with the campaign.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import Campaign, config_hash, parse_campaign
from pipeline.core import CaptureData, FrameStatus, Quality, UserError
from pipeline.detection import TargetSpec, Tracker, average_burst
from pipeline.estimation import SolveOptions, solve
from pipeline.processing._compose import compose_results

log = logging.getLogger("hivbdm.process")

METHODS = ("stationary", "target", "tilt", "graph")

# The slow part of shimmer (common to a burst's frames, so no burst averages it) relative to the
# per-frame board-scale scatter: the default of processing.slow_shimmer_ratio. Measured on
# rendered bursts by benchmarks/burst_sigma.py: ~0.5 on the `default` profile (long waves),
# ~0.3 on `paper` (short waves); a site property (docs/estimation.md).
SLOW_SHIMMER_RATIO = 0.5
PRIOR_DOF = 24   # weight (dof) of the campaign median in each capture's board-scale sigma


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


def load_campaign_for(store, config_path: str | None = None) -> tuple[Campaign, str]:
    """The campaign of a store: the YAML stored with the data, or an explicit override file."""
    from pathlib import Path


    if config_path:
        text, name = Path(config_path).read_text(), config_path
    else:
        text, name = store.campaign_yaml(), f"{store.path} (stored campaign.yaml)"
        if not text:
            raise UserError(f"{store.path}: no campaign configuration stored; pass --config")
    return parse_campaign(text, name, validate_plugins=False), text


def target_specs(campaign: Campaign):

    roles = campaign.roles()
    return [TargetSpec(name=n, cols=t.cols, rows=t.rows, square_mm=t.square_mm,
                       roi=tuple(t.roi) if t.roi else None, role=roles[n])
            for n, t in campaign.targets.items()]


def captures_in_store(store) -> np.ndarray:
    """Capture numbers with at least one committed frame, sorted."""
    index = store.frame_index("camera")
    return np.unique(index["capture"]) if len(index["capture"]) else np.zeros(0, dtype=np.int64)


def pending_detection(store) -> np.ndarray:
    """Frames (indices into raw/camera) not yet detected."""
    index = store.frame_index("camera")
    n = len(index["capture"])
    det = store.read_detections()
    done = np.zeros(n, dtype=bool)
    if det is not None and len(det["frame"]):
        done[det["frame"][det["frame"] < n]] = True
    return np.flatnonzero(~done)


def _seed_tracker(tracker, store, names: list[str]) -> None:
    """Start tracking from the last detected positions (re-runs on a growing campaign)."""
    det = store.read_detections()
    if det is None or not len(det["frame"]):
        return
    for j, name in enumerate(det["targets"]):
        if name not in names:
            continue
        ok = np.flatnonzero(det["status"][:, j] <= FrameStatus.PARTIAL)
        if len(ok):
            tracker.seed(name, det["corners_px"][ok[-1], j])


def detect_frames(store, campaign: Campaign, frames: np.ndarray, batch: int = 10) -> dict[str, int]:
    """Detect both targets in the given frames (in order) and append the detections."""

    specs = target_specs(campaign)
    names = [s.name for s in specs]
    tracker = Tracker(specs, (campaign.camera.height, campaign.camera.width))
    _seed_tracker(tracker, store, names)
    index = store.frame_index("camera")
    kmax = max(s.cols * s.rows for s in specs)
    counts = {s.name: 0 for s in FrameStatus}
    rows: list[tuple] = []

    def flush() -> None:
        if not rows:
            return
        idx, corners, status, resid = zip(*rows)
        idx = np.asarray(idx)
        store.append_detections(idx, index["time_us"][idx], index["capture"][idx], names,
                                np.stack(corners).astype(np.float32), np.stack(status).astype(np.int8),
                                np.stack(resid).astype(np.float32))
        rows.clear()

    for i in frames:
        i = int(i)
        corners = np.full((len(names), kmax, 2), np.nan, dtype=np.float32)
        status = np.full(len(names), FrameStatus.UNREADABLE, dtype=np.int8)
        resid = np.full(len(names), np.nan, dtype=np.float32)
        if index["status"][i] == FrameStatus.OK:
            found = tracker.detect(store.read_frame("camera", i))
            for j, name in enumerate(names):
                d = found[name]
                corners[j, : len(d.corners_px)] = d.corners_px
                status[j], resid[j] = int(d.status), d.residual_px
        for s in status:
            counts[FrameStatus(int(s)).name] += 1
        rows.append((i, corners, status, resid))
        if len(rows) >= batch:
            flush()
    flush()
    return counts


@dataclass
class Assembled:
    data: CaptureData
    capture: np.ndarray
    synced: dict[str, np.ndarray]
    notes: list[str] = field(default_factory=list)


TILT_SIGMA_LOOSE = 5.0   # tilt.sigma_deg over this many times the readings' burst scatter (or
                         # under half of it): say so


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


def _window_means(t_us: np.ndarray, values: dict[str, np.ndarray], t0: np.ndarray, t1: np.ndarray):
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


def assemble(store, campaign: Campaign, reference: int | None = None) -> Assembled:
    """Burst-average the detections per capture and synchronize tilt, temperature and LVDT."""

    det = store.read_detections()
    if det is None or not len(det["frame"]):

        raise UserError(f"{store.path}: no detections to solve (no frames imported?)")
    names = list(det["targets"])
    caps = np.unique(det["capture"])
    roles = campaign.roles()
    boards = {n: campaign.targets[n].board() for n in names}
    C = len(caps)
    corners = {n: np.full((C, boards[n].n_corners, 2), np.nan) for n in names}
    frame_sigma = {n: np.full(C, np.nan) for n in names}
    board_dof = {n: np.zeros(C) for n in names}
    n_used = {n: np.zeros(C) for n in names}
    t_mean = np.zeros(C, dtype=np.int64)
    t0 = np.zeros(C, dtype=np.int64)
    t1 = np.zeros(C, dtype=np.int64)
    used = np.zeros(C, dtype=np.int16)
    rejected = np.zeros(C, dtype=np.int16)
    quality = np.full(C, int(Quality.OK), dtype=np.int8)
    half_period_us = int(0.5e6 / campaign.camera.burst.fps)
    order = np.argsort(det["capture"], kind="stable")
    bounds = np.searchsorted(det["capture"][order], caps)
    bounds = np.append(bounds, len(order))
    for c in range(C):
        rows = order[bounds[c]: bounds[c + 1]]
        times = det["time_us"][rows]
        t_mean[c] = int(times.mean())
        t0[c], t1[c] = times.min() - half_period_us, times.max() + half_period_us
        frame_used = np.zeros(len(rows), dtype=bool)
        for j, n in enumerate(names):
            k = boards[n].n_corners
            avg = average_burst(det["corners_px"][rows, j, :k].astype(float), det["status"][rows, j])
            corners[n][c] = avg.mean
            frame_sigma[n][c], board_dof[n][c] = avg.frame_board_sigma_px, avg.board_dof
            n_used[n][c] = avg.n_used
            frame_used |= ~avg.rejected & (det["status"][rows, j] <= FrameStatus.PARTIAL)
            if avg.n_used == 0:
                quality[c] = max(quality[c], Quality.MISSING_TARGET)
            elif avg.rejected.any() or (det["status"][rows, j] != FrameStatus.OK).any():
                quality[c] = max(quality[c], Quality.DEGRADED)
        used[c] = frame_used.sum()
        rejected[c] = len(rows) - used[c]
        if (det["status"][rows] == FrameStatus.UNREADABLE).all():
            quality[c] = Quality.UNREADABLE

    rho = campaign.processing.slow_shimmer_ratio
    sigma = {n: effective_corner_sigma_px(shrunk_sigma_px(frame_sigma[n], board_dof[n]), n_used[n], rho)
             for n in names}
    synced: dict[str, np.ndarray] = {"frames_used": used, "frames_rejected": rejected}
    notes: list[str] = []
    tilt = None
    if "tilt" in store.sections():
        s = store.read_series("tilt")
        m = _window_means(s["time_us"], {k: s[k] for k in ("tilt_x_deg", "tilt_y_deg", "temperature_c")
                                         if k in s}, t0, t1)
        synced.update(m)
        tilt = np.stack([m["tilt_x_deg"], m["tilt_y_deg"]], axis=1)
        if campaign.tilt is not None:
            scatter = burst_scatter_sigma_deg(
                s["time_us"], np.stack([s["tilt_x_deg"], s["tilt_y_deg"]], axis=1), t0, t1)
            note = tilt_sigma_note(campaign.tilt.sigma_deg, scatter)
            if note:
                log.warning("%s", note)
                notes.append(note)
    if "lvdt" in store.sections():
        s = store.read_series("lvdt")
        synced["lvdt_mm"] = _window_means(s["time_us"], {"d": s["displacement_mm"]}, t0, t1)["d"]

    ref = campaign.reference_capture if reference is None else reference
    ref_pos = np.flatnonzero(caps == ref)
    if not len(ref_pos):

        raise UserError(f"reference capture {ref} is not in the store (captures {caps.min()}–{caps.max()})")
    cam = campaign.camera
    if cam.intrinsics is None:

        raise UserError("camera.intrinsics missing: calibrate first (docs/estimation.md)")
    tilt_kw = {}
    if campaign.tilt is not None:
        tilt_kw = {"tilt_deg": tilt, "tilt_sigma_deg": campaign.tilt.sigma_deg,
                   "R_cs": campaign.tilt.R_cs, "temperature_c": synced.get("temperature_c")}
    data = CaptureData(
        time_us=t_mean, corners_px=corners, boards=boards, roles={n: roles[n] for n in names},
        intrinsics=cam.intrinsics.to_intrinsics(), reference=int(ref_pos[0]),
        corner_sigma_px=sigma, intrinsics_sigma=cam.intrinsics_sigma, quality=quality, **tilt_kw,
    )
    return Assembled(data=data, capture=caps, synced=synced, notes=notes)


def solve_method(method: str, assembled: Assembled, campaign: Campaign):
    """Run one method (pure solver) on assembled captures."""
    from dataclasses import replace


    options = replace(SolveOptions(), corner_sigma_px=campaign.processing.corner_sigma_px,
                      pier_rotation=campaign.processing.pier_rotation,
                      drift_sigma_mm=campaign.processing.camera_drift_sigma_mm,
                      window_captures=campaign.processing.window_captures)
    result = solve(method, assembled.data, options)
    if method == "graph":
        result.notes[:0] = assembled.notes
    return result


def store_result(store, method: str, result, assembled: Assembled, yaml_text: str) -> None:

    ds = compose_results(result, capture=assembled.capture, time_us=assembled.data.time_us,
                         synced=assembled.synced,
                         provenance={"config_hash": config_hash(yaml_text),
                                     "reference_capture": int(assembled.capture[assembled.data.reference])})
    store.write_results(method, ds)
    for note in result.notes:
        log.info("%s: %s", method, note)


def check_methods(methods: list[str], campaign: Campaign, explicit: bool) -> list[str]:
    """Refuse `tilt` without a tilt section (or drop it from `all`), with a clear message."""

    if campaign.tilt is None and "tilt" in methods:
        if explicit:
            raise UserError("method 'tilt' needs a tilt sensor: the campaign has no tilt section")
        methods = [m for m in methods if m != "tilt"]
        log.warning("no tilt section: skipping method 'tilt'; 'graph' runs without tilt factors")
    return methods


def summarize(method: str, result) -> str:
    """One line per method: captures solved, flagged, median one-sigma."""
    q = np.asarray(result.quality)
    solved = int(np.sum(q <= Quality.DEGRADED))
    sig = np.concatenate([s for s in result.sigma_mm.values()]) if result.sigma_mm else np.zeros((0, 3))
    med = np.nanmedian(sig, axis=0) if np.isfinite(sig).any() else np.full(3, np.nan)
    flagged = {Quality(int(v)).name.lower(): int(np.sum(q == v)) for v in np.unique(q) if v > Quality.DEGRADED}
    extra = f", flagged {flagged}" if flagged else ""
    sig_txt = "" if not np.isfinite(med).any() else \
        f", median sigma x/y/z {med[0]:.3f}/{med[1]:.3f}/{med[2]:.3f} mm"
    return f"{method}: {solved}/{len(q)} captures solved{sig_txt}{extra}"
