"""Where the report's figures are drawn: in this process, or in a process pool.

The figures are SVG text written by :mod:`measure.report.svg` (numpy, no matplotlib):
the nine of a full session cost about a quarter of a second of CPU in all, less than
forking a worker and sending it the arrays. So by default they are drawn here, in turn,
when the report asks for them (:func:`figure_pool` gives None). A pool of ``workers``
processes can still be asked for (``figure_pool(2)``, ``MEASURE_FIGURE_WORKERS=2``): the
page is the same. Figures are named by their function in :mod:`measure.report.figures`.
"""

from __future__ import annotations

import hashlib
import pickle
from concurrent.futures import BrokenExecutor  # BrokenProcessPool's base: no 70 ms import
from typing import Any

from measure.report.markup import _note

#: what a figure that cannot be drawn from its data raises (it becomes a warning)
_FIGURE_ERRORS = (ValueError, KeyError, TypeError, IndexError, AttributeError)


def draw(number: int, make, args, kwargs) -> str:
    """Draw figure ``number``: ``make`` a function of :mod:`measure.report.figures` by
    name (or a callable), its SVG ids tagged from ``number``."""
    from measure.report import figures

    fn = getattr(figures, make) if isinstance(make, str) else make
    return figures.draw_numbered(number, fn, args, kwargs)


def warm_worker() -> bool:
    """Import the figures module in a pool worker (submit it once per worker as soon as
    the pool exists)."""
    from measure.report import figures

    return figures.ready()


class _Page:
    """Collects the sections and the problems met while drawing.

    Without an executor (the default) :meth:`fig` draws the figure at once. With one (a
    process pool), :meth:`fig` only submits the drawing and returns a placeholder;
    :meth:`resolve` then waits and puts each SVG in its place.
    """

    def __init__(self, executor=None, memo: dict | None = None, *, ahead: bool = False):
        self.problems: list[str] = []
        self.executor = executor
        self.memo = memo  # figures submitted ahead (prefetch_figures), by what they draw
        self.ahead = ahead  # only submitting ahead: never draw here
        self._used: set = set()
        self._count = 0  # figures so far: each one's number tags its SVG ids
        # placeholder → (what, future, the call to repeat here if the pool breaks)
        self._pending: dict[str, tuple[str, Any, tuple]] = {}

    def fig(self, what: str, make, *args, **kwargs) -> str | None:
        """Draw one figure; a failure becomes a visible note instead of a lost report.

        ``make`` is the name of a function of :mod:`measure.report.figures` (or a
        picklable callable, for a pool).
        """
        self._count += 1
        number = self._count
        if self.executor is not None:
            args, kwargs = _plain(args), _plain(kwargs)
            token = f"\x00figure-{number}\x00"
            key = _call_key(number, make, args, kwargs) if self.memo is not None else None
            fut = self.memo.get(key) if key is not None else None
            if fut is not None:
                self._used.add(key)
                self._pending[token] = (what, fut, (number, make, args, kwargs))
                return token
            try:
                fut = self.executor.submit(draw, number, make, args, kwargs)
            except (BrokenExecutor, RuntimeError, AssertionError, OSError):
                # no pool (broken, shut down, or this process may not fork): draw here
                self.executor = None
            else:
                if key is not None:
                    self.memo[key] = fut
                    self._used.add(key)
                self._pending[token] = (what, fut, (number, make, args, kwargs))
                return token
        if self.ahead:
            return None  # no pool: the report draws it later, as usual
        try:
            return draw(number, make, args, kwargs)
        except _FIGURE_ERRORS as exc:
            self.problems.append(f"figure “{what}” could not be drawn: "
                                 f"{type(exc).__name__}: {exc}")
            return None

    def resolve(self, texts: list[str]) -> list[str]:
        """``texts`` with every placeholder replaced by its SVG (or a visible note)."""
        for key, fut in (self.memo or {}).items():
            if key not in self._used:
                fut.cancel()  # drawn ahead for inputs that changed since: not waited for
        svgs = {}
        for token, (what, fut, call) in self._pending.items():
            try:
                try:
                    svgs[token] = fut.result()
                except BrokenExecutor:  # a worker died (memory): draw it here instead
                    svgs[token] = draw(*call)
            except _FIGURE_ERRORS as exc:
                self.problems.append(f"figure “{what}” could not be drawn: "
                                     f"{type(exc).__name__}: {exc}")
                svgs[token] = _note(f"(figure “{what}” could not be drawn)")
        out = []
        for t in texts:
            for token, svg in svgs.items():
                if token in t:
                    t = t.replace(token, svg)
            out.append(t)
        return out


def _plain(x):
    """``x`` (a tuple or dict of figure arguments) with every DataFrame as a dict of numpy
    columns: a worker that unpickles it never imports pandas (half a second of CPU)."""
    def one(v):
        if hasattr(v, "columns") and hasattr(v, "to_numpy"):
            return {str(c): v[c].to_numpy() for c in v.columns}
        return v
    return {k: one(v) for k, v in x.items()} if isinstance(x, dict) else tuple(map(one, x))


def _call_key(number: int, make, args, kwargs) -> tuple | None:
    """What a figure call draws: its number, function and a digest of its arguments."""
    try:
        blob = pickle.dumps((args, kwargs), protocol=pickle.HIGHEST_PROTOCOL)
    except (pickle.PicklingError, TypeError, AttributeError):
        return None
    if isinstance(make, str):
        return (number, "measure.report.figures", make,
                hashlib.blake2b(blob, digest_size=16).hexdigest())
    return (number, getattr(make, "__module__", ""), getattr(make, "__qualname__", repr(make)),
            hashlib.blake2b(blob, digest_size=16).hexdigest())


def figure_pool(workers: int | None = None):
    """A process pool of ``workers`` for :func:`render_report`'s figures, or None: draw
    them in this process.

    None by default: a figure costs milliseconds (:mod:`measure.report.svg`), less than
    a worker's fork, start and the pickled arrays (measured: the nine figures of a full
    session 0.25–0.3 s CPU in all). Also None on one core, in a daemonic process (a
    ``multiprocessing.Pool`` worker may not fork) or where fork is not available. Workers
    are forked, not spawned: a spawned worker re-imports the caller's main script, which
    breaks a script that calls :func:`measure.run` without a ``__main__`` guard.
    """
    import os

    if not workers or (os.cpu_count() or 1) < 2:
        return None
    import concurrent.futures
    import multiprocessing

    if multiprocessing.current_process().daemon:
        return None
    if "fork" not in multiprocessing.get_all_start_methods():
        return None
    ctx = multiprocessing.get_context("fork")
    return concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
