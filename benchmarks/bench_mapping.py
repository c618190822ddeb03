"""Accuracy, interval coverage and speed of the mapping posterior (measure.fit).

Synthetic sessions (default): edge lists drawn from the forward model of one
2000×1312 D1 frame (11.8 µm) with α ~ U(−0.3, 0.7), f ~ U(6, 10) mm (clipped to the frame),
fields of 180°–220°, per-edge noise 0.01–0.05 px, the centre a few px off the origin, a random
pattern phase. Prints per-run errors, the 95 % coverage of α and f, median interval widths
and the fit time.

Rendered sessions (``--render N``): whole images by measure.synth (raw DNG), then
geometry + edges + fit as the pipeline runs them; prints the same figures and the time of
edges + fit.

    /work/venv/bin/python benchmarks/bench_mapping.py --sessions 50
    /work/venv/bin/python benchmarks/bench_mapping.py --render 3
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

PITCH_MM = 0.0118
R_MM = 525.0
SQUARE_DEG = 2.0
HALF_WIDTH_PX = 1000.0


def _compression(alpha):
    from measure.model import radius

    sq = math.radians(SQUARE_DEG)
    return (radius(math.pi / 2, 1, alpha) - radius(math.pi / 2 - sq, 1, alpha)) / (
        radius(sq / 2, 1, alpha) - radius(-sq / 2, 1, alpha))


def _draw_lens(rng):
    """α, f, field: f as large as the frame allows the half-field to fit in 1000 px."""
    from measure.model import radius

    alpha = rng.uniform(-0.3, 0.7)
    half_field = rng.uniform(90.0, 110.0)
    if alpha > 0:
        half_field = min(half_field, 0.97 * math.degrees(math.pi / 2 / alpha))
    r_unit = radius(math.radians(half_field), 1.0, alpha)
    f_max = 0.97 * HALF_WIDTH_PX * PITCH_MM / r_unit
    f_mm = min(rng.uniform(6.0, 10.0), f_max)
    return alpha, f_mm, half_field


def synthetic(n_sessions: int, seed: int) -> list[dict]:
    from measure.mapping.posterior import fit_mapping, synthetic_edge_sets

    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_sessions):
        alpha, f_mm, half = _draw_lens(rng)
        noise = rng.uniform(0.01, 0.05)
        sets = synthetic_edge_sets(f_mm=f_mm, alpha=alpha, pixel_pitch_mm=PITCH_MM,
                                   noise_px=noise, phi0_deg=rng.uniform(-2, 2),
                                   centre_s_px=[rng.uniform(-6, 6)], max_theta_deg=half,
                                   s_range_px=(-HALF_WIDTH_PX, HALF_WIDTH_PX),
                                   seed=int(rng.integers(1 << 31)))
        t0, c0 = time.perf_counter(), time.process_time()
        post = fit_mapping(sets, pixel_pitch_mm=PITCH_MM, table_radius_mm=R_MM,
                           square_deg=SQUARE_DEG, seed=i)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        rows.append(_row(post, alpha, f_mm, dt, cpu_s=dc, noise=noise, field=2 * half,
                         n=sets[0].s_px.size))
    return rows


def _row(post, alpha, f_mm, dt, **extra):
    b = post.block
    a, f = b["alpha"], b["focal_length_mm"]
    sq = b["compression_90"]["square"]
    return dict(alpha=alpha, f_mm=f_mm, time_s=dt, alpha_err=a["value"] - alpha,
                f_rel=f["value"] / f_mm - 1,
                comp_err=(sq["value"] - _compression(alpha)) if sq else float("nan"),
                a_cov=a["ci95"][0] <= alpha <= a["ci95"][1],
                f_cov=f["ci95"][0] <= f_mm <= f["ci95"][1],
                a_w=a["ci95"][1] - a["ci95"][0], f_w=(f["ci95"][1] - f["ci95"][0]) / f_mm,
                conv=post.converged, tau=post.tau, steps=post.n_steps, used=b["edges_used"],
                rms=b["edge_residual_rms_px"], **extra)


def rendered(n: int, seed: int) -> list[dict]:
    import dataclasses

    from measure import synth
    from measure.mapping import edges as edg
    from measure.mapping import geometry
    from measure.mapping.posterior import fit_mapping

    rng = np.random.default_rng(seed)
    cam0 = dataclasses.replace(synth.D1_CAMERA, capture="dng")
    rows = []
    for i in range(n):
        alpha, f_mm, half = _draw_lens(rng)
        lens = synth.Lens(f_mm=f_mm, alpha=alpha, field_stop_deg=half)
        cam = dataclasses.replace(cam0, centre_offset_px=tuple(rng.uniform(-6, 6, 2)),
                                  roll_deg=float(rng.uniform(-5, 5)))
        scene = synth.Scene(phase_deg=float(rng.uniform(-2, 2)))
        lin = synth.render_linear("mapping", lens, cam, scene, channels=("green",))
        g = lin["green"]
        plane = _plane(g / np.nanmax(g) * 0.7, rng)
        t0, c0 = time.perf_counter(), time.process_time()
        geo = geometry.find_geometry(plane, width_px=cam.width_px, height_px=cam.height_px,
                                     image=f"render{i}")
        es = edg.find_edges(plane, geo, image=f"render{i}", channel="green")
        c1 = time.process_time()
        post = fit_mapping([es], pixel_pitch_mm=cam.pixel_pitch_mm, table_radius_mm=R_MM,
                           square_deg=scene.square_deg, pupil_offset_mm=scene.pupil_offset_mm,
                           seed=i)
        t2, c2 = time.perf_counter(), time.process_time()
        rows.append(_row(post, alpha, f_mm, t2 - t0, cpu_s=c2 - c0, edges_s=c1 - c0,
                         fit_s=c2 - c1,
                         field=2 * half, n=es.s_px.size))
    return rows


def _plane(data, rng):
    """A full-resolution linear plane with a little shot/read noise (raw-like)."""
    from measure.ingest.decode import Plane

    noisy = data + rng.normal(0, 1, data.shape) * np.sqrt(1e-6 + 2e-5 * np.clip(data, 0, None))
    return Plane(data=noisy.astype(np.float32), valid=None, x0_px=0.0, y0_px=0.0, step_px=1.0)


def summary(rows: list[dict], title: str) -> None:
    n = len(rows)
    print(f"\n== {title}: {n} sessions")
    print(f"{'alpha':>7} {'f_mm':>6} {'field':>6} {'n':>4} {'noise':>6} {'dα':>9} {'df %':>8} "
          f"{'dcomp pt':>8} {'covα':>4} {'covf':>4} {'τ':>5} {'steps':>5} {'cpu s':>6} "
          f"{'wall s':>6}")
    for r in rows:
        print(f"{r['alpha']:7.3f} {r['f_mm']:6.3f} {r['field']:6.1f} {r['n']:4d} "
              f"{r.get('noise', float('nan')):6.3f} {r['alpha_err']:9.2e} {100 * r['f_rel']:8.4f} "
              f"{100 * r['comp_err']:8.4f} {int(r['a_cov']):4d} {int(r['f_cov']):4d} "
              f"{r['tau']:5.1f} {r['steps']:5d} {r['cpu_s']:6.2f} {r['time_s']:6.2f}")
    ae = np.array([abs(r["alpha_err"]) for r in rows])
    fe = np.array([abs(r["f_rel"]) for r in rows])
    ce = np.array([abs(r["comp_err"]) for r in rows])
    t = np.array([r["time_s"] for r in rows])
    c = np.array([r["cpu_s"] for r in rows])
    print(f"|α err|   max {ae.max():.2e}  median {np.median(ae):.2e}   (target ≤ 0.002)")
    print(f"|f err|   max {100 * fe.max():.4f} %  median {100 * np.median(fe):.4f} %   "
          "(target ≤ 0.1 %)")
    print(f"|comp err| max {100 * np.nanmax(ce):.4f} pt  median {100 * np.nanmedian(ce):.4f} pt  "
          "(target ≤ 0.3 pt)")
    print(f"95 % coverage: α {100 * np.mean([r['a_cov'] for r in rows]):.0f} %, "
          f"f {100 * np.mean([r['f_cov'] for r in rows]):.0f} %  (target 90–99 %); median width "
          f"α {np.median([r['a_w'] for r in rows]):.2e}, "
          f"f {100 * np.median([r['f_w'] for r in rows]):.4f} %")
    print(f"converged {sum(r['conv'] for r in rows)}/{n}; CPU time median {np.median(c):.2f} s, "
          f"max {c.max():.2f} s (wall median {np.median(t):.2f} s on this shared machine); "
          "target ≤ 0.9 s fit, ≤ 1.5 s stage")
    if "edges_s" in rows[0]:
        print(f"CPU: edges (geometry + edges) median {np.median([r['edges_s'] for r in rows]):.2f}"
              f" s, fit median {np.median([r['fit_s'] for r in rows]):.2f} s")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=50, help="synthetic edge-list sessions")
    ap.add_argument("--render", type=int, default=0, help="rendered sessions (slow)")
    ap.add_argument("--seed", type=int, default=2024)
    a = ap.parse_args(argv)
    if a.sessions:
        summary(synthetic(a.sessions, a.seed), "synthetic edge lists (forward model)")
    if a.render:
        summary(rendered(a.render, a.seed), "rendered images (synth → geometry → edges → fit)")


if __name__ == "__main__":
    main()
