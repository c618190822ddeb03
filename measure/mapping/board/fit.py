"""The mapping from board corners: intrinsics (f, signed α, centre, optional radial terms)
and one pose per view, by robust least squares, held-out checks and an emcee posterior.

Projection of board point P (mm, on the board's plane Z = 0) seen in view v:

    X = R(ω_v)·P + t_v,   θ = atan2(√(X² + Y²), Z),
    r = f·sin(αθ)/α · (1 + k₁θ² + k₂θ⁴)   (``measure.model.radius`` for the signed α),
    x = c_x + r·X/ρ,  y = c_y + r·Y/ρ,

ω_v a rotation vector (Rodrigues), t_v in mm. θ may exceed 90° (Z < 0): the α model has
no limit there, unlike the Kannala–Brandt form OpenCV implements.

Likelihood of one corner with residual e (px) and its measured standard error σᵢ:
(1 − ε)·N₂(e; 0, σᵢ² + σ₀²) + ε/A (an outlier spread uniformly over the frame of area A).
σ₀ (the excess scatter: JPEG, model) and ε are fitted. A corner is flagged as an outlier
where its posterior outlier probability exceeds ½; flagged corners stay in the tables and
in every rms this module reports, which are over all corners.

Posterior: the view poses are profiled out (for each intrinsics vector, each pose is
moved by one linearised Gauss–Newton step on the inlier-weighted residuals, with the
pose Jacobian of the optimum: a second, non-linear step changed ln L by < 0.05 where it
had fallen by 20), and ``emcee`` (``vectorize=True``) samples the intrinsics, ln σ₀ and ε
from a small ball about the least-squares optimum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from measure.errors import StageError
from measure.model import CameraModel

__all__ = ["BoardData", "BoardFit", "BoardPosterior", "fit_intrinsics", "fit_pose", "heldout",
           "intrinsic_names", "jacobians", "pose_from_rays", "project_board", "rotation_matrices",
           "sample_posterior"]

ALPHA_BOUNDS = (-1.5, 1.5)
K_BOUNDS = (-2.0, 2.0)
LN_SIGMA_BOUNDS = (math.log(1e-3), math.log(50.0))
EPS_MAX = 0.5
ROBUST_SCALE = 3.0          # soft-L1 knee of the least squares, in corner standard errors


def intrinsic_names(n_radial: int) -> tuple[str, ...]:
    return ("f_px", "alpha", "centre_x_px", "centre_y_px", "k1", "k2")[:4 + n_radial]


@dataclass(frozen=True)
class BoardData:
    """Corners of every view, pooled.

    Attributes
    ----------
    xy_px : ndarray, shape (N, 2)
        Measured corners (x, y), px.
    sigma_px : ndarray, shape (N,)
        Their standard errors per axis, px.
    obj_mm : ndarray, shape (N, 3)
        Board coordinates of each corner, mm (Z = 0).
    view : ndarray of int, shape (N,)
        View index of each corner, 0 … V−1.
    n_views : int
    frame_px : tuple of int
        (width, height) of the pictures.
    """

    xy_px: np.ndarray
    sigma_px: np.ndarray
    obj_mm: np.ndarray
    view: np.ndarray
    n_views: int
    frame_px: tuple[int, int]

    def subset(self, views) -> BoardData:
        """The corners of the listed views, renumbered 0 … len(views)−1 in that order."""
        views = list(views)
        remap = np.full(self.n_views, -1)
        remap[views] = np.arange(len(views))
        keep = remap[self.view] >= 0
        return BoardData(self.xy_px[keep], self.sigma_px[keep], self.obj_mm[keep],
                         remap[self.view[keep]], len(views), self.frame_px)


@dataclass(frozen=True)
class BoardFit:
    """A least-squares fit of intrinsics and poses.

    Attributes
    ----------
    intrinsics : ndarray, shape (4 + n_radial,)
        f_px, α, c_x, c_y[, k₁[, k₂]].
    poses : ndarray, shape (V, 6)
        Rotation vector and translation (mm) per view.
    sigma0_px : float
        Excess scatter σ₀ per axis at the optimum.
    residual_px : ndarray, shape (N, 2)
        Predicted minus measured, px.
    theta_rad : ndarray, shape (N,)
        Field angle of each corner.
    """

    intrinsics: np.ndarray
    poses: np.ndarray
    sigma0_px: float
    residual_px: np.ndarray
    theta_rad: np.ndarray

    @property
    def n_radial(self) -> int:
        return len(self.intrinsics) - 4

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.residual_px ** 2, axis=1))))


# ---------------------------------------------------------------------------- projection
def rotation_matrices(rvec) -> np.ndarray:
    """Rodrigues: rotation vectors shape (..., 3) → matrices shape (..., 3, 3)."""
    w = np.asarray(rvec, np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = np.zeros((*w.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24, (1 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * k + b * (k @ k)


def _radius_fast(theta, f, alpha):
    """``measure.model.radius`` for arrays (α shape (W, 1)), θ clipped at the fold π/(2α)."""
    pos = alpha > 0
    theta = np.minimum(theta, np.where(pos, np.pi / 2 / np.where(pos, alpha, 1.0), np.inf))
    q = alpha * np.abs(alpha) * theta * theta
    s = np.sqrt(np.abs(q))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        big = np.where(q > 0, np.sin(s), np.sinh(s)) / np.where(s > 0, s, 1.0)
    series = 1 - q / 6 * (1 - q / 20 * (1 - q / 42 * (1 - q / 72)))
    return f * theta * np.where(np.abs(q) < 1e-3, series, big)


def project_board(intrinsics, poses, obj_mm, view):
    """Pixels and field angles of board points.

    Parameters
    ----------
    intrinsics : ndarray, shape (W, n_i) or (n_i,)
    poses : ndarray, shape (W, V, 6) or (V, 6)
    obj_mm : ndarray, shape (N, 3)
    view : ndarray of int, shape (N,)

    Returns
    -------
    xy : ndarray, shape (W, N, 2) (or (N, 2) for unbatched input)
    theta : ndarray, shape (W, N) (or (N,))
    """
    single = np.ndim(intrinsics) == 1
    q = np.atleast_2d(np.asarray(intrinsics, np.float64))
    ps = np.asarray(poses, np.float64)
    if ps.ndim == 2:
        ps = ps[None]
    rot = rotation_matrices(ps[:, :, :3])[:, view]            # shape (W, N, 3, 3)
    xc = (rot[..., 0] * obj_mm[:, 0, None] + rot[..., 1] * obj_mm[:, 1, None]
          + rot[..., 2] * obj_mm[:, 2, None] + ps[:, view, 3:])
    rho = np.hypot(xc[..., 0], xc[..., 1])
    theta = np.arctan2(rho, xc[..., 2])
    r = _radius_fast(theta, q[:, 0:1], q[:, 1:2])
    t2 = theta * theta
    poly = 1.0
    for k in range(q.shape[1] - 4):
        poly = poly + q[:, 4 + k:5 + k] * t2 ** (k + 1)
    scale = r * poly / np.where(rho > 0, rho, np.inf)
    xy = np.stack([q[:, 2:3] + scale * xc[..., 0], q[:, 3:4] + scale * xc[..., 1]], axis=-1)
    return (xy[0], theta[0]) if single else (xy, theta)


def pose_from_rays(rays, obj_mm) -> np.ndarray:
    """A board pose from unit rays to its points (any direction, also beyond 90°).

    The direct linear solution of rays × (H·(X, Y, 1)) = 0 with H = λ[r₁ r₂ t], then the
    nearest rotation. Returns the 6-vector (rotation vector, t in mm).
    """
    import cv2

    d = np.asarray(rays, np.float64)
    p = np.c_[obj_mm[:, :2], np.ones(len(d))]
    zero = np.zeros_like(p)
    rows1 = np.hstack([zero, -d[:, 2:3] * p, d[:, 1:2] * p])
    rows2 = np.hstack([d[:, 2:3] * p, zero, -d[:, 0:1] * p])
    rows3 = np.hstack([-d[:, 1:2] * p, d[:, 0:1] * p, zero])
    a = np.vstack([rows1, rows2, rows3])
    h = np.linalg.svd(a, full_matrices=False)[2][-1].reshape(3, 3)
    if np.sum(np.einsum("ij,nj->ni", h, p) * d) < 0:
        h = -h
    lam = 2.0 / (np.linalg.norm(h[:, 0]) + np.linalg.norm(h[:, 1]))
    r1, r2, t = h[:, 0] * lam, h[:, 1] * lam, h[:, 2] * lam
    u, _, vt = np.linalg.svd(np.stack([r1, r2, np.cross(r1, r2)], axis=1))
    rot = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    rvec = cv2.Rodrigues(rot)[0].ravel()
    return np.r_[rvec, t]


# ---------------------------------------------------------------------------- least squares
def _bounds(n_i, frame):
    w, h = frame
    lo = np.r_[1.0, ALPHA_BOUNDS[0], -0.5 * w, -0.5 * h, [K_BOUNDS[0]] * (n_i - 4)]
    hi = np.r_[20.0 * max(w, h), ALPHA_BOUNDS[1], 1.5 * w, 1.5 * h, [K_BOUNDS[1]] * (n_i - 4)]
    return lo, hi


def jacobians(q, poses, obj_mm, view, free_i=None):
    """Forward-difference Jacobians of the projected pixels.

    Returns the pixels (N, 2), d pixels / d intrinsics[free_i] (N, 2, n_free) and
    d pixels / d own pose (N, 2, 6): a pose column perturbs that parameter of every view
    at once (each corner depends on its own view's pose only).
    """
    q = np.asarray(q, np.float64)
    free_i = range(len(q)) if free_i is None else free_i
    base = project_board(q, poses, obj_mm, view)[0]
    ji = np.zeros((len(view), 2, len(free_i)))
    for c, k in enumerate(free_i):
        h = 1e-7 * max(abs(q[k]), 1.0)
        qq = q.copy()
        qq[k] += h
        ji[:, :, c] = (project_board(qq, poses, obj_mm, view)[0] - base) / h
    jp = np.zeros((len(view), 2, 6))
    for j in range(6):
        h = 1e-7 * np.maximum(np.abs(poses[:, j]), 1.0)
        pp = poses.copy()
        pp[:, j] += h
        jp[:, :, j] = (project_board(q, pp, obj_mm, view)[0] - base) / h[view, None]
    return base, ji, jp


def _robust_cost(e2, scale2):
    """Soft-L1 cost per corner of squared normalised residuals e2 and its IRLS weight."""
    z = e2 / scale2
    return 2 * scale2 * (np.sqrt(1 + z) - 1), 1 / np.sqrt(1 + z)


def _normal_step(ji, jp, wres, wt, view, n_views, lam):
    """Damped Gauss–Newton step by the Schur complement of the per-view pose blocks."""
    n_f = ji.shape[2]
    wji = ji * wt[:, None, None]
    wjp = jp * wt[:, None, None]
    aii = np.einsum("nki,nkj->ij", wji, ji)
    gi = -np.einsum("nki,nk->i", wji, wres)
    app = np.zeros((n_views, 6, 6))
    np.add.at(app, view, np.einsum("nki,nkj->nij", wjp, jp))
    aip = np.zeros((n_views, n_f, 6))
    np.add.at(aip, view, np.einsum("nki,nkj->nij", wji, jp))
    gp = np.zeros((n_views, 6))
    np.add.at(gp, view, -np.einsum("nki,nk->ni", wjp, wres))
    app = app + lam * (np.einsum("vii->vi", app)[:, :, None] * np.eye(6) + 1e-9 * np.eye(6))
    aii = aii + lam * (np.diag(np.diag(aii)) + 1e-9 * np.eye(n_f))
    app_inv = np.linalg.inv(app)
    b = aip @ app_inv                                       # shape (V, n_f, 6)
    if n_f:
        schur = aii - np.einsum("vij,vkj->ik", b, aip)
        rhs = gi - np.einsum("vij,vj->i", b, gp)
        di = np.linalg.solve(schur, rhs)
    else:
        di = np.zeros(0)
    dp = np.einsum("vij,vj->vi", app_inv, gp - np.einsum("vij,i->vj", aip, di))
    return di, dp


def _solve(data: BoardData, q0, poses0, free_i, sigma0, max_iter=60):
    """Robust (soft-L1) Levenberg–Marquardt over the free intrinsics and every pose."""
    q = np.array(q0, np.float64)
    poses = np.array(poses0, np.float64)
    free_i = list(free_i)
    lo, hi = _bounds(len(q), data.frame_px)
    wgt = 1.0 / (data.sigma_px ** 2 + sigma0 ** 2)          # per corner
    scale2 = ROBUST_SCALE ** 2

    def cost_of(q_, p_):
        xy = project_board(q_, p_, data.obj_mm, data.view)[0]
        e2 = np.sum((xy - data.xy_px) ** 2, axis=1) * wgt
        c, _ = _robust_cost(e2, scale2)
        return float(np.sum(c)) if np.all(np.isfinite(c)) else np.inf

    cost = cost_of(q, poses)
    lam = 1e-3
    for _ in range(max_iter):
        base, ji, jp = jacobians(q, poses, data.obj_mm, data.view, free_i)
        res = base - data.xy_px
        _, rw = _robust_cost(np.sum(res ** 2, axis=1) * wgt, scale2)
        accepted = False
        for _ in range(12):
            di, dp = _normal_step(ji, jp, res, wgt * rw, data.view, data.n_views, lam)
            qt = q.copy()
            qt[free_i] = np.clip(q[free_i] + di, lo[free_i], hi[free_i])
            pt = poses + dp
            ct = cost_of(qt, pt)
            if ct < cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            break
        gain = (cost - ct) / max(cost, 1e-300)
        q, poses, cost = qt, pt, ct
        lam = max(lam * 0.3, 1e-9)
        if gain < 1e-10:
            break
    return q, poses, cost


def _excess_sigma(resid_px, sigma_px) -> float:
    """σ₀ so that the median squared residual matches a 2-D Gaussian of σᵢ² + σ₀² (robust)."""
    d2 = np.sum(resid_px ** 2, axis=1)
    lo, hi = 0.0, 50.0
    for _ in range(60):   # bisection on the median of d² / (σᵢ² + σ₀²) = 2 ln 2
        mid = 0.5 * (lo + hi)
        if np.median(d2 / (sigma_px ** 2 + mid ** 2)) > 2 * math.log(2):
            lo = mid
        else:
            hi = mid
    return max(0.5 * (lo + hi), 1e-3)


def _start_poses(data: BoardData, q) -> np.ndarray:
    cam = CameraModel(q[2], q[3], 0.0, q[0], q[1])
    poses = np.zeros((data.n_views, 6))
    for v in range(data.n_views):
        m = data.view == v
        rays = cam.directions(data.xy_px[m, 0], data.xy_px[m, 1])
        good = np.all(np.isfinite(rays), axis=1)
        poses[v] = pose_from_rays(rays[good], data.obj_mm[m][good])
    return poses


def fit_intrinsics(data: BoardData, *, n_radial: int = 0, start=None, circle=None,
                   poses=None) -> BoardFit:
    """Robust least-squares fit of the intrinsics and every view's pose.

    Parameters
    ----------
    data : BoardData
    n_radial : int
        Radial terms k₁ (1) or k₁, k₂ (2) beyond the α model; 0 for the α model alone.
    start : ndarray, optional
        Intrinsics to start from (f, α, c_x, c_y[, k…]); with ``poses``, a warm start.
    circle : tuple of float, optional
        Image circle (c_x, c_y, R) px for a cold start (default: the frame's centre and
        half its diagonal); the start puts 90° on the circle for α₀ ∈ {0.2, 0.5, 0.8}.
    poses : ndarray, shape (V, 6), optional

    Returns
    -------
    BoardFit
    """
    n_i = 4 + n_radial
    free_all = list(range(n_i))
    if start is not None and poses is not None:
        q0 = np.r_[np.asarray(start, np.float64), np.zeros(n_i)][:n_i]
        best = _refine_noise(data, q0, np.asarray(poses, np.float64), free_all)
        return best
    w, h = data.frame_px
    cx, cy, rr = circle if circle is not None else ((w - 1) / 2, (h - 1) / 2,
                                                   0.5 * math.hypot(w, h))
    best = None
    for a0 in (0.2, 0.5, 0.8):
        q0 = np.r_[rr * a0 / math.sin(a0 * math.pi / 2), a0, cx, cy, np.zeros(n_radial)]
        try:
            p0 = _start_poses(data, q0)
            q1, p1, _ = _solve(data, q0, p0, [0, 2, 3], 1.0, max_iter=30)
            cand = _refine_noise(data, q1, p1, free_all)
        except (ValueError, np.linalg.LinAlgError):
            continue
        score = np.median(np.sum(cand.residual_px ** 2, axis=1))
        if best is None or score < best[0]:
            best = (score, cand)
    if best is None:
        raise StageError("board fit: no least-squares start converged")
    return best[1]


def _refine_noise(data, q0, p0, free_i) -> BoardFit:
    """Two rounds: fit with the current σ₀, re-estimate σ₀ from the residuals, fit again."""
    sigma0 = 1.0
    q, poses = q0, p0
    for _ in range(2):
        q, poses, _ = _solve(data, q, poses, free_i, sigma0)
        xy, theta = project_board(q, poses, data.obj_mm, data.view)
        sigma0 = _excess_sigma(xy - data.xy_px, data.sigma_px)
    return BoardFit(intrinsics=q, poses=poses, sigma0_px=sigma0, residual_px=xy - data.xy_px,
                    theta_rad=theta)


def fit_pose(intrinsics, xy_px, sigma_px, obj_mm, *, sigma0_px: float = 0.3,
             frame_px=(10_000, 10_000)) -> tuple[np.ndarray, np.ndarray]:
    """One view's pose with the intrinsics held (robust least squares from the ray DLT).

    Returns the pose 6-vector and the residuals (predicted − measured), shape (n, 2).
    """
    q = np.asarray(intrinsics, np.float64)
    data = BoardData(np.asarray(xy_px, np.float64), np.asarray(sigma_px, np.float64),
                     np.asarray(obj_mm, np.float64), np.zeros(len(xy_px), int), 1,
                     tuple(frame_px))
    p0 = _start_poses(data, q)
    _, poses, _ = _solve(data, q, p0, [], sigma0_px)
    xy, _ = project_board(q, poses, data.obj_mm, data.view)
    return poses[0], xy - data.xy_px


def heldout(data: BoardData, full: BoardFit) -> np.ndarray:
    """Leave-one-view-out residuals, shape (N, 2): for each view, the intrinsics fitted on
    the others (warm-started at ``full``), then that view's pose alone with them held."""
    out = np.full((len(data.view), 2), np.nan)
    for v in range(data.n_views):
        others = [u for u in range(data.n_views) if u != v]
        sub = data.subset(others)
        q, _, _ = _solve(sub, full.intrinsics, full.poses[others],
                             range(len(full.intrinsics)), full.sigma0_px, max_iter=25)
        m = data.view == v
        _, res = fit_pose(q, data.xy_px[m], data.sigma_px[m], data.obj_mm[m],
                          sigma0_px=full.sigma0_px, frame_px=data.frame_px)
        out[m] = res
    return out


# ---------------------------------------------------------------------------- posterior
@dataclass(frozen=True)
class BoardPosterior:
    """emcee samples of the intrinsics and the noise, the poses profiled out.

    Attributes
    ----------
    names : tuple of str
        Columns of ``samples``: the intrinsics, then ``ln_sigma0_px`` and ``outlier_fraction``.
    samples : ndarray, shape (n, n_i + 2)
    outlier_probability : ndarray, shape (N,)
        Posterior mean probability that each corner is an outlier.
    converged : bool
        The production chain is at least ``min_tau_multiple`` autocorrelation times long.
    tau : float
        Largest integrated autocorrelation time, steps.
    n_steps : int
        Production steps per walker.
    """

    names: tuple[str, ...]
    samples: np.ndarray
    outlier_probability: np.ndarray
    converged: bool
    tau: float
    n_steps: int


@dataclass(frozen=True)
class _Profile:
    """The robust likelihood of intrinsics with each view's pose profiled out."""

    data: BoardData
    poses: np.ndarray        # shape (V, 6) at the optimum
    jp: np.ndarray           # shape (N, 2, 6) pose Jacobian at the optimum
    app_inv: np.ndarray      # shape (V, 6, 6) inverse of the pose normal matrices
    weight: np.ndarray       # shape (N,) inlier weight / variance at the optimum
    lo: np.ndarray
    hi: np.ndarray
    ln_area: float
    rays: tuple = ()         # θ, X/ρ, Y/ρ of every corner at the optimum's poses

    def with_rays(self) -> _Profile:
        d = self.data
        rot = rotation_matrices(self.poses[:, :3])[d.view]
        xc = np.einsum("nij,nj->ni", rot, d.obj_mm) + self.poses[d.view, 3:]
        rho = np.hypot(xc[:, 0], xc[:, 1])
        safe = np.where(rho > 0, rho, 1.0)
        rays = (np.arctan2(rho, xc[:, 2]), np.where(rho > 0, xc[:, 0] / safe, 1.0),
                np.where(rho > 0, xc[:, 1] / safe, 0.0))
        return _Profile(d, self.poses, self.jp, self.app_inv, self.weight, self.lo, self.hi,
                        self.ln_area, rays)

    def residuals(self, q):
        """Residuals (W, N, 2) after a linearised Gauss–Newton pose step from the optimum."""
        d = self.data
        onehot = np.zeros((len(d.view), d.n_views))
        onehot[np.arange(len(d.view)), d.view] = 1.0
        jw = self.jp * self.weight[:, None, None]
        # at the optimum's poses only the radius changes with the intrinsics
        theta, ux, uy = self.rays
        r = _radius_fast(theta[None], q[:, 0:1], q[:, 1:2])
        poly = 1.0
        for k in range(q.shape[1] - 4):
            poly = poly + q[:, 4 + k:5 + k] * theta[None] ** (2 * k + 2)
        r = r * poly
        res = np.stack([q[:, 2:3] + r * ux - d.xy_px[:, 0], q[:, 3:4] + r * uy - d.xy_px[:, 1]],
                       axis=-1)
        g = res[..., 0:1] * jw[None, :, 0] + res[..., 1:2] * jw[None, :, 1]      # (W, N, 6)
        gv = np.matmul(g.transpose(0, 2, 1), onehot).transpose(0, 2, 1)         # (W, V, 6)
        dp = -np.matmul(self.app_inv[None], gv[..., None])[..., 0]              # (W, V, 6)
        dpn = dp[:, d.view]                                                    # (W, N, 6)
        return res + np.stack([np.sum(self.jp[None, :, 0] * dpn, axis=2),
                               np.sum(self.jp[None, :, 1] * dpn, axis=2)], axis=-1)

    def terms(self, p):
        """Per-corner log inlier and outlier terms, each shape (W, N)."""
        n_i = p.shape[1] - 2
        res = self.residuals(p[:, :n_i])
        var = self.data.sigma_px[None] ** 2 + np.exp(2 * p[:, n_i:n_i + 1])
        d2 = np.sum(res ** 2, axis=2)
        eps = p[:, n_i + 1:n_i + 2]
        with np.errstate(divide="ignore"):
            ln_in = np.log1p(-eps) - np.log(2 * np.pi * var) - 0.5 * d2 / var
            ln_out = np.broadcast_to(np.log(eps) - self.ln_area, ln_in.shape)
        return ln_in, ln_out

    def log_prob(self, p):
        p = np.atleast_2d(p)
        out = np.full(len(p), -np.inf)
        ok = np.all((p > self.lo) & (p < self.hi), axis=1) & np.all(np.isfinite(p), axis=1)
        if ok.any():
            ln_in, ln_out = self.terms(p[ok])
            lp = np.sum(np.logaddexp(ln_in, ln_out), axis=1)
            out[ok] = np.where(np.isfinite(lp), lp, -np.inf)
        return out


def _profile(data: BoardData, fit: BoardFit) -> tuple[_Profile, np.ndarray]:
    """The profiled likelihood at ``fit`` and the noise (ln σ₀, ε) maximising it there."""
    from scipy.optimize import minimize

    q = fit.intrinsics
    _, _, jp = jacobians(q, fit.poses, data.obj_mm, data.view, [])
    lo_i, hi_i = _bounds(len(q), data.frame_px)
    lo = np.r_[lo_i, LN_SIGMA_BOUNDS[0], 0.0]
    hi = np.r_[hi_i, LN_SIGMA_BOUNDS[1], EPS_MAX]
    ln_area = math.log(float(data.frame_px[0] * data.frame_px[1]))
    e2 = np.sum(fit.residual_px ** 2, axis=1)
    var0 = data.sigma_px ** 2 + fit.sigma0_px ** 2
    w = _robust_cost(e2 / var0, ROBUST_SCALE ** 2)[1]      # the soft-L1 weight of the fit
    prof = _Profile(data, fit.poses, jp, np.eye(6)[None].repeat(data.n_views, 0), w / var0,
                    lo, hi, ln_area)
    prof = _with_pose_normal(prof).with_rays()

    def nll(v):
        p = np.r_[q, v[0], EPS_MAX / (1 + math.exp(-v[1]))]
        lp = prof.log_prob(p[None])[0]
        return -lp if np.isfinite(lp) else 1e300

    best = None
    for e0 in (0.01, 0.05, 0.2):
        r = minimize(nll, [math.log(fit.sigma0_px + 1e-3), math.log(e0 / (EPS_MAX - e0))],
                     method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6})
        if best is None or r.fun < best.fun:
            best = r
    return prof, np.r_[q, best.x[0], max(EPS_MAX / (1 + math.exp(-best.x[1])), 1e-4)]


def _with_pose_normal(prof: _Profile) -> _Profile:
    d = prof.data
    a = np.einsum("nki,nkj->nij", prof.jp, prof.jp) * prof.weight[:, None, None]
    app = np.zeros((d.n_views, 6, 6))
    np.add.at(app, d.view, a)
    return _Profile(d, prof.poses, prof.jp, np.linalg.inv(app + 1e-12 * np.eye(6)),
                    prof.weight, prof.lo, prof.hi, prof.ln_area)


def _intrinsic_scales(prof: _Profile, p: np.ndarray) -> np.ndarray:
    """1-σ scales from the Hessian of the profiled log likelihood (finite differences);
    the outlier fraction (at a bound when there are none) gets a binomial scale."""
    n = len(p) - 1
    h = 1e-4 * np.maximum(np.abs(p), 1e-2)
    h[1] = 1e-4
    hess = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            pts = np.array([p, p, p, p], np.float64)
            pts[0, i] += h[i]; pts[0, j] += h[j]        # noqa: E702
            pts[1, i] += h[i]; pts[1, j] -= h[j]        # noqa: E702
            pts[2, i] -= h[i]; pts[2, j] += h[j]        # noqa: E702
            pts[3, i] -= h[i]; pts[3, j] -= h[j]        # noqa: E702
            v = prof.log_prob(pts)
            hess[i, j] = hess[j, i] = (v[0] - v[1] - v[2] + v[3]) / (4 * h[i] * h[j])
    try:
        cov = np.linalg.inv(-hess)
        sc = np.sqrt(np.clip(np.diag(cov), 1e-16, None))
    except np.linalg.LinAlgError:
        sc = 1e-3 * np.maximum(np.abs(p[:n]), 1e-2)
    sc = np.where(np.isfinite(sc), sc, 1e-3 * np.maximum(np.abs(p[:n]), 1e-2))
    return np.r_[sc, max(math.sqrt(max(p[-1], 1e-3) / len(prof.data.view)), 1e-4)]


def sample_posterior(data: BoardData, fit: BoardFit, *, seed: int = 0, n_walkers: int = 32,
                     n_burn: int = 300, max_steps: int = 6000,
                     min_tau_multiple: float = 50.0) -> BoardPosterior:
    """emcee posterior of the intrinsics, ln σ₀ and ε about the least-squares optimum.

    Parameters
    ----------
    data : BoardData
    fit : BoardFit
        The least-squares optimum (its poses are the profile's start).
    seed : int
        Seed of the walkers' start and of the sampler.
    n_walkers, n_burn, max_steps : int
        Ensemble size, burn-in steps, most production steps per walker.
    min_tau_multiple : float
        Chain length, in autocorrelation times, for ``converged``.

    Returns
    -------
    BoardPosterior
    """
    from measure.mapping._emcee import emcee

    rng = np.random.default_rng(seed)
    prof, p_map = _profile(data, fit)
    ndim = len(p_map)
    scales = _intrinsic_scales(prof, p_map)
    n_walkers = max(int(n_walkers), 2 * ndim + 2)
    p0 = p_map + 0.3 * scales * rng.standard_normal((n_walkers, ndim))
    p0[:, -1] = np.clip(np.abs(p0[:, -1]), 1e-5, EPS_MAX - 1e-3)
    bad = ~np.isfinite(prof.log_prob(p0))
    p0[bad] = p_map + 0.01 * scales * rng.standard_normal((int(bad.sum()), ndim))
    p0[:, -1] = np.clip(np.abs(p0[:, -1]), 1e-5, EPS_MAX - 1e-3)
    moves = [(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)]
    sampler = emcee.EnsembleSampler(n_walkers, ndim, prof.log_prob, vectorize=True,
                                    moves=moves)
    sampler.random_state = np.random.RandomState(int(rng.integers(2**31))).get_state()
    state = sampler.run_mcmc(p0, n_burn, progress=False)
    sampler.reset()
    n_steps, tau, chunk = 0, float("inf"), min(500, int(max_steps))
    while n_steps < max_steps:
        state = sampler.run_mcmc(state, chunk, progress=False)
        n_steps += chunk
        tau = float(np.max(emcee.autocorr.integrated_time(sampler.get_chain(), tol=0)))
        if not np.isfinite(tau):
            break
        if n_steps >= min_tau_multiple * tau:
            break
        chunk = int(min(max(min_tau_multiple * tau * 1.1 - n_steps, 200), max_steps - n_steps))
        if chunk <= 0:
            break
    converged = bool(np.isfinite(tau) and n_steps >= min_tau_multiple * tau)
    thin = max(1, int(tau / 2)) if np.isfinite(tau) else 1
    samples = sampler.get_chain(thin=thin, flat=True)
    sub = samples[np.linspace(0, len(samples) - 1, min(len(samples), 400)).astype(int)]
    ln_in, ln_out = prof.terms(sub)
    p_out = np.mean(np.exp(ln_out - np.logaddexp(ln_in, ln_out)), axis=0)
    names = (*intrinsic_names(fit.n_radial), "ln_sigma0_px", "outlier_fraction")
    return BoardPosterior(names, samples, p_out, converged, tau, n_steps)
