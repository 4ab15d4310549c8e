"""Archive folders (CONTRACT "Archive folder"): strict CSV reading and idempotent import.

Everything is parsed and checked before the first write, so a malformed archive raises
:class:`ArchiveError` (naming file and line) and leaves the store untouched. Frames are then
streamed a few at a time, each batch committed, so memory does not grow with the archive and
an interrupted import leaves only whole rows; importing again adds only what is missing
(frames keyed on time and file, samples on time).
"""

from __future__ import annotations

import csv
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import yaml

from pipeline.config import ConfigError, line_of, load_campaign
from pipeline.core import FrameStatus, UserError, color_filter_of, redact
from pipeline.detection import luminance
from pipeline.estimation import (
    CALIBRATION_INFLATION,
    Calibration,
    calibrate_images,
    calibration_problems,
    inflated_sigma,
)
from stores import variable_attrs

EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
FRAME_BATCH = 4                  # frames per committed append: a few chunks, bounded memory
SERIES_BATCH = 100_000
FRAME_COLUMNS = {"capture": int, "file": str}
TILT_COLUMNS = {"tilt_x_deg": float, "tilt_y_deg": float, "temperature_c": float}
LVDT_COLUMNS = {"displacement_mm": float}
NOT_SERIES = {"frames.csv", "truth.csv"}
_TYPECODES = {float: "d", int: "q"}
_NUMPY = {float: np.float64, int: np.int64}


class ArchiveError(UserError, ValueError):
    """A missing or malformed archive: ``ARCHIVE/frames.csv:7: bad time '...'``."""


@dataclass(frozen=True)
class ArchiveTable:
    """A CSV table sorted by time with duplicates dropped; ``lines`` are 1-based source lines."""

    file: str
    time_us: np.ndarray
    columns: dict[str, np.ndarray]
    lines: np.ndarray
    duplicates_dropped: int
    was_unsorted: bool

    def __len__(self) -> int:
        return len(self.time_us)


@dataclass
class ImportReport:
    """What an import did; ``summary()`` is the one-line CLI message."""

    archive: str
    frames_added: int = 0
    frames_skipped_existing: int = 0
    duplicates_dropped: int = 0
    unreadable: int = 0
    tilt_added: int = 0
    lvdt_added: int = 0
    samples_skipped_existing: int = 0
    series_added: dict[str, int] = field(default_factory=dict)     # every series section
    duplicates_by_file: dict[str, int] = field(default_factory=dict)
    unsorted_files: list[str] = field(default_factory=list)
    calibration: str = ""          # what calibration at import did ("" when none ran)
    calibration_weak: str = ""     # what to do about a weak calibration ("" when sound)

    def summary(self) -> str:
        dup = ", ".join(f"{Path(f).name} {n}" for f, n in self.duplicates_by_file.items() if n)
        other = ", ".join(f"{s} {n}" for s, n in self.series_added.items() if s not in ("tilt", "lvdt"))
        return (f"{self.archive}: {self.frames_added} frames added "
                f"({self.unreadable} unreadable, {self.frames_skipped_existing} already in the store), "
                f"{self.tilt_added} tilt and {self.lvdt_added} LVDT samples added"
                + (f", {other}" if other else "")
                + (f" ({self.samples_skipped_existing} samples already in the store)"
                   if self.samples_skipped_existing else "")
                + f"; {self.duplicates_dropped} duplicate rows dropped" + (f" ({dup})" if dup else "")
                + (f"; sorted {', '.join(Path(f).name for f in self.unsorted_files)}"
                   if self.unsorted_files else "")
                + (f"; {self.calibration}" if self.calibration else "")
                + (f"\nWARNING: {self.calibration_weak}" if self.calibration_weak else ""))


@dataclass(frozen=True)
class ArchivePlan:
    """A checked archive: its YAML text, frame table and one table per series section."""

    root: Path
    campaign_yaml: str
    frames: ArchiveTable
    series: dict[str, ArchiveTable]


# ---- CSV ---------------------------------------------------------------------------------

def parse_time_us(text: str) -> int:
    """ISO 8601 UTC (``2026-06-01T08:00:00.100000Z`` or an explicit offset) → int64 µs, exact."""
    dt = datetime.fromisoformat(text.strip())
    if dt.tzinfo is None:
        raise ValueError("no time zone (expected UTC with a trailing Z)")
    delta = dt - EPOCH
    return (delta.days * 86_400 + delta.seconds) * 1_000_000 + delta.microseconds


def format_time_us(time_us: int) -> str:
    """int64 µs → ISO 8601 UTC with microseconds and a Z (the archive's format)."""
    seconds, micros = divmod(int(time_us), 1_000_000)
    dt = datetime.fromtimestamp(seconds, UTC)
    return dt.strftime("%Y-%m-%dT%H:%M:%S") + f".{micros:06d}Z"


def _convert(kind: type, text: str, optional: bool):
    text = text.strip()
    if text == "":
        if kind is float and optional:
            return np.nan
        raise ValueError("empty")
    value = kind(text)
    if kind is float and not np.isfinite(value) and not optional:
        raise ValueError("not finite")
    return value


def read_archive_table(path, columns: dict[str, type], *, key: tuple[str, ...] = ("time",),
                       optional: tuple[str, ...] = ()) -> ArchiveTable:
    """Read a ``time,...`` CSV strictly, sort it by time and drop rows repeating ``key``.

    ``columns`` maps the other column names to ``float``, ``int`` or ``str``; names in
    ``optional`` may be absent from the header or empty (NaN). Extra columns are ignored.
    Raises ArchiveError ``file:line: what`` on the first bad cell.
    """
    path = Path(path)
    if not path.is_file():
        raise ArchiveError(f"{path}: missing")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = _header(reader, path, columns, optional)
            times, values, lines = _parse_rows(reader, header, path, columns, optional)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ArchiveError(f"{path}: cannot read ({exc})") from None
    return _sorted_unique(path, np.frombuffer(times, np.int64), values, columns,
                          np.frombuffer(lines, np.int64), key)


def _parse_rows(reader, header, path, columns, optional):
    """Time, converted columns and source line of every non-blank row (8 bytes per number)."""
    times, lines = array("q"), array("q")
    values = {name: array(_TYPECODES[kind]) if kind in _TYPECODES else [] for name, kind in columns.items()}
    for row in reader:
        if not row or all(not c.strip() for c in row):
            continue
        line = reader.line_num
        if len(row) != len(header):
            raise ArchiveError(f"{path}:{line}: expected {len(header)} fields, got {len(row)}")
        cells = dict(zip(header, row))
        try:
            times.append(parse_time_us(cells["time"]))
        except ValueError as exc:
            raise ArchiveError(f"{path}:{line}: bad time {cells['time']!r} ({exc})") from None
        for name, kind in columns.items():
            cell = cells.get(name, "")
            try:
                values[name].append(_convert(kind, cell, name in optional))
            except (ValueError, OverflowError):
                raise ArchiveError(f"{path}:{line}: bad {name} {cell!r} "
                                   f"(expected {kind.__name__})") from None
        lines.append(line)
    return times, values, lines


def _header(reader, path: Path, columns: dict[str, type], optional: tuple[str, ...]) -> list[str]:
    for row in reader:
        if row and any(c.strip() for c in row):
            header = [c.strip() for c in row]
            break
    else:
        raise ArchiveError(f"{path}:1: empty file (expected a header starting with 'time')")
    missing = [n for n in ("time", *columns) if n not in header and n not in optional]
    if missing:
        raise ArchiveError(f"{path}:{reader.line_num}: header lacks column(s) {', '.join(missing)}")
    return header


def _sorted_unique(path, time_us, values, columns, lines, key) -> ArchiveTable:
    """Stable sort by time, then keep the first row of each key."""
    cols = {n: (np.frombuffer(v, _NUMPY[columns[n]]) if isinstance(v, array) else np.array(v, str))
            for n, v in values.items()}
    order = np.argsort(time_us, kind="stable")
    unsorted = bool(np.any(order != np.arange(len(order))))
    if tuple(key) == ("time",):
        t = time_us[order]
        keep = order[np.r_[True, t[1:] != t[:-1]]] if len(t) else order
    else:
        seen, kept = set(), []
        for i in order:
            k = tuple(time_us[i] if n == "time" else cols[n][i] for n in key)
            if k not in seen:
                seen.add(k)
                kept.append(i)
        keep = np.array(kept, np.int64)
    return ArchiveTable(str(path), time_us[keep], {n: a[keep] for n, a in cols.items()},
                        lines[keep], len(order) - len(keep), unsorted)


# ---- archive ------------------------------------------------------------------------------

def _campaign(root: Path) -> tuple[str, dict]:
    """The campaign YAML text and its top-level mapping, validated by pipeline.config."""
    path = root / "campaign.yaml"
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ArchiveError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        load_campaign(path, validate_plugins=False)
    except ConfigError as exc:
        raise ArchiveError(str(exc)) from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ArchiveError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(raw, dict):
        raise ArchiveError(f"{path}:1: expected a mapping of campaign keys")
    calibration = (raw.get("camera") or {}).get("calibration")
    if isinstance(calibration, str) and not _inside(root, calibration):
        line = line_of(yaml.compose(text), ("camera", "calibration"))
        raise ArchiveError(f"{path}:{line}: camera.calibration: {calibration!r} leaves the archive folder")
    return text, raw


def _inside(root: Path, relative: str) -> bool:
    """Whether ``root/relative`` (symlinks followed) stays in ``root``: archive paths may not
    point at ``../``, absolute paths or links out of the archive folder."""
    try:
        return (root / relative).resolve().is_relative_to(root.resolve())
    except (OSError, ValueError):            # a NUL byte, a name too long, a link loop
        return False


def _check_frame_paths(root: Path, frames: ArchiveTable) -> None:
    for file, line in zip(frames.columns["file"], frames.lines):
        if not _inside(root, str(file)):
            raise ArchiveError(f"{frames.file}:{line}: file {str(file)!r} leaves the archive folder "
                               "(or is not a usable path)")


def _series_columns(path: Path) -> dict[str, type]:
    """All non-time columns of a third-party series CSV, as floats."""
    with open(path, newline="", encoding="utf-8") as fh:
        header = next(csv.reader(fh), [])
    return {c.strip(): float for c in header if c.strip() and c.strip() != "time"}


def plan_archive(archive_dir) -> ArchivePlan:
    """Read and check everything of an archive without touching any store."""
    root = Path(archive_dir)
    if not root.is_dir():
        raise ArchiveError(f"{root}: not a folder")
    text, raw = _campaign(root)
    frames = read_archive_table(root / "frames.csv", FRAME_COLUMNS, key=("time", "file"))
    _check_frame_paths(root, frames)
    series = {}
    for section, columns in (("tilt", TILT_COLUMNS), ("lvdt", LVDT_COLUMNS)):
        path = root / f"{section}.csv"
        if path.is_file():
            optional = ("temperature_c",) if section == "tilt" else ()
            series[section] = read_archive_table(path, columns, optional=optional)
        elif isinstance(raw.get(section), dict):
            raise ArchiveError(f"{path}: missing (campaign.yaml has a {section!r} section)")
    for section, value in raw.items():
        path = root / f"{section}.csv"
        if section not in series and isinstance(value, dict) and "plugin" in value \
                and section != "camera" and path.is_file() and path.name not in NOT_SERIES:
            series[section] = read_archive_table(path, _series_columns(path))
    return ArchivePlan(root, text, frames, series)


def check_archive(archive_dir) -> str:
    """Check an archive (ArchiveError naming file and line); return its campaign YAML text."""
    return plan_archive(archive_dir).campaign_yaml


def read_image(path: Path) -> tuple[np.ndarray | None, str]:
    """An 8- or 16-bit grayscale image, or (None, why) when it cannot be used."""
    import cv2

    try:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        return None, f"cannot decode ({exc})"
    if image is None:
        try:
            return None, "cannot read image" if path.is_file() else "file not found"
        except OSError as exc:                 # a name too long for the file system
            return None, f"cannot read ({exc.strerror or exc})"
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype not in (np.uint8, np.uint16):
        return None, f"unsupported pixel type {image.dtype} (need 8- or 16-bit)"
    return image, ""


def _frame_format(plan: ArchivePlan, store) -> tuple[tuple[int, int], np.dtype]:
    """Frame shape and dtype: the store's if it has frames, else the first readable image.

    A first image whose size disagrees with campaign.yaml's camera width/height is an error:
    the intrinsics would describe another sensor.
    """
    if len(store.frame_index("camera")):
        frame = store.read_frame("camera", 0)
        return frame.shape, frame.dtype
    import yaml

    camera = (yaml.safe_load(plan.campaign_yaml) or {}).get("camera") or {}
    size = (int(camera["height"]), int(camera["width"])) if {"width", "height"} <= camera.keys() else None
    for i, file in enumerate(plan.frames.columns["file"]):
        image, _ = read_image(plan.root / file)
        if image is None:
            continue
        if size is not None and image.shape != size:
            raise ArchiveError(f"{plan.frames.file}:{plan.frames.lines[i]}: {file} is "
                               f"{image.shape[1]}x{image.shape[0]} but campaign.yaml camera is "
                               f"{size[1]}x{size[0]}")
        return image.shape, image.dtype
    if size is not None:
        return size, np.dtype(np.uint8)
    raise ArchiveError(f"{plan.frames.file}: no readable frame and no camera width/height")


def import_archive(archive_dir, store, *, progress: Callable[[int, int], None] | None = None) -> ImportReport:
    """Load an archive folder into ``store`` (idempotent); see the module docstring."""
    plan = plan_archive(archive_dir)
    shape, dtype = _frame_format(plan, store)
    report = ImportReport(archive=str(plan.root))
    _record_table_repairs(plan, store, report)
    if store.campaign_yaml() in (None, redact(plan.campaign_yaml)):   # the store keeps it redacted
        calibrated = calibrate_at_import(plan.root, plan.campaign_yaml)
        if calibrated is not None:
            store.set_campaign_yaml(calibrated.campaign_yaml)
            report.calibration = calibrated.message
            store.log_event("import", "calibrated", calibrated.message)
            if calibrated.weak:
                report.calibration_weak = calibrated.weak
                store.log_event("import", CALIBRATION_WEAK, calibrated.weak)
        elif store.campaign_yaml() is None:
            store.set_campaign_yaml(plan.campaign_yaml)
    elif store.campaign_yaml() != redact(plan.campaign_yaml):
        store.log_event("import", "config_differs",
                        f"{plan.root}/campaign.yaml differs from the store's campaign YAML (kept the store's)")
    for section, table in plan.series.items():
        added = _import_series(store, section, table, report)
        report.series_added[section] = added
    report.tilt_added = report.series_added.get("tilt", 0)
    report.lvdt_added = report.series_added.get("lvdt", 0)
    _import_frames(plan, store, shape, dtype, report, progress)
    store.log_event("import", "archive", report.summary())
    return report


CALIBRATION_DIR = "calibration"
CALIBRATION_WEAK = "calibration_weak"      # the import event (and results note) of a weak calibration
WEAK_NOTE_PREFIX = "calibration weak:"


def calibration_board(campaign: dict) -> tuple[int, int, float]:
    """(cols, rows, square_mm) of the board seen in calibration/: camera.calibration_board (a
    target's name or the board itself), else the moving target's, else the first target's."""
    targets = campaign.get("targets") or {}
    board = (campaign.get("camera") or {}).get("calibration_board")
    if isinstance(board, dict):
        return int(board["cols"]), int(board["rows"]), float(board["square_mm"])
    if isinstance(board, str):
        t = targets[board]                     # the schema checked that it names a target
        return int(t["cols"]), int(t["rows"]), float(t["square_mm"])
    if not targets:
        raise ArchiveError("campaign.yaml: no targets, so no board to calibrate with")
    moving = [t for t in targets.values() if t.get("role", "moving") == "moving"]
    t = (moving or list(targets.values()))[0]
    return int(t["cols"]), int(t["rows"]), float(t["square_mm"])


@dataclass(frozen=True)
class CalibrationAtImport:
    """What calibrate_at_import did: the campaign YAML with the intrinsics, the summary line, and
    the weak-calibration line ("" when the calibration is sound)."""

    campaign_yaml: str
    message: str
    weak: str = ""
    calibration: Calibration | None = None     # the calibration itself, its own sigmas


BOARD_SHAPES = {"quadric": "a quadric sheet", "points": "every corner free"}


def calibrate_at_import(root: Path, campaign_yaml: str) -> CalibrationAtImport | None:
    """When campaign.yaml has no camera.intrinsics but a calibration folder exists (camera.calibration,
    default calibration/), calibrate (pipeline/estimation/_calibrate.py, k3 fixed at 0: monitoring
    lenses are narrow) and return the YAML with camera.intrinsics and camera.intrinsics_sigma set;
    None when there is nothing to do. A weak calibration (``calibration_problems``) stores
    inflated sigmas (``inflated_sigma``) and says what to do; an unusable folder is an ArchiveError."""
    campaign = yaml.safe_load(campaign_yaml) or {}
    camera = campaign.get("camera") or {}
    folder = Path(root) / (camera.get("calibration") or CALIBRATION_DIR)
    if camera.get("intrinsics") is not None or not folder.is_dir():
        return None
    cols, rows, square_mm = calibration_board(campaign)
    try:
        pattern = archive_color_filter(campaign_yaml)
        cal = calibrate_images(folder, cols, rows, square_mm, flags=cv2.CALIB_FIX_K3,
                               prepare=None if pattern is None else partial(luminance,
                                                                            color_filter=pattern))
    except (ValueError, OSError) as exc:
        raise ArchiveError(f"{folder}: calibration failed: {exc}; put 8 or more photographs of the "
                           f"{cols}x{rows} board (camera.calibration_board) in it, or give "
                           "camera.intrinsics") from None
    problems = calibration_problems(cal)
    sigma = inflated_sigma(cal.sigma, cal.intrinsics, problems)
    i = cal.intrinsics
    camera["intrinsics"] = {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy,
                            "dist": [float(d) for d in i.dist]}
    camera["intrinsics_sigma"] = {k: float(v) for k, v in sigma.items()}
    campaign["camera"] = camera
    text = yaml.safe_dump(campaign, sort_keys=False, default_flow_style=None)
    msg = (f"calibrated from {len(cal.used)} images in {folder} ({len(cal.rejected)} rejected, RMS "
           f"{cal.rms_px:.3f} px, {cal.coverage:.0%} of the frame, views "
           f"{cal.tilt_spread_deg:.0f} deg apart"
           + (f", board not flat: its shape estimated ({BOARD_SHAPES[cal.board_model]}), "
              f"{cal.board_bow_mm:.2f} mm out of plane" if cal.board_released else "")
           + f"): fx {i.fx:.1f}±{sigma['fx']:.1f}, "
           f"fy {i.fy:.1f}±{sigma['fy']:.1f}, "
           f"cx {i.cx:.1f}±{sigma['cx']:.1f}, cy {i.cy:.1f}±{sigma['cy']:.1f} px; stored in the "
           "store's campaign YAML")
    weak = ""
    if problems:
        weak = (f"{WEAK_NOTE_PREFIX} {'; '.join(problems.values())}; its sigmas were multiplied "
                f"by {CALIBRATION_INFLATION ** len(problems):g} and floored (docs/estimation.md): "
                "photograph the board 8 or more times, filling the frame's corners and tilted "
                "20-40 deg in varied directions, then import into a new store")
    return CalibrationAtImport(text, msg, weak, cal)


def _record_table_repairs(plan: ArchivePlan, store, report: ImportReport) -> None:
    for table in (plan.frames, *plan.series.values()):
        report.duplicates_by_file[table.file] = table.duplicates_dropped
        report.duplicates_dropped += table.duplicates_dropped
        if table.duplicates_dropped:
            store.log_event("import", "duplicates", f"{table.file}: {table.duplicates_dropped} "
                            "duplicate row(s) dropped")
        if table.was_unsorted:
            report.unsorted_files.append(table.file)
            store.log_event("import", "unsorted", f"{table.file}: rows sorted by time")


def _import_series(store, section: str, table: ArchiveTable, report: ImportReport) -> int:
    """Append the samples whose time is not yet in ``raw/<section>``; return how many."""
    if section in store.sections():
        new = ~np.isin(table.time_us, store.read_series(section).time_us)
    else:
        new = np.ones(len(table), bool)
    report.samples_skipped_existing += int((~new).sum())
    rows = np.flatnonzero(new)
    declared = {n: _declared_units(n) for n in table.columns}
    for start in range(0, len(rows), SERIES_BATCH):
        sel = rows[start:start + SERIES_BATCH]
        store.append_series(section, table.time_us[sel],
                            {n: a[sel] for n, a in table.columns.items()}, variables=declared)
    return len(rows)


def _declared_units(name: str) -> tuple[str, str]:

    try:
        attrs = variable_attrs(name, None)
    except ValueError:
        return ("1", name.replace("_", " "))
    return attrs["units"], attrs["long_name"]


def archive_color_filter(campaign_yaml: str) -> str | None:
    """The Bayer pattern of an archive's frames from its (validated) ``camera.color``; None for
    mono: a colour camera's PNG/TIFF frames are its raw mosaic, stored as they are."""
    camera = (yaml.safe_load(campaign_yaml) or {}).get("camera") or {}
    return color_filter_of(camera.get("color", "mono"))


def _import_frames(plan, store, shape, dtype, report: ImportReport, progress) -> None:
    """Stream frames in committed batches of FRAME_BATCH, skipping those already stored."""
    table = plan.frames
    index = store.frame_index("camera")
    existing = set(zip(index.time_us.tolist(), index.source.tolist()))
    todo = [i for i in range(len(table))
            if (int(table.time_us[i]), str(table.columns["file"][i])) not in existing]
    report.frames_skipped_existing = len(table) - len(todo)
    buffer = np.zeros((FRAME_BATCH, *shape), dtype)
    color_filter = archive_color_filter(plan.campaign_yaml)
    for start in range(0, len(todo), FRAME_BATCH):
        rows = todo[start:start + FRAME_BATCH]
        status = np.zeros(len(rows), np.int8)
        for k, i in enumerate(rows):
            file = str(table.columns["file"][i])
            image, why = read_image(plan.root / file)
            if image is not None and (image.shape != shape or image.dtype != dtype):
                image, why = None, f"{image.shape} {image.dtype} differs from {shape} {dtype}"
            if image is None:
                buffer[k] = 0
                status[k] = FrameStatus.UNREADABLE
                report.unreadable += 1
                store.log_event("camera", "unreadable", f"{plan.root / file} "
                                f"({table.file}:{table.lines[i]}): {why}")
            else:
                buffer[k] = image
        store.append_frames("camera", buffer[:len(rows)], table.time_us[rows],
                            table.columns["capture"][rows], status,
                            source=table.columns["file"][rows], color_filter=color_filter)
        report.frames_added += len(rows)
        if progress is not None:
            progress(report.frames_added, len(todo))
