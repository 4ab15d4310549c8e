"""Closed-form methods (stationary, target, tilt) on projected known truth: frames, signs, bad input."""

from dataclasses import replace

import numpy as np
import pytest

from pipeline.core import (
    DEFAULT_MOUNTING,
    Quality,
    UserError,
    rot_x,
    rotation_matrix,
    tilt_from_R_wc,
    up_camera_from_tilt,
)
from pipeline.estimation import (
    level_basis,
    method_names,
    solve,
    tilt_increment_rvec,
    tilt_outliers,
    usable_corners,
)
from pipeline.estimation.graph import capture_data, lab_truth, table4_truth


def rmse(res, truth, skip_ref=True):
    e = res.displacement_mm["moving"] - truth.displacement_mm
    return np.sqrt(np.nanmean(e[1:] ** 2 if skip_ref else e ** 2, axis=0))


@pytest.fixture(scope="module")
def table4_x():
    truth = table4_truth(0)
    return truth, capture_data(truth, corner_sigma_px=0.03, tilt_sigma_deg=0.002, seed=3)


def test_methods_listed():
    assert method_names() == ("stationary", "target", "tilt", "graph")
    with pytest.raises(UserError, match="known: stationary, target, tilt, graph"):
        solve("nope", capture_data(table4_truth(0), corner_sigma_px=0, tilt_sigma_deg=0))


@pytest.mark.parametrize("method, atol_mm", [("target", 1e-5), ("tilt", 0.2)])
def test_exact_on_noise_free_data(method, atol_mm):
    """Eq. 18 is exact; Eqs. 19-21 add rotation vectors (first order only: ~0.1 mm here)."""
    truth = table4_truth(2)
    res = solve(method, capture_data(truth, corner_sigma_px=0.0, tilt_sigma_deg=0.0))
    np.testing.assert_allclose(res.displacement_mm["moving"], truth.displacement_mm, atol=atol_mm)
    assert (res.quality == Quality.OK).all()


def test_stationary_is_exact_when_the_camera_is_fixed():
    d = np.zeros((4, 3))
    d[:, 1] = [0.0, 3.175, -6.35, 12.7]
    truth = lab_truth(d, np.zeros(4))
    res = solve("stationary", capture_data(truth, corner_sigma_px=0.0, tilt_sigma_deg=0.0))
    np.testing.assert_allclose(res.displacement_mm["moving"], d, atol=1e-5)


def test_stationary_sees_the_camera_drop_and_target_removes_it(table4_x):
    truth, data = table4_x
    stat = rmse(solve("stationary", data), truth)
    # θ = -4 mrad at 9.75 m: the board appears to move ~39 mm in y; Eq. 18 removes it
    assert 30 < stat[1] < 50
    targ = rmse(solve("target", data), truth)
    assert targ[0] < 1.0 and targ[1] < 1.0 and targ[2] < 10.0


def test_tilt_beats_target_and_keeps_signs(table4_x):
    truth, data = table4_x
    res = solve("tilt", data)
    err = rmse(res, truth)
    assert err[0] < 0.5 and err[1] < 0.5 and err[2] < 5.0
    # +x motion of the board along its own x axis reads as +dx (right), not -dx
    assert res.displacement_mm["moving"][-1, 0] == pytest.approx(50.8, abs=1.5)
    # camera dropped: centre moves down (+y) by 2/3·θ·L ≈ 0.54 mm, rotation -4 mrad about x
    assert res.camera_r_deg[-1, 0] == pytest.approx(np.degrees(-0.004), abs=0.05)


def test_tilt_increment_is_the_camera_rotation_without_yaw():
    R_cs = DEFAULT_MOUNTING
    R_wc0 = rot_x(np.radians(-1.0))
    R_wc1 = R_wc0 @ rot_x(-0.004)            # cantilever: rotation about camera x
    up0 = up_camera_from_tilt(*tilt_from_R_wc(R_wc0, R_cs), R_cs)
    up1 = up_camera_from_tilt(*tilt_from_R_wc(R_wc1, R_cs), R_cs)
    dr = tilt_increment_rvec(up0, up1)
    # Δr is the rotation vector of R_c1_c0 (maps reference-camera coords to the new camera)
    R_c1_c0 = R_wc1.T @ R_wc0
    np.testing.assert_allclose(rotation_matrix(dr), R_c1_c0, atol=1e-9)
    np.testing.assert_allclose(dr, [0.004, 0.0, 0.0], atol=1e-9)


def test_level_basis_is_right_handed_with_y_down():
    R_cm = rot_x(np.radians(10.0))
    down_cam = np.array([0.0, 1.0, 0.2])
    B = level_basis(R_cm, down_cam)
    np.testing.assert_allclose(B @ B.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.cross(B[0], B[1]), B[2], atol=1e-12)
    np.testing.assert_allclose(R_cm @ B[1], down_cam / np.linalg.norm(down_cam), atol=1e-12)
    assert abs(B[0] @ B[1]) < 1e-12 and B[0][0] > 0


def test_level_frame_reads_settlement_as_positive_dy():
    d_world = np.array([[0, 0, 0], [0, 5.0, 0]], dtype=float)  # 5 mm straight down (world y)
    truth = lab_truth(np.zeros((2, 3)), np.zeros(2))
    R_wm = truth.R_wc[0] @ truth.poses["moving"][0][0]
    truth = lab_truth(d_world @ R_wm, np.zeros(2))   # same motion in the board's own frame
    res = solve("tilt", capture_data(truth, corner_sigma_px=0.0, tilt_sigma_deg=0.0))
    np.testing.assert_allclose(res.level_displacement_mm["moving"][1], [0.0, 5.0, 0.0], atol=1e-4)


def test_bad_captures_get_nan_and_a_reason(table4_x):
    _, data = table4_x
    corners = {n: c.copy() for n, c in data.corners_px.items()}
    corners["moving"][2] = np.nan                       # target lost
    corners["stationary"][3, 3:] = np.nan               # 3 corners left
    corners["moving"][4, 5:] = np.nan                   # first row only: collinear
    tilt = data.tilt_deg.copy()
    tilt[5] = np.nan
    bad = replace(data, corners_px=corners, tilt_deg=tilt)
    for method in ("stationary", "target", "tilt"):
        res = solve(method, bad)
        d = res.displacement_mm["moving"]
        assert np.isnan(d[2]).all() and res.quality[2] == Quality.MISSING_TARGET
        assert np.isfinite(d[1]).all() and np.isfinite(d[6]).all()
        assert np.isnan(d[4]).all() and res.quality[4] == Quality.FEW_CORNERS
        if method != "stationary":
            assert np.isnan(d[3]).all() and res.quality[3] == Quality.FEW_CORNERS
    res = solve("tilt", bad)
    assert np.isnan(res.displacement_mm["moving"][5]).all() and res.quality[5] == Quality.NO_TILT


def test_usable_corners_reasons():
    pts = np.zeros((20, 3))
    pts[:, 0] = np.arange(20) % 5
    pts[:, 1] = np.arange(20) // 5
    img = np.ones((20, 2))
    assert usable_corners(img, pts, 6)[1] == ""
    img[5:] = np.nan
    assert "5 corners" in usable_corners(img, pts, 6)[1]
    assert "collinear" in usable_corners(img, pts, 4)[1]


def test_reference_without_target_gives_all_nan_without_exception(table4_x):
    _, data = table4_x
    corners = {n: c.copy() for n, c in data.corners_px.items()}
    corners["stationary"][0] = np.nan
    res = solve("target", replace(data, corners_px=corners))
    assert np.isnan(res.displacement_mm["moving"]).all()
    assert any("reference" in n for n in res.notes)


def test_tilt_spike_gate_flags_only_the_spike():

    tilt = np.zeros((8, 2))
    tilt[1:] = [0.2, -0.23]                  # the weight step is not a spike
    tilt[6] += 2.0
    tilt[3] = np.nan
    assert np.flatnonzero(tilt_outliers(tilt)).tolist() == [6]
