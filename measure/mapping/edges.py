"""Sub-pixel checker edges along the tape line: :func:`find_edges` → :class:`EdgeSet`.

Every black/white transition of the tape is located by fitting a model of the blurred
step to the plane's own pixels (no interpolated profile, no threshold crossing):

    I(s, t) = [a + b·B(s − s0 − λ·t − κ·t²; w, A)]·(1 + g·(s − s_c)/h_w)

where (s, t) are a pixel centre's coordinates along and across the tape line (sensor px),
``B(u; w, A) = (1/A)∫_{u−A/2}^{u+A/2} erf(v / (√2·w)) dv`` is a Gaussian-blurred unit step
integrated over the pixel's footprint A (the plane's step, sensor px) in closed form,
``a, b`` are the levels and ``g`` the lens's falloff (multiplicative, linear) across the
window of half-width ``h_w``, ``w`` the blur and ``s0`` the edge's crossing of the tape's
mid-line. The tape's vertical edges are images of vertical world lines: they cross the
mid-line perpendicularly but bend away from it, so the crossing s0 is extrapolated to
t = 0 with the quadratic term ``κ·t²`` rather than averaged over the rows (λ absorbs a
small error in the line's roll).
κ changes smoothly along the tape: it is fitted per edge first, then replaced by a robust
smooth trend κ(s) over all edges and the edges refitted with it fixed (the same result
with a much smaller variance of s0).

The fits are damped Gauss–Newton (Levenberg–Marquardt) steps, batched over all edges.
The 1σ of s0 comes from the fit's covariance scaled by its residuals (white noise
assumed: JPEG's correlated noise makes it somewhat optimistic).

Edges are first detected as extrema of the along-line derivative of the log profile
(the mean over the middle of the tape's height), then each is fitted in a window reaching
half-way to its neighbours. Edges are dropped (skipped, the rest kept) when the window is
mostly invalid (saturated, masked), reaches beyond the usable range (field stop, frame),
the fit fails or is implausible (blur, shift, uncertainty), or the levels of the two sides
disagree with the black and white levels of the tape around it (an occluder, a stray
object).
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, signal
from scipy.special import erf

from measure.errors import TapeNotFound
from measure.mapping.geometry import ImageGeometry, plane_arrays, resample_line_frame

__all__ = ["EdgeSet", "find_edges", "step_model"]

_SQRT2 = np.sqrt(2.0)
_SQRT2_PI = np.sqrt(2.0 / np.pi)
_ROW_FRACTION = 0.8        # rows used: |t| ≤ this × the tape's half-height (away from borders)
_PROFILE_FRACTION = 0.6    # rows averaged for detection
_MIN_EDGES = 6             # fewer accepted edges than this: no tape
_LEVEL_TOL_LOG = 0.7       # |log bright level − its trend| above this (or 5 MAD): not the tape
                           # (loose: a steep falloff knee near the stop bends the trend)
_RATIO_TOL = 0.05          # |dark/bright − its trend| above this (or 5 MAD): not the tape
_MAX_SIGMA_PX = 0.5        # edges less certain than this are dropped
_SIGMA_RATIO = 5.0         # ... and those this much less certain than their neighbours


@dataclass(frozen=True)
class EdgeSet:
    """The tape's edges in one image, positions along its mid-line.

    Attributes
    ----------
    image, channel : str
        Which file and colour plane.
    origin_x_px, origin_y_px : float
        The point of the mid-line that s is measured from (sensor px).
    roll_rad : float
        The line's angle from +x toward +y; s grows along (cos roll, sin roll).
    s_px : ndarray, shape (N,)
        Signed edge positions along the line (sensor px), increasing.
    sigma_px : ndarray, shape (N,)
        1σ of each position, from the fit's residuals.
    polarity : ndarray of int, shape (N,)
        +1 where the image goes dark → bright with increasing s, −1 otherwise.
    contrast : ndarray, shape (N,)
        Michelson contrast (bright − dark)/(bright + dark) of the two sides.
    width_px : ndarray, shape (N,)
        Fitted Gaussian blur σ of the edge (sensor px; the pixel footprint excluded).
    kappa_per_px : ndarray, shape (N,)
        Curvature κ used (s = s0 + λt + κt², per sensor px).
    level_dark, level_bright : ndarray, shape (N,)
        Fitted linear levels of the two sides.
    rms_residual : ndarray, shape (N,)
        Rms fit residual relative to (bright − dark).
    n_pixels : ndarray of int, shape (N,)
        Pixels in each fit.
    k_hint : ndarray of int, shape (N,)
        Consecutive edge count from the first edge, with gaps (missing or skipped edges)
        counted from the local spacing: a hint for the fit's k indexing, not a truth.
    rejected_s_px : ndarray, shape (M,)
        Positions of detected transitions that were skipped (diagnostic).
    rejected_reason : tuple of str, shape (M,)
    tape_halfheight_px : float
        From the geometry.
    """

    image: str
    channel: str
    origin_x_px: float
    origin_y_px: float
    roll_rad: float
    s_px: np.ndarray
    sigma_px: np.ndarray
    polarity: np.ndarray
    contrast: np.ndarray
    width_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    kappa_per_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    level_dark: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    level_bright: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    rms_residual: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    n_pixels: np.ndarray = field(default_factory=lambda: np.zeros(0, int), repr=False)
    k_hint: np.ndarray = field(default_factory=lambda: np.zeros(0, int), repr=False)
    rejected_s_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    rejected_reason: tuple = ()
    tape_halfheight_px: float = float("nan")

    @property
    def n(self) -> int:
        """Number of edges."""
        return int(self.s_px.size)

    def xy_px(self) -> np.ndarray:
        """Sensor (x, y) of the edges on the mid-line, shape (N, 2)."""
        c, s = np.cos(self.roll_rad), np.sin(self.roll_rad)
        return np.column_stack([self.origin_x_px + c * self.s_px,
                                self.origin_y_px + s * self.s_px])


# --------------------------------------------------------------------------------------
# the step model


def _big_f(v, w):
    """Antiderivative of erf(v/(√2 w)) in v."""
    return v * erf(v / (_SQRT2 * w)) + _SQRT2_PI * w * np.exp(-0.5 * (v / w) ** 2)


def step_model(u, w, footprint):
    """Blurred unit step (−1 → +1) integrated over a pixel footprint.

    Parameters
    ----------
    u : array_like
        Signed distance of the pixel centre from the edge (sensor px).
    w : float or array_like
        Gaussian blur σ (sensor px), > 0.
    footprint : float
        Pixel footprint width A along u (sensor px), > 0.

    Returns
    -------
    ndarray
        ``(1/A)∫ erf(v/(√2 w)) dv`` over [u − A/2, u + A/2]; tends to erf(u/(√2 w)) as A → 0.

    Examples
    --------
    >>> float(step_model(0.0, 0.7, 1.0)), round(float(step_model(10.0, 0.7, 1.0)), 12)
    (0.0, 1.0)
    """
    u = np.asarray(u, dtype=float)
    half = 0.5 * footprint
    return (_big_f(u + half, w) - _big_f(u - half, w)) / footprint


def _steps(u, w, foot):
    """B(u), dB/du, dB/dw of :func:`step_model`, elementwise."""
    half = 0.5 * foot
    up, um = u + half, u - half
    rw = 1.0 / (_SQRT2 * w)
    ep, em = erf(up * rw), erf(um * rw)
    gp, gm = np.exp(-0.5 * (up / w) ** 2), np.exp(-0.5 * (um / w) ** 2)
    big_b = (up * ep - um * em + _SQRT2_PI * w * (gp - gm)) / foot
    return big_b, (ep - em) / foot, _SQRT2_PI * (gp - gm) / foot


def _model_and_jac(p, s, t, sc, hw, foot, s_prev, s_next, mult):
    """Model and Jacobian, batched. ``p`` shape (E, 7): s0, λ, log w, a, b, g, κ; s, t
    shape (E, n). The neighbouring edges (opposite polarity, at the fixed positions
    ``s_prev``, ``s_next``, shape (E,)) are part of the model, so their blur tails inside
    the window bias nothing. Returns model (E, n) and Jacobian (E, n, 7)."""
    s0, lam, lw, a, b, g, kap = (p[:, k:k + 1] for k in range(7))
    w = np.exp(lw)
    bend = lam * t + kap * t * t
    b0, d0, w0 = _steps(s - s0 - bend, w, foot)
    # the neighbours: +1 and −1 far away; computed only where their tails reach the window
    shape_ = b0.copy()
    wsum = w0.copy()
    near = hw < 4.5 * w[:, 0] + foot
    if near.any():
        wn_ = w[near]
        bp, _dp, wp = _steps(s[near] - s_prev[near, None] - bend[near], wn_, foot)
        bn, _dn, wn = _steps(s[near] - s_next[near, None] - bend[near], wn_, foot)
        shape_[near] = b0[near] - bp - bn
        wsum[near] = w0[near] - wp - wn
    x = (s - sc[:, None]) / hw[:, None]
    # the lens's falloff multiplies the pattern: levels × (1 + g·x), not levels + g·x (an
    # additive slope would leave a V-shaped misfit that pulls s0 where the falloff is steep)
    # (windows narrower than 4 plane pixels cannot tell the falloff's product term from the
    # step, and take the additive slope: ``mult`` 0)
    m = mult[:, None]
    shade = 1.0 + m * g * x
    pattern = a + b * shape_
    model = pattern * shade + (1.0 - m) * g * x
    cols = [-b * d0 * shade, -b * d0 * t * shade, b * wsum * w * shade, shade,
            shape_ * shade, (m * pattern + 1.0 - m) * x, -b * d0 * t * t * shade]
    return model, np.stack(cols, axis=-1)


def _fit_batch(p0, s, t, z, wt, sc, hw, foot, s_prev, s_next, free, n_iter=30, mult=None):
    """Levenberg–Marquardt over a batch of edges, for the parameters ``free`` (indices into
    s0, λ, log w, a, b, g, κ; the others stay at ``p0``). Returns (p, cov, rss, dof, ok)
    with ``cov`` over the free parameters."""
    p = p0.copy()
    mult = np.ones(p.shape[0]) if mult is None else mult
    free = list(free)
    n_par = len(free)
    mu = np.full(p.shape[0], 1e-3)
    model, jac = _model_and_jac(p, s, t, sc, hw, foot, s_prev, s_next, mult)
    res = (z - model) * wt
    cost = np.einsum("en,en->e", res, res)
    eye = np.eye(n_par)
    done = np.zeros(p.shape[0], dtype=bool)
    for it in range(n_iter):
        jw = jac[..., free] * wt[..., None]
        jwt = jw.transpose(0, 2, 1)
        jtj = jwt @ jw
        jtr = (jwt @ res[..., None])[..., 0]
        diag = np.einsum("epp->ep", jtj)
        a_mat = jtj + mu[:, None, None] * (diag[:, :, None] * eye + 1e-12 * eye)
        try:
            dpf = np.linalg.solve(a_mat, jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            dpf = np.zeros((p.shape[0], n_par))
            for e in range(p.shape[0]):
                dpf[e] = np.linalg.lstsq(a_mat[e], jtr[e], rcond=None)[0]
        dp = np.zeros_like(p)
        dp[:, free] = dpf
        # keep the step sane: |Δs0| ≤ half the window, |Δ log w| ≤ 1
        dp[:, 0] = np.clip(dp[:, 0], -0.5 * hw, 0.5 * hw)
        dp[:, 2] = np.clip(dp[:, 2], -1.0, 1.0)
        p_new = p + dp
        m_new, j_new = _model_and_jac(p_new, s, t, sc, hw, foot, s_prev, s_next, mult)
        r_new = (z - m_new) * wt
        c_new = np.einsum("en,en->e", r_new, r_new)
        better = np.isfinite(c_new) & (c_new <= cost)
        p[better] = p_new[better]
        model[better], jac[better], res[better] = m_new[better], j_new[better], r_new[better]
        rel = (cost - c_new) / np.maximum(cost, 1e-300)
        cost[better] = c_new[better]
        mu = np.where(better, mu * 0.3, mu * 10.0)
        mu = np.clip(mu, 1e-7, 1e7)
        tiny = (np.abs(dp[:, 0]) < 1e-5) & (np.abs(dp[:, 2]) < 1e-4)
        done |= tiny & (better | (np.abs(rel) < 1e-9))
        if it > 1 and done.all():
            break
    jw = jac[..., free] * wt[..., None]
    jtj = jw.transpose(0, 2, 1) @ jw
    n_obs = (wt > 0).sum(axis=1)
    dof = np.maximum(n_obs - n_par, 1)
    cov = np.full_like(jtj, np.nan)
    for e in range(p.shape[0]):
        with contextlib.suppress(np.linalg.LinAlgError):
            cov[e] = np.linalg.inv(jtj[e])
    cov = cov * (cost / dof)[:, None, None]
    ok = np.isfinite(cost) & np.all(np.isfinite(p), axis=1)
    return p, cov, cost, dof, ok


# --------------------------------------------------------------------------------------
# detection


def _profile(data_f, ok_f, plane, geometry, s):
    """Mean of the plane over the middle of the tape's height at along-line positions s."""
    hh = geometry.halfheight_at(s)
    fr = np.linspace(-_PROFILE_FRACTION, _PROFILE_FRACTION, 7)
    tt = hh[None, :] * fr[:, None]                  # shape (7, ns)
    ss = np.broadcast_to(s[None, :], tt.shape)
    v = resample_line_frame(data_f, ok_f, plane, geometry.line_x_px, geometry.line_y_px,
                            geometry.roll_rad, ss, tt)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)     # all-invalid columns → NaN
        # the mean, and the means of the rows on either side of the mid-line (their
        # difference is noise only: the edges are symmetric about the mid-line)
        return np.nanmean(v, axis=0), np.nanmean(v[:3], axis=0), np.nanmean(v[4:], axis=0)


def _detect(prof, prof_a, prof_b, ds, step):
    """Candidate edges: extrema of d(log profile)/ds. Returns (indices, signs, strength)."""
    good = np.isfinite(prof) & np.isfinite(prof_a) & np.isfinite(prof_b)
    if good.sum() < 10:
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    hi = np.nanpercentile(prof[good], 95)
    eps = max(0.01 * hi, 1e-9) if hi > 0 else 1e-9
    sig = max(1.0, 0.5 * step) / ds
    idx = np.arange(prof.size)

    def dlog(p):
        lp = np.log(np.maximum(np.nan_to_num(p, nan=0.0), 0) + eps)
        lp = np.interp(idx, idx[good], lp[good])    # invalid stretches give no edges
        out = ndimage.gaussian_filter1d(lp, sig, order=1) / ds   # per sensor px
        out[~good] = 0
        return out

    d = dlog(prof)
    ad = np.abs(d)
    # the noise of d: half the spread of the difference of the two half-profiles
    dd = dlog(prof_a) - dlog(prof_b)
    noise = 0.5 * 1.4826 * np.median(np.abs(dd[good])) + 1e-12
    pk, props = signal.find_peaks(ad, height=6 * noise, distance=max(1, int(1.5 / ds)))
    if pk.size == 0:
        return pk, np.zeros(0), np.zeros(0)
    heights = props["peak_heights"]
    thr = max(0.2 * np.percentile(heights, 90), 6 * noise)
    keep = heights > thr
    pk, heights = pk[keep], heights[keep]
    return pk, np.sign(d[pk]), heights


# --------------------------------------------------------------------------------------
# main


def _robust_trend(x, y, wgt, deg, n_iter=4):
    """Weighted polynomial trend of y(x) with 3.5-MAD rejection; returns the trend at x."""
    use = np.isfinite(y) & np.isfinite(wgt)
    scale = max(np.abs(x).max(), 1e-9)
    xs = x / scale
    fit = np.zeros_like(y)
    for _ in range(n_iter):
        if use.sum() <= deg + 2:
            return np.full_like(y, np.median(y[use]) if use.any() else 0.0)
        co = np.polyfit(xs[use], y[use], deg, w=np.sqrt(wgt[use]))
        fit = np.polyval(co, xs)
        r = (y - fit) * np.sqrt(wgt)
        mad = 1.4826 * np.median(np.abs(r[use])) + 1e-300
        new = np.isfinite(y) & (np.abs(r) < 3.5 * mad)
        if np.array_equal(new, use):
            break
        use = new
    return fit


def _neighbours(s, sign):
    """Positions of each edge's neighbours of opposite polarity (±1e9 where there is none)."""
    far = 1e9
    prev = np.r_[-far, s[:-1]]
    nxt = np.r_[s[1:], far]
    prev[1:][sign[:-1] == sign[1:]] = -far
    nxt[:-1][sign[1:] == sign[:-1]] = far
    return prev, nxt


def _running_line(s, y, half):
    """Each y predicted from a straight line through its ±half neighbours (itself left out;
    the median of the two-point slopes through the neighbours' median, robust to one or
    two occluded neighbours)."""
    n = y.size
    out = np.empty(n)
    for i in range(n):
        j = np.r_[max(0, i - half):i, i + 1:min(n, i + half + 1)]
        if j.size < 2:
            out[i] = y[j].mean() if j.size else y[i]
            continue
        sm, ym = np.median(s[j]), np.median(y[j])
        ds = s[j] - sm
        ok = np.abs(ds) > 1e-9
        slope = float(np.median((y[j][ok] - ym) / ds[ok])) if ok.any() else 0.0
        out[i] = ym + slope * (s[i] - sm)
    return out


def _running_median(x, half):
    n = x.size
    out = np.empty(n)
    for i in range(n):
        out[i] = np.median(x[max(0, i - half): i + half + 1])
    return out


def find_edges(plane, geometry: ImageGeometry, *, image: str = "mapping/m00.jpg",
               channel: str = "green", row_fraction: float = _ROW_FRACTION) -> EdgeSet:
    """Every black/white transition along the tape, to a fraction of a pixel.

    Parameters
    ----------
    plane : Plane
        The linear plane the geometry was found on (or another channel of the same frame):
        ``data`` (H, W) float, ``valid`` or None, ``x0_px``, ``y0_px``, ``step_px``.
    geometry : ImageGeometry
        From :func:`measure.geometry.find_geometry`.
    image, channel : str
        Names carried into the result and the messages.
    row_fraction : float
        The edge model's sampling across the tape: pixel rows with |t| up to this fraction
        of the tape's half-height enter each edge fit (``measure bench`` sweeps it; more
        rows, more pixels per edge, slower fits).

    Returns
    -------
    EdgeSet
        s measured from (geometry.line_x_px, geometry.line_y_px) along the line.

    Raises
    ------
    TapeNotFound
        Fewer than a handful of transitions survive.
    """
    if not 0.05 <= float(row_fraction) <= 0.95:
        raise ValueError(f"row_fraction must be within 0.05 … 0.95, not {row_fraction}")
    data, valid = plane_arrays(plane)
    step = float(plane.step_px)
    all_valid = bool(valid.all())
    data_f = data if all_valid else np.nan_to_num(data, nan=0.0)
    ok_f = None if all_valid else valid.astype(np.float32)
    roll = geometry.roll_rad
    ox, oy = geometry.line_x_px, geometry.line_y_px
    s_lo, s_hi = geometry.s_min_px, geometry.s_max_px
    if not (np.isfinite(s_lo) and np.isfinite(s_hi) and s_hi > s_lo):
        raise TapeNotFound(image, "no usable range along the tape line")

    # ---- detection on the profile
    ds = 0.5 * step
    s_grid = np.arange(s_lo, s_hi + 1e-9, ds)
    prof, prof_a, prof_b = _profile(data_f, ok_f, plane, geometry, s_grid)
    pk, sign, _strength = _detect(prof, prof_a, prof_b, ds, step)
    if pk.size < _MIN_EDGES:
        raise TapeNotFound(image, f"only {pk.size} transitions along the tape line")
    s_det = s_grid[pk]
    # neighbour spacing and symmetric window half-widths
    gaps = np.diff(s_det)
    d_prev = np.concatenate([[np.inf], gaps])
    d_next = np.concatenate([gaps, [np.inf]])
    dmin = np.minimum(d_prev, d_next)
    dmin[~np.isfinite(dmin)] = np.median(gaps)
    hw = 0.5 * dmin
    hh = geometry.halfheight_at(s_det)

    rejected_s: list[float] = []
    rejected_why: list[str] = []

    def reject(mask, why):
        for v in s_det_now[mask]:
            rejected_s.append(float(v))
            rejected_why.append(why)

    # inside the usable range with the whole window
    inside = (s_det - hw >= s_lo) & (s_det + hw <= s_hi) & (hw >= 1.0 * step)
    s_det_now = s_det
    reject(~inside, "window outside the usable range or too narrow")
    s_det, sign, hw, hh = s_det[inside], sign[inside], hw[inside], hh[inside]
    if s_det.size < _MIN_EDGES:
        raise TapeNotFound(image, f"only {s_det.size} transitions inside the usable range")

    h, w = data.shape
    c, sn = np.cos(roll), np.sin(roll)
    foot = step

    def gather(s_centre, halfw):
        """Pixels of each window: arrays (E, n) of s, t, z, weight (0 = padding)."""
        rows = []
        for sc, hwi, hhi in zip(s_centre, halfw, hh, strict=True):
            tmax = row_fraction * hhi
            # bounding box in plane indices
            cx_ = ox + c * sc
            cy_ = oy + sn * sc
            ext = hwi * abs(c) + tmax * abs(sn) + step
            eyt = hwi * abs(sn) + tmax * abs(c) + step
            j0 = max(0, int(np.floor((cx_ - ext - plane.x0_px) / step)))
            j1 = min(w - 1, int(np.ceil((cx_ + ext - plane.x0_px) / step)))
            i0 = max(0, int(np.floor((cy_ - eyt - plane.y0_px) / step)))
            i1 = min(h - 1, int(np.ceil((cy_ + eyt - plane.y0_px) / step)))
            if j1 < j0 or i1 < i0:
                rows.append((np.zeros(0), np.zeros(0), np.zeros(0), 0))
                continue
            jj, ii = np.meshgrid(np.arange(j0, j1 + 1), np.arange(i0, i1 + 1))
            x = plane.x0_px + step * jj
            y = plane.y0_px + step * ii
            dx, dy = x - ox, y - oy
            sp = c * dx + sn * dy
            tp = -sn * dx + c * dy
            inwin = (np.abs(sp - sc) <= hwi) & (np.abs(tp) <= tmax)
            n_all = int(inwin.sum())
            ok = inwin & valid[i0:i1 + 1, j0:j1 + 1]
            rows.append((sp[ok], tp[ok], data[i0:i1 + 1, j0:j1 + 1][ok].astype(float), n_all))
        n_max = max(1, max(r[0].size for r in rows))
        ne = len(rows)
        S = np.zeros((ne, n_max))
        T = np.zeros((ne, n_max))
        Z = np.zeros((ne, n_max))
        W = np.zeros((ne, n_max))
        frac = np.zeros(ne)
        for e, (sp, tp, zp, n_all) in enumerate(rows):
            k = sp.size
            S[e, :k], T[e, :k], Z[e, :k], W[e, :k] = sp, tp, zp, 1.0
            S[e, k:] = s_centre[e]
            frac[e] = k / n_all if n_all else 0.0
        return S, T, Z, W, frac

    def start(S, Z, W, sgn, sc):
        ne = S.shape[0]
        p0 = np.zeros((ne, 7))
        p0[:, 0] = sc
        p0[:, 2] = np.log(max(0.8, 0.4 * step))
        wsum = np.maximum(W.sum(1), 1)
        left = (sc[:, None] > S) & (W > 0)
        right = (sc[:, None] <= S) & (W > 0)
        zl = np.where(left, Z, 0).sum(1) / np.maximum(left.sum(1), 1)
        zr = np.where(right, Z, 0).sum(1) / np.maximum(right.sum(1), 1)
        p0[:, 3] = (Z * W).sum(1) / wsum
        p0[:, 4] = 0.5 * (zr - zl)
        bad = np.sign(p0[:, 4]) != sgn
        p0[bad, 4] = sgn[bad] * np.maximum(np.abs(p0[bad, 4]), 1e-6)
        return p0

    # ---- pass 1: everything free
    S, T, Z, W, frac = gather(s_det, hw)
    scale = np.maximum(np.abs(Z).max(1, initial=0.0), 1e-30)[:, None]   # normalise levels
    Zn = Z / scale
    p0 = start(S, Zn, W, sign, s_det)
    s_prev, s_next = _neighbours(s_det, sign)
    mult = (hw >= 4.0 * step).astype(float)
    p1, cov1, _rss1, _dof1, ok1 = _fit_batch(p0, S, T, Zn, W, s_det, hw, foot, s_prev, s_next,
                                             free=range(7), mult=mult)
    sig_k = np.sqrt(np.abs(cov1[:, 6, 6]))
    sig_w = np.sqrt(np.abs(cov1[:, 2, 2]))
    good1 = ok1 & (frac >= 0.8) & (np.abs(p1[:, 0] - s_det) < 0.5 * hw) & \
        np.isfinite(sig_k) & (sig_k > 0) & np.isfinite(sig_w) & (sig_w > 0) & \
        (p1[:, 2] > np.log(0.05)) & (p1[:, 2] < np.log(hw))
    # κ and the blur change smoothly along the tape: robust trends over all edges, then
    # fixed in pass 2 (the position's variance drops; the small squares near the rim,
    # where blur and amplitude trade off, get the blur of their neighbours)
    kap_all = np.zeros(s_det.size)
    lw_all = np.full(s_det.size, np.log(max(0.8, 0.4 * step)))
    if good1.sum() >= 8:
        deg = min(5, max(1, int(good1.sum()) // 8))
        sg = p1[good1, 0]
        o = np.argsort(sg)
        kap = _robust_trend(sg, p1[good1, 6], 1.0 / sig_k[good1] ** 2, deg=deg)
        lwt = _robust_trend(sg, p1[good1, 2], 1.0 / sig_w[good1] ** 2, deg=deg)
        kap_all = np.interp(s_det, sg[o], kap[o])
        lw_all = np.interp(s_det, sg[o], lwt[o])

    # ---- pass 2: windows re-centred on the pass-1 positions, κ and w fixed to their trends
    s_c = np.where(good1, p1[:, 0], s_det)
    S, T, Z, W, frac = gather(s_c, hw)
    scale = np.maximum(np.abs(Z).max(1, initial=0.0), 1e-30)[:, None]
    Zn = Z / scale
    p0 = start(S, Zn, W, sign, s_c)
    p0[good1, :6] = p1[good1, :6]
    # (a start only: the shading slope refers to the old window centre)
    p0[:, 2] = lw_all
    p0[:, 6] = kap_all
    s_prev, s_next = _neighbours(s_c, sign)
    p2, cov2, rss2, _dof2, ok2 = _fit_batch(p0, S, T, Zn, W, s_c, hw, foot, s_prev, s_next,
                                            free=(0, 1, 3, 4, 5), mult=mult)
    s0 = p2[:, 0]
    sig = np.sqrt(np.abs(cov2[:, 0, 0]))
    wfit = np.exp(p2[:, 2])
    a_, b_ = p2[:, 3] * scale[:, 0], p2[:, 4] * scale[:, 0]
    lv_lo, lv_hi = a_ - np.abs(b_), a_ + np.abs(b_)
    n_obs = (W > 0).sum(1)
    rms_rel = np.sqrt(rss2 / np.maximum(n_obs, 1)) / np.maximum(np.abs(p2[:, 4]), 1e-30) / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        contrast = (lv_hi - lv_lo) / (lv_hi + lv_lo)

    reasons = np.full(s0.size, "", dtype=object)
    s_det_now = s_c

    def flag(mask, why):
        m = mask & (reasons == "")
        reasons[m] = why

    flag(~ok2, "fit failed")
    flag(frac < 0.8, "window mostly invalid (saturated or masked)")
    flag(n_obs < 10, "too few pixels")
    flag(np.abs(s0 - s_c) > 0.5 * hw, "fit left its window")
    flag((s0 < s_lo) | (s0 > s_hi), "outside the usable range")
    flag(np.sign(b_) != sign, "polarity flipped")
    flag(~((wfit > 0.05) & (wfit < 0.8 * hw)), "implausible blur")
    flag(~(np.isfinite(sig) & (sig < _MAX_SIGMA_PX)), "uncertain")
    flag(~(contrast > 0.05), "low contrast")
    # levels consistent with the tape's black and white around it
    cand = reasons == ""
    if cand.sum() >= 5:
        # dark/bright does not change with the lens's falloff; the bright level does, slowly
        # (the dark level alone is too noisy to judge: it is near zero)
        idx = np.nonzero(cand)[0]
        half = 4
        q_db = lv_lo[idx] / np.maximum(lv_hi[idx], 1e-30)
        lh = np.log(np.maximum(lv_hi[idx], 1e-30))
        off = np.zeros(s0.size, bool)
        dq = q_db - _running_median(q_db, half)
        dl = lh - _running_line(s0[idx], lh, half)
        tol_q = max(_RATIO_TOL, 5 * 1.4826 * float(np.median(np.abs(dq))))
        tol_l = max(_LEVEL_TOL_LOG, 5 * 1.4826 * float(np.median(np.abs(dl))))
        off[idx] = (np.abs(dq) > tol_q) | (np.abs(dl) > tol_l)
        flag(off, "levels unlike the tape's squares (occluded?)")
        # a tape edge fits about as well as its neighbours; a boundary of some other object
        # next to a square (a board, a cable) fits the step model far worse
        cand = reasons == ""
        idx = np.nonzero(cand)[0]
        if idx.size >= 5:
            sig_tr = _running_median(sig[idx], 4)
            bad = np.zeros(s0.size, bool)
            bad[idx] = sig[idx] > _SIGMA_RATIO * sig_tr
            flag(bad, "fits far worse than its neighbours")
    keep = reasons == ""
    for v, why in zip(s0[~keep], reasons[~keep], strict=True):
        rejected_s.append(float(v))
        rejected_why.append(str(why))
    if keep.sum() < _MIN_EDGES:
        raise TapeNotFound(image, f"only {int(keep.sum())} edges could be measured")
    order = np.argsort(s0[keep])
    sel = np.nonzero(keep)[0][order]
    s_out = s0[sel]
    # k hint: gaps in units of the local spacing
    gaps = np.diff(s_out)
    loc = np.array([np.median(gaps[max(0, i - 3): i + 4]) for i in range(gaps.size)])
    steps = np.maximum(1, np.round(gaps / np.maximum(loc, 1e-9))).astype(int)
    k_hint = np.concatenate([[0], np.cumsum(steps)])
    return EdgeSet(
        image=image, channel=channel, origin_x_px=float(ox), origin_y_px=float(oy),
        roll_rad=float(roll), s_px=s_out, sigma_px=sig[sel],
        polarity=np.sign(b_[sel]).astype(int), contrast=contrast[sel], width_px=wfit[sel],
        kappa_per_px=kap_all[sel], level_dark=lv_lo[sel], level_bright=lv_hi[sel],
        rms_residual=rms_rel[sel], n_pixels=n_obs[sel].astype(int), k_hint=k_hint,
        rejected_s_px=np.asarray(rejected_s), rejected_reason=tuple(rejected_why),
        tape_halfheight_px=float(geometry.tape_halfheight_px))
