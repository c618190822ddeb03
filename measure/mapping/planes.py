"""Plane helpers shared by the mapping steps: arrays with their validity, the line frame.

A plane has the fields of ``measure.ingest.Plane`` (``data`` (H, W), ``valid`` (H, W) bool or
None, ``x0_px``, ``y0_px``, ``step_px``): plane pixel (i, j) sits at sensor point
(x0 + step·j, y0 + step·i). The *line frame* of a tape line through an origin (ox, oy) at
angle ``roll`` has s along (cos roll, sin roll) and t along (−sin roll, cos roll), sensor px.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from measure.errors import TapeNotFound

__all__ = ["block_mean", "line_frame_coords", "plane_arrays", "resample_line_frame", "strip",
           "zeroed"]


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
    """Block average by an integer factor, NaN-aware (NaN where a block has no valid pixel)."""
    if q <= 1:
        return a
    h, w = (a.shape[0] // q) * q, (a.shape[1] // q) * q
    ok = np.isfinite(a[:h, :w])
    all_ok = bool(ok.all())
    b = a[:h, :w] if all_ok else np.where(ok, a[:h, :w], 0)
    # the q² strided sub-images summed in float64 (a few float32 terms: exact, so the same
    # as a reduction over the reshaped blocks, several times faster)
    num = np.zeros((h // q, w // q))
    cnt = np.zeros((h // q, w // q)) if not all_ok else float(q * q)
    for di in range(q):
        for dj in range(q):
            num += b[di::q, dj::q]
            if not all_ok:
                cnt += ok[di::q, dj::q]
    with np.errstate(invalid="ignore", divide="ignore"):
        return (num / cnt).astype(np.float32)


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
        # the validity interpolated only where a neighbour may be invalid (elsewhere it is 1)
        maybe = _maybe_invalid(ok_f, i, j)
        m = ndimage.map_coordinates(ok_f, [i[maybe], j[maybe]], order=1, mode="nearest")
        out_of[maybe] |= m < 0.999
    v[out_of] = np.nan
    return v


def _maybe_invalid(ok_f: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Where not all four pixels around (i, j) (plane indices) have validity 1: the cells
    of the bilinear interpolation, clipped to the plane, over the points' rows only."""
    h, w = ok_f.shape
    if h < 2 or w < 2:
        return np.ones(i.shape, dtype=bool)
    i0 = np.clip(np.floor(i), 0, h - 2).astype(np.intp)
    j0 = np.clip(np.floor(j), 0, w - 2).astype(np.intp)
    lo, hi = int(i0.min(initial=0)), int(i0.max(initial=0)) + 2
    good = ok_f[lo:hi] >= 1.0
    cell = good[:-1, :-1] & good[1:, :-1] & good[:-1, 1:] & good[1:, 1:]
    return ~cell[i0 - lo, j0]


def strip(data_f: np.ndarray, ok_f: np.ndarray, plane, ox, oy, roll, s, t):
    """Resample the plane on the line frame: values shape (len(t), len(s)), NaN where any
    interpolation neighbour is invalid. ``s, t`` in sensor px from origin (ox, oy)."""
    ss, tt = np.meshgrid(s, t)
    return resample_line_frame(data_f, ok_f, plane, ox, oy, roll, ss, tt)
