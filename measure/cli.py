"""The `measure` command: argument parsing only.

Heavy modules are imported after the arguments are parsed (``measure --help`` is
instant). A :class:`measure.errors.MeasureError` becomes one line on stderr and an exit
status (2 for bad input, 1 for a stage that failed); nothing else is caught.
"""

from __future__ import annotations

import argparse
import os
import sys

COMMANDS = {
    "run": "measure one session folder: results.json, report.html, CSV tables",
    "synth": "render a synthetic session (with its truth.json) into a new folder",
    "table": "the paper's tables 4.1 and 4.2 across result folders",
    "bench": "time against error on seeded synthetic sessions (Pareto front of the knobs)",
    "export": "write a measured lens for lensfun, OpenCV/ROS/Kalibr, Hugin or mrcal",
    "batch": "measure many sessions on a Dask cluster: batch.csv/.parquet, unit-to-unit page",
}


def _configure_run(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", help="the session folder (holding session.toml)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output folder (default: reports/<name>/)")
    p.add_argument("--no-cache", action="store_true",
                   help="recompute every stage (the cache lives in the output folder)")
    p.add_argument("--quiet", "-q", action="store_true",
                   help="no progress bars and no summary (also when stderr is not a terminal)")
    p.add_argument("--allow-uncorrected", action="store_true",
                   help="with a single wall image, report the falloff uncorrected for the wall "
                        "(labelled as such) instead of failing")
    p.add_argument("--response-method", default=None,
                   help="camera-response method (default: the stage's default)")
    p.add_argument("--seed", type=int, default=0, help="seed of the posterior samplers")
    p.add_argument("--export", metavar="FMT", default=None,
                   choices=("lensfun", "opencv", "ros", "kalibr", "hugin", "mrcal", "all"),
                   help="after a successful run, export the lens into OUT/export/ "
                        "(see `measure export --help`)")


def _run(args: argparse.Namespace) -> int:
    from measure import pipeline

    result = pipeline.run(args.session, out=args.out, use_cache=not args.no_cache,
                          quiet=args.quiet or not sys.stderr.isatty(),
                          allow_uncorrected=args.allow_uncorrected,
                          response_method=args.response_method, seed=args.seed,
                          replay=True)
    for note in getattr(result.session, "notes", ()) or ():   # unknown keys of session.toml
        print(f"measure: warning: {note}", file=sys.stderr)
    if not args.quiet:
        print(pipeline.summary(result))
    if result.error_line:
        print(f"measure: {result.error_line}", file=sys.stderr)
    if args.export and result.exit_code == 0:
        from measure import export

        args.results, args.to, args.out = [result.out_dir], args.export, None
        args.lensfun_version, args.crop_factor = 1, None
        args.session, args.image_size = [str(result.session.root)], None
        return export.run_from_args(args)
    return result.exit_code


def _parser(command: str | None) -> argparse.ArgumentParser:
    from measure import __version__

    top = argparse.ArgumentParser(
        prog="measure",
        description="Measure a fisheye lens on the round table (Kumler & Bauer 2000): "
                    "relative illumination and radial mapping.")
    top.add_argument("--version", action="version", version=f"measure {__version__}")
    sub = top.add_subparsers(dest="command", metavar="COMMAND")
    for name, helptext in COMMANDS.items():
        p = sub.add_parser(name, help=helptext, description=helptext)
        if name != command:
            continue  # only the chosen command's options need its module
        if name == "run":
            _configure_run(p)
        elif name == "synth":
            from measure import synth
            synth.configure_parser(p)
        elif name == "table":
            from measure.report import tables
            tables.configure_parser(p)
        elif name == "bench":
            from measure import bench
            bench.configure_parser(p)
        elif name == "export":
            from measure import export
            export.configure_parser(p)
        elif name == "batch":
            from measure.batch import command as batch_command
            batch_command.configure_parser(p)
    return top


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = _parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    from measure.errors import MeasureError

    try:
        if args.command == "run":
            return _run(args)
        if args.command == "synth":
            from measure import synth
            out = synth.run_from_args(args)
            print(f"wrote {out}")
            return 0
        if args.command == "table":
            from measure.report import tables
            return int(tables.run_from_args(args) or 0)
        if args.command == "bench":
            from measure import bench
            return int(bench.run_from_args(args) or 0)
        if args.command == "export":
            from measure import export
            return export.run_from_args(args)
        if args.command == "batch":
            from measure.batch import command as batch_command
            return batch_command.run_from_args(args)
    except MeasureError as exc:
        print(f"measure: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("measure: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
