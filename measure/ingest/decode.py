"""Image ingest: camera raw (rawpy/LibRaw), TIFF, JPEG and PNG into :class:`Image`.

One entry point, :func:`read_image`, turns a file into an :class:`Image` holding one
:class:`Plane` per requested channel ("red", "green", "blue"), plus the file's hash, bit
depth, exposure time (manifest or EXIF, and which won) and notes.

Camera raw (any Bayer layout, read from LibRaw's ``raw_pattern`` / ``color_desc``) is
returned **linear** and **without demosaicing**: each 2×2 CFA block gives one plane pixel.
The green plane is the mean of the block's two green sites and sits at the block centre
(``x0_px = y0_px = 0.5``, ``step_px = 2``); red and blue come from their single site at
that site's own position. Data are ``(code − black) / (white − black)`` in float32, per
channel black level; sites at or above the white level are masked (``valid = False``).
Values slightly below 0 (read noise around black) are kept, not clipped: clipping would
bias the mean of dark regions.

TIFF, JPEG and PNG keep their integer codes (uint8 / uint16, not float, to save memory);
they are not linear and need the camera response (``Image.linear`` is False). A gray
image gives the same plane for every channel.

Files are read once into memory (read-only), hashed (sha256) and decoded from the bytes;
nothing is ever written. Every failure is an :class:`~measure.errors.ImageError` whose
one-line message starts with the file's name.

See docs/conventions.md for pixel coordinates and docs/architecture.md for the fields.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import math
import threading
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from measure.errors import ImageError

__all__ = ["CHANNELS", "PLANE_CHANNELS", "RAW_EXTENSIONS", "Image", "Plane", "check_same_size",
           "read_exif", "read_image"]

CHANNELS = ("red", "green", "blue")
#: What :func:`read_image` can also give: ``green_full``, the green plane at every sensor
#: site (raw: the two green sites of each block where they are, the other two sites the
#: mean of their four green neighbours; other formats: the green plane itself). For
#: frames too small for the 2×2 green plane to resolve the checker tape.
PLANE_CHANNELS = (*CHANNELS, "green_full")

#: File name endings read through LibRaw (lower case, without the dot).
RAW_EXTENSIONS = frozenset({
    "3fr", "ari", "arw", "bay", "cap", "cr2", "cr3", "crw", "dcr", "dcs", "dng", "drf",
    "eip", "erf", "fff", "iiq", "k25", "kdc", "mdc", "mef", "mos", "mrw", "nef", "nrw",
    "orf", "pef", "ptx", "pxn", "r3d", "raf", "raw", "rw2", "rwl", "rwz", "sr2", "srf",
    "srw", "x3f",
})

#: EXIF and manifest exposure times that differ by more than this (relative) get a note.
EXPOSURE_DISAGREEMENT = 0.05

_SIGNATURES = (
    (b"\xff\xd8\xff", "jpeg"),
    (b"\x89PNG\r\n\x1a\n", "png"),
    (b"II*\x00", "tiff"),
    (b"MM\x00*", "tiff"),
    (b"II+\x00", "tiff"),  # BigTIFF
    (b"MM\x00+", "tiff"),
)

_LOG = logging.getLogger(__name__)


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True, eq=False)
class Plane:
    """One channel of an image, possibly at a coarser grid than the sensor.

    Attributes
    ----------
    data : ndarray, shape (H, W)
        float32 linear signal (nominally in [0, 1]) for raw files; the uint8 / uint16
        pixel codes otherwise. Read-only.
    valid : ndarray of bool, shape (H, W), or None
        True where the pixel is usable (raw: not saturated); None means all valid.
    x0_px, y0_px, step_px : float
        Plane pixel (row i, col j) sits at sensor point (x0 + step·j, y0 + step·i), in
        sensor pixels with (0, 0) the centre of the top-left sensor pixel.
    """

    data: np.ndarray  # shape (H, W)
    valid: np.ndarray | None  # shape (H, W) bool, or None
    x0_px: float = 0.0
    y0_px: float = 0.0
    step_px: float = 1.0

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the plane (numpy order: rows, cols)."""
        return self.data.shape  # type: ignore[return-value]

    def coords(self) -> tuple[np.ndarray, np.ndarray]:
        """Sensor coordinates of every plane pixel.

        Returns
        -------
        x_px, y_px : ndarray, shape (H, W), float64
            Sensor x (right) and y (down) of plane pixel (i, j) (numpy indexing [i, j]).

        >>> p = Plane(np.zeros((2, 3), np.float32), None, 0.5, 0.5, 2.0)
        >>> x, y = p.coords()
        >>> x[0].tolist(), y[:, 0].tolist()
        ([0.5, 2.5, 4.5], [0.5, 2.5])
        """
        h, w = self.data.shape
        x = self.x0_px + self.step_px * np.arange(w, dtype=np.float64)
        y = self.y0_px + self.step_px * np.arange(h, dtype=np.float64)
        return np.broadcast_to(x, (h, w)).copy(), np.broadcast_to(y[:, None], (h, w)).copy()

    def valid_mask(self) -> np.ndarray:
        """The validity mask as a bool array, shape (H, W) (all True where ``valid`` is None)."""
        if self.valid is None:
            return np.ones(self.data.shape, dtype=bool)
        return self.valid


@dataclass(frozen=True, eq=False)
class Image:
    """One decoded image file.

    Attributes
    ----------
    file : str
        The name the caller gave (the manifest's ``file``), else the file's name.
    path : Path
        Absolute path of the file.
    sha256 : str
        Hex digest of the file bytes.
    format : {"raw", "tiff", "jpeg", "png"}
    linear : bool
        True for camera raw (data are linear); False where codes need a response curve.
    bits : int
        Bit depth of the codes (raw: of the white level).
    code_max : int
        Largest code (2**bits − 1 for TIFF/JPEG/PNG; the white level for raw).
    width_px, height_px : int
        Size of the stored frame in sensor pixels (raw: the visible area).
    planes : dict[str, Plane]
        The requested channels.
    exposure_s : float or None
        The exposure time used: the manifest's where given, else EXIF's.
    exposure_source : {"manifest", "exif", "none"}
    f_number : float or None
        The f-number used: the manifest's where given, else EXIF's (None: neither).
    black_level : tuple of float or None
        Raw: black level per CFA colour index (LibRaw order of ``color_desc``).
    white_level : float or None
        Raw: the saturation code used for masking and scaling (the smallest channel one).
    notes : tuple of str
        Remarks worth reporting (EXIF disagreement, clipped levels, orientation...).
    camera_model : str or None
        EXIF make and model.
    exif_exposure_s : float or None
        EXIF exposure time, whether or not it was used.
    cfa_pattern : str or None
        Raw: the 2×2 CFA layout read row by row, e.g. "RGGB".
    metadata : dict
        Raw: per-channel white levels, LibRaw's own white level, ``color_desc``.
    f_number_source : {"manifest", "exif", "none"}
    exif_f_number : float or None
        EXIF f-number, whether or not it was used.
    """

    file: str
    path: Path
    sha256: str
    format: str
    linear: bool
    bits: int
    code_max: int
    width_px: int
    height_px: int
    planes: dict[str, Plane]
    exposure_s: float | None
    exposure_source: str
    f_number: float | None
    black_level: tuple[float, ...] | None
    white_level: float | None
    notes: tuple[str, ...] = ()
    camera_model: str | None = None
    exif_exposure_s: float | None = None
    cfa_pattern: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    f_number_source: str = "none"
    exif_f_number: float | None = None

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height) in sensor pixels."""
        return self.width_px, self.height_px

    def plane(self, channel: str = "green") -> Plane:
        """The plane of ``channel``; ImageError naming the file where it was not decoded."""
        try:
            return self.planes[channel]
        except KeyError:
            raise ImageError(f"{self.file}: channel {channel!r} was not decoded "
                             f"(have {', '.join(self.planes) or 'none'})") from None


# --------------------------------------------------------------------------- public API


def read_image(path: str | Path, *, name: str | None = None,
               channels: Sequence[str] = ("green",),
               exposure_s: float | None = None, f_number: float | None = None,
               sha256: str | None = None) -> Image:
    """Decode one image file into an :class:`Image`.

    Parameters
    ----------
    path : str or Path
        The file: camera raw (by its ending, see :data:`RAW_EXTENSIONS`), TIFF, JPEG or
        PNG (by the file's signature, not its name).
    name : str, optional
        How messages name the file (e.g. the manifest's ``bracket/b03.jpg``); default the
        file's name.
    channels : sequence of {"red", "green", "blue"}
        The planes to decode (only these are built: decoding is the pipeline's floor).
    exposure_s : float, optional
        The manifest's exposure time in seconds; it wins over EXIF (a note is recorded
        where they disagree by more than 5 %).
    f_number : float, optional
        The manifest's f-number (``lens.f_number``); it wins over EXIF likewise.
    sha256 : str, optional
        The file's digest where the caller has just computed it (the image store hashes
        every file when a run starts): not computed again (a 24 MP DNG: 48 MB).

    Returns
    -------
    Image

    Raises
    ------
    ImageError
        Missing, empty, truncated, corrupt or non-image file; raw data that are not a
        Bayer mosaic; an unsupported sample type. The message starts with ``name``.
    """
    path = Path(path)
    label = name if name is not None else path.name
    wanted = _check_channels(channels, label)
    exposure_s = _positive_or_none(exposure_s, "exposure_s", label)
    f_number = _positive_or_none(f_number, "f_number", label)
    data = _read_bytes(path, label)
    kind = _sniff(data, path)
    if kind == "unknown":
        raise ImageError(f"{label}: not an image (unrecognised file signature "
                         f"{data[:8]!r})")
    # hashlib and the decoders release the GIL: hash while decoding (the decode floor)
    hasher = (None if sha256 is not None
              else _Sha256Thread(data) if len(data) > _THREAD_HASH_BYTES else None)
    try:
        if kind == "raw":
            fields = _decode_raw(data, label, wanted)
        elif kind == "tiff":
            fields = _decode_tiff(data, label, wanted)
        else:
            fields = _decode_cv2(data, label, wanted, kind)
    finally:
        digest = (sha256 if sha256 is not None else hasher.result() if hasher is not None
                  else hashlib.sha256(data).hexdigest())
    exif = _exif_from_bytes(data, label)
    if kind == "raw":  # LibRaw's values where the EXIF (or exifread) has none
        libraw = fields.pop("_exif")
        for key in ("exposure_s", "f_number"):
            if exif[key] is None:
                exif[key] = libraw[key]
    notes = list(fields.pop("notes"))
    exif_exposure = exif.get("exposure_s")
    used, source = _manifest_or_exif(
        exposure_s, exif_exposure, notes,
        lambda m, e: f"{label}: manifest exposure_s {m:.6g} s used; EXIF says {e:.6g} s "
                     f"({100 * (e / m - 1):+.1f} %)")
    used_f, f_source = _manifest_or_exif(
        f_number, exif.get("f_number"), notes,
        lambda m, e: f"{label}: manifest f_number {m:g} used; EXIF says f/{e:g}")
    orientation = exif.get("orientation")
    if orientation not in (None, 1):
        notes.append(f"{label}: EXIF orientation {orientation} ignored; geometry is in the "
                     "frame as stored")
    return Image(file=label, path=path.resolve(), sha256=digest, format=kind,
                 exposure_s=used, exposure_source=source, f_number=used_f,
                 notes=tuple(notes), camera_model=exif.get("camera_model"),
                 exif_exposure_s=exif_exposure, f_number_source=f_source,
                 exif_f_number=exif.get("f_number"), **fields)


def read_exif(path: str | Path) -> dict[str, Any]:
    """Exposure time, f-number and camera model from a file's EXIF (or LibRaw for raw).

    Returns
    -------
    dict
        ``exposure_s`` (float s or None), ``f_number`` (float or None), ``camera_model``
        (str or None), ``orientation`` (int or None). Missing tags give None; a file
        whose metadata cannot be parsed gives all None (decoding will say what is wrong).
    """
    path = Path(path)
    data = _read_bytes(path, path.name)
    if _sniff(data, path) == "raw":
        return _raw_exif(data, path.name)
    return _exif_from_bytes(data, path.name)


def check_same_size(images: Iterable[Image]) -> tuple[int, int]:
    """Check that every image has the same frame size; return it as (width, height) px.

    The size most images share is the session's; the first image that differs is named.

    Raises
    ------
    ImageError
        ``"<file>: 4000×3000 px, but the session's images are 6000×4000 px (like <file>)"``.
    """
    images = list(images)
    if not images:
        raise ImageError("no images to compare sizes of")
    counts = Counter(im.size_px for im in images)
    common, _ = counts.most_common(1)[0]
    if len(counts) > 1:
        # on a tie the first image's size is taken as the session's
        top = max(counts.values())
        common = next(im.size_px for im in images if counts[im.size_px] == top)
        ref = next(im for im in images if im.size_px == common)
        odd = next(im for im in images if im.size_px != common)
        raise ImageError(f"{odd.file}: {odd.width_px}×{odd.height_px} px, but the session's "
                         f"images are {common[0]}×{common[1]} px (like {ref.file})")
    return common


# --------------------------------------------------------------------------- helpers


_THREAD_HASH_BYTES = 4 << 20  # files above 4 MB are hashed in a thread while decoding


class _Sha256Thread(threading.Thread):
    """sha256 of ``data`` computed in a background thread (hashlib releases the GIL)."""

    def __init__(self, data: bytes):
        super().__init__(name="measure-ingest-sha256", daemon=True)
        self._data = data
        self._digest = ""
        self.start()

    def run(self) -> None:
        self._digest = hashlib.sha256(self._data).hexdigest()

    def result(self) -> str:
        self.join()
        return self._digest


def _manifest_or_exif(manifest, exif_value, notes: list, disagreement) -> tuple:
    """(value, source): the manifest's value wins over EXIF; a disagreement beyond
    EXPOSURE_DISAGREEMENT is noted with ``disagreement(manifest, exif)``."""
    if manifest is not None:
        if exif_value is not None and abs(exif_value / manifest - 1) > EXPOSURE_DISAGREEMENT:
            notes.append(disagreement(manifest, exif_value))
        return manifest, "manifest"
    if exif_value is not None:
        return exif_value, "exif"
    return None, "none"


def _positive_or_none(value, key: str, label: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or value <= 0:
        raise ImageError(f"{label}: {key} must be a number > 0 (got {value!r})")
    return float(value)


def _check_channels(channels: Sequence[str], label: str) -> tuple[str, ...]:
    if isinstance(channels, str):
        channels = (channels,)
    out = tuple(dict.fromkeys(channels))
    bad = [c for c in out if c not in PLANE_CHANNELS]
    if bad or not out:
        raise ImageError(f"{label}: channels must be some of {', '.join(PLANE_CHANNELS)} "
                         f"(got {list(channels)!r})")
    return out


def _read_bytes(path: Path, label: str) -> bytes:
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise ImageError(f"{label}: file not found ({path})") from None
    except IsADirectoryError:
        raise ImageError(f"{label}: is a folder, not an image file ({path})") from None
    except OSError as exc:
        raise ImageError(f"{label}: cannot be read ({exc.strerror or exc})") from None
    if not data:
        raise ImageError(f"{label}: empty file (0 bytes)")
    return data


def _sniff(data: bytes, path: Path) -> str:
    """"raw", "tiff", "jpeg", "png" or "unknown" from the signature and the file ending."""
    ext = path.suffix.lower().lstrip(".")
    for magic, kind in _SIGNATURES:
        if data.startswith(magic):
            if kind == "tiff" and ext in RAW_EXTENSIONS:
                return "raw"  # DNG, NEF, CR2, ... are TIFF containers
            return kind
    if ext in RAW_EXTENSIONS:
        return "raw"  # CRW, RAF, X3F, MRW, KDC... have their own signatures
    return "unknown"


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _ratio_value(v) -> float | None:
    """A float from an exifread value (Ratio, int, or list of them); None if unusable."""
    vals = getattr(v, "values", v)
    if isinstance(vals, (list, tuple)):
        if not vals:
            return None
        vals = vals[0]
    try:
        if hasattr(vals, "num") and hasattr(vals, "den"):
            if vals.den == 0:
                return None
            x = vals.num / vals.den
        else:
            x = float(vals)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if math.isfinite(x) and x > 0 else None


def _exif_from_bytes(data: bytes, label: str) -> dict[str, Any]:
    """EXIF exposure time, f-number, model, orientation through exifread."""
    out: dict[str, Any] = {"exposure_s": None, "f_number": None, "camera_model": None,
                           "orientation": None}
    import exifread

    logging.getLogger("exifread").setLevel(logging.ERROR)
    try:
        tags = exifread.process_file(io.BytesIO(data), details=False)
    except Exception as exc:  # a third-party parser on untrusted bytes may raise anything
        _LOG.debug("%s: EXIF not parsed (%s)", label, exc)
        return out

    def first(*keys):
        for k in keys:
            if k in tags:
                return tags[k]
        return None

    exp = _ratio_value(first("EXIF ExposureTime", "Image ExposureTime"))
    if exp is None:
        tv = first("EXIF ShutterSpeedValue", "Image ShutterSpeedValue")
        tv = getattr(tv, "values", None)
        if tv:
            v = tv[0]
            try:
                exp = 2.0 ** (-(v.num / v.den)) if hasattr(v, "num") else 2.0 ** -float(v)
            except (ZeroDivisionError, TypeError, ValueError, OverflowError):
                exp = None
    out["exposure_s"] = exp
    fn = _ratio_value(first("EXIF FNumber", "Image FNumber"))
    if fn is None:
        av = first("EXIF ApertureValue", "Image ApertureValue")
        av_f = _ratio_value(av) if av is not None else None
        if av_f is not None:
            fn = math.sqrt(2.0) ** av_f
    out["f_number"] = fn
    make = first("Image Make")
    model = first("Image Model")
    out["camera_model"] = _join_model(str(make) if make is not None else "",
                                      str(model) if model is not None else "")
    ori = first("Image Orientation")
    if ori is not None and getattr(ori, "values", None):
        with contextlib.suppress(TypeError, ValueError):
            out["orientation"] = int(ori.values[0])
    return out


def _join_model(make: str, model: str) -> str | None:
    make, model = make.strip(" \x00"), model.strip(" \x00")
    if model and make and not model.lower().startswith(make.split()[0].lower()):
        return f"{make} {model}"
    return model or make or None


# --------------------------------------------------------------------------- raw


def _decode_raw(data: bytes, label: str, wanted: tuple[str, ...]) -> dict[str, Any]:
    import rawpy

    try:
        raw = rawpy.imread(io.BytesIO(data))
    except rawpy.LibRawFileUnsupportedError:
        raise ImageError(f"{label}: not a raw file LibRaw can read (unsupported or not "
                         "camera raw)") from None
    except (rawpy.LibRawError, rawpy.NotSupportedError) as exc:
        raise ImageError(f"{label}: corrupt or truncated raw file "
                         f"({type(exc).__name__}: {exc})") from None
    notes: list[str] = []
    with raw:
        try:
            raw_type = raw.raw_type
            visible = raw.raw_image_visible  # a view into LibRaw's buffer: use before close
        except (rawpy.LibRawError, rawpy.NotSupportedError) as exc:
            raise ImageError(f"{label}: corrupt or truncated raw file "
                             f"({type(exc).__name__}: {exc})") from None
        if raw_type != rawpy.RawType.Flat or visible is None or visible.ndim != 2:
            shape = "×".join(str(s) for s in np.shape(visible)) if visible is not None else "?"
            raise ImageError(f"{label}: not Bayer raw data (LibRaw decodes {shape} samples, "
                             "several colours per pixel and no colour filter mosaic: a film "
                             "scanner's or linear DNG file; export it as TIFF)")
        pattern = raw.raw_pattern
        desc = raw.color_desc.decode("ascii", "replace")
        if pattern is None or np.shape(pattern) != (2, 2):
            shape = "×".join(str(s) for s in np.shape(pattern)) if pattern is not None else "no"
            raise ImageError(f"{label}: not Bayer raw data ({shape} colour filter pattern; "
                             "only 2×2 Bayer mosaics are read)")
        letters = "".join(desc[int(c)] if int(c) < len(desc) else "?" for c in pattern.ravel())
        if sorted(letters) != ["B", "G", "G", "R"]:
            raise ImageError(f"{label}: not Bayer raw data (colour filter pattern {letters}, "
                             "not two green, one red and one blue site)")
        height, width = visible.shape
        if height < 2 or width < 2:
            raise ImageError(f"{label}: raw image of {width}×{height} px is too small")
        black = np.asarray(raw.black_level_per_channel, dtype=np.float64)
        white_nominal = float(raw.white_level)
        cam_white = raw.camera_white_level_per_channel
        curve = raw.tone_curve
        flip = raw.sizes.flip
        exif = _raw_metadata(raw)

        # The white level: LibRaw's, but never above the largest code its decoding curve
        # (e.g. a DNG LinearizationTable) can produce, or saturated sites would not mask.
        white = np.full(4, white_nominal)
        if cam_white is not None:
            cw = np.asarray(cam_white, dtype=np.float64)
            if cw.size == 4 and np.all(cw > black):
                white = cw
        if curve is not None and len(curve) and not np.array_equal(
                curve, np.arange(len(curve), dtype=curve.dtype)):
            cmax = float(np.max(curve))
            if 0 < cmax < white.max() and np.all(cmax > black):
                notes.append(f"{label}: white level {white.max():g} lowered to {cmax:g}, "
                             "the largest code of the file's linearisation curve")
                white = np.minimum(white, cmax)
        if np.any(white <= black):
            raise ImageError(f"{label}: implausible raw levels (black "
                             f"{black.tolist()}, white {white.tolist()})")
        if flip:
            notes.append(f"{label}: raw orientation flag {flip} ignored; geometry is in the "
                         "sensor frame as stored")

        sites = {"R": [], "G": [], "B": []}  # letter -> [(row, col, colour index)]
        for r in range(2):
            for c in range(2):
                idx = int(pattern[r, c])
                sites[desc[idx]].append((r, c, idx))
        hb, wb = height // 2, width // 2

        def site_plane(r: int, c: int, idx: int) -> tuple[np.ndarray, np.ndarray]:
            codes = visible[r:2 * hb:2, c:2 * wb:2]
            sat = codes >= white[idx]
            scale = np.float32(1.0 / (white[idx] - black[idx]))
            lin = (codes.astype(np.float32) - np.float32(black[idx])) * scale
            return lin, ~sat

        planes: dict[str, Plane] = {}
        for ch in wanted:
            letter = ch[0].upper()
            if ch == "green_full":
                planes[ch] = _green_full(visible[:2 * hb, :2 * wb], sites["G"], black, white)
            elif letter == "G":
                (r1, c1, i1), (r2, c2, i2) = sites["G"]
                a1 = visible[r1:2 * hb:2, c1:2 * wb:2]
                a2 = visible[r2:2 * hb:2, c2:2 * wb:2]
                if black[i1] == black[i2] and white[i1] == white[i2]:
                    # the usual case, one float conversion: (a1 + a2 − 2·black) / 2(white − black)
                    g1 = np.add(a1, a2, dtype=np.float32)
                    g1 -= np.float32(2 * black[i1])
                    g1 *= np.float32(0.5 / (white[i1] - black[i1]))
                    valid = np.maximum(a1, a2) < white[i1]
                else:
                    g1, v1 = site_plane(r1, c1, i1)
                    g2, v2 = site_plane(r2, c2, i2)
                    g1 += g2
                    g1 *= np.float32(0.5)
                    valid = v1 & v2
                planes[ch] = Plane(_readonly(g1), _readonly(valid) if not valid.all() else None,
                                   x0_px=(c1 + c2) / 2, y0_px=(r1 + r2) / 2, step_px=2.0)
            else:
                (r, c, i), = sites[letter]
                lin, valid = site_plane(r, c, i)
                planes[ch] = Plane(_readonly(lin),
                                   _readonly(valid) if not valid.all() else None,
                                   x0_px=float(c), y0_px=float(r), step_px=2.0)
        if height % 2 or width % 2:
            notes.append(f"{label}: odd frame {width}×{height} px; the last row/column of "
                         "sites is not used by the 2×2 planes")

    white_level = float(white.min())
    bits = max(1, math.ceil(math.log2(white_level + 1)))
    return {"linear": True, "bits": bits, "code_max": int(white_level), "width_px": width,
            "height_px": height, "planes": planes,
            "black_level": tuple(float(b) for b in black), "white_level": white_level,
            "cfa_pattern": letters, "notes": notes, "_exif": exif,
            "metadata": {"white_level_per_channel": tuple(float(w) for w in white),
                         "white_level_libraw": white_nominal, "color_desc": desc}}


def _green_full(visible: np.ndarray, green_sites, black, white) -> Plane:
    """Green at every site of a Bayer mosaic (bilinear at the red and blue sites).

    In a Bayer layout the four orthogonal neighbours of a red or blue site are green, so
    its green is their mean; a site is invalid where a green site it uses is saturated.
    Borders reflect (the mirrored neighbour of a border site is green too). Computed in
    bands of rows (:data:`_GREEN_FULL_BAND_ROWS`), so that the float temporaries are a
    band's, not the frame's (a 24 MP frame: 60 MB at most beside the plane, not 0.4 GB).
    """
    h, w = visible.shape
    full = np.empty((h, w), dtype=np.float32)
    bad = np.zeros((h, w), dtype=bool)
    cols = _reflected(np.arange(-1, w + 1), w)
    for a in range(0, h, _GREEN_FULL_BAND_ROWS):
        b = min(h, a + _GREEN_FULL_BAND_ROWS)
        rows = _reflected(np.arange(a - 1, b + 1), h)
        # (reflecting by one keeps each index's parity: the band's CFA phase is a − 1's)
        full[a:b], bad[a:b] = _green_full_band(visible[np.ix_(rows, cols)], (a - 1, -1),
                                               green_sites, black, white)
    return Plane(_readonly(full), _readonly(~bad) if bad.any() else None,
                 x0_px=0.0, y0_px=0.0, step_px=1.0)


#: rows of the mosaic per band of :func:`_green_full`
_GREEN_FULL_BAND_ROWS = 256


def _reflected(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices −1 and n mirrored onto 1 and n − 2 (numpy's ``reflect`` padding by one)."""
    idx = np.where(idx < 0, -idx, idx)
    return np.where(idx >= n, 2 * (n - 1) - idx, idx)


def _green_full_band(codes: np.ndarray, origin: tuple[int, int], green_sites, black,
                     white) -> tuple[np.ndarray, np.ndarray]:
    """One band of :func:`_green_full`: ``codes`` are its rows with a one-site border, its
    first row and column at mosaic row and column ``origin`` (for the CFA phase); returns
    the band's green and bad sites."""
    (r1, c1, i1), (r2, c2, i2) = green_sites
    lin = np.zeros(codes.shape, dtype=np.float32)
    sat = np.zeros(codes.shape, dtype=np.float32)
    gmask = np.zeros(codes.shape, dtype=bool)
    for r, c, i in ((r1, c1, i1), (r2, c2, i2)):
        at = np.s_[(r - origin[0]) % 2::2, (c - origin[1]) % 2::2]
        gmask[at] = True
        site = codes[at]
        lin[at] = (site.astype(np.float32) - np.float32(black[i])) * np.float32(
            1.0 / (white[i] - black[i]))
        sat[at] = site >= white[i]

    def neighbour_sum(p):
        return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:]

    inner = gmask[1:-1, 1:-1]
    full = np.where(inner, lin[1:-1, 1:-1], np.float32(0.25) * neighbour_sum(lin))
    bad = np.where(inner, sat[1:-1, 1:-1], neighbour_sum(sat)) > 0
    return full.astype(np.float32, copy=False), bad


def _raw_metadata(raw) -> dict[str, Any]:
    """Exposure and f-number from LibRaw's ``other`` block (0 means unknown)."""
    out: dict[str, Any] = {"exposure_s": None, "f_number": None, "camera_model": None,
                           "orientation": None}
    other = getattr(raw, "other", None)
    if other is not None:
        t = float(getattr(other, "shutter_speed", 0.0) or 0.0)
        a = float(getattr(other, "aperture", 0.0) or 0.0)
        out["exposure_s"] = t if math.isfinite(t) and t > 0 else None
        out["f_number"] = a if math.isfinite(a) and a > 0 else None
    return out


def _raw_exif(data: bytes, label: str) -> dict[str, Any]:
    """Raw metadata: exifread first (TIFF-based raw), LibRaw's values where it has none."""
    out = _exif_from_bytes(data, label)
    if out["exposure_s"] is None or out["f_number"] is None:
        import rawpy

        try:
            with rawpy.imread(io.BytesIO(data)) as raw:
                lr = _raw_metadata(raw)
        except (rawpy.LibRawError, rawpy.NotSupportedError):
            return out
        for k in ("exposure_s", "f_number"):
            if out[k] is None:
                out[k] = lr[k]
    return out


# --------------------------------------------------------------------------- TIFF


def _decode_tiff(data: bytes, label: str, wanted: tuple[str, ...]) -> dict[str, Any]:
    import tifffile

    notes: list[str] = []
    try:
        with tifffile.TiffFile(io.BytesIO(data)) as tif:
            if not tif.pages:
                raise ImageError(f"{label}: TIFF file without images")
            page = tif.pages.first
            if len(tif.pages) > 1:
                notes.append(f"{label}: TIFF of {len(tif.pages)} pages; the first is used")
            if 50706 in page.tags or int(page.photometric) in (32803, 34892):
                raise ImageError(f"{label}: a DNG / raw CFA file under a TIFF name; name it "
                                 ".dng to read it as camera raw")
            photometric = int(page.photometric)
            planar = int(page.planarconfig)
            bits = int(page.bitspersample)
            compression = page.compression
            try:
                arr = page.asarray()
            except (KeyError, ValueError) as exc:
                if "imagecodecs" not in str(exc):
                    raise
                # LZW / PackBits / JPEG TIFFs need imagecodecs in tifffile; OpenCV's
                # libtiff decodes them (BGR order, as for JPEG and PNG)
                arr = _tiff_via_cv2(data, label, photometric, compression)
                planar = 1
    except ImageError:
        raise
    except (tifffile.TiffFileError, ValueError, OSError, KeyError, IndexError,
            EOFError, RuntimeError, TypeError) as exc:
        raise ImageError(f"{label}: corrupt or truncated TIFF ({type(exc).__name__}: "
                         f"{exc})") from None
    if arr.dtype not in (np.uint8, np.uint16):
        raise ImageError(f"{label}: TIFF samples are {arr.dtype}; only 8- and 16-bit "
                         "unsigned integers are read")
    arr = np.asarray(arr)
    # photometric: 0 min-is-white, 1 min-is-black, 2 RGB (tifffile's enum values)
    if arr.ndim == 3 and planar == 2:  # separate planes: (S, H, W)
        arr = np.moveaxis(arr, 0, -1)
    if arr.ndim == 2:
        gray = True
    elif arr.ndim == 3 and arr.shape[2] in (1, 2) and photometric in (0, 1):
        gray, arr = True, arr[..., 0]  # gray (+ alpha)
    elif arr.ndim == 3 and arr.shape[2] in (3, 4) and photometric == 2:
        gray = False
    else:
        raise ImageError(f"{label}: TIFF of shape {arr.shape} and photometric "
                         f"{photometric} is not gray or RGB")
    code_max_dtype = np.iinfo(arr.dtype).max
    if not 1 <= bits <= 16:
        bits = 8 * arr.dtype.itemsize
    code_max = 2 ** bits - 1 if bits <= 8 * arr.dtype.itemsize else code_max_dtype
    if gray and photometric == 0:
        arr = (code_max - arr).astype(arr.dtype)
        notes.append(f"{label}: min-is-white TIFF inverted")
    if not gray and arr.shape[2] == 4:
        notes.append(f"{label}: alpha channel ignored")
    planes = _integer_planes(arr, gray, wanted, bgr=False)
    return {"linear": False, "bits": bits, "code_max": code_max, "width_px": arr.shape[1],
            "height_px": arr.shape[0], "planes": planes, "black_level": None,
            "white_level": None, "cfa_pattern": None, "notes": notes}


def _tiff_via_cv2(data: bytes, label: str, photometric: int, compression) -> np.ndarray:
    import cv2

    if photometric not in (1, 2):
        raise ImageError(f"{label}: {getattr(compression, 'name', compression)}-compressed "
                         f"TIFF with photometric {photometric} cannot be read (only gray "
                         "min-is-black or RGB)")
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None or arr.size == 0:
        raise ImageError(f"{label}: corrupt or truncated TIFF "
                         f"({getattr(compression, 'name', compression)} data not decoded)")
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = arr[..., ::-1]
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[..., [2, 1, 0, 3]]
    return arr


def _integer_planes(arr: np.ndarray, gray: bool, wanted: tuple[str, ...], *,
                    bgr: bool) -> dict[str, Plane]:
    if gray:
        plane = Plane(_readonly(np.ascontiguousarray(arr)), None)
        return dict.fromkeys(wanted, plane)
    order = ({"red": 2, "green": 1, "blue": 0} if bgr else {"red": 0, "green": 1, "blue": 2})
    order["green_full"] = order["green"]  # already at every pixel
    return {ch: Plane(_readonly(np.ascontiguousarray(arr[..., order[ch]])), None)
            for ch in wanted}


# --------------------------------------------------------------------------- JPEG / PNG


def _decode_cv2(data: bytes, label: str, wanted: tuple[str, ...], kind: str) -> dict[str, Any]:
    import cv2

    notes: list[str] = []
    if kind == "jpeg":
        # libjpeg decodes a cut file silently (gray rows at the bottom); the end-of-image
        # marker must follow the last start-of-scan (markers cannot occur in scan data).
        if data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda") or b"\xff\xda" not in data:
            raise ImageError(f"{label}: truncated or corrupt JPEG (no end-of-image marker "
                             "after the last scan)")
    elif data.rfind(b"IEND") < 0:  # (libpng would also fail, but noisily on stderr)
        raise ImageError(f"{label}: truncated or corrupt PNG (no IEND chunk)")
    buf = np.frombuffer(data, dtype=np.uint8)
    arr = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)  # BGR(A) order; EXIF orientation ignored
    if arr is None or arr.size == 0:
        raise ImageError(f"{label}: corrupt {kind.upper()} (the decoder could not read it)")
    if arr.dtype not in (np.uint8, np.uint16):
        raise ImageError(f"{label}: {kind.upper()} samples are {arr.dtype}; only 8- and "
                         "16-bit are read")
    if arr.ndim == 2:
        gray = True
    elif arr.shape[2] == 1:
        gray, arr = True, arr[..., 0]
    elif arr.shape[2] == 2:
        gray, arr = True, arr[..., 0]
        notes.append(f"{label}: alpha channel ignored")
    else:
        gray = False
        if arr.shape[2] == 4:
            notes.append(f"{label}: alpha channel ignored")
    bits = 8 * arr.dtype.itemsize
    planes = _integer_planes(arr, gray, wanted, bgr=True)
    return {"linear": False, "bits": bits, "code_max": 2 ** bits - 1,
            "width_px": arr.shape[1], "height_px": arr.shape[0], "planes": planes,
            "black_level": None, "white_level": None, "cfa_pattern": None, "notes": notes}
