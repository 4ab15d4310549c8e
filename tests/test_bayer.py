"""Colour cameras: the simulator's Bayer mosaics, the detector's luminance, corners on mosaics."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.core import COLOR_FILTERS, FrameStatus
from pipeline.detection import LUMINANCE_METHODS, TargetSpec, detect_target, luminance
from pipeline.detection._board import outer_ring_alternates
from pipeline.detection._mosaic import CV_BAYER, estimate_gains, site_offsets
from pipeline.simulation import (
    BLACK,
    INK_RGB,
    PAPER_RGB,
    RESPONSE_RGB,
    WHITE,
    SynthBoard,
    expose,
    get_profile,
    make_scenario,
    mosaic,
    pose_homography,
    render_radiance,
)
from pipeline.simulation._cfa import site_channels

ROOT = Path(__file__).resolve().parents[1]
PATTERNS = [p for p in COLOR_FILTERS.values() if p is not None]


def sha16(image: np.ndarray) -> str:
    return hashlib.sha256(image.tobytes()).hexdigest()[:16]


@pytest.fixture(scope="module")
def clean_pair():
    """The same clean frame from a mono and an RGGB camera."""
    kw = {"captures": 1, "frames_per_capture": 1, "noise": "clean"}
    mono = make_scenario("table2-x", **kw)
    rggb = make_scenario("table2-x", color="bayer_rg", **kw)
    return mono, mono.render(0, 0), rggb, rggb.render(0, 0)


def test_luminance_of_a_mono_frame_is_the_frame_itself():
    frame = np.arange(64, dtype=np.uint8).reshape(8, 8)
    assert luminance(frame, None) is frame
    for method in LUMINANCE_METHODS:
        out = luminance(frame, "RGGB", method)
        assert out.shape == frame.shape and out.dtype == frame.dtype
    with pytest.raises(ValueError, match="RGGB"):
        luminance(frame, "RGBG")


def test_pattern_names_put_red_where_they_say():
    """Only the R sites lit: "RGGB" has them at (0, 0), "BGGR" at (1, 1), for our tables and
    for OpenCV's (whose BayerBG is our RGGB)."""
    for pattern, red_at in (("RGGB", (0, 0)), ("BGGR", (1, 1)), ("GRBG", (0, 1)), ("GBRG", (1, 0))):
        assert site_offsets(pattern, "R") == [red_at]
        assert site_channels((2, 2), pattern)[red_at] == 0
        lit = np.zeros((16, 16), np.uint8)
        lit[red_at[0]::2, red_at[1]::2] = 200
        bgr = cv2.cvtColor(lit, getattr(cv2, f"COLOR_Bayer{CV_BAYER[pattern]}2BGR"))
        assert bgr[6:10, 6:10, 2].min() == 200 and bgr[6:10, 6:10, :2].max() == 0
    lit = np.zeros((16, 16), np.uint8)
    lit[0::2, 0::2] = 200                                    # R of RGGB = B of BGGR
    assert cv2.cvtColor(lit, getattr(cv2, f"COLOR_Bayer{CV_BAYER['BGGR']}2BGR"))[8, 8, 0] == 200


def test_a_mosaic_of_white_paper_has_the_channel_responses():
    grey = np.full((32, 40), WHITE, np.float32)
    for pattern in PATTERNS:
        raw = mosaic(grey, pattern)
        for channel in "RGB":
            k = "RGB".index(channel)
            for dy, dx in site_offsets(pattern, channel):
                assert np.allclose(raw[dy::2, dx::2], PAPER_RGB[k] * RESPONSE_RGB[k])
        # balancing by the gains estimated from the image makes it flat (the right sites)
        flat = luminance(np.rint(raw * 200).astype(np.uint8), pattern, "balanced")
        assert np.ptp(flat) <= 1
        assert np.allclose(estimate_gains(np.rint(raw * 200).astype(np.uint8), pattern)[
            pattern.index("R")], PAPER_RGB[0] * RESPONSE_RGB[0] / WHITE, atol=0.01)


def test_colour_render_is_a_mosaic_with_the_response_ratios(clean_pair):
    mono, mono_img, rggb, raw = clean_pair
    assert raw.shape == mono_img.shape and raw.dtype == mono_img.dtype
    assert rggb.campaign_dict()["camera"]["color"] == "bayer_rg"
    assert "color" not in mono.campaign_dict()["camera"]
    # green sites see exactly the mono camera
    assert np.array_equal(raw[0::2, 1::2], mono_img[0::2, 1::2])
    assert np.array_equal(raw[1::2, 0::2], mono_img[1::2, 0::2])
    # on white paper (the brightest green cells), R / G and B / G are the response ratios
    offset = rggb.noise.black_dn
    r, g, b = (raw[0::2, 0::2].astype(float) - offset, raw[0::2, 1::2].astype(float) - offset,
               raw[1::2, 1::2].astype(float) - offset)
    white = g >= g.max() - 1
    assert white.sum() > 1000
    for ch, k in ((r, 0), (b, 2)):
        expected = (PAPER_RGB[k] * RESPONSE_RGB[k]) / (PAPER_RGB[1] * RESPONSE_RGB[1])
        assert np.median(ch[white] / g[white]) == pytest.approx(expected, abs=0.01)
    # black ink: the ink's colours through the same responses
    ink = (g <= np.percentile(g, 0.5)) & (g > 0)
    assert np.median(r[ink]) == pytest.approx(
        rggb.noise.white_dn * INK_RGB[0] * RESPONSE_RGB[0] / WHITE, abs=1.0)
    # calibration photographs are mosaics too
    assert not np.array_equal(rggb.render_calibration(0), mono.render_calibration(0))
    with pytest.raises(ValueError, match="bayer_rg"):
        make_scenario("table2-x", captures=1, color="rgb")


def corner_rms(image, scn, name="moving") -> float:
    b = scn.boards[name]
    det = detect_target(image, TargetSpec(name, b.cols, b.rows, b.square_mm), scn.rois[name])
    assert det.usable
    return float(np.sqrt(np.mean(np.sum((det.corners_px - scn.true_corners_px(0, name)) ** 2, 1))))


def test_corners_on_a_bayer_render_are_within_a_hundredth_of_a_pixel(clean_pair):
    """0.01 px RMS: what mono reaches; a wrong pattern or a half-pixel shift is well outside."""
    mono, mono_img, rggb, raw = clean_pair
    assert corner_rms(mono_img, mono) < 0.01
    assert corner_rms(luminance(raw, rggb.color_filter), rggb) < 0.01
    assert corner_rms(luminance(raw, "GRBG", "bilinear"), rggb) > 0.015      # wrong pattern
    lum = luminance(raw, "RGGB").astype(np.float32)
    half = cv2.warpAffine(lum, np.float32([[1, 0, 0.5], [0, 1, 0]]), lum.shape[::-1],
                          flags=cv2.INTER_LINEAR)
    assert corner_rms(np.rint(half).astype(np.uint8), rggb) > 0.4            # half-pixel shift


def steep_board(phase_px=(0.25, 0.75)):
    """benchmarks/bayer.py's scene 39: the 5×4 board rolled 30° and yawed 10°, lens blur 0.7 px,
    in a 320 px window, noise-free; (reflectance, its true homography, true corners)."""
    crop = 320
    H = pose_homography((1100 + phase_px[0], 1000 + phase_px[1]), roll_deg=30.0, yaw_deg=10.0)
    H = np.array([[1, 0, 160 - 1100], [0, 1, 160 - 1000], [0, 0, 1.0]]) @ H
    board = SynthBoard(H)
    grey = render_radiance((crop, crop), [board], black=BLACK, white=WHITE, background=0.35)
    return cv2.GaussianBlur(grey, (0, 0), 0.7, borderType=cv2.BORDER_REPLICATE), H, board.corners_px()


def test_a_grid_shifted_onto_the_board_edge_is_never_returned():
    """On this RGGB mosaic fast SB returns a grid transposed and shifted by a row (one side on
    the board's edge, ~140 px off), which the homography check cannot see: the outer-ring check
    rejects it and SB's slow mode then finds the board, every corner at its own index."""
    grey, _, truth = steep_board()
    clean = replace(get_profile("default"), shot_noise=False, read_noise_e=0.0)
    raw = expose(mosaic(grey, "RGGB"), np.ones_like(grey, np.float32), clean,
                 np.random.default_rng(39))
    det = detect_target(luminance(raw, "RGGB"), TargetSpec("board", 5, 4, 31.75), (0, 0, 320, 320))
    assert det.status == FrameStatus.OK
    assert np.max(np.linalg.norm(det.corners_px - truth, axis=1)) < 0.05


def test_the_outer_ring_is_checked_on_every_side():
    """The true grid's outer squares alternate; the same grid shifted by a row or a column, in
    either direction, has one side on the white margin."""
    grey, H, _ = steep_board()
    image = np.rint(grey * 255 / WHITE).clip(0, 255).astype(np.uint8)
    assert outer_ring_alternates(image, H, 5, 4)
    for shift in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        shifted = H @ np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1.0]])
        assert not outer_ring_alternates(image, shifted, 5, 4), shift


# (scenario table4-x, 2 captures × 2 frames, seed 3): render(1, 1) and render_calibration(2),
# checksums of the mono renders taken before colour cameras were added (the calibration views'
# since they are rendered at one sample per pixel, issue 10). OpenCV's float arithmetic is
# deterministic on one build; a new OpenCV or CPU may change the last bits.
MONO_SHA = {("clean", "render"): "ca4e85464acdb845", ("clean", "calibration"): "6323b6db817eb2b7",
            ("default", "render"): "846196b3e71d3e14", ("default", "calibration"): "cd787fa2acf566b7"}


@pytest.mark.parametrize("noise", ["clean", "default"])
def test_mono_renders_are_unchanged(noise):
    scn = make_scenario("table4-x", captures=2, frames_per_capture=2, noise=noise, seed=3)
    explicit = make_scenario("table4-x", captures=2, frames_per_capture=2, noise=noise, seed=3,
                             color="mono")
    frame = scn.render(1, 1)
    assert np.array_equal(frame, explicit.render(1, 1))
    assert sha16(frame) == MONO_SHA[(noise, "render")]
    assert sha16(scn.render_calibration(2)) == MONO_SHA[(noise, "calibration")]


def test_bayer_benchmark_quick_runs():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bayer.py"), "--quick"],
                         check=False, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("| mono |") == 4
    assert "| balanced |" in out.stdout
