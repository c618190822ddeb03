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
    p.add_argument("--baseline", metavar="TREE", default=None,
                   help="also measure the source tree TREE (a checkout holding measure/) the "
                        "same way, alternating with this one: before and after side by side")
    p.add_argument("--scale", action="store_true",
                   help="time and peak memory of fresh `measure run` processes on the same "
                        "session rendered at 2.7, 6, 12 and 24 MP (raw DNG, 2 mapping and 18 "
                        "wall pictures; --quick: 0.5 to 4 MP and 6 walls), and the exponent "
                        "of time against pixels")
    p.add_argument("--scale-sessions", metavar="DIR", default=None,
                   help="with --scale: keep the rendered sessions in DIR and reuse those "
                        "already there (rendering 24 MP takes longer than measuring it)")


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


# --------------------------------------------------------------------------- fresh processes
#: a fresh interpreter that imports the decoders and reads every image of a session once
#: (the same threaded reading the pipeline uses), then exits: the process decode floor
_FLOOR_SCRIPT = """
import sys
from measure.session import load_session
try:
    from measure.store import ImageStore
except ImportError:  # a tree from before the layout move
    from measure.pipeline import ImageStore
s = load_session(sys.argv[1])
store = ImageStore()
store.load(s.bracket, ("green", "red", "blue"), label="bracket")
store.load(s.mapping, ("green", "red", "blue"), label="mapping")
store.load(s.illumination, ("green",), label="illumination")
"""

#: in one process: the in-process decode floor, then a cold run (JSON on stdout)
_IN_PROCESS_SCRIPT = """
import json, sys, time
from measure import pipeline
from measure.session import load_session
try:
    from measure.store import ImageStore
except ImportError:
    from measure.pipeline import ImageStore
s = load_session(sys.argv[1])
floors = []
for _ in range(2):
    store = ImageStore()
    t0 = time.perf_counter()
    store.load(s.bracket, ("green", "red", "blue"), label="bracket")
    store.load(s.mapping, ("green", "red", "blue"), label="mapping")
    store.load(s.illumination, ("green",), label="illumination")
    floors.append(time.perf_counter() - t0)
del store
t0 = time.perf_counter()
r = pipeline.run(sys.argv[1], out=sys.argv[2], use_cache=False)
cold = time.perf_counter() - t0
print(json.dumps({"floor_s": min(floors), "cold_s": cold, "stages_s": r.timings_s,
                  "results": r.results}))
"""


@dataclass(frozen=True)
class ProcessRun:
    """One child process: wall seconds (from this side), CPU seconds (user + system, with
    its waited-for children), peak RSS (MB), exit code. On a shared machine the CPU time
    is the steadier figure."""

    wall_s: float
    peak_rss_mb: float
    returncode: int
    stdout: str
    cpu_s: float = math.nan


def _child(argv: list[str], tree: Path | None = None) -> ProcessRun:
    """Run ``argv`` as a child (with ``tree`` first on PYTHONPATH), timing it from here and
    reading its own peak resident memory from ``wait4``."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env,
                            cwd=tempfile.gettempdir(), text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return ProcessRun(wall, usage.ru_maxrss / 1024.0, proc.returncode, out,
                      usage.ru_utime + usage.ru_stime)


def _measure_run(sdir: Path, out: Path, tree: Path | None, *, cache: bool) -> ProcessRun:
    argv = [sys.executable, "-m", "measure.cli", "run", str(sdir), "--out", str(out), "-q"]
    return _child(argv + ([] if cache else ["--no-cache"]), tree)


def _stage_shares(out: Path) -> dict[str, float]:
    """Each stage's seconds from the run's results.json (timings_s)."""
    try:
        doc = json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        return {}
    return {k: float(v) for k, v in (doc.get("timings_s") or {}).items()}


def process_figures(sdir: Path, work: Path, tree: Path | None, tag: str) -> dict:
    """Fresh processes on one session: the decode floor, a cold ``measure run``, two
    cached re-runs, and the in-process floor and cold run, for the tree ``tree``."""
    floors = [_child([sys.executable, "-c", _FLOOR_SCRIPT, str(sdir)], tree) for _ in range(2)]
    floor = min(f.wall_s for f in floors)
    out = work / f"proc-{tag}"
    shutil.rmtree(out, ignore_errors=True)
    cold = _measure_run(sdir, out, tree, cache=True)
    stages = _stage_shares(out)
    cached = min((_measure_run(sdir, out, tree, cache=True) for _ in range(2)),
                 key=lambda r: r.wall_s)
    inproc = _child([sys.executable, "-c", _IN_PROCESS_SCRIPT, str(sdir),
                     str(work / f"inproc-{tag}")], tree)
    ip = json.loads(inproc.stdout.strip().splitlines()[-1]) if inproc.returncode == 0 else {}
    return {"process_floor_s": floor, "process_cold_s": cold.wall_s,
            "process_floor_cpu_s": min(f.cpu_s for f in floors), "process_cold_cpu_s": cold.cpu_s,
            "process_cached_cpu_s": cached.cpu_s,
            "process_cold_rc": cold.returncode, "process_peak_rss_mb": cold.peak_rss_mb,
            "process_stages_s": stages, "process_cached_s": cached.wall_s,
            "cached_stages": _stage_shares(out),
            "in_process_floor_s": ip.get("floor_s", math.nan),
            "in_process_cold_s": ip.get("cold_s", math.nan),
            "in_process_stages_s": ip.get("stages_s", {}),
            "results": ip.get("results")}


def _compile_package(tree: Path | None) -> None:
    """The package's modules compiled to bytecode, as ``pip install`` leaves them.

    A fresh process is timed as a user's installed copy runs it. Without the ``.pyc``
    files (an editable checkout under ``PYTHONDONTWRITEBYTECODE=1``, as on the project's
    machine) every run compiles the package's ~150 modules from source again, measured at
    0.3–0.4 s of CPU a run, which no user pays."""
    import compileall

    root = (tree / "measure") if tree is not None else Path(__file__).resolve().parent
    compileall.compile_dir(str(root), quiet=2)


#: rounds of :func:`process_figures` per tree, the trees alternating within each round
PROCESS_ROUNDS = 2


def alternated_process_figures(sdir: Path, work: Path, trees: dict,
                               rounds: int = PROCESS_ROUNDS) -> dict[str, dict]:
    """:func:`process_figures` for every tree, ``rounds`` times with the trees taking turns
    (so a shared machine's load falls on both alike); per tree, the round whose fresh cold
    run was fastest (each round's figures kept together, ratios to the floors measured
    beside them). ``rounds_cold_s`` lists every round's cold process, wall seconds."""
    runs: dict[str, list[dict]] = {name: [] for name in trees}
    for tree in trees.values():
        _compile_package(tree)
    for _ in range(rounds):
        for name, tree in trees.items():
            runs[name].append(process_figures(sdir, work, tree, name.replace(" ", "-")))
    best = {}
    for name, rs in runs.items():
        best[name] = dict(min(rs, key=lambda f: f["process_cold_s"]),
                          rounds_cold_s=[f["process_cold_s"] for f in rs])
    return best


def _shares(stages: dict) -> str:
    total = stages.get("total") or sum(v for k, v in stages.items() if k != "total") or math.nan
    return ", ".join(f"{k} {v:.2f} s ({100 * v / total:.0f} %)" for k, v in stages.items()
                     if k != "total")


def print_process_figures(figs: dict[str, dict]) -> None:
    """The cold run against both decode floors, and the cached re-run, per tree."""
    print("\n== cold run against its decode floor (fresh processes; wall seconds; per tree "
          "the fastest of the alternated rounds)")
    names = list(figs)
    print(f"  {'':<34}" + "".join(f"{n:>16}" for n in names))

    def row(label, fn):
        print(f"  {label:<34}" + "".join(f"{fn(figs[n]):>16}" for n in names))

    row("process decode floor", lambda f: f"{f['process_floor_s']:.2f} s")
    row("fresh `measure run` (cold)", lambda f: f"{f['process_cold_s']:.2f} s")
    row("  = × process floor", lambda f: f"{f['process_cold_s'] / f['process_floor_s']:.2f} ×")
    row("in-process decode floor", lambda f: f"{f['in_process_floor_s']:.2f} s")
    row("in-process cold run", lambda f: f"{f['in_process_cold_s']:.2f} s")
    row("  = × in-process floor",
        lambda f: f"{f['in_process_cold_s'] / f['in_process_floor_s']:.2f} ×")
    row("  CPU: floor / cold (user+sys)",
        lambda f: f"{f['process_floor_cpu_s']:.2f} / {f['process_cold_cpu_s']:.1f} s")
    # no scheduling beats the cold run's CPU spread evenly over the cores: the bound a
    # ratio target needs the CPU work itself cut below
    cores = os.cpu_count() or 1
    row(f"  CPU ÷ {cores} cores = × process floor",
        lambda f: f"{f['process_cold_cpu_s'] / cores / f['process_floor_s']:.2f} ×")
    row("cached re-run, fresh process", lambda f: f"{f['process_cached_s']:.2f} s")
    row("  CPU of the cached re-run", lambda f: f"{f['process_cached_cpu_s']:.2f} s")
    row("  = % of the cold process",
        lambda f: f"{100 * f['process_cached_s'] / f['process_cold_s']:.1f} %")
    row("peak memory, cold process", lambda f: f"{f['process_peak_rss_mb']:.0f} MB")
    row("cold process, every round", lambda f: " ".join(
        f"{x:.1f}" for x in f.get("rounds_cold_s", [f["process_cold_s"]])) + " s")
    for n in names:
        print(f"  stages [{n}], cold process: {_shares(figs[n]['process_stages_s'])}")
        print(f"  stages [{n}], in-process:   {_shares(figs[n]['in_process_stages_s'])}")
        cached = figs[n]["cached_stages"]
        print(f"  stages [{n}], cached:       " + (_shares(cached) if len(cached) > 1 else
                                                 f"replayed, {cached.get('total', math.nan):.2f} s"
                                                 " in the run itself"))


# --------------------------------------------------------------------------- scale
#: megapixels of the scale series (24 MP: 6048 × 4024) and, with --quick, a smaller one
SCALE_MP = (2.7, 6.0, 12.0, 24.0)
SCALE_MP_QUICK = (0.5, 1.0, 2.0, 4.0)


def _scale_size(mp: float) -> tuple[int, int]:
    """Width and height (even, 3:2 like 6048 × 4024) of an ``mp`` megapixel frame."""
    if mp == 24.0:
        return 6048, 4024
    h = math.sqrt(mp * 1e6 / 1.503)
    return int(round(1.503 * h / 2) * 2), int(round(h / 2) * 2)


def render_scale_session(sdir: Path, width_px: int, height_px: int, *, pans: int,
                         seed: int = 0) -> Path:
    """The scale series' session at one size, rendered into ``sdir`` unless ``sdir`` already
    holds it complete (its truth.json, written last, with this size, seed and image count):
    raw DNG, 2 mapping and ``pans`` wall pictures, no bracket (raw is linear). The sensor
    keeps its size (the pitch shrinks with the pixel count). Rendered on one BLAS thread:
    its (N, 3) @ (3, k) products cost 6-12× the CPU on two threads, for nothing."""
    from threadpoolctl import threadpool_limits

    if _rendered(sdir, width_px, height_px, images=2 + pans, seed=seed):
        return sdir
    shutil.rmtree(sdir, ignore_errors=True)
    with threadpool_limits(1):
        _make_scale_session(sdir, width_px, height_px, pans=pans, seed=seed)
    return sdir


def _make_scale_session(sdir: Path, width_px: int, height_px: int, *, pans: int,
                        seed: int) -> None:
    from measure import synth

    synth.make_session(sdir, lens=synth.Lens(),
                       camera=synth.Camera(capture="dng", width_px=width_px,
                                           height_px=height_px,
                                           pixel_pitch_mm=0.0118 * 2000 / width_px),
                       scene=synth.Scene(), bracket=False, mapping_pans_deg=(0.0, 35.0),
                       illumination_pans_deg=[round(-85 + 170 * i / (pans - 1), 3)
                                              for i in range(pans)], seed=seed)


def _rendered(sdir: Path, width_px: int, height_px: int, *, images: int, seed: int) -> bool:
    try:
        doc = json.loads((sdir / "truth.json").read_text())
        cam = doc["camera"]
        return (doc.get("seed") == seed and len(doc["images"]) == images
                and (cam["width_px"], cam["height_px"]) == (width_px, height_px))
    except (OSError, ValueError, KeyError, TypeError):
        return False


class TreeMemory:
    """Peak memory of this process's descendants (a ``measure run`` child and the figure
    workers it forks), sampled from /proc every ``interval_s`` while in the ``with`` block.

    ``peak_pss_mb``: the largest sum of the processes' proportional set sizes (a page
    shared by k processes counts 1/k in each: what the tree holds); ``peak_rss_mb``: the
    largest sum of their resident sets (shared pages counted in each: an upper bound);
    ``processes``: the most processes seen at once. Processes that were already running
    when the block began (another test's worker, say) are not counted. Linux only (NaN
    elsewhere).
    """

    def __init__(self, interval_s: float = 0.1):
        import threading

        self.interval_s = interval_s
        self.peak_pss_mb = self.peak_rss_mb = math.nan
        self.processes = 0
        self._before: set[int] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def __enter__(self) -> TreeMemory:
        if os.path.exists("/proc/self/smaps_rollup"):
            self.peak_pss_mb = self.peak_rss_mb = 0.0
            self._before = set(_descendants(os.getpid()))
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _sample(self) -> None:
        me = os.getpid()
        while not self._stop.wait(self.interval_s):
            pids = [p for p in _descendants(me) if p not in self._before]
            sizes = [_rollup_kb(pid) for pid in pids]
            self.processes = max(self.processes, len(pids))
            self.peak_pss_mb = max(self.peak_pss_mb, sum(s[0] for s in sizes) / 1024.0)
            self.peak_rss_mb = max(self.peak_rss_mb, sum(s[1] for s in sizes) / 1024.0)


def _descendants(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (from /proc/*/stat's parent ids)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], list(children.get(pid, ()))
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, ()))
    return out


def _rollup_kb(pid: int) -> tuple[int, int]:
    """(Pss, Rss) of one process in kB from /proc/PID/smaps_rollup; (0, 0) once it is gone."""
    pss = rss = 0
    try:
        with open(f"/proc/{pid}/smaps_rollup") as fh:
            for line in fh:
                if line.startswith("Pss:"):
                    pss = int(line.split()[1])
                elif line.startswith("Rss:"):
                    rss = int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return pss, rss


def scale_series(work: Path, *, quick: bool, seed: int = 0, pans: int | None = None,
                 trees: dict[str, Path | None] | None = None,
                 sessions: Path | None = None) -> dict[str, list[dict]]:
    """Render the same session at each size (:func:`render_scale_session`) and time a fresh
    cold ``measure run`` on it, with its peak memory: the run's own (``wait4``) and its
    process tree's, figure workers included (:class:`TreeMemory`). ``sessions``: a folder
    where the rendered sessions are kept and reused (rendering 24 MP takes far longer than
    measuring it); default: rendered in ``work`` and removed."""
    pans = pans or (6 if quick else 18)
    rows: dict[str, list[dict]] = {}
    for mp in (SCALE_MP_QUICK if quick else SCALE_MP):
        w, h = _scale_size(mp)
        sdir = (sessions or work) / f"scale-{w}x{h}-{pans}w-seed{seed}"
        t0 = time.perf_counter()
        render_scale_session(sdir, w, h, pans=pans, seed=seed)
        t_render = time.perf_counter() - t0
        for name, tree in (trees or {"this tree": None}).items():
            out = work / f"scale-out-{w}x{h}-{len(rows)}"
            floor = _child([sys.executable, "-c", _FLOOR_SCRIPT, str(sdir)], tree).wall_s
            with TreeMemory() as mem:
                run = _measure_run(sdir, out, tree, cache=False)
            row = {"mp": w * h / 1e6, "width_px": w, "height_px": h, "images": 2 + pans,
                   "time_s": run.wall_s, "cpu_s": run.cpu_s, "returncode": run.returncode,
                   "peak_rss_mb": run.peak_rss_mb, "tree_peak_pss_mb": mem.peak_pss_mb,
                   "tree_peak_rss_mb": mem.peak_rss_mb, "tree_processes": mem.processes,
                   "floor_s": floor, "stages_s": _stage_shares(out), "render_s": t_render}
            rows.setdefault(name, []).append(row)
            print(f"  [{name}] {w}×{h} ({w * h / 1e6:5.1f} MP, {2 + pans} images): "
                  f"{run.wall_s:7.2f} s, CPU {run.cpu_s:.1f} s (floor {floor:.2f} s), "
                  f"peak {run.peak_rss_mb:6.0f} MB (tree of {mem.processes}: PSS "
                  f"{mem.peak_pss_mb:.0f} MB, RSS {mem.peak_rss_mb:.0f} MB), "
                  f"exit {run.returncode}; " + _shares(row["stages_s"]), flush=True)
            shutil.rmtree(out, ignore_errors=True)
        if sessions is None:
            shutil.rmtree(sdir, ignore_errors=True)
    return rows


def time_exponent(rows: list[dict], key: str = "time_s") -> float:
    """Least-squares slope of log(time) (``key``: wall "time_s" or "cpu_s") against
    log(pixels)."""
    import numpy as np

    ok = [r for r in rows if r["returncode"] == 0 and r[key] > 0]
    if len(ok) < 2:
        return math.nan
    x = np.log([r["mp"] for r in ok])
    y = np.log([r[key] for r in ok])
    return float(np.polyfit(x, y, 1)[0])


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
        trees = {"this tree": None}
        if args.baseline:
            trees = {"baseline": Path(args.baseline).resolve(), "this tree": None}
        if args.scale:
            return _run_scale(args, out, work, trees)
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
        print(f"  peak memory (cold run) {rss:8.0f} MB" + (
            f"  (largest figure worker {rss_child:.0f} MB, mostly pages shared with the run)"
            if rss_child > 0 else "  (figures drawn in the run's process: no worker)"))
        print("  default errors: " + ", ".join(f"{k} {v:.4g}" for k, v in err.items()))
        summary = {"decode_floor_s": floor, "cold_s": t_cold, "warm_s": t_warm,
                   "one_changed_s": t_one, "peak_rss_mb": rss,
                   "peak_rss_figure_worker_mb": rss_child, "errors": err,
                   "stages_cold": cold.timings_s, "n_images": n_images, "sweeps": {}}

        figs = alternated_process_figures(sdir, work, trees)
        print_process_figures(figs)
        for name, f in figs.items():
            if f.get("results"):
                print(f"  errors [{name}]: " + ", ".join(
                    f"{k} {v:.4g}" for k, v in _errors(f["results"], truth).items()))
        summary["process"] = {n: {k: v for k, v in f.items() if k != "results"}
                              for n, f in figs.items()}

        if not args.no_sweeps:
            _run_sweeps(args, sdir, truth, session, work, summary, out)
        from measure.results import atomic_write_json

        atomic_write_json(out / "bench.json", summary)
        print(f"figures: {out / 'bench.json'}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def _run_sweeps(args, sdir: Path, truth: dict, session, work: Path, summary: dict,
                out: Path) -> None:
    """The accuracy knobs' sweeps: each setting's stage time and error, the Pareto front,
    and whether the default lies on it (into ``summary["sweeps"]`` and pareto.png)."""
    from measure import pipeline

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


def _run_scale(args, out: Path, work: Path, trees: dict) -> int:
    """``measure bench --scale``: the scale series, its exponent, bench-scale.json."""
    from measure.results import atomic_write_json

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; fresh `measure run` processes, raw DNG", flush=True)
    rows = scale_series(work, quick=args.quick, seed=args.seed, trees=trees,
                        sessions=Path(args.scale_sessions) if args.scale_sessions else None)
    summary = {}
    for name, rs in rows.items():
        k, k_cpu = time_exponent(rs), time_exponent(rs, "cpu_s")
        peak = max((r["peak_rss_mb"] for r in rs), default=math.nan)
        tree = max((r["tree_peak_pss_mb"] for r in rs), default=math.nan)
        print(f"  [{name}] wall time ∝ pixels^{k:.2f}, CPU time ∝ pixels^{k_cpu:.2f}, from "
              f"{rs[0]['mp']:.1f} to {rs[-1]['mp']:.1f} MP; largest peak memory {peak:.0f} MB "
              f"(the run), {tree:.0f} MB (its process tree, PSS)")
        summary[name] = {"rows": rs, "exponent": k, "exponent_cpu": k_cpu, "peak_rss_mb": peak,
                         "tree_peak_pss_mb": tree}
    atomic_write_json(out / "bench-scale.json", summary)
    print(f"figures: {out / 'bench-scale.json'}")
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
