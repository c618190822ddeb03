"""The tape's forward model: where edge k of the checker tape falls along the tape line.

Edge ``k`` sits at table azimuth φ₀ + Δ·k (Δ the square, 2° in the paper's protocol). In
image *i*, panned by p_i, its relative azimuth is φ = φ₀ + Δ·k − p_i (camera-left
positive); seen from the entrance pupil d ahead of the table centre (table radius R) its
signed field angle is

    θ = atan2(R·sin φ, R·cos φ − d)

(with the pupil's walk w of a non-central fisheye, the ray at field angle θ leaves from
d + w·(1 − cos θ) ahead of the centre, and θ solves that equation with d + w·(1 − cos θ)
for d: :func:`signed_theta`), and its position along the tape line (``EdgeSet.s_px``,
+ toward (cos roll, sin roll)) is

    s = s_c,i − r_px(θ),      r_px(θ) = f_px·g(θ; α) = (f_mm / pitch)·radius(θ, 1, α),

an odd function of θ (camera-left edges have s < s_c for a roll within ±90°).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from measure.model import radius

__all__ = ["ALPHA_BOUNDS", "WALK_ITERATIONS", "Geometry", "SyntheticEdgeSet", "edge_positions_px",
           "signed_theta", "synthetic_edge_sets"]

ALPHA_BOUNDS = (-1.0, 1.2)        # prior support of α (uniform)


@dataclass(frozen=True)
class Geometry:
    """The rig as the fit takes it: square (rad), table radius (mm), pupil offset (mm)."""

    square_rad: float
    table_radius_mm: float
    pupil_offset_mm: float

    @property
    def gain(self) -> float:
        """dθ/dφ on the axis: R/(R − d)."""
        return self.table_radius_mm / (self.table_radius_mm - self.pupil_offset_mm)


@dataclass(frozen=True)
class SyntheticEdgeSet:
    """Stand-in with exactly the fields of ``measure.mapping.edges.EdgeSet``."""

    image: str
    channel: str
    origin_x_px: float
    origin_y_px: float
    roll_rad: float
    s_px: np.ndarray        # shape (N,)
    sigma_px: np.ndarray    # shape (N,)
    polarity: np.ndarray    # shape (N,)
    contrast: np.ndarray    # shape (N,)


#: Fixed-point steps of the walk's field angle: each step shrinks the error by about
#: |w|·sin θ·sin φ / R (0.02 at w = 10 mm on a 525 mm table), so five leave < 1e-9 rad
#: for |w| ≤ 20 mm and < 1e-6 rad at the walk's support bound (0.1 R).
WALK_ITERATIONS = 5


def signed_theta(phi_rad, table_radius_mm, pupil_offset_mm, pupil_walk_mm=0.0):
    """Signed field angle (rad) of rim azimuth φ seen from the pupil d ahead of the centre.

    With a walk w ≠ 0 the ray at field angle θ leaves from d + w·(1 − cos θ) ahead of the
    centre (the renderer's convention, ``measure.synth.Scene.pupil_walk_mm``): θ solves
    θ = atan2(R sin φ, R cos φ − d − w·(1 − cos θ)), iterated from the walk-free angle
    (:data:`WALK_ITERATIONS` steps, a contraction).

    Broadcasts: ``pupil_offset_mm`` and ``pupil_walk_mm`` may be arrays (one per walker,
    shape (W, 1)).

    Examples
    --------
    >>> round(float(signed_theta(math.pi / 2, 525.0, 10.0)), 6)    # atan2(R, −d) > 90°
    1.589842
    >>> round(float(signed_theta(math.pi / 2, 525.0, 10.0, 5.0)), 6)   # d + w·(1 − cos θ)
    1.599634
    """
    s = table_radius_mm * np.sin(phi_rad)
    c = table_radius_mm * np.cos(phi_rad) - pupil_offset_mm
    theta = np.arctan2(s, c)
    if np.ndim(pupil_walk_mm) == 0 and float(pupil_walk_mm) == 0.0:
        return theta
    for _ in range(WALK_ITERATIONS):
        theta = np.arctan2(s, c - pupil_walk_mm * (1.0 - np.cos(theta)))
    return theta


def edge_positions_px(k, *, phase_rad: float, f_px: float, alpha: float, s_c_px: float,
                      square_rad: float, table_radius_mm: float,
                      pupil_offset_mm: float = 0.0, pupil_walk_mm: float = 0.0) -> np.ndarray:
    """Position s (px) along the tape line of edges ``k`` in one image.

    Parameters
    ----------
    k : array_like of int
        Edge labels; edge k is at relative azimuth φ = phase_rad + square_rad·k.
    phase_rad : float
        Relative azimuth of edge 0 in this image (φ₀ − pan), radians.
    f_px, alpha : float
        Paraxial focal length (px) and signed mapping parameter.
    s_c_px : float
        Image centre along the line, px from the EdgeSet's origin.
    square_rad, table_radius_mm, pupil_offset_mm : float
        Square size (rad), table radius (mm), entrance pupil ahead of the centre (mm).
    pupil_walk_mm : float
        The pupil's walk with field angle: rays at θ leave from d + w·(1 − cos θ) (mm).

    Returns
    -------
    ndarray, shape of ``k``

    Examples
    --------
    >>> s = edge_positions_px([-1, 0, 1], phase_rad=0.0, f_px=500.0, alpha=0.0, s_c_px=3.0,
    ...                       square_rad=np.radians(2), table_radius_mm=525.0)
    >>> np.round(s, 3).tolist()
    [20.453, 3.0, -14.453]
    """
    phi = phase_rad + square_rad * np.asarray(k, dtype=np.float64)
    theta = signed_theta(phi, table_radius_mm, pupil_offset_mm, pupil_walk_mm)
    return s_c_px - np.asarray(radius(theta, f_px, alpha))


def predict(k, x, geo: Geometry):
    """Positions of edges ``k`` for x = (f_px, α, s_c, phase) under ``geo``."""
    f_px, alpha, s_c, phase = x
    return edge_positions_px(k, phase_rad=phase, f_px=f_px, alpha=alpha, s_c_px=s_c,
                             square_rad=geo.square_rad, table_radius_mm=geo.table_radius_mm,
                             pupil_offset_mm=geo.pupil_offset_mm)


def synthetic_edge_sets(*, f_mm: float, alpha: float, pixel_pitch_mm: float,
                        table_radius_mm: float = 525.0, square_deg: float = 2.0,
                        pupil_offset_mm: float = 0.0, pupil_walk_mm: float = 0.0,
                        phi0_deg: float = 0.37,
                        pans_deg: Sequence[float] = (0.0,),
                        centre_s_px: Sequence[float] | None = None,
                        roll_deg: Sequence[float] | None = None, noise_px: float = 0.02,
                        max_theta_deg: float = 100.0, s_range_px: tuple[float, float] | None = None,
                        channel: str = "green", seed: int = 0) -> list[SyntheticEdgeSet]:
    """Edge lists drawn from this module's forward model (tests and benchmarks).

    Every edge with |θ| ≤ ``max_theta_deg`` on the monotonic branch (and inside
    ``s_range_px`` from the origin, if given) is kept; positions get Gaussian noise whose
    per-edge σ is ``noise_px`` × U(0.7, 1.3) (and ``sigma_px`` states it exactly). The
    renderer (``measure.synth``) is the independent check; this one is exact by design.

    Returns
    -------
    list of SyntheticEdgeSet, one per pan, each sorted by s.
    """
    rng = np.random.default_rng(seed)
    n = len(pans_deg)
    centre_s_px = [rng.uniform(-6, 6) for _ in range(n)] if centre_s_px is None else centre_s_px
    roll_deg = [0.0] * n if roll_deg is None else roll_deg
    sq = math.radians(square_deg)
    f_px = f_mm / pixel_pitch_mm
    out = []
    for i, pan in enumerate(pans_deg):
        phase = math.radians(phi0_deg - pan)
        kmax = math.ceil((math.radians(max_theta_deg) + abs(phase)) / sq) + 3
        k = np.arange(-kmax, kmax + 1)
        theta = signed_theta(phase + sq * k, table_radius_mm, pupil_offset_mm, pupil_walk_mm)
        ok = np.abs(theta) <= math.radians(max_theta_deg) + 1e-12
        if alpha > 0:
            ok &= alpha * np.abs(theta) < 0.98 * math.pi / 2
        k = k[ok]
        s_true = edge_positions_px(k, phase_rad=phase, f_px=f_px, alpha=alpha,
                                   s_c_px=centre_s_px[i], square_rad=sq,
                                   table_radius_mm=table_radius_mm,
                                   pupil_offset_mm=pupil_offset_mm, pupil_walk_mm=pupil_walk_mm)
        if s_range_px is not None:
            keep = (s_true >= s_range_px[0]) & (s_true <= s_range_px[1])
            k, s_true = k[keep], s_true[keep]
        sigma = noise_px * rng.uniform(0.7, 1.3, k.size)
        s = s_true + rng.normal(0.0, 1.0, k.size) * sigma
        pol = np.where(k % 2 == 0, 1, -1).astype(np.int8)
        order = np.argsort(s)
        roll = math.radians(roll_deg[i])
        out.append(SyntheticEdgeSet(image=f"mapping/m{i:02d}.tif", channel=channel,
                                    origin_x_px=1000.0, origin_y_px=656.0, roll_rad=roll,
                                    s_px=s[order], sigma_px=sigma[order], polarity=pol[order],
                                    contrast=np.ones(k.size)))
    return out
