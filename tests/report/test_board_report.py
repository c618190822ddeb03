"""The report of a planar-board session: its numbers, the residual arrows of every view and
the held-out residual against radius for each model, drawn from the corners table."""

from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from measure.report import figures as F
from measure.report import page as R

RED = "#c0392b"


def _corners(n_views: int = 3, per_view: int = 12, *, seed: int = 0) -> pd.DataFrame:
    """A board.csv-like table: corners on a grid per view, small residuals, one outlier."""
    rng = np.random.default_rng(seed)
    rows = []
    for v in range(n_views):
        gx, gy = np.meshgrid(np.arange(4), np.arange(per_view // 4))
        x = 100 + 80 * v + 15 * gx.ravel()
        y = 120 + 20 * v + 15 * gy.ravel()
        for k in range(per_view):
            rows.append({"view": f"board/view{v + 1:02d}.png", "corner": k, "x_px": x[k],
                         "y_px": y[k], "residual_x_px": rng.normal(0, 0.03),
                         "residual_y_px": rng.normal(0, 0.03),
                         "heldout_x_px": rng.normal(0, 0.04), "heldout_y_px": rng.normal(0, 0.04),
                         "opencv_heldout_x_px": rng.normal(0, 0.05),
                         "opencv_heldout_y_px": rng.normal(0, 0.05), "outlier": False})
    t = pd.DataFrame(rows)
    t.loc[5, ["residual_x_px", "outlier"]] = [0.9, True]
    return t


BLOCK = {"focal_length_mm": {"value": 0.79, "ci68": [0.789, 0.791], "ci95": [0.788, 0.792]},
         "alpha": {"value": 0.46, "ci68": [0.459, 0.461], "ci95": [0.458, 0.462]},
         "centre_x_px": {"value": 320.0, "ci68": [319.9, 320.1], "ci95": [319.8, 320.2]},
         "centre_y_px": {"value": 240.0, "ci68": [239.9, 240.1], "ci95": [239.8, 240.2]},
         "board": {"views_used": 3, "corners_used": 35, "outliers": 1,
                   "reprojection_rms_px": 0.0412, "heldout_rms_px": 0.0537, "reach_deg": 61.5,
                   "opencv_fisheye": {"train_rms_px": 0.0398, "heldout_rms_px": 0.0711,
                                      "status": "ok"},
                   "model": "alpha", "views_skipped": ["board/view04.png"],
                   "corners": "board.csv"}}


def _panels(svg: str) -> int:
    """How many panels (axes) a figure has."""
    return svg.count('<g class="axes">')


def _arrows(svg: str) -> list[str]:
    """The bodies of the arrow groups (one per panel: one ``<path>`` per arrow)."""
    return re.findall(r'<g class="arrows">(.*?)</g>', svg, re.S)


def _markers(svg: str) -> list[int]:
    """Markers drawn by each marker path (one subpath each)."""
    return [d.count("M") for d in re.findall(r'<path class="markers" d="([^"]*)"', svg)]


def _figures(page: str) -> list[str]:
    return re.findall(r"<figure[^>]*>(<svg\b.*?</svg>)", page, re.S)


@pytest.fixture(scope="module")
def board_page():
    t = _corners()
    inputs = R.ReportInputs(board=R.BoardInputs(table=t, centre_xy_px=(320.0, 240.0)))
    return t, R.render_report({"schema": "measure.results/1", "mapping": BLOCK}, inputs)


def test_the_board_numbers_are_shown_with_their_units(board_page):
    _, page = board_page
    text = re.sub(r"<[^>]+>", " ", re.search(r'<section id="mapping">.*?</section>', page,
                                              re.S).group(0))
    for want in ("Planar board", "Board views used  3", "Corners used  35",
                 "Corners flagged as outliers  1", "board/view04.png", "ours (α model)",
                 "0.0412 px", "0.0537 px", "0.0398 px / 0.0711 px", "61.5°"):
        assert want in text, want
    assert "No edge table" not in page and "could not be drawn" not in page


def test_residual_arrows_one_panel_per_view_one_arrow_per_corner(board_page):
    t, page = board_page
    svgs = _figures(page)
    assert len(svgs) == 2
    arrows = svgs[0]
    per_view = t.groupby("view", sort=False).size().tolist()
    assert _panels(arrows) == len(per_view) == 3
    quivers = _arrows(arrows)
    assert [q.count("<path") for q in quivers] == per_view
    assert sum(q.count(RED) for q in quivers) == int(t["outlier"].sum())  # the outlier
    assert "3 views, 36 corners." in page


def test_residual_against_radius_has_every_corner_of_each_model(board_page):
    t, page = board_page
    radius = _figures(page)[1]
    dots = _markers(radius)
    # ours and OpenCV: every corner a dot, then each model's rms line over 10 bins
    assert dots.count(len(t)) == 2, dots
    assert dots.count(10) == 2, dots


def test_without_opencv_columns_only_ours_is_drawn():
    t = _corners().drop(columns=["opencv_heldout_x_px", "opencv_heldout_y_px"])
    page = R.render_report({"mapping": BLOCK}, R.ReportInputs(
        board=R.BoardInputs(table=t, centre_xy_px=(320.0, 240.0))))
    dots = _markers(_figures(page)[1])
    assert dots.count(len(t)) == 1


def test_a_board_block_without_corners_says_so():
    page = R.render_report({"mapping": BLOCK})
    assert "Planar board" in page and "No corner table was given" in page
    assert "<figure" not in page


def test_inputs_from_run_reads_a_board_mapping():
    bm = SimpleNamespace(table=_corners(), block=BLOCK, notes=("a note",))
    inputs = R.inputs_from_run(mapping=SimpleNamespace(source="board", posterior=bm))
    assert inputs.mapping is None and inputs.board.centre_xy_px == (320.0, 240.0)
    assert inputs.board.table is bm.table and inputs.board.notes == ("a note",)


def test_arrow_scale_is_a_round_number():
    res = np.full((50, 2), 0.03 / np.sqrt(2))  # 0.03 px long each
    k = F.board_arrow_scale(res, 100.0)         # 8 px wanted: 266.7 → 200
    assert k == 200.0
    assert F.board_arrow_scale(np.zeros((3, 2)), 100.0) == 1.0


@pytest.mark.slow
def test_a_rendered_board_session_report(tmp_path):
    """measure run of a rendered board session: the report's figures reflect board.csv."""
    from measure import pipeline
    from measure.synth.boards import BoardRig, make_board_session

    rig = BoardRig(f_px=78.0, alpha=0.5, centre_px=(159.3, 120.6), size_px=(320, 240),
                   inner_corners=(6, 4), supersample=1, noise=0.0)
    session = make_board_session(tmp_path / "s", rig, n_views=4, seed=2)
    res = pipeline.run(session, out=tmp_path / "out")
    assert res.exit_code == 0, res.error_line
    t = pd.read_csv(tmp_path / "out" / "board.csv")
    page = (tmp_path / "out" / "report.html").read_text(encoding="utf-8")
    svgs = _figures(page)
    assert len(svgs) == 2
    per_view = t.groupby("view", sort=False).size().tolist()
    assert len(per_view) == res.results["mapping"]["board"]["views_used"]
    assert [q.count("<path") for q in _arrows(svgs[0])] == per_view
    assert _markers(svgs[1]).count(len(t)) == 2
    held = res.results["mapping"]["board"]["heldout_rms_px"]
    assert f"{held:.3g} px" in page
