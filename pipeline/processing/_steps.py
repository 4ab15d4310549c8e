"""Processing steps on a campaign store: the I/O edges around the pure detect/assemble/solve/
compose code.

Each function here is what one Prefect task does (pipeline/processing/flows.py); they also run
without Prefect. Frames are streamed capture by capture, so memory does not grow with the
campaign.
"""

from __future__ import annotations

import functools
import json
import logging
import subprocess
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.acquisition import CALIBRATION_WEAK, WEAK_NOTE_PREFIX
from pipeline.config import Campaign, ConfigError, parse_campaign
from pipeline.core import (
    FrameStatus,
    MethodResult,
    Quality,
    Series,
    UserError,
    color_filter_of,
    config_hash,
    redact,
)
from pipeline.detection import DETECTOR_VERSION
from pipeline.estimation import (
    FOCAL_ATTR,
    INTRINSICS_ATTR,
    NOISE_ATTR,
    TILT_GAIN_ATTR,
    MissingDependencyError,
    SolveOptions,
    TiltGain,
    board_poses,
    corrected_tilt_deg,
    estimate_tilt_gain,
    get_method,
    intrinsics_from_list,
    solve,
    solve_function,
)
from pipeline.processing._assemble import AssembledCaptures, assemble_captures, slow_shimmer_ratio
from pipeline.processing._compose import compose_results, provenance_attrs
from pipeline.processing._incremental import (
    BATCH,
    INCREMENTAL,
    RunPlan,
    append_rows,
    increment_window,
    plan_kind,
    range_attrs,
)
from pipeline.processing._ranges import (
    DetectRange,
    append_range,
    detect_range,
    plan_ranges,
    stored_seed,
    target_specs,
)
from stores import CampaignStore

log = logging.getLogger("hivbdm.process")


@dataclass(frozen=True, eq=False)
class LoadedRun:
    """What one processing run works on: the store opened once, its campaign parsed once
    (``campaign_yaml`` is the text, for provenance) and the frames not yet detected."""

    store: CampaignStore
    campaign: Campaign
    campaign_yaml: str
    pending: np.ndarray


def open_run(store_path: str, config_path: str | None = None, force: bool = False) -> LoadedRun:
    """Open the store for append, load and validate its campaign, and list the frames to
    detect (all of them when ``force`` clears the detections first)."""
    store = CampaignStore.open(store_path, mode="a")
    campaign, text = load_campaign_for(store, config_path)   # validates before any work
    stored = store.detector_version()
    if stored is not None and stored != DETECTOR_VERSION:
        if force:
            log.warning("detections were made by detector version %s, this is %s: re-detecting",
                        stored or "unknown", DETECTOR_VERSION)
        else:
            log.warning("detections were made by detector version %s, this is %s: using them "
                        "as they are; --force re-detects", stored or "unknown", DETECTOR_VERSION)
    if force:
        store.clear_detections()
    return LoadedRun(store, campaign, text, pending_detection(store))


def load_campaign_for(store, config_path: str | None = None) -> tuple[Campaign, str]:
    """The campaign of a store: the YAML stored with the data, or an explicit override file."""
    if config_path:
        try:
            text, name = Path(config_path).read_text(), config_path
        except OSError as exc:
            raise ConfigError(config_path, "", f"cannot read: {exc.strerror or exc}") from None
    else:
        text, name = store.campaign_yaml(), f"{store.path} (stored campaign.yaml)"
        if not text:
            raise UserError(f"{store.path}: no campaign configuration stored; pass --config")
    return parse_campaign(text, name, validate_plugins=False), redact(text)


def pending_detection(store) -> np.ndarray:
    """Frames (indices into raw/camera) not yet detected."""
    n = len(store.frame_index("camera"))
    frame, _ = store.detected()
    done = np.zeros(n, dtype=bool)
    done[frame[frame < n]] = True
    return np.flatnonzero(~done)


def frames_color_filter(store, campaign: Campaign) -> str | None:
    """The Bayer pattern of the stored frames (None: mono), as the store recorded it when the
    frames were written (stores from before colour cameras hold mono frames)."""
    stored = store.color_filter("camera")
    if stored != color_filter_of(campaign.camera.color):
        log.warning("camera.color is %s but the store's frames are %s: using the store's",
                    campaign.camera.color, stored or "mono")
    return stored


def detection_ranges(store, campaign: Campaign, frames: np.ndarray) -> list[DetectRange]:
    """``frames`` cut into the campaign's detection ranges (``processing.detect_range_captures``
    captures each), the first started from the store's last detections (``_ranges``)."""
    names = [s.name for s in target_specs(campaign)]
    return plan_ranges(frames, store.frame_index("camera").capture,
                       campaign.processing.detect_range_captures, stored_seed(store, names))


def detect_frames(store, campaign: Campaign, frames: np.ndarray) -> dict[str, int]:
    """Detect every target in the given frames, range by range in this process, appending each
    range's detections; the counts per ``FrameStatus`` name."""
    pattern = frames_color_filter(store, campaign)
    counts = {s.name: 0 for s in FrameStatus}
    for rng in detection_ranges(store, campaign, frames):
        det = detect_range(store, campaign, rng, pattern)
        append_range(store, det)
        for k, v in det.counts().items():
            counts[k] += v
    return counts


def assemble(store, campaign: Campaign, reference: int | None = None,
             captures: np.ndarray | None = None) -> AssembledCaptures:
    """The store's detections, tilt and LVDT read and assembled into captures (see
    ``assemble_captures``); with ``captures`` only those (an incremental window: its
    detections and the sensor readings of its bursts). Notes are logged as warnings."""
    det = store.read_detections(captures=captures)
    if det is None or not len(det):
        raise UserError(f"{store.path}: no detections to solve (no frames imported?)")
    sections = store.sections()
    spans = None if captures is None else capture_spans_us(det, campaign.camera.burst.fps)
    assembled = assemble_captures(
        det, campaign, reference=reference,
        tilt=read_series_spans(store, "tilt", spans) if "tilt" in sections else None,
        lvdt=read_series_spans(store, "lvdt", spans) if "lvdt" in sections else None)
    weak = calibration_notes(store)
    if weak:
        assembled = replace(assembled, notes=weak + assembled.notes)
    for note in assembled.notes:
        log.warning("%s", note)
    return assembled


def calibration_notes(store) -> tuple[str, ...]:
    """The import's weak-calibration warnings (pipeline/acquisition/_archive.py): the results of
    every method carry them, since every method projects through those intrinsics."""
    messages = [e["message"] for e in store.events("import", CALIBRATION_WEAK)]
    return tuple(dict.fromkeys(messages))


def capture_spans_us(det, burst_fps: float) -> list[tuple[int, int]]:
    """[t0, t1) host-time spans covering runs of consecutive captures of ``det``, widened by
    a frame period (the assembly averages readings over each burst widened by half of one)."""
    caps = np.unique(det.capture)
    pad_us = int(1e6 / burst_fps) + 1
    spans = []
    for run in np.split(caps, np.flatnonzero(np.diff(caps) > 1) + 1):
        t = det.time_us[np.isin(det.capture, run)]
        spans.append((int(t.min()) - pad_us, int(t.max()) + pad_us))
    return spans


def read_series_spans(store, section: str, spans: list[tuple[int, int]] | None) -> Series:
    """``raw/<section>``, whole (``spans`` None) or only the samples inside the spans."""
    if spans is None:
        return store.read_series(section)
    parts = [store.read_series(section, t0, t1) for t0, t1 in spans]
    time_us = np.concatenate([p.time_us for p in parts])
    time_us, first = np.unique(time_us, return_index=True)   # spans may overlap
    variables = {k: np.concatenate([p.variables[k] for p in parts])[first]
                 for k in parts[0].variables}
    return Series(section, time_us=time_us, variables=variables, units=parts[0].units)


def plan_run(run: LoadedRun, method: str, reference: int | None, mode: str = "auto",
             force: bool = False) -> RunPlan:
    """Whether ``method`` appends to its current result (and which captures it solves) or
    re-solves the whole campaign; see ``pipeline.processing._incremental``."""
    if force:
        return RunPlan(BATCH, "--force: everything detected and solved again")
    store, campaign = run.store, run.campaign
    ref = campaign.reference_capture if reference is None else reference
    previous = store.read_results(method)
    _, detected = store.detected()
    detected = np.unique(detected)
    solved = None if previous is None else previous["capture"].values
    kind, reason = plan_kind(
        None if previous is None else previous.attrs, solved, detected,
        config_hash=config_hash(run.campaign_yaml), reference=ref, mode=mode,
        enabled=campaign.processing.incremental,
        needs=(INTRINSICS_ATTR,) if method == "graph" else ())
    if kind == INCREMENTAL and not get_method(method).incremental:
        kind, reason = BATCH, f"new captures; method {method!r} solves the whole campaign at once"
    if kind != INCREMENTAL:
        return RunPlan(kind, reason)
    window, new = increment_window(solved, detected, ref, campaign.processing.overlap_captures)
    return RunPlan(kind, reason, previous=previous, window=window, new=new)


def solve_options(campaign: Campaign) -> SolveOptions:
    """The solvers' options from the campaign's ``processing`` section."""
    p = campaign.processing
    refine = p.refine_intrinsics
    if refine is None:              # held at a calibration, refined without one
        refine = campaign.camera.intrinsics_sigma is None
    return replace(SolveOptions(), corner_sigma_px=p.corner_sigma_px,
                   refine_intrinsics=refine is not False, refine_only_aspect=refine == "aspect",
                   pier_rotation=p.pier_rotation, yaw_sigma_deg=p.yaw_sigma_deg,
                   drift_sigma_mm=p.camera_drift_sigma_mm,
                   window_captures=p.window_captures,
                   estimate_corner_sigma=p.slow_shimmer_ratio is None and p.corner_sigma_px is None)


def solve_method(method: str, assembled: AssembledCaptures, campaign: Campaign,
                 held: Mapping | None = None) -> MethodResult:
    """Run one registered method (a pure solver) on assembled captures; the graph's notes
    start with the assembly's (they are about how it weighs the tilt readings). ``held``:
    attributes of the current result an incremental window keeps (the graph's intrinsics
    estimate, held fixed instead of refined)."""
    data, options = assembled.data, solve_options(campaign)
    if held and INTRINSICS_ATTR in held:
        # a refined estimate is held without its (small) posterior share; a calibration held
        # by the batch keeps its covariance in the window's sigmas as in the batch's
        data = replace(data, intrinsics=intrinsics_from_list(held[INTRINSICS_ATTR]))
        options = replace(options, refine_intrinsics=False,
                          carry_calibration=not options.refine_intrinsics or options.refine_only_aspect)
    if held and NOISE_ATTR in held and method == "graph":
        # the window keeps the last batch's variance components (a few captures cannot
        # estimate them): its corner factors, and its tilt sigma as it ended
        est = json.loads(held[NOISE_ATTR])
        factors = {k: v for k, v in est["factors"].items() if k != "tilt"}
        data = replace(data, tilt_sigma_deg=float(est.get("tilt_sigma_deg", data.tilt_sigma_deg)))
        options = replace(options, noise_factors=factors)
    gain = None
    if method == "graph" and data.tilt_deg is not None:
        gain = campaign_tilt_gain(data, held)
        data = replace(data, tilt_deg=corrected_tilt_deg(data.tilt_deg, gain))
    result = solve(method, data, options)
    if gain is not None:
        result.attrs[TILT_GAIN_ATTR] = json.dumps(gain.as_dict())
        result.notes.append(f"tilt sensor gain{' (held)' if held and TILT_GAIN_ATTR in held else ''}: "
                            f"{gain.reason}")
    if method == "graph":
        result.notes[:0] = assembled.notes
    else:
        result.notes[:0] = [n for n in assembled.notes if n.startswith(WEAK_NOTE_PREFIX)]
    return result


def campaign_tilt_gain(data, held: Mapping | None = None) -> TiltGain:
    """The tilt sensor's gain (scale, cross-axis, mounting about gravity) fitted on the
    campaign's own captures (pipeline/estimation/_tilt_gain.py); an incremental window keeps the
    current result's, as it keeps its intrinsics."""
    if held and TILT_GAIN_ATTR in held:
        return TiltGain.from_dict(json.loads(held[TILT_GAIN_ATTR]))
    return estimate_tilt_gain(data, {n: board_poses(data, n) for n in data.stationary})


def version_policy(config_path: str | None, name: str | None,
                   current: bool | None) -> tuple[str | None, bool]:
    """Name and current flag of the version a run writes: a run with an override config is
    named (its file's stem unless ``name``) and, like any named run, leaves the current
    version alone unless ``current`` says otherwise; a plain run becomes current."""
    if config_path and not name:
        name = Path(config_path).stem
    return name, (not name) if current is None else bool(current)


@functools.lru_cache(maxsize=1)
def code_revision() -> str:
    """``git describe --always --dirty`` of the source tree when it is a git checkout, else
    the installed package version; never fails."""
    root = Path(__file__).resolve().parents[2]
    if (root / ".git").exists():
        try:
            out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=root,
                                 capture_output=True, text=True, timeout=10, check=True)
            if out.stdout.strip():
                return f"{__version__}+git.{out.stdout.strip()}"
        except (OSError, subprocess.SubprocessError):
            pass
    return __version__


def intrinsics_policy(options: SolveOptions) -> str:
    """What the graph did with the intrinsics, in words (the ``noise_model``'s ``intrinsics``)."""
    if not options.refine_intrinsics:
        return "held at the calibration"
    return "aspect refined, the rest held at the calibration" if options.refine_only_aspect else "refined"


def noise_model(assembled: AssembledCaptures, campaign: Campaign, options: SolveOptions,
                result: MethodResult | None = None) -> dict:
    """The noise model a solve used, as plain values: the corner sigmas from the data (median
    per target, px) or the campaign's override, tilt sigma, shimmer ratio, robust loss; where
    they came from (``*_source``: ``config`` or ``data``); the tilt sensor's own noise (Allan
    deviation, ``tilt_noise``) and the graph's variance components (``estimated``: factors per
    group, the sigmas they gave, residual energy and redundancy per group)."""
    data = assembled.data
    medians = {n: float(np.nanmedian(s)) if np.isfinite(s).any() else None
               for n, s in data.corner_sigma_px.items()}
    tilt_set = campaign.tilt is not None and campaign.tilt.sigma_deg is not None
    rho_set = campaign.processing.slow_shimmer_ratio is not None
    out = {
        "corner_sigma_px_median": medians,
        "corner_sigma_px_override": options.corner_sigma_px,
        "slow_shimmer_ratio": slow_shimmer_ratio(campaign),
        "corner_sigma_source": ("config" if options.corner_sigma_px or rho_set else "data"),
        "tilt_sigma_deg": data.tilt_sigma_deg if data.tilt_deg is not None else None,
        "tilt_sigma_source": "config" if tilt_set else "data",
        "tilt_noise": assembled.tilt_noise.as_dict() if assembled.tilt_noise else None,
        "intrinsics_sigma": data.intrinsics_sigma,
        "focal_sigma_px": (result.attrs.get(FOCAL_ATTR) if result is not None else None),
        "huber_k": options.huber_k,
        "drift_sigma_mm": options.drift_sigma_mm,
        "yaw_sigma_deg": options.yaw_sigma_deg,
        "intrinsics": intrinsics_policy(options),
    }
    if result is not None and TILT_GAIN_ATTR in result.attrs:
        out["tilt_gain"] = json.loads(result.attrs[TILT_GAIN_ATTR])
    if result is not None and NOISE_ATTR in result.attrs:
        out["estimated"] = json.loads(result.attrs[NOISE_ATTR])
        out["corner_sigma_px_median"] = out["estimated"]["corner_sigma_px_median"]
        if data.tilt_deg is not None:
            out["tilt_sigma_deg"] = out["estimated"]["tilt_sigma_deg"]
    return out


def store_result(store, method: str, result: MethodResult, assembled: AssembledCaptures,
                 yaml_text: str, campaign: Campaign | None = None, *,
                 plan: RunPlan | None = None, run_id: str | None = None,
                 name: str | None = None, current: bool = True) -> str:
    """Compose ``results/<method>`` with its provenance and write it as a new version (current
    or not): an incremental ``plan`` appends the new captures' rows to the current result.
    Prune old versions by ``processing.keep_versions``; log the method's notes. Returns the
    version id."""
    campaign = campaign or parse_campaign(yaml_text, "campaign", validate_plugins=False)
    options = solve_options(campaign)
    ds = compose_results(result, capture=assembled.capture, time_us=assembled.data.time_us,
                         synced=assembled.synced, provenance=dict(result.attrs))
    ds = with_run_attrs(ds, plan, len(assembled.capture))
    prov = provenance_attrs(
        method=method, campaign_yaml=yaml_text, config_hash=config_hash(yaml_text),
        options=options, noise_model=noise_model(assembled, campaign, options, result),
        capture=ds["capture"].values, code_revision=code_revision(),
        run_id=run_id or uuid.uuid4().hex, kind="named" if name else ds.attrs["kind"], name=name,
        reference_capture=int(assembled.capture[assembled.data.reference]))
    ds.attrs.update(prov)
    version = store.write_results(method, ds, provenance=prov, current=current, name=name)
    log.info("%s: wrote version %s%s%s", method, version, f" ({name})" if name else "",
             "" if current else " (not current)")
    store.prune_results(method, campaign.processing.keep_versions)
    for note in result.notes:
        log.info("%s: %s", method, note)
    return version


def with_run_attrs(ds, plan: RunPlan | None, solved: int):
    """``ds`` as this run writes it: the new rows appended to the current result for an
    incremental plan, and the attributes saying what the run did (``range_attrs``)."""
    if plan is not None and plan.kind == INCREMENTAL:
        ds = append_rows(plan.previous, ds, plan.new)
        appended, kind = plan.new, INCREMENTAL
    else:
        appended, kind = ds["capture"].values, BATCH
    ds.attrs.update(range_attrs(kind, ds["capture"].values, appended, solved))
    return ds


def check_methods(methods: list[str], campaign: Campaign, explicit: bool) -> list[str]:
    """Refuse a method that needs tilt without a tilt section, or an optional library that is
    not installed (``all`` drops it with a warning instead), before any flow starts; an
    unknown name is the registry's UserError."""
    keep = []
    for name in methods:
        if get_method(name).needs_tilt and campaign.tilt is None:
            if explicit:
                raise UserError(f"method {name!r} needs a tilt sensor: the campaign has no tilt "
                                "section")
            log.warning("no tilt section: skipping method %r; the others run without tilt "
                        "factors", name)
            continue
        try:
            solve_function(name)
        except MissingDependencyError as err:
            if explicit:
                raise
            log.warning("skipping method %r: %s", name, err)
            continue
        keep.append(name)
    return keep


def summarize(method: str, result: MethodResult) -> str:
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
