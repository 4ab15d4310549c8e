"""Crash soak: `kill -9` at random moments during acquisition, import and processing.

Each phase runs the real command in a subprocess (`hivbdm acquire` with the in-process
synthetic camera, tilt and LVDT; `hivbdm import` of a small simulated archive;
`hivbdm process --method tilt`), SIGKILLs it at a random moment, and restarts it. After every
kill, before the restart, every group of the store is read with plain
`xarray.open_zarr(store, group=...)` (no hivbdm code) and its committed rows are snapshotted
(a key per row: time for series, (time, capture) for frames, frame for detections, capture for
results, (time, section, kind, message) for events; and a hash of the row's values, pixels
included). Every row seen committed must still be there, unchanged, after the next
restart + kill; a key seen twice in a group is a duplicate. Import and processing are rerun
until they finish by themselves, then the store is compared with a clean run's.

One table per phase, one line per group: kills, rows committed at the end, rows lost,
changed, duplicates, unreadable opens (all must be 0: the exit code is 1 otherwise), the
largest loss of not-yet-committed data (acquisition: kill time minus the newest committed
row's time; import/processing: kill time minus the group's last commit record) and the time
to resume (restart to the first new committed row), median and max.

    python benchmarks/soak.py            # 20+ kills per phase
    python benchmarks/soak.py --quick    # 3 kills per phase, 4 captures x 2 frames (the test)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH"))
                                                   if p),
       "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_LOGGING_LEVEL": "WARNING"}
RESULT_TOL = 1e-9

ACQ_YAML = """\
name: soak
store: {store}
camera:
  plugin: synthetic
  scenario: table4-x
  width: 2592
  height: 2048
  intrinsics: {{fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}}
  burst: {{frames: 2, fps: 10}}
tilt: {{plugin: synthetic-tilt, scenario: table4-x, rate_hz: 50}}
lvdt: {{plugin: synthetic-lvdt, scenario: table4-x, rate_hz: 20}}
targets:
  moving:     {{cols: 5, rows: 4, square_mm: 31.75, roi: [660, 846, 1096, 1234]}}
  stationary: {{cols: 5, rows: 4, square_mm: 31.75, roi: [1549, 782, 1928, 1170]}}
schedule: {{every: 1s}}
processing: {{methods: [tilt]}}
"""


def hivbdm(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def run_hivbdm(*args: str) -> None:
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, check=False, timeout=600)
    if done.returncode:
        raise SystemExit(f"hivbdm {' '.join(args)} failed:\n{done.stderr}")


# --- the store as a plain reader sees it ------------------------------------------------------

def groups(store: Path) -> list[str]:
    """Every data group present: raw/<section>, detections, events, results/<method>."""
    out = []
    for parent in ("raw", "results"):
        if (store / parent).is_dir():
            out += sorted(f"{parent}/{p.name}" for p in (store / parent).iterdir()
                          if (p / "zarr.json").exists())
    out += [g for g in ("detections", "events") if (store / g / "zarr.json").exists()]
    return out


def commit_state(store: Path) -> dict[str, tuple[int, float]]:
    """(committed rows, commit record mtime) per appendable group, from its zarr.json."""
    out = {}
    for g in groups(store):
        path = store / g / "zarr.json"
        try:
            meta = json.loads(path.read_text())
            attrs = meta.get("attributes", {})
            if "committed" in attrs:
                rows = int(attrs["committed"])
            else:                                       # results: rows from consolidated metadata
                arrays = meta.get("consolidated_metadata", {}).get("metadata", {})
                rows = max((a.get("shape", [0])[0] for a in arrays.values() if a.get("shape")),
                           default=0)
            out[g] = (rows, path.stat().st_mtime)
        except (OSError, ValueError):
            continue                                    # being replaced right now
    return out


def _time_us(values: np.ndarray) -> np.ndarray:
    if np.issubdtype(values.dtype, np.datetime64):
        return values.astype("datetime64[us]").astype(np.int64)
    return values.astype(np.int64)


def snapshot(store: Path) -> tuple[dict[str, dict], dict[str, int], int]:
    """Rows per group {key: [hash or values]} (a list: duplicates kept), unreadable groups."""
    import xarray as xr

    rows: dict[str, dict] = {}
    failed: dict[str, int] = {}
    for g in groups(store):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ds = xr.open_zarr(store, group=g)
            attrs = json.loads((store / g / "zarr.json").read_text()).get("attributes", {})
            if "committed" not in attrs and not ds.data_vars:
                continue                                # a group being created: empty, as it should
            got = _rows(g, ds)                          # (an empty group has no row variables)
            if "committed" not in attrs:                # results/<method> while it is written
                failed.setdefault("uncommitted", {})[g] = sum(map(len, got.values()))
                print(f"  FINDING: plain xarray.open_zarr(group={g!r}) opens an uncommitted group "
                      f"({failed['uncommitted'][g]} rows, no commit record)", flush=True)
                continue
            rows[g] = got
        except Exception as exc:                        # noqa: BLE001 - any failure is a finding
            failed[g] = failed.get(g, 0) + 1
            print(f"  unreadable {g}: {type(exc).__name__}: {exc}", flush=True)
    return rows, failed, 0


def _rows(g: str, ds) -> dict:
    dim = {"raw/camera": "frame", "detections": "frame", "events": "event"}.get(g)
    if g.startswith("results/"):
        dim = "capture"
    dim = dim or "time"
    n = ds.sizes.get(dim, 0)
    small = {k: v.values for k, v in ds.variables.items()
             if v.dims and v.dims[0] == dim and k != "frames"}
    if g == "raw/camera":
        keys = list(zip(_time_us(small["time"]).tolist(), small["capture"].tolist(), strict=True))
    elif g == "detections":
        keys = small["frame"].tolist()
    elif g == "events":
        keys = list(zip(_time_us(small["time"]).tolist(), small["section"].tolist(),
                        small["kind"].tolist(), small["message"].tolist(), strict=True))
    elif dim == "capture":
        keys = small["capture"].tolist()
    else:
        keys = _time_us(small["time"]).tolist()
    out: dict = {}
    for i, key in enumerate(keys):
        if dim == "capture":                            # compared within RESULT_TOL
            value = tuple(np.asarray(small[k][i], np.float64).ravel() for k in sorted(small))
        else:
            h = hashlib.blake2b(digest_size=16)
            for k in sorted(small):
                h.update(np.ascontiguousarray(small[k][i]).tobytes()
                         if small[k].dtype.kind not in "OUT" else str(small[k][i]).encode())
            if g == "raw/camera":
                h.update(np.ascontiguousarray(ds["frames"][i].values).tobytes())
            value = h.hexdigest()
        out.setdefault(key, []).append(value)
    assert sum(map(len, out.values())) == n
    return out


def _same(a, b) -> bool:
    if isinstance(a, str):
        return a == b
    return len(a) == len(b) and all(x.shape == y.shape and np.allclose(x, y, rtol=0, atol=RESULT_TOL,
                                                                       equal_nan=True)
                                    for x, y in zip(a, b, strict=True))


class Tally:
    """Per-group counts of one phase."""

    def __init__(self, phase: str):
        self.phase, self.kills, self.errors = phase, 0, 0
        self.t0 = time.monotonic()
        self.g: dict[str, dict] = {}
        self.work_lost_s: list[float] = []

    def group(self, g: str) -> dict:
        return self.g.setdefault(g, {"rows": 0, "lost": 0, "changed": 0, "dup": 0,
                                     "unreadable": 0, "uncommitted": 0, "loss_s": [],
                                     "resume_s": []})

    def check(self, before: dict, after: dict, failed: dict) -> dict:
        """Count what ``after`` lost or changed of ``before``; return the new reference."""
        for g, n in failed.pop("uncommitted", {}).items():
            self.group(g)["uncommitted"] += 1
        for g, n in failed.items():
            self.group(g)["unreadable"] += n
        ref = dict(before)
        for g, rows in after.items():
            t = self.group(g)
            t["rows"] = sum(map(len, rows.values()))
            t["dup"] = max(t["dup"], sum(len(v) - 1 for v in rows.values()))
            old = before.get(g, {})
            for key, vals in old.items():
                if key not in rows:
                    t["lost"] += 1
                    print(f"  LOST {g} {key}", flush=True)
                elif not _same(vals[0], rows[key][0]):
                    t["changed"] += 1
                    print(f"  CHANGED {g} {key}", flush=True)
            ref[g] = rows
        for g, rows in before.items():
            if g not in after and g not in failed:     # a whole group vanished
                self.group(g)["lost"] += sum(map(len, rows.values()))
                print(f"  LOST group {g}", flush=True)
        return ref

    def compare_clean(self, final: dict, clean: dict, names: list[str]) -> None:
        """Final store against a clean run's: missing rows are lost, differing ones changed,
        extra ones duplicates (a row "vs clean")."""
        t = self.g.setdefault("(vs clean)", {"rows": 0, "lost": 0, "changed": 0, "dup": 0,
                                             "unreadable": 0, "uncommitted": 0, "loss_s": [],
                                     "resume_s": []})
        for g in names:
            mine, ref = final.get(g, {}), clean.get(g, {})
            t["rows"] += sum(map(len, mine.values()))
            for key, vals in ref.items():
                if key not in mine:
                    t["lost"] += 1
                    print(f"  vs clean: missing {g} {key}", flush=True)
                elif not _same(vals[0], mine[key][0]):
                    t["changed"] += 1
                    print(f"  vs clean: differs {g} {key}", flush=True)
            extra = sum(len(v) for k, v in mine.items() if k not in ref)
            if extra:
                print(f"  vs clean: {extra} extra rows in {g}", flush=True)
            t["dup"] += extra

    def bad(self) -> int:
        return self.errors + sum(t["lost"] + t["changed"] + t["dup"] + t["unreadable"]
                                 for t in self.g.values())

    def print(self) -> None:
        def stat(xs, f):
            return f"{f(xs):.2f}" if xs else "-"

        wl = f"{max(self.work_lost_s):.2f}" if self.work_lost_s else "-"
        print(f"\n{self.phase}: {self.kills} kills, {self.errors} failed runs, "
              f"work since last commit at a kill: max {wl} s; {time.monotonic() - self.t0:.0f} s")
        print(f"| {'group':<14} | kills | rows | lost | changed | duplicates | unreadable | "
              f"uncommitted seen | max loss s | resume median s | resume max s |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for g in sorted(self.g):
            t = self.g[g]
            print(f"| {g:<14} | {self.kills:5d} | {t['rows']:4d} | {t['lost']:4d} | {t['changed']:7d} | "
                  f"{t['dup']:10d} | {t['unreadable']:10d} | {t['uncommitted']:16d} | {stat(t['loss_s'], max):>10} | "
                  f"{stat(t['resume_s'], statistics.median):>15} | {stat(t['resume_s'], max):>12} |",
                  flush=True)


# --- one run: start, watch for commits, kill ---------------------------------------------------

def run_and_kill(args: list[str], store: Path, tally: Tally, kill_after_s: float | None,
                 wait_resume: bool | str, timeout_s: float = 120) -> tuple[bool, dict, float]:
    """Start ``hivbdm ARGS``; kill it ``kill_after_s`` after the first new commit (wait_resume;
    a group name: that group's first new commit) or after the start. Return (killed, commit
    state at the kill, kill time)."""
    before = commit_state(store)
    started = time.time()
    proc = hivbdm(*args)
    t0 = time.monotonic()
    resumed: set[str] = set()
    first_resume = None
    deadline = t0 + timeout_s
    while True:
        now = time.monotonic()
        state = commit_state(store)
        for g, (rows, _) in state.items():
            if g not in resumed and rows > before.get(g, (0, 0))[0]:
                resumed.add(g)
                tally.group(g)["resume_s"].append(now - t0)
                if first_resume is None and (wait_resume is True or wait_resume == g):
                    first_resume = now
        if proc.poll() is not None:
            err = proc.stderr.read()
            proc.stderr.close()
            if proc.returncode:
                tally.errors += 1
                print(f"  run failed (exit {proc.returncode}): {err.strip()[-500:]}", flush=True)
            return False, state, time.time()
        start = first_resume if wait_resume else t0
        if kill_after_s is not None and start is not None and now >= start + kill_after_s:
            break
        if now > deadline:
            tally.errors += 1
            print(f"  no progress in {timeout_s:.0f} s; killing", flush=True)
            break
        time.sleep(0.01)
    state = commit_state(store)                         # the last commits before the kill
    proc.send_signal(signal.SIGKILL)
    kill_wall = time.time()
    proc.wait(timeout=10)
    proc.stderr.close()
    tally.kills += 1
    after = commit_state(store)
    for g, (rows, _) in after.items():                  # a commit in the kill's last instant
        if rows != state.get(g, (None,))[0]:
            state[g] = (rows, after[g][1])
    newest = max([started, *(m for _, m in state.values())])
    tally.work_lost_s.append(max(0.0, kill_wall - newest))
    return True, {g: (r, max(m, started)) for g, (r, m) in state.items()}, kill_wall


# --- the phases --------------------------------------------------------------------------------

def acquisition(work: Path, kills: int, rng: random.Random) -> Tally:
    tally = Tally("acquisition (hivbdm acquire: synthetic camera 2 frames/s, tilt 50 Hz, LVDT 20 Hz)")
    store = work / "acq.zarr"
    config = work / "acq.yaml"
    config.write_text(ACQ_YAML.format(store=store))
    ref: dict = {}
    while tally.kills < kills:
        early = rng.random() < 0.25                     # some kills while starting/recovering
        delay = rng.uniform(0.0, 2.5)
        wait: bool | str = not early
        if tally.kills == kills - 1 and not ref.get("raw/camera"):
            wait = "raw/camera"                         # a loaded machine: at least one burst in
        started_us = int(time.time() * 1e6)
        killed, _, kill_wall = run_and_kill(["acquire", str(config), "--store", str(store)], store,
                                            tally, delay, wait_resume=wait)
        if not killed:
            continue
        rows, failed, _ = snapshot(store)
        kill_us = int(kill_wall * 1e6)
        for g, r in rows.items():
            if g.startswith("raw/") and r:
                last = max(k[0] if isinstance(k, tuple) else k for k in r)
                last = max(last, started_us)        # nothing arrived before this run started
                tally.group(g)["loss_s"].append(max(0.0, (kill_us - last) / 1e6))
        ref = tally.check(ref, rows, failed)
    return tally


def _loss_from_commits(tally: Tally, state: dict, kill_wall: float, active: set[str]) -> None:
    for g, (_, mtime) in state.items():
        if g in active:
            tally.group(g)["loss_s"].append(max(0.0, kill_wall - mtime))


def rerun_phase(tally: Tally, args_of, fresh, kills: int, rng: random.Random, clean: dict,
                compare: list[str], kill_range: tuple[float, float]) -> Tally:
    """Kill ``args_of(store)`` at random moments and rerun it until it finishes by itself;
    then compare with ``clean`` and start over on a fresh store until ``kills`` kills."""
    n = 0
    while tally.kills < kills:
        n += 1
        store = fresh(n)
        ref: dict = {}
        while True:
            complete = {g for g, rows in clean.items()
                        if sum(map(len, ref.get(g, {}).values())) >= sum(map(len, rows.values()))}
            delay = rng.uniform(*kill_range) if tally.kills < kills else None
            t_run = time.monotonic()
            killed, state, kill_wall = run_and_kill(args_of(store), store, tally, delay,
                                                    wait_resume=False)
            if not killed and delay is not None:       # it finished first: the machine is faster
                hi = 0.9 * (time.monotonic() - t_run)  # than the clean run said; kill sooner
                kill_range = (min(kill_range[0], 0.6 * hi), min(kill_range[1], hi))
            rows, failed, _ = snapshot(store)
            if killed:
                _loss_from_commits(tally, state, kill_wall, set(clean) - complete)
            ref = tally.check(ref, rows, failed)
            if not killed:
                break
        tally.compare_clean(ref, clean, compare)
        shutil.rmtree(store, ignore_errors=True)
    return tally


ARCHIVE = {"captures": 6, "frames": 3}            # --quick: QUICK_ARCHIVE
QUICK_ARCHIVE = {"captures": 4, "frames": 2}


def clean_runs(work: Path, size: dict[str, int]) -> dict[str, float]:
    """The archive, a clean import and a clean processing of it (durations in s)."""
    archive = work / "archive"
    # --oracle: a crash soak, not a calibration test; the same archive as before issue 10
    run_hivbdm("simulate", "table4-x", "--captures", str(size["captures"]), "--frames",
               str(size["frames"]), "--oracle", "--out", str(archive))
    t0 = time.monotonic()
    run_hivbdm("import", str(archive), "--store", str(work / "import-clean.zarr"))
    t1 = time.monotonic()
    shutil.copytree(work / "import-clean.zarr", work / "process-clean.zarr")
    t2 = time.monotonic()
    run_hivbdm("process", "--store", str(work / "process-clean.zarr"), "--method", "tilt")
    return {"import": t1 - t0, "process": time.monotonic() - t2}


def import_phase(work: Path, kills: int, rng: random.Random, t_clean: float,
                 size: dict[str, int]) -> Tally:
    archive = work / "archive"
    clean_store = work / "import-clean.zarr"
    clean, _, _ = snapshot(clean_store)
    tally = Tally(f"import (hivbdm import: {size['captures']} captures x {size['frames']} frames, "
                  f"tilt, LVDT; clean run {t_clean:.1f} s)")
    compare = [g for g in clean if g.startswith("raw/")]
    return rerun_phase(tally, lambda s: ["import", str(archive), "--store", str(s)],
                       lambda n: work / f"import-{n}.zarr", kills, rng, clean, compare,
                       (0.3, t_clean))


def process_phase(work: Path, kills: int, rng: random.Random, t_clean: float,
                  kill_range: tuple[float, float]) -> Tally:
    imported = work / "import-clean.zarr"
    clean_store = work / "process-clean.zarr"
    clean, _, _ = snapshot(clean_store)
    clean = {g: r for g, r in clean.items() if g in ("detections", "results/tilt")}
    tally = Tally(f"processing (hivbdm process --method tilt; clean run {t_clean:.1f} s)")

    def fresh(n: int) -> Path:
        path = work / f"process-{n}.zarr"
        shutil.copytree(imported, path)
        return path

    return rerun_phase(tally, lambda s: ["process", "--store", str(s), "--method", "tilt"], fresh,
                       kills, rng, clean, ["detections", "results/tilt"], kill_range)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="3 kills per phase, a 4 x 2 archive (the test)")
    p.add_argument("--kills", type=int, help="kills per phase (default 20, quick 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phases", default="acquisition,import,processing")
    args = p.parse_args(argv)
    kills = args.kills or (3 if args.quick else 20)
    rng = random.Random(args.seed)
    phases = args.phases.split(",")
    t0 = time.monotonic()
    tallies = []
    with tempfile.TemporaryDirectory(prefix="hivbdm-soak-") as tmp:
        work = Path(tmp)
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1) as pool:
            size = QUICK_ARCHIVE if args.quick else ARCHIVE
            clean = pool.submit(clean_runs, work, size)   # meanwhile, the acquisition soak
            if "acquisition" in phases:
                tallies.append(acquisition(work, kills, rng))
                tallies[-1].print()
            t_clean = clean.result()
        if "import" in phases:
            imp = import_phase(work, kills, rng, t_clean["import"], size)
            tallies.append(imp)
            imp.print()
        if "processing" in phases:
            t = t_clean["process"]                     # quick: kills while the flow works
            tallies.append(process_phase(work, kills, rng, t, (0.6 * t, 0.9 * t) if args.quick
                                         else (1.0, t)))
            tallies[-1].print()
    bad = sum(t.bad() for t in tallies)
    seen = sum(g["uncommitted"] for t in tallies for g in t.g.values())
    if seen:
        print(f"\nFINDING: {seen} times a plain xarray.open_zarr opened a results group before its "
              f"commit record (a kill during write_results): not counted as lost/changed")
    print(f"\nsoak: {sum(t.kills for t in tallies)} kills in {time.monotonic() - t0:.0f} s; "
          f"{'OK: nothing lost, changed, duplicated or unreadable' if not bad else f'{bad} FAILURES'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
