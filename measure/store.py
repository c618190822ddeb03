"""The image store: each image decoded once, in parallel, with only the planes asked for.

Raw detection is by file extension (``RASTER_SUFFIXES`` are not raw; anything else is
handed to LibRaw), so that a cached run decides without decoding anything.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from measure.cache import file_sha256
from measure.errors import ImageError

RASTER_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}


class ImageStore:
    """Decodes each image once, in parallel across the cores, only the planes asked for.

    :meth:`load` keeps what it decodes (the stages that read an image more than once, or
    whose images the report shows); :meth:`read` decodes one image and keeps nothing but
    its hash and notes, for a stage that streams its pictures (illumination). A file
    hashed already (:meth:`sha256`, every file when a run starts) is not hashed again when
    it is decoded.
    """

    def __init__(self, *, workers: int | None = None, progress=None,
                 f_number: float | None = None):
        self.f_number = f_number
        self.notes: list[str] = []
        self._decoded: dict[tuple[Path, tuple[str, ...]], Any] = {}
        self._hashes: dict[Path, str] = {}
        self._size: tuple[int, int, str] | None = None
        self.workers = workers or min(4, os.cpu_count() or 1)
        self.progress = progress
        self._lock = threading.Lock()

    @property
    def frame_size_px(self) -> tuple[int, int] | None:
        """(width, height) of the session's images, once any has been decoded (they all
        have one size: :meth:`_check_size`), else None."""
        return None if self._size is None else self._size[:2]

    def sha256(self, path: Path) -> str:
        if path not in self._hashes:
            self._hashes[path] = file_sha256(path)
        return self._hashes[path]

    def load(self, shots: Sequence, channels: tuple[str, ...], *, label: str,
             keep: tuple[str, ...] | None = None) -> list:
        """The images of ``shots`` with (at least) the planes ``channels``, each decoded once.

        ``keep``: the planes held for later calls (default: all of ``channels``); the images
        returned have every plane asked for, but a plane only this caller reads (a mapping
        picture's colours and ``green_full`` at 24 MP: 0.17 GB an image) is released with
        them. ``keep=()`` holds nothing but the hashes.
        """
        from measure.ingest import decode as ingest

        out = {s.path: self._held(s.path, channels) for s in shots}
        todo = [s for s in shots if out[s.path] is None]

        def one(s):
            return ingest.read_image(s.path, name=s.file, channels=channels,
                                     exposure_s=s.exposure_s, f_number=self.f_number,
                                     sha256=self._hashes.get(s.path))

        if todo:
            bar = self.progress(total=len(todo), desc=f"decode {label}") if self.progress else None
            with ThreadPoolExecutor(max_workers=self.workers) as pool:
                for s, img in zip(todo, pool.map(one, todo), strict=False):
                    out[s.path] = img
                    self._hold(s.path, img, channels if keep is None else keep)
                    self.notes.extend(n for n in (getattr(img, "notes", ()) or ())
                                      if n not in self.notes)
                    self._hashes.setdefault(s.path, img.sha256)
                    self._check_size(img)
                    if bar is not None:
                        bar.update(1)
            if bar is not None:
                bar.close()
        return [out[s.path] for s in shots]

    def _hold(self, path: Path, img, keep: tuple[str, ...]) -> None:
        """Hold ``img`` (of the shot's ``path``) with the planes ``keep`` only (nothing when
        ``keep`` is empty)."""
        keep = tuple(ch for ch in keep if ch in img.planes)
        if not keep:
            return
        if len(keep) < len(img.planes):
            img = dataclasses.replace(img, planes={ch: img.planes[ch] for ch in keep})
        with self._lock:
            self._decoded[(path, keep)] = img

    def read(self, shot, channels: tuple[str, ...]):
        """Decode one image with these planes, not kept (thread-safe; an image already held
        with them is returned as held)."""
        from measure.ingest import decode as ingest

        img = self._held(shot.path, channels)
        if img is not None:
            return img
        img = ingest.read_image(shot.path, name=shot.file, channels=channels,
                                exposure_s=shot.exposure_s, f_number=self.f_number,
                                sha256=self._hashes.get(shot.path))
        with self._lock:
            self.notes.extend(n for n in (getattr(img, "notes", ()) or ())
                              if n not in self.notes)
            self._hashes.setdefault(shot.path, img.sha256)
            self._check_size(img)
        return img

    def read_ahead(self, shots: Sequence, channels: tuple[str, ...], *,
                   budget_bytes: int) -> ReadAhead:
        """Start decoding ``shots`` (with these planes, not kept) in order on one
        background thread, at most ``budget_bytes`` of them held until taken
        (:class:`ReadAhead`)."""
        return ReadAhead(self, shots, channels, budget_bytes=budget_bytes)

    def _held(self, path: Path, channels: tuple[str, ...]):
        """The image decoded with at least these planes, or None (never decoded twice for a
        subset: the report's thumbnail takes the mapping stage's decode)."""
        want = set(channels)
        with self._lock:        # a read-ahead thread may look while a load holds an image
            decoded = list(self._decoded.items())
        for (p, chs), img in decoded:
            if p == path and want <= set(chs):
                return img
        return None

    def _check_size(self, img) -> None:
        size = (img.width_px, img.height_px)
        if self._size is None:
            self._size = (*size, img.file)
        elif size != self._size[:2]:
            raise ImageError(f"{img.file}: {size[0]}×{size[1]} px, but {self._size[2]} is "
                             f"{self._size[0]}×{self._size[1]} px (every image of a session "
                             "must have the same size)")


def _nbytes(img) -> int:
    """The bytes of an image's planes (data and masks)."""
    planes = getattr(img, "planes", {}) or {}
    return sum(getattr(p.data, "nbytes", 0) + getattr(p.valid, "nbytes", 0)
               for p in {id(p): p for p in planes.values()}.values())


class ReadAhead:
    """Decodes a stage's pictures ahead of it, in order, on one background thread.

    A stage that streams its pictures (the illumination: each decoded, binned and
    released) waits for each decode in turn. Started while an earlier stage keeps a core
    idle (the mapping's sampler runs on one thread, and its edge fits hold the GIL part of
    the time), the decodes (which release the GIL) are done by the time the stage asks.
    At most ``budget_bytes`` of decoded pictures are held (and one more picture): the
    thread waits while that much is waiting to be taken, so the memory stays bounded
    whatever the frame size.

    :meth:`take` gives picture k: as decoded here (waiting if its decode is under way),
    or None when no decode of it was started (the caller decodes it then, so two threads
    can consume in parallel); a decode that failed raises its error there, as the caller's
    own decode would have. :meth:`close` stops the thread and drops what was not taken.
    """

    def __init__(self, store: ImageStore, shots: Sequence, channels: tuple[str, ...], *,
                 budget_bytes: int):
        self._store, self._shots, self._channels = store, list(shots), tuple(channels)
        self._budget = int(budget_bytes)
        self._state: dict[int, Any] = {}   # k → "decoding" | "taken" | (img, nbytes, error)
        self._held_bytes = 0
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="measure-read-ahead",
                                        daemon=True)
        self._thread.start()

    def _claim(self) -> int | None:
        """The next picture nobody has claimed, once the budget allows (None: stop)."""
        with self._cond:
            while not self._closed and self._held_bytes >= self._budget:
                self._cond.wait()
            k = next((i for i in range(len(self._shots)) if i not in self._state), None)
            if self._closed or k is None:
                return None
            self._state[k] = "decoding"
            return k

    def _run(self) -> None:
        while (k := self._claim()) is not None:
            try:
                img, err = self._store.read(self._shots[k], self._channels), None
            except Exception as exc:  # raised again by take(), as the caller's decode would
                img, err = None, exc
            with self._cond:
                if self._closed:
                    return
                n = _nbytes(img) if img is not None else 0
                self._state[k] = (img, n, err)
                self._held_bytes += n
                self._cond.notify_all()

    def take(self, k: int):
        """Picture k as decoded ahead (its decode's error raised), or None: decode it."""
        with self._cond:
            if k not in self._state:
                self._state[k] = "taken"
                return None
            while self._state[k] == "decoding":
                self._cond.wait()
            entry, self._state[k] = self._state[k], "taken"
            if entry == "taken":
                return None
            img, n, err = entry
            self._held_bytes -= n
            self._cond.notify_all()
        if err is not None:
            raise err
        return img

    def close(self) -> None:
        """Stop decoding ahead; drop the pictures not taken."""
        with self._cond:
            self._closed = True
            self._state = {k: "taken" for k in self._state}
            self._held_bytes = 0
            self._cond.notify_all()


def is_raw(path: Path) -> bool:
    return path.suffix.lower() not in RASTER_SUFFIXES
