"""The command line's answers to bad input: one line, exit code 2, nothing written."""

from __future__ import annotations

import shutil

import pytest

from pipeline.simulation import make_scenario, write_archive
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    # oracle: these tests are about the CLI, not calibration (a blind archive adds ≈ 10 s of views)
    return write_archive(make_scenario("table2-x", captures=2, frames_per_capture=1, seed=2),
                         tmp_path_factory.mktemp("cli") / "archive", oracle=True)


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


SYNTHETIC = """\
name: rehearsal
store: {store}
camera:
  plugin: synthetic
  scenario: table4-y
  width: {width}
  height: {height}
  intrinsics: {{fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}}
  burst: {{frames: 1, fps: 10}}
targets:
  moving:     {{cols: 5, rows: 4, square_mm: 31.75, roi: [660, 846, 1096, 1234]}}
  stationary: {{cols: 5, rows: 4, square_mm: 31.75, roi: [1549, 782, 1928, 1170]}}
schedule: {{every: 1s}}
"""


def test_a_camera_section_smaller_than_the_synthetic_renders_is_refused(tmp_path):
    """640x480 against the synthetic camera's 2592x2048: one line at validate and at acquire,
    before any capture (the store is not even created)."""
    cfg, store = tmp_path / "c.yaml", tmp_path / "s.zarr"
    cfg.write_text(SYNTHETIC.format(store=store, width=640, height=480))
    needles = (f"{cfg}:6: camera.width, camera.height", "640x480", "2592x2048",
               "set camera.width: 2592 and camera.height: 2048")
    _one_line_error(run_cli("validate", str(cfg)), *needles)
    _one_line_error(run_cli("acquire", str(cfg), "--captures", "1"), *needles)
    assert not store.exists()


def test_a_camera_section_matching_the_synthetic_renders_validates_and_acquires(tmp_path):
    cfg, store = tmp_path / "c.yaml", tmp_path / "s.zarr"
    cfg.write_text(SYNTHETIC.format(store=store, width=2592, height=2048))
    out = run_cli("validate", str(cfg))
    assert out.returncode == 0 and f"{cfg}: ok" in out.stdout and out.stderr == "", out.stderr
    out = run_cli("acquire", str(cfg), "--captures", "1", timeout=120)
    assert out.returncode == 0, out.stderr
    assert "1 frames stored (0 flagged" in out.stdout


def test_a_replayed_archive_of_another_size_is_refused_at_validate(archive, tmp_path):
    from pipeline.config import load_campaign

    text = (archive / "campaign.yaml").read_text()
    campaign = load_campaign(archive / "campaign.yaml")
    width, height = campaign.camera.width, campaign.camera.height
    cfg = tmp_path / "replay.yaml"
    cfg.write_text(text.replace("plugin: replay", f"plugin: replay\n  archive: {archive}", 1))
    assert run_cli("validate", str(cfg)).returncode == 0
    cfg.write_text(cfg.read_text().replace(f"width: {width}", f"width: {width // 2}", 1))
    _one_line_error(run_cli("validate", str(cfg)), "camera.width:",
                    f"{width // 2}x{height} but the replay camera delivers {width}x{height}",
                    str(archive / "frames"))
