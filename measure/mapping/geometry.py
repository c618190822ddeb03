"""Image geometry of a checker-tape picture: image circle, tape line (roll), tape height and
the usable range along the line (:func:`find_geometry` → :class:`ImageGeometry`).

Everything is returned in **sensor pixels** of the frame as stored (docs/conventions.md):
pixel (0, 0) is the centre of the top-left pixel, x right, y down; ``roll_rad`` is the
angle of the tape line from +x toward +y. The input is a plane with the fields of
``measure.ingest.Plane`` (``data`` (H, W), ``valid`` (H, W) bool or None, ``x0_px``,
``y0_px``, ``step_px``): plane pixel (i, j) sits at sensor point (x0 + step·j, y0 + step·i).
The data should be linear (raw, or codes through the response curve); NaN or
``valid == False`` marks unusable pixels. Only the circle finder also works on codes.

The steps, each its own module:

1. a block-averaged copy (~500 px across) for the coarse searches (:func:`block_image`);
2. the image circle (:mod:`measure.mapping.circle`): rim points walked in from the frame,
   a robust circle fit, refined at full resolution; "cut" where the frame crops it;
3. the tape line, coarse on the block image (:func:`coarse_tape_line`, with
   :func:`measure.mapping.tapeline.coarse_line`), then refined at full resolution in chunks
   along the line on both sides (:func:`measure.mapping.tapeline.refine_line`): roll,
   mid-line and the tape's half-height per chunk;
4. the usable range along the line: inside the field stop and the frame, with a margin so
   that no false edge is taken there (:func:`measure.mapping.tapeline.line_range`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from measure.errors import TapeNotFound
from measure.mapping.circle import find_circle, find_image_circle
from measure.mapping.planes import (
    block_mean,
    line_frame_coords,
    plane_arrays,
    resample_line_frame,
    zeroed,
)
from measure.mapping.tapeline import LineBounds, coarse_line, log_image, refine_line

__all__ = [
    "ImageGeometry",
    "block_image",
    "coarse_tape_line",
    "find_geometry",
    "find_image_circle",
    "line_frame_coords",
    "plane_arrays",
    "resample_line_frame",
]

_RIM_MARGIN_PX = 4.0        # usable range stops this far (plus 3 plane pixels) inside the rim
_FRAME_MARGIN_PX = 2.0      # ... and this far (plus 2 plane pixels) inside the frame


@dataclass(frozen=True)
class ImageGeometry:
    """Where the image circle and the checker tape are, in sensor pixels.

    Attributes
    ----------
    centre_x_px, centre_y_px : float
        Image-circle centre (NaN where no circle shows).
    circle_radius_px : float
        Image-circle radius (NaN where no circle shows).
    circle_cut : bool
        True if the frame cuts the circle (e.g. top and bottom on an APS sensor).
    roll_rad : float
        Angle of the tape mid-line from +x toward +y.
    line_x_px, line_y_px : float
        A point on the tape mid-line near the image centre (the foot of the perpendicular
        from the circle centre, or from the frame centre where no circle shows). This is
        the origin of the along-line coordinate s.
    tape_halfheight_px : float
        Half the tape's height across the line near the centre.
    s_min_px, s_max_px : float
        Usable range of s (signed, along (cos roll, sin roll) from the line point): inside
        the field stop and the frame, with a margin so no false edge is taken there.
    halfheight_s_px, halfheight_px : ndarray, shape (M,)
        The tape's half-height measured in chunks along the line (chunk centres s and the
        half-height there), for the edge finder's row range.
    width_px, height_px : int
        The frame size, sensor pixels.
    midline_rms_px : float
        Rms scatter of the chunk mid-line offsets about the fitted straight line.
    """

    centre_x_px: float
    centre_y_px: float
    circle_radius_px: float
    circle_cut: bool
    roll_rad: float
    line_x_px: float
    line_y_px: float
    tape_halfheight_px: float
    s_min_px: float
    s_max_px: float
    halfheight_s_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    halfheight_px: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    width_px: int = 0
    height_px: int = 0
    midline_rms_px: float = float("nan")

    def halfheight_at(self, s_px) -> np.ndarray:
        """The tape's half-height (sensor px) at along-line positions ``s_px``."""
        s = np.asarray(s_px, dtype=float)
        if self.halfheight_s_px.size < 2:
            return np.full(s.shape, self.tape_halfheight_px)
        return np.interp(s, self.halfheight_s_px, self.halfheight_px)



def block_image(data: np.ndarray, *, image: str) -> tuple[np.ndarray, int]:
    """The plane block-averaged to ~500 px across, and the factor q.

    Raises
    ------
    TapeNotFound
        The picture is blank (no spread between its 1st and 99th percentile).
    """
    h, w = data.shape
    q = max(1, round(max(h, w) / 500))
    small_lin = block_mean(data, q)
    vals = small_lin[np.isfinite(small_lin)]
    spread = float(np.percentile(vals, 99) - np.percentile(vals, 1)) if vals.size else 0.0
    if not spread > 1e-6 * max(1e-30, float(np.abs(vals).max(initial=0.0))):
        raise TapeNotFound(image, "the picture is blank")
    return small_lin, q


def coarse_tape_line(small_lin: np.ndarray, q: int, plane, centre, radius_px: float, *,
                     image: str) -> tuple[float, float, float, float]:
    """The tape line on the block image, in sensor px.

    Parameters
    ----------
    small_lin : ndarray
        The block-averaged linear plane (:func:`block_image`), factor ``q``.
    plane : Plane
        For its coordinates.
    centre : (float, float)
        The reference centre (the circle's, or the frame's where none shows), sensor px.
    radius_px : float
        The circle's radius (NaN: none); the search keeps inside 96 % of it.
    image : str
        For messages.

    Returns
    -------
    (roll_rad, ox, oy, strip_half_px) : the line's roll, a point on it (the foot of the
    perpendicular from the centre), and the half-height of the first refinement strip (three
    times the band's half-width at half maximum plus 1.5 blocks, sensor px).
    """
    step = float(plane.step_px)
    rc_j, rc_i = (centre[0] - plane.x0_px) / step, (centre[1] - plane.y0_px) / step
    small = log_image(small_lin)
    valid_s = np.isfinite(small)
    if np.isfinite(radius_px):
        yy, xx = np.mgrid[0:small.shape[0], 0:small.shape[1]]
        rr = np.hypot(xx * q + (q - 1) / 2 - rc_j, yy * q + (q - 1) / 2 - rc_i)
        valid_s &= rr < 0.96 * radius_px / step
    scx, scy = (rc_j - (q - 1) / 2) / q, (rc_i - (q - 1) / 2) / q
    search = 0.2 * min(small.shape) + 4
    roll, t0_s, score, halfw_s = coarse_line(small, valid_s, scx, scy, search)
    if not np.isfinite(score) or score <= 0:
        raise TapeNotFound(image, "no band of alternating squares")
    t0 = t0_s * q * step                           # sensor px across the line from the centre
    return (roll, centre[0] - np.sin(roll) * t0, centre[1] + np.cos(roll) * t0,
            3.0 * (halfw_s + 1.5) * q * step)


def find_geometry(plane, *, width_px: int, height_px: int,
                  image: str = "mapping/m00.jpg") -> ImageGeometry:
    """Image circle, tape line, tape height and the usable range along the line.

    Parameters
    ----------
    plane : Plane
        A linear plane (``data`` (H, W) float, ``valid`` or None, ``x0_px``, ``y0_px``,
        ``step_px``); NaN or invalid where unusable.
    width_px, height_px : int
        The frame's size in sensor pixels.
    image : str
        The image's name for messages (as the manifest writes it).

    Returns
    -------
    ImageGeometry

    Raises
    ------
    TapeNotFound
        The plane is blank or shows no band of alternating squares through the centre.
    """
    data, valid = plane_arrays(plane)
    step = float(plane.step_px)
    if valid.sum() < 0.05 * data.size:
        raise TapeNotFound(image, "no valid pixels")
    small_lin, q = block_image(data, image=image)
    all_valid = bool(valid.all())
    data_f = data if all_valid else zeroed(data, valid)
    cx, cy, radius_px, cut = find_circle(data, valid, plane, small_lin, q, data_f=data_f)
    centre = (cx, cy) if np.isfinite(radius_px) else ((width_px - 1) / 2.0,
                                                      (height_px - 1) / 2.0)
    roll, ox, oy, strip_half_px = coarse_tape_line(small_lin, q, plane, centre, radius_px,
                                              image=image)
    bounds = LineBounds(int(width_px), int(height_px), (cx, cy, radius_px),
                        margin_rim=_RIM_MARGIN_PX + 3 * step,
                        margin_frame=_FRAME_MARGIN_PX + 2 * step)
    line = refine_line(data_f, None if all_valid else valid.astype(np.float32), plane, ox, oy, roll,
                       centre=centre, halfw0_px=strip_half_px, bounds=bounds, image=image)
    s_lo, s_hi = bounds.range(line.ox, line.oy, line.roll)
    chunk_s, chunk_h = line.chunk_s, line.chunk_h
    near = np.argsort(np.abs(chunk_s))[: max(2, chunk_s.size // 4)]
    return ImageGeometry(
        centre_x_px=float(cx), centre_y_px=float(cy), circle_radius_px=float(radius_px),
        circle_cut=bool(cut), roll_rad=float(line.roll), line_x_px=float(line.ox),
        line_y_px=float(line.oy), tape_halfheight_px=float(np.median(chunk_h[near])),
        s_min_px=s_lo, s_max_px=s_hi, halfheight_s_px=chunk_s, halfheight_px=chunk_h,
        width_px=int(width_px), height_px=int(height_px), midline_rms_px=line.rms)
