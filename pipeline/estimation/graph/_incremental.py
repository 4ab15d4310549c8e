"""iSAM2 over a running campaign: :class:`IncrementalGraph` starts from a batch solve and
appends one capture at a time, with its displacement and marginal sigma.
"""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np

from pipeline.core import CaptureData, rotation_matrix, up_camera_from_tilt
from pipeline.estimation import (
    CORNER_SIGMA_PX,
    SolveOptions,
    solve_translation,
    tilt_increment_rvec,
    usable_corners,
)
from pipeline.estimation.graph._factors import (
    add_capture_factors,
    build_graph,
    noise_models,
    optimize,
)
from pipeline.estimation.graph._keys import (
    MM,
    cal_key,
    cam_key,
    intrinsics,
    mov_key,
    pose,
    stat_key,
)
from pipeline.estimation.graph._marginals import displacement_jacobian
from pipeline.estimation.graph._prepare import fold_k3, four_term, gauge_target, prepare
from pipeline.estimation.graph._start import initial_values

RELINEARIZE_THRESHOLD = 1e-2  # iSAM2: tangent-space change (m, rad) that triggers relinearization
RELINEARIZE_SKIP = 10


class IncrementalGraph:
    """iSAM2 over a running campaign: a batch start, then :meth:`append` one capture at a time.

    The batch refines the intrinsics; iSAM2 then holds them at that estimate (fixed-K factors):
    with them free the system is too poorly conditioned for iSAM2's undamped steps. Re-run the
    batch (``solve_graph``) now and then to refine them again.
    """

    def __init__(self, data: CaptureData, options: SolveOptions | None = None):
        options = options or SolveOptions()
        self.prep = prepare(data, options)
        if gauge_target(self.prep) is None:
            raise ValueError("the reference capture must show the stationary and a moving target")
        values = initial_values(self.prep, self.prep.init)
        values = optimize(build_graph(self.prep, values, robust=False), values)
        robust = options.huber_k is not None
        if robust:
            values = optimize(build_graph(self.prep, values, robust=True), values)
        if values.exists(cal_key()):
            intr = intrinsics(values.atCal3DS2(cal_key()), data.intrinsics.dist[4])
            values.erase(cal_key())
            self.prep.data = replace(self.prep.data, intrinsics=intr)
        self.options = replace(options, refine_intrinsics=False)
        self.prep.options = self.options
        graph = build_graph(self.prep, values, robust=robust)
        self.models = noise_models(self.prep, values, robust=robust)
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = RELINEARIZE_SKIP
        params.setRelinearizeThreshold(RELINEARIZE_THRESHOLD)
        self.isam = gtsam.ISAM2(params)
        self.isam.update(graph, values)
        self.values = self.isam.calculateEstimate()
        self.last = int(np.flatnonzero(self.prep.included)[-1])

    @property
    def n_captures(self) -> int:
        return self.prep.data.n_captures

    def append(self, corners_px: dict[str, np.ndarray], tilt_deg=None, time_us: int = 0,
               corner_sigma_px: dict[str, float] | None = None):
        """Add one capture; returns ({target: d (3,) mm}, {target: sigma (3,) mm}), NaN if unusable."""
        i = self._extend(corners_px, tilt_deg, time_us, corner_sigma_px or {})
        nan = {m: np.full(3, np.nan) for m in self.prep.data.moving}
        if not self.prep.included[i]:
            return nan, dict(nan)
        new = gtsam.Values()
        ref = self.prep.data.reference
        s0 = self.prep.data.stationary[0]
        W = self.values.atPose3(cam_key(self.last))
        R_cs, t_cs = self._pose(s0, self.values.atPose3(stat_key(0)), W)
        W = self.values.atPose3(stat_key(0)).inverse().compose(pose(R_cs, t_cs).inverse())
        new.insert(cam_key(i), W)
        for j, m in enumerate(self.prep.data.moving):
            if not (self.prep.masks[m][i].any() and self.values.exists(mov_key(j, ref))):
                continue
            N_ref = self.values.atPose3(mov_key(j, ref))
            R, t = self._pose(m, N_ref, W)
            M_i = W.compose(pose(R, t))
            new.insert(mov_key(j, i), gtsam.Pose3(N_ref.inverse().rotation(), M_i.translation()).inverse())
        g = gtsam.NonlinearFactorGraph()
        both = gtsam.Values(self.values)
        both.insert(new)
        add_capture_factors(g, self.prep, both, i, self.models, self.last)
        self.isam.update(g, new)
        self.values = self.isam.calculateEstimate()
        self.last = i
        disp, sig = {}, {}
        for j, m in enumerate(self.prep.data.moving):
            key = mov_key(j, i)
            if not self.values.exists(key):
                disp[m], sig[m] = nan[m], nan[m]
                continue
            d, J = displacement_jacobian(self.values.atPose3(mov_key(j, ref)), self.values.atPose3(key))
            S = self.isam.jointMarginalCovariance([mov_key(j, ref), key]).fullMatrix()
            disp[m] = d / MM
            sig[m] = np.sqrt(np.clip(np.diag(J @ S @ J.T), 0, None)) / MM
        return disp, sig

    def _pose(self, name: str, bTl, W_guess):
        """Pose of board ``name`` in the newest capture for the initial values: rotation from the
        current estimate turned by the tilt increment (yaw unchanged), translation re-solved."""

        p, i, ref = self.prep, self.n_captures - 1, self.prep.data.reference
        W_ref = self.values.atPose3(cam_key(ref))
        R_cb_ref = bTl.compose(W_ref).inverse().rotation().matrix()
        R_cb = bTl.compose(W_guess).inverse().rotation().matrix()
        if np.isfinite(p.up_cam[i]).all() and np.isfinite(p.up_cam[ref]).all():
            R_cb = rotation_matrix(tilt_increment_rvec(p.up_cam[ref], p.up_cam[i])) @ R_cb_ref
        t0 = bTl.compose(W_guess).inverse().translation() / MM
        mask = p.masks[name][i]
        t, _ = solve_translation(p.data.boards[name].points_mm[mask], p.corners[name][i][mask],
                                 R_cb, t0, four_term(p.data.intrinsics))
        return R_cb, t

    def _extend(self, corners_px, tilt_deg, time_us, corner_sigma_px) -> int:
        """Append one capture's measurements to the prepared arrays; returns its index."""

        p, data = self.prep, self.prep.data
        i = data.n_captures
        corners = {n: np.concatenate([data.corners_px[n], np.asarray(corners_px[n], float)[None]])
                   for n in p.boards}
        tilt = None if data.tilt_deg is None else np.concatenate(
            [data.tilt_deg, np.asarray(tilt_deg if tilt_deg is not None else [np.nan] * 2, float)[None]])
        p.data = replace(data, time_us=np.append(data.time_us, time_us), corners_px=corners,
                         tilt_deg=tilt, quality=None)
        for n in p.boards:
            mask, why = usable_corners(corners[n][i], data.boards[n].points_mm, self.options.min_corners)
            if why:
                mask = np.zeros_like(mask)
            p.masks[n] = np.concatenate([p.masks[n], mask[None]])
            p.corners[n] = np.concatenate([p.corners[n], fold_k3(corners[n][i:], data.intrinsics)])
            default = self.options.corner_sigma_px or CORNER_SIGMA_PX
            p.sigma_px[n] = np.append(p.sigma_px[n], corner_sigma_px.get(n, default))
        up = np.full(3, np.nan)
        if self.options.use_tilt and tilt is not None and np.isfinite(tilt[i]).all():
            up = up_camera_from_tilt(*tilt[i], data.R_cs)
        p.up_cam = np.concatenate([p.up_cam, up[None]])
        p.included = np.append(p.included, p.masks[data.stationary[0]][i].any())
        return i
