"""The unit-to-unit rule on tables with a known truth (no pipeline: fast)."""

from __future__ import annotations

import numpy as np
import pytest

from measure.batch.table import build_table
from measure.batch.units import SPREAD_FACTOR, compare_units, flag_units, summarise

QUANTITIES = ("focal_length_mm", "alpha", "c_mm", "compression_90", "ri_80", "ri_88", "ri_90")
TRUTH = {"focal_length_mm": 7.958, "alpha": 0.46, "c_mm": 17.3, "compression_90": 0.755,
         "ri_80": 0.95, "ri_88": 0.91, "ri_90": 0.90}
SIGMA = {"focal_length_mm": 0.001, "alpha": 0.0005, "c_mm": 0.01, "compression_90": 0.0005,
         "ri_80": 0.0004, "ri_88": 0.0028, "ri_90": 0.0036}


def _rows(rng, n, *, shifts=None, model="Lens A", f_number=5.6, scatter=1.0, sigma=None):
    """n units measured with honest 95 % intervals; ``shifts`` {unit index: {q: Δ}}."""
    rows = []
    for i in range(n):
        row = {"name": f"s{i}", "serial": f"SN-{i:02d}", "lens_model": model,
               "f_number": f_number, "status": "ok"}
        for q in QUANTITIES:
            s = (sigma or SIGMA)[q]
            true = TRUTH[q] + (shifts or {}).get(i, {}).get(q, 0.0)
            true += rng.normal(0, scatter * s) if scatter > 1 else 0.0  # unit-to-unit spread
            v = true + rng.normal(0, s)
            row[q], row[f"{q}_lo95"], row[f"{q}_hi95"] = v, v - 1.96 * s, v + 1.96 * s
        rows.append(row)
    return rows


def test_two_units_off_are_flagged_and_no_other():
    rng = np.random.default_rng(1)
    rows = _rows(rng, 12, shifts={3: {"alpha": 0.01}, 8: {"ri_88": -0.03}})
    (group,) = compare_units(build_table(rows))
    assert group.compared
    assert set(group.flagged_units) == {"SN-03", "SN-08"}
    assert {(f.unit, f.quantity) for f in group.flags} == {("SN-03", "alpha"),
                                                          ("SN-08", "ri_88")}
    flag = next(f for f in group.flags if f.unit == "SN-03")
    assert flag.difference == pytest.approx(0.01, abs=5 * SIGMA["alpha"])


def _noise_only(rng, n, sigma):
    v = rng.normal(0.0, sigma, n)
    return v, v - 1.96 * sigma, v + 1.96 * sigma


def test_noise_alone_flags_at_the_documented_rate():
    """Honest intervals, no real difference: the chance rate is ≈ 2·10⁻⁴ per comparison."""
    rng = np.random.default_rng(7)
    units = [f"SN-{i:02d}" for i in range(12)]
    n_groups = 4000
    flags = sum(len(flag_units("alpha", units, *_noise_only(rng, 12, 0.0005)))
                for _ in range(n_groups))
    tests = n_groups * len(units)
    assert flags / tests < 1e-3, f"{flags} chance flags in {tests} comparisons"


def test_a_wide_interval_protects_a_noisy_unit():
    """A unit far from the rest, but whose own interval reaches the rest, is not flagged."""
    rng = np.random.default_rng(2)
    rows = _rows(rng, 8)
    v = TRUTH["alpha"] + 12 * SIGMA["alpha"]
    rows[5]["alpha"], rows[5]["alpha_lo95"], rows[5]["alpha_hi95"] = v, v - 0.02, v + 0.02
    (group,) = compare_units(build_table(rows))
    assert ("SN-05", "alpha") not in {(f.unit, f.quantity) for f in group.flags}


def test_units_that_truly_scatter_flag_only_the_outlier():
    """Units differing by 6× their intervals among themselves: only the one far from all."""
    rng = np.random.default_rng(3)
    rows = _rows(rng, 15, scatter=6.0)
    v = float(np.median([r["alpha"] for r in rows])) + 6 * 6 * SPREAD_FACTOR * SIGMA["alpha"]
    rows[9]["alpha"], rows[9]["alpha_lo95"], rows[9]["alpha_hi95"] = v, v - 0.001, v + 0.001
    (group,) = compare_units(build_table(rows))
    alpha_flags = [f.unit for f in group.flags if f.quantity == "alpha"]
    assert alpha_flags == ["SN-09"]


def test_groups_by_model_and_f_number_and_small_groups_are_not_compared():
    rng = np.random.default_rng(4)
    rows = (_rows(rng, 4, model="Lens A", f_number=2.8) + _rows(rng, 4, model="Lens A")
            + _rows(rng, 2, model="Lens B", shifts={0: {"alpha": 0.05}}))
    rows.append({"name": "bad", "status": "bad session", "error": "session.toml: no"})
    groups = compare_units(build_table(rows))
    assert [(g.lens_model, g.f_number, len(g.units)) for g in groups] == [
        ("Lens A", 2.8, 4), ("Lens A", 5.6, 4), ("Lens B", 5.6, 2)]
    assert not groups[2].compared and groups[2].flags == ()


def test_group_median_interval_and_spread():
    rng = np.random.default_rng(5)
    sums = [summarise("alpha", *_noise_only(rng, 12, 0.0005)) for _ in range(2000)]
    coverage = np.mean([q.median_lo95 <= 0.0 <= q.median_hi95 for q in sums])
    assert 0.93 <= coverage <= 0.99
    assert np.median([q.spread for q in sums]) == pytest.approx(0.0005, rel=0.1)
