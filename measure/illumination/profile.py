"""The stage's result: IlluminationProfile and WallMap, the references, and the estimates.

Also the continuation of F past the measured reach to the field stop's half-intensity
edge (:func:`extrapolated_rows`): linear in log F from the reach, the neglected curvature
added to the interval.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from measure.table import Columns

__all__ = ["CORE_FIELD_DEG", "MAX_EXTRAPOLATION_DEG", "NONRAW_SYSTEMATIC", "STOP_TOLERANCE_DEG",
           "IlluminationProfile", "WallMap", "reference_cos4", "reference_ftheta"]

CORE_FIELD_DEG = 60.0     # the wall must be told from the lens at least this far out

#: Type-B standard uncertainty of F on pictures linearised by a recovered camera response
#: (JPEG, TIFF, film scans): the rms error of the pipeline's RI on such rendered sessions of
#: benchmarks/sweep_sessions.py, 0.12 percentage points (raw sessions: 0.015, none added),
#: where the intervals alone covered the truth in 85 % of 95 % intervals. The response's
#: error between the codes of the rim and of the centre is not in the wall fit's noise.
NONRAW_SYSTEMATIC = 0.0012

#: The field stop's half-intensity angle may be this far below an angle that is still
#: continued to (the stop's position is known to a fraction of a pixel).
STOP_TOLERANCE_DEG = 0.1
#: At most this far past the measured reach of either half of the horizon (the stop margin
#: is ~5 px: 1–2° on the paper's lenses at 1000–2000 px; a half that the frame cuts ends
#: farther from the stop, and nothing is continued there).
MAX_EXTRAPOLATION_DEG = 2.0


@dataclass(frozen=True)
class WallMap:
    """The wall's estimated relative radiance on a grid of world directions (for a figure).

    Attributes
    ----------
    azimuth_deg : ndarray, shape (n,)
        World azimuth ψ (to the left positive), degrees.
    elevation_deg : ndarray, shape (m,)
        Elevation e (up positive), degrees.
    relative : ndarray, shape (m, n)
        W / median(W) over the observed directions; NaN where no image saw the wall.
    """

    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray
    relative: np.ndarray


@dataclass(frozen=True)
class IlluminationProfile:
    """Relative illumination F(θ) of the lens, the wall removed (one stage result).

    Attributes
    ----------
    theta_deg : ndarray, shape (M,)
        Field-angle grid, 0 to ``reach_deg``, degrees.
    relative, ci68, ci95 : ndarray, shapes (M,), (M, 2), (M, 2)
        F on the grid (fraction of the on-axis irradiance) with its 68 % / 95 % intervals.
    left, right : ndarray, shape (M,)
        Each half's own falloff (image left = camera's left, φ > 0); NaN beyond that
        half's reach.
    reach_deg : float
        The largest field angle measured (degrees).
    at_angles : dict[str, dict | None]
        ``{"80": estimate, ...}`` at the requested angles; None beyond ``reach_deg``.
    left_right_difference : dict[str, dict | None]
        Estimates of F_left − F_right at the requested angles (None beyond either reach).
    wall : WallMap or None
        The wall's estimated relative radiance (None for an uncorrected result).
    gains : ndarray, shape (N,)
        Per-image gains g_i (geometric mean 1).
    table_columns : measure.table.Columns
        ``illumination.csv``: theta_deg, value, ci68_lo, ci68_hi, ci95_lo, ci95_hi, left, right.
        The same as a DataFrame is :attr:`table` (made on first use: a run never imports
        pandas).
    block : dict
        The ``illumination`` block of results.json (CONTRACT.md, plus left_right_difference,
        gains, method, corrected).
    notes : tuple of str
    cos4, ftheta : ndarray, shape (M,)
        References on the grid: cos⁴θ and the ideal f-theta falloff cosθ·sinθ/θ (both
        clipped at 0 beyond 90°).
    corrected : bool
        False for an uncorrected result (the wall assumed uniform).
    method : str
    diagnostics : dict
        Sample counts, residual scale, timings; provenance for the report.
    """

    theta_deg: np.ndarray
    relative: np.ndarray
    ci68: np.ndarray
    ci95: np.ndarray
    left: np.ndarray
    right: np.ndarray
    reach_deg: float
    at_angles: dict
    left_right_difference: dict
    wall: WallMap | None
    gains: np.ndarray
    table_columns: Columns
    block: dict
    notes: tuple
    cos4: np.ndarray
    ftheta: np.ndarray
    corrected: bool = True
    method: str = ""
    diagnostics: dict = field(default_factory=dict)

    @functools.cached_property
    def table(self):
        """:attr:`table_columns` as a pandas DataFrame."""
        return self.table_columns.to_frame()

    def __getstate__(self):  # pickled without the DataFrame (a cache entry needs no pandas)
        return {k: v for k, v in self.__dict__.items() if k != "table"}


def reference_cos4(theta_rad):
    """cos⁴θ, set to 0 beyond 90° (the rectilinear reference)."""
    th = np.asarray(theta_rad, dtype=np.float64)
    return np.where(th < np.pi / 2, np.cos(np.minimum(th, np.pi / 2)) ** 4, 0.0)


def reference_ftheta(theta_rad):
    """The ideal f-theta falloff cosθ·sinθ/θ (1 on the axis), set to 0 beyond 90°."""
    th = np.asarray(theta_rad, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(th > 1e-8, np.cos(th) * np.sin(th) / np.where(th > 1e-8, th, 1.0), 1.0)
    return np.where(th < np.pi / 2, v, 0.0)


def extrapolated_rows(design, beta: np.ndarray, reach: float, theta: np.ndarray):
    """Rows giving f(θ) ≈ f(reach) + f′(reach)·(θ − reach), and the neglected curvature.

    Parameters
    ----------
    design : measure.illumination.design.Design
        The fit's design (its ``f_matrix`` gives the rows of log F).
    beta : ndarray, shape (p,)
        The fitted coefficients.
    reach : float
        Where the fit's data end (rad).
    theta : ndarray, shape (m,)
        Field angles past the reach (rad).

    Returns
    -------
    rows : ndarray, shape (m, p)
        Linear in β, so the sandwich covariance gives their σ.
    curvature : ndarray, shape (m,)
        |½·f″(reach)·(θ − reach)²| per angle (log units), added to the σ.
    """
    h = math.radians(0.25)
    m0, m1, m2 = design.f_matrix(np.array([reach, reach - h, reach - 2 * h]))
    slope = (m0 - m1) / h
    d = np.asarray(theta, dtype=np.float64) - reach
    rows = m0[None, :] + d[:, None] * slope[None, :]
    f2 = float((m0 - 2 * m1 + m2) @ beta) / h ** 2
    return rows, np.abs(0.5 * f2 * d ** 2)


def estimate(value, ci68, ci95) -> dict:
    """One results.json estimate: value with its 68 % and 95 % intervals."""
    return {"value": float(value), "ci68": [float(ci68[0]), float(ci68[1])],
            "ci95": [float(ci95[0]), float(ci95[1])]}

