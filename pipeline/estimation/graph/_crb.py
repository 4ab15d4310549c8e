"""Known-truth campaigns at the corner level and the Cramér–Rao bound of the graph on them.

``lab_truth`` builds the paper's geometry (two 5×4 boards at 9.75 m / 9.85 m, 50 mm lens,
cantilever camera motion) as exact poses; ``capture_data`` projects it with
``geometry.project_points`` and adds Gaussian corner and tilt noise: the corner-level Monte
Carlo used by the tests and benchmarks/accuracy.py. ``crb_sigma_mm`` is the one-sigma bound
implied by that noise: the marginal covariance of the same factor graph linearized at the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core import (
    DEFAULT_MOUNTING,
    Board,
    CaptureData,
    Intrinsics,
    project_points,
    rot_x,
    rot_y,
    rot_z,
    tilt_from_R_wc,
)
from pipeline.estimation import SolveOptions
from pipeline.estimation.graph._solve import (
    build_graph,
    initial_values,
    marginals_with_retry,
    prepare,
)

PAPER_INTRINSICS = Intrinsics(10416.7, 10416.7, 1296.0, 1024.0, (0.0, 0.0, 0.0, 0.0, 0.0))
PAPER_BOARD = Board(5, 4, 31.75)
CANTILEVER_MM = 203.2
TABLE4_DISPLACEMENTS_MM = (0.0, 1.588, 3.175, 6.35, 12.7, 25.4, 50.8)


@dataclass(frozen=True)
class Truth:
    """Exact poses per capture: board -> (R_cb (C,3,3), t_cb_mm (C,3)); level world frame W."""

    poses: dict[str, tuple[np.ndarray, np.ndarray]]
    R_wc: np.ndarray                 # (C,3,3) camera axes in the level world frame
    displacement_mm: np.ndarray      # (C,3) of the moving board, its frame at the reference
    boards: dict[str, Board]
    roles: dict[str, str]
    intrinsics: Intrinsics

    @property
    def n_captures(self) -> int:
        return len(self.displacement_mm)


def lab_truth(
    displacement_mm: np.ndarray, theta_rad: np.ndarray, *,
    yaw_rad: np.ndarray | None = None, intrinsics: Intrinsics = PAPER_INTRINSICS,
) -> Truth:
    """The paper's lab: camera on a cantilever (rotation θ about camera x, drop 2/3·θ·L)."""
    d = np.asarray(displacement_mm, dtype=float).reshape(-1, 3)
    theta = np.asarray(theta_rad, dtype=float).reshape(-1)
    yaw = np.zeros_like(theta) if yaw_rad is None else np.asarray(yaw_rad, dtype=float)
    R_wc0 = rot_x(np.radians(-0.8)) @ rot_z(np.radians(0.3))
    R_wm = rot_y(np.radians(6.0)) @ rot_x(np.radians(-3.0))
    R_ws = rot_y(np.radians(-5.0)) @ rot_x(np.radians(2.0)) @ rot_z(np.radians(1.0))
    o_m0 = np.array([-330.0, -40.0, 9750.0])
    o_s = np.array([240.0, 20.0, 9850.0])
    C = len(d)
    R_wc = np.stack([rot_y(yaw[i]) @ R_wc0 @ rot_x(theta[i]) for i in range(C)])
    c = np.stack([np.array([0.0, -2.0 / 3.0 * theta[i] * CANTILEVER_MM, 0.0]) for i in range(C)])
    poses = {"stationary": (np.stack([R_wc[i].T @ R_ws for i in range(C)]),
                            np.stack([R_wc[i].T @ (o_s - c[i]) for i in range(C)])),
             "moving": (np.stack([R_wc[i].T @ R_wm for i in range(C)]),
                        np.stack([R_wc[i].T @ (o_m0 + R_wm @ d[i] - c[i]) for i in range(C)]))}
    return Truth(poses, R_wc, d, {"moving": PAPER_BOARD, "stationary": PAPER_BOARD},
                 {"moving": "moving", "stationary": "stationary"}, intrinsics)


def table4_truth(axis: int) -> Truth:
    """Reference capture without the weight, then the paper's seven positions along ``axis``."""
    d = np.zeros((8, 3))
    d[1:, axis] = TABLE4_DISPLACEMENTS_MM
    theta = np.r_[0.0, np.full(7, -0.004)]
    return lab_truth(d, theta)


def capture_data(
    truth: Truth, *, corner_sigma_px: float, tilt_sigma_deg: float, seed: int = 0,
    intrinsics: Intrinsics | None = None, R_cs: np.ndarray = DEFAULT_MOUNTING,
    tilt_offset_deg: tuple[float, float] = (0.0, 0.0),
) -> CaptureData:
    """Project the truth, add Gaussian corner noise (px) and tilt noise (deg) per capture."""
    rng = np.random.default_rng(seed)
    C = truth.n_captures
    corners = {}
    for name, (R, t) in truth.poses.items():
        pts = truth.boards[name].points_mm
        clean = np.stack([project_points(pts, R[i], t[i], truth.intrinsics) for i in range(C)])
        corners[name] = clean + rng.normal(0.0, corner_sigma_px, clean.shape)
    tilt = np.array([tilt_from_R_wc(truth.R_wc[i], R_cs) for i in range(C)])
    tilt += np.asarray(tilt_offset_deg) + rng.normal(0.0, tilt_sigma_deg, tilt.shape)
    return CaptureData(
        time_us=1_780_000_000_000_000 + np.arange(C, dtype=np.int64) * 600_000_000,
        corners_px=corners, boards=dict(truth.boards), roles=dict(truth.roles),
        intrinsics=intrinsics or truth.intrinsics,
        corner_sigma_px={n: np.full(C, corner_sigma_px) for n in corners},
        tilt_deg=tilt, tilt_sigma_deg=max(tilt_sigma_deg, 1e-6), R_cs=np.asarray(R_cs, dtype=float),
    )


def crb_sigma_mm(data: CaptureData, truth: Truth, options=None) -> dict[str, np.ndarray]:
    """One-sigma Cramér–Rao bound of the displacement (C,3) per moving target, mm.

    The marginals are computed as the product's are (``marginals_with_retry``: GTSAM's, else
    the exact fallbacks of ``pipeline.estimation.graph._conditioning``); NaN if none works.

    The graph's plain least-squares factors linearized at the true poses: J^T J is the Fisher
    information of the Gaussian corner and tilt noise, its marginal covariance the bound.
    """
    from dataclasses import replace


    options = replace(options or SolveOptions(), huber_k=None)
    exact = replace(data, intrinsics=truth.intrinsics)
    prep = prepare(exact, options)
    values = initial_values(prep, truth.poses)
    graph = build_graph(prep, values, robust=False)
    out = marginals_with_retry(prep, values, graph, [])
    if out is None:
        return {m: np.full((data.n_captures, 3), np.nan) for m in data.moving}
    return {m: np.sqrt(np.einsum("cii->ci", c)) for m, c in out[1].items()}
