"""Corner accuracy on a colour camera's Bayer mosaic against the mono camera, per luminance method.

Scenes: one 5×4 board (31.75 mm squares at 9.75 m, ~34 px) rendered exactly through a homography
(pipeline/simulation/_warp.py) at sub-pixel phases of its centre and in several orientations,
blurred by the lens (Gaussian, ``default`` profile's 0.7 px), then seen by a mono sensor or
through each Bayer pattern (pipeline/simulation/_cfa.py: printed colours, channel response).
Noise-free (quantised to 8 bits only) and with the ``default`` profile's shot and read noise.
Each luminance method of pipeline.detection (``LUMINANCE_METHODS``) turns the mosaic into the
image ``detect_target`` (fast SB + edge-line refinement) runs on; "balanced, true gains" divides
by the simulator's own channel gains (an upper bound for "balanced"). A last table runs the
full simulator (lens distortion, vignetting, noise, no atmosphere) through the Tracker.

Printed per method: mean corner error (x, y) and RMS, max (px) against truth (boards that
detect_target returned with a wrong grid, a corner more than 5 px off, are counted apart: SB
shifted its grid onto the board's edge on up to 3 % of the steepest mosaics before
detect_target checked the board's outer ring of squares; none since); the board scale
error of a similarity fit of found to true corners (ppm; mean ± its standard error over scenes)
and what it means in depth at 9.75 m (mm, scale error × 9750 mm); RMS relative to mono.

    python benchmarks/bayer.py [--quick]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import cv2
import numpy as np

from pipeline.detection import (
    DEFAULT_LUMINANCE,
    LUMINANCE_METHODS,
    TargetSpec,
    Tracker,
    detect_target,
    luminance,
)
from pipeline.simulation import (
    BLACK,
    INK_RGB,
    PAPER_RGB,
    RESPONSE_RGB,
    WHITE,
    SynthBoard,
    channel_maps,
    expose,
    get_profile,
    make_scenario,
    mosaic,
    pose_homography,
    render_radiance,
)

DEPTH_MM = 9750.0
PATTERNS = ("RGGB", "GRBG", "GBRG", "BGGR")
ORIENTATIONS = ((0.0, 8.0, -5.0), (12.0, -6.0, 4.0), (30.0, 10.0, 0.0), (-20.0, 0.0, 10.0))
BLUR_PX = get_profile("default").blur_sigma_px
SHARP_BLUR_PX = 0.35           # a lens twice as sharp: the hard case for interpolation
CROP = 320                     # px side of the rendered window (even: keeps the pattern phase)
SPEC = TargetSpec("board", 5, 4, 31.75)
WRONG_INDEX_PX = 5.0           # a board with a corner this far off is a wrong grid (counted apart)


def true_gains(pattern: str) -> np.ndarray:
    """The simulator's response to white paper per site of the 2×2 cell (green = 1)."""
    gain, offset = channel_maps()
    white = gain * WHITE + offset
    return np.array([white["RGB".index(c)] / white[1] for c in pattern])


def methods() -> dict:
    table = {name: (lambda img, p, n=name: luminance(img, p, n)) for name in LUMINANCE_METHODS}
    balanced = LUMINANCE_METHODS["balanced"]
    table["balanced, true gains"] = lambda img, p: balanced(img, p, true_gains(p))
    table["balanced, R and B gains 10 % high"] = lambda img, p: balanced(
        img, p, true_gains(p) * [1.1 if c in "RB" else 1.0 for c in p])
    return table


def scenes(quick: bool):
    """(phase_x, phase_y, orientation) of every scene."""
    phases = (0.0, 0.5) if quick else (0.0, 0.25, 0.5, 0.75)
    orientations = ORIENTATIONS[:2] if quick else ORIENTATIONS
    return [(px, py, o) for o in orientations for px in phases for py in phases]


def render_scene(px: float, py: float, orientation, blur_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Grey reflectance (CROP, CROP) of the board after lens blur, and its true corners (20, 2)."""
    roll, yaw, pitch = orientation
    centre = (1100.0 + px, 1000.0 + py)
    H = pose_homography(centre, roll_deg=roll, yaw_deg=yaw, pitch_deg=pitch)
    x0, y0 = 1100 - CROP // 2, 1000 - CROP // 2                   # even: the sensor's phase
    H_crop = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ H
    board = SynthBoard(H_crop)
    grey = render_radiance((CROP, CROP), [board], black=BLACK, white=WHITE, background=0.35)
    grey = cv2.GaussianBlur(grey, (0, 0), blur_px, borderType=cv2.BORDER_REPLICATE)
    return grey, board.corners_px()


def sensor(reflectance: np.ndarray, noisy: bool, seed: int) -> np.ndarray:
    """8-bit frame of a reflectance (the ``default`` profile; noise-free: quantisation only)."""
    profile = get_profile("default")
    profile = profile if noisy else replace(profile, shot_noise=False, read_noise_e=0.0)
    light = np.ones_like(reflectance, dtype=np.float32)
    return expose(reflectance, light, profile, np.random.default_rng(seed))


def similarity_scale(found: np.ndarray, true: np.ndarray) -> float:
    """Scale of the least-squares similarity mapping true to found corners (Umeyama), minus 1."""
    ok = np.isfinite(found[:, 0])
    a, b = true[ok] - true[ok].mean(0), found[ok] - found[ok].mean(0)
    z_true = a[:, 0] + 1j * a[:, 1]
    z_found = b[:, 0] + 1j * b[:, 1]
    return float(abs(np.vdot(z_true, z_found)) / np.vdot(z_true, z_true).real - 1.0)


class Tally:
    """Corner errors, board-scale errors and misses of one method, scale errors keyed by scene."""

    def __init__(self) -> None:
        self.errors: list[np.ndarray] = []
        self.scales: dict[object, float] = {}
        self.misses = 0
        self.wrong = 0
        self.n = 0

    def add(self, key, det, truth: np.ndarray) -> None:
        self.n += 1
        if not det.usable:
            self.misses += 1
            return
        if np.nanmax(np.linalg.norm(det.corners_px - truth, axis=1)) > WRONG_INDEX_PX:
            self.wrong += 1                 # a shifted or transposed grid: not a corner error
            return
        self.errors.append(det.corners_px - truth)
        self.scales[key] = similarity_scale(det.corners_px, truth)

    def summary(self, mono: Tally) -> dict:
        e = np.concatenate(self.errors) if self.errors else np.full((1, 2), np.nan)
        ok = np.isfinite(e[:, 0])
        r = np.linalg.norm(e[ok], axis=1)
        s = np.array(list(self.scales.values())) * 1e6
        # paired with mono on the same scene (the key's first element is the scene)
        d = np.array([v - mono.scales[k[0]] for k, v in self.scales.items()
                      if self is not mono and k[0] in mono.scales]) * 1e6
        return {"mean_x": e[ok, 0].mean(), "mean_y": e[ok, 1].mean(),
                "rms": np.sqrt(np.mean(r**2)), "max": r.max(), "scale": s.mean(),
                "scale_se": _se(s), "dscale": d.mean() if len(d) else np.nan, "dscale_se": _se(d),
                "misses": self.misses, "wrong": self.wrong, "n": self.n}


def _se(v: np.ndarray) -> float:
    return float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")


def run_warp(quick: bool, noisy: bool, blur_px: float = BLUR_PX) -> dict:
    """Per method: corner errors over every scene and pattern (mono: every scene once)."""
    table = methods()
    acc = {"mono": Tally(), **{m: Tally() for m in table}}
    patterns = PATTERNS[::3] if quick else PATTERNS
    for i, (px, py, orientation) in enumerate(scenes(quick)):
        grey, truth = render_scene(px, py, orientation, blur_px)
        window = (0, 0, CROP, CROP)
        acc["mono"].add(i, detect_target(sensor(grey, noisy, i), SPEC, window), truth)
        for p in patterns:
            raw = sensor(mosaic(grey, p), noisy, i)
            for m, fn in table.items():
                acc[m].add((i, p), detect_target(fn(raw, p), SPEC, window), truth)
    return {name: t.summary(acc["mono"]) for name, t in acc.items()}


def run_scenario(quick: bool) -> dict:
    """The full simulator (table2-x, ``default`` noise, no atmosphere) through the Tracker."""
    colors = {"mono": "mono", "RGGB": "bayer_rg"} if quick else {
        "mono": "mono", **{p: c for c, p in (("bayer_rg", "RGGB"), ("bayer_gr", "GRBG"),
                                             ("bayer_gb", "GBRG"), ("bayer_bg", "BGGR"))}}
    captures, frames = (1, 2) if quick else (2, 3)
    table = methods()
    acc = {"mono": Tally(), **{m: Tally() for m in table}}
    for pattern, color in colors.items():
        scn = make_scenario("table2-x", captures=captures, frames_per_capture=frames, seed=5,
                            color=color)
        scn.noise = replace(scn.noise, shimmer_px=0.0, shimmer_capture_px=0.0)
        specs = [TargetSpec(n, b.cols, b.rows, b.square_mm, scn.rois[n], scn.roles[n])
                 for n, b in scn.boards.items()]
        runs = {"mono": lambda img, p: img} if pattern == "mono" else table
        trackers = {m: Tracker(specs, (scn.height, scn.width)) for m in runs}
        for c in range(captures):
            truth = {s.name: scn.true_corners_px(c, s.name) for s in specs}
            for f in range(frames):
                raw = scn.render(c, f)
                for m, fn in runs.items():
                    out = trackers[m].detect(fn(raw, None if pattern == "mono" else pattern))
                    for s in specs:
                        key = (c, f, s.name)
                        acc[m].add(key if pattern == "mono" else (key, pattern), out[s.name],
                                   truth[s.name])
    return {name: t.summary(acc["mono"]) for name, t in acc.items()}


def print_table(title: str, rows: dict) -> None:
    mono = rows["mono"]["rms"]
    print(f"\n{title}\n")
    print("| luminance | mean x px | mean y px | RMS px | × mono RMS | max px | scale ppm (± se) "
          "| depth at 9.75 m mm | scale − mono ppm (± se) | wrong grid | misses |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, r in rows.items():
        depth = r["scale"] * 1e-6 * DEPTH_MM
        diff = "" if name == "mono" else f"{r['dscale']:+.1f} (± {r['dscale_se']:.1f})"
        print(f"| {name} | {r['mean_x']:+.4f} | {r['mean_y']:+.4f} | {r['rms']:.4f} | "
              f"{r['rms'] / mono:.2f} | {r['max']:.3f} | {r['scale']:+.0f} (± {r['scale_se']:.0f}) | "
              f"{depth:+.2f} | {diff} | {r['wrong']} | {r['misses']}/{r['n']} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer phases, orientations, patterns")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    n = len(scenes(args.quick))
    patterns = PATTERNS[::3] if args.quick else PATTERNS
    print(f"# bayer: {n} scenes (phases × orientations) × patterns {', '.join(patterns)}; "
          f"lens blur {BLUR_PX} px; response R, G, B = {RESPONSE_RGB}, paper {PAPER_RGB}, "
          f"ink {INK_RGB}; default luminance '{DEFAULT_LUMINANCE}'")
    print_table("Warp renders, noise-free (8-bit quantisation only)", run_warp(args.quick, False))
    print_table(f"Warp renders, sharp lens (blur {SHARP_BLUR_PX} px), noise-free",
                run_warp(args.quick, False, SHARP_BLUR_PX))
    print_table("Warp renders, `default` shot + read noise", run_warp(args.quick, True))
    print_table("Full simulator (table2-x, `default` noise, no atmosphere), Tracker, both boards",
                run_scenario(args.quick))
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
