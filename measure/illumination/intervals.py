"""Intervals of the falloff: the two-way cluster-robust covariance and the systematic terms.

Residuals are correlated within an image tile (compression, glare, specks: the image's
own clusters) and across all images within a patch of wall (where the smooth wall model
misses the real wall, every image that sees the patch misses alike). The two-way
sandwich V = V_tile + V_wall − V_tile∩wall (Cameron, Gelbach & Miller 2011) counts both;
each V_c = H⁻¹ (Σ_c s_c s_cᵀ) H⁻¹ with the scores s_c of cluster c, H⁻¹ from the fit's own
Cholesky factor. The sandwich has fewer clusters than the model has coefficients (~500
tiles for ~600 spline coefficients), and its scores are shrunk by the fit: on seeded
synthetic sessions the scatter of the estimates is 1.3–1.5 times the sandwich σ (even
with a uniform wall and plain least squares), so σ is scaled by ``SANDWICH_INFLATION``,
which the coverage tests (slow) and the benchmark validate on other walls and formats.

Added in quadrature: the PSF's blur of sharp bends of F (σ from the field stop's edge) and
a 0.1 px uncertainty of each sample's radius (:func:`blur_bias`).
"""

from __future__ import annotations

import math

import numpy as np

from measure.bspline import spline_derivative
from measure.illumination.solve import Fit
from measure.model import radius, radius_derivative

__all__ = ["SANDWICH_INFLATION", "blur_bias", "cluster_ids", "noise_sd_and_confounding",
           "robust_variance"]

SANDWICH_INFLATION = 1.4
_PLACE_PX = 0.1            # uncertainty of a sample's radius (sensor px): a systematic σ


def cluster_ids(s, wall_cell_rad: float) -> dict:
    """The clusters of the two-way covariance: each row's (wall patch, image tile) cluster,
    and each such cluster's tile and wall patch (shared by every fit of the samples)."""
    from measure.illumination.solve import _dense_ids

    ip = np.floor(s.psi / wall_cell_rad).astype(np.int64)
    ie = np.floor(s.elev / wall_cell_rad).astype(np.int64)
    ie -= ie.min()
    wall, n_wall = _dense_ids((ip - ip.min()) * (int(ie.max()) + 1) + ie)
    n_tile = int(s.cluster.max()) + 1
    both, n_both = _dense_ids(wall * n_tile + s.cluster)
    first = np.empty(n_both, dtype=np.int64)
    first[both] = np.arange(both.size)
    return {"both": both, "n_both": n_both, "of_tile": s.cluster[first],
            "of_wall": wall[first], "n_tile": n_tile, "n_wall": n_wall}


def _cluster_scores(fit: Fit, cl: dict, Z: np.ndarray) -> np.ndarray:
    """Σ_c (w r)ᵢ Aᵢ·Z over the rows of each (wall, tile) cluster, shape (n_both, m)
    (:meth:`Normal.scores`)."""
    wr = fit.weights * fit.resid
    return fit.normal.scores(cl["both"], cl["n_both"], wr, Z)


def _parent_sums(T: np.ndarray, parent: np.ndarray, n: int) -> np.ndarray:
    """The rows of T (n_both, m) added up by their parent cluster (0 … n − 1), (n, m)."""
    out = np.zeros((n, T.shape[1]))
    np.add.at(out, parent, T)
    return out


def robust_variance(fit: Fit, s, M: np.ndarray, *, wall_cell_rad: float,
                    clusters: dict | None = None) -> np.ndarray:
    """Two-way cluster-robust variance of M·β, shape (m,) (M dense (m, p)).

    Where M has fewer non-zero columns k than rows (the falloff's: a grid of angles), the
    sandwich is made for those k coefficients and M applied after, so the scores are
    (clusters × k), not (clusters × m). ``clusters``: :func:`cluster_ids` of ``s``, reused.
    """
    M = np.asarray(M, dtype=np.float64)
    cl = clusters if clusters is not None else cluster_ids(s, wall_cell_rad)
    n, p = fit.resid.size, fit.design.n_params
    cols = np.flatnonzero(np.any(M != 0, axis=0))
    by_coef = cols.size < M.shape[0]
    if by_coef:                              # H⁻¹ columns of the coefficients M uses
        E = np.zeros((p, cols.size))
        E[cols, np.arange(cols.size)] = 1.0
        Z, Mc = fit.solve(E), M[:, cols]
    else:
        Z = fit.solve(np.ascontiguousarray(M.T))                # shape (p, m)
    T_both = _cluster_scores(fit, cl, Z)
    out = []
    # every (wall, tile) cluster lies in one tile and one wall patch: their scores add up
    for parent, c in ((cl["of_tile"], cl["n_tile"]), (cl["of_wall"], cl["n_wall"]),
                      (None, cl["n_both"])):
        T = T_both if parent is None else _parent_sums(T_both, parent, c)
        ss = np.einsum("ij,jk,ik->i", Mc, T.T @ T, Mc) if by_coef else np.sum(T * T, axis=0)
        out.append(ss * c / max(c - 1, 1) * (n - 1) / max(n - p, 1))
    v_tile, v_wall, v_both = out
    v = np.maximum(v_tile + v_wall - v_both, np.maximum(v_tile, v_wall))
    return v * SANDWICH_INFLATION ** 2


def noise_sd_and_confounding(fit: Fit, theta: np.ndarray):
    """Noise-only σ of f at θ, s·√(M H⁻¹ Mᵀ), and how much not knowing the wall and the
    gains inflates it (over s·√(M H_ff⁻¹ Mᵀ)); both shape θ.shape."""
    M = fit.design.f_matrix(theta)
    X = fit.solve(np.ascontiguousarray(M.T))
    full = np.maximum(np.einsum("ij,ji->i", M, X), 0.0)
    nf = fit.design.n_f
    Hff = fit.H[:nf, :nf]
    Mf = M[:, :nf]
    known = np.einsum("ij,ji->i", Mf, np.linalg.solve(Hff, Mf.T))
    infl = np.where(known > 0, np.sqrt(full / np.where(known > 0, known, 1.0)), 1.0)
    return fit.scale * np.sqrt(full), infl


def blur_bias(design, beta: np.ndarray, theta: np.ndarray, camera,
              sigma_px: float) -> np.ndarray:
    """|σ²/2·∇²F| / F at θ for the fitted radial falloff (a log-scale σ, shape θ.shape)."""
    if not sigma_px > 0:
        return np.zeros(theta.shape)
    c = np.zeros(design.n_fb)
    c[design.f_free] = beta[:len(design.f_free)]
    th = np.clip(theta, design.t_f[0], design.t_f[-1])
    f1, f2 = spline_derivative(design.t_f, c, th, 1), spline_derivative(design.t_f, c, th, 2)
    r1 = radius_derivative(th, camera.f_px, camera.alpha)
    h = 1e-4
    r2 = (radius_derivative(th + h, camera.f_px, camera.alpha)
          - radius_derivative(th - h, camera.f_px, camera.alpha)) / (2 * h)
    r = np.maximum(radius(th, camera.f_px, camera.alpha), 1.0)
    # with F = exp f: F_θ/F = f′, F_θθ/F = f″ + f′²; in the image F_r = F_θ/r′ and
    # F_rr = (F_θθ − F_θ·r″/r′)/r′²; the 2-D Laplacian of a radial F is F_rr + F_r/r
    lap = ((f2 + f1 * f1) - f1 * r2 / r1) / (r1 * r1) + f1 / (r1 * r)
    smooth = 0.5 * sigma_px ** 2 * np.abs(lap)
    # a bend sharper than the PSF (a kink in slope Δs per px) is blurred by up to
    # Δs·σ/√(2π); Δs is the change of the fitted slope over ±2σ
    w = 2.0 * sigma_px / r1
    hi = np.clip(th + w, design.t_f[0], design.t_f[-1])
    lo = np.clip(th - w, design.t_f[0], design.t_f[-1])
    def slope(t):
        return (spline_derivative(design.t_f, c, t, 1)
                / radius_derivative(t, camera.f_px, camera.alpha))

    kink = np.abs(slope(hi) - slope(lo)) * sigma_px / math.sqrt(2 * math.pi)
    # and a bin's place is uncertain by ~0.1 px (bin centroids, the mapping's centre)
    place = np.abs(f1 / r1) * _PLACE_PX
    return np.nan_to_num(np.hypot(np.maximum(smooth, kink), place))
