"""A fleet on Prefect, end to end: a standing `prefect server start`, a process work pool, two
`prefect worker` processes, two campaigns deployed on the pool (`pool_deployment`, the fleet
automations); both run; the worker running campaign A is SIGKILLed with its flow-run process
mid-run; the automations mark that run crashed and run A's deployment again, on the other
worker. Printed: each run (name, tags, state, worker), the times, and store A checked: every
frame detected once, one result version.

Everything binds 127.0.0.1; the server, its SQLite database (PostgreSQL in production) and the
workers live in a temporary folder and are stopped at the end. Takes a few minutes (server
start, a heartbeat timeout of ``--zombie-after`` seconds).

    python benchmarks/fleet.py [--quick | --captures 6 --frames 2] [--zombie-after 45]
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
HEARTBEAT_S = 30                    # Prefect's minimum flow-run heartbeat period


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(what: str, check, timeout_s: float, every_s: float = 1.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        value = check()
        if value:
            return value
        time.sleep(every_s)
    raise TimeoutError(f"{what}: not within {timeout_s:.0f} s")


def make_stores(work: Path, captures: int, frames: int) -> dict[str, str]:
    """Two campaigns (fleet-a, fleet-b) from one rendered archive, one capture per range."""
    from pipeline.acquisition import import_archive
    from pipeline.simulation import make_scenario, write_archive
    from stores import CampaignStore

    archive = work / "archive"
    write_archive(make_scenario("table4-y", captures=captures, frames_per_capture=frames,
                                seed=7), archive, oracle=True)         # runs and retries only
    raw = yaml.safe_load((archive / "campaign.yaml").read_text())
    out = {}
    for name in ("fleet-a", "fleet-b"):
        path = work / f"{name}.zarr"
        raw.update(name=name, store=str(path))
        raw["processing"] = {**(raw.get("processing") or {}), "detect_range_captures": 1}
        store = CampaignStore.create(str(path), campaign_yaml=yaml.safe_dump(raw))
        import_archive(archive, store)
        out[name] = str(path)
    return out


def start(args: list[str], env: dict, log: Path) -> subprocess.Popen:
    """A child in its own session (so it and its children are stopped together)."""
    return subprocess.Popen(args, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True, cwd=ROOT)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=20)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=6)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="3 captures of 1 frame")
    ap.add_argument("--zombie-after", type=float, default=45.0,
                    help="seconds without heartbeat before a run is crashed (> 30)")
    args = ap.parse_args(argv)
    if args.quick:
        args.captures, args.frames = 3, 1
    work = Path(tempfile.mkdtemp(prefix="hivbdm-fleet-"))
    port = free_port()
    env = {**os.environ, "PREFECT_HOME": str(work / "prefect-home"),
           "PREFECT_API_URL": f"http://127.0.0.1:{port}/api",
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": str(HEARTBEAT_S),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    os.environ.update({k: env[k] for k in ("PREFECT_HOME", "PREFECT_API_URL",
                                           "PREFECT_SERVER_ANALYTICS_ENABLED")})
    prefect = str(Path(sys.executable).with_name("prefect"))
    procs: list[subprocess.Popen] = []
    load0 = os.getloadavg()[0]
    try:
        t0 = time.monotonic()
        stores = make_stores(work, args.captures, args.frames)
        print(f"stores rendered and imported in {time.monotonic() - t0:.0f} s", flush=True)
        procs.append(start([prefect, "server", "start", "--host", "127.0.0.1", "--port",
                            str(port)], env, work / "server.log"))
        t0 = time.monotonic()
        wait_for("prefect server", lambda: _healthy(port), 240)
        print(f"server up in {time.monotonic() - t0:.0f} s", flush=True)
        subprocess.run([prefect, "work-pool", "create", "fleet-bench", "--type", "process"],
                       env=env, check=True, capture_output=True, cwd=ROOT)
        from prefect.deployments import run_deployment

        from pipeline.processing.fleet import ensure_fleet_automations, pool_deployment
        from stores import CampaignStore

        for path in stores.values():
            campaign = campaign_of(path)
            pool_deployment(campaign, path, "fleet-bench", str(ROOT))
        ensure_fleet_automations(args.zombie_after)
        workers = {}
        for i in (1, 2):
            p = start([prefect, "worker", "start", "--pool", "fleet-bench", "--name", f"worker-{i}",
                       "--limit", "1"], env, work / f"worker-{i}.log")
            procs.append(p)
            workers[p.pid] = f"worker-{i}"
        runs = {name: run_deployment(f"hivbdm-process/{name}-process", timeout=0)
                for name in stores}
        first = runs["fleet-a"]
        pid = wait_for("fleet-a running", lambda: _running_pid(first.id), 300, 0.5)
        victim = _worker_of(pid, workers)
        wait_for("first range of fleet-a", lambda: len(CampaignStore.open(
            stores["fleet-a"]).detected()[0]) > 0 or _state(first.id) != "RUNNING", 300, 0.2)
        n_before = len(CampaignStore.open(stores["fleet-a"]).detected()[0])
        t_kill = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        os.killpg(victim, signal.SIGKILL)
        print(f"killed {workers[victim]} (pid {victim}) and its run of fleet-a (pid {pid}) with "
              f"{n_before} frames detected", flush=True)
        wait_for("fleet-a crashed", lambda: _state(first.id) == "CRASHED",
                 args.zombie_after + 4 * HEARTBEAT_S + 60)
        t_crashed = time.monotonic()
        rerun = wait_for("fleet-a re-run completed",
                         lambda: _completed_rerun("fleet-a-process", first.id), 600)
        t_done = time.monotonic()
        wait_for("fleet-b completed", lambda: _state(runs["fleet-b"].id) == "COMPLETED", 600)
        rows, scheduled = _runs_table(workers)
        store = CampaignStore.open(stores["fleet-a"])
        frames, _ = store.detected()
        n_frames = len(store.frame_index("camera"))
        versions = store.result_versions("graph")
        once = len(frames) == n_frames and len(np.unique(frames)) == n_frames and len(versions) == 1
        print(f"\nFleet: 1 server, 1 process pool, 2 workers, 2 campaigns; load average "
              f"{load0:.2f} before, {os.getloadavg()[0]:.2f} after on {os.cpu_count()} cores")
        print(f"{'run':<34} {'tags':<30} {'state':<10} worker")
        for r in rows:
            print(f"{r[0]:<34} {r[1]:<30} {r[2]:<10} {r[3]}")
        print(f"(and {scheduled} future runs of the campaigns' catch-up schedules, SCHEDULED)")
        print(f"\nkill -> crashed {t_crashed - t_kill:.0f} s (heartbeat {HEARTBEAT_S} s, zombie after "
              f"{args.zombie_after:.0f} s); crashed -> re-run completed {t_done - t_crashed:.0f} s "
              f"(run {rerun})")
        print(f"store fleet-a: {len(frames)} detections of {n_frames} frames, each once: "
              f"{'yes' if once else 'NO'}; result versions of graph: "
              f"{len(versions)}")
        return 0 if once else 1
    finally:
        for p in reversed(procs):
            stop(p)
        shutil.rmtree(work, ignore_errors=True)


def campaign_of(path: str):
    from pipeline.config import parse_campaign
    from stores import CampaignStore

    return parse_campaign(CampaignStore.open(path).campaign_yaml(), path, validate_plugins=False)


def _healthy(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/health", timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


def _flow_run(run_id):
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        return client.read_flow_run(run_id)


def _state(run_id) -> str:
    run = _flow_run(run_id)
    return run.state.type.value if run.state else ""


def _running_pid(run_id) -> int | None:
    run = _flow_run(run_id)
    if run.state and run.state.type.value == "RUNNING" and run.infrastructure_pid:
        return int(str(run.infrastructure_pid).rsplit(":", 1)[-1])
    return None


def _worker_of(pid: int, workers: dict[int, str]) -> int:
    import psutil

    for parent in psutil.Process(pid).parents():
        if parent.pid in workers:
            return parent.pid
    raise RuntimeError(f"flow-run process {pid} is not a child of a worker started here")


def _completed_rerun(deployment_name: str, crashed_id):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterName

    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(deployment_filter=DeploymentFilter(
            name=DeploymentFilterName(any_=[deployment_name])))
    done = [r for r in runs if r.id != crashed_id and r.state and r.state.type.value == "COMPLETED"]
    return done[0].name if done else None


def _runs_table(workers: dict[int, str]) -> tuple[list[tuple[str, str, str, str]], int]:
    """(name, tags, state, worker) of every flow run that left SCHEDULED, and how many are still
    scheduled (the catch-up interval's future runs). Prefect does not record which worker ran a
    run: it is read from the workers' logs (submitting the run's id, not aborted)."""
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs()
    logs = {name: (Path(os.environ["PREFECT_HOME"]).parent / f"{name}.log").read_text(
        errors="replace") for name in workers.values()}

    def ran(text: str, run_id) -> bool:
        return (f"submitting flow run '{run_id}'" in text
                and f"Aborted submission of flow run '{run_id}'" not in text)

    rows, scheduled = [], 0
    for r in sorted(runs, key=lambda r: r.created):
        state = r.state.type.value if r.state else ""
        if state == "SCHEDULED":
            scheduled += 1
            continue
        worker = ",".join(n for n, text in logs.items() if ran(text, r.id)) or "-"
        rows.append((r.name, ",".join(sorted(r.tags)), state, worker))
    return rows, scheduled

if __name__ == "__main__":
    sys.exit(main())
