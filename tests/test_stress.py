"""Numerical stress: degenerate images through the whole pipeline, exposure scales, dtypes.

Whatever comes in, the outcome is a clear one-line failure of the stage concerned or a
valid result: never a crash, and never a NaN or infinity in results.json.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from measure import pipeline
from measure.model import radius, radius_derivative, theta_from_radius
from measure.response import solve_response
from measure.results import find_non_finite

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data" / "nikon-8mm-f5.6"


@pytest.fixture(scope="module")
def sample_copy(tmp_path_factory) -> Path:
    if not (SAMPLE / "session.toml").is_file():
        pytest.skip("sample session missing")
    root = tmp_path_factory.mktemp("stress") / "s"
    shutil.copytree(SAMPLE, root)
    # keep the bracket, one mapping image and three walls: enough for every stage
    text = (root / "session.toml").read_text()
    head, *blocks = text.split("\n[[")
    keep, n_map, n_ill = [], 0, 0
    for b in blocks:
        if b.startswith("mapping]]"):
            n_map += 1
            if n_map > 1:
                continue
        if b.startswith("illumination]]"):
            n_ill += 1
            if n_ill > 3:
                continue
        keep.append(b)
    (root / "session.toml").write_text(head + "".join("\n[[" + b for b in keep))
    return root


def _with_image(src: Path, dst: Path, rel: str, value) -> Path:
    shutil.copytree(src, dst)
    img = cv2.imread(str(dst / rel), cv2.IMREAD_UNCHANGED)
    if value == "noise":
        new = np.random.default_rng(0).integers(0, 256, img.shape, dtype=np.uint8)
    else:
        new = np.full_like(img, value)
    assert cv2.imwrite(str(dst / rel), new)
    return dst


@pytest.mark.parametrize("value", [0, 255, 128, "noise"], ids=["dark", "saturated",
                                                              "constant", "noise"])
def test_degenerate_mapping_image_fails_clearly(sample_copy, tmp_path, value):
    sess = _with_image(sample_copy, tmp_path / "s", "mapping/m00.jpg", value)
    res = pipeline.run(sess, out=tmp_path / "out")
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert find_non_finite(doc) == []
    assert res.exit_code == 1
    assert res.stages["mapping"].startswith("failed: ")
    assert "mapping/m00.jpg" in res.stages["mapping"]
    assert "\n" not in res.error_line
    assert res.stages["illumination"].startswith("skipped")
    assert res.stages["response"] in ("ran", "cached")


@pytest.mark.parametrize("value", [0, 255], ids=["dark", "saturated"])
def test_degenerate_wall_images_fail_or_are_left_out(sample_copy, tmp_path, value):
    sess = tmp_path / "s"
    shutil.copytree(sample_copy, sess)
    for rel in ("illumination/w00.jpg", "illumination/w01.jpg", "illumination/w02.jpg"):
        img = cv2.imread(str(sess / rel), cv2.IMREAD_UNCHANGED)
        assert cv2.imwrite(str(sess / rel), np.full_like(img, value))
    res = pipeline.run(sess, out=tmp_path / "out")
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert find_non_finite(doc) == []
    assert res.stages["mapping"] in ("ran", "cached")
    assert res.stages["illumination"].startswith("failed: illumination")
    assert res.exit_code == 1


def _bracket(rng, exposures, shape=(60, 80)):
    E = np.exp(rng.uniform(np.log(0.02), np.log(40.0), shape))
    frames = []
    for t in exposures:
        x = np.clip(E * t / (exposures[0] * 8.0), 0, 1)
        frames.append(np.clip(np.round(255 * x ** (1 / 2.2) + rng.normal(0, 0.5, shape)),
                              0, 255).astype(np.uint8))
    return frames


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e3])
def test_response_is_invariant_to_the_exposure_scale(scale):
    """Exposure times from 1e-6 to 1e3 × a bracket give the same curve shape and ratios."""
    rng = np.random.default_rng(4)
    nominal = np.array([0.5, 0.25, 1 / 8, 1 / 15, 1 / 30, 1 / 60, 1 / 125, 1 / 250])
    frames = _bracket(rng, 2.0 ** -np.arange(1, 9))
    ref = solve_response({"green": frames}, list(nominal), bits=8)
    cur = solve_response({"green": frames}, list(nominal * scale), bits=8)
    r_ref = np.asarray(ref.exposures_refined_s) / ref.exposures_refined_s[0]
    r_cur = np.asarray(cur.exposures_refined_s) / cur.exposures_refined_s[0]
    np.testing.assert_allclose(r_cur, r_ref, rtol=1e-6)
    a, b = ref.exposure["green"], cur.exposure["green"]
    ok = np.isfinite(a) & np.isfinite(b)
    assert ok.sum() > 100
    np.testing.assert_allclose(b[ok] / b[ok][-1], a[ok] / a[ok][-1], rtol=1e-6)


@settings(max_examples=200, deadline=None)
@given(alpha=st.floats(-1.0, 1.2), theta=st.floats(0.0, np.radians(120.0)),
       f=st.floats(0.5, 5000.0))
def test_model_float32_agrees_with_float64(alpha, theta, f):
    if alpha > 0 and alpha * theta > np.pi / 2 * 0.999:
        return  # beyond the monotonic branch
    r64 = radius(theta, f, alpha)
    r32 = radius(np.float32(theta), np.float32(f), np.float32(alpha))
    assert np.isfinite(r64) and np.isfinite(r32)
    assert abs(r32 - r64) <= 1e-5 * max(1.0, abs(r64))
    d = radius_derivative(theta, f, alpha)
    assert np.isfinite(d) and d >= -1e-12
    back = theta_from_radius(r64, f, alpha)
    assert abs(back - theta) <= 1e-9 * max(1.0, theta) + 1e-9


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_model_at_alpha_to_zero_from_both_sides(sign):
    th = np.linspace(0, np.radians(120), 241)
    base = radius(th, 8.0, 0.0)
    for a in (1e-1, 1e-3, 1e-6, 1e-9, 1e-12, 0.0):
        r = radius(th, 8.0, sign * a)
        assert np.all(np.isfinite(r))
        # r = fθ(1 ∓ a²θ²/6 + …): the departure is second order in α
        np.testing.assert_allclose(r, base, rtol=max(a * a * 0.75, 1e-15), atol=0)
