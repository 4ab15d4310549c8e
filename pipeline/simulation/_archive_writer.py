"""Write a scenario as the contract's archive folder, frame by frame (memory does not grow)."""

from __future__ import annotations

import csv
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import yaml

from pipeline.simulation._scenarios import CALIBRATION_VIEWS, Scenario

IMAGE_FORMATS = {"png": ".png", "tiff": ".tiff"}


def iso_utc(time_us: np.ndarray) -> np.ndarray:
    """int64 µs since the epoch -> ISO 8601 UTC strings with microseconds and 'Z'."""
    as_datetime = np.asarray(time_us, dtype=np.int64).astype("datetime64[us]")
    stamps = np.datetime_as_string(as_datetime, unit="us")
    return np.char.add(stamps, "Z")


def frame_file(capture: int, frame: int, image_format: str = "png") -> str:
    """Path of a frame relative to the archive."""
    return f"frames/c{capture:05d}_f{frame:03d}{IMAGE_FORMATS[image_format]}"


def _write_series(path: Path, header: list[str], columns: list[np.ndarray], fmt: list[str]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for row in zip(*columns):
            writer.writerow([spec % v if spec else v for spec, v in zip(fmt, row)])


def _imwrite(path: Path, image: np.ndarray, params: list[int]) -> None:
    if not cv2.imwrite(str(path), image, params):
        raise OSError(f"could not write {path}")


def _after(previous: Future | None, current: Future | None) -> Future | None:
    """Wait for the previous write (re-raising its error) and hand on the current one.

    At most two frames are in memory: the one being encoded and the one just rendered.
    """
    if previous is not None:
        previous.result()
    return current


def write_archive(scenario: Scenario, out_dir, *, image_format: str = "png", bit_depth: int = 8,
                  progress: Callable[[int, int], None] | None = None,
                  calibration_views: int | None = None, oracle: bool = False) -> Path:
    """Write campaign.yaml, frames.csv, frames/, calibration/, tilt.csv, lvdt.csv, truth.csv.

    By default the archive is blind, as a user has it (``Scenario.campaign_dict``): no intrinsics,
    sigmas or processing settings, and ``calibration_views`` (default CALIBRATION_VIEWS)
    photographs of the calibration board in calibration/ for the import to calibrate from.
    ``oracle`` writes the simulator's true settings instead (and no calibration/ unless
    ``calibration_views`` is given): for experiments and for tests of something else.
    Frames are rendered and written one at a time; ``progress(done, total)`` is called after each.
    """
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image_format must be one of {', '.join(IMAGE_FORMATS)}")
    if bit_depth not in (8, 16):
        raise ValueError("bit_depth must be 8 or 16")
    if calibration_views is None:
        calibration_views = 0 if oracle else CALIBRATION_VIEWS
    if not oracle and calibration_views < 1:
        raise ValueError("a blind archive (no intrinsics) needs calibration_views")
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    campaign = scenario.campaign_dict(oracle=oracle)
    with open(out / "campaign.yaml", "w") as f:
        yaml.safe_dump(campaign, f, sort_keys=False, default_flow_style=None)

    tilt = scenario.tilt_series()
    _write_series(out / "tilt.csv", ["time", "tilt_x_deg", "tilt_y_deg", "temperature_c"],
                  [iso_utc(tilt["time_us"]), tilt["tilt_x_deg"], tilt["tilt_y_deg"],
                   tilt["temperature_c"]],
                  ["", "%.6f", "%.6f", "%.3f"])
    lvdt = scenario.lvdt_series()
    _write_series(out / "lvdt.csv", ["time", "displacement_mm"],
                  [iso_utc(lvdt["time_us"]), lvdt["displacement_mm"]], ["", "%.5f"])
    d = scenario.truth_displacement_mm
    _write_series(out / "truth.csv", ["capture", "dx_mm", "dy_mm", "dz_mm"],
                  [np.arange(len(d)), d[:, 0], d[:, 1], d[:, 2]], ["%d", "%.6f", "%.6f", "%.6f"])

    params = [cv2.IMWRITE_PNG_COMPRESSION, 1] if image_format == "png" else []
    if calibration_views:
        (out / "calibration").mkdir(exist_ok=True)
    with ThreadPoolExecutor(max_workers=1) as encoder:      # encode one frame, render the next
        pending = None
        for k in range(calibration_views):
            path = out / "calibration" / f"view_{k:03d}{IMAGE_FORMATS[image_format]}"
            image = scenario.render_calibration(k, bit_depth)
            pending = _after(pending, encoder.submit(_imwrite, path, image, params))
        _after(pending, None)
        total = scenario.frame_time_us.size
        times = iso_utc(scenario.frame_time_us.ravel()).reshape(scenario.frame_time_us.shape)
        with open(out / "frames.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["time", "capture", "file"])
            pending, done = None, 0
            for c in range(scenario.n_captures):
                for k in range(scenario.frames_per_capture):
                    name = frame_file(c, k, image_format)
                    image = scenario.render(c, k, bit_depth)
                    pending = _after(pending, encoder.submit(_imwrite, out / name, image, params))
                    writer.writerow([times[c, k], c, name])
                    done += 1
                    if progress is not None:
                        progress(done, total)
            _after(pending, None)
    return out
