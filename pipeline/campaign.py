"""`hivbdm campaign serve|status`: multi-day campaigns.

``serve`` runs the acquisition engine continuously (bursts on the campaign's schedule, tilt and
LVDT logged between them) and the processing flow as a scheduled Prefect deployment. Schedules
need a standing Prefect server (the temporary one cannot schedule): with no ``PREFECT_API_URL``
we start ``prefect server start`` on 127.0.0.1 with its database under ``~/.hivbdm/prefect``.
``status`` reads the store only, so it works while ``serve`` runs and after it stopped.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from pipeline.acquisition import run_acquisition
from pipeline.config import load_campaign, parse_duration_s
from pipeline.core import UserError, redact
from stores import CampaignStore

LOOPBACK = "127.0.0.1"
PREFECT_HOME = Path(os.environ.get("HIVBDM_HOME", Path.home() / ".hivbdm")) / "prefect"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def prefect_server_command(port: int) -> list[str]:
    """``prefect server start`` on loopback only: ``--host`` wins over a PREFECT_SERVER_API_HOST
    in the environment. To expose a server, run your own and set PREFECT_API_URL (docs/security.md)."""
    return [sys.executable, "-m", "prefect", "server", "start", "--host", LOOPBACK, "--port", str(port)]


@contextlib.contextmanager
def standing_prefect_server(timeout_s: float = 90.0):
    """Yield a Prefect API URL: the configured one, or a local server we start and stop."""
    if os.environ.get("PREFECT_API_URL"):
        yield os.environ["PREFECT_API_URL"]
        return
    port = _free_port()
    PREFECT_HOME.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PREFECT_HOME": str(PREFECT_HOME), "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    proc = subprocess.Popen(prefect_server_command(port), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://{LOOPBACK}:{port}/api"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                urllib.request.urlopen(url + "/health", timeout=2).read()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("could not start a local Prefect server "
                                       "(set PREFECT_API_URL to a running one)") from None
                time.sleep(0.5)
        os.environ["PREFECT_API_URL"] = url
        yield url
    finally:
        os.environ.pop("PREFECT_API_URL", None)
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()


def serve(config_path: str, captures: int | None = None) -> int:
    """Acquire on the schedule and process on the schedule until Ctrl-C (or N captures)."""
    campaign = load_campaign(config_path)
    if not campaign.store:

        raise UserError(f"{config_path}: store: required for a campaign")

    store = CampaignStore.create(campaign.store, campaign_yaml=Path(config_path).read_text())
    stop = threading.Event()
    if captures is not None:
        # bounded run (rehearsals, tests): acquire N captures, then process once, no scheduler
        run_acquisition(campaign, store, captures=captures, stop_event=stop)
        from pipeline.processing.flows import run_process

        for method in campaign.processing.methods:
            print(run_process(campaign.store, method=method))
        return 0
    with standing_prefect_server() as url:
        from prefect import serve as prefect_serve

        from pipeline.processing.flows import process_flow

        acq = threading.Thread(target=run_acquisition, name="acquisition", daemon=True,
                               kwargs={"campaign": campaign, "store": store, "captures": None,
                                       "stop_event": stop})
        acq.start()
        deployment = process_flow.to_deployment(
            name=f"{campaign.name}-process", interval=campaign.schedule.process_every_s,
            parameters={"store_path": campaign.store, "methods": list(campaign.processing.methods)})
        print(f"serving campaign {campaign.name!r}: bursts every {campaign.schedule.every_s:g} s, "
              f"processing every {campaign.schedule.process_every_s:g} s; Prefect API {url}; Ctrl-C stops")
        try:
            prefect_serve(deployment)
        finally:
            stop.set()
            acq.join(timeout=30)
    return 0


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000:
            return f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} PB"


def _iso(t_us: int) -> str:
    return dt.datetime.fromtimestamp(t_us / 1e6, dt.UTC).isoformat(timespec="seconds")


def status_lines(store, campaign) -> list[str]:
    """What ran and failed, rates and drops per sensor, last result, disk use and days left."""
    lines = [f"campaign {campaign.name!r}, store {redact(store.path)}"]
    now_us = time.time_ns() // 1000
    index = store.frame_index("camera") if "camera" in store.sections() else None
    span_days, n_captures = None, 0
    if index is not None and len(index):
        t = index.time_us
        caps = index.captures()
        bad = int(np.sum(index.status != 0))
        span_days = max((t[-1] - t[0]) / 86400e6, 1e-9)
        n_captures = len(caps)
        lines.append(f"camera: {len(t)} frames in {len(caps)} captures, {bad} flagged; "
                     f"first {_iso(t[0])}, last {_iso(t[-1])}")
    for section in store.sections():
        if section == "camera":
            continue
        t = store.read_series(section).time_us
        if len(t) > 1:
            recent = t[t > t[-1] - 3600e6]
            rate = (len(recent) - 1) / max((recent[-1] - recent[0]) / 1e6, 1e-9) if len(recent) > 1 else 0
            lines.append(f"{section}: {len(t)} samples, {rate:.1f} Hz over the last hour, last {_iso(t[-1])}")
        else:
            lines.append(f"{section}: {len(t)} samples")
    counts = store.event_counts()
    for section, kinds in sorted(counts.items()):
        lines.append(f"events {section}: " + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())))
    runs = [e for e in store.events() if e.get("section") == "process"]
    if runs:
        last = runs[-1]
        failed = sum(1 for e in runs if e.get("kind") == "failed")
        lines.append(f"processing: {len(runs)} runs, {failed} failed; last {last.get('kind')} "
                     f"{_iso(int(last.get('time_us', now_us)))}: {last.get('message', '')}")
    for method in store.methods():
        ds = store.read_results(method)
        if ds is None or not ds.sizes.get("capture"):
            continue
        i = -1
        vals = [float(np.ravel(ds[f"{p}{a}_mm"].values[i])[0]) for p in ("d", "s") for a in "xyz"]
        lines.append(f"last {method}: capture {int(ds['capture'].values[i])} "
                     f"dx {vals[0]:+.3f}±{vals[3]:.3f} dy {vals[1]:+.3f}±{vals[4]:.3f} "
                     f"dz {vals[2]:+.3f}±{vals[5]:.3f} mm, quality {int(ds['quality'].values[i])}")
    used = store.disk_bytes()
    free = shutil.disk_usage(_existing_parent(store.path)).free if "://" not in str(store.path) else None
    text = f"disk: store {_fmt_bytes(used)}"
    if free is not None:
        text += f", free {_fmt_bytes(free)}"
        per_day = bytes_per_day(used, n_captures, campaign.schedule.every_s)
        if per_day:
            text += f", {_fmt_bytes(per_day)}/day at one capture every {campaign.schedule.every_s:g} s: " \
                    f"{free / per_day:.1f} days left"
            if campaign.schedule.duration:
                planned = parse_duration_s(campaign.schedule.duration) / 86400 - (span_days or 0)
                text += f" (campaign plans {max(planned, 0):.1f} more)"
    lines.append(text)
    return lines


def bytes_per_day(store_bytes: int, captures: int, every_s: float) -> float | None:
    """Disk use per day on the schedule: bytes per capture so far × captures per day."""
    if not captures or store_bytes <= 0 or every_s <= 0:
        return None
    return store_bytes / captures * 86400.0 / every_s


def _existing_parent(path) -> Path:
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def status(config_path: str, store: str | None = None) -> int:

    campaign = load_campaign(config_path, validate_plugins=False)
    path = store or campaign.store
    if not path:

        raise UserError(f"{config_path}: store: not set; pass --store")
    if "://" not in str(path) and not Path(path).exists():

        raise UserError(f"{path}: no store yet (run `hivbdm campaign serve {config_path}`)")
    for line in status_lines(CampaignStore.open(path, mode="r"), campaign):
        print(line)
    return 0
