"""The lab report: one self-contained HTML page per session.

:func:`render_report` turns the ``results.json`` dict and a :class:`ReportInputs` of plain
arrays and tables into one HTML document: inline CSS, figures as inline SVG (raster parts
as base64 PNG inside them), no script, no font, nothing fetched (a Content-Security-Policy
says so to the browser), printable (``@media print``). Every piece of text is escaped.

Every part of :class:`ReportInputs` is optional: a stage that did not run simply drops its
section, and the page says why (the stage's status from ``results["stages"]``).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import html
import math
import pickle
import re
from collections.abc import Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from measure.errors import MeasureError
from measure.report import figures as F
from measure.report import tables as T

__all__ = [
    "FileRecord",
    "IlluminationInputs",
    "MappingInputs",
    "PointsInputs",
    "ReportImage",
    "ReportInputs",
    "ResponseInputs",
    "SessionInfo",
    "collect_versions",
    "example_report",
    "inputs_from_run",
    "render_report",
    "report_warnings",
    "thumbnail",
]

ReportImage = F.ReportImage
_FIGURE_ERRORS = (ValueError, KeyError, TypeError, IndexError, AttributeError)
#: skip reasons that lose nothing (shown in the stage table, not as warnings)
BENIGN_SKIPS = ("raw files are linear",)
#: |left − right| relative illumination (fraction) above which asymmetry is warned about
ASYMMETRY_LIMIT = 0.02


# --------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class FileRecord:
    """One input image of the session, as the report lists it."""

    file: str
    sha256: str = ""
    kind: str = ""                    # "bracket" | "mapping" | "illumination" | "points"
    exposure_s: float | None = None
    exposure_source: str | None = None  # "manifest" | "exif" | "none"
    rotation_deg: float | None = None


@dataclass(frozen=True)
class SessionInfo:
    """What was measured and how (all optional; ``results["session"]`` fills gaps)."""

    name: str | None = None
    lens: str | None = None
    camera: str | None = None
    camera_kind: str | None = None
    f_number: float | None = None
    pixel_pitch_mm: float | None = None
    protocol_name: str | None = None
    protocol_source: str | None = None
    folder: str | None = None
    files: Sequence[FileRecord | tuple] = ()


@dataclass(frozen=True)
class ResponseInputs:
    """The camera response for its figure.

    codes shape (N,); curves channel → (N,) relative exposure (NaN where unusable);
    residual_codes, residuals shape (M,): samples of the fit's residuals against code.
    """

    codes: np.ndarray
    curves: Mapping[str, np.ndarray]
    residual_codes: np.ndarray | None = None
    residuals: np.ndarray | None = None
    residual_label: str = "residual (log₂ exposure)"
    method: str | None = None
    residual_rms: np.ndarray | None = None   # (M,) with residual_codes: a binned profile
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class MappingInputs:
    """The mapping posterior and its data for the figures.

    Attributes
    ----------
    edges : DataFrame
        edges.csv (k, azimuth_deg, theta_deg, r_px, sigma_px, residual_px, used, image,
        channel, s_px, x_px, y_px).
    samples : ndarray, shape (n, p)
        Posterior samples; ``param_names`` (p,) names them (f as "f_mm" or "f_px",
        "alpha", ...).
    chain : ndarray, shape (n_steps, n_walkers, p), optional
        The whole chain, for the traces; without it the samples are drawn in order.
    tau : float or ndarray (p,)
        Integrated autocorrelation time(s), steps.
    f_mm, alpha : float
        Posterior medians (taken from results["mapping"] where absent).
    image : ReportImage, optional
        A thumbnail of one mapping image (its sensor scale inside); ``image_name`` says
        which (edges of that image are drawn); ``rim_zoom`` a full-resolution crop.
    lateral_color : mapping channel → (theta_deg (K,), delta_um (K,), sigma_um or None)
        Radius of the channel minus green's, micrometres, for the figure.
    truths : mapping name → value, optional
        Known true values (synthetic sessions), drawn on the corner plot.
    """

    edges: Any = None
    samples: np.ndarray | None = None
    param_names: Sequence[str] = ()
    chain: np.ndarray | None = None
    tau: Any = None
    n_steps: int | None = None
    burn_in: int | None = None
    converged: bool | None = None
    pixel_pitch_mm: float | None = None
    f_mm: float | None = None
    alpha: float | None = None
    image: F.ReportImage | None = None
    image_name: str | None = None
    rim_zoom: F.ReportImage | None = None
    centre_xy_px: tuple[float, float] | None = None
    lateral_color: Mapping[str, tuple] | None = None
    truths: Mapping[str, float] | None = None
    zoom_half_px: float | None = None
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class IlluminationInputs:
    """Relative illumination for its figures.

    table: illumination.csv (theta_deg, value, ci68_lo, ci68_hi, ci95_lo, ci95_hi, left,
    right; values relative, 1 on the axis); wall shape (H, W) with wall_extent_deg
    (left, right, bottom, top); gains: image → relative exposure gain (flicker).
    """

    table: Any = None
    wall: np.ndarray | None = None
    wall_extent_deg: tuple[float, float, float, float] | None = None
    wall_labels: tuple[str, str] = ("wall azimuth ψ (°)", "elevation (°)")
    gains: Mapping[str, float] | None = None
    angles_deg: Sequence[float] = ()
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class PointsInputs:
    """Points at known angles (stars): table with theta_deg, residual_px (used, name,
    x_px, y_px), and an image thumbnail."""

    table: Any = None
    image: F.ReportImage | None = None
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class ReportInputs:
    """Everything the report draws besides results.json; every field optional.

    versions: package → version (see :func:`collect_versions`); date: ISO text;
    warnings: lines to show; stages: stage → status (defaults to results["stages"]).
    """

    session: SessionInfo | None = None
    versions: Mapping[str, str] | None = None
    date: str | None = None
    response: ResponseInputs | None = None
    mapping: MappingInputs | None = None
    illumination: IlluminationInputs | None = None
    points: PointsInputs | None = None
    warnings: Sequence[str] = ()
    stages: Mapping[str, str] | None = None
    title: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


def collect_versions(packages: Sequence[str] = ("measure", "numpy", "scipy",
                                                 "opencv-contrib-python-headless", "rawpy",
                                                 "emcee", "matplotlib", "corner")
                     ) -> dict[str, str]:
    """Installed versions of ``packages`` ("not installed" where absent)."""
    from importlib import metadata

    out = {}
    for p in packages:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


# --------------------------------------------------------------------------- helpers
def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(x: Any, digits: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    return f"{v:.{digits}g}" if math.isfinite(v) else "—"


def _is_estimate(x: Any) -> bool:
    return isinstance(x, Mapping) and "value" in x and ("ci95" in x or "ci68" in x)


def _est(e: Any, *, digits: int = 4, scale: float = 1.0, unit: str = "",
         fixed: int | None = None) -> str:
    """An estimate as "v [lo, hi]" (95 %), text; "—" for None.

    ``fixed`` decimals (percentages: 1); otherwise as many decimals as the interval
    supports (one significant digit of its half-width), or ``digits`` significant
    digits when there is no interval.
    """
    if e is None:
        return "—"
    if not _is_estimate(e):
        return _num(e, digits) + unit
    v = float(e["value"]) * scale
    ci = e.get("ci95") or e.get("ci68")
    if fixed is not None:
        fmt = f".{fixed}f"
    elif ci is not None and float(ci[1]) > float(ci[0]):
        half = (float(ci[1]) - float(ci[0])) * abs(scale) / 2
        fmt = f".{int(min(8, max(0, -math.floor(math.log10(half)))))}f"
    else:
        fmt = f".{digits}g"
    def f(x: float) -> str:
        t = f"{x:{fmt}}"
        return t[1:] if t.startswith("-") and not t.strip("-0.") else t  # no "-0.00"

    s = f"{f(v)}{unit}"
    if ci is not None:
        s += f" [{f(float(ci[0]) * scale)}, {f(float(ci[1]) * scale)}]"
    return s


def _exposure(t: float | None) -> str:
    """A shutter time as photographers write it: "1/60 s (0.01667 s)", "0.5 s"."""
    if t is None:
        return "—"
    if 0 < t < 0.4:
        n = 1 / t
        return f"1/{n:.0f} s" if abs(n - round(n)) < 0.01 * n else f"1/{n:.1f} s"
    return f"{t:.4g} s"


def _kv_table(rows: Sequence[tuple[str, str]], *, cls: str = "kv") -> str:
    body = "".join(f"<tr><th scope=\"row\">{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    return f"<table class=\"{cls}\"><tbody>{body}</tbody></table>"


def _grid_table(head: Sequence[str], rows: Sequence[Sequence[Any]], *, cls: str = "grid",
                caption: str | None = None) -> str:
    h = [f"<div class=\"scroll\"><table class=\"{cls}\">"]
    if caption:
        h.append(f"<caption>{_e(caption)}</caption>")
    h.append("<thead><tr>" + "".join(f"<th scope=\"col\">{_e(c)}</th>" for c in head)
             + "</tr></thead><tbody>")
    for r in rows:
        h.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in r) + "</tr>")
    h.append("</tbody></table></div>")
    return "".join(h)


def _figure(svg: str, caption: str, *, cls: str = "") -> str:
    return (f"<figure class=\"{cls}\">{svg}<figcaption>{_e(caption)}</figcaption></figure>")


def _note(text: str, *, cls: str = "note") -> str:
    return f"<p class=\"{cls}\">{_e(text)}</p>"


def _notes(notes: Sequence[str]) -> str:
    """The stage's own remarks, as a small list (empty string when none)."""
    if not notes:
        return ""
    return ("<ul class=\"notes\">" + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>")


def _section(sid: str, title: str, body: str) -> str:
    return f"<section id=\"{sid}\"><h2>{_e(title)}</h2>{body}</section>"


class _Page:
    """Collects the sections and the problems met while drawing.

    With an ``executor`` (a process pool), :meth:`fig` only submits the drawing and returns
    a placeholder; :meth:`resolve` then waits and puts each SVG in its place. Matplotlib
    is single-threaded, so the figures of a report (2–3 s for a full session) are drawn on
    as many cores as the pool has.
    """

    def __init__(self, executor=None, memo: dict | None = None, *, ahead: bool = False):
        self.problems: list[str] = []
        self.executor = executor
        self.memo = memo  # figures submitted ahead (prefetch_figures), by what they draw
        self.ahead = ahead  # only submitting ahead: never draw here
        self._used: set = set()
        self._count = 0  # figures so far: each one's number tags its SVG ids
        # placeholder → (what, future, the call to repeat here if the pool breaks)
        self._pending: dict[str, tuple[str, Any, tuple]] = {}

    def fig(self, what: str, make, *args, **kwargs) -> str | None:
        """Draw one figure; a failure becomes a visible note instead of a lost report."""
        self._count += 1
        number = self._count
        if self.executor is not None:
            token = f"\x00figure-{number}\x00"
            key = _call_key(number, make, args, kwargs) if self.memo is not None else None
            fut = self.memo.get(key) if key is not None else None
            if fut is not None:
                self._used.add(key)
                self._pending[token] = (what, fut, (number, make, args, kwargs))
                return token
            try:
                fut = self.executor.submit(F.draw_numbered, number, make, args, kwargs)
            except (BrokenProcessPool, RuntimeError, AssertionError, OSError):
                # no pool (broken, shut down, or this process may not fork): draw here
                self.executor = None
            else:
                if key is not None:
                    self.memo[key] = fut
                    self._used.add(key)
                self._pending[token] = (what, fut, (number, make, args, kwargs))
                return token
        if self.ahead:
            return None  # no pool: the report draws it later, as usual
        try:
            return F.draw_numbered(number, make, args, kwargs)
        except _FIGURE_ERRORS as exc:
            self.problems.append(f"figure “{what}” could not be drawn: "
                                 f"{type(exc).__name__}: {exc}")
            return None

    def resolve(self, texts: list[str]) -> list[str]:
        """``texts`` with every placeholder replaced by its SVG (or a visible note)."""
        for key, fut in (self.memo or {}).items():
            if key not in self._used:
                fut.cancel()  # drawn ahead for inputs that changed since: not waited for
        svgs = {}
        for token, (what, fut, call) in self._pending.items():
            try:
                try:
                    svgs[token] = fut.result()
                except BrokenProcessPool:  # a worker died (memory): draw it here instead
                    svgs[token] = F.draw_numbered(*call)
            except _FIGURE_ERRORS as exc:
                self.problems.append(f"figure “{what}” could not be drawn: "
                                     f"{type(exc).__name__}: {exc}")
                svgs[token] = _note(f"(figure “{what}” could not be drawn)")
        out = []
        for t in texts:
            for token, svg in svgs.items():
                if token in t:
                    t = t.replace(token, svg)
            out.append(t)
        return out


def _call_key(number: int, make, args, kwargs) -> tuple | None:
    """What a figure call draws: its number, function and a digest of its arguments."""
    try:
        blob = pickle.dumps((args, kwargs), protocol=pickle.HIGHEST_PROTOCOL)
    except (pickle.PicklingError, TypeError, AttributeError):
        return None
    return (number, getattr(make, "__module__", ""), getattr(make, "__qualname__", repr(make)),
            hashlib.blake2b(blob, digest_size=16).hexdigest())


def prefetch_figures(results: Mapping[str, Any], inputs: ReportInputs, executor) -> dict:
    """Submit the response, mapping and lateral-colour figures now; returns the memo.

    The pipeline calls this as soon as the mapping is known, so those figures are drawn in
    the pool while the illumination stage runs (its fit keeps one core busy for seconds).
    :func:`render_report` given the memo takes each figure whose number, function and
    arguments are unchanged from it, and cancels the rest: a figure is never reused for
    different inputs. Any error here only means the figures are drawn later, as usual.
    """
    if executor is None:
        return {}
    page = _Page(executor, memo={}, ahead=True)
    for section in (_response, _mapping, _lateral):
        try:
            section(page, results, inputs)
        except Exception:  # a section that cannot be drawn yet is drawn by the report
            break
    return page.memo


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


# --------------------------------------------------------------------------- warnings
def _walk_estimates(obj: Any, path: str = ""):
    if _is_estimate(obj):
        yield path, obj
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            yield from _walk_estimates(v, f"{path}.{k}" if path else str(k))


def report_warnings(results: Mapping, inputs: ReportInputs | None = None) -> list[str]:
    """Every warning the report shows, in order, without duplicates.

    The stages' own warnings (``inputs.warnings``, ``results["warnings"]``, ``notes`` of
    the results' blocks), then what the report checks itself: stages that failed or were
    skipped (except for the reasons of :data:`BENIGN_SKIPS`),
    a posterior that did not converge, left/right asymmetry of the illumination beyond
    :data:`ASYMMETRY_LIMIT` whose 95 % interval excludes zero.
    """
    inputs = inputs or ReportInputs()
    out: list[str] = []
    out += [str(w) for w in inputs.warnings]
    out += [str(w) for w in results.get("warnings") or ()]
    for block in ("response", "mapping", "illumination", "points"):
        b = results.get(block)
        if isinstance(b, Mapping):
            out += [f"{block}: {w}" for w in b.get("warnings") or ()]
    stages = inputs.stages or results.get("stages") or {}
    for stage, status in stages.items():
        s = str(status)
        if s.startswith("failed") or (s.startswith("skipped")
                                      and not any(b in s for b in BENIGN_SKIPS)):
            out.append(f"stage {stage} {s}")
    conv = None
    if inputs.mapping is not None and inputs.mapping.converged is not None:
        conv = bool(inputs.mapping.converged)
    mp = results.get("mapping")
    if isinstance(mp, Mapping) and mp.get("converged") is not None:
        conv = bool(mp["converged"]) if conv is None else conv
    if conv is False:
        tau = inputs.mapping.tau if inputs.mapping is not None else None
        n = inputs.mapping.n_steps if inputs.mapping is not None else None
        extra = ""
        if tau is not None and n:
            t = float(np.nanmax(np.atleast_1d(np.asarray(tau, float))))
            extra = f" ({n} steps = {n / t:.0f} autocorrelation times)"
        out.append("mapping posterior not converged" + extra +
                   ": its intervals may be too narrow")
    ill = results.get("illumination")
    if isinstance(ill, Mapping) and ill.get("left_right_difference") is not None:
        for path, e in _walk_estimates(ill["left_right_difference"], "left_right_difference"):
            v = float(e["value"])
            lo, hi = (e.get("ci95") or [v, v])
            if abs(v) > ASYMMETRY_LIMIT and (lo > 0 or hi < 0):
                out.append(f"illumination asymmetric: {path} = {100 * v:+.1f} points "
                           f"(95 % [{100 * lo:+.1f}, {100 * hi:+.1f}]); the lens may be "
                           "decentred or the wall model incomplete")
    seen: set[str] = set()
    uniq = []
    for w in out:
        if w not in seen:
            seen.add(w)
            uniq.append(w)
    return uniq


# --------------------------------------------------------------------------- sections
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
    svg = page.fig("response", F.response_figure, ri.codes, ri.curves,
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
    if mb.get("edges_used") is not None:
        rows.append(("Edges used", _num(mb["edges_used"])))
    if mb.get("edge_residual_rms_px") is not None:
        rows.append(("Edge residual RMS", f"{_num(mb['edge_residual_rms_px'])} px"))
    if mb.get("reach_deg") is not None:
        rows.append(("Edges reach", f"{float(mb['reach_deg']):.1f}°"))
    body = _kv_table(rows) + _notes(mi.notes)

    f_mm = mi.f_mm if mi.f_mm is not None else (mb.get("focal_length_mm") or {}).get("value")
    alpha = mi.alpha if mi.alpha is not None else (mb.get("alpha") or {}).get("value")
    pitch = mi.pixel_pitch_mm or (results.get("session") or {}).get("pixel_pitch_mm")
    f_s = a_s = None
    samples = None if mi.samples is None else np.asarray(mi.samples, float)
    if samples is not None and samples.ndim == 2 and len(mi.param_names) == samples.shape[1]:
        i_f, i_a = _param_index(mi.param_names, "f"), _param_index(mi.param_names, "alpha")
        if i_f is not None and i_a is not None:
            f_s, a_s = samples[:, i_f], samples[:, i_a]
            if mi.param_names[i_f].lower().startswith("f_px") and pitch:
                f_s = f_s * pitch
    have_model = f_mm is not None and alpha is not None and pitch
    if mi.edges is not None and len(mi.edges) and have_model:
        svg = page.fig("r(θ)", F.mapping_figure, mi.edges, f_mm=float(f_mm),
                       alpha=float(alpha), pixel_pitch_mm=float(pitch), f_samples=f_s,
                       alpha_samples=a_s)
        if svg:
            body += _figure(svg, "Top: the radius of every tape edge against its field angle "
                            "(both halves of the picture), the fitted model with its 95 % "
                            "band, and the f-theta line. Bottom: residuals (data − model) with "
                            "each edge's 1σ; crosses are edges the fit rejected.")
        svg = page.fig("departure", F.departure_figure, mi.edges, f_mm=float(f_mm),
                       alpha=float(alpha), pixel_pitch_mm=float(pitch), f_samples=f_s,
                       alpha_samples=a_s)
        if svg:
            body += _figure(svg, "Departure from f-theta, 100·(r − f·θ)/(f·θ), with f the "
                            "fitted paraxial focal length (the paper's §2.2.2 plot). Edges "
                            "within 2° of the axis are left out (the ratio is noise there).")
    elif mi.edges is None:
        body += _note("No edge table was given: the r(θ) figures are left out.")
    conv_rows = []
    if mi.n_steps is not None:
        conv_rows.append(("Steps", _num(mi.n_steps)))
    if mi.tau is not None:
        tau = np.atleast_1d(np.asarray(mi.tau, float))
        conv_rows.append(("Autocorrelation time τ", ", ".join(_num(t, 3) for t in tau)
                          + " steps"))
        if mi.n_steps:
            conv_rows.append(("Chain length / τ", _num(mi.n_steps / np.nanmax(tau), 3)))
    if mi.converged is not None:
        conv_rows.append(("Converged", "yes" if mi.converged else "NO"))
    if samples is not None:
        conv_rows.append(("Posterior samples kept", _num(len(samples))))
    if conv_rows or samples is not None:
        body += "<h3>Posterior and convergence</h3>" + _kv_table(conv_rows)
    if samples is not None and len(mi.param_names) == samples.shape[-1]:
        keep = _corner_columns(mi.param_names)
        names = [mi.param_names[i] for i in keep]
        truths = ([mi.truths.get(n) for n in names] if mi.truths else None)
        svg = page.fig("corner", F.corner_figure, samples[:, keep], names, truths=truths)
        if svg:
            body += _figure(svg, "Posterior: marginal of each parameter (dashed: 16, 50, "
                            "84 % quantiles) and pairwise 1σ/2σ contours"
                            + ("; red lines: the true values." if truths else "."),
                            cls="corner")
        tau = mi.tau
        if tau is not None and np.ndim(tau) == 1 and len(tau) == len(mi.param_names):
            tau = np.asarray(tau, float)[keep]
        elif tau is not None and np.ndim(tau) != 0:
            tau = None
        svg = page.fig("traces", F.trace_figure, names,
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
    if mi.image is not None and mi.edges is not None and {"x_px", "y_px"} <= set(
            mi.edges.columns):
        e = mi.edges
        if mi.image_name is not None and "image" in e.columns:
            e = e[e["image"].astype(str) == str(mi.image_name)]
        if "channel" in e.columns and (e["channel"] == "green").any():
            e = e[e["channel"] == "green"]
        svg = page.fig("mapping image", F.edges_image_figure, mi.image,
                       x_px=e["x_px"].to_numpy(float), y_px=e["y_px"].to_numpy(float),
                       used=e["used"].to_numpy(bool) if "used" in e else None,
                       centre_xy_px=mi.centre_xy_px, zoom=mi.rim_zoom,
                       zoom_half_px=mi.zoom_half_px)
        if svg:
            body += _figure(svg, "The mapping image with the edges found (orange circles; "
                            "red crosses: rejected), the image centre (blue +), and a zoom on "
                            "the outermost edge used.")
    return _section("mapping", "Radial mapping", body)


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
        svg = page.fig("lateral colour", F.lateral_color_figure, curves)
        if svg:
            body += _figure(svg, "Differences of image radius between the colour channels "
                            "(µm on the sensor) against field angle, with 1σ bands.")
    return _section("lateral", "Lateral colour", body)


def _pretty(key: Any) -> str:
    """A results key for a reader: "red_minus_green" → "red − green"."""
    return str(key).replace("_minus_", " − ").replace("_", " ")


def _is_float(x) -> bool:
    try:
        float(x)
    except (TypeError, ValueError):
        return False
    return True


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
        svg = page.fig("relative illumination", F.illumination_figure, ii.table,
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
    svg = page.fig("wall", F.wall_figure, w, extent_deg=tuple(ext),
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
        svg = page.fig("points", F.points_figure, t, image=pi.image)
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


# --------------------------------------------------------------------------- page
_CSS = """
:root{--ink:#1b1f24;--muted:#5b6570;--rule:#d8dde3;--accent:#1f4e79;--bg:#ffffff;
--warn-bg:#fff4e0;--warn:#7a4100;--ok-bg:#e8f5ec;--ok:#1e6b3a}
*{box-sizing:border-box}
html{background:var(--bg)}
body{font:15px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;
color:var(--ink);max-width:60rem;margin:0 auto;padding:1.5rem 1.25rem 4rem}
header{border-bottom:2px solid var(--accent);margin-bottom:1rem;padding-bottom:.5rem}
h1{font-size:1.6rem;margin:.2rem 0;color:var(--accent)}
.subtitle{color:var(--muted);margin:0}
h2{font-size:1.25rem;margin:2.2rem 0 .6rem;padding-bottom:.2rem;border-bottom:1px solid var(--rule)}
h3{font-size:1.02rem;margin:1.3rem 0 .4rem}
nav ol{display:flex;flex-wrap:wrap;gap:.2rem 1.1rem;padding:0;margin:.6rem 0 0;list-style:none;
font-size:.9rem}
nav a{color:var(--accent)}
table{border-collapse:collapse;margin:.5rem 0 1rem;font-variant-numeric:tabular-nums}
caption{text-align:left;font-weight:600;padding:.3rem 0}
th,td{padding:.25rem .6rem;border-bottom:1px solid var(--rule);vertical-align:top;text-align:left}
table.kv th{font-weight:500;color:var(--muted);white-space:nowrap;padding-right:1.2rem}
table.grid thead th,table.paper thead th{border-bottom:2px solid var(--ink);font-weight:600}
.scroll{overflow-x:auto;max-width:100%}
table.paper td.num{text-align:right;white-space:nowrap}
table.paper .ci{display:block;font-size:.8em;color:var(--muted)}
table.kv td{overflow-wrap:anywhere}
table.paper thead th:not(:first-child){text-align:right}
table.paper th[scope=row]{white-space:nowrap}
table.paper{width:100%}
table.paper th[scope=row]{font-weight:500}
table.files{font-size:.82rem;width:100%}
table.files td:last-child{font-family:ui-monospace,"DejaVu Sans Mono",monospace;
font-size:.74rem;word-break:break-all;color:var(--muted)}
.small,table.small{font-size:.85rem}
figure{margin:1.2rem 0;break-inside:avoid}
figure svg{display:block;width:100%;height:auto;max-width:100%}
figure.corner svg{max-width:44rem;margin:0 auto}
figcaption{font-size:.88rem;color:var(--muted);margin-top:.3rem}
.note{color:var(--ink)}
.dropped{background:#f2f4f7;border-left:4px solid var(--muted);padding:.5rem .8rem;
color:var(--muted)}
.badge{display:inline-block;padding:.3rem .8rem;border-radius:.3rem;font-weight:600;
margin:.2rem 0 .6rem}
.badge.warn{background:var(--warn-bg);color:var(--warn)}
.badge.ok{background:var(--ok-bg);color:var(--ok)}
.badge a{color:inherit}
ul.warnings{background:var(--warn-bg);color:var(--warn);padding:.6rem .8rem .6rem 2rem;
border-left:4px solid #e08a00;margin:.5rem 0}
ul.warnings li{margin:.2rem 0}
ul.notes{font-size:.88rem;color:var(--muted);margin:.3rem 0 .8rem;padding-left:1.3rem}
.table-legend{font-size:.82rem;color:var(--muted)}
footer{margin-top:3rem;border-top:1px solid var(--rule);padding-top:.5rem;font-size:.8rem;
color:var(--muted)}
@media (max-width:40rem){body{font-size:14px;padding:1rem .6rem}table.paper{font-size:.8rem}}
@media print{
@page{size:A4;margin:14mm 13mm}
body{font-size:10pt;max-width:none;padding:0}
nav{display:none}
h2{break-after:avoid;margin-top:1.2rem}
h3{break-after:avoid}
figure,table{break-inside:avoid}
figure svg{max-height:23cm}
.scroll{overflow:visible}
a{color:inherit;text-decoration:none}
.badge,ul.warnings,.dropped{-webkit-print-color-adjust:exact;print-color-adjust:exact}
}
"""

_SECTION_RE = re.compile(r'<section id="([^"]+)"><h2>(.*?)</h2>')
_CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; font-src 'none'; "
        "script-src 'none'; connect-src 'none'; base-uri 'none'; form-action 'none'")


def render_report(results: Mapping[str, Any], inputs: ReportInputs | None = None, *,
                  executor=None, memo: dict | None = None) -> str:
    """The whole lab report as one self-contained HTML page.

    Parameters
    ----------
    results : mapping
        The results.json dict (CONTRACT.md; extra keys of the stages are shown where
        known: ``mapping.lateral_color_mm``, ``illumination.left_right_difference``,
        ``warnings``).
    inputs : ReportInputs, optional
        Arrays and tables for the figures; any missing part drops its section with a note.
    executor : concurrent.futures.Executor, optional
        Draw the figures there (a process pool: :func:`figure_pool`); default: in turn.
    memo : dict, optional
        Figures already submitted by :func:`prefetch_figures` (with the same executor).

    Returns
    -------
    str
        UTF-8 HTML text (write it with ``measure.results.atomic_write_text``).

    Examples
    --------
    >>> page = render_report({"schema": "measure.results/1", "session": {"lens": "A & B"}})
    >>> "A &amp; B" in page and "<script" not in page
    True
    """
    inputs = inputs or ReportInputs()
    page = _Page(executor, memo if executor is not None else None)
    sections = [_session(results, inputs),
                _response(page, results, inputs),
                _mapping(page, results, inputs),
                _lateral(page, results, inputs),
                _illumination(page, results, inputs),
                _wall(page, results, inputs)]
    pts = _points(page, results, inputs)
    if pts:
        sections.append(pts)
    sections.append(_tables(results, inputs))
    exports = _exports(results, inputs)
    if exports:
        sections.append(exports)
    sections = page.resolve(sections)
    warnings = report_warnings(results, inputs) + page.problems
    rs = results.get("session") or {}
    si = inputs.session or SessionInfo()
    lens = si.lens or rs.get("lens") or "lens"
    fno = si.f_number or rs.get("f_number")
    title = inputs.title or (f"{lens} @ f/{_num(fno)}" if fno else str(lens))
    sub = " · ".join(str(x) for x in (si.camera or rs.get("camera"),
                                      si.name or rs.get("name"), inputs.date) if x)
    nav_items = [("summary", "Summary"), ("warnings", "Warnings")] + [
        m.groups() for s in sections for m in [_SECTION_RE.match(s)] if m]
    nav = "<nav aria-label=\"Contents\"><ol>" + "".join(
        f"<li><a href=\"#{sid}\">{label}</a></li>" for sid, label in nav_items) + "</ol></nav>"
    versions = inputs.versions or {}
    footer = ("<footer>Made by measure " + _e(versions.get("measure", _own_version()))
              + " — lens measurement by the round-table method of Kumler &amp; Bauer (2000). "
              "This page is self-contained: it loads nothing from anywhere.</footer>")
    body = (f"<header><h1>Lens report: {_e(title)}</h1><p class=\"subtitle\">{_e(sub)}</p>"
            f"{nav}</header><main>" + _summary(results, inputs, warnings)
            + _warnings(warnings) + "".join(sections) + "</main>" + footer)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta http-equiv=\"Content-Security-Policy\" content=\"{_CSP}\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_e(title)} — lens report</title><style>{_CSS}</style></head>"
            f"<body>{body}</body></html>\n")


def figure_pool(workers: int | None = None):
    """A process pool for :func:`render_report`'s figures, or None on one core.

    Workers are forked (not spawned: a spawned worker re-imports the caller's main
    script, which breaks a script that calls :func:`measure.run` without a
    ``__main__`` guard). The pipeline forks them before its stages' thread pools run.
    """
    import concurrent.futures
    import multiprocessing
    import os

    n = workers or min(2, os.cpu_count() or 1)
    if n < 2 or multiprocessing.current_process().daemon:
        return None  # (a daemonic process, e.g. a multiprocessing.Pool worker, may not fork)
    if "fork" not in multiprocessing.get_all_start_methods():
        return None
    ctx = multiprocessing.get_context("fork")
    return concurrent.futures.ProcessPoolExecutor(max_workers=n, mp_context=ctx)


def _own_version() -> str:
    from measure import __version__

    return __version__


# --------------------------------------------------------------------------- from a run
_INPUT_ERRORS = (AttributeError, TypeError, ValueError, KeyError, IndexError, OSError)


def _display_uint8(data, *, code_max: float | None = None) -> np.ndarray:
    """A plane's data as 8-bit gray for display: codes scaled, linear data gamma-encoded."""
    d = np.asarray(data, dtype=np.float64)
    if np.issubdtype(np.asarray(data).dtype, np.floating):  # linear (raw): encode for the eye
        top = np.nanpercentile(d, 99.5) or 1.0
        d = np.clip(d / top, 0, 1) ** (1 / 2.2)
    else:
        d = d / float(code_max or np.nanmax(d) or 1.0)
    return np.nan_to_num(np.clip(d * 255, 0, 255)).round().astype(np.uint8)


def thumbnail(plane, *, max_width: int = 640, caption: str = "",
              code_max: float | None = None) -> F.ReportImage:
    """A block-averaged thumbnail of a ``Plane`` (data, x0_px, y0_px, step_px) for the report.

    The result keeps the sensor geometry: thumbnail pixel (i, j) sits at the centre of its
    block of plane pixels.
    """
    data = np.asarray(plane.data)
    h, w = data.shape[:2]
    k = max(1, int(np.ceil(w / max_width)))
    hh, ww = (h // k) * k, (w // k) * k
    from skimage.measure import block_reduce

    small = block_reduce(data[:hh, :ww].astype(np.float64), (k, k), np.mean).astype(
        data.dtype if data.dtype.kind == "f" else np.float64)
    if data.dtype.kind != "f":
        small = small.round()
    step = float(plane.step_px)
    x0 = float(plane.x0_px) + step * (k - 1) / 2
    y0 = float(plane.y0_px) + step * (k - 1) / 2
    disp = _display_uint8(small if data.dtype.kind == "f" else small.astype(np.int64),
                          code_max=code_max)
    return F.ReportImage(disp, x0, y0, step * k, caption)


def _crop(plane, x_px: float, y_px: float, half_px: float, *, code_max=None,
          caption: str = "") -> F.ReportImage | None:
    """A full-resolution crop of a plane around a sensor point (None outside the plane)."""
    step = float(plane.step_px)
    j = round((x_px - plane.x0_px) / step)
    i = round((y_px - plane.y0_px) / step)
    n = int(np.ceil(half_px / step))
    h, w = np.asarray(plane.data).shape[:2]
    i0, i1, j0, j1 = max(0, i - n), min(h, i + n + 1), max(0, j - n), min(w, j + n + 1)
    if i1 <= i0 or j1 <= j0:
        return None
    data = np.asarray(plane.data)[i0:i1, j0:j1]
    return F.ReportImage(_display_uint8(data, code_max=code_max),
                         float(plane.x0_px) + step * j0, float(plane.y0_px) + step * i0, step,
                         caption)


def _edge_xy(edges, cameras_by_image: Mapping[str, Any]):
    """Sensor (x, y) of every edge from its signed azimuth, radius and its image's camera."""
    x = np.full(len(edges), np.nan)
    y = np.full(len(edges), np.nan)
    img = edges["image"].astype(str).to_numpy() if "image" in edges else np.array([""] * len(edges))
    sign = np.sign(edges["azimuth_deg"].to_numpy(float)) if "azimuth_deg" in edges else 1.0
    r = np.abs(edges["r_px"].to_numpy(float))
    for name, cam in cameras_by_image.items():
        sel = img == str(name)
        # a direction to the camera's left (azimuth > 0) is imaged left of the centre
        off = -np.broadcast_to(sign, r.shape)[sel] * r[sel]
        x[sel] = cam.centre_x_px + np.cos(cam.roll_rad) * off
        y[sel] = cam.centre_y_px + np.sin(cam.roll_rad) * off
    return x, y


def inputs_from_run(*, session=None, response=None, mapping=None, illumination=None,
                    images=None, notes: Sequence[str] = (), points=None,
                    versions: Mapping[str, str] | None = None,
                    date: str | None = None) -> ReportInputs:
    """:class:`ReportInputs` from the stage results of one run (duck-typed, all optional).

    Parameters
    ----------
    session : measure.session.Session, optional
    response : measure.response.ResponseCurve, optional
    mapping : object with ``posterior`` (MappingPosterior or the points posterior),
        ``cameras`` and ``source``, or a MappingPosterior itself, optional
    illumination : measure.illumination.IlluminationProfile, optional
    images : the pipeline's image store (``sha256(path)``, ``load(shots, channels, label=)``),
        for the files' hashes and the mapping thumbnail, optional
    notes : sequence of str
        The run's warnings (shown in the Warnings section).

    A part that cannot be read is left out, and a warning says so; this never raises
    for a stage result of an unexpected shape.
    """
    warnings = [str(n) for n in notes]
    si = rin = mi = ii = pi = None

    def fail(what, exc):
        warnings.append(f"report: {what} left out ({type(exc).__name__}: {exc})")

    if session is not None:
        try:
            files = []
            shots = session.shots() if callable(session.shots) else session.shots
            for sh in shots:
                sha = ""
                if images is not None:
                    try:
                        sha = images.sha256(sh.path)
                    except _INPUT_ERRORS:
                        sha = ""
                files.append(FileRecord(sh.file, sha, sh.kind, sh.exposure_s,
                                        "manifest" if sh.exposure_s is not None
                                        else "EXIF (or none)", sh.rotation_deg))
            for spec in getattr(session, "points", ()) or ():
                files.append(FileRecord(str(getattr(spec, "image", spec)), "", "points"))
            prot = session.protocol
            si = SessionInfo(name=session.name, lens=session.lens_model,
                             camera=session.camera_model, camera_kind=session.camera_kind,
                             f_number=session.f_number, pixel_pitch_mm=session.pixel_pitch_mm,
                             protocol_name=getattr(prot, "name", None),
                             protocol_source=str(getattr(prot, "source", "") or "") or None,
                             folder=str(session.root), files=tuple(files))
        except _INPUT_ERRORS as exc:
            fail("session details", exc)
    if response is not None:
        try:
            ref = "green" if "green" in response.exposure else next(iter(response.exposure))
            prof = (getattr(response, "residuals", None) or {}).get(ref)
            rin = ResponseInputs(
                np.asarray(response.codes), dict(response.exposure),
                residual_codes=None if prof is None else np.asarray(prof.code, float),
                residuals=None if prof is None else np.asarray(prof.median, float),
                residual_rms=None if prof is None else np.asarray(prof.rms, float),
                residual_label=f"{ref} residual (ln exposure)", method=response.method,
                notes=tuple(getattr(response, "notes", ()) or ()))
        except _INPUT_ERRORS as exc:
            fail("response figure", exc)
    post = getattr(mapping, "posterior", mapping)
    source = getattr(mapping, "source", "tape")
    if post is not None and source == "points":
        pts_post, post = post, None
        points = points if points is not None else pts_post
    if post is not None:
        try:
            edges = getattr(post, "edges", None)
            cams = list(getattr(mapping, "cameras", None) or getattr(post, "cameras", ()) or ())
            shots = list(getattr(session, "mapping", ()) or ()) if session is not None else []
            by_image = {sh.file: c for sh, c in zip(shots, cams, strict=False)}
            if edges is not None and len(edges) and not {"x_px", "y_px"} <= set(edges.columns):
                edges = edges.copy()
                edges["x_px"], edges["y_px"] = _edge_xy(edges, by_image)
            thumb = zoom = None
            centre = None
            zoom_half = None
            if images is not None and shots:
                try:
                    im = images.load(shots[:1], ("green", "red", "blue"), label="mapping")[0]
                    plane = im.planes["green"]
                    thumb = thumbnail(plane, code_max=None if im.linear else im.code_max,
                                      caption=f"{shots[0].file} (green, reduced)")
                    cam = by_image.get(shots[0].file)
                    if cam is not None:
                        centre = (cam.centre_x_px, cam.centre_y_px)
                    if edges is not None and len(edges) and centre is not None:
                        e = edges[(edges["image"].astype(str) == shots[0].file)
                                  & (edges.get("channel", "green") == "green")]
                        if "used" in e:
                            e = e[e["used"].astype(bool)]
                        if len(e):
                            d = np.hypot(e["x_px"] - centre[0], e["y_px"] - centre[1])
                            kk = int(np.nanargmax(d.to_numpy(float)))
                            zoom_half = 0.06 * im.width_px
                            zoom = _crop(plane, float(e["x_px"].iloc[kk]),
                                         float(e["y_px"].iloc[kk]), zoom_half,
                                         code_max=None if im.linear else im.code_max)
                except (*_INPUT_ERRORS, MeasureError) as exc:
                    fail("mapping image", exc)
            blk = getattr(post, "block", {}) or {}
            f_med = (blk.get("focal_length_mm") or {}).get("value")
            a_med = (blk.get("alpha") or {}).get("value")
            mi = MappingInputs(
                edges=edges, samples=np.asarray(post.samples), param_names=tuple(post.param_names),
                tau=getattr(post, "tau", None), n_steps=getattr(post, "n_steps", None),
                converged=getattr(post, "converged", None),
                pixel_pitch_mm=getattr(session, "pixel_pitch_mm", None),
                f_mm=f_med, alpha=a_med, image=thumb,
                image_name=shots[0].file if shots else None, rim_zoom=zoom,
                centre_xy_px=centre, zoom_half_px=zoom_half,
                chain=getattr(post, "chain", None),
                notes=tuple(getattr(post, "notes", ()) or ()))
        except _INPUT_ERRORS as exc:
            fail("mapping figures", exc)
    if illumination is not None:
        try:
            prof = illumination
            wall = ext = None
            wm = getattr(prof, "wall", None)
            if wm is not None:
                az = np.asarray(wm.azimuth_deg, float)
                el = np.asarray(wm.elevation_deg, float)
                w = np.asarray(wm.relative, float)
                if az[0] < az[-1]:   # as seen from the camera: to the left (ψ > 0) on the left
                    w, az = w[:, ::-1], az[::-1]
                if el[0] < el[-1]:   # image rows from the top: high elevation first
                    w, el = w[::-1], el[::-1]
                wall, ext = w, (float(az[0]), float(az[-1]), float(el[-1]), float(el[0]))
            gains = None
            g = getattr(prof, "gains", None)
            shots = list(getattr(session, "illumination", ()) or ()) if session is not None else []
            if g is not None and len(g):
                names = [sh.file for sh in shots] if len(shots) == len(g) else [
                    f"image {i + 1}" for i in range(len(g))]
                gains = dict(zip(names, (float(v) for v in g), strict=True))
            angles = tuple(float(a) for a in (getattr(prof, "at_angles", {}) or {}))
            ii = IlluminationInputs(table=prof.table, wall=wall, wall_extent_deg=ext,
                                    wall_labels=("wall azimuth ψ (°; to the left positive, "
                                                 "as seen from the camera)", "elevation (°)"),
                                    gains=gains, angles_deg=angles,
                                    notes=tuple(getattr(prof, "notes", ()) or ()))
        except _INPUT_ERRORS as exc:
            fail("illumination figures", exc)
    if points is not None:
        try:
            pi = PointsInputs(table=getattr(points, "table", None),
                              notes=tuple(getattr(points, "notes", ()) or ()))
        except _INPUT_ERRORS as exc:
            fail("points", exc)
    return ReportInputs(session=si, versions=versions or collect_versions(), date=date or
                        _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
                        response=rin, mapping=mi, illumination=ii, points=pi,
                        warnings=tuple(warnings))


# --------------------------------------------------------------------------- example
def example_report(seed: int = 0, *, f_mm: float = 7.958, alpha: float = 0.46,
                   pixel_pitch_mm: float = 0.0118, reach_deg: float = 92.3,
                   lens: str = "Nikon 8mm f/2.8", f_number: float = 5.6,
                   n_params: int = 5) -> tuple[dict, ReportInputs]:
    """A small synthetic but self-consistent (results, inputs) pair for tests and docs.

    Edges lie on the model r(θ; f, α) (``measure.model.radius``) with 0.05 px noise; the
    posterior is a correlated normal around (f, α); the illumination curve passes through
    the paper's Nikon 8 mm @ f/5.6 values (97, 95, 74 % at 80, 88, 90°). Nothing here is a
    measurement: it only exercises every section of the report. ``n_params`` (2 to 5)
    trims the posterior to its first columns (f, α, centre x, centre y, roll): fewer
    panels draw faster.

    >>> results, inputs = example_report(reach_deg=89.4)
    >>> results["illumination"]["relative"]["90"] is None
    True
    """
    import pandas as pd

    from measure.model import radius, theta_from_radius
    from measure.results import estimate

    rng = np.random.default_rng(seed)
    f_px = f_mm / pixel_pitch_mm
    width, height = 2000, 1312
    cx, cy = width / 2 + 3.2, height / 2 - 2.1

    # posterior: f, α correlated (ρ = 0.8), plus the centre and roll; a chain with τ ≈ 25
    names = ["f_mm", "alpha", "cx_px", "cy_px", "roll_deg"]
    mean = np.array([f_mm, alpha, cx, cy, 0.8])
    sd = np.array([0.004, 0.0015, 0.05, 0.06, 0.01])
    corr = np.eye(5)
    corr[0, 1] = corr[1, 0] = 0.8
    cov = corr * np.outer(sd, sd)
    n_steps, n_walkers, burn = 1500, 16, 300
    chol = np.linalg.cholesky(cov)
    rho = np.exp(-1 / 12.5)  # AR(1): τ = (1 + ρ)/(1 − ρ) ≈ 25 steps
    chain = np.empty((n_steps, n_walkers, 5))
    z = rng.standard_normal((n_walkers, 5)) * 4  # start dispersed, then relax
    for t in range(n_steps):
        z = rho * z + np.sqrt(1 - rho**2) * rng.standard_normal((n_walkers, 5))
        chain[t] = mean + z @ chol.T
    n_params = int(min(max(n_params, 2), 5))
    chain = chain[..., :n_params]
    names = names[:n_params]
    samples = chain[burn:].reshape(-1, n_params)

    # edges on both sides of the centre, green (+ red and blue with a little lateral colour)
    k = np.arange(-46, 47)
    theta_deg = 2.0 * k + 0.37
    theta_deg = theta_deg[np.abs(theta_deg) <= min(reach_deg, 95)]
    rows = []
    for ch, lat_um in (("green", 0.0), ("red", 2.0), ("blue", -3.0)):
        th = np.radians(np.abs(theta_deg))
        r_true = radius(th, f_px, alpha) + lat_um * 1e-3 / pixel_pitch_mm * (th / (np.pi / 2)) ** 3
        sigma = 0.04 + 0.03 * (th / (np.pi / 2)) ** 2
        r_obs = r_true + rng.normal(0, sigma)
        s = np.sign(theta_deg) * r_obs
        used = np.abs(theta_deg) < 91.0
        rows.append(pd.DataFrame({
            "k": np.arange(len(theta_deg)), "azimuth_deg": theta_deg,
            "theta_deg": np.abs(theta_deg),
            "r_px": r_obs, "sigma_px": sigma, "residual_px": r_obs - radius(th, f_px, alpha),
            "used": used if ch == "green" else used & False | used, "image": "mapping/m00.jpg",
            "channel": ch, "s_px": s, "x_px": cx - s, "y_px": cy + 0.0 * s}))
    edges = pd.concat(rows, ignore_index=True)

    # the mapping thumbnail: image circle, checker tape along the horizon (1/8 scale)
    step = 8.0
    yy, xx = np.mgrid[0:height // 8, 0:width // 8]
    sx, sy = step * xx + 3.5, step * yy + 3.5
    rr = np.hypot(sx - cx, sy - cy)
    r_max = radius(np.radians(reach_deg), f_px, alpha)
    img = np.where(rr < r_max, 110, 8).astype(float)
    th_t = np.degrees(np.arctan2(np.abs(sx - cx), 1.0) * 0 + rr / f_px)  # rough θ for shading
    img *= np.clip(1.15 - (th_t / 120) ** 2, 0.4, 1.2)
    phi = np.where(sx < cx, 1, -1) * np.degrees(
        np.nan_to_num(theta_from_radius(np.abs(sx - cx), f_px, alpha), nan=np.pi))
    on_tape = (np.abs(sy - cy) < 0.03 * f_px) & (rr < r_max)
    img[on_tape] = np.where(np.floor((phi[on_tape] - 0.37) / 2.0) % 2 == 0, 235, 20)
    thumb = F.ReportImage(np.clip(img, 0, 255).astype(np.uint8), 3.5, 3.5, step,
                          "mapping/m00.jpg (1/8 scale)")

    fs, al = samples[:, 0], samples[:, 1]
    r90 = radius(np.pi / 2, fs, al)
    r88 = radius(np.radians(88), fs, al)
    r1 = radius(np.radians(1), fs, al)
    reach_ok = reach_deg >= 90
    mapping = {
        "focal_length_mm": estimate(fs), "alpha": estimate(al),
        "c_mm": estimate(fs / al) if alpha > 0 else None,
        "compression_90": {"square": estimate((r90 - r88) / (2 * r1)) if reach_ok else None,
                           "derivative": estimate(np.cos(al * np.pi / 2))},
        "edges_used": int(edges["used"][edges["channel"] == "green"].sum()),
        "edge_residual_rms_px": float(np.sqrt(np.mean(edges["residual_px"][
            edges["channel"] == "green"] ** 2))),
        "edges": "edges.csv", "converged": True,
        "lateral_color_mm": {"red_minus_green": {"80": {"value": 0.0014, "ci68": [0.0012, 0.0016],
                                                        "ci95": [0.0010, 0.0018]}},
                             "blue_minus_green": {"80": {"value": -0.0021,
                                                         "ci68": [-0.0023, -0.0019],
                                                         "ci95": [-0.0025, -0.0017]}}},
    }
    lat_t = np.arange(10, min(reach_deg, 90) + 1e-9, 10.0)
    lateral = {"red − green": (lat_t, 2.0 * (lat_t / 90) ** 3, np.full(lat_t.size, 0.25)),
               "blue − green": (lat_t, -3.0 * (lat_t / 90) ** 3, np.full(lat_t.size, 0.25))}

    # illumination: through the paper's Nikon 8 mm @ f/5.6 numbers
    t = np.arange(0.0, np.floor(reach_deg * 2) / 2 + 1e-9, 0.5)

    def curve(x):
        base = 1 - 0.03 * (x / 80) ** 4
        return base * (1 - 0.25 / (1 + np.exp(-(x - 89.3) / 0.35)))

    v = curve(t) / curve(0.0)
    half = 0.002 + 0.01 * (t / 90) ** 3
    table = pd.DataFrame({"theta_deg": t, "value": v, "ci68_lo": v - half, "ci68_hi": v + half,
                          "ci95_lo": v - 2 * half, "ci95_hi": v + 2 * half,
                          "left": v * (1 + 0.004 * t / 90), "right": v * (1 - 0.004 * t / 90)})
    relative = {}
    for a in (80.0, 88.0, 90.0, 100.0):
        if a <= reach_deg:
            va = float(np.interp(a, t, v))
            ha = float(np.interp(a, t, half))
            relative[f"{a:g}"] = {"value": va, "ci68": [va - ha, va + ha],
                                  "ci95": [va - 2 * ha, va + 2 * ha]}
        else:
            relative[f"{a:g}"] = None
    wy, wx = np.mgrid[-30:30.1:1.0, -150:150.1:2.0]
    wall = 1 + 0.18 * np.cos(np.radians(wx) * 1.3) + 0.06 * wy / 30 + rng.normal(0, 0.005,
                                                                                 wx.shape)
    gains = {f"illumination/w{i:02d}.jpg": float(1 + 0.02 * np.sin(i)) for i in range(9)}

    results = {
        "schema": "measure.results/1",
        "session": {"name": "nikon-8mm-f5.6", "lens": lens, "camera": "Nikon D1",
                    "f_number": f_number, "pixel_pitch_mm": pixel_pitch_mm},
        "stages": {"ingest": "ran", "response": "ran", "mapping": "ran",
                   "illumination": "ran", "points": "skipped: no points images",
                   "report": "ran"},
        "response": {"linear": False, "method": "debevec1997", "curve": "response.csv"},
        "mapping": mapping,
        "illumination": {"relative": relative, "reach_deg": float(reach_deg),
                         "curve": "illumination.csv",
                         "left_right_difference": {"value": 0.004, "ci68": [0.001, 0.007],
                                                   "ci95": [-0.002, 0.010]}},
    }
    codes = np.arange(256.0)
    curves = {ch: np.where((codes > 2) & (codes < 252), (codes / 255) ** g, np.nan)
              for ch, g in (("red", 2.15), ("green", 2.2), ("blue", 2.3))}
    rc = rng.integers(3, 252, 3000).astype(float)
    resid = rng.normal(0, 0.02 + 0.05 * np.exp(-rc / 20), rc.size)
    files = ([FileRecord(f"bracket/b{i:02d}.jpg", f"{rng.integers(2**63):016x}" * 4, "bracket",
                         0.5 / 2**i, "exif") for i in range(7)]
             + [FileRecord("mapping/m00.jpg", f"{rng.integers(2**63):016x}" * 4, "mapping",
                           1 / 60, "manifest", 0.0)]
             + [FileRecord(k, f"{rng.integers(2**63):016x}" * 4, "illumination", 1 / 30,
                           "manifest", -80.0 + 20 * i) for i, k in enumerate(gains)])
    inputs = ReportInputs(
        session=SessionInfo(name="nikon-8mm-f5.6", lens=lens, camera="Nikon D1",
                            camera_kind="digital", f_number=f_number,
                            pixel_pitch_mm=pixel_pitch_mm, protocol_name="kumler-bauer-2000",
                            protocol_source="bundled: protocols/kumler-bauer-2000.toml",
                            folder="sample_data/nikon-8mm-f5.6", files=tuple(files)),
        versions=collect_versions(), date="2026-12-14 03:30 UTC",
        response=ResponseInputs(codes, curves, rc, resid, method="debevec1997"),
        mapping=MappingInputs(edges=edges, samples=samples, param_names=tuple(names),
                              chain=chain,
                              tau=np.array([25.0, 24.0, 26.0, 25.5, 23.9])[:n_params],
                              n_steps=n_steps, burn_in=burn, converged=True,
                              pixel_pitch_mm=pixel_pitch_mm, image=thumb,
                              image_name="mapping/m00.jpg", centre_xy_px=(cx, cy),
                              lateral_color=lateral,
                              truths={"f_mm": f_mm, "alpha": alpha}),
        illumination=IlluminationInputs(table=table, wall=wall,
                                        wall_extent_deg=(-150, 150, -30, 30), gains=gains,
                                        angles_deg=(80.0, 88.0, 90.0, 100.0)),
        warnings=("bracket/b00.jpg: 3.2 % of the wall pixels are saturated (masked)",))
    return results, inputs
