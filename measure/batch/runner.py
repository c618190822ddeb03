"""The batch: sessions found, one Dask task each, rows collected, the outputs written.

Output folders: ``OUT/<session name>/`` for each session, exactly what ``measure run
SESSION --out OUT/<name>`` writes (its stage cache included, so a re-run of the batch
computes only new or changed sessions), and ``OUT/batch.csv``, ``OUT/batch.parquet``,
``OUT/batch.html``. Two sessions of one name get ``-2``, ``-3`` ... in the order given.
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
import shutil
import sys
import time
import tomllib
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from measure.errors import ManifestError, MeasureError

GLOB_CHARS = re.compile(r"[*?\[]")
BATCH_FILES = ("batch.csv", "batch.parquet", "batch.html")


class OutputError(MeasureError):
    """The batch's output folder cannot be made or written."""

    def __init__(self, path: Path, why: str):
        self.path = path
        super().__init__(f"--out {path}: {why}")


def expand_sessions(patterns: Iterable[str | os.PathLike]) -> list[Path]:
    """Session folders from paths and glob patterns (``"sessions/*"``), absolute, once each.

    A pattern's matches are sorted and only folders are kept; a plain path is kept as
    given, even when it does not exist (its row then says so). A pattern matching no
    folder is an error.
    """
    found: list[Path] = []
    for p in patterns:
        text = os.fspath(p)
        if GLOB_CHARS.search(text):
            hits = [Path(h) for h in sorted(glob.glob(text)) if Path(h).is_dir()]
            if not hits:
                raise ManifestError(f"{text}: no session folder matches")
            found += hits
        else:
            found.append(Path(text))
    if not found:
        raise ManifestError("no session given")
    return list(dict.fromkeys(p.expanduser().absolute() for p in found))


def _manifest_name(folder: Path) -> str:
    """The session's name as its manifest gives it (its folder's name where it cannot)."""
    with contextlib.suppress(OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        with open(folder / "session.toml", "rb") as fh:
            name = tomllib.load(fh).get("name")
        if (isinstance(name, str) and name.strip() and not re.search(r"[/\\\0]", name)
                and name not in (".", "..")):
            return name
    return folder.name or "session"


def plan_outputs(sessions: Sequence[Path], out: Path) -> list[tuple[Path, str, Path]]:
    """(session folder, name, output folder) for each session; names made unique."""
    seen: dict[str, int] = {}
    plan = []
    for folder in sessions:
        name = _manifest_name(folder)
        if name in BATCH_FILES:
            name = f"{name}-session"
        seen[name] = seen.get(name, 0) + 1
        unique = name if seen[name] == 1 else f"{name}-{seen[name]}"
        plan.append((folder, unique, out / unique))
    return plan


def prepare_out(out: str | os.PathLike) -> Path:
    """The output folder, made and checked writable; :class:`OutputError` otherwise."""
    path = Path(out).expanduser().absolute()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(path, "exists and is not a folder") from None
    except NotADirectoryError:
        raise OutputError(path, "cannot be made: part of the path is a file") from None
    except OSError as exc:
        raise OutputError(path, f"cannot be made ({exc.strerror or exc})") from None
    probe = path / f".write-test-{uuid.uuid4().hex[:8]}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OutputError(path, f"cannot be written ({exc.strerror or exc})") from None
    return path


class Progress:
    """A bar of sessions done / failed / running on a terminal; silent otherwise."""

    def __init__(self, total: int, *, stream=None, enabled: bool | None = None):
        stream = sys.stderr if stream is None else stream
        if enabled is None:
            enabled = bool(getattr(stream, "isatty", lambda: False)())
        self.bar = None
        if enabled:
            from tqdm import tqdm

            # a terminal that reports no width (some ptys) gets 80 columns, not an empty bar
            width = shutil.get_terminal_size((80, 24)).columns or 80
            # the counts before the bar, and no rate: a narrow line shortens the bar, never
            # the counts (tqdm cuts a line's end; a fast first update's rate ran to 17 chars)
            self.bar = tqdm(total=total, file=stream, unit="session", desc="batch",
                            ncols=min(width, 120), leave=True,
                            bar_format="{desc} {n_fmt}/{total_fmt}{postfix} |{bar}| "
                                       "{elapsed}<{remaining}")

    def update(self, *, done: int, failed: int, running: int) -> None:
        if self.bar is None:
            return
        self.bar.n = done + failed
        self.bar.set_postfix_str(f"done {done} · failed {failed} · running {running}",
                                 refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _stub_row(folder: Path, name: str, out_dir: Path, status: str, error: str) -> dict:
    from measure.batch.tasks import blank_row

    return blank_row(str(folder), str(out_dir), name=name, status=status, error=error)


def _running(client) -> int:
    with contextlib.suppress(Exception):
        return sum(len(v) for v in client.processing().values())
    return 0


def collect(client, plan, options: dict[str, Any], progress: Progress) -> list[dict]:
    """Submit one task per session and gather the rows, in ``plan``'s order.

    A task whose worker died is re-run by the scheduler on another worker; one that kills
    every worker it reaches (``KilledWorker``) becomes a "worker died" row. On
    ``KeyboardInterrupt`` the tasks not finished are cancelled, and their rows say
    "interrupted" (the exception is re-raised by the caller after the tables are written).
    """
    from distributed import wait

    from measure.batch.tasks import row_from_outputs, run_session

    since_s = time.time()
    futures = {}
    for i, (folder, name, out_dir) in enumerate(plan):
        fut = client.submit(run_session, str(folder), str(out_dir), name=name, options=options,
                            key=f"measure-{name}-{uuid.uuid4().hex[:8]}", pure=False)
        futures[fut] = i
    rows: list[dict | None] = [None] * len(plan)
    pending = set(futures)
    done = failed = 0
    try:
        while pending:
            try:
                finished, pending = wait(pending, timeout=1.0, return_when="FIRST_COMPLETED")
            except TimeoutError:
                finished = set()
            for fut in finished:
                i = futures[fut]
                rows[i] = _row_of(fut, plan[i])
                ok = rows[i]["status"] == "ok"
                done, failed = done + ok, failed + (not ok)
            if progress.bar is not None:
                progress.update(done=done, failed=failed, running=_running(client))
    except KeyboardInterrupt:
        for fut in [f for f in pending if f.status == "finished"]:  # done, not yet gathered
            rows[futures[fut]] = _row_of(fut, plan[futures[fut]])
        client.cancel([f for f in pending if rows[futures[f]] is None])
        for i, r in enumerate(rows):
            if r is None:  # finished where the client has not heard it yet, or interrupted
                folder, name, out_dir = plan[i]
                rows[i] = (row_from_outputs(str(folder), str(out_dir), name=name,
                                            since_s=since_s)
                           or _stub_row(*plan[i], "interrupted", "interrupted before it finished"))
        raise _Interrupted(rows) from None
    return rows


def _row_of(fut, planned) -> dict:
    folder, name, out_dir = planned
    if fut.status == "finished":
        return fut.result()
    exc = fut.exception()
    what = type(exc).__name__
    if what == "KilledWorker":
        return _stub_row(folder, name, out_dir, "worker died",
                         "every worker that ran it died (KilledWorker)")
    return _stub_row(folder, name, out_dir, "error",
                     f"internal error: {what}: {' '.join(str(exc).split())}")


class _Interrupted(KeyboardInterrupt):
    def __init__(self, rows):
        super().__init__()
        self.rows = rows
