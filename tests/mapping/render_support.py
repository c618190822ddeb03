"""Rendered colour planes with raw-like noise, shared by the edge and posterior tests."""

from __future__ import annotations

import numpy as np

from measure.ingest.decode import Plane


def noisy_planes(lin: dict, *, seed: int = 1) -> dict:
    """Each channel of a linear render scaled so green peaks at 0.7, with shot and read
    noise (variance 1e-6 + 2e-5·v), as float32 Planes of the whole frame."""
    rng = np.random.default_rng(seed)
    planes = {}
    for ch, v in lin.items():
        v = v / np.nanmax(lin["green"]) * 0.7
        v = v + rng.normal(0, 1, v.shape) * np.sqrt(1e-6 + 2e-5 * np.clip(v, 0, None))
        planes[ch] = Plane(data=v.astype(np.float32), valid=None, x0_px=0.0, y0_px=0.0,
                           step_px=1.0)
    return planes
