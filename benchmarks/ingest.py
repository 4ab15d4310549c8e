"""Camera ingest benchmark: the emulated GigE camera → gige plugin → bounded queue → campaign store.

    python benchmarks/ingest.py [--quick] [--seconds S] [--fps F] [--lost-ratio R ...]

Streams 2592×2048 Mono8 frames (the simulator's renders of ``--scenario``) over GigE Vision on
loopback for ``--seconds`` (60; ``--quick`` 10) per packet-loss ratio (0 and 0.001 by default).
A grab thread pushes frames into a bounded queue; a writer thread appends them to the store in
small batches (a full queue drops and counts frames instead of growing). UNREADABLE frames are
stored as blank frames flagged UNREADABLE, so every frame the camera sent has a row.

Measures, against the emulator's truth log: frames/s committed, frames lost (served but never
committed) and flagged, latency from exposure to commit (median, p95), CPU of the ingest and
emulator processes, peak RSS (and its growth over the second half of the run), bytes per frame
on disk, and the error of camera timestamps mapped to host time by a fitted offset and drift.
This is the camera half of issue 5's benchmark, without the acquisition engine (tilt and LVDT
are not running alongside).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.quality import FrameStatus  # noqa: E402
from plugins.base import SensorContext  # noqa: E402
from plugins.gige import GigECamera, GigEConfig  # noqa: E402
from stores.campaign import CampaignStore  # noqa: E402

READY_TIMEOUT_S = 300.0
RSS_SAMPLE_S = 0.5


@dataclass
class Run:
    """What one run measured."""

    lost_ratio: float
    seconds: float = 0.0
    served: int = 0
    received_ok: int = 0
    flagged: int = 0
    queue_drops: int = 0
    committed: int = 0
    committed_ok: int = 0
    lost: int = 0
    duplicates: int = 0
    latency_ms: list[float] = field(default_factory=list)
    arrival_ms: list[float] = field(default_factory=list)
    cpu_ingest: float = 0.0
    cpu_emulator: float = 0.0
    rss_peak_mib: float = 0.0
    rss_growth_mib: float = 0.0
    bytes_per_frame: float = 0.0
    clock: dict = field(default_factory=dict)
    faults: dict = field(default_factory=dict)


def fit_clock(camera_us: np.ndarray, host_us: np.ndarray) -> tuple[float, float]:
    """host ≈ offset + (1 + drift) · camera, fitted to the earliest arrivals (lower envelope).

    Arrival = exposure + transfer; the transfer delay is positive and noisy, so a least-squares
    fit is biased by its mean. Fit, keep the residuals in the lowest 20 %, fit again.
    """
    c = (camera_us - camera_us[0]).astype(float)
    h = (host_us - host_us[0]).astype(float)
    A = np.column_stack([np.ones_like(c), c])
    coef = np.linalg.lstsq(A, h, rcond=None)[0]
    low = h - A @ coef <= np.quantile(h - A @ coef, 0.2)
    coef = np.linalg.lstsq(A[low], h[low], rcond=None)[0]
    offset_us = host_us[0] + coef[0] - camera_us[0] * coef[1]
    return float(offset_us), float(coef[1] - 1.0)


def start_emulator(args, lost_ratio: float, truth: Path, cache: Path) -> subprocess.Popen:
    """The emulator subprocess, returned once it reports ready."""
    cmd = [sys.executable, "-m", "plugins.emulators.gige_camera", "--scenario", args.scenario,
           "--width", str(args.width), "--height", str(args.height), "--fps", str(args.fps),
           "--frames-per-capture", str(args.ring), "--lost-ratio", str(lost_ratio),
           "--cache", str(cache), "--truth", str(truth)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"emulator exited with {proc.wait()}")
        if line.startswith("{") and json.loads(line).get("event") == "ready":
            return proc
    proc.kill()
    raise RuntimeError("emulator not ready in time")


def grab(camera: GigECamera, fps: float, seconds: float, frames_q: queue.Queue, run: Run) -> None:
    """Grab thread: stream into the bounded queue; a full queue drops the frame and counts it."""
    stop_at = time.monotonic() + seconds
    for frame in camera.stream(fps):
        if frame.status == FrameStatus.OK:
            run.received_ok += 1
        else:
            run.flagged += 1
        try:
            frames_q.put_nowait(frame)
        except queue.Full:
            run.queue_drops += 1
        if time.monotonic() >= stop_at:
            break
    frames_q.put(None)


def write(store: CampaignStore, frames_q: queue.Queue, batch: int, shape: tuple[int, int],
          commits: list) -> None:
    """Writer thread: append up to ``batch`` queued frames per commit; record commit times."""
    blank = np.zeros(shape, np.uint8)
    done = False
    while not done:
        items = [frames_q.get()]
        while len(items) < batch:
            try:
                items.append(frames_q.get_nowait())
            except queue.Empty:
                break
        if items[-1] is None:
            done = True
            items.pop()
        if not items:
            continue
        store.append_frames(
            "camera", np.stack([f.image if f.image is not None else blank for f in items]),
            time_us=[f.time_us for f in items], capture=0, status=[f.status for f in items],
            camera_time_us=[f.camera_time_us for f in items])
        now_ns = time.time_ns()
        commits.extend((f.camera_time_us, f.time_us, f.status, now_ns) for f in items)


def sample_rss(procs: list[psutil.Process], stop: threading.Event, samples: list) -> None:
    while not stop.wait(RSS_SAMPLE_S):
        samples.append((time.monotonic(), [p.memory_info().rss for p in procs]))


def folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def run_once(args, lost_ratio: float, workdir: Path) -> Run:
    """One streaming run at ``lost_ratio``; the emulator is killed at the end whatever happens."""
    run = Run(lost_ratio)
    truth = workdir / f"truth-{lost_ratio}.jsonl"
    emulator = start_emulator(args, lost_ratio, truth, workdir / "renders")
    try:
        context = SensorContext("camera")
        camera = GigECamera(GigEConfig(device="127.0.0.1", packet_size=args.packet_size,
                                       buffers=args.buffers, frame_timeout_ms=1000), context)
        store = CampaignStore.create(workdir / f"ingest-{lost_ratio}.zarr", codec=args.codec)
        me, emu = psutil.Process(), psutil.Process(emulator.pid)
        frames_q: queue.Queue = queue.Queue(maxsize=args.queue)
        commits: list = []
        rss: list = []
        stop = threading.Event()
        with camera:
            cpu0 = (me.cpu_times(), emu.cpu_times())
            t0 = time.monotonic()
            threads = [threading.Thread(target=grab, args=(camera, args.fps, args.seconds,
                                                            frames_q, run)),
                       threading.Thread(target=write, args=(store, frames_q, args.batch,
                                                             (args.height, args.width), commits)),
                       threading.Thread(target=sample_rss, args=([me, emu], stop, rss))]
            for t in threads:
                t.start()
            threads[0].join()
            threads[1].join()
            run.seconds = time.monotonic() - t0
            cpu1 = (me.cpu_times(), emu.cpu_times())
            stop.set()
            threads[2].join()
        run.faults = dict(context.counters)
    finally:
        emulator.kill()
        emulator.wait()
    analyse(run, truth, commits, rss, cpu0, cpu1, workdir / f"ingest-{lost_ratio}.zarr")
    np.save(workdir / f"commits-{lost_ratio}.npy", np.asarray(commits, dtype=np.int64))
    return run


def analyse(run: Run, truth: Path, commits: list, rss: list, cpu0, cpu1, path: Path) -> None:
    """Join commits with the truth log; fill in losses, latencies, CPU, RSS, disk and clock."""
    served = {}
    for line in truth.read_text().splitlines():
        record = json.loads(line)
        if "frame_id" in record:
            served[record["camera_time_ns"] // 1000] = record
    committed = {}
    for camera_us, host_us, status, commit_ns in commits:
        if camera_us in committed:
            run.duplicates += 1
        committed[camera_us] = (host_us, status, commit_ns)
    first, last = min(committed), max(committed)
    window = {k: v for k, v in served.items() if first <= k <= last}   # served while streaming
    run.served = len(window)
    run.committed = len(commits)
    run.committed_ok = sum(1 for _, s, _ in committed.values() if s == FrameStatus.OK)
    run.lost = sum(1 for k in window if k not in committed)
    exposure, arrival, camera = [], [], []
    for camera_us, (host_us, status, commit_ns) in committed.items():
        record = served.get(camera_us)
        if record is None:
            continue
        run.latency_ms.append((commit_ns - record["host_time_ns"]) / 1e6)
        if status == FrameStatus.OK:
            run.arrival_ms.append((host_us - record["host_time_ns"] / 1e3) / 1e3)
            camera.append(camera_us)
            arrival.append(host_us)
            exposure.append(record["host_time_ns"] / 1e3)
    wall = run.seconds
    run.cpu_ingest = 100 * sum(b - a for a, b in zip(cpu0[0][:2], cpu1[0][:2])) / wall
    run.cpu_emulator = 100 * sum(b - a for a, b in zip(cpu0[1][:2], cpu1[1][:2])) / wall
    ingest_rss = np.array([s[1][0] for s in rss], float) / 2**20
    run.rss_peak_mib = float(ingest_rss.max())
    half = len(ingest_rss) // 2
    run.rss_growth_mib = float(ingest_rss[half:].max() - ingest_rss[:half].max())
    run.bytes_per_frame = folder_bytes(path / "raw" / "camera" / "frames") / max(run.committed, 1)
    if len(camera) >= 10:
        camera, arrival, exposure = (np.asarray(x, float) for x in (camera, arrival, exposure))
        offset_us, drift = fit_clock(camera.astype(np.int64), arrival.astype(np.int64))
        error_ms = (offset_us + (1 + drift) * camera - exposure) / 1e3
        run.clock = {"drift_ppm": drift * 1e6, "median_ms": float(np.median(np.abs(error_ms))),
                     "p95_ms": float(np.quantile(np.abs(error_ms), 0.95)),
                     "max_ms": float(np.max(np.abs(error_ms)))}


def table(runs: list[Run], args) -> str:
    """The results as a Markdown table, one column per run."""
    def q(values, p):
        return f"{np.quantile(values, p):.1f}" if values else "-"
    rows = [
        ("injected packet loss", lambda r: f"{100 * r.lost_ratio:g} %"),
        ("seconds streamed", lambda r: f"{r.seconds:.1f}"),
        ("frames served by the camera", lambda r: f"{r.served}"),
        ("frames committed (all statuses)", lambda r: f"{r.committed}"),
        ("committed frames/s", lambda r: f"{r.committed / r.seconds:.2f}"),
        ("whole frames committed, frames/s", lambda r: f"{r.committed_ok / r.seconds:.2f}"),
        ("flagged UNREADABLE (incomplete/timeout)", lambda r: f"{r.flagged}"),
        ("dropped by the full queue", lambda r: f"{r.queue_drops}"),
        ("served but never committed", lambda r: f"{r.lost}"),
        ("committed twice", lambda r: f"{r.duplicates}"),
        ("exposure → commit latency median, ms", lambda r: q(r.latency_ms, 0.5)),
        ("exposure → commit latency p95, ms", lambda r: q(r.latency_ms, 0.95)),
        ("exposure → host arrival median, ms", lambda r: q(r.arrival_ms, 0.5)),
        ("CPU ingest process, % of one core", lambda r: f"{r.cpu_ingest:.0f}"),
        ("CPU emulator process, % of one core", lambda r: f"{r.cpu_emulator:.0f}"),
        ("peak RSS ingest, MiB", lambda r: f"{r.rss_peak_mib:.0f}"),
        ("RSS growth 2nd half vs 1st, MiB", lambda r: f"{r.rss_growth_mib:+.0f}"),
        ("bytes per frame on disk", lambda r: f"{r.bytes_per_frame / 1e6:.2f} MB "
                                              f"({args.width * args.height / max(r.bytes_per_frame, 1):.2f}:1)"),
        ("fitted camera clock drift, ppm (true 20)", lambda r: f"{r.clock.get('drift_ppm', float('nan')):.1f}"),
        ("mapped camera time − exposure, median |ms|", lambda r: f"{r.clock.get('median_ms', float('nan')):.2f}"),
        ("mapped camera time − exposure, p95 |ms|", lambda r: f"{r.clock.get('p95_ms', float('nan')):.2f}"),
        ("faults counted by the plugin", lambda r: ", ".join(f"{k} {v}" for k, v in r.faults.items()) or "none"),
    ]
    lines = ["| measure | " + " | ".join(f"run {i + 1}" for i in range(len(runs))) + " |",
             "| --- |" + " --- |" * len(runs)]
    lines += [f"| {name} | " + " | ".join(fn(r) for r in runs) + " |" for name, fn in rows]
    return "\n".join(lines)


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 s per run")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--fps", type=float, default=22.0)
    parser.add_argument("--lost-ratio", type=float, nargs="+", default=[0.0, 0.001])
    parser.add_argument("--scenario", default="table4-x")
    parser.add_argument("--width", type=int, default=2592)
    parser.add_argument("--height", type=int, default=2048)
    parser.add_argument("--ring", type=int, default=10, help="distinct rendered frames served")
    parser.add_argument("--packet-size", type=int, default=8192)
    parser.add_argument("--buffers", type=int, default=16, help="Aravis stream buffers")
    parser.add_argument("--queue", type=int, default=32, help="grab → writer queue, frames")
    parser.add_argument("--batch", type=int, default=8, help="frames per store commit at most")
    parser.add_argument("--codec", default="zstd-1", help="store frame codec")
    parser.add_argument("--workdir", type=Path, default=None, help="keep stores and logs here")
    args = parser.parse_args(argv)
    if args.quick:
        args.seconds = min(args.seconds, 10.0)
        args.ring = min(args.ring, 4)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hivbdm-ingest-") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        runs = [run_once(args, ratio, workdir) for ratio in args.lost_ratio]
    print(f"GigE ingest: {args.width}x{args.height} Mono8 at {args.fps:g} fps, scenario "
          f"{args.scenario} ({args.ring} distinct renders), packet {args.packet_size} B, "
          f"{args.buffers} stream buffers, queue {args.queue}, commits of ≤ {args.batch} frames, "
          f"{os.cpu_count()} cores; camera → store without the acquisition engine")
    print(table(runs, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
