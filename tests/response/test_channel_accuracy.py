"""Red and blue against the renderer's truth (the benchmark grades green; these the others).

Each bracket is rendered once (session-scoped) and solved in all three channels; the red and
blue curves are graded as ``benchmarks/bench_response.py`` grades them: relative rms
linearisation error over codes 5–95 % of the range, inside each channel's valid range (blue
never reaches the top codes in these scenes), the curve's scale removed.

Each tolerance is the figure measured on the tree of 2026-12-17 (``debevec1997``, three
reweighting rounds) times a margin, so that a tenfold regression fails while the noise of
a changed sample or solve does not. The dark bracket (read noise 40 e⁻) is the one whose
red fixed point depends on the start (``debevec1997.fit``): its margin is smaller.
"""

from __future__ import annotations

import numpy as np
import pytest

from measure.response import solve_response
from measure.response.synthetic import make_bracket

#: (bracket, channel) → (measured rms, tolerance), relative; measured with
#: ``pytest tests/response/test_channel_accuracy.py`` (the asserted values printed on failure)
TOLERANCE = {
    ("jpeg8", "red"): (0.00269, 0.0060),    # measured 0.269 % rms: tolerance 2.2×
    ("jpeg8", "blue"): (0.00690, 0.0140),   # measured 0.690 %: 2×
    ("scan16", "red"): (0.00142, 0.0035),   # measured 0.142 %: 2.5×
    ("scan16", "blue"): (0.00120, 0.0030),  # measured 0.120 %: 2.5×
    ("dark8", "red"): (0.01730, 0.0300),    # measured 1.730 %: 1.7× (3 rounds from the hat)
    ("dark8", "blue"): (0.03910, 0.0600),   # measured 3.910 %: 1.5×
}

BRACKETS = {
    "jpeg8": dict(shape=(240, 360), bits=8, seed=21),
    "scan16": dict(shape=(240, 360), bits=16, seed=21),
    "dark8": dict(shape=(200, 300), bits=8, seed=22, read_noise_e=40.0),
}


@pytest.fixture(scope="session")
def solved():
    """Each bracket and its three-channel curve, rendered and solved once."""
    out = {}
    for name, kw in BRACKETS.items():
        br = make_bracket(**kw)
        out[name] = br, solve_response(br.frames, br.exposures_nominal_s, bits=kw["bits"])
    return out


def channel_rms(curve, br, channel: str, bits: int) -> float:
    """Relative rms error of ``channel``'s exposure per code against the truth, codes 5–95 %
    of the range within the channel's valid range, the scale removed."""
    zmax = 2 ** bits - 1
    lo, hi = curve.valid_range[channel]
    sel = (curve.codes >= max(lo, 0.05 * zmax)) & (curve.codes <= min(hi, 0.95 * zmax))
    e = curve.exposure[channel][sel]
    assert np.all(np.isfinite(e)) and np.all(e > 0), channel
    lr = np.log(e / br.true_exposure(curve.codes[sel]))
    rel = np.exp(lr - lr.mean()) - 1.0
    return float(np.sqrt(np.mean(rel ** 2)))


@pytest.mark.parametrize("name, channel", sorted(TOLERANCE))
def test_red_and_blue_against_truth(solved, name, channel):
    """Red and blue within their tolerance of the truth; a tenfold regression fails."""
    br, curve = solved[name]
    measured, tol = TOLERANCE[(name, channel)]
    assert 10 * measured > tol  # the tolerance catches a tenfold regression
    rms = channel_rms(curve, br, channel, BRACKETS[name]["bits"])
    assert rms <= tol, (name, channel, rms)
