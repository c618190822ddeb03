"""Sub-pixel checker edges along the tape line: :func:`find_edges` → :class:`EdgeSet`.

Every black/white transition of the tape is located by fitting a model of the blurred
step to the plane's own pixels (no interpolated profile, no threshold crossing):

    I(s, t) = [a + b·B(s − s0 − λ·t − κ·t²; w, A)]·(1 + g·(s − s_c)/h_w)

where (s, t) are a pixel centre's coordinates along and across the tape line (sensor px),
``B(u; w, A) = (1/A)∫_{u−A/2}^{u+A/2} erf(v / (√2·w)) dv`` is a Gaussian-blurred unit step
integrated over the pixel's footprint A (the plane's step, sensor px) in closed form,
``a, b`` are the levels and ``g`` the lens's falloff (multiplicative, linear) across the
window of half-width ``h_w``, ``w`` the blur and ``s0`` the edge's crossing of the tape's
mid-line. The tape's vertical edges are images of vertical world lines: they cross the
mid-line perpendicularly but bend away from it, so the crossing s0 is extrapolated to
t = 0 with the quadratic term ``κ·t²`` rather than averaged over the rows (λ absorbs a
small error in the line's roll).
κ changes smoothly along the tape: it is fitted per edge first, then replaced by a robust
smooth trend κ(s) over all edges and the edges refitted with it fixed (the same result
with a much smaller variance of s0).

The fits are damped Gauss–Newton (Levenberg–Marquardt) steps, batched over all edges
(:mod:`measure.mapping.stepfit`). The 1σ of s0 comes from the fit's covariance scaled by
its residuals (white noise assumed: JPEG's correlated noise makes it somewhat optimistic).

Edges are first detected as extrema of the along-line derivative of the log profile
(the mean over the middle of the tape's height), then each is fitted in a window reaching
half-way to its neighbours. Edges are dropped (skipped, the rest kept) when the window is
mostly invalid (saturated, masked), reaches beyond the usable range (field stop, frame),
the fit fails or is implausible (blur, shift, uncertainty), or the levels of the two sides
disagree with the black and white levels of the tape around it (an occluder, a stray
object).

The steps of :func:`find_edges`, in order: :func:`detect_transitions` (the profile's
extrema), :func:`edge_windows` (half-way to the neighbours, inside the usable range),
:func:`gather_windows` (each window's pixels), :func:`fit_free` (pass 1, everything free,
then the smooth trends of κ and the blur), :func:`fit_fixed` (pass 2, κ and the blur held
to their trends), :func:`screen_edges` (the reasons an edge is dropped) and
:func:`k_hints`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from measure.errors import TapeNotFound
from measure.mapping.geometry import ImageGeometry, plane_arrays, resample_line_frame
from measure.mapping.planes import gaussian_filter1d, zeroed
from measure.mapping.stepfit import N_PARAMS as N_STEP_PARAMS
from measure.mapping.stepfit import fit_steps, step_model

__all__ = ["EdgeSeed", "EdgeSet", "Windows", "detect_transitions", "edge_windows",
           "find_edges", "find_peaks", "fit_fixed", "fit_free", "fit_seeded", "gather_windows",
           "k_hints", "screen_edges", "step_model", "trace_edges"]

_ROW_FRACTION = 0.8        # rows used: |t| ≤ this × the tape's half-height (away from borders)
_PROFILE_FRACTION = 0.6    # rows averaged for detection
_MIN_EDGES = 6             # fewer accepted edges than this: no tape
_LEVEL_TOL_LOG = 0.7       # |log bright level − its trend| above this (or 5 MAD): not the tape
                           # (loose: a steep falloff knee near the stop bends the trend)
_RATIO_TOL = 0.05          # |dark/bright − its trend| above this (or 5 MAD): not the tape
_MAX_SIGMA_PX = 0.5        # edges less certain than this are dropped
_SIGMA_RATIO = 5.0         # ... and those this much less certain than their neighbours


@dataclass(frozen=True)
class EdgeSet:
    """The tape's edges in one image, positions along its mid-line.

    Attributes
    ----------
    image, channel : str
        Which file and colour plane.
    origin_x_px, origin_y_px : float
        The point of the mid-line that s is measured from (sensor px).
    roll_rad : float
        The line's angle from +x toward +y; s grows along (cos roll, sin roll).
    s_px : ndarray, shape (N,)
        Signed edge positions along the line (sensor px), increasing.
    sigma_px : ndarray, shape (N,)
        1σ of each position, from the fit's residuals.
    polarity : ndarray of int, shape (N,)
        +1 where the image goes dark → bright with increasing s, −1 otherwise.
    contrast : ndarray, shape (N,)
        Michelson contrast (bright − dark)/(bright + dark) of the two sides.
    width_px : ndarray, shape (N,)
        Fitted Gaussian blur σ of the edge (sensor px; the pixel footprint excluded).
    kappa_per_px : ndarray, shape (N,)
        Curvature κ used (s = s0 + λt + κt², per sensor px).
    level_dark, level_bright : ndarray, shape (N,)
        Fitted linear levels of the two sides.
    rms_residual : ndarray, shape (N,)
        Rms fit residual relative to (bright − dark).
    n_pixels : ndarray of int, shape (N,)
        Pixels in each fit.
    k_hint : ndarray of int, shape (N,)
        Consecutive edge count from the first edge, with gaps (missing or skipped edges)
        counted from the local spacing: a hint for the fit's k indexing, not a truth.
    rejected_s_px : ndarray, shape (M,)
        Positions of detected transitions that were skipped (diagnostic).
    rejected_reason : tuple of str, shape (M,)
    tape_halfheight_px : float
        From the geometry.
    """

    image: str
    channel: str
    origin_x_px: float
    origin_y_px: float
    roll_rad: float
    s_px: np.ndarray
    sigma_px: np.ndarray
    polarity: np.ndarray
    contrast: np.ndarray
    width_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    kappa_per_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    level_dark: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    level_bright: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    rms_residual: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    n_pixels: np.ndarray = field(default_factory=lambda: np.zeros(0, int), repr=False)
    k_hint: np.ndarray = field(default_factory=lambda: np.zeros(0, int), repr=False)
    rejected_s_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    rejected_reason: tuple = ()
    tape_halfheight_px: float = float("nan")

    @property
    def n(self) -> int:
        """Number of edges."""
        return int(self.s_px.size)

    def xy_px(self) -> np.ndarray:
        """Sensor (x, y) of the edges on the mid-line, shape (N, 2)."""
        c, s = np.cos(self.roll_rad), np.sin(self.roll_rad)
        return np.column_stack([self.origin_x_px + c * self.s_px,
                                self.origin_y_px + s * self.s_px])


# --------------------------------------------------------------------------------------
# detection


def _profile(data_f, ok_f, plane, geometry, s):
    """Mean of the plane over the middle of the tape's height at along-line positions s."""
    hh = geometry.halfheight_at(s)
    fr = np.linspace(-_PROFILE_FRACTION, _PROFILE_FRACTION, 7)
    tt = hh[None, :] * fr[:, None]                  # shape (7, ns)
    ss = np.broadcast_to(s[None, :], tt.shape)
    v = resample_line_frame(data_f, ok_f, plane, geometry.line_x_px, geometry.line_y_px,
                            geometry.roll_rad, ss, tt)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)     # all-invalid columns → NaN
        # the mean, and the means of the rows on either side of the mid-line (their
        # difference is noise only: the edges are symmetric about the mid-line)
        return np.nanmean(v, axis=0), np.nanmean(v[:3], axis=0), np.nanmean(v[4:], axis=0)


def find_peaks(x, *, height: float, distance: int = 1) -> np.ndarray:
    """Indices of the local maxima of ``x`` at least ``height`` high and ``distance`` apart.

    The peaks of ``scipy.signal.find_peaks(x, height=height, distance=distance)`` (a flat
    top's middle sample; of two peaks closer than ``distance`` samples the higher kept),
    without importing scipy.signal (which costs ~2 s: it imports scipy.stats).

    Examples
    --------
    >>> find_peaks(np.array([0, 2, 1, 3, 3, 0, 1, 0.5]), height=1.5, distance=1).tolist()
    [1, 3]
    """
    x = np.asarray(x, dtype=float)
    step = np.diff(x)
    moves = np.flatnonzero(step)                 # x[i + 1] != x[i]
    top = (step[moves[:-1]] > 0) & (step[moves[1:]] < 0)
    peaks = (moves[:-1][top] + 1 + moves[1:][top]) // 2
    peaks = peaks[x[peaks] >= height]
    if distance <= 1 or peaks.size < 2:
        return peaks
    keep = np.ones(peaks.size, dtype=bool)
    for j in np.argsort(x[peaks])[::-1]:         # highest first, as scipy does
        if keep[j]:
            near = np.abs(peaks - peaks[j]) < distance
            near[j] = False
            keep &= ~near
    return peaks[keep]


def _detect(prof, prof_a, prof_b, ds, step):
    """Candidate edges: extrema of d(log profile)/ds. Returns (indices, signs, strength)."""
    good = np.isfinite(prof) & np.isfinite(prof_a) & np.isfinite(prof_b)
    if good.sum() < 10:
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    hi = np.nanpercentile(prof[good], 95)
    eps = max(0.01 * hi, 1e-9) if hi > 0 else 1e-9
    sig = max(1.0, 0.5 * step) / ds
    idx = np.arange(prof.size)

    def dlog(p):
        lp = np.log(np.maximum(np.nan_to_num(p, nan=0.0), 0) + eps)
        lp = np.interp(idx, idx[good], lp[good])    # invalid stretches give no edges
        out = gaussian_filter1d(lp, sig, order=1) / ds   # per sensor px
        out[~good] = 0
        return out

    d = dlog(prof)
    ad = np.abs(d)
    # the noise of d: half the spread of the difference of the two half-profiles
    dd = dlog(prof_a) - dlog(prof_b)
    noise = 0.5 * 1.4826 * np.median(np.abs(dd[good])) + 1e-12
    pk = find_peaks(ad, height=6 * noise, distance=max(1, int(1.5 / ds)))
    if pk.size == 0:
        return pk, np.zeros(0), np.zeros(0)
    heights = ad[pk]
    thr = max(0.2 * np.percentile(heights, 90), 6 * noise)
    keep = heights > thr
    pk, heights = pk[keep], heights[keep]
    return pk, np.sign(d[pk]), heights


# --------------------------------------------------------------------------------------
# robust trends along the tape


def _robust_trend(x, y, wgt, deg, n_iter=4):
    """Weighted polynomial trend of y(x) with 3.5-MAD rejection; returns the trend at x."""
    use = np.isfinite(y) & np.isfinite(wgt)
    scale = max(np.abs(x).max(), 1e-9)
    xs = x / scale
    fit = np.zeros_like(y)
    for _ in range(n_iter):
        if use.sum() <= deg + 2:
            return np.full_like(y, np.median(y[use]) if use.any() else 0.0)
        co = np.polyfit(xs[use], y[use], deg, w=np.sqrt(wgt[use]))
        fit = np.polyval(co, xs)
        r = (y - fit) * np.sqrt(wgt)
        mad = 1.4826 * np.median(np.abs(r[use])) + 1e-300
        new = np.isfinite(y) & (np.abs(r) < 3.5 * mad)
        if np.array_equal(new, use):
            break
        use = new
    return fit


def _neighbours(s, sign):
    """Positions of each edge's neighbours of opposite polarity (±1e9 where there is none)."""
    far = 1e9
    prev = np.r_[-far, s[:-1]]
    nxt = np.r_[s[1:], far]
    prev[1:][sign[:-1] == sign[1:]] = -far
    nxt[:-1][sign[1:] == sign[:-1]] = far
    return prev, nxt


def _running_line(s, y, half):
    """Each y predicted from a straight line through its ±half neighbours (itself left out;
    the median of the two-point slopes through the neighbours' median, robust to one or
    two occluded neighbours)."""
    n = y.size
    out = np.empty(n)
    full = np.arange(half, n - half)                # rows with all 2·half neighbours
    if full.size:
        off = np.r_[-half:0, 1:half + 1]
        nb = full[:, None] + off[None, :]
        sj, yj = s[nb], y[nb]
        sm, ym = np.median(sj, axis=1), np.median(yj, axis=1)
        ds = sj - sm[:, None]
        ok = np.abs(ds) > 1e-9
        with np.errstate(invalid="ignore", divide="ignore"):
            slopes = np.where(ok, (yj - ym[:, None]) / np.where(ok, ds, 1.0), np.nan)
        slope = _row_nanmedian(slopes)
        out[full] = ym + slope * (s[full] - sm)
    for i in np.setdiff1d(np.arange(n), full):     # the ends: fewer neighbours
        j = np.r_[max(0, i - half):i, i + 1:min(n, i + half + 1)]
        if j.size < 2:
            out[i] = y[j].mean() if j.size else y[i]
            continue
        sm, ym = np.median(s[j]), np.median(y[j])
        ds = s[j] - sm
        ok = np.abs(ds) > 1e-9
        slope = float(np.median((y[j][ok] - ym) / ds[ok])) if ok.any() else 0.0
        out[i] = ym + slope * (s[i] - sm)
    return out


def _row_nanmedian(a):
    """The median of each row's finite values (0 where there is none), as np.median of them."""
    srt = np.sort(a, axis=1)                        # NaN sorts last
    cnt = np.isfinite(a).sum(axis=1)
    rows = np.arange(a.shape[0])
    lo = srt[rows, np.maximum((cnt - 1) // 2, 0)]
    hi = srt[rows, np.maximum(cnt // 2, 0)]
    return np.where(cnt > 0, np.where(cnt % 2 == 1, lo, (lo + hi) / 2), 0.0)


def _running_median(x, half):
    """The median of each x and its ±half neighbours (fewer at the ends)."""
    n = x.size
    out = np.empty(n)
    full = np.arange(half, n - half)
    if full.size:
        out[full] = np.median(np.lib.stride_tricks.sliding_window_view(x, 2 * half + 1),
                              axis=1)
    for i in np.setdiff1d(np.arange(n), full):
        out[i] = np.median(x[max(0, i - half): i + half + 1])
    return out


# --------------------------------------------------------------------------------------
# the steps of find_edges


class Windows(NamedTuple):
    """Pixels of every edge's window, padded to the largest (weight 0 on the padding):
    along-line s, across-line t, value z and weight, each shape (E, n); and the fraction of
    each window's pixels that are valid (E,)."""

    s: np.ndarray
    t: np.ndarray
    z: np.ndarray
    w: np.ndarray
    frac: np.ndarray


def detect_transitions(data_f, ok_f, plane, geometry: ImageGeometry, *, image: str):
    """Candidate edges along the usable range: positions (sensor px) and polarities.

    The profile (the mean over the middle of the tape's height, every half plane step) is
    differentiated in log; its extrema above the noise are the transitions.

    Raises
    ------
    TapeNotFound
        Fewer than a handful of transitions.
    """
    step = float(plane.step_px)
    ds = 0.5 * step
    s_grid = np.arange(geometry.s_min_px, geometry.s_max_px + 1e-9, ds)
    prof, prof_a, prof_b = _profile(data_f, ok_f, plane, geometry, s_grid)
    pk, sign, _strength = _detect(prof, prof_a, prof_b, ds, step)
    if pk.size < _MIN_EDGES:
        raise TapeNotFound(image, f"only {pk.size} transitions along the tape line")
    return s_grid[pk], sign


def edge_windows(s_det, geometry: ImageGeometry, step: float):
    """Each edge's window: half-width (half-way to the nearer neighbour), the tape's
    half-height there, and whether the whole window lies in the usable range (and is at
    least a plane step wide)."""
    gaps = np.diff(s_det)
    d_prev = np.concatenate([[np.inf], gaps])
    d_next = np.concatenate([gaps, [np.inf]])
    dmin = np.minimum(d_prev, d_next)
    dmin[~np.isfinite(dmin)] = np.median(gaps)
    hw = 0.5 * dmin
    hh = geometry.halfheight_at(s_det)
    inside = (s_det - hw >= geometry.s_min_px) & (s_det + hw <= geometry.s_max_px) & \
        (hw >= 1.0 * step)
    return hw, hh, inside


def _window_boxes(plane, geometry: ImageGeometry, s_centre, halfw, tmax, shape):
    """Each window's bounding box in plane indices: (i0, i1, j0, j1) arrays, inclusive."""
    step = float(plane.step_px)
    h, w = shape
    c, sn = np.cos(geometry.roll_rad), np.sin(geometry.roll_rad)
    cx_ = geometry.line_x_px + c * s_centre
    cy_ = geometry.line_y_px + sn * s_centre
    ext = halfw * abs(c) + tmax * abs(sn) + step
    eyt = halfw * abs(sn) + tmax * abs(c) + step
    j0 = np.maximum(0, np.floor((cx_ - ext - plane.x0_px) / step).astype(int))
    j1 = np.minimum(w - 1, np.ceil((cx_ + ext - plane.x0_px) / step).astype(int))
    i0 = np.maximum(0, np.floor((cy_ - eyt - plane.y0_px) / step).astype(int))
    i1 = np.minimum(h - 1, np.ceil((cy_ + eyt - plane.y0_px) / step).astype(int))
    return i0, i1, j0, j1


def gather_windows(data, valid, plane, geometry: ImageGeometry, s_centre, halfw, hh,
                   row_fraction: float) -> Windows:
    """The valid pixels of each window |s − s_centre| ≤ halfw, |t| ≤ row_fraction·hh.

    All windows at once: every box is laid out on one (E, rows, cols) grid of the largest
    box (cells past a box's own size masked), the pixels of each window then packed to the
    row's start in the box's row-major order (as one window at a time would list them)."""
    step = float(plane.step_px)
    s_centre, halfw = np.asarray(s_centre, float), np.asarray(halfw, float)
    tmax = row_fraction * np.asarray(hh, float)
    i0, i1, j0, j1 = _window_boxes(plane, geometry, s_centre, halfw, tmax, data.shape)
    nr, nc = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    ne = s_centre.size
    ii = i0[:, None, None] + np.arange(max(1, nr.max(initial=1)))[None, :, None]
    jj = j0[:, None, None] + np.arange(max(1, nc.max(initial=1)))[None, None, :]
    in_box = (ii <= i1[:, None, None]) & (jj <= j1[:, None, None])
    ii, jj = np.minimum(ii, data.shape[0] - 1), np.minimum(jj, data.shape[1] - 1)
    c, sn = np.cos(geometry.roll_rad), np.sin(geometry.roll_rad)
    dx = (plane.x0_px + step * jj) - geometry.line_x_px
    dy = (plane.y0_px + step * ii) - geometry.line_y_px
    sp = c * dx + sn * dy
    tp = -sn * dx + c * dy
    inwin = in_box & (np.abs(sp - s_centre[:, None, None]) <= halfw[:, None, None]) & \
        (np.abs(tp) <= tmax[:, None, None])
    ok = (inwin & valid[ii, jj]).reshape(ne, -1)
    n_all, k = inwin.reshape(ne, -1).sum(1), ok.sum(1)
    n_max = max(1, int(k.max(initial=0)))
    rows, cols = np.nonzero(ok)
    pos = (np.cumsum(ok, axis=1) - 1)[rows, cols]
    S = np.repeat(s_centre[:, None], n_max, axis=1)
    T, Z, W = np.zeros((ne, n_max)), np.zeros((ne, n_max)), np.zeros((ne, n_max))
    S[rows, pos] = sp.reshape(ne, -1)[rows, cols]
    T[rows, pos] = tp.reshape(ne, -1)[rows, cols]
    Z[rows, pos] = data[ii, jj].reshape(ne, -1)[rows, cols].astype(float)
    W[rows, pos] = 1.0
    frac = np.where(n_all > 0, k / np.maximum(n_all, 1), 0.0)
    return Windows(S, T, Z, W, frac)


#: the least second difference of log bright level that flags a knee of the falloff (2 %)
_KNEE_TOL = 0.02


def _bright_levels(win: Windows, p):
    """Each window's bright level, a + |b|, in the window's own units."""
    return (np.abs(p[:, 3]) + np.abs(p[:, 4])) * _normalised(win)[1][:, 0]


def _normalised(win: Windows):
    """The window values over each window's largest |value| (levels of order 1), the scale."""
    scale = np.maximum(np.abs(win.z).max(1, initial=0.0), 1e-30)[:, None]
    return win.z / scale, scale


def _start(S, Z, W, sgn, sc, step):
    """Start parameters: s0 at the window centre, a blur of ~0.4 plane steps, the levels
    from the two halves' means (b given the detected polarity)."""
    ne = S.shape[0]
    p0 = np.zeros((ne, 7))
    p0[:, 0] = sc
    p0[:, 2] = np.log(max(0.8, 0.4 * step))
    wsum = np.maximum(W.sum(1), 1)
    left = (sc[:, None] > S) & (W > 0)
    right = (sc[:, None] <= S) & (W > 0)
    zl = np.where(left, Z, 0).sum(1) / np.maximum(left.sum(1), 1)
    zr = np.where(right, Z, 0).sum(1) / np.maximum(right.sum(1), 1)
    p0[:, 3] = (Z * W).sum(1) / wsum
    p0[:, 4] = 0.5 * (zr - zl)
    bad = np.sign(p0[:, 4]) != sgn
    p0[bad, 4] = sgn[bad] * np.maximum(np.abs(p0[bad, 4]), 1e-6)
    return p0


def fit_free(win: Windows, s_det, sign, hw, step: float):
    """Pass 1: every parameter free; then the smooth trends of κ and the blur along the tape.

    Returns ``(p1, good1, kappa, log_w)``: the pass-1 parameters (E, 7), which fits are
    sound, and κ and log w per edge from robust polynomial trends over the sound ones
    (the small squares near the rim, where blur and amplitude trade off, get the blur of
    their neighbours).
    """
    Zn, _scale = _normalised(win)
    p0 = _start(win.s, Zn, win.w, sign, s_det, step)
    return _pass_one(win, Zn, p0, s_det, sign, hw, step)


def falloff_knee(s, bright, good, tol: float = _KNEE_TOL):
    """Edges whose windows a knee of the falloff bends across (as mechanical vignetting
    does near the rim), and their neighbours.

    The bright level of consecutive sound edges follows the lens's falloff times the
    squares' print; its second difference in log is small where the falloff is smooth and
    jumps at a knee. An edge is flagged where that exceeds ``tol`` and six robust spreads of
    all of them (the print's square-to-square variation). On renders whose falloff drops
    20 % over 2° (88–90°), the linear shade left the three edges there 0.01–0.05 px inward
    (z −2 to −9; the pupil offset read 0.2 mm short); a quadratic shade on the flagged
    windows brought the edges' rms z from 1.76 to 1.21 (docs/method.md).

    >>> s = np.arange(10.0); b = np.r_[np.ones(7), 0.9, 0.7, 0.6] * (1 + 1e-3 * (-1) ** s)
    >>> np.flatnonzero(falloff_knee(s, b, np.ones(10, bool))).tolist()
    [5, 6, 7, 8, 9]
    """
    out = np.zeros(s.size, bool)
    idx = np.flatnonzero(good & (bright > 0))
    idx = idx[np.argsort(s[idx])]
    if idx.size < 3:
        return out
    lb = np.log(bright[idx])
    d2 = np.abs(lb[2:] - 2 * lb[1:-1] + lb[:-2])
    hit = np.flatnonzero(d2 > max(tol, 6 * 1.4826 * float(np.median(d2)))) + 1
    for k in (-1, 0, 1):
        out[idx[np.clip(hit + k, 0, idx.size - 1)]] = True
    return out


def fit_fixed(win: Windows, s_c, sign, hw, step: float, p1, good1, kappa, log_w,
              curved: bool = False):
    """Pass 2, on windows re-centred on the pass-1 positions ``s_c``: κ and the blur held to
    their trends, the position, λ, the levels and the falloff free (``curved``: with the
    falloff's curvature across the window too).

    Returns ``(p2, sigma_s0, rss, scale)``: parameters (E, 7) (levels normalised by
    ``scale`` (E, 1)), the 1σ of s0 and the residual sum of squares.
    """
    Zn, scale = _normalised(win)
    p0 = _start(win.s, Zn, win.w, sign, s_c, step)
    if curved:
        p0 = np.c_[p0, np.zeros(p0.shape[0])]
    p0[good1, :6] = p1[good1, :6]
    # (a start only: the shading slope refers to the old window centre)
    p0[:, 2] = log_w
    p0[:, 6] = kappa
    s_prev, s_next = _neighbours(s_c, sign)
    mult = (hw >= 4.0 * step).astype(float)
    free = (0, 1, 3, 4, 5, 7) if curved else (0, 1, 3, 4, 5)
    p2, cov2, rss2, _dof2, ok2 = fit_steps(p0, win.s, win.t, Zn, win.w, s_c, hw, step,
                                           s_prev, s_next, free=free, mult=mult)
    return p2[:, :7], np.sqrt(np.abs(cov2[:, 0, 0])), rss2, scale, ok2


def _level_outliers(s0, lv_lo, lv_hi, cand):
    """Edges whose levels are unlike the tape's squares around them (an occluder): the
    dark/bright ratio off its running median, or the log bright level off its running
    line (the bright level follows the lens's falloff, slowly; the dark one is too noisy)."""
    idx = np.nonzero(cand)[0]
    half = 4
    q_db = lv_lo[idx] / np.maximum(lv_hi[idx], 1e-30)
    lh = np.log(np.maximum(lv_hi[idx], 1e-30))
    off = np.zeros(s0.size, bool)
    dq = q_db - _running_median(q_db, half)
    dl = lh - _running_line(s0[idx], lh, half)
    tol_q = max(_RATIO_TOL, 5 * 1.4826 * float(np.median(np.abs(dq))))
    tol_l = max(_LEVEL_TOL_LOG, 5 * 1.4826 * float(np.median(np.abs(dl))))
    off[idx] = (np.abs(dq) > tol_q) | (np.abs(dl) > tol_l)
    return off


def screen_edges(*, ok, frac, n_obs, s0, s_c, hw, s_lo, s_hi, b, sign, wfit, sig, contrast,
                 lv_lo, lv_hi) -> np.ndarray:
    """Why each fitted edge is dropped ("" where it is kept), first reason only."""
    reasons = np.full(s0.size, "", dtype=object)

    def flag(mask, why):
        m = mask & (reasons == "")
        reasons[m] = why

    flag(~ok, "fit failed")
    flag(frac < 0.8, "window mostly invalid (saturated or masked)")
    flag(n_obs < 10, "too few pixels")
    flag(np.abs(s0 - s_c) > 0.5 * hw, "fit left its window")
    flag((s0 < s_lo) | (s0 > s_hi), "outside the usable range")
    flag(np.sign(b) != sign, "polarity flipped")
    flag(~((wfit > 0.05) & (wfit < 0.8 * hw)), "implausible blur")
    flag(~(np.isfinite(sig) & (sig < _MAX_SIGMA_PX)), "uncertain")
    flag(~(contrast > 0.05), "low contrast")
    cand = reasons == ""
    if cand.sum() >= 5:
        flag(_level_outliers(s0, lv_lo, lv_hi, cand),
             "levels unlike the tape's squares (occluded?)")
        # a tape edge fits about as well as its neighbours; a boundary of some other object
        # next to a square (a board, a cable) fits the step model far worse
        idx = np.nonzero(reasons == "")[0]
        if idx.size >= 5:
            bad = np.zeros(s0.size, bool)
            bad[idx] = sig[idx] > _SIGMA_RATIO * _running_median(sig[idx], 4)
            flag(bad, "fits far worse than its neighbours")
    return reasons


def k_hints(s_out) -> np.ndarray:
    """Consecutive edge count from the first edge, gaps counted in the local spacing."""
    gaps = np.diff(s_out)
    loc = np.array([np.median(gaps[max(0, i - 3): i + 4]) for i in range(gaps.size)])
    steps = np.maximum(1, np.round(gaps / np.maximum(loc, 1e-9))).astype(int)
    return np.concatenate([[0], np.cumsum(steps)])


class EdgeSeed(NamedTuple):
    """What one channel's edge fit of a picture hands the other channels of the same
    picture (:func:`trace_edges`): the windows (detected positions, polarities, half-widths,
    the tape's half-height, the re-centred window centres ``s_c``), the detections already
    rejected, the κ trend, the final parameters (E, 7), which final fits are finite and
    which windows a knee of the falloff bends (all per detected edge, in detection
    order)."""

    s_det: np.ndarray
    sign: np.ndarray
    hw: np.ndarray
    hh: np.ndarray
    s_c: np.ndarray
    kappa: np.ndarray
    p2: np.ndarray
    ok: np.ndarray
    knee: np.ndarray
    rejected_s_px: tuple
    rejected_reason: tuple


def fit_seeded(win: Windows, s_c, sign, hw, step: float, kappa):
    """A colour channel's pass 1 on windows centred on another channel's pass-1 positions
    ``s_c`` (of the same picture), κ starting from that channel's trend; then this
    channel's own trends of κ and the blur (the colour planes bend differently: JPEG's
    chroma planes, the demosaicing).

    Returns ``(p1, good1, kappa, log_w)`` as :func:`fit_free` does."""
    Zn, _scale = _normalised(win)
    p0 = _start(win.s, Zn, win.w, sign, s_c, step)
    p0[:, 6] = kappa
    return _pass_one(win, Zn, p0, s_c, sign, hw, step)


def _pass_one(win: Windows, Zn, p0, s_c, sign, hw, step):
    """Pass 1 from ``p0`` on windows centred on ``s_c``, and the trends of κ and the blur."""
    s_prev, s_next = _neighbours(s_c, sign)
    mult = (hw >= 4.0 * step).astype(float)
    p1, cov1, _rss1, _dof1, ok1 = fit_steps(p0, win.s, win.t, Zn, win.w, s_c, hw, step,
                                            s_prev, s_next, free=range(7), mult=mult)
    sig_k = np.sqrt(np.abs(cov1[:, 6, 6]))
    sig_w = np.sqrt(np.abs(cov1[:, 2, 2]))
    good1 = ok1 & (win.frac >= 0.8) & (np.abs(p1[:, 0] - s_c) < 0.5 * hw) & \
        np.isfinite(sig_k) & (sig_k > 0) & np.isfinite(sig_w) & (sig_w > 0) & \
        (p1[:, 2] > np.log(0.05)) & (p1[:, 2] < np.log(hw))
    kap_all = _trend_at(s_c, p1[:, 0], p1[:, 6], sig_k, good1, np.zeros(s_c.size))
    lw_all = _trend_at(s_c, p1[:, 0], p1[:, 2], sig_w, good1,
                       np.full(s_c.size, np.log(max(0.8, 0.4 * step))))
    return p1, good1, kap_all, lw_all


def _trend_at(s_det, s_fit, y, sig, good, default):
    """The robust polynomial trend of ``y`` over the sound fits (weights 1/σ², degree from
    their number, up to 5) at every ``s_det``; ``default`` where fewer than 8 are sound."""
    if good.sum() < 8:
        return default
    deg = min(5, max(1, int(good.sum()) // 8))
    sg = s_fit[good]
    o = np.argsort(sg)
    tr = _robust_trend(sg, y[good], 1.0 / sig[good] ** 2, deg=deg)
    return np.interp(s_det, sg[o], tr[o])


def _fit_final(win: Windows, s_c, sign, hw, step, p1, good1, kappa, log_w, knee):
    """Pass 2 (:func:`fit_fixed`) on every window, the ones a knee of the falloff bends
    with the curved shade (each window fitted once, with its own model)."""
    ne = s_c.size
    p2, sig, rss2 = np.zeros((ne, N_STEP_PARAMS)), np.zeros(ne), np.zeros(ne)
    scale, ok2 = np.ones((ne, 1)), np.zeros(ne, dtype=bool)
    for sel, curved in ((~knee, False), (knee, True)):
        if not sel.any():
            continue
        part = fit_fixed(Windows(*(a[sel] for a in win)), s_c[sel], sign[sel], hw[sel], step,
                         p1[sel], good1[sel], kappa[sel], log_w[sel], curved=curved)
        for whole, piece in zip((p2, sig, rss2, scale, ok2), part, strict=True):
            whole[sel] = piece
    return p2, sig, rss2, scale, ok2


def _windows_of(data_f, ok_f, plane, geometry, image):
    """Detection and windows: ``(s_det, sign, hw, hh, rejected_s, rejected_why)``."""
    s_det, sign = detect_transitions(data_f, ok_f, plane, geometry, image=image)
    hw, hh, inside = edge_windows(s_det, geometry, float(plane.step_px))
    rejected_s = tuple(float(v) for v in s_det[~inside])
    rejected_why = ("window outside the usable range or too narrow",) * len(rejected_s)
    s_det, sign, hw, hh = s_det[inside], sign[inside], hw[inside], hh[inside]
    if s_det.size < _MIN_EDGES:
        raise TapeNotFound(image, f"only {s_det.size} transitions inside the usable range")
    return s_det, sign, hw, hh, rejected_s, rejected_why


def find_edges(plane, geometry: ImageGeometry, *, image: str = "mapping/m00.jpg",
               channel: str = "green", row_fraction: float = _ROW_FRACTION,
               like: EdgeSeed | None = None) -> EdgeSet:
    """Every black/white transition along the tape, to a fraction of a pixel.

    Parameters
    ----------
    plane : Plane
        The linear plane the geometry was found on (or another channel of the same frame):
        ``data`` (H, W) float, ``valid`` or None, ``x0_px``, ``y0_px``, ``step_px``.
    geometry : ImageGeometry
        From :func:`measure.mapping.geometry.find_geometry`.
    image, channel : str
        Names carried into the result and the messages.
    row_fraction : float
        The edge model's sampling across the tape: pixel rows with |t| up to this fraction
        of the tape's half-height enter each edge fit (``measure bench`` sweeps it; more
        rows, more pixels per edge, slower fits).
    like : EdgeSeed, optional
        Another channel's fit of the same picture (:func:`trace_edges`): its transitions
        and windows are used, its κ trend held, and the fits start from its parameters
        (a colour channel's edges move by a fraction of a pixel against green's).

    Returns
    -------
    EdgeSet
        s measured from (geometry.line_x_px, geometry.line_y_px) along the line.

    Raises
    ------
    TapeNotFound
        Fewer than a handful of transitions survive.
    """
    return trace_edges(plane, geometry, image=image, channel=channel,
                       row_fraction=row_fraction, like=like)[0]


def trace_edges(plane, geometry: ImageGeometry, *, image: str = "mapping/m00.jpg",
                channel: str = "green", row_fraction: float = _ROW_FRACTION,
                like: EdgeSeed | None = None) -> tuple[EdgeSet, EdgeSeed]:
    """:func:`find_edges`, and the :class:`EdgeSeed` that the picture's other channels
    start from.

    On its own (``like`` None): detection, pass 1 with every parameter free, the smooth
    trends of κ and the blur, pass 2 on the re-centred windows. Seeded by another channel
    (``like``): that channel's windows, its κ trend, a first pass from its parameters for
    this channel's trends (:func:`fit_seeded`), then pass 2 as above on its own
    re-centred windows.
    """
    if not 0.05 <= float(row_fraction) <= 0.95:
        raise ValueError(f"row_fraction must be within 0.05 … 0.95, not {row_fraction}")
    data, valid = plane_arrays(plane)
    step = float(plane.step_px)
    s_lo, s_hi = geometry.s_min_px, geometry.s_max_px
    if not (np.isfinite(s_lo) and np.isfinite(s_hi) and s_hi > s_lo):
        raise TapeNotFound(image, "no usable range along the tape line")
    if like is None:
        all_valid = bool(valid.all())
        data_f = data if all_valid else zeroed(data, valid)
        ok_f = None if all_valid else valid.astype(np.float32)
        s_det, sign, hw, hh, rejected_s, rejected_why = _windows_of(data_f, ok_f, plane,
                                                                    geometry, image)
        win = gather_windows(data, valid, plane, geometry, s_det, hw, hh, row_fraction)
        p1, good1, kappa, log_w = fit_free(win, s_det, sign, hw, step)
        knee = falloff_knee(p1[:, 0], _bright_levels(win, p1), good1)
        s_c = np.where(good1, p1[:, 0], s_det)
        win = gather_windows(data, valid, plane, geometry, s_c, hw, hh, row_fraction)
    else:
        s_det, sign, hw, hh = like.s_det, like.sign, like.hw, like.hh
        rejected_s, rejected_why = like.rejected_s_px, like.rejected_reason
        win = gather_windows(data, valid, plane, geometry, like.s_c, hw, hh, row_fraction)
        p1, good1, kappa, log_w = fit_seeded(win, like.s_c, sign, hw, step, like.kappa)
        # a knee of the falloff (the mechanical vignetting) bends every colour alike; its
        # flag is a threshold on noisy levels, so either channel's flag counts
        knee = falloff_knee(p1[:, 0], _bright_levels(win, p1), good1) | like.knee
        s_c = np.where(good1, p1[:, 0], like.s_c)
        win = gather_windows(data, valid, plane, geometry, s_c, hw, hh, row_fraction)
    p2, sig, rss2, scale, ok2 = _fit_final(win, s_c, sign, hw, step, p1, good1, kappa, log_w,
                                           knee)
    seed = EdgeSeed(s_det, sign, hw, hh, s_c, kappa, p2, ok2, knee, tuple(rejected_s),
                    tuple(rejected_why))
    es = _edge_set(win, p2, sig, rss2, scale, ok2, s_c=s_c, sign=sign, hw=hw, kappa=kappa,
                   geometry=geometry, image=image, channel=channel,
                   rejected=(list(rejected_s), list(rejected_why)))
    return es, seed


def _edge_set(win: Windows, p2, sig, rss2, scale, ok2, *, s_c, sign, hw, kappa, geometry,
              image, channel, rejected) -> EdgeSet:
    """The screened pass-2 fits as an :class:`EdgeSet` (kept edges in order of s)."""
    s0 = p2[:, 0]
    wfit = np.exp(p2[:, 2])
    a_, b_ = p2[:, 3] * scale[:, 0], p2[:, 4] * scale[:, 0]
    lv_lo, lv_hi = a_ - np.abs(b_), a_ + np.abs(b_)
    n_obs = (win.w > 0).sum(1)
    rms_rel = np.sqrt(rss2 / np.maximum(n_obs, 1)) / np.maximum(np.abs(p2[:, 4]), 1e-30) / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        contrast = (lv_hi - lv_lo) / (lv_hi + lv_lo)
    reasons = screen_edges(ok=ok2, frac=win.frac, n_obs=n_obs, s0=s0, s_c=s_c, hw=hw,
                           s_lo=geometry.s_min_px, s_hi=geometry.s_max_px, b=b_, sign=sign,
                           wfit=wfit, sig=sig, contrast=contrast, lv_lo=lv_lo, lv_hi=lv_hi)
    keep = reasons == ""
    rejected_s, rejected_why = rejected
    rejected_s += [float(v) for v in s0[~keep]]
    rejected_why += [str(why) for why in reasons[~keep]]
    if keep.sum() < _MIN_EDGES:
        raise TapeNotFound(image, f"only {int(keep.sum())} edges could be measured")
    sel = np.nonzero(keep)[0][np.argsort(s0[keep])]
    return EdgeSet(
        image=image, channel=channel, origin_x_px=float(geometry.line_x_px),
        origin_y_px=float(geometry.line_y_px), roll_rad=float(geometry.roll_rad),
        s_px=s0[sel], sigma_px=sig[sel], polarity=np.sign(b_[sel]).astype(int),
        contrast=contrast[sel], width_px=wfit[sel], kappa_per_px=kappa[sel],
        level_dark=lv_lo[sel], level_bright=lv_hi[sel], rms_residual=rms_rel[sel],
        n_pixels=n_obs[sel].astype(int), k_hint=k_hints(s0[sel]),
        rejected_s_px=np.asarray(rejected_s), rejected_reason=tuple(rejected_why),
        tape_halfheight_px=float(geometry.tape_halfheight_px))
