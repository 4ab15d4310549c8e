"""The paper's colour camera through the archive path: a Bayer archive simulated, imported
(stored as its mosaic) and processed. The colour camera against the mono one on the same
campaign, calibrated from mosaics, is the demo's test (tests/test_demo.py)."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import xarray as xr

from stores import CampaignStore
from tests.conftest import run_cli

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def colour(tmp_path_factory):
    work = tmp_path_factory.mktemp("colour")
    archive, store = work / "archive", work / "colour.zarr"
    # --oracle: the given lens (calibrating from mosaics is the demo's); --errors none: the
    # bound below is a broken-demosaic bound, not an accuracy figure
    out = run_cli("simulate", "table4-x", "--captures", "3", "--frames", "1", "--seed", "4",
                  "--color", "bayer_rg", "--oracle", "--errors", "none", "--out", str(archive))
    assert out.returncode == 0, out.stderr
    out = run_cli("import", str(archive), "--store", str(store))
    assert out.returncode == 0, out.stderr
    out = run_cli("process", "--store", str(store), "--method", "tilt")
    assert out.returncode == 0, out.stderr
    return archive, store


def test_colour_archive_is_stored_as_its_mosaic(colour):
    archive, store = colour
    assert "color: bayer_rg" in (archive / "campaign.yaml").read_text()
    assert CampaignStore.open(store).color_filter("camera") == "RGGB"
    frame = CampaignStore.open(store).read_frame("camera", 0).astype(float)
    # under an RGGB filter the R sites (even row, even column) read less light than the G
    # sites beside them (the sensor's channel response): the stored frame is the raw mosaic,
    # not a grey image, and its pattern starts with R at the top left
    r, g = frame[0::2, 0::2].mean(), 0.5 * (frame[0::2, 1::2].mean() + frame[1::2, 0::2].mean())
    assert r < 0.9 * g, (r, g)


def test_colour_archive_is_measured(colour):
    """Every capture solved from the mosaics (a board lost is a NaN), in-plane within 1 mm of
    the truth (a bound for a broken chain; the accuracy of the colour camera against the mono
    one is the demo test's)."""
    archive, store = colour
    with open(archive / "truth.csv") as fh:
        truth = {int(r["capture"]): [float(r[k]) for k in ("dx_mm", "dy_mm", "dz_mm")]
                 for r in csv.DictReader(fh)}
    ds = xr.open_zarr(store, group="results/tilt", consolidated=False)
    est = np.stack([ds[f"d{a}_mm"].values for a in "xyz"], axis=1)
    tru = np.array([truth[int(c)] for c in ds["capture"].values])
    assert len(est) == 3 and np.all(np.isfinite(est)), est
    assert np.all(np.abs(est - tru)[:, :2] < 1.0), (est, tru)
