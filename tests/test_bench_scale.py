"""`measure bench --scale`: the process tree's memory, the exponent, reused renders."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from measure import bench

# a child that holds 150 MB and forks a grandchild that holds 100 MB more, both for a while
_TREE = """
import os, time
a = bytearray(150 << 20)
for i in range(0, len(a), 4096): a[i] = 1
if os.fork() == 0:
    b = bytearray(100 << 20)
    for i in range(0, len(b), 4096): b[i] = 1
    time.sleep(1.5); os._exit(0)
time.sleep(1.5); os.wait()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_tree_memory_counts_the_forked_children():
    # a child already running when the block begins (as another test's figure worker may
    # be, in the whole suite) is not the measured run's
    older = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(3)"])
    try:
        with bench.TreeMemory(interval_s=0.05) as mem:
            subprocess.run([sys.executable, "-c", _TREE], check=True)
    finally:
        older.kill()
        older.wait()
    assert mem.processes == 2
    # the grandchild's own 100 MB count once; the 150 MB it shares with its parent once
    # in PSS (split between them) and twice in RSS
    assert 250 <= mem.peak_pss_mb < 400
    assert mem.peak_rss_mb >= mem.peak_pss_mb + 100


def test_time_exponent_of_a_power_law_and_failed_runs_left_out():
    rows = [{"mp": m, "time_s": 3.0 * m ** 1.2, "returncode": 0} for m in (2.7, 6, 12, 24)]
    assert bench.time_exponent(rows) == pytest.approx(1.2)
    rows.append({"mp": 48.0, "time_s": 1.0, "returncode": 1})
    assert bench.time_exponent(rows) == pytest.approx(1.2)
    assert bench.time_exponent(rows[:1]) != bench.time_exponent(rows[:1])  # NaN


def test_a_rendered_session_is_reused_only_when_it_matches(tmp_path):
    sdir = tmp_path / "s"
    sdir.mkdir()
    doc = {"seed": 0, "images": [{}] * 20, "camera": {"width_px": 6048, "height_px": 4024}}
    (sdir / "truth.json").write_text(json.dumps(doc))
    assert bench._rendered(sdir, 6048, 4024, images=20, seed=0)
    assert not bench._rendered(sdir, 6048, 4024, images=8, seed=0)
    assert not bench._rendered(sdir, 6048, 4024, images=20, seed=1)
    assert not bench._rendered(sdir, 3000, 2000, images=20, seed=0)
    assert not bench._rendered(tmp_path / "none", 6048, 4024, images=20, seed=0)
