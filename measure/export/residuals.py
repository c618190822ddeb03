"""Conversion residuals and the fits the formats share.

Every format approximates the measured r(θ) = f·sin(αθ)/α by its own model; the
*conversion residual* is |r_format(θ) − r(θ)| in pixels on a grid uniform in θ over the
measured field (0 … ``Measurement.field_deg``, or less where a format stops holding),
reported as its maximum and its rms over that grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["N_GRID", "Residual", "beyond_reach_note", "fit_even_polynomial", "radial_residual",
           "theta_grid"]

N_GRID = 1801  # θ samples over the field (0.05° steps over 90°)


@dataclass(frozen=True)
class Residual:
    """Max and rms of a conversion residual over 0 … ``field_deg``.

    >>> Residual.of(np.array([0.0, 0.3, -0.4]), 90.0).max_px
    0.4
    """

    max_px: float
    rms_px: float
    field_deg: float

    @classmethod
    def of(cls, diff_px: np.ndarray, field_deg: float) -> Residual:
        d = np.abs(np.asarray(diff_px, dtype=np.float64))
        return cls(float(d.max()), float(np.sqrt(np.mean(d * d))), float(field_deg))


def theta_grid(field_rad: float, n: int = N_GRID) -> np.ndarray:
    """θ from 0 to ``field_rad`` inclusive, uniform, radians; shape (n,)."""
    return np.linspace(0.0, float(field_rad), int(n))


def radial_residual(model_px: np.ndarray, measured_px: np.ndarray, field_rad: float) -> Residual:
    """The residual of a format's radii against the measured radii on the same θ grid."""
    return Residual.of(np.asarray(model_px) - np.asarray(measured_px), math.degrees(field_rad))


def fit_even_polynomial(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None, *,
                        degree: int = 3) -> np.ndarray:
    """k1..k_degree of y ≈ 1 + k1 x² + k2 x⁴ + … (weighted least squares; V(0) = 1 fixed).

    The vignetting form of lensfun's ``pa`` and Hugin's Vb, Vc, Vd.

    Parameters
    ----------
    x : ndarray, shape (N,)
        Normalised radius.
    y : ndarray, shape (N,)
        Relative illumination.
    w : ndarray, shape (N,), optional
        Weights (1/σ).

    >>> x = np.linspace(0, 1, 50); (fit_even_polynomial(x, 1 - 0.3 * x**2).round(6) + 0).tolist()
    [-0.3, 0.0, 0.0]
    """
    x = np.asarray(x, dtype=np.float64)
    A = np.stack([x ** (2 * k) for k in range(1, degree + 1)], axis=1)  # shape (N, degree)
    b = np.asarray(y, dtype=np.float64) - 1.0
    if w is not None:
        A = A * np.asarray(w)[:, None]
        b = b * np.asarray(w)
    return np.linalg.lstsq(A, b, rcond=None)[0] + 0.0


def beyond_reach_note(k: np.ndarray, x_reach: float, reach_deg: float, who: str) -> str:
    """What the vignetting polynomial does between the measured reach and the corner
    (x = 1), where readers still apply it: its least value, and where it reaches zero.

    >>> beyond_reach_note(np.array([-0.5, 0.0, 0.0]), 0.8, 90.0, "pa")
    'pa beyond the measured reach (90.0 deg, x 0.80): V falls to 0.500 at the corner'
    """
    xs = np.linspace(x_reach, 1.0, 401)
    v = 1 + k[0] * xs**2 + k[1] * xs**4 + k[2] * xs**6
    head = f"{who} beyond the measured reach ({reach_deg:.1f} deg, x {x_reach:.2f}): "
    if v.min() > 0:
        where = "the corner" if v.argmin() == xs.size - 1 else f"x {xs[v.argmin()]:.2f}"
        return head + f"V falls to {v.min():.3f} at {where}"
    x0 = float(xs[np.argmax(v <= 0)])
    return head + (f"V reaches 0 at x {x0:.2f}: the correction is meaningless there (mask the "
                   f"picture beyond {reach_deg:.1f} deg)")
