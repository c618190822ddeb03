"""measure bench's table of the cold run against its decode floors (the printed figures)."""

from __future__ import annotations

import os

from measure.bench import print_process_figures


def _figures(cold_cpu_s: float) -> dict:
    stages = {"response": 1.0, "mapping": 1.5, "illumination": 2.0, "report": 0.3, "total": 5.0}
    return {"process_floor_s": 0.8, "process_cold_s": 5.0, "process_floor_cpu_s": 1.3,
            "process_cold_cpu_s": cold_cpu_s, "in_process_floor_s": 0.5,
            "in_process_cold_s": 4.5, "process_cached_s": 0.2, "process_cached_cpu_s": 0.2,
            "process_peak_rss_mb": 650.0, "rounds_cold_s": [5.0, 5.2],
            "process_stages_s": stages, "in_process_stages_s": stages,
            "cached_stages": {"total": 0.08}}


def test_the_table_prints_the_cpu_over_the_cores_against_the_floor(capsys):
    print_process_figures({"baseline": _figures(8.0), "this tree": _figures(7.2)})
    out = capsys.readouterr().out
    cores = os.cpu_count() or 1
    row = next(line for line in out.splitlines() if f"CPU ÷ {cores} cores" in line)
    assert row.split()[-4:] == [f"{8.0 / cores / 0.8:.2f}", "×", f"{7.2 / cores / 0.8:.2f}", "×"]
    assert "6.25 ×" in out                         # the cold run over its process floor
