"""The illumination stage's steps on their own: basis, normal equations, streaming."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy import sparse
from scipy.interpolate import BSpline

from measure.illumination import fit_illumination
from measure.illumination.binning import Samples
from measure.illumination.design import bspline_rows, falloff_knots, make_design
from measure.illumination.solve import Normal
from measure.model import CameraModel


def test_bspline_rows_match_scipy():
    t = falloff_knots(math.radians(90.3), math.radians(4), math.radians(0.25), math.radians(6))
    x = np.random.default_rng(0).uniform(-0.1, 1.7, 5000)
    x[:3] = [t[3], t[-4], t[10]]          # both ends and a knot
    idx, val = bspline_rows(x, t)
    m = BSpline.design_matrix(np.clip(x, t[3], t[-4]), t, 3)
    assert np.array_equal(idx, m.indices.reshape(-1, 4))
    np.testing.assert_allclose(val, m.data.reshape(-1, 4), atol=1e-14)


def _samples(n=3000, n_img=4, seed=0):
    rng = np.random.default_rng(seed)
    return Samples(log_value=rng.normal(size=n), theta=rng.uniform(0, 1.5, n),
                   psi=rng.uniform(-2, 2, n), elev=rng.uniform(-0.5, 0.5, n),
                   left=rng.random(n) < 0.5, image=rng.integers(0, n_img, n),
                   cluster=rng.integers(0, 50, n), n_blocks=np.full(n_img, n // n_img),
                   weight=rng.uniform(0.2, 1.0, n))


@pytest.mark.parametrize("n_sides,has_wall", [(1, True), (2, True), (1, False)])
def test_normal_matrix_is_the_dense_product(n_sides, has_wall):
    """The block-wise assembly equals AᵀWA formed from the full design matrix."""
    s = _samples()
    d = make_design(s, reach_rad=1.5, n_sides=n_sides, knot_f_rad=math.radians(4),
                    knot_w_rad=math.radians(8), n_images=4, has_wall=has_wall,
                    knot_edge_rad=math.radians(0.25), edge_zone_rad=math.radians(6))
    rows = d.rows(s)
    cols = [rows.f_col, rows.g_col[:, None]] + ([rows.w_col] if has_wall else [])
    vals = [rows.f_val, rows.g_val[:, None]] + ([rows.w_val] if has_wall else [])
    c, v = np.concatenate(cols, axis=1), np.concatenate(vals, axis=1)
    A = sparse.coo_array((v.ravel(), (np.repeat(np.arange(s.theta.size), c.shape[1]),
                                      c.ravel())), shape=(s.theta.size, d.n_params)).toarray()
    w = np.random.default_rng(1).uniform(0.1, 2.0, s.theta.size)
    normal = Normal(rows, d)
    H = normal.matrix(w)
    np.testing.assert_allclose(H, A.T @ (w[:, None] * A), rtol=1e-10, atol=1e-10)
    b = np.arange(d.n_params) * 0.01
    np.testing.assert_allclose(normal.dot(b), A @ b, atol=1e-12)
    np.testing.assert_allclose(normal.tdot(w), A.T @ w, atol=1e-10)
    key = np.random.default_rng(2).integers(0, 7, s.theta.size)
    one_hot = np.eye(7)[key].T                                  # (keys, rows)
    Z = np.random.default_rng(3).normal(size=(d.n_params, 5))
    np.testing.assert_allclose(normal.scores(key, 7, w, Z), one_hot @ (w[:, None] * A) @ Z,
                               rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(rows.dot(np.arange(d.n_params) * 0.01), A @ (np.arange(
        d.n_params) * 0.01), atol=1e-12)
    np.testing.assert_allclose(rows.tdot(w, d.n_params), A.T @ w, atol=1e-10)


@dataclass(frozen=True)
class _Plane:
    data: np.ndarray
    valid: np.ndarray | None
    x0_px: float
    y0_px: float
    step_px: float


def _wall_planes(pans, size=(400, 262)):
    """A cos⁴-ish falloff under a smooth wall, small frames (fast)."""
    w, h = size
    cam = CameraModel((w - 1) / 2 + 1.3, (h - 1) / 2 - 0.7, 0.01, 200.0, 0.4)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    d = cam.directions(xx, yy)
    th = np.arccos(np.clip(d[..., 2], -1, 1))
    F = np.where(th < math.radians(88), np.cos(th * 0.6) ** 2, 0.0)
    rng = np.random.default_rng(3)
    out = []
    for p in pans:
        psi = math.radians(p) + np.arctan2(-d[..., 0], d[..., 2])
        wall = 1 + 0.1 * np.cos(1.5 * psi) * np.cos(2 * d[..., 1])
        v = 0.5 * wall * F + 0.001 + rng.normal(size=F.shape) * 0.002
        out.append(_Plane(np.clip(v, 0, 1).astype(np.float32), None, 0.0, 0.0, 1.0))
    return cam, out


def test_loaders_are_streamed_and_give_the_same_fit():
    """Callables are called once each and give the numbers of the planes themselves."""
    pans = (-40, -20, 0, 20, 40)
    cam, planes = _wall_planes(pans)
    calls = []

    def loader(k):
        def load():
            calls.append(k)
            return planes[k]
        return load

    a = fit_illumination(planes, np.radians(pans), cam, angles_deg=(40, 60), fit_halves=False)
    b = fit_illumination([loader(k) for k in range(len(planes))], np.radians(pans), cam,
                         angles_deg=(40, 60), fit_halves=False)
    assert sorted(calls) == list(range(len(planes)))
    assert a.block == b.block
    np.testing.assert_array_equal(a.relative, b.relative)


def test_store_read_keeps_nothing(tmp_path):
    """ImageStore.read decodes one image, records its hash, and does not hold it."""
    import cv2

    from measure.store import ImageStore

    @dataclass(frozen=True)
    class Shot:
        path: object
        file: str
        exposure_s: float | None = None

    img = (np.arange(64 * 48) % 251).astype(np.uint8).reshape(48, 64)
    f = tmp_path / "wall.png"
    cv2.imwrite(str(f), img)
    store = ImageStore()
    got = store.read(Shot(f, "wall.png"), ("green",))
    assert got.planes["green"].data.shape == (48, 64)
    assert store._decoded == {}
    assert store.sha256(f) == got.sha256


def test_left_right_normal_reuses_the_wall_blocks():
    """The halves' Normal, reusing the symmetric one's wall and gain blocks at the same
    weights, equals a Normal built afresh (and AᵀWA)."""
    s = _samples(seed=4)
    kw = {"reach_rad": 1.5, "knot_f_rad": math.radians(4), "knot_w_rad": math.radians(8),
          "n_images": 4, "has_wall": True, "knot_edge_rad": math.radians(0.25),
          "edge_zone_rad": math.radians(6)}
    d1, d2 = make_design(s, n_sides=1, **kw), make_design(s, n_sides=2, **kw)
    w = np.random.default_rng(2).uniform(0.1, 2.0, s.theta.size)
    sym = Normal(d1.rows(s), d1)
    sym.matrix(w)
    reused = Normal(d2.rows(s), d2, reuse=sym).matrix(w)
    np.testing.assert_allclose(reused, Normal(d2.rows(s), d2).matrix(w), rtol=1e-12,
                               atol=1e-12)
    w2 = w * 1.5                   # other weights: the wall blocks are made again
    np.testing.assert_allclose(Normal(d2.rows(s), d2, reuse=sym).matrix(w2),
                               Normal(d2.rows(s), d2).matrix(w2), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("b", [16, 8, 6])
def test_block_counts_and_sums(b):
    from measure.illumination.binning import _block_counts, _block_sums

    rng = np.random.default_rng(b)
    m = rng.random((5 * b, 7 * b)) < 0.7
    x = rng.random((5 * b, 7 * b)).astype(np.float32)
    assert np.array_equal(_block_counts(m, b), m.reshape(5, b, 7, b).sum(axis=(1, 3)))
    np.testing.assert_allclose(_block_sums(x, b), x.reshape(5, b, 7, b).sum(
        axis=(1, 3), dtype=np.float64), rtol=1e-6)


def test_polar_bins_from_running_sums_equal_the_masked_ones():
    """With a margin > 0 the polar bins' counts and sums from running sums equal those
    from the pixel mask (specks and the dark edge included)."""
    from measure.illumination.binning import _bin_one, _masked_bins, _prefix_bins, zone_radius

    cam, planes = _wall_planes((0,))
    p = planes[0]
    data = p.data.copy()
    data[100:104, 380:383] = 0.0                  # a dark speck near the edge
    geos: dict = {}
    im = _bin_one(_Plane(data, None, 0.0, 0.0, 1.0), 0, cam, geos, r_keep=None, bin_px=16.0,
                  dark_fraction=0.1, zone_deg=7.0)
    r_z = max(zone_radius([(im.geo.rmax, im.nbad, im.b)], cam, 7.0)[0], im.geo.r_keep)
    z = im.geo.zone(r_z, ring_px=0.5, sector_px=48.0)
    for margin, r_stop in ((3.0, None), (5.5, float(np.percentile(z["r"], 90)))):
        a, b = _prefix_bins(im, z, margin, r_stop), _masked_bins(im, z, margin, r_stop)
        assert np.array_equal(a[0], b[0]) and a[0].sum() > 100
        for u, v in zip(a[1:], b[1:], strict=True):
            np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-9)


def test_infinite_pixels_are_not_good():
    """+inf pixels are left out of the blocks as invalid ones are (the fallback pass)."""
    from measure.illumination.binning import _bin_one

    cam, planes = _wall_planes((0,))
    data = planes[0].data.copy()
    bad = np.zeros(data.shape, dtype=bool)
    bad[50:60, 100:140] = True
    inf = data.copy()
    inf[bad] = np.inf
    kw = {"r_keep": None, "bin_px": 16.0, "dark_fraction": 0.1, "zone_deg": 7.0}
    a = _bin_one(_Plane(inf, None, 0.0, 0.0, 1.0), 0, cam, {}, **kw)
    b = _bin_one(_Plane(data, ~bad, 0.0, 0.0, 1.0), 0, cam, {}, **kw)
    assert np.array_equal(a.n, b.n) and np.array_equal(a.nbad, b.nbad)
    np.testing.assert_array_equal(a.mean, b.mean)


def test_cholesky_solves_as_scipys():
    """The numpy Cholesky with block substitution equals scipy's cho_solve; a matrix that
    is not positive definite is an IlluminationError."""
    from scipy.linalg import cho_factor, cho_solve

    from measure.errors import IlluminationError
    from measure.illumination.solve import Cholesky

    rng = np.random.default_rng(5)
    X = rng.normal(size=(900, 250))
    H = X.T @ X + 1e-3 * np.eye(250)
    b = rng.normal(size=(250, 3))
    ref = cho_solve(cho_factor(H, lower=True), b)
    for block in (96, 7, 250):
        np.testing.assert_allclose(Cholesky(H, block=block).solve(b), ref, rtol=1e-9,
                                   atol=1e-12)
    np.testing.assert_allclose(Cholesky(H).solve(b[:, 0]), ref[:, 0], rtol=1e-9, atol=1e-12)
    with pytest.raises(IlluminationError, match="singular"):
        Cholesky(H - 2 * np.eye(250) * np.abs(H).max())


@pytest.mark.parametrize("nu", [1, 2, 3])
def test_spline_derivative_is_scipys(nu):
    """The falloff spline's derivatives (the PSF term) as scipy's BSpline evaluates them."""
    from measure.bspline import spline_derivative

    t = falloff_knots(math.radians(90.3), math.radians(4), math.radians(0.25), math.radians(6))
    c = np.random.default_rng(nu).normal(size=len(t) - 4)
    x = np.r_[np.random.default_rng(0).uniform(t[0], t[-1], 3000), t[3:-3]]
    ref = BSpline(t, c, 3, extrapolate=False).derivative(nu)(x)
    got = spline_derivative(t, c, x, nu)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_the_stage_imports_no_scipy():
    """A fit of small wall pictures in a fresh interpreter leaves no scipy module: the
    stage's imports cost a cold run nothing of SciPy's ~1.2 s."""
    import subprocess
    import sys

    code = """
import math, sys
import numpy as np
from dataclasses import dataclass
from measure.illumination.fit import fit_illumination
from measure.model import CameraModel

@dataclass(frozen=True)
class P:
    data: object
    valid: object
    x0_px: float
    y0_px: float
    step_px: float

w, h = 400, 262
cam = CameraModel((w - 1) / 2 + 1.3, (h - 1) / 2 - 0.7, 0.01, 200.0, 0.4)
yy, xx = np.mgrid[0:h, 0:w].astype(float)
d = cam.directions(xx, yy)
th = np.arccos(np.clip(d[..., 2], -1, 1))
F = np.where(th < math.radians(88), np.cos(th * 0.6) ** 2, 0.0)
rng = np.random.default_rng(3)
pans = (-40, -20, 0, 20, 40)
planes = []
for p in pans:
    psi = math.radians(p) + np.arctan2(-d[..., 0], d[..., 2])
    v = 0.5 * (1 + 0.1 * np.cos(1.5 * psi)) * F + 0.001 + rng.normal(size=F.shape) * 0.002
    planes.append(P(np.clip(v, 0, 1).astype(np.float32), None, 0.0, 0.0, 1.0))
prof = fit_illumination(planes, np.radians(pans), cam, angles_deg=(40, 60))
assert prof.at_angles["40"] is not None
print(sorted(m for m in sys.modules if m.split(".")[0] == "scipy"))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout
