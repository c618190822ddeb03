"""What the report warns about: the stages' own warnings, then its own checks (skipped or
failed stages, a posterior that did not converge, left/right asymmetry)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from measure.report.inputs import ReportInputs
from measure.report.markup import _is_estimate

#: skip reasons that lose nothing (shown in the stage table, not as warnings)
BENIGN_SKIPS = ("raw files are linear",)


#: |left − right| relative illumination (fraction) above which asymmetry is warned about
ASYMMETRY_LIMIT = 0.02


def _walk_estimates(obj: Any, path: str = ""):
    if _is_estimate(obj):
        yield path, obj
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            yield from _walk_estimates(v, f"{path}.{k}" if path else str(k))


def report_warnings(results: Mapping, inputs: ReportInputs | None = None) -> list[str]:
    """Every warning the report shows, in order, without duplicates.

    The stages' own warnings (``inputs.warnings``, ``results["warnings"]``, ``notes`` of
    the results' blocks), then what the report checks itself: stages that failed or were
    skipped (except for the reasons of :data:`BENIGN_SKIPS`),
    a posterior that did not converge, left/right asymmetry of the illumination beyond
    :data:`ASYMMETRY_LIMIT` whose 95 % interval excludes zero.
    """
    inputs = inputs or ReportInputs()
    out: list[str] = []
    out += [str(w) for w in inputs.warnings]
    out += [str(w) for w in results.get("warnings") or ()]
    for block in ("response", "mapping", "illumination", "points"):
        b = results.get(block)
        if isinstance(b, Mapping):
            out += [f"{block}: {w}" for w in b.get("warnings") or ()]
    stages = inputs.stages or results.get("stages") or {}
    for stage, status in stages.items():
        s = str(status)
        if s.startswith("failed") or (s.startswith("skipped")
                                      and not any(b in s for b in BENIGN_SKIPS)):
            out.append(f"stage {stage} {s}")
    conv = None
    if inputs.mapping is not None and inputs.mapping.converged is not None:
        conv = bool(inputs.mapping.converged)
    mp = results.get("mapping")
    if isinstance(mp, Mapping) and mp.get("converged") is not None:
        conv = bool(mp["converged"]) if conv is None else conv
    if conv is False:
        tau = inputs.mapping.tau if inputs.mapping is not None else None
        n = inputs.mapping.n_steps if inputs.mapping is not None else None
        extra = ""
        if tau is not None and n:
            t = float(np.nanmax(np.atleast_1d(np.asarray(tau, float))))
            extra = f" ({n} steps = {n / t:.0f} autocorrelation times)"
        out.append("mapping posterior not converged" + extra +
                   ": its intervals may be too narrow")
    ill = results.get("illumination")
    if isinstance(ill, Mapping) and ill.get("left_right_difference") is not None:
        for path, e in _walk_estimates(ill["left_right_difference"], "left_right_difference"):
            v = float(e["value"])
            lo, hi = (e.get("ci95") or [v, v])
            if abs(v) > ASYMMETRY_LIMIT and (lo > 0 or hi < 0):
                out.append(f"illumination asymmetric: {path} = {100 * v:+.1f} points "
                           f"(95 % [{100 * lo:+.1f}, {100 * hi:+.1f}]); the lens may be "
                           "decentred or the wall model incomplete")
    seen: set[str] = set()
    uniq = []
    for w in out:
        if w not in seen:
            seen.add(w)
            uniq.append(w)
    return uniq

