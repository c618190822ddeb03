"""The separable fit: normal equations from the rows' non-zeros, dense Cholesky, Cauchy IRLS.

With ~600 unknowns and ~200k samples the normal matrix H = AᵀWA + λP is small and dense.
It is assembled block by block from the rows' few non-zeros (:class:`Normal`), in numpy
alone (no ``scipy.sparse``, ``scipy.linalg``: importing them cost a fresh process ~0.6 s of
CPU). The rows are put in wall-cell order once; then

- wall × wall: the rows of one wall cell share their 16 wall columns, so each cell adds
  one 16×16 BLAS product;
- (falloff, gain) × wall: a cell's falloff and gain columns as a small dense matrix, one
  BLAS product a cell (:class:`_Local`);
- falloff × (falloff, gain), gain × gain: ``np.bincount`` over the falloff spans (the
  rows of a span share their 4 falloff columns) and images (:class:`_Spans`).

BLAS products beat elementwise numpy on this box: a (207k, 16) broadcast product costs
15-25 ms (memory-bound), the 396 per-cell 16×16 products together ~17 ms. The left/right
fit reuses the cell order and the wall and gain blocks of the symmetric fit's last H
(same rows, same weights). H is factorised densely (:class:`Cholesky`, one BLAS thread),
and the same factor gives the covariance for the intervals (:mod:`.intervals`), whose
cluster scores come from :meth:`Normal.scores`.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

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


def _stable_order(key: np.ndarray) -> np.ndarray:
    """The stable sort of non-negative integer keys (by radix sort where they fit 16 bits:
    numpy's stable sort of int16 is a counting sort, 15 ms faster on 207k rows)."""
    if key.size and int(key.max()) < np.iinfo(np.int16).max:
        key = key.astype(np.int16)
    return np.argsort(key, kind="stable")


def _present_columns(group: np.ndarray, cols: np.ndarray, n_groups: int, n_cols: int):
    """For entries (group, column) (``cols`` shape (N, m), ``group`` (N,)): each group's
    columns present, as (group, column) pairs in order, and each entry's place among its
    group's columns; ``np.bincount`` over the pairs, no sort (int32 where it fits)."""
    it = np.int32 if n_groups * n_cols < np.iinfo(np.int32).max else np.int64
    key = group.astype(it)[:, None] * it(n_cols) + cols.astype(it, copy=False)
    present = np.bincount(key.ravel(), minlength=n_groups * n_cols) > 0
    rank = (np.cumsum(present) - 1).astype(it)
    width = present.reshape(n_groups, n_cols).sum(axis=1)
    base = (np.cumsum(width) - width).astype(it)
    g_of, c_of = np.nonzero(present.reshape(n_groups, n_cols))
    local = np.take(rank, key)
    local -= base[group][:, None]
    return g_of, c_of, local, width


class _Cells:
    """The rows in wall-cell order: the rows of a cell share their 16 wall columns.

    Holds the order, each cell's row range, the wall values in that order (N, 16) and
    each cell's wall columns (within the wall block); shared by every design of the same
    samples and wall knots (the symmetric fit and the halves).
    """

    def __init__(self, rows: Rows, n_f: int, n_w: int, chunk_rows: int = 300):
        n = rows.cell.size
        # cell order, and within a cell falloff-span order (two stable counting sorts)
        by_span = _stable_order(rows.f_col[:, 3])
        self.order = by_span[_stable_order(rows.cell[by_span])]
        # rows already in that order (fit_illumination sorts the samples): no gathers
        self.identity = bool(np.array_equal(self.order, np.arange(n)))
        cell = self.sorted(rows.cell)
        self.starts = np.r_[0, np.flatnonzero(cell[1:] != cell[:-1]) + 1, n]
        # each cell cut into runs of ~chunk_rows rows: a run spans about half the cell's
        # falloff columns, so its (falloff, gain) × wall product is ~1.8× smaller
        n_c = np.diff(self.starts)
        parts = np.maximum(1, np.round(n_c / chunk_rows)).astype(np.int64)
        self.chunk_cell = np.repeat(np.arange(n_c.size), parts)
        k = np.arange(self.chunk_cell.size) - np.repeat(np.cumsum(parts) - parts, parts)
        self.chunks = np.r_[self.starts[self.chunk_cell]
                            + (n_c[self.chunk_cell] * k) // parts[self.chunk_cell], n]
        # the wall values in cell order, transposed (16, N): products with a weight a row
        # then broadcast along the contiguous axis (4 ms, against 17 ms for (N, 16))
        self.w_val_t = (np.ascontiguousarray(rows.w_val.T) if self.identity
                        else np.take(rows.w_val.T, self.order, axis=1))
        first = rows.cell[self.order[self.starts[:-1]]]                   # each cell's
        self.w_cols = first[:, None] + rows.w_first - n_f + rows.w_offsets[None, :]
        self.ww_idx = (self.w_cols[:, :, None] * n_w + self.w_cols[:, None, :]).ravel()
        self._keys = None
        self._wv = None

    def sorted(self, v: np.ndarray) -> np.ndarray:
        """A value a row, in cell order."""
        return v if self.identity else v[self.order]

    def key_layout(self, key: np.ndarray, n_key: int):
        """The rows' (cell, ``key``) segments: each row's segment (rows in cell order),
        their number, each segment's key and each cell's first segment (a cell's segments
        are consecutive: numbered in (cell, key) order); the last layout kept."""
        if self._keys is not None and self._keys[0] is key:
            return self._keys[1]
        st = self.starts
        cell = np.repeat(np.arange(st.size - 1), np.diff(st))
        seg, n_seg = _dense_ids(cell * n_key + self.sorted(key))
        first = np.empty(n_seg, dtype=np.int64)
        first[seg] = np.arange(seg.size)
        seg_start = np.searchsorted(cell[first], np.arange(st.size))
        self._keys = (key, (seg, n_seg, key[self.order[first]], seg_start))
        return self._keys[1]

    def weighted(self, ws: np.ndarray) -> np.ndarray:
        """The wall values times the weights ``ws`` (in cell order), transposed (16, N),
        into one array kept for the next call (a fresh 26 MB array cost ~25 ms of page
        faults a call on the loaded box, the product itself ~4 ms)."""
        if self._wv is None:
            self._wv = np.empty_like(self.w_val_t)
        return np.multiply(self.w_val_t, ws[None, :], out=self._wv)

    def gram(self, wv: np.ndarray) -> np.ndarray:
        """Σ over each cell's rows of w·v vᵀ (the wall × wall blocks), (n_cells·256,);
        ``wv``: :meth:`weighted`."""
        st, v = self.starts, self.w_val_t
        out = np.empty((st.size - 1, 16, 16))
        for k in range(st.size - 1):
            a, b = st[k], st[k + 1]
            np.matmul(v[:, a:b], wv[:, a:b].T, out=out[k])
        return out.ravel()


class _Local:
    """Each run of a cell's rows (:class:`_Cells`) with its falloff and gain columns as a
    small dense matrix (rows × the columns present), for the (falloff, gain) × wall
    blocks as one BLAS product a run.

    A cell's rows cover ~44 falloff columns and ~11 images (28-image bench session); a
    run of ~300 of them in span order ~29 columns, so the product costs 16 × 29
    multiply-adds a row, at BLAS speed: on this box's memory bandwidth that is faster
    than ``np.bincount`` over the 64 (falloff, wall) pairs of non-zeros a row, and than
    segment sums of their products (runs of 300 rows: 26 ms a product on s28, whole
    cells 32 ms, runs of 120 rows 34 ms: the loop's overhead).
    """

    def __init__(self, rows: Rows, cells: _Cells, p: int, off_w: int):
        o, st = cells.order, cells.chunks
        n_runs = st.size - 1
        n = o.size
        cols, val = np.empty((n, 5), dtype=np.int32), np.empty((n, 5))   # in cell order
        if cells.identity:
            cols[:, :4], cols[:, 4], val[:, :4], val[:, 4] = (rows.f_col, rows.g_col,
                                                              rows.f_val, rows.g_val)
        else:
            cols[:, :4], cols[:, 4] = np.take(rows.f_col, o, axis=0), np.take(rows.g_col, o)
            val[:, :4], val[:, 4] = np.take(rows.f_val, o, axis=0), np.take(rows.g_val, o)
        self.val = val.ravel()
        run = np.repeat(np.arange(n_runs, dtype=np.int32), np.diff(st))
        g_of, c_of, local, self.width = _present_columns(run, cols, n_runs, p)
        i = np.arange(n, dtype=np.int32) - st[run].astype(np.int32)     # row within its run
        local += (i * self.width[run].astype(np.int32))[:, None]
        self.flat = local.ravel()
        self.idx = (c_of[:, None] * p + off_w
                    + cells.w_cols[cells.chunk_cell[g_of]]).ravel()
        self._R = None          # made on the first product

    def products(self, cells: _Cells, wv: np.ndarray) -> np.ndarray:
        """Σ over each run's rows of w·(f, g)ᵀ v (``wv``: the wall values times the
        weights, :meth:`_Cells.weighted`), concatenated."""
        st = cells.chunks
        if self._R is None:     # the runs' matrices (fixed: the weights are in wv), once
            self._R = [np.bincount(self.flat[5 * a:5 * b], self.val[5 * a:5 * b],
                                   minlength=(b - a) * int(wd)).reshape(b - a, -1).T
                       for a, b, wd in zip(st[:-1], st[1:], self.width, strict=True)]
            ends = np.cumsum(16 * self.width)
            self._out = np.empty(int(ends[-1]))
            self._views = [self._out[e - 16 * wd:e].reshape(-1, 16)
                           for e, wd in zip(ends, self.width, strict=True)]
        for k, (R, o) in enumerate(zip(self._R, self._views, strict=True)):
            np.matmul(R, wv[:, st[k]:st[k + 1]].T, out=o)
        return self._out


class _Spans:
    """The rows grouped by falloff span (one set of 4 columns a group): the falloff ×
    falloff blocks one 4 × 4 BLAS product a span (the rows kept in span order), the
    falloff × gain blocks by ``np.bincount`` over (span, image), scattered once into the
    (falloff + gain)² corner of H."""

    def __init__(self, rows: Rows, n_f: int, off_g: int, n_g: int):
        self.sid, n_s = _dense_ids(rows.f_col[:, 3])  # the last column: one per span (half)
        first = np.empty(n_s, dtype=np.int64)
        first[self.sid] = np.arange(self.sid.size)
        fc = rows.f_col[first]                                    # (n_s, 4)
        self.n_s, self.q = n_s, n_f + n_g                  # the corner: f, then g columns
        q = self.q
        self.ff_idx = (fc[:, :, None] * q + fc[:, None, :]).ravel()      # (n_s, 4, 4)
        self.fv = np.ascontiguousarray(rows.f_val.T)                    # (4, N)
        self.fc = np.ascontiguousarray(rows.f_col.T)
        self._scratch = np.empty_like(self.fv)
        self.by_span = _stable_order(self.sid)
        self.span_starts = np.searchsorted(self.sid[self.by_span], np.arange(n_s + 1))
        self.fv_s = np.take(self.fv, self.by_span, axis=1)        # (4, N) in span order
        self._scratch_s = np.empty_like(self.fv_s)
        self.g_local = rows.g_col - off_g
        self.g_val = rows.g_val
        self.n_g = n_g
        if n_g:
            self.fg_key = self.sid * n_g + self.g_local
            g = np.arange(n_g)
            self.fg_idx = np.concatenate([(fc[:, a][:, None] * q + n_f + g[None, :]).ravel()
                                          for a in range(4)])

    def times(self, v: np.ndarray) -> np.ndarray:
        """The falloff values times a value a row, (4, N), in one array kept for the next
        call (no fresh 6.6 MB array, no page faults, a call)."""
        return np.multiply(self.fv, v, out=self._scratch)

    def corner(self, w: np.ndarray) -> np.ndarray:
        """The falloff × falloff block of AᵀWA (both triangles) with the falloff × gain
        block (falloff rows only), (q, q) with q = n_f + n_g (the gain diagonal not in)."""
        fv, q, st, v = self.fv, self.q, self.span_starts, self.fv_s
        wvs = np.multiply(v, w[self.by_span], out=self._scratch_s)
        blocks = np.empty((self.n_s, 4, 4))
        for k in range(self.n_s):
            np.matmul(v[:, st[k]:st[k + 1]], wvs[:, st[k]:st[k + 1]].T, out=blocks[k])
        out = np.bincount(self.ff_idx, blocks.ravel(), minlength=q * q)
        if self.n_g:
            m = self.n_s * self.n_g
            wg = w * self.g_val
            fg = [np.bincount(self.fg_key, fv[a] * wg, minlength=m) for a in range(4)]
            out += np.bincount(self.fg_idx, np.concatenate(fg), minlength=q * q)
        return out.reshape(q, q)


class Normal:
    """Assembles AᵀWA for any row weights W from the fixed rows of a design.

    The blocks: wall × wall, one 16 × 16 BLAS product a wall cell (its rows share their
    wall columns); (falloff, gain) × wall, one BLAS product a cell with its falloff and
    gain columns as a small dense matrix (:class:`_Local`); falloff × (falloff, gain) and
    gain × gain by ``np.bincount`` over falloff spans and images (:class:`_Spans`). Each
    set of blocks is scattered into H by one ``np.bincount``. No sparse matrix (a run then
    imports no ``scipy.sparse``: 0.5–0.7 s of a fresh process's CPU with its
    ``scipy._lib`` share).

    Parameters
    ----------
    rows : Rows
        The design's rows (their non-zeros).
    design : Design
    reuse : Normal, optional
        A Normal of the same samples with the same wall and gain columns (another
        falloff: the left/right fit): its cell order and last wall × wall and gain × gain
        block are reused.
    """

    def __init__(self, rows: Rows, design: Design, reuse: Normal | None = None):
        self.rows, self.p = rows, design.n_params
        self.n_f, self.off_w, self.off_g = design.n_f, design.n_f, design.n_f + design.n_wcols
        self.n_g = design.n_g
        self.has_wall = rows.w_val is not None
        self._lower = None
        self._cells = None
        if self.has_wall:
            if (reuse is not None and reuse.has_wall and reuse.n_g == self.n_g
                    and reuse.off_g - reuse.off_w == self.off_g - self.off_w):
                self._cells, self._lower = reuse._cells, reuse._lower
            else:
                self._cells = _Cells(rows, self.n_f, self.off_g - self.off_w)
            self._local = _Local(rows, self._cells, self.p, self.off_w)
        self._spans = _Spans(rows, self.n_f, self.off_g, self.n_g)

    def dot(self, beta: np.ndarray) -> np.ndarray:
        """A·β (β shape (p,))."""
        r, sp = self.rows, self._spans
        out = r.g_val * beta[r.g_col]
        for a in range(4):
            out += sp.fv[a] * beta[sp.fc[a]]
        if self.has_wall:
            c = self._cells
            st, v, bw = c.starts, c.w_val_t, beta[self.off_w + c.w_cols]  # (n_cells, 16)
            ws = np.empty(out.size)
            for k in range(st.size - 1):
                np.matmul(bw[k], v[:, st[k]:st[k + 1]], out=ws[st[k]:st[k + 1]])
            if c.identity:
                out += ws
            else:
                out[c.order] += ws
        return out

    def tdot(self, v: np.ndarray) -> np.ndarray:
        """Aᵀ·v (v shape (N,))."""
        r, p, sp = self.rows, self.p, self._spans
        out = np.bincount(sp.fc.ravel(), sp.times(v).ravel(), minlength=p)
        out += np.bincount(r.g_col, r.g_val * v, minlength=p)
        if self.has_wall:
            c = self._cells
            st, val, vs = c.starts, c.w_val_t, c.sorted(v)
            per = np.empty((st.size - 1, 16))
            for k in range(st.size - 1):
                np.matmul(val[:, st[k]:st[k + 1]], vs[st[k]:st[k + 1]], out=per[k])
            out += np.bincount((self.off_w + c.w_cols).ravel(), per.ravel(), minlength=p)
        return out

    def scores(self, key: np.ndarray, n_key: int, v: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """(Σ over the rows of each ``key`` (0 … n_key − 1) of vᵢ·Aᵢ)·Z, (n_key, m) for Z
        (p, m), without the dense (n_key, p) scores.

        The falloff and gain parts as small dense scores (n_key × their columns); the wall
        part by (cell, key) segments (the rows of one share their 16 wall columns): their
        sums by 16 ``np.bincount``, then a cell's segments times its 16 rows of Z (one BLAS
        product a cell), added up by key (the layout kept for the next call with the
        same keys).
        """
        r, n_f, o_g = self.rows, self.n_f, self.off_g
        Z = np.asarray(Z, dtype=np.float64).reshape(self.p, -1)
        m = Z.shape[1]
        sp = self._spans
        Sf = np.bincount((key * n_f + sp.fc).ravel(), sp.times(v).ravel(),
                         minlength=n_key * n_f)
        out = Sf.reshape(n_key, n_f) @ Z[:n_f]
        if self.n_g:
            g = r.g_col - o_g
            Sg = np.bincount(key * self.n_g + g, r.g_val * v, minlength=n_key * self.n_g)
            out += Sg.reshape(n_key, self.n_g) @ Z[o_g:]
        if self.has_wall:
            c = self._cells
            seg, n_seg, seg_key, seg_start = c.key_layout(key, n_key)
            vs = c.sorted(v)
            sums = np.stack([np.bincount(seg, c.w_val_t[k] * vs, minlength=n_seg)
                             for k in range(16)], axis=1)                # (n_seg, 16)
            Zw = Z[self.off_w:o_g]
            T = np.empty((n_seg, m))
            for k in range(c.w_cols.shape[0]):
                a, b = seg_start[k], seg_start[k + 1]
                np.matmul(sums[a:b], Zw[c.w_cols[k]], out=T[a:b])
            for j in range(m):
                out[:, j] += np.bincount(seg_key, T[:, j], minlength=n_key)
        return out

    def matrix(self, w: np.ndarray) -> np.ndarray:
        """AᵀWA, dense (p, p), for row weights ``w`` (N,)."""
        p, n_f, o_w, o_g = self.p, self.n_f, self.off_w, self.off_g
        H = np.zeros((p, p))
        C = self._spans.corner(w)                 # f × f full, f × g in the f rows
        fg = np.r_[0:n_f, o_g:p]
        H[np.ix_(fg, fg)] = C
        H[o_g:, :n_f] = C[:n_f, n_f:].T
        wv = None
        if self.has_wall:
            wv = self._cells.weighted(self._cells.sorted(w))
            B = np.bincount(self._local.idx, self._local.products(self._cells, wv),
                            minlength=p * p).reshape(p, p)   # (f, g) rows × w columns
            H[:, o_w:o_g] += B[:, o_w:o_g]
            H[o_w:o_g, :] += B[:, o_w:o_g].T
        ww, gg = self._lower_block(w, wv)
        if ww is not None:
            H[o_w:o_g, o_w:o_g] += ww
        g = np.arange(o_g, p)
        H[g, g] += gg
        return H

    def _lower_block(self, w: np.ndarray, wv: np.ndarray | None):
        """The wall × wall block and the gain × gain diagonal of AᵀWA (the last ones kept
        for a reuse); ``wv``: the weighted wall values (:meth:`_Cells.weighted`)."""
        if self._lower is not None and np.array_equal(self._lower[0], w):
            return self._lower[1], self._lower[2]
        r = self.rows
        gg = np.bincount(self._spans.g_local, w * r.g_val ** 2, minlength=self.n_g)
        ww = None
        if self.has_wall:
            n_w = self.off_g - self.off_w
            c = self._cells
            ww = np.bincount(c.ww_idx, c.gram(wv), minlength=n_w * n_w).reshape(n_w, n_w)
        self._lower = (w.copy(), ww, gg)
        return ww, gg


class Cholesky:
    """H = L·Lᵀ (``numpy.linalg.cholesky``) and solves with it, in numpy alone.

    numpy has no triangular solve, so L is cut into diagonal blocks of ``block`` rows whose
    inverses (small, well conditioned: L's diagonal blocks are the Cholesky factors of
    H's) are made once; a solve is then block forward and back substitution, a few BLAS
    products (Golub & Van Loan, *Matrix Computations*, 4th ed., §3.1.4). It replaces
    ``scipy.linalg.cho_factor``/``cho_solve``, whose import (``scipy.linalg`` with its
    ``scipy._lib`` share) cost a fresh process ~0.6 s of CPU; equal to it to 1e-12
    (tests).

    Raises IlluminationError when H is not positive definite.
    """

    def __init__(self, H: np.ndarray, block: int = 64):
        try:
            L = np.linalg.cholesky(H)
        except np.linalg.LinAlgError:
            L = None
        if L is None or not np.all(np.isfinite(np.diagonal(L))):
            raise IlluminationError("illumination: the normal equations are singular (too "
                                    "few usable pixels for the wall and falloff model)")
        self.L = L
        self.edges = [*range(0, L.shape[0], block), L.shape[0]]
        self.inv = [np.linalg.inv(L[a:b, a:b]) for a, b in pairwise(self.edges)]

    def solve(self, b: np.ndarray) -> np.ndarray:
        """H⁻¹·b (b shape (p,) or (p, m))."""
        L, e = self.L, self.edges
        y = np.array(b, dtype=np.float64)
        for k, (i, j) in enumerate(pairwise(e)):          # L·y = b
            if i:
                y[i:j] -= L[i:j, :i] @ y[:i]
            y[i:j] = self.inv[k] @ y[i:j]
        for k in range(len(e) - 2, -1, -1):                 # Lᵀ·x = y
            i, j = e[k], e[k + 1]
            if j < L.shape[0]:
                y[i:j] -= L[j:, i:j].T @ y[j:]
            y[i:j] = self.inv[k].T @ y[i:j]
        return y


@dataclass(frozen=True)
class Fit:
    """One solved fit: coefficients, the Cholesky factor of its normal matrix, weights."""

    design: Design
    rows: Rows
    beta: np.ndarray
    chol: Cholesky          # the factor of H
    weights: np.ndarray
    resid: np.ndarray
    scale: float
    H: np.ndarray           # the normal matrix (dense, penalty included)
    normal: Normal          # the rows' normal equations, products and cluster scores

    def solve(self, b: np.ndarray) -> np.ndarray:
        """H⁻¹·b (b shape (p,) or (p, m))."""
        return self.chol.solve(b)


def factor(H: np.ndarray) -> Cholesky:
    """Dense Cholesky of the normal matrix; IlluminationError when it is not positive."""
    return Cholesky(H)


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
        beta = chol.solve(normal.tdot(w * y))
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
