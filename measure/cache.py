"""The stage cache: pickled stage results under ``OUT/.cache/``, keyed by content.

A stage's key is the content hashes of its input files, its settings, the results it
depends on and the code's version (a hash of the package's source), so an unchanged
re-run decodes nothing and a change to one input re-runs only the stages that read it.
"""

from __future__ import annotations

import contextlib
import hashlib
import pickle
from pathlib import Path

from measure import __version__
from measure.results import atomic_write_bytes

CACHE_DIR = ".cache"


def _code_version() -> str:
    """Hash of the package's source: any code change invalidates every cached stage."""
    h = hashlib.sha256(__version__.encode())
    root = Path(__file__).resolve().parent
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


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
        self._version = _code_version()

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
