"""Synthetic star fields: points at known directions seen by a (tilted) fisheye camera.

Part of the public synthetic-data API (tests, docs and benchmarks use it). Directions are
drawn uniformly over the sky above ``min_altitude_deg``, projected through the model of
:mod:`measure.points` (the same orientation angles, mapping and handedness), kept where
they land inside the frame and the field, jittered by Gaussian pixel noise, and a few
of them are given the wrong catalogue direction (a swapped pair and/or random stars), as
a hand identification of stars can.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from measure.errors import PointsError
from measure.mapping.points import point_directions, project_directions

__all__ = ["star_field"]

_MIN_WRONG_SEP_DEG = 5.0  # a wrong identification is at least this far from the truth


def _sep_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angles between unit vectors, degrees."""
    return np.degrees(np.arccos(np.clip(np.sum(u * v, axis=-1), -1, 1)))


def _altaz(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth from north through east, altitude) of ENU unit vectors, degrees."""
    az = np.degrees(np.arctan2(d[..., 0], d[..., 1])) % 360.0
    alt = np.degrees(np.arcsin(np.clip(d[..., 2], -1, 1)))
    return az, alt


def _random_sky(rng, n, min_alt_deg):
    """n directions uniform on the sphere above ``min_alt_deg``, shape (n, 3)."""
    z = rng.uniform(math.sin(math.radians(min_alt_deg)), 1.0, n)
    az = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - z * z)
    return np.stack([s * np.sin(az), s * np.cos(az), z], axis=-1)


def star_field(*, n: int = 40, f_mm: float, alpha: float, pixel_pitch_mm: float,
               width_px: int, height_px: int, tilt_deg: float = 0.0,
               tilt_azimuth_deg: float | None = None, roll_deg: float | None = None,
               centre_offset_px: tuple[float, float] = (0.0, 0.0), noise_px: float = 0.5,
               n_wrong: int = 3, mirrored: bool = False, min_altitude_deg: float = 5.0,
               max_field_deg: float = 90.0, seed: int = 0
               ) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Render a star list with analytic truth.

    Parameters
    ----------
    n : int
        Number of points (stars) in the list, wrong ones included.
    f_mm, alpha : float
        Paraxial focal length (mm) and signed mapping parameter.
    pixel_pitch_mm : float
        Pixel pitch, mm.
    width_px, height_px : int
        Frame size; pixel (0, 0) is the centre of the top-left pixel.
    tilt_deg : float
        Angle of the optical axis from the zenith, degrees.
    tilt_azimuth_deg : float, optional
        Azimuth (from north through east) the axis leans toward; random if None.
    roll_deg : float, optional
        Rotation about the optical axis (``roll_rad`` of :mod:`measure.points`); random
        if None.
    centre_offset_px : (float, float)
        Image centre minus frame centre ((width − 1)/2, (height − 1)/2), px.
    noise_px : float
        Standard deviation of the Gaussian position noise per coordinate, px.
    n_wrong : int
        Misidentified points: the first two (when n_wrong ≥ 2) swap their catalogue
        directions, the others get a random catalogue direction; each wrong direction is
        at least 5° from the true one.
    mirrored : bool
        Render a mirrored image.
    min_altitude_deg, max_field_deg : float
        Stars lie above this altitude and within this field angle of the axis.
    seed : int
        ``np.random.default_rng`` seed.

    Returns
    -------
    table : pandas.DataFrame
        As :func:`measure.points.read_points_csv` gives: name, x_px, y_px, azimuth_deg,
        altitude_deg (the catalogue directions, wrong ones included).
    truth : dict
        f_mm, f_px, alpha, centre_x_px, centre_y_px, tilt_deg, tilt_azimuth_deg, roll_deg,
        params (the 7 geometric parameters of :func:`measure.points.project_directions`),
        mirrored, noise_px, wrong (names), theta_deg (true field angles, per row).

    Examples
    --------
    >>> t, truth = star_field(f_mm=8.0, alpha=0.5, pixel_pitch_mm=0.0084, width_px=2832,
    ...                       height_px=2832, seed=1)
    >>> len(t), len(truth["wrong"])
    (40, 3)
    """
    if n < 6 or n_wrong < 0 or n_wrong > n // 2:
        raise PointsError(f"star_field: need n >= 6 and 0 <= n_wrong <= n/2 "
                          f"(got n={n}, n_wrong={n_wrong})")
    if not (f_mm > 0 and pixel_pitch_mm > 0 and width_px > 0 and height_px > 0):
        raise PointsError("star_field: f_mm, pixel_pitch_mm, width_px, height_px must be > 0")
    rng = np.random.default_rng(seed)
    f_px = f_mm / pixel_pitch_mm
    if tilt_azimuth_deg is None:
        tilt_azimuth_deg = float(rng.uniform(0, 360))
    if roll_deg is None:
        roll_deg = float(rng.uniform(-180, 180))
    params = _camera_params(f_px, alpha, width_px, height_px, tilt_deg=tilt_deg,
                            tilt_azimuth_deg=tilt_azimuth_deg, roll_deg=roll_deg,
                            centre_offset_px=centre_offset_px)
    true_dirs = _visible_directions(rng, params, n, alpha=alpha, width_px=width_px,
                                    height_px=height_px, mirrored=mirrored,
                                    min_altitude_deg=min_altitude_deg,
                                    max_field_deg=max_field_deg)
    xy, theta = project_directions(params, true_dirs, mirrored=mirrored)
    xy = xy + noise_px * rng.standard_normal(xy.shape)
    cat, wrong = _misidentify(rng, true_dirs, n_wrong, min_altitude_deg)
    az, alt = _altaz(cat)
    names = [f"S{i + 1:03d}" for i in range(n)]
    table = pd.DataFrame({"name": names, "x_px": xy[:, 0], "y_px": xy[:, 1],
                          "azimuth_deg": az, "altitude_deg": alt})
    truth = {"f_mm": float(f_mm), "f_px": float(f_px), "alpha": float(alpha),
             "centre_x_px": float(params[2]), "centre_y_px": float(params[3]),
             "tilt_deg": float(tilt_deg),
             "tilt_azimuth_deg": float(tilt_azimuth_deg), "roll_deg": float(roll_deg),
             "params": params, "mirrored": bool(mirrored), "noise_px": float(noise_px),
             "wrong": sorted(names[i] for i in wrong), "theta_deg": np.degrees(theta)}
    return table, truth


def _camera_params(f_px: float, alpha: float, width_px: int, height_px: int, *,
                   tilt_deg: float, tilt_azimuth_deg: float, roll_deg: float,
                   centre_offset_px: tuple[float, float]) -> np.ndarray:
    """The 7 geometric parameters of :func:`measure.mapping.points.project_directions`:
    the tilt angles (a, b) whose axis leans by ``tilt_deg`` toward ``tilt_azimuth_deg``."""
    axis_world = point_directions(tilt_azimuth_deg, 90.0 - tilt_deg)
    vb = np.array([-axis_world[0], -axis_world[1], axis_world[2]])  # base frame: X=W, Y=S
    b = math.asin(float(np.clip(-vb[0], -1, 1)))
    a = math.atan2(float(vb[1]), float(vb[2]))
    cx = (width_px - 1) / 2 + float(centre_offset_px[0])
    cy = (height_px - 1) / 2 + float(centre_offset_px[1])
    return np.array([f_px, alpha, cx, cy, math.radians(roll_deg), a, b])


def _visible_directions(rng, params: np.ndarray, n: int, *, alpha: float, width_px: int,
                        height_px: int, mirrored: bool, min_altitude_deg: float,
                        max_field_deg: float) -> np.ndarray:
    """``n`` sky directions, shape (n, 3), that land inside the frame and the field (on
    the monotonic branch), drawn in batches of 4n (at most 200)."""
    kept = np.empty((0, 3))
    for _ in range(200):
        cand = _random_sky(rng, 4 * n, min_altitude_deg)
        xy, theta = project_directions(params, cand, mirrored=mirrored)
        lim = math.pi / (2 * alpha) if alpha > 0 else math.inf
        ok = ((np.degrees(theta) <= max_field_deg) & (theta < lim)
              & (xy[:, 0] >= 0) & (xy[:, 0] <= width_px - 1)
              & (xy[:, 1] >= 0) & (xy[:, 1] <= height_px - 1))
        kept = np.concatenate([kept, cand[ok]])
        if len(kept) >= n:
            break
    if len(kept) < n:
        raise PointsError("star_field: too few directions land in the frame "
                          "(frame too small for the field?)")
    return kept[:n]


def _misidentify(rng, true_dirs: np.ndarray, n_wrong: int, min_altitude_deg: float):
    """The catalogue directions, shape (n, 3), ``n_wrong`` of them wrong: a swapped pair
    (where the two are far enough apart), the others random stars at least
    :data:`_MIN_WRONG_SEP_DEG` from the truth. Returns (directions, the wrong rows)."""
    n = len(true_dirs)
    cat = true_dirs.copy()
    wrong = rng.choice(n, size=n_wrong, replace=False) if n_wrong else np.array([], int)
    start = 0
    if n_wrong >= 2 and _sep_deg(true_dirs[wrong[0]], true_dirs[wrong[1]]) >= _MIN_WRONG_SEP_DEG:
        cat[wrong[0]], cat[wrong[1]] = true_dirs[wrong[1]], true_dirs[wrong[0]]
        start = 2
    for i in wrong[start:]:
        while True:
            d = _random_sky(rng, 1, min_altitude_deg)[0]
            if _sep_deg(d, true_dirs[i]) >= _MIN_WRONG_SEP_DEG:
                cat[i] = d
                break
    return cat, wrong
