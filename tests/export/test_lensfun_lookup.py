"""lensfun's camera lookup: in a child process (off the run's GIL) or here, the same answer."""

from __future__ import annotations

import pytest

pytest.importorskip("lensfunpy")

from measure.export import lensfun


@pytest.mark.parametrize("model", ["Nikon D1", "Canon EOS 5D Mark II", "iPhone XS",
                                   "no such camera 123"])  # lensfun finds the first two
def test_background_lookup_answers_as_the_database_here(model):
    lensfun.known_camera.cache_clear()
    lensfun.look_up_in_background(model)
    assert model in lensfun._pending
    child = lensfun.known_camera(model)
    assert model not in lensfun._pending
    lensfun.known_camera.cache_clear()
    here = lensfun.known_camera(model)  # no child started: the database in this process
    assert child == here
    if model in ("Nikon D1", "Canon EOS 5D Mark II"):
        assert here is not None and here.mount and here.crop_factor > 0
    if model.startswith("no such"):
        assert here is None


def test_a_failed_child_falls_back_to_the_database_here(monkeypatch):
    lensfun.known_camera.cache_clear()
    monkeypatch.setattr(lensfun, "_LOOKUP", "raise SystemExit(3)")
    lensfun.look_up_in_background("Nikon D1")
    cam = lensfun.known_camera("Nikon D1")
    assert cam is not None and cam.model == "Nikon D1"
    lensfun.known_camera.cache_clear()
