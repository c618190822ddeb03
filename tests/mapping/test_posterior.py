"""Tests of measure.fit: edge indexing and the mapping posterior, on edge lists with truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from measure.errors import ManifestError, MeasureError, NotConverged, StageError
from measure.mapping.posterior import IMAGE_SYSTEMATIC as FIT_IMAGE_SYSTEMATIC
from measure.mapping.posterior import (
    MappingPosterior,
    SyntheticEdgeSet,
    edge_positions_px,
    fit_mapping,
    index_edges,
    lateral_color,
    synthetic_edge_sets,
)
from measure.model import radius
from measure.results import dumps_json

PITCH_MM = 0.0118
R_MM = 525.0
SQUARE_DEG = 2.0
F_MM = 7.96
GEOM = dict(pixel_pitch_mm=PITCH_MM, table_radius_mm=R_MM, square_deg=SQUARE_DEG)

TOL_ALPHA = 0.002            # issue 4
TOL_F_REL = 1e-3             # f within 0.1 %
TOL_COMPRESSION = 0.003      # 0.3 points of the square compression at 90°
EDGE_COLUMNS = ["k", "azimuth_deg", "theta_deg", "r_px", "sigma_px", "residual_px", "used",
                "image", "channel", "s_px"]


def _true_k(es, *, alpha, phi0_deg, pan_deg=0.0, centre_s_px, f_mm=F_MM, d_mm=0.0):
    """k of every edge of a synthetic set (nearest true position)."""
    k = np.arange(-120, 121)
    s = edge_positions_px(k, phase_rad=math.radians(phi0_deg - pan_deg), f_px=f_mm / PITCH_MM,
                          alpha=alpha, s_c_px=centre_s_px, square_rad=math.radians(SQUARE_DEG),
                          table_radius_mm=R_MM, pupil_offset_mm=d_mm)
    ok = np.isfinite(s)
    k, s = k[ok], s[ok]
    return k[np.argmin(np.abs(es.s_px[:, None] - s[None, :]), axis=1)]


def _compression_truth(alpha):
    sq = math.radians(SQUARE_DEG)
    return (radius(math.pi / 2, 1, alpha) - radius(math.pi / 2 - sq, 1, alpha)) / (
        radius(sq / 2, 1, alpha) - radius(-sq / 2, 1, alpha))


def _covers(est, truth):
    return est["ci95"][0] <= truth <= est["ci95"][1]


@pytest.fixture(scope="module", params=[-0.3, 0.46, 0.7])
def one_image(request):
    alpha = request.param
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=alpha, pixel_pitch_mm=PITCH_MM, noise_px=0.02,
                               centre_s_px=[2.7], phi0_deg=0.37, max_theta_deg=96, seed=11)
    return alpha, sets, fit_mapping(sets, **GEOM, seed=1)


def test_accuracy_one_image(one_image):
    alpha, _sets, post = one_image
    b = post.block
    assert abs(b["alpha"]["value"] - alpha) <= TOL_ALPHA
    assert abs(b["focal_length_mm"]["value"] / F_MM - 1) <= TOL_F_REL
    comp = b["compression_90"]["square"]["value"]
    assert abs(comp - _compression_truth(alpha)) <= TOL_COMPRESSION
    assert _covers(b["alpha"], alpha) and _covers(b["focal_length_mm"], F_MM)
    assert post.converged and post.n_steps >= 50 * post.tau
    assert post.cameras[0].centre_x_px == pytest.approx(1000.0 + 2.7, abs=0.5)


def test_block_matches_contract(one_image):
    alpha, sets, post = one_image
    b = post.block
    for key in ("focal_length_mm", "alpha", "c_mm", "compression_90", "edges_used",
                "edge_residual_rms_px", "edges", "lateral_color_mm", "converged", "tau"):
        assert key in b
    assert b["edges"] == "edges.csv"
    assert set(b["compression_90"]) == {"square", "derivative"}
    assert set(b["lateral_color_mm"]) == {"80", "88", "90"}
    assert (b["c_mm"] is None) == (alpha <= 0)
    if alpha > 0:
        assert b["c_mm"]["value"] == pytest.approx(F_MM / alpha, rel=2e-3)
    assert b["compression_90"]["derivative"]["value"] == pytest.approx(
        math.cos(alpha * math.pi / 2) if alpha > 0 else math.cosh(alpha * math.pi / 2), abs=2e-3)
    dumps_json(b)                                        # finite, serialisable
    assert b["edges_used"] == sets[0].s_px.size
    assert 0.005 < b["edge_residual_rms_px"] < 0.04
    assert isinstance(post, MappingPosterior)
    assert post.samples.shape[1] == len(post.param_names)
    assert np.all(np.isfinite(post.samples))


def test_edges_table(one_image):
    alpha, sets, post = one_image
    e = post.edges
    assert list(e.columns) == EDGE_COLUMNS
    assert len(e) == sets[0].s_px.size and e["used"].all()
    kt = _true_k(sets[0], alpha=alpha, phi0_deg=0.37, centre_s_px=2.7)
    off = e["k"].to_numpy(int) - kt
    assert np.all(off == off[0]) and off[0] % 2 == 0      # same labels up to the naming parity
    assert np.all(np.where(e["k"].to_numpy(int) % 2 == 0, 1, -1) == sets[0].polarity)
    # field angle and azimuth of every edge
    th_true = np.abs(np.degrees(np.arctan2(np.sin(np.radians(0.37 + 2 * kt)),
                                           np.cos(np.radians(0.37 + 2 * kt)))))
    np.testing.assert_allclose(e["theta_deg"], th_true, atol=0.01)
    assert np.sqrt(np.mean(e["residual_px"] ** 2)) < 0.04


def _index(sets, **kw):
    es = sets[0]
    return index_edges(es.s_px, es.polarity, es.sigma_px, **GEOM, **kw)


@pytest.mark.parametrize("case", ["gaps", "strays", "occluded", "one_side", "offset_origin"])
def test_indexing_robust(case):
    rng = np.random.default_rng(5)
    alpha, centre = 0.46, -4.0
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=alpha, pixel_pitch_mm=PITCH_MM,
                               centre_s_px=[centre], phi0_deg=-0.6, max_theta_deg=95, seed=3)
    es = sets[0]
    kt = _true_k(es, alpha=alpha, phi0_deg=-0.6, centre_s_px=centre)
    keep = np.ones(es.s_px.size, bool)
    s, sg, pol = es.s_px.copy(), es.sigma_px.copy(), es.polarity.copy()
    n_stray = 0
    if case == "gaps":
        keep[rng.choice(s.size, 12, replace=False)] = False
    elif case == "occluded":
        keep[(s > 150) & (s < 330)] = False
    elif case == "one_side":
        keep[s > centre + 30] = False
    elif case == "offset_origin":
        s = s + 37.0                       # origin 37 px from the centre
    s, sg, pol, kt = s[keep], sg[keep], pol[keep], kt[keep]
    true_edge = np.ones(s.size, bool)
    if case == "strays":
        n_stray = 6
        s_str = rng.uniform(s.min(), s.max(), n_stray)
        s = np.concatenate([s, s_str])
        sg = np.concatenate([sg, np.full(n_stray, 0.02)])
        pol = np.concatenate([pol, rng.choice([-1, 1], n_stray)])
        true_edge = np.concatenate([true_edge, np.zeros(n_stray, bool)])
        kt = np.concatenate([kt, np.zeros(n_stray, int)])
    order = np.argsort(s)
    s, sg, pol, kt, true_edge = s[order], sg[order], pol[order], kt[order], true_edge[order]
    k, ok, _x = index_edges(s, pol, sg, **GEOM)
    assert ok[true_edge].mean() >= 0.97
    off = (k - kt)[ok & true_edge]
    assert np.all(off == off[0])
    # a stray edge may only be taken where it sits on a true slot (then the fit rejects it)
    if n_stray:
        es2 = replace(es, s_px=s, sigma_px=sg, polarity=pol, contrast=np.ones(s.size))
        post = fit_mapping([es2], **GEOM, seed=2)
        assert abs(post.block["alpha"]["value"] - alpha) <= TOL_ALPHA
        strays_used = post.edges["used"].to_numpy()[~true_edge]
        assert strays_used.sum() <= 1


def test_several_images_known_pans_share_phi0():
    pans = [0.0, 25.0, -31.0]
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.3, pixel_pitch_mm=PITCH_MM, pans_deg=pans,
                               phi0_deg=0.8, max_theta_deg=95, seed=7, noise_px=0.03)
    post = fit_mapping(sets, **GEOM, rotations_deg=pans, seed=3)
    assert "phi0_rad" in post.param_names
    assert sum(n.startswith("phase_rad") for n in post.param_names) == 0
    assert abs(post.block["alpha"]["value"] - 0.3) <= TOL_ALPHA
    assert abs(post.block["focal_length_mm"]["value"] / F_MM - 1) <= TOL_F_REL
    e = post.edges
    # one physical edge, one k, one azimuth in every image
    az = e["azimuth_deg"].to_numpy()
    k = e["k"].to_numpy(int)
    np.testing.assert_allclose(az - SQUARE_DEG * k, (az - SQUARE_DEG * k)[0], atol=1e-9)
    assert len(post.cameras) == 3 and len(post.block["images"]) == 3


def test_unknown_pans_and_pupil_offset():
    d = 12.0
    pans = [0.0, 20.0]
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=-0.2, pixel_pitch_mm=PITCH_MM, pans_deg=pans,
                               pupil_offset_mm=d, max_theta_deg=100, seed=8)
    post = fit_mapping(sets, **GEOM, pupil_offset_mm=d, rotations_deg=[None, None], seed=4)
    assert sum(n.startswith("phase_rad") for n in post.param_names) == 2
    assert abs(post.block["alpha"]["value"] + 0.2) <= TOL_ALPHA
    assert abs(post.block["focal_length_mm"]["value"] / F_MM - 1) <= TOL_F_REL


def test_alpha_zero_is_honest():
    # near α = 0 the data fix α·|α| only: the interval must still cover and stay narrow
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.0, pixel_pitch_mm=PITCH_MM, seed=9,
                               max_theta_deg=95)
    post = fit_mapping(sets, **GEOM, seed=5)
    a = post.block["alpha"]
    assert _covers(a, 0.0) and a["ci95"][1] - a["ci95"][0] < 0.03
    assert post.converged
    assert abs(post.block["focal_length_mm"]["value"] / F_MM - 1) <= TOL_F_REL


def test_reach_below_90_nulls_square():
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.5, pixel_pitch_mm=PITCH_MM, max_theta_deg=60,
                               seed=10)
    post = fit_mapping(sets, **GEOM, seed=6)
    assert post.block["compression_90"]["square"] is None
    assert post.block["compression_90"]["derivative"] is not None
    assert post.block["reach_deg"] < 61
    assert all(v is None for v in post.block["lateral_color_mm"].values())


def test_lateral_color_red_minus_blue():
    kw = dict(alpha=0.46, pixel_pitch_mm=PITCH_MM, max_theta_deg=95, centre_s_px=[1.5],
              noise_px=0.02)
    g = synthetic_edge_sets(f_mm=F_MM, seed=21, **kw)
    r = synthetic_edge_sets(f_mm=F_MM * 1.002, seed=22, channel="red", **kw)
    b = synthetic_edge_sets(f_mm=F_MM * 0.999, seed=23, channel="blue", **kw)
    post = fit_mapping(g, **GEOM, seed=7, red_sets=r, blue_sets=b)
    lc = post.block["lateral_color_mm"]
    for a in ("80", "88", "90"):
        th = math.radians(float(a))
        truth = (radius(th, F_MM * 1.002, 0.46) - radius(th, F_MM * 0.999, 0.46))
        assert lc[a]["ci95"][0] - 2e-4 <= truth <= lc[a]["ci95"][1] + 2e-4
        assert abs(lc[a]["value"] - truth) < 1.5e-3
    assert set(post.edges["channel"]) == {"green", "red", "blue"}
    col = post.edges[post.edges["channel"] != "green"]
    assert col["used"].all() and np.all(np.isfinite(col["theta_deg"]))
    assert np.sqrt(np.mean(col["residual_px"] ** 2)) < 0.04
    again = lateral_color(post, r, b, seed=8, n_steps=60, n_burn=30, max_steps=60)
    assert again["90"]["value"] == pytest.approx(lc["90"]["value"], abs=3e-4)
    dumps_json(post.block)


def test_degenerate_three_edges_is_wide_not_wrong():
    es = synthetic_edge_sets(f_mm=F_MM, alpha=0.46, pixel_pitch_mm=PITCH_MM, seed=12)[0]
    near = np.sort(np.argsort(np.abs(es.s_px))[:3])
    sets = [replace(es, s_px=es.s_px[near], sigma_px=es.sigma_px[near],
                    polarity=es.polarity[near], contrast=es.contrast[near])]
    try:
        post = fit_mapping(sets, **GEOM, seed=8)
    except StageError as exc:
        assert "mapping" in str(exc) or "edges" in str(exc)
        return
    a = post.block["alpha"]
    assert a["ci95"][1] - a["ci95"][0] > 0.3              # the data cannot tell α
    assert np.all(np.isfinite(post.samples))
    dumps_json(post.block)


def test_huge_noise_is_wide():
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.46, pixel_pitch_mm=PITCH_MM, seed=13,
                               noise_px=0.5, max_theta_deg=95)
    es = sets[0]
    es = replace(es, sigma_px=es.sigma_px / 25)          # the stated σ is 25× too small
    post = fit_mapping([es], **GEOM, seed=9)
    lam = post.block["noise_scale"]["value"]
    assert 15 < lam < 40
    assert _covers(post.block["alpha"], 0.46)
    assert post.block["alpha"]["ci95"][1] - post.block["alpha"]["ci95"][0] > 0.002  # 25× 1e-4


def test_one_side_only_is_finite_and_covers():
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.46, pixel_pitch_mm=PITCH_MM, seed=14,
                               s_range_px=(-2000, 5), max_theta_deg=95)
    post = fit_mapping(sets, **GEOM, seed=10)
    assert np.all(np.isfinite(post.samples))
    assert _covers(post.block["alpha"], 0.46)
    dumps_json(post.block)


def test_thousand_edges():
    # 0.19° squares: ~1000 edges over ±95°
    sq = 0.19
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.46, pixel_pitch_mm=PITCH_MM, seed=15,
                               square_deg=sq, max_theta_deg=95, noise_px=0.03)
    assert sets[0].s_px.size > 900
    post = fit_mapping(sets, pixel_pitch_mm=PITCH_MM, table_radius_mm=R_MM, square_deg=sq, seed=11)
    assert abs(post.block["alpha"]["value"] - 0.46) <= TOL_ALPHA
    assert post.block["edges_used"] == sets[0].s_px.size


def test_not_converged_is_reported():
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.46, pixel_pitch_mm=PITCH_MM, seed=16)
    post = fit_mapping(sets, **GEOM, seed=1, n_steps=20, n_burn=30, max_steps=20)
    assert not post.converged and post.block["converged"] is False
    assert any("not converged" in n for n in post.notes)
    with pytest.raises(NotConverged, match=r"autocorrelation"):
        fit_mapping(sets, **GEOM, seed=1, n_steps=20, n_burn=30, max_steps=20,
                    require_converged=True)


def test_seeded_and_inputs_untouched():
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.2, pixel_pitch_mm=PITCH_MM, seed=17)
    before = sets[0].s_px.copy()
    a = fit_mapping(sets, **GEOM, seed=3)
    b = fit_mapping(sets, **GEOM, seed=3)
    np.testing.assert_array_equal(a.samples, b.samples)
    np.testing.assert_array_equal(sets[0].s_px, before)


@pytest.mark.parametrize(("kw", "match"), [
    (dict(pixel_pitch_mm=-1.0), "pixel_pitch_mm"),
    (dict(table_radius_mm=0.0), "table"),
    (dict(square_deg=float("nan")), "square_deg"),
    (dict(pupil_offset_mm=400.0), "pupil_offset_mm"),
    (dict(rotations_deg=[0.0, 1.0]), "rotation_deg"),
])
def test_bad_arguments(kw, match):
    sets = synthetic_edge_sets(f_mm=F_MM, alpha=0.2, pixel_pitch_mm=PITCH_MM, seed=18)
    args = {**GEOM, **kw}
    with pytest.raises(ManifestError, match=match):
        fit_mapping(sets, **args)


def test_no_edges_is_a_stage_error():
    empty = SyntheticEdgeSet("mapping/m00.jpg", "green", 1000.0, 656.0, 0.0, np.zeros(0),
                             np.zeros(0), np.zeros(0), np.zeros(0))
    with pytest.raises(StageError, match=r"mapping/m00\.jpg"):
        fit_mapping([empty], **GEOM)
    with pytest.raises(StageError):
        fit_mapping([], **GEOM)
    with pytest.raises(MeasureError):
        fit_mapping([object()], **GEOM)


# ----------------------------------------------------------------------------- slow runs
@pytest.fixture(autouse=True)
def _slow_only_when_asked(request):
    """`pytest -q` (the CI command) does not deselect slow tests: skip them unless `-m slow`."""
    if request.node.get_closest_marker("slow") and "slow" not in (
            request.config.getoption("markexpr") or ""):
        pytest.skip("slow statistical run: select it with -m slow")


def _draw_session(rng):
    alpha = rng.uniform(-0.3, 0.7)
    half = rng.uniform(90.0, 110.0)
    if alpha > 0:
        half = min(half, 0.97 * math.degrees(math.pi / 2 / alpha))
    f_max = 0.97 * 1000 * PITCH_MM / radius(math.radians(half), 1, alpha)  # fits the frame
    f_mm = min(rng.uniform(6.0, 10.0), f_max)
    return alpha, f_mm, half


# interval coverage over seeded fits (fast by default, 60 seeds under -m slow): see
# tests/mapping/test_coverage.py, which also bounds the intervals' width (no escape clause)


def _rendered_image():
    """One rendered mapping frame (half the D1's resolution to keep it quick), raw-like."""
    import dataclasses

    from render_support import noisy_planes

    from measure import synth
    from measure.mapping import edges as edg
    from measure.mapping import geometry

    cam = dataclasses.replace(synth.D1_CAMERA, width_px=1000, height_px=656,
                              pixel_pitch_mm=2 * synth.D1_CAMERA.pixel_pitch_mm,
                              centre_offset_px=(2.5, -1.5), roll_deg=2.0, capture="dng")
    lens = synth.Lens(f_mm=7.0, alpha=0.46, field_stop_deg=95.0)   # 95° inside the frame
    scene = synth.Scene(phase_deg=0.7)
    lin = synth.render_linear("mapping", lens, cam, scene, channels=("red", "green", "blue"))
    planes = noisy_planes(lin, seed=1)
    geo = geometry.find_geometry(planes["green"], width_px=cam.width_px, height_px=cam.height_px)
    sets = {ch: [edg.find_edges(p, geo, image="mapping/m00.dng", channel=ch)]
            for ch, p in planes.items()}
    return lens, cam, scene, sets


@pytest.mark.slow
def test_end_to_end_rendered():
    from measure import synth

    lens, cam, scene, sets = _rendered_image()
    post = fit_mapping(sets["green"], pixel_pitch_mm=cam.pixel_pitch_mm, table_radius_mm=R_MM,
                       square_deg=scene.square_deg, seed=0, red_sets=sets["red"],
                       blue_sets=sets["blue"])
    b = post.block
    assert abs(b["alpha"]["value"] - lens.alpha) <= TOL_ALPHA
    assert abs(b["focal_length_mm"]["value"] / lens.f_mm - 1) <= TOL_F_REL
    assert abs(b["compression_90"]["square"]["value"] - synth.compression_square(lens)) <= (
        TOL_COMPRESSION)
    truth = synth.edge_truth(lens, cam, scene)
    vis = truth[truth["visible"]]
    assert b["edges_used"] >= 0.8 * len(vis)
    cx = post.cameras[0].centre_x_px
    model = synth.camera_model(lens, cam)
    assert cx == pytest.approx(model.centre_x_px, abs=0.3)
    lc = b["lateral_color_mm"]["80"]
    assert lc is not None and lc["value"] > 0


def test_type_b_terms_widen_the_intervals_not_the_values(one_image):
    """The pictures' systematic terms are convolved into the draws: wider, same centre."""
    _alpha, sets, post = one_image
    wide = fit_mapping(sets, **GEOM, seed=1, systematic=(2e-4, 1e-3))
    b0, b1 = post.block, wide.block
    for key, u in (("focal_length_mm", 2e-4 * F_MM), ("alpha", 1e-3)):
        w0 = b0[key]["ci95"][1] - b0[key]["ci95"][0]
        w1 = b1[key]["ci95"][1] - b1[key]["ci95"][0]
        assert w1 > w0
        # the widths add in quadrature: (w1/2/1.96)² ≈ (w0/2/1.96)² + u²
        assert (w1 / 3.92) ** 2 == pytest.approx((w0 / 3.92) ** 2 + u ** 2, rel=0.15)
        assert b1[key]["value"] == pytest.approx(b0[key]["value"], abs=0.2 * u)
    assert FIT_IMAGE_SYSTEMATIC[0] > 0 and FIT_IMAGE_SYSTEMATIC[1] > 0


def _reference_log_prob(problem, x):
    """The log-posterior as written before the hot path was reworked: signed_theta of the
    full azimuths, measure.model.radius and logaddexp of the mixture (no shortcuts)."""
    from measure.mapping.forward import signed_theta
    from measure.mapping.likelihood import OUTLIER_FRACTION

    sq = problem.geo.square_rad * (1.0 + (x[:, problem.i_s:problem.i_s + 1]
                                          if problem.i_s is not None else 0.0))
    phi = problem.phases(x)[:, problem.img] + sq * problem.k
    d = (problem.geo.pupil_offset_mm if problem.i_d is None
         else x[:, problem.i_d:problem.i_d + 1])
    theta = signed_theta(phi, problem.geo.table_radius_mm, d)
    h = -np.asarray(radius(theta, 1.0, x[:, :1]))
    tau2 = np.exp(2 * x[:, -1:]) * problem.sigma ** 2
    w = problem.p0 / tau2
    wi = w @ problem.onehot + problem.wp
    hbar, ybar = ((w * h) @ problem.onehot) / wi, ((w * problem.y) @ problem.onehot) / wi
    dh, dy = h - hbar[:, problem.img], problem.y - ybar[:, problem.img]
    shh = np.sum(w * dh * dh, axis=1) + problem.wp * np.sum(hbar * hbar, axis=1)
    f = (np.sum(w * dh * dy, axis=1) + problem.wp * np.sum(hbar * ybar, axis=1)) / shh
    r = dy - f[:, None] * dh
    lin = np.log1p(-OUTLIER_FRACTION) - 0.5 * r * r / tau2 - 0.5 * np.log(2 * np.pi * tau2)
    ll = np.sum(np.logaddexp(lin, problem.log_out), axis=1)
    sc = ybar - f[:, None] * hbar
    ll += -0.5 * problem.wp * np.sum(sc ** 2, axis=1) + 0.5 * problem.n_img * np.log(
        problem.wp / (2 * np.pi))
    ll += 0.5 * (1 + problem.n_img) * np.log(2 * np.pi) - 0.5 * (
        np.log(shh) + np.sum(np.log(wi), axis=1))
    return ll + problem._log_prior(x)


@pytest.mark.parametrize("nuisance", ["exact rig", "pupil and scale sampled", "phases fixed"])
def test_vectorised_log_prob_equals_the_plain_formula(nuisance):
    """The hot path (trig of the phases only, sin(αθ)/α, one exp and log per edge) gives
    the plain formula's log-posterior, α on both branches and near 0."""
    from measure.mapping.forward import Geometry
    from measure.mapping.likelihood import EdgeLikelihood, Nuisances

    rng = np.random.default_rng(5)
    n, n_img = 150, 2
    img = np.repeat(np.arange(n_img), n // n_img)
    k = np.tile(np.arange(-37, 38), n_img)
    geo = Geometry(math.radians(SQUARE_DEG), R_MM, 12.0)
    y = -radius(np.radians(SQUARE_DEG) * k, 670.0, 0.4) + rng.normal(0, 0.02, n)
    sig = rng.uniform(0.01, 0.05, n)
    nuis = (Nuisances((12.0, 3.0), 0.002) if nuisance == "pupil and scale sampled"
            else Nuisances())
    fixed = np.array([0.01, -0.02]) if nuisance == "phases fixed" else None
    p = EdgeLikelihood(y, sig, img, k, (rng.random(n) > 0.05).astype(float),
                       np.full(n, 0.5), geo, n_img, np.eye(n_img), np.zeros(n_img),
                       np.zeros(n_img), fixed_phases=fixed, centre_prior_px=10.0,
                       nuisances=nuis)
    x = np.zeros((7, p.ndim))
    x[:, 0] = [0.4, -0.3, 0.0, 1e-9, -1e-7, 0.7, 0.05]
    if p.n_phase:
        x[:, 1:1 + p.n_phase] = rng.normal(0, 0.005, (7, p.n_phase))
    if p.i_d is not None:
        x[:, p.i_d] = rng.normal(12.0, 2.0, 7)
    if p.i_s is not None:
        x[:, p.i_s] = rng.normal(0, 0.002, 7)
    x[:, -1] = rng.normal(0, 0.3, 7)
    want = _reference_log_prob(p, x)
    np.testing.assert_allclose(p.log_prob(x), want, rtol=1e-11, atol=1e-8)


def test_laplace_start_finds_a_gaussian_posterior():
    """The Laplace start of the lateral-colour fits: the mode and covariance of a
    correlated Gaussian, from one stencil call per Newton step."""
    from measure.mapping.lateral import laplace_start

    mean = np.array([0.46, -0.2])
    cov = np.array([[4e-6, 3e-5], [3e-5, 2.5e-3]])
    icov = np.linalg.inv(cov)

    class Gauss:
        calls = 0

        def log_prob(self, x):
            Gauss.calls += 1
            d = np.atleast_2d(x) - mean
            return -0.5 * np.einsum("ni,ij,nj->n", d, icov, d)

    x0, c0 = laplace_start(Gauss(), np.array([0.4605, 0.0]), np.diag([1.6e-5, 0.05]))
    np.testing.assert_allclose(x0, mean, atol=1e-9)
    np.testing.assert_allclose(c0, cov, rtol=1e-6)
    assert Gauss.calls == 4
    # no maximum there (a saddle): the start is returned unchanged
    icov = np.diag([1.0, -1.0])
    x1, c1 = laplace_start(Gauss(), np.zeros(2), np.eye(2))
    assert np.array_equal(x1, np.zeros(2)) and np.array_equal(c1, np.eye(2))
