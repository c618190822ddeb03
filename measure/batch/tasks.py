"""One batch task: measure one session with :func:`measure.run` and return its table row.

:func:`run_session` is what every Dask worker executes. It never raises for anything a
session can do wrong (a bad manifest, a stage that fails, an output folder it cannot
write, even a bug): the row's ``status`` and ``error`` say what happened, in one line,
so that one bad session never stops a batch. Only ``KeyboardInterrupt`` and
``SystemExit`` pass through.

:func:`row_from_results` turns a ``results.json`` document into the row; it is a pure
function (the tests and ``batch.html`` use it alone).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import time
from pathlib import Path
from typing import Any

#: Estimates of results.json copied into the row: column name → path in the document.
MAPPING_QUANTITIES = {
    "focal_length_mm": ("mapping", "focal_length_mm"),
    "alpha": ("mapping", "alpha"),
    "c_mm": ("mapping", "c_mm"),
    "compression_90": ("mapping", "compression_90", "square"),
}

#: Status of a row: the session's own outcome, or what the batch did with it.
STATUSES = ("ok", "failed", "bad session", "error", "worker died", "interrupted")


def ri_column(angle: str) -> str:
    """Column of the relative illumination at a protocol angle: ``"88"`` → ``"ri_88"``."""
    return f"ri_{angle}"


def _get(doc: dict, path: tuple[str, ...]):
    for key in path:
        if not isinstance(doc, dict):
            return None
        doc = doc.get(key)
    return doc


def _put_estimate(row: dict, column: str, est) -> None:
    """``column``, ``column_lo95``, ``column_hi95`` from an estimate (NaN where absent)."""
    if isinstance(est, dict) and "value" in est:
        lo, hi = est.get("ci95") or (math.nan, math.nan)
        row[column], row[f"{column}_lo95"], row[f"{column}_hi95"] = (
            float(est["value"]), float(lo), float(hi))
    else:
        row[column] = row[f"{column}_lo95"] = row[f"{column}_hi95"] = math.nan


def row_from_results(results: dict) -> dict[str, Any]:
    """The measured part of a batch row from a ``results.json`` document.

    Every estimate becomes three columns: the value and its 95 % interval
    (``alpha``, ``alpha_lo95``, ``alpha_hi95``); the relative illumination gives one
    triple per protocol angle (``ri_80``, ...). Missing values are NaN.

    >>> r = row_from_results({"mapping": {"alpha": {"value": 0.5, "ci68": [0.4, 0.6],
    ...                                             "ci95": [0.3, 0.7]}}})
    >>> r["alpha"], r["alpha_hi95"], math.isnan(r["c_mm"])
    (0.5, 0.7, True)
    """
    row: dict[str, Any] = {}
    for column, path in MAPPING_QUANTITIES.items():
        _put_estimate(row, column, _get(results, path))
    relative = _get(results, ("illumination", "relative")) or {}
    for angle, est in relative.items():
        _put_estimate(row, ri_column(str(angle)), est)
    stages = results.get("stages") or {}
    row["stages"] = "; ".join(f"{k}: {v}" for k, v in stages.items())
    row["run_time_s"] = float((results.get("timings_s") or {}).get("total", math.nan))
    return row


def blank_row(session_dir: str, out_dir: str, *, name: str, **fields) -> dict[str, Any]:
    """A row before anything is known of its session: no identity, an error unless
    ``fields`` say otherwise."""
    return {"name": name, "lens_model": None, "serial": None, "f_number": math.nan,
            "status": "error", "exit_code": 1, "error": "", "session_dir": session_dir,
            "out_dir": out_dir, **fields}


def row_from_outputs(session_dir: str, out_dir: str, *, name: str,
                     since_s: float) -> dict[str, Any] | None:
    """The row of a session whose run finished but whose task's row never reached the
    client, read from the ``results.json`` it wrote; None where it wrote none after
    ``since_s`` (epoch seconds: the batch's start).

    A Ctrl-C can come between a worker's end of a task and the client's hearing of it
    (measured: a finished session's row came out "interrupted" under load), and a worker
    the same SIGINT stops takes the row with it. ``measure.run`` writes results.json
    last, atomically, so a fresh one means the run ended. ``error`` is then the first
    failed stage's status; ``worker`` is unknown (empty), ``task_time_s`` NaN.
    """
    path = Path(out_dir) / "results.json"
    try:
        if path.stat().st_mtime < since_s:
            return None
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    row = blank_row(session_dir, out_dir, name=name, worker="")
    with contextlib.suppress(Exception):  # the manifest was read when the batch began
        row.update(_identity(Path(session_dir)))
    row.update(row_from_results(doc))
    failed = [str(v) for v in (doc.get("stages") or {}).values()
              if str(v).startswith("failed")]
    row.update(status="failed" if failed else "ok", exit_code=1 if failed else 0,
               error=failed[0] if failed else "", task_time_s=math.nan)
    return row


def _identity(session_dir: Path) -> dict[str, Any]:
    """Name, model, serial and f-number as the manifest gives them (None where it cannot)."""
    from measure.session import load_session

    s = load_session(session_dir)
    return {"name": s.name, "lens_model": s.lens_model, "serial": s.lens_serial,
            "f_number": s.f_number if s.f_number is not None else math.nan}


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def run_session(session_dir: str, out_dir: str, *, name: str,
                options: dict | None = None) -> dict[str, Any]:
    """Measure one session into ``out_dir`` exactly as ``measure run`` does; never raises.

    Parameters
    ----------
    session_dir, out_dir : str
        Absolute paths (the worker may run in another folder, or on another machine
        that sees the same files).
    name : str
        The row's name when the manifest cannot give one.
    options : dict, optional
        Keyword arguments of :func:`measure.run` (``use_cache``, ``seed``,
        ``allow_uncorrected``, ``response_method``).

    Returns
    -------
    dict
        One row of ``batch.csv``: identity, ``status`` (one of :data:`STATUSES`),
        ``exit_code``, ``error`` (one line, empty when ok), the estimates
        (:func:`row_from_results`), ``run_time_s`` (the pipeline's own total),
        ``task_time_s`` (the whole task on the worker), ``worker`` (host:pid).
    """
    from measure.errors import MeasureError

    t0 = time.perf_counter()
    row = blank_row(session_dir, out_dir, name=name,
                    worker=f"{socket.gethostname()}:{os.getpid()}")
    try:
        row.update(_identity(Path(session_dir)))
        import measure

        result = measure.run(session_dir, out=out_dir, quiet=True, **(options or {}))
        row.update(row_from_results(result.results))
        row["exit_code"] = int(result.exit_code)
        row["status"] = "ok" if result.exit_code == 0 else "failed"
        row["error"] = result.error_line or ""
    except MeasureError as exc:
        row["status"] = "bad session" if exc.exit_code == 2 else "failed"
        row["exit_code"] = int(exc.exit_code)
        row["error"] = _one_line(exc)
    except OSError as exc:  # e.g. the session's output folder runs through a file
        where = exc.filename or out_dir
        row["error"] = f"{where}: {exc.strerror or _one_line(exc)}"
        row["status"], row["exit_code"] = "failed", 2
    except Exception as exc:  # a bug: the batch goes on, the row names it
        row["error"] = f"internal error: {type(exc).__name__}: {_one_line(exc)}"
    row["task_time_s"] = time.perf_counter() - t0
    return row
