"""Displacement estimators: the paper's closed forms (Eqs. 8, 9–18, 19–21).

``stationary`` assumes a fixed camera (Eq. 8); ``target`` composes per-capture poses of both
boards (Eq. 18); ``tilt`` is the paper's HIVBDM as written (Eqs. 19–21); ``graph`` (the default,
``pipeline/estimation/graph/``) solves every capture jointly; ``_registry.py`` dispatches by
name. All are pure: ``CaptureData`` in, ``MethodResult`` out; a bad capture gets NaN and a
quality flag, never an exception. See docs/estimation.md for the frames and the choices made where the paper is silent.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core import (
    CaptureData,
    Intrinsics,
    MethodResult,
    Quality,
    displacement_eq18,
    project_points,
    rotation_matrix,
    rotation_vector,
    up_camera_from_tilt,
)
from pipeline.estimation._options import (
    CORNER_OUTLIER_PX,
    MAX_RMS_PX,
    MIN_CORNERS,
    TILT_GATE_DEG,
    TILT_GATE_WINDOW,
    SolveOptions,
)

# --- single-board poses ----------------------------------------------------------------------

@dataclass(frozen=True)
class BoardPoses:
    """Per-capture poses of one board in the camera, (C,3,3) and (C,3) mm; NaN where unsolved."""

    R_cb: np.ndarray
    t_cb_mm: np.ndarray
    rms_px: np.ndarray
    n_used: np.ndarray
    quality: np.ndarray
    used: np.ndarray | None = None     # (C,K) corners used
    notes: tuple[str, ...] = ()

    def ok(self, i: int) -> bool:
        return bool(np.isfinite(self.t_cb_mm[i]).all())


def usable_corners(corners_px: np.ndarray, board_pts_mm: np.ndarray, min_corners: int):
    """Mask of finite corners and a reason string when they cannot fix a pose (else '')."""
    mask = np.isfinite(corners_px).all(axis=1)
    n = int(mask.sum())
    if n < min_corners:
        return mask, f"{n} corners (< {min_corners})"
    pts = board_pts_mm[mask, :2] - board_pts_mm[mask, :2].mean(axis=0)
    s = np.linalg.svd(pts, compute_uv=False)
    if s[1] < 1e-6 * max(s[0], 1e-12):
        return mask, "corners collinear (degenerate view)"
    return mask, ""


def board_pose_candidates(obj_mm: np.ndarray, img_px: np.ndarray, intr: Intrinsics):
    """Both IPPE solutions of a planar board, each LM-refined, in front of the camera, best first.

    At 9.75 m the two are close in RMS (a mirror flip of the board's out-of-plane rotation by
    ~10-15 degrees): a single noisy view can pick the wrong one, a campaign rarely does.
    """
    obj = np.ascontiguousarray(obj_mm, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(img_px, dtype=np.float64).reshape(-1, 1, 2)
    K, dist = intr.K, intr.dist_array
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    out = []
    for rv, tv in zip(rvecs[:n], tvecs[:n]):
        rv, tv = cv2.solvePnPRefineLM(obj, img, K, dist, rv.copy(), tv.copy())
        proj, _ = cv2.projectPoints(obj, rv, tv, K, dist)
        rms = float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=2))))
        if tv.ravel()[2] > 0:
            out.append((cv2.Rodrigues(rv)[0], tv.ravel().copy(), rms))
    return sorted(out, key=lambda c: c[2])


def solve_board_pose(obj_mm: np.ndarray, img_px: np.ndarray, intr: Intrinsics):
    """Pose of a planar board by IPPE (both solutions) + LM refinement; lowest RMS wins."""
    candidates = board_pose_candidates(obj_mm, img_px, intr)
    if not candidates:
        raise ValueError("no pose in front of the camera")
    return candidates[0]


def solve_translation(obj_mm, img_px, R_cb, t0_mm, intr: Intrinsics, iterations: int = 10):
    """Translation of a board with its rotation held fixed (Gauss–Newton on reprojection)."""
    obj = np.ascontiguousarray(obj_mm, dtype=np.float64).reshape(-1, 1, 3)
    img = np.asarray(img_px, dtype=np.float64).reshape(-1, 2)
    rvec = cv2.Rodrigues(np.asarray(R_cb, dtype=np.float64))[0]
    t = np.asarray(t0_mm, dtype=np.float64).reshape(3).copy()
    for _ in range(iterations):
        proj, jac = cv2.projectPoints(obj, rvec, t, intr.K, intr.dist_array)
        r = (img - proj.reshape(-1, 2)).ravel()
        J = jac[:, 3:6]
        step = np.linalg.lstsq(J, r, rcond=None)[0]
        t += step
        if np.linalg.norm(step) < 1e-9 * np.linalg.norm(t):
            break
    proj, _ = cv2.projectPoints(obj, rvec, t, intr.K, intr.dist_array)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return t, rms


def board_poses(data: CaptureData, name: str, min_corners: int = MIN_CORNERS) -> BoardPoses:
    """Free 6-DOF pose of board ``name`` in every capture; bad captures NaN with a reason."""
    corners = data.corners_px[name]
    pts = data.boards[name].points_mm
    C = data.n_captures
    R = np.full((C, 3, 3), np.nan)
    t = np.full((C, 3), np.nan)
    rms = np.full(C, np.nan)
    n_used = np.zeros(C, dtype=int)
    q = np.full(C, int(Quality.OK), dtype=np.int8)
    used = np.zeros(corners.shape[:2], dtype=bool)
    notes = []
    for i in range(C):
        mask, why = usable_corners(corners[i], pts, min_corners)
        n_used[i] = int(mask.sum())
        if why:
            q[i] = Quality.MISSING_TARGET if n_used[i] == 0 else Quality.FEW_CORNERS
            notes.append(f"capture {i}: target {name!r}: {why}")
            continue
        try:
            R_i, t_i, rms_i = solve_board_pose(pts[mask], corners[i][mask], data.intrinsics)
            if rms_i > MAX_RMS_PX:
                mask = _drop_outlier_corners(pts, corners[i], mask, R_i, t_i, data.intrinsics)
                if mask.sum() >= min_corners:
                    R_i, t_i, rms_i = solve_board_pose(pts[mask], corners[i][mask], data.intrinsics)
                    notes.append(f"capture {i}: target {name!r}: "
                                 f"{n_used[i] - int(mask.sum())} outlier corners dropped")
                    n_used[i] = int(mask.sum())
        except (cv2.error, ValueError, np.linalg.LinAlgError) as exc:
            q[i] = Quality.SOLVER_FAILED
            notes.append(f"capture {i}: target {name!r}: pose failed ({exc})")
            continue
        if rms_i > MAX_RMS_PX:
            q[i] = Quality.SOLVER_FAILED
            notes.append(f"capture {i}: target {name!r}: reprojection RMS {rms_i:.2f} px")
            continue
        R[i], t[i], rms[i] = R_i, t_i, rms_i
        used[i] = mask
        if n_used[i] < len(pts):
            q[i] = Quality.DEGRADED
    return BoardPoses(R, t, rms, n_used, q, used, tuple(notes))


def _drop_outlier_corners(pts, img, mask, R, t, intr: Intrinsics) -> np.ndarray:
    """Mask without corners far from the pose's reprojection (a wrong detection)."""

    r = np.full(len(pts), np.inf)
    r[mask] = np.linalg.norm(project_points(pts[mask], R, t, intr) - img[mask], axis=1)
    return mask & (r < max(CORNER_OUTLIER_PX, 5 * np.median(r[mask])))


# --- frames: camera motion, tilt increments, level frame -------------------------------------

def camera_motion(R_cs: np.ndarray, t_cs_mm: np.ndarray, ref: int):
    """Camera centre change (mm) and rotation vector (deg) of capture i in the reference camera."""
    C = len(t_cs_mm)
    t_out = np.full((C, 3), np.nan)
    r_out = np.full((C, 3), np.nan)
    if not np.isfinite(t_cs_mm[ref]).all():
        return t_out, r_out
    c_ref = -R_cs[ref].T @ t_cs_mm[ref]
    for i in range(C):
        if np.isfinite(t_cs_mm[i]).all():
            c_i = -R_cs[i].T @ t_cs_mm[i]
            t_out[i] = R_cs[ref] @ (c_i - c_ref)
            r_out[i] = np.degrees(rotation_vector(R_cs[ref] @ R_cs[i].T))
    return t_out, r_out


def tilt_increment_rvec(up_ref_cam: np.ndarray, up_i_cam: np.ndarray) -> np.ndarray:
    """Δr of Eqs. 19–20 from two 'up' readings: the smallest rotation taking up_ref to up_i.

    It is the rotation vector (rad, camera axes) of R_ci_c1 with no component about gravity:
    an inclinometer sees two degrees of freedom, so the yaw increment is set to zero.
    """
    a = up_ref_cam / np.linalg.norm(up_ref_cam)
    b = up_i_cam / np.linalg.norm(up_i_cam)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-15:
        return np.zeros(3)
    return axis / s * np.arctan2(s, c)


def level_basis(R_cm: np.ndarray, down_cam: np.ndarray) -> np.ndarray:
    """Rows: level axes (x horizontal along target x, y down, z = x × y) in the target's frame."""
    down_m = R_cm.T @ (down_cam / np.linalg.norm(down_cam))
    x_m = np.array([1.0, 0.0, 0.0])
    e_x = x_m - (x_m @ down_m) * down_m
    e_x /= np.linalg.norm(e_x)
    return np.stack([e_x, down_m, np.cross(e_x, down_m)])


def tilt_outliers(tilt_deg: np.ndarray, gate_deg: float = TILT_GATE_DEG,
                  window: int = TILT_GATE_WINDOW) -> np.ndarray:
    """Captures whose reading is ``gate_deg`` from the median of its 2·window nearest
    neighbours (spikes); the median ignores one spike among them."""
    C = len(tilt_deg)
    out = np.zeros(C, dtype=bool)
    finite = np.isfinite(tilt_deg).all(axis=1)
    for i in range(C):
        others = np.flatnonzero(finite & (np.arange(C) != i))
        nb = tilt_deg[others[np.argsort(np.abs(others - i), kind="stable")][:2 * window]]
        if len(nb) >= 2 and finite[i]:
            out[i] = np.abs(tilt_deg[i] - np.median(nb, axis=0)).max() > gate_deg
    return out


def tilt_up_vectors(data: CaptureData, notes: list[str] | None = None) -> np.ndarray:
    """'Up' unit vectors in the camera frame per capture from the CX-1 readings; NaN if missing
    or gated out as a spike (with a note)."""
    C = data.n_captures
    up = np.full((C, 3), np.nan)
    if data.tilt_deg is None:
        return up
    spikes = tilt_outliers(np.asarray(data.tilt_deg, dtype=float))
    for i in np.flatnonzero(spikes):
        if notes is not None:
            notes.append(f"capture {i}: tilt reading {data.tilt_deg[i]} deg is a spike: ignored")
    for i in range(C):
        if spikes[i]:
            continue
        tx, ty = data.tilt_deg[i]
        if np.isfinite(tx) and np.isfinite(ty):
            up[i] = up_camera_from_tilt(tx, ty, data.R_cs)
    return up


# --- methods ---------------------------------------------------------------------------------

def empty_result(method: str, data: CaptureData) -> MethodResult:
    C = data.n_captures
    nan3 = lambda: np.full((C, 3), np.nan)
    return MethodResult(
        method=method,
        displacement_mm={m: nan3() for m in data.moving},
        sigma_mm={m: nan3() for m in data.moving},
        camera_t_mm=nan3(), camera_r_deg=nan3(), reproj_rms_px=np.full(C, np.nan),
        corners_used={n: np.zeros(C, dtype=int) for n in data.boards},
        quality=np.full(C, int(Quality.OK), dtype=np.int8),
    )


def _merge_quality(q: np.ndarray, other: np.ndarray) -> None:
    """Worst flag wins (DEGRADED < failures)."""
    np.maximum(q, other.astype(q.dtype), out=q)


def _start(method: str, data: CaptureData, options: SolveOptions, names: list[str]):
    res = empty_result(method, data)
    if data.quality is not None:
        _merge_quality(res.quality, np.asarray(data.quality))
    poses = {n: board_poses(data, n, options.min_corners) for n in names}
    for n, p in poses.items():
        res.corners_used[n] = p.n_used
        res.notes.extend(p.notes)
        _merge_quality(res.quality, p.quality)
    return res, poses


def _rms(*rms: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.stack(rms) ** 2, axis=0))


def solve_stationary(data: CaptureData, options: SolveOptions) -> MethodResult:
    """Eq. 8: camera assumed fixed; ΔP = R_m1^T (t_mi − t_m1) from moving-board poses only."""
    res, poses = _start("stationary", data, options, data.moving)
    ref = data.reference
    for m in data.moving:
        p = poses[m]
        if not p.ok(ref):
            res.notes.append(f"reference capture {ref}: target {m!r} not solved: all NaN")
            continue
        ok = np.isfinite(p.t_cb_mm).all(axis=1)
        res.displacement_mm[m][ok] = (p.t_cb_mm[ok] - p.t_cb_mm[ref]) @ p.R_cb[ref]
    res.reproj_rms_px = _rms(*(poses[m].rms_px for m in data.moving))
    res.notes.append("stationary: camera assumed fixed, camera motion not measured")
    return _finish(res, data, {m: poses[m].R_cb[ref] for m in data.moving})


def solve_target(data: CaptureData, options: SolveOptions) -> MethodResult:
    """Eqs. 9–18: free poses of both boards per capture, composed with Eq. 18."""
    s = data.stationary[0]
    res, poses = _start("target", data, options, [s, *data.moving])
    return _compose_eq18(res, data, poses[s], {m: poses[m] for m in data.moving})


def solve_tilt(data: CaptureData, options: SolveOptions) -> MethodResult:
    """Eqs. 19–21: rotations R_ref ⊕ Δr_tilt (rotation vectors added), translations solved."""
    s = data.stationary[0]
    res, free = _start("tilt", data, options, [s, *data.moving])
    ref = data.reference
    up = tilt_up_vectors(data, res.notes)
    no_tilt = ~np.isfinite(up).all(axis=1)
    for i in np.flatnonzero(no_tilt):
        res.quality[i] = max(int(res.quality[i]), int(Quality.NO_TILT))
        res.notes.append(f"capture {i}: no tilt reading")
    if no_tilt[ref]:
        res.notes.append(f"reference capture {ref} has no tilt: all NaN")
        return _finish(res, data, {})
    constrained = {n: tilt_constrained_poses(data, n, free[n], up, options) for n in free}
    return _compose_eq18(res, data, constrained[s], {m: constrained[m] for m in data.moving})


def tilt_constrained_poses(data, name, free: BoardPoses, up, options, captures=None) -> BoardPoses:
    """Board poses with R_i = Rodrigues(rvec(R_ref) + Δr_i) and translation re-solved (Eq. 19/20);
    only at ``captures`` (indices) when given, NaN elsewhere."""
    ref = data.reference
    R = np.full_like(free.R_cb, np.nan)
    t = np.full_like(free.t_cb_mm, np.nan)
    rms = np.full_like(free.rms_px, np.nan)
    if not free.ok(ref):
        return BoardPoses(R, t, rms, free.n_used, free.quality, free.used)
    rvec_ref = rotation_vector(free.R_cb[ref])
    pts = data.boards[name].points_mm
    for i in range(data.n_captures) if captures is None else captures:
        if not (free.ok(i) and np.isfinite(up[i]).all()):
            continue
        R[i] = rotation_matrix(rvec_ref + tilt_increment_rvec(up[ref], up[i]))
        mask = free.used[i]
        t[i], rms[i] = solve_translation(pts[mask], data.corners_px[name][i][mask], R[i],
                                         free.t_cb_mm[i], data.intrinsics)
    return BoardPoses(R, t, rms, free.n_used, free.quality, free.used)


def _compose_eq18(res: MethodResult, data: CaptureData, stat: BoardPoses,
                  moving: dict[str, BoardPoses]) -> MethodResult:
    """Displacements by Eq. 18 (Eq. 21 is the same expression expanded) and camera motion."""
    ref = data.reference
    res.camera_t_mm, res.camera_r_deg = camera_motion(stat.R_cb, stat.t_cb_mm, ref)
    if not stat.ok(ref):
        res.notes.append(f"reference capture {ref}: stationary target not solved: all NaN")
        return _finish(res, data, {})
    R_ref = {}
    for m, p in moving.items():
        if not p.ok(ref):
            res.notes.append(f"reference capture {ref}: target {m!r} not solved: all NaN")
            continue
        R_ref[m] = p.R_cb[ref]
        for i in range(data.n_captures):
            if p.ok(i) and stat.ok(i):
                res.displacement_mm[m][i] = displacement_eq18(
                    p.R_cb[ref], p.t_cb_mm[ref], stat.R_cb[ref], stat.t_cb_mm[ref],
                    p.R_cb[i], p.t_cb_mm[i], stat.R_cb[i], stat.t_cb_mm[i])
    res.reproj_rms_px = _rms(stat.rms_px, *(p.rms_px for p in moving.values()))
    return _finish(res, data, R_ref)


def _finish(res: MethodResult, data: CaptureData, R_cm_ref: dict[str, np.ndarray]) -> MethodResult:
    """Flag unsolved captures and add the level-frame displacement when tilt is known."""
    for m, d in res.displacement_mm.items():
        bad = ~np.isfinite(d).all(axis=1)
        res.quality[bad & (res.quality <= Quality.DEGRADED)] = Quality.SOLVER_FAILED
    up = tilt_up_vectors(data)
    ref = data.reference
    if R_cm_ref and np.isfinite(up[ref]).all():
        res.level_displacement_mm = {}
        res.level_sigma_mm = {}
        for m, d in res.displacement_mm.items():
            if m in R_cm_ref:
                B = level_basis(R_cm_ref[m], -up[ref])
                res.level_displacement_mm[m] = d @ B.T
                res.level_sigma_mm[m] = np.full_like(d, np.nan)
            else:
                res.level_displacement_mm[m] = np.full_like(d, np.nan)
                res.level_sigma_mm[m] = np.full_like(d, np.nan)
    return res
