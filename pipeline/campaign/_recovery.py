"""What a crashed serve left in Prefect, put right on the next start (Prefect client calls only).

Runs of the campaign (tag ``campaign:<name>``) left PENDING, RUNNING or CANCELLING are set
CRASHED (forced: no process is left to report) and recorded in the store (section ``process``,
kind ``crashed``); their deployment concurrency slot is freed with it. Scheduled runs already
due (the outage's catch-up schedule, runs queued on the slot) are deleted, and one run is queued
instead: it detects every frame not yet detected, so nothing is processed twice or never.
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass

from pipeline.processing.flows import campaign_tags

_CAPTURES = re.compile(r"captures \d+–\d+|no new captures")
LEFT_STATES = ("PENDING", "RUNNING", "CANCELLING")


@dataclass(frozen=True)
class Recovery:
    crashed: list[str]          # names of the runs marked crashed
    crashed_ids: list[str]      # their flow run ids (the run monitor does not record them again)
    dropped_late: int           # due scheduled runs replaced by one catch-up run
    queued: str | None          # id of the catch-up run


def crashed_message(run_name: str, state: str, fallback_range: str) -> str:
    """Store event text: the run's capture range first (from its name when it got that far)."""
    found = _CAPTURES.search(run_name)
    captures = found.group(0) if found else fallback_range
    return f"{captures}: run {run_name!r} left {state} by a stopped serve; marked crashed"


def died_message(run_name: str, state_message: str | None) -> str:
    """Store event text for a run Prefect reports CRASHED (its process died, possibly before the
    flow's code started, so the flow never logged it): its range when its name has one."""
    found = _CAPTURES.search(run_name)
    captures = found.group(0) if found else "captures not yet loaded"
    why = " ".join((state_message or "no message").split())[:300]
    return f"{captures}: run {run_name!r} crashed: {why}"


def recover_runs(campaign_name: str, deployment_id, store, fallback_range: str,
                 now: dt.datetime | None = None) -> Recovery:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        DeploymentFilter,
        DeploymentFilterId,
        FlowRunFilter,
        FlowRunFilterExpectedStartTime,
        FlowRunFilterState,
        FlowRunFilterStateType,
        FlowRunFilterTags,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.states import Crashed, Scheduled

    now = now or dt.datetime.now(dt.UTC)
    tag = campaign_tags(campaign_name)[-1]
    crashed, crashed_ids = [], []
    with get_client(sync_client=True) as client:
        left = client.read_flow_runs(flow_run_filter=FlowRunFilter(
            tags=FlowRunFilterTags(all_=[tag]),
            state=FlowRunFilterState(type=FlowRunFilterStateType(
                any_=[StateType[s] for s in LEFT_STATES]))))
        for run in left:
            state = run.state.type.value if run.state else "PENDING"
            client.set_flow_run_state(run.id, Crashed(message="serve stopped while it ran"),
                                      force=True)
            store.log_event("process", "crashed", crashed_message(run.name, state, fallback_range))
            crashed.append(run.name)
            crashed_ids.append(str(run.id))
        late = client.read_flow_runs(
            flow_run_filter=FlowRunFilter(
                state=FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType.SCHEDULED])),
                expected_start_time=FlowRunFilterExpectedStartTime(before_=now)),
            deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[deployment_id])))
        for run in late:
            client.delete_flow_run(run.id)
        queued = client.create_flow_run_from_deployment(
            deployment_id, state=Scheduled(), tags=campaign_tags(campaign_name))
    return Recovery(crashed, crashed_ids, len(late), str(queued.id))


def surplus_runs(waiting) -> list:
    """Of the runs due and not yet started (SCHEDULED, ``AwaitingConcurrencySlot`` included),
    the ones a waiting sibling makes redundant: every run but the oldest with the deployment's
    default parameters (a capture's event, the catch-up interval, a recovery run). The one kept
    has not loaded yet, so it detects every frame the dropped ones would have; batch re-solves
    (``mode="batch"``) are all kept. ``waiting`` has ``.parameters`` and
    ``.expected_start_time``."""
    plain = sorted((r for r in waiting if (r.parameters or {}).get("mode", "auto") != "batch"),
                   key=lambda r: r.expected_start_time)
    return plain[1:]


def drop_surplus_runs(client, deployment_id, now: dt.datetime | None = None) -> int:
    """Delete the deployment's redundant waiting runs (:func:`surplus_runs`); how many.

    Runs slower than captures (a compressed clock, a slow solve) would otherwise queue one run
    per capture event behind the concurrency slot: an ever longer queue of runs with nothing
    left to do, a process each, and a nightly batch re-solve waiting behind them."""
    from prefect.client.schemas.filters import (
        DeploymentFilter,
        DeploymentFilterId,
        FlowRunFilter,
        FlowRunFilterExpectedStartTime,
        FlowRunFilterState,
        FlowRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType

    waiting = client.read_flow_runs(
        flow_run_filter=FlowRunFilter(
            state=FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType.SCHEDULED])),
            expected_start_time=FlowRunFilterExpectedStartTime(
                before_=now or dt.datetime.now(dt.UTC))),
        deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[deployment_id])))
    doomed = surplus_runs(waiting)
    for run in doomed:
        client.delete_flow_run(run.id)
    return len(doomed)


def _process_gone(infrastructure_pid: str | None) -> bool:
    """Whether a run's process (Prefect's ``hostname:pid`` or ``pid``) is gone from this host."""
    import os
    import socket

    if not infrastructure_pid:
        return False                                 # not started yet: the runner still has it
    host, _, pid = str(infrastructure_pid).rpartition(":")
    if host and host != socket.gethostname():
        return False                                 # another machine's: not ours to judge
    try:
        os.kill(int(pid), 0)
    except (ProcessLookupError, ValueError):
        return True
    except PermissionError:
        return False
    return False


def catch_up_after_outage(campaign_name: str, deployment_id, store) -> list[str]:
    """After the Prefect API came back: runs of the deployment still PENDING/RUNNING whose
    process died during the outage are set CRASHED (store event ``process``/``crashed``: their
    concurrency slot is freed) and one run is queued (the capture events sent meanwhile were
    lost; it detects every frame not yet detected). The ids of the crashed runs."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        DeploymentFilter,
        DeploymentFilterId,
        FlowRunFilter,
        FlowRunFilterState,
        FlowRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.states import Crashed, Scheduled

    crashed = []
    with get_client(sync_client=True) as client:
        left = client.read_flow_runs(
            flow_run_filter=FlowRunFilter(state=FlowRunFilterState(type=FlowRunFilterStateType(
                any_=[StateType.PENDING, StateType.RUNNING]))),
            deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[deployment_id])))
        for run in left:
            if not _process_gone(run.infrastructure_pid):
                continue
            client.set_flow_run_state(run.id, Crashed(
                message="its process died while the Prefect API was down"), force=True)
            store.log_event("process", "crashed", died_message(
                run.name, "its process died while the Prefect API was down"))
            crashed.append(str(run.id))
        client.create_flow_run_from_deployment(deployment_id, state=Scheduled(),
                                               tags=campaign_tags(campaign_name))
    return crashed
