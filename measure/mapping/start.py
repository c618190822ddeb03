"""The sampler's start: a joint robust least-squares fit of every image's edges.

One Gauss–Newton (trust-region) fit of (f, α, the phases, the rig's nuisances, the
centres) over all indexed edges, with edges beyond 6 robust σ set aside and refitted
(three rounds at most); the Jacobian at the optimum gives the covariance that seeds the
sampler's proposal, and the residual scale the start of the noise scale λ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from measure.mapping.forward import ALPHA_BOUNDS, Geometry, signed_theta
from measure.mapping.indexing import PhaseLayout
from measure.mapping.likelihood import OUTLIER_WIDTH_SQUARES, WALK_BOUND_RADII, Nuisances
from measure.model import radius
from measure.numerics import least_squares

__all__ = ["Start", "least_squares_start", "rig_values", "stray_widths", "walk_evidence"]


@dataclass(frozen=True)
class Start:
    """The least-squares optimum.

    Attributes
    ----------
    v : ndarray
        (f_px, α, phases…, nuisances…, s_c…) at the optimum.
    x0 : ndarray
        The sampled vector at the optimum: α, phases, nuisances, log λ.
    cov : ndarray
        Its covariance (Jacobian-based; prior-width where the data do not bound it).
    kept : ndarray of bool
        Edges within 6 robust σ of the fit.
    """

    v: np.ndarray
    x0: np.ndarray
    cov: np.ndarray
    kept: np.ndarray


def rig_values(v, lay: PhaseLayout, nuis: Nuisances, geo: Geometry):
    """(d, w, square) of the vector v = (f_px, α, phases, nuisances, s_c): the pupil offset
    (mm), its walk (mm, 0 without one) and the square (rad)."""
    j = 2 + lay.n_phase
    d, walk, sq = geo.pupil_offset_mm, 0.0, geo.square_rad
    if nuis.pupil_prior_mm is not None:
        d, j = v[j], j + 1
    if nuis.walk_prior_mm is not None:
        walk, j = v[j], j + 1
    if nuis.scale_sd is not None:
        sq = sq * (1.0 + v[j])
    return d, walk, sq


def _pred_all(v, data, lay: PhaseLayout, nuis: Nuisances, geo: Geometry):
    _y, _sig, kk, img = data
    n_phase, n_nu = lay.n_phase, len(nuis.names)
    f_px, alpha = v[0], v[1]
    ph = lay.phase_map @ v[2:2 + n_phase] + lay.phase_off
    d, walk, sq = rig_values(v, lay, nuis, geo)
    sc = v[2 + n_phase + n_nu:]
    th = signed_theta(ph[img] + sq * kk, geo.table_radius_mm, d, walk)
    return sc[img] - np.asarray(radius(th, f_px, alpha))


def _prior_residuals(v, lay: PhaseLayout, nuis: Nuisances, centre_prior_px, lam):
    j = 2 + lay.n_phase
    out = []
    if nuis.pupil_prior_mm is not None:
        c, sd = nuis.pupil_prior_mm
        out.append((v[j] - c) / sd * lam)
        j += 1
    if nuis.walk_prior_mm is not None:
        c, sd = nuis.walk_prior_mm
        out.append((v[j] - c) / sd * lam)
        j += 1
    if nuis.scale_sd is not None:
        out.append(v[j] / nuis.scale_sd * lam)
        j += 1
    r = [np.array(out)] if out else []
    if centre_prior_px:              # the centre prior, in units of the edge noise
        r.append(v[j:] / centre_prior_px * lam)
    return r


def _bounds(f0, a0, lay: PhaseLayout, nuis: Nuisances, geo: Geometry, n_img: int,
            s_c0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v0, lo, hi = [f0, a0, *lay.centre], [1e-9, ALPHA_BOUNDS[0] + 1e-6], [
        np.inf, ALPHA_BOUNDS[1] - 1e-6]
    lo += list(lay.centre - geo.square_rad)
    hi += list(lay.centre + geo.square_rad)
    if nuis.pupil_prior_mm is not None:
        v0.append(nuis.pupil_prior_mm[0])
        lo.append(-0.5 * geo.table_radius_mm)
        hi.append(0.5 * geo.table_radius_mm)
    if nuis.walk_prior_mm is not None:
        v0.append(nuis.walk_prior_mm[0])
        lo.append(-WALK_BOUND_RADII * geo.table_radius_mm)
        hi.append(WALK_BOUND_RADII * geo.table_radius_mm)
    if nuis.scale_sd is not None:
        v0.append(0.0)
        lo.append(-0.2)
        hi.append(0.2)
    v0 += list(s_c0)
    lo += [-np.inf] * n_img
    hi += [np.inf] * n_img
    lo, hi = np.array(lo, float), np.array(hi, float)
    return np.clip(np.array(v0, float), lo + 1e-12, hi - 1e-12), lo, hi


def least_squares_start(per, data, lay: PhaseLayout, nuis: Nuisances, geo: Geometry, *,
                        centre_prior_px: float | None) -> Start:
    """The robust joint least-squares optimum and its covariance (see the module)."""
    y, sig = data[0], data[1]
    n_img, n_phase, n_nu = len(per), lay.n_phase, len(nuis.names)
    f_start = float(np.median([p["x"][0] for p in per]))
    a_start = float(np.median([p["x"][1] for p in per]))
    v0, lo, hi = _bounds(f_start, a_start, lay, nuis, geo, n_img, [p["x"][2] for p in per])
    w_ok = np.ones(y.size, bool)
    lam_start = 1.0
    for _ in range(3):
        def res(v, w_ok=w_ok, lam_start=lam_start):
            r = ((y - _pred_all(v, data, lay, nuis, geo)) / sig)[w_ok]
            return np.concatenate([r, *_prior_residuals(v, lay, nuis, centre_prior_px,
                                                         lam_start)])
        sol = least_squares(res, v0, bounds=(lo, hi), x_scale="jac", max_nfev=300)
        v0 = sol.x
        z = (y - _pred_all(v0, data, lay, nuis, geo)) / sig
        scale = max(1.4826 * float(np.median(np.abs(z[w_ok]))), 1e-3)
        new_ok = np.abs(z) < 6 * scale
        lam_start = scale
        if new_ok.sum() < 3 or np.array_equal(new_ok, w_ok):
            break
        w_ok = new_ok
    n_used = int(w_ok.sum())
    dof = max(n_used - (2 + n_phase + n_img), 1)
    lam_hat = float(np.sqrt(np.sum(z[w_ok] ** 2) / dof))
    lam_hat = float(np.clip(lam_hat, math.exp(-8), math.exp(8)))
    jac = sol.jac
    try:
        cov_v = np.linalg.pinv(jac.T @ jac) * lam_hat**2
    except np.linalg.LinAlgError:
        cov_v = np.full((v0.size, v0.size), np.nan)
    sel = [1, *range(2, 2 + n_phase + n_nu)]
    p = 2 + n_phase + n_nu
    cov_nl = np.full((p, p), 0.0)
    cov_nl[: p - 1, : p - 1] = cov_v[np.ix_(sel, sel)]
    cov_nl[-1, -1] = 1.0 / (2 * max(dof, 1))
    nu_sd = ([nuis.pupil_prior_mm[1]] if nuis.pupil_prior_mm is not None else []) + (
        [nuis.walk_prior_mm[1]] if nuis.walk_prior_mm is not None else []) + (
        [nuis.scale_sd] if nuis.scale_sd is not None else [])
    prior_sd = np.array([0.3] + [geo.square_rad / 2] * n_phase + nu_sd + [0.5])
    d = np.sqrt(np.clip(np.diag(cov_nl), 0, None))
    bad = ~np.isfinite(d) | (d <= 0) | (d > prior_sd)
    if bad.any():
        cov_nl = np.diag(np.where(bad, prior_sd, d) ** 2)
    x0 = np.concatenate([[v0[1]], v0[2:2 + n_phase + n_nu], [math.log(lam_hat)]])
    return Start(v=v0, x0=x0, cov=cov_nl, kept=w_ok)


def stray_widths(start: Start, data, lay: PhaseLayout, nuis: Nuisances, geo: Geometry):
    """±0.3 of the local square width (px) at every edge: the stray-edge density's support."""
    v0, kk, img = start.v, data[2], data[3]
    n_phase = lay.n_phase
    d, walk, sq = rig_values(v0, lay, nuis, geo)
    f_px0 = v0[0]
    ph0 = (lay.phase_map @ v0[2:2 + n_phase] + lay.phase_off)[img] + sq * kk
    th0 = signed_theta(ph0, geo.table_radius_mm, d, walk)
    th1 = signed_theta(ph0 + sq, geo.table_radius_mm, d, walk)
    width = np.abs(np.asarray(radius(th1, f_px0, v0[1])) - np.asarray(radius(th0, f_px0, v0[1])))
    return np.maximum(width * OUTLIER_WIDTH_SQUARES, 1e-3)


def _laplace(start: Start, data, lay: PhaseLayout, nuis: Nuisances, geo: Geometry, *,
             kept, lam: float, centre_prior_px: float | None) -> dict:
    """The Laplace log-evidence of one model at its optimum, the edges ``kept`` and the
    noise scale ``lam`` held fixed (the flat priors of f, α, the phases, common to the
    models compared, are left out; the Gaussian priors are normalised)."""
    y, sig = data[0], data[1]
    n_img = int(np.max(data[3])) + 1
    _v0, lo, hi = _bounds(start.v[0], start.v[1], lay, nuis, geo, n_img, start.v[-n_img:])

    def res(v):
        r = ((y - _pred_all(v, data, lay, nuis, geo)) / (sig * lam))[kept]
        return np.concatenate([r, *_prior_residuals(v, lay, nuis, centre_prior_px, 1.0)])

    v_start = np.clip(start.v, lo + 1e-12, hi - 1e-12)
    sol = least_squares(res, v_start, bounds=(lo, hi), x_scale="jac", max_nfev=200)
    r = sol.fun
    h = sol.jac.T @ sol.jac
    _sign, logdet = np.linalg.slogdet(h)
    prior_sd = [sd for sd in ((nuis.pupil_prior_mm or (0, None))[1],
                              (nuis.walk_prior_mm or (0, None))[1], nuis.scale_sd) if sd]
    prior_sd += [centre_prior_px] * n_img if centre_prior_px else []
    log_norm = -float(np.sum(np.log(prior_sd))) - 0.5 * len(prior_sd) * math.log(2 * math.pi)
    chi2 = float(np.sum(r[: int(np.sum(kept))] ** 2))
    log_z = (-0.5 * float(r @ r) + log_norm + 0.5 * sol.x.size * math.log(2 * math.pi)
             - 0.5 * float(logdet))
    return dict(v=sol.x, log_z=log_z, chi2=chi2, cov=np.linalg.pinv(h))


def walk_evidence(without: Start, with_walk: Start, data, lay: PhaseLayout,
                  nuis_without: Nuisances, nuis_with: Nuisances, geo: Geometry, *,
                  centre_prior_px: float | None, systematic_mm: float = 0.0) -> dict:
    """Does the pupil's walk earn its place? The Laplace (Gauss–Newton) evidence of the
    model with the walk against the one without, on the same edges and noise scale.

    Both models are refitted on the edges the walk-free start kept, with its noise scale
    λ̂; ln B = ln Z_walk − ln Z_none, each ln Z = −½·χ²_penalised + ln(normalised priors)
    + ½·p·ln 2π − ½·ln det(JᵀJ). For a nested term with a Gaussian prior N(0, σ²) this is
    the Savage–Dickey ratio ½·(ŵ/s)² − ln(σ/s) to the Laplace accuracy (s: ŵ's posterior
    sd): the term must lower χ² by more than its Occam factor 2·ln(σ/s).

    The edges of real pictures carry biases their noise does not state, and a smooth
    term such as the walk takes them up (rendered pictures with no walk give ŵ of −0.4 to
    −1.4 mm at a stated sd of 0.3 mm: the rim's last edges). With ``systematic_mm`` = u
    the decision uses the same ratio for an estimate that carries it: the data's own
    estimate ŵ_d ± s_d (the prior taken out of the Laplace posterior) then has variance
    v = s_d² + u², and ln B_u = ln N(ŵ_d; 0, σ² + v) − ln N(ŵ_d; 0, v) (= the Laplace ln B
    at u = 0 in the linear case).

    Returns
    -------
    dict
        ``log_bayes_factor`` (the Laplace ln B, u = 0), ``log_bayes_factor_typeb`` (ln B_u,
        the one the decision uses), ``chi2_drop`` (χ² without minus with, in units of λ̂σ),
        ``walk_mm`` and ``walk_sd_mm`` (the Laplace optimum and sd), ``z`` (= walk/sd),
        ``occam`` (ln(σ/s)), ``systematic_mm`` (u), ``noise_scale`` (λ̂), ``edges``.
    """
    kept = without.kept
    lam = float(math.exp(without.x0[-1]))
    kw = dict(kept=kept, lam=lam, centre_prior_px=centre_prior_px)
    m0 = _laplace(without, data, lay, nuis_without, geo, **kw)
    m1 = _laplace(with_walk, data, lay, nuis_with, geo, **kw)
    i_w = 2 + lay.n_phase + (nuis_with.pupil_prior_mm is not None)
    w, sd = float(m1["v"][i_w]), float(math.sqrt(max(m1["cov"][i_w, i_w], 1e-30)))
    sigma = float(nuis_with.walk_prior_mm[1])
    return dict(log_bayes_factor=m1["log_z"] - m0["log_z"],
                log_bayes_factor_typeb=_typeb_log_bayes(w, sd, sigma, systematic_mm),
                chi2_drop=m0["chi2"] - m1["chi2"], walk_mm=w, walk_sd_mm=sd, z=w / sd,
                occam=math.log(sigma / sd), systematic_mm=float(systematic_mm),
                noise_scale=lam, edges=int(np.sum(kept)))


def _typeb_log_bayes(w: float, sd: float, sigma: float, u: float) -> float:
    """ln N(ŵ_d; 0, σ² + v) − ln N(ŵ_d; 0, v), v = s_d² + u²: the Savage–Dickey ratio of
    a walk whose data estimate ŵ_d ± s_d (the posterior ŵ ± sd with the prior N(0, σ²)
    taken out) carries the Type-B term u.

    Examples
    --------
    >>> round(_typeb_log_bayes(0.0, 0.5, 5.0, 0.0), 3)     # no walk seen: ln(s/σ) < 0
    -2.303
    """
    prec_d = max(1.0 / sd**2 - 1.0 / sigma**2, 1e-12)
    s_d2 = 1.0 / prec_d
    w_d = w * (sigma**2 + s_d2) / sigma**2
    v = s_d2 + u**2
    return float(-0.5 * w_d**2 / (sigma**2 + v) - 0.5 * math.log(sigma**2 + v)
                 + 0.5 * w_d**2 / v + 0.5 * math.log(v))
