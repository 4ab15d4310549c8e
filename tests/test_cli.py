"""The command line's answers to bad input: one line, exit code 2, nothing written."""

from __future__ import annotations

import shutil

import pytest

from pipeline.simulation import make_scenario, write_archive
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    return write_archive(make_scenario("table2-x", captures=2, frames_per_capture=1, seed=2),
                         tmp_path_factory.mktemp("cli") / "archive")


def _one_line_error(out, *needles):
    assert out.returncode == 2, (out.returncode, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_import_of_a_non_archive(tmp_path):
    _one_line_error(run_cli("import", str(tmp_path), "--store", str(tmp_path / "s.zarr")), "frames.csv")
    assert not (tmp_path / "s.zarr").exists()


def test_import_of_a_malformed_csv_writes_nothing(archive, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(archive, bad)
    lines = (bad / "tilt.csv").read_text().splitlines()
    lines[3] = "yesterday,0.1,0.2,20"
    (bad / "tilt.csv").write_text("\n".join(lines) + "\n")
    store = tmp_path / "s.zarr"
    _one_line_error(run_cli("import", str(bad), "--store", str(store)), "tilt.csv:4")
    assert not store.exists()


def test_import_with_a_bad_campaign_names_the_field(archive, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(archive, bad)
    text = (bad / "campaign.yaml").read_text().replace("square_mm: 31.75", "square_mm: big", 1)
    (bad / "campaign.yaml").write_text(text)
    _one_line_error(run_cli("import", str(bad), "--store", str(tmp_path / "s.zarr")),
                    "campaign.yaml", "square_mm")
    assert not (tmp_path / "s.zarr").exists()


def test_unknown_scenario(tmp_path):
    _one_line_error(run_cli("simulate", "table9-q", "--out", str(tmp_path / "a")), "table9-q", "table4-x")


def test_export_without_results(archive, tmp_path):
    store = tmp_path / "s.zarr"
    assert run_cli("import", str(archive), "--store", str(store)).returncode == 0
    _one_line_error(run_cli("export", "--store", str(store), "--method", "graph", "--csv",
                            str(tmp_path / "x.csv")), "no results for method 'graph'")
    assert not (tmp_path / "x.csv").exists()


def test_tilt_method_refused_without_tilt(archive, tmp_path):
    no_tilt = tmp_path / "nt"
    shutil.copytree(archive, no_tilt)
    text = (no_tilt / "campaign.yaml").read_text()
    start = text.index("tilt:")
    end = text.index("lvdt:")
    (no_tilt / "campaign.yaml").write_text(text[:start] + text[end:])
    (no_tilt / "tilt.csv").unlink()
    store = tmp_path / "s.zarr"
    out = run_cli("import", str(no_tilt), "--store", str(store))
    assert out.returncode == 0, out.stderr
    _one_line_error(run_cli("process", "--store", str(store), "--method", "tilt"), "needs a tilt sensor")


def test_process_without_a_store(tmp_path):
    _one_line_error(run_cli("process", "--store", str(tmp_path / "absent.zarr")), "no campaign store there")


def test_process_with_a_missing_config_override(archive, tmp_path):
    store = tmp_path / "s.zarr"
    assert run_cli("import", str(archive), "--store", str(store)).returncode == 0
    _one_line_error(run_cli("process", "--store", str(store), "--config", str(tmp_path / "none.yaml")),
                    "none.yaml", "cannot read")
