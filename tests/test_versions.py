"""Result versions: immutable versions beside an atomically switched current, read by plain
xarray during writes and after a writer's SIGKILL; retention; the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

from pipeline.cli import main
from stores import CampaignStore, StoreError

T0_US = 1_780_000_000_000_000
VARIABLES = ("dx_mm", "dy_mm", "dz_mm", "sx_mm", "sy_mm", "sz_mm")


def marked(n: int, marker: float, targets: int = 1) -> xr.Dataset:
    """``n`` captures whose every variable holds ``marker`` (a 2-D one with ``targets`` > 1)."""
    attrs = {"units": "mm", "long_name": "a variable holding the version's marker"}
    dims = ("capture", "target") if targets > 1 else ("capture",)
    shape = (n, targets) if targets > 1 else (n,)
    data = {v: (dims, np.full(shape, marker), attrs) for v in VARIABLES}
    data["quality"] = ("capture", np.full(n, marker, np.float32), {"units": "1", "long_name": "q"})
    coords = {"capture": ("capture", np.arange(n), {"long_name": "capture number"}),
              "time": ("capture", (T0_US + np.arange(n) * 600_000_000).astype("datetime64[us]"),
                       {"long_name": "capture time"})}
    if targets > 1:
        coords["target"] = ("target", np.array([f"t{i}" for i in range(targets)], dtype=object),
                            {"long_name": "target"})
    return xr.Dataset(data, coords=coords)


def markers(ds: xr.Dataset) -> set[float]:
    return set(np.unique(np.concatenate([ds[v].values.ravel() for v in ds.data_vars])).tolist())


@pytest.fixture
def store(tmp_path):
    s = CampaignStore.create(str(tmp_path / "v.zarr"), campaign_yaml="name: v\n")
    s.reader_grace_s = 0.3          # readers here finish within a few tens of ms
    return s


def plain_read(path: str, group: str) -> xr.Dataset:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")        # the root is not consolidated: xarray says so
        return xr.open_zarr(path, group=group).load()


@pytest.mark.parametrize("targets", [1, 3])
def test_plain_reader_sees_one_whole_version_at_every_moment(store, targets):
    """A thread polls plain xarray while 24 versions of different lengths are written."""
    length = {k: 5 + 7 * k for k in range(25)}
    store.write_results("graph", marked(length[0], 0, targets))
    stop = threading.Event()
    reads, failures, mixed = [], [], []

    def reader() -> None:
        while not stop.is_set():
            try:
                ds = plain_read(store.path, "results/graph")
            except Exception as exc:  # noqa: BLE001 - any failure is what the test counts
                failures.append(f"{type(exc).__name__}: {exc}")
                continue
            got = markers(ds)
            if len(got) != 1 or ds.sizes["capture"] != length[int(next(iter(got)))]:
                mixed.append((sorted(got), ds.sizes["capture"]))
            else:
                reads.append(int(next(iter(got))))

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for k in range(1, 25):
            store.write_results("graph", marked(length[k], k, targets))
    finally:
        stop.set()
        thread.join()
    assert failures == [] and mixed == []
    assert len(set(reads)) >= 5, f"the reader saw too few versions to prove anything: {set(reads)}"
    assert reads == sorted(reads)                      # never back to an older version
    assert markers(plain_read(store.path, "results/graph")) == {24}
    group = zarr.open_group(store.path, path="results/graph", mode="r")
    assert group["dx_mm"].shape[0] == length[24] and np.all(group["dx_mm"][:] == 24)
    # every version is still there, whole, under its own path and through the store
    assert [v["version"] for v in store.result_versions("graph")] == [f"v{k:04d}" for k in range(1, 26)]
    assert markers(plain_read(store.path, "results/graph.v0004")) == {3}
    old = store.read_results("graph", "v0004")
    assert old.sizes["capture"] == length[3] and markers(old) == {3}
    assert markers(store.read_results("graph")) == {24}


def test_versions_carry_provenance_and_listing(store):
    v1 = store.write_results("graph", marked(3, 1), provenance={"run_id": "run-a", "kind": "batch",
                                                                  "solve_options": {"huber_k": 1.3}})
    v2 = store.write_results("graph", marked(4, 2), name="sigma-test", current=False)
    v3 = store.write_results("target", marked(2, 3))
    assert (v1, v2, v3) == ("v0001", "v0002", "v0001")
    rows = {(r["method"], r["version"]): r for r in store.result_versions()}
    assert set(rows) == {("graph", "v0001"), ("graph", "v0002"), ("target", "v0001")}
    first = rows["graph", "v0001"]
    assert first["current"] and first["run_id"] == "run-a" and first["kind"] == "batch"
    assert (first["first_capture"], first["last_capture"]) == (0, 2)
    named = rows["graph", "v0002"]
    assert not named["current"] and named["name"] == "sigma-test" and named["kind"] == "named"
    assert len(named["run_id"]) == 32                  # a uuid when no run id is given
    assert store.methods() == ["graph", "target"]      # versions are not methods
    assert markers(store.read_results("graph")) == {1}  # the named run did not move current
    assert markers(store.read_results("graph", "sigma-test")) == {2}
    assert markers(store.read_results("graph", "2")) == {2}
    ds = store.read_results("graph", "v0001")
    assert json.loads(ds.attrs["solve_options"]) == {"huber_k": 1.3}   # NetCDF-safe JSON text
    assert ds.attrs["version"] == "v0001" and ds.attrs["config_hash"] == store.config_hash()
    with pytest.raises(StoreError, match="no version 'v0009'.*v0001, v0002 \\(sigma-test\\)"):
        store.read_results("graph", "v0009")
    # a re-read version written back is a new version with its own attributes
    v4 = store.write_results("graph", ds)
    assert v4 == "v0003" and store.read_results("graph").attrs["version"] == "v0003"


def test_pruning_keeps_named_and_current_and_says_so(store):
    store.write_results("graph", marked(2, 0), name="baseline")
    for k in range(1, 7):
        store.write_results("graph", marked(2, k))
    store.write_results("graph", marked(2, 7), name="trial", current=False)
    assert store.current_version("graph") == "v0007"
    pruned = store.prune_results("graph", keep=2)
    assert pruned == ["v0002", "v0003", "v0004"]     # the newest 2 besides the current stay
    left = [(r["version"], r["name"]) for r in store.result_versions("graph")]
    assert left == [("v0001", "baseline"), ("v0005", ""), ("v0006", ""), ("v0007", ""),
                    ("v0008", "trial")]
    assert store.prune_results("graph", keep=0) == ["v0005", "v0006"]
    assert [r["version"] for r in store.result_versions("graph")] == ["v0001", "v0007", "v0008"]
    events = store.events(section="results", kind="pruned")
    assert len(events) == 2 and "v0002, v0003, v0004" in events[0]["message"]
    assert markers(plain_read(store.path, "results/graph")) == {6}     # v0007 holds marker 6
    # ids keep counting after pruning: no id names two different results
    assert store.write_results("graph", marked(2, 9)) == "v0009"


def test_disk_bytes_counts_the_current_once(store):
    big = marked(200_000, 1.0)
    before = store.disk_bytes()
    store.write_results("graph", big)
    one = store.disk_bytes() - before
    naive = sum(os.path.getsize(os.path.join(d, f))
                for d, _, fs in os.walk(os.path.join(store.path, "results")) for f in fs)
    assert naive > 1.8 * one                     # the current's chunks are links to the version's
    store.write_results("graph", marked(200_000, 2.0))
    assert store.disk_bytes() - before < 2.2 * one   # two versions, not four copies


def test_versions_on_an_fsspec_store_copy_the_slot(tmp_path):
    """Other stores (fsspec: memory://, s3://) take copies into the slots, same protocol."""
    from zarr.storage import FsspecStore

    url = f"memory://{tmp_path.name}/v.zarr"
    store = CampaignStore.create(url, campaign_yaml="name: m\n")
    store.reader_grace_s = 0.0
    for k in range(5):
        store.write_results("graph", marked(3 + k, k))
    assert [v["current"] for v in store.result_versions("graph")] == [False] * 4 + [True]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = xr.open_zarr(FsspecStore.from_url(url, read_only=True), group="results/graph").load()
    assert markers(plain) == {4} and plain.sizes["capture"] == 7
    assert markers(store.read_results("graph", "v0002")) == {1}


WRITER = """
import sys, numpy as np
sys.path.insert(0, {tests!r})
from test_versions import marked
from stores import CampaignStore
store = CampaignStore.open({path!r}, mode="a")
store.reader_grace_s = 0.05
k = int(sys.argv[1])
while True:
    k += 1
    store.write_results("graph", marked(20_000 + 997 * (k % 7), float(k)))
    print(k, flush=True)
"""


def _committed(group_dir: Path) -> bool:
    record = group_dir / "zarr.json"
    return record.exists() and "committed" in json.loads(record.read_text())["attributes"]


def test_sigkill_of_a_writer_leaves_the_current_readable(store, tmp_path):
    store.write_results("graph", marked(20_000, 0.0))
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(tests=os.path.dirname(__file__), path=store.path))
    rng = np.random.default_rng(3)
    last, mid_write = 0, 0
    for _ in range(6):
        proc = subprocess.Popen([sys.executable, str(script), str(last)], stdout=subprocess.PIPE,
                                text=True)
        try:
            line = proc.stdout.readline()          # at least one whole write, then a random moment
            assert line, "the writer died before writing"
            time.sleep(float(rng.uniform(0.0, 0.6)))
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            proc.kill()
            proc.wait()
            proc.stdout.close()
        unfinished = [p for p in Path(store.path, "results").glob("graph.v*") if not _committed(p)]
        mid_write += bool(unfinished)
        for p in unfinished:             # no group at all until its commit record, also on S3
            assert not (p / "zarr.json").exists(), f"{p.name}: a group without its commit record"
            with pytest.raises((FileNotFoundError, KeyError), match=p.name):   # "no such group"
                plain_read(store.path, f"results/{p.name}")
        ds = plain_read(store.path, "results/graph")
        (marker,) = markers(ds)
        assert ds.sizes["capture"] == 20_000 + 997 * (int(marker) % 7)
        reopened = CampaignStore.open(store.path, mode="a")
        assert markers(reopened.read_results("graph")) == {marker}
        assert reopened.current_version("graph") == f"v{int(marker) + 1:04d}"
        committed = reopened.result_versions("graph")
        assert committed[-1]["version"] >= reopened.current_version("graph")
        last = int(committed[-1]["version"][1:]) - 1
    assert mid_write >= 2, "the kills did not land inside a version write"
    after = CampaignStore.open(store.path, mode="a")
    after.reader_grace_s = 0.05
    version = after.write_results("graph", marked(10, 99.0))
    assert markers(plain_read(store.path, "results/graph")) == {99.0}
    assert markers(after.read_results("graph", version)) == {99.0}


def test_cli_lists_versions_and_exports_one(store, tmp_path, capsys):
    store.write_results("graph", marked(3, 1.5), provenance={"run_id": "flow-run-1"})
    store.write_results("graph", marked(4, 2.5), name="try", current=False)
    assert main(["results", "--store", store.path]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["method", "version", "name", "created", "(UTC)", "captures", "kind",
                              "run", "id"]
    assert out[1].split()[:3] == ["*", "graph", "v0001"] and "flow-run-1" in out[1]
    assert out[2].split()[:3] == ["graph", "v0002", "try"] and "0–3" in out[2]
    csv = tmp_path / "v2.csv"
    assert main(["export", "--store", store.path, "--method", "graph", "--version", "try",
                 "--csv", str(csv)]) == 0
    rows = csv.read_text().splitlines()
    assert len(rows) == 5 and rows[1].split(",")[2] == "2.5"
    capsys.readouterr()
    assert main(["export", "--store", store.path, "--method", "graph", "--version", "nope",
                 "--csv", str(csv)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no version 'nope'" in err[0] and "v0002 (try)" in err[0]


def test_keep_versions_is_checked_with_the_campaign():
    from pipeline.config import ConfigError, parse_campaign

    base = (Path(__file__).resolve().parents[1] / "configs" / "lab-9.75m.yaml").read_text()
    assert parse_campaign(base, "lab.yaml").processing.keep_versions == 20
    with pytest.raises(ConfigError, match="lab.yaml.*processing.keep_versions"):
        parse_campaign(base.replace("keep_versions: 20", "keep_versions: -1"), "lab.yaml")


# --- through the processing flow -------------------------------------------------------------

@pytest.fixture(scope="module")
def flow_store(tmp_path_factory):
    from pipeline.acquisition import import_archive
    from pipeline.simulation import make_scenario, write_archive

    work = tmp_path_factory.mktemp("versions-flow")
    # oracle: a test of result versions, not of calibration (blind views cost ≈ 10 s)
    archive = write_archive(make_scenario("table2-y", captures=4, frames_per_capture=2, seed=5),
                            work / "archive", oracle=True)
    store = CampaignStore.create(str(work / "s.zarr"),
                                 campaign_yaml=(archive / "campaign.yaml").read_text())
    import_archive(archive, store)
    return str(work / "s.zarr"), archive / "campaign.yaml"


def _detections_record(path: str) -> dict[str, int]:
    """mtime of every chunk of the detections (a reopen rewrites the commit record, not these)."""
    root = os.path.join(path, "detections")
    return {os.path.join(d, f): os.stat(os.path.join(d, f)).st_mtime_ns
            for d, _, fs in os.walk(root) for f in fs if f != "zarr.json"}


@pytest.mark.slow
def test_flow_versions_provenance_and_config_reruns(prefect_harness, flow_store, tmp_path,
                                                    monkeypatch, capsys, caplog):
    from pipeline.detection import DETECTOR_VERSION
    from pipeline.estimation import SolveOptions

    path, campaign_yaml = flow_store
    monkeypatch.setenv("PREFECT_LOGGING_LEVEL", "WARNING")
    assert main(["process", "--store", path, "--method", "stationary"]) == 0
    store = CampaignStore.open(path)
    assert store.detector_version() == DETECTOR_VERSION
    ds = store.read_results("stationary")
    a = ds.attrs
    assert a["version"] == "v0001" and a["kind"] == "batch" and a["name"] == ""
    assert a["config_yaml"] == store.campaign_yaml() and a["config_hash"] == store.config_hash()
    assert a["code_revision"].startswith("0.1.0")      # + git describe in a checkout
    assert set(json.loads(a["solve_options"])) == set(SolveOptions.__dataclass_fields__)
    noise = json.loads(a["noise_model"])
    assert set(noise["corner_sigma_px_median"]) == {"moving", "stationary"}
    assert all(v > 0 for v in noise["corner_sigma_px_median"].values())
    assert (a["first_capture"], a["last_capture"]) == (0, 3)
    import uuid

    uuid.UUID(a["run_id"])                             # Prefect's flow run id
    detected = _detections_record(path)

    # another method, then an override config: a named version, current unchanged, no detection
    override = tmp_path / "sigma-2px.yaml"
    import yaml

    config = yaml.safe_load(campaign_yaml.read_text())
    config.setdefault("processing", {})["corner_sigma_px"] = 2.0
    override.write_text(yaml.safe_dump(config))
    assert main(["process", "--store", path, "--method", "target"]) == 0
    assert main(["process", "--store", path, "--method", "stationary", "--config", str(override)]) == 0
    assert _detections_record(path) == detected          # never re-detected
    rows = {r["version"]: r for r in store.result_versions("stationary")}
    assert rows["v0002"]["name"] == "sigma-2px" and rows["v0002"]["kind"] == "named"
    assert not rows["v0002"]["current"] and rows["v0001"]["current"]
    assert store.read_results("stationary").attrs["version"] == "v0001"
    named = store.read_results("stationary", "sigma-2px")
    assert "corner_sigma_px: 2.0" in named.attrs["config_yaml"]
    assert json.loads(named.attrs["solve_options"])["corner_sigma_px"] == 2.0
    assert main(["process", "--store", path, "--method", "stationary", "--config", str(override),
                 "--name", "again", "--current"]) == 0
    assert store.read_results("stationary").attrs["name"] == "again"
    capsys.readouterr()
    assert main(["results", "--store", path, "--method", "stationary"]) == 0
    listing = capsys.readouterr().out
    lines = {next(w for w in line.split() if w.startswith("v0")): line.split()
             for line in listing.splitlines()[1:]}
    assert lines["v0003"][:4] == ["*", "stationary", "v0003", "again"]
    assert lines["v0002"][:3] == ["stationary", "v0002", "sigma-2px"]

    # a detector version mismatch warns and keeps the detections; --force re-detects
    record_path = Path(path, "detections", "zarr.json")
    record = json.loads(record_path.read_text())
    record["attributes"]["detector_version"] = "0"        # as an older detector left it
    record_path.write_text(json.dumps(record))
    capsys.readouterr()
    assert main(["process", "--store", path, "--method", "stationary"]) == 0
    err = capsys.readouterr().err + caplog.text            # Prefect's handler, or pytest's
    assert "detector version 0, this is" in err and "--force re-detects" in err
    assert store.detector_version() == "0"
    assert main(["process", "--store", path, "--method", "stationary", "--force"]) == 0
    assert store.detector_version() == DETECTOR_VERSION
