"""When the graph's yaw prior helps and when it hurts (issue 10, item 3): blind table-4
campaigns whose camera creeps in yaw on its mount by more and more, processed with the prior
at its default (`processing.yaw_sigma_deg: 0.01`), loosened (0.05) and released (null).

The inclinometer cannot see yaw; the prior says the camera turned by at most ~0.01° about
gravity since the reference capture. Each campaign has every site error source on, with the
`yaw-creep` source's amplitude A (yaw = A ln(1 + t / 1 h)) set per row; a 16-minute table-4
campaign reaches 0.21 A at its last capture. Same archive and detections for the three
settings (named result versions); the tilt and target methods (no yaw prior; the paper's tilt
method sets the yaw increment to zero) on the same data for comparison. Per row: graph's RMSE,
RMSE/σ and 95% coverage per axis, pooled over the campaigns' non-reference captures.

    python benchmarks/yaw_prior.py --quick      # one campaign, A 0 and 5 mrad (a test runs it)
    python benchmarks/yaw_prior.py              # table4-x, 3 seeds, A 0 / 20 µrad / 1 / 5 mrad
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.blind_accuracy import errors, fmt, pooled
from pipeline.acquisition import import_archive
from pipeline.processing.flows import run_process
from pipeline.simulation import MAGNITUDES, make_scenario, write_archive
from stores import CampaignStore

SETTINGS = {"prior 0.01° (default)": None, "prior 0.05°": 0.05, "released": "null"}
AMPLITUDES_RAD = (0.0, 2e-5, 1e-3, 5e-3)


def run_campaign(preset: str, seed: int, amplitude_rad: float, captures: int, frames: int,
                 work: Path) -> dict:
    """{row label: (errors (N,3), sigmas (N,3))} of one blind campaign, mm."""
    magnitudes = dataclasses.replace(MAGNITUDES, yaw_creep_rad=amplitude_rad)
    scn = make_scenario(preset, captures=captures, frames_per_capture=frames, seed=seed,
                        errors="all", magnitudes=magnitudes)
    tag = f"{preset}-{seed}-{amplitude_rad:g}"
    archive, store_path = work / tag, work / f"{tag}.zarr"
    write_archive(scn, archive)                        # blind: calibrated at import
    store = CampaignStore.create(str(store_path))
    import_archive(archive, store)
    stored = store.campaign_yaml()
    run_process(str(store_path), method="all", force=True)
    store = CampaignStore.open(str(store_path), mode="r")
    out = {m: errors(store, archive, m, None) for m in ("tilt", "target")}
    out["graph, prior 0.01° (default)"] = errors(store, archive, "graph", None)
    for i, (label, value) in enumerate(SETTINGS.items()):
        if value is None:
            continue
        raw = yaml.safe_load(stored)
        raw.setdefault("processing", {})["yaw_sigma_deg"] = None if value == "null" else value
        cfg = work / f"yaw{i}.yaml"
        cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
        run_process(str(store_path), method="graph", config=str(cfg), name=f"yaw{i}")
        store = CampaignStore.open(str(store_path), mode="r")
        out[f"graph, {label}"] = errors(store, archive, "graph", f"yaw{i}")
    shutil.rmtree(archive, ignore_errors=True)
    shutil.rmtree(store_path, ignore_errors=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--preset", default="table4-x")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--captures", type=int, default=8)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--amplitudes", default=",".join(f"{a:g}" for a in AMPLITUDES_RAD),
                    help="yaw creep amplitudes A, rad, comma list")
    args = ap.parse_args(argv)
    seeds = 1 if args.quick else args.seeds
    captures = 4 if args.quick else args.captures
    amplitudes = (0.0, 5e-3) if args.quick else [float(a) for a in args.amplitudes.split(",")]
    logging.disable(logging.WARNING)
    work = Path(tempfile.mkdtemp(prefix="yaw_prior-"))
    try:
        print(f"{args.preset}, every site error on, {seeds} blind campaigns (seeds {args.first_seed}-"
              f"{args.first_seed + seeds - 1}) of {captures} captures "
              f"x {args.frames} frames per yaw creep amplitude A")
        print("| A (yaw at the last capture) | method | solved | RMSE x / y / z mm | RMSE/σ | "
              "95% coverage % |")
        print("| --- | --- | ---: | --- | --- | --- |")
        for a in amplitudes:
            runs = [run_campaign(args.preset, s, a, captures, args.frames, work)
                    for s in range(args.first_seed, args.first_seed + seeds)]
            span_h = (captures - 1) * 120 / 3600
            label = f"{a * 1e3:g} mrad ({np.degrees(a * np.log1p(span_h)):.3f}°)"
            for key in runs[0]:
                r = pooled(runs, key)
                sig = (f"{fmt(r['ratio'], 2)} | {fmt(100 * r['coverage'], 1)}"
                       if "ratio" in r else "– | –")
                print(f"| {label} | {key} | {r['n']}/{r['total']} | {fmt(r['rmse'])} | {sig} |",
                      flush=True)
                label = ""
    finally:
        shutil.rmtree(work, ignore_errors=True)
        logging.disable(logging.NOTSET)
    return 0


if __name__ == "__main__":
    sys.exit(main())
