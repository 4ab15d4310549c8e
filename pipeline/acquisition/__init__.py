"""Acquisition: the engine (bursts on schedule, series threads, one clock), its run report,
``hivbdm acquire``, the camera section checked against the camera, the camera clock fit and the
archive import.
"""

from pipeline.acquisition._archive import (
    CALIBRATION_DIR,
    CALIBRATION_WEAK,
    WEAK_NOTE_PREFIX,
    ArchiveError,
    CalibrationAtImport,
    calibrate_at_import,
    check_archive,
    format_time_us,
    import_archive,
    parse_time_us,
    read_archive_table,
)
from pipeline.acquisition._clock import (
    fit_camera_clock,
)
from pipeline.acquisition._command import (
    acquire_command,
    print_progress,
    run_acquisition,
)
from pipeline.acquisition._devices import (
    check_camera,
    format_mismatches,
)
from pipeline.acquisition._engine import (
    Acquisition,
    CaptureCommitted,
    continuous_mode,
)

__all__ = [
    "CALIBRATION_DIR",
    "CALIBRATION_WEAK",
    "WEAK_NOTE_PREFIX",
    "Acquisition",
    "ArchiveError",
    "CalibrationAtImport",
    "CaptureCommitted",
    "acquire_command",
    "calibrate_at_import",
    "check_archive",
    "check_camera",
    "continuous_mode",
    "fit_camera_clock",
    "format_mismatches",
    "format_time_us",
    "import_archive",
    "parse_time_us",
    "print_progress",
    "read_archive_table",
    "run_acquisition",
]
