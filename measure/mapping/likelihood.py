"""The log-posterior of the tape edges, vectorised over all walkers of the ensemble.

Each indexed edge is, with probability 1 − ε (ε = 0.02), Gaussian about the model with
σ = λ·sigma_px, and otherwise stray, uniform over ±0.3 of the local square width. Given the
non-linear parameters (α, the phases, the rig's nuisances, log λ) the model is linear in
(f, s_c,1..n): those are integrated out in closed form (O(N) per walker) and drawn
afterwards from their exact Gaussian conditional (:meth:`EdgeLikelihood.draw_linear`).

Sampled vector x (one row per walker): α, the phases (:class:`~measure.mapping.indexing.
PhaseLayout`), the pupil offset d (mm, when it is not taken as exact), the pupil's walk
w (mm, where it is kept: the ray at field angle θ leaves from d + w·(1 − cos θ)), the square's
scale s (Δ_true = Δ·(1 + s), when the rig's squares are not taken as exact), log λ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from measure.mapping.forward import ALPHA_BOUNDS, Geometry, signed_theta

__all__ = ["LOG_NOISE_PRIOR_SD", "OUTLIER_FRACTION", "OUTLIER_WIDTH_SQUARES", "STOP_FLOOR_PX",
           "EdgeLikelihood", "Nuisances", "near_stop_sigma", "unit_radius"]

LOG_NOISE_PRIOR_SD = 2.0           # log λ ~ N(0, 2²): λ = 1 when sigma_px is honest
OUTLIER_FRACTION = 0.02            # prior probability that an indexed edge is stray
OUTLIER_WIDTH_SQUARES = 0.6        # a stray edge lies anywhere within ±0.3 square of its slot
_N_EM = 0                          # EM refinements of the outlier weights per evaluation
#: Edges next to the picture's end (the field stop) carry a bias their noise does not state:
#: the stop's blurred edge darkens one side of the last squares and pulls them inward
#: (rendered pictures, stop at 95°: 0.03 px at 17 px from the stop, 0.008 px at 40 px,
#: against a stated σ of 0.005 px). Where the pupil offset is sampled (the rim's edges fix
#: it) their σ gets this floor, fading over the scale from the end.
STOP_FLOOR_PX = 0.03
STOP_FLOOR_SCALE_PX = 15.0
WALK_BOUND_RADII = 0.1             # the walk's support: |w| < 0.1 R (52 mm on the paper's table)


@dataclass(frozen=True)
class Nuisances:
    """The rig's quantities sampled with the mapping, each with its Gaussian prior.

    Attributes
    ----------
    pupil_prior_mm : (float, float) or None
        (centre, sd) of the pupil offset d, mm; None: d is exact (``Geometry``'s value).
    walk_prior_mm : (float, float) or None
        (centre, sd) of the pupil's walk w with field angle, mm; None: no walk (w = 0).
    scale_sd : float or None
        sd of the square's relative scale s (tape print and table diameter); None: exact.
    """

    pupil_prior_mm: tuple[float, float] | None = None
    scale_sd: float | None = None
    walk_prior_mm: tuple[float, float] | None = None

    @property
    def names(self) -> tuple[str, ...]:
        return ((("pupil_offset_mm",) if self.pupil_prior_mm is not None else ())
                + (("pupil_walk_mm",) if self.walk_prior_mm is not None else ())
                + (("square_scale",) if self.scale_sd is not None else ()))


def unit_radius(theta_rad, alpha) -> np.ndarray:
    """:func:`measure.model.radius` at f = 1 for one α per row of ``theta_rad`` (W, N).

    r/f = sin(αθ)/α for α > 0, sinh(αθ)/α for α < 0, θ at α = 0 (the same function as
    the model's sin(√q)/√q form, q = α|α|θ², to rounding): one transcendental per value,
    rows split by the sign of their α, no per-element branches.

    Examples
    --------
    >>> from measure.model import radius
    >>> th = np.array([[0.5, -1.2], [0.5, -1.2], [0.5, -1.2]])
    >>> a = np.array([0.46, -0.3, 0.0])
    >>> bool(np.allclose(unit_radius(th, a), radius(th, 1.0, a[:, None]), rtol=1e-14))
    True
    """
    theta_rad = np.asarray(theta_rad, dtype=float)
    alpha = np.asarray(alpha, dtype=float)
    out = np.array(theta_rad, dtype=float, copy=True)
    for rows, fn in ((alpha > 0, np.sin), (alpha < 0, np.sinh)):
        if rows.any():
            a = alpha[rows, None]
            out[rows] = fn(a * theta_rad[rows]) / a
    return out


def near_stop_sigma(s_px, sigma_px, extent) -> np.ndarray:
    """``sigma_px`` with the floor :data:`STOP_FLOOR_PX` added in quadrature near the
    picture's ends ``extent = (s_lo, s_hi)`` (the EdgeSet's s coordinates)."""
    s_px, sigma_px = np.asarray(s_px, float), np.asarray(sigma_px, float)
    if extent is None:
        return sigma_px
    dist = np.minimum(s_px - extent[0], extent[1] - s_px)
    with np.errstate(over="ignore", invalid="ignore"):
        floor = STOP_FLOOR_PX * np.exp(-np.clip(dist - STOP_FLOOR_SCALE_PX, 0, None)
                                       / STOP_FLOOR_SCALE_PX)
    floor = np.where(np.isfinite(floor), floor, 0.0)
    return np.sqrt(sigma_px**2 + floor**2)


class EdgeLikelihood:
    """Data, parameter layout and the vectorised log-posterior of the sampled vector."""

    def __init__(self, y, sigma, img, k, p0, out_width, geo: Geometry, n_img: int,
                 phase_map: np.ndarray, phase_off: np.ndarray, phase_centre: np.ndarray,
                 fixed_phases: np.ndarray | None = None, centre_prior_px: float | None = None,
                 nuisances: Nuisances | None = None):
        self.wp = 0.0 if not centre_prior_px else 1.0 / centre_prior_px**2
        self.y, self.sigma, self.img, self.k = y, sigma, img, k.astype(float)
        self.p0 = p0
        self.log_out = np.log(OUTLIER_FRACTION / out_width)   # shape (N,)
        self.geo = geo
        self.n_img = n_img
        self.onehot = np.zeros((y.size, n_img))
        self.onehot[np.arange(y.size), img] = 1.0
        self.phase_map = phase_map        # (n_img, n_phase)
        self.phase_off = phase_off        # (n_img,)
        self.phase_centre = phase_centre  # (n_phase,) prior window centre
        self.fixed = fixed_phases         # (n_img,) or None: phases not sampled
        self.n_phase = 0 if fixed_phases is not None else phase_map.shape[1]
        self.nuis = nuisances or Nuisances()
        j = 1 + self.n_phase
        self.i_d = j if self.nuis.pupil_prior_mm is not None else None
        j += self.i_d is not None
        self.i_w = j if self.nuis.walk_prior_mm is not None else None
        j += self.i_w is not None
        self.i_s = j if self.nuis.scale_sd is not None else None
        j += self.i_s is not None
        self.ndim = j + 1
        self.used = p0 > 0.5
        self._prepare()

    def _prepare(self):
        """The per-edge constants of the hot path: the azimuth step Δ·k as (cos, sin), so that a
        walker's azimuths need the trig of its phases only; the log of each σ and the
        stray density; the field angles themselves when nothing they depend on is sampled."""
        dk = self.geo.square_rad * self.k
        self._cos_dk, self._sin_dk = np.cos(dk), np.sin(dk)
        self._log_sigma = np.log(self.sigma)
        self._out_density = np.exp(self.log_out)
        self._theta_fixed = None
        if self.n_phase == 0 and self.i_d is None and self.i_s is None and self.i_w is None:
            self._theta_fixed = self.theta(np.zeros((1, self.ndim)))[0]

    def phases(self, x):
        """Phase of every image for each row of x, shape (W, n_img)."""
        if self.fixed is not None:
            return np.broadcast_to(self.fixed, (x.shape[0], self.n_img))
        return x[:, 1:1 + self.n_phase] @ self.phase_map.T + self.phase_off

    def theta(self, x):
        """Signed field angle of every edge for each row of x, shape (W, N)."""
        if getattr(self, "_theta_fixed", None) is not None:
            return np.broadcast_to(self._theta_fixed, (x.shape[0], self.y.size))
        d = (self.geo.pupil_offset_mm if self.i_d is None
             else x[:, self.i_d:self.i_d + 1])
        walk = 0.0 if self.i_w is None else x[:, self.i_w:self.i_w + 1]
        if self.i_s is not None or self.i_w is not None:
            sq = self.geo.square_rad * (1.0 + (0.0 if self.i_s is None
                                               else x[:, self.i_s:self.i_s + 1]))
            phi = self.phases(x)[:, self.img] + sq * self.k
            return signed_theta(phi, self.geo.table_radius_mm, d, walk)
        # sin and cos of φ = phase + Δ·k from those of the phase and of Δ·k (the same angle
        # as signed_theta's to rounding, with the trig of (W, n_img) values, not (W, N))
        ph = self.phases(x)
        sp, cp = np.sin(ph)[:, self.img], np.cos(ph)[:, self.img]
        sin_phi = sp * self._cos_dk + cp * self._sin_dk
        cos_phi = cp * self._cos_dk - sp * self._sin_dk
        r_mm = self.geo.table_radius_mm
        return np.arctan2(r_mm * sin_phi, r_mm * cos_phi - d)

    def linear(self, x):
        """Conditional solution of (f_px, s_c) for each row of x, shape (W, P)."""
        alpha = x[:, :1]
        lam2 = np.exp(2 * x[:, -1:])
        theta = self.theta(x)
        h = -unit_radius(theta, alpha[:, 0])                     # (W, N)
        tau2 = lam2 * self.sigma**2
        w = self.p0 / tau2
        for it in range(_N_EM + 1):
            # the centre prior N(0, 1/wp) acts as one pseudo-edge per image at y = 0, h = 0
            wi = np.maximum(w @ self.onehot + self.wp, 1e-300)    # (W, n_img)
            hbar = ((w * h) @ self.onehot) / wi
            ybar = ((w * self.y) @ self.onehot) / wi
            dh = h - hbar[:, self.img]
            dy = self.y - ybar[:, self.img]
            shh = np.maximum(np.sum(w * dh * dh, axis=1)
                             + self.wp * np.sum(hbar * hbar, axis=1), 1e-300)
            f = (np.sum(w * dh * dy, axis=1) + self.wp * np.sum(hbar * ybar, axis=1)) / shh
            r = dy - f[:, None] * dh
            if it < _N_EM:
                lin = np.log1p(-OUTLIER_FRACTION) - 0.5 * r * r / tau2 - 0.5 * np.log(
                    2 * np.pi * tau2)
                p = np.exp(lin - np.logaddexp(lin, self.log_out))
                w = p / tau2
        sc = ybar - f[:, None] * hbar
        return dict(f=f, shh=shh, wi=wi, hbar=hbar, ybar=ybar, r=r, tau2=tau2,
                    theta=theta, w=w, sc=sc)

    def _in_support(self, x):
        alpha = x[:, 0]
        ok = (alpha > ALPHA_BOUNDS[0]) & (alpha < ALPHA_BOUNDS[1]) & np.all(np.isfinite(x), 1)
        ok &= np.abs(x[:, -1]) < 12
        if self.n_phase:
            ok &= np.all(np.abs(x[:, 1:1 + self.n_phase] - self.phase_centre)
                         < self.geo.square_rad, axis=1)
        if self.i_d is not None:
            ok &= np.abs(x[:, self.i_d]) < 0.5 * self.geo.table_radius_mm
        if self.i_w is not None:
            ok &= np.abs(x[:, self.i_w]) < WALK_BOUND_RADII * self.geo.table_radius_mm
        if self.i_s is not None:
            ok &= np.abs(x[:, self.i_s]) < 0.2
        return ok

    def _log_prior(self, xs):
        lp = -0.5 * (xs[:, -1] / LOG_NOISE_PRIOR_SD) ** 2
        if self.i_d is not None:
            c, sd = self.nuis.pupil_prior_mm
            lp = lp - 0.5 * ((xs[:, self.i_d] - c) / sd) ** 2
        if self.i_w is not None:
            c, sd = self.nuis.walk_prior_mm
            lp = lp - 0.5 * ((xs[:, self.i_w] - c) / sd) ** 2
        if self.i_s is not None:
            lp = lp - 0.5 * (xs[:, self.i_s] / self.nuis.scale_sd) ** 2
        return lp

    def log_prob(self, x):
        """Log-posterior (up to a constant) of every row of x: one call for all walkers."""
        x = np.atleast_2d(x)
        out = np.full(x.shape[0], -np.inf)
        ok = self._in_support(x)
        if not np.any(ok):
            return out
        xs = x[ok]
        sol = self.linear(xs)
        ll = self._mixture(sol["r"], sol["tau2"], xs[:, -1])
        n_lin = 1 + self.n_img
        if self.wp > 0:
            ll += -0.5 * self.wp * np.sum(sol["sc"] ** 2, axis=1) + 0.5 * self.n_img * np.log(
                self.wp / (2 * np.pi))
        ll += 0.5 * n_lin * np.log(2 * np.pi) - 0.5 * (np.log(sol["shh"])
                                                       + np.sum(np.log(sol["wi"]), axis=1))
        thmax = np.max(np.abs(sol["theta"]) * self.used, axis=1)
        good = (sol["f"] > 0) & ~((xs[:, 0] > 0) & (xs[:, 0] * thmax >= math.pi / 2))
        val = np.where(good, ll + self._log_prior(xs), -np.inf)
        out[ok] = np.where(np.isfinite(val), val, -np.inf)
        return out

    def _mixture(self, r, tau2, log_lam):
        """Σ over edges of log[(1 − ε)·N(r; 0, τ²) + ε/width] for each walker, shape (W,).

        exp and log once per edge (not logaddexp's three): the Gaussian's normalisation
        −log(√(2π)·λ·σ) is a walker's log λ plus an edge's log σ, and where the Gaussian
        underflows the sum is the stray density, as it should be.
        """
        log_norm = (math.log1p(-OUTLIER_FRACTION) - 0.5 * math.log(2 * math.pi)
                    - log_lam[:, None] - self._log_sigma)
        return np.sum(np.log(np.exp(log_norm - 0.5 * r * r / tau2) + self._out_density),
                      axis=1)

    def draw_linear(self, x, rng):
        """Draw (f_px, s_c (n_img)) from their Gaussian conditional for each row of x."""
        sol = self.linear(x)
        f = sol["f"] + rng.standard_normal(x.shape[0]) / np.sqrt(sol["shh"])
        sc = (sol["ybar"] - f[:, None] * sol["hbar"]
              + rng.standard_normal(sol["wi"].shape) / np.sqrt(sol["wi"]))
        return f, sc

    def responsibilities(self, x):
        """Probability that each edge is not stray, at one parameter vector x."""
        sol = self.linear(np.atleast_2d(x))
        r, tau2 = sol["r"][0], sol["tau2"][0]
        lin = np.log1p(-OUTLIER_FRACTION) - 0.5 * r * r / tau2 - 0.5 * np.log(2 * np.pi * tau2)
        return np.exp(lin - np.logaddexp(lin, self.log_out)), sol
