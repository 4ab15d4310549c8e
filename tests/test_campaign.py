"""`hivbdm campaign serve --captures N` then `status`, on the synthetic plugins."""

from __future__ import annotations

import pytest

from pipeline.campaign import bytes_per_day
from tests.conftest import run_cli

pytestmark = pytest.mark.slow

CONFIG = """\
name: rehearsal
store: {store}
camera:
  plugin: synthetic
  scenario: table4-y
  width: 2592
  height: 2048
  intrinsics: {{fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}}
  burst: {{frames: 2, fps: 10}}
tilt: {{plugin: synthetic-tilt, scenario: table4-y, rate_hz: 20}}
lvdt: {{plugin: synthetic-lvdt, scenario: table4-y}}
targets:
  moving:     {{cols: 5, rows: 4, square_mm: 31.75, roi: [660, 846, 1096, 1234]}}
  stationary: {{cols: 5, rows: 4, square_mm: 31.75, roi: [1549, 782, 1928, 1170]}}
schedule: {{every: 1s, duration: 30d}}
processing: {{methods: [target]}}
"""


def test_bytes_per_day():
    assert bytes_per_day(10_000, 10, 600) == pytest.approx(1000 * 144)
    assert bytes_per_day(0, 0, 600) is None


def test_serve_bounded_then_status(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.format(store=tmp_path / "s.zarr"))
    out = run_cli("campaign", "serve", str(cfg), "--captures", "3")
    assert out.returncode == 0, out.stderr
    assert "target: 3/3 captures solved" in out.stdout
    out = run_cli("campaign", "status", str(cfg))
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "camera: 6 frames in 3 captures, 0 flagged" in text
    assert "tilt:" in text and "lvdt:" in text
    assert "processing: 1 runs, 0 failed" in text
    assert "last target: capture 2" in text
    assert "days left" in text and "campaign plans" in text


def test_status_without_store_is_a_user_error(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.format(store=tmp_path / "none.zarr"))
    out = run_cli("campaign", "status", str(cfg))
    assert out.returncode == 2 and "no store yet" in out.stderr
