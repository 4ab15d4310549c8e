"""Processing: the steps the flows run (detection into the store, assembly of captures,
solve, composition into xarray results) and the report. The Prefect flows are the public
module ``pipeline.processing.flows`` (it imports prefect, so this face does not).
"""

from pipeline.processing._compose import (
    compose_results,
    export_csv,
    export_netcdf,
)
from pipeline.processing._report import (
    PAPER_RESULTS,
    read_truth,
    rmse_table,
    write_report,
)
from pipeline.processing._steps import (
    SLOW_SHIMMER_RATIO,
    assemble,
    burst_scatter_sigma_deg,
    detect_frames,
    effective_corner_sigma_px,
    load_campaign_for,
    pending_detection,
    shrunk_sigma_px,
    solve_method,
    tilt_sigma_note,
)

__all__ = [
    "PAPER_RESULTS",
    "SLOW_SHIMMER_RATIO",
    "assemble",
    "burst_scatter_sigma_deg",
    "compose_results",
    "detect_frames",
    "effective_corner_sigma_px",
    "export_csv",
    "export_netcdf",
    "load_campaign_for",
    "pending_detection",
    "read_truth",
    "rmse_table",
    "shrunk_sigma_px",
    "solve_method",
    "tilt_sigma_note",
    "write_report",
]
