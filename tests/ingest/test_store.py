"""The image store's memory: planes held only as asked; green_full made in bands."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from measure.store import ImageStore


@dataclass(frozen=True)
class _Shot:
    file: str
    path: Path
    exposure_s: float | None = 0.01


@pytest.fixture
def raw_shot(tmp_path):
    from measure import synth

    mosaic = np.random.default_rng(3).integers(100, 4000, size=(40, 60)).astype(np.uint16)
    p = tmp_path / "m.dng"
    synth.write_dng(p, mosaic, black_level=64, white_level=4095, exposure_s=0.01,
                    f_number=5.6, cfa="RGGB")
    return _Shot("m.dng", p)


def test_load_keeps_only_the_planes_asked_to_keep(raw_shot):
    store = ImageStore(workers=1)
    chans = ("green", "red", "blue", "green_full")
    (img,) = store.load([raw_shot], chans, label="mapping", keep=("green",))
    assert set(img.planes) == set(chans)          # the caller gets every plane it asked for
    (again,) = store.load([raw_shot], ("green",), label="report")
    assert set(again.planes) == {"green"}          # held: not decoded again ...
    assert again.planes["green"] is img.planes["green"]
    (red,) = store.load([raw_shot], ("green", "red"), label="report")
    assert red.planes["green"] is not img.planes["green"]   # ... red was not held: decoded
    assert np.array_equal(red.planes["red"].data, img.planes["red"].data)


def test_load_by_default_holds_what_it_decoded_and_keep_empty_holds_nothing(raw_shot):
    store = ImageStore(workers=1)
    (img,) = store.load([raw_shot], ("green", "red"), label="mapping")
    (sub,) = store.load([raw_shot], ("red",), label="report")
    assert sub is img
    none = ImageStore(workers=1)
    (a,) = none.load([raw_shot], ("green",), label="x", keep=())
    (b,) = none.load([raw_shot], ("green",), label="x")
    assert a is not b and none.sha256(raw_shot.path) == a.sha256


def _green_full_whole_frame(visible, sites, black, white):
    """The frame-at-once definition (numpy reflect padding) the banded one must equal."""
    (r1, c1, i1), (r2, c2, i2) = sites
    h, w = visible.shape
    gmask = np.zeros((h, w), dtype=bool)
    lin = np.zeros((h, w), dtype=np.float32)
    sat = np.zeros((h, w), dtype=np.float32)
    for r, c, i in ((r1, c1, i1), (r2, c2, i2)):
        gmask[r::2, c::2] = True
        codes = visible[r::2, c::2]
        lin[r::2, c::2] = (codes.astype(np.float32) - np.float32(black[i])) * np.float32(
            1.0 / (white[i] - black[i]))
        sat[r::2, c::2] = codes >= white[i]

    def nsum(a):
        p = np.pad(a, 1, mode="reflect")
        return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:]

    full = np.where(gmask, lin, np.float32(0.25) * nsum(lin)).astype(np.float32)
    return full, np.where(gmask, sat, nsum(sat)) > 0


@pytest.mark.parametrize("sites", [((0, 1, 1), (1, 0, 3)), ((0, 0, 1), (1, 1, 3))])
@pytest.mark.parametrize("shape", [(2, 2), (6, 4), (600, 34)])   # 600 rows: three bands
def test_green_full_in_bands_equals_the_whole_frame(sites, shape):
    from measure.ingest.decode import _green_full

    vis = np.random.default_rng(shape[0]).integers(0, 1100, shape).astype(np.uint16)
    black, white = np.full(4, 64.0), np.full(4, 1000.0)       # codes > 1000: saturated
    plane = _green_full(vis, list(sites), black, white)
    full, bad = _green_full_whole_frame(vis, sites, black, white)
    assert np.array_equal(plane.data, full)
    assert np.array_equal(plane.valid_mask(), ~bad)


def test_a_file_hashed_already_is_not_hashed_again_when_decoded(raw_shot, monkeypatch):
    from measure.ingest import decode

    store = ImageStore(workers=1)
    digest = store.sha256(raw_shot.path)
    calls = []
    real = decode.hashlib.sha256
    monkeypatch.setattr(decode.hashlib, "sha256", lambda *a: calls.append(1) or real(*a))
    img = store.read(raw_shot, ("green",))
    assert img.sha256 == digest and not calls
    fresh = decode.read_image(raw_shot.path, channels=("green",))
    assert fresh.sha256 == digest and calls          # without it: hashed while decoding
    assert np.array_equal(fresh.planes["green"].data, img.planes["green"].data)


# --------------------------------------------------------------------------- read-ahead


@pytest.fixture
def jpeg_shots(tmp_path):
    """Five small JPEG frames of different content, and one cut short (corrupt)."""
    import cv2

    rng = np.random.default_rng(5)
    shots = []
    for k in range(5):
        p = tmp_path / f"w{k}.jpg"
        cv2.imwrite(str(p), rng.integers(0, 255, size=(48, 64, 3)).astype(np.uint8))
        shots.append(_Shot(p.name, p))
    bad = tmp_path / "cut.jpg"
    bad.write_bytes(shots[0].path.read_bytes()[:200])
    return shots, _Shot(bad.name, bad)


def test_read_ahead_gives_each_picture_as_read_gives_it_in_any_order(jpeg_shots):
    shots, _ = jpeg_shots
    store = ImageStore(workers=1)
    ahead = store.read_ahead(shots, ("green",), budget_bytes=1 << 20)
    order = [2, 0, 4, 1, 3]
    got = {k: ahead.take(k) for k in order}
    ahead.close()
    for k, img in got.items():
        own = ImageStore(workers=1).read(shots[k], ("green",))
        if img is None:                      # not started when asked: the caller decodes
            img = store.read(shots[k], ("green",))
        assert img.file == shots[k].file
        assert np.array_equal(img.planes["green"].data, own.planes["green"].data)
    assert ahead.take(0) is None             # taken once; after that the caller decodes


def test_read_ahead_holds_at_most_its_budget_and_one_picture(jpeg_shots):
    shots, _ = jpeg_shots
    one = 48 * 64                            # a green plane's bytes (uint8, no mask)
    store = ImageStore(workers=1)
    ahead = store.read_ahead(shots, ("green",), budget_bytes=one)
    import time

    time.sleep(0.3)                          # the thread decodes up to its budget, then waits
    assert ahead._held_bytes <= 2 * one
    assert sum(1 for v in ahead._state.values() if isinstance(v, tuple)) <= 2
    imgs = [ahead.take(k) or store.read(s, ("green",)) for k, s in enumerate(shots)]
    assert [im.file for im in imgs] == [s.file for s in shots]
    ahead.close()
    assert ahead._held_bytes == 0


def test_a_picture_that_fails_to_decode_ahead_raises_its_error_when_taken(jpeg_shots):
    from measure.errors import ImageError

    shots, bad = jpeg_shots
    store = ImageStore(workers=1)
    with pytest.raises(ImageError) as own:
        ImageStore(workers=1).read(bad, ("green",))
    ahead = store.read_ahead([bad, *shots], ("green",), budget_bytes=1 << 20)
    ahead._thread.join(timeout=10)           # every picture decoded (or failed) ahead
    with pytest.raises(ImageError) as taken:
        ahead.take(0)
    assert str(taken.value) == str(own.value)
    assert ahead.take(1).file == shots[0].file
    ahead.close()


def test_a_closed_read_ahead_stops_and_drops_what_was_not_taken(jpeg_shots):
    shots, _ = jpeg_shots
    store = ImageStore(workers=1)
    ahead = store.read_ahead(shots, ("green",), budget_bytes=0)   # waits at once
    ahead.close()
    ahead._thread.join(timeout=10)
    assert not ahead._thread.is_alive()
    assert all(ahead.take(k) is None for k in range(len(shots)))
