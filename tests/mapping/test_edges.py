"""Sub-pixel checker edges (measure.edges) against the renderer's analytic edge truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose

from measure import synth as S
from measure.errors import TapeNotFound
from measure.ingest.decode import Plane, read_image
from measure.mapping.edges import EdgeSet, find_edges, step_model
from measure.mapping.geometry import find_geometry

# the brief's accuracy targets (2000×1312 frames: benchmarks/bench_edges.py) hold here for
# 16-bit and JPEG; the raw case is a half-size frame seen through the half-resolution green
# plane, 4× fewer pixels per edge than the brief's frame, so its noise-limited figure is 2×
RMS_TOL_PX = {"tiff16": 0.03, "dng": 0.05, "jpeg": 0.08}
MAX_TOL_PX = 0.12        # no edge may be further than this from its truth (no false edges)
MISSED_MAX = 6           # resolvable edges that may be skipped (2-3 per side at the stop)
CHI_RANGE = (0.4, 3.0)   # rms of error/σ: the quoted σ must be honest to a factor ~2-3

SMALL = dict(width_px=1000, height_px=656, pixel_pitch_mm=0.0236, supersample=2)
CASES = {
    # 16-bit, the paper's Nikon-like α, circle cut top and bottom
    "tiff16": (S.Lens(), S.Camera(**SMALL, capture="tiff16", roll_deg=3.0,
                                  centre_offset_px=(2.3, -1.7)), S.Scene()),
    # raw: green plane at half resolution; a 220° lens, α = 0.7, roll −5°
    "dng": (S.Lens(alpha=0.7, f_mm=7.8, field_stop_deg=110.0),
            S.Camera(**SMALL, capture="dng", roll_deg=-5.0, centre_offset_px=(-4.2, 3.1)),
            S.Scene(phase_deg=0.9)),
    # 8-bit JPEG linearised by the true response; sinh branch α = −0.3
    "jpeg": (S.Lens(alpha=-0.3, f_mm=6.0, field_stop_deg=95.0),
             S.Camera(**SMALL, capture="jpeg", roll_deg=1.5, centre_offset_px=(1.1, 2.6)),
             S.Scene(phase_deg=1.4)),
}


def synthetic_plane(lens, camera, scene, *, tmp, seed=0, pan_deg=0.0) -> Plane:
    """Render, capture and read back one mapping frame; a linear green plane."""
    lin = S.render_linear("mapping", lens, camera, scene, pan_deg=pan_deg, channels=("green",))
    # pixels beyond the model's largest radius (α > 0) come back NaN: they are dark
    lin = {k: np.nan_to_num(v, nan=0.0) for k, v in lin.items()}
    rng = np.random.default_rng(seed)
    peak = float(np.percentile(lin["green"], 99.5))
    exposure = 0.6 * camera.full_well_e / (peak * camera.sensitivity_e)  # whites at 60 %
    codes = S.capture(lin, camera, exposure_s=exposure, rng=rng)
    if camera.capture == "dng":
        path = tmp / f"m{seed}.dng"
        S.write_dng(path, codes, black_level=camera.black_level,
                    white_level=camera.white_level, exposure_s=exposure, f_number=5.6)
        return read_image(path, channels=("green",)).planes["green"]
    if camera.capture == "jpeg":
        path = tmp / f"m{seed}.jpg"
        S.write_jpeg(path, codes, exposure_s=exposure, f_number=5.6,
                     quality=camera.jpeg_quality)
        pl = read_image(path, channels=("green",)).planes["green"]
        table = np.asarray(S.response_curve_truth(camera)["relative_exposure"], np.float32)
        codes8 = np.asarray(pl.data)
        data = table[codes8]
        data[codes8 >= 255] = np.nan                 # saturated: unusable
        return Plane(data, None, pl.x0_px, pl.y0_px, pl.step_px)
    c = codes if codes.ndim == 2 else codes[..., 1]
    data = c.astype(np.float32) / 65535
    data[c >= 65535] = np.nan
    return Plane(data, None, 0.0, 0.0, 1.0)


def edge_errors(es: EdgeSet, lens, camera, scene):
    """Signed error of every found edge vs the nearest analytic edge, and that truth."""
    tr = S.edge_truth(lens, camera, scene)
    tr = tr[tr.visible].reset_index(drop=True)
    cam = S.camera_model(lens, camera)
    xy = es.xy_px()
    c, s = math.cos(cam.roll_rad), math.sin(cam.roll_rad)
    s_found = c * (xy[:, 0] - cam.centre_x_px) + s * (xy[:, 1] - cam.centre_y_px)
    d = s_found[:, None] - tr.s_px.to_numpy()[None, :]
    j = np.argmin(np.abs(d), axis=1)
    return d[np.arange(s_found.size), j], tr, j


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("edges")
    out = {}
    for name, (lens, camera, scene) in CASES.items():
        pl = synthetic_plane(lens, camera, scene, tmp=tmp)
        g = find_geometry(pl, width_px=camera.width_px, height_px=camera.height_px)
        out[name] = (pl, g)
    return out


@pytest.mark.parametrize("name", list(CASES))
def test_edge_positions_match_truth(frames, name):
    lens, camera, scene = CASES[name]
    pl, g = frames[name]
    es = find_edges(pl, g, image="mapping/m00.jpg")
    err, tr, j = edge_errors(es, lens, camera, scene)
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert rms <= RMS_TOL_PX[name], f"{name}: rms {rms:.4f} px"
    # no false edge: each is within MAX_TOL_PX (or 4σ, for the few uncertain ones at the
    # rim of a 220° lens) of a true edge
    assert np.all(np.abs(err) <= np.maximum(MAX_TOL_PX, 4 * es.sigma_px))
    assert len(np.unique(j)) == es.n                  # one truth per edge, none twice
    # every edge that the plane resolves (squares ≥ 3 plane pixels) must be found
    gaps = np.diff(tr.s_px.to_numpy())
    gap = np.minimum(np.r_[np.inf, gaps], np.r_[gaps, np.inf])
    resolvable = int((gap >= 3 * pl.step_px).sum())
    assert es.n >= resolvable - MISSED_MAX, f"{name}: {es.n} of {resolvable} edges"
    # polarity: the renderer's +1 (black on the larger-azimuth side) is dark → bright in s
    assert_allclose(es.polarity, tr.polarity.to_numpy()[j])
    chi = float(np.sqrt(np.mean((err / es.sigma_px) ** 2)))
    assert CHI_RANGE[0] < chi < CHI_RANGE[1], f"{name}: chi {chi:.2f}"
    assert np.all(np.diff(es.s_px) > 0)
    assert np.all((es.s_px >= g.s_min_px) & (es.s_px <= g.s_max_px))
    assert np.all(es.contrast > 0.5)
    assert es.image == "mapping/m00.jpg" and es.channel == "green"


def test_k_hint_counts_edges_across_gaps(frames):
    pl, g = frames["tiff16"]
    es = find_edges(pl, g)
    lens, camera, scene = CASES["tiff16"]
    _err, tr, j = edge_errors(es, lens, camera, scene)
    k_true = tr.k.to_numpy()[j]
    # s grows toward −azimuth: k decreases along s
    assert_allclose(k_true[0] - k_true, es.k_hint)


def test_occluded_and_saturated_squares_are_skipped(frames):
    lens, camera, scene = CASES["tiff16"]
    pl, g = frames["tiff16"]
    data = np.array(pl.data, dtype=np.float32)
    valid = np.ones(data.shape, bool)
    tr = S.edge_truth(lens, camera, scene)
    tr = tr[tr.visible].reset_index(drop=True)
    # an occluder: a mid-gray blob over three squares right of the centre
    x_occ = tr.x_px.to_numpy()[(tr.s_px > 150) & (tr.s_px < 185)]
    x_lo, x_hi = x_occ.min() - 3, x_occ.max() + 3
    y_mid = float(np.mean(tr.y_px[(tr.s_px > 150) & (tr.s_px < 185)]))
    yy, xx = np.mgrid[0:data.shape[0], 0:data.shape[1]]
    occ = (xx > x_lo) & (xx < x_hi) & (np.abs(yy - y_mid) < 25)
    data[occ] = 0.3 * np.nanmax(data)
    # saturated: pixels masked invalid over two squares left of the centre
    sat = (xx > 300) & (xx < 320) & (np.abs(yy - 320) < 25)
    valid[sat] = False
    before = np.array(pl.data, copy=True)
    mod = Plane(data, valid, pl.x0_px, pl.y0_px, pl.step_px)
    es = find_edges(mod, g)
    assert_allclose(np.asarray(pl.data), before)        # inputs never modified
    err, _tr, _j = edge_errors(es, lens, camera, scene)
    assert np.abs(err).max() <= MAX_TOL_PX                # no false edge at the occluder
    assert float(np.sqrt(np.mean(err ** 2))) <= RMS_TOL_PX["tiff16"]
    xy = es.xy_px()
    assert not np.any((xy[:, 0] > x_lo + 2) & (xy[:, 0] < x_hi - 2))
    assert es.n >= len(tr) - MISSED_MAX - 8
    assert len(es.rejected_s_px) >= 2


def test_low_contrast_and_noise(tmp_path):
    lens = S.Lens()
    camera = S.Camera(**SMALL, capture="tiff16", read_noise_e=120.0, roll_deg=-2.0)
    scene = S.Scene(black_reflectance=0.5, white_reflectance=0.7)   # contrast 0.17
    pl = synthetic_plane(lens, camera, scene, tmp=tmp_path, seed=3)
    g = find_geometry(pl, width_px=camera.width_px, height_px=camera.height_px)
    es = find_edges(pl, g)
    err, tr, _j = edge_errors(es, lens, camera, scene)
    assert es.n >= 0.8 * len(tr)
    assert np.abs(err).max() <= 3 * MAX_TOL_PX
    chi = float(np.sqrt(np.mean((err / es.sigma_px) ** 2)))
    assert CHI_RANGE[0] < chi < CHI_RANGE[1]


def test_no_tape_raises(frames):
    pl, g = frames["tiff16"]
    rng = np.random.default_rng(5)
    flat = Plane(np.full(pl.data.shape, 0.4, np.float32)
                 + rng.normal(0, 0.002, pl.data.shape).astype(np.float32), None, 0.0, 0.0, 1.0)
    with pytest.raises(TapeNotFound, match=r"no checker tape found in mapping/m00\.jpg"):
        find_edges(flat, g, image="mapping/m00.jpg")
    with pytest.raises(TapeNotFound, match=r"no checker tape found in mapping/m07\.jpg"):
        find_edges(pl, replace(g, s_min_px=5.0, s_max_px=4.0), image="mapping/m07.jpg")


def test_step_model_limits():
    u = np.linspace(-5, 5, 201)
    # odd, bounded, monotone
    assert_allclose(step_model(u, 0.7, 1.0), -step_model(-u, 0.7, 1.0), atol=1e-15)
    assert np.all(np.diff(step_model(u, 0.7, 1.0)) > 0)
    # a tiny footprint is the plain erf step
    from scipy.special import erf
    assert_allclose(step_model(u, 0.7, 1e-4), erf(u / (math.sqrt(2) * 0.7)), atol=1e-8)
    # the footprint average equals a numerical average of the erf over the pixel
    v = np.linspace(-0.5, 0.5, 2001)
    num = np.trapezoid(erf((0.3 + v) / (math.sqrt(2) * 0.4)), v)
    assert_allclose(step_model(0.3, 0.4, 1.0), num, rtol=1e-6)


def test_frame_edges_give_no_edges(frames):
    """A crop through the tape as its own frame (no circle): the frame's sides are not edges."""
    lens, camera, scene = CASES["tiff16"]
    pl, _g = frames["tiff16"]
    i0, j0, h, w = 200, 203, 256, 597
    crop = Plane(np.array(pl.data[i0:i0 + h, j0:j0 + w]), None, 0.0, 0.0, 1.0)
    g = find_geometry(crop, width_px=w, height_px=h)
    es = find_edges(crop, g)
    # back to the full frame's coordinates for the truth
    shifted = replace(es, origin_x_px=es.origin_x_px + j0, origin_y_px=es.origin_y_px + i0)
    err, tr, _j = edge_errors(shifted, lens, camera, scene)
    assert np.abs(err).max() <= MAX_TOL_PX
    assert float(np.sqrt(np.mean(err ** 2))) <= RMS_TOL_PX["tiff16"]
    inside = tr[(tr.x_px > j0 + 8) & (tr.x_px < j0 + w - 9)]
    assert es.n >= len(inside) - 2


def test_one_side_of_the_tape_only(frames):
    """The tape covered left of the centre (a gray board): the line and the right-hand edges
    are still found, nothing on the covered side."""
    lens, camera, scene = CASES["tiff16"]
    pl, _g = frames["tiff16"]
    data = np.array(pl.data, dtype=np.float32)
    cam = S.camera_model(lens, camera)
    yy, xx = np.mgrid[0:data.shape[0], 0:data.shape[1]]
    cover = (xx < cam.centre_x_px - 20) & (np.abs(yy - cam.centre_y_px) < 60)
    data[cover] = 0.25 * np.nanmax(data)
    mod = Plane(data, None, 0.0, 0.0, 1.0)
    g = find_geometry(mod, width_px=camera.width_px, height_px=camera.height_px)
    assert abs(math.degrees(g.roll_rad - cam.roll_rad)) < 0.05
    es = find_edges(mod, g)
    err, tr, _j = edge_errors(es, lens, camera, scene)
    assert np.abs(err).max() <= MAX_TOL_PX
    assert np.all(es.xy_px()[:, 0] > cam.centre_x_px - 20)
    assert es.n >= int((tr.x_px > cam.centre_x_px - 10).sum()) - MISSED_MAX


def test_row_fraction_knob(frames):
    """Fewer rows across the tape: the same edges, a little noisier; nonsense is refused."""
    name = next(iter(CASES))
    lens, camera, scene = CASES[name]
    pl, g = frames[name]
    full = find_edges(pl, g)
    thin = find_edges(pl, g, row_fraction=0.3)
    err, *_ = edge_errors(thin, lens, camera, scene)
    assert float(np.sqrt(np.mean(err ** 2))) <= 2 * RMS_TOL_PX[name]
    assert abs(thin.n - full.n) <= 2
    assert np.median(thin.sigma_px) > np.median(full.sigma_px)  # fewer pixels per edge
    with pytest.raises(ValueError, match="row_fraction"):
        find_edges(pl, g, row_fraction=1.5)


# ---- the steps on their own (measure.mapping.stepfit, the screening, the k hints)


def test_fit_steps_recovers_a_modelled_edge():
    from measure.mapping.stepfit import fit_steps, model_and_jacobian
    rng = np.random.default_rng(3)
    s, t = np.meshgrid(np.arange(-6.0, 6.01), np.arange(-4.0, 4.01))
    s, t = s.ravel()[None, :] + 100.0, t.ravel()[None, :]
    truth = np.array([[100.37, 0.01, np.log(0.9), 0.5, 0.4, 0.02, 0.003]])
    args = (np.array([100.0]), np.array([6.0]), 1.0, np.array([-1e9]), np.array([1e9]))
    z, _j = model_and_jacobian(truth, s, t, *args, np.ones(1))
    z = z + rng.normal(0, 0.002, z.shape)
    p0 = np.array([[100.0, 0.0, np.log(0.8), 0.5, 0.3, 0.0, 0.0]])
    fit = fit_steps(p0, s, t, z, np.ones_like(z), args[0], args[1], args[2], args[3], args[4],
                    free=range(7))
    sigma = math.sqrt(fit.cov[0, 0, 0])
    assert fit.ok[0] and abs(fit.p[0, 0] - 100.37) < 4 * sigma and sigma < 0.01


def test_k_hints_count_across_gaps():
    from measure.mapping.edges import k_hints
    s = np.r_[np.arange(0, 50, 5.0), np.arange(65, 100, 5.0)]   # three edges missing
    assert k_hints(s).tolist() == [*range(10), *range(13, 20)]


def test_screen_edges_gives_the_first_reason():
    from measure.mapping.edges import screen_edges
    n = 12
    s0 = np.arange(n) * 10.0
    kw = dict(ok=np.ones(n, bool), frac=np.ones(n), n_obs=np.full(n, 50), s0=s0, s_c=s0,
              hw=np.full(n, 5.0), s_lo=-1.0, s_hi=200.0, b=np.ones(n), sign=np.ones(n),
              wfit=np.full(n, 0.8), sig=np.full(n, 0.01), contrast=np.full(n, 0.8),
              lv_lo=np.full(n, 0.1), lv_hi=np.full(n, 0.9))
    assert (screen_edges(**kw) == "").all()
    kw["frac"] = kw["frac"].copy()
    kw["frac"][2] = 0.5
    kw["sig"] = kw["sig"].copy()
    kw["sig"][2] = kw["sig"][7] = 0.2                         # 20× its neighbours
    kw["lv_lo"] = kw["lv_lo"].copy()
    kw["lv_lo"][5] = 0.6                                      # dark side too bright: occluded
    why = screen_edges(**kw)
    assert why[2].startswith("window mostly invalid") and why[7].startswith("fits far worse")
    assert why[5].startswith("levels unlike") and (why[[0, 1, 3, 4, 6, 8, 9, 10, 11]] == "").all()


@pytest.mark.parametrize("distance", [1, 2, 3, 7])
def test_find_peaks_matches_scipy(distance):
    """The numpy peak pick gives scipy.signal.find_peaks' peaks: noise, smoothed noise with
    flat tops (quantised), and a derivative-like profile of many edges."""
    from scipy import ndimage, signal

    from measure.mapping.edges import find_peaks
    rng = np.random.default_rng(distance)
    sm = ndimage.gaussian_filter1d(rng.standard_normal(4000), 2.0)
    s = np.arange(3000) * 0.5
    prof = np.abs(np.cos(s / 9.0)) ** 8 + 0.02 * rng.standard_normal(s.size)
    for x in (rng.standard_normal(500), np.round(sm * 20) / 20, sm, prof):
        h = float(np.percentile(x, 60))
        want, _ = signal.find_peaks(x, height=h, distance=distance)
        assert_allclose(find_peaks(x, height=h, distance=distance), want)
    assert find_peaks(np.zeros(10), height=0.0, distance=2).size == 0
    assert find_peaks(np.array([1.0]), height=0.0).size == 0
