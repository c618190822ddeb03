"""The lateral-colour fits' posterior draws: importance sampling from the Laplace proposal."""

from __future__ import annotations

import numpy as np

from measure.mapping.lateral import importance_draws


class _Skewed:
    """A log-posterior in (α, λ): α Gaussian, λ skewed (log of a χ²-like noise scale), so
    the Laplace Gaussian is close but not exact and the weights must correct it."""

    def __init__(self, mean, sd, k):
        self.mean, self.sd, self.k = np.asarray(mean), np.asarray(sd), k

    def log_prob(self, x):
        z = (np.atleast_2d(x) - self.mean) / self.sd
        # λ: k·(z − e^z) peaks at z = 0 with curvature k, a longer tail to negative z
        return -0.5 * z[:, 0] ** 2 + self.k * (z[:, 1] - np.expm1(z[:, 1]))


def test_importance_draws_are_the_posterior_not_its_gaussian():
    rng = np.random.default_rng(3)
    target = _Skewed([0.46, -0.2], [2e-3, 0.1], k=8.0)
    # the target's λ by brute force on a fine grid: its mean and 2.5 / 97.5 % points
    z = np.linspace(-2.5, 1.5, 40001)
    dens = np.exp(8.0 * (z - np.expm1(z)))
    cdf = np.cumsum(dens) / dens.sum()
    lam = -0.2 + 0.1 * z
    want_q = np.interp([0.025, 0.975], cdf, lam)
    # the Laplace covariance at the mode: var(λ) = sd² / k
    cov = np.diag([4e-6, 0.01 / 8.0])
    draws, ess = importance_draws(target, np.array([0.46, -0.2]), cov,
                                  seed=int(rng.integers(1 << 30)), n_proposals=20000,
                                  n_keep=20000)
    assert draws is not None and draws.shape == (20000, 2) and ess > 0.7
    np.testing.assert_allclose(np.quantile(draws[:, 1], [0.025, 0.975]), want_q, atol=4e-3)
    gauss_q = -0.2 + np.array([-1.96, 1.96]) * np.sqrt(0.01 / 8.0)
    assert abs(np.quantile(draws[:, 1], 0.025) - gauss_q[0]) > 0.01   # the skew is seen
    assert abs(np.mean(draws[:, 0]) - 0.46) < 1e-4
    assert abs(np.std(draws[:, 0]) - 2e-3) < 1e-4


def test_importance_draws_give_way_to_a_chain_where_the_proposal_is_poor():
    # the proposal is 20× too narrow: the weights are uneven, so no draws
    target = _Skewed([0.0, 0.0], [1.0, 1.0], k=1.0)
    draws, ess = importance_draws(target, np.zeros(2), np.eye(2) * 2.5e-3, seed=0)
    assert draws is None and ess < 0.5
    # not a covariance at all
    draws, ess = importance_draws(target, np.zeros(2), -np.eye(2), seed=0)
    assert draws is None
