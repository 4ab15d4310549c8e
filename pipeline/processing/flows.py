"""Prefect flows: thin tasks around pipeline/process.py (load → detect → solve → compose → store).

Prefect is imported here only. Without ``PREFECT_API_URL`` Prefect starts its temporary local
server (with analytics off: otherwise SQLite 'database is locked' errors appear).
"""

from __future__ import annotations

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

import numpy as np
from prefect import flow, get_run_logger, task

from pipeline.processing import _steps as process
from stores import CampaignStore

DETECT_BATCH_FRAMES = 200   # frames per detection task: bounded memory, visible progress


@task(name="load")
def load_task(store_path: str, config_path: str | None, force: bool) -> dict:

    store = CampaignStore.open(store_path, mode="a")
    _, text = process.load_campaign_for(store, config_path)   # validates before any work
    if force:
        store.clear_detections()
    return {"yaml": text, "pending": process.pending_detection(store),
            "config_path": config_path}


@task(name="detect")
def detect_task(store_path: str, loaded: dict, frames: np.ndarray) -> dict[str, int]:

    store = CampaignStore.open(store_path, mode="a")
    campaign, _ = process.load_campaign_for(store, loaded["config_path"])
    return process.detect_frames(store, campaign, frames)


@task(name="solve")
def solve_task(store_path: str, loaded: dict, method: str, reference: int | None):

    store = CampaignStore.open(store_path, mode="r")
    campaign, _ = process.load_campaign_for(store, loaded["config_path"])
    assembled = process.assemble(store, campaign, reference)
    return assembled, process.solve_method(method, assembled, campaign)


@task(name="store")
def store_task(store_path: str, loaded: dict, method: str, assembled, result) -> str:

    store = CampaignStore.open(store_path, mode="a")
    process.store_result(store, method, result, assembled, loaded["yaml"])
    return process.summarize(method, result)


@flow(name="hivbdm-process", log_prints=True)
def process_flow(store_path: str, methods: list[str], reference: int | None = None,
                 force: bool = False, config_path: str | None = None) -> list[str]:
    """Detect every frame not yet detected, then solve and store each method."""
    logger = get_run_logger()
    try:
        loaded = load_task(store_path, config_path, force)
        pending = loaded["pending"]
        logger.info("%d frames to detect", len(pending))
        for start in range(0, len(pending), DETECT_BATCH_FRAMES):
            batch = pending[start: start + DETECT_BATCH_FRAMES]
            counts = detect_task(store_path, loaded, batch)
            logger.info("detected frames %d–%d: %s", batch[0], batch[-1], counts)
        lines = []
        for method in methods:
            assembled, result = solve_task(store_path, loaded, method, reference)
            lines.append(store_task(store_path, loaded, method, assembled, result))
    except Exception as exc:
        _log_run(store_path, "failed", f"{type(exc).__name__}: {exc}")
        raise
    _log_run(store_path, "completed", "; ".join(lines))
    return lines


def _log_run(store_path: str, kind: str, message: str) -> None:
    """Record the run in the store's event log (read by `hivbdm campaign status`)."""

    try:
        CampaignStore.open(store_path, mode="a").log_event("process", kind, message)
    except Exception:  # noqa: BLE001 - the store may be what failed; the flow state says so
        get_run_logger().warning("could not record the run in %s", store_path)


def run_process(store_path: str, *, method: str = "graph", reference: int | None = None,
                force: bool = False, config: str | None = None) -> str:
    """What `hivbdm process` runs: the flow, and a short summary of what it did."""
    methods = list(process.METHODS) if method == "all" else [method]

    store = CampaignStore.open(store_path, mode="r")   # a missing store is a user error, before Prefect
    campaign, _ = process.load_campaign_for(store, config)
    methods = process.check_methods(methods, campaign, explicit=method != "all")
    return "\n".join(process_flow(store_path, methods, reference, force, config))
