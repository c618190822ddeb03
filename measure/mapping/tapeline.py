"""The tape line: its roll, its mid-line and the tape's height, on a plane of a tape picture.

*Coarse* (:func:`coarse_line`): the tape is a band of alternating squares whose edges cross
the line perpendicularly. On a block-averaged log image, the gradient component along a
candidate line direction (where it dominates the component across it) is histogrammed
against the offset across the line, for rolls in ±12°: the tape is the angle and offset with
the tallest, narrowest band.

*Refined* (:func:`refine_line`), at full resolution on a strip resampled along the line
(:func:`strip_energy`): in chunks along the line the band of along-line gradient energy is
located by its two half-maximum crossings (:func:`band_edges`, :func:`band_chunks`); a
straight line fitted robustly through the chunk centres on both sides of the centre
(:func:`fit_midline`) gives the roll and offset, up to three times. The band's half-width
is the tape's half-height (per chunk: it changes along the line with the mapping).
:func:`line_range` is where the line runs inside the frame and the image circle.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from measure.errors import TapeNotFound
from measure.mapping.planes import gaussian_filter1d, strip

__all__ = ["LineBounds", "MidLine", "band_chunks", "band_edges", "coarse_line", "fit_midline",
           "line_range", "log_image", "refine_line", "strip_energy"]

MAX_ROLL_DEG = 12.0        # coarse search range for the tape line's roll (brief: up to ±10°)
N_CHUNKS = 32              # chunks along the line for the mid-line refinement
_MAX_ROLL_DEG = MAX_ROLL_DEG
_TAN_40 = float(np.tan(np.radians(40.0)))    # > tan(12.5° + atan(1/2)): see coarse_line
_N_CHUNKS = N_CHUNKS


def log_image(data: np.ndarray) -> np.ndarray:
    """log of a linear image, floored at 1 % of its bright level; NaN stays NaN."""
    vals = data[np.isfinite(data)][::7]
    hi = float(np.percentile(vals, 95)) if vals.size else 1.0
    eps = max(0.01 * hi, 1e-6) if hi > 0 else 1e-6
    with np.errstate(invalid="ignore"):
        return np.log(np.maximum(data, 0) + eps)


def coarse_line(small: np.ndarray, valid_s: np.ndarray, cx: float, cy: float,
                 search_halfwidth: float):
    """Coarse (roll, offset) of the tape line on a block-averaged log image.

    Returns ``(roll_rad, t0, score)``; ``t0`` is the offset of the line from (cx, cy)
    (block pixels) along (−sin ρ, cos ρ).
    """
    lg = np.nan_to_num(small, nan=0.0)
    gy, gx = np.gradient(lg)
    # binary erosion by the 3×3 cross, twice, outside the image counted invalid
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    bad = cv2.erode(valid_s.astype(np.uint8), cross, iterations=2,
                    borderType=cv2.BORDER_CONSTANT, borderValue=0) == 0
    gx[bad] = 0
    gy[bad] = 0
    mag = np.hypot(gx, gy)
    thr = np.percentile(mag[valid_s], 80) if valid_s.any() else 0
    sel = mag > max(thr, 1e-6)
    # only gradients within 26.57° of the line (|g_t| < |g_s|/2) score at a roll; over the
    # rolls tried (±12.5°) none beyond 40° of the x axis does: left out, the sums unchanged
    sel &= np.abs(gy) < _TAN_40 * np.abs(gx)
    yy, xx = np.nonzero(sel)
    gxs, gys = gx[sel], gy[sel]
    dx, dy = xx - cx, yy - cy
    nb = int(2 * search_halfwidth) + 1
    best = (0.0, 0.0, -np.inf)

    def score_at(rho):
        c, s = np.cos(rho), np.sin(rho)
        gs = np.abs(gxs * c + gys * s)
        gt = np.abs(-gxs * s + gys * c)
        wgt = np.maximum(gs - 2 * gt, 0)
        t = -dx * s + dy * c
        ib = np.round(t + search_halfwidth).astype(int)
        ok = (ib >= 0) & (ib < nb)
        hist = np.bincount(ib[ok], weights=wgt[ok], minlength=nb)
        hist = gaussian_filter1d(hist, 0.7)
        k = int(np.argmax(hist))
        base = np.median(hist)
        return float(hist[k] - base), k - search_halfwidth, hist, base

    hist_best = None
    for rho in np.deg2rad(np.arange(-_MAX_ROLL_DEG, _MAX_ROLL_DEG + 1e-9, 0.5)):
        sc, t0, hist, base = score_at(rho)
        if sc > best[2]:
            best, hist_best = (rho, t0, sc), (hist, base)
    rho0 = best[0]
    for rho in rho0 + np.deg2rad(np.arange(-0.5, 0.5001, 0.1)):
        sc, t0, hist, base = score_at(rho)
        if sc > best[2]:
            best, hist_best = (rho, t0, sc), (hist, base)
    # the band's half-width at half maximum (block px)
    halfw = 1.0
    if hist_best is not None:
        hist, base = hist_best
        k = round(best[1] + search_halfwidth)
        half = base + 0.5 * (hist[k] - base)
        a = b = k
        while a > 0 and hist[a - 1] > half:
            a -= 1
        while b < hist.size - 1 and hist[b + 1] > half:
            b += 1
        halfw = 0.5 * (b - a + 1)
    return best[0], best[1], best[2], halfw


def _median(x: np.ndarray) -> float:
    """``np.median`` of a short 1-D array without NaN (the same value; a tenth of the
    call's overhead)."""
    n = x.size
    if n == 0:
        return float("nan")
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    part = np.partition(x, (h - 1, h))
    return float((part[h - 1] + part[h]) / 2)


def _percentile(x: np.ndarray, pct: float) -> float:
    """``np.percentile(x, pct)`` (linear) of a 1-D array without NaN, by one partition."""
    pos = (x.size - 1) * (pct / 100.0)             # numpy's virtual index ("linear")
    lo = int(np.floor(pos))
    hi = min(lo + 1, x.size - 1)
    part = np.partition(x, (lo, hi))
    a, b, frac = part[lo], part[hi], pos - lo
    # numpy's lerp: from the nearer end
    return float(b - (b - a) * (1 - frac) if frac >= 0.5 else a + (b - a) * frac)


def band_edges(p: np.ndarray, t: np.ndarray, t_guess: float):
    """Half-level crossings of a band profile p(t) around the peak nearest ``t_guess``.

    Each side's crossing is at the mean of the band's plateau and that side's own outside
    level (the room above the tape has texture, the table below it has none: a common
    threshold would shift the mid-line). Returns ``(t_lo, t_hi, height)`` or None."""
    if not np.isfinite(p).sum() > 5:
        return None
    q = np.nan_to_num(p, nan=0.0)
    base = _percentile(q, 10.0)
    q = q - base
    k0 = int(np.argmin(np.abs(t - t_guess)))
    lo, hi = max(0, k0 - 6), min(len(q), k0 + 7)
    k = lo + int(np.argmax(q[lo:hi]))
    peak = q[k]
    if peak <= 0:
        return None

    def walk(level_lo, level_hi):
        a = k
        while a > 0 and q[a - 1] > level_lo:
            a -= 1
        b = k
        while b < len(q) - 1 and q[b + 1] > level_hi:
            b += 1
        return a, b

    levl = levh = 0.5 * peak
    a, b = walk(levl, levh)
    if a == 0 or b == len(q) - 1:
        return None
    for _ in range(2):
        width = b - a + 1
        plateau = _median(q[a + width // 4: b - width // 4 + 1])
        gap = max(3, width // 2)
        out_lo = q[max(0, a - gap - width): max(0, a - gap)]
        out_hi = q[b + gap + 1: b + gap + 1 + width]
        cand_l = 0.5 * (plateau + (_median(out_lo) if out_lo.size else 0.0))
        cand_h = 0.5 * (plateau + (_median(out_hi) if out_hi.size else 0.0))
        if not (plateau > cand_l and plateau > cand_h):
            break
        a2, b2 = walk(cand_l, cand_h)
        if a2 == 0 or b2 == len(q) - 1:
            break
        a, b, levl, levh = a2, b2, cand_l, cand_h
    # linear interpolation of the crossings
    t_lo = t[a - 1] + (levl - q[a - 1]) / (q[a] - q[a - 1]) * (t[a] - t[a - 1])
    t_hi = t[b] + (levh - q[b]) / (q[b + 1] - q[b]) * (t[b + 1] - t[b])
    return float(t_lo), float(t_hi), float(peak)


def line_range(ox, oy, roll, *, width_px, height_px, circle, margin_rim, margin_frame):
    """[s_min, s_max] of the line inside the frame (and the circle, where it shows)."""
    c, s = np.cos(roll), np.sin(roll)
    lo, hi = -np.inf, np.inf
    for p0, d, a, b in ((ox, c, -0.5 + margin_frame, width_px - 0.5 - margin_frame),
                        (oy, s, -0.5 + margin_frame, height_px - 0.5 - margin_frame)):
        if abs(d) < 1e-12:
            continue
        t1, t2 = (a - p0) / d, (b - p0) / d
        lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
    cx, cy, r = circle
    if np.isfinite(r):
        # |o + s·u − c|² = (r − m)²
        dx, dy = ox - cx, oy - cy
        bq = dx * c + dy * s
        cq = dx * dx + dy * dy - (r - margin_rim) ** 2
        disc = bq * bq - cq
        if disc > 0:
            lo = max(lo, -bq - np.sqrt(disc))
            hi = min(hi, -bq + np.sqrt(disc))
    return float(lo), float(hi)



@dataclass(frozen=True)
class LineBounds:
    """What bounds a tape line: the frame (sensor px), the image circle ``(cx, cy, r)`` (r NaN
    where none shows) and the margins kept inside the rim and the frame (sensor px)."""

    width_px: int
    height_px: int
    circle: tuple
    margin_rim: float
    margin_frame: float

    def range(self, ox: float, oy: float, roll: float) -> tuple[float, float]:
        """[s_min, s_max] of the line through (ox, oy) at ``roll`` (:func:`line_range`)."""
        return line_range(ox, oy, roll, width_px=self.width_px, height_px=self.height_px,
                          circle=self.circle, margin_rim=self.margin_rim,
                          margin_frame=self.margin_frame)


@dataclass(frozen=True)
class MidLine:
    """The refined tape mid-line: a point (ox, oy) on it, foot of the perpendicular from the
    reference centre; its roll; the tape's half-height per chunk (chunk centres s from the
    point, sorted); the rms scatter of the chunk mid-line offsets about the line (px)."""

    ox: float
    oy: float
    roll: float
    chunk_s: np.ndarray
    chunk_h: np.ndarray
    rms: float


def strip_energy(data_f, ok_f, plane, ox, oy, roll, s_lo, s_hi, t_half, dt):
    """Along-line gradient energy |Δ log| on a strip of the line frame.

    Returns ``(e, t, sm)``: e shape (len(t), len(sm)), t across the line, sm along it (the
    midpoints of the samples, one plane step apart)."""
    step = float(plane.step_px)
    t = np.arange(-t_half, t_half + 1e-9, dt)
    s = np.arange(s_lo, s_hi, step)
    lv = log_image(strip(data_f, ok_f, plane, ox, oy, roll, s, t))
    e = np.abs(np.diff(lv, axis=1))              # along-line gradient, shape (nt, ns−1)
    e = np.where(np.isfinite(e), e, np.nan)
    return e, t, 0.5 * (s[1:] + s[:-1])


def band_chunks(e, t, sm, tc0, hh):
    """The band located in ``N_CHUNKS`` chunks along the line: arrays of chunk centre s,
    band centre t, half-width and peak height (chunks whose band is not found, or is not
    0.4 … 2.5 × the whole strip's half-width ``hh``, are left out)."""
    edges = np.linspace(sm[0], sm[-1], _N_CHUNKS + 1)
    means = _chunk_means(e, np.searchsorted(sm, edges[:-1]), np.searchsorted(sm, edges[1:]))
    cs, ct, ch, cw = [], [], [], []
    for k, (a, b) in enumerate(itertools.pairwise(edges)):
        if means[k] is None:
            continue
        r = band_edges(means[k], t, tc0)
        if r is None:
            continue
        lo_, hi_, pk = r
        hw = 0.5 * (hi_ - lo_)
        if not 0.4 * hh < hw < 2.5 * hh:
            continue
        cs.append(0.5 * (a + b))
        ct.append(0.5 * (lo_ + hi_))
        ch.append(hw)
        cw.append(pk)
    return tuple(map(np.asarray, (cs, ct, ch, cw)))


def _chunk_means(e, lo, hi):
    """The NaN-ignoring mean over the columns [lo_k, hi_k) of ``e`` for each chunk k (the
    chunks adjacent and in order), as a list of (rows,) arrays; None for a chunk of fewer
    than 4 columns. One pass of sums over all chunks (``np.add.reduceat``)."""
    fin = np.isfinite(e)
    idx = np.r_[lo, hi[-1]]
    with np.errstate(invalid="ignore"):
        tot = np.add.reduceat(np.where(fin, e, 0.0), idx, axis=1)
        cnt = np.add.reduceat(fin.astype(np.int32), idx, axis=1)
        mean = tot / cnt
    return [mean[:, k] if hi[k] - lo[k] >= 4 else None for k in range(lo.size)]


def fit_midline(cs, ct, cw, step):
    """Robust straight line t = a + b·s through the chunk centres (4-MAD rejection, weights
    √peak). Returns ``(b, a, used, rms)``."""
    use = np.ones(cs.size, bool)
    for _k in range(5):
        sol = np.polyfit(cs[use], ct[use], 1, w=np.sqrt(cw[use]))
        res = ct - np.polyval(sol, cs)
        mad = 1.4826 * np.median(np.abs(res[use])) + 1e-3 * step
        new = np.abs(res) < 4 * mad
        if new.sum() < 4 or np.array_equal(new, use):
            break
        use = new
    return sol[0], sol[1], use, float(np.sqrt(np.mean(res[use] ** 2)))


def refine_line(data_f, ok_f, plane, ox, oy, roll, *, centre, halfw0_px,
                bounds: LineBounds, image):
    """The mid-line at full resolution from a coarse line through (ox, oy) at ``roll``.

    Parameters
    ----------
    data_f, ok_f : ndarray, ndarray or None
        The plane's data with invalid pixels zeroed, and its validity as float (None: all).
    plane : Plane
        For its coordinates.
    ox, oy, roll : float
        The coarse line.
    centre : (float, float)
        The reference centre (circle, or frame): the returned point is the foot of the
        perpendicular from it.
    halfw0_px : float
        Half-height of the first strip across the line, sensor px (from the coarse band).
    bounds : LineBounds
        The frame, the circle and the margins: the usable range of each line tried.
    image : str
        For messages.

    Returns
    -------
    MidLine

    Raises
    ------
    TapeNotFound
        The line leaves the picture, or no band (or too short a band) is found on it.
    """
    step = float(plane.step_px)
    width_px, height_px = bounds.width_px, bounds.height_px
    ccx, ccy = centre
    hh = None
    chunk_s = chunk_h = np.zeros(0)
    rms = np.nan
    for _it in range(3):
        s_lo, s_hi = bounds.range(ox, oy, roll)
        if not s_hi - s_lo > 20 * step:
            raise TapeNotFound(image, "the tape line does not cross the picture")
        t_half = max(3.0 * hh, 12 * step) if hh else halfw0_px
        t_half = min(t_half, 0.25 * min(width_px, height_px))
        dt = 0.5 * step if hh is None or hh > 4 * step else 0.25 * step
        e, t, sm = strip_energy(data_f, ok_f, plane, ox, oy, roll, s_lo, s_hi, t_half, dt)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN rows → NaN
            whole = np.nanmean(e, axis=1)
        be = band_edges(whole, t, 0.0)
        if be is None:
            raise TapeNotFound(image, "no band of alternating squares")
        hh = 0.5 * (be[1] - be[0])
        if hh < 0.7 * step:
            raise TapeNotFound(image, "no band of alternating squares")
        cs, ct, ch, cw = band_chunks(e, t, sm, 0.5 * (be[0] + be[1]), hh)
        if cs.size < 4:
            raise TapeNotFound(image, "the band of squares is too short")
        b_sl, a_off, use, rms = fit_midline(cs, ct, cw, step)
        # new line: offset a_off at s=0, slope b_sl
        ox, oy = ox - np.sin(roll) * a_off, oy + np.cos(roll) * a_off
        roll = roll + np.arctan(b_sl)
        # re-foot the origin at the perpendicular from the centre
        c_, s_ = np.cos(roll), np.sin(roll)
        along = (ccx - ox) * c_ + (ccy - oy) * s_
        ox, oy = ox + along * c_, oy + along * s_
        chunk_s, chunk_h = cs[use] - along, ch[use]
        if abs(a_off) < 0.01 * step and abs(b_sl) * (s_hi - s_lo) < 0.02 * step:
            break
    order = np.argsort(chunk_s)
    return MidLine(ox=ox, oy=oy, roll=roll, chunk_s=chunk_s[order], chunk_h=chunk_h[order],
                   rms=rms)
