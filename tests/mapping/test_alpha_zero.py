"""Near f-theta (α ≈ 0, pupil at the table's centre): indexing and the fit over many seeds.

There the centre along the tape, the pattern phase and a shift of every label k are one
direction of the model (s = s_c − f·(phase + Δ·k)); only the centre prior fixes it. The
indexing's least squares once wandered along it (seed 10: s_c = +1014 px, labels 43
squares off), so that a few seeds in twenty failed the mapping or published field angles
tens of degrees wrong (issue 19).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from measure.mapping import edge_positions_px, fit_mapping, index_edges, synthetic_edge_sets

PITCH_MM = 0.0118
R_MM = 525.0
SQUARE_DEG = 2.0
F_MM = 7.96
PHI0_DEG = 0.37                 # synthetic_edge_sets' default pattern phase
GEOM = dict(pixel_pitch_mm=PITCH_MM, table_radius_mm=R_MM, square_deg=SQUARE_DEG)
ALPHAS = (0.0, 0.001)
SEEDS = range(30)


def _sets(alpha: float, seed: int, centre_px: float | None = None):
    centre = None if centre_px is None else [centre_px]
    return synthetic_edge_sets(f_mm=F_MM, alpha=alpha, pixel_pitch_mm=PITCH_MM, seed=seed,
                               max_theta_deg=95, centre_s_px=centre)


def _true_k(es, *, alpha: float, centre_px: float) -> np.ndarray:
    """The label of every edge: its nearest true position."""
    k = np.arange(-60, 61)
    s = edge_positions_px(k, phase_rad=math.radians(PHI0_DEG), f_px=F_MM / PITCH_MM,
                          alpha=alpha, s_c_px=centre_px, square_rad=math.radians(SQUARE_DEG),
                          table_radius_mm=R_MM)
    return k[np.argmin(np.abs(es.s_px[:, None] - s[None, :]), axis=1)]


@pytest.mark.parametrize("alpha", ALPHAS)
def test_indexing_near_f_theta_finds_the_true_labels_for_every_seed(alpha):
    # 30 seeds × the centre drawn within ±6 px: every edge indexed to its true k and the
    # start's centre within the prior's reach (the unfixed indexing: up to ±1016 px)
    rng = np.random.default_rng(1234)
    wrong = []
    for seed in SEEDS:
        centre = float(rng.uniform(-6, 6))
        es = _sets(alpha, seed, centre)[0]
        k, ok, x = index_edges(es.s_px, es.polarity, es.sigma_px, **GEOM)
        truth = _true_k(es, alpha=alpha, centre_px=centre)
        if not ok.all() or not np.array_equal(k, truth) or abs(x[2] - centre) > 12:
            wrong.append((seed, int(ok.sum()), round(float(x[2]), 1),
                          int(np.max(np.abs(k - truth)))))
    assert not wrong, f"(seed, edges indexed, s_c px, worst label error): {wrong}"


@pytest.mark.parametrize("alpha, seed", [(0.0, 10), (0.0, 16), (0.001, 10), (0.001, 16)])
def test_fit_near_f_theta_on_the_seeds_that_failed(alpha, seed):
    # the seeds of issue 19 (2–5 of 95 edges used, rms ~85 px, StageError before the fix)
    post = fit_mapping(_sets(alpha, seed), **GEOM, seed=5)
    a = post.block["alpha"]
    assert post.block["edges_used"] >= 93
    assert a["ci95"][0] <= alpha <= a["ci95"][1] and a["ci95"][1] - a["ci95"][0] < 0.03
    assert abs(post.block["focal_length_mm"]["value"] / F_MM - 1) <= 1e-3
    assert post.block["reach_deg"] == pytest.approx(95.0, abs=2.0)


@pytest.mark.slow
@pytest.mark.parametrize("alpha", ALPHAS)
def test_fit_near_f_theta_over_twenty_seeds(alpha):
    # every seed fits (no StageError), with the labels' field angles right; the 95 %
    # interval holds the truth in at least 18 of 20 (binomial: P(< 18 | 95 %) = 7.5 %)
    covered, failed = 0, []
    for seed in range(20):
        post = fit_mapping(_sets(alpha, seed), **GEOM, seed=5)
        a = post.block["alpha"]
        covered += a["ci95"][0] <= alpha <= a["ci95"][1]
        if (post.block["edges_used"] < 93 or a["ci95"][1] - a["ci95"][0] >= 0.03
                or abs(post.block["focal_length_mm"]["value"] / F_MM - 1) > 1e-3
                or abs(post.block["reach_deg"] - 95.0) > 2.0):
            failed.append(seed)
    assert not failed and covered >= 18, (failed, covered)
