"""The detector's systematic corner error on noise-free renders: pixel locking and board scale.

Scenes: each board of the presets (the target, ``moving``, at 9.75 m and the reference,
``stationary``, at 9.85 m; 5×4 inner corners, 31.75 mm squares, ~34 px) in its preset pose,
ray cast by the simulator's renderer (pipeline/simulation/_render.py: true lens, supersampled
analytic box filter) with no shimmer and no sensor noise, then blurred (Gaussian lens/defocus
and, in some rows, a motion-blur line) and quantised to 8, 10, 12 or 16 bits. Each scene is
rendered at a grid of sub-pixel phases (the board moved by fractions of a pixel). Conditions
vary one thing at a time from the `default` profile's blur (0.7 px) at 8 bits: orientation
(extra roll, yaw, pitch about the board's centre), blur, bit depth, and the board's size in
pixels (its distance, for the floor per pixels per square).

Methods, on the same frames: ``ours`` (``detect_target``: fast SB + edge-line refinement by
column centroids, the product path), ``ours before (band TLS)`` (the refinement before it, a
weighted total-least-squares line through a band of gradient pixels, from fast SB's corners:
``refine_grid(..., edge_fit="tls")``), ``SB ACCURACY`` (``cv2.findChessboardCornersSB`` with ``CALIB_CB_ACCURACY``) and
``cornerSubPix`` (fast SB's corners refined by ``cv2.cornerSubPix``, 5×5 half-window, on the
full-bit-depth image as float32).

Printed per condition and method: per-corner RMS error against the true corners (px), the
bias (mean error x, y over every corner and phase, px), the pixel locking (amplitude of the
first harmonic of the x error against the true corner's x sub-pixel phase, and of y against
y; px), and the board-scale error of a similarity fit of found to true corners per frame (ppm:
mean over phases = bias, SD over phases = the frame-to-frame scatter no burst averages; and the
same in mm of depth at 9.75 m, Δz = z·Δs). The last table is the floor the processing adds to
the corner sigma (``pipeline.detection.systematic_floor_px``) against what was measured.

    python benchmarks/detector_systematics.py [--quick]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core import Board, project_points, rot_x, rot_y, rot_z
from pipeline.detection import TargetSpec, affine_basis, detect_target, systematic_floor_px
from pipeline.detection._refine import refine_grid
from pipeline.simulation import WHITE, get_profile, make_scenario
from pipeline.simulation._render import BoardInView, board_box_px, render_board_patch

DEPTH_MM = 9750.0                 # the paper's target distance: Δz = z · Δs
BACKGROUND = 0.35                 # flat wall reflectance around the board
PAD_PX = 12
WRONG_GRID_PX = 5.0               # a corner this far off: a wrong grid, counted apart
PROFILE = get_profile("default")  # blur 0.7 px, white 200 DN, black offset 6 DN on 8 bits
METHODS = ("ours", "ours before (band TLS)", "SB ACCURACY", "cornerSubPix")


@dataclass(frozen=True)
class Condition:
    """One row: what differs from the default (extra rotation deg, blur px, motion px, bits, scale)."""

    label: str
    roll_deg: float = 0.0
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    blur_px: float = PROFILE.blur_sigma_px
    motion_px: float = 0.0        # length of a horizontal motion-blur line
    bits: int = 8
    distance_factor: float = 1.0  # board distance over the preset's (px per square ∝ 1/this)


ORIENTATIONS = [Condition("preset pose"), Condition("roll +15°", roll_deg=15.0),
                Condition("roll +45°", roll_deg=45.0), Condition("yaw +30°", yaw_deg=30.0),
                Condition("roll 20°, yaw 25°, pitch −15°", 20.0, 25.0, -15.0)]
BLURS = [Condition("blur 0.35 px (sharp)", blur_px=0.35), Condition("blur 1.0 px (paper)", blur_px=1.0),
         Condition("blur 1.5 px (defocus)", blur_px=1.5), Condition("blur 2.5 px (defocus)", blur_px=2.5),
         Condition("motion 2 px + blur 0.7", motion_px=2.0),
         Condition("motion 4 px + blur 0.7", motion_px=4.0)]
BITS = [Condition(f"{b} bits", bits=b) for b in (10, 12, 16)]
GEOMETRY = [Condition(f"distance × {f:g}, {b} bits", bits=b, distance_factor=f)
            for b in (8, 10) for f in (0.5, 0.7, 1.4, 2.0)]


def scene_boards() -> dict[str, tuple[Board, np.ndarray, np.ndarray, object]]:
    """The presets' two boards: (board, R_cb, t_cb_mm, true intrinsics) at capture 0."""
    scn = make_scenario("table4-x", captures=1, frames_per_capture=1, noise="clean")
    return {name: (scn.boards[name], *scn.board_pose(0, name), scn.intrinsics_true)
            for name in scn.boards}


def posed(board: Board, R_cb: np.ndarray, t_cb: np.ndarray, intr, cond: Condition,
          phase_px: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The board rotated about its centre, moved in depth and shifted by ``phase_px`` (image px)."""
    centre_b = np.array([(board.cols - 1) / 2, (board.rows - 1) / 2, 0.0]) * board.square_mm
    R_extra = (rot_z(np.radians(cond.roll_deg)) @ rot_y(np.radians(cond.yaw_deg))
               @ rot_x(np.radians(cond.pitch_deg)))
    R = R_cb @ R_extra
    centre_c = (R_cb @ centre_b + t_cb) * cond.distance_factor
    centre_c = centre_c + centre_c[2] * np.array([phase_px[0] / intr.fx, phase_px[1] / intr.fy, 0.0])
    return R, centre_c - R @ centre_b


def render(board: Board, R: np.ndarray, t: np.ndarray, intr, cond: Condition
           ) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free frame crop (uint8, or uint16 above 8 bits) and its true corners (K, 2) in it."""
    view = BoardInView(board, R, t, 25.0)
    box = board_box_px(view, intr, 10**5, 10**5, PAD_PX + int(np.ceil(4 * cond.blur_px + cond.motion_px)))
    x0, y0, x1, y1 = box
    flat = np.full((y1, x1), BACKGROUND, dtype=np.float32)
    refl = render_board_patch(view, intr, box, flat, PROFILE.supersample)
    refl = cv2.GaussianBlur(refl, (0, 0), cond.blur_px, borderType=cv2.BORDER_REPLICATE)
    if cond.motion_px > 0:
        refl = cv2.filter2D(refl, -1, motion_kernel(cond.motion_px), borderType=cv2.BORDER_REPLICATE)
    truth = project_points(board.points_mm, R, t, intr) - [x0, y0]
    return quantise(refl, cond.bits), truth


def motion_kernel(length_px: float) -> np.ndarray:
    """Horizontal box of ``length_px`` (fractional ends weighted), normalised, odd width."""
    half = length_px / 2
    n = int(np.ceil(half))
    x = np.arange(-n, n + 1, dtype=np.float32)
    w = np.clip(half + 0.5 - np.abs(x), 0.0, 1.0)
    return (w / w.sum())[None, :]


def quantise(reflectance: np.ndarray, bits: int) -> np.ndarray:
    """The `default` sensor without noise: white square 200 DN, offset 6 DN at 8 bits, × 2^(bits−8)
    (× 257 at 16 bits, as ``expose``), rounded."""
    depth = 257.0 if bits == 16 else float(2 ** (bits - 8))
    dn = (reflectance / WHITE * PROFILE.white_dn + PROFILE.black_dn) * depth
    dn = np.clip(np.rint(dn), 0, 2**bits - 1)
    return dn.astype(np.uint8 if bits == 8 else np.uint16)


def gray8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    return (image >> max(int(image.max()).bit_length() - 8, 0)).astype(np.uint8)


def detect(method: str, image: np.ndarray, spec: TargetSpec, truth: np.ndarray) -> np.ndarray | None:
    """Corners (K, 2) found by ``method``, in the truth's order (nearest), or None if not found."""
    h, w = image.shape
    if method == "ours":
        det = detect_target(image, spec, (0, 0, w, h))
        return det.corners_px if det.usable else None
    g = gray8(image)
    flags = cv2.CALIB_CB_ACCURACY if method == "SB ACCURACY" else 0
    ok, c = cv2.findChessboardCornersSB(g, (spec.cols, spec.rows), flags=flags)
    if not ok:
        return None
    if method == "cornerSubPix":
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        c = cv2.cornerSubPix(image.astype(np.float32), c, (5, 5), (-1, -1), crit)
    c = c.reshape(-1, 2).astype(float)
    c = c[np.argmin(np.linalg.norm(truth[:, None] - c[None], axis=2), axis=1)]   # canonical order
    if method == "ours before (band TLS)":      # the refiner before the centroid fit, same start
        c = refine_grid(image, c.reshape(spec.rows, spec.cols, 2), edge_fit="tls").reshape(-1, 2)
    return c


def similarity_scale(found: np.ndarray, true: np.ndarray) -> float:
    """Scale of the least-squares similarity mapping true to found corners, minus 1."""
    ok = np.isfinite(found[:, 0])
    a, b = true[ok] - true[ok].mean(0), found[ok] - found[ok].mean(0)
    za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    return float(abs(np.vdot(za, zb)) / np.vdot(za, za).real - 1.0)


def board_mode_energy(err: np.ndarray, truth: np.ndarray) -> float:
    """Mean energy (px²) of one frame's corner errors in the board's 4 linear modes (rotation,
    scale, stretch, shear; translation left out), as ``board_scale_sigma_px`` measures a burst:
    the i.i.d. corner sigma² that would move the pose as much."""
    ok = np.isfinite(err[:, 0])
    Q = affine_basis(truth[ok])[:, 2:]
    return float(np.sum((err[ok].reshape(-1) @ Q) ** 2) / Q.shape[1])


def locking_px(err: np.ndarray, phase: np.ndarray) -> float:
    """Amplitude (px) of the first harmonic of ``err`` against the sub-pixel ``phase`` in [0, 1)."""
    A = np.c_[np.cos(2 * np.pi * phase), np.sin(2 * np.pi * phase), np.ones_like(phase)]
    coef = np.linalg.lstsq(A, err, rcond=None)[0]
    return float(np.hypot(coef[0], coef[1]))


class Tally:
    """Errors of one method over the phases of one condition."""

    def __init__(self) -> None:
        self.err: list[np.ndarray] = []
        self.truth: list[np.ndarray] = []
        self.scale: list[float] = []
        self.modes: list[float] = []
        self.misses = self.wrong = self.n = 0

    def add(self, found: np.ndarray | None, truth: np.ndarray) -> None:
        self.n += 1
        if found is None:
            self.misses += 1
            return
        e = found - truth
        if np.nanmax(np.linalg.norm(e, axis=1)) > WRONG_GRID_PX:
            self.wrong += 1
            return
        self.err.append(e)
        self.truth.append(truth)
        self.scale.append(similarity_scale(found, truth))
        self.modes.append(board_mode_energy(e, truth))

    def summary(self) -> dict:
        if not self.err:
            return {"n": self.n, "misses": self.misses, "wrong": self.wrong}
        e, t = np.concatenate(self.err), np.concatenate(self.truth)
        ok = np.isfinite(e[:, 0])
        e, t = e[ok], t[ok]
        frac = t - np.floor(t)
        s = np.array(self.scale) * 1e6
        return {"rms": float(np.sqrt(np.mean(np.sum(e**2, 1)))), "bias_x": float(e[:, 0].mean()),
                "bias_y": float(e[:, 1].mean()),
                "lock": 0.5 * (locking_px(e[:, 0], frac[:, 0]) + locking_px(e[:, 1], frac[:, 1])),
                "board_sigma": float(np.sqrt(np.mean(self.modes))),
                "scale_mean": float(s.mean()), "scale_sd": float(s.std(ddof=1)) if len(s) > 1 else np.nan,
                "n": self.n, "misses": self.misses, "wrong": self.wrong}


def px_per_square(board: Board, R: np.ndarray, t: np.ndarray, intr) -> float:
    c = project_points(board.points_mm, R, t, intr).reshape(board.rows, board.cols, 2)
    return float(np.median(np.r_[np.linalg.norm(np.diff(c, axis=1), axis=2).ravel(),
                                 np.linalg.norm(np.diff(c, axis=0), axis=2).ravel()]))


def run(cond: Condition, boards: dict, phases: np.ndarray) -> dict:
    """Per board: px per square and per method the summary over every phase."""
    out = {}
    for name, (board, R_cb, t_cb, intr) in boards.items():
        spec = TargetSpec(name, board.cols, board.rows, board.square_mm)
        tallies = {m: Tally() for m in METHODS}
        pps = np.nan
        for px in phases:
            for py in phases:
                R, t = posed(board, R_cb, t_cb, intr, cond, (px, py))
                pps = px_per_square(board, R, t, intr)
                image, truth = render(board, R, t, intr, cond)
                for m in METHODS:
                    tallies[m].add(detect(m, image, spec, truth), truth)
        out[name] = (pps, {m: tally.summary() for m, tally in tallies.items()})
    return out


def print_table(title: str, conds: list[Condition], boards: dict, phases: np.ndarray,
                rows_out: list) -> None:
    print(f"\n{title}\n")
    print("| condition | board | px/square | method | RMS px | bias x px | bias y px | locking px "
          "| board σ px | scale bias ppm | scale SD ppm | depth SD at 9.75 m mm | misses |")
    print("| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for cond in conds:
        for name, (pps, res) in run(cond, boards, phases).items():
            for m, r in res.items():
                rows_out.append((cond, name, pps, m, r))
                if "rms" not in r:
                    print(f"| {cond.label} | {name} | {pps:.1f} | {m} | | | | | | | | | "
                          f"{r['misses'] + r['wrong']}/{r['n']} |")
                    continue
                print(f"| {cond.label} | {name} | {pps:.1f} | {m} | {r['rms']:.4f} | {r['bias_x']:+.4f} "
                      f"| {r['bias_y']:+.4f} | {r['lock']:.4f} | {r['board_sigma']:.4f} | {r['scale_mean']:+.1f} | "
                      f"{r['scale_sd']:.1f} | {r['scale_sd'] * 1e-6 * DEPTH_MM:.3f} | "
                      f"{r['misses'] + r['wrong']}/{r['n']} |")


def print_floor(rows: list) -> None:
    """Measured RMS of ours against the floor function, and the scale SD it implies."""
    print("\nThe floor carried in the corner sigma (`systematic_floor_px`) against ours measured\n")
    print("| condition | board | px/square | bits | RMS per axis px | board σ px | floor px "
          "| floor / board σ | scale SD ppm | scale SD ppm the floor implies |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for cond, name, pps, m, r in rows:
        if m != "ours" or "rms" not in r:
            continue
        floor = systematic_floor_px(pps, bit_depth=cond.bits)
        implied = floor / (pps * np.sqrt(_sum_r2_sq())) * 1e6
        print(f"| {cond.label} | {name} | {pps:.1f} | {cond.bits} | {r['rms'] / np.sqrt(2):.4f} | "
              f"{r['board_sigma']:.4f} | {floor:.4f} | {floor / r['board_sigma']:.1f} | "
              f"{r['scale_sd']:.1f} | {implied:.1f} |")


def _sum_r2_sq(cols: int = 5, rows: int = 4) -> float:
    """Σ|r|² of a board's corners about their centre, in squares² (i.i.d. σ per axis moves the
    similarity scale by σ / (px per square · √Σ|r|²))."""
    rr, cc = np.mgrid[0:rows, 0:cols]
    return float(((cc - cc.mean()) ** 2 + (rr - rr.mean()) ** 2).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2×2 phases, 2 conditions, the target only")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    boards = scene_boards()
    n = 2 if args.quick else 4
    phases = np.arange(n) / n
    target = {"moving": boards["moving"]}
    if args.quick:
        sets = [("Orientation", ORIENTATIONS[:1], target), ("Bit depth", BITS[2:], target)]
    else:           # the reference board differs from the target only by 1 % in size: once
        sets = [("Orientation (blur 0.7 px, 8 bits)", ORIENTATIONS, boards),
                ("Blur: defocus and motion (target, preset pose, 8 bits)", BLURS, target),
                ("Bit depth (target, preset pose, blur 0.7 px)", BITS, target),
                ("Board size in pixels (target, preset pose, blur 0.7 px)", GEOMETRY, target)]
    print(f"# detector_systematics: {n}×{n} sub-pixel phases per scene; noise-free renders "
          f"(supersample {PROFILE.supersample}, no shimmer, no noise); boards {', '.join(boards)}")
    rows: list = []
    for title, conds, which in sets:
        print_table(title, conds, which, phases, rows)
    print_floor(rows)
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
