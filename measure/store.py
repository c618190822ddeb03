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

    def _held(self, path: Path, channels: tuple[str, ...]):
        """The image decoded with at least these planes, or None (never decoded twice for a
        subset: the report's thumbnail takes the mapping stage's decode)."""
        want = set(channels)
        for (p, chs), img in self._decoded.items():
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


def is_raw(path: Path) -> bool:
    return path.suffix.lower() not in RASTER_SUFFIXES
