"""Initial values: per-capture board poses (closed forms, or the truth for a CRB) as the
graph's variables in the level frame, and the coarse start that solves a subset of captures
first so the full solve starts near the optimum.
"""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np

from pipeline.estimation.graph._factors import build_graph, optimize
from pipeline.estimation.graph._keys import (
    MM,
    cal3ds2,
    cal_key,
    cam_key,
    mov_key,
    point_key,
    pose,
    stat_key,
)
from pipeline.estimation.graph._prepare import COARSE_CAPTURES, Prepared, gauge_target


def level_rotation_in_board(R_cs_ref: np.ndarray, up_cam_ref: np.ndarray) -> np.ndarray:
    """R_sl: level-frame axes (y down, x = board x made horizontal) in the stationary board."""
    down_s = R_cs_ref.T @ (-up_cam_ref / np.linalg.norm(up_cam_ref))
    x = np.array([1.0, 0.0, 0.0]) - down_s[0] * down_s
    x /= np.linalg.norm(x)
    return np.stack([x, down_s, np.cross(x, down_s)], axis=1)


def initial_values(prep: Prepared, poses: dict[str, tuple[np.ndarray, np.ndarray]]):
    """Values from per-capture board poses in the camera (closed forms, or the truth for a CRB).

    The level frame L has its origin at the gauge target's origin at the reference capture and
    its x axis along that target's x made horizontal (L is that target's frame without tilt).
    """
    data, ref = prep.data, prep.data.reference
    j0 = gauge_target(prep)
    m0 = data.moving[j0]
    R_cm, t_cm = poses[m0]
    R_ml = (level_rotation_in_board(R_cm[ref], prep.up_cam[ref])
            if np.isfinite(prep.up_cam[ref]).all() else np.eye(3))
    N0 = gtsam.Pose3(gtsam.Rot3(R_ml), np.zeros(3))
    W_ref = N0.inverse().compose(pose(R_cm[ref], t_cm[ref]).inverse())
    v = gtsam.Values()
    s0 = data.stationary[0]
    R_cs, t_cs = poses[s0]
    H0 = W_ref.compose(pose(R_cs[ref], t_cs[ref])).inverse()
    v.insert(stat_key(0), H0)
    W = {}
    for i in np.flatnonzero(prep.included):
        W[i] = H0.inverse().compose(pose(R_cs[i], t_cs[i]).inverse())
        v.insert(cam_key(i), W[i])
    for b, n in enumerate(data.stationary[1:], start=1):
        R, t = poses[n]
        first = next((i for i in [ref, *W] if i in W and prep.masks[n][i].any()), None)
        if first is not None:
            v.insert(stat_key(b), W[first].compose(pose(R[first], t[first])).inverse())
    for j, m in enumerate(data.moving):
        R, t = poses[m]
        if not prep.masks[m][ref].any():
            continue
        M_ref = W[ref].compose(pose(R[ref], t[ref])) if j != j0 else N0.inverse()
        for i, W_i in W.items():
            if not prep.masks[m][i].any():
                continue
            M_i = W_i.compose(pose(R[i], t[i])) if i != ref else M_ref
            if not prep.options.pier_rotation:
                M_i = gtsam.Pose3(M_ref.rotation(), M_i.translation())
            v.insert(mov_key(j, i), M_i.inverse())
    if prep.options.refine_intrinsics:
        v.insert(cal_key(), cal3ds2(data.intrinsics))
    for b, n in enumerate(prep.boards):
        for k, p in enumerate(data.boards[n].points_mm):
            v.insert(point_key(b, k), p * MM)
    return v


def _copy_value(dst, src, key: int) -> None:
    """Insert src's value at key into dst (the graph's variables: poses, points, Cal3DS2)."""
    kind = chr(gtsam.Symbol(key).chr())
    read = {"p": src.atPoint3, "k": src.atCal3DS2}.get(kind, src.atPose3)
    dst.insert(key, read(key))


def _capture_keys(prep: Prepared, i: int) -> list[int]:
    return [cam_key(i), *(mov_key(j, i) for j in range(len(prep.data.moving)))]


def coarse_start(prep: Prepared, values):
    """Values moved along the campaign's common modes by solving every k-th capture first
    (None for campaigns under 2 × COARSE_CAPTURES: they start from the closed forms).

    The closed forms leave every capture with the reference view's error in the boards'
    out-of-plane rotation (tens of mrad at 9.75 m); the graph removes it as one common mode
    (camera yaw and lateral position move together: 41 mrad and 0.40 m on longterm-6d), which
    dogleg walks in ~20 small steps of the whole 864-capture system. A ~64-capture subset walks
    the same steps at a fraction of the cost; each capture then takes the correction interpolated
    between its solved neighbours, and the full (Huber) solve needs 2-3 steps; a separate
    full least-squares stage before it reached the same optimum (1e-9 relative, 1e-6 mm).
    """
    idx = np.flatnonzero(prep.included)
    if len(idx) < 2 * COARSE_CAPTURES:
        return None
    ref = prep.data.reference
    subset = np.union1d(idx[:: len(idx) // COARSE_CAPTURES], [ref])
    included = np.zeros_like(prep.included)
    included[subset] = True
    sub_prep = replace(prep, included=included, options=replace(prep.options, drift_sigma_mm=None))
    per_capture = {k for i in idx for k in _capture_keys(prep, i)}
    kept = {k for i in subset for k in _capture_keys(prep, i)}
    every_key = list(values.keys())
    sub_values = gtsam.Values()
    for k in every_key:
        if k not in per_capture or k in kept:
            _copy_value(sub_values, values, k)
    try:
        solved = optimize(build_graph(sub_prep, sub_values, robust=False), sub_values)
    except RuntimeError:        # the subset alone is degenerate: start the whole from the closed forms
        return None
    out = gtsam.Values()
    for k in every_key:
        if k not in per_capture:
            _copy_value(out, solved, k)
    for slot in range(1 + len(prep.data.moving)):
        keys = {i: _capture_keys(prep, i)[slot] for i in idx}
        solved_at = [s for s in subset if solved.exists(keys[s])]
        if not solved_at:
            continue
        deltas = np.array([values.atPose3(keys[s]).localCoordinates(solved.atPose3(keys[s]))
                           for s in solved_at])
        for i in idx:
            if values.exists(keys[i]):
                delta = np.array([np.interp(i, solved_at, d) for d in deltas.T])
                out.insert(keys[i], values.atPose3(keys[i]).retract(delta))
    return out
