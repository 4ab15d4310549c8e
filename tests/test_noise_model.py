"""The noise model from the campaign's own data: the tilt sensor's Allan deviation, variance
components (pure least squares and the graph's), and what the results record."""

from dataclasses import replace

import numpy as np
import pytest
import yaml

from pipeline.estimation import estimate_variance_components, variance_factors
from pipeline.processing._noise import allan_variance, tilt_noise_from_series


def dense_series(rng, sigma_deg, rw_step_deg=0.0, segments=20, seconds=2.0, hz=20.0, gap_s=600.0):
    """A CX-1-like stream: 20 Hz segments around bursts, a gap between; white noise plus an
    optional bias random walk that runs through the gaps too (stepped at 20 Hz throughout)."""
    n_seg = int(seconds * hz) + 1
    t = np.concatenate([k * gap_s * 1e6 + np.arange(n_seg) * 1e6 / hz for k in range(segments)])
    t = t.astype(np.int64)
    steps_total = int(segments * gap_s * hz)
    walk = np.cumsum(rng.normal(0.0, rw_step_deg, (steps_total, 2)), axis=0) if rw_step_deg else \
        np.zeros((steps_total, 2))
    idx = np.minimum((t / 1e6 * hz).astype(int), steps_total - 1)
    x = 0.3 + walk[idx] + rng.normal(0.0, sigma_deg, (len(t), 2))
    return t, x


def test_allan_deviation_recovers_white_noise_and_is_not_fooled_by_a_random_walk():
    rng = np.random.default_rng(1)
    burst = 6                                     # 3 frames at 10 fps, 20 Hz readings
    t, x = dense_series(rng, 0.002)
    white = tilt_noise_from_series(t, x, burst, span_s=20 * 600.0)
    assert white.white_deg == pytest.approx(0.002 / np.sqrt(burst), rel=0.12)
    assert not white.walk_visible and white.walk_drift_deg == 0.0 and white.segments == 20
    assert white.sigma_deg == white.white_deg
    # a bias random walk 10x the white noise over a campaign: the readings' plain spread is
    # dominated by it, the white part of the Allan deviation at the burst length is not; the
    # walk is seen (and reported, not added: the series cannot tell it from motion)
    t, x = dense_series(rng, 0.002, rw_step_deg=0.0004)
    walked = tilt_noise_from_series(t, x, burst, span_s=20 * 600.0)
    assert np.std(x, axis=0).mean() > 20 * walked.white_deg
    assert walked.white_deg == pytest.approx(0.002 / np.sqrt(burst), rel=0.2)
    assert walked.walk_visible and walked.walk_drift_deg > 3 * walked.white_deg
    assert walked.sigma_deg == walked.white_deg
    # too few dense segments: no estimate
    assert tilt_noise_from_series(t[:80], x[:80], burst, span_s=1200.0) is None
    assert allan_variance(np.zeros(5), 3) == (pytest.approx(np.nan, nan_ok=True), 0)


def test_variance_components_recover_known_group_variances():
    """Three groups of one linear model with sigmas 1, 3 and 0.2, started all at 1."""
    rng = np.random.default_rng(2)
    true = {0: 1.0, 1: 3.0, 2: 0.2}
    n = {0: 300, 1: 300, 2: 120}
    groups = np.concatenate([np.full(n[g], g) for g in true])
    A = rng.normal(size=(len(groups), 12))
    x = rng.normal(size=12)
    y = A @ x + np.concatenate([rng.normal(0.0, true[g], n[g]) for g in true])
    sigma, _xhat, iterations = estimate_variance_components(A, y, groups, {0: 1.0, 1: 1.0, 2: 1.0})
    for g, s in true.items():
        assert sigma[g] == pytest.approx(s, rel=0.12), (g, sigma)
    assert 1 < iterations < 50
    # redundancy sums to n - u, and a wrong start alone is what the first factors report
    w = np.ones(len(groups))
    f = variance_factors(A * w[:, None], y - A @ np.linalg.lstsq(A, y, rcond=None)[0], groups)
    assert sum(gf.r for gf in f.values()) == pytest.approx(len(groups) - 12, abs=1e-6)
    assert f[1].factor > 5 and f[2].factor < 0.2


def test_graph_variance_components_scale_wrong_corner_sigmas_to_the_data():
    """i.i.d. corner noise of 0.05 px given to the graph as 0.02 px: the linear-mode
    variance components bring each board's sigma back near 0.05, and the sigmas then cover."""
    pytest.importorskip("gtsam")
    import json

    from pipeline.estimation import NOISE_ATTR, SolveOptions, solve
    from pipeline.estimation.graph import capture_data, lab_truth

    rng = np.random.default_rng(3)
    C = 10
    d = rng.uniform(-5, 5, (C, 3))
    d[0] = 0
    truth = lab_truth(d, rng.uniform(-0.004, 0.0, C) * (np.arange(C) > 0))
    data = capture_data(truth, corner_sigma_px=0.05, tilt_sigma_deg=0.003, seed=0)
    wrong = replace(data, corner_sigma_px={k: np.full(C, 0.02) for k in data.corner_sigma_px})
    res = solve("graph", wrong, SolveOptions(estimate_corner_sigma=True))
    est = json.loads(res.attrs[NOISE_ATTR])
    for board, s in est["corner_sigma_px_median"].items():
        assert 0.04 < s < 0.062, (board, s)
    assert est["groups"]["moving"]["r"] > 12 and est["iterations"] >= 2
    plain = solve("graph", wrong)
    assert NOISE_ATTR not in plain.attrs
    from pipeline.detection import affine_basis
    from pipeline.estimation.graph._vce import linear_modes

    xy = data.corners_px["moving"][0]
    np.testing.assert_allclose(linear_modes(xy), affine_basis(xy)[:, 2:], atol=1e-12)
    assert (res.sigma_mm["moving"][1:] > 1.8 * plain.sigma_mm["moving"][1:]).all()


def test_noise_model_records_what_was_estimated(small_noise_store):
    """A campaign with no noise settings: the tilt sigma comes from the sensor's Allan
    deviation, the corner sigmas from the graph's variance components; both are in the
    result's noise_model attribute, and a set tilt.sigma_deg is still honoured."""
    pytest.importorskip("gtsam")
    import json

    from pipeline.config import parse_campaign
    from pipeline.processing import _steps as process
    from stores import CampaignStore

    store = CampaignStore.open(small_noise_store, mode="a")
    campaign, text = process.load_campaign_for(store)
    process.detect_frames(store, campaign, process.pending_detection(store))
    raw = yaml.safe_load(text)
    raw["tilt"].pop("sigma_deg")
    raw.pop("processing", None)
    blind_text = yaml.safe_dump(raw)
    blind = parse_campaign(blind_text, "blind.yaml", validate_plugins=False)
    assembled = process.assemble(store, blind)
    assert assembled.tilt_noise is not None
    assert assembled.data.tilt_sigma_deg == pytest.approx(assembled.tilt_noise.sigma_deg)
    result = process.solve_method("graph", assembled, blind)
    version = process.store_result(store, "graph", result, assembled, blind_text, blind)
    attrs = CampaignStore.open(small_noise_store).read_results("graph", version).attrs
    nm = json.loads(attrs["noise_model"])
    assert nm["tilt_sigma_source"] == "data" and nm["corner_sigma_source"] == "data"
    assert nm["tilt_noise"]["white_deg"] == pytest.approx(nm["tilt_sigma_deg"])
    assert set(nm["estimated"]["factors"]) == {"moving", "stationary"}
    assert nm["corner_sigma_px_median"] == nm["estimated"]["corner_sigma_px_median"]
    assert nm["focal_sigma_px"] > 0
    # the campaign has a calibration (camera.intrinsics_sigma): K is held at it, not refined
    assert nm["intrinsics"] == "held at the calibration"
    held = blind.camera.intrinsics
    assert list(attrs["solved_intrinsics"])[:4] == pytest.approx([held.fx, held.fy, held.cx, held.cy])
    gain = nm["tilt_gain"]              # fitted on the campaign's captures, its sigma stored
    assert gain["captures"] >= 3 and len(gain["gain"]) == 2 and not gain["applied"]
    from pipeline.processing._report import noise_model_line

    line = noise_model_line(attrs["noise_model"])
    assert "(data, Allan deviation)" in line and "variance factors moving" in line
    assert "intrinsics held at the calibration" in line
    assert "tilt sensor scale error x / y" in line and "(not applied: nominal mounting)" in line
    assert "Infinity" not in attrs["noise_model"]          # an undetermined sigma is null
    # a set value is honoured and nothing is estimated
    raw["tilt"]["sigma_deg"] = 0.002
    raw["processing"] = {"slow_shimmer_ratio": 0.5, "refine_intrinsics": True}
    fixed = parse_campaign(yaml.safe_dump(raw), "fixed.yaml", validate_plugins=False)
    a2 = process.assemble(store, fixed)
    assert a2.data.tilt_sigma_deg == 0.002
    r2 = process.solve_method("graph", a2, fixed)
    nm2 = process.noise_model(a2, fixed, process.solve_options(fixed), r2)
    assert nm2["tilt_sigma_source"] == "config" and "estimated" not in nm2
    assert nm2["intrinsics"] == "refined"
    assert r2.attrs["solved_intrinsics"][:4] != pytest.approx([held.fx, held.fy, held.cx, held.cy])
    raw["processing"]["refine_intrinsics"] = "aspect"        # only fx − fy moves (within floors)
    aspect = parse_campaign(yaml.safe_dump(raw), "aspect.yaml", validate_plugins=False)
    assert process.intrinsics_policy(process.solve_options(aspect)) == \
        "aspect refined, the rest held at the calibration"
    fx, fy, cx, cy = process.solve_method("graph", a2, aspect).attrs["solved_intrinsics"][:4]
    assert abs(fx + fy - held.fx - held.fy) < 6 and abs(cx - held.cx) < 0.5 and abs(cy - held.cy) < 0.5


@pytest.fixture(scope="module")
def small_noise_store(tmp_path_factory):
    from pipeline.acquisition import import_archive
    from pipeline.simulation import make_scenario, write_archive
    from stores import CampaignStore

    work = tmp_path_factory.mktemp("noise")
    # oracle: no calibration at import (12 renders); the test strips the noise settings itself
    archive = write_archive(make_scenario("table2-y", captures=4, frames_per_capture=2, seed=5),
                            work / "archive", oracle=True)
    store = CampaignStore.create(str(work / "s.zarr"),
                                 campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    return str(work / "s.zarr")
