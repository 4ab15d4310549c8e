"""Archives as a user has them: `hivbdm simulate` writes no setting taken from the truth, ROIs
drawn on the reference capture only, and calibration photographs; weak calibrations say so."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.acquisition import CALIBRATION_WEAK, calibrate_at_import, import_archive
from pipeline.core import DEFAULT_MOUNTING
from pipeline.estimation._calibrate import WEAK_SIGMA_FLOOR
from pipeline.simulation import burst_tilt_sigma_deg, make_scenario, write_archive
from stores import CampaignStore
from tests.conftest import BLIND_SEED, run_cli

# Every key path a blind table4 archive's campaign.yaml may hold: what a user knows without the
# simulator (sensor plugins, image size, burst, nominal mounting, boards and hand-drawn ROIs).
BLIND_PATHS = {
    "name", "camera.plugin", "camera.width", "camera.height", "camera.burst.frames",
    "camera.burst.fps", "tilt.plugin", "tilt.mounting", "lvdt.plugin", "reference_capture",
    *(f"targets.{t}.{k}" for t in ("moving", "stationary")
      for k in ("cols", "rows", "square_mm", "role", "roi")),
}
ORACLE_PATHS = {"camera.intrinsics", "camera.intrinsics_sigma", "tilt.sigma_deg",
                "processing.slow_shimmer_ratio"}


def key_paths(tree: dict, prefix: str = "") -> set[str]:
    """Dotted paths of every leaf of a YAML mapping (lists are leaves)."""
    paths = set()
    for key, value in tree.items():
        path = f"{prefix}{key}"
        paths |= key_paths(value, path + ".") if isinstance(value, dict) else {path}
    return paths


def holds(paths: set[str], key: str) -> bool:
    """Whether ``key`` is a leaf of ``paths`` or a mapping above some."""
    return any(p == key or p.startswith(key + ".") for p in paths)


def test_a_simulated_archive_carries_no_oracle_key(blind_archive):
    campaign = yaml.safe_load((blind_archive / "campaign.yaml").read_text())
    paths = key_paths(campaign)
    assert paths == BLIND_PATHS, paths ^ BLIND_PATHS
    assert not [o for o in ORACLE_PATHS if holds(paths, o)]
    assert campaign["tilt"]["mounting"] == DEFAULT_MOUNTING.tolist()   # the nominal mounting
    views = sorted(p.name for p in (blind_archive / "calibration").iterdir())
    assert views == [f"view_{k:03d}.png" for k in range(12)]


def test_oracle_archive_carries_the_true_settings(tmp_path):
    from pipeline.cli import main

    out = tmp_path / "o"
    assert main(["simulate", "table4-x", "--captures", "2", "--frames", "1", "--seed",
                 str(BLIND_SEED), "--oracle", "--out", str(out)]) == 0
    scn = make_scenario("table4-x", captures=2, frames_per_capture=1, seed=BLIND_SEED)
    campaign = yaml.safe_load((out / "campaign.yaml").read_text())
    assert all(holds(key_paths(campaign), o) for o in ORACLE_PATHS)
    assert campaign["camera"]["intrinsics"]["fx"] == pytest.approx(scn.intrinsics_config.fx)
    assert campaign["tilt"]["sigma_deg"] == burst_tilt_sigma_deg(scn.noise, 2.0)
    assert campaign["processing"]["slow_shimmer_ratio"] == scn.noise.slow_shimmer_ratio
    assert not (out / "calibration").exists()
    assert write_archive(scn, tmp_path / "w", oracle=True, calibration_views=0).is_dir()


def test_blind_rois_do_not_depend_on_later_captures(blind_archive):
    """A user draws the ROIs on the reference capture: 3 or 60 captures, same boxes; the oracle's
    boxes cover where the boards will go, so they grow with the campaign."""
    few = make_scenario("longterm-6d", captures=3, frames_per_capture=1, seed=BLIND_SEED)
    many = make_scenario("longterm-6d", captures=60, frames_per_capture=1, seed=BLIND_SEED)
    assert few.campaign_dict()["targets"] == many.campaign_dict()["targets"]
    assert few.campaign_dict(oracle=True)["targets"] != many.campaign_dict(oracle=True)["targets"]
    t3 = make_scenario("table4-x", captures=3, frames_per_capture=1, seed=BLIND_SEED)
    t6 = make_scenario("table4-x", captures=6, frames_per_capture=1, seed=BLIND_SEED)
    written = yaml.safe_load((blind_archive / "campaign.yaml").read_text())["targets"]
    assert written == t3.campaign_dict()["targets"] == t6.campaign_dict()["targets"]
    for name in ("moving", "stationary"):                 # the box still holds every capture's board
        x0, y0, x1, y1 = written[name]["roi"]
        for c in range(t6.n_captures):
            uv = t6.true_corners_px(c, name)
            assert (uv[:, 0] > x0).all() and (uv[:, 0] < x1).all()
            assert (uv[:, 1] > y0).all() and (uv[:, 1] < y1).all()


# ---- weak and unusable calibrations, from the blind archive's rendered views --------------

def _archive_with_views(blind_archive: Path, root: Path, images) -> Path:
    """A copy of the blind archive whose calibration/ holds ``images`` (arrays or paths)."""
    shutil.copytree(blind_archive, root, ignore=shutil.ignore_patterns("calibration"))
    (root / "calibration").mkdir()
    for k, image in enumerate(images):
        path = root / "calibration" / f"photo_{k:02d}.png"
        if isinstance(image, Path):
            shutil.copy(image, path)
        else:
            cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    return root


def _views(blind_archive: Path) -> list[Path]:
    return sorted((blind_archive / "calibration").glob("view_*.png"))


def _read(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _zoomed(image: np.ndarray, scale: float) -> np.ndarray:
    """The photograph through a lens of ``scale`` x the focal length (about the frame centre)."""
    h, w = image.shape
    M = np.array([[scale, 0, (1 - scale) * w / 2], [0, scale, (1 - scale) * h / 2]])
    return cv2.warpAffine(image, M, (w, h), borderMode=cv2.BORDER_REPLICATE)


def _wavy(image: np.ndarray, amplitude_px: float) -> np.ndarray:
    """The photograph of a board that is not flat (a smooth 2 px wave across the sheet)."""
    h, w = image.shape
    x, y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(image, x + amplitude_px * np.sin(2 * np.pi * y / 500),
                     y + amplitude_px * np.sin(2 * np.pi * x / 600), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


SHIFTS_PX = [(dy, dx) for dy in (-300, 0, 300) for dx in (-400, 400)] + [(-300, 0), (300, 0)]
WEAK_CASES = {
    "views": lambda views: views[0:9:2],                     # 5 photographs: corners, centre
    "rms": lambda views: [_wavy(_read(p), 2.0) for p in views[:8]],      # a wavy board
    "coverage": lambda views: [_zoomed(_read(p), 0.5) for p in views[:8]],   # small, centred
    "tilt": lambda views: [np.roll(_read(views[4]), s, axis=(0, 1))      # one attitude, moved
                           for s in SHIFTS_PX],
}


PHRASES = {"views": "5 usable images (need 8)", "rms": "px (over 1 px)",
           "coverage": "of the frame (need 25%)", "tilt": "deg apart (need 10)"}


@pytest.mark.parametrize("kind", ["views", "rms", "coverage", "tilt"])
def test_a_weak_calibration_says_what_to_do_and_inflates_its_sigmas(blind_archive, tmp_path, kind):
    images = WEAK_CASES[kind](_views(blind_archive))
    root = _archive_with_views(blind_archive, tmp_path / kind, images)
    done = calibrate_at_import(root, (root / "campaign.yaml").read_text())
    assert done.weak.startswith("calibration weak: ") and PHRASES[kind] in done.weak
    assert "\n" not in done.weak and "photograph the board 8 or more times" in done.weak
    others = set(PHRASES) - {kind}
    assert not any(PHRASES[o] in done.weak for o in others), done.weak   # only this problem
    own = done.calibration                               # what OpenCV said
    stored = yaml.safe_load(done.campaign_yaml)["camera"]["intrinsics_sigma"]
    fx = yaml.safe_load(done.campaign_yaml)["camera"]["intrinsics"]["fx"]
    for key in ("fx", "cx", "k1"):
        assert stored[key] >= 3 * own.sigma[key] - 1e-12, key      # inflated, never the raw one
    assert stored["fx"] >= WEAK_SIGMA_FLOOR[kind]["fx"] * fx
    if kind == "tilt":      # one attitude: f is undetermined, the floor covers how far off it is
        true_fx = make_scenario("table4-x", captures=1, seed=BLIND_SEED).intrinsics_true.fx
        assert abs(fx - true_fx) < 2 * stored["fx"]


def test_a_weak_calibration_is_an_event_and_a_note_in_every_method_s_results(
        blind_archive, tmp_path):
    from pipeline.processing._steps import (
        assemble,
        detect_frames,
        open_run,
        solve_method,
        store_result,
    )

    root = _archive_with_views(blind_archive, tmp_path / "few", _views(blind_archive)[0:9:2])
    store = CampaignStore.create(str(tmp_path / "s.zarr"),
                                 campaign_yaml=(root / "campaign.yaml").read_text())
    report = import_archive(root, store)
    warning = report.summary().splitlines()[-1]
    assert warning.startswith("WARNING: calibration weak: 5 usable images (need 8)")
    events = store.events("import", CALIBRATION_WEAK)
    assert [e["message"] for e in events] == [report.calibration_weak]
    run = open_run(str(tmp_path / "s.zarr"))
    detect_frames(run.store, run.campaign, run.pending)
    assembled = assemble(run.store, run.campaign)
    for method in ("target", "graph"):
        result = solve_method(method, assembled, run.campaign)
        store_result(run.store, method, result, assembled, run.campaign_yaml, run.campaign)
        notes = run.store.read_results(method).attrs["notes"]
        assert report.calibration_weak in notes.splitlines(), method


def test_an_unusable_calibration_folder_is_exit_2_with_one_line(blind_archive, tmp_path):
    root = _archive_with_views(blind_archive, tmp_path / "two", _views(blind_archive)[:2])
    (root / "calibration" / "notes.png").write_text("not an image")
    done = run_cli("import", str(root), "--store", str(tmp_path / "s.zarr"))
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert "calibration failed: board 5x4 found in 2 of 3 images" in lines[0]
    assert str(root / "calibration") in lines[0] and "camera.intrinsics" in lines[0]


def test_the_calibration_board_is_configurable():
    from dataclasses import replace

    from pipeline.acquisition._archive import calibration_board
    from pipeline.config import parse_campaign
    from pipeline.core import Board

    scn = make_scenario("table4-x", captures=1, frames_per_capture=1, seed=BLIND_SEED)
    oracle = scn.campaign_dict(oracle=True)
    assert calibration_board(oracle) == (5, 4, 31.75)                   # the moving target's
    big = replace(scn, calibration_board=Board(9, 6, 25.0))
    campaign = big.campaign_dict(oracle=True)
    assert campaign["camera"]["calibration_board"] == {"cols": 9, "rows": 6, "square_mm": 25.0}
    assert calibration_board(campaign) == (9, 6, 25.0)
    assert np.ptp(big.calibration_corners_px(0), axis=0).min() > 0      # renders the 9x6 board
    campaign["targets"]["stationary"]["square_mm"] = 40.0
    campaign["camera"]["calibration_board"] = "stationary"
    assert calibration_board(campaign) == (5, 4, 40.0)
    parse_campaign(yaml.safe_dump(campaign), "c.yaml", validate_plugins=False)
    campaign["camera"]["calibration_board"] = "wall"
    with pytest.raises(ValueError, match=r"camera.calibration_board: 'wall' is not a target"):
        parse_campaign(yaml.safe_dump(campaign), "c.yaml", validate_plugins=False)
