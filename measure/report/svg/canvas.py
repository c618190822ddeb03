"""The canvas: a figure of panels (axes) that collects marks and writes one ``<svg>``.

Lengths of the canvas are pixels (1/96 in, the report's CSS pixel); stroke widths, marker
sizes and font sizes are points (1/72 in), as the figure code has always given them.
Nothing is drawn until :meth:`Figure.to_svg`: a panel's limits, ticks and legend are
settled then, from every mark it holds (and from the panels that share its x axis).
"""

from __future__ import annotations

import html
import itertools

import numpy as np

from measure.report.svg import marks as M

PT = 96 / 72  # px per point
#: the report's look (the former matplotlib rc style)
STYLE = {"font": 8.5, "title": 9.0, "label": 8.5, "tick": 7.5, "legend": 7.5,
         "grid_color": "#e3e7eb", "grid_lw": 0.6, "lw": 1.3, "tick_len": 3.5,
         "tick_lw": 0.8, "tick_pad": 3.5, "spine_lw": 0.8, "title_pad": 6.0,
         "label_pad": 4.0}
_DASHES = {"-": None, "--": (3.7, 1.6), ":": (1.0, 1.65), "-.": (6.4, 1.6, 1.0, 1.6)}
_Z = {"image": 0, "patch": 1, "line": 2, "top": 3}

_counter = itertools.count(1)


def number_figures(start: int) -> None:
    """Tag the next figure's ids ``f<start>-`` (then ``start + 1``, ...)."""
    global _counter
    _counter = itertools.count(start)


def _e(s: str) -> str:
    """Text content escaped; runs of spaces kept (SVG collapses them)."""
    return html.escape(str(s), quote=True).replace("  ", " \u00a0")


def text(x: float, y: float, s: str, *, size: float, anchor: str = "start",
         va: str = "baseline", rotate: float = 0.0, color: str = "#000",
         weight: str | None = None) -> str:
    """One ``<text>`` (lines split at "\\n"), ``size`` in pt, ``va`` one of
    top/center/bottom/baseline, ``rotate`` degrees counter-clockwise on the screen."""
    lines = str(s).split("\n")
    px = size * PT
    n = len(lines)
    first = {"top": 0.76 * px, "center": 0.38 * px - 0.6 * px * (n - 1),
             "bottom": -0.24 * px - 1.2 * px * (n - 1)}.get(va, 0.0)
    attrs = f' font-size="{M.fmt(px)}"'
    if anchor != "start":
        attrs += f' text-anchor="{anchor}"'
    if color != "#000":
        attrs += f' fill="{color}"'
    if weight:
        attrs += f' font-weight="{weight}"'
    if rotate:
        pos = f' transform="translate({M.fmt(x)},{M.fmt(y)}) rotate({M.fmt(-rotate)})"'
        x0 = y0 = 0.0
    else:
        pos, x0, y0 = "", x, y
    if n == 1:
        return f'<text x="{M.fmt(x0)}" y="{M.fmt(y0 + first)}"{pos}{attrs}>{_e(s)}</text>'
    spans = "".join(f'<tspan x="{M.fmt(x0)}" dy="{M.fmt(first if i == 0 else 1.2 * px)}">'
                    f"{_e(line)}</tspan>" for i, line in enumerate(lines))
    return f'<text x="{M.fmt(x0)}" y="{M.fmt(y0)}"{pos}{attrs}>{spans}</text>'


#: matplotlib's one-letter colours
_NAMED = {"k": "#000", "w": "#fff", "r": "#f00", "g": "#008000", "b": "#00f"}


def color(c: str) -> str:
    """An SVG colour ("k" → "#000"; "#rrggbb" and names as they are)."""
    return _NAMED.get(c, c)


def stroke(color: str, lw: float, *, ls="-", alpha: float = 1.0) -> str:
    """Stroke attributes: colour, width (pt), dash ("-", "--", ":", "-." or matplotlib's
    (offset, (on, off, ...)) in units of the width) and opacity."""
    w = max(lw * PT, 0.1)
    out = f'fill="none" stroke="{_NAMED.get(color, color)}" stroke-width="{M.fmt(w)}"'
    pattern = _DASHES.get(ls) if isinstance(ls, str) else tuple(ls[1])
    if pattern:
        out += ' stroke-dasharray="' + ",".join(M.fmt(max(p * w, 0.1)) for p in pattern) + '"'
    if alpha < 1:
        out += f' stroke-opacity="{alpha:.3g}"'
    return out + ' stroke-linejoin="round"'


class Scale:
    """One axis' scale (linear or log10), shared by the panels that share the axis."""

    def __init__(self, log: bool = False):
        self.log = log
        self.lim: list[float | None] = [None, None]
        self._data: list[tuple[float, float]] = []
        self._tight = False

    def add(self, values, *, tight: bool = False) -> None:
        """Widen the automatic limits to hold ``values`` (finite; > 0 on a log scale)."""
        v = np.asarray(values, float).ravel()
        v = v[np.isfinite(v) & (v > 0)] if self.log else v[np.isfinite(v)]
        if v.size:
            self._data.append((float(v.min()), float(v.max())))
            self._tight |= tight

    def limits(self) -> tuple[float, float]:
        """(low end, high end) as drawn: given limits, else the data ± 5 %."""
        lo, hi = self.lim
        if lo is None or hi is None:
            if self._data:
                a = min(d[0] for d in self._data)
                b = max(d[1] for d in self._data)
            else:
                a, b = (1.0, 10.0) if self.log else (0.0, 1.0)
            ta, tb = (np.log10(a), np.log10(b)) if self.log else (a, b)
            pad = 0.0 if self._tight else 0.05 * (tb - ta)
            if tb == ta:
                pad = 0.5 if self.log else max(abs(ta) * 0.05, 0.5)
            ta, tb = ta - pad, tb + pad
            a, b = (10 ** ta, 10 ** tb) if self.log else (ta, tb)
            lo = a if lo is None else lo
            hi = b if hi is None else hi
        return float(lo), float(hi)

    def t(self, v):
        """Values in the scale's linear space (log10 for a log scale; NaN where ≤ 0)."""
        v = np.asarray(v, float)
        if not self.log:
            return v
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(v > 0, np.log10(np.where(v > 0, v, 1.0)), np.nan)
