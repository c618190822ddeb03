"""The sampler: emcee from the least-squares start, run until it has converged.

An independence Metropolis move (a multivariate t, ν = 8, fitted to the ensemble during an
adaptive burn-in, then fixed) mixed with emcee's DEMove; every step evaluates the
log-posterior of all walkers in one vectorised call (``vectorize=True``). Convergence: a
production chain of at least 50 integrated autocorrelation times
(``get_autocorr_time(tol=0)``), grown in chunks up to ``max_steps``.
"""

from __future__ import annotations

import math

import numpy as np

from measure.errors import StageError
from measure.mapping._emcee import emcee
from measure.mapping.likelihood import EdgeLikelihood

__all__ = ["MIN_TAU_MULTIPLE", "run_sampler"]

MIN_TAU_MULTIPLE = 50.0            # chain length ≥ 50 autocorrelation times
_T_DF = 8.0                        # degrees of freedom of the independence proposal
_PROPOSAL_WIDEN = 1.15             # proposal scale over the posterior's
_DE_FRACTION = 0.15                # share of DEMove steps in the move mixture
_MAX_SAMPLES = 2000                # posterior draws kept (thinned)


class _IndependenceMove(emcee.moves.MHMove):
    """Metropolis–Hastings with a fixed multivariate-t proposal (an independence sampler).

    The proposal is the Laplace approximation of the posterior (re-estimated from the
    burn-in ensemble), widened and heavy-tailed, so the acceptance is high and the chain
    mixes in a few steps. It is mixed with emcee's DEMove for robustness.
    """

    def __init__(self, mean, cov, df: float = _T_DF):
        self.df = df
        self.set(mean, cov)
        super().__init__(self._propose)

    def set(self, mean, cov):
        self.mean = np.asarray(mean, float)
        self.chol = np.linalg.cholesky(cov)
        self.icov_chol = np.linalg.inv(self.chol)

    def logq(self, x):
        z = (x - self.mean) @ self.icov_chol.T
        return -0.5 * (self.df + z.shape[1]) * np.log1p(np.sum(z * z, axis=1) / self.df)

    def _propose(self, coords, random):
        n, p = coords.shape
        z = random.standard_normal((n, p))
        u = random.chisquare(self.df, n)
        new = self.mean + (z @ self.chol.T) * np.sqrt(self.df / u)[:, None]
        return new, self.logq(coords) - self.logq(new)


def _safe_cov(cov, scales):
    """A positive-definite covariance: ``cov`` if usable, else diag(scales²)."""
    p = len(scales)
    c = np.asarray(cov, float) if cov is not None else None
    if c is None or c.shape != (p, p) or not np.all(np.isfinite(c)):
        return np.diag(np.square(scales))
    c = 0.5 * (c + c.T)
    sd = np.sqrt(np.clip(np.diag(c), 0, None))
    sd_cap = np.minimum(np.where(sd > 0, sd, scales), scales * 50)
    sd_cap = np.maximum(sd_cap, scales * 1e-6)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = c / np.outer(np.where(sd > 0, sd, 1), np.where(sd > 0, sd, 1))
    corr = np.where(np.isfinite(corr), corr, 0)
    np.fill_diagonal(corr, 1.0)
    c = corr * np.outer(sd_cap, sd_cap)
    for jitter in (0, 1e-10, 1e-6, 1e-3, 1e-1):
        try:
            np.linalg.cholesky(c + jitter * np.diag(np.diag(c)))
            return c + jitter * np.diag(np.diag(c))
        except np.linalg.LinAlgError:
            continue
    return np.diag(np.square(sd_cap))


def _initial_ensemble(problem: EdgeLikelihood, move, x0, scales, nw: int, rs):
    """``nw`` walkers drawn from the proposal, inside the prior's support."""
    ndim = problem.ndim
    p0 = np.empty((0, ndim))
    for _ in range(50):
        cand, _f = move._propose(np.tile(x0, (4 * nw, 1)), rs)
        lp = problem.log_prob(cand)
        p0 = np.vstack([p0, cand[np.isfinite(lp)]])
        if len(p0) >= nw:
            break
    if len(p0) < nw:
        lp0 = problem.log_prob(x0[None])
        if not np.isfinite(lp0[0]):
            raise StageError("mapping fit: the least-squares start has zero posterior density")
        extra = x0 + rs.standard_normal((nw - len(p0), ndim)) * scales * 1e-3
        p0 = np.vstack([p0, extra])
    return p0[:nw]


def _burn_in(sampler, move, state, n_burn: int, scales):
    """Adaptive burn-in: re-fit the proposal to the ensemble until it is accepted often."""
    ndim = scales.size
    chunk_b = max(10, n_burn // 3)
    for _round in range(8):
        sampler.reset()
        state = sampler.run_mcmc(state, chunk_b, skip_initial_state_check=True)
        flat = sampler.get_chain(discard=chunk_b // 2).reshape(-1, ndim)
        c = np.cov(flat, rowvar=False).reshape(ndim, ndim)
        sc = np.sqrt(np.clip(np.diag(c), 1e-30, None)) if np.all(np.isfinite(c)) else scales
        move.set(np.median(flat, axis=0), _safe_cov(c, sc) * _PROPOSAL_WIDEN**2)
        # (the walkers start as draws from the start's proposal: once it is accepted often
        # they are spread as the posterior is, and the proposal just re-fitted is better)
        if float(np.mean(sampler.acceptance_fraction)) > 0.3:
            break
    return state


def _production(sampler, state, n_steps: int, max_steps: int):
    """Grow the production chain until it is ≥ 50 τ or ``max_steps`` long."""
    sampler.reset()
    total = 0
    tau = np.inf
    chunk = n_steps
    while True:
        state = sampler.run_mcmc(state, chunk, skip_initial_state_check=True)
        total += chunk
        taus = sampler.get_autocorr_time(tol=0)
        tau = float(np.max(taus)) if np.all(np.isfinite(taus)) else float("inf")
        if total >= MIN_TAU_MULTIPLE * tau or total >= max_steps:
            break
        # (τ is not finite while a parameter has not moved in the chain yet)
        need = (math.ceil(MIN_TAU_MULTIPLE * tau * 1.1) - total if math.isfinite(tau)
                else n_steps)
        chunk = int(min(max(need, n_steps // 2), max_steps - total))
    return tau, total


def run_sampler(problem: EdgeLikelihood, x0, cov0, *, seed: int, n_walkers: int | None,
                n_burn: int, n_steps: int, max_steps: int):
    """Run emcee; returns flat samples (n, P), tau, production length, converged, acc."""
    ndim = problem.ndim
    nw = n_walkers or max(24, 4 * ndim)
    nw += nw % 2
    rs = np.random.RandomState(seed)
    scales = np.sqrt(np.clip(np.diag(cov0), 1e-30, None))
    cov = _safe_cov(cov0, scales) * _PROPOSAL_WIDEN**2
    move = _IndependenceMove(x0, cov)
    p0 = _initial_ensemble(problem, move, x0, scales, nw, rs)
    moves = [(move, 1 - _DE_FRACTION), (emcee.moves.DEMove(), _DE_FRACTION)]
    sampler = emcee.EnsembleSampler(nw, ndim, problem.log_prob, vectorize=True, moves=moves)
    sampler.random_state = rs.get_state()
    state = _burn_in(sampler, move, p0, n_burn, scales)
    tau, total = _production(sampler, state, n_steps, max_steps)
    converged = bool(np.isfinite(tau) and total >= MIN_TAU_MULTIPLE * tau)
    thin = max(1, int(tau / 2)) if np.isfinite(tau) else 1
    flat = sampler.get_chain(thin=thin).reshape(-1, ndim)
    if flat.shape[0] > _MAX_SAMPLES:
        flat = flat[rs.choice(flat.shape[0], _MAX_SAMPLES, replace=False)]
    acc = float(np.mean(sampler.acceptance_fraction))
    return flat, tau, total, converged, acc
