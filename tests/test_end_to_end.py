"""simulate → import → process (Prefect flow) → export → compare with truth, as a user runs it."""

from __future__ import annotations

import csv
import os
import shutil

import numpy as np
import pytest
import xarray as xr

from tests.conftest import run_cli

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """A small table4-x campaign (8 captures × 3 frames) processed with every method as it
    arrives: captures 0–5 imported and processed (a batch), then the whole archive imported
    and processed again (an incremental run: captures 6–7 detected and appended)."""
    work = tmp_path_factory.mktemp("e2e")
    archive, store = work / "archive", work / "store.zarr"
    # --errors none: the bounds below were set on the world without site errors (their effect
    # is measured by benchmarks/sensitivity.py, not bounded here)
    out = run_cli("simulate", "table4-x", "--frames", "3", "--seed", "3", "--errors", "none",
                  "--out", str(archive))
    assert out.returncode == 0, out.stderr
    head = _head_archive(archive, work / "head", captures=6)
    out = run_cli("import", str(head), "--store", str(store))
    assert out.returncode == 0, out.stderr
    # Prefect's temporary server, as a user without PREFECT_API_URL has it (the other tests'
    # process runs share one standing server: tests/conftest.py)
    out = run_cli("process", "--store", str(store), "--method", "all", temporary_prefect=True)
    assert out.returncode == 0, out.stderr
    first = {m: xr.open_zarr(store, group=f"results/{m}", consolidated=False).load()
             for m in ("stationary", "target", "tilt", "graph")}
    first["detections"] = xr.open_zarr(store, group="detections", consolidated=False).load()
    out = run_cli("import", str(archive), "--store", str(store))
    assert out.returncode == 0, out.stderr
    out = run_cli("process", "--store", str(store), "--method", "all")
    assert out.returncode == 0, out.stderr
    return work, archive, store, out.stdout, first


def _head_archive(archive, head, captures: int):
    """A copy of ``archive`` whose frames.csv lists only its first ``captures`` captures (the
    files hard-linked: import refuses symlinks out of the folder): the part of the campaign
    acquired so far."""
    shutil.copytree(archive, head, copy_function=os.link, ignore=shutil.ignore_patterns("frames.csv"))
    with open(archive / "frames.csv") as fh:
        rows = list(csv.reader(fh))
    col = rows[0].index("capture")
    with open(head / "frames.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([rows[0], *(r for r in rows[1:] if int(r[col]) < captures)])
    return head


def _truth(archive):
    with open(archive / "truth.csv") as fh:
        return {int(r["capture"]): np.array([float(r[k]) for k in ("dx_mm", "dy_mm", "dz_mm")])
                for r in csv.DictReader(fh)}


def _rmse(ds, truth):
    est = np.stack([ds[f"d{a}_mm"].values for a in "xyz"], axis=1)
    tru = np.array([truth[int(c)] for c in ds["capture"].values])
    return np.sqrt(np.nanmean((est - tru) ** 2, axis=0))


def test_results_follow_the_contract(processed):
    _, _, store, *_ = processed
    ds = xr.open_zarr(store, group="results/target", consolidated=False)
    for name in ("dx_mm", "dy_mm", "dz_mm", "sx_mm", "sy_mm", "sz_mm", "camera_tx_mm", "camera_rx_deg",
                 "reproj_rms_px", "quality"):
        assert name in ds, name
        assert ds[name].attrs.get("units") and ds[name].attrs.get("long_name"), name
    assert ds["time"].dtype.kind == "M"
    assert ds.attrs["method"] == "target" and "config_hash" in ds.attrs and "hivbdm_version" in ds.attrs
    assert ds.sizes["capture"] == 8
    np.testing.assert_allclose(ds["dx_mm"].values[0], 0.0, atol=1e-9)   # the reference capture


def test_target_beats_stationary_on_a_moving_camera(processed):
    _, archive, store, *_ = processed
    truth = _truth(archive)
    stationary = _rmse(xr.open_zarr(store, group="results/stationary", consolidated=False), truth)
    target = _rmse(xr.open_zarr(store, group="results/target", consolidated=False), truth)
    # the camera dropped ~0.5 mm and pitched ~0.004 rad: at 9.75 m that is ~36 mm in y for Eq. 8
    assert stationary[1] > 10.0
    # the paper's stationary-target-only figures for x moves: 2.403 / 2.014 / 7.129 mm
    assert np.all(target <= np.array([2.403, 2.014, 7.129]))
    assert target[0] < 1.0 and target[1] < 1.0


def test_x_moves_are_seen_along_x(processed):
    _, _, store, *_ = processed
    ds = xr.open_zarr(store, group="results/graph", consolidated=False)
    dx = ds["dx_mm"].values
    assert np.all(np.diff(dx[1:]) > 0)           # 0 → 50.8 mm increasing, positive = right
    assert dx[-1] == pytest.approx(50.8, abs=1.0)


def test_export_csv_matches_contract(processed, tmp_path):
    _, _, store, *_ = processed
    path = tmp_path / "graph.csv"
    out = run_cli("export", "--store", str(store), "--method", "graph", "--csv", str(path))
    assert out.returncode == 0, out.stderr
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:8] == ["time", "capture", "dx_mm", "dy_mm", "dz_mm", "sx_mm", "sy_mm", "sz_mm"]
    assert len(rows) == 1 + 8 and rows[1][0].endswith("Z")
    nc = tmp_path / "graph.nc"
    out = run_cli("export", "--store", str(store), "--method", "graph", "--netcdf", str(nc))
    assert out.returncode == 0, out.stderr
    with xr.open_dataset(nc) as ds:
        assert ds["dx_mm"].attrs["units"] == "mm"


def test_reimport_adds_nothing_and_process_is_incremental(processed):
    _, archive, store, second_run, first = processed
    # the second run detected only the new frames and appended only captures 6-7
    det = xr.open_zarr(store, group="detections", consolidated=False).load()
    assert first["detections"].sizes["frame"] == 18 and det.sizes["frame"] == 24
    for name in ("frame", "capture", "corners_px", "status"):
        np.testing.assert_array_equal(det[name].values[:18], first["detections"][name].values)
    assert sorted(set(det["frame"].values.tolist())) == list(range(24))   # each frame once
    for method in ("stationary", "target", "tilt", "graph"):
        assert f"{method}: " in second_run and "(incremental: captures 6–7 appended)" in second_run
        ds = xr.open_zarr(store, group=f"results/{method}", consolidated=False).load()
        assert ds.attrs["kind"] == "incremental", method
        assert (ds.attrs["appended_first_capture"], ds.attrs["appended_last_capture"]) == (6, 7)
        assert ds.attrs["solved_captures"] == 8     # the window: reference + 5 overlap + 2 new
        for name in ("dx_mm", "dy_mm", "dz_mm", "sx_mm", "quality"):
            np.testing.assert_array_equal(ds[name].values[:6], first[method][name].values)

    # importing the whole archive again adds nothing; processing then detects and solves nothing
    out = run_cli("import", str(archive), "--store", str(store))
    assert out.returncode == 0, out.stderr
    ds = xr.open_zarr(store, group="raw/camera", consolidated=False)
    assert ds.sizes["frame"] == 24
    before = xr.open_zarr(store, group="results/graph", consolidated=False).load()
    out = run_cli("process", "--store", str(store), "--method", "all")
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("up to date, no new captures") == 4, out.stdout
    assert xr.open_zarr(store, group="detections", consolidated=False).sizes["frame"] == 24
    after = xr.open_zarr(store, group="results/graph", consolidated=False).load()
    assert after.attrs["created"] == before.attrs["created"]      # not rewritten
    xr.testing.assert_identical(after, before)


def test_missing_store_is_a_user_error(tmp_path):
    out = run_cli("process", "--store", str(tmp_path / "nope.zarr"))
    assert out.returncode == 2 and "nope.zarr" in out.stderr and "Traceback" not in out.stderr
