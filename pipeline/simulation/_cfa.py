"""Colour filter array (Bayer mosaic) model of a colour camera: the raw mosaic of a grey render.

The boards are black ink on white paper, so a board pixel's grey reflectance r is
``INK + f (PAPER - INK)`` with f its white fraction, and in channel c it is
``INK_c + f (PAPER_c - INK_c)``: an affine map of r per channel, which commutes with the
renderer's box filter and blur. Each pixel keeps its own channel (the 2×2 pattern, read row
by row from the top-left pixel, ``pipeline.core.COLOR_FILTERS``) times the sensor's relative
response of that channel; exposure, photon and read noise then follow as for a mono camera
(photon noise per channel is right because the response scales the electrons). The wall
behind the boards goes through the same map (a slightly tinted wall).

All constants are assumptions, not measurements of the lab (docs/detection.md, "Colour
cameras"): green equals the mono camera, so a colour render's green sites see exactly the
mono render's reflectance.
"""

from __future__ import annotations

import numpy as np

from pipeline.simulation._render import BLACK, WHITE

CHANNELS = "RGB"
# Relative raw signal of a neutral white per channel (green = 1), no white balance: the
# colour sensor's QE × filter × the lab's white LED light. An assumption typical of raw
# industrial CMOS colour sensors under ~4000 K light (red and blue need white-balance gains of
# ~1.8 and ~1.3); not read from the Genie Nano C2590 datasheet. Measure it on a real frame as
# the ratio of the R (B) sites' mean to the G sites' mean over a white sheet.
RESPONSE_RGB = (0.55, 1.0, 0.75)
# Reflectance of the printed board per channel (R, G, B): matte laser paper reflects a little
# less in the blue (no optical brightener excited by LED light), carbon toner a little more in
# the red. Assumptions of a few percent; green equals the mono renderer's WHITE and BLACK.
PAPER_RGB = (0.89, WHITE, 0.86)
INK_RGB = (0.06, BLACK, 0.05)


def check_pattern(pattern: str) -> str:
    """``pattern`` if it is a 2×2 Bayer pattern ("RGGB", "GRBG", "GBRG", "BGGR"); else ValueError."""
    if pattern not in ("RGGB", "GRBG", "GBRG", "BGGR"):
        raise ValueError(f"unknown colour filter pattern {pattern!r}; known: RGGB, GRBG, GBRG, BGGR")
    return pattern


def site_channels(shape: tuple[int, int], pattern: str) -> np.ndarray:
    """Channel index (H, W) int8 of every pixel (0 R, 1 G, 2 B) for the 2×2 ``pattern``."""
    cell = np.array([CHANNELS.index(c) for c in check_pattern(pattern)], np.int8).reshape(2, 2)
    h, w = shape
    return np.tile(cell, ((h + 1) // 2, (w + 1) // 2))[:h, :w]


def channel_maps(grey_black: float = BLACK, grey_white: float = WHITE, *,
                 paper=PAPER_RGB, ink=INK_RGB, response=RESPONSE_RGB) -> tuple[np.ndarray, np.ndarray]:
    """Per channel (3,) gain and offset so that the raw channel signal is ``gain r + offset``.

    ``r`` is the grey reflectance the renderer computes (``grey_black`` on ink,
    ``grey_white`` on paper); the result is in the units of ``r``, scaled by the response.
    """
    paper, ink, response = (np.asarray(v, dtype=np.float64) for v in (paper, ink, response))
    slope = (paper - ink) / (grey_white - grey_black)
    return response * slope, response * (ink - slope * grey_black)


def mosaic(grey: np.ndarray, pattern: str, grey_black: float = BLACK, grey_white: float = WHITE,
           **colours) -> np.ndarray:
    """The raw mosaic (H, W) float32 of a grey reflectance (H, W): each pixel's own channel.

    ``colours`` override ``paper``, ``ink`` and ``response`` of :func:`channel_maps`.
    """
    gain, offset = channel_maps(grey_black, grey_white, **colours)
    sites = site_channels(grey.shape, pattern)
    out = np.asarray(grey, dtype=np.float32) * gain.astype(np.float32)[sites]
    out += offset.astype(np.float32)[sites]
    return np.maximum(out, 0.0, out=out)
