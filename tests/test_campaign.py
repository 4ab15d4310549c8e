"""`hivbdm campaign serve --captures N` then `status` on the synthetic plugins; the pieces of
the long-running serve that need no Prefect server (the engine's commit hook, gaps, stale
sensors, the crash message, the schedule keys, the deployment). tests/test_serve.py runs serve."""

from __future__ import annotations

import datetime as dt
import io

import numpy as np
import pytest

from pipeline.acquisition import Acquisition
from pipeline.campaign import GapWatch, bytes_per_day, capture_gap, stale_sensors
from pipeline.campaign._recovery import crashed_message, surplus_runs
from pipeline.campaign._serve import Console
from pipeline.config import ScheduleModel
from stores import CampaignStore
from tests.conftest import run_cli
from tests.test_acquire import ClockedCamera, SlowStore

pytestmark = pytest.mark.slow

CONFIG = """\
name: rehearsal
store: {store}
camera:
  plugin: synthetic
  scenario: table4-y
  width: 2592
  height: 2048
  intrinsics: {{fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}}
  burst: {{frames: 2, fps: 10}}
tilt: {{plugin: synthetic-tilt, scenario: table4-y, rate_hz: 20}}
lvdt: {{plugin: synthetic-lvdt, scenario: table4-y}}
targets:
  moving:     {{cols: 5, rows: 4, square_mm: 31.75, roi: [660, 846, 1096, 1234]}}
  stationary: {{cols: 5, rows: 4, square_mm: 31.75, roi: [1549, 782, 1928, 1170]}}
schedule: {{every: 1s, duration: 30d}}
processing: {{methods: [target]}}
"""


def test_bytes_per_day():
    assert bytes_per_day(10_000, 10, 600) == pytest.approx(1000 * 144)
    assert bytes_per_day(0, 0, 600) is None


def test_serve_bounded_then_status(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.format(store=tmp_path / "s.zarr"))
    out = run_cli("campaign", "serve", str(cfg), "--captures", "3")
    assert out.returncode == 0, out.stderr
    assert "target: 3/3 captures solved" in out.stdout
    out = run_cli("campaign", "status", str(cfg))
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "camera: 6 frames in 3 captures, 0 flagged" in text
    assert "tilt:" in text and "lvdt:" in text
    assert "processing: 1 runs, 0 failed, 0 crashed" in text
    assert "last capture " in text and " ago (" in text and "last result " in text
    assert "last target: capture 2" in text
    assert "days left" in text and "campaign plans" in text


def test_status_without_store_is_a_user_error(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.format(store=tmp_path / "none.zarr"))
    out = run_cli("campaign", "status", str(cfg))
    assert out.returncode == 2 and "no store yet" in out.stderr


def _committed_frames(store, capture):
    index = store.frame_index("camera")
    return int(np.sum(index.capture == capture)) if len(index) else 0


def test_on_commit_fires_once_per_capture_after_all_its_frames_are_committed(tmp_path):
    store = CampaignStore.create(tmp_path / "s.zarr")
    seen = []

    def on_commit(done):       # 10 frames per capture span two writer batches of 8
        seen.append((done.capture, done.frames, _committed_frames(store, done.capture),
                     done.first_time_us, done.last_time_us))

    Acquisition(ClockedCamera(), {}, store, burst_frames=10, burst_fps=100, every_s=0.0,
                captures=3, on_commit=on_commit).run()
    assert [s[:3] for s in seen] == [(0, 10, 10), (1, 10, 10), (2, 10, 10)]
    index = store.frame_index("camera")
    for capture, _, _, first_us, last_us in seen:
        times = index.time_us[index.capture == capture]
        assert (first_us, last_us) == (times.min(), times.max())


def test_on_commit_counts_only_stored_frames_and_survives_a_failing_callback(tmp_path):
    store = SlowStore.create(tmp_path / "slow.zarr")     # a full queue drops frames
    seen = []

    def on_commit(done):
        seen.append((done.capture, done.frames))
        raise RuntimeError("callback broke")

    report = Acquisition(ClockedCamera(latency_us=(0, 1)), {}, store, burst_frames=10,
                         burst_fps=50, every_s=0.0, captures=2, queue_frames=4,
                         on_commit=on_commit).run()
    assert [c for c, _ in seen] == [0, 1]
    assert sum(n for _, n in seen) == report.frames_stored < 20
    assert [n for _, n in seen] == [_committed_frames(store, c) for c, _ in seen]
    assert store.event_counts()["camera"]["callback_failed"] == 2


def test_capture_gap_beyond_one_and_a_half_periods():
    t0 = 1_800_000_000_000_000
    assert capture_gap(None, t0, 600) is None
    assert capture_gap(t0, t0 + 899_000_000, 600) is None
    text = capture_gap(t0, t0 + 3 * 600_000_000, 600)
    assert text.startswith("camera: no capture from ") and "(1800.0 s; schedule every 600 s)" in text


def test_gap_watch_reports_the_outage_once_and_a_silent_sensor_once():
    t0 = 1_800_000_000_000_000
    watch = GapWatch(every_s=10, last_capture_us=t0)         # the store's last capture
    assert "(120.0 s" in watch.capture(t0 + 120_000_000)     # serve was down
    assert watch.capture(t0 + 130_000_000) is None           # back on schedule
    rates = {"tilt": 20.0}
    assert watch.series({"tilt": 100}, rates, t0) == []
    assert watch.series({"tilt": 100}, rates, t0 + 5_000_000) == []      # under 10 s
    silent = watch.series({"tilt": 100}, rates, t0 + 11_000_000)
    assert len(silent) == 1 and silent[0].startswith("tilt: no sample since")
    assert watch.series({"tilt": 100}, rates, t0 + 20_000_000) == []     # once per silence
    assert watch.series({"tilt": 101}, rates, t0 + 21_000_000) == []     # resumed
    assert len(watch.series({"tilt": 101}, rates, t0 + 40_000_000)) == 1  # a new silence


def test_stale_sensors_by_their_own_rate():
    now = 1_800_000_000_000_000
    stale = stale_sensors({"tilt": now - 12_000_000, "lvdt": now - 2_000_000,
                           "slow": now - 20_000_000, "never": None},
                          {"tilt": 20.0, "lvdt": 10.0, "slow": 0.2, "never": None}, now)
    assert set(stale) == {"tilt", "never"}     # slow: 20 s silent is under 5 periods of 5 s
    assert stale["tilt"] == pytest.approx(12.0)


def test_crashed_message_starts_with_the_capture_range():
    assert crashed_message("lab: captures 4–9", "RUNNING", "captures 0–12") == \
        "captures 4–9: run 'lab: captures 4–9' left RUNNING by a stopped serve; marked crashed"
    assert crashed_message("fuzzy-otter", "PENDING", "captures 0–12").startswith("captures 0–12: ")


def test_surplus_runs_keep_the_oldest_waiting_run_and_every_batch():
    # captures every 2.5 s, a run every ~10 s: the events queue runs behind the slot; the oldest
    # waiting one has not loaded yet, so it takes every capture the later ones would
    from types import SimpleNamespace as Run

    t0 = dt.datetime(2026, 6, 1, tzinfo=dt.UTC)
    at = [t0 + dt.timedelta(seconds=s) for s in (0, 2.5, 5, 7.5)]
    runs = [Run(name="event 3", parameters={}, expected_start_time=at[3]),
            Run(name="nightly", parameters={"mode": "batch"}, expected_start_time=at[1]),
            Run(name="event 1", parameters={"mode": "auto"}, expected_start_time=at[0]),
            Run(name="catch-up", parameters=None, expected_start_time=at[2])]
    assert [r.name for r in surplus_runs(runs)] == ["catch-up", "event 3"]
    assert surplus_runs(runs[:2]) == [] and surplus_runs([]) == []


def test_console_prints_a_repeated_warning_once():
    out = io.StringIO()
    console = Console(out)
    assert console.warn("tilt drifts") and not console.warn("tilt drifts")
    console.line("run x: Completed in 1.0 s")
    assert out.getvalue().count("tilt drifts") == 1 and "run x" in out.getvalue()


def test_schedule_keys():
    s = ScheduleModel(every="1min")
    assert s.process_every_s == 600 and s.debounce_s == 2 and s.batch_resolve_cron == "0 2 * * *"
    assert ScheduleModel(batch_resolve_at="23:05").batch_resolve_cron == "5 23 * * *"
    assert ScheduleModel(batch_resolve_at=None).batch_resolve_cron is None
    with pytest.raises(ValueError, match="02:00"):
        ScheduleModel(batch_resolve_at="2am")


def test_bad_batch_time_is_a_user_error_naming_the_field(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.format(store=tmp_path / "s.zarr").replace(
        "schedule: {every: 1s, duration: 30d}", "schedule: {every: 1s, batch_resolve_at: '25:00'}"))
    out = run_cli("validate", str(cfg))
    assert out.returncode == 2 and "batch_resolve_at" in out.stderr
    assert "Traceback" not in out.stderr


def test_deployment_triggers_schedules_concurrency_and_tags(tmp_path):
    from pipeline.config import load_campaign
    from pipeline.processing.flows import CAPTURE_COMMITTED, process_deployment

    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.format(store=tmp_path / "s.zarr").replace(
        "schedule: {every: 1s, duration: 30d}",
        "schedule: {every: 10s, process_every: 5min, debounce: 3s}"))
    campaign = load_campaign(str(cfg))
    dep = process_deployment(campaign, campaign.store, timezone="Europe/Zurich")
    (trigger,) = dep.triggers
    assert trigger.expect == {CAPTURE_COMMITTED} and trigger.threshold == 1
    assert trigger.within == trigger.schedule_after == dt.timedelta(seconds=3)
    assert trigger.match.root == {"prefect.resource.id": "hivbdm.campaign.rehearsal"}
    interval, nightly = (s.schedule for s in dep.schedules)
    assert interval.interval == dt.timedelta(minutes=5)
    assert nightly.cron == "0 2 * * *" and nightly.timezone == "Europe/Zurich"
    assert dep.concurrency_limit == 1
    assert dep.concurrency_options.collision_strategy.value == "ENQUEUE"
    assert dep.tags == ["hivbdm", "campaign:rehearsal"]
    assert dep.parameters["store_path"] == campaign.store


def test_one_serve_per_campaign(tmp_path, monkeypatch):
    from pipeline.campaign._serve import campaign_lock
    from pipeline.core import UserError

    monkeypatch.setenv("HIVBDM_HOME", str(tmp_path))
    with campaign_lock("lab"):
        with pytest.raises(UserError, match=r"campaign 'lab' is already served \(pid \d+"), \
                campaign_lock("lab"):
            pass
        with campaign_lock("other"):       # another campaign is free
            pass
    with campaign_lock("lab"):             # released with the first
        pass
