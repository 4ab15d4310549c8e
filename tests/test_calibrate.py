"""Zhang calibration on OpenCV's real left*.jpg photographs vs the reference in
tests/data/opencv-left/README.md (the photographs and their licence live beside it)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.acquisition import import_archive
from pipeline.config import parse_campaign
from pipeline.core import Intrinsics, board_points_mm, project_points, rot_x, rot_y
from pipeline.estimation import calibrate_corners, calibrate_images
from pipeline.simulation import make_scenario
from stores import CampaignStore

DATA = Path(__file__).parent / "data" / "opencv-left"
# README reference (OpenCV 5.1, classic detector + cornerSubPix 11x11, default flags)
REF = {"rms": 0.409, "fx": 536.07, "fy": 536.02, "cx": 342.37, "cy": 235.54,
       "dist": (-0.2651, -0.0467, 0.0018, -0.0003, 0.2523)}


def test_the_opencv_left_photographs_are_all_there():
    # the repository carries them (no skip): a missing or truncated copy fails here, by name
    names = sorted(p.name for p in DATA.glob("left*.jpg"))
    assert names == [f"left{k:02d}.jpg" for k in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 15)]
    assert (DATA / "LICENSE").is_file() and (DATA / "README.md").is_file()


def test_calibrates_the_opencv_left_images_like_the_reference():
    cal = calibrate_images(DATA, 9, 6, release=False)        # the reference's flat board
    assert len(cal.used) == 13 and not cal.rejected
    intr = cal.intrinsics
    # Same detector and model as the reference, so the figures should agree to rounding;
    # 2 px allows another OpenCV build's sub-pixel refinement, still 10x below what a wrong
    # pattern size, a transposed board or swapped axes would give (tens of pixels).
    for key in ("fx", "fy", "cx", "cy"):
        assert getattr(intr, key) == pytest.approx(REF[key], abs=2.0), key
    assert cal.rms_px <= REF["rms"] + 0.01
    np.testing.assert_allclose(intr.dist[:2], REF["dist"][:2], atol=0.02)
    # the standard deviations are real and small next to the values (13 views)
    assert 0 < cal.sigma["fx"] < 5 and 0 < cal.sigma["cx"] < 5 and not cal.board_released


def test_a_real_printed_board_is_released_and_moves_the_focal_length_within_its_sigmas():
    # The same 13 photographs with the board's shape free: the F-test keeps it (RMS 0.409 ->
    # 0.340 px, corners up to 0.03 squares out of plane: a printed sheet is not flat), and fx
    # moves by 2.7 px, within 3 sigma of the flat fit's and 1% of f: not a different camera.
    flat = calibrate_images(DATA, 9, 6, release=False)
    cal = calibrate_images(DATA, 9, 6)
    assert cal.board_released and 0.005 < cal.board_bow_mm < 0.1     # squares of 1 mm here
    assert cal.rms_px < flat.rms_px - 0.03
    df = abs(cal.intrinsics.fx - flat.intrinsics.fx)
    assert 0.5 < df < 3 * max(flat.sigma["fx"], cal.sigma["fx"]) and df < 0.01 * flat.intrinsics.fx
    assert cal.sigma["fx"] > 0 and cal.sigma["cx"] >= flat.sigma["cx"]


def test_recovers_known_intrinsics_from_synthetic_views():
    true = Intrinsics(1200.0, 1195.0, 640.0, 470.0, (-0.12, 0.05, 0.001, -0.0005, 0.0))
    pts = board_points_mm(9, 6, 25.0) - [100.0, 62.5, 0.0]
    rng = np.random.default_rng(0)
    views = []
    for k in range(12):
        R = rot_x(np.radians(rng.uniform(-30, 30))) @ rot_y(np.radians(rng.uniform(-30, 30)))
        t = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(450, 650)])
        views.append(project_points(pts, R, t, true) + rng.normal(0, 0.05, (len(pts), 2)))
    intr, sigma, rms = calibrate_corners(views, 9, 6, 25.0, (1280, 960))
    assert rms < 0.1
    for key in ("fx", "fy", "cx", "cy"):
        assert abs(getattr(intr, key) - getattr(true, key)) < 5 * sigma[key] + 0.5, key


def test_a_quadric_sheet_is_recovered_with_honest_sigmas():
    """Views of a sheet bowed 0.4 mm in x and twisted 0.2 mm (no sheet the flat model knows):
    the quadric fit finds the intrinsics within its sigmas and the sheet's heights, over 20
    noise draws its principal-point sigma is the scatter (within 35%), and the flat fit is
    biased by many of its own sigmas."""
    from pipeline.estimation._calibrate import _calibrate

    true = Intrinsics(2400.0, 2400.0, 640.0, 470.0, (-0.1, 0.05, 0.0005, -0.0005, 0.0))
    flat_pts = board_points_mm(9, 6, 25.0) - [100.0, 62.5, 0.0]
    u, v = (flat_pts[:, :2] / np.max(np.linalg.norm(flat_pts[:, :2], axis=1))).T
    pts = flat_pts + np.c_[0 * u, 0 * u, 0.4 * u**2 + 0.2 * u * v]
    rng = np.random.default_rng(3)
    poses = [(rot_x(np.radians(rng.uniform(-30, 30))) @ rot_y(np.radians(rng.uniform(-30, 30))),
              np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(900, 1200)]))
             for _ in range(10)]
    clean = [project_points(pts, R, t, true) for R, t in poses]

    def noisy(k):
        return [c + np.random.default_rng([k, j]).normal(0, 0.05, c.shape)
                for j, c in enumerate(clean)]

    first = _calibrate(noisy(0), 9, 6, 25.0, (1280, 960), cv2.CALIB_FIX_K3)
    assert first.board_model == "quadric"       # and the free corners add nothing believable
    fits = [first, *(_calibrate(noisy(k), 9, 6, 25.0, (1280, 960), cv2.CALIB_FIX_K3,
                                release="quadric") for k in range(1, 20))]
    for key in ("fx", "fy", "cx", "cy"):
        assert abs(getattr(first.intrinsics, key) - getattr(true, key)) < 4 * first.sigma[key], key
    assert 0.25 < first.board_bow_mm < 0.6      # peak to valley over the corners, up to a plane
    cx = np.array([f.intrinsics.cx for f in fits])
    assert np.median([f.sigma["cx"] for f in fits]) == pytest.approx(cx.std(), rel=0.35)
    flat = _calibrate(noisy(0), 9, 6, 25.0, (1280, 960), cv2.CALIB_FIX_K3, release=False)
    assert abs(flat.intrinsics.fx - true.fx) > 4 * flat.sigma["fx"]


def test_import_calibrates_an_archive_without_intrinsics(blind_archive, tmp_path):
    """`hivbdm import` of an archive with calibration/ images and no camera.intrinsics (what
    `hivbdm simulate` writes by default) stores the calibration (values and sigmas) in the
    store's campaign YAML and says so; a sound calibration keeps its own sigmas, no warning."""
    import yaml

    from tests.conftest import BLIND_SEED

    scn = make_scenario("table4-x", captures=3, frames_per_capture=1, seed=BLIND_SEED)
    archive = blind_archive
    store = CampaignStore.create(str(tmp_path / "s.zarr"), campaign_yaml=(archive / "campaign.yaml").read_text())
    report = import_archive(archive, store)
    assert "calibrated from 12 images" in report.summary()
    assert report.calibration_weak == "" and "WARNING" not in report.summary()
    assert not store.events("import", "calibration_weak")
    camera = yaml.safe_load(store.campaign_yaml())["camera"]
    sigma, true = camera["intrinsics_sigma"], scn.intrinsics_true
    # the calibration's own sigmas: a few px on f and c for 12 views at 1-1.6 m (f ≈ 10400 px),
    # not the weak floor (1% of f = 104 px); 4 sigma + 0.5 px, far below a wrong square size
    # (f off by its ratio) or swapped axes
    for key in ("fx", "fy", "cx", "cy"):
        assert 0 < sigma[key] < 20, key
        assert abs(camera["intrinsics"][key] - getattr(true, key)) < 4 * sigma[key] + 0.5, key
    assert abs(camera["intrinsics"]["dist"][0] - true.dist[0]) < 4 * sigma["k1"] + 1e-3
    assert camera["intrinsics"]["dist"][4] == 0.0          # k3 fixed for the narrow lens
    campaign = parse_campaign(store.campaign_yaml(), "stored", validate_plugins=False)
    assert campaign.camera.intrinsics is not None and campaign.camera.intrinsics_sigma["fx"] == sigma["fx"]
    again = import_archive(archive, store)                 # idempotent: the stored YAML is kept
    assert again.calibration == "" and again.frames_added == 0


def test_a_bowed_calibration_sheet_is_released_and_no_longer_biases_the_focal_length(tmp_path):
    """The simulator's board-flatness source alone (seed 7: a bowed sheet) once biased the flat
    fit's fx by 213 px (10630 ± 25 against 10416.7, 8 sigma). Released as a quadric sheet, the
    calibration finds the truth within its sigmas; a flat sheet of the same seed stays flat."""
    import yaml

    from pipeline.acquisition._archive import calibrate_at_import, calibration_board
    from pipeline.estimation import calibration_problems
    from tests.conftest import run_cli

    true = make_scenario("table4-x", captures=1, frames_per_capture=1, seed=7).intrinsics_true
    fits = {}
    for errors in ("board-flatness", "none"):
        out = tmp_path / errors
        done = run_cli("simulate", "table4-x", "--captures", "1", "--frames", "1", "--seed", "7",
                       "--errors", errors, "--out", str(out))
        assert done.returncode == 0, done.stderr
        fits[errors] = calibrate_at_import(out, (out / "campaign.yaml").read_text())
    bowed, flat = fits["board-flatness"], fits["none"]
    assert bowed.calibration.board_released and not flat.calibration.board_released
    assert "board not flat" in bowed.message and "board not flat" not in flat.message
    assert not calibration_problems(bowed.calibration)
    camera = yaml.safe_load(bowed.campaign_yaml)["camera"]
    for key in ("fx", "fy", "cx", "cy"):
        sigma = camera["intrinsics_sigma"][key]
        assert abs(camera["intrinsics"][key] - getattr(true, key)) < 4 * sigma + 0.5, key
    assert abs(camera["intrinsics"]["fx"] - true.fx) < 30       # the flat fit was 213 px off
    # forcing the flat fit on the bowed sheet shows the bias the release removes
    folder = tmp_path / "board-flatness"
    board = calibration_board(yaml.safe_load((folder / "campaign.yaml").read_text()))
    forced = calibrate_images(folder / "calibration", *board, flags=cv2.CALIB_FIX_K3,
                              release=False)
    assert abs(forced.intrinsics.fx - true.fx) > 100
    # The simulator's bow is a smooth sheet: the quadric explains it, and the free corners add
    # nothing the F-test believes. Freeing every corner anyway trades the principal point
    # against the sheet's shape: its sigma grows several-fold on this narrow lens.
    assert bowed.calibration.board_model == "quadric"
    points = calibrate_images(folder / "calibration", *board, flags=cv2.CALIB_FIX_K3,
                              release="points")
    assert points.board_model == "points"
    assert points.sigma["cx"] > 2 * camera["intrinsics_sigma"]["cx"]
    assert camera["intrinsics_sigma"]["cx"] < 15 and camera["intrinsics_sigma"]["cy"] < 15


def test_calibration_models_benchmark_quick_runs():
    """benchmarks/calibration_models.py --quick: one seed, every board model in its table; the
    free corners' principal-point sigma is several times the quadric's (their trade-off)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "calibration_models.py"),
                          "--quick"], check=False, capture_output=True, text=True, timeout=600,
                         cwd=root)
    assert out.returncode == 0, out.stderr
    rows = {}
    for line in out.stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 9 and cells[0] in ("flat", "quadric", "every corner free", "chosen"):
            rows[cells[0]] = cells
    assert set(rows) == {"flat", "quadric", "every corner free", "chosen"}
    assert rows["quadric"][1] == "1/1" and rows["chosen"][2:] == rows["quadric"][2:]
    assert float(rows["every corner free"][3]) > 2 * float(rows["quadric"][3])     # sigma cx
    assert "aspect error, quadric" in out.stdout
