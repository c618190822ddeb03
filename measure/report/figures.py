"""Figures of the lab report: drawn with :mod:`measure.report.svg`, returned as inline SVG.

Every function takes plain arrays (degrees at this edge, as the report shows them) and
returns one ``<svg>`` element as a string, ready to be pasted into an HTML page: no XML
prolog, no DOCTYPE, ids prefixed so that several figures can share one page, text as
SVG ``<text>`` in the browser's sans-serif face, raster parts (photographs, the wall map,
the dense walker traces) embedded as base64 PNG inside the SVG. No matplotlib: a figure
costs milliseconds, and nothing heavy is imported.

The module never imports the pipeline or the stages except :mod:`measure.model`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from measure.model import radius
from measure.report import svg
from measure.report.inputs import ReportImage
from measure.report.svg import Figure, colormap, to_uint8

__all__ = [
    "CHANNEL_COLORS",
    "ReportImage",
    "board_arrow_scale",
    "board_radius_figure",
    "board_residuals_figure",
    "corner_figure",
    "cos4_reference",
    "departure_figure",
    "edges_image_figure",
    "ftheta_reference",
    "illumination_figure",
    "lateral_color_figure",
    "mapping_figure",
    "points_figure",
    "response_figure",
    "to_svg",
    "trace_figure",
    "wall_figure",
]

#: line colours of the colour channels (colour-blind safe where possible)
CHANNEL_COLORS = {"red": "#c0392b", "green": "#1e8449", "blue": "#2e63b8", "gray": "#444444"}
_ACCENT = "#1f4e79"
_MUTED = "#9aa5b1"
_WIDTH_IN = 7.2  # full text width of the report, inches (≈ 690 px at 96 dpi)

#: margins of a figure, inches: (left, right, bottom, top)
_MARGINS_IN = (0.62, 0.12, 0.42, 0.27)

#: points per walker in a trace: about what a screen shows across the report's width
_TRACE_POINTS = 700


# --------------------------------------------------------------------------- plumbing
def to_svg(fig: Figure) -> str:
    """A canvas as an inline ``<svg>`` element (ids tagged page-unique: ``f3-``)."""
    return fig.to_svg()


def _figure(height_in: float, *, ncols: int = 1, nrows: int = 1, width_in: float = _WIDTH_IN,
            margins_in: tuple[float, float, float, float] = _MARGINS_IN,
            gap_in: tuple[float, float] = (0.14, 0.55), height_ratios=None,
            width_ratios=None, sharex: bool = False):
    """A canvas and its grid of panels (shape (nrows, ncols)), sizes in inches."""
    fig = Figure(svg.inches(width_in), svg.inches(height_in))
    axes = fig.subplots(nrows, ncols, margins_px=tuple(map(svg.inches, margins_in)),
                        gap_px=tuple(map(svg.inches, gap_in)), height_ratios=height_ratios,
                        width_ratios=width_ratios, sharex=sharex)
    return fig, axes


def ready() -> bool:
    """A no-op that imports this module (kept for a pool worker's warm-up)."""
    return True


def draw_numbered(number: int, make, args, kwargs) -> str:
    """Draw one figure with its SVG ids tagged from ``number`` (unique per page), so that
    figures drawn in different processes never share an id."""
    svg.number_figures(number * 1000 + 1)
    return make(*args, **kwargs)


def _decade_label(value: float, _pos=None) -> str:
    """"10⁻³" at a decade, nothing between (plain text)."""
    return svg.decade_label(value)


def _padded(values, pad: float = 0.04) -> tuple[float, float]:
    """The finite range of ``values`` widened by ``pad`` of itself (axis limits)."""
    lo, hi = float(np.nanmin(values)), float(np.nanmax(values))
    d = (hi - lo) * pad or abs(lo) * 1e-9 or 1e-9
    return lo - d, hi + d


def _columns(table) -> dict[str, np.ndarray]:
    """A table (DataFrame, or a mapping of column → array) as numpy columns: the figures
    read them so, and the pool sends them so (a worker then never imports pandas)."""
    return {str(k): np.asarray(table[k]) for k in table}


def _rows(cols: Mapping[str, np.ndarray], keep) -> dict[str, np.ndarray]:
    """The rows of ``cols`` where ``keep`` (bool, shape (N,)) is true."""
    return {k: v[keep] for k, v in cols.items()}


def _gray_range(data) -> tuple[float, float]:
    """The range a gray picture is stretched over (its own minimum to maximum)."""
    a = np.asarray(data)
    return float(np.nanmin(a)), float(np.nanmax(a))


def _pixels(data, vrange=None) -> np.ndarray:
    """uint8 pixels of a picture: gray (H, W) stretched over ``vrange`` (default its own
    range, black to white), RGB as it is (uint8, or floats in [0, 1])."""
    a = np.asarray(data)
    if a.ndim == 2:
        lo, hi = vrange or _gray_range(a)
        return colormap(a, cmap="gray", vmin=lo, vmax=hi)[..., 0]
    return to_uint8(a)


def _picture(data, *, max_px: float | None = None) -> np.ndarray:
    """A report picture as uint8 RGB or gray, reduced (area average) to at most
    ``max_px`` columns: twice a panel's width is all a screen shows."""
    a = _pixels(data)
    if max_px and a.shape[1] > max_px:
        import cv2

        k = max_px / a.shape[1]
        a = cv2.resize(a, (round(a.shape[1] * k), max(1, round(a.shape[0] * k))),
                       interpolation=cv2.INTER_AREA)
    return a


def _crop(image: ReportImage, xlim, ylim):
    """The part of ``image`` inside the view (x, y limits in sensor px), as (uint8
    pixels, extent): a zoom embeds only what it shows."""
    d = image.data
    h, w = d.shape[:2]
    s = image.step_px
    j0 = int(np.clip(np.floor((min(xlim) - image.x0_px) / s + 0.5) - 1, 0, w - 1))
    j1 = int(np.clip(np.ceil((max(xlim) - image.x0_px) / s + 0.5) + 1, j0 + 1, w))
    i0 = int(np.clip(np.floor((min(ylim) - image.y0_px) / s + 0.5) - 1, 0, h - 1))
    i1 = int(np.clip(np.ceil((max(ylim) - image.y0_px) / s + 0.5) + 1, i0 + 1, h))
    ext = (image.x0_px + s * (j0 - 0.5), image.x0_px + s * (j1 - 0.5),
           image.y0_px + s * (i1 - 0.5), image.y0_px + s * (i0 - 0.5))
    vrange = _gray_range(d) if d.ndim == 2 else None
    return _pixels(d[i0:i1, j0:j1], vrange), ext


def cos4_reference(theta_deg):
    """cos⁴θ, the classical relative-illumination reference (shape of ``theta_deg``)."""
    th = np.radians(np.asarray(theta_deg, dtype=float))
    return np.cos(th) ** 4


def ftheta_reference(theta_deg):
    """cosθ·sinθ/θ: relative illumination of an ideal f-theta lens (1 on the axis)."""
    th = np.radians(np.asarray(theta_deg, dtype=float))
    safe = np.where(th == 0, 1.0, th)
    return np.where(th == 0, 1.0, np.cos(th) * np.sin(safe) / safe)


# --------------------------------------------------------------------------- response
def response_figure(codes, curves: Mapping[str, np.ndarray], *, residual_codes=None,
                    residuals=None, residual_label: str = "residual (log₂ exposure)",
                    residual_rms=None) -> str:
    """The camera response: relative exposure against pixel code, and residuals.

    Parameters
    ----------
    codes : array_like, shape (N,)
        Pixel codes.
    curves : mapping channel → array, shape (N,)
        Relative linear exposure of each code (NaN where unusable); any scale.
    residual_codes, residuals : array_like, shape (M,), optional
        Samples of the fit's residuals against code, for the lower panel; or, with
        ``residual_rms`` (M,), a binned profile (median line and ±rms band).
    """
    codes = np.asarray(codes, dtype=float)
    has_res = residual_codes is not None and residuals is not None and len(residuals) > 0
    fig, axes = _figure(3.9 if has_res else 2.8, nrows=2 if has_res else 1, sharex=True,
                        height_ratios=[2.2, 1] if has_res else None)
    ax = axes[0, 0]
    ax.ys.log = True
    for ch, curve in curves.items():
        y = np.asarray(curve, dtype=float)
        ok = np.isfinite(y) & (y > 0)
        if ok.any():
            ax.plot(codes[ok], y[ok] / np.nanmax(y[ok]), color=CHANNEL_COLORS.get(ch, _ACCENT),
                    label=ch)
    ax.set_ylabel("relative exposure (max = 1)")
    ax.legend(loc="lower right")
    ax.set_title("Camera response: exposure that gives each code")
    if has_res:
        axr = axes[1, 0]
        rc = np.asarray(residual_codes, dtype=float)
        rr = np.asarray(residuals, dtype=float)
        if residual_rms is not None:
            rms = np.asarray(residual_rms, dtype=float)
            axr.fill_between(rc, rr - rms, rr + rms, color=_ACCENT, alpha=0.2, label="± rms")
            axr.plot(rc, rr, color=_ACCENT, lw=1.0, label="median")
            axr.legend(loc="upper right", ncols=2)
        else:
            if rr.size > 6000:  # keep the SVG small: a fixed, seeded subsample
                pick = np.random.default_rng(0).choice(rr.size, 6000, replace=False)
                rc, rr = rc[pick], rr[pick]
            axr.markers(rc, rr, marker=".", ms=1.5, color=_ACCENT, alpha=0.35)
        axr.axhline(0, color="k", lw=0.7)
        axr.set_ylabel(residual_label)
        axr.set_xlabel("pixel code")
    else:
        ax.set_xlabel("pixel code")
    return to_svg(fig)


# --------------------------------------------------------------------------- mapping
def _model_band(theta_rad, f_samples, alpha_samples, pitch_mm, *, n: int = 300):
    """Median and central 95 % band of r(θ) in px over posterior samples."""
    rng = np.random.default_rng(1)
    k = min(n, len(f_samples))
    pick = rng.choice(len(f_samples), k, replace=False)
    rr = radius(np.asarray(theta_rad)[None, :], np.asarray(f_samples)[pick, None] / pitch_mm,
                np.asarray(alpha_samples)[pick, None])  # shape (k, n θ)
    return np.quantile(rr, [0.025, 0.5, 0.975], axis=0)


def _fitted_channel(edges, channel: str | None = None):
    """Rows of ``edges`` in the channel the mapping was fitted on (green if present)."""
    if "channel" not in edges:
        return edges, "edges"
    chans = edges["channel"].astype(str)
    ch = channel or ("green" if (chans == "green").any() else str(chans[0]))
    return _rows(edges, chans == ch), ch


def _channel_groups(edges):
    chans = edges["channel"].astype(str) if "channel" in edges else None
    if chans is None:
        return [("edges", np.ones(len(edges["theta_deg"]), bool), _ACCENT)]
    out = []
    for ch in sorted(np.unique(chans), key=lambda c: ("green", "red", "blue").index(c)
                     if c in ("green", "red", "blue") else 9):
        out.append((ch, chans == ch, CHANNEL_COLORS.get(ch, _ACCENT)))
    return out


def _edge_columns(edges, channel):
    edges, _ = _fitted_channel(_columns(edges), channel)
    th = np.abs(edges["theta_deg"].astype(float))
    r = np.abs(edges["r_px"].astype(float))
    used = edges["used"].astype(bool) if "used" in edges else np.ones(len(th), bool)
    return edges, th, r, used


def mapping_figure(edges, *, f_mm: float, alpha: float, pixel_pitch_mm: float,
                   f_samples=None, alpha_samples=None, channel: str | None = None) -> str:
    """r(θ) of the tape edges with the fitted model, and the residuals against θ.

    Parameters
    ----------
    edges : DataFrame
        edges.csv: ``theta_deg``, ``r_px``, ``residual_px``, ``used`` (and ``channel``,
        ``sigma_px``) per edge. θ and r are unsigned (both sides of the centre overlap).
    f_mm, alpha : float
        Posterior medians of the paraxial focal length (mm) and signed α.
    pixel_pitch_mm : float
        Sensor pixel pitch, mm.
    f_samples, alpha_samples : array_like, shape (n,), optional
        Posterior samples; a 95 % band of the model is drawn from them.
    channel : str, optional
        The channel the fit used (default green); other channels are left to the
        lateral-colour figure.
    """
    edges, th, r, used = _edge_columns(edges, channel)
    res = edges["residual_px"].astype(float) if "residual_px" in edges else None
    sig = edges["sigma_px"].astype(float) if "sigma_px" in edges else None
    fig, axes = _figure(4.6, nrows=2, sharex=True, height_ratios=[2, 1.2])
    ax, axr = axes[0, 0], axes[1, 0]
    tmax = max(float(np.nanmax(th)) if th.size else 90.0, 1.0) * 1.03
    grid_deg = np.linspace(0, tmax, 400)
    grid = np.radians(grid_deg)
    if f_samples is not None and alpha_samples is not None and len(f_samples) > 1:
        lo, _, hi = _model_band(grid, np.asarray(f_samples), np.asarray(alpha_samples),
                                pixel_pitch_mm)
        ax.fill_between(grid_deg, lo, hi, color=_ACCENT, alpha=0.18, label="model, 95 % band")
    ax.plot(grid_deg, radius(grid, f_mm / pixel_pitch_mm, alpha), color=_ACCENT, lw=1.2,
            label=f"r = f·sin(αθ)/α, f = {f_mm:.3f} mm, α = {alpha:.3f}")
    ax.plot(grid_deg, f_mm / pixel_pitch_mm * grid, color="#888", lw=0.9, ls="--",
            label="f-theta, r = f·θ")
    for name, sel, color in _channel_groups(edges):
        ax.markers(th[sel & used], r[sel & used], ms=2.6, color=color, label=f"edges ({name})")
        if (sel & ~used).any():
            ax.markers(th[sel & ~used], r[sel & ~used], marker="x", ms=3.5, color=_MUTED,
                       label="edges not used")
        if res is not None:
            ok = sel & used
            if sig is not None:
                axr.errorbars(th[ok], res[ok], sig[ok], color=color)
            else:
                axr.markers(th[ok], res[ok], ms=2.2, color=color)
            if (sel & ~used).any():
                axr.markers(th[sel & ~used], res[sel & ~used], marker="x", ms=3.5, color=_MUTED)
    ax.set_ylabel("image radius r (px)")
    ax.set_title("Radial mapping: edge radius against field angle")
    ax.legend(loc="upper left")
    ax.set_xlim(0, tmax)
    ax.set_ylim(0, None)
    axr.axhline(0, color="k", lw=0.7)
    axr.set_xlabel("field angle θ (°)")
    axr.set_ylabel("residual (px)")
    if res is not None and used.any():
        lim = np.nanpercentile(np.abs(res[used]), 99.5) * 1.6
        if sig is not None:
            lim = max(lim, 2.5 * float(np.nanmedian(sig[used])))
        if np.isfinite(lim) and lim > 0:
            axr.set_ylim(-lim, lim)
    return to_svg(fig)


def departure_figure(edges, *, f_mm: float, alpha: float, pixel_pitch_mm: float,
                     f_samples=None, alpha_samples=None, channel: str | None = None) -> str:
    """Departure from f-theta in percent, 100·(r − f·θ)/(f·θ) (the paper's §2.2.2 plot).

    f is the paraxial focal length of the fit, so the curve starts at 0 on the axis;
    a sin-type fisheye (α > 0) falls below zero toward the rim. Parameters as
    :func:`mapping_figure`.
    """
    _, th, r, used = _edge_columns(edges, channel)
    f_px = f_mm / pixel_pitch_mm
    fig, axes = _figure(2.9)
    ax = axes[0, 0]
    tmax = max(float(np.nanmax(th)) if th.size else 90.0, 1.0) * 1.03
    grid_deg = np.linspace(0.5, tmax, 400)
    grid = np.radians(grid_deg)
    if f_samples is not None and alpha_samples is not None and len(f_samples) > 1:
        rng = np.random.default_rng(2)
        fs, al = np.asarray(f_samples), np.asarray(alpha_samples)
        pick = rng.choice(len(fs), min(300, len(fs)), replace=False)
        d = 100 * (radius(grid[None, :], 1.0, al[pick, None]) - grid) / grid  # (k, n θ)
        lo, hi = np.quantile(d, [0.025, 0.975], axis=0)
        ax.fill_between(grid_deg, lo, hi, color=_ACCENT, alpha=0.18, label="model, 95 % band")
    ax.plot(grid_deg, 100 * (radius(grid, 1.0, alpha) - grid) / grid, color=_ACCENT,
            label="fitted model")
    ok = used & (th > 2.0)  # near the axis the ratio is noise over a tiny f·θ
    thr = np.radians(th[ok])
    ax.markers(th[ok], 100 * (r[ok] - f_px * thr) / (f_px * thr), ms=2.4, color="#333",
               label="edges (r − f·θ)/(f·θ)")
    ax.axhline(0, color="k", lw=0.7)
    ax.set_xlim(0, tmax)
    ax.set_xlabel("field angle θ (°)")
    ax.set_ylabel("departure from f-theta (%)")
    ax.set_title("Departure from f-theta mapping (paper §2.2.2)")
    ax.legend(loc="best", frame=True)
    return to_svg(fig)


#: the corner plot's contour levels: probability mass inside the 1σ and 2σ contours of a
#: 2-D Gaussian (the ``corner`` package's convention), and its histograms' bins
_CORNER_LEVELS = (0.393, 0.865)
_CORNER_BINS = 20


def _density_levels(h, levels=_CORNER_LEVELS):
    """Histogram heights enclosing ``levels`` of the mass (ascending, distinct)."""
    flat = np.sort(h.ravel())[::-1]
    cum = np.cumsum(flat) / flat.sum()
    v = np.array([flat[cum <= q][-1] if (cum <= q).any() else flat[0] for q in levels])
    v.sort()
    while np.any(np.diff(v) == 0):  # too few samples: nudge ties apart
        i = int(np.flatnonzero(np.diff(v) == 0)[0])
        v[i] *= 1.0 - 1e-4
        v.sort()
    return v


def _padded_hist2d(x, y, rng_x, rng_y, bins: int = _CORNER_BINS):
    """The 2-D histogram on bin centres, padded by two bins of its edge values (so the
    contours close at the plot's edges); returns (xc, yc, H.T) and the raw H."""
    ex, ey = np.linspace(*rng_x, bins + 1), np.linspace(*rng_y, bins + 1)
    ix = np.clip(((x - ex[0]) / (ex[-1] - ex[0]) * bins).astype(np.int64), 0, bins - 1)
    iy = np.clip(((y - ey[0]) / (ey[-1] - ey[0]) * bins).astype(np.int64), 0, bins - 1)
    # (np.histogram2d's bins, without its generic search: the range holds every sample)
    h = np.bincount(ix * bins + iy, minlength=bins * bins).reshape(bins, bins).astype(float)
    h2 = np.pad(h, 1, mode="edge")
    h2 = np.pad(h2, 1, mode="constant", constant_values=h.min())

    def centres(e):
        c = 0.5 * (e[1:] + e[:-1])
        d = c[1] - c[0]
        return np.concatenate([c[0] - d * np.array([2, 1]), c, c[-1] + d * np.array([1, 2])])

    return centres(ex), centres(ey), h2.T, h


def _corner_pair(ax, x, y, rng_x, rng_y) -> None:
    """Filled 1σ/2σ contours of the samples' density (polygons from ``contourpy``), and
    their outlines (one panel)."""
    import contourpy

    xc, yc, ht, h = _padded_hist2d(x, y, rng_x, rng_y)
    v = _density_levels(h)
    gen = contourpy.contour_generator(xc, yc, ht, fill_type="OuterOffset",
                                      line_type="Separate")
    for lo, hi, alpha in ((v[0], v[1], 1 / 3), (v[1], h.max() * (1 + 1e-4), 1.0)):
        ax.contour_filled(gen.filled(lo, hi), color=_ACCENT, alpha=alpha)
    ax.contour_lines([seg for level in v for seg in gen.lines(level)], color=_ACCENT, lw=1.0)
    ax.set_xlim(*rng_x)
    ax.set_ylim(*rng_y)


def _corner_marginal(ax, x, rng, name: str) -> None:
    """The histogram of one parameter, its 16/50/84 % quantiles, and "median ± half"."""
    n, edges = np.histogram(x, bins=_CORNER_BINS, range=rng)
    ax.stairs(n, edges, color=_ACCENT, lw=1.0)
    q16, q50, q84 = np.quantile(x, [0.16, 0.5, 0.84])
    ax.vlines([q16, q50, q84], color=_ACCENT, ls="--", lw=1.0)
    ax.set_xlim(*rng)
    ax.set_ylim(0, 1.1 * max(n.max(), 1))
    ax.yticks.show = False
    half = max((q84 - q16) / 2, 1e-300)
    d = int(max(0, min(10, 1 - np.floor(np.log10(half)))))  # 2 significant digits
    ax.set_title(f"{name}\n{q50:.{d}f} ± {half:.{d}f}", size=7.5)


#: tick steps of the corner plot (matplotlib's MaxNLocator's: two ticks fit a panel)
_CORNER_STEPS = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)


def _corner_ticks(ax, i: int, j: int, p: int, names, label_px) -> None:
    """Two ticks per axis; labels on the outer panels only (rotated, as corner does), the
    parameter names ``label_px`` = (left, below) px out from the panels."""
    for spec in (ax.xticks, ax.yticks):
        spec.nbins, spec.prune_lower, spec.size, spec.steps = 2, True, 7.0, _CORNER_STEPS
    ax.xticks.labels = i == p - 1
    ax.yticks.labels = j == 0 and i > 0
    if i == p - 1:
        ax.xticks.rotation = 45
        ax.set_xlabel(names[j], size=9, at_px=label_px[1])
    if j == 0 and i > 0:
        ax.yticks.rotation = 45
        ax.set_ylabel(names[i], size=9, at_px=label_px[0])


def corner_figure(samples, param_names: Sequence[str], *, truths=None,
                  max_samples: int = 8000) -> str:
    """The posterior corner plot: marginals and pairwise 1σ/2σ contours.

    Drawn as the ``corner`` package draws it (20-bin histograms, the 16/50/84 %
    quantiles dashed, filled contours holding 39.3 % and 86.5 % of the samples), only the
    lower triangle's panels, their numbers on the outer ones.

    Parameters
    ----------
    samples : array_like, shape (n, p)
        Posterior samples (flattened chain).
    param_names : sequence of str, length p
    truths : sequence of float or None, length p, optional
        Known true values (synthetic sessions), drawn as lines.
    """
    s = np.asarray(samples, dtype=float)
    if s.ndim != 2 or s.shape[1] != len(param_names):
        raise ValueError(f"samples shape {s.shape} does not match {len(param_names)} names")
    s = s[np.all(np.isfinite(s), axis=1)]
    if len(s) > max_samples:
        s = s[np.random.default_rng(3).choice(len(s), max_samples, replace=False)]
    p = s.shape[1]
    # a constant column breaks the histograms: give it a tiny spread for drawing only
    for j in np.flatnonzero(np.ptp(s, axis=0) == 0):
        s[:, j] = s[:, j] + np.linspace(-1e-9, 1e-9, len(s)) * max(1.0, abs(s[0, j]))
    ranges = [(float(s[:, j].min()), float(s[:, j].max())) for j in range(p)]
    size = svg.inches(min(_WIDTH_IN, 1.25 * p + 1.2))
    fig = Figure(size, size)
    top = max(0.07 * size, 40.0)  # room for the first marginal's two-line title
    pw = size * (0.98 - 0.13) / (p + 0.05 * (p - 1))  # a panel's width and height, px
    ph = (size * (1 - 0.13) - top) / (p + 0.05 * (p - 1))
    for i in range(p):
        for j in range(i + 1):
            ax = fig.add_axes((size * 0.13 + j * 1.05 * pw, top + i * 1.05 * ph, pw, ph))
            ax.grid = False
            if i == j:
                _corner_marginal(ax, s[:, j], ranges[j], param_names[j])
            else:
                _corner_pair(ax, s[:, j], s[:, i], ranges[j], ranges[i])
            _corner_truths(ax, truths, i, j)
            # the outer names 0.48 of a panel out (as corner does), inside the canvas
            _corner_ticks(ax, i, j, p, param_names,
                          (min(0.48 * pw, 0.13 * size - 4), min(0.48 * ph, 0.13 * size - 16)))
    return to_svg(fig)


def _corner_truths(ax, truths, i: int, j: int) -> None:
    """The known true values (synthetic sessions) as lines on one panel."""
    if truths is None:
        return
    tx, ty = truths[j], truths[i]
    if tx is not None and np.isfinite(tx):
        ax.axvline(tx, color="#c0392b", lw=1.0)
    if i != j and ty is not None and np.isfinite(ty):
        ax.axhline(ty, color="#c0392b", lw=1.0)


def trace_figure(param_names: Sequence[str], *, chain=None, samples=None,
                 tau=None, burn_in: int | None = None) -> str:
    """Convergence: the chain of each parameter against step (walkers overlaid).

    Parameters
    ----------
    param_names : sequence of str, length p
    chain : array_like, shape (n_steps, n_walkers, p), optional
        The full chain (emcee ``get_chain()``); preferred. The walkers (32 at most) are
        drawn as one antialiased PNG layer per panel.
    samples : array_like, shape (n, p), optional
        Flattened samples, drawn in order when no chain is given.
    tau : float or array_like (p,), optional
        Integrated autocorrelation time(s), steps; shown in each panel's title.
    burn_in : int, optional
        Steps discarded before the samples were kept (a dashed line).
    """
    p = len(param_names)
    fig, axes = _figure(1.05 * p + 0.6, nrows=p, sharex=True,
                        margins_in=(0.75, 0.12, 0.42, 0.42), gap_in=(0.3, 0.0))
    taus = np.broadcast_to(np.asarray(tau, dtype=float), (p,)) if tau is not None else None
    c = np.asarray(chain, dtype=float) if chain is not None else None
    for j in range(p):
        ax = axes[j, 0]
        if c is not None:
            keep = np.arange(0, c.shape[0], max(1, c.shape[0] // _TRACE_POINTS))
            walkers = c[keep, :32, j].T
            ax.raster_lines([np.column_stack([keep, w]) for w in walkers], color=_ACCENT,
                            lw=0.4, alpha=0.45)
            ax.set_xlim(0, c.shape[0])
            ax.set_ylim(*_padded(walkers))
        elif samples is not None:
            s = np.asarray(samples, dtype=float)[:, j]
            step = max(1, len(s) // (4 * _TRACE_POINTS))
            ax.plot(np.arange(0, len(s), step), s[::step], lw=0.4, color=_ACCENT)
        if burn_in:
            ax.axvline(burn_in, color="#c0392b", ls="--", lw=0.8)
        title = param_names[j]
        if taus is not None and np.isfinite(taus[j]):
            title += f"   (τ = {taus[j]:.1f} steps)"
        ax.set_title(title, loc="left", size=8)
    axes[-1, 0].set_xlabel("step" if chain is not None else "sample (flattened chain)")
    fig.text(0.02 * fig.width_px, 6, "Convergence: chain traces", size=9, va="top")
    return to_svg(fig)


def _rim_point(x, y, used, centre_xy_px, ext):
    """The outermost used edge (the rim, where the mapping matters most): the zoom's
    centre."""
    if not x.size:
        return (ext[0] + ext[1]) / 2, (ext[2] + ext[3]) / 2
    cx, cy = centre_xy_px if centre_xy_px is not None else (np.nanmean(x), np.nanmean(y))
    d = np.hypot(x - cx, y - cy)
    d_used = np.where(used, d, -np.inf)
    k = int(np.argmax(d_used)) if np.isfinite(d_used).any() else int(np.argmax(d))
    return x[k], y[k]


def edges_image_figure(image: ReportImage, *, x_px, y_px, used=None, centre_xy_px=None,
                       zoom: ReportImage | None = None, zoom_half_px: float | None = None) -> str:
    """The mapping image with its edges drawn, beside a zoom on the rim.

    Parameters
    ----------
    image : ReportImage
        The whole picture, reduced.
    x_px, y_px : array_like, shape (N,)
        Sensor positions of the edges (sensor pixels, y down).
    used : array_like of bool, shape (N,), optional
        Edges the fit used (others are drawn as crosses).
    centre_xy_px : (float, float), optional
        The image centre, marked with a cross.
    zoom : ReportImage, optional
        A full-resolution crop around the rim; without it the thumbnail is zoomed.
    zoom_half_px : float, optional
        Half-size of the zoom window (sensor px); default: 6 % of the image width.
    """
    x = np.asarray(x_px, dtype=float)
    y = np.asarray(y_px, dtype=float)
    used = np.ones(x.shape, bool) if used is None else np.asarray(used, bool)
    fig, axes = _figure(3.6, ncols=2, width_ratios=[1.6, 1],
                        margins_in=(0.55, 0.1, 0.42, 0.25), gap_in=(0.0, 0.5))
    ax, az = axes[0, 0], axes[0, 1]
    ext = image.extent()
    ax.image(_picture(image.data, max_px=2 * ax.box[2]), extent=ext, smooth=True)
    ax.markers(x[used], y[used], ms=2.2, face="none", color="#ff9f1c", mew=0.8)
    if (~used).any():
        ax.markers(x[~used], y[~used], marker="x", ms=3, color="#e63946", mew=0.8)
    if centre_xy_px is not None:
        ax.markers([centre_xy_px[0]], [centre_xy_px[1]], marker="+", ms=9, color="#4cc9f0",
                   mew=1.1)
    ax.set_title(image.caption or "mapping image with the edges found", size=8)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    zx, zy = _rim_point(x, y, used, centre_xy_px, ext)
    half = zoom_half_px or 0.06 * (ext[1] - ext[0])
    src = zoom if zoom is not None else image
    near = (np.abs(x - zx) < half) & (np.abs(y - zy) < half)
    az.markers(x[near & used], y[near & used], ms=5, face="none", color="#ff9f1c", mew=1.0)
    if (near & ~used).any():
        az.markers(x[near & ~used], y[near & ~used], marker="x", ms=5, color="#e63946", mew=1.0)
    # keep the window on the picture: shift it inside, and cut it where the picture ends
    zl, zr, zb, zt = src.extent()
    zx = min(max(zx, zl + half), zr - half) if zr - zl > 2 * half else zx
    zy = min(max(zy, zt + half), zb - half) if zb - zt > 2 * half else zy
    xlim = (max(zx - half, zl), min(zx + half, zr))
    ylim = (min(zy + half, zb), max(zy - half, zt))
    pix, zext = _crop(src, xlim, ylim)
    az.image(pix, extent=zext)
    az.set_xlim(*xlim)
    az.set_ylim(*ylim)
    az.set_title("zoom on the rim" + (" (full resolution)" if zoom is not None else ""),
                 size=8)
    ax.rect(zx - half, zy - half, 2 * half, 2 * half, color="#4cc9f0", lw=0.9)
    for a in (ax, az):
        a.grid, a.aspect_equal = False, True
        a.xticks.size = a.yticks.size = 6.5
        a.set_xlabel("x (sensor px)")
    ax.set_ylabel("y (sensor px)")
    return to_svg(fig)


def lateral_color_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]
                         ) -> str:
    """Lateral colour: radius of each colour channel minus green's against θ.

    Parameters
    ----------
    curves : mapping channel → (theta_deg (K,), delta_um (K,), sigma_um (K,) or None)
        Difference of image radius to the green channel, micrometres.
    """
    fig, axes = _figure(2.7)
    ax = axes[0, 0]
    for ch, (t, d, s) in curves.items():
        t, d = np.asarray(t, float), np.asarray(d, float)
        color = CHANNEL_COLORS.get(ch.split()[0], _ACCENT)
        ax.plot(t, d, color=color, marker="o", ms=2.5, lw=1.0, label=ch)
        if s is not None:
            s = np.asarray(s, float)
            ax.fill_between(t, d - s, d + s, color=color, alpha=0.15)
    ax.axhline(0, color="k", lw=0.7)
    ax.set_xlabel("field angle θ (°)")
    ax.set_ylabel("radius difference (µm)")
    ax.set_title("Lateral colour")
    ax.legend(loc="lower left")
    return to_svg(fig)


def illumination_figure(table, *, angles_deg: Sequence[float] = ()) -> str:
    """Relative illumination with its 68 / 95 % band, both halves, and two references.

    Parameters
    ----------
    table : DataFrame
        illumination.csv: ``theta_deg``, ``value``, ``ci68_lo``, ``ci68_hi``, ``ci95_lo``,
        ``ci95_hi`` (relative, 1 on the axis), optionally ``left`` and ``right``.
    angles_deg : sequence of float
        The protocol's report angles (thin vertical lines).
    """
    table = {k: c.astype(float) for k, c in _columns(table).items()}
    t = table["theta_deg"]
    v = table["value"]
    has_lr = {"left", "right"} <= set(table) and np.isfinite(
        table["left"] - table["right"]).any()
    fig, axes = _figure(5.0 if has_lr else 4.0, nrows=2 if has_lr else 1, sharex=True,
                        height_ratios=[3, 1] if has_lr else None,
                        margins_in=(0.72, 0.12, 0.42, 0.27))
    ax = axes[0, 0]
    for q, alpha in (("95", 0.15), ("68", 0.28)):
        if {f"ci{q}_lo", f"ci{q}_hi"} <= set(table):
            ax.fill_between(t, 100 * table[f"ci{q}_lo"], 100 * table[f"ci{q}_hi"],
                            color=_ACCENT, alpha=alpha, label=f"{q} % interval")
    ax.plot(t, 100 * v, color=_ACCENT, lw=1.5, label="relative illumination (both halves)")
    for col, style, lab in (("left", (0, (4, 2)), "left half of the picture"),
                            ("right", (0, (1, 1.5)), "right half")):
        if col in table and np.isfinite(table[col]).any():
            ax.plot(t, 100 * table[col], color="#c77d14", ls=style, lw=1.1, label=lab)
    grid = np.linspace(0, max(float(np.nanmax(t)), 1.0), 300)
    ax.plot(grid, 100 * cos4_reference(grid), color="#777", lw=0.9, ls="-.", label="cos⁴θ")
    ax.plot(grid, 100 * ftheta_reference(grid), color="#444", lw=0.9, ls=":",
            label="ideal f-theta, cosθ·sinθ/θ")
    ax.vlines([a for a in angles_deg if a <= grid[-1] * 1.02], color="#bbb", lw=0.6)
    ax.set_xlim(0, grid[-1] * 1.01)
    ax.set_ylim(0, max(105.0, float(np.nanmax(100 * v)) + 5))
    ax.set_ylabel("relative illumination (% of axis)")
    ax.set_title("Relative illumination (green channel, wall unevenness removed)")
    ax.legend(loc="lower left", frame=True, framealpha=0.92, ncols=2)
    last = ax
    if has_lr:
        d = 100 * (table["left"] - table["right"])
        last = axes[1, 0]
        last.plot(t, d, color="#c77d14", lw=1.1)
        last.axhline(0, color="k", lw=0.7)
        last.set_ylabel("left − right\n(points)")
        lim = max(1.0, float(np.nanmax(np.abs(d))) * 1.3)
        last.set_ylim(-lim, lim)
    last.set_xlabel("field angle θ (°)")
    return to_svg(fig)


def wall_figure(wall, *, extent_deg: tuple[float, float, float, float],
                x_label: str = "wall azimuth ψ (°)", y_label: str = "elevation (°)") -> str:
    """The wall's estimated radiance map, in percent of its mean.

    Parameters
    ----------
    wall : array_like, shape (H, W)
        Relative wall radiance (any scale; NaN where not seen), rows from top to bottom.
    extent_deg : (left, right, bottom, top)
        Axis ranges of the map, degrees.
    """
    w = np.asarray(wall, dtype=float)
    w = 100 * w / np.nanmean(w)
    fig, axes = _figure(2.9, margins_in=(0.55, 0.9, 0.42, 0.27))
    ax = axes[0, 0]
    lo, hi = np.nanpercentile(w, [1, 99])
    ax.image(colormap(w, cmap="cividis", vmin=lo, vmax=hi), extent=extent_deg)  # NaN: gray
    ax.grid = False
    fig.colorbar(ax, vmin=lo, vmax=hi, cmap="cividis", label="% of the mean")
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(f"The wall's own unevenness (estimated): {lo:.0f}–{hi:.0f} % of its mean "
                 "(1st–99th percentile)")
    return to_svg(fig)


def points_figure(table, *, image: ReportImage | None = None) -> str:
    """Points at known angles (stars): residuals against θ, and where they are."""
    table = _columns(table)
    th = table["theta_deg"].astype(float)
    res = table["residual_px"].astype(float)
    used = table["used"].astype(bool) if "used" in table else np.ones(len(th), bool)
    has_img = image is not None and {"x_px", "y_px"} <= set(table)
    fig, axes = _figure(3.2, ncols=2 if has_img else 1,
                        width_ratios=[1.4, 1] if has_img else None)
    ax = axes[0, 0]
    ax.markers(th[used], res[used], ms=2.5, color=_ACCENT, label="used")
    if (~used).any():
        ax.markers(th[~used], res[~used], marker="x", ms=3.5, color=_MUTED, label="rejected")
    ax.axhline(0, color="k", lw=0.7)
    ax.set_xlabel("field angle θ (°)")
    ax.set_ylabel("residual (px)")
    ax.set_title("Points at known angles: residuals")
    ax.legend()
    if has_img:
        az = axes[0, 1]
        ext = image.extent()
        az.image(_picture(image.data, max_px=2 * az.box[2]), extent=ext, smooth=True)
        az.markers(table["x_px"][used].astype(float), table["y_px"][used].astype(float),
                   ms=3, face="none", color="#ff9f1c")
        az.set_xlim(ext[0], ext[1])
        az.set_ylim(ext[2], ext[3])
        az.grid, az.aspect_equal = False, True
        az.set_title(image.caption or "points on the image", size=8)
        az.xticks.size = az.yticks.size = 6.5
    return to_svg(fig)


# --------------------------------------------------------------------------- planar boards
def _nice_scale(value: float) -> float:
    """The 1-2-5 number nearest below ``value`` (> 0), for an arrow exaggeration."""
    e = 10.0 ** np.floor(np.log10(value))
    return float(max(m for m in (1.0, 2.0, 5.0, 10.0) if m * e <= value * (1 + 1e-9)) * e)


def board_arrow_scale(residual_px, extent_px: float) -> float:
    """How much the residual arrows are exaggerated: the 95th-percentile residual drawn
    as 8 % of ``extent_px`` (a board's size in the picture), rounded down to 1, 2 or 5
    times a power of ten."""
    mag = np.hypot(*np.asarray(residual_px, float).reshape(-1, 2).T)
    p95 = float(np.nanpercentile(mag, 95)) if np.isfinite(mag).any() else 0.0
    return _nice_scale(0.08 * extent_px / p95) if p95 > 0 and extent_px > 0 else 1.0


def board_residuals_figure(table, *, scale: float | None = None, max_views: int = 30) -> str:
    """The fit's residual of every corner as an arrow on its view, one panel per view.

    Each panel is the part of the picture the board covers (x right, y down, sensor px);
    one exaggeration for every panel, so that arrows compare across views.

    Parameters
    ----------
    table : DataFrame
        board.csv: ``view``, ``x_px``, ``y_px`` (measured corner), ``residual_x_px``,
        ``residual_y_px`` (model − measured, px), optionally ``outlier`` (bool).
    scale : float, optional
        Arrow exaggeration (default :func:`board_arrow_scale` of the median board size).
    max_views : int
        Panels drawn at most (the first views, in the table's order).
    """
    table = _columns(table)
    names = table["view"].astype(str)
    views = list(dict.fromkeys(names))[:max_views]
    xy = np.column_stack([table["x_px"], table["y_px"]]).astype(float)
    res = np.column_stack([table["residual_x_px"], table["residual_y_px"]]).astype(float)
    out = table["outlier"].astype(bool) if "outlier" in table else np.zeros(len(names), bool)
    sizes = [float(np.ptp(xy[names == v], axis=0).max()) for v in views]
    k = scale or board_arrow_scale(res, float(np.median(sizes)))
    ncols = min(5, len(views))
    nrows = -(-len(views) // ncols)
    panel_w = (_WIDTH_IN - 0.2) / ncols
    fig, axes = _figure(nrows * (panel_w * 0.8 + 0.4) + 0.35, nrows=nrows, ncols=ncols,
                        margins_in=(0.1, 0.1, 0.05, 0.55), gap_in=(0.4, 0.08))
    for ax, view in zip(axes.ravel(), views, strict=False):
        sel = names == view
        _board_panel(ax, xy[sel], res[sel] * k, out[sel])
        rms = float(np.sqrt(np.nanmean(np.sum(res[sel] ** 2, axis=1))))
        stem = view.rsplit("/", 1)[-1].rsplit(".", 1)[0]
        ax.set_title(f"{stem}\nrms {rms:.3g} px", size=6.5, pad=2)
    for ax in axes.ravel()[len(views):]:
        fig.axes.remove(ax)
    fig.text(0.02 * fig.width_px, 8, f"Residual of every corner, model − measured, arrows × "
             f"{k:g} ({len(views)} views, {len(names)} corners; red: flagged outliers)",
             size=9, va="top")
    return to_svg(fig)


def _board_panel(ax, xy, d, outlier) -> None:
    """One view: its corners and their arrows (outliers in red), framed on the board."""
    ends = np.vstack([xy, xy + d])
    lo, hi = np.nanmin(ends, axis=0), np.nanmax(ends, axis=0)
    pad = 0.08 * float((hi - lo).max()) + 1.0
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(hi[1] + pad, lo[1] - pad)  # y down, as in the picture
    ax.aspect_equal, ax.grid = True, False
    ax.xticks.show = ax.yticks.show = False
    ax.spines, ax.spine_color = ("left", "bottom", "right", "top"), _MUTED
    ax.markers(xy[:, 0], xy[:, 1], marker=".", ms=1.0, color="#888888")
    width = 0.007 * ax.box[2]
    ax.quiver(xy[:, 0], xy[:, 1], d[:, 0], d[:, 1],
              colors=np.where(outlier, "#c0392b", _ACCENT), width_px=width, head_px=4 * width)


def board_radius_figure(radius_px, residuals: Mapping[str, np.ndarray], *,
                        bins: int = 10) -> str:
    """Held-out residual of each corner against its image radius, for each model.

    Parameters
    ----------
    radius_px : array_like, shape (N,)
        Distance of each corner from the fitted image centre, px.
    residuals : mapping label → array, shape (N,)
        Length of each corner's held-out residual, px (NaN where not measured), one
        entry per model (ours first).
    bins : int
        Radius bins for the rms lines (equal counts of corners).
    """
    r = np.asarray(radius_px, float)
    fig, axes = _figure(3.1)
    ax = axes[0, 0]
    colors = (_ACCENT, "#c77d14", "#6c3483")
    top = 0.0
    for (label, vals), color in zip(residuals.items(), colors, strict=False):
        v = np.asarray(vals, float)
        ok = np.isfinite(v) & np.isfinite(r)
        if not ok.any():
            continue
        edges = np.unique(np.quantile(r[ok], np.linspace(0, 1, bins + 1)))
        idx = np.clip(np.searchsorted(edges, r[ok], side="right") - 1, 0, len(edges) - 2)
        cnt = np.bincount(idx, minlength=len(edges) - 1)
        rms = np.sqrt(np.bincount(idx, v[ok] ** 2, len(edges) - 1) / np.maximum(cnt, 1))
        mid = np.bincount(idx, r[ok], len(edges) - 1) / np.maximum(cnt, 1)
        ax.markers(r[ok], v[ok], marker=".", ms=2.0, color=color, alpha=0.35)
        total = float(np.sqrt(np.mean(v[ok] ** 2)))
        ax.plot(mid[cnt > 0], rms[cnt > 0], marker="o", ms=3.2, lw=1.4, color=color,
                label=f"{label}: held-out rms {total:.3g} px")
        top = max(top, float(np.nanpercentile(v[ok], 99)) * 1.15, float(rms.max()) * 1.3)
    ax.set_ylim(0, top or 1.0)
    ax.set_xlim(0, None)
    ax.set_xlabel("image radius of the corner, from the fitted centre (px)")
    ax.set_ylabel("held-out residual (px)")
    ax.set_title("Residual against radius, leave one view out (dots: corners; lines: rms "
                 "per radius bin)")
    ax.legend(loc="upper left", frame=True)
    return to_svg(fig)
