"""Edge accuracy and speed of measure.geometry + measure.edges on full-size synthetic frames.

Prints, per case (lens × capture), the edges found against the renderer's analytic truth:
rms and max error (px), median quoted σ, χ = rms(error/σ), and the CPU time of
find_geometry + find_edges (one core; the brief's budget is 0.6 s for 2000×1312).

    /work/venv/bin/python benchmarks/bench_edges.py [--quick] [--kinds dng,tiff16,jpeg]

The targets (issue 4): rms ≤ 0.03 px for raw (half-resolution green plane) and 16-bit,
≤ 0.08 px for 8-bit JPEG linearised by the true response.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from measure import synth as S
from measure.ingest.decode import Plane, read_image
from measure.mapping.edges import find_edges
from measure.mapping.geometry import find_geometry

TARGET_PX = {"dng": 0.03, "tiff16": 0.03, "jpeg": 0.08}

LENSES = {   # name: (lens, roll_deg, centre_offset_px)
    "a+0.46 182deg": (S.Lens(), 5.0, (3.3, -2.1)),
    "a-0.30 190deg": (S.Lens(alpha=-0.3, f_mm=6.6, field_stop_deg=95.0), -5.0, (-4.6, 3.7)),
    "a+0.00 182deg": (S.Lens(alpha=0.0, f_mm=7.08, field_stop_deg=91.0), 2.0, (7.5, 1.2)),
    "a+0.70 220deg": (S.Lens(alpha=0.7, f_mm=8.26, field_stop_deg=110.0), -3.0, (-2.2, -5.9)),
}


def linear_plane(lens, camera, scene, *, tmp: Path, seed: int) -> Plane:
    """Render, capture, write, read back; the linear green plane (JPEG: true response)."""
    lin = S.render_linear("mapping", lens, camera, scene, channels=("green",))
    lin = {k: np.nan_to_num(v, nan=0.0) for k, v in lin.items()}
    peak = float(np.percentile(lin["green"], 99.5))
    exposure = 0.6 * camera.full_well_e / (peak * camera.sensitivity_e)
    codes = S.capture(lin, camera, exposure_s=exposure, rng=np.random.default_rng(seed))
    if camera.capture == "dng":
        path = tmp / f"m{seed}.dng"
        S.write_dng(path, codes, black_level=camera.black_level, white_level=camera.white_level,
                    exposure_s=exposure, f_number=5.6)
        return read_image(path, channels=("green",)).planes["green"]
    if camera.capture == "jpeg":
        path = tmp / f"m{seed}.jpg"
        S.write_jpeg(path, codes, exposure_s=exposure, f_number=5.6, quality=camera.jpeg_quality)
        pl = read_image(path, channels=("green",)).planes["green"]
        table = np.asarray(S.response_curve_truth(camera)["relative_exposure"], np.float32)
        c8 = np.asarray(pl.data)
        data = table[c8]
        data[c8 >= 255] = np.nan
        return Plane(data, None, pl.x0_px, pl.y0_px, pl.step_px)
    path = tmp / f"m{seed}.tif"
    S.write_tiff16(path, codes, exposure_s=exposure, f_number=5.6)
    pl = read_image(path, channels=("green",)).planes["green"]
    data = np.asarray(pl.data).astype(np.float32) / 65535
    data[np.asarray(pl.data) >= 65535] = np.nan
    return Plane(data, None, pl.x0_px, pl.y0_px, pl.step_px)


def errors(es, lens, camera, scene):
    tr = S.edge_truth(lens, camera, scene)
    tr = tr[tr.visible]
    cam = S.camera_model(lens, camera)
    xy = es.xy_px()
    c, s = math.cos(cam.roll_rad), math.sin(cam.roll_rad)
    st = c * (xy[:, 0] - cam.centre_x_px) + s * (xy[:, 1] - cam.centre_y_px)
    d = st[:, None] - tr.s_px.to_numpy()[None, :]
    j = np.argmin(np.abs(d), axis=1)
    return d[np.arange(st.size), j], len(tr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", default="dng,tiff16,jpeg")
    ap.add_argument("--quick", action="store_true", help="first lens only")
    args = ap.parse_args()
    kinds = args.kinds.split(",")
    lenses = list(LENSES.items())[:1] if args.quick else list(LENSES.items())
    print(f"{'case':<15} {'kind':<6} {'found':>7} {'rms px':>7} {'max px':>7} {'med σ':>6} "
          f"{'χ':>5} {'target':>6} {'geom s':>6} {'edge s':>6} {'cpu s':>6}")
    worst = {}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for seed, (name, (lens, roll, off)) in enumerate(lenses):
            for kind in kinds:
                camera = S.Camera(capture=kind, roll_deg=roll, centre_offset_px=off)
                scene = S.Scene(phase_deg=0.37 + 0.31 * seed)
                pl = linear_plane(lens, camera, scene, tmp=tmp, seed=seed)
                best = None
                for _rep in range(2):     # best of two: the machine is shared
                    t0 = time.thread_time()
                    g = find_geometry(pl, width_px=camera.width_px, height_px=camera.height_px)
                    t1 = time.thread_time()
                    es = find_edges(pl, g)
                    t2 = time.thread_time()
                    if best is None or t2 - t0 < best[2]:
                        best = (t1 - t0, t2 - t1, t2 - t0)
                err, n_vis = errors(es, lens, camera, scene)
                rms = float(np.sqrt(np.mean(err ** 2)))
                chi = float(np.sqrt(np.mean((err / es.sigma_px) ** 2)))
                worst[kind] = max(worst.get(kind, 0.0), rms)
                print(f"{name:<15} {kind:<6} {es.n:>3}/{n_vis:<3} {rms:7.4f} "
                      f"{np.abs(err).max():7.4f} {np.median(es.sigma_px):6.4f} {chi:5.2f} "
                      f"{TARGET_PX[kind]:6.2f} {best[0]:6.3f} {best[1]:6.3f} {best[2]:6.3f}",
                      flush=True)
    print("worst rms per kind:", ", ".join(f"{k} {v:.4f} px (target {TARGET_PX[k]})"
                                           for k, v in worst.items()))


if __name__ == "__main__":
    main()
