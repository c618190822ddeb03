"""The separable fit: normal equations from the rows' non-zeros, dense Cholesky, Cauchy IRLS.

With ~600 unknowns and ~200k samples the normal matrix H = AᵀWA + λP is small and dense.
It is assembled block by block from the rows' few non-zeros (:class:`Normal`), never
from a sparse-times-sparse product. The rows are put in wall-cell order once; then

- wall × wall: the rows of one wall cell share their 16 wall columns, so each cell adds
  one 16×16 BLAS product;
- every other block (falloff × falloff, × wall, × gains; wall × gains): the rows are
  grouped so that a group's rows share their columns (a falloff span, a wall cell, an
  image), and one sparse (groups × rows) times dense (rows × 16) product gives every
  group's block (:class:`_Grouped`), scattered into H by ``np.bincount``;
- gains × gains: ``np.bincount``.

On the 28-image bench session (207k rows, 630 unknowns) one H takes 85 ms of CPU
against 250 ms for the earlier sparse-times-sparse falloff rows (same loaded box). The
left/right fit reuses the wall and gain blocks of the symmetric fit's last H (same rows,
same weights). H is factorised densely (Cholesky, one BLAS thread), and the same factor
gives the covariance for the intervals (:mod:`.intervals`).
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


def _dense_ids(key: np.ndarray) -> tuple[np.ndarray, int]:
    """Non-negative integer keys renumbered 0 … n − 1 in key order, and n."""
    present = np.bincount(key) > 0
    rank = np.cumsum(present) - 1
    return rank[key], int(present.sum())


class _Grouped:
    """Σ over each group's rows of x_rowᵀ·y_row, for rows whose columns are the group's.

    ``X`` (N, a) holds the rows' values in the columns ``x_cols`` (N, a); the rows with one
    ``key`` share those columns and the columns ``y_cols`` (N, b) of the ``y`` multiplied
    later. The values sit once in a sparse (N × groups·a) matrix G, so each product with
    a dense ``y`` is one sparse-times-dense call, Gᵀ·y, scattered to (x_col, y_col) of a
    flat array whose rows are ``n_cols`` long (``y_offset`` added to ``y_cols``). With
    ``order``, G's rows (and those of every ``y``) are the rows in that order.
    """

    def __init__(self, key: np.ndarray, X: np.ndarray, x_cols: np.ndarray,
                 y_cols: np.ndarray, n_cols: int, order: np.ndarray | None = None,
                 y_offset: int = 0):
        from scipy import sparse

        if order is not None:               # G's rows (and y's) in this order of the rows
            key, X = key[order], X[order]
        n, a = X.shape
        gid, n_g = _dense_ids(key)
        cols = np.empty((n, a), dtype=np.int32)
        base = gid.astype(np.int32) * np.int32(a)
        for j in range(a):
            np.add(base, np.int32(j), out=cols[:, j])
        self.G = sparse.csr_array((np.ascontiguousarray(X, dtype=np.float64).ravel(),
                                   cols.ravel(), np.arange(n + 1, dtype=np.int32) * a),
                                  shape=(n, n_g * a))
        first = np.empty(n_g, dtype=np.int64)          # one row of each group
        first[gid] = np.arange(n)
        if order is not None:
            first = order[first]
        yc = y_cols[first] + y_offset
        self.idx = (x_cols[first][:, :, None] * n_cols + yc[:, None, :]).ravel()

    def scatter(self, y: np.ndarray, size: int) -> np.ndarray:
        """Σ xᵀy of every group, added up in a flat array of ``size`` (``y`` shape (N, b))."""
        return np.bincount(self.idx, (self.G.T @ y).ravel(), minlength=size)


class Normal:
    """Assembles AᵀWA for any row weights W from the fixed rows of a design.

    Parameters
    ----------
    rows : Rows
        The design's rows (their non-zeros).
    design : Design
    reuse : Normal, optional
        A Normal of the same samples with the same wall and gain columns (another
        falloff: the left/right fit): its cell order, wall groups and last wall × gain
        block are reused.
    """

    def __init__(self, rows: Rows, design: Design, reuse: Normal | None = None):
        self.rows, self.p = rows, design.n_params
        self.n_f, self.off_w, self.off_g = design.n_f, design.n_f, design.n_f + design.n_wcols
        self.n_g = design.n_g
        self.has_wall = rows.w_col is not None
        self._parts = _row_parts(rows, self.p)
        self._B = None
        self._lower = None
        if reuse is not None and self.has_wall == reuse.has_wall and reuse.n_g == self.n_g:
            self.order, self._wall = reuse.order, reuse._wall
            self._lower = reuse._lower
        else:
            n = rows.f_col.shape[0]
            self.order = (np.argsort(rows.cell, kind="stable") if self.has_wall
                          else np.arange(n))
            self._wall = self._wall_groups(design) if self.has_wall else None
        self._falloff = self._falloff_groups()

    @property
    def B(self):
        """The rows as one sparse (N, p) matrix (made on first use: the intervals' scores)."""
        if self._B is None:
            self._B = _row_matrix(self.rows, self.p, self.has_wall)
        return self._B

    def dot(self, beta: np.ndarray) -> np.ndarray:
        """A·β (β shape (p,) or (p, m))."""
        out = self._parts[0] @ beta
        for part in self._parts[1:]:
            out += part @ beta
        return out

    def tdot(self, v: np.ndarray) -> np.ndarray:
        """Aᵀ·v (v shape (N,))."""
        out = self._parts[0].T @ v
        for part in self._parts[1:]:
            out += part.T @ v
        return out

    def _sorted(self, a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a[self.order])

    def _wall_groups(self, design: Design) -> dict:
        """The rows' wall parts in cell order, the cells' row ranges and the wall × gain
        groups."""
        r, n = self.rows, self.rows.f_col.shape[0]
        cell = r.cell[self.order]
        starts = np.r_[0, np.flatnonzero(np.diff(cell)) + 1, n]
        wl = r.w_col - self.off_w                                 # (N, 16), block columns
        cc = wl[self.order[starts[:-1]]]                          # (n_cells, 16)
        n_w = design.n_w
        g = r.g_col - self.off_g                                  # gain of each row
        return {"starts": starts, "w_val": self._sorted(r.w_val), "w_col": wl,
                "cell_idx": (cc[:, :, None] * n_w + cc[:, None, :]).ravel(),
                # gains × wall: one non-zero a row in G, times the weighted wall values
                "gw": _Grouped(r.cell * self.n_g + g, r.g_val[:, None], (g + n_w)[:, None],
                               wl, n_w + self.n_g, self.order)}

    def _falloff_groups(self) -> dict:
        """The rows grouped by falloff span (and wall cell, image): falloff × wall in cell
        order (as the wall values), the others as the rows come."""
        r, p = self.rows, self.p
        fc, fv = r.f_col, r.f_val
        span = fc[:, 3]                       # the last column: one per span (and half)
        g = r.g_col - self.off_g
        out = {"g_local": g, "ff": _Grouped(span, fv, fc, fc, p),
               "fg": _Grouped(span * max(self.n_g, 1) + g, fv, fc, r.g_col[:, None], p)}
        if self.has_wall:
            out["fw"] = _Grouped(r.cell * (int(span.max()) + 1) + span, fv, fc,
                                 self._wall["w_col"], p, self.order, y_offset=self.off_w)
        return out

    def matrix(self, w: np.ndarray) -> np.ndarray:
        """AᵀWA, dense (p, p), for row weights ``w`` (N,)."""
        p, fg, r = self.p, self._falloff, self.rows
        flat = fg["ff"].scatter(r.f_val * w[:, None], p * p)
        off = fg["fg"].scatter((w * r.g_val)[:, None], p * p)
        yw = None
        if self.has_wall:                   # in cell order
            yw = self._wall["w_val"] * w[self.order][:, None]
            off += fg["fw"].scatter(yw, p * p)
        H = flat.reshape(p, p)
        # the products above are f × (f, w, g) only; the f × (w, g) part is mirrored
        O = off.reshape(p, p)
        H += O + O.T
        H[self.off_w:, self.off_w:] = self._lower_block(w, yw)
        return H

    def _lower_block(self, w: np.ndarray, yw) -> np.ndarray:
        """The wall and gain rows and columns of AᵀWA (the last one kept for a reuse);
        ``yw``: the wall values times the weights, in cell order."""
        if self._lower is not None and np.array_equal(self._lower[0], w):
            return self._lower[1]
        n_w = self.off_g - self.off_w
        q = n_w + self.n_g
        L = np.zeros((q, q))
        if self.n_g:
            gg = np.bincount(self._falloff["g_local"], w * self.rows.g_val ** 2,
                             minlength=self.n_g)
            L[n_w:, n_w:] = np.diag(gg)
        if self.has_wall:
            wd = self._wall
            v, st = wd["w_val"], wd["starts"]
            blocks = np.empty((st.size - 1, 16, 16))
            for k in range(st.size - 1):
                np.matmul(v[st[k]:st[k + 1]].T, yw[st[k]:st[k + 1]], out=blocks[k])
            L[:n_w, :n_w] = np.bincount(wd["cell_idx"], blocks.ravel(),
                                        minlength=n_w * n_w).reshape(n_w, n_w)
            if self.n_g:
                gw = wd["gw"].scatter(yw, q * q).reshape(q, q)
                L += gw + gw.T
        self._lower = (w.copy(), L)
        return L


def _row_parts(rows: Rows, p: int) -> list:
    """The falloff, wall and gain parts of the rows as sparse (N, p) matrices on the rows'
    own arrays (no copy): A·β and Aᵀ·v as their sum."""
    from scipy import sparse

    n = rows.f_col.shape[0]
    parts = [(rows.f_val, rows.f_col)]
    if rows.w_col is not None:
        parts.append((rows.w_val, rows.w_col))
    parts.append((rows.g_val[:, None], rows.g_col[:, None]))
    return [sparse.csr_array((v.ravel(), c.ravel(), np.arange(n + 1) * c.shape[1]),
                             shape=(n, p)) for v, c in parts]


def _row_matrix(rows: Rows, p: int, has_wall: bool):
    """The rows as one sparse (N, p) matrix, for A·β, Aᵀ·v and the intervals' scores."""
    from scipy import sparse

    n = rows.f_col.shape[0]
    m = 5 + (16 if has_wall else 0)
    col, val = np.empty((n, m), dtype=np.int32), np.empty((n, m))
    col[:, :4], val[:, :4] = rows.f_col, rows.f_val
    if has_wall:
        col[:, 4:20], val[:, 4:20] = rows.w_col, rows.w_val
    col[:, -1], val[:, -1] = rows.g_col, rows.g_val
    return sparse.csr_array((val.ravel(), col.ravel(), np.arange(n + 1, dtype=np.int32) * m),
                            shape=(n, p))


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
         tol_f: float = 1e-4, wall: tuple | None = None,
         reuse: Normal | None = None, f_basis: tuple | None = None) -> Fit:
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
    reuse : Normal, optional
        The normal equations of another fit of the same samples with the same wall and
        gains (see :class:`Normal`).
    f_basis : tuple, optional
        ``bspline_rows(s.theta, design.t_f)``, reused.
    """
    rows = design.rows(s, wall, f_basis)
    normal = Normal(rows, design, reuse)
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

        beta = cho_solve(chol, normal.tdot(w * y))
        r = y - normal.dot(beta)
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
