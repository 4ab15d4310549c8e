"""Simulator benchmark: ms per 2592x2048 frame, archive write rate, corner fidelity per profile.

    python benchmarks/render.py [--quick]

Table 1: render time per frame (median, p95) by noise profile and supersampling, with the site
error sources off and all on (docs/simulation.md).
Table 2: write_archive frames per second (render + PNG + CSV).
Table 3: findChessboardCornersSB (ACCURACY) in the ROI vs the true corners, single frames and
burst means: what the detection stage can hope for on each profile.
Table 4: cv2.calibrateCamera on the simulator's calibration views vs the true intrinsics.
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

from pipeline.simulation import make_scenario, write_archive


def time_renders(profile: str, supersample: int, frames: int, errors: str = "none") -> np.ndarray:
    scn = make_scenario("table4-x", noise=profile, captures=2, frames_per_capture=frames,
                        errors=errors)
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


def calibration_errors(profile: str, views: int) -> dict[str, float]:
    """Intrinsics from ``views`` calibration images (SB corners near the board) minus the truth."""
    scn = make_scenario("table2-x", noise=profile, captures=1, frames_per_capture=1)
    board = scn.boards["moving"]
    obj, img = [], []
    t0 = time.perf_counter()
    for k in range(views):
        truth = scn.calibration_corners_px(k)
        x0, y0 = np.maximum(truth.min(axis=0) - 200, 0).astype(int)     # search near the board
        x1, y1 = (truth.max(axis=0) + 200).astype(int)
        ok, pts = cv2.findChessboardCornersSB(scn.render_calibration(k)[y0:y1, x0:x1],
                                              (board.cols, board.rows), flags=cv2.CALIB_CB_ACCURACY)
        if ok:
            pts = pts.reshape(-1, 2) + [x0, y0]
            pts = pts[np.linalg.norm(truth[:, None] - pts[None], axis=2).argmin(axis=1)]
            obj.append(board.points_mm.astype(np.float32))
            img.append(pts.astype(np.float32))
    seconds = (time.perf_counter() - t0) / views
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, (scn.width, scn.height), None, None)
    true = scn.intrinsics_true
    return {"found": len(obj), "s_per_view": seconds, "rms": rms, "fx": K[0, 0] - true.fx,
            "cx": K[0, 2] - true.cx, "cy": K[1, 2] - true.cy, "k1": dist.ravel()[0] - true.dist[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames (under ~2 minutes)")
    args = parser.parse_args()
    n = 5 if args.quick else 20

    print("render time per 2592x2048 frame, two boards (table4-x)")
    print(f"{'profile':<9}{'errors':>7}{'supersample':>12}{'frames':>8}{'median ms':>11}"
          f"{'p95 ms':>9}")
    for profile, ss, errors in [("clean", 4, "none"), ("default", 2, "none"),
                                ("default", 4, "none"), ("default", 4, "all"),
                                ("default", 6, "none"), ("paper", 4, "none"), ("paper", 4, "all")]:
        ms = time_renders(profile, ss, n, errors)
        print(f"{profile:<9}{errors:>7}{ss:>12}{n:>8}{np.median(ms):>11.0f}"
              f"{np.percentile(ms, 95):>9.0f}")

    print("\nwrite_archive (render + PNG level 1 + CSV), default profile")
    scn = make_scenario("table4-y", captures=2, frames_per_capture=n // 2 or 1)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_archive(scn, Path(tmp) / "a", oracle=True)   # frames only: no calibration views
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
        print(f"{profile:<9}{len(single):>8}{single.mean():>12.3f}"
              f"{np.percentile(single, 95):>11.3f}"
              f"{burst.mean():>11.3f}{np.percentile(burst, 95):>10.3f}")


    views = 5 if args.quick else 12
    print(f"\ncalibrateCamera on {views} simulated calibration views (SB corners) minus truth")
    print(f"{'profile':<9}{'found':>6}{'s/view':>8}{'rms px':>8}{'dfx px':>8}{'dcx px':>8}"
          f"{'dcy px':>8}{'dk1':>9}")
    for profile in ("default",) if args.quick else ("clean", "default"):
        e = calibration_errors(profile, views)
        print(f"{profile:<9}{e['found']:>6}{e['s_per_view']:>8.1f}{e['rms']:>8.3f}{e['fx']:>8.1f}"
              f"{e['cx']:>8.1f}{e['cy']:>8.1f}{e['k1']:>9.4f}")


if __name__ == "__main__":
    main()
