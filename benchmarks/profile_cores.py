"""Where a cold run's time goes on the cores: per stage, its wall time, the CPU of all the
process's threads in it, and the cores busy (CPU ÷ wall).

A ratio target (issue 14: a fresh run at most 4× its decode floor) is out of reach of any
scheduling when the CPU work spread evenly over the cores already exceeds it; and a stage
that keeps about one core busy is serial by its dependencies, whatever the thread count.
This prints both, for one cold run of a session in this (fresh) interpreter: every thread
of the process is sampled from ``/proc/self/task/*/stat`` every 10 ms, and the stages'
start and end are taken from the pipeline's ledger. Child processes (lensfun's camera
lookup) are counted apart.

Run:  python benchmarks/profile_cores.py SESSION [--floor-s 0.77]

``--floor-s``: the process decode floor of ``measure bench --session SESSION`` (to print
the ratios); without it only seconds are printed.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path

_T0 = time.perf_counter()
_HZ = os.sysconf("SC_CLK_TCK")


def _task_cpu_s(own: int) -> float:
    """CPU seconds (user + system) of every thread of this process but ``own``."""
    total = 0.0
    for tid in os.listdir("/proc/self/task"):
        if int(tid) == own:
            continue
        try:
            with open(f"/proc/self/task/{tid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:                 # the thread ended between listing and reading
            continue
        total += (int(fields[11]) + int(fields[12])) / _HZ
    return total


class _Sampler(threading.Thread):
    """(time, CPU of the other threads, ended threads' CPU folded in) every 10 ms."""

    def __init__(self):
        super().__init__(daemon=True, name="profile-cores")
        self.samples: list[tuple[float, float]] = []
        self.stop = threading.Event()
        self._peak = 0.0

    def run(self) -> None:
        own = threading.get_native_id()
        while not self.stop.is_set():
            # a thread that ends takes its CPU with it from /proc/self/task: the process
            # total (getrusage) less this thread's own keeps the sum monotone
            proc = resource.getrusage(resource.RUSAGE_SELF)
            mine = time.thread_time()
            cpu = max(proc.ru_utime + proc.ru_stime - mine, _task_cpu_s(own), self._peak)
            self._peak = cpu
            self.samples.append((time.perf_counter() - _T0, cpu))
            time.sleep(0.01)

    def cpu_between(self, t0: float, t1: float) -> float:
        """CPU seconds of the run's threads between two times (the nearest samples)."""
        def at(t):
            return min(self.samples, key=lambda s: abs(s[0] - t))[1]
        return at(t1) - at(t0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--floor-s", type=float, default=None,
                    help="the process decode floor (measure bench), for the ratios")
    args = ap.parse_args(argv)
    sampler = _Sampler()
    sampler.start()
    from measure import pipeline

    spans: list[tuple[str, float, float]] = []
    attempt = pipeline._Ledger.attempt

    def timed(self, name, fn):
        t0 = time.perf_counter() - _T0
        try:
            return attempt(self, name, fn)
        finally:
            spans.append((name, t0, time.perf_counter() - _T0))

    pipeline._Ledger.attempt = timed
    t_run = time.perf_counter() - _T0
    with tempfile.TemporaryDirectory() as out:
        result = pipeline.run(args.session, out, use_cache=False)
    t_end = time.perf_counter() - _T0
    time.sleep(0.03)
    sampler.stop.set()
    sampler.join()
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"session {args.session} (exit {result.exit_code}); {os.cpu_count()} cores; "
          f"seconds from this interpreter's first line")
    print(f"  {'part':<22}{'from':>7}{'wall':>8}{'CPU':>8}{'cores':>7}")
    first, last = (spans[0][1], spans[-1][2]) if spans else (t_end, t_end)
    rows = [("imports", 0.0, t_run), ("run's start", t_run, first), *spans,
            ("results written", last, t_end), ("whole run", 0.0, t_end)]
    for name, a, b in rows:
        cpu = sampler.cpu_between(a, b)
        print(f"  {name:<22}{a:7.2f}{b - a:8.2f}{cpu:8.2f}{cpu / max(b - a, 1e-9):7.2f}")
    cpu_all = sampler.cpu_between(0.0, t_end)
    child = kids.ru_utime + kids.ru_stime
    print(f"  child processes: {child:.2f} s CPU (lensfun's camera lookup)")
    bound = cpu_all / (os.cpu_count() or 1)
    line = f"  the run's CPU over the cores: {bound:.2f} s"
    if args.floor_s:
        line += (f" = {bound / args.floor_s:.2f} × the decode floor; the run "
                 f"{t_end / args.floor_s:.2f} ×")
    print(line)


if __name__ == "__main__":
    sys.exit(main())
