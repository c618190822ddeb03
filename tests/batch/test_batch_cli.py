"""``measure batch`` before any cluster starts: bad output folders, no sessions, the
progress bar only on a terminal, and ``import measure`` without Dask (fast)."""

from __future__ import annotations

import fcntl
import io
import os
import select
import struct
import subprocess
import sys
import termios

import pytest

from measure.batch.runner import Progress, expand_sessions, plan_outputs


def _batch(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "measure.cli", "batch", *map(str, args)],
                          capture_output=True, text=True, timeout=120, cwd=cwd)


def test_output_folder_through_a_file_is_one_line_and_exit_2(tmp_path, bad_session):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    for out, why in ((blocker / "batch", "part of the path is a file"),
                     (blocker, "exists and is not a folder")):
        proc = _batch(bad_session, "--out", out)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr == f"measure: --out {out}: {why}\n" if why.startswith("exists") \
            else proc.stderr == f"measure: --out {out}: cannot be made: {why}\n"
        assert proc.stdout == ""


def test_a_pattern_that_matches_nothing_is_one_line(tmp_path):
    proc = _batch(str(tmp_path / "none-*"), "--out", tmp_path / "out")
    assert proc.returncode == 2
    assert proc.stderr == f"measure: {tmp_path / 'none-*'}: no session folder matches\n"
    assert not (tmp_path / "out").exists()


def test_bad_workers(tmp_path, bad_session):
    proc = _batch(bad_session, "--out", tmp_path / "o", "--workers", "0")
    assert (proc.returncode, proc.stderr) == (2, "measure: --workers must be ≥ 1 (got 0)\n")


def test_unreachable_scheduler_is_one_line(tmp_path, bad_session, monkeypatch, capsys):
    from measure import cli
    from measure.batch import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    code = cli.main(["batch", str(bad_session), "--out", str(tmp_path / "o"),
                     "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("measure: --scheduler tcp://127.0.0.1:9: no Dask scheduler answered")
    assert err.count("\n") == 1


def test_globs_sorted_folders_only_and_names_made_unique(tmp_path):
    for d in ("b", "a", "c/x"):
        (tmp_path / d).mkdir(parents=True)
    (tmp_path / "README.md").write_text("")
    for d, name in (("a", "same"), ("b", "same")):
        (tmp_path / d / "session.toml").write_text(f'name = "{name}"\n')
    found = expand_sessions([str(tmp_path / "*"), tmp_path / "a", tmp_path / "missing"])
    assert found == [tmp_path / "a", tmp_path / "b", tmp_path / "c", tmp_path / "missing"]
    plan = plan_outputs(found, tmp_path / "out")
    assert [name for _, name, _ in plan] == ["same", "same-2", "c", "missing"]


def test_progress_bar_on_a_terminal_only():
    quiet = io.StringIO()
    bar = Progress(3, stream=quiet)
    bar.update(done=1, failed=1, running=1)
    bar.close()
    assert quiet.getvalue() == ""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    with os.fdopen(slave, "w") as tty:
        bar = Progress(3, stream=tty)
        bar.update(done=1, failed=1, running=1)
        bar.close()
    shown = b""
    while select.select([master], [], [], 0.2)[0]:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # the terminal's other end is closed: all read
            break
        if not chunk:
            break
        shown += chunk
    os.close(master)
    shown = shown.decode()
    assert "done 1 · failed 1 · running 1" in shown and "2/3" in shown


def test_import_measure_does_not_import_dask():
    code = ("import sys, measure, measure.batch, measure.batch.command; "
            "print(callable(measure.batch), 'distributed' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert out.split() == ["True", "False"]


@pytest.mark.parametrize("args", [["batch", "--help"]])
def test_help_is_quick_and_names_the_options(args):
    proc = subprocess.run([sys.executable, "-m", "measure.cli", *args], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0
    for opt in ("--out", "--workers", "--scheduler", "SESSION_OR_GLOB"):
        assert opt in proc.stdout
