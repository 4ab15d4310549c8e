"""Processing: the steps the flows run (detection into the store, assembly of captures,
solve, composition into xarray results), the report and the alerts (``evaluate_alerts`` pure,
``check_alerts`` its store-reading, notifying shell). Assembly is pure
(``assemble_captures``: store records in, ``AssembledCaptures`` out); ``assemble`` is its
store-reading shell. The Prefect flows are the public module ``pipeline.processing.flows``
(it imports prefect, so this face does not).
"""

from pipeline.config import SLOW_SHIMMER_RATIO
from pipeline.processing._alerts import (
    AlertInputs,
    AlertState,
    TargetSeries,
    Transition,
    alert_inputs,
    evaluate_alerts,
    state_from_events,
)
from pipeline.processing._assemble import (
    AssembledCaptures,
    BurstMeans,
    assemble_captures,
    average_bursts,
    burst_scatter_sigma_deg,
    corner_sigmas_px,
    effective_corner_sigma_px,
    shrunk_sigma_px,
    tilt_sigma_note,
    window_means,
)
from pipeline.processing._compose import (
    compose_results,
    export_csv,
    export_netcdf,
    provenance_attrs,
)
from pipeline.processing._notify import (
    check_alerts,
    emit_alert_event,
    notify,
    resolve_notify,
)
from pipeline.processing._report import (
    PAPER_RESULTS,
    read_report_results,
    read_truth,
    rmse_table,
    write_report,
)
from pipeline.processing._report_data import (
    AlertStatus,
    Threshold,
    alert_states,
    break_at_gaps,
    thresholds_from_yaml,
)
from pipeline.processing._steps import (
    LoadedRun,
    assemble,
    check_methods,
    code_revision,
    detect_frames,
    load_campaign_for,
    open_run,
    pending_detection,
    solve_method,
    solve_options,
    store_result,
    summarize,
    version_policy,
)

__all__ = [
    "PAPER_RESULTS",
    "SLOW_SHIMMER_RATIO",
    "AlertInputs",
    "AlertState",
    "AlertStatus",
    "AssembledCaptures",
    "BurstMeans",
    "LoadedRun",
    "TargetSeries",
    "Threshold",
    "Transition",
    "alert_inputs",
    "alert_states",
    "assemble",
    "assemble_captures",
    "average_bursts",
    "break_at_gaps",
    "burst_scatter_sigma_deg",
    "check_alerts",
    "check_methods",
    "code_revision",
    "compose_results",
    "corner_sigmas_px",
    "detect_frames",
    "effective_corner_sigma_px",
    "emit_alert_event",
    "evaluate_alerts",
    "export_csv",
    "export_netcdf",
    "load_campaign_for",
    "notify",
    "open_run",
    "pending_detection",
    "provenance_attrs",
    "read_report_results",
    "read_truth",
    "resolve_notify",
    "rmse_table",
    "shrunk_sigma_px",
    "solve_method",
    "solve_options",
    "state_from_events",
    "store_result",
    "summarize",
    "thresholds_from_yaml",
    "tilt_sigma_note",
    "version_policy",
    "window_means",
    "write_report",
]
