"""The tilt sensor's gain estimated from the campaign (pipeline/estimation/_tilt_gain.py): the
boards' view of the camera's tilt against the CX-1's readings of it."""

import numpy as np
import pytest

from pipeline.core import DEFAULT_MOUNTING, CaptureData, rot_x, rot_z, tilt_from_R_wc
from pipeline.estimation import (
    BoardPoses,
    corrected_tilt_deg,
    fit_tilt_gain,
    vision_tilt_deg,
)

NOISE_DEG = 0.003        # a burst-mean CX-1 reading's sigma


def readings(vision_deg, gain, offset_deg=(0.02, -0.01), seed=0):
    rng = np.random.default_rng(seed)
    return vision_deg @ np.asarray(gain).T + np.asarray(offset_deg) + rng.normal(0, NOISE_DEG, vision_deg.shape)


def swing(n=40, span_deg=(2.0, 1.0), seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5, 0.5, (n, 2)) * np.asarray(span_deg) + np.array([-0.35, 0.25])


def test_a_two_degree_swing_determines_a_one_percent_scale_error_and_corrects_it():
    G = np.array([[1.010, 0.004], [-0.005, 0.994]])
    vis = swing()
    raw = readings(vis, G)
    gain = fit_tilt_gain(vis, raw)
    assert gain.applied and "corrected" in gain.reason
    assert np.all(np.abs(gain.gain - G) < 4 * gain.gain_sigma)
    assert gain.gain_sigma.max() < 0.005 and gain.residual_deg == pytest.approx(NOISE_DEG, rel=0.3)
    # corrected readings are the camera's tilt (to the offset, which the level frame absorbs)
    fixed = corrected_tilt_deg(raw, gain)
    before = np.std(raw - vis - (raw - vis).mean(axis=0), axis=0)
    after = np.std(fixed - vis - (fixed - vis).mean(axis=0), axis=0)
    assert np.all(after < 0.8 * before) and np.all(after < 1.5 * NOISE_DEG)


def test_a_small_or_one_axis_range_or_an_exact_sensor_keeps_the_nominal_mounting():
    G = np.array([[1.006, 0.0], [-0.006, 1.0]])
    # table4-like: 0.21 deg of pitch, no roll change, 8 captures
    vis = swing(8, (0.0, 0.21))
    gain = fit_tilt_gain(vis, readings(vis, G))
    assert not gain.applied and "nominal mounting" in gain.reason
    np.testing.assert_array_equal(corrected_tilt_deg(readings(vis, G), gain), readings(vis, G))
    # a well-determined gain that is the identity is not "corrected" with noise
    vis = swing()
    gain = fit_tilt_gain(vis, readings(vis, np.eye(2)))
    assert not gain.applied and "within" in gain.reason and gain.gain_sigma.max() < 0.005
    # too few captures
    assert "captures" in fit_tilt_gain(vis[:5], readings(vis[:5], G)).reason


def test_a_spike_in_the_readings_does_not_bend_the_gain():
    G = np.array([[1.010, 0.0], [0.0, 0.990]])
    vis = swing(60)
    raw = readings(vis, G)
    raw[17] += [0.5, -0.4]
    gain = fit_tilt_gain(vis, raw)
    assert gain.applied and np.all(np.abs(gain.gain - G) < 4 * gain.gain_sigma)


def test_vision_tilt_is_what_the_sensor_reads_through_the_nominal_mounting():
    """Frames and signs: the camera pitched and rolled in a level world, one board fixed in it;
    the board's rotations carry the reference reading to every capture's true reading."""
    C, ref = 6, 2
    R_wc = [rot_x(np.radians(-0.35 + 0.3 * i)) @ rot_z(np.radians(0.25 - 0.2 * i)) for i in range(C)]
    R_wb = rot_x(np.radians(2.5)) @ rot_z(np.radians(-1.2))
    true = np.array([tilt_from_R_wc(R, DEFAULT_MOUNTING) for R in R_wc])
    poses = BoardPoses(R_cb=np.stack([R.T @ R_wb for R in R_wc]), t_cb_mm=np.zeros((C, 3)),
                       rms_px=np.zeros(C), n_used=np.full(C, 48), quality=np.zeros(C, np.int8))
    tilt = np.full((C, 2), np.nan)
    tilt[ref] = true[ref]
    data = CaptureData(time_us=np.arange(C), corners_px={}, boards={}, roles={}, intrinsics=None,
                       reference=ref, tilt_deg=tilt, R_cs=DEFAULT_MOUNTING)
    np.testing.assert_allclose(vision_tilt_deg(data, {"stationary": poses}), true, atol=1e-9)
    assert np.ptp(true[:, 1]) > 1.0 or np.ptp(true[:, 0]) > 1.0      # the test moves the camera
