"""A fleet on Prefect (docs/fleet.md): campaigns' processing deployments on a process work pool
of a standing server, and the two automations that re-run a run whose worker died.

Prefect is imported here and in ``flows`` only; every call needs ``PREFECT_API_URL``.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.processing.flows import process_deployment

FLEET_TAG = "hivbdm"                 # on every campaign deployment (``campaign_tags``)
ZOMBIE_AFTER_S = 90                  # no heartbeat for this long: the run's worker is gone


def pool_deployment(campaign, store_path: str, work_pool: str, source: str | None = None,
                    *, timezone: str = "UTC"):
    """The deployment ``serve`` builds for ``campaign`` (name, parameters, trigger, schedules,
    campaign tags, one run at a time) registered on ``work_pool``, run by whichever of its
    workers is free; ``source``: the folder holding this code on every worker (default: this
    checkout) or a git URL. Returns the deployment id."""
    source = source or str(Path(__file__).resolve().parents[2])
    return process_deployment(campaign, store_path, timezone=timezone, work_pool=work_pool,
                              source=source)


def fleet_automations(zombie_after_s: float = ZOMBIE_AFTER_S) -> list[dict]:
    """Prefect's zombie-run pattern for hivbdm runs (tag ``hivbdm``): a run without heartbeat
    for ``zombie_after_s`` is set CRASHED; a crashed run's deployment runs again (any worker)."""
    match = {"prefect.resource.id": "prefect.flow-run.*"}
    related = {"prefect.resource.id": f"prefect.tag.{FLEET_TAG}"}
    ends = ["prefect.flow-run.Completed", "prefect.flow-run.Failed",
            "prefect.flow-run.Cancelled", "prefect.flow-run.Crashed"]
    return [
        {"name": "hivbdm: no heartbeat -> crashed",
         "trigger": {"type": "event", "posture": "Proactive", "within": zombie_after_s,
                     "threshold": 1, "match": match, "match_related": related,
                     "after": ["prefect.flow-run.heartbeat"],
                     "expect": ["prefect.flow-run.heartbeat", *ends],
                     "for_each": ["prefect.resource.id"]},
         "actions": [{"type": "change-flow-run-state", "state": "CRASHED",
                      "message": f"no heartbeat for {zombie_after_s:g} s: its worker is gone"}]},
        {"name": "hivbdm: crashed -> run again",
         "trigger": {"type": "event", "posture": "Reactive", "threshold": 1, "within": 0,
                     "match": match, "match_related": related,
                     "expect": ["prefect.flow-run.Crashed"]},
         "actions": [{"type": "run-deployment", "source": "inferred"}]},
    ]


def ensure_fleet_automations(zombie_after_s: float = ZOMBIE_AFTER_S) -> list[str]:
    """Create the fleet automations on the server unless they exist (by name); their names."""
    from prefect.client.orchestration import get_client
    from prefect.events.schemas.automations import AutomationCore

    names = []
    with get_client(sync_client=True) as client:
        have = {a.name for a in client.read_automations()}
        for spec in fleet_automations(zombie_after_s):
            if spec["name"] not in have:
                client.create_automation(AutomationCore.model_validate(spec))
            names.append(spec["name"])
    return names
