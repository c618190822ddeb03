"""Batches on real Dask clusters: a LocalCluster of 2 worker processes, and a ``dask
scheduler`` with two ``dask worker`` processes started as subprocesses on 127.0.0.1.
Every session's results.json is compared with ``measure run``'s: identical numbers."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from batch_support import comparable

import measure
from measure.batch.cluster import open_client

RUN_FILES = {"results.json", "report.html", "edges.csv", "illumination.csv", ".cache"}


def _results(out: Path, name: str) -> dict:
    return json.loads((out / name / "results.json").read_text())


def test_local_cluster_matches_measure_run_and_a_rerun_reuses_every_cache(
        two_units, bad_session, plain_run, tmp_path):
    a, b = two_units
    out = tmp_path / "batch"
    paths = [a, b, bad_session, tmp_path / "no-such-session"]
    with open_client(workers=2) as client:
        assert len(client.scheduler_info()["workers"]) == 2
        first = measure.batch(paths, out=out, client=client)
        first_a = _results(out, "unit-SN-A")
        t0 = time.perf_counter()
        again = measure.batch(paths, out=out, client=client)
        rerun_s = time.perf_counter() - t0

    assert list(first["name"]) == ["unit-SN-A", "unit-SN-B", "broken", "no-such-session"]
    assert list(first["status"]) == ["ok", "ok", "bad session", "bad session"]
    assert list(first["serial"].iloc[:2]) == ["SN-A", "SN-B"]
    assert first["error"].iloc[2] == "session.toml: [camera] is missing (camera.pixel_pitch_mm " \
                                     "is required)"
    assert first["error"].iloc[3].endswith("no-such-session: session folder not found")
    # each session's folder is what `measure run` writes, and the numbers are identical
    assert {p.name for p in (out / "unit-SN-A").iterdir()} == RUN_FILES
    assert comparable(first_a) == comparable(plain_run(a))
    # the batch's own outputs
    table = pd.read_parquet(out / "batch.parquet")
    pd.testing.assert_frame_equal(table, again)
    assert len(pd.read_csv(out / "batch.csv")) == 4
    page = (out / "batch.html").read_text()
    assert "Failed sessions (2)" in page and "session folder not found" in page
    # the re-run computed nothing: every stage of every session came from its cache
    for name in ("unit-SN-A", "unit-SN-B"):
        stages = _results(out, name)["stages"]  # (ingest only hashes the files: always "ran")
        assert {stages[k] for k in ("mapping", "illumination", "report")} == {"cached"}, stages
    estimates = [c for c in first.columns if c.endswith(("_lo95", "_hi95")) or c == "alpha"]
    pd.testing.assert_frame_equal(first[estimates], again[estimates])
    assert rerun_s < 0.5 * first["task_time_s"].iloc[:2].sum()


@contextlib.contextmanager
def _dask_cluster(tmp: Path, n_workers: int = 2):
    """`dask scheduler` and `dask worker` processes on 127.0.0.1; always torn down."""
    dask = str(Path(sys.executable).with_name("dask"))
    sched_file = tmp / "scheduler.json"
    procs = []
    log = open(tmp / "dask.log", "w")  # noqa: SIM115 (closed below, after the processes)
    try:
        procs.append(subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(sched_file)], stdout=log, stderr=log, cwd=tmp,
            start_new_session=True))
        deadline = time.monotonic() + 60
        while not sched_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        for i in range(n_workers):
            procs.append(subprocess.Popen(
                [dask, "worker", address, "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}",
                 "--local-directory", str(tmp / f"w{i}")],
                stdout=log, stderr=log, cwd=tmp, start_new_session=True))
        from distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(n_workers, timeout=90)
        yield address
    finally:
        for p in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
        log.close()


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_dask_scheduler_and_two_workers_started_by_hand(two_units, plain_run, tmp_path):
    out = tmp_path / "batch"
    with _dask_cluster(tmp_path) as address:
        proc = subprocess.run(
            [sys.executable, "-m", "measure.cli", "batch", *map(str, two_units), "--out",
             str(out), "--scheduler", address], capture_output=True, text=True, timeout=900,
            cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # no terminal: no progress bar
    assert "batch of 2 sessions: 2 measured, 0 failed" in proc.stdout
    table = pd.read_csv(out / "batch.csv")
    assert sorted(table["unit"]) == ["SN-A", "SN-B"]
    for session in two_units:
        assert comparable(_results(out, session.name)) == comparable(plain_run(session))
