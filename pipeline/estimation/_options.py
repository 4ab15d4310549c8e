"""Solver options and default noise levels: each constant carries its unit and its reason."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core import Intrinsics

CORNER_SIGMA_PX = 0.05          # default one-sigma of a burst-averaged corner coordinate
MIN_CORNERS = 6                 # fewest corners of one board for a pose
MAX_RMS_PX = 2.0                # a closed-form pose with a worse reprojection RMS is rejected
HUBER_K = 3.0                   # Huber threshold in sigmas: 1.345 cost 9% RMSE in depth here (measured)
PRINCIPAL_POINT_SIGMA_PX = 5.0  # calibration prior when the campaign gives no sigmas
FOCAL_SIGMA_PX = 1.0            # cap: at 9.75 m the frames add no information on f (see graph)
K1_SIGMA, K2_SIGMA, P_SIGMA = 0.02, 0.2, 2e-4
TILT_GATE_DEG = 0.5             # a reading this far from its neighbours' median is an outlier
TILT_GATE_WINDOW = 2            # neighbours on each side for that median
CORNER_OUTLIER_PX = 1.0         # a corner this far (and 5x the median) from its pose is dropped
YAW_SIGMA_DEG = 0.01            # camera yaw about gravity vs the reference (the tilt cannot see it)
PIER_ROTATION_SIGMA_DEG = 1.0   # moving-target rotation freedom when pier_rotation is on


@dataclass(frozen=True)
class SolveOptions:
    """Noise levels and switches of the solvers; None means 'from the data, else the default'."""

    corner_sigma_px: float | None = None
    tilt_sigma_deg: float | None = None
    intrinsics_sigma: dict[str, float] | None = None
    huber_k: float | None = HUBER_K          # None: plain least squares only
    pier_rotation: bool = False              # graph: let the moving target rotate too
    use_tilt: bool = True                    # graph: attitude factors from the CX-1
    yaw_sigma_deg: float | None = YAW_SIGMA_DEG  # graph, with tilt: yaw prior vs reference
    drift_sigma_mm: float | None = None      # graph: between-factor on consecutive camera poses
    refine_intrinsics: bool = True           # graph: Cal3DS2 variable on its prior
    # graph refining K: only the aspect ratio fx − fy; the rest held at the calibration (its
    # prior at the floors) and its covariance carried into the sigmas (docs/estimation.md)
    refine_only_aspect: bool = False
    # graph holding K: add the calibration's covariance to the sigmas (off: K is a refined
    # estimate held by an incremental window, whose small posterior share is left out)
    carry_calibration: bool = True
    marginals: bool = True                   # graph: compute sigmas
    window_captures: int | None = None       # graph: solve windows of this many captures
    min_corners: int = MIN_CORNERS
    # graph: variance components from the residuals (pipeline/estimation/_vce.py): scale each
    # board's corner sigmas / the tilt sigma by their estimated factor, iterated (docs/estimation.md)
    estimate_corner_sigma: bool = False
    estimate_tilt_sigma: bool = False
    # graph: variance factors held (an incremental window keeps the last batch's): {group: factor}
    noise_factors: dict[str, float] | None = None


INTRINSICS_ATTR = "solved_intrinsics"   # a result attribute: the intrinsics a solve ended with
FOCAL_ATTR = "focal_sigma_px"           # a result attribute: the focal sigma the graph's sigmas carry
NOISE_ATTR = "noise_estimate"           # a result attribute: the variance components a solve estimated


def intrinsics_list(intr: Intrinsics) -> list[float]:
    """[fx_px, fy_px, cx_px, cy_px, k1, k2, p1, p2, k3]: intrinsics as a dataset attribute."""
    return [float(v) for v in (intr.fx, intr.fy, intr.cx, intr.cy, *intr.dist)]


def intrinsics_from_list(values) -> Intrinsics:
    """The inverse of :func:`intrinsics_list`."""
    fx, fy, cx, cy, *dist = (float(v) for v in values)
    return Intrinsics(fx, fy, cx, cy, tuple(dist))
