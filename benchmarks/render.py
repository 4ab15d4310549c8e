"""Simulator benchmark: ms per full 2592x2048 frame, archive write rate, corner fidelity per profile.

    python benchmarks/render.py [--quick]

Table 1: render time per frame (median, p95) by noise profile and supersampling.
Table 2: write_archive frames per second (render + PNG + CSV).
Table 3: findChessboardCornersSB (ACCURACY) in the ROI vs the true corners, single frames and
burst means: what the detection stage can hope for on each profile.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.scenarios import make_scenario
from pipeline.simulate import write_archive


def time_renders(profile: str, supersample: int, frames: int) -> np.ndarray:
    scn = make_scenario("table4-x", noise=profile, captures=2, frames_per_capture=frames)
    scn.noise = dataclasses.replace(scn.noise, supersample=supersample)
    scn.render(0, 0)                                  # background and vignette built once
    out = []
    for f in range(frames):
        t0 = time.perf_counter()
        scn.render(1, f)
        out.append(time.perf_counter() - t0)
    return np.array(out) * 1e3


def corner_errors(profile: str, frames: int, captures: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner errors (px) of single-frame detections and of burst means, both boards."""
    scn = make_scenario("table4-x", noise=profile, captures=captures, frames_per_capture=frames)
    single, burst = [], []
    for c in range(captures):
        for name, (x0, y0, x1, y1) in scn.rois.items():
            truth = scn.true_corners_px(c, name)
            found = []
            for f in range(frames):
                ok, pts = cv2.findChessboardCornersSB(scn.render(c, f)[y0:y1, x0:x1], (5, 4),
                                                      flags=cv2.CALIB_CB_ACCURACY)
                if not ok:
                    continue
                pts = pts.reshape(-1, 2) + [x0, y0]
                order = np.linalg.norm(truth[:, None] - pts[None], axis=2).argmin(axis=1)
                found.append(pts[order])
            if found:
                found = np.array(found)
                single.append(np.linalg.norm(found - truth, axis=2).ravel())
                burst.append(np.linalg.norm(found.mean(axis=0) - truth, axis=1))
    return np.concatenate(single), np.concatenate(burst)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames (under ~2 minutes)")
    args = parser.parse_args()
    n = 5 if args.quick else 20

    print("render time per 2592x2048 frame, two boards (table4-x)")
    print(f"{'profile':<9}{'supersample':>12}{'frames':>8}{'median ms':>11}{'p95 ms':>9}")
    for profile, ss in [("clean", 4), ("default", 2), ("default", 4), ("default", 6), ("paper", 4)]:
        ms = time_renders(profile, ss, n)
        print(f"{profile:<9}{ss:>12}{n:>8}{np.median(ms):>11.0f}{np.percentile(ms, 95):>9.0f}")

    print("\nwrite_archive (render + PNG level 1 + CSV), default profile")
    scn = make_scenario("table4-y", captures=2, frames_per_capture=n // 2 or 1)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_archive(scn, Path(tmp) / "a")
        dt = time.perf_counter() - t0
        size_mb = sum(p.stat().st_size for p in (Path(tmp) / "a").rglob("*")) / 1e6
    frames = scn.frame_time_us.size
    print(f"{'frames':>7}{'seconds':>9}{'frames/s':>10}{'MB/frame':>10}")
    print(f"{frames:>7}{dt:>9.1f}{frames / dt:>10.2f}{size_mb / frames:>10.2f}")

    print("\ncorner fidelity: findChessboardCornersSB (ACCURACY) in the ROI vs truth, px")
    print(f"{'profile':<9}{'corners':>8}{'single mean':>12}{'single p95':>11}{'burst mean':>11}"
          f"{'burst p95':>10}")
    frames, captures = (4, 1) if args.quick else (10, 2)
    for profile in ("clean", "default", "paper"):
        single, burst = corner_errors(profile, frames, captures)
        print(f"{profile:<9}{len(single):>8}{single.mean():>12.3f}{np.percentile(single, 95):>11.3f}"
              f"{burst.mean():>11.3f}{np.percentile(burst, 95):>10.3f}")


if __name__ == "__main__":
    main()
