"""[target] + [[board]] sessions: the manifest, the errors, and a rendered session run
end to end (detection, a skipped view, the results.json block)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from measure.errors import ManifestError
from measure.mapping.board import (
    BoardError,
    BoardTarget,
    TargetMismatch,
    detect_board,
    measure_boards,
)
from measure.session import load_session
from measure.synth.boards import BoardRig, board_poses, make_board_session, render_board_view

HEAD = """schema = 1
protocol = "kumler-bauer-2000"
[camera]
pixel_pitch_mm = 0.005
"""
TARGET = """[target]
kind = "chessboard"
inner_corners = [8, 6]
square_mm = 30.0
"""
SMALL = BoardRig(f_px=78.0, alpha=0.5, centre_px=(159.3, 120.6), size_px=(320, 240),
                 inner_corners=(6, 4), square_mm=30.0, supersample=2, noise=0.0)


def _session(tmp_path, text, files=("b1.png",)):
    for f in files:
        (tmp_path / f).write_bytes(b"\x89PNG")
    (tmp_path / "session.toml").write_text(text)
    return tmp_path


def test_target_and_board_are_read(tmp_path):
    s = load_session(_session(tmp_path, HEAD + TARGET + '[[board]]\nfile = "b1.png"\n'))
    assert s.target.kind == "chessboard" and s.target.inner_corners == (8, 6)
    assert s.target.square_mm == 30.0 and len(s.board) == 1 and s.board[0].file == "b1.png"


@pytest.mark.parametrize(("text", "match"), [
    (HEAD + '[[board]]\nfile = "b1.png"\n', r"\[\[board\]\] pictures need a \[target\]"),
    (HEAD + TARGET.replace("[8, 6]", "[8]") + '[[board]]\nfile = "b1.png"\n',
     r"target\.inner_corners must be two integers"),
    (HEAD + TARGET.replace('"chessboard"', '"circles"'), r"target\.kind must be one of"),
    (HEAD + TARGET.replace('"chessboard"', '"charuco"'), r"target\.dictionary is missing"),
    (HEAD + TARGET + '[[boards]]\nfile = "b1.png"\n',
     r"unknown table \[\[boards\]\] \(did you mean \[\[board\]\]\?\)"),
    (HEAD + TARGET + '[[board]]\nfile = "missing.png"\n', r"\[\[board\]\] #1 .*not found"),
])
def test_bad_board_manifests_fail_with_one_line(tmp_path, text, match):
    with pytest.raises(ManifestError, match=match):
        load_session(_session(tmp_path, text))


def test_a_misspelt_key_gets_a_suggestion(tmp_path):
    s = load_session(_session(tmp_path, HEAD + TARGET.replace("square_mm", "square_mn")
                              + "square_mm = 30.0\n"))
    assert any("square_mn in [target] ignored (did you mean square_mm" in n for n in s.notes)


@pytest.fixture(scope="module")
def small_views():
    rng = np.random.default_rng(5)
    poses = board_poses(SMALL, 4, rng=rng, theta_range_deg=(0.0, 55.0))
    return [(f"v{k}.png", render_board_view(SMALL, p, rng=rng)) for k, p in enumerate(poses)]


def test_rendered_board_is_found_and_a_wrong_target_is_named(small_views):
    target = BoardTarget("chessboard", (6, 4), 30.0)
    det = detect_board(small_views[0][1], target, name="v0")
    assert det is not None and det.corners_px.shape == (24, 2)
    wrong = BoardTarget("chessboard", (7, 4), 30.0)
    with pytest.raises(TargetMismatch, match=r"\[7, 4\] contradicts the board in v\d.png, "
                                             r"which has 6 x 4 inner corners"):
        measure_boards(small_views, wrong, pixel_pitch_mm=0.005)


def test_too_few_views_and_a_view_without_board(small_views):
    target = BoardTarget("chessboard", (6, 4), 30.0)
    blank = ("blank.png", np.full((240, 320), 90, np.uint8))
    with pytest.raises(BoardError, match=r"too few board views: 2 of 3 .*not found in blank"):
        measure_boards([*small_views[:2], blank], target, pixel_pitch_mm=0.005)
    bm = measure_boards([*small_views, blank], target, pixel_pitch_mm=0.005,
                        radial_terms=(0,), compare_opencv=False,
                        sampler={"min_tau_multiple": 10, "max_steps": 400, "n_burn": 100})
    assert bm.views_skipped == ("blank.png",)
    assert "board not found in blank.png: view skipped" in bm.notes
    b = bm.block["board"]
    assert b["views_used"] == 4 and b["corners_used"] + b["outliers"] == 96
    assert abs(bm.block["alpha"]["value"] - SMALL.alpha) < 0.06   # 4 small views: a smoke check
    assert b["opencv_fisheye"]["status"].startswith("skipped")


def test_synth_board_session_loads(tmp_path):
    rig = BoardRig(f_px=78.0, alpha=0.5, centre_px=(159.3, 120.6), size_px=(320, 240),
                   inner_corners=(6, 4), supersample=1, noise=0.0)
    out = make_board_session(tmp_path / "s", rig, n_views=3, seed=2)
    s = load_session(out)
    truth = json.loads((out / "truth.json").read_text())
    assert len(s.board) == 3 and s.target.inner_corners == (6, 4)
    assert truth["alpha"] == 0.5 and len(truth["views"][0]["corners_px"]) == 24


def test_a_rendered_charuco_board_is_found_partially():
    rig = BoardRig(f_px=150.0, alpha=0.5, kind="charuco", inner_corners=(6, 4),
                   square_mm=40.0, marker_mm=30.0, dictionary="DICT_4X4_50", supersample=2,
                   noise=0.0)
    rng = np.random.default_rng(3)
    pose = board_poses(rig, 1, rng=rng, theta_range_deg=(0.0, 40.0),
                       distance_boards=(0.8, 1.2))[0]
    target = BoardTarget("charuco", (6, 4), 40.0, dictionary="DICT_4X4_50", marker_mm=30.0)
    det = detect_board(render_board_view(rig, pose), target, name="c")
    assert det is not None and len(det.ids) >= 8
    from measure.synth.boards import _corner_pixels

    truth, _ = _corner_pixels(rig, pose)
    err = np.hypot(*(det.corners_px - truth[det.ids]).T)
    assert np.sqrt(np.mean(err ** 2)) < 0.5
