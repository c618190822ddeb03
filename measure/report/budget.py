"""The report's error budget: what the rig's tolerances do to α, f and the illumination.

From ``results["mapping"]["budget"]`` (measure.mapping.rig.budget_rows): one row per source
(the pupil offset, the tape's print scale, the table's diameter, the tilt), its prior and
posterior size, and its share of the posterior sd of α and f (the part of their spread that
the source explains, |cov|/sd). The effect on the relative illumination at the largest
report angle with a value follows from the field angle a pixel is given: at fixed radius,
δθ = −(∂g/∂α·δα + g·δf/f)/g′(θ), times the measured slope of RI there.

:func:`budget_warnings` gives the report's warning for an unpanned mapping with the offset
unknown: the cause, and the pictures that remove it.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping
from typing import Any

__all__ = ["budget_section", "budget_warnings"]

_ADVICE = "three tape pictures panned by −30°, 0° and +30° (rotation_deg in [[mapping]])"


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _g(theta: float, alpha: float) -> float:
    from measure.model import radius

    return float(radius(theta, 1.0, alpha))


def _ri_slope(results: Mapping) -> tuple[float, float] | None:
    """(angle rad, dRI/dθ per rad) at the largest pair of report angles with values."""
    rel = ((results.get("illumination") or {}).get("relative") or {})
    pts = sorted((float(k), v["value"]) for k, v in rel.items()
                 if isinstance(v, Mapping) and v.get("value") is not None)
    if len(pts) < 2:
        return None
    (a0, v0), (a1, v1) = pts[-2], pts[-1]
    return math.radians(a1), (v1 - v0) / math.radians(a1 - a0)


def ri_effect(alpha: float, d_alpha: float, d_f_rel: float, theta: float,
              slope: float) -> float:
    """|δRI| at ``theta`` from mapping shifts (δα, δf/f): the pixel's field angle moves.

    Examples
    --------
    >>> round(ri_effect(0.46, 0.0, 1e-3, math.radians(90), -0.01 / math.radians(1)), 5)
    0.0011
    """
    eps = 1e-6
    dg_da = (_g(theta, alpha + eps) - _g(theta, alpha - eps)) / (2 * eps)
    dg_dt = (_g(theta + eps, alpha) - _g(theta - eps, alpha)) / (2 * eps)
    d_theta = -(dg_da * d_alpha + _g(theta, alpha) * d_f_rel) / dg_dt
    return abs(slope * d_theta)


def _size(v: float, unit: str) -> str:
    return f"{100 * v:.2g} %" if unit == "relative" else f"{v:.3g} {unit}"


def budget_section(results: Mapping[str, Any]) -> str:
    """The error budget as an HTML section ("" where the mapping has none)."""
    mb = results.get("mapping")
    rows = mb.get("budget") if isinstance(mb, Mapping) else None
    if not isinstance(rows, list):
        return ""
    alpha = (mb.get("alpha") or {}).get("value")
    slope = _ri_slope(results)
    head = ["source", "prior (1σ)", "posterior (1σ)", "effect on α (1σ)",
            "effect on f (1σ)", "effect on RI" + (f" at {math.degrees(slope[0]):g}°"
                                                   if slope else "")]
    body = []
    for r in rows:
        ri = ("—" if slope is None or alpha is None else
              f"{100 * ri_effect(alpha, r['alpha'], r['f_rel'], slope[0], slope[1]):.2g} pp")
        body.append([r["source"], _size(r["prior_sd"], r["unit"]),
                     _size(r["posterior_sd"], r["unit"]), f"{abs(r['alpha']):.2g}",
                     f"{100 * abs(r['f_rel']):.2g} %", ri])
    for key, name in (("alpha", "α"), ("focal_length_mm", "f")):
        e = mb.get(key)
        if isinstance(e, Mapping) and e.get("ci95"):
            half = (e["ci95"][1] - e["ci95"][0]) / 2
            txt = (f"{half:.2g}" if key == "alpha"
                   else f"{100 * half / e['value']:.2g} %")
            body.append([f"total: {name}'s 95 % half-width", "", "", txt if key == "alpha"
                         else "", "" if key == "alpha" else txt, ""])
    if not body:
        table = "<p class=\"note\">The rig is taken as exact (every tolerance 0).</p>"
    else:
        cells = "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in r) + "</tr>"
                        for r in body)
        table = ("<div class=\"scroll\"><table class=\"grid\"><thead><tr>"
                 + "".join(f"<th scope=\"col\">{_e(h)}</th>" for h in head)
                 + f"</tr></thead><tbody>{cells}</tbody></table></div>")
    notes = "".join(f"<p class=\"note\">{_e(w)}</p>"
                    for w in [*budget_warnings(results), *_walk_note(mb)])
    return (f"<section id=\"budget\"><h2>Error budget of the rig</h2>{table}{notes}"
            "<p class=\"note\">Effects are the part of the posterior spread each source "
            "explains (tilt: the shift a tilt of its 1σ would cause; it is second order "
            "and not sampled).</p></section>")


def _walk_note(mb: Mapping[str, Any]) -> list[str]:
    """What was decided about the pupil's walk with field angle, with the evidence."""
    sel = mb.get("pupil_walk_selected")
    if not isinstance(sel, Mapping) or not sel.get("considered"):
        return []
    w = mb.get("pupil_walk_mm") if sel.get("kept") else None
    lnb = sel.get("log_bayes_factor_typeb")
    lnb = float("nan") if lnb is None else float(lnb)
    head = (f"The pupil's walk with field angle (offset d + w·(1 − cos θ)) is kept: "
            f"w = {w['value']:.2f} mm, 95 % [{w['ci95'][0]:.2f}, {w['ci95'][1]:.2f}]"
            if isinstance(w, Mapping) else
            "The pupil's walk with field angle (offset d + w·(1 − cos θ)) is not kept")
    return [f"{head}: ln B = {lnb:.1f} for it (Laplace evidence of the edges, its "
            f"{sel.get('systematic_mm', 0):g} mm Type-B term included; the estimate "
            f"{sel.get('walk_mm') or 0:.2f} ± {sel.get('walk_sd_mm') or 0:.2f} mm, prior sd "
            f"{sel.get('prior_sd_mm', 0):g} mm)."]


def budget_warnings(results: Mapping[str, Any]) -> list[str]:
    """The warning for a mapping marginalised over an unknown, unmeasured pupil offset."""
    mb = results.get("mapping")
    if not isinstance(mb, Mapping) or not isinstance(mb.get("rig"), Mapping):
        return []
    rig = mb["rig"]
    pans = {im.get("pan_deg") for im in mb.get("images") or []
            if isinstance(im, Mapping) and im.get("pan_deg") is not None}
    if rig.get("pupil_offset_given", True) or len(pans) >= 2:
        return []
    a, f = mb.get("alpha") or {}, mb.get("focal_length_mm") or {}
    try:
        wa = (a["ci95"][1] - a["ci95"][0]) / 2
        wf = 100 * (f["ci95"][1] - f["ci95"][0]) / 2 / f["value"]
    except (KeyError, TypeError, ZeroDivisionError):
        return []
    return [f"The entrance pupil's offset is not in the manifest and the tape pictures are "
            f"not panned, so nothing measures it: α and f are marginalised over its prior "
            f"(sd {rig.get('pupil_offset_sd_mm', 0):g} mm), hence α ±{wa:.2g} and f "
            f"±{wf:.2g} % (95 %). {_ADVICE[0].upper()}{_ADVICE[1:]} remove this: they pin the "
            "offset to about ±1 mm (or give setup.pupil_offset_mm with its "
            "pupil_offset_tolerance_mm)."]
