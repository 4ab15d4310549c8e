"""Prefect flows: thin tasks around the processing steps (load → detect → assemble → solve →
store → alerts), passing typed values.

One flow run opens the store once and parses the campaign once (``open_run``, the ``load``
task); the tasks run in the flow's process and receive those objects, so they do not hash
their inputs (``NO_CACHE``: a store handle is not a cache key). Prefect is imported here only.
Without ``PREFECT_API_URL`` Prefect starts its temporary local server (with analytics off:
otherwise SQLite 'database is locked' errors appear).
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
# Prefect waits 20 s for its temporary server; a loaded 2-core box can take longer (seen
# under load 7: "Timed out while attempting to connect to ephemeral Prefect API server")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")

import numpy as np
from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE

from pipeline.core import MethodResult, UserError
from pipeline.estimation import method_names
from pipeline.processing import (
    BATCH,
    MODES,
    UP_TO_DATE,
    AssembledCaptures,
    DetectRange,
    LoadedRun,
    RangeDetections,
    RunPlan,
    append_range,
    assemble,
    check_alerts,
    check_methods,
    detect_range,
    detection_ranges,
    frames_color_filter,
    load_campaign_for,
    open_run,
    plan_run,
    solve_method,
    store_result,
    summarize,
    version_policy,
    write_report,
)
from stores import CampaignStore


class _GuardedSubprocess:
    """``subprocess`` for Prefect's server module: its temporary server is started through
    ``_server_guard`` (it exits when this process is SIGKILLed) instead of ``-m uvicorn``."""

    def __getattr__(self, name: str):
        return getattr(subprocess, name)

    @staticmethod
    def Popen(args, *a, **kw):
        args = list(args)
        if args[1:3] == ["-m", "uvicorn"]:
            args[1:3] = ["-m", "pipeline.processing._server_guard", str(os.getpid())]
        return subprocess.Popen(args, *a, **kw)


def _guard_temporary_server() -> None:
    """Route Prefect's temporary-server start (``SubprocessASGIServer._run_uvicorn_command``,
    Prefect 3.x) through the guard; a Prefect without that shape is left as it is. With
    ``PREFECT_API_URL`` set there is no temporary server, and its (heavy) module is not imported."""
    if os.environ.get("PREFECT_API_URL"):
        return
    from prefect.server.api import server

    if hasattr(server, "SubprocessASGIServer") and getattr(server, "subprocess", None) is subprocess:
        server.subprocess = _GuardedSubprocess()


_guard_temporary_server()


@task(name="load", cache_policy=NO_CACHE)
def load_task(store_path: str, config_path: str | None, force: bool) -> LoadedRun:
    return open_run(store_path, config_path, force)


@task(name="detect", cache_policy=NO_CACHE)
def detect_task(store: CampaignStore | str, campaign, rng: DetectRange,
                color_filter: str | None) -> RangeDetections:
    """One detection range; on a Dask worker ``store`` is the store's path, opened read-only."""
    if isinstance(store, str):
        store = CampaignStore.open(store, mode="r")
    return detect_range(store, campaign, rng, color_filter)


@task(name="plan", cache_policy=NO_CACHE)
def plan_task(run: LoadedRun, method: str, reference: int | None, mode: str,
              force: bool) -> RunPlan:
    return plan_run(run, method, reference, mode, force)


@task(name="assemble", cache_policy=NO_CACHE)
def assemble_task(run: LoadedRun, reference: int | None,
                  captures: np.ndarray | None = None) -> AssembledCaptures:
    return assemble(run.store, run.campaign, reference, captures)


@task(name="solve", cache_policy=NO_CACHE)
def solve_task(run: LoadedRun, method: str, assembled: AssembledCaptures,
               plan: RunPlan | None = None) -> MethodResult:
    return solve_method(method, assembled, run.campaign, None if plan is None else plan.held)


@task(name="store", cache_policy=NO_CACHE)
def store_task(run: LoadedRun, method: str, assembled: AssembledCaptures,
               result: MethodResult, plan: RunPlan | None = None,
               version_name: str | None = None, current: bool = True) -> str:
    from prefect.runtime import flow_run

    version = store_result(run.store, method, result, assembled, run.campaign_yaml, run.campaign,
                           plan=plan, run_id=str(flow_run.id or "") or None, name=version_name,
                           current=current)
    return f"{summarize(method, result)} [version {version}{'' if current else ', not current'}]"


@task(name="report", cache_policy=NO_CACHE)
def report_task(store_path: str, report_dir: str) -> str:
    return str(write_report(store_path, report_dir))


@task(name="alerts", cache_policy=NO_CACHE)
def alerts_task(store_path: str, run: LoadedRun | None) -> list[str]:
    """The campaign's alert rules on the new result and run (never fails the flow)."""
    if run is None or run.campaign.alerts is None:
        return []
    try:
        lines = [f"alert {t.kind}: {t.message}" for t in check_alerts(run.store, run.campaign)]
    except Exception as exc:  # noqa: BLE001 - alerting must not fail the run it reports on
        get_run_logger().warning("alerts not evaluated on %s: %s", store_path, type(exc).__name__)
        return []
    for line in lines:
        get_run_logger().warning(line)          # in the run's log, visible in Prefect's UI
    return lines


@flow(name="hivbdm-process", log_prints=True)
def process_flow(store_path: str, methods: list[str], reference: int | None = None,
                 force: bool = False, config_path: str | None = None,
                 mode: str = "auto", report_dir: str | None = None,
                 version_name: str | None = None, current: bool | None = None,
                 executor: dict | None = None) -> list[str]:
    """Detect every frame not yet detected, then solve and store each method as a new result
    version: only the new captures when its current result allows (``mode="auto"``), else
    (``"batch"``) all; named, and not current, for an override config unless ``current``.
    With ``report_dir``, refresh the field report there once the results are stored.
    ``executor``: ``processing`` keys (``executor``, ``dask_address``, ``dask_workers``,
    ``dask_processes``) overriding the campaign's for this run: where detection runs, which
    never changes what it finds."""
    logger = get_run_logger()
    version_name, current = version_policy(config_path, version_name, current)
    _exit_with_serve()
    run = None
    try:
        run = with_executor(load_task(store_path, config_path, force), executor)
        _name_run(run)
        detect_pending(run)
        lines = []
        plans = {m: plan_task(run, m, reference, mode, force) for m in methods}
        assembled = assemble_task(run, reference) if BATCH in {p.kind for p in plans.values()} else None
        for method, plan in plans.items():
            logger.info("%s: %s (%s)", method, plan.kind, plan.reason)
            if plan.kind == UP_TO_DATE:
                lines.append(f"{method}: up to date, {plan.reason}")
                continue
            data = assembled if plan.kind == BATCH else assemble_task(run, reference, plan.window)
            result = solve_task(run, method, data, plan)
            stored = store_task(run, method, data, result, plan, version_name, current)
            lines.append(f"{stored} ({plan.kind}: {plan.reason})")
    except Exception as exc:
        _log_run(store_path, run, "failed", f"{type(exc).__name__}: {exc}")
        alerts_task(store_path, run)
        raise
    _log_run(store_path, run, "completed", "; ".join(lines))
    lines += alerts_task(store_path, run)
    if report_dir and lines:
        _refresh_report(store_path, report_dir, mode)
    return lines


EXECUTOR_KEYS = ("executor", "dask_address", "dask_workers", "dask_processes")


def with_executor(run: LoadedRun, executor: dict | None) -> LoadedRun:
    """``run`` with its campaign's executor keys overridden (validated like the campaign's)."""
    if not executor:
        return run
    unknown = set(executor) - set(EXECUTOR_KEYS)
    if unknown:
        raise UserError(f"executor: unknown keys {sorted(unknown)}; known: {list(EXECUTOR_KEYS)}")
    proc = run.campaign.processing
    proc = type(proc).model_validate({**proc.model_dump(), **executor})
    return replace(run, campaign=run.campaign.model_copy(update={"processing": proc}))


def detect_pending(run: LoadedRun) -> None:
    """Detect the run's pending frames range by range (``processing.detect_range_captures``):
    in this process, or all ranges at once on Dask (``processing.executor``); either way each
    range's rows are appended in range order as soon as it and every range before it are done."""
    logger = get_run_logger()
    ranges = detection_ranges(run.store, run.campaign, run.pending)
    proc = run.campaign.processing
    logger.info("%d frames to detect in %d ranges (%s)", len(run.pending), len(ranges),
                proc.executor)
    if not ranges:
        return
    pattern = frames_color_filter(run.store, run.campaign)
    capture = run.store.frame_index("camera").capture
    if proc.executor == "dask":
        done = _detect_on_dask(run, ranges, pattern)
    else:
        done = (detect_task(run.store, run.campaign, rng, pattern) for rng in ranges)
    for rng, det in zip(ranges, done):
        append_range(run.store, det)
        logger.info("detected %s: %s", rng.label(capture), det.counts())


def _detect_on_dask(run: LoadedRun, ranges: list[DetectRange], color_filter: str | None):
    """Every range submitted through prefect-dask's ``DaskTaskRunner`` (the campaign's
    ``dask_address``, or a temporary LocalCluster of ``dask_workers``); yields the results in
    range order. Workers open the store by its path: it must be reachable from them."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    proc = run.campaign.processing
    settings = {}
    if not PREFECT_API_URL.value():              # the temporary server: workers report to it too
        from prefect.server.api.server import SubprocessASGIServer

        server = SubprocessASGIServer()
        if server.running:
            settings = {PREFECT_API_URL: server.api_url}
    path = worker_path(run.store.path)
    with temporary_settings(settings), dask_task_runner(proc) as runner:
        futures = [runner.submit(detect_task, {"store": path, "campaign": run.campaign,
                                               "rng": rng, "color_filter": color_filter})
                   for rng in ranges]
        for future in futures:
            yield future.result()


def dask_task_runner(proc):
    """prefect-dask's runner for a campaign's ``processing`` section (one thread per worker:
    OpenCV's detection is the work, one range per core)."""
    from prefect_dask import DaskTaskRunner

    if proc.dask_address:
        return DaskTaskRunner(address=proc.dask_address)
    loopback = {"host": "127.0.0.1"} if proc.dask_processes else {}   # threads talk in-process
    return DaskTaskRunner(cluster_kwargs={
        "n_workers": proc.dask_workers, "threads_per_worker": 1, "processes": proc.dask_processes,
        "dashboard_address": "127.0.0.1:0", **loopback})


def worker_path(store_path: str) -> str:
    """The store path as a worker must open it: absolute for a local store, else unchanged."""
    return store_path if "://" in store_path else os.path.abspath(store_path)


REPORT_REFRESH_S = 300.0   # a report younger than this is not redrawn (serve runs every capture)


def _refresh_report(store_path: str, report_dir: str, mode: str) -> None:
    """The report after a completed run, at most every ``REPORT_REFRESH_S`` (always after a
    batch re-solve); its failure is logged, not the run's (the results are stored)."""
    index = Path(report_dir) / "index.html"
    if mode != BATCH and index.exists() and time.time() - index.stat().st_mtime < REPORT_REFRESH_S:
        return
    try:
        get_run_logger().info("report: %s", report_task(store_path, report_dir))
    except Exception as exc:  # noqa: BLE001 - a report must not fail the stored run
        get_run_logger().warning("report not written to %s: %s: %s", report_dir,
                                 type(exc).__name__, exc)


SERVE_PID_ENV = "HIVBDM_SERVE_PID"     # set by `campaign serve`, inherited by its flow runs
_watchdog: list[threading.Thread] = []


def _exit_with_serve() -> None:
    """Under ``campaign serve``, a flow-run process exits when serve is gone (SIGKILLed): the
    next serve marks its run crashed and re-queues its captures; an orphan never finishes it."""
    serve_pid = int(os.environ.get(SERVE_PID_ENV) or 0)
    if not serve_pid or serve_pid == os.getpid() or _watchdog:
        return
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(1.0)
            try:
                os.kill(serve_pid, 0)
            except ProcessLookupError:
                os._exit(70)
            if os.getppid() != parent:           # re-parented: serve died (a zombie still answers)
                os._exit(70)

    _watchdog.append(threading.Thread(target=watch, name="serve-watchdog", daemon=True))
    _watchdog[0].start()


def capture_range(run: LoadedRun) -> str:
    """``captures A–B`` of the frames this run detects ('no new captures' when none)."""
    if not len(run.pending):
        return "no new captures"
    caps = run.store.frame_index("camera").capture[run.pending]
    return f"captures {int(caps.min())}–{int(caps.max())}"


def run_name(campaign_name: str, captures: str) -> str:
    """A flow run's name in Prefect's UI: campaign and capture range."""
    return f"{campaign_name}: {captures}"


def _name_run(run: LoadedRun) -> None:
    """Rename this flow run after its campaign and capture range (known only once loaded)."""
    from prefect.client.orchestration import get_client
    from prefect.runtime import flow_run

    if not flow_run.id:
        return
    try:
        with get_client(sync_client=True) as client:
            client.update_flow_run(flow_run.id, name=run_name(run.campaign.name, capture_range(run)))
    except Exception as exc:  # noqa: BLE001 - a name is cosmetic; the run goes on
        get_run_logger().warning("could not rename the run: %s", exc)


def _log_run(store_path: str, run: LoadedRun | None, kind: str, message: str) -> None:
    """Record the run in the store's event log (read by `hivbdm campaign status`); the run's
    store when it was opened, else an attempt to open it."""
    try:
        store = run.store if run is not None else CampaignStore.open(store_path, mode="a")
        store.log_event("process", kind, message)
    except Exception:  # noqa: BLE001 - the store may be what failed; the flow state says so
        get_run_logger().warning("could not record the run in %s", store_path)


def run_process(store_path: str, *, method: str = "graph", reference: int | None = None,
                force: bool = False, config: str | None = None, name: str | None = None,
                current: bool | None = None, mode: str = "auto",
                executor: dict | None = None) -> str:
    """What `hivbdm process` runs on one store: the flow, and a short summary of what it did.

    A missing store, a bad campaign, a method the campaign cannot run or an unreachable Dask
    scheduler is a user error here, before Prefect starts its server (the flow then opens and
    parses once more)."""
    if mode not in MODES:
        raise UserError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    methods = list(method_names()) if method == "all" else [method]
    store = CampaignStore.open(store_path, mode="r")
    campaign, _ = load_campaign_for(store, config)
    methods = check_methods(methods, campaign, explicit=method != "all")
    check_executor(campaign.processing, executor, f"{store_path}: processing")
    return "\n".join(process_flow(store_path, methods, reference, force, config, mode,
                                   version_name=name, current=current, executor=executor))


def run_fleet(store_paths: list[str], **options) -> tuple[list[str], int]:
    """`hivbdm process` on several stores, one after another, each its own flow run: one line
    per store (``STORE: ok: ...`` or ``STORE: failed: ...``); a failure does not stop the
    others. The exit code: 0 all processed, 1 one failed other than by bad input, else 2."""
    lines, codes = [], set()
    for path in store_paths:
        try:
            summary = run_process(path, **options)
            lines.append(f"{path}: ok: {'; '.join(summary.splitlines())}")
        except UserError as exc:
            lines.append(f"{path}: failed: {_one_line(str(exc))}")
            codes.add(2)
        except Exception as exc:  # noqa: BLE001 - one store's failure is its line, not the fleet's
            lines.append(f"{path}: failed: {type(exc).__name__}: {_one_line(str(exc))}")
            codes.add(1)
    return lines, (1 if 1 in codes else 2 if codes else 0)


def _one_line(text: str) -> str:
    return " ".join(text.split())


def check_executor(proc, executor: dict | None, where: str) -> None:
    """The executor a run will use, checked before any flow: known keys and values, the dask
    extra installed, the scheduler at ``dask_address`` accepting connections (UserError)."""
    import socket
    from urllib.parse import urlsplit

    from pydantic import ValidationError

    unknown = set(executor or {}) - set(EXECUTOR_KEYS)
    if unknown:
        raise UserError(f"{where}: unknown executor keys {sorted(unknown)}")
    try:
        proc = type(proc).model_validate({**proc.model_dump(), **(executor or {})})
    except ValidationError as exc:
        err = exc.errors()[0]
        raise UserError(f"{where}.{'.'.join(map(str, err['loc'])) or 'executor'}: "
                        f"{err['msg']}") from None
    if proc.executor != "dask":
        return
    try:
        import distributed  # noqa: F401
        import prefect_dask  # noqa: F401
    except ImportError:
        raise UserError(f"{where}.executor: dask needs the dask extra "
                        "(pip install 'hivbdm[dask]')") from None
    if proc.dask_address:
        address = proc.dask_address if "://" in proc.dask_address else f"tcp://{proc.dask_address}"
        parts = urlsplit(address)
        try:
            with socket.create_connection((parts.hostname, parts.port or 8786), timeout=5):
                pass
        except (OSError, ValueError) as exc:
            raise UserError(f"{where}.dask_address: no Dask scheduler reachable at "
                            f"{proc.dask_address} ({getattr(exc, 'strerror', None) or exc})") from None


CAPTURE_COMMITTED = "hivbdm.capture.committed"   # the event acquisition emits under serve


def campaign_resource_id(campaign_name: str) -> str:
    """The Prefect resource id of a campaign (events and trigger match on it)."""
    return f"hivbdm.campaign.{campaign_name}"


def campaign_tags(campaign_name: str) -> list[str]:
    """Tags on the campaign's deployment, hence on every run it creates."""
    return ["hivbdm", f"campaign:{campaign_name}"]


def report_dir_for(store_path: str) -> str | None:
    """Where ``serve`` keeps the field report of a local store: ``<store stem>-report`` beside
    it (``/data/pier.zarr`` → ``/data/pier-report``); None for an object store."""
    if "://" in store_path:
        return None
    path = Path(store_path)
    return str(path.with_name(f"{path.stem}-report"))


def process_deployment(campaign, store_path: str, *, timezone: str = "UTC",
                       work_pool: str | None = None, source: str | None = None):
    """The campaign's processing deployment for ``serve``.

    Runs on the ``hivbdm.capture.committed`` events of this campaign (Reactive, threshold 1,
    ``within`` = ``schedule_after`` = ``schedule.debounce``: the first event of a burst fires,
    the run starts one debounce later and takes every capture committed meanwhile; the events
    in that window are not counted again), on a slow interval (``schedule.process_every``)
    catching a missed event, and nightly with ``mode="batch"`` (``schedule.batch_resolve_at``,
    host-local). One run at a time, later ones ENQUEUEd: a run queued behind a running one
    covers the captures committed during it (CANCEL_NEW would leave them to the next event).
    With ``work_pool``, the same deployment is registered on that pool of a standing server
    instead (``pipeline.processing.fleet``; ``source``: where the workers find this code).
    """
    import datetime as dt

    from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy
    from prefect.events import DeploymentEventTrigger
    from prefect.schedules import Cron, Interval

    sched = campaign.schedule
    params = {"store_path": str(store_path), "methods": list(campaign.processing.methods),
              "report_dir": report_dir_for(str(store_path))}
    schedules = [Interval(dt.timedelta(seconds=sched.process_every_s), slug="catch-up")]
    if sched.batch_resolve_cron:
        batch = {**params, "mode": "batch"}
        schedules.append(Cron(sched.batch_resolve_cron, timezone=timezone, slug="nightly-batch",
                              parameters=batch))
    debounce = dt.timedelta(seconds=sched.debounce_s)
    trigger = DeploymentEventTrigger(
        name=f"{campaign.name}: capture committed", expect={CAPTURE_COMMITTED},
        match={"prefect.resource.id": campaign_resource_id(campaign.name)},
        posture="Reactive", threshold=1, within=debounce, schedule_after=debounce)
    options = {
        "name": f"{campaign.name}-process", "parameters": params, "schedules": schedules,
        "triggers": [trigger], "tags": campaign_tags(campaign.name),
        "concurrency_limit": ConcurrencyLimitConfig(
            limit=1, collision_strategy=ConcurrencyLimitStrategy.ENQUEUE),
        "description": f"hivbdm processing of campaign {campaign.name!r} ({store_path})"}
    if work_pool is None:
        return process_flow.to_deployment(**options)
    return process_flow.from_source(source, "pipeline/processing/flows.py:process_flow").deploy(
        work_pool_name=work_pool, build=False, push=False, print_next_steps=False,
        ignore_warnings=True, **options)

