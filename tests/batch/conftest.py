"""Small rendered sessions for the batch tests, each rendered once per test run
(see batch_support.py for what they are)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # batch_support, for the tests too
from batch_support import measure_run, render_unit


@pytest.fixture(scope="session")
def sessions_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("batch-sessions")


@pytest.fixture(scope="session")
def two_units(sessions_dir) -> list[Path]:
    """Two good units, SN-A and SN-B."""
    return [render_unit(sessions_dir / f"unit-{s}", serial=s, seed=i)
            for i, s in enumerate(("SN-A", "SN-B"), start=11)]


@pytest.fixture(scope="session")
def bad_session(sessions_dir) -> Path:
    """A session whose manifest lacks [camera]."""
    folder = sessions_dir / "broken"
    folder.mkdir(exist_ok=True)
    (folder / "session.toml").write_text('schema = 1\nprotocol = "kumler-bauer-2000"\n')
    return folder


@pytest.fixture(scope="session")
def plain_run(tmp_path_factory):
    """``plain_run(session)``: its results.json from ``measure run``, run once per session."""
    out = tmp_path_factory.mktemp("plain-runs")
    done: dict[Path, dict] = {}

    def get(session: Path) -> dict:
        if session not in done:
            done[session] = measure_run(session, out / session.name)
        return done[session]
    return get
