"""Prefect flows: thin tasks around the processing steps (load → detect → assemble → solve →
store), passing typed values.

One flow run opens the store once and parses the campaign once (``open_run``, the ``load``
task); the tasks run in the flow's process and receive those objects, so they do not hash
their inputs (``NO_CACHE``: a store handle is not a cache key). Prefect is imported here only.
Without ``PREFECT_API_URL`` Prefect starts its temporary local server (with analytics off:
otherwise SQLite 'database is locked' errors appear).
"""

from __future__ import annotations

import os
import threading
import time

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

import numpy as np
from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE

from pipeline.core import MethodResult
from pipeline.estimation import method_names
from pipeline.processing import (
    AssembledCaptures,
    LoadedRun,
    assemble,
    check_methods,
    detect_frames,
    load_campaign_for,
    open_run,
    solve_method,
    store_result,
    summarize,
)
from stores import CampaignStore

DETECT_BATCH_FRAMES = 200   # frames per detection task: bounded memory, visible progress


@task(name="load", cache_policy=NO_CACHE)
def load_task(store_path: str, config_path: str | None, force: bool) -> LoadedRun:
    return open_run(store_path, config_path, force)


@task(name="detect", cache_policy=NO_CACHE)
def detect_task(run: LoadedRun, frames: np.ndarray) -> dict[str, int]:
    return detect_frames(run.store, run.campaign, frames)


@task(name="assemble", cache_policy=NO_CACHE)
def assemble_task(run: LoadedRun, reference: int | None) -> AssembledCaptures:
    return assemble(run.store, run.campaign, reference)


@task(name="solve", cache_policy=NO_CACHE)
def solve_task(run: LoadedRun, method: str, assembled: AssembledCaptures) -> MethodResult:
    return solve_method(method, assembled, run.campaign)


@task(name="store", cache_policy=NO_CACHE)
def store_task(run: LoadedRun, method: str, assembled: AssembledCaptures,
               result: MethodResult) -> str:
    store_result(run.store, method, result, assembled, run.campaign_yaml)
    return summarize(method, result)


@flow(name="hivbdm-process", log_prints=True)
def process_flow(store_path: str, methods: list[str], reference: int | None = None,
                 force: bool = False, config_path: str | None = None) -> list[str]:
    """Detect every frame not yet detected, then solve and store each method."""
    logger = get_run_logger()
    _exit_with_serve()
    run = None
    try:
        run = load_task(store_path, config_path, force)
        _name_run(run)
        logger.info("%d frames to detect", len(run.pending))
        for start in range(0, len(run.pending), DETECT_BATCH_FRAMES):
            batch = run.pending[start: start + DETECT_BATCH_FRAMES]
            counts = detect_task(run, batch)
            logger.info("detected frames %d–%d: %s", batch[0], batch[-1], counts)
        lines = []
        if methods:
            assembled = assemble_task(run, reference)
            for method in methods:
                result = solve_task(run, method, assembled)
                lines.append(store_task(run, method, assembled, result))
    except Exception as exc:
        _log_run(store_path, run, "failed", f"{type(exc).__name__}: {exc}")
        raise
    _log_run(store_path, run, "completed", "; ".join(lines))
    return lines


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
                force: bool = False, config: str | None = None) -> str:
    """What `hivbdm process` runs: the flow, and a short summary of what it did.

    A missing store, a bad campaign or a method the campaign cannot run is a user error
    here, before Prefect starts its server (the flow then opens and parses once more)."""
    methods = list(method_names()) if method == "all" else [method]
    store = CampaignStore.open(store_path, mode="r")
    campaign, _ = load_campaign_for(store, config)
    methods = check_methods(methods, campaign, explicit=method != "all")
    return "\n".join(process_flow(store_path, methods, reference, force, config))


CAPTURE_COMMITTED = "hivbdm.capture.committed"   # the event acquisition emits under serve


def campaign_resource_id(campaign_name: str) -> str:
    """The Prefect resource id of a campaign (events and trigger match on it)."""
    return f"hivbdm.campaign.{campaign_name}"


def campaign_tags(campaign_name: str) -> list[str]:
    """Tags on the campaign's deployment, hence on every run it creates."""
    return ["hivbdm", f"campaign:{campaign_name}"]


def process_deployment(campaign, store_path: str, *, timezone: str = "UTC"):
    """The campaign's processing deployment for ``serve``.

    Runs on the ``hivbdm.capture.committed`` events of this campaign (Reactive, threshold 1,
    ``within`` = ``schedule_after`` = ``schedule.debounce``: the first event of a burst fires,
    the run starts one debounce later and takes every capture committed meanwhile; the events
    in that window are not counted again), on a slow interval (``schedule.process_every``)
    catching a missed event, and nightly with ``mode="batch"`` (``schedule.batch_resolve_at``,
    host-local). One run at a time, later ones ENQUEUEd: a run queued behind a running one
    covers the captures committed during it (CANCEL_NEW would leave them to the next event).
    """
    import datetime as dt
    import inspect

    from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy
    from prefect.events import DeploymentEventTrigger
    from prefect.schedules import Cron, Interval

    sched = campaign.schedule
    params = {"store_path": str(store_path), "methods": list(campaign.processing.methods)}
    schedules = [Interval(dt.timedelta(seconds=sched.process_every_s), slug="catch-up")]
    if sched.batch_resolve_cron:
        batch = {**params}
        if "mode" in inspect.signature(process_flow.fn).parameters:
            batch["mode"] = "batch"
        schedules.append(Cron(sched.batch_resolve_cron, timezone=timezone, slug="nightly-batch",
                              parameters=batch))
    debounce = dt.timedelta(seconds=sched.debounce_s)
    trigger = DeploymentEventTrigger(
        name=f"{campaign.name}: capture committed", expect={CAPTURE_COMMITTED},
        match={"prefect.resource.id": campaign_resource_id(campaign.name)},
        posture="Reactive", threshold=1, within=debounce, schedule_after=debounce)
    return process_flow.to_deployment(
        name=f"{campaign.name}-process", parameters=params, schedules=schedules,
        triggers=[trigger], tags=campaign_tags(campaign.name),
        concurrency_limit=ConcurrencyLimitConfig(
            limit=1, collision_strategy=ConcurrencyLimitStrategy.ENQUEUE),
        description=f"hivbdm processing of campaign {campaign.name!r} ({store_path})")
