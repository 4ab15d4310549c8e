"""The renderer: exact corners on the clean profile, image signs, noise statistics, determinism."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from pipeline.core import Intrinsics, distort_normalized
from pipeline.simulation import (
    PROFILES,
    WHITE,
    distortion_jacobian_px,
    expose,
    get_profile,
    make_scenario,
    shimmer_field,
    undistort_normalized,
)

INTR = Intrinsics(10416.7, 10416.7, 1299.4, 1021.7, (-0.05, 0.08, 2e-4, -1e-4, 0.0))


def detect_in_roi(image: np.ndarray, roi, cols=5, rows=4) -> np.ndarray:
    """Corners found by findChessboardCornersSB inside ``roi``, in full-frame pixels (any order)."""
    x0, y0, x1, y1 = roi
    ok, corners = cv2.findChessboardCornersSB(image[y0:y1, x0:x1], (cols, rows),
                                              flags=cv2.CALIB_CB_ACCURACY)
    assert ok, "board not found"
    return corners.reshape(-1, 2) + [x0, y0]


def match_errors(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance from each true corner to its nearest detection (one-to-one checked)."""
    d = np.linalg.norm(found[:, None, :] - truth[None, :, :], axis=2)
    assert len(set(d.argmin(axis=0))) == len(truth)
    return d.min(axis=0)


@pytest.fixture(scope="module")
def clean_x():
    return make_scenario("table2-x", noise="clean", frames_per_capture=1)


@pytest.fixture(scope="module")
def clean_x_frames(clean_x):
    return {c: clean_x.render(c, 0) for c in (0, 7)}


def test_undistort_inverts_distortion():
    xy = np.random.default_rng(0).uniform(-0.13, 0.13, size=(500, 2))
    uv = distort_normalized(xy, INTR)
    assert np.abs(undistort_normalized(uv, INTR) - xy).max() < 1e-12


def test_distortion_jacobian_matches_finite_differences():
    xy = np.random.default_rng(1).uniform(-0.12, 0.12, size=(50, 2))
    J = distortion_jacobian_px(xy, INTR)
    h = 1e-7
    for k in range(2):
        step = np.zeros(2)
        step[k] = h
        plus, minus = distort_normalized(xy + step, INTR), distort_normalized(xy - step, INTR)
        numeric = (plus - minus) / (2 * h)
        assert np.allclose(J[:, :, k], numeric, rtol=1e-6, atol=1e-3)


@pytest.mark.parametrize("capture", [0, 7])
@pytest.mark.parametrize("name", ["moving", "stationary"])
def test_clean_render_corners_are_exact(clean_x, clean_x_frames, capture, name):
    found = detect_in_roi(clean_x_frames[capture], clean_x.rois[name])
    err = match_errors(found, clean_x.true_corners_px(capture, name))
    assert err.max() < 0.05, err


def test_plus_x_moves_moving_board_right_in_the_image(clean_x, clean_x_frames):
    before = detect_in_roi(clean_x_frames[0], clean_x.rois["moving"]).mean(axis=0)
    after = detect_in_roi(clean_x_frames[7], clean_x.rois["moving"]).mean(axis=0)
    expected_px = 50.8 * clean_x.intrinsics_true.fx / 9750.0
    assert after[0] - before[0] == pytest.approx(expected_px, rel=0.05)
    assert abs(after[1] - before[1]) < 0.05 * expected_px
    still = [detect_in_roi(clean_x_frames[c], clean_x.rois["stationary"]).mean(axis=0)
             for c in (0, 7)]
    assert np.abs(still[1] - still[0]).max() < 0.01


def test_plus_y_moves_down_and_plus_z_shrinks_squares():
    scn_y = make_scenario("table2-y", noise="clean", frames_per_capture=1)
    a, b = (detect_in_roi(scn_y.render(c, 0), scn_y.rois["moving"]) for c in (0, 7))
    assert b[:, 1].mean() - a[:, 1].mean() > 50.0
    scn_z = make_scenario("table2-z", noise="clean", frames_per_capture=1)
    spans = []
    for c in (0, 7):
        pts = detect_in_roi(scn_z.render(c, 0), scn_z.rois["moving"])
        spans.append(np.ptp(pts[:, 0]) + np.ptp(pts[:, 1]))
    assert spans[1] / spans[0] == pytest.approx(9750.0 / (9750.0 + 50.8), rel=2e-3)


def test_clean_frames_of_a_capture_are_identical(clean_x):
    assert np.array_equal(clean_x.render(3, 0), clean_x.render(3, 1))


def test_render_is_deterministic_in_seed_capture_frame():
    a = make_scenario("table4-y", captures=2, frames_per_capture=2, seed=5)
    b = make_scenario("table4-y", captures=2, frames_per_capture=2, seed=5)
    frame = a.render(1, 1)
    assert frame.dtype == np.uint8 and frame.shape == (2048, 2592)
    assert np.array_equal(frame, b.render(1, 1))
    assert not np.array_equal(frame, a.render(1, 0))
    c = make_scenario("table4-y", captures=2, frames_per_capture=2, seed=6)
    assert not np.array_equal(frame, c.render(1, 1))


def test_sixteen_bit_render_scales_the_eight_bit_one():
    scn = make_scenario("table2-x", noise="clean", captures=1, frames_per_capture=1)
    lo, hi = scn.render(0, 0), scn.render(0, 0, bit_depth=16)
    assert hi.dtype == np.uint16
    assert np.abs(hi.astype(float) / 257.0 - lo).max() <= 0.51


def test_noise_follows_shot_and_read_model():
    """Frame differences on a flat patch: variance 2 (g (mean - black) + (g read)^2 + 1/12) DN^2."""
    profile = get_profile("default")
    rng = np.random.default_rng(3)
    reflectance = np.full((400, 400), 0.5, dtype=np.float32)
    light = np.ones_like(reflectance)
    a = expose(reflectance, light, profile, rng).astype(float)
    b = expose(reflectance, light, profile, rng).astype(float)
    g = profile.white_dn / profile.signal_e
    mean_dn = 0.5 / WHITE * profile.white_dn + profile.black_dn
    expected = 2 * (g * (mean_dn - profile.black_dn) + (g * profile.read_noise_e) ** 2 + 1 / 12)
    assert a.mean() == pytest.approx(mean_dn, abs=0.1)
    assert np.var(a - b) == pytest.approx(expected, rel=0.05)
    clean = expose(reflectance, light, get_profile("clean"), rng)
    assert np.ptp(clean) == 0


def test_shimmer_field_has_profile_rms_and_is_smooth():
    xs, ys = np.arange(0, 300, dtype=float), np.arange(0, 200, dtype=float)
    rng = np.random.default_rng(7)
    fields = [shimmer_field(xs, ys, rng, 0.03, 400.0) for _ in range(60)]
    du = np.stack([f[0] for f in fields])
    dv = np.stack([f[1] for f in fields])
    assert np.sqrt(np.mean(du**2)) == pytest.approx(0.03, rel=0.25)
    assert np.sqrt(np.mean(dv**2)) == pytest.approx(0.03, rel=0.25)
    assert np.abs(np.diff(du, axis=2)).max() < 0.003     # smooth: tiny change per pixel
    assert not np.allclose(du[0], du[1])                  # a new field every frame


def test_shimmer_moves_corners_by_a_few_hundredths():
    scn = make_scenario("table2-x", noise="clean", captures=1, frames_per_capture=1)
    still = detect_in_roi(scn.render(0, 0), scn.rois["moving"])
    scn.noise = dataclasses.replace(scn.noise, shimmer_px=0.03)
    shifts = [np.linalg.norm(detect_in_roi(scn.render(0, f), scn.rois["moving"]) - still, axis=1)
              for f in range(2)]
    assert 0.005 < np.mean(shifts) < 0.15
    assert np.abs(np.mean(shifts[0]) - np.mean(shifts[1])) > 1e-4     # a new warp each frame


def test_profiles_are_named_and_clean_has_no_randomness():
    assert {"clean", "default", "paper"} <= set(PROFILES)
    assert all(p.name == k for k, p in PROFILES.items())
    clean = PROFILES["clean"]
    assert clean.read_noise_e == 0 and not clean.shot_noise and clean.shimmer_px == 0
    assert clean.tilt_noise_deg == 0 and clean.fx_error_rel == 0
    with pytest.raises(ValueError, match="default"):
        get_profile("nope")


def test_capture_shimmer_is_common_to_the_frames_of_a_burst():
    scn = make_scenario("table2-x", noise="clean", captures=2, frames_per_capture=2)
    clean = [detect_in_roi(scn.render(c, 0), scn.rois["moving"]) for c in (0, 1)]
    scn.noise = dataclasses.replace(scn.noise, shimmer_capture_px=0.05)
    assert np.array_equal(scn.render(0, 0), scn.render(0, 1))     # same warp in the whole burst
    warped = [detect_in_roi(scn.render(c, 0), scn.rois["moving"]) for c in (0, 1)]
    shift = [w - c for w, c in zip(warped, clean)]                  # SB keeps its order
    assert 0.01 < np.linalg.norm(shift[0], axis=1).mean() < 0.25
    assert np.abs(shift[0] - shift[1]).max() > 1e-3                 # a new warp per capture


def test_rendered_frames_carry_the_profile_noise():
    """Two frames of one capture differ only by noise (and flicker) away from the boards."""
    scn = make_scenario("table2-x", noise="default", captures=1, frames_per_capture=2)
    a, b = (scn.render(0, f)[100:400, 100:400].astype(float) for f in (0, 1))
    diff = (a - b) - (a - b).mean()
    prof = scn.noise
    g = prof.white_dn / prof.signal_e
    mean = (a + b) / 2
    expected = 2 * (g * (mean - prof.black_dn) + (g * prof.read_noise_e) ** 2 + 1 / 12)
    assert np.var(diff) == pytest.approx(expected.mean(), rel=0.1)
