"""The mapping posterior from points at known angles: an all-sky camera calibrated on stars.

A point list (``[[points]]`` of session.toml, ``docs/points.md``) gives image positions
(x, y) of directions known in the world by their azimuth and altitude. The model
projects each world direction through

1. the world frame ENU (East, North, Up); azimuth A is measured **from north through east**
   (the astronomical convention of the star charts the points come from), altitude h up
   from the horizon: d = (cos h·sin A, cos h·cos A, sin h);
2. the camera orientation, three angles: ``tilt_a_rad`` (about the camera's x axis),
   ``tilt_b_rad`` (about its y axis) and ``roll_rad`` (about the optical axis), applied to
   a base orientation that looks at the zenith with north at the image top and east at the
   image left (a sky seen from below, not mirrored): camera X = west, Y = south, Z = up.
   R = R_z(roll) · R_y(b) · R_x(a) · B. Near the zenith (a = b = 0) this is regular, unlike
   an (azimuth, tilt) pair of angles. The axis tilt from the zenith is acos(R[2, 2]);
3. the radial mapping r(θ; f, α) of ``measure.model.radius`` (signed α) about the centre
   (cx, cy), x = cx ± r·X/ρ, y = cy + r·Y/ρ (ρ = √(X² + Y²)); the sign is − for a mirrored
   image (both handednesses are fitted, the better kept).

The likelihood is robust: each point is a Gaussian (isotropic, σ px) inlier with
probability 1 − ε or a misidentification spread uniformly over the frame with probability ε.
A least-squares start (``scipy.optimize.least_squares``, soft-L1 loss, several starting
rolls and two starting axes, both handednesses) feeds an ``emcee`` ensemble that runs
until the chain is 50 autocorrelation times long (else ``converged=False`` with a note).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from measure.errors import PointsError, StageError
from measure.model import CameraModel, radius, radius_derivative
from measure.results import estimate

__all__ = ["PARAM_NAMES", "EquidistantFit", "PointsPosterior", "camera_coordinates",
           "fit_equidistant_reference", "fit_points", "point_directions",
           "project_directions", "read_points_csv", "rotation_world_to_camera"]

PARAM_NAMES = ("f_px", "alpha", "centre_x_px", "centre_y_px", "roll_rad", "tilt_a_rad",
               "tilt_b_rad", "ln_sigma_px", "outlier_fraction")
_N_GEOM = 7
MIN_POINTS = 6
_ALPHA_BOUNDS = (-2.0, 2.0)
_LN_SIGMA_BOUNDS = (math.log(0.01), math.log(100.0))
_EPS_MAX = 0.5
_REQUIRED = ("x_px", "y_px", "azimuth_deg", "altitude_deg")
# base orientation: camera X = west, Y = south, Z = up (rows: camera axes in ENU)
_BASE = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------- input
def read_points_csv(path: str | Path) -> pd.DataFrame:
    """Read a point list: columns ``x_px, y_px, azimuth_deg, altitude_deg[, name]``.

    Pixel (0, 0) is the centre of the top-left pixel; azimuth from north through east,
    altitude above the horizon, both in degrees.

    Parameters
    ----------
    path : str or Path
        The CSV file (a header row, one row per point).

    Returns
    -------
    pandas.DataFrame
        Columns ``name`` (str, unique; ``"1"``, ``"2"``, ... where the file has none),
        ``x_px, y_px, azimuth_deg, altitude_deg`` (float64), in file order.

    Raises
    ------
    PointsError
        One line naming the file: missing file or column, a value that is not a finite
        number, an altitude outside [−90, 90], duplicate names, fewer than 6 points.
    """
    path = Path(path)
    if not path.is_file():
        raise PointsError(f"{path}: point list not found")
    try:
        raw = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True,
                          encoding="utf-8-sig")  # a spreadsheet's byte-order mark is dropped
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise PointsError(f"{path}: not a readable CSV file ({exc})") from None
    raw.columns = [str(c).strip() for c in raw.columns]
    missing = [c for c in _REQUIRED if c not in raw.columns]
    if missing:
        raise PointsError(f"{path}: missing column(s) {', '.join(missing)} "
                          f"(need {','.join(_REQUIRED)}[,name]; found {','.join(raw.columns)})")
    out = pd.DataFrame()
    if "name" in raw.columns:
        names = [str(s).strip() for s in raw["name"]]
    else:
        names = [str(i + 1) for i in range(len(raw))]
    for i, nm in enumerate(names):
        if not nm:
            names[i] = str(i + 1)
    out["name"] = names
    for col in _REQUIRED:
        vals = pd.to_numeric(raw[col].str.strip(), errors="coerce").to_numpy(np.float64)
        bad = np.flatnonzero(~np.isfinite(vals))
        if bad.size:
            i = int(bad[0])
            raise PointsError(f"{path}: {col} of row {i + 2} ({names[i]}) is not a finite "
                              f"number: {raw[col].iloc[i]!r}")
        out[col] = vals
    alt = out["altitude_deg"].to_numpy()
    bad = np.flatnonzero((alt < -90) | (alt > 90))
    if bad.size:
        i = int(bad[0])
        raise PointsError(f"{path}: altitude_deg of row {i + 2} ({names[i]}) is {alt[i]:g}, "
                          "outside [-90, 90]")
    dup = out["name"][out["name"].duplicated()]
    if len(dup):
        raise PointsError(f"{path}: point name {dup.iloc[0]!r} appears more than once")
    if len(out) < MIN_POINTS:
        raise PointsError(f"{path}: {len(out)} point(s); the fit needs at least {MIN_POINTS}")
    return out


# ---------------------------------------------------------------------------- geometry
def point_directions(azimuth_deg, altitude_deg) -> np.ndarray:
    """World unit vectors (East, North, Up) of directions at azimuth (from north through
    east) and altitude, degrees; returns shape ``broadcast.shape + (3,)``.

    >>> np.round(point_directions(90.0, 0.0), 12).tolist()   # due east on the horizon
    [1.0, 0.0, 0.0]
    """
    a = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
    h = np.radians(np.asarray(altitude_deg, dtype=np.float64))
    ch = np.cos(h)
    return np.stack(np.broadcast_arrays(ch * np.sin(a), ch * np.cos(a), np.sin(h)), axis=-1)


def rotation_world_to_camera(roll_rad, tilt_a_rad, tilt_b_rad) -> np.ndarray:
    """R = R_z(roll)·R_y(b)·R_x(a)·B, world ENU → camera (X right, Y down, Z the axis).

    Arguments broadcast; returns shape ``broadcast.shape + (3, 3)``. At zero angles the
    camera looks at the zenith with north at the image top and east at the image left.
    """
    r, a, b = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                    for v in (roll_rad, tilt_a_rad, tilt_b_rad)))
    cr, sr, ca, sa, cb, sb = np.cos(r), np.sin(r), np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    one, zero = np.ones_like(r), np.zeros_like(r)
    rz = np.stack([np.stack([cr, -sr, zero], -1), np.stack([sr, cr, zero], -1),
                   np.stack([zero, zero, one], -1)], -2)
    ry = np.stack([np.stack([cb, zero, sb], -1), np.stack([zero, one, zero], -1),
                   np.stack([-sb, zero, cb], -1)], -2)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, ca, -sa], -1),
                   np.stack([zero, sa, ca], -1)], -2)
    return rz @ ry @ rx @ _BASE


def camera_coordinates(angles, directions) -> np.ndarray:
    """Camera-frame coordinates of world directions for rows of (roll, a, b), radians.

    ``angles`` shape (W, 3), ``directions`` shape (N, 3) → shape (3, W, N) (X, Y, Z);
    the same as ``rotation_world_to_camera(...) @ d``, written out for speed.
    """
    ang = np.atleast_2d(np.asarray(angles, dtype=np.float64))
    db = np.asarray(directions, dtype=np.float64) @ _BASE.T  # shape (N, 3)
    r, a, b = (ang[:, k:k + 1] for k in range(3))
    ca, sa, cb, sb, cr, sr = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(r), np.sin(r)
    x0, y0, z0 = db[:, 0], db[:, 1], db[:, 2]
    y1 = ca * y0 - sa * z0                  # R_x(a)
    z1 = sa * y0 + ca * z0
    x2 = cb * x0 + sb * z1                  # R_y(b)
    z2 = -sb * x0 + cb * z1
    x3 = cr * x2 - sr * y1                  # R_z(roll)
    y3 = sr * x2 + cr * y1
    return np.stack([x3, y3, z2])


def project_directions(params, directions, *, mirrored: bool):
    """Pixel positions of world directions for geometric parameter vectors.

    Parameters
    ----------
    params : array_like, shape (7,) or (W, 7)
        ``f_px, alpha, centre_x_px, centre_y_px, roll_rad, tilt_a_rad, tilt_b_rad``.
    directions : array_like, shape (N, 3)
        World unit vectors (East, North, Up).
    mirrored : bool
        True for a mirrored image (x measured the other way round the centre).

    Returns
    -------
    xy : ndarray, shape (W, N, 2) (or (N, 2) for 1-D ``params``)
        Predicted pixels. For α > 0 a field angle beyond the monotonic branch π/(2α)
        is clipped to it (the largest radius f/α).
    theta : ndarray, shape (W, N) (or (N,))
        Field angles (rad) from the optical axis.
    """
    p = np.asarray(params, dtype=np.float64)
    single = p.ndim == 1
    p = np.atleast_2d(p)
    px, py, theta = _project_xy(p, directions, mirrored)
    xy = np.stack([px, py], axis=-1)
    if single:
        return xy[0], theta[0]
    return xy, theta


def _project_xy(p, directions, mirrored):
    """x, y, θ each shape (W, N) for parameter rows p, shape (W, ≥ 7)."""
    x, y, z = camera_coordinates(p[:, 4:7], directions)
    if mirrored:
        x = -x
    rho = np.hypot(x, y)
    theta = np.arctan2(rho, z)
    alpha = p[:, 1:2]
    pos = alpha > 0
    lim = np.where(pos, np.pi / 2 / np.where(pos, alpha, 1.0), np.inf)
    r = radius(np.minimum(theta, lim), p[:, 0:1], alpha)
    k = r / np.where(rho > 0, rho, np.inf)
    return p[:, 2:3] + k * x, p[:, 3:4] + k * y, theta


# ---------------------------------------------------------------------------- likelihood
@dataclass(frozen=True)
class _Problem:
    xy: np.ndarray          # shape (N, 2) observed pixels
    dirs: np.ndarray        # shape (N, 3) world directions
    mirrored: bool
    ln_area: float          # log of the area (px²) the outlier density is spread over

    def log_prob(self, p: np.ndarray) -> np.ndarray:
        """Log posterior (up to a constant) of parameter vectors, shape (W, 9) → (W,)."""
        p = np.atleast_2d(p)
        out = np.full(p.shape[0], -np.inf)
        ok = ((p[:, 0] > 0) & (p[:, 1] > _ALPHA_BOUNDS[0]) & (p[:, 1] < _ALPHA_BOUNDS[1])
              & (np.abs(p[:, 5]) < np.pi) & (np.abs(p[:, 6]) < np.pi / 2)
              & (p[:, 7] > _LN_SIGMA_BOUNDS[0]) & (p[:, 7] < _LN_SIGMA_BOUNDS[1])
              & (p[:, 8] >= 0) & (p[:, 8] < _EPS_MAX) & np.all(np.isfinite(p), axis=1))
        if not ok.any():
            return out
        out[ok] = self.log_like(p[ok])
        return out

    def per_point(self, p: np.ndarray):
        """Per-point log inlier and log outlier terms, each shape (W, N)."""
        px, py, _ = _project_xy(p, self.dirs, self.mirrored)
        d2 = (px - self.xy[:, 0]) ** 2 + (py - self.xy[:, 1]) ** 2  # shape (W, N)
        ln_s = p[:, 7:8]
        eps = p[:, 8:9]
        with np.errstate(divide="ignore"):
            ln_in = np.log1p(-eps) - np.log(2 * np.pi) - 2 * ln_s - 0.5 * d2 * np.exp(-2 * ln_s)
            ln_out = np.log(eps) - self.ln_area
        return ln_in, np.broadcast_to(ln_out, ln_in.shape)

    def log_like(self, p: np.ndarray) -> np.ndarray:
        ln_in, ln_out = self.per_point(p)
        return np.sum(np.logaddexp(ln_in, ln_out), axis=1)


# ---------------------------------------------------------------------------- result
@dataclass(frozen=True)
class PointsPosterior:
    """The posterior of the mapping from a point list.

    Attributes
    ----------
    param_names : tuple of str
        Names of the columns of ``samples`` (:data:`PARAM_NAMES`).
    samples : ndarray, shape (n, 9)
        Thinned posterior samples after burn-in (f in px, angles in rad).
    converged : bool
        The production chain is at least 50 autocorrelation times long.
    tau : float
        Largest integrated autocorrelation time over the parameters, steps.
    n_steps : int
        Production steps per walker (after burn-in).
    block : dict
        The ``mapping`` block of results.json (docs/points.md).
    table : pandas.DataFrame
        ``points.csv``: name, x_px, y_px, azimuth_deg, altitude_deg, theta_deg,
        pred_x_px, pred_y_px, residual_px, outlier_probability, outlier.
    mirrored : bool
        The handedness kept.
    camera : CameraModel
        Centre, f_px and α at the posterior median (roll 0: the rotation is ``rotation``);
        it maps camera-frame directions (X flipped where mirrored) to pixels.
    rotation : ndarray, shape (3, 3)
        World (ENU) → camera rotation at the posterior median.
    delta_log_like_handedness : float
        Best robust log likelihood of the kept handedness minus that of the other.
    notes : tuple of str
    """

    param_names: tuple[str, ...]
    samples: np.ndarray
    converged: bool
    tau: float
    n_steps: int
    block: dict[str, Any]
    table: pd.DataFrame
    mirrored: bool
    camera: CameraModel
    rotation: np.ndarray
    delta_log_like_handedness: float
    notes: tuple[str, ...] = field(default_factory=tuple)


# ---------------------------------------------------------------------------- fitting
def _axis_angles(axis_base: np.ndarray) -> tuple[float, float]:
    """Tilt angles (a, b) whose camera axis is the given unit vector of the base frame.

    The axis in the base frame is R_x(a)ᵀ·R_y(b)ᵀ·e_z = (−sin b, sin a·cos b, cos a·cos b).
    """
    vx, vy, vz = axis_base
    b = math.asin(float(np.clip(-vx, -1.0, 1.0)))
    a = math.atan2(float(vy), float(vz))
    return a, b


def _start_f(xy, dirs, p_geom, mirrored):
    """f_px so that the equidistant map fits the points' radii about the start centre."""
    rot = rotation_world_to_camera(p_geom[4], p_geom[5], p_geom[6])
    dc = dirs @ rot.T
    theta = np.arctan2(np.hypot(dc[:, 0], dc[:, 1]), dc[:, 2])
    rr = np.hypot(xy[:, 0] - p_geom[2], xy[:, 1] - p_geom[3])
    use = theta > np.radians(3)
    if not use.any():
        return float(np.median(rr) + 1.0)
    return float(np.median(rr[use] / theta[use]))


def _least_squares(xy, dirs, mirrored, starts, f_scale_px):
    """Robust least squares (soft-L1) from each start; the best result (or None)."""
    from scipy.optimize import least_squares

    lo = np.array([1e-6, _ALPHA_BOUNDS[0] + 1e-6, -np.inf, -np.inf, -np.inf, -np.pi + 1e-6,
                   -np.pi / 2 + 1e-6])
    hi = np.array([np.inf, _ALPHA_BOUNDS[1] - 1e-6, np.inf, np.inf, np.inf, np.pi - 1e-6,
                   np.pi / 2 - 1e-6])

    def run(q0, free):
        """LS over the parameters ``free`` (indices), the others held at q0."""
        free = np.asarray(free)

        def full(v):
            q = np.broadcast_to(q0, (*v.shape[:-1], 7)).copy()
            q[..., free] = v
            return q

        def resid(v):
            pred, _ = project_directions(full(v), dirs, mirrored=mirrored)
            return (pred - xy).ravel()

        def jac(v):  # all forward differences in one vectorised projection
            h = 1e-7 * np.maximum(np.abs(v), 1.0)
            vv = np.vstack([v, v + np.diag(h)])
            pred, _ = project_directions(full(vv), dirs, mirrored=mirrored)
            return ((pred[1:] - pred[0]).reshape(len(v), -1) / h[:, None]).T

        return least_squares(resid, np.clip(q0[free], lo[free] + 1e-9, hi[free] - 1e-9),
                             jac=jac, loss="soft_l1", f_scale=f_scale_px, x_scale="jac",
                             bounds=(lo[free], hi[free]), max_nfev=300), full

    best = None
    for q0 in starts:
        try:
            # α held at 0 first (orientation, centre and scale), then everything free
            r1, full1 = run(q0, [0, 2, 3, 4, 5, 6])
            r2, full2 = run(full1(r1.x), list(range(7)))
        except (ValueError, np.linalg.LinAlgError):
            continue
        if best is None or r2.cost < best[0]:
            best = (r2.cost, full2(r2.x))
    return best


def _fit_noise(problem: _Problem, q_geom: np.ndarray) -> tuple[np.ndarray, float]:
    """(ln σ, ε) maximising the robust likelihood at fixed geometry; returns (p9, lnL)."""
    from scipy.optimize import minimize

    lo, hi = _LN_SIGMA_BOUNDS[0] + 1e-6, _LN_SIGMA_BOUNDS[1] - 1e-6

    def unpack(v):
        return np.r_[q_geom, np.clip(v[0], lo, hi), _EPS_MAX / (1 + math.exp(-v[1]))]

    def nll(v):
        lp = problem.log_like(unpack(v)[None])[0]
        return -lp if np.isfinite(lp) else 1e300

    pred, _ = project_directions(q_geom, problem.dirs, mirrored=problem.mirrored)
    res = np.hypot(*(pred - problem.xy).T)
    s0 = float(np.clip(np.median(res) / 1.1774, math.exp(lo), math.exp(hi)))  # Rayleigh
    best = None
    for e0 in (0.02, 0.1, 0.3):
        v0 = np.array([math.log(s0), math.log(e0 / (_EPS_MAX - e0))])
        r = minimize(nll, v0, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6})
        if best is None or r.fun < best.fun:
            best = r
    p = unpack(best.x)
    return p, float(problem.log_like(p[None])[0])


def _cov_scales(problem: _Problem, p: np.ndarray) -> np.ndarray:
    """1-σ scales of the parameters from a numerical Hessian of the inlier residuals."""
    pred0, _ = project_directions(p[:_N_GEOM], problem.dirs, mirrored=problem.mirrored)
    ln_in, ln_out = problem.per_point(p[None])
    w = np.exp(ln_in[0] - np.logaddexp(ln_in[0], ln_out[0]))  # inlier weights
    sig = math.exp(p[7])
    jac = np.empty((pred0.size, _N_GEOM))
    for k in range(_N_GEOM):
        h = 1e-6 * max(abs(p[k]), 1.0)
        q = p[:_N_GEOM].copy()
        q[k] += h
        pk, _ = project_directions(q, problem.dirs, mirrored=problem.mirrored)
        jac[:, k] = ((pk - pred0) / h).ravel()
    jw = jac * np.repeat(np.sqrt(w), 2)[:, None] / sig
    scales = np.full(p.size, 1e-3)
    try:
        cov = np.linalg.pinv(jw.T @ jw)
        scales[:_N_GEOM] = np.sqrt(np.clip(np.diag(cov), 1e-16, None))
    except np.linalg.LinAlgError:
        scales[:_N_GEOM] = 1e-4 * np.maximum(np.abs(p[:_N_GEOM]), 1.0)
    n_in = max(float(w.sum()), 2.0)
    scales[7] = 1 / math.sqrt(2 * n_in)
    scales[8] = max(0.3 * math.sqrt(max(p[8], 1e-3) / len(w)), 1e-3)
    return scales


def _starts(xy, dirs, mirrored, width_px, height_px, *, n_rolls, keep):
    """Starting vectors: two axes (zenith; the mean point direction), a grid of rolls
    scored by their equidistant residuals, the ``keep`` best rolls of each axis."""
    if width_px is not None and height_px is not None:
        c0 = np.array([(width_px - 1) / 2, (height_px - 1) / 2])
    else:
        c0 = xy.mean(axis=0)
    mean_dir = dirs.mean(axis=0)
    axes = [(0.0, 0.0)]
    if np.linalg.norm(mean_dir) > 1e-6:
        a, b = _axis_angles(_BASE @ (mean_dir / np.linalg.norm(mean_dir)))
        if math.hypot(a, b) > np.radians(5):
            axes.append((a, b))
    starts = []
    for a, b in axes:
        q = np.array([1.0, 0.0, c0[0], c0[1], 0.0, a, b])
        q[0] = _start_f(xy, dirs, q, mirrored)
        grid = np.tile(q, (n_rolls, 1))
        grid[:, 4] = np.linspace(0, 2 * np.pi, n_rolls, endpoint=False)
        pred, _ = project_directions(grid, dirs, mirrored=mirrored)
        d = np.hypot(*np.moveaxis(pred - xy, -1, 0))  # shape (n_rolls, N)
        score = np.median(d, axis=1)
        starts += [grid[i] for i in np.argsort(score)[:keep]]
    return starts


def fit_points(table: pd.DataFrame, *, pixel_pitch_mm: float, width_px: int | None = None,
               height_px: int | None = None, seed: int = 0, n_walkers: int = 36,
               n_burn: int = 400, max_steps: int = 30000, min_tau_multiple: float = 50.0,
               n_rolls: int = 24, source_file: str = "points") -> PointsPosterior:
    """Fit f, α, the centre and the camera orientation to points at known directions.

    Parameters
    ----------
    table : pandas.DataFrame
        As :func:`read_points_csv` returns (columns name, x_px, y_px, azimuth_deg,
        altitude_deg); not modified.
    pixel_pitch_mm : float
        Sensor pixel pitch, mm (f in mm = f_px · pitch).
    width_px, height_px : int, optional
        Frame size; the start centre is the frame centre and the outlier density is
        uniform over the frame. Without them: the points' centroid and their bounding
        box (grown by half on each side).
    seed : int
        Seed of the sampler (``np.random.default_rng``).
    n_walkers, n_burn, max_steps : int
        Ensemble size, burn-in steps, most production steps per walker.
    min_tau_multiple : float
        Production length needed, in autocorrelation times, for ``converged``.
    n_rolls : int
        Rolls tried (equally spaced) per starting axis and handedness; the two with the
        smallest median residual start a least-squares fit.
    source_file : str
        Name of the point list for messages.

    Returns
    -------
    PointsPosterior

    Raises
    ------
    PointsError
        Bad arguments (pitch, frame size, too few points).
    StageError
        No least-squares start converged.
    """
    _check_arguments(table, pixel_pitch_mm, width_px, height_px, source_file)
    notes: list[str] = []
    xy, dirs, ln_area = _observations(table, width_px, height_px, notes)
    rng = np.random.default_rng(seed)
    # -- least-squares starts, both handednesses; keep the better by robust likelihood
    best = _best_handedness(xy, dirs, ln_area, width_px, height_px, n_rolls=n_rolls,
                            source_file=source_file, notes=notes)
    # -- emcee from a ball about the optimum
    p0 = _walker_ball(best.problem, best.p_map, n_walkers, rng)
    chain = _sample(best.problem, p0, rng, n_burn=n_burn, max_steps=max_steps,
                    min_tau_multiple=min_tau_multiple, notes=notes)
    return _summarise(chain.samples, best.problem, table, xy, best.mirrored, pixel_pitch_mm,
                      chain.converged, chain.tau, chain.n_steps, best.dlnl, notes)


@dataclass(frozen=True)
class _Handedness:
    """The handedness kept: its problem, robust optimum and lead in log likelihood."""

    problem: _Problem
    p_map: np.ndarray       # shape (9,): the robust optimum (:data:`PARAM_NAMES`)
    mirrored: bool
    dlnl: float             # its best log likelihood minus the other's (inf: no other)


@dataclass(frozen=True)
class _Chain:
    """emcee's production chain, thinned and flat."""

    samples: np.ndarray     # shape (n, 9)
    tau: float              # largest integrated autocorrelation time, steps
    n_steps: int            # production steps per walker
    converged: bool


def _check_arguments(table: pd.DataFrame, pixel_pitch_mm, width_px, height_px,
                     source_file: str) -> None:
    """:func:`fit_points`' arguments checked: one :class:`PointsError` line each."""
    if not (isinstance(pixel_pitch_mm, (int, float)) and math.isfinite(pixel_pitch_mm)
            and pixel_pitch_mm > 0):
        raise PointsError(f"pixel_pitch_mm must be a finite number > 0 (got {pixel_pitch_mm!r})")
    for nm, v in (("width_px", width_px), ("height_px", height_px)):
        if v is not None and not (isinstance(v, (int, np.integer)) and v > 0):
            raise PointsError(f"{nm} must be a positive integer (got {v!r})")
    for col in ("name", *_REQUIRED):
        if col not in table.columns:
            raise PointsError(f"{source_file}: point table lacks column {col!r}")
    if len(table) < MIN_POINTS:
        raise PointsError(f"{source_file}: {len(table)} point(s); the fit needs at least "
                          f"{MIN_POINTS}")


def _observations(table: pd.DataFrame, width_px, height_px, notes: list[str]):
    """The points' pixels (N, 2), world directions (N, 3) and the log of the area (px²)
    the outlier density is spread over: the frame, else the points' bounding box ×2."""
    xy = table[["x_px", "y_px"]].to_numpy(np.float64).copy()  # shape (N, 2)
    dirs = point_directions(table["azimuth_deg"].to_numpy(), table["altitude_deg"].to_numpy())
    if width_px is not None and height_px is not None:
        ln_area = math.log(float(width_px) * float(height_px))
    else:
        span = np.ptp(xy, axis=0) * 2.0 + 10.0
        ln_area = math.log(float(span[0] * span[1]))
        notes.append("no frame size given: outliers spread over the points' bounding box x2")
    return xy, dirs, ln_area


def _best_handedness(xy, dirs, ln_area: float, width_px, height_px, *, n_rolls: int,
                     source_file: str, notes: list[str]) -> _Handedness:
    """Least squares from the starts of each handedness, the noise fitted; the better kept
    by robust likelihood (noted, with a warning where the two are within 5)."""
    f_scale = 2.0
    cands = []
    for mirrored in (False, True):
        starts = _starts(xy, dirs, mirrored, width_px, height_px, n_rolls=n_rolls, keep=2)
        best = _least_squares(xy, dirs, mirrored, starts, f_scale)
        if best is None:
            continue
        prob = _Problem(xy, dirs, mirrored, ln_area)
        p9, lnl = _fit_noise(prob, best[1])
        cands.append((lnl, mirrored, p9, prob))
    if not cands:
        raise StageError(f"{source_file}: no least-squares start converged")
    cands.sort(key=lambda c: -c[0])
    lnl, mirrored, p_map, prob = cands[0]
    dlnl = float(lnl - cands[1][0]) if len(cands) > 1 else float("inf")
    notes.append(f"handedness: {'mirrored' if mirrored else 'not mirrored'} "
                 f"(robust log likelihood better by {dlnl:.1f} than the other)")
    if dlnl < 5:
        notes.append("the two handednesses fit almost equally well: the choice is uncertain")
    return _Handedness(prob, p_map, mirrored, dlnl)


def _walker_ball(prob: _Problem, p_map: np.ndarray, n_walkers: int,
                 rng: np.random.Generator) -> np.ndarray:
    """The walkers' start, shape (W, 9): a ball about the optimum (W ≥ 2·9 + 2), each
    walker outside the support redrawn closer (up to 100 times)."""
    scales = _cov_scales(prob, p_map)
    ndim = len(PARAM_NAMES)
    n_walkers = max(int(n_walkers), 2 * ndim + 2)
    p0 = p_map + 0.1 * scales * rng.standard_normal((n_walkers, ndim))
    p0[:, 8] = np.clip(np.abs(p0[:, 8]), 1e-4, _EPS_MAX - 1e-3)
    for i in range(n_walkers):
        tries = 0
        while not np.isfinite(prob.log_prob(p0[i][None])[0]) and tries < 100:
            p0[i] = p_map + 0.01 * scales * rng.standard_normal(ndim)
            p0[i, 8] = min(abs(p0[i, 8]), _EPS_MAX - 1e-3)
            tries += 1
    return p0


def _sample(prob: _Problem, p0: np.ndarray, rng: np.random.Generator, *, n_burn: int,
            max_steps: int, min_tau_multiple: float, notes: list[str]) -> _Chain:
    """emcee from ``p0``: burn-in, then production in chunks until ``min_tau_multiple``
    autocorrelation times or ``max_steps`` (noted where not converged); thinned by τ/2."""
    from measure.mapping._emcee import emcee

    n_walkers, ndim = p0.shape
    # differential-evolution moves (emcee's suggested mixture): τ ≈ 30 steps here against
    # ≈ 100 for the default stretch move on the same posterior (f, α and centre correlate)
    moves = [(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)]
    sampler = emcee.EnsembleSampler(n_walkers, ndim, prob.log_prob, vectorize=True,
                                    moves=moves)
    sampler.random_state = np.random.RandomState(int(rng.integers(2**31))).get_state()
    state = sampler.run_mcmc(p0, n_burn, progress=False)
    sampler.reset()
    chunk = min(1500, int(max_steps))
    n_steps = 0
    tau = float("inf")
    while n_steps < max_steps:
        state = sampler.run_mcmc(state, chunk, progress=False)
        n_steps += chunk
        tau = float(np.max(emcee.autocorr.integrated_time(sampler.get_chain(), tol=0)))
        if n_steps >= min_tau_multiple * tau:
            break
        # jump close to the length needed, within the budget
        chunk = int(min(max(min_tau_multiple * tau * 1.1 - n_steps, 500), max_steps - n_steps))
        if chunk <= 0:
            break
    converged = bool(np.isfinite(tau) and n_steps >= min_tau_multiple * tau)
    if not converged:
        notes.append(f"posterior not converged: {n_steps} steps are "
                     f"{n_steps / max(tau, 1e-9):.0f} autocorrelation times (tau {tau:.0f}; "
                     f"need {min_tau_multiple:g})")
    thin = max(1, int(tau / 2)) if np.isfinite(tau) else 1
    samples = sampler.get_chain(thin=thin, flat=True)  # shape (n, 9)
    return _Chain(samples, tau, n_steps, converged)


def _summarise(samples, prob, table, xy, mirrored, pitch, converged, tau, n_steps, dlnl,
               notes) -> PointsPosterior:
    """The result: ``points.csv`` at the median, the results block, the camera."""
    med = np.median(samples, axis=0)
    pred, theta = project_directions(med[:_N_GEOM], prob.dirs, mirrored=mirrored)
    res = np.hypot(*(pred - xy).T)
    # outlier probability: posterior mean over (a subset of) the samples
    sub = samples[np.linspace(0, len(samples) - 1, min(len(samples), 2000)).astype(int)]
    ln_in, ln_out = prob.per_point(sub)
    p_out = np.mean(np.exp(ln_out - np.logaddexp(ln_in, ln_out)), axis=0)
    flag = p_out > 0.5
    names = [str(s) for s in table["name"]]
    out_table = pd.DataFrame({
        "name": names, "x_px": xy[:, 0], "y_px": xy[:, 1],
        "azimuth_deg": table["azimuth_deg"].to_numpy(np.float64),
        "altitude_deg": table["altitude_deg"].to_numpy(np.float64),
        "theta_deg": np.degrees(theta), "pred_x_px": pred[:, 0], "pred_y_px": pred[:, 1],
        "residual_px": res, "outlier_probability": p_out, "outlier": flag})

    f_px, alpha = samples[:, 0], samples[:, 1]
    f_mm = f_px * pitch
    rot = rotation_world_to_camera(samples[:, 4], samples[:, 5], samples[:, 6])
    tilt_deg = np.degrees(np.arccos(np.clip(rot[:, 2, 2], -1, 1)))
    alpha_med = float(np.median(alpha))
    c_mm = None
    if alpha_med > 0:
        pos = alpha > 0
        c_mm = estimate(f_mm[pos] / alpha[pos])
    reach_deg = float(np.max(np.degrees(theta[~flag]))) if (~flag).any() else 0.0
    sq = None
    if reach_deg >= 90.0:
        r90 = radius(np.pi / 2, f_px, alpha)
        r88 = radius(np.radians(88), f_px, alpha)
        r1 = radius(np.radians(1), f_px, alpha)
        sq = estimate((r90 - r88) / (2 * r1))
    deriv = estimate(radius_derivative(np.pi / 2, f_px, alpha) / f_px)
    rms = float(np.sqrt(np.mean(res[~flag] ** 2))) if (~flag).any() else float("nan")
    block = {
        "focal_length_mm": estimate(f_mm), "alpha": estimate(alpha), "c_mm": c_mm,
        "compression_90": {"square": sq, "derivative": deriv},
        "axis_tilt_deg": estimate(tilt_deg),
        "centre_x_px": estimate(samples[:, 2]), "centre_y_px": estimate(samples[:, 3]),
        "outliers": [n for n, f in zip(names, flag, strict=True) if f],
        "points_used": int((~flag).sum()),
        "point_residual_rms_px": rms if math.isfinite(rms) else None,
        "point_reach_deg": reach_deg,
        "mirrored": bool(mirrored), "points": "points.csv", "source": "points",
    }
    camera = CameraModel(centre_x_px=float(med[2]), centre_y_px=float(med[3]), roll_rad=0.0,
                         f_px=float(med[0]), alpha=float(med[1]))
    return PointsPosterior(param_names=PARAM_NAMES, samples=samples, converged=converged,
                           tau=float(tau), n_steps=int(n_steps), block=block, table=out_table,
                           mirrored=bool(mirrored), camera=camera,
                           rotation=rotation_world_to_camera(med[4], med[5], med[6]),
                           delta_log_like_handedness=float(dlnl), notes=tuple(notes))


# ---------------------------------------------------------------------------- reference
@dataclass(frozen=True)
class EquidistantFit:
    """The four-parameter equidistant fit all-sky star calibrations use (a comparison).

    r = f·z about the centre, z the zenith angle (the axis at the zenith), one rotation
    about the axis, no mirroring; ordinary least squares over every point.

    Attributes
    ----------
    f_px : float
        Scale, px per radian; ``k_px_per_deg`` the same per degree.
    centre_x_px, centre_y_px : float
        The zenith in the image (0-based pixels).
    rotation_deg : float
        The source's rotation angle: a star at azimuth A appears at
        (cx − r·sin(A + rot), cy − r·cos(A + rot)); equal to −``roll_rad`` of this module.
    residual_px : ndarray, shape (N,)
        Distance of each point from its prediction.
    rms_px : float
        Root-mean-square residual over all points.
    """

    f_px: float
    k_px_per_deg: float
    centre_x_px: float
    centre_y_px: float
    rotation_deg: float
    residual_px: np.ndarray
    rms_px: float


def fit_equidistant_reference(table: pd.DataFrame, *, width_px: int | None = None,
                              height_px: int | None = None,
                              exclude: tuple[str, ...] = ()) -> EquidistantFit:
    """Fit the zenith-pointing equidistant model (f, cx, cy, rotation) by least squares.

    Parameters
    ----------
    table : pandas.DataFrame
        Columns name, x_px, y_px, azimuth_deg, altitude_deg.
    width_px, height_px : int, optional
        Frame size (the start centre is its middle; else the points' centroid).
    exclude : tuple of str
        Names of points left out of the fit (their residuals are still reported).
    """
    from scipy.optimize import least_squares

    xy = table[["x_px", "y_px"]].to_numpy(np.float64)
    dirs = point_directions(table["azimuth_deg"].to_numpy(), table["altitude_deg"].to_numpy())
    use = ~np.isin(np.asarray(table["name"], dtype=str), np.asarray(exclude, dtype=str))

    def full(v):
        return np.array([v[0], 0.0, v[1], v[2], v[3], 0.0, 0.0])

    def resid(v):
        pred, _ = project_directions(full(v), dirs[use], mirrored=False)
        return (pred - xy[use]).ravel()

    starts = _starts(xy, dirs, False, width_px, height_px, n_rolls=36, keep=2)
    best = None
    for q in starts:
        if abs(q[5]) + abs(q[6]) > 0:
            continue
        r = least_squares(resid, np.array([q[0], q[2], q[3], q[4]]), x_scale="jac")
        if best is None or r.cost < best.cost:
            best = r
    v = best.x
    pred, _ = project_directions(full(v), dirs, mirrored=False)
    res = np.hypot(*(pred - xy).T)
    rot = (-math.degrees(v[3]) + 180.0) % 360.0 - 180.0
    return EquidistantFit(f_px=float(v[0]), k_px_per_deg=float(v[0]) * math.pi / 180,
                          centre_x_px=float(v[1]), centre_y_px=float(v[2]), rotation_deg=rot,
                          residual_px=res, rms_px=float(np.sqrt(np.mean(res[use] ** 2))))
