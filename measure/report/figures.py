"""Figures of the lab report: matplotlib drawings returned as inline SVG text.

Every function takes plain arrays (degrees at this edge, as the report shows them) and
returns one ``<svg>`` element as a string, ready to be pasted into an HTML page: no XML
prolog, no DOCTYPE, ids prefixed so that several figures can share one page, glyphs drawn
as paths (no font is needed or fetched), raster parts (photographs, the wall map) embedded
as base64 PNG inside the SVG.

The module never imports the pipeline or the stages except :mod:`measure.model`.
"""

from __future__ import annotations

import functools
import io
import itertools
import re
from collections.abc import Mapping, Sequence

import matplotlib
import numpy as np
from matplotlib import ticker
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from measure.model import radius
from measure.report.inputs import ReportImage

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

_STYLE = {
    "svg.fonttype": "path",
    "svg.hashsalt": "measure-report",  # deterministic ids: identical input, identical page
    "font.size": 8.5,
    "axes.titlesize": 9,
    "axes.titley": 1.0,  # titles where they are: no search for overlaps (a drawing pass)
    "axes.labelsize": 8.5,
    "legend.fontsize": 7.5,
    "xtick.labelsize": 7.5,
    "ytick.labelsize": 7.5,
    "axes.grid": True,
    "grid.color": "#e3e7eb",
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "lines.linewidth": 1.3,
    "figure.dpi": 96,
    "savefig.dpi": 96,
}

#: margins of a figure, inches: (left, right, bottom, top); fixed, so that a figure is
#: laid out without the extra drawing passes a constrained or tight layout costs
_MARGINS_IN = (0.62, 0.12, 0.42, 0.27)

_counter = itertools.count(1)


# --------------------------------------------------------------------------- plumbing
_ID_RE = re.compile(r'(id="|url\(#|(?:xlink:)?href="#)([^")]+)')


def to_svg(fig, *, dpi: float = 96, tight: bool = False) -> str:
    """Serialise a matplotlib figure as an inline ``<svg>`` element.

    Figures come laid out with fixed margins (:func:`_figure`); ``tight=True`` crops to
    the drawn area instead (a second drawing pass: slower). Ids are prefixed with a
    page-unique tag (``f3-``) so that clip paths and glyph definitions of different
    figures never collide in one HTML document.
    """
    buf = io.StringIO()
    _flat_ticks(fig)
    fig.savefig(buf, format="svg", bbox_inches="tight" if tight else None, pad_inches=0.04,
                dpi=dpi, metadata={"Date": None, "Creator": None})
    text = buf.getvalue()
    text = text[text.find("<svg"):]
    tag = f"f{next(_counter)}-"
    text = _ID_RE.sub(lambda m: m.group(1) + tag + m.group(2), text)
    # let CSS size the figure: keep the viewBox, drop the fixed width/height (pt units)
    text = re.sub(r'<svg([^>]*?) width="[^"]*" height="[^"]*"', r'<svg\1', text, count=1)
    text = text.replace("<svg", '<svg role="img" class="figure-svg"', 1)
    return text.strip()


def _side_params(axis, kw: dict, name: str) -> dict:
    """What an axis draws at one side ("bottom"/"top" of x, "left"/"right" of y): ticks,
    labels, their size, pad, rotation (its tick parameters, else the rc defaults)."""
    rc = matplotlib.rcParams
    ax_name = axis.axis_name
    first = name in ("bottom", "left")
    return {"ticks": kw.get(name, rc[f"{ax_name}tick.{name}"]),
            "labels": kw.get("label" + name, rc[f"{ax_name}tick.label{name}"]),
            "size_pt": kw.get("length", rc[f"{ax_name}tick.major.size"]),
            "width_pt": kw.get("width", rc[f"{ax_name}tick.major.width"]),
            "pad_pt": kw.get("pad", rc[f"{ax_name}tick.major.pad"]),
            "fontsize": kw.get("labelsize", rc[f"{ax_name}tick.labelsize"]),
            "rotation": kw.get("rotation", 0.0), "sign": -1.0 if first else 1.0,
            "at": 0.0 if first else 1.0}


def _tick_text_size_pt(text: str, fontsize, rotation: float) -> tuple[float, float]:
    """(width, height) in points of a tick label's box (rotated as drawn)."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import text_to_path

    prop = FontProperties(size=fontsize)
    w, _, _ = text_to_path.get_text_width_height_descent(text or "0", prop, ismath=False)
    h = float(matplotlib.font_manager.FontProperties(size=fontsize).get_size_in_points()) * 1.16
    if rotation:
        c, s = abs(np.cos(np.radians(rotation))), abs(np.sin(np.radians(rotation)))
        return w * c + h * s, w * s + h * c
    return w, h


def _flat_axis(ax, axis, locs) -> None:
    """Draw ``axis``'s ticks, grid and labels as a few plain artists (a line of tick marks,
    one grid collection, one text per label) instead of five artists per tick, and put
    the axis label where matplotlib would (outside the labels)."""
    from matplotlib.lines import Line2D
    from matplotlib.markers import TICKDOWN, TICKLEFT, TICKRIGHT, TICKUP
    from matplotlib.transforms import ScaledTranslation

    rc = matplotlib.rcParams
    kw = axis.get_tick_params(which="major")
    is_x = axis.axis_name == "x"
    trans = ax.get_xaxis_transform() if is_x else ax.get_yaxis_transform()
    fmt = axis.get_major_formatter()
    labels = fmt.format_ticks(list(locs)) if len(locs) else []
    if kw.get("gridOn", rc["axes.grid"]) and len(locs):
        seg = [((v, 0), (v, 1)) if is_x else ((0, v), (1, v)) for v in locs]
        ax.add_collection(LineCollection(seg, transform=trans, colors=rc["grid.color"],
                                         linewidths=rc["grid.linewidth"], zorder=1.5),
                          autolim=False)
    extent = 0.0
    for side in (("bottom", "top") if is_x else ("left", "right")):
        sp = _side_params(axis, kw, side)
        if sp["ticks"] and len(locs):
            marker = {"bottom": TICKDOWN, "top": TICKUP, "left": TICKLEFT,
                      "right": TICKRIGHT}[side]
            xy = (locs, np.full(len(locs), sp["at"])) if is_x else (np.full(len(locs),
                                                                             sp["at"]), locs)
            ax.add_line(Line2D(*xy, transform=trans, ls="none", marker=marker,
                               ms=sp["size_pt"], mew=sp["width_pt"], color="k", zorder=1.5,
                               clip_on=False))
        if not sp["labels"]:
            continue
        off = sp["sign"] * (sp["size_pt"] * bool(sp["ticks"]) + sp["pad_pt"]) / 72
        shift = ScaledTranslation(0, off, ax.figure.dpi_scale_trans) if is_x else \
            ScaledTranslation(off, 0, ax.figure.dpi_scale_trans)
        for v, text in zip(locs, labels, strict=True):
            if not text:
                continue
            pos = (v, sp["at"]) if is_x else (sp["at"], v)
            ha = "center" if is_x else ("right" if sp["sign"] < 0 else "left")
            va = ("top" if sp["sign"] < 0 else "bottom") if is_x else "center_baseline"
            ax.text(*pos, text, transform=trans + shift, ha=ha, va=va, clip_on=False,
                    fontsize=sp["fontsize"], rotation=sp["rotation"])
            w, h = _tick_text_size_pt(text, sp["fontsize"], sp["rotation"])
            extent = max(extent, (h if is_x else w) + abs(off) * 72)
    _place_axis_label(ax, axis, extent)
    _offset_text(ax, axis, fmt, is_x)


def _place_axis_label(ax, axis, extent_pt: float) -> None:
    """The axis label outside its tick labels (unless placed by hand)."""
    from matplotlib.transforms import ScaledTranslation

    if not getattr(axis, "_autolabelpos", True):
        return
    gap = (extent_pt + axis.labelpad) / 72
    if axis.axis_name == "x":
        down = axis.get_label_position() == "bottom"
        axis.set_label_coords(0.5, 0.0 if down else 1.0, transform=ax.transAxes
                              + ScaledTranslation(0, -gap if down else gap,
                                                  ax.figure.dpi_scale_trans))
    else:
        left = axis.get_label_position() == "left"
        axis.set_label_coords(0.0 if left else 1.0, 0.5, transform=ax.transAxes
                              + ScaledTranslation(-gap if left else gap, 0,
                                                  ax.figure.dpi_scale_trans))


def _offset_text(ax, axis, fmt, is_x: bool) -> None:
    """The formatter's offset or scale ("1e−5", "+7.958"), where matplotlib draws it."""
    off = fmt.get_offset() if hasattr(fmt, "get_offset") else ""
    if not off:
        return
    size = matplotlib.rcParams[f"{axis.axis_name}tick.labelsize"]
    if is_x:
        ax.annotate(off, (1, 0), xycoords="axes fraction", xytext=(0, -22),
                    textcoords="offset points", ha="right", va="top", fontsize=size)
    else:
        ax.annotate(off, (0, 1), xycoords="axes fraction", xytext=(0, 4),
                    textcoords="offset points", ha="left", va="bottom", fontsize=size)


def _flat_ticks(fig) -> None:
    """Every visible axis of ``fig`` drawn without Tick objects (:func:`_flat_axis`);
    the tick positions of all axes are read first (shared axes share one locator)."""
    todo = []
    for ax in fig.axes:
        if not ax.get_visible() or not ax.axison:
            continue
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            locs = np.asarray(axis.get_majorticklocs(), float)
            tol = 1e-10 * max(abs(lo), abs(hi), hi - lo, 1e-300)
            todo.append((ax, axis, locs[(locs >= lo - tol) & (locs <= hi + tol)]))
    for ax, axis, locs in todo:
        _flat_axis(ax, axis, locs)
    for _ax, axis, _ in todo:
        axis.set_major_locator(ticker.NullLocator())
        axis.set_minor_locator(ticker.NullLocator())


def _figure(height_in: float, *, ncols: int = 1, nrows: int = 1, width_in: float = _WIDTH_IN,
            margins_in: tuple[float, float, float, float] = _MARGINS_IN,
            gap_in: tuple[float, float] = (0.14, 0.55), **kwargs):
    """A figure (no pyplot: nothing global) and its axes, with fixed margins.

    ``margins_in`` (left, right, bottom, top) and ``gap_in`` (between rows, between
    columns) are inches, turned into the fractions ``subplots_adjust`` takes.
    """
    fig = Figure(figsize=(width_in, height_in), dpi=96)
    axes = fig.subplots(nrows, ncols, **kwargs)
    left, right, bottom, top = margins_in
    h_ax = (height_in - bottom - top - (nrows - 1) * gap_in[0]) / nrows
    w_ax = (width_in - left - right - (ncols - 1) * gap_in[1]) / ncols
    fig.subplots_adjust(left=left / width_in, right=1 - right / width_in,
                        bottom=bottom / height_in, top=1 - top / height_in,
                        hspace=gap_in[0] / h_ax, wspace=gap_in[1] / w_ax)
    return fig, axes


def _styled(func):
    """Run a drawing function under the report's rc style (picklable by name: the report
    draws its figures in worker processes)."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(_STYLE):
            return func(*args, **kwargs)
    return wrapper


def ready() -> bool:
    """A no-op for a worker process: calling it imports this module (matplotlib)."""
    return True


def draw_numbered(number: int, make, args, kwargs) -> str:
    """Draw one figure with its SVG ids tagged from ``number`` (unique per page), so that
    figures drawn in different processes never share an id."""
    global _counter
    _counter = itertools.count(number * 1000 + 1)
    return make(*args, **kwargs)


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _decade_label(value: float, _pos=None) -> str:
    """"10⁻³" at a decade, nothing between (plain text: no mathtext parser to load)."""
    if not value > 0:
        return ""
    e = float(np.log10(value))
    return "10" + str(round(e)).translate(_SUPERSCRIPT) if abs(e - round(e)) < 1e-6 else ""


def _log_y(ax) -> None:
    """A logarithmic y axis labelled at its decades."""
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(_decade_label))
    ax.yaxis.set_minor_locator(ticker.NullLocator())  # the decades' grid is enough


#: points per walker in a trace: about what a screen shows across the report's width
_TRACE_POINTS = 700


def _padded(values, pad: float = 0.04) -> tuple[float, float]:
    """The finite range of ``values`` widened by ``pad`` of itself (axis limits)."""
    lo, hi = float(np.nanmin(values)), float(np.nanmax(values))
    d = (hi - lo) * pad or abs(lo) * 1e-9 or 1e-9
    return lo - d, hi + d


def _no_offset(ax) -> None:
    """Plain tick labels: "+1.003e3" offsets confuse readers."""
    for axis in (ax.xaxis, ax.yaxis):
        fmt = axis.get_major_formatter()
        if hasattr(fmt, "set_useOffset"):
            fmt.set_useOffset(False)


def _columns(table) -> dict[str, np.ndarray]:
    """A table (DataFrame, or a mapping of column → array) as numpy columns: the figures
    read them so, and the pool sends them so (a worker then never imports pandas)."""
    return {str(k): np.asarray(table[k]) for k in table}


def _rows(cols: Mapping[str, np.ndarray], keep) -> dict[str, np.ndarray]:
    """The rows of ``cols`` where ``keep`` (bool, shape (N,)) is true."""
    return {k: v[keep] for k, v in cols.items()}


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
@_styled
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
                        gridspec_kw={"height_ratios": [2.2, 1]} if has_res else None)
    ax = axes[0] if has_res else axes
    for ch, curve in curves.items():
        y = np.asarray(curve, dtype=float)
        ok = np.isfinite(y) & (y > 0)
        if ok.any():
            ax.plot(codes[ok], y[ok] / np.nanmax(y[ok]), color=CHANNEL_COLORS.get(ch),
                    label=ch)
    _log_y(ax)
    ax.set_ylabel("relative exposure (max = 1)")
    ax.legend(loc="lower right", frameon=False)
    ax.set_title("Camera response: exposure that gives each code")
    if has_res:
        rc = np.asarray(residual_codes, dtype=float)
        rr = np.asarray(residuals, dtype=float)
        if residual_rms is not None:
            rms = np.asarray(residual_rms, dtype=float)
            axes[1].fill_between(rc, rr - rms, rr + rms, color=_ACCENT, alpha=0.2, lw=0,
                                 label="± rms")
            axes[1].plot(rc, rr, color=_ACCENT, lw=1.0, label="median")
            axes[1].legend(loc="upper right", frameon=False, ncols=2)
        else:
            if rr.size > 6000:  # keep the SVG small: a fixed, seeded subsample
                pick = np.random.default_rng(0).choice(rr.size, 6000, replace=False)
                rc, rr = rc[pick], rr[pick]
            axes[1].plot(rc, rr, ".", ms=1.5, color=_ACCENT, alpha=0.35,
                         rasterized=rr.size > 2000)
        axes[1].axhline(0, color="k", lw=0.7)
        axes[1].set_ylabel(residual_label)
        axes[1].set_xlabel("pixel code")
    else:
        ax.set_xlabel("pixel code")
    return to_svg(fig)


# --------------------------------------------------------------------------- mapping
def _model_band(theta_rad, f_samples, alpha_samples, pitch_mm, *, n: int = 300):
    """Median and central 95 % band of r(θ) in px over posterior samples."""
    rng = np.random.default_rng(1)
    k = min(n, len(f_samples))
    pick = rng.choice(len(f_samples), k, replace=False)
    rr = np.stack([radius(theta_rad, f_samples[i] / pitch_mm, alpha_samples[i]) for i in pick])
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
        return [("edges", np.ones(len(edges), bool), _ACCENT)]
    out = []
    for ch in sorted(np.unique(chans), key=lambda c: ("green", "red", "blue").index(c)
                     if c in ("green", "red", "blue") else 9):
        out.append((ch, chans == ch, CHANNEL_COLORS.get(ch, _ACCENT)))
    return out


def _error_bars(ax, x, y, yerr, *, color) -> None:
    """Points with vertical ±``yerr`` bars, the bars as one path (NaN-separated): an
    errorbar's collection writes one SVG path per bar."""
    n = len(x)
    bx = np.column_stack([x, x, np.full(n, np.nan)]).ravel()
    by = np.column_stack([y - yerr, y + yerr, np.full(n, np.nan)]).ravel()
    ax.plot(bx, by, lw=0.5, color=color)
    ax.plot(x, y, "o", ms=2.2, color=color, ls="none")


@_styled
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
    edges, _ = _fitted_channel(_columns(edges), channel)
    th = np.abs(edges["theta_deg"].astype(float))
    r = np.abs(edges["r_px"].astype(float))
    used = edges["used"].astype(bool) if "used" in edges else np.ones(len(th), bool)
    res = edges["residual_px"].astype(float) if "residual_px" in edges else None
    sig = edges["sigma_px"].astype(float) if "sigma_px" in edges else None
    fig, (ax, axr) = _figure(4.6, nrows=2, sharex=True, gridspec_kw={"height_ratios": [2, 1.2]})
    tmax = max(float(np.nanmax(th)) if th.size else 90.0, 1.0) * 1.03
    grid_deg = np.linspace(0, tmax, 400)
    grid = np.radians(grid_deg)
    if f_samples is not None and alpha_samples is not None and len(f_samples) > 1:
        lo, _, hi = _model_band(grid, np.asarray(f_samples), np.asarray(alpha_samples),
                                pixel_pitch_mm)
        ax.fill_between(grid_deg, lo, hi, color=_ACCENT, alpha=0.18, lw=0,
                        label="model, 95 % band")
    model = radius(grid, f_mm / pixel_pitch_mm, alpha)
    ax.plot(grid_deg, model, color=_ACCENT, lw=1.2,
            label=f"r = f·sin(αθ)/α, f = {f_mm:.3f} mm, α = {alpha:.3f}")
    ax.plot(grid_deg, f_mm / pixel_pitch_mm * grid, color="#888", lw=0.9, ls="--",
            label="f-theta, r = f·θ")
    for name, sel, color in _channel_groups(edges):
        ax.plot(th[sel & used], r[sel & used], "o", ms=2.6, color=color,
                label=f"edges ({name})")
        if (sel & ~used).any():
            ax.plot(th[sel & ~used], r[sel & ~used], "x", ms=3.5, color=_MUTED,
                    label="edges not used")
        if res is not None:
            ok = sel & used
            if sig is not None:
                _error_bars(axr, th[ok], res[ok], sig[ok], color=color)
            else:
                axr.plot(th[ok], res[ok], "o", ms=2.2, color=color)
            if (sel & ~used).any():
                axr.plot(th[sel & ~used], res[sel & ~used], "x", ms=3.5, color=_MUTED)
    ax.set_ylabel("image radius r (px)")
    ax.set_title("Radial mapping: edge radius against field angle")
    ax.legend(loc="upper left", frameon=False)
    ax.set_xlim(0, tmax)
    ax.set_ylim(bottom=0)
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


@_styled
def departure_figure(edges, *, f_mm: float, alpha: float, pixel_pitch_mm: float,
                     f_samples=None, alpha_samples=None, channel: str | None = None) -> str:
    """Departure from f-theta in percent, 100·(r − f·θ)/(f·θ) (the paper's §2.2.2 plot).

    f is the paraxial focal length of the fit, so the curve starts at 0 on the axis;
    a sin-type fisheye (α > 0) falls below zero toward the rim. Parameters as
    :func:`mapping_figure`.
    """
    edges, _ = _fitted_channel(_columns(edges), channel)
    th = np.abs(edges["theta_deg"].astype(float))
    r = np.abs(edges["r_px"].astype(float))
    used = edges["used"].astype(bool) if "used" in edges else np.ones(len(th), bool)
    f_px = f_mm / pixel_pitch_mm
    fig, ax = _figure(2.9)
    tmax = max(float(np.nanmax(th)) if th.size else 90.0, 1.0) * 1.03
    grid_deg = np.linspace(0.5, tmax, 400)
    grid = np.radians(grid_deg)
    if f_samples is not None and alpha_samples is not None and len(f_samples) > 1:
        rng = np.random.default_rng(2)
        fs, al = np.asarray(f_samples), np.asarray(alpha_samples)
        pick = rng.choice(len(fs), min(300, len(fs)), replace=False)
        d = np.stack([100 * (radius(grid, 1.0, al[i]) - grid) / grid for i in pick])
        lo, hi = np.quantile(d, [0.025, 0.975], axis=0)
        ax.fill_between(grid_deg, lo, hi, color=_ACCENT, alpha=0.18, lw=0,
                        label="model, 95 % band")
    ax.plot(grid_deg, 100 * (radius(grid, 1.0, alpha) - grid) / grid, color=_ACCENT,
            label="fitted model")
    ok = used & (th > 2.0)  # near the axis the ratio is noise over a tiny f·θ
    thr = np.radians(th[ok])
    ax.plot(th[ok], 100 * (r[ok] - f_px * thr) / (f_px * thr), "o", ms=2.4, color="#333",
            label="edges (r − f·θ)/(f·θ)")
    ax.axhline(0, color="k", lw=0.7)
    ax.set_xlim(0, tmax)
    ax.set_xlabel("field angle θ (°)")
    ax.set_ylabel("departure from f-theta (%)")
    ax.set_title("Departure from f-theta mapping (paper §2.2.2)")
    ax.legend(loc="best", frameon=True, framealpha=0.9, edgecolor="none")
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
    h, ex, ey = np.histogram2d(x, y, bins=[np.linspace(*rng_x, bins + 1),
                                           np.linspace(*rng_y, bins + 1)])
    h2 = np.pad(h, 1, mode="edge")
    h2 = np.pad(h2, 1, mode="constant", constant_values=h.min())

    def centres(e):
        c = 0.5 * (e[1:] + e[:-1])
        d = c[1] - c[0]
        return np.concatenate([c[0] - d * np.array([2, 1]), c, c[-1] + d * np.array([1, 2])])

    return centres(ex), centres(ey), h2.T, h


def _corner_pair(ax, x, y, rng_x, rng_y) -> None:
    """Filled 1σ/2σ contours of the samples' density, and their outlines (one panel):
    the polygons straight from ``contourpy`` as two collections (a ContourSet per panel
    costs several times more)."""
    import contourpy
    from matplotlib.collections import PathCollection
    from matplotlib.path import Path

    xc, yc, ht, h = _padded_hist2d(x, y, rng_x, rng_y)
    v = _density_levels(h)
    gen = contourpy.contour_generator(xc, yc, ht, fill_type="OuterCode",
                                      line_type="SeparateCode")
    rgb = matplotlib.colors.to_rgb(_ACCENT)
    bands = ((v[0], v[1], (*rgb, 1 / 3)), (v[1], h.max() * (1 + 1e-4), (*rgb, 1.0)))
    for lo, hi, color in bands:
        pts, codes = gen.filled(lo, hi)
        if pts:
            ax.add_collection(PathCollection([Path(p, c) for p, c in zip(pts, codes,
                                                                        strict=True)],
                                             facecolors=[color], edgecolors="none",
                                             linewidths=0, antialiaseds=False),
                              autolim=False)
    lines = [seg for level in v for seg in gen.lines(level)[0]]
    if lines:
        ax.add_collection(LineCollection(lines, colors=_ACCENT, linewidths=1.0), autolim=False)
    ax.set_xlim(*rng_x)
    ax.set_ylim(*rng_y)


def _corner_marginal(ax, x, rng, name: str) -> None:
    """The histogram of one parameter, its 16/50/84 % quantiles, and "median ± half"."""
    n, edges = np.histogram(x, bins=np.linspace(*rng, _CORNER_BINS + 1))
    ax.stairs(n, edges, color=_ACCENT, lw=1.0)
    q16, q50, q84 = np.quantile(x, [0.16, 0.5, 0.84])
    ax.vlines([q16, q50, q84], 0, 1, transform=ax.get_xaxis_transform(), colors=_ACCENT,
              linestyles="--", lw=1.0)
    ax.set_xlim(*rng)
    ax.set_ylim(0, 1.1 * max(n.max(), 1))
    ax.yaxis.set_major_locator(ticker.NullLocator())
    half = max((q84 - q16) / 2, 1e-300)
    d = int(max(0, min(10, 1 - np.floor(np.log10(half)))))  # 2 significant digits
    ax.set_title(f"{name}\n{q50:.{d}f} ± {half:.{d}f}", fontsize=7.5)


def _corner_ticks(ax, i: int, j: int, p: int, names) -> None:
    """Two ticks per axis; labels on the outer panels only (rotated, as corner does)."""
    ax.tick_params(labelsize=7, labelbottom=i == p - 1, labelleft=j == 0 and i > 0)
    ax.xaxis.set_major_locator(ticker.MaxNLocator(2, prune="lower"))
    if i != j:
        ax.yaxis.set_major_locator(ticker.MaxNLocator(2, prune="lower"))
    _no_offset(ax)
    if i == p - 1:
        ax.tick_params(axis="x", labelrotation=45)
        ax.set_xlabel(names[j], fontsize=9)
        ax.xaxis.set_label_coords(0.5, -0.48)
    if j == 0 and i > 0:
        ax.tick_params(axis="y", labelrotation=45)
        ax.set_ylabel(names[i], fontsize=9)
        ax.yaxis.set_label_coords(-0.48, 0.5)


@_styled
def corner_figure(samples, param_names: Sequence[str], *, truths=None,
                  max_samples: int = 8000) -> str:
    """The posterior corner plot: marginals and pairwise 1σ/2σ contours.

    Drawn here as the ``corner`` package draws it (20-bin histograms, the 16/50/84 %
    quantiles dashed, filled contours holding 39.3 % and 86.5 % of the samples), with
    only the lower triangle's panels made and their numbers on the outer ones.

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
    size = min(_WIDTH_IN, 1.25 * p + 1.2)
    matplotlib.rcParams["axes.grid"] = False  # (inside the figure's rc context)
    fig = Figure(figsize=(size, size), dpi=96)
    gs = fig.add_gridspec(p, p, left=0.13, bottom=0.13, right=0.98, top=0.93,
                          wspace=0.05, hspace=0.05)
    for i in range(p):
        for j in range(i + 1):
            ax = fig.add_subplot(gs[i, j])
            if i == j:
                _corner_marginal(ax, s[:, j], ranges[j], param_names[j])
            else:
                _corner_pair(ax, s[:, j], s[:, i], ranges[j], ranges[i])
            _corner_truths(ax, truths, i, j)
            _corner_ticks(ax, i, j, p, param_names)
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


@_styled
def trace_figure(param_names: Sequence[str], *, chain=None, samples=None,
                 tau=None, burn_in: int | None = None) -> str:
    """Convergence: the chain of each parameter against step (walkers overlaid).

    Parameters
    ----------
    param_names : sequence of str, length p
    chain : array_like, shape (n_steps, n_walkers, p), optional
        The full chain (emcee ``get_chain()``); preferred.
    samples : array_like, shape (n, p), optional
        Flattened samples, drawn in order when no chain is given.
    tau : float or array_like (p,), optional
        Integrated autocorrelation time(s), steps; shown in each panel's title.
    burn_in : int, optional
        Steps discarded before the samples were kept (a dashed line).
    """
    p = len(param_names)
    fig, axes = _figure(1.05 * p + 0.6, nrows=p, sharex=True, squeeze=False,
                        margins_in=(0.75, 0.12, 0.42, 0.42), gap_in=(0.3, 0.0))
    taus = np.broadcast_to(np.asarray(tau, dtype=float), (p,)) if tau is not None else None
    for j in range(p):
        ax = axes[j, 0]
        if chain is not None:
            c = np.asarray(chain, dtype=float)
            keep = np.arange(0, c.shape[0], max(1, c.shape[0] // _TRACE_POINTS))
            lines = np.stack([np.broadcast_to(keep, (min(c.shape[1], 32), keep.size)),
                              c[keep, :32, j].T], axis=-1)
            # one collection of every walker, rasterised: a PNG inside the SVG
            ax.add_collection(LineCollection(lines, lw=0.4, alpha=0.45, color=_ACCENT,
                                             rasterized=True))
            ax.set_xlim(0, c.shape[0])
            ax.set_ylim(*_padded(c[keep, :32, j]))
        elif samples is not None:
            s = np.asarray(samples, dtype=float)[:, j]
            step = max(1, len(s) // (4 * _TRACE_POINTS))
            # one line of at most 2800 points: as a vector path it costs less than the
            # raster layer (a figure-sized bitmap and a PNG per panel)
            ax.plot(np.arange(0, len(s), step), s[::step], lw=0.4, color=_ACCENT,
                    rasterized=len(s) // step > 4 * _TRACE_POINTS)
        if burn_in:
            ax.axvline(burn_in, color="#c0392b", ls="--", lw=0.8)
        title = param_names[j]
        if taus is not None and np.isfinite(taus[j]):
            title += f"   (τ = {taus[j]:.1f} steps)"
        ax.set_title(title, loc="left", fontsize=8)
        _no_offset(ax)
    axes[-1, 0].set_xlabel("step" if chain is not None else "sample (flattened chain)")
    fig.suptitle("Convergence: chain traces", x=0.02, ha="left", fontsize=9)
    return to_svg(fig, dpi=120)


@_styled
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
    gray = image.data.ndim == 2
    fig, (ax, az) = _figure(3.6, ncols=2, gridspec_kw={"width_ratios": [1.6, 1]},
                            margins_in=(0.55, 0.1, 0.42, 0.25), gap_in=(0.0, 0.5))
    ext = image.extent()
    ax.imshow(image.data, cmap="gray" if gray else None, extent=ext, interpolation="antialiased")
    ax.plot(x[used], y[used], "o", ms=2.2, mfc="none", mec="#ff9f1c", mew=0.8)
    if (~used).any():
        ax.plot(x[~used], y[~used], "x", ms=3, color="#e63946", mew=0.8)
    if centre_xy_px is not None:
        ax.plot(*centre_xy_px, "+", ms=9, color="#4cc9f0", mew=1.1)
    ax.set_title(image.caption or "mapping image with the edges found", fontsize=8)
    ax.grid(False)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    # zoom on the outermost used edge (the rim, where the mapping matters most)
    if x.size:
        cx, cy = centre_xy_px if centre_xy_px is not None else (np.nanmean(x), np.nanmean(y))
        d = np.hypot(x - cx, y - cy)
        d_used = np.where(used, d, -np.inf)
        k = int(np.argmax(d_used)) if np.isfinite(d_used).any() else int(np.argmax(d))
        zx, zy = x[k], y[k]
    else:
        zx, zy = (ext[0] + ext[1]) / 2, (ext[2] + ext[3]) / 2
    half = zoom_half_px or 0.06 * (ext[1] - ext[0])
    src = zoom if zoom is not None else image
    az.imshow(src.data, cmap="gray" if src.data.ndim == 2 else None, extent=src.extent(),
              interpolation="nearest")
    near = (np.abs(x - zx) < half) & (np.abs(y - zy) < half)
    az.plot(x[near & used], y[near & used], "o", ms=5, mfc="none", mec="#ff9f1c", mew=1.0)
    if (near & ~used).any():
        az.plot(x[near & ~used], y[near & ~used], "x", ms=5, color="#e63946", mew=1.0)
    # keep the window on the picture: shift it inside, and cut it where the picture ends
    zl, zr, zb, zt = src.extent()
    zx = min(max(zx, zl + half), zr - half) if zr - zl > 2 * half else zx
    zy = min(max(zy, zt + half), zb - half) if zb - zt > 2 * half else zy
    az.set_xlim(max(zx - half, zl), min(zx + half, zr))
    az.set_ylim(min(zy + half, zb), max(zy - half, zt))
    az.set_title("zoom on the rim" + (" (full resolution)" if zoom is not None else ""),
                 fontsize=8)
    az.grid(False)
    ax.add_patch(Rectangle((zx - half, zy - half), 2 * half, 2 * half, fill=False,
                               ec="#4cc9f0", lw=0.9))
    for a in (ax, az):
        a.set_xlabel("x (sensor px)")
        a.tick_params(labelsize=6.5)
    ax.set_ylabel("y (sensor px)")
    return to_svg(fig)


@_styled
def lateral_color_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]
                         ) -> str:
    """Lateral colour: radius of each colour channel minus green's against θ.

    Parameters
    ----------
    curves : mapping channel → (theta_deg (K,), delta_um (K,), sigma_um (K,) or None)
        Difference of image radius to the green channel, micrometres.
    """
    fig, ax = _figure(2.7)
    for ch, (t, d, s) in curves.items():
        t, d = np.asarray(t, float), np.asarray(d, float)
        color = CHANNEL_COLORS.get(ch.split()[0], _ACCENT)
        ax.plot(t, d, color=color, marker="o", ms=2.5, lw=1.0, label=ch)
        if s is not None:
            s = np.asarray(s, float)
            ax.fill_between(t, d - s, d + s, color=color, alpha=0.15, lw=0)
    ax.axhline(0, color="k", lw=0.7)
    ax.set_xlabel("field angle θ (°)")
    ax.set_ylabel("radius difference (µm)")
    ax.set_title("Lateral colour")
    ax.legend(loc="lower left", frameon=False)
    return to_svg(fig)


@_styled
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
                        gridspec_kw={"height_ratios": [3, 1]} if has_lr else None,
                        margins_in=(0.72, 0.12, 0.42, 0.27))
    ax = axes[0] if has_lr else axes
    if {"ci95_lo", "ci95_hi"} <= set(table):
        ax.fill_between(t, 100 * table["ci95_lo"], 100 * table["ci95_hi"], color=_ACCENT,
                        alpha=0.15, lw=0, label="95 % interval")
    if {"ci68_lo", "ci68_hi"} <= set(table):
        ax.fill_between(t, 100 * table["ci68_lo"], 100 * table["ci68_hi"], color=_ACCENT,
                        alpha=0.28, lw=0, label="68 % interval")
    ax.plot(t, 100 * v, color=_ACCENT, lw=1.5, label="relative illumination (both halves)")
    for col, style, lab in (("left", (0, (4, 2)), "left half of the picture"),
                            ("right", (0, (1, 1.5)), "right half")):
        if col in table and np.isfinite(table[col]).any():
            ax.plot(t, 100 * table[col], color="#c77d14", ls=style, lw=1.1,
                    label=lab)
    grid = np.linspace(0, max(float(np.nanmax(t)), 1.0), 300)
    ax.plot(grid, 100 * cos4_reference(grid), color="#777", lw=0.9, ls="-.", label="cos⁴θ")
    ax.plot(grid, 100 * ftheta_reference(grid), color="#444", lw=0.9, ls=":",
            label="ideal f-theta, cosθ·sinθ/θ")
    for a in angles_deg:
        if a <= grid[-1] * 1.02:
            ax.axvline(a, color="#bbb", lw=0.6)
    ax.set_xlim(0, grid[-1] * 1.01)
    ax.set_ylim(0, max(105.0, float(np.nanmax(100 * v)) + 5))
    ax.set_ylabel("relative illumination (% of axis)")
    ax.set_title("Relative illumination (green channel, wall unevenness removed)")
    ax.legend(loc="lower left", frameon=True, framealpha=0.92, edgecolor="none", ncols=2)
    last = ax
    if has_lr:
        d = 100 * (table["left"] - table["right"])
        axes[1].plot(t, d, color="#c77d14", lw=1.1)
        axes[1].axhline(0, color="k", lw=0.7)
        axes[1].set_ylabel("left − right\n(points)")
        lim = max(1.0, float(np.nanmax(np.abs(d))) * 1.3)
        axes[1].set_ylim(-lim, lim)
        last = axes[1]
    last.set_xlabel("field angle θ (°)")
    return to_svg(fig)


@_styled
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
    fig, ax = _figure(2.9, margins_in=(0.55, 0.9, 0.42, 0.27))
    lo, hi = np.nanpercentile(w, [1, 99])
    cmap = matplotlib.colormaps["cividis"].with_extremes(bad="#e4e7eb")  # NaN: not seen
    im = ax.imshow(w, extent=extent_deg, aspect="auto", cmap=cmap, vmin=lo, vmax=hi,
                   interpolation="nearest")
    ax.grid(False)
    box = ax.get_position()
    cax = fig.add_axes((box.x1 + 0.1 / _WIDTH_IN, box.y0, 0.14 / _WIDTH_IN, box.height))
    cax.grid(False)
    cb = fig.colorbar(im, cax=cax)
    cb.set_label("% of the mean")
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(f"The wall's own unevenness (estimated): {lo:.0f}–{hi:.0f} % of its mean "
                 "(1st–99th percentile)")
    return to_svg(fig)


@_styled
def points_figure(table, *, image: ReportImage | None = None) -> str:
    """Points at known angles (stars): residuals against θ, and where they are."""
    table = _columns(table)
    th = table["theta_deg"].astype(float)
    res = table["residual_px"].astype(float)
    used = table["used"].astype(bool) if "used" in table else np.ones(len(th), bool)
    has_img = image is not None and {"x_px", "y_px"} <= set(table)
    fig, axes = _figure(3.2, ncols=2 if has_img else 1,
                        gridspec_kw={"width_ratios": [1.4, 1]} if has_img else None)
    ax = axes[0] if has_img else axes
    ax.plot(th[used], res[used], "o", ms=2.5, color=_ACCENT, label="used")
    if (~used).any():
        ax.plot(th[~used], res[~used], "x", ms=3.5, color=_MUTED, label="rejected")
    ax.axhline(0, color="k", lw=0.7)
    ax.set_xlabel("field angle θ (°)")
    ax.set_ylabel("residual (px)")
    ax.set_title("Points at known angles: residuals")
    ax.legend(frameon=False)
    if has_img:
        az = axes[1]
        az.imshow(image.data, cmap="gray" if image.data.ndim == 2 else None,
                  extent=image.extent())
        az.plot(table["x_px"][used], table["y_px"][used], "o", ms=3, mfc="none", mec="#ff9f1c")
        az.grid(False)
        az.set_title(image.caption or "points on the image", fontsize=8)
        az.tick_params(labelsize=6.5)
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


@_styled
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
                        squeeze=False, margins_in=(0.1, 0.1, 0.05, 0.55), gap_in=(0.4, 0.08))
    for ax, view in zip(axes.ravel(), views, strict=False):
        sel = names == view
        _board_panel(ax, xy[sel], res[sel] * k, out[sel])
        rms = float(np.sqrt(np.nanmean(np.sum(res[sel] ** 2, axis=1))))
        stem = view.rsplit("/", 1)[-1].rsplit(".", 1)[0]
        ax.set_title(f"{stem}\nrms {rms:.3g} px", fontsize=6.5, pad=2, linespacing=1.1)
    for ax in axes.ravel()[len(views):]:
        ax.set_visible(False)
    fig.suptitle(f"Residual of every corner, model − measured, arrows × {k:g} "
                 f"({len(views)} views, {len(names)} corners; red: flagged outliers)",
                 x=0.02, ha="left", fontsize=9)
    return to_svg(fig)


def _board_panel(ax, xy, d, outlier) -> None:
    """One view: its corners and their arrows (outliers in red), framed on the board."""
    ends = np.vstack([xy, xy + d])
    lo, hi = np.nanmin(ends, axis=0), np.nanmax(ends, axis=0)
    pad = 0.08 * float((hi - lo).max()) + 1.0
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(hi[1] + pad, lo[1] - pad)  # y down, as in the picture
    ax.set_aspect("equal")
    ax.grid(False)
    ax.xaxis.set_major_locator(ticker.NullLocator())
    ax.yaxis.set_major_locator(ticker.NullLocator())
    for side in ("top", "right"):
        ax.spines[side].set_visible(True)
    for a in ax.spines.values():
        a.set_color(_MUTED)
    ax.plot(xy[:, 0], xy[:, 1], ".", ms=1.0, color="#888888")
    ax.quiver(xy[:, 0], xy[:, 1], d[:, 0], d[:, 1], color=np.where(outlier, "#c0392b", _ACCENT),
              angles="xy", scale_units="xy", scale=1, width=0.007, headwidth=3.5,
              headlength=4, headaxislength=3.5, minlength=0.3)


@_styled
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
    fig, ax = _figure(3.1)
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
        ax.plot(r[ok], v[ok], ".", ms=2.0, color=color, alpha=0.35, rasterized=ok.sum() > 3000)
        total = float(np.sqrt(np.mean(v[ok] ** 2)))
        ax.plot(mid[cnt > 0], rms[cnt > 0], "-o", ms=3.2, lw=1.4, color=color,
                label=f"{label}: held-out rms {total:.3g} px")
        top = max(top, float(np.nanpercentile(v[ok], 99)) * 1.15, float(rms.max()) * 1.3)
    ax.set_ylim(0, top or 1.0)
    ax.set_xlim(left=0)
    ax.set_xlabel("image radius of the corner, from the fitted centre (px)")
    ax.set_ylabel("held-out residual (px)")
    ax.set_title("Residual against radius, leave one view out (dots: corners; lines: rms "
                 "per radius bin)")
    ax.legend(loc="upper left", frameon=True, framealpha=0.9, edgecolor="none")
    return to_svg(fig)
