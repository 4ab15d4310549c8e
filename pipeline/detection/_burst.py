"""Burst averaging of corners (paper section 4.2) with robust rejection of outlier frames."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from pipeline.core import FrameStatus

MAD_TO_SIGMA = 1.4826
FLOOR_PX = 0.02   # frames within this RMS of the burst median are never rejected


@dataclass
class BurstAverage:
    """A burst's mean corners ``mean`` (K, 2), NaN where no kept frame found them.

    ``sigma_px`` is the one-sigma of one averaged corner coordinate, from the scatter of the
    kept frames (NaN with fewer than two); ``rejected`` (F,) marks the outlier frames dropped;
    ``status`` (F,) is the input status with those frames set to REJECTED.
    ``frame_board_sigma_px`` is the i.i.d. sigma of ONE frame with the same board-scale (affine)
    error as the scatter shows, with ``board_dof`` degrees of freedom (see board_scale_sigma_px).
    """

    mean: np.ndarray
    sigma_px: float
    n_used: int
    rejected: np.ndarray
    status: np.ndarray
    frame_board_sigma_px: float = float("nan")
    board_dof: int = 0


AFFINE_DIM = 6


def affine_basis(xy_px: np.ndarray) -> np.ndarray:
    """Orthonormal basis (2K, 6) of the affine displacement fields of K image points (x, y interleaved)."""
    p = xy_px - xy_px.mean(axis=0)
    p = p / max(float(np.sqrt(np.mean(p**2))), 1e-9)
    B = np.zeros((2 * len(p), AFFINE_DIM))
    B[0::2, 0] = 1.0
    B[1::2, 1] = 1.0
    B[0::2, 2], B[0::2, 3] = p[:, 0], p[:, 1]
    B[1::2, 4], B[1::2, 5] = p[:, 0], p[:, 1]
    return np.linalg.qr(B)[0]


def board_scale_sigma_px(corners_px: np.ndarray, mean_px: np.ndarray) -> tuple[float, int]:
    """Per-frame i.i.d.-equivalent sigma of the board-scale part of the burst scatter, and its dof.

    Shimmer warps a whole board smoothly, so its per-corner scatter understates what it does to a
    pose. A board's depth comes from its image scale, its orientation from the other linear modes
    (rotation, stretch, shear), and at 9.75 m depth sets dz and, through the viewing angle, most
    of dx: so the energy of each kept frame's deviation from the burst mean in the 4 linear modes
    of the affine field (translation left out: shimmer's long waves put most energy there, and
    it moves d by hundredths of a mm), per mode and corrected for the mean's share ((F-1)/F),
    is the sigma i.i.d. noise would need for the same pose error.
    Only corners found in every frame count; (NaN, 0) with < 2 frames or < 4 such corners.
    """
    F = len(corners_px)
    common = np.isfinite(corners_px[..., 0]).all(axis=0) & np.isfinite(mean_px[:, 0])
    if F < 2 or common.sum() < 4:
        return float("nan"), 0
    Q = affine_basis(mean_px[common])[:, 2:]        # the linear modes (translation dropped)
    dev = (corners_px[:, common] - mean_px[None, common]).reshape(F, -1)
    modes = Q.shape[1]
    energy = np.sum((dev @ Q) ** 2) / (modes * (F - 1))
    return float(np.sqrt(energy)), modes * (F - 1)


def frame_deviation_px(corners_px: np.ndarray, reference_px: np.ndarray) -> np.ndarray:
    """RMS distance (F,) of each frame's found corners from a reference (K, 2); NaN if none found."""
    d2 = np.sum((corners_px - reference_px[None]) ** 2, axis=2)
    n = np.isfinite(d2).sum(axis=1)
    with np.errstate(invalid="ignore"):
        return np.where(n > 0, np.sqrt(np.nansum(d2, axis=1) / np.maximum(n, 1)), np.nan)


def average_burst(
    corners_px: np.ndarray, status: np.ndarray, *, k_mad: float = 5.0, floor_px: float = FLOOR_PX,
) -> BurstAverage:
    """Average a burst's corners (F, K, 2) over its usable frames, dropping outlier frames.

    A frame is an outlier when its RMS distance from the burst's per-corner median exceeds
    median + ``k_mad`` × 1.4826 × MAD of those distances (and ``floor_px``).
    """
    corners_px = np.asarray(corners_px, dtype=float)
    status = np.asarray(status).astype(np.int8)
    n_frames, n_corners = corners_px.shape[:2]
    usable = np.isin(status, (FrameStatus.OK, FrameStatus.PARTIAL))
    usable &= np.isfinite(corners_px[:, :, 0]).any(axis=1)
    rejected = np.zeros(n_frames, dtype=bool)
    if usable.sum() == 0:
        return BurstAverage(np.full((n_corners, 2), np.nan), float("nan"), 0, rejected, status.copy())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)        # all-NaN corners stay NaN
        median = np.nanmedian(corners_px[usable], axis=0)
    dev = frame_deviation_px(corners_px, median)
    if usable.sum() >= 3:
        d = dev[usable]
        centre = np.median(d)
        threshold = max(centre + k_mad * MAD_TO_SIGMA * np.median(np.abs(d - centre)), floor_px)
        rejected = usable & (dev > threshold)
    kept = usable & ~rejected
    sel = corners_px[kept]
    n_obs = np.isfinite(sel[:, :, 0]).sum(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(sel, axis=0)
    resid = sel - mean[None]
    dof = 2 * int(np.sum(np.maximum(n_obs - 1, 0)))
    if dof > 0:
        sigma_one = float(np.sqrt(np.nansum(resid**2) / dof))
        sigma = sigma_one / np.sqrt(kept.sum())
    else:
        sigma = float("nan")
    out_status = status.copy()
    out_status[rejected] = FrameStatus.REJECTED
    board_sigma, board_dof = board_scale_sigma_px(sel, mean)
    return BurstAverage(mean, float(sigma), int(kept.sum()), rejected, out_status, board_sigma, board_dof)
