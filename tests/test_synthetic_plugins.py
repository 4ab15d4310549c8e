"""The synthetic plugins: discovery, config, one coherent camera + tilt + LVDT world, host time."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from plugins.base import CameraPlugin, SensorContext, SeriesPlugin
from plugins.synthetic_camera import SyntheticCamera, reset, stage, world
from plugins.synthetic_lvdt import SyntheticLvdt
from plugins.synthetic_tilt import SyntheticTilt


class FakeClock:
    """A host clock the test advances by hand (µs)."""

    def __init__(self, start_us: int = 1_000_000_000_000):
        self.now = start_us

    def __call__(self) -> int:
        return self.now


@pytest.fixture(autouse=True)
def fresh_stage():
    reset()
    yield
    reset()


def make(cls, clock, **keys):
    return cls(cls.Config(**keys), SensorContext(section=cls.kind, clock_us=clock))


def test_entry_points_resolve(fresh_plugins):
    from plugins.registry import get_plugin

    assert get_plugin("synthetic") is SyntheticCamera
    assert get_plugin("synthetic-tilt") is SyntheticTilt
    assert get_plugin("synthetic-lvdt") is SyntheticLvdt
    assert issubclass(SyntheticCamera, CameraPlugin) and SyntheticCamera.kind == "camera"
    assert issubclass(SyntheticTilt, SeriesPlugin) and SyntheticTilt.kind == "series"
    assert SyntheticTilt.variables["temperature_c"][0] == "degC"
    assert SyntheticLvdt.variables["displacement_mm"][0] == "mm"


def test_configs_forbid_unknown_keys():
    with pytest.raises(ValidationError):
        SyntheticCamera.Config(scenario="table2-x", colour="red")
    with pytest.raises(ValidationError):
        SyntheticTilt.Config(rate="fast")
    with pytest.raises(ValidationError):
        SyntheticTilt.Config(rate_hz=0)
    with pytest.raises(ValidationError):
        SyntheticCamera.Config(bit_depth=12)
    assert SyntheticLvdt.Config().rate_hz == 10.0


def test_unknown_scenario_is_a_sensor_fault():
    from plugins.base import SensorFault

    cam = make(SyntheticCamera, FakeClock(), scenario="nowhere")
    with pytest.raises(SensorFault, match="unknown scenario"):
        cam.open()


def test_camera_tilt_and_lvdt_follow_the_same_captures():
    clock = FakeClock()
    keys = {"scenario": "table4-y", "seed": 3, "noise": "clean"}
    cam = make(SyntheticCamera, clock, pace=False, **keys)
    tilt = make(SyntheticTilt, clock, rate_hz=20.0, **keys)
    lvdt = make(SyntheticLvdt, clock, **keys)
    with cam, tilt, lvdt:
        scn = world("table4-y", 3, "clean")
        burst0 = cam.grab_burst(2, fps=10.0)
        assert [f.time_us for f in burst0] == [clock.now, clock.now]
        assert burst0[0].image.dtype == np.uint8 and burst0[0].image.shape == (2048, 2592)
        assert np.array_equal(burst0[1].image, scn.render(0, 1))
        clock.now += 1_000_000
        s0, l0 = tilt.read(timeout_s=0.0), lvdt.read(timeout_s=0.0)
        assert len(s0) == 21 and len(l0) == 11                        # 1 s at 20 Hz / 10 Hz
        assert np.all(np.diff(s0.time_us) == 50_000)
        assert np.allclose(s0.values["tilt_y_deg"], scn.true_tilt_deg(0)[1])
        assert np.allclose(l0.values["displacement_mm"], 0.0)

        cam.grab_burst(1, fps=10.0)                                   # capture 1: weight hung
        clock.now += 500_000
        s1, l1 = tilt.read(timeout_s=0.0), lvdt.read(timeout_s=0.0)
        assert len(s1) == 10 and s1.time_us[0] == s0.time_us[-1] + 50_000
        assert np.allclose(s1.values["tilt_y_deg"], scn.true_tilt_deg(1)[1])
        assert s1.values["tilt_y_deg"][0] < s0.values["tilt_y_deg"][0]   # pitched down
        assert np.allclose(l1.values["displacement_mm"], scn.t_wc_mm[1, 1] - scn.t_wc_mm[0, 1])
        assert 0.45 < l1.values["displacement_mm"][0] < 0.55


def test_noisy_tilt_scatters_around_truth():
    clock = FakeClock()
    tilt = make(SyntheticTilt, clock, scenario="table2-x", noise="default", rate_hz=100.0)
    with tilt:
        scn = world("table2-x", 0, "default")
        clock.now += 20_000_000
        s = tilt.read(timeout_s=0.0)
    prof = scn.noise
    x = s.values["tilt_x_deg"] - scn.true_tilt_deg(0)[0]
    assert len(s) == 2001
    assert x.std() == pytest.approx(prof.tilt_noise_deg, rel=0.1)
    drift = prof.tilt_drift_deg_per_c[0] * (scn.temperature_c[0] - 20.0)
    assert x.mean() == pytest.approx(prof.tilt_offset_deg[0] + drift, abs=3e-4)


def test_camera_cycles_captures_and_paces_frames():
    import time

    cam = make(SyntheticCamera, lambda: time.time_ns() // 1000, scenario="table2-x", noise="clean")
    with cam:
        scn = world("table2-x", 0, "clean")
        stage("table2-x", 0).bursts = scn.n_captures - 1    # last capture next
        last = cam.grab_burst(2, fps=20.0)
        first = cam.grab_burst(1, fps=20.0)
    assert last[1].time_us - last[0].time_us >= 45_000               # 1/fps apart
    assert np.array_equal(first[0].image, scn.render(0, 0))
    cam_dt = last[1].camera_time_us - last[0].camera_time_us
    assert cam_dt == last[1].time_us - last[0].time_us and last[0].camera_time_us >= 0


def test_tilt_follows_the_camera_whatever_their_noise_profiles():
    clock = FakeClock()
    cam = make(SyntheticCamera, clock, scenario="table4-z", noise="clean", pace=False)
    tilt = make(SyntheticTilt, clock, scenario="table4-z", noise="default", rate_hz=50.0)
    with cam, tilt:
        cam.grab_burst(1, fps=10.0)
        cam.grab_burst(1, fps=10.0)                                   # capture 1 in view
        clock.now += 2_000_000
        y = tilt.read(timeout_s=0.0).values["tilt_y_deg"]
        scn = world("table4-z", 0, "default")
    prof = scn.noise
    drift = prof.tilt_drift_deg_per_c[1] * (scn.temperature_c[1] - 20.0)
    expected = scn.true_tilt_deg(1)[1] + prof.tilt_offset_deg[1] + drift
    assert y.mean() == pytest.approx(expected, abs=0.002)
    assert abs(y.mean() - scn.true_tilt_deg(0)[1]) > 0.15          # not the rest pose


# --- the camera section against what the camera delivers -----------------------------------

SECTION = """\
name: rehearsal
camera:
  plugin: synthetic
  scenario: table4-y
  width: {width}
  height: {height}
  color: {color}
  intrinsics: {{fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}}
targets:
  moving:     {{cols: 5, rows: 4, square_mm: 31.75, roi: [660, 846, 1096, 1234]}}
  stationary: {{cols: 5, rows: 4, square_mm: 31.75, roi: [1549, 782, 1928, 1170]}}
"""


def campaign_file(tmp_path, width=2592, height=2048, color="mono"):
    from pipeline.config import load_campaign

    path = tmp_path / "campaign.yaml"
    path.write_text(SECTION.format(width=width, height=height, color=color))
    return path, load_campaign(path)


def test_synthetic_camera_delivers_the_scenarios_size_in_the_campaigns_colour(tmp_path):
    _, campaign = campaign_file(tmp_path, color="bayer_rg")
    cam = SyntheticCamera(SyntheticCamera.Config(scenario="table2-x", bit_depth=16),
                          SensorContext(section="camera", campaign=campaign))
    delivered = cam.delivered_format()
    scn = world("table2-x", 0, "default")
    assert (delivered.width_px, delivered.height_px) == (scn.width, scn.height) == (2592, 2048)
    assert delivered.color == "bayer_rg" and delivered.pixel_format == "BayerRG16"
    assert "table2-x" in delivered.source and delivered.unchecked is None
    mono = make(SyntheticCamera, FakeClock(), scenario="table2-x").delivered_format()
    assert mono.color == "mono" and mono.pixel_format == "Mono8"


def test_format_mismatches_name_the_fields_and_both_values():
    from pipeline.acquisition import format_mismatches
    from plugins.base import DeliveredFormat

    delivered = DeliveredFormat(2592, 2048, "mono", "Mono8", "scenario 'table4-y'")
    assert format_mismatches(2592, 2048, "mono", delivered, "synthetic") == []
    assert format_mismatches(640, 480, "bayer_rg", DeliveredFormat(), "mine") == []   # untold
    [(field, message)] = format_mismatches(640, 480, "mono", delivered, "synthetic")
    assert field == "camera.width, camera.height"
    assert message == ("640x480 but the synthetic camera delivers 2592x2048 frames (scenario "
                       "'table4-y'): set camera.width: 2592 and camera.height: 2048")
    [(field, message)] = format_mismatches(2592, 1024, "mono", delivered, "synthetic")
    assert field == "camera.height" and message.endswith("set camera.height: 2048")
    bayer = DeliveredFormat(2592, 2048, "bayer_rg", "BayerRG8", "pixel_format 'BayerRG8'")
    [(field, message)] = format_mismatches(2592, 2048, "mono", bayer, "gige")
    assert field == "camera.color"
    assert message == ("'mono' but the gige camera delivers BayerRG8 (an RGGB mosaic) frames "
                       "(pixel_format 'BayerRG8'): set camera.color: bayer_rg")
    both = format_mismatches(640, 480, "mono", bayer, "gige")
    assert [f for f, _ in both] == ["camera.width, camera.height", "camera.color"]


def test_check_camera_is_one_line_naming_the_file_line_and_values(tmp_path):
    from pipeline.acquisition import check_camera
    from pipeline.config import ConfigError, load_campaign

    path, matching = campaign_file(tmp_path)
    assert check_camera(matching, path) is None
    path, small = campaign_file(tmp_path, width=640, height=480)
    with pytest.raises(ConfigError) as err:
        check_camera(small, path)
    assert str(err.value) == (f"{path}:5: camera.width, camera.height: 640x480 but the synthetic "
                              "camera delivers 2592x2048 frames (scenario 'table4-y'): set "
                              "camera.width: 2592 and camera.height: 2048")
    with pytest.raises(ConfigError, match=r"^campaign 'rehearsal': camera.width"):
        check_camera(small)                                    # no file: the campaign's name
    path.write_text(path.read_text().replace("table4-y", "nowhere"))
    with pytest.raises(ConfigError, match=r":4: camera.scenario: unknown scenario 'nowhere'"):
        check_camera(load_campaign(path), path)


def test_the_default_camera_plugin_tells_nothing():
    class Mine(CameraPlugin):
        name = "mine"

    delivered = Mine(Mine.Config(), SensorContext(section="camera")).delivered_format()
    assert (delivered.width_px, delivered.height_px, delivered.color) == (None, None, None)
