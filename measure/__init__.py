"""measure: laboratory measurement of fisheye lenses.

Relative illumination and radial mapping by the round-table method of Kumler & Bauer
(2000). ``measure.run(session)`` runs the whole pipeline; see the README.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "run"]


def run(session, out=None, **options):
    """Run the pipeline on a session folder; see :func:`measure.pipeline.run`."""
    from measure.pipeline import run as _run

    return _run(session, out=out, **options)
