"""The report's "Exports" section: a pure function of the results, an HTML fragment."""

from __future__ import annotations

from html import escape

__all__ = ["report_section"]

_LABELS = {"lensfun": "lensfun (poly5 + pa)", "opencv": "OpenCV fisheye (KB4)",
           "ros": "ROS camera_info (equidistant)", "kalibr": "Kalibr (pinhole-equi)",
           "hugin": "Hugin .pto (a, b, c)", "mrcal": "mrcal (CAHVORE, exact)"}


def report_section(results, *, image_size: tuple[int, int] | None = None,
                   illumination=None, heading: str = "h2") -> str:
    """An HTML fragment listing the exports of ``results`` with their residuals.

    Nothing is written. The residuals do not depend on the frame size; where it is
    unknown (``image_size`` None and not in ``results``) a stand-in of twice the image
    centre is used for the conversions and the section says so.

    Parameters
    ----------
    results : dict, str or Path
        The results document or folder (see :func:`measure.export.load_measurement`).
    image_size : (int, int), optional
        (width, height) of the frames, px.
    illumination : pandas.DataFrame, optional
        The illumination curve (illumination.csv's columns) for a results dict.
    heading : str
        The heading element of the section title.

    Returns
    -------
    str
        ``<section id="exports">…</section>``, or a one-paragraph section saying why no
        export can be made (no mapping).
    """
    from measure.export import FORMATS, prepare
    from measure.export.common import ExportError, load_measurement

    note = ""
    try:
        m = load_measurement(results, image_size=image_size, illumination=illumination)
    except ExportError as exc:
        return _wrap(heading, f"<p>No export: {escape(str(exc))}</p>")
    size = image_size
    if m.width_px is None:
        size = (max(1, round(2 * m.centre_x_px + 1)), max(1, round(2 * m.centre_y_px + 1)))
        note = (" The frame size is not in results.json: the conversions here assume "
                f"{size[0]} × {size[1]} px (twice the image centre); the residuals do not "
                "depend on it.")
    made = prepare(results, "all", image_size=size, illumination=illumination)
    rows = []
    for f in made.files:
        if f.fmt == "hugin-lens":
            continue
        valid = f"{f.validity_deg:g}°" if f.validity_deg else "whole field"
        rows.append(f"<tr><td>{escape(_LABELS.get(f.fmt, f.fmt))}</td>"
                    f"<td class=\"num\">{f.residual_max_px:.3g}</td>"
                    f"<td class=\"num\">{f.residual_rms_px:.3g}</td>"
                    f"<td class=\"num\">{f.residual_field_deg:.1f}°</td><td>{valid}</td>"
                    f"<td>{escape('; '.join(_key_notes(f.notes)))}</td></tr>")
    for line in made.refused:
        fmt, _, why = line.partition(": ")
        rows.append(f"<tr><td>{escape(_LABELS.get(fmt, fmt))}</td><td colspan=\"5\">refused: "
                    f"{escape(why)}</td></tr>")
    intro = (f"<p>What <code>measure export RESULTS_DIR --to {'|'.join(FORMATS)}|all</code> "
             "writes for this session, and how far each format's model departs from the "
             f"measured r(θ) (max and rms over the measured field, pixels).{escape(note)}</p>")
    head = "".join(f"<th scope=\"col\">{h}</th>" for h in
                   ("Format", "max (px)", "rms (px)", "over", "valid", "notes"))
    table = ("<div class=\"scroll\"><table class=\"grid exports\"><thead><tr>" + head
             + "</tr></thead><tbody>" + "".join(rows) + "</tbody></table></div>")
    return _wrap(heading, intro + table)


def _key_notes(notes) -> list[str]:
    """The notes a reader of the report needs: validity and vignetting fit."""
    return [n for n in notes if n.startswith("valid") or "vignetting" in n] or list(notes[:1])


def _wrap(heading: str, body: str) -> str:
    return f"<section id=\"exports\"><{heading}>Exports</{heading}>{body}</section>"
