"""The response stage's own numerical kernels against the library routines they replace."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from measure.response import align


def _pair(shape, shift, seed=0):
    rng = np.random.default_rng(seed)
    h, w = shape
    base = cv2.GaussianBlur(rng.random((h + 20, w + 20)).astype(np.float32), (0, 0), 1.5)
    a = np.ascontiguousarray(base[10:10 + h, 10:10 + w])
    b = np.ascontiguousarray(base[10 - shift[1]:10 - shift[1] + h,
                                  10 - shift[0]:10 - shift[0] + w])
    return a, b


@pytest.mark.parametrize("shape", [(240, 320), (243, 375), (225, 250), (250, 251)])
@pytest.mark.parametrize("shift", [(3, -3), (0, 0), (-7, 2)])
def test_phase_correlation_is_cv2_phase_correlate(shape, shift):
    a, b = _pair(shape, shift)
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (rx, ry), r_resp = cv2.phaseCorrelate(a, b, win)
    (gx, gy), g_resp = align._phase_correlation(align._spectrum(a, win), align._spectrum(b, win))
    assert abs(gx - rx) < 1e-6 and abs(gy - ry) < 1e-6  # the spectra are OpenCV's own
    assert abs(g_resp - r_resp) < 1e-6


def test_phase_correlation_pads_as_cv2_does():
    a, b = _pair((203, 311), (2, 1), seed=3)   # 203 and 311 are no DFT sizes: zero-padded
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (rx, ry), r_resp = cv2.phaseCorrelate(a, b, win)
    (gx, gy), g_resp = align._phase_correlation(align._spectrum(a, win), align._spectrum(b, win))
    assert abs(gx - rx) < 1e-6 and abs(gy - ry) < 1e-6 and abs(g_resp - r_resp) < 1e-6


def test_texture_log_table_is_cv2_log():
    rng = np.random.default_rng(2)
    for dtype, zmax in ((np.uint8, 255), (np.uint16, 65535), (np.uint16, 4095)):
        z = rng.integers(0, zmax + 1, size=(97, 131)).astype(dtype)
        want = cv2.log(z.astype(np.float32) * (1.0 / zmax) + 1.0 / 256.0)
        np.testing.assert_array_equal(align._log_table(zmax, dtype)[z], want)


def test_binned_median_is_np_median_per_bin():
    from measure.response.solve import _binned_median

    rng = np.random.default_rng(4)
    r = np.round(rng.normal(size=5000), 2)          # ties, as residuals of 8-bit codes have
    bi = rng.integers(0, 64, size=r.size)
    bi[bi == 7] = 8                                  # an empty bin
    cnt = np.bincount(bi, minlength=64)
    got = _binned_median(r, bi, cnt)
    want = [np.median(r[bi == k]) if cnt[k] else np.nan for k in range(64)]
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("P", [2, 5, 8, 9, 16, 17])
def test_frame_counts_from_packed_bits(P):
    from measure.response.samples import _first_last, n_valid

    rng = np.random.default_rng(P)
    valid = rng.random((3000, P)) < 0.4
    valid[:5] = False                               # rows with no valid frame
    frame = np.arange(P)
    first, last = _first_last(valid)
    np.testing.assert_array_equal(first, np.where(valid, frame, P).min(axis=1))
    np.testing.assert_array_equal(last, np.where(valid, frame, -1).max(axis=1))
    np.testing.assert_array_equal(n_valid(valid), valid.sum(axis=1))


@pytest.mark.parametrize("n", [999, 1000, 2])
def test_table_median_is_np_median(n):
    from measure.response.debevec1997 import _table_median

    rng = np.random.default_rng(n)
    table = rng.exponential(size=40)
    inv = rng.integers(0, 40, size=n)
    values = table[inv]
    cut = np.flatnonzero(rng.random(n) < 0.1)
    values[cut] = values[cut] * rng.random(cut.size)  # the Huber cut's smaller weights
    got = _table_median(table, np.bincount(inv, minlength=40), inv, cut, values[cut])
    assert got == np.median(values)
