"""Detection speed and accuracy on a rendered sequence with camera motion, against full-frame SB.

Frames come from the project's simulator (pipeline/simulation/_scenarios.py, ray-cast renderer with lens
distortion, blur, shot/read noise, per-frame shimmer) on a moving-camera preset; all frames are
rendered first, then every method runs over the same frames on one core
(``cv2.setNumThreads(1)``). Methods:

- ``tracker``: pipeline.detection._search.Tracker (windows predicted from the last position, fast SB,
  edge-line refinement) — what the pipeline runs;
- ``tracker, SB ACCURACY``: the same tracker measuring corners with SB's CALIB_CB_ACCURACY
  instead of the refinement (shows what the refinement buys);
- ``full-frame SB``: cv2.findChessboardCornersSB over the whole frame, once per board (the
  first board masked for the second), identity by nearest ROI centre, default flags and with
  CALIB_CB_ACCURACY.

Printed per method: median and 95th-percentile ms per frame (both targets), frames/s (1000 /
mean ms), corner RMS error against the renderer's truth per frame and after burst averaging
(truth has no shimmer: the per-frame figure includes the simulated atmosphere, ~0.028 px RMS
on `default`), the worst corner error, corners more than 5 px off (a wrong index), and the
frames where a target was not found. The `default` profile's shimmer has a per-frame part
(0.02 px per axis, averages over a burst) and a per-capture part (0.01 px per axis, does not):
`--atmosphere off` removes both to show the detector's own error. A second table times frames
without boards (wall texture, black, saturated) after a tracked frame.

    python benchmarks/detect.py [--quick] [--noise default] [--scenario table4-x]
                                [--atmosphere off] [--accuracy-baseline]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import cv2
import numpy as np

from pipeline.core import FrameStatus
from pipeline.detection import TargetSpec, Tracker, average_burst, box_around, canonical_order
from pipeline.simulation import background_texture, expose, make_scenario, vignette_map

WRONG_INDEX_PX = 5.0


def full_frame_sb(image: np.ndarray, specs: list[TargetSpec], flags: int) -> dict[str, np.ndarray]:
    """Both boards by full-frame SB (mask the first to find the second); identity by ROI centre."""
    work = image.copy()
    boards = []
    for _ in specs:
        ok, corners = cv2.findChessboardCornersSB(work, (specs[0].cols, specs[0].rows), flags=flags)
        if not ok:
            break
        c = canonical_order(corners.reshape(-1, 2).astype(float), specs[0].cols, specs[0].rows)
        boards.append(c)
        x0, y0, x1, y1 = box_around(c, 2.0 * np.median(np.linalg.norm(np.diff(c, axis=0), axis=1)),
                                    work.shape)
        work[y0:y1, x0:x1] = np.median(work)
    out = {s.name: np.full((s.n_corners, 2), np.nan) for s in specs}
    free = list(specs)
    for c in boards:
        centre = c.mean(axis=0)
        s = min(free, key=lambda s: np.hypot(*(centre - [(s.roi[0] + s.roi[2]) / 2,
                                                         (s.roi[1] + s.roi[3]) / 2])))
        out[s.name] = c
        free.remove(s)
    return out


def run_tracker(frames, specs, shape, refine: bool):
    tracker = Tracker(specs, shape, refine=refine)
    ms, corners = [], []
    for img in frames:
        t0 = time.perf_counter()
        out = tracker.detect(img)
        ms.append((time.perf_counter() - t0) * 1e3)
        corners.append({n: d.corners_px for n, d in out.items()})
    return np.array(ms), corners


def run_full_frame(frames, specs, flags: int):
    ms, corners = [], []
    for img in frames:
        t0 = time.perf_counter()
        out = full_frame_sb(img, specs, flags)
        ms.append((time.perf_counter() - t0) * 1e3)
        corners.append(out)
    return np.array(ms), corners


def accuracy(corners, truth, index, names, n_frames_per_capture):
    """Per-frame and burst-averaged corner errors (px) over both targets; misses; wrong indices."""
    per_frame, misses = [], 0
    for c_i, (cap, _) in zip(corners, index):
        for n in names:
            e = np.linalg.norm(c_i[n] - truth[cap][n], axis=1)
            misses += int(np.isnan(e).all())
            per_frame.append(e)
    per_frame = np.concatenate(per_frame)
    burst = []
    caps = sorted({cap for cap, _ in index})
    for cap in caps:
        rows = [i for i, (c, _) in enumerate(index) if c == cap]
        for n in names:
            stack = np.stack([corners[i][n] for i in rows])
            status = np.where(np.isfinite(stack[:, :, 0]).any(1), FrameStatus.OK, FrameStatus.MISSING)
            avg = average_burst(stack, status.astype(np.int8))
            burst.append(np.linalg.norm(avg.mean - truth[cap][n], axis=1))
    burst = np.concatenate(burst)
    ok = np.isfinite(per_frame)
    return {
        "rms": float(np.sqrt(np.mean(per_frame[ok] ** 2))) if ok.any() else np.nan,
        "burst_rms": float(np.sqrt(np.nanmean(burst ** 2))),
        "max": float(np.nanmax(per_frame)) if ok.any() else np.nan,
        "wrong": int((per_frame[ok] > WRONG_INDEX_PX).sum()),
        "misses": misses,
    }


def empty_frames(scn, specs, shape, first_frame) -> None:
    """Table 2: frames without any board, after tracking a good frame (the first lost frame runs
    every pass, later ones skip the hard pass) — the simulator's wall texture, black, saturated."""

    rng = np.random.default_rng(11)
    wall = expose(background_texture(scn.width, scn.height, rng),
                  vignette_map(scn.width, scn.height, scn.noise.vignetting), scn.noise, rng)
    cases = {"wall texture, no board": wall, "black": np.zeros(shape, np.uint8),
             "saturated": np.full(shape, 255, np.uint8)}
    print("\n| frame (both targets lost) | first lost frame ms | next lost frames ms (median of 3) "
          "| status |")
    print("| --- | ---: | ---: | --- |")
    for label, img in cases.items():
        tracker = Tracker(specs, shape)
        tracker.detect(first_frame)
        times, out = [], None
        for _ in range(4):
            t0 = time.perf_counter()
            out = tracker.detect(img)
            times.append((time.perf_counter() - t0) * 1e3)
        status = ", ".join(sorted({d.status.name.lower() for d in out.values()}))
        print(f"| {label} | {times[0]:.0f} | {np.median(times[1:]):.0f} | {status} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 captures × 4 frames")
    ap.add_argument("--scenario", default="table4-x")
    ap.add_argument("--noise", default="default")
    ap.add_argument("--captures", type=int)
    ap.add_argument("--frames", type=int)
    ap.add_argument("--atmosphere", choices=["on", "off"], default="on",
                    help="off: no shimmer, to see the detector's own error")
    ap.add_argument("--accuracy-baseline", action="store_true",
                    help="also full-frame SB with CALIB_CB_ACCURACY (~5× slower still)")
    args = ap.parse_args()
    captures = args.captures or (3 if args.quick else 6)
    per_capture = args.frames or (4 if args.quick else 10)
    cv2.setNumThreads(1)

    scn = make_scenario(args.scenario, captures=captures, frames_per_capture=per_capture,
                        noise=args.noise, seed=7)
    if args.atmosphere == "off":
        scn.noise = replace(scn.noise, shimmer_px=0.0,
                            **({"shimmer_capture_px": 0.0} if hasattr(scn.noise, "shimmer_capture_px")
                               else {}))
    specs = [TargetSpec(n, b.cols, b.rows, b.square_mm, scn.rois[n], scn.roles[n])
             for n, b in scn.boards.items()]
    names = [s.name for s in specs]
    shape = (scn.height, scn.width)
    t0 = time.perf_counter()
    index = [(c, f) for c in range(scn.n_captures) for f in range(scn.frames_per_capture)]
    frames = [scn.render(c, f) for c, f in index]
    render_s = time.perf_counter() - t0
    truth = {c: {n: scn.true_corners_px(c, n) for n in names} for c in range(scn.n_captures)}
    drift = max(np.abs(truth[c][names[0]] - truth[0][names[0]]).max() for c in truth)

    print(f"# detect: {args.scenario}, noise '{args.noise}' (atmosphere {args.atmosphere}), "
          f"{captures} captures × {per_capture} "
          f"frames = {len(frames)} frames of {scn.width}×{scn.height}, two 5×4 boards; "
          f"camera motion moves the boards up to {drift:.0f} px; one core "
          f"(rendered in {render_s:.0f} s, not timed)")
    methods = [
        ("tracker (fast SB + edge-line refinement)", lambda: run_tracker(frames, specs, shape, True)),
        ("tracker, SB ACCURACY (no refinement)", lambda: run_tracker(frames, specs, shape, False)),
        ("full-frame SB, default flags", lambda: run_full_frame(frames, specs, 0)),
    ]
    if args.accuracy_baseline:
        methods.append(("full-frame SB, CALIB_CB_ACCURACY",
                        lambda: run_full_frame(frames, specs, cv2.CALIB_CB_ACCURACY)))
    rows = []
    for label, run in methods:
        ms, corners = run()
        rows.append((label, ms, accuracy(corners, truth, index, names, per_capture)))
    base_mean_ms = rows[0][1].mean()
    print()
    print("| method | median ms/frame | p95 ms | frames/s | × tracker time (mean) | corner RMS px "
          "| burst-averaged RMS px | max px | wrong index | target misses |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for label, ms, acc in rows:
        print(f"| {label} | {np.median(ms):.1f} | {np.percentile(ms, 95):.1f} | "
              f"{1000 / ms.mean():.1f} | {ms.mean() / base_mean_ms:.1f} | {acc['rms']:.4f} | "
              f"{acc['burst_rms']:.4f} | {acc['max']:.3f} | {acc['wrong']} | "
              f"{acc['misses']}/{len(frames) * len(names)} |")
    tracker_ms = rows[0][1]
    print(f"\nfull-frame SB (default flags) / tracker, ratio of medians: "
          f"{np.median(rows[2][1]) / np.median(tracker_ms):.1f}×; "
          f"first frame (ROI search) {tracker_ms[0]:.0f} ms, first frames of later captures "
          f"{np.median(tracker_ms[per_capture::per_capture]) if captures > 1 else float('nan'):.0f}"
          f" ms median")
    empty_frames(scn, specs, shape, frames[0])


if __name__ == "__main__":
    main()
