"""Incremental processing: which captures a run solves, and the appended result. Pure functions.

A run is incremental when the method's current result was solved with the same effective
configuration (hash of the campaign text) and reference capture, and every capture detected
since comes after its last row. It then solves an anchored window — the reference capture,
the last ``processing.overlap_captures`` solved captures and the new ones — and appends the
new rows to the current result, whose earlier rows stay as they are. The graph holds the
intrinsics at the estimate of the last batch (the result's ``solved_intrinsics`` attribute):
a window of a few captures cannot refine them, and holding them keeps the appended rows in
the frame of the rows before. Why a window and not iSAM2: every flow run is a fresh process,
and an iSAM2 Bayes tree cannot be stored; rebuilding it means a batch solve of the whole
campaign, the cost an incremental run is there to avoid (docs/estimation.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import xarray as xr

BATCH, INCREMENTAL, UP_TO_DATE = "batch", "incremental", "up to date"
MODES = ("auto", "batch")


@dataclass(frozen=True, eq=False)
class RunPlan:
    """What one method's run does: ``kind`` (BATCH, INCREMENTAL or UP_TO_DATE) and why;
    for an incremental run the current result ``previous``, the capture numbers to solve
    (``window``, sorted, the reference among them) and those to append (``new``)."""

    kind: str
    reason: str
    previous: xr.Dataset | None = None
    window: np.ndarray | None = None
    new: np.ndarray | None = None

    @property
    def held(self) -> Mapping:
        """The attributes of the current result an incremental solve keeps (intrinsics)."""
        return {} if self.previous is None else self.previous.attrs


def plan_kind(attrs: Mapping | None, solved: np.ndarray | None, detected: np.ndarray, *,
              config_hash: str, reference: int, mode: str = "auto", enabled: bool = True,
              needs: tuple[str, ...] = ()) -> tuple[str, str]:
    """(kind, reason): whether a run can append to the current result (``attrs`` and its
    capture numbers ``solved``; None when there is none) given the detected captures.

    ``needs``: attributes the method must find in the current result to append (the graph's
    intrinsics estimate)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "batch":
        return BATCH, "batch re-solve requested"
    if not enabled:
        return BATCH, "processing.incremental is off"
    if attrs is None or solved is None or not len(solved):
        return BATCH, "no current result"
    if attrs.get("config_hash") != config_hash:
        return BATCH, "the configuration changed since the current result"
    if int(attrs.get("reference_capture", -1)) != reference:
        return BATCH, f"the reference capture changed to {reference}"
    missing = [k for k in needs if k not in attrs]
    if missing:
        return BATCH, f"the current result has no {', '.join(missing)}"
    unsolved = np.setdiff1d(detected, solved)
    if not len(unsolved):
        return UP_TO_DATE, "no new captures"
    if unsolved.min() <= solved.max():
        return BATCH, f"capture {int(unsolved.min())} arrived before the last solved one"
    return INCREMENTAL, f"captures {int(unsolved.min())}–{int(unsolved.max())} appended"


def increment_window(solved: np.ndarray, detected: np.ndarray, reference: int,
                     overlap: int) -> tuple[np.ndarray, np.ndarray]:
    """(window, new) capture numbers: the reference, the last ``overlap`` solved captures and
    the new ones (detected after the last solved capture)."""
    solved = np.sort(np.asarray(solved, dtype=np.int64))
    new = np.unique(np.asarray(detected, dtype=np.int64)[detected > solved.max()])
    tail = solved[solved != reference][-overlap:] if overlap else solved[:0]
    return np.union1d(np.union1d(tail, new), [reference]), new


def append_rows(previous: xr.Dataset, window: xr.Dataset, new: np.ndarray) -> xr.Dataset:
    """The current result with the window's rows of the ``new`` captures appended; earlier
    rows unchanged, attributes the window's (this run's provenance)."""
    rows = window.sel(capture=np.asarray(new, dtype=np.int64))
    prev = previous.drop_encoding() if hasattr(previous, "drop_encoding") else previous
    out = xr.concat([prev, rows], dim="capture", data_vars="all", coords="minimal",
                    compat="override", join="outer", combine_attrs="override")
    for name, var in out.variables.items():           # variables the old rows lacked are NaN
        source = rows if name in rows.variables else prev
        var.attrs = dict(source[name].attrs)
    out.attrs = dict(window.attrs)
    return out


def range_attrs(kind: str, capture: np.ndarray, appended: np.ndarray, solved: int) -> dict:
    """The attributes that say what a run wrote: ``kind`` (batch | incremental), the result's
    capture range, the captures this run appended and how many it solved."""
    capture, appended = np.asarray(capture), np.asarray(appended)
    return {"kind": kind, "first_capture": int(capture.min()), "last_capture": int(capture.max()),
            "appended_first_capture": int(appended.min()), "appended_last_capture": int(appended.max()),
            "solved_captures": int(solved)}
