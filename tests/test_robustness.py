"""Robustness of ``measure run`` end to end on sessions rendered to the contract.

The grid and the comparison with ``truth.json`` live in benchmarks/sweep_sessions.py; here a
few of its most informative cases run on small frames (the default run), and the whole grid
at the benchmark's frame size runs under ``-m slow`` (CI runs both). A case passes when the
run exits 0, no stage fails, every published number has a value exactly where the truth
has one, every error is within the published targets (α 0.002, f 0.1 %, square 1 point,
RI 0.5 points), every 95 % interval holds the truth and no 95 % half-width exceeds its
ceiling (twice the target). A case that is harder says why in ``Case.limits``; a measured
miss not yet fixed is ``Case.known_miss``, run as ``xfail(strict=True)``.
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


def _params(cases):
    """Cases as pytest params; a known miss is xfail(strict=True) with its numbers."""
    out = []
    for c in cases:
        marks = ()
        if c.known_miss:
            why = "; ".join(f"{q}: {what}" for q, what in c.known_miss)
            marks = (pytest.mark.xfail(reason=f"measured: {why}", strict=True),)
        out.append(pytest.param(c, marks=marks, id=c.name))
    return out


# at α = 0 the edges measure α·|α|: α is known only to ~√σ(α|α|) (sweep.FTHETA; measured
# here: error −0.0106, 95 % half-width 0.0155); f and RI as usual
FTHETA = sweep.FTHETA


FAST = [
    # sinh branch, rolled, off-centre, several mapping shots WITHOUT rotation_deg
    sweep.Case("fast-sinh-roll-offset-norot", alpha=-0.3, roll_deg=-5.0,
               offset_px=(14.0, -9.0), mapping_pans=(-30.0, 0.0, 30.0), drop_rotation=True,
               illum_pans=(), **SMALL),
    # an illumination-only session reusing another session's results.json (mapping) and
    # folder (response); the entrance pupil 30 mm ahead of the table centre
    sweep.Case("fast-reuse-results-and-response-pupil", reuse="results", reuse_response=True,
               pupil_offset_mm=30.0, **SMALL),
    # image circle cut at the sides as well: the reach (and the truth, synth.reach_deg)
    # follows the horizon, so angles seen only in the corners are null
    sweep.Case("fast-cut-sides", **dict(SMALL, circle_scale=1.9)),
    # f-theta (α = 0): the edges cannot place the centre along the tape (it trades with the
    # pattern phase); the illumination's field angles take the image circle's centre
    sweep.Case("fast-ftheta-illumination", alpha=0.0, stop_deg=95.0, limits=FTHETA, **SMALL),
    # a 180° lens: the stop's blurred edge hides the last ~5 px before 90°, RI90 must still
    # be published (continued to the stop) and within the tolerance
    sweep.Case("fast-stop90", stop_deg=90.0, **SMALL,
               known_miss=(("ri90_pts", "RI90 0.809 against 0.770 (+3.9 points), 95 % "
                            "half-width 23 points, above RI88 = 0.799: the continuation to "
                            "the stop's edge is not yet honest"),)),
    # raw at the sample sessions' 1000 px: the 2×2 green plane has ~2 rows per half-tape
    sweep.Case("fast-dng-1000", capture="dng", illum_pans=()),
]


@pytest.mark.parametrize("case", _params(FAST))
def test_fast_case(case, tmp_path_factory):
    rec = sweep.run_case(case, tmp_path_factory.mktemp(case.name))
    _check(rec)


_SLOW = sweep.grid()


@pytest.mark.slow
@pytest.mark.grid
@pytest.mark.parametrize("case", _params(_SLOW))
def test_grid_case(case, tmp_path_factory):
    rec = sweep.run_case(case, tmp_path_factory.mktemp(case.name))
    _check(rec)


def test_mis_indexed_tape_fails_loudly(tmp_path_factory):
    """Raw, sinh lens, squares ~9 px on the axis of the half-resolution green plane: most
    edges are rejected and the squares cannot be counted across the gaps. The run must
    say so (the fit's quality gate), never publish a confident wrong mapping."""
    case = sweep.Case("fast-dng-sinh-pupil-30", capture="dng", alpha=-0.3,
                      pupil_offset_mm=-30.0, illum_pans=(), **sweep.RAW)
    rec = sweep.run_case(case, tmp_path_factory.mktemp(case.name))
    if rec["fail"]:
        assert rec["exit"] == 1, rec["fail"]
        assert rec["stages"]["mapping"].startswith("failed: mapping/m00.dng")
        assert "could not be indexed" in rec["stages"]["mapping"] or \
            "no checker tape" in rec["stages"]["mapping"]
    else:  # or it measured right: at the targets, with intervals that hold the truth
        _check(rec)
