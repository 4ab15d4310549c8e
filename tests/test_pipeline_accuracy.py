"""The product path's corner sigmas: board-scale burst scatter, slow-shimmer floor, and usable
graph sigmas after `hivbdm import` → `hivbdm process` (benchmarks/pipeline_accuracy.py measures
how honest they are on many captures)."""

import numpy as np
import pytest

from pipeline.acquisition import import_archive
from pipeline.core import board_points_mm
from pipeline.detection import average_burst, board_scale_sigma_px
from pipeline.processing import (
    SLOW_SHIMMER_RATIO,
    assemble,
    detect_frames,
    effective_corner_sigma_px,
    load_campaign_for,
    pending_detection,
    shrunk_sigma_px,
    solve_method,
)
from pipeline.simulation import make_scenario, write_archive
from stores import CampaignStore

GRID_PX = board_points_mm(5, 4, 34.0)[:, :2] + [800.0, 900.0]     # a 5×4 board of 34 px squares


def _burst(fields: np.ndarray) -> np.ndarray:
    return GRID_PX[None] + fields


def test_iid_noise_gives_its_own_sigma():
    rng = np.random.default_rng(0)
    bursts = [_burst(rng.normal(0, 0.05, (10, 20, 2))) for _ in range(200)]
    sig = [board_scale_sigma_px(b, b.mean(axis=0))[0] for b in bursts]
    # per-mode energy of i.i.d. noise is σ²: the mean over 200 bursts is within 3%
    assert np.sqrt(np.mean(np.square(sig))) == pytest.approx(0.05, rel=0.05)


def test_a_whole_board_scale_warp_counts_more_than_its_per_corner_scatter():
    rng = np.random.default_rng(1)
    centred = GRID_PX - GRID_PX.mean(axis=0)
    scale = rng.normal(0, 1e-4, 10)         # per-frame scale error (depth), under the gate floor
    frames = _burst(scale[:, None, None] * centred[None])
    avg = average_burst(frames, np.zeros(10, np.int8))
    # the per-corner scatter spreads the warp over 40 coordinates; the scale mode holds it all
    assert avg.frame_board_sigma_px > 2.5 * avg.sigma_px * np.sqrt(avg.n_used)
    assert avg.board_dof == 4 * 9


def test_a_pure_translation_is_left_out():
    shift = np.random.default_rng(2).normal(0, 0.1, (5, 1, 2))
    s, dof = board_scale_sigma_px(_burst(np.broadcast_to(shift, (5, 20, 2)).copy()), GRID_PX)
    assert s < 1e-9 and dof == 16


def test_single_frame_and_too_few_corners_give_no_estimate():
    assert np.isnan(board_scale_sigma_px(GRID_PX[None], GRID_PX)[0])
    few = np.full((3, 20, 2), np.nan)
    few[:, :3] = GRID_PX[:3]
    assert board_scale_sigma_px(few, GRID_PX) == (pytest.approx(np.nan, nan_ok=True), 0)


def test_effective_sigma_averages_the_fast_part_only():
    s = np.array([0.1, 0.1, 0.1])
    eff = effective_corner_sigma_px(s, np.array([1, 4, 10_000]))
    assert eff[0] == pytest.approx(0.1 * np.sqrt(1 + SLOW_SHIMMER_RATIO**2))
    assert eff[1] == pytest.approx(0.1 * np.sqrt(0.25 + SLOW_SHIMMER_RATIO**2))
    assert eff[2] == pytest.approx(0.1 * SLOW_SHIMMER_RATIO, rel=1e-3)   # the floor no burst removes
    assert eff[1] < eff[0]


def test_shrinkage_pulls_noisy_captures_toward_the_pooled_sigma():
    s = np.array([0.05, 0.05, 0.05, 0.20, np.nan])
    dof = np.array([8, 8, 8, 8, 0])
    out = shrunk_sigma_px(s, dof, prior_dof=24)
    pooled2 = (3 * 0.05**2 + 0.20**2) / 4
    assert out[4] == pytest.approx(np.sqrt(pooled2))        # no scatter (one frame): the pooled one
    assert 0.05 < out[3] < 0.20 and out[3] == pytest.approx(np.sqrt((8 * 0.04 + 24 * pooled2) / 32))
    # unbiased in variance: 4-dof estimates of a true 0.1 px pool back to 0.1 (a median was 8% low)
    rng = np.random.default_rng(3)
    noisy = 0.1 * np.sqrt(rng.chisquare(4, 4000) / 4)
    assert np.sqrt(np.mean(shrunk_sigma_px(noisy, np.full(4000, 4)) ** 2)) == pytest.approx(0.1, rel=0.02)
    assert np.all(np.isnan(shrunk_sigma_px(np.full(3, np.nan), np.zeros(3))))


def test_import_process_gives_finite_graph_sigmas_from_the_archive_calibration(tmp_path):
    """The regression of 'marginals failed ... Symbol n7': every capture gets sigmas, the
    simulator's camera.intrinsics_sigma reaches the graph, corner sigmas are board-scale ones."""
    import yaml


    scn = make_scenario("table4-x", captures=3, frames_per_capture=3, seed=4)
    archive = write_archive(scn, tmp_path / "a", oracle=True)   # oracle: the simulator's sigmas, tracked
    sigma_cal = yaml.safe_load((archive / "campaign.yaml").read_text())["camera"]["intrinsics_sigma"]
    assert sigma_cal["cx"] == scn.noise.principal_point_error_px
    assert sigma_cal["fx"] == pytest.approx(scn.noise.fx_error_rel * scn.intrinsics_config.fx)
    store = CampaignStore.create(str(tmp_path / "s.zarr"), campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    campaign, _ = load_campaign_for(store)
    detect_frames(store, campaign, pending_detection(store))
    assembled = assemble(store, campaign)
    assert assembled.data.intrinsics_sigma["cx"] == sigma_cal["cx"]
    for name, s in assembled.data.corner_sigma_px.items():
        # default profile, 3 frames: 0.02-0.06 px (the plain burst scatter was ~0.01)
        assert np.all((s > 0.015) & (s < 0.1)), (name, s)
    result = solve_method("graph", assembled, campaign)
    assert not any("marginals" in n for n in result.notes), result.notes
    sig = result.sigma_mm["moving"]
    assert np.all(sig[0] == 0) and np.all(np.isfinite(sig[1:])) and np.all(sig[1:] > 0)
    assert np.all(sig[1:, 2] > sig[1:, 0])                  # depth is the weak axis at 9.75 m
