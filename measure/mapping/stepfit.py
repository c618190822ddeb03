"""The blurred-step model of one tape edge and its batched Levenberg–Marquardt fit.

Each pixel of an edge's window is modelled as

    I(s, t) = [a + b·B(s − s0 − λ·t − κ·t²; w, A)]·(1 + g·x + h·x²),   x = (s − s_c)/h_w

where (s, t) are a pixel centre's coordinates along and across the tape line (sensor px),
``B(u; w, A) = (1/A)∫_{u−A/2}^{u+A/2} erf(v / (√2·w)) dv`` is a Gaussian-blurred unit step
integrated over the pixel's footprint A (the plane's step, sensor px) in closed form
(:func:`step_model`), ``a, b`` are the levels and ``g`` the lens's falloff (multiplicative,
linear) across the window of half-width ``h_w``, ``w`` the blur and ``s0`` the edge's
crossing of the tape's mid-line; the neighbouring edges' blur tails are part of the model.
The parameter vector per edge is (s0, λ, log w, a, b, g, κ), and optionally an eighth, the
falloff's curvature ``h`` across the window (0 when absent), for the windows a knee of the
falloff bends (``measure.mapping.edges.falloff_knee``).

The fits are small and independent: :func:`fit_steps` runs damped Gauss–Newton
(Levenberg–Marquardt) steps on all edges of an image at once, as arrays (E, n) of pixels
padded to the largest window (weight 0 on the padding). The 1σ of the parameters comes
from the fit's covariance scaled by its residuals (white noise assumed).
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple

import numpy as np

from measure.numerics import erf, erf_and_gauss

__all__ = ["N_PARAMS", "StepFit", "fit_steps", "model_and_jacobian", "size_groups", "step_model",
           "step_terms"]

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
    # erf and exp(−½(u/w)²) = exp(−(u·rw)²) together (measure.numerics: no scipy.special)
    ep, gd = erf_and_gauss(up * rw)
    em, gm = erf_and_gauss(um * rw)
    gd -= gm
    big_b = up * ep
    big_b -= um * em
    big_b += (_SQRT2_PI * w) * gd
    big_b /= foot
    ep -= em
    ep /= foot
    gd *= _SQRT2_PI / foot
    return big_b, ep, gd


def model_and_jacobian(p, s, t, sc, hw, foot, s_prev, s_next, mult):
    """Model and Jacobian, batched. ``p`` shape (E, 7): s0, λ, log w, a, b, g, κ; s, t
    shape (E, n). The neighbouring edges (opposite polarity, at the fixed positions
    ``s_prev``, ``s_next``, shape (E,)) are part of the model, so their blur tails inside
    the window bias nothing. Returns model (E, n) and Jacobian (E, n, 7)."""
    model, jac = _model_and_columns(p, _window(s, t, np.ones(s.shape), sc, hw, s_prev, s_next,
                                               mult), foot)
    return model, jac.transpose(0, 2, 1)


class _Window(NamedTuple):
    """What a batch's model needs that the parameters do not change: the pixels' s, t and
    t², their weights, the position across the window x = (s − s_c)/h_w and x², each times
    the weight, the half-widths, the neighbours' positions and the falloff's kind (E, 1).
    The model and its columns come out times the weights (the normal equations' J·W and
    W·r without a product a step)."""

    s: np.ndarray
    t: np.ndarray
    tt: np.ndarray
    wt: np.ndarray
    xw: np.ndarray
    xxw: np.ndarray
    hw: np.ndarray
    s_prev: np.ndarray
    s_next: np.ndarray
    m: np.ndarray

    def take(self, idx):
        return _Window(*(a[idx] for a in self))


def _window(s, t, wt, sc, hw, s_prev, s_next, mult) -> _Window:
    """The :class:`_Window` of a batch (arrays (E, n); sc, hw, s_prev, s_next, mult (E,))."""
    x = (s - sc[:, None]) / hw[:, None]
    xw = x * wt
    return _Window(s, t, t * t, wt, xw, xw * x, hw, s_prev, s_next, mult[:, None])


def _model_and_columns(p, win: _Window, foot):
    """:func:`model_and_jacobian` with the Jacobian as (E, 7, n): each parameter's column
    contiguous over the pixels, as the normal equations J·Jᵀ read it (no strided copy),
    each written in place."""
    s0, lam, lw, a, b, g, kap = (p[:, k:k + 1] for k in range(7))
    curved = p.shape[1] > N_PARAMS                   # the eighth parameter: h, the curvature
    w = np.exp(lw)
    bend = lam * win.t
    bend += kap * win.tt
    shape_, d0, wsum = step_terms(win.s - s0 - bend, w, foot)
    # the neighbours: +1 and −1 far away; computed only where their tails reach the window
    near = win.hw < 4.5 * w[:, 0] + foot
    if near.any():
        wn_ = w[near]
        bp, _dp, wp = step_terms(win.s[near] - win.s_prev[near, None] - bend[near], wn_, foot)
        bn, _dn, wn = step_terms(win.s[near] - win.s_next[near, None] - bend[near], wn_, foot)
        shape_[near] = shape_[near] - bp - bn
        wsum[near] = wsum[near] - wp - wn
    # the lens's falloff multiplies the pattern: levels × (1 + g·x), not levels + g·x (an
    # additive slope would leave a V-shaped misfit that pulls s0 where the falloff is steep)
    # (windows narrower than 4 plane pixels cannot tell the falloff's product term from the
    # step, and take the additive slope: ``mult`` 0)
    m, x, xx = win.m, win.xw, win.xxw                # weighted: x·wt, x²·wt
    jac = np.empty((p.shape[0], p.shape[1], x.shape[1]))
    shade = jac[:, 3]                                # (1 + g·x + h·x²)·wt
    np.multiply(m * g, x, out=shade)
    if curved:
        shade += (m * p[:, 7:8]) * xx
    shade += win.wt
    pattern = b * shape_
    pattern += a
    model = pattern * shade
    model += ((1.0 - m) * g) * x
    if curved:
        model += ((1.0 - m) * p[:, 7:8]) * xx
    np.multiply(-b * d0, shade, out=jac[:, 0])
    np.multiply(jac[:, 0], win.t, out=jac[:, 1])
    np.multiply(jac[:, 1], win.t, out=jac[:, 6])
    np.multiply((b * w) * wsum, shade, out=jac[:, 2])
    np.multiply(shape_, shade, out=jac[:, 4])
    pattern *= m
    pattern += 1.0 - m
    np.multiply(pattern, x, out=jac[:, 5])
    if curved:
        np.multiply(pattern, xx, out=jac[:, 7])
    return model, jac


def size_groups(n_pixels, max_groups: int = 3) -> list[np.ndarray]:
    """Edges in up to ``max_groups`` groups of similar window size (indices, smallest first),
    cut where the padding to each group's largest window costs least."""
    n = np.asarray(n_pixels)
    order = np.argsort(n, kind="stable")
    ns = n[order].astype(float)
    e = ns.size
    if e < 8 or max_groups < 2:
        return [order]
    i = np.arange(1, e)                                  # group 1: order[:i]
    best = (e * ns[-1], [])
    two = i * ns[i - 1] + (e - i) * ns[-1]
    k = int(np.argmin(two))
    if two[k] < best[0]:
        best = (two[k], [i[k]])
    if max_groups >= 3:
        ii, jj = np.meshgrid(i, i, indexing="ij")
        ok = jj > ii
        three = np.where(ok, ii * ns[ii - 1] + (jj - ii) * ns[jj - 1] + (e - jj) * ns[-1], np.inf)
        a, b = np.unravel_index(int(np.argmin(three)), three.shape)
        if three[a, b] < best[0]:
            best = (three[a, b], [ii[a, b], jj[a, b]])
    return np.split(order, best[1])


def fit_steps(p0, s, t, z, wt, sc, hw, foot, s_prev, s_next, free, n_iter=30, mult=None):
    """Levenberg–Marquardt over a batch of edges, for the parameters ``free`` (indices into
    s0, λ, log w, a, b, g, κ; the others stay at ``p0``). Returns a :class:`StepFit`
    (``cov`` over the free parameters).

    The edges are fitted in a few groups of similar window size (:func:`size_groups`), each
    padded only to its own largest window: on the bench frames a third of the padded pixels
    of a single batch were padding. Within a group all edges take the first step together;
    then an edge whose step has become tiny (|Δs0| < 1e-5 px, |Δ log w| < 1e-4) takes it
    (unevaluated, when the damping is below 0.1: 5.4 → 4.4 evaluations an edge on s28) and
    is left there, and only the others are evaluated. Positions move by less than 1e-4 of
    their σ against one batch run to the end.
    """
    mult = np.ones(p0.shape[0]) if mult is None else np.asarray(mult)
    free = list(free)
    n_obs = (wt > 0).sum(axis=1)
    out = StepFit(np.array(p0, dtype=float), np.full((p0.shape[0], len(free), len(free)), np.nan),
                  np.zeros(p0.shape[0]), np.zeros(p0.shape[0], dtype=n_obs.dtype),
                  np.zeros(p0.shape[0], dtype=bool))
    for g in size_groups(n_obs):
        if g.size == 0:
            continue
        m = max(1, int(n_obs[g].max()))
        part = _fit_group(p0[g], s[g, :m], t[g, :m], z[g, :m], wt[g, :m], sc[g], hw[g], foot,
                          s_prev[g], s_next[g], free, n_iter, mult[g])
        for whole, piece in zip(out, part, strict=True):
            whole[g] = piece
    return out


def _fit_group(p0, s, t, z, wt, sc, hw, foot, s_prev, s_next, free, n_iter, mult):
    """:func:`fit_steps` on one batch of edges (arrays (E, n), padding at the row ends)."""
    p = p0.copy()
    n_e = p.shape[0]
    mu = np.full(n_e, 1e-3)
    win = _window(s, t, wt, sc, hw, s_prev, s_next, mult)
    zw = z * wt
    model, jac = _model_and_columns(p, win, foot)          # both times the weights
    res = zw - model
    cost = np.einsum("en,en->e", res, res)
    done = np.zeros(n_e, dtype=bool)
    for it in range(n_iter):
        act = np.arange(n_e) if it < 1 else np.flatnonzero(~done)
        if act.size == 0:
            break
        sel = slice(None) if act.size == n_e else act
        dp = _lm_step(jac[sel], res[sel], mu[sel], free, hw[sel])
        tiny = (np.abs(dp[:, 0]) < 1e-5) & (np.abs(dp[:, 2]) < 1e-4)
        # a tiny step in the Gauss–Newton regime (damping below 0.1) is taken unevaluated:
        # its evaluation would only confirm it (the model, Jacobian and cost stay those of
        # the point it left, a change below 1e-5 px in s0 away)
        settled = tiny & (mu[sel] < 0.1)
        if settled.any():
            p[act[settled]] += dp[settled]
            done[act[settled]] = True
            act, dp, tiny = act[~settled], dp[~settled], tiny[~settled]
            if act.size == 0:
                break
            sel = act
        p_new = p[sel] + dp
        m_new, j_new = _model_and_columns(p_new, win if act.size == n_e else win.take(act),
                                          foot)
        r_new = zw[sel] - m_new
        c_new = np.einsum("en,en->e", r_new, r_new)
        c_old = cost[sel]
        better = np.isfinite(c_new) & (c_new <= c_old)
        b_idx = act[better]
        p[b_idx] = p_new[better]
        model[b_idx], jac[b_idx], res[b_idx] = m_new[better], j_new[better], r_new[better]
        rel = (c_old - c_new) / np.maximum(c_old, 1e-300)
        cost[b_idx] = c_new[better]
        mu[act] = np.clip(np.where(better, mu[act] * 0.3, mu[act] * 10.0), 1e-7, 1e7)
        done[act] |= tiny & (better | (np.abs(rel) < 1e-9))
        if done.all():
            break
    jw = jac[:, free]
    jtj = jw @ jw.transpose(0, 2, 1)
    n_obs = (wt > 0).sum(axis=1)
    dof = np.maximum(n_obs - len(free), 1)
    cov = _inverses(jtj) * (cost / dof)[:, None, None]
    ok = np.isfinite(cost) & np.all(np.isfinite(p), axis=1)
    return StepFit(p, cov, cost, dof, ok)


def _lm_step(jac, res, mu, free, hw):
    """One damped Gauss–Newton step per edge (Marquardt's diagonal scaling), shape (E, 7):
    zero on the parameters that are not free, |Δs0| ≤ half the window, |Δ log w| ≤ 1.
    ``jac`` is (E, 7, n) and ``res`` (E, n), both times the weights, as
    :func:`_model_and_columns` gives them."""
    n_par = len(free)
    eye = np.eye(n_par)
    n_all = jac.shape[1]
    jw = jac if n_par == n_all else jac[:, free]
    jtj = jw @ jw.transpose(0, 2, 1)
    jtr = (jw @ res[..., None])[..., 0]
    diag = np.einsum("epp->ep", jtj)
    a_mat = jtj + mu[:, None, None] * (diag[:, :, None] * eye + 1e-12 * eye)
    try:
        dpf = np.linalg.solve(a_mat, jtr[..., None])[..., 0]
    except np.linalg.LinAlgError:
        dpf = np.zeros((jac.shape[0], n_par))
        for e in range(jac.shape[0]):
            dpf[e] = np.linalg.lstsq(a_mat[e], jtr[e], rcond=None)[0]
    dp = np.zeros((jac.shape[0], n_all))
    dp[:, free] = dpf
    dp[:, 0] = np.clip(dp[:, 0], -0.5 * hw, 0.5 * hw)
    dp[:, 2] = np.clip(dp[:, 2], -1.0, 1.0)
    return dp


def _inverses(jtj):
    """The inverse of every matrix of a stack (NaN where one is singular)."""
    try:
        return np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        out = np.full_like(jtj, np.nan)
        for e in range(jtj.shape[0]):
            with contextlib.suppress(np.linalg.LinAlgError):
                out[e] = np.linalg.inv(jtj[e])
        return out
