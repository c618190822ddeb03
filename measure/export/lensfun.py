"""lensfun XML: one ``<lens>`` with ``<type>fisheye</type>``, a ``poly5`` distortion with the
real (paraxial) focal length, and one ``pa`` vignetting line per measured f-number.

Normalisation (lensfun's parser and modifier; ``../shared/research/export-formats.md`` §1):

- distortion: r = 1 is half the SHORT side of the calibration sensor,
  h = hypot(36, 24)/CF/hypot(AR, 1)/2 mm; the ideal fisheye radius is y = f·θ/h with the
  real focal f, the distorted one y·(1 + k1 y² + k2 y⁴), fitted to f·sin(αθ)/α/h by least
  squares over the measured field;
- vignetting ``pa``: V = 1 + k1 x² + k2 x⁴ + k3 x⁶ with x = ρ/ρ_hd, ρ the image radius in
  mm and ρ_hd = hypot(36, 24)/2/CF the calibration sensor's half-diagonal; fitted to the
  measured relative illumination by least squares in the relative error;
- ``<center>``: the image centre's offset from the frame centre in units of half the
  short side (verified against lensfun 0.3.4 through lensfunpy).

lensfun applies a calibration only to images whose crop factor is at least 0.96 × the
calibration's: CF defaults to the measured sensor's; ``crop_factor`` declares a larger
format the lens covers (the models are then extrapolated beyond the measured field).
Database version 1 (lensfun 0.3.x) puts the real focal in ``<real-focal-length>``,
version 2 in the ``real-focal`` attribute of ``<distortion>``.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import json
import math
import re
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from html import escape as _escape_html

import numpy as np

from measure.export.common import ExportError, ExportFile, Measurement, header_lines
from measure.export.residuals import (
    Residual,
    beyond_reach_note,
    fit_even_polynomial,
    theta_grid,
)
from measure.model import radius


def escape(text: str) -> str:
    """``&``, ``<`` and ``>`` escaped for XML text, as ``xml.sax.saxutils.escape`` does
    (whose import pulls in urllib.request, http and ssl: 0.1 s of CPU a run)."""
    return _escape_html(text, quote=False)

__all__ = ["DIAGONAL_35MM", "crop_factor_of", "fit_poly5", "fit_vignetting", "write_lensfun"]

DIAGONAL_35MM = math.hypot(36.0, 24.0)  # mm


def crop_factor_of(m: Measurement) -> float:
    """The measured sensor's crop factor: 43.27 mm over its diagonal."""
    w, h = m.size("lensfun")
    return DIAGONAL_35MM / math.hypot(w * m.pitch_mm, h * m.pitch_mm)


def _aspect(m: Measurement) -> float:
    w, h = m.size("lensfun")
    return max(w, h) / min(w, h)


def half_short_mm(cf: float, aspect: float) -> float:
    """lensfun's distortion unit h: half the short side of the calibration sensor, mm."""
    return DIAGONAL_35MM / cf / math.hypot(aspect, 1.0) / 2.0


def fit_poly5(m: Measurement, h_mm: float) -> tuple[float, float, Residual]:
    """k1, k2 of lensfun's poly5 over a fisheye base with real focal f, and the residual."""
    th = theta_grid(m.field_rad)
    y = m.f_mm * th / h_mm
    r = np.asarray(radius(th, m.f_mm, m.alpha)) / h_mm
    A = np.stack([y**3, y**5], axis=1)  # shape (N, 2)
    k1, k2 = np.linalg.lstsq(A, r - y, rcond=None)[0]
    k1, k2 = float(f"{k1:.9g}"), float(f"{k2:.9g}")  # as written
    model = y * (1 + k1 * y**2 + k2 * y**4)
    return k1, k2, Residual.of((model - r) * h_mm / m.pitch_mm, math.degrees(m.field_rad))


def fit_vignetting(m: Measurement, norm_mm: float) -> tuple[np.ndarray, float, float] | None:
    """(k1, k2, k3) of V = 1 + k1 x² + k2 x⁴ + k3 x⁶, x = ρ/norm_mm, from the measured
    relative illumination; with the largest relative error max|V/RI − 1| and the angle
    (deg) up to which it was taken. None where the session has no illumination.

    The fit is unconstrained: beyond the measured reach (outside the image circle for a
    circular fisheye) V may fall to zero; :func:`beyond_reach_note` says where."""
    if m.ri is None:
        return None
    th = np.radians(m.ri_theta_deg)
    keep = th <= m.field_rad + 1e-12
    th, ri = th[keep], m.ri[keep]
    x = np.asarray(radius(th, m.f_mm, m.alpha)) / norm_mm
    k = fit_even_polynomial(x, ri, 1.0 / np.maximum(ri, 1e-3))
    k = np.array([float(f"{v:.9g}") for v in k])
    v = 1 + k[0] * x**2 + k[1] * x**4 + k[2] * x**6
    return k, float(np.max(np.abs(v / ri - 1))), float(np.degrees(th.max()))


def nominal_focal_mm(m: Measurement) -> float:
    """The focal length in the lens's name ("Nikon 8mm f/2.8" → 8), else f rounded."""
    hit = re.search(r"(\d+(?:\.\d+)?)\s*mm", m.lens)
    return float(hit.group(1)) if hit else round(m.f_mm, 1)


def _lens_aperture(m: Measurement, numbers: Sequence[float]) -> tuple[float, float]:
    hit = re.search(r"f/\s*(\d+(?:\.\d+)?)", m.lens)
    vals = [float(v) for v in numbers] + ([float(hit.group(1))] if hit else [])
    return (min(vals), max(vals)) if vals else (1.0, 32.0)


def _known_camera(m: Measurement):
    """lensfun's own entry for the session's camera (None: unknown to lensfun)."""
    return known_camera(m.camera)


@dataclass(frozen=True)
class LensfunCamera:
    """What the exports read of lensfun's entry for a camera."""

    maker: str
    model: str
    mount: str
    crop_factor: float


@functools.lru_cache(maxsize=1)
def _database():
    import lensfunpy

    return lensfunpy.Database()


_LOOKUP = """
import json, os, sys
os.nice(19)   # only the cores' idle time: the run's own threads come first
try:
    import lensfunpy
except ImportError:
    print("null")
    raise SystemExit(0)
cams = lensfunpy.Database().find_cameras(None, sys.argv[1])
c = cams[0] if cams else None
print(json.dumps(None if c is None else [c.maker, c.model, str(c.mount), c.crop_factor]))
"""
_pending: dict[str, subprocess.Popen] = {}


def look_up_in_background(model: str | None) -> None:
    """Start looking the camera ``model`` up in lensfun's database in a child process;
    :func:`known_camera` takes its answer.

    lensfun parses its database (4 MB of XML) holding the GIL: 0.21 s of a cold run's
    GIL-held time, plus 0.10 s importing ``xml`` (py-spy ``--gil`` on s28), beside the
    GIL-bound stages. A child does the same lookup on the other core (0.6 s of its own CPU,
    most of it importing numpy, for lensfunpy), the same answer; ``measure.run`` starts it
    while the mapping is fitted."""
    if not model or model in _pending:
        return
    with contextlib.suppress(OSError):  # no child: known_camera looks it up here
        _pending[model] = subprocess.Popen([sys.executable, "-c", _LOOKUP, model],
                                           stdout=subprocess.PIPE,
                                           stderr=subprocess.DEVNULL, text=True)


@atexit.register
def _reap() -> None:
    for proc in _pending.values():
        proc.kill()
        proc.wait()
    _pending.clear()


def _from_child(model: str) -> tuple[bool, LensfunCamera | None]:
    """(answered, camera) from the background lookup of ``model``, if one was started."""
    proc = _pending.pop(model, None)
    if proc is None:
        return False, None
    try:
        out, _ = proc.communicate(timeout=120)
        found = json.loads(out) if proc.returncode == 0 else False
    except (subprocess.TimeoutExpired, ValueError):
        proc.kill()
        proc.wait()
        return False, None
    if found is False:
        return False, None
    return True, (None if found is None else LensfunCamera(*found))


@functools.lru_cache(maxsize=64)
def known_camera(model: str) -> LensfunCamera | None:
    """lensfun's entry for the camera ``model`` (None: unknown to lensfun), looked up once
    a process: the background lookup's answer (:func:`look_up_in_background`) where one
    was started, else in a database loaded once a process.

    Loading lensfun's database takes 0.23 s, and every export asked twice (mount, crop
    factor). A part of the database is not a shortcut: lensfun's search without a maker
    gives different answers over a part of its cameras (measured: 511 of its 933 models
    differ), so the whole is loaded, once.
    """
    answered, cam = _from_child(model)
    if answered:
        return cam
    try:
        db = _database()
    except ImportError:  # pragma: no cover - a dependency; without it declare the camera
        return None
    cams = db.find_cameras(None, model)
    if not cams:
        return None
    c = cams[0]
    return LensfunCamera(c.maker, c.model, str(c.mount), c.crop_factor)


def _camera_mount(m: Measurement) -> tuple[str, str | None]:
    """(mount, a ``<camera>`` element or None): the camera's lensfun mount where lensfun
    knows the camera, else a mount named after it and a camera element declaring it."""
    cam = _known_camera(m)
    if cam is not None:
        return str(cam.mount), None
    mount = f"{m.camera} (measured)"
    maker = m.camera.split()[0] if m.camera.split() else "unknown"
    cam = (f"  <camera>\n    <maker>{escape(maker)}</maker>\n    <model>{escape(m.camera)}"
           f"</model>\n    <mount>{escape(mount)}</mount>\n"
           f"    <cropfactor>{crop_factor_of(m):.4f}</cropfactor>\n  </camera>\n")
    return mount, cam


def _calibration_crop(m: Measurement, crop_factor: float | None) -> tuple[float, str]:
    """The calibration crop factor and a note saying where it came from.

    lensfun applies a calibration only to images of crop factor ≥ 0.96 × the
    calibration's. Default: the measured frame's, or lensfun's own for the session's
    camera where that is smaller (a frame cropped from the camera's sensor)."""
    if crop_factor is not None:
        if not crop_factor > 0:
            raise ExportError(f"--crop-factor must be > 0 (got {crop_factor})")
        return float(crop_factor), f"crop factor {crop_factor:g} declared (--crop-factor)"
    measured = crop_factor_of(m)
    cam = _known_camera(m)
    if cam is not None and cam.crop_factor < measured:
        return float(f"{cam.crop_factor:.6g}"), (
            f"crop factor {cam.crop_factor:.4g}: lensfun's {m.camera} (the measured frame's "
            f"is {measured:.4f}; the models are extrapolated beyond the measured field)")
    return float(f"{measured:.6g}"), f"crop factor {measured:.4f}: the measured frame's"


def _check_same_lens(sessions: Sequence[Measurement]) -> None:
    first = sessions[0]
    for m in sessions[1:]:
        if m.lens != first.lens:
            raise ExportError(f"{m.source}: lens {m.lens!r} is not {first.lens!r} of "
                              f"{first.source}: one lensfun entry holds one lens")
        if m.f_number is None:
            raise ExportError(f"{m.source}: session.f_number is missing: a pa line needs it")
    seen = [m.f_number for m in sessions]
    if len(set(seen)) != len(seen):
        raise ExportError(f"sessions {', '.join(m.name for m in sessions)}: an f-number is "
                          "given twice; give one session per aperture")


def _comment(lines: Sequence[str]) -> str:
    body = "\n".join("  " + ln.replace("--", "- -") for ln in lines)
    return f"<!--\n{body}\n-->\n"


def write_lensfun(sessions: Sequence[Measurement], *, version: int = 1,
                  crop_factor: float | None = None) -> ExportFile:
    """The lensfun database text for one lens measured at one or more f-numbers.

    The distortion comes from the session whose f is best determined (narrowest 95 %
    interval), one ``pa`` line from each session with an illumination curve.
    """
    if version not in (1, 2):
        raise ExportError(f"--lensfun-version must be 1 or 2 (got {version})")
    sessions = sorted(sessions, key=lambda s: s.f_number or 0.0)
    _check_same_lens(sessions)
    best = min(sessions, key=lambda s: s.f_ci95_mm[1] - s.f_ci95_mm[0])
    cf, cf_note = _calibration_crop(best, crop_factor)
    ar = _aspect(best)
    k1, k2, res = fit_poly5(best, half_short_mm(cf, ar))
    f_nom = nominal_focal_mm(best)
    notes = [f"distortion poly5 over the fisheye base with real focal {best.f_mm:.5f} mm "
             f"(alpha {best.alpha:.5f}) from {best.name}; crop factor {cf:.4f}, aspect {ar:.4f}",
             cf_note, "lensfun 0.3.x maps half the short side to (N-1)/2 px (N the short side "
             "in px): its source radius is r(N-1)/N, up to r/N px (about 0.5 px at the rim)"]
    vig_lines = []
    for m in sessions:
        fit = fit_vignetting(m, DIAGONAL_35MM / 2 / cf)
        if fit is None:
            notes.append(f"{m.name}: no illumination measured, no vignetting line")
            continue
        (v1, v2, v3), err, upto = fit
        notes.append(f"vignetting pa f/{m.f_number:g} from {m.name}: max relative error "
                     f"{100 * err:.2f} % of the measured illumination over 0-{upto:.1f} deg")
        x_r = float(radius(math.radians(upto), m.f_mm, m.alpha)) / (DIAGONAL_35MM / 2 / cf)
        if x_r < 1:
            notes.append(beyond_reach_note(np.array([v1, v2, v3]), x_r, upto,
                                           f"pa f/{m.f_number:g}"))
        vig_lines.append(f'      <vignetting model="pa" focal="{f_nom:g}" aperture='
                         f'"{m.f_number:g}" distance="1000" k1="{v1:.9g}" k2="{v2:.9g}" '
                         f'k3="{v3:.9g}"/>')
    text = _document(best, sessions, version, cf, ar, k1, k2, f_nom, vig_lines,
                     header_lines("lensfun", sessions, res.max_px, res.rms_px, res.field_deg,
                                  notes))
    return ExportFile("lensfun", None, text, tuple(m.name for m in sessions), res.max_px,
                      res.rms_px, res.field_deg, None, tuple(notes))


def _document(best, sessions, version, cf, ar, k1, k2, f_nom, vig_lines, comment) -> str:
    w, h = best.size("lensfun")
    half = (min(w, h) - 1) / 2
    cx = (best.centre_x_px - (w - 1) / 2) / half
    cy = (best.centre_y_px - (h - 1) / 2) / half
    mount, camera = _camera_mount(best)
    maker = best.lens.split()[0] if best.lens.split() else "unknown"
    a_lo, a_hi = _lens_aperture(best, [m.f_number for m in sessions if m.f_number])
    real = f' real-focal="{best.f_mm:.6g}"' if version == 2 else ""
    dist = (f'      <distortion model="poly5" focal="{f_nom:g}"{real} k1="{k1:.9g}" '
            f'k2="{k2:.9g}"/>')
    if version == 1:
        dist += f'\n      <real-focal-length focal="{f_nom:g}" real-focal="{best.f_mm:.6g}"/>'
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n{_comment(comment)}'
            f'<lensdatabase version="{version}">\n{camera or ""}'
            f"  <lens>\n    <maker>{escape(maker)}</maker>\n"
            f"    <model>{escape(best.lens)}</model>\n"
            f"    <mount>{escape(mount)}</mount>\n"
            f'    <focal value="{f_nom:g}"/>\n    <aperture min="{a_lo:g}" max="{a_hi:g}"/>\n'
            f"    <type>fisheye</type>\n    <cropfactor>{cf:.6g}</cropfactor>\n"
            f"    <aspect-ratio>{ar:.6g}</aspect-ratio>\n"
            f"    <center x=\"{cx:.6g}\" y=\"{cy:.6g}\"/>\n"
            f"    <calibration>\n{dist}\n" + "".join(v + "\n" for v in vig_lines)
            + "    </calibration>\n  </lens>\n</lensdatabase>\n")
