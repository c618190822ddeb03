"""Session and protocol loading: ``session.toml`` exactly as ../shared/CONTRACT.md (v1) says.

:func:`load_session` reads and validates a session folder's manifest into a frozen
:class:`Session`; :func:`load_protocol` reads a measuring protocol (a bundled one by name,
or a TOML file by path) into a :class:`Protocol`. Nothing in the session is ever written.

Validation covers every field; each failure is a :class:`~measure.errors.ManifestError`
of one line that names the file and the key, e.g.::

    session.toml: [[illumination]] #3 (illumination/w02.jpg) has no rotation_deg
    session.toml: camera.pixel_pitch_mm must be > 0 (got -0.01)

Unknown keys are tolerated (forward compatibility) and recorded in ``Session.notes``.

The ``[[points]]`` entries (issue 8, a compatible extension of the contract) name a CSV of
points at known directions (columns ``x_px, y_px, azimuth_deg, altitude_deg[, name]``;
read and checked by :mod:`measure.points`) and optionally the ``image`` they were
measured on.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from measure.errors import ManifestError

__all__ = ["CAMERA_KINDS", "MANIFEST", "SCHEMA", "TARGET_KINDS", "PointsSpec", "Protocol",
           "Session", "Shot", "TargetSpec", "bundled_protocols", "load_protocol", "load_session"]

MANIFEST = "session.toml"
SCHEMA = 1
CAMERA_KINDS = ("digital", "film-scan")
CHANNELS = ("red", "green", "blue")
SHOT_KINDS = ("bracket", "mapping", "illumination")

_PROTOCOL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")

_TOP_KEYS = {"schema", "name", "protocol", "camera", "lens", "setup", "reuse", *SHOT_KINDS,
             "points", "target", "board"}
_PICTURE_TABLES = (*SHOT_KINDS, "points", "board")   # [[...]] tables that list pictures
_SECTION_KEYS = {
    "camera": {"model", "pixel_pitch_mm", "kind"},
    "lens": {"model", "f_number", "serial"},
    "setup": {"pupil_offset_mm", "pupil_offset_tolerance_mm", "tape_scale_tolerance",
              "table_diameter_tolerance_mm", "tilt_tolerance_deg"},
    "reuse": {"response", "mapping"},
}
_SHOT_KEYS = {
    "bracket": {"file", "exposure_s"},
    "mapping": {"file", "rotation_deg", "exposure_s"},
    "illumination": {"file", "rotation_deg", "exposure_s"},
}
_POINTS_KEYS = {"file", "image"}
_TARGET_KEYS = {"kind", "inner_corners", "square_mm", "dictionary", "marker_mm"}
_BOARD_KEYS = {"file", "exposure_s"}
TARGET_KINDS = ("chessboard", "charuco")
_PROTOCOL_KEYS = {"schema", "name", "description", "table_diameter_m", "square_deg",
                  "tape_height_mm", "channel", "report_angles_deg", "compression_angle_deg",
                  "pupil_offset_prior_mm", "tape_scale_tolerance",
                  "table_diameter_tolerance_mm", "tilt_tolerance_deg", "pupil_walk_prior_mm"}
_RIG_KEYS = ("pupil_offset_prior_mm", "tape_scale_tolerance", "table_diameter_tolerance_mm",
             "tilt_tolerance_deg", "pupil_walk_prior_mm")   # the protocol's rig priors (optional)


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class Protocol:
    """A measuring protocol (the round table and what is reported).

    Attributes
    ----------
    name : str
    source : str
        Absolute path of the TOML file read.
    table_diameter_m : float
        Diameter of the round table, m (the tape runs round its rim).
    square_deg : float
        Table azimuth spanned by one black or white square of the tape, degrees.
    tape_height_mm : float
        Height of the one row of squares, mm.
    channel : {"red", "green", "blue"}
        The channel measured.
    report_angles_deg : tuple of float
        Field angles of the relative-illumination table, degrees (increasing).
    compression_angle_deg : float
        Field angle of the outer edge of the compression square, degrees.
    description : str
    pupil_offset_prior_mm : float
        sd of the pupil offset's prior about 0 where the manifest gives no offset, mm.
    tape_scale_tolerance, table_diameter_tolerance_mm, tilt_tolerance_deg : float
        The rig's build tolerances (1σ of their priors; 0 = exact): the tape's relative
        print scale, the table's diameter (mm), the camera's tilt off horizontal (degrees).
    pupil_walk_prior_mm : float
        sd of the prior (about 0) of the pupil's walk with field angle, mm (0: the walk is
        never fitted); see docs/method.md, "The pupil's walk".
    """

    name: str
    source: str
    table_diameter_m: float
    square_deg: float
    tape_height_mm: float
    channel: str
    report_angles_deg: tuple[float, ...]
    compression_angle_deg: float
    description: str = ""
    pupil_offset_prior_mm: float = 20.0
    tape_scale_tolerance: float = 0.0
    table_diameter_tolerance_mm: float = 0.0
    tilt_tolerance_deg: float = 0.0
    pupil_walk_prior_mm: float = 5.0   # (measure.mapping.rig.PUPIL_WALK_PRIOR_MM)

    @property
    def table_radius_mm(self) -> float:
        """Table radius R in mm (the distance of the tape from the table's centre)."""
        return 500.0 * self.table_diameter_m


@dataclass(frozen=True)
class Shot:
    """One image entry of the manifest (``[[bracket]]``, ``[[mapping]]``, ``[[illumination]]``).

    Attributes
    ----------
    kind : {"bracket", "mapping", "illumination", "board"}
    index : int
        1-based position in its section (as messages count: ``[[mapping]] #2``).
    file : str
        The path as written in the manifest (relative to the session).
    path : Path
        Absolute path of the file.
    exposure_s : float or None
        Nominal exposure time from the manifest, s (None: take it from EXIF).
    rotation_deg : float or None
        Camera pan about the vertical axis, degrees (positive: to the camera's left).
    """

    kind: str
    index: int
    file: str
    path: Path
    exposure_s: float | None = None
    rotation_deg: float | None = None

    @property
    def label(self) -> str:
        """How messages name this entry: ``[[mapping]] #2 (mapping/m01.jpg)``."""
        return f"[[{self.kind}]] #{self.index} ({self.file})"


@dataclass(frozen=True)
class PointsSpec:
    """One ``[[points]]`` entry: a CSV of points at known directions (issue 8).

    Attributes
    ----------
    index : int
        1-based position among the ``[[points]]`` entries.
    file : str
        The CSV as written in the manifest; ``path`` its absolute path.
    image : str or None
        The image the points were measured on (for the report's overlay), as written;
        ``image_path`` its absolute path.
    """

    index: int
    file: str
    path: Path
    image: str | None = None
    image_path: Path | None = None


@dataclass(frozen=True)
class TargetSpec:
    """The ``[target]`` table: the planar board seen in every ``[[board]]`` picture.

    ``inner_corners`` is (columns, rows) of inner corners; ``dictionary`` and ``marker_mm``
    are given for a ChArUco board only (docs/boards.md).
    """

    kind: str
    inner_corners: tuple[int, int]
    square_mm: float
    dictionary: str | None = None
    marker_mm: float | None = None


@dataclass(frozen=True)
class Session:
    """A validated session (CONTRACT.md v1 plus ``[[points]]``).

    Paths are absolute. ``f_number`` is None where the manifest omits it (the pipeline
    takes it from EXIF); ``reuse_response`` / ``reuse_mapping`` are None where absent and
    otherwise an existing session folder or a response.csv / results.json file. ``notes``
    lists tolerated oddities (unknown keys).
    """

    root: Path
    manifest_path: Path
    name: str
    protocol: Protocol
    camera_model: str | None
    pixel_pitch_mm: float
    camera_kind: str
    lens_model: str | None
    f_number: float | None
    pupil_offset_mm: float
    reuse_response: Path | None
    reuse_mapping: Path | None
    bracket: tuple[Shot, ...]
    mapping: tuple[Shot, ...]
    illumination: tuple[Shot, ...]
    points: tuple[PointsSpec, ...] = ()
    notes: tuple[str, ...] = ()
    target: TargetSpec | None = None
    board: tuple[Shot, ...] = ()
    schema: int = SCHEMA
    lens_serial: str | None = None
    pupil_offset_given: bool = True
    rig_tolerances: tuple[tuple[str, float], ...] = ()

    def rig_priors(self) -> dict[str, float | bool]:
        """The rig's prior sds, the manifest's ``[setup]`` over the protocol's: the pupil
        offset's (its tolerance where given, 0 = exact; the protocol's wide prior where
        not), the tape's print scale, the table's diameter (mm), the tilt (degrees)."""
        p, m = self.protocol, dict(self.rig_tolerances)
        pupil_sd = (m.get("pupil_offset_tolerance_mm", 0.0) if self.pupil_offset_given
                    else p.pupil_offset_prior_mm)
        return dict(pupil_offset_sd_mm=pupil_sd, pupil_offset_given=self.pupil_offset_given,
                    tape_scale_sd=m.get("tape_scale_tolerance", p.tape_scale_tolerance),
                    table_diameter_sd_mm=m.get("table_diameter_tolerance_mm",
                                               p.table_diameter_tolerance_mm),
                    tilt_sd_deg=m.get("tilt_tolerance_deg", p.tilt_tolerance_deg),
                    pupil_walk_sd_mm=p.pupil_walk_prior_mm)

    @property
    def shots(self) -> tuple[Shot, ...]:
        """Every image entry: bracket, then mapping, then illumination."""
        return self.bracket + self.mapping + self.illumination

    def image_paths(self) -> tuple[Path, ...]:
        """Every image file the session names (shots and points images), once each."""
        out = [s.path for s in self.shots]
        out += [p.image_path for p in self.points if p.image_path is not None]
        return tuple(dict.fromkeys(out))

    @property
    def reuse_response_kind(self) -> str | None:
        """"session" or "file" (a response.csv) or None."""
        return _reuse_kind(self.reuse_response)

    @property
    def reuse_mapping_kind(self) -> str | None:
        """"session" or "file" (a results.json) or None."""
        return _reuse_kind(self.reuse_mapping)


def _reuse_kind(p: Path | None) -> str | None:
    if p is None:
        return None
    return "session" if p.is_dir() else "file"


# --------------------------------------------------------------------------- validation


class _Check:
    """Typed field readers that raise one-line ManifestErrors naming ``label`` and the key."""

    def __init__(self, label: str):
        self.label = label

    def fail(self, message: str):
        raise ManifestError(f"{self.label}: {message}")

    def number(self, value: Any, key: str, *, positive: bool = False,
               limit: float | None = None) -> float:
        if isinstance(value, bool):
            self.fail(f"{key} must be a number, not a boolean (got {str(value).lower()})")
        if isinstance(value, str):
            self.fail(f"{key} must be a number, not a string (got {value!r})")
        if not isinstance(value, (int, float)):
            self.fail(f"{key} must be a number (got {_toml_type(value)})")
        x = float(value)
        if not math.isfinite(x):
            self.fail(f"{key} must be a finite number (got {value})")
        if positive and x <= 0:
            self.fail(f"{key} must be > 0 (got {value})")
        if limit is not None and abs(x) > limit:
            self.fail(f"{key} must lie within ±{limit:g} (got {value})")
        return x

    def string(self, value: Any, key: str, *, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str):
            self.fail(f"{key} must be a string (got {_toml_type(value)} {_short(value)})")
        if not value.strip():
            self.fail(f"{key} must not be empty")
        if choices is not None and value not in choices:
            self.fail(f"{key} must be one of {', '.join(repr(c) for c in choices)} "
                      f"(got {value!r})")
        return value

    def table(self, value: Any, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(f"[{key}] must be a table (got {_toml_type(value)} {_short(value)})")
        return value

    def array_of_tables(self, value: Any, key: str) -> list:
        if isinstance(value, dict) or not isinstance(value, list) \
                or not all(isinstance(v, dict) for v in value):
            self.fail(f"{key} must be an array of tables, written [[{key}]] "
                      f"(got {_toml_type(value)})")
        return value


def _toml_type(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(value), type(value).__name__)


def _short(value: Any) -> str:
    s = repr(value)
    return s if len(s) <= 40 else s[:37] + "..."


def _note_unknown(notes: list[str], label: str, keys, allowed: set[str], where: str) -> None:
    extra = sorted(set(keys) - allowed)
    near = [(k, difflib.get_close_matches(k, sorted(allowed), n=1, cutoff=0.75)) for k in extra]
    near = [(k, m[0]) for k, m in near if m]
    if near:
        notes.append(f"{label}: unknown key{'s' if len(extra) > 1 else ''} "
                     f"{', '.join(extra)} in {where} ignored (did you mean "
                     + ", ".join(f"{m} for {k}" for k, m in near) + "?)")
        return
    if extra:
        notes.append(f"{label}: unknown key{'s' if len(extra) > 1 else ''} "
                     f"{', '.join(extra)} in {where} ignored")


def _inside(root: Path, rel: str) -> Path | None:
    """Absolute, normalised path of ``rel`` under ``root`` (lexically), or None if outside."""
    candidate = Path(os.path.normpath(root / rel))
    try:
        candidate.relative_to(root)
    except ValueError:
        return None
    return candidate


# --------------------------------------------------------------------------- protocol


def bundled_protocols() -> dict[str, Path]:
    """The bundled protocols by name: the wheel's ``measure/_protocols`` (installed) and the
    checkout's ``protocols/`` (editable install); the installed copy wins."""
    found: dict[str, Path] = {}
    for folder in _protocol_folders():
        for f in sorted(folder.glob("*.toml")):
            found.setdefault(f.stem, f)
    return found


def _protocol_folders() -> list[Path]:
    folders = []
    try:
        installed = resources.files("measure") / "_protocols"
        if installed.is_dir():
            folders.append(Path(str(installed)))
    except (ModuleNotFoundError, TypeError, FileNotFoundError):
        pass
    checkout = Path(__file__).resolve().parent.parent / "protocols"
    if checkout.is_dir():
        folders.append(checkout)
    return folders


def _find_bundled(name: str) -> Path | None:
    try:
        res = resources.files("measure") / "_protocols" / f"{name}.toml"
        if res.is_file():
            return Path(str(res))
    except (ModuleNotFoundError, TypeError, FileNotFoundError):
        pass
    checkout = Path(__file__).resolve().parent.parent / "protocols" / f"{name}.toml"
    return checkout if checkout.is_file() else None


def load_protocol(name_or_path: str | os.PathLike, *, relative_to: str | os.PathLike | None = None,
                  key_label: str = "protocol") -> Protocol:
    """Read and validate a measuring protocol.

    Parameters
    ----------
    name_or_path : str or path
        A bundled protocol's name (``"kumler-bauer-2000"``: ``measure/_protocols/NAME.toml``
        of the installed package, else ``protocols/NAME.toml`` of the checkout), or a path
        to a TOML file (anything with a ``/`` or ending in ``.toml``), relative to
        ``relative_to`` (the session folder) unless absolute.
    relative_to : path, optional
        Folder that relative paths start from (default: the working directory).
    key_label : str
        How a lookup failure names the reference (the manifest passes
        ``"session.toml: protocol"``).

    Returns
    -------
    Protocol

    Raises
    ------
    ManifestError
        Unknown name, missing file, TOML syntax error, or a bad field (one line naming the
        protocol file and the key).

    >>> load_protocol("kumler-bauer-2000").square_deg
    2.0
    """
    text = os.fspath(name_or_path)
    base = Path(relative_to) if relative_to is not None else Path.cwd()
    looks_like_path = ("/" in text or os.sep in text or text.endswith(".toml")
                       or isinstance(name_or_path, os.PathLike))
    if not text.strip():
        raise ManifestError(f"{key_label} must not be empty")
    if looks_like_path:
        path = Path(text)
        if not path.is_absolute():
            path = base / path
        if not path.is_file():
            raise ManifestError(f"{key_label}: protocol file {text!r} not found "
                                f"(looked at {path})")
    else:
        found = _find_bundled(text) if _PROTOCOL_NAME.match(text) else None
        if found is None:
            names = ", ".join(sorted(bundled_protocols())) or "none"
            raise ManifestError(f"{key_label}: unknown protocol {text!r} (bundled: {names}; "
                                "or give a path to a .toml file)")
        path = found
    return _read_protocol(path.resolve())


def _read_protocol(path: Path) -> Protocol:
    label = path.name
    data = _read_toml(path, label)
    c = _Check(label)
    if "schema" in data and (isinstance(data["schema"], bool) or data["schema"] != 1):
        c.fail(f"unknown schema {data['schema']!r} (this version reads schema = 1)")
    for key in ("table_diameter_m", "square_deg", "tape_height_mm", "report_angles_deg",
                "compression_angle_deg"):
        if key not in data:
            c.fail(f"{key} is missing")
    name = c.string(data["name"], "name") if "name" in data else path.stem
    desc = c.string(data["description"], "description") if "description" in data else ""
    table_d = c.number(data["table_diameter_m"], "table_diameter_m", positive=True)
    if not 0.05 <= table_d <= 20:
        c.fail(f"table_diameter_m must be between 0.05 and 20 m (got {table_d:g})")
    square = c.number(data["square_deg"], "square_deg", positive=True)
    if square > 45:
        c.fail(f"square_deg must be ≤ 45 (got {square:g})")
    tape_h = c.number(data["tape_height_mm"], "tape_height_mm", positive=True)
    channel = c.string(data.get("channel", "green"), "channel", choices=CHANNELS)
    angles = data["report_angles_deg"]
    if not isinstance(angles, list) or not angles:
        c.fail(f"report_angles_deg must be a non-empty array of numbers "
               f"(got {_toml_type(angles)})")
    vals = tuple(c.number(a, f"report_angles_deg[{i}]", positive=True)
                 for i, a in enumerate(angles))
    for i, a in enumerate(vals):
        if a >= 180:
            c.fail(f"report_angles_deg[{i}] must be < 180 (got {a:g})")
    if list(vals) != sorted(set(vals)):
        c.fail("report_angles_deg must be increasing without repeats "
               f"(got {', '.join(f'{a:g}' for a in vals)})")
    comp = c.number(data["compression_angle_deg"], "compression_angle_deg", positive=True)
    if not square < comp < 180:
        c.fail(f"compression_angle_deg must lie between square_deg and 180 (got {comp:g})")
    rig = {k: _tolerance(c, data, k, k) for k in _RIG_KEYS if k in data}
    return Protocol(name=name, source=str(path), table_diameter_m=table_d, square_deg=square,
                    tape_height_mm=tape_h, channel=channel, report_angles_deg=vals,
                    compression_angle_deg=comp, description=desc, **rig)


def _tolerance(c: _Check, table: dict, key: str, label: str) -> float:
    """A rig tolerance (a 1σ prior width): a finite number ≥ 0."""
    x = c.number(table[key], label)
    if x < 0:
        c.fail(f"{label} must be ≥ 0 (got {x:g})")
    return x


def _read_toml(path: Path, label: str) -> dict:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ManifestError(f"{label}: not found ({path})") from None
    except OSError as exc:
        raise ManifestError(f"{label}: cannot be read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ManifestError(f"{label}: not UTF-8 text (byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(f"{label}: TOML syntax error: {exc}") from None


# --------------------------------------------------------------------------- session


def load_session(folder: str | os.PathLike) -> Session:
    """Read and validate a session folder's ``session.toml``.

    Parameters
    ----------
    folder : str or path
        The session folder (or its ``session.toml``).

    Returns
    -------
    Session

    Raises
    ------
    ManifestError
        Any problem with the manifest, its protocol, its files or its reuse paths, as one
        line naming ``session.toml`` and the key.
    """
    root, manifest = _session_folder(Path(folder))
    label = MANIFEST
    data = _read_toml(manifest, label)
    c = _Check(label)
    notes: list[str] = []
    _unknown_picture_tables(c, data)
    _note_unknown(notes, label, data.keys(), _TOP_KEYS, "the top level")
    schema, name = _header(c, data, root)
    camera_model, pitch, kind = _camera_table(c, notes, data)
    lens_model, lens_serial, f_number = _lens_table(c, notes, data)
    # the protocol after [camera] and [lens]: the fields are checked in the contract's order
    if "protocol" not in data:
        c.fail("protocol is missing (e.g. protocol = \"kumler-bauer-2000\")")
    proto_ref = c.string(data["protocol"], "protocol")
    protocol = load_protocol(proto_ref, relative_to=root, key_label=f"{label}: protocol")
    setup, pupil, rig_tol = _setup_table(c, notes, data, protocol)
    reuse_response, reuse_mapping = _reuse_table(c, notes, data, root)
    sections, points, target, board = _pictures(c, notes, data, root)
    return Session(root=root, manifest_path=manifest, name=name, protocol=protocol,
                   camera_model=camera_model, pixel_pitch_mm=pitch, camera_kind=kind,
                   lens_model=lens_model, f_number=f_number, pupil_offset_mm=pupil,
                   reuse_response=reuse_response, reuse_mapping=reuse_mapping,
                   bracket=sections["bracket"], mapping=sections["mapping"],
                   illumination=sections["illumination"], points=points,
                   notes=tuple(notes), schema=schema, lens_serial=lens_serial,
                   pupil_offset_given="pupil_offset_mm" in setup, rig_tolerances=rig_tol,
                   target=target, board=board)


def _session_folder(folder: Path) -> tuple[Path, Path]:
    """The session's resolved root and its manifest (a folder, or its session.toml)."""
    if folder.name == MANIFEST and folder.is_file():
        folder = folder.parent
    if not folder.exists():
        raise ManifestError(f"{folder}: session folder not found")
    if not folder.is_dir():
        raise ManifestError(f"{folder}: not a folder (a session is a folder with a "
                            f"{MANIFEST})")
    root = folder.resolve()
    manifest = root / MANIFEST
    if not manifest.is_file():
        raise ManifestError(f"{folder}: no {MANIFEST} (not a session folder)")
    return root, manifest


def _header(c: _Check, data: dict, root: Path) -> tuple[int, str]:
    """schema and name."""
    if "schema" not in data:
        c.fail(f"schema is missing (write schema = {SCHEMA} at the top)")
    schema = data["schema"]
    if isinstance(schema, bool) or not isinstance(schema, int) or schema != SCHEMA:
        c.fail(f"unknown schema {_short(schema)} (this version reads schema = {SCHEMA})")
    name = c.string(data["name"], "name") if "name" in data else root.name
    if any(ch in name for ch in "/\\\0") or name in (".", ".."):
        c.fail(f"name must not contain path separators (got {name!r})")
    return schema, name


def _camera_table(c: _Check, notes: list[str], data: dict):
    """[camera]: model, pixel_pitch_mm (required), kind."""
    if "camera" not in data:
        c.fail("[camera] is missing (camera.pixel_pitch_mm is required)")
    camera = c.table(data["camera"], "camera")
    _note_unknown(notes, MANIFEST, camera.keys(), _SECTION_KEYS["camera"], "[camera]")
    camera_model = c.string(camera["model"], "camera.model") if "model" in camera else None
    if "pixel_pitch_mm" not in camera:
        c.fail("camera.pixel_pitch_mm is missing (the sensor pixel pitch, or 25.4/dpi "
               "for a film scan)")
    pitch = c.number(camera["pixel_pitch_mm"], "camera.pixel_pitch_mm", positive=True)
    if pitch > 1.0:
        c.fail(f"camera.pixel_pitch_mm must be ≤ 1 mm (got {pitch:g}; in mm, not µm)")
    kind = c.string(camera.get("kind", "digital"), "camera.kind", choices=CAMERA_KINDS)
    return camera_model, pitch, kind


def _lens_table(c: _Check, notes: list[str], data: dict):
    """[lens]: model, serial, f_number."""
    lens = c.table(data.get("lens", {}), "lens")
    _note_unknown(notes, MANIFEST, lens.keys(), _SECTION_KEYS["lens"], "[lens]")
    lens_model = c.string(lens["model"], "lens.model") if "model" in lens else None
    lens_serial = c.string(lens["serial"], "lens.serial") if "serial" in lens else None
    f_number = None
    if "f_number" in lens:
        f_number = c.number(lens["f_number"], "lens.f_number", positive=True)
        if not 0.5 <= f_number <= 256:
            c.fail(f"lens.f_number must be between 0.5 and 256 (got {f_number:g})")
    return lens_model, lens_serial, f_number


def _setup_table(c: _Check, notes: list[str], data: dict, protocol):
    """[setup]: the pupil offset and the rig's tolerances."""
    setup = c.table(data.get("setup", {}), "setup")
    _note_unknown(notes, MANIFEST, setup.keys(), _SECTION_KEYS["setup"], "[setup]")
    pupil = 0.0
    if "pupil_offset_mm" in setup:
        pupil = c.number(setup["pupil_offset_mm"], "setup.pupil_offset_mm")
        if abs(pupil) >= protocol.table_radius_mm:
            c.fail(f"setup.pupil_offset_mm must lie within the table (|offset| < "
                   f"{protocol.table_radius_mm:g} mm; got {pupil:g})")
    rig_tol = tuple((k, _tolerance(c, setup, k, f"setup.{k}"))
                    for k in sorted(_SECTION_KEYS["setup"] - {"pupil_offset_mm"}) if k in setup)
    if "pupil_offset_tolerance_mm" in setup and "pupil_offset_mm" not in setup:
        c.fail("setup.pupil_offset_tolerance_mm needs setup.pupil_offset_mm (the centre of "
               "its prior)")
    return setup, pupil, rig_tol


def _reuse_table(c: _Check, notes: list[str], data: dict, root: Path):
    """[reuse]: another session's response and mapping."""
    reuse = c.table(data.get("reuse", {}), "reuse")
    _note_unknown(notes, MANIFEST, reuse.keys(), _SECTION_KEYS["reuse"], "[reuse]")
    return (_reuse_path(c, reuse, "response", root, "response.csv", ".csv"),
            _reuse_path(c, reuse, "mapping", root, "results.json", ".json"))


def _pictures(c: _Check, notes: list[str], data: dict, root: Path):
    """[[bracket]], [[mapping]], [[illumination]], [[points]] (issue 8), and [target] with
    its [[board]] pictures (planar boards, issue 17); no file named twice."""
    seen: dict[Path, str] = {}
    sections: dict[str, tuple[Shot, ...]] = {}
    for section in SHOT_KINDS:
        entries = c.array_of_tables(data[section], section) if section in data else []
        sections[section] = tuple(_shot(c, notes, section, i, entry, root, seen)
                                  for i, entry in enumerate(entries, start=1))
    entries = c.array_of_tables(data["points"], "points") if "points" in data else []
    points = tuple(_points(c, notes, i, entry, root, seen)
                   for i, entry in enumerate(entries, start=1))
    target = _target(c, notes, data["target"]) if "target" in data else None
    entries = c.array_of_tables(data["board"], "board") if "board" in data else []
    if entries and target is None:
        c.fail("[[board]] pictures need a [target] table (kind, inner_corners, square_mm)")
    board = tuple(_board_shot(c, notes, i, e, root, seen) for i, e in enumerate(entries, 1))
    return sections, points, target, board


def _reuse_path(c: _Check, reuse: dict, key: str, root: Path, what: str,
                suffix: str) -> Path | None:
    if key not in reuse:
        return None
    text = c.string(reuse[key], f"reuse.{key}")
    p = Path(text)
    if not p.is_absolute():
        p = root / p
    p = Path(os.path.normpath(p))
    if p.is_dir():
        if not (p / MANIFEST).is_file():
            c.fail(f"reuse.{key} = {text!r} is a folder without a {MANIFEST} "
                   f"(give a session folder or a {what})")
        if p.resolve() == root:
            c.fail(f"reuse.{key} = {text!r} is this session itself")
        return p.resolve()
    if p.is_file():
        if p.suffix.lower() != suffix:
            c.fail(f"reuse.{key} = {text!r} is neither a session folder nor a {what} "
                   f"(a *{suffix} file)")
        return p.resolve()
    c.fail(f"reuse.{key} = {text!r} not found (looked at {p})")
    return None  # unreachable


def _file_ref(c: _Check, value: Any, where: str, root: Path, seen: dict[Path, str],
              *, unique: bool = True) -> tuple[str, Path]:
    """Validate a session-relative file reference; return (as written, absolute path)."""
    if not isinstance(value, str):
        c.fail(f"{where} file must be a string (got {_toml_type(value)} {_short(value)})")
    if not value.strip():
        c.fail(f"{where} file must not be empty")
    path = _inside(root, value)  # absolute paths are fine where they lie below the root
    if path is None:
        c.fail(f"{where} is outside the session folder (files must lie below it)")
    if path == root:
        c.fail(f"{where} names the session folder itself, not a file")
    if not path.exists():
        c.fail(f"{where} file not found")
    if not path.is_file():
        c.fail(f"{where} is not a file")
    if unique:
        key = path.resolve()
        if key in seen:
            c.fail(f"{where} repeats {seen[key]} (each image is listed once)")
        seen[key] = where.split(" (")[0]
    return value, path


def _entry_file(c: _Check, notes: list[str], table: str, keys, index: int, entry: dict,
                root: Path, seen: dict[Path, str]) -> tuple[str, str, Path]:
    """A picture table's label for messages, its unknown keys noted, and its ``file``
    (required, inside the session, named once)."""
    written = entry.get("file")
    where = f"[[{table}]] #{index}" + (f" ({written})" if isinstance(written, str) else "")
    _note_unknown(notes, c.label, entry.keys(), keys, where)
    if "file" not in entry:
        c.fail(f"{where} has no file")
    file, path = _file_ref(c, entry["file"], where, root, seen)
    return where, file, path


def _shot(c: _Check, notes: list[str], section: str, index: int, entry: dict, root: Path,
          seen: dict[Path, str]) -> Shot:
    where, file, path = _entry_file(c, notes, section, _SHOT_KEYS[section], index, entry,
                                    root, seen)
    exposure = None
    if "exposure_s" in entry:
        exposure = c.number(entry["exposure_s"], f"{where} exposure_s", positive=True)
        if exposure > 3600:
            c.fail(f"{where} exposure_s must be ≤ 3600 s (got {exposure:g})")
    rotation = None
    if "rotation_deg" in entry and section != "bracket":
        rotation = c.number(entry["rotation_deg"], f"{where} rotation_deg", limit=360.0)
    elif section == "illumination":
        c.fail(f"{where} has no rotation_deg")
    return Shot(kind=section, index=index, file=file, path=path, exposure_s=exposure,
                rotation_deg=rotation)


def _points(c: _Check, notes: list[str], index: int, entry: dict, root: Path,
            seen: dict[Path, str]) -> PointsSpec:
    where, file, path = _entry_file(c, notes, "points", _POINTS_KEYS, index, entry, root, seen)
    image = image_path = None
    if "image" in entry:
        image, image_path = _file_ref(c, entry["image"], f"{where} image", root, seen,
                                      unique=False)
    return PointsSpec(index=index, file=file, path=path, image=image, image_path=image_path)


def _unknown_picture_tables(c: _Check, data: dict) -> None:
    """An unknown ``[[...]]`` table named like a picture table is an error: its pictures
    would be silently ignored (a typo such as ``[[boards]]``)."""
    for key in sorted(set(data) - _TOP_KEYS):
        value = data[key]
        if not (isinstance(value, list) and value and all(isinstance(v, dict) for v in value)):
            continue
        match = difflib.get_close_matches(key, _PICTURE_TABLES, n=1, cutoff=0.6)
        if match:
            c.fail(f"unknown table [[{key}]] (did you mean [[{match[0]}]]?): its "
                   f"{len(value)} entr{'y' if len(value) == 1 else 'ies'} would be ignored")


def _target(c: _Check, notes: list[str], value: Any) -> TargetSpec:
    t = c.table(value, "target")
    _note_unknown(notes, c.label, t.keys(), _TARGET_KEYS, "[target]")
    for key in ("kind", "inner_corners", "square_mm"):
        if key not in t:
            c.fail(f"target.{key} is missing")
    kind = c.string(t["kind"], "target.kind", choices=TARGET_KINDS)
    corners = t["inner_corners"]
    if not (isinstance(corners, list) and len(corners) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 2
                    for v in corners)):
        c.fail(f"target.inner_corners must be two integers >= 2, [columns, rows] (got "
               f"{_short(corners)})")
    square = c.number(t["square_mm"], "target.square_mm", positive=True)
    dictionary = marker = None
    if kind == "charuco":
        for key in ("dictionary", "marker_mm"):
            if key not in t:
                c.fail(f"target.{key} is missing (a ChArUco board needs it)")
        dictionary = c.string(t["dictionary"], "target.dictionary")
        if not re.fullmatch(r"DICT_[A-Z0-9_]+", dictionary):
            c.fail(f"target.dictionary must name an ArUco dictionary such as "
                   f"\"DICT_5X5_100\" (got {dictionary!r})")
        marker = c.number(t["marker_mm"], "target.marker_mm", positive=True)
        if marker >= square:
            c.fail(f"target.marker_mm must be smaller than target.square_mm ({marker:g} >= "
                   f"{square:g})")
    return TargetSpec(kind=kind, inner_corners=(int(corners[0]), int(corners[1])),
                      square_mm=square, dictionary=dictionary, marker_mm=marker)


def _board_shot(c: _Check, notes: list[str], index: int, entry: dict, root: Path,
                seen: dict[Path, str]) -> Shot:
    where, file, path = _entry_file(c, notes, "board", _BOARD_KEYS, index, entry, root, seen)
    exposure = None
    if "exposure_s" in entry:
        exposure = c.number(entry["exposure_s"], f"{where} exposure_s", positive=True)
    return Shot(kind="board", index=index, file=file, path=path, exposure_s=exposure)
