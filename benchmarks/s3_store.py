"""Campaign stores on a local S3 server (moto) against local disk, and kill -9 on S3.

    python benchmarks/s3_store.py [--quick] [--kills N] [--frames N] [--phases ...]

A moto S3 server is started in its own process on 127.0.0.1 and a free port (nothing leaves
the machine); the hivbdm code is the same for both stores, only the URL differs.

Table 1, in one run, local disk then S3: acquisition rate (``append_frames`` of 2592×2048
uint8 frames in batches of 10, one chunk per frame, zstd-1: what the acquisition engine's
frame writer does), import rate (``hivbdm import`` of a simulated archive, in-process),
``process`` wall time (``hivbdm process --method tilt`` as a user runs it: Prefect's start
included) and the time to read the result back with plain xarray.

Then ``--kills`` (default 20) SIGKILLs on S3 during ``hivbdm acquire`` (synthetic camera,
tilt, LVDT) and during ``hivbdm process --method tilt``, with benchmarks/soak.py's checks:
after every kill every group is read with plain ``xarray.open_zarr("s3://…", group=…)``
and every row seen committed must still be there, unchanged, never twice; processing is
rerun until it finishes and compared with a clean run (results within 1e-9). The restarted
writer takes over the killed one's lease at once (a dead process of this host).

``--quick``: table 1 only, 4 frames, a 2-frame archive, no ``process`` timing
(tests/test_s3_store.py runs it; its kill -9 on S3 is tested there on its own).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import random
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
BUCKET = "hivbdm-bench"


# --- the local S3 server ----------------------------------------------------------------------

def start_moto() -> tuple[subprocess.Popen, dict]:
    """``moto_server`` in its own process on 127.0.0.1 and a free port; the environment for it."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "bench",
           "AWS_SECRET_ACCESS_KEY": "bench", "AWS_REGION": "us-east-1"}
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise SystemExit("moto server did not start") from None
            time.sleep(0.2)
    os.environ.update(env)
    import boto3

    boto3.client("s3").create_bucket(Bucket=BUCKET)
    return proc, env


def fs():
    import s3fs

    return s3fs.S3FileSystem(use_listings_cache=False)


# --- table 1: rates, local disk vs S3 ---------------------------------------------------------

def acquisition_fps(url: str, frames: np.ndarray, n: int, batch: int = 10) -> float:
    from stores import CampaignStore

    store = CampaignStore.create(url)
    t = time.perf_counter()
    for start in range(0, n, batch):
        idx = [(start + k) % len(frames) for k in range(min(batch, n - start))]
        store.append_frames("camera", frames[idx], 10**15 + start + np.arange(len(idx)), 0, 0)
    fps = n / (time.perf_counter() - t)
    store.close()
    return fps


def plain_zarr_fps(url: str, frames: np.ndarray, n: int, batch: int = 10) -> float:
    """The same frames appended with plain zarr (``Array.append``, no commit record, no lease):
    the floor our protocol adds to."""
    import zarr
    from zarr.codecs import ZstdCodec

    store = zarr.storage.FsspecStore.from_url(url, storage_options=_opts(url).get(
        "storage_options")) if url.startswith("s3://") else zarr.storage.LocalStore(url)
    arr = zarr.create_array(store, name="frames", shape=(0,) + frames.shape[1:], dtype=np.uint8,
                            chunks=(1,) + frames.shape[1:], compressors=[ZstdCodec(level=1)])
    t = time.perf_counter()
    for start in range(0, n, batch):
        idx = [(start + k) % len(frames) for k in range(min(batch, n - start))]
        arr.append(frames[idx])
    return n / (time.perf_counter() - t)


def commit_ms(url: str, repeats: int = 7) -> float:
    """Median time of one commit record (the group's zarr.json with consolidated metadata) of
    the camera group written by ``acquisition_fps``."""
    from stores import _protocol as P

    store = P.make_store(url, read_only=False)
    group = P.open_group(store, "raw/camera", "r+")
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        P.commit(group)
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def import_fps(url: str, archive: Path) -> tuple[float, int]:
    from pipeline.acquisition import check_archive, import_archive
    from stores import CampaignStore

    t = time.perf_counter()
    store = CampaignStore.create(url, campaign_yaml=check_archive(archive))
    report = import_archive(archive, store)
    fps = report.frames_added / (time.perf_counter() - t)
    store.close()                                # `hivbdm process` writes next
    return fps, report.frames_added


def process_s(url: str) -> tuple[float, float]:
    """``hivbdm process --method tilt`` wall time (a fresh process), then a plain read."""
    import xarray as xr

    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "process", "--store", url,
                           "--method", "tilt"], cwd=ROOT, env=soak_env(), capture_output=True,
                          text=True, check=False)
    wall = time.perf_counter() - t
    if done.returncode:
        raise SystemExit(f"process {url} failed: {done.stderr[-800:]}")
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        xr.open_zarr(url, group="results/tilt", **_opts(url)).load()
    return wall, time.perf_counter() - t


def _opts(url: str) -> dict:
    return {"storage_options": {"endpoint_url": os.environ["AWS_ENDPOINT_URL"]}} \
        if url.startswith("s3://") else {}


def soak_env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_LOGGING_LEVEL": "WARNING",
        # a loaded machine starts Prefect's temporary server in more than its default 20 s
        "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "180"}


def rates_table(work: Path, n_frames: int, archive: Path, with_process: bool) -> list[dict]:
    from store import checkerboard_frames

    frames = checkerboard_frames(4)
    rows = []
    for where, base in (("local disk", str(work / "rates")), ("moto S3", f"s3://{BUCKET}/rates")):
        row = {"store": where,
               "acquire": acquisition_fps(f"{base}/acq.zarr", frames, n_frames),
               "plain": plain_zarr_fps(f"{base}/plain.zarr", frames, n_frames)}
        row["commit"] = commit_ms(f"{base}/acq.zarr")
        row["import"], row["import_frames"] = import_fps(f"{base}/imp.zarr", archive)
        row["process"], row["read"] = process_s(f"{base}/imp.zarr") if with_process else (None, None)
        rows.append(row)
    print(f"\nTable 1. Local disk against the moto S3 server ({n_frames} frames of 2592x2048 "
          f"uint8 zstd-1 in batches of 10; import of {rows[0]['import_frames']} frames; "
          f"load average {os.getloadavg()[0]:.1f})")
    print("| store | acquisition frames/s | plain zarr append frames/s | commit record ms | "
          "import frames/s | process --method tilt s | plain xarray read of results s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        proc = "-" if r["process"] is None else f"{r['process']:.1f}"
        read = "-" if r["read"] is None else f"{r['read']:.2f}"
        print(f"| {r['store']} | {r['acquire']:.1f} | {r['plain']:.1f} | {r['commit']:.1f} | "
              f"{r['import']:.1f} | {proc} | {read} |", flush=True)
    if len(rows) == 2:
        print(f"S3 / disk: acquisition {rows[1]['acquire'] / rows[0]['acquire']:.2f}, "
              f"import {rows[1]['import'] / rows[0]['import']:.2f}"
              + (f", process {rows[1]['process'] / rows[0]['process']:.2f}" if with_process else ""))
    return rows


# --- the soak's plain reader on S3 ------------------------------------------------------------

def s3_groups(url: str) -> list[str]:
    """Every data group present under an S3 store: raw/<section>, results/<m>, detections,
    events (those with a zarr.json)."""
    f, root = fs(), url.removeprefix("s3://")
    out = []
    for parent in ("raw", "results"):
        try:
            children = f.ls(f"{root}/{parent}", detail=False)
        except FileNotFoundError:
            continue
        out += sorted(f"{parent}/{c.rsplit('/', 1)[1]}" for c in children
                      if f.exists(f"{c}/zarr.json"))
    return out + [g for g in ("detections", "events") if f.exists(f"{root}/{g}/zarr.json")]


def s3_commit_state(url: str) -> dict[str, tuple[int, float]]:
    """(committed rows, commit record time) per group, from its zarr.json (soak.commit_state)."""
    f, root = fs(), url.removeprefix("s3://")
    out = {}
    for g in s3_groups(url):
        try:
            info = f.info(f"{root}/{g}/zarr.json")
            meta = json.loads(f.cat_file(f"{root}/{g}/zarr.json"))
        except (OSError, ValueError):
            continue
        attrs = meta.get("attributes", {})
        if "committed" in attrs:
            rows = int(attrs["committed"])
        else:
            arrays = meta.get("consolidated_metadata", {}).get("metadata", {})
            rows = max((a.get("shape", [0])[0] for a in arrays.values() if a.get("shape")),
                       default=0)
        out[g] = (rows, info["LastModified"].timestamp())
    return out


def s3_snapshot(url: str):
    """soak.snapshot through plain ``xarray.open_zarr("s3://…", group=g)``."""
    import soak
    import xarray as xr

    rows, failed = {}, {}
    f, root = fs(), url.removeprefix("s3://")
    for g in s3_groups(url):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ds = xr.open_zarr(url, group=g, **_opts(url))
            attrs = json.loads(f.cat_file(f"{root}/{g}/zarr.json")).get("attributes", {})
            if "committed" not in attrs and not ds.data_vars:
                continue                   # a group being created: empty, as it should
            got = soak._rows(g, ds)
            if "committed" not in attrs:
                failed.setdefault("uncommitted", {})[g] = sum(map(len, got.values()))
                continue
            rows[g] = got
        except Exception as exc:  # noqa: BLE001 - any failure to read is a finding
            failed[g] = failed.get(g, 0) + 1
            print(f"  unreadable {g}: {type(exc).__name__}: {exc}", flush=True)
    return rows, failed, 0


def use_s3_reader(soak) -> None:
    """Point benchmarks/soak.py's reader at S3 URLs (its loops and checks stay as they are)."""
    soak.commit_state = s3_commit_state
    soak.snapshot = s3_snapshot
    soak.ENV = soak_env()
    if not hasattr(soak, "_run_and_kill_local"):   # a run's first commit may take minutes here
        soak._run_and_kill_local = soak.run_and_kill
        soak.run_and_kill = functools.partial(soak._run_and_kill_local, timeout_s=900)


# kill 0–12 s after a restart's first commit: the tilt and LVDT commit within a second, the
# camera's first 5 MP burst on S3 several seconds later (0–2.5 s, soak.py's local range, never
# reached a camera commit on S3)
ACQ_KILL_AFTER_S = 12.0


def acquisition_kills(work: Path, kills: int, rng: random.Random):
    import soak

    url = f"s3://{BUCKET}/soak/acq.zarr"
    config = work / "acq-s3.yaml"
    config.write_text(soak.ACQ_YAML.format(store=url))
    tally = soak.Tally("acquisition on S3 (hivbdm acquire: synthetic camera 2 frames/s, tilt "
                       "50 Hz, LVDT 20 Hz)")
    ref: dict = {}
    while tally.kills < kills:
        early = rng.random() < 0.25
        killed, _, _ = soak.run_and_kill(["acquire", str(config), "--store", url], url, tally,
                                         rng.uniform(0.0, ACQ_KILL_AFTER_S), wait_resume=not early)
        if not killed:
            continue
        rows, failed, _ = s3_snapshot(url)
        ref = tally.check(ref, rows, failed)
    return tally


def processing_kills(work: Path, kills: int, rng: random.Random, archive: Path):
    import soak

    imported = f"s3://{BUCKET}/soak/imported.zarr"
    soak.run_hivbdm("import", str(archive), "--store", imported)
    clean_url = f"s3://{BUCKET}/soak/process-clean.zarr"
    fs().copy(imported.removeprefix("s3://"), clean_url.removeprefix("s3://"), recursive=True)
    t0 = time.monotonic()
    soak.run_hivbdm("process", "--store", clean_url, "--method", "tilt")
    t_clean = time.monotonic() - t0
    clean, _, _ = s3_snapshot(clean_url)
    clean = {g: r for g, r in clean.items() if g in ("detections", "results/tilt")}
    tally = soak.Tally(f"processing on S3 (hivbdm process --method tilt; clean run {t_clean:.1f} s)")

    def fresh(n: int) -> str:
        url = f"s3://{BUCKET}/soak/process-{n}.zarr"
        fs().copy(imported.removeprefix("s3://"), url.removeprefix("s3://"), recursive=True)
        return url

    return soak.rerun_phase(tally, lambda s: ["process", "--store", s, "--method", "tilt"], fresh,
                            kills, rng, clean, ["detections", "results/tilt"], (1.0, t_clean))


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="table 1 at small sizes (the test)")
    p.add_argument("--kills", type=int, help="kills per phase (default 20, quick 1)")
    p.add_argument("--frames", type=int, help="5 MP frames per acquisition rate run (default 40)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phases", help="rates,acquisition,processing (quick: rates,acquisition)")
    args = p.parse_args(argv)
    kills = args.kills or (1 if args.quick else 20)
    phases = (args.phases or ("rates" if args.quick else
                              "rates,acquisition,processing")).split(",")
    n_frames = args.frames or (4 if args.quick else 40)
    rng = random.Random(args.seed)
    t0 = time.monotonic()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))   # the finally stops the moto server
    moto, _ = start_moto()
    bad = 0
    try:
        import soak

        use_s3_reader(soak)
        with tempfile.TemporaryDirectory(prefix="hivbdm-s3-") as tmp:
            work = Path(tmp)
            from pipeline.simulation import make_scenario, write_archive

            archive = write_archive(make_scenario(
                "table4-x", captures=2 if args.quick else 6, frames_per_capture=1 if args.quick
                else 3, seed=1), work / "archive")
            print(f"hivbdm S3 store benchmark ({'quick' if args.quick else 'full'}, moto "
                  f"{__import__('moto').__version__}, load average {os.getloadavg()[0]:.1f})",
                  flush=True)
            if "rates" in phases:
                rates_table(work, n_frames, archive, with_process=not args.quick)
                shutil.rmtree(work / "rates", ignore_errors=True)
            tallies = []
            if "acquisition" in phases:
                tallies.append(acquisition_kills(work, kills, rng))
                tallies[-1].print()
            if "processing" in phases:
                tallies.append(processing_kills(work, kills, rng, archive))
                tallies[-1].print()
            bad = sum(t.bad() for t in tallies)
            if tallies:
                print(f"\nS3 soak: {sum(t.kills for t in tallies)} kills; "
                      f"{'OK: nothing lost, changed, duplicated or unreadable' if not bad else f'{bad} FAILURES'}")
    finally:
        moto.terminate()
        moto.wait(timeout=10)
    print(f"done in {time.monotonic() - t0:.0f} s (one run per cell; load average "
          f"{statistics.mean(os.getloadavg()):.1f} at the end, mean of 1/5/15 min)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
