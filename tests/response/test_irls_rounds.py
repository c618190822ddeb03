"""The Debevec fit's reweighting rounds: what the default does, and the convergence rule.

The default (three rounds after the hat-weighted solve) is an early-stopped iteration, not
its fixed point; it is kept on measured grounds (``debevec1997.fit``'s docstring: the
converged curve is better on the s28 bench session's red and blue, worse on the canon-s3
real bracket, and the fixed point depends on the start). These tests hold the rule that
makes convergence measurable: the step each fit reports is the curve's real last move,
and ``tol_ln`` stops at a fixed point to a physical tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest

from measure.response import debevec1997
from measure.response._common import Samples
from measure.response.synthetic import make_bracket

#: 0.2 % in exposure (ln units): below the 0.3–0.5 % rms accuracy of 8-bit curves
CURVE_TOL_LN = 2e-3


def _samples(channel: str, *, read_noise_e: float, n_pixels: int = 4000,
             seed: int = 0) -> tuple[Samples, np.ndarray]:
    """A small JPEG bracket's codes of ``n_pixels`` random pixels (codes 1 … 254 valid) and
    its true log exposure times, s."""
    br = make_bracket(shape=(200, 300), bits=8, seed=seed, read_noise_e=read_noise_e)
    rng = np.random.default_rng(seed)
    pick = rng.choice(200 * 300, size=n_pixels, replace=False)
    codes = np.stack([f.ravel()[pick] for f in br.frames[channel]], axis=1).astype(np.float64)
    valid = (codes >= 1) & (codes <= 254)
    keep = valid.sum(axis=1) >= 2
    codes, valid = codes[keep], valid[keep]
    return (Samples(codes=codes, valid=valid, zmax=255, lo_code=int(codes[valid].min()),
                    hi_code=int(codes[valid].max())),
            np.log(np.asarray(br.exposures_true_s)))


def _curve(f, s: Samples) -> np.ndarray:
    """g(Z) − g(hi) at every fitted code."""
    g = f.g(np.arange(s.lo_code, s.hi_code + 1, dtype=np.float64))
    return g - g[-1]


def test_default_is_three_rounds_and_reports_its_last_move():
    """Three rounds by default; ``step_ln`` is how far the third moved the curve (the
    curve after two rounds against after three, at every fitted code)."""
    s, lt = _samples("red", read_noise_e=4.0)
    free = np.zeros(lt.size, dtype=bool)
    f3 = debevec1997.fit(s, lt.copy(), free)
    f2 = debevec1997.fit(s, lt.copy(), free, max_iter=2)
    assert f3.iterations == 3 and f2.iterations == 2
    moved = float(np.max(np.abs(_curve(f3, s) - _curve(f2, s))))
    assert np.isfinite(f3.step_ln) and f3.step_ln == pytest.approx(moved, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("channel, read_noise_e", [("green", 4.0), ("red", 40.0)])
def test_tolerance_stops_at_a_fixed_point(channel, read_noise_e):
    """With ``tol_ln`` the fit stops once a round moves the curve less than it, before its
    cap, and one more round then moves it by less than a fifth of a percent."""
    s, lt = _samples(channel, read_noise_e=read_noise_e)
    free = np.zeros(lt.size, dtype=bool)
    f = debevec1997.fit(s, lt.copy(), free, max_iter=30, tol_ln=1e-3)
    assert f.step_ln < 1e-3 and f.iterations < 30, (f.iterations, f.step_ln)
    more = debevec1997.fit(s, lt.copy(), free, max_iter=f.iterations + 1)
    assert np.max(np.abs(_curve(more, s) - _curve(f, s))) < CURVE_TOL_LN
