"""Tick locations, tick labels and text extents of the SVG canvas (no font is read).

Linear axes get "nice" ticks, 1, 2 or 5 times a power of ten, at most ``nbins`` intervals
across the view; log10 axes get their decades, labelled "10⁻³" (superscripts as plain
text). Text widths are estimated from a per-character table of a sans-serif face
(DejaVu Sans proportions), good to a few per cent: enough to place axis labels and
legends, which the browser then renders with its own font.
"""

from __future__ import annotations

import math

import numpy as np

_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")
_STEPS = (1.0, 2.0, 5.0, 10.0)

#: advance widths in em of a sans-serif face (DejaVu Sans), by character class
_NARROW = set("iljI.,:;'|!()[]{}ft ·")
_WIDE = set("mwMW%@")
_UPPER_EM, _DIGIT_EM, _LOWER_EM = 0.70, 0.636, 0.56


def nice_ticks(lo: float, hi: float, nbins: int = 5, *, steps=_STEPS) -> np.ndarray:
    """Ticks inside [lo, hi] (either order) at multiples of a 1-2-5 step.

    The step is the smallest 1, 2 or 5 (or one of ``steps``, ascending, ending at 10)
    times a power of ten that cuts the span into at most ``nbins`` intervals.

    >>> nice_ticks(0, 92.3, 5).tolist()
    [0.0, 20.0, 40.0, 60.0, 80.0]
    """
    lo, hi = (float(lo), float(hi)) if lo <= hi else (float(hi), float(lo))
    span = hi - lo
    if not (math.isfinite(span) and span > 0):
        return np.array([lo]) if math.isfinite(lo) else np.array([])
    raw = span / max(int(nbins), 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in steps if m * mag >= raw * (1 - 1e-9))
    k0, k1 = math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9)
    ticks = np.arange(k0, k1 + 1) * step
    ticks[np.abs(ticks) < step * 1e-9] = 0.0
    return ticks


def log_ticks(lo: float, hi: float) -> np.ndarray:
    """The decades 10^k inside [lo, hi] (values > 0, either order).

    >>> log_ticks(3e-4, 1.2).tolist()
    [0.001, 0.01, 0.1, 1.0]
    """
    lo, hi = sorted((float(lo), float(hi)))
    if not (hi > 0 and lo > 0):
        return np.array([])
    k0, k1 = math.ceil(math.log10(lo) - 1e-9), math.floor(math.log10(hi) + 1e-9)
    return 10.0 ** np.arange(k0, k1 + 1)


def decade_label(value: float) -> str:
    """"10⁻³" at a decade, "" between (plain text: no math renderer)."""
    if not value > 0:
        return ""
    e = math.log10(value)
    return "10" + str(round(e)).translate(_SUPERSCRIPT) if abs(e - round(e)) < 1e-6 else ""


def format_ticks(ticks: np.ndarray) -> list[str]:
    """Plain labels for linear ticks: as many decimals as their step needs, a true minus
    sign ("−2"), no offset or scale factor.

    >>> format_ticks(np.array([-0.5, 0.0, 0.5]))
    ['−0.5', '0.0', '0.5']
    """
    t = np.asarray(ticks, float)
    if t.size == 0:
        return []
    step = float(np.min(np.diff(t))) if t.size > 1 else abs(float(t[0])) or 1.0
    dec = max(0, min(12, -math.floor(math.log10(step) + 1e-9)))
    # a 1-2-5 step keeps one significant digit; 1003.15 ticks with step 0.15 need two
    while dec < 12 and np.any(np.abs(np.round(t, dec) - t) > step * 1e-6):
        dec += 1
    out = []
    for v in t:
        s = f"{v:.{dec}f}"
        if float(s) == 0:
            s = s.lstrip("-")
        out.append(s.replace("-", "−"))
    return out


def text_width_px(text: str, size_px: float) -> float:
    """Estimated advance width of ``text`` at ``size_px`` in a sans-serif face."""
    em = 0.0
    for ch in text:
        if ch in _NARROW:
            em += 0.30
        elif ch in _WIDE:
            em += 0.90
        elif ch.isdigit() or ch in "−+=<>~±":
            em += _DIGIT_EM
        elif ch.isupper():
            em += _UPPER_EM
        else:
            em += _LOWER_EM
    return em * size_px
