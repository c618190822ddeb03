"""Geometry of the marks, in canvas pixels: path data, decimation, marker shapes,
arrows, raster images (PNG, colour tables) and contour polygons.

Everything here is numpy in, plain strings out; :mod:`.canvas` decides where and in what
style a mark is drawn.
"""

from __future__ import annotations

import base64

import numpy as np

from measure.report.svg import _cmaps


def fmt(v: float) -> str:
    """One coordinate: a tenth of a pixel ("12.3", "−0" as "0")."""
    s = f"{v:.1f}"
    return "0" if s in ("-0.0", "0.0") else (s[:-2] if s.endswith(".0") else s)


def _fill(template: str, *cols) -> str:
    """``template`` (with k "%.1f" fields) repeated once per row of the k columns, filled
    in one C-level format operation."""
    a = np.column_stack([np.round(np.asarray(c, float), 1) + 0.0 for c in cols])  # no "-0.0"
    return (template * len(a)) % tuple(a.ravel().tolist()) if len(a) else ""


def _pairs(x: np.ndarray, y: np.ndarray) -> str:
    """"x,y x,y ..." of points, tenths of a pixel."""
    return _fill("%.1f,%.1f ", x, y)[:-1]


def runs(x: np.ndarray, y: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The finite stretches of a polyline (NaN or inf breaks it, as matplotlib does)."""
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.all():
        return [(x, y)] if x.size else []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    return [(x[a:b], y[a:b]) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def decimate(x: np.ndarray, y: np.ndarray, *, per_px: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """A polyline (pixel coordinates) cut to what a screen shows.

    Where x advances monotonically and more than ``per_px`` points share a pixel column,
    each column keeps its lowest and highest point (in their order) and the first and last
    point of the line are kept: every extreme survives, the drawn envelope is the same.
    Lines that are not monotonic in x are returned as they are.
    """
    n = x.size
    if n <= 4:
        return x, y
    dx = np.diff(x)
    if not (np.all(dx >= 0) or np.all(dx <= 0)):
        return x, y
    col = np.floor(x).astype(np.int64)
    if n <= per_px * (abs(int(col[-1] - col[0])) + 1):
        return x, y
    starts = np.flatnonzero(np.concatenate([[True], col[1:] != col[:-1]]))
    lo = np.minimum.reduceat(y, starts)
    hi = np.maximum.reduceat(y, starts)
    idx = np.arange(n)
    grp = np.repeat(np.arange(starts.size), np.diff(np.append(starts, n)))
    # index of the first minimum and the first maximum of each column
    imin = np.full(starts.size, n)
    imax = np.full(starts.size, n)
    np.minimum.at(imin, grp[y == lo[grp]], idx[y == lo[grp]])
    np.minimum.at(imax, grp[y == hi[grp]], idx[y == hi[grp]])
    keep = np.unique(np.concatenate([[0, n - 1], imin, imax]))
    return x[keep], y[keep]


def polyline_d(x: np.ndarray, y: np.ndarray, *, close: bool = False) -> str:
    """Path data of a polyline in pixels, broken at non-finite points."""
    parts = []
    for xs, ys in runs(np.asarray(x, float), np.asarray(y, float)):
        xs, ys = decimate(xs, ys)
        parts.append("M" + _pairs(xs[:1], ys[:1]) + ("L" + _pairs(xs[1:], ys[1:])
                                                     if xs.size > 1 else "") +
                     ("Z" if close else ""))
    return "".join(parts)


def segments_d(x0, y0, x1, y1) -> str:
    """Path data of separate straight segments (error bars, tick marks, grid lines)."""
    a = np.column_stack([x0, y0, x1, y1]).astype(float)
    a = a[np.all(np.isfinite(a), axis=1)]
    return _fill("M%.1f,%.1fL%.1f,%.1f", *a.T) if a.size else ""


def unique_points(x: np.ndarray, y: np.ndarray, *, grid_px: float = 0.5):
    """Finite points with those that fall on the same ``grid_px`` cell drawn once (a
    marker drawn twice at the same place shows nothing new); first occurrence kept."""
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size < 200:
        return x, y
    key = np.round(x / grid_px).astype(np.int64) * 1_000_003 + np.round(y / grid_px).astype(
        np.int64)
    _, first = np.unique(key, return_index=True)
    first.sort()
    return x[first], y[first]


def marker_d(x: np.ndarray, y: np.ndarray, shape: str, r: float) -> str:
    """Path data of one marker at each point: "o" and "." circles (two arcs), "s" squares,
    "x" and "+" crosses; ``r`` is the marker's half-size in px."""
    x, y = unique_points(np.asarray(x, float), np.asarray(y, float))
    if not x.size:
        return ""
    r1, d1 = fmt(r), fmt(2 * r)
    if shape in ("o", "."):
        return _fill(f"M%.1f,%.1fa{r1},{r1} 0 1,0 {d1},0a{r1},{r1} 0 1,0 -{d1},0", x - r, y)
    if shape == "s":
        return _fill(f"M%.1f,%.1fh{d1}v{d1}h-{d1}Z", x - r, y - r)
    if shape == "x":
        return _fill(f"M%.1f,%.1fl{d1},{d1}M%.1f,%.1fl{d1},-{d1}", x - r, y - r, x - r, y + r)
    if shape == "+":
        return _fill(f"M%.1f,%.1fh{d1}M%.1f,%.1fv{d1}", x - r, y, x, y - r)
    raise ValueError(f"unknown marker {shape!r} (o . s x +)")


def arrow_d(x: float, y: float, dx: float, dy: float, *, width: float, head: float) -> str:
    """Path data of one filled arrow from (x, y) by (dx, dy) px: a shaft ``width`` px wide
    and a head ``head`` px long (shorter arrows shrink as a whole, so a tiny residual
    stays a tiny triangle)."""
    length = float(np.hypot(dx, dy))
    if not np.isfinite(length) or length == 0:
        return ""
    ux, uy = dx / length, dy / length
    k = min(1.0, length / (1.5 * head))
    hw, hl, sw = 1.75 * width * k, head * k, 0.5 * width * k
    bx, by = x + ux * (length - hl), y + uy * (length - hl)
    pts = [(x - uy * sw, y + ux * sw), (bx - uy * sw, by + ux * sw), (bx - uy * hw, by + ux * hw),
           (x + dx, y + dy), (bx + uy * hw, by - ux * hw), (bx + uy * sw, by - ux * sw),
           (x + uy * sw, y - ux * sw)]
    return "M" + "L".join(f"{fmt(a)},{fmt(b)}" for a, b in pts) + "Z"


# --------------------------------------------------------------------------- raster images
def _table(name: str) -> np.ndarray:
    """A colour table, shape (256, 3) uint8."""
    hexes = {"viridis": _cmaps.VIRIDIS, "cividis": _cmaps.CIVIDIS}[name]
    run = "".join(hexes)
    return np.frombuffer(bytes.fromhex(run), np.uint8).reshape(256, 3)


def colormap(values, *, cmap: str = "gray", vmin=None, vmax=None,
             bad=(228, 231, 235)) -> np.ndarray:
    """Values (H, W) → RGB uint8 (H, W, 3) through a colour table ("gray", "viridis",
    "cividis"), linear between ``vmin`` and ``vmax`` (default the finite range), clipped;
    NaN drawn in ``bad``."""
    v = np.asarray(values, float)
    ok = np.isfinite(v)
    lo = float(np.min(v[ok])) if vmin is None and ok.any() else float(vmin or 0.0)
    hi = float(np.max(v[ok])) if vmax is None and ok.any() else float(
        vmax if vmax is not None else 1.0)
    t = np.clip((np.where(ok, v, lo) - lo) / ((hi - lo) or 1.0), 0, 1)
    idx = np.round(t * 255).astype(np.uint8)
    rgb = np.repeat(idx[..., None], 3, axis=-1) if cmap == "gray" else _table(cmap)[idx]
    rgb[~ok] = bad
    return rgb


def to_uint8(data) -> np.ndarray:
    """A picture as uint8: uint8 as it is; floats taken in [0, 1]; other integers scaled
    from their full range."""
    a = np.asarray(data)
    if a.dtype == np.uint8:
        return a
    if np.issubdtype(a.dtype, np.floating):
        return np.round(np.clip(np.nan_to_num(a), 0, 1) * 255).astype(np.uint8)
    return np.round(a.astype(float) / np.iinfo(a.dtype).max * 255).astype(np.uint8)


def png_data_uri(rgb: np.ndarray, *, level: int = 6) -> str:
    """An RGB (H, W, 3), RGBA (H, W, 4) or gray (H, W) uint8 array as a PNG data: URI
    (zlib ``level`` 0–9: 1 is several times faster, a little larger)."""
    import cv2

    a = np.ascontiguousarray(rgb)
    if a.ndim == 3:
        a = a[..., [2, 1, 0, 3][:a.shape[2]]] if a.shape[2] in (3, 4) else a
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise ValueError(f"a {a.shape} image could not be encoded as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def raster_lines(lines, *, size_px: tuple[int, int], alpha: float, lw_px: float,
                 scale: float = 1.25) -> np.ndarray:
    """Many polylines (each (N, 2) in px of a box ``size_px`` = (w, h)) drawn
    antialiased into a coverage image (uint8 (H, W), 255 opaque) ``scale`` times finer,
    each with opacity ``alpha`` (where they overlap, they darken as stacked strokes do)."""
    import cv2

    w, h = int(np.ceil(size_px[0] * scale)), int(np.ceil(size_px[1] * scale))
    acc = np.zeros((h, w), np.uint16)  # summed coverage, 255 per stroke
    buf = np.empty((h, w), np.uint8)
    th = max(1, round(lw_px * scale))
    for ln in lines:
        ln = np.asarray(ln, float)
        ln = ln[np.all(np.isfinite(ln), axis=1)]
        if len(ln) < 2:
            continue
        pts = np.round(ln * scale * 16).astype(np.int32).reshape(-1, 1, 2)
        lo = max(int(pts[:, 0, 1].min()) // 16 - th - 1, 0)
        hi = min(int(pts[:, 0, 1].max()) // 16 + th + 2, h)
        if hi <= lo:
            continue
        band = buf[lo:hi]
        band.fill(0)
        pts[:, 0, 1] -= lo * 16
        cv2.polylines(band, [pts], False, 255, th, cv2.LINE_AA, shift=4)
        np.add(acc[lo:hi], band, out=acc[lo:hi])
    # n strokes of opacity a over one pixel leave (1 − a)^n of the background
    # a stroke thinner than the drawn pixel counts for its share of it
    share = min(1.0, lw_px * scale / th)
    keep = np.power(np.float32(1 - alpha), acc.astype(np.float32) * np.float32(share / 255))
    out = np.round((1 - keep) * 255).astype(np.uint8)
    return out


def raster_points(x: np.ndarray, y: np.ndarray, *, size_px: tuple[float, float],
                  alpha: float, r_px: float, scale: float = 1.25) -> np.ndarray:
    """Many round dots (centres in px of a box ``size_px`` = (w, h), radius ``r_px``)
    as a coverage image (uint8 (H, W), 255 opaque) ``scale`` times finer: the centres
    counted per pixel, spread by a disc, each dot of opacity ``alpha`` (stacked dots
    darken)."""
    import cv2

    w, h = int(np.ceil(size_px[0] * scale)), int(np.ceil(size_px[1] * scale))
    j, i = np.round(x * scale - 0.5).astype(np.int64), np.round(y * scale - 0.5).astype(np.int64)
    ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    count = np.bincount(i[ok] * w + j[ok], minlength=h * w).reshape(h, w).astype(np.float32)
    rr = max(r_px * scale, 0.5)
    k = int(np.ceil(rr + 1))
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    disc = np.clip(rr + 0.5 - np.hypot(xx, yy), 0, 1).astype(np.float32)  # antialiased edge
    cover = cv2.filter2D(count, -1, disc, borderType=cv2.BORDER_CONSTANT)
    return np.round((1 - np.power(np.float32(1 - alpha), cover)) * 255).astype(np.uint8)
