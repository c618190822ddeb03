"""Rendered board sessions through the whole board measurement: accuracy against the
renderer's truth, and a 200° lens whose views reach past 90° (where OpenCV's fisheye model
cannot go)."""

from __future__ import annotations

import json

import cv2
import pytest

from measure.mapping.board import BoardTarget, measure_boards
from measure.synth.boards import BoardRig, make_board_session

ALPHA_TOL = 0.002
F_RTOL = 0.001


def _measure(tmp_path, rig, **kw):
    out = make_board_session(tmp_path / "s", rig, n_views=8, seed=1, **kw)
    truth = json.loads((out / "truth.json").read_text())
    views = [(v["file"], cv2.imread(str(out / v["file"]), cv2.IMREAD_GRAYSCALE))
             for v in truth["views"]]
    bm = measure_boards(views, BoardTarget("chessboard", rig.inner_corners, rig.square_mm),
                        pixel_pitch_mm=0.005, radial_terms=(0, 1),
                        sampler={"min_tau_multiple": 20, "max_steps": 2000})
    return bm, truth


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_rendered_boards_give_alpha_and_f(tmp_path):
    rig = BoardRig(f_px=150.0, alpha=0.5, stop_deg=92.0)
    bm, truth = _measure(tmp_path, rig)
    b = bm.block
    assert abs(b["alpha"]["value"] - rig.alpha) < ALPHA_TOL
    assert abs(b["focal_length_mm"]["value"] / truth["f_mm"] - 1) < F_RTOL
    assert b["board"]["heldout_rms_px"] < 0.15


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_a_200_degree_lens_is_measured_past_90_degrees(tmp_path):
    rig = BoardRig(f_px=95.0, alpha=0.35, stop_deg=100.0)
    bm, truth = _measure(tmp_path, rig, beyond_90=True)
    assert truth["reach_deg"] > 90.0
    b = bm.block
    assert b["board"]["reach_deg"] > 90.0
    assert abs(b["alpha"]["value"] - rig.alpha) < ALPHA_TOL
    assert abs(b["focal_length_mm"]["value"] / truth["f_mm"] - 1) < F_RTOL
    oc = b["board"]["opencv_fisheye"]
    # OpenCV either fails outright or cannot hold the views beyond 90°
    assert oc["status"] != "ok" or oc["heldout_rms_px"] > 5 * b["board"]["heldout_rms_px"]
