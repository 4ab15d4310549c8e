"""Measurements ready for the graph (:class:`Prepared`): usable captures and corners, k3
folded, pixel sigmas, and the closed-form start poses the initial values come from.

The start poses are tilt-constrained from the IPPE solution that fits the whole campaign best
(:func:`campaign_tilt_constrained`): the graph stays in the basin its start puts it in.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.core import CaptureData, Intrinsics, Quality, distort_normalized
from pipeline.estimation import (
    CORNER_SIGMA_PX,
    BoardPoses,
    SolveOptions,
    board_pose_candidates,
    board_poses,
    tilt_constrained_poses,
    tilt_up_vectors,
)

COARSE_CAPTURES = 64            # batch: solve about this many captures first (coarse_start)


@dataclass
class Prepared:
    """Measurements ready for the graph: masks, corrected corners, sigmas, closed-form poses."""

    data: CaptureData
    options: SolveOptions
    boards: list[str]                       # stationary first, then moving
    corners: dict[str, np.ndarray]          # (C,K,2) with the k3 term folded in
    masks: dict[str, np.ndarray]            # (C,K) usable corners (False for unusable boards)
    sigma_px: dict[str, np.ndarray]         # (C,)
    up_cam: np.ndarray                      # (C,3) NaN where no tilt (or tilt unused)
    included: np.ndarray                    # (C,) captures in the graph
    closed: dict                            # board -> BoardPoses (free closed-form poses)
    init: dict                              # board -> (R_cb, t_cb_mm): tilt-constrained if possible
    quality: np.ndarray
    notes: list[str] = field(default_factory=list)

    @property
    def use_tilt(self) -> bool:
        return bool(np.isfinite(self.up_cam).all(axis=1).any())


def fold_k3(corners: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Cal3DS2 has no k3: re-express pixels as if distorted by (k1,k2,p1,p2) only."""
    if intr.dist[4] == 0.0:
        return corners
    import cv2

    flat = corners.reshape(-1, 2)
    ok = np.isfinite(flat).all(axis=1)
    out = np.full_like(flat, np.nan)
    xy = cv2.undistortPoints(flat[ok].reshape(-1, 1, 2), intr.K, intr.dist_array).reshape(-1, 2)
    four = Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, (*intr.dist[:4], 0.0))
    out[ok] = distort_normalized(xy, four)
    return out.reshape(corners.shape)


def four_term(intr: Intrinsics) -> Intrinsics:
    """The intrinsics the graph uses (k3 folded into the measurements)."""
    return Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, (*intr.dist[:4], 0.0))


def prepare(data: CaptureData, options: SolveOptions) -> Prepared:
    """Select usable captures and corners, fold k3, gather sigmas and closed-form poses."""
    C = data.n_captures
    boards = [*data.stationary, *data.moving]
    quality = np.full(C, int(Quality.OK), dtype=np.int8)
    if data.quality is not None:
        np.maximum(quality, np.asarray(data.quality, dtype=np.int8), out=quality)
    notes: list[str] = []
    closed = {n: board_poses(data, n, options.min_corners) for n in boards}
    masks, corners, sigma = {}, {}, {}
    for n in boards:
        masks[n] = np.zeros((C, data.boards[n].n_corners), dtype=bool)
        for i in range(C):
            if closed[n].ok(i):
                masks[n][i] = closed[n].used[i]
        corners[n] = fold_k3(np.asarray(data.corners_px[n], dtype=float), data.intrinsics)
        given = np.asarray(data.corner_sigma_px.get(n, np.full(C, np.nan)), dtype=float)
        default = options.corner_sigma_px or CORNER_SIGMA_PX
        known = np.isfinite(given) & (given > 0)
        sigma[n] = default if options.corner_sigma_px else np.where(known, given, default)
        sigma[n] = np.broadcast_to(sigma[n], (C,)).astype(float)
        notes.extend(closed[n].notes)
    s0 = data.stationary[0]
    included = masks[s0].any(axis=1)
    quality[~included] = np.maximum(quality[~included], closed[s0].quality[~included])
    for n in boards:
        for i in np.flatnonzero(included & ~masks[n].any(axis=1)):
            quality[i] = max(int(quality[i]), int(closed[n].quality[i]))
        partial = included & masks[n].any(axis=1) & ~masks[n].all(axis=1)
        quality[partial] = np.maximum(quality[partial], int(Quality.DEGRADED))
    up = tilt_up_vectors(data, notes) if options.use_tilt else np.full((C, 3), np.nan)
    if options.use_tilt and data.tilt_deg is None:
        notes.append("graph: no tilt data, solved without attitude factors")
    elif options.use_tilt:
        for i in np.flatnonzero(included & ~np.isfinite(up).all(axis=1)):
            quality[i] = max(int(quality[i]), int(Quality.DEGRADED))
            notes.append(f"capture {i}: no tilt reading, camera rotation from the targets only")
    init = {n: (p.R_cb, p.t_cb_mm) for n, p in closed.items()}
    if np.isfinite(up[data.reference]).all():
        for n in boards:
            tc = campaign_tilt_constrained(data, n, closed[n], up, options)
            R, t = tc.R_cb, tc.t_cb_mm
            ok = np.isfinite(t).all(axis=1)
            init[n] = (np.where(ok[:, None, None], R, closed[n].R_cb),
                       np.where(ok[:, None], t, closed[n].t_cb_mm))
    return Prepared(data, options, boards, corners, masks, sigma, up, included, closed, init,
                    quality, notes)


def campaign_tilt_constrained(data: CaptureData, name: str, free: BoardPoses, up: np.ndarray,
                              options: SolveOptions) -> BoardPoses:
    """Tilt-constrained poses from whichever IPPE solution at the reference capture fits the
    whole campaign best (least summed squared reprojection error over ~64 captures spread over the campaign).

    Every capture's initial rotation inherits the reference's, and the graph does not leave
    that basin: with the mirror solution (near-equal RMS at 9.75 m) it settles ~14 degrees off
    with the intrinsics bent to fit (k1 6 sigma, fx - fy 10 sigma from their prior).
    """
    ref = data.reference
    if not free.ok(ref):
        return tilt_constrained_poses(data, name, free, up, options)
    mask = free.used[ref]
    pts = data.boards[name].points_mm
    C = data.n_captures
    sample = np.union1d(np.arange(0, C, max(1, C // COARSE_CAPTURES)), [ref])
    best, best_cost = free, np.inf
    for R, t, _ in board_pose_candidates(pts[mask], data.corners_px[name][ref][mask], data.intrinsics):
        R_cb, t_cb = free.R_cb.copy(), free.t_cb_mm.copy()
        R_cb[ref], t_cb[ref] = R, t
        candidate = replace(free, R_cb=R_cb, t_cb_mm=t_cb)
        tc = tilt_constrained_poses(data, name, candidate, up, options, captures=sample)
        cost = float(np.nansum(tc.rms_px**2 * free.n_used))
        if cost < best_cost:
            best, best_cost = candidate, cost
    return tilt_constrained_poses(data, name, best, up, options)


def gauge_target(prep: Prepared) -> int | None:
    """Index of the moving target whose reference pose anchors the level frame (None: none)."""
    ref = prep.data.reference
    if not prep.included[ref]:
        return None
    return next((j for j, m in enumerate(prep.data.moving) if prep.masks[m][ref].any()), None)
