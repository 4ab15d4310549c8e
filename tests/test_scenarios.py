"""Scenario presets: truth in the contract's frames, cantilever, tilt signs, sensors, archive."""

from __future__ import annotations

import csv
import re

import cv2
import numpy as np
import pytest
import yaml

from pipeline.config import parse_campaign
from pipeline.core import displacement_eq18, rotation_vector, tilt_from_R_wc
from pipeline.simulation import (
    CANTILEVER_MM,
    SCENARIOS,
    TABLE_DISPLACEMENTS_MM,
    make_scenario,
    tilt_deg_many,
    write_archive,
)

ISO_Z = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{6}Z$")


def pitch_since_rest(scn, capture: int) -> np.ndarray:
    """Rotation vector (rad) of the camera at ``capture`` relative to capture 0, in camera axes."""
    return rotation_vector(scn.R_wc[0].T @ scn.R_wc[capture])


def test_preset_names_and_unknown_name():
    assert set(SCENARIOS) == {f"table{t}-{a}" for t in (2, 4) for a in "xyz"} | {"longterm-6d"}
    with pytest.raises(ValueError, match="table4-x"):
        make_scenario("table9-x")
    with pytest.raises(ValueError, match="noise profile"):
        make_scenario("table2-x", noise="loud")


@pytest.mark.parametrize("axis", "xyz")
def test_table2_truth_and_fixed_camera(axis):
    scn = make_scenario(f"table2-{axis}")
    assert scn.n_captures == 8 and scn.frames_per_capture == 10
    k = "xyz".index(axis)
    assert np.allclose(scn.truth_displacement_mm[:, k], (0.0,) + TABLE_DISPLACEMENTS_MM)
    assert np.allclose(np.delete(scn.truth_displacement_mm, k, axis=1), 0.0)
    assert np.allclose(scn.R_wc, scn.R_wc[0]) and np.allclose(scn.t_wc_mm, scn.t_wc_mm[0])


@pytest.mark.parametrize("name", ["table2-y", "table4-x", "table4-z"])
def test_truth_is_eq18_of_the_true_poses(name):
    """truth.csv is the moving origin's motion in the moving board frame at capture 0 (Eq. 18)."""
    scn = make_scenario(name)
    R_m1, t_m1 = scn.board_pose(0, "moving")
    R_s1, t_s1 = scn.board_pose(0, "stationary")
    for c in range(scn.n_captures):
        d = displacement_eq18(R_m1, t_m1, R_s1, t_s1, *scn.board_pose(c, "moving"),
                              *scn.board_pose(c, "stationary"))
        assert np.allclose(d, scn.truth_displacement_mm[c], atol=1e-9)


def test_table4_cantilever_pitch_and_drop():
    scn = make_scenario("table4-y", seed=2)
    assert np.allclose(pitch_since_rest(scn, 0), 0.0)
    for c in range(1, scn.n_captures):
        rvec = pitch_since_rest(scn, c)
        theta = rvec[0]
        assert -0.0045 < theta < -0.0035                       # Table 3: theta ~ -0.004 rad
        assert np.abs(rvec[1:]).max() < 1e-9                   # only about the camera x axis
        drop_mm = scn.t_wc_mm[c, 1] - scn.t_wc_mm[0, 1]        # world y is down
        assert drop_mm == pytest.approx(-2.0 / 3.0 * theta * CANTILEVER_MM, rel=1e-9)
        assert 0.47 < drop_mm < 0.53                           # Table 3: |delta_C| 0.491..0.509
    thetas = [pitch_since_rest(scn, c)[0] for c in range(1, scn.n_captures)]
    assert np.std(thetas) > 0                                  # small per-capture variation


def test_camera_pitch_down_lowers_tilt_y_per_contract():
    """Pitching down (theta < 0) points the sensor's y axis (camera forward) below horizontal."""
    scn = make_scenario("table4-x", noise="clean")
    tx0, ty0 = scn.true_tilt_deg(0)
    tx1, ty1 = scn.true_tilt_deg(1)
    theta_deg = np.degrees(pitch_since_rest(scn, 1)[0])
    assert ty1 - ty0 == pytest.approx(theta_deg, rel=0.01)
    assert ty1 < ty0
    assert abs(tx1 - tx0) < 1e-3
    assert np.allclose(tilt_deg_many(scn.R_wc, scn.R_cs),
                       [tilt_from_R_wc(R, scn.R_cs) for R in scn.R_wc], atol=1e-12)


def test_clean_tilt_and_lvdt_series_are_the_truth():
    scn = make_scenario("table4-z", noise="clean", captures=3, frames_per_capture=4)
    tilt, lvdt = scn.tilt_series(), scn.lvdt_series()
    for c in range(scn.n_captures):
        t = tilt["time_us"]
        in_burst = (t >= scn.frame_time_us[c, 0]) & (t <= scn.frame_time_us[c, -1])
        assert in_burst.sum() >= 6                            # 20 Hz around each burst
        assert np.allclose(tilt["tilt_x_deg"][in_burst], scn.true_tilt_deg(c)[0], atol=1e-9)
        assert np.allclose(tilt["tilt_y_deg"][in_burst], scn.true_tilt_deg(c)[1], atol=1e-9)
        near = np.abs(lvdt["time_us"] - scn.capture_time_us[c]) < 300_000
        assert np.allclose(lvdt["displacement_mm"][near], scn.t_wc_mm[c, 1] - scn.t_wc_mm[0, 1])
    assert np.all(np.diff(tilt["time_us"]) > 0) and np.all(np.diff(lvdt["time_us"]) > 0)


def test_default_tilt_has_noise_offset_and_drift():
    scn = make_scenario("table2-x", noise="default", seed=4)
    prof = scn.noise
    tilt = scn.tilt_series()
    truth = np.array(scn.true_tilt_deg(0))                    # table2: camera fixed
    temp = tilt["temperature_c"]
    expected_x = truth[0] + prof.tilt_offset_deg[0] + prof.tilt_drift_deg_per_c[0] * (temp - 20.0)
    resid = tilt["tilt_x_deg"] - expected_x
    assert abs(resid.mean()) < 3 * prof.tilt_noise_deg / np.sqrt(len(resid)) + 1e-4
    assert resid.std() == pytest.approx(prof.tilt_noise_deg, rel=0.1)
    assert abs(np.mean(tilt["tilt_y_deg"]) - truth[1] - prof.tilt_offset_deg[1]) < 0.005


def test_longterm_has_864_captures_every_10_minutes_without_rendering():
    scn = make_scenario("longterm-6d", frames_per_capture=2)
    assert scn.n_captures == 864
    assert np.all(np.abs(np.diff(scn.capture_time_us) - 600e6) < 5e3)
    days = (scn.capture_time_us[-1] - scn.capture_time_us[0]) / 86_400e6
    assert 5.9 < days < 6.0
    assert np.allclose(scn.truth_displacement_mm, 0.0)
    assert np.ptp(scn.temperature_c) > 2.0                   # daily cycle
    pitch = np.array([pitch_since_rest(scn, c)[0] for c in range(scn.n_captures)])
    assert np.ptp(pitch) > 5e-4                               # the camera drifts ...
    assert np.corrcoef(pitch, scn.temperature_c)[0, 1] < -0.5  # ... with temperature
    assert scn.campaign_dict()["schedule"] == {"every": "10min"}


def test_rois_hold_every_corner_and_are_disjoint():
    for name in ("table4-x", "table2-z"):
        scn = make_scenario(name)
        for target, (x0, y0, x1, y1) in scn.rois.items():
            assert 0 <= x0 < x1 <= scn.width and 0 <= y0 < y1 <= scn.height
            for c in range(scn.n_captures):
                uv = scn.true_corners_px(c, target)
                assert np.all((uv[:, 0] > x0 + 20) & (uv[:, 0] < x1 - 20))
                assert np.all((uv[:, 1] > y0 + 20) & (uv[:, 1] < y1 - 20))
        (a, b) = scn.rois.values()
        assert a[2] < b[0] or b[2] < a[0]


def test_paper_geometry():
    scn = make_scenario("table2-x")
    assert (scn.width, scn.height) == (2592, 2048)
    assert scn.intrinsics_true.fx == pytest.approx(10416.7, abs=0.1)
    _, t_m = scn.board_pose(0, "moving")
    _, t_s = scn.board_pose(0, "stationary")
    assert 9.6e3 < t_m[2] < 9.9e3 and 9.7e3 < t_s[2] < 1.0e4
    square_px = np.linalg.norm(np.diff(scn.true_corners_px(0, "moving")[:2], axis=0))
    assert square_px == pytest.approx(33.9, abs=1.0)          # paper: 33.932 px
    for target in scn.boards:
        R_cb, _ = scn.board_pose(0, target)
        facing_deg = np.degrees(np.arccos(R_cb[2, 2]))
        assert 1.0 < facing_deg < 10.0                        # roughly facing, not exactly


def test_config_intrinsics_differ_from_truth_except_clean():
    assert make_scenario("table2-x", noise="clean").intrinsics_config == make_scenario(
        "table2-x", noise="clean").intrinsics_true
    scn = make_scenario("table2-x", noise="paper")
    assert scn.intrinsics_config != scn.intrinsics_true
    assert abs(scn.intrinsics_config.fx / scn.intrinsics_true.fx - 1) < 0.01


def test_campaign_dict_passes_the_campaign_schema(tmp_path):

    scn = make_scenario("table4-y", frames_per_capture=3)
    oracle = parse_campaign(yaml.safe_dump(scn.campaign_dict(oracle=True)), "campaign.yaml",
                            validate_plugins=False)
    assert oracle.camera.intrinsics is not None
    text = yaml.safe_dump(scn.campaign_dict(), sort_keys=False)
    with pytest.raises(ValueError, match="camera.intrinsics: required unless calibration images"):
        parse_campaign(text, "campaign.yaml", base_dir=tmp_path, validate_plugins=False)
    (tmp_path / "calibration").mkdir()                 # blind: calibrated from the photographs
    campaign = parse_campaign(text, "campaign.yaml", base_dir=tmp_path, validate_plugins=False)
    assert campaign.camera.width == 2592 and campaign.camera.intrinsics is None
    raw = yaml.safe_load(text)
    assert raw["camera"]["plugin"] == "replay" and raw["reference_capture"] == 0
    assert raw["camera"]["burst"] == {"frames": 3, "fps": 10.0}
    assert raw["tilt"]["mounting"] == [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    assert raw["targets"]["moving"]["roi"] == list(scn.rois["moving"])


def detect_near(image: np.ndarray, box) -> np.ndarray:
    """SB corners (full-frame pixels) of the 5 x 4 board inside ``box``."""
    x0, y0, x1, y1 = box
    ok, found = cv2.findChessboardCornersSB(image[y0:y1, x0:x1], (5, 4),
                                            flags=cv2.CALIB_CB_ACCURACY)
    assert ok
    return found.reshape(-1, 2) + [x0, y0]


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_write_archive_files_and_headers(tmp_path):

    scn = make_scenario("table4-x", captures=2, frames_per_capture=1, seed=1)
    calls = []
    out = write_archive(scn, tmp_path / "arch", progress=lambda d, t: calls.append((d, t)),
                        calibration_views=1)
    assert calls[-1] == (2, 2)
    frames = _rows(out / "frames.csv")
    assert frames[0] == ["time", "capture", "file"] and len(frames) == 3
    assert [r[1] for r in frames[1:]] == ["0", "1"]
    for time_s, _, file in frames[1:]:
        assert ISO_Z.match(time_s)
        image = cv2.imread(str(out / file), cv2.IMREAD_UNCHANGED)
        assert image.dtype == np.uint8 and image.shape == (2048, 2592)
    assert np.array_equal(image, scn.render(1, 0))
    tilt = _rows(out / "tilt.csv")
    assert tilt[0] == ["time", "tilt_x_deg", "tilt_y_deg", "temperature_c"]
    assert all(ISO_Z.match(r[0]) for r in tilt[1:]) and len(tilt) > 40
    lvdt = _rows(out / "lvdt.csv")
    assert lvdt[0] == ["time", "displacement_mm"] and len(lvdt) > 20
    truth = _rows(out / "truth.csv")
    assert truth[0] == ["capture", "dx_mm", "dy_mm", "dz_mm"]
    assert np.allclose(np.array(truth[1:], dtype=float)[:, 1:], scn.truth_displacement_mm)
    frame_us = np.array([np.datetime64(r[0][:-1], "us").astype(np.int64) for r in frames[1:]])
    assert np.array_equal(frame_us, scn.frame_time_us.ravel())
    calib = cv2.imread(str(out / "calibration" / "view_000.png"), cv2.IMREAD_UNCHANGED)
    assert calib.shape == (2048, 2592)
    text = (out / "campaign.yaml").read_text()
    assert "intrinsics" not in yaml.safe_load(text)["camera"]
    parse_campaign(text, str(out / "campaign.yaml"), base_dir=out, validate_plugins=False)


def test_oracle_archive_yaml_carries_the_configured_intrinsics(tmp_path):
    scn = make_scenario("table2-x", captures=1, frames_per_capture=1, noise="paper")
    out = write_archive(scn, tmp_path / "a", oracle=True)
    campaign = yaml.safe_load((out / "campaign.yaml").read_text())
    assert campaign["camera"]["intrinsics"]["fx"] == pytest.approx(scn.intrinsics_config.fx)
    assert campaign["camera"]["intrinsics"]["fx"] != pytest.approx(scn.intrinsics_true.fx, abs=1e-3)


def test_calibration_views_are_close_varied_and_exact():
    scn = make_scenario("table2-y", noise="clean", captures=1, frames_per_capture=1)
    truth = scn.calibration_corners_px(0)
    assert np.ptp(truth[:, 0]) > 600                          # close: fills much of the frame
    normals = [scn.calibration_pose(k)[0][:, 2] for k in range(9)]
    assert min(np.degrees(np.arccos(n[2])) for n in normals) > 10.0   # tilted, not frontal
    image = scn.render_calibration(0)
    x0, y0 = (truth.min(axis=0) - 150).astype(int)
    x1, y1 = (truth.max(axis=0) + 150).astype(int)
    found = detect_near(image, (x0, y0, x1, y1))
    assert np.linalg.norm(found[:, None] - truth[None], axis=2).min(axis=0).max() < 0.05


def test_fewer_captures_keep_the_same_world():
    """--captures N changes only how many captures there are, not the camera or its motion."""
    full = make_scenario("table4-z", seed=9)
    part = make_scenario("table4-z", seed=9, captures=3)
    assert part.intrinsics_config == full.intrinsics_config
    assert np.array_equal(part.frame_time_us, full.frame_time_us[:3])
    assert np.allclose(part.R_wc, full.R_wc[:3])
    long_part = make_scenario("longterm-6d", seed=9, captures=20)
    long_full = make_scenario("longterm-6d", seed=9)
    assert np.allclose(long_part.R_wc, long_full.R_wc[:20])
    assert np.allclose(long_part.temperature_c, long_full.temperature_c[:20])


def test_longterm_light_follows_the_day_and_the_thermometer_the_temperature():
    scn = make_scenario("longterm-6d", frames_per_capture=1)
    amp = scn.noise.light_day_amplitude
    hours = ((scn.capture_time_us - scn.capture_time_us[0]) / 3.6e9) % 24
    noon = np.abs(hours - 5.0) < 1.0          # 13:00 UTC, five hours after the 08:00 start
    night = np.abs(hours - 17.0) < 1.0
    assert scn.light[noon].mean() - scn.light[night].mean() == pytest.approx(2 * amp, rel=0.2)
    tilt = scn.tilt_series()
    at = np.searchsorted(tilt["time_us"], scn.capture_time_us)
    assert np.abs(tilt["temperature_c"][at] - scn.temperature_c).max() < 0.3


def test_camera_motion_truth_in_the_reference_camera_frame():
    scn = make_scenario("table4-x", seed=3)
    t_mm, r_deg = scn.camera_motion_truth()
    assert np.allclose(t_mm[0], 0.0) and np.allclose(r_deg[0], 0.0)
    theta_deg = np.degrees(pitch_since_rest(scn, 2)[0])
    assert r_deg[2, 0] == pytest.approx(theta_deg) and abs(r_deg[2, 0]) > 0.2
    drop = scn.t_wc_mm[2, 1] - scn.t_wc_mm[0, 1]
    assert t_mm[2, 1] == pytest.approx(drop, rel=1e-4)        # camera y is nearly down
    assert abs(t_mm[2, 0]) < 0.01 and abs(t_mm[2, 2]) < 0.01   # a drop, not a shift
