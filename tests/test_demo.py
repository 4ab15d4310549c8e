"""`hivbdm demo --camera both`: the mono and the paper's colour camera, each acquired through
the emulated GigE camera, CX-1 and Modbus LVDT, processed and reported."""

from __future__ import annotations

import re

import numpy as np
import pytest

from stores import CampaignStore
from tests.conftest import run_cli

pytestmark = [pytest.mark.camera, pytest.mark.slow]

ROW = re.compile(r"^(stationary|target|tilt|graph)\s+(\d+)/(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)",
                 re.MULTILINE)


def _tables(stdout: str) -> dict[str, dict[str, np.ndarray]]:
    """The demo's last two tables (mono, then colour): method -> RMSE x, y, z (mm)."""
    blocks = stdout.split("table4-x: paper lab geometry")[-2:]
    out = {}
    for name, block in zip(("mono", "colour"), blocks):
        assert ("mono camera" if name == "mono" else "colour camera (BayerRG8") in block
        rows = {m: (int(n), int(t), np.array([float(x), float(y), float(z)]))
                for m, n, t, x, y, z in ROW.findall(block)}
        assert set(rows) == {"stationary", "target", "tilt", "graph"}, block
        assert all(n == t for n, t, _ in rows.values()), block      # every capture solved
        out[name] = {m: r[2] for m, r in rows.items()}
    return out


def test_demo_acquires_mono_and_colour_and_measures_both(tmp_path):
    out = run_cli("demo", "--camera", "both", "--quick", "--out", str(tmp_path), timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    tables = _tables(out.stdout)
    mono, colour = tables["mono"]["graph"], tables["colour"]["graph"]
    # the colour camera's mosaics measure like the mono camera's (in-plane: the depth of one
    # eight-capture campaign scatters by ~1 mm whatever the camera)
    assert np.all(colour[:2] <= 1.5 * mono[:2] + 0.05), (colour, mono)
    assert np.all(tables["colour"]["tilt"] < 5.0)
    assert CampaignStore.open(tmp_path / "colour" / "demo.zarr").color_filter("camera") == "RGGB"
    assert CampaignStore.open(tmp_path / "mono" / "demo.zarr").color_filter("camera") is None
    for name in ("mono", "colour"):
        assert (tmp_path / name / "report" / "index.html").is_file()
        assert (tmp_path / name / "results-graph.csv").is_file()
