"""The paper's colour camera through the product path: a Bayer archive (mosaics, calibration
photographs included) simulated, imported, calibrated and processed, against the same
campaign shot by a mono camera."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import xarray as xr

from stores import CampaignStore
from tests.conftest import run_cli

pytestmark = pytest.mark.slow


def _run(work, color):
    archive, store = work / f"archive-{color}", work / f"{color}.zarr"
    # --oracle: mono against colour on one lens (calibration from mosaics is the demo test's);
    # --errors none: the 1.5x + 0.05 mm margin compares the two cameras on five captures; the
    # site errors, common to both, would add a scatter that margin was not set for
    out = run_cli("simulate", "table4-x", "--captures", "5", "--frames", "3", "--seed", "4",
                  "--color", color, "--oracle", "--errors", "none", "--out", str(archive))
    assert out.returncode == 0, out.stderr
    out = run_cli("import", str(archive), "--store", str(store))
    assert out.returncode == 0, out.stderr
    out = run_cli("process", "--store", str(store), "--method", "tilt")
    assert out.returncode == 0, out.stderr
    with open(archive / "truth.csv") as fh:
        truth = {int(r["capture"]): [float(r[k]) for k in ("dx_mm", "dy_mm", "dz_mm")]
                 for r in csv.DictReader(fh)}
    ds = xr.open_zarr(store, group="results/tilt", consolidated=False)
    est = np.stack([ds[f"d{a}_mm"].values for a in "xyz"], axis=1)
    tru = np.array([truth[int(c)] for c in ds["capture"].values])
    return archive, store, np.sqrt(np.mean((est - tru) ** 2, axis=0))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    work = tmp_path_factory.mktemp("colour")
    return {color: _run(work, color) for color in ("mono", "bayer_rg")}


def test_colour_archive_is_stored_as_its_mosaic(runs):
    archive, store, _ = runs["bayer_rg"]
    assert "color: bayer_rg" in (archive / "campaign.yaml").read_text()
    assert CampaignStore.open(store).color_filter("camera") == "RGGB"
    assert CampaignStore.open(runs["mono"][1]).color_filter("camera") is None
    frame = CampaignStore.open(store).read_frame("camera", 0).astype(float)
    # under an RGGB filter the R sites (even row, even column) read less light than the G
    # sites beside them (the sensor's channel response): the stored frame is the raw mosaic,
    # not a grey image, and its pattern starts with R at the top left
    r, g = frame[0::2, 0::2].mean(), 0.5 * (frame[0::2, 1::2].mean() + frame[1::2, 0::2].mean())
    assert r < 0.9 * g, (r, g)

def test_colour_camera_measures_like_the_mono_one(runs):
    """Every capture solved, and the colour camera within 1.5x the mono camera's RMSE (plus
    0.05 mm for a five-capture campaign's scatter) on every axis."""
    mono, colour = runs["mono"][2], runs["bayer_rg"][2]
    assert np.all(np.isfinite(colour)), colour
    assert np.all(colour <= 1.5 * mono + 0.05), (colour, mono)
