"""The radial mapping model r = f·sin(αθ)/α (α > 0), f·θ (α = 0), f·sinh(|α|θ)/|α| (α < 0).

One function of a signed α, exact and smooth through α = 0: with q = α·|α|·θ² the map is
r = f·θ·S(q), S(q) = sin(√q)/√q for q > 0 and sinh(√−q)/√−q for q < 0, evaluated by its
Taylor series near q = 0 (no 0/0). The derivative is f·C(q) with C = cos(√q) / cosh(√−q)
and the inverse θ = t·A(α|α|t²), t = r/f, A(p) = asin(√p)/√p / asinh(√−p)/√−p.

Also :class:`CameraModel`, the pixel ↔ direction map of a (possibly rolled, decentred)
fisheye camera, shared by the renderer, the fits and the illumination stage. See
docs/conventions.md for the frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "CameraModel",
    "direction_from_azimuth_elevation",
    "max_theta",
    "radius",
    "radius_derivative",
    "theta_from_radius",
]

_SERIES_Q = 1e-3  # below |q| the series is used (5 terms: error < 1e-16)


def _s_of_q(q: np.ndarray) -> np.ndarray:
    """sin(√q)/√q, continued to sinh(√−q)/√−q for q < 0."""
    out = np.empty_like(q)
    small = np.abs(q) < _SERIES_Q
    qs = q[small]
    out[small] = 1 - qs / 6 * (1 - qs / 20 * (1 - qs / 42 * (1 - qs / 72)))
    pos = (~small) & (q > 0)
    neg = (~small) & (q < 0)
    sp = np.sqrt(q[pos])
    out[pos] = np.sin(sp) / sp
    sn = np.sqrt(-q[neg])
    out[neg] = np.sinh(sn) / sn
    return out


def _c_of_q(q: np.ndarray) -> np.ndarray:
    """cos(√q), continued to cosh(√−q) for q < 0 (entire in q: no series needed)."""
    out = np.empty_like(q)
    pos = q >= 0
    out[pos] = np.cos(np.sqrt(q[pos]))
    out[~pos] = np.cosh(np.sqrt(-q[~pos]))
    return out


def _a_of_p(p: np.ndarray) -> np.ndarray:
    """asin(√p)/√p, continued to asinh(√−p)/√−p for p < 0; NaN for p > 1 (beyond r_max)."""
    out = np.full_like(p, np.nan)
    small = np.abs(p) < _SERIES_Q
    ps = p[small]
    out[small] = 1 + ps * (1 / 6 + ps * (3 / 40 + ps * (5 / 112 + ps * 35 / 1152)))
    pos = (~small) & (p > 0) & (p <= 1)
    neg = (~small) & (p < 0)
    sp = np.sqrt(p[pos])
    out[pos] = np.arcsin(sp) / sp
    sn = np.sqrt(-p[neg])
    out[neg] = np.arcsinh(sn) / sn
    return out


def _as_float(x):
    return np.asarray(x, dtype=np.float64)


def radius(theta_rad, f, alpha):
    """Image radius r(θ) in the units of ``f`` (mm or px).

    Parameters
    ----------
    theta_rad : array_like
        Field angle(s) in radians (any shape; negative θ gives negative r).
    f : float or array_like
        Paraxial focal length (broadcast against ``theta_rad``).
    alpha : float or array_like
        Signed mapping parameter; 0 is f-theta, 1 is orthographic, < 0 grows to the rim.

    Examples
    --------
    >>> round(float(radius(np.pi / 2, 7.958, 0.46)), 3)   # Nikon 8 mm of the paper
    11.441
    """
    th = _as_float(theta_rad)
    a = _as_float(alpha)
    th, a = np.broadcast_arrays(th, a)
    q = np.asarray(a * np.abs(a) * th * th)
    out = _as_float(f) * th * _s_of_q(q.reshape(-1)).reshape(q.shape)
    return out if out.ndim else float(out)


def radius_derivative(theta_rad, f, alpha):
    """dr/dθ: f·cos(αθ), f at α = 0, f·cosh(|α|θ) for α < 0."""
    th = _as_float(theta_rad)
    a = _as_float(alpha)
    th, a = np.broadcast_arrays(th, a)
    q = np.asarray(a * np.abs(a) * th * th)
    out = _as_float(f) * _c_of_q(q.reshape(-1)).reshape(q.shape)
    return out if out.ndim else float(out)


def theta_from_radius(r, f, alpha):
    """Inverse of :func:`radius` on its monotonic branch (|αθ| ≤ π/2 for α > 0).

    Returns NaN where r exceeds the largest radius the model reaches (f/α for α > 0).

    >>> th = theta_from_radius(radius(1.2, 8.0, 0.3), 8.0, 0.3); round(float(th), 12)
    1.2
    """
    t = _as_float(r) / _as_float(f)
    a = _as_float(alpha)
    t, a = np.broadcast_arrays(t, a)
    p = np.asarray(a * np.abs(a) * t * t)
    out = t * _a_of_p(p.reshape(-1)).reshape(p.shape)
    return out if out.ndim else float(out)


def max_theta(alpha: float, limit_rad: float = np.pi) -> float:
    """The largest field angle on the monotonic branch: π/(2α) for α > 0, else ``limit_rad``."""
    return float(min(limit_rad, np.pi / (2 * alpha))) if alpha > 0 else float(limit_rad)


def direction_from_azimuth_elevation(phi_rad, elev_rad):
    """Unit vectors (level camera frame, X right, Y down, Z forward) of directions at
    relative azimuth φ (to the camera's left positive) and elevation e (up positive).

    Returns shape ``np.broadcast(phi, elev).shape + (3,)``.
    """
    phi = _as_float(phi_rad)
    e = _as_float(elev_rad)
    ce = np.cos(e)
    return np.stack(np.broadcast_arrays(-ce * np.sin(phi), -np.sin(e), ce * np.cos(phi)), axis=-1)


@dataclass(frozen=True)
class CameraModel:
    """A rolled, decentred fisheye camera: pixels ↔ unit directions in the level frame.

    Attributes
    ----------
    centre_x_px, centre_y_px : float
        Image centre (where the optical axis meets the sensor), sensor pixels.
    roll_rad : float
        Angle of the horizon in the image from +x toward +y (docs/conventions.md).
    f_px : float
        Paraxial focal length in pixels (f_mm / pixel pitch).
    alpha : float
        Signed mapping parameter.
    """

    centre_x_px: float
    centre_y_px: float
    roll_rad: float
    f_px: float
    alpha: float

    def project(self, directions):
        """Pixel (x, y) of level-frame directions, shape (..., 3) → (..., 2)."""
        d = _as_float(directions)
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        rho = np.hypot(x, y)
        theta = np.arctan2(rho, z)
        r = radius(theta, self.f_px, self.alpha)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux = np.where(rho > 0, x / np.where(rho > 0, rho, 1), 1.0)
            uy = np.where(rho > 0, y / np.where(rho > 0, rho, 1), 0.0)
        px, py = r * ux, r * uy
        c, s = np.cos(self.roll_rad), np.sin(self.roll_rad)
        return np.stack([self.centre_x_px + c * px - s * py,
                         self.centre_y_px + s * px + c * py], axis=-1)

    def unrolled_offsets(self, x_px, y_px):
        """Offsets from the centre in the level (unrolled) image frame, each shape of x."""
        dx = _as_float(x_px) - self.centre_x_px
        dy = _as_float(y_px) - self.centre_y_px
        c, s = np.cos(self.roll_rad), np.sin(self.roll_rad)
        return c * dx + s * dy, -s * dx + c * dy

    def field_angle(self, x_px, y_px):
        """Field angle θ (rad) of pixel positions; NaN beyond the model's largest radius."""
        ux, uy = self.unrolled_offsets(x_px, y_px)
        return theta_from_radius(np.hypot(ux, uy), self.f_px, self.alpha)

    def directions(self, x_px, y_px):
        """Unit level-frame directions of pixel positions, shape x.shape + (3,)."""
        ux, uy = self.unrolled_offsets(x_px, y_px)
        rr = np.hypot(ux, uy)
        theta = theta_from_radius(rr, self.f_px, self.alpha)
        with np.errstate(invalid="ignore", divide="ignore"):
            cx = np.where(rr > 0, ux / np.where(rr > 0, rr, 1), 1.0)
            cy = np.where(rr > 0, uy / np.where(rr > 0, rr, 1), 0.0)
        st = np.sin(theta)
        return np.stack([st * cx, st * cy, np.cos(theta)], axis=-1)
