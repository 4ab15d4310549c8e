"""The gige plugin against the emulated GigE Vision camera over real GVCP/GVSP on loopback."""

from __future__ import annotations

import inspect
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.acquisition import Acquisition
from pipeline.core import FrameStatus
from pipeline.simulation import make_scenario
from plugins.base import SensorContext, SensorFault
from plugins.emulators import gige_camera as emulated
from plugins.emulators.gige_camera import (
    color_test_pattern,
    crop_roi,
    pattern_frame,
    to_pixel_format,
)
from plugins.gige import (
    DTYPES,
    PFNC,
    AravisMissing,
    GigECamera,
    GigEConfig,
    GigEConfigError,
    check_bayer_offset,
    check_color,
    format_color_filter,
    frames_skipped,
    fresh_stamp_ns,
    region_from,
    shifted_pattern,
)
from stores import CampaignStore

REPO = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 640, 512
READY_TIMEOUT_S = 30.0


class Emulator:
    """The camera emulator as a subprocess; ``stop`` kills it and waits for its port to free."""

    def __init__(self, truth: Path, *extra: str):
        self.truth = truth
        self.args = [sys.executable, "-m", "plugins.emulators.gige_camera", "--width", str(WIDTH),
                     "--height", str(HEIGHT), "--truth", str(truth), *extra]
        self.proc: subprocess.Popen | None = None

    def start(self) -> Emulator:
        deadline = time.monotonic() + READY_TIMEOUT_S
        log = self.truth.with_suffix(".stderr")
        while True:
            with open(log, "w") as err_file:           # a file: a full pipe would block it
                self.proc = subprocess.Popen(self.args, cwd=REPO, stdout=subprocess.PIPE,
                                             stderr=err_file, text=True)
            line = self.proc.stdout.readline()
            if line.startswith("{") and json.loads(line).get("event") == "ready":
                return self
            self.proc.wait(timeout=10)
            err = log.read_text()
            if "in use" not in err or time.monotonic() > deadline:   # a previous one still exiting
                raise RuntimeError(f"emulator did not start: {err}")
            time.sleep(0.2)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None

    def served(self) -> dict[int, dict]:
        """Truth records of the frames served, by camera timestamp in µs."""
        records = [json.loads(line) for line in self.truth.read_text().splitlines()]
        return {r["camera_time_ns"] // 1000: r for r in records if "frame_id" in r}


@pytest.fixture
def emulator(tmp_path):
    """Start an emulator with extra arguments; every one started is killed at teardown."""
    started: list[Emulator] = []

    def start(*extra: str) -> Emulator:
        emu = Emulator(tmp_path / "truth.jsonl", *extra).start()
        started.append(emu)
        return emu

    yield start
    for emu in started:
        emu.stop()


def make_camera(color: str | None = None, **keys) -> tuple[GigECamera, SensorContext]:
    """The plugin on the emulator; ``color`` gives it a campaign whose camera.color is that."""
    campaign = None if color is None else SimpleNamespace(camera=SimpleNamespace(color=color))
    context = SensorContext("camera", campaign=campaign)
    keys.setdefault("device", "127.0.0.1")
    keys.setdefault("packet_size", 8192)
    return GigECamera(GigEConfig(**keys), context), context


def expected_image(record: dict, pixel_format: str, color: str = "mono",
                   bit_depth: int = 8) -> np.ndarray:
    """What the emulator put in this frame: its pattern cropped to the ROI it was set to."""
    index = record["capture"] * 10 + record["frame"]
    full = to_pixel_format(pattern_frame(index, HEIGHT, WIDTH, bit_depth, color), pixel_format)
    return crop_roi(full, record["x"], record["y"], record["width"], record["height"])


def test_import_does_not_import_gi():
    code = "import sys, plugins.gige; assert 'gi' not in sys.modules, 'gi imported'"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)


def test_missing_aravis_names_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gi", None)
    camera, _ = make_camera()
    with pytest.raises(AravisMissing) as err:
        camera.open()
    assert "gir1.2-aravis-0.8" in str(err.value) and "pygobject<3.51" in str(err.value)


def test_frames_skipped_counts_gaps_across_the_16_bit_wrap():
    assert frames_skipped(None, 7) == 0
    assert frames_skipped(7, 8) == 0
    assert frames_skipped(7, 10) == 2
    assert frames_skipped(65534, 1) == 1        # 65535 was lost; block id 0 is never used
    assert frames_skipped(65535, 1) == 0


def test_a_stamp_not_after_the_last_is_stale():
    assert fresh_stamp_ns(2_000, 1_000) == 2_000
    assert fresh_stamp_ns(1_000, 1_000) == 0           # the buffer's previous frame's stamp
    assert fresh_stamp_ns(500, 1_000) == 0
    assert fresh_stamp_ns(0, 0) == 0                   # no stamp at all


def test_region_from_roi_campaign_or_sensor():
    assert region_from((8, 4, 328, 244), None, (640, 512)) == (8, 4, 320, 240)
    assert region_from(None, (600, 500), (640, 512)) == (0, 0, 600, 500)
    assert region_from(None, None, (640, 512)) == (0, 0, 640, 512)
    with pytest.raises(GigEConfigError, match="runs off"):
        region_from((100, 0, 700, 100), None, (640, 512))


def test_bayer_formats_name_their_pattern_and_mono_none():
    assert [format_color_filter(f"Bayer{o}8") for o in ("RG", "GR", "GB", "BG")] == \
        ["RGGB", "GRBG", "GBRG", "BGGR"]
    assert format_color_filter("BayerBG12") == "BGGR"
    assert format_color_filter("Mono8") is None and format_color_filter("Mono12") is None
    assert DTYPES["BayerRG8"] == np.uint8 and DTYPES["BayerGB12"] == np.dtype("<u2")
    assert GigEConfig(pixel_format="BayerGR12").pixel_format == "BayerGR12"


def test_pfnc_codes_are_aravis_own():
    gi = pytest.importorskip("gi")
    gi.require_version("Aravis", "0.8")
    from gi.repository import Aravis

    assert PFNC == emulated.PFNC
    for name, code in PFNC.items():                       # BayerRG12 → PIXEL_FORMAT_BAYER_RG_12
        kind, order, bits = re.fullmatch(r"(Mono|Bayer)(RG|GR|GB|BG)?(\d+)", name).groups()
        constant = "_".join(filter(None, ("PIXEL_FORMAT", kind.upper(), order, bits)))
        assert getattr(Aravis, constant) == code, name


def test_an_odd_offset_shifts_the_pattern_and_the_plugin_refuses_it():
    assert shifted_pattern("RGGB", 1, 0) == "GRBG"
    assert shifted_pattern("RGGB", 0, 1) == "GBRG"
    assert shifted_pattern("RGGB", 3, 5) == "BGGR"
    assert shifted_pattern("GBRG", 2, 4) == "GBRG"
    mosaic = emulated.sample_cfa(color_test_pattern(0, 8, 8), "RGGB")
    for x, y in ((1, 0), (0, 1), (1, 1)):             # what a client would see from (x, y)
        rgb = color_test_pattern(0, 8, 8)[y:, x:]
        expected = emulated.sample_cfa(rgb, shifted_pattern("RGGB", x, y))
        np.testing.assert_array_equal(mosaic[y:, x:][:6, :6], expected[:6, :6])
    check_bayer_offset((8, 4, 320, 240), "BayerRG8")
    check_bayer_offset((7, 3, 320, 240), "Mono8")
    with pytest.raises(GigEConfigError, match=r"x=7 y=4: .* even x and y .*RGGB.* GRBG"):
        check_bayer_offset((7, 4, 320, 240), "BayerRG8")


def test_pixel_format_at_odds_with_camera_color_is_one_line_at_open():
    check_color("BayerRG8", "bayer_rg")
    check_color("Mono12", "mono")
    with pytest.raises(GigEConfigError) as err:
        check_color("BayerRG8", "bayer_bg")
    assert str(err.value) == ("pixel_format 'BayerRG8' sends RGGB pixels but camera.color is "
                              "'bayer_bg': set camera.color: bayer_rg, or pixel_format to "
                              "BayerBG8 or BayerBG12")
    with pytest.raises(GigEConfigError, match="camera.color: mono, or pixel_format to BayerGR8"):
        check_color("Mono8", "bayer_gr")
    camera, _ = make_camera(color="mono", pixel_format="BayerRG12", connect_attempts=1)
    with pytest.raises(GigEConfigError, match="sends RGGB pixels but camera.color is 'mono'") \
            as err:
        camera.open()                                     # before any camera is needed
    assert "\n" not in str(err.value)


def test_config_rejects_unknown_keys_and_formats():
    with pytest.raises(ValueError):
        GigEConfig(device="127.0.0.1", pixel_format="Mono10")
    with pytest.raises(ValueError):
        GigEConfig(device="127.0.0.1", exposure=100)
    with pytest.raises(ValueError):
        GigEConfig(roi=(10, 10, 5, 20))


@pytest.mark.camera
def test_burst_matches_what_the_camera_served(emulator):
    emu = emulator()
    camera, context = make_camera(roi=(8, 4, 328, 244), exposure_us=5000, gain_db=3)
    with camera:
        frames = camera.grab_burst(6, 20.0)
    served = emu.served()
    assert [f.status for f in frames] == [FrameStatus.OK] * 6
    assert context.counters == {}
    arrival_us = []
    for frame in frames:
        record = served[frame.camera_time_us]
        assert (record["x"], record["y"], record["width"], record["height"]) == (8, 4, 320, 240)
        assert (record["exposure_us"], record["gain"]) == (5000, 3)
        assert frame.image.shape == (240, 320) and frame.image.dtype == np.uint8
        np.testing.assert_array_equal(frame.image, expected_image(record, "Mono8"))
        arrival_us.append(frame.time_us - record["host_time_ns"] // 1000)
    assert min(arrival_us) >= 0 and max(arrival_us) < 500_000    # host clock, after the stamp
    assert np.median(arrival_us) < 20_000                       # the leader's arrival, not later
    stamps_us = [f.camera_time_us for f in frames[1:]]      # the first comes at start
    assert abs((stamps_us[-1] - stamps_us[0]) / (len(stamps_us) - 1) - 50_000) < 5_000


@pytest.mark.camera
@pytest.mark.parametrize("pixel_format, top", [("Mono12", 4095), ("Mono16", 65535)])
def test_16_bit_formats(emulator, pixel_format, top):
    emu = emulator()
    camera, _ = make_camera(pixel_format=pixel_format)
    with camera:
        frames = camera.grab_burst(2, 20.0)
    served = emu.served()
    for frame in frames:
        assert frame.status == FrameStatus.OK and frame.image.dtype == np.dtype("<u2")
        assert frame.image.shape == (HEIGHT, WIDTH) and int(frame.image.max()) <= top
        np.testing.assert_array_equal(frame.image,
                                      expected_image(served[frame.camera_time_us], pixel_format))


@pytest.mark.camera
def test_bayer_rg8_frames_are_the_mosaic_the_camera_served(emulator):
    emu = emulator("--color", "bayer_rg")
    camera, context = make_camera(color="bayer_rg", pixel_format="BayerRG8", roi=(8, 4, 328, 244))
    with camera:
        assert camera.color_filter == "RGGB"
        frames = camera.grab_burst(4, 20.0)
    served = emu.served()
    assert [f.status for f in frames] == [FrameStatus.OK] * 4 and context.counters == {}
    for frame in frames:
        record = served[frame.camera_time_us]
        assert record["pixel_format"] == "BayerRG8"          # the camera's register when sent
        assert frame.image.shape == (240, 320) and frame.image.dtype == np.uint8
        np.testing.assert_array_equal(frame.image, expected_image(record, "BayerRG8", "bayer_rg"))
        index = record["capture"] * 10 + record["frame"]
        rgb = color_test_pattern(index, HEIGHT, WIDTH)[4:244, 8:328]
        for k, channel in enumerate(camera.color_filter):     # each site holds its filter's colour
            dy, dx = divmod(k, 2)
            np.testing.assert_array_equal(frame.image[dy::2, dx::2],
                                          rgb[dy::2, dx::2, "RGB".index(channel)])


@pytest.mark.camera
def test_bayer_rg12_is_uint16_with_12_bit_values(emulator):
    emu = emulator("--color", "bayer_rg", "--bit-depth", "16")
    camera, _ = make_camera(pixel_format="BayerRG12")
    with camera:
        assert camera.color_filter == "RGGB"
        frames = camera.grab_burst(2, 20.0)
    served = emu.served()
    for frame in frames:
        record = served[frame.camera_time_us]
        assert frame.status == FrameStatus.OK and record["pixel_format"] == "BayerRG12"
        assert frame.image.dtype == np.dtype("<u2") and frame.image.shape == (HEIGHT, WIDTH)
        assert int(frame.image.max()) <= 4095 and len(np.unique(frame.image & 0xF)) == 16
        np.testing.assert_array_equal(
            frame.image, expected_image(record, "BayerRG12", "bayer_rg", bit_depth=16))
        np.testing.assert_array_equal(frame.image[0::2, 0::2] >> 4,          # R sites: R values
                                      color_test_pattern(record["capture"] * 10 + record["frame"],
                                                         HEIGHT, WIDTH)[0::2, 0::2, 0])


@pytest.mark.camera
def test_a_bayer_order_the_camera_lacks_is_one_line_naming_what_it_offers(emulator):
    emulator("--color", "bayer_rg")
    camera, _ = make_camera(pixel_format="BayerBG8")
    with pytest.raises(GigEConfigError) as err:
        camera.open()
    assert str(err.value) == ("pixel_format 'BayerBG8' not offered by the camera "
                              "(it offers BayerRG8, BayerRG12)")
    odd, _ = make_camera(pixel_format="BayerRG8", roi=(5, 4, 325, 244))
    with pytest.raises(GigEConfigError, match="x=5 y=4: .* reads as GRBG"):
        odd.open()
    odd.close()


@pytest.mark.camera
def test_a_mono_camera_offers_no_bayer_format(emulator):
    emulator()
    camera, _ = make_camera(pixel_format="BayerRG8")
    with pytest.raises(GigEConfigError, match=r"it offers Mono8, Mono12, Mono16\)$"):
        camera.open()
    mono, _ = make_camera(color="mono")
    with mono:
        assert mono.color_filter is None
        assert mono.grab_burst(1, 20.0)[0].image.dtype == np.uint8


@pytest.mark.camera
@pytest.mark.skipif("color" not in inspect.signature(make_scenario).parameters,
                    reason="the simulator renders no colour scenarios yet")
def test_bayer_frames_are_the_simulators_mosaics(emulator):
    scene = make_scenario("table4-x", captures=1, frames_per_capture=1, seed=3, color="bayer_rg")
    emulator("--scenario", "table4-x", "--frames-per-capture", "1", "--seed", "3", "--color",
             "bayer_rg", "--width", str(scene.width), "--height", str(scene.height))
    camera, _ = make_camera(color="bayer_rg", pixel_format="BayerRG8")
    with camera:
        frame = camera.grab_burst(1, 10.0)[0]
    assert camera.color_filter == "RGGB"
    np.testing.assert_array_equal(frame.image, scene.render(0, 0))


@pytest.mark.camera
def test_bursts_get_successive_captures_and_open_by_device_id(emulator):
    emu = emulator("--captures", "3")
    camera, _ = make_camera(device="Aravis-Fake-HIVBDM-EMU")
    with camera:
        bursts = [camera.grab_burst(2, 20.0) for _ in range(3)]
    served = emu.served()
    captures = [[served[f.camera_time_us]["capture"] for f in burst] for burst in bursts]
    assert captures == [[0, 0], [1, 1], [2, 2]]


@pytest.mark.camera
def test_a_burst_never_gets_frames_left_from_the_last_one(emulator):
    emu = emulator()
    camera, context = make_camera()
    with camera:
        first = camera.stream(20.0)
        next(first)
        time.sleep(0.4)                     # ~8 more frames land in the stream's buffers
        first.close()
        frames = camera.grab_burst(3, 20.0)
    served = emu.served()
    assert [served[f.camera_time_us]["burst"] for f in frames] == [1, 1, 1]
    assert [served[f.camera_time_us]["frame"] for f in frames] == [0, 1, 2]
    assert "skipped" not in context.counters          # the gap between bursts is not a loss


@pytest.mark.camera
def test_frames_are_the_simulators_renders(emulator):

    scene = make_scenario("table4-x", captures=2, frames_per_capture=1, seed=3)
    emu = emulator("--scenario", "table4-x", "--captures", "2", "--frames-per-capture", "1",
                   "--seed", "3", "--width", str(scene.width), "--height", str(scene.height))
    camera, _ = make_camera()
    with camera:
        bursts = [camera.grab_burst(1, 10.0)[0] for _ in range(2)]
    served = emu.served()
    for capture, frame in enumerate(bursts):
        assert served[frame.camera_time_us]["capture"] == capture
        np.testing.assert_array_equal(frame.image, scene.render(capture, 0))


@pytest.mark.camera
def test_mono12_from_a_16_bit_render_keeps_its_low_bits(emulator):

    scene = make_scenario("table4-y", captures=1, frames_per_capture=1, seed=4)
    emulator("--scenario", "table4-y", "--frames-per-capture", "1", "--seed", "4",
             "--bit-depth", "16", "--width", str(scene.width), "--height", str(scene.height))
    camera, _ = make_camera(pixel_format="Mono12")
    with camera:
        frame = camera.grab_burst(1, 10.0)[0]
    expected = scene.render(0, 0, bit_depth=16) >> 4
    np.testing.assert_array_equal(frame.image, expected)
    assert len(np.unique(frame.image & 0xF)) == 16          # not an 8-bit render shifted up


@pytest.mark.camera
def test_region_off_the_sensor_is_a_config_error(emulator):
    emulator()
    camera, _ = make_camera(roi=(0, 0, WIDTH + 64, HEIGHT))
    with pytest.raises(GigEConfigError, match="runs off"):
        camera.open()


@pytest.mark.camera
def test_packet_loss_flags_frames_and_never_passes_a_partial_one(emulator):
    emu = emulator("--lost-ratio", "0.01")
    camera, context = make_camera(frame_timeout_ms=500, buffers=4)
    with camera:
        frames = camera.grab_burst(16, 20.0)
    served = emu.served()
    stamps = [f.camera_time_us for f in frames if f.camera_time_us >= 0]
    assert np.all(np.diff(stamps) > 0) and set(stamps) <= set(served)   # never a stale stamp
    bad = [f for f in frames if f.status == FrameStatus.UNREADABLE]
    good = [f for f in frames if f.status == FrameStatus.OK]
    assert bad and good and len(bad) + len(good) == 16
    assert all(f.image is None for f in bad)
    assert context.counters.get("incomplete", 0) == len(bad)
    for frame in good:                                   # the frames passed are whole
        np.testing.assert_array_equal(frame.image,
                                      expected_image(served[frame.camera_time_us], "Mono8"))


@pytest.mark.camera
def test_reconnects_after_the_camera_drops_off(emulator):
    emu = emulator()
    camera, context = make_camera(frame_timeout_ms=300, reconnect_timeout_s=30)
    with camera:
        assert all(f.status == FrameStatus.OK for f in camera.grab_burst(2, 20.0))
        emu.stop()
        restart = threading.Timer(2.0, emu.start)
        restart.start()
        try:
            frames = camera.grab_burst(4, 20.0)
        finally:
            restart.join()
        after = camera.grab_burst(3, 20.0)
    assert frames[0].status == FrameStatus.UNREADABLE and frames[0].image is None
    # the reconnect may complete inside this burst or, on a loaded machine, just after it: a
    # frame lost meanwhile is flagged without pixels, never the previous image
    assert all(f.image is None for f in frames if f.status != FrameStatus.OK)
    assert all(f.status == FrameStatus.OK for f in after)
    assert context.counters["disconnect"] == 1 and context.counters["reconnect"] == 1
    assert camera.reconnects == 1


def test_no_camera_is_a_sensor_fault():
    camera, _ = make_camera(device="127.0.0.2", connect_attempts=1)
    with pytest.raises(SensorFault) as err:
        camera.open()
    assert err.value.kind == "connect"


@pytest.mark.camera
def test_a_second_emulator_on_the_same_address_refuses_to_start(emulator):
    emulator()
    second = subprocess.run([sys.executable, "-m", "plugins.emulators.gige_camera", "--width",
                             "64", "--height", "64"], cwd=REPO, capture_output=True, text=True,
                            check=False, timeout=60)
    assert second.returncode != 0 and "127.0.0.1:3956 is in use" in second.stderr


@pytest.mark.camera
@pytest.mark.realtime
def test_engine_continuous_mode_cuts_one_stream_into_captures(emulator, tmp_path):

    emu = emulator()
    camera, _ = make_camera()
    store = CampaignStore.create(tmp_path / "continuous.zarr")
    report = Acquisition(camera, {}, store, burst_frames=6, burst_fps=20.0, every_s=0.0,
                         captures=3, back_to_back=True, queue_frames=4,
                         frame_shape=(HEIGHT, WIDTH)).run()
    assert report.continuous and report.frames_dropped == 0 and report.frames_stored == 18
    served = emu.served()
    index = store.frame_index("camera")
    records = [served[int(c)] for c in index.camera_time_us]
    assert {r["burst"] for r in records} == {0}           # one AcquisitionStart for 3 captures
    ids = [r["frame_id"] for r in records]
    assert np.all(np.diff(ids) == 1), ids                 # nothing lost where the stream is cut
    assert list(index.capture) == [0] * 6 + [1] * 6 + [2] * 6
    assert set(index.status) == {FrameStatus.OK}
    error_us = index.time_us - np.array([r["host_time_ns"] // 1000 for r in records])
    assert np.max(np.abs(error_us)) < 20_000              # camera clock mapped to the host's


# --- the camera section against what the camera delivers -----------------------------------

def gige_campaign(tmp_path, *camera_keys: str, width: int = WIDTH, height: int = HEIGHT,
                  device: str = "127.0.0.1") -> Path:
    """A campaign file whose camera is the gige plugin at ``device`` (extra keys as lines)."""
    keys = "".join(f"  {line}\n" for line in camera_keys)
    path = tmp_path / "gige.yaml"
    path.write_text(f"name: gige\ncamera:\n  plugin: gige\n  device: {device}\n"
                    f"  packet_size: 8192\n  width: {width}\n  height: {height}\n{keys}"
                    "  intrinsics: {fx: 1000, fy: 1000, cx: 320, cy: 256}\n"
                    "targets:\n"
                    "  moving:     {cols: 5, rows: 4, square_mm: 31.75, roi: [0, 0, 300, 300]}\n"
                    "  stationary: {cols: 5, rows: 4, square_mm: 31.75, roi: [320, 0, 640, 300]}\n")
    return path


def one_line_error(out) -> str:
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    return lines[0]


def test_an_unreachable_camera_at_validate_is_a_note_and_exit_0(tmp_path):
    from tests.conftest import run_cli

    cfg = gige_campaign(tmp_path, device="127.0.0.2")
    out = run_cli("validate", str(cfg), timeout=120)
    assert out.returncode == 0, out.stderr
    assert f"{cfg}: ok" in out.stdout
    note = out.stderr.strip()                  # the reason in brackets is Aravis' own words
    assert "\n" not in note and note.startswith("note: could not check what the gige camera "
                                                "delivers: the camera at 127.0.0.2 did not answer (")


def test_a_bayer_format_against_a_mono_section_needs_no_camera(tmp_path):
    """The colour half of the check comes from pixel_format alone: an unreachable camera still
    gets it."""
    from pipeline.acquisition import check_camera
    from pipeline.config import ConfigError, load_campaign

    cfg = gige_campaign(tmp_path, "pixel_format: BayerRG8", device="127.0.0.2")
    with pytest.raises(ConfigError) as err:
        check_camera(load_campaign(cfg), cfg)
    assert str(err.value) == (f"{cfg}:3: camera.color: 'mono' but the gige camera delivers "
                              "BayerRG8 (an RGGB mosaic) frames (pixel_format 'BayerRG8'): set "
                              "camera.color: bayer_rg")
    matching = gige_campaign(tmp_path, "pixel_format: BayerRG8", "color: bayer_rg",
                             device="127.0.0.2")
    assert "did not answer" in check_camera(load_campaign(matching), matching)


@pytest.mark.camera
def test_validate_checks_the_section_against_the_camera(emulator, tmp_path):
    """A colour camera (BayerRG8/12) against a mono section, a size off its sensor, an roi of
    another size: one line each, exit 2; the matching section is ok, with no note."""
    from tests.conftest import run_cli

    emulator("--color", "bayer_rg")
    line = one_line_error(run_cli("validate", str(gige_campaign(tmp_path))))
    assert line.endswith("camera.pixel_format: 'Mono8' is not offered by the camera at "
                         "127.0.0.1 (it offers BayerRG8, BayerRG12): a colour camera; set "
                         "pixel_format: BayerRG8 and camera.color: bayer_rg")
    line = one_line_error(run_cli("validate", str(gige_campaign(tmp_path,
                                                                "pixel_format: BayerRG8"))))
    assert "camera.color: 'mono' but the gige camera delivers BayerRG8 (an RGGB mosaic)" in line
    line = one_line_error(run_cli("validate", str(gige_campaign(
        tmp_path, "pixel_format: BayerRG8", "color: bayer_rg", width=2 * WIDTH))))
    assert line.endswith(f"camera.width: {2 * WIDTH}x{HEIGHT} is larger than the "
                         f"{WIDTH}x{HEIGHT} sensor of the camera at 127.0.0.1: set camera.width "
                         "and camera.height within it")
    line = one_line_error(run_cli("validate", str(gige_campaign(
        tmp_path, "pixel_format: BayerRG8", "color: bayer_rg", "roi: [0, 0, 320, 256]"))))
    assert (f"camera.width, camera.height: {WIDTH}x{HEIGHT} but the gige camera delivers "
            "320x256 frames") in line
    ok = gige_campaign(tmp_path, "pixel_format: BayerRG8", "color: bayer_rg")
    out = run_cli("validate", str(ok))
    assert out.returncode == 0 and out.stderr == "", out.stderr


@pytest.mark.camera
def test_acquire_refuses_a_mono_section_on_a_colour_camera_before_any_capture(emulator,
                                                                               tmp_path):
    from tests.conftest import run_cli

    emu = emulator("--color", "bayer_rg")
    cfg = gige_campaign(tmp_path, "pixel_format: BayerRG8")
    out = run_cli("acquire", str(cfg), "--captures", "1", "--store", str(tmp_path / "s.zarr"),
                  timeout=120)
    assert "camera.color: 'mono'" in one_line_error(out)
    assert not (tmp_path / "s.zarr").exists() and emu.served() == {}


@pytest.mark.camera
def test_the_probe_reads_a_camera_held_by_an_acquisition_without_taking_it(emulator, tmp_path):
    """validate while acquisition streams: the probe reads registers only and leaves control
    with the acquisition, whose next burst is whole."""
    from pipeline.acquisition import check_camera
    from pipeline.config import load_campaign

    emulator()
    camera, _ = make_camera(color="mono")
    cfg = gige_campaign(tmp_path)
    with camera:
        camera.grab_burst(1, 20.0)
        assert check_camera(load_campaign(cfg), cfg) is None
        assert camera.link_alive()
        assert all(f.status == FrameStatus.OK for f in camera.grab_burst(3, 20.0))
