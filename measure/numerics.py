"""Numerical helpers more than one stage needs: the error function and a small bounded
Levenberg–Marquardt least-squares solver, in numpy only.

Why not scipy: the project's rule is not to write by hand what a library does well, and
these two are here only for what importing the library costs a fresh ``measure run``
process: ``import scipy.special`` took 0.64 s of CPU (most of it ``scipy._lib._array_api``,
which the first scipy submodule imported pays, whichever it is), and ``scipy.optimize``
as much again, against a run's decode floor of about 1.1 s (issue 14; measured with
``python -c "import time, numpy; t = time.process_time(); import scipy.special;
print(time.process_time() - t)"``). A run now imports no scipy (nor does its B-splines'
basis: ``measure/bspline.py``). They are tested against scipy (tests/test_numerics.py,
tests/test_bspline.py).

- :func:`erf`, :func:`erfc`: W. J. Cody's rational Chebyshev approximations (W. J. Cody,
  "Rational Chebyshev approximations for the error function", Math. Comp. 23 (1969)
  631–637; the coefficients and the three ranges of his SPECFUN routine CALERF).
  Measured over [−30, 30]: erf to 3.4e-16 absolute (5.6e-16 relative) against
  ``scipy.special.erf``; erfc to 8.3e-16 relative against the C library's ``math.erfc``
  wherever it is above 1e-300 (``scipy.special.erfc`` itself is off by up to 5.7e-14
  relative beyond x = 20), tests/test_numerics.py.
- :func:`erf_and_gauss`: erf(x) and exp(−x²) together, one exponential shared, for a model
  that needs both (the blurred step of ``measure.mapping.stepfit``); erf to 3.4e-16
  absolute, at the cost of scipy's erf plus an exponential (55 against 58 ns an element).
- :func:`erfcinv`: the inverse of erfc by Newton's method on ln erfc.
- :func:`least_squares`: Levenberg–Marquardt (K. Levenberg 1944; D. W. Marquardt 1963)
  with Marquardt's diagonal scaling (``x_scale="jac"``: the running maximum of the
  Jacobian's column norms, as MINPACK's ``lmder``), Nielsen's damping decrease on a good
  step (H. B. Nielsen, "Damping parameter in Marquardt's method", IMM-REP-1999-05) and a
  fourfold increase on a rejected one (a gentle one: the steps shrink as a trust region's
  would; Nielsen's doubling factor jumped past the useful steps of an indexing fit whose α
  column vanishes at α = 0 and stopped on xtol), box bounds by projection
  with the variables held at a bound while the gradient presses them on it, a
  forward-difference Jacobian (the step of scipy's "2-point" scheme, turned back inside
  the bounds) or an analytic one, and the ``soft_l1`` loss by the same scaling of the
  residuals and the Jacobian that scipy applies (B. Triggs et al., "Bundle adjustment —
  a modern synthesis", 1999, sec. 4.3). It returns what scipy's does that callers use.
- :func:`bounded_lstsq`: linear least squares with some unknowns ≥ 0, by active sets
  (C. L. Lawson & R. J. Hanson, *Solving Least Squares Problems*, 1974, ch. 23: NNLS with
  the free unknowns always passive), for the response's monotone spline (in place of
  ``scipy.optimize.lsq_linear``; its optimum is the unique one of a full-rank problem, as
  BVLS's is).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

__all__ = ["LeastSquaresResult", "bounded_lstsq", "erf", "erf_and_gauss", "erfc", "erfcinv",
           "least_squares"]

# Cody (1969), CALERF: erf(x) = x·P(x²)/Q(x²) for |x| ≤ 0.46875
_A = (3.16112374387056560e00, 1.13864154151050156e02, 3.77485237685302021e02,
      3.20937758913846947e03, 1.85777706184603153e-1)
_B = (2.36012909523441209e01, 2.44024637934444173e02, 1.28261652607737228e03,
      2.84423683343917062e03)
# erfc(y) = exp(−y²)·P(y)/Q(y) for 0.46875 < y ≤ 4
_C = (5.64188496988670089e-1, 8.88314979438837594e00, 6.61191906371416295e01,
      2.98635138197400131e02, 8.81952221241769090e02, 1.71204761263407058e03,
      2.05107837782607147e03, 1.23033935479799725e03, 2.15311535474403846e-8)
_D = (1.57449261107098347e01, 1.17693950891312499e02, 5.37181101862009858e02,
      1.62138957456669019e03, 3.29079923573345963e03, 4.36261909014324716e03,
      3.43936767414372164e03, 1.23033935480374942e03)
# erfc(y) = exp(−y²)/y·(1/√π + P(1/y²)/(y²·Q(1/y²))) for y > 4
_P = (3.05326634961232344e-1, 3.60344899949804439e-1, 1.25781726111229246e-1,
      1.60837851487422766e-2, 6.58749161529837803e-4, 1.63153871373020978e-2)
_Q = (2.56852019228982242e00, 1.87295284992346725e00, 5.27905102951428412e-1,
      6.05183413124413191e-2, 2.33520497626869185e-3)
_THRESH = 0.46875
_XBIG = 26.543                  # erfc below the smallest normal double beyond
_RSQRT_PI = 5.6418958354775628695e-1


def _small(x):
    """Cody's erf on |x| ≤ 0.46875 (x·P(x²)/Q(x²))."""
    z = x * x
    num = _A[4] * z
    den = z.copy()
    for i in range(3):
        num += _A[i]
        num *= z
        den += _B[i]
        den *= z
    return x * (num + _A[3]) / (den + _B[3])


def _mid_ratio(y):
    """Cody's erfc(y)·exp(y²) on 0.46875 < y ≤ 4."""
    num = _C[8] * y
    den = y.copy()
    for i in range(7):
        num += _C[i]
        num *= y
        den += _D[i]
        den *= y
    return (num + _C[7]) / (den + _D[7])


def _tail_ratio(y):
    """Cody's erfc(y)·exp(y²) on y > 4."""
    z = 1.0 / (y * y)
    num = _P[5] * z
    den = z.copy()
    for i in range(4):
        num += _P[i]
        num *= z
        den += _Q[i]
        den *= z
    return (_RSQRT_PI - z * (num + _P[4]) / (den + _Q[4])) / y


def _exp_minus_square(y):
    """exp(−y²) to full relative precision: y² split as ȳ² + (y − ȳ)(y + ȳ), ȳ = y to 1/16
    (Cody's device: the rounding of y² is not magnified by the exponential)."""
    yb = np.trunc(y * 16.0) / 16.0
    return np.exp(-yb * yb) * np.exp(-(y - yb) * (y + yb))


def _erfc_positive(y):
    """erfc(y) for y > 0.46875 (an array), Cody's two ranges."""
    out = np.where(np.isnan(y), np.nan, 0.0)
    mid = y <= 4.0
    tail = ~mid & (y < _XBIG)
    if mid.any():
        ym = y[mid]
        out[mid] = _exp_minus_square(ym) * _mid_ratio(ym)
    if tail.any():
        yt = y[tail]
        out[tail] = _exp_minus_square(yt) * _tail_ratio(yt)
    return out


def erf(x):
    """The error function, elementwise (Cody 1969; see the module).

    Parameters
    ----------
    x : array_like
        Arguments (float64).

    Returns
    -------
    ndarray or float
        erf(x), to 3.4e-16 absolute against ``scipy.special.erf``; NaN where x is NaN.

    Examples
    --------
    >>> round(float(erf(0.5)), 15), float(erf(-30.0))
    (0.520499877813047, -1.0)
    """
    x = np.asarray(x, dtype=float)
    flat = np.atleast_1d(x).ravel()
    out = np.empty_like(flat)
    y = np.abs(flat)
    small = y <= _THRESH
    out[small] = _small(flat[small])
    big = ~small
    if big.any():
        out[big] = np.copysign(1.0 - _erfc_positive(y[big]), flat[big])
    out = out.reshape(x.shape)
    return out if x.ndim else float(out)


def erfc(x):
    """The complementary error function 1 − erf(x), elementwise, to full relative precision
    in the upper tail (Cody 1969; see the module).

    Parameters
    ----------
    x : array_like
        Arguments (float64).

    Returns
    -------
    ndarray or float
        erfc(x), to 8.3e-16 relative against ``math.erfc`` where erfc(x) > 1e-300 (0
        beyond x = 26.543); NaN where x is NaN.

    Examples
    --------
    >>> float(erfc(0.0)), f"{float(erfc(10.0)):.12e}"
    (1.0, '2.088487583763e-45')
    """
    x = np.asarray(x, dtype=float)
    flat = np.atleast_1d(x).ravel()
    out = np.empty_like(flat)
    y = np.abs(flat)
    small = y <= _THRESH
    out[small] = 1.0 - _small(flat[small])
    big = ~small
    if big.any():
        c = _erfc_positive(y[big])
        out[big] = np.where(flat[big] < 0, 2.0 - c, c)
    out = out.reshape(x.shape)
    return out if x.ndim else float(out)


def erf_and_gauss(x):
    """erf(x) and exp(−x²) together, sharing one exponential (for a model that needs both).

    erf(x) = sign(x)·(1 − exp(−x²)·R(y)), y = min(|x|, 6), R Cody's middle-range ratio
    (its range extends to 6 to 1e-23 absolute; beyond, erf is ±1 in double precision),
    and Cody's small-argument formula where |x| ≤ 0.46875. erf to 3.4e-16 absolute (the
    unsplit exponential: use :func:`erfc` for the tail's relative precision).

    Parameters
    ----------
    x : ndarray
        Arguments (float64).

    Returns
    -------
    erf_x, gauss : ndarray
        erf(x) and exp(−x²), the shape of ``x``.
    """
    x = np.asarray(x, dtype=float)
    ax = np.abs(x)
    gauss = np.exp(-(x * x))
    small = ax <= _THRESH
    np.minimum(ax, 6.0, out=ax)
    e = _mid_ratio(ax)
    e *= gauss
    np.subtract(1.0, e, out=e)
    np.copysign(e, x, out=e)
    if small.any():
        e[small] = _small(x[small])
    return e, gauss


def erfcinv(y):
    """The inverse of :func:`erfc`: the x with erfc(x) = y, for 0 < y < 2.

    Newton's method on ln erfc (concave, so after the first step the iterates approach the
    root from one side), started at the asymptotic √(−ln(y/2)) (0 where y ≥ 1);
    erfcinv(y) = −erfcinv(2 − y) above 1.

    Parameters
    ----------
    y : array_like
        Values in (0, 2).

    Returns
    -------
    ndarray or float
        x, to about 1e-15 relative (tested against ``scipy.special.erfcinv``).

    Examples
    --------
    >>> round(float(erfcinv(1e-6)), 12)
    3.45891073728
    """
    y = np.asarray(y, dtype=float)
    lo = np.minimum(y, 2.0 - y)                        # the upper half: erfc ≤ 1
    valid = (lo > 0) & (lo <= 1)
    lo_v = np.where(valid, lo, 0.5)
    x = np.where(lo_v >= 1.0, 0.0, np.sqrt(np.maximum(-np.log(lo_v / 2.0), 0.0)))
    target = np.log(lo_v)
    for _ in range(60):
        c = erfc(x)
        dlog = -2.0 * _RSQRT_PI * np.exp(-x * x) / c   # d ln erfc / dx
        step = (np.log(c) - target) / dlog
        x = x - step
        if np.all(np.abs(step) <= 1e-15 * np.maximum(np.abs(x), 1.0)):
            break
    out = np.where(valid, np.where(y > 1.0, -x, x), np.nan)
    out = np.where(y == 0, np.inf, np.where(y == 2, -np.inf, out))
    return out if out.ndim else float(out)


class LeastSquaresResult(NamedTuple):
    """What :func:`least_squares` found (the names of ``scipy.optimize.OptimizeResult``).

    Attributes
    ----------
    x : ndarray
        The solution.
    cost : float
        ½·Σ ρ(fᵢ²) at ``x`` (½·Σ fᵢ² for the linear loss).
    fun : ndarray
        The residuals at ``x`` (not scaled by the loss).
    jac : ndarray
        The Jacobian at ``x``; for a robust loss scaled so that Jᵀ·J is the Gauss–Newton
        approximation of the cost's Hessian (as scipy's).
    grad : ndarray
        The cost's gradient at ``x``.
    active_mask : ndarray
        −1 where ``x`` is held at its lower bound, +1 at its upper, 0 elsewhere.
    nfev, njev : int
        Residual evaluations (those of a finite-difference Jacobian not counted) and
        Jacobian evaluations.
    status : int
        0: ``max_nfev`` reached; 1: gtol; 2: ftol; 3: xtol (scipy's codes).
    success : bool
        ``status > 0``.
    message : str
        The reason it stopped.
    """

    x: np.ndarray
    cost: float
    fun: np.ndarray
    jac: np.ndarray
    grad: np.ndarray
    active_mask: np.ndarray
    nfev: int
    njev: int
    status: int
    success: bool
    message: str


_MESSAGES = {0: "The maximum number of function evaluations is exceeded.",
             1: "`gtol` termination condition is satisfied.",
             2: "`ftol` termination condition is satisfied.",
             3: "`xtol` termination condition is satisfied."}
_EPS = np.finfo(float).eps


def _fd_jacobian(fun, x, f0, lo, hi):
    """Forward differences, scipy's "2-point" step h = √ε·max(1, |x|)·sign(x), turned
    backward where the forward point would leave the bounds."""
    sign = np.where(x >= 0, 1.0, -1.0)
    h = math.sqrt(_EPS) * sign * np.maximum(1.0, np.abs(x))
    out = (x + h > hi) | (x + h < lo)
    h = np.where(out & (x - h >= lo) & (x - h <= hi), -h, h)
    jac = np.empty((f0.size, x.size))
    for i in range(x.size):
        xi = x.copy()
        xi[i] += h[i]
        jac[:, i] = (np.asarray(fun(xi), dtype=float) - f0) / (xi[i] - x[i])
    return jac


def _loss(f, jac, loss: str, f_scale: float):
    """The cost and the residuals and Jacobian scaled for the loss (scipy's
    ``scale_for_robust_loss_function``): Jᵀ·f_s is the gradient, J_sᵀ·J_s its Gauss–Newton
    Hessian."""
    if loss == "linear":
        return 0.5 * float(f @ f), f, jac
    z = (f / f_scale) ** 2
    root = np.sqrt(1.0 + z)
    cost = float(np.sum(root - 1.0)) * f_scale**2           # ½·Σ 2(√(1+z) − 1)·c²
    rho1 = 1.0 / root
    j_scale = np.sqrt(np.maximum(rho1 - z / root**3, _EPS))   # ρ′ + 2ρ″f², ρ″ = −½(1+z)^−1.5/c²
    return cost, f * (rho1 / j_scale), jac * j_scale[:, None]


def _trust_step(jac_s, f_s, free, d, radius):
    """The Levenberg–Marquardt step of the free variables within the trust region
    ‖D·s‖ ≤ radius: s(μ) = −(JᵀJ + μD²)⁻¹Jᵀf, μ = 0 (Gauss–Newton) when that step is inside,
    else the μ with ‖D·s(μ)‖ = radius (Moré 1978), found by bisection in log μ on the SVD
    of J·D⁻¹ (no normal equations: their condition is J's squared). Returns s and ‖D·s‖."""
    step = np.zeros(free.size)
    if not free.any():
        return step, 0.0
    u, sv, vt = np.linalg.svd(jac_s[:, free] / d[free], full_matrices=False)
    uf = u.T @ f_s
    keep = sv > _EPS * max(sv[0], 1e-300) * max(jac_s.shape)
    sv, uf, vt = sv[keep], uf[keep], vt[keep]

    def scaled(mu):
        return -(vt.T @ (sv * uf / (sv * sv + mu)))

    sh = scaled(0.0)
    norm = float(np.linalg.norm(sh))
    if norm > radius:
        hi = float(np.linalg.norm(sv * uf)) / radius     # ‖D·s(μ)‖ ≤ ‖(JD⁻¹)ᵀf‖/μ
        lo = hi * 1e-30
        for _ in range(200):
            mid = math.sqrt(lo * hi)
            sh = scaled(mid)
            norm = float(np.linalg.norm(sh))
            if abs(norm - radius) <= 1e-3 * radius or hi / lo < 1.0 + 1e-12:
                break
            lo, hi = (mid, hi) if norm > radius else (lo, mid)
    step[free] = sh / d[free]
    return step, norm


def _checked_bounds(x0, bounds):
    """x0, lower and upper bounds as float arrays; ValueError if x0 is outside them."""
    x0 = np.atleast_1d(np.asarray(x0, dtype=float)).copy()
    lo = np.broadcast_to(np.asarray(bounds[0], dtype=float), x0.shape).copy()
    hi = np.broadcast_to(np.asarray(bounds[1], dtype=float), x0.shape).copy()
    if np.any(lo >= hi):
        raise ValueError("least_squares: each lower bound must be below its upper bound")
    if np.any((x0 < lo) | (x0 > hi)):
        raise ValueError("least_squares: x0 is outside the bounds")
    return x0, lo, hi


def _free(x, g, lo, hi):
    """The variables not held at a bound: a variable at its bound stays there while the
    gradient presses it outward."""
    at_lo, at_hi = (x <= lo) & (g > 0), (x >= hi) & (g < 0)
    return ~(at_lo | at_hi), np.where(at_lo, -1, np.where(at_hi, 1, 0))


def least_squares(fun: Callable, x0, jac: Callable | None = None, *,
                  bounds=(-np.inf, np.inf), x_scale=1.0, loss: str = "linear",
                  f_scale: float = 1.0, max_nfev: int | None = None, ftol: float = 1e-8,
                  xtol: float = 1e-8, gtol: float = 1e-8) -> LeastSquaresResult:
    """Minimise ½·Σ ρ(fᵢ(x)²) within box bounds by Levenberg–Marquardt (see the module).

    Parameters
    ----------
    fun : callable
        ``fun(x) -> (m,)`` residuals.
    x0 : array_like, shape (n,)
        The start, within the bounds.
    jac : callable, optional
        ``jac(x) -> (m, n)``; forward differences when absent.
    bounds : (lower, upper)
        Scalars or arrays (n,); ±inf for none.
    x_scale : "jac" or float or array_like
        The variables' characteristic scales (1 by default, as scipy's), or "jac" for
        Marquardt's (the running maximum of the Jacobian's column norms).
    loss : {"linear", "soft_l1"}
        ρ(z) = z, or 2(√(1 + z) − 1) with z = (f/f_scale)² (scaled back by f_scale²).
    f_scale : float
        The soft_l1 loss's residual scale.
    max_nfev : int, optional
        Residual evaluations allowed (100·n by default).
    ftol, xtol, gtol : float
        Stop when the cost falls by less than ftol of itself on a step the model predicted
        well, when the scaled step is below xtol·(xtol + ‖D·x‖) (MINPACK's test), or when the
        free variables' largest gradient component is below gtol (scipy's defaults).

    Returns
    -------
    LeastSquaresResult
    """
    if loss not in ("linear", "soft_l1"):
        raise ValueError(f"least_squares: unknown loss {loss!r} (linear or soft_l1)")
    x, lo, hi = _checked_bounds(x0, bounds)
    n = x.size
    max_nfev = 100 * n if max_nfev is None else int(max_nfev)
    jac_of = (lambda v, fv: np.asarray(jac(v), dtype=float)) if jac is not None else (
        lambda v, fv: _fd_jacobian(fun, v, fv, lo, hi))
    f = np.asarray(fun(x), dtype=float)
    if not np.all(np.isfinite(f)):
        raise ValueError("least_squares: the residuals are not finite at x0")
    st = _State(x, f, jac_of(x, f), loss, f_scale, x_scale)
    status = 0
    while True:
        g = st.j_s.T @ st.f_s
        free = _free(st.x, g, lo, hi)[0]
        if float(np.max(np.abs(g[free]), initial=0.0)) < gtol:
            status = 1
            break
        if st.nfev >= max_nfev:
            break
        reduction, ratio, old_cost, small_step = st.trial(fun, jac_of, free, lo, hi, xtol)
        if reduction > 0 and reduction < ftol * old_cost and ratio > 0.25:
            status = 2
            break
        if small_step:
            status = 3
            break
    g = st.j_s.T @ st.f_s
    return LeastSquaresResult(st.x, st.cost, st.f, st.j_s, g, _free(st.x, g, lo, hi)[1],
                              st.nfev, st.njev, status, status > 0, _MESSAGES[status])


class _State:
    """The iterate of :func:`least_squares`: x, its residuals and Jacobian (raw and scaled
    for the loss), the cost, the scales D, the trust radius (scaled) and the counts."""

    def __init__(self, x, f, j, loss, f_scale, x_scale):
        self.loss, self.f_scale = loss, f_scale
        self.nfev, self.njev = 1, 1
        self.jac_scaled = isinstance(x_scale, str)
        self._take(x, f, j)
        d = np.linalg.norm(self.j_s, axis=0) if self.jac_scaled else 1.0 / np.broadcast_to(
            np.asarray(x_scale, dtype=float), x.shape)
        self.d = np.where(d > 0, d, 1.0)
        self.radius = float(np.linalg.norm(x * self.d)) or 1.0   # scipy's first radius

    def _take(self, x, f, j):
        self.x, self.f, self.j = x, f, j
        self.cost, self.f_s, self.j_s = _loss(f, j, self.loss, self.f_scale)

    def trial(self, fun, jac_of, free, lo, hi, xtol):
        """One trial step: taken if it lowers the cost; the radius updated as scipy's
        ``update_tr_radius``. Returns the reduction, the ratio of actual to predicted
        reduction, the cost before, and whether the step was below xtol."""
        step, step_norm = _trust_step(self.j_s, self.f_s, free, self.d, self.radius)
        x_new = np.clip(self.x + step, lo, hi)
        step = x_new - self.x
        js = self.j_s @ step
        predicted = -(float(self.f_s @ js) + 0.5 * float(js @ js))
        f_new = np.asarray(fun(x_new), dtype=float)
        self.nfev += 1
        cost_new = (_loss(f_new, self.j, self.loss, self.f_scale)[0]
                    if np.all(np.isfinite(f_new)) else np.inf)
        old_cost = self.cost
        reduction = old_cost - cost_new
        ratio = reduction / predicted if predicted > 0 else -1.0
        if ratio < 0.25:
            self.radius = 0.25 * float(np.linalg.norm(step * self.d))
        elif ratio > 0.75 and step_norm > 0.95 * self.radius:
            self.radius *= 2.0
        small = float(np.linalg.norm(step * self.d)) < xtol * (
            xtol + float(np.linalg.norm(self.x * self.d)))
        if reduction > 0:
            self._take(x_new, f_new, jac_of(x_new, f_new))
            self.njev += 1
            if self.jac_scaled:       # the region keeps its extent in x along the step taken
                d_new = np.maximum(self.d, np.linalg.norm(self.j_s, axis=0))
                self.radius *= float(np.linalg.norm(step * d_new)) / max(
                    float(np.linalg.norm(step * self.d)), 1e-300)
                self.d = d_new
        return reduction, ratio, old_cost, small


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
