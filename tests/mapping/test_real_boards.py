"""Planar boards on real fisheye photographs (../shared/real/fisheye-ocamcalib): detection,
and the whole measurement against OpenCV's fisheye calibration (held-out, per view)."""

from __future__ import annotations

import numpy as np
import pytest

from measure.mapping.board import BoardTarget, detect_board, measure_boards
from measure.mapping.board.opencv_compare import ocamcalib_residuals, read_ocamcalib

pytestmark = pytest.mark.real

# (glob, inner corners, OpenCV fisheye held-out rms on its own (SB) corners, corners > 3 px
# in that fit): ../shared/research/planar-board-anchor.md
SETS = {"Fisheye2": ("Fisheye2_*.jpg", (8, 6), 0.395, 2),
        "Fisheye190deg": ("Fisheye190deg*.jpg", (7, 6), 1.37, 16)}
DUPLICATE = "Fisheye2_16.jpg"          # a byte copy of Fisheye2_1.jpg: it would leak into LOO


def _views(real_dir, pattern):
    import cv2

    files = [f for f in sorted((real_dir / "fisheye-ocamcalib").glob(pattern))
             if f.name != DUPLICATE]
    if not files:
        pytest.skip(f"no {pattern} in {real_dir}")
    return [(f.name, cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)) for f in files]


@pytest.mark.parametrize("name", sorted(SETS))
def test_every_real_board_is_found(real_dir, name):
    pattern, size, _, _ = SETS[name]
    target = BoardTarget("chessboard", size, 30.0)
    views = _views(real_dir, pattern)
    for view, img in views:
        det = detect_board(img, target, name=view)
        assert det is not None, f"{view}: board not found"
        assert det.corners_px.shape == (size[0] * size[1], 2)


@pytest.mark.slow
@pytest.mark.timeout(2400)
@pytest.mark.parametrize("name", sorted(SETS))
def test_real_boards_beat_opencv_held_out(real_dir, name):
    """Ours (refined corners, α model + radial terms chosen by held-out error) against
    OpenCV fisheye: below its held-out rms on its own corners, with fewer corners > 3 px;
    and no worse than OpenCV on our corners by more than 10 %."""
    pattern, size, opencv_heldout_px, opencv_large = SETS[name]
    bm = measure_boards(_views(real_dir, pattern), BoardTarget("chessboard", size, 30.0),
                        pixel_pitch_mm=0.006, sampler={"min_tau_multiple": 30})
    b = bm.block["board"]
    assert b["heldout_rms_px"] < opencv_heldout_px
    assert b["opencv_fisheye"]["status"] == "ok"
    assert b["heldout_rms_px"] < 1.1 * b["opencv_fisheye"]["heldout_rms_px"]
    res = np.hypot(bm.table["heldout_x_px"], bm.table["heldout_y_px"])
    assert int((res > 3.0).sum()) < opencv_large
    a = bm.block["alpha"]
    assert a["ci95"][0] < a["value"] < a["ci95"][1]
    assert b["views_used"] == len(_views(real_dir, pattern))
    calib = real_dir / "fisheye-ocamcalib" / "calib_results.txt"
    if name == "Fisheye2" and calib.is_file():
        # the OCamCalib file, its poses fitted on our corners (0.483 px on SB corners)
        ocam = ocamcalib_residuals(read_ocamcalib(calib), _data(bm), bm.fit.poses)
        assert b["heldout_rms_px"] < np.sqrt(np.mean(np.sum(ocam ** 2, axis=1)))


def _data(bm):
    from measure.mapping.board.fit import BoardData

    t = bm.table
    order = {v: i for i, v in enumerate(dict.fromkeys(t["view"]))}
    view = t["view"].map(order).to_numpy()
    j, i = np.divmod(t["corner"].to_numpy(), 8)
    obj = np.c_[i * 30.0, j * 30.0, np.zeros(len(t))]
    return BoardData(t[["x_px", "y_px"]].to_numpy(), t["sigma_px"].to_numpy(), obj, view,
                     len(order), (748, 480))
