"""Time to write the field report (`write_report`: every PNG and index.html) against the
number of captures: `serve` refreshes it after every processing run.

A small longterm-6d campaign (12 captures, one frame each) is simulated, imported, detected
and solved (stationary, tilt, graph) once; its results and detections are then tiled to N
captures 10 minutes apart in a fresh store per size (real Zarr stores, real results), and the
report is written from each. Prints a table.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline import processing as process
from pipeline.acquisition import import_archive
from pipeline.simulation import make_scenario, write_archive
from stores import CampaignStore

METHODS = ("stationary", "tilt", "graph")
STEP_US = 600_000_000


def processed_store(work: Path) -> CampaignStore:
    # oracle: this times the report, not the calibration (no accuracy figure comes from it)
    archive = write_archive(make_scenario("longterm-6d", captures=12, frames_per_capture=1, seed=4),
                            work / "archive", oracle=True)
    store = CampaignStore.create(str(work / "base.zarr"),
                                 campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    campaign, text = process.load_campaign_for(store)
    process.detect_frames(store, campaign, process.pending_detection(store))
    assembled = process.assemble(store, campaign)
    for m in METHODS:
        process.store_result(store, m, process.solve_method(m, assembled, campaign), assembled, text)
    return store


def tiled_store(base: CampaignStore, path: Path, n: int) -> CampaignStore:
    """``base``'s results and detections repeated to ``n`` captures, one every 10 minutes."""
    store = CampaignStore.create(str(path), campaign_yaml=base.campaign_yaml())
    t0 = int(np.datetime64("2026-06-01T08:00:00", "us").astype(np.int64))
    times = (t0 + np.arange(n, dtype=np.int64) * STEP_US).astype("datetime64[us]")
    for m in METHODS:
        ds = base.read_results(m)
        idx = np.arange(n) % ds.sizes["capture"]
        tiled = ds.isel(capture=idx).assign_coords(
            capture=("capture", np.arange(n), ds["capture"].attrs),
            time=("capture", times, ds["time"].attrs))
        store.write_results(m, tiled)
    det = base.read_detections()
    idx = np.arange(n) % len(det)
    store.append_detections(np.arange(n), times.astype(np.int64), np.arange(n), list(det.targets),
                            det.corners_px[idx], det.status[idx], det.residual_px[idx])
    return store


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=(50, 500, 5000))
    p.add_argument("--quick", action="store_true", help="50 and 500 captures")
    p.add_argument("--keep", action="store_true", help="keep the stores and reports (to look at)")
    args = p.parse_args()
    sizes = (50, 500) if args.quick else tuple(args.sizes)
    work = Path(tempfile.mkdtemp(prefix="hivbdm-report-"))
    try:
        base = processed_store(work)
        rows = []
        for n in sizes:
            store = tiled_store(base, work / f"s{n}.zarr", n)
            out = work / f"r{n}"
            t, cpu = time.perf_counter(), time.process_time()
            process.write_report(store, str(out))
            seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
            pngs = sorted(out.glob("*.png"))
            rows.append((n, seconds, cpu, len(pngs), sum(f.stat().st_size for f in pngs) / 1024,
                         (out / "index.html").stat().st_size / 1024))
    finally:
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    print("| captures | write_report wall s | CPU s | PNGs | PNG KiB | index.html KiB |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for n, s, c, k, png, page in rows:
        print(f"| {n} | {s:.2f} | {c:.2f} | {k} | {png:.0f} | {page:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
