"""``batch.html``: every unit of a lens model against the rest, one self-contained page.

Inline CSS and inline SVG strip charts, no script, nothing fetched (a
Content-Security-Policy says so); every piece of text goes through ``html.escape``.
"""

from __future__ import annotations

import datetime as _dt
import html
import math
from pathlib import Path

import numpy as np
import pandas as pd

from measure import __version__
from measure.batch.units import MIN_UNITS, SPREAD_FACTOR, Group, is_percent, label

CSS = """
body{font:15px/1.45 system-ui,sans-serif;color:#222;max-width:72rem;margin:1.5rem auto;
padding:0 1rem}
h1{font-size:1.5rem}h2{font-size:1.2rem;margin-top:2rem;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:13px;font-variant-numeric:tabular-nums;
margin:.6rem 0}
th,td{border:1px solid #ddd;padding:.2rem .4rem;text-align:right;white-space:nowrap}
th{background:#f3f3f3}td.u,th.u{text-align:left}
td.flag{background:#fbd5d0;font-weight:600}tr.flagged td.u{color:#b00;font-weight:700}
tr.sum td{background:#f7f7f7;font-style:italic}
.ci{color:#777;font-size:11px}.wrap{overflow-x:auto}
.charts{display:flex;flex-wrap:wrap;gap:.6rem}.charts svg{border:1px solid #eee}
.ok{color:#161}.bad{color:#b00}.note{color:#555;font-size:13px}
ul.flags li{margin:.2rem 0}
@media print{body{max-width:none}.charts svg{break-inside:avoid}}
"""
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _num(column: str, v: float) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    if is_percent(column):
        return f"{100 * v:.2f}"
    return f"{v:.4f}" if abs(v) < 100 else f"{v:.2f}"


def _f_number(n: float) -> str:
    return f"f/{n:g}" if math.isfinite(n) else "f-number not given"


def _flag_line(f, group: Group) -> str:
    k = 100.0 if is_percent(f.quantity) else 1.0
    unit = "" if not is_percent(f.quantity) else " points"
    return (f"<li><b>{_e(f.unit)}</b> ({_e(group.lens_model)}, {_f_number(group.f_number)}): "
            f"{_e(label(f.quantity))} {_num(f.quantity, f.value)} against "
            f"{_num(f.quantity, f.rest_median)} for the rest, a difference of "
            f"{k * f.difference:+.4g}{unit} beyond the limit {k * f.threshold:.3g}{unit}</li>")


def _cell(column: str, row, flagged: bool) -> str:
    v = row[column]
    lo, hi = row[f"{column}_lo95"], row[f"{column}_hi95"]
    ci = (f"<br><span class=ci>[{_num(column, lo)}, {_num(column, hi)}]</span>"
          if pd.notna(v) else "")
    return f"<td class={'flag' if flagged else 'v'}>{_num(column, v)}{ci}</td>"


def _group_table(group: Group) -> str:
    cols = [q.quantity for q in group.quantities]
    flagged = {(f.unit, f.quantity) for f in group.flags}
    head = "".join(f"<th>{_e(label(c))}</th>" for c in cols)
    out = [f"<div class=wrap><table><tr><th class=u>unit</th><th class=u>session</th>{head}"
           "</tr>"]
    for _, row in group.rows.iterrows():
        unit = str(row["unit"])
        mark = " ⚑" if unit in group.flagged_units else ""
        cells = "".join(_cell(c, row, (unit, c) in flagged) for c in cols)
        cls = " class=flagged" if unit in group.flagged_units else ""
        out.append(f"<tr{cls}><td class=u>{_e(unit)}{mark}</td><td class=u>{_e(row['name'])}"
                   f"</td>{cells}</tr>")
    med = "".join(f"<td>{_num(q.quantity, q.median)}<br><span class=ci>["
                  f"{_num(q.quantity, q.median_lo95)}, {_num(q.quantity, q.median_hi95)}]"
                  f"</span></td>" for q in group.quantities)
    spread = "".join(f"<td>{_num(q.quantity, q.spread)}<br><span class=ci>"
                     f"{_num(q.quantity, q.minimum)} … {_num(q.quantity, q.maximum)}</span></td>"
                     for q in group.quantities)
    out.append(f"<tr class=sum><td class=u colspan=2>group median [95 %]</td>{med}</tr>")
    out.append(f"<tr class=sum><td class=u colspan=2>spread σ (min … max)</td>{spread}</tr>")
    out.append("</table></div>")
    return "\n".join(out)


def _chart(group: Group, q) -> str:
    """An SVG strip chart: each unit's value and 95 % interval, the group's median and the
    band of ± SPREAD_FACTOR σ around it; flagged units in red."""
    w, h, left, right, top, bottom = 300, 150, 8, 8, 22, 14
    rows = group.rows
    v = rows[q.quantity].to_numpy(float)
    lo = rows[f"{q.quantity}_lo95"].to_numpy(float)
    hi = rows[f"{q.quantity}_hi95"].to_numpy(float)
    band = (q.median - SPREAD_FACTOR * q.spread, q.median + SPREAD_FACTOR * q.spread)
    span = np.array([*v, *lo, *hi, *band], dtype=float)
    span = span[np.isfinite(span)]
    y0, y1 = float(span.min()), float(span.max())
    if y1 - y0 <= 0:
        y0, y1 = y0 - 1e-9, y1 + 1e-9
    pad = 0.06 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def y(val):
        return top + (y1 - val) / (y1 - y0) * (h - top - bottom)
    n = len(v)
    xs = [left + (i + 0.5) * (w - left - right) / max(n, 1) for i in range(n)]
    flagged = {f.unit for f in group.flags if f.quantity == q.quantity}
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" '
             f'viewBox="0 0 {w} {h}" role="img" aria-label="{_e(label(q.quantity))}">',
             f'<text x="{left}" y="14" font-size="12" font-family="sans-serif">'
             f'{_e(label(q.quantity))}</text>',
             f'<rect x="{left}" y="{y(band[1]):.1f}" width="{w - left - right}" '
             f'height="{max(y(band[0]) - y(band[1]), 0.5):.1f}" fill="#e8f0e8"/>',
             f'<line x1="{left}" x2="{w - right}" y1="{y(q.median):.1f}" '
             f'y2="{y(q.median):.1f}" stroke="#393" stroke-width="1"/>']
    for x, unit, vi, li, hi_ in zip(xs, group.units, v, lo, hi, strict=True):
        if not math.isfinite(vi):
            continue
        colour = "#c00" if unit in flagged else "#336"
        if math.isfinite(li) and math.isfinite(hi_):
            parts.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{y(li):.1f}" y2="{y(hi_):.1f}" '
                         f'stroke="{colour}" stroke-width="1.5"/>')
        parts.append(f'<circle cx="{x:.1f}" cy="{y(vi):.1f}" r="3" fill="{colour}">'
                     f'<title>{_e(unit)}: {_num(q.quantity, vi)}</title></circle>')
        if unit in flagged:  # name the unit beside its point
            anchor = "end" if x > w / 2 else "start"
            dx = -6 if x > w / 2 else 6
            parts.append(f'<text x="{x + dx:.1f}" y="{y(vi) + 4:.1f}" font-size="11" '
                         f'text-anchor="{anchor}" font-family="sans-serif" fill="#c00">'
                         f'{_e(unit)}</text>')
    parts.append(f'<text x="{w - right}" y="{h - 3}" font-size="10" text-anchor="end" '
                 f'font-family="sans-serif" fill="#555">{_num(q.quantity, y0)} … '
                 f'{_num(q.quantity, y1)}</text></svg>')
    return "".join(parts)


def _group_section(group: Group) -> str:
    n = len(group.units)
    head = (f"<h2>{_e(group.lens_model)} at {_f_number(group.f_number)}: {n} session"
            f"{'s' if n != 1 else ''}</h2>")
    if not group.compared:
        verdict = (f"<p class=note>Fewer than {MIN_UNITS} units: shown, not compared.</p>")
    elif group.flagged_units:
        verdict = (f"<p class=bad>Differ from the rest: "
                   f"{_e(', '.join(group.flagged_units))}.</p>")
    else:
        verdict = "<p class=ok>No unit differs from the rest beyond its intervals.</p>"
    charts = "".join(_chart(group, q) for q in group.quantities)
    return f"{head}\n{verdict}\n{_group_table(group)}\n<div class=charts>{charts}</div>"


def _failures(frame: pd.DataFrame) -> str:
    bad = frame[frame["status"] != "ok"]
    if bad.empty:
        return "<h2>Failed sessions</h2><p class=ok>None.</p>"
    items = "".join(f"<li><b>{_e(r['name'])}</b> ({_e(r['status'])}): {_e(r['error'])}</li>"
                    for _, r in bad.iterrows())
    return f"<h2>Failed sessions ({len(bad)})</h2><ul>{items}</ul>"


METHOD = (
    "A group is every session of one lens model at one f-number. Each unit is compared "
    "with the rest of its group (leave-one-out): it is flagged on a quantity when its "
    "difference from the rest's median is larger than both its own 95 % interval combined "
    "with that of the rest's median, and {k:g} × the rest's robust spread σ "
    "(1.4826 × median absolute deviation, never less than the units' typical measurement "
    "σ). The green band in each chart is the group median ± {k:g} σ; bars are 95 % "
    "intervals. A group needs {m} units to be compared.")


def render_page(frame: pd.DataFrame, groups: list[Group], *, out_dir: Path | None = None) -> str:
    """The whole ``batch.html`` for a batch table and its groups."""
    n_ok = int((frame["status"] == "ok").sum())
    flags = [_flag_line(f, g) for g in groups for f in g.flags]
    summary = ("<p class=ok>No unit differs from the rest of its group.</p>" if not flags
               else f"<ul class=flags>{''.join(flags)}</ul>")
    where = f" in {_e(out_dir)}" if out_dir is not None else ""
    now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    body = "\n".join(_group_section(g) for g in groups)
    return (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8>"
            f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
            f"<meta name=viewport content='width=device-width,initial-scale=1'>"
            f"<title>measure batch: {len(frame)} sessions</title><style>{CSS}</style></head>"
            f"<body><h1>Batch of {len(frame)} sessions</h1>"
            f"<p>{n_ok} measured, {len(frame) - n_ok} failed{where}; {now}, "
            f"measure {_e(__version__)}.</p>"
            f"<h2>Units that differ from the rest</h2>{summary}\n{body}\n{_failures(frame)}"
            f"<h2>Method</h2><p class=note>"
            f"{_e(METHOD.format(k=SPREAD_FACTOR, m=MIN_UNITS))}</p></body></html>\n")
