"""Detection throughput in-process and on a Dask LocalCluster of 1 and 2 workers, through the
processing flow's own detection (prefect-dask's DaskTaskRunner), and a capacity table.

A rendered archive (``longterm-6d``, the issue's 864-capture campaign, cut to ``--captures``
captures of ``--frames`` 5 MP frames; rendering is what limits the size here) is imported
once into a store; each row detects a fresh copy of it. The cluster is started before the
clock (a standing cluster is what a fleet runs on) and its workers import the detection stack
before it; the clock covers the flow's detection of every pending frame: planning ranges,
submitting them, reading frames on the workers, appending the rows in order. Each row's
detections are compared bit for bit with the in-process row. ``--kill`` adds a row in which
one of 2 worker processes is SIGKILLed mid-run: Dask re-runs its range elsewhere.

The capacity table comes from the 1-worker per-frame cost and the measured 2-worker
efficiency (speed-up / 2): frames per hour per worker core, and workers to re-process 90
days (130,000 frames of 5 MP) in one hour. This machine has 2 cores shared with other work:
quote the load printed with the table; re-run idle for a figure to publish.

    python benchmarks/cluster.py --quick            # 4 captures x 1 frame, threads, no kill
    python benchmarks/cluster.py                    # 24 captures x 5 frames, processes, --kill
    python benchmarks/cluster.py --captures 864 --frames 10    # the issue's archive (hours)
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import yaml

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")

ARCHIVE_FRAMES = 130_000        # 90 days, a capture every 10 minutes, 10 frames each
TARGET_HOURS = 1.0


def prepare_store(work: Path, captures: int, frames: int, range_captures: int) -> str:
    """The imported store of the rendered archive (cached in ``work`` by size)."""
    from pipeline.acquisition import import_archive
    from pipeline.simulation import make_scenario, write_archive
    from stores import CampaignStore

    base = work / f"longterm-{captures}x{frames}-r{range_captures}.zarr"
    if (base / ".complete").exists():
        return str(base)
    archive = work / f"archive-{captures}x{frames}"
    if not (archive / "frames.csv").exists():
        shutil.rmtree(archive, ignore_errors=True)
        t0 = time.perf_counter()
        write_archive(make_scenario("longterm-6d", captures=captures, frames_per_capture=frames,
                                    seed=3), archive, oracle=True)     # detection speed only
        print(f"rendered {captures * frames} frames in {time.perf_counter() - t0:.0f} s",
              flush=True)
    raw = yaml.safe_load((archive / "campaign.yaml").read_text())
    raw["processing"] = {**(raw.get("processing") or {}), "detect_range_captures": range_captures}
    shutil.rmtree(base, ignore_errors=True)
    store = CampaignStore.create(str(base), campaign_yaml=yaml.safe_dump(raw))
    import_archive(archive, store)
    (base / ".complete").write_text("")
    return str(base)


def _warm() -> int:
    """On a worker: import what a detection range needs, so the clock does not time imports."""
    import pipeline.processing.flows  # noqa: F401
    import stores  # noqa: F401

    return os.getpid()


def timed_detection(store_path: str, executor: dict) -> float:
    """Seconds the processing flow's detection takes on ``store_path`` (inside a flow run)."""
    from prefect import flow

    from pipeline.processing import open_run
    from pipeline.processing.flows import detect_pending, with_executor

    @flow(name="hivbdm-bench-detect")
    def bench_detect(path: str, executor: dict) -> float:
        run = with_executor(open_run(path), executor)
        t0 = time.perf_counter()
        detect_pending(run)
        return time.perf_counter() - t0

    return bench_detect(store_path, executor)


def same_detections(a: str, b: str) -> bool:
    from stores import CampaignStore

    da, db = CampaignStore.open(a).read_detections(), CampaignStore.open(b).read_detections()
    if da is None or db is None or len(da) != len(db):
        return False
    return all(np.array_equal(getattr(da, f), getattr(db, f), equal_nan=True)
               for f in ("frame", "capture", "corners_px", "status", "residual_px"))


def run_row(base: str, work: Path, label: str, workers: int, *, threads: bool,
            kill_after_s: float | None = None) -> dict:
    """One row: a fresh copy of the store detected in-process (``workers`` 0) or on a fresh
    LocalCluster of ``workers``; optionally one worker SIGKILLed after ``kill_after_s``."""
    copy = work / f"run-{label.replace(' ', '-')}.zarr"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(base, copy, ignore=shutil.ignore_patterns(".complete"))
    from stores import CampaignStore

    CampaignStore.open(str(copy), mode="a").clear_detections()     # a given store may have some
    killed = ""
    if workers == 0:
        wall = timed_detection(str(copy), {"executor": "local"})
    else:
        from distributed import Client, LocalCluster

        loopback = {} if threads else {"host": "127.0.0.1"}
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=not threads,
                          dashboard_address="127.0.0.1:0", **loopback) as cluster, \
                Client(cluster) as client:
            pids = client.run(_warm)
            timer = None
            if kill_after_s is not None and not threads:
                victim = min(pids.values())
                timer = threading.Timer(kill_after_s, os.kill, (victim, signal.SIGKILL))
                timer.start()
                killed = f"pid {victim} at {kill_after_s:.1f} s"
            wall = timed_detection(str(copy), {"executor": "dask",
                                               "dask_address": cluster.scheduler_address})
            if timer is not None:
                timer.cancel()
    return {"label": label, "workers": workers, "wall_s": wall, "path": str(copy),
            "killed": killed}


def one_range_difference(base: str, work: Path, ranged: str) -> str:
    """Detect a copy in-process as one range (tracking through every frame, as before ranges)
    and compare with the ranged detections: status equality and the largest corner change."""
    from pipeline import processing as P
    from stores import CampaignStore

    copy = work / "run-one-range.zarr"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(base, copy, ignore=shutil.ignore_patterns(".complete"))
    store = CampaignStore.open(str(copy), mode="a")
    store.clear_detections()
    campaign, _ = P.load_campaign_for(store)
    one = campaign.processing.model_copy(update={"detect_range_captures": 10**9})
    P.detect_frames(store, campaign.model_copy(update={"processing": one}),
                    P.pending_detection(store))
    a, b = CampaignStore.open(str(copy)).read_detections(), CampaignStore.open(ranged).read_detections()
    diff = np.abs(a.corners_px - b.corners_px).reshape(len(a), -1)
    changed = int(np.sum(np.nanmax(diff, axis=1) > 0))
    return (f"ranges of {campaign.processing.detect_range_captures} captures vs one range: status "
            f"{'equal' if np.array_equal(a.status, b.status) else 'DIFFERENT'}, largest corner "
            f"change {np.nanmax(diff):.4f} px, {changed} of {len(a)} frames changed at all")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 captures x 1 frame, threads, no kill")
    ap.add_argument("--captures", type=int, help="captures of the rendered archive (default 24)")
    ap.add_argument("--frames", type=int, help="frames per capture (default 5)")
    ap.add_argument("--range-captures", type=int, default=2,
                    help="processing.detect_range_captures of the store (default 2)")
    ap.add_argument("--store", help="an imported store to use instead of rendering one")
    ap.add_argument("--threads", action="store_true", help="workers as threads, not processes")
    ap.add_argument("--kill", action="store_true", help="add a row with a worker SIGKILLed")
    ap.add_argument("--work", default=None, help="folder for the archive and the copies")
    args = ap.parse_args(argv)
    captures = args.captures or (4 if args.quick else 24)
    frames = args.frames or (1 if args.quick else 5)
    threads = args.threads or args.quick
    kill = (args.kill or not args.quick) and not threads
    work = Path(args.work or f"/tmp/hivbdm-bench-cluster-{os.getuid()}")
    work.mkdir(parents=True, exist_ok=True)
    base = args.store or prepare_store(work, captures, frames, args.range_captures)

    from stores import CampaignStore

    n_frames = len(CampaignStore.open(base).frame_index("camera"))
    load_before = os.getloadavg()
    rows = [run_row(base, work, "in-process", 0, threads=threads)]
    for n in (1, 2):
        rows.append(run_row(base, work, f"dask {n}", n, threads=threads))
    if kill:
        half = rows[2]["wall_s"] / 2
        rows.append(run_row(base, work, "dask 2 kill", 2, threads=False, kill_after_s=half))
    load_after = os.getloadavg()

    one = rows[1]["wall_s"]
    print(f"\nDetection of {n_frames} frames of 5 MP ({Path(base).name}; workers as "
          f"{'threads' if threads else 'processes'}); load average before "
          f"{load_before[0]:.2f}, after {load_after[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'run':<14} {'workers':>7} {'wall s':>8} {'frames/s':>9} {'s/frame/worker':>15} "
          f"{'speed-up':>9} {'same as in-process':>19}  killed")
    for r in rows:
        same = "yes" if r["workers"] == 0 or same_detections(rows[0]["path"], r["path"]) else "NO"
        per = r["wall_s"] * max(r["workers"], 1) / n_frames
        print(f"{r['label']:<14} {r['workers']:>7} {r['wall_s']:>8.2f} {n_frames / r['wall_s']:>9.2f}"
              f" {per:>15.3f} {one / r['wall_s']:>8.2f}x {same:>19}  {r['killed']}")

    cost_s = one / n_frames                      # per frame, one worker core
    efficiency = min(1.0, (one / rows[2]["wall_s"]) / 2)
    per_hour = 3600.0 / cost_s
    need = math.ceil(ARCHIVE_FRAMES / (per_hour * TARGET_HOURS * efficiency))
    print("\nCapacity (from the 1-worker cost and the 2-worker efficiency above; tracked "
          "frames, this load)")
    print(f"{'s/frame per worker core':<44} {cost_s:>10.3f}")
    print(f"{'frames/hour per worker core':<44} {per_hour:>10.0f}")
    print(f"{'2-worker efficiency (speed-up / 2)':<44} {efficiency:>10.2f}")
    print(f"{'workers for 130,000 frames in 1 hour':<44} {need:>10d}")
    if not args.quick:
        print("\n" + one_range_difference(base, work, rows[0]["path"]))
    return 0 if all(r["workers"] == 0 or same_detections(rows[0]["path"], r["path"])
                    for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
