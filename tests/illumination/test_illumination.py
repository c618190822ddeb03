"""Relative illumination with the wall removed (measure.illumination, issue 5).

Fast wall renders of our own (direction-exact, no supersampling) at a reduced frame, so
the default run stays short; measure.synth sessions are used by the benchmark and the
slow tests. Truth: the lens's F(θ) (measure.synth.Lens.relative_illumination).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter
from scipy.special import erfc

from measure import synth as S
from measure.errors import IlluminationError, MeasureError
from measure.illumination.fit import fit_illumination, reference_cos4, reference_ftheta
from measure.model import CameraModel, radius
from measure.results import dumps_json

ERR_PP = 0.5            # issue 5: error ≤ 0.5 percentage points at 80/88/90 (100)
GAIN_RTOL = 3e-3        # flicker gains recovered to 0.3 %
Z_MAX = 3.5             # |error| / σ for a single fixed-seed session
PANS = (-60, -40, -20, 0, 20, 40, 60)
LENS = S.paper_lens("nikon-8mm", 5.6)      # F: 0.97 / 0.95 / 0.74 at 80 / 88 / 90°; stop 91°


@dataclass(frozen=True)
class _Plane:
    data: np.ndarray
    valid: np.ndarray | None
    x0_px: float
    y0_px: float
    step_px: float


def _camera(lens=LENS, *, scale=0.5, width=2000, height=1312, roll=0.01, offset=(3.2, -2.1)):
    """The lens on a D1-like frame shrunk by ``scale`` (same field of view)."""
    w, h = int(width * scale), int(height * scale)
    return CameraModel((w - 1) / 2 + offset[0], (h - 1) / 2 + offset[1], roll,
                       lens.f_mm / 0.0118 * scale, lens.alpha), (w, h)


def _wall(v, seed, amp):
    """Smooth uneven wall 1 + amp·w(v), |w| ≤ 1, over world unit vectors v (..., 3)."""
    rng = np.random.default_rng(100 + seed)
    k = rng.normal(size=(5, 3))
    k *= rng.uniform(0.6, 1.6, size=(5, 1)) / np.linalg.norm(k, axis=1, keepdims=True)
    ph = rng.uniform(0, 2 * np.pi, 5)
    a = rng.uniform(0.5, 1, 5)
    a /= a.sum()
    w = sum(a[i] * np.cos(2 * v @ k[i] + ph[i]) for i in range(5))
    return 1 + amp * w


def render(cam, size, pans, *, lens=LENS, seed=0, amp=0.2, flicker=0.03, noise=0.003,
           blur_px=0.8, stop_blur_px=0.0, decentre_px=0.0, specks=0, raw=True):
    """Linear green planes of a gray wall (raw-like: half-resolution green plane)."""
    rng = np.random.default_rng(seed)
    w, h = size
    x0, step = (0.5, 2.0) if raw else (0.0, 1.0)
    yy, xx = np.mgrid[0:int(h / step), 0:int(w / step)]
    x, y = x0 + step * xx, x0 + step * yy
    d = cam.directions(x, y)
    ux, uy = cam.unrolled_offsets(x, y)
    r = np.hypot(ux, uy)
    from measure.model import theta_from_radius

    th_f = theta_from_radius(np.hypot(ux - decentre_px, uy), cam.f_px, cam.alpha)
    F = np.nan_to_num(lens.relative_illumination(np.nan_to_num(th_f, nan=3.0)), nan=0.0)
    r_stop = radius(math.radians(lens.field_stop_deg), cam.f_px, cam.alpha)
    if stop_blur_px > 0:      # a soft field stop (out of focus), besides the PSF
        T = 0.5 * erfc((r - r_stop) / (math.sqrt(2) * stop_blur_px))
    else:
        T = (r <= r_stop).astype(float)
    fwd, left, up = d[..., 2], -d[..., 0], -d[..., 1]
    planes, gains = [], []
    for p in pans:
        c, s = math.cos(math.radians(p)), math.sin(math.radians(p))
        v = np.stack([c * fwd - s * left, s * fwd + c * left, up], axis=-1)
        g = 1 + rng.uniform(-flicker, flicker)
        E = 0.5 * _wall(v, seed, amp) * F * T * g
        E = np.where(np.isfinite(E), E, 0.0)
        # the lens's PSF blurs the whole image (the field stop's ring included)
        E = gaussian_filter(E, blur_px / step, mode="nearest") + 0.001
        for _ in range(specks):
            cy, cx = rng.integers(0, E.shape[0]), rng.integers(0, E.shape[1])
            m = (yy - cy) ** 2 + (xx - cx) ** 2 < rng.uniform(1, 4) ** 2
            E[m] *= rng.choice([0.3, 1.8])
        En = E + rng.normal(size=E.shape) * noise * np.sqrt(E / 0.5 + 0.01)
        code = np.clip(np.round(En * 4095), 0, 4095)
        data = (code / 4095).astype(np.float32)
        planes.append(_Plane(data, code < 4095, x0, x0, step))
        gains.append(g)
    return planes, np.array(gains)


def truth(a_deg, lens=LENS):
    return float(lens.relative_illumination(math.radians(a_deg)))


@pytest.fixture(scope="module")
def session():
    cam, size = _camera()
    planes, gains = render(cam, size, PANS, seed=1)
    prof = fit_illumination(planes, np.radians(PANS), cam)
    return cam, size, planes, gains, prof


# ----------------------------------------------------------------------- accuracy


def test_recovers_falloff_through_uneven_wall(session):
    *_, prof = session
    assert prof.corrected
    for a in (80, 88, 90):
        e = prof.at_angles[f"{a}"]
        err = e["value"] - truth(a)
        sig = (e["ci95"][1] - e["ci95"][0]) / (2 * 1.959964)
        assert abs(err) * 100 <= ERR_PP, (a, err)
        assert abs(err) <= Z_MAX * sig + 2e-4, (a, err, sig)
        assert e["ci68"][0] < e["value"] < e["ci68"][1]
        assert e["ci95"][0] < e["ci68"][0] and e["ci68"][1] < e["ci95"][1]


def test_curve_on_grid_and_table(session):
    *_, prof = session
    th = np.radians(prof.theta_deg)
    F = LENS.relative_illumination(th)
    assert prof.relative[0] == pytest.approx(1.0, abs=1e-12)
    assert np.max(np.abs(prof.relative - F)) * 100 <= ERR_PP
    assert list(prof.table.columns) == ["theta_deg", "value", "ci68_lo", "ci68_hi", "ci95_lo",
                                        "ci95_hi", "left", "right"]
    assert prof.table["theta_deg"].iloc[-1] == pytest.approx(prof.reach_deg)
    assert np.all(prof.ci95[:, 0] <= prof.relative + 1e-12)
    assert np.all(prof.ci95[:, 1] >= prof.relative - 1e-12)
    assert prof.cos4.shape == prof.ftheta.shape == prof.theta_deg.shape
    assert np.nanmax(np.abs(prof.left - F)) * 100 <= 1.0
    assert np.nanmax(np.abs(prof.right - F)) * 100 <= 1.0


def test_reach_and_nulls_beyond_it(session):
    *_, prof = session
    # field stop at 91°: reach just inside it (margin of a few px round the blurred ring)
    assert 90.0 < prof.reach_deg < LENS.field_stop_deg
    assert prof.at_angles["100"] is None
    assert prof.left_right_difference["100"] is None
    assert set(prof.at_angles) == {"80", "88", "90", "100"}


def test_block_is_contract_json(session):
    *_, prof = session
    b = prof.block
    assert b["curve"] == "illumination.csv"
    assert b["corrected"] is True
    assert set(b["relative"]) == {"80", "88", "90", "100"}
    assert b["relative"]["100"] is None
    assert b["reach_deg"] == pytest.approx(prof.reach_deg, abs=1e-3)
    assert len(b["gains"]) == len(PANS)
    assert isinstance(b["method"], str) and b["method"]
    dumps_json(b)      # no NaN, serialisable


def test_gains_recovered(session):
    *_, gains, prof = session
    g = gains / np.exp(np.mean(np.log(gains)))
    np.testing.assert_allclose(prof.gains, g, rtol=GAIN_RTOL)


def test_wall_map_tracks_the_wall(session):
    *_, prof = session
    W = prof.wall.relative
    assert W.shape == (prof.wall.elevation_deg.size, prof.wall.azimuth_deg.size)
    fin = np.isfinite(W)
    assert fin.mean() > 0.5
    assert np.nanmin(W) > 0.6 and np.nanmax(W) < 1.4
    assert np.nanmax(W) - np.nanmin(W) > 0.1          # the ±20 % wall is seen


def test_inputs_not_modified():
    cam, size = _camera(scale=0.4)
    planes, _ = render(cam, size, (-40, 0, 40), seed=5)
    before = [p.data.copy() for p in planes]
    fit_illumination(planes, np.radians([-40, 0, 40]), cam, fit_halves=False)
    for p, b in zip(planes, before, strict=True):
        np.testing.assert_array_equal(p.data, b)


# ------------------------------------------------------------------ field stop & robustness


def test_blurred_field_stop_ring_is_not_falloff():
    cam, size = _camera(scale=0.5)
    pans = (-60, -30, 0, 30, 60)
    planes, _ = render(cam, size, pans, seed=2, stop_blur_px=4.0)
    prof = fit_illumination(planes, np.radians(pans), cam, fit_halves=False)
    assert prof.diagnostics["margin_px"] > 8.0          # ~2.9 σ of the measured blur
    assert prof.reach_deg < LENS.field_stop_deg - 0.5
    hi = max(a for a in (80, 88, 90) if a <= prof.reach_deg)
    assert abs(prof.at_angles[f"{hi}"]["value"] - truth(hi)) * 100 <= ERR_PP
    # and the curve right up to the reach
    assert abs(prof.relative[-1] - truth(prof.reach_deg)) * 100 <= 1.0


def test_robust_to_specks():
    cam, size = _camera(scale=0.5)
    pans = (-60, -30, 0, 30, 60)
    planes, _ = render(cam, size, pans, seed=3, specks=60)
    prof = fit_illumination(planes, np.radians(pans), cam, fit_halves=False)
    for a in (80, 88, 90):
        assert abs(prof.at_angles[f"{a}"]["value"] - truth(a)) * 100 <= ERR_PP


def test_left_right_difference_shows_decentred_falloff():
    cam, size = _camera(scale=0.5)
    lens = S.paper_lens("sigma-8mm-1998", 4.0)      # steep: 53 % at 80°
    pans = (-60, -30, 0, 30, 60)
    planes, _ = render(cam, size, pans, lens=lens, seed=4, decentre_px=6.0)
    prof = fit_illumination(planes, np.radians(pans), cam)
    d = prof.left_right_difference["80"]
    sig = (d["ci95"][1] - d["ci95"][0]) / (2 * 1.959964)
    # falloff centred 6 px to the right: the left half sees larger θ_f → darker
    assert d["value"] < -5 * sig
    assert d["value"] < -0.01
    planes0, _ = render(cam, size, pans, lens=lens, seed=4, decentre_px=0.0)
    prof0 = fit_illumination(planes0, np.radians(pans), cam)
    d0 = prof0.left_right_difference["80"]
    assert abs(d0["value"]) < 0.003
    assert abs(d0["value"]) < 4 * (d0["ci95"][1] - d0["ci95"][0]) / (2 * 1.959964) + 1e-3


# ----------------------------------------------------------------- separability, errors


@pytest.fixture(scope="module")
def small():
    cam, size = _camera(scale=0.4)
    planes, _ = render(cam, size, (-40, 0, 40), seed=6)
    return cam, planes


def test_single_image_is_an_error(small):
    cam, planes = small
    with pytest.raises(IlluminationError, match="only 1 usable image"):
        fit_illumination(planes[:1], [0.0], cam)


def test_single_image_uncorrected_is_labelled(small):
    cam, planes = small
    prof = fit_illumination(planes[:1], [0.0], cam, allow_uncorrected=True)
    assert prof.corrected is False
    assert prof.wall is None
    assert prof.block["corrected"] is False
    assert "uncorrected" in prof.block["method"]
    assert any("UNCORRECTED" in n for n in prof.notes)
    dumps_json(prof.block)


def test_identical_pans_are_an_error(small):
    cam, planes = small
    with pytest.raises(IlluminationError, match="pans span only"):
        fit_illumination(planes[:2], [0.0, 0.001], cam)


def test_pans_without_overlap_are_an_error():
    cam, size = _camera(scale=0.4)
    planes, _ = render(cam, size, (0, 180), seed=7)
    with pytest.raises(IlluminationError, match=r"overlap|tell the wall"):
        fit_illumination(planes, np.radians([0, 180]), cam)


@pytest.mark.parametrize("args, match", [
    (lambda p, c: ([], [], c), "no images"),
    (lambda p, c: (p, [0.0], c), "rotations"),
    (lambda p, c: (p, [0.0, np.nan, 1.0], c), "finite rotation"),
    (lambda p, c: ([object()] * 3, [0.0, 0.1, 0.2], c), "not a Plane"),
    (lambda p, c: (p, [0.0, 0.3, 0.6], object()), "camera model"),
])
def test_bad_inputs_raise_one_line(small, args, match):
    cam, planes = small
    with pytest.raises(MeasureError, match=match) as ei:
        fit_illumination(*args(planes, cam))
    assert "\n" not in str(ei.value)


def test_bad_angles_raise(small):
    cam, planes = small
    with pytest.raises(IlluminationError, match="angles_deg"):
        fit_illumination(planes, np.radians([-40, 0, 40]), cam, angles_deg=(80, -5))


def test_references():
    assert reference_cos4(0.0) == pytest.approx(1.0)
    assert reference_ftheta(0.0) == pytest.approx(1.0)
    th = math.radians(60)
    assert reference_cos4(th) == pytest.approx(math.cos(th) ** 4)
    assert reference_ftheta(th) == pytest.approx(math.cos(th) * math.sin(th) / th)
    assert reference_cos4(math.radians(100)) == 0.0


# ------------------------------------------------------------------------- slow


@pytest.mark.slow
def test_interval_coverage_over_seeded_sessions():
    """95 % intervals hold the truth in 90–99 % of ≥ 30 seeded sessions (issue 5)."""
    cam, size = _camera(scale=0.5)
    hits, n = 0, 0
    for seed in range(30):
        planes, _ = render(cam, size, PANS, seed=100 + seed)
        prof = fit_illumination(planes, np.radians(PANS), cam, fit_halves=False)
        for a in (80, 88, 90):
            e = prof.at_angles[f"{a}"]
            hits += e["ci95"][0] <= truth(a) <= e["ci95"][1]
            n += 1
    assert 0.90 <= hits / n <= 0.99, hits / n


@pytest.mark.slow
def test_synth_session_raw_green_plane():
    """A measure.synth render (reduced frame), captured as raw, through the fit."""
    from dataclasses import replace

    lens = S.paper_lens("coastal-7.45mm", 2.8)
    camera = replace(S.Camera(capture="dng", supersample=1), width_px=1000, height_px=656,
                     pixel_pitch_mm=0.0236)
    scene = S.Scene(wall_unevenness=0.2, flicker=0.03, seed=3)
    rng = np.random.default_rng(0)
    planes = []
    pans = (-60, -30, 0, 30, 60)
    lins = [S.render_linear("wall", lens, camera, scene, pan_deg=p) for p in pans]
    peak = max(float(np.max(lin["green"])) for lin in lins)
    for lin in lins:
        g = 1 + rng.uniform(-scene.flicker, scene.flicker)
        t = 0.7 * camera.full_well_e / (peak * camera.sensitivity_e)
        m = S.capture(lin, camera, exposure_s=t, rng=rng, gain=g).astype(np.float32)
        g1, g2 = m[0::2, 1::2], m[1::2, 0::2]
        wl, bl = camera.white_level, camera.black_level
        planes.append(_Plane(((g1 + g2) / 2 - bl) / (wl - bl), (g1 < wl) & (g2 < wl),
                             0.5, 0.5, 2.0))
    prof = fit_illumination(planes, np.radians(pans), S.camera_model(lens, camera))
    # synth's reach is along the horizon; ours is the largest field angle measured in the
    # band (off the horizon the frame's corners see further), never beyond the stop
    assert prof.reach_deg <= lens.field_stop_deg
    n = 0
    continued = prof.block["extrapolated_deg"]
    for a in (80, 88, 90, 100):
        e = prof.at_angles[f"{a}"]
        F = float(lens.relative_illumination(math.radians(a)))
        if a in continued:
            # past the measured reach, continued to the field stop's edge: published, and
            # its interval (the neglected curvature in it) holds the truth
            assert a <= prof.block["reach_deg"] + 1e-9
            assert e["ci95"][0] <= F <= e["ci95"][1], (a, e, F)
            assert abs(e["value"] - F) * 100 <= ERR_PP
        elif a > prof.reach_deg:
            assert e is None
        else:
            assert abs(e["value"] - F) * 100 <= ERR_PP
            n += 1
    assert n >= 2


def test_type_b_term_adds_in_quadrature(session):
    """``systematic`` (absolute in F) widens every interval, the values stay."""
    cam, _size, planes, _gains, prof = session
    wide = fit_illumination(planes, np.radians(PANS), cam, systematic=0.002)
    for a in ("80", "88"):
        e0, e1 = prof.at_angles[a], wide.at_angles[a]
        assert e1["value"] == pytest.approx(e0["value"], abs=1e-9)
        w0 = (e0["ci95"][1] - e0["ci95"][0]) / 3.92
        w1 = (e1["ci95"][1] - e1["ci95"][0]) / 3.92
        assert w1 ** 2 == pytest.approx(w0 ** 2 + 0.002 ** 2, rel=0.1)
