"""What the camera-section check (`validate`, the start of `acquire`) costs per camera plugin.

``pipeline.acquisition.check_camera`` asks the plugin's ``delivered_format()``: the synthetic
camera builds its scenario (cached per process), replay reads the archive's first frame, gige
opens the camera and reads its sensor size and pixel formats (here the emulated camera on
127.0.0.1, started and stopped by this script: UDP 3956 must be free), and an unreachable gige
camera waits for Aravis' connect timeout. Prints one row per case: median and max of N checks.

    python benchmarks/device_check.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.acquisition import check_camera
from pipeline.config import load_campaign

ROOT = Path(__file__).resolve().parents[1]

TARGETS = ("targets:\n"
           "  moving:     {cols: 5, rows: 4, square_mm: 31.75, roi: [0, 0, 300, 300]}\n"
           "  stationary: {cols: 5, rows: 4, square_mm: 31.75, roi: [320, 0, 640, 300]}\n")
INTRINSICS = "  intrinsics: {fx: 1000, fy: 1000, cx: 320, cy: 256}\n"


def campaign(folder: Path, name: str, camera_lines: str) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(f"name: {name}\ncamera:\n{camera_lines}{INTRINSICS}{TARGETS}")
    return path


def timed(path: Path, repeats: int) -> tuple[float, float, str]:
    """(median ms, max ms, outcome) of ``repeats`` checks of the campaign at ``path``."""
    loaded = load_campaign(path)
    times, outcome = [], ""
    for _ in range(repeats):
        t0 = time.perf_counter()
        note = check_camera(loaded, path)
        times.append((time.perf_counter() - t0) * 1e3)
        outcome = "note" if note else "ok"
    return statistics.median(times), max(times), outcome


def start_emulator(width: int, height: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "plugins.emulators.gige_camera", "--width",
                             str(width), "--height", str(height)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    if not line.startswith("{") or json.loads(line).get("event") != "ready":
        proc.kill()
        raise SystemExit("the GigE emulator did not start (is UDP 3956 in use?)")
    return proc


def main(argv: list[str] | None = None) -> int:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--quick", action="store_true", help="fewer repeats")
    opts = args.parse_args(argv)
    repeats, slow_repeats = (5, 1) if opts.quick else (20, 3)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        archive = folder / "archive"
        (archive / "frames").mkdir(parents=True)
        cv2.imwrite(str(archive / "frames" / "0.png"),
                    np.random.default_rng(0).integers(0, 255, (2048, 2592), np.uint8))
        (archive / "frames.csv").write_text("time,capture,file\n2026-06-01T08:00:00Z,0,"
                                            "frames/0.png\n")
        cases = [
            ("synthetic (table4-y)", campaign(folder, "synthetic", "  plugin: synthetic\n"
                                              "  width: 2592\n  height: 2048\n"), repeats),
            ("replay (one 5 MP PNG)", campaign(folder, "replay", f"  plugin: replay\n  archive: "
                                               f"{archive}\n  width: 2592\n  height: 2048\n"),
             repeats),
            ("gige, emulator on loopback", campaign(folder, "gige", "  plugin: gige\n  device: "
                                                    "127.0.0.1\n  width: 640\n  height: 512\n"),
             repeats),
            ("gige, nothing at 127.0.0.2", campaign(folder, "absent", "  plugin: gige\n  device: "
                                                    "127.0.0.2\n  width: 640\n  height: 512\n"),
             slow_repeats),
        ]
        emulator = start_emulator(640, 512)
        try:
            for label, path, n in cases:
                rows.append((label, n, *timed(path, n)))
        finally:
            emulator.kill()
            emulator.wait(timeout=10)
    print(f"{'camera plugin':<28} {'checks':>6} {'median ms':>10} {'max ms':>9}  outcome")
    for label, n, median, worst, outcome in rows:
        print(f"{label:<28} {n:>6} {median:>10.1f} {worst:>9.1f}  {outcome}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
