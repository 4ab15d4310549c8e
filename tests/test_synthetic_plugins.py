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
