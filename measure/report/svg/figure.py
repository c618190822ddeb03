"""The figure: its size, its panels' layout (grids, a triangle of a corner plot, a
colour bar), free text, and :meth:`Figure.to_svg`."""

from __future__ import annotations

import numpy as np

from measure.report.svg import canvas as C
from measure.report.svg import marks as M
from measure.report.svg.axes import Axes, TickSpec
from measure.report.svg.canvas import PT, Scale, text
from measure.report.svg.render import fit_aspect, render


class Figure:
    """A canvas ``width_px`` × ``height_px`` (CSS px) holding panels and text.

    >>> fig = Figure(400, 300)
    >>> ax = fig.add_axes((50, 20, 330, 240))
    >>> ax.plot([0, 1], [0, 1])
    >>> fig.to_svg().startswith('<svg role="img" class="figure-svg"')
    True
    """

    def __init__(self, width_px: float, height_px: float):
        self.width_px, self.height_px = float(width_px), float(height_px)
        self.axes: list[Axes] = []
        self._texts: list[str] = []

    def add_axes(self, box_px, *, xlog: bool = False, ylog: bool = False,
                 sharex: Axes | None = None, sharey: Axes | None = None) -> Axes:
        """A panel at ``box_px`` = (left, top, width, height), px from the top-left."""
        ax = Axes(tuple(float(v) for v in box_px),
                  sharex.xs if sharex is not None else Scale(xlog),
                  sharey.ys if sharey is not None else Scale(ylog),
                  xticks=TickSpec(), yticks=TickSpec())
        self.axes.append(ax)
        return ax

    def subplots(self, nrows: int = 1, ncols: int = 1, *,
                 margins_px=(60.0, 12.0, 40.0, 26.0), gap_px=(13.0, 53.0),
                 height_ratios=None, width_ratios=None, sharex: bool = False,
                 xlog: bool = False, ylog: bool = False) -> np.ndarray:
        """A grid of panels, shape (nrows, ncols), with fixed ``margins_px`` (left,
        right, bottom, top) and ``gap_px`` (between rows, between columns). With
        ``sharex`` the panels of a column share one x axis, labelled on the bottom row."""
        left, right, bottom, top = margins_px
        hr = np.asarray(height_ratios or [1] * nrows, float)
        wr = np.asarray(width_ratios or [1] * ncols, float)
        hs = (self.height_px - top - bottom - (nrows - 1) * gap_px[0]) * hr / hr.sum()
        ws = (self.width_px - left - right - (ncols - 1) * gap_px[1]) * wr / wr.sum()
        ys = top + np.concatenate([[0], np.cumsum(hs + gap_px[0])[:-1]])
        xs = left + np.concatenate([[0], np.cumsum(ws + gap_px[1])[:-1]])
        grid = np.empty((nrows, ncols), object)
        for i in range(nrows):
            for j in range(ncols):
                share = grid[0, j] if sharex and i else None
                grid[i, j] = self.add_axes((xs[j], ys[i], ws[j], hs[i]), xlog=xlog,
                                           ylog=ylog, sharex=share)
                if sharex and i < nrows - 1:
                    grid[i, j].xticks.labels = False
        return grid

    def text(self, x_px: float, y_px: float, s: str, *, size: float = 9.0,
             anchor: str = "start", va: str = "baseline") -> None:
        """Free text (a suptitle) at canvas px."""
        self._texts.append(text(x_px, y_px, s, size=size, anchor=anchor, va=va))

    def colorbar(self, ax: Axes, *, vmin: float, vmax: float, cmap: str, label: str = "",
                 gap_px: float = 9.6, width_px: float = 13.4) -> Axes:
        """A colour bar right of ``ax``: the colour table from ``vmin`` to ``vmax``,
        ticked on its right."""
        x0, y0, w, h = ax.box
        cb = self.add_axes((x0 + w + gap_px, y0, width_px, h))
        ramp = M.colormap(np.linspace(vmax, vmin, 256)[:, None], cmap=cmap, vmin=vmin,
                          vmax=vmax)
        cb.image(ramp, extent=(0, 1, vmin, vmax), smooth=True)
        cb.grid = False
        cb.spines = ("left", "right", "top", "bottom")
        cb.xticks.show = False
        cb.yticks.side = "right"
        if label:
            cb.set_ylabel(label)
        return cb

    def to_svg(self) -> str:
        """The figure as one inline ``<svg>`` (ids tagged ``f<N>-``, page-unique)."""
        tag = f"f{next(C._counter)}-"
        parts = []
        for k, ax in enumerate(self.axes):
            ax.clip_id = f"{tag}c{k}"
            fit_aspect(ax)
            parts.append(render(ax))
        w, h = M.fmt(self.width_px), M.fmt(self.height_px)
        return (f'<svg role="img" class="figure-svg" xmlns="http://www.w3.org/2000/svg" '
                f'viewBox="0 0 {w} {h}" font-family="DejaVu Sans, Verdana, sans-serif">'
                f'<rect width="{w}" height="{h}" fill="#fff"/>'
                + "".join(parts) + "".join(self._texts) + "</svg>")


def inches(v: float) -> float:
    """Inches → CSS px (the former figures' sizes were inches)."""
    return 96.0 * v


__all__ = ["PT", "Figure", "inches"]
