"""A panel written out: its grid, clipped marks, spines, ticks, labels, title, legend."""

from __future__ import annotations

import numpy as np

from measure.report.svg import marks as M
from measure.report.svg.axes import Axes, label_extent_px, ticks_of
from measure.report.svg.canvas import PT, STYLE, stroke, text
from measure.report.svg.ticks import text_width_px


def fit_aspect(ax: Axes) -> None:
    """Shrink the box of an equal-aspect panel about its centre (one data unit the same
    length on both axes)."""
    if not ax.aspect_equal:
        return
    (x0, x1), (y0, y1) = ax.xs.limits(), ax.ys.limits()
    x, y, w, h = ax.box
    sx, sy = abs(x1 - x0) / w, abs(y1 - y0) / h
    if sx > sy:
        nh = h * sy / sx
        ax.box = (x, y + (h - nh) / 2, w, nh)
    elif sy > sx:
        nw = w * sx / sy
        ax.box = (x + (w - nw) / 2, y, nw, h)


def render(ax: Axes) -> str:
    """One panel as SVG (the clip path's ``<defs>`` included)."""
    x0, y0, w, h = ax.box
    xt, xl = ticks_of(ax.xs, ax.xticks, w, is_x=True)
    yt, yl = ticks_of(ax.ys, ax.yticks, h, is_x=False)
    out = [f'<defs><clipPath id="{ax.clip_id}"><rect x="{M.fmt(x0)}" y="{M.fmt(y0)}" '
           f'width="{M.fmt(w)}" height="{M.fmt(h)}"/></clipPath></defs>']
    marks = sorted(ax._marks, key=lambda m: m.z)
    below = [m for m in marks if m.z < 2]
    above = [m for m in marks if m.z >= 2]
    body = [m.draw(ax) for m in below]
    if ax.grid:
        body.append(_grid(ax, xt, yt))
    body += [m.draw(ax) for m in above]
    out.append(f'<g clip-path="url(#{ax.clip_id})">' + "".join(body) + "</g>")
    out.append(_spines(ax))
    ext_x = _axis(ax, out, xt, xl, is_x=True)
    ext_y = _axis(ax, out, yt, yl, is_x=False)
    _axis_labels(ax, out, ext_x, ext_y)
    if ax.title:
        s, loc, size, pad = ax.title
        tx = {"left": x0, "center": x0 + w / 2, "right": x0 + w}[loc]
        anchor = {"left": "start", "center": "middle", "right": "end"}[loc]
        out.append(text(tx, y0 - pad * PT, s, size=size, anchor=anchor, va="bottom"))
    if ax.legend_spec and ax._legend:
        out.append(_legend(ax))
    return '<g class="axes">' + "".join(out) + "</g>"


def _grid(ax: Axes, xt, yt) -> str:
    x0, y0, w, h = ax.box
    px, py = ax.px(xt), ax.py(yt)
    d = M.segments_d(px, np.full(px.size, y0), px, np.full(px.size, y0 + h)) + \
        M.segments_d(np.full(py.size, x0), py, np.full(py.size, x0 + w), py)
    return f'<path d="{d}" {stroke(STYLE["grid_color"], STYLE["grid_lw"])}/>' if d else ""


def _spines(ax: Axes) -> str:
    x0, y0, w, h = ax.box
    seg = {"left": f"M{M.fmt(x0)},{M.fmt(y0)}v{M.fmt(h)}",
           "bottom": f"M{M.fmt(x0)},{M.fmt(y0 + h)}h{M.fmt(w)}",
           "right": f"M{M.fmt(x0 + w)},{M.fmt(y0)}v{M.fmt(h)}",
           "top": f"M{M.fmt(x0)},{M.fmt(y0)}h{M.fmt(w)}"}
    d = "".join(seg[s] for s in ax.spines)
    return f'<path d="{d}" {stroke(ax.spine_color, STYLE["spine_lw"])} ' \
           'stroke-linecap="square"/>' if d else ""


def _axis(ax: Axes, out: list, ticks, labels, *, is_x: bool) -> float:
    """Tick marks and labels of one axis; returns how far they reach out (px)."""
    spec = ax.xticks if is_x else ax.yticks
    if not spec.show or not len(ticks):
        return 0.0
    x0, y0, w, h = ax.box
    ln, pad = STYLE["tick_len"] * PT, STYLE["tick_pad"] * PT
    side = spec.side or ("bottom" if is_x else "left")
    sign = 1 if side in ("bottom", "right") else -1
    if is_x:
        p = ax.px(ticks)
        at = y0 + h if side == "bottom" else y0
        d = M.segments_d(p, np.full(p.size, at), p, np.full(p.size, at + sign * ln))
    else:
        p = ax.py(ticks)
        at = x0 if side == "left" else x0 + w
        d = M.segments_d(np.full(p.size, at), p, np.full(p.size, at + sign * ln), p)
    out.append(f'<path d="{d}" {stroke("#000", STYLE["tick_lw"])}/>')
    if not spec.labels:
        return ln
    off = at + sign * (ln + pad)
    for v, s in zip(p, labels, strict=True):
        if not s:
            continue
        if is_x and spec.rotation:
            out.append(text(v, off, s, size=spec.size, anchor="end", va="center",
                            rotate=spec.rotation))
        elif is_x:
            out.append(text(v, off, s, size=spec.size, anchor="middle",
                            va="top" if sign > 0 else "bottom"))
        else:
            out.append(text(off, v, s, size=spec.size, anchor="end" if sign < 0 else "start",
                            va="center", rotate=spec.rotation))
    return ln + pad + label_extent_px(labels, spec, is_x=is_x)


def _axis_labels(ax: Axes, out: list, ext_x: float, ext_y: float) -> None:
    x0, y0, w, h = ax.box
    gap = STYLE["label_pad"] * PT
    if ax.xlabel:
        s, size, at = ax.xlabel
        dy = at if at is not None else ext_x + gap
        out.append(text(x0 + w / 2, y0 + h + dy, s, size=size, anchor="middle", va="top"))
    if ax.ylabel:
        s, size, at = ax.ylabel
        dx = at if at is not None else ext_y + gap
        right = (ax.yticks.side == "right")
        xx = x0 + w + dx if right else x0 - dx
        out.append(text(xx, y0 + h / 2, s, size=size, anchor="middle",
                        va="top" if right else "bottom", rotate=90))


def _legend(ax: Axes) -> str:
    """The legend box at its place: rows of (handle, label), ``ncols`` columns."""
    spec, items = ax.legend_spec, ax._legend
    fs = STYLE["legend"] * PT
    hl, tp, row, bp, ap, cs = 2.0 * fs, 0.8 * fs, 1.45 * fs, 0.4 * fs, 0.5 * fs, 2.0 * fs
    ncols = max(1, min(spec["ncols"], len(items)))
    nrows = -(-len(items) // ncols)
    cols = [items[c * nrows:(c + 1) * nrows] for c in range(ncols)]
    widths = [hl + tp + max(text_width_px(it[0], fs) for it in col) for col in cols if col]
    bw = sum(widths) + cs * (len(widths) - 1) + 2 * bp
    bh = nrows * row + 2 * bp - 0.45 * fs
    x0, y0, w, h = ax.box
    loc = spec["loc"] if spec["loc"] != "best" else _best(ax, bw + ap, bh + ap)
    lx = x0 + ap if "left" in loc else x0 + w - ap - bw
    ly = y0 + ap if "upper" in loc else y0 + h - ap - bh
    out = []
    if spec["frame"]:
        out.append(f'<rect x="{M.fmt(lx)}" y="{M.fmt(ly)}" width="{M.fmt(bw)}" '
                   f'height="{M.fmt(bh)}" rx="2" fill="#fff" '
                   f'fill-opacity="{spec["alpha"]:.3g}"/>')
    cx = lx + bp
    for col, cw in zip(cols, widths, strict=False):
        for r, (label, kind, st) in enumerate(col):
            cy = ly + bp + r * row + 0.5 * fs
            out.append(_handle(kind, st, cx, cy, hl))
            out.append(text(cx + hl + tp, cy, label, size=STYLE["legend"], va="center"))
        cx += cw + cs
    return '<g class="legend">' + "".join(out) + "</g>"


def _handle(kind: str, st: dict, x: float, y: float, length: float) -> str:
    if kind == "patch":
        op = f' fill-opacity="{st["alpha"]:.3g}"' if st["alpha"] < 1 else ""
        return (f'<rect x="{M.fmt(x)}" y="{M.fmt(y - 0.35 * length / 2)}" '
                f'width="{M.fmt(length)}" height="{M.fmt(0.35 * length)}" '
                f'fill="{st["color"]}"{op}/>')
    out = ""
    if kind == "line":
        out = (f'<path d="M{M.fmt(x)},{M.fmt(y)}h{M.fmt(length)}" '
               f'{stroke(st["color"], st["lw"], ls=st["ls"], alpha=st["alpha"])}/>')
        if not st.get("marker"):
            return out
    marker = st.get("marker") or "o"
    r = st["ms"] * PT / 2 * (0.5 if marker == "." else 1.0)
    d = M.marker_d(np.array([x + length / 2]), np.array([y]), marker, r)
    line = marker in ("x", "+") or st.get("face") == "none"
    fill = "none" if line else (st.get("face") or st["color"])
    op = f' opacity="{st["alpha"]:.3g}"' if st.get("alpha", 1) < 1 else ""
    return out + (f'<path d="{d}" fill="{fill}" stroke="{st["color"]}" '
                  f'stroke-width="{M.fmt(PT)}"{op}/>')


def _best(ax: Axes, bw: float, bh: float) -> str:
    """The corner whose legend-sized box covers the fewest data points."""
    x0, y0, w, h = ax.box
    xs, ys = [], []
    for m in ax._marks:
        if m.points is not None and m.points[0].size == m.points[1].size:
            xs.append(ax.px(m.points[0]))
            ys.append(ax.py(m.points[1]))
    if not xs:
        return "upper right"
    px, py = np.concatenate(xs), np.concatenate(ys)
    best, score = "upper right", None
    for loc in ("upper right", "upper left", "lower left", "lower right"):
        lx = x0 if "left" in loc else x0 + w - bw
        ly = y0 if "upper" in loc else y0 + h - bh
        n = int(np.sum((px >= lx) & (px <= lx + bw) & (py >= ly) & (py <= ly + bh)))
        if score is None or n < score:
            best, score = loc, n
    return best
