"""Robustness of ``measure run`` end to end on sessions rendered to the contract.

The grid and the comparison with ``truth.json`` live in benchmarks/sweep_sessions.py; here a
few of its most informative cases run on small frames (the default run), and the whole grid
at the benchmark's frame size runs under ``-m slow``. A case passes when the run exits 0,
no stage fails, every published number has a value exactly where the truth has one, and the
errors are within the benchmark's tolerances (α 0.03, f 1.5 %, square 3 pts, RI 4 pts).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "sweep_sessions.py"
_spec = importlib.util.spec_from_file_location("sweep_sessions", _BENCH)
sweep = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("sweep_sessions", sweep)
_spec.loader.exec_module(sweep)

# small frames: 640×420 px; the circle is cut at top and bottom so that f stays ~210 px
# (squares ~7 px on the axis, as in the benchmark's frames)
SMALL = dict(width_px=640, height_px=420, pitch_mm=0.0236,
             circle_scale=1.45, supersample=1)


def _check(rec: dict) -> None:
    assert not rec["fail"], f"{rec['case']}: " + "; ".join(rec["fail"]) + rec.get("trace", "")


FAST = [
    # sinh branch, rolled, off-centre, several mapping shots WITHOUT rotation_deg
    sweep.Case("fast-sinh-roll-offset-norot", alpha=-0.3, roll_deg=-5.0,
               offset_px=(14.0, -9.0), mapping_pans=(-30.0, 0.0, 30.0), drop_rotation=True,
               illum_pans=(), **SMALL),
    # an illumination-only session reusing another session's results.json (mapping) and
    # folder (response); the entrance pupil 30 mm ahead of the table centre
    sweep.Case("fast-reuse-results-and-response-pupil", reuse="results", reuse_response=True,
               pupil_offset_mm=30.0, **SMALL),
    # image circle cut at the sides as well: the truth (synth.reach_deg) follows the horizon
    # only, the pipeline measures in a ±35° band about it and so reaches further
    pytest.param(sweep.Case("fast-cut-sides", **dict(SMALL, circle_scale=1.9)),
                 marks=pytest.mark.xfail(reason="RI values where truth.json is null: the "
                                         "pipeline's reach (band ±35°) exceeds the truth's "
                                         "(horizon only); the values themselves are right",
                                         strict=False)),
    # raw (half-resolution green plane), sinh lens, squares ~9 px on the axis: most edges
    # are rejected, the fit assigns the wrong k and the run still exits 0
    pytest.param(sweep.Case("fast-dng-sinh-pupil-30", capture="dng", alpha=-0.3,
                            pupil_offset_mm=-30.0, illum_pans=(),
                            **sweep.RAW),
                 marks=pytest.mark.xfail(reason="silently wrong mapping (α −0.54 for −0.30, "
                                         "f +100 %, 14 edges, rms 2.5 px) with exit 0: no "
                                         "quality gate on the fit", strict=False)),
]


@pytest.mark.parametrize("case", FAST, ids=lambda c: c.name)
def test_fast_case(case, tmp_path_factory):
    rec = sweep.run_case(case, tmp_path_factory.mktemp(case.name))
    _check(rec)


_SLOW = sweep.grid()


@pytest.mark.slow
@pytest.mark.parametrize("case", _SLOW, ids=lambda c: c.name)
def test_grid_case(case, tmp_path_factory):
    rec = sweep.run_case(case, tmp_path_factory.mktemp(case.name))
    _check(rec)
