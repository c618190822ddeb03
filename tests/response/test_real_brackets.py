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

Fairness (issue 19). Every comparison with OpenCV gives it the *same times* ours is graded
on (it is calibrated with them too), and nothing is graded only on times ours fitted:
- on the nominal times, for both (Memorial: ours 9.3 %, OpenCV 5.6 %: ours is worse once
  its timing of the four fast frames is taken away; xfail strict, a finding);
- on our refined times, for both (Memorial 3.4 % against OpenCV's 6.1 %; canon-s3 9.4 %
  against 12.0 %);
- time-free: the curve's *shape*, the spread across code levels of a pair's per-level
  median log-ratio (the pair's exposure ratio, whatever the times, cancels). Median over
  pairs, ours / OpenCV: Memorial 6.0 / 11.1 %, canon-s3 and canon-5d2 lower for ours too
  (1.4 / 3.5 % on canon-5d2); the worst Memorial pair (1/4 s against 1/8 s) is ours
  20.5 % against OpenCV's 13.8 % (xfail strict, a finding for the response stage).
canon-s3's third-frame check runs on the registered frames (ours 2.8 %, OpenCV 11 %).

The check has a floor of its own: with the exact curve and times of a synthetic bracket it
reports up to 2–3 % (the pixels are chosen by the very codes whose noise it measures). The
variant that chooses them by a third frame (``selection="independent"``) reports ≤ 0.3 %
on the same 16-bit frames; on canon-s3 ours is 0.8 % there on the frames as given and
2.8 % registered (OpenCV's 19 % and 11 %; one pair only is measurable that way), on
Memorial 4.4 % (OpenCV's 5.1 %).
"""

from __future__ import annotations

import glob
import itertools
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


def _opencv_linearize(green, times):
    """cv2.createCalibrateDebevec's curve from the green frames and these times."""
    imgs = [np.dstack([g] * 3) for g in green]
    lut = cv2.createCalibrateDebevec().process(imgs, np.asarray(times, np.float32))[:, 0, 1]
    return lambda z: np.interp(z, np.arange(256), lut.astype(np.float64))


def _opencv_worst(green, times, *, selection: str = "pair") -> float:
    """Worst pair of OpenCV's curve, calibrated with and graded on the same ``times``."""
    pc = pair_consistency(green, times, _opencv_linearize(green, times), bits=8,
                          selection=selection)
    return max(abs(e) for *_, e, _ in pc)


def shape_consistency(frames, times, linearize, *, bits: int = 8, levels: int = 6,
                      lo_frac: float = 0.1, hi_frac: float = 0.9, min_pixels: int = 100):
    """Per consecutive pair, the spread of the median log-ratio across code levels.

    Pixels well exposed in both frames are split into ``levels`` equal-count groups by
    their code in the shorter frame; with the right curve every group's median
    ln(E_long / E_short) is the same exposure ratio. The spread (max − min, as a relative
    error) measures the curve's shape alone: the ratio itself, and so any time, cancels.
    """
    t = np.asarray(times, float)
    order = np.argsort(t, kind="stable")
    zmax = 2 ** bits - 1
    out = []
    for a, b in itertools.pairwise(order):
        za, zb = np.asarray(frames[a]), np.asarray(frames[b])
        ok = ((za >= lo_frac * zmax) & (za <= hi_frac * zmax)
              & (zb >= lo_frac * zmax) & (zb <= hi_frac * zmax))
        ea, eb = (np.asarray(linearize(z[ok]), float) for z in (za, zb))
        good = np.isfinite(ea) & np.isfinite(eb) & (ea > 0) & (eb > 0)
        if t[b] / t[a] < 1.05 or good.sum() < min_pixels * levels:
            continue
        ratio, code = np.log(eb[good] / ea[good]), za[ok][good]
        cuts = np.quantile(code, np.linspace(0, 1, levels + 1))
        med = [np.median(ratio[(code >= c0) & (code <= c1)])
               for c0, c1 in itertools.pairwise(cuts)]
        out.append((int(a), int(b), float(np.expm1(max(med) - min(med)))))
    return out


def test_canon_5d2_self_consistent(real_dir):
    worst, curve = _worst(real_dir, "canon-5d2-exif")
    assert worst < TARGET, worst
    assert len(curve.exposures_refined_s) == 3


@pytest.mark.xfail(reason="measured worst pair 3.4 % (1/16 s against 1/8 s; OpenCV's 6.1 % on "
                          "the same times): target < 2 % not met yet", strict=True)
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
    frames, _, _ = _load(real_dir, "memorial")
    worst_cv = _opencv_worst(frames["green"], curve.exposures_refined_s)  # the same times
    assert worst < 0.04 and worst < worst_cv, (worst, worst_cv)   # measured 3.4 %, 6.1 %


@pytest.mark.xfail(reason="measured on the nominal times, for both: ours 9.3 %, OpenCV 5.6 % "
                          "(ours times the four fast frames; without it, it is worse)",
                   strict=True)
def test_memorial_on_nominal_times_better_than_opencv(real_dir):
    frames, times, names = _load(real_dir, "memorial")
    curve = solve_response(frames, times, bits=8, names=names)
    pc = pair_consistency(frames["green"], times, curve.linearize, bits=8)
    worst = max(abs(e) for *_, e, _ in pc)
    assert worst < _opencv_worst(frames["green"], times), worst


_WORST_SHAPE_XFAIL = pytest.mark.xfail(
    reason="Memorial's worst pair (1/4 s against 1/8 s): ours 20.5 %, OpenCV's 13.8 %",
    strict=True)


@pytest.mark.parametrize("name, worst_too", [
    ("canon-5d2-exif", True), ("canon-s3-exif", True), ("memorial", False),
    pytest.param("memorial", True, marks=_WORST_SHAPE_XFAIL, id="memorial-worst")])
def test_curve_shape_better_than_opencv(real_dir, name, worst_too):
    """Time-free: the median (and worst) pair's shape error below OpenCV's, both from the
    same frames (registered where the camera moved) and OpenCV given the nominal times."""
    frames, times, names = _load(real_dir, name)
    curve = solve_response(frames, times, bits=8, names=names)
    reg, _, _ = align_frames(frames, times, bits=8, names=names)
    green = reg["green"]
    ours = [e for *_, e in shape_consistency(green, times, curve.linearize)]
    cv = [e for *_, e in shape_consistency(green, times, _opencv_linearize(green, times))]
    assert ours and len(ours) == len(cv)
    assert np.median(ours) < np.median(cv), (np.median(ours), np.median(cv))
    if worst_too:
        assert max(ours) < max(cv), (max(ours), max(cv))


@pytest.mark.xfail(reason="measured worst pair 9.4 % (2.5 s / 15 s; OpenCV's 12.0 % on the same "
                          "registered frames and times): target < 2 % not met", strict=True)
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
    worst_cv = _opencv_worst(reg["green"], curve.exposures_refined_s)   # the same times
    assert worst < 0.75 * worst_still and worst < worst_cv, (worst, worst_still, worst_cv)


def test_real_brackets_parse(real_dir):
    """Times from the text file (longest first, fractions) and from EXIF are read right."""
    _, t_mem, _ = _load(real_dir, "memorial")
    assert t_mem[0] == 32.0 and t_mem[-1] == pytest.approx(1 / 1024) and len(t_mem) == 16
    _, t_5d, _ = _load(real_dir, "canon-5d2-exif")
    assert t_5d == pytest.approx([1 / 8, 1.0, 8.0])


def _s3_independent(real_dir):
    """canon-s3 chosen by a third frame, on the registered frames: (ours, OpenCV's), both
    graded on (and OpenCV calibrated with) our refined times."""
    frames, times, names = _load(real_dir, "canon-s3-exif")
    curve = solve_response(frames, times, bits=8, names=names)
    reg, _, _ = align_frames(frames, times, bits=8, names=names)
    pc = pair_consistency(reg["green"], curve.exposures_refined_s, curve.linearize, bits=8,
                          selection="independent")
    assert pc, "no pair measurable with a third frame"
    worst_cv = _opencv_worst(reg["green"], curve.exposures_refined_s, selection="independent")
    return max(abs(e) for *_, e, _ in pc), worst_cv


def test_canon_s3_independent_selection(real_dir):
    """Chosen by a third frame on the registered frames: measured 2.8 % (OpenCV's 11 %)."""
    worst, worst_cv = _s3_independent(real_dir)
    assert worst < 0.04 and worst < worst_cv, (worst, worst_cv)


@pytest.mark.xfail(reason="measured 2.8 % on the registered frames (0.8 % unregistered): "
                          "target < 2 % not met", strict=True)
def test_canon_s3_independent_selection_target(real_dir):
    worst, _ = _s3_independent(real_dir)
    assert worst < TARGET, worst
