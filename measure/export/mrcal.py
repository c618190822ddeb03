"""mrcal ``.cameramodel``: ``LENSMODEL_CAHVORE_linearity=-α``, which is the measured model
itself (no fit): CAHVORE's χ = sin(Lθ)/L for L < 0 and θ for L = 0, pixel radius f_px·χ,
with the optical axis along z (alpha = beta = 0) and R = E = 0.

Intrinsics order (mrcal ``cahvore.cc``): fx fy cx cy, alpha beta, r0 r1 r2, e0 e1 e2.
Valid while θ·|L| ≤ π/2; for α < 0 (the sinh branch) L > 0 would give tan(Lθ)/L, not the
measured curve, so the export is refused.
"""

from __future__ import annotations

import math

from measure.export.common import ExportError, ExportFile, Measurement, header_lines

__all__ = ["write_mrcal"]


def write_mrcal(m: Measurement) -> ExportFile:
    """The mrcal camera model (a Python literal dict with ``#`` comments)."""
    if m.alpha < 0:
        raise ExportError(f"{m.source}: alpha {m.alpha:.4f} < 0 (the sinh branch): mrcal's "
                          "CAHVORE has sin and tan but no sinh, so no mrcal model is given")
    w, h = m.size("mrcal")
    L = -m.alpha + 0.0  # -0.0 → 0.0
    validity = None
    if abs(L) > 0 and m.field_rad * abs(L) > math.pi / 2:
        validity = math.degrees(math.pi / 2 / abs(L))
    intrinsics = [m.f_px, m.f_px, m.centre_x_px, m.centre_y_px, 0.0, 0.0, 0.0, 0.0, 0.0,
                  0.0, 0.0, 0.0]
    notes = [f"CAHVORE with linearity -alpha is the measured model itself (f {m.f_mm!r} mm, "
             f"alpha {m.alpha!r}, pitch {m.pitch_mm!r} mm); pixel (0, 0) is the centre of "
             "the top-left pixel", "extrinsics: identity (the camera is the reference)"]
    if validity is not None:
        notes.append(f"valid for field angles up to {validity:.2f} deg (theta*|L| <= pi/2)")
    comment = "".join(f"# {ln}\n" for ln in header_lines("mrcal", [m], 0.0, 0.0,
                                                          math.degrees(m.field_rad), notes))
    model = f"LENSMODEL_CAHVORE_linearity={L!r}"
    text = (comment + "{\n"
            f"    'lensmodel':  {model!r},\n"
            f"    'intrinsics': [ {', '.join(repr(float(v)) for v in intrinsics)} ],\n"
            "    'rt_cam_ref': [ 0.0, 0.0, 0.0, 0.0, 0.0, 0.0 ],\n"
            "    'extrinsics': [ 0.0, 0.0, 0.0, 0.0, 0.0, 0.0 ],\n"
            f"    'imagersize': [ {w}, {h} ],\n"
            "}\n")
    params = {"lensmodel": model, "linearity": L, "intrinsics": intrinsics,
              "width": w, "height": h}
    return ExportFile("mrcal", None, text, (m.name,), 0.0, 0.0, math.degrees(m.field_rad),
                      validity, tuple(notes), params)
