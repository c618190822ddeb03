"""A report the pipeline made: the committed sample session run once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "sample_data" / "nikon-8mm-f5.6"


@pytest.fixture(scope="session")
def pipeline_report(tmp_path_factory) -> Path:
    """report.html of a cold ``measure.run`` of the committed sample session into a new
    folder (its absence is a failure: the sample data are part of the repository)."""
    from measure import pipeline

    assert (SAMPLE / "session.toml").is_file(), f"committed sample session missing: {SAMPLE}"
    out = tmp_path_factory.mktemp("pipeline-report")
    res = pipeline.run(SAMPLE, out=out, replay=True)  # remembered: test_startup replays it
    assert res.exit_code == 0, res.error_line
    return out / "report.html"
