"""Shared test fixtures: where the real photographs of ../shared/real are (or a skip)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# conftest files are plugins, not test modules: --doctest-modules must not import them as
# modules named "conftest" (several folders have one, and the names would collide)
collect_ignore_glob = ["conftest.py", "*/conftest.py"]

REPO = Path(__file__).resolve().parents[1]


def _shared_real() -> Path:
    env = os.environ.get("MEASURE_SHARED_REAL")
    return Path(env) if env else REPO.parent / "shared" / "real"


@pytest.fixture(scope="session")
def real_dir() -> Path:
    """The folder of real photographs; skips the test where it is absent (a clone elsewhere)."""
    d = _shared_real()
    if not (d / "README.md").is_file():
        pytest.skip(f"real photographs not found at {d} (set MEASURE_SHARED_REAL)")
    return d


def pytest_collection_modifyitems(config, items):
    """Slow statistical runs (interval coverage over many seeds) run only with ``-m slow``."""
    if any(word in (config.getoption("-m") or "") for word in ("slow", "grid")):
        return
    skip = pytest.mark.skip(reason="slow statistical run: select it with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
