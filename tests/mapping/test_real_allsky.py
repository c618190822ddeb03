"""The real all-sky camera of ../shared/real/allsky-kho: 20 hand-identified stars.

Sony A7S (8.4 µm pixels, 2832×2832 frame) with a circular fisheye at the Kjell Henriksen
Observatory. The source (UNISvalbard/KHO-starcalibration, Matlab/starcalibration.m) fits
the zenith-pointing equidistant model r = k·z with the zenith pixel and one rotation
(four parameters); this test sets our fit (f, α, centre, three angles, both handednesses,
robust likelihood) beside that one and prints both.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from measure.mapping.points import fit_equidistant_reference, fit_points, read_points_csv

pytestmark = pytest.mark.real

PITCH_MM = 0.0084
FRAME_PX = 2832
STARS = "allsky-kho/stars_LYR-Sony-111220_200933.csv"
# what the source's map script uses for this camera (Matlab/test_map_sony.m)
SOURCE_K_PX_PER_DEG = 16.3
SOURCE_ROT_RAD = 0.4922


@pytest.fixture(scope="module")
def kho(real_dir, tmp_path_factory):
    src = pd.read_csv(real_dir / STARS)
    # the source's pixel row/col are 1-based (MATLAB): pixel (0, 0) is ours at (1, 1)
    contract = pd.DataFrame({"name": src["star"], "x_px": src["pixel_col"] - 1.0,
                             "y_px": src["pixel_row"] - 1.0,
                             "azimuth_deg": src["azimuth_deg"],
                             "altitude_deg": src["altitude_deg"]})
    path = tmp_path_factory.mktemp("kho") / "stars.csv"
    contract.to_csv(path, index=False)
    table = read_points_csv(path)
    post = fit_points(table, pixel_pitch_mm=PITCH_MM, width_px=FRAME_PX, height_px=FRAME_PX,
                      seed=0)
    ref = fit_equidistant_reference(table, width_px=FRAME_PX, height_px=FRAME_PX)
    ref_clean = fit_equidistant_reference(table, width_px=FRAME_PX, height_px=FRAME_PX,
                                          exclude=tuple(post.block["outliers"]))
    return table, post, ref, ref_clean


def _fmt(e, scale=1.0, nd=3):
    v, (lo, hi) = e["value"] * scale, e["ci95"]
    return f"{v:.{nd}f} [{lo * scale:.{nd}f}, {hi * scale:.{nd}f}]"


def test_kho_fit_against_the_equidistant_reference(kho):
    _, post, ref, ref_clean = kho
    b = post.block
    inl = ~post.table["outlier"].to_numpy()
    f_mm = b["focal_length_mm"]
    rot_deg = (-math.degrees(np.median(post.samples[:, 4])) + 180) % 360 - 180
    rows = [
        ("model", "r = f·sin(αθ)/α, 3 angles, robust", "r = k·z, zenith-pointing, LSQ",
         "same, outliers left out"),
        ("alpha (95 %)", _fmt(b["alpha"], nd=4), "0 (fixed)", "0 (fixed)"),
        ("f px", _fmt(f_mm, 1 / PITCH_MM, 1), f"{ref.f_px:.1f}", f"{ref_clean.f_px:.1f}"),
        ("f mm", _fmt(f_mm), f"{ref.f_px * PITCH_MM:.3f}", f"{ref_clean.f_px * PITCH_MM:.3f}"),
        ("k px/deg (paraxial)", f"{f_mm['value'] / PITCH_MM * math.pi / 180:.2f}",
         f"{ref.k_px_per_deg:.2f}", f"{ref_clean.k_px_per_deg:.2f}"),
        ("centre x px", _fmt(b["centre_x_px"], nd=1), f"{ref.centre_x_px:.1f}",
         f"{ref_clean.centre_x_px:.1f}"),
        ("centre y px", _fmt(b["centre_y_px"], nd=1), f"{ref.centre_y_px:.1f}",
         f"{ref_clean.centre_y_px:.1f}"),
        ("axis tilt deg", _fmt(b["axis_tilt_deg"], nd=2), "0 (fixed)", "0 (fixed)"),
        ("rotation deg (source's sign)", f"{rot_deg:.2f}", f"{ref.rotation_deg:.2f}",
         f"{ref_clean.rotation_deg:.2f}"),
        ("mirrored", str(b["mirrored"]), "False (fixed)", "False (fixed)"),
        ("outliers", ", ".join(b["outliers"]) or "-", "(none: plain LSQ)",
         ", ".join(b["outliers"]) + " left out"),
        ("rms px", f"{b['point_residual_rms_px']:.2f} ({b['points_used']} stars)",
         f"{ref.rms_px:.2f} (20 stars)", f"{ref_clean.rms_px:.2f} ({b['points_used']} stars)"),
        ("max residual px (inliers)",
         f"{post.table['residual_px'][inl].max():.2f}",
         f"{ref.residual_px.max():.1f}", f"{ref_clean.residual_px[inl].max():.1f}"),
    ]
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    print("\nKHO Sony A7S all-sky camera, 20 hand-identified stars (2020-12-11 20:09:33 UT)")
    for r in rows:
        print("  " + " | ".join(s.ljust(w[i]) for i, s in enumerate(r)))
    print(f"  source's map script: k = {SOURCE_K_PX_PER_DEG} px/deg, rotation "
          f"{SOURCE_ROT_RAD} rad = {math.degrees(SOURCE_ROT_RAD):.2f} deg")
    print("  notes: " + "; ".join(post.notes))

    assert post.converged, post.notes
    assert b["mirrored"] is False                       # a sky chart seen from below
    assert b["outliers"] == ["Caph"]                    # ~140 px from where Caph must be
    assert b["point_residual_rms_px"] < 1.5             # hand-clicked integer pixels
    assert 0.45 < b["alpha"]["value"] < 0.56            # near equisolid (α = 0.5)
    assert b["axis_tilt_deg"]["value"] < 2.0
    # our reading of the source's model reproduces the numbers its map script uses
    assert abs(ref.k_px_per_deg / SOURCE_K_PX_PER_DEG - 1) < 0.01
    assert abs(math.radians(ref.rotation_deg) - SOURCE_ROT_RAD) < 0.01
    # ... and the equidistant model leaves residuals > 10x ours on the same stars
    assert ref_clean.rms_px > 10 * b["point_residual_rms_px"]
    assert abs(rot_deg - ref_clean.rotation_deg) < 1.0
