"""The detector's systematic error on noise-free renders, and the floor that carries what remains.

Renders: the presets' target board (5×4, 31.75 mm squares at 9.75 m, ~34 px) ray cast by the
simulator's renderer, no shimmer, no noise, the `default` blur, quantised to 8 bits, at 3×3
sub-pixel phases. benchmarks/detector_systematics.py measured the refiner at 0.0011–0.0014 px
RMS on the presets' boards there (the band-TLS fit before it: 0.0040–0.0044 px; SB ACCURACY
0.018–0.019 px) and its locking at ≤ 0.0002 px; the bounds below are 2× and 5× those.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.core import project_points
from pipeline.detection import affine_basis, corner_floor_px, square_px_of, systematic_floor_px
from pipeline.detection._refine import refine_grid
from pipeline.simulation import WHITE, get_profile, make_scenario
from pipeline.simulation._render import BoardInView, board_box_px, render_board_patch

ROOT = Path(__file__).resolve().parents[1]
RMS_BOUND_PX = 0.003        # measured ≤ 0.0015 px
LOCKING_BOUND_PX = 0.001    # first harmonic of error vs sub-pixel phase; measured ≤ 0.0002 px


@pytest.fixture(scope="module")
def phase_frames():
    """(8-bit frame, SB's fast corners (4, 5, 2) in canonical order, true corners (20, 2)) × 9."""
    scn = make_scenario("table4-x", captures=1, frames_per_capture=1, noise="clean")
    board, intr = scn.boards["moving"], scn.intrinsics_true
    R, t0 = scn.board_pose(0, "moving")
    profile = get_profile("default")
    frames = []
    for px in (0.0, 1 / 3, 2 / 3):
        for py in (0.0, 1 / 3, 2 / 3):
            t = t0 + t0[2] * np.array([px / intr.fx, py / intr.fy, 0.0])
            view = BoardInView(board, R, t, 25.0)
            x0, y0, x1, y1 = box = board_box_px(view, intr, 10**5, 10**5, 15)
            refl = render_board_patch(view, intr, box, np.full((y1, x1), 0.35, np.float32), 4)
            refl = cv2.GaussianBlur(refl, (0, 0), profile.blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
            img = np.clip(np.rint(refl / WHITE * profile.white_dn + profile.black_dn), 0, 255).astype(np.uint8)
            truth = project_points(board.points_mm, R, t, intr) - [x0, y0]
            ok, c = cv2.findChessboardCornersSB(img, (5, 4), flags=0)
            assert ok
            c = c.reshape(-1, 2).astype(float)
            c = c[np.argmin(np.linalg.norm(truth[:, None] - c[None], axis=2), axis=1)]
            frames.append((img, c.reshape(4, 5, 2), truth))
    return frames


def errors(frames, refiner) -> tuple[np.ndarray, np.ndarray]:
    """Corner errors (9, 20, 2) of ``refiner(image, grid) -> (20, 2)`` and the true corners."""
    err = np.array([refiner(img, grid) - truth for img, grid, truth in frames])
    return err, np.array([truth for _, _, truth in frames])


def locking_px(err: np.ndarray, truth: np.ndarray) -> float:
    """Largest first-harmonic amplitude of the x (y) error against the x (y) sub-pixel phase."""
    amp = []
    for a in (0, 1):
        ph = 2 * np.pi * (truth[..., a] % 1.0).ravel()
        A = np.c_[np.cos(ph), np.sin(ph), np.ones_like(ph)]
        coef = np.linalg.lstsq(A, err[..., a].ravel(), rcond=None)[0]
        amp.append(np.hypot(coef[0], coef[1]))
    return float(max(amp))


def passes(err: np.ndarray, truth: np.ndarray) -> bool:
    rms = float(np.sqrt(np.mean(np.sum(err**2, axis=2))))
    return rms < RMS_BOUND_PX and locking_px(err, truth) < LOCKING_BOUND_PX


def test_refiner_has_no_pixel_locking_on_noise_free_renders(phase_frames):
    err, truth = errors(phase_frames, lambda img, g: refine_grid(img, g).reshape(-1, 2))
    rms = float(np.sqrt(np.mean(np.sum(err**2, axis=2))))
    assert rms < RMS_BOUND_PX, rms
    assert locking_px(err, truth) < LOCKING_BOUND_PX
    assert np.all(np.abs(err.mean(axis=(0, 1))) < 0.0005)          # no bias in x or y
    assert passes(err, truth)


@pytest.mark.parametrize("wrong", ["integer pixel", "SB's corners unrefined", "band TLS (before)",
                                   "gradient centroid"])
def test_a_wrong_refiner_fails_the_bound(phase_frames, wrong):
    def gradient_centroid(img, grid):        # |∇I|²-weighted centroid of a 7×7 window
        gx = cv2.Sobel(img.astype(np.float32), cv2.CV_32F, 1, 0)
        gy = cv2.Sobel(img.astype(np.float32), cv2.CV_32F, 0, 1)
        w2 = gx**2 + gy**2
        out = []
        for x, y in grid.reshape(-1, 2):
            xi, yi = int(np.rint(x)), int(np.rint(y))
            w = w2[yi - 3:yi + 4, xi - 3:xi + 4]
            ys, xs = np.mgrid[yi - 3:yi + 4, xi - 3:xi + 4]
            out.append([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])
        return np.array(out)

    refiner = {"integer pixel": lambda img, g: np.rint(refine_grid(img, g).reshape(-1, 2)),
               "SB's corners unrefined": lambda img, g: g.reshape(-1, 2),
               "band TLS (before)": lambda img, g: refine_grid(img, g, edge_fit="tls").reshape(-1, 2),
               "gradient centroid": gradient_centroid}[wrong]
    assert not passes(*errors(phase_frames, refiner))


def test_floor_is_in_pixels_per_axis_and_carries_what_remains(phase_frames):
    err, truth = errors(phase_frames, lambda img, g: refine_grid(img, g).reshape(-1, 2))
    # the i.i.d.-equivalent sigma of the errors in the board's 4 linear modes, per frame
    modes = [np.sum((e.reshape(-1) @ affine_basis(t)[:, 2:]) ** 2) / 4 for e, t in zip(err, truth)]
    measured = float(np.sqrt(np.mean(modes)))
    floor = systematic_floor_px(33.8)
    assert measured <= floor <= 5 * measured            # carries it, without inflating it
    assert floor == pytest.approx(0.002, rel=0.3)        # px, not mm, not ppm
    # in depth at 9.75 m: an i.i.d. corner sigma σ moves the board scale by σ / (px/sq · √Σr²)
    depth_mm = floor / (33.8 * np.sqrt(65.0)) * 9750.0
    assert 0.02 < depth_mm < 0.2
    assert systematic_floor_px(68.0) < floor < systematic_floor_px(12.0)     # smaller squares: worse
    assert systematic_floor_px(33.8, bit_depth=12) < floor
    assert np.isnan(systematic_floor_px(float("nan"))) and np.isnan(systematic_floor_px(0.0))
    with pytest.raises(ValueError, match="bit_depth"):
        systematic_floor_px(33.8, bit_depth=6)
    # what the processing calls: per board, from its own corners (a few missing is fine)
    corners = truth[:2].copy()
    corners[1, :3] = np.nan
    assert square_px_of(corners) == pytest.approx([33.8, 33.8], rel=0.01)
    assert corner_floor_px(corners) == pytest.approx([floor, floor], rel=0.01)
    assert np.isnan(corner_floor_px(np.full((20, 2), np.nan)))


def test_benchmark_quick_runs():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "detector_systematics.py"), "--quick"],
                         check=False, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    rows = {}
    for line in out.stdout.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 13 and cells[0] == "preset pose":
            rows[cells[3]] = float(cells[4])
    assert set(rows) == {"ours", "ours before (band TLS)", "SB ACCURACY", "cornerSubPix"}
    assert rows["ours"] < rows["ours before (band TLS)"] < rows["SB ACCURACY"]
    assert "The floor carried in the corner sigma" in out.stdout
