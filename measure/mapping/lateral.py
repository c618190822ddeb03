"""Lateral colour: red-minus-blue image radius from the same pictures' colour edges.

The red and blue edges are indexed by the green posterior's predicted positions; each
channel gets its own posterior of (f, α, s_c) with the phases (and the rig's nuisances)
fixed to green's median: the tape does not move between channels, and a common phase
cancels in the difference.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from measure.mapping.forward import Geometry, signed_theta
from measure.mapping.indexing import assign, edge_arrays
from measure.mapping.likelihood import OUTLIER_WIDTH_SQUARES, EdgeLikelihood
from measure.mapping.sampler import run_sampler
from measure.mapping.summary import MappingPosterior, edge_table
from measure.model import radius
from measure.results import estimate
from measure.table import Columns

__all__ = ["add_lateral_color", "importance_draws", "laplace_start", "lateral_color"]


def _geometry(st) -> Geometry:
    """Green's rig: the square scaled by its median scale, the pupil at its median."""
    return Geometry(math.radians(st["square_deg"]) * (1.0 + st.get("square_scale", 0.0)),
                    st["table_radius_mm"], st["pupil_offset_mm"])


def _channel_fit(post: MappingPosterior, sets, *, seed, n_steps, n_burn, max_steps):
    """Posterior of r(θ) for one colour channel with the phases fixed to green's."""
    st = post.setup
    geo = _geometry(st)
    names = list(st["images"])
    ys, sgs, ks, imgs, rows = [], [], [], [], []
    for es in sets:
        name, s, sg, pol, _roll, _ox, _oy = edge_arrays(es, len(rows))
        if name not in names:
            continue
        j = names.index(name)
        x = np.array([post.cameras[j].f_px, post.cameras[j].alpha, st["s_c_px"][j],
                      st["phases_rad"][j]])
        fin = np.isfinite(s) & np.isfinite(sg) & (sg > 0)
        pol_i = np.sign(pol).astype(int)
        pol_i[~fin] = 0
        k, ok = assign(np.where(fin, s, 1e12), pol_i, x, geo,
                        -int(np.ceil(math.pi / geo.square_rad)) - 2,
                        int(np.ceil(math.pi / geo.square_rad)) + 2)
        ok &= fin
        ys.append(s[ok])
        sgs.append(sg[ok])
        ks.append(k[ok])
        imgs.append(np.full(int(ok.sum()), j))
        rows.append((name, str(getattr(es, "channel", "")), s, sg, k, ok, j))
    if not rows or sum(len(v) for v in ys) < 4:
        return None, rows
    y, sig, kk, img = (np.concatenate(v) for v in (ys, sgs, ks, imgs))
    present = sorted(set(img.tolist()))
    remap = {j: n for n, j in enumerate(present)}
    img_c = np.array([remap[j] for j in img])
    fixed = np.array([st["phases_rad"][j] for j in present])
    n_img = len(present)
    f_px0 = post.cameras[0].f_px
    a0 = post.cameras[0].alpha
    th0 = signed_theta(fixed[img_c] + geo.square_rad * kk, geo.table_radius_mm,
                        geo.pupil_offset_mm)
    th1 = signed_theta(fixed[img_c] + geo.square_rad * (kk + 1), geo.table_radius_mm,
                        geo.pupil_offset_mm)
    width = np.maximum(np.abs(np.asarray(radius(th1, f_px0, a0)) - np.asarray(
        radius(th0, f_px0, a0))) * OUTLIER_WIDTH_SQUARES, 1e-3)
    problem = EdgeLikelihood(y, sig, img_c, kk, np.ones(y.size), width, geo, n_img,
                       np.zeros((n_img, 0)), np.zeros(n_img), np.zeros(0), fixed_phases=fixed,
                       centre_prior_px=st.get("centre_prior_px"))
    # start: α from green, λ from a quick profile, then the optimum and its covariance
    grid = np.linspace(-3, 3, 25)
    lp = problem.log_prob(np.column_stack([np.full(grid.size, a0), grid]))
    x0 = np.array([a0, grid[int(np.argmax(lp))]])
    a_sd = max(float(np.diff(post.block["alpha"]["ci68"])[0]) / 2, 1e-4)
    x0, cov = laplace_start(problem, x0, np.diag([a_sd**2 * 4, 0.05]))
    flat, _ess = importance_draws(problem, x0, cov, seed=seed)
    tau, total, conv = 1.0, 0, True          # independent draws: no chain
    if flat is None:                         # the Laplace proposal does not fit: a chain
        flat, tau, total, conv, _acc = run_sampler(problem, x0, cov, seed=seed,
                                                   n_walkers=None, n_burn=n_burn,
                                                   n_steps=n_steps, max_steps=max_steps)
    rng = np.random.default_rng(seed + 7)
    f_px, sc = problem.draw_linear(flat, rng)
    pr, _ = problem.responsibilities(np.median(flat, axis=0))
    sc_med = {j: float(np.median(sc[:, remap[j]])) for j in present}
    return dict(f_mm=f_px * st["pixel_pitch_mm"], alpha=flat[:, 0], converged=conv, tau=tau,
                n_steps=total, used=pr > 0.5, f_px_med=float(np.median(f_px)),
                alpha_med=float(np.median(flat[:, 0])), sc_med=sc_med), rows


IS_PROPOSALS = 2000         # draws from the Laplace proposal (effective ~1700 on s28: more
                            # than the chain's 80 steps × 24 walkers / τ 1.3–1.6)
IS_WIDEN = 1.25             # the proposal's scale over the Laplace covariance's
IS_MIN_ESS = 0.5            # effective-sample fraction below which a chain samples instead
IS_KEEP = 2000              # posterior draws kept (as the chain keeps at most)


def importance_draws(problem: EdgeLikelihood, x0, cov, *, seed: int,
                     n_proposals: int = IS_PROPOSALS, widen: float = IS_WIDEN,
                     n_keep: int = IS_KEEP):
    """Posterior draws by sampling–importance–resampling from the Laplace approximation.

    ``n_proposals`` draws from a Gaussian at the mode ``x0`` with ``widen``² times the
    Laplace covariance ``cov`` (the proposal the chain's independence moves use), weighted
    by posterior over proposal density (one vectorised ``log_prob`` call), then ``n_keep``
    of them by systematic resampling: draws of the posterior itself, not of its
    approximation (self-normalised importance sampling). Where the weights are too uneven
    (an effective sample under ``IS_MIN_ESS`` of the proposals: the posterior is not close
    to Gaussian), returns None, and the caller samples with a chain.

    Returns
    -------
    (draws (n_keep, P) or None, effective-sample fraction)
    """
    x0 = np.asarray(x0, float)
    try:
        chol = np.linalg.cholesky(np.asarray(cov, float)) * widen
    except np.linalg.LinAlgError:
        return None, 0.0
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n_proposals, x0.size))
    x = x0 + z @ chol.T
    log_w = problem.log_prob(x) + 0.5 * np.einsum("ij,ij->i", z, z)
    log_w = np.where(np.isfinite(log_w), log_w, -np.inf)
    if not np.isfinite(log_w.max(initial=-np.inf)):
        return None, 0.0
    w = np.exp(log_w - log_w.max())
    ess = float(w.sum() ** 2 / np.sum(w * w)) / n_proposals
    if ess < IS_MIN_ESS:
        return None, ess
    cdf = np.cumsum(w / w.sum())
    picks = np.searchsorted(cdf, (rng.random() + np.arange(n_keep)) / n_keep)
    return x[np.minimum(picks, n_proposals - 1)], ess


def laplace_start(problem: EdgeLikelihood, x0, cov0, n_iter: int = 4):
    """The log-posterior's mode near ``x0`` and its Laplace covariance (−H⁻¹).

    Newton steps on a central-difference gradient and Hessian, every stencil point of a
    step in one vectorised ``log_prob`` call (1 + 2P + 2P(P − 1) points, steps of a
    quarter of the current standard deviations). Returns ``(x0, cov0)`` unchanged where
    the curvature is not that of a maximum (the sampler's burn-in then adapts as before).
    """
    x, cov = np.asarray(x0, float), np.asarray(cov0, float)
    n = x.size
    eye = np.eye(n)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    for _ in range(n_iter):
        h = 0.25 * np.sqrt(np.diag(cov))
        pts = [x] + [x + s * h[i] * eye[i] for i in range(n) for s in (1, -1)]
        pts += [x + si * h[i] * eye[i] + sj * h[j] * eye[j] for i, j in pairs
                for si, sj in ((1, 1), (-1, -1), (1, -1), (-1, 1))]
        v = problem.log_prob(np.array(pts))
        if not np.all(np.isfinite(v)):
            return np.asarray(x0, float), np.asarray(cov0, float)
        grad = np.array([(v[1 + 2 * i] - v[2 + 2 * i]) / (2 * h[i]) for i in range(n)])
        hess = np.diag([(v[1 + 2 * i] - 2 * v[0] + v[2 + 2 * i]) / h[i] ** 2
                        for i in range(n)])
        for m, (i, j) in enumerate(pairs):
            q = v[1 + 2 * n + 4 * m: 5 + 2 * n + 4 * m]
            hess[i, j] = hess[j, i] = (q[0] + q[1] - q[2] - q[3]) / (4 * h[i] * h[j])
        try:
            cov_new = np.linalg.inv(-hess)
            np.linalg.cholesky(cov_new)
        except np.linalg.LinAlgError:
            return np.asarray(x0, float), np.asarray(cov0, float)
        step = cov_new @ grad
        x, cov = x + np.clip(step, -4 * h, 4 * h), cov_new
    return x, 0.5 * (cov + cov.T)


def _lateral(post, red_sets, blue_sets, *, angles_deg, seed, n_steps, n_burn, max_steps):
    notes: list[str] = []
    fits = {}
    tables = []
    for ch, sets, sd in (("red", red_sets, seed + 101), ("blue", blue_sets, seed + 202)):
        fit, rows = _channel_fit(post, list(sets), seed=sd, n_steps=n_steps, n_burn=n_burn,
                                 max_steps=max_steps)
        fits[ch] = fit
        if fit is None:
            notes.append(f"lateral colour: too few {ch} edges could be indexed")
        elif not fit["converged"]:
            notes.append(f"lateral colour: the {ch} posterior did not converge "
                         f"(tau {fit['tau']:.1f}, {fit['n_steps']} steps)")
        used_iter = iter(fit["used"]) if fit is not None else iter(())
        st = post.setup
        sq = _geometry(st).square_rad
        for name, chan, s, sg, k, ok, j in rows:
            pan = st["rotations_deg"][st["images"].index(name)] if st["rotations_deg"] else None
            for e in range(s.size):
                row = {"image": name, "channel": chan or ch, "s_px": float(s[e]),
                       "sigma_px": float(sg[e]), "k": np.nan, "azimuth_deg": np.nan,
                       "theta_deg": np.nan, "r_px": np.nan, "residual_px": np.nan,
                       "used": False}
                if ok[e]:
                    phi = st["phases_rad"][j] + sq * int(k[e])
                    th = float(signed_theta(phi, st["table_radius_mm"], st["pupil_offset_mm"]))
                    row.update(k=int(k[e]), used=bool(next(used_iter, False)),
                               azimuth_deg=math.degrees(phi) + (pan or 0.0),
                               theta_deg=abs(math.degrees(th)))
                    if fit is not None and j in fit["sc_med"]:
                        s_c = fit["sc_med"][j]
                        pred = s_c - float(radius(th, fit["f_px_med"], fit["alpha_med"]))
                        row.update(r_px=abs(float(s[e]) - s_c), residual_px=float(s[e]) - pred)
                tables.append(row)
    out = {f"{a:g}": None for a in angles_deg}
    if fits.get("red") is not None and fits.get("blue") is not None:
        rng = np.random.default_rng(seed + 303)
        red, blue = fits["red"], fits["blue"]
        n = min(red["alpha"].size, blue["alpha"].size)
        ir = rng.permutation(red["alpha"].size)[:n]
        ib = rng.permutation(blue["alpha"].size)[:n]
        reach = post.setup["reach_cmp_deg"]
        tol = post.setup["reach_tol_deg"]
        for a in angles_deg:
            if reach < a - tol:
                continue
            th = math.radians(a)
            dr = (np.asarray(radius(th, red["f_mm"][ir], red["alpha"][ir]))
                  - np.asarray(radius(th, blue["f_mm"][ib], blue["alpha"][ib])))
            out[f"{a:g}"] = estimate(dr)
    return out, notes, edge_table(tables)


def lateral_color(green: MappingPosterior, red_sets: Sequence[Any], blue_sets: Sequence[Any],
                  *, angles_deg: Sequence[float] = (80.0, 88.0, 90.0), seed: int = 0,
                  n_steps: int = 80, n_burn: int = 60,
                  max_steps: int = 4000) -> dict[str, dict | None]:
    """Red-minus-blue image radius (mm) at field angles, from the same images' colour edges.

    The red and blue edges are indexed by the green posterior's predicted positions, and
    each channel gets its own posterior of (f, α, s_c) with the phases fixed to green's
    median (the tape does not move between channels, and a common phase cancels in the
    difference). Returns ``{"80": E, "88": E, "90": E}``; None where the measured field
    does not reach the angle (as for compression_90.square) or a channel has too few edges.
    """
    out, _notes, _tab = _lateral(green, red_sets, blue_sets, angles_deg=angles_deg, seed=seed,
                                 n_steps=n_steps, n_burn=n_burn, max_steps=max_steps)
    return out


def add_lateral_color(post: MappingPosterior, red_sets, blue_sets, *, angles_deg, seed,
                      n_steps, n_burn, max_steps) -> MappingPosterior:
    """``post`` with ``lateral_color_mm`` filled and the colour edges added to its table."""
    lc, lc_notes, lc_edges = _lateral(post, red_sets, blue_sets, angles_deg=angles_deg,
                                      seed=seed, n_steps=n_steps, n_burn=n_burn,
                                      max_steps=max_steps)
    block = dict(post.block)
    block["lateral_color_mm"] = lc
    edges = Columns.concat([post.edge_columns, lc_edges])
    return dataclasses.replace(post, edge_columns=edges, block=block,
                               notes=tuple(post.notes) + tuple(lc_notes))
