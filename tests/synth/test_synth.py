"""Tests of the synthetic session renderer (measure.synth): analytic truth vs its images."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import exifread
import numpy as np
import pytest
import rawpy
from numpy.testing import assert_allclose

from measure import synth as S
from measure.errors import MeasureError
from measure.model import direction_from_azimuth_elevation

EDGE_TOL_PX = 0.05        # the brief: analytic edges vs a simple independent estimator
FALLOFF_TOL = 2e-3        # rendered uniform wall / on-axis vs F(θ)
UNIFORM = ((0.0, 1.0), (95.0, 1.0))


def _strip_camera(**kw):
    """A wide, low frame through the horizon: fast to render, all edges on a few rows."""
    base = dict(width_px=1000, height_px=24, pixel_pitch_mm=0.0236, noise=False,
                supersample=4, blur_sigma_px=0.7, capture="tiff16")
    base.update(kw)
    return S.Camera(**base)


def _half_level_edges(row, x_guess):
    """Independent estimator: half-level crossing (local min/max of ±4 px) with linear
    interpolation between the two samples that straddle it, nearest to each guess."""
    xs = np.arange(row.size)
    out = []
    for x0 in x_guess:
        i = int(np.floor(x0))
        lo, hi = max(0, i - 3), min(row.size, i + 5)
        seg, sx = row[lo:hi], xs[lo:hi]
        d = seg - (seg.min() + seg.max()) / 2
        idx = np.nonzero(np.sign(d[:-1]) != np.sign(d[1:]))[0]
        if idx.size == 0:
            out.append(np.nan)
            continue
        cross = sx[idx] + d[idx] / (d[idx] - d[idx + 1])
        out.append(cross[np.argmin(np.abs(cross - x0))])
    return np.array(out)


def _row_through(img, y):
    """Linear interpolation of the image row at sub-pixel y (rows are numpy axis 0)."""
    i = int(np.floor(y))
    w = y - i
    return (1 - w) * img[i] + w * img[i + 1]


def _measured_vs_truth(lens, camera, scene, *, pan_deg=0.0, max_theta_deg=88.0):
    img = S.render_linear("mapping", lens, camera, scene, pan_deg=pan_deg,
                          channels=("green",))["green"]
    et = S.edge_truth(lens, camera, scene, pan_deg=pan_deg)
    et = et[et["visible"] & (et["theta_deg"] < max_theta_deg)]
    _cx, cy = camera.centre_px
    row = _row_through(img, cy)
    found = _half_level_edges(row, et["x_px"].to_numpy())
    return found, et


@pytest.fixture(scope="module")
def nikon8():
    return S.Lens(illumination_knots=S.PAPER_LENSES["nikon-8mm"][1].illumination_knots)


@pytest.fixture(scope="module")
def strip(nikon8):
    """The default strip rendered once, all three channels (shared by several tests)."""
    cam = _strip_camera()
    return cam, S.render_linear("mapping", nikon8, cam, S.Scene())


def test_edges_agree_with_rendered_image(nikon8, strip):
    cam, img = strip
    et = S.edge_truth(nikon8, cam, S.Scene())
    et = et[et["visible"] & (et["theta_deg"] < 88.0)]
    found = _half_level_edges(_row_through(img["green"], cam.centre_px[1]), et["x_px"])
    assert len(et) > 60
    assert_allclose(found, et["x_px"], rtol=0, atol=EDGE_TOL_PX)
    # radii from the centre, signed along the line, as the truth states them
    assert_allclose(found - cam.centre_px[0], et["s_px"], rtol=0, atol=EDGE_TOL_PX)
    assert_allclose(np.abs(et["s_px"]), et["r_px"], rtol=0, atol=1e-9)


def test_pupil_offset_changes_field_angles(nikon8):
    d_mm = 40.0
    scene = S.Scene(pupil_offset_mm=d_mm)
    et = S.edge_truth(nikon8, _strip_camera(), scene)
    R = scene.radius_m * 1000
    phi = np.radians(et["phi_deg"])
    expect = np.degrees(np.arctan2(np.abs(R * np.sin(phi)), R * np.cos(phi) - d_mm))
    assert_allclose(et["theta_deg"], expect, rtol=0, atol=1e-9)
    # and the rendered image (the ray-cylinder intersection) agrees with it
    found, et = _measured_vs_truth(nikon8, _strip_camera(), scene)
    assert_allclose(found, et["x_px"], rtol=0, atol=EDGE_TOL_PX)
    # a pupil ahead of the centre sees rim points at larger field angles
    et0 = S.edge_truth(nikon8, _strip_camera(), S.Scene())
    assert (S.edge_truth(nikon8, _strip_camera(), scene)["theta_deg"].abs().max()
            > et0["theta_deg"].max())


def test_centre_offset_and_pan_move_the_edges(nikon8):
    cam = _strip_camera(centre_offset_px=(7.3, 0.25))
    found, et = _measured_vs_truth(nikon8, cam, S.Scene(), pan_deg=10.0)
    assert_allclose(found, et["x_px"], rtol=0, atol=EDGE_TOL_PX)
    # a pan of +10° moves the world point at azimuth 0 to φ = −10°: image right (x > centre)
    et_pan = S.edge_truth(nikon8, cam, S.Scene(phase_deg=0.0), pan_deg=10.0)
    row = et_pan[et_pan["k"] == 0].iloc[0]
    assert row["phi_deg"] == pytest.approx(-10.0) and row["x_px"] > cam.centre_px[0]


def test_roll_follows_the_conventions(nikon8):
    roll = 4.0
    cam = S.Camera(width_px=400, height_px=300, pixel_pitch_mm=0.06, roll_deg=roll,
                   centre_offset_px=(3.0, -2.0), noise=False, capture="tiff16")
    et = S.edge_truth(nikon8, cam, S.Scene())
    et = et[et["visible"]]
    model = S.camera_model(nikon8, cam)
    # the model's projection of the rim directions (level frame) gives the same points
    d = direction_from_azimuth_elevation(np.radians(et["phi_deg"]), 0.0)
    xy = model.project(d)
    assert_allclose(xy[:, 0], et["x_px"], atol=1e-6)
    assert_allclose(xy[:, 1], et["y_px"], atol=1e-6)
    # the tape line is rotated by +roll (clockwise on screen: +x side goes down, y grows)
    right = et[et["s_px"] > 50].iloc[-1]
    ang = math.degrees(math.atan2(right["y_px"] - cam.centre_px[1],
                                  right["x_px"] - cam.centre_px[0]))
    assert ang == pytest.approx(roll, abs=1e-9)
    # rendered: the tape (bright/dark pattern) lies on that line, not on the frame's row
    img = S.render_linear("mapping", nikon8, cam, S.Scene(), channels=("green",))["green"]
    x, y = round(right["x_px"] - 3), right["y_px"]
    col = img[:, x]
    tape_rows = np.nonzero(np.abs(np.diff(col)) > 0.05)[0]
    assert abs(np.mean(tape_rows) + 0.5 - y) < 2.0


def test_uniform_wall_gives_relative_illumination():
    lens = S.Lens(illumination_knots=((0, 1.0), (40, 0.97), (70, 0.8), (85, 0.6), (95, 0.5)),
                  field_stop_deg=91.0)
    cam = S.Camera(width_px=480, height_px=320, pixel_pitch_mm=0.05, noise=False,
                   capture="tiff16", blur_sigma_px=0.7)
    img = S.render_linear("wall", lens, cam, S.Scene(wall_unevenness=0.0),
                          channels=("green",))["green"]
    model = S.camera_model(lens, cam)
    yy, xx = np.mgrid[0:cam.height_px, 0:cam.width_px]        # numpy (row, col) = (y, x)
    theta = model.field_angle(xx, yy)
    inside = np.isfinite(theta) & (np.degrees(theta) < 88.0)
    axis = img[inside & (np.degrees(theta) < 2.0)].mean()
    rel = img / axis
    assert_allclose(rel[inside], lens.relative_illumination(theta[inside]), atol=FALLOFF_TOL)
    assert np.all(img[np.degrees(np.nan_to_num(theta, nan=np.pi)) > 96.0] == 0.0)


def test_relative_illumination_is_smooth_and_monotone():
    lens = S.PAPER_LENSES["sigma-8mm-1998"][0]
    th = np.radians(np.linspace(0, lens.field_stop_deg, 500))
    F = lens.relative_illumination(th)
    assert F[0] == pytest.approx(1.0) and np.all(np.diff(F) <= 1e-12)
    for a, v in lens.illumination_knots:
        assert float(lens.relative_illumination(math.radians(a))) == pytest.approx(v)


def test_exposure_truth_powers_of_two():
    true = [S.true_exposure_s(t) for t in S.NOMINAL_SHUTTER_S]
    assert true == [2.0 ** -k for k in range(1, 9)]
    assert S.true_exposure_s(1 / 15) == 1 / 16 and S.true_exposure_s(1 / 125) == 1 / 128


@pytest.fixture(scope="module")
def dng_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("dng") / "s"
    cam = S.Camera(width_px=200, height_px=132, pixel_pitch_mm=0.118, capture="dng",
                   raw_bits=14, black_level=512)
    S.make_session(out, lens=S.Lens(), camera=cam, scene=S.Scene(), bracket=False,
                   mapping_pans_deg=(0.0,), illumination_pans_deg=(0.0,), seed=3)
    return out, cam


def test_dng_reads_back_exactly(tmp_path):
    cam = S.Camera(width_px=120, height_px=80, pixel_pitch_mm=0.2, capture="dng",
                   raw_bits=14, black_level=600)
    lin = S.render_linear("wall", S.Lens(), cam, S.Scene())
    mosaic = S.capture(lin, cam, exposure_s=1 / 64, rng=np.random.default_rng(1))
    mosaic[0, 0] = cam.white_level                   # a saturated site survives too
    path = tmp_path / "x.dng"
    S.write_dng(path, mosaic, black_level=cam.black_level, white_level=cam.white_level,
                exposure_s=1 / 60, f_number=5.6, model="Nikon D1")   # a model LibRaw knows
    with rawpy.imread(str(path)) as raw:
        assert np.array_equal(raw.raw_image_visible, mosaic)
        assert list(raw.black_level_per_channel) == [600] * 4
        assert raw.white_level == cam.white_level
        assert raw.camera_white_level_per_channel in (None, [cam.white_level] * 4)
        assert raw.raw_pattern.tolist() == [[0, 1], [3, 2]]        # R G / G B
        assert raw.color_desc == b"RGBG"


def _exif_exposure(path):
    with open(path, "rb") as fh:
        tags = exifread.process_file(fh, details=False)
    for key in ("EXIF ExposureTime", "Image ExposureTime"):
        if key in tags:
            v = tags[key].values[0]
            fn = tags.get("EXIF FNumber") or tags.get("Image FNumber")
            return float(v.num) / float(v.den), float(fn.values[0].num) / fn.values[0].den
    raise KeyError(f"no ExposureTime in {path}")


def test_exif_exposure_jpeg_and_dng(tmp_path, dng_session):
    rgb = np.full((16, 24, 3), 100, np.uint8)
    S.write_jpeg(tmp_path / "a.jpg", rgb, exposure_s=1 / 15, f_number=8.0)
    assert _exif_exposure(tmp_path / "a.jpg") == (pytest.approx(1 / 15), pytest.approx(8.0))
    out, _ = dng_session
    t_nom = tomllib.loads((out / "session.toml").read_text())["mapping"][0]["exposure_s"]
    assert _exif_exposure(out / "mapping/m00.dng") == (pytest.approx(t_nom), pytest.approx(5.6))


def test_session_manifest_and_truth(dng_session):
    out, cam = dng_session
    man = tomllib.loads((out / "session.toml").read_text())
    assert man["schema"] == 1 and man["protocol"] == "kumler-bauer-2000"
    assert man["camera"]["pixel_pitch_mm"] == cam.pixel_pitch_mm
    assert man["camera"]["kind"] == "digital"
    assert man["lens"]["f_number"] == 5.6 and man["setup"]["pupil_offset_mm"] == 0.0
    assert man["illumination"][0]["rotation_deg"] == 0.0
    t = json.loads((out / "truth.json").read_text())
    assert t["mapping"]["alpha"] == 0.46
    assert t["mapping"]["compression_90"]["square"] == pytest.approx(
        S.compression_square(S.Lens()))
    assert set(t["illumination"]["relative"]) == {"80", "88", "90", "100"}
    assert t["illumination"]["relative"]["100"] is None
    img = {i["file"]: i for i in t["images"]}
    m = img["mapping/m00.dng"]
    assert m["exposure_s"] == S.true_exposure_s(m["exposure_nominal_s"])
    assert len(m["edges"]["s_px"]) > 50 and t["response"] is None


def test_paper_lenses_reproduce_table_4_2():
    published = {"coastal-4.88mm": (11.4, 0.46), "nikon-8mm": (17.3, 0.46),
                 "peleng-8mm": (23.8, 0.34), "sigma-8mm-1998": (14.9, 0.54),
                 "sigma-ex-8mm-1999": (14.7, 0.54)}
    assert len(S.PAPER_LENSES) == 7
    assert sum(len(v) for v in S.PAPER_LENSES.values()) == 12      # the rows of table 4.1
    for key, (c, a) in published.items():
        lens = S.PAPER_LENSES[key][0]
        assert lens.c_mm == pytest.approx(c) and lens.alpha == a
    for key, sq in (("coastal-7.45mm", 1.08), ("nikon-6mm", 1.02)):
        lens = S.PAPER_LENSES[key][0]
        assert lens.alpha < 0 and lens.c_mm is None
        assert S.compression_square(lens) == pytest.approx(sq, abs=1e-9)


@pytest.mark.parametrize("kw, match", [
    (dict(capture="png"), "capture"), (dict(pixel_pitch_mm=0.0), "pixel_pitch_mm"),
    (dict(raw_bits=10), "raw_bits"), (dict(width_px=101, capture="dng"), "even"),
])
def test_bad_camera_options(kw, match):
    with pytest.raises(MeasureError, match=match):
        S.Camera(**kw)


def test_bad_lens_options():
    with pytest.raises(MeasureError, match="illumination_knots"):
        S.Lens(illumination_knots=((10.0, 0.9), (20.0, 0.8)))
    with pytest.raises(MeasureError, match="monotonic branch"):
        S.Lens(alpha=1.2, field_stop_deg=90.0)


@pytest.mark.parametrize("kind", ["jpeg", "tiff16", "scan16"])
def test_response_truth_inverts_capture(kind):
    cam = S.Camera(width_px=16, height_px=16, capture=kind, noise=False)
    v = np.geomspace(2e-3, 0.95, 256).reshape(16, 16)            # electrons / full well
    t = 1 / 64
    E = v * cam.full_well_e / (t * cam.sensitivity_e)
    codes = S.capture({"green": E}, cam, exposure_s=t, rng=np.random.default_rng(0))
    resp = S.response_curve_truth(cam)
    back = np.interp(codes.astype(float), resp["codes"], resp["relative_exposure"])
    # one code step of relative error at most (8-bit: the steep toe needs a wider bound)
    tol = {"jpeg": 0.06, "tiff16": 3e-3, "scan16": 0.01}[kind]
    ok = v > (0.02 if kind == "jpeg" else 0.005)
    assert_allclose(back[ok], v[ok], rtol=tol)
    assert np.all(np.diff(resp["relative_exposure"]) > 0)


def test_lateral_colour_moves_red_and_blue(nikon8, strip):
    cam, img = strip
    et = S.edge_truth(nikon8, cam, S.Scene())
    et = et[et["visible"] & (et["theta_deg"] > 60) & (et["theta_deg"] < 88)]
    red = _half_level_edges(_row_through(img["red"], cam.centre_px[1]), et["x_px"])
    blue = _half_level_edges(_row_through(img["blue"], cam.centre_px[1]), et["x_px"])
    expect_px = 2 * nikon8.eps() * np.abs(et["s_px"].to_numpy())
    assert_allclose(np.abs(red - blue), expect_px, rtol=0, atol=2 * EDGE_TOL_PX)
    assert_allclose(S.truth(nikon8, cam, S.Scene())["mapping"]["lateral_color_mm"]["90"],
                    0.02, rtol=1e-12)
    et_r = S.edge_truth(nikon8, cam, S.Scene(), channel="red")
    et_r = et_r[et_r["visible"] & (et_r["theta_deg"] > 60) & (et_r["theta_deg"] < 88)]
    assert_allclose(red, et_r["x_px"], rtol=0, atol=EDGE_TOL_PX)


def test_falloff_decentre_gives_left_right_asymmetry():
    knots = ((0, 1.0), (45, 0.9), (90, 0.5), (95, 0.45))
    cam = S.Camera(width_px=400, height_px=20, pixel_pitch_mm=0.0236 * 3, noise=False,
                   capture="tiff16")
    scene = S.Scene(wall_unevenness=0.0)
    lens = S.Lens(illumination_knots=knots, falloff_decentre_px=(6.0, 0.0))
    img = S.render_linear("wall", lens, cam, scene, channels=("green",))["green"]
    row = _row_through(img, cam.centre_px[1])
    cx = cam.centre_px[0]
    left, right = np.interp(cx - 120, np.arange(row.size), row), np.interp(
        cx + 120, np.arange(row.size), row)
    assert right > left * 1.01        # the falloff is centred 6 px to the right


def test_reach_and_nulls_for_a_cut_circle():
    lens = S.PAPER_LENSES["peleng-8mm"][0]
    d1 = S.Camera(width_px=1000, height_px=656, pixel_pitch_mm=0.0236)
    t = S.truth(lens, d1, S.Scene())
    assert t["illumination"]["reach_deg"] < 89.0                 # the frame cuts both sides
    assert t["illumination"]["relative"]["90"] is None
    assert t["mapping"]["compression_90"]["square"] is None
    shifted = S.Camera(width_px=1000, height_px=656, pixel_pitch_mm=0.0236,
                       centre_offset_px=(-13.0, 0.0))
    assert S.reach_deg(lens, shifted) == pytest.approx(lens.field_stop_deg)


def test_manifest_reuse_and_jpeg_session(tmp_path):
    cam = S.Camera(width_px=64, height_px=44, pixel_pitch_mm=0.4, capture="jpeg")
    S.make_session(tmp_path / "s", lens=S.Lens(f_number=8.0), camera=cam, scene=S.Scene(),
                   bracket=True, mapping_pans_deg=(), illumination_pans_deg=(-20.0, 20.0),
                   reuse={"response": "../ref", "mapping": "../m"}, seed=5)
    man = tomllib.loads((tmp_path / "s/session.toml").read_text())
    assert man["reuse"] == {"response": "../ref", "mapping": "../m"}
    assert [b["exposure_s"] for b in man["bracket"]] == list(S.NOMINAL_SHUTTER_S)
    assert "mapping" not in man and len(man["illumination"]) == 2
    t = json.loads((tmp_path / "s/truth.json").read_text())
    br = [i for i in t["images"] if i["kind"] == "bracket"]
    assert [i["exposure_s"] for i in br] == [2.0 ** -k for k in range(1, 9)]
    assert all(abs(i["flicker_gain"] - 1) <= 0.03 for i in t["images"])
    assert len(t["response"]["codes"]) == 256


RENDER_TOL_PX = 0.005     # renderer accuracy with a model-based (erf) estimator


def test_edge_positions_to_a_few_thousandths_with_an_erf_fit(nikon8, strip):
    """A sharper check of the renderer itself: fit each edge with a pixel-integrated
    Gaussian step (free position, width, levels); the half-level crossing above is limited
    by its own linear interpolation (~0.03 px), this one is not. Edges beyond 86° are left
    out: there the lens's steep falloff tilts the levels the model holds constant."""
    from scipy.optimize import curve_fit
    from scipy.special import erf

    cam, img = strip
    img = img["green"]
    et = S.edge_truth(nikon8, cam, S.Scene())
    et = et[et["visible"] & (et["theta_deg"] < 86)]
    row = _row_through(img, cam.centre_px[1])
    u = np.linspace(-0.5, 0.5, 41)

    def step(x, x0, sig, a, b):
        return a + b * (0.5 * (1 + erf((x[:, None] + u - x0) / (np.sqrt(2) * sig)))).mean(1)

    err = []
    for x_true in et["x_px"]:
        i = round(x_true)
        xs = np.arange(i - 3, i + 4, dtype=float)
        seg = row[i - 3:i + 4]
        p, _ = curve_fit(step, xs, seg, p0=[x_true, 0.7, seg[0], seg[-1] - seg[0]])
        err.append(p[0] - x_true)
    err = np.abs(err)
    print(f"erf-fit edge error: max {err.max():.4f} px, rms {np.sqrt(np.mean(err**2)):.4f} px "
          f"over {err.size} edges")
    assert err.max() < RENDER_TOL_PX


def test_cli_options_write_a_session(tmp_path):
    import argparse

    p = argparse.ArgumentParser()
    S.configure_parser(p)
    args = p.parse_args([str(tmp_path / "c"), "--paper-lens", "peleng-8mm", "--f-number",
                         "5.6", "--width", "120", "--height", "80", "--pitch-mm", "0.2",
                         "--no-bracket", "--illumination-pans", "0", "--gray", "--roll-deg",
                         "1.5", "--capture", "tiff16"])
    manifest = S.run_from_args(args)
    man = tomllib.loads(manifest.read_text())
    assert man["lens"]["model"].startswith("Peleng") and man["lens"]["f_number"] == 5.6
    t = json.loads((tmp_path / "c/truth.json").read_text())
    assert t["camera"]["roll_deg"] == 1.5 and t["mapping"]["alpha"] == 0.34
    with pytest.raises(MeasureError, match=r"no f/2\.8 row"):
        S.paper_lens("peleng-8mm", 2.8)


SAMPLE_DATA = Path(__file__).resolve().parents[2] / "sample_data"
SAMPLE_BUDGET_MB = 20.0


def test_sample_data_sessions_are_complete():
    from measure.session import load_session

    manifests = sorted(SAMPLE_DATA.rglob("session.toml"))
    names = {m.parent.relative_to(SAMPLE_DATA).as_posix() for m in manifests}
    assert "nikon-8mm-f5.6" in names
    assert sum(n.startswith("paper/") for n in names) == 12          # table 4.1's rows
    for m in manifests:
        session = load_session(m.parent)
        shots = (*session.bracket, *session.mapping, *session.illumination)
        assert all(s.path.is_file() for s in shots), m
        t = json.loads((m.parent / "truth.json").read_text())
        assert {i["file"] for i in t["images"]} == {s.file for s in shots}
        assert session.mapping or session.reuse_mapping is not None
        assert session.bracket or session.reuse_response is not None
    total = sum(f.stat().st_size for f in SAMPLE_DATA.rglob("*") if f.is_file())
    assert total / 1e6 <= SAMPLE_BUDGET_MB


def test_package_names_resolve_to_their_objects_not_submodules():
    """Every public name of measure.synth is the function/class it names even after all
    submodules are imported (a submodule named like a function would shadow it)."""
    import importlib
    import types

    mods = [n for n in S.__all__ if isinstance(getattr(S, n), types.ModuleType)]
    for m in mods:
        importlib.import_module(f"measure.synth.{m}")
    for n in set(S.__all__) - set(mods):
        obj = getattr(S, n)
        assert not isinstance(obj, types.ModuleType), n
        home = getattr(obj, "__module__", None)
        if callable(obj) and home and home.startswith("measure.synth."):
            assert getattr(importlib.import_module(home), n) is obj, n
    assert callable(S.capture) and callable(S.truth) and callable(S.configure_parser)
