"""The HTML lab report: self-contained, escaped, every section or a note, every warning."""

from __future__ import annotations

import dataclasses
import re
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from measure.model import CameraModel, radius
from measure.report import figures as F
from measure.report import page as R

SECTIONS = ("summary", "warnings", "session", "response", "mapping", "lateral", "illumination",
            "wall", "tables")


@pytest.fixture(scope="module")
def example():
    return R.example_report(seed=3, n_params=3)


@pytest.fixture(scope="module")
def page(example):
    results, inputs = example
    return R.render_report(results, inputs)


def _bare(results=None, **inputs):
    """A page without figures (fast): results only, optional inputs."""
    base = {"schema": "measure.results/1", "session": {"lens": "L", "f_number": 4.0}}
    base.update(results or {})
    return R.render_report(base, R.ReportInputs(**inputs))


# --------------------------------------------------------------------------- the whole page
def test_page_is_one_self_contained_document(page):
    assert page.startswith("<!DOCTYPE html>")
    assert page.count("<html") == 1 and page.rstrip().endswith("</html>")
    low = page.lower()
    for forbidden in ("<script", "<link", "<iframe", "<object", "@import", "@font-face",
                      "javascript:"):
        assert forbidden not in low, forbidden
    # nothing fetched: every src/href is a fragment or a data: URI (xmlns are not fetches)
    refs = re.findall(r'(?:src|href)\s*=\s*"([^"]*)"', page)
    assert refs, "expected in-page links"
    assert all(r.startswith(("#", "data:")) for r in refs), [r for r in refs
                                                             if not r.startswith(("#", "data:"))]
    assert not re.search(r"url\((?!#)", page)
    assert "Content-Security-Policy" in page and "default-src 'none'" in page
    assert "@media print" in page


def test_every_section_and_figure_is_present(page):
    for sid in SECTIONS:
        assert f'<section id="{sid}">' in page, sid
    n_fig = page.count("<figure")
    # response, r(θ), departure, corner, traces, mapping image, lateral, illumination, wall
    assert n_fig == 9
    assert page.count("<svg") == n_fig
    assert "could not be drawn" not in page
    for a in ("80", "88", "90", "100"):
        assert f"{a}°" in page
    assert "cos⁴θ" in page and "cosθ·sinθ/θ" in page


def test_ids_are_unique_across_the_inline_figures(page):
    ids = Counter(re.findall(r'\bid="([^"]+)"', page))
    dup = [k for k, v in ids.items() if v > 1]
    assert not dup, dup[:5]
    # every internal reference points at an id of the page
    refs = set(re.findall(r'href="#([^"]+)"', page)) | set(re.findall(r"url\(#([^)]+)\)", page))
    assert refs <= set(ids), sorted(refs - set(ids))[:5]


def test_summary_numbers_match_results(example, page):
    results, _ = example
    e = results["mapping"]["focal_length_mm"]
    # as many decimals as the interval supports: one significant digit of its half-width
    d = -int(np.floor(np.log10((e["ci95"][1] - e["ci95"][0]) / 2)))
    assert f"{e['value']:.{d}f} mm [{e['ci95'][0]:.{d}f}, {e['ci95'][1]:.{d}f}]" in page
    v80 = 100 * results["illumination"]["relative"]["80"]["value"]
    assert f"{v80:.1f} %" in page
    assert "— (not reached)" in page  # 100° is beyond the reach


def test_session_lists_files_hashes_and_versions(example, page):
    _, inputs = example
    for fr in inputs.session.files:
        assert fr.file in page and fr.sha256 in page
    assert "1/60 s" in page  # shutter times as photographers write them
    assert "numpy" in page and "contourpy" in page


# --------------------------------------------------------------------------- escaping
def test_all_text_is_escaped():
    evil = '<script>alert("x")</script> & \'q\''
    page = _bare({"session": {"lens": evil, "camera": evil, "f_number": 2.8},
                  "stages": {"mapping": f"failed: {evil}"}},
                 warnings=(evil,), session=R.SessionInfo(files=(R.FileRecord(evil, evil),)))
    assert "<script>" not in page
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt; &amp; &#x27;q&#x27;" in page


# --------------------------------------------------------------------------- missing parts
def test_missing_stages_drop_their_sections_with_a_note():
    page = _bare({"stages": {"ingest": "ran", "response": "skipped: raw files are linear",
                             "mapping": "skipped: no mapping images",
                             "illumination": "failed: wall images too dark"},
                  "response": {"linear": True}})
    assert "No mapping in this report: the mapping stage says: skipped: no mapping images" \
        in page
    assert "No relative illumination in this report: the illumination stage says: failed: " \
           "wall images too dark" in page
    assert "linear (camera raw)" in page
    assert "pending" not in _bare({"stages": {"report": "pending"}})
    assert "No table: neither illumination nor mapping results." in page
    assert "<figure" not in page
    for sid in SECTIONS:
        assert f'<section id="{sid}">' in page


def test_empty_results_still_render():
    page = R.render_report({})
    assert "<h1>Lens report: lens</h1>" in page
    assert "No warnings" in page


# --------------------------------------------------------------------------- warnings
def test_warnings_cover_skips_convergence_and_asymmetry():
    results = {
        "stages": {"response": "ran", "mapping": "ran", "illumination": "skipped: no images"},
        "mapping": {"converged": False},
        "illumination": {"left_right_difference": {
            "80": {"value": 0.05, "ci68": [0.04, 0.06], "ci95": [0.03, 0.07]},
            "88": {"value": 0.01, "ci68": [0.0, 0.02], "ci95": [-0.01, 0.03]}}},
        "warnings": ["w00.jpg: 4 % saturated"],
    }
    mi = R.MappingInputs(converged=False, tau=80.0, n_steps=2000)
    w = R.report_warnings(results, R.ReportInputs(mapping=mi, warnings=("w00.jpg: 4 % saturated",)))
    assert w[0] == "w00.jpg: 4 % saturated" and w.count(w[0]) == 1  # de-duplicated
    assert "stage illumination skipped: no images" in w
    benign = R.report_warnings({"stages": {"response": "skipped: raw files are linear"}})
    assert benign == []
    assert any(x.startswith("mapping posterior not converged (2000 steps = 25 autocorrelation")
               for x in w)
    asym = [x for x in w if x.startswith("illumination asymmetric")]
    assert len(asym) == 1 and "left_right_difference.80 = +5.0 points" in asym[0]
    page = _bare(results, mapping=mi)
    assert "warnings — see" in page and "not converged" in page


def test_a_figure_that_cannot_be_drawn_becomes_a_warning():
    bad = pd.DataFrame({"theta_deg": [1.0, 2.0]})  # no r_px column
    page = _bare({"mapping": {"focal_length_mm": {"value": 8.0, "ci68": [8, 8], "ci95": [8, 8]},
                              "alpha": {"value": 0.4, "ci68": [0.4, 0.4], "ci95": [0.4, 0.4]}}},
                 mapping=R.MappingInputs(edges=bad, pixel_pitch_mm=0.01))
    assert "figure “r(θ)” could not be drawn: KeyError" in page


def test_tables_section_writes_the_papers_at_89(example):
    results, inputs = R.example_report(seed=1, reach_deg=89.4)
    assert results["illumination"]["relative"]["90"] is None
    page = R.render_report(results, R.ReportInputs(illumination=inputs.illumination))
    cell = re.search(r"<td class=\"num\">([^<]*) @ 89°<span class=\"ci\">\[", page)
    assert cell is not None
    v = 100 * np.interp(89.0, inputs.illumination.table["theta_deg"],
                        inputs.illumination.table["value"])
    assert cell.group(1) == f"{v:.1f}"


# --------------------------------------------------------------------------- figures
def test_svg_ids_are_prefixed_per_figure():
    a = F.wall_figure(np.ones((4, 5)) + np.arange(5), extent_deg=(0, 5, 0, 4))
    b = F.wall_figure(np.ones((4, 5)) + np.arange(5), extent_deg=(0, 5, 0, 4))
    ia, ib = set(re.findall(r'id="([^"]+)"', a)), set(re.findall(r'id="([^"]+)"', b))
    assert ia and not (ia & ib)
    assert a.startswith("<svg") and "<?xml" not in a and 'width="' not in a.split(">")[0]


def test_reference_curves():
    th = np.array([0.0, 30.0, 60.0, 90.0])
    np.testing.assert_allclose(F.cos4_reference(th), np.cos(np.radians(th)) ** 4)
    t = np.radians(th[1:])
    np.testing.assert_allclose(F.ftheta_reference(th)[1:], np.cos(t) * np.sin(t) / t)
    assert F.ftheta_reference(0.0) == 1.0
    np.testing.assert_allclose(F.ftheta_reference(90.0), 0.0, atol=1e-15)


def test_thumbnail_keeps_sensor_geometry():
    data = np.arange(40 * 80, dtype=np.uint16).reshape(40, 80)
    plane = SimpleNamespace(data=data, valid=None, x0_px=0.5, y0_px=0.5, step_px=2.0)
    th = R.thumbnail(plane, max_width=20, code_max=4095)
    assert th.data.shape == (10, 20) and th.data.dtype == np.uint8
    assert th.step_px == 8.0
    assert th.x0_px == pytest.approx(0.5 + 2.0 * 1.5)  # centre of the first 4×4 block
    # the block mean, scaled to 8 bits
    assert th.data[0, 0] == round(data[:4, :4].mean() / 4095 * 255)


# --------------------------------------------------------------------------- from a run
def _fake_run(seed=0):
    rng = np.random.default_rng(seed)
    f_px, alpha = 700.0, 0.46
    theta = np.radians(np.arange(-88, 89, 2.0) + 0.3)
    r = radius(np.abs(theta), f_px, alpha) + rng.normal(0, 0.05, theta.size)
    edges = pd.DataFrame({"k": np.arange(theta.size), "azimuth_deg": np.degrees(theta),
                          "theta_deg": np.degrees(np.abs(theta)), "r_px": r,
                          "sigma_px": 0.05, "residual_px": r - radius(np.abs(theta), f_px, alpha),
                          "used": True, "image": "m0.png", "channel": "green",
                          "s_px": np.sign(theta) * r})
    cam = CameraModel(1000.0, 650.0, 0.01, f_px, alpha)
    samples = np.column_stack([rng.normal(f_px * 0.0118, 0.004, 3000),
                               rng.normal(alpha, 0.002, 3000), rng.normal(1, 0.05, 3000)])
    post = SimpleNamespace(samples=samples, param_names=("f_mm", "alpha", "noise_scale"),
                           tau=20.0, n_steps=1200, converged=True, edges=edges, cameras=(cam,),
                           block={"focal_length_mm": {"value": f_px * 0.0118},
                                  "alpha": {"value": alpha}}, notes=("dropped 0 edges",))
    mapping = SimpleNamespace(posterior=post, cameras=(cam,), source="tape")
    shot = SimpleNamespace(kind="mapping", file="m0.png", path="/nonexistent/m0.png",
                           exposure_s=1 / 60, rotation_deg=None)
    session = SimpleNamespace(shots=(shot,), points=(), name="s", lens_model="Lens",
                              camera_model="Cam", camera_kind="digital", f_number=5.6,
                              pixel_pitch_mm=0.0118, root="/nonexistent",
                              protocol=SimpleNamespace(name="kumler-bauer-2000", source="b"),
                              mapping=(shot,), illumination=())
    return session, mapping


def test_inputs_from_run_reads_duck_typed_stage_results():
    session, mapping = _fake_run()
    inputs = R.inputs_from_run(session=session, mapping=mapping, notes=("a run note",),
                               versions={"measure": "0"}, date="today")
    assert inputs.session.files[0].exposure_source == "manifest"
    mi = inputs.mapping
    assert {"x_px", "y_px"} <= set(mi.edges.columns)
    # an edge to the camera's left (azimuth > 0) sits left of the centre (roll ≈ 0)
    left = mi.edges["azimuth_deg"] > 0
    assert (mi.edges["x_px"][left] < 1000).all() and (mi.edges["x_px"][~left] > 1000).all()
    assert mi.f_mm == pytest.approx(700 * 0.0118) and mi.notes == ("dropped 0 edges",)
    assert inputs.warnings == ("a run note",)


def test_inputs_from_run_raises_on_a_renamed_field():
    """A stage result without a field the report reads is a programming error: it raises
    instead of silently dropping figures."""
    session, mapping = _fake_run()
    with pytest.raises(AttributeError):
        R.inputs_from_run(session=SimpleNamespace(), versions={"m": "0"})
    with pytest.raises(AttributeError):
        R.inputs_from_run(response=object(), versions={"m": "0"})
    renamed = SimpleNamespace(**{("tau_steps" if k == "tau" else k): v
                                 for k, v in vars(mapping.posterior).items()})
    with pytest.raises(AttributeError, match="tau"):
        R.inputs_from_run(session=session, versions={"m": "0"},
                          mapping=SimpleNamespace(posterior=renamed, cameras=mapping.cameras,
                                                  source="tape"))


def test_an_unreadable_mapping_image_is_a_stated_omission():
    from measure.errors import ImageError

    class Store:
        def sha256(self, path):
            return "0" * 64

        def load(self, shots, channels, label=""):
            raise ImageError(f"{shots[0].file}: cannot decode")

    session, mapping = _fake_run()
    inputs = R.inputs_from_run(session=session, mapping=mapping, images=Store(),
                               versions={"m": "0"}, date="today")
    assert inputs.mapping.image is None and inputs.mapping.edges is not None
    assert inputs.warnings == ("report: mapping image left out (ImageError: m0.png: cannot "
                               "decode)",)
    R.render_report({}, inputs)  # still renders


# --------------------------------------------------------------------------- figures in a pool
def _without_ids(page: str) -> str:
    return re.sub(r"f\d+-", "f-", page)


def test_figures_drawn_in_a_process_pool_give_the_same_page(example, page):
    pool = R.figure_pool(2)
    if pool is None:
        pytest.skip("one core or no fork: the figures are drawn in turn")
    results, inputs = example
    with pool:
        pooled = R.render_report(results, inputs, executor=pool)
    assert pooled.count("<figure") == 9 and "\x00" not in pooled
    assert _without_ids(pooled) == _without_ids(page)
    ids = Counter(re.findall(r'\bid="([^"]+)"', pooled))
    assert not [k for k, v in ids.items() if v > 1]


def test_prefetched_figures_are_reused_only_for_the_same_inputs(example, page):
    pool = R.figure_pool(2)
    if pool is None:
        pytest.skip("one core or no fork: the figures are drawn in turn")
    results, inputs = example
    with pool:
        memo = R.prefetch_figures(results, inputs, pool)
        ahead = dict(memo)
        assert len(ahead) >= 5  # the response and mapping figures (and lateral colour)
        pooled = R.render_report(results, inputs, executor=pool, memo=memo)
        # every figure drawn ahead was taken, none drawn twice
        assert all(memo[k] is f for k, f in ahead.items()) and len(memo) == 9
        # changed mapping inputs: the figures drawn ahead for the old ones are not used
        other = dataclasses.replace(inputs, mapping=dataclasses.replace(
            inputs.mapping, edges=inputs.mapping.edges[::2]))
        memo2 = R.prefetch_figures(results, inputs, pool)
        changed = R.render_report(results, other, executor=pool, memo=memo2)
        fresh = R.render_report(results, other, executor=pool)
    assert _without_ids(pooled) == _without_ids(page)
    assert _without_ids(changed) == _without_ids(fresh) != _without_ids(page)


def test_a_figure_failing_in_the_pool_becomes_a_warning():
    pool = R.figure_pool(2)
    if pool is None:
        pytest.skip("one core or no fork: the figures are drawn in turn")
    bad = pd.DataFrame({"theta_deg": [1.0, 2.0]})
    base = {"schema": "measure.results/1", "session": {"lens": "L", "f_number": 4.0},
            "mapping": {"focal_length_mm": {"value": 8.0, "ci68": [8, 8], "ci95": [8, 8]},
                        "alpha": {"value": 0.4, "ci68": [0.4, 0.4], "ci95": [0.4, 0.4]}}}
    with pool:
        page = R.render_report(base, R.ReportInputs(
            mapping=R.MappingInputs(edges=bad, pixel_pitch_mm=0.01)), executor=pool)
    assert "figure “r(θ)” could not be drawn: KeyError" in page
    assert "\x00" not in page


def test_a_broken_pool_falls_back_to_drawing_here(example):
    from concurrent.futures.process import BrokenProcessPool

    class Broken:
        def submit(self, *a, **k):
            raise BrokenProcessPool("gone")

    results, inputs = example
    page = R.render_report(results, inputs, executor=Broken())
    assert page.count("<figure") == 9 and "could not be drawn" not in page


def test_prefetch_without_a_working_pool_draws_nothing(example, monkeypatch):
    from concurrent.futures.process import BrokenProcessPool

    class Broken:
        def submit(self, *a, **k):
            raise BrokenProcessPool("gone")

    drawn = []
    monkeypatch.setattr(F, "draw_numbered", lambda *a, **k: drawn.append(a) or "<svg/>")
    results, inputs = example
    memo = R.prefetch_figures(results, inputs, Broken())
    assert memo == {} and drawn == []  # (the exception handler would hide a raise)
    assert R.prefetch_figures(results, inputs, None) == {}


# --------------------------------------------------------------------------- a pipeline report
#: response, r(θ), departure, corner, traces, mapping image, lateral colour, relative
#: illumination, wall: every figure of a full table session
FIGURES = 9


def test_a_pipeline_report_has_every_figure_and_leaves_nothing_out(pipeline_report):
    text = pipeline_report.read_text(encoding="utf-8")
    figures = re.findall(r"<figure[^>]*><svg\b", text)
    assert len(figures) == FIGURES, len(figures)
    for bad in ("left out", "could not be drawn", "\x00", "No edge table", "No wall map"):
        assert bad not in text, bad
    for sid in ("summary", "warnings", "session", "response", "mapping", "lateral",
                "illumination", "wall", "tables"):
        assert f'<section id="{sid}">' in text, sid
