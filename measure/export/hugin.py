"""Hugin / PanoTools: a ``.pto`` project with one image line, and a Hugin lens file.

Hugin maps the ideal radius of a base projection, u = F·g(θ)/R with R = min(W, H)/2 px, to
the source radius R·u·(a u³ + b u² + c u + d), d = 1 − a − b − c, with F given through the
horizontal field of view ``v`` of the projection code. Over the measured field the family
is r = A g + B g² + C g³ + D g⁴ (any F gives the same family), so A..D are fitted by linear
least squares and F is the root of F⁴ − A F³ − B R F² − C R² F − D R³ = 0 next to A
(d ≈ 1). Each base (3 equidistant, 21 equisolid, 8 orthographic, 10 stereographic,
20 Thoby) is tried; the one with the smallest residual is written.

Vignetting: Va = 1 and Vb, Vc, Vd of 1 + Vb x² + Vc x⁴ + Vd x⁶, x = the radius in px over
the image's half-diagonal hypot(W/2, H/2), about ((W − 1)/2 + Vx, (H − 1)/2 + Vy); the
distortion centre is (W/2 + d, H/2 + e) in Hugin's pixel frame, where pixel i spans
[i, i + 1]: ((W − 1)/2 + d, (H − 1)/2 + e) in ours (checked with nona).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import PurePosixPath

import numpy as np

from measure.export.common import ExportError, ExportFile, Measurement, header_lines, slug
from measure.export.residuals import (
    Residual,
    beyond_reach_note,
    fit_even_polynomial,
    theta_grid,
)
from measure.model import radius

__all__ = ["BASES", "fit_hugin", "write_hugin"]

# code: (name, g(θ) in focal units, v in degrees from width/F, largest θ in rad)
BASES: dict[int, tuple[str, Callable, Callable, float]] = {
    3: ("full-frame fisheye (equidistant)", lambda t: t,
        lambda wf: math.degrees(wf), math.pi),
    21: ("equisolid", lambda t: 2 * np.sin(t / 2),
         lambda wf: math.degrees(4 * math.asin(wf / 4)), math.pi),
    8: ("orthographic", np.sin, lambda wf: math.degrees(2 * math.asin(wf / 2)), math.pi / 2),
    10: ("stereographic", lambda t: 2 * np.tan(t / 2),
         lambda wf: math.degrees(4 * math.atan(wf / 4)), 0.95 * math.pi),
    20: ("Thoby", lambda t: 1.47 * np.sin(0.713 * t),
         lambda wf: math.degrees(2 * math.asin(wf / 2.94) / 0.713), math.pi / 2 / 0.713),
}


def _fit_base(m: Measurement, code: int, w: int, h: int):
    name, g_of, v_of, th_max = BASES[code]
    if m.field_rad > th_max:
        return None
    th = theta_grid(m.field_rad)[1:]
    r = m.radius_px(th)
    g = g_of(th)
    R = min(w, h) / 2
    A = np.stack([g, g**2 / R, g**3 / R**2, g**4 / R**3], axis=1)  # shape (N, 4)
    cA, cB, cC, cD = np.linalg.lstsq(A, r, rcond=None)[0]
    roots = np.roots([1.0, -cA, -cB, -cC, -cD])  # in F / 1 (B, C, D scaled by R above)
    real = roots[(np.abs(roots.imag) < 1e-9 * abs(cA)) & (roots.real > 0)].real
    if real.size == 0:
        return None
    F = float(real[np.argmin(np.abs(real - cA))])
    try:
        v = v_of(w / F)
    except ValueError:  # asin beyond 1: the base cannot span the frame with this F
        return None
    c, b, a = cB / F**2, cC / F**3, cD / F**4  # d = cA / F = 1 − a − b − c
    a, b, c = (float(f"{x:.9g}") for x in (a, b, c))
    v = float(f"{v:.10g}")
    F_w = w / _width_ratio(code, v)  # F as Hugin recovers it from the written v
    u = F_w * g / R
    model = R * u * (a * u**3 + b * u**2 + c * u + (1 - a - b - c))
    res = Residual.of(np.concatenate([[0.0], model - r]), math.degrees(m.field_rad))
    return {"code": code, "name": name, "v": v, "a": a, "b": b, "c": c, "F_px": F_w}, res


def _width_ratio(code: int, v_deg: float) -> float:
    """W/F for the projection code and the hfov v (inverse of the v formulas)."""
    v = math.radians(v_deg)
    return {3: v, 21: 4 * math.sin(v / 4), 8: 2 * math.sin(v / 2), 10: 4 * math.tan(v / 4),
            20: 2.94 * math.sin(0.713 * v / 2)}[code]


def fit_hugin(m: Measurement) -> tuple[dict, Residual]:
    """The best base and its v, a, b, c (as written), with the residual."""
    w, h = m.size("hugin")
    fits = [f for f in (_fit_base(m, code, w, h) for code in BASES) if f is not None]
    if not fits:
        raise ExportError(f"{m.source}: no Hugin projection holds the measured field "
                          f"(alpha {m.alpha:.4f}, {m.field_deg:.1f} deg)")
    return min(fits, key=lambda pr: pr[1].max_px)


def _vignetting(m: Measurement, w: int, h: int) -> tuple[np.ndarray, str]:
    if m.ri is None:
        return np.zeros(3), "no illumination measured: Vb = Vc = Vd = 0"
    th = np.radians(m.ri_theta_deg)
    keep = th <= m.field_rad + 1e-12
    th, ri = th[keep], m.ri[keep]
    x = np.asarray(radius(th, m.f_px, m.alpha)) / math.hypot(w / 2, h / 2)
    k = fit_even_polynomial(x, ri, 1.0 / np.maximum(ri, 1e-3))
    k = np.array([float(f"{v:.9g}") for v in k])
    err = np.max(np.abs((1 + k[0] * x**2 + k[1] * x**4 + k[2] * x**6) / ri - 1))
    note = (f"vignetting Vb Vc Vd: max relative error {100 * err:.2f} % of the measured "
            f"illumination over 0-{math.degrees(th.max()):.1f} deg")
    if x.max() < 1:
        note += "; " + beyond_reach_note(k, float(x.max()), math.degrees(th.max()), "V")
    return k, note


def write_hugin(m: Measurement, *, image_name: str | None = None) -> list[ExportFile]:
    """The ``.pto`` project and the Hugin lens file (``.ini``) of one session."""
    w, h = m.size("hugin")
    p, res = fit_hugin(m)
    vig, vnote = _vignetting(m, w, h)
    # Hugin's pixel i spans [i, i + 1] (its centre W/2 + d is ours (W − 1)/2 + d): checked
    # with nona, which puts rays at known θ at their yaw to 0.003° this way, 0.19° off
    # with d = cx − W/2 (tests/export)
    d, e = m.centre_x_px - (w - 1) / 2, m.centre_y_px - (h - 1) / 2
    vx, vy = d, e
    notes = [f"projection f{p['code']} ({p['name']}), v {p['v']:.6f} deg; "
             f"f {m.f_mm:.6f} mm, alpha {m.alpha:.6f}, pitch {m.pitch_mm:g} mm", vnote,
             "the i-line names the session's picture: point n\"...\" at your own image"]
    comment = "".join(f"# {ln}\n" for ln in header_lines("hugin", [m], res.max_px, res.rms_px,
                                                          res.field_deg, notes))
    name = PurePosixPath(image_name).name if image_name else f"{slug(m.name)}.tif"
    lens = (f"f{p['code']} v{p['v']:.10g} a{p['a']:.9g} b{p['b']:.9g} c{p['c']:.9g} "
            f"d{d:.6f} e{e:.6f} g0 t0 Va1 Vb{vig[0]:.9g} Vc{vig[1]:.9g} Vd{vig[2]:.9g} "
            f"Vx{vx:.6f} Vy{vy:.6f} Vm5")
    pto = ("# hugin project file\n#hugin_ptoversion 2\n" + comment
           + 'p f2 w2000 h1000 v360 E0 R0 n"TIFF_m c:LZW r:CROP"\nm i0\n'
           + f"i w{w} h{h} {lens} Eev0 Er1 Eb1 r0 p0 y0 TrX0 TrY0 TrZ0 j0 "
           "Ra0 Rb0 Rc0 Rd0 Re0 " + f'n"{name}"\n')
    params = {**p, "d": d, "e": e, "Vb": vig[0], "Vc": vig[1], "Vd": vig[2], "Vx": vx,
              "Vy": vy, "width": w, "height": h}
    ini = _lens_ini(m, p, vig, d, e, vx, vy, w, h, comment)
    common = (m.name,), res.max_px, res.rms_px, res.field_deg, None, tuple(notes), params
    return [ExportFile("hugin", None, pto, *common), ExportFile("hugin-lens", None, ini, *common)]


def _lens_ini(m, p, vig, d, e, vx, vy, w, h, comment) -> str:
    from measure.export.lensfun import DIAGONAL_35MM

    cf = DIAGONAL_35MM / math.hypot(w * m.pitch_mm, h * m.pitch_mm)
    vals = {"a": p["a"], "b": p["b"], "c": p["c"], "d": d, "e": e, "g": 0, "t": 0,
            "Va": 1, "Vb": vig[0], "Vc": vig[1], "Vd": vig[2], "Vx": vx, "Vy": vy}
    lines = [f"image_width={w}", f"image_height={h}", f"type={p['code']}",
             f"hfov={p['v']:.10g}", f"crop={cf:.6g}"]
    for k, v in vals.items():
        lines += [f"{k}={v:.10g}", f"{k}_link=0"]
    maker = m.camera.split()[0] if m.camera.split() else ""
    exif = [f"CameraMake={maker}", f"CameraModel={m.camera}", f"FocalLength={m.f_mm:.6g}",
            f"Aperture={m.f_number or 0:g}", f"CropFactor={cf:.6g}"]
    return (comment + "[Lens]\n" + "\n".join(lines) + "\n\n[EXIF]\n" + "\n".join(exif) + "\n")
