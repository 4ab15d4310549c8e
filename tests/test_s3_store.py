"""Campaign stores on S3: a local moto server on 127.0.0.1 (tests/conftest.py ``s3_server``),
the same commit protocol and result versions as on disk, the writer lease, bad URLs."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from tests.conftest import ROOT, S3_BUCKET

pytest.importorskip("s3fs")


def _plain(url: str, group: str):
    """``group`` as plain xarray reads it (no hivbdm code), loaded."""
    import os

    import xarray as xr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return xr.open_zarr(url, group=group, storage_options={
            "endpoint_url": os.environ["AWS_ENDPOINT_URL"]}).load()


def _keys(prefix: str) -> list[str]:
    import s3fs

    fs = s3fs.S3FileSystem(use_listings_cache=False)
    return fs.find(f"{S3_BUCKET}/{prefix}")


def _results(values, units="mm"):
    import xarray as xr

    n = len(values)
    return xr.Dataset({"d_mm": ("capture", np.asarray(values, float), {"units": units,
                                                                        "long_name": "d"})},
                      coords={"capture": ("capture", np.arange(n),
                                          {"units": "1", "long_name": "capture"})})


def test_store_on_s3_commits_versions_and_reads_like_on_disk(s3_url):
    import s3fs

    from stores import CampaignStore, StoreError

    s3fs.S3FileSystem().pipe_file(f"{s3_url.removeprefix('s3://')}-other/notes.txt", b"x")
    with pytest.raises(StoreError, match="holds objects and is not a campaign store"):
        CampaignStore.create(s3_url + "-other")
    store = CampaignStore.create(s3_url + "/", campaign_yaml="name: s3\n")   # same store
    frames = np.arange(4 * 32 * 48, dtype=np.uint8).reshape(4, 32, 48)
    assert list(store.append_frames("camera", frames, np.arange(4) * 1000, 0, 0)) == [0, 1, 2, 3]
    store.append_frames("camera", frames[:2] + 1, [5000, 6000], 1, 0)
    store.log_event("camera", "fault", "a test event")

    again = CampaignStore.open(s3_url, mode="r")
    assert again.sections() == ["camera"]
    assert again.frame_index("camera").capture.tolist() == [0, 0, 0, 0, 1, 1]
    np.testing.assert_array_equal(again.read_frames("camera", [1, 4]), [frames[1], frames[0] + 1])
    cam = _plain(s3_url, "raw/camera")
    assert cam.sizes["frame"] == 6 and int(cam["capture"][-1]) == 1
    np.testing.assert_array_equal(cam["frames"].values[:4], frames)
    assert [e["kind"] for e in again.events()] == ["fault"]

    store.reader_grace_s = 0.0
    v1 = store.write_results("tilt", _results([0.0, 1.0, 2.0]))
    v2 = store.write_results("tilt", _results([0.0, 2.0, 4.0]))
    assert (v1, v2) == ("v0001", "v0002") and again.current_version("tilt") == "v0002"
    assert again.read_results("tilt", "v0001")["d_mm"].values.tolist() == [0.0, 1.0, 2.0]
    assert _plain(s3_url, "results/tilt")["d_mm"].values.tolist() == [0.0, 2.0, 4.0]
    assert store.disk_bytes() > frames.nbytes // 4
    lease = [k for k in _keys(s3_url.split(S3_BUCKET + "/")[1].rsplit("/", 1)[0])
             if k.endswith(".hivbdm-lease")]
    assert lease == [s3_url.removeprefix("s3://") + ".hivbdm-lease"]   # beside, not inside


WRITER = """
import sys, numpy as np
from stores import CampaignStore
store = CampaignStore.create(sys.argv[1])
for i in range(10_000):
    f = np.full((8, 64, 64), i % 251, np.uint8)
    store.append_frames("camera", f, np.arange(8) + 8 * i, i, 0)
    store.append_series("tilt", np.arange(8) + 8 * i, {"tilt_x_deg": np.full(8, float(i))})
    print(8 * (i + 1), flush=True)
"""


def test_kill9_mid_append_on_s3_loses_nothing_committed_and_a_second_writer_is_refused(s3_url):
    """A writer appending to an S3 store is SIGKILLed mid-write: plain xarray sees whole
    committed rows only; while it lived, a second writer was refused; after its death the
    store opens for writing at once (its lease is a dead process's) and truncates the tail."""
    from stores import CampaignStore, StoreError

    proc = subprocess.Popen([sys.executable, "-c", WRITER, s3_url], stdout=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        for line in proc.stdout:
            if int(line) >= 16:
                break
        with pytest.raises(StoreError, match="refused to write: another writer holds it"):
            CampaignStore.open(s3_url, mode="a")
        seen = CampaignStore.open(s3_url, mode="r").frame_index("camera")
        time.sleep(0.05)                               # into the next batch's writes
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    cam, tilt = _plain(s3_url, "raw/camera"), _plain(s3_url, "raw/tilt")
    n = cam.sizes["frame"]
    assert n >= len(seen.time_us) and n % 8 == 0
    assert all(cam[k].sizes["frame"] == n for k in ("time", "capture", "status", "source"))
    assert (cam["frames"].values == (np.arange(n) // 8 % 251)[:, None, None]).all()
    assert tilt["tilt_x_deg"].values.tolist() == [float(i // 8) for i in range(tilt.sizes["time"])]
    store = CampaignStore.open(s3_url, mode="a")      # takes over the dead writer's lease
    assert store.frame_index("camera").time_us.tolist()[:len(seen.time_us)] == seen.time_us.tolist()
    store.append_frames("camera", np.zeros((8, 64, 64), np.uint8), np.arange(8) + 10**9, -1, 0)
    assert _plain(s3_url, "raw/camera").sizes["frame"] == n + 8


def test_bad_endpoint_bucket_or_credentials_is_one_line_and_creates_nothing(s3_url, s3_server,
                                                                          monkeypatch, capsys,
                                                                          tmp_path):
    import urllib.request

    from pipeline.cli import main

    archive = tmp_path / "archive"
    archive.mkdir()
    (archive / "frames.csv").write_text("")
    bucket_before = _keys("")
    endpoint = s3_server["AWS_ENDPOINT_URL"]

    def reset_auth(count: bytes) -> None:
        urllib.request.urlopen(urllib.request.Request(
            f"{endpoint}/moto-api/reset-auth", data=count, method="POST",
            headers={"Content-Type": "text/plain"}))
    cases = [("s3://hivbdm-no-such-bucket/c", {}, "no such bucket"),
             (s3_url, {"AWS_ENDPOINT_URL": "http://127.0.0.1:9"}, "cannot reach the endpoint"),
             (s3_url, {"AWS_ACCESS_KEY_ID": "AKIAWRONGWRONGWRONG1"}, "credentials refused")]
    for url, env, expected in cases:
        for key, value in env.items():
            monkeypatch.setenv(key, value)
        if "AWS_ACCESS_KEY_ID" in env:   # moto checks keys against its IAM from now on
            reset_auth(b"0")
        try:
            for argv in (["campaign", "status", str(ROOT / "configs" / "lab-9.75m.yaml"),
                          "--store", url], ["results", "--store", url]):
                assert main(argv) == 2
                err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
                assert len(err) == 1 and url in err[0] and expected in err[0], err
        finally:
            reset_auth(b"inf")
            monkeypatch.setenv("AWS_ENDPOINT_URL", endpoint)
            monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    assert _keys("") == bucket_before                  # nothing created
    import boto3

    names = [b["Name"] for b in boto3.client("s3").list_buckets()["Buckets"]]
    assert names == [S3_BUCKET]


def test_lease_record_is_taken_once_renewed_and_released(s3_url):
    from stores import _s3

    fs = _s3.filesystem()
    first = _s3.WriterLease(fs, s3_url, ttl_s=3.0)
    first.take()
    rival = _s3.WriterLease(fs, s3_url, ttl_s=3.0)
    with pytest.raises(_s3.LeaseRefused, match="another writer holds it"):
        rival.take()                                   # alive, same host: refused
    body = json.loads(fs.cat_file(f"{s3_url.removeprefix('s3://')}.hivbdm-lease"))
    assert body["owner"] == first.owner and "testing" not in json.dumps(body)
    etag, deadline = first.etag, time.monotonic() + 10
    while first.etag == etag and time.monotonic() < deadline:
        time.sleep(0.1)
    assert first.etag != etag and first.check() is None          # renewed (every ttl / 3)
    first.release()
    rival.take()                                       # released: free again
    rival.release()


def test_commands_work_on_an_s3_store_and_no_secret_reaches_it(s3_url, monkeypatch, capsys,
                                                               tmp_path, prefect_harness):
    """import → process → results → export → report → campaign status on ``s3://``, the AWS
    keys secrets of the environment: none of them in any object of the store, the report or
    anything printed."""
    from pipeline.cli import main
    from tests.test_security import SECRETS

    for key in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        monkeypatch.setenv(key, SECRETS[key])      # moto takes any keys
    archive, report, csv = tmp_path / "archive", tmp_path / "report", tmp_path / "out.csv"
    from pipeline.simulation import make_scenario, write_archive

    write_archive(make_scenario("table2-x", captures=2, frames_per_capture=1, seed=2), archive)
    steps = [["import", str(archive), "--store", s3_url],
             ["process", "--store", s3_url, "--method", "stationary"],
             ["results", "--store", s3_url],
             ["export", "--store", s3_url, "--method", "stationary", "--csv", str(csv)],
             ["report", "--store", s3_url, "--out", str(report)],
             ["campaign", "status", str(archive / "campaign.yaml"), "--store", s3_url]]
    printed = []
    for argv in steps:
        assert main(argv) == 0, (argv, capsys.readouterr())
        printed.append("".join(capsys.readouterr()))
    assert "v0001" in printed[2] and len(csv.read_text().splitlines()) == 3
    assert "frames" in printed[5] and "disk: store" in printed[5]
    import s3fs

    fs = s3fs.S3FileSystem(use_listings_cache=False)
    root = s3_url.removeprefix("s3://")
    keys = fs.find(root.rsplit("/", 1)[0])
    assert any(k.endswith("results/stationary/zarr.json") for k in keys)
    blobs = [fs.cat_file(k) for k in keys] + [p.read_bytes() for p in report.rglob("*")
                                              if p.is_file()]
    blobs += [text.encode() for text in printed]
    assert [s for s in SECRETS.values() for b in blobs if s.encode() in b] == []


def test_s3_benchmark_quick_measures_both_stores():
    """benchmarks/s3_store.py --quick: table 1 with a row for local disk and one for S3."""
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "s3_store.py"), "--quick"],
                          capture_output=True, text=True, check=False, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in done.stdout.splitlines() if line.startswith(("| local disk", "| moto S3"))}
    assert set(rows) == {"local disk", "moto S3"}, done.stdout
    for cells in rows.values():      # acquisition, plain zarr, commit ms, import: measured
        assert all(float(c) > 0 for c in cells[:4]) and cells[4:] == ["-", "-"], cells
