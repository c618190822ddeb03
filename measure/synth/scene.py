"""The scene: the round table with the checker tape on its rim, the room above it, the gray
wall with its smooth uneven light, and the bracket target; the radiance each sends along
world rays (docs/conventions.md: world x0 forward at pan 0, y0 left, z up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from measure.synth.camera import forward_left_up, to_world
from measure.synth.common import DEG, SynthError, wrap_rad
from measure.synth.coverage import black_coverage, box_coverage

__all__ = ["Scene", "WallField", "bracket_radiance", "rim_hit", "tape_radiance",
           "wall_radiance"]


@dataclass(frozen=True)
class Scene:
    """The round table, the checker tape, the wall and the bracket target.

    Attributes
    ----------
    table_diameter_m, square_deg, tape_height_mm : float
        The protocol's table (tape on its rim at lens height), square size and tape height.
    phase_deg : float
        φ₀: world table azimuth of edge k = 0 (edges at φ₀ + k·square).
    pupil_offset_mm : float
        Entrance pupil ahead (+) of the table centre along the optical axis, mm.
    pupil_walk_mm : float
        The pupil's walk with field angle (non-central fisheyes): rays at field angle θ
        leave from d + pupil_walk_mm·(1 − cos θ) ahead of the centre, mm.
    tilt_deg : float
        The camera's tilt off horizontal (+ up) when it looks at the tape, degrees.
    pupil_in_manifest : bool
        False: ``make_session`` leaves ``pupil_offset_mm`` out of the manifest (the offset
        is then unknown to the pipeline; truth.json has it).
    (A table or a tape that differs from the protocol: give the true ``table_diameter_m``
    and ``square_deg`` (:func:`rig_errors`); the manifest names the nominal protocol.)
    wall_unevenness : float
        Peak relative amplitude of the wall's smooth lighting field (0.2: ±20 %).
    flicker : float
        Per-image gain 1 + U(−flicker, flicker).
    black_reflectance, white_reflectance, wall_reflectance, table_reflectance,
    room_reflectance : float
        Reflectances (times the light level give radiance).
    light_level : float
        Illuminance scale of tape and wall.
    specks : int
        Number of small dark specks on the wall (0 = none).
    glare : float
        Peak relative amplitude of a few soft glare spots on the wall (0 = none).
    seed : int
        Seed of the wall's random phases (fixed in the world for all images).
    """

    table_diameter_m: float = 1.05
    square_deg: float = 2.0
    tape_height_mm: float = 18.0
    phase_deg: float = 0.37
    pupil_offset_mm: float = 0.0
    wall_unevenness: float = 0.2
    flicker: float = 0.03
    black_reflectance: float = 0.04
    white_reflectance: float = 0.85
    wall_reflectance: float = 0.6
    table_reflectance: float = 0.3
    room_reflectance: float = 0.15
    light_level: float = 1.0
    specks: int = 0
    glare: float = 0.0
    seed: int = 1
    pupil_walk_mm: float = 0.0
    tilt_deg: float = 0.0
    pupil_in_manifest: bool = True

    def __post_init__(self):
        if not self.table_diameter_m > 0:
            raise SynthError("scene table_diameter_m must be > 0")
        if abs(self.pupil_offset_mm) >= 500 * self.table_diameter_m:
            raise SynthError("scene pupil_offset_mm must lie inside the table")
        if not self.square_deg > 0:
            raise SynthError("scene square_deg must be > 0")
        if not 0 <= self.wall_unevenness < 1:
            raise SynthError("scene wall_unevenness must be in [0, 1)")
        if not 0 <= self.flicker < 1:
            raise SynthError("scene flicker must be in [0, 1)")

    @property
    def radius_m(self) -> float:
        return self.table_diameter_m / 2


class WallField:
    """The wall's smooth lighting: 1 + U·w(v) over world unit vectors v, |w| ≤ 1."""

    def __init__(self, scene: Scene, *, n_terms: int = 5):
        rng = np.random.default_rng(scene.seed)
        self.k = rng.normal(size=(n_terms, 3))
        self.k *= rng.uniform(0.6, 1.6, size=(n_terms, 1)) / np.linalg.norm(self.k, axis=1,
                                                                              keepdims=True)
        self.phase = rng.uniform(0, 2 * np.pi, size=n_terms)
        amp = rng.uniform(0.5, 1.0, size=n_terms)
        self.amp = amp / amp.sum()
        self.u = scene.wall_unevenness
        self.specks = rng.normal(size=(scene.specks, 3))
        self.specks /= np.maximum(np.linalg.norm(self.specks, axis=1, keepdims=True), 1e-12)
        self.glare_dirs = rng.normal(size=(3, 3))
        self.glare_dirs /= np.linalg.norm(self.glare_dirs, axis=1, keepdims=True)
        self.glare = scene.glare

    def __call__(self, v):  # v shape (..., 3) world (forward0, left0, up)
        w = np.cos(v @ (2.0 * self.k.T) + self.phase) @ self.amp
        out = 1.0 + self.u * w
        for g in self.glare_dirs if self.glare > 0 else ():
            out += self.glare * np.exp(-(1 - v @ g) / 0.002)
        for sp in self.specks:
            out *= 1 - 0.6 * np.exp(-(1 - v @ sp) / 2e-5)
        return out


_Z_MARGIN_MM = 12.0   # tape AA is computed within h + this (≫ a sub-sample's extent in z)


def rig_errors(scene: Scene, *, table_error_mm: float = 0.0, tape_scale_error: float = 0.0,
               nominal_table_m: float = 1.05, nominal_square_deg: float = 2.0) -> Scene:
    """``scene`` on a table ``table_error_mm`` larger than the protocol's, with a tape printed
    ``tape_scale_error`` too large for the nominal table: each square then spans
    Δ·(1 + s)·D/(D + δD) of the true table's azimuth.

    Examples
    --------
    >>> sc = rig_errors(Scene(), table_error_mm=2.0, tape_scale_error=0.005)
    >>> round(sc.table_diameter_m, 3), round(sc.square_deg, 5)
    (1.052, 2.00618)
    """
    d_true = nominal_table_m + table_error_mm / 1000.0
    square = nominal_square_deg * (1 + tape_scale_error) * nominal_table_m / d_true
    return replace(scene, table_diameter_m=d_true, square_deg=square)


def rim_hit(scene, fwd, left, up, pan_rad):
    """World table azimuth ψ (rad) and height z (mm) where rays from the pupil at
    (d, 0, 0) (forward, left, up; metres) meet the rim cylinder of radius R."""
    R = scene.radius_m
    dd = scene.pupil_offset_mm / 1000.0
    if scene.pupil_walk_mm:  # the pupil walks forward with the ray's field angle
        cos_th = fwd / np.sqrt(fwd * fwd + left * left + up * up)
        dd = dd + scene.pupil_walk_mm / 1000.0 * (1.0 - cos_th)
    dz = 0.0
    if scene.tilt_deg:      # the camera pitched up by τ: rays and pupil to the level frame
        c, s = math.cos(scene.tilt_deg * DEG), math.sin(scene.tilt_deg * DEG)
        fwd, up = fwd * c - up * s, fwd * s + up * c
        dd, dz = dd * c, dd * s
    a = fwd * fwd + left * left
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-dd * fwd + np.sqrt(dd * dd * fwd * fwd - a * (dd * dd - R * R))) / a
    t = np.where(a > 1e-15, t, 1e6)
    z_mm = (dz + t * up) * 1000.0
    psi = np.arctan2(t * left, dd + t * fwd) + pan_rad
    return psi, z_mm


def tape_radiance(scene, model, xs, ys, fwd, left, up, pan_rad, wall, sample_px):
    """Radiance seen along (forward, left, up) of sub-samples at sensor points (xs, ys):
    the ray meets the rim cylinder about the table centre (exact for any pupil offset);
    there the checker tape (|z| ≤ h), the room above it, the table's edge below it."""
    psi, z_mm = rim_hit(scene, fwd, left, up, pan_rad)
    h = scene.tape_height_mm / 2
    out = np.where(z_mm > 0, 0.0, scene.table_reflectance)
    near = np.abs(z_mm) < h + _Z_MARGIN_MM
    if near.any():
        xn, yn, pn, zn = xs[near], ys[near], psi[near], z_mm[near]
        step = 0.5 * sample_px
        diffs = []
        for dx, dy in ((step, 0.0), (0.0, step)):
            pp, zp = rim_hit(scene, *forward_left_up(model, xn + dx, yn + dy), pan_rad)
            pm, zm = rim_hit(scene, *forward_left_up(model, xn - dx, yn - dy), pan_rad)
            diffs.append((wrap_rad(pp - pm), zp - zm))
        du = np.hypot(diffs[0][0], diffs[1][0]) / DEG / scene.square_deg
        dz = np.hypot(diffs[0][1], diffs[1][1])
        u = (wrap_rad(pn) / DEG - scene.phase_deg) / scene.square_deg   # in squares
        cov_tape = box_coverage(-h, h, zn, dz)
        cov_above = box_coverage(h, np.inf, zn, dz)
        cov_below = 1.0 - cov_tape - cov_above
        black = black_coverage(u, du)
        tape = scene.black_reflectance * black + scene.white_reflectance * (1 - black)
        out[near] = cov_tape * tape + cov_below * scene.table_reflectance
        above = np.where(near, 0.0, (z_mm > 0).astype(float))
        above[near] = cov_above
    else:
        above = (z_mm > 0).astype(float)
    ia = above > 0
    if ia.any():
        v = to_world(fwd[ia], left[ia], up[ia], pan_rad)
        room = scene.room_reflectance * wall(v) * (1 + 0.15 * np.cos(9 * v[..., 0] + 1.3)
                                                    * np.cos(7 * v[..., 2]))
        out[ia] += above[ia] * room
    near_tape = np.zeros(xs.shape, bool)
    if near.any():   # a boundary within 3 samples (only those need supersampling)
        nt = np.abs(np.abs(zn) - h) < 3 * dz + 1e-9
        nt |= np.abs(zn) < h + 3 * dz            # the checker edges: the whole tape
        near_tape[near] = nt
    return scene.light_level * out, near_tape


def wall_radiance(scene: Scene, v, wall: WallField):
    """The gray wall's radiance along world unit vectors ``v`` (shape (..., 3))."""
    return scene.light_level * scene.wall_reflectance * wall(v)


def bracket_radiance(scene, v, wall):
    """A wide smooth range: the wall times a gradient of 9 stops across the world's
    left-right (smooth, so no hard edge needs anti-aliasing) and 1.5 stops up-down."""
    horiz = v[..., 1]                                         # −1 (right) … +1 (left)
    stops = -4.5 * (1 - horiz) + 0.75 * v[..., 2]
    return 2.0 * scene.light_level * wall(v) * np.exp2(stops)
