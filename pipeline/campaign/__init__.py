"""`hivbdm campaign serve|status`: multi-day campaigns.

``serve`` runs the acquisition engine continuously (bursts on the campaign's schedule, tilt and
LVDT logged between them), emits a Prefect event per committed capture and serves the
processing flow as a deployment triggered by those events (``pipeline.campaign._serve``), on a
local Prefect server tied to its life (``_server``), putting right what a crash left
(``_recovery``) and recording acquisition gaps (``_gaps``). ``status`` reads the store only, so
it works while ``serve`` runs and after it stopped (``_status``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.campaign._gaps import GapWatch, capture_gap, stale_sensors
from pipeline.campaign._server import (
    ServerHandle,
    prefect_server_command,
    standing_prefect_server,
)
from pipeline.campaign._status import bytes_per_day, status, status_lines
from pipeline.config import load_campaign
from pipeline.core import UserError
from stores import CampaignStore

__all__ = [
    "GapWatch",
    "ServerHandle",
    "bytes_per_day",
    "capture_gap",
    "prefect_server_command",
    "serve",
    "stale_sensors",
    "standing_prefect_server",
    "status",
    "status_lines",
]


def serve(config_path: str, captures: int | None = None) -> int:
    """Acquire and process until Ctrl-C (or, bounded, N captures then one processing run)."""
    campaign = load_campaign(config_path)
    if not campaign.store:
        raise UserError(f"{config_path}: store: required for a campaign")
    from pipeline.acquisition import check_camera

    note = check_camera(campaign, config_path)   # a camera section at odds with it: exit 2 now
    if note:
        print(f"note: {note}", file=sys.stderr)
    store = CampaignStore.create(campaign.store, campaign_yaml=Path(config_path).read_text())
    if captures is not None:
        # bounded run (rehearsals, tests): acquire N captures, then process once, no scheduler
        from pipeline.acquisition import run_acquisition
        from pipeline.processing.flows import run_process

        run_acquisition(campaign, store, captures=captures, check_format=False)
        for method in campaign.processing.methods:
            print(run_process(campaign.store, method=method))
        return 0
    from pipeline.campaign._serve import serve_forever

    return serve_forever(campaign, store)
