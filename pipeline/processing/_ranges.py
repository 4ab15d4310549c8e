"""Detection cut into capture ranges: the plan (pure), one range's detection (reads frames,
writes nothing) and the ordered append of its rows.

A range is whole consecutive captures of the frames a run detects. The first range starts its
tracker from the last stored detections (what the previous run left); every later range starts
from scratch (the tracker's own search: ROI, wider, full frame) on its first frame. The cut
depends only on the frames and ``processing.detect_range_captures``, never on where or how many
ranges run at once, so the detections are the same bit for bit in-process or on any number of
Dask workers. A range returns its rows; the flow appends them to the store in range order.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.config import Campaign
from pipeline.core import FrameStatus
from pipeline.detection import DETECTOR_VERSION, TargetSpec, Tracker, luminance
from stores import CorruptFrameError

log = logging.getLogger("hivbdm.process")

SEED_CAPTURES = 20   # the first range starts from the last detection of a target in these captures


@dataclass(frozen=True, eq=False)
class DetectRange:
    """One range to detect: its position in the run, its frames (indices into ``raw/camera``,
    in order) and the corners (K, 2) its tracker starts from per target (empty: from scratch)."""

    index: int
    frames: np.ndarray
    seed_px: dict[str, np.ndarray]

    def label(self, capture: np.ndarray) -> str:
        """``range 3: captures 60–79 (200 frames)`` given ``raw/camera``'s capture per frame."""
        caps = capture[self.frames]
        return (f"range {self.index}: captures {int(caps.min())}–{int(caps.max())} "
                f"({len(self.frames)} frames)")


@dataclass(frozen=True, eq=False)
class RangeDetections:
    """One range's detections, as ``CampaignStore.append_detections`` takes them: per frame (N,)
    ``frame``; per frame and target ``corners_px`` (N, T, K, 2) float32 NaN where missing,
    ``status`` (N, T) int8 ``FrameStatus``, ``residual_px`` (N, T) float32."""

    index: int
    targets: tuple[str, ...]
    frame: np.ndarray
    corners_px: np.ndarray
    status: np.ndarray
    residual_px: np.ndarray
    corrupt: tuple[str, ...] = ()      # frames whose chunk failed its checksum (UNREADABLE)

    def counts(self) -> dict[str, int]:
        """Detections per ``FrameStatus`` name (one per frame and target)."""
        values, n = np.unique(self.status, return_counts=True)
        out = {s.name: 0 for s in FrameStatus}
        out.update({FrameStatus(int(v)).name: int(c) for v, c in zip(values, n)})
        return out


def split_ranges(frames: np.ndarray, capture: np.ndarray, range_captures: int) -> list[np.ndarray]:
    """``frames`` (indices into ``raw/camera``, ascending) cut into runs of ``range_captures``
    distinct captures each (``capture``: ``raw/camera``'s capture per frame); a capture's
    frames never straddle two ranges."""
    frames = np.asarray(frames, dtype=np.int64)
    if not len(frames):
        return []
    caps = np.asarray(capture)[frames]
    new_capture = np.r_[True, caps[1:] != caps[:-1]]
    ordinal = np.cumsum(new_capture) - 1               # 0, 0, 1, 1, 2, ... per frame
    cuts = np.flatnonzero(np.diff(ordinal // max(1, int(range_captures)))) + 1
    return np.split(frames, cuts)


def plan_ranges(frames: np.ndarray, capture: np.ndarray, range_captures: int,
                seed_px: dict[str, np.ndarray]) -> list[DetectRange]:
    """The run's ranges: the first starts from ``seed_px`` (the stored detections), the others
    from scratch."""
    return [DetectRange(i, part, seed_px if i == 0 else {})
            for i, part in enumerate(split_ranges(frames, capture, range_captures))]


def target_specs(campaign: Campaign) -> list[TargetSpec]:
    roles = campaign.roles()
    return [TargetSpec(name=n, cols=t.cols, rows=t.rows, square_mm=t.square_mm,
                       roi=tuple(t.roi) if t.roi else None, role=roles[n])
            for n, t in campaign.targets.items()]


def stored_seed(store, names: list[str]) -> dict[str, np.ndarray]:
    """The last detected corners (K, 2) of each target in the store's last captures (a re-run
    on a growing campaign starts from them); reads those captures' detections only."""
    _, capture = store.detected()
    if not len(capture):
        return {}
    det = store.read_detections(captures=np.unique(capture)[-SEED_CAPTURES:])
    seed = {}
    for j, name in enumerate(det.targets):
        ok = np.flatnonzero(det.status[:, j] <= FrameStatus.PARTIAL)
        if name in names and len(ok):
            seed[name] = np.asarray(det.corners_px[ok[-1], j])
    return seed


def detect_range(store, campaign: Campaign, rng: DetectRange,
                 color_filter: str | None) -> RangeDetections:
    """Detect every target in the range's frames, in order, with one tracker started from the
    range's seed; reads frames from ``store``, writes nothing (``color_filter``: the stored
    frames' Bayer pattern, None for mono)."""
    specs = target_specs(campaign)
    names = tuple(s.name for s in specs)
    tracker = Tracker(specs, (campaign.camera.height, campaign.camera.width))
    for name, corners in rng.seed_px.items():
        if name in names:
            tracker.seed(name, corners)
    index = store.frame_index("camera")
    kmax = max(s.cols * s.rows for s in specs)
    n = len(rng.frames)
    corners = np.full((n, len(names), kmax, 2), np.nan, dtype=np.float32)
    status = np.full((n, len(names)), FrameStatus.UNREADABLE, dtype=np.int8)
    resid = np.full((n, len(names)), np.nan, dtype=np.float32)
    corrupt: list[str] = []
    for row, i in enumerate(rng.frames):
        i = int(i)
        if index.status[i] != FrameStatus.OK:
            continue
        try:
            image = store.read_frame("camera", i)
        except CorruptFrameError as exc:          # never read as pixels: UNREADABLE, logged
            corrupt.append(f"frame {i}: chunk unreadable ({exc.reason[:200]}); flagged "
                           f"UNREADABLE, skipped")
            continue
        found = tracker.detect(luminance(image, color_filter))
        for j, name in enumerate(names):
            d = found[name]
            corners[row, j, : len(d.corners_px)] = d.corners_px
            status[row, j], resid[row, j] = int(d.status), d.residual_px
    return RangeDetections(rng.index, names, np.asarray(rng.frames, dtype=np.int64),
                           corners, status, resid, tuple(corrupt))


def append_range(store, det: RangeDetections) -> None:
    """Append one range's rows to the store's detections (the flow calls it in range order)."""
    if not len(det.frame):
        return
    for message in det.corrupt:                   # the writer logs what the range found
        log.warning("%s", message)
        store.log_event("camera", "corrupt_frame", message)
    index = store.frame_index("camera")
    store.append_detections(det.frame, index.time_us[det.frame], index.capture[det.frame],
                            list(det.targets), det.corners_px, det.status, det.residual_px,
                            detector_version=DETECTOR_VERSION)
