"""``measure batch``: options and the call (``measure.cli`` only dispatches here).

Importing this module imports neither Dask nor the pipeline (``--help`` stays instant).
"""

from __future__ import annotations

import argparse
import sys


def configure_parser(p: argparse.ArgumentParser) -> None:
    """Options of ``measure batch SESSION_OR_GLOB... --out DIR``."""
    p.add_argument("sessions", nargs="+", metavar="SESSION_OR_GLOB",
                   help="session folders, or quoted glob patterns such as 'sessions/*'")
    p.add_argument("--out", metavar="DIR", required=True,
                   help="batch folder: DIR/<name>/ per session, batch.csv, batch.parquet, "
                        "batch.html")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local Dask cluster (default: the cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://host:8786) instead of a local "
                        "cluster; its workers must see the session and output folders")
    p.add_argument("--no-cache", action="store_true",
                   help="recompute every stage of every session")
    p.add_argument("--quiet", "-q", action="store_true",
                   help="no progress bar and no summary (no bar either without a terminal)")
    p.add_argument("--allow-uncorrected", action="store_true",
                   help="as for `measure run`")
    p.add_argument("--response-method", default=None, help="as for `measure run`")
    p.add_argument("--seed", type=int, default=0, help="seed of the posterior samplers")


def run_from_args(args: argparse.Namespace) -> int:
    """Run the batch; 0 when every session succeeded, 1 when one or more did not."""
    from measure.batch import batch

    if args.workers is not None and args.workers < 1:
        from measure.errors import MeasureError

        raise MeasureError(f"--workers must be ≥ 1 (got {args.workers})")
    frame = batch(args.sessions, out=args.out, workers=args.workers,
                  scheduler=args.scheduler, use_cache=not args.no_cache,
                  seed=args.seed, allow_uncorrected=args.allow_uncorrected,
                  response_method=args.response_method,
                  progress=False if args.quiet else None)
    bad = frame[frame["status"] != "ok"]
    if not args.quiet:
        print(summary(frame, args.out))
    for _, row in bad.iterrows():
        print(f"measure: {row['name']}: {row['status']}: {row['error']}", file=sys.stderr)
    return 1 if len(bad) else 0


def summary(frame, out) -> str:
    """A few lines for the terminal: counts, flagged units, where the page is."""
    from pathlib import Path

    from measure.batch.units import compare_units

    n_ok = int((frame["status"] == "ok").sum())
    lines = [f"batch of {len(frame)} sessions: {n_ok} measured, {len(frame) - n_ok} failed"]
    for g in compare_units(frame):
        if g.flagged_units:
            lines.append(f"  {g.lens_model} f/{g.f_number:g}: differ from the rest: "
                         f"{', '.join(g.flagged_units)}")
    lines.append(f"  {Path(out) / 'batch.html'}")
    return "\n".join(lines)
