"""The pupil's walk with field angle (issue 18): kept where the edges support it.

The renderer (measure.synth) traces each ray at field angle θ from d + w·(1 − cos θ) ahead
of the table's centre (``Scene.pupil_walk_mm``): its rays, not ``measure.mapping.forward``,
are the truth of the field-angle test and of the rendered fits. Dropping the walk from
``signed_theta`` (or its sign) fails the first test and the rendered fit that keeps it.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pupil_support import errors, fit_unknown_offset, rendered_sets

from measure.mapping.forward import signed_theta
from measure.mapping.posterior import RigPriors, fit_mapping, synthetic_edge_sets
from measure.mapping.start import _typeb_log_bayes
from measure.results import dumps_json

PANS = (-30.0, 0.0, 30.0)
RIG = RigPriors(pupil_offset_sd_mm=20.0, tape_scale_sd=0.003, pupil_offset_given=False)


@pytest.mark.parametrize(("d_mm", "w_mm"), [(-12.0, 10.0), (6.0, 4.0), (3.0, -6.0)])
def test_walk_field_angles_match_the_renderers_rays(d_mm, w_mm):
    from measure import synth

    scene = synth.Scene(pupil_offset_mm=d_mm, pupil_walk_mm=w_mm)
    theta = np.radians(np.linspace(-100.0, 100.0, 81))
    psi, z_mm = synth.scene.rim_hit(scene, np.cos(theta), np.sin(theta), np.zeros_like(theta),
                                    0.0)
    assert np.all(np.abs(z_mm) < 1e-9)                           # the tape's mid-line
    got = signed_theta(psi, scene.radius_m * 1000.0, d_mm, w_mm)
    np.testing.assert_allclose(got, theta, atol=1e-9)
    assert np.max(np.abs(signed_theta(psi, scene.radius_m * 1000.0, d_mm) - theta)) > 1e-3


def _fit(walk_mm: float, seed: int, **kw):
    sets = synthetic_edge_sets(f_mm=7.0, alpha=0.46, pixel_pitch_mm=0.0236, pans_deg=PANS,
                               pupil_offset_mm=6.0, pupil_walk_mm=walk_mm, noise_px=0.01,
                               max_theta_deg=94, seed=seed)
    return fit_mapping(sets, pixel_pitch_mm=0.0236, table_radius_mm=525.0, square_deg=2.0,
                       rotations_deg=list(PANS), seed=seed, rig=RIG, **kw)


def test_model_edges_with_a_walk_keep_it_and_recover_it():
    b = _fit(8.0, 1).block
    sel, w = b["pupil_walk_selected"], b["pupil_walk_mm"]
    assert sel["kept"] and sel["considered"] and sel["criterion"] == "laplace_evidence"
    assert sel["log_bayes_factor"] > 10 and sel["log_bayes_factor_typeb"] > 10
    assert set(w) == {"value", "ci68", "ci95"} and w["ci95"][0] <= 8.0 <= w["ci95"][1]
    assert w["ci95"][1] - w["ci95"][0] < 1.5
    assert b["pupil_offset_mm"]["ci95"][0] <= 6.0 <= b["pupil_offset_mm"]["ci95"][1]
    assert b["alpha"]["ci95"][0] <= 0.46 <= b["alpha"]["ci95"][1]
    assert "pupil walk with field angle" in {r["source"] for r in b["budget"]}
    json.loads(dumps_json(b))                          # every number finite, serialisable


def test_model_edges_without_a_walk_do_not_keep_it():
    post = _fit(0.0, 2)
    b = post.block
    sel = b["pupil_walk_selected"]
    assert sel["considered"] and not sel["kept"] and sel["log_bayes_factor_typeb"] < 0
    assert b["pupil_walk_mm"] is None and "pupil_walk_mm" not in post.param_names
    assert abs(b["alpha"]["value"] - 0.46) < 5e-4
    assert "pupil walk with field angle" not in {r["source"] for r in b["budget"]}
    forced = _fit(0.0, 2, pupil_walk="on").block          # kept by force: it holds 0, wider
    assert forced["pupil_walk_mm"]["ci95"][0] <= 0.0 <= forced["pupil_walk_mm"]["ci95"][1]
    assert np.diff(forced["pupil_offset_mm"]["ci95"])[0] > np.diff(b["pupil_offset_mm"]["ci95"])[0]


def test_the_walk_is_not_considered_without_two_pans_or_a_sampled_offset():
    sets = synthetic_edge_sets(f_mm=7.0, alpha=0.46, pixel_pitch_mm=0.0236, pans_deg=(0.0,),
                               pupil_offset_mm=6.0, pupil_walk_mm=8.0, seed=3)
    kw = dict(pixel_pitch_mm=0.0236, table_radius_mm=525.0, square_deg=2.0, seed=3)
    one = fit_mapping(sets, rotations_deg=[0.0], rig=RIG, **kw).block["pupil_walk_selected"]
    assert not one["considered"] and "two known pans" in one["reason"]
    exact = fit_mapping(sets, rotations_deg=[0.0], pupil_offset_mm=6.0, **kw).block
    assert not exact["pupil_walk_selected"]["considered"] and exact["pupil_walk_mm"] is None
    with pytest.raises(Exception, match="pupil_walk"):
        fit_mapping(sets, rotations_deg=[0.0], rig=RIG, pupil_walk="maybe", **kw)


def test_typeb_evidence_is_the_savage_dickey_ratio():
    # u = 0, a walk seen at 0: the Occam factor ln(s/σ) (s the posterior sd)
    assert _typeb_log_bayes(0.0, 0.5, 5.0, 0.0) == pytest.approx(math.log(0.5 / 5.0), abs=0.01)
    # a 2-mm estimate: decisive at its stated 0.3 mm, not with a 0.75 mm Type-B term
    assert _typeb_log_bayes(2.0, 0.3, 5.0, 0.0) > 15
    assert _typeb_log_bayes(1.2, 0.3, 5.0, 0.75) < 0 < _typeb_log_bayes(2.5, 0.3, 5.0, 0.75)


@pytest.fixture(scope="module")
def walked():
    """Three rendered pictures, the pupil 5 mm ahead walking 10 mm, neither in the manifest."""
    return rendered_sets(pupil_mm=5.0, pans_deg=PANS, seed=6, pupil_walk_mm=10.0)


@pytest.mark.slow
def test_a_rendered_walk_is_kept_and_its_interval_holds(walked):
    sets, ext, (lens, cam, scene) = walked
    post = fit_unknown_offset(sets, ext, PANS, cam, seed=6)
    b = post.block
    assert b["pupil_walk_selected"]["kept"]
    w = b["pupil_walk_mm"]
    assert w["ci95"][0] <= scene.pupil_walk_mm <= w["ci95"][1], w
    e = errors(post, lens, scene)
    assert all(v["covers"] for v in e.values()), e


@pytest.mark.slow
def test_a_rendered_pupil_that_does_not_walk_keeps_no_walk():
    sets, ext, (lens, cam, scene) = rendered_sets(pupil_mm=5.0, pans_deg=PANS, seed=6)
    post = fit_unknown_offset(sets, ext, PANS, cam, seed=6)
    sel = post.block["pupil_walk_selected"]
    assert sel["considered"] and not sel["kept"], sel
    e = errors(post, lens, scene)
    assert abs(e["alpha"]["err"]) <= 2e-3 and abs(e["pupil_offset_mm"]["err"]) <= 1.0
    assert abs(e["focal_length_mm"]["err"]) / lens.f_mm <= 2e-3
