"""The simulator's site error sources (docs/simulation.md): each does what it says when on and
nothing when off; the truth moves only with structural motion (the pier)."""

from __future__ import annotations

import dataclasses
import re

import cv2
import numpy as np
import pytest

from pipeline.core import Intrinsics, rotation_vector
from pipeline.simulation import ERROR_SOURCES, ErrorMagnitudes, make_scenario, parse_errors
from pipeline.simulation._render import distort_px, distortion_jacobian_px, undistort_normalized
from pipeline.simulation._site_errors import (
    first_order_lag,
    hysteresis,
    ou_process,
    prism_terms,
    random_walk,
    yaw_creep,
)

MAGNIFIED = ErrorMagnitudes(prism=2e-2, decentering=1e-2, board_scale=5e-3, board_bow_mm=8.0,
                            focal_ppm_per_c=200.0, principal_point_px_per_c=0.5)


def _scn(errors="none", name="table4-x", noise="clean", **kw):
    return make_scenario(name, noise=noise, frames_per_capture=2, seed=2, errors=errors, **kw)


def _detect(image: np.ndarray, box) -> np.ndarray:
    x0, y0, x1, y1 = box
    ok, pts = cv2.findChessboardCornersSB(np.ascontiguousarray(image[y0:y1, x0:x1]), (5, 4),
                                          flags=cv2.CALIB_CB_ACCURACY)
    assert ok
    return pts.reshape(-1, 2) + [x0, y0]


def _matched(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Detected corners in the truth's order (nearest)."""
    order = np.linalg.norm(truth[:, None] - found[None], axis=2).argmin(axis=1)
    return found[order]


def _box(corners: np.ndarray, pad: int = 90):
    (x0, y0), (x1, y1) = corners.min(0).astype(int) - pad, corners.max(0).astype(int) + pad
    return x0, y0, x1, y1


# --- switches --------------------------------------------------------------------------------

def test_error_names_parse_and_an_unknown_one_is_named():
    assert parse_errors("all") == frozenset(ERROR_SOURCES)
    assert parse_errors("none") == frozenset() == parse_errors(None)
    assert parse_errors("k3, pier") == {"k3", "pier"}
    with pytest.raises(ValueError, match="bogus.*known: all, none, k3"):
        parse_errors("k3,bogus")
    assert make_scenario("table4-x", captures=2).errors.enabled == frozenset()   # API default


def test_cli_rejects_an_unknown_error_source_in_one_line(tmp_path, capsys, monkeypatch):
    from pipeline.cli import main

    monkeypatch.setenv("PREFECT_SERVER_ANALYTICS_ENABLED", "false")   # main() sets defaults
    monkeypatch.setenv("PREFECT_LOGGING_LEVEL", "WARNING")
    assert main(["simulate", "table4-x", "--errors", "k3,wobble", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "wobble" in err and "thin-prism" in err
    assert not any(tmp_path.iterdir())


def test_errors_off_change_nothing():
    """Off is the world the tests were written for: same corners, truth, tilt and pixels."""
    a = make_scenario("table4-y", captures=3, frames_per_capture=1, seed=5)
    b = make_scenario("table4-y", captures=3, frames_per_capture=1, seed=5, errors=set())
    np.testing.assert_array_equal(a.true_corners_px(2, "moving"), b.true_corners_px(2, "moving"))
    np.testing.assert_array_equal(a.tilt_series()["tilt_x_deg"], b.tilt_series()["tilt_x_deg"])
    np.testing.assert_array_equal(a.render(1, 0), b.render(1, 0))


@pytest.mark.parametrize("source", [s for s in ERROR_SOURCES if s != "pier"])
def test_truth_is_unchanged_by_what_is_not_structural_motion(source):
    base, scn = _scn(captures=5), _scn({source}, captures=5)
    np.testing.assert_array_equal(scn.truth_displacement_mm, base.truth_displacement_mm)


# --- lens ------------------------------------------------------------------------------------

def test_thin_prism_matches_opencv_and_the_renderer_inverts_it():
    intr = Intrinsics(fx=10416.7, fy=10416.7, cx=1299.4, cy=1021.7,
                      dist=(-0.05, 0.08, 2e-4, -1e-4, 0.3))
    prism = (3e-4, -2e-4, -1e-4, 4e-4)
    xy = np.array([[0.12, 0.1], [-0.12, 0.09], [0.02, -0.1], [0.0, 0.0]])
    dist12 = np.array([*intr.dist, 0, 0, 0, *prism], float)
    ref, _ = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), intr.K, dist12)
    np.testing.assert_allclose(distort_px(xy, intr, prism), ref.reshape(-1, 2), atol=1e-6)
    moved = distort_px(xy, intr, prism) - distort_px(xy, intr)
    np.testing.assert_allclose(moved, prism_terms(xy, prism) * intr.fx, rtol=1e-9)
    assert np.abs(moved[0]).max() > 0.07                       # 0.08 px near a frame corner
    back = undistort_normalized(distort_px(xy, intr, prism), intr, prism=prism)
    np.testing.assert_allclose(back, xy, atol=1e-10)
    h = 1e-7
    J = distortion_jacobian_px(xy, intr, prism)
    for k in range(2):
        d = np.zeros(2)
        d[k] = h
        num = (distort_px(xy + d, intr, prism) - distort_px(xy - d, intr, prism)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], num, rtol=1e-5, atol=1e-3)


def test_k3_and_decentering_are_in_the_true_lens_not_the_configured_one():
    base, scn = _scn(), _scn({"k3", "decentering"})
    e = scn.errors
    assert abs(e.k3) > 0 and min(abs(v) for v in e.decentering) > 0
    _, _, p1, p2, k3 = scn.intrinsics_true.dist
    assert (p1, p2, k3) == pytest.approx((base.intrinsics_true.dist[2] + e.decentering[0],
                                          base.intrinsics_true.dist[3] + e.decentering[1], e.k3))
    assert scn.intrinsics_config.dist == base.intrinsics_config.dist   # the solver's model


def test_calibration_views_see_the_lens_and_board_errors():
    """The calibration board is the moving target, photographed at 20 °C through the true lens:
    its corners carry the lens terms and the board's print and bow (a render of a close view
    costs seconds; test_captures_render_where_the_true_corners_say checks the renderer)."""
    base = _scn()
    for source, px in (("thin-prism", 0.01), ("decentering", 0.01), ("k3", 1e-5),
                       ("board-scale", 0.1), ("board-flatness", 0.1)):
        moved = _scn({source}).calibration_corners_px(0) - base.calibration_corners_px(0)
        assert np.abs(moved).max() > px, source
    thermal = _scn({"board-thermal", "focal-thermal"}).calibration_corners_px(0)
    np.testing.assert_array_equal(thermal, base.calibration_corners_px(0))


# --- boards, focal length, pier --------------------------------------------------------------

def test_captures_render_where_the_true_corners_say():
    """Lens terms, board scale, bow, expansion, focal length vs temperature, pier and creep on
    (magnified): detected corners on a clean render agree with true_corners_px, which moved
    > 0.3 px; and the lens terms alone move them > 0.2 px."""
    errors = {"board-scale", "board-flatness", "board-thermal", "focal-thermal", "pier",
              "yaw-creep", "thin-prism", "decentering", "k3"}
    lens = _scn({"thin-prism", "decentering"}, magnitudes=MAGNIFIED, captures=4)
    assert np.abs(lens.true_corners_px(3, "moving") - _scn(captures=4).true_corners_px(3, "moving")
                  ).max() > 0.2
    scn, base = _scn(errors, magnitudes=MAGNIFIED, captures=4), _scn(captures=4)
    image = scn.render(3, 0)
    for name in ("moving", "stationary"):
        truth = scn.true_corners_px(3, name)
        found = _matched(_detect(image, _box(truth)), truth)
        assert np.abs(truth - base.true_corners_px(3, name)).max() > 0.3
        assert np.sqrt(np.mean(np.sum((found - truth) ** 2, 1))) < 0.05, name


def test_board_scale_changes_the_rendered_board_size():
    scn = _scn(captures=2)
    scn.errors = dataclasses.replace(scn.errors, board_scale={"moving": (0.01, -0.01)})
    base = _scn(captures=2)
    truth = base.true_corners_px(1, "moving")
    box = _box(truth)
    spread = [np.ptp(_detect(s.render(1, 0), box), axis=0) for s in (base, scn)]
    np.testing.assert_allclose(spread[1] / spread[0], [1.01, 0.99], atol=1e-3)


def test_board_flatness_is_a_bow_of_the_sheet():
    scn = _scn("board-flatness")
    bow = scn.errors.board_bow_mm["moving"]
    view = scn.views(0)[0]
    assert abs(bow) > 0.05 and view.bow_mm == bow
    centre = np.array([[*view.centre_mm, 0.0]])
    edge = centre + [[view.bow_radius_mm, 0.0, 0.0]]
    assert view.physical_mm(centre)[0, 2] == pytest.approx(bow)
    assert view.physical_mm(edge)[0, 2] == pytest.approx(0.0, abs=1e-12)
    assert _scn().views(0)[0].bow_mm == 0.0


def test_board_expansion_follows_the_temperature():
    scn = _scn("board-thermal", captures=4)
    for c in range(4):
        sx, sy = scn.sheet_errors("moving", float(scn.temperature_c[c]))["scale_xy"]
        assert sx == sy == pytest.approx(1 + 23e-6 * (scn.temperature_c[c] - 20.0), rel=1e-12)
    assert _scn(captures=4).sheet_errors("moving", 30.0)["scale_xy"] == (1.0, 1.0)


def test_focal_length_and_principal_point_drift_with_temperature():
    scn = make_scenario("longterm-6d", captures=40, frames_per_capture=1, errors="focal-thermal")
    d_c = scn.temperature_c - 20.0
    fx = np.array([scn.intrinsics_at(c).fx for c in range(40)])
    np.testing.assert_allclose(fx / scn.intrinsics_true.fx - 1, 8e-6 * d_c, atol=1e-12)
    cx = np.array([scn.intrinsics_at(c).cx for c in range(40)]) - scn.intrinsics_true.cx
    cy = np.array([scn.intrinsics_at(c).cy for c in range(40)]) - scn.intrinsics_true.cy
    np.testing.assert_allclose(np.hypot(cx, cy), 0.02 * np.abs(d_c), atol=1e-9)
    assert np.ptp(d_c) > 0.5
    off = make_scenario("longterm-6d", captures=40, frames_per_capture=1)
    assert off.intrinsics_at(20) == off.intrinsics_true


def test_pier_rotates_the_moving_board_steps_once_and_moves_the_truth():
    m = ErrorMagnitudes(pier_rad_per_c=0.0)
    scn, base = _scn("pier", captures=8, magnitudes=m), _scn(captures=8)
    e = scn.errors
    step_at = max(1, round(e.pier_step_fraction * 8))
    angles = [np.linalg.norm(rotation_vector(scn.R_wb_capture["moving"][c] @ scn.R_wb["moving"].T))
              for c in range(8)]
    np.testing.assert_allclose(angles, [0.0] * step_at + [1e-4] * (8 - step_at), atol=1e-12)
    extra = scn.truth_displacement_mm - base.truth_displacement_mm
    assert np.abs(extra[:step_at]).max() < 1e-12
    # the origin swings about a pivot 1.5 m below the board centre: ~0.15 mm for 0.1 mrad
    lever = np.linalg.norm(extra[step_at]) / 1e-4
    assert 1400 < lever < 1700, lever
    # after the step the pier's rotation also turns the applied motion (0.1 mrad x <= 51 mm)
    assert np.abs(extra[step_at:] - extra[step_at]).max() < 1e-4 * 51
    R_cb, _ = scn.board_pose(step_at, "stationary")
    np.testing.assert_array_equal(R_cb, base.board_pose(step_at, "stationary")[0])


def test_yaw_creeps_logarithmically():
    scn, base = _scn("yaw-creep", captures=8), _scn(captures=8)
    creep = [rotation_vector(base.R_wc[c].T @ scn.R_wc[c]) for c in range(8)]
    t_s = (scn.capture_time_us - scn.frame_time_us[0, 0]) / 1e6
    expected = scn.errors.yaw_creep_rad * np.log1p(t_s / 3600.0)
    np.testing.assert_allclose(np.linalg.norm(creep, axis=1), np.abs(expected), rtol=1e-6)
    np.testing.assert_allclose(yaw_creep(np.array([0, 3600e6]), 0, 2e-5, 3600.0),
                               [0.0, 2e-5 * np.log(2)])


# --- camera and atmosphere ---------------------------------------------------------------------

def test_vibration_turns_the_camera_per_frame_with_its_rms():
    scn = _scn("vibration", captures=2)
    R0 = scn.views(1)[0].R_cb
    turns = np.array([rotation_vector(scn.views(1, f)[0].R_cb @ R0.T) for f in range(300)])
    assert np.sqrt(np.mean(turns**2)) == pytest.approx(3e-6, rel=0.15)
    np.testing.assert_array_equal(_scn(captures=2).views(1, 0)[0].R_cb, R0)


def test_vibration_moves_the_rendered_frame():
    scn = _scn("vibration", captures=2, magnitudes=ErrorMagnitudes(vibration_rad=6e-5))
    truth = scn.true_corners_px(1, "moving")
    found = _matched(_detect(scn.render(1, 1), _box(truth)), truth)
    view = scn.views(1, 1)[0]
    p_cam = view.board.points_mm @ view.R_cb.T + view.t_cb_mm
    expected = distort_px(p_cam[:, :2] / p_cam[:, 2:3], scn.intrinsics_at(1))
    assert np.abs(expected - truth).max() > 0.3
    assert np.sqrt(np.mean(np.sum((found - expected) ** 2, 1))) < 0.05


def test_refraction_drift_is_slow_shared_and_moves_the_board_image():
    t_s = np.arange(0, 48 * 3600, 60.0)
    x = ou_process(t_s, 2.0, (1200.0, 10800.0), np.random.default_rng(1), 1)[:, 0]
    assert np.std(x) == pytest.approx(2.0, rel=0.2)
    lag1 = np.corrcoef(x[:-1], x[1:])[0, 1]                    # one minute apart
    lag_6h = np.corrcoef(x[:-360], x[360:])[0, 1]
    assert lag1 > 0.9 and abs(lag_6h) < 0.3
    scn = make_scenario("longterm-6d", captures=300, frames_per_capture=1,
                        errors="refraction-drift")
    mv, st = scn.refraction["moving"], scn.refraction["stationary"]
    assert 0.3 < np.corrcoef(mv[:, 1], st[:, 1])[0, 1] < 0.9    # a common and an own part
    assert np.std(mv[:, 1]) > 2 * np.std(mv[:, 0])             # mostly vertical
    assert _scn().refraction == {}
    clean = _scn("refraction-drift", captures=2)
    clean.refraction = {"moving": np.array([[0, 0, 0], [0.6, -0.4, 2e-3]])}
    truth = clean.true_corners_px(1, "moving")
    found = _matched(_detect(clean.render(1, 0), _box(truth)), truth)
    centre = clean.views(1)[0].image_centre_px
    expected = truth + [0.6, -0.4] + 2e-3 * (truth - centre)
    assert np.sqrt(np.mean(np.sum((found - expected) ** 2, 1))) < 0.05


# --- tilt sensor -------------------------------------------------------------------------------

def _tilt(scn) -> tuple[np.ndarray, np.ndarray]:
    s = scn.tilt_series()
    return s["time_us"], np.c_[s["tilt_x_deg"], s["tilt_y_deg"]]


def test_tilt_scale_and_cross_axis_are_a_gain_matrix():
    base = _scn(captures=4)
    _, off = _tilt(base)
    for source, k in (("tilt-scale", (0, 0)), ("tilt-cross-axis", (0, 1))):
        scn = _scn(source, captures=4)
        G = scn.errors.tilt_gain
        assert abs(G[k] - (1.0 if k == (0, 0) else 0.0)) > 1e-4
        np.testing.assert_allclose(_tilt(scn)[1], off @ G.T, atol=1e-12)


def test_tilt_bias_random_walk_grows_like_sqrt_t():
    t_us = np.arange(0, 4 * 3600e6 + 1, 60e6)
    walks = np.array([random_walk(t_us, 5e-4, np.random.default_rng(k))[:, 0] for k in range(400)])
    i1, i4 = np.searchsorted(t_us, [3600e6, 4 * 3600e6])
    assert np.std(walks[:, i1]) == pytest.approx(5e-4, rel=0.15)
    assert np.std(walks[:, i4]) / np.std(walks[:, i1]) == pytest.approx(2.0, rel=0.15)
    _, on = _tilt(make_scenario("longterm-6d", captures=30, frames_per_capture=1, noise="clean",
                                errors="tilt-bias-walk"))
    _, off = _tilt(make_scenario("longterm-6d", captures=30, frames_per_capture=1, noise="clean"))
    assert np.abs(on[0] - off[0]).max() < 1e-12 and np.abs(on - off).max() > 1e-4


def test_tilt_thermal_lag_delays_the_drift_behind_the_thermometer():
    y = first_order_lag(np.arange(0, 7200e6, 10e6), np.arange(720) * 0.01, 600.0)
    assert y[-1] == pytest.approx(7.19 - 0.001 * 600, abs=1e-5)     # a ramp lags by rate x tau
    step = first_order_lag(np.array([0, 1, 600e6 + 1]), np.array([0.0, 1.0, 1.0]), 600.0)
    assert step[-1] == pytest.approx(1 - np.exp(-1), abs=1e-6)
    kw = {"captures": 30, "frames_per_capture": 1, "noise": "default"}
    on, off = (make_scenario("longterm-6d", errors=e, **kw) for e in ("tilt-thermal-lag", "none"))
    for scn in (on, off):                                # no quantum: the difference is exact
        scn.noise = dataclasses.replace(scn.noise, tilt_resolution_deg=0.0)
    s_on, s_off = on.tilt_series(), off.tilt_series()
    np.testing.assert_array_equal(s_on["temperature_c"], s_off["temperature_c"])
    lagged = first_order_lag(s_on["time_us"], on.poses_at(s_on["time_us"])[2], 1200.0)
    drift = (lagged - on.poses_at(s_on["time_us"])[2]) * on.noise.tilt_drift_deg_per_c[1]
    diff = s_on["tilt_y_deg"] - s_off["tilt_y_deg"]
    assert np.abs(drift).max() > 1e-4
    np.testing.assert_allclose(diff, drift, atol=1e-12)


def test_tilt_hysteresis_is_a_band_of_its_width():
    x = np.r_[np.linspace(0, 0.01, 50), np.linspace(0.01, 0, 50)]
    y = hysteresis(x, 1e-3)
    up, down = np.interp(0.005, x[:50], y[:50]), np.interp(0.005, x[50:][::-1], y[50:][::-1])
    assert up - down == pytest.approx(-1e-3, abs=1e-9)
    _, on = _tilt(_scn("tilt-hysteresis", captures=6))
    _, off = _tilt(_scn(captures=6))
    assert 4e-4 < np.abs(on - off).max() <= 5e-4 + 1e-12


def test_clock_offset_stamps_the_tilt_late():
    kw = {"captures": 3, "frames_per_capture": 1, "noise": "clean"}
    t, on = _tilt(make_scenario("longterm-6d", errors="clock-offset", **kw))
    _, off = _tilt(make_scenario("longterm-6d", **kw))
    expected = np.c_[[np.interp(t - 200_000, t, off[:, k]) for k in range(2)]].T
    inner = (t > t[0] + 1e6) & (t < t[-1] - 1e6)
    np.testing.assert_allclose(on[inner], expected[inner], atol=1e-9)
    assert np.abs(on - off)[inner].max() > 1e-7


def test_synthetic_plugins_take_the_errors_switch():
    from plugins.synthetic_camera import SyntheticConfig, reset, world

    reset()
    assert SyntheticConfig().errors == "none"
    assert world("table4-y", 3, "clean", "mono", "all").errors.enabled == frozenset(ERROR_SOURCES)
    reset()


# --- the sensitivity benchmark -----------------------------------------------------------------

def _sensitivity():
    import importlib.util

    from tests.conftest import ROOT

    spec = importlib.util.spec_from_file_location("sensitivity", ROOT / "benchmarks" / "sensitivity.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_sensitivity_quick_runs_the_product_path(prefect_harness, capsys):
    """benchmarks/sensitivity.py --quick with every source on: one 3-capture campaign through
    import and process --method all; every method solves both moved captures."""
    _sensitivity().main(["--quick", "--sources", "all"])
    rows = {}
    for line in capsys.readouterr().out.splitlines():
        cells = line.split()
        at = [i for i, c in enumerate(cells) if re.fullmatch(r"\d+/\d+", c)]
        if at:
            rows[cells[at[0] - 1]] = cells[at[0]:]       # solved, RMSE x y z, RMSE/σ x y z
    assert set(rows) == {"stationary", "target", "tilt", "graph"}, rows
    for method, cells in rows.items():
        assert cells[0] == "2/2" and all(np.isfinite([float(v) for v in cells[1:4]])), method
    assert float(rows["target"][1]) < 1.0                                   # dx, mm
    assert all(float(v) > 0 for v in rows["graph"][4:7]), rows["graph"]    # graph has a σ
    assert rows["tilt"][4:7] == ["-", "-", "-"]                             # tilt has none
