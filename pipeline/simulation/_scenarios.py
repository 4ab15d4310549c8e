"""Scenario presets of the simulator: the paper's lab geometry, camera motion, sensors and truth.

World frame W (simulator only): level, y down along gravity, z forward horizontal; the camera
centre at rest is its origin. Boards only translate (the paper's static target moves); the
camera sits on a cantilever of length L: a rotation theta about its own x axis comes with a
drop of 2/3 * theta * L (paper Eq. 24; theta < 0 pitches the camera down and drops it).

A :class:`Scenario` holds all truth and no I/O; ``pipeline/simulation/_archive_writer.py`` writes it as an archive.

Site error sources (``errors=``, pipeline/simulation/_site_errors.py, docs/simulation.md) act
here: the lens beyond the configured model, board sheets, intrinsics vs temperature, vibration,
slow refraction, the tilt sensor's own errors, the pier and the camera mount. The truth stays
the structure's motion: ``truth_displacement_mm`` is the moving board's origin as the structure
carries it (the pier's rotation included: that is structural motion), never the print, thermal
or atmospheric errors of how the board looks.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.core import (
    DEFAULT_MOUNTING,
    UP_WORLD,
    Board,
    Intrinsics,
    color_filter_of,
    rot_x,
    rot_y,
    rot_z,
    rotation_matrix,
    rotation_vector,
    tilt_from_R_wc,
)
from pipeline.simulation._cfa import mosaic
from pipeline.simulation._noise_profiles import NoiseProfile, get_profile
from pipeline.simulation._render import (
    BoardInView,
    background_texture,
    board_box_px,
    distort_px,
    expose,
    reflectance_frame,
    vignette_map,
)
from pipeline.simulation._site_errors import (
    MAGNITUDES,
    REFERENCE_C,
    ErrorMagnitudes,
    SiteErrors,
    draw_site_errors,
    first_order_lag,
    hysteresis,
    parse_errors,
    pier_motion,
    random_walk,
    refraction_series,
    yaw_creep,
)

CANTILEVER_MM = 203.2                       # paper: plate length to the hung weight
TABLE_DISPLACEMENTS_MM = (0.0, 1.588, 3.175, 6.35, 12.7, 25.4, 50.8)
TABLE4_THETA_RAD = -0.0037                  # Table 3: theta ~ -0.004, delta_C ~ -0.50 mm
TABLE4_THETA_VARIATION = 0.01               # relative spread between captures (Table 3)
WIDTH, HEIGHT = 2592, 2048
FOCAL_PX = 50.0 / 0.0048                    # 50 mm lens, 4.8 um pixels
SQUARE_MM = 31.75
MARGIN_MM = 25.0                            # white margin printed around the squares
ROI_MARGIN_PX = 60                          # --oracle: around every capture's true box
USER_ROI_MARGIN_PX = 150                    # blind: around the reference capture's board only
CALIBRATION_VIEWS = 12                      # calibration/ photographs a blind archive carries
START_US = 1780300800_000_000               # 2026-06-01T08:00:00Z
FPS = 10.0
TILT_BURST_HZ, TILT_SPARSE_S = 20.0, 60.0   # tilt: 20 Hz around bursts, sparse between
LVDT_BURST_HZ, LVDT_SPARSE_S = 10.0, 60.0
SENSOR_WINDOW_S = 1.0                       # dense sampling this long before/after a burst
TILT_REFERENCE_C = 20.0                     # temperature of zero tilt drift

SCENARIOS: tuple[str, ...] = (
    "table2-x", "table2-y", "table2-z", "table4-x", "table4-y", "table4-z", "longterm-6d",
)

# Boards in the camera frame at rest: centre (mm) and small yaw/pitch/roll (deg), so that
# no method is accidentally exact.
BOARD_LAYOUT = {
    "moving": {"centre_mm": (-420.0, 35.0, 9750.0), "ypr_deg": (3.0, -2.0, 0.8)},
    "stationary": {"centre_mm": (415.0, -25.0, 9850.0), "ypr_deg": (-4.0, 2.5, -1.2)},
}
CAMERA_REST_PITCH_DEG, CAMERA_REST_ROLL_DEG = -0.35, 0.25   # the rig is not exactly level


@dataclass
class CameraMotion:
    """Camera angles about its rest axes (pitch x, yaw y, roll z, rad) and temperature vs time.

    ``step``: the pose holds between knots (static captures); otherwise linear in time.
    """

    time_us: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    roll_rad: np.ndarray
    temperature_c: np.ndarray
    step: bool

    def at(self, time_us: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pitch, yaw, roll, temperature) at the given times."""
        t = np.asarray(time_us, dtype=np.int64)
        if self.step:
            mid = (self.time_us[1:] + self.time_us[:-1]) // 2
            i = np.searchsorted(mid, t, side="right")
            return self.pitch_rad[i], self.yaw_rad[i], self.roll_rad[i], self.temperature_c[i]
        tf, kt = t.astype(float), self.time_us.astype(float)
        return tuple(np.interp(tf, kt, v) for v in
                     (self.pitch_rad, self.yaw_rad, self.roll_rad, self.temperature_c))


def camera_pose(R_wc_rest: np.ndarray, pitch: float, yaw: float, roll: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Camera (R_wc, t_wc_mm) on the cantilever: turned about its rest axes, dropped 2/3 theta L."""
    R_wc = R_wc_rest @ rot_x(pitch) @ rot_y(yaw) @ rot_z(roll)
    return R_wc, np.array([0.0, -2.0 / 3.0 * pitch * CANTILEVER_MM, 0.0])


def _rotations(axis: int, angle_rad: np.ndarray) -> np.ndarray:
    """Stack (n, 3, 3) of rotations about one axis (0 x, 1 y, 2 z), as geometry.rot_x/y/z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.zeros((len(angle_rad), 3, 3))
    R[:, axis, axis] = 1.0
    R[:, i, i], R[:, j, j], R[:, i, j], R[:, j, i] = c, c, -s, s
    return R


def camera_poses(R_wc_rest: np.ndarray, pitch: np.ndarray, yaw: np.ndarray, roll: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Vectorized :func:`camera_pose`: (R_wc (n,3,3), t_wc_mm (n,3))."""
    pitch, yaw, roll = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (pitch, yaw, roll))
    R = np.einsum("ij,njk,nkl,nlm->nim", R_wc_rest, _rotations(0, pitch), _rotations(1, yaw),
                  _rotations(2, roll))
    t = np.zeros((len(pitch), 3))
    t[:, 1] = -2.0 / 3.0 * pitch * CANTILEVER_MM
    return R, t


def tilt_deg_many(R_wc: np.ndarray, R_cs: np.ndarray) -> np.ndarray:
    """Noise-free CX-1 readings (n, 2) for orientations R_wc (n, 3, 3); as tilt_from_R_wc."""
    up_cam = np.einsum("nji,j->ni", R_wc, UP_WORLD)
    up_s = up_cam @ np.asarray(R_cs)
    return np.degrees(np.arcsin(np.clip(up_s[:, :2], -1.0, 1.0)))


def cx1_reading(tilt_true_deg: np.ndarray, temperature_c: np.ndarray, profile: NoiseProfile,
                rng: np.random.Generator, sensor_temperature_c: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """CX-1 model: truth + offset + thermal drift + white noise, quantized; and its thermometer.

    The drift follows ``sensor_temperature_c`` (the sensing element's, default the thermometer's
    ``temperature_c``; the ``tilt-thermal-lag`` site error lags it)."""
    element_c = temperature_c if sensor_temperature_c is None else sensor_temperature_c
    drift = np.outer(element_c - TILT_REFERENCE_C, profile.tilt_drift_deg_per_c)
    tilt = tilt_true_deg + np.asarray(profile.tilt_offset_deg) + drift
    tilt = tilt + rng.normal(0.0, 1.0, tilt.shape) * profile.tilt_noise_deg
    if profile.tilt_resolution_deg > 0:
        tilt = np.round(tilt / profile.tilt_resolution_deg) * profile.tilt_resolution_deg
    temp = temperature_c + rng.normal(0.0, 1.0, temperature_c.shape) * profile.temperature_noise_c
    return tilt, np.round(temp, 3)


def lvdt_reading(drop_mm: np.ndarray, profile: NoiseProfile,
                 rng: np.random.Generator) -> np.ndarray:
    """String-pot model: the camera drop (mm, positive down) with scale error and white noise."""
    noise = rng.normal(0.0, 1.0, drop_mm.shape) * profile.lvdt_noise_mm
    return drop_mm * (1.0 + profile.lvdt_scale_error) + noise


@dataclass
class Scenario:
    """All truth of a simulated campaign; rendering is deterministic in (seed, capture, frame)."""

    name: str
    noise: NoiseProfile
    width: int
    height: int
    intrinsics_true: Intrinsics
    intrinsics_config: Intrinsics
    boards: dict[str, Board]
    roles: dict[str, str]
    rois: dict[str, tuple[int, int, int, int]]
    R_cs: np.ndarray                    # true mounting, sensor -> camera
    frame_time_us: np.ndarray           # (C, F) int64
    capture_time_us: np.ndarray         # (C,) int64
    truth_displacement_mm: np.ndarray   # (C, 3) in the moving board frame at capture 0
    R_wc: np.ndarray                    # (C, 3, 3)
    t_wc_mm: np.ndarray                 # (C, 3)
    temperature_c: np.ndarray           # (C,)
    seed: int = 0
    color: str = "mono"                 # camera.color: "mono" or a Bayer mosaic (COLOR_FILTERS)
    R_wb: dict[str, np.ndarray] = field(default_factory=dict)      # board orientation in W
    t_wb0_mm: dict[str, np.ndarray] = field(default_factory=dict)  # board origin in W, capture 0
    R_wc_rest: np.ndarray = field(default_factory=lambda: np.eye(3))
    motion: CameraMotion | None = None
    light: np.ndarray | None = None     # (C,) relative illumination per capture
    mounting_config: np.ndarray = field(default_factory=lambda: DEFAULT_MOUNTING.copy())
    schedule_every: str | None = None
    calibration_board: Board | None = None   # camera.calibration_board; None: the moving target's
    errors: SiteErrors = field(default_factory=SiteErrors)
    R_wb_capture: dict[str, np.ndarray] = field(default_factory=dict)  # (C,3,3) if it rotates
    refraction: dict[str, np.ndarray] = field(default_factory=dict)    # (C,3): du, dv px, scale
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_captures(self) -> int:
        return int(self.frame_time_us.shape[0])

    @property
    def frames_per_capture(self) -> int:
        return int(self.frame_time_us.shape[1])

    @property
    def color_filter(self) -> str | None:
        """The mosaic's 2×2 pattern ("RGGB", ...), None for a mono camera."""
        return color_filter_of(self.color)

    def board_pose(self, capture: int, name: str) -> tuple[np.ndarray, np.ndarray]:
        """True (R_cb, t_cb_mm) of board ``name`` at ``capture``."""
        R_wb0, t_wb = self.R_wb[name], self.t_wb0_mm[name]
        if self.roles[name] == "moving":
            t_wb = t_wb + R_wb0 @ self.truth_displacement_mm[capture]
        R_wb = self.R_wb_capture[name][capture] if name in self.R_wb_capture else R_wb0
        R_wc, t_wc = self.R_wc[capture], self.t_wc_mm[capture]
        return R_wc.T @ R_wb, R_wc.T @ (t_wb - t_wc)

    def intrinsics_at(self, capture: int) -> Intrinsics:
        """The camera's true intrinsics at ``capture``'s temperature (``focal-thermal``);
        ``intrinsics_true`` holds at the calibration's 20 °C."""
        e, intr = self.errors, self.intrinsics_true
        d_c = float(self.temperature_c[capture]) - REFERENCE_C
        if not e.focal_per_c and not any(e.principal_point_px_per_c):
            return intr
        k = 1.0 + e.focal_per_c * d_c
        return replace(intr, fx=intr.fx * k, fy=intr.fy * k,
                       cx=intr.cx + e.principal_point_px_per_c[0] * d_c,
                       cy=intr.cy + e.principal_point_px_per_c[1] * d_c)

    def sheet_errors(self, name: str, temperature_c: float) -> dict:
        """BoardInView keywords of board ``name``'s sheet: printing scale x expansion, bow."""
        e = self.errors
        thermal = 1.0 + e.board_alpha_per_c * (temperature_c - REFERENCE_C)
        sx, sy = e.board_scale.get(name, (0.0, 0.0))
        return {"scale_xy": ((1.0 + sx) * thermal, (1.0 + sy) * thermal),
                "bow_mm": e.board_bow_mm.get(name, 0.0)}

    def true_corners_px(self, capture: int, name: str) -> np.ndarray:
        """(K, 2) true corner pixels, canonical order, through the true lens at the capture's
        temperature, where the sheet's corners physically are; no shimmer, refraction or
        vibration (atmosphere and frame jitter are errors, not geometry)."""
        R_cb, t_cb = self.board_pose(capture, name)
        view = BoardInView(self.boards[name], R_cb, t_cb, MARGIN_MM,
                           **self.sheet_errors(name, float(self.temperature_c[capture])))
        return self._project(view, self.intrinsics_at(capture))

    def _project(self, view: BoardInView, intr: Intrinsics) -> np.ndarray:
        p_cam = view.physical_mm(view.board.points_mm) @ view.R_cb.T + view.t_cb_mm
        return distort_px(p_cam[:, :2] / p_cam[:, 2:3], intr, self.errors.prism)

    def views(self, capture: int, frame: int | None = None) -> list[BoardInView]:
        """The boards as the camera sees them at ``capture`` (what render() ray casts); with
        ``frame``, that frame's camera vibration."""
        e = self.errors
        R_vib = None
        if frame is not None and e.vibration_rad > 0:
            rv = np.random.default_rng([self.seed, capture, frame, 9]).normal(size=3)
            R_vib = rotation_matrix(rv * e.vibration_rad)
        intr, temp = self.intrinsics_at(capture), float(self.temperature_c[capture])
        out = []
        for n, b in self.boards.items():
            R_cb, t_cb = self.board_pose(capture, n)
            if R_vib is not None:                           # camera axes turned by R_vib
                R_cb, t_cb = R_vib.T @ R_cb, R_vib.T @ t_cb
            view = BoardInView(b, R_cb, t_cb, MARGIN_MM, **self.sheet_errors(n, temp))
            if n in self.refraction:
                du, dv, k = self.refraction[n][capture]
                centre = np.array([[*view.centre_mm, 0.0]]) @ R_cb.T + t_cb
                uv = distort_px(centre[:, :2] / centre[:, 2:3], intr, e.prism)[0]
                view = replace(view, image_shift_px=(float(du), float(dv)), image_scale=float(k),
                               image_centre_px=(float(uv[0]), float(uv[1])))
            out.append(view)
        return out

    @property
    def calibration_board_or_default(self) -> Board:
        """The board photographed in calibration/: camera.calibration_board, else the moving one."""
        return self.calibration_board or self.boards["moving"]

    def _calibration_sheet(self) -> dict:
        """BoardInView keywords of the calibration board's sheet at 20 °C: a target's printing
        errors when it is one of the campaign's boards (the moving one by default), else none."""
        board = self.calibration_board_or_default
        for name, b in self.boards.items():
            if b is board or b == board:
                return self.sheet_errors(name, REFERENCE_C)
        return {}

    def calibration_pose(self, view: int) -> tuple[np.ndarray, np.ndarray]:
        """True (R_cb, t_cb_mm) of the calibration board held close for calibration image ``view``."""
        return calibration_pose(self.calibration_board_or_default, self.intrinsics_true,
                                self.width, self.height, _rng(self.seed, 5000 + view), view)

    def calibration_corners_px(self, view: int) -> np.ndarray:
        """(K, 2) true corners of calibration image ``view``, canonical order."""
        R_cb, t_cb = self.calibration_pose(view)
        board_view = BoardInView(self.calibration_board_or_default, R_cb, t_cb, MARGIN_MM,
                                 **self._calibration_sheet())
        return self._project(board_view, self.intrinsics_true)

    def render_calibration(self, view: int, bit_depth: int = 8) -> np.ndarray:
        """Calibration image ``view``: the calibration board at 1-1.6 m in varied poses."""
        return self.render_board_at(*self.calibration_pose(view), seed_key=view, bit_depth=bit_depth)

    def render_board_at(self, R_cb: np.ndarray, t_cb_mm: np.ndarray, *, seed_key: int = 0,
                        bit_depth: int = 8) -> np.ndarray:
        """A photograph of the calibration board at pose (R_cb, t_cb_mm), same camera and noise.

        No shimmer (1-1.6 m of air) and one sample per pixel: the board's squares are 200-300 px
        wide there, and 2x2 supersampling moved fx by 0.2 px (sigma 4 px) for twice the time."""
        background, vignette = self._static_maps()
        rng = np.random.default_rng([self.seed, seed_key, 3])
        board_view = BoardInView(self.calibration_board_or_default, R_cb, t_cb_mm, MARGIN_MM,
                                 **self._calibration_sheet())
        profile = replace(self.noise, supersample=1, shimmer_px=0.0, shimmer_capture_px=0.0)
        return self._exposed([board_view], background, vignette, profile, rng, bit_depth)

    def _static_maps(self) -> tuple[np.ndarray, np.ndarray]:
        if "background" not in self._cache:
            rng = np.random.default_rng([self.seed, 4001])
            self._cache["background"] = background_texture(self.width, self.height, rng)
            self._cache["vignette"] = vignette_map(self.width, self.height, self.noise.vignetting)
        return self._cache["background"], self._cache["vignette"]

    def render(self, capture: int, frame: int, bit_depth: int = 8) -> np.ndarray:
        """Frame ``frame`` of ``capture``: uint8 (or uint16) (H, W), deterministic.

        A colour camera's frame is its raw Bayer mosaic (same shape and dtype)."""
        background, vignette = self._static_maps()
        rng = np.random.default_rng([self.seed, capture, frame, 1])
        flicker = 1.0 + self.noise.light_frame_flicker * rng.normal()
        light = vignette * np.float32(self.light[capture] * flicker)
        capture_rng = np.random.default_rng([self.seed, capture, 2])
        return self._exposed(self.views(capture, frame), background, light, self.noise, rng,
                             bit_depth, capture_rng, self.intrinsics_at(capture))

    def _exposed(self, views, background, light, profile, rng, bit_depth, capture_rng=None,
                 intr=None):
        """Ray cast, through the colour filter array if any, then the sensor."""
        intr = self.intrinsics_true if intr is None else intr
        reflectance = reflectance_frame(views, intr, background, profile, rng, capture_rng,
                                        self.errors.prism)
        if self.color_filter is not None:
            reflectance = mosaic(reflectance, self.color_filter)
        return expose(reflectance, light, profile, rng, bit_depth)

    def camera_motion_truth(self, reference: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """True camera motion as results report it: (camera_t_mm (C,3), camera_r_deg (C,3)).

        Centre displacement since ``reference`` in the reference camera frame, and the rotation
        vector (deg) of the capture's camera axes in the reference camera frame (R_c0_ci).
        """
        R0, t0 = self.R_wc[reference], self.t_wc_mm[reference]
        t_mm = (self.t_wc_mm - t0) @ R0
        r_deg = np.degrees([rotation_vector(R0.T @ R) for R in self.R_wc])
        return t_mm, r_deg

    def true_tilt_deg(self, capture: int) -> tuple[float, float]:
        """Noise-free CX-1 reading at ``capture`` (no noise, offset or drift)."""
        return tilt_from_R_wc(self.R_wc[capture], self.R_cs)

    def _sensor_times(self, burst_hz: float, sparse_s: float) -> np.ndarray:
        window_us = SENSOR_WINDOW_S * 1e6
        dense = [np.arange(t[0] - window_us, t[-1] + window_us, 1e6 / burst_hz)
                 for t in self.frame_time_us]
        start = self.frame_time_us[0, 0] - SENSOR_WINDOW_S * 1e6
        stop = self.frame_time_us[-1, -1] + SENSOR_WINDOW_S * 1e6
        sparse = np.arange(start, stop, sparse_s * 1e6)
        return np.unique(np.concatenate(dense + [sparse]).astype(np.int64))

    def poses_at(self, time_us: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera (R_wc (n,3,3), t_wc_mm (n,3), temperature_c (n,)) at arbitrary times."""
        pitch, yaw, roll, temp = self.motion.at(time_us)
        R_wc, t_wc = camera_poses(self.R_wc_rest, pitch, yaw, roll)
        return R_wc, t_wc, np.asarray(temp, dtype=float)

    def tilt_series(self) -> dict[str, np.ndarray]:
        """CX-1 stream: 20 Hz around each burst, every minute between; noise, offset and drift,
        and the sensor's site errors (clock offset, scale and cross-axis gain, bias random walk,
        hysteresis, thermal lag of the sensing element)."""
        e = self.errors
        time_us = self._sensor_times(TILT_BURST_HZ, TILT_SPARSE_S)
        sampled_us = time_us - round(e.clock_offset_s * 1e6)   # stamped late by the offset
        R_wc, _, temp = self.poses_at(sampled_us)
        tilt = tilt_deg_many(R_wc, self.R_cs) @ e.tilt_gain.T
        if e.tilt_walk_deg_per_sqrt_h > 0:
            tilt = tilt + random_walk(time_us, e.tilt_walk_deg_per_sqrt_h,
                                      np.random.default_rng([self.seed, 7003]))
        tilt = hysteresis(tilt, e.tilt_hysteresis_deg)
        element_c = first_order_lag(time_us, temp, e.tilt_lag_s)
        rng = np.random.default_rng([self.seed, 7001])
        tilt, temp_read = cx1_reading(tilt, temp, self.noise, rng, element_c)
        return {"time_us": time_us, "tilt_x_deg": tilt[:, 0], "tilt_y_deg": tilt[:, 1],
                "temperature_c": temp_read}

    def lvdt_series(self) -> dict[str, np.ndarray]:
        """LVDT on the camera: its drop since capture 0 (mm, positive down), 10 Hz around bursts."""
        time_us = self._sensor_times(LVDT_BURST_HZ, LVDT_SPARSE_S)
        _, t_wc, _ = self.poses_at(time_us)
        rng = np.random.default_rng([self.seed, 7002])
        drop = t_wc[:, 1] - self.t_wc_mm[0, 1]
        return {"time_us": time_us, "displacement_mm": lvdt_reading(drop, self.noise, rng)}

    def campaign_dict(self, oracle: bool = False) -> dict:
        """campaign.yaml content per the contract: what a user has (blind, the default) or, with
        ``oracle``, the simulator's truth as settings (for experiments, never a published figure).

        Blind: no camera.intrinsics (calibrate from calibration/), no intrinsics_sigma, no
        tilt.sigma_deg, no processing section; the nominal tilt mounting; ROIs drawn around the
        boards of the reference capture. Oracle adds the configured intrinsics with the
        profile's sigmas, the CX-1's burst sigma from its true noise, the profile's
        slow_shimmer_ratio, and ROIs covering every capture's true board box.
        """
        rois = oracle_rois(self) if oracle else self.rois
        targets = {}
        for name, board in self.boards.items():
            targets[name] = {"cols": board.cols, "rows": board.rows, "square_mm": board.square_mm,
                             "role": self.roles[name], "roi": [int(v) for v in rois[name]]}
        camera = {"plugin": "replay", "width": self.width, "height": self.height,
                  **({"color": self.color} if self.color != "mono" else {})}
        if self.calibration_board is not None:
            b = self.calibration_board
            camera["calibration_board"] = {"cols": b.cols, "rows": b.rows, "square_mm": b.square_mm}
        tilt = {"plugin": "cx1", "mounting": np.asarray(self.mounting_config).tolist()}
        if oracle:
            ic = self.intrinsics_config
            camera["intrinsics"] = {"fx": float(ic.fx), "fy": float(ic.fy), "cx": float(ic.cx),
                                    "cy": float(ic.cy), "dist": [float(d) for d in ic.dist]}
            camera["intrinsics_sigma"] = calibration_sigma(self.noise, ic)
            tilt["sigma_deg"] = burst_tilt_sigma_deg(
                self.noise, TILT_BURST_HZ * self.frames_per_capture / FPS)
        camera["burst"] = {"frames": self.frames_per_capture, "fps": FPS}
        campaign = {
            "name": self.name,
            "camera": camera,
            "tilt": tilt,
            "lvdt": {"plugin": "lvdt-modbus"},
            "targets": targets,
            "reference_capture": 0,
        }
        if oracle:
            campaign["processing"] = {"slow_shimmer_ratio": self.noise.slow_shimmer_ratio}
        if self.schedule_every:
            campaign["schedule"] = {"every": self.schedule_every}
        return campaign


# --- construction --------------------------------------------------------------------------

def _board_world_poses(R_wc_rest: np.ndarray, board: Board) -> tuple[dict, dict]:
    """Board orientations and origins in W from the rest-camera layout."""
    R_wb, t_wb = {}, {}
    centre_b = np.array([(board.cols - 1) / 2, (board.rows - 1) / 2, 0.0]) * board.square_mm
    for name, spec in BOARD_LAYOUT.items():
        yaw, pitch, roll = np.radians(spec["ypr_deg"])
        R_cb = rot_y(yaw) @ rot_x(pitch) @ rot_z(roll)
        t_cb = np.asarray(spec["centre_mm"]) - R_cb @ centre_b
        R_wb[name] = R_wc_rest @ R_cb
        t_wb[name] = R_wc_rest @ t_cb
    return R_wb, t_wb


def calibration_pose(board: Board, intr: Intrinsics, width: int, height: int,
                     rng: np.random.Generator, view: int) -> tuple[np.ndarray, np.ndarray]:
    """A close, tilted pose of ``board`` whose sheet lies inside the frame (a calibration view).

    Views sweep a 3 x 3 grid of image positions, tilted 15-35 degrees about an axis set by the cell
    (the centre view about a diagonal), the tilt sign alternating every nine views.
    """
    cells = [(-1, -1), (0, -1), (1, -1), (-1, 0), (0, 0), (1, 0), (-1, 1), (0, 1), (1, 1)]
    gx, gy = cells[view % len(cells)]
    sign = 1.0 if (view // len(cells)) % 2 == 0 else -1.0
    centre_b = np.array([(board.cols - 1) / 2, (board.rows - 1) / 2, 0.0]) * board.square_mm
    for attempt in range(60):
        shrink = 1.0 - attempt / 60.0
        tilt = np.radians(rng.uniform(15.0, 35.0)) * sign
        ax, ay = (-gy * 0.8, gx) if (gx, gy) != (0, 0) else (0.7, 0.7)   # centre: diagonal tilt
        R_cb = (rot_x(ax * tilt + np.radians(rng.normal(0, 5)))
                @ rot_y(ay * tilt + np.radians(rng.normal(0, 5)))
                @ rot_z(np.radians(rng.normal(0, 8))))
        z_mm = rng.uniform(1000.0, 1600.0)
        u = width / 2 + gx * shrink * width * 0.28
        v = height / 2 + gy * shrink * height * 0.28
        centre_cam = np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0]) * z_mm
        t_cb = centre_cam - R_cb @ centre_b
        unclipped = 10**6
        x0, y0, x1, y1 = board_box_px(BoardInView(board, R_cb, t_cb, MARGIN_MM), intr,
                                      unclipped, unclipped, 0)
        inside = (x0 > 10 and y0 > 10 and x1 < width - 10 and y1 < height - 10)
        if inside and R_cb[2, 2] > 0.5:
            return R_cb, t_cb
    raise RuntimeError(f"no calibration pose inside the frame for view {view}")


def calibration_sigma(profile: NoiseProfile, intr: Intrinsics) -> dict[str, float]:
    """One-sigma of the calibration written to campaign.yaml: the profile's intrinsics error
    (``_config_intrinsics`` draws exactly these; the terms it leaves exact get 0)."""
    return {"fx": float(profile.fx_error_rel * intr.fx), "fy": float(profile.fx_error_rel * intr.fy),
            "cx": float(profile.principal_point_error_px), "cy": float(profile.principal_point_error_px),
            "k1": float(profile.k1_error), "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0}


def burst_tilt_sigma_deg(profile: NoiseProfile, samples: float) -> float:
    """One-sigma of a burst-mean CX-1 reading against the true attitude change (what
    ``tilt.sigma_deg`` means): white noise over the burst's samples, the output quantum, and
    0.1 °C of unmodelled temperature drift; the constant offset is absorbed by the graph."""
    drift = 0.1 * max(abs(d) for d in profile.tilt_drift_deg_per_c)
    var = (profile.tilt_noise_deg**2 / max(samples, 1.0) + profile.tilt_resolution_deg**2 / 12
           + drift**2 + 1e-8)
    return float(round(np.sqrt(var), 6))


def _config_intrinsics(true: Intrinsics, profile: NoiseProfile,
                       rng: np.random.Generator) -> Intrinsics:
    """The calibrated intrinsics written to campaign.yaml: truth plus calibration error."""
    e = rng.normal(size=5)
    dist = list(true.dist)
    dist[0] += profile.k1_error * e[4]
    return Intrinsics(
        fx=true.fx * (1 + profile.fx_error_rel * e[0]),
        fy=true.fy * (1 + profile.fx_error_rel * e[1]),
        cx=true.cx + profile.principal_point_error_px * e[2],
        cy=true.cy + profile.principal_point_error_px * e[3], dist=tuple(dist),
    )


def _frame_times(capture_start_us: np.ndarray, frames: int, jitter_us: float,
                 rng: np.random.Generator) -> np.ndarray:
    offsets = np.arange(frames) * 1e6 / FPS
    jitter = rng.normal(0.0, 1.0, (len(capture_start_us), frames)) * jitter_us
    return (capture_start_us[:, None] + offsets[None, :] + jitter).round().astype(np.int64)


def _rng(seed: int, stream: int) -> np.random.Generator:
    """An independent random stream per quantity, so that --captures N keeps the rest equal."""
    return np.random.default_rng([seed, stream])


def _smooth_noise(n: int, rng: np.random.Generator, sigma: float, corr: int) -> np.ndarray:
    """A smooth random series of n samples, RMS ``sigma``, correlation length ~``corr`` samples."""
    white = rng.normal(size=n + 4 * corr)
    kernel = np.exp(-0.5 * (np.arange(-2 * corr, 2 * corr + 1) / corr) ** 2)
    smooth = np.convolve(white, kernel / np.sqrt(np.sum(kernel**2)), mode="valid")[:n]
    return sigma * smooth


def _table_motion(kind: str, capture_us: np.ndarray, rng: np.random.Generator) -> CameraMotion:
    """table2: fixed camera; table4: at rest for capture 0, then the hung weight's pitch."""
    n = len(capture_us)
    pitch = np.zeros(n)
    if kind == "table4":
        pitch[1:] = TABLE4_THETA_RAD * (1 + TABLE4_THETA_VARIATION * rng.normal(size=n - 1))
    hours = (capture_us - capture_us[0]) / 3.6e9
    temp = 21.0 + 0.2 * np.sin(2 * np.pi * hours / 3.0)
    return CameraMotion(capture_us.copy(), pitch, np.zeros(n), np.zeros(n), temp, step=True)


def _longterm_motion(start_us: int, stop_us: int, seed: int) -> CameraMotion:
    """Six days of a daily temperature cycle; the cantilever follows it with a lag (drift)."""
    knots = np.arange(start_us - 120_000_000, stop_us + 120_000_000, 60_000_000, dtype=np.int64)
    hours = (knots - START_US) / 3.6e9 + 8.0
    temp = (21.0 + 1.8 * np.sin(2 * np.pi * (hours - 9.0) / 24.0)
            + 0.6 * np.sin(2 * np.pi * hours / 72.0)
            + _smooth_noise(len(knots), _rng(seed, 21), 0.15, 30))
    lag = np.empty_like(temp)
    alpha = 1.0 - np.exp(-1.0 / 40.0)               # first-order lag, 40 min time constant
    lag[0] = temp[0]
    for i in range(1, len(temp)):
        lag[i] = lag[i - 1] + alpha * (temp[i] - lag[i - 1])
    d_temp = lag - lag[0]
    pitch = -3.0e-4 * d_temp + _smooth_noise(len(knots), _rng(seed, 22), 2e-5, 60)   # rad
    roll = 6.0e-5 * d_temp + _smooth_noise(len(knots), _rng(seed, 23), 1e-5, 60)
    yaw = 4.0e-5 * d_temp + _smooth_noise(len(knots), _rng(seed, 24), 1e-5, 60)  # unseen by tilt
    shift = np.interp(float(start_us), knots.astype(float), pitch)
    return CameraMotion(knots, pitch - shift, yaw, roll, temp, step=False)


def user_rois(scn: Scenario, reference: int = 0) -> dict[str, tuple[int, int, int, int]]:
    """What a user draws: a box around each board as the reference capture shows it, with a
    generous margin (USER_ROI_MARGIN_PX) for the camera's motion; no later capture is looked at."""
    return {name: board_box_px(BoardInView(board, *scn.board_pose(reference, name), MARGIN_MM),
                               scn.intrinsics_true, scn.width, scn.height, USER_ROI_MARGIN_PX)
            for name, board in scn.boards.items()}


def oracle_rois(scn: Scenario) -> dict[str, tuple[int, int, int, int]]:
    """Pixel boxes covering each board's true box over all captures, future ones included
    (``--oracle`` only: no user knows where the camera will move)."""
    rois = {}
    for name in scn.boards:
        boxes = np.array([
            board_box_px(BoardInView(scn.boards[name], *scn.board_pose(c, name), MARGIN_MM),
                         scn.intrinsics_true, scn.width, scn.height, ROI_MARGIN_PX)
            for c in range(scn.n_captures)
        ])
        rois[name] = (int(boxes[:, 0].min()), int(boxes[:, 1].min()),
                      int(boxes[:, 2].max()), int(boxes[:, 3].max()))
    return rois


def make_scenario(name: str, *, captures: int | None = None, frames_per_capture: int | None = None,
                  seed: int = 0, noise: str = "default", color: str = "mono",
                  errors="none", magnitudes: ErrorMagnitudes = MAGNITUDES) -> Scenario:
    """Build the preset ``name`` (see SCENARIOS) with its truth; nothing is rendered here.

    ``color`` is the camera's ``camera.color`` (a key of ``pipeline.core.COLOR_FILTERS``): a
    Bayer value renders raw mosaics (pipeline/simulation/_cfa.py), with the same truth.
    ``errors``: the site error sources on, "all", "none" (the default) or a set or comma list of
    names from ``ERROR_SOURCES`` (docs/simulation.md); ValueError naming an unknown one.
    ``magnitudes`` scales them (sensitivity studies, tests); the defaults are documented.
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}")
    color_filter_of(color)                                  # ValueError naming the known ones
    profile = get_profile(noise)
    site = draw_site_errors(parse_errors(errors), seed, ("moving", "stationary"), magnitudes)
    longterm = name == "longterm-6d"
    n = captures if captures is not None else (864 if longterm else 1 + len(TABLE_DISPLACEMENTS_MM))
    frames = frames_per_capture if frames_per_capture is not None else 10
    if n < 1 or frames < 1:
        raise ValueError("captures and frames_per_capture must be at least 1")

    interval_us = 600_000_000 if longterm else 120_000_000
    capture_start = START_US + np.arange(n, dtype=np.int64) * interval_us
    frame_time = _frame_times(capture_start, frames, profile.frame_time_jitter_us, _rng(seed, 11))
    capture_time = frame_time.mean(axis=1).round().astype(np.int64)

    if longterm:
        motion = _longterm_motion(int(frame_time[0, 0]), int(frame_time[-1, -1]), seed)
        displacement = np.zeros((n, 3))
    else:
        kind, axis = name.split("-")
        motion = _table_motion(kind, capture_time, _rng(seed, 12))
        steps = np.array([0.0] + [TABLE_DISPLACEMENTS_MM[(i - 1) % 7] for i in range(1, n)])
        displacement = np.zeros((n, 3))
        displacement[:, "xyz".index(axis)] = steps
    if site.yaw_creep_rad:
        motion.yaw_rad = motion.yaw_rad + yaw_creep(motion.time_us, int(frame_time[0, 0]),
                                                    site.yaw_creep_rad, site.yaw_creep_tau_s)

    R_wc_rest = rot_x(np.radians(CAMERA_REST_PITCH_DEG)) @ rot_z(np.radians(CAMERA_REST_ROLL_DEG))
    pitch, yaw, roll, temp = motion.at(capture_time)
    R_wc, t_wc = camera_poses(R_wc_rest, pitch, yaw, roll)
    board = Board(5, 4, SQUARE_MM)
    R_wb, t_wb = _board_world_poses(R_wc_rest, board)
    nominal = Intrinsics(fx=FOCAL_PX, fy=FOCAL_PX, cx=1299.4, cy=1021.7,
                         dist=(-0.05, 0.08, 2e-4, -1e-4, 0.0))
    k1, k2, p1, p2, k3 = nominal.dist                       # the lens beyond the nominal model
    true = replace(nominal, dist=(k1, k2, p1 + site.decentering[0], p2 + site.decentering[1],
                                  k3 + site.k3))
    temp = np.asarray(temp, dtype=float)
    R_wb_capture, displacement = pier_motion(site, R_wb, t_wb, board, temp, displacement)
    mount_err_rad = np.radians(profile.mounting_error_deg) * _rng(seed, 13).normal(size=3)
    misalign = rotation_matrix(mount_err_rad)
    hours = (capture_time - START_US) / 3.6e9 + 8.0
    light = (1 + profile.light_day_amplitude * np.cos(2 * np.pi * (hours - 13.0) / 24.0)) * (
        1 + profile.light_capture_jitter * _rng(seed, 14).normal(size=n))

    scn = Scenario(
        name=name, noise=profile, width=WIDTH, height=HEIGHT, intrinsics_true=true,
        intrinsics_config=_config_intrinsics(nominal, profile, _rng(seed, 15)),
        boards={"moving": board, "stationary": board},
        roles={"moving": "moving", "stationary": "stationary"}, rois={},
        R_cs=misalign @ DEFAULT_MOUNTING, frame_time_us=frame_time, capture_time_us=capture_time,
        truth_displacement_mm=displacement, R_wc=R_wc,
        t_wc_mm=t_wc, temperature_c=temp,
        seed=seed, color=color, R_wb=R_wb, t_wb0_mm=t_wb, R_wc_rest=R_wc_rest, motion=motion, light=light,
        schedule_every="10min" if longterm else None, errors=site, R_wb_capture=R_wb_capture,
        refraction=refraction_series(site, capture_time, true.fx, seed),
    )
    scn.rois = user_rois(scn)
    return scn
