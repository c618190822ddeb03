"""Relative illumination of the lens with the wall's own unevenness removed (issue 5).

The gray-wall images are taken at several pans about the vertical axis through the
entrance pupil, so each wall direction is seen at several field angles. Every usable
(binned) pixel of image *i* obeys

    value = W(ψ, e) · F(θ) · g_i

with W the wall's radiance in world direction (azimuth ψ = pan + φ, elevation e), F the
lens falloff at field angle θ (radially symmetric, F(0) = 1, F'(0) = 0) and g_i a gain
per image (flicker, exposure). In logarithms the model is linear:
log value = w(ψ, e) + f(θ) + γ_i. :func:`fit_illumination` runs the steps, each its own
module:

1. :mod:`.binning` — each picture read, binned (square blocks inside the field, thin polar
   bins in the last degrees before its edge) and released; the field stop's edge from the
   pooled radial profile, so its blurred ring is never taken as falloff;
2. :mod:`.design` — the basis: cubic B-splines in θ (knots every 4°, every 0.25° near the
   reach) and in (ψ, e), a gain per image;
3. :mod:`.solve` — the normal equations from the rows' non-zeros, dense Cholesky,
   iteratively reweighted with a Cauchy loss (specks, reflections, glare) and a light
   second-difference penalty; then the left and right halves each with their own falloff
   (a decentred or tilted lens shows in their difference);
4. :mod:`.intervals` — the two-way cluster-robust covariance from the same factor, and the
   systematic terms (PSF blur, sample placement, a Type-B term for non-raw pictures);
5. :mod:`.profile` — the result, and F continued from the reach to the field stop's
   half-intensity edge (at most 2°), the neglected curvature in the interval.

``reach_deg`` is the largest field angle measured along the horizon; angles beyond it and
beyond the field stop are reported as null. Coverage is checked on seeded synthetic
sessions (tests, slow; benchmarks/bench_illumination.py).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from measure.errors import IlluminationError
from measure.illumination.binning import (
    EXTRA_MARGIN_PX,
    Samples,
    bin_pictures,
    camera_theta,
    reach,
)
from measure.illumination.design import make_design, wall_map
from measure.illumination.intervals import (
    blur_bias,
    cluster_ids,
    noise_sd_and_confounding,
    robust_variance,
)
from measure.illumination.profile import (
    CORE_FIELD_DEG,
    MAX_EXTRAPOLATION_DEG,
    NONRAW_SYSTEMATIC,
    STOP_TOLERANCE_DEG,
    IlluminationProfile,
    WallMap,
    estimate,
    extrapolated_rows,
    reference_cos4,
    reference_ftheta,
)
from measure.illumination.solve import Fit, gains, irls
from measure.table import Columns

__all__ = ["BIN_SCALE_FROM_F_PX", "CORE_FIELD_DEG", "EXTRA_MARGIN_PX", "HORIZON_BAND_DEG",
           "MAX_EXTRAPOLATION_DEG", "NONRAW_SYSTEMATIC", "STOP_TOLERANCE_DEG",
           "IlluminationProfile", "WallMap", "bin_scale", "camera_theta", "fit_illumination",
           "reference_cos4", "reference_ftheta"]

HORIZON_BAND_DEG = 10.0   # the reach is read within this elevation of the horizon
_Z95 = 1.959964


def _validate(planes, rotations_rad, camera, angles_deg):
    """The inputs checked at the boundary: (rotations, angles) as float arrays."""
    if isinstance(planes, np.ndarray) or not isinstance(planes, Sequence):
        raise IlluminationError("illumination: planes must be a sequence of Plane objects "
                                "(or of callables that return one)")
    if len(planes) == 0:
        raise IlluminationError("illumination: no images given")
    rot = np.asarray(rotations_rad, dtype=np.float64).ravel()
    if rot.size != len(planes):
        raise IlluminationError(f"illumination: {len(planes)} images but {rot.size} "
                                "rotations (rotation_deg is required for every image)")
    if not np.all(np.isfinite(rot)):
        raise IlluminationError("illumination: every image needs a finite rotation_deg")
    for name in ("centre_x_px", "centre_y_px", "roll_rad", "f_px", "alpha"):
        if not math.isfinite(float(getattr(camera, name, float("nan")))):
            raise IlluminationError(f"illumination: camera model lacks a finite {name}")
    ang = np.asarray(angles_deg, dtype=np.float64).ravel()
    if not np.all(np.isfinite(ang)) or np.any(ang <= 0):
        raise IlluminationError(f"illumination: angles_deg must be positive field angles "
                                f"(got {list(angles_deg)})")
    return rot, ang


#: the focal length (px) up to which the bins keep their D1 sizes (16, 96, 48 px)
BIN_SCALE_FROM_F_PX = 900.0


def bin_scale(camera) -> float:
    """The factor of the default block, tile and sector sizes: f_px / 900, not below 1.

    The sizes were set on D1-sized frames (2000 px wide, where the paper's lenses have f of
    500–900 px). Beyond that they grow with the focal length in pixels, so that they span
    the same field angles on any sensor: the fit keeps its number of rows (its memory and
    time stop growing with the pixels; a 24 MP frame's 3.9 GB became 1.4 GB at ×3) and the
    intervals' clusters keep their size in the field, instead of shrinking with the pixel.

    >>> from measure.model import CameraModel
    >>> bin_scale(CameraModel(1000, 650, 0, 674.4, 0.46))
    1.0
    >>> round(bin_scale(CameraModel(3024, 2012, 0, 2040.0, 0.46)), 3)
    2.267
    """
    return max(1.0, float(camera.f_px) / BIN_SCALE_FROM_F_PX)


def _bin_sizes(camera, bin_px, tile_px, sector_px) -> tuple[float, float, float]:
    """The block, tile and sector sizes (px): those given, else the D1 defaults (16, 96,
    48 px) × :func:`bin_scale`."""
    k = bin_scale(camera)
    return tuple(v if v is not None else d * k
                 for v, d in ((bin_px, 16.0), (tile_px, 96.0), (sector_px, 48.0)))


@dataclass(frozen=True)
class _Options:
    """The knobs of the fit after binning (see :func:`fit_illumination`)."""

    allow_uncorrected: bool
    knot_falloff_deg: float
    knot_edge_deg: float
    edge_zone_deg: float
    knot_wall_deg: float
    smooth_falloff: float
    smooth_wall: float
    tile_px: float
    min_samples_at_reach: int
    max_model_sd: float
    grid_step_deg: float
    wall_cell_deg: float
    fit_halves: bool
    systematic: float

    def design_kw(self, reach_rad: float, n_images: int) -> dict:
        return {"reach_rad": reach_rad, "knot_f_rad": math.radians(self.knot_falloff_deg),
                "knot_w_rad": math.radians(self.knot_wall_deg), "n_images": n_images,
                "knot_edge_rad": math.radians(self.knot_edge_deg),
                "edge_zone_rad": math.radians(self.edge_zone_deg)}


def fit_illumination(planes: Sequence, rotations_rad: Sequence[float], camera, *,
                     angles_deg: Sequence[float] = (80, 88, 90, 100),
                     allow_uncorrected: bool = False, seed: int = 0,
                     bin_px: float | None = None, band_deg: float = 35.0,
                     dark_fraction: float = 0.1, margin_px: float | None = None,
                     zone_deg: float = 7.0, ring_px: float = 0.5,
                     sector_px: float | None = None,
                     knot_falloff_deg: float = 4.0, knot_edge_deg: float = 0.25,
                     edge_zone_deg: float = 6.0, knot_wall_deg: float = 8.0,
                     smooth_falloff: float = 1.0, smooth_wall: float = 1.0,
                     tile_px: float | None = None, min_samples_at_reach: int = 20,
                     max_model_sd: float = 0.01, grid_step_deg: float = 0.5,
                     wall_cell_deg: float = 24.0, fit_halves: bool = True,
                     systematic: float = 0.0) -> IlluminationProfile:
    """Relative illumination F(θ) of the lens from gray-wall images at several pans.

    Parameters
    ----------
    planes : sequence of Plane, or of callables that return one
        Linear green planes (relative exposure, NaN or ``valid=False`` where unusable),
        each with ``data`` shape (H, W), ``valid``, ``x0_px``, ``y0_px``, ``step_px``
        (plane pixel (i, j) at sensor point (x0 + step·j, y0 + step·i)). A callable is
        called once (from one of two threads) and its plane released once binned, so a
        session's pictures need not all be in memory (the pipeline passes loaders).
    rotations_rad : sequence of float, shape (N,)
        Pan of each image, radians (positive turns the camera to its left).
    camera : measure.model.CameraModel
        The mapping (centre, roll, f_px, α) shared by all images.
    angles_deg : sequence of float
        Field angles to report (degrees); keys of ``at_angles`` are ``f"{a:g}"``.
    allow_uncorrected : bool
        With a single image, or pans that cannot tell the wall from the lens, return the
        falloff with the wall assumed uniform (``corrected=False``) instead of raising.
    seed : int
        Accepted for the pipeline's interface; the result is deterministic (the
        intervals are analytic), so it changes nothing.
    bin_px : float, optional
        Block size (sensor pixels) over which pixels are averaged before the fit. Default
        16 px, times :func:`bin_scale` of the camera (1 up to f = 900 px).
    zone_deg, ring_px, sector_px : float
        Within ``zone_deg`` of the field's edge pixels are averaged over polar bins
        ``ring_px`` deep (the stop's blur, in pixels: not scaled) and ``sector_px`` long
        (default 48 px × :func:`bin_scale`) instead of square blocks.
    band_deg : float
        Only directions within ±band_deg of the horizon (the tape line) are used.
    dark_fraction : float
        Pixels below this fraction of the image's central level are dark (field stop).
    margin_px : float, optional
        Distance (sensor pixels) kept from dark regions. Default: measured from the
        pooled radial profile, where it departs by 0.3 % from its smooth inner trend.
    knot_falloff_deg, knot_edge_deg, edge_zone_deg, knot_wall_deg : float
        Knot spacings of the falloff spline (in θ; ``knot_edge_deg`` in the last
        ``edge_zone_deg`` before the reach)
        and of the wall spline (in ψ and e).
    smooth_falloff, smooth_wall : float
        Weights of the second-difference penalties (in units of one residual variance).
    tile_px : float, optional
        Size of the image tiles that are the clusters of the robust covariance (default
        96 px × :func:`bin_scale`).
    min_samples_at_reach : int
        ``reach_deg`` is the field angle beyond which fewer blocks than this were measured.
    max_model_sd : float
        Largest noise-only σ of F (fraction) anywhere up to the reach before the pans are
        declared unable to tell the wall from the lens (with a single image, or pans that
        see no wall point twice, σ grows without bound).
    grid_step_deg : float
        Step of the output grid (degrees).
    fit_halves : bool
        Also fit the left and right halves each with its own falloff.
    systematic : float
        A Type-B standard uncertainty of the relative illumination (absolute: 0.001 = 0.1
        percentage point) added to every interval; the pipeline passes
        :data:`NONRAW_SYSTEMATIC` where the pictures needed the camera response.

    Returns
    -------
    IlluminationProfile

    Raises
    ------
    IlluminationError
        Bad inputs; one image or pans that cannot separate wall and lens (unless
        ``allow_uncorrected``); no usable pixels.

    Examples
    --------
    >>> from measure.model import CameraModel
    >>> cam = CameraModel(200.0, 150.0, 0.0, 120.0, 0.2)
    >>> fit_illumination([], [], cam)
    Traceback (most recent call last):
    ...
    measure.errors.IlluminationError: illumination: no images given
    """
    del seed  # deterministic
    t0 = time.perf_counter()
    rot, ang = _validate(planes, rotations_rad, camera, angles_deg)
    bin_px, tile_px, sector_px = _bin_sizes(camera, bin_px, tile_px, sector_px)
    opt = _Options(allow_uncorrected, knot_falloff_deg, knot_edge_deg, edge_zone_deg,
                   knot_wall_deg, smooth_falloff, smooth_wall, tile_px, min_samples_at_reach,
                   max_model_sd, grid_step_deg, wall_cell_deg, fit_halves, systematic)
    s, edge = bin_pictures(planes, rot, camera, bin_px=bin_px, band_rad=math.radians(band_deg),
                           dark_fraction=dark_fraction, margin_px=margin_px, tile_px=tile_px,
                           zone_deg=zone_deg, ring_px=ring_px, sector_px=sector_px)
    t_collect = time.perf_counter() - t0
    notes = _binning_notes(s, edge, len(planes))
    sol = _solve(s, rot, camera, ang, edge, opt, notes, t0=t0, t_collect=t_collect)
    diagnostics = _diagnostics(sol, edge, t0=t0, t_collect=t_collect)
    return _profile(sol.est, sol.halves, sol.wall, gains(sol.fit, sol.used, len(planes)),
                    sol.corrected, sol.reach_rad, edge, ang, opt, notes, diagnostics)


# --------------------------------------------------------------------------- the steps


@dataclass(frozen=True)
class _Solved:
    """The fit after binning (:func:`_solve`): its samples, reach, fits and estimates."""

    s: Samples              # the binned samples up to the reach
    reach_rad: float
    reach_side: list        # each half's reach (left, right), rad
    used: np.ndarray        # the images that have samples
    s_fit: Samples          # the samples as fitted (the normal equations' row order)
    fit: Fit
    corrected: bool         # the wall was told from the lens
    confounding: float      # the wall's confounding factor (NaN where not fitted)
    est: dict               # :func:`_estimates`
    halves: dict            # :func:`_halves`
    wall: WallMap | None
    t_fit: float            # s, the symmetric fit's time


def _solve(s: Samples, rot, camera, ang, edge: dict, opt: _Options, notes: list[str], *,
           t0: float, t_collect: float) -> _Solved:
    """The steps after binning on one BLAS thread: the reach, the symmetric fit, F with its
    intervals, the two halves, the wall."""
    from threadpoolctl import threadpool_limits

    # multithreaded BLAS on a shared machine was measured up to a hundred times slower
    with threadpool_limits(limits=1, user_api="blas"):
        s, reach_rad, reach_side = _measured_reach(s, opt.min_samples_at_reach)
        used = np.unique(s.image)
        s_fit = s.remap_images(used)
        fit, corrected, confounding, s_fit = _fit_symmetric(s_fit, rot, used, reach_rad, opt,
                                                            notes)
        t_fit = time.perf_counter() - t0 - t_collect
        clusters = cluster_ids(s_fit, math.radians(opt.wall_cell_deg))
        est = _estimates(fit, s_fit, camera, reach_rad, reach_side, ang, edge, opt, clusters)
        if est["ang_ex"]:
            notes.append(_extrapolation_note(est, math.degrees(reach_rad), edge))
        halves = _halves(fit, s_fit, est["grid"], reach_rad, reach_side, ang, corrected, opt,
                         notes, clusters)
        wall = wall_map(fit.design, fit.beta, s_fit) if corrected else None
    return _Solved(s, reach_rad, reach_side, used, s_fit, fit, corrected, confounding, est,
                   halves, wall, t_fit)


def _diagnostics(sol: _Solved, edge: dict, *, t0: float, t_collect: float) -> dict:
    """The fit's figures for ``IlluminationProfile.diagnostics`` (the field stop's too)."""
    s, fit = sol.s, sol.fit
    return {"n_blocks": [int(n) for n in s.n_blocks], "n_used": int(s.theta.size),
            "residual_scale": float(fit.scale), "n_params": int(fit.design.n_params),
            "wall_confounding": sol.confounding,
            "reach_left_deg": math.degrees(sol.reach_side[0]),
            "reach_right_deg": math.degrees(sol.reach_side[1]),
            "downweighted_fraction": float(np.mean(fit.weights < 0.5 * sol.s_fit.weight)),
            **edge, "time_collect_s": t_collect, "time_fit_s": sol.t_fit,
            "time_total_s": time.perf_counter() - t0}


def _binning_notes(s: Samples, edge: dict, n_images: int) -> list[str]:
    """The notes on the binned samples (empty images, the field stop); too few raise."""
    if s.theta.size < 100:
        raise IlluminationError(f"illumination: only {s.theta.size} usable blocks in "
                                f"{n_images} images (all dark, saturated or outside the band)")
    notes = []
    empty = np.flatnonzero(s.n_blocks == 0)
    if empty.size:
        notes.append(f"images without usable pixels: {', '.join(str(k + 1) for k in empty)}")
    if edge["stop_radius_px"] is not None:
        notes.append(f"field stop at r = {edge['stop_radius_px']:.0f} px; pixels within "
                     f"{edge['margin_px']:.0f} px of dark regions are not used")
    return notes


def _measured_reach(s: Samples, min_samples: int):
    """The samples up to the reach, the reach and each half's (rad).

    The reach is measured along the horizon, as the paper's one-dimensional reading across
    the centre (and the tape) is: where the frame cuts the circle at the sides, the corners
    see farther, but those angles are not "reached" by the picture's horizontal diameter
    and are reported as null (no continuation toward the corners; only up to a field stop
    that ends both halves of the horizon).
    """
    near_h = np.abs(s.elev) <= math.radians(HORIZON_BAND_DEG)
    reach_h = reach(s.theta[near_h], 3) if near_h.sum() >= 3 else 0.0
    r = min(reach(s.theta, min_samples), reach_h)
    side = [min(reach(s.theta[s.left], min_samples), r),
            min(reach(s.theta[~s.left], min_samples), r)]
    return s.subset(s.theta <= r), r, side


def _fit_symmetric(s_fit: Samples, rot, used, reach_rad: float, opt: _Options,
                   notes: list[str]) -> tuple[Fit, bool, float, Samples]:
    """The fit with one falloff; the wall assumed uniform (if allowed) where the pans cannot
    tell it from the lens. Returns (fit, corrected, the wall's confounding factor, the
    samples as fitted: in the normal equations' row order, :meth:`Design.row_order`)."""
    why = ""
    if used.size < 2:
        why = f"only {used.size} usable image"
    elif np.ptp(rot[used]) < math.radians(1.0):
        why = f"the pans span only {math.degrees(np.ptp(rot[used])):.2f}°"
    confounding = float("nan")
    kw = opt.design_kw(reach_rad, used.size)
    if not why:
        design = make_design(s_fit, n_sides=1, has_wall=True, **kw)
        s_fit = s_fit.take(design.row_order(s_fit))
        fit = irls(s_fit, design, lam_f=opt.smooth_falloff, lam_w=opt.smooth_wall)
        why, confounding = _separable(fit, math.degrees(reach_rad), opt.max_model_sd, notes)
    if not why:
        return fit, True, confounding, s_fit
    if not opt.allow_uncorrected:
        raise IlluminationError(f"illumination: {why}; pan the camera between several "
                                "overlapping shots, or pass allow_uncorrected=True for a "
                                "result with the wall assumed uniform")
    notes.append(f"UNCORRECTED: {why}; the wall is assumed uniform, so its unevenness "
                 "is in the falloff and the intervals hold noise only")
    design = make_design(s_fit, n_sides=1, has_wall=False, **kw)
    return (irls(s_fit, design, lam_f=opt.smooth_falloff, lam_w=opt.smooth_wall), False,
            confounding, s_fit)


def _separable(fit: Fit, reach_deg: float, max_model_sd: float, notes: list[str]):
    """Whether the wall and the lens are told apart: ("" or why not, confounding factor).

    They must be over the core of the field; toward the rim fewer pixels and fewer pans see
    each direction, so there a large σ only widens the intervals (it is in them) and is
    noted, it does not void the result.
    """
    chk = np.radians(np.linspace(1.0, reach_deg, 40))
    sd_chk, infl = noise_sd_and_confounding(fit, chk)
    confounding = float(np.max(infl))
    core = np.degrees(chk) <= min(CORE_FIELD_DEG, reach_deg)
    k = int(np.argmax(np.where(core, sd_chk, -np.inf)))
    k_all = int(np.argmax(sd_chk))
    if sd_chk[k] <= max_model_sd and not sd_chk[k_all] <= max_model_sd:
        notes.append(f"the falloff is poorly determined toward the rim (noise-only σ "
                     f"{100 * sd_chk[k_all]:.1f} percentage points at "
                     f"{math.degrees(chk[k_all]):.1f}°): its intervals are wide there")
    if sd_chk[k] <= max_model_sd:
        return "", confounding
    return (f"the pans do not overlap enough to tell the wall from the lens (the "
            f"falloff's noise-only σ reaches {100 * sd_chk[k]:.1f} percentage points at "
            f"{math.degrees(chk[k]):.1f}°, limit {100 * max_model_sd:g}; not knowing the "
            f"wall inflates it up to {confounding:.0f}-fold)"), confounding


def _estimates(fit: Fit, s_fit: Samples, camera, reach_rad: float, reach_side, ang, edge,
               opt: _Options, clusters: dict | None = None) -> dict:
    """F with its intervals on the grid, at the angles measured and at those continued to
    the field stop (past the reach but inside the stop: the last pixels before it are left
    out only because its blurred edge darkens them, not because the lens sends no light)."""
    reach_deg = math.degrees(reach_rad)
    grid_deg = np.arange(0.0, reach_deg, opt.grid_step_deg)
    if reach_deg - grid_deg[-1] > 1e-9:
        grid_deg = np.r_[grid_deg, reach_deg]
    grid = np.radians(grid_deg)
    ang_in = [a for a in ang if a <= reach_deg + 1e-9]
    stop_deg = edge.get("stop_half_deg")
    ang_ex = [a for a in ang if a > reach_deg + 1e-9 and stop_deg is not None
              and a <= stop_deg + STOP_TOLERANCE_DEG
              and a - math.degrees(min(reach_side)) <= MAX_EXTRAPOLATION_DEG]
    th_all = np.r_[grid, np.radians(ang_in)]
    M = fit.design.f_matrix(th_all)
    curv = np.zeros(0)
    if ang_ex:
        M_ex, curv = extrapolated_rows(fit.design, fit.beta, reach_rad, np.radians(ang_ex))
        M = np.vstack([M, M_ex])
    f_hat = M @ fit.beta
    sd = np.sqrt(robust_variance(fit, s_fit, M, wall_cell_rad=math.radians(opt.wall_cell_deg),
                                 clusters=clusters))
    # the image is blurred (PSF ≈ the field stop's measured edge σ): where F bends
    # sharply the blurred falloff differs from F by σ²/2·∇²F; that is added to the σ
    th_bias = np.r_[th_all, np.full(len(ang_ex), reach_rad)]
    sd = np.hypot(sd, blur_bias(fit.design, fit.beta, th_bias, camera,
                                edge["edge_sigma_px"] or 0.0))
    sd[th_all.size:] = np.hypot(sd[th_all.size:], curv)
    if opt.systematic > 0:  # Type B, absolute in F: in log F it is u / F
        sd = np.hypot(sd, opt.systematic * np.exp(-f_hat))
    F_hat = np.exp(f_hat)
    ci68 = np.exp(f_hat[:, None] + np.outer(sd, [-1.0, 1.0]))
    ci95 = np.exp(f_hat[:, None] + np.outer(sd, [-_Z95, _Z95]))
    ng = grid.size
    at_angles: dict[str, Any] = {f"{a:g}": None for a in ang}
    for k, a in enumerate([*ang_in, *ang_ex]):
        at_angles[f"{a:g}"] = estimate(F_hat[ng + k], ci68[ng + k], ci95[ng + k])
    return {"grid_deg": grid_deg, "grid": grid, "F": F_hat[:ng], "ci68": ci68[:ng],
            "ci95": ci95[:ng], "at_angles": at_angles, "ang_ex": ang_ex, "stop_deg": stop_deg}


def _extrapolation_note(est: dict, reach_deg: float, edge: dict) -> str:
    """The note on the angles continued past the reach to the field stop."""
    ang_ex = est["ang_ex"]
    return (f"relative illumination at {', '.join(f'{a:g}°' for a in ang_ex)} "
            f"continued {max(ang_ex) - reach_deg:.2f}° past the measured reach "
            f"({reach_deg:.2f}°) to the field stop's edge ({edge['stop_half_deg']:.2f}°): the "
            "stop's blurred edge hides the last pixels; the curvature neglected is "
            "in the interval")


def _halves(fit: Fit, s_fit: Samples, grid, reach_rad: float, reach_side, ang,
            corrected: bool, opt: _Options, notes: list[str],
            clusters: dict | None = None) -> dict:
    """Left and right halves, each its own falloff (shared wall and gains), with the
    symmetric fit's weights, not reweighted (reweighting moved the halves' falloff by 7e-5
    in log F on the bench session, under the IRLS tolerance)."""
    lr_diff: dict[str, Any] = {f"{a:g}": None for a in ang}
    left, right = np.full(grid.size, np.nan), np.full(grid.size, np.nan)
    out = {"left": left, "right": right, "lr_diff": lr_diff}
    if not opt.fit_halves:
        return out
    if min(int(s_fit.left.sum()), int((~s_fit.left).sum())) < 100:
        notes.append("left/right halves not fitted: one half has too few usable pixels")
        return out
    d_lr = make_design(s_fit, n_sides=2, has_wall=corrected,
                       **opt.design_kw(reach_rad, fit.design.n_images))
    wall = None
    if corrected:
        r = fit.rows
        wall = (r.w_offsets, r.w_val, r.cell)
    basis = fit.rows.f_basis if np.array_equal(d_lr.t_f, fit.design.t_f) else None
    fit_lr = irls(s_fit, d_lr, lam_f=opt.smooth_falloff, lam_w=opt.smooth_wall, n_iter=0,
                  init_weights=fit.weights, init_scale=fit.scale, wall=wall,
                  reuse=fit.normal, f_basis=basis)
    for side, arr in ((0, left), (1, right)):
        ok = grid <= reach_side[side] + 1e-12
        arr[ok] = np.exp(d_lr.f_matrix(grid[ok], side) @ fit_lr.beta)
    a_lr = [a for a in ang if a <= math.degrees(min(reach_side)) + 1e-9]
    if a_lr:
        th = np.radians(a_lr)
        ML, MR = d_lr.f_matrix(th, 0), d_lr.f_matrix(th, 1)
        FL, FR = np.exp(ML @ fit_lr.beta), np.exp(MR @ fit_lr.beta)
        # linearised: δ(F_L − F_R) = F_L·δf_L − F_R·δf_R
        D = FL[:, None] * ML - FR[:, None] * MR
        sdd = np.sqrt(robust_variance(fit_lr, s_fit, D, clusters=clusters,
                                      wall_cell_rad=math.radians(opt.wall_cell_deg)))
        for k, a in enumerate(a_lr):
            v = float(FL[k] - FR[k])
            lr_diff[f"{a:g}"] = estimate(v, v + sdd[k] * np.array([-1.0, 1.0]),
                                         v + sdd[k] * np.array([-_Z95, _Z95]))
    return out


def _profile(est: dict, halves: dict, wall: WallMap | None, g: np.ndarray, corrected: bool,
             reach_rad: float, edge: dict, ang, opt: _Options, notes: list[str],
             diagnostics: dict) -> IlluminationProfile:
    """The stage's result: the table, the results.json block, the profile."""
    grid_deg, reach_deg, ang_ex = est["grid_deg"], math.degrees(reach_rad), est["ang_ex"]
    table = Columns({"theta_deg": grid_deg, "value": est["F"],
                     "ci68_lo": est["ci68"][:, 0], "ci68_hi": est["ci68"][:, 1],
                     "ci95_lo": est["ci95"][:, 0], "ci95_hi": est["ci95"][:, 1],
                     "left": halves["left"], "right": halves["right"]})
    method = ("joint log-linear fit over all pans: wall (tensor cubic B-spline in azimuth and "
              f"elevation, knots {opt.knot_wall_deg:g} deg) x radial falloff (cubic B-spline, "
              f"knots {opt.knot_falloff_deg:g} deg, F(0)=1, F'(0)=0) x gain per image; Cauchy "
              f"IRLS; intervals from the two-way cluster-robust (sandwich) covariance over "
              f"{opt.tile_px:g} px image tiles and {opt.wall_cell_deg:g} deg wall patches")
    if not corrected:
        method = "uncorrected (wall assumed uniform): " + method
    # CONTRACT: relative is null where the measured field does not reach; with angles
    # continued to the stop, the field is measured to the stop's edge (its half-intensity
    # radius is measured), so reach_deg says that and fit_reach_deg where the fit's data end
    field_deg = max(reach_deg, est["stop_deg"], max(ang_ex)) if ang_ex else reach_deg
    block = {"relative": est["at_angles"], "reach_deg": round(field_deg, 4),
             "fit_reach_deg": round(reach_deg, 4),
             "extrapolated_deg": [float(a) for a in ang_ex],
             "curve": "illumination.csv", "left_right_difference": halves["lr_diff"],
             "gains": [None if not np.isfinite(x) else float(x) for x in g],
             "method": method, "corrected": corrected}
    grid = est["grid"]
    return IlluminationProfile(
        theta_deg=grid_deg, relative=est["F"], ci68=est["ci68"], ci95=est["ci95"],
        left=halves["left"], right=halves["right"], reach_deg=reach_deg,
        at_angles=est["at_angles"], left_right_difference=halves["lr_diff"], wall=wall,
        gains=g, table_columns=table, block=block, notes=tuple(notes), cos4=reference_cos4(grid),
        ftheta=reference_ftheta(grid), corrected=corrected, method=method,
        diagnostics=diagnostics)
