"""The command edge of acquisition: plugins from a campaign, one engine run, `hivbdm acquire`.

No acquisition logic here: ``run_acquisition`` builds the plugins, checks that the camera
section matches what the camera delivers (``_devices.check_camera``) and hands them to
``pipeline.acquisition._engine.Acquisition``; ``acquire_command`` adds the store, progress lines and a
SIGTERM that stops as cleanly as Ctrl-C.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable

from pipeline.acquisition._devices import check_camera
from pipeline.acquisition._engine import Acquisition
from pipeline.acquisition._report import AcquisitionReport
from pipeline.config import load_campaign
from pipeline.core import UserError, relay_signals
from plugins.base import SensorContext
from plugins.registry import get_plugin
from stores import CampaignStore


def build_plugins(campaign, log: Callable[[str, str, str], None] | None = None):
    """(camera plugin or None, {section: series plugin}) from the campaign's sensor sections."""

    camera, series = None, {}
    for name, section in campaign.sensor_sections().items():
        cls = get_plugin(section.plugin)
        config = section.plugin_config or cls.Config.model_validate(section.plugin_keys())
        context = SensorContext(section=name, campaign=campaign)
        if log is not None:
            context.fault = lambda kind, message, s=name: log(s, kind, message)
        plugin = cls(config=config, context=context)
        if cls.kind == "camera":
            camera = plugin
        else:
            series[name] = plugin
    return camera, series


def run_acquisition(campaign, store, *, captures: int | None, stop_event=None, progress=None,
                    back_to_back: bool | None = None, continuous: bool | None = None,
                    queue_frames: int = 24, config_path: str | None = None,
                    check_format: bool = True, on_commit=None) -> AcquisitionReport:
    """Acquire the campaign's sensors into ``store``: N captures (None: until stopped);
    ``on_commit`` is called with each committed capture (``CaptureCommitted``).

    Before any capture, a camera section at odds with what the camera delivers is a ConfigError
    naming ``config_path`` (``check_format=False``: the caller has checked already).
    """
    camera, series = build_plugins(campaign)
    if check_format and camera is not None:
        note = check_camera(campaign, config_path, camera=camera)
        if note:
            print(f"note: {note}", file=sys.stderr)
    burst = campaign.camera.burst
    engine = Acquisition(
        camera, series, store, burst_frames=burst.frames, burst_fps=burst.fps,
        every_s=campaign.schedule.every_s, captures=captures, back_to_back=back_to_back,
        continuous=continuous, frame_shape=(campaign.camera.height, campaign.camera.width),
        queue_frames=queue_frames,
        stop_event=stop_event, progress=progress, on_commit=on_commit,
    )
    return engine.run()


def print_progress(snapshot: dict) -> None:
    """One status line per burst on stderr."""
    parts = []
    for name, s in snapshot["series"].items():
        faults = sum(s["faults"].values())
        parts.append(f"{name} {s['samples']} ({s['rate_hz']:.0f} Hz"
                     + (f", {faults} faults)" if faults else ")"))
    series = ", ".join(parts)
    print(f"capture {snapshot['captures']}: {snapshot['frames_stored']} frames "
          f"({snapshot['frames_dropped']} dropped, {snapshot['frames_flagged']} flagged); {series}",
          file=sys.stderr, flush=True)


def acquire_command(config_path: str, *, captures: int | None = None,
                    store: str | None = None) -> int:
    """`hivbdm acquire CONFIG [--captures N] [--store S]`: until N captures, Ctrl-C or SIGTERM."""
    from pathlib import Path

    campaign = load_campaign(config_path)
    path = store or campaign.store
    if not path:
        raise UserError(f"{config_path}: store: not set; pass --store")
    note = check_camera(campaign, config_path)           # before the store is created
    if note:
        print(f"note: {note} (checked again when it connects)", file=sys.stderr)
    target = CampaignStore.create(path, campaign_yaml=Path(config_path).read_text())
    what = f"{captures} captures" if captures is not None else "until Ctrl-C"
    print(f"acquiring {campaign.name!r} into {path}: {what}, bursts of "
          f"{campaign.camera.burst.frames} at {campaign.camera.burst.fps:g} fps every "
          f"{campaign.schedule.every_s:g} s", file=sys.stderr)
    stop, terminated = threading.Event(), threading.Event()

    def on_sigterm() -> None:                        # a service stop is as clean as Ctrl-C
        terminated.set()
        stop.set()

    with relay_signals({signal.SIGTERM: on_sigterm}):
        report = run_acquisition(campaign, target, captures=captures, stop_event=stop,
                                 progress=print_progress, check_format=False)
    for line in report.lines():
        print(line)
    if report.interrupted or terminated.is_set():
        print("stopped; everything that arrived is committed")
        return 0
    silent = silent_sensors(report)
    if silent:
        print(f"no data from {', '.join(silent)}: check the connection (faults above and in "
              f"the store's event log)", file=sys.stderr)
        return 1
    return 0


def silent_sensors(report: AcquisitionReport) -> list[str]:
    """Sensors that delivered nothing in a run (the link check fails on them)."""
    silent = [] if report.frames_stored - report.frames_flagged > 0 or not report.captures \
        else ["camera"]
    return silent + [name for name, s in report.series.items() if s.samples == 0]
