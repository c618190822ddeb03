"""Robertson, Borman & Stevenson (2003): the response by alternating ML estimates.

M. A. Robertson, S. Borman and R. L. Stevenson, "Estimation-theoretic approach to dynamic
range enhancement using multiple exposures", J. Electronic Imaging 12(2), 2003.

Alternates the irradiances E_i = Σ_j w t_j I(Z_ij) / Σ_j w t_j² and the response
I(m) = mean of E_i t_j over the observations at code m, with the paper's Gaussian-like
weights. Added here: codes are pooled in at most 1024 bins (16-bit input), the curve is made
non-decreasing after each step (pool-adjacent-violators on its bins). As in the paper the
exposure times are known: ``free`` is ignored (the symmetric ML update of t_j, tried, runs
away with the dark frames), so the times stay on the hypothesis the caller pins.
No smoothness and no noise model beyond the fixed weights: the reference method.
"""

from __future__ import annotations

import numpy as np

from measure.response._common import MethodFit, Samples

NAME = "robertson2003"


def _pav(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted isotonic (non-decreasing) regression by pool-adjacent-violators."""
    vals, wts, lens = [], [], []
    for yi, wi in zip(y, w, strict=True):
        vals.append(yi)
        wts.append(wi)
        lens.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            wv = wts[-2] + wts[-1]
            v = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / wv
            ln = lens[-2] + lens[-1]
            vals[-2:], wts[-2:], lens[-2:] = [v], [wv], [ln]
    return np.repeat(vals, lens)


def fit(samples: Samples, log_t: np.ndarray, free: np.ndarray, *, n_iter: int = 30,
        max_bins: int = 1024) -> MethodFit:
    """Fit the response and the free log exposure times (see the module docstring)."""
    lo, hi = samples.lo_code, samples.hi_code
    valid = samples.valid & (samples.codes >= lo) & (samples.codes <= hi)
    keep = valid.sum(axis=1) >= 2
    codes, valid = samples.codes[keep], valid[keep]
    ii, jj = np.nonzero(valid)
    z = codes[ii, jj]
    nb = int(min(max_bins, hi - lo + 1))
    edges = np.linspace(lo, hi + 1, nb + 1)
    bi = np.clip(np.searchsorted(edges, z, side="right") - 1, 0, nb - 1)
    cnt = np.bincount(bi, minlength=nb).astype(np.float64)
    centre = 0.5 * (edges[:-1] + edges[1:]) - 0.5
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) + 1.0
    w = np.exp(-4.0 * ((z - mid) / half) ** 2)
    t = np.exp(log_t.astype(np.float64))
    lin = (centre - lo + 1.0) / (hi - lo + 1.0)
    I = lin ** 2.2 + 1e-6  # starting curve: a gamma
    M = codes.shape[0]
    for _ in range(n_iter):
        Iz = I[bi]
        tj = t[jj]
        E = np.bincount(ii, weights=w * tj * Iz, minlength=M) / np.maximum(
            np.bincount(ii, weights=w * tj ** 2, minlength=M), 1e-300)
        Et = E[ii] * tj
        I = np.bincount(bi, weights=Et, minlength=nb) / np.maximum(cnt, 1)
        empty = cnt == 0
        if empty.any():
            I[empty] = np.interp(centre[empty], centre[~empty], I[~empty])
        I = np.maximum(_pav(I, np.maximum(cnt, 1e-3)), 1e-12)
        I = I / I[nb // 2]
    logI = np.log(I)
    Et = E[ii] * t[jj]
    resid = np.log(I[bi]) - np.log(np.maximum(Et, 1e-300))
    lt = np.log(t)

    def g(zz):
        return np.interp(np.asarray(zz, dtype=np.float64), centre, logI)

    def dg(zz):
        return np.interp(np.asarray(zz, dtype=np.float64), 0.5 * (centre[1:] + centre[:-1]),
                         np.diff(logI) / np.diff(centre))

    return MethodFit(g=g, dg=dg, log_t=lt, log_t_se=np.zeros_like(lt), obs_codes=z,
                     obs_residual=resid, obs_weight=w, iterations=n_iter)
