"""Robustness sweep of ``measure run`` end to end over a grid of rendered sessions.

Each case renders one seeded session with :func:`measure.synth.make_session` (moderate frames:
1000×656 px at 0.0236 mm, the lens's f scaled so its image circle is about the frame height,
or cut by the frame where the case says so), runs :func:`measure.pipeline.run`
(``use_cache=False``) and compares ``results.json`` with ``truth.json``:

- α error, f error (%), compression_90.square error (points = ×100), relative
  illumination error at 80/88/90/100° (points), each against the published targets
  (``TARGETS``: α 0.002, f 0.1 %, square 1 point, RI 0.5 points);
- null-vs-value agreement (a value where the truth is null, or null where the truth has a
  value, is a failure);
- every 95 % interval must hold the truth, and its half-width must stay under a ceiling
  (``WIDTH_CEILINGS``), so that neither a wrong value nor an inflated interval passes;
- a case that is harder says so: ``Case.limits`` widens one quantity's target or
  ceiling *with the reason*, and ``Case.known_miss`` names a measured miss (the test
  marks it ``xfail(strict=True)``, so a fix is noticed);
- exit status and stage statuses; run time.

Usage::

    python benchmarks/sweep_sessions.py [--only SUBSTR ...] [--root /tmp/sweep] [--quick]
    python benchmarks/sweep_sessions.py --list

Prints one line per case and a summary of failures.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import re
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from measure.model import radius
from measure.synth import Camera, Lens, Scene, make_session

DEG = math.pi / 180.0
W_PX, H_PX, PITCH_MM = 1000, 656, 0.0236
ANGLES = ("80", "88", "90", "100")
RAW = dict(width_px=1400, height_px=920, pitch_mm=PITCH_MM * 1000 / 1400)  # raw: larger frames

# the published targets: an error beyond them FAILS the case (README, issue 19)
TARGETS = {"alpha": 0.002, "f_pct": 0.1, "square_pts": 1.0, "ri_pts": 0.5}
# ceilings on the 95 % half-width (same units): an interval wider than this cannot support
# the target it is published beside; twice the target leaves room for honest widths near
# the rim while an interval inflated threefold at the centre of the field still fails
WIDTH_CEILINGS = {"alpha": 0.004, "f_pct": 0.2, "square_pts": 2.0, "ri_pts": 1.0}


@dataclass(frozen=True)
class Case:
    """One sweep case: how to build the lens/camera/scene and the session layout."""

    name: str
    alpha: float = 0.46
    stop_deg: float = 95.0
    capture: str = "jpeg"
    roll_deg: float = 0.0
    offset_px: tuple = (0.0, 0.0)
    circle_scale: float = 0.98       # r(stop) / (frame height / 2)
    pupil_offset_mm: float = 0.0
    mapping_pans: tuple = (0.0,)
    illum_pans: tuple = (-40.0, -20.0, 0.0, 20.0, 40.0)
    bracket: bool | None = None      # None: a bracket for non-raw captures
    drop_rotation: bool = False      # remove rotation_deg from [[mapping]] in session.toml
    reuse: str | None = None         # "results" or "folder": illumination reuses a mapping
    reuse_response: bool = False     # with reuse: B has no bracket, reuse.response = A's folder
    width_px: int = W_PX
    height_px: int = H_PX
    pitch_mm: float = PITCH_MM
    supersample: int = 2
    seed: int = 0
    # documented exceptions: ((quantity, target, ceiling, reason), ...); quantity is
    # "alpha", "f_pct", "square_pts" or "ri<angle>_pts" (e.g. "ri90_pts")
    limits: tuple = ()
    # measured misses that are known and not yet fixed: ((quantity, what was measured), ...)
    known_miss: tuple = ()
    # the manifest declares the rig exact (tape scale and table diameter tolerances 0): the
    # targets guard the measurement itself; the rig's tolerances are the error budget's
    exact_rig: bool = True

    def target(self, q: str) -> float:
        for name, tol, _ceil, _why in self.limits:
            if name == q:
                return tol
        return TARGETS[_family(q)]

    def ceiling(self, q: str) -> float:
        for name, _tol, ceil, _why in self.limits:
            if name == q:
                return ceil
        return WIDTH_CEILINGS[_family(q)]


def _family(q: str) -> str:
    return "ri_pts" if q.startswith("ri") else q


def lens_for(case: Case) -> Lens:
    """The case's lens, f chosen so r(stop) = circle_scale × (frame height / 2)."""
    r_target_mm = case.circle_scale * case.height_px / 2 * case.pitch_mm
    r_unit = float(radius(case.stop_deg * DEG, 1.0, case.alpha))
    f = r_target_mm / r_unit
    knots = ((0.0, 1.0), (40.0, 0.97), (60.0, 0.93), (80.0, 0.86), (88.0, 0.8),
             (90.0, 0.77), (100.0, 0.62), (110.0, 0.5), (116.0, 0.45))
    return Lens(name=f"sweep α={case.alpha:g}", f_mm=f, alpha=case.alpha,
                field_stop_deg=case.stop_deg, f_number=5.6, illumination_knots=knots)


def camera_for(case: Case) -> Camera:
    return Camera(width_px=case.width_px, height_px=case.height_px,
                  pixel_pitch_mm=case.pitch_mm, capture=case.capture, roll_deg=case.roll_deg,
                  centre_offset_px=tuple(case.offset_px), supersample=case.supersample)


def _drop_mapping_rotation(toml_path: Path) -> None:
    text = toml_path.read_text()
    blocks = re.split(r"(?m)^(?=\[\[)", text)
    out = []
    for b in blocks:
        if b.startswith("[[mapping]]"):
            b = re.sub(r"(?m)^rotation_deg = .*\n", "", b)
        out.append(b)
    toml_path.write_text("".join(out))


# at α = 0 the edges measure α·|α| (r = fθ(1 − α|α|θ²/6 + …)): α itself is known only to
# ~√σ(α|α|), about ±0.015 on these frames (measured: error 0.013, 95 % half-width 0.0125)
FTHETA = (("alpha", 0.02, 0.03, "α = 0: the edges measure α·|α|, so α is known to ~√σ"),)

EXACT_RIG = "tape_scale_tolerance = 0.0\ntable_diameter_tolerance_mm = 0.0\n"


def declare_exact_rig(toml_path: Path) -> None:
    """State in ``[setup]`` that the tape's print scale and the table's diameter are exact
    (the renderer's are), so that only the measurement's own uncertainty remains."""
    text = toml_path.read_text()
    if "\n[setup]\n" not in text:
        raise ValueError(f"{toml_path}: no [setup] table")
    toml_path.write_text(text.replace("\n[setup]\n", "\n[setup]\n" + EXACT_RIG, 1))


def build(case: Case, root: Path) -> tuple[Path, Path]:
    """Render the case's session(s); returns (session folder, truth.json)."""
    from measure import pipeline

    lens, cam = lens_for(case), camera_for(case)
    scene = Scene(pupil_offset_mm=case.pupil_offset_mm)
    bracket = (case.capture != "dng") if case.bracket is None else case.bracket
    sdir = root / "sessions" / case.name
    if case.reuse:
        # a mapping session A; the illumination session B reuses it
        adir = root / "sessions" / (case.name + "-A")
        make_session(adir, lens=lens, camera=cam, scene=scene, bracket=bracket,
                     mapping_pans_deg=case.mapping_pans, illumination_pans_deg=(),
                     seed=case.seed + 100)
        if case.exact_rig:
            declare_exact_rig(adir / "session.toml")
        if case.reuse == "results":
            res = pipeline.run(adir, out=root / "out" / (case.name + "-A"), use_cache=False)
            if res.exit_code != 0:
                raise RuntimeError(f"reuse source failed: {res.error_line}")
            target = (root / "out" / (case.name + "-A") / "results.json")
        else:
            target = adir
        rel = Path("..") / target.relative_to(root / "sessions") if target.is_relative_to(
            root / "sessions") else Path("../..") / target.relative_to(root)
        reuse = {"mapping": rel.as_posix()}
        if case.reuse_response:
            reuse["response"] = f"../{adir.name}"
        make_session(sdir, lens=lens, camera=cam, scene=scene,
                     bracket=bracket and not case.reuse_response,
                     mapping_pans_deg=(), illumination_pans_deg=case.illum_pans,
                     seed=case.seed, reuse=reuse)
    else:
        make_session(sdir, lens=lens, camera=cam, scene=scene, bracket=bracket,
                     mapping_pans_deg=case.mapping_pans, illumination_pans_deg=case.illum_pans,
                     seed=case.seed)
    if case.drop_rotation:
        _drop_mapping_rotation(sdir / "session.toml")
    if case.exact_rig:
        declare_exact_rig(sdir / "session.toml")
    return sdir, sdir / "truth.json"


def _val(e):
    return None if e is None else e.get("value")


def _grade(out: dict, case: Case, q: str, e: dict, truth: float, scale: float,
           label: str) -> None:
    """Error, coverage and width of one estimate against its truth (``scale`` to the
    quantity's units: 1 for α, 100/truth for f in %, 100 for points)."""
    err = (e["value"] - truth) * scale
    lo, hi = e["ci95"]
    half = (hi - lo) / 2 * abs(scale)
    out["err"][q], out["w95"][q] = err, half
    if abs(err) > case.target(q):
        out["fail"].append(f"{label} error {err:+.4g} beyond the target {case.target(q):g}")
    if not lo <= truth <= hi:
        out["miss95"].append(q)
        out["fail"].append(f"{label} 95 % interval [{lo:.6g}, {hi:.6g}] misses the truth "
                           f"{truth:.6g}")
    if half > case.ceiling(q):
        out["fail"].append(f"{label} 95 % half-width {half:.4g} above the ceiling "
                           f"{case.ceiling(q):g}")


def _compare_mapping(out: dict, m: dict, tm: dict, case: Case) -> None:
    _grade(out, case, "alpha", m["alpha"], tm["alpha"], 1.0, "alpha")
    _grade(out, case, "f_pct", m["focal_length_mm"], tm["focal_length_mm"],
           100.0 / tm["focal_length_mm"], "f (%)")
    if (m.get("c_mm") is None) != (tm["c_mm"] is None):
        out["fail"].append(f"c_mm null mismatch (got {_val(m.get('c_mm'))}, "
                           f"truth {tm['c_mm']})")
    sq, tsq = m["compression_90"]["square"], tm["compression_90"]["square"]
    if (sq is None) != (tsq is None):
        out["fail"].append(f"square null mismatch (got {_val(sq)}, truth {tsq})")
    elif sq is not None:
        _grade(out, case, "square_pts", sq, tsq, 100.0, "square (pts)")


def _compare_illumination(out: dict, il: dict, ti: dict, case: Case) -> None:
    for ang in ANGLES:
        e, t = il["relative"].get(ang), ti["relative"].get(ang)
        if (e is None) != (t is None):
            msg = f"RI{ang} null mismatch (got {_val(e)}, truth {t}"
            if e is not None:   # how right the value is all the same (the lens's F)
                f_true = float(lens_for(case).relative_illumination(float(ang) * DEG))
                msg += f"; F({ang}°) = {f_true:.3f}: {100 * (e['value'] - f_true):+.2f} pts"
            out["fail"].append(msg + ")")
        elif e is not None:
            _grade(out, case, f"ri{ang}_pts", e, t, 100.0, f"RI{ang} (pts)")
    vals = [(int(a), il["relative"][a]["value"]) for a in ANGLES
            if il["relative"].get(a) is not None]
    for (a0, v0), (a1, v1) in itertools.pairwise(vals):
        if v1 > v0 + 1e-9:  # the lenses of the sweep fall off monotonically
            out["fail"].append(f"RI{a1} = {v1:.4f} above RI{a0} = {v0:.4f}")
    out["err"]["reach"] = (il.get("reach_deg", float("nan")), ti["reach_deg"])


def compare(doc: dict, truth: dict, case: Case) -> dict:
    """Errors, nulls, coverage and widths of one results.json against its truth.json."""
    out: dict = {"fail": [], "miss95": [], "err": {}, "w95": {}}
    want_map = bool(case.mapping_pans) and not case.reuse
    m = doc.get("mapping")
    if want_map:
        if m is None:
            out["fail"].append("mapping block missing")
        else:
            _compare_mapping(out, m, truth["mapping"], case)
    elif m is not None and not case.reuse:
        out["fail"].append("mapping block without mapping images")
    if case.illum_pans:
        il = doc.get("illumination")
        if il is None:
            out["fail"].append("illumination block missing")
        else:
            _compare_illumination(out, il, truth["illumination"], case)
    return out


def run_case(case: Case, root: Path) -> dict:
    from measure import pipeline

    t0 = time.perf_counter()
    rec: dict = {"case": case.name, "fail": [], "miss95": [], "err": {}, "w95": {}}
    try:
        sdir, tpath = build(case, root)
        t1 = time.perf_counter()
        res = pipeline.run(sdir, out=root / "out" / case.name, use_cache=False)
        rec["t_render_s"], rec["t_run_s"] = t1 - t0, time.perf_counter() - t1
        doc = json.loads((root / "out" / case.name / "results.json").read_text())
        truth = json.loads(tpath.read_text())
        rec["exit"] = res.exit_code
        rec["stages"] = doc["stages"]
        if res.exit_code != 0:
            rec["fail"].append(f"exit {res.exit_code}: {res.error_line}")
        for st, v in doc["stages"].items():
            if v.startswith("failed"):
                rec["fail"].append(f"stage {st} {v}")
        rec.update({k: (rec[k] + v if isinstance(v, list) else v)
                    for k, v in compare(doc, truth, case).items()})
    except Exception as exc:  # a crash is the finding: record it, keep sweeping
        rec["fail"].append(f"CRASH {type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
        rec["trace"] = traceback.format_exc(limit=6)
        rec.setdefault("t_run_s", time.perf_counter() - t0)
    return rec


def _fmt(rec: dict) -> str:
    e = rec["err"]

    def g(k, fmt):
        return format(e[k], fmt) if k in e else "   -  "
    ri = " ".join(g(f"ri{a}_pts", "+6.2f") for a in ANGLES)
    status = "FAIL" if rec["fail"] else "ok  "
    t = rec.get("t_render_s", 0.0), rec.get("t_run_s", 0.0)
    line = (f"{status} {rec['case']:<28} dα={g('alpha', '+.5f')} df%={g('f_pct', '+.3f')} "
            f"dsq={g('square_pts', '+.2f')} dRI[80/88/90/100]={ri} "
            f"t={t[0]:.0f}+{t[1]:.0f}s")
    if "reach" in e:
        line += f" reach={e['reach'][0]:.1f}/{e['reach'][1]:.1f}°"
    if rec["miss95"]:
        line += f" miss95={','.join(rec['miss95'])}"
    if rec["fail"]:
        line += "\n      -> " + "; ".join(rec["fail"])
    return line


def grid() -> list[Case]:
    """The sweep grid (names are stable; ``--only`` selects by substring)."""
    C = []
    for a in (-0.3, 0.0, 0.2, 0.46, 0.7):
        C.append(Case(f"alpha{a:+g}", alpha=a, limits=FTHETA if a == 0 else ()))
    for stop in (90.0, 91.0, 92.0, 100.0, 110.0):
        C.append(Case(f"stop{stop:g}", stop_deg=stop))
    C.append(Case("stop110-alpha-0.3", stop_deg=110.0, alpha=-0.3))
    C.append(Case("stop110-alpha0.7", stop_deg=110.0, alpha=0.7))
    for cap in ("dng", "tiff16", "scan16"):
        C.append(Case(f"capture-{cap}", capture=cap, **(RAW if cap == "dng" else {})))
    # the raw green plane is half resolution: at 1000×656 the squares are too small
    C.append(Case("capture-dng-small", capture="dng"))
    for r in (-5.0, 5.0):
        C.append(Case(f"roll{r:+g}", roll_deg=r))
    C.append(Case("offset+20+20", offset_px=(20.0, 20.0)))
    C.append(Case("offset-20-15", offset_px=(-20.0, -15.0)))
    C.append(Case("offset+20-20-roll+5", offset_px=(20.0, -20.0), roll_deg=5.0))
    C.append(Case("cut-topbottom", circle_scale=1.35))
    C.append(Case("cut-sides", circle_scale=1.7))
    C.append(Case("cut-sides-stop110", circle_scale=1.7, stop_deg=110.0))
    C.append(Case("cut-topbottom-dng-roll-5", circle_scale=1.35, capture="dng", roll_deg=-5.0,
                  **RAW))
    for d in (-30.0, 30.0):
        C.append(Case(f"pupil{d:+g}", pupil_offset_mm=d))
    C.append(Case("pupil+30-stop110", pupil_offset_mm=30.0, stop_deg=110.0))
    C.append(Case("mapping3-rot", mapping_pans=(-30.0, 0.0, 30.0)))
    C.append(Case("mapping3-norot", mapping_pans=(-30.0, 0.0, 30.0), drop_rotation=True))
    C.append(Case("mapping1-norot", drop_rotation=True))
    C.append(Case("bracket-only", mapping_pans=(), illum_pans=()))
    C.append(Case("mapping-only", illum_pans=()))
    C.append(Case("mapping-only-dng", illum_pans=(), capture="dng", **RAW))
    C.append(Case("reuse-results", reuse="results"))
    C.append(Case("reuse-folder", reuse="folder"))
    C.append(Case("reuse-folder-and-response", reuse="folder", reuse_response=True))
    C.append(Case("reuse-folder-dng", reuse="folder", capture="dng", **RAW))
    C.append(Case("combo-scan16-roll-offset-cut", capture="scan16", roll_deg=-4.0,
                  offset_px=(-12.0, 9.0), circle_scale=1.3, stop_deg=100.0, alpha=0.2))
    C.append(Case("dng-sinh", capture="dng", alpha=-0.3, **RAW))
    C.append(Case("dng-sinh-pupil-30", capture="dng", alpha=-0.3, pupil_offset_mm=-30.0, **RAW))
    C.append(Case("combo-jpeg-sinh-pupil", alpha=-0.3, pupil_offset_mm=-30.0,
                  roll_deg=3.0, offset_px=(15.0, -7.0)))
    C.append(Case("combo-dng-sinh-pupil", capture="dng", alpha=-0.3, pupil_offset_mm=-30.0,
                  roll_deg=3.0, offset_px=(15.0, -7.0), **RAW))
    return C


def main(argv: list[str] | None = None,
         printer: Callable[[str], None] = lambda s: print(s, flush=True)) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=Path("/tmp/sweep"))
    p.add_argument("--only", nargs="*", default=None, help="case-name substrings")
    p.add_argument("--list", action="store_true")
    p.add_argument("--json", type=Path, default=None, help="write the records here")
    p.add_argument("--shard", type=int, nargs=2, default=(0, 1), metavar=("I", "N"),
                   help="run every N-th case starting at I (parallel sweeps)")
    args = p.parse_args(argv)
    cases = grid()
    if args.only:
        cases = [c for c in cases if any(s in c.name for s in args.only)]
    cases = cases[args.shard[0]::args.shard[1]]
    if args.list:
        for c in cases:
            printer(c.name)
        return 0
    args.root.mkdir(parents=True, exist_ok=True)
    recs = []
    for c in cases:
        rec = run_case(c, args.root)
        recs.append(rec)
        printer(_fmt(rec))
    bad = [r for r in recs if r["fail"]]
    printer(f"\n{len(recs) - len(bad)}/{len(recs)} cases pass (targets {TARGETS}; "
            f"95 % half-width ceilings {WIDTH_CEILINGS})")
    for key in ("alpha", "f_pct", "square_pts", "ri80_pts", "ri88_pts", "ri90_pts",
                "ri100_pts"):
        vals = sorted(abs(r["err"][key]) for r in recs if key in r["err"])
        wid = sorted(r["w95"][key] for r in recs if key in r.get("w95", {}))
        if vals:
            printer(f"  |{key}|: median {vals[len(vals) // 2]:.3g}, max {vals[-1]:.3g}; "
                    f"95 % half-width median {wid[len(wid) // 2]:.3g}, max {wid[-1]:.3g} "
                    f"(n={len(vals)})")
    n_miss = sum(len(r["miss95"]) for r in recs)
    printer(f"  truth outside ci95: {n_miss} quantities")
    for r in bad:
        printer(f"FAILED {r['case']}: " + "; ".join(r["fail"]))
    if args.json:
        args.json.write_text(json.dumps(recs, indent=1, default=str))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
