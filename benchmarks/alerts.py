"""Cost of evaluating a campaign's alert rules, as ``serve``'s tick and the flow's last task do.

A real store holds a ``results/graph`` of C captures (10-minute spacing, a slow creep plus
noise) and the six rules of configs/field-swing-bridge.yaml (no notify URLs: sending is the
network's time, not ours). Per C: the pure ``evaluate_alerts`` on inputs already read, and the
whole ``check_alerts`` (read the result, the frame index, the run and alert events, evaluate,
lock), median of N repeats.

    python benchmarks/alerts.py [--quick] [--repeats N]
"""

from __future__ import annotations

import argparse
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import xarray as xr

from pipeline.config import parse_campaign
from pipeline.processing import alert_inputs, check_alerts, evaluate_alerts
from stores import CampaignStore

T0_US = 1_780_000_000_000_000
STEP_US = 600_000_000                    # a capture every 10 minutes

CAMPAIGN = textwrap.dedent("""\
    name: bench-alerts
    camera:
      width: 2592
      height: 2048
      intrinsics: {fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}
    targets:
      moving:     {cols: 5, rows: 4, square_mm: 31.75, roi: [700, 850, 1060, 1230]}
      stationary: {cols: 5, rows: 4, square_mm: 31.75, roi: [1540, 850, 1900, 1230]}
    alerts:
      rules:
        - {name: dz-limit, kind: threshold, axis: dz, abs_above_mm: 5, consecutive: 3}
        - {name: settlement, kind: threshold, axis: dy, above_mm: 10}
        - {name: creep, kind: rate, axis: dy, above_mm_per_day: 1, over: 1d}
        - {name: board-lost, kind: target_lost, for: 1h}
        - {name: camera-silent, kind: no_capture, for: 30min}
        - {name: processing, kind: run_failed}
    """)


def results(n: int) -> xr.Dataset:
    rng = np.random.default_rng(0)
    time_ns = (np.datetime64(T0_US, "us") + np.arange(n) * np.timedelta64(STEP_US, "us"))
    attrs = {"units": "mm", "long_name": "displacement"}
    data = {f"d{a}_mm": ("capture", 0.02 * np.arange(n) / 144 + rng.normal(0, 0.1, n), attrs)
            for a in "xyz"}
    data["corners_moving"] = ("capture", np.full(n, 20, np.int16), {"units": "1", "long_name": "c"})
    return xr.Dataset(data, coords={
        "capture": ("capture", np.arange(n), {"long_name": "capture"}),
        "time": ("capture", time_ns.astype("datetime64[ns]"), {"long_name": "capture time"})})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="50 and 500 captures only")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    sizes = [50, 500] if args.quick else [50, 500, 5000, 12960]
    campaign = parse_campaign(CAMPAIGN, "bench.yaml")
    print("| captures | evaluate_alerts ms | check_alerts ms | transitions |")
    print("| ---: | ---: | ---: | ---: |")
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            store = CampaignStore.create(str(Path(tmp) / f"s{n}.zarr"), campaign_yaml=CAMPAIGN)
            store.write_results("graph", results(n))
            store.log_event("process", "completed", f"captures 0–{n - 1}")
            now_us = T0_US + n * STEP_US
            inputs = alert_inputs(store.read_results("graph"), np.zeros(0, np.int64),
                                  store.events(section="process"), ["moving"])
            pure, shell, count = [], [], 0
            for _ in range(args.repeats):
                t = time.perf_counter()
                evaluate_alerts(campaign.alerts, inputs, now_us, {})
                pure.append(time.perf_counter() - t)
                t = time.perf_counter()
                count += len(check_alerts(store, campaign, now_us))
                shell.append(time.perf_counter() - t)
            print(f"| {n} | {1e3 * np.median(pure):.2f} | {1e3 * np.median(shell):.1f} | {count} |")


if __name__ == "__main__":
    main()
