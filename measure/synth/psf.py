"""The point-spread function on the pixel grid: a Gaussian on the s×s supersampled grid,
box-averaged to sensor pixels.

>>> k = pixel_kernel(0.7 * 4, 4)                     # the default camera: σ 0.7 px, s = 4
>>> k.size, round(float(k.sum()), 12)
(9, 1.0)
"""

from __future__ import annotations

import numpy as np

__all__ = ["gauss_weights", "pixel_kernel"]


def gauss_weights(sig: float) -> np.ndarray:
    """The sampled, normalised Gaussian of ``scipy.ndimage.gaussian_filter`` (truncate 4)."""
    radius = int(4.0 * sig + 0.5)
    x = np.arange(-radius, radius + 1)
    w = np.exp(-0.5 * (x / sig) ** 2)
    return w / w.sum()


def pixel_kernel(sig: float, s: int) -> np.ndarray:
    """1-D pixel-grid kernel equal to: replicate each pixel s times, blur with the sampled
    Gaussian of σ = ``sig`` sub-samples, box-average s sub-samples (exact for the smooth
    part of a frame, whose sub-samples all hold the pixel-centre value)."""
    if sig <= 0:
        return np.ones(1)
    w = gauss_weights(sig)
    radius = (w.size - 1) // 2
    m_max = (radius + s) // s + 1
    k = np.zeros(2 * m_max + 1)
    for m in range(-m_max, m_max + 1):
        for a in range(s):
            for b in range(s):
                d = m * s + b - a
                if -radius <= d <= radius:
                    k[m + m_max] += w[d + radius] / s
    return k
