"""Detection under field conditions: light, shadow, blur, noise, occlusion, cropping, empty frames.

Every test checks the physical numbering (no corner at a neighbour's index) besides success.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from pipeline.core import FrameStatus
from pipeline.detection import TargetSpec, Tracker, box_around, detect_target
from pipeline.simulation import (
    SynthBoard,
    make_scenario,
    render_radiance,
    to_uint8,
    two_board_scene,
)

SHAPE = (1400, 2000)
MOVING = TargetSpec("moving", 5, 4, 31.75, roi=(900, 800, 1300, 1200))
STATIONARY = TargetSpec("stationary", 5, 4, 31.75, roi=(1300, 860, 1700, 1260), role="stationary")
SPECS = [MOVING, STATIONARY]
WRONG_INDEX_PX = 5.0           # a corner at a neighbour's index is ≥ 30 px off


@pytest.fixture(scope="module")
def boards():
    return two_board_scene()


@pytest.fixture(scope="module")
def radiance(boards):
    return cv2.GaussianBlur(render_radiance(SHAPE, list(boards)), (0, 0), 0.7)


def truths(boards):
    return {"moving": boards[0].corners_px(), "stationary": boards[1].corners_px()}


def errors(det, truth):
    return np.linalg.norm(det.corners_px - truth, axis=1)


def primed_tracker(radiance):
    """A tracker that saw the clean frame (continuity, as within a burst)."""
    tracker = Tracker(SPECS, SHAPE)
    out = tracker.detect(to_uint8(radiance, noise_dn=2.0))
    assert all(d.status == FrameStatus.OK for d in out.values())
    return tracker


def assert_all_found(out, boards, max_err_px):
    for name, truth in truths(boards).items():
        d = out[name]
        assert d.status == FrameStatus.OK, name
        err = errors(d, truth)
        assert err.max() < max_err_px, (name, err.max())


@pytest.mark.parametrize("gain", [0.4, 0.7, 1.3, 1.6])
def test_illumination_40_to_160_percent(radiance, boards, gain):
    img = to_uint8(radiance, gain=gain, noise_dn=2.0, rng=np.random.default_rng(1))
    assert_all_found(Tracker(SPECS, SHAPE).detect(img), boards, 0.06)


def test_gradient_across_the_boards(radiance, boards):
    gain = np.linspace(0.4, 1.5, SHAPE[1], dtype=np.float32)[None, :]
    img = to_uint8(radiance, gain=gain, noise_dn=2.0)
    assert_all_found(Tracker(SPECS, SHAPE).detect(img), boards, 0.06)


@pytest.mark.parametrize("length_px", [1.0, 2.0])
def test_motion_blur(boards, length_px):
    """Exposure while the image moves ``length_px`` diagonally; truth at the mid-exposure position."""
    steps = np.linspace(-0.5, 0.5, 7) * length_px
    rad = np.zeros(SHAPE, np.float32)
    for s in steps:
        shift = np.array([[1, 0, s * 0.8], [0, 1, s * 0.6], [0, 0, 1.0]])
        rad += render_radiance(SHAPE, [SynthBoard(shift @ b.H_px_sq) for b in boards], ss_edge=12)
    img = to_uint8(cv2.GaussianBlur(rad / len(steps), (0, 0), 0.7), noise_dn=2.0)
    assert_all_found(Tracker(SPECS, SHAPE).detect(img), boards, 0.08)


def test_additional_noise(radiance, boards):
    img = to_uint8(radiance, noise_dn=8.0, rng=np.random.default_rng(2))
    assert_all_found(Tracker(SPECS, SHAPE).detect(img), boards, 0.12)


def test_shadow_falling_across_a_tracked_board(radiance, boards):
    """A sharp shadow edge through the board's middle: found by the tracker's hard pass (SB alone
    fails there without a prior; see docs/detection.md), corners near the edge may be dropped."""
    gain = np.ones(SHAPE, np.float32)
    cx = int(boards[0].corners_px()[:, 0].mean())
    gain[:, :cx] = 0.35
    out = primed_tracker(radiance).detect(to_uint8(radiance, gain=gain, noise_dn=2.0))
    d = out["moving"]
    assert d.usable and d.n_found >= 12
    found = np.isfinite(d.corners_px[:, 0])
    assert errors(d, boards[0].corners_px())[found].max() < 0.1
    assert out["stationary"].status == FrameStatus.OK


def test_soft_shadow_on_a_fresh_board(radiance, boards):
    x = np.arange(SHAPE[1], dtype=np.float32)
    cx = boards[0].corners_px()[:, 0].mean()
    gain = np.broadcast_to(0.35 + 0.65 / (1 + np.exp(-(x - cx) / 15.0)), SHAPE)   # penumbra
    # the light's own gradient across an edge moves it: ~0.1 px next to the penumbra
    assert_all_found(Tracker(SPECS, SHAPE).detect(to_uint8(radiance, gain=gain)), boards, 0.15)


def occluded(radiance, boards, corner: int, radius_sq: float = 0.6):
    """The frame with a grey disk (a bird, a leaf) over one corner of the moving board."""
    rad = radiance.copy()
    c = boards[0].corners_px()[corner]
    cv2.circle(rad, (int(np.rint(c[0])), int(np.rint(c[1]))), int(radius_sq * 34), 0.5, -1, cv2.LINE_AA)
    return to_uint8(rad, noise_dn=2.0)


def test_occluder_on_a_corner_recovers_visible_corners_with_their_indices(radiance, boards):
    tracker = primed_tracker(radiance)
    out = tracker.detect(occluded(radiance, boards, corner=0))
    d = out["moving"]
    assert d.status == FrameStatus.PARTIAL
    assert np.isnan(d.corners_px[0]).all()               # the hidden corner is NaN, not guessed
    found = np.isfinite(d.corners_px[:, 0])
    assert found.sum() >= 12
    assert errors(d, boards[0].corners_px())[found].max() < 0.15
    assert out["stationary"].status == FrameStatus.OK


def test_occluder_without_history_never_misnumbers(radiance, boards):
    d = detect_target(occluded(radiance, boards, corner=19), MOVING, MOVING.roi)
    assert d.status in (FrameStatus.PARTIAL, FrameStatus.MISSING)
    found = np.isfinite(d.corners_px[:, 0])
    assert not found[19]
    if found.any():
        assert errors(d, boards[0].corners_px())[found].max() < 0.15


def test_board_drifting_out_of_the_frame_keeps_its_numbering():
    """The board drifts 10 px a frame across the left edge: its visible corners keep their indices."""
    base = two_board_scene()[0].H_px_sq
    spec = TargetSpec("moving", 5, 4, 31.75, roi=(0, 800, 400, 1200))
    tracker = Tracker([spec], SHAPE)
    for i, x in enumerate(range(-960, -1071, -10)):
        board = SynthBoard(np.array([[1, 0, float(x)], [0, 1, 0], [0, 0, 1]]) @ base)
        img = to_uint8(cv2.GaussianBlur(render_radiance(SHAPE, [board], ss_edge=12), (0, 0), 0.7))
        d = tracker.detect(img)["moving"]
        truth = board.corners_px()
        if i == 0:
            assert d.status == FrameStatus.OK
        found = np.isfinite(d.corners_px[:, 0])
        assert not found[truth[:, 0] < 1.0].any()              # nothing outside the frame
        if found.any():
            assert errors(d, truth)[found].max() < 0.15, (x, errors(d, truth)[found].max())
    assert (truth[:, 0] < 0).sum() >= 4                         # the first column has left
    assert d.status == FrameStatus.PARTIAL and found.sum() >= 8


def test_fresh_detection_of_a_cropped_board_is_missing_not_misnumbered(radiance, boards):
    truth = boards[0].corners_px()
    x_cut = int(truth[:, 0].min() + 17)                    # cut through the first column
    img = to_uint8(radiance, noise_dn=2.0)[:, x_cut:]
    d = detect_target(img, MOVING, box_around(truth - [x_cut, 0], 80, img.shape))
    found = np.isfinite(d.corners_px[:, 0])
    assert d.status == FrameStatus.MISSING or errors(d, truth - [x_cut, 0])[found].max() < 0.15


def textured_background(seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.uniform(0.15, 0.8, (SHAPE[0] // 16, SHAPE[1] // 16)).astype(np.float32)
    return cv2.resize(small, (SHAPE[1], SHAPE[0]), interpolation=cv2.INTER_CUBIC)


@pytest.mark.parametrize("kind", ["textured", "black", "saturated"])
def test_frames_without_boards_are_missing_and_fast(radiance, kind):
    img = {"textured": to_uint8(textured_background(), noise_dn=2.0),
           "black": np.zeros(SHAPE, np.uint8),
           "saturated": np.full(SHAPE, 255, np.uint8)}[kind]
    tracker = primed_tracker(radiance)
    t0 = time.perf_counter()
    out = tracker.detect(img)
    elapsed_s = time.perf_counter() - t0
    assert all(d.status == FrameStatus.MISSING for d in out.values())
    assert all(np.isnan(d.corners_px).all() for d in out.values())
    assert elapsed_s < 3.0     # a regression guard (classic detector: minutes); figures: benchmark
    again = tracker.detect(to_uint8(radiance, noise_dn=2.0))
    assert all(d.status == FrameStatus.OK for d in again.values())


def test_simulator_frames_tracked_with_correct_indices():
    """The project's simulator (ray-cast, distortion, shimmer, noise): both boards every frame."""

    scn = make_scenario("table4-x", captures=2, frames_per_capture=2, noise="default", seed=1)
    specs = [TargetSpec(n, b.cols, b.rows, b.square_mm, scn.rois[n], scn.roles[n])
             for n, b in scn.boards.items()]
    tracker = Tracker(specs, (scn.height, scn.width))
    for c in range(scn.n_captures):
        for f in range(scn.frames_per_capture):
            out = tracker.detect(scn.render(c, f))
            for name in scn.boards:
                assert out[name].status == FrameStatus.OK
                err = errors(out[name], scn.true_corners_px(c, name))
                assert err.max() < 0.15, (c, f, name, err.max())   # shimmer included
