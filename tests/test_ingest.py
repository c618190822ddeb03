"""Image ingest: TIFF / PNG / JPEG / raw reads, EXIF, bad files (tests expanded below)."""

from __future__ import annotations

import numpy as np
import pytest

from measure.errors import ImageError, MeasureError
from measure.ingest import Plane, check_same_size, read_image


def test_plane_coords_bayer_green():
    p = Plane(np.zeros((2, 3), np.float32), None, 0.5, 0.5, 2.0)
    x, y = p.coords()
    assert x.shape == (2, 3)
    np.testing.assert_array_equal(x[1], [0.5, 2.5, 4.5])
    np.testing.assert_array_equal(y[:, 2], [0.5, 2.5])


def test_png_gray_16bit(tmp_path):
    import cv2

    rng = np.random.default_rng(1)
    codes = rng.integers(0, 65536, size=(7, 9), dtype=np.uint16)
    f = tmp_path / "g.png"
    cv2.imwrite(str(f), codes)
    im = read_image(f, channels=("green", "red"))
    assert im.format == "png" and im.bits == 16 and im.code_max == 65535
    np.testing.assert_array_equal(im.planes["green"].data, codes)
    assert im.planes["red"] is im.planes["green"]
    assert (im.width_px, im.height_px) == (9, 7)


def test_text_file_named_jpg(tmp_path):
    f = tmp_path / "w00.jpg"
    f.write_text("not an image\n")
    with pytest.raises(ImageError, match=r"w00\.jpg: not an image"):
        read_image(f)


def test_check_same_size_names_odd_file(tmp_path):
    import cv2

    names = []
    for i, shape in enumerate([(4, 6), (4, 6), (5, 6)]):
        f = tmp_path / f"m{i}.png"
        cv2.imwrite(str(f), np.zeros(shape, np.uint8))
        names.append(read_image(f))
    with pytest.raises(MeasureError, match=r"m2\.png: 6×5 px"):
        check_same_size(names)
    assert check_same_size(names[:2]) == (6, 4)
