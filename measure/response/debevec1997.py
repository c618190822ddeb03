"""Debevec & Malik (1997): the log inverse response from a bracket, by linear least squares.

P. E. Debevec and J. Malik, "Recovering high dynamic range radiance maps from photographs",
SIGGRAPH 1997. Every observation of pixel i in frame j gives g(Z_ij) = ln E_i + ln t_j.

What this implementation adds to the paper's recipe (each for a measured reason, see
``benchmarks/bench_response.py``):

- g is a cubic B-spline in a warped code coordinate (logit-like, dense knots near black and
  white) instead of one unknown per code: 16-bit codes cost no more than 8-bit ones and the
  curve is smooth without a large smoothness term that bends it;
- monotonic by construction: the spline coefficients are cumulative sums of non-negative
  increments (a bounded least-squares problem, solved by active sets:
  ``measure.numerics.bounded_lstsq``);
- the pixel radiances ln E_i are eliminated exactly (weighted centring per pixel), so the
  solve is a small dense problem in the spline and the free exposure times only;
- noise-aware weights: 1 / variance of g(Z), i.e. 1 / (g'(Z)² σ_Z²(Z)), with the code noise
  σ_Z(Z) measured from the residuals themselves (iteratively reweighted), floored at the
  quantisation noise, and a Huber cut for outliers (JPEG ringing);
- the free exposure times are estimated jointly (with standard errors).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from measure.bspline import Spline, basis, local_basis
from measure.numerics import bounded_lstsq
from measure.response._common import MethodFit, Samples

NAME = "debevec1997"

_EPS = 0.02  # warp offset: s = ln(x + eps) − ln(1 − x + eps), x = code / zmax


def _warp(codes, zmax: int) -> np.ndarray:
    x = np.asarray(codes, dtype=np.float64) / zmax
    return np.log(x + _EPS) - np.log(1.0 - x + _EPS)


def _dwarp(codes, zmax: int) -> np.ndarray:
    x = np.asarray(codes, dtype=np.float64) / zmax
    return (1.0 / (x + _EPS) + 1.0 / (1.0 - x + _EPS)) / zmax


def _d2warp(codes, zmax: int) -> np.ndarray:
    x = np.asarray(codes, dtype=np.float64) / zmax
    return (-1.0 / (x + _EPS) ** 2 + 1.0 / (1.0 - x + _EPS) ** 2) / zmax ** 2


def _log_density_slope(z: np.ndarray, lo: int, hi: int, at: np.ndarray) -> np.ndarray:
    """d ln p(Z) / dZ of the observed codes, smoothed, evaluated at ``at`` (per code)."""
    width = max(1.0, (hi - lo + 1) / 128.0)
    nb = max(int(np.ceil((hi - lo + 1) / width)), 4)
    edges = lo + width * np.arange(nb + 1)
    cnt = np.bincount(np.clip(((z - lo) / width).astype(np.int64), 0, nb - 1),
                      minlength=nb).astype(np.float64)
    ker = np.array([1.0, 2.0, 3.0, 2.0, 1.0])
    sm = np.convolve(np.pad(cnt, 2, mode="edge"), ker / ker.sum(), mode="valid")
    lp = np.log(np.maximum(sm, 0.5))
    centres = 0.5 * (edges[:-1] + edges[1:]) - 0.5
    slope = np.gradient(lp, centres)
    slope[:2] = slope[-2:] = 0.0  # the ends are cut by the masks, not by the scene
    return np.interp(at, centres, slope)


def _group_mean(values: np.ndarray, w: np.ndarray, starts: np.ndarray, grp: np.ndarray,
                W: np.ndarray) -> np.ndarray:
    """Per-pixel weighted mean of ``values`` (rows grouped by pixel), broadcast to rows."""
    if values.ndim == 1:
        return (np.add.reduceat(values * w, starts) / W)[grp]
    return (np.add.reduceat(values * w[:, None], starts, axis=0) / W[:, None])[grp]


def _table_median(table: np.ndarray, count: np.ndarray, inv: np.ndarray, cut: np.ndarray,
                  cut_values: np.ndarray) -> float:
    """``np.median`` of the values ``table[inv]`` with the entries ``cut`` replaced by
    ``cut_values``, from the table's distinct values and their counts (``count``, of
    ``inv``): a sort of a few hundred values, not a partition of every observation."""
    c = count - np.bincount(inv[cut], minlength=table.size)
    values = np.concatenate([table, cut_values])
    weights = np.concatenate([c, np.ones(cut.size, dtype=c.dtype)])
    order = np.argsort(values, kind="stable")
    rank = np.cumsum(weights[order])  # how many values are ≤ each, in sorted order
    n = int(rank[-1])
    lo, hi = np.searchsorted(rank, [(n - 1) // 2, n // 2], side="right")
    a, b = values[order[lo]], values[order[hi]]
    return float(a) if n % 2 else float((a + b) / 2.0)


def _binned_scale(v: np.ndarray, bins: np.ndarray, nb: int, cnt=None) -> np.ndarray:
    """Robust variance per bin from squared normal residuals ``v`` (NaN for empty bins).

    exp(mean ln v) is σ²·exp(ψ(½) + ln 2) = 0.2807 σ² for v = σ² χ²(1): a log-mean, not
    swayed much by outliers, and vectorised (bincount) where a median is not.
    """
    cnt = np.bincount(bins, minlength=nb) if cnt is None else cnt
    lv = np.log(np.maximum(v, 1e-30))
    m = np.bincount(bins, weights=lv, minlength=nb) / np.maximum(cnt, 1)
    out = np.exp(m) / 0.2807
    out[cnt == 0] = np.nan
    return out


@dataclass(frozen=True)
class _Design:
    """The least-squares layout, in code space: observations (pixel, frame) dense, invalid
    ones weight 0.

    An observation's row of the design depends only on its code and its frame: the spline
    increments' columns at the code, then −1 for the frame's time where free. So the rows
    are held once per (distinct code, frame) *cell* that occurs (``Xc``, (C, nd + nf)) and each
    observation names its cell (``cell``, shape (M, P)); the normal matrix is the cells'
    weighted sum plus the per-pixel centring. ``b`` the pinned log times; the
    second-difference penalty ``pen`` on c = T·[c0, d].

    The reweighting works on the valid observations alone (n of them, in row-major order:
    weights, residuals and right sides are (n,) arrays, per-pixel sums bincounts over
    ``vrow``): the dense (M, P) layout carried a quarter of zero weights through every
    operation and a gather a round to leave them out."""

    codes: np.ndarray       # (M, P)
    valid: np.ndarray       # (M, P)
    zc: np.ndarray          # codes clipped to lo … hi, (M, P)
    u: np.ndarray           # (U,) the distinct clipped codes
    s_u: np.ndarray         # (U,) their warped codes
    inv: np.ndarray         # (M, P) index of each observation's code in u
    cell: np.ndarray        # (M, P) its cell's row in Xc
    Xc: np.ndarray          # (C, nd + nf) the design row of each cell
    b: np.ndarray           # (P,) the pinned log times (0 where free), every pixel's right side
    knots: np.ndarray
    T: np.ndarray
    pen: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    fidx: np.ndarray
    nd: int
    K: int
    s_lo: float
    s_hi: float
    vflat: np.ndarray       # (n,) the valid observations' flat indices in (M, P), in order
    vrow: np.ndarray        # (n,) their pixels (rows)
    inv_v: np.ndarray       # (n,) their codes' indices in u
    dA_u: np.ndarray        # (U, nd) d/dcode of the spline columns at u: g'(u) = dA_u · d
    cell_v: np.ndarray      # (n,) the valid observations' cells
    at4: np.ndarray         # (4·n,) basis index·M + pixel of their 4 non-zero B-splines
    N4: np.ndarray          # (4, n) those B-splines' values (observations along the rows)
    work4: np.ndarray       # (4, n) scratch for their weighted values (one array a design:
                            # a fresh 2 MB one a solve cost its page faults, ~1 ms here)
    b_v: np.ndarray         # (n,) the pinned log time of each valid observation's frame
    free_sel: np.ndarray    # the valid observations in free frames …
    free_at: np.ndarray     # … and their (free time k)·M + pixel
    count_u: np.ndarray     # (U,) valid observations a distinct code
    A_u: np.ndarray         # (U, nd) the spline columns at u: g(u) = A_u · d (c0 = 0)

    def per_obs(self, table: np.ndarray) -> np.ndarray:
        """A per-code table (U,) at every valid observation."""
        return table[self.inv_v]

    def at_valid(self, x: np.ndarray) -> np.ndarray:
        """An (M, P) array at the valid observations (``x[valid]``), by their indices (an
        index gather: half a boolean mask's time, a third of ``take``'s)."""
        return x.ravel()[self.vflat]


def _distinct(zc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, inv): the distinct values of ``zc`` and each entry's index in them (a table for
    integer codes, np.unique otherwise)."""
    lo = float(zc.min()) if zc.size else 0.0
    whole = np.issubdtype(zc.dtype, np.integer) or bool(np.all(zc == np.floor(zc)))
    if zc.size and whole and float(zc.max()) - lo < max(2 ** 17, 4 * zc.size):
        zi = (zc - lo).astype(np.int64)
        present = np.flatnonzero(np.bincount(zi.ravel()))
        index = np.zeros(int(zi.max()) + 1, dtype=np.int64)
        index[present] = np.arange(present.size)
        return present + lo, index[zi]
    u, inv = np.unique(zc, return_inverse=True)
    return u, inv.reshape(zc.shape)


def _design(samples: Samples, log_t, free, n_segments) -> _Design:
    """Pixels seen in two frames or more, the warped spline basis and the columns."""
    zmax, lo, hi = samples.zmax, samples.lo_code, samples.hi_code
    valid = samples.valid & (samples.codes >= lo) & (samples.codes <= hi)
    keep = valid.sum(axis=1) >= 2
    codes, valid = samples.codes[keep], valid[keep]
    M, P = codes.shape  # dense layout (pixel, frame); invalid entries get weight 0
    free = np.asarray(free, dtype=bool)
    fidx = np.flatnonzero(free)
    nf = fidx.size
    nseg = n_segments or (8 if zmax <= 255 else 10)
    s_lo, s_hi = float(_warp(lo, zmax)), float(_warp(hi, zmax))
    inner = np.linspace(s_lo, s_hi, nseg + 1)
    knots = np.r_[[s_lo] * 3, inner, [s_hi] * 3]
    K = nseg + 3
    zc = np.clip(codes, lo, hi)
    u, inv = _distinct(zc)
    s_u = _warp(u, zmax)
    B = basis(s_u, knots, 3)  # shape (U, K)
    A = np.cumsum(B[:, ::-1], axis=1)[:, ::-1][:, 1:]  # c_k = c0 + sum_{m<=k} d_m; drop c0
    nd = K - 1
    dB = basis(np.clip(s_u, s_lo, s_hi), knots, 3, nu=1) * _dwarp(u, zmax)[:, None]
    dA = np.cumsum(dB[:, ::-1], axis=1)[:, ::-1][:, 1:]  # shape (U, nd)
    vrow, vcol = np.nonzero(valid)  # the valid observations, row-major: pixel and frame
    vflat = vrow * P + vcol
    # the (code, frame) cells that occur (8-bit: ≤ 256·P; deeper codes: ≤ the observations)
    knot_i, N_u = local_basis(np.ascontiguousarray(s_u), knots, 3, 0)  # B's 4 non-zeros a code
    cell_key = inv * P + np.arange(P)
    present = np.flatnonzero(np.bincount(cell_key.ravel(), minlength=u.size * P))
    index = np.zeros(u.size * P, dtype=np.int64)
    index[present] = np.arange(present.size)
    occupied, cell = present, index[cell_key]
    occupied = occupied.astype(np.int64)
    Xc = np.zeros((occupied.size, nd + nf))
    Xc[:, :nd] = A[occupied // P]
    for k, j in enumerate(fidx):
        Xc[occupied % P == j, nd + k] = -1.0
    b = np.where(free, 0.0, log_t).astype(np.float64)  # shape (P,): every pixel's row
    # second-difference penalty on c = T [c0, d]  (c0 drops out of differences)
    D2 = np.diff(np.eye(K), 2, axis=0)
    T = np.tril(np.ones((K, K)))[:, 1:]
    pen = np.hstack([D2 @ T, np.zeros((K - 2, nf))])
    lb = np.r_[np.zeros(nd), np.full(nf, -np.inf)]
    ub = np.full(nd + nf, np.inf)
    inv_v = inv.ravel()[vflat]
    base = (knot_i[inv_v] - 3) * M
    base += vrow
    at4 = np.empty((4, vflat.size), dtype=np.int64)
    for j in range(4):
        np.add(base, j * M, out=at4[j])
    k_of = np.full(P, -1)
    k_of[fidx] = np.arange(nf)
    free_sel = np.flatnonzero(k_of[vcol] >= 0)
    free_at = k_of[vcol[free_sel]] * M + vrow[free_sel]
    return _Design(codes, valid, zc, u, s_u, inv, cell, Xc, b, knots, T, pen, lb, ub, fidx, nd,
                   K, s_lo, s_hi, vflat, vrow, inv_v, dA, cell.ravel()[vflat],
                   at4.ravel(), np.ascontiguousarray(N_u[inv_v].T), np.empty((4, vflat.size)),
                   b[vcol], free_sel, free_at, np.bincount(inv_v, minlength=u.size), A)


def _pixel_sums(d: _Design, x_v: np.ndarray) -> np.ndarray:
    """Per-pixel sums (M,) of a value of each valid observation."""
    return np.bincount(d.vrow, weights=x_v, minlength=d.codes.shape[0])


def _normal_equations(d: _Design, w_v, b_v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(G, h, W) of the weighted problem with the pixels' ln E eliminated: the cells'
    weighted sums of x xᵀ and x b, minus each pixel's S Sᵀ / W (S its weighted sum of rows,
    W of weights); ``w_v``, ``b_v`` the valid observations' weights and right sides."""
    ncell, M = d.Xc.shape[0], d.codes.shape[0]
    wb_v = w_v * b_v
    cw = np.bincount(d.cell_v, weights=w_v, minlength=ncell)
    cb = np.bincount(d.cell_v, weights=wb_v, minlength=ncell)
    W = _pixel_sums(d, w_v)  # shape (M,)
    # per-pixel weighted sums of the columns, held transposed (St, (nd + nf, M): the
    # scaling by 1/W runs along the contiguous axis): of the 4 non-zero B-splines of each
    # observation (one bincount, (K, M)), then the increments' columns A[:, j] = Σ_{k>j} B
    # (a cumulative sum; not the (M, P, nd) product of the design: 2-3× the time)
    np.multiply(d.N4, w_v, out=d.work4)
    SB = np.bincount(d.at4, weights=d.work4.ravel(), minlength=d.K * M).reshape(d.K, M)
    St = np.empty((d.Xc.shape[1], M))
    np.cumsum(SB[:0:-1], axis=0, out=St[d.nd - 1::-1])
    if d.fidx.size:
        St[d.nd:] = -np.bincount(d.free_at, weights=w_v[d.free_sel],
                                 minlength=d.fidx.size * M).reshape(-1, M)
    sb = _pixel_sums(d, wb_v)
    G = (d.Xc * cw[:, None]).T @ d.Xc - (St / W) @ St.T
    h = d.Xc.T @ cb - St @ (sb / W)
    return G, h, W


def _solve(d: _Design, w_v, b_v, smoothing, zmax, start=None):
    """One weighted solve with the pixels' ln E eliminated (per-pixel weighted centring).

    ``start``: the last solve's solution, whose active set the bounded solve tries first
    (the same optimum; the IRLS rounds rarely change the active set).

    Returns ``(sol, R, r_v, spl, dgf, gp_u)``: the solution, the Cholesky factor of the
    normal matrix, the valid observations' residuals about their pixel's mean, the spline g
    and its derivative in codes, and that derivative at the distinct codes ``d.u``."""
    G, h, W = _normal_equations(d, w_v, b_v)
    lam = smoothing * w_v.sum() / d.K
    G += lam * d.pen.T @ d.pen
    G[np.diag_indices_from(G)] += 1e-12 * np.trace(G) / G.shape[0]
    # ||M x − rhs||² = ||R x − y||² + const with G = RᵀR
    R = np.linalg.cholesky(G).T
    y = np.linalg.solve(R.T, h)
    sol = bounded_lstsq(R, y, np.isfinite(d.lb), start=start)  # (d.ub: none)
    pred = (d.Xc @ sol)[d.cell_v] - b_v
    r_v = pred - (_pixel_sums(d, w_v * pred) / W)[d.vrow]  # minus the pixel's mean: ln E_i
    c = d.T @ sol[:d.nd]
    spl = Spline(d.knots, c, 3)  # c0 = 0: the offset is free (absorbed by ln E_i)
    dspl = spl.derivative()
    s_lo, s_hi = d.s_lo, d.s_hi

    def dgf(zz, dspl=dspl):
        zz = np.asarray(zz, dtype=np.float64)
        return dspl(np.clip(_warp(zz, zmax), s_lo, s_hi)) * _dwarp(zz, zmax)

    return sol, R, r_v, spl, dgf, d.dA_u @ sol[:d.nd]


def _noise_weights(d: _Design, w_v, rv, gp_u, bins, huber):
    """New weights from the residuals: 1 / variance of g(Z) with the code noise measured per
    warped-code bin (floored at the quantisation noise), a Huber cut, capped at 30× the
    median. Returns ``(w_v, vz_u)`` (vz_u the code-noise variance per distinct code), or
    None where fewer than two bins have 20 observations."""
    bi, centres, nb = bins
    W = _pixel_sums(d, w_v)
    # noise in code units from residuals: var(r) = σ²(1 − w/W)
    hlev = np.clip(w_v / W[d.vrow], 0, 0.95)
    # what depends on the code alone is formed per distinct code and gathered (the same
    # values as formed per observation, in a fortieth of the operations)
    gp2_u = np.maximum(gp_u, 1e-12) ** 2
    vz = rv ** 2 / (1.0 - hlev) / d.per_obs(gp2_u)
    cnt = np.bincount(bi, minlength=nb)
    med = _binned_scale(vz, bi, nb, cnt)
    ok = np.isfinite(med) & (cnt >= 20)
    if ok.sum() < 2:
        return None
    vz_u = np.maximum(np.interp(d.s_u, centres[ok], med[ok]), 1.0 / 12.0)
    var_u = gp2_u * vz_u  # quantisation floor above
    w_u = 1.0 / var_u
    wv = d.per_obs(w_u)
    zr = np.abs(rv) / d.per_obs(np.sqrt(var_u))
    cut = np.flatnonzero(zr > huber)
    wv[cut] = wv[cut] * huber / np.maximum(zr[cut], 1e-12)
    wv = wv / _table_median(w_u, d.count_u, d.inv_v, cut, wv[cut])
    return np.minimum(wv, 30.0), vz_u  # no observation may dominate (flat g', tiny σ)


def _debiased_rhs(d: _Design, spl, vz_u, zmax, lo, hi):
    """The pinned log times minus the second-order bias of averaging ln E·t over the pixels
    seen at code Z, for code noise σ_Z: E[g(Z_true) | Z] ≈ g(Z) + g'σ²·d ln p/dZ (Tweedie)
    + ½ g''σ² (Jensen)."""
    dspl = spl.derivative()
    u, su = d.u, np.clip(d.s_u, d.s_lo, d.s_hi)  # per distinct code, then per observation
    d1 = dspl(su)
    d2 = dspl.derivative()(su)
    g1 = d.per_obs(d1 * _dwarp(u, zmax))
    g2 = d.per_obs(d2 * _dwarp(u, zmax) ** 2 + d1 * _d2warp(u, zmax))
    psi = d.per_obs(_log_density_slope(d.at_valid(d.zc), lo, hi, u))
    vz_s = d.per_obs(vz_u)
    delta = np.clip(g1 * vz_s * psi + 0.5 * g2 * vz_s, -0.2, 0.2)
    return d.b_v - delta


def _free_time_se(d: _Design, sol, R, wv, r, n_pixels) -> np.ndarray:
    """Standard errors of the free log times (0 where pinned) from the factor's inverse."""
    se = np.zeros(d.codes.shape[1])
    if d.fidx.size:
        dof = max(r.size - sol.size - n_pixels, 1)
        s2 = float(np.sum(wv * r ** 2) / dof)
        try:
            cov = np.linalg.inv(R.T @ R) * s2
            se[d.fidx] = np.sqrt(np.clip(np.diag(cov)[d.nd:], 0, None))
        except np.linalg.LinAlgError:
            se[d.fidx] = np.nan
    return se


def _curve_u(d: _Design, sol: np.ndarray) -> np.ndarray:
    """g(u) − g(top distinct code) at the distinct codes: the curve as published (its
    offset removed), from the solution's increments."""
    g_u = d.A_u @ sol[:d.nd]
    return g_u - g_u[-1]


def fit(samples: Samples, log_t: np.ndarray, free: np.ndarray, *, n_segments: int | None = None,
        smoothing: float = 1e-4, max_iter: int = 3, tol_ln: float = 0.0, huber: float = 3.0,
        debias: bool = False) -> MethodFit:
    """Fit g(Z) = ln E·t and the free log exposure times.

    The noise-aware weights depend on the curve (1 / (g'² σ_Z²)) and the curve on the
    weights; the fit alternates them ``max_iter`` rounds after the hat-weighted solve, or
    until a round moves g(Z) − g(hi) by less than ``tol_ln`` at every fitted code. The
    default, three rounds and no tolerance, is an early-stopped iteration, NOT its fixed
    point, kept because no rule measured was at least as accurate everywhere:

    - converged, the s28 bench session's red and blue curves are far closer to the truth
      (codes 5–95 %: red 8.6 → 1.5 % rms, blue 5.0 → 1.8 %; their hat solve leaves the toe
      flat, g' = 0 at the monotonicity bound, so the first rounds put the toe at the 30×
      weight cap and need ~10 rounds to leave it); on bench_response's brackets every
      channel within 0.01 pp or better (blue up to 0.25 pp);
    - but on the canon-s3 real bracket (4 frames 6–10× apart) the green curve drifts for
      ~20 rounds and its self-consistency gets worse (worst pair 9.4 → 31.7 %, shape
      32.7 → 67.7 %, OpenCV's 44 %), and the fixed point is not unique: on a dark synthetic
      bracket (read noise 40 e⁻) red converges to 2.3 % rms from the hat start and to
      4.2 % from green's converged weights, each stationary (a round moves it < 1e-4;
      codes < 10 keep 5.9 % of the weight at the one, 0.02 % at the other; a quarter of
      all observations sit at the 30× cap at both): the weight model has more than one
      self-consistent toe.

    Weight models without the 1/g'² feedback were tried against the truth (rms %, codes
    5–95 %, green/red/blue; s28; dark 200×300 read noise 40 e⁻ seed 0; 2000×1312 8-bit
    seed 0, 16-bit seed 0; today 1.38/8.55/4.98, 3.54/2.36/4.18, .333/.454/.676,
    .187/.132/.158), none at least as accurate in every channel: (a) the ln-exposure
    variance per warped-code bin taken from the residuals themselves (shot + read noise
    seen in ln E·t, no division by g'), floored at quantisation through the curve's mean
    slope: converges in 4–7 rounds; 1.04/1.10/1.41, 3.54/4.20/4.17, .319/.445/.746,
    .186/.130/.156; (b) (a) with ``debias`` (Tweedie + Jensen, σ_Z from (a) with g'
    floored at 0.1× its mean): 1.05/0.98/1.30, 0.97/1.64/1.68, .419/.434/.705,
    .407/.469/.467, canon-s3 green worst pair 9.4 → 12.6 %; (c) (a) with the Jensen term
    alone: 1.25/1.26/1.63, 2.07/2.83/2.58, .347/.423/.725, .048/.060/.099; (d) today's
    weights with the Jensen term alone: 1.55/6.82/5.00, 2.01/1.23/2.59, .356/.432/.655,
    .048/.056/.096. The dark bracket's red needs the Tweedie term, which costs the clean
    brackets their accuracy (16-bit ×2); the Jensen term alone quarters the 16-bit error.

    ``iterations`` and ``step_ln`` of the result say how far the last round moved.

    Parameters
    ----------
    samples : Samples
        Codes of M pixels in P frames and their validity.
    log_t : ndarray, shape (P,)
        Log exposure times; the pinned ones are kept, the free ones are starting values.
    free : ndarray, shape (P,), bool
        Which times to estimate. At least two must be pinned (the gauge of the problem).
    n_segments : int, optional
        Spline segments (default 8 for 8-bit codes, 10 for deeper ones: JPEG artefacts put
        wiggles into more flexible curves; on six synthetic JPEG brackets 8 segments gave
        0.33–0.42 % rms, 10 gave 0.33–0.54 %, 16 gave 0.38–0.67 %).
    smoothing : float
        Weight of the second-difference penalty on the spline coefficients, relative to the
        mean data weight per coefficient.
    max_iter : int
        Noise re-estimation rounds after the first (hat-weighted) solve, at most.
    tol_ln : float
        Stop once a round moves g(Z) − g(hi) by less than this at every fitted code, ln
        exposure (0: run ``max_iter`` rounds).
    huber : float
        Residuals beyond ``huber`` σ are down-weighted (Huber).
    debias : bool
        Remove the second-order bias that code noise puts into ln E·t averaged at a code.

    Returns
    -------
    MethodFit
    """
    zmax, lo, hi = samples.zmax, samples.lo_code, samples.hi_code
    d = _design(samples, log_t, free, n_segments)
    # hat weights first (Debevec's), in code units
    mid = 0.5 * (lo + hi)
    codes_v = d.at_valid(d.codes)
    w = np.maximum(1.0 - np.abs(codes_v - mid) / (0.5 * (hi - lo) + 1.0), 0.02)
    nb = 40
    edges = np.linspace(d.s_lo, d.s_hi, nb + 1)
    bins = (d.per_obs(np.clip(np.searchsorted(edges, d.s_u, side="right") - 1, 0, nb - 1)),
            0.5 * (edges[:-1] + edges[1:]), nb)
    b2 = d.b_v  # the valid observations' pinned log times (less the bias once debiased)
    sol, g_last, step = None, None, float("nan")
    it = 0
    for it in range(max_iter + 1):
        sol, R, r, spl, dgf, gp_u = _solve(d, w, b2, smoothing, zmax, start=sol)
        g_u = _curve_u(d, sol)
        if g_last is not None:
            step = float(np.max(np.abs(g_u - g_last)))
        g_last = g_u
        if it == max_iter or step < tol_ln:
            break
        new = _noise_weights(d, w, r, gp_u, bins, huber)
        if new is None:
            break
        w, vz_u = new
        if debias:
            b2 = _debiased_rhs(d, spl, vz_u, zmax, lo, hi)
    return _result(d, sol, R, r, w, spl, dgf, log_t, zmax, it, step)


def _result(d: _Design, sol, R, r, wv, spl, dgf, log_t, zmax, it, step) -> MethodFit:
    """The MethodFit of the last solve: the times and their errors, g."""
    se = _free_time_se(d, sol, R, wv, r, d.codes.shape[0])
    lt = log_t.astype(np.float64).copy()
    lt[d.fidx] = sol[d.nd:]
    s_lo, s_hi = d.s_lo, d.s_hi

    def g(zz, spl=spl):
        return spl(np.clip(_warp(zz, zmax), s_lo, s_hi))

    return MethodFit(g=g, dg=dgf, log_t=lt, log_t_se=se, obs_codes=d.at_valid(d.codes),
                     obs_residual=r, obs_weight=wv, iterations=it, step_ln=step)
