"""The report's SVG canvas (measure/report/svg): ticks, decimation, coordinates, ids,
embedded pictures, determinism; and the report drawn without matplotlib."""

from __future__ import annotations

import base64
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from measure.report import figures as F
from measure.report import svg
from measure.report.svg import marks as M


def test_nice_ticks_are_1_2_5_steps_inside_the_view():
    assert svg.nice_ticks(0, 92.3, 5).tolist() == [0, 20, 40, 60, 80]
    assert svg.nice_ticks(-0.13, 0.13, 4).tolist() == pytest.approx([-0.1, 0, 0.1])
    assert svg.nice_ticks(7.94, 7.975, 2).tolist() == pytest.approx([7.94, 7.96])
    t = svg.nice_ticks(653.6, 654.4, 4)
    assert t.tolist() == pytest.approx([653.6, 653.8, 654.0, 654.2, 654.4])
    assert svg.format_ticks(t) == ["653.6", "653.8", "654.0", "654.2", "654.4"]
    assert svg.format_ticks(np.array([-1.0, 0.0, 1.0])) == ["−1", "0", "1"]
    assert svg.nice_ticks(5, 5, 4).tolist() == [5.0]  # an empty span: one tick, no error


def test_log_ticks_are_the_decades_labelled_as_before():
    assert svg.log_ticks(3e-5, 1.2).tolist() == pytest.approx([1e-4, 1e-3, 1e-2, 1e-1, 1])
    assert svg.decade_label(1e-3) == "10⁻³" and svg.decade_label(1.0) == "10⁰"
    assert svg.decade_label(2e-3) == "" and svg.decade_label(0.0) == ""
    assert F._decade_label(1e-4) == "10⁻⁴"


def test_decimation_keeps_every_column_extreme():
    rng = np.random.default_rng(0)
    x = np.linspace(0, 50, 100_000)  # px: 2000 points per column
    y = rng.normal(size=x.size)
    dx, dy = M.decimate(x, y)
    assert dx.size <= 2 * 51 + 2
    assert dx[0] == x[0] and dx[-1] == x[-1]
    col = np.floor(x).astype(int)
    for c in (0, 17, 49):
        sel = col == c
        kept = dy[np.floor(dx).astype(int) == c]
        assert kept.min() == y[sel].min() and kept.max() == y[sel].max()
    assert np.all(np.diff(dx) >= 0)  # still in order
    # a sparse or non-monotonic line is left as it is
    assert M.decimate(np.linspace(0, 50, 60), y[:60])[0].size == 60
    assert M.decimate(y, x)[0].size == x.size


def _canvas():
    fig = svg.Figure(600, 300)
    ax = fig.add_axes((100, 50, 400, 200))
    return fig, ax


def test_a_polyline_maps_data_to_pixels():
    fig, ax = _canvas()
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 1)
    ax.plot([0, 5, 10], [0, 0.5, 1])
    assert 'd="M100,250L300,150 500,50"' in fig.to_svg().replace(".0", "")
    fig, ax = _canvas()
    ax.ys.log = True
    ax.set_ylim(1e-3, 1)
    ax.set_xlim(0, 1)
    ax.plot([0, 1], [1e-2, 1e-1])  # a third and two thirds of the way up
    d = re.search(r'<path d="(M[^"]+)" fill="none" stroke="#1f4e79"', fig.to_svg()).group(1)
    (x0, y0), (x1, y1) = (map(float, p.split(",")) for p in d[1:].split("L"))
    assert (x0, x1) == (100, 500) and y0 == pytest.approx(250 - 200 / 3, abs=0.05)
    assert y1 == pytest.approx(250 - 400 / 3, abs=0.05)


def test_nan_breaks_a_line_and_markers_are_one_path():
    fig, ax = _canvas()
    ax.grid = False
    ax.plot([0, 1, np.nan, 3, 4], [0, 1, 2, 3, 4])
    ax.markers(np.arange(7), np.arange(7), marker="x")
    text = fig.to_svg()
    d = re.search(r'<path d="(M[^"]+)" fill="none"', text).group(1)
    assert d.count("M") == 2
    marks = re.findall(r'<path class="markers" d="([^"]+)"', text)
    assert len(marks) == 1 and marks[0].count("M") == 14  # two strokes per cross


def _rose(fig, ax):
    ax.plot(np.linspace(0, 1, 50), np.linspace(0, 1, 50) ** 2, label="a")
    ax.fill_between([0, 1], [0, 0.1], [0.2, 0.4], color="#888", alpha=0.3, label="b")
    ax.legend()
    ax.set_title("t")
    return fig.to_svg()


def test_output_is_deterministic_and_ids_are_unique_across_figures():
    svg.number_figures(7)
    a = _rose(*_canvas())
    svg.number_figures(7)
    assert _rose(*_canvas()) == a  # same input, same bytes
    b = _rose(*_canvas())
    ia, ib = set(re.findall(r'id="([^"]+)"', a)), set(re.findall(r'id="([^"]+)"', b))
    assert ia and ib and not (ia & ib)
    assert a.startswith('<svg role="img" class="figure-svg"') and "width=" not in a.split(">")[0]
    assert "viewBox=\"0 0 600 300\"" in a
    refs = set(re.findall(r"url\(#([^)]+)\)", a))
    assert refs and refs <= ia


def test_an_embedded_picture_round_trips_through_png():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (12, 17, 3), dtype=np.uint8)
    gray = rng.integers(0, 256, (9, 5), dtype=np.uint8)
    fig, ax = _canvas()
    ax.image(rgb, extent=(0, 17, 12, 0))
    ax.image(gray, extent=(0, 5, 9, 0))
    uris = re.findall(r'href="data:image/png;base64,([^"]+)"', fig.to_svg())
    back = [cv2.imdecode(np.frombuffer(base64.b64decode(u), np.uint8), cv2.IMREAD_UNCHANGED)
            for u in uris]
    np.testing.assert_array_equal(back[0][..., ::-1], rgb)  # (OpenCV decodes BGR)
    np.testing.assert_array_equal(back[1], gray)


def test_colormap_ends_and_missing_values():
    v = np.array([[0.0, 1.0, np.nan]])
    rgb = svg.colormap(v, cmap="viridis")
    assert rgb[0, 0].tolist() == [68, 1, 84] and rgb[0, 1].tolist() == [253, 231, 37]
    assert rgb[0, 2].tolist() == [228, 231, 235]
    assert svg.colormap(v, cmap="gray")[0, :2, 0].tolist() == [0, 255]


def test_the_report_draws_without_matplotlib():
    code = ("import sys\nfrom measure.report import page as R\n"
            "r, i = R.example_report(seed=0, n_params=3)\n"
            "html = R.render_report(r, i)\n"
            "print(html.count('<figure'), 'matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.stdout.split() == ["9", "False"], out.stderr[-2000:]


def test_a_report_figure_is_the_same_bytes_for_the_same_number():
    rng = np.random.default_rng(4)
    s = rng.normal(size=(2000, 3))
    a = F.draw_numbered(3, F.corner_figure, (s, ["a", "b", "c"]), {"truths": [0, 0, None]})
    b = F.draw_numbered(3, F.corner_figure, (s, ["a", "b", "c"]), {"truths": [0, 0, None]})
    c = F.draw_numbered(4, F.corner_figure, (s, ["a", "b", "c"]), {"truths": [0, 0, None]})
    assert a == b and a != c and a.replace('"f3001-', '"f4001-').replace(
        "#f3001-", "#f4001-") == c
    # six panels of the lower triangle, each clipped, filled 1σ/2σ contours in the pairs
    assert a.count('<g class="axes">') == 6 and a.count("<clipPath") == 6
    assert a.count('fill-rule="evenodd"') == 2 * 3
