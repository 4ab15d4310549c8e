"""`hivbdm demo`: a simulated lab campaign (the paper's moving-camera experiment) end to end.

With emulators (default): the GigE camera, CX-1 and Modbus LVDT emulators serve the simulator's
scenario on loopback, `acquire` records it through the real plugins into a Zarr store. Without:
the scenario is written as an archive and imported. Either way the Prefect flow processes it with
every method and the table against truth and the paper is printed, and a report written.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from pipeline.acquisition import import_archive
from pipeline.demo_live import acquire_with_emulators
from pipeline.estimation import method_names
from pipeline.processing import PAPER_RESULTS, export_csv, read_truth, rmse_table, write_report
from pipeline.simulation import CALIBRATION_VIEWS, make_scenario, write_archive
from stores import CampaignStore

SCENARIO = "table4-x"
QUICK_CALIBRATION_VIEWS = 8      # --quick: the fewest a calibration may have without a warning


def paper_rows(case: str = "x_moves") -> dict[str, np.ndarray]:

    data = json.loads(PAPER_RESULTS.read_text())
    t4o = data["table4_moving_camera_stationary_target_only"][case]
    t4t = data["table4_moving_camera_stationary_target_plus_tilt"][case]
    return {"target": np.array([t4o[f"rmse_{a}"] for a in "xyz"]),
            "tilt": np.array([t4t[f"rmse_{a}"] for a in "xyz"])}


def format_table(table: dict[str, dict], paper: dict[str, np.ndarray], title: str) -> str:
    """Plain-text RMSE table: our methods beside the paper's figures for the same case."""
    header = (f"{'method':<12}{'solved':>8}{'RMSE x':>9}{'RMSE y':>9}{'RMSE z':>9}"
              f"{'mean σx':>9}{'mean σy':>9}{'mean σz':>9}   paper RMSE x/y/z")
    lines = [title, header]
    for m, r in table.items():
        p = paper.get(m)
        ptxt = f"   {p[0]:.3f}/{p[1]:.3f}/{p[2]:.3f}" if p is not None else ""
        vals = "".join(f"{v:9.3f}" for v in r["rmse"]) + "".join(f"{v:9.3f}" for v in r["mean_sigma"])
        lines.append(f"{m:<12}{r['n']:>4}/{r['total']:<3}{vals}{ptxt}")
    return "\n".join(lines).replace(" nan", "   —")


CAMERAS = {"mono": "mono", "colour": "bayer_rg"}   # --camera → camera.color (the paper's C2590)
PIXEL_FORMATS = {"mono": "Mono8", "bayer_rg": "BayerRG8"}


def run_demo(out: str, quick: bool = False, emulators: bool = True, camera: str = "mono") -> int:
    """The demo with a mono camera, the paper's colour camera (Bayer mosaics), or both; with both,
    each runs in its own folder and the two tables are printed one above the other."""
    t0 = time.monotonic()
    runs = ("mono", "colour") if camera == "both" else (camera,)
    tables = []
    for name in runs:
        out_dir = Path(out) / name if camera == "both" else Path(out)
        tables.append(_run_one(out_dir, quick, emulators, CAMERAS[name], t0))
    if camera == "both":
        print()
        for text in tables:
            print(text)
            print()
    print(f"[{time.monotonic() - t0:5.1f} s] done")
    return 0


def _run_one(out_dir: Path, quick: bool, emulators: bool, color: str, t0: float) -> str:
    """One demo campaign with a ``color`` camera: acquire or import, process, table, report."""
    from pipeline.processing.flows import run_process

    out_dir.mkdir(parents=True, exist_ok=True)
    store_path = out_dir / "demo.zarr"
    frames = 3 if quick else 10
    views = QUICK_CALIBRATION_VIEWS if quick else CALIBRATION_VIEWS
    camera = "mono camera" if color == "mono" else f"colour camera ({PIXEL_FORMATS[color]} mosaics)"
    if emulators:
        truth_path = acquire_with_emulators(SCENARIO, out_dir, store_path, frames_per_capture=frames,
                                            color=color, pixel_format=PIXEL_FORMATS[color],
                                            calibration_views=views)
        how = f"acquired from emulated GigE {camera}, CX-1 and Modbus LVDT"
    else:
        truth_path = _simulate_and_import(out_dir, store_path, frames, color, views)
        how = f"simulated archive ({camera}) imported"
    print(f"[{time.monotonic() - t0:5.1f} s] {how}: {store_path}")
    print(run_process(str(store_path), method="all", force=True))
    print(f"[{time.monotonic() - t0:5.1f} s] processed with every method")

    store = CampaignStore.open(str(store_path), mode="r")

    results = {m: store.read_results(m) for m in method_names() if m in store.methods()}
    for m, ds in results.items():
        export_csv(ds, out_dir / f"results-{m}.csv")
    table = rmse_table(results, read_truth(truth_path))
    text = format_table(table, paper_rows(), f"{SCENARIO}: paper lab geometry, 9.75 m, moving camera, "
                                             f"{camera} ({frames} frames/capture); simulated, RMSE "
                                             "in mm against truth; paper: its laboratory")
    print()
    print(text)
    print("One campaign: its captures share the reference capture's error, so the order of the "
          "methods\ncan change with the seed; benchmarks/accuracy.py pools hundreds of campaigns "
          "(docs/estimation.md).")
    index = write_report(str(store_path), str(out_dir / "report"), truth=str(truth_path), paper_case="x_moves")
    print()
    print(f"store:   {store_path}")
    print(f"csv:     {out_dir}/results-<method>.csv")
    print(f"report:  {index}")
    return text


def _simulate_and_import(out_dir: Path, store_path: Path, frames: int, color: str = "mono",
                         views: int = CALIBRATION_VIEWS) -> Path:
    archive = out_dir / "archive"
    shutil.rmtree(archive, ignore_errors=True)
    shutil.rmtree(store_path, ignore_errors=True)
    write_archive(make_scenario(SCENARIO, frames_per_capture=frames, seed=1, color=color), archive,
                  calibration_views=views)                  # blind: calibrated at import
    store = CampaignStore.create(str(store_path), campaign_yaml=(archive / "campaign.yaml").read_text())
    print(import_archive(archive, store).summary())
    return archive / "truth.csv"
