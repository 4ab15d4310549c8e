"""Campaign store benchmarks: frame codecs on 5 MP frames, and import memory vs archive size.

    python benchmarks/store.py [--quick] [--frames N] [--repeats R] [--import-size WxH]

Table 1: append (batches of ``--batch`` frames, one chunk per frame) and read speed, and
bytes per frame on disk, per codec; median of ``--repeats`` runs on 2592×2048 uint8 frames
(two checkerboards on a gradient, Gaussian noise σ 3, a different noise draw per frame).
Table 2: peak RSS of ``import_archive`` in a fresh process for a 50- and a 400-frame archive
(streaming means the two stay within ~20%); also the peak above the process's RSS just
before the import started.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.acquisition import format_time_us
from stores import CampaignStore

CODECS = ("zstd-1", "blosc-lz4", "blosc-zstd1", "zstd-3", "none")
T0_US = 1_780_300_800_000_000


def checkerboard_frames(n: int, height: int = 2048, width: int = 2592, seed: int = 0) -> np.ndarray:
    """``n`` uint8 frames: two 5×6-square boards on a soft gradient, noise σ 3."""
    y, x = np.mgrid[0:height, 0:width]
    base = 90 + 40 * (x / width) + 20 * (y / height)
    for x0, y0, sq in ((width // 5, height // 3, 60), (3 * width // 5, height // 3, 60)):
        inside = (x >= x0) & (x < x0 + 6 * sq) & (y >= y0) & (y < y0 + 5 * sq)
        dark = (((x - x0) // sq + (y - y0) // sq) % 2 == 0) & inside
        base = np.where(inside, np.where(dark, 30.0, 220.0), base)
    rng = np.random.default_rng(seed)
    return np.stack([np.clip(base + rng.normal(0, 3, base.shape), 0, 255).astype(np.uint8)
                     for _ in range(n)])


def frames_bytes(store_path: str) -> int:
    root = Path(store_path) / "raw" / "camera" / "frames"
    return sum(f.stat().st_size for f in root.rglob("*") if f.is_file() and f.name != "zarr.json")


def bench_codec(codec: str, frames: np.ndarray, n_frames: int, batch: int, workdir: Path) -> dict:
    """One run: append ``n_frames`` (cycling ``frames``), then read them all back."""

    path = str(workdir / f"{codec}.zarr")
    shutil.rmtree(path, ignore_errors=True)
    store = CampaignStore.create(path, codec=codec)
    t = time.perf_counter()
    for start in range(0, n_frames, batch):
        idx = [(start + k) % len(frames) for k in range(min(batch, n_frames - start))]
        store.append_frames("camera", frames[idx], T0_US + start + np.arange(len(idx)), 0, 0)
    write_s = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(n_frames):
        store.read_frame("camera", i)
    read_s = time.perf_counter() - t
    size = frames_bytes(path)
    shutil.rmtree(path, ignore_errors=True)
    return {"write_fps": n_frames / write_s, "read_fps": n_frames / read_s, "bytes": size / n_frames}


def codec_table(n_frames: int, repeats: int, batch: int) -> None:
    frames = checkerboard_frames(4)
    raw = frames[0].nbytes
    print(f"\nTable 1. Frame codecs: {n_frames} frames of 2592x2048 uint8 (noise σ 3), "
          f"one chunk per frame, median of {repeats} runs")
    print(f"{'codec':<12} {'batch':>5} {'write fps':>10} {'ms/frame':>9} {'read fps':>9} "
          f"{'bytes/frame':>12} {'ratio':>6}")
    runs_of = [(codec, batch) for codec in CODECS] + [("zstd-1", 1)]
    with tempfile.TemporaryDirectory(prefix="hivbdm-bench-") as tmp:
        for codec, size in runs_of:
            runs = [bench_codec(codec, frames, n_frames, size, Path(tmp)) for _ in range(repeats)]
            w = statistics.median(r["write_fps"] for r in runs)
            rd = statistics.median(r["read_fps"] for r in runs)
            b = statistics.median(r["bytes"] for r in runs)
            print(f"{codec:<12} {size:>5} {w:>10.1f} {1000 / w:>9.1f} {rd:>9.1f} {b:>12.0f} "
                  f"{raw / b:>6.2f}")


# VmHWM, not ru_maxrss: Linux carries ru_maxrss of the forking parent across exec.
CHILD = """
import json, sys
from pipeline.acquisition import import_archive
from stores import CampaignStore
def status_kb(key):
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith(key + ":"))
store = CampaignStore.create(sys.argv[2])
before = status_kb("VmRSS")
report = import_archive(sys.argv[1], store)
print(json.dumps({"frames": report.frames_added, "before_kb": before, "peak_kb": status_kb("VmHWM")}))
"""


def write_small_archive(root: Path, n: int, width: int, height: int) -> None:
    """An archive of ``n`` noisy frames (PNG) in bursts of 10, with tilt: for the RSS test."""
    import cv2


    (root / "frames").mkdir(parents=True)
    (root / "campaign.yaml").write_text(
        f"name: rss\ncamera:\n  plugin: replay\n  width: {width}\n  height: {height}\n"
        f"  intrinsics: {{fx: 1000.0, fy: 1000.0, cx: {width / 2}, cy: {height / 2}}}\n"
        "targets:\n  moving: {cols: 5, rows: 4, square_mm: 10.0}\n"
        "  stationary: {cols: 4, rows: 3, square_mm: 10.0}\n")
    rng = np.random.default_rng(1)
    rows, tilt = ["time,capture,file"], ["time,tilt_x_deg,tilt_y_deg,temperature_c"]
    for i in range(n):
        name = f"frames/{i:05d}.png"
        cv2.imwrite(str(root / name), rng.integers(0, 256, (height, width), dtype=np.uint8))
        stamp = format_time_us(T0_US + i * 100_000)
        rows.append(f"{stamp},{i // 10},{name}")
        tilt.append(f"{stamp},0.01,-0.02,20.0")
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    (root / "tilt.csv").write_text("\n".join(tilt) + "\n")


def import_rss_table(counts: list[int], width: int, height: int) -> None:
    print(f"\nTable 2. Import peak RSS (fresh process, VmHWM), {width}x{height} uint8 PNG frames")
    print(f"{'frames':>7} {'archive MB':>11} {'peak RSS MB':>12} {'peak above start MB':>20} {'s':>6}")
    peaks = []
    with tempfile.TemporaryDirectory(prefix="hivbdm-rss-") as tmp:
        for n in counts:
            archive, store = Path(tmp) / f"a{n}", Path(tmp) / f"s{n}.zarr"
            write_small_archive(archive, n, width, height)
            size = sum(f.stat().st_size for f in archive.rglob("*") if f.is_file())
            t = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", CHILD, str(archive), str(store)],
                                 capture_output=True, text=True, check=True)
            secs = time.perf_counter() - t
            r = json.loads(out.stdout.strip().splitlines()[-1])
            assert r["frames"] == n
            peaks.append(r["peak_kb"])
            print(f"{n:>7} {size / 1e6:>11.1f} {r['peak_kb'] / 1024:>12.1f} "
                  f"{(r['peak_kb'] - r['before_kb']) / 1024:>20.1f} {secs:>6.1f}")
    print(f"peak RSS ratio {counts[-1]} vs {counts[0]} frames: {peaks[-1] / peaks[0]:.3f} (streaming: < 1.2)")


def small_writes_table(calls: int) -> None:
    """Latency of the small appends the acquisition engine makes (each one commits)."""

    print(f"\nTable 3. Small committed writes, local store, median of {calls} calls")
    print(f"{'operation':<44} {'ms/call':>8}")
    with tempfile.TemporaryDirectory(prefix="hivbdm-small-") as tmp:
        store = CampaignStore.create(str(Path(tmp) / "s.zarr"))
        ops = {
            "append_series tilt (10 samples, 3 variables)": lambda i: store.append_series(
                "tilt", T0_US + i * 10 + np.arange(10),
                {"tilt_x_deg": np.zeros(10), "tilt_y_deg": np.zeros(10), "temperature_c": np.zeros(10)}),
            "append_detections (10 frames, 2 targets x 20)": lambda i: store.append_detections(
                np.arange(10) + 10 * i, T0_US + np.arange(10), i, ["moving", "stationary"],
                np.zeros((10, 2, 20, 2)), np.zeros((10, 2)), np.zeros((10, 2))),
            "log_event": lambda i: store.log_event("tilt", "timeout", f"no line {i}"),
            "read_series tilt (whole, growing)": lambda i: store.read_series("tilt"),
            "frame_index (no camera yet)": lambda i: store.frame_index(),
        }
        for name, op in ops.items():
            times = []
            for i in range(calls):
                t = time.perf_counter()
                op(i)
                times.append(time.perf_counter() - t)
            print(f"{name:<44} {1000 * statistics.median(times):>8.2f}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer frames and repeats (< 2 min)")
    p.add_argument("--frames", type=int, help="5 MP frames written per codec run")
    p.add_argument("--repeats", type=int, help="runs per codec (median reported)")
    p.add_argument("--batch", type=int, default=10, help="frames per append_frames call")
    p.add_argument("--import-frames", default="50,400", help="archive sizes for the RSS table")
    p.add_argument("--import-size", help="WxH of the import frames (default 640x480, quick 320x240)")
    args = p.parse_args(argv)
    n_frames = args.frames or (10 if args.quick else 30)
    repeats = args.repeats or (3 if args.quick else 5)
    size = args.import_size or ("320x240" if args.quick else "640x480")
    width, height = (int(v) for v in size.lower().split("x"))
    print(f"hivbdm store benchmark (zarr {__import__('zarr').__version__}, "
          f"{'quick' if args.quick else 'full'}, load average {os.getloadavg()[0]:.1f})")
    codec_table(n_frames, repeats, args.batch)
    small_writes_table(30 if args.quick else 200)
    import_rss_table([int(c) for c in args.import_frames.split(",")], width, height)


if __name__ == "__main__":
    main()
