"""Cubic B-splines and a bounded linear least squares, in numpy alone.

What the Debevec fit took from SciPy (``scipy.interpolate.BSpline`` and
``scipy.optimize.lsq_linear``): importing those two packages cost a fresh process 1.2 s
before it could solve its first bracket, for a spline of a dozen coefficients and a
bounded problem of about sixteen unknowns. The basis is the Cox–de Boor recursion on the
k + 1 functions that do not vanish at each point (as SciPy evaluates it: the end
intervals continue beyond the knots); the bounded problem is solved by active sets
(Lawson & Hanson's NNLS with some unknowns unbounded), whose optimum is the unique one of
a full-rank problem, as BVLS's is.

Examples
--------
>>> import numpy as np
>>> t = np.r_[[0.0] * 3, np.linspace(0, 1, 5), [1.0] * 3]
>>> spl = Spline(t, np.arange(7.0))
>>> round(float(spl(0.5)), 6), round(float(spl.derivative()(0.5)), 6)
(3.0, 4.0)
"""

from __future__ import annotations

import numpy as np

__all__ = ["Spline", "basis", "bounded_lstsq"]


def _local(x: np.ndarray, t: np.ndarray, k: int, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, N): each point's knot interval i (t[i] ≤ x < t[i+1], the end ones continued)
    and the ``nu``-th derivative of the k + 1 basis functions i − k … i there, (n, k + 1)."""
    n_basis = t.size - k - 1
    i = np.clip(np.searchsorted(t, x, side="right") - 1, k, n_basis - 1)
    N = np.ones((x.size, 1))
    for d in range(1, k + 1):
        new = np.zeros((x.size, d + 1))
        deriv = d > k - nu  # the last nu steps differentiate
        for m in range(d + 1):
            j = i - d + m  # the function N_{j,d}
            if m >= 1:  # N_{j,d-1}: column m − 1 of the previous degree
                span = t[j + d] - t[j]
                ok = span > 0
                a = np.where(ok, (d if deriv else x - t[j]) / np.where(ok, span, 1.0), 0.0)
                new[:, m] += a * N[:, m - 1]
            if m <= d - 1:  # N_{j+1,d-1}: column m
                span = t[j + d + 1] - t[j + 1]
                ok = span > 0
                b = np.where(ok, (-d if deriv else t[j + d + 1] - x) / np.where(ok, span, 1.0),
                             0.0)
                new[:, m] += b * N[:, m]
        N = new
    return i, N


def basis(x, t: np.ndarray, k: int = 3, nu: int = 0) -> np.ndarray:
    """The B-spline basis (or its ``nu``-th derivative) at ``x``: shape (n, len(t) − k − 1)."""
    x = np.ascontiguousarray(np.ravel(x), dtype=np.float64)
    i, N = _local(x, t, k, nu)
    out = np.zeros((x.size, t.size - k - 1))
    rows = np.arange(x.size)
    for m in range(k + 1):
        out[rows, i - k + m] = N[:, m]
    return out


class Spline:
    """The spline Σ c_j N_{j,k}(x) (or its ``nu``-th derivative): ``spl(x)``,
    ``spl.derivative()``, as ``scipy.interpolate.BSpline`` is used here."""

    def __init__(self, t: np.ndarray, c: np.ndarray, k: int = 3, nu: int = 0):
        self.t, self.c, self.k, self.nu = np.asarray(t, float), np.asarray(c, float), k, nu

    def __call__(self, x) -> np.ndarray:
        xa = np.asarray(x, dtype=np.float64)
        i, N = _local(np.ravel(xa), self.t, self.k, self.nu)
        y = np.zeros(N.shape[0])
        for m in range(self.k + 1):
            y += N[:, m] * self.c[i - self.k + m]
        return y.reshape(xa.shape)

    def derivative(self) -> Spline:
        return Spline(self.t, self.c, self.k, self.nu + 1)


def bounded_lstsq(A: np.ndarray, b: np.ndarray, bounded: np.ndarray,
                  max_iter: int | None = None, start: np.ndarray | None = None) -> np.ndarray:
    """min ‖A x − b‖ subject to x_j ≥ 0 where ``bounded[j]`` (the others free).

    Active sets (Lawson & Hanson 1974, ch. 23, with the free unknowns always passive): the
    bounded unknown whose gradient most wants to grow joins the passive set; a step that
    would take a passive bounded unknown below zero stops there and drops it.

    ``start`` (a solution of a nearby problem, e.g. the last reweighting round's): its
    positive unknowns are tried as the passive set first; where the solution on them is
    feasible the iterations go on from there (one least squares instead of about one per
    unknown). The answer is the same: the final x is the least squares on the optimal
    passive set either way, which a full-rank problem has only one of.
    """
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    bounded = np.asarray(bounded, dtype=bool)
    n = A.shape[1]
    tol = 10.0 * np.finfo(float).eps * np.linalg.norm(A, 1) * max(A.shape)

    def solve_on(passive):
        z = np.zeros(n)
        if passive.any():
            z[passive] = np.linalg.lstsq(A[:, passive], b, rcond=None)[0]
        return z

    passive = ~bounded
    x = None
    if start is not None:
        warm = ~bounded | (np.asarray(start) > 0)
        z = solve_on(warm)
        if np.all(z[warm & bounded] > 0):
            passive, x = warm, z
    if x is None:
        x = solve_on(passive)
    for _ in range(max_iter or 3 * n + 10):
        w = A.T @ (b - A @ x)
        grow = bounded & ~passive & (w > tol)
        if not grow.any():
            break
        passive[int(np.argmax(np.where(grow, w, -np.inf)))] = True
        while True:
            z = solve_on(passive)
            low = passive & bounded & (z <= 0)
            if not low.any():
                x = z
                break
            alpha = np.min(x[low] / (x[low] - z[low]))
            x = x + alpha * (z - x)
            passive &= ~(bounded & (x <= tol))
            x[~passive] = 0.0
    return x
