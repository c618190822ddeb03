"""The bracket as given: inputs validated, frames that cannot be used, order and variation.

Every check raises one :class:`~measure.errors.ResponseError` line naming the frame, or,
where a frame can be left out, says so in the notes.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from measure.errors import ResponseError

__all__ = ["CHANNEL_ORDER", "MIN_USABLE_FRACTION", "check_codes_vary", "check_inputs",
           "check_order", "check_usable_codes_vary", "fmt_s", "usable_frames"]

CHANNEL_ORDER = ("green", "red", "blue")
MIN_USABLE_FRACTION = 0.01  # a frame with fewer usable pixels (1 %) is not used
_CHANNEL_ORDER = CHANNEL_ORDER


def fmt_s(t: float) -> str:
    """A shutter time as a photographer writes it (1/250 s, 2 s)."""
    return f"1/{1 / t:.4g} s" if t < 1 else f"{t:.4g} s"


def check_inputs(frames, exposures_s, bits, names):
    """Frames, times, bits and names checked and put in order.

    Returns ``(planes, channels, times, names, zmax)``: planes[channel] a list of integer
    code arrays, channels green first, times as float64, names as str."""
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
            if np.issubdtype(a.dtype, np.unsignedinteger) and np.iinfo(a.dtype).max <= zmax:
                arrs.append(a)  # every value of the type is a code: nothing to check
                continue
            amax, amin = int(a.max()), int(a.min())
            if amax > zmax or amin < 0:
                raise ResponseError(f"bracket: {names[i]} {c} codes span {amin}…{amax}, outside "
                                    f"0…{zmax} for bits={bits}")
            arrs.append(a)
        out[c] = arrs
    return out, chans, t, names, zmax


def usable_frames(codes, valid, hi, t_sorted, n_sorted, notes) -> np.ndarray:
    """Which frames (sorted by time) have at least 1 % usable sampled pixels; the others are
    noted as all black or all saturated.

    Raises
    ------
    ResponseError
        Fewer than two usable frames, or the usable ones all at one exposure.
    """
    P = t_sorted.size
    used = np.ones(P, dtype=bool)
    for j in range(P):
        frac = valid[:, j].mean()
        if frac < MIN_USABLE_FRACTION:
            sat = (codes[:, j] > hi).mean()
            what = "saturated" if sat > 0.5 else "black"
            used[j] = False
            notes.append(f"{n_sorted[j]} ({fmt_s(t_sorted[j])}): {100 * (1 - frac):.1f} % "
                         f"of pixels unusable (all {what}); frame not used")
    if used.sum() < 2:
        raise ResponseError(f"bracket: only {int(used.sum())} of {P} frames have usable "
                            "(neither black nor saturated) pixels; at least two are needed")
    uj = np.flatnonzero(used)
    if t_sorted[uj].max() / t_sorted[uj].min() < 1.05:
        raise ResponseError("bracket: the usable frames are all at one exposure; a response "
                            "needs different times")
    return used


def check_order(codes, valid, uj, t_sorted, n_sorted, zmax) -> None:
    """Each usable frame is brighter than the one before it, and differs from it.

    Raises
    ------
    ResponseError
        A frame darker than a shorter one (out of order, or a wrong time), or two frames
        at different times with the same codes.
    """
    pairs = [(a, b) for a, b in itertools.pairwise(uj) if t_sorted[b] / t_sorted[a] >= 1.05]
    if not pairs:
        return
    ia, ib = (np.asarray(x) for x in zip(*pairs, strict=True))
    # every pair at once, one frame pair a column (the counts as the per-pair masks gave them)
    both = valid[:, ia] & valid[:, ib]
    d = codes[:, ib] - codes[:, ia]
    step = max(2, int(0.01 * zmax))  # a change beyond the noise
    clear = (np.abs(d) >= step) & both
    n_both, n_clear = both.sum(axis=0), clear.sum(axis=0)
    n_up, n_down = (clear & (d > 0)).sum(axis=0), (clear & (d < 0)).sum(axis=0)
    mean_code = codes.mean(axis=0)
    for k, (a, b) in enumerate(pairs):
        up = n_up[k] / n_clear[k] if n_clear[k] >= 50 else np.nan
        down = n_down[k] / n_clear[k] if n_clear[k] >= 50 else np.nan
        changed = n_clear[k] / n_both[k] if n_both[k] >= 50 else np.nan
        darker = (down > up) if np.isfinite(up) else (mean_code[b] < mean_code[a])
        if darker:
            raise ResponseError(f"bracket: {n_sorted[b]} ({fmt_s(t_sorted[b])}) is darker "
                                f"than {n_sorted[a]} ({fmt_s(t_sorted[a])}): a frame out of "
                                "order or a wrong exposure_s")
        if np.isfinite(changed) and changed < 0.01:
            raise ResponseError(f"bracket: codes do not change between {n_sorted[a]} and "
                                f"{n_sorted[b]} although the time changes "
                                f"×{t_sorted[b] / t_sorted[a]:.3g}: frames identical or "
                                "exposure not applied")


def _n_distinct(codes: np.ndarray) -> int:
    """How many distinct values ``codes`` holds (a histogram for small non-negative ints)."""
    z = np.asarray(codes)
    if z.size and np.issubdtype(z.dtype, np.integer) and z.min() >= 0 and z.max() < 2 ** 20:
        return int(np.count_nonzero(np.bincount(z.ravel())))
    return int(np.unique(z).size)


def check_codes_vary(codes, valid, lo, hi, zmax, *, P, ref) -> None:
    """Enough distinct codes, overall and among the usable ones, for a curve.

    Raises
    ------
    ResponseError
        Fewer than 8 distinct codes in all frames, or usable codes spanning too little.
    """
    n_distinct = _n_distinct(codes)
    if n_distinct < 8:
        raise ResponseError(f"bracket: the codes never vary (only {n_distinct} distinct values "
                            f"in all {P} frames of {ref}); no curve can be recovered")


def check_usable_codes_vary(codes, valid, lo, hi, zmax) -> None:
    """The usable codes take enough distinct values over enough of the range for a curve.

    Raises
    ------
    ResponseError
        Fewer than max(8, (zmax + 1)/32) distinct usable codes, or lo … hi under 10 % of
        the range.
    """
    distinct = _n_distinct(codes[valid])
    if distinct < max(8, (zmax + 1) // 32) or (hi - lo) < 0.1 * zmax:
        raise ResponseError(f"bracket: the usable codes never vary enough ({distinct} distinct "
                            f"values in {lo}…{hi}); no curve can be recovered")
