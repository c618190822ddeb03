"""Estimates, the ``results.json`` document, and atomic writes of every output file."""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

SCHEMA = "measure.results/1"


def estimate(samples, *, scale: float = 1.0) -> dict[str, Any] | None:
    """The contract's estimate ``{"value", "ci68", "ci95"}`` from posterior samples.

    Median and central 68 % / 95 % credible intervals of ``samples`` (1-D, any length),
    each multiplied by ``scale``. Non-finite samples are dropped; returns None when no
    finite sample remains.

    >>> estimate([1.0, 2.0, 3.0])["value"]
    2.0
    """
    import numpy as np

    s = np.asarray(samples, dtype=np.float64).ravel()
    s = s[np.isfinite(s)] * scale
    if s.size == 0:
        return None
    q = np.quantile(s, [0.5, 0.16, 0.84, 0.025, 0.975])
    return {"value": float(q[0]), "ci68": [float(q[1]), float(q[2])],
            "ci95": [float(q[3]), float(q[4])]}


def estimate_from_normal(value: float, sigma: float) -> dict[str, Any]:
    """Estimate of a Gaussian posterior N(value, sigma²)."""
    return {"value": float(value), "ci68": [float(value - sigma), float(value + sigma)],
            "ci95": [float(value - 1.959964 * sigma), float(value + 1.959964 * sigma)]}


def find_non_finite(obj, path: str = "") -> list[str]:
    """JSON paths of every NaN or infinite number inside ``obj`` (dicts, lists, floats)."""
    bad: list[str] = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            bad += find_non_finite(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            bad += find_non_finite(v, f"{path}[{i}]")
    elif isinstance(obj, (float, *_numpy_types("floating"))) and not math.isfinite(float(obj)):
        bad.append(path)
    return bad


def _numpy_types(*names: str) -> tuple:
    """numpy's types of these names, or () when numpy is not imported (then no value can
    be of them): writing a replayed run's results never imports numpy."""
    np = sys.modules.get("numpy")
    return () if np is None else tuple(getattr(np, n) for n in names)


def _default(o):
    if isinstance(o, _numpy_types("generic")):
        return o.item()
    if isinstance(o, _numpy_types("ndarray")):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps_json(obj) -> str:
    """JSON text of ``obj``; refuses NaN and infinity (ValueError naming the key)."""
    bad = find_non_finite(obj)
    if bad:
        raise ValueError(f"non-finite number at {', '.join(bad[:5])}")
    return json.dumps(obj, indent=2, default=_default, allow_nan=False) + "\n"


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename,
    so a reader never sees a half-written file and an old file is never lost."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj) -> Path:
    return atomic_write_text(path, dumps_json(obj))


def atomic_write_csv(path: str | os.PathLike, frame) -> Path:
    """Write a table as CSV atomically (no index column): a :class:`measure.table.Columns`
    (no pandas needed) or a pandas DataFrame, in the same format."""
    from measure.table import Columns

    if isinstance(frame, Columns):
        return atomic_write_text(path, frame.to_csv())
    return atomic_write_text(path, frame.to_csv(index=False, float_format="%.10g"))
