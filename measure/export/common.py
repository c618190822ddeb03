"""What every export needs from a measured session, read once: :class:`Measurement`.

The mapping r(θ) = f·sin(αθ)/α (f, α, the image centre) comes from ``results.json``'s
``mapping`` block, the relative illumination from ``illumination.csv`` (the curve with
its 95 % interval, up to ``illumination.reach_deg``), the pixel pitch from ``session``.

The frame size is taken, in this order, from an explicit ``image_size``
(``--image-size W H``), from the keys ``session.image_width_px`` /
``session.image_height_px`` of results.json (``measure run`` writes them; results of
earlier versions lack them), or from the session's first mapping image (``session=`` /
``--session DIR``; given automatically by ``measure run --export``), whose sha256 must be
the one results.json records. Without any of them the export refuses in one line.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from measure.errors import MeasureError
from measure.model import max_theta, radius

__all__ = ["ExportError", "ExportFile", "Measurement", "header_lines", "load_measurement",
           "slug"]


class ExportError(MeasureError):
    """A session cannot be written in the format asked (one line naming file and reason)."""

    exit_code = 2


@dataclass(frozen=True)
class ExportFile:
    """One written (or prepared) export file.

    Attributes
    ----------
    fmt : str
        The format key ("lensfun", "opencv", "ros", "kalibr", "hugin", "mrcal").
    path : Path or None
        Where it was written (None: prepared, not written).
    text : str
        The file's contents.
    sessions : tuple of str
        Session names the file holds.
    residual_max_px, residual_rms_px : float
        The conversion residual of the distortion/projection model against the measured
        r(θ), over ``residual_field_deg``.
    residual_field_deg : float
        The field angle up to which the residual was taken (the measured field, or less
        where the format's validity ends first).
    validity_deg : float or None
        Where the format's model stops holding (None: over the whole measured field).
    notes : tuple of str
        What the reader should know (validity, vignetting residual, refit details).
    params : dict
        The numbers written (e.g. ``fx``, ``k1`` … ``k4``), as written.
    """

    fmt: str
    path: Path | None
    text: str
    sessions: tuple[str, ...]
    residual_max_px: float
    residual_rms_px: float
    residual_field_deg: float
    validity_deg: float | None = None
    notes: tuple[str, ...] = ()
    params: dict = field(default_factory=dict, compare=False)


@dataclass(frozen=True)
class Measurement:
    """The numbers of one measured session that the exports use.

    Attributes
    ----------
    name, lens, camera : str
        Session name, lens and camera model (``session`` block).
    f_number : float or None
        The aperture of the session.
    pitch_mm : float
        Pixel pitch, mm.
    f_mm, alpha : float
        The mapping's posterior medians (r = f·sin(αθ)/α, f paraxial, mm).
    f_ci95_mm, alpha_ci95 : (float, float)
        Their 95 % credible intervals.
    centre_x_px, centre_y_px : float
        Image centre (pixel (0, 0) = centre of the top-left pixel).
    width_px, height_px : int or None
        Frame size (None: unknown; formats that need it refuse).
    field_deg : float
        The measured field: the largest field angle the mapping pictures reach.
    ri_theta_deg, ri, ri_lo95, ri_hi95 : ndarray or None
        Relative illumination curve up to ``ri_reach_deg`` (None: no illumination).
    ri_reach_deg : float or None
    source : str
        Where it was read (for messages).
    """

    name: str
    lens: str
    camera: str
    f_number: float | None
    pitch_mm: float
    f_mm: float
    alpha: float
    f_ci95_mm: tuple[float, float]
    alpha_ci95: tuple[float, float]
    centre_x_px: float
    centre_y_px: float
    width_px: int | None
    height_px: int | None
    field_deg: float
    ri_theta_deg: np.ndarray | None = field(default=None, repr=False)
    ri: np.ndarray | None = field(default=None, repr=False)
    ri_lo95: np.ndarray | None = field(default=None, repr=False)
    ri_hi95: np.ndarray | None = field(default=None, repr=False)
    ri_reach_deg: float | None = None
    source: str = ""

    @property
    def f_px(self) -> float:
        return self.f_mm / self.pitch_mm

    @property
    def field_rad(self) -> float:
        """The measured field in radians, kept on the mapping's monotonic branch."""
        return min(math.radians(self.field_deg), max_theta(self.alpha))

    def radius_px(self, theta_rad) -> np.ndarray:
        """The measured mapping r(θ) in pixels."""
        return np.asarray(radius(theta_rad, self.f_px, self.alpha), dtype=np.float64)

    def size(self, fmt: str) -> tuple[int, int]:
        """(width, height) in px, or an :class:`ExportError` naming how to give it."""
        if self.width_px is None or self.height_px is None:
            raise ExportError(f"{self.source}: the frame size is not in results.json; give "
                              f"--image-size W H or --session SESSION_DIR for the {fmt} export")
        return int(self.width_px), int(self.height_px)


def slug(text: str) -> str:
    """A file-name-safe form of ``text``.

    >>> slug("Nikon 8mm f/2.8")
    'nikon-8mm-f2.8'
    """
    s = re.sub(r"[^A-Za-z0-9.]+", "-", text.replace("/", "")).strip("-.").lower()
    return s or "lens"


def header_lines(fmt: str, sessions: Sequence[Measurement], residual_max_px: float,
                 residual_rms_px: float, field_deg: float, notes: Sequence[str] = ()) -> list[str]:
    """The comment every export carries: sessions, software version, conversion residual."""
    from measure import __version__

    names = ", ".join(m.name for m in sessions)
    lines = [f"{fmt} export by measure {__version__} from session(s) {names}",
             f"lens {sessions[0].lens}; camera {sessions[0].camera}"]
    lines += [f"{m.name}: measured f {m.f_mm:.5f} mm (95 % {m.f_ci95_mm[0]:.5f} to "
              f"{m.f_ci95_mm[1]:.5f}), alpha {m.alpha:.5f} (95 % {m.alpha_ci95[0]:.5f} to "
              f"{m.alpha_ci95[1]:.5f}); the file holds the posterior medians" for m in sessions]
    lines.append(f"conversion residual against the measured r(theta): max "
                 f"{residual_max_px:.3g} px, rms {residual_rms_px:.3g} px over 0-"
                 f"{field_deg:.2f} deg")
    lines += [str(n) for n in notes]
    return lines


# --------------------------------------------------------------------------- reading
def _value(block: dict | None, key: str, where: str) -> tuple[float, tuple[float, float]]:
    e = (block or {}).get(key)
    if not isinstance(e, dict) or not isinstance(e.get("value"), (int, float)):
        raise ExportError(f"{where}: mapping.{key} is missing: no mapping, so no "
                          "distortion model can be given")
    ci = e.get("ci95") or [e["value"], e["value"]]
    return float(e["value"]), (float(ci[0]), float(ci[1]))


def _centre(mapping: dict, where: str) -> tuple[float, float]:
    cams = mapping.get("cameras") or []
    if cams and "centre_x_px" in cams[0]:
        return float(cams[0]["centre_x_px"]), float(cams[0]["centre_y_px"])
    imgs = mapping.get("images") or []
    if imgs and isinstance(imgs[0].get("centre_x_px"), dict):
        return float(imgs[0]["centre_x_px"]["value"]), float(imgs[0]["centre_y_px"]["value"])
    raise ExportError(f"{where}: mapping.cameras has no image centre")


def _read_curve(path: Path):
    """illumination.csv as a DataFrame (one line naming the file when it is not a CSV)."""
    import pandas as pd

    try:
        return pd.read_csv(path)
    except (ValueError, pd.errors.ParserError) as exc:
        raise ExportError(f"{path}: not an illumination curve ({exc})") from None


def _illumination(results_dir: Path | None, results: dict, table=None):
    """The curve (θ, RI, lo95, hi95, reach) from ``table`` (illumination.csv's columns: a
    :class:`measure.table.Columns` or a DataFrame) or the results folder's
    illumination.csv; None where there is none. pandas is imported only to read the file."""
    ill = results.get("illumination") or {}
    name = ill.get("curve")
    reach = ill.get("reach_deg")
    if reach is None or (table is None and (not name or results_dir is None)):
        return None
    path = results_dir / name if table is None else "illumination table"
    if table is None and not path.is_file():
        return None
    if table is None:
        table = _read_curve(path)
    try:
        th, val, lo, hi = (np.asarray(table[c], dtype=float)
                           for c in ("theta_deg", "value", "ci95_lo", "ci95_hi"))
    except (KeyError, ValueError, TypeError) as exc:
        raise ExportError(f"{path}: not an illumination curve ({exc})") from None
    keep = np.isfinite(th) & np.isfinite(val) & (th >= 0) & (th <= float(reach) + 1e-9)
    if keep.sum() < 4:
        return None
    return th[keep], val[keep], lo[keep], hi[keep], float(reach)


def _size_from_session(session_dir: Path, results: dict, where: str) -> tuple[int, int]:
    listed = (results.get("session") or {}).get("files", [])
    order = {"mapping": 0, "illumination": 1}
    files = sorted((f for f in listed if f.get("file")), key=lambda f: order.get(f.get("kind"), 2))
    if not files:
        raise ExportError(f"{where}: results.json lists no image to take the frame size "
                          "from; give --image-size W H")
    rec = files[0]
    path = Path(session_dir) / rec["file"]
    if not path.is_file():
        raise ExportError(f"{path}: missing (the session folder given does not hold "
                          f"{rec['file']})")
    data = path.read_bytes()
    if rec.get("sha256") and hashlib.sha256(data).hexdigest() != rec["sha256"]:
        raise ExportError(f"{path}: not the image results.json was measured from (sha256 "
                          "differs)")
    from measure.ingest import read_image

    img = read_image(path, name=rec["file"], channels=("green",))
    return int(img.width_px), int(img.height_px)


def load_measurement(results, *, session: str | Path | None = None,
                     image_size: tuple[int, int] | None = None,
                     illumination=None) -> Measurement:
    """Read a :class:`Measurement` from a results folder, a results.json, a results dict
    or the object :func:`measure.run` returns.

    Parameters
    ----------
    results : str, Path, dict or RunResult
        The results folder (holding results.json, illumination.csv), its results.json,
        or the document itself (then no illumination curve unless ``illumination`` is
        given).
    session : str or Path, optional
        The session folder, to read the frame size from its first mapping image.
    image_size : (int, int), optional
        (width, height) in px; wins over every other source.
    illumination : pandas.DataFrame, optional
        The illumination curve (illumination.csv's columns), for a results dict.

    Returns
    -------
    Measurement
    """
    results_dir, doc, curve, run_session = _resolve(results)
    session = session if session is not None else run_session
    where = str(results_dir / "results.json") if results_dir else "results"
    s = doc.get("session") or {}
    mapping = doc.get("mapping")
    if not isinstance(mapping, dict):
        stage = (doc.get("stages") or {}).get("mapping")
        raise ExportError(f"{where}: no mapping (stage {stage!r}): no distortion model can be "
                          "given")
    f_mm, f_ci = _value(mapping, "focal_length_mm", where)
    alpha, a_ci = _value(mapping, "alpha", where)
    cx, cy = _centre(mapping, where)
    pitch = s.get("pixel_pitch_mm")
    if not isinstance(pitch, (int, float)) or not pitch > 0:
        raise ExportError(f"{where}: session.pixel_pitch_mm is missing")
    field_deg = max(float(mapping.get("reach_deg") or 0.0),
                    float(mapping.get("field_reach_deg") or 0.0))
    if not field_deg > 0:
        raise ExportError(f"{where}: mapping.reach_deg is missing: the measured field is unknown")
    w, h = _frame_size(image_size, s, session, doc, where)
    ill = _illumination(results_dir, doc, curve if curve is not None else illumination)
    keys = ("ri_theta_deg", "ri", "ri_lo95", "ri_hi95", "ri_reach_deg")
    ri = dict(zip(keys, ill, strict=True)) if ill else {}
    return Measurement(name=str(s.get("name") or (results_dir.name if results_dir else "session")),
                       lens=str(s.get("lens") or "unknown lens"),
                       camera=str(s.get("camera") or "unknown camera"),
                       f_number=(float(s["f_number"]) if s.get("f_number") else None),
                       pitch_mm=float(pitch), f_mm=f_mm, alpha=alpha, f_ci95_mm=f_ci,
                       alpha_ci95=a_ci, centre_x_px=cx, centre_y_px=cy, width_px=w,
                       height_px=h, field_deg=field_deg, source=where, **ri)


def _frame_size(image_size, s: dict, session, doc: dict, where: str):
    if image_size is not None:
        w, h = (int(v) for v in image_size)
        if w < 1 or h < 1:
            raise ExportError(f"image size must be positive (got {w} x {h})")
        return w, h
    if isinstance(s.get("image_width_px"), int) and isinstance(s.get("image_height_px"), int):
        return int(s["image_width_px"]), int(s["image_height_px"])
    if session is not None:
        return _size_from_session(Path(session), doc, where)
    return None, None


def _resolve(results) -> tuple[Path | None, dict[str, Any], tuple | None, Path | None]:
    """(results folder or None, the results document, an illumination curve given inline,
    the session folder where known)."""
    if isinstance(results, dict):
        return None, results, None, None
    if hasattr(results, "results") and isinstance(results.results, dict):
        out = getattr(results, "out_dir", None)
        root = getattr(getattr(results, "session", None), "root", None)
        return (Path(out) if out else None), results.results, results.illumination_curve, root
    path = Path(results)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise ExportError(f"{path}: no results.json (give a folder `measure run` wrote)")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ExportError(f"{path}: not readable as JSON ({exc})") from None
    if not isinstance(doc, dict) or not str(doc.get("schema", "")).startswith("measure.results/"):
        raise ExportError(f"{path}: not a measure results document (schema key)")
    return path.parent, doc, None, None
