"""A panel of the canvas: its marks (lines, markers, bands, images, contours, arrows),
its limits, ticks, grid, labels, title and legend."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from measure.report.svg import marks as M
from measure.report.svg.canvas import _Z, PT, STYLE, Scale, stroke
from measure.report.svg.ticks import decade_label, format_ticks, log_ticks, nice_ticks
from measure.report.svg.ticks import text_width_px as _tw


@dataclass
class TickSpec:
    """How one axis shows its ticks: ``nbins`` intervals at most (default from the axis
    length), labels or not, their rotation (degrees), the lowest tick dropped, the side."""

    show: bool = True
    labels: bool = True
    nbins: int | None = None
    rotation: float = 0.0
    prune_lower: bool = False  # the lowest tick dropped when it sits on the axis' end
    steps: tuple = (1.0, 2.0, 5.0, 10.0)  # the step's mantissas
    size: float = STYLE["tick"]
    side: str = ""  # "bottom"/"top" for x, "left"/"right" for y; "" = bottom / left


@dataclass
class _Mark:
    z: int
    draw: object  # callable(ax) -> str
    points: tuple | None = None  # data (x, y) for the legend's "best" place


@dataclass
class Axes:
    """One panel: a box (x, y, w, h) in px of its figure (y down) and two scales."""

    box: tuple[float, float, float, float]
    xs: Scale
    ys: Scale
    clip_id: str = ""
    grid: bool = True
    spines: tuple[str, ...] = ("left", "bottom")
    spine_color: str = "#000"
    aspect_equal: bool = False
    xticks: TickSpec = field(default_factory=TickSpec)
    yticks: TickSpec = field(default_factory=TickSpec)
    title: tuple | None = None
    xlabel: tuple | None = None
    ylabel: tuple | None = None
    legend_spec: dict | None = None
    _marks: list = field(default_factory=list)
    _layers: list = field(default_factory=list)  # raster masks' ids
    _legend: list = field(default_factory=list)

    # ------------------------------------------------------------------ coordinates
    def px(self, x):
        """Data x → canvas px."""
        lo, hi = (self.xs.t(v) for v in self.xs.limits())
        x0, _, w, _ = self.box
        return x0 + (self.xs.t(x) - lo) / (hi - lo) * w

    def py(self, y):
        """Data y → canvas px (y down on the canvas; ``ylim`` may be inverted)."""
        lo, hi = (self.ys.t(v) for v in self.ys.limits())
        _, y0, _, h = self.box
        return y0 + h - (self.ys.t(y) - lo) / (hi - lo) * h

    def set_xlim(self, lo=None, hi=None) -> None:
        self.xs.lim = [lo if lo is not None else self.xs.lim[0],
                       hi if hi is not None else self.xs.lim[1]]

    def set_ylim(self, lo=None, hi=None) -> None:
        """Bottom and top ends (top < bottom draws the axis downward)."""
        self.ys.lim = [lo if lo is not None else self.ys.lim[0],
                       hi if hi is not None else self.ys.lim[1]]

    def set_title(self, s: str, *, loc: str = "center", size: float = STYLE["title"],
                  pad: float = STYLE["title_pad"]) -> None:
        self.title = (s, loc, size, pad)

    def set_xlabel(self, s: str, *, size: float = STYLE["label"], at_px: float | None = None):
        """The x label; ``at_px`` places it that far below the box (else outside the
        tick labels)."""
        self.xlabel = (s, size, at_px)

    def set_ylabel(self, s: str, *, size: float = STYLE["label"], at_px: float | None = None):
        self.ylabel = (s, size, at_px)

    def _add(self, kind: str, draw, x=None, y=None, *, tight: bool = False) -> None:
        if x is not None:
            self.xs.add(x, tight=tight)
        if y is not None:
            self.ys.add(y, tight=tight)
        pts = (np.asarray(x, float).ravel(), np.asarray(y, float).ravel()) \
            if x is not None and y is not None else None
        self._marks.append(_Mark(_Z[kind], draw, pts))

    def _legend_item(self, label, kind: str, **style) -> None:
        if label:
            self._legend.append((label, kind, style))

    # ------------------------------------------------------------------ marks
    def plot(self, x, y, *, color: str = "#1f4e79", lw: float = STYLE["lw"], ls="-",
             alpha: float = 1.0, label: str | None = None, marker: str | None = None,
             ms: float = 6.0) -> None:
        """A polyline (broken at NaN; decimated where denser than 2 points per px
        column), with optional markers at its points."""
        x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        st = stroke(color, lw, ls=ls, alpha=alpha)
        self._add("line", lambda ax: f'<path d="{M.polyline_d(ax.px(x), ax.py(y))}" {st}/>',
                  x, y)
        if marker:
            self.markers(x, y, marker=marker, ms=ms, color=color)
        self._legend_item(label, "line", color=color, lw=lw, ls=ls, alpha=alpha,
                          marker=marker, ms=ms)

    def markers(self, x, y, *, marker: str = "o", ms: float = 6.0, color: str = "#1f4e79",
                face: str | None = None, mew: float = 1.0, alpha: float = 1.0,
                label: str | None = None) -> None:
        """One marker per point, all in one ``<path>``: "o" (``face="none"`` for rings),
        "." (a dot half the size), "s", "x", "+"; ``ms`` the size in pt."""
        x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        r = ms * PT / 2 * (0.5 if marker == "." else 1.0)
        line = marker in ("x", "+") or face == "none"
        op = f' opacity="{alpha:.3g}"' if alpha < 1 else ""
        if line:
            style = f'fill="none" stroke="{color}" stroke-width="{M.fmt(mew * PT)}"'
        else:
            style = (f'fill="{face or color}" stroke="{color}" '
                     f'stroke-width="{M.fmt(mew * PT)}"')

        def draw(ax):
            if marker == "." and x.size > _RASTER_POINTS:  # a cloud: one PNG layer
                img = M.raster_points(ax.px(x) - ax.box[0], ax.py(y) - ax.box[1],
                                      size_px=ax.box[2:], alpha=alpha, r_px=r + mew * PT / 2)
                return _layer(ax, img, color)
            d = M.marker_d(ax.px(x), ax.py(y), marker, r)
            return f'<path class="markers" d="{d}" {style}{op}/>' if d else ""

        self._add("line", draw, x, y)
        self._legend_item(label, "marker", color=color, marker=marker, ms=ms, face=face,
                          alpha=alpha)

    def errorbars(self, x, y, yerr, *, color: str, lw: float = 0.5, ms: float = 2.2) -> None:
        """Points with vertical ±``yerr`` bars (the bars one path)."""
        x, y, e = (np.asarray(v, float).ravel() for v in (x, y, yerr))
        st = stroke(color, lw)
        self._add("line", lambda ax: f'<path d="{M.segments_d(ax.px(x), ax.py(y - e), ax.px(x), ax.py(y + e))}" {st}/>',  # noqa: E501
                  x, np.concatenate([y - e, y + e]))
        self.markers(x, y, marker="o", ms=ms, color=color)

    def fill_between(self, x, lo, hi, *, color: str, alpha: float = 1.0,
                     label: str | None = None) -> None:
        """The band between two curves over x (one polygon per finite stretch)."""
        x, lo, hi = (np.asarray(v, float).ravel() for v in (x, lo, hi))

        def draw(ax):
            ok = np.isfinite(x) & np.isfinite(lo) & np.isfinite(hi)
            parts = []
            for a, b in _stretches(ok):
                px = ax.px(x[a:b])
                tx, ty = M.decimate(px, ax.py(hi[a:b]))
                bx, by = M.decimate(px, ax.py(lo[a:b]))
                parts.append(M.polyline_d(np.concatenate([tx, bx[::-1]]),
                                          np.concatenate([ty, by[::-1]]), close=True))
            op = f' fill-opacity="{alpha:.3g}"' if alpha < 1 else ""
            return f'<path d="{"".join(parts)}" fill="{color}"{op} stroke="none"/>'

        self._add("patch", draw, x, np.concatenate([lo, hi]))
        self._legend_item(label, "patch", color=color, alpha=alpha)

    def stairs(self, counts, edges, *, color: str, lw: float = 1.0) -> None:
        """A histogram outline: ``counts`` (N,) between ``edges`` (N + 1,)."""
        c, e = np.asarray(counts, float), np.asarray(edges, float)
        x = np.repeat(e, 2)[1:-1]
        y = np.repeat(c, 2)
        self.plot(x, y, color=color, lw=lw)

    def axhline(self, y: float, *, color: str = "#000", lw: float = 0.7, ls="-") -> None:
        """A horizontal line across the panel."""
        st = stroke(color, lw, ls=ls)
        self._add("line", lambda ax: f'<path d="M{M.fmt(ax.box[0])},{M.fmt(float(ax.py(y)))}'
                  f'h{M.fmt(ax.box[2])}" {st}/>', None, [y])

    def axvline(self, x: float, *, color: str = "#000", lw: float = 0.7, ls="-") -> None:
        """A vertical line across the panel."""
        self.vlines([x], color=color, lw=lw, ls=ls)

    def vlines(self, xs, *, color: str = "#000", lw: float = 0.7, ls="-") -> None:
        """Vertical lines across the panel at each x."""
        xs = np.asarray(xs, float).ravel()
        st = stroke(color, lw, ls=ls)

        def draw(ax):
            px = ax.px(xs)
            y0, y1 = ax.box[1], ax.box[1] + ax.box[3]
            return f'<path d="{M.segments_d(px, np.full(px.size, y0), px, np.full(px.size, y1))}" {st}/>'  # noqa: E501

        self._marks.append(_Mark(_Z["line"], draw))

    def rect(self, x: float, y: float, w: float, h: float, *, color: str,
             lw: float = 0.9) -> None:
        """An unfilled rectangle in data units (corner (x, y), size (w, h))."""
        st = stroke(color, lw)

        def draw(ax):
            xx = ax.px(np.array([x, x + w]))
            yy = ax.py(np.array([y, y + h]))
            return (f'<rect x="{M.fmt(xx.min())}" y="{M.fmt(yy.min())}" '
                    f'width="{M.fmt(np.ptp(xx))}" height="{M.fmt(np.ptp(yy))}" {st}/>')

        self._marks.append(_Mark(_Z["top"], draw))

    def quiver(self, x, y, dx, dy, *, colors, width_px: float = 1.0,
               head_px: float = 3.0) -> None:
        """Arrows from (x, y) by (dx, dy) in data units, one ``<path>`` each, in a
        ``<g class="arrows">``; ``colors`` one per arrow."""
        x, y, dx, dy = (np.asarray(v, float).ravel() for v in (x, y, dx, dy))
        colors = np.broadcast_to(np.asarray(colors), x.shape)

        def draw(ax):
            px, py = ax.px(x), ax.py(y)
            ex, ey = ax.px(x + dx) - px, ax.py(y + dy) - py
            out = [f'<path d="{M.arrow_d(a, b, c, d, width=width_px, head=head_px)}" '
                   f'fill="{col}"/>' for a, b, c, d, col in zip(px, py, ex, ey, colors,
                                                               strict=True)]
            return '<g class="arrows">' + "".join(out) + "</g>"

        self._add("line", draw, np.concatenate([x, x + dx]), np.concatenate([y, y + dy]))

    def image(self, rgb, *, extent, smooth: bool = False) -> None:
        """A picture (uint8 RGB/RGBA/gray, row 0 at ``extent``'s top) over ``extent`` =
        (left, right, bottom, top) in data units, as an embedded PNG; nearest-neighbour
        pixels unless ``smooth``. Sets the limits to the extent where none are given."""
        a = np.asarray(rgb)
        uri = M.png_data_uri(a)
        left, right, bottom, top = (float(v) for v in extent)
        look = "" if smooth else ' style="image-rendering:pixelated"'

        def draw(ax):
            xx = ax.px(np.array([left, right]))
            yy = ax.py(np.array([top, bottom]))
            flip = ""
            tr = []
            if xx[1] < xx[0]:
                tr.append(f"translate({M.fmt(xx.sum())},0) scale(-1,1)")
            if yy[1] < yy[0]:
                tr.append(f"translate(0,{M.fmt(yy.sum())}) scale(1,-1)")
            if tr:
                flip = f' transform="{" ".join(tr)}"'
            return (f'<image x="{M.fmt(xx.min())}" y="{M.fmt(yy.min())}" '
                    f'width="{M.fmt(np.ptp(xx))}" height="{M.fmt(np.ptp(yy))}" '
                    f'preserveAspectRatio="none"{look}{flip} href="{uri}"/>')

        self._add("image", draw, [left, right], [bottom, top], tight=True)

    def raster_lines(self, lines, *, color: str, lw: float = 0.4, alpha: float = 1.0) -> None:
        """Many polylines (each (N, 2) in data units) drawn as one antialiased PNG layer
        over the panel (a trace plot's walkers: far fewer bytes than vector paths)."""
        lines = [np.asarray(ln, float) for ln in lines]

        def draw(ax):
            x0, y0, w, h = ax.box
            px = [np.column_stack([ax.px(ln[:, 0]) - x0, ax.py(ln[:, 1]) - y0]) for ln in lines]
            img = M.raster_lines(px, size_px=(w, h), alpha=alpha, lw_px=lw * PT)
            return _layer(ax, img, color)

        allv = np.concatenate(lines) if lines else np.zeros((0, 2))
        self._add("line", draw, allv[:, 0], allv[:, 1])

    def contour_filled(self, polygons, *, color: str, alpha: float = 1.0) -> None:
        """contourpy filled polygons (``fill_type="OuterOffset"``: (points, offsets)) in
        data units, filled even-odd."""
        pts_list, offs_list = polygons
        op = f' fill-opacity="{alpha:.3g}"' if alpha < 1 else ""

        def draw(ax):
            d = "".join(M.polyline_d(ax.px(p[a:b, 0]), ax.py(p[a:b, 1]), close=True)
                        for p, o in zip(pts_list, offs_list, strict=True)
                        for a, b in itertools.pairwise(o))
            return f'<path d="{d}" fill="{color}"{op} fill-rule="evenodd" stroke="none"/>'

        self._marks.append(_Mark(_Z["patch"], draw))

    def contour_lines(self, lines, *, color: str, lw: float = 1.0) -> None:
        """Contour lines (a list of (N, 2) arrays in data units), one path."""
        st = stroke(color, lw)

        def draw(ax):
            d = "".join(M.polyline_d(ax.px(ln[:, 0]), ax.py(ln[:, 1])) for ln in lines)
            return f'<path d="{d}" {st}/>'

        self._marks.append(_Mark(_Z["line"], draw))

    def legend(self, *, loc: str = "best", ncols: int = 1, frame: bool = False,
               framealpha: float = 0.9) -> None:
        """A legend of the labelled marks ("upper/lower left/right", "best")."""
        self.legend_spec = {"loc": loc, "ncols": ncols, "frame": frame, "alpha": framealpha}


#: dots ("." markers) beyond which a cloud is drawn as one raster layer
_RASTER_POINTS = 2000


def _layer(ax: Axes, alpha: np.ndarray, color: str) -> str:
    """One colour over the panel's box through a coverage raster (uint8 (H, W), 255
    opaque): a gray PNG as a luminance mask, a quarter of an RGBA PNG's pixels to encode."""
    x0, y0, w, h = ax.box
    mid = f"{ax.clip_id}m{len(ax._layers)}"
    ax._layers.append(mid)
    box = f'x="{M.fmt(x0)}" y="{M.fmt(y0)}" width="{M.fmt(w)}" height="{M.fmt(h)}"'
    return (f'<mask id="{mid}" maskUnits="userSpaceOnUse" {box}><image {box} '
            f'preserveAspectRatio="none" href="{M.png_data_uri(alpha, level=1)}"/></mask>'
            f'<rect {box} fill="{color}" mask="url(#{mid})"/>')


def _stretches(ok: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in ``ok``."""
    e = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    return list(zip(e[::2].tolist(), e[1::2].tolist(), strict=True))


def ticks_of(scale: Scale, spec: TickSpec, length_px: float, *, is_x: bool):
    """(tick values, labels) of one axis inside its view."""
    lo, hi = scale.limits()
    if scale.log:
        t = log_ticks(lo, hi)
        return t, [decade_label(v) for v in t]
    space = int(length_px / PT / (spec.size * (3 if is_x else 2)))
    nbins = spec.nbins or max(1, min(space, 9))
    for extra in range(3):  # a short axis: finer steps until two ticks show
        t = nice_ticks(lo, hi, nbins + extra, steps=spec.steps)
        if spec.prune_lower and t.size and abs(t[0] - min(lo, hi)) <= 1e-9 * abs(hi - lo):
            t = t[1:]
        if t.size >= 2:
            break
    return t, format_ticks(t)


def label_extent_px(labels, spec: TickSpec, *, is_x: bool) -> float:
    """How far tick labels reach out from their ticks (px), rotation included."""
    if not (spec.labels and labels):
        return 0.0
    h = spec.size * PT
    w = max(_tw(s, h) for s in labels)
    if spec.rotation:
        c, s = abs(np.cos(np.radians(spec.rotation))), abs(np.sin(np.radians(spec.rotation)))
        w, h = w * c + h * s, w * s + h * c
    return h if is_x else w
