"""The Prefect processing flow in-process, on one session-scoped test harness."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.archive import import_archive
from pipeline.scenarios import make_scenario
from pipeline.simulate import write_archive
from stores.campaign import CampaignStore

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    work = tmp_path_factory.mktemp("flow")
    archive = write_archive(make_scenario("table2-y", captures=4, frames_per_capture=2, seed=5),
                            work / "archive")
    store = CampaignStore.create(str(work / "s.zarr"), campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    return str(work / "s.zarr")


def test_flow_detects_once_and_solves(prefect_harness, small_store):
    from pipeline import process
    from pipeline.flows import process_flow

    lines = process_flow(small_store, ["stationary", "graph"])
    assert [line.split(":")[0] for line in lines] == ["stationary", "graph"]
    store = CampaignStore.open(small_store)
    assert set(store.methods()) >= {"stationary", "graph"}
    assert len(process.pending_detection(store)) == 0
    det = store.read_detections()
    assert len(det["frame"]) == 8 and list(det["targets"]) == ["moving", "stationary"]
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
    assert len(store.read_detections()["frame"]) == 8
    np.testing.assert_allclose(store.read_results("graph")["dy_mm"].values, before, atol=1e-9)


def test_flow_force_redoes_detection(prefect_harness, small_store):
    from pipeline.flows import process_flow

    process_flow(small_store, ["target"], force=True)
    store = CampaignStore.open(small_store)
    assert len(store.read_detections()["frame"]) == 8
    assert "target" in store.methods()


def test_failed_run_is_recorded(prefect_harness, small_store):
    from pipeline.errors import UserError
    from pipeline.flows import process_flow

    with pytest.raises(UserError, match="reference capture 99"):
        process_flow(small_store, ["graph"], reference=99)
    runs = CampaignStore.open(small_store).events(section="process")
    assert runs[-1]["kind"] == "failed" and "reference capture 99" in runs[-1]["message"]
