"""The Prefect processing flow in-process, on one session-scoped test harness."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import processing as process
from pipeline.acquisition import import_archive
from pipeline.config import ConfigError, parse_campaign
from pipeline.core import UserError
from pipeline.detection import corner_floor_px
from pipeline.processing import burst_scatter_sigma_deg, tilt_sigma_note
from pipeline.processing.flows import process_flow
from pipeline.simulation import make_scenario, write_archive
from stores import CampaignStore

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    work = tmp_path_factory.mktemp("flow")
    # oracle: a test of the flows, not of calibration (blind views cost ≈ 10 s)
    archive = write_archive(make_scenario("table2-y", captures=4, frames_per_capture=2, seed=5),
                            work / "archive", oracle=True)
    store = CampaignStore.create(str(work / "s.zarr"), campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    return str(work / "s.zarr")


def test_flow_detects_once_and_solves(prefect_harness, small_store):

    lines = process_flow(small_store, ["stationary", "graph"])
    assert [line.split(":")[0] for line in lines] == ["stationary", "graph"]
    store = CampaignStore.open(small_store)
    assert set(store.methods()) >= {"stationary", "graph"}
    assert len(process.pending_detection(store)) == 0
    det = store.read_detections()
    assert len(det) == 8 and list(det.targets) == ["moving", "stationary"]
    ds = store.read_results("graph")
    assert ds.sizes["capture"] == 4 and np.all(ds["quality"].values <= 1)
    # y moves on a fixed camera: 0, 0, 1.588, 3.175 mm down
    np.testing.assert_allclose(ds["dy_mm"].values, [0, 0, 1.588, 3.175], atol=0.3)
    runs = store.events(section="process")
    assert runs and runs[-1]["kind"] == "completed"

    # a second run detects nothing new and reproduces the results
    before = ds["dy_mm"].values.copy()
    process_flow(small_store, ["graph"])
    store = CampaignStore.open(small_store)
    assert len(store.read_detections()) == 8
    np.testing.assert_allclose(store.read_results("graph")["dy_mm"].values, before, atol=1e-9)


def test_flow_force_redoes_detection(prefect_harness, small_store):

    process_flow(small_store, ["target"], force=True)
    store = CampaignStore.open(small_store)
    assert len(store.read_detections()) == 8
    assert "target" in store.methods()


def test_failed_run_is_recorded(prefect_harness, small_store):

    with pytest.raises(UserError, match="reference capture 99"):
        process_flow(small_store, ["graph"], reference=99)
    runs = CampaignStore.open(small_store).events(section="process")
    assert runs[-1]["kind"] == "failed" and "reference capture 99" in runs[-1]["message"]


def test_tilt_sigma_is_checked_against_the_readings_scatter(small_store, tmp_path):
    """The simulator writes the CX-1's burst-mean sigma: no note; a campaign claiming 0.05 deg
    (10-100x the readings' scatter) gets a note that reaches the graph's results."""
    import yaml


    store = CampaignStore.open(small_store, mode="a")
    campaign, text = process.load_campaign_for(store)
    process.detect_frames(store, campaign, process.pending_detection(store))
    assert not process.assemble(store, campaign).notes
    raw = yaml.safe_load(text)
    raw["tilt"]["sigma_deg"] = 0.05
    loose = parse_campaign(yaml.safe_dump(raw), "loose.yaml", validate_plugins=False)
    assembled = process.assemble(store, loose)
    assert len(assembled.notes) == 1 and "tilt.sigma_deg 0.05 deg is" in assembled.notes[0]
    result = process.solve_method("graph", assembled, loose)
    assert result.notes[0] == assembled.notes[0]
    assert assembled.notes[0] not in process.solve_method("tilt", assembled, loose).notes


def test_burst_scatter_of_white_tilt_noise():

    rng = np.random.default_rng(0)
    t = np.arange(0, 100_000_000, 50_000)                   # 20 Hz for 100 s
    tilt = 0.3 + rng.normal(0.0, 0.002, (len(t), 2))
    t0 = np.arange(0, 90_000_000, 10_000_000)
    s = burst_scatter_sigma_deg(t, tilt, t0, t0 + 1_000_000)   # 1 s windows: ~21 samples
    assert s == pytest.approx(0.002 / np.sqrt(21), rel=0.2)
    assert tilt_sigma_note(0.005, s) is not None and tilt_sigma_note(0.001, s) is None
    assert "over-trusts" in tilt_sigma_note(0.0002, s) and tilt_sigma_note(0.0003, s) is None
    assert np.isnan(burst_scatter_sigma_deg(t[:2], tilt[:2], t0, t0 + 1))


def test_camera_drift_key_reaches_the_graph(small_store):
    """processing.camera_drift_sigma_mm adds the between-factor: on a fixed camera the camera
    motion and dz change (and stay near truth); a non-positive value is a file:line error."""
    import yaml


    store = CampaignStore.open(small_store, mode="a")
    campaign, text = process.load_campaign_for(store)
    process.detect_frames(store, campaign, process.pending_detection(store))
    raw = yaml.safe_load(text)
    raw["processing"] = {"camera_drift_sigma_mm": 0.2}
    drift = parse_campaign(yaml.safe_dump(raw), "drift.yaml", validate_plugins=False)
    assembled = process.assemble(store, drift)
    plain = process.solve_method("graph", assembled, campaign)
    tied = process.solve_method("graph", assembled, drift)
    assert np.abs(tied.camera_t_mm - plain.camera_t_mm).max() > 1e-3
    assert np.nanmax(np.abs(tied.camera_t_mm)) < np.nanmax(np.abs(plain.camera_t_mm))
    np.testing.assert_allclose(tied.displacement_mm["moving"][:, 1], [0, 0, 1.588, 3.175], atol=0.3)
    raw["processing"] = {"camera_drift_sigma_mm": 0}
    with pytest.raises(ConfigError, match="camera_drift_sigma_mm"):
        parse_campaign(yaml.safe_dump(raw), "drift.yaml", validate_plugins=False)


def test_slow_shimmer_ratio_sets_the_corner_sigma_floor(small_store):
    """processing.slow_shimmer_ratio is ρ in s·√(1/n + ρ²): 2-frame bursts, 0.5 → 0.3."""
    import yaml


    store = CampaignStore.open(small_store, mode="a")
    campaign, text = process.load_campaign_for(store)
    process.detect_frames(store, campaign, process.pending_detection(store))
    sig = {}
    for rho in (0.5, 0.3):
        raw = yaml.safe_load(text)
        raw.setdefault("processing", {})["slow_shimmer_ratio"] = rho
        c = parse_campaign(yaml.safe_dump(raw), "rho.yaml", validate_plugins=False)
        data = process.assemble(store, c).data
        floor = corner_floor_px(data.corners_px["moving"])     # the detector's, added in quadrature
        sig[rho] = np.sqrt(data.corner_sigma_px["moving"] ** 2 - floor**2)
    np.testing.assert_allclose(sig[0.3] / sig[0.5], np.sqrt((0.5 + 0.09) / (0.5 + 0.25)), rtol=1e-9)


def test_assembly_is_a_pure_function_of_the_store_records(small_store):
    """assemble_captures takes the records the store returns and nothing else: the same
    captures as the store-reading shell; without the tilt series no tilt is synchronised."""
    store = CampaignStore.open(small_store, mode="a")
    campaign, _ = process.load_campaign_for(store)
    process.detect_frames(store, campaign, process.pending_detection(store))
    det, tilt, lvdt = store.read_detections(), store.read_series("tilt"), store.read_series("lvdt")
    pure = process.assemble_captures(det, campaign, tilt=tilt, lvdt=lvdt)
    shell = process.assemble(store, campaign)
    assert isinstance(pure, process.AssembledCaptures) and isinstance(pure.notes, tuple)
    np.testing.assert_array_equal(pure.capture, shell.capture)
    for name in det.targets:
        np.testing.assert_array_equal(pure.data.corners_px[name], shell.data.corners_px[name])
    assert list(pure.synced) == ["frames_used", "frames_rejected", "tilt_x_deg", "tilt_y_deg",
                                 "temperature_c", "lvdt_mm"]
    assert list(pure.synced) == list(shell.synced)
    bare = process.assemble_captures(det, campaign)
    assert list(bare.synced) == ["frames_used", "frames_rejected"]
    assert campaign.tilt is not None and bare.data.tilt_deg is None and pure.data.tilt_deg.shape == (4, 2)
    bursts = process.average_bursts(det, {n: campaign.targets[n].board() for n in det.targets},
                                    campaign.camera.burst.fps)
    assert np.all(bursts.window_us[:, 0] < bursts.time_us) and np.all(bursts.time_us < bursts.window_us[:, 1])
    with pytest.raises(UserError, match="reference capture 7"):
        process.assemble_captures(det, campaign, reference=7)


def test_one_flow_run_opens_the_store_once_and_parses_the_campaign_once(prefect_harness, small_store,
                                                                        monkeypatch):
    from collections import Counter

    counts = Counter()
    real_open = CampaignStore.open.__func__

    def counting_open(cls, *args, **kwargs):
        counts["open"] += 1
        return real_open(cls, *args, **kwargs)

    real_parse = parse_campaign

    def counting_parse(*args, **kwargs):
        counts["parse"] += 1
        return real_parse(*args, **kwargs)

    monkeypatch.setattr(CampaignStore, "open", classmethod(counting_open))
    monkeypatch.setattr("pipeline.processing._steps.parse_campaign", counting_parse)
    process_flow(small_store, ["stationary", "target"], force=True)
    assert counts == {"open": 1, "parse": 1}
