"""The separable fit: normal equations from the rows' non-zeros, dense Cholesky, Cauchy IRLS.

With ~600 unknowns and ~200k samples the normal matrix H = AᵀWA + λP is small and dense.
It is assembled block by block from the rows' few non-zeros (:class:`Normal`), never
from a sparse-times-sparse product:

- wall × wall: the rows of one wall cell share their 16 wall columns, so each cell adds
  one 16×16 BLAS product (the rows sorted by cell once);
- falloff × wall: one sparse-times-sparse product with 4 × 16 non-zeros a row;
- falloff × falloff, × gains and wall × gains, gains × gains: ``np.bincount`` over the
  index pairs.

H is factorised densely (Cholesky, one BLAS thread), and the same factor gives the
covariance for the intervals (:mod:`.intervals`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from measure.errors import IlluminationError
from measure.illumination.design import Design, Rows

__all__ = ["Fit", "Normal", "irls"]

_CAUCHY_C = 2.385     # Cauchy loss tuning constant (95 % efficiency at the normal)
_HUBER_C = 1.345
_MAD_TO_SIGMA = 1.4826


class Normal:
    """Assembles AᵀWA for any row weights W from the fixed rows of a design.

    Parameters
    ----------
    rows : Rows
        The design's rows (their non-zeros).
    design : Design
    """

    def __init__(self, rows: Rows, design: Design):
        from scipy import sparse

        self.rows, self.p = rows, design.n_params
        n = rows.f_col.shape[0]
        self.n_f, self.off_w, self.off_g = design.n_f, design.n_f, design.n_f + design.n_wcols
        self.g_local = rows.g_col - self.off_g
        self.n_g = design.n_g
        # falloff rows of H: Afᵀ W [Af | Aw | G], one sparse product with 4 × 21 a row
        cols = [rows.f_col] + ([rows.w_col] if rows.w_col is not None else []) \
            + [rows.g_col[:, None]]
        vals = [rows.f_val] + ([rows.w_val] if rows.w_val is not None else []) \
            + [rows.g_val[:, None]]
        col, val = np.concatenate(cols, axis=1), np.concatenate(vals, axis=1)
        self.B = sparse.csr_array((val.ravel(), col.ravel(), np.arange(n + 1) * col.shape[1]),
                                  shape=(n, self.p))
        self.AfT = sparse.csr_array((rows.f_val.ravel(), rows.f_col.ravel(),
                                     np.arange(n + 1) * 4), shape=(n, self.n_f)).T.tocsr()
        self.AfT_data = self.AfT.data.copy()
        self.has_wall = rows.w_col is not None
        if self.has_wall:
            n_w = self.n_w = design.n_w
            wl = rows.w_col - self.off_w
            # sorted by wall cell, then image: the rows of a cell share their 16 columns
            self.order = np.lexsort((self.g_local, rows.cell))
            c, g = rows.cell[self.order], self.g_local[self.order]
            self.starts = np.r_[0, np.flatnonzero(np.diff(c)) + 1, n]
            cc = wl[self.order[self.starts[:-1]]]                  # (n_cells, 16)
            self.cell_idx = (cc[:, :, None] * n_w + cc[:, None, :]).ravel()
            seg = np.r_[0, np.flatnonzero((np.diff(c) != 0) | (np.diff(g) != 0)) + 1]
            self.seg = seg
            self.seg_idx = (g[seg][:, None] * n_w + wl[self.order[seg]]).ravel()
            self.w_sorted = rows.w_val[self.order]

    def matrix(self, w: np.ndarray) -> np.ndarray:
        """AᵀWA, dense (p, p), for row weights ``w`` (N,)."""
        r, p, nf, og = self.rows, self.p, self.n_f, self.off_g
        H = np.zeros((p, p))
        self.AfT.data = self.AfT_data * w[self.AfT.indices]
        top = (self.AfT @ self.B).toarray()
        H[:nf, :] = top
        H[nf:, :nf] = top[:, nf:].T
        if self.n_g:
            gw = w * r.g_val
            H[og:, og:] = np.diag(np.bincount(self.g_local, gw * r.g_val, minlength=self.n_g))
        if self.has_wall:
            self._wall_blocks(H, w)
        return H

    def _wall_blocks(self, H: np.ndarray, w: np.ndarray) -> None:
        """Wall × wall (one 16×16 product per cell) and wall × gains (sums per cell and
        image) into H."""
        ow, og, n_w = self.off_w, self.off_g, self.n_w
        ws = w[self.order]
        vs = self.w_sorted * np.sqrt(ws)[:, None]
        st = self.starts
        blocks = np.empty((st.size - 1, 16, 16))
        for k in range(st.size - 1):
            b = vs[st[k]:st[k + 1]]
            np.matmul(b.T, b, out=blocks[k])
        H[ow:og, ow:og] = np.bincount(self.cell_idx, blocks.ravel(),
                                      minlength=n_w * n_w).reshape(n_w, n_w)
        if self.n_g:
            gw = ws * self.rows.g_val[self.order]
            sums = np.add.reduceat(self.w_sorted * gw[:, None], self.seg, axis=0)
            wg = np.bincount(self.seg_idx, sums.ravel(), minlength=self.n_g * n_w)
            H[og:, ow:og] = wg.reshape(self.n_g, n_w)
            H[ow:og, og:] = H[og:, ow:og].T


@dataclass(frozen=True)
class Fit:
    """One solved fit: coefficients, the Cholesky factor of its normal matrix, weights."""

    design: Design
    rows: Rows
    beta: np.ndarray
    chol: Any               # scipy.linalg.cho_factor of H
    weights: np.ndarray
    resid: np.ndarray
    scale: float
    H: np.ndarray           # the normal matrix (dense, penalty included)
    normal: Normal          # the rows as one sparse matrix (B), for the scores

    def solve(self, b: np.ndarray) -> np.ndarray:
        """H⁻¹·b (b shape (p,) or (p, m))."""
        from scipy.linalg import cho_solve

        return cho_solve(self.chol, b)


def factor(H: np.ndarray):
    """Dense Cholesky of the normal matrix; IlluminationError when it is not positive."""
    from scipy.linalg import LinAlgError, cho_factor

    try:
        return cho_factor(H, lower=True, check_finite=False)
    except LinAlgError:
        raise IlluminationError("illumination: the normal equations are singular (too few "
                                "usable pixels for the wall and falloff model)") from None


def irls(s, design: Design, *, lam_f: float, lam_w: float, n_iter: int = 3,
         init_weights: np.ndarray | None = None, init_scale: float = 0.01,
         tol_f: float = 1e-4, wall: tuple | None = None) -> Fit:
    """Robust (Huber, then Cauchy) iteratively reweighted penalised least squares.

    Stops early once a Cauchy-weighted solve moves the falloff coefficients (log F) by
    less than ``tol_f`` from the solve before (1e-4: 0.01 % of F, far below the RI
    intervals; on the 28-image bench session the solves move them by 1.9e-4, 3.7e-5,
    8e-6, so the second Cauchy-weighted solve is saved).

    Parameters
    ----------
    s : Samples
    design : Design
    lam_f, lam_w : float
        Penalty weights (in units of one residual variance).
    n_iter : int
        Reweightings at most (0: one solve with ``init_weights``).
    wall : tuple, optional
        :meth:`Design.wall_rows` of the samples, reused.
    """
    rows = design.rows(s, wall)
    normal = Normal(rows, design)
    y, w0 = s.log_value, s.weight
    P = design.penalty(lam_f, lam_w)
    w = w0.copy() if init_weights is None else init_weights.copy()
    scale = init_scale
    cauchy_from = 1 if init_weights is None else 0
    beta = None
    for it in range(n_iter + 1):
        H = normal.matrix(w) + P * scale ** 2
        chol = factor(H)
        beta_prev = beta
        from scipy.linalg import cho_solve

        beta = cho_solve(chol, rows.tdot(w * y, design.n_params))
        r = y - rows.dot(beta)
        if it == n_iter:
            break
        if (beta_prev is not None and it > cauchy_from
                and np.max(np.abs(beta[:design.n_f] - beta_prev[:design.n_f])) < tol_f):
            break
        rs = r * np.sqrt(w0)                   # standardised to a full block
        scale = max(_MAD_TO_SIGMA * float(np.median(np.abs(rs - np.median(rs)))), 1e-6)
        u = np.abs(rs) / scale
        if it < cauchy_from:
            w = w0 * np.minimum(1.0, _HUBER_C / np.maximum(u, 1e-12))
        else:
            w = w0 / (1.0 + (u / _CAUCHY_C) ** 2)
    return Fit(design, rows, beta, chol, w, r, scale, H, normal)


def gains(fit: Fit, used: np.ndarray, n_img: int) -> np.ndarray:
    """Per-image gains g_i (geometric mean 1 over the images used; NaN for the others)."""
    d = fit.design
    o = d.n_f + d.n_wcols
    gam = np.zeros(d.n_images)
    if d.has_wall:
        gam[1:] = fit.beta[o:o + d.n_g]
    else:
        gam[:] = fit.beta[o:o + d.n_g]
    gam -= gam.mean()
    out = np.full(n_img, np.nan)
    out[used] = np.exp(gam)
    return out
