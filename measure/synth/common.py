"""What every module of the renderer shares: the degree, the reference aperture, the error.

>>> round(aperture_gain(2.8), 6)      # two stops faster than f/5.6: four times the light
4.0
"""

from __future__ import annotations

import math

import numpy as np

from measure.errors import MeasureError

__all__ = ["DEG", "REFERENCE_F_NUMBER", "SynthError", "aperture_gain", "wrap_rad"]

DEG = math.pi / 180.0
REFERENCE_F_NUMBER = 5.6      # irradiance scale: E ∝ (5.6 / N)²


class SynthError(MeasureError):
    """A renderer option is invalid (one line naming the option)."""


def aperture_gain(f_number: float) -> float:
    """Image irradiance at ``f_number`` relative to f/5.6: (5.6/N)²."""
    return (REFERENCE_F_NUMBER / f_number) ** 2


def wrap_rad(a):
    """Angles (rad, any shape) wrapped into [−π, π)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
