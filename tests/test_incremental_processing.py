"""Incremental processing through the Prefect flow on a 240-capture corner-level campaign.

The store holds detections and CX-1 readings written straight into a real CampaignStore
(benchmarks/incremental.py builds them from the paper's lab geometry): 120 captures solved in
a batch, then three runs appending 40 captures each, then a batch re-solve of all 240.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.incremental import campaign_yaml, make_campaign, new_store, write_captures
from pipeline.estimation import Method, register_method, unregister_method
from pipeline.processing import BATCH, INCREMENTAL, UP_TO_DATE, increment_window, plan_kind
from pipeline.processing.flows import process_flow
from stores import CampaignStore

pytest.importorskip("gtsam")
pytestmark = pytest.mark.slow

FIRST, STEP, RUNS = 120, 40, 3
METHODS = ["graph", "target", "tilt"]
AXES = "xyz"


def _disp(ds) -> np.ndarray:
    return np.stack([ds[f"d{a}_mm"].values for a in AXES], axis=1)


def _sigma(ds) -> np.ndarray:
    return np.stack([ds[f"s{a}_mm"].values for a in AXES], axis=1)


@pytest.fixture(scope="module")
def campaign_runs(prefect_harness, tmp_path_factory):
    """Results of each method after the first batch, after each incremental run, and after a
    batch re-solve of everything; the flow's summary lines."""
    path = tmp_path_factory.mktemp("incremental") / "s.zarr"
    camp = make_campaign(FIRST + STEP * RUNS, seed=11)
    store = new_store(path, camp, np.arange(FIRST))
    lines = [process_flow(str(path), METHODS)]
    after = [{m: CampaignStore.open(str(path)).read_results(m) for m in METHODS}]
    for k in range(RUNS):
        write_captures(store, camp, np.arange(FIRST + STEP * k, FIRST + STEP * (k + 1)))
        lines.append(process_flow(str(path), METHODS))
        after.append({m: CampaignStore.open(str(path)).read_results(m) for m in METHODS})
    lines.append(process_flow(str(path), METHODS))           # nothing new
    up_to_date = {m: CampaignStore.open(str(path)).read_results(m) for m in METHODS}
    lines.append(process_flow(str(path), METHODS, mode="batch"))
    batch = {m: CampaignStore.open(str(path)).read_results(m) for m in METHODS}
    return path, camp, after, up_to_date, batch, lines


def test_runs_append_only_the_new_captures(campaign_runs):
    _, _, after, up_to_date, batch, lines = campaign_runs
    assert after[0]["graph"].attrs["kind"] == BATCH
    for k in range(1, RUNS + 1):
        ds = after[k]["graph"]
        first_new = FIRST + STEP * (k - 1)
        assert ds.attrs["kind"] == INCREMENTAL
        assert ds.sizes["capture"] == FIRST + STEP * k
        assert (ds.attrs["appended_first_capture"], ds.attrs["appended_last_capture"]) == \
            (first_new, first_new + STEP - 1)
        assert (ds.attrs["first_capture"], ds.attrs["last_capture"]) == (0, first_new + STEP - 1)
        # the window: the reference, 8 overlapping solved captures (the default), the new ones
        assert ds.attrs["solved_captures"] == 1 + 8 + STEP
        np.testing.assert_array_equal(ds["capture"].values, np.arange(FIRST + STEP * k))
        assert all(f"({INCREMENTAL}:" in line for line in lines[k])
    assert all("up to date" in line for line in lines[RUNS + 1])
    for m in METHODS:
        assert up_to_date[m].attrs["created"] == after[RUNS][m].attrs["created"]   # not rewritten
        assert batch[m].attrs["kind"] == BATCH and batch[m].attrs["solved_captures"] == 240


def test_earlier_rows_never_change(campaign_runs):
    _, _, after, _, _, _ = campaign_runs
    for m in METHODS:
        for k in range(1, RUNS + 1):
            old, new = after[k - 1][m], after[k][m]
            n = old.sizes["capture"]
            for name in old.data_vars:
                np.testing.assert_array_equal(new[name].values[:n], old[name].values,
                                              err_msg=f"{m} {name} run {k}")
            np.testing.assert_array_equal(new["time"].values[:n], old["time"].values)


def test_graph_appended_rows_equal_a_batch_re_solve_within_sigma(campaign_runs):
    """Both solves see the same corners and tilt of every appended capture; they differ only in
    the shared variables (the intrinsics held at the 120-capture batch's estimate instead of
    re-refined from 240, the stationary board and reference poses from a 49-capture window),
    whose uncertainty is a small part of a capture's own σ: a difference of 0.1σ would
    already be a shared-variable shift of that size, which a correct append does not make
    (measured: 95th percentile ≈ 0.03σ, largest ≈ 0.04σ). The bound: |Δ| ≤ 0.1σ per axis for
    95% of the appended captures and ≤ 0.25σ for every one; the appended sigmas within 10%."""
    _, camp, after, _, batch, _ = campaign_runs
    inc, ref = after[RUNS]["graph"], batch["graph"]
    rows = slice(FIRST, None)
    diff = np.abs(_disp(inc)[rows] - _disp(ref)[rows]) / _sigma(ref)[rows]
    assert np.isfinite(diff).all()
    assert (np.quantile(diff, 0.95, axis=0) <= 0.1).all(), np.quantile(diff, 0.95, axis=0)
    assert (diff.max(axis=0) <= 0.25).all(), diff.max(axis=0)
    np.testing.assert_allclose(_sigma(inc)[rows], _sigma(ref)[rows], rtol=0.10)
    # and both are right: the appended rows' errors are within their sigmas' scale
    err = (_disp(inc)[rows] - camp.displacement_mm[rows]) / _sigma(inc)[rows]
    assert (np.sqrt(np.mean(err**2, axis=0)) < 2.0).all()
    assert inc.attrs["solved_intrinsics"] == after[0]["graph"].attrs["solved_intrinsics"]
    assert ref.attrs["solved_intrinsics"] != inc.attrs["solved_intrinsics"]


def test_per_capture_methods_append_exactly(campaign_runs):
    """The closed forms solve each capture against the reference alone: an appended row is
    the batch's row (the tilt gate looks at 2 neighbours each side: the overlap holds them)."""
    _, _, after, _, batch, _ = campaign_runs
    for m in ("target", "tilt"):
        np.testing.assert_allclose(_disp(after[RUNS][m]), _disp(batch[m]), atol=1e-9, rtol=0,
                                   err_msg=m)


def test_a_config_change_or_incremental_off_falls_back_to_batch(campaign_runs, tmp_path):
    path, *_ = campaign_runs
    changed = tmp_path / "changed.yaml"
    changed.write_text(campaign_yaml(overlap_captures=4))
    lines = process_flow(str(path), ["target"], config_path=str(changed))
    ds = CampaignStore.open(str(path)).read_results("target")
    assert ds.attrs["kind"] == BATCH and "configuration changed" in lines[0]
    off = tmp_path / "off.yaml"
    off.write_text(campaign_yaml(incremental=False))
    lines = process_flow(str(path), ["target"], config_path=str(off))
    assert "processing.incremental is off" in lines[0]
    assert CampaignStore.open(str(path)).read_results("target").attrs["kind"] == BATCH


def test_a_whole_campaign_method_is_re_solved_not_appended(prefect_harness, tmp_path):
    """A registered method that says its rows need the whole campaign never appends."""
    camp = make_campaign(30, seed=2)
    path = tmp_path / "w.zarr"
    store = new_store(path, camp, np.arange(20))
    register_method(Method("target-whole", "target, declared campaign-wide",
                           "pipeline.estimation._closed_forms:solve_target", needs_tilt=False,
                           incremental=False))
    try:
        process_flow(str(path), ["target-whole", "target"])
        assert all("up to date" in line for line in process_flow(str(path), ["target-whole"]))
        write_captures(store, camp, np.arange(20, 30))
        lines = process_flow(str(path), ["target-whole", "target"])
        whole = CampaignStore.open(str(path)).read_results("target-whole")
    finally:
        unregister_method("target-whole")
    assert "(batch: new captures; method 'target-whole' solves the whole campaign at once)" in lines[0]
    assert whole.attrs["kind"] == BATCH and whole.sizes["capture"] == 30
    assert "(incremental:" in lines[1]


def test_plan_kind_decides_on_hash_reference_and_order():
    attrs = {"config_hash": "h", "reference_capture": 0, "solved_intrinsics": [1.0] * 9}
    solved, detected = np.arange(10), np.arange(14)

    def plan(**kw) -> str:
        return plan_kind(kw.pop("attrs", attrs), kw.pop("solved", solved),
                         kw.pop("detected", detected),
                         **{"config_hash": "h", "reference": 0, **kw})[0]

    assert plan() == INCREMENTAL
    assert plan(config_hash="other") == BATCH
    assert plan(reference=3) == BATCH
    assert plan(mode="batch") == BATCH
    assert plan(enabled=False) == BATCH
    assert plan(attrs=None, solved=None) == BATCH
    assert plan(detected=solved) == UP_TO_DATE
    assert plan(solved=np.r_[0:5, 6:10]) == BATCH          # capture 5 arrived after 6-9
    assert plan(needs=("missing",)) == BATCH
    with pytest.raises(ValueError, match="mode"):
        plan(mode="fast")
    window, new = increment_window(solved, detected, reference=0, overlap=3)
    np.testing.assert_array_equal(window, [0, 7, 8, 9, 10, 11, 12, 13])
    np.testing.assert_array_equal(new, [10, 11, 12, 13])
    window, _ = increment_window(solved, detected, reference=5, overlap=0)
    np.testing.assert_array_equal(window, [5, 10, 11, 12, 13])


def test_benchmark_quick_prints_its_table():
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "benchmarks/incremental.py", "--quick", "--repeats", "1"],
                         check=False, cwd=root, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONPATH": str(root)})
    assert out.returncode == 0, out.stderr
    rows = [line.replace("|", " ").split() for line in out.stdout.splitlines()
            if line.strip()[:1].isdigit()]
    assert [int(r[0]) for r in rows] == [50, 200]
    assert all(float(r[1]) > 0 and float(r[2]) > 0 for r in rows)

