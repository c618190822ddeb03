"""measure.numerics against scipy (the tests may import scipy; a run does not)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize, special

from measure import numerics as nm
from measure.mapping.forward import Geometry, edge_positions_px

WIDE = np.concatenate([np.linspace(-30.0, 30.0, 120001), np.geomspace(1e-300, 30.0, 4000),
                       -np.geomspace(1e-300, 30.0, 4000),
                       [0.0, 0.46875, -0.46875, 4.0, -4.0, 6.0, 26.543, 26.6]])


def test_erf_matches_scipy_to_double_precision():
    got, want = nm.erf(WIDE), special.erf(WIDE)
    assert np.max(np.abs(got - want)) <= 4e-16
    tiny = np.abs(WIDE) < 1.0
    assert np.max(np.abs(got[tiny] - want[tiny]) / np.maximum(np.abs(want[tiny]), 1e-300)) <= 6e-16


def test_erfc_keeps_its_relative_precision_in_the_tail():
    got = nm.erfc(WIDE)
    libm = np.array([math.erfc(v) for v in WIDE])
    ok = libm > 1e-300
    assert np.max(np.abs(got[ok] - libm[ok]) / libm[ok]) <= 1e-15
    # scipy's own erfc drifts in its tail (5.7e-14 relative at x = 26 against the C library)
    ref = special.erfc(WIDE)
    assert np.max(np.abs(got[ok] - ref[ok]) / ref[ok]) <= 1e-13
    assert nm.erfc(27.0) == 0.0 and nm.erfc(-27.0) == 2.0


def test_erf_and_gauss_is_erf_and_the_exponential():
    x = np.random.default_rng(3).normal(0.0, 4.0, (60, 70))
    e, g = nm.erf_and_gauss(x)
    assert e.shape == g.shape == x.shape
    assert np.max(np.abs(e - special.erf(x))) <= 4e-16
    assert np.array_equal(g, np.exp(-x * x))


def test_special_values_and_scalars():
    assert isinstance(nm.erf(0.5), float) and isinstance(nm.erfc(0.5), float)
    assert math.isnan(nm.erf(np.nan)) and math.isnan(nm.erfc(np.nan))
    assert nm.erf(np.inf) == 1.0 and nm.erf(-np.inf) == -1.0
    assert nm.erfc(np.inf) == 0.0 and nm.erfc(-np.inf) == 2.0
    assert nm.erf(np.zeros((2, 0))).shape == (2, 0)


def test_erfcinv_matches_scipy():
    y = np.concatenate([np.geomspace(1e-300, 1.0, 800), 2.0 - np.geomspace(1e-15, 1.0, 800)])
    got, want = nm.erfcinv(y), special.erfcinv(y)
    assert np.max(np.abs(got - want) / np.maximum(np.abs(want), 1e-300)) <= 1e-14
    assert nm.erfcinv(0.0) == np.inf and nm.erfcinv(2.0) == -np.inf
    assert math.isnan(nm.erfcinv(2.5))


# --- least squares: the callers' kinds of problems --------------------------------------

def _decay(seed=0, outliers=False):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 4.0, 200)
    y = 2.5 * np.exp(-1.3 * t) + 0.4 + 0.02 * rng.standard_normal(t.size)
    if outliers:
        y[::17] += 1.0

    def res(p):
        return p[0] * np.exp(-p[1] * t) + p[2] - y

    def jac(p):
        e = np.exp(-p[1] * t)
        return np.column_stack([e, -p[0] * t * e, np.ones_like(t)])

    return res, jac


@pytest.mark.parametrize("kw, active", [
    ({}, [0, 0, 0]),
    ({"bounds": ([0, 0, 0], [10, 10, 10])}, [0, 0, 0]),                  # bounds inactive
    ({"bounds": ([0, 0, 0], [10, 1.0, 10])}, [0, 1, 0]),                 # the rate held at 1
    ({"bounds": ([0, 0, 0], [np.inf, 1.2, np.inf]), "x_scale": "jac", "max_nfev": 300},
     [0, 1, 0]),
    ({"loss": "soft_l1", "f_scale": 0.05}, [0, 0, 0]),
    ({"loss": "soft_l1", "f_scale": 0.05, "bounds": ([0, 0, 0], [10, 10, 0.3])}, [0, 0, 1]),
])
def test_least_squares_finds_scipys_optimum(kw, active):
    res, _jac = _decay(outliers="loss" in kw)
    want = optimize.least_squares(res, [1.0, 0.5, 0.1], **kw)
    got = nm.least_squares(res, [1.0, 0.5, 0.1], **kw)
    assert got.success and got.status in (1, 2, 3)
    np.testing.assert_allclose(got.x, want.x, rtol=0, atol=2e-6)
    assert got.cost == pytest.approx(want.cost, rel=1e-9)
    np.testing.assert_allclose(got.fun, res(got.x))
    np.testing.assert_allclose(got.jac, want.jac, rtol=0, atol=2e-4 * np.abs(want.jac).max())
    assert list(got.active_mask) == active


def test_least_squares_analytic_jacobian():
    res, jac = _decay()
    fd = nm.least_squares(res, [1.0, 0.5, 0.1])
    an = nm.least_squares(res, [1.0, 0.5, 0.1], jac=jac)
    np.testing.assert_allclose(an.x, fd.x, atol=1e-6)
    np.testing.assert_allclose(an.jac, jac(an.x))


def _edges(n_img=1, seed=1, outliers=0):
    """Edge positions (px) of a fisheye's tape, per image a phase and a centre: the
    indexing and start problems (f_px, α shared)."""
    rng = np.random.default_rng(seed)
    geo = Geometry(square_rad=math.radians(2.0), table_radius_mm=525.0, pupil_offset_mm=0.0)
    k = np.arange(-40, 41)
    truth = dict(f_px=1800.0, alpha=0.42, phase=[0.003, -0.011][:n_img], s_c=[3.0, -5.0][:n_img])
    s = [edge_positions_px(k, phase_rad=ph, f_px=truth["f_px"], alpha=truth["alpha"], s_c_px=sc,
                           square_rad=geo.square_rad, table_radius_mm=525.0, pupil_offset_mm=0.0)
         + 0.03 * rng.standard_normal(k.size)
         for ph, sc in zip(truth["phase"], truth["s_c"], strict=True)]
    for si in s[:1]:
        si[rng.choice(k.size, outliers, replace=False)] += 25.0
    sig = 0.03

    def res(v):
        out = [(si - edge_positions_px(k, phase_rad=v[2 + i], f_px=v[0], alpha=v[1],
                                       s_c_px=v[2 + n_img + i], square_rad=geo.square_rad,
                                       table_radius_mm=525.0, pupil_offset_mm=0.0)) / sig
               for i, si in enumerate(s)]
        return np.concatenate([*out, np.asarray(v[2 + n_img:]) / 10.0])   # the centre prior

    v0 = np.array([1700.0, 0.3, *([0.0] * n_img), *([0.0] * n_img)])
    lo = np.array([1e-9, -1.0, *([-np.inf] * 2 * n_img)])
    hi = np.array([np.inf, 1.2, *([np.inf] * 2 * n_img)])
    return res, v0, (lo, hi)


def test_least_squares_on_an_indexing_fit():
    """One image, soft_l1 with outliers, bounds, x_scale="jac", max_nfev (indexing.py)."""
    res, v0, bounds = _edges(outliers=4)
    kw = dict(bounds=bounds, loss="soft_l1", f_scale=3.0, x_scale="jac", max_nfev=200)
    want = optimize.least_squares(res, v0, **kw)
    got = nm.least_squares(res, v0, **kw)
    assert got.success
    sd = np.sqrt(np.diag(np.linalg.inv(want.jac.T @ want.jac)))
    assert np.max(np.abs(got.x - want.x) / sd) < 1e-4          # the same optimum
    assert got.cost == pytest.approx(want.cost, rel=1e-9)


def test_least_squares_on_a_joint_start():
    """Two images, shared f and α (start.py: bounds, x_scale="jac", max_nfev, Jacobian)."""
    res, v0, bounds = _edges(n_img=2)
    kw = dict(bounds=bounds, x_scale="jac", max_nfev=300)
    want = optimize.least_squares(res, v0, **kw)
    got = nm.least_squares(res, v0, **kw)
    assert got.success
    cov_w = np.linalg.inv(want.jac.T @ want.jac)
    sd = np.sqrt(np.diag(cov_w))
    assert np.max(np.abs(got.x - want.x) / sd) < 1e-4          # the same optimum
    cov_g = np.linalg.inv(got.jac.T @ got.jac)
    np.testing.assert_allclose(np.sqrt(np.diag(cov_g)), sd, rtol=1e-4)
    assert got.cost == pytest.approx(want.cost, rel=1e-10)


def test_least_squares_rejects_bad_input():
    res, _jac = _decay()
    with pytest.raises(ValueError, match="outside the bounds"):
        nm.least_squares(res, [1.0, 0.5, 0.1], bounds=([0, 0, 0.2], [10, 10, 10]))
    with pytest.raises(ValueError, match="unknown loss"):
        nm.least_squares(res, [1.0, 0.5, 0.1], loss="cauchy")
    stopped = nm.least_squares(res, [1.0, 0.5, 0.1], max_nfev=1)
    assert stopped.status == 0 and not stopped.success and stopped.nfev == 1


def test_least_squares_on_a_dark_edge_step():
    """The field stop's blurred step (illumination/binning.py): trend × ½·erfc + floor,
    soft_l1 with a small f_scale, bounds on the edge, its blur and the floor."""
    rng = np.random.default_rng(4)
    r_dark = 900.0
    rw = np.arange(r_dark - 32.0, r_dark + 12.0, 0.5)
    x = (rw - r_dark) / 16.0
    truth = (math.log(0.8), -0.05, -0.01, r_dark - 3.0, math.log(2.5), 0.004)

    def model(q, erfc):
        a0, a1, a2, re, ls, fl = q
        return np.exp(a0 + a1 * x + a2 * x * x) * 0.5 * erfc((rw - re) / (
            math.sqrt(2) * math.exp(ls))) + fl

    pw = model(truth, special.erfc) + 0.002 * rng.standard_normal(rw.size)
    pw[::23] += 0.05
    q0 = np.array([math.log(0.8), 0.0, 0.0, r_dark - 1.0, 0.0, 0.0])
    kw = dict(bounds=([-np.inf] * 3 + [r_dark - 30.0, math.log(0.2), -1.0],
                      [np.inf] * 3 + [r_dark + 10.0, math.log(20.0), 1.0]),
              loss="soft_l1", f_scale=0.01)
    want = optimize.least_squares(lambda q: (model(q, special.erfc) - pw) / 0.8, q0, **kw)
    got = nm.least_squares(lambda q: (model(q, nm.erfc) - pw) / 0.8, q0, **kw)
    assert want.success and got.success
    sd = np.sqrt(np.diag(np.linalg.inv(want.jac.T @ want.jac)))
    assert np.max(np.abs(got.x - want.x) / sd) < 1e-3
    assert got.cost == pytest.approx(want.cost, rel=1e-8)
