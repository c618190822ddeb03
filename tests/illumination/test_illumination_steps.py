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
    H = Normal(rows, d).matrix(w)
    np.testing.assert_allclose(H, A.T @ (w[:, None] * A), rtol=1e-10, atol=1e-10)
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
