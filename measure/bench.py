"""`measure bench`: run time against error on seeded synthetic sessions.

What it prints (and plots, into ``--out``):

* the **decode floor** — reading every image of the session once, with the planes the
  stages use, on the same thread pool as the pipeline — and the cold run as a ratio of it;
* a warm re-run (everything cached) and a re-run after one illumination image changed,
  as fractions of the cold run;
* the peak resident memory of a cold run in a fresh process;
* sweeps of the accuracy knobs (posterior length and walkers, illumination binning, band
  of rows, number of pans) with each setting's stage time and its error against the
  session's analytic truth (α, f, relative illumination), the Pareto front of each sweep,
  and whether the default setting lies on it.

All timings are wall-clock seconds measured in this one run (ratios are what to compare:
the machine may be shared).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

DEFAULT_PANS = 18        # 8 bracket + 2 mapping + 18 wall images = the 28-image session


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="reports/bench", help="folder for bench.json and the plot")
    p.add_argument("--width", type=int, default=2000, help="frame width, px (D1: 2000)")
    p.add_argument("--height", type=int, default=1312, help="frame height, px (D1: 1312)")
    p.add_argument("--pitch-mm", type=float, default=None,
                   help="pixel pitch, mm (default: the D1's 0.0118 scaled to the width)")
    p.add_argument("--capture", default="jpeg", choices=("jpeg", "dng", "tiff16", "scan16"))
    p.add_argument("--pans", type=int, default=DEFAULT_PANS, help="illumination images")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=int, default=1,
                   help="sweeps run on this many sessions (seeds seed, seed+1, …); errors "
                        "are averaged over them, times are their median")
    p.add_argument("--quick", action="store_true",
                   help="a 1000×656 session with 8 pans and short sweeps (a few minutes)")
    p.add_argument("--no-sweeps", action="store_true", help="only the decode floor and re-runs")
    p.add_argument("--repeats", type=int, default=2,
                   help="runs per sweep setting; the fastest is kept (the machine is noisy)")
    p.add_argument("--session", default=None,
                   help="bench this already rendered session (with truth.json) instead")


@dataclass(frozen=True)
class Point:
    family: str
    setting: str
    is_default: bool
    time_s: float
    error: dict


#: How close the default must come to the slowest (most thorough) setting of a sweep.
TOLERANCE = {"alpha_abs": 1e-4, "f_rel_pct": 0.01, "illum_max_pp": 0.05,
             "alpha_ci95_mc": 0.05, "illum_ci95_pp": 0.05}


def _render(folder: Path, args, seed: int | None = None) -> Path:
    from measure import synth

    width, height = (1000, 656) if args.quick else (args.width, args.height)
    pitch = args.pitch_mm or 0.0118 * 2000 / width
    pans = 8 if args.quick and args.pans == DEFAULT_PANS else args.pans
    pan_list = [round(-85 + 170 * i / max(pans - 1, 1), 3) for i in range(pans)]
    synth.make_session(folder, lens=synth.Lens(),
                       camera=synth.Camera(capture=args.capture, width_px=width,
                                           height_px=height, pixel_pitch_mm=pitch),
                       scene=synth.Scene(), mapping_pans_deg=(0.0, 35.0),
                       illumination_pans_deg=pan_list,
                       seed=args.seed if seed is None else seed)
    return folder


def _errors(results: dict, truth: dict) -> dict:
    out = {}
    m, tm = results.get("mapping"), truth["mapping"]
    if m:
        out["alpha_abs"] = abs(m["alpha"]["value"] - tm["alpha"])
        out["f_rel_pct"] = 100 * abs(m["focal_length_mm"]["value"] / tm["focal_length_mm"] - 1)
    il, ti = results.get("illumination"), truth["illumination"]["relative"]
    if il:
        errs = [abs(e["value"] - ti[a]) * 100 for a, e in il["relative"].items()
                if e is not None and ti.get(a) is not None]
        out["illum_max_pp"] = max(errs) if errs else math.nan
        hw = [50 * (e["ci95"][1] - e["ci95"][0]) for e in il["relative"].values()
              if e is not None]
        out["illum_ci95_pp"] = sum(hw) / len(hw) if hw else math.nan
    if m:
        lo, hi = m["alpha"]["ci95"]
        out["alpha_ci95_width"] = hi - lo
    return out


def _interval_mc_error(per_setting: list[list[dict]]) -> list[float]:
    """Per setting: mean over sessions of |w / w_ref − 1|, w the α 95 % interval's width and
    w_ref that of the last (longest) setting in the same session: how far the interval a
    shorter chain reports is from the converged one (Monte Carlo error of the interval)."""
    ref = per_setting[-1]
    out = []
    for errs in per_setting:
        d = [abs(e["alpha_ci95_width"] / r["alpha_ci95_width"] - 1.0)
             for e, r in zip(errs, ref, strict=True)
             if e.get("alpha_ci95_width") and r.get("alpha_ci95_width")]
        out.append(sum(d) / len(d) if d else math.nan)
    return out


def _decode_floor(session) -> float:
    """Seconds to read every image once with the planes its stage uses (pipeline's pool)."""
    from measure.pipeline import ImageStore

    store = ImageStore()
    t0 = time.perf_counter()
    store.load(session.bracket, ("green", "red", "blue"), label="bracket")
    store.load(session.mapping, ("green", "red", "blue"), label="mapping")
    store.load(session.illumination, ("green",), label="illumination")
    return time.perf_counter() - t0


def _peak_rss_mb(session_dir: Path, out: Path) -> tuple[float, float]:
    """Peak resident memory of a cold run in a fresh process, and of its largest figure
    worker (forked: the pages it shares with the parent are counted in both), MB."""
    code = ("import resource, sys, measure.pipeline as p;"
            f"p.run({str(session_dir)!r}, out={str(out)!r}, use_cache=False);"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,"
            " resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)
    main, child = proc.stdout.strip().splitlines()[-1].split()
    return int(main) / 1024.0, int(child) / 1024.0


def _subset_session(src: Path, dst: Path, keep_illumination: list[int]) -> Path:
    """A copy of ``src`` whose manifest keeps only some [[illumination]] entries."""
    shutil.copytree(src, dst)
    text = (src / "session.toml").read_text()
    head, *blocks = text.split("\n[[")
    kept, n_ill = [], 0
    for b in blocks:
        if b.startswith("illumination]]"):
            if n_ill in keep_illumination:
                kept.append(b)
            n_ill += 1
        else:
            kept.append(b)
    (dst / "session.toml").write_text(head + "".join("\n[[" + b for b in kept))
    return dst


def _pareto(points: list[Point], key: str) -> set[int]:
    """Indices of the non-dominated points (lower time and lower error)."""
    front = set()
    for i, p in enumerate(points):
        ei = p.error.get(key, math.inf)
        dominated = any(q.time_s <= p.time_s and q.error.get(key, math.inf) <= ei
                        and (q.time_s < p.time_s or q.error.get(key, math.inf) < ei)
                        for q in points)
        if not dominated:
            front.add(i)
    return front


SWEEPS = {
    # family: (stage timed, error key, [(setting label, stage_options, is_default)])
    "edge-model sampling": ("mapping", "alpha_abs", [
        ("row_fraction=0.3", {"edges": {"row_fraction": 0.3}}, False),
        ("row_fraction=0.5", {"edges": {"row_fraction": 0.5}}, False),
        ("row_fraction=0.8 (default)", {}, True)]),
    # a longer chain buys a better-known interval, not a better point: judged on the
    # interval's Monte Carlo error against the longest chain (the point error is printed too)
    "posterior length": ("mapping", "alpha_ci95_mc", [
        ("n_steps=40", {"fit": {"n_steps": 40}}, False),
        ("n_steps=80 (default)", {}, True),
        ("n_steps=160", {"fit": {"n_steps": 160}}, False),
        ("n_steps=400", {"fit": {"n_steps": 400}}, False),
        ("n_steps=1000", {"fit": {"n_steps": 1000}}, False)]),
    "illumination binning": ("illumination", "illum_max_pp", [
        ("bin_px=8", {"illumination": {"bin_px": 8.0}}, False),
        ("bin_px=16 (default)", {}, True),
        ("bin_px=32", {"illumination": {"bin_px": 32.0}}, False)]),
    "rows used": ("illumination", "illum_max_pp", [
        ("band_deg=15", {"illumination": {"band_deg": 15.0}}, False),
        ("band_deg=35 (default)", {}, True),
        ("band_deg=60", {"illumination": {"band_deg": 60.0}}, False)]),
}


def run_from_args(args) -> int:
    from measure import pipeline
    from measure.session import load_session

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="measure-bench-"))
    try:
        if args.session:
            sdir = Path(args.session)
        else:
            t0 = time.perf_counter()
            sdir = _render(work / "session", args)
            print(f"rendered {sdir} in {time.perf_counter() - t0:.1f} s")
        truth = json.loads((sdir / "truth.json").read_text())
        session = load_session(sdir)
        n_images = len(session.bracket) + len(session.mapping) + len(session.illumination)
        print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
              f"{platform.python_version()}; session: {n_images} images "
              f"{truth['camera']['width_px']}×{truth['camera']['height_px']} "
              f"{truth['camera']['capture']}")

        floor = min(_decode_floor(session) for _ in range(2))
        t0 = time.perf_counter()
        cold = pipeline.run(sdir, out=work / "cold", use_cache=True)
        t_cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        warm = pipeline.run(sdir, out=work / "cold", use_cache=True)
        t_warm = time.perf_counter() - t0
        changed = work / "changed"
        shutil.copytree(sdir, changed)
        walls = sorted((changed / "illumination").iterdir())
        raw = bytearray(walls[0].read_bytes())
        walls[0].write_bytes(bytes(raw) + b"\0")  # one image changed (a trailing byte)
        t0 = time.perf_counter()
        one = pipeline.run(changed, out=work / "cold", use_cache=True)
        t_one = time.perf_counter() - t0
        rss, rss_child = _peak_rss_mb(sdir, work / "rss")
        err = _errors(cold.results, truth)
        print("\n== decode floor and cache")
        print(f"  decode floor           {floor:8.2f} s  ({n_images} images)")
        print(f"  cold run               {t_cold:8.2f} s  = {t_cold / floor:.2f} × decode floor"
              f"  (stages: " + ", ".join(f"{k} {v:.2f}" for k, v in cold.timings_s.items()
                                         if k != "total") + ")")
        print(f"  warm re-run            {t_warm:8.2f} s  = {100 * t_warm / t_cold:.1f} % of cold"
              f"  ({', '.join(f'{k}: {v}' for k, v in warm.stages.items())})")
        print(f"  one image changed      {t_one:8.2f} s  = {100 * t_one / t_cold:.1f} % of cold"
              f"  ({', '.join(f'{k}: {v}' for k, v in one.stages.items())})")
        print(f"  peak memory (cold run) {rss:8.0f} MB  (largest figure worker "
              f"{rss_child:.0f} MB, mostly pages shared with the run)")
        print("  default errors: " + ", ".join(f"{k} {v:.4g}" for k, v in err.items()))
        summary = {"decode_floor_s": floor, "cold_s": t_cold, "warm_s": t_warm,
                   "one_changed_s": t_one, "peak_rss_mb": rss,
                   "peak_rss_figure_worker_mb": rss_child, "errors": err,
                   "stages_cold": cold.timings_s, "n_images": n_images, "sweeps": {}}

        if not args.no_sweeps:
            fams = dict(SWEEPS)
            n_ill = len(session.illumination)
            pan_sets = sorted({max(3, n_ill // 4), max(3, n_ill // 2), n_ill})
            # more pans buy precision: judged on the 95 % half-width (point error printed)
            fams["number of pans"] = ("illumination", "illum_ci95_pp", [
                (f"pans={k}" + (" (default)" if k == n_ill else ""), {"pans": k}, k == n_ill)
                for k in pan_sets])
            sessions = [(sdir, truth)]
            for k in range(1, max(1, args.seeds) if not args.session else 1):
                t0 = time.perf_counter()
                d = _render(work / f"session-{k}", args, seed=args.seed + k)
                sessions.append((d, json.loads((d / "truth.json").read_text())))
                print(f"rendered {d} in {time.perf_counter() - t0:.1f} s")
            print(f"\nsweeps on {len(sessions)} session(s): errors averaged, times median")
            for fam, (stage, key, settings) in fams.items():
                pts, per_setting = [], []
                for label, opts0, is_def in settings:
                    times, errs = [], []
                    for si, (sd, tr) in enumerate(sessions):
                        src, opts = sd, opts0
                        if "pans" in opts0:
                            k = opts0["pans"]
                            keep = sorted({round(i * (n_ill - 1) / max(k - 1, 1))
                                           for i in range(k)})
                            src = _subset_session(sd, work / f"pans{k}-{si}", keep)
                            opts = {}
                        best = math.inf
                        for _ in range(max(1, args.repeats)):
                            res = pipeline.run(src, out=work / f"sweep-{len(pts)}-{fam[:4]}",
                                               use_cache=False, stage_options=opts)
                            best = min(best, res.timings_s.get(stage, math.nan))
                        times.append(best)
                        errs.append(_errors(res.results, tr))
                    keys = sorted({k for e in errs for k in e})
                    mean = {k: float(sum(e.get(k, math.nan) for e in errs) / len(errs))
                            for k in keys}
                    times.sort()
                    pts.append(Point(fam, label, is_def, times[len(times) // 2], mean))
                    per_setting.append(errs)
                if key == "alpha_ci95_mc":
                    pts = [dataclasses.replace(p, error={**p.error, "alpha_ci95_mc": v})
                           for p, v in zip(pts, _interval_mc_error(per_setting), strict=True)]
                front = _pareto(pts, key)
                print(f"\n== {fam} (time of the {stage} stage against {key})")
                for i, p in enumerate(pts):
                    mark = "*" if i in front else " "
                    other = "alpha_abs" if stage == "mapping" else "illum_max_pp"
                    extra = (f"   ({other} {p.error.get(other, math.nan):.4g})"
                             if other != key else "")
                    print(f"  {mark} {p.setting:<28} {p.time_s:7.2f} s   {key} "
                          f"{p.error.get(key, math.nan):.4g}{extra}")
                on = any(pts[i].is_default for i in front)
                slow = max(pts, key=lambda q: q.time_s)
                dflt = next(q for q in pts if q.is_default)
                gap = dflt.error.get(key, math.nan) - slow.error.get(key, math.nan)
                close = gap <= TOLERANCE[key]
                print(f"  default on the Pareto front: {'yes' if on else 'NO'}; default − "
                      f"slowest ({slow.setting}) = {gap:+.3g} (tolerance {TOLERANCE[key]:g}: "
                      f"{'within' if close else 'NOT within'})")
                summary["sweeps"][fam] = {"stage": stage, "error": key, "default_on_front": on,
                                          "default_minus_slowest": gap,
                                          "within_tolerance": close,
                                          "tolerance": TOLERANCE[key],
                                          "n_sessions": len(sessions),
                                          "points": [p.__dict__ for p in pts],
                                          "front": sorted(front)}
            _plot(summary, out / "pareto.png")
            print(f"\nplot: {out / 'pareto.png'}")
        from measure.results import atomic_write_json

        atomic_write_json(out / "bench.json", summary)
        print(f"figures: {out / 'bench.json'}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = summary["sweeps"]
    fig, axes = plt.subplots(1, len(fams), figsize=(4.2 * len(fams), 3.6), squeeze=False)
    for ax, (fam, d) in zip(axes[0], fams.items(), strict=False):
        pts = d["points"]
        xs = [p["time_s"] for p in pts]
        ys = [p["error"].get(d["error"], math.nan) for p in pts]
        ax.scatter(xs, ys, c=["C3" if p["is_default"] else "C0" for p in pts], zorder=3)
        fr = sorted((xs[i], ys[i]) for i in d["front"])
        if fr:
            ax.plot(*zip(*fr, strict=False), "k--", lw=0.8, label="Pareto front")
        for x, y, p in zip(xs, ys, pts, strict=False):
            ax.annotate(p["setting"].replace(" (default)", "*"), (x, y), fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(f"{d['stage']} stage time (s)")
        ax.set_ylabel(d["error"])
        ax.set_title(fam, fontsize=10)
        ax.grid(alpha=0.3)
    fig.suptitle("run time against error (red: default)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
