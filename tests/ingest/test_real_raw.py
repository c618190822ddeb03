"""Raw ingest on files real cameras wrote (../shared/real/raw; skipped where absent)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from measure.errors import ImageError
from measure.ingest.decode import read_exif, read_image

pytestmark = pytest.mark.real


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _check_plausible(im, raw_path):
    import rawpy

    black = np.asarray(im.black_level)
    print(f"{im.file}: {im.width_px}×{im.height_px} px, CFA {im.cfa_pattern}, black "
          f"{black.tolist()}, white {im.white_level:g} ({im.bits} bits), notes {im.notes}")
    assert np.all(black >= 0) and np.all(black < 0.25 * im.white_level)
    assert 255 <= im.white_level <= 65535
    with rawpy.imread(str(raw_path)) as raw:
        # the CFA layout used agrees with LibRaw's colour of every visible site
        colours = raw.raw_colors_visible[:2, :2]
        desc = raw.color_desc.decode()
        assert "".join(desc[c] for c in colours.ravel()) == im.cfa_pattern
        codes = raw.raw_image_visible
        assert codes.max() <= im.white_level  # nothing above the white level used
    for name, p in im.planes.items():
        assert p.data.dtype == np.float32 and p.step_px == 2.0
        assert p.data.shape == (im.height_px // 2, im.width_px // 2)
        med = float(np.median(p.data[p.valid_mask()]))
        assert 0.0 < med < 1.0, name
        assert float(p.data.max()) <= 1.0 + 1e-6


def _check_exact(im, raw_path):
    """Every plane equals LibRaw's own sites, black-subtracted and scaled, where valid:
    red and blue their one site per 2×2 block, green the mean of its two."""
    import rawpy

    with rawpy.imread(str(raw_path)) as raw:
        codes = raw.raw_image_visible.astype(np.float64)
        colours = raw.raw_colors_visible
        desc = raw.color_desc.decode()
        black = np.asarray(raw.black_level_per_channel, np.float64)[colours]
    lin = (codes - black) / (im.white_level - black)
    h2, w2 = im.height_px // 2, im.width_px // 2
    sites = lin[:2 * h2, :2 * w2].reshape(h2, 2, w2, 2).transpose(0, 2, 1, 3).reshape(h2, w2, 4)
    letters = [desc[c] for c in colours[:2, :2].ravel()]
    for name, letter in (("red", "R"), ("green", "G"), ("blue", "B")):
        if name not in im.planes:
            continue
        idx = [i for i, c in enumerate(letters) if c == letter]
        want = sites[..., idx].mean(axis=-1)
        plane = im.planes[name]
        ok = plane.valid_mask()
        assert ok.mean() > 0.5, name
        np.testing.assert_allclose(plane.data[ok], want[ok], rtol=0, atol=1e-6, err_msg=name)


def test_blackmagic_dng(real_dir):
    f = real_dir / "raw" / "Blackmagic.dng"
    before = _sha(f)
    im = read_image(f, channels=("red", "green", "blue"))
    assert _sha(f) == before == im.sha256
    assert (im.width_px, im.height_px) == (4128, 2176)
    assert im.black_level == (512.0,) * 4  # the README's black level
    # WhiteLevel says 65535, but the file's linearisation table tops out at 65472:
    # saturated sites sit at 65472 and must be masked
    assert im.white_level == 65472
    _check_plausible(im, f)
    _check_exact(im, f)
    assert im.exposure_source == "none"  # the README: no exposure EXIF


def test_kodak_kdc(real_dir):
    f = real_dir / "raw" / "RAW_KODAK_DC50.KDC"
    before = _sha(f)
    im = read_image(f, channels=("red", "green", "blue"))
    assert _sha(f) == before
    assert (im.width_px, im.height_px) == (768, 512)
    _check_plausible(im, f)
    _check_exact(im, f)
    exif = read_exif(f)
    print(f"{f.name}: EXIF {exif}")
    assert exif["exposure_s"] == pytest.approx(87 / 20000)
    assert exif["f_number"] == pytest.approx(6.2)
    assert im.exposure_source == "exif"


def test_nikon_scanner_nef_is_not_bayer(real_dir):
    f = real_dir / "raw" / "Nikon_uncompressed.nef"
    before = _sha(f)
    with pytest.raises(ImageError, match=r"^Nikon_uncompressed\.nef: not Bayer raw data \("):
        read_image(f)
    assert _sha(f) == before


@pytest.mark.parametrize(("folder", "expected_s"), [
    ("canon-s3-exif", {"img_0.033.jpg": 1 / 30, "img_0.25.jpg": 1 / 4, "img_2.5.jpg": 2.5,
                       "img_15.jpg": 15.0}),
    ("canon-5d2-exif", {"IMG_2600.jpg": 1 / 8, "IMG_2601.jpg": 1.0, "IMG_2602.jpg": 8.0}),
])
def test_real_jpeg_exif_exposure(real_dir, folder, expected_s):
    """Exposure times from real cameras' EXIF (the README's values)."""
    for name, t in expected_s.items():
        exif = read_exif(real_dir / "brackets" / folder / name)
        assert exif["exposure_s"] == pytest.approx(t, rel=0.02), name
        assert exif["camera_model"] and "Canon" in exif["camera_model"]
    name, t = next(iter(expected_s.items()))  # one full decode per camera
    im = read_image(real_dir / "brackets" / folder / name)
    assert im.exposure_source == "exif" and im.exposure_s == pytest.approx(t, rel=0.02)
    assert im.format == "jpeg" and im.bits == 8
