"""Plain readers of ``results/graph`` while versions are written: a symlink swap against the
store's three-slot current (docs/architecture.md, "Result versions"); write cost per version.

    python benchmarks/result_versions.py [--quick] [--versions 24] [--captures 7]

One thread polls ``xarray.open_zarr(store, group="results/graph").load()`` while the main
thread writes versions of growing length (5 + 7 k captures, ``--captures`` scales the step),
every variable of version k holding the marker k. A read is "whole" when it holds one marker and
that version's length, "mixed" when not, "failed" when it raised.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stores import CampaignStore

warnings.filterwarnings("ignore", message="Consolidated metadata")
NAMES = ("dx_mm", "dy_mm", "dz_mm", "sx_mm", "sy_mm", "sz_mm", "reproj_rms_px", "quality")


def dataset(n: int, marker: int) -> xr.Dataset:
    attrs = {"units": "mm", "long_name": "marker"}
    return xr.Dataset({v: ("capture", np.full(n, float(marker)), attrs) for v in NAMES},
                      coords={"capture": ("capture", np.arange(n), {"long_name": "capture"})})


def symlink_writer(root: str):
    zarr.open_group(root, mode="w", zarr_format=3)

    def write(n: int, k: int) -> None:
        group = f"results/graph.v{k:04d}"
        dataset(n, k).to_zarr(root, group=group, mode="w", zarr_format=3, consolidated=False)
        zarr.consolidate_metadata(root, path=group, zarr_format=3)
        tmp = os.path.join(root, "results", ".graph.new")
        if os.path.lexists(tmp):
            os.remove(tmp)
        os.symlink(f"graph.v{k:04d}", tmp)
        os.replace(tmp, os.path.join(root, "results", "graph"))   # atomic per path
    return write


def slots_writer(root: str):
    store = CampaignStore.create(root, campaign_yaml="name: bench\n")
    store.reader_grace_s = 0.3

    def write(n: int, k: int) -> None:
        store.write_results("graph", dataset(n, k))
    return write


def run(scheme: str, versions: int, step: int) -> dict:
    root = tempfile.mkdtemp(prefix=f"versions-{scheme}-") + "/s.zarr"
    write = {"symlink": symlink_writer, "slots": slots_writer}[scheme](root)
    length = {k: 5 + step * k for k in range(versions + 1)}
    write(length[0], 0)
    stop = threading.Event()
    counts = {"whole": 0, "mixed": 0, "failed": 0}
    first_error = []

    def reader() -> None:
        while not stop.is_set():
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ds = xr.open_zarr(root, group="results/graph").load()
            except Exception as exc:  # noqa: BLE001 - counted
                counts["failed"] += 1
                first_error[:] = first_error or [f"{type(exc).__name__}: {exc}"]
                continue
            got = np.unique(np.concatenate([ds[v].values for v in ds.data_vars]))
            ok = len(got) == 1 and ds.sizes["capture"] == length[int(got[0])]
            counts["whole" if ok else "mixed"] += 1

    thread = threading.Thread(target=reader)
    thread.start()
    t0 = time.perf_counter()
    for k in range(1, versions + 1):
        write(length[k], k)
    elapsed = time.perf_counter() - t0
    stop.set()
    thread.join()
    shutil.rmtree(os.path.dirname(root), ignore_errors=True)
    return {**counts, "write_s": elapsed / versions, "error": first_error[0] if first_error else ""}


def write_cost(captures: int, variables: int = 40, repeats: int = 5) -> tuple[float, float, int]:
    """Median seconds of ``write_results`` (version + current switch, no grace wait) and of
    ``read_results``, and the bytes one version adds on disk."""
    root = tempfile.mkdtemp(prefix="versions-cost-") + "/s.zarr"
    store = CampaignStore.create(root, campaign_yaml="name: bench\n")
    store.reader_grace_s = 0.0
    attrs = {"units": "mm", "long_name": "a result variable"}
    rng = np.random.default_rng(0)
    ds = xr.Dataset({f"v{i}_mm": ("capture", rng.normal(size=captures), attrs)
                     for i in range(variables)},
                    coords={"capture": ("capture", np.arange(captures), {"long_name": "capture"})})
    writes, reads = [], []
    store.write_results("graph", ds)
    before = store.disk_bytes()
    for _ in range(repeats):
        t0 = time.perf_counter()
        store.write_results("graph", ds)
        writes.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        store.read_results("graph")
        reads.append(time.perf_counter() - t0)
    added = (store.disk_bytes() - before) // repeats
    shutil.rmtree(os.path.dirname(root), ignore_errors=True)
    return float(np.median(writes)), float(np.median(reads)), int(added)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="12 versions")
    ap.add_argument("--versions", type=int)
    ap.add_argument("--captures", type=int, default=7, help="captures added per version")
    args = ap.parse_args()
    args.versions = args.versions or (12 if args.quick else 24)
    print(f"{args.versions} versions, 5 + {args.captures} k captures, {len(NAMES)} variables; "
          "a thread polling plain xarray.open_zarr(...).load()")
    print("| scheme  | reads | whole | mixed | failed | s per version (incl. grace waits) | first error |")
    print("| ---     | ---:  | ---:  | ---:  | ---:   | ---: | --- |")
    for scheme in ("symlink", "slots"):
        r = run(scheme, args.versions, args.captures)
        reads = r["whole"] + r["mixed"] + r["failed"]
        print(f"| {scheme:<7} | {reads:5d} | {r['whole']:5d} | {r['mixed']:5d} | {r['failed']:6d} | "
              f"{r['write_s']:.3f} | {r['error'][:70]} |", flush=True)
    print("\nwrite_results (a version + the current switch, no grace wait) and read_results, "
          "40 float64 variables, median of 5")
    print("| captures | write s | read s | bytes per version |")
    print("| ---: | ---: | ---: | ---: |")
    for captures in ((50, 5000) if args.quick else (50, 500, 5000, 50000)):
        w, r, b = write_cost(captures)
        print(f"| {captures:8d} | {w:7.3f} | {r:6.3f} | {b:17d} |", flush=True)


if __name__ == "__main__":
    main()
