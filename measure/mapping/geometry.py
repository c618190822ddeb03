"""Image geometry of a checker-tape picture: image circle, tape line (roll), tape height and
the usable range along the line.

Everything is returned in **sensor pixels** of the frame as stored (docs/conventions.md):
pixel (0, 0) is the centre of the top-left pixel, x right, y down; ``roll_rad`` is the
angle of the tape line from +x toward +y. The input is a plane with the fields of
``measure.ingest.Plane`` (``data`` (H, W), ``valid`` (H, W) bool or None, ``x0_px``,
``y0_px``, ``step_px``): plane pixel (i, j) sits at sensor point (x0 + step·j, y0 + step·i).
The data should be linear (raw, or codes through the response curve); NaN or
``valid == False`` marks unusable pixels. Only the circle finder also works on codes.

Method
------
*Image circle* (:func:`find_image_circle`): the picture outside the field stop is dark.
From a provisional centre, rays are walked inward from the frame's border; the first
place where the smoothed image rises above a level between the dark surround and the
picture is a rim point (located to a fraction of a pixel by linear interpolation). Rays
that start bright hit the frame, not the rim (the circle is *cut* there). A circle is
fitted to the rim points by geometric least squares with iterative rejection of outliers
(dark objects just inside the rim), twice, from the refined centre.

*Tape line*: the tape is a band of alternating squares whose edges cross the line
perpendicularly. On a block-averaged log image, the gradient component along a candidate
line direction (where it dominates the component across it) is histogrammed against the
offset across the line, for rolls in ±12°: the tape is the angle and offset with the
tallest, narrowest band. It is refined at full resolution on a strip resampled along the
line: in chunks along the line the band of along-line gradient energy is located by its
two half-maximum crossings; a straight line fitted robustly through the chunk centres on
both sides of the centre gives the roll and offset (twice). The band's half-width is the
tape's half-height (per chunk: it changes along the line with the mapping).
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from measure.errors import TapeNotFound

__all__ = [
    "ImageGeometry",
    "find_geometry",
    "find_image_circle",
    "line_frame_coords",
    "plane_arrays",
]

_MAX_ROLL_DEG = 12.0        # coarse search range for the tape line's roll (brief: up to ±10°)
_N_RAYS = 360               # rays for the image-circle rim
_RIM_MARGIN_PX = 4.0        # usable range stops this far (plus 3 plane pixels) inside the rim
_FRAME_MARGIN_PX = 2.0      # ... and this far (plus 2 plane pixels) inside the frame
_N_CHUNKS = 32              # chunks along the line for the mid-line refinement


@dataclass(frozen=True)
class ImageGeometry:
    """Where the image circle and the checker tape are, in sensor pixels.

    Attributes
    ----------
    centre_x_px, centre_y_px : float
        Image-circle centre (NaN where no circle shows).
    circle_radius_px : float
        Image-circle radius (NaN where no circle shows).
    circle_cut : bool
        True if the frame cuts the circle (e.g. top and bottom on an APS sensor).
    roll_rad : float
        Angle of the tape mid-line from +x toward +y.
    line_x_px, line_y_px : float
        A point on the tape mid-line near the image centre (the foot of the perpendicular
        from the circle centre, or from the frame centre where no circle shows). This is
        the origin of the along-line coordinate s.
    tape_halfheight_px : float
        Half the tape's height across the line near the centre.
    s_min_px, s_max_px : float
        Usable range of s (signed, along (cos roll, sin roll) from the line point): inside
        the field stop and the frame, with a margin so no false edge is taken there.
    halfheight_s_px, halfheight_px : ndarray, shape (M,)
        The tape's half-height measured in chunks along the line (chunk centres s and the
        half-height there), for the edge finder's row range.
    width_px, height_px : int
        The frame size, sensor pixels.
    midline_rms_px : float
        Rms scatter of the chunk mid-line offsets about the fitted straight line.
    """

    centre_x_px: float
    centre_y_px: float
    circle_radius_px: float
    circle_cut: bool
    roll_rad: float
    line_x_px: float
    line_y_px: float
    tape_halfheight_px: float
    s_min_px: float
    s_max_px: float
    halfheight_s_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    halfheight_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    width_px: int = 0
    height_px: int = 0
    midline_rms_px: float = float("nan")

    def halfheight_at(self, s_px) -> np.ndarray:
        """The tape's half-height (sensor px) at along-line positions ``s_px``."""
        s = np.asarray(s_px, dtype=float)
        if self.halfheight_s_px.size < 2:
            return np.full(s.shape, self.tape_halfheight_px)
        return np.interp(s, self.halfheight_s_px, self.halfheight_px)


# --------------------------------------------------------------------------------------
# plane helpers


def plane_arrays(plane) -> tuple[np.ndarray, np.ndarray]:
    """``(data, valid)`` of a plane as float32 (H, W) with invalid pixels set to NaN, and the
    bool validity mask (finite and ``plane.valid``)."""
    data = np.asarray(plane.data, dtype=np.float32)
    if data.ndim != 2:
        raise TapeNotFound("plane", f"plane data must be 2-D, got shape {data.shape}")
    valid = np.isfinite(data)
    if plane.valid is not None:
        valid &= np.asarray(plane.valid, dtype=bool)
    if not valid.all():
        data = np.where(valid, data, np.float32(np.nan))
    return data, valid


def line_frame_coords(x_px, y_px, origin_x_px: float, origin_y_px: float, roll_rad: float):
    """Along-line s and across-line t (sensor px) of points, for a line through the origin at
    angle ``roll_rad``: s along (cos ρ, sin ρ), t along (−sin ρ, cos ρ)."""
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    dx = np.asarray(x_px, dtype=float) - origin_x_px
    dy = np.asarray(y_px, dtype=float) - origin_y_px
    return c * dx + s * dy, -s * dx + c * dy


def _block_mean(a: np.ndarray, q: int) -> np.ndarray:
    """Block average by an integer factor, NaN-aware (NaN where a block has no valid pixel)."""
    if q <= 1:
        return a
    h, w = (a.shape[0] // q) * q, (a.shape[1] // q) * q
    b = a[:h, :w].reshape(h // q, q, w // q, q)
    ok = np.isfinite(b)
    num = np.where(ok, b, 0).sum(axis=(1, 3), dtype=np.float64)
    cnt = ok.sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (num / cnt).astype(np.float32)


# --------------------------------------------------------------------------------------
# image circle


def _fit_circle(x: np.ndarray, y: np.ndarray, *, n_iter: int = 8):
    """Robust geometric circle fit: Kåsa start, Gauss–Newton, reject > 3 MAD.

    Returns ``(cx, cy, r, inliers, rms)``.
    """
    use = np.ones(x.size, dtype=bool)
    cx = cy = r = np.nan
    if x.size >= 12:
        # RANSAC start: circumcircles of random triples, the one with most points near it
        rng = np.random.default_rng(0)
        tri = rng.integers(0, x.size, size=(300, 3))
        ax, ay = x[tri[:, 0]], y[tri[:, 0]]
        bx, by = x[tri[:, 1]], y[tri[:, 1]]
        qx, qy = x[tri[:, 2]], y[tri[:, 2]]
        d = 2 * (ax * (by - qy) + bx * (qy - ay) + qx * (ay - by))
        okd = np.abs(d) > 1e-9
        a2, b2, q2 = ax * ax + ay * ay, bx * bx + by * by, qx * qx + qy * qy
        with np.errstate(divide="ignore", invalid="ignore"):
            ux = (a2 * (by - qy) + b2 * (qy - ay) + q2 * (ay - by)) / d
            uy = (a2 * (qx - bx) + b2 * (ax - qx) + q2 * (bx - ax)) / d
        ur = np.hypot(ax - ux, ay - uy)
        # a rim's centre lies among its points, its radius below their spread
        span = max(np.ptp(x), np.ptp(y))
        okd &= np.isfinite(ur) & (ur < span) & (ux > x.min()) & (ux < x.max()) & \
            (uy > y.min()) & (uy < y.max())
        if okd.any():
            ux, uy, ur = ux[okd], uy[okd], ur[okd]
            dist = np.abs(np.hypot(x[None, :] - ux[:, None], y[None, :] - uy[:, None])
                          - ur[:, None])
            tol = np.maximum(1.5, 0.004 * ur)[:, None]
            k = int(np.argmax((dist < tol).sum(axis=1)))
            cx, cy, r = float(ux[k]), float(uy[k]), float(ur[k])
            use = dist[k] < 3 * tol[k, 0]
    for _ in range(n_iter):
        if use.sum() < 8:
            return np.nan, np.nan, np.nan, use, np.inf
        xu, yu = x[use], y[use]
        if not np.isfinite(cx):
            a = np.column_stack([xu, yu, np.ones(xu.size)])
            sol = np.linalg.lstsq(a, xu * xu + yu * yu, rcond=None)[0]
            cx, cy = sol[0] / 2, sol[1] / 2
            r = np.sqrt(max(sol[2] + cx * cx + cy * cy, 1e-9))
        for _gn in range(6):
            dx, dy = xu - cx, yu - cy
            d = np.hypot(dx, dy)
            d = np.where(d > 0, d, 1e-9)
            res = d - r
            jac = np.column_stack([-dx / d, -dy / d, -np.ones(d.size)])
            step = np.linalg.lstsq(jac, -res, rcond=None)[0]
            cx, cy, r = cx + step[0], cy + step[1], r + step[2]
            if np.abs(step).max() < 1e-6:
                break
        res_all = np.hypot(x - cx, y - cy) - r
        mad = 1.4826 * np.median(np.abs(res_all[use] - np.median(res_all[use])))
        new = np.abs(res_all) < max(3.0 * mad, 1.0 + 0.004 * r)
        if np.array_equal(new, use) or new.sum() < 8:
            break
        use = new
    rms = float(np.sqrt(np.mean((np.hypot(x[use] - cx, y[use] - cy) - r) ** 2)))
    return float(cx), float(cy), float(abs(r)), use, rms


def _rim_points(img: np.ndarray, level: float, cx: float, cy: float):
    """Rim crossings (plane px, x = col, y = row) on rays walked inward from the frame.

    Returns ``x, y, ray_hits_frame (bool per ray), angles``.
    """
    h, w = img.shape
    ang = np.linspace(0, 2 * np.pi, _N_RAYS, endpoint=False)
    ca, sa = np.cos(ang), np.sin(ang)
    # distance from (cx, cy) to the frame border along each ray
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(ca > 0, (w - 1 - cx) / ca, np.where(ca < 0, -cx / ca, np.inf))
        ty = np.where(sa > 0, (h - 1 - cy) / sa, np.where(sa < 0, -cy / sa, np.inf))
    tmax = np.minimum(tx, ty)
    n = int(np.ceil(np.nanmax(tmax))) + 1
    rr = np.arange(n, dtype=float)[None, :]            # shape (1, n), step 1 plane px
    # walk inward: distance tmax - rr
    dist = tmax[:, None] - rr
    xs = cx + dist * ca[:, None]
    ys = cy + dist * sa[:, None]
    inside = dist >= 0
    vals = ndimage.map_coordinates(np.nan_to_num(img, nan=0.0), [np.clip(ys, 0, h - 1),
                                   np.clip(xs, 0, w - 1)], order=1, mode="nearest")
    vals = np.where(inside, vals, -np.inf)
    bright = vals > level
    # require three consecutive bright samples (noise, hot pixels)
    run = bright.copy()
    run[:, :-2] &= bright[:, 1:-1] & bright[:, 2:]
    run[:, -2:] = False
    first = np.argmax(run, axis=1)
    found = run[np.arange(_N_RAYS), first]
    hits_frame = found & (first == 0)
    px, py, ok = [], [], []
    for k in range(_N_RAYS):
        i = first[k]
        if not found[k] or i == 0:
            ok.append(False)
            px.append(np.nan)
            py.append(np.nan)
            continue
        v0, v1 = vals[k, i - 1], vals[k, i]
        frac = (level - v0) / (v1 - v0) if v1 != v0 else 0.5
        frac = min(max(frac, 0.0), 1.0)
        d = dist[k, i - 1] - frac
        px.append(cx + d * ca[k])
        py.append(cy + d * sa[k])
        ok.append(True)
    ok = np.array(ok)
    return np.array(px)[ok], np.array(py)[ok], hits_frame, ang


def _refine_rim(data: np.ndarray, cx: float, cy: float, r: float, *, half: float):
    """Rim points at full resolution: on rays through (cx, cy), where the profile across
    r ± half crosses the mean of its outer and inner levels. Returns ``(x, y)`` or None."""
    h, w = data.shape
    ang = np.linspace(0, 2 * np.pi, _N_RAYS, endpoint=False)
    d = r + np.arange(-half, half + 1e-9, 0.5)            # shape (n,)
    xs = cx + d[None, :] * np.cos(ang)[:, None]
    ys = cy + d[None, :] * np.sin(ang)[:, None]
    inside = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
    full = inside.all(axis=1)
    if full.sum() < 0.15 * _N_RAYS:
        return None
    xs, ys, ang = xs[full], ys[full], ang[full]
    v = ndimage.map_coordinates(data, [ys, xs], order=1, mode="nearest")
    v = ndimage.uniform_filter1d(v, 3, axis=1)
    k = max(3, v.shape[1] // 8)
    lo = np.median(v[:, -k:], axis=1)                    # outside (dark)
    hi = np.median(v[:, :k], axis=1)                     # inside (bright)
    mid = 0.5 * (lo + hi)
    above = v > mid[:, None]
    # last bright sample walking outward from the inside
    px, py = [], []
    for n in range(v.shape[0]):
        if not hi[n] > lo[n]:
            continue
        idx = np.nonzero(above[n])[0]
        if idx.size == 0 or idx[-1] >= v.shape[1] - 1:
            continue
        i = idx[-1]
        v0, v1 = v[n, i], v[n, i + 1]
        frac = (v0 - mid[n]) / (v0 - v1) if v0 != v1 else 0.5
        dd = d[i] + 0.5 * frac
        px.append(cx + dd * np.cos(ang[n]))
        py.append(cy + dd * np.sin(ang[n]))
    if len(px) < 0.15 * _N_RAYS:
        return None
    return np.array(px), np.array(py)


def find_image_circle(plane, *, image: str = "") -> tuple[float, float, float, bool]:
    """The image circle (the field stop's image) of a fisheye picture.

    Parameters
    ----------
    plane : Plane
        Any plane (linear or codes): the circle only needs a dark surround.
    image : str, optional
        Name for messages (unused unless the plane is malformed).

    Returns
    -------
    cx_px, cy_px, radius_px : float
        Circle centre and radius, sensor pixels; all NaN where no circle shows (the picture
        fills the frame, or there is no picture).
    cut : bool
        True where the frame cuts the circle (some rays leave the frame while still bright).

    Examples
    --------
    >>> from types import SimpleNamespace
    >>> yy, xx = np.mgrid[0:200, 0:300]
    >>> img = (np.hypot(xx - 151.3, yy - 98.6) < 80).astype(np.float32)
    >>> cx, cy, r, cut = find_image_circle(SimpleNamespace(data=img, valid=None, x0_px=0.0,
    ...                                    y0_px=0.0, step_px=1.0))
    >>> round(cx, 1), round(cy, 1), round(r), cut
    (151.3, 98.6, 80, False)
    """
    data, valid = plane_arrays(plane)
    return _find_circle(data, valid, plane)


def _find_circle(data, valid, plane, small=None, q=None):
    h, w = data.shape
    nan = float("nan")
    if valid.sum() < 0.05 * data.size or h < 16 or w < 16:
        return nan, nan, nan, False
    if small is None:
        q = max(1, round(max(h, w) / 500))
        small = _block_mean(data, q)
    small = ndimage.gaussian_filter(np.nan_to_num(small, nan=0.0), 1.0)
    hs, ws = small.shape
    vals = small[np.isfinite(small)]
    dark = float(np.percentile(vals, 2))
    centre = small[hs // 3: 2 * hs // 3, ws // 3: 2 * ws // 3]
    bright = float(np.median(centre))
    if not bright > dark:
        return nan, nan, nan, False
    pool = vals[vals <= np.percentile(vals, 10)]
    noise = 1.4826 * float(np.median(np.abs(pool - np.median(pool)))) + 1e-12
    level = dark + min(max(0.12 * (bright - dark), 6 * noise), 0.3 * (bright - dark))
    if level >= bright:
        return nan, nan, nan, False
    # provisional centre: centroid of the bright region
    yy, xx = np.nonzero(small > level)
    if xx.size < 0.02 * small.size:
        return nan, nan, nan, False
    cx, cy = float(xx.mean()), float(yy.mean())
    r = nan
    cut = False
    for _ in range(3):
        rx, ry, hits, _ang = _rim_points(small, level, cx, cy)
        if rx.size < 0.15 * _N_RAYS:
            return nan, nan, nan, False
        ncx, ncy, r, inl, rms = _fit_circle(rx, ry)
        if not np.isfinite(r) or inl.sum() < 0.15 * _N_RAYS or rms > 0.02 * r + 2:
            return nan, nan, nan, False
        if not (0 <= ncx <= ws - 1 and 0 <= ncy <= hs - 1 and r < np.hypot(hs, ws)):
            return nan, nan, nan, False
        moved = np.hypot(ncx - cx, ncy - cy)
        cx, cy = ncx, ncy
        cut = bool(hits.any())
        if moved < 0.05:
            break
    # the fit was on the block-averaged image: block (I, J) is centred on plane pixel
    # (q·I + (q−1)/2, q·J + (q−1)/2)
    off = (q - 1) / 2.0
    cxp, cyp, rp = cx * q + off, cy * q + off, r * q
    # refine at full resolution: mid-level crossing of the local rim step on each ray
    ref = _refine_rim(np.nan_to_num(data, nan=0.0), cxp, cyp, rp, half=3 * q + 6)
    if ref is not None:
        fx, fy, fr, inl, _rms = _fit_circle(*ref)
        if np.isfinite(fr) and inl.sum() >= 0.15 * _N_RAYS and abs(fr - rp) < 3 * q + 3:
            cxp, cyp, rp = fx, fy, fr
    # a circle larger than its frame in every direction is not an image circle
    if rp > 2 * np.hypot(h, w):
        return nan, nan, nan, False
    cut = cut or (cxp - rp < -0.5) or (cxp + rp > w - 0.5) or (cyp - rp < -0.5) or \
        (cyp + rp > h - 0.5)
    st = float(plane.step_px)
    return (float(plane.x0_px + st * cxp), float(plane.y0_px + st * cyp), float(st * rp),
            bool(cut))


# --------------------------------------------------------------------------------------
# tape line


def _log_image(data: np.ndarray) -> np.ndarray:
    """log of a linear image, floored at 1 % of its bright level; NaN stays NaN."""
    vals = data[np.isfinite(data)][::7]
    hi = float(np.percentile(vals, 95)) if vals.size else 1.0
    eps = max(0.01 * hi, 1e-6) if hi > 0 else 1e-6
    with np.errstate(invalid="ignore"):
        return np.log(np.maximum(data, 0) + eps)


def _coarse_line(small: np.ndarray, valid_s: np.ndarray, cx: float, cy: float,
                 search_halfwidth: float):
    """Coarse (roll, offset) of the tape line on a block-averaged log image.

    Returns ``(roll_rad, t0, score)``; ``t0`` is the offset of the line from (cx, cy)
    (block pixels) along (−sin ρ, cos ρ).
    """
    lg = np.nan_to_num(small, nan=0.0)
    gy, gx = np.gradient(lg)
    bad = ~ndimage.binary_erosion(valid_s, iterations=2, border_value=0)
    gx[bad] = 0
    gy[bad] = 0
    mag = np.hypot(gx, gy)
    thr = np.percentile(mag[valid_s], 80) if valid_s.any() else 0
    sel = mag > max(thr, 1e-6)
    yy, xx = np.nonzero(sel)
    gxs, gys = gx[sel], gy[sel]
    dx, dy = xx - cx, yy - cy
    nb = int(2 * search_halfwidth) + 1
    best = (0.0, 0.0, -np.inf)

    def score_at(rho):
        c, s = np.cos(rho), np.sin(rho)
        gs = np.abs(gxs * c + gys * s)
        gt = np.abs(-gxs * s + gys * c)
        wgt = np.maximum(gs - 2 * gt, 0)
        t = -dx * s + dy * c
        ib = np.round(t + search_halfwidth).astype(int)
        ok = (ib >= 0) & (ib < nb)
        hist = np.bincount(ib[ok], weights=wgt[ok], minlength=nb)
        hist = ndimage.gaussian_filter1d(hist, 0.7)
        k = int(np.argmax(hist))
        base = np.median(hist)
        return float(hist[k] - base), k - search_halfwidth, hist, base

    hist_best = None
    for rho in np.deg2rad(np.arange(-_MAX_ROLL_DEG, _MAX_ROLL_DEG + 1e-9, 0.5)):
        sc, t0, hist, base = score_at(rho)
        if sc > best[2]:
            best, hist_best = (rho, t0, sc), (hist, base)
    rho0 = best[0]
    for rho in rho0 + np.deg2rad(np.arange(-0.5, 0.5001, 0.1)):
        sc, t0, hist, base = score_at(rho)
        if sc > best[2]:
            best, hist_best = (rho, t0, sc), (hist, base)
    # the band's half-width at half maximum (block px)
    halfw = 1.0
    if hist_best is not None:
        hist, base = hist_best
        k = round(best[1] + search_halfwidth)
        half = base + 0.5 * (hist[k] - base)
        a = b = k
        while a > 0 and hist[a - 1] > half:
            a -= 1
        while b < hist.size - 1 and hist[b + 1] > half:
            b += 1
        halfw = 0.5 * (b - a + 1)
    return best[0], best[1], best[2], halfw


def _strip(data_f: np.ndarray, ok_f: np.ndarray, plane, ox, oy, roll, s, t):
    """Resample the plane on the line frame: values shape (len(t), len(s)), NaN where any
    interpolation neighbour is invalid. ``s, t`` in sensor px from origin (ox, oy)."""
    ss, tt = np.meshgrid(s, t)
    return resample_line_frame(data_f, ok_f, plane, ox, oy, roll, ss, tt)


def resample_line_frame(data_f: np.ndarray, ok_f, plane, ox, oy, roll, ss, tt) -> np.ndarray:
    """Bilinear values of the plane at line-frame points (s along the line, t across it,
    sensor px from the origin (ox, oy)); any shape of ``ss``/``tt``; NaN outside the plane
    or where an interpolation neighbour is invalid (``ok_f`` < 1)."""
    c, sn = np.cos(roll), np.sin(roll)
    x = ox + c * ss - sn * tt
    y = oy + sn * ss + c * tt
    j = (x - plane.x0_px) / plane.step_px
    i = (y - plane.y0_px) / plane.step_px
    h, w = data_f.shape
    out_of = (i < 0) | (i > h - 1) | (j < 0) | (j > w - 1)
    v = ndimage.map_coordinates(data_f, [i, j], order=1, mode="nearest")
    if ok_f is not None:
        m = ndimage.map_coordinates(ok_f, [i, j], order=1, mode="nearest")
        out_of |= m < 0.999
    v[out_of] = np.nan
    return v


def _band_edges(p: np.ndarray, t: np.ndarray, t_guess: float):
    """Half-level crossings of a band profile p(t) around the peak nearest ``t_guess``.

    Each side's crossing is at the mean of the band's plateau and that side's own outside
    level (the room above the tape has texture, the table below it has none: a common
    threshold would shift the mid-line). Returns ``(t_lo, t_hi, height)`` or None."""
    if not np.isfinite(p).sum() > 5:
        return None
    q = np.nan_to_num(p, nan=0.0)
    base = np.percentile(q, 10)
    q = q - base
    k0 = int(np.argmin(np.abs(t - t_guess)))
    lo, hi = max(0, k0 - 6), min(len(q), k0 + 7)
    k = lo + int(np.argmax(q[lo:hi]))
    peak = q[k]
    if peak <= 0:
        return None

    def walk(level_lo, level_hi):
        a = k
        while a > 0 and q[a - 1] > level_lo:
            a -= 1
        b = k
        while b < len(q) - 1 and q[b + 1] > level_hi:
            b += 1
        return a, b

    levl = levh = 0.5 * peak
    a, b = walk(levl, levh)
    if a == 0 or b == len(q) - 1:
        return None
    for _ in range(2):
        width = b - a + 1
        plateau = float(np.median(q[a + width // 4: b - width // 4 + 1]))
        gap = max(3, width // 2)
        out_lo = q[max(0, a - gap - width): max(0, a - gap)]
        out_hi = q[b + gap + 1: b + gap + 1 + width]
        cand_l = 0.5 * (plateau + (float(np.median(out_lo)) if out_lo.size else 0.0))
        cand_h = 0.5 * (plateau + (float(np.median(out_hi)) if out_hi.size else 0.0))
        if not (plateau > cand_l and plateau > cand_h):
            break
        a2, b2 = walk(cand_l, cand_h)
        if a2 == 0 or b2 == len(q) - 1:
            break
        a, b, levl, levh = a2, b2, cand_l, cand_h
    # linear interpolation of the crossings
    t_lo = t[a - 1] + (levl - q[a - 1]) / (q[a] - q[a - 1]) * (t[a] - t[a - 1])
    t_hi = t[b] + (levh - q[b]) / (q[b + 1] - q[b]) * (t[b + 1] - t[b])
    return float(t_lo), float(t_hi), float(peak)


def _line_range(ox, oy, roll, *, width_px, height_px, circle, margin_rim, margin_frame):
    """[s_min, s_max] of the line inside the frame (and the circle, where it shows)."""
    c, s = np.cos(roll), np.sin(roll)
    lo, hi = -np.inf, np.inf
    for p0, d, a, b in ((ox, c, -0.5 + margin_frame, width_px - 0.5 - margin_frame),
                        (oy, s, -0.5 + margin_frame, height_px - 0.5 - margin_frame)):
        if abs(d) < 1e-12:
            continue
        t1, t2 = (a - p0) / d, (b - p0) / d
        lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
    cx, cy, r = circle
    if np.isfinite(r):
        # |o + s·u − c|² = (r − m)²
        dx, dy = ox - cx, oy - cy
        bq = dx * c + dy * s
        cq = dx * dx + dy * dy - (r - margin_rim) ** 2
        disc = bq * bq - cq
        if disc > 0:
            lo = max(lo, -bq - np.sqrt(disc))
            hi = min(hi, -bq + np.sqrt(disc))
    return float(lo), float(hi)


def find_geometry(plane, *, width_px: int, height_px: int,
                  image: str = "mapping/m00.jpg") -> ImageGeometry:
    """Image circle, tape line, tape height and the usable range along the line.

    Parameters
    ----------
    plane : Plane
        A linear plane (``data`` (H, W) float, ``valid`` or None, ``x0_px``, ``y0_px``,
        ``step_px``); NaN or invalid where unusable.
    width_px, height_px : int
        The frame's size in sensor pixels.
    image : str
        The image's name for messages (as the manifest writes it).

    Returns
    -------
    ImageGeometry

    Raises
    ------
    TapeNotFound
        The plane is blank or shows no band of alternating squares through the centre.
    """
    data, valid = plane_arrays(plane)
    h, w = data.shape
    step = float(plane.step_px)
    if valid.sum() < 0.05 * data.size:
        raise TapeNotFound(image, "no valid pixels")
    q = max(1, round(max(h, w) / 500))
    small_lin = _block_mean(data, q)
    vals = small_lin[np.isfinite(small_lin)]
    spread = float(np.percentile(vals, 99) - np.percentile(vals, 1)) if vals.size else 0.0
    if not spread > 1e-6 * max(1e-30, float(np.abs(vals).max(initial=0.0))):
        raise TapeNotFound(image, "the picture is blank")

    cx, cy, radius_px, cut = _find_circle(data, valid, plane, small_lin, q)
    have_circle = np.isfinite(radius_px)
    # plane coordinates of the reference centre
    if have_circle:
        ccx, ccy = cx, cy
    else:
        ccx, ccy = (width_px - 1) / 2.0, (height_px - 1) / 2.0
    rc_j, rc_i = (ccx - plane.x0_px) / step, (ccy - plane.y0_px) / step

    # ---- coarse search on a block-averaged log image (~500 px across)
    small = _log_image(small_lin)
    valid_s = np.isfinite(small)
    if have_circle:
        yy, xx = np.mgrid[0:small.shape[0], 0:small.shape[1]]
        rr = np.hypot(xx * q + (q - 1) / 2 - rc_j, yy * q + (q - 1) / 2 - rc_i)
        valid_s &= rr < 0.96 * radius_px / step
    scx, scy = (rc_j - (q - 1) / 2) / q, (rc_i - (q - 1) / 2) / q
    search = 0.2 * min(small.shape) + 4
    roll, t0_s, score, halfw_s = _coarse_line(small, valid_s, scx, scy, search)
    if not np.isfinite(score) or score <= 0:
        raise TapeNotFound(image, "no band of alternating squares")
    t0 = t0_s * q * step                           # sensor px across the line from the centre
    ox, oy = ccx - np.sin(roll) * t0, ccy + np.cos(roll) * t0

    # ---- refine on strips at full resolution
    all_valid = bool(valid.all())
    data_f = data if all_valid else np.nan_to_num(data, nan=0.0)
    ok_f = None if all_valid else valid.astype(np.float32)
    circle = (cx, cy, radius_px)
    m_rim = _RIM_MARGIN_PX + 3 * step
    m_frame = _FRAME_MARGIN_PX + 2 * step
    hh = None
    chunk_s = chunk_h = np.zeros(0)
    rms = np.nan
    for _it in range(3):
        s_lo, s_hi = _line_range(ox, oy, roll, width_px=width_px, height_px=height_px,
                                 circle=circle, margin_rim=m_rim, margin_frame=m_frame)
        if not s_hi - s_lo > 20 * step:
            raise TapeNotFound(image, "the tape line does not cross the picture")
        t_half = max(3.0 * hh, 12 * step) if hh else 3.0 * (halfw_s + 1.5) * q * step
        t_half = min(t_half, 0.25 * min(width_px, height_px))
        dt = 0.5 * step if hh is None or hh > 4 * step else 0.25 * step
        t = np.arange(-t_half, t_half + 1e-9, dt)
        s = np.arange(s_lo, s_hi, step)
        v = _strip(data_f, ok_f, plane, ox, oy, roll, s, t)
        lv = _log_image(v)
        e = np.abs(np.diff(lv, axis=1))              # along-line gradient, shape (nt, ns−1)
        e = np.where(np.isfinite(e), e, np.nan)
        sm = 0.5 * (s[1:] + s[:-1])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN rows → NaN
            whole = np.nanmean(e, axis=1)
        be = _band_edges(whole, t, 0.0)
        if be is None:
            raise TapeNotFound(image, "no band of alternating squares")
        hh = 0.5 * (be[1] - be[0])
        tc0 = 0.5 * (be[0] + be[1])
        if hh < 0.7 * step:
            raise TapeNotFound(image, "no band of alternating squares")
        # chunks along the line
        edges = np.linspace(sm[0], sm[-1], _N_CHUNKS + 1)
        cs, ct, ch, cw = [], [], [], []
        for a, b in itertools.pairwise(edges):
            sel = (sm >= a) & (sm < b)
            if sel.sum() < 4:
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                p = np.nanmean(e[:, sel], axis=1)
            r = _band_edges(p, t, tc0)
            if r is None:
                continue
            lo_, hi_, pk = r
            hw = 0.5 * (hi_ - lo_)
            if not 0.4 * hh < hw < 2.5 * hh:
                continue
            cs.append(0.5 * (a + b))
            ct.append(0.5 * (lo_ + hi_))
            ch.append(hw)
            cw.append(pk)
        cs, ct, ch, cw = map(np.asarray, (cs, ct, ch, cw))
        if cs.size < 4:
            raise TapeNotFound(image, "the band of squares is too short")
        # robust straight line t = a + b s through chunk centres
        use = np.ones(cs.size, bool)
        for _k in range(5):
            sol = np.polyfit(cs[use], ct[use], 1, w=np.sqrt(cw[use]))
            res = ct - np.polyval(sol, cs)
            mad = 1.4826 * np.median(np.abs(res[use])) + 1e-3 * step
            new = np.abs(res) < 4 * mad
            if new.sum() < 4 or np.array_equal(new, use):
                break
            use = new
        b_sl, a_off = sol[0], sol[1]
        rms = float(np.sqrt(np.mean(res[use] ** 2)))
        # new line: offset a_off at s=0, slope b_sl
        ox, oy = ox - np.sin(roll) * a_off, oy + np.cos(roll) * a_off
        roll = roll + np.arctan(b_sl)
        # re-foot the origin at the perpendicular from the centre
        c_, s_ = np.cos(roll), np.sin(roll)
        along = (ccx - ox) * c_ + (ccy - oy) * s_
        ox, oy = ox + along * c_, oy + along * s_
        chunk_s, chunk_h = cs[use] - along, ch[use]
        if abs(a_off) < 0.01 * step and abs(b_sl) * (s_hi - s_lo) < 0.02 * step:
            break
    s_lo, s_hi = _line_range(ox, oy, roll, width_px=width_px, height_px=height_px,
                             circle=circle, margin_rim=m_rim, margin_frame=m_frame)
    order = np.argsort(chunk_s)
    chunk_s, chunk_h = chunk_s[order], chunk_h[order]
    near = np.argsort(np.abs(chunk_s))[: max(2, chunk_s.size // 4)]
    return ImageGeometry(
        centre_x_px=float(cx), centre_y_px=float(cy), circle_radius_px=float(radius_px),
        circle_cut=bool(cut), roll_rad=float(roll), line_x_px=float(ox), line_y_px=float(oy),
        tape_halfheight_px=float(np.median(chunk_h[near])), s_min_px=s_lo, s_max_px=s_hi,
        halfheight_s_px=chunk_s, halfheight_px=chunk_h, width_px=int(width_px),
        height_px=int(height_px), midline_rms_px=rms)
