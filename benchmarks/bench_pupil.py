"""The entrance pupil measured, not assumed (issue 18): accuracy and coverage on renders.

Rendered tape pictures (measure.synth: rays traced from the offset pupil to the rim, an
independent truth; 1000×656 px at 23.6 µm, raw-like noise, the pipeline's geometry and edge
steps), fitted as the pipeline fits a manifest that does not give the offset (the
protocol's priors: offset sd 20 mm, tape scale 0.3 %, table 2 mm; the Type-B terms).

    python benchmarks/bench_pupil.py --panned --seeds 3      # offsets −15…+15, pans −30/0/30
    python benchmarks/bench_pupil.py --unpanned --seeds 3    # one picture, offset unknown
    python benchmarks/bench_pupil.py --rig-errors --seeds 3  # tape +0.5 %, table +2 mm
    python benchmarks/bench_pupil.py --advice                # which pans pin d and α (model)
    python benchmarks/bench_pupil.py --walks 0 3 6 10 --seeds 2 --offsets -12 4 12
                                            # the pupil's walk: kept or not, and coverage

The walk's figures in docs/method.md were made with ``--cache /tmp/walk-renders``: renders
of the current edge steps (a cache keeps the EdgeSets of the code that rendered it, so it
must be emptied after a change to the geometry or edge steps).

Prints one line per case (errors, 95 % coverage, widths) and a summary. Renders are cached
in ``--cache`` (pickles), so a refit after a model change costs only the fits.
"""

from __future__ import annotations

import argparse
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "mapping"))

OFFSETS_MM = (-15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0)
PANS_3 = (-30.0, 0.0, 30.0)


def _sets(cache: Path, **kw):
    from pupil_support import rendered_sets

    key = "_".join(f"{k}={v}" for k, v in sorted(kw.items())).replace(" ", "")
    fn = cache / f"{key}.pkl"
    if fn.exists():
        return pickle.loads(fn.read_bytes())
    out = rendered_sets(**kw)
    cache.mkdir(parents=True, exist_ok=True)
    fn.write_bytes(pickle.dumps(out))
    return out


def run_cases(cases, cache: Path, title: str, *, known_pans: bool = True,
              rig=None) -> list[dict]:
    from pupil_support import errors, fit_unknown_offset

    print(f"\n== {title}: {len(cases)} cases")
    print(f"{'d mm':>6} {'seed':>4} {'dα':>9} {'df %':>8} {'dd mm':>7} {'covα':>4} {'covf':>4} "
          f"{'covd':>4} {'wα':>8} {'wf %':>7} {'wd mm':>6} {'fit s':>5}")
    rows = []
    for kw in cases:
        sets, ext, (lens, cam, scene) = _sets(cache, **kw)
        t0 = time.process_time()
        post = fit_unknown_offset(sets, ext, kw["pans_deg"], cam, seed=kw["seed"],
                                  known_pans=known_pans, rig=rig)
        dt = time.process_time() - t0
        e = errors(post, lens, scene)
        # the truth of d is the renderer's; the fit's d is in units of the nominal table
        r = dict(d=kw["pupil_mm"], seed=kw["seed"], a_err=e["alpha"]["err"],
                 f_rel=e["focal_length_mm"]["err"] / lens.f_mm, d_err=e["pupil_offset_mm"]["err"],
                 a_cov=e["alpha"]["covers"], f_cov=e["focal_length_mm"]["covers"],
                 d_cov=e["pupil_offset_mm"]["covers"], a_w=e["alpha"]["width"],
                 f_w=e["focal_length_mm"]["width"] / lens.f_mm,
                 d_w=e["pupil_offset_mm"]["width"], fit_s=dt, conv=post.converged)
        rows.append(r)
        print(f"{r['d']:6.1f} {r['seed']:4d} {r['a_err']:9.2e} {100 * r['f_rel']:8.4f} "
              f"{r['d_err']:7.3f} {int(r['a_cov']):4d} {int(r['f_cov']):4d} {int(r['d_cov']):4d} "
              f"{r['a_w']:8.2e} {100 * r['f_w']:7.4f} {r['d_w']:6.2f} {dt:5.2f}", flush=True)
    _summary(rows)
    return rows


def run_walks(walks, offsets, seeds, cache: Path) -> list[dict]:
    """Three panned pictures of a pupil that walks by w·(1 − cos θ): whether the walk is
    kept (the evidence), the errors and 95 % coverage of α, f, d and w, and the widths."""
    from pupil_support import errors, fit_unknown_offset

    print(f"\n== the pupil's walk, three pans (−30°, 0°, +30°), offset not in the manifest: "
          f"walks {list(walks)} mm, offsets {list(offsets)} mm, seeds {list(seeds)}")
    print(f"{'w mm':>5} {'d mm':>6} {'seed':>4} {'ŵ±s (GN)':>11} {'lnB':>7} {'lnB_u':>7} "
          f"{'kept':>4} "
          f"{'dα':>9} {'df %':>8} "
          f"{'dd mm':>7} {'dw mm':>6} {'cov αfdw':>8} {'wα':>8} {'wf %':>7} {'wd mm':>6} "
          f"{'ww mm':>6} {'fit s':>5}")
    rows = []
    for walk in walks:
        for d in offsets:
            for seed in seeds:
                kw = dict(pupil_mm=d, pans_deg=PANS_3, seed=seed)
                if walk:           # (walk 0: the renders of --panned, cached under their name)
                    kw["pupil_walk_mm"] = walk
                sets, ext, (lens, cam, scene) = _sets(cache, **kw)
                t0 = time.process_time()
                post = fit_unknown_offset(sets, ext, PANS_3, cam, seed=seed)
                dt = time.process_time() - t0
                rows.append(_walk_row(post, errors(post, lens, scene), lens, walk, d, seed, dt))
                _print_walk_row(rows[-1])
    for walk in walks:
        sub = [r for r in rows if r["w"] == walk]
        print(f"-- walk {walk:g} mm: kept {sum(r['kept'] for r in sub)}/{len(sub)} (by the "
              f"evidence without the Type-B term: {sum(r['lnb0'] > 0 for r in sub)})")
        _summary(sub)
        k = sum(r["w_cov"] for r in sub)
        ww = [r["w_w"] for r in sub if r["kept"]]
        gn = np.array([r["w_gn"] - walk for r in sub if r["w_gn"] is not None])
        sd = np.array([r["w_gn_sd"] for r in sub if r["w_gn"] is not None])
        if gn.size:
            print(f"the walk's Gauss–Newton estimate: error mean {gn.mean():+.2f} mm, rms "
                  f"{np.sqrt(np.mean(gn**2)):.2f} mm at a stated sd of {np.median(sd):.2f} mm")
        print(f"95 % coverage walk: {k}/{len(sub)} = {100 * k / len(sub):.0f} %; median 95 % "
              f"width of the walk where kept: {np.median(ww) if ww else float('nan'):.2f} mm")
    return rows


def _walk_row(post, e, lens, walk, d, seed, dt) -> dict:
    b = post.block
    sel, w = b["pupil_walk_selected"], b["pupil_walk_mm"]
    w_val = w["value"] if w else 0.0
    w_cov = (w["ci95"][0] <= walk <= w["ci95"][1]) if w else walk == 0
    return dict(w=walk, d=d, seed=seed, kept=bool(sel["kept"]), w_gn=sel.get("walk_mm"),
                w_gn_sd=sel.get("walk_sd_mm"),
                lnb=_num(sel.get("log_bayes_factor_typeb")),
                lnb0=_num(sel.get("log_bayes_factor")), a_err=e["alpha"]["err"],
                f_rel=e["focal_length_mm"]["err"] / lens.f_mm, d_err=e["pupil_offset_mm"]["err"],
                w_err=w_val - walk, a_cov=e["alpha"]["covers"],
                f_cov=e["focal_length_mm"]["covers"], d_cov=e["pupil_offset_mm"]["covers"],
                w_cov=bool(w_cov), a_w=e["alpha"]["width"],
                f_w=e["focal_length_mm"]["width"] / lens.f_mm, d_w=e["pupil_offset_mm"]["width"],
                w_w=(w["ci95"][1] - w["ci95"][0]) if w else 0.0, fit_s=dt, conv=post.converged)


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def _print_walk_row(r) -> None:
    cov = "".join(str(int(r[k])) for k in ("a_cov", "f_cov", "d_cov", "w_cov"))
    gn = f"{r['w_gn']:5.2f}±{r['w_gn_sd']:.2f}" if r["w_gn"] is not None else "—"
    print(f"{r['w']:5.1f} {r['d']:6.1f} {r['seed']:4d} {gn:>11} {r['lnb0']:7.2f} {r['lnb']:7.2f} "
          f"{int(r['kept']):4d} {r['a_err']:9.2e} {100 * r['f_rel']:8.4f} {r['d_err']:7.3f} "
          f"{r['w_err']:6.2f} "
          f"{cov:>8} {r['a_w']:8.2e} {100 * r['f_w']:7.4f} {r['d_w']:6.2f} {r['w_w']:6.2f} "
          f"{r['fit_s']:5.2f}", flush=True)


def _summary(rows):
    a = np.array([abs(r["a_err"]) for r in rows])
    f = np.array([abs(r["f_rel"]) for r in rows])
    d = np.array([abs(r["d_err"]) for r in rows])
    n = len(rows)
    print(f"max |dα| {a.max():.2e} (median {np.median(a):.2e}); max |df| {100 * f.max():.4f} % "
          f"(median {100 * np.median(f):.4f} %); max |dd| {d.max():.3f} mm "
          f"(median {np.median(d):.3f} mm)")
    for key, name in (("a_cov", "α"), ("f_cov", "f"), ("d_cov", "offset")):
        k = sum(r[key] for r in rows)
        print(f"95 % coverage {name}: {k}/{n} = {100 * k / n:.0f} %")
    print(f"median 95 % widths: α {np.median([r['a_w'] for r in rows]):.2e}, "
          f"f {100 * np.median([r['f_w'] for r in rows]):.4f} %, "
          f"offset {np.median([r['d_w'] for r in rows]):.2f} mm; "
          f"converged {sum(r['conv'] for r in rows)}/{n}; "
          f"fit CPU median {np.median([r['fit_s'] for r in rows]):.2f} s")


def advice(seed: int = 0) -> None:
    """Posterior widths of d and α from the model's own edges (0.02 px, Nikon 8 mm on the
    D1) for candidate pan sets: which pictures pin d to ±1 mm and α to ±0.001."""
    from measure.mapping.posterior import RigPriors, fit_mapping, synthetic_edge_sets

    print("\n== protocol advice (model edges: f 7.96 mm, α 0.46, 11.8 µm, 0.02 px, d 8 mm)")
    print(f"{'pans':>22} {'±d mm 95%':>10} {'±α 95%':>9} {'±f % 95%':>9}")
    rig = RigPriors(pupil_offset_sd_mm=20.0, tape_scale_sd=0.003, table_diameter_sd_mm=2.0,
                    pupil_offset_given=False)
    for pans in ((0.0,), (0.0, 30.0), (-30.0, 0.0, 30.0), (-15.0, 0.0, 15.0),
                 (-60.0, 0.0, 60.0), (-45.0, -15.0, 15.0, 45.0)):
        ws = []
        for s in range(3):
            sets = synthetic_edge_sets(f_mm=7.96, alpha=0.46, pixel_pitch_mm=0.0118,
                                       pans_deg=pans, pupil_offset_mm=8.0, noise_px=0.02,
                                       max_theta_deg=95, seed=seed + s)
            b = fit_mapping(sets, pixel_pitch_mm=0.0118, table_radius_mm=525.0, square_deg=2.0,
                            rotations_deg=list(pans), seed=s, rig=rig).block
            ws.append([(b[k]["ci95"][1] - b[k]["ci95"][0]) / 2 for k in
                       ("pupil_offset_mm", "alpha", "focal_length_mm")])
        w = np.median(np.array(ws), axis=0)
        print(f"{pans!s:>22} {w[0]:10.3f} {w[1]:9.5f} {100 * w[2] / 7.96:9.4f}", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panned", action="store_true")
    ap.add_argument("--unpanned", action="store_true")
    ap.add_argument("--rig-errors", action="store_true")
    ap.add_argument("--advice", action="store_true")
    ap.add_argument("--walks", type=float, nargs="*", default=None,
                    help="the pupil's walk (mm) of three-pan renders: kept where it should be?")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per offset")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="the first seed (a check on cases the Type-B terms were not set on)")
    ap.add_argument("--offsets", type=float, nargs="*", default=list(OFFSETS_MM))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/pupil-renders"))
    a = ap.parse_args(argv)
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    if a.panned:
        run_cases([dict(pupil_mm=d, pans_deg=PANS_3, seed=s) for d in a.offsets for s in seeds],
                  a.cache, "three panned pictures (−30°, 0°, +30°), offset not in the manifest")
    if a.unpanned:   # the tape and table declared exact: the offset alone is unknown
        from measure.mapping.posterior import RigPriors

        run_cases([dict(pupil_mm=d, pans_deg=(0.0,), seed=s) for d in a.offsets for s in seeds],
                  a.cache, "one unpanned picture, offset not in the manifest (tape, table "
                  "declared exact)", rig=RigPriors(pupil_offset_sd_mm=20.0, tilt_sd_deg=0.5,
                                                   pupil_offset_given=False))
    if a.rig_errors:
        kw = dict(table_error_mm=2.0, tape_scale_error=0.005)
        run_cases([dict(pupil_mm=d, pans_deg=PANS_3, seed=s, **kw) for d in a.offsets[::2]
                   for s in seeds], a.cache,
                  "tape +0.5 %, table +2 mm, offset: none in the manifest; three pans")
        run_cases([dict(pupil_mm=d, pans_deg=(0.0,), seed=s, **kw) for d in a.offsets[::2]
                   for s in seeds], a.cache,
                  "tape +0.5 %, table +2 mm, offset: none in the manifest; one picture")
    if a.advice:
        advice()
    if a.walks is not None:
        run_walks(a.walks or [0.0, 3.0, 6.0, 10.0], a.offsets, seeds, a.cache)


if __name__ == "__main__":
    main()
