"""Sub-pixel board corners: a blurred X-junction fitted to the pixels around each corner.

Where four squares meet, the picture is, to first order, two blurred straight steps that
cross: with signed distances d₁, d₂ of a pixel from the two edge lines through the corner
(x₀, y₀) at angles a₁, a₂,

    I(x, y) = m + gₓ·Δx + g_y·Δy + h · (2·[Φ(u₁−δ)Φ(u₂−δ) + Φ(−u₁−δ)Φ(−u₂−δ)] − 1),

uₖ = dₖ/s, Φ the normal cdf, s the blur (a Gaussian's σ, px), m and h the mean level and
contrast, (gₓ, g_y) a linear shading, and δ (in units of s) how far one pair of opposite
squares has shrunk: an overexposed picture's white spreads into the black squares, which
then no longer meet (a white gap at the corner). At δ = 0 the junction term is
erf(u₁/√2)·erf(u₂/√2). It is point-symmetric about (x₀, y₀) for any δ, so neither the blur
nor the spread of white into black moves the fitted corner, and the edges need not be
perpendicular (a board seen obliquely). The window is a disc whose radius is a fixed share
of the local square size (the distance to the neighbouring corners), so a tilted board's
slivers at the rim keep their own small window. All corners are fitted together by a
batched Levenberg–Marquardt solve (numpy), and each gets a standard error from the
covariance σ̂²(JᵀJ)⁻¹ of its fit.

A corner whose fit fails (does not converge, leaves its window, loses its contrast) keeps
its start position with ``ok = False``; nothing is dropped here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

__all__ = ["RefinedCorners", "grid_directions", "refine_corners"]

WINDOW_SHARE = 0.42        # disc radius / distance to the nearest grid neighbour
MIN_RADIUS_PX = 2.5
MAX_RADIUS_PX = 9.0
_N_PAR = 10                # x0, y0, a1, a2, ln s, m, h, gx, gy, spread
_SQRT2 = np.sqrt(2.0)
_DPHI = np.sqrt(2.0 / np.pi)


@dataclass(frozen=True)
class RefinedCorners:
    """Corners measured by the junction fit.

    Attributes
    ----------
    corners_px : ndarray, shape (N, 2)
        Refined (x, y), px; the start where ``ok`` is False.
    sigma_px : ndarray, shape (N,)
        Standard error of each corner, per axis, px (from the fit's covariance; the start's
        assumed error where ``ok`` is False).
    ok : ndarray of bool, shape (N,)
    blur_px : ndarray, shape (N,)
        Fitted blur s, px (NaN where not ok).
    radius_px : ndarray, shape (N,)
        Window radius used, px.
    shift_px : ndarray, shape (N,)
        Distance moved from the start, px.
    """

    corners_px: np.ndarray
    sigma_px: np.ndarray
    ok: np.ndarray
    blur_px: np.ndarray
    radius_px: np.ndarray
    shift_px: np.ndarray


def grid_directions(corners_px: np.ndarray, ids: np.ndarray, inner_corners) -> tuple:
    """Directions of the two grid lines through each corner and the local grid spacing.

    Parameters
    ----------
    corners_px : ndarray, shape (N, 2)
    ids : ndarray of int, shape (N,)
        Row-major index of each corner on a board of ``inner_corners`` (columns, rows).
    inner_corners : tuple of int

    Returns
    -------
    a1, a2 : ndarray, shape (N,)
        Angles (rad) of the row and column direction at each corner (NaN without neighbours).
    spacing_px : ndarray, shape (N,)
        Distance to the nearest grid neighbour, px (NaN without one).
    """
    nx, ny = (int(v) for v in inner_corners)
    grid = np.full((ny, nx, 2), np.nan)
    j, i = np.divmod(np.asarray(ids), nx)
    grid[j, i] = corners_px
    pad = np.full((ny + 2, nx + 2, 2), np.nan)
    pad[1:-1, 1:-1] = grid
    c = pad[j + 1, i + 1]
    out = []
    dists = []
    for (dj, di) in ((0, 1), (1, 0)):
        fwd = pad[j + 1 + dj, i + 1 + di]
        bwd = pad[j + 1 - dj, i + 1 - di]
        v = np.where(np.isfinite(fwd) & np.isfinite(bwd), fwd - bwd,
                     np.where(np.isfinite(fwd), fwd - c, c - bwd))
        out.append(np.arctan2(v[:, 1], v[:, 0]))
        dists += [np.hypot(*(fwd - c).T), np.hypot(*(bwd - c).T)]
    dist = np.stack(dists)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    spacing = dist.min(axis=0) if len(ids) else np.zeros(0)
    spacing = np.where(np.isfinite(spacing), spacing, np.nan)
    return out[0], out[1], spacing


def _model(p, dx, dy):
    """Junction model and Jacobian; p shape (K, 10), dx, dy shape (K, P)."""
    x0, y0, a1, a2, ls, m, h, gx, gy, dl = (p[:, k:k + 1] for k in range(_N_PAR))
    s = np.exp(ls)
    ex, ey = dx - x0, dy - y0
    s1, c1, s2, c2 = np.sin(a1), np.cos(a1), np.sin(a2), np.cos(a2)
    u1 = (-ex * s1 + ey * c1) / s
    u2 = (-ex * s2 + ey * c2) / s
    dd = dl / s
    a_1, a_2, b_1, b_2 = ndtr(u1 - dd), ndtr(u2 - dd), ndtr(-u1 - dd), ndtr(-u2 - dd)
    pa1, pa2 = _pdf(u1 - dd), _pdf(u2 - dd)
    pb1, pb2 = _pdf(-u1 - dd), _pdf(-u2 - dd)
    junction = 2 * (a_1 * a_2 + b_1 * b_2) - 1       # e1·e2 where dl = 0
    j1 = 2 * (pa1 * a_2 - pb1 * b_2)                 # d junction / d u1
    j2 = 2 * (a_1 * pa2 - b_1 * pb2)
    jd = -2 * (pa1 * a_2 + a_1 * pa2 + pb1 * b_2 + b_1 * pb2)
    pred = m + gx * dx + gy * dy + h * junction
    k1, k2 = h * j1 / s, h * j2 / s                  # dI/dd1, dI/dd2
    jac = np.stack([k1 * s1 + k2 * s2,
                    -k1 * c1 - k2 * c2,
                    k1 * (-ex * c1 - ey * s1),
                    k2 * (-ex * c2 - ey * s2),
                    -h * (j1 * u1 + j2 * u2 + jd * dd),
                    np.ones_like(dx), junction, dx, dy, h * jd / s], axis=-1)
    return pred, jac


def _pdf(u):
    return np.exp(-0.5 * u * u) / np.sqrt(2 * np.pi)


def _windows(img, start, radius, half):
    """Pixel offsets and values of a square window per corner; weight 1 inside the disc."""
    h_img, w_img = img.shape
    off = np.arange(-half, half + 1)
    oy, ox = np.meshgrid(off, off, indexing="ij")
    base = np.rint(start).astype(int)
    xs = base[:, 0:1] + ox.ravel()[None]
    ys = base[:, 1:2] + oy.ravel()[None]
    inside = (xs >= 0) & (xs < w_img) & (ys >= 0) & (ys < h_img)
    vals = img[np.clip(ys, 0, h_img - 1), np.clip(xs, 0, w_img - 1)]
    dx = xs - start[:, 0:1]
    dy = ys - start[:, 1:2]
    wgt = (inside & (dx * dx + dy * dy <= radius[:, None] ** 2)).astype(np.float64)
    return dx.astype(np.float64), dy.astype(np.float64), vals, wgt


def _initial_levels(vals, wgt, dx, dy, a1, a2, s0):
    """m and h from a linear solve at the start geometry."""
    p = np.zeros((len(vals), _N_PAR))
    p[:, 2], p[:, 3], p[:, 4] = a1, a2, np.log(s0)
    _, jac = _model(p, dx, dy)
    basis = jac[..., 6]
    sw = wgt.sum(axis=1)
    mb = (basis * wgt).sum(axis=1) / np.maximum(sw, 1)
    mv = (vals * wgt).sum(axis=1) / np.maximum(sw, 1)
    cov = ((basis - mb[:, None]) * (vals - mv[:, None]) * wgt).sum(axis=1)
    var = (((basis - mb[:, None]) ** 2) * wgt).sum(axis=1)
    h = cov / np.maximum(var, 1e-12)
    p[:, 5], p[:, 6] = mv - h * mb, h
    return p


def _lm(p, dx, dy, vals, wgt, n_iter):
    """Batched Levenberg–Marquardt; returns p, the Gauss–Newton matrix and the cost."""
    lam = np.full(len(p), 1e-3)
    pred, jac = _model(p, dx, dy)
    cost = ((vals - pred) ** 2 * wgt).sum(axis=1)
    eye = np.eye(_N_PAR)
    for _ in range(n_iter):
        jw = jac * wgt[..., None]
        a = np.matmul(jw.transpose(0, 2, 1), jac)
        g = np.matmul(jw.transpose(0, 2, 1), (vals - pred)[..., None])[..., 0]
        diag = np.einsum("kii->ki", a)
        damped = a + lam[:, None, None] * (diag[:, :, None] * eye + 1e-9 * eye)
        try:
            step = np.linalg.solve(damped, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = np.stack([np.linalg.lstsq(d, v, rcond=None)[0] for d, v in zip(damped, g,
                                                                                  strict=True)])
        trial = p + step
        pred_t, jac_t = _model(trial, dx, dy)
        cost_t = ((vals - pred_t) ** 2 * wgt).sum(axis=1)
        better = np.isfinite(cost_t) & (cost_t < cost)
        p = np.where(better[:, None], trial, p)
        pred = np.where(better[:, None], pred_t, pred)
        jac = np.where(better[:, None, None], jac_t, jac)
        cost = np.where(better, cost_t, cost)
        lam = np.where(better, lam * 0.3, lam * 10.0)
    jw = jac * wgt[..., None]
    return p, np.matmul(jw.transpose(0, 2, 1), jac), cost


def refine_corners(image, corners_px, ids, inner_corners, *, start_sigma_px: float = 0.5,
                   n_iter: int = 25, radius_px=None,
                   window_share: float = WINDOW_SHARE) -> RefinedCorners:
    """Measure every corner again by the junction fit (see the module docstring).

    Parameters
    ----------
    image : ndarray, shape (H, W)
        The picture, gray levels (any scale); not modified.
    corners_px : ndarray, shape (N, 2)
        Start positions (the detector's, or the fitted grid's).
    ids : ndarray of int, shape (N,)
        Row-major corner index on the board (neighbours set the window and start angles).
    inner_corners : tuple of int
        (columns, rows) of the board.
    start_sigma_px : float
        Error assigned to a corner whose fit fails.
    n_iter : int
        Levenberg–Marquardt iterations.
    radius_px : ndarray, shape (N,), optional
        Window radius per corner; default ``window_share`` × the nearest-neighbour distance,
        clipped to [2.5, 9] px.
    window_share : float
        Disc radius over the grid spacing (smaller for a ChArUco board, whose markers sit
        a margin inside the white squares).

    Returns
    -------
    RefinedCorners

    Examples
    --------
    >>> yy, xx = np.mgrid[0:21, 0:21].astype(float)
    >>> from scipy.special import erf
    >>> img = 0.5 + 0.4 * erf((xx - 10.3) / 1.2) * erf((yy - 9.8) / 1.2)
    >>> r = refine_corners(img, np.array([[10.0, 10.0]]), np.array([0]), (1, 1),
    ...                    radius_px=np.array([6.0]))
    >>> np.round(r.corners_px, 3).tolist()
    [[10.3, 9.8]]
    """
    img = np.asarray(image, dtype=np.float64)
    start = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    n = len(start)
    a1, a2, spacing = grid_directions(start, np.asarray(ids), inner_corners)
    a1 = np.where(np.isfinite(a1), a1, 0.0)
    a2 = np.where(np.isfinite(a2), a2, np.pi / 2)
    if radius_px is None:
        sp = np.where(np.isfinite(spacing), spacing, 2 * MAX_RADIUS_PX)
        radius = np.clip(window_share * sp, MIN_RADIUS_PX, MAX_RADIUS_PX)
    else:
        radius = np.broadcast_to(np.asarray(radius_px, np.float64), (n,)).copy()
    half = int(np.ceil(radius.max())) if n else 1
    dx, dy, vals, wgt = _windows(img, start, radius, half)
    s0 = np.clip(radius / 4, 0.6, 2.0)
    p = _initial_levels(vals, wgt, dx, dy, a1, a2, s0)
    p, hess, cost = _lm(p, dx, dy, vals, wgt, n_iter)
    shift = np.hypot(p[:, 0], p[:, 1])
    n_px = wgt.sum(axis=1)
    dof = np.maximum(n_px - _N_PAR, 1)
    var_res = cost / dof
    try:
        cov = np.linalg.inv(hess + 1e-12 * np.eye(_N_PAR))
        var_xy = np.clip(cov[:, 0, 0], 0, None) + np.clip(cov[:, 1, 1], 0, None)
        sigma = np.sqrt(var_res * var_xy / 2)
    except np.linalg.LinAlgError:
        sigma = np.full(n, np.nan)
    blur = np.exp(p[:, 4])
    noise = np.sqrt(var_res)
    sep = np.abs(np.sin(p[:, 2] - p[:, 3]))
    ok = (np.isfinite(sigma) & (shift < 0.6 * radius) & (blur > 0.2) & (blur < radius)
          & (np.abs(p[:, 6]) > 4 * noise) & (sep > np.sin(np.radians(12)))
          & (n_px > 3 * _N_PAR))
    out = np.where(ok[:, None], start + p[:, :2], start)
    sig = np.where(ok, sigma, start_sigma_px)
    return RefinedCorners(corners_px=out, sigma_px=sig, ok=ok,
                          blur_px=np.where(ok, blur, np.nan), radius_px=radius,
                          shift_px=np.where(ok, shift, 0.0))
