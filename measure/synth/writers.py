"""The file writers: a minimal Bayer DNG, an EXIF JPEG, a 16-bit TIFF (each written
atomically, with ExposureTime and FNumber where the format holds them).
"""

from __future__ import annotations

import io

import numpy as np

from measure.synth.common import SynthError

__all__ = ["write_dng", "write_jpeg", "write_tiff16"]


def _rational(x: float, max_den: int = 1_000_000) -> tuple[int, int]:
    from fractions import Fraction

    fr = Fraction(float(x)).limit_denominator(max_den)
    if fr.numerator != 1 and fr < 1:
        inv = Fraction(1, 1) / fr
        if abs(float(inv) - round(float(inv))) < 1e-9:
            return 1, round(float(inv))
    return fr.numerator, fr.denominator


def write_dng(path, mosaic: np.ndarray, *, black_level: int, white_level: int,
              exposure_s: float, f_number: float, cfa: str = "RGGB",
              model: str = "Synthetic") -> None:
    """Write a Bayer mosaic as a minimal DNG (tifffile) that LibRaw/rawpy reads back exactly.

    Tags: NewSubfileType 0, PhotometricInterpretation 32803 (CFA), CFARepeatPatternDim (2, 2),
    CFAPattern, DNGVersion 1.4, BlackLevel, WhiteLevel, ColorMatrix1, AsShotNeutral,
    UniqueCameraModel ("Synthetic <model>": LibRaw would otherwise apply its own table for
    a camera it knows, e.g. a white level of 3827 for "Nikon D1"), and ExposureTime /
    FNumber in IFD0 (TIFF/EP; exifread shows them as "Image ExposureTime" / "Image FNumber").

    Parameters
    ----------
    path : path-like
    mosaic : ndarray (H, W) uint16
        Raw codes including the black level.
    """
    import tifffile

    m = np.ascontiguousarray(mosaic)
    if m.ndim != 2 or m.dtype != np.uint16:
        raise SynthError(f"{path}: mosaic must be a 2-D uint16 array")
    colours = {"R": 0, "G": 1, "B": 2}
    if len(cfa) != 4 or any(c not in colours for c in cfa):
        raise SynthError(f"{path}: cfa must be four of R, G, B (got {cfa!r})")
    pattern = bytes(colours[c] for c in cfa)
    # LibRaw applies its own tables to models it knows ("Nikon D1": white 3827): say synthetic
    unique = model if model.lower().startswith("synthetic") else f"Synthetic {model}"
    et = _rational(exposure_s)
    fn = _rational(f_number, 100)
    cm = [(1, 1), (0, 1), (0, 1), (0, 1), (1, 1), (0, 1), (0, 1), (0, 1), (1, 1)]
    srational_flat = [v for pair in cm for v in pair]
    extratags = [
        (254, "I", 1, 0, True),                      # NewSubfileType: main image
        (33421, "H", 2, (2, 2), True),               # CFARepeatPatternDim
        (33422, "B", 4, pattern, True),              # CFAPattern
        (33434, "2I", 1, et, True),                  # ExposureTime
        (33437, "2I", 1, fn, True),                  # FNumber
        (50706, "B", 4, (1, 4, 0, 0), True),         # DNGVersion
        (50707, "B", 4, (1, 1, 0, 0), True),         # DNGBackwardVersion
        (50708, "s", 0, unique, True),               # UniqueCameraModel
        (50713, "H", 2, (1, 1), True),               # BlackLevelRepeatDim
        (50714, "I", 1, int(black_level), True),     # BlackLevel
        (50717, "I", 1, int(white_level), True),     # WhiteLevel
        (50721, "2i", 9, srational_flat, True),      # ColorMatrix1 (identity)
        (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True),  # AsShotNeutral
        (50778, "H", 1, 21, True),                   # CalibrationIlluminant1: D65
    ]
    buf = io.BytesIO()
    tifffile.imwrite(buf, m, photometric=32803, compression=None, planarconfig=None,
                     extratags=extratags, software="measure.synth", metadata=None)
    from measure.results import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())


def write_jpeg(path, rgb: np.ndarray, *, exposure_s: float, f_number: float,
               quality: int = 95, model: str = "Synthetic") -> None:
    """Write an 8-bit RGB (or gray) JPEG with EXIF ExposureTime / FNumber (piexif)."""
    import piexif
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(rgb))
    exif = piexif.dump({
        "0th": {piexif.ImageIFD.Model: model.encode(), piexif.ImageIFD.Software: b"measure.synth"},
        "Exif": {piexif.ExifIFD.ExposureTime: _rational(exposure_s),
                 piexif.ExifIFD.FNumber: _rational(f_number, 100)},
    })
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=int(quality), exif=exif, subsampling=0)
    from measure.results import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())


def write_tiff16(path, data: np.ndarray, *, exposure_s: float | None = None,
                 f_number: float | None = None) -> None:
    """Write a 16-bit RGB or gray TIFF (deflate); ExposureTime / FNumber in IFD0 if given."""
    import tifffile

    extratags = []
    if exposure_s is not None:
        extratags.append((33434, "2I", 1, _rational(exposure_s), True))
    if f_number is not None:
        extratags.append((33437, "2I", 1, _rational(f_number, 100), True))
    d = np.ascontiguousarray(data, dtype=np.uint16)
    buf = io.BytesIO()
    tifffile.imwrite(buf, d, photometric="rgb" if d.ndim == 3 else "minisblack",
                     compression="zlib", predictor=True, extratags=extratags, metadata=None,
                     software="measure.synth")
    from measure.results import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())
