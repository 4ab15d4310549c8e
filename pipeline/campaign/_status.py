"""`hivbdm campaign status`: what ran, crashed and failed, how long since the last capture and
the last result, stale sensors, disk use. Reads the store only, so it works while ``serve``
runs and after it stopped."""

from __future__ import annotations

import datetime as dt
import shutil
import time
from pathlib import Path

import numpy as np

from pipeline.campaign._gaps import GAP_FACTOR, stale_sensors
from pipeline.config import load_campaign, parse_duration_s
from pipeline.core import UserError, redact
from stores import CampaignStore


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
    span_days, n_captures, last_capture_us = None, 0, None
    if index is not None and len(index):
        t = index.time_us
        caps = index.captures()
        bad = int(np.sum(index.status != 0))
        span_days = max((t[-1] - t[0]) / 86400e6, 1e-9)
        n_captures = len(caps)
        last_capture_us = int(t[-1])
        lines.append(f"camera: {len(t)} frames in {len(caps)} captures, {bad} flagged; "
                     f"first {_iso(t[0])}, last {_iso(t[-1])}")
        lines.append(since_line("last capture", last_capture_us, now_us,
                                GAP_FACTOR * campaign.schedule.every_s,
                                "acquisition has stopped or is failing"))
    last_sample, rates = {}, {}
    for section in store.sections():
        if section == "camera":
            continue
        t = store.read_series(section).time_us
        last_sample[section] = int(t[-1]) if len(t) else None
        rates[section] = rate_hz(t)
        if len(t) > 1:
            lines.append(f"{section}: {len(t)} samples, {rates[section]:.1f} Hz over the last hour, "
                         f"last {_iso(t[-1])}")
        else:
            lines.append(f"{section}: {len(t)} samples")
    stale = stale_sensors(last_sample, rates, now_us)
    if stale:
        lines.append("stale sensors: " + ", ".join(
            f"{name} (silent {_ago(age_s)})" for name, age_s in sorted(stale.items())))
    counts = store.event_counts()
    for section, kinds in sorted(counts.items()):
        lines.append(f"events {section}: " + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())))
    runs = [e for e in store.events() if e.get("section") == "process"]
    if runs:
        ends = [e for e in runs if e.get("kind") in ("completed", "failed", "crashed")] or runs
        last = ends[-1]
        failed = sum(1 for e in runs if e.get("kind") == "failed")
        crashed = sum(1 for e in runs if e.get("kind") == "crashed")
        lines.append(f"processing: {len(ends)} runs, {failed} failed, {crashed} crashed; last "
                     f"{last.get('kind')} {_iso(int(last.get('time_us', now_us)))}: "
                     f"{last.get('message', '')}")
        done = [e for e in runs if e.get("kind") == "completed"]
        if done:
            lines.append(since_line("last result", int(done[-1]["time_us"]), now_us,
                                    max(campaign.schedule.process_every_s, 1.0) * GAP_FACTOR,
                                    "processing is behind or not running"))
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


def _ago(age_s: float) -> str:
    if age_s == float("inf"):
        return "never sampled"
    for unit, size in (("d", 86400), ("h", 3600), ("min", 60)):
        if age_s >= size:
            return f"{age_s / size:.1f} {unit}"
    return f"{age_s:.0f} s"


def since_line(what: str, t_us: int, now_us: int, late_after_s: float, late: str) -> str:
    """'last capture 12 s ago (…)', saying ``late`` when older than ``late_after_s``."""
    age_s = (now_us - t_us) / 1e6
    text = f"{what} {_ago(age_s)} ago ({_iso(t_us)})"
    return text + (f": {late}" if age_s > late_after_s else "")


def rate_hz(t_us: np.ndarray) -> float:
    """Mean sample rate of the last hour of a series (0 with fewer than two samples)."""
    if len(t_us) < 2:
        return 0.0
    recent = t_us[t_us > t_us[-1] - 3600e6]
    if len(recent) < 2:
        return 0.0
    return (len(recent) - 1) / max((recent[-1] - recent[0]) / 1e6, 1e-9)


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
