"""Accuracy and honesty of the sigmas through the product path: simulate → import → process.

Each run renders a scenario into a blind archive (pipeline/simulation/_archive_writer.py: no
intrinsics or settings from the truth, calibration photographs; `--oracle` for the simulator's
true settings, an experiment, never a published figure), imports it into a fresh
store (pipeline/acquisition/_archive.py) and runs the Prefect flow (`hivbdm process --method all`), then
compares every solved non-reference capture with truth.csv: RMSE per axis per method, and for
`graph` the mean one-sigma, RMSE/σ and the share of errors inside ±1.96σ (95% coverage).

    python benchmarks/pipeline_accuracy.py --quick        # 2 table4-x seeds, 3 frames
    python benchmarks/pipeline_accuracy.py                # table4-x/y/z × 4 seeds + longterm-6d 16 × 15

A campaign's errors share its reference capture's error, so the statistics pool seeds.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.acquisition import import_archive
from pipeline.demo import paper_rows as rows
from pipeline.estimation import method_names
from pipeline.processing import read_truth
from pipeline.processing.flows import run_process
from pipeline.simulation import make_scenario, write_archive
from stores import CampaignStore

METHODS = method_names()


def run_once(preset: str, seed: int, frames: int, captures: int | None, noise: str, work: Path,
             oracle: bool = False):
    """Errors (N,3) per method and graph sigmas (N,3), mm, of one simulated campaign."""

    archive, store_path = work / f"{preset}-{seed}", work / f"{preset}-{seed}.zarr"
    scn = make_scenario(preset, captures=captures, frames_per_capture=frames, seed=seed, noise=noise)
    write_archive(scn, archive, oracle=oracle)
    store = CampaignStore.create(str(store_path), campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    run_process(str(store_path), method="all", force=True)
    truth = read_truth(archive / "truth.csv")
    store = CampaignStore.open(str(store_path), mode="r")
    out = {}
    for m in METHODS:
        ds = store.read_results(m)
        ref = int(ds.attrs["reference_capture"])
        caps = ds["capture"].values
        keep = caps != ref
        est = np.stack([ds[f"d{a}_mm"].values for a in "xyz"], axis=1)[keep]
        tru = np.stack([truth[int(c)] for c in caps[keep]])
        sig = (np.stack([ds[f"s{a}_mm"].values for a in "xyz"], axis=1)[keep]
               if "sx_mm" in ds else np.full_like(est, np.nan))
        out[m] = (est - tru, sig)
    shutil.rmtree(archive, ignore_errors=True)
    shutil.rmtree(store_path, ignore_errors=True)
    return out


def summarize(runs: list[dict]) -> dict:
    """Pool the runs: RMSE per axis, and for graph mean σ, RMSE/σ, 95% coverage."""
    table = {}
    for m in METHODS:
        err = np.concatenate([r[m][0] for r in runs])
        sig = np.concatenate([r[m][1] for r in runs])
        ok = np.isfinite(err).all(axis=1)
        row = {"n": int(ok.sum()), "total": len(err), "rmse": np.sqrt(np.mean(err[ok] ** 2, axis=0))}
        has_sigma = ok & np.isfinite(sig).all(axis=1) & (sig > 0).all(axis=1)
        if has_sigma.any():
            e, s = err[has_sigma], sig[has_sigma]
            row["n_sigma"] = int(has_sigma.sum())
            row["mean_sigma"] = s.mean(axis=0)
            row["ratio"] = np.sqrt(np.mean(e**2, axis=0)) / s.mean(axis=0)
            row["z_rms"] = np.sqrt(np.mean((e / s) ** 2, axis=0))
            row["coverage"] = np.mean(np.abs(e) <= 1.96 * s, axis=0)
        table[m] = row
    return table


def paper_rows(preset: str) -> dict:

    case = {"table4-x": "x_moves", "table4-y": "y_moves", "table4-z": "z_moves"}.get(preset)
    return rows(case) if case else {}


def fmt(v, w=7, p=3) -> str:
    return "".join(f"{x:{w}.{p}f}" for x in v)


def print_table(title: str, table: dict, paper: dict) -> None:
    print(f"\n{title}")
    print(f"{'method':<11}{'solved':>9}  {'RMSE x / y / z mm':<22}{'mean σ x / y / z':<22}"
          f"{'RMSE/σ x / y / z':<22}{'95% cov x / y / z':<22}paper RMSE")
    for m, r in table.items():
        p = paper.get(m)
        ptxt = fmt(p) if p is not None else ""
        sig = (fmt(r["mean_sigma"]) + " " + fmt(r["ratio"], 7, 2) + " " + fmt(100 * r["coverage"], 7, 1)
               if "mean_sigma" in r else " " * 66)
        print(f"{m:<11}{r['n']:>4}/{r['total']:<4} {fmt(r['rmse'])} {sig} {ptxt}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--oracle", action="store_true",
                    help="archives with the simulator's true settings (experiments only)")
    ap.add_argument("--noise", default="default")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--presets", default=None, help="comma list (default table4-x,table4-y,table4-z)")
    ap.add_argument("--longterm", type=int, default=None, help="longterm-6d captures per seed (0: skip)")
    ap.add_argument("--longterm-seeds", type=int, default=16,
                    help="campaigns: each is ~one sample of its reference capture's error")
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    seeds = args.seeds or (2 if args.quick else 4)
    presets = (args.presets or ("table4-x" if args.quick else "table4-x,table4-y,table4-z")).split(",")
    longterm = args.longterm if args.longterm is not None else (0 if args.quick else 15)
    work = Path(tempfile.mkdtemp(prefix="pipeline_accuracy-"))
    kind = "ORACLE settings" if args.oracle else "blind archives"
    all_table4 = []
    try:
        for preset in presets:
            t0 = time.monotonic()
            runs = [run_once(preset, s + 1, args.frames, None, args.noise, work, args.oracle) for s in range(seeds)]
            all_table4 += runs
            print_table(f"{preset}, {kind}, noise {args.noise}, {args.frames} frames/capture, seeds 1-{seeds} "
                        f"({time.monotonic() - t0:.0f} s)", summarize(runs), paper_rows(preset))
        if len(presets) > 1:
            print_table(f"table4 pooled ({', '.join(presets)})", summarize(all_table4), {})
        if longterm:
            t0 = time.monotonic()
            # one campaign's errors share its reference capture's error: pool several seeds
            runs = [run_once("longterm-6d", s + 1, 2, longterm, args.noise, work, args.oracle)
                    for s in range(args.longterm_seeds)]
            print_table(f"longterm-6d, noise {args.noise}, {longterm} captures x seeds 1-{args.longterm_seeds}, "
                        f"2 frames/capture ({time.monotonic() - t0:.0f} s)", summarize(runs), {})
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
