"""The conversion residuals of the paper's seven lenses (``docs/export.md``'s table).

``python -m measure.export.paper`` prints, for each lens of the renderer's
:data:`measure.synth.PAPER_LENSES` (Kumler & Bauer 2000, tables 4.1/4.2), the lensfun,
OpenCV and Hugin residuals of its true f and α over its field on the paper's camera
(Nikon D1 2000 × 1312, 11.8 µm; the 6 mm on the 2700 dpi film scan), and the largest
relative error of the vignetting fits (lensfun ``pa``) over the apertures of table 4.1.
"""

from __future__ import annotations

import math

import numpy as np

from measure.export.common import Measurement

__all__ = ["paper_measurement", "paper_rows", "paper_table"]


def paper_measurement(key: str, lens, camera) -> Measurement:
    """A :class:`Measurement` holding a rendered lens's truth (exact f, α, centre, RI)."""
    from measure.synth import reach_deg

    reach = reach_deg(lens, camera)
    th = np.arange(0.0, reach + 1e-9, 0.5)
    ri = lens.relative_illumination(np.radians(th))
    cx, cy = camera.centre_px
    return Measurement(name=f"{key}-f{lens.f_number:g}", lens=lens.name, camera=camera.model,
                       f_number=lens.f_number, pitch_mm=camera.pixel_pitch_mm, f_mm=lens.f_mm,
                       alpha=lens.alpha, f_ci95_mm=(lens.f_mm, lens.f_mm),
                       alpha_ci95=(lens.alpha, lens.alpha), centre_x_px=cx, centre_y_px=cy,
                       width_px=camera.width_px, height_px=camera.height_px, field_deg=reach,
                       ri_theta_deg=th, ri=ri, ri_lo95=ri, ri_hi95=ri, ri_reach_deg=reach,
                       source=f"paper lens {key}")


def paper_rows() -> list[dict]:
    """One dict per paper lens: residuals (max, rms px) of lensfun, OpenCV, Hugin, and more."""
    from measure.export.hugin import fit_hugin
    from measure.export.lensfun import DIAGONAL_35MM, fit_poly5, fit_vignetting, write_lensfun
    from measure.export.opencv import fit_kb4
    from measure.synth import D1_CAMERA, FILM_SCAN_CAMERA, PAPER_LENSES

    rows = []
    for key, lenses in PAPER_LENSES.items():
        cam = FILM_SCAN_CAMERA if key == "nikon-6mm" else D1_CAMERA
        ms = [paper_measurement(key, lens, cam) for lens in lenses]
        m = ms[0]
        lf = write_lensfun(ms)
        cf = float(lf.text.split("<cropfactor>")[1].split("<")[0])
        aspect = max(cam.width_px, cam.height_px) / min(cam.width_px, cam.height_px)
        h_mm = DIAGONAL_35MM / cf / math.hypot(aspect, 1) / 2
        _, _, res_lf = fit_poly5(m, h_mm)
        _, res_cv, valid = fit_kb4(m)
        hp, res_h = fit_hugin(m)
        vig = [fit_vignetting(x, DIAGONAL_35MM / 2 / cf) for x in ms]
        rows.append({"key": key, "lens": m.lens, "f_mm": m.f_mm, "alpha": m.alpha,
                     "field_deg": m.field_deg, "lensfun": res_lf, "opencv": res_cv,
                     "opencv_valid_deg": valid, "hugin": res_h, "hugin_code": hp["code"],
                     "pa_max_rel": max(v[1] for v in vig), "f_numbers": [x.f_number for x in ms]})
    return rows


def paper_table() -> str:
    """The markdown table of :func:`paper_rows`."""
    out = ["| lens | f (mm) | α | field | lensfun poly5 max / rms (px) | OpenCV KB4 max / rms "
           "(px) | Hugin max / rms (px), base | lensfun pa: worst relative error |",
           "|---|---|---|---|---|---|---|---|"]
    for r in paper_rows():
        cv_over = (f" (to {r['opencv'].field_deg:.1f}°: valid < 90°)" if r["opencv_valid_deg"]
                   else "")
        aps = ", ".join(f"f/{n:g}" for n in r["f_numbers"])
        out.append(f"| {r['lens']} | {r['f_mm']:.3f} | {r['alpha']:+.4f} | {r['field_deg']:.1f}° "
                   f"| {r['lensfun'].max_px:.2g} / {r['lensfun'].rms_px:.2g} "
                   f"| {r['opencv'].max_px:.2g} / {r['opencv'].rms_px:.2g}{cv_over} "
                   f"| {r['hugin'].max_px:.2g} / {r['hugin'].rms_px:.2g}, f{r['hugin_code']} "
                   f"| {100 * r['pa_max_rel']:.1f} % ({aps}) |")
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    print(paper_table())
