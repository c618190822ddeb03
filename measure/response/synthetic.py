"""Small synthetic brackets with a known response, for tests and benchmarks.

A scene of smooth random radiances is exposed at true shutter times that are exact powers
of two (the nominal speeds printed on the dial are the rounded ones), through a linear sensor
with Poisson and read noise, a known smooth response, quantisation and (8-bit) a JPEG round
trip. The truth travels with the frames, so the error of a recovered curve is known.

This module is self-contained on purpose: ``measure.synth`` renders whole sessions; this one
only makes brackets quickly for the response stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "NOMINAL_SPEEDS_S",
    "TRUE_SPEEDS_S",
    "SyntheticBracket",
    "linearization_error",
    "make_bracket",
    "response_scurve",
    "response_srgb",
]

#: The paper's bracket, 1/2 s to 1/250 s, as the dial prints it ...
NOMINAL_SPEEDS_S = (1 / 2, 1 / 4, 1 / 8, 1 / 15, 1 / 30, 1 / 60, 1 / 125, 1 / 250)
#: ... and as the shutter really runs it (exact powers of two).
TRUE_SPEEDS_S = tuple(2.0 ** -k for k in range(1, 9))


def response_srgb(x: np.ndarray) -> np.ndarray:
    """A gamma-like camera response: the sRGB transfer curve with a soft shoulder.

    Parameters
    ----------
    x : ndarray
        Linear relative exposure, 1 at the sensor's clipping level.

    Returns
    -------
    ndarray
        Normalised code in [0, 1].
    """
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    lin = 12.92 * x
    gam = 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055
    y = np.where(x <= 0.0031308, lin, gam)
    # soft shoulder: a smooth roll-off of the top 15 % (monotone, y(1) = 1)
    return (1.0 - np.exp(-2.2 * y)) / (1.0 - np.exp(-2.2)) * 0.35 + 0.65 * y


def response_scurve(x: np.ndarray) -> np.ndarray:
    """A film-plus-scanner S-curve: a logistic in log exposure (toe and shoulder).

    Parameters
    ----------
    x : ndarray
        Linear relative exposure, 1 near the top of the shoulder.

    Returns
    -------
    ndarray
        Normalised code in [0, 1].
    """
    x = np.maximum(np.asarray(x, dtype=np.float64), 1e-12)
    s = 1.0 / (1.0 + np.exp(-1.15 * (np.log(x) + 3.2)))
    s0 = 1.0 / (1.0 + np.exp(-1.15 * (np.log(1e-12) + 3.2)))
    s1 = 1.0 / (1.0 + np.exp(-1.15 * (0.0 + 3.2)))
    return np.clip((s - s0) / (s1 - s0), 0.0, 1.0)


_RESPONSES = {"srgb": response_srgb, "scurve": response_scurve}


@dataclass(frozen=True)
class SyntheticBracket:
    """A bracket with its truth.

    Attributes
    ----------
    frames : dict[str, list[ndarray]]
        Channel → P code arrays, shape (H, W) each, uint8 or uint16.
    exposures_nominal_s, exposures_true_s : tuple[float, ...]
        The dial's speeds and the true ones, frame order.
    bits : int
        Code depth.
    response : str
        Name of the true response ("srgb" or "scurve").
    gains : dict[str, float]
        Channel → exposure gain of that channel relative to green.
    exposures_effective_s : tuple[float, ...]
        True times times the lamp's flicker factor of each frame, s.
    """

    frames: dict
    exposures_nominal_s: tuple
    exposures_true_s: tuple
    bits: int
    response: str
    gains: dict = field(default_factory=dict)
    exposures_effective_s: tuple = ()

    def true_exposure(self, codes: np.ndarray, channel: str = "green") -> np.ndarray:
        """The true relative linear exposure that gives each code (inverse response)."""
        zmax = 2 ** self.bits - 1
        f = _RESPONSES[self.response]
        grid = np.linspace(0.0, 1.0, 200001) ** 3  # dense in the shadows
        y = f(grid)
        y, idx = np.unique(y, return_index=True)
        return np.interp(np.asarray(codes, dtype=np.float64) / zmax, y, grid[idx])

    def bgr8(self) -> list[np.ndarray]:
        """The frames as OpenCV's BGR uint8 images (8-bit brackets only)."""
        return [np.dstack([b, g, r]) for b, g, r in zip(self.frames["blue"],
                                                         self.frames["green"],
                                                         self.frames["red"], strict=True)]


def _scene(rng: np.random.Generator, shape: tuple[int, int], stops: float,
           detail: float = 0.0) -> np.ndarray:
    """Smooth random log2 radiance field spanning about ``stops`` stops, shape (H, W),
    plus ``detail`` stops rms of fine texture (a few px across) when asked."""
    import cv2

    h, w = shape
    coarse = rng.standard_normal((max(3, h // 96), max(3, w // 96)))
    fine = rng.standard_normal((max(4, h // 24), max(4, w // 24)))
    field_ = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    field_ += 0.25 * cv2.resize(fine, (w, h), interpolation=cv2.INTER_CUBIC)
    field_ -= field_.min()
    field_ *= stops / max(field_.max(), 1e-9)
    if detail > 0:
        tex = cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 2.0)
        field_ += detail * tex / max(float(tex.std()), 1e-12)
    return field_


def make_bracket(*, shape: tuple[int, int] = (600, 900), bits: int = 8, seed: int = 0,
                 response: str | None = None, speeds_true_s=TRUE_SPEEDS_S,
                 speeds_nominal_s=NOMINAL_SPEEDS_S, stops: float = 9.0,
                 full_well_e: float = 20000.0, read_noise_e: float = 4.0,
                 jpeg_quality: int | None = 95, flicker: float = 0.0,
                 channels: tuple[str, ...] = ("green", "red", "blue"),
                 detail: float = 0.0) -> SyntheticBracket:
    """Render a bracket of a smooth random scene through a known response.

    Parameters
    ----------
    shape : (int, int)
        Frame size (H, W) in pixels.
    bits : int
        8 (a JPEG camera, sRGB-like response) or 16 (a film scan, S-curve).
    seed : int
        Seed of ``np.random.default_rng``.
    response : str, optional
        "srgb" or "scurve"; default by ``bits``.
    speeds_true_s, speeds_nominal_s : sequence of float
        True and nominal shutter times, s, frame order.
    stops : float
        Scene dynamic range, stops.
    full_well_e, read_noise_e : float
        Sensor clipping level and read noise, electrons.
    jpeg_quality : int or None
        JPEG round trip quality for 8-bit frames (None: none).
    flicker : float
        Relative rms of a random per-frame exposure error (lamp flicker).
    channels : tuple of str
        Channels to render; red and blue get other gains than green.
    detail : float
        Fine scene texture, stops rms (0: the smooth scene only; the default).

    Returns
    -------
    SyntheticBracket
    """
    import cv2

    rng = np.random.default_rng(seed)
    resp = response or ("srgb" if bits == 8 else "scurve")
    f = _RESPONSES[resp]
    zmax = 2 ** bits - 1
    log2_l = _scene(rng, shape, stops, detail)
    base = 2.0 ** (log2_l - stops + 1.5)  # brightest point ~ 2.8 at t = 1 s
    gains = {"green": 1.0, "red": 0.7, "blue": 0.55}
    k = np.exp(flicker * rng.standard_normal(len(speeds_true_s)))
    frames: dict[str, list[np.ndarray]] = {c: [] for c in channels}
    for t, kk in zip(speeds_true_s, k, strict=True):
        for c in channels:
            e = base * (gains[c] * t * kk * full_well_e)
            e = e + np.sqrt(e) * rng.standard_normal(e.shape) + read_noise_e * rng.standard_normal(
                e.shape)
            x = np.clip(e / full_well_e, 0.0, 1.0)
            frames[c].append(np.clip(np.round(f(x) * zmax), 0, zmax).astype(
                np.uint8 if bits == 8 else np.uint16))
    if bits == 8 and jpeg_quality is not None and {"green", "red", "blue"} <= set(channels):
        for i in range(len(speeds_true_s)):
            bgr = np.dstack([frames["blue"][i], frames["green"][i], frames["red"][i]])
            _, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            dec = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            frames["blue"][i], frames["green"][i], frames["red"][i] = (
                dec[..., 0].copy(), dec[..., 1].copy(), dec[..., 2].copy())
    return SyntheticBracket(frames=frames, exposures_nominal_s=tuple(speeds_nominal_s),
                            exposures_true_s=tuple(speeds_true_s), bits=bits, response=resp,
                            gains=gains, exposures_effective_s=tuple(
                                float(t * kk) for t, kk in zip(speeds_true_s, k, strict=True)))


def linearization_error(exposure: np.ndarray, truth: np.ndarray, codes: np.ndarray, *,
                        bits: int, lo_frac: float = 0.05, hi_frac: float = 0.95
                        ) -> tuple[float, float]:
    """Relative rms and worst error of a recovered exposure-per-code curve.

    The recovered curve has an arbitrary scale: the best scale (geometric mean of the ratio)
    is removed before comparing, over codes from ``lo_frac`` to ``hi_frac`` of the range.

    Parameters
    ----------
    exposure, truth : ndarray, shape (N,)
        Recovered and true relative exposure at ``codes``.
    codes : ndarray, shape (N,)
        The codes.
    bits : int
        Code depth.

    Returns
    -------
    (rms, worst) : (float, float)
        Relative errors (0.003 = 0.3 %); NaN codes inside the range count as infinite.
    """
    zmax = 2 ** bits - 1
    sel = (codes >= lo_frac * zmax) & (codes <= hi_frac * zmax)
    e, t = np.asarray(exposure, float)[sel], np.asarray(truth, float)[sel]
    if not np.all(np.isfinite(e)) or np.any(e <= 0):
        return float("inf"), float("inf")
    lr = np.log(e / t)
    rel = np.exp(lr - lr.mean()) - 1.0
    return float(np.sqrt(np.mean(rel ** 2))), float(np.max(np.abs(rel)))
