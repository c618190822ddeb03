"""The lens: mapping r = f·sin(αθ)/α, field stop, aperture, relative illumination, lateral
colour; and the lenses of Kumler & Bauer (2000) tables 4.1/4.2 (:data:`PAPER_LENSES`).

>>> lens = paper_lens("coastal-7.45mm", 5.6)
>>> round(compression_square(lens), 6), lens.field_stop_deg      # table 4.2: 108 %
(1.08, 92.5)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from measure.model import max_theta, radius
from measure.synth.common import DEG, SynthError

__all__ = ["PAPER_LENSES", "Lens", "compression_square", "paper_lens"]


def _mirror_knots(knots: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
    k = sorted((float(a), float(v)) for a, v in knots)
    th = np.array([a for a, _ in k])
    va = np.array([v for _, v in k])
    if th[0] != 0.0 or abs(va[0] - 1.0) > 1e-12:
        raise SynthError(f"illumination_knots must start with (0, 1); got {k[0]}")
    if np.any(np.diff(th) <= 0):
        raise SynthError("illumination_knots angles must be distinct")
    # mirror about θ = 0 so that PCHIP has F'(0) = 0 (a smooth maximum on the axis)
    return np.concatenate([-th[:0:-1], th]) * DEG, np.concatenate([va[:0:-1], va])


@dataclass(frozen=True)
class Lens:
    """A fisheye lens: mapping, field stop, aperture, relative illumination, lateral colour.

    Attributes
    ----------
    name : str
        Lens model name (goes into ``session.toml`` [lens] model).
    f_mm : float
        Paraxial focal length, mm.
    alpha : float
        Signed mapping parameter of r = f·sin(αθ)/α (α < 0: the sinh branch).
    field_stop_deg : float
        Half-angle of the field stop, degrees; directions beyond it are dark.
    f_number : float
        Aperture; image irradiance scales as (5.6/N)².
    illumination_knots : tuple of (deg, value)
        Relative illumination F(θ) with F(0) = 1, interpolated by PCHIP (mirrored about 0
        so F'(0) = 0; monotone between monotone knots); held constant beyond the last knot.
    falloff_decentre_px : (float, float)
        The falloff is centred this many sensor px (x, y) away from the mapping centre.
    lateral_color_eps : float or None
        Red is mapped with f·(1 + ε), blue with f·(1 − ε). None: ε such that
        r_red − r_blue = 0.02 mm at 90° (at the field stop when it is below 90°).
    """

    name: str = "synthetic fisheye"
    f_mm: float = 7.958
    alpha: float = 0.46
    field_stop_deg: float = 91.0
    f_number: float = 5.6
    illumination_knots: tuple = ((0.0, 1.0), (40.0, 0.99), (60.0, 0.985), (80.0, 0.97),
                                 (88.0, 0.95), (90.0, 0.74), (95.0, 0.6))
    falloff_decentre_px: tuple = (0.0, 0.0)
    lateral_color_eps: float | None = None

    def __post_init__(self):
        if not (self.f_mm > 0 and math.isfinite(self.f_mm)):
            raise SynthError(f"lens {self.name!r}: f_mm must be > 0 (got {self.f_mm})")
        if not (0 < self.field_stop_deg < 180):
            raise SynthError(f"lens {self.name!r}: field_stop_deg must be in (0, 180)")
        if not self.f_number > 0:
            raise SynthError(f"lens {self.name!r}: f_number must be > 0")
        if self.alpha > 0 and self.field_stop_deg * DEG > max_theta(self.alpha) + 1e-9:
            raise SynthError(f"lens {self.name!r}: field_stop_deg {self.field_stop_deg} beyond "
                             f"the monotonic branch of alpha {self.alpha}")
        _mirror_knots(self.illumination_knots)

    @property
    def c_mm(self) -> float | None:
        """The paper's c = f/α (None for α ≤ 0)."""
        return self.f_mm / self.alpha if self.alpha > 0 else None

    def eps(self) -> float:
        """The lateral-colour ε actually used."""
        if self.lateral_color_eps is not None:
            return float(self.lateral_color_eps)
        th = min(90.0, self.field_stop_deg) * DEG
        return 0.01 / float(radius(th, self.f_mm, self.alpha))

    def relative_illumination(self, theta_rad) -> np.ndarray:
        """F(θ): relative illumination (1 on the axis) at field angles ``theta_rad`` (any shape).

        >>> lens = PAPER_LENSES["nikon-8mm"][0]                      # f/2.8: 80, 73, 64 %
        >>> np.round(lens.relative_illumination(np.radians([0, 80, 88, 90])), 3).tolist()
        [1.0, 0.8, 0.73, 0.64]
        """
        from scipy.interpolate import PchipInterpolator

        th, va = _mirror_knots(self.illumination_knots)
        t = np.abs(np.asarray(theta_rad, dtype=np.float64))
        out = PchipInterpolator(th, va, extrapolate=False)(np.minimum(t, th[-1]))
        return np.where(np.isfinite(t), out, np.nan)


def compression_square(lens: Lens) -> float:
    """(r(90°) − r(88°)) / (r(1°) − r(−1°)) of the lens's mapping.

    >>> round(compression_square(PAPER_LENSES["coastal-7.45mm"][1]), 6)   # table 4.2: 108 %
    1.08
    """
    r = lambda d: float(radius(d * DEG, lens.f_mm, lens.alpha))  # noqa: E731
    return (r(90) - r(88)) / (r(1) - r(-1))


def _knots(v80, v88, v90, v100=None, *, at90=90.0, stop=None):
    """Smooth monotone knots through the published values (0 → 1, 40°, 60° shaped like a
    gentle cos-power falloff to the 80° value, then the table's columns)."""
    d = 1.0 - v80
    k = [(0.0, 1.0), (40.0, 1 - 0.12 * d), (60.0, 1 - 0.4 * d), (80.0, v80), (88.0, v88),
         (at90, v90)]
    if v100 is not None:
        k.append((100.0, v100))
    last_a, last_v = k[-1]
    prev_a, prev_v = k[-2]
    slope = (last_v - prev_v) / (last_a - prev_a)
    k.append((last_a + 6.0, max(0.02, last_v + slope * 6.0)))
    return tuple(k)


def _alpha_for_square(target: float) -> float:
    """Negative α whose compression_90.square equals ``target`` (f cancels)."""
    from scipy.optimize import brentq

    def g(a):
        return compression_square(Lens(f_mm=1.0, alpha=a, field_stop_deg=91.0)) - target
    return float(brentq(g, -1.5, -1e-6, xtol=1e-14))


def _lens(name, *, c=None, alpha=None, f=None, square=None, stop, f_number, knots):
    if alpha is None:
        alpha = _alpha_for_square(square)
    else:
        f = c * alpha
    return Lens(name=name, f_mm=f, alpha=alpha, field_stop_deg=stop, f_number=f_number,
                illumination_knots=knots)


def paper_lens(key: str, f_number: float) -> Lens:
    """One lens of the paper's tables 4.1/4.2 at one of its published apertures."""
    try:
        rows = PAPER_LENSES[key]
    except KeyError:
        raise SynthError(f"unknown paper lens {key!r} (one of {', '.join(PAPER_LENSES)})") from None
    for lens in rows:
        if abs(lens.f_number - f_number) < 1e-9:
            return lens
    raise SynthError(f"paper lens {key!r} has no f/{f_number:g} row "
                     f"(f/{', f/'.join(f'{x.f_number:g}' for x in rows)})")


def _paper() -> dict[str, tuple[Lens, ...]]:
    P = {}
    P["coastal-7.45mm"] = tuple(
        _lens("Coastal Optical 7.45mm f/2.8", f=7.45, square=1.08, stop=92.5, f_number=n,
              knots=_knots(*v)) for n, v in ((2.8, (0.85, 0.82, 0.81)), (5.6, (0.88, 0.85, 0.84))))
    P["coastal-4.88mm"] = (
        _lens("Coastal Optical 4.88mm f/5.2", c=11.4, alpha=0.46, stop=92.5, f_number=5.2,
              knots=_knots(0.95, 0.91, 0.90)),)
    P["nikon-8mm"] = tuple(
        _lens("Nikon 8mm f/2.8", c=17.3, alpha=0.46, stop=91.0, f_number=n, knots=_knots(*v))
        for n, v in ((2.8, (0.80, 0.73, 0.64)), (5.6, (0.97, 0.95, 0.74))))
    P["nikon-6mm"] = (
        _lens("Nikon 6mm f/2.8", f=6.0, square=1.02, stop=110.0, f_number=5.6,
              knots=_knots(0.95, 0.94, 0.94, 0.85)),)
    P["peleng-8mm"] = tuple(
        _lens("Peleng 8mm f/3.5", c=23.8, alpha=0.34, stop=89.5, f_number=n,
              knots=_knots(*v, at90=89.0))
        for n, v in ((3.5, (0.74, 0.63, 0.59)), (5.6, (0.89, 0.78, 0.69))))
    P["sigma-8mm-1998"] = tuple(
        _lens("Sigma 8mm f/4 (-'98)", c=14.9, alpha=0.54, stop=91.0, f_number=n,
              knots=_knots(*v)) for n, v in ((4.0, (0.53, 0.42, 0.39)), (8.0, (0.78, 0.68, 0.63))))
    P["sigma-ex-8mm-1999"] = tuple(
        _lens("Sigma EX 8mm f/4 ('99-)", c=14.7, alpha=0.54, stop=91.0, f_number=n,
              knots=_knots(*v)) for n, v in ((4.0, (0.67, 0.52, 0.49)), (8.0, (0.72, 0.62, 0.54))))
    return P


PAPER_LENSES: dict[str, tuple[Lens, ...]] = _paper()
"""The seven lenses of Kumler & Bauer (2000) tables 4.1/4.2: key → one Lens per aperture
of table 4.1 (f = c·α from table 4.2; for the "—" rows f is nominal and α < 0 solves the
published compression). All but nikon-6mm were shot on the Nikon D1 (2000×1312, 11.8 µm);
nikon-6mm on film scanned at 2700 dpi (:data:`measure.synth.camera.FILM_SCAN_CAMERA`)."""
