"""Camera response ("gamma" curve) from a bracket of exposures, and linearity of raw brackets.

``solve_response(frames, exposures_s, bits=...)`` recovers, per channel (green first), the
relative linear exposure that gives each pixel code, from frames of one scene taken at
several shutter times. The published method that fits the curve is picked from
:data:`METHODS`; everything around it is shared:

- **registration**: frames the camera moved between (by a whole pixel or more) are
  aligned and cropped to their common window first (:mod:`measure.response.align`);
- **masks**: black and saturated codes (code 0, the top code, and any pile-up at the ends
  of the histogram) are never used; pixels next to a saturated one are dropped (JPEG ringing);
  pixels that do not respond to the exposure (the black surround of a fisheye's image
  circle: noise codes in every frame however long) are dropped — left in, a few % of them
  tilted the free times by up to 9 % and made the noise reweighting oscillate;
- **pixel sampling**: a fixed-seed sample stratified over scene brightness, so the time does
  not grow with the frame size (8 frames of 2000×1312 in well under 0.5 s);
- **exposure ratios refined from the data**, with the exponential ambiguity fixed as below;
- **bad brackets** raise one :class:`~measure.errors.ResponseError` line or, where a part
  can be left out, say so in ``notes``.

The exponential ambiguity
-------------------------
A bracket determines the curve and the exposure times only up to g → γ·g, ln t → γ·ln t
(and a common offset): the frames alone cannot tell a steeper curve seen at wider-spaced
exposures from a flatter one. We fit the curve with the first and last time pinned and the
others free, so the data give the *pattern* of the times; the pattern is then compared with
two hypotheses for the true times, each up to the ambiguity (an affine map of ln t):

1. the standard shutter series, exact powers of two in third stops (what the shutters of
   the cameras the paper used really run: 1/15 s is 1/16 s, 1/125 s is 1/128 s), and
2. the nominal times as written.

The standard series is taken unless the nominal times fit the measured pattern clearly
better (half the rms and more than 0.5 % rms). The chosen hypothesis fixes γ and the offset
(least squares over the frames, weighted by their usable pixels). Then:

- every frame within ``snap_tolerance`` (1 %) of the series: the times are **snapped** to
  it and the curve refitted with them fixed. 1 % because the free times are unbiased to
  ~0.2 % (measured on the renderer's brackets, where they match the true effective times up
  to the gauge below), so a larger deviation is the lamp's (flicker) and snapping it away
  would put it into the curve; a rounded dial speed (1/15 → 1/16 s, 6.7 %) is caught by
  the pattern test above;
- a frame seen almost only at toe or shoulder codes (fewer than 5 % of the sampled pixels
  within the middle 60 % of the usable codes) is not free in the joint fit: its noisy
  codes regress toward where the frame's exposures are dense, and a free time carries
  that bias (measured: 4–7 % on the darkest frame of a 2000×1312 ``make_bracket``). It
  is timed afterwards against its timed neighbour, the curve fixed, on pixels chosen
  without selecting on either frame's noise (``_time_from_neighbour``); so is a frame
  with too few usable pixels to enter the fit (the short frames of a scene lit through
  small windows: Memorial Church). Too few pixels even for that: kept on the series;
- a frame beyond half a stop: ResponseError (out of order or mislabelled);
- a frame beyond ``plausible_deviation`` (a third of a stop, 26 %): the times stay on the
  series, noted;
- otherwise the data's times are kept (lamp flicker, a shutter running fast at its
  fastest speeds), noted, and the curve refitted.

Nominal, standard and refined times are all reported. The gauge is a least-squares fit over
the frames the joint fit times, so with flicker the refined times inherit its projection
on ln t: with ±3 % flicker on 8 frames, γ is uncertain by ~0.3 % (the times by up to
~1–2 % at the bracket's ends, the curve by ~0.3–0.7 % rms over 8-bit codes); no bracket
can tell that apart. Nor can it tell a shutter whose speeds run progressively fast over
the frames the joint fit times from a different γ (the exponential ambiguity): 5, 9 and
14 % short at the three fastest of 8 frames tilts γ by 1.8 %. Fitting the gauge to the
largest group of frames agreeing with the series was tried and dropped: under lamp
flicker it found chance groups and tilted γ by 1.5 % (a rendered session's illumination
then 0.3 points off); only frames outside the joint fit (timed by their neighbours,
below) keep a deviation of their own without moving γ.

Why this and not the nominal times as a prior: the span of the nominal series
is itself wrong (1/2 … 1/250 s is 125×, the shutter gives 128×), and γ is set by the span:
using nominal times would bend the curve by up to 2 % over its range. With two frames, or
two distinct times, no pattern can be measured: the standard series is used, and noted.

Examples
--------
>>> from measure.response import solve_response
>>> from measure.response.synthetic import make_bracket
>>> br = make_bracket(shape=(120, 180), seed=1)
>>> curve = solve_response(br.frames, br.exposures_nominal_s, bits=8)
>>> [round(1 / t) for t in curve.exposures_refined_s[3:5]]
[16, 32]
"""

from __future__ import annotations

import csv
import io
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from measure.errors import ResponseError
from measure.response import debevec1997, robertson2003
from measure.response._common import MethodFit, Samples
from measure.response.align import align_frames

__all__ = [
    "DEFAULT_METHOD",
    "METHODS",
    "PLAUSIBLE_DEVIATION",
    "LinearityCheck",
    "ResidualProfile",
    "ResponseCurve",
    "align_frames",
    "check_linearity",
    "pair_consistency",
    "read_response_csv",
    "solve_response",
    "standard_series_s",
    "validate_method",
    "write_response_csv",
]

#: Registry: method name → ``fit(samples, log_t, free) -> MethodFit``.
METHODS: dict[str, Callable[..., MethodFit]] = {
    debevec1997.NAME: debevec1997.fit,
    robertson2003.NAME: robertson2003.fit,
}
DEFAULT_METHOD = debevec1997.NAME
DEFAULT = DEFAULT_METHOD

_CHANNEL_ORDER = ("green", "red", "blue")
_MIN_USABLE_FRACTION = 0.01  # a frame with fewer usable pixels (1 %) is not used
_HALF_STOP = 0.5 * math.log(2.0)
_QUIET_MARGIN = 0.2     # a frame's time is refined from codes 20 … 80 % of the usable range,
_QUIET_FRACTION = 0.05  # and only if 5 % of the sampled pixels are seen there in the frame
#: A measured time further than this (relative) from the series is not believed: a third of
#: a stop, what mechanical shutters at their fastest speeds are seen to run off (the
#: Memorial Church bracket: 1/128 … 1/1024 s measured 6 … 17 % short, a smooth trend with
#: speed); beyond half a stop a frame is called mislabelled.
PLAUSIBLE_DEVIATION = 2.0 ** (1.0 / 3.0) - 1.0
_NEIGHBOUR_MARGIN = 0.15  # frames the joint fit cannot time: measured on codes 15 … 85 %
_NEIGHBOUR_MAX_PIXELS = 200_000  # … on at most this many pixels usable in both frames


def validate_method(method: str) -> Callable[..., MethodFit]:
    """The fit function of ``method``; ResponseError naming the choices otherwise."""
    try:
        return METHODS[method]
    except (KeyError, TypeError):
        raise ResponseError(f"response method {method!r} is not one of: "
                            f"{', '.join(sorted(METHODS))}") from None


def standard_series_s(exposures_s) -> np.ndarray:
    """The nearest exact shutter time of the third-stop series 2**(k/3) to each time.

    >>> [round(1 / t) for t in standard_series_s([1 / 15, 1 / 125, 1 / 250])]
    [16, 128, 256]
    """
    t = np.asarray(exposures_s, dtype=np.float64)
    return 2.0 ** (np.round(3.0 * np.log2(t)) / 3.0)


@dataclass(frozen=True)
class ResidualProfile:
    """Residuals of the fit against code, for the report's residual plot.

    Attributes
    ----------
    code : ndarray, shape (B,)
        Bin centres, codes.
    median, rms : ndarray, shape (B,)
        Median and rms residual in ln exposure (≈ relative exposure error) per bin.
    count : ndarray, shape (B,)
        Observations per bin.
    """

    code: np.ndarray
    median: np.ndarray
    rms: np.ndarray
    count: np.ndarray


@dataclass(frozen=True)
class ResponseCurve:
    """A camera response: relative linear exposure per code, per channel.

    Attributes
    ----------
    method : str
        Registry name of the method that fitted it (``"csv"`` when read from a file).
    bits : int
        Code depth; ``codes`` is 0 … 2**bits − 1.
    codes : ndarray, shape (N,)
        All codes.
    exposure : dict[str, ndarray]
        Channel → shape (N,) relative linear exposure (1 at the top usable code; NaN where
        the code is not usable: black, saturated, or outside the data).
    valid_range : dict[str, tuple[int, int]]
        Channel → (lowest, highest) usable code.
    exposures_nominal_s, exposures_refined_s : tuple[float, ...]
        Shutter times as given and as refined from the data, s, in the order given.
    residual_rms : float
        Rms residual of the reference channel's fit, ln exposure (≈ relative).
    notes : tuple[str, ...]
        What the fit could not use or had to assume.
    exposures_standard_s : tuple[float, ...]
        The standard-series times nearest to the nominal ones, s.
    series : str
        Which hypothesis fixed the exponential ambiguity: "standard", "nominal" or "given".
    frames_used : tuple[bool, ...]
        Per frame (order given): used in the fit.
    residuals : dict[str, ResidualProfile]
        Channel → residual profile.
    names : tuple[str, ...]
        Frame names (files), order given.
    frame_shifts_px : tuple[tuple[int, int], ...]
        Per frame (order given): its whole-pixel (dx, dy) against the shortest exposure,
        found by registration (all 0 when the camera did not move).
    """

    method: str
    bits: int
    codes: np.ndarray
    exposure: dict
    valid_range: dict
    exposures_nominal_s: tuple = ()
    exposures_refined_s: tuple = ()
    residual_rms: float = float("nan")
    notes: tuple = ()
    exposures_standard_s: tuple = ()
    series: str = "given"
    frames_used: tuple = ()
    residuals: dict = field(default_factory=dict)
    names: tuple = ()
    frame_shifts_px: tuple = ()

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.exposure)

    def linearize(self, codes, channel: str = "green") -> np.ndarray:
        """Relative linear exposure of pixel codes.

        Parameters
        ----------
        codes : array_like of int or float
            Pixel codes, any shape. Fractional codes are interpolated.
        channel : str
            Which channel's curve.

        Returns
        -------
        ndarray of float32, same shape
            NaN where the code is not usable.
        """
        if channel not in self.exposure:
            raise ResponseError(f"response curve has no channel {channel!r} "
                                f"(it has {', '.join(self.exposure)})")
        e = self.exposure[channel]
        z = np.asarray(codes)
        n = e.size
        if z.dtype in (np.uint8, np.uint16) and np.iinfo(z.dtype).max < n:
            return e.astype(np.float32)[z]  # every code is in the table: one gather
        if np.issubdtype(z.dtype, np.integer):
            out = np.full(z.shape, np.nan, dtype=np.float32)
            ok = (z >= 0) & (z < n)
            out[ok] = e[z[ok]]
            return out
        zf = z.astype(np.float64)
        ok = np.isfinite(zf) & (zf >= 0) & (zf <= n - 1)
        out = np.full(z.shape, np.nan, dtype=np.float32)
        if ok.any():
            lo = np.floor(zf[ok]).astype(np.int64)
            hi = np.minimum(lo + 1, n - 1)
            fr = zf[ok] - lo
            out[ok] = (e[lo] * (1 - fr) + e[hi] * fr).astype(np.float32)  # NaN propagates
        return out

    def to_block(self) -> dict:
        """The curve's summary for ``results.json`` (finite numbers only)."""
        block = {"method": self.method, "bits": self.bits,
                 "exposures_nominal_s": [float(t) for t in self.exposures_nominal_s],
                 "exposures_refined_s": [float(t) for t in self.exposures_refined_s],
                 "series": self.series,
                 "valid_range": {c: [int(a), int(b)] for c, (a, b) in self.valid_range.items()},
                 "notes": list(self.notes)}
        if any(x or y for x, y in self.frame_shifts_px):
            block["frame_shifts_px"] = [[int(x), int(y)] for x, y in self.frame_shifts_px]
        if math.isfinite(self.residual_rms):
            block["residual_rms"] = float(self.residual_rms)
        return block


@dataclass(frozen=True)
class LinearityCheck:
    """Linearity of a raw bracket.

    Attributes
    ----------
    max_deviation : float
        Largest relative deviation from linear: of a pair's measured exposure ratio from its
        standard-series one, or of the ratio across signal levels within a pair; 0.01 = 1 %.
    ratio_measured, ratio_expected : tuple[float, ...]
        Per consecutive pair (sorted by time): median ratio of the linear signals, and the
        ratio of the standard-series times.
    level_deviation : tuple[float, ...]
        Per pair, the largest deviation of the binned ratio across signal levels.
    exposures_refined_s : tuple[float, ...]
        Times implied by the measured ratios, s (sorted order; the longest kept).
    notes : tuple[str, ...]
    """

    max_deviation: float
    ratio_measured: tuple
    ratio_expected: tuple
    level_deviation: tuple
    exposures_refined_s: tuple
    notes: tuple = ()


# --------------------------------------------------------------------------- validation


def _check_inputs(frames, exposures_s, bits, names):
    if not isinstance(frames, dict) or not frames:
        raise ResponseError("bracket: frames must be a non-empty dict channel → list of arrays")
    if not isinstance(bits, (int, np.integer)) or not 1 <= int(bits) <= 16:
        raise ResponseError(f"bracket: bits must be an integer 1…16, got {bits!r}")
    chans = [c for c in _CHANNEL_ORDER if c in frames] + [c for c in frames
                                                          if c not in _CHANNEL_ORDER]
    P = len(frames[chans[0]])
    try:
        t = np.asarray([float(x) for x in exposures_s], dtype=np.float64)
    except (TypeError, ValueError):
        raise ResponseError(f"bracket: exposures_s must be numbers, got {exposures_s!r}") from None
    if names is None:
        names = [f"frame {i}" for i in range(P)]
    names = [str(n) for n in names]
    if len(names) != P:
        raise ResponseError(f"bracket: {len(names)} names for {P} frames")
    if t.size != P:
        raise ResponseError(f"bracket: {t.size} exposure times for {P} frames")
    for i, ti in enumerate(t):
        if not (math.isfinite(ti) and ti > 0):
            raise ResponseError(f"bracket: exposure_s must be > 0 ({names[i]} has {ti})")
    if P < 2:
        raise ResponseError(f"bracket: {P} frame; at least two exposures are needed")
    zmax = 2 ** int(bits) - 1
    shape = None
    out = {}
    for c in chans:
        fl = frames[c]
        if len(fl) != P:
            raise ResponseError(f"bracket: channel {c} has {len(fl)} frames, {chans[0]} has {P}")
        arrs = []
        for i, a in enumerate(fl):
            a = np.asarray(a)
            if a.ndim != 2:
                raise ResponseError(f"bracket: {names[i]} {c} plane must be 2-D, got shape "
                                    f"{a.shape}")
            if shape is None:
                shape = a.shape
            elif a.shape != shape:
                raise ResponseError(f"bracket: {names[i]} {c} plane is {a.shape}, the first "
                                    f"frame is {shape}")
            if not np.issubdtype(a.dtype, np.integer):
                if np.issubdtype(a.dtype, np.floating) and np.all(np.isfinite(a)) and np.all(
                        a == np.round(a)):
                    a = a.astype(np.int64)
                else:
                    raise ResponseError(f"bracket: {names[i]} {c} plane holds {a.dtype} values "
                                        "that are not integer codes (linear data needs no "
                                        "response: use check_linearity)")
            amax, amin = int(a.max()), int(a.min())
            if amax > zmax or amin < 0:
                raise ResponseError(f"bracket: {names[i]} {c} codes span {amin}…{amax}, outside "
                                    f"0…{zmax} for bits={bits}")
            arrs.append(a)
        out[c] = arrs
    return out, chans, t, names, zmax


# --------------------------------------------------------------------------- masks, samples


def _pileup_limits(hist: np.ndarray, zmax: int) -> tuple[int, int]:
    """Lowest and highest usable code: drop 0, zmax and any pile-up at the histogram's ends."""
    present = np.flatnonzero(hist)
    total = hist.sum()
    lo, hi = 1, zmax - 1
    if present.size == 0:
        return lo, hi
    win = max(8, (zmax + 1) // 32)
    top = int(present[-1])
    if top < zmax:
        ref = hist[max(top - win, 0):top].mean() if top > 0 else 0.0
        if hist[top] > 0.001 * total and hist[top] > 8 * max(ref, 1.0):
            hi = top - 1
    bot = int(present[0])
    if bot > 0:
        ref = hist[bot + 1:bot + 1 + win].mean()
        if hist[bot] > 0.001 * total and hist[bot] > 8 * max(ref, 1.0):
            lo = bot + 1
    return lo, hi


def _black_floor(codes: np.ndarray, zmax: int) -> int | None:
    """Code of a black pedestal: the two darkest frames share one dominant mode.

    ``codes`` has shape (n, P), frames sorted by time. Returns the highest code that is
    still black (mode + 3 × the mode's low-side spread), or None where there is no floor.
    """
    if codes.shape[1] < 2:
        return None
    modes = []
    for j in (0, 1):
        h = np.bincount(codes[:, j], minlength=zmax + 1)
        h[0] = 0
        h[zmax] = 0
        modes.append((int(np.argmax(h)), h.max() / max(codes.shape[0], 1)))
    (m0, f0), (m1, f1) = modes
    tol = max(1, zmax // 255)
    if m0 < 1 or abs(m0 - m1) > tol or f0 < 0.15 or f1 < 0.1 or m0 > 0.25 * zmax:
        return None
    z = codes[:, 0]
    low = z[(z > 0) & (z <= m0)]
    spread = float(m0 - np.percentile(low, 16)) if low.size else 0.0
    return round(m0 + 3 * max(spread, tol))


def _responds(codes: np.ndarray, valid: np.ndarray, log_t: np.ndarray, zmax: int
              ) -> np.ndarray:
    """Per pixel: its code rises with the exposure (False: unlit, noise only).

    A pixel that receives no light (the black surround of a fisheye's image circle, a
    masked border) sits at noise codes in every frame, however long: each of its
    observations says "g(Z) does not grow with t", which no response obeys. Left in, the
    few % of such pixels tilt the free exposure times and make the noise reweighting
    oscillate (measured on the renderer's brackets: times off by up to 9 %). A lit pixel
    seen over two stops or more rises clearly: a response whose code climbs less than 2 %
    of the range over ×4 in exposure is flat enough to carry no information there anyway.

    Parameters
    ----------
    codes, valid : ndarray, shape (n, P)
        Codes and usability, frames sorted by time.
    log_t : ndarray, shape (P,)
        Log times (sorted), ln s.
    zmax : int
        Largest code.

    Returns
    -------
    ndarray of bool, shape (n,)
        False for pixels whose valid frames span ×4 or more in time and whose code in the
        longest of them exceeds that in the shortest by less than max(3, 0.02·zmax).
    """
    n, P = codes.shape
    frame = np.arange(P)
    first = np.where(valid, frame, P).min(axis=1)
    last = np.where(valid, frame, -1).max(axis=1)
    ok = last > first
    f0, f1 = np.clip(first, 0, P - 1), np.clip(last, 0, P - 1)
    rows = np.arange(n)
    rise = codes[rows, f1] - codes[rows, f0]
    span = log_t[f1] - log_t[f0]
    step = max(3.0, 0.02 * zmax)
    return ~(ok & (span >= math.log(4.0) - 1e-6) & (rise < step))


def _stratify(key: np.ndarray, eligible: np.ndarray, n_fit: int, rng) -> np.ndarray:
    """Indices of up to n_fit eligible candidates spread evenly over the key's range."""
    idx = np.flatnonzero(eligible)
    if idx.size <= n_fit:
        return idx
    k = key[idx]
    nb = 64
    edges = np.linspace(k.min(), k.max() + 1e-9, nb + 1)
    b = np.clip(np.searchsorted(edges, k, side="right") - 1, 0, nb - 1)
    order = rng.permutation(idx.size)
    b_o = b[order]
    # rank of each candidate within its bin (in random order)
    sort = np.argsort(b_o, kind="stable")
    counts = np.bincount(b_o, minlength=nb)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    rank = np.empty(idx.size, dtype=np.int64)
    rank[sort] = np.arange(idx.size) - np.repeat(starts, counts)
    # the per-bin quota that fills n_fit
    q_lo, q_hi = 1, int(counts.max())
    while q_lo < q_hi:
        q = (q_lo + q_hi) // 2
        if np.minimum(counts, q).sum() >= n_fit:
            q_hi = q
        else:
            q_lo = q + 1
    chosen = order[rank < q_lo]
    return idx[chosen]


def _time_from_neighbour(z_j: np.ndarray, z_k: np.ndarray, lt_k: float, lt_guess: float,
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
        lt = _robust_mean(gj[want] - gk[want], 1.0 / (1.0 / wj[want] + 1.0 / wk[want]))
    return lt, n


def _robust_mean(d: np.ndarray, w: np.ndarray) -> float:
    """Weighted mean of ``d`` with points beyond 4 robust sigmas of the median cut.

    Not the median: on 8-bit codes the differences take few distinct values near the toe,
    and a median sticks to one of them; a mean of many pixels does not.
    """
    med = float(np.median(d))
    mad = 1.4826 * float(np.median(np.abs(d - med)))
    keep = np.abs(d - med) <= 4.0 * max(mad, 1e-9)
    return float(np.sum(w[keep] * d[keep]) / np.sum(w[keep]))


def _noise_lut(fit, lo: int, hi: int, zmax: int) -> np.ndarray:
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


def _time_the_rest(rest, timed, lt, hyp, planes_sorted, fit, lo, hi, zmax, names, series,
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
    var_lut = _noise_lut(fit, lo, hi, zmax)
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
                res = _time_from_neighbour(planes_sorted[j], planes_sorted[k], lt[k],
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


def _fmt_s(t: float) -> str:
    return f"1/{1 / t:.4g} s" if t < 1 else f"{t:.4g} s"


# --------------------------------------------------------------------------- the solve


def solve_response(frames: dict, exposures_s: Sequence[float], *, bits: int,
                   method: str = DEFAULT_METHOD, names: Sequence[str] | None = None,
                   channels: Sequence[str] | None = None, n_pixels: int | None = None,
                   seed: int = 0, snap_tolerance: float = 0.01,
                   plausible_deviation: float = PLAUSIBLE_DEVIATION, time_margin: float = 0.0,
                   align: bool = True) -> ResponseCurve:
    """Recover the camera response from a bracket.

    Parameters
    ----------
    frames : dict[str, list of ndarray]
        Channel → P code planes, shape (H, W) each, integer codes 0 … 2**bits − 1.
        Green first: it fixes the exposure times; other channels reuse them.
    exposures_s : sequence of float, length P
        Nominal shutter times, s (any order; frames are sorted by time).
    bits : int
        Code depth (8 for JPEG/PNG, 16 for 16-bit TIFF scans).
    method : str
        A key of :data:`METHODS`.
    names : sequence of str, optional
        Frame names (files) for messages and notes.
    channels : sequence of str, optional
        Channels to solve (default: all given, green first).
    n_pixels : int, optional
        Pixels sampled for the fit (default 10 000 for 8-bit, 12 000 for deeper codes).
    seed : int
        Seed of the pixel sample.
    snap_tolerance : float
        When every refined time lies within this relative distance of the chosen series,
        the times are snapped to the series exactly and the curve refitted (0: never snap;
        1 %: flicker of a few % is measured, not snapped away).
    plausible_deviation : float
        Refined times further than this from the series (but within half a stop, beyond
        which the frame is called mislabelled) are not believed: the series is kept, noted
        (default :data:`PLAUSIBLE_DEVIATION`, a third of a stop).
    time_margin : float
        The exposure times are estimated on codes inside this fraction of the usable range
        from either end (the curve itself is fitted on the whole range).
    align : bool
        Register the frames to whole pixels first when the camera moved between them
        (:func:`measure.response.align.align_frames`); the shifts are in
        ``frame_shifts_px``.

    Returns
    -------
    ResponseCurve

    Raises
    ------
    ResponseError
        A bracket the curve cannot be recovered from: fewer than two usable frames, all
        frames at one exposure, a frame out of order or mislabelled, codes that do not vary.
    """
    fit_fn = validate_method(method)
    planes, chans, t_nom, names, zmax = _check_inputs(frames, exposures_s, bits, names)
    shifts = np.zeros((t_nom.size, 2), dtype=np.int64)
    align_notes: list[str] = []
    if align:
        planes, shifts, align_notes = align_frames(planes, t_nom, bits=bits, names=names)
    if channels is not None:
        missing = [c for c in channels if c not in planes]
        if missing:
            raise ResponseError(f"bracket: no {missing[0]} channel (given: {', '.join(chans)})")
        chans = [c for c in chans if c in channels]
    P = t_nom.size
    notes: list[str] = list(align_notes)
    if t_nom.max() / t_nom.min() < 1.05:
        raise ResponseError(f"bracket: all {P} frames are at one exposure "
                            f"({_fmt_s(float(t_nom[0]))}); a response needs different times")
    order = np.argsort(t_nom, kind="stable")
    t_sorted = t_nom[order]
    n_sorted = [names[i] for i in order]
    ref = chans[0]
    if ref != "green":
        notes.append(f"no green channel: exposure times fixed on {ref}")
    rng = np.random.default_rng(seed)
    H, W = planes[ref][0].shape
    n_fit = n_pixels or (10000 if zmax <= 255 else 12000)
    n_cand = int(min(H * W, max(5 * n_fit, 60000)))
    cand = {}
    r_idx = rng.integers(0, H, size=n_cand)
    c_idx = rng.integers(0, W, size=n_cand)
    for c in chans:
        ps = [planes[c][i] for i in order]
        codes = np.stack([p[r_idx, c_idx] for p in ps], axis=1).astype(np.int64)  # (n, P)
        nb = np.stack([np.maximum.reduce([
            p[np.clip(r_idx - 1, 0, H - 1), c_idx], p[np.clip(r_idx + 1, 0, H - 1), c_idx],
            p[r_idx, np.clip(c_idx - 1, 0, W - 1)], p[r_idx, np.clip(c_idx + 1, 0, W - 1)]])
            for p in ps], axis=1).astype(np.int64)
        hist = np.bincount(codes.ravel(), minlength=zmax + 1)
        lo, hi = _pileup_limits(hist, zmax)
        floor = _black_floor(codes, zmax)
        if floor is not None and floor + 1 > lo:
            lo = floor + 1
            if c == ref:
                notes.append(f"black floor: the darkest frames sit at code ~{floor} where the "
                             f"scene is dark (a pedestal); codes ≤ {floor} not used")
        valid = (codes >= lo) & (codes <= hi) & (nb <= hi)
        cand[c] = (codes, valid, lo, hi)

    # ---- frames that cannot be used, order, codes that never vary (reference channel)
    codes, valid, lo, hi = cand[ref]
    n_distinct = np.unique(codes).size
    if n_distinct < 8:
        raise ResponseError(f"bracket: the codes never vary (only {n_distinct} distinct values "
                            f"in all {P} frames of {ref}); no curve can be recovered")
    used = np.ones(P, dtype=bool)
    for j in range(P):
        frac = valid[:, j].mean()
        if frac < _MIN_USABLE_FRACTION:
            sat = (codes[:, j] > hi).mean()
            what = "saturated" if sat > 0.5 else "black"
            used[j] = False
            notes.append(f"{n_sorted[j]} ({_fmt_s(t_sorted[j])}): {100 * (1 - frac):.1f} % "
                         f"of pixels unusable (all {what}); frame not used")
    if used.sum() < 2:
        raise ResponseError(f"bracket: only {int(used.sum())} of {P} frames have usable "
                            "(neither black nor saturated) pixels; at least two are needed")
    uj = np.flatnonzero(used)
    if t_sorted[uj].max() / t_sorted[uj].min() < 1.05:
        raise ResponseError("bracket: the usable frames are all at one exposure; a response "
                            "needs different times")
    mean_code = codes.mean(axis=0)
    for a, b in itertools.pairwise(uj):
        if t_sorted[b] / t_sorted[a] < 1.05:
            continue
        both = valid[:, a] & valid[:, b]
        d = codes[both, b] - codes[both, a]
        step = max(2, int(0.01 * zmax))  # a change beyond the noise
        clear = np.abs(d) >= step
        up = (d[clear] > 0).mean() if clear.sum() >= 50 else np.nan
        down = (d[clear] < 0).mean() if clear.sum() >= 50 else np.nan
        changed = clear.mean() if both.sum() >= 50 else np.nan
        darker = (down > up) if np.isfinite(up) else (mean_code[b] < mean_code[a])
        if darker:
            raise ResponseError(f"bracket: {n_sorted[b]} ({_fmt_s(t_sorted[b])}) is darker "
                                f"than {n_sorted[a]} ({_fmt_s(t_sorted[a])}): a frame out of "
                                "order or a wrong exposure_s")
        if np.isfinite(changed) and changed < 0.01:
            raise ResponseError(f"bracket: codes do not change between {n_sorted[a]} and "
                                f"{n_sorted[b]} although the time changes "
                                f"×{t_sorted[b] / t_sorted[a]:.3g}: frames identical or "
                                "exposure not applied")
    distinct = np.unique(codes[valid]).size
    if distinct < max(8, (zmax + 1) // 32) or (hi - lo) < 0.1 * zmax:
        raise ResponseError(f"bracket: the usable codes never vary enough ({distinct} distinct "
                            f"values in {lo}…{hi}); no curve can be recovered")

    # ---- the fit sample (stratified over brightness), shared by all channels
    nvalid = (valid & used).sum(axis=1)
    lit = _responds(codes, valid & used, np.log(t_sorted), zmax)
    n_unlit = int(((nvalid >= 2) & ~lit).sum())
    if n_unlit > 0.005 * max(int((nvalid >= 2).sum()), 1):
        notes.append(f"{100 * n_unlit / codes.shape[0]:.1f} % of the sampled pixels do not "
                     "respond to the exposure (unlit: outside the image circle or a black "
                     "surround); not used")
    key = np.where(valid & used, codes, np.where(codes > hi, 1.3 * zmax, 0)).sum(axis=1)
    pick = _stratify(key.astype(np.float64), (nvalid >= 2) & lit, n_fit, rng)
    if pick.size < 50:
        raise ResponseError(f"bracket: only {pick.size} pixels are usable in two frames or "
                            "more; frames too far apart in exposure or the scene is flat")

    # ---- hypotheses for the exponential ambiguity
    lt_nom = np.log(t_sorted)
    lt_std = np.log(standard_series_s(t_sorted))
    std_is_nom = bool(np.max(np.abs(lt_std - lt_nom)) < 1e-3)
    distinct_t = np.unique(np.round(lt_std[uj], 3)).size
    free = np.zeros(P, dtype=bool)
    if distinct_t >= 3:
        free[uj] = True
        free[uj[0]] = free[uj[-1]] = False  # the temporary gauge: the two end frames

    def samples_for(c):
        cc, vv, _, _ = cand[c]
        v = vv[pick] & used[None, :]
        z = cc[pick].astype(np.float64)
        zz = z[v]
        if zz.size == 0:
            raise ResponseError(f"bracket: channel {c} has no usable codes")
        return Samples(codes=z, valid=v, zmax=zmax, lo_code=int(zz.min()), hi_code=int(zz.max()))

    s_ref = samples_for(ref)
    if free.any():
        # the times are estimated on the middle of the code range: the toe and shoulder,
        # where g' is steep and the codes noisy, bias the darkest and brightest frames' times
        # (measured: up to 5 % on a film-scan S-curve); the curve is refitted on the full
        # range with the times fixed below
        span = s_ref.hi_code - s_ref.lo_code
        mlo = int(s_ref.lo_code + time_margin * span)
        mhi = int(s_ref.hi_code - time_margin * span)
        # a frame's time is told by its observations clear of the toe and the shoulder
        # (the middle 60 % of the usable codes): a frame seen almost only at toe codes
        # (noise comparable to the signal) has a time biased by several % (the noisy codes
        # regress toward where the frame's exposures are dense), so it is not refined but
        # kept on the series (measured: the darkest frame of make_bracket 2000×1312, 99 %
        # below code 20, came out 4–7 % off)
        qlo = s_ref.lo_code + _QUIET_MARGIN * span
        qhi = s_ref.hi_code - _QUIET_MARGIN * span
        quiet = s_ref.valid & (s_ref.codes >= qlo) & (s_ref.codes <= qhi)
        quiet &= (s_ref.valid.sum(axis=1) >= 2)[:, None]
        n_quiet = quiet.sum(axis=0)
        inr = s_ref.valid & (s_ref.codes >= mlo) & (s_ref.codes <= mhi)
        inr &= (inr.sum(axis=1) >= 2)[:, None]
        n_mid = inr.sum(axis=0)
        # frames whose time the data can tell
        timed = np.flatnonzero(used & (n_mid >= 200)
                               & (n_quiet >= max(200, _QUIET_FRACTION * s_ref.codes.shape[0])))
        free[:] = False
        if np.unique(np.round(lt_std[timed], 3)).size >= 3:
            free[timed] = True
            free[timed[0]] = free[timed[-1]] = False
            s_mid = Samples(codes=s_ref.codes, valid=s_ref.valid, zmax=zmax, lo_code=mlo,
                            hi_code=mhi)
            fit_ref = fit_fn(s_mid, lt_std.copy(), free)
            uj_t = timed
        else:
            fit_ref = fit_fn(s_ref, lt_std.copy(), free)
            uj_t = uj
    else:
        fit_ref = fit_fn(s_ref, lt_std.copy(), free)
        uj_t = uj
    a, gamma, series = 0.0, 1.0, ("standard" if not std_is_nom else "given")
    lt_fit = fit_ref.log_t
    if free.any():
        x = lt_fit[uj_t]
        rms = {}
        coef = {}
        # frames weigh by their usable pixels: the gauge rests on the well-exposed ones
        wf = np.sqrt(valid.mean(axis=0)[uj_t])
        for nm, h in (("standard", lt_std[uj_t]), ("nominal", lt_nom[uj_t])):
            Amat = np.c_[np.ones_like(h), h]
            cf, *_ = np.linalg.lstsq(Amat * wf[:, None], x * wf, rcond=None)
            rms[nm] = float(np.sqrt(np.sum(wf ** 2 * (x - Amat @ cf) ** 2) / np.sum(wf ** 2)))
            coef[nm] = cf
        if not std_is_nom and rms["nominal"] < 0.5 * rms["standard"] and rms["standard"] > 0.005:
            series = "nominal"
            notes.append(f"exposure ratios: the nominal times fit the data better than the "
                         f"standard series (rms {100 * rms['nominal']:.2f} % vs "
                         f"{100 * rms['standard']:.2f} %); nominal times fix the curve's gamma")
        elif not std_is_nom:
            notes.append(f"exposure ratios: the standard series (powers of two in third stops) "
                         f"fits the data (rms {100 * rms['standard']:.2f} %, nominal "
                         f"{100 * rms['nominal']:.2f} %); it fixes the curve's gamma")
        a, gamma = float(coef[series if series != "given" else "standard"][0]), float(
            coef[series if series != "given" else "standard"][1])
        if not gamma > 0:
            raise ResponseError("bracket: the data do not order the frames by exposure; "
                                "a frame out of order or wrong exposure times")
    else:
        notes.append(f"{len(uj)} usable frames at {distinct_t} distinct times: the exposure "
                     "ratios cannot be refined from the data; taken from the standard series "
                     "(powers of two in third stops)" if not std_is_nom else
                     f"{len(uj)} usable frames at {distinct_t} distinct times: the exposure "
                     "ratios cannot be refined from the data; taken as given")
    lt_final = (lt_fit - a) / gamma
    hyp = lt_nom if series == "nominal" else lt_std
    timing = bool(free.any())
    rest = np.setdiff1d(np.arange(P), uj_t)  # frames the joint fit did not time (unused too)
    lt_final[rest] = hyp[rest]
    dev = lt_final - hyp
    for j in uj_t:
        if abs(dev[j]) > _HALF_STOP:
            raise ResponseError(f"bracket: {n_sorted[j]} is given as {_fmt_s(t_sorted[j])} but "
                                f"the data put it at {_fmt_s(float(np.exp(lt_final[j])))}: a "
                                "frame out of order or a wrong exposure_s")

    if free.any():
        worst = float(np.max(np.abs(dev[uj_t])))
        if snap_tolerance > 0 and worst <= snap_tolerance:
            notes.append(f"exposure times snapped to the {series} series (the data put every "
                         f"frame within {100 * worst:.1f} % of it; tolerance "
                         f"{100 * snap_tolerance:.1f} %)")
            lt_final = hyp.copy()
            fit_ref = fit_fn(s_ref, lt_final.copy(), np.zeros(P, dtype=bool))
            a, gamma = 0.0, 1.0
        elif worst > plausible_deviation:
            notes.append(f"exposure times kept on the {series} series: the free fit put a frame "
                         f"{100 * worst:.1f} % off it, more than a shutter or lamp plausibly "
                         f"errs ({100 * plausible_deviation:.0f} %); the data (dark or few "
                         "usable pixels) cannot refine them")
            lt_final = hyp.copy()
            fit_ref = fit_fn(s_ref, lt_final.copy(), np.zeros(P, dtype=bool))
            a, gamma = 0.0, 1.0
        else:
            notes.append(f"exposure times refined: the data put frames up to {100 * worst:.1f} % "
                         f"off the {series} series (flicker or a non-standard shutter)")
            fit_ref = fit_fn(s_ref, lt_final.copy(), np.zeros(P, dtype=bool))
            a, gamma = 0.0, 1.0

    # ---- frames the joint fit could not time: measured against a timed neighbour
    if timing and uj_t.size and rest.size:
        lt_final, changed = _time_the_rest(
            rest.tolist(), uj_t, lt_final, hyp, [planes[ref][i] for i in order], fit_ref,
            s_ref.lo_code, s_ref.hi_code, zmax, n_sorted, series, notes, snap_tolerance,
            plausible_deviation)
        if changed[used].any():
            fit_ref = fit_fn(s_ref, lt_final.copy(), np.zeros(P, dtype=bool))

    def curve_of(fitres, lo_c, hi_c, shift, scale):
        codes_all = np.arange(zmax + 1, dtype=np.float64)
        e = np.full(zmax + 1, np.nan)
        sel = (codes_all >= lo_c) & (codes_all <= hi_c)
        lg = (fitres.g(codes_all[sel]) - shift) / scale
        e[sel] = np.exp(lg - lg[-1])
        return e

    def profile(fitres, lo_c, hi_c, scale):
        nb = min(64, hi_c - lo_c + 1)
        edges = np.linspace(lo_c, hi_c + 1, nb + 1)
        zc = fitres.obs_codes
        r = fitres.obs_residual / scale
        bi = np.clip(np.searchsorted(edges, zc, side="right") - 1, 0, nb - 1)
        cnt = np.bincount(bi, minlength=nb)
        med = np.array([np.median(r[bi == k]) if cnt[k] else np.nan for k in range(nb)])
        rms_b = np.sqrt(np.bincount(bi, weights=r ** 2, minlength=nb) / np.maximum(cnt, 1))
        rms_b[cnt == 0] = np.nan
        return ResidualProfile(code=0.5 * (edges[:-1] + edges[1:]), median=med, rms=rms_b,
                               count=cnt)

    exposure = {ref: curve_of(fit_ref, s_ref.lo_code, s_ref.hi_code, a, gamma)}
    vrange = {ref: (s_ref.lo_code, s_ref.hi_code)}
    residuals = {ref: profile(fit_ref, s_ref.lo_code, s_ref.hi_code, gamma)}
    r_ref = fit_ref.obs_residual / gamma
    resid_rms = float(np.sqrt(np.mean(r_ref ** 2))) if r_ref.size else float("nan")
    for c in chans[1:]:
        s_c = samples_for(c)
        try:
            f_c = fit_fn(s_c, lt_final.copy(), np.zeros(P, dtype=bool))
        except (ValueError, np.linalg.LinAlgError) as exc:
            notes.append(f"channel {c}: no curve ({exc})")
            continue
        exposure[c] = curve_of(f_c, s_c.lo_code, s_c.hi_code, 0.0, 1.0)
        vrange[c] = (s_c.lo_code, s_c.hi_code)
        residuals[c] = profile(f_c, s_c.lo_code, s_c.hi_code, 1.0)

    # back to the order given
    inv = np.empty(P, dtype=np.int64)
    inv[order] = np.arange(P)
    refined = np.exp(lt_final)[inv]
    std_given = standard_series_s(t_nom)
    used_given = used[inv]
    if not np.all(order == np.arange(P)) and not np.all(order == np.arange(P)[::-1]):
        notes.append("frames were not in order of exposure time; sorted by the times given")
    return ResponseCurve(method=method, bits=int(bits), codes=np.arange(zmax + 1),
                         exposure=exposure, valid_range=vrange,
                         exposures_nominal_s=tuple(float(x) for x in t_nom),
                         exposures_refined_s=tuple(float(x) for x in refined),
                         residual_rms=resid_rms, notes=tuple(notes),
                         exposures_standard_s=tuple(float(x) for x in std_given),
                         series=series, frames_used=tuple(bool(u) for u in used_given),
                         residuals=residuals, names=tuple(names),
                         frame_shifts_px=tuple((int(x), int(y)) for x, y in shifts))


# --------------------------------------------------------------------------- raw linearity


def check_linearity(frames: Sequence[np.ndarray], exposures_s: Sequence[float],
                    valid: Sequence[np.ndarray | None] | None = None, *,
                    names: Sequence[str] | None = None, low: float = 0.02,
                    high: float = 0.85) -> LinearityCheck:
    """Verify that a raw bracket is linear: consecutive frames differ by their time ratio.

    Parameters
    ----------
    frames : sequence of ndarray, shape (H, W) each
        Linear raw planes (black subtracted, 1 = white level), float.
    exposures_s : sequence of float
        Nominal times, s.
    valid : sequence of (ndarray of bool or None), optional
        Per frame, True where the site is valid (not saturated).
    names : sequence of str, optional
        Frame names for messages.
    low, high : float
        Pixels are used where both frames are within [low, high].

    Returns
    -------
    LinearityCheck
    """
    P = len(frames)
    names = [str(n) for n in names] if names is not None else [f"frame {i}" for i in range(P)]
    t = np.asarray([float(x) for x in exposures_s], dtype=np.float64)
    if t.size != P:
        raise ResponseError(f"raw bracket: {t.size} exposure times for {P} frames")
    if P < 2:
        raise ResponseError(f"raw bracket: {P} frame; linearity needs two exposures or more")
    if not np.all(np.isfinite(t) & (t > 0)):
        bad = int(np.flatnonzero(~(np.isfinite(t) & (t > 0)))[0])
        raise ResponseError(f"raw bracket: exposure_s must be > 0 ({names[bad]} has {t[bad]})")
    valid = list(valid) if valid is not None else [None] * P
    order = np.argsort(t, kind="stable")
    rng = np.random.default_rng(0)
    shape = np.asarray(frames[0]).shape
    n = int(min(np.prod(shape), 400000))
    flat = rng.integers(0, int(np.prod(shape)), size=n)
    data = []
    for i in order:
        f = np.asarray(frames[i], dtype=np.float64)
        if f.shape != shape:
            raise ResponseError(f"raw bracket: {names[i]} is {f.shape}, the first is {shape}")
        v = f.ravel()[flat]
        m = np.isfinite(v)
        if valid[i] is not None:
            m &= np.asarray(valid[i]).ravel()[flat]
        data.append(np.where(m, v, np.nan))
    ratios, expected, level_dev, notes = [], [], [], []
    ts = t[order]
    std = standard_series_s(ts)
    for a in range(P - 1):
        b = a + 1
        if ts[b] / ts[a] < 1.05:
            continue
        va, vb = data[a], data[b]
        ok = np.isfinite(va) & np.isfinite(vb) & (va > low) & (vb > low) & (va < high) & (
            vb < high)
        if ok.sum() < 100:
            notes.append(f"{names[order[a]]} / {names[order[b]]}: fewer than 100 pixels well "
                         "exposed in both; pair not checked")
            continue
        rt = vb[ok] / va[ok]
        med = float(np.median(rt))
        ratios.append(med)
        expected.append(float(std[b] / std[a]))
        key = vb[ok] + va[ok] * med  # binning on both frames: no regression to the mean
        q = np.quantile(key, np.linspace(0, 1, 9))
        bi = np.clip(np.searchsorted(q, key, side="right") - 1, 0, 7)
        binned = [np.median(rt[bi == k]) for k in range(8) if (bi == k).sum() >= 20]
        level_dev.append(float(np.max(np.abs(np.asarray(binned) / med - 1.0))) if binned else 0.0)
    if not ratios:
        raise ResponseError("raw bracket: no pair of frames has pixels well exposed in both; "
                            "linearity cannot be checked")
    rm, re_ = np.asarray(ratios), np.asarray(expected)
    pair_dev = np.abs(rm / re_ - 1.0)
    max_dev = float(max(pair_dev.max(), max(level_dev)))
    refined = [float(ts[-1])]
    for r_ in rm[::-1]:
        refined.insert(0, refined[0] / r_)
    return LinearityCheck(max_deviation=max_dev, ratio_measured=tuple(map(float, rm)),
                          ratio_expected=tuple(map(float, re_)),
                          level_deviation=tuple(level_dev),
                          exposures_refined_s=tuple(refined[-(len(rm) + 1):]),
                          notes=tuple(notes))


# --------------------------------------------------------------------------- response.csv


def write_response_csv(path, curve: ResponseCurve) -> Path:
    """Write ``response.csv`` (CONTRACT.md): columns ``code,green[,red,blue]``.

    Unusable codes have empty cells. The file is written atomically.
    """
    from measure.results import atomic_write_text

    chans = [c for c in _CHANNEL_ORDER if c in curve.exposure] + [
        c for c in curve.exposure if c not in _CHANNEL_ORDER]
    if "green" not in chans:
        raise ResponseError(f"{path}: response.csv needs a green curve (have "
                            f"{', '.join(chans)})")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["code", *chans])
    cols = [curve.exposure[c] for c in chans]
    for k, code in enumerate(curve.codes):
        w.writerow([int(code), *[("" if not np.isfinite(col[k]) else f"{col[k]:.9g}")
                                 for col in cols]])
    return atomic_write_text(path, buf.getvalue())


def read_response_csv(path) -> ResponseCurve:
    """Read a ``response.csv`` an earlier run wrote (columns ``code,green[,red,blue]``).

    Raises
    ------
    ResponseError
        The file is missing, has no ``code``/``green`` column, codes are not 0…N−1, or a
        curve is not positive and non-decreasing where given.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ResponseError(f"{p}: cannot read response.csv ({exc.strerror})") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise ResponseError(f"{p}: empty response.csv")
    head = [h.strip() for h in rows[0]]
    if "code" not in head or "green" not in head:
        raise ResponseError(f"{p}: response.csv needs columns code,green (has "
                            f"{','.join(head)})")
    body = [r for r in rows[1:] if any(x.strip() for x in r)]
    n = len(body)
    try:
        codes = np.asarray([int(r[head.index("code")]) for r in body])
    except (ValueError, IndexError):
        raise ResponseError(f"{p}: column code must hold integers") from None
    if n < 2 or not np.array_equal(codes, np.arange(n)):
        raise ResponseError(f"{p}: codes must run 0…N−1 in order (found {n} rows)")
    bits = math.ceil(math.log2(n))
    if 2 ** bits != n:
        raise ResponseError(f"{p}: {n} codes is not a power of two (2**bits)")
    exposure, vrange = {}, {}
    for ch in [h for h in head if h != "code"]:
        k = head.index(ch)
        try:
            col = np.asarray([float(r[k]) if k < len(r) and r[k].strip() else np.nan
                              for r in body])
        except ValueError:
            raise ResponseError(f"{p}: column {ch} must hold numbers or be empty") from None
        fin = np.flatnonzero(np.isfinite(col))
        if fin.size < 2:
            raise ResponseError(f"{p}: column {ch} has fewer than two usable codes")
        v = col[fin[0]:fin[-1] + 1]
        if not np.all(np.isfinite(v)) or np.any(v <= 0) or np.any(np.diff(v) < 0):
            raise ResponseError(f"{p}: column {ch} must be positive and non-decreasing "
                                "between its first and last usable codes")
        exposure[ch] = col
        vrange[ch] = (int(fin[0]), int(fin[-1]))
    return ResponseCurve(method="csv", bits=bits, codes=codes, exposure=exposure,
                         valid_range=vrange, notes=(f"read from {p}",))


# --------------------------------------------------------------------------- self-consistency


def pair_consistency(frames: Sequence[np.ndarray], exposures_s: Sequence[float],
                     linearize: Callable[[np.ndarray], np.ndarray], *, bits: int,
                     lo_frac: float = 0.1, hi_frac: float = 0.9,
                     min_pixels: int = 200, selection: str = "pair"
                     ) -> list[tuple[int, int, float, int]]:
    """Median log-ratio error of consecutive frames, linearised: a check that needs no truth.

    Linearised with the recovered curve, frames i and i+1 (sorted by time) must differ by
    their exposure ratio on every pixel well exposed in both.

    The check has a floor of its own. Choosing the pixels by their codes in the two frames
    compared (``selection="pair"``, the check as the issue states it) selects on the
    noise it then measures: near the window's edges a pixel is let in when its noise is
    favourable, and where the scene's pixels crowd toward one edge the median moves.
    Measured with the *exact* curve and times on the renderer's brackets
    (``benchmarks/bench_response.py``): up to 2.2 % (8-bit) and 2.9 % (16-bit film scan),
    always the same sign. ``selection="independent"`` chooses the pixels by a third frame
    instead (the next longer one, else the next shorter): its radiance estimate, times the
    two frames' times, must fall in the window; the noise of the frames compared is then
    not selected on. Brackets of two frames have no third frame: no pairs.

    Parameters
    ----------
    frames : sequence of ndarray, shape (H, W)
        Code planes of one channel.
    exposures_s : sequence of float
        The times to test against (refined or nominal), s.
    linearize : callable
        codes → relative linear exposure (NaN where unusable).
    bits : int
        Code depth.
    lo_frac, hi_frac : float
        "Well exposed": codes within this fraction of the range in both frames.
    min_pixels : int
        Pairs with fewer such pixels are skipped.
    selection : {"pair", "independent"}
        Which codes choose the pixels (see above).

    Returns
    -------
    list of (i, j, error, n)
        Frame indices (order given), the median of ln(E_j / E_i) − ln(t_j / t_i) as a
        relative error (exp − 1), and the number of pixels.
    """
    if selection not in ("pair", "independent"):
        raise ValueError(f"selection must be 'pair' or 'independent', not {selection!r}")
    t = np.asarray(exposures_s, dtype=np.float64)
    order = np.argsort(t, kind="stable")
    zmax = 2 ** bits - 1
    out = []
    if selection == "independent":
        e_win = np.asarray(linearize(np.array([lo_frac * zmax, hi_frac * zmax])),
                           dtype=np.float64)
        if not np.all(np.isfinite(e_win)):
            e_win = None
    for k, (a, b) in enumerate(itertools.pairwise(order)):
        if t[b] / t[a] < 1.05:
            continue
        za, zb = np.asarray(frames[a]), np.asarray(frames[b])
        if selection == "pair":
            ok = ((za >= lo_frac * zmax) & (za <= hi_frac * zmax) & (zb >= lo_frac * zmax)
                  & (zb <= hi_frac * zmax))
        else:
            if e_win is None or order.size < 3:
                continue
            sel = order[k + 2] if k + 2 < order.size else order[k - 1]
            es = np.asarray(linearize(np.asarray(frames[sel])), dtype=np.float64) / t[sel]
            with np.errstate(invalid="ignore"):
                ok = (es * t[a] >= e_win[0]) & (es * t[b] <= e_win[1])
        ea = np.asarray(linearize(za[ok]), dtype=np.float64)
        eb = np.asarray(linearize(zb[ok]), dtype=np.float64)
        fin = np.isfinite(ea) & np.isfinite(eb) & (ea > 0) & (eb > 0)
        if fin.sum() < min_pixels:
            continue
        lr = np.log(eb[fin] / ea[fin]) - math.log(t[b] / t[a])
        out.append((int(a), int(b), float(np.expm1(np.median(lr))), int(fin.sum())))
    return out
