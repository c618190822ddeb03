"""The paper's tables 4.1 and 4.2 across result folders (``measure table DIR...``).

Table 4.1 of Kumler & Bauer (2000): relative illumination in percent of the axis, one row
per "lens @ f/N", one column per field angle of the protocol. Table 4.2: compression at
90°, c = f/α and α, one row per lens. Missing values are written as the paper writes them:
"—" where there is nothing, and "59 @ 89°" where the field does not reach the angle but
reaches within one degree of it (the value is then read at floor(reach) from the folder's
illumination.csv).

:data:`PAPER_TABLES` holds the published numbers (typed in from §4 of the paper), and
:func:`compare_with_paper` sets ours beside them with the difference.
"""

from __future__ import annotations

import argparse
import csv
import html
import io
import itertools
import json
import math
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from measure.errors import MeasureError

__all__ = [
    "NEAR_DEG",
    "PAPER_TABLES",
    "PAPER_TOLERANCES",
    "Cell",
    "PaperRow41",
    "PaperRow42",
    "Row41",
    "Row42",
    "TableError",
    "Tables",
    "build_tables",
    "compare_with_paper",
    "configure_parser",
    "format_tables",
    "match_paper_lens",
    "rows_from_results",
    "run_from_args",
]

DASH = "—"
#: a missing angle is read at floor(reach) when the field reaches within this many degrees
NEAR_DEG = 1.0


class TableError(MeasureError):
    """A result folder cannot be read into the paper's tables."""


# --------------------------------------------------------------------------- cells
@dataclass(frozen=True)
class Cell:
    """One number of a table with its credible intervals (all in display units).

    Attributes
    ----------
    value : float or None
        None is the paper's "—".
    ci68, ci95 : (float, float) or None
    at_deg : float or None
        Set when the value was read at another angle than the column's ("59 @ 89°").
    note : str
        A footnote mark (e.g. "†") shown after the number.
    """

    value: float | None = None
    ci68: tuple[float, float] | None = None
    ci95: tuple[float, float] | None = None
    at_deg: float | None = None
    note: str = ""

    def text(self, *, digits: int = 1, interval: str = "95") -> str:
        """The cell as the paper prints it, with the interval in brackets."""
        if self.value is None:
            return DASH
        out = f"{self.value:.{digits}f}"
        ci = {"68": self.ci68, "95": self.ci95}.get(interval)
        if ci is not None:
            out += f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
        if self.at_deg is not None:
            out += f" @ {self.at_deg:g}°"
        return out + self.note


def _cell_from_estimate(est: Mapping[str, Any] | None, *, scale: float = 1.0,
                        where: str = "") -> Cell:
    if est is None:
        return Cell()
    if not isinstance(est, Mapping) or "value" not in est:
        raise TableError(f"{where}: expected an estimate {{value, ci68, ci95}}, got {est!r:.60}")

    def _pair(key):
        v = est.get(key)
        return None if v is None else (float(v[0]) * scale, float(v[1]) * scale)

    return Cell(float(est["value"]) * scale, _pair("ci68"), _pair("ci95"))


# --------------------------------------------------------------------------- rows
@dataclass(frozen=True)
class Row41:
    """One row of table 4.1: relative illumination (percent) of one lens at one aperture."""

    label: str
    lens: str
    f_number: float | None
    source: str
    cells: Mapping[float, Cell]   # field angle (deg) → cell (percent)
    reach_deg: float | None = None


@dataclass(frozen=True)
class Row42:
    """One row of table 4.2: the radial mapping of one lens."""

    label: str
    lens: str
    f_number: float | None
    source: str
    focal_length_mm: Cell
    compression_pct: Cell
    c_mm: Cell
    alpha: Cell


@dataclass(frozen=True)
class Tables:
    """Both tables for a set of result folders."""

    angles_deg: tuple[float, ...]
    rows41: tuple[Row41, ...]
    rows42: tuple[Row42, ...]
    notes: tuple[str, ...] = ()


def _label(lens: str, f_number: float | None) -> str:
    return f"{lens} @ f/{f_number:g}" if f_number else lens


def _read_curve(path: Path) -> dict[str, list[float]] | None:
    """illumination.csv as columns of floats, or None when absent."""
    if not path.is_file():
        return None
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return None
    cols: dict[str, list[float]] = {k: [] for k in rows[0]}
    for r in rows:
        for k, v in r.items():
            try:
                cols[k].append(float(v) if v not in ("", None) else math.nan)
            except ValueError:
                cols[k].append(math.nan)
    if "theta_deg" not in cols or "value" not in cols:
        raise TableError(f"{path}: needs columns theta_deg and value")
    return cols


def _interp(xs: Sequence[float], ys: Sequence[float], x: float) -> float | None:
    pts = sorted((a, b) for a, b in zip(xs, ys, strict=True)
                 if math.isfinite(a) and math.isfinite(b))
    if not pts or x < pts[0][0] or x > pts[-1][0]:
        return None
    for (x0, y0), (x1, y1) in itertools.pairwise(pts):
        if x0 <= x <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return pts[-1][1] if x == pts[-1][0] else None


def _near_cell(curve: Mapping[str, Sequence[float]] | None, angle: float,
               reach: float | None) -> Cell:
    """The paper's "v @ 89°": the value at floor(reach) when reach is within NEAR_DEG."""
    if curve is None or reach is None:
        return Cell()
    at = math.floor(reach)
    if not (angle - NEAR_DEG <= at < angle):
        return Cell()
    th = curve["theta_deg"]
    v = _interp(th, curve["value"], at)
    if v is None:
        return Cell()

    def _pair(lo, hi):
        if lo in curve and hi in curve:
            a, b = _interp(th, curve[lo], at), _interp(th, curve[hi], at)
            if a is not None and b is not None:
                return (100 * a, 100 * b)
        return None

    return Cell(100 * v, _pair("ci68_lo", "ci68_hi"), _pair("ci95_lo", "ci95_hi"), at_deg=at)


def rows_from_results(results: Mapping[str, Any], *, curve=None, source: str = ""
                      ) -> tuple[Row41 | None, Row42 | None]:
    """Table rows of one results.json document.

    Parameters
    ----------
    results : mapping
        The results.json dict (CONTRACT.md).
    curve : mapping column → sequence, or DataFrame, optional
        illumination.csv, for the "v @ 89°" cells.
    source : str
        Where the results came from (a folder), for messages.

    Returns
    -------
    (Row41 or None, Row42 or None)
        None where the results hold no illumination (mapping) block.
    """
    where = source or "results"
    sess = results.get("session") or {}
    lens = str(sess.get("lens") or sess.get("name") or Path(source).name or "lens")
    fno = sess.get("f_number")
    fno = float(fno) if fno is not None else None
    label = _label(lens, fno)
    if curve is not None and hasattr(curve, "to_dict"):
        curve = {k: [float(x) for x in curve[k]] for k in curve.columns}
    row41 = row42 = None
    ill = results.get("illumination")
    if isinstance(ill, Mapping) and isinstance(ill.get("relative"), Mapping):
        reach = ill.get("reach_deg")
        reach = float(reach) if reach is not None else None
        cells: dict[float, Cell] = {}
        for key, est in ill["relative"].items():
            try:
                angle = float(key)
            except ValueError as exc:
                raise TableError(f"{where}: illumination.relative key {key!r} is not an "
                                 "angle in degrees") from exc
            cell = _cell_from_estimate(est, scale=100.0,
                                       where=f"{where}: illumination.relative.{key}")
            if cell.value is None:
                cell = _near_cell(curve, angle, reach)
            cells[angle] = cell
        row41 = Row41(label, lens, fno, source, cells, reach)
    mp = results.get("mapping")
    if isinstance(mp, Mapping) and mp.get("alpha") is not None:
        comp = mp.get("compression_90") or {}
        comp_cell = _cell_from_estimate(comp.get("square"), scale=100.0,
                                        where=f"{where}: mapping.compression_90.square")
        if comp_cell.value is None and comp.get("derivative") is not None:
            d = _cell_from_estimate(comp["derivative"], scale=100.0,
                                    where=f"{where}: mapping.compression_90.derivative")
            comp_cell = Cell(d.value, d.ci68, d.ci95, note="†")
        row42 = Row42(
            _label(lens, fno), lens, fno, source,
            _cell_from_estimate(mp.get("focal_length_mm"),
                                where=f"{where}: mapping.focal_length_mm"),
            comp_cell,
            _cell_from_estimate(mp.get("c_mm"), where=f"{where}: mapping.c_mm"),
            _cell_from_estimate(mp.get("alpha"), where=f"{where}: mapping.alpha"))
    return row41, row42


def _load_folder(folder: Path) -> tuple[dict, dict | None]:
    rpath = folder / "results.json" if folder.is_dir() else folder
    if not rpath.is_file():
        raise TableError(f"{folder}: no results.json (give the folders `measure run` wrote)")
    try:
        results = json.loads(rpath.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise TableError(f"{rpath}: not valid JSON ({exc.msg}, line {exc.lineno})") from exc
    if not isinstance(results, dict) or not str(results.get("schema", "")).startswith(
            "measure.results/"):
        raise TableError(f"{rpath}: not a measure results document (schema missing)")
    ill = results.get("illumination") or {}
    name = ill.get("curve") if isinstance(ill, Mapping) else None
    curve = _read_curve(rpath.parent / (name or "illumination.csv"))
    return results, curve


def build_tables(dirs: Iterable[str | Path]) -> Tables:
    """Both tables for result folders (each holding a results.json of `measure run`).

    Rows keep the order of ``dirs``; the columns of table 4.1 are the union of the
    protocol angles found, ascending.

    Raises
    ------
    TableError
        A folder without a readable results.json.
    """
    rows41: list[Row41] = []
    rows42: list[Row42] = []
    notes: list[str] = []
    for d in dirs:
        folder = Path(d)
        results, curve = _load_folder(folder)
        r41, r42 = rows_from_results(results, curve=curve, source=str(folder))
        if r41 is None and r42 is None:
            notes.append(f"{folder}: neither illumination nor mapping results")
        if r41 is not None:
            rows41.append(r41)
        if r42 is not None:
            rows42.append(r42)
    angles = sorted({a for r in rows41 for a in r.cells})
    return Tables(tuple(angles), tuple(rows41), tuple(rows42), tuple(notes))


# --------------------------------------------------------------------------- formatting
def _grid(tables: Tables, *, interval: str) -> tuple[list[list[str]], list[list[str]]]:
    head41 = ["Lens", *[f"{a:g}°" for a in tables.angles_deg]]
    body41 = [[r.label, *[r.cells.get(a, Cell()).text(digits=1, interval=interval)
                          for a in tables.angles_deg]] for r in tables.rows41]
    head42 = ["Lens", "Aperture", "f (mm)", "Compression @ 90° (%)", "c (mm)", "α"]
    body42 = [[r.lens, f"f/{r.f_number:g}" if r.f_number else DASH,
               r.focal_length_mm.text(digits=3, interval=interval),
               r.compression_pct.text(digits=1, interval=interval),
               r.c_mm.text(digits=2, interval=interval),
               r.alpha.text(digits=3, interval=interval)] for r in tables.rows42]
    return [head41, *body41], [head42, *body42]


def _text_table(rows: list[list[str]], *, numeric_from: int = 1) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for n, r in enumerate(rows):
        cells = [c.ljust(w) if i < numeric_from else c.rjust(w)
                 for i, (c, w) in enumerate(zip(r, widths, strict=True))]
        lines.append("  ".join(cells).rstrip())
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _md_table(rows: list[list[str]], *, numeric_from: int = 1) -> str:
    def esc(c):
        return c.replace("|", "\\|")
    out = ["| " + " | ".join(esc(c) for c in rows[0]) + " |",
           "|" + "|".join(":---" if i < numeric_from else "---:" for i in range(len(rows[0])))
           + "|"]
    out += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows[1:]]
    return "\n".join(out)


_CELL_RE = re.compile(r"^(\S+)( \[[^\]]*\])?(.*)$")


def _html_cell(text: str) -> str:
    """A number cell: the value (and "@ 89°", "†") on one line, its interval under it."""
    m = _CELL_RE.match(text)
    if m is None or m.group(2) is None:
        return html.escape(text)
    return (f"{html.escape(m.group(1) + m.group(3))}"
            f"<span class=\"ci\">{html.escape(m.group(2).strip())}</span>")


def _html_table(rows: list[list[str]], *, caption: str, numeric_from: int = 1) -> str:
    h = [f"<div class=\"scroll\"><table class=\"paper\"><caption>{html.escape(caption)}"
         "</caption><thead><tr>"]
    h += [f"<th scope=\"col\">{html.escape(c)}</th>" for c in rows[0]]
    h.append("</tr></thead><tbody>")
    for r in rows[1:]:
        h.append("<tr>" + "".join(
            f"<th scope=\"row\">{html.escape(c)}</th>" if i == 0 else
            f"<td class=\"num\">{_html_cell(c)}</td>" if i >= numeric_from else
            f"<td class=\"txt\">{html.escape(c)}</td>"
            for i, c in enumerate(r)) + "</tr>")
    h.append("</tbody></table></div>")
    return "".join(h)


def _csv_table(rows: list[list[str]], table: str) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for r in rows:
        w.writerow([table, *r] if r is not rows[0] else ["table", *r])
    return buf.getvalue()


CAPTION_41 = "Table 4.1 — relative illumination, % of the axis (green channel)"
CAPTION_42 = "Table 4.2 — radial mapping r = f·sin(αθ)/α, c = f/α"


def _legend(interval: str) -> str:
    iv = {"68": "68 %", "95": "95 %"}.get(interval)
    parts = [f"[lo, hi] = central {iv} credible interval" if iv else "",
             "— = not measured / not reached",
             f"“v @ 89°” = the field stops short of the column (by ≤ {NEAR_DEG:g}°); value "
             "read at floor(reach)",
             "† = the edges used do not reach 90°: the model's r′(90°)/r′(0) instead of the "
             "square ratio",
             "c = — where α ≤ 0 (edges grow toward the rim: r = f·sinh(|α|θ)/|α|)"]
    return "; ".join(p for p in parts if p) + "."


def format_tables(tables: Tables, *, fmt: str = "text", interval: str = "95") -> str:
    """Both tables as aligned text, Markdown, CSV or an HTML fragment.

    Parameters
    ----------
    fmt : {"text", "md", "csv", "html"}
    interval : {"95", "68", "none"}
        Which credible interval follows each value in brackets.
    """
    if fmt not in ("text", "md", "csv", "html"):
        raise TableError(f"--format must be text, md, csv or html (got {fmt!r})")
    if interval not in ("95", "68", "none"):
        raise TableError(f"--interval must be 95, 68 or none (got {interval!r})")
    t41, t42 = _grid(tables, interval=interval)
    if fmt == "csv":
        return _csv_table(t41, "4.1") + _csv_table(t42, "4.2")
    if fmt == "html":
        return (_html_table(t41, caption=CAPTION_41) + _html_table(t42, caption=CAPTION_42,
                                                                   numeric_from=1)
                + f"<p class=\"table-legend\">{html.escape(_legend(interval))}</p>")
    make = _md_table if fmt == "md" else _text_table
    parts = []
    if len(t41) > 1:
        parts += [CAPTION_41, "", make(t41), ""]
    if len(t42) > 1:
        parts += [CAPTION_42, "", make(t42), ""]
    if len(t41) == 1 and len(t42) == 1:
        parts.append("(no illumination or mapping results in the folders given)")
    parts.append(_legend(interval))
    parts += list(tables.notes)
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------- the paper
@dataclass(frozen=True)
class PaperRow41:
    """A row of the paper's table 4.1: percent at field angles (None = blank, at = @)."""

    maker: str
    model: str
    focal_mm: float
    f_number: float
    values: Mapping[float, float | None]
    at_deg: Mapping[float, float] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.maker} {self.model} {self.focal_mm:g} mm @ f/{self.f_number:g}".replace(
            "  ", " ")


@dataclass(frozen=True)
class PaperRow42:
    """A row of the paper's table 4.2 (α None is the paper's "—"; c_flag its "*")."""

    maker: str
    model: str
    focal_mm: float
    f_number: float
    compression_pct: float
    c_mm: float
    alpha: float | None
    c_flag: str = ""

    @property
    def label(self) -> str:
        return f"{self.maker} {self.model} {self.focal_mm:g} mm".replace("  ", " ")


def _r41(maker, model, focal, fno, v80, v88, v90, v100=None, at90=None):
    return PaperRow41(maker, model, focal, fno, {80.0: v80, 88.0: v88, 90.0: v90, 100.0: v100},
                      {90.0: at90} if at90 else {})


#: Kumler & Bauer (2000) §4, typed in from /work/shared/paper/kumler-bauer-2000.txt.
PAPER_TABLES: dict[str, tuple] = {
    "4.1": (
        _r41("Coastal Optical", "", 7.45, 2.8, 85, 82, 81),
        _r41("Coastal Optical", "", 7.45, 5.6, 88, 85, 84),
        _r41("Coastal Optical", "", 4.88, 5.2, 95, 91, 90),
        _r41("Nikon", "MF", 8, 2.8, 80, 73, 64),
        _r41("Nikon", "MF", 8, 5.6, 97, 95, 74),
        _r41("Nikon", "MF", 6, 5.6, 95, 94, 94, 85),
        _r41("Peleng", "", 8, 3.5, 74, 63, 59, at90=89),
        _r41("Peleng", "", 8, 5.6, 89, 78, 69, at90=89),
        _r41("Sigma", "(-'98)", 8, 4.0, 53, 42, 39),
        _r41("Sigma", "(-'98)", 8, 8.0, 78, 68, 63),
        _r41("Sigma", "EX ('99-)", 8, 4.0, 67, 52, 49),
        _r41("Sigma", "EX ('99-)", 8, 8.0, 72, 62, 54),
    ),
    "4.2": (
        PaperRow42("Coastal Optical", "", 7.45, 5.6, 108, 14.8, None, "*"),
        PaperRow42("Coastal Optical", "", 4.88, 5.2, 83, 11.4, 0.46),
        PaperRow42("Nikon", "MF", 8, 5.6, 83, 17.3, 0.46),
        PaperRow42("Nikon", "MF", 6, 5.6, 102, 12.5, None, "*"),
        PaperRow42("Peleng", "", 8, 3.5, 92, 23.8, 0.34),
        PaperRow42("Sigma", "(-'98)", 8, 8.0, 71, 14.9, 0.54),
        PaperRow42("Sigma", "EX ('99-)", 8, 8.0, 70.5, 14.7, 0.54),
    ),
}

#: agreement thresholds of --compare-paper (ours − paper), in the tables' units. The paper
#: prints whole percent (±0.5) and two digits of α and c; our stages add their own error
#: (illumination ≈ 1 point after the wall is removed, α ≈ 0.005, edges ≈ 0.05 px).
PAPER_TOLERANCES = {"illumination_pct": 1.5, "compression_pct": 1.0, "alpha": 0.01,
                    "c_rel": 0.025}

_MAKERS = {"coastal": "Coastal Optical", "nikon": "Nikon", "nikkor": "Nikon",
           "peleng": "Peleng", "sigma": "Sigma"}


def _lens_key(text: str) -> tuple[str | None, float | None, str]:
    t = text.lower()
    maker = next((v for k, v in _MAKERS.items() if k in t), None)
    m = re.search(r"(\d+(?:\.\d+)?)\s*-?\s*mm", t) or re.search(r"\b(\d+(?:\.\d+)?)\b", t)
    focal = float(m.group(1)) if m else None
    variant = "ex" if re.search(r"\bex\b|1999|'99|\b99\b", t) else ("old" if "98" in t else "")
    return maker, focal, variant


def match_paper_lens(lens: str, f_number: float | None, *, table: str = "4.1",
                     name: str = ""):
    """The paper's row for one of our lenses, or None.

    Matches the maker (Coastal, Nikon/Nikkor, Peleng, Sigma), the focal length (the first
    "N mm" in the lens text, within 0.1 mm) and, for Sigma, the model ("EX", "1999" or
    "'99" → the 1999 lens, else the older one); table 4.1 also needs the f-number (within
    0.05). ``name`` (the session name) is searched too when the lens text says too little.

    >>> match_paper_lens("Nikon 8mm f/2.8", 5.6).label
    'Nikon MF 8 mm @ f/5.6'
    """
    for text in (lens, f"{lens} {name}"):
        maker, focal, variant = _lens_key(text)
        if maker is None or focal is None:
            continue
        cands = [r for r in PAPER_TABLES[table]
                 if r.maker == maker and abs(r.focal_mm - focal) < 0.1]
        if maker == "Sigma":
            is_ex = variant == "ex"
            cands = [r for r in cands if ("EX" in r.model) == is_ex]
        if table == "4.1":
            cands = [r for r in cands if f_number is not None
                     and abs(r.f_number - f_number) < 0.05]
        if cands:
            return cands[0]
    return None


def _square_pct(alpha: float) -> float:
    """The compression a model r = f·sin(αθ)/α implies: 100·(r(90°) − r(88°))/(r(1°) − r(−1°)).

    The paper's own α does not reproduce its printed compression (α = 0.46 gives 75.5 %,
    the paper prints 83 %), so --compare-paper shows both.

    >>> round(_square_pct(0.46), 1)
    75.5
    """
    from measure.model import radius

    d = math.radians
    return 100 * (radius(d(90), 1.0, alpha) - radius(d(88), 1.0, alpha)) / (
        radius(d(1), 1.0, alpha) - radius(d(-1), 1.0, alpha))


def _diff(ours: Cell, paper: float | None, tol: float | None, *, rel: bool = False,
          digits: int = 1) -> tuple[str, str]:
    if ours.value is None or paper is None:
        return DASH, ""
    d = ours.value - paper
    d = 0.0 if round(d, digits) == 0 else d  # no "-0.0"
    ok = "" if tol is None else ("yes" if abs(d) <= (tol * abs(paper) if rel else tol) else "NO")
    return f"{d:+.{digits}f}", ok


def compare_with_paper(tables: Tables, *, fmt: str = "text", interval: str = "95") -> str:
    """Our tables beside the paper's, one line per number: ours, paper, ours − paper.

    The last column says whether the difference is within :data:`PAPER_TOLERANCES`.
    Rows of ours that match no lens of the paper are listed at the end.
    """
    if fmt not in ("text", "md"):
        raise TableError(f"--compare-paper prints text or md (got --format {fmt!r})")
    tol = PAPER_TOLERANCES
    head = ["Lens", "Quantity", "Ours", "Paper", "Ours − paper", "Within tolerance"]
    rows41, rows42, unmatched = [head], [head], []
    for r in tables.rows41:
        p = match_paper_lens(r.lens, r.f_number, table="4.1", name=Path(r.source).name)
        if p is None:
            unmatched.append(r.label)
            continue
        for a in tables.angles_deg:
            c = r.cells.get(a, Cell())
            pv = p.values.get(a)
            ptxt = DASH if pv is None else (f"{pv:g}" + (f" @ {p.at_deg[a]:g}°"
                                                        if a in p.at_deg else ""))
            if c.value is None and pv is None:
                continue
            same_angle = (c.at_deg or a) == p.at_deg.get(a, a)
            d, ok = _diff(c, pv if same_angle else None, tol["illumination_pct"])
            rows41.append([p.label, f"{a:g}°", c.text(digits=1, interval=interval), ptxt, d, ok])
    for r in tables.rows42:
        p = match_paper_lens(r.lens, r.f_number, table="4.2", name=Path(r.source).name)
        if p is None:
            unmatched.append(r.label)
            continue
        implied = ""
        d, ok = _diff(r.compression_pct, p.compression_pct, tol["compression_pct"])
        if p.alpha is not None:
            sq = _square_pct(p.alpha)
            implied = f" (its α gives {sq:.1f})"
            if ok == "NO" and r.compression_pct.value is not None:
                ok += ("; yes against its α" if abs(r.compression_pct.value - sq)
                       <= tol["compression_pct"] else "; NO against its α too")
        rows42.append([p.label, "compression @ 90° (%)",
                       r.compression_pct.text(digits=1, interval=interval),
                       f"{p.compression_pct:g}{implied}", d, ok])
        c_paper = None if p.c_flag else p.c_mm
        rows42.append([p.label, "c (mm)", r.c_mm.text(digits=2, interval=interval),
                       f"{p.c_mm:g}{p.c_flag}",
                       *(_diff(r.c_mm, c_paper, tol["c_rel"], rel=True, digits=2)
                         if c_paper is not None else ("n/a (paper's * value)", ""))])
        if p.alpha is None:
            a = r.alpha.value
            d, ok = ("n/a", "yes" if a is not None and a <= tol["alpha"] else "NO")
            if a is None:
                ok = ""
        else:
            d, ok = _diff(r.alpha, p.alpha, tol["alpha"], digits=3)
        rows42.append([p.label, "α", r.alpha.text(digits=3, interval=interval),
                       DASH if p.alpha is None else f"{p.alpha:g}", d, ok])
    make = _md_table if fmt == "md" else _text_table
    out = []
    if len(rows41) > 1:
        out += ["Table 4.1 — relative illumination (%): ours beside Kumler & Bauer (2000)", "",
                make(rows41, numeric_from=2), ""]
    if len(rows42) > 1:
        out += ["Table 4.2 — radial mapping: ours beside Kumler & Bauer (2000)", "",
                make(rows42, numeric_from=2), ""]
    out.append("Tolerances (|ours − paper|): illumination "
               f"{tol['illumination_pct']:g} points, compression {tol['compression_pct']:g} "
               f"point{'s' * (tol['compression_pct'] != 1)}, α {tol['alpha']:g}, "
               f"c {100 * tol['c_rel']:g} %. Where the paper "
               "writes α = — (edges that grow toward the rim) ours must be α ≤ "
               f"{tol['alpha']:g}; its c values marked * are not compared. The paper's "
               "compression is not what its own α implies (shown in brackets): a session "
               "rendered at the paper's α reproduces the bracketed value, not the printed one. "
               "† ours is r′(90°)/r′(0): the edges used do not reach 90°.")
    if unmatched:
        out.append("No row of the paper for: " + "; ".join(unmatched) + ".")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- CLI
def configure_parser(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the options of ``measure table`` to ``parser`` (no heavy imports here)."""
    parser.add_argument("dirs", nargs="+", metavar="DIR",
                        help="result folders written by `measure run` (each with results.json)")
    parser.add_argument("--format", dest="fmt", choices=("text", "md", "csv", "html"),
                        default="text", help="output format (default: aligned text)")
    parser.add_argument("--interval", choices=("95", "68", "none"), default="95",
                        help="credible interval shown after each value (default: 95)")
    parser.add_argument("--compare-paper", action="store_true",
                        help="print ours beside Kumler & Bauer (2000) with the difference")
    parser.add_argument("--output", "-o", metavar="FILE", default=None,
                        help="write to FILE instead of the terminal")
    return parser


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``measure table`` from parsed arguments; returns the exit status (0)."""
    tables = build_tables(args.dirs)
    if args.compare_paper:
        text = compare_with_paper(tables, fmt="md" if args.fmt == "md" else "text",
                                  interval=args.interval)
    else:
        text = format_tables(tables, fmt=args.fmt, interval=args.interval)
    if args.output:
        from measure.results import atomic_write_text

        atomic_write_text(args.output, text)
    else:
        sys.stdout.write(text)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m measure.tables DIR...`` (the same as ``measure table``)."""
    parser = configure_parser(argparse.ArgumentParser(prog="measure table",
                                                      description=__doc__.split("\n")[0]))
    args = parser.parse_args(argv)
    try:
        return run_from_args(args)
    except MeasureError as exc:
        print(f"measure table: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
