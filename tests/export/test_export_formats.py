"""Round trips of the exports through the real libraries (lensfunpy, OpenCV, PyYAML, nona)."""

from __future__ import annotations

import ast
import math
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from export_sessions import F_NUMBER, HEIGHT, PANS, WIDTH, camera, lens_a

from measure.errors import MeasureError
from measure.export import ExportError, export, load_measurement, prepare, report_section
from measure.export.lensfun import crop_factor_of

FLOAT32_PX = 2e-3   # lensfun computes in float32: its coordinates carry ~1e-4 px of rounding


@pytest.fixture(scope="module")
def files_a(measured_a, tmp_path_factory):
    sess, out = measured_a
    made = export(out, "all", out=tmp_path_factory.mktemp("files-a"), session=sess)
    assert not made.refused, made.refused
    return {f.fmt: f for f in made}


@pytest.fixture(scope="module")
def lensfun_ab(measured_a, measured_b, tmp_path_factory):
    made = export([measured_a[1], measured_b[1]], "lensfun",
                  out=tmp_path_factory.mktemp("lensfun-ab"), session=[measured_a[0],
                                                                      measured_b[0]])
    (f,) = made.files
    return f


def _lensfun_lens(path):
    import lensfunpy

    db = lensfunpy.Database(paths=[str(path)], load_common=False, load_bundled=True)
    cam = db.find_cameras(None, "Nikon D1")[0]
    lenses = db.find_lenses(cam, "Coastal", "Coastal Optical 4.88mm f/5.2")
    assert lenses, "lens not found by maker/model"
    return cam, lenses[0]


def test_every_file_carries_session_version_and_residual(files_a):
    from measure import __version__

    for f in files_a.values():
        assert "coastal-4.88-f5.2" in f.text and f"measure {__version__}" in f.text, f.fmt
        assert f"max {f.residual_max_px:.3g} px" in f.text, f.fmt
        assert f.path is not None and f.path.read_text() == f.text


def test_lensfun_loads_and_has_one_pa_line_per_aperture(lensfun_ab):
    _, lens = _lensfun_lens(lensfun_ab.path)
    assert str(lens.type).endswith("FISHEYE")
    apertures = sorted(v.aperture for v in lens.calib_vignetting)
    assert apertures == pytest.approx([5.2, 8.0])
    assert len(lens.calib_distortion) == 1
    assert "coastal-4.88-f5.2, coastal-4.88-f8" in lensfun_ab.text


def _lensfun_distortion_error_px(path, m) -> float:
    """lensfun's poly5 (through lensfunpy) against r(θ), in lensfun's own normalisation,
    over the pixels of the rendered frame inside the measured field; max |error| in px."""
    import lensfunpy

    _, lens = _lensfun_lens(path)
    cf = crop_factor_of(m)  # the rendered frame's (smaller than the D1's: lensfun rescales)
    mod = lensfunpy.Modifier(lens, cf, WIDTH, HEIGHT)
    mod.initialize(4.88, F_NUMBER, 1000.0, scale=1.0, flags=lensfunpy.ModifyFlags.DISTORTION)
    src = mod.apply_geometry_distortion().astype(np.float64)  # shape (H, W, 2)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    # lensfun 0.3.4: one normalised unit is (N·k − 1)/(2k) px, N the short side, k the
    # image's crop factor over the calibration's (modifier.cpp: size·k, NormScale 2/(size − 1))
    k = cf / float(lens.crop_factor)
    half = (min(WIDTH, HEIGHT) * k - 1) / (2 * k)
    h_mm = m.pitch_mm * min(WIDTH, HEIGHT) / 2   # ... in mm on the rendered sensor
    n_u = np.hypot(xx - m.centre_x_px, yy - m.centre_y_px) / half
    n_d = np.hypot(src[..., 0] - m.centre_x_px, src[..., 1] - m.centre_y_px) / half
    theta = n_u * h_mm / m.f_mm
    inside = theta <= m.field_rad
    assert inside.sum() > 1000
    want = m.radius_px(theta[inside]) * m.pitch_mm / h_mm
    return float(np.abs(n_d[inside] - want).max() * half)


def test_lensfun_distortion_reproduces_measured_r_theta(files_a, measured_a):
    m = load_measurement(measured_a[1], session=measured_a[0])
    f = files_a["lensfun"]
    assert _lensfun_distortion_error_px(f.path, m) <= f.residual_max_px + FLOAT32_PX


def test_lensfun_full_frame_calibration_rescales_to_the_frame(measured_a, tmp_path):
    """--crop-factor 1 declares a full-frame calibration: lensfun rescales it to the small
    rendered frame (crop factor 2.04) and still reproduces r(θ)."""
    from measure.cli import main

    sess, out = measured_a
    assert main(["export", str(out), "--to", "lensfun", "--crop-factor", "1", "--out",
                 str(tmp_path), "--session", str(sess)]) == 0
    (path,) = tmp_path.glob("*-lensfun.xml")
    assert "<cropfactor>1</cropfactor>" in path.read_text()
    m = load_measurement(out, session=sess)
    (f,) = prepare(out, "lensfun", session=sess, crop_factor=1.0).files
    # lensfun's unit of (size·k − 1)/2 px leaves a scale of ~1/(N·k) on the distortion part
    # that this check does not model: 0.035 px here (a calibration not rescaled to the
    # frame would be off by tens of px)
    assert _lensfun_distortion_error_px(path, m) <= f.residual_max_px + 0.05


def test_lensfun_vignetting_flattens_a_rendered_wall(files_a, measured_a):
    import lensfunpy

    from measure.synth import Scene, render_linear

    f = files_a["lensfun"]
    m = load_measurement(measured_a[1], session=measured_a[0])
    _, lens = _lensfun_lens(f.path)
    scene = Scene(wall_unevenness=0.0, flicker=0.0)
    wall = render_linear("wall", lens_a(), camera(), scene, channels=("green",))["green"]
    img = np.repeat(np.asarray(wall, np.float32)[..., None], 3, axis=2).copy()
    cf = crop_factor_of(m)  # the rendered frame's (smaller than the D1's: lensfun rescales)
    mod = lensfunpy.Modifier(lens, cf, WIDTH, HEIGHT)
    mod.initialize(4.88, F_NUMBER, 1000.0, pixel_format=np.float32,
                   flags=lensfunpy.ModifyFlags.VIGNETTING)
    assert mod.apply_color_modification(img)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    r_px = np.hypot(xx - m.centre_x_px, yy - m.centre_y_px)
    from measure.model import theta_from_radius

    theta_deg = np.degrees(theta_from_radius(r_px, m.f_px, m.alpha))
    reach = m.ri_reach_deg
    sel = np.isfinite(theta_deg) & (theta_deg <= reach)
    axis = img[..., 1][r_px < 3].mean()
    flat = img[..., 1][sel] / axis
    raw = wall[sel] / wall[r_px < 3].mean()
    assert raw.min() < 0.93                      # the picture was not flat to begin with
    assert np.abs(flat - 1).max() < 0.01, (reach, np.abs(flat - 1).max())


def test_lensfun_v2_moves_real_focal_into_distortion(measured_a):
    (v1,) = prepare(measured_a[1], "lensfun", session=measured_a[0]).files
    (v2,) = prepare(measured_a[1], "lensfun", session=measured_a[0], lensfun_version=2).files
    d1 = ET.fromstring(v1.text.split("-->", 1)[1].strip())
    d2 = ET.fromstring(v2.text.split("-->", 1)[1].strip())
    assert d1.get("version") == "1" and d2.get("version") == "2"
    rf = d1.find("lens/calibration/real-focal-length").get("real-focal")
    assert d2.find("lens/calibration/distortion").get("real-focal") == rf
    assert d2.find("lens/calibration/real-focal-length") is None


def test_opencv_project_points_reproduces_r_theta_to_90(files_a, measured_a):
    import cv2

    f = files_a["opencv"]
    m = load_measurement(measured_a[1], session=measured_a[0])
    assert m.field_deg > 90 and f.validity_deg == 90.0
    assert "valid for field angles below 90 deg" in f.text
    fs = cv2.FileStorage(str(f.path), cv2.FILE_STORAGE_READ)
    K, D = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    assert int(fs.getNode("image_width").real()) == WIDTH
    theta = np.radians(np.linspace(0.5, 89.9, 300))
    pts = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], 1)[None]
    img, _ = cv2.fisheye.projectPoints(pts.astype(np.float64), np.zeros(3), np.zeros(3), K, D)
    r = np.hypot(img[0, :, 0] - K[0, 2], img[0, :, 1] - K[1, 2])
    err = np.abs(r - m.radius_px(theta))
    assert err.max() <= f.residual_max_px + 1e-6


def test_ros_and_kalibr_parse_back_to_the_same_numbers(files_a):
    import yaml

    ros = yaml.safe_load(files_a["ros"].text)
    p = files_a["ros"].params
    assert ros["distortion_model"] == "equidistant"
    assert ros["camera_matrix"]["data"] == [p["fx"], 0, p["cx"], 0, p["fy"], p["cy"], 0, 0, 1]
    assert ros["distortion_coefficients"]["data"] == [p["k1"], p["k2"], p["k3"], p["k4"]]
    assert (ros["image_width"], ros["image_height"]) == (WIDTH, HEIGHT)
    cam = yaml.safe_load(files_a["kalibr"].text)["cam0"]
    assert cam["camera_model"] == "pinhole" and cam["distortion_model"] == "equidistant"
    assert cam["intrinsics"] == [p["fx"], p["fy"], p["cx"], p["cy"]]
    assert cam["distortion_coeffs"] == [p["k1"], p["k2"], p["k3"], p["k4"]]
    assert cam["resolution"] == [WIDTH, HEIGHT]


def test_mrcal_file_is_a_literal_dict_with_exact_cahvore(files_a, measured_a):
    m = load_measurement(measured_a[1], session=measured_a[0])
    d = ast.literal_eval(files_a["mrcal"].text)
    assert d["lensmodel"] == f"LENSMODEL_CAHVORE_linearity={-m.alpha!r}"
    assert d["intrinsics"] == [m.f_px, m.f_px, m.centre_x_px, m.centre_y_px] + [0.0] * 8
    assert d["imagersize"] == [WIDTH, HEIGHT]
    # the CAHVORE projection with these numbers (cahvore.cc, E = R = 0) is r(θ) itself
    L = float(d["lensmodel"].split("=")[1])
    theta = np.radians(np.linspace(0, m.field_deg, 50))
    chi = np.sin(L * theta) / L
    assert np.allclose(d["intrinsics"][0] * chi, m.radius_px(theta), rtol=1e-14, atol=1e-12)


MRCAL_CHECK = """
import sys, ast, numpy as np, mrcal
m = mrcal.cameramodel(sys.argv[1])
d = ast.literal_eval(open(sys.argv[1]).read())
alpha = -float(d["lensmodel"].split("=")[1])
th = np.radians(np.linspace(0.5, float(sys.argv[2]), 200))
q = mrcal.project(np.stack([np.sin(th), 0 * th, np.cos(th)], 1), *m.intrinsics())
r = np.hypot(q[:, 0] - d["intrinsics"][2], q[:, 1] - d["intrinsics"][3])
print(np.abs(r - d["intrinsics"][0] * np.sin(alpha * th) / alpha).max())
"""


def test_mrcal_itself_projects_the_file_as_r_theta(files_a, measured_a):
    """mrcal's wheels are for CPython 3.12 only: set MEASURE_MRCAL_PYTHON to an interpreter
    with mrcal (e.g. a 3.12 venv with `pip install mrcal`) to run this."""
    import os

    py = os.environ.get("MEASURE_MRCAL_PYTHON")
    if not py:
        pytest.skip("mrcal is not installable here (wheels for CPython 3.12 only, no sdist): "
                    "set MEASURE_MRCAL_PYTHON to an interpreter that has it")
    m = load_measurement(measured_a[1], session=measured_a[0])
    run = subprocess.run([py, "-c", MRCAL_CHECK, str(files_a["mrcal"].path), str(m.field_deg)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert float(run.stdout.split()[-1]) < 1e-9


def test_hugin_pto_puts_rays_at_their_angle_through_nona(files_a, measured_a, tmp_path):
    """nona remaps a picture of lines at known field angles (along the horizon, through the
    measured model) to an equirectangular strip: each line lands at its yaw."""
    nona = shutil.which("nona")
    if nona is None:
        pytest.skip("nona not installed (Debian's hugin-tools; .ci/run installs it where apt "
                    "works)")
    import tifffile

    m = load_measurement(measured_a[1], session=measured_a[0])
    angles_deg = np.arange(-80.0, 81.0, 20.0)
    _, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    img = np.zeros((HEIGHT, WIDTH))
    for t in angles_deg:
        x0 = m.centre_x_px + np.sign(t) * m.radius_px(np.radians(abs(t)))
        img += np.exp(-0.5 * ((xx - x0) / 1.2) ** 2)
    tif = tmp_path / "lines.tif"
    tifffile.imwrite(tif, (img / img.max() * 60000).astype(np.uint16))
    w_out, h_out = 3600, 100                       # 0.1° per output pixel
    text = files_a["hugin"].text
    p_line = next(ln for ln in text.splitlines() if ln.startswith("p "))
    i_line = next(ln for ln in text.splitlines() if ln.startswith("i "))
    pto = tmp_path / "lines.pto"
    pto.write_text(text.replace(p_line, f'p f2 w{w_out} h{h_out} v360 E0 R0 n"TIFF c:NONE"')
                   .replace(i_line, i_line.rsplit(' n"', 1)[0] + f' n"{tif}"'))
    run = subprocess.run([nona, "-o", str(tmp_path / "out"), str(pto)], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    out = tifffile.imread(next(tmp_path.glob("out*.tif"))).astype(np.float64)
    row = out[h_out // 2, :, 0] if out.ndim == 3 else out[h_out // 2]
    yaw = (np.arange(w_out) + 0.5 - w_out / 2) * 360.0 / w_out
    for t in angles_deg:
        sel = np.abs(yaw - t) < 1.5
        got = (yaw[sel] * row[sel]).sum() / row[sel].sum()
        # 0.01° is 0.02 px at the rim; half a pixel of centre convention would be 0.19°
        assert abs(got - t) < 0.01, (t, got)


def test_hugin_fit_residual_and_lens_file(files_a):
    f = files_a["hugin"]
    assert f.residual_max_px < 0.5
    i_line = next(ln for ln in f.text.splitlines() if ln.startswith("i "))
    assert f"w{WIDTH} h{HEIGHT} f{f.params['code']} " in i_line and " Vm5 " in i_line
    ini = files_a["hugin-lens"].text
    assert "[Lens]" in ini and f"type={f.params['code']}" in ini and "[EXIF]" in ini


def test_refusals_are_one_line(measured_a):
    import json

    doc = json.loads((measured_a[1] / "results.json").read_text())
    no_map = {k: v for k, v in doc.items() if k != "mapping"}
    with pytest.raises(ExportError, match="no distortion model") as e:
        prepare(no_map, "lensfun", image_size=(WIDTH, HEIGHT))
    assert "\n" not in str(e.value) and isinstance(e.value, MeasureError)
    sinh = json.loads(json.dumps(doc))
    sinh["mapping"]["alpha"] = {"value": -0.2, "ci68": [-0.21, -0.19], "ci95": [-0.22, -0.18]}
    with pytest.raises(ExportError, match="sinh"):
        prepare(sinh, "mrcal", image_size=(WIDTH, HEIGHT))
    made = prepare(sinh, "all", image_size=(WIDTH, HEIGHT))
    assert [r.split(":")[0] for r in made.refused] == ["mrcal"]
    sizeless = json.loads(json.dumps(doc))
    del sizeless["session"]["image_width_px"]   # a results.json of an earlier version
    with pytest.raises(ExportError, match="--image-size"):
        prepare(sizeless, "opencv")


def test_cli_export_and_run_export(measured_a, run_a, tmp_path, capsys):
    from measure.cli import main

    sess, out = measured_a
    assert main(["export", str(out), "--to", "ros", "--out", str(tmp_path / "e"),
                 "--session", str(sess)]) == 0
    assert (tmp_path / "e" / "coastal-4.88-f5.2.ros.yaml").is_file()
    # results.json carries the frame size: no --session needed
    import json

    doc = json.loads((out / "results.json").read_text())
    w, h = doc["session"]["image_width_px"], doc["session"]["image_height_px"]
    from measure.ingest.decode import read_image

    first = read_image(sess / doc["session"]["files"][0]["file"])
    assert (w, h) == (first.width_px, first.height_px)
    assert main(["export", str(out), "--to", "lensfun", "--out", str(tmp_path / "l")]) == 0
    # results of an older version, without the size: one line asking for it
    old = tmp_path / "old"
    old.mkdir()
    for k in ("image_width_px", "image_height_px"):
        del doc["session"][k]
    (old / "results.json").write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["export", str(old), "--to", "lensfun"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--image-size" in err[0]
    # measure run --export: the cached run, then the export into OUT/export/
    code = main(["run", str(sess), "--out", str(out), "--quiet", "--export", "mrcal"])
    assert code == 0, capsys.readouterr().err
    assert (out / "export" / "coastal-4.88-f5.2.cameramodel").is_file()
    # the API on what measure.run returns: session folder and curve come with it
    import measure

    made = measure.export(run_a, "kalibr", out=tmp_path / "api")
    assert [f.path.name for f in made] == ["coastal-4.88-f5.2-camchain.yaml"]


def test_report_section_lists_the_exports(measured_a):
    import json
    from html.parser import HTMLParser

    doc = json.loads((measured_a[1] / "results.json").read_text())
    html = report_section(doc, image_size=(WIDTH, HEIGHT))
    cells: list[str] = []

    class P(HTMLParser):
        def handle_data(self, data):
            cells.append(data)

    P().feed(html)
    assert html.startswith('<section id="exports">')
    for label in ("lensfun", "OpenCV", "Hugin", "mrcal"):
        assert any(label in c for c in cells), label
    assert report_section({"schema": "measure.results/1", "session": {}}).count("No export") == 1
    page = (measured_a[1] / "report.html").read_text()   # the hook in measure.report.page
    assert '<section id="exports"><h2>Exports</h2>' in page and 'href="#exports"' in page


def test_import_measure_stays_light():
    code = ("import sys, measure; assert 'measure.export' not in sys.modules; "
            "f = measure.export; assert callable(f) and 'lensfunpy' not in sys.modules; "
            "import measure.export as e; assert measure.export is e is f")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_pans_are_what_the_fixture_says(measured_a):
    import json

    doc = json.loads((measured_a[1] / "results.json").read_text())
    pans = [f["rotation_deg"] for f in doc["session"]["files"] if f["kind"] == "illumination"]
    assert pans == list(PANS)
    assert math.isclose(doc["mapping"]["alpha"]["value"], 0.46, abs_tol=0.01)
