"""Error sources a site has, beyond the noise profile: names, default magnitudes, their draws.

Each source has a name (``ERROR_SOURCES``) and an on/off switch (``make_scenario(errors=...)``,
``hivbdm simulate --errors``). A campaign's realization is a frozen :class:`SiteErrors` drawn from
the seed; its fields are zero for the sources that are off, so the scenario code applies every
field unconditionally. Magnitudes and where their numbers come from: docs/simulation.md.
Everything here is pure (arrays in, arrays out).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.core import Board, rotation_matrix

ERROR_SOURCES: tuple[str, ...] = (
    "k3", "thin-prism", "decentering",                        # lens beyond the solver's model
    "board-scale", "board-flatness", "board-thermal",         # the printed boards
    "focal-thermal", "vibration", "refraction-drift",         # camera and atmosphere
    "tilt-scale", "tilt-cross-axis", "tilt-bias-walk",        # the CX-1
    "tilt-thermal-lag", "tilt-hysteresis", "clock-offset",
    "pier", "yaw-creep",                                      # the site's slow motions
)
REFERENCE_C = 20.0          # temperature of the boards' printing and of the calibration


@dataclass(frozen=True)
class ErrorMagnitudes:
    """Default magnitudes (one-sigma of a per-campaign draw unless said); docs/simulation.md."""

    k3: float = 2.0                         # extra 6th-order radial term (the solver fixes k3)
    prism: float = 2e-4                     # thin prism s1..s4 (normalized units)
    decentering: float = 2e-4               # p1, p2 beyond what the configured lens says
    board_scale: float = 5e-4               # relative printing scale error, per board and axis
    board_bow_mm: float = 0.5               # centre bow of a board sheet (non-flatness)
    board_alpha_per_c: float = 23e-6        # aluminium composite expansion (fixed, not drawn)
    focal_ppm_per_c: float = 8.0            # principal distance vs temperature (fixed)
    principal_point_px_per_c: float = 0.02  # principal point drift vs temperature, random direction
    vibration_rad: float = 3e-6             # camera rotation jitter per frame, per axis (RMS)
    refraction_rad: float = 3e-6            # slow refraction image shift per board (RMS, angle)
    refraction_scale: float = 1e-5          # slow board-scale (depth-like) refraction mode (RMS)
    refraction_tau_s: tuple[float, ...] = (1200.0, 10800.0)   # 20 min and 3 h components
    tilt_scale: float = 3e-3                # relative scale error per axis
    tilt_cross_axis: float = 5e-3           # cross-axis sensitivity per axis
    tilt_walk_deg_per_sqrt_h: float = 5e-4  # bias random walk density per axis
    tilt_lag_s: float = 1200.0              # sensing element lags its thermometer (fixed)
    tilt_hysteresis_deg: float = 1e-3       # full width of the hysteresis band (fixed)
    clock_offset_s: float = 0.2             # tilt stamps late against the camera (fixed)
    pier_rad_per_c: float = 1e-5            # pier rotation per °C about W x (W y: half)
    pier_step_rad: float = 1e-4             # one step of the pier, once, about W x
    pier_height_mm: float = 1500.0          # pivot below the moving board's centre
    yaw_creep_rad: float = 2e-5             # camera yaw creep: A ln(1 + t / tau)
    yaw_creep_tau_s: float = 3600.0


MAGNITUDES = ErrorMagnitudes()


@dataclass(frozen=True)
class SiteErrors:
    """One campaign's draw of every error source; zeros for the sources that are off."""

    enabled: frozenset[str] = frozenset()
    k3: float = 0.0
    prism: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    decentering: tuple[float, float] = (0.0, 0.0)
    board_scale: dict[str, tuple[float, float]] = field(default_factory=dict)
    board_bow_mm: dict[str, float] = field(default_factory=dict)
    board_alpha_per_c: float = 0.0
    focal_per_c: float = 0.0                # relative
    principal_point_px_per_c: tuple[float, float] = (0.0, 0.0)
    vibration_rad: float = 0.0
    refraction_rad: float = 0.0
    refraction_scale: float = 0.0
    refraction_tau_s: tuple[float, ...] = MAGNITUDES.refraction_tau_s
    tilt_gain: np.ndarray = field(default_factory=lambda: np.eye(2))  # reading = G @ truth
    tilt_walk_deg_per_sqrt_h: float = 0.0
    tilt_lag_s: float = 0.0
    tilt_hysteresis_deg: float = 0.0
    clock_offset_s: float = 0.0
    pier_rad_per_c: np.ndarray = field(default_factory=lambda: np.zeros(3))   # rotation vector, W
    pier_step_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    pier_step_fraction: float = 0.5         # the step happens after this fraction of the captures
    pier_height_mm: float = MAGNITUDES.pier_height_mm
    yaw_creep_rad: float = 0.0
    yaw_creep_tau_s: float = MAGNITUDES.yaw_creep_tau_s

    def on(self, name: str) -> bool:
        return name in self.enabled


def parse_errors(spec) -> frozenset[str]:
    """``"all"``, ``"none"``, ``"a,b,c"`` or an iterable of names -> the set; ValueError naming
    the unknown ones and listing the known."""
    if spec is None:
        return frozenset()
    if isinstance(spec, str):
        if spec.strip() in ("", "none"):
            return frozenset()
        if spec.strip() == "all":
            return frozenset(ERROR_SOURCES)
        spec = [s.strip() for s in spec.split(",") if s.strip()]
    names = frozenset(spec)
    unknown = sorted(names - set(ERROR_SOURCES))
    if unknown:
        raise ValueError(f"unknown error source(s) {', '.join(unknown)}; known: all, none, "
                         f"{', '.join(ERROR_SOURCES)}")
    return names


def draw_site_errors(names: frozenset[str], seed: int, boards: tuple[str, ...],
                     m: ErrorMagnitudes = MAGNITUDES) -> SiteErrors:
    """The campaign's realization of the sources in ``names`` (own random stream per source)."""
    def rng(k: int) -> np.random.Generator:
        return np.random.default_rng([seed, 9100 + k])

    kw: dict = {"enabled": frozenset(names)}
    if "k3" in names:
        kw["k3"] = float(m.k3 * rng(0).normal())
    if "thin-prism" in names:
        kw["prism"] = tuple(float(v) for v in m.prism * rng(1).normal(size=4))
    if "decentering" in names:
        kw["decentering"] = tuple(float(v) for v in m.decentering * rng(2).normal(size=2))
    if "board-scale" in names:
        r = rng(3)
        kw["board_scale"] = {b: tuple(float(v) for v in m.board_scale * r.normal(size=2))
                             for b in boards}
    if "board-flatness" in names:
        r = rng(4)
        kw["board_bow_mm"] = {b: float(m.board_bow_mm * r.normal()) for b in boards}
    if "board-thermal" in names:
        kw["board_alpha_per_c"] = m.board_alpha_per_c
    if "focal-thermal" in names:
        ang = rng(5).uniform(0, 2 * np.pi)
        kw["focal_per_c"] = m.focal_ppm_per_c * 1e-6
        kw["principal_point_px_per_c"] = (m.principal_point_px_per_c * float(np.cos(ang)),
                                          m.principal_point_px_per_c * float(np.sin(ang)))
    if "vibration" in names:
        kw["vibration_rad"] = m.vibration_rad
    if "refraction-drift" in names:
        kw["refraction_rad"], kw["refraction_scale"] = m.refraction_rad, m.refraction_scale
    gain = np.eye(2)
    if "tilt-scale" in names:
        gain = gain + np.diag(m.tilt_scale * rng(6).normal(size=2))
    if "tilt-cross-axis" in names:
        c = m.tilt_cross_axis * rng(7).normal(size=2)
        gain = gain + np.array([[0.0, c[0]], [c[1], 0.0]])
    kw["tilt_gain"] = gain
    if "tilt-bias-walk" in names:
        kw["tilt_walk_deg_per_sqrt_h"] = m.tilt_walk_deg_per_sqrt_h
    if "tilt-thermal-lag" in names:
        kw["tilt_lag_s"] = m.tilt_lag_s
    if "tilt-hysteresis" in names:
        kw["tilt_hysteresis_deg"] = m.tilt_hysteresis_deg
    if "clock-offset" in names:
        kw["clock_offset_s"] = m.clock_offset_s
    if "pier" in names:
        r = rng(8)
        kw["pier_rad_per_c"] = m.pier_rad_per_c * np.array([1.0, 0.5, 0.0]) * np.sign(r.normal())
        kw["pier_step_rad"] = m.pier_step_rad * np.array([np.sign(r.normal()), 0.0, 0.0])
        kw["pier_step_fraction"] = float(r.uniform(0.3, 0.7))
    if "yaw-creep" in names:
        kw["yaw_creep_rad"] = m.yaw_creep_rad * float(np.sign(rng(9).normal()))
    return SiteErrors(**kw)


# --- pure models -----------------------------------------------------------------------------

def prism_terms(xy: np.ndarray, prism) -> np.ndarray:
    """Thin-prism distortion (N,2) added to distorted normalized coordinates: s1 r² + s2 r⁴,
    s3 r² + s4 r⁴ (OpenCV's s1..s4)."""
    s1, s2, s3, s4 = prism
    r2 = xy[:, 0] ** 2 + xy[:, 1] ** 2
    return np.stack([s1 * r2 + s2 * r2 * r2, s3 * r2 + s4 * r2 * r2], axis=1)


def board_bow_mm(bx_mm, by_mm, centre_mm: tuple[float, float], radius_mm: float, bow_mm: float):
    """Height (mm, along the board's z) of a bowed sheet: ``bow_mm`` at the centre, 0 on the
    circle through the squares' outer corners, a paraboloid."""
    rho2 = ((bx_mm - centre_mm[0]) ** 2 + (by_mm - centre_mm[1]) ** 2) / radius_mm**2
    return bow_mm * (1.0 - rho2)


def random_walk(time_us: np.ndarray, density_per_sqrt_h: float, rng: np.random.Generator,
                dims: int = 2) -> np.ndarray:
    """A Wiener process (n, dims) at sorted ``time_us``, zero at the first sample; its variance
    grows as density² × hours."""
    t_h = (np.asarray(time_us, dtype=float) - float(time_us[0])) / 3.6e9
    steps = rng.normal(size=(len(t_h), dims)) * np.sqrt(np.diff(t_h, prepend=t_h[0]))[:, None]
    return density_per_sqrt_h * np.cumsum(steps, axis=0)


def first_order_lag(time_us: np.ndarray, x: np.ndarray, tau_s: float) -> np.ndarray:
    """Exact first-order lag of a piecewise-linear input, starting settled at ``x[0]``."""
    x = np.asarray(x, dtype=float)
    if tau_s <= 0 or len(x) < 2:
        return x.copy()
    dt = np.diff(np.asarray(time_us, dtype=float)) / 1e6
    a = np.exp(-dt / tau_s)
    b = 1.0 - tau_s / np.maximum(dt, 1e-9) * (1.0 - a)      # ramp term of the exact solution
    y = np.empty_like(x)
    y[0] = x[0]
    for i in range(1, len(x)):
        y[i] = a[i - 1] * y[i - 1] + (1 - a[i - 1]) * x[i - 1] + b[i - 1] * (x[i] - x[i - 1])
    return y


def hysteresis(x: np.ndarray, width: float) -> np.ndarray:
    """Play (backlash) operator along axis 0: the output follows the input only once it leaves
    a band of full ``width`` around it; starts at the first input."""
    x = np.asarray(x, dtype=float)
    if width <= 0:
        return x.copy()
    h = width / 2.0
    y = np.empty_like(x)
    y[0] = x[0]
    for i in range(1, len(x)):
        y[i] = np.clip(y[i - 1], x[i] - h, x[i] + h)
    return y


def ou_process(time_s: np.ndarray, rms: float, taus_s: tuple[float, ...], rng: np.random.Generator,
               dims: int) -> np.ndarray:
    """Sum of Gauss-Markov (Ornstein-Uhlenbeck) processes, one per time constant, of equal
    variance and total RMS ``rms``, at sorted ``time_s``: (n, dims), stationary from the start."""
    t = np.asarray(time_s, dtype=float)
    out = np.zeros((len(t), dims))
    if rms <= 0:
        return out
    s = rms / np.sqrt(len(taus_s))
    for tau in taus_s:
        x = rng.normal(size=dims) * s
        out[0] += x
        for i in range(1, len(t)):
            a = np.exp(-(t[i] - t[i - 1]) / tau)
            x = a * x + np.sqrt(1 - a * a) * s * rng.normal(size=dims)
            out[i] += x
    return out


def yaw_creep(time_us: np.ndarray, start_us: int, amplitude_rad: float, tau_s: float) -> np.ndarray:
    """Logarithmic creep of the camera mount about its yaw axis since ``start_us``."""
    t_s = np.maximum((np.asarray(time_us, dtype=float) - float(start_us)) / 1e6, 0.0)
    return amplitude_rad * np.log1p(t_s / tau_s)


def pier_motion(site: SiteErrors, R_wb: dict, t_wb: dict, board: Board, temp_c: np.ndarray,
                applied_mm: np.ndarray) -> tuple[dict, np.ndarray]:
    """The moving board's pier: a rotation about a pivot below the board, linear in the
    temperature since capture 0, plus one step. Returns the per-capture board orientation (empty
    without a pier) and the truth: the applied motion plus what the rotation does to the origin,
    in the board frame at capture 0 (the contract's displacement)."""
    if not site.pier_rad_per_c.any() and not site.pier_step_rad.any():
        return {}, applied_mm
    n = len(temp_c)
    step_at = max(1, round(site.pier_step_fraction * n))
    rv = (np.outer(temp_c - temp_c[0], site.pier_rad_per_c)
          + np.outer(np.arange(n) >= step_at, site.pier_step_rad))
    R_p = np.array([rotation_matrix(v) for v in rv])
    R0, t0 = R_wb["moving"], t_wb["moving"]
    centre_w = t0 + R0 @ (np.array([(board.cols - 1) / 2, (board.rows - 1) / 2, 0.0])
                          * board.square_mm)
    pivot_w = centre_w + np.array([0.0, site.pier_height_mm, 0.0])      # W: y is down
    origin_w = t0 + applied_mm @ R0.T
    moved_w = pivot_w + np.einsum("nij,nj->ni", R_p, origin_w - pivot_w)
    return {"moving": R_p @ R0}, (moved_w - t0) @ R0


def refraction_series(site: SiteErrors, capture_us: np.ndarray, focal_px: float,
                      seed: int) -> dict[str, np.ndarray]:
    """Slow refraction per board and capture: (du_px, dv_px, scale), a path-common and a
    per-board part of equal variance; mostly vertical (a vertical temperature gradient)."""
    if site.refraction_rad <= 0 and site.refraction_scale <= 0:
        return {}
    t_s = (capture_us - capture_us[0]) / 1e6
    rms = np.array([0.3 * site.refraction_rad * focal_px, site.refraction_rad * focal_px,
                    site.refraction_scale]) / np.sqrt(2.0)
    common = ou_process(t_s, 1.0, site.refraction_tau_s, np.random.default_rng([seed, 9200]), 3)
    return {name: (common + ou_process(t_s, 1.0, site.refraction_tau_s, np.random.default_rng([seed, 9201 + k]), 3))
            * rms for k, name in enumerate(("moving", "stationary"))}
