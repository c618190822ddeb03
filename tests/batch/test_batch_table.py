"""Rows from results.json, the table's columns, and its CSV / Parquet files (fast)."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from measure.batch.table import build_table, write_tables
from measure.batch.tasks import row_from_results, run_session


def _est(v, lo, hi):
    return {"value": v, "ci68": [v, v], "ci95": [lo, hi]}


RESULTS = {
    "stages": {"ingest": "ran", "mapping": "cached"},
    "mapping": {"focal_length_mm": _est(7.9, 7.8, 8.0), "alpha": _est(0.46, 0.45, 0.47),
                "c_mm": None, "compression_90": {"square": _est(0.75, 0.74, 0.76)}},
    "illumination": {"relative": {"80": _est(0.95, 0.94, 0.96), "100": None,
                                  "88": _est(0.91, 0.9, 0.92)}},
    "timings_s": {"total": 3.5},
}


def test_row_from_results_takes_every_estimate_with_its_interval():
    row = row_from_results(RESULTS)
    assert (row["focal_length_mm"], row["focal_length_mm_lo95"], row["focal_length_mm_hi95"]) \
        == (7.9, 7.8, 8.0)
    assert row["compression_90_hi95"] == 0.76
    assert math.isnan(row["c_mm"]) and math.isnan(row["ri_100_lo95"])
    assert row["ri_88"] == 0.91 and row["run_time_s"] == 3.5
    assert row["stages"] == "ingest: ran; mapping: cached"


def test_table_columns_in_order_and_unit_falls_back_to_the_name(tmp_path):
    rows = [{"name": "a", "serial": "SN1", "lens_model": "L", "f_number": 5.6,
             "status": "ok", "exit_code": 0, "error": "", **row_from_results(RESULTS)},
            {"name": "b", "status": "bad session", "exit_code": 2,
             "error": "session.toml: [camera] is missing"}]
    frame = build_table(rows)
    assert list(frame["unit"]) == ["SN1", "b"]
    values = [c for c in frame.columns if c.startswith("ri_") and not c.endswith("95")]
    assert values == ["ri_80", "ri_88", "ri_100"]  # numeric order, not the dict's
    assert frame.columns[:8].tolist() == ["name", "unit", "lens_model", "serial", "f_number",
                                          "status", "exit_code", "error"]
    csv, parquet = write_tables(frame, tmp_path)
    back = pd.read_parquet(parquet)
    pd.testing.assert_frame_equal(back, frame)
    from_csv = pd.read_csv(csv)
    assert from_csv["alpha"].iloc[0] == pytest.approx(0.46, rel=1e-9)
    assert from_csv["error"].iloc[1] == "session.toml: [camera] is missing"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["batch.csv", "batch.parquet"]


def test_a_task_never_raises_and_says_why_in_one_line(tmp_path):
    missing = run_session(str(tmp_path / "nowhere"), str(tmp_path / "out"), name="nowhere")
    assert missing["status"] == "bad session" and missing["exit_code"] == 2
    assert "session folder not found" in missing["error"] and "\n" not in missing["error"]
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.toml").write_text("schema = [")
    broken = run_session(str(tmp_path / "s"), str(tmp_path / "out"), name="s")
    assert broken["status"] == "bad session"
    assert broken["error"].startswith("session.toml: TOML syntax error")


def test_lens_serial_in_the_manifest(tmp_path):
    from measure.errors import ManifestError
    from measure.session import load_session

    base = 'schema = 1\nprotocol = "kumler-bauer-2000"\n[camera]\npixel_pitch_mm = 0.01\n'
    (tmp_path / "session.toml").write_text(base + '[lens]\nmodel = "L"\nserial = "SN 0042"\n')
    s = load_session(tmp_path)
    assert (s.lens_model, s.lens_serial, s.notes) == ("L", "SN 0042", ())
    (tmp_path / "session.toml").write_text(base + "[lens]\nserial = 42\n")
    with pytest.raises(ManifestError, match=r"^session.toml: lens.serial must be a string "
                                            r"\(got an integer 42\)$"):
        load_session(tmp_path)
    (tmp_path / "session.toml").write_text(base)
    assert load_session(tmp_path).lens_serial is None
