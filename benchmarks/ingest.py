"""Ingest benchmark: the emulated GigE camera (and CX-1, LVDT) → plugins → campaign store.

    python benchmarks/ingest.py [--quick] [--seconds S] [--fps F] [--lost-ratio R ...]
                                [--mode engine|direct|grab ...] [--outage S]
                                [--pixel-format Mono8 BayerRG8 ...]

Streams 2592×2048 frames (the simulator's renders of ``--scenario``) over GigE Vision on
loopback for ``--seconds`` (60; ``--quick`` 10) per pixel format (Mono8 from a mono camera and
BayerRG8 from a colour one, whose frames are the scenario's RGGB mosaics), packet-loss ratio
(0 and 0.001) and mode:

- ``engine``: through the acquisition engine (pipeline.acquisition._engine.Acquisition) in back-to-back
  captures of ``--burst`` frames cut from one continuous camera stream, with the CX-1 emulator
  streaming tilt at 100 Hz over TCP and the Modbus LVDT emulator polled at 10 Hz, each
  emulator in its own process;
- ``bursts``: the same, with the engine starting and stopping the camera for each burst (its
  mode for schedules with long gaps);
- ``direct``: the gige plugin's continuous stream into a bounded queue and a writer thread that
  commits up to ``--batch`` frames per append (camera → store alone);
- ``grab``: the same stream with the frames discarded (what the camera side costs).

``--outage S`` takes the camera off the network for S seconds a third into each engine run.

Measured against the emulators' truth logs: frames/s committed, frames lost (served but never
committed) and flagged, latency from exposure to commit (median, p95), CPU of the ingest and
emulator processes, peak RSS and its growth over the run, bytes per frame on disk, and the
error of the frame times (camera timestamps mapped to host time by the fitted offset and drift)
against the true exposure times; in engine mode also tilt and LVDT rates and tilt time lag.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import queue
import shutil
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

from pipeline.acquisition import Acquisition, fit_camera_clock
from pipeline.core import COLOR_FILTERS, FrameStatus, Series
from plugins.base import SensorContext
from plugins.cx1 import CX1Tilt
from plugins.emulators.rig import stop
from plugins.gige import DTYPES, GigECamera, GigEConfig, format_color_filter
from plugins.lvdt_modbus import ModbusLvdt
from stores import CampaignStore

READY_TIMEOUT_S = 300.0
RSS_SAMPLE_S = 0.5
PORT_RETRY_S = 1.0
LVDT_REGISTER, LVDT_DATATYPE = 2, "float32"     # the LVDT emulator's float32 mm register


@dataclass
class Run:
    """What one run measured."""

    mode: str
    lost_ratio: float
    pixel_format: str = "Mono8"
    outage_s: float = 0.0
    seconds: float = 0.0
    served: int = 0
    committed: int = 0
    committed_ok: int = 0
    flagged: int = 0
    queue_drops: int = 0
    lost: int = 0
    duplicates: int = 0
    latency_ms: list[float] = field(default_factory=list)
    time_error_ms: list[float] = field(default_factory=list)
    clock_ppm: float = float("nan")
    cpu: dict[str, float] = field(default_factory=dict)
    rss_peak_mib: float = 0.0
    rss_growth_mib: float = 0.0
    bytes_per_frame: float = 0.0
    faults: dict = field(default_factory=dict)
    tilt_hz: float = float("nan")
    tilt_lag_ms: list[float] = field(default_factory=list)
    lvdt_hz: float = float("nan")
    stream_fps: float = float("nan")


class CommitTimes:
    """The campaign store, recording the wall time at which each frame append returned."""

    def __init__(self, store: CampaignStore):
        self._store = store
        self.commits: list[tuple[int, int, int, int]] = []

    def __getattr__(self, name):
        return getattr(self._store, name)

    def append_frames(self, section, frames, time_us, capture, status, camera_time_us=None,
                      **kw):
        rows = self._store.append_frames(section, frames, time_us, capture, status,
                                         camera_time_us=camera_time_us, **kw)
        now_ns = time.time_ns()
        n = len(rows)
        per = [np.broadcast_to(np.asarray(v, dtype=np.int64), (n,))
               for v in (-1 if camera_time_us is None else camera_time_us, time_us, status)]
        self.commits.extend((int(c), int(t), int(s), now_ns) for c, t, s in zip(*per))
        return rows


def spawn(args: list[str], ready) -> subprocess.Popen:
    """An emulator subprocess, returned with the first stdout line ``ready`` accepts.

    A camera emulator that finds its address taken (another one still running) is retried.
    """
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        with tempfile.TemporaryFile("w+") as err:
            proc = subprocess.Popen([sys.executable, "-m", *args], cwd=REPO,
                                    stdout=subprocess.PIPE, stderr=err, text=True)
            line = proc.stdout.readline()
            while line and not ready(line.strip()):
                line = proc.stdout.readline()
            if line:
                proc.first_line = line.strip()
                return proc
            code = proc.wait()
            err.seek(0)
            message = err.read()
        if "in use" not in message:
            raise RuntimeError(f"{args[0]} exited with {code}: {message.strip()[-500:]}")
        time.sleep(PORT_RETRY_S)
    raise RuntimeError(f"{args[0]} not ready in time")


def camera_ready(line: str) -> bool:
    return line.startswith("{") and json.loads(line).get("event") == "ready"


def camera_color(pixel_format: str) -> str:
    """The ``camera.color`` of a camera sending ``pixel_format`` (BayerRG8 → bayer_rg)."""
    pattern = format_color_filter(pixel_format)
    return next(color for color, filt in COLOR_FILTERS.items() if filt == pattern)


def start_camera(args, pixel_format: str, lost_ratio: float, truth: Path, cache: Path,
                 *extra: str) -> subprocess.Popen:
    """The emulated camera: a mono one, or a colour one of ``pixel_format``'s pattern."""
    return spawn(["plugins.emulators.gige_camera", "--scenario", args.scenario,
                  "--width", str(args.width), "--height", str(args.height), "--fps", str(args.fps),
                  "--frames-per-capture", str(args.ring), "--lost-ratio", str(lost_ratio),
                  "--color", camera_color(pixel_format), "--cache", str(cache),
                  "--truth", str(truth), *extra], camera_ready)


def camera_outage(procs: list, restart, at_s: float, for_s: float, truth: Path,
                  done: threading.Event) -> None:
    """Take the camera off the network at ``at_s`` for ``for_s``; it keeps its clock."""
    if done.wait(at_s):
        return
    procs[0].kill()
    procs[0].wait()
    done.wait(for_s)
    start = json.loads(truth.read_text().splitlines()[0])
    procs[0] = restart("--boot-ns", str(start["boot_ns"]))


def make_camera(args, pixel_format: str) -> tuple[GigECamera, SensorContext]:
    context = SensorContext("camera")
    config = GigEConfig(device="127.0.0.1", pixel_format=pixel_format,
                        packet_size=args.packet_size, buffers=args.buffers, frame_timeout_ms=1000)
    return GigECamera(config, context), context


class Monitor:
    """CPU time and RSS of the ingest process and the emulators over a run."""

    def __init__(self, procs: dict[str, int]):
        self.procs = {name: psutil.Process(pid) for name, pid in procs.items()}
        self.rss: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        me = self.procs["ingest"]
        while not self._stop.wait(RSS_SAMPLE_S):
            self.rss.append(me.memory_info().rss)

    def __enter__(self):
        self._cpu0 = {n: sum(p.cpu_times()[:2]) for n, p in self.procs.items()}
        self._t0 = time.monotonic()
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self.wall_s = time.monotonic() - self._t0
        self.cpu = {}
        for name, proc in self.procs.items():
            try:
                self.cpu[name] = 100 * (sum(proc.cpu_times()[:2]) - self._cpu0[name]) / self.wall_s
            except psutil.NoSuchProcess:             # the camera taken off by an outage
                self.cpu[name] = float("nan")
        self._stop.set()
        self._thread.join()


def grab(camera: GigECamera, fps: float, seconds: float, frames_q: queue.Queue, run: Run) -> None:
    """Direct mode, grab thread: stream into the bounded queue; full queue → drop and count."""
    stop_at = time.monotonic() + seconds
    for frame in camera.stream(fps):
        if frame.status != FrameStatus.OK:
            run.flagged += 1
        try:
            frames_q.put_nowait(frame)
        except queue.Full:
            run.queue_drops += 1
        if time.monotonic() >= stop_at:
            break
    frames_q.put(None)


def write(store, frames_q: queue.Queue, batch: int, shape: tuple[int, int],
          dtype: np.dtype) -> None:
    """Direct mode, writer thread: append up to ``batch`` queued frames per commit."""
    blank = np.zeros(shape, dtype)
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
        if items:
            store.append_frames(
                "camera", np.stack([f.image if f.image is not None else blank for f in items]),
                time_us=[f.time_us for f in items], capture=0, status=[f.status for f in items],
                camera_time_us=[f.camera_time_us for f in items])


class NoStore:
    """Grab mode's sink: takes frames and keeps nothing (the camera side alone)."""

    def append_frames(self, section, frames, *args, **kw) -> range:
        return range(len(frames))


def fresh(*paths: Path) -> None:
    """Remove what an earlier run left in ``--workdir`` (truth logs append, stores extend)."""
    for path in paths:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def run_direct(args, pixel_format: str, lost_ratio: float, workdir: Path, *,
               keep: bool = True) -> Run:
    """Camera → bounded queue → batched appends (or nothing), for ``--seconds``."""
    mode = "direct" if keep else "grab"
    run = Run(mode, lost_ratio, pixel_format)
    name = f"{mode}-{pixel_format}-{lost_ratio}"
    truth = workdir / f"truth-{name}.jsonl"
    fresh(truth, workdir / f"{name}.zarr")
    emulator = start_camera(args, pixel_format, lost_ratio, truth, workdir / "renders")
    try:
        camera, context = make_camera(args, pixel_format)
        path = workdir / f"{name}.zarr"
        store = CommitTimes(CampaignStore.create(path, codec=args.codec) if keep else NoStore())
        frames_q: queue.Queue = queue.Queue(maxsize=args.queue)
        with camera, Monitor({"ingest": os.getpid(), "camera emulator": emulator.pid}) as mon:
            threads = [threading.Thread(target=grab, args=(camera, args.fps, args.seconds,
                                                            frames_q, run)),
                       threading.Thread(target=write, args=(store, frames_q, args.batch,
                                                             (args.height, args.width),
                                                             DTYPES[pixel_format]))]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        run.faults = dict(context.counters)
    finally:
        emulator.kill()
        emulator.wait()
    finish(run, mon, store, truth, path, mapped=False)
    return run


def run_engine(args, pixel_format: str, lost_ratio: float, workdir: Path,
               mode: str = "engine") -> Run:
    """The acquisition engine with camera, CX-1 at 100 Hz and LVDT at 10 Hz, for ``--seconds``."""
    run = Run(mode, lost_ratio, pixel_format, outage_s=args.outage)
    name = f"{mode}-{pixel_format}-{lost_ratio}"
    truth = workdir / f"truth-{name}.jsonl"
    tilt_truth, lvdt_truth = workdir / "cx1-truth.csv", workdir / "lvdt-truth.csv"
    fresh(truth, tilt_truth, lvdt_truth, workdir / f"{name}.zarr")
    procs = [start_camera(args, pixel_format, lost_ratio, truth, workdir / "renders")]
    continuous = mode == "engine"
    done = threading.Event()
    outage = threading.Thread(target=camera_outage, args=(
        procs, lambda *extra: start_camera(args, pixel_format, lost_ratio, truth,
                                           workdir / "renders", *extra),
        args.seconds / 3, args.outage, truth, done))
    try:
        procs.append(spawn(["plugins.emulators.cx1", "--tcp", "0", "--rate", "100",
                            "--truth", str(tilt_truth)], lambda line: "://" in line))
        procs.append(spawn(["plugins.emulators.modbus_lvdt", "--tcp", "0",
                            "--truth", str(lvdt_truth)], str.isdigit))
        camera, _ = make_camera(args, pixel_format)
        series = {
            "tilt": CX1Tilt(CX1Tilt.Config(port=procs[1].first_line, rate_hz=100),
                            SensorContext("tilt")),
            "lvdt": ModbusLvdt(ModbusLvdt.Config(port=int(procs[2].first_line),
                                                 register=LVDT_REGISTER, datatype=LVDT_DATATYPE,
                                                 rate_hz=10), SensorContext("lvdt")),
        }
        path = workdir / f"{name}.zarr"
        store = CommitTimes(CampaignStore.create(path, codec=args.codec))
        bursts = max(1, round(args.seconds * args.fps / args.burst))
        engine = Acquisition(camera, series, store, burst_frames=args.burst, burst_fps=args.fps,
                             every_s=0.0, captures=bursts, back_to_back=True,
                             continuous=continuous, frame_shape=(args.height, args.width),
                             queue_frames=args.queue)
        names = {"ingest": os.getpid(), "camera emulator": procs[0].pid,
                 "cx1 emulator": procs[1].pid, "lvdt emulator": procs[2].pid}
        with Monitor(names) as mon:
            if args.outage > 0:
                outage.start()
            report = engine.run()
    finally:
        done.set()
        if outage.is_alive():
            outage.join()
        for proc in procs:
            stop(proc)
    run.queue_drops = report.frames_dropped
    run.faults = dict(report.camera_faults)
    finish(run, mon, store, truth, path, mapped=True)
    tilt, lvdt = store.read_series("tilt"), store.read_series("lvdt")
    span_s = mon.wall_s
    run.tilt_hz = len(tilt) / span_s
    run.lvdt_hz = len(lvdt) / span_s
    run.tilt_lag_ms = tilt_lag_ms(tilt, tilt_truth)
    return run


def tilt_lag_ms(stored: Series, truth_csv: Path) -> list[float]:
    """Stored tilt time minus the emulator's send time of the same sentence (matched by value)."""
    sent: dict[tuple[float, float], list[int]] = {}
    with open(truth_csv) as fh:
        for row in csv.DictReader(fh):
            if row["status"] == "ok":
                key = (round(float(row["tilt_x_deg"]), 4), round(float(row["tilt_y_deg"]), 4))
                sent.setdefault(key, []).append(int(row["time_us"]))
    lags = []
    for x, y, t in zip(stored.variables["tilt_x_deg"], stored.variables["tilt_y_deg"], stored.time_us):
        times = sent.get((round(float(x), 4), round(float(y), 4)))
        if times:
            lags.append((int(t) - min(times, key=lambda s: abs(s - int(t)))) / 1e3)
    return lags


def served_frames(truth: Path) -> dict[int, dict]:
    """The camera emulator's truth records by camera timestamp (µs)."""
    records = (json.loads(line) for line in truth.read_text().splitlines())
    return {r["camera_time_ns"] // 1000: r for r in records if "frame_id" in r}


def finish(run: Run, mon: Monitor, store: CommitTimes, truth: Path, path: Path, *,
           mapped: bool) -> None:
    """Join the commits with the truth: losses, latency, time error, CPU, RSS and disk."""
    served = served_frames(truth)
    commits = store.commits
    committed = {}
    for camera_us, time_us, status, commit_ns in commits:
        if camera_us >= 0:
            run.duplicates += camera_us in committed
            committed[camera_us] = (time_us, status, commit_ns)
    run.seconds = mon.wall_s
    run.committed = len(commits)
    run.committed_ok = sum(1 for c in commits if c[2] == FrameStatus.OK)
    run.flagged = max(run.flagged, run.committed - run.committed_ok)
    if committed:
        first, last = min(committed), max(committed)
        window = [k for k in served if first <= k <= last]
        run.served = len(window)
        run.lost = sum(1 for k in window if k not in committed)
        if last > first:
            run.stream_fps = (len(committed) - 1) / ((last - first) / 1e6)
    pairs = [(c, t, s, n, served[c]["host_time_ns"] / 1e3) for c, (t, s, n) in committed.items()
             if c in served]
    run.latency_ms = [(n / 1e3 - exposure_us) / 1e3 for _, _, _, n, exposure_us in pairs]
    ok = [(c, t, e) for c, t, s, _, e in pairs if s == FrameStatus.OK]
    if len(ok) >= 3:
        cam, host, exposure = (np.asarray(v) for v in zip(*ok))
        if not mapped:                       # direct mode stores arrival: map it like the engine
            clock = fit_camera_clock(cam.astype(np.int64), host.astype(np.int64))
            host = clock.to_host(cam)
        run.time_error_ms = list((host - exposure) / 1e3)
        clock = fit_camera_clock(cam.astype(np.int64), host.astype(np.int64))
        run.clock_ppm = (1.0 / clock.slope - 1.0) * 1e6
    run.cpu = mon.cpu
    rss = np.asarray(mon.rss, float) / 2**20
    if len(rss):
        run.rss_peak_mib = float(rss.max())
        half = len(rss) // 2
        run.rss_growth_mib = float(rss[half:].max() - rss[:max(half, 1)].max())
    frames_dir = path / "raw" / "camera" / "frames"
    disk = sum(f.stat().st_size for f in frames_dir.rglob("*") if f.is_file()) \
        if frames_dir.exists() else float("nan")
    run.bytes_per_frame = disk / max(run.committed, 1)


def fmt_q(values: list[float], p: float, digits: int = 1) -> str:
    return f"{np.quantile(np.abs(values) if p < 0 else values, abs(p)):.{digits}f}" \
        if len(values) else "-"


def table(runs: list[Run], args) -> str:
    """The results as a Markdown table, one column per run."""
    pixels = args.width * args.height
    rows = [
        ("mode", lambda r: r.mode),
        ("pixel format", lambda r: r.pixel_format),
        ("injected packet loss", lambda r: f"{100 * r.lost_ratio:g} %"),
        ("camera off the network, s", lambda r: f"{r.outage_s:g}"),
        ("seconds", lambda r: f"{r.seconds:.1f}"),
        ("frames served by the camera", lambda r: f"{r.served}"),
        ("frames committed (all statuses)", lambda r: f"{r.committed}"),
        ("committed frames/s", lambda r: f"{r.committed / r.seconds:.2f}"),
        ("whole frames committed/s", lambda r: f"{r.committed_ok / r.seconds:.2f}"),
        ("committed frames/s, first → last frame", lambda r: f"{r.stream_fps:.2f}"),
        ("flagged UNREADABLE (stored blank)", lambda r: f"{r.flagged}"),
        ("dropped by the full queue", lambda r: f"{r.queue_drops}"),
        ("served but never committed", lambda r: f"{r.lost}"),
        ("committed twice", lambda r: f"{r.duplicates}"),
        ("exposure → commit, median ms", lambda r: fmt_q(r.latency_ms, 0.5)),
        ("exposure → commit, p95 ms", lambda r: fmt_q(r.latency_ms, 0.95)),
        ("frame time − exposure, median |ms|", lambda r: fmt_q(r.time_error_ms, -0.5, 2)),
        ("frame time − exposure, p95 |ms|", lambda r: fmt_q(r.time_error_ms, -0.95, 2)),
        ("camera clock rate error fitted, ppm (true +20)", lambda r: f"{r.clock_ppm:.0f}"),
        ("CPU, % of one core", lambda r: ", ".join(f"{k} {v:.0f}" for k, v in r.cpu.items())),
        ("peak RSS ingest, MiB", lambda r: f"{r.rss_peak_mib:.0f}"),
        ("RSS growth 2nd half vs 1st, MiB", lambda r: f"{r.rss_growth_mib:+.0f}"),
        ("bytes per frame on disk", lambda r: f"{r.bytes_per_frame / 1e6:.2f} MB ("
         f"{pixels * DTYPES[r.pixel_format].itemsize / max(r.bytes_per_frame, 1):.2f}:1)"),
        ("tilt samples/s stored", lambda r: f"{r.tilt_hz:.1f}"),
        ("tilt time − sent, median |ms|", lambda r: fmt_q(r.tilt_lag_ms, -0.5, 2)),
        ("LVDT samples/s stored", lambda r: f"{r.lvdt_hz:.1f}"),
        ("camera faults counted", lambda r: ", ".join(f"{k} {v}" for k, v in r.faults.items())
         or "none"),
    ]
    lines = ["| measure | " + " | ".join(f"run {i + 1}" for i in range(len(runs))) + " |",
             "| --- |" + " --- |" * len(runs)]
    lines += [f"| {name} | " + " | ".join(fn(r) for r in runs) + " |" for name, fn in rows]
    return "\n".join(lines)


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 s per run, 4 distinct renders")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--fps", type=float, default=22.0)
    parser.add_argument("--lost-ratio", type=float, nargs="+", default=[0.0, 0.001])
    parser.add_argument("--mode", nargs="+", choices=("engine", "bursts", "direct", "grab"),
                        default=["engine"], help="grab: the camera side alone, frames discarded")
    parser.add_argument("--pixel-format", nargs="+", default=["Mono8", "BayerRG8"],
                        choices=tuple(DTYPES), help="one run each: Mono* from a mono camera, "
                        "Bayer* from a colour camera of that pattern")
    parser.add_argument("--scenario", default="table4-x")
    parser.add_argument("--width", type=int, default=2592)
    parser.add_argument("--height", type=int, default=2048)
    parser.add_argument("--ring", type=int, default=10, help="distinct rendered frames served")
    parser.add_argument("--packet-size", type=int, default=8192)
    parser.add_argument("--buffers", type=int, default=16, help="Aravis stream buffers")
    parser.add_argument("--queue", type=int, default=32, help="grab → writer queue, frames")
    parser.add_argument("--burst", type=int, default=22,
                        help="engine modes: frames per capture (bursts mode queues a burst "
                             "at once, and drops what exceeds --queue)")
    parser.add_argument("--batch", type=int, default=8, help="direct mode: frames per append")
    parser.add_argument("--outage", type=float, default=0.0, metavar="S",
                        help="engine modes: take the camera off the network for S seconds "
                             "at a third of each run")
    parser.add_argument("--codec", default="zstd-1", help="store frame codec")
    parser.add_argument("--workdir", type=Path, default=None, help="keep stores and logs here")
    args = parser.parse_args(argv)
    if args.quick:
        args.seconds = min(args.seconds, 10.0)
        args.ring = min(args.ring, 4)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    runners = {"engine": run_engine, "bursts": lambda *a: run_engine(*a, mode="bursts"),
               "direct": run_direct,
               "grab": lambda *a: run_direct(*a, keep=False)}
    with tempfile.TemporaryDirectory(prefix="hivbdm-ingest-") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        runs = [runners[mode](args, pixel_format, ratio, workdir)
                for pixel_format in args.pixel_format for mode in args.mode
                for ratio in args.lost_ratio]
    formats = " and ".join(args.pixel_format)
    print(f"GigE ingest: {args.width}x{args.height} {formats} at {args.fps:g} fps from the "
          f"emulated camera, scenario {args.scenario} ({args.ring} distinct renders), packets of "
          f"{args.packet_size} B, {args.buffers} stream buffers, queue {args.queue} frames, "
          f"engine captures of {args.burst}, direct appends of ≤ {args.batch}, codec {args.codec}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    print(table(runs, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
