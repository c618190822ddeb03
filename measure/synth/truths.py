"""The analytic truth of a session, computed from the model formulas (never measured back):
the checker edges of each mapping image, the reach along the horizon, and the
session-level keys of CONTRACT.md's results.json.

>>> from measure.synth.camera import D1_CAMERA
>>> from measure.synth.lens import paper_lens
>>> round(reach_deg(paper_lens("nikon-8mm", 5.6), D1_CAMERA), 1)    # the field stop
91.0
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from measure.model import max_theta, radius, radius_derivative, theta_from_radius
from measure.synth.camera import Camera, camera_model
from measure.synth.common import DEG, wrap_rad
from measure.synth.exposure import response_curve_truth
from measure.synth.lens import Lens, compression_square
from measure.synth.scene import Scene

__all__ = ["edge_truth", "reach_deg", "truth"]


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
    phi = wrap_rad((az - pan_deg) * DEG)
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
                  "wall_unevenness": scene.wall_unevenness, "flicker": scene.flicker,
                  "pupil_walk_mm": scene.pupil_walk_mm, "tilt_deg": scene.tilt_deg,
                  "pupil_in_manifest": scene.pupil_in_manifest},
        "response": response_curve_truth(camera),
    }
