"""Shared conventions: board order, Rodrigues, projection against OpenCV, tilt signs, Eq. 18."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.core import _geometry as g

R_CS = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def test_board_points_canonical_order():
    pts = g.board_points_mm(5, 4, 31.75)
    assert pts.shape == (20, 3)
    np.testing.assert_allclose(pts[1], [31.75, 0, 0])      # index 1: next column (x)
    np.testing.assert_allclose(pts[5], [0, 31.75, 0])      # index cols: next row (y)
    assert np.all(pts[:, 2] == 0)


@pytest.mark.parametrize("rvec", [[0.1, -0.2, 0.3], [1e-9, 0, 0], [0, 3.0, 0.1], [2.5, -1.0, 0.5]])
def test_rodrigues_matches_opencv(rvec):
    R = g.rotation_matrix(rvec)
    R_cv, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float))
    np.testing.assert_allclose(R, R_cv, atol=1e-12)
    np.testing.assert_allclose(g.rotation_vector(R), np.asarray(rvec), atol=1e-9)


def test_projection_matches_opencv():
    intr = g.Intrinsics(10416.7, 10410.0, 1290.0, 1030.0, (-0.05, 0.01, 1e-4, -2e-4, 0.0))
    pts = g.board_points_mm(5, 4, 31.75)
    rvec, tvec = np.array([0.05, -0.1, 0.02]), np.array([-400.0, 30.0, 9750.0])
    ours = g.project_points(pts, g.rotation_matrix(rvec), tvec, intr)
    cv, _ = cv2.projectPoints(pts, rvec, tvec, intr.K, intr.dist_array)
    np.testing.assert_allclose(ours, cv.reshape(-1, 2), atol=1e-6)


def test_tilt_signs_follow_contract():
    assert g.tilt_from_R_wc(np.eye(3), R_CS) == pytest.approx((0.0, 0.0), abs=1e-12)
    # camera pitched nose-down: R_wc = rot_x(-a) turns the forward axis toward world +y (down)
    R_wc = g.rot_x(np.radians(-1.0))
    assert (R_wc @ [0, 0, 1])[1] > 0
    tx, ty = g.tilt_from_R_wc(R_wc, R_CS)
    assert ty == pytest.approx(-1.0, abs=1e-9) and tx == pytest.approx(0.0, abs=1e-9)
    # camera rolled so its right side goes up: rotation about forward axis z by -a
    tx, ty = g.tilt_from_R_wc(g.rot_z(np.radians(-0.5)), R_CS)
    assert tx == pytest.approx(0.5, abs=1e-9)
    # yaw about gravity is invisible to an inclinometer
    assert g.tilt_from_R_wc(g.rot_y(0.3), R_CS) == pytest.approx((0.0, 0.0), abs=1e-12)


def test_up_vector_round_trip():
    R_wc = g.rot_x(0.01) @ g.rot_z(-0.02)
    tx, ty = g.tilt_from_R_wc(R_wc, R_CS)
    np.testing.assert_allclose(g.up_camera_from_tilt(tx, ty, R_CS), R_wc.T @ g.UP_WORLD, atol=1e-12)


def test_eq18_recovers_board_motion_under_camera_motion():
    R_m, t_m = g.rot_y(0.05), np.array([-400.0, 0.0, 9750.0])    # boards in the reference camera
    R_s, t_s = g.rot_y(-0.03), np.array([400.0, 10.0, 9850.0])
    d_board = np.array([1.588, -3.0, 6.35])                          # in the moving board frame
    R_c, t_c = g.rot_x(-0.004), np.array([0.0, 0.5, 0.0])           # camera i in camera 0
    R_0c, t_0c = g.invert_pose(R_c, t_c)                             # camera 0 -> camera i
    t_m_i = R_0c @ (t_m + R_m @ d_board) + t_0c
    R_m_i, R_s_i, t_s_i = R_0c @ R_m, R_0c @ R_s, R_0c @ t_s + t_0c
    d = g.displacement_eq18(R_m, t_m, R_s, t_s, R_m_i, t_m_i, R_s_i, t_s_i)
    np.testing.assert_allclose(d, d_board, atol=1e-9)
