"""The blurred-step model of one tape edge and its batched Levenberg–Marquardt fit.

Each pixel of an edge's window is modelled as

    I(s, t) = [a + b·B(s − s0 − λ·t − κ·t²; w, A)]·(1 + g·(s − s_c)/h_w)

where (s, t) are a pixel centre's coordinates along and across the tape line (sensor px),
``B(u; w, A) = (1/A)∫_{u−A/2}^{u+A/2} erf(v / (√2·w)) dv`` is a Gaussian-blurred unit step
integrated over the pixel's footprint A (the plane's step, sensor px) in closed form
(:func:`step_model`), ``a, b`` are the levels and ``g`` the lens's falloff (multiplicative,
linear) across the window of half-width ``h_w``, ``w`` the blur and ``s0`` the edge's
crossing of the tape's mid-line; the neighbouring edges' blur tails are part of the model.
The parameter vector per edge is (s0, λ, log w, a, b, g, κ).

The fits are small and independent: :func:`fit_steps` runs damped Gauss–Newton
(Levenberg–Marquardt) steps on all edges of an image at once, as arrays (E, n) of pixels
padded to the largest window (weight 0 on the padding). The 1σ of the parameters comes
from the fit's covariance scaled by its residuals (white noise assumed).
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple

import numpy as np
from scipy.special import erf

__all__ = ["N_PARAMS", "StepFit", "fit_steps", "model_and_jacobian", "step_model", "step_terms"]

N_PARAMS = 7               # s0, λ, log w, a, b, g, κ
_SQRT2 = np.sqrt(2.0)
_SQRT2_PI = np.sqrt(2.0 / np.pi)


class StepFit(NamedTuple):
    """The fit of a batch of edges: parameters (E, 7), covariance over the free parameters
    (E, F, F) scaled by the residuals, residual sum of squares (E,), degrees of freedom (E,)
    and whether each fit is finite (E,)."""

    p: np.ndarray
    cov: np.ndarray
    rss: np.ndarray
    dof: np.ndarray
    ok: np.ndarray


def _big_f(v, w):
    """Antiderivative of erf(v/(√2 w)) in v."""
    return v * erf(v / (_SQRT2 * w)) + _SQRT2_PI * w * np.exp(-0.5 * (v / w) ** 2)


def step_model(u, w, footprint):
    """Blurred unit step (−1 → +1) integrated over a pixel footprint.

    Parameters
    ----------
    u : array_like
        Signed distance of the pixel centre from the edge (sensor px).
    w : float or array_like
        Gaussian blur σ (sensor px), > 0.
    footprint : float
        Pixel footprint width A along u (sensor px), > 0.

    Returns
    -------
    ndarray
        ``(1/A)∫ erf(v/(√2 w)) dv`` over [u − A/2, u + A/2]; tends to erf(u/(√2 w)) as A → 0.

    Examples
    --------
    >>> float(step_model(0.0, 0.7, 1.0)), round(float(step_model(10.0, 0.7, 1.0)), 12)
    (0.0, 1.0)
    """
    u = np.asarray(u, dtype=float)
    half = 0.5 * footprint
    return (_big_f(u + half, w) - _big_f(u - half, w)) / footprint


def step_terms(u, w, foot):
    """B(u), dB/du, dB/dw of :func:`step_model`, elementwise."""
    half = 0.5 * foot
    up, um = u + half, u - half
    rw = 1.0 / (_SQRT2 * w)
    ep, em = erf(up * rw), erf(um * rw)
    gp, gm = np.exp(-0.5 * (up / w) ** 2), np.exp(-0.5 * (um / w) ** 2)
    big_b = (up * ep - um * em + _SQRT2_PI * w * (gp - gm)) / foot
    return big_b, (ep - em) / foot, _SQRT2_PI * (gp - gm) / foot


def model_and_jacobian(p, s, t, sc, hw, foot, s_prev, s_next, mult):
    """Model and Jacobian, batched. ``p`` shape (E, 7): s0, λ, log w, a, b, g, κ; s, t
    shape (E, n). The neighbouring edges (opposite polarity, at the fixed positions
    ``s_prev``, ``s_next``, shape (E,)) are part of the model, so their blur tails inside
    the window bias nothing. Returns model (E, n) and Jacobian (E, n, 7)."""
    s0, lam, lw, a, b, g, kap = (p[:, k:k + 1] for k in range(7))
    w = np.exp(lw)
    bend = lam * t + kap * t * t
    b0, d0, w0 = step_terms(s - s0 - bend, w, foot)
    # the neighbours: +1 and −1 far away; computed only where their tails reach the window
    shape_ = b0.copy()
    wsum = w0.copy()
    near = hw < 4.5 * w[:, 0] + foot
    if near.any():
        wn_ = w[near]
        bp, _dp, wp = step_terms(s[near] - s_prev[near, None] - bend[near], wn_, foot)
        bn, _dn, wn = step_terms(s[near] - s_next[near, None] - bend[near], wn_, foot)
        shape_[near] = b0[near] - bp - bn
        wsum[near] = w0[near] - wp - wn
    x = (s - sc[:, None]) / hw[:, None]
    # the lens's falloff multiplies the pattern: levels × (1 + g·x), not levels + g·x (an
    # additive slope would leave a V-shaped misfit that pulls s0 where the falloff is steep)
    # (windows narrower than 4 plane pixels cannot tell the falloff's product term from the
    # step, and take the additive slope: ``mult`` 0)
    m = mult[:, None]
    shade = 1.0 + m * g * x
    pattern = a + b * shape_
    model = pattern * shade + (1.0 - m) * g * x
    cols = [-b * d0 * shade, -b * d0 * t * shade, b * wsum * w * shade, shade,
            shape_ * shade, (m * pattern + 1.0 - m) * x, -b * d0 * t * t * shade]
    return model, np.stack(cols, axis=-1)


def fit_steps(p0, s, t, z, wt, sc, hw, foot, s_prev, s_next, free, n_iter=30, mult=None):
    """Levenberg–Marquardt over a batch of edges, for the parameters ``free`` (indices into
    s0, λ, log w, a, b, g, κ; the others stay at ``p0``). Returns a :class:`StepFit`
    (``cov`` over the free parameters)."""
    p = p0.copy()
    mult = np.ones(p.shape[0]) if mult is None else mult
    free = list(free)
    n_par = len(free)
    mu = np.full(p.shape[0], 1e-3)
    model, jac = model_and_jacobian(p, s, t, sc, hw, foot, s_prev, s_next, mult)
    res = (z - model) * wt
    cost = np.einsum("en,en->e", res, res)
    eye = np.eye(n_par)
    done = np.zeros(p.shape[0], dtype=bool)
    for it in range(n_iter):
        jw = jac[..., free] * wt[..., None]
        jwt = jw.transpose(0, 2, 1)
        jtj = jwt @ jw
        jtr = (jwt @ res[..., None])[..., 0]
        diag = np.einsum("epp->ep", jtj)
        a_mat = jtj + mu[:, None, None] * (diag[:, :, None] * eye + 1e-12 * eye)
        try:
            dpf = np.linalg.solve(a_mat, jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            dpf = np.zeros((p.shape[0], n_par))
            for e in range(p.shape[0]):
                dpf[e] = np.linalg.lstsq(a_mat[e], jtr[e], rcond=None)[0]
        dp = np.zeros_like(p)
        dp[:, free] = dpf
        # keep the step sane: |Δs0| ≤ half the window, |Δ log w| ≤ 1
        dp[:, 0] = np.clip(dp[:, 0], -0.5 * hw, 0.5 * hw)
        dp[:, 2] = np.clip(dp[:, 2], -1.0, 1.0)
        p_new = p + dp
        m_new, j_new = model_and_jacobian(p_new, s, t, sc, hw, foot, s_prev, s_next, mult)
        r_new = (z - m_new) * wt
        c_new = np.einsum("en,en->e", r_new, r_new)
        better = np.isfinite(c_new) & (c_new <= cost)
        p[better] = p_new[better]
        model[better], jac[better], res[better] = m_new[better], j_new[better], r_new[better]
        rel = (cost - c_new) / np.maximum(cost, 1e-300)
        cost[better] = c_new[better]
        mu = np.where(better, mu * 0.3, mu * 10.0)
        mu = np.clip(mu, 1e-7, 1e7)
        tiny = (np.abs(dp[:, 0]) < 1e-5) & (np.abs(dp[:, 2]) < 1e-4)
        done |= tiny & (better | (np.abs(rel) < 1e-9))
        if it > 1 and done.all():
            break
    jw = jac[..., free] * wt[..., None]
    jtj = jw.transpose(0, 2, 1) @ jw
    n_obs = (wt > 0).sum(axis=1)
    dof = np.maximum(n_obs - n_par, 1)
    cov = np.full_like(jtj, np.nan)
    for e in range(p.shape[0]):
        with contextlib.suppress(np.linalg.LinAlgError):
            cov[e] = np.linalg.inv(jtj[e])
    cov = cov * (cost / dof)[:, None, None]
    ok = np.isfinite(cost) & np.all(np.isfinite(p), axis=1)
    return StepFit(p, cov, cost, dof, ok)
