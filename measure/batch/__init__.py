"""Batches of sessions on Dask, and the unit-to-unit table.

``measure.batch(paths, out=DIR)`` measures every session as one Dask task (a
``LocalCluster`` of one-thread worker processes by default, or the ``client`` /
``scheduler`` given), writes each session's outputs exactly as ``measure run`` does into
``DIR/<name>/``, and the batch's own ``batch.csv``, ``batch.parquet`` and ``batch.html``
(every unit of a lens model against the rest; see :mod:`measure.batch.units`).
See ``docs/batch.md``.
"""

from __future__ import annotations

import os
import sys
import types
from collections.abc import Iterable

__all__ = ["batch", "write_outputs"]


def batch(paths: str | os.PathLike | Iterable[str | os.PathLike], out: str | os.PathLike, *,
          client=None, workers: int | None = None, scheduler: str | None = None,
          use_cache: bool = True, seed: int = 0, allow_uncorrected: bool = False,
          response_method: str | None = None, progress: bool | None = None):
    """Measure many sessions on a Dask cluster; one row per session.

    Parameters
    ----------
    paths : path, glob pattern, or iterable of them
        Session folders (``"sessions/*"`` patterns are expanded, sorted).
    out : path
        The batch folder: ``OUT/<name>/`` per session, and ``batch.csv``,
        ``batch.parquet``, ``batch.html``.
    client : distributed.Client, optional
        Use this client (its cluster is left running). Default: a new
        ``LocalCluster`` of ``workers`` processes (one thread each; default one per
        core), or a client of the running ``scheduler`` address.
    use_cache, seed, allow_uncorrected, response_method
        As for :func:`measure.run`.
    progress : bool, optional
        Show the progress bar (default: when stderr is a terminal).

    Returns
    -------
    pandas.DataFrame
        The table of ``batch.csv``: ``name``, ``unit`` (serial or name),
        ``lens_model``, ``serial``, ``f_number``, ``status`` ("ok", "failed", "bad
        session", "error", "worker died", "interrupted"), ``error`` (one line), each
        estimate with ``_lo95`` / ``_hi95``, ``run_time_s``, ``task_time_s``, ...

    Raises
    ------
    MeasureError
        When no session is found, the output folder cannot be made or written, or the
        scheduler does not answer. A bad session never raises: its row says why.
    KeyboardInterrupt
        After writing the tables of the sessions that finished (the others
        "interrupted"); every finished session's outputs are whole.
    """
    from measure.batch import runner
    from measure.batch.cluster import open_client

    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    sessions = runner.expand_sessions(paths)
    out_dir = runner.prepare_out(out)
    plan = runner.plan_outputs(sessions, out_dir)
    options = {"use_cache": use_cache, "seed": seed, "allow_uncorrected": allow_uncorrected,
               "response_method": response_method}
    bar = runner.Progress(len(plan), enabled=progress)
    interrupted = False
    try:
        if client is not None:
            rows = runner.collect(client, plan, options, bar)
        else:
            with open_client(workers=workers, scheduler=scheduler) as own:
                rows = runner.collect(own, plan, options, bar)
    except runner._Interrupted as exc:
        rows, interrupted = exc.rows, True
    finally:
        bar.close()
    frame = write_outputs(rows, out_dir)
    if interrupted:
        raise KeyboardInterrupt
    return frame


def write_outputs(rows, out_dir):
    """``batch.csv``, ``batch.parquet`` and ``batch.html`` from the rows; returns the table."""
    from measure.batch import page, table, units
    from measure.results import atomic_write_text

    frame = table.build_table(rows)
    table.write_tables(frame, out_dir)
    atomic_write_text(out_dir / "batch.html",
                      page.render_page(frame, units.compare_units(frame), out_dir=out_dir))
    return frame


class _CallableModule(types.ModuleType):
    """This package, callable: once ``measure.batch`` is imported the attribute
    ``measure.batch`` is the package, and ``measure.batch(paths, out=...)`` must still
    run a batch."""

    def __call__(self, *args, **kwargs):
        return batch(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
