"""The response solve's steps on their own: pixels chosen, frames checked, gauge, times."""

from __future__ import annotations

import math

import numpy as np
import pytest

from measure.errors import ResponseError
from measure.response.bracket import check_order, usable_frames
from measure.response.gauge import choose_series, settle_times, standard_series_s
from measure.response.samples import stratify
from measure.response.timing import time_from_neighbour


def test_stratify_spreads_the_sample_over_the_key():
    rng = np.random.default_rng(0)
    key = rng.exponential(1.0, 100_000)              # most candidates dark
    pick = stratify(key, np.ones(key.size, bool), 2000, rng)
    assert pick.size >= 2000 and np.unique(pick).size == pick.size
    counts = np.histogram(key[pick], bins=8, range=(0, key.max()))[0]
    full = np.histogram(key, bins=8, range=(0, key.max()))[0]
    # the bright end is far better represented than in the candidates (even, not random)
    assert counts[3] / pick.size > 5 * full[3] / key.size


def test_usable_frames_and_order():
    rng = np.random.default_rng(1)
    base = rng.uniform(10, 60, 5000)
    codes = np.stack([np.clip(base * 2 ** j, 0, 255) for j in range(4)], axis=1).astype(int)
    codes[:, 3] = 255                                 # the longest saturated everywhere
    valid = (codes > 0) & (codes < 255)
    t = np.array([1 / 8, 1 / 4, 1 / 2, 1.0])
    notes = []
    used = usable_frames(codes, valid, 254, t, ["a", "b", "c", "d"], notes)
    assert used.tolist() == [True, True, True, False] and "all saturated" in notes[0]
    check_order(codes, valid, np.flatnonzero(used), t, ["a", "b", "c", "d"], 255)
    swapped = codes[:, [0, 2, 1, 3]]
    with pytest.raises(ResponseError, match=r"b \(1/2 s\) is darker than c \(1/4 s\)"):
        check_order(swapped, valid[:, [0, 2, 1, 3]], np.array([0, 1, 2]), t,
                    ["a", "c", "b", "d"], 255)


def test_choose_series_standard_unless_nominal_fits_better():
    nominal = np.array([1 / 2, 1 / 4, 1 / 8, 1 / 15, 1 / 30, 1 / 60, 1 / 125, 1 / 250])
    lt_nom, lt_std = np.log(nominal), np.log(standard_series_s(nominal))
    w, timed = np.ones(8), np.arange(8)
    notes = []
    a, gamma, series = choose_series(1.3 * lt_std + 0.2, lt_std, lt_nom, w, timed,
                                     std_is_nom=False, notes=notes)
    assert series == "standard" and gamma == pytest.approx(1.3) and a == pytest.approx(0.2)
    a, gamma, series = choose_series(0.9 * lt_nom, lt_std, lt_nom, w, timed,
                                     std_is_nom=False, notes=notes)
    assert series == "nominal" and gamma == pytest.approx(0.9) and "nominal times fit" in notes[-1]


def test_settle_times_snaps_keeps_or_refines():
    hyp = np.log([1 / 2, 1 / 4, 1 / 8, 1 / 16])
    timed = np.arange(4)
    for off, expect in ((0.005, "snapped"), (0.4, "kept on"), (0.05, "refined")):
        notes = []
        lt = hyp + np.array([0, off, 0, 0])
        out = settle_times(lt, hyp, timed, series="standard", snap_tolerance=0.01,
                           plausible_deviation=0.26, notes=notes)
        assert expect in notes[0]
        assert np.array_equal(out, lt if expect == "refined" else hyp)


def test_time_from_neighbour_with_the_exact_curve():
    rng = np.random.default_rng(2)
    zmax = 255
    codes = np.arange(zmax + 1)
    g_lut = np.full(zmax + 1, np.nan)
    g_lut[1:255] = np.log(codes[1:255] / 255.0)          # a linear camera, ln exposure
    var_lut = np.full(zmax + 1, 1e-4)
    e = rng.uniform(0.02, 0.45, 50_000)                   # radiance × the neighbour's time
    lt_k, true_ratio = math.log(0.5), 0.87                # j is 13 % short of half of k
    z_k = np.clip(np.round(255 * e), 0, 255).astype(int)
    z_j = np.clip(np.round(255 * e * 0.5 * true_ratio), 0, 255).astype(int)
    lt, n = time_from_neighbour(z_j, z_k, lt_k, lt_k + math.log(0.5), g_lut, var_lut, 1, 254)
    assert n > 1000 and math.exp(lt - lt_k) == pytest.approx(0.5 * true_ratio, rel=0.01)
