"""The detector's systematic corner error that remains on noise-free renders: a floor for the sigma.

``refine_grid`` measures each edge by column centroids, which are exact on a box-sampled image
whatever the sub-pixel phase or the blur; what remains is the quantisation of the image (8 bits
chiefly) and, on small squares, the few columns per edge. That error is fixed by where the
board lies on the pixel grid, so it is common to every frame of a burst of a still scene and
no burst averages it. Its size is measured by ``benchmarks/detector_systematics.py`` as the
i.i.d.-equivalent sigma of the corner errors in the board's four linear modes (rotation,
scale, stretch, shear: what moves a pose; the same measure as ``board_scale_sigma_px``) over
sub-pixel phases, orientations and blurs; the table below is that measure rounded up.
"""

from __future__ import annotations

import warnings

import numpy as np

# (px per square, floor px), i.i.d.-equivalent corner sigma per axis, measured on noise-free
# renders of the presets' 5×4 board (docs/detection.md, "The detector's systematic error").
FLOOR_8BIT_PX = ((17.0, 0.0025), (34.0, 0.0025), (68.0, 0.0008))
FLOOR_10BIT_PX = ((17.0, 0.0010), (34.0, 0.0003), (68.0, 0.0003))


def systematic_floor_px(px_per_square: float, *, bit_depth: int = 8) -> float:
    """The detector's systematic corner error (px, one sigma per axis) for squares of this size.

    Interpolated in log(px per square) between the measured sizes; below the smallest measured
    size it grows as 1/size (fewer pixels per edge), above the largest it stays. ``bit_depth``
    8 uses the 8-bit table, 10 and more the 10-bit one. NaN for a size that is not positive
    and finite (a board not found).
    """
    if not np.isfinite(px_per_square) or px_per_square <= 0:
        return float("nan")
    if bit_depth < 8:
        raise ValueError(f"bit_depth must be at least 8, got {bit_depth}")
    table = np.array(FLOOR_8BIT_PX if bit_depth < 10 else FLOOR_10BIT_PX)
    size, floor = table[:, 0], table[:, 1]
    if px_per_square < size[0]:
        return float(floor[0] * size[0] / px_per_square)
    return float(np.interp(np.log(px_per_square), np.log(size), floor))


def square_px_of(corners_px: np.ndarray) -> np.ndarray:
    """Pixels per square (...,) of boards' corners (..., K, 2): the median distance from each
    found corner to its nearest found neighbour (an adjacent corner on a checkerboard); NaN
    with fewer than two corners."""
    c = np.asarray(corners_px, dtype=float)
    d = np.linalg.norm(c[..., :, None, :] - c[..., None, :, :], axis=-1)
    K = c.shape[-2]
    d[..., np.arange(K), np.arange(K)] = np.nan
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN rows: a board not found
        return np.nanmedian(np.nanmin(d, axis=-1), axis=-1)


def corner_floor_px(corners_px: np.ndarray, *, bit_depth: int = 8) -> np.ndarray:
    """``systematic_floor_px`` (...,) of each board (..., K, 2) for its own square size; NaN
    where it was not found."""
    pps = square_px_of(corners_px)
    out = [systematic_floor_px(float(p), bit_depth=bit_depth) for p in np.ravel(pps)]
    return np.reshape(out, np.shape(pps))
