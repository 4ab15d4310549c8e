"""How much of a burst's error no burst averages: the slow-shimmer ratio ρ, measured on renders.

The product path gives each burst-mean board the corner sigma s·√(1/n + ρ²), s the per-frame
board-scale scatter of the burst (pipeline/detection/_burst.py), n its frames. ρ is the part of the
shimmer common to a burst's frames (invisible in its scatter) over s. This renders table4-x
bursts per noise profile, detects every frame with the product's detector, and compares the
burst mean's error against truth in the same four linear modes with s/√F, for F = 2, 3, 5, 10
frames of the same bursts: ρ = √(e² / s² − 1/F), with a bootstrap 90% interval over the
boards × captures. The profile's ``slow_shimmer_ratio`` (written by the simulator as
``processing.slow_shimmer_ratio``) should sit inside the intervals.

    python benchmarks/burst_sigma.py [--quick] [--profiles default,paper]
"""

from __future__ import annotations

import argparse

import numpy as np

from pipeline.detection import TargetSpec, affine_basis, board_scale_sigma_px, detect_target
from pipeline.simulation import get_profile, make_scenario

FRAMES = (2, 3, 5, 10)


def burst_errors(profile: str, captures: int, seed: int = 3) -> dict[int, np.ndarray]:
    """Per F: (N, 2) rows of (s², mean squared burst-mean error per linear mode), px²."""
    scn = make_scenario("table4-x", noise=profile, captures=captures, frames_per_capture=max(FRAMES),
                        seed=seed)
    rows: dict[int, list] = {F: [] for F in FRAMES}
    for c in range(captures):
        images = [scn.render(c, f) for f in range(max(FRAMES))]
        for name, board in scn.boards.items():
            spec = TargetSpec(name, board.cols, board.rows, board.square_mm, scn.rois[name])
            others = [scn.rois[o] for o in scn.boards if o != name]
            found = np.stack([detect_target(im, spec, scn.rois[name], others).corners_px
                              for im in images])
            truth = scn.true_corners_px(c, name)
            for F in FRAMES:
                mean = found[:F].mean(axis=0)
                s, _ = board_scale_sigma_px(found[:F], mean)
                modes = affine_basis(mean)[:, 2:]
                e = (mean - truth).reshape(-1) @ modes
                rows[F].append((s**2, float(np.mean(e**2))))
    return {F: np.array(r) for F, r in rows.items()}


def rho(rows: np.ndarray, F: int) -> float:
    return float(np.sqrt(max(rows[:, 1].mean() / rows[:, 0].mean() - 1.0 / F, 0.0)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 captures instead of 24")
    ap.add_argument("--profiles", default="default,paper")
    args = ap.parse_args()
    captures = 8 if args.quick else 24
    print(f"slow-shimmer ratio on rendered table4-x bursts ({captures} captures x 2 boards)")
    print(f"{'profile':<9}{'F':>4}{'frame s px':>12}{'burst err px':>14}{'s/sqrt(F)':>11}"
          f"{'rho':>7}{'90% interval':>15}{'configured':>12}{'sigma ratio':>13}")
    rng = np.random.default_rng(0)
    for profile in args.profiles.split(","):
        configured = get_profile(profile).slow_shimmer_ratio
        for F, rows in burst_errors(profile, captures).items():
            boot = [rho(rows[k], F) for k in rng.integers(0, len(rows), (400, len(rows)))]
            lo, hi = np.percentile(boot, [5, 95])
            s2, e2 = rows[:, 0].mean(), rows[:, 1].mean()
            model = np.sqrt(s2 * (1.0 / F + configured**2))
            print(f"{profile:<9}{F:>4}{np.sqrt(s2):>12.4f}{np.sqrt(e2):>14.4f}{np.sqrt(s2 / F):>11.4f}"
                  f"{rho(rows, F):>7.2f}{f'{lo:.2f}-{hi:.2f}':>15}{configured:>12.2f}"
                  f"{np.sqrt(e2) / model:>13.2f}")
    print("sigma ratio: burst-mean error / the effective sigma the product gives (1 = honest)")


if __name__ == "__main__":
    main()
