"""The six-day long-term scenario under `hivbdm campaign serve`, start to report, no human.

Scenario ``longterm-6d`` (864 captures at 10 min, a daily temperature cycle) on the synthetic
camera, tilt and LVDT plugins: each burst shows the scenario's next capture, so a burst every
``--every`` s (default 2.5) compresses ten minutes into that. Methods graph, tilt and target; an
``alerts:`` section with one threshold rule notifying a ``json://`` webhook served here on
127.0.0.1 (notifications counted); ``schedule.batch_resolve_at`` set to a host-local minute a
little after the start, so the "nightly" batch re-solve fires during the run.

Serve runs in a subprocess with its own HIVBDM_HOME (hence its own Prefect server), through
``pipeline.cli.main(["campaign", "serve", CONFIG])`` with one change: its acquisition thread
stops after ``--captures`` bursts (``run_acquisition(captures=N)``) while serve keeps processing,
so "every capture processed" has an end (an unbounded serve acquires a new capture every
``--every`` s). Once every capture is in the current result of every method, every frame is
detected and the batch re-solve has run, serve is stopped with SIGTERM, then `hivbdm report`
runs. The table counts, from the store: frames detected once / twice / never, per method the
result versions written (batch / incremental, by the runs that wrote them; pruned ones from the
``results`` events), the current version's captures (missing, duplicated), whether each
incremental version kept the rows of the one before, the runs (``process`` events), the
notifications received and the gaps recorded; commit → result latency as in benchmarks/serve.py.

    python benchmarks/longterm_serve.py            # 120 captures (20 scenario hours), ~6 min
    python benchmarks/longterm_serve.py --quick    # 12 captures
"""

from __future__ import annotations

import argparse
import datetime as dt
import http.server
import json
import math
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.campaign._server import read_server_file
from stores import CampaignStore

SCENARIO, SEED = "longterm-6d", 0
METHODS = ["graph", "tilt", "target"]
RANGE = re.compile(r"captures (\d+)–(\d+)")
COMMIT = re.compile(r"capture (\d+): \d+ frames committed")


# ---- the campaign file ------------------------------------------------------------------------

def campaign_yaml(store: Path, every_s: float, batch_at: str, port: int, rule: dict) -> str:
    """The longterm scenario's campaign (intrinsics, ROIs, tilt mounting and sigma as
    `hivbdm simulate longterm-6d --oracle` writes them) on the synthetic plugins: this measures
    scheduling and recovery, not accuracy, and a live campaign needs intrinsics."""
    from pipeline.simulation import make_scenario

    frames, fps, tilt_hz = 2, 10.0, 20.0
    scn = make_scenario(SCENARIO, seed=SEED, frames_per_capture=frames)
    c = scn.campaign_dict(oracle=True)
    plugin = {"scenario": SCENARIO, "seed": SEED}
    camera = {**c["camera"], "plugin": "synthetic", **plugin, "burst": {"frames": frames, "fps": fps}}
    tilt = {**c["tilt"], "plugin": "synthetic-tilt", **plugin, "rate_hz": tilt_hz}
    doc = {
        "name": "longterm",
        "store": str(store),
        "camera": camera,
        "tilt": tilt,
        "lvdt": {"plugin": "synthetic-lvdt", **plugin},
        "targets": c["targets"],
        "reference_capture": 0,
        "schedule": {"every": f"{every_s:g}s", "process_every": "2min", "debounce": "1s",
                     "batch_resolve_at": batch_at},
        "processing": {**c["processing"], "methods": METHODS},
        "alerts": {"method": "graph", "repeat": None, "notify": [f"json://127.0.0.1:{port}/hook"],
                   "rules": [rule]},
    }
    return yaml.safe_dump(doc, sort_keys=False)


# ---- the webhook receiver --------------------------------------------------------------------

class Hook:
    """A local webhook: every POST body (apprise json) is kept."""

    def __init__(self):
        received = self.received = []

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                try:
                    received.append(json.loads(body))
                except ValueError:
                    received.append({"raw": body.decode(errors="replace")})
                self.send_response(200)
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()


# ---- serve ----------------------------------------------------------------------------------

def bounded_serve(config: str, captures: int) -> int:
    """`hivbdm campaign serve CONFIG` whose acquisition thread stops after ``captures`` bursts."""
    import pipeline.campaign._serve as serve_module

    acquire = serve_module.run_acquisition

    def bounded(**kwargs):
        return acquire(**{**kwargs, "captures": captures})

    serve_module.run_acquisition = bounded
    from pipeline.cli import main

    return main(["campaign", "serve", config])


class Serve:
    def __init__(self, config: Path, home: Path, captures: int):
        env = {**os.environ, "HIVBDM_HOME": str(home), "PYTHONPATH": str(ROOT)}
        env.pop("PREFECT_API_URL", None)
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--_serve", str(config), str(captures)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
        self.lines: list[tuple[float, str]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append((time.time(), line.rstrip("\n")))

    def commits(self) -> dict[int, float]:
        out = {}
        for t, line in self.lines:
            if m := COMMIT.match(line):
                out.setdefault(int(m.group(1)), t)
        return out


def flow_runs(url: str) -> list:
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    out = []
    with temporary_settings(updates={PREFECT_API_URL: url}), get_client(sync_client=True) as client:
        while len(page := client.read_flow_runs(limit=200, offset=len(out))):
            out += page
    return out


def batch_minute(lead_s: float) -> tuple[str, float]:
    """A host-local HH:MM at least ``lead_s`` from now, and its epoch time."""
    t = dt.datetime.now().astimezone() + dt.timedelta(seconds=lead_s)
    t = (t + dt.timedelta(minutes=1)).replace(second=0, microsecond=0)
    return t.strftime("%H:%M"), t.timestamp()


# ---- what the store says ---------------------------------------------------------------------

def processed(store: Path, n: int) -> bool:
    """Every capture 0..n-1 in the current result of every method, every frame detected."""
    s = CampaignStore.open(store, mode="r")
    if "camera" not in s.sections() or len(set(s.frame_index("camera").capture)) < n:
        return False
    det = s.read_detections()
    if det is None or not np.isin(np.arange(len(s.frame_index("camera"))), det.frame).all():
        return False
    for m in METHODS:
        ds = s.read_results(m)
        if ds is None or not np.isin(np.arange(n), ds["capture"].values).all():
            return False
    return True


def version_written(message: str, method: str) -> tuple[str, str] | None:
    """(version, kind) a completed run's event message says it wrote for ``method``."""
    m = re.search(rf"(?:^|; ){re.escape(method)}: [^\[;]*\[version (v\d+)[^\]]*\] \((\w+):", message)
    return (m.group(1), m.group(2)) if m else None


def account(store: Path) -> dict:
    s = CampaignStore.open(store, mode="r")
    index = s.frame_index("camera")
    n_frames = len(index)
    captures = np.unique(index.capture)
    det = s.read_detections()
    frames = det.frame if det is not None else np.zeros(0, np.int64)
    counts = np.bincount(frames, minlength=n_frames)[:n_frames] if len(frames) else np.zeros(n_frames, int)
    out = {"captures": len(captures), "frames": n_frames,
           "detected_once": int(np.sum(counts == 1)), "detected_twice": int(np.sum(counts >= 2)),
           "detected_never": int(np.sum(counts == 0)),
           "detections_outside": int(np.sum(frames >= n_frames))}
    runs = s.events("process")
    out["runs"] = {k: sum(e["kind"] == k for e in runs) for k in ("completed", "failed", "crashed")}
    out["runs"]["wrote"] = sum(e["kind"] == "completed" and "[version " in e["message"] for e in runs)
    pruned_msgs = [e["message"] for e in s.events("results", "pruned")]
    gaps = s.events("acquisition", "gap")
    out["gaps"] = len(gaps)
    out["gap_messages"] = [e["message"] for e in gaps]
    out["methods"] = {}
    for m in METHODS:
        written = {}
        for e in runs:
            if e["kind"] == "completed" and (vk := version_written(e["message"], m)):
                written.setdefault(vk[0], []).append(vk[1])
        present = {v["version"]: v for v in s.result_versions(m)}
        pruned = set()
        for msg in pruned_msgs:
            if msg.startswith(f"{m}: pruned"):
                pruned |= set(re.findall(r"v\d{4}", msg.split("(keep_versions")[0]))
        all_ids = sorted(set(written) | set(present) | pruned)
        top = max((int(v[1:]) for v in all_ids), default=0)
        expected = {f"v{i:04d}" for i in range(1, top + 1)}
        kinds = [k for ks in written.values() for k in ks]
        current = s.current_version(m)
        ds = s.read_results(m)
        cur = ds["capture"].values if ds is not None else np.zeros(0, np.int64)
        out["methods"][m] = {
            "batch": kinds.count("batch"), "incremental": kinds.count("incremental"),
            "written": len(written), "present": len(present), "pruned": len(pruned),
            # a version no run claims, a run claim twice, a version neither present nor pruned,
            # an id skipped
            "unaccounted": len(set(present) - set(written)) + sum(len(k) > 1 for k in written.values())
            + len(set(written) - set(present) - pruned) + len(expected - set(all_ids)),
            "current": current, "current_captures": len(np.unique(cur)),
            "missing": int(np.sum(~np.isin(captures, cur))),
            "duplicated": int(len(cur) - len(np.unique(cur))),
            "rows_changed": rows_changed(s, m, sorted(present)),
        }
    return out


def episodes(store: Path, rule: dict) -> int:
    """Runs of ``consecutive`` or more captures beyond the rule's limit in the final current
    result of the watched method (what a rule evaluated capture by capture would raise)."""
    ds = CampaignStore.open(store, mode="r").read_results("graph")
    if ds is None:
        return 0
    var = ds[f"{rule['axis']}_mm"]
    if "target" in var.dims:
        var = var.sel(target=rule["target"])
    beyond = np.abs(var.values) > rule["abs_above_mm"]
    count, run_len = 0, 0
    for b in beyond:
        run_len = run_len + 1 if b else 0
        count += run_len == rule["consecutive"]
    return count


def rows_changed(s, method: str, versions: list[str]) -> int:
    """Incremental versions (still stored) whose earlier rows differ from the version before
    (an incremental run appends; a batch re-solve may change history)."""
    bad, prev = 0, None
    for v in versions:
        ds = s.read_results(method, v)
        if prev is not None and ds.attrs.get("kind") == "incremental":
            common = np.intersect1d(prev["capture"].values, ds["capture"].values)
            kept = prev["capture"].values[np.isin(prev["capture"].values, common)]
            if len(kept) < len(prev["capture"]):
                bad += 1                       # a capture of the previous version dropped
            else:
                for var in (k for k in ds.data_vars if k.endswith("_mm") and k in prev):
                    a = prev[var].sel(capture=common).values
                    b = ds[var].sel(capture=common).values
                    if not np.allclose(a, b, equal_nan=True, rtol=0, atol=1e-9):
                        bad += 1
                        break
        prev = ds
    return bad


# ---- the run --------------------------------------------------------------------------------

def run(work: Path, captures: int, every_s: float, batch_lead_s: float, rule: dict,
        timeout_s: float) -> dict:
    home, store = work / "home", work / "longterm.zarr"
    hook = Hook()
    batch_at, batch_t = batch_minute(batch_lead_s)
    cfg = work / "longterm.yaml"
    cfg.write_text(campaign_yaml(store, every_s, batch_at, hook.port, rule))
    t0 = time.time()
    serve = Serve(cfg, home, captures)
    deadline = time.monotonic() + timeout_s
    url, done, runs = None, False, []
    while time.monotonic() < deadline and serve.proc.poll() is None:
        time.sleep(2)
        url = url or (read_server_file(home / "prefect") or {}).get("url")
        if len(serve.commits()) < captures or not store.exists():
            continue
        try:
            ok = processed(store, captures)
        except Exception:            # noqa: BLE001 - a store being written; look again
            ok = False
        if ok and url:
            runs = flow_runs(url)
            batch_done = any(r.parameters.get("mode") == "batch" and r.state
                             and r.state.is_final() for r in runs)
            if batch_done or time.time() > batch_t + 120:
                done = True
                break
    runs = flow_runs(url) if url else []
    serve.proc.send_signal(signal.SIGTERM)
    try:
        rc = serve.proc.wait(timeout=90)
    except subprocess.TimeoutExpired:
        serve.proc.kill()
        rc = serve.proc.wait()
    t_stop = time.time()
    (work / "serve.log").write_text("".join(f"{t:.3f} {x}\n" for t, x in serve.lines))
    report_dir = work / "report"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HIVBDM_HOME": str(home)}
    rep = subprocess.run([sys.executable, "-m", "pipeline.cli", "report", "--store", str(store),
                          "--out", str(report_dir)], check=False, capture_output=True, text=True, env=env, cwd=ROOT)
    t_end = time.time()
    hook.close()
    if not done:
        print("serve output:\n" + "\n".join(x for _, x in serve.lines[-60:]), file=sys.stderr)
    out = account(store)
    out.update(done=done, serve_rc=rc, report_rc=rep.returncode,
               report_err=rep.stderr.strip()[-500:],
               report_pngs=len(list(report_dir.glob("*.png"))),
               serve_report=(store.with_name(f"{store.stem}-report") / "index.html").exists(),
               wall_s=t_end - t0, serve_s=t_stop - t0, batch_at=batch_at,
               notifications=len(hook.received), episodes=episodes(store, rule),
               rule=f"|{rule['axis']}| > {rule['abs_above_mm']:g} mm on {rule['consecutive']} in a row",
               notification_titles=[n.get("title", "") for n in hook.received])
    states: dict[str, int] = {}
    for r in (r for r in runs if r.expected_start_time and r.expected_start_time.timestamp() <= t_stop):
        name = r.state.type.value if r.state else "?"
        states[name] = states.get(name, 0) + 1
    out["prefect_runs"] = states
    out["batch_runs"] = sum(r.parameters.get("mode") == "batch" and r.state is not None
                            and r.state.is_final() for r in runs)
    commits = serve.commits()
    ends = []
    for r in runs:
        if (m := RANGE.search(r.name)) and r.state and r.state.type.value == "COMPLETED" and r.end_time:
            ends.append((int(m.group(1)), int(m.group(2)), r.end_time.timestamp()))
    lat = [min(t for a, b, t in ends if a <= c <= b) - commits[c] for c in range(captures)
           if c in commits and any(a <= c <= b for a, b, _ in ends)]
    out["latency"] = {"n": len(lat), "median": statistics.median(lat) if lat else math.nan,
                      "p95": float(np.percentile(lat, 95)) if lat else math.nan}
    out["serve_tail"] = [x for _, x in serve.lines if x.startswith(("warning", "alert", "gap", "error"))]
    return out


def _slash(*parts) -> str:
    return " / ".join(str(p) for p in parts)


def print_table(r: dict, captures: int, every_s: float) -> None:
    print(f"\nlongterm-6d under campaign serve: {captures} captures, a burst of 2 frames every "
          f"{every_s:g} s (= 10 scenario minutes), methods {', '.join(METHODS)}, "
          f"batch re-solve at {r['batch_at']} host-local")
    lat, runs = r["latency"], r["runs"]
    rows = [
        ("captures acquired", r["captures"]),
        ("frames", r["frames"]),
        ("frames detected once / twice / never",
         _slash(r["detected_once"], r["detected_twice"], r["detected_never"])),
    ]
    for m, v in r["methods"].items():
        rows += [
            (f"{m}: versions written (batch / incremental)",
             f"{v['written']} ({_slash(v['batch'], v['incremental'])})"),
            (f"{m}: versions stored / pruned / unaccounted",
             _slash(v["present"], v["pruned"], v["unaccounted"])),
            (f"{m}: current {v['current']}: captures / missing / duplicated",
             _slash(v["current_captures"], v["missing"], v["duplicated"])),
            (f"{m}: incremental versions that changed earlier rows", v["rows_changed"]),
        ]
    titles = f" ({', '.join(r['notification_titles'])})" if r["notification_titles"] else ""
    rows += [
        ("runs completed (wrote versions) / failed / crashed",
         _slash(f"{runs['completed']} ({runs['wrote']})", runs["failed"], runs["crashed"])),
        ("flow runs due by the stop, by state (Prefect)",
         ", ".join(f"{k} {n}" for k, n in sorted(r["prefect_runs"].items()))),
        ("batch re-solve runs (nightly cron)", r["batch_runs"]),
        (f"alert {r['rule']}: notifications", f"{r['notifications']}{titles}"),
        ("  episodes in the final graph result", r["episodes"]),
        ("gaps recorded", r["gaps"]),
        ("commit → result median / p95",
         f"{lat['median']:.1f} s / {lat['p95']:.1f} s ({lat['n']} captures)"),
        ("wall time start → report", f"{r['wall_s']:.0f} s (serve {r['serve_s']:.0f} s)"),
        ("serve's own report / hivbdm report",
         _slash("yes" if r["serve_report"] else "no", f"exit {r['report_rc']}, {r['report_pngs']} PNGs")),
    ]
    width = max(len(a) for a, _ in rows)
    for a, b in rows:
        print(f"{a:<{width}}  {b}")
    for line in r["serve_tail"]:
        print(f"  serve: {line}")
    for msg in r["gap_messages"]:
        print(f"  gap: {msg}")
    if r["report_rc"]:
        print(f"  report: {r['report_err']}")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_serve"]:
        return bounded_serve(argv[1], int(argv[2]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--captures", type=int)
    ap.add_argument("--every", type=float, default=2.5, help="seconds between bursts")
    ap.add_argument("--axis", default="dx", help="alert rule: this axis of graph's moving target")
    ap.add_argument("--limit", type=float, default=0.2,
                    help="alert rule: |axis| above this (mm) on 3 captures in a row")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    args = ap.parse_args(argv)
    captures = args.captures or (12 if args.quick else 120)
    rule = {"name": f"{args.axis}-limit", "kind": "threshold", "target": "moving",
            "axis": args.axis, "abs_above_mm": args.limit, "consecutive": 3}
    # the cron minute: mid-acquisition for a long run, after it (waited for) for a short one
    lead_s = max(60.0, min(150.0, captures * args.every / 2))
    timeout_s = captures * args.every * 4 + 600
    tmp = tempfile.mkdtemp(prefix="hivbdm-longterm-") if args.keep else None
    with tempfile.TemporaryDirectory(prefix="hivbdm-longterm-") if tmp is None else _Keep(tmp) as work:
        result = run(Path(work), captures, args.every, lead_s, rule, timeout_s)
        print_table(result, captures, args.every)
        if tmp:
            print(f"kept {tmp}")
    bad = (not result["done"] or result["detected_twice"] or result["detected_never"]
           or result["report_rc"] or not result["serve_report"]
           or result["runs"]["failed"] or result["runs"]["crashed"]
           or any(v["missing"] or v["duplicated"] or v["unaccounted"] or v["rows_changed"]
                  for v in result["methods"].values()))
    return 1 if bad else 0


class _Keep:
    def __init__(self, path):
        self.path = path

    def __enter__(self):
        return self.path

    def __exit__(self, *exc):
        return False


if __name__ == "__main__":
    sys.exit(main())
