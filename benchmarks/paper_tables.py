"""Remake reports/paper-tables.md: the paper's tables 4.1/4.2 from the sample sessions.

Runs ``measure run`` on every session of ``sample_data/paper/`` (rendered by
``sample_data/make_samples.py`` at the paper's published c, α and relative illumination)
into ``reports/paper/<session>/`` and writes ``measure table ... --compare-paper`` as
Markdown, with a header saying how it was made.

    python benchmarks/paper_tables.py            # from the repository's top folder
"""

from __future__ import annotations

import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    from measure import pipeline
    from measure.results import atomic_write_text

    sessions = sorted(p.parent for p in (REPO / "sample_data" / "paper").glob("*/session.toml"))
    outs, lines = [], []
    for s in sessions:
        out = REPO / "reports" / "paper" / s.name
        t0 = time.perf_counter()
        res = pipeline.run(s, out=out)
        dt = time.perf_counter() - t0
        status = "ok" if res.exit_code == 0 else f"FAILED: {res.error_line}"
        lines.append(f"| {s.name} | {dt:.1f} s | {status} |")
        print(f"{s.name}: {status} ({dt:.1f} s)", flush=True)
        if (out / "results.json").is_file():
            outs.append(str(out.relative_to(REPO)))
    table = subprocess.run([sys.executable, "-m", "measure.cli", "table", *outs,
                            "--compare-paper", "--format", "md"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout
    head = [
        "# The paper's tables from the sample sessions",
        "",
        "Kumler & Bauer (2000), tables 4.1 (relative illumination) and 4.2 (radial mapping),",
        "measured by `measure` on the sample sessions of `sample_data/paper/`. Those sessions",
        "were rendered by `measure synth` (`sample_data/make_samples.py`) at the paper's",
        "published c, α and relative illumination, so *ours − paper* is the error of the",
        "whole pipeline (render → JPEG/film scan → response → edges → posterior → wall",
        "removal), except where the paper contradicts itself: its compression at 90° does",
        "not follow from its own c and α (e.g. α = 0.46 gives 75.5 %, it prints 83 %), and",
        "the sessions follow c and α (see `docs/method.md`). Values are posterior medians",
        "with 95 % credible intervals. Tolerances: `measure.tables.PAPER_TOLERANCES`.",
        "",
        "Remake with `python benchmarks/paper_tables.py` (from the repository's top folder).",
        f"Made on {platform.machine()}, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}.",
        "",
        "| session | run time | status |",
        "|:---|---:|:---|",
        *lines,
        "",
    ]
    atomic_write_text(REPO / "reports" / "paper-tables.md", "\n".join(head) + "\n" + table)
    print(f"wrote {REPO / 'reports' / 'paper-tables.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
