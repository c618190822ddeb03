"""emcee, imported without the SciPy statistics package it does not need here.

``import emcee`` imports all of its moves, and its KDE move imports ``scipy.stats`` at
module level (inside ``try/except ImportError``, falling back to ``gaussian_kde = None``).
``scipy.stats`` costs a fresh process about 1.3 s of CPU (it pulls in scipy.integrate,
interpolate, spatial and special), more than the whole posterior run, and measure never
uses the KDE move (its moves: the independence move, DEMove, DESnookerMove). So emcee is
imported here with ``scipy.stats`` made unavailable to that one import, through emcee's
own fallback (scipy itself is refused with it, so a run leaves no scipy module loaded at
all; and tqdm, which its progress bar would import, likewise). Only the importing thread
is affected, only for the duration of the import, and only if ``scipy.stats`` is not
loaded already (then emcee simply uses it); any later ``import scipy.stats`` or ``import
tqdm`` works as usual. Constructing ``emcee.moves.KDEMove`` after this raises emcee's own
ImportError-derived message, which no code path does.
"""

from __future__ import annotations

import importlib.abc
import sys
import threading

__all__ = ["emcee"]


#: What emcee's import is refused: scipy (its KDE move's only) and tqdm (its progress bar's,
#: 0.06–0.10 s CPU; measure never asks emcee for a progress bar, and emcee falls back to
#: none without it).
_REFUSED = frozenset({"scipy", "tqdm"})


class _NoStatsFor(importlib.abc.MetaPathFinder):
    """A finder that refuses :data:`_REFUSED` (scipy: the package too, whose ``__init__`` the
    KDE move's ``from scipy.stats import`` would load first) to one thread."""

    def __init__(self, thread_id: int):
        self.thread_id = thread_id

    def find_spec(self, fullname, path=None, target=None):
        if threading.get_ident() == self.thread_id and fullname.split(".")[0] in _REFUSED:
            raise ImportError(f"{fullname} is not imported with emcee (see measure.mapping."
                              "_emcee)")
        return None


def _import_emcee():
    if "emcee" in sys.modules or "scipy.stats" in sys.modules:
        import emcee as module
        return module
    finder = _NoStatsFor(threading.get_ident())
    sys.meta_path.insert(0, finder)
    try:
        import emcee as module
    finally:
        sys.meta_path.remove(finder)
    return module


emcee = _import_emcee()
