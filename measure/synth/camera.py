"""The camera: sensor, capture kind, the fisheye model of a lens on it, and the
directions of sensor points in the level frame and in the world (docs/conventions.md).

>>> model = camera_model(Lens(), D1_CAMERA)
>>> round(model.f_px, 3), model.centre_x_px
(674.407, 999.5)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from measure.model import CameraModel, theta_from_radius
from measure.synth.common import DEG, SynthError
from measure.synth.lens import Lens

__all__ = ["CAPTURE_KINDS", "D1_CAMERA", "FILM_SCAN_CAMERA", "Camera", "camera_model",
           "forward_left_up", "to_world"]

CAPTURE_KINDS = ("dng", "jpeg", "tiff16", "scan16")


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
        if self.capture not in CAPTURE_KINDS:
            raise SynthError(f"camera capture must be one of {', '.join(CAPTURE_KINDS)} "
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


def forward_left_up(model: CameraModel, x, y, theta=None):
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


def to_world(fwd, left, up, pan_rad):
    """Camera (forward, left, up) → world (x0, y0, z) with the pan about the vertical axis."""
    c, s = math.cos(pan_rad), math.sin(pan_rad)
    return np.stack([c * fwd - s * left, s * fwd + c * left, up], axis=-1)


D1_CAMERA = Camera()
FILM_SCAN_CAMERA = Camera(width_px=3827, height_px=2551, pixel_pitch_mm=25.4 / 2700,
                          capture="scan16", model="Kodak Ektapress PJ100 + Polaroid SprintScan 35")
