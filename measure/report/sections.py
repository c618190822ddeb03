"""The report's sections: each a function of (results, inputs) that returns one
``<section>``; a figure goes through the page's :class:`~measure.report.pool._Page`.

A section whose stage did not run stays, and says why (the stage's own status).
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Mapping, Sequence

import numpy as np

from measure.errors import MeasureError
from measure.report import tables as T
from measure.report.inputs import (
    BoardInputs,
    FileRecord,
    IlluminationInputs,
    MappingInputs,
    ReportInputs,
    SessionInfo,
)
from measure.report.markup import (
    _e,
    _est,
    _exposure,
    _figure,
    _grid_table,
    _is_estimate,
    _is_float,
    _kv_table,
    _note,
    _notes,
    _num,
    _pretty,
    _section,
)
from measure.report.pool import _Page


def _stage_status(results: Mapping, inputs: ReportInputs, stage: str) -> str | None:
    stages = inputs.stages or results.get("stages") or {}
    return stages.get(stage)


def _dropped(results, inputs, stage: str, what: str) -> str:
    st = _stage_status(results, inputs, stage)
    why = f"the {stage} stage says: {st}" if st else f"no {stage} results were given"
    return _note(f"No {what} in this report: {why}.", cls="dropped")


#: the corner plot and the traces show at most this many parameters (f, α first)
MAX_CORNER_PARAMS = 5


def _corner_columns(names: Sequence[str]) -> list[int]:
    """Columns for the corner plot: f and α first, then the others in order."""
    first = [i for i in (_param_index(names, "f"), _param_index(names, "alpha")) if i is not None]
    rest = [i for i in range(len(names)) if i not in first]
    return (first + rest)[:MAX_CORNER_PARAMS]


def _param_index(names: Sequence[str], kind: str) -> int | None:
    low = [n.lower() for n in names]
    if kind == "alpha":
        for i, n in enumerate(low):
            if n in ("alpha", "α") or n.startswith("alpha"):
                return i
        return None
    for pref in ("f_mm", "f_px", "f"):
        for i, n in enumerate(low):
            if n == pref or (pref != "f" and n.startswith(pref)):
                return i
    return None


def _summary(results: Mapping, inputs: ReportInputs, warnings: list[str]) -> str:
    rows: list[tuple[str, str]] = []
    mp = results.get("mapping") if isinstance(results.get("mapping"), Mapping) else None
    if mp:
        rows.append(("Focal length f (paraxial)", _est(mp.get("focal_length_mm"), unit=" mm")))
        rows.append(("Mapping parameter α", _est(mp.get("alpha"), digits=3)))
        rows.append(("c = f/α", _est(mp.get("c_mm"), unit=" mm")))
        comp = mp.get("compression_90") or {}
        if comp.get("square") is not None:
            rows.append(("Compression @ 90° (edge square / centre square)",
                         _est(comp["square"], fixed=1, scale=100, unit=" %")))
        if comp.get("derivative") is not None:
            rows.append(("r′(90°)/r′(0)", _est(comp["derivative"], fixed=1, scale=100,
                                                unit=" %")))
    ill = results.get("illumination") if isinstance(results.get("illumination"),
                                                    Mapping) else None
    if ill:
        for k, e in (ill.get("relative") or {}).items():
            rows.append((f"Relative illumination at {k}°",
                         _est(e, fixed=1, scale=100, unit=" %") if e is not None
                         else "— (not reached)"))
        if ill.get("reach_deg") is not None:
            rows.append(("Field measured up to", f"{float(ill['reach_deg']):.1f}°"))
    if not rows:
        rows.append(("Results", "none: no stage produced numbers"))
    badge = (f"<p class=\"badge warn\">{len(warnings)} warning{'s' * (len(warnings) != 1)} "
             "— see <a href=\"#warnings\">Warnings</a></p>" if warnings
             else "<p class=\"badge ok\">No warnings</p>")
    return _section("summary", "Summary", badge + _kv_table(rows) +
                    _note("Values are posterior medians with central 95 % credible "
                          "intervals in brackets.", cls="small"))


def _session(results: Mapping, inputs: ReportInputs) -> str:
    si = inputs.session or SessionInfo()
    rs = results.get("session") or {}
    rows = [
        ("Session", si.name or rs.get("name") or "—"),
        ("Lens", si.lens or rs.get("lens") or "—"),
        ("Aperture", f"f/{_num(si.f_number or rs.get('f_number'))}"
         if (si.f_number or rs.get("f_number")) else "—"),
        ("Camera", (si.camera or rs.get("camera") or "—")
         + (f" ({si.camera_kind})" if si.camera_kind else "")),
        ("Pixel pitch", f"{_num(si.pixel_pitch_mm or rs.get('pixel_pitch_mm'), 4)} mm"),
        ("Protocol", (si.protocol_name or rs.get("protocol") or "—")
         + (f" — {si.protocol_source}" if si.protocol_source else "")),
    ]
    if si.folder:
        rows.append(("Session folder", si.folder))
    rows.append(("Report date", inputs.date or _dt.datetime.now(_dt.UTC).strftime(
        "%Y-%m-%d %H:%M UTC")))
    body = _kv_table(rows)
    if inputs.versions:
        body += ("<h3>Software</h3><p class=\"small versions\">" + " · ".join(
            f"{_e(k)} {_e(v)}" for k, v in inputs.versions.items()) + "</p>")
    files = []
    for f in si.files:
        r = f if isinstance(f, FileRecord) else FileRecord(*f)
        exp = _exposure(r.exposure_s)
        files.append((r.kind or "—", r.file, exp, r.exposure_source or "—",
                      "—" if r.rotation_deg is None else f"{r.rotation_deg:g}°", r.sha256))
    if files:
        body += "<h3>Input files</h3>" + _grid_table(
            ["Kind", "File", "Exposure", "Exposure from", "Pan", "SHA-256"], files,
            cls="grid files")
    stages = dict(inputs.stages or results.get("stages") or {})
    if stages.get("report") in ("pending", "running"):
        stages["report"] = "ran (this page)"  # the page is rendered before the stage ends
    if stages:
        body += "<h3>Stages</h3>" + _grid_table(
            ["Stage", "Status"], [(k, v) for k, v in stages.items()], cls="grid stages")
    return _section("session", "The session", body)


def _response(page: _Page, results: Mapping, inputs: ReportInputs) -> str:
    rb = results.get("response") if isinstance(results.get("response"), Mapping) else {}
    ri = inputs.response
    if ri is None:
        body = ""
        if rb.get("linear"):
            body = _note("The images are linear (camera raw): no response curve is needed.")
        return _section("response", "Camera response", body or
                        _dropped(results, inputs, "response", "response curve"))
    rows = [("Method", ri.method or rb.get("method") or "—")]
    for k in ("residual_rms", "exposures_refined_s", "curve"):
        if rb.get(k) is not None:
            rows.append((k.replace("_", " "), _num(rb[k]) if not isinstance(rb[k], list)
                         else ", ".join(_num(v) for v in rb[k])))
    body = _kv_table(rows) + _notes(ri.notes)
    svg = page.fig("response", "response_figure", ri.codes, ri.curves,
                   residual_codes=ri.residual_codes, residuals=ri.residuals,
                   residual_label=ri.residual_label, residual_rms=ri.residual_rms)
    if svg:
        body += _figure(svg, "Relative exposure that gives each pixel code (log scale, "
                        "normalised to 1 at the top code) and the fit's residuals.")
    return _section("response", "Camera response", body)


def _mapping(page: _Page, results: Mapping, inputs: ReportInputs) -> str:
    mb = results.get("mapping") if isinstance(results.get("mapping"), Mapping) else None
    mi = inputs.mapping
    if mb is None and mi is None:
        return _section("mapping", "Radial mapping",
                        _dropped(results, inputs, "mapping", "mapping"))
    mi = mi or MappingInputs()
    mb = mb or {}
    if inputs.board is not None or isinstance(mb.get("board"), Mapping):
        return _section("mapping", "Radial mapping", _mapping_numbers(mb)
                        + _board(page, mb.get("board") or {}, inputs.board))
    samples = None if mi.samples is None else np.asarray(mi.samples, float)
    body = (_mapping_numbers(mb) + _notes(mi.notes) + _radius_figures(page, results, mi, mb)
            + _convergence(mi, samples) + _posterior_figures(page, mi, samples)
            + _edges_image(page, mi))
    return _section("mapping", "Radial mapping", body)


#: how the report names the models of a board mapping
_BOARD_MODELS = {"alpha": "ours (α model)", "alpha+k1": "ours (α model + k₁)",
                 "alpha+k1+k2": "ours (α model + k₁, k₂)"}


def _board(page: _Page, bb: Mapping, bi: BoardInputs | None) -> str:
    """A planar-board mapping: its numbers (ours against OpenCV's fisheye model, both
    held out one view at a time), the residual arrows per view and against radius."""
    oc = bb.get("opencv_fisheye") or {}
    px = lambda v: f"{_num(v, 3)} px" if v is not None else "—"  # noqa: E731
    ours = _BOARD_MODELS.get(str(bb.get("model", "alpha")), str(bb.get("model")))
    rows = [("Board views used", _num(bb.get("views_used"))),
            ("Views skipped (board not found)", ", ".join(bb.get("views_skipped") or [])
             or "none"),
            ("Corners used", _num(bb.get("corners_used"))),
            ("Corners flagged as outliers", _num(bb.get("outliers"))),
            ("Model chosen by held-out error", ours),
            ("Reprojection rms, ours (all views fitted)", px(bb.get("reprojection_rms_px"))),
            ("Held-out rms, ours (leave one view out)", px(bb.get("heldout_rms_px"))),
            ("OpenCV fisheye (Kannala–Brandt): train / held-out rms",
             f"{px(oc.get('train_rms_px'))} / {px(oc.get('heldout_rms_px'))}"),
            ("OpenCV fisheye status", str(oc.get("status", "—"))),
            ("Corners reach", f"{float(bb['reach_deg']):.1f}°" if bb.get("reach_deg")
             is not None else "—")]
    body = "<h3>Planar board</h3>" + _kv_table(rows)
    if bi is None or bi.table is None or not len(bi.table):
        return body + _note("No corner table was given: the board figures are left out.")
    body += _notes(bi.notes)
    t = bi.table
    svg = page.fig("board residuals", "board_residuals_figure", t)
    if svg:
        n_views = t["view"].astype(str).nunique()
        body += _figure(svg, f"{n_views} views, {len(t)} corners. "
                        "Each view's corners (gray dots, sensor px, y down) and the "
                        "fit's residual at each one (model − measured), drawn as an arrow "
                        "exaggerated by the factor in the title; every view on the same "
                        "scale; red arrows are corners the robust likelihood flags as "
                        "outliers.")
    svg = _board_radius(page, t, bi, ours)
    if svg:
        body += _figure(svg, "Length of each corner's held-out residual (its view left out "
                        "of the fit, then only its pose fitted), px, against its distance "
                        "from the fitted image centre, px, for our model and for OpenCV's "
                        "fisheye model on the same corners; lines: rms in radius bins of "
                        "equal counts.")
    return body


def _board_radius(page: _Page, t, bi: BoardInputs, ours: str) -> str | None:
    """The residual-against-radius figure (ours, and OpenCV's where it ran)."""
    cx, cy = bi.centre_xy_px or (np.nan, np.nan)
    r_px = np.hypot(t["x_px"].to_numpy(float) - cx, t["y_px"].to_numpy(float) - cy)
    res = {ours: np.hypot(t["heldout_x_px"].to_numpy(float),
                          t["heldout_y_px"].to_numpy(float))}
    if {"opencv_heldout_x_px", "opencv_heldout_y_px"} <= set(t.columns):
        res["OpenCV fisheye"] = np.hypot(t["opencv_heldout_x_px"].to_numpy(float),
                                         t["opencv_heldout_y_px"].to_numpy(float))
    if not np.isfinite(r_px).any():
        return None
    return page.fig("board radius", "board_radius_figure", r_px, res)


def _pupil_rows(mb: Mapping) -> list[tuple[str, str]]:
    """The entrance pupil where it was measured: its offset and, where the walk was
    considered, the walk with its interval or why it was not kept (issue 18)."""
    d, sel = mb.get("pupil_offset_mm"), mb.get("pupil_walk_selected")
    rows = []
    if isinstance(d, Mapping) and d.get("ci95") and d["ci95"][1] > d["ci95"][0]:
        rows.append(("Entrance pupil ahead of the table's centre d", _est(d, unit=" mm")))
    if isinstance(sel, Mapping) and sel.get("considered"):
        lnb = sel.get("log_bayes_factor_typeb")
        txt = (_est(mb.get("pupil_walk_mm"), unit=" mm") + " (kept" if sel.get("kept")
               else "not kept (the edges do not support it")
        rows.append(("Pupil walk w: d + w·(1 − cos θ)",
                     txt + (f"; ln B = {lnb:.1f})" if lnb is not None else ")")))
    return rows


def _mapping_numbers(mb: Mapping) -> str:
    """The mapping's numbers: f, α, c, the compression at 90°, the edges used."""
    rows = [("Focal length f", _est(mb.get("focal_length_mm"), unit=" mm")),
            ("α", _est(mb.get("alpha"), digits=3)),
            ("c = f/α", _est(mb.get("c_mm"), unit=" mm") if mb.get("c_mm") is not None
             else "— (α ≤ 0: r = f·sinh(|α|θ)/|α|)" if mb else "—")]
    comp = mb.get("compression_90") or {}
    rows.append(("Compression @ 90° (square ratio)",
                 _est(comp.get("square"), fixed=1, scale=100, unit=" %")
                 if comp.get("square") is not None else "— (the edges used do not reach 90°)"))
    rows.append(("r′(90°)/r′(0)", _est(comp.get("derivative"), fixed=1, scale=100,
                                        unit=" %")))
    rows += _pupil_rows(mb)
    if mb.get("edges_used") is not None:
        rows.append(("Edges used", _num(mb["edges_used"])))
    if mb.get("edge_residual_rms_px") is not None:
        rows.append(("Edge residual RMS", f"{_num(mb['edge_residual_rms_px'])} px"))
    if mb.get("reach_deg") is not None:
        rows.append(("Edges reach", f"{float(mb['reach_deg']):.1f}°"))
    return _kv_table(rows)


def _f_alpha_samples(mi: MappingInputs, pitch) -> tuple:
    """Posterior samples of f (mm) and α, or (None, None)."""
    samples = None if mi.samples is None else np.asarray(mi.samples, float)
    if samples is None or samples.ndim != 2 or len(mi.param_names) != samples.shape[1]:
        return None, None
    i_f, i_a = _param_index(mi.param_names, "f"), _param_index(mi.param_names, "alpha")
    if i_f is None or i_a is None:
        return None, None
    f_s, a_s = samples[:, i_f], samples[:, i_a]
    if mi.param_names[i_f].lower().startswith("f_px") and pitch:
        f_s = f_s * pitch
    return f_s, a_s


def _radius_figures(page: _Page, results: Mapping, mi: MappingInputs, mb: Mapping) -> str:
    """r(θ) with its residuals, and the departure from f-theta."""
    f_mm = mi.f_mm if mi.f_mm is not None else (mb.get("focal_length_mm") or {}).get("value")
    alpha = mi.alpha if mi.alpha is not None else (mb.get("alpha") or {}).get("value")
    pitch = mi.pixel_pitch_mm or (results.get("session") or {}).get("pixel_pitch_mm")
    if mi.edges is None:
        return _note("No edge table was given: the r(θ) figures are left out.")
    if not (len(mi.edges) and f_mm is not None and alpha is not None and pitch):
        return ""
    f_s, a_s = _f_alpha_samples(mi, pitch)
    model = {"f_mm": float(f_mm), "alpha": float(alpha), "pixel_pitch_mm": float(pitch),
             "f_samples": f_s, "alpha_samples": a_s}
    body = ""
    svg = page.fig("r(θ)", "mapping_figure", mi.edges, **model)
    if svg:
        body += _figure(svg, "Top: the radius of every tape edge against its field angle "
                        "(both halves of the picture), the fitted model with its 95 % "
                        "band, and the f-theta line. Bottom: residuals (data − model) with "
                        "each edge's 1σ; crosses are edges the fit rejected.")
    svg = page.fig("departure", "departure_figure", mi.edges, **model)
    if svg:
        body += _figure(svg, "Departure from f-theta, 100·(r − f·θ)/(f·θ), with f the "
                        "fitted paraxial focal length (the paper's §2.2.2 plot). Edges "
                        "within 2° of the axis are not drawn (the ratio is noise there).")
    return body


def _convergence(mi: MappingInputs, samples) -> str:
    """The sampler's length, autocorrelation times and convergence, as a table."""
    rows = []
    if mi.n_steps is not None:
        rows.append(("Steps", _num(mi.n_steps)))
    if mi.tau is not None:
        tau = np.atleast_1d(np.asarray(mi.tau, float))
        rows.append(("Autocorrelation time τ", ", ".join(_num(t, 3) for t in tau) + " steps"))
        if mi.n_steps:
            rows.append(("Chain length / τ", _num(mi.n_steps / np.nanmax(tau), 3)))
    if mi.converged is not None:
        rows.append(("Converged", "yes" if mi.converged else "NO"))
    if samples is not None:
        rows.append(("Posterior samples kept", _num(len(samples))))
    if not rows:
        return ""
    return "<h3>Posterior and convergence</h3>" + _kv_table(rows)


def _posterior_figures(page: _Page, mi: MappingInputs, samples) -> str:
    """The corner plot and the chain traces (f, α first, at most MAX_CORNER_PARAMS)."""
    if samples is None or len(mi.param_names) != samples.shape[-1]:
        return ""
    keep = _corner_columns(mi.param_names)
    names = [mi.param_names[i] for i in keep]
    truths = ([mi.truths.get(n) for n in names] if mi.truths else None)
    body = ""
    svg = page.fig("corner", "corner_figure", samples[:, keep], names, truths=truths)
    if svg:
        body += _figure(svg, "Posterior: marginal of each parameter (dashed: 16, 50, "
                        "84 % quantiles) and pairwise 1σ/2σ contours"
                        + ("; red lines: the true values." if truths else "."), cls="corner")
    tau = mi.tau
    if tau is not None and np.ndim(tau) == 1 and len(tau) == len(mi.param_names):
        tau = np.asarray(tau, float)[keep]
    elif tau is not None and np.ndim(tau) != 0:
        tau = None
    svg = page.fig("traces", "trace_figure", names,
                   chain=None if mi.chain is None else np.asarray(mi.chain)[..., keep],
                   samples=None if mi.chain is not None else samples[:, keep], tau=tau,
                   burn_in=mi.burn_in)
    if svg:
        body += _figure(svg, "Chain traces: every walker against step (a converged "
                        "chain looks like stationary noise, with no trend or stuck "
                        "walker)." if mi.chain is not None else
                        "Traces of the kept posterior samples in the sampler's order "
                        "(walkers interleaved): a converged chain looks like stationary "
                        "noise, with no trend or jump.")
    return body


def _edges_image(page: _Page, mi: MappingInputs) -> str:
    """The mapping image with its edges drawn, beside the zoom on the rim."""
    if mi.image is None or mi.edges is None or not {"x_px", "y_px"} <= set(mi.edges.columns):
        return ""
    e = mi.edges
    if mi.image_name is not None and "image" in e.columns:
        e = e[np.asarray(e["image"]).astype(str) == str(mi.image_name)]
    if "channel" in e.columns and (np.asarray(e["channel"]).astype(str) == "green").any():
        e = e[np.asarray(e["channel"]).astype(str) == "green"]
    svg = page.fig("mapping image", "edges_image_figure", mi.image,
                   x_px=np.asarray(e["x_px"], float), y_px=np.asarray(e["y_px"], float),
                   used=np.asarray(e["used"], bool) if "used" in e else None,
                   centre_xy_px=mi.centre_xy_px, zoom=mi.rim_zoom,
                   zoom_half_px=mi.zoom_half_px)
    if not svg:
        return ""
    return _figure(svg, "The mapping image with the edges found (orange circles; red "
                   "crosses: rejected), the image centre (blue +), and a zoom on the "
                   "outermost edge used.")

def _lateral(page: _Page, results: Mapping, inputs: ReportInputs) -> str:
    mb = results.get("mapping") if isinstance(results.get("mapping"), Mapping) else {}
    lc = mb.get("lateral_color_mm") if mb else None
    curves = inputs.mapping.lateral_color if inputs.mapping is not None else None
    if lc is None and not curves:
        return _section("lateral", "Lateral colour",
                        _note("No lateral colour was measured (it needs the red and blue "
                              "channels of the mapping images).", cls="dropped"))
    body = ""
    if lc is not None and isinstance(lc, Mapping) and lc and all(_is_float(k) for k in lc):
        # the fit's form: {"80": E (red − blue radius, mm), ...}
        rows = [(f"red − blue at {k}°", _est(v, digits=3, scale=1000, unit=" µm")
                 if v is not None else "— (not reached)") for k, v in lc.items()]
        body += _kv_table(rows)
        pts = [(float(k), v) for k, v in lc.items() if _is_estimate(v)]
        if not curves and len(pts) >= 2:
            t = np.array([a for a, _ in pts])
            d = np.array([1000 * float(v["value"]) for _, v in pts])
            sd = np.array([1000 * (float(v["ci68"][1]) - float(v["ci68"][0])) / 2
                           if v.get("ci68") else np.nan for _, v in pts])
            curves = {"red − blue": (t, d, sd)}
        lc = None
    if lc is not None:
        rows = []
        if _is_estimate(lc):
            rows.append(("lateral colour", _est(lc, unit=" mm")))
        elif isinstance(lc, Mapping):
            for k, v in lc.items():
                if isinstance(v, Mapping) and not _is_estimate(v):
                    rows += [(f"{_pretty(k)} at {kk}°" if _is_float(kk) else f"{_pretty(k)} {kk}",
                              _est(vv, digits=3, scale=1000, unit=" µm") if _is_estimate(vv)
                              else _num(vv)) for kk, vv in v.items()]
                else:
                    rows.append((_pretty(k), _est(v, digits=3, scale=1000, unit=" µm")
                                 if _is_estimate(v) else _num(v)))
        body += _kv_table(rows)
    if curves:
        svg = page.fig("lateral colour", "lateral_color_figure", curves)
        if svg:
            body += _figure(svg, "Differences of image radius between the colour channels "
                            "(µm on the sensor) against field angle, with 1σ bands.")
    return _section("lateral", "Lateral colour", body)


def _illumination(page: _Page, results: Mapping, inputs: ReportInputs) -> str:
    ib = results.get("illumination") if isinstance(results.get("illumination"),
                                                   Mapping) else None
    ii = inputs.illumination
    if ib is None and ii is None:
        return _section("illumination", "Relative illumination",
                        _dropped(results, inputs, "illumination", "relative illumination"))
    ii = ii or IlluminationInputs()
    ib = ib or {}
    rows = [(f"{k}°", _est(e, fixed=1, scale=100, unit=" %") if e is not None
             else "— (not reached)") for k, e in (ib.get("relative") or {}).items()]
    if ib.get("reach_deg") is not None:
        rows.append(("Field measured up to", f"{float(ib['reach_deg']):.1f}°"))
    lrd = ib.get("left_right_difference")
    if lrd is not None:
        if _is_estimate(lrd):
            rows.append(("Left − right", _est(lrd, digits=2, scale=100, unit=" points")))
        elif isinstance(lrd, Mapping):
            rows += [(f"Left − right at {k}°", _est(v, digits=2, scale=100, unit=" points"))
                     for k, v in lrd.items()]
    body = (_kv_table(rows) if rows else "") + _notes(ii.notes)
    angles = ii.angles_deg or [float(k) for k in (ib.get("relative") or {}) if _is_float(k)]
    if ii.table is not None and len(ii.table):
        svg = page.fig("relative illumination", "illumination_figure", ii.table,
                       angles_deg=angles)
        if svg:
            body += _figure(svg, "Image irradiance over that on the axis (green channel), "
                            "with its 68 % and 95 % credible bands; the left and right halves "
                            "of the picture separately; and two references: cos⁴θ and the "
                            "ideal f-theta lens, cosθ·sinθ/θ. Thin lines: the protocol's "
                            "angles.")
    if ii.gains:
        g = list(ii.gains.items())
        vals = np.array([v for _, v in g], float)
        body += ("<h3>Exposure gains (flicker)</h3>" +
                 _note(f"Relative exposure of each image fitted jointly with the lens and the "
                       f"wall: spread {100 * (vals.max() - vals.min()):.1f} % "
                       f"(max − min).", cls="small") +
                 _grid_table(["Image", "Gain"], [(k, f"{v:.4f}") for k, v in g],
                             cls="grid small"))
    return _section("illumination", "Relative illumination", body)


def _wall(page: _Page, results: Mapping, inputs: ReportInputs) -> str:
    ii = inputs.illumination
    if ii is None or ii.wall is None:
        return _section("wall", "The wall's unevenness",
                        _note("No wall map was given (it comes from the illumination stage).",
                              cls="dropped"))
    w = np.asarray(ii.wall, float)
    rel = w / np.nanmean(w)
    lo, hi = np.nanpercentile(rel, [1, 99])
    ext = ii.wall_extent_deg or (0, w.shape[1], w.shape[0], 0)
    body = _note(f"The wall's own radiance, estimated jointly with the lens: from "
                 f"{100 * lo:.0f} % to {100 * hi:.0f} % of its mean (1st to 99th percentile), "
                 f"i.e. a peak-to-peak unevenness of {100 * (hi - lo):.0f} %. This is what was "
                 "removed from the illumination curve.")
    svg = page.fig("wall", "wall_figure", w, extent_deg=tuple(ext),
                   x_label=ii.wall_labels[0], y_label=ii.wall_labels[1])
    if svg:
        body += _figure(svg, "Estimated wall radiance, % of its mean; light gray: wall "
                        "directions no image saw.")
    return _section("wall", "The wall's unevenness", body)


def _points(page: _Page, results: Mapping, inputs: ReportInputs) -> str | None:
    pi = inputs.points
    pb = results.get("points") if isinstance(results.get("points"), Mapping) else None
    if pi is None and pb is None:
        return None  # an optional stage: no section at all for table sessions
    body = _notes(pi.notes) if pi is not None else ""
    if pb:
        body += _kv_table([(k, _est(v) if _is_estimate(v) else _num(v))
                           for k, v in pb.items() if not isinstance(v, (list, Mapping))
                           or _is_estimate(v)])
    if pi is not None and pi.table is not None and len(pi.table):
        t = pi.table
        svg = page.fig("points", "points_figure", t, image=pi.image)
        if svg:
            body += _figure(svg, "Residuals of the points at known angles, and where they are "
                            "on the image.")
        cols = [c for c in ("name", "theta_deg", "x_px", "y_px", "residual_px", "used")
                if c in t.columns]
        rows = [[_num(v, 5) if not isinstance(v, str) else v for v in r]
                for r in t[cols].head(60).itertuples(index=False)]
        body += _grid_table(cols, rows, cls="grid small",
                            caption=f"Points (first {min(60, len(t))} of {len(t)})")
    return _section("points", "Points at known angles", body)


def _tables(results: Mapping, inputs: ReportInputs) -> str:
    curve = inputs.illumination.table if inputs.illumination is not None else None
    try:
        r41, r42 = T.rows_from_results(results, curve=curve)
    except T.TableError as exc:
        return _section("tables", "The paper's tables", _note(str(exc), cls="dropped"))
    if r41 is None and r42 is None:
        return _section("tables", "The paper's tables",
                        _note("No table: neither illumination nor mapping results.",
                              cls="dropped"))
    tabs = T.Tables(tuple(sorted(r41.cells)) if r41 else (),
                    (r41,) if r41 else (), (r42,) if r42 else ())
    body = T.format_tables(tabs, fmt="html")
    return _section("tables", "The paper's tables (Kumler & Bauer 2000, §4)", body)


def _exports(results: Mapping, inputs: ReportInputs) -> str | None:
    """The exports and their residuals (:func:`measure.export.report_section`); None
    without a mapping."""
    if not isinstance(results.get("mapping"), Mapping):
        return None
    from measure.export import report_section

    try:
        return report_section(dict(results), image_size=inputs.extra.get("image_size"),
                              illumination=getattr(inputs.illumination, "table", None))
    except (MeasureError, ValueError, ArithmeticError, KeyError, TypeError) as exc:
        return _section("exports", "Exports",
                        _note(f"exports left out ({type(exc).__name__}: {exc})"))


def _warnings(warnings: list[str]) -> str:
    if not warnings:
        return _section("warnings", "Warnings", _note("None."))
    items = "".join(f"<li>{_e(w)}</li>" for w in warnings)
    return _section("warnings", "Warnings", f"<ul class=\"warnings\">{items}</ul>")

