"""The separable log-linear model's basis: log value = f(θ) + w(ψ, e) + γ_i.

f is a clamped cubic B-spline in the field angle θ (F(0) = 1, and F′(0) = 0 when one
falloff serves both halves; two falloffs, left and right, for the halves fit), w a tensor
cubic B-spline in world azimuth ψ and elevation e, γ a gain per image (the first image's
is the gauge when there is a wall). Every sample's row has 4 + 16 + 1 non-zeros; they are
kept as (column, value) arrays (:class:`Rows`), from which :mod:`.solve` assembles the
normal equations directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from measure.bspline import bspline_rows, cubic_span_values, span_index

__all__ = ["Design", "Rows", "bspline_rows", "make_design"]


def _knots(lo: float, hi: float, spacing: float) -> np.ndarray:
    n = max(1, math.ceil((hi - lo) / spacing - 1e-9))
    inner = np.linspace(lo, hi, n + 1)
    return np.r_[[lo] * 3, inner, [hi] * 3]


def _second_diff(n: int) -> np.ndarray:
    if n < 3:
        return np.zeros((0, n))
    return np.diff(np.eye(n), n=2, axis=0)


@dataclass(frozen=True)
class Rows:
    """The non-zeros of the design's rows: f (N, 4), w (N, 16; None without a wall), γ (N,).

    ``cell`` is each row's wall cell (ψ interval × e interval: the rows of one cell share
    their 16 wall columns), −1 without a wall; a row's wall columns are ``w_first + cell +
    w_offsets`` (:attr:`w_col`, made on use: the (N, 16) index array is never needed by the
    fit). ``w_val`` is a transposed view of a (16, N) array. ``f_basis`` is
    ``bspline_rows(θ, t_f)``, from which the f part was made (another design with the
    same knots reuses it).
    """

    f_col: np.ndarray
    f_val: np.ndarray
    w_val: np.ndarray | None
    cell: np.ndarray
    g_col: np.ndarray
    g_val: np.ndarray
    f_basis: tuple | None = None
    w_first: int = 0
    w_offsets: np.ndarray | None = None

    @property
    def w_col(self) -> np.ndarray | None:
        """The wall columns of each row, (N, 16) (None without a wall)."""
        if self.w_val is None:
            return None
        return self.w_first + self.cell[:, None] + self.w_offsets[None, :]

    def dot(self, beta: np.ndarray) -> np.ndarray:
        """A·β, shape (N,)."""
        out = np.einsum("ij,ij->i", self.f_val, beta[self.f_col])
        if self.w_val is not None:
            out += np.einsum("ij,ij->i", self.w_val, beta[self.w_col])
        return out + self.g_val * beta[self.g_col]

    def tdot(self, v: np.ndarray, n_params: int) -> np.ndarray:
        """Aᵀ·v, shape (n_params,)."""
        out = np.bincount(self.f_col.ravel(), (self.f_val * v[:, None]).ravel(),
                          minlength=n_params)
        if self.w_val is not None:
            out += np.bincount(self.w_col.ravel(), (self.w_val * v[:, None]).ravel(),
                               minlength=n_params)
        return out + np.bincount(self.g_col, self.g_val * v, minlength=n_params)


@dataclass(frozen=True)
class Design:
    """The linear model log value = A·β: column blocks for f (one or two halves), w and γ."""

    t_f: np.ndarray
    t_psi: np.ndarray
    t_e: np.ndarray
    f_free: np.ndarray      # indices of the free f basis functions
    n_sides: int            # 1 (symmetric) or 2 (left, right)
    n_w: int
    n_images: int
    has_wall: bool

    @property
    def n_fb(self) -> int:
        return len(self.t_f) - 4

    @property
    def n_f(self) -> int:
        return self.n_sides * len(self.f_free)

    @property
    def n_wcols(self) -> int:
        return self.n_w if self.has_wall else 0

    @property
    def n_g(self) -> int:
        return self.n_images - 1 if self.has_wall else self.n_images

    @property
    def n_params(self) -> int:
        return self.n_f + self.n_wcols + self.n_g

    def f_rows(self, theta: np.ndarray, side: np.ndarray | None = None,
               basis: tuple | None = None):
        """Columns and values of the f part for field angles (side 0 left / 1 right);
        ``basis``: ``bspline_rows(theta, t_f)`` already computed, reused."""
        idx, val = basis if basis is not None else bspline_rows(theta, self.t_f)
        pos = np.full(self.n_fb, -1, dtype=np.int64)
        pos[self.f_free] = np.arange(len(self.f_free))
        col = pos[idx]
        val = np.where(col >= 0, val, 0.0)
        col = np.maximum(col, 0)
        if self.n_sides == 2 and side is not None:
            col = col + side[:, None] * len(self.f_free)
        return col, val

    def f_matrix(self, theta: np.ndarray, side: int = 0) -> np.ndarray:
        """Dense (M, n_params) matrix giving f(θ) (log falloff) from β."""
        theta = np.asarray(theta, dtype=np.float64).ravel()
        col, val = self.f_rows(theta, np.full(theta.shape, side, dtype=np.int64))
        out = np.zeros((theta.size, self.n_params))
        np.add.at(out, (np.arange(theta.size)[:, None], col), val)
        return out

    def wall_rows(self, psi: np.ndarray, elev: np.ndarray):
        """The wall part: the 16 columns' offsets from a row's cell (within the w block),
        the values (N, 16; a transposed view of a (16, N) array) and each row's cell."""
        jp, vp = cubic_span_values(psi, self.t_psi)
        je, ve = cubic_span_values(elev, self.t_e)
        n_e = len(self.t_e) - 4
        cell = jp * n_e + je
        offsets = (np.arange(4)[:, None] * n_e + np.arange(4)[None, :]).ravel()
        vw = np.empty((16, cell.size))
        for a in range(4):
            np.multiply(vp[a], ve, out=vw[4 * a:4 * a + 4])
        return offsets, vw.T, cell

    def row_order(self, s) -> np.ndarray:
        """The samples in wall-cell order, and within a cell in falloff-span order (the
        order :class:`measure.illumination.solve.Normal` works in: rows given in it need
        no gathers there); two stable counting sorts."""
        k = 3
        jp = span_index(np.clip(s.psi, self.t_psi[k], self.t_psi[-k - 1]), self.t_psi)
        je = span_index(np.clip(s.elev, self.t_e[k], self.t_e[-k - 1]), self.t_e)
        cell = (jp - k) * (len(self.t_e) - 4) + (je - k)
        span = span_index(np.clip(s.theta, self.t_f[k], self.t_f[-k - 1]), self.t_f)
        by_span = np.argsort(span.astype(np.int16), kind="stable")
        key = cell[by_span]
        key = key.astype(np.int16) if key.max() < np.iinfo(np.int16).max else key
        return by_span[np.argsort(key, kind="stable")]

    def rows(self, s, wall: tuple | None = None, f_basis: tuple | None = None) -> Rows:
        """The rows of the samples ``s`` (``wall``: :meth:`wall_rows` already computed for
        the same wall knots, ``f_basis``: ``bspline_rows(s.theta, t_f)``, both reused)."""
        side = (~s.left).astype(np.int64)
        if f_basis is None:
            f_basis = bspline_rows(s.theta, self.t_f)
        cf, vf = self.f_rows(s.theta, side, f_basis)
        off = self.n_f
        w_first, offsets = off, None
        if self.has_wall:
            offsets, vw, cell = wall if wall is not None else self.wall_rows(s.psi, s.elev)
            off += self.n_w
            g = s.image - 1
            gv = (g >= 0).astype(np.float64)
        else:
            vw = None
            cell = np.full(s.theta.size, -1, dtype=np.int64)
            g = s.image
            gv = np.ones(s.theta.size)
        return Rows(cf, vf, vw, cell, np.maximum(g, 0) + off, gv, f_basis, w_first, offsets)

    def penalty(self, lam_f: float, lam_w: float) -> np.ndarray:
        """The second-difference penalty, dense (n_params, n_params)."""
        p = np.zeros((self.n_params, self.n_params))
        d = _second_diff(self.n_fb)[:, self.f_free]
        pf = lam_f * d.T @ d
        nf1 = len(self.f_free)
        for k in range(self.n_sides):
            p[k * nf1:(k + 1) * nf1, k * nf1:(k + 1) * nf1] = pf
        if self.has_wall:
            n_p, n_e = len(self.t_psi) - 4, len(self.t_e) - 4
            dp = _second_diff(n_p)
            de = _second_diff(n_e)
            pw = (np.kron(dp.T @ dp, np.eye(n_e)) + np.kron(np.eye(n_p), de.T @ de))
            pw = pw + 1e-6 * np.eye(self.n_w)
            o = self.n_f
            p[o:o + self.n_w, o:o + self.n_w] = lam_w * pw
        return p


def falloff_knots(reach: float, spacing: float, edge_spacing: float,
                  edge_zone: float) -> np.ndarray:
    """Clamped cubic knots on [0, reach] at multiples of ``spacing`` (so that whole degrees
    are knots), of ``edge_spacing`` in the last ``edge_zone`` before the reach (where
    fisheye falloff bends fastest); the last interval is merged when shorter than a third
    of ``edge_spacing``."""
    a = math.floor(max(reach - edge_zone, 0.0) / spacing + 1e-9) * spacing
    inner = list(np.arange(0.0, a + 1e-12, spacing))
    k = a + edge_spacing
    while k < reach - edge_spacing / 3:
        inner.append(k)
        k += edge_spacing
    inner = [t for t in inner if t < reach - 1e-12] + [reach]
    return np.r_[[0.0] * 3, inner, [reach] * 3]


def make_design(s, *, reach_rad: float, n_sides: int, knot_f_rad: float,
                knot_w_rad: float, n_images: int, has_wall: bool,
                knot_edge_rad: float = math.radians(1.0),
                edge_zone_rad: float = math.radians(12.0)) -> Design:
    """The design for samples ``s``: falloff knots to the reach, wall knots over the
    directions seen."""
    t_f = falloff_knots(reach_rad, knot_f_rad, knot_edge_rad, edge_zone_rad)
    n_fb = len(t_f) - 4
    first = 2 if n_sides == 1 else 1      # F(0) = 1 (and F'(0) = 0 when symmetric)
    f_free = np.arange(first, n_fb)
    pad = 1e-6
    t_psi = _knots(s.psi.min() - pad, s.psi.max() + pad, knot_w_rad)
    t_e = _knots(s.elev.min() - pad, s.elev.max() + pad, knot_w_rad)
    n_w = (len(t_psi) - 4) * (len(t_e) - 4)
    return Design(t_f, t_psi, t_e, f_free, n_sides, n_w, n_images, has_wall)


def wall_map(design: Design, beta: np.ndarray, s, step_deg: float = 1.0):
    """The wall's relative radiance on a 1° grid of the directions seen (a WallMap)."""
    from measure.illumination.profile import WallMap

    psi = np.arange(s.psi.min(), s.psi.max() + 1e-9, math.radians(step_deg))
    el = np.arange(s.elev.min(), s.elev.max() + 1e-9, math.radians(step_deg))
    ip, vp = bspline_rows(psi, design.t_psi)
    ie, ve = bspline_rows(el, design.t_e)
    n_p, n_e = len(design.t_psi) - 4, len(design.t_e) - 4
    Bp = np.zeros((psi.size, n_p))
    np.put_along_axis(Bp, ip, vp, axis=1)
    Be = np.zeros((el.size, n_e))
    np.put_along_axis(Be, ie, ve, axis=1)
    C = beta[design.n_f:design.n_f + design.n_w].reshape(n_p, n_e)
    logw = Be @ C.T @ Bp.T                       # shape (m, n)
    seen = np.zeros(logw.shape, dtype=bool)
    jp = np.clip(np.round((s.psi - psi[0]) / math.radians(step_deg)).astype(int), 0, psi.size - 1)
    je = np.clip(np.round((s.elev - el[0]) / math.radians(step_deg)).astype(int), 0, el.size - 1)
    seen[je, jp] = True
    seen = _closed(seen, iterations=2) | seen
    w = np.exp(logw)
    w = np.where(seen, w / np.median(w[seen]), np.nan)
    return WallMap(np.degrees(psi), np.degrees(el), w)


def _closed(mask: np.ndarray, *, iterations: int) -> np.ndarray:
    """Binary closing with the 4-connected cross, outside the array counted as empty (as
    ``scipy.ndimage.binary_closing`` does; equal on 300 random masks), by OpenCV: a run
    then never imports scipy.ndimage."""
    import cv2

    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    grown = cv2.dilate(mask.astype(np.uint8), cross, iterations=iterations,
                       borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return cv2.erode(grown, cross, iterations=iterations, borderType=cv2.BORDER_CONSTANT,
                     borderValue=0).astype(bool)
