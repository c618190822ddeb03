"""Benchmark: the response stage against OpenCV's Debevec calibration (issue 3).

Prints, side by side, on the same synthetic brackets (8 frames, 2000×1312, nominal speeds
1/2 … 1/250 s given, true speeds exact powers of two):

- the rms and worst relative linearization error over codes 5–95 % of the range (the
  curve's scale removed), green channel, and the time (wall and CPU, one thread);
- red and blue's rms error too (the three-channel solves and OpenCV), over codes 5–95 %
  within each channel's valid range (blue never reaches the top codes in these scenes);
- 8-bit JPEG frames (sRGB-like response with a shoulder, q95) and 16-bit film-scan frames
  (S-curve; OpenCV cannot take 16-bit);

and, on the real brackets of ../shared/real/brackets (no truth known), the self-consistency:
linearised, frames i and i+1 must differ by their exposure ratio on pixels well exposed
(codes 10–90 %) in both; the worst pair's median log-ratio error, ours (refined times) and
OpenCV's (the times it was given), on the frames registered as the solve registers them
(``align_frames``: the camera may move between exposures; OpenCV gets the same
frames). The check's own floor is printed too: the same check with
the exact curve and times on the synthetic brackets (it is not zero: choosing pixels by the
codes compared selects on their noise), and the variant that chooses them by a third frame.

``--sample-sweep`` shows what the stratified pixel sample costs and buys (issue 14: the
curve does not need every pixel of every frame): the same brackets solved with 1 250 …
80 000 sampled pixels (the default is 10 000 for 8-bit, 12 000 for 16-bit), the
linearisation error and the CPU time of each.

Run:  /work/venv/bin/python benchmarks/bench_response.py [--seeds 0 1] [--no-real]
      [--sample-sweep]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the target says
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import glob
import time
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from measure.errors import ResponseError
from measure.response import METHODS, align_frames, pair_consistency, solve_response
from measure.response.synthetic import linearization_error, make_bracket

REAL = Path(os.environ.get("MEASURE_SHARED_REAL",
                           Path(__file__).resolve().parents[2] / "shared" / "real"))
cv2.setNumThreads(1)


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def channel_rms(exposure, truth, codes, bits, valid_range=None) -> float:
    """Relative rms linearisation error of one channel over codes 5–95 % of the range and
    inside ``valid_range`` (lo, hi) codes where given (NaN outside a channel's range)."""
    zmax = 2 ** bits - 1
    lo, hi = valid_range if valid_range is not None else (0, zmax)
    rms, _ = linearization_error(exposure, truth, codes, bits=bits,
                                 lo_frac=max(0.05, lo / zmax), hi_frac=min(0.95, hi / zmax))
    return rms


def _red_blue(curve, truth, bits) -> tuple[float, float]:
    """(red, blue) rms error of a three-channel curve (NaN where not solved)."""
    return tuple(channel_rms(curve.exposure[ch], truth, curve.codes, bits,
                             curve.valid_range[ch]) if ch in curve.exposure else float("nan")
                 for ch in ("red", "blue"))


def synthetic(seeds):
    print("== synthetic brackets: 8 frames 2000x1312, nominal 1/2..1/250 s, true 2^-1..2^-8 s")
    print("   rms/worst: green; red/blue rms: codes 5-95 % within each channel's valid range")
    print(f"{'bits':>4} {'seed':>4} {'method':<22} {'rms %':>7} {'worst %':>8} "
          f"{'red %':>6} {'blue %':>6} {'wall s':>7} {'cpu s':>6}  refined 1/t")
    rows = {}
    for bits in (8, 16):
        for seed in seeds:
            br = make_bracket(shape=(1312, 2000), bits=bits, seed=seed)
            truth = br.true_exposure(np.arange(2 ** bits))
            for m in METHODS:
                for label, chans in ((m + " (green)", ["green"]), (m + " (3 ch)", None)):
                    curve, wall, cpu = _timed(lambda m=m, chans=chans, br=br, bits=bits:
                                              solve_response(br.frames, br.exposures_nominal_s,
                                                             bits=bits, method=m,
                                                             channels=chans))
                    rms, worst = linearization_error(curve.exposure["green"], truth,
                                                     curve.codes, bits=bits)
                    red, blue = _red_blue(curve, truth, bits)
                    rows.setdefault((bits, label), []).append((rms, worst, wall, cpu, red, blue))
                    inv = " ".join(f"{1 / t:.4g}" for t in curve.exposures_refined_s)
                    print(f"{bits:>4} {seed:>4} {label:<22} {100 * rms:7.3f} {100 * worst:8.3f} "
                          f"{100 * red:6.3f} {100 * blue:6.3f} {wall:7.3f} {cpu:6.3f}  {inv}")
            if bits == 8:
                t = np.asarray(br.exposures_nominal_s, dtype=np.float32)
                imgs = br.bgr8()
                resp, wall, cpu = _timed(lambda imgs=imgs, t=t:
                                         cv2.createCalibrateDebevec().process(imgs, t))
                rms, worst = linearization_error(resp[:, 0, 1].astype(np.float64), truth,
                                                 np.arange(256), bits=8)
                ranges = _ranges(br)
                red, blue = (channel_rms(resp[:, 0, k].astype(np.float64), truth,
                                         np.arange(256), 8, ranges[ch])
                             for k, ch in ((2, "red"), (0, "blue")))
                rows.setdefault((bits, "opencv Debevec"), []).append(
                    (rms, worst, wall, cpu, red, blue))
                print(f"{bits:>4} {seed:>4} {'opencv Debevec':<22} {100 * rms:7.3f} "
                      f"{100 * worst:8.3f} {100 * red:6.3f} {100 * blue:6.3f} {wall:7.3f} "
                      f"{cpu:6.3f}  (nominal times)")
            else:
                print(f"{bits:>4} {seed:>4} {'opencv Debevec':<22}     n/a  (8-bit input only)")
    print("-- mean over seeds")
    for (bits, label), v in rows.items():
        a = np.asarray(v)
        print(f"{bits:>4} {'':>4} {label:<22} {100 * a[:, 0].mean():7.3f} "
              f"{100 * a[:, 1].mean():8.3f} {100 * a[:, 4].mean():6.3f} "
              f"{100 * a[:, 5].mean():6.3f} {a[:, 2].mean():7.3f} {a[:, 3].mean():6.3f}")
    ours = np.mean([r[0] for r in rows[(8, "debevec1997 (green)")]])
    ocv = np.mean([r[0] for r in rows[(8, "opencv Debevec")]])
    o16 = np.mean([r[0] for r in rows[(16, "debevec1997 (green)")]])
    cpu = np.mean([r[3] for r in rows[(8, "debevec1997 (green)")]])
    print("-- the self-consistency check's own floor: the EXACT curve and times, same frames")
    print(f"{'bits':>4} {'seed':>4} {'selection':<12} {'worst %':>8}  per pair %")
    for bits in (8, 16):
        for seed in seeds:
            br = make_bracket(shape=(1312, 2000), bits=bits, seed=seed)
            te = br.true_exposure(np.arange(2 ** bits)).astype(np.float64)
            t_true = 2.0 ** np.round(np.log2(br.exposures_nominal_s))
            for sel in ("pair", "independent"):
                pc = pair_consistency(br.frames["green"], t_true,
                                      lambda z, te=te: np.interp(z, np.arange(te.size), te),
                                      bits=bits, selection=sel)
                print(f"{bits:>4} {seed:>4} {sel:<12} {100 * max(abs(e) for *_, e, _ in pc):8.2f}"
                      "  " + " ".join(f"{100 * e:+.2f}" for *_, e, _ in pc))
    print(f"targets: 16-bit rms {100 * o16:.3f} % "
          f"(<= 0.3 %: {'met' if o16 <= 0.003 else 'NOT met'})"
          f"; 8-bit rms {100 * ours:.3f} % (<= 0.5 %: {'met' if ours <= 0.005 else 'NOT met'})"
          f"; OpenCV/ours {ocv / ours:.1f}x (>= 3x: {'met' if ocv >= 3 * ours else 'NOT met'})"
          f"; cpu {cpu:.3f} s (< 0.5 s: {'met' if cpu < 0.5 else 'NOT met'})")


def _ranges(br) -> dict:
    """Each channel's codes seen unclipped in some frame (1 … 254 of the 8-bit codes):
    (lowest, highest), the range OpenCV's curve is graded on."""
    out = {}
    for ch, frames in br.frames.items():
        z = np.concatenate([np.asarray(f).ravel() for f in frames])
        z = z[(z >= 1) & (z <= 254)]
        out[ch] = (int(z.min()), int(z.max()))
    return out


SWEEP_PIXELS = (1250, 2500, 5000, 10000, 20000, 40000, 80000)


def sample_sweep(seeds):
    """The curve against the number of sampled pixels (green, debevec1997)."""
    print("\n== pixels sampled for the fit (stratified over brightness) against the curve")
    print(f"{'bits':>4} {'seed':>4} {'pixels':>7} {'rms %':>7} {'worst %':>8} {'cpu s':>6}"
          "  refined 1/t")
    for bits in (8, 16):
        for seed in seeds:
            br = make_bracket(shape=(1312, 2000), bits=bits, seed=seed)
            truth = br.true_exposure(np.arange(2 ** bits))
            for n in SWEEP_PIXELS:
                curve, _wall, cpu = _timed(lambda n=n, br=br, bits=bits: solve_response(
                    br.frames, br.exposures_nominal_s, bits=bits, channels=["green"],
                    n_pixels=n))
                rms, worst = linearization_error(curve.exposure["green"], truth, curve.codes,
                                                 bits=bits)
                inv = " ".join(f"{1 / t:.4g}" for t in curve.exposures_refined_s)
                print(f"{bits:>4} {seed:>4} {n:>7} {100 * rms:7.3f} {100 * worst:8.3f} "
                      f"{cpu:6.3f}  {inv}", flush=True)


def load_real():
    """(name, frames dict, times, names) of each real bracket found."""
    d = REAL / "brackets"
    out = []
    mem = d / "memorial"
    if (mem / "shutter_times.txt").is_file():
        files = sorted(glob.glob(str(mem / "*.png")))
        times = [float(Fraction(x.strip())) for x in (mem / "shutter_times.txt").read_text()
                 .split() if x.strip()]
        out.append(("memorial", files, times))
    for sub in ("canon-5d2-exif", "canon-s3-exif"):
        files = sorted(glob.glob(str(d / sub / "*.jpg")))
        if files:
            out.append((sub, files, [exif_time_s(f) for f in files]))
    res = []
    for name, files, times in out:
        imgs = [cv2.imread(f, cv2.IMREAD_COLOR) for f in files]
        frames = {"green": [i[..., 1] for i in imgs], "red": [i[..., 2] for i in imgs],
                  "blue": [i[..., 0] for i in imgs]}
        res.append((name, frames, times, [Path(f).name for f in files], imgs))
    return res


def exif_time_s(path) -> float:
    import exifread

    with open(path, "rb") as fh:
        tags = exifread.process_file(fh, details=False)
    v = tags["EXIF ExposureTime"].values[0]
    return float(v.num) / float(v.den)


def _worst(pc):
    return max(abs(e) for *_, e, _ in pc) if pc else float("nan")


def real():
    print("\n== real brackets: worst pair median log-ratio error (codes 10-90 % of the range)")
    print("   pair: pixels chosen by the two frames compared (the issue's check);")
    print("   indep: chosen by a third frame (not biased by the noise it measures; see above)")
    print(f"{'bracket':<16} {'method':<16} {'pair %':>7} {'used %':>7} {'indep %':>8} "
          f"{'wall s':>7}  per pair % (pair selection)")
    for name, frames0, times, names, _ in load_real():
        # the check compares pixels across frames: on the frames as the solve registers
        # them (the camera may have moved; OpenCV is given the same registered frames)
        frames, shifts, _ = align_frames(frames0, times, bits=8, names=names)
        if np.any(shifts):
            print(f"{name:<16} frames registered: shifts (dx, dy) px "
                  + " ".join(f"({x:+d},{y:+d})" for x, y in shifts.tolist()))
        imgs = [np.dstack([b, g, r]) for b, g, r in
                zip(frames["blue"], frames["green"], frames["red"], strict=True)]
        for m in METHODS:
            try:
                curve, wall, _ = _timed(lambda m=m, f=frames0, t=times, n=names:
                                        solve_response(f, t, bits=8, method=m, names=n))
            except ResponseError as exc:
                print(f"{name:<16} {m:<16} failed: {exc}")
                continue
            pc = pair_consistency(frames["green"], curve.exposures_refined_s,
                                  curve.linearize, bits=8)
            pi = pair_consistency(frames["green"], curve.exposures_refined_s,
                                  curve.linearize, bits=8, selection="independent")
            used = [e for a, b, e, _ in pc if curve.frames_used[a] and curve.frames_used[b]]
            wu = max(abs(e) for e in used) if used else float("nan")
            print(f"{name:<16} {m:<16} {100 * _worst(pc):7.2f} {100 * wu:7.2f} "
                  f"{100 * _worst(pi):8.2f} {wall:7.2f}  "
                  + " ".join(f"{100 * e:+.1f}" for *_, e, _ in pc))
        resp, wall, _ = _timed(lambda imgs=imgs, t=times: cv2.createCalibrateDebevec().process(
            imgs, np.asarray(t, dtype=np.float32)))
        lut = resp[:, 0, 1].astype(np.float64)

        def lin(z, lut=lut):
            return np.interp(z, np.arange(lut.size), lut)

        pc = pair_consistency(frames["green"], times, lin, bits=8)
        pi = pair_consistency(frames["green"], times, lin, bits=8, selection="independent")
        print(f"{name:<16} {'opencv Debevec':<16} {100 * _worst(pc):7.2f} {'':>7} "
              f"{100 * _worst(pi):8.2f} {wall:7.2f}  "
              + " ".join(f"{100 * e:+.1f}" for *_, e, _ in pc))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--sample-sweep", action="store_true",
                    help="the curve against the number of sampled pixels")
    a = ap.parse_args()
    if a.sample_sweep:
        sample_sweep(a.seeds)
        return
    if not a.no_synthetic:
        synthetic(a.seeds)
    if not a.no_real and (REAL / "brackets").is_dir():
        real()


if __name__ == "__main__":
    main()
