"""What every response method shares: the sampled observations and the fitted result.

A method sees only :class:`Samples` (codes of M sampled pixels in P frames, with a validity
mask) and the log exposure times of the frames, some of them free; it returns a
:class:`MethodFit`: the log inverse response g(Z) = ln E·t as a callable, the log times and
the residuals. Gauge fixing, snapping to the shutter series, masks, per-channel loops and
bad-bracket checks live in :mod:`measure.response` so every method gets them alike.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Samples:
    """Codes of sampled pixels across a bracket.

    Attributes
    ----------
    codes : ndarray, shape (M, P), float64
        Pixel codes (0 … zmax) of M sampled pixels in P frames (frames sorted by exposure).
    valid : ndarray, shape (M, P), bool
        True where the code is usable (not black, not saturated, frame used).
    zmax : int
        The largest code, 2**bits − 1.
    lo_code, hi_code : int
        Smallest and largest usable code (the curve is fitted between them).
    """

    codes: np.ndarray
    valid: np.ndarray
    zmax: int
    lo_code: int
    hi_code: int


@dataclass(frozen=True)
class MethodFit:
    """What a method returns.

    Attributes
    ----------
    g : callable
        ``g(codes) -> ln exposure`` (natural log, arbitrary offset), defined on
        [lo_code, hi_code], non-decreasing.
    dg : callable
        Its derivative d g / d code.
    log_t : ndarray, shape (P,)
        Log exposure times (free ones estimated, pinned ones as given).
    log_t_se : ndarray, shape (P,)
        Standard errors of ``log_t`` (0 where pinned).
    obs_codes : ndarray, shape (n,)
        Code of every observation used.
    obs_residual : ndarray, shape (n,)
        Its residual in ln exposure (observation minus the pixel's estimate).
    obs_weight : ndarray, shape (n,)
        Its final weight (1 / variance in ln exposure).
    iterations : int
        Reweighting iterations run.
    step_ln : float
        How far the last reweighting round moved the curve g(Z) − g(hi_code): the largest
        change over the fitted codes, ln exposure (NaN where the method does not say).
    """

    g: Callable[[np.ndarray], np.ndarray]
    dg: Callable[[np.ndarray], np.ndarray]
    log_t: np.ndarray
    log_t_se: np.ndarray
    obs_codes: np.ndarray
    obs_residual: np.ndarray
    obs_weight: np.ndarray
    iterations: int
    step_ln: float = float("nan")
