"""The entrance pupil measured, not assumed (issue 18), against the renderer's own truth.

The renderer (measure.synth) traces every ray from the offset pupil to the rim cylinder and
writes the closed-form field angle of every edge (``edge_truth``): both are independent of
``measure.mapping.forward``. Flipping the sign of the offset in ``signed_theta`` fails
``test_field_angles_match_the_renderers_closed_form`` and the rendered fits below.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pupil_support import errors, fit_unknown_offset, rendered_sets

from measure.mapping.forward import signed_theta
from measure.mapping.posterior import IMAGE_SYSTEMATIC, RigPriors, fit_mapping

PANS = (-30.0, 0.0, 30.0)
TOL_ALPHA = 0.002       # issue 18
TOL_F_REL = 2e-3        # 0.2 %
TOL_D_MM = 1.0


@pytest.mark.parametrize("d_mm", [-15.0, 7.0, 15.0])
def test_field_angles_match_the_renderers_closed_form(d_mm):
    from measure import synth

    lens = synth.Lens(f_mm=7.0, alpha=0.46, field_stop_deg=95.0)
    scene = synth.Scene(pupil_offset_mm=d_mm, phase_deg=0.7)
    t = synth.edge_truth(lens, synth.D1_CAMERA, scene, pan_deg=20.0)
    phi = np.radians(t["phi_deg"].to_numpy())
    th = signed_theta(phi, scene.radius_m * 1000.0, d_mm)
    np.testing.assert_allclose(np.abs(th), np.radians(t["theta_deg"].to_numpy()), atol=1e-12)


@pytest.fixture(scope="module")
def panned():
    """Three rendered pictures panned −30°, 0°, +30°; the pupil 12 mm ahead, not in the
    manifest."""
    sets, ext, (lens, cam, scene) = rendered_sets(pupil_mm=12.0, pans_deg=PANS, seed=4)
    return sets, ext, lens, cam, scene


def test_three_pans_measure_an_offset_the_manifest_omits(panned):
    sets, ext, lens, cam, scene = panned
    post = fit_unknown_offset(sets, ext, PANS, cam, seed=4)
    e = errors(post, lens, scene)
    assert abs(e["alpha"]["err"]) <= TOL_ALPHA
    assert abs(e["focal_length_mm"]["err"]) / lens.f_mm <= TOL_F_REL
    assert abs(e["pupil_offset_mm"]["err"]) <= TOL_D_MM
    assert all(v["covers"] for v in e.values()), e
    assert e["pupil_offset_mm"]["width"] < 2 * TOL_D_MM
    d = post.block["pupil_offset_mm"]
    assert set(d) == {"value", "ci68", "ci95"} and d["ci95"][0] < d["ci68"][0]
    assert post.block["square_scale"] is not None           # three known pans measure it
    assert {r["source"] for r in post.block["budget"]} >= {"pupil offset", "tape print scale",
                                                           "table diameter"}
    assert not any("pupil offset is not in the manifest" in n for n in post.notes)


def test_the_offset_taken_as_zero_is_wrong_and_confident(panned):
    """The defect of issue 18: an offset the manifest omits, taken as exact 0."""
    sets, _ext, lens, cam, _scene = panned
    post = fit_mapping(sets, pixel_pitch_mm=cam.pixel_pitch_mm, table_radius_mm=525.0,
                       square_deg=2.0, rotations_deg=list(PANS), seed=4,
                       systematic=IMAGE_SYSTEMATIC)
    a = post.block["alpha"]
    assert not a["ci95"][0] <= lens.alpha <= a["ci95"][1]
    assert abs(a["value"] - lens.alpha) > 5 * (a["ci95"][1] - a["ci95"][0])


def test_the_given_offset_with_its_tolerance_is_a_prior(panned):
    sets, _ext, lens, cam, _scene = panned
    # a manifest that states 12 ± 0.05 mm: the posterior stays there, α and f as accurate
    post = fit_mapping(sets, pixel_pitch_mm=cam.pixel_pitch_mm, table_radius_mm=525.0,
                       square_deg=2.0, pupil_offset_mm=12.0, rotations_deg=list(PANS), seed=4,
                       rig=RigPriors(pupil_offset_sd_mm=0.05))
    d = post.block["pupil_offset_mm"]
    assert abs(d["value"] - 12.0) < 0.1 and d["ci95"][1] - d["ci95"][0] < 0.25
    assert abs(post.block["alpha"]["value"] - lens.alpha) <= TOL_ALPHA


def test_one_unpanned_picture_offset_unknown_is_wide_and_honest():
    sets, ext, (lens, cam, scene) = rendered_sets(pupil_mm=9.0, pans_deg=(0.0,), seed=5)
    post = fit_unknown_offset(sets, ext, (0.0,), cam, seed=5)
    e = errors(post, lens, scene)
    assert e["alpha"]["covers"] and e["focal_length_mm"]["covers"], e
    given = fit_mapping(sets, pixel_pitch_mm=cam.pixel_pitch_mm, table_radius_mm=525.0,
                        square_deg=2.0, pupil_offset_mm=9.0, rotations_deg=[0.0], seed=5,
                        systematic=IMAGE_SYSTEMATIC)
    w_given = np.diff(given.block["alpha"]["ci95"])[0]
    assert e["alpha"]["width"] > 2 * w_given                 # marginalised: wider
    note = [n for n in post.notes if "pupil offset is not in the manifest" in n]
    assert note and "panned" in note[0] and "rotation_deg" in note[0]
    assert post.block["square_scale"]["ci95"][1] > 0.004    # the prior alone bounds it


def test_exact_rig_gives_the_v1_numbers():
    from measure.mapping.posterior import synthetic_edge_sets

    sets = synthetic_edge_sets(f_mm=7.96, alpha=0.46, pixel_pitch_mm=0.0118, pans_deg=(0.0, 25.0),
                               pupil_offset_mm=6.0, seed=2)
    kw = dict(pixel_pitch_mm=0.0118, table_radius_mm=525.0, square_deg=2.0,
              pupil_offset_mm=6.0, rotations_deg=[0.0, 25.0], seed=2)
    a, b = fit_mapping(sets, **kw).block, fit_mapping(sets, **kw, rig=RigPriors()).block
    for key in ("alpha", "focal_length_mm", "c_mm", "compression_90", "noise_scale"):
        assert a[key] == b[key]
    assert a["pupil_offset_mm"] == {"value": 6.0, "ci68": [6.0, 6.0], "ci95": [6.0, 6.0]}
    assert a["square_scale"] is None and a["budget"] == []


def test_the_squares_scale_is_measured_by_known_pans():
    from measure.mapping.posterior import synthetic_edge_sets

    # the tape's squares 0.4 % larger than the protocol's 2°
    sets = synthetic_edge_sets(f_mm=7.96, alpha=0.3, pixel_pitch_mm=0.0118, square_deg=2.008,
                               pans_deg=PANS, pupil_offset_mm=5.0, max_theta_deg=95, seed=3)
    post = fit_mapping(sets, pixel_pitch_mm=0.0118, table_radius_mm=525.0, square_deg=2.0,
                       rotations_deg=list(PANS), seed=3,
                       rig=RigPriors(pupil_offset_sd_mm=20.0, tape_scale_sd=0.003,
                                     pupil_offset_given=False))
    s = post.block["square_scale"]
    assert s["ci95"][0] <= 0.004 <= s["ci95"][1] and s["ci95"][1] - s["ci95"][0] < 5e-4
    assert abs(post.block["alpha"]["value"] - 0.3) <= TOL_ALPHA
    assert abs(post.block["pupil_offset_mm"]["value"] - 5.0) <= 0.3


def test_tilt_is_second_order():
    from measure.mapping.rig import tilt_effect

    th = np.radians(np.arange(-94.0, 95.0, 2.0))
    one = [abs(x) for x in tilt_effect(th, np.zeros(th.size, int), np.full(th.size, 0.02),
                                       600.0, 0.46, 0.5)]
    two = [abs(x) for x in tilt_effect(th, np.zeros(th.size, int), np.full(th.size, 0.02),
                                       600.0, 0.46, 1.0)]
    assert max(one) < 1e-4
    assert two[1] == pytest.approx(4 * one[1], rel=0.05)      # ∝ τ²
    assert math.isfinite(two[0])
