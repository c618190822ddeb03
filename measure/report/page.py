"""The lab report: one self-contained HTML page per session.

:func:`render_report` turns the ``results.json`` dict and a :class:`ReportInputs` of plain
arrays and tables into one HTML document: inline CSS, figures as inline SVG (raster parts
as base64 PNG inside them), no script, no font, nothing fetched (a Content-Security-Policy
says so to the browser), printable (``@media print``). Every piece of text is escaped.

Every part of :class:`ReportInputs` is optional: a stage that did not run simply drops its
section, and the page says why (the stage's status from ``results["stages"]``).

The steps live in their own modules: :mod:`~measure.report.inputs` (what is drawn, and
:func:`inputs_from_run`), :mod:`~measure.report.sections` (one function per section),
:mod:`~measure.report.checks` (the warnings), :mod:`~measure.report.markup` (HTML pieces
and CSS), :mod:`~measure.report.pool` (where figures are drawn) and
:mod:`~measure.report.figures` (numpy → SVG by :mod:`measure.report.svg`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

from measure.report.budget import budget_section, budget_warnings
from measure.report.checks import ASYMMETRY_LIMIT, BENIGN_SKIPS, report_warnings
from measure.report.example import example_report
from measure.report.inputs import (
    BoardInputs,
    FileRecord,
    IlluminationInputs,
    MappingInputs,
    PointsInputs,
    ReportImage,
    ReportInputs,
    ResponseInputs,
    SessionInfo,
    collect_versions,
    inputs_from_run,
    thumbnail,
)
from measure.report.markup import _CSP, _CSS, _e, _num
from measure.report.pool import _Page, figure_pool, warm_worker
from measure.report.sections import (
    MAX_CORNER_PARAMS,
    _exports,
    _illumination,
    _lateral,
    _mapping,
    _points,
    _response,
    _session,
    _summary,
    _tables,
    _wall,
    _warnings,
)

__all__ = [
    "ASYMMETRY_LIMIT",
    "BENIGN_SKIPS",
    "MAX_CORNER_PARAMS",
    "BoardInputs",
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
    "figure_pool",
    "inputs_from_run",
    "prefetch_figures",
    "render_report",
    "report_warnings",
    "thumbnail",
    "warm_worker",
]

_SECTION_RE = re.compile(r'<section id="([^"]+)"><h2>(.*?)</h2>')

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
    sections = page.resolve(_sections(page, results, inputs))
    warnings = report_warnings(results, inputs) + budget_warnings(results) + page.problems
    title, sub = _title(results, inputs)
    body = (f"<header><h1>Lens report: {_e(title)}</h1><p class=\"subtitle\">{_e(sub)}</p>"
            f"{_nav(sections)}</header><main>" + _summary(results, inputs, warnings)
            + _warnings(warnings) + "".join(sections) + "</main>" + _footer(inputs))
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta http-equiv=\"Content-Security-Policy\" content=\"{_CSP}\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_e(title)} — lens report</title><style>{_CSS}</style></head>"
            f"<body>{body}</body></html>\n")


def _sections(page: _Page, results: Mapping, inputs: ReportInputs) -> list[str]:
    """The sections after the summary and the warnings, in order (figures as
    placeholders while a pool draws them). Optional sections (points, exports) are left
    out where they have nothing to show."""
    sections = [_session(results, inputs),
                _response(page, results, inputs),
                _mapping(page, results, inputs),
                _lateral(page, results, inputs),
                _illumination(page, results, inputs),
                _wall(page, results, inputs),
                _points(page, results, inputs),
                _tables(results, inputs),
                _exports(results, inputs),
                budget_section(results)]
    return [s for s in sections if s]


def _title(results: Mapping, inputs: ReportInputs) -> tuple[str, str]:
    """The page's title ("lens @ f/N") and subtitle (camera · session · date)."""
    rs = results.get("session") or {}
    si = inputs.session or SessionInfo()
    lens = si.lens or rs.get("lens") or "lens"
    fno = si.f_number or rs.get("f_number")
    title = inputs.title or (f"{lens} @ f/{_num(fno)}" if fno else str(lens))
    sub = " · ".join(str(x) for x in (si.camera or rs.get("camera"),
                                      si.name or rs.get("name"), inputs.date) if x)
    return title, sub


def _nav(sections: Sequence[str]) -> str:
    items = [("summary", "Summary"), ("warnings", "Warnings")] + [
        m.groups() for s in sections for m in [_SECTION_RE.match(s)] if m]
    return "<nav aria-label=\"Contents\"><ol>" + "".join(
        f"<li><a href=\"#{sid}\">{label}</a></li>" for sid, label in items) + "</ol></nav>"


def _footer(inputs: ReportInputs) -> str:
    versions = inputs.versions or {}
    return ("<footer>Made by measure " + _e(versions.get("measure", _own_version()))
            + " — lens measurement by the round-table method of Kumler &amp; Bauer (2000). "
            "This page is self-contained: it loads nothing from anywhere.</footer>")


def _own_version() -> str:
    from measure import __version__

    return __version__

