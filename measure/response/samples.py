"""Choosing the pixels the curve is fitted on: masks and a stratified sample.

The curve has 256 (or a few thousand) unknowns and the frames millions of pixels: the fit
needs far fewer. Pixels are drawn at random (a fixed seed) as candidates
(:func:`candidate_codes`: max(5·n_fit, 60 000) positions, every frame's code there and the
largest of its four neighbours); a code is usable between the histogram's ends (code 0, the
top code and any pile-up dropped; a black pedestal above the floor, :func:`black_floor`)
and where no neighbour is saturated (JPEG ringing). From the candidates usable in two
frames or more and that respond to the exposure (:func:`responds`), ``n_fit`` are chosen
evenly over the scene's brightness (:func:`stratify`, 64 bins of the sum of a pixel's codes
over the frames: every code range and every frame is represented). The times are refined
on the middle of the code range only (:func:`timing_sample`).
"""

from __future__ import annotations

import math

import numpy as np

from measure.errors import ResponseError
from measure.response._common import Samples

__all__ = ["QUIET_FRACTION", "QUIET_MARGIN", "black_floor", "candidate_codes", "fit_sample",
           "pileup_limits", "responds", "sample_of", "stratify", "timing_sample"]

QUIET_MARGIN = 0.2     # a frame's time is refined from codes 20 … 80 % of the usable range,
QUIET_FRACTION = 0.05  # and only if 5 % of the sampled pixels are seen there in the frame
_QUIET_MARGIN, _QUIET_FRACTION = QUIET_MARGIN, QUIET_FRACTION


def pileup_limits(hist: np.ndarray, zmax: int) -> tuple[int, int]:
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


def black_floor(codes: np.ndarray, zmax: int) -> int | None:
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


def responds(codes: np.ndarray, valid: np.ndarray, log_t: np.ndarray, zmax: int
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
    first, last = _first_last(valid)
    ok = last > first
    f0, f1 = np.clip(first, 0, P - 1), np.clip(last, 0, P - 1)
    rows = np.arange(n)
    rise = codes[rows, f1] - codes[rows, f0]
    span = log_t[f1] - log_t[f0]
    step = max(3.0, 0.02 * zmax)
    return ~(ok & (span >= math.log(4.0) - 1e-6) & (rise < step))


def _frame_bits(valid: np.ndarray) -> np.ndarray | None:
    """Each row's valid frames as the bits of one integer (frame j: bit j), for P ≤ 16;
    None otherwise. Reductions along the short frame axis cost numpy a loop a row: a
    packed byte and a table look-up do them in a tenth of the time."""
    P = valid.shape[1]
    if P > 16:
        return None
    b = np.packbits(valid, axis=1, bitorder="little")
    return b[:, 0].astype(np.int64) if P <= 8 else b[:, 0] | (b[:, 1].astype(np.int64) << 8)


def _bit_tables(P: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lowest set bit, highest set bit, bits set) of every 8-bit (P ≤ 8) or 16-bit
    integer (0: −1, −1, 0)."""
    nbits = 8 if P <= 8 else 16
    if nbits not in _BIT_TABLES:
        v = np.arange(2 ** nbits)
        bits = (v[:, None] >> np.arange(nbits)) & 1
        low = np.where(v > 0, np.argmax(bits, axis=1), -1)
        high = np.where(v > 0, nbits - 1 - np.argmax(bits[:, ::-1], axis=1), -1)
        _BIT_TABLES[nbits] = (low, high, bits.sum(axis=1))
    return _BIT_TABLES[nbits]


_BIT_TABLES: dict = {}


def _first_last(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row the first and last valid frame (P and −1 where none)."""
    P = valid.shape[1]
    v = _frame_bits(valid)
    if v is None:
        frame = np.arange(P)
        return np.where(valid, frame, P).min(axis=1), np.where(valid, frame, -1).max(axis=1)
    low, high, _ = _bit_tables(P)
    return np.where(v > 0, low[v], P), high[v]


def n_valid(valid: np.ndarray) -> np.ndarray:
    """Per row the number of valid frames (``valid.sum(axis=1)``)."""
    v = _frame_bits(valid)
    return valid.sum(axis=1) if v is None else _bit_tables(valid.shape[1])[2][v]


def stratify(key: np.ndarray, eligible: np.ndarray, n_fit: int, rng) -> np.ndarray:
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
    sort = np.argsort(b_o.astype(np.uint8), kind="stable")  # 64 bins: numpy's radix sort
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



def candidate_codes(planes, chans, order, *, ref, zmax, n_fit, rng, notes):
    """Codes of the candidate pixels in every frame, with their usable range, per channel.

    Returns ``{channel: (codes (n, P) int64, valid (n, P) bool, lo, hi)}``; frames sorted
    by time (``order``). A black pedestal on the reference channel is noted."""
    H, W = planes[ref][0].shape
    n_cand = int(min(H * W, max(5 * n_fit, 60000)))
    cand = {}
    r_idx = rng.integers(0, H, size=n_cand)
    c_idx = rng.integers(0, W, size=n_cand)
    # flat indices of each candidate and of its four neighbours, in memory order (the
    # gathers then walk each frame once; ``back`` restores the candidates' order)
    by_pos = np.argsort(r_idx * W + c_idx)  # ties are one pixel: any order of them will do
    back = np.empty_like(by_pos)
    back[by_pos] = np.arange(by_pos.size)
    r_s, c_s = r_idx[by_pos], c_idx[by_pos]
    at = np.stack([r_s * W + c_s,
                   np.clip(r_s - 1, 0, H - 1) * W + c_s, np.clip(r_s + 1, 0, H - 1) * W + c_s,
                   r_s * W + np.clip(c_s - 1, 0, W - 1), r_s * W + np.clip(c_s + 1, 0, W - 1)])
    P = len(order)
    for c in chans:
        # each frame's five codes a candidate, gathered in memory order into one (P, 5, n)
        # array (``take`` into it, unchecked: the indices are in range), the masks formed
        # there, then put in the candidates' order as (n, P)
        got = np.empty((P, 5, n_cand), dtype=np.result_type(*(planes[c][i] for i in order)))
        for k, i in enumerate(order):
            np.take(np.ravel(planes[c][i]).astype(got.dtype, copy=False), at, out=got[k],
                    mode="clip")
        z, nb = got[:, 0, :], got[:, 1:, :].max(axis=1)  # each (P, n)
        hist = np.bincount(z.ravel(), minlength=zmax + 1)
        codes = np.ascontiguousarray(z[:, back].T, dtype=np.int64)  # shape (n, P)
        lo, hi = pileup_limits(hist, zmax)
        floor = black_floor(codes, zmax)
        if floor is not None and floor + 1 > lo:
            lo = floor + 1
            if c == ref:
                notes.append(f"black floor: the darkest frames sit at code ~{floor} where the "
                             f"scene is dark (a pedestal); codes ≤ {floor} not used")
        valid = np.ascontiguousarray(((z >= lo) & (z <= hi) & (nb <= hi))[:, back].T)
        cand[c] = (codes, valid, lo, hi)
    return cand


def fit_sample(codes, valid, used, t_sorted, *, hi, zmax, n_fit, rng, notes) -> np.ndarray:
    """Indices of the candidates the curve is fitted on: usable in two frames or more,
    responding to the exposure, spread evenly over the scene's brightness.

    Raises
    ------
    ResponseError
        Fewer than 50 such pixels.
    """
    nvalid = n_valid(valid & used)
    lit = responds(codes, valid & used, np.log(t_sorted), zmax)
    n_unlit = int(((nvalid >= 2) & ~lit).sum())
    if n_unlit > 0.005 * max(int((nvalid >= 2).sum()), 1):
        notes.append(f"{100 * n_unlit / codes.shape[0]:.1f} % of the sampled pixels do not "
                     "respond to the exposure (unlit: outside the image circle or a black "
                     "surround); not used")
    key = np.where(valid & used, codes, np.where(codes > hi, 1.3 * zmax, 0)).sum(axis=1)
    pick = stratify(key.astype(np.float64), (nvalid >= 2) & lit, n_fit, rng)
    if pick.size < 50:
        raise ResponseError(f"bracket: only {pick.size} pixels are usable in two frames or "
                            "more; frames too far apart in exposure or the scene is flat")
    return pick


def sample_of(cand, c, pick, used, zmax) -> Samples:
    """The method's :class:`Samples` of channel ``c`` on the chosen pixels."""
    cc, vv, _, _ = cand[c]
    v = vv[pick] & used[None, :]
    z = cc[pick].astype(np.float64)
    zz = z[v]
    if zz.size == 0:
        raise ResponseError(f"bracket: channel {c} has no usable codes")
    return Samples(codes=z, valid=v, zmax=zmax, lo_code=int(zz.min()), hi_code=int(zz.max()))


def timing_sample(s_ref: Samples, used, *, time_margin: float):
    """Which frames the data can time, and the sample to time them on.

    The times are estimated on the middle of the code range: the toe and shoulder, where
    g' is steep and the codes noisy, bias the darkest and brightest frames' times
    (measured: up to 5 % on a film-scan S-curve); the curve is refitted on the full range
    with the times fixed afterwards. A frame's time is told by its observations clear of
    the toe and the shoulder (the middle 60 % of the usable codes): a frame seen almost only
    at toe codes (noise comparable to the signal) has a time biased by several % (the noisy
    codes regress toward where the frame's exposures are dense), so it is not timed here
    (measured: the darkest frame of make_bracket 2000×1312, 99 % below code 20, came out
    4–7 % off).

    Returns ``(timed, s_mid)``: the frames with ≥ 200 mid-range observations and ≥ 5 % of
    the pixels (at least 200) seen at quiet codes, and the sample restricted to codes
    ``time_margin`` inside the usable range.
    """
    span = s_ref.hi_code - s_ref.lo_code
    mlo = int(s_ref.lo_code + time_margin * span)
    mhi = int(s_ref.hi_code - time_margin * span)
    qlo = s_ref.lo_code + _QUIET_MARGIN * span
    qhi = s_ref.hi_code - _QUIET_MARGIN * span
    quiet = s_ref.valid & (s_ref.codes >= qlo) & (s_ref.codes <= qhi)
    quiet &= (s_ref.valid.sum(axis=1) >= 2)[:, None]
    n_quiet = quiet.sum(axis=0)
    inr = s_ref.valid & (s_ref.codes >= mlo) & (s_ref.codes <= mhi)
    inr &= (inr.sum(axis=1) >= 2)[:, None]
    n_mid = inr.sum(axis=0)
    timed = np.flatnonzero(used & (n_mid >= 200)
                           & (n_quiet >= max(200, _QUIET_FRACTION * s_ref.codes.shape[0])))
    s_mid = Samples(codes=s_ref.codes, valid=s_ref.valid, zmax=s_ref.zmax, lo_code=mlo,
                    hi_code=mhi)
    return timed, s_mid
