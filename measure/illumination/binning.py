"""The wall pictures into binned samples, one picture at a time.

Each picture is read (a :class:`Plane`, or a zero-argument callable that returns one, so
that the caller's decoding happens here and the picture is released as soon as it is
binned), and reduced to

- its square blocks (``bin_px``): pixel sums, counts, dark/bad counts, the blocks'
  directions and largest radius, the picture's central level;
- the pixels of the *zone* near the field's edge (beyond ``r_keep``): their flat index,
  value and two flags (10 bytes a pixel), from which the thin polar bins are made once the
  field stop's edge is known from all pictures.

Two pictures are binned at a time (two threads; numpy releases the GIL). The first
picture is binned alone first: its own dark blocks give where the zone starts, and the
others keep their zone pixels from two blocks inside that. When every picture is in, the
pooled dark blocks give the zone's start as before (:func:`zone_radius`), the pooled radial
profile the field stop's edge (:func:`stop_margin_px`), and the polar bins are cut
``margin`` short of each sector's first dark pixel (:func:`zone_rows`).

The per-pixel work is a few whole-picture passes into scratch arrays reused from picture
to picture (:func:`_buffers`): the masked values (``fmax`` then the valid mask), block sums
(each block row of ``b`` pixels by one float32 BLAS product, the rows in float64; block
means within 5e-8 of a float64 sum), the good and dark masks and their block counts
(eight mask bytes a 64-bit word), one gather of the zone pixels. The polar bins share one
(sector, radius) order of the zone pixels, made once, so a picture's bins are differences
of running sums over each sector's pixels up to its cut. On the 28-image bench session
(18 wall pictures 2000×1312) a picture costs ~20 ms of CPU to bin (4.4 ms ``fmax``, 2.9 ms
the valid mask, 2.8 ms block sums, 3.5 ms counts, 3 ms the two compares, 2.8 ms the zone
gather: memory-bound passes on this box) and ~11 ms for its polar bins and rows; binning
in all 0.72 s single-threaded against 1.04 s before this round.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from measure.errors import IlluminationError
from measure.model import max_theta, radius, theta_from_radius

__all__ = ["EXTRA_MARGIN_PX", "Samples", "bin_pictures", "camera_theta", "stop_margin_px"]

EXTRA_MARGIN_PX = 1.0     # beyond the step-deficit margin: the first dark pixel is a pixel late
_PROFILE_BIN_PX = 0.25


@dataclass(frozen=True)
class Samples:
    """Binned pixels of all images (one row per kept block or polar bin)."""

    log_value: np.ndarray   # shape (N,)
    theta: np.ndarray       # field angle, rad
    psi: np.ndarray         # world azimuth, rad
    elev: np.ndarray        # elevation, rad
    left: np.ndarray        # bool: image left half (camera's left)
    image: np.ndarray       # int image index
    cluster: np.ndarray     # int cluster (image tile) index
    n_blocks: np.ndarray    # per image: rows kept, shape (n_images,)
    weight: np.ndarray      # base weight of each row (its pixels / a full block's)

    def subset(self, m: np.ndarray) -> Samples:
        """The rows where ``m`` holds (clusters renumbered)."""
        return Samples(self.log_value[m], self.theta[m], self.psi[m], self.elev[m],
                       self.left[m], self.image[m],
                       _renumbered(self.cluster[m]), self.n_blocks,
                       self.weight[m])

    def take(self, order: np.ndarray) -> Samples:
        """The rows in ``order`` (a permutation; clusters and images keep their ids)."""
        return Samples(self.log_value[order], self.theta[order], self.psi[order],
                       self.elev[order], self.left[order], self.image[order],
                       self.cluster[order], self.n_blocks, self.weight[order])

    def remap_images(self, used: np.ndarray) -> Samples:
        """Image indices renumbered 0 … len(used) − 1 over the images ``used``."""
        pos = np.full(int(self.image.max()) + 1 if self.image.size else 1, -1, dtype=np.int64)
        pos[used] = np.arange(used.size)
        return Samples(self.log_value, self.theta, self.psi, self.elev, self.left,
                       pos[self.image], self.cluster, self.n_blocks, self.weight)


def _renumbered(key: np.ndarray) -> np.ndarray:
    """Non-negative integer keys as 0 … n − 1 in key order (``np.unique``'s inverse,
    by one ``bincount`` instead of a sort)."""
    if key.size == 0:
        return key.astype(np.int64)
    present = np.bincount(key) > 0
    return (np.cumsum(present) - 1)[key]


def camera_theta(camera, r_px):
    """Field angle (rad) of an image radius (px); the branch's end beyond the largest radius."""
    th = theta_from_radius(r_px, camera.f_px, camera.alpha)
    return th if np.isfinite(th) else max_theta(camera.alpha)


def reach(theta: np.ndarray, min_samples: int) -> float:
    """The field angle beyond which fewer than ``min_samples`` samples lie (rad)."""
    if theta.size == 0:
        return 0.0
    k = min(max(int(min_samples), 1), theta.size)
    return float(np.partition(theta, theta.size - k)[theta.size - k])


# --------------------------------------------------------------------------- one picture


def _plane_parts(plane, k: int):
    try:
        data, valid = plane.data, plane.valid
        x0, y0, step = float(plane.x0_px), float(plane.y0_px), float(plane.step_px)
    except (AttributeError, TypeError, ValueError):
        raise IlluminationError(f"illumination image {k + 1}: not a Plane (needs data, valid, "
                                f"x0_px, y0_px, step_px)") from None
    data = np.asarray(data)
    if data.ndim != 2 or min(data.shape) < 8:
        raise IlluminationError(f"illumination image {k + 1}: plane data must be 2-D and at "
                                f"least 8×8 (got shape {data.shape})")
    if not (step > 0 and math.isfinite(step) and math.isfinite(x0) and math.isfinite(y0)):
        raise IlluminationError(f"illumination image {k + 1}: bad plane geometry "
                                f"x0={x0}, y0={y0}, step={step}")
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != data.shape:
            raise IlluminationError(f"illumination image {k + 1}: valid mask shape "
                                    f"{valid.shape} differs from data {data.shape}")
    return data, valid, x0, y0, step


class _Geometry:
    """What every picture of one plane geometry shares: the blocks' directions and radii,
    and the zone pixels' places (computed once, with the first picture)."""

    def __init__(self, shape, x0: float, y0: float, step: float, camera, *, bin_px: float):
        self.key = (shape, x0, y0, step)
        self.x0, self.y0, self.step = x0, y0, step
        b = self.b = max(2, round(bin_px / step))
        hb, wb = shape[0] // b, shape[1] // b
        self.crop = (hb * b, wb * b)
        ii, jj = np.mgrid[0:hb, 0:wb]
        bx = x0 + step * (jj * b + (b - 1) / 2.0)
        by = y0 + step * (ii * b + (b - 1) / 2.0)
        self.dirs = camera.directions(bx, by)          # shape (hb, wb, 3), level frame
        self.theta = np.arccos(np.clip(self.dirs[..., 2], -1.0, 1.0))
        half = step * b / 2.0
        ux, uy = camera.unrolled_offsets(bx, by)
        self.rmax = np.hypot(np.abs(ux) + half * 1.42, np.abs(uy) + half * 1.42)
        self.r_keep = None
        self.polar: dict = {}

    def keep_zone(self, r_keep: float, camera) -> None:
        """The places of the pixels at radius ≥ r_keep (in blocks reaching it), row-major."""
        self.r_keep = r_keep
        b = self.b
        bi, bj = np.nonzero(self.rmax >= r_keep)
        oi, oj = np.mgrid[0:b, 0:b]
        pi = (bi[:, None] * b + oi.ravel()[None, :]).ravel()
        pj = (bj[:, None] * b + oj.ravel()[None, :]).ravel()
        x, y = self.x0 + self.step * pj, self.y0 + self.step * pi
        ux, uy = camera.unrolled_offsets(x, y)
        r = np.hypot(ux, uy)
        sel = r >= r_keep
        self.z_index = pi[sel] * self.crop[1] + pj[sel]
        self.z_x, self.z_y, self.z_r = x[sel], y[sel], r[sel]
        self.z_beta = np.arctan2(uy[sel], ux[sel])

    def zone(self, r_z: float, *, ring_px: float, sector_px: float) -> dict:
        """The zone pixels at radius ≥ r_z and their polar bins (sector, ring), cached."""
        key = (r_z, ring_px, sector_px)
        if key not in self.polar:
            sel = np.flatnonzero(self.z_r >= r_z)
            r, beta = self.z_r[sel], self.z_beta[sel]
            z = {"sel": sel, "r": r, "beta": beta, "x": self.z_x[sel], "y": self.z_y[sel]}
            if r.size:
                r0 = float(r.min())
                n_sec = max(8, int(2 * np.pi * r0 / sector_px))
                sec = np.minimum(((beta + np.pi) / (2 * np.pi) * n_sec).astype(np.int64),
                                 n_sec - 1)
                ring = ((r - r0) / ring_px).astype(np.int64)
                order = np.argsort(sec * (2.0 * float(r.max()) + 1.0) + r)  # sector, radius
                z.update(n_sec=n_sec, sec=sec, ring=ring, n_ring=int(ring.max()) + 1,
                         order=order, sec_starts=np.searchsorted(sec[order], np.arange(n_sec)))
                z.update(_sorted_bins(z))
            self.polar[key] = z
        return self.polar[key]


def _sorted_bins(z: dict) -> dict:
    """The zone pixels in (sector, radius) order: each polar bin is a run of them, so the
    sums over a sector's pixels up to a radius are differences of running sums."""
    order, n_ring = z["order"], z["n_ring"]
    r_s, sec_s = z["r"][order], z["sec"][order]
    bin_s = sec_s * n_ring + z["ring"][order]
    start = np.flatnonzero(np.r_[True, bin_s[1:] != bin_s[:-1]])
    span = 2.0 * float(r_s.max()) + 1.0            # sector·span + r grows along the order
    return {"s_sel": z["sel"][order], "s_r": r_s, "s_key": sec_s * span + r_s,
            "key_span": span, "bin_id": bin_s[start], "bin_start": start,
            "bin_end": np.r_[start[1:], r_s.size], "bin_sec": sec_s[start],
            "cum_r": np.r_[0.0, np.cumsum(r_s)],
            "cum_beta": np.r_[0.0, np.cumsum(z["beta"][order])]}


@dataclass
class _Binned:
    """One picture reduced to its blocks and its zone pixels (the picture itself released)."""

    geo: _Geometry
    level: float
    mean: np.ndarray        # shape (hb, wb)
    n: np.ndarray           # good pixels per block
    nbad: np.ndarray
    z_value: np.ndarray     # the zone pixels' values, float32 (as the plane; 0 where not good)
    z_good: np.ndarray      # bool: finite, valid, > 0
    z_bad: np.ndarray       # bool: not good, or dark
    dark: float             # the dark level: bad ⇔ value < dark (dark > 0), else not good

    @property
    def b(self) -> int:
        return self.geo.b


def _bin_one(item, k: int, camera, geos: dict, *, r_keep: float | None, bin_px: float,
             dark_fraction: float, zone_deg: float) -> _Binned:
    """Read picture k (call it if it is a loader), bin it and let it go."""
    plane = item() if callable(item) else item
    data, valid, x0, y0, step = _plane_parts(plane, k)
    del plane
    key = (data.shape, x0, y0, step)
    geo = geos.get(key)
    if geo is None:
        geo = _Geometry(data.shape, x0, y0, step, camera, bin_px=bin_px)
    b = geo.b
    hb, wb = geo.rmax.shape
    d = data[:hb * b, :wb * b].astype(np.float32, copy=False)
    dz, good, bad = _buffers(d.shape)
    # good ⇔ finite, valid and > 0; dz the value there, 0 elsewhere (fmax drops NaN)
    np.fmax(d, np.float32(0), out=dz)
    if valid is not None:
        np.multiply(dz, valid[:hb * b, :wb * b], out=dz)
    np.greater(dz, 0, out=good)
    sums = _block_sums(dz, b)
    if not np.isfinite(sums).all():                 # +inf pixels (rare): not good either
        np.greater(d, 0, out=good)
        good &= d < np.inf
        if valid is not None:
            good &= valid[:hb * b, :wb * b]
        np.copyto(dz, 0)
        np.copyto(dz, d, where=good)
        sums = _block_sums(dz, b)
    del d
    nb = _block_counts(good, b)
    mean = sums / np.maximum(nb, 1)
    full = nb >= 0.9 * b * b
    central = full & np.isfinite(geo.theta) & (geo.theta < np.radians(40.0))
    if not central.any():
        central = full & np.isfinite(geo.theta)
    if not central.any():
        raise IlluminationError(f"illumination image {k + 1}: no usable pixels "
                                "(all dark, saturated or outside the mapped field)")
    level = float(np.median(mean[central]))
    threshold = np.float32(dark_fraction * level)
    if threshold > 0:                                      # not good, or dark
        np.less(dz, threshold, out=bad)
    else:
        np.logical_not(good, out=bad)
    nbad = _block_counts(bad, b)
    nbad = np.where(np.isfinite(geo.theta), nbad, b * b)
    if geo.r_keep is None:  # the first picture: its own zone's start, two blocks inside
        r0 = zone_radius([(geo.rmax, nbad, b)], camera, zone_deg)[0] - 2 * b * step
        geo.keep_zone(r0 if r_keep is None else r_keep, camera)
        geos.setdefault(key, geo)
    z_value = np.take(dz.ravel(), geo.z_index)
    z_good = z_value > 0
    z_bad = z_value < threshold if threshold > 0 else ~z_good
    return _Binned(geo, level, mean, nb, nbad, z_value, z_good, z_bad, float(threshold))


_LOCAL = threading.local()


def _buffers(shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """This thread's picture-sized scratch arrays (values float32, two masks), reused
    from picture to picture: a fresh 10 MB array costs ~2.5 µs a page in faults on a
    loaded box (np.where's result took 6.6 ms of a picture's 22)."""
    buf = getattr(_LOCAL, "buf", None)
    if buf is None or buf[0].shape != shape:
        buf = (np.empty(shape, np.float32), np.empty(shape, bool), np.empty(shape, bool))
        _LOCAL.buf = buf
    return buf


def _block_sums(x: np.ndarray, b: int) -> np.ndarray:
    """Sums over b×b blocks of a float32 (hb·b, wb·b) array, float64 (hb, wb): each block
    row of b pixels by one BLAS product (float32), the b rows in float64."""
    hb, wb = x.shape[0] // b, x.shape[1] // b
    rows = (x.reshape(-1, wb, b) @ np.ones(b, dtype=x.dtype)).astype(np.float64)
    return rows.reshape(hb, b, wb).sum(axis=1)


_BYTE_SUM = np.uint64(0x0101010101010101)


def _block_counts(m: np.ndarray, b: int) -> np.ndarray:
    """True pixels per b×b block of a C-contiguous bool (hb·b, wb·b) mask, int64 (hb, wb).

    Where b is a multiple of 8, eight pixels are one 64-bit word, and a block row's count
    is the sum of its words' bytes (one multiply by 0x0101… and a shift).
    """
    hb, wb = m.shape[0] // b, m.shape[1] // b
    if b % 8 or b > 255 or not m.flags.c_contiguous:
        return m.reshape(hb, b, wb, b).sum(axis=(1, 3))
    u = m.view(np.uint64).reshape(-1, wb, b // 8)
    words = u[..., 0].copy()
    for j in range(1, b // 8):
        words += u[..., j]
    per_row = (words * _BYTE_SUM) >> np.uint64(56)
    return per_row.reshape(hb, b, wb).sum(axis=1, dtype=np.int64)


def _map(fn, items: list) -> list:
    """``[fn(x) for x in items]`` on two threads (the per-image numpy work releases the
    GIL), in order; at most two pictures are in memory at once."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    n = min(2, os.cpu_count() or 1, len(items))
    if n < 2:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=n) as pool:
        return list(pool.map(fn, items))


# --------------------------------------------------------------------------- all pictures


def zone_radius(blocks, camera, zone_deg: float) -> tuple[float, float, float]:
    """Where the polar-bin zone starts: (r_z, r_e0, r_frame), sensor px.

    ``blocks`` holds (rmax, nbad, b) per picture. The field ends (r_e0) at the 2nd
    percentile of the largest radii of the blocks more than half dark beyond 30 % of the
    frame; the zone starts ``zone_deg`` inside it (at most 80 px inside, at least at 20 %).
    """
    r_dark = np.concatenate([rm[nb > 0.5 * b * b] for rm, nb, b in blocks])
    r_frame = max(float(rm.max()) for rm, _, _ in blocks)
    r_dark = r_dark[r_dark > 0.3 * r_frame]
    r_e0 = float(np.percentile(r_dark, 2)) if r_dark.size >= 5 else r_frame
    th_e0 = float(camera_theta(camera, r_e0))
    r_z = min(float(radius(max(th_e0 - math.radians(zone_deg), 0.0), camera.f_px,
                           camera.alpha)), r_e0 - 80.0)
    return max(r_z, 0.2 * r_e0), r_e0, r_frame


def _profile(imgs, r_z: float, r_frame: float, *, ring_px: float, sector_px: float):
    """The pooled radial profile of the zone pixels (relative to each picture's level).

    The pictures of one geometry share their zone pixels' bins, so their values (over
    each level) and good flags are added up pixel by pixel first and binned once: one
    ``np.bincount`` a geometry, not two a picture (0.19 → 0.02 s on the bench session).
    """
    n_bins = int(r_frame / _PROFILE_BIN_PX) + 4
    prof_sum, prof_n = np.zeros(n_bins), np.zeros(n_bins)
    by_geo: dict = {}
    for im in imgs:
        by_geo.setdefault(id(im.geo), []).append(im)
    for group in by_geo.values():
        geo = group[0].geo
        key = ("profile_bin", r_z, n_bins)
        if key not in geo.polar:    # every kept pixel's bin; those inside r_z in the last
            pb = np.minimum((geo.z_r / _PROFILE_BIN_PX).astype(np.int64), n_bins - 1)
            geo.polar[key] = np.where(geo.z_r >= r_z, pb, n_bins)
        pb = geo.polar[key]
        v = np.zeros(pb.size)
        n = np.zeros(pb.size, dtype=np.int64)
        for im in group:
            v += im.z_value / im.level
            n += im.z_good
        prof_sum += np.bincount(pb, weights=v, minlength=n_bins + 1)[:n_bins]
        prof_n += np.bincount(pb, weights=n, minlength=n_bins + 1)[:n_bins]
    return prof_sum, prof_n


def stop_margin_px(prof_sum: np.ndarray, prof_n: np.ndarray, *, dark_fraction: float,
                   tol: float = 0.002) -> dict:
    """The field stop's edge from the pooled radial profile P(r) (sensor px).

    Near the first radius where P falls below ``dark_fraction`` the profile is fitted with
    a smooth trend (quadratic in log r over a short window, so the lens's own steep falloff
    is the trend) times a blurred step ½·erfc((r − r_e)/(√2σ)) plus a floor, fitted by
    :func:`measure.numerics.least_squares` (soft-L1 loss) with the model's analytic
    Jacobian: scipy's ``least_squares`` and ``erfc`` cost a fresh process ~0.9 s of
    imports, and the finite-difference Jacobian tripled the fit's 16 ms.

    Returns
    -------
    dict
        ``r_dark``: the radius where P falls below ``dark_fraction``; ``margin``: the
        distance inside it from which the step's deficit is below ``tol`` (r_e − kσ,
        ½·erfc(k/√2) = tol); ``sigma``, ``edge``: the step's σ and half-intensity radius
        (None where the step fit failed); all None where no dark edge is seen.
    """
    from measure.numerics import erfc, erfcinv, least_squares

    out = {"r_dark": None, "margin": None, "sigma": None, "edge": None}
    ok = prof_n >= 10
    r = (np.arange(prof_n.size) + 0.5) * _PROFILE_BIN_PX
    P = np.where(ok, prof_sum / np.maximum(prof_n, 1), np.nan)
    bright = ok & (2 * dark_fraction <= P)
    if not bright.any():
        return out
    first = int(np.argmax(bright))
    below = np.flatnonzero(ok & (dark_fraction > P) & (np.arange(P.size) > first))
    if below.size == 0:
        return out
    r_dark = float(r[below[0]])
    out.update(r_dark=r_dark, margin=max(8.0, 0.02 * r_dark))
    win = ok & (r >= r_dark - 32.0) & (r <= r_dark + 12.0)
    if win.sum() < 20:
        return out
    rw, pw = r[win], P[win]
    inner = rw < r_dark - 16.0
    p_in = float(np.median(pw[inner])) if inner.any() else float(pw.max())
    x = (rw - r_dark) / 16.0

    scale = max(p_in, 1e-6)

    def parts(q):
        a0, a1, a2, re, ls = q[:5]
        trend = np.exp(a0 + a1 * x + a2 * x * x)
        u = (rw - re) / (math.sqrt(2) * math.exp(ls))
        return trend, u, 0.5 * erfc(u)

    def resid(q):
        trend, _, step = parts(q)
        return (trend * step + q[5] - pw) / scale

    def jac(q):                # the model's derivatives (d erfc(u)/du = −2/√π·e^(−u²))
        trend, u, step = parts(q)
        ts, g = trend * step, trend * np.exp(-u * u) / math.sqrt(math.pi)
        J = np.stack([ts, ts * x, ts * x * x, g / (math.sqrt(2) * math.exp(q[4])), g * u,
                      np.ones_like(x)], axis=1)
        return J / scale

    q0 = np.array([math.log(scale), 0.0, 0.0, r_dark - 1.0, 0.0, 0.0])
    lo = [-np.inf, -np.inf, -np.inf, r_dark - 30.0, math.log(0.2), -1.0]
    hi = [np.inf, np.inf, np.inf, r_dark + 10.0, math.log(20.0), 1.0]
    try:
        res = least_squares(resid, q0, jac, bounds=(lo, hi), loss="soft_l1", f_scale=0.01)
    except (ValueError, np.linalg.LinAlgError):
        return out
    re, sig = float(res.x[3]), float(math.exp(res.x[4]))
    if not res.success or sig > 19.0:
        return out
    k = float(math.sqrt(2) * erfcinv(2 * tol))
    out.update(margin=max(r_dark - (re - k * sig), 0.0), sigma=sig, edge=re)
    return out


def zone_rows(im: _Binned, camera, *, r_z: float, margin_px: float, ring_px: float,
              sector_px: float, band_rad: float, r_stop: float | None) -> dict:
    """Polar bins of the zone pixels, each sector cut margin_px short of its first bad pixel."""
    empty = {"mean": np.zeros(0), "x": np.zeros(0), "y": np.zeros(0), "n": np.zeros(0),
             "dirs": np.zeros((0, 3))}
    z = im.geo.zone(r_z, ring_px=ring_px, sector_px=sector_px)
    if z["r"].size == 0:
        return empty
    if margin_px > 0:
        cnt, sv, sr, sb = _prefix_bins(im, z, margin_px, r_stop)
    else:
        cnt, sv, sr, sb = _masked_bins(im, z, margin_px, r_stop)
    use = cnt >= max(4, int(0.25 * ring_px * sector_px / im.geo.step ** 2))
    if not use.any():
        return empty
    c = cnt[use].astype(np.float64)
    rm, bm = sr[use] / c, sb[use] / c
    sv = sv[use]
    ux, uy = rm * np.cos(bm), rm * np.sin(bm)
    cr, sn = math.cos(camera.roll_rad), math.sin(camera.roll_rad)
    x = camera.centre_x_px + cr * ux - sn * uy
    y = camera.centre_y_px + sn * ux + cr * uy
    d = camera.directions(x, y)
    band = np.abs(np.arcsin(np.clip(-d[:, 1], -1, 1))) <= band_rad
    return {"mean": (sv / c)[band], "x": x[band], "y": y[band], "n": c[band],
            "dirs": d[band]}


def _first_bad(z: dict, rb_sorted: np.ndarray, r_stop: float | None) -> np.ndarray:
    """Each sector's first bad radius (inf: none), from the radii of its bad pixels in
    (sector, radius) order (inf for the others); at most the stop's."""
    n_sec, starts = z["n_sec"], z["sec_starts"]
    r_bad = np.full(n_sec, np.inf)
    nonempty = np.diff(np.r_[starts, rb_sorted.size]) > 0
    r_bad[nonempty] = np.minimum.reduceat(rb_sorted, starts[nonempty])
    if r_stop is not None:             # the stop may meet the frame's edge inside a sector
        np.minimum(r_bad, r_stop, out=r_bad)
    return r_bad


def _prefix_bins(im: _Binned, z: dict, margin_px: float, r_stop: float | None):
    """Counts and sums (value, radius, azimuth) of the polar bins over the pixels kept.

    With a margin > 0 every pixel up to a sector's cut (margin short of its first bad
    pixel) is good, so the kept pixels of a sector are a run of its (sector, radius)
    order and a bin's sums are differences of running sums (geometry's for the radius and
    azimuth, the picture's for the value).
    """
    sel, starts = z["s_sel"], z["sec_starts"]
    ends = np.r_[starts[1:], sel.size]
    # each sector's first bad pixel is its first in (sector, radius) order
    zs = np.take(im.z_value, sel)                 # one gather: bad ⇔ below the dark level
    bad_at = np.flatnonzero(zs < im.dark if im.dark > 0 else zs <= 0)
    k = np.searchsorted(bad_at, starts)
    first = bad_at[np.minimum(k, max(bad_at.size - 1, 0))] if bad_at.size else ends
    r_bad = np.where((k < bad_at.size) & (first < ends),
                     z["s_r"][np.minimum(first, sel.size - 1)], np.inf)
    if r_stop is not None:             # the stop may meet the frame's edge inside a sector
        np.minimum(r_bad, r_stop, out=r_bad)
    cut = np.searchsorted(z["s_key"], np.arange(z["n_sec"]) * z["key_span"]
                          + (r_bad - margin_px), side="right")
    cut = np.clip(cut, starts, ends)
    s, e = z["bin_start"], np.minimum(z["bin_end"], cut[z["bin_sec"]])
    e = np.maximum(e, s)
    # (the values are 0 where not good)
    cum_v = np.empty(sel.size + 1)
    cum_v[0] = 0.0
    np.cumsum(zs, dtype=np.float64, out=cum_v[1:])
    n_bins = z["n_sec"] * z["n_ring"]

    def per_bin(cum):
        out = np.zeros(n_bins)
        out[z["bin_id"]] = cum[e] - cum[s]
        return out

    cnt = np.zeros(n_bins, dtype=np.int64)
    cnt[z["bin_id"]] = e - s
    return cnt, per_bin(cum_v), per_bin(z["cum_r"]), per_bin(z["cum_beta"])


def _masked_bins(im: _Binned, z: dict, margin_px: float, r_stop: float | None):
    """As :func:`_prefix_bins`, pixel by pixel (a margin of 0 keeps good pixels at the first
    bad radius itself)."""
    r, beta, sec = z["r"], z["beta"], z["sec"]
    v, good, bad = im.z_value[z["sel"]], im.z_good[z["sel"]], im.z_bad[z["sel"]]
    order = z["order"]
    r_bad = _first_bad(z, np.where(bad[order], r[order], np.inf), r_stop)
    ok = good & ~bad & (r <= r_bad[sec] - margin_px)
    idx = (sec * z["n_ring"] + z["ring"])[ok]
    n_bins = z["n_sec"] * z["n_ring"]
    cnt = np.bincount(idx, minlength=n_bins)
    sv = np.bincount(idx, weights=v[ok].astype(np.float64), minlength=n_bins)
    sr = np.bincount(idx, weights=r[ok], minlength=n_bins)
    sb = np.bincount(idx, weights=beta[ok], minlength=n_bins)
    return cnt, sv, sr, sb


def _image_rows(k: int, im: _Binned, zr: dict, pan: float, *, r_z: float, band_rad: float,
                tile_px: float):
    """The sample columns of one picture: its inner blocks, then its polar bins."""
    g = im.geo
    hb, wb = im.mean.shape
    X, Y, Z = g.dirs[..., 0], g.dirs[..., 1], g.dirs[..., 2]
    elev = np.arcsin(np.clip(-Y, -1.0, 1.0))
    keep = (im.nbad == 0) & (g.rmax < r_z) & (np.abs(elev) <= band_rad)
    ii, jj = np.mgrid[0:hb, 0:wb]
    tb = max(1, round(tile_px / (g.b * g.step)))
    n_tw = -(-wb // tb)
    tile = (ii // tb) * n_tw + (jj // tb)
    zi = np.clip(((zr["y"] - g.y0) / (g.step * g.b)).astype(np.int64), 0, hb - 1)
    zj = np.clip(((zr["x"] - g.x0) / (g.step * g.b)).astype(np.int64), 0, wb - 1)
    ztile = (zi // tb) * n_tw + (zj // tb)
    d = zr["dirs"]
    parts = (
        (np.log(im.mean[keep]), np.log(zr["mean"])),
        (np.arccos(np.clip(Z[keep], -1, 1)), np.arccos(np.clip(d[:, 2], -1, 1))),
        (pan + np.arctan2(-X[keep], Z[keep]), pan + np.arctan2(-d[:, 0], d[:, 2])),
        (elev[keep], np.arcsin(np.clip(-d[:, 1], -1, 1))),
        (X[keep] < 0, d[:, 0] < 0),
        (np.full(int(keep.sum()), k), np.full(zr["mean"].size, k)),
        (tile[keep] + k * (hb * wb + 1), ztile + k * (hb * wb + 1)),
        (im.n[keep] / float(im.b * im.b), zr["n"] / float(im.b * im.b)),
    )
    return ([np.concatenate([np.asarray(a, dtype=np.float64), np.asarray(bz, dtype=np.float64)])
             for a, bz in parts], int(keep.sum()) + zr["mean"].size)


def bin_pictures(planes, rotations_rad, camera, *, bin_px: float, band_rad: float,
                 dark_fraction: float, margin_px: float | None, tile_px: float,
                 zone_deg: float, ring_px: float, sector_px: float):
    """Binned samples of all pictures, each read, binned and released in turn.

    Inside ``r_z`` (``zone_deg`` short of the field's edge) pixels are averaged over
    square blocks of ``bin_px``; beyond it over polar bins ``ring_px`` deep and
    ``sector_px`` long, so the steep falloff near the edge is sampled finely in θ, and
    each sector is cut ``margin`` short of its first dark pixel.

    Parameters
    ----------
    planes : sequence of Plane or of callables returning a Plane
        A callable is called once, from one of two threads, and its plane dropped once binned.
    rotations_rad : ndarray, shape (N,)
    camera : measure.model.CameraModel

    Returns
    -------
    samples : Samples
    edge : dict
        The field stop as measured: ``stop_radius_px``, ``stop_edge_px``, ``edge_sigma_px``,
        ``stop_half_radius_px``, ``stop_half_deg``, ``margin_px``, ``zone_radius_px``.
    """
    opts = {"bin_px": bin_px, "dark_fraction": dark_fraction, "zone_deg": zone_deg}
    geos: dict = {}
    first = _bin_one(planes[0], 0, camera, geos, r_keep=None, **opts)
    r_keep = first.geo.r_keep
    imgs = [first, *_map(lambda kp: _bin_one(kp[1], kp[0], camera, geos, r_keep=r_keep,
                                             **opts), list(enumerate(planes))[1:])]
    r_z, _, r_frame = zone_radius([(im.geo.rmax, im.nbad, im.b) for im in imgs], camera,
                                  zone_deg)
    r_z = max(r_z, r_keep)      # the pixels inside r_keep were not kept (an odd picture)
    polar = {"ring_px": ring_px, "sector_px": sector_px}
    stop = stop_margin_px(*_profile(imgs, r_z, r_frame, **polar), dark_fraction=dark_fraction)
    if margin_px is None:
        margin_px = 0.0 if stop["margin"] is None else stop["margin"] + EXTRA_MARGIN_PX
    rot = np.asarray(rotations_rad, dtype=np.float64)
    for geo in {id(im.geo): im.geo for im in imgs}.values():    # once, before the threads
        geo.zone(r_z, **polar)

    def rows_of(k):
        zr = zone_rows(imgs[k], camera, r_z=r_z, margin_px=margin_px, band_rad=band_rad,
                       r_stop=stop["r_dark"], **polar)
        return _image_rows(k, imgs[k], zr, float(rot[k]), r_z=r_z, band_rad=band_rad,
                           tile_px=tile_px)

    per_image = _map(rows_of, list(range(len(imgs))))
    _LOCAL.__dict__.pop("buf", None)            # the first picture's scratch arrays
    cat = [np.concatenate([cols[c] for cols, _ in per_image]) for c in range(8)]
    cluster = _renumbered(cat[6].astype(np.int64))
    samples = Samples(log_value=cat[0], theta=cat[1], psi=cat[2], elev=cat[3],
                      left=cat[4].astype(bool), image=cat[5].astype(np.int64),
                      cluster=cluster, n_blocks=np.array([n for _, n in per_image]),
                      weight=cat[7])
    half = stop["edge"]
    return samples, {"stop_radius_px": stop["r_dark"], "stop_edge_px": stop["margin"],
                     "edge_sigma_px": stop["sigma"], "stop_half_radius_px": half,
                     "stop_half_deg": (math.degrees(float(camera_theta(camera, half)))
                                       if half is not None else None),
                     "margin_px": float(margin_px), "zone_radius_px": r_z}
