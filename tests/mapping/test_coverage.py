"""Interval honesty of the mapping posterior: coverage and calibration over seeded fits.

A 95 % interval is honest when it holds the truth in about 95 % of repeats *and* is no
wider than the scatter it claims (the mrcal idea: the predicted uncertainty must match the
scatter over noisy repeats). Both are checked through the standardised error
z = (estimate − truth) / σ, σ = half the 95 % interval / 1.96: over honest repeats
rms(z) ≈ 1. Intervals three times too wide give rms(z) ≈ 0.33 and fail the lower bound;
three times too narrow, ≈ 3, and fail the upper bound and the coverage.

The fast form (12 seeded edge lists, the default run) bounds rms(z) to [0.6, 1.7] (the
rms of 12 honest z scatters by about ±20 %) and asks 10 of 12 intervals to hold the truth;
the full form (60 seeds, ``-m slow``, CI) asks 90–99 % coverage and rms(z) in [0.75, 1.35].
Measured (rng seed 5, first 16): rms(z) 1.10 for α, 1.18 for f, 15 of 16 held.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from measure.mapping.posterior import fit_mapping, synthetic_edge_sets
from measure.model import radius

PITCH_MM = 0.0118
GEOM = dict(pixel_pitch_mm=PITCH_MM, table_radius_mm=525.0, square_deg=2.0)


def _draw_lens(rng) -> tuple[float, float, float]:
    """α in [−0.3, 0.7], a field of 90–110° (inside the sine's fold), f that fits 1000 px."""
    alpha = rng.uniform(-0.3, 0.7)
    half = rng.uniform(90.0, 110.0)
    if alpha > 0:
        half = min(half, 0.97 * math.degrees(math.pi / 2 / alpha))
    f_max = 0.97 * 1000 * PITCH_MM / radius(math.radians(half), 1, alpha)
    return alpha, min(rng.uniform(6.0, 10.0), f_max), half


def standardised_errors(n: int, *, rng_seed: int = 5) -> dict[str, np.ndarray]:
    """z of α and f over ``n`` seeded synthetic edge lists (noise 0.01–0.05 px), with
    the true α and the raw errors of α and f (relative)."""
    rng = np.random.default_rng(rng_seed)
    z: dict[str, list[float]] = {"alpha": [], "f": [], "alpha_true": [], "d_alpha": [],
                                 "df_rel": []}
    for i in range(n):
        alpha, f_mm, half = _draw_lens(rng)
        sets = synthetic_edge_sets(f_mm=f_mm, alpha=alpha, pixel_pitch_mm=PITCH_MM,
                                   noise_px=rng.uniform(0.01, 0.05), phi0_deg=rng.uniform(-2, 2),
                                   centre_s_px=[rng.uniform(-6, 6)], max_theta_deg=half,
                                   s_range_px=(-1000, 1000), seed=int(rng.integers(1 << 31)))
        post = fit_mapping(sets, **GEOM, seed=i)
        assert post.converged
        for key, est, truth in (("alpha", post.block["alpha"], alpha),
                                ("f", post.block["focal_length_mm"], f_mm)):
            sigma = (est["ci95"][1] - est["ci95"][0]) / 2 / 1.96
            z[key].append((est["value"] - truth) / sigma)
        z["alpha_true"].append(alpha)
        z["d_alpha"].append(post.block["alpha"]["value"] - alpha)
        z["df_rel"].append(post.block["focal_length_mm"]["value"] / f_mm - 1)
    return {k: np.asarray(v) for k, v in z.items()}


def _check(z: np.ndarray, *, rms_band: tuple[float, float], min_cover: float,
           max_cover: float, label: str) -> None:
    rms = float(np.sqrt(np.mean(z**2)))
    cover = float(np.mean(np.abs(z) <= 1.96))
    assert rms_band[0] <= rms <= rms_band[1], (
        f"{label}: rms of the standardised errors {rms:.2f} outside {rms_band} "
        f"(intervals {'too wide' if rms < rms_band[0] else 'too narrow'})")
    assert min_cover <= cover <= max_cover, f"{label}: 95 % coverage {cover:.2f}"


@pytest.fixture(scope="module")
def fast_z():
    return standardised_errors(12)


@pytest.mark.parametrize("key", ["alpha", "f"])
def test_intervals_are_calibrated_fast(fast_z, key):
    _check(fast_z[key], rms_band=(0.6, 1.7), min_cover=10 / 12, max_cover=1.0, label=key)


@pytest.fixture(scope="module")
def full_z():
    return standardised_errors(60, rng_seed=77)


@pytest.mark.slow
@pytest.mark.parametrize("key", ["alpha", "f"])
def test_intervals_are_calibrated_over_sixty_seeds(full_z, key):
    _check(full_z[key], rms_band=(0.75, 1.35), min_cover=0.90, max_cover=0.99, label=key)


@pytest.mark.slow
def test_accuracy_over_sixty_seeds(full_z):
    """α within 0.002 away from α = 0 and f within 0.1 % everywhere. Near α = 0 the edges
    measure α·|α| (r = fθ(1 − α|α|θ²/6 + …)), so α itself is known only to ~√(σ of α|α|):
    there the intervals, not the target, are what holds (checked above)."""
    far = np.abs(full_z["alpha_true"]) >= 0.05
    assert np.max(np.abs(full_z["d_alpha"][far])) <= 0.002
    assert np.max(np.abs(full_z["df_rel"])) <= 1e-3
