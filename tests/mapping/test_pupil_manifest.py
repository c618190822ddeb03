"""The rig's tolerances in session.toml and the protocol; the renderer's hidden rig."""

from __future__ import annotations

import json

import pytest

from measure.errors import ManifestError
from measure.session import load_session

HEAD = """schema = 1
protocol = "kumler-bauer-2000"
[camera]
pixel_pitch_mm = 0.0118
[lens]
f_number = 5.6
"""


def _session(tmp_path, setup: str):
    (tmp_path / "session.toml").write_text(HEAD + setup, encoding="utf-8")
    return load_session(tmp_path)


def test_offset_omitted_is_unknown_within_the_protocols_prior(tmp_path):
    rp = _session(tmp_path, "").rig_priors()
    assert rp["pupil_offset_given"] is False and rp["pupil_offset_sd_mm"] == 20.0
    assert rp["tape_scale_sd"] == 0.003 and rp["table_diameter_sd_mm"] == 2.0
    assert rp["tilt_sd_deg"] == 0.5


def test_offset_given_is_exact_unless_its_tolerance_is_given(tmp_path):
    rp = _session(tmp_path, "[setup]\npupil_offset_mm = 4.0\n").rig_priors()
    assert rp["pupil_offset_given"] is True and rp["pupil_offset_sd_mm"] == 0.0
    rp = _session(tmp_path, "[setup]\npupil_offset_mm = 4.0\npupil_offset_tolerance_mm = 1.5\n"
                            "tape_scale_tolerance = 0.0\n").rig_priors()
    assert rp["pupil_offset_sd_mm"] == 1.5 and rp["tape_scale_sd"] == 0.0


@pytest.mark.parametrize("setup, match", [
    ("pupil_offset_tolerance_mm = 1.0\n", "needs setup.pupil_offset_mm"),
    ("pupil_offset_mm = 1.0\npupil_offset_tolerance_mm = -1.0\n",
     "setup.pupil_offset_tolerance_mm must be ≥ 0"),
    ("tape_scale_tolerance = \"big\"\n", "setup.tape_scale_tolerance must be a number"),
])
def test_bad_tolerances_are_one_line_errors(tmp_path, setup, match):
    with pytest.raises(ManifestError, match=match):
        _session(tmp_path, "[setup]\n" + setup)


def test_synth_leaves_the_offset_out_and_truth_keeps_it(tmp_path):
    from measure import synth

    cam = synth.Camera(width_px=400, height_px=262, pixel_pitch_mm=0.059, capture="dng",
                       supersample=1)
    lens = synth.Lens(f_mm=7.0, alpha=0.46, field_stop_deg=95.0)
    scene = synth.rig_errors(synth.Scene(pupil_offset_mm=9.0, pupil_in_manifest=False,
                                         tilt_deg=0.3, pupil_walk_mm=1.0),
                             table_error_mm=2.0, tape_scale_error=0.005)
    synth.make_session(tmp_path, lens=lens, camera=cam, scene=scene, bracket=False,
                       mapping_pans_deg=(0.0,), illumination_pans_deg=())
    text = (tmp_path / "session.toml").read_text()
    assert "pupil_offset_mm" not in text
    truth = json.loads((tmp_path / "truth.json").read_text())["scene"]
    assert truth["pupil_offset_mm"] == 9.0 and truth["pupil_in_manifest"] is False
    assert truth["tilt_deg"] == 0.3 and truth["pupil_walk_mm"] == 1.0
    assert truth["table_diameter_m"] == pytest.approx(1.052)
    assert truth["square_deg"] == pytest.approx(2.0 * 1.005 * 1.05 / 1.052)
    assert load_session(tmp_path).rig_priors()["pupil_offset_given"] is False


def test_synth_cli_options_parse():
    import argparse

    from measure import synth

    p = argparse.ArgumentParser()
    synth.configure_parser(p)
    a = p.parse_args(["out", "--hide-pupil-offset", "--pupil-walk-mm", "2", "--tilt-deg", "0.4",
                      "--table-error-mm", "2", "--tape-scale-error", "0.005"])
    assert a.hide_pupil_offset and a.pupil_walk_mm == 2 and a.tilt_deg == 0.4
    assert a.table_error_mm == 2 and a.tape_scale_error == 0.005


@pytest.mark.slow
def test_pipeline_writes_the_offset_it_measured(tmp_path):
    """`measure run` on a rendered session whose manifest omits the offset (three pans)."""
    from measure import synth
    from measure.pipeline import run

    cam = synth.Camera(width_px=1000, height_px=656, pixel_pitch_mm=0.0236, capture="dng",
                       supersample=2)
    lens = synth.Lens(f_mm=7.0, alpha=0.46, field_stop_deg=95.0)
    scene = synth.Scene(pupil_offset_mm=11.0, pupil_in_manifest=False)
    synth.make_session(tmp_path / "s", lens=lens, camera=cam, scene=scene, bracket=False,
                       mapping_pans_deg=(-30.0, 0.0, 30.0), illumination_pans_deg=())
    run(tmp_path / "s", tmp_path / "out", use_cache=False)
    m = json.loads((tmp_path / "out" / "results.json").read_text())["mapping"]
    d = m["pupil_offset_mm"]
    assert d["ci95"][0] - 0.5 <= 11.0 <= d["ci95"][1] + 0.5 and abs(d["value"] - 11.0) < 1.0
    assert abs(m["alpha"]["value"] - 0.46) <= 0.002
    assert m["rig"]["pupil_offset_given"] is False and m["budget"]
    page = (tmp_path / "out" / "report.html").read_text()
    assert "Error budget of the rig" in page
