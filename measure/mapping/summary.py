"""The posterior's summary: draws of every parameter, the edges table, the results block.

From the sampler's flat chain: (f, s_c) drawn from their exact conditional, the Type-B
terms convolved in, the edges' labels, angles and residuals at the posterior median
(``edges.csv``), the quality gate (a mis-indexed tape leaves residuals of a good part of a
square), the derived quantities (compression at 90°, c = f/α) and the ``mapping`` block of
results.json.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from measure.errors import StageError
from measure.mapping.forward import Geometry, signed_theta
from measure.mapping.likelihood import EdgeLikelihood
from measure.model import CameraModel, max_theta, radius, radius_derivative, theta_from_radius
from measure.results import estimate
from measure.table import Columns

__all__ = ["EDGE_COLUMNS", "MAX_RMS_SQUARES", "Draws", "MappingPosterior", "derived",
           "draw_samples", "edge_table", "edges_table", "quality_gate", "results_block"]

MAX_RMS_SQUARES = 0.1   # edge residual rms above this fraction of a square: mis-indexed
EDGE_COLUMNS = ["k", "azimuth_deg", "theta_deg", "r_px", "sigma_px", "residual_px", "used",
                "image", "channel", "s_px"]




# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class MappingPosterior:
    """The posterior of the radial mapping from checker-tape edges.

    Attributes
    ----------
    param_names : tuple of str
        Column names of ``samples``: ``f_mm``, ``alpha``, ``noise_scale``, the phases
        (``phi0_rad`` and/or ``phase_rad[i]``: relative azimuth of edge k = 0 in image i),
        then ``s_c_px[i]`` (image centre along the tape line of image i).
    samples : ndarray, shape (n, p)
        Posterior draws.
    converged : bool
        True when the production chain is ≥ 50 autocorrelation times long.
    tau : float
        Largest integrated autocorrelation time of the sampled parameters, steps.
    n_steps : int
        Length of the production chain, steps (after burn-in).
    cameras : tuple of CameraModel
        One per image: posterior-median centre, the EdgeSet's roll, f_px, α.
    edge_columns : measure.table.Columns
        One row per input edge: the contract's ``edges.csv`` columns (k, azimuth_deg,
        theta_deg, r_px, sigma_px, residual_px, used) plus image, channel, s_px; ``k`` is
        NaN where the edge was not indexed. The same table as a DataFrame is
        :attr:`edges` (made on first use: a run never imports pandas).
    block : dict
        The ``mapping`` dict of results.json (CONTRACT.md) plus lateral_color_mm,
        reach_deg, converged, tau, n_steps, images (centre/roll/phase per image).
    notes : tuple of str
        Human-readable remarks (convergence, degenerate inputs, dropped edges).
    setup : dict
        The fit's inputs and options (geometry, pans, labels), for provenance and for
        :func:`lateral_color`.
    """

    param_names: tuple[str, ...]
    samples: np.ndarray
    converged: bool
    tau: float
    n_steps: int
    cameras: tuple[CameraModel, ...]
    edge_columns: Columns
    block: dict[str, Any]
    notes: tuple[str, ...] = ()
    setup: dict[str, Any] = field(default_factory=dict, repr=False)

    def column(self, name: str) -> np.ndarray:
        """Samples of one parameter by name, shape (n,)."""
        return self.samples[:, self.param_names.index(name)]

    @functools.cached_property
    def edges(self):
        """:attr:`edge_columns` as a pandas DataFrame (``k`` as ``Int64``)."""
        return self.edge_columns.to_frame()

    def __getstate__(self):  # pickled without the DataFrame (a cache entry needs no pandas)
        return {k: v for k, v in self.__dict__.items() if k != "edges"}




@dataclass(frozen=True)
class Draws:
    """Posterior draws of the named quantities (one row per draw)."""

    flat: np.ndarray          # the sampled vector (α, phases, nuisances, log λ)
    f_px: np.ndarray
    alpha: np.ndarray
    s_c_px: np.ndarray        # (n, n_img)
    noise_scale: np.ndarray
    f_mm: np.ndarray
    samples: np.ndarray
    names: tuple[str, ...]


def draw_samples(problem: EdgeLikelihood, flat, *, seed: int, systematic, pixel_pitch_mm,
                 phase_names) -> Draws:
    """(f, s_c) drawn from their conditional given each row; Type-B terms convolved in."""
    rng = np.random.default_rng(seed + 1)
    f_px_s, sc_s = problem.draw_linear(flat, rng)
    alpha_s = flat[:, 0]
    u_f, u_a = (float(x) for x in systematic[:2])
    if u_f > 0 or u_a > 0:  # the Type-B terms, independent of the noise (docs/method.md)
        srng = np.random.default_rng(seed + 7)
        f_px_s = f_px_s * (1.0 + u_f * srng.standard_normal(f_px_s.size))
        alpha_s = alpha_s + u_a * srng.standard_normal(alpha_s.size)
    lam_s = np.exp(flat[:, -1])
    f_mm_s = f_px_s * pixel_pitch_mm
    n_phase, n_img = problem.n_phase, problem.n_img
    names = ["f_mm", "alpha", "noise_scale", *phase_names, *problem.nuis.names] + [
        f"s_c_px[{j}]" for j in range(n_img)]
    samples = np.column_stack([f_mm_s, alpha_s, lam_s, flat[:, 1:-1], sc_s])
    assert samples.shape[1] == len(names) and flat.shape[1] == 2 + n_phase + len(
        problem.nuis.names)
    return Draws(flat, f_px_s, alpha_s, sc_s, lam_s, f_mm_s, samples, tuple(names))


def convolve_scale(dr: Draws, sd: float, *, seed: int) -> tuple[Draws, np.ndarray]:
    """Marginalise the squares' scale s where the pictures cannot measure it (no two known
    pans): the mapping family maps (f, α) → (f, α)·(1 + s) exactly for a pupil at the
    centre (to O(s·d/R) otherwise), so the draws are divided by 1 + s, s ~ N(0, sd²)."""
    s = sd * np.random.default_rng(seed + 13).standard_normal(dr.alpha.size)
    g = 1.0 / (1.0 + s)
    samples = dr.samples.copy()
    samples[:, 0] *= g
    samples[:, 1] *= g
    return dataclasses.replace(dr, f_px=dr.f_px * g, alpha=dr.alpha * g, f_mm=dr.f_mm * g,
                               samples=samples), s


def convolve_pupil_systematic(dr: Draws, i_d: int, u_mm: float, *, seed: int,
                              name: str = "pupil_offset_mm", carry: int | None = None) -> Draws:
    """A Type-B term of the pupil offset (what the edges of real pictures carry beyond
    their noise, e.g. the stop's blur on the rim's last squares), convolved into the draws
    of d and carried into α and f along their posterior regression on d.

    The same for the walk (``i_d`` its column, ``name`` "pupil_walk_mm"), whose bias moves
    the offset too: ``carry`` is then the offset's column, moved along its regression."""
    d = dr.flat[:, i_d]
    var = float(np.var(d))
    if not (u_mm > 0 and var > 0):
        return dr
    delta = u_mm * np.random.default_rng(seed + 17).standard_normal(d.size)
    b_a = float(np.cov(dr.alpha, d)[0, 1]) / var
    b_f = float(np.cov(np.log(dr.f_px), d)[0, 1]) / var
    flat = dr.flat.copy()
    if carry is not None:
        flat[:, carry] += float(np.cov(dr.flat[:, carry], d)[0, 1]) / var * delta
    flat[:, i_d] += delta
    g = np.exp(b_f * delta)
    alpha = dr.alpha + b_a * delta
    samples = dr.samples.copy()
    samples[:, 0] *= g
    samples[:, 1] = alpha
    samples[:, list(dr.names).index(name)] = flat[:, i_d]
    if carry is not None:
        samples[:, 2 + carry] = flat[:, carry]   # (flat column j is samples column 2 + j)
    return dataclasses.replace(dr, flat=flat, f_px=dr.f_px * g, alpha=alpha, f_mm=dr.f_mm * g,
                               samples=samples)


def _medians(problem: EdgeLikelihood, dr: Draws) -> dict[str, Any]:
    x_med = np.median(dr.flat, axis=0)
    d = (problem.geo.pupil_offset_mm if problem.i_d is None else float(x_med[problem.i_d]))
    sq = problem.geo.square_rad * (1.0 + (0.0 if problem.i_s is None
                                          else float(x_med[problem.i_s])))
    w = 0.0 if problem.i_w is None else float(x_med[problem.i_w])
    return dict(x=x_med, f=float(np.median(dr.f_px)), a=float(np.median(dr.alpha)),
                sc=np.median(dr.s_c_px, axis=0), ph=problem.phases(x_med[None])[0], d=d, sq=sq,
                w=w)


def edges_table(per, problem: EdgeLikelihood, dr: Draws, kept):
    """Cameras, the per-image block, the edges table and the used mask at the median."""
    m = _medians(problem, dr)
    pr, _sol = problem.responsibilities(m["x"])
    used = (pr > 0.5) & kept
    f_med, a_med, sc_med, ph_med = m["f"], m["a"], m["sc"], m["ph"]
    R = problem.geo.table_radius_mm
    rows, cameras, images_block = [], [], []
    used_iter = iter(used)
    for j, p in enumerate(per):
        s_all, ok = p["s"], p["ok"]
        cam = CameraModel(centre_x_px=p["ox"] + sc_med[j] * math.cos(p["roll"]),
                          centre_y_px=p["oy"] + sc_med[j] * math.sin(p["roll"]),
                          roll_rad=p["roll"], f_px=f_med, alpha=a_med)
        cameras.append(cam)
        cx_s = p["ox"] + dr.s_c_px[:, j] * math.cos(p["roll"])
        cy_s = p["oy"] + dr.s_c_px[:, j] * math.sin(p["roll"])
        pan_est = (None if p["pan"] is None else float(p["pan"]))
        images_block.append({"image": p["name"], "centre_x_px": estimate(cx_s),
                             "centre_y_px": estimate(cy_s), "roll_deg": math.degrees(p["roll"]),
                             "phase_deg": math.degrees(float(ph_med[j])), "pan_deg": pan_est})
        for e in range(s_all.size):
            row = {"image": p["name"], "channel": p["channel"], "s_px": float(s_all[e]),
                   "sigma_px": float(p["sg"][e]), "k": np.nan, "azimuth_deg": np.nan,
                   "theta_deg": np.nan, "r_px": np.nan, "residual_px": np.nan, "used": False}
            if ok[e]:
                phi = ph_med[j] + m["sq"] * p["k"][e]
                th = float(signed_theta(phi, R, m["d"], m["w"]))
                s_pred = sc_med[j] - float(radius(th, f_med, a_med))
                az = phi + (math.radians(p["pan"]) if p["pan"] is not None else 0.0)
                row.update(k=int(p["k"][e]), azimuth_deg=math.degrees(az),
                           theta_deg=abs(math.degrees(th)), r_px=abs(s_all[e] - sc_med[j]),
                           residual_px=float(s_all[e] - s_pred), used=bool(next(used_iter)))
            rows.append(row)
    return cameras, images_block, edge_table(rows), used, m


def edge_table(rows: list[dict]) -> Columns:
    """The edges table (:data:`EDGE_COLUMNS`, in order) from one dict per edge (``k`` NaN
    where not indexed)."""
    data = {c: [r[c] for r in rows] for c in EDGE_COLUMNS}
    kinds = {"used": bool, "image": str, "channel": str}
    return Columns({c: np.array(v, dtype=kinds.get(c, float)) for c, v in data.items()},
                   integer={"k"})


def quality_gate(per, edges: Columns, f_med: float, geo: Geometry, n_used: int) -> float:
    """The used edges' rms residual (px); raises StageError where it shows a mis-indexed
    tape (residuals of a good part of a square; real edge noise is hundredths of a px)."""
    res_used = np.asarray(edges["residual_px"], float)[np.asarray(edges["used"], bool)]
    rms = float(np.sqrt(np.mean(res_used**2))) if res_used.size else 0.0
    square_px = abs(f_med) * geo.square_rad
    if rms > MAX_RMS_SQUARES * square_px or not np.isfinite(rms):
        names_txt = ", ".join(p["name"] for p in per)
        raise StageError(f"{names_txt}: the tape's edges do not fit the mapping model (rms "
                         f"residual {rms:.2f} px where a square is {square_px:.1f} px, "
                         f"{n_used} edges used): the squares could not be indexed "
                         "reliably")
    return rms


def field_reach(edges, sc_med, f_med, a_med, picture_extent_px, field_reach_deg, sq):
    """(reach of the indexed edges, the picture's reach used for 90° values, tolerance)."""
    th_idx = np.asarray(edges["theta_deg"], float)
    reach_deg = float(np.nanmax(th_idx)) if np.isfinite(th_idx).any() else 0.0
    # the last edge found is usually inside the field stop by up to a square: a value
    # is given when the used edges come within one square of the angle
    if field_reach_deg is None and picture_extent_px is not None:
        ends = []
        for j, ext in enumerate(picture_extent_px):
            if ext is None or j >= len(sc_med):
                continue
            lo, hi = ext
            r_end = max(sc_med[j] - lo, hi - sc_med[j])
            th_end = float(theta_from_radius(r_end, f_med, a_med))
            ends.append(math.degrees(th_end) if math.isfinite(th_end)
                        else math.degrees(max_theta(a_med)))
        if ends:
            field_reach_deg = max(ends)
    # (a picture whose stop is at the angle itself reaches it: 0.1° for the rim's blur)
    reach_tol = math.degrees(sq) if field_reach_deg is None else 0.1
    reach_cmp = reach_deg if field_reach_deg is None else float(field_reach_deg)
    return reach_deg, reach_cmp, reach_tol


def derived(alpha_s, f_mm_s, sq: float, notes: list[str]):
    """Compression at 90° (square, derivative) and c = f/α (None where α's interval
    reaches 0: near f-theta the edges fix α·|α|, not α, and c is unbounded)."""
    def g(th, a):
        return np.asarray(radius(th, 1.0, a))

    comp_sq = (g(math.pi / 2, alpha_s) - g(math.pi / 2 - sq, alpha_s)) / (
        g(sq / 2, alpha_s) - g(-sq / 2, alpha_s))
    comp_der = np.asarray(radius_derivative(math.pi / 2, 1.0, alpha_s))
    a_med = float(np.median(alpha_s))
    a_lo95 = float(np.quantile(alpha_s, 0.025))
    if a_med > 0 and a_lo95 > 0:
        c_est = estimate(f_mm_s / alpha_s)
    else:
        c_est = None
        if a_med > 0:
            notes.append(f"α's 95 % interval reaches {a_lo95:.4f} ≤ 0, where c = f/α is "
                         "unbounded: c_mm is null")
    return comp_sq, comp_der, c_est


def results_block(dr: Draws, *, sq, rms, n_used, reach, angles_deg, converged, tau, total,
                  images_block, notes: list[str]) -> dict[str, Any]:
    """The ``mapping`` block of results.json (CONTRACT.md plus this repository's keys)."""
    reach_deg, reach_cmp, reach_tol = reach
    comp_sq, comp_der, c_est = derived(dr.alpha, dr.f_mm, sq, notes)
    block: dict[str, Any] = {
        "focal_length_mm": estimate(dr.f_mm),
        "alpha": estimate(dr.alpha),
        "c_mm": c_est,
        "compression_90": {"square": estimate(comp_sq) if reach_cmp >= 90 - reach_tol else None,
                           "derivative": estimate(comp_der)},
        "edges_used": n_used,
        "edge_residual_rms_px": rms,
        "edges": "edges.csv",
        "lateral_color_mm": {f"{a:g}": None for a in angles_deg},
        "reach_deg": reach_deg,
        "field_reach_deg": reach_cmp,
        "noise_scale": estimate(dr.noise_scale),
        "converged": converged,
        "tau": float(tau) if np.isfinite(tau) else float(total),
        "n_steps": int(total),
        "images": images_block,
    }
    if reach_cmp < 90 - reach_tol:
        notes.append(f"the field reaches {reach_cmp:.1f}° only: compression_90.square is "
                     "null and the derivative is extrapolated")
    elif reach_deg < 90:
        notes.append(f"the last used edge is at {reach_deg:.1f}°: the model is extrapolated "
                     "to 90° for compression_90")
    a_ci = block["alpha"]["ci95"]
    if a_ci[1] - a_ci[0] > 0.2:
        notes.append(f"α is poorly constrained by these edges (95 % interval {a_ci[0]:.3f} to "
                     f"{a_ci[1]:.3f})")
    return block


def rig_summary(block: dict[str, Any], dr: Draws, problem: EdgeLikelihood, rig, used, *,
                seed: int, n_panned: int, notes: list[str],
                scale_prior_draws: np.ndarray | None = None,
                walk_record: dict[str, Any] | None = None) -> None:
    """Add the rig's estimates and the error budget to ``block`` (in place).

    ``pupil_offset_mm`` (an estimate: exact values get zero-width intervals),
    ``pupil_walk_mm`` (an estimate where the walk was kept, else None),
    ``pupil_walk_selected`` (``walk_record``: whether the walk was considered and kept, and
    the evidence's figures), ``square_scale`` (estimate or None where taken as exact),
    ``rig`` (the priors) and ``budget`` (:func:`measure.mapping.rig.budget_rows`); a note
    where the offset is unknown and no panned pictures measure it.
    """
    from measure.mapping.rig import budget_rows, tilt_effect

    R = problem.geo.table_radius_mm
    pupil = scale = None
    if problem.i_d is not None:
        pupil = dr.flat[:, problem.i_d].copy()
        if rig.table_diameter_sd_mm > 0:   # the geometry fixes d/R: d in mm scales with R
            trng = np.random.default_rng(seed + 11)
            pupil *= 1.0 + rig.table_diameter_sd_mm / (2 * R) * trng.standard_normal(pupil.size)
    if problem.i_s is not None:
        scale = dr.flat[:, problem.i_s]
    elif scale_prior_draws is not None:
        scale = scale_prior_draws
    d_const = problem.geo.pupil_offset_mm
    block["pupil_offset_mm"] = estimate(pupil if pupil is not None else np.full(2, d_const))
    walk = dr.flat[:, problem.i_w] if problem.i_w is not None else None
    block["pupil_walk_mm"] = estimate(walk) if walk is not None else None
    block["pupil_walk_selected"] = dict(walk_record or {"kept": False, "considered": False})
    block["square_scale"] = estimate(scale) if scale is not None else None
    block["rig"] = rig.as_block()
    x_med = np.median(dr.flat, axis=0)
    th = problem.theta(x_med[None])[0]
    tilt = tilt_effect(th[used], problem.img[used], problem.sigma[used],
                       float(np.median(dr.f_px)), float(np.median(dr.alpha)), rig.tilt_sd_deg)
    block["budget"] = budget_rows(alpha=dr.alpha, f_mm=dr.f_mm, pupil=pupil, scale=scale,
                                  rig=rig, table_radius_mm=R, tilt=tilt, walk=walk)
    if pupil is not None and not rig.pupil_offset_given and n_panned < 2:
        from measure.mapping.rig import PANS_FOR_1MM

        notes.append(f"the pupil offset is not in the manifest and no panned pictures "
                     f"measure it: α and f are marginalised over its prior "
                     f"(sd {rig.pupil_offset_sd_mm:g} mm), hence their wide intervals; "
                     f"{PANS_FOR_1MM} with rotation_deg would pin it to ±1 mm")
