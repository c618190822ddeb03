"""Image geometry (measure.geometry): circle, tape line, tape height, usable range."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from measure import synth as S
from measure.errors import TapeNotFound
from measure.ingest.decode import Plane
from measure.mapping.geometry import find_geometry, find_image_circle, line_frame_coords
from measure.model import radius

CENTRE_TOL_PX = 0.3      # circle centre vs the renderer's (noise on, 16-bit)
RADIUS_TOL_PX = 0.5      # circle radius vs r(field stop)
ROLL_TOL_DEG = 0.01      # tape line angle (over a ~1000 px long line: 0.1 px at the ends)
LINE_TOL_PX = 0.3        # the true image centre's distance from the found mid-line (the
                         # renderer draws the black squares' lower border ~1 px high, which
                         # moves the band's centre by ~0.2 px; the edges do not care)
HALFHEIGHT_RTOL = 0.1    # tape half-height vs the analytic one near the centre

SMALL = dict(width_px=1000, height_px=656, pixel_pitch_mm=0.0236, supersample=2,
             capture="tiff16")
CASES = {
    "nikon": (S.Lens(), S.Camera(**SMALL, roll_deg=3.0, centre_offset_px=(2.3, -1.7))),
    "steep-roll": (S.Lens(alpha=0.2, f_mm=6.0, field_stop_deg=95.0),
                   S.Camera(**SMALL, roll_deg=-8.0, centre_offset_px=(-6.0, 4.5))),
}


def _plane(lens, camera, scene, seed=0) -> Plane:
    lin = S.render_linear("mapping", lens, camera, scene, channels=("green",))
    lin = {k: np.nan_to_num(v, nan=0.0) for k, v in lin.items()}
    peak = float(np.percentile(lin["green"], 99.5))
    exposure = 0.6 * camera.full_well_e / (peak * camera.sensitivity_e)
    codes = S.capture(lin, camera, exposure_s=exposure, rng=np.random.default_rng(seed))
    return Plane(codes.astype(np.float32) / 65535, None, 0.0, 0.0, 1.0)


@pytest.fixture(scope="module")
def frames():
    return {name: _plane(lens, camera, S.Scene()) for name, (lens, camera) in CASES.items()}


@pytest.mark.parametrize("name", list(CASES))
def test_circle_and_line(frames, name):
    lens, camera = CASES[name]
    pl = frames[name]
    g = find_geometry(pl, width_px=camera.width_px, height_px=camera.height_px)
    cam = S.camera_model(lens, camera)
    r_stop = radius(math.radians(lens.field_stop_deg), cam.f_px, lens.alpha)
    assert abs(g.centre_x_px - cam.centre_x_px) < CENTRE_TOL_PX
    assert abs(g.centre_y_px - cam.centre_y_px) < CENTRE_TOL_PX
    assert abs(g.circle_radius_px - r_stop) < RADIUS_TOL_PX
    assert g.circle_cut                                   # cut by the frame top and bottom
    assert abs(math.degrees(g.roll_rad - cam.roll_rad)) < ROLL_TOL_DEG
    _s, t = line_frame_coords(cam.centre_x_px, cam.centre_y_px, g.line_x_px, g.line_y_px,
                              g.roll_rad)
    assert abs(t) < LINE_TOL_PX
    # the line point is the foot of the perpendicular from the circle centre
    s_c, _t = line_frame_coords(g.centre_x_px, g.centre_y_px, g.line_x_px, g.line_y_px,
                                g.roll_rad)
    assert abs(s_c) < 1e-6
    # tape half-height near the centre: 9 mm at 525 mm
    h_true = radius(math.atan(9.0 / 525.0), cam.f_px, lens.alpha)
    assert abs(g.tape_halfheight_px - h_true) < HALFHEIGHT_RTOL * h_true
    # the usable range stays inside the circle and the frame, on both sides
    for s_end in (g.s_min_px, g.s_max_px):
        x = g.line_x_px + s_end * math.cos(g.roll_rad)
        y = g.line_y_px + s_end * math.sin(g.roll_rad)
        assert math.hypot(x - g.centre_x_px, y - g.centre_y_px) < g.circle_radius_px - 3
        assert -0.5 < x < camera.width_px - 0.5 and -0.5 < y < camera.height_px - 0.5
    assert g.s_min_px < -0.8 * r_stop and g.s_max_px > 0.8 * r_stop


def test_no_circle_when_the_picture_fills_the_frame(frames):
    """A crop of the centre as its own frame (the fisheye fills it): no circle, the tape is
    still found, and the range ends at the frame's edges."""
    lens, camera = CASES["nikon"]
    pl = frames["nikon"]
    i0, j0 = 200, 250
    crop = Plane(np.array(pl.data[i0:i0 + 256, j0:j0 + 500]), None, 0.0, 0.0, 1.0)
    cx, cy, r, cut = find_image_circle(crop)
    assert math.isnan(cx) and math.isnan(cy) and math.isnan(r) and not cut
    g = find_geometry(crop, width_px=500, height_px=256)
    cam = S.camera_model(lens, camera)
    assert math.isnan(g.centre_x_px) and math.isnan(g.circle_radius_px)
    assert abs(math.degrees(g.roll_rad - cam.roll_rad)) < 5 * ROLL_TOL_DEG
    _s, t = line_frame_coords(cam.centre_x_px - j0, cam.centre_y_px - i0, g.line_x_px,
                              g.line_y_px, g.roll_rad)
    assert abs(t) < LINE_TOL_PX
    for s_end in (g.s_min_px, g.s_max_px):
        x = g.line_x_px + s_end * math.cos(g.roll_rad)
        assert 0 < x < 499
    assert g.s_max_px - g.s_min_px > 480


def test_half_resolution_plane_keeps_sensor_coordinates(frames):
    """A plane at step 2 (as a raw file's green plane) gives the same geometry in sensor px."""
    lens, camera = CASES["nikon"]
    full = frames["nikon"]
    d = np.asarray(full.data)
    half = Plane(0.25 * (d[0::2, 0::2] + d[1::2, 0::2] + d[0::2, 1::2] + d[1::2, 1::2]),
                 None, 0.5, 0.5, 2.0)
    g = find_geometry(half, width_px=camera.width_px, height_px=camera.height_px)
    cam = S.camera_model(lens, camera)
    assert abs(g.centre_x_px - cam.centre_x_px) < 3 * CENTRE_TOL_PX
    assert abs(g.centre_y_px - cam.centre_y_px) < 3 * CENTRE_TOL_PX
    assert abs(math.degrees(g.roll_rad - cam.roll_rad)) < 3 * ROLL_TOL_DEG


def test_circle_of_a_plain_disc():
    yy, xx = np.mgrid[0:300, 0:400]
    rng = np.random.default_rng(2)
    img = (np.hypot(xx - 201.7, yy - 148.2) < 170).astype(np.float32) * 0.7
    img += rng.normal(0, 0.01, img.shape).astype(np.float32)
    cx, cy, r, cut = find_image_circle(SimpleNamespace(data=img, valid=None, x0_px=0.0,
                                                       y0_px=0.0, step_px=1.0))
    assert abs(cx - 201.7) < 0.2 and abs(cy - 148.2) < 0.2 and abs(r - 170) < 0.6
    assert cut                                     # 148 + 170 > 300: the frame cuts it


def test_blank_and_tapeless_pictures_raise():
    blank = Plane(np.zeros((200, 300), np.float32), None)
    with pytest.raises(TapeNotFound, match=r"no checker tape found in mapping/m00\.jpg"):
        find_geometry(blank, width_px=300, height_px=200)
    rng = np.random.default_rng(1)
    noise = Plane(rng.uniform(0.2, 0.3, (200, 300)).astype(np.float32), None)
    with pytest.raises(TapeNotFound, match=r"mapping/m03\.jpg"):
        find_geometry(noise, width_px=300, height_px=200, image="mapping/m03.jpg")
    nan = Plane(np.full((200, 300), np.nan, np.float32), None)
    with pytest.raises(TapeNotFound):
        find_geometry(nan, width_px=300, height_px=200)


# ---- the steps on their own (measure.mapping.circle, measure.mapping.tapeline)


def test_fit_circle_rejects_points_inside_the_rim():
    from measure.mapping.circle import fit_circle
    rng = np.random.default_rng(4)
    a = rng.uniform(0, 2 * np.pi, 200)
    x, y = 310.4 + 250 * np.cos(a), 205.9 + 250 * np.sin(a)
    x, y = x + rng.normal(0, 0.2, a.size), y + rng.normal(0, 0.2, a.size)
    x[:20], y[:20] = x[:20] - 30 * np.cos(a[:20]), y[:20] - 30 * np.sin(a[:20])  # dark objects
    cx, cy, r, used, rms = fit_circle(x, y)
    assert abs(cx - 310.4) < 0.1 and abs(cy - 205.9) < 0.1 and abs(r - 250) < 0.1
    assert not used[:20].any() and used[20:].all() and rms < 0.3


def test_band_edges_and_midline():
    from measure.mapping.tapeline import band_edges, fit_midline
    t = np.arange(-40, 40.01, 0.5)
    p = np.where(np.abs(t - 3.2) < 9.0, 1.0, 0.05) + 0.0
    lo, hi, peak = band_edges(p, t, 0.0)
    assert abs(0.5 * (lo + hi) - 3.2) < 0.3 and abs(0.5 * (hi - lo) - 9.0) < 0.6 and peak > 0.9
    cs = np.linspace(-500, 500, 20)
    ct = 1.5 + 0.002 * cs
    ct[3] += 5.0                                              # one chunk off the band
    slope, offset, used, rms = fit_midline(cs, ct, np.ones(cs.size), 1.0)
    assert abs(slope - 0.002) < 1e-9 and abs(offset - 1.5) < 1e-6 and not used[3] and rms < 1e-6


def test_line_range_inside_frame_and_circle():
    from measure.mapping.tapeline import LineBounds
    b = LineBounds(1000, 600, (500.0, 300.0, 280.0), margin_rim=4.0, margin_frame=2.0)
    lo, hi = b.range(500.0, 300.0, 0.0)
    assert (lo, hi) == pytest.approx((-276.0, 276.0))
    lo, hi = LineBounds(1000, 600, (np.nan,) * 3, 4.0, 2.0).range(500.0, 300.0, 0.0)
    assert (lo, hi) == pytest.approx((-498.5, 497.5))  # 2 px inside the pixel border


def test_resample_line_frame_masks_what_the_interpolated_validity_masks():
    """Bilinear values (by cv2.remap, to float32 positions) as scipy's map_coordinates gives
    them, NaN where the interpolated validity is below 0.999, including points on the last
    row and column and outside."""
    from scipy import ndimage

    from measure.mapping.planes import resample_line_frame

    rng = np.random.default_rng(11)
    data = rng.random((60, 80)).astype(np.float32)
    ok = rng.random(data.shape) > 0.03
    ok[:, 79] = ok[59, :] = True
    ok[59, 79] = False
    ok_f = ok.astype(np.float32)
    plane = SimpleNamespace(x0_px=0.5, y0_px=0.5, step_px=1.0)
    ss = rng.uniform(-45, 45, (30, 40))
    tt = rng.uniform(-34, 34, (30, 40))
    ss[0, :3], tt[0, :3] = [39.0, 39.0, 38.6], [29.0, 28.0, 29.0]   # last column / row
    got = resample_line_frame(np.where(ok, data, 0), ok_f, plane, 40.0, 30.0, 0.0, ss, tt)
    i, j = tt + 30.0 - 0.5, ss + 40.0 - 0.5
    want = ndimage.map_coordinates(np.where(ok, data, 0), [i, j], order=1, mode="nearest")
    bad = (ndimage.map_coordinates(ok_f, [i, j], order=1, mode="nearest") < 0.999) | \
        (i < 0) | (i > 59) | (j < 0) | (j > 79)
    want[bad] = np.nan
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5)
    assert 0 < np.isnan(got).sum() < got.size
