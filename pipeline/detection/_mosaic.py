"""The image the detector runs on for a colour camera's raw Bayer mosaic: one grey value per pixel.

Pure functions on arrays. Every method returns an image of the mosaic's shape and dtype, so
corners stay in the sensor's full-resolution pixel coordinates (pixel centres at integers);
a mono frame (``color_filter`` None) is returned as it is. Patterns are the 2×2 cell read row
by row from the top-left pixel (``pipeline.core.COLOR_FILTERS``: "RGGB" is R G / G B).
OpenCV names a mosaic by the second row's second and third pixels: its ``BayerBG`` is our
"RGGB" (tests/test_bayer.py checks the table). The methods are measured against each other
by benchmarks/bayer.py (docs/detection.md, "Colour cameras").
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

PATTERNS = ("RGGB", "GRBG", "GBRG", "BGGR")
CV_BAYER = {"RGGB": "BG", "GRBG": "GB", "GBRG": "GR", "BGGR": "RG"}   # ours -> OpenCV's name
LOWPASS_1D = np.array([0.25, 0.5, 0.25], np.float32)   # zero at Nyquist: removes the 2×2 cell
GAIN_BRIGHT_FRACTION = 0.02   # gains from the brightest 2 % of unsaturated 2×2 cells (white paper)
SATURATED_FRACTION = 0.98     # ... of the dtype's full scale or more: saturated, not used


def _check(pattern: str) -> str:
    if pattern not in PATTERNS:
        raise ValueError(f"unknown colour filter {pattern!r}; known: {', '.join(PATTERNS)}")
    return pattern


def _as_dtype(values: np.ndarray, like: np.ndarray) -> np.ndarray:
    """Float values rounded and saturated to the dtype of ``like`` (integers) or cast to it."""
    if np.issubdtype(like.dtype, np.integer):
        info = np.iinfo(like.dtype)
        return np.clip(np.rint(values), info.min, info.max).astype(like.dtype)
    return values.astype(like.dtype)


def _cv_code(pattern: str, target: str) -> int:
    return getattr(cv2, f"COLOR_Bayer{CV_BAYER[_check(pattern)]}2{target}")


def site_offsets(pattern: str, channel: str) -> list[tuple[int, int]]:
    """(row, col) offsets in the 2×2 cell of the sites of ``channel`` ("R", "G" or "B")."""
    return [(i // 2, i % 2) for i, c in enumerate(_check(pattern)) if c == channel]


def bilinear_gray(image: np.ndarray, pattern: str) -> np.ndarray:
    """OpenCV's bilinear demosaic to grey (0.299 R + 0.587 G + 0.114 B)."""
    return cv2.cvtColor(np.ascontiguousarray(image), _cv_code(pattern, "GRAY"))


def edge_aware_gray(image: np.ndarray, pattern: str) -> np.ndarray:
    """OpenCV's edge-aware demosaic (``Bayer..2BGR_EA``), then grey."""
    bgr = cv2.cvtColor(np.ascontiguousarray(image), _cv_code(pattern, "BGR_EA"))
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)


def vng_gray(image: np.ndarray, pattern: str) -> np.ndarray:
    """OpenCV's variable-number-of-gradients demosaic (``Bayer..2BGR_VNG``, 8 bits only), then grey."""
    src = np.ascontiguousarray(image)
    if src.dtype != np.uint8:
        shift = max(int(src.max()).bit_length() - 8, 0)
        bgr = cv2.cvtColor((src >> shift).astype(np.uint8), _cv_code(pattern, "BGR_VNG"))
        return _as_dtype(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) * (1 << shift), src)
    return cv2.cvtColor(cv2.cvtColor(src, _cv_code(pattern, "BGR_VNG")), cv2.COLOR_BGR2GRAY)


def green_only(image: np.ndarray, pattern: str) -> np.ndarray:
    """The green sites kept, the red and blue ones replaced by the mean of their four green neighbours."""
    f = image.astype(np.float32)
    cross = cv2.filter2D(f, -1, np.array([[0, 0.25, 0], [0.25, 0, 0.25], [0, 0.25, 0]], np.float32),
                         borderType=cv2.BORDER_REFLECT_101)
    out = f.copy()
    for dy, dx in site_offsets(pattern, "R") + site_offsets(pattern, "B"):
        out[dy::2, dx::2] = cross[dy::2, dx::2]
    return _as_dtype(out, image)


def lowpass(image: np.ndarray, pattern: str) -> np.ndarray:
    """The raw mosaic through a [1 2 1]/4 × [1 2 1]/4 filter: (R + 2G + B)/4 at every pixel.

    The filter is zero at the Nyquist frequency, so the 2×2 colour pattern vanishes whatever
    the channel gains; it is symmetric (no shift) and blurs like a 0.7 px Gaussian.
    """
    _check(pattern)
    f = cv2.sepFilter2D(image.astype(np.float32), -1, LOWPASS_1D, LOWPASS_1D,
                        borderType=cv2.BORDER_REFLECT_101)
    return _as_dtype(f, image)


def estimate_gains(image: np.ndarray, pattern: str) -> np.ndarray:
    """Relative gain (4,) of each site of the 2×2 cell (mean 1 over the green ones), from the image.

    The brightest unsaturated cells are the boards' white paper: there each site's mean over
    the cells' green mean is its channel's response to white.
    """
    h, w = (image.shape[0] // 2) * 2, (image.shape[1] // 2) * 2
    # sites in their own dtype (a float64 copy of a 5 MP frame is most of the cost): integer
    # frames compare and sum exactly, and twice the green level has the same order statistics
    sites = np.stack([image[dy:h:2, dx:w:2].ravel() for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1))])
    integer = np.issubdtype(image.dtype, np.integer)
    full = np.iinfo(image.dtype).max if integer else sites.max()
    green = [i for i, c in enumerate(_check(pattern)) if c == "G"]
    level2 = sites[green].astype(np.int64 if integer else np.float64).sum(0)   # 2 × green level
    ok = (sites < SATURATED_FRACTION * full).all(0)
    if ok.sum() < 16:
        return np.ones(4)
    bright = ok & (level2 >= np.quantile(level2[ok], 1.0 - GAIN_BRIGHT_FRACTION))
    gains = (sites[:, bright].astype(np.float64).mean(1)
             / max(level2[bright].astype(np.float64).mean() / 2, 1e-9))
    return np.where(gains > 0, gains, 1.0)


def balanced(image: np.ndarray, pattern: str, gains: np.ndarray | None = None) -> np.ndarray:
    """The raw mosaic with each site divided by its channel's gain: a neutral board is grey.

    No interpolation (no blur); ``gains`` (4,) per site of the 2×2 cell, row by row, default
    :func:`estimate_gains`.
    """
    g = estimate_gains(image, pattern) if gains is None else np.asarray(gains, dtype=np.float64)
    out = image.astype(np.float32)
    for i, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] *= np.float32(1.0 / g[i])
    return _as_dtype(out, image)


LUMINANCE_METHODS: dict[str, Callable[[np.ndarray, str], np.ndarray]] = {
    "balanced": balanced,
    "lowpass": lowpass,
    "green": green_only,
    "bilinear": bilinear_gray,
    "edge-aware": edge_aware_gray,
    "vng": vng_gray,
}
DEFAULT_LUMINANCE = "balanced"   # best of benchmarks/bayer.py (docs/detection.md)


def luminance(image: np.ndarray, color_filter: str | None, method: str = DEFAULT_LUMINANCE
              ) -> np.ndarray:
    """The image the detector runs on (same shape and dtype as ``image``).

    ``color_filter`` is the mosaic's 2×2 pattern ("RGGB", "GRBG", "GBRG", "BGGR") or None for a
    mono camera, whose frame is returned itself (no copy). ``method`` is a key of
    ``LUMINANCE_METHODS`` (the default is the one benchmarks/bayer.py measured best).
    """
    if color_filter is None:
        return image
    try:
        fn = LUMINANCE_METHODS[method]
    except KeyError:
        raise ValueError(f"unknown luminance method {method!r}; known: "
                         f"{', '.join(LUMINANCE_METHODS)}") from None
    return fn(image, _check(color_filter))
