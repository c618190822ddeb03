"""Tests of measure.model: r(θ; f, α) for a signed α, its derivative and inverse, CameraModel."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from measure.model import (
    CameraModel,
    direction_from_azimuth_elevation,
    max_theta,
    radius,
    radius_derivative,
    theta_from_radius,
)

RTOL_ROUND_TRIP = 1e-12      # θ → r → θ, relative
ATOL_ROUND_TRIP_RAD = 1e-12
RTOL_NUM_DERIV = 1e-7        # central difference vs analytic derivative
ALPHAS = [-1.0, -0.5, -0.3, -1e-3, -1e-6, -1e-12, 0.0, 1e-12, 1e-6, 1e-3, 0.3, 0.46, 0.7, 1.0, 1.2]
THETA_MAX_RAD = math.radians(120.0)


def _branch_thetas(alpha, n=200):
    top = min(THETA_MAX_RAD, 0.999 * max_theta(alpha))
    return np.linspace(0.0, top, n)


def _reference_radius(theta, f, alpha):
    """Closed forms, straight from CONTRACT.md (no series)."""
    if alpha > 0:
        return f * np.sin(alpha * theta) / alpha
    if alpha < 0:
        return f * np.sinh(-alpha * theta) / (-alpha)
    return f * theta


@pytest.mark.parametrize("alpha", [a for a in ALPHAS if abs(a) >= 1e-3])
def test_radius_matches_closed_forms(alpha):
    th = _branch_thetas(alpha)
    assert_allclose(radius(th, 8.0, alpha), _reference_radius(th, 8.0, alpha), rtol=1e-13,
                    atol=1e-14)


def test_paper_nikon_8mm():
    # c = 17.3, α = 0.46 → f = c·α = 7.958 mm, r(90°) = 11.44 mm (READING-NOTES.md)
    r90 = radius(math.pi / 2, 17.3 * 0.46, 0.46)
    assert r90 == pytest.approx(17.3 * math.sin(0.46 * math.pi / 2), rel=1e-14)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_round_trip_theta_r_theta(alpha):
    th = _branch_thetas(alpha)
    r = radius(th, 7.5, alpha)
    assert_allclose(theta_from_radius(r, 7.5, alpha), th, rtol=RTOL_ROUND_TRIP,
                    atol=ATOL_ROUND_TRIP_RAD)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_round_trip_r_theta_r(alpha):
    th = _branch_thetas(alpha)
    r = radius(th, 3.0, alpha)
    assert_allclose(radius(theta_from_radius(r, 3.0, alpha), 3.0, alpha), r, rtol=1e-12,
                    atol=1e-13)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_derivative_analytic_vs_numeric(alpha):
    th = _branch_thetas(alpha)[1:-1]
    h = 1e-6
    num = (radius(th + h, 5.0, alpha) - radius(th - h, 5.0, alpha)) / (2 * h)
    assert_allclose(radius_derivative(th, 5.0, alpha), num, rtol=RTOL_NUM_DERIV, atol=1e-9)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_monotonic_on_branch(alpha):
    th = _branch_thetas(alpha, 2000)
    r = radius(th, 1.0, alpha)
    assert np.all(np.diff(r) > 0)
    assert np.all(radius_derivative(th, 1.0, alpha) > 0)


def test_odd_in_theta():
    th = np.linspace(0, 2.0, 50)
    for a in (-0.7, 0.0, 1e-7, 0.5):
        assert_allclose(radius(-th, 2.0, a), -radius(th, 2.0, a), rtol=0, atol=0)


@pytest.mark.parametrize("side", [+1.0, -1.0])
def test_alpha_to_zero_is_exact_and_smooth(side):
    th = np.linspace(0, THETA_MAX_RAD, 101)
    f = 8.0
    # exact limit: f·θ
    assert_allclose(radius(th, f, side * 1e-300), f * th, rtol=1e-15, atol=0)
    assert_allclose(radius_derivative(th, f, side * 1e-300), f, rtol=1e-15)
    # smooth: r(α) − fθ follows the leading term −sign(α)·α²θ³/6·f from both sides
    for a in (1e-5, 1e-4, 1e-3, 1e-2):
        lead = -side * a * a * th**3 / 6 * f
        assert_allclose(radius(th, f, side * a) - f * th, lead, rtol=2e-3 * max(a / 1e-3, 1) ** 2,
                        atol=1e-14)


def test_continuous_across_series_threshold():
    # the series is used for |q| < 1e-3 with q = α|α|θ²: evaluate just either side
    th = 1.0
    for sign in (+1, -1):
        q_lo, q_hi = 1e-3 * (1 - 1e-9), 1e-3 * (1 + 1e-9)
        a_lo, a_hi = sign * math.sqrt(q_lo) / th, sign * math.sqrt(q_hi) / th
        ref_lo = _reference_radius(th, 1.0, a_lo)
        ref_hi = _reference_radius(th, 1.0, a_hi)
        assert radius(th, 1.0, a_lo) == pytest.approx(ref_lo, rel=1e-15, abs=0)
        assert radius(th, 1.0, a_hi) == pytest.approx(ref_hi, rel=1e-15, abs=0)
        r = 0.9
        assert theta_from_radius(r, 1.0, a_lo) == pytest.approx(
            theta_from_radius(r, 1.0, a_hi), rel=1e-8)


def test_float32_inputs_give_float64_results():
    th32 = np.linspace(0, 1.5, 64, dtype=np.float32)
    r32 = radius(th32, np.float32(8.0), np.float32(0.46))
    r64 = radius(th32.astype(np.float64), 8.0, float(np.float32(0.46)))
    assert r32.dtype == np.float64
    assert_allclose(r32, r64, rtol=1e-15)
    back = theta_from_radius(r32.astype(np.float32), 8.0, 0.46)
    assert_allclose(back, th32, rtol=0, atol=1e-6)     # float32 radius: ~1e-7 relative


def test_scalars_and_broadcasting():
    assert isinstance(radius(0.5, 8.0, 0.3), float)
    assert isinstance(theta_from_radius(1.0, 8.0, 0.3), float)
    out = radius(np.array([0.1, 0.2]), 8.0, np.array([[0.0], [0.5], [-0.5]]))
    assert out.shape == (3, 2)


def test_inverse_beyond_reach_is_nan():
    assert math.isnan(theta_from_radius(8.0 / 0.5 * 1.0001, 8.0, 0.5))
    assert theta_from_radius(8.0 / 0.5, 8.0, 0.5) == pytest.approx(math.pi)
    assert max_theta(0.5) == pytest.approx(math.pi)
    assert max_theta(0.0) == pytest.approx(math.pi)
    assert max_theta(1.0) == pytest.approx(math.pi / 2)


@settings(max_examples=150, deadline=None)
@given(alpha=st.floats(-1.0, 1.2), u=st.floats(0.0, 1.0), f=st.floats(0.5, 50.0))
def test_property_round_trip_and_derivative(alpha, u, f):
    top = min(THETA_MAX_RAD, 0.999 * max_theta(alpha))
    th = u * top
    r = radius(th, f, alpha)
    assert math.isfinite(r) and r >= 0
    assert theta_from_radius(r, f, alpha) == pytest.approx(th, rel=1e-10, abs=1e-12)
    assert radius_derivative(th, f, alpha) > 0
    # r never falls below the orthographic-side bound nor exceeds the sinh side
    assert radius(th, f, min(alpha + 0.05, 1.2)) <= r + 1e-12 * f


@settings(max_examples=100, deadline=None)
@given(a1=st.floats(-1.0, 1.2), a2=st.floats(-1.0, 1.2), u=st.floats(0.01, 1.0))
def test_property_radius_decreases_with_alpha(a1, a2, u):
    lo, hi = min(a1, a2), max(a1, a2)
    th = u * min(THETA_MAX_RAD, 0.999 * max_theta(hi))
    assert radius(th, 1.0, hi) <= radius(th, 1.0, lo) + 1e-15


@pytest.mark.parametrize("roll_deg", [-5.0, 0.0, 3.0])
@pytest.mark.parametrize("alpha", [-0.3, 0.0, 0.46])
def test_camera_round_trip(roll_deg, alpha):
    cam = CameraModel(centre_x_px=1003.2, centre_y_px=651.7, roll_rad=math.radians(roll_deg),
                      f_px=650.0, alpha=alpha)
    rng = np.random.default_rng(3)
    phi = rng.uniform(-1.5, 1.5, 200)
    elev = rng.uniform(-0.6, 0.6, 200)
    d = direction_from_azimuth_elevation(phi, elev)
    px = cam.project(d)
    assert_allclose(cam.directions(px[:, 0], px[:, 1]), d, atol=1e-10)
    th = np.arccos(np.clip(d[:, 2], -1, 1))
    assert_allclose(cam.field_angle(px[:, 0], px[:, 1]), th, atol=1e-10)


def test_camera_conventions_left_is_left_and_roll_moves_horizon():
    cam = CameraModel(centre_x_px=1000.0, centre_y_px=600.0, roll_rad=0.0, f_px=600.0, alpha=0.3)
    left = cam.project(direction_from_azimuth_elevation(0.5, 0.0))
    assert left[0] < 1000.0 and left[1] == pytest.approx(600.0)
    up = cam.project(direction_from_azimuth_elevation(0.0, 0.3))
    assert up[1] < 600.0                             # y points down
    rolled = CameraModel(1000.0, 600.0, math.radians(4.0), 600.0, 0.3)
    p = rolled.project(direction_from_azimuth_elevation(-0.5, 0.0))  # to the right
    ang = math.atan2(p[1] - 600.0, p[0] - 1000.0)
    assert ang == pytest.approx(math.radians(4.0), abs=1e-12)
    assert cam.project(np.array([0.0, 0.0, 1.0])) == pytest.approx([1000.0, 600.0])
