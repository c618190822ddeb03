"""The physically based renderer of whole round-table sessions, with an analytic ``truth.json``.

Scene, lens and camera follow docs/conventions.md. A frame is rendered at s×s supersampling
with analytic anti-aliasing of every hard boundary inside each sub-sample (checker edges,
the tape's top and bottom, the field stop), blurred by a Gaussian PSF on the supersampled
grid, and box-averaged down to sensor pixels; the result is the noise-free image
irradiance per channel (:func:`render_linear`). :func:`capture` turns irradiance into the
codes a file holds (shot and read noise, flicker, black/white level, response curve) and
:func:`make_session` writes a whole session (``session.toml`` per CONTRACT.md plus
``truth.json``). Every truth is computed from the model formulas, never measured back.

Because all edges are anti-aliased analytically and the PSF (Gaussian ⊗ pixel box) is
symmetric, the half-level crossing of a rendered checker edge lies at the analytic
position of :func:`edge_truth` (to well below 0.01 px for noise-free images).
"""

from __future__ import annotations

import argparse
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from measure.errors import MeasureError
from measure.model import CameraModel, max_theta, radius, radius_derivative, theta_from_radius

__all__ = [
    "NOMINAL_SHUTTER_S",
    "PAPER_LENSES",
    "Camera",
    "Lens",
    "Scene",
    "SynthError",
    "camera_model",
    "capture",
    "compression_square",
    "configure_parser",
    "edge_truth",
    "make_session",
    "paper_lens",
    "reach_deg",
    "render_linear",
    "response_curve_truth",
    "run_from_args",
    "true_exposure_s",
    "truth",
    "write_dng",
    "write_jpeg",
    "write_tiff16",
]

DEG = math.pi / 180.0
NOMINAL_SHUTTER_S = (0.5, 0.25, 1 / 8, 1 / 15, 1 / 30, 1 / 60, 1 / 125, 1 / 250)
_REFERENCE_F_NUMBER = 5.6      # irradiance scale: E ∝ (5.6 / N)²
_CAPTURE_KINDS = ("dng", "jpeg", "tiff16", "scan16")
_EXTENSIONS = {"dng": ".dng", "jpeg": ".jpg", "tiff16": ".tif", "scan16": ".tif"}
_PREFIX = {"bracket": "b", "mapping": "m", "illumination": "w"}
_RAW_SENSITIVITY = {"red": 0.62, "green": 1.0, "blue": 0.78}  # raw channel sensitivities


class SynthError(MeasureError):
    """A renderer option is invalid (one line naming the option)."""


# --------------------------------------------------------------------------- the lens
def _mirror_knots(knots: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
    k = sorted((float(a), float(v)) for a, v in knots)
    th = np.array([a for a, _ in k])
    va = np.array([v for _, v in k])
    if th[0] != 0.0 or abs(va[0] - 1.0) > 1e-12:
        raise SynthError(f"illumination_knots must start with (0, 1); got {k[0]}")
    if np.any(np.diff(th) <= 0):
        raise SynthError("illumination_knots angles must be distinct")
    # mirror about θ = 0 so that PCHIP has F'(0) = 0 (a smooth maximum on the axis)
    return np.concatenate([-th[:0:-1], th]) * DEG, np.concatenate([va[:0:-1], va])


@dataclass(frozen=True)
class Lens:
    """A fisheye lens: mapping, field stop, aperture, relative illumination, lateral colour.

    Attributes
    ----------
    name : str
        Lens model name (goes into ``session.toml`` [lens] model).
    f_mm : float
        Paraxial focal length, mm.
    alpha : float
        Signed mapping parameter of r = f·sin(αθ)/α (α < 0: the sinh branch).
    field_stop_deg : float
        Half-angle of the field stop, degrees; directions beyond it are dark.
    f_number : float
        Aperture; image irradiance scales as (5.6/N)².
    illumination_knots : tuple of (deg, value)
        Relative illumination F(θ) with F(0) = 1, interpolated by PCHIP (mirrored about 0
        so F'(0) = 0; monotone between monotone knots); held constant beyond the last knot.
    falloff_decentre_px : (float, float)
        The falloff is centred this many sensor px (x, y) away from the mapping centre.
    lateral_color_eps : float or None
        Red is mapped with f·(1 + ε), blue with f·(1 − ε). None: ε such that
        r_red − r_blue = 0.02 mm at 90° (at the field stop when it is below 90°).
    """

    name: str = "synthetic fisheye"
    f_mm: float = 7.958
    alpha: float = 0.46
    field_stop_deg: float = 91.0
    f_number: float = 5.6
    illumination_knots: tuple = ((0.0, 1.0), (40.0, 0.99), (60.0, 0.985), (80.0, 0.97),
                                 (88.0, 0.95), (90.0, 0.74), (95.0, 0.6))
    falloff_decentre_px: tuple = (0.0, 0.0)
    lateral_color_eps: float | None = None

    def __post_init__(self):
        if not (self.f_mm > 0 and math.isfinite(self.f_mm)):
            raise SynthError(f"lens {self.name!r}: f_mm must be > 0 (got {self.f_mm})")
        if not (0 < self.field_stop_deg < 180):
            raise SynthError(f"lens {self.name!r}: field_stop_deg must be in (0, 180)")
        if not self.f_number > 0:
            raise SynthError(f"lens {self.name!r}: f_number must be > 0")
        if self.alpha > 0 and self.field_stop_deg * DEG > max_theta(self.alpha) + 1e-9:
            raise SynthError(f"lens {self.name!r}: field_stop_deg {self.field_stop_deg} beyond "
                             f"the monotonic branch of alpha {self.alpha}")
        _mirror_knots(self.illumination_knots)

    @property
    def c_mm(self) -> float | None:
        """The paper's c = f/α (None for α ≤ 0)."""
        return self.f_mm / self.alpha if self.alpha > 0 else None

    def eps(self) -> float:
        """The lateral-colour ε actually used."""
        if self.lateral_color_eps is not None:
            return float(self.lateral_color_eps)
        th = min(90.0, self.field_stop_deg) * DEG
        return 0.01 / float(radius(th, self.f_mm, self.alpha))

    def relative_illumination(self, theta_rad) -> np.ndarray:
        """F(θ): relative illumination (1 on the axis) at field angles ``theta_rad`` (any shape).

        >>> lens = PAPER_LENSES["nikon-8mm"][0]                      # f/2.8: 80, 73, 64 %
        >>> np.round(lens.relative_illumination(np.radians([0, 80, 88, 90])), 3).tolist()
        [1.0, 0.8, 0.73, 0.64]
        """
        from scipy.interpolate import PchipInterpolator

        th, va = _mirror_knots(self.illumination_knots)
        t = np.abs(np.asarray(theta_rad, dtype=np.float64))
        out = PchipInterpolator(th, va, extrapolate=False)(np.minimum(t, th[-1]))
        return np.where(np.isfinite(t), out, np.nan)


# ------------------------------------------------------------------------- the camera
@dataclass(frozen=True)
class Camera:
    """Sensor and capture.

    Attributes
    ----------
    width_px, height_px : int
        Frame size, pixels.
    pixel_pitch_mm : float
        Sensor pitch (for film: the scan pitch 25.4/dpi), mm.
    centre_offset_px : (float, float)
        Image centre minus the frame centre ((W − 1)/2, (H − 1)/2), px.
    roll_deg : float
        Horizon angle in the image from +x toward +y, degrees.
    capture : str
        "dng", "jpeg", "tiff16" or "scan16" (film scan; camera kind "film-scan").
    read_noise_e, full_well_e : float
        Read noise (electrons rms) and full-well capacity (electrons).
    sensitivity_e : float
        Electrons per unit irradiance per second (E = 1, t = 1/60 s → 0.8 full well).
    raw_bits : int
        ADC depth for DNG (12 or 14).
    black_level : int
        DNG black level (codes).
    blur_sigma_px : float
        Gaussian PSF sigma, px.
    supersample : int
        s of the s×s supersampling.
    noise : bool
        Shot and read noise on/off.
    jpeg_quality : int
        JPEG quality.
    model : str
        Camera model name for ``session.toml``.
    """

    width_px: int = 2000
    height_px: int = 1312
    pixel_pitch_mm: float = 0.0118
    centre_offset_px: tuple = (0.0, 0.0)
    roll_deg: float = 0.0
    capture: str = "jpeg"
    read_noise_e: float = 12.0
    full_well_e: float = 40000.0
    sensitivity_e: float = 40000.0 * 0.8 * 60.0
    raw_bits: int = 12
    black_level: int = 128
    blur_sigma_px: float = 0.7
    supersample: int = 4
    noise: bool = True
    jpeg_quality: int = 95
    model: str = "Nikon D1"

    def __post_init__(self):
        if self.capture not in _CAPTURE_KINDS:
            raise SynthError(f"camera capture must be one of {', '.join(_CAPTURE_KINDS)} "
                             f"(got {self.capture!r})")
        if self.width_px < 8 or self.height_px < 8:
            raise SynthError("camera width_px and height_px must be >= 8")
        if self.capture == "dng" and (self.width_px % 2 or self.height_px % 2):
            raise SynthError("camera width_px and height_px must be even for a Bayer DNG")
        if not self.pixel_pitch_mm > 0:
            raise SynthError("camera pixel_pitch_mm must be > 0")
        if self.raw_bits not in (12, 14, 16):
            raise SynthError(f"camera raw_bits must be 12 or 14 (got {self.raw_bits})")
        if int(self.supersample) < 1:
            raise SynthError("camera supersample must be >= 1")
        if self.blur_sigma_px < 0:
            raise SynthError("camera blur_sigma_px must be >= 0")

    @property
    def kind(self) -> str:
        """"film-scan" for scan16, else "digital"."""
        return "film-scan" if self.capture == "scan16" else "digital"

    @property
    def white_level(self) -> int:
        return (1 << self.raw_bits) - 1

    @property
    def centre_px(self) -> tuple[float, float]:
        return ((self.width_px - 1) / 2 + float(self.centre_offset_px[0]),
                (self.height_px - 1) / 2 + float(self.centre_offset_px[1]))


# -------------------------------------------------------------------------- the scene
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


# ----------------------------------------------------------------------- the geometry
def camera_model(lens: Lens, camera: Camera, *, channel: str = "green") -> CameraModel:
    """The :class:`measure.model.CameraModel` of ``lens`` on ``camera`` (green: f; red and
    blue: f·(1 ± ε), the lateral colour)."""
    scale = {"green": 1.0, "red": 1.0 + lens.eps(), "blue": 1.0 - lens.eps()}
    if channel not in scale:
        raise SynthError(f"channel must be red, green or blue (got {channel!r})")
    cx, cy = camera.centre_px
    return CameraModel(centre_x_px=cx, centre_y_px=cy, roll_rad=camera.roll_deg * DEG,
                       f_px=lens.f_mm * scale[channel] / camera.pixel_pitch_mm,
                       alpha=lens.alpha)


def _wrap_rad(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _box_coverage(lo, hi, centre, width):
    """Fraction of the box [centre ± width/2] inside [lo, hi] (arrays broadcast)."""
    w = np.maximum(width, 1e-12)
    return np.clip((np.minimum(centre + w / 2, hi) - np.maximum(centre - w / 2, lo)) / w, 0, 1)


def _black_integral(u):
    """∫₀ᵘ B, B(u) = 1 where floor(u) is even (black squares), else 0."""
    n = np.floor(u / 2)
    return n + np.minimum(u - 2 * n, 1.0)


def _black_coverage(u, width):
    """Fraction of [u ± width/2] covered by black squares (u in squares)."""
    w = np.maximum(width, 1e-9)
    return (_black_integral(u + w / 2) - _black_integral(u - w / 2)) / w


class _WallField:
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


def _fwd_left_up(model: CameraModel, x, y, theta=None):
    """(forward, left, up) components of the level-frame unit directions of sensor points
    (X right, Y down, Z forward → forward = Z, left = −X, up = −Y); same as
    ``model.directions`` but reusing θ where it is known."""
    ux, uy = model.unrolled_offsets(x, y)
    rr = np.hypot(ux, uy)
    if theta is None:
        theta = theta_from_radius(rr, model.f_px, model.alpha)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(rr > 0, np.sin(theta) / np.where(rr > 0, rr, 1.0), 0.0)
    return np.cos(theta), -k * ux, -k * uy


def _world_vectors(fwd, left, up, pan_rad):
    """Camera (forward, left, up) → world (x0, y0, z) with the pan about the vertical axis."""
    c, s = math.cos(pan_rad), math.sin(pan_rad)
    return np.stack([c * fwd - s * left, s * fwd + c * left, up], axis=-1)


def _render_samples(kind, lens, scene, model, xs, ys, pan_rad, wall, sample_px):
    """Irradiance at flat arrays of sample centres (xs, ys) (sensor px), each sample a box
    of side ``sample_px``; also returns which samples lie near a hard boundary.

    Anti-aliasing widths are the size of one sample in the coordinate of each boundary:
    analytic for the field stop (dθ = sample/r′(θ)), central differences of the
    ray-cylinder hit for the tape (on the samples near the tape only).

    Returns
    -------
    E : ndarray, shape of xs
    near : ndarray of bool, shape of xs
        Within a few samples of the field stop or of the tape.
    """
    out = np.zeros(xs.shape)
    near_out = np.zeros(xs.shape, bool)
    with np.errstate(invalid="ignore"):
        theta_all = model.field_angle(xs, ys)
    stop_rad = lens.field_stop_deg * DEG
    fin = np.isfinite(theta_all)
    dth_all = np.full(xs.shape, np.inf)
    dth_all[fin] = sample_px / (np.abs(radius_derivative(theta_all[fin], model.f_px,
                                                         model.alpha)) + 1e-300)
    near_out[~fin] = True
    near_out[fin] = np.abs(theta_all[fin] - stop_rad) < 3 * dth_all[fin]
    sel = fin & (theta_all - dth_all < stop_rad)
    if not sel.any():
        return out, near_out
    xs, ys, theta, dth = xs[sel], ys[sel], theta_all[sel], dth_all[sel]
    stop = _box_coverage(-np.inf, stop_rad, theta, dth)
    fwd, left, up = _fwd_left_up(model, xs, ys, theta)
    if any(lens.falloff_decentre_px):
        m2 = replace(model, centre_x_px=model.centre_x_px + lens.falloff_decentre_px[0],
                     centre_y_px=model.centre_y_px + lens.falloff_decentre_px[1])
        with np.errstate(invalid="ignore"):
            th_f = m2.field_angle(xs, ys)
        th_f = np.where(np.isfinite(th_f), th_f, stop_rad)
    else:
        th_f = theta
    falloff = np.nan_to_num(lens.relative_illumination(th_f), nan=0.0)
    aperture = (_REFERENCE_F_NUMBER / lens.f_number) ** 2
    if kind == "mapping":
        radiance, near_tape = _tape_radiance(scene, model, xs, ys, fwd, left, up, pan_rad,
                                             wall, sample_px)
        near_out[np.flatnonzero(sel)[near_tape]] = True
    elif kind == "wall":
        v = _world_vectors(fwd, left, up, pan_rad)
        radiance = scene.light_level * scene.wall_reflectance * wall(v)
    elif kind == "bracket":
        v = _world_vectors(fwd, left, up, pan_rad)
        radiance = _bracket_radiance(scene, v, wall)
    else:
        raise SynthError(f"kind must be mapping, wall or bracket (got {kind!r})")
    out[sel] = radiance * falloff * stop * aperture
    return out, near_out


def _rim_hit(scene, fwd, left, up, pan_rad):
    """World table azimuth ψ (rad) and height z (mm) where rays from the pupil at
    (d, 0, 0) (forward, left, up; metres) meet the rim cylinder of radius R."""
    R = scene.radius_m
    dd = scene.pupil_offset_mm / 1000.0
    a = fwd * fwd + left * left
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-dd * fwd + np.sqrt(dd * dd * fwd * fwd - a * (dd * dd - R * R))) / a
    t = np.where(a > 1e-15, t, 1e6)
    z_mm = t * up * 1000.0
    psi = np.arctan2(t * left, dd + t * fwd) + pan_rad
    return psi, z_mm


def _tape_radiance(scene, model, xs, ys, fwd, left, up, pan_rad, wall, sample_px):
    """Radiance seen along (forward, left, up) of sub-samples at sensor points (xs, ys):
    the ray meets the rim cylinder about the table centre (exact for any pupil offset);
    there the checker tape (|z| ≤ h), the room above it, the table's edge below it."""
    psi, z_mm = _rim_hit(scene, fwd, left, up, pan_rad)
    h = scene.tape_height_mm / 2
    out = np.where(z_mm > 0, 0.0, scene.table_reflectance)
    near = np.abs(z_mm) < h + _Z_MARGIN_MM
    if near.any():
        xn, yn, pn, zn = xs[near], ys[near], psi[near], z_mm[near]
        step = 0.5 * sample_px
        diffs = []
        for dx, dy in ((step, 0.0), (0.0, step)):
            pp, zp = _rim_hit(scene, *_fwd_left_up(model, xn + dx, yn + dy), pan_rad)
            pm, zm = _rim_hit(scene, *_fwd_left_up(model, xn - dx, yn - dy), pan_rad)
            diffs.append((_wrap_rad(pp - pm), zp - zm))
        du = np.hypot(diffs[0][0], diffs[1][0]) / DEG / scene.square_deg
        dz = np.hypot(diffs[0][1], diffs[1][1])
        u = (_wrap_rad(pn) / DEG - scene.phase_deg) / scene.square_deg   # in squares
        cov_tape = _box_coverage(-h, h, zn, dz)
        cov_above = _box_coverage(h, np.inf, zn, dz)
        cov_below = 1.0 - cov_tape - cov_above
        black = _black_coverage(u, du)
        tape = scene.black_reflectance * black + scene.white_reflectance * (1 - black)
        out[near] = cov_tape * tape + cov_below * scene.table_reflectance
        above = np.where(near, 0.0, (z_mm > 0).astype(float))
        above[near] = cov_above
    else:
        above = (z_mm > 0).astype(float)
    ia = above > 0
    if ia.any():
        v = _world_vectors(fwd[ia], left[ia], up[ia], pan_rad)
        room = scene.room_reflectance * wall(v) * (1 + 0.15 * np.cos(9 * v[..., 0] + 1.3)
                                                    * np.cos(7 * v[..., 2]))
        out[ia] += above[ia] * room
    near_tape = np.zeros(xs.shape, bool)
    if near.any():   # a boundary within 3 samples (only those need supersampling)
        nt = np.abs(np.abs(zn) - h) < 3 * dz + 1e-9
        nt |= np.abs(zn) < h + 3 * dz            # the checker edges: the whole tape
        near_tape[near] = nt
    return scene.light_level * out, near_tape


def _bracket_radiance(scene, v, wall):
    """A wide smooth range: the wall times a gradient of 9 stops across the world's
    left-right (smooth, so no hard edge needs anti-aliasing) and 1.5 stops up-down."""
    horiz = v[..., 1]                                         # −1 (right) … +1 (left)
    stops = -4.5 * (1 - horiz) + 0.75 * v[..., 2]
    return 2.0 * scene.light_level * wall(v) * np.exp2(stops)


def render_linear(kind: str, lens: Lens, camera: Camera, scene: Scene, *, pan_deg: float = 0.0,
                  rng: np.random.Generator | None = None,
                  channels: Sequence[str] = ("red", "green", "blue"),
                  band_rows: int = 48) -> dict[str, np.ndarray]:
    """Noise-free image irradiance of one frame, per channel.

    Parameters
    ----------
    kind : {"mapping", "wall", "bracket"}
        The checker tape on the table rim, the gray wall, or the bracket target.
    lens, camera, scene : Lens, Camera, Scene
    pan_deg : float
        Camera pan (world azimuth of its axis, positive to its left), degrees.
    rng : numpy.random.Generator, optional
        Unused (the irradiance is deterministic); accepted for symmetry with :func:`capture`.
    channels : sequence of str
        Any of "red", "green", "blue".
    band_rows : int
        Output rows rendered per band (memory bound; the PSF halo is added per band).

    Returns
    -------
    dict of str → ndarray, shape (height_px, width_px), float64
        Irradiance E = L·F(θ)·(5.6/N)² (relative units; 0 outside the field stop).
    """
    del rng
    s = int(camera.supersample)
    sig = camera.blur_sigma_px * s
    halo = math.ceil(4 * sig / s) + 1 if sig > 0 else 0
    H, W = camera.height_px, camera.width_px
    wall = _WallField(scene)
    pan = pan_deg * DEG
    k_pix = _pixel_kernel(sig, s)
    out = {}
    for ch in channels:
        model = camera_model(lens, camera, channel=ch)
        img = np.empty((H, W))
        for r0 in range(0, H, band_rows):
            r1 = min(H, r0 + band_rows)
            a0, a1 = max(0, r0 - halo), min(H, r1 + halo)
            band = _render_band(kind, lens, scene, model, a0, a1, W, s, pan, wall, sig, k_pix,
                                halo)
            img[r0:r1] = band[r0 - a0:r0 - a0 + (r1 - r0)]
        # pixels beyond the model's largest radius (f/α for α > 0) receive no light
        out[ch] = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    return out


def _gauss_weights(sig: float) -> np.ndarray:
    """The sampled, normalised Gaussian of ``scipy.ndimage.gaussian_filter`` (truncate 4)."""
    radius = int(4.0 * sig + 0.5)
    x = np.arange(-radius, radius + 1)
    w = np.exp(-0.5 * (x / sig) ** 2)
    return w / w.sum()


def _pixel_kernel(sig: float, s: int) -> np.ndarray:
    """1-D pixel-grid kernel equal to: replicate each pixel s times, blur with the sampled
    Gaussian of σ = ``sig`` sub-samples, box-average s sub-samples (exact for the smooth
    part of a frame, whose sub-samples all hold the pixel-centre value)."""
    if sig <= 0:
        return np.ones(1)
    w = _gauss_weights(sig)
    radius = (w.size - 1) // 2
    m_max = (radius + s) // s + 1
    k = np.zeros(2 * m_max + 1)
    for m in range(-m_max, m_max + 1):
        for a in range(s):
            for b in range(s):
                d = m * s + b - a
                if -radius <= d <= radius:
                    k[m + m_max] += w[d + radius] / s
    return k


def _runs(cols: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """Contiguous [start, stop) runs of sorted unique ``cols`` merged across gaps < gap."""
    if cols.size == 0:
        return []
    breaks = np.nonzero(np.diff(cols) >= gap)[0]
    starts = np.concatenate([[cols[0]], cols[breaks + 1]])
    stops = np.concatenate([cols[breaks], [cols[-1]]]) + 1
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def _render_band(kind, lens, scene, model, a0, a1, W, s, pan, wall, sig, k_pix, halo):
    """Rows a0..a1 of the blurred, box-averaged frame, shape (a1 − a0, W).

    Sampled once per pixel first; pixels near a hard boundary (tape, field stop) are then
    rendered at all s×s sub-sample centres, smooth ones keep their pixel-centre value (the
    difference is the field's curvature × 1/24 px², far below the noise). The result is
    exactly that of blurring the s×s grid (Gaussian σ·s) and box-averaging it, computed as
    the pixel-grid kernel on the smooth part plus the supersampled blur of the (sparse)
    corrections in column windows."""
    from scipy.ndimage import correlate1d, gaussian_filter

    yy, xx = np.mgrid[a0:a1, 0:W]                       # numpy (row, col) = (y, x)
    pix, near = _render_samples(kind, lens, scene, model, xx.ravel().astype(np.float64),
                                yy.ravel().astype(np.float64), pan, wall, 1.0)
    pix = pix.reshape(a1 - a0, W)
    out = pix
    if k_pix.size > 1:
        out = correlate1d(correlate1d(pix, k_pix, axis=0, mode="nearest"), k_pix, axis=1,
                          mode="nearest")
    if s == 1:
        return out
    near = near.reshape(a1 - a0, W)
    grow = near.copy()   # widen by one pixel (a boundary may sit in a neighbour's box edge)
    grow[1:] |= near[:-1]
    grow[:-1] |= near[1:]
    grow[:, 1:] |= near[:, :-1]
    grow[:, :-1] |= near[:, 1:]
    ii, jj = np.nonzero(grow)
    if ii.size == 0:
        return out
    offs = (np.arange(s) + 0.5) / s - 0.5
    shape = (ii.size, s, s)                              # (pixel, sub-row, sub-col)
    ys = np.broadcast_to((a0 + ii)[:, None, None] + offs[None, :, None], shape)
    xs = np.broadcast_to(jj[:, None, None] + offs[None, None, :], shape)
    vals, _ = _render_samples(kind, lens, scene, model, xs.ravel(), ys.ravel(), pan, wall,
                              1.0 / s)
    corr = vals.reshape(shape) - pix[ii, jj][:, None, None]
    pad = 2 * halo + 1
    for c0, c1 in _runs(np.unique(jj), 2 * pad):
        w0, w1 = max(0, c0 - pad), min(W, c1 + pad)
        d4 = np.zeros((a1 - a0, s, w1 - w0, s))
        sel = (jj >= c0) & (jj < c1)
        d4[ii[sel], :, jj[sel] - w0, :] = corr[sel]
        d = d4.reshape((a1 - a0) * s, (w1 - w0) * s)
        if sig > 0:
            d = gaussian_filter(d, sig, mode="nearest", truncate=4.0)
        out[:, w0:w1] += d.reshape(a1 - a0, s, w1 - w0, s).mean(axis=(1, 3))
    return out


# ---------------------------------------------------------------------- the exposure
def true_exposure_s(nominal_s: float) -> float:
    """The true shutter time of a nominal speed: the nearest power of two (1/15 → 1/16).

    >>> [true_exposure_s(t) for t in (1 / 15, 1 / 125, 0.5)]
    [0.0625, 0.0078125, 0.5]
    """
    if not nominal_s > 0:
        raise SynthError(f"exposure_s must be > 0 (got {nominal_s})")
    return float(2.0 ** round(math.log2(nominal_s)))


def _jpeg_forward(v):
    """Gamma-like response with a soft shoulder: relative exposure v ≥ 0 → y in [0, 1]."""
    b = _JPEG_SHOULDER
    return np.tanh(b * np.power(np.clip(v, 0, 1), 1 / 2.2)) / math.tanh(b)


def _jpeg_inverse(y):
    b = _JPEG_SHOULDER
    return np.power(np.arctanh(np.clip(y, 0, 1) * math.tanh(b)) / b, 2.2)


_JPEG_SHOULDER = 1.3
_SCAN_A, _SCAN_V0, _SCAN_LO, _SCAN_HI = 0.9, 0.25, 2.0 ** -9, 8.0


def _scan_forward(v):
    """Film + scanner: an S-shaped characteristic in log exposure, y in [0, 1]."""
    def y(x):
        xa = np.power(np.maximum(x, 0), _SCAN_A)
        return xa / (xa + _SCAN_V0 ** _SCAN_A)
    ylo, yhi = y(_SCAN_LO), y(_SCAN_HI)
    return np.clip((y(v) - ylo) / (yhi - ylo), 0, 1)


def _scan_inverse(yn):
    def y(x):
        xa = x ** _SCAN_A
        return xa / (xa + _SCAN_V0 ** _SCAN_A)
    ylo, yhi = y(_SCAN_LO), y(_SCAN_HI)
    yy = np.clip(ylo + np.asarray(yn, dtype=np.float64) * (yhi - ylo), 1e-12, 1 - 1e-12)
    return _SCAN_V0 * np.power(yy / (1 - yy), 1 / _SCAN_A)


def response_curve_truth(camera: Camera) -> dict[str, Any] | None:
    """The true response: codes → relative exposure (electrons / full well), or None for DNG."""
    if camera.capture == "dng":
        return None
    if camera.capture == "jpeg":
        codes = np.arange(256)
        exp = _jpeg_inverse(codes / 255.0)
        bits = 8
    elif camera.capture == "tiff16":
        codes = np.arange(0, 65536, 257)
        exp = codes / 65535.0
        bits = 16
    else:     # the 4096 levels of the scanner's 12-bit A/D as stored in 16 bits
        c12 = np.arange(4096)
        codes = np.rint(c12 * (65535 / 4095)).astype(int)
        exp = _scan_inverse(c12 / 4095.0)
        bits = 16
    return {"bits": bits, "codes": codes.tolist(), "relative_exposure": exp.tolist(),
            "note": "relative exposure = electrons / full well at the code's centre; "
                    "the same for red, green and blue"}


def capture(linear: dict[str, np.ndarray], camera: Camera, *, exposure_s: float,
            rng: np.random.Generator, gain: float = 1.0) -> np.ndarray:
    """Codes as the file will hold them.

    Parameters
    ----------
    linear : dict of channel → ndarray (H, W)
        Irradiance from :func:`render_linear` (red, green, blue; green alone gives gray).
    camera : Camera
    exposure_s : float
        The TRUE exposure time, s.
    rng : numpy.random.Generator
        Noise source.
    gain : float
        Flicker gain of this shot.

    Returns
    -------
    ndarray
        "dng": uint16 RGGB mosaic (H, W) with black level; "jpeg": uint8 (H, W, 3);
        "tiff16"/"scan16": uint16 (H, W, 3) (or (H, W) when only green was rendered).
    """
    if not exposure_s > 0:
        raise SynthError(f"exposure_s must be > 0 (got {exposure_s})")
    fw = camera.full_well_e
    chans = [c for c in ("red", "green", "blue") if c in linear]

    def electrons(E, sens=1.0):
        e = E * exposure_s * gain * camera.sensitivity_e * sens
        if camera.noise:
            e = rng.poisson(np.maximum(e, 0)).astype(np.float64)
            e += rng.normal(0.0, camera.read_noise_e, size=e.shape)
        return e

    if camera.capture == "dng":
        H, W = camera.height_px, camera.width_px
        mosaic = np.empty((H, W))
        sites = {"red": [(0, 0)], "green": [(0, 1), (1, 0)], "blue": [(1, 1)]}
        for ch, where in sites.items():
            src = linear.get(ch, linear.get("green"))
            for (i, j) in where:
                mosaic[i::2, j::2] = electrons(src[i::2, j::2], _RAW_SENSITIVITY[ch])
        scale = (camera.white_level - camera.black_level) / fw
        codes = camera.black_level + np.minimum(mosaic, fw * 1.02) * scale
        return np.clip(np.rint(codes), 0, camera.white_level).astype(np.uint16)
    planes = []
    for ch in chans:
        v = electrons(linear[ch]) / fw
        if camera.capture == "jpeg":
            planes.append(np.clip(np.rint(255 * _jpeg_forward(v)), 0, 255).astype(np.uint8))
        elif camera.capture == "tiff16":
            planes.append(np.clip(np.rint(65535 * v), 0, 65535).astype(np.uint16))
        else:   # the scanner's 12-bit A/D, stored in 16 bits (code12 · 65535/4095)
            c12 = np.clip(np.rint(4095 * _scan_forward(v)), 0, 4095)
            planes.append(np.rint(c12 * (65535 / 4095)).astype(np.uint16))
    return planes[0] if len(planes) == 1 else np.stack(planes, axis=-1)


# ------------------------------------------------------------------------- the writers
def _rational(x: float, max_den: int = 1_000_000) -> tuple[int, int]:
    from fractions import Fraction

    fr = Fraction(float(x)).limit_denominator(max_den)
    if fr.numerator != 1 and fr < 1:
        inv = Fraction(1, 1) / fr
        if abs(float(inv) - round(float(inv))) < 1e-9:
            return 1, round(float(inv))
    return fr.numerator, fr.denominator


def write_dng(path, mosaic: np.ndarray, *, black_level: int, white_level: int,
              exposure_s: float, f_number: float, cfa: str = "RGGB",
              model: str = "Synthetic") -> None:
    """Write a Bayer mosaic as a minimal DNG (tifffile) that LibRaw/rawpy reads back exactly.

    Tags: NewSubfileType 0, PhotometricInterpretation 32803 (CFA), CFARepeatPatternDim (2, 2),
    CFAPattern, DNGVersion 1.4, BlackLevel, WhiteLevel, ColorMatrix1, AsShotNeutral,
    UniqueCameraModel ("Synthetic <model>": LibRaw would otherwise apply its own table for
    a camera it knows, e.g. a white level of 3827 for "Nikon D1"), and ExposureTime /
    FNumber in IFD0 (TIFF/EP; exifread shows them as "Image ExposureTime" / "Image FNumber").

    Parameters
    ----------
    path : path-like
    mosaic : ndarray (H, W) uint16
        Raw codes including the black level.
    """
    import tifffile

    m = np.ascontiguousarray(mosaic)
    if m.ndim != 2 or m.dtype != np.uint16:
        raise SynthError(f"{path}: mosaic must be a 2-D uint16 array")
    colours = {"R": 0, "G": 1, "B": 2}
    if len(cfa) != 4 or any(c not in colours for c in cfa):
        raise SynthError(f"{path}: cfa must be four of R, G, B (got {cfa!r})")
    pattern = bytes(colours[c] for c in cfa)
    # LibRaw applies its own tables to models it knows ("Nikon D1": white 3827): say synthetic
    unique = model if model.lower().startswith("synthetic") else f"Synthetic {model}"
    et = _rational(exposure_s)
    fn = _rational(f_number, 100)
    cm = [(1, 1), (0, 1), (0, 1), (0, 1), (1, 1), (0, 1), (0, 1), (0, 1), (1, 1)]
    srational_flat = [v for pair in cm for v in pair]
    extratags = [
        (254, "I", 1, 0, True),                      # NewSubfileType: main image
        (33421, "H", 2, (2, 2), True),               # CFARepeatPatternDim
        (33422, "B", 4, pattern, True),              # CFAPattern
        (33434, "2I", 1, et, True),                  # ExposureTime
        (33437, "2I", 1, fn, True),                  # FNumber
        (50706, "B", 4, (1, 4, 0, 0), True),         # DNGVersion
        (50707, "B", 4, (1, 1, 0, 0), True),         # DNGBackwardVersion
        (50708, "s", 0, unique, True),               # UniqueCameraModel
        (50713, "H", 2, (1, 1), True),               # BlackLevelRepeatDim
        (50714, "I", 1, int(black_level), True),     # BlackLevel
        (50717, "I", 1, int(white_level), True),     # WhiteLevel
        (50721, "2i", 9, srational_flat, True),      # ColorMatrix1 (identity)
        (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True),  # AsShotNeutral
        (50778, "H", 1, 21, True),                   # CalibrationIlluminant1: D65
    ]
    buf = io.BytesIO()
    tifffile.imwrite(buf, m, photometric=32803, compression=None, planarconfig=None,
                     extratags=extratags, software="measure.synth", metadata=None)
    from measure.results import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())


def write_jpeg(path, rgb: np.ndarray, *, exposure_s: float, f_number: float,
               quality: int = 95, model: str = "Synthetic") -> None:
    """Write an 8-bit RGB (or gray) JPEG with EXIF ExposureTime / FNumber (piexif)."""
    import piexif
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(rgb))
    exif = piexif.dump({
        "0th": {piexif.ImageIFD.Model: model.encode(), piexif.ImageIFD.Software: b"measure.synth"},
        "Exif": {piexif.ExifIFD.ExposureTime: _rational(exposure_s),
                 piexif.ExifIFD.FNumber: _rational(f_number, 100)},
    })
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=int(quality), exif=exif, subsampling=0)
    from measure.results import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())


def write_tiff16(path, data: np.ndarray, *, exposure_s: float | None = None,
                 f_number: float | None = None) -> None:
    """Write a 16-bit RGB or gray TIFF (deflate); ExposureTime / FNumber in IFD0 if given."""
    import tifffile

    extratags = []
    if exposure_s is not None:
        extratags.append((33434, "2I", 1, _rational(exposure_s), True))
    if f_number is not None:
        extratags.append((33437, "2I", 1, _rational(f_number, 100), True))
    d = np.ascontiguousarray(data, dtype=np.uint16)
    buf = io.BytesIO()
    tifffile.imwrite(buf, d, photometric="rgb" if d.ndim == 3 else "minisblack",
                     compression="zlib", predictor=True, extratags=extratags, metadata=None,
                     software="measure.synth")
    from measure.results import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())


# ---------------------------------------------------------------------------- truths
def compression_square(lens: Lens) -> float:
    """(r(90°) − r(88°)) / (r(1°) − r(−1°)) of the lens's mapping.

    >>> round(compression_square(PAPER_LENSES["coastal-7.45mm"][1]), 6)   # table 4.2: 108 %
    1.08
    """
    r = lambda d: float(radius(d * DEG, lens.f_mm, lens.alpha))  # noqa: E731
    return (r(90) - r(88)) / (r(1) - r(-1))


def reach_deg(lens: Lens, camera: Camera) -> float:
    """The largest field angle seen along the horizon (both sides of the centre): the
    smaller of the field stop and the frame edge on each side, the larger of the sides."""
    cx, cy = camera.centre_px
    c, s = math.cos(camera.roll_deg * DEG), math.sin(camera.roll_deg * DEG)
    W, H = camera.width_px, camera.height_px
    best = 0.0
    for sign in (1, -1):
        dx, dy = sign * c, sign * s
        ts = []
        for lo, hi, p, dp in ((-0.5, W - 0.5, cx, dx), (-0.5, H - 0.5, cy, dy)):
            if abs(dp) > 1e-15:
                ts.append(max((lo - p) / dp, (hi - p) / dp))
        r_px = max(0.0, min(ts))
        th = theta_from_radius(r_px, lens.f_mm / camera.pixel_pitch_mm, lens.alpha)
        th = max_theta(lens.alpha) if not math.isfinite(th) else th
        best = max(best, min(th / DEG, lens.field_stop_deg))
    return float(best)


def edge_truth(lens: Lens, camera: Camera, scene: Scene, *, pan_deg: float = 0.0,
               channel: str = "green"):
    """The analytic checker edges of a mapping image.

    Returns
    -------
    pandas.DataFrame
        One row per edge k all round the table: k, azimuth_deg (world table azimuth
        φ₀ + k·square), phi_deg (relative, in (−180, 180]), theta_deg (field angle from
        the pupil), r_px, s_px (signed along the tape line, + toward +x for roll 0),
        x_px, y_px (sensor), polarity (+1 for even k: black on the larger-azimuth side),
        visible (inside the field stop and the frame).
    """
    import pandas as pd

    n = round(360.0 / scene.square_deg)
    k = np.arange(-(n // 2), n - n // 2)
    az = scene.phase_deg + k * scene.square_deg
    phi = _wrap_rad((az - pan_deg) * DEG)
    R = scene.radius_m * 1000.0
    dd = scene.pupil_offset_mm
    fwd, left = R * np.cos(phi) - dd, R * np.sin(phi)
    theta = np.arctan2(np.abs(left), fwd)
    model = camera_model(lens, camera, channel=channel)
    r_px = radius(theta, model.f_px, lens.alpha)
    sgn = np.where(left > 0, -1.0, 1.0)      # to the camera's left → image left (−x)
    s_px = sgn * r_px
    c, s = math.cos(model.roll_rad), math.sin(model.roll_rad)
    x = model.centre_x_px + c * s_px
    y = model.centre_y_px + s * s_px
    inside = ((x >= -0.5) & (x <= camera.width_px - 0.5) & (y >= -0.5)
              & (y <= camera.height_px - 0.5))
    ok_branch = theta <= max_theta(lens.alpha) + 1e-12
    visible = inside & (theta < lens.field_stop_deg * DEG) & ok_branch
    df = pd.DataFrame({"k": k, "azimuth_deg": az, "phi_deg": phi / DEG, "theta_deg": theta / DEG,
                       "r_px": r_px, "s_px": s_px, "x_px": x, "y_px": y,
                       "polarity": np.where(k % 2 == 0, 1, -1), "visible": visible})
    return df.sort_values("s_px", kind="stable").reset_index(drop=True)


def truth(lens: Lens, camera: Camera, scene: Scene, *,
          report_angles_deg: Sequence[float] = (80.0, 88.0, 90.0, 100.0),
          lateral_angles_deg: Sequence[float] = (80.0, 88.0, 90.0),
          compression_angle_deg: float = 90.0) -> dict[str, Any]:
    """The session-level truth (CONTRACT.md's results.json keys where a truth exists)."""
    reach = reach_deg(lens, camera)
    eps = lens.eps()
    r_mm = lambda d: float(radius(d * DEG, lens.f_mm, lens.alpha))  # noqa: E731
    lat = {f"{a:g}": (2 * eps * r_mm(a) if a <= reach + 1e-9 else None)
           for a in lateral_angles_deg}
    rel = {f"{a:g}": (float(lens.relative_illumination(a * DEG)) if a <= reach + 1e-9 else None)
           for a in report_angles_deg}
    sq = compression_square(lens) if reach >= compression_angle_deg - 1e-9 else None
    deriv = float(radius_derivative(compression_angle_deg * DEG, lens.f_mm, lens.alpha)
                  / radius_derivative(0.0, lens.f_mm, lens.alpha))
    return {
        "mapping": {"focal_length_mm": lens.f_mm, "alpha": lens.alpha, "c_mm": lens.c_mm,
                    "compression_90": {"square": sq, "derivative": deriv},
                    "lateral_color_mm": lat},
        "illumination": {"relative": rel, "reach_deg": reach},
        "lens": {"name": lens.name, "f_number": lens.f_number,
                 "field_stop_deg": lens.field_stop_deg,
                 "illumination_knots": [list(k) for k in lens.illumination_knots],
                 "falloff_decentre_px": list(lens.falloff_decentre_px),
                 "lateral_color_eps": eps},
        "camera": {"model": camera.model, "kind": camera.kind, "capture": camera.capture,
                   "width_px": camera.width_px, "height_px": camera.height_px,
                   "pixel_pitch_mm": camera.pixel_pitch_mm,
                   "centre_x_px": camera.centre_px[0], "centre_y_px": camera.centre_px[1],
                   "roll_deg": camera.roll_deg, "blur_sigma_px": camera.blur_sigma_px},
        "scene": {"table_diameter_m": scene.table_diameter_m, "square_deg": scene.square_deg,
                  "tape_height_mm": scene.tape_height_mm, "phase_deg": scene.phase_deg,
                  "pupil_offset_mm": scene.pupil_offset_mm,
                  "wall_unevenness": scene.wall_unevenness, "flicker": scene.flicker},
        "response": response_curve_truth(camera),
    }


# ------------------------------------------------------------------------- sessions
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    return json.dumps(str(v))


def _pick_nominal(target_s: float) -> float:
    """The nominal shutter speed (1/2 … 1/4000) nearest to ``target_s`` in stops."""
    speeds = (*NOMINAL_SHUTTER_S, 1 / 500, 1 / 1000, 1 / 2000, 1 / 4000, 1.0, 2.0)
    return min(speeds, key=lambda t: abs(math.log2(t / target_s)))


def _write_frame(path: Path, codes: np.ndarray, camera: Camera, lens: Lens, nominal_s: float):
    if camera.capture == "dng":
        write_dng(path, codes, black_level=camera.black_level, white_level=camera.white_level,
                  exposure_s=nominal_s, f_number=lens.f_number, model=camera.model)
    elif camera.capture == "jpeg":
        write_jpeg(path, codes, exposure_s=nominal_s, f_number=lens.f_number,
                   quality=camera.jpeg_quality, model=camera.model)
    else:
        write_tiff16(path, codes, exposure_s=nominal_s, f_number=lens.f_number)


def make_session(out_dir, *, lens: Lens, camera: Camera, scene: Scene, bracket: bool = True,
                 mapping_pans_deg: Sequence[float] = (0.0,),
                 illumination_pans_deg: Sequence[float] = (-60, -40, -20, 0, 20, 40, 60),
                 seed: int = 0, name: str | None = None,
                 reuse: dict[str, str] | None = None,
                 channels: Sequence[str] = ("red", "green", "blue"),
                 protocol: str = "kumler-bauer-2000") -> Path:
    """Render and write a whole session: images, ``session.toml`` and ``truth.json``.

    Parameters
    ----------
    out_dir : path-like
        The session folder (created).
    lens, camera, scene : Lens, Camera, Scene
    bracket : bool
        Write the 8-frame bracket (1/2 … 1/250 s nominal) of the bracket scene.
    mapping_pans_deg, illumination_pans_deg : sequence of float
        Pans of the checker-tape and gray-wall images (empty: none).
    seed : int
        Seed of noise and flicker (``np.random.default_rng(seed)``).
    name : str, optional
        Session name (default: the folder's name).
    reuse : dict, optional
        [reuse] entries ("response", "mapping") written into the manifest.
    channels : sequence of str
        Channels rendered (green alone writes gray TIFFs / JPEGs).

    Returns
    -------
    Path
        ``out_dir/session.toml``.
    """
    from measure.results import atomic_write_json, atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    name = name or out.name
    ext = _EXTENSIONS[camera.capture]
    if camera.capture == "dng":
        channels = ("red", "green", "blue")
    aperture = (_REFERENCE_F_NUMBER / lens.f_number) ** 2
    per_image: list[dict[str, Any]] = []
    toml_blocks: list[str] = []

    def shoot(kind, sub, idx, pan, nominal):
        true_s = true_exposure_s(nominal)
        g = 1.0 + (rng.uniform(-scene.flicker, scene.flicker) if scene.flicker > 0 else 0.0)
        lin = render_linear(kind, lens, camera, scene, pan_deg=pan, channels=channels)
        codes = capture(lin, camera, exposure_s=true_s, rng=rng, gain=g)
        rel = f"{sub}/{_PREFIX[sub]}{idx:02d}{ext}"
        _write_frame(out / rel, codes, camera, lens, nominal)
        rec = {"file": rel, "kind": kind, "pan_deg": float(pan), "exposure_nominal_s": nominal,
               "exposure_s": true_s, "flicker_gain": g,
               "centre_x_px": camera.centre_px[0], "centre_y_px": camera.centre_px[1],
               "roll_deg": camera.roll_deg}
        if kind == "mapping":
            et = edge_truth(lens, camera, scene, pan_deg=pan)
            et = et[et["visible"]]
            rec["edges"] = {c: et[c].tolist() for c in ("k", "azimuth_deg", "phi_deg",
                                                       "theta_deg", "r_px", "s_px", "x_px",
                                                       "y_px", "polarity")}
        per_image.append(rec)
        return rel

    # exposure: peak irradiance × t × sensitivity ≈ 0.75 of full well (sets nominal speeds)
    def nominal_for(peak):
        return _pick_nominal(0.75 * camera.full_well_e / (peak * aperture * camera.sensitivity_e))

    if bracket:
        for i, nom in enumerate(NOMINAL_SHUTTER_S):
            rel = shoot("bracket", "bracket", i, 0.0, nom)
            toml_blocks.append(f'[[bracket]]\nfile = "{rel}"\nexposure_s = {nom!r}\n')
    t_map = nominal_for(scene.light_level * scene.white_reflectance)
    for i, pan in enumerate(mapping_pans_deg):
        rel = shoot("mapping", "mapping", i, pan, t_map)
        toml_blocks.append(f'[[mapping]]\nfile = "{rel}"\nrotation_deg = {float(pan)!r}\n'
                           f"exposure_s = {t_map!r}\n")
    t_wall = nominal_for(scene.light_level * scene.wall_reflectance
                         * (1 + scene.wall_unevenness + scene.glare))
    for i, pan in enumerate(illumination_pans_deg):
        rel = shoot("wall", "illumination", i, pan, t_wall)
        toml_blocks.append(f'[[illumination]]\nfile = "{rel}"\nrotation_deg = {float(pan)!r}\n'
                           f"exposure_s = {t_wall!r}\n")

    lines = ["# written by `measure synth` (measure.synth.make_session); truth in truth.json",
             "schema = 1", f"name = {_toml_value(name)}", f"protocol = {_toml_value(protocol)}",
             "", "[camera]", f"model = {_toml_value(camera.model)}",
             f"pixel_pitch_mm = {camera.pixel_pitch_mm!r}", f"kind = {_toml_value(camera.kind)}",
             "", "[lens]", f"model = {_toml_value(lens.name)}", f"f_number = {lens.f_number!r}",
             "", "[setup]", f"pupil_offset_mm = {float(scene.pupil_offset_mm)!r}", ""]
    if reuse:
        lines += ["[reuse]"] + [f"{k} = {_toml_value(v)}" for k, v in reuse.items()] + [""]
    text = "\n".join(lines) + "\n" + "\n".join(toml_blocks)
    manifest = atomic_write_text(out / "session.toml", text)
    doc = {"schema": "measure.synth.truth/1", "name": name, **truth(lens, camera, scene),
           "images": per_image, "seed": seed}
    atomic_write_json(out / "truth.json", doc)
    return manifest


# ---------------------------------------------------------------- the paper's lenses
def _knots(v80, v88, v90, v100=None, *, at90=90.0, stop=None):
    """Smooth monotone knots through the published values (0 → 1, 40°, 60° shaped like a
    gentle cos-power falloff to the 80° value, then the table's columns)."""
    d = 1.0 - v80
    k = [(0.0, 1.0), (40.0, 1 - 0.12 * d), (60.0, 1 - 0.4 * d), (80.0, v80), (88.0, v88),
         (at90, v90)]
    if v100 is not None:
        k.append((100.0, v100))
    last_a, last_v = k[-1]
    prev_a, prev_v = k[-2]
    slope = (last_v - prev_v) / (last_a - prev_a)
    k.append((last_a + 6.0, max(0.02, last_v + slope * 6.0)))
    return tuple(k)


def _alpha_for_square(target: float) -> float:
    """Negative α whose compression_90.square equals ``target`` (f cancels)."""
    from scipy.optimize import brentq

    def g(a):
        return compression_square(Lens(f_mm=1.0, alpha=a, field_stop_deg=91.0)) - target
    return float(brentq(g, -1.5, -1e-6, xtol=1e-14))


def _lens(name, *, c=None, alpha=None, f=None, square=None, stop, f_number, knots):
    if alpha is None:
        alpha = _alpha_for_square(square)
    else:
        f = c * alpha
    return Lens(name=name, f_mm=f, alpha=alpha, field_stop_deg=stop, f_number=f_number,
                illumination_knots=knots)


def paper_lens(key: str, f_number: float) -> Lens:
    """One lens of the paper's tables 4.1/4.2 at one of its published apertures."""
    try:
        rows = PAPER_LENSES[key]
    except KeyError:
        raise SynthError(f"unknown paper lens {key!r} (one of {', '.join(PAPER_LENSES)})") from None
    for lens in rows:
        if abs(lens.f_number - f_number) < 1e-9:
            return lens
    raise SynthError(f"paper lens {key!r} has no f/{f_number:g} row "
                     f"(f/{', f/'.join(f'{x.f_number:g}' for x in rows)})")


def _paper() -> dict[str, tuple[Lens, ...]]:
    P = {}
    P["coastal-7.45mm"] = tuple(
        _lens("Coastal Optical 7.45mm f/2.8", f=7.45, square=1.08, stop=92.5, f_number=n,
              knots=_knots(*v)) for n, v in ((2.8, (0.85, 0.82, 0.81)), (5.6, (0.88, 0.85, 0.84))))
    P["coastal-4.88mm"] = (
        _lens("Coastal Optical 4.88mm f/5.2", c=11.4, alpha=0.46, stop=92.5, f_number=5.2,
              knots=_knots(0.95, 0.91, 0.90)),)
    P["nikon-8mm"] = tuple(
        _lens("Nikon 8mm f/2.8", c=17.3, alpha=0.46, stop=91.0, f_number=n, knots=_knots(*v))
        for n, v in ((2.8, (0.80, 0.73, 0.64)), (5.6, (0.97, 0.95, 0.74))))
    P["nikon-6mm"] = (
        _lens("Nikon 6mm f/2.8", f=6.0, square=1.02, stop=110.0, f_number=5.6,
              knots=_knots(0.95, 0.94, 0.94, 0.85)),)
    P["peleng-8mm"] = tuple(
        _lens("Peleng 8mm f/3.5", c=23.8, alpha=0.34, stop=89.5, f_number=n,
              knots=_knots(*v, at90=89.0))
        for n, v in ((3.5, (0.74, 0.63, 0.59)), (5.6, (0.89, 0.78, 0.69))))
    P["sigma-8mm-1998"] = tuple(
        _lens("Sigma 8mm f/4 (-'98)", c=14.9, alpha=0.54, stop=91.0, f_number=n,
              knots=_knots(*v)) for n, v in ((4.0, (0.53, 0.42, 0.39)), (8.0, (0.78, 0.68, 0.63))))
    P["sigma-ex-8mm-1999"] = tuple(
        _lens("Sigma EX 8mm f/4 ('99-)", c=14.7, alpha=0.54, stop=91.0, f_number=n,
              knots=_knots(*v)) for n, v in ((4.0, (0.67, 0.52, 0.49)), (8.0, (0.72, 0.62, 0.54))))
    return P


PAPER_LENSES: dict[str, tuple[Lens, ...]] = _paper()
"""The seven lenses of Kumler & Bauer (2000) tables 4.1/4.2: key → one Lens per aperture
of table 4.1 (f = c·α from table 4.2; for the "—" rows f is nominal and α < 0 solves the
published compression). All but nikon-6mm were shot on the Nikon D1 (2000×1312, 11.8 µm);
nikon-6mm on film scanned at 2700 dpi (:data:`FILM_SCAN_CAMERA`)."""

D1_CAMERA = Camera()
FILM_SCAN_CAMERA = Camera(width_px=3827, height_px=2551, pixel_pitch_mm=25.4 / 2700,
                          capture="scan16", model="Kodak Ektapress PJ100 + Polaroid SprintScan 35")


# ------------------------------------------------------------------------------ CLI
def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Options of ``measure synth OUT/`` (lens, camera, scene, session layout)."""
    a = parser.add_argument
    a("out", type=Path, help="session folder to write (session.toml, images, truth.json)")
    g = parser.add_argument_group("lens")
    g.add_argument("--paper-lens", choices=sorted(PAPER_LENSES),
                   help="a lens of the paper's tables 4.1/4.2 (its published c, α, falloff)")
    g.add_argument("--f-number", type=float, default=None,
                   help="aperture; with --paper-lens one of its rows (default: its last row)")
    g.add_argument("--f-mm", type=float, default=7.958, help="paraxial focal length, mm")
    g.add_argument("--alpha", type=float, default=0.46, help="signed mapping parameter")
    g.add_argument("--field-stop-deg", type=float, default=91.0, help="field stop half-angle")
    g.add_argument("--falloff-decentre", type=float, nargs=2, default=(0.0, 0.0),
                   metavar=("DX", "DY"), help="falloff centre minus mapping centre, px")
    g.add_argument("--lateral-eps", type=float, default=None,
                   help="lateral colour ε (red f·(1+ε), blue f·(1−ε)); default 0.02 mm at 90°")
    g = parser.add_argument_group("camera")
    g.add_argument("--capture", choices=_CAPTURE_KINDS, default=None,
                   help="file format (default jpeg; scan16 for the film-scanned paper lens)")
    g.add_argument("--width", type=int, default=None, help="frame width, px (D1: 2000)")
    g.add_argument("--height", type=int, default=None, help="frame height, px (D1: 1312)")
    g.add_argument("--pitch-mm", type=float, default=None, help="pixel pitch, mm (D1: 0.0118)")
    g.add_argument("--centre-offset", type=float, nargs=2, default=(0.0, 0.0),
                   metavar=("DX", "DY"), help="image centre minus frame centre, px")
    g.add_argument("--roll-deg", type=float, default=0.0, help="horizon angle, +x toward +y")
    g.add_argument("--raw-bits", type=int, default=12, choices=(12, 14), help="DNG bit depth")
    g.add_argument("--read-noise-e", type=float, default=12.0, help="read noise, electrons")
    g.add_argument("--full-well-e", type=float, default=40000.0, help="full well, electrons")
    g.add_argument("--blur-px", type=float, default=0.7, help="Gaussian PSF sigma, px")
    g.add_argument("--supersample", type=int, default=4, help="s of the s×s supersampling")
    g.add_argument("--no-noise", action="store_true", help="no shot or read noise")
    g = parser.add_argument_group("scene")
    g.add_argument("--pupil-offset-mm", type=float, default=0.0,
                   help="entrance pupil ahead (+) of the table centre, mm")
    g.add_argument("--phase-deg", type=float, default=0.37, help="table azimuth of edge 0")
    g.add_argument("--unevenness", type=float, default=0.2, help="wall light ±fraction")
    g.add_argument("--flicker", type=float, default=0.03, help="per-image gain ±fraction")
    g.add_argument("--specks", type=int, default=0, help="dark specks on the wall")
    g.add_argument("--glare", type=float, default=0.0, help="glare spots' peak (fraction)")
    g = parser.add_argument_group("session")
    g.add_argument("--no-bracket", action="store_true", help="no bracket series")
    g.add_argument("--mapping-pans", type=float, nargs="*", default=[0.0],
                   help="pans of the checker-tape images, degrees")
    g.add_argument("--illumination-pans", type=float, nargs="*",
                   default=[-60.0, -40.0, -20.0, 0.0, 20.0, 40.0, 60.0],
                   help="pans of the gray-wall images, degrees")
    g.add_argument("--gray", action="store_true", help="render the green channel only")
    g.add_argument("--seed", type=int, default=0, help="noise and flicker seed")
    g.add_argument("--name", default=None, help="session name (default: the folder's)")


def run_from_args(args: argparse.Namespace) -> Path:
    """Build lens, camera and scene from parsed options and write the session.

    Returns the written ``session.toml``."""
    if args.paper_lens:
        rows = PAPER_LENSES[args.paper_lens]
        lens = paper_lens(args.paper_lens, args.f_number) if args.f_number else rows[-1]
        base = FILM_SCAN_CAMERA if args.paper_lens == "nikon-6mm" else D1_CAMERA
    else:
        lens = Lens(f_mm=args.f_mm, alpha=args.alpha, field_stop_deg=args.field_stop_deg,
                    f_number=args.f_number or 5.6)
        base = D1_CAMERA
    lens = replace(lens, falloff_decentre_px=tuple(args.falloff_decentre),
                   lateral_color_eps=args.lateral_eps)
    over = {k: v for k, v in (("capture", args.capture), ("width_px", args.width),
                              ("height_px", args.height), ("pixel_pitch_mm", args.pitch_mm))
            if v is not None}
    camera = replace(base, centre_offset_px=tuple(args.centre_offset), roll_deg=args.roll_deg,
                     blur_sigma_px=args.blur_px, supersample=args.supersample,
                     noise=not args.no_noise, raw_bits=args.raw_bits,
                     read_noise_e=args.read_noise_e, full_well_e=args.full_well_e,
                     sensitivity_e=args.full_well_e * 0.8 * 60.0, **over)
    scene = Scene(pupil_offset_mm=args.pupil_offset_mm, phase_deg=args.phase_deg,
                  wall_unevenness=args.unevenness, flicker=args.flicker, specks=args.specks,
                  glare=args.glare)
    return make_session(args.out, lens=lens, camera=camera, scene=scene,
                        bracket=not args.no_bracket, mapping_pans_deg=args.mapping_pans,
                        illumination_pans_deg=args.illumination_pans, seed=args.seed,
                        name=args.name,
                        channels=("green",) if args.gray else ("red", "green", "blue"))
