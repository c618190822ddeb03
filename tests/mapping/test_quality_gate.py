"""The mapping's quality gate, reached by a deliberately mis-indexed edge list.

Where the squares are miscounted across a gap (edges too small or hidden in part of the
tape), the edges beyond the gap carry labels k that are off by a whole pair of squares
(polarity still alternates, so nothing but their positions betrays them). The posterior
then cannot fit all edges with one r(θ): the used edges' rms residual is a good part of
a square, and the fit must refuse (``StageError`` naming the image and "could not be
indexed"), never publish a confident wrong mapping. With the gate disabled
(``summary.MAX_RMS_SQUARES`` = ∞) this test fails.
"""

from __future__ import annotations

import numpy as np
import pytest

from measure.errors import StageError
from measure.mapping import indexing
from measure.mapping.posterior import fit_mapping, synthetic_edge_sets

PITCH_MM = 0.0118
GEOM = dict(pixel_pitch_mm=PITCH_MM, table_radius_mm=525.0, square_deg=2.0)


def _edges():
    return synthetic_edge_sets(f_mm=7.958, alpha=0.46, pixel_pitch_mm=PITCH_MM, noise_px=0.02,
                               max_theta_deg=95.0, centre_s_px=[1.5], seed=4)


def test_clean_edges_pass_the_gate():
    post = fit_mapping(_edges(), **GEOM, seed=0)
    assert abs(post.block["alpha"]["value"] - 0.46) < 0.002
    assert post.block["edge_residual_rms_px"] < 0.05


def test_miscounted_squares_are_refused(monkeypatch):
    true_index = indexing.index_edges

    def miscounted(s_px, polarity, sigma_px, **kw):
        k, ok, x = true_index(s_px, polarity, sigma_px, **kw)
        s = np.asarray(s_px, float)
        beyond = s > 0.45 * np.nanmax(s)      # a gap at 45 % of the radius on one side
        return np.where(beyond, k + 2 * np.sign(k), k), ok, x

    monkeypatch.setattr(indexing, "index_edges", miscounted)
    with pytest.raises(StageError, match="could not be indexed"):
        fit_mapping(_edges(), **GEOM, seed=0)
