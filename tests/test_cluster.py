"""Detection in capture ranges, in-process and on a 2-worker Dask LocalCluster (prefect-dask);
many stores in one `hivbdm process`; the fleet file; bad executor input."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml

from pipeline.config import ConfigError, load_fleet
from pipeline.processing import plan_ranges, split_ranges

pytestmark = pytest.mark.slow


def test_ranges_are_whole_captures_and_only_the_first_is_seeded():
    capture = np.repeat(np.arange(7), 3)                    # 7 captures of 3 frames
    frames = np.arange(2, 21)                               # from the middle of capture 0
    parts = split_ranges(frames, capture, 3)
    assert [sorted(set(capture[p])) for p in parts] == [[0, 1, 2], [3, 4, 5], [6]]
    assert np.array_equal(np.concatenate(parts), frames)
    seed = {"moving": np.zeros((20, 2))}
    ranges = plan_ranges(frames, capture, 3, seed)
    assert [r.index for r in ranges] == [0, 1, 2]
    assert ranges[0].seed_px is seed and all(r.seed_px == {} for r in ranges[1:])
    assert split_ranges(np.zeros(0, np.int64), capture, 3) == []
    # the cut depends on the frames and the range size only
    assert [len(p) for p in split_ranges(frames, capture, 1)] == [1] + [3] * 6


@pytest.fixture(scope="module")
def twin_stores(tmp_path_factory):
    """One rendered moving-camera campaign (4 captures of 1 frame, ranges of 2 captures)
    imported once and copied: ``a`` for in-process, ``b`` for Dask."""
    from pipeline.acquisition import import_archive
    from pipeline.simulation import make_scenario, write_archive
    from stores import CampaignStore

    work = tmp_path_factory.mktemp("cluster")
    # oracle: the store is created from campaign.yaml without the import's calibration; the
    # test compares executors on the same frames, not accuracy
    archive = write_archive(make_scenario("table4-y", captures=4, frames_per_capture=1, seed=5),
                            work / "archive", oracle=True)
    raw = yaml.safe_load((archive / "campaign.yaml").read_text())
    raw["processing"] = {**(raw.get("processing") or {}), "detect_range_captures": 2}
    store = CampaignStore.create(str(work / "a.zarr"), campaign_yaml=yaml.safe_dump(raw))
    import_archive(archive, store)
    shutil.copytree(work / "a.zarr", work / "b.zarr")
    return str(work / "a.zarr"), str(work / "b.zarr")


def test_dask_detection_and_solve_equal_in_process(prefect_harness, twin_stores):
    from pipeline.processing.flows import process_flow
    from stores import CampaignStore

    a, b = twin_stores
    process_flow(a, ["graph"])
    process_flow(b, ["graph"], executor={"executor": "dask", "dask_workers": 2,
                                         "dask_processes": False})
    da, db = CampaignStore.open(a).read_detections(), CampaignStore.open(b).read_detections()
    assert len(da) == 4 and np.isfinite(da.corners_px).any()
    for field in ("frame", "capture", "time_us", "corners_px", "status", "residual_px"):
        assert np.array_equal(getattr(da, field), getattr(db, field), equal_nan=True), field
    ra, rb = CampaignStore.open(a).read_results("graph"), CampaignStore.open(b).read_results("graph")
    for axis in ("dx_mm", "dy_mm", "dz_mm"):
        assert np.all(np.isfinite(ra[axis].values[1:]))
        np.testing.assert_allclose(rb[axis].values, ra[axis].values, rtol=0, atol=1e-9)
    events = CampaignStore.open(b).events(section="process")
    assert events[-1]["kind"] == "completed"


def test_many_stores_one_line_each_and_a_failure_does_not_stop_the_others(
        prefect_harness, twin_stores, tmp_path, capsys):
    from pipeline.cli import main

    a, b = twin_stores
    missing = str(tmp_path / "nowhere.zarr")
    code = main(["process", "--store", a, "--store", missing, "--store", b])
    lines = capsys.readouterr().out.strip().splitlines()
    assert code == 2 and len(lines) == 3
    assert lines[0].startswith(f"{a}: ok: graph: up to date")
    assert lines[1].startswith(f"{missing}: failed:")
    assert lines[2].startswith(f"{b}: ok: graph: up to date")


def test_unreachable_dask_address_is_one_line_exit_2(twin_stores, capsys):
    import socket

    from pipeline.cli import main

    with socket.socket() as sock:            # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    code = main(["process", "--store", twin_stores[0], "--executor", "dask",
                 "--dask-address", f"tcp://127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert f"dask_address: no Dask scheduler reachable at tcp://127.0.0.1:{port}" in err[0]
    assert "Traceback" not in err[0]


def test_fleet_file_resolves_relative_stores_and_names_a_bad_field(tmp_path):
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text("stores:\n  - pier-a.zarr\n  - /data/pier-b.zarr\n  - s3://bucket/c.zarr\n"
                     "executor:\n  executor: dask\n  dask_workers: 4\n")
    stores, executor = load_fleet(fleet)
    assert stores == [str(tmp_path / "pier-a.zarr"), "/data/pier-b.zarr", "s3://bucket/c.zarr"]
    assert executor == {"executor": "dask", "dask_workers": 4}
    fleet.write_text("stores:\n  - a.zarr\nexecutor:\n  dask_workers: 0\n")
    with pytest.raises(ConfigError, match=r"executor\.dask_workers") as err:
        load_fleet(fleet)
    assert str(err.value).startswith(f"{fleet}:4: executor.dask_workers")
    fleet.write_text("stores: []\n")
    with pytest.raises(ConfigError, match="stores"):
        load_fleet(fleet)


def test_cluster_benchmark_quick_prints_its_tables(prefect_harness, twin_stores, tmp_path,
                                                   capsys):
    """benchmarks/cluster.py --quick on the rendered store (threads: no worker start-up)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benchmarks" / "cluster.py"
    spec = importlib.util.spec_from_file_location("bench_cluster", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--quick", "--store", twin_stores[0], "--work", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith(("in-process", "dask "))]
    assert [r[0:2] for r in rows] == [["in-process", "0"], ["dask", "1"], ["dask", "2"]]
    assert all(r[-1] == "yes" for r in rows)            # bit for bit as in-process
    assert "workers for 130,000 frames in 1 hour" in out


def test_executor_keys_are_checked_in_the_campaign(twin_stores):
    from pipeline.config import parse_campaign
    from pipeline.core import UserError
    from pipeline.processing.flows import check_executor
    from stores import CampaignStore

    raw = yaml.safe_load(CampaignStore.open(twin_stores[0]).campaign_yaml())
    raw["processing"] = {"dask_address": "tcp://127.0.0.1:8786"}
    with pytest.raises(ConfigError, match="dask_address: only with executor: dask"):
        parse_campaign(yaml.safe_dump(raw), "c.yaml", validate_plugins=False)
    raw["processing"] = {"executor": "spark"}
    with pytest.raises(ConfigError, match=r"processing\.executor"):
        parse_campaign(yaml.safe_dump(raw), "c.yaml", validate_plugins=False)
    proc = parse_campaign(CampaignStore.open(twin_stores[0]).campaign_yaml(), "c.yaml",
                          validate_plugins=False).processing
    assert proc.executor == "local" and proc.detect_range_captures == 2
    with pytest.raises(UserError, match=r"S: processing\.dask_workers"):
        check_executor(proc, {"executor": "dask", "dask_workers": 0}, "S: processing")
    with pytest.raises(UserError, match="unknown executor keys"):
        check_executor(proc, {"workers": 2}, "S: processing")


def test_process_and_deploy_refuse_missing_arguments(tmp_path, capsys, monkeypatch):
    from pipeline.cli import main

    assert main(["process"]) == 2
    assert "give --store STORE (repeatable) or --fleet FILE" in capsys.readouterr().err
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    assert main(["campaign", "deploy", str(tmp_path / "c.yaml"), "--pool", "p"]) == 2
    assert "needs a standing Prefect server: set PREFECT_API_URL" in capsys.readouterr().err
    assert main(["campaign", "deploy", str(tmp_path / "c.yaml")]) == 2
    assert "give --pool NAME" in capsys.readouterr().err
