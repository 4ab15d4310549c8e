"""Typed values passed between detection, the solvers and composition (no I/O here)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import Board, Intrinsics

DEFAULT_MOUNTING = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # R_cs


@dataclass(frozen=True)
class CaptureData:
    """Everything a solver needs for a campaign (or a window of it), one row per capture.

    ``corners_px[target]`` is (C, K, 2), burst-averaged, canonical order, NaN where missing;
    ``corner_sigma_px[target]`` is (C,) the one-sigma of one averaged corner coordinate
    (from the burst scatter; NaN when unknown, solvers then use their default).
    ``tilt_deg`` is (C, 2) burst-averaged (tilt_x_deg, tilt_y_deg), NaN where missing.
    """

    time_us: np.ndarray
    corners_px: dict[str, np.ndarray]
    boards: dict[str, Board]
    roles: dict[str, str]                       # target -> "stationary" | "moving"
    intrinsics: Intrinsics
    reference: int = 0
    corner_sigma_px: dict[str, np.ndarray] = field(default_factory=dict)
    intrinsics_sigma: dict[str, float] | None = None   # fx, fy, cx, cy, k1.. one-sigma
    tilt_deg: np.ndarray | None = None
    tilt_sigma_deg: float = 0.005
    temperature_c: np.ndarray | None = None
    R_cs: np.ndarray = field(default_factory=lambda: DEFAULT_MOUNTING.copy())
    quality: np.ndarray | None = None           # (C,) pipeline.quality.Quality from detection

    @property
    def n_captures(self) -> int:
        return len(self.time_us)

    @property
    def stationary(self) -> list[str]:
        return [n for n, r in self.roles.items() if r == "stationary"]

    @property
    def moving(self) -> list[str]:
        return [n for n, r in self.roles.items() if r == "moving"]


@dataclass
class MethodResult:
    """What every method returns; compose.py turns it into ``results/<method>``.

    Per moving target: ``displacement_mm`` and ``sigma_mm`` (C, 3) in the contract's frame
    (moving board frame at the reference capture), NaN where not solved; ``level_*`` the same
    in the level frame when gravity is known. Camera motion is relative to the reference
    capture (see docs/architecture.md). ``quality`` is (C,) pipeline.quality.Quality.
    """

    method: str
    displacement_mm: dict[str, np.ndarray]
    sigma_mm: dict[str, np.ndarray]
    camera_t_mm: np.ndarray
    camera_r_deg: np.ndarray
    reproj_rms_px: np.ndarray
    corners_used: dict[str, np.ndarray]
    quality: np.ndarray
    notes: list[str] = field(default_factory=list)       # what happened, for the log
    level_displacement_mm: dict[str, np.ndarray] | None = None
    level_sigma_mm: dict[str, np.ndarray] | None = None
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # method-specific (C,) arrays
