"""Two-target tracking over frames: predicted windows, widening search, identity by ROI and continuity.

The :class:`Tracker` is the only stateful piece of detection: it remembers where each target
was last seen and how big its squares are. Each frame, every target is searched in a window
around its predicted position (its ROI at first), shifted by the motion already measured on
the other targets in this frame; a lost target is searched in a wider window, then over the
full frame (downscaled SB to locate, full-resolution SB in a window to measure), and only then
reported MISSING with NaN corners. Boards already found in the frame are masked.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.detect import (
    TargetDetection, TargetSpec, Window, as_gray8, box_around, clip_window, detect_target,
    find_grid, has_contrast, missing, square_size_px,
)
from pipeline.quality import FrameStatus

BORDER_SQ = 1.3          # outer squares + white margin around the inner corners, in squares
MASK_SQ = 1.8            # painted-out box around a found board, in squares
FULL_FRAME_MIN_SQ_PX = 24.0  # downscale the full-frame search 2× only if squares stay ≥ 12 px


@dataclass
class _TargetState:
    last_px: np.ndarray | None = None   # all K corners where last seen (homography-filled)
    square_px: float | None = None
    misses: int = 0


class Tracker:
    """Detects every configured target in each frame; tells identical boards apart by ROI + continuity.

    ``pad_px`` is the camera motion allowed between consecutive frames around the last position,
    ``wide_pad_px`` the retry when a target is not found there.
    """

    def __init__(self, specs: list[TargetSpec], image_shape: tuple[int, ...], *,
                 pad_px: float = 16.0, wide_pad_px: float = 160.0):
        patterns = [(s.cols, s.rows) for s in specs]
        for s in specs:
            if s.roi is None and patterns.count((s.cols, s.rows)) > 1:
                raise ValueError(f"target {s.name!r}: identical boards need a roi each")
        self.specs = list(specs)
        self.image_shape = tuple(image_shape[:2])
        self.pad_px, self.wide_pad_px = pad_px, wide_pad_px
        self._state = {s.name: _TargetState() for s in specs}

    def reset(self) -> None:
        """Forget every last position (search the ROIs again)."""
        self._state = {s.name: _TargetState() for s in self.specs}

    def seed(self, name: str, corners_px: np.ndarray) -> None:
        """Start tracking ``name`` from known corners (K, 2), e.g. the last stored detection."""
        spec = next(s for s in self.specs if s.name == name)
        self._remember(spec, TargetDetection(np.asarray(corners_px, float)[: spec.n_corners],
                                             FrameStatus.PARTIAL, float("nan"), (0, 0, 0, 0)))

    def detect(self, image: np.ndarray) -> dict[str, TargetDetection]:
        """Detections of every target in this frame, in spec order; lost targets are NaN + MISSING."""
        gray = as_gray8(image)
        if gray.shape[:2] != self.image_shape:
            return {s.name: missing(s, (0, 0, 0, 0), FrameStatus.UNREADABLE) for s in self.specs}
        found: dict[str, TargetDetection] = {}
        for pad in (self.pad_px, self.wide_pad_px):
            for spec in self.specs:
                if spec.name not in found:
                    self._search_window(gray, spec, pad, found)
        for spec in self.specs:
            if spec.name not in found and not self._search_full_frame(gray, spec, found):
                break                                   # no further board anywhere in the frame
        for spec in self.specs:
            if spec.name not in found and self._prediction_trusted(spec, found):
                self._search_window(gray, spec, self.wide_pad_px, found, partial=True)
        out = {}
        for spec in self.specs:
            det = found.get(spec.name) or missing(spec, self._window(spec, self.wide_pad_px, found))
            self._remember(spec, det)
            out[spec.name] = det
        return out

    # --- search ------------------------------------------------------------------------------

    def _search_window(self, gray, spec: TargetSpec, pad: float, found: dict, *,
                       partial: bool = False) -> None:
        """Full pattern in the predicted window; with ``partial``, also a placed sub-grid."""
        window = self._window(spec, pad, found)
        det = detect_target(gray, spec, window, self._masks(found),
                            predicted_px=self._predicted(spec, found) if partial else None)
        if det.usable and self._owner(spec, det, found) == spec.name:
            found[spec.name] = det

    def _prediction_trusted(self, spec: TargetSpec, found: dict) -> bool:
        """Sub-grid indices may come from the prediction only if it is good to a fraction of a
        square: the target was seen in the previous frame, or another target measured the
        camera's motion in this one."""
        st = self._state[spec.name]
        if st.last_px is None:
            return False
        return st.misses == 0 or any(self._state[n].last_px is not None for n in found)

    def _search_full_frame(self, gray, spec: TargetSpec, found: dict) -> bool:
        """Locate a board over the whole frame (others masked), then measure it in a window.

        Returns whether any board was seen (False: searching the frame again is pointless)."""
        sq = self._state[spec.name].square_px or self._roi_square_px(spec)
        scale = 0.5 if sq >= FULL_FRAME_MIN_SQ_PX else 1.0
        small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale,
                                                     interpolation=cv2.INTER_AREA)
        if not has_contrast(small):
            return False
        masks = [tuple(int(v * scale) for v in b) for b in self._masks(found)]
        h, w = small.shape
        grid = find_grid(small, (0, 0, w, h), (spec.cols, spec.rows), masks, flags=0)
        if grid is None:
            return False
        coarse = grid.reshape(-1, 2) / scale
        window = box_around(coarse, BORDER_SQ * square_size_px(coarse, spec.cols, spec.rows)
                            + self.pad_px, gray.shape)
        det = detect_target(gray, spec, window, self._masks(found))
        if det.usable and self._owner(spec, det, found) == spec.name:
            found[spec.name] = det
        return True

    # --- prediction ----------------------------------------------------------------------------

    def _shift_px(self, found: dict) -> np.ndarray:
        """Common image motion of the targets found so far in this frame since they were last seen."""
        shifts = []
        for name, det in found.items():
            last = self._state[name].last_px
            if last is not None:
                d = det.corners_px - last
                shifts.append(np.nanmedian(d, axis=0))
        return np.median(shifts, axis=0) if shifts else np.zeros(2)

    def _predicted(self, spec: TargetSpec, found: dict) -> np.ndarray | None:
        last = self._state[spec.name].last_px
        return None if last is None else last + self._shift_px(found)

    def _window(self, spec: TargetSpec, pad: float, found: dict) -> Window:
        pred = self._predicted(spec, found)
        if pred is None:
            if spec.roi is None:
                return (0, 0, self.image_shape[1], self.image_shape[0])
            x0, y0, x1, y1 = spec.roi
            extra = 0.0 if pad == self.pad_px else pad
            return clip_window((x0 - extra, y0 - extra, x1 + extra, y1 + extra), self.image_shape)
        sq = self._state[spec.name].square_px
        return box_around(pred, BORDER_SQ * sq + pad, self.image_shape)

    def _centre(self, spec: TargetSpec, found: dict) -> np.ndarray | None:
        """Where a target is expected (its prediction or its ROI centre), for telling boards apart."""
        if spec.name in found:
            return np.nanmean(found[spec.name].corners_px, axis=0)
        pred = self._predicted(spec, found)
        if pred is not None:
            return pred.mean(axis=0)
        if spec.roi is not None:
            x0, y0, x1, y1 = spec.roi
            return np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        return None

    def _owner(self, spec: TargetSpec, det: TargetDetection, found: dict) -> str:
        """The target of the same pattern whose expected position is closest to this board."""
        c = np.nanmean(det.corners_px, axis=0)
        best, best_d = spec.name, np.inf
        for other in self.specs:
            if (other.cols, other.rows) != (spec.cols, spec.rows):
                continue
            if other.name != spec.name and other.name in found:
                continue
            e = self._centre(other, found)
            d = np.inf if e is None else float(np.linalg.norm(c - e))
            if d < best_d:
                best, best_d = other.name, d
        return best

    def _masks(self, found: dict) -> list[Window]:
        boxes = []
        for name, det in found.items():
            spec = next(s for s in self.specs if s.name == name)
            filled = det.filled_px(spec.cols, spec.rows)
            pts = det.corners_px if filled is None else filled
            boxes.append(box_around(pts, MASK_SQ * square_size_px(pts, spec.cols, spec.rows),
                                    self.image_shape))
        return boxes

    def _roi_square_px(self, spec: TargetSpec) -> float:
        if spec.roi is None:
            return FULL_FRAME_MIN_SQ_PX
        x0, y0, x1, y1 = spec.roi
        return min((x1 - x0) / (spec.cols + 1 + 2 * BORDER_SQ), (y1 - y0) / (spec.rows + 1 + 2 * BORDER_SQ))

    def _remember(self, spec: TargetSpec, det: TargetDetection) -> None:
        st = self._state[spec.name]
        if not det.usable:
            st.misses += 1
            return
        filled = det.filled_px(spec.cols, spec.rows)
        if filled is not None:
            st.last_px = filled
            st.square_px = square_size_px(filled, spec.cols, spec.rows)
            st.misses = 0
