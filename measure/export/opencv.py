"""OpenCV fisheye (Kannala–Brandt, 4 terms), ROS ``equidistant`` camera_info and Kalibr
``pinhole-equi``: one set of numbers, three files.

OpenCV projects a ray at field angle θ to the radius fx·θ_d, θ_d = θ(1 + k1θ² + k2θ⁴ +
k3θ⁶ + k4θ⁸). With fx = fy = f/p the measured r(θ)/fx = sin(αθ)/α, whose Taylor series
gives k1 = −α²/6, k2 = α⁴/120, …; k1..k4 are refined by linear least squares on the θ
grid of the measured field. OpenCV takes θ = atan(|(x, y)|/z): rays at or beyond 90° off
the axis cannot be represented, so where the measured field passes 90° the files are
written valid up to 90° and say so; where the model cannot hold the field to
:data:`REFUSE_PX` the export is refused.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from measure.export.common import ExportError, ExportFile, Measurement, header_lines, slug
from measure.export.residuals import Residual, theta_grid

__all__ = ["LIMIT_DEG", "REFUSE_PX", "fit_kb4", "write_kalibr", "write_opencv", "write_ros"]

LIMIT_DEG = 90.0   # OpenCV's θ = atan(r) ends here
REFUSE_PX = 1.0    # a KB4 fit worse than this over its valid field is refused


def fit_kb4(m: Measurement) -> tuple[np.ndarray, Residual, float | None]:
    """(k1..k4 as written, the residual, the validity limit in degrees or None).

    The fit and the residual are over 0 … min(measured field, 90° − 0.05°).
    """
    lim = math.radians(LIMIT_DEG - 0.05)
    upto = min(m.field_rad, lim)
    validity = LIMIT_DEG if m.field_rad > lim else None
    th = theta_grid(upto)
    td = m.radius_px(th) / m.f_px
    A = np.stack([th ** (2 * j + 1) for j in range(1, 5)], axis=1)  # shape (N, 4)
    k = np.linalg.lstsq(A, td - th, rcond=None)[0]
    k = np.array([float(repr(float(v))) for v in k])
    model = th * (1 + k[0] * th**2 + k[1] * th**4 + k[2] * th**6 + k[3] * th**8)
    res = Residual.of((model - td) * m.f_px, math.degrees(upto))
    if res.max_px > REFUSE_PX:
        raise ExportError(f"{m.source}: the OpenCV fisheye model cannot hold this mapping "
                          f"(alpha {m.alpha:.4f}): residual {res.max_px:.2f} px over 0-"
                          f"{res.field_deg:.1f} deg, more than {REFUSE_PX:g} px")
    return k, res, validity


def _numbers(m: Measurement, fmt: str):
    k, res, validity = fit_kb4(m)
    w, h = m.size(fmt)
    notes = []
    if validity is not None:
        notes.append(f"valid for field angles below {validity:g} deg only: the measured field "
                     f"reaches {m.field_deg:.2f} deg, which OpenCV's atan(r) cannot represent")
    notes.append(f"pixel (0, 0) is the centre of the top-left pixel; f {m.f_mm:.6f} mm, "
                 f"alpha {m.alpha:.6f}, pitch {m.pitch_mm:g} mm")
    params = {"fx": m.f_px, "fy": m.f_px, "cx": m.centre_x_px, "cy": m.centre_y_px,
              "k1": k[0], "k2": k[1], "k3": k[2], "k4": k[3], "width": w, "height": h}
    return params, res, validity, notes


def _comment(lines: Sequence[str]) -> str:
    return "".join(f"# {ln}\n" for ln in lines)


def _flow(values) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def write_opencv(m: Measurement) -> ExportFile:
    """OpenCV FileStorage YAML (written by ``cv2.FileStorage``, read back by it)."""
    import cv2

    p, res, validity, notes = _numbers(m, "opencv")
    K = np.array([[p["fx"], 0.0, p["cx"]], [0.0, p["fy"], p["cy"]], [0.0, 0.0, 1.0]])
    D = np.array([[p["k1"]], [p["k2"]], [p["k3"]], [p["k4"]]])
    fs = cv2.FileStorage("export.yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    for line in header_lines("opencv", [m], res.max_px, res.rms_px, res.field_deg, notes):
        fs.writeComment(line)
    fs.write("image_width", p["width"])
    fs.write("image_height", p["height"])
    fs.write("fisheye_model", 1)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", D)
    fs.write("conversion_residual_max_px", res.max_px)
    fs.write("conversion_residual_rms_px", res.rms_px)
    fs.write("valid_up_to_deg", float(validity if validity is not None else res.field_deg))
    text = fs.releaseAndGetString()
    return ExportFile("opencv", None, text, (m.name,), res.max_px, res.rms_px, res.field_deg,
                      validity, tuple(notes), p)


def write_ros(m: Measurement) -> ExportFile:
    """ROS camera_info YAML (camera_calibration_parsers' keys), model ``equidistant``."""
    p, res, validity, notes = _numbers(m, "ros")
    fx, fy, cx, cy = p["fx"], p["fy"], p["cx"], p["cy"]
    text = (_comment(header_lines("ros", [m], res.max_px, res.rms_px, res.field_deg, notes))
            + f"image_width: {p['width']}\nimage_height: {p['height']}\n"
            f"camera_name: {slug(m.name)}\n"
            f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: "
            f"{_flow([fx, 0, cx, 0, fy, cy, 0, 0, 1])}\n"
            "distortion_model: equidistant\n"
            f"distortion_coefficients:\n  rows: 1\n  cols: 4\n  data: "
            f"{_flow([p['k1'], p['k2'], p['k3'], p['k4']])}\n"
            f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: "
            f"{_flow([1, 0, 0, 0, 1, 0, 0, 0, 1])}\n"
            f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: "
            f"{_flow([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])}\n")
    return ExportFile("ros", None, text, (m.name,), res.max_px, res.rms_px, res.field_deg,
                      validity, tuple(notes), p)


def write_kalibr(m: Measurement) -> ExportFile:
    """A one-camera Kalibr camchain.yaml, ``pinhole`` + ``equidistant``."""
    p, res, validity, notes = _numbers(m, "kalibr")
    text = (_comment(header_lines("kalibr", [m], res.max_px, res.rms_px, res.field_deg, notes))
            + "cam0:\n  camera_model: pinhole\n"
            f"  intrinsics: {_flow([p['fx'], p['fy'], p['cx'], p['cy']])}\n"
            "  distortion_model: equidistant\n"
            f"  distortion_coeffs: {_flow([p['k1'], p['k2'], p['k3'], p['k4']])}\n"
            f"  resolution: [{p['width']}, {p['height']}]\n"
            "  rostopic: /cam0/image_raw\n")
    return ExportFile("kalibr", None, text, (m.name,), res.max_px, res.rms_px, res.field_deg,
                      validity, tuple(notes), p)
