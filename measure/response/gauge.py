"""The exponential ambiguity: which shutter series fixes the curve's γ, and the times kept.

A bracket determines the curve and the times only up to g → γ·g, ln t → γ·ln t (and a
common offset). The joint fit (first and last timed frame pinned, the others free) gives
the *pattern* of the times; :func:`choose_series` compares it with the standard shutter
series (exact powers of two in third stops, :func:`standard_series_s`) and with the nominal
times, each up to an affine map of ln t, and takes the standard series unless the nominal
times fit clearly better; the chosen hypothesis fixes γ and the offset (least squares over
the timed frames, weighted by their usable pixels). :func:`settle_times` then snaps the
times to the series (every frame within the tolerance), keeps them on it (a frame beyond
the plausible deviation) or keeps the data's, and says which in the notes.
"""

from __future__ import annotations

import math

import numpy as np

from measure.errors import ResponseError
from measure.response.bracket import fmt_s

__all__ = ["HALF_STOP", "check_half_stop", "choose_series", "settle_times",
           "standard_series_s"]

HALF_STOP = 0.5 * math.log(2.0)


def standard_series_s(exposures_s) -> np.ndarray:
    """The nearest exact shutter time of the third-stop series 2**(k/3) to each time.

    >>> [round(1 / t) for t in standard_series_s([1 / 15, 1 / 125, 1 / 250])]
    [16, 128, 256]
    """
    t = np.asarray(exposures_s, dtype=np.float64)
    return 2.0 ** (np.round(3.0 * np.log2(t)) / 3.0)


def choose_series(lt_fit, lt_std, lt_nom, weight, timed, *, std_is_nom: bool, notes):
    """The series that fixes γ, and the affine gauge (offset a, slope γ) of the fitted ln t.

    Parameters
    ----------
    lt_fit : ndarray, shape (P,)
        The joint fit's log times (its own gauge: two frames pinned).
    lt_std, lt_nom : ndarray, shape (P,)
        Log times of the standard series and as given.
    weight : ndarray, shape (P,)
        Usable fraction of each frame's sampled pixels (the gauge rests on the well-exposed).
    timed : ndarray of int
        The frames the joint fit timed.
    std_is_nom : bool
        The times given are the standard series already ("given").

    Returns
    -------
    (a, gamma, series) with series "standard", "nominal" or "given".

    Raises
    ------
    ResponseError
        γ ≤ 0: the data do not order the frames by exposure.
    """
    series = "standard" if not std_is_nom else "given"
    x = lt_fit[timed]
    rms = {}
    coef = {}
    wf = np.sqrt(weight[timed])
    for nm, h in (("standard", lt_std[timed]), ("nominal", lt_nom[timed])):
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
    cf = coef[series if series != "given" else "standard"]
    a, gamma = float(cf[0]), float(cf[1])
    if not gamma > 0:
        raise ResponseError("bracket: the data do not order the frames by exposure; "
                            "a frame out of order or wrong exposure times")
    return a, gamma, series


def check_half_stop(lt_final, hyp, timed, t_sorted, n_sorted) -> None:
    """No timed frame more than half a stop off its series.

    Raises
    ------
    ResponseError
        A frame out of order or mislabelled.
    """
    dev = lt_final - hyp
    for j in timed:
        if abs(dev[j]) > HALF_STOP:
            raise ResponseError(f"bracket: {n_sorted[j]} is given as {fmt_s(t_sorted[j])} but "
                                f"the data put it at {fmt_s(float(np.exp(lt_final[j])))}: a "
                                "frame out of order or a wrong exposure_s")


def settle_times(lt_final, hyp, timed, *, series: str, snap_tolerance: float,
                 plausible_deviation: float, notes) -> np.ndarray:
    """The log times the curve is refitted with: snapped to the series when every timed
    frame is within ``snap_tolerance`` of it, kept on it when one is beyond
    ``plausible_deviation``, otherwise the data's (noted either way)."""
    worst = float(np.max(np.abs((lt_final - hyp)[timed])))
    if snap_tolerance > 0 and worst <= snap_tolerance:
        notes.append(f"exposure times snapped to the {series} series (the data put every "
                     f"frame within {100 * worst:.1f} % of it; tolerance "
                     f"{100 * snap_tolerance:.1f} %)")
        return hyp.copy()
    if worst > plausible_deviation:
        notes.append(f"exposure times kept on the {series} series: the free fit put a frame "
                     f"{100 * worst:.1f} % off it, more than a shutter or lamp plausibly "
                     f"errs ({100 * plausible_deviation:.0f} %); the data (dark or few "
                     "usable pixels) cannot refine them")
        return hyp.copy()
    notes.append(f"exposure times refined: the data put frames up to {100 * worst:.1f} % "
                 f"off the {series} series (flicker or a non-standard shutter)")
    return lt_final
