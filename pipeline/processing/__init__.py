"""Processing: the steps the flows run (detection into the store, assembly of captures,
solve, composition into xarray results) and the report. Assembly is pure
(``assemble_captures``: store records in, ``AssembledCaptures`` out); ``assemble`` is its
store-reading shell. The Prefect flows are the public module ``pipeline.processing.flows``
(it imports prefect, so this face does not).
"""

from pipeline.config import SLOW_SHIMMER_RATIO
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
)
from pipeline.processing._incremental import (
    BATCH,
    INCREMENTAL,
    MODES,
    UP_TO_DATE,
    RunPlan,
    append_rows,
    increment_window,
    plan_kind,
)
from pipeline.processing._report import (
    PAPER_RESULTS,
    read_truth,
    rmse_table,
    write_report,
)
from pipeline.processing._steps import (
    LoadedRun,
    assemble,
    check_methods,
    detect_frames,
    load_campaign_for,
    open_run,
    pending_detection,
    plan_run,
    solve_method,
    solve_options,
    store_result,
    summarize,
)

__all__ = [
    "BATCH",
    "INCREMENTAL",
    "MODES",
    "PAPER_RESULTS",
    "SLOW_SHIMMER_RATIO",
    "UP_TO_DATE",
    "AssembledCaptures",
    "BurstMeans",
    "LoadedRun",
    "RunPlan",
    "append_rows",
    "assemble",
    "assemble_captures",
    "average_bursts",
    "burst_scatter_sigma_deg",
    "check_methods",
    "compose_results",
    "corner_sigmas_px",
    "detect_frames",
    "effective_corner_sigma_px",
    "export_csv",
    "export_netcdf",
    "increment_window",
    "load_campaign_for",
    "open_run",
    "pending_detection",
    "plan_kind",
    "plan_run",
    "read_truth",
    "rmse_table",
    "shrunk_sigma_px",
    "solve_method",
    "solve_options",
    "store_result",
    "summarize",
    "tilt_sigma_note",
    "window_means",
    "write_report",
]
