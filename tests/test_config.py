"""Campaign YAML validation: good files pass, each bad one names file, line and field."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from pipeline.config import ConfigError, load_campaign, parse_campaign, parse_duration_s
from tests.conftest import ROOT, run_cli

MINIMAL = """\
name: t
camera:
  width: 2592
  height: 2048
  intrinsics: {fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}
targets:
  moving:     {cols: 5, rows: 4, square_mm: 31.75, roi: [700, 850, 1060, 1230]}
  stationary: {cols: 5, rows: 4, square_mm: 31.75, roi: [1540, 850, 1900, 1230]}
"""


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_validate(path):
    campaign = load_campaign(path)
    assert campaign.roles() == {"moving": "moving", "stationary": "stationary"}
    assert campaign.camera.width == 2592 and campaign.camera.height == 2048


def test_lab_config_is_the_papers_setup():
    c = load_campaign(ROOT / "configs" / "lab-9.75m.yaml")
    square_px = c.targets["moving"].square_mm * c.camera.intrinsics.fx / 9750.0
    assert square_px == pytest.approx(33.932, abs=0.05)     # paper section 4.1
    assert (c.targets["moving"].cols, c.targets["moving"].rows) == (5, 4)
    assert c.camera.burst.frames == 10 and c.camera.burst.fps == 10
    np.testing.assert_allclose(c.tilt.R_cs, [[1, 0, 0], [0, 0, -1], [0, 1, 0]])


def test_defaults_and_plugin_sections():
    c = parse_campaign(MINIMAL, "m.yaml")
    assert c.reference_capture == 0 and c.tilt is None and c.lvdt is None
    assert c.schedule.every_s == 600.0
    assert c.camera.plugin == "replay"
    assert c.camera.intrinsics.to_intrinsics().dist == (0.0,) * 5


def _error(text: str) -> str:
    with pytest.raises(ConfigError) as info:
        parse_campaign(textwrap.dedent(text), "bad.yaml")
    return str(info.value)


def test_wrong_type_names_file_line_and_field():
    msg = _error(MINIMAL.replace("cols: 5, rows: 4, square_mm: 31.75, roi: [700",
                                 "cols: five, rows: 4, square_mm: 31.75, roi: [700"))
    assert msg.startswith("bad.yaml:7: targets.moving.cols:"), msg
    assert "integer" in msg


def test_unknown_key_is_an_error_with_its_line():
    msg = _error(MINIMAL + "colour: blue\n")
    assert msg.startswith("bad.yaml:9: colour: unknown key"), msg
    msg = _error(MINIMAL.replace("  height: 2048\n", "  height: 2048\n  hieght: 2\n"))
    assert "camera.hieght" in msg or "camera: " in msg


def test_missing_required_key():
    msg = _error(MINIMAL.replace("name: t\n", ""))
    assert "name: required key is missing" in msg


def test_same_pattern_needs_rois():
    msg = _error(MINIMAL.replace(", roi: [700, 850, 1060, 1230]", ""))
    assert "targets.moving.roi" in msg


def test_intrinsics_required_without_calibration(tmp_path):
    text = MINIMAL.replace("  intrinsics: {fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}\n", "")
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(ConfigError, match="camera.intrinsics"):
        load_campaign(tmp_path / "c.yaml")
    (tmp_path / "calibration").mkdir()
    assert load_campaign(tmp_path / "c.yaml").camera.intrinsics is None


def test_mounting_must_be_a_rotation():
    msg = _error(MINIMAL + "tilt:\n  plugin: replay\n  mounting: [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n")
    assert "tilt.mounting" in msg and "rotation" in msg


def test_unknown_plugin_lists_installed(fresh_plugins):
    msg = _error(MINIMAL.replace("  width: 2592", "  plugin: nosuchcam\n  width: 2592"))
    assert "camera.plugin" in msg and "unknown plugin 'nosuchcam'" in msg and "replay" in msg


def test_plugin_keys_validated_by_plugin_model(fresh_plugins):
    msg = _error(MINIMAL.replace("  width: 2592", "  archive_dir: x\n  width: 2592"))
    assert "camera.archive_dir" in msg and "plugin replay" in msg


def test_malformed_yaml():
    msg = _error("name: [unclosed\n")
    assert msg.startswith("bad.yaml:") and "not valid YAML" in msg


def test_durations():
    assert parse_duration_s("10min") == 600
    assert parse_duration_s("1.5h") == 5400
    assert parse_duration_s(30) == 30
    with pytest.raises(ValueError):
        parse_duration_s("soon")


def test_validate_command_exit_codes(tmp_path):
    # The shipped config with its camera at an address nobody answers (TEST-NET-1, RFC 5737):
    # another test's emulated camera may be on 127.0.0.1 with a smaller sensor, and validate
    # rightly refuses a section larger than the camera it reaches.
    shipped = (ROOT / "configs" / "lab-9.75m.yaml").read_text()
    assert "device: 127.0.0.1" in shipped
    good_file = tmp_path / "lab.yaml"
    good_file.write_text(shipped.replace("device: 127.0.0.1", "device: 192.0.2.1")
                         .replace("store: data/", f"store: {tmp_path}/"))
    good = run_cli("validate", str(good_file))
    assert good.returncode == 0, good.stderr
    assert "could not check what the gige camera delivers" in good.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text(MINIMAL.replace("square_mm: 31.75, roi: [700", "square_mm: -1, roi: [700"))
    out = run_cli("validate", str(bad))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{bad}:7: targets.moving.square_mm" in lines[0]
    assert "Traceback" not in out.stderr
    missing = run_cli("validate", str(tmp_path / "nope.yaml"))
    assert missing.returncode == 2 and "nope.yaml" in missing.stderr
