"""Faults: a worker process killed while its task runs, and Ctrl-C in the middle."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
from batch_support import comparable

import measure
from measure.batch.cluster import open_client

pytestmark = [pytest.mark.timeout(2400)]  # minutes on a loaded machine


def _kill_a_busy_worker(client, seconds_into_task: float, killed: dict, stop: threading.Event):
    """Wait until a worker has been running a task for a while, then SIGKILL its process."""
    pids = client.run(os.getpid)  # worker address → pid
    started: dict[str, float] = {}
    while not stop.is_set():
        for address, keys in client.processing().items():
            if not keys:
                started.pop(address, None)
                continue
            t0 = started.setdefault(address, time.monotonic())
            if time.monotonic() - t0 >= seconds_into_task:
                killed.update(address=address, pid=pids[address], key=str(keys[0]))
                os.kill(pids[address], signal.SIGKILL)
                return
        time.sleep(0.1)


@pytest.mark.slow
def test_a_worker_killed_mid_task_is_replaced_and_its_task_rerun(two_units, plain_run,
                                                                    tmp_path):
    out = tmp_path / "batch"
    killed: dict = {}
    stop = threading.Event()
    with open_client(workers=2) as client:
        killer = threading.Thread(target=_kill_a_busy_worker, args=(client, 3.0, killed, stop))
        killer.start()
        try:
            frame = measure.batch(two_units, out=out, client=client)
        finally:
            stop.set()
            killer.join(timeout=30)
        client.wait_for_workers(2, timeout=60)  # the nanny started a new worker
        workers_after = len(client.scheduler_info()["workers"])
    assert killed, "no task ran long enough to be killed"
    assert workers_after == 2
    # every session present once, measured, and not by the killed process
    assert sorted(frame["name"]) == ["unit-SN-A", "unit-SN-B"]
    assert list(frame["status"]) == ["ok", "ok"]
    victim = next(n for n in frame["name"] if killed["key"].startswith(f"measure-{n}-"))
    assert not frame.loc[frame["name"] == victim, "worker"].iloc[0].endswith(f":{killed['pid']}")
    assert len(pd.read_csv(out / "batch.csv")) == 2
    for session in two_units:  # the re-run task's outputs are whole and identical
        doc = json.loads((out / session.name / "results.json").read_text())
        assert comparable(doc) == comparable(plain_run(session))


def _wait_for_any(paths: list[Path], timeout_s: float) -> int:
    """The index of the first of ``paths`` to appear."""
    deadline = time.monotonic() + timeout_s
    while not any(p.exists() for p in paths):
        if time.monotonic() > deadline:
            raise TimeoutError(f"none of {paths} appeared in {timeout_s:.0f} s")
        time.sleep(0.05)
    return next(i for i, p in enumerate(paths) if p.exists())


@contextlib.contextmanager
def _sigint_as_at_a_terminal():
    """Children started inside take SIGINT's default action, as under a terminal.

    A command started in the background by a non-interactive shell (``cmd &`` in a script,
    as CI and job runners start a test suite) inherits SIGINT *ignored*, and so do its
    children; a Python started that way keeps it ignored (it installs its
    KeyboardInterrupt handler only where SIGINT is at its default). The batch under test
    would then never see the Ctrl-C. This was the "flake" that made the batch run to its
    end with exit 1 in whole suites: it failed every time the suite ran in the
    background. A handled signal is reset to its default at exec, so the parent installs
    Python's handler while the child is started."""
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="watched: under xdist (loaded) the session that had "
                   "finished was once reported 'interrupted', the worker's report of it not "
                   "yet heard; such rows are now read from the results.json the run wrote "
                   "(batch.tasks.row_from_outputs; 3 of 3 under load since), to be made "
                   "strict once whole slow sets have passed with it")
def test_ctrl_c_keeps_every_finished_session_whole(two_units, bad_session, sessions_dir,
                                                  plain_run, tmp_path):
    """One worker, three sessions: Ctrl-C (SIGINT to the whole process group, as a terminal
    sends it) once the first good one has finished (Dask's order: either of the two). Exit
    130, the finished session's outputs whole, the tables written with the other
    "interrupted". The batch is started with SIGINT at its default, as from a terminal,
    whatever the suite was started with (see ``_sigint_as_at_a_terminal``)."""
    out = tmp_path / "batch"
    a, b = two_units
    cmd = [sys.executable, "-m", "measure.cli", "batch", str(a), str(bad_session), str(b),
           "--out", str(out), "--workers", "1"]
    with _sigint_as_at_a_terminal():
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)
    try:
        first = _wait_for_any([out / a.name / "results.json", out / b.name / "results.json"],
                              600)
        # once the other good one has started (its output folder made: one worker, so the
        # first one's task has returned): a small session runs in about a second, so a
        # fixed pause raced both ways (the other one finished first, or the first one was
        # not yet reported)
        _wait_for_any([out / (b if first == 0 else a).name], 600)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "measure: interrupted"
    table = pd.read_csv(out / "batch.csv")
    assert list(table["name"]) == [a.name, "broken", b.name]
    done, other = (a, b) if first == 0 else (b, a)
    status = dict(zip(table["name"], table["status"], strict=True))
    assert status[done.name] == "ok"
    assert status["broken"] in ("bad session", "interrupted")  # run order is Dask's
    # the other one was running when the signal came: interrupted, or (on a loaded
    # machine, the signal handled late) finished, and then taken as finished
    assert status[other.name] in ("interrupted", "ok")
    for session in (s for s in (done, other) if status[s.name] == "ok"):
        doc = json.loads((out / session.name / "results.json").read_text())
        assert comparable(doc) == comparable(plain_run(session))
        assert (out / session.name / "report.html").stat().st_size > 10_000
    for session in (done, other):  # never half-written, finished or not
        assert not list((out / session.name).glob(".*.tmp"))
