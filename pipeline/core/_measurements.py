"""Typed values passed between detection, the solvers and composition (no I/O here)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.core._geometry import Board, Intrinsics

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
    quality: np.ndarray | None = None           # (C,) pipeline.core._quality.Quality from detection

    @property
    def n_captures(self) -> int:
        return len(self.time_us)

    @property
    def stationary(self) -> list[str]:
        return [n for n, r in self.roles.items() if r == "stationary"]

    @property
    def moving(self) -> list[str]:
        return [n for n, r in self.roles.items() if r == "moving"]

    def select(self, rows: np.ndarray) -> CaptureData:
        """The captures at ``rows`` (sorted indices, the reference among them) as a window."""
        rows = np.asarray(rows)
        pick = lambda a: None if a is None else np.asarray(a)[rows]
        return replace(
            self, time_us=self.time_us[rows], corners_px={n: c[rows] for n, c in self.corners_px.items()},
            reference=int(np.flatnonzero(rows == self.reference)[0]),
            corner_sigma_px={n: np.asarray(s)[rows] for n, s in self.corner_sigma_px.items()},
            tilt_deg=pick(self.tilt_deg), temperature_c=pick(self.temperature_c),
            quality=pick(self.quality),
        )


@dataclass
class MethodResult:
    """What every method returns; compose.py turns it into ``results/<method>``.

    Per moving target: ``displacement_mm`` and ``sigma_mm`` (C, 3) in the contract's frame
    (moving board frame at the reference capture), NaN where not solved; ``level_*`` the same
    in the level frame when gravity is known. Camera motion is relative to the reference
    capture (see docs/architecture.md). ``quality`` is (C,) pipeline.core._quality.Quality.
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
    attrs: dict = field(default_factory=dict)    # method-specific dataset attributes (JSON values)


def merge_windows(parts: list[tuple[np.ndarray, MethodResult]], n_captures: int,
                  reference: int) -> MethodResult:
    """One result from windows solved apart: rows (indices into the campaign) and their result.
    A capture in several windows (the reference) keeps the first window's values."""
    def fill(full, part, rows, taken):
        new = ~taken[rows]
        full[rows[new]] = part[new]

    first = parts[0][1]
    level = next((r for _, r in parts if r.level_displacement_mm is not None), first)
    C = n_captures

    def blank(a):
        return np.full((C, *np.shape(a)[1:]), np.nan if np.issubdtype(np.asarray(a).dtype, np.floating)
                       else 0, dtype=np.asarray(a).dtype)

    out = MethodResult(
        method=first.method,
        displacement_mm={m: blank(v) for m, v in first.displacement_mm.items()},
        sigma_mm={m: blank(v) for m, v in first.sigma_mm.items()},
        camera_t_mm=blank(first.camera_t_mm), camera_r_deg=blank(first.camera_r_deg),
        reproj_rms_px=blank(first.reproj_rms_px),
        corners_used={n: blank(v) for n, v in first.corners_used.items()},
        quality=blank(first.quality),
        level_displacement_mm=(None if level.level_displacement_mm is None else
                               {m: blank(v) for m, v in level.level_displacement_mm.items()}),
        level_sigma_mm=(None if level.level_sigma_mm is None else
                        {m: blank(v) for m, v in level.level_sigma_mm.items()}),
        extras={k: blank(v) for k, v in first.extras.items()},
    )
    taken = np.zeros(C, dtype=bool)
    for w, (rows, res) in enumerate(parts):
        rows = np.asarray(rows)
        for name in ("displacement_mm", "sigma_mm", "corners_used", "level_displacement_mm",
                     "level_sigma_mm", "extras"):
            mine, theirs = getattr(out, name), getattr(res, name)
            for k in (mine or {}):
                if theirs is not None and k in theirs:
                    fill(mine[k], theirs[k], rows, taken)
        for name in ("camera_t_mm", "camera_r_deg", "reproj_rms_px", "quality"):
            fill(getattr(out, name), getattr(res, name), rows, taken)
        own = rows[rows != reference] if len(rows) > 1 else rows
        out.notes.extend(f"window {w + 1}/{len(parts)} (captures {own.min()}-{own.max()}): {n}"
                         for n in res.notes)
        taken[rows] = True
    return out
