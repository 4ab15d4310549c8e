"""The GTSAM graph method on projected known truth: exactness, efficiency, honesty, bad input."""

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("gtsam")

from pipeline.core import Intrinsics, Quality, rotation_vector
from pipeline.estimation import (
    SolveOptions,
    board_pose_candidates,
    board_poses,
    solve,
    tilt_constrained_poses,
    tilt_up_vectors,
)
from pipeline.estimation.graph import _conditioning as GC
from pipeline.estimation.graph import _marginals as GM
from pipeline.estimation.graph import _solve as G
from pipeline.estimation.graph import (
    capture_data,
    capture_windows,
    crb_sigma_mm,
    lab_truth,
    table4_truth,
)
from pipeline.estimation.graph._solve import (
    IncrementalGraph,
    build_graph,
    campaign_tilt_constrained,
    displacement_jacobian,
    initial_values,
    prepare,
)


def err(res, truth):
    return res.displacement_mm["moving"] - truth.displacement_mm


def random_campaign(C: int, seed: int, span_mm: float = 5.0):
    """Lab truth: random displacements (capture 0 the reference) and cantilever pitches."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(-span_mm, span_mm, (C, 3))
    d[0] = 0
    return lab_truth(d, rng.uniform(-0.004, 0.0, C) * (np.arange(C) > 0))


def test_exact_on_noise_free_data_with_k3_distortion():
    intr = Intrinsics(10416.7, 10400.0, 1290.0, 1030.0, (-0.2, 0.5, 1e-4, -2e-4, 3.0))
    truth = replace(table4_truth(2), intrinsics=intr)
    data = capture_data(truth, corner_sigma_px=0.0, tilt_sigma_deg=0.0)
    res = solve("graph", data, SolveOptions(yaw_sigma_deg=None))
    np.testing.assert_allclose(res.displacement_mm["moving"], truth.displacement_mm, atol=1e-3)
    assert (res.quality == Quality.OK).all()
    assert np.nanmax(res.reproj_rms_px) < 1e-3
    # the default yaw prior assumes no rotation about gravity; the camera (rolled 0.3°) turns
    # about its own x axis, so 2e-5 rad of true yaw is pulled to zero: a small, known bias
    biased = solve("graph", data)
    assert np.abs(biased.displacement_mm["moving"] - truth.displacement_mm).max() < 0.1
    # camera dropped 2/3·θ·L: rotation -4 mrad about camera x, centre 0.54 mm down (y)
    assert res.camera_r_deg[-1, 0] == pytest.approx(np.degrees(-0.004), abs=1e-5)
    assert res.camera_t_mm[-1, 1] == pytest.approx(2 / 3 * 0.004 * 203.2, abs=1e-3)


def test_noisy_campaign_is_near_the_bound_and_honest():
    """48 captures, moving target and camera: RMSE near the CRB, sigmas match the errors."""
    truth = random_campaign(48, 7, span_mm=20.0)
    errs, sig = [], []
    for seed in range(3):
        data = capture_data(truth, corner_sigma_px=0.05, tilt_sigma_deg=0.003, seed=seed)
        res = solve("graph", data)
        errs.append(err(res, truth)[1:])
        sig.append(res.sigma_mm["moving"][1:])
    errs, sig = np.concatenate(errs), np.concatenate(sig)
    rmse = np.sqrt(np.mean(errs**2, axis=0))
    crb = np.mean(crb_sigma_mm(data, truth)["moving"][1:], axis=0)
    assert rmse[0] < 0.8 and rmse[1] < 0.4 and rmse[2] < 6.0
    assert (rmse < 1.5 * crb).all()
    ratio = rmse / sig.mean(axis=0)
    assert ((ratio > 0.6) & (ratio < 1.5)).all(), ratio
    assert 0.85 < np.mean(np.abs(errs) < 1.96 * sig) < 1.0


def test_graph_beats_target_on_table4():
    truth = table4_truth(1)
    g, t = [], []
    for seed in range(4):
        data = capture_data(truth, corner_sigma_px=0.05, tilt_sigma_deg=0.003, seed=seed)
        g.append(err(solve("graph", data), truth)[1:])
        t.append(err(solve("target", data), truth)[1:])
    rmse_g = np.sqrt(np.mean(np.concatenate(g) ** 2, axis=0))
    rmse_t = np.sqrt(np.mean(np.concatenate(t) ** 2, axis=0))
    assert (rmse_g < rmse_t).all(), (rmse_g, rmse_t)


def test_displacement_jacobian_matches_finite_differences():
    import gtsam

    rng = np.random.default_rng(1)
    N0 = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.2), rng.normal(size=3))
    Ni = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.2), rng.normal(size=3))
    d, J = displacement_jacobian(N0, Ni)
    num = np.zeros((3, 12))
    h = 1e-7
    for k in range(12):
        xi = np.zeros(6)
        xi[k % 6] = h
        a, b = (N0.retract(xi), Ni) if k < 6 else (N0, Ni.retract(xi))
        num[:, k] = (displacement_jacobian(a, b)[0] - d) / h
    np.testing.assert_allclose(J, num, atol=1e-5)


def test_level_frame_and_tilt_residuals():
    truth = table4_truth(1)                     # +y: down along the board, nearly vertical
    res = solve("graph", capture_data(truth, corner_sigma_px=0.0, tilt_sigma_deg=0.0))
    lvl = res.level_displacement_mm["moving"][-1]
    assert lvl[1] == pytest.approx(50.8, rel=0.01)  # settlement reads positive down
    assert np.nanmax(res.extras["tilt_residual_deg"]) < 1e-4


def test_without_tilt_and_with_pier_rotation():
    truth = table4_truth(0)
    data = capture_data(truth, corner_sigma_px=0.02, tilt_sigma_deg=0.002, seed=1)
    res = solve("graph", data, SolveOptions(use_tilt=False))
    assert res.level_displacement_mm is None
    assert np.isfinite(res.displacement_mm["moving"]).all()
    rot = solve("graph", data, SolveOptions(pier_rotation=True))
    assert np.isfinite(rot.sigma_mm["moving"][1:]).all()
    # releasing the moving target's rotation adds unknowns to the same data: no marginal sigma
    # may shrink (1% for the different linearisation points), and some must grow
    fixed = solve("graph", data).sigma_mm["moving"][1:]
    released = rot.sigma_mm["moving"][1:]
    assert (released >= 0.99 * fixed).all()
    assert (released > 1.05 * fixed).any()


def test_released_yaw_prior_widens_the_depth_sigma_and_the_config_key_reaches_the_solver():
    import yaml

    from pipeline.config import parse_campaign
    from pipeline.core import UserError
    from pipeline.processing._steps import solve_options

    truth = table4_truth(0)
    data = capture_data(truth, corner_sigma_px=0.02, tilt_sigma_deg=0.002, seed=1)
    prior = solve("graph", data).sigma_mm["moving"][1:]
    free = solve("graph", data, SolveOptions(yaw_sigma_deg=None)).sigma_mm["moving"][1:]
    # the yaw about gravity is then fixed by the boards alone: depth (z) loses most
    assert (free[:, 2] > 1.2 * prior[:, 2]).all() and (free >= 0.99 * prior).all()
    from tests.conftest import ROOT

    raw = yaml.safe_load((ROOT / "configs" / "lab-9.75m.yaml").read_text())
    for value, expected in ((None, None), (0.05, 0.05)):
        raw.setdefault("processing", {})["yaw_sigma_deg"] = value
        campaign = parse_campaign(yaml.safe_dump(raw), "c.yaml", validate_plugins=False)
        assert solve_options(campaign).yaw_sigma_deg == expected
    raw["processing"]["yaw_sigma_deg"] = -1
    with pytest.raises(UserError, match="yaw_sigma_deg"):
        parse_campaign(yaml.safe_dump(raw), "c.yaml", validate_plugins=False)


def test_bad_input_is_flagged_and_the_rest_solves():
    truth = table4_truth(0)
    data = capture_data(truth, corner_sigma_px=0.03, tilt_sigma_deg=0.002, seed=2)
    corners = {n: c.copy() for n, c in data.corners_px.items()}
    corners["moving"][2] = np.nan
    corners["stationary"][3, 4:] = np.nan
    corners["stationary"][3, :4] = np.nan
    corners["moving"][5, 7] += 40.0             # one wild corner: Huber
    tilt = data.tilt_deg.copy()
    tilt[4] = np.nan
    tilt[6] += 2.0                              # tilt outlier
    res = solve("graph", replace(data, corners_px=corners, tilt_deg=tilt))
    d = res.displacement_mm["moving"]
    assert np.isnan(d[2]).all() and res.quality[2] == Quality.MISSING_TARGET
    assert np.isnan(d[3]).all() and res.quality[3] == Quality.MISSING_TARGET
    assert res.quality[4] == Quality.DEGRADED and np.isfinite(d[4]).all()
    good = [1, 4, 5, 6, 7]
    assert np.abs(err(res, truth)[good, :2]).max() < 1.0
    assert any("no tilt" in n for n in res.notes)


def test_reference_unusable_gives_nan_not_an_exception():
    truth = table4_truth(0)
    data = capture_data(truth, corner_sigma_px=0.03, tilt_sigma_deg=0.002)
    corners = {n: c.copy() for n, c in data.corners_px.items()}
    corners["moving"][0] = np.nan
    res = solve("graph", replace(data, corners_px=corners))
    assert np.isnan(res.displacement_mm["moving"]).all()
    assert (res.quality >= Quality.MISSING_TARGET).all()


def test_isam2_append_agrees_with_batch():
    C, extra = 12, 4
    d = np.zeros((C + extra, 3))
    d[:, 2] = np.linspace(0, 10, C + extra)
    truth = lab_truth(d, -0.004 * (np.arange(C + extra) > 0))
    data = capture_data(truth, corner_sigma_px=0.04, tilt_sigma_deg=0.002, seed=4)
    head = replace(data, time_us=data.time_us[:C], tilt_deg=data.tilt_deg[:C],
                   corners_px={n: c[:C] for n, c in data.corners_px.items()},
                   corner_sigma_px={n: c[:C] for n, c in data.corner_sigma_px.items()})
    inc = IncrementalGraph(head)
    for i in range(C, C + extra):
        disp, sig = inc.append({n: c[i] for n, c in data.corners_px.items()}, data.tilt_deg[i])
    batch = solve("graph", data)
    # same smoothing problem; Huber weights and linearization points differ a little
    assert (np.abs(disp["moving"] - batch.displacement_mm["moving"][-1]) < 0.2 * sig["moving"]).all()
    np.testing.assert_allclose(sig["moving"], batch.sigma_mm["moving"][-1], rtol=0.15)
    lost = inc.append({n: np.full_like(c[0], np.nan) for n, c in data.corners_px.items()}, None)
    assert np.isnan(lost[0]["moving"]).all()


def test_aspect_ratio_error_is_refined_not_read_as_board_tilt():
    """fy 0.4% off: squares look foreshortened; the closed forms tilt the board, the graph's
    Cal3DS2 (mean focal held, fx - fy free within the calibration sigma) mostly corrects it."""
    truth = table4_truth(2)
    data = capture_data(truth, corner_sigma_px=0.0, tilt_sigma_deg=0.0)
    i = data.intrinsics
    bad = replace(data, intrinsics=Intrinsics(i.fx, i.fy * 1.004, i.cx, i.cy, i.dist),
                  intrinsics_sigma={"fx": 20.0, "fy": 20.0})
    tilt = np.abs(err(solve("tilt", bad), truth)).max(axis=0)
    graph = np.abs(err(solve("graph", bad), truth)).max(axis=0)
    assert tilt[0] > 1.0 and graph[0] < 0.4 * tilt[0]


def test_reference_mirror_pose_is_rejected_by_the_campaign():
    """A reference view that picks IPPE's mirror solution (near-equal RMS at 9.75 m) must not
    seed every capture: the campaign's summed reprojection error chooses the true one."""

    C = 24
    truth = lab_truth(np.zeros((C, 3)), np.linspace(0.0, -0.004, C))
    data = capture_data(truth, corner_sigma_px=0.05, tilt_sigma_deg=0.001, seed=3)
    name, ref = "stationary", data.reference
    free = board_poses(data, name)
    pts, img = data.boards[name].points_mm, data.corners_px[name][ref]
    R_true = truth.poses[name][0]

    def off_deg(R, i=ref):
        return np.degrees(np.linalg.norm(rotation_vector(R.T @ R_true[i])))

    mirror = max(board_pose_candidates(pts, img, data.intrinsics), key=lambda c: off_deg(c[0]))
    assert off_deg(mirror[0]) > 5.0
    R_cb, t_cb = free.R_cb.copy(), free.t_cb_mm.copy()
    R_cb[ref], t_cb[ref] = mirror[0], mirror[1]
    forced = replace(free, R_cb=R_cb, t_cb_mm=t_cb)
    up = tilt_up_vectors(data)
    assert off_deg(tilt_constrained_poses(data, name, forced, up, SolveOptions()).R_cb[ref]) > 5.0
    chosen = campaign_tilt_constrained(data, name, forced, up, SolveOptions())
    assert off_deg(chosen.R_cb[ref]) < 3.0
    assert off_deg(chosen.R_cb[-1], -1) < 3.0       # every capture inherits the choice


def test_coarse_start_reaches_the_direct_optimum():
    """Solving a ~64-capture subset first only changes where dogleg starts, not where it ends:
    on 200 captures both starts give the same displacements (to 1 µm) and the coarse start
    is closer to the optimum in the common mode the closed forms get wrong."""
    import gtsam


    C = 200
    truth = random_campaign(C, 11)
    data = capture_data(truth, corner_sigma_px=0.05, tilt_sigma_deg=0.003, seed=2)
    prep = G.prepare(data, SolveOptions())
    direct = G.initial_values(prep, prep.init)
    coarse = G.coarse_start(prep, direct)
    assert coarse.size() == direct.size()
    assert G.coarse_start(replace(prep, included=prep.included & (np.arange(C) < 100)), direct) is None
    graph = G.build_graph(prep, direct, robust=False)
    ends = [G.optimize(graph, v) for v in (direct, coarse)]
    assert graph.error(ends[1]) == pytest.approx(graph.error(ends[0]), rel=1e-7)
    key = G.mov_key(0, C - 1)
    np.testing.assert_allclose(ends[1].atPose3(key).translation(), ends[0].atPose3(key).translation(),
                               atol=1e-6)
    yaw = [np.linalg.norm(gtsam.Pose3.Logmap(v.atPose3(G.cam_key(C - 1)).between(
        ends[0].atPose3(G.cam_key(C - 1))))[:3]) for v in (direct, coarse)]
    assert yaw[1] < yaw[0]


def test_windows_cover_the_campaign_and_agree_with_one_graph():
    """300 captures in windows of 100 (each with the reference) vs one graph: every capture
    solved once, the reference at zero, displacements within the sigmas of the whole."""

    wins = capture_windows(301, 0, 100)
    assert [len(w) for w in wins] == [101, 101, 101] and all(w[0] == 0 for w in wins)
    assert np.array_equal(np.unique(np.concatenate(wins)), np.arange(301))
    assert [len(w) - 1 for w in capture_windows(250, 5, 100)] == [83, 83, 83]   # no stub window

    C = 300
    truth = random_campaign(C, 4)
    data = capture_data(truth, corner_sigma_px=0.05, tilt_sigma_deg=0.003, seed=1)
    data = replace(data, quality=np.where(np.arange(C) == 150, int(Quality.DEGRADED), 0).astype(np.int8))
    whole = solve("graph", data)
    split = solve("graph", data, SolveOptions(window_captures=100))
    assert split.notes[0].startswith("graph: 300 captures solved in 3 windows")
    assert np.isfinite(split.displacement_mm["moving"]).all() and np.isfinite(split.sigma_mm["moving"]).all()
    np.testing.assert_allclose(split.displacement_mm["moving"][0], 0.0, atol=1e-12)
    assert split.quality[150] == Quality.DEGRADED and (np.delete(split.quality, 150) == Quality.OK).all()
    diff = split.displacement_mm["moving"] - whole.displacement_mm["moving"]
    assert (np.abs(diff)[1:] < 2.0 * whole.sigma_mm["moving"][1:]).all()
    # the windows' own error against truth is still near the whole graph's
    rmse = lambda r: np.sqrt(np.mean(err(r, truth)[1:] ** 2, axis=0))
    assert (rmse(split) < 1.3 * rmse(whole)).all()


def test_tiny_pixel_sigmas_keep_exact_marginals():
    """At 0.01 px GTSAM's Cholesky calls the information matrix indeterminate (condition
    ~1e15); both fallbacks give GTSAM's covariances where it works, each other's where it does
    not, and honest sigmas, with the calibration prior left as it is."""
    import gtsam


    truth = random_campaign(16, 3, span_mm=20.0)

    def covariances(corner_sigma_px):
        data = capture_data(truth, corner_sigma_px=corner_sigma_px, tilt_sigma_deg=0.003, seed=0)
        prep = prepare(data, SolveOptions(huber_k=None))
        values = initial_values(prep, truth.poses)
        graph = build_graph(prep, values, robust=False)
        out = {name: GM.displacement_covariances(prep, graph, values, m)[1]["moving"][1:]
               for name, m in (("schur", GC.CalibrationSchurMarginals(prep, graph, values, False)),
                               ("scaled", GC.EquilibratedMarginals(graph, values)))}
        try:
            out["gtsam"] = GM.displacement_covariances(prep, graph, values)[1]["moving"][1:]
        except RuntimeError:
            pass
        return out

    normal, tiny = covariances(0.1), covariances(0.01)
    np.testing.assert_allclose(normal["schur"], normal["gtsam"], rtol=1e-6)
    np.testing.assert_allclose(normal["scaled"], normal["gtsam"], rtol=1e-6)
    assert "gtsam" not in tiny
    np.testing.assert_allclose(tiny["schur"], tiny["scaled"], rtol=1e-6)

    errs, sig = [], []
    for seed in range(6):
        data = capture_data(truth, corner_sigma_px=0.01, tilt_sigma_deg=0.0005, seed=seed)
        if seed == 0:
            prep = prepare(data, SolveOptions(huber_k=None))
            values = initial_values(prep, truth.poses)
            with pytest.raises(RuntimeError):
                gtsam.Marginals(build_graph(prep, values, robust=False), values)
        res = solve("graph", data)
        assert not any("marginals" in n for n in res.notes), res.notes
        errs.append(err(res, truth)[1:])
        sig.append(res.sigma_mm["moving"][1:])
    errs, sig = np.concatenate(errs), np.concatenate(sig)
    ratio = np.sqrt(np.mean(errs**2, axis=0)) / sig.mean(axis=0)
    assert ((ratio > 0.7) & (ratio < 1.4)).all(), ratio
    assert 0.85 < np.mean(np.abs(errs) < 1.96 * sig) < 1.0


def test_held_calibration_share_is_how_an_intrinsics_error_moves_the_result():
    """A graph that holds K (or all of K but the aspect) carries the calibration's covariance
    through X = M⁻¹ N: the displacements of the same corners solved with the held intrinsics
    off by δh move by −J X δh (principal point 20 px, focal 0.05%, k1 0.01: sign, units and
    frame), and a looser calibration widens the sigmas."""
    truth = random_campaign(10, 5, span_mm=20.0)
    data = capture_data(truth, corner_sigma_px=0.0, tilt_sigma_deg=0.0)
    i = data.intrinsics
    # calibration coordinates held: mean focal, fx − fy, u0, v0, k1, k2, p1, p2
    cases = ((np.r_[0, 0, 20.0, 0, 0, 0, 0, 0], Intrinsics(i.fx, i.fy, i.cx + 20.0, i.cy, i.dist)),
             (np.r_[i.fx * 5e-4, 0, 0, 0, 0, 0, 0, 0],
              Intrinsics(i.fx * 1.0005, i.fy * 1.0005, i.cx, i.cy, i.dist)),
             (np.r_[0, 0, 0, 0, 0.01, 0, 0, 0],
              Intrinsics(i.fx, i.fy, i.cx, i.cy, (i.dist[0] + 0.01, *i.dist[1:]))))
    for opts in (SolveOptions(refine_intrinsics=False, huber_k=None),
                 SolveOptions(refine_only_aspect=True, huber_k=None)):
        prep = prepare(data, opts)
        start = initial_values(prep, truth.poses)
        values = G.optimize(build_graph(prep, start, robust=False), start)
        sens = GC.CalibrationSensitivity(prep, values, robust=False)
        rows = sens.rows([G.mov_key(0, 0)]).shape[1]
        base = solve("graph", data, opts).displacement_mm["moving"]
        N_ref = values.atPose3(G.mov_key(0, 0))
        for dk, off in cases:
            if rows == 7:                   # the aspect is solved, not held
                dk = np.delete(dk, 1)
            moved = solve("graph", replace(data, intrinsics=off), opts).displacement_mm["moving"] - base
            predicted = np.zeros_like(moved)
            for c in range(1, data.n_captures):
                _, J = displacement_jacobian(N_ref, values.atPose3(G.mov_key(0, c)))
                predicted[c] = -(J @ sens.rows([G.mov_key(0, 0), G.mov_key(0, c)]) @ dk) / G.MM
            assert np.abs(moved).max() > 5e-3                     # the error does move the result
            np.testing.assert_allclose(moved, predicted, atol=0.05 * np.abs(moved).max())
    opts = SolveOptions(refine_intrinsics=False, huber_k=None)
    noisy = capture_data(truth, corner_sigma_px=0.05, tilt_sigma_deg=0.003, seed=1)
    tight = solve("graph", replace(noisy, intrinsics_sigma={"fx": 0.1, "fy": 0.1, "cx": 0.1, "cy": 0.1}), opts)
    loose = solve("graph", replace(noisy, intrinsics_sigma={"fx": 20.0, "fy": 20.0, "cx": 5.0, "cy": 5.0}), opts)
    np.testing.assert_allclose(loose.displacement_mm["moving"], tight.displacement_mm["moving"], atol=1e-9)
    assert (loose.sigma_mm["moving"][1:] > tight.sigma_mm["moving"][1:]).all()


def test_the_calibrations_own_aspect_sigma_is_what_the_graph_carries():
    """intrinsics_sigma.aspect (the calibration's sigma of fx - fy, from its covariance) is the
    aspect sigma; without it fx and fy count as independent (their root sum of squares), and the
    mean focal has the mean of their sigmas either way."""
    from types import SimpleNamespace

    from pipeline.estimation import SolveOptions
    from pipeline.estimation.graph._factors import ASPECT, calibration_sigmas

    given = {"fx": 6.0, "fy": 8.0, "cx": 7.0, "cy": 6.0, "k1": 0.01, "k2": 1.0, "p1": 2e-4,
             "p2": 2e-4}
    plain = calibration_sigmas(SimpleNamespace(intrinsics_sigma=given), SolveOptions())
    own = calibration_sigmas(SimpleNamespace(intrinsics_sigma={**given, "aspect": 1.5}),
                             SolveOptions())
    assert plain[ASPECT] == pytest.approx(10.0) and own[ASPECT] == pytest.approx(1.5)
    assert plain[0] == own[0] == pytest.approx(7.0)
    np.testing.assert_array_equal(np.delete(plain, ASPECT), np.delete(own, ASPECT))
