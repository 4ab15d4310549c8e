"""The processing adds the detector's systematic floor to each capture's corner sigma."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.detection import systematic_floor_px
from pipeline.processing import BurstMeans, corner_sigmas_px, effective_corner_sigma_px
from pipeline.simulation import make_scenario


def bursts_of(corners: np.ndarray, frame_sigma: np.ndarray) -> BurstMeans:
    C = len(corners)
    return BurstMeans(
        capture=np.arange(C), time_us=np.arange(C), window_us=np.zeros((C, 2)),
        corners_px={"moving": corners}, frame_board_sigma_px={"moving": frame_sigma},
        board_dof={"moving": np.full(C, 36.0)}, frames_used_by={"moving": np.full(C, 10.0)},
        frames_used=np.full(C, 10), frames_rejected=np.zeros(C, int), quality=np.zeros(C, np.int8))


def test_corner_sigma_carries_the_detector_floor_in_quadrature():
    scn = make_scenario("table4-x", captures=3, frames_per_capture=1)
    corners = np.stack([scn.true_corners_px(c, "moving") for c in range(3)])
    corners[2] = np.nan                                    # not found in the last capture
    floor = systematic_floor_px(33.8)
    # a noise-free burst still has the detector's own error: the floor, not zero
    still = corner_sigmas_px(bursts_of(corners, np.array([0.0, 0.0, np.nan])), slow_ratio=0.5)
    assert still["moving"][:2] == pytest.approx([floor, floor], rel=0.01)
    noisy = corner_sigmas_px(bursts_of(corners, np.array([0.01, 0.01, np.nan])), slow_ratio=0.5)
    plain = effective_corner_sigma_px(np.array([0.01]), np.array([10]), 0.5)[0]
    assert noisy["moving"][:2] == pytest.approx([np.hypot(plain, floor)] * 2, rel=1e-6)
    assert noisy["moving"][2] == pytest.approx(plain)       # no corners: no floor to add
