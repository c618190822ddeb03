"""Batch throughput on Dask: N small sessions on 1 worker against 2 workers.

Prints, for each worker count: the LocalCluster's start time, the batch's wall time, the
speed-up over one worker, the sessions' own run times (the pipeline's ``total``, measured
inside the task), and the Dask overhead per task:

* in the task: ``task_time_s − run_time_s`` (loading the manifest, the call, the row);
* around it: (wall × workers − Σ task_time_s) / N, what scheduling, transfer and idle
  workers cost per task (on one worker: the gaps between tasks).

Each worker count writes a fresh output folder (nothing cached). The sessions are the
tests' small units (500 × 328 px DNG, one tape and three wall images), rendered once
into ``--root``. ``python benchmarks/bench_batch.py [--sessions 24] [--workers 1 2]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import time
from dataclasses import replace
from pathlib import Path

KNOTS = ((0.0, 1.0), (40.0, 0.994), (60.0, 0.98), (80.0, 0.95), (88.0, 0.91), (90.0, 0.90),
         (96.0, 0.87))


def render(root: Path, n: int) -> list[Path]:
    """n small units (rendered only where absent)."""
    from measure.synth import D1_CAMERA, Lens, Scene, make_session

    lens = Lens(name="Bench 8mm", f_mm=7.958, alpha=0.46, field_stop_deg=95.0, f_number=5.6,
                illumination_knots=KNOTS)
    camera = replace(D1_CAMERA, width_px=500, height_px=328, pixel_pitch_mm=0.0472,
                     capture="dng")
    folders = []
    for i in range(n):
        folder = root / "sessions" / f"unit-{i:02d}"
        if not (folder / "truth.json").is_file():
            make_session(folder, lens=lens, camera=camera, scene=Scene(), bracket=False,
                         illumination_pans_deg=(-40.0, 0.0, 40.0), seed=1000 + i)
        folders.append(folder)
    return folders


def one(sessions: list[Path], out: Path, workers: int) -> dict:
    import measure
    from measure.batch.cluster import open_client

    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    with open_client(workers=workers) as client:
        t_start = time.perf_counter() - t0
        t1 = time.perf_counter()
        frame = measure.batch(sessions, out=out, client=client, progress=False)
        wall = time.perf_counter() - t1
    bad = frame[frame["status"] != "ok"]
    if len(bad):
        raise SystemExit(f"{len(bad)} sessions failed: {bad['error'].iloc[0]}")
    run = frame["run_time_s"].to_numpy(float)
    task = frame["task_time_s"].to_numpy(float)
    n = len(frame)
    return {"workers": workers, "start_s": t_start, "wall_s": wall, "n": n,
            "run_median_s": statistics.median(run), "run_sum_s": float(run.sum()),
            "in_task_s": float(statistics.median(task - run)),
            "around_task_s": (wall * workers - float(task.sum())) / n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=24)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--root", type=Path, default=Path("/tmp/measure-bench-batch"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    sessions = render(args.root, args.sessions)
    print(f"{len(sessions)} sessions in {args.root / 'sessions'} "
          f"(rendered/found in {time.perf_counter() - t0:.0f} s); cores {os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    rows = []
    for w in args.workers:
        rows.append(one(sessions, args.root / f"out-{w}w", w))
        r = rows[-1]
        print(f"  {w} worker(s): cluster start {r['start_s']:.1f} s, batch wall "
              f"{r['wall_s']:.1f} s, load average now {os.getloadavg()[0]:.1f}", flush=True)
    base = rows[0]["wall_s"]  # speed-up against the first worker count given
    print("\n| workers | wall (s) | speed-up | session run, median (s) | Σ runs (s) | "
          "overhead in task (s) | overhead around task (s/task) | overhead / run |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        over = r["in_task_s"] + r["around_task_s"]
        print(f"| {r['workers']} | {r['wall_s']:.1f} | {base / r['wall_s']:.2f} | "
              f"{r['run_median_s']:.2f} | {r['run_sum_s']:.1f} | {r['in_task_s']:.3f} | "
              f"{r['around_task_s']:.3f} | {over / r['run_median_s']:.1%} |")


if __name__ == "__main__":
    main()
