"""Session-scoped fixtures: the export tests' sessions, rendered and measured once."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # export_sessions, for the test modules too
from export_sessions import PANS, camera, lens_a, lens_b


@pytest.fixture(scope="session")
def measured_a(tmp_path_factory) -> tuple[Path, Path]:
    """(session folder, results folder) of session A."""
    import measure
    from measure.synth import Scene, make_session

    root = tmp_path_factory.mktemp("export-a")
    sess = root / "coastal-4.88-f5.2"
    make_session(sess, lens=lens_a(), camera=camera(), scene=Scene(), bracket=False,
                 mapping_pans_deg=(0.0,), illumination_pans_deg=PANS, seed=3)
    out = root / "out"
    res = measure.run(sess, out=out)
    assert res.exit_code == 0, res.error_line
    RUNS["a"] = res
    return sess, out


RUNS: dict = {}   # what measure.run returned for each session (the API test exports it)


@pytest.fixture(scope="session")
def run_a(measured_a):
    """What :func:`measure.run` returned for session A."""
    return RUNS["a"]


@pytest.fixture(scope="session")
def measured_b(tmp_path_factory, measured_a) -> tuple[Path, Path]:
    """(session folder, results folder) of session B (f/8, mapping reused from A)."""
    import measure
    from measure.synth import Scene, make_session

    root = tmp_path_factory.mktemp("export-b")
    sess = root / "coastal-4.88-f8"
    make_session(sess, lens=lens_b(), camera=camera(), scene=Scene(), bracket=False,
                 mapping_pans_deg=(), illumination_pans_deg=PANS, seed=4,
                 reuse={"mapping": str(measured_a[1] / "results.json")})
    out = root / "out"
    res = measure.run(sess, out=out)
    assert res.exit_code == 0, res.error_line
    return sess, out
