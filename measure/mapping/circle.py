"""The image circle (the field stop's image) of a fisheye picture: :func:`find_image_circle`.

The picture outside the field stop is dark. On a block-averaged copy (~500 px across) a
level between the dark surround and the picture is set (:func:`rim_level`); from the bright
region's centroid, rays are walked inward from the frame's border and the first place the
smoothed image rises above the level is a rim point, located to a fraction of a pixel by
linear interpolation (:func:`rim_points`). Rays that start bright hit the frame, not the
rim (the circle is *cut* there). A circle is fitted to the rim points by geometric least
squares with a RANSAC start and iterative rejection of outliers (dark objects just inside
the rim; :func:`fit_circle`), three times from the refined centre (:func:`coarse_circle`).
Then, at full resolution, each ray's mid-level crossing of the local rim step gives the
final fit (:func:`refine_rim`).
"""

from __future__ import annotations

import numpy as np

from measure.mapping.planes import bilinear, block_mean, gaussian_filter, plane_arrays

__all__ = ["coarse_circle", "find_image_circle", "fit_circle", "refine_rim", "rim_level",
           "rim_points"]

N_RAYS = 360               # rays for the image-circle rim
_N_RAYS = N_RAYS


def fit_circle(x: np.ndarray, y: np.ndarray, *, n_iter: int = 8):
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


def rim_points(img: np.ndarray, level: float, cx: float, cy: float):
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
    vals = bilinear(np.nan_to_num(img, nan=0.0).astype(np.float32), ys, xs)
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


def refine_rim(data: np.ndarray, cx: float, cy: float, r: float, *, half: float):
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
    v = bilinear(data, ys, xs).astype(float)
    vp = np.pad(v, ((0, 0), (1, 1)), mode="edge")      # uniform_filter1d(v, 3), "reflect"
    v = (vp[:, :-2] + vp[:, 1:-1] + vp[:, 2:]) / 3.0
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
    return find_circle(data, valid, plane)



def rim_level(small: np.ndarray) -> float | None:
    """The level between the dark surround and the picture on a smoothed block image, or
    None where no dark surround shows (the picture fills the frame, or there is none)."""
    vals = small[np.isfinite(small)]
    dark = float(np.percentile(vals, 2))
    hs, ws = small.shape
    centre = small[hs // 3: 2 * hs // 3, ws // 3: 2 * ws // 3]
    bright = float(np.median(centre))
    if not bright > dark:
        return None
    pool = vals[vals <= np.percentile(vals, 10)]
    noise = 1.4826 * float(np.median(np.abs(pool - np.median(pool)))) + 1e-12
    level = dark + min(max(0.12 * (bright - dark), 6 * noise), 0.3 * (bright - dark))
    return None if level >= bright else level


def coarse_circle(small: np.ndarray, level: float):
    """The circle on the smoothed block image (block px): ``(cx, cy, r, cut)`` or None.

    From the bright region's centroid, rim points and a robust fit, three times from the
    refined centre (stops once the centre moves by < 0.05 block px)."""
    yy, xx = np.nonzero(small > level)
    if xx.size < 0.02 * small.size:
        return None
    hs, ws = small.shape
    cx, cy = float(xx.mean()), float(yy.mean())
    r = np.nan
    cut = False
    for _ in range(3):
        rx, ry, hits, _ang = rim_points(small, level, cx, cy)
        if rx.size < 0.15 * _N_RAYS:
            return None
        ncx, ncy, r, inl, rms = fit_circle(rx, ry)
        if not np.isfinite(r) or inl.sum() < 0.15 * _N_RAYS or rms > 0.02 * r + 2:
            return None
        if not (0 <= ncx <= ws - 1 and 0 <= ncy <= hs - 1 and r < np.hypot(hs, ws)):
            return None
        moved = np.hypot(ncx - cx, ncy - cy)
        cx, cy = ncx, ncy
        cut = bool(hits.any())
        if moved < 0.05:
            break
    return cx, cy, r, cut


def find_circle(data, valid, plane, small=None, q=None, data_f=None):
    """:func:`find_image_circle` on the plane's arrays (``small``: its block mean by ``q``,
    if already computed; ``data_f``: ``data`` with NaN as 0, if already made). Returns
    ``(cx_px, cy_px, radius_px, cut)``, sensor px."""
    h, w = data.shape
    nan = float("nan")
    if valid.sum() < 0.05 * data.size or h < 16 or w < 16:
        return nan, nan, nan, False
    if small is None:
        q = max(1, round(max(h, w) / 500))
        small = block_mean(data, q)
    small = gaussian_filter(np.nan_to_num(small, nan=0.0), 1.0)
    level = rim_level(small)
    found = None if level is None else coarse_circle(small, level)
    if found is None:
        return nan, nan, nan, False
    cx, cy, r, cut = found
    # the fit was on the block-averaged image: block (I, J) is centred on plane pixel
    # (q·I + (q−1)/2, q·J + (q−1)/2)
    off = (q - 1) / 2.0
    cxp, cyp, rp = cx * q + off, cy * q + off, r * q
    # refine at full resolution: mid-level crossing of the local rim step on each ray
    ref = refine_rim(np.nan_to_num(data, nan=0.0) if data_f is None else data_f, cxp, cyp, rp,
                     half=3 * q + 6)
    if ref is not None:
        fx, fy, fr, inl, _rms = fit_circle(*ref)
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
