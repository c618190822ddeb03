"""Plane helpers shared by the mapping steps: arrays with their validity, the line frame.

A plane has the fields of ``measure.ingest.Plane`` (``data`` (H, W), ``valid`` (H, W) bool or
None, ``x0_px``, ``y0_px``, ``step_px``): plane pixel (i, j) sits at sensor point
(x0 + step·j, y0 + step·i). The *line frame* of a tape line through an origin (ox, oy) at
angle ``roll`` has s along (cos roll, sin roll) and t along (−sin roll, cos roll), sensor px.
"""

from __future__ import annotations

import cv2
import numpy as np

from measure.errors import TapeNotFound

__all__ = ["bilinear", "block_mean", "gaussian_filter", "gaussian_filter1d",
           "line_frame_coords", "plane_arrays", "resample_line_frame", "strip", "zeroed"]

_REMAP_COLS = 4096          # cv2.remap's maps are at most 32767 × 32767: points in rows of this


def _gaussian_kernel(sigma: float, order: int, truncate: float = 4.0) -> np.ndarray:
    """``scipy.ndimage``'s 1-D Gaussian kernel (or its first derivative), radius
    ``round(truncate·σ)``, reversed for a correlation (as ``gaussian_filter1d`` applies
    it)."""
    radius = int(truncate * float(sigma) + 0.5)
    x = np.arange(-radius, radius + 1, dtype=float)
    phi = np.exp(-0.5 / (sigma * sigma) * x * x)
    phi /= phi.sum()
    if order == 0:
        return phi
    if order == 1:
        return x / (sigma * sigma) * phi
    raise ValueError(f"order must be 0 or 1, not {order}")


def gaussian_filter1d(x, sigma: float, *, order: int = 0) -> np.ndarray:
    """``scipy.ndimage.gaussian_filter1d(x, sigma, order=order)`` of a 1-D array (mode
    "reflect": the edge sample repeated), in float64, without importing scipy.ndimage.

    Examples
    --------
    >>> gaussian_filter1d(np.arange(6.0), 1.0, order=1).round(3).tolist()
    [0.364, 0.849, 0.984, 0.984, 0.849, 0.364]
    """
    x = np.asarray(x, dtype=float)
    k = _gaussian_kernel(sigma, order)
    r = k.size // 2
    if x.size == 0:
        return x.copy()
    xp = np.pad(x, r, mode="symmetric") if x.size > r else _reflect_pad(x, r)
    return np.correlate(xp, k, mode="valid")


def _reflect_pad(x: np.ndarray, r: int) -> np.ndarray:
    """``x`` padded by r samples each side, "reflect" repeated as often as needed."""
    period = np.r_[x, x[::-1]]
    idx = np.arange(-r, x.size + r) % period.size
    return period[idx]


def gaussian_filter(a: np.ndarray, sigma: float) -> np.ndarray:
    """``scipy.ndimage.gaussian_filter(a, sigma)`` of a 2-D float array (mode "reflect",
    truncate 4), by ``cv2.sepFilter2D`` in float64; the result in ``a``'s float type."""
    k = _gaussian_kernel(sigma, 0)
    r = k.size // 2
    a = np.asarray(a)
    dtype = a.dtype if a.dtype in (np.float32, np.float64) else np.float64
    if min(a.shape) <= r:             # cv2's reflection needs a border inside the array
        out = np.apply_along_axis(gaussian_filter1d, 0, a, sigma)
        return np.apply_along_axis(gaussian_filter1d, 1, out, sigma).astype(dtype)
    out = cv2.sepFilter2D(a.astype(float), cv2.CV_64F, k, k, borderType=cv2.BORDER_REFLECT)
    return out.astype(dtype, copy=False)


def bilinear(a: np.ndarray, i, j) -> np.ndarray:
    """Bilinear values of the 2-D float32 array ``a`` at fractional (row ``i``, column
    ``j``), any shape; positions outside are clamped to the border (``ndimage``'s
    ``map_coordinates(order=1, mode="nearest")``).

    By ``cv2.remap``: a tenth of ``map_coordinates``' CPU; the positions are float32, so
    they are rounded to ~1e-4 px on a 2000-px plane (the values differ by that times the
    local gradient).

    Examples
    --------
    >>> a = np.arange(12, dtype=np.float32).reshape(3, 4)
    >>> bilinear(a, np.array([0.5, 2.0]), np.array([1.25, 9.0])).tolist()
    [3.25, 11.0]
    """
    i, j = np.asarray(i, dtype=float), np.asarray(j, dtype=float)
    shape = np.broadcast_shapes(i.shape, j.shape)
    n = int(np.prod(shape))
    if n == 0:
        return np.zeros(shape, dtype=np.float32)
    rows = -(-n // _REMAP_COLS)
    pad = rows * _REMAP_COLS - n
    h, w = a.shape

    def grid(v, hi):
        g = np.empty(rows * _REMAP_COLS, dtype=np.float32)
        np.clip(np.broadcast_to(v, shape).ravel(), 0.0, hi, out=g[:n], casting="unsafe")
        g[n:] = 0.0
        return g.reshape(rows, _REMAP_COLS)

    out = cv2.remap(np.ascontiguousarray(a, dtype=np.float32), grid(j, w - 1), grid(i, h - 1),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[: n if pad else None].reshape(shape)


def plane_arrays(plane) -> tuple[np.ndarray, np.ndarray]:
    """``(data, valid)`` of a plane as float32 (H, W) with invalid pixels set to NaN, and the
    bool validity mask (finite and ``plane.valid``)."""
    data = np.asarray(plane.data, dtype=np.float32)
    if data.ndim != 2:
        raise TapeNotFound("plane", f"plane data must be 2-D, got shape {data.shape}")
    valid = np.isfinite(data)
    if plane.valid is not None:
        valid &= np.asarray(plane.valid, dtype=bool)
    # (a copy only where an invalid pixel is not NaN already: a mask, or ±inf)
    if not valid.all() and (plane.valid is not None or not np.isnan(data[~valid]).all()):
        data = np.where(valid, data, np.float32(np.nan))
    return data, valid


def zeroed(data: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``data`` with its invalid pixels 0, from :func:`plane_arrays`' pair (there NaN marks
    every invalid pixel and nothing else is non-finite: ``np.nan_to_num`` of it, in one pass
    instead of its several)."""
    return np.where(valid, data, data.dtype.type(0))


def line_frame_coords(x_px, y_px, origin_x_px: float, origin_y_px: float, roll_rad: float):
    """Along-line s and across-line t (sensor px) of points, for a line through the origin at
    angle ``roll_rad``: s along (cos ρ, sin ρ), t along (−sin ρ, cos ρ)."""
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    dx = np.asarray(x_px, dtype=float) - origin_x_px
    dy = np.asarray(y_px, dtype=float) - origin_y_px
    return c * dx + s * dy, -s * dx + c * dy


def block_mean(a: np.ndarray, q: int) -> np.ndarray:
    """Block average by an integer factor, NaN-aware (NaN where a block has no valid pixel).

    By ``cv2.resize`` (INTER_AREA, an integer factor: each block's mean), float32: within
    ~2e-7 of the mean in float64."""
    if q <= 1:
        return a
    h, w = (a.shape[0] // q) * q, (a.shape[1] // q) * q
    part = np.asarray(a[:h, :w], dtype=np.float32)
    size = (w // q, h // q)
    ok = np.isfinite(part)
    if ok.all():
        return cv2.resize(part, size, interpolation=cv2.INTER_AREA)
    num = cv2.resize(np.where(ok, part, np.float32(0)), size, interpolation=cv2.INTER_AREA)
    cnt = cv2.resize(ok.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, num / np.maximum(cnt, 1e-30), np.float32(np.nan))


def resample_line_frame(data_f: np.ndarray, ok_f, plane, ox, oy, roll, ss, tt) -> np.ndarray:
    """Bilinear values of the plane at line-frame points (s along the line, t across it,
    sensor px from the origin (ox, oy)); any shape of ``ss``/``tt``; NaN outside the plane
    or where an interpolation neighbour is invalid (``ok_f`` < 1)."""
    c, sn = np.cos(roll), np.sin(roll)
    x = ox + c * ss - sn * tt
    y = oy + sn * ss + c * tt
    j = (x - plane.x0_px) / plane.step_px
    i = (y - plane.y0_px) / plane.step_px
    return _sample(data_f, ok_f, i, j)


def _sample(data_f, ok_f, i, j):
    """:func:`bilinear` of ``data_f`` at (i, j), NaN outside or where ``ok_f`` < 0.999."""
    h, w = data_f.shape
    out_of = (i < 0) | (i > h - 1) | (j < 0) | (j > w - 1)
    v = bilinear(data_f, i, j)
    if ok_f is not None:
        # the validity interpolated as the data (cheaper than finding where it may be < 1)
        out_of |= bilinear(ok_f, i, j) < 0.999
    v[out_of] = np.nan
    return v


def strip(data_f: np.ndarray, ok_f: np.ndarray, plane, ox, oy, roll, s, t):
    """Resample the plane on the line frame: values shape (len(t), len(s)), NaN where any
    interpolation neighbour is invalid. ``s, t`` in sensor px from origin (ox, oy).

    The grid's plane indices as sums of a row and a column term (one full-size operation
    each, not a meshgrid's several)."""
    c, sn = np.cos(roll), np.sin(roll)
    s, t = np.asarray(s, dtype=float), np.asarray(t, dtype=float)
    st = float(plane.step_px)
    j = ((ox - plane.x0_px + c * s) / st)[None, :] + (-sn * t / st)[:, None]
    i = ((oy - plane.y0_px + sn * s) / st)[None, :] + (c * t / st)[:, None]
    return _sample(data_f, ok_f, i, j)
