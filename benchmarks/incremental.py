"""Time of an appended (incremental) processing run against a batch re-solve, by campaign length.

A corner-level synthetic campaign (the paper's lab geometry, ``lab_truth``: slow creep of the
moving target, a cantilever camera pitching, 3 frames per capture, CX-1 at 100 Hz) is written
straight into a real CampaignStore as detections and tilt readings (no frames: detection is
not what is timed). At each size the store holds N captures solved in a batch; the timed run
appends APPEND captures: read + assemble + solve + compose + store, through the same step
functions the Prefect flow's tasks call (the flow adds a constant ~1 s of Prefect overhead).
The batch column re-solves all N + APPEND captures. Median of REPEATS runs.

    python benchmarks/incremental.py --quick      # 50 and 200 captures
    python benchmarks/incremental.py              # 50, 500, 5000 captures
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from pipeline.core import DEFAULT_MOUNTING, FrameStatus
from pipeline.estimation.graph import capture_data, lab_truth
from stores import CampaignStore

T0_US = 1_780_000_000_000_000
EVERY_US = 600_000_000           # a capture every 10 minutes
FRAMES = 3                       # frames per burst
FPS = 10.0
FRAME_SIGMA_PX = 0.1             # per-frame corner noise
TILT_RATE_HZ = 100.0
TILT_SIGMA_DEG = 0.002           # per-sample CX-1 noise
APPEND = 10                      # captures appended by a timed incremental run
REPEATS = 3

CAMPAIGN = {
    "name": "incremental-bench",
    "camera": {"plugin": "replay", "width": 2592, "height": 2048,
               "intrinsics": {"fx": 10416.7, "fy": 10416.7, "cx": 1296.0, "cy": 1024.0,
                              "dist": [0.0, 0.0, 0.0, 0.0, 0.0]},
               "burst": {"frames": FRAMES, "fps": FPS}},
    "tilt": {"plugin": "cx1", "mounting": DEFAULT_MOUNTING.tolist(), "sigma_deg": 0.0005},
    "targets": {"moving": {"cols": 5, "rows": 4, "square_mm": 31.75, "roi": [700, 850, 1060, 1230]},
                "stationary": {"cols": 5, "rows": 4, "square_mm": 31.75,
                               "roi": [1540, 850, 1900, 1230]}},
    "reference_capture": 0,
}


def campaign_yaml(**processing) -> str:
    """The synthetic campaign's YAML, with ``processing`` keys."""
    doc = dict(CAMPAIGN, processing=processing) if processing else dict(CAMPAIGN)
    return yaml.safe_dump(doc, sort_keys=False)


@dataclass(frozen=True, eq=False)
class SyntheticCampaign:
    """Per-frame corners and per-sample tilt of a corner-level campaign, with its truth.

    ``corners_px`` (C, F, T, K, 2) in ``targets`` order; ``tilt_deg`` (C, S, 2) at
    ``tilt_time_us`` (C, S); ``displacement_mm`` (C, 3) the truth."""

    targets: tuple[str, ...]
    frame_time_us: np.ndarray
    corners_px: np.ndarray
    tilt_time_us: np.ndarray
    tilt_deg: np.ndarray
    displacement_mm: np.ndarray

    @property
    def n_captures(self) -> int:
        return len(self.frame_time_us)


def make_campaign(n_captures: int, seed: int = 0) -> SyntheticCampaign:
    """Creep of ~2 mm over the campaign plus a daily swing, camera pitch within 0.004 rad."""
    rng = np.random.default_rng(seed)
    c = np.arange(n_captures)
    d = np.zeros((n_captures, 3))
    d[:, 1] = 2.0 * c / max(n_captures - 1, 1) + 0.5 * np.sin(2 * np.pi * c / 144)
    d[:, 0] = 0.3 * np.sin(2 * np.pi * c / 144 + 1.0)
    d[:, 2] = 1.0 * np.cos(2 * np.pi * c / 144) - 1.0
    d[0] = 0.0
    theta = -0.002 + 0.002 * np.sin(2 * np.pi * c / 144) + rng.normal(0, 2e-4, n_captures)
    theta[0] = 0.0
    truth = lab_truth(d, theta)
    clean = capture_data(truth, corner_sigma_px=0.0, tilt_sigma_deg=0.0, seed=seed)
    targets = ("moving", "stationary")
    corners = np.stack([clean.corners_px[n] for n in targets], axis=1)      # (C, T, K, 2)
    corners = corners[:, None] + rng.normal(0, FRAME_SIGMA_PX, (n_captures, FRAMES, *corners.shape[1:]))
    t_cap = T0_US + c.astype(np.int64) * EVERY_US
    frame_t = t_cap[:, None] + (np.arange(FRAMES) * 1e6 / FPS).astype(np.int64)
    n_samples = int((FRAMES + 1) / FPS * TILT_RATE_HZ)
    tilt_t = t_cap[:, None] - int(0.5e6 / FPS) + (np.arange(n_samples) * 1e6 / TILT_RATE_HZ).astype(np.int64)
    tilt = clean.tilt_deg[:, None] + rng.normal(0, TILT_SIGMA_DEG, (n_captures, n_samples, 2))
    return SyntheticCampaign(targets, frame_t, corners.astype(np.float32), tilt_t, tilt, d)


def write_captures(store: CampaignStore, camp: SyntheticCampaign, captures) -> None:
    """Append the detections and tilt readings of ``captures`` (in order) to ``store``."""
    caps = np.asarray(captures)
    n = len(caps) * FRAMES
    corners = camp.corners_px[caps].reshape(n, *camp.corners_px.shape[2:])
    frame = np.repeat(caps, FRAMES) * FRAMES + np.tile(np.arange(FRAMES), len(caps))
    store.append_detections(frame, camp.frame_time_us[caps].reshape(-1), np.repeat(caps, FRAMES),
                            list(camp.targets), corners,
                            np.full((n, len(camp.targets)), FrameStatus.OK, np.int8),
                            np.full((n, len(camp.targets)), 0.05, np.float32))
    tilt = camp.tilt_deg[caps].reshape(-1, 2)
    store.append_series("tilt", camp.tilt_time_us[caps].reshape(-1),
                        {"tilt_x_deg": tilt[:, 0], "tilt_y_deg": tilt[:, 1],
                         "temperature_c": np.full(len(tilt), 20.0)},
                        {"tilt_x_deg": ("deg", "tilt x"), "tilt_y_deg": ("deg", "tilt y"),
                         "temperature_c": ("degC", "temperature")})


def new_store(path: Path, camp: SyntheticCampaign, captures, yaml_text: str | None = None) -> CampaignStore:
    """A fresh store holding ``captures`` of ``camp``."""
    store = CampaignStore.create(str(path), campaign_yaml=yaml_text or campaign_yaml())
    for chunk in np.array_split(np.asarray(captures), max(1, len(captures) // 500)):
        write_captures(store, camp, chunk)
    return store


def process_once(store_path: str, method: str, mode: str) -> tuple[dict[str, float], str]:
    """One processing run through the flow's step functions (no Prefect): seconds per phase
    (open + plan, assemble, solve, compose + store, total) and the plan's kind."""
    from pipeline.processing import assemble, open_run, plan_run, solve_method, store_result

    times, t0 = {}, time.perf_counter()
    run = open_run(store_path)
    plan = plan_run(run, method, None, mode)
    times["plan"] = time.perf_counter() - t0
    if plan.kind != "up to date":
        t = time.perf_counter()
        data = assemble(run.store, run.campaign, None, None if plan.kind == "batch" else plan.window)
        times["assemble"], t = time.perf_counter() - t, time.perf_counter()
        result = solve_method(method, data, run.campaign, plan.held)
        times["solve"], t = time.perf_counter() - t, time.perf_counter()
        store_result(run.store, method, result, data, run.campaign_yaml, run.campaign, plan=plan)
        times["store"] = time.perf_counter() - t
    times["total"] = time.perf_counter() - t0
    return times, plan.kind


PHASES = ("plan", "assemble", "solve", "store", "total")


def time_size(n: int, method: str, work: Path, repeats: int) -> tuple[dict, dict]:
    """Median seconds per phase of an appended run and of a batch re-solve at N captures."""
    camp = make_campaign(n + APPEND * repeats, seed=n)
    path = work / f"n{n}.zarr"
    store = new_store(path, camp, np.arange(n))
    process_once(str(path), method, "batch")
    appended, batch = [], []
    for r in range(repeats):
        start = n + r * APPEND
        write_captures(store, camp, np.arange(start, start + APPEND))
        times, kind = process_once(str(path), method, "auto")
        assert kind == "incremental", kind
        appended.append(times)
    for _ in range(repeats):
        batch.append(process_once(str(path), method, "batch")[0])
    shutil.rmtree(path, ignore_errors=True)

    def median(runs):
        return {k: statistics.median(r[k] for r in runs) for k in PHASES}
    return median(appended), median(batch)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="50 and 200 captures")
    ap.add_argument("--method", default="graph")
    ap.add_argument("--repeats", type=int, default=REPEATS)
    ap.add_argument("--sizes", type=int, nargs="+", help="campaign lengths (default 50 500 5000)")
    args = ap.parse_args()
    sizes = args.sizes or ((50, 200) if args.quick else (50, 500, 5000))
    work = Path(tempfile.mkdtemp(prefix="hivbdm-incremental-"))
    try:
        print(f"method {args.method}: a run appending {APPEND} captures vs a batch re-solve of "
              f"all (median of {args.repeats}, seconds; plan = open the store, read the current "
              "result and the detected captures)")
        print(f"{'captures':>9} | {'appended: plan':>14} {'assemble':>9} {'solve':>7} {'store':>7} "
              f"{'total':>7} | {'batch: total':>12} {'solve':>7} {'store':>7} | {'ratio':>6}")
        for n in sizes:
            inc, bat = time_size(n, args.method, work, args.repeats)
            print(f"{n:>9} | {inc['plan']:>14.2f} {inc['assemble']:>9.2f} {inc['solve']:>7.2f} "
                  f"{inc['store']:>7.2f} {inc['total']:>7.2f} | {bat['total']:>12.2f} "
                  f"{bat['solve']:>7.2f} {bat['store']:>7.2f} | {bat['total'] / inc['total']:>6.1f}",
                  flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
