"""The field report: its pure helpers (gaps, alert state, thresholds, values as text) and the
PNGs and index.html written from a real processed store."""

from __future__ import annotations

import csv
import re

import numpy as np
import pytest

from pipeline import processing as process
from pipeline.acquisition import import_archive
from pipeline.processing import (
    alert_states,
    break_at_gaps,
    thresholds_from_yaml,
    write_report,
)
from pipeline.processing._report_data import (
    band_visible,
    fmt_value,
    gaps,
    residual_from_smooth,
    threshold_levels,
)
from pipeline.simulation import make_scenario, write_archive
from stores import CampaignStore
from tests.conftest import run_cli

MIN = 60_000_000  # µs

ALERTS_YAML = """
alerts:
  method: graph
  notify: []
  rules:
    - {name: dy settles, kind: threshold, axis: dy, abs_above_mm: 0.5, consecutive: 3}
    - {name: dz far, kind: threshold, axis: z, above_mm: 40.0, below_mm: -30}
    - {name: fast, kind: rate, axis: dy, above_mm_per_day: 1.0}
    - {name: broken, kind: threshold, axis: tilt, above_mm: 1.0}
"""


# --- pure helpers ----------------------------------------------------------------------------

def test_break_at_gaps_inserts_one_nan_in_the_middle_of_each_gap():
    t = np.array([0, 10, 20, 30, 100, 110, 120, 400], dtype=np.int64) * MIN
    v = np.arange(8.0)
    vv = np.stack([v, -v], axis=1)
    tb, vb, vvb = break_at_gaps(t, v, vv)
    assert len(tb) == len(vb) == len(vvb) == 10
    assert np.flatnonzero(np.isnan(vb)).tolist() == [4, 8]
    assert tb[4] == 65 * MIN and tb[8] == 260 * MIN           # the gaps' midpoints
    assert np.isnan(vvb[4]).all() and np.isnan(vvb[8]).all()
    np.testing.assert_array_equal(vb[np.isfinite(vb)], v)     # nothing else changed
    assert np.all(np.diff(tb) > 0)
    assert gaps(t) == [(30 * MIN, 100 * MIN), (120 * MIN, 400 * MIN)]


def test_break_at_gaps_leaves_even_or_short_series_alone():
    t = np.arange(6, dtype=np.int64) * MIN + np.array([0, 3, -2, 1, 0, 2]) * 1_000_000
    tb, vb = break_at_gaps(t, np.ones(6))
    assert len(tb) == 6 and np.isfinite(vb).all()
    tb, vb = break_at_gaps(np.array([0, 10 * MIN]), np.ones(2))      # two samples: no median
    assert len(tb) == 2
    # a factor of 2: a step of 2.5x the median is a gap
    t = np.array([0, 10, 20, 45, 55], dtype=np.int64) * MIN
    assert len(break_at_gaps(t, np.ones(5), factor=2.0)[0]) == 6
    assert len(break_at_gaps(t, np.ones(5))[0]) == 5


def _ev(t, kind, message, section="alert"):
    return {"time_us": t, "section": section, "kind": kind, "message": message}


def test_alert_state_from_events():
    events = [
        _ev(1, "raised", "dy settles: |dy| > 0.5 mm on 3 captures (0.61 mm)"),
        _ev(2, "raised", "no capture: none for 35 min"),
        _ev(3, "repeated", "dy settles: still |dy| > 0.5 mm (0.70 mm)"),
        _ev(4, "resolved", "no capture: captures again"),
        _ev(5, "raised", "run failed: run 12 crashed"),
        _ev(6, "resolved", "run failed: run 13 completed"),
        _ev(7, "raised", "run failed: run 14 failed"),
        _ev(8, "completed", "captures 0–9", section="process"),       # not an alert event
        _ev(9, "raised", "dy settles: raised again while active"),
    ]
    state = {s.rule: s for s in alert_states(events)}
    assert set(state) == {"dy settles", "no capture", "run failed"}
    assert state["dy settles"].active and state["dy settles"].since_us == 1
    assert state["dy settles"].last_us == 9
    assert not state["no capture"].active and state["no capture"].kind == "resolved"
    assert state["run failed"].active and state["run failed"].since_us == 7
    assert state["run failed"].message == "run 14 failed"
    ordered = alert_states(events)
    assert [s.active for s in ordered] == [True, True, False]          # active first
    assert alert_states([]) == []


def test_thresholds_from_the_alerts_section():
    ths = thresholds_from_yaml("name: x\n" + ALERTS_YAML)
    assert [(t.rule, t.axis, t.side, t.value_mm) for t in ths] == [
        ("dy settles", "dy", "abs", 0.5), ("dz far", "dz", "above", 40.0),
        ("dz far", "dz", "below", -30.0)]
    assert threshold_levels(ths[0]) == [0.5, -0.5]
    assert threshold_levels(ths[2]) == [-30.0]
    # a plain list of rules, a target, an axis spelled dz_mm; junk skipped, never an error
    text = ("alerts:\n  - {kind: threshold, axis: level_dy_mm, target: moving, below_mm: -2}\n"
            "  - not a rule\n  - {kind: threshold, axis: dx, above_mm: lots}\n")
    (t,) = thresholds_from_yaml(text)
    assert (t.rule, t.axis, t.target, t.value_mm) == ("threshold 1", "level_dy", "moving", -2.0)
    for text in (None, "", "name: x\n", "alerts: 3\n", "alerts: {rules: 5}\n", "a: [unclosed\n"):
        assert thresholds_from_yaml(text) == []


def test_values_as_text_never_say_nan():
    assert fmt_value(1.23456, 0.0123) == "+1.235 ± 0.012 mm"
    assert fmt_value(-0.5, float("nan")) == "-0.500 mm (no σ)"
    assert fmt_value(float("nan"), 0.1) == "—"
    assert fmt_value(21.04, digits=2, unit="°C", signed=False) == "21.04 °C"


def test_band_visibility_and_the_residual_from_smooth():
    t = np.arange(60.0)
    motion = 0.2 * t + 3.0 * np.sin(t / 15)          # mm: a drift that dwarfs a 0.05 mm sigma
    assert not band_visible([motion], [np.full(60, 0.05)])
    assert band_visible([motion], [np.full(60, 0.5)])
    assert band_visible([motion], [np.full(60, np.nan)])   # no σ: no band to lose
    noisy = motion + np.random.default_rng(0).normal(0, 0.05, 60)
    r = residual_from_smooth(noisy, t)
    assert 0.03 < np.std(r) < 0.07                         # the drift is gone, the scatter stays
    assert np.abs(residual_from_smooth(motion, t)).max() < 0.02
    gap = noisy.copy()
    gap[20:25] = np.nan                                    # NaN stays NaN, neighbours still fit
    r = residual_from_smooth(gap, t)
    assert np.isnan(r[20:25]).all() and np.isfinite(np.delete(r, range(20, 25))).all()


# --- on a processed store --------------------------------------------------------------------

@pytest.fixture(scope="module")
def processed_store(tmp_path_factory):
    """Long-term scenario (tilt, temperature, LVDT), 14 captures 10 min apart with 4 missing
    (a 50-minute outage), processed by the steps (no Prefect), with alert events and an
    ``alerts:`` section in the stored campaign."""
    work = tmp_path_factory.mktemp("report")
    # oracle: a test of the report, not of calibration (blind views cost ≈ 10 s)
    archive = write_archive(make_scenario("longterm-6d", captures=14, frames_per_capture=2, seed=3),
                            work / "archive", oracle=True)
    rows = list(csv.reader((archive / "frames.csv").read_text().splitlines()))
    with open(archive / "frames.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([rows[0]] + [r for r in rows[1:] if not 6 <= int(r[1]) < 10])
    path = str(work / "s.zarr")
    store = CampaignStore.create(path, campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    campaign, text = process.load_campaign_for(store)
    process.detect_frames(store, campaign, process.pending_detection(store))
    assembled = process.assemble(store, campaign)
    for method in ("stationary", "tilt", "graph"):
        process.store_result(store, method, process.solve_method(method, assembled, campaign),
                             assembled, text)
    store.set_campaign_yaml(text + ALERTS_YAML)
    store.log_event("alert", "raised", "dy settles: |dy| > 0.5 mm on 3 captures in a row")
    store.log_event("alert", "raised", "no capture: none for 35 min")
    store.log_event("alert", "resolved", "no capture: captures again")
    return path


REPORT_PNGS = ("displacement.png", "level.png", "camera.png", "lvdt.png", "quality.png")


def test_report_writes_the_plots_and_a_summary(processed_store, tmp_path):
    index = write_report(processed_store, str(tmp_path / "r"))
    for name in REPORT_PNGS:
        png = tmp_path / "r" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert png.stat().st_size > 20_000, name
    page = index.read_text()
    for name in REPORT_PNGS:
        assert f"src='{name}'" in page
    assert not re.search(r"\bnan\b", page, re.IGNORECASE)
    assert "no σ" in page                                  # stationary and tilt give no sigma
    assert re.search(r"[+-]\d\.\d{3} ± \d\.\d{3} mm", page)  # the graph's do
    # alert state: 'dy settles' active, 'no capture' resolved
    assert "1 active alert" in page
    active = re.search(r"<td class='l'>dy settles</td><td class='l'>(.*?)</td>", page).group(1)
    resolved = re.search(r"<td class='l'>no capture</td><td class='l'>(.*?)</td>", page).group(1)
    assert "ACTIVE" in active and resolved == "resolved"
    # thresholds from the alerts section; the outage as a gap (captures 5 → 10: 50 min)
    assert "|·| &gt; 0.5 mm" in page and "&lt; -30 mm" in page
    assert "1 gap " in page and "50 min" in page
    assert "UTC" in page and "longterm-6d" in page


def test_report_of_several_monitored_targets(processed_store, tmp_path):
    """A result with a target dimension: one row of latest values per target, each drawn."""
    import shutil

    import xarray as xr

    path = tmp_path / "t.zarr"
    shutil.copytree(processed_store, path)
    store = CampaignStore.open(str(path), mode="a")
    ds = store.read_results("graph")
    per_target = [v for v in ds.data_vars if re.fullmatch(r"(level_)?[ds][xyz]_mm", v)]
    two = ds.copy()
    for v in per_target:
        two[v] = xr.concat([ds[v], ds[v] + 1.0], dim="target").transpose("capture", "target")
        two[v].attrs = ds[v].attrs
    two = two.assign_coords(target=("target", np.array(["m1", "m2"], dtype=object),
                                    {"long_name": "monitored target"}))
    store.write_results("graph", two)
    page = write_report(str(path), str(tmp_path / "r")).read_text()
    assert "graph (m1)" in page and "graph (m2)" in page
    assert not re.search(r"\bnan\b", page, re.IGNORECASE)
    assert (tmp_path / "r" / "displacement.png").stat().st_size > 20_000


def test_report_of_a_named_version(processed_store, tmp_path):
    """With result versions (the versions part): --version reads that version, not the
    current one; an unknown version is the one-line error."""
    import inspect
    import shutil

    path = tmp_path / "v.zarr"
    shutil.copytree(processed_store, path)
    store = CampaignStore.open(str(path), mode="a")
    if "version" not in inspect.signature(store.read_results).parameters:
        pytest.skip("this store has no result versions yet")
    ds = store.read_results("graph")
    ds["dy_mm"] = ds["dy_mm"] + 7.0
    store.write_results("graph", ds, name="plus7", current=False)
    page = write_report(str(path), str(tmp_path / "r"), version="plus7").read_text()
    last = int(np.flatnonzero(ds["quality"].values <= 1)[-1])
    assert "result version <b>plus7</b>" in page
    assert f"{ds['dy_mm'].values[last]:+.3f} ± " in page     # the version's value, not current's
    assert "<td class='l'>stationary" not in page          # only methods with that version
    out = run_cli("report", "--store", str(path), "--out", str(tmp_path / "r2"), "--version", "nope")
    assert out.returncode == 2 and "nope" in out.stderr and "plus7" in out.stderr


def test_report_without_results_is_a_user_error(tmp_path):
    CampaignStore.create(str(tmp_path / "e.zarr"), campaign_yaml="name: e\n")
    out = run_cli("report", "--store", str(tmp_path / "e.zarr"), "--out", str(tmp_path / "r"))
    assert out.returncode == 2 and "no results yet" in out.stderr


@pytest.mark.slow
def test_process_flow_refreshes_the_report(prefect_harness, processed_store, tmp_path):
    from pipeline.processing.flows import process_flow

    store = CampaignStore.open(processed_store, mode="a")       # the campaign without alerts:
    store.set_campaign_yaml(store.campaign_yaml().split(ALERTS_YAML)[0])
    out = tmp_path / "served"
    lines = process_flow(processed_store, ["tilt"], report_dir=str(out))
    assert lines and lines[0].startswith("tilt:")
    page = (out / "index.html").read_text()
    assert "src='displacement.png'" in page and (out / "quality.png").is_file()
    assert CampaignStore.open(processed_store).events(section="process")[-1]["kind"] == "completed"
