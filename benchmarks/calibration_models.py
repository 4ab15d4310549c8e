"""The calibration's board model against the truth: flat, quadric sheet, every corner free.

What import does with a blind archive's `calibration/` folder (``write_archive``: 9 views at
1-1.6 m as in benchmarks/blind_accuracy.py, ``--views``; the moving target's sheet with its
printing anisotropy and bow, every site error on): ``calibrate_images`` with k3 fixed, once per
board model (``release=False``, ``"quadric"``, ``"points"``) and once as import chooses
(``None``: the F-tests). A truth-labelled check: the errors are against ``make_scenario(...).intrinsics_true``,
which no user has.

Printed per model, over the seeds: how often the F-tests chose it, the median |error| and median
sigma of cx, cy (px) and fx (px), the RMS of error/sigma per term (1 when the sigmas are honest),
and the aspect error (fx/fy - 1) against the sheet's printing anisotropy (sx - sy), both 1e-4:
photographed at nearly one roll a sheet printed long in x is a camera wide in x.

    python benchmarks/calibration_models.py [--quick] [--seeds N] [--preset P] [--views V]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.estimation import calibrate_images
from pipeline.simulation import make_scenario, write_archive

VIEWS = 9                    # as benchmarks/blind_accuracy.py's archives
MODELS = {"flat": False, "quadric": "quadric", "every corner free": "points", "chosen": None}
TERMS = ("fx", "fy", "cx", "cy")


def one_seed(preset: str, seed: int, work: Path, views: int) -> dict:
    """{model: (errors fx fy cx cy, sigmas, aspect error, board model)} and the anisotropy."""
    scn = make_scenario(preset, captures=1, frames_per_capture=1, seed=seed, noise="default",
                        errors="all")
    archive = write_archive(scn, work / f"{preset}-{seed}", calibration_views=views)
    folder = archive / "calibration"                  # what import calibrates from
    board = scn.calibration_board_or_default
    true = scn.intrinsics_true
    out = {}
    for name, release in MODELS.items():
        cal = calibrate_images(folder, board.cols, board.rows, board.square_mm,
                               flags=cv2.CALIB_FIX_K3, release=release)
        i = cal.intrinsics
        err = np.array([getattr(i, k) - getattr(true, k) for k in TERMS])
        sig = np.array([cal.sigma[k] for k in TERMS])
        out[name] = (err, sig, i.fx / i.fy - true.fx / true.fy, cal.board_model)
    sx, sy = scn.sheet_errors("moving", 20.0)["scale_xy"] if board is scn.boards.get(
        "moving") else (1.0, 1.0)
    shutil.rmtree(archive, ignore_errors=True)
    return {"fits": out, "anisotropy": sx - sy}


def print_table(preset: str, runs: list[dict], views: int) -> None:
    print(f"\n{preset}: {len(runs)} seeds, {views} views each (truth-labelled)")
    head = ("model", "chosen", "|cx| px", "σcx", "|cy| px", "σcy", "|fx| px", "σfx",
            "RMS err/σ fx / fy / cx / cy")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name in MODELS:
        err = np.array([r["fits"][name][0] for r in runs])
        sig = np.array([r["fits"][name][1] for r in runs])
        chosen = sum(r["fits"]["chosen"][3] == r["fits"][name][3] for r in runs)
        z = np.sqrt(np.mean((err / np.where(sig > 0, sig, np.nan)) ** 2, axis=0))
        med = np.median(np.abs(err), axis=0)
        ms = np.median(sig, axis=0)
        cells = (name, "–" if name == "chosen" else f"{chosen}/{len(runs)}",
                 f"{med[2]:.1f}", f"{ms[2]:.1f}", f"{med[3]:.1f}", f"{ms[3]:.1f}",
                 f"{med[0]:.1f}", f"{ms[0]:.1f}", " / ".join(f"{v:.2f}" for v in z))
        print("| " + " | ".join(cells) + " |")
    aniso = np.array([r["anisotropy"] for r in runs])
    for name in ("quadric", "every corner free"):
        asp = np.array([r["fits"][name][2] for r in runs])
        corr = np.corrcoef(asp, aniso)[0, 1] if len(runs) > 2 else float("nan")
        print(f"aspect error, {name}: RMS {1e4 * np.sqrt(np.mean(asp**2)):.1f}e-4; minus the sheet's "
              f"anisotropy: RMS {1e4 * np.sqrt(np.mean((asp - aniso) ** 2)):.1f}e-4 "
              f"(correlation {corr:.2f})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 seed")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--preset", default="table4-z")
    ap.add_argument("--views", type=int, default=VIEWS, help="calibration photographs per seed")
    args = ap.parse_args(argv)
    seeds = 1 if args.quick else args.seeds
    work = Path(tempfile.mkdtemp(prefix="calibration_models-"))
    try:
        t0 = time.monotonic()
        runs = [one_seed(args.preset, s, work, args.views) for s in range(1, seeds + 1)]
        print_table(args.preset, runs, args.views)
        print(f"({time.monotonic() - t0:.0f} s)")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
