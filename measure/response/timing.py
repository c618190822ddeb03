"""Frames the joint fit cannot time, each timed against a timed neighbour, the curve fixed.

A frame seen only at toe codes, or with too few usable pixels to enter the joint fit (the
short frames of a scene lit through small windows: Memorial Church), is measured against
the adjacent timed frame (:func:`time_from_neighbour`), outward from the block of timed
frames (:func:`time_the_rest`), on pixels chosen without selecting on either frame's noise.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["NEIGHBOUR_MARGIN", "NEIGHBOUR_MAX_PIXELS", "noise_lut", "robust_mean",
           "time_from_neighbour", "time_the_rest"]

NEIGHBOUR_MARGIN = 0.15  # frames the joint fit cannot time: measured on codes 15 … 85 %
NEIGHBOUR_MAX_PIXELS = 200_000  # … on at most this many pixels usable in both frames
_NEIGHBOUR_MARGIN, _NEIGHBOUR_MAX_PIXELS = NEIGHBOUR_MARGIN, NEIGHBOUR_MAX_PIXELS


def time_from_neighbour(z_j: np.ndarray, z_k: np.ndarray, lt_k: float, lt_guess: float,
                         g_lut: np.ndarray, var_lut: np.ndarray, lo: int, hi: int, *,
                         margin: float = _NEIGHBOUR_MARGIN, min_pixels: int = 100
                         ) -> tuple[float, int] | None:
    """ln t of frame j measured against a timed neighbour k, the curve fixed.

    For the frames the joint fit cannot time (seen at toe codes only, or with too few
    usable pixels to enter the fit at all: the short frames of a scene lit through small
    bright windows). Each pixel usable in both gives two estimates of its radiance,
    a = g(Z_j) − ln t_j and b = g(Z_k) − ln t_k; ln t_j is moved until the (robust,
    weighted) mean of a − b is zero. Which pixels take part matters: chosen by either
    frame's codes, the choice selects on the noise it then measures (measured on the
    renderer's 2000×1312 brackets: about 1 % per stop, piling up frame after frame). They
    are chosen instead by the inverse-variance mean of a and b, which for Gaussian noise is
    independent of a − b, and it must put frame j at least ``margin`` (15 %) of the usable
    code range inside either end: nearer the toe the 8-bit estimate drifts by ~0.8 % per
    stop even with the exact curve (10 % margin); at 15 % it is within 0.3 % per stop on
    16-bit codes and 0.7 % on 8-bit ones. The choice uses the guess ``lt_guess`` of ln t_j,
    then the estimate.

    Parameters
    ----------
    z_j, z_k : ndarray of int
        Codes of frame j and of its neighbour k (same pixels).
    lt_k, lt_guess : float
        ln t of k (timed) and a first guess of ln t_j, ln s.
    g_lut, var_lut : ndarray
        ln exposure per code (the fitted curve) and its noise variance per code (from the
        fit's residuals); finite on lo … hi.
    lo, hi : int
        Usable codes.

    Returns
    -------
    (ln t_j, pixels used), or None with fewer than ``min_pixels`` pixels.
    """
    span = hi - lo
    e_lo = g_lut[math.ceil(lo + margin * span)]
    e_hi = g_lut[math.floor(hi - margin * span)]
    zk = np.asarray(z_k).ravel()
    zj = np.asarray(z_j).ravel()
    # k's codes that can put j near the window (a stop of slack each side for the noise
    # and the guess): a look-up per code, so the full frames are touched once
    near = np.zeros(g_lut.size, dtype=bool)
    e_k = g_lut[lo:hi + 1] - lt_k + lt_guess
    near[lo:hi + 1] = (e_k >= e_lo - math.log(2.0)) & (e_k <= e_hi + math.log(2.0))
    both = np.flatnonzero(near[zk] & (zj >= lo) & (zj <= hi))
    if both.size > _NEIGHBOUR_MAX_PIXELS:  # plenty: an even subsample (time, not accuracy)
        both = both[:: math.ceil(both.size / _NEIGHBOUR_MAX_PIXELS)]
    zk, zj = zk[both].astype(np.int64), zj[both].astype(np.int64)
    gj, gk = g_lut[zj], g_lut[zk] - lt_k
    wj, wk = 1.0 / var_lut[zj], 1.0 / var_lut[zk]
    lt = lt_guess
    n = 0
    for _ in range(3):
        m = (wj * (gj - lt) + wk * gk) / (wj + wk) + lt  # ln exposure in frame j
        want = (m >= e_lo) & (m <= e_hi)
        n = int(want.sum())
        if n < min_pixels:
            return None
        lt = robust_mean(gj[want] - gk[want], 1.0 / (1.0 / wj[want] + 1.0 / wk[want]))
    return lt, n


def robust_mean(d: np.ndarray, w: np.ndarray) -> float:
    """Weighted mean of ``d`` with points beyond 4 robust sigmas of the median cut.

    Not the median: on 8-bit codes the differences take few distinct values near the toe,
    and a median sticks to one of them; a mean of many pixels does not.
    """
    med = float(np.median(d))
    mad = 1.4826 * float(np.median(np.abs(d - med)))
    keep = np.abs(d - med) <= 4.0 * max(mad, 1e-9)
    return float(np.sum(w[keep] * d[keep]) / np.sum(w[keep]))


def noise_lut(fit, lo: int, hi: int, zmax: int) -> np.ndarray:
    """Variance of g(Z) per code, from the fit's residuals (binned, floored, interpolated)."""
    z = np.asarray(fit.obs_codes, dtype=np.float64)
    r2 = np.asarray(fit.obs_residual, dtype=np.float64) ** 2
    nb = min(32, hi - lo + 1)
    edges = np.linspace(lo, hi + 1, nb + 1)
    bi = np.clip(np.searchsorted(edges, z, side="right") - 1, 0, nb - 1)
    cnt = np.bincount(bi, minlength=nb)
    var = np.bincount(bi, weights=r2, minlength=nb) / np.maximum(cnt, 1)
    ok = cnt >= 20
    out = np.full(zmax + 1, np.nan)
    if not ok.any():
        out[lo:hi + 1] = 1.0
        return out
    centres = 0.5 * (edges[:-1] + edges[1:])
    v = np.interp(np.arange(lo, hi + 1), centres[ok], var[ok])
    out[lo:hi + 1] = np.maximum(v, 1e-3 * np.median(var[ok]) + 1e-12)
    return out


def time_the_rest(rest, timed, lt, hyp, planes_sorted, fit, lo, hi, zmax, names, series,
                   notes, snap_tolerance, plausible) -> tuple[np.ndarray, np.ndarray]:
    """Times of the frames outside the joint fit's timed set, each against its neighbour.

    Frames are taken outward from the timed block (the shortest below it from the longest
    down, the longest above it from the shortest up), each against the adjacent frame on the
    block's side, which is timed by then; where a frame cannot be measured (too few pixels
    usable in both) it and the frames beyond it stay on the series. A measured time more
    than ``plausible`` off the series is not believed (the joint fit's bound, a third of a
    stop: a mislabelled frame, or data too thin): kept on the series, noted. The estimate
    is a direct comparison of hundreds to thousands of pixels chosen without selecting on
    the frame's noise; focal-plane shutters at their fastest speeds do run fast by up to
    a quarter of a stop (the Memorial Church bracket's 1/128 … 1/1024 s frames: 6 … 17 %
    short, a smooth trend with speed). Every time more than 10 % off is named in a note.
    A time within ``snap_tolerance`` of the series is put on it, as the joint fit's are
    (this estimate's own bias, measured on the renderer's brackets: up to 0.8 % per stop
    on 8-bit codes, 0.3 % on 16-bit). Returns the new log times and which frames changed.
    """
    lt = lt.copy()
    changed = np.zeros(lt.size, dtype=bool)
    codes = np.arange(zmax + 1, dtype=np.float64)
    g_lut = np.full(zmax + 1, np.nan)
    g_lut[lo:hi + 1] = fit.g(codes[lo:hi + 1])
    var_lut = noise_lut(fit, lo, hi, zmax)
    t_lo, t_hi = int(np.min(timed)), int(np.max(timed))
    have = set(int(j) for j in timed)
    below = sorted((j for j in rest if j < t_lo), reverse=True)
    above = sorted(j for j in rest if j > t_hi)
    inside = [j for j in rest if t_lo < j < t_hi]
    measured, kept, snapped = [], [], []
    for side, step in ((below, +1), (above, -1), (inside, +1)):
        blocked = False
        for j in side:
            k = j + step if (j + step) in have else j - step
            res = None
            if not blocked and k in have:
                res = time_from_neighbour(planes_sorted[j], planes_sorted[k], lt[k],
                                           lt[k] + hyp[j] - hyp[k], g_lut, var_lut, lo, hi)
            if res is None:
                blocked = side is not inside
                kept.append(names[j])
                continue
            lt_j, n = res
            if abs(math.expm1(lt_j - hyp[j])) > plausible:
                notes.append(f"{names[j]}: measured against {names[k]} it is "
                             f"{100 * math.expm1(lt_j - hyp[j]):+.1f} % off the {series} "
                             f"series, more than {100 * plausible:.0f} % (mislabelled?); kept "
                             "on the series")
                blocked = side is not inside
                continue
            have.add(j)
            if abs(lt_j - hyp[j]) <= snap_tolerance:
                snapped.append(names[j])
                continue
            lt[j] = lt_j
            changed[j] = True
            measured.append(f"{names[j]} {100 * math.expm1(lt_j - hyp[j]):+.1f} % "
                            f"({n} px against {names[k]})")
    if measured:
        notes.append("timed against a neighbour frame (too few mid-range codes for the "
                     "joint fit): " + "; ".join(measured))
    if snapped:
        notes.append("timed against a neighbour frame and within "
                     f"{100 * snap_tolerance:.1f} % of the {series} series, so put on it: "
                     + ", ".join(snapped))
    far = [names[j] for j in np.flatnonzero(changed) if abs(lt[j] - hyp[j]) > 0.1]
    if far:
        notes.append("more than 10 % off the " + series + " series (a shutter running fast "
                     "or slow at these speeds): " + ", ".join(far))
    if kept:
        notes.append("too few usable pixels to time " + ", ".join(kept)
                     + f"; kept on the {series} series")
    return lt, changed
