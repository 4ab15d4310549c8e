"""The method registry: one table that the command line, the configuration and the flow read.

A method registered here, in-process, shows up in ``hivbdm process --help`` and runs end to end
through ``hivbdm process``; unknown names and missing optional libraries are one-line user errors;
registering ``graph`` does not import gtsam.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline import cli
from pipeline.acquisition import import_archive
from pipeline.config import ConfigError, parse_campaign
from pipeline.core import CaptureData, MethodResult, UserError
from pipeline.estimation import (
    Method,
    SolveOptions,
    empty_result,
    get_method,
    method_names,
    register_method,
    solve,
    unregister_method,
)
from pipeline.estimation.graph import capture_data, table4_truth
from pipeline.simulation import make_scenario, write_archive
from stores import CampaignStore
from tests.conftest import ROOT

BUILTINS = ("stationary", "target", "tilt", "graph")
ZERO = Method("zero", "no displacement at all (a test method)", "tests.test_registry:solve_zero",
              needs_tilt=False)


def solve_zero(data: CaptureData, options: SolveOptions) -> MethodResult:
    """Zero displacement of every moving target at every capture, sigmas unknown."""
    res = empty_result("zero", data)
    for m in data.moving:
        res.displacement_mm[m][:] = 0.0
    res.notes.append("zero: a test method")
    return res


@pytest.fixture
def zero_method():
    """``zero`` registered for one test, removed after it."""
    register_method(ZERO)
    yield ZERO
    unregister_method(ZERO.name)


@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    work = tmp_path_factory.mktemp("registry")
    # oracle: a test of the method registry, not of calibration (blind views cost ≈ 10 s)
    archive = write_archive(make_scenario("table2-y", captures=3, frames_per_capture=1, seed=5),
                            work / "archive", oracle=True)
    store = CampaignStore.create(str(work / "s.zarr"),
                                 campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    return str(work / "s.zarr")


def test_builtins_in_registration_order():
    assert method_names() == BUILTINS
    assert [get_method(n).needs_tilt for n in BUILTINS] == [False, False, True, False]
    assert get_method("graph").needs == ("gtsam",) and get_method("graph").extra == "graph"


def test_unknown_method_is_a_user_error_naming_the_known_ones():
    with pytest.raises(UserError, match="unknown method 'nope'; known: stationary, target, tilt, graph"):
        get_method("nope")


def test_a_name_registers_once(zero_method):
    with pytest.raises(ValueError, match="'zero' is already registered"):
        register_method(zero_method)
    with pytest.raises(ValueError, match="module:function"):
        Method("bad", "no colon", "tests.test_registry.solve_zero", needs_tilt=False)


def test_registration_is_undone(zero_method):
    assert method_names() == (*BUILTINS, "zero")
    unregister_method("zero")
    assert method_names() == BUILTINS
    register_method(zero_method)          # the fixture removes it again


def test_registered_method_solves():
    data = capture_data(table4_truth(0), corner_sigma_px=0.0, tilt_sigma_deg=0.0)
    register_method(ZERO)
    try:
        res = solve("zero", data)
    finally:
        unregister_method("zero")
    assert res.method == "zero"
    assert res.displacement_mm["moving"].shape == (data.n_captures, 3)
    assert not res.displacement_mm["moving"].any()


def test_graph_is_registered_without_importing_gtsam():
    code = ("import sys, pipeline.estimation as e; e.method_names(); e.get_method('graph'); "
            "print(sorted(m for m in ('gtsam', 'gtsam_unstable', 'pipeline.estimation.graph') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_missing_library_is_a_one_line_user_error(monkeypatch):
    data = capture_data(table4_truth(0), corner_sigma_px=0.0, tilt_sigma_deg=0.0)
    monkeypatch.setitem(sys.modules, "gtsam", None)       # as if not installed
    with pytest.raises(UserError) as caught:
        solve("graph", data)
    assert str(caught.value) == "method 'graph' needs gtsam: install hivbdm[graph]"


def test_campaign_methods_validated_against_the_registry(zero_method):
    text = (ROOT / "configs" / "field-swing-bridge.yaml").read_text()
    assert "processing: {methods: [graph, tilt, target]}" in text
    ok = parse_campaign(text.replace("[graph, tilt, target]", "[zero, graph]"),
                        validate_plugins=False)
    assert ok.processing.methods == ["zero", "graph"]
    with pytest.raises(ConfigError, match="processing.methods: unknown method 'nope'; known: "
                                          "stationary, target, tilt, graph, zero"):
        parse_campaign(text.replace("[graph, tilt, target]", "[graph, nope]"), validate_plugins=False)


def test_registered_method_is_a_cli_choice(zero_method, capsys):
    with pytest.raises(SystemExit) as done:
        cli.main(["process", "--help"])
    assert done.value.code == 0
    help_text = capsys.readouterr().out
    assert "{stationary,target,tilt,graph,zero,all}" in help_text
    assert "zero        no displacement at all (a test method)" in help_text


def test_unregistered_method_is_refused_by_the_cli(tmp_path, capsys):
    with pytest.raises(SystemExit) as done:
        cli.main(["process", "--store", str(tmp_path / "s.zarr"), "--method", "zero"])
    assert done.value.code == 2
    assert "invalid choice: 'zero'" in capsys.readouterr().err


@pytest.mark.slow
def test_registered_method_runs_end_to_end(prefect_harness, zero_method, small_store, monkeypatch,
                                           capsys):
    monkeypatch.setenv("PREFECT_LOGGING_LEVEL", "WARNING")   # cli.main sets it when unset
    assert cli.main(["process", "--store", small_store, "--method", "zero"]) == 0
    assert capsys.readouterr().out.startswith("zero:")
    store = CampaignStore.open(small_store, mode="r")
    assert "zero" in store.methods()
    assert Path(small_store, "results", "zero").is_dir()
    ds = store.read_results("zero")
    assert ds.attrs["method"] == "zero" and ds.sizes["capture"] == 3
    np.testing.assert_array_equal(np.stack([ds[f"d{a}_mm"].values for a in "xyz"]), 0.0)


def test_process_without_gtsam_is_one_line_before_any_flow(small_store):
    """`hivbdm process --method graph` without gtsam: exit 2 and the install hint, checked
    before Prefect starts (no task traceback)."""
    code = ("import sys; sys.modules['gtsam'] = None\n"
            "from pipeline.cli import main\n"
            f"sys.exit(main(['process', '--store', {small_store!r}, '--method', 'graph']))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=False, timeout=120)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == "error: method 'graph' needs gtsam: install hivbdm[graph]"
