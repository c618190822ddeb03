"""The image-circle finder on real fisheye photographs (../shared/real/fisheye-ocamcalib)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from measure.ingest.decode import read_image
from measure.mapping.geometry import find_image_circle

pytestmark = pytest.mark.real

OCAM_CENTRE_XY = (385.78, 241.02)   # calib_results.txt: row 241.02, column 385.78 (0-based)
EACH_TOL_PX = 5.0                   # each Fisheye2 picture: circle centre vs OCamCalib
MEDIAN_TOL_PX = 2.0                 # their median (the rim is not a perfect circle: OCamCalib's
                                    # affine terms c, d, e are 0.1-4 % off the identity)
SPREAD_TOL_PX = 6.0                 # one lens, one camera: centres agree to this


def _circles(real_dir, pattern):
    files = sorted((real_dir / "fisheye-ocamcalib").glob(pattern))
    if not files:
        pytest.skip(f"no {pattern} in {real_dir}")
    out = []
    for f in files:
        pl = read_image(f, channels=("green",)).planes["green"]
        out.append((f.name, *find_image_circle(pl), pl.data.shape))
    return out


def test_circle_centre_matches_ocamcalib(real_dir):
    res = _circles(real_dir, "Fisheye2_*.jpg")
    d = []
    for name, cx, cy, r, cut, shape in res:
        assert shape == (480, 748), name
        assert np.isfinite(cx) and np.isfinite(r), f"{name}: no circle"
        assert cut, f"{name}: the frame cuts the circle top and bottom"
        assert 270 < r < 310, f"{name}: radius {r:.1f}"
        d.append(math.hypot(cx - OCAM_CENTRE_XY[0], cy - OCAM_CENTRE_XY[1]))
        assert d[-1] < EACH_TOL_PX, f"{name}: centre ({cx:.2f}, {cy:.2f}) is {d[-1]:.2f} px off"
    cx = np.median([c[1] for c in res])
    cy = np.median([c[2] for c in res])
    assert math.hypot(cx - OCAM_CENTRE_XY[0], cy - OCAM_CENTRE_XY[1]) < MEDIAN_TOL_PX


def test_circle_of_the_190_degree_lens_is_consistent(real_dir):
    res = _circles(real_dir, "Fisheye190deg*.jpg")
    cxs = np.array([c[1] for c in res])
    cys = np.array([c[2] for c in res])
    rs = np.array([c[3] for c in res])
    assert np.all(np.isfinite(rs))
    assert all(c[4] for c in res)
    assert np.all(np.abs(cxs - np.median(cxs)) < SPREAD_TOL_PX)
    assert np.all(np.abs(cys - np.median(cys)) < SPREAD_TOL_PX)
    assert np.all(np.abs(rs - np.median(rs)) < SPREAD_TOL_PX)
    assert 250 < np.median(rs) < 330
