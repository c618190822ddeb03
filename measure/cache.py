"""The stage cache: pickled stage results under ``OUT/.cache/``, keyed by content.

A stage's key is the content hashes of its input files, its settings, the results it
depends on and the code's version (a hash of the package's source), so an unchanged
re-run decodes nothing and a change to one input re-runs only the stages that read it.

A whole run is keyed the same way (:func:`run_key`): when nothing it reads changed, the
``measure run`` command replays the outputs the last run wrote (:meth:`StageCache.replay`)
instead of unpickling every stage result, which would import pandas, SciPy and the
stages (≈ 1.5 s of a cached re-run on two cores) only to write the same files again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import pickle
from pathlib import Path

from measure import __version__
from measure.results import atomic_write_bytes

CACHE_DIR = ".cache"


#: where the code version's stat fingerprint → content hash memo lives
_VERSION_MEMO = "code-version.json"


def _source_files(root: Path) -> list[Path]:
    return sorted(root.rglob("*.py"))


def _code_version(memo_dir: Path | None = None) -> str:
    """Hash of the package's source: any code change invalidates every cached stage.

    Reading and hashing every source file costs ~50 ms on a busy machine; with
    ``memo_dir`` the hash is kept beside a fingerprint of the files' (name, size,
    mtime_ns, inode) and recomputed only when that fingerprint changes (as git's index
    does): a cached re-run then only stats the files.
    """
    root = Path(__file__).resolve().parent
    files = _source_files(root)
    stats = []
    for p in files:
        st = p.stat()
        stats.append((p.relative_to(root).as_posix(), st.st_size, st.st_mtime_ns, st.st_ino))
    finger = hashlib.sha256(repr((__version__, str(root), stats)).encode()).hexdigest()
    memo = memo_dir / _VERSION_MEMO if memo_dir is not None else None
    if memo is not None:
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            saved = json.loads(memo.read_text())
            if saved["fingerprint"] == finger:
                return str(saved["version"])
    h = hashlib.sha256(__version__.encode())
    for p in files:
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    version = h.hexdigest()[:16]
    if memo is not None:
        with contextlib.suppress(OSError):
            memo.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(memo, json.dumps({"fingerprint": finger,
                                                 "version": version}).encode())
    return version


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class StageCache:
    """Pickled stage results under ``OUT/.cache/``, keyed by content.

    A corrupt or unreadable entry is dropped and recomputed (with a note); ``enabled=False``
    (``--no-cache``) neither reads nor writes.
    """

    def __init__(self, folder: Path, *, enabled: bool):
        self.folder = folder
        self.enabled = enabled
        self.notes: list[str] = []
        self._version = _code_version(folder if enabled else None)

    def key(self, stage: str, *parts) -> str:
        text = repr((stage, self._version, parts))
        return hashlib.sha256(text.encode()).hexdigest()[:24]

    def _path(self, stage: str, key: str) -> Path:
        return self.folder / f"{stage}-{key}.pkl"

    def load(self, stage: str, key: str):
        """(True, value) on a hit, (False, None) otherwise."""
        if not self.enabled:
            return False, None
        p = self._path(stage, key)
        if not p.is_file():
            return False, None
        try:
            with open(p, "rb") as fh:
                return True, pickle.load(fh)
        except Exception as exc:
            self.notes.append(f"cache entry {p.name} was unreadable ({type(exc).__name__}); "
                              f"recomputed {stage}")
            with contextlib.suppress(OSError):
                p.unlink()
            return False, None

    def store(self, stage: str, key: str, value) -> None:
        if not self.enabled:
            return
        try:
            data = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            self.notes.append(f"{stage} result not cached ({type(exc).__name__})")
            return
        for old in self.folder.glob(f"{stage}-*.pkl"):
            if old.name != self._path(stage, key).name:
                with contextlib.suppress(OSError):
                    old.unlink()
        atomic_write_bytes(self._path(stage, key), data)

    # ---------------------------------------------------------------- whole-run replay
    def remember_run(self, key: str | None, out_dir: Path, results: dict,
                     names: tuple[str, ...], *, since: float) -> None:
        """Keep what a successful run wrote for :meth:`replay`: those of ``names`` in
        ``out_dir`` written at or after ``since`` (``time.time()`` at its start)."""
        if not self.enabled or key is None:
            return
        files = {}
        for name in names:
            p = out_dir / name
            with contextlib.suppress(OSError):
                if p.stat().st_mtime >= since - 1.0:
                    files[name] = p.read_bytes()
        self.store("run", key, {"results": results, "files": files})

    def replay(self, key: str | None, out_dir: Path) -> dict | None:
        """The last run's results document when ``key`` (see :func:`run_key`) is unchanged.

        Every output file it wrote is checked byte for byte and rewritten (atomically)
        where missing or different; the document comes back with every stage that ran
        or was cached marked ``cached`` (skips and their reasons as they were). None
        when there is nothing to replay.
        """
        if not self.enabled or key is None:
            return None
        hit, saved = self.load("run", key)
        if not hit or not isinstance(saved, dict) or "results" not in saved:
            return None
        for name, data in saved.get("files", {}).items():
            p = out_dir / name
            try:
                same = p.is_file() and p.stat().st_size == len(data) and p.read_bytes() == data
            except OSError:
                same = False
            if not same:
                atomic_write_bytes(p, data)
        results = dict(saved["results"])
        results["stages"] = {k: ("cached" if v in ("ran", "cached") else v)
                             for k, v in results.get("stages", {}).items()}
        return results


def run_key(cache: StageCache, session, options: dict, sha256) -> str | None:
    """The key of a whole run: the session as loaded (manifest, protocol, paths), the
    content of every file it names (every image of every kind, the manifest), the run's
    options and the code version.

    None (no replay) for a session that reuses another session's response or mapping:
    those results live outside the session, so only the stage cache can tell.
    """
    if session.reuse_response is not None or session.reuse_mapping is not None:
        return None
    named = []
    for f in dataclasses.fields(session):
        value = getattr(session, f.name)
        for item in value if isinstance(value, tuple) else (value,):
            for p in (item, getattr(item, "path", None), getattr(item, "image_path", None)):
                if isinstance(p, Path) and p.is_file():
                    named.append((f.name, p))
    # hashlib releases the GIL: on two threads the files hash in about half the time (the
    # most of a cached re-run after its imports)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        digests = list(pool.map(sha256, [p for _, p in named]))
    hashes = [(name, d) for (name, _), d in zip(named, digests, strict=True)]
    return cache.key("run", repr(session), repr(sorted(options.items())), hashes)
