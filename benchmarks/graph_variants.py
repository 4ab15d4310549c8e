"""Why graph ties tilt in depth: graph variants minus the tilt method, paired on the same draws.

The corner-level Monte Carlo of benchmarks/accuracy.py on one preset: per campaign the same
corner errors (resampled from the product's detector on rendered views, or i.i.d. Gaussian
with --sigma-px) go to the tilt method and to each graph variant; the table gives each
variant's RMSE and its RMSE minus tilt's per axis with a 95% interval bootstrapped over
campaigns. With rendered (shimmer-correlated) errors graph is ~1% behind tilt in depth on
table4-z whatever the variant; with i.i.d. errors of the same size the gap is gone.

    python benchmarks/graph_variants.py [--preset table4-z] [--repeats 24] [--sigma-px S] [--quick]
"""

from __future__ import annotations

import argparse

import numpy as np
from accuracy import (
    burst_tilt,
    draw,
    gaussian_pool,
    paired_difference,
    render_error_pool,
    scenario_truth,
    tilt_sigma_deg,
)

from pipeline.estimation import SolveOptions, solve
from pipeline.simulation import make_scenario


def variants(tilt_sigma: float) -> dict[str, SolveOptions]:
    return {
        "graph": SolveOptions(),
        "no Huber": SolveOptions(huber_k=None),
        "tilt σ /25": SolveOptions(tilt_sigma_deg=tilt_sigma / 25),
        "tilt σ ×3": SolveOptions(tilt_sigma_deg=tilt_sigma * 3),
        "yaw σ /5": SolveOptions(yaw_sigma_deg=0.002),
        "K fixed": SolveOptions(refine_intrinsics=False),
        "pier rotation": SolveOptions(pier_rotation=True),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="table4-z")
    parser.add_argument("--profile", default="paper")
    parser.add_argument("--repeats", type=int, default=24)
    parser.add_argument("--sigma-px", type=float, default=None, help="i.i.d. corner errors instead")
    parser.add_argument("--quick", action="store_true", help="8 campaigns, fewer render views")
    args = parser.parse_args()
    repeats = 8 if args.quick else args.repeats
    if args.sigma_px is not None:
        pool, source = gaussian_pool(args.sigma_px), f"i.i.d. {args.sigma_px} px"
    else:
        pool, source = render_error_pool(args.profile, 4 if args.quick else 12, 10), "rendered views"
    scn0 = make_scenario(args.preset, noise=args.profile, seed=0, frames_per_capture=1)
    options = variants(tilt_sigma_deg(scn0))
    errors: dict[str, list] = {"tilt": [], **{k: [] for k in options}}
    for seed in range(repeats):
        scn = make_scenario(args.preset, noise=args.profile, seed=seed, frames_per_capture=1)
        truth = scenario_truth(scn)
        tilt, temp = burst_tilt(scn)
        data = draw(scn, tilt, temp, pool, np.random.default_rng([seed, 99]))
        errors["tilt"].append((solve("tilt", data).displacement_mm["moving"] - truth.displacement_mm)[1:])
        for name, opts in options.items():
            res = solve("graph", data, opts)
            errors[name].append((res.displacement_mm["moving"] - truth.displacement_mm)[1:])
    print(f"{args.preset}, profile '{args.profile}', corner errors: {source}, {repeats} campaigns")
    print(f"{'variant':<15}{'RMSE x, y, z mm':>24}   minus tilt, mm [95% interval over campaigns]")
    tilt_rmse = np.sqrt(np.nanmean(np.concatenate(errors["tilt"]) ** 2, axis=0))
    print(f"{'tilt':<15}" + "".join(f"{v:8.3f}" for v in tilt_rmse))
    for name in options:
        rmse = np.sqrt(np.nanmean(np.concatenate(errors[name]) ** 2, axis=0))
        point, lo, hi = paired_difference(errors[name], errors["tilt"])
        cells = "  ".join(f"{a} {p:+.3f} [{lo_:+.3f}, {hi_:+.3f}]"
                          for a, p, lo_, hi_ in zip("xyz", point, lo, hi))
        print(f"{name:<15}" + "".join(f"{v:8.3f}" for v in rmse) + f"   {cells}")


if __name__ == "__main__":
    main()
