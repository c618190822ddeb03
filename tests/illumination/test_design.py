"""The wall map's closing of the seen cells (OpenCV) is SciPy's binary closing."""

import numpy as np
import pytest

from measure.illumination.design import _closed


@pytest.mark.parametrize("seed", range(4))
def test_closing_is_scipys(seed):
    ndimage = pytest.importorskip("scipy.ndimage")
    rng = np.random.default_rng(seed)
    for _ in range(50):
        h, w = rng.integers(3, 50, 2)
        mask = rng.random((h, w)) < rng.uniform(0.05, 0.9)
        assert np.array_equal(_closed(mask, iterations=2),
                              ndimage.binary_closing(mask, iterations=2))
