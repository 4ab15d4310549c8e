"""Acquisition engine: real CX-1 (pty) and Modbus (TCP) emulators into a real campaign store."""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import textwrap
import threading
import time

import cv2
import numpy as np
import pytest
import xarray as xr

from pipeline.acquisition import Acquisition, continuous_mode, fit_camera_clock, run_acquisition
from pipeline.config import load_campaign
from pipeline.core import FrameStatus, Series
from plugins.base import CameraPlugin, Frame, SensorContext, SensorFault, host_time_us
from plugins.cx1 import CX1Tilt
from plugins.emulators.cx1 import CX1Emulator, Faults, PtyTransport
from plugins.emulators.modbus_lvdt import ModbusLvdtEmulator
from plugins.lvdt_modbus import ModbusLvdt
from stores import CampaignStore

SHAPE = (48, 64)


class ClockedCamera(CameraPlugin):
    """A small camera with its own drifting oscillator and a transfer latency before arrival.

    ``truth_us`` keeps each frame's exposure instant on the host clock; frames whose index is
    in ``fail`` come back UNREADABLE without pixels, as a camera that lost packets would.
    """

    name = "clocked-test-camera"

    def __init__(self, offset_us=12_345_678, drift_ppm=35.0,
                 latency_us=(300, 900), fail=(), seed=0):
        super().__init__(config=None, context=SensorContext(section="camera"))
        self.offset_us, self.drift_ppm, self.latency_us = offset_us, drift_ppm, latency_us
        self.fail = set(fail)
        self.rng = np.random.default_rng(seed)
        self.boot_us = host_time_us()
        self.truth_us: list[int] = []
        self.served = 0

    def grab_burst(self, frames: int, fps: float) -> list[Frame]:
        out, start = [], time.monotonic()
        for k in range(frames):
            time.sleep(max(0.0, start + k / fps - time.monotonic()))
            exposure_us = host_time_us()
            camera_us = self.offset_us + round((exposure_us - self.boot_us) *
                                               (1 + self.drift_ppm * 1e-6))
            time.sleep(self.rng.uniform(*self.latency_us) / 1e6)
            arrival_us = self.context.clock_us()
            self.truth_us.append(exposure_us)
            if self.served in self.fail:
                out.append(Frame(None, arrival_us, camera_us, int(FrameStatus.UNREADABLE)))
            else:
                image = np.full(SHAPE, self.served % 256, np.uint8)
                out.append(Frame(image, arrival_us, camera_us, int(FrameStatus.OK)))
            self.served += 1
        return out


class FlakyCamera(ClockedCamera):
    """Drops off the network for bursts ``down`` (grab raises SensorFault), then comes back."""

    def __init__(self, down=(1, 2), **kwargs):
        super().__init__(**kwargs)
        self.down, self.bursts, self.opens = set(down), 0, 0

    def open(self) -> None:
        self.opens += 1

    def grab_burst(self, frames: int, fps: float) -> list[Frame]:
        self.bursts += 1
        if self.bursts - 1 in self.down:
            time.sleep(0.1)
            raise SensorFault("disconnect", "camera not answering on 127.0.0.1")
        return super().grab_burst(frames, fps)


class SlowStore(CampaignStore):
    """A campaign store on a disk that takes ``delay_s`` per frame written."""

    delay_s = 0.15

    def append_frames(self, section, frames, *args, **kwargs):
        time.sleep(self.delay_s * len(frames))
        return super().append_frames(section, frames, *args, **kwargs)


def test_clock_fit_recovers_drift_and_offset_below_the_latency_jitter():
    rng = np.random.default_rng(1)
    host_true = 1_765_000_000_000_000 + np.sort(rng.uniform(0, 3600e6, 400)).astype(np.int64)
    camera = (-5_000_000 + (host_true - host_true[0]) * (1 + 40e-6)).astype(np.int64)
    arrival = host_true + 3000 + rng.exponential(2000, 400).astype(np.int64)
    clock = fit_camera_clock(camera, arrival)
    assert clock.valid
    assert clock.drift_ppm == pytest.approx(-40.0, abs=1.0)   # camera runs fast: host slope < 1
    error_us = clock.to_host(camera) - host_true
    assert 2900 < np.median(error_us) < 3300    # only the constant transfer time is left
    assert np.ptp(error_us) < 300               # jitter (ms) removed, not averaged in


def test_clock_fit_over_a_short_span_keeps_slope_one_and_rejects_a_non_clock():
    cam = np.arange(10) * 100_000
    short = fit_camera_clock(cam, 5_000_000 + cam + 700)
    assert short.valid and short.slope == 1.0
    assert np.all(short.to_host(cam) == 5_000_000 + cam + 700)
    # scenario times 10 min apart played back within seconds: not a clock
    scenario = np.repeat(np.arange(6) * 600_000_000, 3) + np.tile(np.arange(3) * 100_000, 6)
    played = 1_765_000_000_000_000 + np.arange(18) * 100_000
    bad = fit_camera_clock(scenario, played, drift_min_span_s=1.0)
    assert not bad.valid and "not a clock" in bad.reason


def test_one_late_arrival_in_the_first_burst_keeps_the_clock():
    """A loaded host delivered frame 1 of the first 5-frame burst 55 ms late (CI): the clock
    stays valid and maps every frame within 1 ms; arrivals scattered by 50 ms are no clock."""
    cam = np.arange(5) * 100_000
    true_host = 5_000_000 + cam
    late = true_host + 500 + np.array([300, 55_000, 0, 20, 500])
    clock = fit_camera_clock(cam, late)
    assert clock.valid
    assert np.max(np.abs(clock.to_host(cam) - true_host - 500)) <= 1000
    noisy = true_host + np.array([0, 50_000, 100_000, 60_000, 30_000])
    assert not fit_camera_clock(cam, noisy).valid


@pytest.fixture
def devices():
    faults = Faults(garbage=0.02, drop=0.01)
    with CX1Emulator(PtyTransport(), rate_hz=100, faults=faults, seed=5) as cx1, \
            ModbusLvdtEmulator("tcp", exceptions=0.05, timeouts=0.05, seed=5) as lvdt:
        yield cx1, lvdt


def match_tilt(stored: Series, truth: list) -> list:
    """The truth line of each stored tilt sample (equal values, nearest in time)."""
    by_value: dict[tuple, list] = {}
    for t in truth:
        by_value.setdefault((round(t.tilt_x_deg, 4), round(t.tilt_y_deg, 4)), []).append(t)
    return [min(by_value[(round(float(x), 4), round(float(y), 4))],
                key=lambda t, s=s: abs(t.time_us - s))
            for x, y, s in zip(stored.variables["tilt_x_deg"], stored.variables["tilt_y_deg"], stored.time_us)]


def series_plugins(cx1, lvdt) -> dict:
    return {
        "tilt": CX1Tilt(CX1Tilt.Config(port=cx1.url), SensorContext(section="tilt")),
        "lvdt": ModbusLvdt(ModbusLvdt.Config(port=lvdt.port, register=2, datatype="float32",
                                             rate_hz=10, timeout_s=0.3),
                           SensorContext(section="lvdt")),
    }


@pytest.mark.realtime
def test_bursts_series_faults_and_time_alignment_into_the_store(tmp_path, devices):
    cx1, lvdt = devices
    store = CampaignStore.create(tmp_path / "c.zarr")
    camera = ClockedCamera(fail={7})
    engine = Acquisition(camera, series_plugins(cx1, lvdt), store, burst_frames=5, burst_fps=10,
                         every_s=1.0, captures=3, series_flush_s=0.3)
    report = engine.run()
    end_us = host_time_us()

    # camera: every frame stored, the failed one flagged, capture numbers 0..2
    index = store.frame_index("camera")
    assert report.captures == 3 and report.frames_stored == 15 and report.frames_dropped == 0
    assert list(index.capture) == [c for c in range(3) for _ in range(5)]
    assert int(np.sum(index.status == FrameStatus.UNREADABLE)) == 1
    assert index.status[7] == FrameStatus.UNREADABLE and not store.read_frame("camera", 7).any()
    # camera timestamps mapped to host time within 1 ms of the exposure truth
    error_us = index.time_us - np.array(camera.truth_us)
    assert np.max(np.abs(error_us)) <= 1000, error_us
    ds = xr.open_zarr(store.path, group="raw/camera", consolidated=False)
    clock = ds.attrs["clock_map"]
    assert clock["valid"] and clock["n_pairs"] == 14
    assert ds["frames"].attrs["units"] == "1"

    # tilt: every good line of the emulator inside the run, once, stamped within 1 ms
    tilt = store.read_series("tilt")
    matched = match_tilt(tilt, [t for t in cx1.truth if t.status == "ok"])
    assert len({t.time_us for t in matched}) == len(matched) == report.series["tilt"].samples
    sent = [t for t in cx1.truth if matched[0].time_us <= t.time_us <= matched[-1].time_us]
    assert len(matched) == sum(t.status == "ok" for t in sent), "a good line was lost"
    lag_us = tilt.time_us - np.array([t.sample_us for t in matched])
    assert np.median(lag_us) <= 1000
    # lvdt: one sample per good reply; the injected faults are all in the event log
    # (a reply the emulator sent after the client's 0.3 s timeout, on a stalled machine, is a
    # timeout on our side: each good reply is either stored or counted as one, never both)
    lvdt_store = store.read_series("lvdt")
    good = [r for r in lvdt.truth if r.status == "ok"]
    counts = store.event_counts()
    late = counts["lvdt"].get("timeout", 0) - sum(r.status == "timeout" for r in lvdt.truth)
    assert 0 <= late <= 1 and len(lvdt_store) == len(good) - late
    stored_mm = list(lvdt_store.variables["displacement_mm"])
    assert all(min(abs(v - r.displacement_mm) for r in good) < 1e-5 for v in stored_mm)
    if not late:
        np.testing.assert_allclose(stored_mm, [r.displacement_mm for r in good], atol=1e-5)
    assert counts["lvdt"].get("modbus_exception", 0) == \
        sum(r.status == "exception" for r in lvdt.truth)
    garbage_in_run = [t for t in cx1.truth if matched[0].time_us <= t.time_us <= end_us
                      and t.status == "garbage"]
    assert sum(t.status == "garbage" for t in sent) <= counts["tilt"].get("garbled", 0) \
        <= len(garbage_in_run)
    assert counts["camera"]["frame_failed"] == 1
    assert report.series["lvdt"].faults == counts["lvdt"]


class RebootingCamera(ClockedCamera):
    """Its timestamp counter restarts from zero before burst ``reboot_at`` (a power cycle)."""

    def __init__(self, reboot_at=2, **kwargs):
        super().__init__(**kwargs)
        self.reboot_at, self.bursts = reboot_at, 0

    def grab_burst(self, frames: int, fps: float) -> list[Frame]:
        if self.bursts == self.reboot_at:
            self.offset_us, self.boot_us = 0, host_time_us()
        self.bursts += 1
        return super().grab_burst(frames, fps)


def test_a_camera_clock_reset_is_detected_and_refitted(tmp_path):
    store = CampaignStore.create(tmp_path / "reboot.zarr")
    camera = RebootingCamera(reboot_at=2)
    Acquisition(camera, {}, store, burst_frames=4, burst_fps=20, every_s=0.0,
                captures=4).run()
    error_us = store.frame_index().time_us - np.array(camera.truth_us)
    # without the refit the frames after the reboot are off by the camera clock's jump (>= 0.1 s);
    # with it, by the host's receive latency: 0.4-1.0 ms measured, 2 ms of room for a loaded CI host
    assert np.max(np.abs(error_us)) <= 2000, error_us
    assert store.event_counts()["camera"]["clock_reset"] == 1
    assert set(store.event_counts()["camera"]) == {"clock_reset"}  # never fell back to arrival


def test_full_queue_drops_and_counts_frames_and_never_grows(tmp_path):
    store = SlowStore.create(tmp_path / "slow.zarr")
    engine = Acquisition(ClockedCamera(latency_us=(0, 1)), {}, store, burst_frames=10,
                         burst_fps=50, every_s=0.0, captures=2, queue_frames=4)
    report = engine.run()
    assert report.frames_dropped >= 5
    assert report.frames_stored + report.frames_dropped == 20
    assert len(store.frame_index("camera")) == report.frames_stored
    assert store.event_counts()["camera"]["dropped"] == report.frames_dropped


def test_stop_event_ends_an_open_ended_run_and_commits_what_arrived(tmp_path, devices):
    cx1, lvdt = devices
    store = CampaignStore.create(tmp_path / "s.zarr")
    stop = threading.Event()
    snapshots = []
    engine = Acquisition(ClockedCamera(), series_plugins(cx1, lvdt), store, burst_frames=3,
                         burst_fps=10, every_s=0.5, captures=None, stop_event=stop,
                         progress=snapshots.append)
    threading.Timer(1.6, stop.set).start()
    t0 = time.monotonic()
    report = engine.run()
    assert time.monotonic() - t0 < 4.0
    assert not report.interrupted and report.captures >= 3
    reopened = CampaignStore.open(store.path)
    assert len(reopened.read_series("tilt")) == report.series["tilt"].samples > 100
    assert len(reopened.read_series("lvdt")) == report.series["lvdt"].samples > 5
    assert len(reopened.frame_index("camera")) == 3 * report.captures
    assert snapshots[-1]["series"]["tilt"]["rate_hz"] == pytest.approx(100, rel=0.15)


def test_camera_dropping_off_is_logged_and_acquisition_goes_on(tmp_path, devices):
    cx1, lvdt = devices
    store = CampaignStore.create(tmp_path / "flaky.zarr")
    camera = FlakyCamera(down=(1, 2))
    report = Acquisition(camera, series_plugins(cx1, lvdt), store, burst_frames=3, burst_fps=20,
                         every_s=0.4, captures=5).run()
    index = store.frame_index("camera")
    assert report.captures == 5 and report.frames_stored == 9       # 3 good bursts of 3
    assert list(np.unique(index.capture)) == [0, 3, 4]          # numbers are not reused
    counts = store.event_counts()["camera"]
    assert counts["disconnect"] == 2 and counts["short_burst"] == 2
    assert camera.opens == 3                                        # reopened after each loss
    tilt = store.read_series("tilt").time_us
    assert np.all(np.diff(tilt) > 0) and len(tilt) > 150          # tilt went on meanwhile


def test_a_killed_acquisition_keeps_every_committed_row(tmp_path):
    path = tmp_path / "killed.zarr"
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(tmp_path.parent.parent)!r})
        from tests.test_acquire import ClockedCamera
        from pipeline.acquisition import Acquisition
        from plugins.base import SensorContext
        from plugins.emulators.cx1 import CX1Emulator, TcpTransport
        from plugins.cx1 import CX1Tilt
        from stores import CampaignStore
        store = CampaignStore.create({str(path)!r})
        emu = CX1Emulator(TcpTransport(), rate_hz=200).start()
        tilt = CX1Tilt(CX1Tilt.Config(port=emu.url), SensorContext(section="tilt"))
        print("started", flush=True)
        Acquisition(ClockedCamera(), {{"tilt": tilt}}, store, burst_frames=5, burst_fps=25,
                    every_s=0.0, captures=None, series_flush_s=0.2).run()
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "started"
    time.sleep(2.5)
    proc.kill()
    proc.wait(timeout=10)
    proc.stdout.close()
    store = CampaignStore.open(path, mode="a")          # recovery truncates uncommitted tails
    index = store.frame_index("camera")
    n = len(index)
    assert n >= 5 and np.all(index.time_us > 1_700_000_000_000_000)
    assert [int(store.read_frame("camera", i)[0, 0]) for i in range(n)] == list(range(n))
    tilt = store.read_series("tilt")
    assert len(tilt) > 100 and np.all(np.isfinite(tilt.variables["tilt_x_deg"]))
    assert np.all(np.diff(tilt.time_us) > 0)


def test_schedule_spaces_bursts_unless_back_to_back(tmp_path):
    store = CampaignStore.create(tmp_path / "sched.zarr")
    camera = ClockedCamera()
    Acquisition(camera, {}, store, burst_frames=2, burst_fps=20, every_s=0.6, captures=3,
                back_to_back=False).run()
    starts = np.array(camera.truth_us[::2])
    np.testing.assert_allclose(np.diff(starts) / 1e6, 0.6, atol=0.2)   # back to back: 0.1 s
    camera = ClockedCamera()
    Acquisition(camera, {}, store, burst_frames=2, burst_fps=20, every_s=600, captures=3).run()
    assert (camera.truth_us[-1] - camera.truth_us[0]) / 1e6 < 1.0   # captures given: no 10 min wait
    assert list(np.unique(store.frame_index("camera").capture)) == list(range(6))


def test_ctrl_c_is_a_clean_stop(tmp_path):
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(tmp_path.parent.parent)!r})
        from tests.test_acquire import ClockedCamera
        from pipeline.acquisition import Acquisition
        from stores import CampaignStore
        store = CampaignStore.create({str(tmp_path / 'int.zarr')!r})
        print("started", flush=True)
        report = Acquisition(ClockedCamera(), {{}}, store, burst_frames=4, burst_fps=20,
                             every_s=0.3, captures=None).run()
        print("interrupted", report.interrupted, report.frames_stored, flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "started"
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    _, flag, stored = out.split()
    assert flag == "True" and int(stored) >= 4
    assert len(CampaignStore.open(tmp_path / "int.zarr").frame_index()) == int(stored)


def write_rehearsal(tmp_path, cx1, lvdt):
    """A campaign YAML: a replayed 4-frame archive, the emulated CX-1 and LVDT, a thermometer."""
    archive = tmp_path / "archive"
    (archive / "frames").mkdir(parents=True)
    rows = ["time,capture,file"]
    for i in range(4):
        cv2.imwrite(str(archive / "frames" / f"{i}.png"), np.full(SHAPE, 10 * i, np.uint8))
        rows.append(f"2026-06-01T08:00:0{i}Z,{i // 2},frames/{i}.png")
    (archive / "frames.csv").write_text("\n".join(rows) + "\n")
    config = tmp_path / "campaign.yaml"
    config.write_text(textwrap.dedent(f"""
        name: rehearsal
        store: {tmp_path / 'r.zarr'}
        camera:
          plugin: replay
          archive: {archive}
          width: {SHAPE[1]}
          height: {SHAPE[0]}
          intrinsics: {{fx: 100.0, fy: 100.0, cx: 32.0, cy: 24.0, dist: [0, 0, 0, 0, 0]}}
          burst: {{frames: 2, fps: 10}}
        tilt:
          plugin: cx1
          port: {cx1.url}
        lvdt:
          plugin: lvdt-modbus
          port: {lvdt.port}
          register: 0
          datatype: uint16
          scale: {50 / 65535}
        air:
          plugin: thermometer
          rate_hz: 20
        targets:
          stationary: {{cols: 5, rows: 4, square_mm: 31.75, roi: [0, 0, 30, 48]}}
          moving: {{cols: 5, rows: 4, square_mm: 31.75, roi: [31, 0, 64, 48]}}
        schedule: {{every: 10min}}
    """))
    return config


def test_run_acquisition_from_a_campaign_with_a_third_party_section(tmp_path, devices):

    cx1, lvdt = devices
    config = write_rehearsal(tmp_path, cx1, lvdt)
    campaign = load_campaign(config)
    store = CampaignStore.create(campaign.store, campaign_yaml=config.read_text())
    report = run_acquisition(campaign, store, captures=2)
    assert report.frames_stored == 4 and report.captures == 2
    assert set(store.sections()) >= {"camera", "tilt", "lvdt", "air"}
    air = xr.open_zarr(store.path, group="raw/air", consolidated=False)
    assert air["air_temperature_c"].attrs["units"] == "degC" and air.sizes["time"] >= 1
    tilt = xr.open_zarr(store.path, group="raw/tilt", consolidated=False)
    assert tilt["tilt_x_deg"].attrs["units"] == "deg" and tilt.sizes["time"] > 20


def test_hivbdm_acquire_checks_the_link_with_one_capture(tmp_path, devices):
    from tests.conftest import run_cli

    config = write_rehearsal(tmp_path, *devices)
    done = run_cli("acquire", str(config), "--captures", "1", "--store", str(tmp_path / "cli.zarr"),
                   timeout=120)
    assert done.returncode == 0, done.stderr
    assert "camera: 1 captures, 2 frames stored" in done.stdout
    assert "tilt:" in done.stdout and "lvdt:" in done.stdout and "air:" in done.stdout
    assert len(CampaignStore.open(tmp_path / "cli.zarr").frame_index()) == 2
    assert "stopped" not in done.stdout
    bad = run_cli("acquire", str(tmp_path / "missing.yaml"), "--captures", "1")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    cx1 = devices[0]
    config.write_text(config.read_text().replace(cx1.url, str(tmp_path / "ttyNOPE")))
    dead = run_cli("acquire", str(config), "--captures", "1", "--store", str(tmp_path / "d.zarr"),
                   timeout=120)
    assert dead.returncode == 1 and "no data from tilt" in dead.stderr
    assert "tilt: 0 samples" in dead.stdout and "faults connect" in dead.stdout


def test_hivbdm_acquire_stops_cleanly_on_sigterm(tmp_path, devices):
    config = write_rehearsal(tmp_path, *devices)
    store = tmp_path / "term.zarr"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "acquire", str(config),
                             "--store", str(store)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (store / "raw" / "camera").exists():
        time.sleep(0.2)
    time.sleep(1.0)                                  # the next burst is 10 min away
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "stopped; everything that arrived is committed" in out
    reopened = CampaignStore.open(store)
    assert len(reopened.frame_index()) == 2
    assert len(reopened.read_series("tilt")) > 50


def test_engine_import_stays_light():
    """The emulators start light (no store, no OpenCV, no optional stack); the acquisition
    room loads no optional heavy stack (it does load the store and OpenCV, for the import)."""
    emulators = ("import sys, plugins.emulators.cx1, plugins.emulators.modbus_lvdt, "
                 "plugins.emulators.gige_camera; "
                 "heavy = {'serial', 'pymodbus', 'zarr', 'gi', 'cv2', 'prefect'} & set(sys.modules); "
                 "print(', '.join(sorted(heavy))); sys.exit(bool(heavy))")
    engine = ("import sys, pipeline.acquisition; "
              "heavy = {'serial', 'pymodbus', 'gi', 'prefect', 'gtsam'} & set(sys.modules); "
              "print(', '.join(sorted(heavy))); sys.exit(bool(heavy))")
    for code in (emulators, engine):
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              check=False)
        assert done.returncode == 0, f"imported at module load: {done.stdout.strip()} {done.stderr}"


class StreamingCamera(ClockedCamera):
    """A ClockedCamera that also streams (continuous mode); counts starts and can fail mid-way.

    ``reboot_at``: its timestamp counter restarts from zero at that frame (a power cycle);
    ``fail_at``: the stream raises SensorFault at that frame, once (the camera gone).
    """

    def __init__(self, reboot_at=None, fail_at=None, **kwargs):
        super().__init__(**kwargs)
        self.starts, self.opens = 0, 0
        self.reboot_at, self.fail_at = reboot_at, fail_at

    def open(self) -> None:
        self.opens += 1

    def stream(self, fps: float, frames=None):
        self.starts += 1
        start = time.monotonic()
        for k in itertools.count():
            time.sleep(max(0.0, start + k / fps - time.monotonic()))
            if self.served == self.fail_at:
                self.fail_at = None
                raise SensorFault("disconnected", "camera gone; reconnecting failed")
            if self.served == self.reboot_at:
                self.offset_us, self.boot_us = 0, host_time_us()
            yield from self.grab_burst(1, fps)


def test_continuous_mode_is_chosen_for_back_to_back_or_short_gaps_only():

    cam = StreamingCamera()
    assert continuous_mode(cam, None, True, 10, 10, 600)          # asked back to back
    assert continuous_mode(cam, None, False, 10, 10, 1.5)         # 0.5 s gap
    assert not continuous_mode(cam, None, False, 10, 10, 3.0)     # 2 s gap: bursts
    assert not continuous_mode(cam, None, False, 10, 10, 600)     # a campaign's 10 minutes
    assert not continuous_mode(cam, False, True, 10, 10, 0)       # asked not to
    assert not continuous_mode(ClockedCamera(), None, True, 10, 10, 0)   # no stream()
    engine = Acquisition(cam, {}, None, burst_frames=2, burst_fps=20, every_s=600, captures=3)
    assert engine.back_to_back and not engine.continuous   # a rehearsal keeps one start a capture


@pytest.mark.realtime
def test_continuous_back_to_back_cuts_one_stream_and_never_drops_a_long_burst(tmp_path):
    store = CampaignStore.create(tmp_path / "cont.zarr")
    camera = StreamingCamera()
    report = Acquisition(camera, {}, store, burst_frames=12, burst_fps=20, every_s=0.0,
                         captures=3, back_to_back=True, queue_frames=6).run()
    assert report.continuous and camera.starts == 1
    assert report.frames_dropped == 0 and report.frames_stored == 36   # bursts of 12 > queue 6
    index = store.frame_index("camera")
    assert list(index.capture) == [0] * 12 + [1] * 12 + [2] * 12
    error_us = index.time_us - np.array(camera.truth_us)
    assert np.max(np.abs(error_us)) <= 1000, error_us        # mapped camera time, not arrival
    assert np.all(np.diff(index.time_us) > 0)
    assert np.all(index.camera_time_us >= 0)


def test_continuous_with_a_short_gap_keeps_the_schedule(tmp_path):
    store = CampaignStore.create(tmp_path / "gap.zarr")
    camera = StreamingCamera()
    report = Acquisition(camera, {}, store, burst_frames=2, burst_fps=20, every_s=0.5,
                         captures=3, back_to_back=False).run()
    assert report.continuous and camera.starts == 1
    index = store.frame_index("camera")
    assert list(index.capture) == [0, 0, 1, 1, 2, 2]
    starts_s = index.time_us[::2] / 1e6
    np.testing.assert_allclose(np.diff(starts_s), 0.5, atol=0.15)  # back to back: 0.1 s
    assert report.frames_between >= 8                  # ~0.4 s of 20 fps between captures
    assert "schedule" not in store.event_counts().get("camera", {})


def test_continuous_clock_reset_is_detected_and_refitted(tmp_path):
    store = CampaignStore.create(tmp_path / "reboot.zarr")
    camera = StreamingCamera(reboot_at=9)
    Acquisition(camera, {}, store, burst_frames=4, burst_fps=20, every_s=0.0,
                captures=5, back_to_back=True).run()
    error_us = store.frame_index().time_us - np.array(camera.truth_us)
    # without the refit the frames after the reboot are off by the camera clock's jump (>= 0.1 s);
    # with it, by the host's receive latency: 0.4-1.0 ms measured, 2 ms of room for a loaded CI host
    assert np.max(np.abs(error_us)) <= 2000, error_us
    assert store.event_counts()["camera"]["clock_reset"] == 1


def test_continuous_stream_failure_is_logged_reopened_and_goes_on(tmp_path):
    store = CampaignStore.create(tmp_path / "fail.zarr")
    camera = StreamingCamera(fail_at=6)
    report = Acquisition(camera, {}, store, burst_frames=4, burst_fps=20, every_s=0.0,
                         captures=4, back_to_back=True).run()
    index = store.frame_index("camera")
    assert report.captures == 4 and report.frames_stored == 14     # capture 1 cut at 2 frames
    assert list(np.unique(index.capture, return_counts=True)[1]) == [4, 2, 4, 4]
    counts = store.event_counts()["camera"]
    assert counts["disconnected"] == 1 and counts["short_burst"] == 1
    assert camera.opens == 2 and camera.starts == 2
