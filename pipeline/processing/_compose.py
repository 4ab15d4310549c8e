"""Method results → the contract's ``results/<method>`` xarray datasets, CSV and NetCDF.

Pure functions except the two exporters at the end.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
from pathlib import Path

import numpy as np
import xarray as xr

from pipeline import __version__
from pipeline.core import MethodResult, Quality, flag_attrs

TIME_ENCODING = {"units": "microseconds since 1970-01-01", "dtype": "int64",
                 "calendar": "proleptic_gregorian"}

_AXES = ("x", "y", "z")
_DISP_NAMES = {"x": "right", "y": "down", "z": "away from the camera"}


def _var(data, units: str, long_name: str, dims=("capture",), **attrs) -> xr.Variable:
    return xr.Variable(dims, np.asarray(data), {"units": units, "long_name": long_name, **attrs})


def compose_results(
    result: MethodResult,
    *,
    capture: np.ndarray,
    time_us: np.ndarray,
    synced: dict[str, np.ndarray] | None = None,
    provenance: dict | None = None,
) -> xr.Dataset:
    """Build ``results/<method>``: dims capture (and target when several are monitored)."""
    targets = list(result.displacement_mm)
    multi = len(targets) > 1
    dims = ("capture", "target") if multi else ("capture",)

    def per_target(d: dict[str, np.ndarray], axis: int | None = None) -> np.ndarray:
        cols = [d[t] if axis is None else d[t][:, axis] for t in targets]
        return np.stack(cols, axis=1) if multi else cols[0]

    data: dict[str, xr.Variable] = {}
    for i, ax in enumerate(_AXES):
        data[f"d{ax}_mm"] = _var(per_target(result.displacement_mm, i), "mm",
                                 f"displacement along the moving target's {ax} axis ({_DISP_NAMES[ax]}), "
                                 "since the reference capture", dims)
        data[f"s{ax}_mm"] = _var(per_target(result.sigma_mm, i), "mm",
                                 f"one-sigma uncertainty of d{ax}_mm", dims)
    if result.level_displacement_mm is not None:
        level_names = {"x": "horizontal along the target's x axis", "y": "vertical, positive down",
                       "z": "horizontal, completing the right-handed frame"}
        for i, ax in enumerate(_AXES):
            data[f"level_d{ax}_mm"] = _var(per_target(result.level_displacement_mm, i), "mm",
                                           f"displacement in the level frame: {level_names[ax]}", dims)
            if result.level_sigma_mm is not None:
                data[f"level_s{ax}_mm"] = _var(per_target(result.level_sigma_mm, i), "mm",
                                               f"one-sigma uncertainty of level_d{ax}_mm", dims)
    for i, ax in enumerate(_AXES):
        data[f"camera_t{ax}_mm"] = _var(result.camera_t_mm[:, i], "mm",
                                        f"camera centre motion along the reference camera's {ax} axis")
        data[f"camera_r{ax}_deg"] = _var(result.camera_r_deg[:, i], "deg",
                                         f"camera rotation since the reference capture, {ax} component "
                                         "of the rotation vector")
    data["reproj_rms_px"] = _var(result.reproj_rms_px, "px", "RMS reprojection residual of the corners used")
    for name, used in result.corners_used.items():
        data[f"corners_{name}"] = _var(np.asarray(used, dtype=np.int16), "1",
                                       f"corners of target {name!r} used in the solve")
    for name, values in (result.extras or {}).items():
        units, long_name = _EXTRA_ATTRS.get(name, ("1", name.replace("_", " ")))
        data[name] = _var(values, units, long_name)
    for name, values in (synced or {}).items():
        units, long_name = _SYNC_ATTRS.get(name, ("1", name.replace("_", " ")))
        data[name] = _var(values, units, long_name)
    data["quality"] = xr.Variable(("capture",), np.asarray(result.quality, dtype=np.int8),
                                  flag_attrs(Quality, "quality of the capture's result"))

    coords = {
        "capture": ("capture", np.asarray(capture, dtype=np.int64), {"long_name": "capture number", "units": "1"}),
        "time": ("capture", np.asarray(time_us, dtype="datetime64[us]"),
                 {"long_name": "capture time (mean of its frames), UTC"}),
    }
    if multi:
        coords["target"] = ("target", np.array(targets, dtype=object), {"long_name": "monitored target"})
    attrs = {
        "title": f"hivbdm displacement results, method {result.method}",
        "method": result.method,
        "hivbdm_version": __version__,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "frame_convention": "displacement of the moving target's origin since the reference capture, "
                            "in the moving target's frame at the reference capture (x right, y down, "
                            "z away from the camera)",
        "notes": "\n".join(result.notes),
        **(provenance or {}),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


def provenance_attrs(*, method: str, campaign_yaml: str, config_hash: str, options,
                     noise_model: dict, capture: np.ndarray, code_revision: str,
                     run_id: str, kind: str, name: str | None = None,
                     reference_capture: int | None = None) -> dict:
    """The provenance of one result version: flat attributes (JSON text for the nested ones,
    so NetCDF export keeps them). ``campaign_yaml`` is the effective configuration, already
    redacted; ``options`` the ``SolveOptions`` the solver ran with."""
    capture = np.asarray(capture)
    return {
        "method": method,
        "code_revision": code_revision,
        "config_yaml": campaign_yaml,
        "config_hash": config_hash,
        "solve_options": json.dumps(dataclasses.asdict(options), sort_keys=True, default=_jsonable),
        "noise_model": json.dumps(noise_model, sort_keys=True, default=_jsonable),
        "first_capture": int(capture.min()) if capture.size else -1,
        "last_capture": int(capture.max()) if capture.size else -1,
        "run_id": run_id,
        "kind": kind,
        "name": name or "",
        **({} if reference_capture is None else {"reference_capture": int(reference_capture)}),
    }


def _jsonable(value):
    """numpy scalars and arrays in options (e.g. intrinsics sigmas) as plain JSON values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


_SYNC_ATTRS = {
    "tilt_x_deg": ("deg", "CX-1 tilt of the sensor x axis above horizontal, burst mean"),
    "tilt_y_deg": ("deg", "CX-1 tilt of the sensor y axis above horizontal, burst mean"),
    "temperature_c": ("degC", "CX-1 temperature, burst mean"),
    "lvdt_mm": ("mm", "LVDT displacement, burst mean"),
    "frames_used": ("1", "frames of the burst used"),
    "frames_rejected": ("1", "frames of the burst rejected as outliers or unreadable"),
}
_EXTRA_ATTRS = {
    "tilt_residual_deg": ("deg", "difference between measured and estimated tilt"),
}


# --- exporters -------------------------------------------------------------------------------

_LEAD = ["dx_mm", "dy_mm", "dz_mm", "sx_mm", "sy_mm", "sz_mm"]


def results_table(ds: xr.Dataset) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the contract's CSV: time,capture,dx..sz then the rest; NaN empty."""
    rest = [v for v in ds.data_vars if v not in _LEAD]
    multi = "target" in ds.dims
    header = ["time", "capture"] + (["target"] if multi else []) + _LEAD + rest
    times = ds["time"].values.astype("datetime64[us]")
    targets = list(ds["target"].values) if multi else [None]
    rows = []
    for i, cap in enumerate(ds["capture"].values):
        for j, tgt in enumerate(targets):
            row = [np.datetime_as_string(times[i], unit="us") + "Z", str(int(cap))]
            if multi:
                row.append(str(tgt))
            for name in _LEAD + rest:
                var = ds[name]
                v = var.values[i, j] if var.ndim == 2 else var.values[i]
                row.append(_fmt(v))
            rows.append(row)
    return header, rows


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else f"{v:.6g}"
    return str(v)


def export_csv(ds: xr.Dataset, path: str | Path) -> None:
    header, rows = results_table(ds)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.write(",".join(header) + "\n")
        fh.writelines(",".join(row) + "\n" for row in rows)


def export_netcdf(ds: xr.Dataset, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    out = ds.copy()
    out["time"].encoding.update(TIME_ENCODING)
    if "target" in out.coords:
        out = out.assign_coords(target=out["target"].astype(str))
    out.to_netcdf(path)
