"""Fault handling issue 12 item 3 asks for, one test per handling (benchmarks/faults.py runs them
all at once under `campaign serve`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

from pipeline.config import parse_campaign
from pipeline.core import FrameStatus
from stores import CampaignStore, CorruptFrameError

SMALL = """\
name: small
camera:
  plugin: synthetic
  scenario: table4-x
  width: 64
  height: 48
  intrinsics: {fx: 100, fy: 100, cx: 32, cy: 24}
  burst: {frames: 3, fps: 10}
targets:
  moving:     {cols: 5, rows: 4, square_mm: 31.75, roi: [0, 0, 30, 40]}
  stationary: {cols: 5, rows: 4, square_mm: 31.75, roi: [32, 0, 64, 40]}
schedule: {every: 1s}
"""


def _flip_a_byte(store_path: Path, frame: int) -> None:
    chunk = store_path / "raw" / "camera" / "frames" / "c" / str(frame) / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01          # one bit: a decoder alone could pass it as pixels
    chunk.write_bytes(bytes(data))


def test_a_corrupted_frame_chunk_is_flagged_and_skipped_never_read_as_pixels(tmp_path):
    path = tmp_path / "s.zarr"
    store = CampaignStore.create(str(path), codec="none", campaign_yaml=SMALL)
    frames = np.arange(3 * 48 * 64, dtype=np.uint8).reshape(3, 48, 64)
    store.append_frames("camera", frames, [1_000_000, 1_100_000, 1_200_000], capture=0,
                        status=FrameStatus.OK)
    _flip_a_byte(path, 1)
    with pytest.raises(CorruptFrameError) as err:
        store.read_frames("camera", [0, 1, 2])
    assert err.value.frames == [1]
    np.testing.assert_array_equal(store.read_frame("camera", 2), frames[2])
    with pytest.raises(ValueError, match="checksum"):      # plain zarr refuses it too
        zarr.open_group(str(path), mode="r")["raw/camera/frames"][1]
    assert xr.open_zarr(str(path), group="raw/camera", consolidated=False).sizes["frame"] == 3

    from pipeline.processing._steps import detect_frames

    counts = detect_frames(store, parse_campaign(SMALL, validate_plugins=False), np.arange(3))
    det = store.read_detections()
    assert det.status[1].tolist() == [FrameStatus.UNREADABLE] * 2     # both targets
    assert np.isnan(det.corners_px[1]).all()
    assert FrameStatus.UNREADABLE not in det.status[[0, 2]]
    assert counts["UNREADABLE"] == 2
    events = store.events("camera", "corrupt_frame")
    assert len(events) == 1 and "frame 1" in events[0]["message"]


def test_serve_records_a_run_that_crashed_before_its_flow_started(tmp_path, prefect_harness):
    """A flow-run process that dies before the flow's code runs logs nothing to the store:
    serve's run monitor records Prefect's CRASHED state and the run_failed rule sees it."""
    import io
    import threading
    import time

    from prefect.client.orchestration import get_client
    from prefect.states import Crashed, Pending

    from pipeline.campaign._serve import Console, _Serve
    from pipeline.processing.flows import campaign_tags, process_deployment

    text = SMALL.replace("name: small", f"name: crash\nstore: {tmp_path / 's.zarr'}") + (
        "processing: {methods: [target]}\n"
        "alerts:\n  notify: ['json://127.0.0.1:1/closed']\n"
        "  rules:\n    - {name: runs, kind: run_failed}\n")
    campaign = parse_campaign(text, validate_plugins=False)
    store = CampaignStore.create(campaign.store, campaign_yaml=text)
    deployment_id = process_deployment(campaign, campaign.store).apply()
    since = __import__("datetime").datetime.now(__import__("datetime").UTC)
    with get_client(sync_client=True) as client:
        run = client.create_flow_run_from_deployment(deployment_id, tags=campaign_tags("crash"))
        client.set_flow_run_state(run.id, Pending(), force=True)
        client.set_flow_run_state(run.id, Crashed(
            message="Unexpected exception encountered when trying to load flow"), force=True)
    out = io.StringIO()
    serve = _Serve(campaign, store, Console(out))
    monitor = threading.Thread(target=serve.monitor, args=(deployment_id, since), daemon=True)
    monitor.start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not store.events("process", "crashed"):
        time.sleep(0.2)
    time.sleep(2.5)                                     # a second poll must not record it again
    serve.stop.set()
    monitor.join(timeout=10)
    crashed = store.events("process", "crashed")
    assert len(crashed) == 1
    assert "captures not yet loaded" in crashed[0]["message"] and "load flow" in crashed[0]["message"]
    assert "alert raised: runs: processing run crashed" in out.getvalue()


def test_serve_records_a_failed_run_that_could_not_record_itself_once(tmp_path, prefect_harness):
    """A run that fails on a full disk cannot write its ``process``/``failed`` event: Prefect says
    FAILED, the store said nothing. Serve's run monitor writes it (once); a failed run that did
    record itself is not recorded twice."""
    import io
    import threading
    import time

    from prefect.client.orchestration import get_client
    from prefect.states import Failed, Pending, Running

    from pipeline.campaign._serve import Console, _Serve
    from pipeline.processing.flows import campaign_tags, process_deployment

    text = SMALL.replace("name: small", f"name: failing\nstore: {tmp_path / 's.zarr'}") + (
        "processing: {methods: [target]}\n")
    campaign = parse_campaign(text, validate_plugins=False)
    store = CampaignStore.create(campaign.store, campaign_yaml=text)
    deployment_id = process_deployment(campaign, campaign.store).apply()
    since = __import__("datetime").datetime.now(__import__("datetime").UTC)
    with get_client(sync_client=True) as client:
        for recorded in (False, True):
            run = client.create_flow_run_from_deployment(deployment_id,
                                                         tags=campaign_tags("failing"))
            client.set_flow_run_state(run.id, Pending(), force=True)
            client.set_flow_run_state(run.id, Running(), force=True)
            time.sleep(1.5)
            if recorded:       # the flow's own event, from another process's handle
                CampaignStore.open(campaign.store, mode="a").log_event(
                    "process", "failed", "OSError: it recorded itself")
            time.sleep(1.5)
            client.set_flow_run_state(run.id, Failed(
                message="Flow run encountered an exception: OSError: [Errno 28] No space left "
                        "on device"), force=True)
            time.sleep(2.5)
    out = io.StringIO()
    serve = _Serve(campaign, store, Console(out))
    monitor = threading.Thread(target=serve.monitor, args=(deployment_id, since), daemon=True)
    monitor.start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and len(store.events("process", "failed")) < 2:
        time.sleep(0.2)
    time.sleep(2.5)                                     # a second poll must not record it again
    serve.stop.set()
    monitor.join(timeout=10)
    failed = [e["message"] for e in store.events("process", "failed")]
    assert len(failed) == 2, failed
    assert failed.count("OSError: it recorded itself") == 1
    ours = [m for m in failed if "could not record it" in m]
    assert len(ours) == 1 and "No space left on device" in ours[0]


class _NoiseCamera:
    """A camera plugin of the contract (plugins.base) serving seeded 200×200 noise frames."""

    def __new__(cls):
        from plugins.base import CameraPlugin, Frame, PluginConfig, SensorContext

        class NoiseCamera(CameraPlugin):
            name = "test-noise"

            def grab_burst(self, frames, fps):
                out = []
                for _ in range(frames):
                    self.served += 1
                    image = np.random.default_rng(self.served).integers(0, 255, (200, 200),
                                                                        dtype=np.uint8)
                    out.append(Frame(image, self.context.clock_us(), camera_time_us=self.served))
                return out

        camera = NoiseCamera(PluginConfig(), SensorContext(section="camera"))
        camera.served = 0
        return camera


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs (root only): a real ENOSPC."""
    import os
    import subprocess

    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                      check=False).returncode:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_pauses_acquisition_once_and_it_resumes_when_space_returns(small_disk,
                                                                              capfd):
    import threading
    import time

    from pipeline.acquisition._engine import Acquisition

    store = CampaignStore.create(str(small_disk / "s.zarr"), codec="none", campaign_yaml=SMALL)
    camera = _NoiseCamera()
    stop = threading.Event()
    engine = Acquisition(camera, {}, store, burst_frames=2, burst_fps=50, every_s=0.2,
                         frame_shape=(200, 200), stop_event=stop, continuous=False)
    engine.disk.resume_bytes = 400_000
    run = threading.Thread(target=engine.run)
    run.start()
    time.sleep(1.0)
    filler = small_disk / "filler"
    with open(filler, "wb") as fh:                      # take every free byte
        try:
            while True:
                fh.write(b"\0" * 65536)
                fh.flush()
        except OSError:
            pass
    time.sleep(1.0)
    paused_frames = len(CampaignStore.open(store.path).frame_index())
    time.sleep(1.0)
    assert len(CampaignStore.open(store.path).frame_index()) == paused_frames   # stopped
    filler.unlink()
    time.sleep(1.5)
    stop.set()
    run.join(timeout=30)
    err = capfd.readouterr().err
    assert err.count("disk full writing") == 1 and err.count("disk space back") == 1
    reread = CampaignStore.open(store.path)
    index = reread.frame_index()
    assert len(index) > paused_frames > 0                  # resumed
    kinds = [e["kind"] for e in reread.events("acquisition")]
    assert kinds.count("disk_full") == 1 and kinds.count("disk_resumed") == 1
    assert not reread.events("camera", "write_failed")
    pixels = reread.read_frames("camera", np.arange(len(index)))     # every chunk checks out
    for i, cam_us in enumerate(index.camera_time_us):               # and is the frame served
        expected = np.random.default_rng(int(cam_us)).integers(0, 255, (200, 200), dtype=np.uint8)
        np.testing.assert_array_equal(pixels[i], expected)
    assert xr.open_zarr(store.path, group="raw/camera", consolidated=False).sizes["frame"] == len(index)


def test_a_host_clock_step_is_logged_once_and_never_moves_the_schedule(tmp_path):
    """The wall clock steps +2 s then −2 s (an emulated host clock: stepping the real one needs
    root and disturbs the machine): two events, bursts stay on the monotonic schedule."""
    import threading
    import time

    from pipeline.acquisition._engine import Acquisition

    step = {"us": 0}

    def wall_us() -> int:
        return time.time_ns() // 1000 + step["us"]

    store = CampaignStore.create(str(tmp_path / "s.zarr"), codec="none", campaign_yaml=SMALL)
    stop = threading.Event()
    engine = Acquisition(_NoiseCamera(), {}, store, burst_frames=2, burst_fps=50, every_s=0.25,
                         frame_shape=(200, 200), stop_event=stop, continuous=False,
                         clock_us=wall_us)
    run = threading.Thread(target=engine.run)
    run.start()
    time.sleep(1.2)
    step["us"] = 2_000_000
    time.sleep(1.0)
    step["us"] = 0
    time.sleep(1.0)
    stop.set()
    run.join(timeout=30)
    steps = store.events("acquisition", "clock_step")
    assert [e["message"].split(" at ")[0] for e in steps] == [
        "host clock stepped by +2.000 s", "host clock stepped by -2.000 s"]
    index = store.frame_index()
    first = index.time_us[np.r_[True, np.diff(index.capture) > 0]]
    starts_s = np.diff(first) / 1e6
    jumped = np.abs(starts_s - 0.25) > 1.0
    assert jumped.sum() == 2                  # the two steps show in the stamps, once each ...
    assert np.all(np.abs(starts_s[~jumped] - 0.25) < 0.2)      # ... the schedule never moved
    assert not store.events("camera", "clock_reset")      # not taken for a camera reboot


@pytest.mark.camera
def test_faults_benchmark_quick_counts_every_fault_and_processes_every_capture_once():
    """benchmarks/faults.py --quick (no fault-free reference): minutes, not seconds (serve, its
    Prefect server, three emulators and a 10 s unplug cannot be made shorter honestly)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "faults.py"), "--quick",
                           "--no-reference"], capture_output=True, text=True, timeout=1200,
                          cwd=root, check=False)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    rows = {}
    for line in done.stdout.splitlines():        # columns: 26, 22, 17, 17 wide
        if line[:26].strip() in FAULTS:
            rows[line[:26].strip()] = [line[50:67].strip(), line[68:85].strip()]
    assert set(rows) == set(FAULTS), done.stdout
    for name, (detected, counted) in rows.items():
        if name == "disk full" and "skipped" in done.stdout:
            continue
        assert detected == counted, (name, detected, counted)         # status shows the store
        assert all(int(x) >= 1 for x in detected.split(" / ")), (name, detected)
    for label in ("frames detected twice", "frames never detected", "captures in the result twice",
                  "captures missing from the result"):
        assert any(line.startswith(label) and line.split()[-2] == "0"
                   for line in done.stdout.splitlines()), label


FAULTS = {"CX-1 bad checksum (0.5%)", "CX-1 noise bytes (0.5%)", "Modbus timeouts (1%)",
          "camera unplugged", "GVSP packet loss (0.1%)", "Prefect server killed",
          "host clock step ±2 s", "disk full", "corrupted frame chunk"}
