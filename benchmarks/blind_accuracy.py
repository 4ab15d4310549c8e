"""Accuracy and honesty of the sigmas on blind archives, as a user has them (issue 10, item 3).

Each campaign is simulated and written as an archive with no intrinsics (a calibration/
folder of board views instead: `hivbdm import` calibrates), and its campaign.yaml stripped of
every noise setting (`tilt.sigma_deg`, `processing.*`, `camera.intrinsics_sigma`). It is
imported into a fresh store and processed three times from the same detections:

- `after`: the stored campaign as import wrote it (nothing set): the noise model comes from
  the data (the tilt sensor's Allan deviation, the graph's variance components);
- `before`: the same plus today's defaults written out (`tilt.sigma_deg: 0.005`,
  `processing.slow_shimmer_ratio: 0.5`), i.e. what a user had before;
- `oracle` (labelled so, not a product figure): the true intrinsics (sigmas at their floors)
  and the simulator's own noise settings (the tilt sigma its sensor model implies, the
  profile's shimmer ratio).

Per preset and method, over every solved non-reference capture of K campaigns: RMSE, mean σ,
RMSE/σ and 95% coverage per axis (x / y / z, mm). A campaign's captures share its reference
capture's error, so K campaigns are ~K samples of that part.

    python benchmarks/blind_accuracy.py --quick          # 1 table4-x campaign of 4 captures (a test runs it)
    python benchmarks/blind_accuracy.py -k 30            # the full run (4 presets × 30)
    python benchmarks/blind_accuracy.py -k 15 --presets longterm --save runs/   # a share of it,
    python benchmarks/blind_accuracy.py -k 15 --first-seed 16 --presets longterm --save runs/
    python benchmarks/blind_accuracy.py --merge runs/    # ... then the tables over every saved run
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

from pipeline.acquisition import import_archive
from pipeline.processing import read_truth
from pipeline.processing.flows import run_process
from pipeline.simulation import make_scenario, write_archive
from stores import CampaignStore

PRESETS = ("table4-x", "table4-y", "table4-z", "longterm")
LONGTERM = ("longterm-6d", 15, 2)       # preset name, captures, frames per capture
FRAMES = 3
CALIBRATION_VIEWS = 9
METHODS = ("target", "tilt", "graph")
VARIANTS = ("before", "after", "oracle")
TODAY_DEFAULTS = {"tilt_sigma_deg": 0.005, "slow_shimmer_ratio": 0.5}


def blind_campaign(archive: Path) -> None:
    """Strip the archive's campaign.yaml to what a user has: no noise settings at all."""
    path = archive / "campaign.yaml"
    raw = yaml.safe_load(path.read_text())
    raw.get("camera", {}).pop("intrinsics_sigma", None)
    raw.get("tilt", {}).pop("sigma_deg", None)
    raw.pop("processing", None)
    path.write_text(yaml.safe_dump(raw, sort_keys=False))


def variant_yaml(stored: str, variant: str, scn) -> str:
    """The campaign text a variant is processed with (the store's as import wrote it, edited)."""
    raw = yaml.safe_load(stored)
    if variant == "before":
        raw["tilt"]["sigma_deg"] = TODAY_DEFAULTS["tilt_sigma_deg"]
        raw.setdefault("processing", {})["slow_shimmer_ratio"] = TODAY_DEFAULTS["slow_shimmer_ratio"]
    elif variant == "oracle":
        from pipeline.simulation._scenarios import FPS, TILT_BURST_HZ, burst_tilt_sigma_deg

        t = scn.intrinsics_true
        raw["camera"]["intrinsics"] = {"fx": t.fx, "fy": t.fy, "cx": t.cx, "cy": t.cy,
                                       "dist": [float(d) for d in t.dist]}
        raw["camera"]["intrinsics_sigma"] = {k: 0.0 for k in ("fx", "fy", "cx", "cy", "k1", "k2",
                                                              "p1", "p2")}
        raw["tilt"]["sigma_deg"] = burst_tilt_sigma_deg(
            scn.noise, TILT_BURST_HZ * scn.frames_per_capture / FPS)
        raw.setdefault("processing", {})["slow_shimmer_ratio"] = scn.noise.slow_shimmer_ratio
    return yaml.safe_dump(raw, sort_keys=False)


def errors(store, archive: Path, method: str, version: str | None):
    """(errors (N,3), sigmas (N,3)) of the non-reference captures of one result, mm."""
    ds = store.read_results(method, version)
    truth = read_truth(archive / "truth.csv")
    ref = int(ds.attrs["reference_capture"])
    caps = ds["capture"].values
    keep = caps != ref
    est = np.stack([ds[f"d{a}_mm"].values for a in "xyz"], axis=1)[keep]
    tru = np.stack([truth[int(c)] for c in caps[keep]])
    sig = (np.stack([ds[f"s{a}_mm"].values for a in "xyz"], axis=1)[keep]
           if "sx_mm" in ds else np.full_like(est, np.nan))
    return est - tru, sig


QUICK = ("table4-x", 4, 2)       # --quick: captures, frames per capture


def run_campaign(preset: str, seed: int, noise: str, work: Path, quick: bool = False,
                 site_errors: str = "all", frames_per_capture: int = FRAMES) -> dict:
    """{(variant, method): (errors, sigmas)} of one blind campaign (``site_errors``: the
    simulator's site error sources on, as `hivbdm simulate --errors`)."""
    name, captures, frames = (LONGTERM if preset == "longterm" else (preset, None, frames_per_capture))
    if quick:
        name, captures, frames = QUICK
    archive, store_path = work / f"{name}-{seed}", work / f"{name}-{seed}.zarr"
    scn = make_scenario(name, captures=captures, frames_per_capture=frames, seed=seed, noise=noise,
                        errors=site_errors)
    write_archive(scn, archive, calibration_views=CALIBRATION_VIEWS)      # blind by default
    blind_campaign(archive)
    store = CampaignStore.create(str(store_path))
    import_archive(archive, store)
    stored = store.campaign_yaml()
    out = {}
    run_process(str(store_path), method="all", force=True)
    store = CampaignStore.open(str(store_path), mode="r")
    for m in METHODS:
        out[("after", m)] = errors(store, archive, m, None)
    for variant in ("before", "oracle"):
        cfg = work / f"{variant}.yaml"
        cfg.write_text(variant_yaml(stored, variant, scn))
        run_process(str(store_path), method="graph", config=str(cfg), name=variant)
        store = CampaignStore.open(str(store_path), mode="r")
        out[(variant, "graph")] = errors(store, archive, "graph", variant)
    if "tilt" in METHODS:       # the closed forms do not use the noise settings
        for variant in ("before", "oracle"):
            for m in ("target", "tilt"):
                out[(variant, m)] = out[("after", m)]
    shutil.rmtree(archive, ignore_errors=True)
    shutil.rmtree(store_path, ignore_errors=True)
    return out


def pooled(runs: list[dict], key) -> dict:
    """RMSE, mean σ, RMSE/σ, 95% coverage per axis over the runs' captures."""
    err = np.concatenate([r[key][0] for r in runs])
    sig = np.concatenate([r[key][1] for r in runs])
    ok = np.isfinite(err).all(axis=1)
    row = {"n": int(ok.sum()), "total": len(err), "rmse": np.sqrt(np.mean(err[ok] ** 2, axis=0))}
    has = ok & np.isfinite(sig).all(axis=1) & (sig > 0).all(axis=1)
    if has.any():
        e, s = err[has], sig[has]
        row["mean_sigma"] = s.mean(axis=0)
        row["ratio"] = np.sqrt(np.mean(e**2, axis=0)) / s.mean(axis=0)
        row["coverage"] = np.mean(np.abs(e) <= 1.96 * s, axis=0)
    return row


def campaign_rmse(run: dict, key) -> np.ndarray:
    """RMSE per axis of one campaign's solved captures, mm."""
    err = run[key][0]
    err = err[np.isfinite(err).all(axis=1)]
    return np.sqrt(np.mean(err**2, axis=0)) if len(err) else np.full(3, np.nan)


def paired_ratio(runs: list[dict], a, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pooled RMSE ratio a/b per axis with a 95% interval over campaigns (bootstrap of whole
    campaigns: a campaign's captures share its reference capture's error); the captures both
    methods solved."""
    rng = np.random.default_rng(0)
    both = [np.isfinite(r[a][0]).all(axis=1) & np.isfinite(r[b][0]).all(axis=1) for r in runs]
    ms = [[r[k][0][ok] for k in (a, b)] for r, ok in zip(runs, both)]
    sums = np.array([[(e**2).sum(axis=0) for e in pair] for pair in ms])      # (K, 2, 3)
    counts = np.array([[len(e) for e in pair] for pair in ms])[..., None]    # (K, 2, 1)

    def ratio(idx):
        s, n = sums[idx].sum(axis=0), counts[idx].sum(axis=0)
        return np.sqrt((s[0] / n[0]) / (s[1] / n[1]))
    boot = np.array([ratio(rng.integers(0, len(runs), len(runs))) for _ in range(2000)])
    return ratio(np.arange(len(runs))), np.percentile(boot, 2.5, axis=0), np.percentile(boot, 97.5, axis=0)


def save_run(folder: Path, preset: str, seed: int, run: dict) -> None:
    """One campaign's errors and sigmas as ``folder/preset-seed.npz`` (keys variant/method/err|sig)."""
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {f"{v}/{m}/{k}": a for (v, m), pair in run.items() for k, a in zip(("err", "sig"), pair)}
    np.savez(folder / f"{preset}-{seed}.npz", **arrays)


def load_runs(folder: Path) -> dict[str, list[tuple[int, dict]]]:
    """Every saved campaign under ``folder``, by preset, sorted by seed."""
    by_preset: dict[str, list[tuple[int, dict]]] = {}
    for path in folder.glob("*.npz"):
        preset, seed = path.stem.rsplit("-", 1)
        with np.load(path) as z:
            run = {}
            for key in z.files:
                v, m, k = key.split("/")
                run.setdefault((v, m), [None, None])[0 if k == "err" else 1] = z[key]
        by_preset.setdefault(preset, []).append((int(seed), {k: tuple(p) for k, p in run.items()}))
    return {p: sorted(r, key=lambda x: x[0]) for p, r in sorted(by_preset.items())}


def merge(folder: Path) -> int:
    """The tables over the campaigns saved by earlier ``--save`` runs, per preset and pooled."""
    by_preset = load_runs(folder)
    if not by_preset:
        print(f"{folder}: no saved campaigns (*.npz)", file=sys.stderr)
        return 2
    everything = []
    for preset, seeded in by_preset.items():
        seeds = [s for s, _ in seeded]
        runs = [r for _, r in seeded]
        everything += runs
        print_table(f"{preset}: {len(runs)} saved blind campaigns (seeds {min(seeds)}-{max(seeds)})", runs)
    if len(by_preset) > 1:
        print_table(f"pooled over {', '.join(by_preset)}", everything)
    print_headline({p: [r for _, r in seeded] for p, seeded in by_preset.items()})
    return 0


PAPER_HEADLINE_MM = (1.44, 2.90)        # the paper's HIVBDM, its laboratory: in-plane, out-of-plane


def print_headline(by_preset: dict[str, list[dict]]) -> None:
    """The paper's headline definition, when table4-x, -y and -z were run: the mean of the three
    axes' pooled RMSE, averaged over the x- and y-move cases (in-plane) and on the z-move case
    (out-of-plane), simulated, beside the paper's laboratory figures."""
    if not {"table4-x", "table4-y", "table4-z"} <= set(by_preset):
        return
    print("\nthe paper's headline definition, simulated, against the paper's laboratory (HIVBDM "
          f"{PAPER_HEADLINE_MM[0]:.2f} / {PAPER_HEADLINE_MM[1]:.2f} mm):")
    for m in METHODS:
        mean = {p: pooled(by_preset[p], ("after", m))["rmse"].mean()
                for p in ("table4-x", "table4-y", "table4-z")}
        inplane, out = (mean["table4-x"] + mean["table4-y"]) / 2, mean["table4-z"]
        print(f"  {m}: in-plane {inplane:.3f} mm, out-of-plane {out:.3f} mm; the paper's HIVBDM / "
              f"this: {PAPER_HEADLINE_MM[0] / inplane:.2f}x / {PAPER_HEADLINE_MM[1] / out:.2f}x")


def fmt(v, p=3) -> str:
    return " / ".join(f"{x:.{p}f}" for x in v)


def print_table(title: str, runs: list[dict]) -> None:
    print(f"\n{title}")
    print("| variant | method | solved | RMSE x / y / z mm | mean σ | RMSE/σ | 95% coverage % |")
    print("| --- | --- | ---: | --- | --- | --- | --- |")
    for variant in VARIANTS:
        for m in METHODS:
            if variant != "after" and m != "graph":
                continue
            r = pooled(runs, (variant, m))
            label = "oracle (truth given)" if variant == "oracle" else variant
            sig = (f"{fmt(r['mean_sigma'])} | {fmt(r['ratio'], 2)} | {fmt(100 * r['coverage'], 1)}"
                   if "mean_sigma" in r else "– | – | –")
            print(f"| {label} | {m} | {r['n']}/{r['total']} | {fmt(r['rmse'])} | {sig} |")
    g, o = pooled(runs, ("after", "graph")), pooled(runs, ("oracle", "graph"))
    print(f"graph (after) RMSE / oracle graph RMSE: {fmt(g['rmse'] / o['rmse'], 2)}")
    if len(runs) > 1:
        for a, b in (("graph", "tilt"), ("tilt", "target")):
            r, lo, hi = paired_ratio(runs, ("after", a), ("after", b))
            span = " / ".join(f"{x:.2f} [{l:.2f}, {h:.2f}]" for x, l, h in zip(r, lo, hi))
            print(f"{a} RMSE / {b} RMSE, x / y / z [95% over campaigns]: {span}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 short table4-x campaign")
    ap.add_argument("-k", "--campaigns", type=int, default=30, help="campaigns per preset")
    ap.add_argument("--presets", default=",".join(PRESETS))
    ap.add_argument("--noise", default="default", help="simulator noise profile")
    ap.add_argument("--errors", default="all",
                    help="site error sources on: all (default), none or a comma list")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=FRAMES,
                    help=f"frames per capture of the table presets (default {FRAMES})")
    ap.add_argument("--save", type=Path, help="folder: each campaign's errors as preset-seed.npz")
    ap.add_argument("--merge", type=Path, help="print the tables over a --save folder, simulate nothing")
    args = ap.parse_args(argv)
    if args.merge:
        return merge(args.merge)
    logging.disable(logging.WARNING)
    k = 1 if args.quick else args.campaigns
    presets = ["table4-x"] if args.quick else args.presets.split(",")
    work = Path(tempfile.mkdtemp(prefix="blind_accuracy-"))
    try:
        everything, by_preset = [], {}
        for preset in presets:
            t0 = time.monotonic()
            runs = []
            for s in range(k):
                runs.append(run_campaign(preset, args.first_seed + s, args.noise, work, args.quick,
                                         args.errors, args.frames))
                if args.save:
                    save_run(args.save, preset, args.first_seed + s, runs[-1])
                line = "; ".join(f"{m} {fmt(campaign_rmse(runs[-1], ('after', m)))}"
                                 for m in METHODS)
                print(f"{preset} seed {args.first_seed + s}: RMSE x / y / z mm: {line}", flush=True)
            everything += runs
            by_preset[preset] = runs
            frames = 2 if args.quick else LONGTERM[2] if preset == "longterm" else args.frames
            print_table(f"{preset}, noise {args.noise}, site errors {args.errors}, {frames} frames, {k} blind "
                        f"campaigns (seeds {args.first_seed}-{args.first_seed + k - 1}) "
                        f"({time.monotonic() - t0:.0f} s)", runs)
        if len(presets) > 1:
            print_table(f"pooled over {', '.join(presets)}", everything)
        print_headline(by_preset)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        logging.disable(logging.NOTSET)     # a test's later logs are not ours to silence
    return 0


if __name__ == "__main__":
    sys.exit(main())
