"""Variance components of the graph: per board, the corners' residual in the 4 linear modes
of the image field (rotation, scale, stretch, shear: what the i.i.d.-equivalent corner sigma
stands for, and where the burst-common error of shimmer and pixel phase lives) and in the rest;
and the tilt readings. From the whitened residuals and redundancy of the plain least-squares
graph at its solution (``pipeline.estimation.variance_factors``).

Each board-capture's whitened reprojection rows (one sigma per board and capture) are rotated
by an orthonormal basis whose first 4 vectors are the linear modes of that board's corners:
the normal matrix is unchanged, so the redundancy splits exactly between ``<board>`` (modes)
and ``<board>/rest``. A free board pose would absorb all 4 modes; in the graph the camera's
rotation (tilt, yaw prior), the moving board's (rigid) and the stationary board's (constant)
are shared across captures, so rotation, stretch and shear stay redundant and measure the
burst-mean error's size; the scale mode (depth) is absorbed per capture, and the isotropy the
burst sigma already assumes carries the estimate to it. Priors (board points, calibration,
gauge), the rigid link, the yaw prior and drift keep their sigmas.
"""

from __future__ import annotations

from dataclasses import replace

import gtsam
import gtsam_unstable
import numpy as np

from pipeline.estimation import variance_factors
from pipeline.estimation.graph._keys import CORNERS_PER_BOARD
from pipeline.estimation.graph._prepare import Prepared

TILT_GROUP = "tilt"
MIN_TILT_REDUNDANCY = 8.0   # fewer: the tilt factor is too noisy to use (keep the sensor's own)


def row_blocks(graph, prep: Prepared) -> tuple[np.ndarray, dict, list[str]]:
    """Per whitened row of ``graph``: its group index (-1: not estimated; boards' corners are
    relabelled by :func:`mode_rows`), the rows of each (board, pose key) block of
    reprojection factors in corner order, and the group names."""
    names = [*prep.boards, *[f"{n}/rest" for n in prep.boards], TILT_GROUP]
    labels, blocks, row = [], {}, 0
    for k in range(graph.size()):
        f = graph.at(k)
        dim = f.dim()
        label = -1
        if isinstance(f, gtsam_unstable.ProjectionFactorPPPCCal3DS2 | gtsam_unstable.ProjectionFactorPPPCal3DS2):
            board = gtsam.Symbol(f.keys()[2]).index() // CORNERS_PER_BOARD
            capture = gtsam.Symbol(f.keys()[1]).index()
            blocks.setdefault((board, capture), []).extend(range(row, row + dim))
            label = board
        elif isinstance(f, gtsam.AttitudeFactorPose3):
            label = len(names) - 1
        labels.append(np.full(dim, label))
        row += dim
    return (np.concatenate(labels) if labels else np.zeros(0, int)), blocks, names


def linear_modes(xy_px: np.ndarray) -> np.ndarray:
    """Orthonormal basis (2K, 4) of the linear (translation-free affine) displacement fields
    of K image points, x and y interleaved: the modes the burst sigma is measured in
    (``pipeline.detection.affine_basis`` without its translations; estimation does not import
    detection)."""
    p = xy_px - xy_px.mean(axis=0)
    p = p / max(float(np.sqrt(np.mean(p**2))), 1e-9)
    B = np.zeros((2 * len(p), 6))
    B[0::2, 0] = 1.0
    B[1::2, 1] = 1.0
    B[0::2, 2], B[0::2, 3] = p[:, 0], p[:, 1]
    B[1::2, 4], B[1::2, 5] = p[:, 0], p[:, 1]
    return np.linalg.qr(B)[0][:, 2:]


def mode_rows(A, b: np.ndarray, groups: np.ndarray, blocks: dict, xy, n_boards: int):
    """The whitened system with each board-capture block rotated: its first 4 rows the
    linear modes of the corners ``xy(board, capture)`` (K, 2) (group = board), the others
    the rest (group = board + n_boards)."""
    import scipy.sparse as sp

    A = sp.csr_matrix(A)
    parts_A, parts_b, parts_g, done = [], [], [], np.zeros(len(b), bool)
    for (board, capture), rows in blocks.items():
        rows = np.asarray(rows)
        done[rows] = True
        if len(rows) < 12:               # < 6 corners: no modes worth the name
            parts_A.append(A[rows])
            parts_b.append(b[rows])
            parts_g.append(np.full(len(rows), board + n_boards))
            continue
        Q = linear_modes(xy(board, capture))    # rows: corners in order, x and y interleaved
        full = np.linalg.qr(Q, mode="complete")[0]
        full[:, :4] = Q
        T = sp.csr_matrix(full.T)
        parts_A.append(T @ A[rows])
        parts_b.append(full.T @ b[rows])
        parts_g.append(np.r_[np.full(4, board), np.full(len(rows) - 4, board + n_boards)])
    other = np.flatnonzero(~done)
    parts_A.append(A[other])
    parts_b.append(b[other])
    parts_g.append(groups[other])
    return sp.vstack(parts_A).tocsr(), np.concatenate(parts_b), np.concatenate(parts_g)


def graph_variance_factors(graph, values, prep: Prepared) -> dict[str, dict]:
    """Per group: n, vpv, r and factor (vpv / r) of the plain graph at ``values``."""
    gfg = graph.linearize(values)
    ijv = gfg.sparseJacobian_()
    rows, cols = ijv[0].astype(int) - 1, ijv[1].astype(int) - 1
    n_rows, n_cols = int(rows.max()) + 1, int(cols.max())      # the last column holds b
    is_b = cols == n_cols
    import scipy.sparse as sp

    A = sp.csr_matrix((ijv[2][~is_b], (rows[~is_b], cols[~is_b])), shape=(n_rows, n_cols))
    b = np.zeros(n_rows)
    np.add.at(b, rows[is_b], ijv[2][is_b])
    groups, blocks, names = row_blocks(graph, prep)

    def xy(board: int, capture: int) -> np.ndarray:
        n = prep.boards[board]
        return prep.corners[n][capture][prep.masks[n][capture]]

    A, b, groups = mode_rows(A, b, groups, blocks, xy, len(prep.boards))
    out = {}
    for g, gf in variance_factors(A, b, groups).items():
        out[names[g]] = {"n": gf.n, "vpv": gf.vpv, "r": gf.r, "factor": gf.factor}
    return out


def scaled(prep: Prepared, factors: dict[str, float], tilt_sigma_deg: float) -> tuple[Prepared, float]:
    """``prep`` with each board's corner sigmas times √factor, and the tilt sigma times √its."""
    sigma = {n: s * np.sqrt(factors.get(n, 1.0)) for n, s in prep.sigma_px.items()}
    return replace(prep, sigma_px=sigma), tilt_sigma_deg * np.sqrt(factors.get(TILT_GROUP, 1.0))
