"""B-splines in numpy alone: the basis any stage fits a curve with (core).

Two stages fit B-splines: the camera response (a cubic in the code, with its derivative,
fitted by bounded least squares: ``response/debevec1997.py``) and the relative
illumination (a cubic in the field angle and a tensor cubic on the wall, over ~200k
samples: ``illumination/design.py``). Both were ``scipy.interpolate`` (``BSpline``,
``BSpline.design_matrix``), whose import, with its ``scipy._lib`` share, cost a fresh
``measure run`` process 0.5–1.2 s of CPU before its first fit (issue 14), for splines of a
few dozen coefficients. Two ways of evaluating them, for two needs:

- :func:`local_basis`, :func:`basis`, :class:`Spline`: Cox–de Boor's recursion on the
  k + 1 functions that do not vanish at each point, any degree k and derivative ν (as
  SciPy evaluates them: the end intervals continue beyond the knots). The response's
  fit, a few hundred codes.
- :func:`bspline_rows`, :func:`cubic_span_values`, :func:`spline_derivative`: cubic only,
  each knot span's four functions made once as polynomials in the span's coordinate
  (Cox–de Boor's recursion on polynomials, Piegl & Tiller's algorithm A2.2), so a point
  costs a span look-up (:func:`span_index`) and a Horner evaluation. The illumination's
  design, hundreds of thousands of samples.

Both are tested against SciPy (tests/test_bspline.py, tests/illumination).

Examples
--------
>>> import numpy as np
>>> t = np.r_[[0.0] * 3, np.linspace(0, 1, 5), [1.0] * 3]
>>> spl = Spline(t, np.arange(7.0))
>>> round(float(spl(0.5)), 6), round(float(spl.derivative()(0.5)), 6)
(3.0, 4.0)
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["Spline", "basis", "bspline_rows", "cubic_span_values", "local_basis",
           "span_index", "spline_derivative"]


def local_basis(x: np.ndarray, t: np.ndarray, k: int, nu: int) -> tuple[np.ndarray, np.ndarray]:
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
    i, N = local_basis(x, t, k, nu)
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
        i, N = local_basis(np.ravel(xa), self.t, self.k, self.nu)
        y = np.zeros(N.shape[0])
        for m in range(self.k + 1):
            y += N[:, m] * self.c[i - self.k + m]
        return y.reshape(xa.shape)

    def derivative(self) -> Spline:
        return Spline(self.t, self.c, self.k, self.nu + 1)


def bspline_rows(x: np.ndarray, t: np.ndarray):
    """Cubic B-spline basis at x: column indices and values, each shape (N, 4).

    The non-zero basis functions of the clamped knot vector ``t``, x clipped to
    [t[3], t[-4]]; the same numbers as ``scipy.interpolate.BSpline.design_matrix`` without
    building a sparse matrix. Each knot span's four functions are cubics in the span's
    local coordinate, their coefficients made once per call by Cox–de Boor's recursion on
    polynomials (Piegl & Tiller's algorithm A2.2), so a point costs a Horner evaluation.

    Examples
    --------
    >>> t = np.r_[[0.0] * 3, np.linspace(0, 1, 5), [1.0] * 3]
    >>> idx, val = bspline_rows(np.array([0.3]), t)
    >>> idx.tolist(), round(float(val.sum()), 12)
    ([[1, 2, 3, 4]], 1.0)
    """
    j, val = cubic_span_values(x, t)
    return j[:, None] + np.arange(4)[None, :], np.ascontiguousarray(val.T)


def cubic_span_values(x: np.ndarray, t: np.ndarray):
    """The first column (shape (N,)) and the values, shape (4, N), of :func:`bspline_rows`."""
    k = 3
    t = np.asarray(t, dtype=np.float64)
    x = np.clip(np.asarray(x, dtype=np.float64).ravel(), t[k], t[-k - 1])
    j = span_index(x, t) - k
    coef, h = _span_polynomials(t)                    # (4 powers, 4 functions, n_spans)
    s = (x - np.take(t, j + k)) / np.take(h, j)
    val = np.empty((4, x.size))                       # Horner along N, a function a row
    for f in range(4):                                # (1-D takes from small tables)
        v = val[f]
        np.take(coef[3, f], j, out=v)
        for m in (2, 1, 0):
            v *= s
            v += np.take(coef[m, f], j)
    return j, val


def spline_derivative(t: np.ndarray, c: np.ndarray, x: np.ndarray, nu: int) -> np.ndarray:
    """The ``nu``-th derivative (nu ≤ 3) of the cubic spline Σ c_j N_j on clamped knots
    ``t`` at ``x`` (clipped to [t[3], t[-4]]), shape x.shape.

    From each span's polynomial pieces (:func:`_span_polynomials`), differentiated in the
    span's coordinate; at a knot the span to its right (the last span at the end), as
    ``scipy.interpolate.BSpline(t, c, 3).derivative(nu)`` evaluates (equal to 1e-10 in the
    tests). Here so that the intervals' PSF term needs no ``scipy.interpolate`` (whose
    import cost a fresh process ~0.5 s of CPU with its ``scipy._lib`` share).
    """
    k = 3
    t = np.asarray(t, dtype=np.float64)
    xa = np.asarray(x, dtype=np.float64)
    xs = np.clip(xa.ravel(), t[k], t[-k - 1])
    j = span_index(xs, t) - k
    coef, h = _span_polynomials(t)                    # (4 powers, 4 functions, n_spans)
    # the span's cubic in s = (x − t_i)/h: Σ_f c_{j+f} coef[m, f]
    cj = np.asarray(c, dtype=np.float64)[np.arange(4)[None, :] + np.arange(h.size)[:, None]]
    poly = np.einsum("mfs,sf->ms", coef, cj)          # (4 powers, n_spans)
    d = np.zeros_like(poly)
    for m in range(nu, 4):
        d[m - nu] = poly[m] * math.factorial(m) / math.factorial(m - nu)
    s = (xs - t[j + k]) / h[j]
    out = d[3 - nu][j] if nu <= 3 else np.zeros(xs.size)
    for m in range(2 - nu, -1, -1):
        out = out * s + d[m][j]
    return (out / h[j] ** nu).reshape(xa.shape)


def span_index(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The span i (t_i ≤ x < t_i+1, clipped to 3 … len(t) − 5) of each clipped x.

    ``np.searchsorted`` over unsorted points costs ~60 ns a point; a uniform table finer than
    the shortest span gives each point's span up to one knot, and two comparisons settle it.
    """
    k = 3
    inner = t[k:len(t) - k]
    d = np.diff(inner)
    n_cells = math.ceil((inner[-1] - inner[0]) / d.min()) + 1 if np.all(d > 0) else 0
    if not 0 < n_cells <= 1 << 16:
        return np.clip(np.searchsorted(t, x, side="right") - 1, k, len(t) - k - 2)
    step = (inner[-1] - inner[0]) / n_cells
    edges = inner[0] + step * np.arange(n_cells + 1)
    table = np.clip(np.searchsorted(t, edges, side="right") - 1, k, len(t) - k - 2)
    c = np.clip(((x - inner[0]) / step).astype(np.int64), 0, n_cells)
    i = np.take(table, c)
    i -= x < np.take(t, i)
    i += x >= np.take(t, i + 1)
    return np.clip(i, k, len(t) - k - 2)


def _span_polynomials(t: np.ndarray):
    """The cubic pieces of the four non-zero basis functions of every span [t_i, t_i+1),
    i = 3 … len(t) − 5, as polynomials in s = (x − t_i)/h_i: coefficients shape
    (4 powers, 4 functions, n_spans), and the spans' widths h (1 for an empty span)."""
    k = 3
    i = np.arange(k, len(t) - k - 1)
    h = t[i + 1] - t[i]
    h = np.where(h > 0, h, 1.0)

    def lin(c0):                                      # c0 + (±h)·s as (n_spans, 2)
        return c0[:, None], h[:, None]

    n = [np.zeros((i.size, k + 1)) for _ in range(k + 1)]   # n[r][:, power]
    n[0][:, 0] = 1.0
    for j in range(1, k + 1):
        saved = np.zeros((i.size, k + 1))
        for r in range(j):
            den = (t[i + r + 1] - t[i + 1 - j + r])[:, None]
            temp = n[r] / den
            a_right, b_right = lin(t[i + r + 1] - t[i])       # right_{r+1} = a − h·s
            a_left, b_left = lin(t[i] - t[i + 1 - j + r])     # left_{j−r} = a + h·s
            n[r] = saved + a_right * temp - b_right * _shift(temp)
            saved = a_left * temp + b_left * _shift(temp)
        n[j] = saved
    coef = np.stack([np.stack([n[r][:, m] for r in range(k + 1)]) for m in range(k + 1)])
    return coef, h


def _shift(p: np.ndarray) -> np.ndarray:
    """s·p(s) for polynomial coefficients p, shape (n, 4) (the cubic term is never set)."""
    out = np.zeros_like(p)
    out[:, 1:] = p[:, :-1]
    return out
