"""`hivbdm campaign serve` under load: commit → result latency and random SIGKILLs.

Runs the real command in a subprocess on the synthetic plugins (bursts of 2 frames every
``--every`` s, processing on each capture's event with a 1 s debounce, the catch-up interval
at 1 h so only events start runs, method ``target``), with its own Prefect server under a
temporary HIVBDM_HOME.

Latency, once per flow-run process (the preloaded forkserver serve uses, then Prefect's cold
``spawn`` for comparison): serve's "capture C: … committed" line (read as it is printed) to the end time
Prefect recorded for the first completed run whose name covers C ("campaign: captures A–B"):
median, p95 and max over ``--captures`` captures.

Kills: ``--kills`` times, SIGKILL serve at a random moment 3–20 s after it printed its
"serving" line, then count what outlived it 30 s later (its Prefect server, its flow-run
processes); a last serve then runs until every capture is processed and stops with SIGTERM.
Then: runs still PENDING/RUNNING (PENDING-forever), frames detected twice or never (the
store's detections against its frames), crashed runs recorded by the restarts.

    python benchmarks/serve.py            # 20 captures, 10 kills
    python benchmarks/serve.py --quick    # 8 captures, 2 kills
    python benchmarks/serve.py --kills 0  # latency only
"""

from __future__ import annotations

import argparse
import os
import random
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.campaign._server import is_prefect_server, read_server_file
from stores import CampaignStore

CONFIG = """\
name: bench
store: {store}
camera:
  plugin: synthetic
  scenario: table4-y
  width: 2592
  height: 2048
  intrinsics: {{fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}}
  burst: {{frames: 2, fps: 10}}
tilt: {{plugin: synthetic-tilt, scenario: table4-y, rate_hz: 20}}
lvdt: {{plugin: synthetic-lvdt, scenario: table4-y}}
targets:
  moving:     {{cols: 5, rows: 4, square_mm: 31.75, roi: [660, 846, 1096, 1234]}}
  stationary: {{cols: 5, rows: 4, square_mm: 31.75, roi: [1549, 782, 1928, 1170]}}
schedule: {{every: {every}s, process_every: 1h, debounce: 1s, batch_resolve_at: null}}
processing: {{methods: [target]}}
"""
RANGE = re.compile(r"captures (\d+)–(\d+)")


class Serve:
    def __init__(self, config: Path, home: Path, extra_env: dict | None = None):
        env = {**os.environ, "HIVBDM_HOME": str(home), "PYTHONPATH": str(ROOT), **(extra_env or {})}
        env.pop("PREFECT_API_URL", None)
        self.proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "campaign", "serve",
                                      str(config)], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
        self.lines: list[tuple[float, str]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append((time.time(), line.rstrip("\n")))

    def wait_for(self, pattern: str, timeout_s: float) -> float | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.proc.poll() is None:
            for t, line in list(self.lines):
                if re.search(pattern, line):
                    return t
            time.sleep(0.2)
        return None

    def commits(self) -> dict[int, float]:
        out = {}
        for t, line in self.lines:
            if m := re.match(r"capture (\d+): \d+ frames committed", line):
                out.setdefault(int(m.group(1)), t)
        return out


def _client(url):
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    class _C:
        def __enter__(self):
            self.ts = temporary_settings(updates={PREFECT_API_URL: url})
            self.ts.__enter__()
            self.c = get_client(sync_client=True).__enter__()
            return self.c

        def __exit__(self, *exc):
            self.c.__exit__(*exc)
            self.ts.__exit__(*exc)
    return _C()


def flow_runs(url: str) -> list:
    with _client(url) as client:
        return client.read_flow_runs(limit=200)


def run_ends(url: str) -> list[tuple[int, int, float]]:
    """(first, last capture, end time s) of completed runs."""
    out = []
    for run in flow_runs(url):
        m = RANGE.search(run.name)
        if m and run.state and run.state.type.value == "COMPLETED" and run.end_time:
            out.append((int(m.group(1)), int(m.group(2)), run.end_time.timestamp()))
    return out


def orphans(home: Path, killed_pid: int) -> int:
    """Processes still alive that the killed serve started: its server, its flow runs."""
    n = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            environ = Path(f"/proc/{entry}/environ").read_bytes()
        except OSError:
            continue
        server = is_prefect_server(int(entry)) and f"PREFECT_HOME={home}/prefect".encode() in environ
        flow_run = f"HIVBDM_SERVE_PID={killed_pid}\0".encode() in environ
        n += server or flow_run
    return n


def _ready(t0: float, queue) -> None:
    """A flow run's first need: the processing stack imported (what a run's process pays)."""
    import pipeline.processing.flows  # noqa: F401

    queue.put(time.time() - t0)


def process_start(repeats: int) -> dict[str, float]:
    """Median seconds from starting a process to the processing stack imported in it, for a
    cold ``spawn`` (Prefect's) and a fork of the preloaded forkserver (serve's)."""
    import multiprocessing

    from pipeline.campaign._warm import PRELOAD

    out = {}
    for method in ("spawn", "forkserver"):
        ctx = multiprocessing.get_context(method)
        if method == "forkserver":
            ctx.set_forkserver_preload(PRELOAD)
        queue, times = ctx.Queue(), []
        for k in range(repeats + (method == "forkserver")):    # forkserver: first one warms it
            proc = ctx.Process(target=_ready, args=(time.time(), queue))
            proc.start()
            took = queue.get(timeout=600)
            proc.join()
            if method == "spawn" or k:
                times.append(took)
        out[method] = statistics.median(times)
    return out


def latency(work: Path, captures: int, every_s: float, flow_process: str) -> dict:
    home, store = work / f"home-{flow_process}", work / f"latency-{flow_process}.zarr"
    cfg = work / f"latency-{flow_process}.yaml"
    cfg.write_text(CONFIG.format(store=store, every=every_s))
    serve = Serve(cfg, home, {"HIVBDM_FLOW_PROCESS": flow_process})
    deadline = time.monotonic() + captures * every_s * 6 + 180
    url = None
    while time.monotonic() < deadline:
        time.sleep(2)
        url = url or (read_server_file(home / "prefect") or {}).get("url")
        if url and len(serve.commits()) >= captures:
            ends = run_ends(url)
            if all(any(a <= c <= b for a, b, _ in ends) for c in range(captures)):
                break
    ends = run_ends(url)
    serve.proc.send_signal(signal.SIGTERM)
    serve.proc.wait(timeout=60)
    commits = serve.commits()
    lat = []
    for c in range(captures):
        done = [t for a, b, t in ends if a <= c <= b]
        if c in commits and done:
            lat.append(min(done) - commits[c])
    return {"n": len(lat), "median": statistics.median(lat) if lat else float("nan"),
            "p95": float(np.percentile(lat, 95)) if lat else float("nan"),
            "max": max(lat) if lat else float("nan")}


def kills(work: Path, n_kills: int, every_s: float, rng: random.Random) -> dict:
    home, store = work / "home-kills", work / "kills.zarr"
    cfg = work / "kills.yaml"
    cfg.write_text(CONFIG.format(store=store, every=every_s))
    orphaned = 0
    for _ in range(n_kills):
        serve = Serve(cfg, home)
        if serve.wait_for(r"^serving campaign", 180) is None:
            raise SystemExit("serve did not start:\n" + "\n".join(x for _, x in serve.lines))
        time.sleep(rng.uniform(3, 20))
        serve.proc.send_signal(signal.SIGKILL)
        serve.proc.wait(timeout=30)
        time.sleep(30)
        orphaned += orphans(home, serve.proc.pid)
    final = Serve(cfg, home)
    final.wait_for(r"^serving campaign", 180)
    n0 = len(CampaignStore.open(store, mode="r").frame_index("camera"))   # before the last serve
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        det = CampaignStore.open(store, mode="r").read_detections()
        if det is not None and np.isin(np.arange(n0), det.frame).all():
            break
        time.sleep(2)
    time.sleep(5)
    info = read_server_file(home / "prefect")
    now = time.time()
    stuck = [r for r in flow_runs(info["url"]) if r.state and r.state.type.value in
             ("PENDING", "RUNNING") and now - r.state.timestamp.timestamp() > 60]
    final.proc.send_signal(signal.SIGTERM)
    final.proc.wait(timeout=90)
    s = CampaignStore.open(store, mode="r")
    det = s.read_detections()
    frames = det.frame if det is not None else np.zeros(0, int)
    return {"kills": n_kills, "orphaned": orphaned, "pending_forever": len(stuck),
            "frames": n0, "twice": int(len(frames) - len(np.unique(frames))),
            "never": int(np.sum(~np.isin(np.arange(n0), frames))),
            "crashed_recorded": len(s.events("process", "crashed")),
            "gaps_recorded": len(s.events("acquisition", "gap"))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--captures", type=int)
    ap.add_argument("--kills", type=int)
    ap.add_argument("--every", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--flow-process", nargs="+", default=["forkserver", "spawn"],
                    choices=["forkserver", "spawn"],
                    help="how serve starts flow runs (HIVBDM_FLOW_PROCESS): warm forkserver, "
                         "Prefect's cold spawn; each gets its own latency run")
    args = ap.parse_args(argv)
    captures = args.captures or (8 if args.quick else 20)
    n_kills = args.kills if args.kills is not None else (2 if args.quick else 10)
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="hivbdm-serve-bench-") as tmp:
        work = Path(tmp)
        load = os.getloadavg()[0]
        start = process_start(3 if args.quick else 5)
        print(f"\nflow-run process start to the processing stack imported (median, load {load:.1f})")
        print(f"{'spawn s':>9} {'forkserver s':>13} {'ratio':>7}")
        print(f"{start['spawn']:>9.2f} {start['forkserver']:>13.2f} "
              f"{start['spawn'] / start['forkserver']:>7.0f}")
        load = os.getloadavg()[0]
        rows = {p: latency(work, captures, args.every, p) for p in args.flow_process}
        print(f"\ncommit → result under serve (every {args.every:g} s, debounce 1 s, method "
              f"target; load {load:.1f} → {os.getloadavg()[0]:.1f})")
        print(f"{'flow-run process':<17} {'captures':>9} {'median s':>9} {'p95 s':>7} {'max s':>7}")
        for p, lat in rows.items():
            print(f"{p:<17} {lat['n']:>9} {lat['median']:>9.1f} {lat['p95']:>7.1f} "
                  f"{lat['max']:>7.1f}")
        if n_kills == 0:
            return 0
        res = kills(work, n_kills, args.every, rng)
        print(f"\nrandom SIGKILLs of serve (every {args.every:g} s)")
        cols = ["kills", "orphaned", "pending_forever", "frames", "twice", "never",
                "crashed_recorded", "gaps_recorded"]
        print(" ".join(f"{c:>16}" for c in cols))
        print(" ".join(f"{res[c]:>16}" for c in cols))
    bad = res["orphaned"] or res["pending_forever"] or res["twice"] or res["never"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
