"""Named noise profiles of the simulator: sensor, optics, atmosphere and auxiliary sensors.

A profile is data only; ``pipeline/simulation/_render.py`` and ``pipeline/simulation/_scenarios.py`` apply it.
``clean`` has no randomness at all (exactness tests), ``default`` is a good lab day and
``paper`` is tuned so that the paper's own methods land near its Table 4 (only the numbers of
the ``paper`` entry should change). Its shimmer is short (100 px, about a board's size): that
split of the error between a board's scale (depth, 150 ppm) and its perspective (out-of-plane
rotation, 47 mrad) reproduces the paper's tilt-method depth error (2.7-2.8 mm on the x/y-move
presets); the earlier 300 px waves gave 320 ppm and twice the paper's depth error
(docs/estimation.md, "The paper profile").
"""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class NoiseProfile:
    """Every knob of the simulated measurement chain; units in the names."""

    name: str
    # optics and sensor
    blur_sigma_px: float = 0.7            # Gaussian PSF (lens + defocus)
    supersample: int = 4                  # S x S samples per pixel in the boards' boxes
    signal_e: float = 6000.0              # electrons for a white square at nominal light
    white_dn: float = 200.0               # DN of a white square at nominal light (8 bits)
    black_dn: float = 6.0                 # dark offset, DN
    read_noise_e: float = 15.0            # read noise, electrons RMS (0: none)
    shot_noise: bool = True               # photon (Poisson, Gaussian approximated) noise
    vignetting: float = 0.15              # relative fall-off of light at the frame corners
    # illumination over time
    light_day_amplitude: float = 0.0      # relative daily cycle of the light (long runs)
    light_capture_jitter: float = 0.02    # relative light change between captures (RMS)
    light_frame_flicker: float = 0.003    # relative light change between frames (RMS)
    # atmosphere
    shimmer_px: float = 0.02              # RMS of the per-frame image warp, per axis
    shimmer_capture_px: float = 0.01      # RMS of the slow warp common to a burst's frames
    shimmer_wavelength_px: float = 400.0  # typical wavelength of the warp
    # what this atmosphere's burst-mean board error is, per frame scatter: the campaign's
    # processing.slow_shimmer_ratio (measured on renders by benchmarks/burst_sigma.py)
    slow_shimmer_ratio: float = 0.5
    # calibration written to campaign.yaml vs the true camera
    fx_error_rel: float = 0.0005          # one-sigma relative error of fx (fy follows)
    principal_point_error_px: float = 2.0  # one-sigma error of cx, cy
    k1_error: float = 0.003               # one-sigma error of k1
    # CX-1 inclinometer
    tilt_noise_deg: float = 0.002         # white noise per sample, per axis
    tilt_offset_deg: tuple[float, float] = (0.02, -0.015)    # constant zero offset (x, y)
    tilt_drift_deg_per_c: tuple[float, float] = (0.0005, 0.0008)  # zero drift with temperature
    tilt_resolution_deg: float = 0.0001   # output quantum (0: none)
    mounting_error_deg: float = 0.0       # one-sigma misalignment of sensor vs camera axes
    temperature_noise_c: float = 0.05     # CX-1 thermometer noise
    # LVDT (string potentiometer) on the camera
    lvdt_noise_mm: float = 0.005
    lvdt_scale_error: float = 0.0         # relative scale error of the reading
    # clocks
    frame_time_jitter_us: float = 300.0   # RMS jitter of frame times around 1/fps


PROFILES: dict[str, NoiseProfile] = {
    "clean": NoiseProfile(
        name="clean", blur_sigma_px=0.6, read_noise_e=0.0, shot_noise=False, vignetting=0.0,
        light_capture_jitter=0.0, light_frame_flicker=0.0, shimmer_px=0.0, shimmer_capture_px=0.0,
        fx_error_rel=0.0, principal_point_error_px=0.0, k1_error=0.0,
        tilt_noise_deg=0.0, tilt_offset_deg=(0.0, 0.0), tilt_drift_deg_per_c=(0.0, 0.0),
        tilt_resolution_deg=0.0, temperature_noise_c=0.0, lvdt_noise_mm=0.0,
        frame_time_jitter_us=0.0,
    ),
    "default": NoiseProfile(name="default", light_day_amplitude=0.1),
    "paper": NoiseProfile(
        name="paper", blur_sigma_px=1.0, signal_e=4000.0, white_dn=170.0, read_noise_e=25.0,
        vignetting=0.25, light_day_amplitude=0.2, light_capture_jitter=0.05,
        light_frame_flicker=0.01, shimmer_px=0.11, shimmer_capture_px=0.03,
        shimmer_wavelength_px=100.0, slow_shimmer_ratio=0.3,
        fx_error_rel=0.002, principal_point_error_px=8.0, k1_error=0.02,
        tilt_noise_deg=0.003, tilt_offset_deg=(0.05, -0.04), tilt_drift_deg_per_c=(0.002, 0.003),
        tilt_resolution_deg=0.001, mounting_error_deg=0.05, temperature_noise_c=0.1,
        lvdt_noise_mm=0.02, lvdt_scale_error=0.02, frame_time_jitter_us=1000.0,
    ),
}

# The paper's still camera (its Table 2) saw less per-board depth noise than the `paper` profile
# implies: the same lab with a third of the shimmer brings our `stationary` method's depth error
# on the table2 presets near the paper's. A sensitivity case for the accuracy benchmark, not a
# calibration (docs/estimation.md, "The paper profile").
PROFILES["paper-still"] = replace(PROFILES["paper"], name="paper-still", shimmer_px=0.037,
                                  shimmer_capture_px=0.01)


def get_profile(name: str) -> NoiseProfile:
    """The profile called ``name``; ValueError listing the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown noise profile {name!r}; known: {', '.join(PROFILES)}") from None
