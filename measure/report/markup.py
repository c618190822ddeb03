"""HTML building blocks of the report: escaping, numbers with their intervals, tables,
figures, notes, sections, and the page's CSS and Content-Security-Policy.

Every piece of text goes through :func:`_e` (``html.escape``).
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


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


def _pretty(key: Any) -> str:
    """A results key for a reader: "red_minus_green" → "red − green"."""
    return str(key).replace("_minus_", " − ").replace("_", " ")


def _is_float(x) -> bool:
    try:
        float(x)
    except (TypeError, ValueError):
        return False
    return True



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


_CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; font-src 'none'; "
        "script-src 'none'; connect-src 'none'; base-uri 'none'; form-action 'none'")

