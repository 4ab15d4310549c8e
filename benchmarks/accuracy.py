"""Accuracy of the four methods on the simulator's presets, beside the paper and the Cramér–Rao bound.

Corner-level Monte Carlo: each preset's true poses (pipeline/simulation/_scenarios.py) are projected through
the true camera and a burst-mean corner error field is added, drawn (random sign) from the
errors of the product's detector (pipeline/detection/_search.py) on frames rendered with the same noise
profile (pipeline/simulation/_render.py), so shimmer's spatial correlation is kept (table 0);
the CX-1 readings are the simulator's (offset, temperature drift, noise, quantum), averaged over
each burst; the intrinsics are the profile's imperfect calibration. Rendering every frame of
every preset would take hours on this machine, hence the corner-level draw. Table 2 prints RMSE
per axis (mm, reference capture excluded), the paper's figure for the same preset and method,
the CRB implied by the simulated noise (graph linearized at the truth), RMSE / mean reported
sigma and the 95% interval coverage, pooled over Monte-Carlo repeats. Table 3 times the
864-capture batch solve and iSAM2 appends.

    python benchmarks/accuracy.py [--quick] [--profile paper] [--sigma-px S] [--png F] [--speed-only]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.core import CaptureData
from pipeline.detection import TargetSpec, average_burst, detect_target
from pipeline.estimation import SolveOptions, method_names, solve
from pipeline.estimation.graph import IncrementalGraph, Truth, crb_sigma_mm
from pipeline.simulation import burst_tilt_sigma_deg, make_scenario

PAPER = Path(__file__).resolve().parents[1] / "pipeline" / "processing" / "paper_results.json"
DRIFT_SIGMA_MM = 1.0   # graph+drift: camera translation between consecutive captures (cantilever)
VARIANTS = ("graph+drift",)   # benchmark-local: a registered method with other options
METHODS = (*method_names(), *VARIANTS)


def run_method(m: str, data: CaptureData):
    """One method; ``graph+drift`` is the graph with the optional camera-drift between-factor."""
    if m == "graph+drift":
        return solve("graph", data, SolveOptions(drift_sigma_mm=DRIFT_SIGMA_MM))
    return solve(m, data)
GRID_PX = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0)), axis=-1).reshape(-1, 2) * 33.9
TABLES = ("table2-x", "table2-y", "table2-z", "table4-x", "table4-y", "table4-z")


def paper_figures() -> dict:
    """(preset, method) -> (rmse_x, rmse_y, rmse_z) from the paper (the copy shipped with the report)."""
    ref = json.loads(PAPER.read_text())
    out = {}
    for axis in "xyz":
        key = f"{axis}_moves"
        out[(f"table2-{axis}", "stationary")] = ref["table2_stationary_camera_with_averaging"][key]
        out[(f"table4-{axis}", "target")] = ref["table4_moving_camera_stationary_target_only"][key]
        out[(f"table4-{axis}", "tilt")] = ref["table4_moving_camera_stationary_target_plus_tilt"][key]
    lt = ref["long_term_6_days_every_10_min_target_fixed"]
    out[("longterm-6d", "target")] = lt["target_only"]
    out[("longterm-6d", "tilt")] = lt["target_plus_tilt"]
    return {k: np.array([v["rmse_x"], v["rmse_y"], v["rmse_z"]]) for k, v in out.items()}


def scenario_truth(scn) -> Truth:
    """The scenario's exact board poses as a pipeline.estimation.graph._crb.Truth."""
    C = scn.n_captures
    poses = {}
    for name in scn.boards:
        pairs = [scn.board_pose(c, name) for c in range(C)]
        poses[name] = (np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs]))
    return Truth(poses, scn.R_wc, scn.truth_displacement_mm, dict(scn.boards), dict(scn.roles),
                 scn.intrinsics_true)


def burst_tilt(scn) -> tuple[np.ndarray, np.ndarray]:
    """CX-1 readings (simulated, with its errors) averaged over each burst's time span."""
    series = scn.tilt_series()
    t = series["time_us"]
    tilt = np.stack([series["tilt_x_deg"], series["tilt_y_deg"]], axis=1)
    out = np.full((scn.n_captures, 2), np.nan)
    temp = np.full(scn.n_captures, np.nan)
    for c, ft in enumerate(scn.frame_time_us):
        sel = (t >= ft[0]) & (t <= ft[-1])
        out[c] = tilt[sel].mean(axis=0)
        temp[c] = series["temperature_c"][sel].mean()
    return out, temp


def effective_sigma_px(pool: np.ndarray) -> float:
    """The i.i.d. corner sigma with the same effect on a board's depth as the pool's fields:
    RMS × (measured board-scale error / what i.i.d. noise of that RMS gives). The solvers get
    this, as a detector would estimate it from the frame-to-frame scatter of board scale."""
    ppm, iid = scale_error_ppm(pool, GRID_PX)
    return float(np.sqrt(np.nanmean(pool**2)) * max(ppm / iid, 1.0))


def draw(scn, tilt, temp, pool: np.ndarray, rng) -> CaptureData:
    """One corner-level Monte-Carlo draw: true corners plus an error field drawn from ``pool``
    (burst-mean detection errors measured on renders, (P, K, 2)) with a random sign."""
    corners = {}
    sigma_px = effective_sigma_px(pool)
    for name in scn.boards:
        clean = np.stack([scn.true_corners_px(c, name) for c in range(scn.n_captures)])
        pick = rng.integers(0, len(pool), scn.n_captures)
        sign = rng.choice([-1.0, 1.0], scn.n_captures)[:, None, None]
        corners[name] = clean + sign * np.nan_to_num(pool[pick])
    return CaptureData(
        time_us=scn.capture_time_us, corners_px=corners, boards=dict(scn.boards),
        roles=dict(scn.roles), intrinsics=scn.intrinsics_config,
        corner_sigma_px={n: np.full(scn.n_captures, sigma_px) for n in corners},
        tilt_deg=tilt, tilt_sigma_deg=tilt_sigma_deg(scn), temperature_c=temp,
        R_cs=scn.mounting_config, intrinsics_sigma=calibration_sigma(scn),
    )


def calibration_sigma(scn) -> dict[str, float]:
    """What the campaign's calibration reports: the profile's one-sigma calibration errors."""
    p = scn.noise
    return {"fx": p.fx_error_rel * scn.intrinsics_config.fx, "fy": p.fx_error_rel * scn.intrinsics_config.fy,
            "cx": max(p.principal_point_error_px, 0.1), "cy": max(p.principal_point_error_px, 0.1),
            "k1": max(p.k1_error, 1e-4)}


def gaussian_pool(sigma_px: float, size: int = 256, seed: int = 0) -> np.ndarray:
    """A pool of i.i.d. Gaussian error fields (for --sigma-px)."""
    return np.random.default_rng(seed).normal(0.0, sigma_px, (size, 20, 2))


def tilt_sigma_deg(scn) -> float:
    """One-sigma of a burst-mean CX-1 reading (~20 samples), as the simulator writes it."""
    return burst_tilt_sigma_deg(scn.noise, 20)


def render_error_pool(profile: str, captures: int, frames: int) -> np.ndarray:
    """Burst-mean corner errors (P, K, 2) px of the product's detector on rendered frames."""

    scn = make_scenario("table4-x", noise=profile, captures=captures, frames_per_capture=frames)
    fields = []
    for c in range(captures):
        images = [scn.render(c, f) for f in range(frames)]
        for name, board in scn.boards.items():
            spec = TargetSpec(name, board.cols, board.rows, board.square_mm, scn.rois[name])
            others = [scn.rois[o] for o in scn.boards if o != name]
            dets = [detect_target(im, spec, scn.rois[name], others) for im in images]
            burst = average_burst(np.stack([d.corners_px for d in dets]),
                                  np.array([int(d.status) for d in dets]))
            fields.append(burst.mean - scn.true_corners_px(c, name))
    return np.stack(fields)


def scale_error_ppm(pool: np.ndarray, board_px: np.ndarray) -> tuple[float, float]:
    """RMS of the fields' isotropic scale component (ppm) and what i.i.d. noise of the same RMS
    would give: the scale of a board's image is its depth, so this drives the z error."""
    pc = board_px - board_px.mean(axis=0)
    norm = np.sum(pc**2)
    s = np.array([np.nansum(pc * f) / norm for f in pool])
    iid = np.sqrt(np.nanmean(pool**2) / norm)
    return float(1e6 * np.sqrt(np.mean(s**2))), float(1e6 * iid)


def run_preset(name: str, profile: str, pool: np.ndarray, repeats: int, captures: int | None):
    """Errors, sigmas and CRB per method, pooled over repeats (reference capture excluded)."""
    out = {m: {"err": [], "sig": []} for m in METHODS}
    crb = {"graph": [], "graph+drift": []}
    for seed in range(repeats):
        scn = make_scenario(name, noise=profile, seed=seed, captures=captures, frames_per_capture=1)
        truth = scenario_truth(scn)
        tilt, temp = burst_tilt(scn)
        data = draw(scn, tilt, temp, pool, np.random.default_rng([seed, 99]))
        for m in METHODS:
            res = run_method(m, data)
            out[m]["err"].append((res.displacement_mm["moving"] - truth.displacement_mm)[1:])
            out[m]["sig"].append(res.sigma_mm["moving"][1:])
        crb["graph"].append(crb_sigma_mm(data, truth)["moving"][1:])
        crb["graph+drift"].append(crb_sigma_mm(
            data, truth, SolveOptions(drift_sigma_mm=DRIFT_SIGMA_MM))["moving"][1:])
    for m in METHODS:
        out[m] = {"by_seed": out[m]["err"], **{k: np.concatenate(v) for k, v in out[m].items()}}
    return out, {k: np.concatenate(v) for k, v in crb.items()}


def paired_difference(by_seed_a: list, by_seed_b: list, draws: int = 2000, seed: int = 0):
    """RMSE(a) − RMSE(b) per axis with a 95% bootstrap interval over seeds (mm).

    Captures of one campaign share its reference capture's error, so the campaign, not the
    capture, is the independent unit that is resampled; both methods see the same draws."""
    sq_a = np.array([np.nansum(e**2, axis=0) for e in by_seed_a])
    sq_b = np.array([np.nansum(e**2, axis=0) for e in by_seed_b])
    n = np.array([np.sum(np.isfinite(e), axis=0) for e in by_seed_a])
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(sq_a), size=(draws, len(sq_a)))
    diff = (np.sqrt(sq_a[picks].sum(1) / n[picks].sum(1))
            - np.sqrt(sq_b[picks].sum(1) / n[picks].sum(1)))
    point = np.sqrt(sq_a.sum(0) / n.sum(0)) - np.sqrt(sq_b.sum(0) / n.sum(0))
    return point, np.percentile(diff, 2.5, axis=0), np.percentile(diff, 97.5, axis=0)


def fmt3(v) -> str:
    return " ".join(f"{x:7.3f}" if np.isfinite(x) else "      -" for x in v)


def accuracy_table(profile: str, pool: np.ndarray, source: str, repeats: int,
                   longterm_captures: int, longterm_seeds: int) -> dict:
    """Every capture of a campaign shares its reference capture's error, so one longterm
    campaign is one sample of that part (per seed, tilt and graph swap places): pool seeds."""
    paper = paper_figures()
    print(f"\nTable 2 — RMSE per axis (mm), profile '{profile}', corner errors: {source}, "
          f"{repeats} repeats per table preset, longterm-6d {longterm_seeds} seeds × "
          f"{longterm_captures} captures")
    print(f"{'preset':<12}{'method':<12}{'RMSE x, y, z':>24}{'paper x, y, z':>24}"
          f"{'CRB x, y, z':>24}{'RMSE/σ x, y, z':>24}{'cov95':>7}{'n':>6}")
    summary = {}
    for name in (*TABLES, "longterm-6d"):
        lt = name == "longterm-6d"
        out, crb = run_preset(name, profile, pool, longterm_seeds if lt else repeats,
                              longterm_captures if lt else None)
        for m in METHODS:
            e, s = out[m]["err"], out[m]["sig"]
            rmse = np.sqrt(np.nanmean(e**2, axis=0))
            has_sig = np.isfinite(s).all()
            ratio = rmse / np.nanmean(s, axis=0) if has_sig else np.full(3, np.nan)
            cov = np.mean(np.abs(e) < 1.96 * s) if has_sig else np.nan
            ref = paper.get((name, m), np.full(3, np.nan))
            bound = np.sqrt(np.mean(crb[m]**2, axis=0)) if m in crb else np.full(3, np.nan)
            cov_txt = f"{100 * cov:6.1f}%" if np.isfinite(cov) else "      -"
            print(f"{name:<12}{m:<12}{fmt3(rmse):>24}{fmt3(ref):>24}{fmt3(bound):>24}"
                  f"{fmt3(ratio):>24}{cov_txt:>7}{len(e):>6}")
            summary[(name, m)] = rmse
            summary[(name, m, "crb")] = bound
        for other in ("tilt", "target"):
            summary[(name, "graph-" + other)] = paired_difference(
                out["graph"]["by_seed"], out[other]["by_seed"])
    graph_versus(summary)
    headline(summary, paper)
    paper_match(summary, paper)
    depth_floor(pool, summary)
    return summary


def graph_versus(summary: dict) -> None:
    """Is graph ≤ tilt and ≤ target? Paired RMSE differences with their bootstrap intervals."""
    print("\ngraph − other method, RMSE difference per axis, mm [95% interval, bootstrap over "
          "seeds]; negative = graph better, an interval across 0 = no detectable difference")
    for name in (*TABLES, "longterm-6d"):
        for other in ("tilt", "target"):
            point, lo, hi = summary[(name, "graph-" + other)]
            cells = "  ".join(f"{a} {p:+7.3f} [{l:+.3f}, {h:+.3f}]"
                              for a, p, l, h in zip("xyz", point, lo, hi))
            verdict = ("graph better or tied on every axis" if np.all(lo <= 0)
                       else f"graph worse on {''.join(a for a, l in zip('xyz', lo) if l > 0)}")
            print(f"{name:<12}vs {other:<8}{cells}   {verdict}")


def headline(summary: dict, paper: dict) -> None:
    """The paper's headline: mean RMSE over x/y-move presets (in-plane) and z-moves (out)."""
    print("\nheadline (paper's definition: mean of the three axes' RMSE over the x- and y-move "
          "presets = in-plane, over the z-move preset = out-of-plane), table4, mm")
    print(f"{'method':<12}{'in-plane':>10}{'out-of-plane':>14}{'paper in':>10}{'paper out':>11}")
    for m in ("target", "tilt", "graph", "graph+drift"):
        ours_in = np.mean([summary[(f"table4-{a}", m)] for a in "xy"])
        ours_out = np.mean(summary[("table4-z", m)])
        p = m if not m.startswith("graph") else "tilt"
        p_in = np.mean([paper[(f"table4-{a}", p)] for a in "xy"])
        p_out = np.mean(paper[("table4-z", p)])
        tag = "" if not m.startswith("graph") else "  (paper: its HIVBDM)"
        print(f"{m:<12}{ours_in:>10.3f}{ours_out:>14.3f}{p_in:>10.3f}{p_out:>11.3f}{tag}")


def plot_summary(summary: dict, paper: dict, path: str, title: str) -> None:
    """RMSE per axis and method (log scale) per preset, the paper's figures as black ticks and
    the graph's Cramér–Rao bound as grey ticks: one PNG a reader takes in at a glance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = ("table4-x", "table4-y", "table4-z", "longterm-6d")
    methods = ("target", "tilt", "graph", "graph+drift")
    colours = {"target": "#bbbbbb", "tilt": "#e69f00", "graph": "#0072b2", "graph+drift": "#56b4e9"}
    fig, axes = plt.subplots(1, len(presets), figsize=(15, 4.2), sharey=True)
    width = 0.2
    for ax, name in zip(axes, presets):
        for k, m in enumerate(methods):
            xs = np.arange(3) + (k - 1.5) * width
            ax.bar(xs, summary[(name, m)], width, color=colours[m], label=m)
            if (name, m) in paper:
                ax.scatter(xs, paper[(name, m)], marker="_", s=200, color="black", zorder=3,
                           label="paper (same method)" if k == 0 else None)
            if m.startswith("graph"):
                ax.scatter(xs, summary[(name, m, "crb")], marker="_", s=200, color="#666666",
                           zorder=3, label="Cramér–Rao bound" if m == "graph" else None)
        ax.set_xticks(range(3), ["x", "y", "z (depth)"])
        ax.set_yscale("log")
        ax.set_title(name)
        ax.grid(axis="y", which="both", alpha=0.3)
    axes[0].set_ylabel("RMSE per axis, mm (log)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.suptitle(title, y=0.99, fontsize=10)
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.93), ncol=6, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.84))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"\nwrote {path}")


def paper_match(summary: dict, paper: dict) -> None:
    """How near the paper our own target and tilt land, cell by cell (the profile's calibration)."""
    print("\nours / paper, table4 (the 'paper' profile is tuned for these to be near 1)")
    ratios = []
    for m in ("target", "tilt"):
        cells = []
        for a in "xyz":
            r = summary[(f"table4-{a}", m)] / paper[(f"table4-{a}", m)]
            ratios.extend(r)
            cells.append(f"{a}-moves " + " ".join(f"{v:5.2f}" for v in r))
        print(f"{m:<8}" + "   ".join(cells))
    ratios = np.array(ratios)
    inside = int(np.sum(np.abs(np.log(ratios)) <= np.log(2)))
    print(f"within a factor of two: {inside}/{len(ratios)} cells; geometric mean |ratio| "
          f"{np.exp(np.mean(np.abs(np.log(ratios)))):.2f}")


def depth_floor(pool: np.ndarray, summary: dict) -> None:
    """The moving target's depth is seen only in its own bursts, at the reference and at capture
    i: √2 × one burst's board-scale depth error bounds dz for any method (no temporal prior on
    the structure), hence the in-plane headline, whose mean over x, y, z includes dz."""
    ppm, _ = scale_error_ppm(pool, GRID_PX)
    dz = np.sqrt(2.0) * ppm * 9.75e-3
    best = min(np.mean([summary[(f"table4-{a}", m)][2] for a in "xy"]) for m in ("graph", "graph+drift"))
    print(f"\ndepth floor: dz >= sqrt(2) x {ppm * 9.75e-3:.2f} mm = {dz:.2f} mm on the x/y-move presets "
          f"(best graph dz there {best:.2f} mm), so the in-plane headline >= {dz / 3:.2f} mm for any "
          f"method; a 3x margin on the paper's 1.440 would need 0.480")
    paper = paper_figures()
    still_in = np.mean([paper[(f"table2-{a}", "stationary")] for a in "xy"])
    ours_in = np.mean([summary[(f"table2-{a}", "stationary")] for a in "xy"])
    graph_still = np.mean([summary[(f"table2-{a}", "graph")] for a in "xy"])
    print(f"the paper's own camera, not moving at all (table 2, same headline definition): "
          f"in-plane {still_in:.3f} mm, above the 0.480 of a 3x margin with no camera motion to "
          f"compensate; on this profile's table2 presets our 'stationary' gives {ours_in:.3f}, "
          f"graph {graph_still:.3f}")


def speed_table(profile: str, pool: np.ndarray, captures: int, appends: int) -> None:

    scn = make_scenario("longterm-6d", noise=profile, captures=captures + appends, frames_per_capture=1)
    tilt, temp = burst_tilt(scn)
    data = draw(scn, tilt, temp, pool, np.random.default_rng(5))
    t0 = time.perf_counter()
    solve("graph", data)
    batch_s = time.perf_counter() - t0
    head = replace(data, time_us=data.time_us[:captures], tilt_deg=data.tilt_deg[:captures],
                   temperature_c=data.temperature_c[:captures],
                   corners_px={n: c[:captures] for n, c in data.corners_px.items()},
                   corner_sigma_px={n: c[:captures] for n, c in data.corner_sigma_px.items()})
    inc = IncrementalGraph(head)
    ms = []
    for i in range(captures, captures + appends):
        t0 = time.perf_counter()
        inc.append({n: c[i] for n, c in data.corners_px.items()}, data.tilt_deg[i])
        ms.append(1e3 * (time.perf_counter() - t0))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nTable 3 — graph speed (longterm-6d, {captures + appends} captures, two boards × 20 corners)")
    print(f"{'captures':>9}{'batch LM+Huber+marginals s':>28}{'iSAM2 append median ms':>24}"
          f"{'p90 ms':>8}{'peak RSS MiB':>14}")
    print(f"{captures + appends:>9}{batch_s:>28.2f}{np.median(ms):>24.1f}"
          f"{np.percentile(ms, 90):>8.1f}{peak:>14.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (under ~2 minutes)")
    parser.add_argument("--profile", default="paper", help="simulator noise profile")
    parser.add_argument("--sigma-px", type=float, default=None,
                        help="corner sigma instead of measuring it on renders")
    parser.add_argument("--png", default=None, help="also draw the RMSE table as a PNG here")
    parser.add_argument("--speed-only", action="store_true",
                        help="only table 3 (i.i.d. 0.04 px corners): a quick re-time on a quiet host")
    args = parser.parse_args()
    if args.speed_only:
        speed_table(args.profile, gaussian_pool(0.04), 844, 20)
        return
    repeats = 12 if args.quick else 40
    long_c = 288 if args.quick else 864
    long_seeds = 4 if args.quick else 12
    if args.sigma_px is not None:
        pool, source = gaussian_pool(args.sigma_px), f"i.i.d. Gaussian {args.sigma_px} px"
    else:
        pool = render_error_pool(args.profile, 4 if args.quick else 12, 10)
        rms = float(np.sqrt(np.nanmean(pool**2)))
        source = (f"burst-mean (10 frames) detection errors on {len(pool)} rendered board views, "
                  f"resampled with random sign ({rms:.4f} px RMS per coordinate)")
        ppm, iid = scale_error_ppm(pool, GRID_PX)
        print(f"Table 0 — {source}")
        print(f"  board-scale part of those fields: {ppm:.0f} ppm RMS = {ppm * 9.75e-3:.2f} mm of "
              f"apparent depth at 9.75 m; i.i.d. noise of the same RMS would give {iid:.0f} ppm "
              f"({iid * 9.75e-3:.2f} mm): the errors are spatially correlated (shimmer)")
        print(f"  corner sigma given to the solvers and the CRB (same depth effect, i.i.d.): "
              f"{effective_sigma_px(pool):.4f} px")
    summary = accuracy_table(args.profile, pool, source, repeats, long_c, long_seeds)
    if args.png:
        plot_summary(summary, paper_figures(), args.png,
                     f"benchmarks/accuracy.py, profile '{args.profile}': RMSE per axis and method "
                     f"({repeats} repeats per table preset, longterm {long_seeds} × {long_c} captures)")
    speed_table(args.profile, pool, 844 if not args.quick else 268, 20)


if __name__ == "__main__":
    main()
