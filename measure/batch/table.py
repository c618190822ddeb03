"""Rows → the batch table, and ``batch.csv`` / ``batch.parquet`` written atomically."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from measure.batch.tasks import MAPPING_QUANTITIES
from measure.results import atomic_write_bytes, atomic_write_csv

IDENTITY = ("name", "unit", "lens_model", "serial", "f_number", "status", "exit_code", "error")
TRAILING = ("run_time_s", "task_time_s", "stages", "worker", "session_dir", "out_dir")


def _ri_angles(columns) -> list[str]:
    """Protocol angles present as ``ri_<angle>`` value columns, in numeric order."""
    angles = {c[3:] for c in columns if c.startswith("ri_") and not c.endswith(("_lo95", "_hi95"))}

    def key(a: str) -> float:
        try:
            return float(a)
        except ValueError:
            return math.inf
    return sorted(angles, key=key)


def estimate_columns(columns) -> list[str]:
    """Value columns of the estimates in table order: f, α, c, compression, RI by angle."""
    return [*MAPPING_QUANTITIES, *(f"ri_{a}" for a in _ri_angles(columns))]


def build_table(rows: Sequence[dict]) -> pd.DataFrame:
    """One row per session, the columns in a fixed order.

    ``unit`` is the lens serial where the manifest gives one, otherwise the session's
    name. Each estimate has its value and ``_lo95`` / ``_hi95`` columns.
    """
    frame = pd.DataFrame(list(rows))
    for c in (*IDENTITY, *TRAILING):
        if c not in frame.columns:
            frame[c] = None
    serial = frame["serial"].where(frame["serial"].notna() & (frame["serial"] != ""), None)
    frame["unit"] = serial.fillna(frame["name"])
    values = estimate_columns(frame.columns)
    est = [c for v in values for c in (v, f"{v}_lo95", f"{v}_hi95")]
    for c in est:
        if c not in frame.columns:
            frame[c] = math.nan
    ordered = [*IDENTITY, *est, *TRAILING]
    frame = frame[ordered + [c for c in frame.columns if c not in ordered]]
    frame["f_number"] = pd.to_numeric(frame["f_number"], errors="coerce")
    frame["exit_code"] = pd.to_numeric(frame["exit_code"], errors="coerce").astype("Int64")
    for c in ("name", "unit", "lens_model", "serial", "status", "error", "stages", "worker",
              "session_dir", "out_dir"):
        frame[c] = frame[c].astype("string")
    return frame.reset_index(drop=True)


def write_tables(frame: pd.DataFrame, out_dir: Path) -> tuple[Path, Path]:
    """``batch.csv`` and ``batch.parquet`` in ``out_dir``, each through a rename."""
    buf = io.BytesIO()
    frame.to_parquet(buf, index=False, engine="pyarrow")
    parquet = atomic_write_bytes(out_dir / "batch.parquet", buf.getvalue())
    csv = atomic_write_csv(out_dir / "batch.csv", frame)
    return csv, parquet
