"""Detection: canonical corner order, accuracy, masking, tracking identity, lost targets, bursts."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.core import FrameStatus
from pipeline.detection import (
    TargetSpec,
    Tracker,
    average_burst,
    box_around,
    canonical_order,
    detect_target,
    fit_homography,
)
from pipeline.simulation import (
    SynthBoard,
    pose_homography,
    render_radiance,
    to_uint8,
    two_board_scene,
)

SHAPE = (1400, 2000)           # smaller than the camera's frame: fast, same board size
MOVING = TargetSpec("moving", 5, 4, 31.75, roi=(900, 800, 1300, 1200))
STATIONARY = TargetSpec("stationary", 5, 4, 31.75, roi=(1300, 860, 1700, 1260), role="stationary")
WRONG_INDEX_PX = 5.0           # a corner assigned to a neighbour's index is ≥ 30 px off


def frame(boards, *, noise_dn=2.0, blur_px=0.7, seed=0, shape=SHAPE):
    rad = render_radiance(shape, list(boards))
    if blur_px:
        rad = cv2.GaussianBlur(rad, (0, 0), blur_px)
    return to_uint8(rad, noise_dn=noise_dn, rng=np.random.default_rng(seed))


def corner_errors(det, truth):
    return np.linalg.norm(det.corners_px - truth, axis=1)


@pytest.fixture(scope="module")
def scene():
    boards = two_board_scene()
    return boards, frame(boards)


# --- canonical order -------------------------------------------------------------------------

def test_canonical_order_undoes_every_order_sb_may_return():
    truth = SynthBoard(pose_homography((600.0, 500.0), roll_deg=12.0)).corners_px()
    g = truth.reshape(4, 5, 2)
    for shuffled in (g[::-1, ::-1], g[:, ::-1], g[::-1, :], g):
        np.testing.assert_allclose(canonical_order(shuffled.reshape(-1, 2), 5, 4), truth)


def test_canonical_order_x_right_y_down_whatever_the_roll():
    for roll in (-40.0, -10.0, 0.0, 25.0, 44.0):
        truth = SynthBoard(pose_homography((600.0, 500.0), roll_deg=roll)).corners_px()
        c = canonical_order(truth[::-1].copy(), 5, 4).reshape(4, 5, 2)
        assert (c[:, -1, 0] - c[:, 0, 0] > 0).all(), roll     # cols direction to the right
        assert (c[-1, :, 1] - c[0, :, 1] > 0).all(), roll     # rows direction downward
        np.testing.assert_allclose(c.reshape(-1, 2), truth)


def test_square_pattern_transposed_grid_is_reordered():
    truth = SynthBoard(pose_homography((600.0, 500.0), cols=4, rows=4), cols=4, rows=4).corners_px()
    transposed = truth.reshape(4, 4, 2).transpose(1, 0, 2)[::-1]
    np.testing.assert_allclose(canonical_order(transposed.reshape(-1, 2), 4, 4), truth)


# --- one target in a window ------------------------------------------------------------------

def test_detect_target_subpixel_and_canonical(scene):
    (moving, _), img = scene
    truth = moving.corners_px()
    det = detect_target(img, MOVING, box_around(truth, 80, img.shape))
    assert det.status == FrameStatus.OK and det.n_found == 20
    err = corner_errors(det, truth)
    assert np.sqrt(np.mean(err**2)) < 0.02 and err.max() < 0.05
    assert 0 < det.residual_px < 0.05


def test_refinement_beats_sb_accuracy_flag(scene):
    (moving, _), img = scene
    truth = moving.corners_px()
    window = box_around(truth, 80, img.shape)
    refined = corner_errors(detect_target(img, MOVING, window), truth)
    sb_only = corner_errors(detect_target(img, MOVING, window, refine=False), truth)
    assert np.sqrt(np.mean(refined**2)) < np.sqrt(np.mean(sb_only**2))


def test_rotated_board_keeps_physical_numbering():
    for roll in (-30.0, 20.0):
        board = SynthBoard(pose_homography((1100.0, 1000.0), roll_deg=roll, yaw_deg=5.0))
        img = frame([board])
        det = detect_target(img, MOVING, box_around(board.corners_px(), 90, img.shape))
        assert det.status == FrameStatus.OK
        assert corner_errors(det, board.corners_px()).max() < 0.05


def test_cropped_input_same_numbering(scene):
    (moving, _), img = scene
    truth = moving.corners_px()
    x0, y0 = 850, 777
    crop = img[y0:, x0:]
    det = detect_target(crop, MOVING, box_around(truth - [x0, y0], 80, crop.shape))
    assert corner_errors(det, truth - [x0, y0]).max() < 0.05


def test_mask_finds_the_other_board_in_a_shared_window(scene):
    (moving, stationary), img = scene
    both = np.vstack([moving.corners_px(), stationary.corners_px()])
    window = box_around(both, 80, img.shape)
    mask = box_around(moving.corners_px(), 2.0 * 34, img.shape)
    det = detect_target(img, STATIONARY, window, mask_boxes=[mask])
    assert det.status == FrameStatus.OK
    assert corner_errors(det, stationary.corners_px()).max() < 0.05


def test_no_board_in_window_is_missing_nan(scene):
    _, img = scene
    det = detect_target(img, MOVING, (100, 100, 500, 500))
    assert det.status == FrameStatus.MISSING and np.isnan(det.corners_px).all()


@pytest.mark.parametrize("scale", [16, 256])            # Mono12 and Mono16 in uint16
def test_uint16_frames(scene, scale):
    (moving, _), img = scene
    window = box_around(moving.corners_px(), 80, img.shape)
    det = detect_target(img.astype(np.uint16) * scale, MOVING, window)
    assert det.status == FrameStatus.OK
    assert corner_errors(det, moving.corners_px()).max() < 0.05


def test_homography_fit_flags_a_displaced_corner():
    truth = SynthBoard(pose_homography((600.0, 500.0))).corners_px()
    bad = truth.copy()
    bad[7] += [1.5, -1.0]
    _, res = fit_homography(bad, 5, 4)
    assert res[7] > 1.0 and np.delete(res, 7).max() < 1e-3


# --- tracking two identical boards ---------------------------------------------------------

def test_tracker_tells_identical_boards_apart_by_roi_not_order(scene):
    (moving, stationary), img = scene
    for specs in ([MOVING, STATIONARY], [STATIONARY, MOVING]):
        out = Tracker(specs, img.shape).detect(img)
        assert corner_errors(out["moving"], moving.corners_px()).max() < 0.05
        assert corner_errors(out["stationary"], stationary.corners_px()).max() < 0.05


def test_tracker_follows_camera_motion_and_reacquires():
    tracker = Tracker([MOVING, STATIONARY], SHAPE)
    # drift, a jump beyond the wide window (full-frame search), a frame without boards, back
    shifts = [(0, 0), (6, -4), (40, 25), (-230, 160), None, (-226, 158)]
    for i, shift in enumerate(shifts):
        if shift is None:
            img = to_uint8(np.full(SHAPE, 0.45, np.float32), noise_dn=2.0)
            out = tracker.detect(img)
            assert all(d.status == FrameStatus.MISSING for d in out.values())
            assert all(np.isnan(d.corners_px).all() for d in out.values())   # never frozen
            continue
        moving, stationary = two_board_scene(shift)
        out = tracker.detect(frame([moving, stationary], seed=i))
        for name, board in (("moving", moving), ("stationary", stationary)):
            assert out[name].status == FrameStatus.OK, (i, name)
            assert corner_errors(out[name], board.corners_px()).max() < 0.05, (i, name)


def test_tracker_wrong_frame_shape_is_unreadable():
    out = Tracker([MOVING, STATIONARY], SHAPE).detect(np.zeros((10, 10), np.uint8))
    assert all(d.status == FrameStatus.UNREADABLE for d in out.values())


def test_identical_boards_without_rois_are_refused():
    with pytest.raises(ValueError, match="roi"):
        Tracker([TargetSpec("a", 5, 4, 31.75), TargetSpec("b", 5, 4, 31.75)], SHAPE)


def test_seeded_tracker_starts_from_the_given_corners():
    moving, stationary = two_board_scene((-230.0, 160.0))    # far outside both ROIs
    tracker = Tracker([MOVING, STATIONARY], SHAPE, wide_pad_px=40.0)
    tracker.seed("moving", moving.corners_px() + 3.0)
    tracker.seed("stationary", stationary.corners_px() - 3.0)
    out = tracker.detect(frame([moving, stationary]))
    assert out["moving"].window[0] < 900                      # searched where seeded, not the ROI
    assert corner_errors(out["moving"], moving.corners_px()).max() < 0.05


# --- burst averaging ---------------------------------------------------------------------------

def test_average_burst_rejects_outlier_frame_and_reports_sigma():
    rng = np.random.default_rng(3)
    truth = SynthBoard(pose_homography((600.0, 500.0))).corners_px()
    sigma = 0.03
    corners = truth[None] + rng.normal(0, sigma, (10, 20, 2))
    corners[4] += 0.4                                          # a frame off by 0.57 px
    status = np.full(10, FrameStatus.OK, dtype=np.int8)
    status[7] = FrameStatus.MISSING
    corners[7] = np.nan
    avg = average_burst(corners, status)
    assert avg.rejected.tolist() == [i == 4 for i in range(10)]
    assert avg.status[4] == FrameStatus.REJECTED and avg.status[7] == FrameStatus.MISSING
    assert avg.n_used == 8
    keep = [i for i in range(10) if i not in (4, 7)]
    np.testing.assert_allclose(avg.mean, corners[keep].mean(0))
    assert 0.7 < avg.sigma_px / (sigma / np.sqrt(8)) < 1.3


def test_average_burst_partial_frames_and_all_missing():
    truth = SynthBoard(pose_homography((600.0, 500.0))).corners_px()
    corners = np.repeat(truth[None], 4, axis=0)
    corners[0, 3] = np.nan
    corners[1:, 5] = np.nan
    corners[:, 9] = np.nan
    status = np.array([FrameStatus.PARTIAL] * 4, dtype=np.int8)
    avg = average_burst(corners, status)
    np.testing.assert_allclose(avg.mean[[3, 5]], truth[[3, 5]])
    assert np.isnan(avg.mean[9]).all() and avg.n_used == 4
    none = average_burst(np.full((3, 20, 2), np.nan), np.full(3, FrameStatus.MISSING))
    assert none.n_used == 0 and np.isnan(none.mean).all() and np.isnan(none.sigma_px)


def test_hidden_board_is_nan_while_the_other_keeps_its_identity():
    moving, stationary = two_board_scene()
    tracker = Tracker([MOVING, STATIONARY], SHAPE)
    tracker.detect(frame([moving, stationary]))
    covered = render_radiance(SHAPE, [moving, stationary])
    x0, y0, x1, y1 = box_around(moving.corners_px(), 70, SHAPE)
    covered[y0:y1, x0:x1] = 0.5                              # a tarpaulin over the moving board
    shifted = two_board_scene((8.0, -5.0))
    for boards, img in ((None, to_uint8(cv2.GaussianBlur(covered, (0, 0), 0.7))),
                        (shifted, frame(shifted, seed=4))):
        out = tracker.detect(img)
        if boards is None:
            assert out["moving"].status == FrameStatus.MISSING
            assert np.isnan(out["moving"].corners_px).all()
            assert corner_errors(out["stationary"], stationary.corners_px()).max() < 0.05
        else:
            for name, board in zip(("moving", "stationary"), boards):
                assert corner_errors(out[name], board.corners_px()).max() < 0.05, name
