"""The response stage on real brackets (../shared/real/brackets): self-consistency.

No true curve is known for a real camera, but one check needs none: linearised with the
recovered curve, frames i and i+1 must differ by their exposure ratio on pixels well
exposed (codes 10–90 %) in both. We measure the median log-ratio error of each pair.

Measured (benchmarks/bench_response.py prints them with OpenCV's beside):
- canon-5d2-exif (3 frames, 1/8, 1, 8 s): worst pair well under 1 % — asserted < 2 %.
- memorial (16 PNG frames, a black pedestal at code ~21, the four shortest nearly black):
  3.4 % (OpenCV's 5.6 %). It was 9 % until those four frames were timed against their
  neighbours: the shutter runs 6, 10, 11 and 17 % short at 1/128 … 1/1024 s, and left on
  the nominal series those frames alone made the worst pairs. The rest is spread over
  pairs timed by the joint fit (±2–3.4 %), at or above the check's own floor (below).
  Asserted < 4 % and better than OpenCV; the 2 % target stays xfail.
- canon-s3-exif (4 frames 6–10× apart, 15 s with the camera's own long-exposure
  processing): the camera moved between exposures (1, 9 and 2 px); registered
  (``align_frames``), the worst pair is 9.4 % (16 % unregistered; OpenCV's 27 % on the
  same registered frames, 40 % unregistered) — xfail with the reason, so a fix shows up
  as XPASS.

The check has a floor of its own: with the exact curve and times of a synthetic bracket it
reports up to 2–3 % (the pixels are chosen by the very codes whose noise it measures). The
variant that chooses them by a third frame (``selection="independent"``) reports ≤ 0.3 %
on the same 16-bit frames; on canon-s3 ours is 0.8 % there on the frames as given and
2.8 % registered (OpenCV's 19 % and 11 %; one pair only is measurable that way), on
Memorial 4.4 % (OpenCV's 5.1 %).
"""

from __future__ import annotations

import glob
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pytest

from measure.response import align_frames, pair_consistency, solve_response

pytestmark = pytest.mark.real

TARGET = 0.02  # worst pair median log-ratio error (issue 3)


def _exif_time_s(path) -> float:
    import exifread

    with open(path, "rb") as fh:
        tags = exifread.process_file(fh, details=False)
    v = tags["EXIF ExposureTime"].values[0]
    return float(v.num) / float(v.den)


def _load(real_dir: Path, name: str):
    d = real_dir / "brackets" / name
    if name == "memorial":
        files = sorted(glob.glob(str(d / "*.png")))
        times = [float(Fraction(x)) for x in (d / "shutter_times.txt").read_text().split()]
    else:
        files = sorted(glob.glob(str(d / "*.jpg")))
        times = [_exif_time_s(f) for f in files]
    if not files:
        pytest.skip(f"no frames in {d}")
    imgs = [cv2.imread(f, cv2.IMREAD_COLOR) for f in files]
    frames = {"green": [i[..., 1] for i in imgs]}
    return frames, times, [Path(f).name for f in files]


def _worst(real_dir, name):
    frames, times, names = _load(real_dir, name)
    curve = solve_response(frames, times, bits=8, names=names)
    lo, hi = curve.valid_range["green"]
    e = curve.exposure["green"][lo:hi + 1]
    assert np.all(np.diff(e) >= 0)
    # the check compares pixels across frames: on the frames as the solve registered them
    frames, shifts, _ = align_frames(frames, times, bits=8, names=names)
    assert shifts.tolist() == [list(s) for s in curve.frame_shifts_px]
    pc = pair_consistency(frames["green"], curve.exposures_refined_s, curve.linearize, bits=8)
    assert pc, "no pair of frames has pixels well exposed in both"
    return max(abs(err) for *_, err, _ in pc), curve


def _opencv_worst(green, times) -> float:
    """Worst pair of cv2.createCalibrateDebevec's curve on the same green frames."""
    imgs = [np.dstack([g] * 3) for g in green]
    lut = cv2.createCalibrateDebevec().process(imgs, np.asarray(times, np.float32))[:, 0, 1]
    pc = pair_consistency(green, times,
                          lambda z: np.interp(z, np.arange(256), lut.astype(np.float64)),
                          bits=8)
    return max(abs(e) for *_, e, _ in pc)


def test_canon_5d2_self_consistent(real_dir):
    worst, curve = _worst(real_dir, "canon-5d2-exif")
    assert worst < TARGET, worst
    assert len(curve.exposures_refined_s) == 3


@pytest.mark.xfail(reason="measured worst pair 3.4 % (1/16 s against 1/8 s; OpenCV's 5.6 %): "
                          "target < 2 % not met yet", strict=False)
def test_memorial_self_consistent(real_dir):
    worst, _ = _worst(real_dir, "memorial")
    assert worst < TARGET, worst


def test_memorial_short_frames_timed_and_better_than_opencv(real_dir):
    """The four near-black frames are timed against their neighbours (the shutter runs
    fast there), and the worst pair is under 4 % and below OpenCV's on the same frames."""
    worst, curve = _worst(real_dir, "memorial")
    timed = [n for n in curve.notes if n.startswith("timed against a neighbour")]
    assert timed and all(f in timed[0] for f in ("memorial0073", "memorial0076"))
    t = np.asarray(curve.exposures_refined_s) / np.asarray(curve.exposures_nominal_s)
    assert np.all(t[-4:] < 0.97)  # 1/128 … 1/1024 s run short (measured 6–17 %)
    frames, times, _ = _load(real_dir, "memorial")
    worst_cv = _opencv_worst(frames["green"], times)
    assert worst < 0.04 and worst < worst_cv, (worst, worst_cv)


@pytest.mark.xfail(reason="measured worst pair 9.4 % (2.5 s / 15 s; OpenCV's 27 % on the same "
                          "registered frames): target < 2 % not met", strict=False)
def test_canon_s3_self_consistent(real_dir):
    worst, _ = _worst(real_dir, "canon-s3-exif")
    assert worst < TARGET, worst


def test_canon_s3_camera_moved_and_is_registered(real_dir):
    """The camera moved between canon-s3's exposures (by 1, 9 and 2 px); registered, the
    worst pair drops (measured 16 % → 9.4 %) and stays below OpenCV's on the same frames."""
    worst, curve = _worst(real_dir, "canon-s3-exif")
    sh = np.asarray(curve.frame_shifts_px)
    assert np.abs(sh).max() >= 8 and any("moved between exposures" in n for n in curve.notes)
    frames, times, names = _load(real_dir, "canon-s3-exif")
    still = solve_response(frames, times, bits=8, names=names, align=False)
    pc = pair_consistency(frames["green"], still.exposures_refined_s, still.linearize, bits=8)
    worst_still = max(abs(e) for *_, e, _ in pc)
    reg, _, _ = align_frames(frames, times, bits=8, names=names)
    worst_cv = _opencv_worst(reg["green"], times)
    assert worst < 0.75 * worst_still and worst < worst_cv, (worst, worst_still, worst_cv)


def test_real_brackets_parse(real_dir):
    """Times from the text file (longest first, fractions) and from EXIF are read right."""
    _, t_mem, _ = _load(real_dir, "memorial")
    assert t_mem[0] == 32.0 and t_mem[-1] == pytest.approx(1 / 1024) and len(t_mem) == 16
    _, t_5d, _ = _load(real_dir, "canon-5d2-exif")
    assert t_5d == pytest.approx([1 / 8, 1.0, 8.0])


def test_canon_s3_independent_selection(real_dir):
    """Chosen by a third frame, canon-s3's measurable pair is consistent (measured 0.8 %)."""
    frames, times, names = _load(real_dir, "canon-s3-exif")
    curve = solve_response(frames, times, bits=8, names=names)
    pc = pair_consistency(frames["green"], curve.exposures_refined_s, curve.linearize, bits=8,
                          selection="independent")
    assert pc, "no pair measurable with a third frame"
    assert max(abs(e) for *_, e, _ in pc) < TARGET
