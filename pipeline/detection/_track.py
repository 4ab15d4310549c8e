"""Two-target tracking over frames: predicted windows, widening search, identity by ROI and continuity.

The :class:`Tracker` is the only stateful piece of detection: it remembers where each target
was last seen and how big its squares are. Each frame, in four passes, stopping for a target
as soon as it is found (boards already found in the frame are masked):

1. a tight window around the predicted corners (the ROI before the first sighting), shifted by
   the motion already measured on the other targets in this frame;
2. a wide window, searched with fast SB on a 2×-downscaled copy, then measured at full
   resolution in a tight window around what was found;
3. the full frame, the same way (skipped for the remaining targets once it finds nothing);
4. where the target is expected to within a fraction of a square, SB's slow modes and the
   largest visible sub-grid, placed at the indices the prediction names (PARTIAL).

Only then is a target reported MISSING, with NaN corners (never its last position).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core import FrameStatus
from pipeline.detection._search import (
    TargetDetection,
    TargetSpec,
    Window,
    as_gray8,
    box_around,
    clip_window,
    detect_target,
    find_grid,
    has_contrast,
    missing,
    square_size_px,
)

BORDER_SQ = 1.3          # outer squares + white margin around the inner corners, in squares
MASK_SQ = 1.8            # painted-out box around a found board, in squares
TIGHT_SQ_PX = 17.0       # tight windows are located at half resolution if squares stay ≥ this
LOCATE_SQ_PX = 12.0      # wide and full-frame searches run downscaled to squares of about this
LOCATE_MIN_SCALE = 0.25
TEMPLATE_SQ = 0.6        # the remembered look of a board: its inner corners' box + this, in squares
PRESENT_NCC = 0.4        # hard pass only where the remembered look correlates at least this well
PRESENT_SEARCH_PX = 6


@dataclass
class _TargetState:
    last_px: np.ndarray | None = None   # all K corners where last seen (homography-filled)
    square_px: float | None = None
    misses: int = 0
    template: np.ndarray | None = None  # the board's pixels at its last sighting ...
    template_box: Window | None = None  # ... and where they were


class Tracker:
    """Detects every configured target in each frame; tells identical boards apart by ROI + continuity.

    ``pad_px`` is the camera motion allowed between consecutive frames around the last position,
    ``wide_pad_px`` the second, wider search when a target is not found there; ``refine=False``
    measures corners with SB's CALIB_CB_ACCURACY instead of :func:`refine_grid` (comparison).
    """

    def __init__(self, specs: list[TargetSpec], image_shape: tuple[int, ...], *,
                 pad_px: float = 16.0, wide_pad_px: float = 160.0, refine: bool = True):
        patterns = [(s.cols, s.rows) for s in specs]
        for s in specs:
            if s.roi is None and patterns.count((s.cols, s.rows)) > 1:
                raise ValueError(f"target {s.name!r}: identical boards need a roi each")
        self.specs = list(specs)
        self.image_shape = tuple(image_shape[:2])
        self.pad_px, self.wide_pad_px, self.refine = pad_px, wide_pad_px, refine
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
        for spec in self.specs:                          # 1. tight window, full resolution
            if spec.name not in found:
                self._search_window(gray, spec, found)
        for spec in self.specs:                          # 2. wide window, located downscaled
            if spec.name not in found:
                self._locate(gray, spec, self._window(spec, self.wide_pad_px, found), found)
        full = (0, 0, gray.shape[1], gray.shape[0])
        for spec in self.specs:                          # 3. full frame, located downscaled
            if spec.name not in found and not self._locate(gray, spec, full, found):
                break                                    # no further board anywhere in the frame
        for spec in self.specs:                          # 4. hard cases where it is expected
            if (spec.name not in found and self._prediction_trusted(spec, found)
                    and self._looks_present(gray, spec, found)):
                self._search_window(gray, spec, found, hard=True)
        out = {}
        for spec in self.specs:
            det = found.get(spec.name) or missing(spec, self._window(spec, self.wide_pad_px, found))
            self._remember(spec, det, gray)
            out[spec.name] = det
        return out

    # --- search ------------------------------------------------------------------------------

    def _search_window(self, gray, spec: TargetSpec, found: dict, *, hard: bool = False) -> None:
        """Full pattern in the tight predicted window; ``hard``: SB's slow modes and sub-grids too."""
        window = self._window(spec, self.pad_px, found)
        scale = float(np.clip(TIGHT_SQ_PX / self._sq(spec), 0.5, 1.0))
        det = detect_target(gray, spec, window, self._masks(found), retry=hard, refine=self.refine,
                            predicted_px=self._predicted(spec, found) if hard else None,
                            locate_scale=scale)
        if det.usable:
            self._claim(gray, spec, det, found, tight=True)

    def _prediction_trusted(self, spec: TargetSpec, found: dict) -> bool:
        """Sub-grid indices may come from the prediction only if it is good to a fraction of a
        square: the target was seen in the previous frame, or another target measured the
        camera's motion in this one."""
        st = self._state[spec.name]
        if st.last_px is None:
            return False
        return st.misses == 0 or any(self._state[n].last_px is not None for n in found)

    def _locate(self, gray, spec: TargetSpec, region: Window, found: dict) -> bool:
        """Find a board in ``region`` with fast SB, downscaled to squares of ~12 px (SB still
        finds them; a 2592×2048 frame costs ~0.15 s instead of ~0.5 s), then measure it at full
        resolution in a tight window around it.

        Returns whether any board was seen (False: searching the region again is pointless)."""
        scale = float(np.clip(LOCATE_SQ_PX / self._sq(spec), LOCATE_MIN_SCALE, 1.0))
        x0, y0, x1, y1 = region
        crop = gray[y0:y1, x0:x1]
        if scale != 1.0:
            crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        if not has_contrast(crop):
            return False
        masks = [tuple(int(np.rint((v - o) * scale)) for v, o in zip(b, (x0, y0, x0, y0)))
                 for b in self._masks(found)]
        h, w = crop.shape
        grid = find_grid(crop, (0, 0, w, h), (spec.cols, spec.rows), masks, flags=0)
        if grid is None:
            return False
        coarse = grid.reshape(-1, 2) / scale + [x0, y0]
        window = box_around(coarse, BORDER_SQ * square_size_px(coarse, spec.cols, spec.rows)
                            + self.pad_px, gray.shape)
        det = detect_target(gray, spec, window, self._masks(found), refine=self.refine)
        if det.usable:
            self._claim(gray, spec, det, found, tight=False)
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
        """Around the predicted corners (the ROI, grown by the wide pad, before any sighting)."""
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

    def _claim(self, gray, spec: TargetSpec, det: TargetDetection, found: dict, *, tight: bool) -> None:
        """Give a board found while searching for ``spec`` to the target it belongs to.

        Identical boards are told apart by continuity: each hypothesis "this board is target X"
        implies a camera motion, under which the other identical targets must appear at their
        last positions shifted alike; the hypothesis that other boards confirm wins (then the
        smaller motion). Without any history, the nearest ROI centre decides.
        """
        rivals = [o for o in self.specs if o.name != spec.name and o.name not in found
                  and (o.cols, o.rows) == (spec.cols, spec.rows)]
        if not rivals or tight:
            found[spec.name] = det
            return
        centre = np.nanmean(det.corners_px, axis=0)
        candidates = [spec] + rivals
        if any(self._state[o.name].last_px is None for o in candidates):
            found[self._nearest(candidates, centre, found).name] = det
            return
        best = None
        for owner in candidates:
            shift = centre - self._state[owner.name].last_px.mean(axis=0)
            confirmed = {}
            masks = self._masks(found) + [box_around(det.corners_px, MASK_SQ * self._sq(owner),
                                                     self.image_shape)]
            for other in candidates:
                if other is owner:
                    continue
                pred = self._state[other.name].last_px + shift
                window = box_around(pred, BORDER_SQ * self._sq(other) + self.pad_px, self.image_shape)
                d = detect_target(gray, other, window, masks, refine=self.refine)
                if d.usable:
                    confirmed[other.name] = d
            key = (len(confirmed), -float(np.linalg.norm(shift)))
            if best is None or key > best[0]:
                best = (key, owner, confirmed)
        _, owner, confirmed = best
        found[owner.name] = det
        found.update(confirmed)

    def _nearest(self, candidates: list[TargetSpec], centre: np.ndarray, found: dict) -> TargetSpec:
        """The candidate whose expected position (prediction or ROI centre) is closest."""
        def distance(o):
            e = self._centre(o, found)
            return np.inf if e is None else float(np.linalg.norm(centre - e))
        return min(candidates, key=distance)

    def _sq(self, spec: TargetSpec) -> float:
        return self._state[spec.name].square_px or self._roi_square_px(spec)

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
            return 3 * LOCATE_SQ_PX
        x0, y0, x1, y1 = spec.roi
        return min((x1 - x0) / (spec.cols + 1 + 2 * BORDER_SQ), (y1 - y0) / (spec.rows + 1 + 2 * BORDER_SQ))

    def _remember(self, spec: TargetSpec, det: TargetDetection, gray=None) -> None:
        st = self._state[spec.name]
        if not det.usable:
            st.misses += 1
            return
        filled = det.filled_px(spec.cols, spec.rows)
        if filled is not None:
            st.last_px = filled
            st.square_px = square_size_px(filled, spec.cols, spec.rows)
            st.misses = 0
            st.template, st.template_box = None, None
            if gray is not None:
                box = box_around(filled, TEMPLATE_SQ * st.square_px, self.image_shape)
                st.template = gray[box[1]:box[3], box[0]:box[2]].copy()
                st.template_box = box

    def _looks_present(self, gray, spec: TargetSpec, found: dict) -> bool:
        """Whether the board's look at its last sighting is still where it is predicted (cheap
        normalized cross-correlation): gates the slow hard pass on frames without the board."""
        st = self._state[spec.name]
        if st.template is None:
            return True
        dx, dy = np.rint(self._shift_px(found)).astype(int)
        x0, y0, x1, y1 = st.template_box
        h, w = self.image_shape
        m = PRESENT_SEARCH_PX
        vx0, vy0 = max(x0 + dx, m), max(y0 + dy, m)                 # template part in the frame
        vx1, vy1 = min(x1 + dx, w - m), min(y1 + dy, h - m)
        if vx1 - vx0 < 16 or vy1 - vy0 < 16:
            return True
        part = st.template[vy0 - y0 - dy:vy1 - y0 - dy, vx0 - x0 - dx:vx1 - x0 - dx]
        region = gray[vy0 - m:vy1 + m, vx0 - m:vx1 + m]
        if part.std() < 1.0 or region.std() < 1.0:
            return False
        ncc = cv2.matchTemplate(region, part, cv2.TM_CCOEFF_NORMED).max()
        return bool(ncc >= PRESENT_NCC)
