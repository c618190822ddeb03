"""A small numpy-to-SVG plotting canvas for the report's figures (no matplotlib).

The figures are simple: lines, markers, error bars, bands, step lines, linear and log10
axes, pictures and heat maps embedded as PNG, contour lines, text. This package draws
them straight into SVG text, in a few milliseconds per figure:

- :mod:`.figure`: :class:`Figure` (size in px, panel layouts, colour bar, ``to_svg``);
- :mod:`.axes`: :class:`Axes`, one panel and its marks;
- :mod:`.render`: a panel written out (grid, clip path, spines, ticks, labels, legend);
- :mod:`.ticks`: 1-2-5 tick locations, decade labels, text widths;
- :mod:`.marks`: path data, decimation, markers, arrows, PNG images, colour tables.

Output is deterministic (same input, same bytes); ids are tagged per figure ("f3-c0")
so that several figures share one HTML page.
"""

from measure.report.svg.axes import Axes, TickSpec
from measure.report.svg.canvas import PT, STYLE, number_figures
from measure.report.svg.figure import Figure, inches
from measure.report.svg.marks import colormap, decimate, png_data_uri, to_uint8
from measure.report.svg.ticks import decade_label, format_ticks, log_ticks, nice_ticks

__all__ = ["PT", "STYLE", "Axes", "Figure", "TickSpec", "colormap", "decade_label", "decimate",
           "format_ticks", "inches", "log_ticks", "nice_ticks", "number_figures",
           "png_data_uri", "to_uint8"]
