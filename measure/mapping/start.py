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
from scipy import optimize

from measure.mapping.forward import ALPHA_BOUNDS, Geometry, signed_theta
from measure.mapping.indexing import PhaseLayout
from measure.mapping.likelihood import OUTLIER_WIDTH_SQUARES, Nuisances
from measure.model import radius

__all__ = ["Start", "least_squares_start", "stray_widths"]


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


def _pred_all(v, data, lay: PhaseLayout, nuis: Nuisances, geo: Geometry):
    _y, _sig, kk, img = data
    n_phase, n_nu = lay.n_phase, len(nuis.names)
    f_px, alpha = v[0], v[1]
    ph = lay.phase_map @ v[2:2 + n_phase] + lay.phase_off
    j = 2 + n_phase
    d = geo.pupil_offset_mm
    if nuis.pupil_prior_mm is not None:
        d, j = v[j], j + 1
    sq = geo.square_rad
    if nuis.scale_sd is not None:
        sq = sq * (1.0 + v[j])
    sc = v[2 + n_phase + n_nu:]
    th = signed_theta(ph[img] + sq * kk, geo.table_radius_mm, d)
    return sc[img] - np.asarray(radius(th, f_px, alpha))


def _prior_residuals(v, lay: PhaseLayout, nuis: Nuisances, centre_prior_px, lam):
    j = 2 + lay.n_phase
    out = []
    if nuis.pupil_prior_mm is not None:
        c, sd = nuis.pupil_prior_mm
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
        sol = optimize.least_squares(res, v0, bounds=(lo, hi), x_scale="jac", max_nfev=300)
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
    j = 2 + n_phase
    d = geo.pupil_offset_mm
    if nuis.pupil_prior_mm is not None:
        d, j = v0[j], j + 1
    sq = geo.square_rad * (1.0 + v0[j]) if nuis.scale_sd is not None else geo.square_rad
    f_px0 = v0[0]
    ph0 = (lay.phase_map @ v0[2:2 + n_phase] + lay.phase_off)[img] + sq * kk
    th0 = signed_theta(ph0, geo.table_radius_mm, d)
    th1 = signed_theta(ph0 + sq, geo.table_radius_mm, d)
    width = np.abs(np.asarray(radius(th1, f_px0, v0[1])) - np.asarray(radius(th0, f_px0, v0[1])))
    return np.maximum(width * OUTLIER_WIDTH_SQUARES, 1e-3)
