"""Exports of a measured lens to the formats downstream tools load.

lensfun (darktable, RawTherapee, digiKam, GIMP, ffmpeg), OpenCV fisheye / ROS
camera_info / Kalibr camchain, Hugin (.pto and lens file) and mrcal (.cameramodel). Each
file carries the session name(s), the software version and the conversion residual
(max and rms px against the measured r(θ) over the measured field) in its comments.
See ``docs/export.md``.

>>> sorted(FORMATS)
['hugin', 'kalibr', 'lensfun', 'mrcal', 'opencv', 'ros']
"""

from __future__ import annotations

import argparse
import sys
import types
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from measure.export.common import ExportError, ExportFile, Measurement, load_measurement, slug
from measure.export.section import report_section

__all__ = ["FORMATS", "ExportError", "ExportFile", "Exports", "Measurement", "configure_parser",
           "export", "load_measurement", "prepare", "report_section", "run_from_args"]

FORMATS = ("lensfun", "opencv", "ros", "kalibr", "hugin", "mrcal")


@dataclass(frozen=True)
class Exports:
    """What :func:`export` made: the files, and one line for each format refused."""

    files: tuple[ExportFile, ...]
    refused: tuple[str, ...] = ()

    def __iter__(self) -> Iterator[ExportFile]:
        return iter(self.files)

    def __len__(self) -> int:
        return len(self.files)

    def by_format(self, fmt: str) -> list[ExportFile]:
        return [f for f in self.files if f.fmt == fmt]


def _file_name(f: ExportFile, ms: Sequence[Measurement], version: int) -> str:
    m = next(x for x in ms if x.name == f.sessions[0])
    if f.fmt == "lensfun":
        return f"{slug(m.lens)}-lensfun{'-v2' if version == 2 else ''}.xml"
    return slug(m.name) + {"opencv": ".opencv.yaml", "ros": ".ros.yaml",
                           "kalibr": "-camchain.yaml", "hugin": ".pto",
                           "hugin-lens": ".hugin-lens.ini", "mrcal": ".cameramodel"}[f.fmt]


def _image_name(results) -> str | None:
    from measure.export.common import _resolve

    try:
        _, doc, _, _ = _resolve(results)
    except ExportError:
        return None
    files = [f for f in (doc.get("session") or {}).get("files", []) if f.get("kind") == "mapping"]
    return files[0]["file"] if files else None


def _one(fmt: str, ms: Sequence[Measurement], *, lensfun_version: int, crop_factor,
         image_names) -> list[ExportFile]:
    if fmt == "lensfun":
        from measure.export.lensfun import write_lensfun

        return [write_lensfun(ms, version=lensfun_version, crop_factor=crop_factor)]
    out: list[ExportFile] = []
    for m, name in zip(ms, image_names, strict=True):
        if fmt in ("opencv", "ros", "kalibr"):
            from measure.export import opencv

            out.append(getattr(opencv, f"write_{fmt}")(m))
        elif fmt == "hugin":
            from measure.export.hugin import write_hugin

            out += write_hugin(m, image_name=name)
        elif fmt == "mrcal":
            from measure.export.mrcal import write_mrcal

            out.append(write_mrcal(m))
    return out


def _formats(fmt: str | Sequence[str]) -> list[str]:
    asked = [fmt] if isinstance(fmt, str) else list(fmt)
    out: list[str] = []
    for f in asked:
        if f == "all":
            out += list(FORMATS)
        elif f in FORMATS:
            out.append(f)
        else:
            raise ExportError(f"unknown export format {f!r} (one of {', '.join(FORMATS)}, all)")
    return list(dict.fromkeys(out))


def prepare(results, fmt: str | Sequence[str] = "all", *, lensfun_version: int = 1,
            crop_factor: float | None = None, session=None, image_size=None,
            illumination=None) -> Exports:
    """The exports of ``results`` in memory (nothing written); see :func:`export`.

    ``illumination`` (a DataFrame of illumination.csv's columns) serves a results dict."""
    return _prepare(results, fmt, lensfun_version=lensfun_version, crop_factor=crop_factor,
                    session=session, image_size=image_size, illumination=illumination)[0]


def _prepare(results, fmt, *, lensfun_version, crop_factor, session, image_size,
             illumination=None):
    many = results if isinstance(results, (list, tuple)) else [results]
    if not many:
        raise ExportError("no results given to export")
    sessions = session if isinstance(session, (list, tuple)) else [session] * len(many)
    ms = [load_measurement(r, session=s, image_size=image_size, illumination=illumination)
          for r, s in zip(many, sessions, strict=True)]
    names = [_image_name(r) for r in many]
    formats = _formats(fmt)
    files, refused = [], []
    for f in formats:
        try:
            files += _one(f, ms, lensfun_version=lensfun_version, crop_factor=crop_factor,
                          image_names=names)
        except ExportError as exc:
            if len(formats) == 1:
                raise
            refused.append(f"{f}: {exc}")
    return Exports(tuple(files), tuple(refused)), ms


def export(results, fmt: str | Sequence[str] = "all", *, out=None, lensfun_version: int = 1,
           crop_factor: float | None = None, session=None, image_size=None) -> Exports:
    """Write the exports of one or more measured sessions.

    Parameters
    ----------
    results : str, Path, dict, RunResult, or a list of them
        Results folder(s) that ``measure run`` wrote (or what :func:`measure.run`
        returned). Several sessions of one lens give one lensfun entry, one ``pa`` line
        per f-number; the other formats give one file per session.
    fmt : str or list of str
        ``"lensfun"``, ``"opencv"``, ``"ros"``, ``"kalibr"``, ``"hugin"``, ``"mrcal"`` or
        ``"all"``. A single format that cannot be written raises :class:`ExportError`;
        with several, the refused ones are listed in ``Exports.refused``.
    out : str or Path, optional
        Folder to write into (default ``export/`` inside the first results folder; for a
        results dict with no folder nothing is written).
    lensfun_version : {1, 2}
        lensfun database version (1: lensfun 0.3.x, what distributions ship).
    crop_factor : float, optional
        The lensfun calibration crop factor (default: the measured sensor's).
    session : str or Path, optional
        The session folder(s), for the frame size (not in results.json).
    image_size : (int, int), optional
        (width, height) in px, instead of ``session``.

    Returns
    -------
    Exports
        The files (with their residuals and paths) and the refusals.
    """
    from measure.results import atomic_write_text

    made, ms = _prepare(results, fmt, lensfun_version=lensfun_version, crop_factor=crop_factor,
                       session=session, image_size=image_size)
    first = ms[0].source
    if out is None and first.endswith("results.json"):
        out = Path(first).parent / "export"
    if out is None:
        return made
    written = []
    for f in made.files:
        path = atomic_write_text(Path(out) / _file_name(f, ms, lensfun_version), f.text)
        written.append(replace(f, path=path))
    return Exports(tuple(written), made.refused)


# ------------------------------------------------------------------------------ CLI
def configure_parser(p: argparse.ArgumentParser) -> None:
    """Options of ``measure export RESULTS_DIR... --to FMT``."""
    p.add_argument("results", nargs="+", metavar="RESULTS_DIR",
                   help="folder(s) `measure run` wrote; several sessions of one lens at "
                        "several f-numbers give one lensfun entry")
    p.add_argument("--to", required=True, choices=(*FORMATS, "all"), help="format")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output folder (default: RESULTS_DIR/export/)")
    p.add_argument("--lensfun-version", type=int, choices=(1, 2), default=1,
                   help="lensfun database version: 1 for lensfun 0.3.x (default), 2 for master")
    p.add_argument("--crop-factor", type=float, default=None, metavar="X",
                   help="lensfun calibration crop factor: the largest format the lens covers "
                        "(default: the measured sensor's)")
    p.add_argument("--session", nargs="+", default=None, metavar="SESSION_DIR",
                   help="the session folder(s), for the frame size (not in results.json)")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                   help="frame size in px, instead of --session")


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``measure export``; print one line per file, one per refusal. Exit 0 or 2."""
    import sys

    session = args.session
    if session is not None and len(session) not in (1, len(args.results)):
        raise ExportError("--session: give one session folder per RESULTS_DIR")
    if session is not None and len(session) == 1:
        session = session * len(args.results)
    made = export(args.results, args.to, out=args.out, lensfun_version=args.lensfun_version,
                  crop_factor=args.crop_factor, session=session,
                  image_size=args.image_size)
    for f in made.files:
        valid = f", valid to {f.validity_deg:g} deg" if f.validity_deg else ""
        print(f"wrote {f.path} ({f.fmt}: residual max {f.residual_max_px:.4f} px, rms "
              f"{f.residual_rms_px:.4f} px over 0-{f.residual_field_deg:.1f} deg{valid})")
    for line in made.refused:
        print(f"measure: {line}", file=sys.stderr)
    return 2 if made.refused else 0


class _CallableModule(types.ModuleType):
    """``measure.export`` is this package once imported (the import system sets the
    attribute), so the package itself calls :func:`export`: ``measure.export(results, fmt)``."""

    def __call__(self, results, fmt="all", **options) -> Exports:
        return export(results, fmt, **options)


sys.modules[__name__].__class__ = _CallableModule
