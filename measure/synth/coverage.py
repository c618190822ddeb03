"""Analytic anti-aliasing: the exact fraction of a sample's box on one side of a hard
boundary (the field stop, the tape's top and bottom) or on the checker's black squares.

>>> round(float(box_coverage(0.0, 1.0, 0.9, 0.4)), 12)    # box [0.7, 1.1]: 3/4 inside
0.75
>>> float(black_coverage(1.0, 0.5))                  # centred on a black → white edge
0.5
"""

from __future__ import annotations

import numpy as np

__all__ = ["black_coverage", "box_coverage"]


def box_coverage(lo, hi, centre, width):
    """Fraction of the box [centre ± width/2] inside [lo, hi] (arrays broadcast)."""
    w = np.maximum(width, 1e-12)
    return np.clip((np.minimum(centre + w / 2, hi) - np.maximum(centre - w / 2, lo)) / w, 0, 1)


def _black_integral(u):
    """∫₀ᵘ B, B(u) = 1 where floor(u) is even (black squares), else 0."""
    n = np.floor(u / 2)
    return n + np.minimum(u - 2 * n, 1.0)


def black_coverage(u, width):
    """Fraction of [u ± width/2] covered by black squares (u in squares)."""
    w = np.maximum(width, 1e-9)
    return (_black_integral(u + w / 2) - _black_integral(u - w / 2)) / w
