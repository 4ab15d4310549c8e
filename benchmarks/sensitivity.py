"""Sensitivity to the site's error sources: each source alone, then all together, through the
product path (make_scenario → write_archive → import → process --method all).

    python benchmarks/sensitivity.py --quick     # table4-x, 1 seed, 3 captures x 2 frames: none, all
    python benchmarks/sensitivity.py             # table4-x,y,z x 2 seeds, 8 captures x 3 frames
    python benchmarks/sensitivity.py --presets table4-x,table4-y --seeds 1 --sources none,all,pier

Prints, per error configuration and method, the RMSE per axis over the non-reference captures
pooled over the campaigns, and RMSE/σ (RMSE over the mean one-sigma) for the methods that
report a sigma. The archives are what `hivbdm simulate` writes by default, what a user has
(`write_archive`'s blind default: no intrinsics, sigmas or processing settings, ROIs from the
reference capture, a calibration/ folder that the import calibrates from): every sigma comes
from the defaults and the data (docs/simulation.md).
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.acquisition import import_archive
from pipeline.estimation import method_names
from pipeline.processing import read_truth
from pipeline.simulation import ERROR_SOURCES, make_scenario, write_archive
from stores import CampaignStore


def run_campaign(preset: str, seed: int, errors: str, captures: int, frames: int, noise: str,
                 work: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(errors (N,3), sigmas (N,3)) in mm per method of one campaign, reference excluded."""
    from pipeline.processing.flows import run_process  # imports Prefect

    tag = f"{preset}-{seed}-{errors.replace(',', '+')}"
    archive, store_path = work / tag, work / f"{tag}.zarr"
    scn = make_scenario(preset, captures=captures, frames_per_capture=frames, seed=seed,
                        noise=noise, errors=errors)
    write_archive(scn, archive)                   # blind: calibrated at import
    store = CampaignStore.create(str(store_path),
                                 campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    run_process(str(store_path), method="all", force=True)
    truth = read_truth(archive / "truth.csv")
    store = CampaignStore.open(str(store_path), mode="r")
    out = {}
    for m in method_names():
        ds = store.read_results(m)
        caps = ds["capture"].values
        keep = caps != int(ds.attrs["reference_capture"])
        est = np.stack([ds[f"d{a}_mm"].values for a in "xyz"], axis=1)[keep]
        tru = np.stack([truth[int(c)] for c in caps[keep]])
        sig = (np.stack([ds[f"s{a}_mm"].values for a in "xyz"], axis=1)[keep]
               if "sx_mm" in ds else np.full_like(est, np.nan))
        out[m] = (est - tru, sig)
    shutil.rmtree(archive, ignore_errors=True)
    shutil.rmtree(store_path, ignore_errors=True)
    return out


def pooled(runs: list[dict]) -> dict[str, dict]:
    """Per method: solved/total, RMSE (3,), RMSE/σ (3,) or None."""
    table = {}
    for m in runs[0]:
        err = np.concatenate([r[m][0] for r in runs])
        sig = np.concatenate([r[m][1] for r in runs])
        ok = np.isfinite(err).all(axis=1)
        rmse = np.sqrt(np.mean(err[ok] ** 2, axis=0)) if ok.any() else np.full(3, np.nan)
        with_sigma = ok & np.isfinite(sig).all(axis=1) & (sig > 0).all(axis=1)
        ratio = (np.sqrt(np.mean(err[with_sigma] ** 2, axis=0)) / sig[with_sigma].mean(axis=0)
                 if with_sigma.any() else None)
        table[m] = {"solved": int(ok.sum()), "total": len(err), "rmse": rmse, "ratio": ratio}
    return table


def print_rows(label: str, table: dict, seconds: float) -> None:
    tail = f"  ({seconds:.0f} s)"
    for m, r in table.items():
        ratio = "".join(f"{v:7.2f}" for v in r["ratio"]) if r["ratio"] is not None else "      -" * 3
        print(f"{label:<17}{m:<11}{r['solved']:>4}/{r['total']:<4}"
              f"{''.join(f'{v:8.3f}' for v in r['rmse'])}  {ratio}{tail}", flush=True)
        label, tail = "", ""


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 campaign of 3 captures, none and all")
    ap.add_argument("--presets", default=None, help="comma list (default table4-x,table4-y,table4-z)")
    ap.add_argument("--seeds", type=int, default=None, help="campaigns per preset (default 2)")
    ap.add_argument("--captures", type=int, default=None, help="per campaign (default 8)")
    ap.add_argument("--frames", type=int, default=None, help="per capture (default 3)")
    ap.add_argument("--noise", default="default")
    ap.add_argument("--sources", default=None,
                    help="comma list of configurations: none, all, or one source name each "
                         "(default: none, every source alone, all)")
    args = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    presets = (args.presets or ("table4-x" if args.quick else "table4-x,table4-y,table4-z")).split(",")
    seeds = args.seeds or (1 if args.quick else 2)
    captures = args.captures or (3 if args.quick else 8)
    frames = args.frames or (2 if args.quick else 3)
    configs = (args.sources.split(",") if args.sources
               else ["none", "all"] if args.quick else ["none", *ERROR_SOURCES, "all"])
    print(f"sensitivity: {', '.join(presets)} x seeds 1-{seeds}, {captures} captures x {frames} "
          f"frames, noise {args.noise}; blind archives (calibrated at import, default settings)")
    print(f"{'errors':<17}{'method':<11}{'solved':>9}{'RMSE x mm':>10}{'y':>8}{'z':>8}"
          f"{'RMSE/σ x':>11}{'y':>7}{'z':>7}")
    work = Path(tempfile.mkdtemp(prefix="sensitivity-"))
    try:
        for config in configs:
            t0 = time.monotonic()
            runs = [run_campaign(p, s + 1, config, captures, frames, args.noise, work)
                    for p in presets for s in range(seeds)]
            print_rows(config, pooled(runs), time.monotonic() - t0)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        logging.disable(logging.NOTSET)     # a test's later logs are not ours to silence


def private_prefect() -> None:
    """Prefect's temporary server on a database of its own: on a shared ~/.prefect under other
    runs' load it timed out at the default 20 s start-up. Before Prefect is imported."""
    if "PREFECT_API_URL" not in os.environ and "PREFECT_HOME" not in os.environ:
        os.environ["PREFECT_HOME"] = tempfile.mkdtemp(prefix="sensitivity-prefect-")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "300")


if __name__ == "__main__":
    private_prefect()
    main()
