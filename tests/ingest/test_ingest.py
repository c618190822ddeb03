"""Image ingest: raw (DNG) without demosaicing, TIFF / PNG / JPEG codes, EXIF and its
precedence, bad files, equal sizes, and inputs left unchanged."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from measure.errors import ImageError, MeasureError
from measure.ingest.decode import Plane, check_same_size, read_exif, read_image

EXACT = 0.0            # integer codes must come back exactly
FLOAT32_REL = 2e-7     # float32 rounding of (code - black) / (white - black)


# --------------------------------------------------------------------------- helpers


def write_test_dng(path: Path, mosaic: np.ndarray, *, black: int, white: int, cfa: str,
                   exposure_s: float | None = None, f_number: float | None = None,
                   black_pattern: tuple[int, int, int, int] | None = None) -> None:
    """A minimal Bayer DNG (independent of measure.synth): CFA photometric, DNG tags."""
    colours = {"R": 0, "G": 1, "B": 2}
    tags = [
        (254, "I", 1, 0, True),
        (33421, "H", 2, (2, 2), True),
        (33422, "B", 4, bytes(colours[c] for c in cfa), True),
        (50706, "B", 4, (1, 4, 0, 0), True),
        (50707, "B", 4, (1, 1, 0, 0), True),
        (50708, "s", 0, "Test camera", True),
        (50713, "H", 2, (2, 2) if black_pattern else (1, 1), True),
        (50714, "I", 4, black_pattern, True) if black_pattern else (50714, "I", 1, black, True),
        (50717, "I", 1, white, True),
        (50721, "2i", 9, (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1), True),
        (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True),
    ]
    if exposure_s is not None:
        tags.append((33434, "2I", 1, (1, round(1 / exposure_s)), True))
    if f_number is not None:
        tags.append((33437, "2I", 1, (round(f_number * 10), 10), True))
    tifffile.imwrite(path, mosaic, photometric=32803, extratags=tags, metadata=None,
                     software=False)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def jpeg_with_exif(path: Path, img: np.ndarray, *, exposure: tuple[int, int] | None,
                   f_number: tuple[int, int] | None, model: str = "Test EOS") -> None:
    import piexif

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    exif = {"0th": {piexif.ImageIFD.Make: b"Testmaker", piexif.ImageIFD.Model: model.encode()},
            "Exif": {}}
    if exposure is not None:
        exif["Exif"][piexif.ExifIFD.ExposureTime] = exposure
    if f_number is not None:
        exif["Exif"][piexif.ExifIFD.FNumber] = f_number
    out = io.BytesIO()
    piexif.insert(piexif.dump(exif), buf.tobytes(), out)
    path.write_bytes(out.getvalue())


@pytest.fixture(scope="module")
def mosaic():
    """A 16-bit Bayer mosaic with a black level of 512, a white of 4095, a few saturated
    sites and a few at black; shape (H, W) = (24, 34)."""
    rng = np.random.default_rng(7)
    m = rng.integers(512, 4095, size=(24, 34)).astype(np.uint16)
    m[3, 4] = 4095
    m[6, 7] = 4095 + 0  # another saturated site (a green one for RGGB: row 6 col 7 is G)
    m[0, 0] = 400       # below black: kept as a small negative value
    return m


# --------------------------------------------------------------------------- planes


def test_plane_coords_bayer_green():
    p = Plane(np.zeros((2, 3), np.float32), None, 0.5, 0.5, 2.0)
    x, y = p.coords()
    assert x.shape == (2, 3)
    np.testing.assert_array_equal(x[1], [0.5, 2.5, 4.5])
    np.testing.assert_array_equal(y[:, 2], [0.5, 2.5])
    assert p.valid_mask().all()


# --------------------------------------------------------------------------- raw


@pytest.mark.parametrize("cfa", ["RGGB", "BGGR", "GRBG", "GBRG"])
def test_dng_planes_without_demosaicing(tmp_path, mosaic, cfa):
    black, white = 512, 4095
    f = tmp_path / f"{cfa}.dng"
    write_test_dng(f, mosaic, black=black, white=white, cfa=cfa, exposure_s=1 / 125,
                   f_number=5.6)
    before = sha(f)
    im = read_image(f, name="raw/x.dng", channels=("red", "green", "blue"))
    assert sha(f) == before == im.sha256
    assert im.format == "raw" and im.linear and im.cfa_pattern == cfa
    assert (im.width_px, im.height_px) == (34, 24)
    assert im.black_level == (512.0,) * 4 or im.black_level[:3] == (512.0,) * 3
    assert im.white_level == white and im.code_max == white and im.bits == 12
    lin = (mosaic.astype(np.float64) - black) / (white - black)
    sites = {(r, c): cfa[2 * r + c] for r in range(2) for c in range(2)}
    greens = [rc for rc, ch in sites.items() if ch == "G"]
    g = im.planes["green"]
    assert (g.x0_px, g.y0_px, g.step_px) == (0.5, 0.5, 2.0)
    expect_g = 0.5 * sum(lin[r::2, c::2] for r, c in greens)
    np.testing.assert_allclose(g.data, expect_g, rtol=FLOAT32_REL, atol=1e-7)
    sat = mosaic >= white
    expect_valid_g = ~np.logical_or.reduce([sat[r::2, c::2] for r, c in greens])
    np.testing.assert_array_equal(g.valid_mask(), expect_valid_g)
    for name, letter in (("red", "R"), ("blue", "B")):
        (r, c), = [rc for rc, ch in sites.items() if ch == letter]
        p = im.planes[name]
        assert (p.x0_px, p.y0_px, p.step_px) == (float(c), float(r), 2.0)
        np.testing.assert_allclose(p.data, lin[r::2, c::2], rtol=FLOAT32_REL, atol=1e-7)
        np.testing.assert_array_equal(p.valid_mask(), ~sat[r::2, c::2])
    # the sensor position of every plane pixel is the mean of its sites
    x, y = g.coords()
    assert x[2, 3] == 0.5 + 2 * 3 and y[2, 3] == 0.5 + 2 * 2
    assert im.exposure_s == pytest.approx(1 / 125) and im.exposure_source == "exif"
    assert im.f_number == pytest.approx(5.6)
    with pytest.raises(ValueError):
        g.data[0, 0] = 0  # planes are read-only


def test_dng_black_level_per_site(tmp_path, mosaic):
    """BlackLevelRepeatDim 2×2: a black level per CFA site, each green its own."""
    f = tmp_path / "pb.dng"
    blacks = {"R": 500, "G1": 510, "G2": 520, "B": 530}
    tags_black = (500, 510, 520, 530)  # row by row for RGGB: R, G(0,1), G(1,0), B
    write_test_dng(f, mosaic, black=0, white=4095, cfa="RGGB", black_pattern=tags_black)
    im = read_image(f, channels=("red", "green", "blue"))
    m = mosaic.astype(np.float64)

    def lin(r, c, black):
        return (m[r::2, c::2] - black) / (4095 - black)

    np.testing.assert_allclose(im.planes["red"].data, lin(0, 0, blacks["R"]), rtol=FLOAT32_REL,
                               atol=1e-7)
    np.testing.assert_allclose(im.planes["blue"].data, lin(1, 1, blacks["B"]),
                               rtol=FLOAT32_REL, atol=1e-7)
    np.testing.assert_allclose(im.planes["green"].data,
                               0.5 * (lin(0, 1, blacks["G1"]) + lin(1, 0, blacks["G2"])),
                               rtol=FLOAT32_REL, atol=1e-7)
    assert sorted(im.black_level) == [500.0, 510.0, 520.0, 530.0]


def test_dng_only_requested_planes(tmp_path, mosaic):
    f = tmp_path / "g.dng"
    write_test_dng(f, mosaic, black=512, white=4095, cfa="RGGB")
    im = read_image(f)
    assert set(im.planes) == {"green"}
    assert im.exposure_source == "none" and im.exposure_s is None
    with pytest.raises(ImageError, match=r"g\.dng: channel 'red' was not decoded"):
        im.plane("red")


def test_dng_manifest_exposure_wins_with_note(tmp_path, mosaic):
    f = tmp_path / "e.dng"
    write_test_dng(f, mosaic, black=512, white=4095, cfa="RGGB", exposure_s=1 / 16)
    im = read_image(f, name="bracket/e.dng", exposure_s=1 / 15)
    assert im.exposure_s == pytest.approx(1 / 15) and im.exposure_source == "manifest"
    assert im.exif_exposure_s == pytest.approx(1 / 16)
    assert any("bracket/e.dng: manifest exposure_s" in n and "EXIF says" in n for n in im.notes)
    assert read_exif(f)["exposure_s"] == pytest.approx(1 / 16)


def _synth_write_dng():
    from measure.synth import write_dng

    return write_dng


def test_synth_dng_reads_back_exactly(tmp_path):
    write_dng = _synth_write_dng()
    import rawpy

    rng = np.random.default_rng(3)
    m = rng.integers(256, 16000, size=(24, 30)).astype(np.uint16)
    f = tmp_path / "synth.dng"
    write_dng(f, m, black_level=256, white_level=16383, exposure_s=0.125, f_number=8.0,
              cfa="RGGB")
    with rawpy.imread(str(f)) as raw:
        np.testing.assert_array_equal(raw.raw_image_visible, m)
    im = read_image(f, channels=("red", "green", "blue"))
    lin = (m.astype(np.float64) - 256) / (16383 - 256)
    np.testing.assert_allclose(im.planes["red"].data, lin[0::2, 0::2], rtol=FLOAT32_REL,
                               atol=1e-7)
    np.testing.assert_allclose(im.planes["green"].data, 0.5 * (lin[0::2, 1::2] + lin[1::2, 0::2]),
                               rtol=FLOAT32_REL, atol=1e-7)
    # back to the exact codes through the black/white levels ingest reports
    codes = im.planes["blue"].data.astype(np.float64) * (im.white_level - 256) + 256
    np.testing.assert_array_equal(np.rint(codes), m[1::2, 1::2])
    assert im.exposure_s == pytest.approx(0.125) and im.exposure_source == "exif"
    assert im.f_number == pytest.approx(8.0)
    assert read_exif(f)["exposure_s"] == pytest.approx(0.125)


def test_dng_odd_size(tmp_path):
    """An odd frame: planes cover the whole 2×2 blocks; size is the full frame."""
    m = np.random.default_rng(4).integers(0, 4000, size=(25, 35)).astype(np.uint16)
    f = tmp_path / "odd.dng"
    write_test_dng(f, m, black=0, white=4095, cfa="GBRG")
    im = read_image(f, channels=("green", "red"))
    assert (im.width_px, im.height_px) == (35, 25)
    assert im.planes["green"].shape == (12, 17)
    np.testing.assert_allclose(im.planes["red"].data, m[1:24:2, 0:34:2] / 4095,
                               rtol=FLOAT32_REL, atol=1e-7)
    assert (im.planes["red"].x0_px, im.planes["red"].y0_px) == (0.0, 1.0)
    assert any("odd frame 35×25 px" in n for n in im.notes)


# --------------------------------------------------------------------------- TIFF


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("layout", ["gray", "rgb", "rgba", "planar"])
def test_tiff_reads_codes(tmp_path, dtype, layout):
    rng = np.random.default_rng(11)
    top = np.iinfo(dtype).max
    rgb = rng.integers(0, top + 1, size=(9, 13, 3)).astype(dtype)
    f = tmp_path / "t.tif"
    if layout == "gray":
        tifffile.imwrite(f, rgb[..., 1], photometric="minisblack")
    elif layout == "rgb":
        tifffile.imwrite(f, rgb, photometric="rgb")
    elif layout == "rgba":
        alpha = np.full((*rgb.shape[:2], 1), top, dtype)
        tifffile.imwrite(f, np.concatenate([rgb, alpha], axis=2), photometric="rgb",
                         extrasamples=["unassalpha"])
    else:
        tifffile.imwrite(f, np.moveaxis(rgb, -1, 0), photometric="rgb", planarconfig="separate")
    im = read_image(f, channels=("red", "green", "blue"))
    assert im.format == "tiff" and not im.linear
    assert im.bits == 8 * np.dtype(dtype).itemsize and im.code_max == top
    assert (im.width_px, im.height_px) == (13, 9)
    for i, ch in enumerate(("red", "green", "blue")):
        p = im.planes[ch]
        assert p.data.dtype == dtype and (p.x0_px, p.y0_px, p.step_px) == (0.0, 0.0, 1.0)
        expect = rgb[..., 1] if layout == "gray" else rgb[..., i]
        np.testing.assert_allclose(p.data, expect, rtol=0, atol=EXACT)
    if layout == "gray":
        assert im.planes["red"] is im.planes["green"]


@pytest.mark.parametrize("channels", [3, 1])
def test_tiff_lzw_compressed(tmp_path, channels):
    """LZW TIFFs (OpenCV writes them; tifffile alone would need imagecodecs)."""
    rng = np.random.default_rng(12)
    shape = (10, 14, 3) if channels == 3 else (10, 14)
    rgb = rng.integers(0, 65536, size=shape).astype(np.uint16)
    f = tmp_path / "lzw.tif"
    cv2.imwrite(str(f), rgb[..., ::-1] if channels == 3 else rgb)  # cv2 writes BGR
    with tifffile.TiffFile(f) as tif:
        assert tif.pages[0].compression == 5  # LZW
    im = read_image(f, channels=("red", "green", "blue"))
    assert im.format == "tiff" and im.bits == 16
    for i, ch in enumerate(("red", "green", "blue")):
        expect = rgb[..., i] if channels == 3 else rgb
        np.testing.assert_array_equal(im.planes[ch].data, expect)


# --------------------------------------------------------------------------- PNG / JPEG


def test_png_rgb_order_and_16bit(tmp_path):
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 65536, size=(6, 8, 3), dtype=np.uint16)
    f = tmp_path / "c.png"
    cv2.imwrite(str(f), rgb[..., ::-1])  # cv2 writes BGR
    im = read_image(f, channels=("red", "blue"))
    assert im.format == "png" and im.bits == 16 and set(im.planes) == {"red", "blue"}
    np.testing.assert_array_equal(im.planes["red"].data, rgb[..., 0])
    np.testing.assert_array_equal(im.planes["blue"].data, rgb[..., 2])


def test_png_gray_8bit(tmp_path):
    codes = np.arange(7 * 9, dtype=np.uint8).reshape(7, 9)
    f = tmp_path / "g.png"
    cv2.imwrite(str(f), codes)
    im = read_image(f, channels=("green", "red"))
    assert im.bits == 8 and im.code_max == 255
    np.testing.assert_array_equal(im.planes["green"].data, codes)
    assert im.planes["red"] is im.planes["green"]
    assert im.exposure_source == "none"


def test_jpeg_exif_exposure_and_precedence(tmp_path):
    img = np.zeros((16, 24, 3), np.uint8)
    img[:, :, 2] = 200  # red in BGR
    img[:, :, 1] = 100
    f = tmp_path / "b03.jpg"
    jpeg_with_exif(f, img, exposure=(1, 125), f_number=(56, 10))
    exif = read_exif(f)
    assert exif["exposure_s"] == pytest.approx(1 / 125) and exif["f_number"] == pytest.approx(5.6)
    assert exif["camera_model"] == "Testmaker Test EOS"
    im = read_image(f, name="bracket/b03.jpg", channels=("red", "green"))
    assert im.format == "jpeg" and im.bits == 8
    assert im.exposure_s == pytest.approx(1 / 125) and im.exposure_source == "exif"
    assert abs(float(np.median(im.planes["red"].data)) - 200) <= 2   # JPEG rounding
    assert abs(float(np.median(im.planes["green"].data)) - 100) <= 2
    # the manifest wins; within 5 % no note, beyond 5 % a note
    near = read_image(f, exposure_s=1 / 128)
    assert near.exposure_source == "manifest" and near.exposure_s == 1 / 128
    assert not any("EXIF says" in n for n in near.notes)
    far = read_image(f, name="bracket/b03.jpg", exposure_s=1 / 60)
    assert far.exposure_s == 1 / 60
    assert any(n.startswith("bracket/b03.jpg: manifest exposure_s") for n in far.notes)
    assert im.f_number == pytest.approx(5.6) and im.f_number_source == "exif"
    lens = read_image(f, name="bracket/b03.jpg", f_number=8.0)
    assert lens.f_number == 8.0 and lens.f_number_source == "manifest"
    assert lens.exif_f_number == pytest.approx(5.6)
    assert any("manifest f_number 8 used; EXIF says f/5.6" in n for n in lens.notes)
    assert not any("f_number" in n for n in read_image(f, f_number=5.6).notes)


def test_jpeg_progressive_and_trailer_png_trailer(tmp_path):
    rng = np.random.default_rng(8)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    _ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    f = tmp_path / "p.jpg"
    f.write_bytes(buf.tobytes() + b"TRAILER-after-EOI" * 10)
    im = read_image(f, channels=("red", "green", "blue"))
    assert (im.width_px, im.height_px) == (50, 40)
    _ok, buf = cv2.imencode(".png", img)
    f = tmp_path / "p.png"
    f.write_bytes(buf.tobytes() + b"\0" * 100)
    np.testing.assert_array_equal(read_image(f).planes["green"].data, img[..., 1])


def test_jpeg_without_exif(tmp_path):
    f = tmp_path / "plain.jpg"
    _ok, buf = cv2.imencode(".jpg", np.full((8, 8), 128, np.uint8))
    f.write_bytes(buf.tobytes())
    im = read_image(f, exposure_s=0.5)
    assert im.exposure_s == 0.5 and im.exposure_source == "manifest"
    assert read_exif(f) == {"exposure_s": None, "f_number": None, "camera_model": None,
                            "orientation": None}


# --------------------------------------------------------------------------- bad files


def _jpeg_bytes():
    rng = np.random.default_rng(2)
    _ok, buf = cv2.imencode(".jpg", rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    return buf.tobytes()


def _png_bytes():
    _ok, buf = cv2.imencode(".png", np.zeros((32, 32), np.uint8))
    return buf.tobytes()


def _tiff_bytes():
    out = io.BytesIO()
    tifffile.imwrite(out, np.zeros((64, 64), np.uint16))
    return out.getvalue()


def _dng_bytes(tmp_path):
    f = tmp_path / "src.dng"
    m = np.random.default_rng(1).integers(0, 4000, (64, 64)).astype(np.uint16)
    write_test_dng(f, m, black=0, white=4095, cfa="RGGB")
    return f.read_bytes()


BAD_IMAGES = [
    ("empty", "e.jpg", lambda d: b"", r"e\.jpg: empty file"),
    ("text-as-jpg", "w00.jpg", lambda d: b"hello, I am text\n", r"w00\.jpg: not an image"),
    ("text-as-nef", "x.nef", lambda d: b"hello, I am text\n" * 20,
     r"x\.nef: (not a raw file LibRaw can read|corrupt)"),
    ("truncated-jpeg", "t.jpg", lambda d: _jpeg_bytes()[: len(_jpeg_bytes()) // 2],
     r"t\.jpg: truncated or corrupt JPEG"),
    ("corrupt-jpeg", "c.jpg", lambda d: _jpeg_bytes()[:4] + b"\x00" * 600 + b"\xff\xda\xff\xd9",
     r"c\.jpg: corrupt JPEG"),
    ("truncated-png", "t.png", lambda d: _png_bytes()[:-20], r"t\.png: truncated or corrupt PNG"),
    ("truncated-tiff", "t.tif", lambda d: _tiff_bytes()[:200],
     r"t\.tif: corrupt or truncated TIFF"),
    ("truncated-dng", "t.dng", lambda d: _dng_bytes(d)[:3000],
     r"t\.dng: (corrupt or truncated raw|not a raw file)"),
    ("float-tiff", "f.tif",
     lambda d: (lambda b: (tifffile.imwrite(b, np.zeros((4, 4), np.float32)), b.getvalue())[1])(
         io.BytesIO()),
     r"f\.tif: TIFF samples are float32"),
]


@pytest.mark.parametrize(("fname", "content", "pattern"), [c[1:] for c in BAD_IMAGES],
                         ids=[c[0] for c in BAD_IMAGES])
def test_bad_image(tmp_path, fname, content, pattern):
    f = tmp_path / fname
    f.write_bytes(content(tmp_path))
    with pytest.raises(MeasureError, match=pattern) as info:
        read_image(f)
    assert isinstance(info.value, ImageError) and "\n" not in str(info.value)


def test_dng_named_tif_is_refused(tmp_path, mosaic):
    f = tmp_path / "raw.tif"
    write_test_dng(f, mosaic, black=0, white=4095, cfa="RGGB")
    with pytest.raises(ImageError, match=r"raw\.tif: a DNG / raw CFA file under a TIFF name"):
        read_image(f)


def test_missing_file_and_bad_channel(tmp_path):
    with pytest.raises(ImageError, match=r"mapping/m00\.jpg: file not found"):
        read_image(tmp_path / "m00.jpg", name="mapping/m00.jpg")
    f = tmp_path / "g.png"
    f.write_bytes(_png_bytes())
    with pytest.raises(ImageError, match=r"g\.png: channels must be some of red, green, blue"):
        read_image(f, channels=("luma",))
    with pytest.raises(ImageError, match=r"g\.png: exposure_s must be a number > 0"):
        read_image(f, exposure_s=-1.0)


def test_check_same_size_names_odd_file(tmp_path):
    ims = []
    for i, shape in enumerate([(4, 6), (4, 6), (5, 6)]):
        f = tmp_path / f"m{i}.png"
        cv2.imwrite(str(f), np.zeros(shape, np.uint8))
        ims.append(read_image(f, name=f"mapping/m{i}.png"))
    with pytest.raises(MeasureError, match=r"^mapping/m2\.png: 6×5 px, but the session's "
                                           r"images are 6×4 px \(like mapping/m0\.png\)$"):
        check_same_size(ims)
    assert check_same_size(ims[:2]) == (6, 4)
    with pytest.raises(ImageError):
        check_same_size([])


def test_inputs_unchanged(tmp_path, mosaic):
    files = []
    f = tmp_path / "a.dng"
    write_test_dng(f, mosaic, black=512, white=4095, cfa="GRBG", exposure_s=0.5)
    files.append(f)
    f = tmp_path / "b.tif"
    tifffile.imwrite(f, np.zeros((5, 5, 3), np.uint16), photometric="rgb")
    files.append(f)
    f = tmp_path / "c.jpg"
    f.write_bytes(_jpeg_bytes())
    files.append(f)
    before = {p: (sha(p), p.stat().st_mtime_ns, p.stat().st_size) for p in files}
    for p in files:
        im = read_image(p, channels=("red", "green", "blue"))
        assert im.sha256 == before[p][0]
        read_exif(p)
    assert {p: (sha(p), p.stat().st_mtime_ns, p.stat().st_size) for p in files} == before


# --------------------------------------------------------------------------- a rendered session


SAMPLE_DATA = Path(__file__).resolve().parents[2] / "sample_data"


@pytest.mark.parametrize("session", ["nikon-8mm-f5.6", "paper/nikon-6mm-f5.6"])
def test_sample_session_ingests(session):
    """The committed sample sessions (JPEG; film-scan TIFF) decode, one size, EXIF agreeing."""
    from measure.session import load_session

    folder = SAMPLE_DATA / session
    assert (folder / "session.toml").is_file(), f"committed sample session {session} missing"
    s = load_session(folder)
    ims = [read_image(sh.path, name=sh.file, exposure_s=sh.exposure_s, f_number=s.f_number)
           for sh in s.shots]
    w, h = check_same_size(ims)
    assert w > 0 and h > 0
    assert all(im.notes == () and im.exposure_source == "manifest" for im in ims)
    assert all(im.sha256 == sha(sh.path) for sh, im in zip(s.shots, ims, strict=True))


@pytest.fixture(scope="module")
def synth_sessions(tmp_path_factory):
    """Two tiny sessions written by the renderer (DNG and JPEG capture), rendered once
    (slow: rendering costs more than the ingest it checks; the committed samples are fast)."""
    from measure import synth

    root = tmp_path_factory.mktemp("synth")
    out = {}
    for capture in ("dng", "jpeg"):
        cam = synth.Camera(width_px=240, height_px=160, pixel_pitch_mm=0.0983, capture=capture,
                           supersample=1)
        out[capture] = synth.make_session(root / capture, lens=synth.Lens(), camera=cam,
                                          scene=synth.Scene(), bracket=False,
                                          illumination_pans_deg=(-20.0, 20.0), seed=1).parent
    return out


@pytest.mark.slow
@pytest.mark.parametrize("capture", ["dng", "jpeg"])
def test_rendered_session_loads_and_ingests(synth_sessions, capture):
    from measure.session import load_session

    folder = synth_sessions[capture]
    before = {p: sha(p) for p in folder.rglob("*") if p.is_file()}
    s = load_session(folder)
    assert s.notes == ()
    ims = [read_image(sh.path, name=sh.file, channels=("green",), exposure_s=sh.exposure_s)
           for sh in s.shots]
    assert check_same_size(ims) == (240, 160)
    for sh, im in zip(s.shots, ims, strict=True):
        assert im.sha256 == before[sh.path]
        assert im.exposure_source == "manifest" and im.notes == ()  # EXIF agrees within 5 %
        assert im.format == ("raw" if capture == "dng" else "jpeg")
        assert im.linear == (capture == "dng")
        g = im.planes["green"]
        assert g.step_px == (2.0 if capture == "dng" else 1.0)
    assert {p: sha(p) for p in folder.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("cfa", ["RGGB", "GRBG"])
def test_green_full_of_a_raw_frame(tmp_path, cfa):
    """Every site's green: the green sites exact, the others their 4 neighbours' mean."""
    from measure import synth
    from measure.ingest.decode import read_image

    mosaic = np.random.default_rng(0).integers(1000, 3000, size=(64, 96)).astype(np.uint16)
    g = np.array([[cfa[2 * (r % 2) + (c % 2)] == "G" for c in range(96)] for r in range(64)])
    sat_c = 4 if g[3, 4] else 5
    mosaic[3, sat_c] = 4095  # one saturated green site
    p = tmp_path / f"f-{cfa}.dng"
    synth.write_dng(p, mosaic, black_level=64, white_level=4095, exposure_s=0.01,
                    f_number=5.6, cfa=cfa)
    im = read_image(p, channels=("green", "green_full"))
    half, full = im.planes["green"], im.planes["green_full"]
    assert full.data.shape == (64, 96) and full.step_px == 1.0 and half.step_px == 2.0
    lin = (mosaic.astype(np.float64) - 64) / (4095 - 64)
    assert np.allclose(full.data[g], lin[g], atol=1e-6)
    r, c = 6, 7 if not g[6, 7] else 8   # an interior red or blue site
    assert not g[r, c]
    want = (lin[r - 1, c] + lin[r + 1, c] + lin[r, c - 1] + lin[r, c + 1]) / 4
    assert full.data[r, c] == pytest.approx(want, abs=1e-6)
    # the 2×2 green plane is the mean of each block's two green sites
    (r1, c1), (r2, c2) = [(a, b) for a in range(2) for b in range(2) if g[a, b]]
    blocks = 0.5 * (full.data[r1::2, c1::2] + full.data[r2::2, c2::2])
    ok = half.valid_mask()
    np.testing.assert_allclose(blocks[ok], half.data[ok], atol=1e-6)
    # the saturated site and the sites that interpolate from it are invalid
    vf = full.valid_mask()
    assert not vf[3, sat_c] and not vf[2, sat_c] and not vf[3, sat_c + 1]
    assert vf.sum() == vf.size - 5  # the site and its four neighbours
