"""The numpy B-spline and bounded least squares of the Debevec fit, against SciPy's."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from measure.bspline import Spline, basis
from measure.numerics import bounded_lstsq


@pytest.mark.parametrize("n_segments", [1, 8, 10])
def test_basis_and_derivatives_match_scipy(n_segments):
    from scipy.interpolate import BSpline

    rng = np.random.default_rng(n_segments)
    t = np.r_[[-3.9] * 3, np.linspace(-3.9, 3.9, n_segments + 1), [3.9] * 3]
    x = np.r_[rng.uniform(-4.5, 4.5, 500), t]            # the knots, the ends and beyond
    assert_allclose(basis(x, t), _scipy_basis(x, t), rtol=0, atol=1e-12)
    c = rng.normal(size=n_segments + 3)
    ours, theirs = Spline(t, c), BSpline(t, c, 3)
    for _ in range(3):
        assert_allclose(ours(x), theirs(x), rtol=1e-12, atol=1e-12)
        ours, theirs = ours.derivative(), theirs.derivative()


def _scipy_basis(x, t):
    from scipy.interpolate import BSpline

    eye = np.eye(t.size - 4)
    return np.stack([BSpline(t, eye[j], 3)(x) for j in range(eye.shape[0])], axis=1)


def test_bounded_lstsq_matches_bvls():
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(3)
    for _ in range(100):
        n = int(rng.integers(4, 17))
        nb = int(rng.integers(1, n))
        A = np.triu(rng.normal(size=(n, n))) + 3 * np.eye(n)
        b = 3 * rng.normal(size=n)
        lb = np.r_[np.zeros(nb), np.full(n - nb, -np.inf)]
        want = lsq_linear(A, b, bounds=(lb, np.inf), method="bvls").x
        got = bounded_lstsq(A, b, np.isfinite(lb))
        assert_allclose(got, want, rtol=0, atol=1e-9)
        assert np.all(got[:nb] >= 0)


def test_response_solve_imports_no_scipy():
    import subprocess
    import sys

    code = ("import sys, measure.response.solve, measure.response.debevec1997; "
            "print(sorted(m for m in sys.modules if m.startswith('scipy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"
