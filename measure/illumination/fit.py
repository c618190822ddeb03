"""Relative illumination of the lens with the wall's own unevenness removed (issue 5).

The gray-wall images are taken at several pans about the vertical axis through the
entrance pupil, so each wall direction is seen at several field angles. Every usable
(binned) pixel of image *i* obeys

    value = W(ψ, e) · F(θ) · g_i

with W the wall's radiance in world direction (azimuth ψ = pan + φ, elevation e), F the
lens falloff at field angle θ (radially symmetric, F(0) = 1, F'(0) = 0) and g_i a gain
per image (flicker, exposure). In logarithms the model is linear:
log value = w(ψ, e) + f(θ) + γ_i, with w a tensor cubic B-spline in (ψ, e), f a cubic
B-spline in θ and γ with a geometric mean of one. It is solved by iteratively reweighted
least squares with a Cauchy loss (specks, reflections, glare) and a light second-difference
penalty on the spline coefficients. A second fit gives the left and right halves of the
picture each their own falloff; their difference reveals a decentred or tilted lens.

Intervals come from the linearised problem: a two-way cluster-robust (sandwich) covariance
over image tiles and wall patches, scaled by a factor calibrated on seeded synthetic
sessions (the sandwich has fewer clusters than the model has coefficients), plus two
systematic terms: the PSF's blur of sharp bends of F (σ from the field stop's edge) and a
0.1 px uncertainty of each sample's radius. Coverage is checked on seeded synthetic
sessions (tests, slow; benchmarks/bench_illumination.py).

Sampling: pixels are averaged over square blocks inside the field, and over thin polar
bins (1 px deep) in the last degrees before its edge, where fisheye falloff bends fastest;
there the falloff spline has knots every 0.25°, elsewhere every 2° (on whole degrees).

Dark pixels (the field stop and beyond) are masked with a margin measured from the pooled
radial profile (a smooth trend times a blurred step is fitted at the edge), so the blurred
ring of the field stop is never taken as falloff; ``reach_deg`` is the largest field angle
actually measured, and angles beyond it are reported as null, never extrapolated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from scipy import ndimage
from scipy.interpolate import BSpline

from measure.errors import IlluminationError
from measure.model import max_theta, radius, radius_derivative, theta_from_radius

__all__ = ["IlluminationProfile", "WallMap", "fit_illumination", "reference_cos4",
           "reference_ftheta"]

_CAUCHY_C = 2.385     # Cauchy loss tuning constant (95 % efficiency at the normal)
_HUBER_C = 1.345
_MAD_TO_SIGMA = 1.4826
_Z95 = 1.959964
EXTRA_MARGIN_PX = 1.0     # beyond the step-deficit margin: the first dark pixel is a pixel late
HORIZON_BAND_DEG = 10.0   # the reach is read within this elevation of the horizon
CORE_FIELD_DEG = 60.0     # the wall must be told from the lens at least this far out
# The two-way sandwich has fewer clusters than the model has parameters (~500 tiles for
# ~600 spline coefficients), and its scores are shrunk by the fit: on seeded synthetic
# sessions the scatter of the estimates is 1.3-1.5 times the sandwich σ (even with a
# uniform wall and plain least squares). The σ is scaled by this factor, which the
# coverage test (tests, slow) and the benchmark validate on other walls and formats.
_SANDWICH_INFLATION = 1.4
_PLACE_PX = 0.1            # uncertainty of a sample's radius (sensor px): a systematic σ


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class WallMap:
    """The wall's estimated relative radiance on a grid of world directions (for a figure).

    Attributes
    ----------
    azimuth_deg : ndarray, shape (n,)
        World azimuth ψ (to the left positive), degrees.
    elevation_deg : ndarray, shape (m,)
        Elevation e (up positive), degrees.
    relative : ndarray, shape (m, n)
        W / median(W) over the observed directions; NaN where no image saw the wall.
    """

    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray
    relative: np.ndarray


@dataclass(frozen=True)
class IlluminationProfile:
    """Relative illumination F(θ) of the lens, the wall removed (one stage result).

    Attributes
    ----------
    theta_deg : ndarray, shape (M,)
        Field-angle grid, 0 to ``reach_deg``, degrees.
    relative, ci68, ci95 : ndarray, shapes (M,), (M, 2), (M, 2)
        F on the grid (fraction of the on-axis irradiance) with its 68 % / 95 % intervals.
    left, right : ndarray, shape (M,)
        Each half's own falloff (image left = camera's left, φ > 0); NaN beyond that
        half's reach.
    reach_deg : float
        The largest field angle measured (degrees).
    at_angles : dict[str, dict | None]
        ``{"80": estimate, ...}`` at the requested angles; None beyond ``reach_deg``.
    left_right_difference : dict[str, dict | None]
        Estimates of F_left − F_right at the requested angles (None beyond either reach).
    wall : WallMap or None
        The wall's estimated relative radiance (None for an uncorrected result).
    gains : ndarray, shape (N,)
        Per-image gains g_i (geometric mean 1).
    table : pandas.DataFrame
        ``illumination.csv``: theta_deg, value, ci68_lo, ci68_hi, ci95_lo, ci95_hi, left, right.
    block : dict
        The ``illumination`` block of results.json (CONTRACT.md, plus left_right_difference,
        gains, method, corrected).
    notes : tuple of str
    cos4, ftheta : ndarray, shape (M,)
        References on the grid: cos⁴θ and the ideal f-theta falloff cosθ·sinθ/θ (both
        clipped at 0 beyond 90°).
    corrected : bool
        False for an uncorrected result (the wall assumed uniform).
    method : str
    diagnostics : dict
        Sample counts, residual scale, timings; provenance for the report.
    """

    theta_deg: np.ndarray
    relative: np.ndarray
    ci68: np.ndarray
    ci95: np.ndarray
    left: np.ndarray
    right: np.ndarray
    reach_deg: float
    at_angles: dict
    left_right_difference: dict
    wall: WallMap | None
    gains: np.ndarray
    table: pd.DataFrame
    block: dict
    notes: tuple
    cos4: np.ndarray
    ftheta: np.ndarray
    corrected: bool = True
    method: str = ""
    diagnostics: dict = field(default_factory=dict)


def reference_cos4(theta_rad):
    """cos⁴θ, set to 0 beyond 90° (the rectilinear reference)."""
    th = np.asarray(theta_rad, dtype=np.float64)
    return np.where(th < np.pi / 2, np.cos(np.minimum(th, np.pi / 2)) ** 4, 0.0)


def reference_ftheta(theta_rad):
    """The ideal f-theta falloff cosθ·sinθ/θ (1 on the axis), set to 0 beyond 90°."""
    th = np.asarray(theta_rad, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(th > 1e-8, np.cos(th) * np.sin(th) / np.where(th > 1e-8, th, 1.0), 1.0)
    return np.where(th < np.pi / 2, v, 0.0)


# --------------------------------------------------------------------------- the samples


@dataclass(frozen=True)
class _Samples:
    """Binned pixels of all images (one row per kept block)."""

    log_value: np.ndarray   # shape (N,)
    theta: np.ndarray       # field angle, rad
    psi: np.ndarray         # world azimuth, rad
    elev: np.ndarray        # elevation, rad
    left: np.ndarray        # bool: image left half (camera's left)
    image: np.ndarray       # int image index
    cluster: np.ndarray     # int cluster (image tile) index
    n_blocks: np.ndarray    # per image: rows kept, shape (n_images,)
    weight: np.ndarray      # base weight of each row (its pixels / a full block's)


def _plane_parts(plane, k: int):
    try:
        data, valid = plane.data, plane.valid
        x0, y0, step = float(plane.x0_px), float(plane.y0_px), float(plane.step_px)
    except (AttributeError, TypeError, ValueError):
        raise IlluminationError(f"illumination image {k + 1}: not a Plane (needs data, valid, "
                                f"x0_px, y0_px, step_px)") from None
    data = np.asarray(data)
    if data.ndim != 2 or min(data.shape) < 8:
        raise IlluminationError(f"illumination image {k + 1}: plane data must be 2-D and at "
                                f"least 8×8 (got shape {data.shape})")
    if not (step > 0 and math.isfinite(step) and math.isfinite(x0) and math.isfinite(y0)):
        raise IlluminationError(f"illumination image {k + 1}: bad plane geometry "
                                f"x0={x0}, y0={y0}, step={step}")
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != data.shape:
            raise IlluminationError(f"illumination image {k + 1}: valid mask shape "
                                    f"{valid.shape} differs from data {data.shape}")
    return data, valid, x0, y0, step


@dataclass
class _Image:
    """One image after the first pass: coarse blocks and its pixel masks."""

    data: np.ndarray        # shape (hb·b, wb·b), float32, cropped plane
    good: np.ndarray        # bool, same shape: finite, valid, > 0
    bad: np.ndarray         # bool: not good, or dark (below dark_fraction of the level)
    level: float
    x0: float
    y0: float
    step: float
    b: int                  # coarse block size, plane px
    mean: np.ndarray        # shape (hb, wb)
    n: np.ndarray           # good pixels per block
    nbad: np.ndarray
    dirs: np.ndarray        # shape (hb, wb, 3) level-frame directions of block centres
    rmax: np.ndarray        # shape (hb, wb): largest radius (sensor px) of a block's pixels


def _first_pass(plane, k: int, camera, *, bin_px: float, dark_fraction: float) -> _Image:
    data, valid, x0, y0, step = _plane_parts(plane, k)
    b = max(2, round(bin_px / step))
    hb, wb = data.shape[0] // b, data.shape[1] // b
    d = data[:hb * b, :wb * b].astype(np.float32, copy=False)
    good = np.isfinite(d)
    if valid is not None:
        good &= valid[:hb * b, :wb * b]
    good &= d > 0
    dz = np.where(good, d, np.float32(0))
    nb = good.reshape(hb, b, wb, b).sum(axis=(1, 3))
    sb = dz.reshape(hb, b, wb, b).sum(axis=(1, 3), dtype=np.float64)
    ii, jj = np.mgrid[0:hb, 0:wb]
    bx = x0 + step * (jj * b + (b - 1) / 2.0)
    by = y0 + step * (ii * b + (b - 1) / 2.0)
    dirs = camera.directions(bx, by)          # shape (hb, wb, 3), level frame
    theta = np.arccos(np.clip(dirs[..., 2], -1.0, 1.0))
    mean = sb / np.maximum(nb, 1)
    full = nb >= 0.9 * b * b
    central = full & np.isfinite(theta) & (theta < np.radians(40.0))
    if not central.any():
        central = full & np.isfinite(theta)
    if not central.any():
        raise IlluminationError(f"illumination image {k + 1}: no usable pixels "
                                "(all dark, saturated or outside the mapped field)")
    level = float(np.median(mean[central]))
    bad = ~good | (dz < np.float32(dark_fraction * level))
    nbad = bad.reshape(hb, b, wb, b).sum(axis=(1, 3))
    nbad = np.where(np.isfinite(theta), nbad, b * b)
    half = step * b / 2.0
    ux, uy = camera.unrolled_offsets(bx, by)
    rmax = np.hypot(np.abs(ux) + half * 1.42, np.abs(uy) + half * 1.42)
    return _Image(d, good, bad, level, x0, y0, step, b, mean, nb, nbad, dirs, rmax)


def _stop_margin_px(prof_sum: np.ndarray, prof_n: np.ndarray, *, dark_fraction: float,
                    tol: float = 0.002) -> tuple[float | None, float | None]:
    """The field stop's edge from the pooled radial profile P(r) (sensor px).

    Near the first radius where P falls below ``dark_fraction`` the profile is fitted with
    a smooth trend (quadratic in log r over a short window, so the lens's own steep falloff
    is the trend) times a blurred step ½·erfc((r − r_e)/(√2σ)) plus a floor. Returns
    (r_dark, margin): the radius where P falls below ``dark_fraction`` and the distance
    inside it from which the step's deficit is below ``tol`` (r_e − kσ, ½·erfc(k/√2) =
    tol); (None, None) where no dark edge is seen.
    """
    from scipy.optimize import least_squares
    from scipy.special import erfc, erfcinv

    ok = prof_n >= 10
    r = (np.arange(prof_n.size) + 0.5) * _PROFILE_BIN_PX
    P = np.where(ok, prof_sum / np.maximum(prof_n, 1), np.nan)
    bright = ok & (2 * dark_fraction <= P)
    if not bright.any():
        return None, None
    first = int(np.argmax(bright))
    below = np.flatnonzero(ok & (dark_fraction > P) & (np.arange(P.size) > first))
    if below.size == 0:
        return None, None
    r_dark = float(r[below[0]])
    fallback = max(8.0, 0.02 * r_dark)
    win = ok & (r >= r_dark - 32.0) & (r <= r_dark + 12.0)
    if win.sum() < 20:
        return r_dark, fallback
    rw, pw = r[win], P[win]
    inner = rw < r_dark - 16.0
    p_in = float(np.median(pw[inner])) if inner.any() else float(pw.max())
    x = (rw - r_dark) / 16.0

    def model(q):
        a0, a1, a2, re, ls, fl = q
        trend = np.exp(a0 + a1 * x + a2 * x * x)
        return trend * 0.5 * erfc((rw - re) / (math.sqrt(2) * math.exp(ls))) + fl

    q0 = np.array([math.log(max(p_in, 1e-6)), 0.0, 0.0, r_dark - 1.0, 0.0, 0.0])
    lo = [-np.inf, -np.inf, -np.inf, r_dark - 30.0, math.log(0.2), -1.0]
    hi = [np.inf, np.inf, np.inf, r_dark + 10.0, math.log(20.0), 1.0]
    try:
        res = least_squares(lambda q: (model(q) - pw) / max(p_in, 1e-6), q0,
                            bounds=(lo, hi), loss="soft_l1", f_scale=0.01)
    except (ValueError, np.linalg.LinAlgError):
        return r_dark, fallback
    re, sig = float(res.x[3]), float(math.exp(res.x[4]))
    if not res.success or sig > 19.0:
        return r_dark, fallback
    k = float(math.sqrt(2) * erfcinv(2 * tol))
    _stop_margin_px.last_sigma_px = sig
    _stop_margin_px.last_edge_px = re
    return r_dark, max(r_dark - (re - k * sig), 0.0)


_PROFILE_BIN_PX = 0.25


def _map(fn, items: list) -> list:
    """``[fn(x) for x in items]`` on two threads (the per-image numpy work releases the
    GIL), in order."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    n = min(2, os.cpu_count() or 1, len(items))
    if n < 2:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=n) as pool:
        return list(pool.map(fn, items))


def _collect(planes, rotations_rad, camera, *, bin_px: float, band_rad: float,
             dark_fraction: float, margin_px: float | None, tile_px: float,
             zone_deg: float, ring_px: float, sector_px: float):
    """Binned samples of all images.

    Inside ``r_z`` (``zone_deg`` short of the field's edge) pixels are averaged over
    square blocks of ``bin_px``; beyond it over polar bins ``ring_px`` deep and
    ``sector_px`` long, so the steep falloff near the edge is sampled finely in θ, and
    each sector is cut ``margin`` short of its first dark pixel.
    """
    imgs = _map(lambda kp: _first_pass(kp[1], kp[0], camera, bin_px=bin_px,
                                       dark_fraction=dark_fraction), list(enumerate(planes)))
    # where the field ends: the dark blocks beyond 30 % of the frame, pooled
    r_dark_blocks = np.concatenate([im.rmax[im.nbad > 0.5 * im.b * im.b] for im in imgs])
    r_frame = max(float(im.rmax.max()) for im in imgs)
    r_dark_blocks = r_dark_blocks[r_dark_blocks > 0.3 * r_frame]
    r_e0 = float(np.percentile(r_dark_blocks, 2)) if r_dark_blocks.size >= 5 else r_frame
    th_e0 = float(camera_theta(camera, r_e0))
    r_z = min(float(radius(max(th_e0 - math.radians(zone_deg), 0.0), camera.f_px,
                           camera.alpha)), r_e0 - 80.0)
    r_z = max(r_z, 0.2 * r_e0)
    prof_n_bins = int(r_frame / _PROFILE_BIN_PX) + 4
    prof_sum = np.zeros(prof_n_bins)
    prof_n = np.zeros(prof_n_bins)
    zones = _map(lambda im: _zone_pixels(im, camera, r_z), imgs)
    for im, z in zip(imgs, zones, strict=True):
        rb = np.minimum((z["r"] / _PROFILE_BIN_PX).astype(np.int64), prof_n_bins - 1)
        g = z["good"]
        prof_sum += np.bincount(rb[g], weights=z["v"][g] / im.level, minlength=prof_n_bins)
        prof_n += np.bincount(rb[g], minlength=prof_n_bins)
    _stop_margin_px.last_sigma_px = None
    _stop_margin_px.last_edge_px = None
    r_dark, edge_px = _stop_margin_px(prof_sum, prof_n, dark_fraction=dark_fraction)
    edge_sigma = _stop_margin_px.last_sigma_px
    stop_half_px = _stop_margin_px.last_edge_px
    if margin_px is None:
        margin_px = 0.0 if edge_px is None else edge_px + EXTRA_MARGIN_PX

    def rows_of(k):
        im, z = imgs[k], zones[k]
        hb, wb = im.mean.shape
        X, Y, Z = im.dirs[..., 0], im.dirs[..., 1], im.dirs[..., 2]
        elev = np.arcsin(np.clip(-Y, -1.0, 1.0))
        keep = (im.nbad == 0) & (im.rmax < r_z) & (np.abs(elev) <= band_rad)
        ii, jj = np.mgrid[0:hb, 0:wb]
        tb = max(1, round(tile_px / (im.b * im.step)))
        n_tw = -(-wb // tb)
        tile = (ii // tb) * n_tw + (jj // tb)
        zr = _zone_rows(im, z, camera, margin_px=margin_px, ring_px=ring_px,
                        sector_px=sector_px, band_rad=band_rad, r_stop=r_dark)
        zi = np.clip(((zr["y"] - im.y0) / (im.step * im.b)).astype(np.int64), 0, hb - 1)
        zj = np.clip(((zr["x"] - im.x0) / (im.step * im.b)).astype(np.int64), 0, wb - 1)
        ztile = (zi // tb) * n_tw + (zj // tb)
        d = zr["dirs"]
        pan = float(rotations_rad[k])
        parts = (
            (np.log(im.mean[keep]), np.log(zr["mean"])),
            (np.arccos(np.clip(Z[keep], -1, 1)), np.arccos(np.clip(d[:, 2], -1, 1))),
            (pan + np.arctan2(-X[keep], Z[keep]), pan + np.arctan2(-d[:, 0], d[:, 2])),
            (elev[keep], np.arcsin(np.clip(-d[:, 1], -1, 1))),
            (X[keep] < 0, d[:, 0] < 0),
            (np.full(int(keep.sum()), k), np.full(zr["mean"].size, k)),
            (tile[keep] + k * (hb * wb + 1), ztile + k * (hb * wb + 1)),
            (im.n[keep] / float(im.b * im.b), zr["n"] / float(im.b * im.b)),
        )
        return ([np.concatenate([np.asarray(a, dtype=np.float64),
                                 np.asarray(bz, dtype=np.float64)]) for a, bz in parts],
                int(keep.sum()) + zr["mean"].size)

    per_image = _map(rows_of, list(range(len(imgs))))
    n_rows = [n for _, n in per_image]
    cat = [np.concatenate([cols[c] for cols, _ in per_image]) for c in range(8)]
    cluster = np.unique(cat[6].astype(np.int64), return_inverse=True)[1]
    samples = _Samples(log_value=cat[0], theta=cat[1], psi=cat[2], elev=cat[3],
                       left=cat[4].astype(bool), image=cat[5].astype(np.int64),
                       cluster=cluster, n_blocks=np.array(n_rows), weight=cat[7])
    return samples, {"stop_radius_px": r_dark, "stop_edge_px": edge_px,
                     "edge_sigma_px": edge_sigma, "stop_half_radius_px": stop_half_px,
                     "stop_half_deg": (math.degrees(float(camera_theta(camera, stop_half_px)))
                                       if stop_half_px is not None else None),
                     "margin_px": float(margin_px), "zone_radius_px": r_z}


def camera_theta(camera, r_px):
    """Field angle (rad) of an image radius (px); the branch's end beyond the largest radius."""
    th = theta_from_radius(r_px, camera.f_px, camera.alpha)
    return th if np.isfinite(th) else max_theta(camera.alpha)


def _zone_pixels(im: _Image, camera, r_z: float) -> dict:
    """The pixels of blocks reaching beyond r_z, with their radius ≥ r_z."""
    blk = im.rmax >= r_z
    bi, bj = np.nonzero(blk)
    if bi.size == 0:
        e = np.zeros(0)
        return {"x": e, "y": e, "r": e, "v": e, "good": e.astype(bool), "bad": e.astype(bool)}
    b = im.b
    oi, oj = np.mgrid[0:b, 0:b]
    pi = (bi[:, None] * b + oi.ravel()[None, :]).ravel()
    pj = (bj[:, None] * b + oj.ravel()[None, :]).ravel()
    x = im.x0 + im.step * pj
    y = im.y0 + im.step * pi
    ux, uy = camera.unrolled_offsets(x, y)
    r = np.hypot(ux, uy)
    sel = r >= r_z
    pi, pj, x, y, r = pi[sel], pj[sel], x[sel], y[sel], r[sel]
    return {"x": x, "y": y, "r": r, "beta": np.arctan2(uy[sel], ux[sel]),
            "v": im.data[pi, pj].astype(np.float64), "good": im.good[pi, pj],
            "bad": im.bad[pi, pj]}


def _zone_rows(im: _Image, z: dict, camera, *, margin_px: float, ring_px: float,
               sector_px: float, band_rad: float, r_stop: float | None) -> dict:
    """Polar bins of the zone pixels, each sector cut margin_px short of its first bad pixel."""
    empty = {"mean": np.zeros(0), "x": np.zeros(0), "y": np.zeros(0), "n": np.zeros(0),
             "dirs": np.zeros((0, 3))}
    if z["r"].size == 0:
        return empty
    r, beta = z["r"], z["beta"]
    r_z = float(r.min())
    n_sec = max(8, int(2 * np.pi * r_z / sector_px))
    sec = np.minimum(((beta + np.pi) / (2 * np.pi) * n_sec).astype(np.int64), n_sec - 1)
    r_bad = np.full(n_sec, np.inf)
    if z["bad"].any():
        np.minimum.at(r_bad, sec[z["bad"]], r[z["bad"]])
    if r_stop is not None:             # the stop may meet the frame's edge inside a sector
        np.minimum(r_bad, r_stop, out=r_bad)
    ok = z["good"] & ~z["bad"] & (r <= r_bad[sec] - margin_px)
    ring = ((r - r_z) / ring_px).astype(np.int64)
    n_ring = int(ring.max()) + 1
    idx = (sec * n_ring + ring)[ok]
    n_bins = n_sec * n_ring
    cnt = np.bincount(idx, minlength=n_bins)
    sv = np.bincount(idx, weights=z["v"][ok], minlength=n_bins)
    # the bin's place: its mean radius and mean azimuth (not the Cartesian centroid, which
    # lies inside the arc by r·Δβ²/24: 0.1 px, or 0.1 % of a steep falloff)
    sr = np.bincount(idx, weights=r[ok], minlength=n_bins)
    sb = np.bincount(idx, weights=beta[ok], minlength=n_bins)
    use = cnt >= max(4, int(0.25 * ring_px * sector_px / im.step ** 2))
    if not use.any():
        return empty
    c = cnt[use].astype(np.float64)
    rm, bm = sr[use] / c, sb[use] / c
    ux, uy = rm * np.cos(bm), rm * np.sin(bm)
    cr, sn = math.cos(camera.roll_rad), math.sin(camera.roll_rad)
    x = camera.centre_x_px + cr * ux - sn * uy
    y = camera.centre_y_px + sn * ux + cr * uy
    d = camera.directions(x, y)
    band = np.abs(np.arcsin(np.clip(-d[:, 1], -1, 1))) <= band_rad
    return {"mean": (sv[use] / c)[band], "x": x[band], "y": y[band], "n": c[band],
            "dirs": d[band]}


# --------------------------------------------------------------------------- splines


def _knots(lo: float, hi: float, spacing: float) -> np.ndarray:
    n = max(1, math.ceil((hi - lo) / spacing - 1e-9))
    inner = np.linspace(lo, hi, n + 1)
    return np.r_[[lo] * 3, inner, [hi] * 3]


def _rows(x: np.ndarray, t: np.ndarray):
    """Cubic B-spline rows: column indices and values, each shape (N, 4)."""
    xc = np.clip(x, t[3], t[-4])
    m = BSpline.design_matrix(xc, t, 3)
    return m.indices.reshape(-1, 4).astype(np.int64), m.data.reshape(-1, 4)


def _second_diff(n: int) -> np.ndarray:
    if n < 3:
        return np.zeros((0, n))
    return np.diff(np.eye(n), n=2, axis=0)


@dataclass(frozen=True)
class _Design:
    """The linear model log value = A·β: column blocks for f (one or two halves), w and γ."""

    t_f: np.ndarray
    t_psi: np.ndarray
    t_e: np.ndarray
    f_free: np.ndarray      # indices of the free f basis functions
    n_sides: int            # 1 (symmetric) or 2 (left, right)
    n_w: int
    n_images: int
    has_wall: bool

    @property
    def n_fb(self) -> int:
        return len(self.t_f) - 4

    @property
    def n_f(self) -> int:
        return self.n_sides * len(self.f_free)

    @property
    def n_wcols(self) -> int:
        return self.n_w if self.has_wall else 0

    @property
    def n_g(self) -> int:
        return self.n_images - 1 if self.has_wall else self.n_images

    @property
    def n_params(self) -> int:
        return self.n_f + self.n_wcols + self.n_g

    def f_rows(self, theta: np.ndarray, side: np.ndarray | None = None):
        """Columns and values of the f part for field angles (side 0 left / 1 right)."""
        idx, val = _rows(theta, self.t_f)
        pos = np.full(self.n_fb, -1, dtype=np.int64)
        pos[self.f_free] = np.arange(len(self.f_free))
        col = pos[idx]
        val = np.where(col >= 0, val, 0.0)
        col = np.maximum(col, 0)
        if self.n_sides == 2 and side is not None:
            col = col + side[:, None] * len(self.f_free)
        return col, val

    def f_matrix(self, theta: np.ndarray, side: int = 0):
        """Sparse (M, n_params) matrix giving f(θ) (log falloff) from β."""
        from scipy import sparse

        theta = np.asarray(theta, dtype=np.float64).ravel()
        col, val = self.f_rows(theta, np.full(theta.shape, side, dtype=np.int64))
        return sparse.csr_array((val.ravel(), col.ravel(), np.arange(theta.size + 1) * 4),
                                shape=(theta.size, self.n_params))

    def matrix(self, s: _Samples):
        from scipy import sparse

        n = s.theta.size
        side = (~s.left).astype(np.int64)
        cf, vf = self.f_rows(s.theta, side)
        cols, vals = [cf], [vf]
        off = self.n_f
        if self.has_wall:
            ip, vp = _rows(s.psi, self.t_psi)
            ie, ve = _rows(s.elev, self.t_e)
            n_e = len(self.t_e) - 4
            cw = (ip[:, :, None] * n_e + ie[:, None, :]).reshape(n, 16)
            vw = (vp[:, :, None] * ve[:, None, :]).reshape(n, 16)
            cols.append(cw + off)
            vals.append(vw)
            off += self.n_w
            g = s.image - 1
            gv = (g >= 0).astype(np.float64)
        else:
            g = s.image
            gv = np.ones(n)
        cols.append((np.maximum(g, 0) + off)[:, None])
        vals.append(gv[:, None])
        col = np.concatenate(cols, axis=1)
        val = np.concatenate(vals, axis=1)
        width = col.shape[1]
        return sparse.csr_array((val.ravel(), col.ravel(), np.arange(n + 1) * width),
                                shape=(n, self.n_params))

    def penalty(self, lam_f: float, lam_w: float) -> np.ndarray:
        p = np.zeros((self.n_params, self.n_params))
        d = _second_diff(self.n_fb)[:, self.f_free]
        pf = lam_f * d.T @ d
        nf1 = len(self.f_free)
        for k in range(self.n_sides):
            p[k * nf1:(k + 1) * nf1, k * nf1:(k + 1) * nf1] = pf
        if self.has_wall:
            n_p, n_e = len(self.t_psi) - 4, len(self.t_e) - 4
            dp = _second_diff(n_p)
            de = _second_diff(n_e)
            pw = (np.kron(dp.T @ dp, np.eye(n_e)) + np.kron(np.eye(n_p), de.T @ de))
            pw = pw + 1e-6 * np.eye(self.n_w)
            o = self.n_f
            p[o:o + self.n_w, o:o + self.n_w] = lam_w * pw
        return p


def _falloff_knots(reach: float, spacing: float, edge_spacing: float,
                   edge_zone: float) -> np.ndarray:
    """Clamped cubic knots on [0, reach] at multiples of ``spacing`` (so that whole degrees
    are knots), of ``edge_spacing`` in the last ``edge_zone`` before the reach (where
    fisheye falloff bends fastest); the last interval is merged when shorter than a third
    of ``edge_spacing``."""
    a = math.floor(max(reach - edge_zone, 0.0) / spacing + 1e-9) * spacing
    inner = list(np.arange(0.0, a + 1e-12, spacing))
    k = a + edge_spacing
    while k < reach - edge_spacing / 3:
        inner.append(k)
        k += edge_spacing
    inner = [t for t in inner if t < reach - 1e-12] + [reach]
    return np.r_[[0.0] * 3, inner, [reach] * 3]


def _make_design(s: _Samples, *, reach_rad: float, n_sides: int, knot_f_rad: float,
                 knot_w_rad: float, n_images: int, has_wall: bool,
                 knot_edge_rad: float = math.radians(1.0),
                 edge_zone_rad: float = math.radians(12.0)) -> _Design:
    t_f = _falloff_knots(reach_rad, knot_f_rad, knot_edge_rad, edge_zone_rad)
    n_fb = len(t_f) - 4
    first = 2 if n_sides == 1 else 1      # F(0) = 1 (and F'(0) = 0 when symmetric)
    f_free = np.arange(first, n_fb)
    pad = 1e-6
    t_psi = _knots(s.psi.min() - pad, s.psi.max() + pad, knot_w_rad)
    t_e = _knots(s.elev.min() - pad, s.elev.max() + pad, knot_w_rad)
    n_w = (len(t_psi) - 4) * (len(t_e) - 4)
    return _Design(t_f, t_psi, t_e, f_free, n_sides, n_w, n_images, has_wall)


# --------------------------------------------------------------------------- the fit


@dataclass(frozen=True)
class _Fit:
    design: _Design
    beta: np.ndarray
    lu: Any                 # factorised normal matrix (scipy SuperLU)
    weights: np.ndarray
    resid: np.ndarray
    scale: float
    A: Any
    H: Any                  # the normal matrix (sparse)


def _factor(H):
    from scipy.sparse.linalg import splu

    try:
        return splu(H.tocsc(), permc_spec="MMD_AT_PLUS_A")
    except RuntimeError:
        raise IlluminationError("illumination: the normal equations are singular (too few "
                                "usable pixels for the wall and falloff model)") from None


def _irls(s: _Samples, design: _Design, *, lam_f: float, lam_w: float, n_iter: int = 3,
          init_weights: np.ndarray | None = None, init_scale: float = 0.01,
          tol_f: float = 1e-4) -> _Fit:
    """Robust (Huber, then Cauchy) iteratively reweighted penalised least squares.

    Sparse throughout (SuperLU), so no multithreaded BLAS call is made: on a shared
    machine those can be a hundred times slower than one thread. Stops early once a
    Cauchy-weighted solve moves the falloff coefficients (log F) by less than ``tol_f``
    from the solve before (1e-4: 0.01 % of F, far below the RI intervals); measured on
    the 28-image bench session the solves move them by 1.9e-4, 3.7e-5, 8e-6, so the
    second Cauchy-weighted solve is saved (a normal matrix and its factorisation, ~0.3 s).
    """
    from scipy import sparse

    A = design.matrix(s)
    At = A.T.tocsr()                           # once: the transpose is reused every step
    width = A.indptr[1] - A.indptr[0] if A.shape[0] else 0
    y = s.log_value
    w0 = s.weight
    P = sparse.csr_array(design.penalty(lam_f, lam_w))
    w = w0.copy() if init_weights is None else init_weights.copy()
    scale = init_scale
    cauchy_from = 1 if init_weights is None else 0
    beta = None
    for it in range(n_iter + 1):
        wide = A.data.reshape(A.shape[0], width)   # rows: scaled by broadcasting
        Aw = sparse.csr_array(((wide * w[:, None]).ravel(), A.indices, A.indptr),
                              shape=A.shape)
        H = (At @ Aw) + P * scale ** 2
        lu = _factor(H)
        beta_prev = beta
        beta = lu.solve(np.asarray(At @ (w * y)))
        r = y - A @ beta
        if it == n_iter:
            break
        if (beta_prev is not None and it > cauchy_from
                and np.max(np.abs(beta[:design.n_f] - beta_prev[:design.n_f])) < tol_f):
            break
        rs = r * np.sqrt(w0)                   # standardised to a full block
        scale = max(_MAD_TO_SIGMA * float(np.median(np.abs(rs - np.median(rs)))), 1e-6)
        u = np.abs(rs) / scale
        if it < cauchy_from:
            w = w0 * np.minimum(1.0, _HUBER_C / np.maximum(u, 1e-12))
        else:
            w = w0 / (1.0 + (u / _CAUCHY_C) ** 2)
    return _Fit(design, beta, lu, w, r, scale, A, H)


def _scores(fit: _Fit, cluster: np.ndarray):
    """Sparse (n_clusters, p) matrix of each cluster's score A_cᵀ (w r)_c."""
    from scipy import sparse

    n_c = int(cluster.max()) + 1
    wr = fit.weights * fit.resid
    A = fit.A
    width = A.indptr[1] - A.indptr[0]
    wide = A.data.reshape(A.shape[0], width)
    Awr = sparse.csr_array(((wide * wr[:, None]).ravel(), A.indices, A.indptr),
                           shape=A.shape)
    C = sparse.csr_array((np.ones_like(wr), (cluster, np.arange(wr.size))),
                         shape=(n_c, wr.size))
    return (C @ Awr).tocsr()


def _robust_variance(fit: _Fit, s: _Samples, M, *, wall_cell_rad: float) -> np.ndarray:
    """Two-way cluster-robust variance of M·β (shape (m,)).

    Residuals are correlated within an image tile (compression, glare, specks: the
    image's own clusters) and across all images within a patch of wall (where the smooth
    wall model misses the real wall, every image that sees the patch misses alike). The
    two-way sandwich V = V_tile + V_wall − V_tile∩wall (Cameron, Gelbach & Miller 2011)
    counts both; each V_c = H⁻¹ (Σ_c s_c s_cᵀ) H⁻¹ with the scores s_c of cluster c,
    inflated by c/(c − 1)·(n − 1)/(n − p).
    """
    Z = fit.lu.solve(np.ascontiguousarray(M.toarray().T))     # shape (p, m)
    n, p = fit.resid.size, fit.design.n_params
    ip = np.floor(s.psi / wall_cell_rad).astype(np.int64)
    ie = np.floor(s.elev / wall_cell_rad).astype(np.int64)
    wall = np.unique(ip * 100003 + ie, return_inverse=True)[1]
    both = np.unique(wall.astype(np.int64) * (int(s.cluster.max()) + 1) + s.cluster,
                     return_inverse=True)[1]
    out = []
    for cl in (s.cluster, wall, both):
        T = np.asarray(_scores(fit, cl) @ Z)
        c = int(cl.max()) + 1
        out.append(np.sum(T * T, axis=0) * c / max(c - 1, 1) * (n - 1) / max(n - p, 1))
    v_tile, v_wall, v_both = out
    v = np.maximum(v_tile + v_wall - v_both, np.maximum(v_tile, v_wall))
    return v * _SANDWICH_INFLATION ** 2


def _noise_sd_and_confounding(fit: _Fit, theta: np.ndarray):
    """Noise-only σ of f at θ, s·√(M H⁻¹ Mᵀ), and how much not knowing the wall and the
    gains inflates it (over s·√(M H_ff⁻¹ Mᵀ)); both shape θ.shape."""
    M = fit.design.f_matrix(theta).toarray()
    X = fit.lu.solve(np.ascontiguousarray(M.T))
    full = np.maximum(np.einsum("ij,ji->i", M, X), 0.0)
    nf = fit.design.n_f
    Hff = fit.H.tocsr()[:nf, :nf].toarray()
    Mf = M[:, :nf]
    known = np.einsum("ij,ji->i", Mf, np.linalg.solve(Hff, Mf.T))
    infl = np.where(known > 0, np.sqrt(full / np.where(known > 0, known, 1.0)), 1.0)
    return fit.scale * np.sqrt(full), infl


def _blur_bias(design: _Design, beta: np.ndarray, theta: np.ndarray, camera,
               sigma_px: float) -> np.ndarray:
    """|σ²/2·∇²F| / F at θ for the fitted radial falloff (a log-scale σ, shape θ.shape)."""
    if not sigma_px > 0:
        return np.zeros(theta.shape)
    c = np.zeros(design.n_fb)
    c[design.f_free] = beta[:len(design.f_free)]
    spl = BSpline(design.t_f, c, 3, extrapolate=False)
    th = np.clip(theta, design.t_f[0], design.t_f[-1])
    f1, f2 = spl.derivative(1)(th), spl.derivative(2)(th)
    r1 = radius_derivative(th, camera.f_px, camera.alpha)
    h = 1e-4
    r2 = (radius_derivative(th + h, camera.f_px, camera.alpha)
          - radius_derivative(th - h, camera.f_px, camera.alpha)) / (2 * h)
    r = np.maximum(radius(th, camera.f_px, camera.alpha), 1.0)
    # with F = exp f: F_θ/F = f′, F_θθ/F = f″ + f′²; in the image F_r = F_θ/r′ and
    # F_rr = (F_θθ − F_θ·r″/r′)/r′²; the 2-D Laplacian of a radial F is F_rr + F_r/r
    lap = ((f2 + f1 * f1) - f1 * r2 / r1) / (r1 * r1) + f1 / (r1 * r)
    smooth = 0.5 * sigma_px ** 2 * np.abs(lap)
    # a bend sharper than the PSF (a kink in slope Δs per px) is blurred by up to
    # Δs·σ/√(2π); Δs is the change of the fitted slope over ±2σ
    w = 2.0 * sigma_px / r1
    hi = np.clip(th + w, design.t_f[0], design.t_f[-1])
    lo = np.clip(th - w, design.t_f[0], design.t_f[-1])
    slope = lambda t: spl.derivative(1)(t) / radius_derivative(t, camera.f_px, camera.alpha)  # noqa: E731
    kink = np.abs(slope(hi) - slope(lo)) * sigma_px / math.sqrt(2 * math.pi)
    # and a bin's place is uncertain by ~0.1 px (bin centroids, the mapping's centre)
    place = np.abs(f1 / r1) * _PLACE_PX
    return np.nan_to_num(np.hypot(np.maximum(smooth, kink), place))


# --------------------------------------------------------------------------- public


def _validate(planes, rotations_rad, camera, angles_deg):
    if isinstance(planes, np.ndarray) or not isinstance(planes, Sequence):
        raise IlluminationError("illumination: planes must be a sequence of Plane objects")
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


def fit_illumination(planes: Sequence, rotations_rad: Sequence[float], camera, *,
                     angles_deg: Sequence[float] = (80, 88, 90, 100),
                     allow_uncorrected: bool = False, seed: int = 0,
                     bin_px: float = 16.0, band_deg: float = 35.0,
                     dark_fraction: float = 0.1, margin_px: float | None = None,
                     zone_deg: float = 7.0, ring_px: float = 0.5, sector_px: float = 48.0,
                     knot_falloff_deg: float = 4.0, knot_edge_deg: float = 0.25,
                     edge_zone_deg: float = 6.0, knot_wall_deg: float = 8.0,
                     smooth_falloff: float = 1.0, smooth_wall: float = 1.0,
                     tile_px: float = 96.0, min_samples_at_reach: int = 20,
                     max_model_sd: float = 0.01, grid_step_deg: float = 0.5,
                     wall_cell_deg: float = 24.0, fit_halves: bool = True,
                     systematic: float = 0.0) -> IlluminationProfile:
    """Relative illumination F(θ) of the lens from gray-wall images at several pans.

    Parameters
    ----------
    planes : sequence of Plane
        Linear green planes (relative exposure, NaN or ``valid=False`` where unusable),
        each with ``data`` shape (H, W), ``valid``, ``x0_px``, ``y0_px``, ``step_px``
        (plane pixel (i, j) at sensor point (x0 + step·j, y0 + step·i)).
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
    bin_px : float
        Block size (sensor pixels) over which pixels are averaged before the fit.
    zone_deg, ring_px, sector_px : float
        Within ``zone_deg`` of the field's edge pixels are averaged over polar bins
        ``ring_px`` deep and ``sector_px`` long instead of square blocks.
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
    tile_px : float
        Size of the image tiles that are the clusters of the robust covariance.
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
    import time

    del seed  # deterministic
    t0 = time.perf_counter()
    rot, ang = _validate(planes, rotations_rad, camera, angles_deg)
    notes: list[str] = []
    s, edge = _collect(list(planes), rot, camera, bin_px=bin_px,
                       band_rad=math.radians(band_deg), dark_fraction=dark_fraction,
                       margin_px=margin_px, tile_px=tile_px, zone_deg=zone_deg,
                       ring_px=ring_px, sector_px=sector_px)
    t_collect = time.perf_counter() - t0
    if s.theta.size < 100:
        raise IlluminationError(f"illumination: only {s.theta.size} usable blocks in "
                                f"{len(planes)} images (all dark, saturated or outside the band)")
    empty = np.flatnonzero(s.n_blocks == 0)
    if empty.size:
        notes.append(f"images without usable pixels: {', '.join(str(k + 1) for k in empty)}")
    if edge["stop_radius_px"] is not None:
        notes.append(f"field stop at r = {edge['stop_radius_px']:.0f} px; pixels within "
                     f"{edge['margin_px']:.0f} px of dark regions are not used")

    # reach: the field angle beyond which fewer than min_samples blocks were measured
    # The reach is measured along the horizon, as the paper's one-dimensional reading
    # across the centre (and the tape) is: where the frame cuts the circle at the sides,
    # the corners see farther, but those angles are not "reached" by the picture's
    # horizontal diameter and are reported as null (no continuation toward the corners;
    # only up to a field stop that ends both halves of the horizon, below).
    near_h = np.abs(s.elev) <= math.radians(HORIZON_BAND_DEG)
    reach_h = _reach(s.theta[near_h], 3) if near_h.sum() >= 3 else 0.0
    reach = min(_reach(s.theta, min_samples_at_reach), reach_h)
    reach_side = [min(_reach(s.theta[s.left], min_samples_at_reach), reach),
                  min(_reach(s.theta[~s.left], min_samples_at_reach), reach)]
    s = _subset(s, s.theta <= reach)
    reach_deg = math.degrees(reach)

    used = np.unique(s.image)
    s_fit = _remap_images(s, used)
    n_img = len(planes)
    knot_f, knot_w = math.radians(knot_falloff_deg), math.radians(knot_wall_deg)
    kf = {"knot_edge_rad": math.radians(knot_edge_deg),
          "edge_zone_rad": math.radians(edge_zone_deg)}
    why = ""
    if used.size < 2:
        why = f"only {used.size} usable image"
    elif np.ptp(rot[used]) < math.radians(1.0):
        why = f"the pans span only {math.degrees(np.ptp(rot[used])):.2f}°"
    fit = None
    confounding = float("nan")
    if not why:
        design = _make_design(s_fit, reach_rad=reach, n_sides=1, knot_f_rad=knot_f,
                              knot_w_rad=knot_w, n_images=used.size, has_wall=True, **kf)
        fit = _irls(s_fit, design, lam_f=smooth_falloff, lam_w=smooth_wall)
        chk = np.radians(np.linspace(1.0, reach_deg, 40))
        sd_chk, infl = _noise_sd_and_confounding(fit, chk)
        confounding = float(np.max(infl))
        # the wall and the lens must be told apart over the core of the field; toward
        # the rim fewer pixels and fewer pans see each direction, so there a large σ only
        # widens the intervals (it is in them) and is noted, it does not void the result
        core = np.degrees(chk) <= min(CORE_FIELD_DEG, reach_deg)
        k = int(np.argmax(np.where(core, sd_chk, -np.inf)))
        k_all = int(np.argmax(sd_chk))
        if sd_chk[k] <= max_model_sd and not sd_chk[k_all] <= max_model_sd:
            notes.append(f"the falloff is poorly determined toward the rim (noise-only σ "
                         f"{100 * sd_chk[k_all]:.1f} percentage points at "
                         f"{math.degrees(chk[k_all]):.1f}°): its intervals are wide there")
        if not sd_chk[k] <= max_model_sd:
            why = (f"the pans do not overlap enough to tell the wall from the lens (the "
                   f"falloff's noise-only σ reaches {100 * sd_chk[k]:.1f} percentage points at "
                   f"{math.degrees(chk[k]):.1f}°, limit {100 * max_model_sd:g}; not knowing the "
                   f"wall inflates it up to {confounding:.0f}-fold)")
    corrected = not why
    if not corrected:
        if not allow_uncorrected:
            raise IlluminationError(f"illumination: {why}; pan the camera between several "
                                    "overlapping shots, or pass allow_uncorrected=True for a "
                                    "result with the wall assumed uniform")
        notes.append(f"UNCORRECTED: {why}; the wall is assumed uniform, so its unevenness "
                     "is in the falloff and the intervals hold noise only")
        design = _make_design(s_fit, reach_rad=reach, n_sides=1, knot_f_rad=knot_f,
                              knot_w_rad=knot_w, n_images=used.size, has_wall=False, **kf)
        fit = _irls(s_fit, design, lam_f=smooth_falloff, lam_w=smooth_wall)
    t_fit = time.perf_counter() - t0 - t_collect

    grid_deg = np.arange(0.0, reach_deg, grid_step_deg)
    if reach_deg - grid_deg[-1] > 1e-9:
        grid_deg = np.r_[grid_deg, reach_deg]
    grid = np.radians(grid_deg)
    ang_in = [a for a in ang if a <= reach_deg + 1e-9]
    # angles past the reach but inside the field stop: the last pixels before the stop are
    # left out only because its blurred edge darkens them (the margin, ~5 px), not because
    # the lens sends no light there; F is continued from the reach, linear in log F, and
    # the neglected curvature is added to the interval (see _extrapolated)
    stop_deg = edge.get("stop_half_deg")
    ang_ex = [a for a in ang if a > reach_deg + 1e-9 and stop_deg is not None
              and a <= stop_deg + STOP_TOLERANCE_DEG
              and a - math.degrees(min(reach_side)) <= MAX_EXTRAPOLATION_DEG]
    th_all = np.r_[grid, np.radians(ang_in)]
    M = design.f_matrix(th_all)
    if ang_ex:
        M_ex, curv = _extrapolated(design, fit.beta, reach, np.radians(ang_ex))
        from scipy import sparse

        M = sparse.vstack([M, M_ex]).tocsr()
    f_hat = M @ fit.beta
    wall_cell = math.radians(wall_cell_deg)
    sd = np.sqrt(_robust_variance(fit, s_fit, M, wall_cell_rad=wall_cell))
    # the image is blurred (PSF ≈ the field stop's measured edge σ): where F bends
    # sharply the blurred falloff differs from F by σ²/2·∇²F; that is added to the σ
    blur_px = edge["edge_sigma_px"] or 0.0
    th_bias = np.r_[th_all, np.full(len(ang_ex), reach)]
    sd = np.hypot(sd, _blur_bias(design, fit.beta, th_bias, camera, blur_px))
    if ang_ex:
        sd[th_all.size:] = np.hypot(sd[th_all.size:], curv)
    if systematic > 0:  # Type B, absolute in F: in log F it is u / F
        sd = np.hypot(sd, systematic * np.exp(-f_hat))
    F_hat = np.exp(f_hat)
    ci68 = np.exp(f_hat[:, None] + np.outer(sd, [-1.0, 1.0]))
    ci95 = np.exp(f_hat[:, None] + np.outer(sd, [-_Z95, _Z95]))
    ng = grid.size
    at_angles: dict[str, Any] = {f"{a:g}": None for a in ang}
    for k, a in enumerate(ang_in):
        at_angles[f"{a:g}"] = _estimate(F_hat[ng + k], ci68[ng + k], ci95[ng + k])
    n_in = ng + len(ang_in)
    for k, a in enumerate(ang_ex):
        at_angles[f"{a:g}"] = _estimate(F_hat[n_in + k], ci68[n_in + k], ci95[n_in + k])
    if ang_ex:
        notes.append(f"relative illumination at {', '.join(f'{a:g}°' for a in ang_ex)} "
                     f"continued {max(ang_ex) - reach_deg:.2f}° past the measured reach "
                     f"({reach_deg:.2f}°) to the field stop's edge ({stop_deg:.2f}°): the "
                     "stop's blurred edge hides the last pixels; the curvature neglected is "
                     "in the interval")

    # left and right halves, each its own falloff (shared wall and gains)
    lr_diff: dict[str, Any] = {f"{a:g}": None for a in ang}
    left = np.full(ng, np.nan)
    right = np.full(ng, np.nan)
    n_left, n_right = int(s_fit.left.sum()), int((~s_fit.left).sum())
    if fit_halves and n_left >= 100 and n_right >= 100:
        d_lr = _make_design(s_fit, reach_rad=reach, n_sides=2, knot_f_rad=knot_f,
                            knot_w_rad=knot_w, n_images=used.size, has_wall=corrected, **kf)
        # the weights of the symmetric fit, not reweighted: reweighting moved the halves'
        # falloff by 7e-5 in log F on the bench session, under _irls's tolerance
        fit_lr = _irls(s_fit, d_lr, lam_f=smooth_falloff, lam_w=smooth_wall, n_iter=0,
                       init_weights=fit.weights, init_scale=fit.scale)
        for side, arr in ((0, left), (1, right)):
            ok = grid <= reach_side[side] + 1e-12
            arr[ok] = np.exp(d_lr.f_matrix(grid[ok], side) @ fit_lr.beta)
        lim = math.degrees(min(reach_side))
        a_lr = [a for a in ang if a <= lim + 1e-9]
        if a_lr:
            th = np.radians(a_lr)
            ML, MR = d_lr.f_matrix(th, 0), d_lr.f_matrix(th, 1)
            FL, FR = np.exp(ML @ fit_lr.beta), np.exp(MR @ fit_lr.beta)
            # linearised: δ(F_L − F_R) = F_L·δf_L − F_R·δf_R
            from scipy import sparse

            D = sparse.diags_array(FL) @ ML - sparse.diags_array(FR) @ MR
            sdd = np.sqrt(_robust_variance(fit_lr, s_fit, sparse.csr_array(D),
                                           wall_cell_rad=wall_cell))
            for k, a in enumerate(a_lr):
                v = float(FL[k] - FR[k])
                lr_diff[f"{a:g}"] = _estimate(v, v + sdd[k] * np.array([-1.0, 1.0]),
                                              v + sdd[k] * np.array([-_Z95, _Z95]))
    elif fit_halves:
        notes.append("left/right halves not fitted: one half has too few usable pixels")

    gains = _gains(fit, used, n_img)
    wall = _wall_map(fit, s_fit) if corrected else None
    t_total = time.perf_counter() - t0

    table = pd.DataFrame({"theta_deg": grid_deg, "value": F_hat[:ng],
                          "ci68_lo": ci68[:ng, 0], "ci68_hi": ci68[:ng, 1],
                          "ci95_lo": ci95[:ng, 0], "ci95_hi": ci95[:ng, 1],
                          "left": left, "right": right})
    method = ("joint log-linear fit over all pans: wall (tensor cubic B-spline in azimuth and "
              f"elevation, knots {knot_wall_deg:g} deg) x radial falloff (cubic B-spline, "
              f"knots {knot_falloff_deg:g} deg, F(0)=1, F'(0)=0) x gain per image; Cauchy "
              f"IRLS; intervals from the two-way cluster-robust (sandwich) covariance over "
              f"{tile_px:g} px image tiles and {wall_cell_deg:g} deg wall patches")
    if not corrected:
        method = "uncorrected (wall assumed uniform): " + method
    # CONTRACT: relative is null where the measured field does not reach; with angles
    # continued to the stop, the field is measured to the stop's edge (its half-intensity
    # radius is measured), so reach_deg says that and fit_reach_deg where the fit's data end
    field_deg = max(reach_deg, stop_deg, max(ang_ex)) if ang_ex else reach_deg
    block = {"relative": at_angles, "reach_deg": round(field_deg, 4),
             "fit_reach_deg": round(reach_deg, 4),
             "extrapolated_deg": [float(a) for a in ang_ex],
             "curve": "illumination.csv", "left_right_difference": lr_diff,
             "gains": [None if not np.isfinite(g) else float(g) for g in gains],
             "method": method, "corrected": corrected}
    diagnostics = {"n_blocks": [int(n) for n in s.n_blocks], "n_used": int(s.theta.size),
                   "residual_scale": float(fit.scale), "n_params": int(design.n_params),
                   "wall_confounding": confounding,
                   "reach_left_deg": math.degrees(reach_side[0]),
                   "reach_right_deg": math.degrees(reach_side[1]),
                   "downweighted_fraction": float(np.mean(fit.weights < 0.5 * s_fit.weight)),
                   **edge, "time_collect_s": t_collect, "time_fit_s": t_fit,
                   "time_total_s": t_total}
    return IlluminationProfile(
        theta_deg=grid_deg, relative=F_hat[:ng], ci68=ci68[:ng], ci95=ci95[:ng], left=left,
        right=right, reach_deg=reach_deg, at_angles=at_angles, left_right_difference=lr_diff,
        wall=wall, gains=gains, table=table, block=block, notes=tuple(notes),
        cos4=reference_cos4(grid), ftheta=reference_ftheta(grid), corrected=corrected,
        method=method, diagnostics=diagnostics)


# --------------------------------------------------------------------------- helpers

#: Type-B standard uncertainty of F on pictures linearised by a recovered camera response
#: (JPEG, TIFF, film scans): the rms error of the pipeline's RI on such rendered sessions of
#: benchmarks/sweep_sessions.py, 0.12 percentage points (raw sessions: 0.015, none added),
#: where the intervals alone covered the truth in 85 % of 95 % intervals. The response's
#: error between the codes of the rim and of the centre is not in the wall fit's noise.
NONRAW_SYSTEMATIC = 0.0012

#: The field stop's half-intensity angle may be this far below an angle that is still
#: continued to (the stop's position is known to a fraction of a pixel).
STOP_TOLERANCE_DEG = 0.1
#: At most this far past the measured reach of either half of the horizon (the stop margin
#: is ~5 px: 1–2° on the paper's lenses at 1000–2000 px; a half that the frame cuts ends
#: farther from the stop, and nothing is continued there).
MAX_EXTRAPOLATION_DEG = 2.0


def _extrapolated(design: _Design, beta: np.ndarray, reach: float, theta: np.ndarray):
    """Rows giving f(θ) ≈ f(reach) + f′(reach)·(θ − reach), and the neglected curvature.

    Returns a sparse (m, n_params) matrix (linear in β, so the sandwich covariance gives
    its σ) and |½·f″(reach)·(θ − reach)²| per angle (log units), added to the σ.
    """
    h = math.radians(0.25)
    m0 = design.f_matrix(np.array([reach]))
    m1 = design.f_matrix(np.array([reach - h]))
    m2 = design.f_matrix(np.array([reach - 2 * h]))
    slope = (m0 - m1) / h
    d = np.asarray(theta, dtype=np.float64) - reach
    from scipy import sparse

    rows = sparse.vstack([m0 + slope * float(di) for di in d]).tocsr()
    f2 = float(((m0 - 2 * m1 + m2) @ beta)[0]) / h ** 2
    curv = np.abs(0.5 * f2 * d ** 2)
    return rows, curv


def _estimate(value, ci68, ci95) -> dict:
    return {"value": float(value), "ci68": [float(ci68[0]), float(ci68[1])],
            "ci95": [float(ci95[0]), float(ci95[1])]}


def _reach(theta: np.ndarray, min_samples: int) -> float:
    if theta.size == 0:
        return 0.0
    k = min(max(int(min_samples), 1), theta.size)
    return float(np.partition(theta, theta.size - k)[theta.size - k])


def _subset(s: _Samples, m: np.ndarray) -> _Samples:
    return _Samples(s.log_value[m], s.theta[m], s.psi[m], s.elev[m], s.left[m], s.image[m],
                    np.unique(s.cluster[m], return_inverse=True)[1], s.n_blocks, s.weight[m])


def _remap_images(s: _Samples, used: np.ndarray) -> _Samples:
    pos = np.full(int(s.image.max()) + 1 if s.image.size else 1, -1, dtype=np.int64)
    pos[used] = np.arange(used.size)
    return _Samples(s.log_value, s.theta, s.psi, s.elev, s.left, pos[s.image], s.cluster,
                    s.n_blocks, s.weight)


def _remap_design(d: _Design, n_used: int) -> _Design:
    return _Design(d.t_f, d.t_psi, d.t_e, d.f_free, d.n_sides, d.n_w, n_used, d.has_wall)


def _gains(fit: _Fit, used: np.ndarray, n_img: int) -> np.ndarray:
    d = fit.design
    o = d.n_f + d.n_wcols
    gam = np.zeros(d.n_images)
    if d.has_wall:
        gam[1:] = fit.beta[o:o + d.n_g]
    else:
        gam[:] = fit.beta[o:o + d.n_g]
    gam -= gam.mean()
    out = np.full(n_img, np.nan)
    out[used] = np.exp(gam)
    return out


def _wall_map(fit: _Fit, s: _Samples, step_deg: float = 1.0) -> WallMap:
    d = fit.design
    psi = np.arange(s.psi.min(), s.psi.max() + 1e-9, math.radians(step_deg))
    el = np.arange(s.elev.min(), s.elev.max() + 1e-9, math.radians(step_deg))
    ip, vp = _rows(psi, d.t_psi)
    ie, ve = _rows(el, d.t_e)
    n_p, n_e = len(d.t_psi) - 4, len(d.t_e) - 4
    Bp = np.zeros((psi.size, n_p))
    np.put_along_axis(Bp, ip, vp, axis=1)
    Be = np.zeros((el.size, n_e))
    np.put_along_axis(Be, ie, ve, axis=1)
    C = fit.beta[d.n_f:d.n_f + d.n_w].reshape(n_p, n_e)
    logw = Be @ C.T @ Bp.T                       # shape (m, n)
    seen = np.zeros(logw.shape, dtype=bool)
    jp = np.clip(np.round((s.psi - psi[0]) / math.radians(step_deg)).astype(int), 0, psi.size - 1)
    je = np.clip(np.round((s.elev - el[0]) / math.radians(step_deg)).astype(int), 0, el.size - 1)
    seen[je, jp] = True
    seen = ndimage.binary_closing(seen, iterations=2) | seen
    w = np.exp(logw)
    w = np.where(seen, w / np.median(w[seen]), np.nan)
    return WallMap(np.degrees(psi), np.degrees(el), w)
