"""The capture: irradiance × true exposure → electrons (shot and read noise, flicker) → the
codes a file holds (DNG black/white level and Bayer mosaic, or the JPEG, linear TIFF or
film-scan response curve); and the true response and shutter times (the truth).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from measure.synth.camera import Camera
from measure.synth.common import SynthError

__all__ = ["NOMINAL_SHUTTER_S", "capture", "response_curve_truth", "true_exposure_s"]

NOMINAL_SHUTTER_S = (0.5, 0.25, 1 / 8, 1 / 15, 1 / 30, 1 / 60, 1 / 125, 1 / 250)
_RAW_SENSITIVITY = {"red": 0.62, "green": 1.0, "blue": 0.78}  # raw channel sensitivities


def true_exposure_s(nominal_s: float) -> float:
    """The true shutter time of a nominal speed: the nearest power of two (1/15 → 1/16).

    >>> [true_exposure_s(t) for t in (1 / 15, 1 / 125, 0.5)]
    [0.0625, 0.0078125, 0.5]
    """
    if not nominal_s > 0:
        raise SynthError(f"exposure_s must be > 0 (got {nominal_s})")
    return float(2.0 ** round(math.log2(nominal_s)))


def _jpeg_forward(v):
    """Gamma-like response with a soft shoulder: relative exposure v ≥ 0 → y in [0, 1]."""
    b = _JPEG_SHOULDER
    return np.tanh(b * np.power(np.clip(v, 0, 1), 1 / 2.2)) / math.tanh(b)


def _jpeg_inverse(y):
    b = _JPEG_SHOULDER
    return np.power(np.arctanh(np.clip(y, 0, 1) * math.tanh(b)) / b, 2.2)


_JPEG_SHOULDER = 1.3
_SCAN_A, _SCAN_V0, _SCAN_LO, _SCAN_HI = 0.9, 0.25, 2.0 ** -9, 8.0


def _scan_forward(v):
    """Film + scanner: an S-shaped characteristic in log exposure, y in [0, 1]."""
    def y(x):
        xa = np.power(np.maximum(x, 0), _SCAN_A)
        return xa / (xa + _SCAN_V0 ** _SCAN_A)
    ylo, yhi = y(_SCAN_LO), y(_SCAN_HI)
    return np.clip((y(v) - ylo) / (yhi - ylo), 0, 1)


def _scan_inverse(yn):
    def y(x):
        xa = x ** _SCAN_A
        return xa / (xa + _SCAN_V0 ** _SCAN_A)
    ylo, yhi = y(_SCAN_LO), y(_SCAN_HI)
    yy = np.clip(ylo + np.asarray(yn, dtype=np.float64) * (yhi - ylo), 1e-12, 1 - 1e-12)
    return _SCAN_V0 * np.power(yy / (1 - yy), 1 / _SCAN_A)


def response_curve_truth(camera: Camera) -> dict[str, Any] | None:
    """The true response: codes → relative exposure (electrons / full well), or None for DNG."""
    if camera.capture == "dng":
        return None
    if camera.capture == "jpeg":
        codes = np.arange(256)
        exp = _jpeg_inverse(codes / 255.0)
        bits = 8
    elif camera.capture == "tiff16":
        codes = np.arange(0, 65536, 257)
        exp = codes / 65535.0
        bits = 16
    else:     # the 4096 levels of the scanner's 12-bit A/D as stored in 16 bits
        c12 = np.arange(4096)
        codes = np.rint(c12 * (65535 / 4095)).astype(int)
        exp = _scan_inverse(c12 / 4095.0)
        bits = 16
    return {"bits": bits, "codes": codes.tolist(), "relative_exposure": exp.tolist(),
            "note": "relative exposure = electrons / full well at the code's centre; "
                    "the same for red, green and blue"}


def capture(linear: dict[str, np.ndarray], camera: Camera, *, exposure_s: float,
            rng: np.random.Generator, gain: float = 1.0) -> np.ndarray:
    """Codes as the file will hold them.

    Parameters
    ----------
    linear : dict of channel → ndarray (H, W)
        Irradiance from :func:`measure.synth.render.render_linear` (red, green, blue; green
        alone gives gray).
    camera : Camera
    exposure_s : float
        The TRUE exposure time, s.
    rng : numpy.random.Generator
        Noise source.
    gain : float
        Flicker gain of this shot.

    Returns
    -------
    ndarray
        "dng": uint16 RGGB mosaic (H, W) with black level; "jpeg": uint8 (H, W, 3);
        "tiff16"/"scan16": uint16 (H, W, 3) (or (H, W) when only green was rendered).
    """
    if not exposure_s > 0:
        raise SynthError(f"exposure_s must be > 0 (got {exposure_s})")

    def electrons(E, sens=1.0):
        return _electrons(E, camera, exposure_s=exposure_s, gain=gain, rng=rng, sens=sens)

    if camera.capture == "dng":
        return _bayer_codes(linear, camera, electrons)
    chans = [c for c in ("red", "green", "blue") if c in linear]
    planes = [_plane_codes(electrons(linear[ch]) / camera.full_well_e, camera) for ch in chans]
    return planes[0] if len(planes) == 1 else np.stack(planes, axis=-1)


def _electrons(E, camera: Camera, *, exposure_s: float, gain: float,
               rng: np.random.Generator, sens: float = 1.0) -> np.ndarray:
    """Electrons collected from irradiance ``E`` (any shape): the mean, then shot (Poisson)
    and read (Gaussian) noise when the camera has noise."""
    e = E * exposure_s * gain * camera.sensitivity_e * sens
    if camera.noise:
        e = rng.poisson(np.maximum(e, 0)).astype(np.float64)
        e += rng.normal(0.0, camera.read_noise_e, size=e.shape)
    return e


def _bayer_codes(linear: dict[str, np.ndarray], camera: Camera,
                 electrons: Callable[..., np.ndarray]) -> np.ndarray:
    """The RGGB raw mosaic (H, W) uint16: each site's electrons (its channel's raw
    sensitivity; green stands in for a channel not rendered), clipped just above full well,
    scaled between black and white level."""
    fw = camera.full_well_e
    H, W = camera.height_px, camera.width_px
    mosaic = np.empty((H, W))
    sites = {"red": [(0, 0)], "green": [(0, 1), (1, 0)], "blue": [(1, 1)]}
    for ch, where in sites.items():
        src = linear.get(ch, linear.get("green"))
        for (i, j) in where:
            mosaic[i::2, j::2] = electrons(src[i::2, j::2], _RAW_SENSITIVITY[ch])
    scale = (camera.white_level - camera.black_level) / fw
    codes = camera.black_level + np.minimum(mosaic, fw * 1.02) * scale
    return np.clip(np.rint(codes), 0, camera.white_level).astype(np.uint16)


def _plane_codes(v: np.ndarray, camera: Camera) -> np.ndarray:
    """One channel's codes from relative exposure ``v`` (electrons / full well): the JPEG
    curve to 8 bits, linear 16 bits, or the film scan's curve through a 12-bit A/D."""
    if camera.capture == "jpeg":
        return np.clip(np.rint(255 * _jpeg_forward(v)), 0, 255).astype(np.uint8)
    if camera.capture == "tiff16":
        return np.clip(np.rint(65535 * v), 0, 65535).astype(np.uint16)
    # the scanner's 12-bit A/D, stored in 16 bits (code12 · 65535/4095)
    c12 = np.clip(np.rint(4095 * _scan_forward(v)), 0, 4095)
    return np.rint(c12 * (65535 / 4095)).astype(np.uint16)
