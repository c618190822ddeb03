"""measure: laboratory measurement of fisheye lenses.

Relative illumination and radial mapping by the round-table method of Kumler & Bauer
(2000). ``measure.run(session)`` runs the whole pipeline; see the README.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "batch", "export", "run"]


def run(session, out=None, **options):
    """Run the pipeline on a session folder; see :func:`measure.pipeline.run`."""
    from measure.pipeline import run as _run

    return _run(session, out=out, **options)


def __getattr__(name):
    """``measure.export`` and ``measure.batch`` on first use, so that ``import measure``
    stays light (and imports no Dask).

    Each is its package, which is callable: ``measure.export(results, fmt)`` is
    :func:`measure.export.export`, ``measure.batch(paths, out=...)`` is
    :func:`measure.batch.batch`.
    """
    if name in ("export", "batch"):
        import importlib

        return importlib.import_module(f"measure.{name}")
    raise AttributeError(f"module 'measure' has no attribute {name!r}")
