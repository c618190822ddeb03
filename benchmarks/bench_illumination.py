"""Benchmark of the relative-illumination stage (issue 5): error, interval coverage, time.

Renders gray-wall sessions with measure.synth (the wall uneven by ±20 %, flicker ±3 %,
shot and read noise), captures them as 8-bit JPEG (linearised with the true response),
16-bit film scan (likewise) and raw (the DNG green plane), fits
:func:`measure.illumination.fit_illumination` and prints, per case and angle, the error
in percentage points, how often the 95 % interval holds the truth, and the time per
2000×1312 image. Also the left/right test: a lens whose falloff is decentred must show
in ``left_right_difference``.

The noise-free irradiance of each pan is rendered once per lens and wall (supersample 1,
to keep the run to minutes); every session then draws its own noise, flicker and JPEG
compression, so the sessions differ in all but the wall, and there are several walls.

Run:  python benchmarks/bench_illumination.py [--sessions 30] [--quick]
"""

from __future__ import annotations

import argparse
import io
import math
import time
from dataclasses import replace

import numpy as np

from measure import synth as S
from measure.illumination.fit import fit_illumination
from measure.ingest.decode import Plane

TARGET_PP = 0.5
PANS = (-60, -40, -20, 0, 20, 40, 60)


def render_pans(lens, camera, scene, pans):
    return [S.render_linear("wall", lens, camera, scene, pan_deg=p, channels=("green",))
            for p in pans]


def planes_from(lins, camera, scene, rng):
    """Capture one session from noise-free irradiances: linear green planes."""
    peak = max(float(np.max(lin["green"])) for lin in lins)     # exposed to 75 % of full well
    t = 0.75 * camera.full_well_e / (peak * camera.sensitivity_e)
    cal = S.response_curve_truth(camera)
    out = []
    for lin in lins:
        g = 1 + rng.uniform(-scene.flicker, scene.flicker)
        codes = S.capture(lin, camera, exposure_s=t, rng=rng, gain=g)
        if camera.capture == "dng":
            m = codes.astype(np.float32)
            g1, g2 = m[0::2, 1::2], m[1::2, 0::2]
            wl, bl = camera.white_level, camera.black_level
            out.append(Plane(((g1 + g2) / 2 - bl) / (wl - bl), (g1 < wl) & (g2 < wl),
                             0.5, 0.5, 2.0))
            continue
        if camera.capture == "jpeg":
            from PIL import Image

            buf = io.BytesIO()
            Image.fromarray(codes).save(buf, "JPEG", quality=camera.jpeg_quality)
            buf.seek(0)
            codes = np.asarray(Image.open(buf))
        top = 255 if camera.capture == "jpeg" else 65535
        lin_v = np.interp(codes.astype(np.float64), np.asarray(cal["codes"], float),
                          np.asarray(cal["relative_exposure"])).astype(np.float32)
        valid = (codes > 0) & (codes < top)
        lin_v[~valid] = np.nan
        out.append(Plane(lin_v / np.float32(t), valid, 0.0, 0.0, 1.0))
    return out


def run_case(name, lens, camera, walls, n_sessions, angles, *, seed0=0):
    cm = S.camera_model(lens, camera)
    errs = {a: [] for a in angles}
    hit = {a: 0 for a in angles}
    n_in = {a: 0 for a in angles}
    t_wall, t_cpu, n_img, reach = [], [], 0, []
    for k in range(n_sessions):
        scene, lins = walls[k % len(walls)]
        rng = np.random.default_rng(seed0 + k)
        planes = planes_from(lins, replace(camera), scene, rng)
        w0, c0 = time.perf_counter(), time.process_time()
        prof = fit_illumination(planes, np.radians(PANS), cm)
        t_wall.append(time.perf_counter() - w0)
        t_cpu.append(time.process_time() - c0)
        n_img = len(planes)
        reach.append(prof.reach_deg)
        tr = S.truth(lens, camera, scene)["illumination"]["relative"]
        for a in angles:
            e, t = prof.at_angles[f"{a:g}"], tr.get(f"{a:g}")
            if e is None or t is None:
                continue
            errs[a].append(100 * (e["value"] - t))
            hit[a] += e["ci95"][0] <= t <= e["ci95"][1]
            n_in[a] += 1
    print(f"\n{name}: {n_sessions} sessions x {n_img} images, {len(walls)} walls; "
          f"reach {np.mean(reach):.2f} deg (truth {S.reach_deg(lens, camera):.2f})")
    print(f"  {'angle':>5} {'truth':>7} {'mean err pp':>11} {'max|err| pp':>11} "
          f"{'cover95':>8} {'target':>7}")
    ok_all = True
    for a in angles:
        if not errs[a]:
            print(f"  {a:5g}     —  (null: beyond the reach)")
            continue
        tv = float(lens.relative_illumination(math.radians(a)))
        e = np.array(errs[a])
        ok = np.max(np.abs(e)) <= TARGET_PP
        ok_all &= ok
        print(f"  {a:5g} {tv:7.4f} {e.mean():+11.3f} {np.max(np.abs(e)):11.3f} "
              f"{hit[a] / n_in[a]:8.2f} {'ok' if ok else 'MISS':>7}")
    tot = sum(hit.values()) / max(sum(n_in.values()), 1)
    print(f"  pooled 95 % coverage {tot:.3f} over {sum(n_in.values())} intervals "
          f"(target 0.90-0.99)")
    print(f"  time per image: wall {np.median(t_wall) / n_img:.3f} s, CPU "
          f"{np.median(t_cpu) / n_img:.3f} s (median over sessions; target 0.3 s)")
    return ok_all, tot


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=30, help="sessions of the coverage case")
    ap.add_argument("--walls", type=int, default=3, help="walls of the coverage case")
    ap.add_argument("--quick", action="store_true", help="few sessions per case")
    args = ap.parse_args(argv)
    n_cov = 4 if args.quick else args.sessions
    n_other = 3 if args.quick else 8
    base = S.Camera(supersample=1)
    t0 = time.perf_counter()

    lens = S.paper_lens("nikon-8mm", 5.6)          # 97 / 95 / 74 % at 80 / 88 / 90°
    walls = []
    for w in range(1 if args.quick else args.walls):
        scene = S.Scene(wall_unevenness=0.2, flicker=0.03, seed=11 + w)
        walls.append((scene, render_pans(lens, base, scene, PANS)))
    print(f"rendered {len(walls)} walls x {len(PANS)} pans in {time.perf_counter() - t0:.0f} s")
    res = [run_case("nikon-8mm f/5.6, raw DNG green plane", lens,
                    replace(base, capture="dng"), walls, n_cov, (80, 88, 90, 100))]
    res.append(run_case("nikon-8mm f/5.6, 8-bit JPEG (true response)", lens,
                        replace(base, capture="jpeg"), walls, n_other, (80, 88, 90, 100),
                        seed0=1000))
    res.append(run_case("nikon-8mm f/5.6, 16-bit film scan (true response)", lens,
                        replace(base, capture="scan16"), walls, n_other, (80, 88, 90, 100),
                        seed0=2000))

    wide = S.paper_lens("nikon-6mm", 5.6)          # 220°: 95 / 94 / 94 / 85 %
    scene = S.Scene(wall_unevenness=0.2, flicker=0.03, seed=21)
    w6 = [(scene, render_pans(wide, base, scene, PANS))]
    res.append(run_case("nikon-6mm (220 deg) f/5.6, 16-bit film scan", wide,
                        replace(base, capture="scan16"), w6, n_other, (80, 88, 90, 100),
                        seed0=3000))
    res.append(run_case("nikon-6mm (220 deg) f/5.6, raw DNG green plane", wide,
                        replace(base, capture="dng"), w6, n_other, (80, 88, 90, 100),
                        seed0=4000))

    # left / right: the falloff decentred by 8 px to the right
    print("\nleft/right test (sigma-8mm f/4, 53 % at 80°; raw):")
    sig = S.paper_lens("sigma-8mm-1998", 4.0)
    cam = replace(base, capture="dng")
    for dx in (0.0, 8.0):
        ln = replace(sig, falloff_decentre_px=(dx, 0.0))
        sc = S.Scene(wall_unevenness=0.2, flicker=0.03, seed=31)
        lins = render_pans(ln, cam, sc, PANS)
        prof = fit_illumination(planes_from(lins, cam, sc, np.random.default_rng(5)),
                                np.radians(PANS), S.camera_model(ln, cam))
        for a in ("80", "88"):
            d = prof.left_right_difference[a]
            s95 = (d["ci95"][1] - d["ci95"][0]) / 2
            print(f"  decentre {dx:4.1f} px: F_left - F_right at {a} deg = "
                  f"{100 * d['value']:+.3f} +- {100 * s95:.3f} pp (95 %)")
    ok = all(r[0] for r in res)
    print(f"\nall error targets met: {ok}; total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
