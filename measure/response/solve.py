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
  not grow with the frame size (:mod:`measure.response.samples`);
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

The steps of :func:`solve_response`, each in its module: the bracket checked
(:mod:`~measure.response.bracket`), registered (:mod:`~measure.response.align`), the pixels
chosen (:mod:`~measure.response.samples`), the joint fit of the curve and the free times
(the method), the gauge and the times settled (:mod:`~measure.response.gauge`), the frames
it could not time timed against a neighbour (:mod:`~measure.response.timing`), the curve of
every channel with the times fixed.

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
from measure.response.bracket import (
    CHANNEL_ORDER,
    check_codes_vary,
    check_inputs,
    check_order,
    check_usable_codes_vary,
    fmt_s,
    usable_frames,
)
from measure.response.gauge import (
    check_half_stop,
    choose_series,
    settle_times,
    standard_series_s,
)
from measure.response.samples import candidate_codes, fit_sample, sample_of, timing_sample
from measure.response.timing import time_the_rest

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

_CHANNEL_ORDER = CHANNEL_ORDER
#: A measured time further than this (relative) from the series is not believed: a third of
#: a stop, what mechanical shutters at their fastest speeds are seen to run off (the
#: Memorial Church bracket: 1/128 … 1/1024 s measured 6 … 17 % short, a smooth trend with
#: speed); beyond half a stop a frame is called mislabelled.
PLAUSIBLE_DEVIATION = 2.0 ** (1.0 / 3.0) - 1.0


def validate_method(method: str) -> Callable[..., MethodFit]:
    """The fit function of ``method``; ResponseError naming the choices otherwise."""
    try:
        return METHODS[method]
    except (KeyError, TypeError):
        raise ResponseError(f"response method {method!r} is not one of: "
                            f"{', '.join(sorted(METHODS))}") from None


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
        if z.dtype == np.uint8 and n >= 256 and z.size:
            # every code is in the table: one look-up (OpenCV's, ~4× numpy's gather)
            import cv2

            table = np.ascontiguousarray(e[:256], dtype=np.float32)
            return cv2.LUT(np.ascontiguousarray(z).reshape(-1, 1), table).reshape(z.shape)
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
    planes, chans, t_nom, names, zmax, shifts, notes = _bracket_of(
        frames, exposures_s, bits, names, channels, align)
    P = t_nom.size
    order = np.argsort(t_nom, kind="stable")
    t_sorted = t_nom[order]
    n_sorted = [names[i] for i in order]
    ref = chans[0]

    # ---- the pixels, and the frames that cannot be used (reference channel)
    rng = np.random.default_rng(seed)
    n_fit = n_pixels or (10000 if zmax <= 255 else 12000)
    cand = candidate_codes(planes, chans, order, ref=ref, zmax=zmax, n_fit=n_fit, rng=rng,
                           notes=notes)
    codes, valid, lo, hi = cand[ref]
    check_codes_vary(codes, valid, lo, hi, zmax, P=P, ref=ref)
    used = usable_frames(codes, valid, hi, t_sorted, n_sorted, notes)
    check_order(codes, valid, np.flatnonzero(used), t_sorted, n_sorted, zmax)
    check_usable_codes_vary(codes, valid, lo, hi, zmax)
    pick = fit_sample(codes, valid, used, t_sorted, hi=hi, zmax=zmax, n_fit=n_fit, rng=rng,
                      notes=notes)
    s_ref = sample_of(cand, ref, pick, used, zmax)

    # ---- the curve and the times on the reference channel
    fit_ref, lt_final, times = _fit_times(
        fit_fn, s_ref, valid.mean(axis=0), used, t_sorted, n_sorted, time_margin=time_margin,
        snap_tolerance=snap_tolerance, plausible_deviation=plausible_deviation, notes=notes)
    if times.free and times.timed.size and times.rest.size:
        lt_final, changed = time_the_rest(
            times.rest.tolist(), times.timed, lt_final, times.hyp,
            [planes[ref][i] for i in order], fit_ref, s_ref.lo_code, s_ref.hi_code, zmax,
            n_sorted, times.series, notes, snap_tolerance, plausible_deviation)
        if changed[used].any():
            fit_ref = fit_fn(s_ref, lt_final.copy(), np.zeros(P, dtype=bool))

    # ---- every channel's curve, the times fixed
    exposure, vrange, residuals, resid_rms = _channel_curves(
        fit_fn, fit_ref, s_ref, ref, times, lt_final,
        {c: sample_of(cand, c, pick, used, zmax) for c in chans[1:]}, zmax, notes)
    return _in_given_order(order, notes, method=method, bits=int(bits),
                           codes=np.arange(zmax + 1), exposure=exposure, valid_range=vrange,
                           t_nom=t_nom, lt_final=lt_final, residual_rms=resid_rms,
                           series=times.series, used=used, residuals=residuals, names=names,
                           shifts=shifts)


def _bracket_of(frames, exposures_s, bits, names, channels, align):
    """The checked bracket: (planes, channels with the reference first, nominal times,
    names, top code, whole-pixel frame shifts, notes so far); the frames registered when
    ``align`` and the camera moved."""
    planes, chans, t_nom, names, zmax = check_inputs(frames, exposures_s, bits, names)
    shifts = np.zeros((t_nom.size, 2), dtype=np.int64)
    notes: list[str] = []
    if align:
        planes, shifts, notes = align_frames(planes, t_nom, bits=bits, names=names)
        notes = list(notes)
    if channels is not None:
        missing = [c for c in channels if c not in planes]
        if missing:
            raise ResponseError(f"bracket: no {missing[0]} channel (given: {', '.join(chans)})")
        chans = [c for c in chans if c in channels]
    if t_nom.max() / t_nom.min() < 1.05:
        raise ResponseError(f"bracket: all {t_nom.size} frames are at one exposure "
                            f"({fmt_s(float(t_nom[0]))}); a response needs different times")
    if chans[0] != "green":
        notes.append(f"no green channel: exposure times fixed on {chans[0]}")
    return planes, chans, t_nom, names, zmax, shifts, notes


def _in_given_order(order, notes, *, t_nom, lt_final, used, shifts, names,
                    **fields) -> ResponseCurve:
    """The curve, its per-frame figures back in the order the frames were given."""
    P = t_nom.size
    inv = np.empty(P, dtype=np.int64)
    inv[order] = np.arange(P)
    if not np.all(order == np.arange(P)) and not np.all(order == np.arange(P)[::-1]):
        notes.append("frames were not in order of exposure time; sorted by the times given")
    return ResponseCurve(**fields, exposures_nominal_s=tuple(float(x) for x in t_nom),
                         exposures_refined_s=tuple(float(x) for x in np.exp(lt_final)[inv]),
                         notes=tuple(notes),
                         exposures_standard_s=tuple(float(x) for x in standard_series_s(t_nom)),
                         frames_used=tuple(bool(u) for u in used[inv]), names=tuple(names),
                         frame_shifts_px=tuple((int(x), int(y)) for x, y in shifts))


@dataclass(frozen=True)
class _Times:
    """What the joint fit settled: the series (hypothesis) and its log times ``hyp``, which
    frames it timed and which it did not (``rest``), whether any time was free, and the
    gauge (a, γ) still to apply to the reference fit's g."""

    series: str
    hyp: np.ndarray
    timed: np.ndarray
    rest: np.ndarray
    free: bool
    a: float
    gamma: float


def _fit_times(fit_fn, s_ref: Samples, weight, used, t_sorted, n_sorted, *, time_margin,
               snap_tolerance, plausible_deviation, notes):
    """The joint fit of the curve and the free times, the gauge, the times settled.

    The first and last timed frames are pinned (a temporary gauge); the others are free
    where the data can time them (:func:`~measure.response.samples.timing_sample`) and at
    least three distinct times are timed. Returns ``(fit, log times, _Times)``; the fit is
    refitted with the settled times fixed where any were free.
    """
    P = t_sorted.size
    uj = np.flatnonzero(used)
    lt_nom = np.log(t_sorted)
    lt_std = np.log(standard_series_s(t_sorted))
    std_is_nom = bool(np.max(np.abs(lt_std - lt_nom)) < 1e-3)
    distinct_t = np.unique(np.round(lt_std[uj], 3)).size
    uj_t, s_mid = uj, s_ref
    free = np.zeros(P, dtype=bool)
    if distinct_t >= 3:
        timed, mid = timing_sample(s_ref, used, time_margin=time_margin)
        if np.unique(np.round(lt_std[timed], 3)).size >= 3:
            free[timed] = True
            free[timed[0]] = free[timed[-1]] = False
            uj_t, s_mid = timed, mid
    fit = fit_fn(s_mid, lt_std.copy(), free)
    a, gamma, series = 0.0, 1.0, ("standard" if not std_is_nom else "given")
    if free.any():
        a, gamma, series = choose_series(fit.log_t, lt_std, lt_nom, weight, uj_t,
                                         std_is_nom=std_is_nom, notes=notes)
    else:
        notes.append(f"{len(uj)} usable frames at {distinct_t} distinct times: the exposure "
                     "ratios cannot be refined from the data; taken from the standard series "
                     "(powers of two in third stops)" if not std_is_nom else
                     f"{len(uj)} usable frames at {distinct_t} distinct times: the exposure "
                     "ratios cannot be refined from the data; taken as given")
    lt_final = (fit.log_t - a) / gamma
    hyp = lt_nom if series == "nominal" else lt_std
    rest = np.setdiff1d(np.arange(P), uj_t)  # frames the joint fit did not time (unused too)
    lt_final[rest] = hyp[rest]
    check_half_stop(lt_final, hyp, uj_t, t_sorted, n_sorted)
    if free.any():
        lt_final = settle_times(lt_final, hyp, uj_t, series=series,
                                snap_tolerance=snap_tolerance,
                                plausible_deviation=plausible_deviation, notes=notes)
        fit = fit_fn(s_ref, lt_final.copy(), np.zeros(P, dtype=bool))
        a, gamma = 0.0, 1.0
    return fit, lt_final, _Times(series, hyp, uj_t, rest, bool(free.any()), a, gamma)


def _curve_of(fitres, lo_c, hi_c, shift, scale, zmax):
    """Relative exposure per code (1 at the top usable code, NaN outside lo … hi)."""
    codes_all = np.arange(zmax + 1, dtype=np.float64)
    e = np.full(zmax + 1, np.nan)
    sel = (codes_all >= lo_c) & (codes_all <= hi_c)
    lg = (fitres.g(codes_all[sel]) - shift) / scale
    e[sel] = np.exp(lg - lg[-1])
    return e


def _binned_median(r: np.ndarray, bi: np.ndarray, cnt: np.ndarray) -> np.ndarray:
    """The median of ``r`` in each bin (``bi`` the bin of each, ``cnt`` the counts; NaN
    where empty), as np.median gives it: one sort by (bin, value), the middle of each run.

    The sort is ``np.lexsort((r, bi))``'s order made as a sort of the values and then a
    stable sort of their bins (a radix sort for fewer than 256 bins): 3-4× faster."""
    by_r = np.argsort(r)
    b = bi[by_r]
    b = b.astype(np.uint8) if cnt.size <= 256 else b
    rs = r[by_r[np.argsort(b, kind="stable")]]
    starts = np.cumsum(cnt) - cnt
    top = max(rs.size - 1, 0)
    a = rs[np.minimum(starts + (cnt - 1) // 2, top)] if rs.size else np.zeros(cnt.size)
    b = rs[np.minimum(starts + cnt // 2, top)] if rs.size else np.zeros(cnt.size)
    return np.where(cnt > 0, 0.5 * (a + b), np.nan)


def _bins_of(z: np.ndarray, edges: np.ndarray, nb: int) -> np.ndarray:
    """The bin (``searchsorted(edges, z, "right") − 1`` clipped to 0 … nb − 1) of every
    value of ``z``; for whole-number codes by a search of each distinct code and a gather
    (the same bins: they depend on the value alone)."""
    zi = z.astype(np.int64)
    if z.size and np.array_equal(zi, z) and zi.min() >= 0 and zi.max() < 2 ** 17:
        table = np.searchsorted(edges, np.arange(zi.max() + 1.0), side="right") - 1
        return np.clip(table, 0, nb - 1)[zi]
    return np.clip(np.searchsorted(edges, z, side="right") - 1, 0, nb - 1)


def _residual_profile(fitres, lo_c, hi_c, scale) -> ResidualProfile:
    """The fit's residuals in up to 64 code bins: median, rms and count per bin."""
    nb = min(64, hi_c - lo_c + 1)
    edges = np.linspace(lo_c, hi_c + 1, nb + 1)
    zc = fitres.obs_codes
    r = fitres.obs_residual / scale
    bi = _bins_of(zc, edges, nb)
    cnt = np.bincount(bi, minlength=nb)
    med = _binned_median(r, bi, cnt)
    rms_b = np.sqrt(np.bincount(bi, weights=r ** 2, minlength=nb) / np.maximum(cnt, 1))
    rms_b[cnt == 0] = np.nan
    return ResidualProfile(code=0.5 * (edges[:-1] + edges[1:]), median=med, rms=rms_b,
                           count=cnt)


def _channel_curves(fit_fn, fit_ref, s_ref, ref, times: _Times, lt_final, others, zmax, notes):
    """The reference channel's curve and the other channels' (fitted with the times fixed).

    Returns ``(exposure, valid_range, residuals, residual_rms)`` as ResponseCurve holds them;
    a channel whose fit fails is left out, noted."""
    P = lt_final.size
    lo, hi = s_ref.lo_code, s_ref.hi_code
    exposure = {ref: _curve_of(fit_ref, lo, hi, times.a, times.gamma, zmax)}
    vrange = {ref: (lo, hi)}
    residuals = {ref: _residual_profile(fit_ref, lo, hi, times.gamma)}
    r_ref = fit_ref.obs_residual / times.gamma
    resid_rms = float(np.sqrt(np.mean(r_ref ** 2))) if r_ref.size else float("nan")
    for c, s_c in others.items():
        try:
            f_c = fit_fn(s_c, lt_final.copy(), np.zeros(P, dtype=bool))
        except (ValueError, np.linalg.LinAlgError) as exc:
            notes.append(f"channel {c}: no curve ({exc})")
            continue
        exposure[c] = _curve_of(f_c, s_c.lo_code, s_c.hi_code, 0.0, 1.0, zmax)
        vrange[c] = (s_c.lo_code, s_c.hi_code)
        residuals[c] = _residual_profile(f_c, s_c.lo_code, s_c.hi_code, 1.0)
    return exposure, vrange, residuals, resid_rms


# --------------------------------------------------------------------------- raw linearity


def _linear_samples(frames, valid, order, names) -> list[np.ndarray]:
    """The same ≤ 400 000 random sites (fixed seed) of every frame, sorted by time; NaN where
    a site is not finite or not valid."""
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
    return data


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
    data = _linear_samples(frames, valid, order, names)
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
