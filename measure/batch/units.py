"""Unit to unit: the copies of one lens design against each other.

A *group* is every session of one lens model at one f-number (relative illumination
depends on the aperture, so units are compared at the same one). Within a group, for
each quantity (f, α, c, compression at 90°, relative illumination at each protocol
angle), every unit is compared with the **rest** of the group (leave-one-out, so the
unit under test does not pull the reference toward itself):

* ``m`` = median of the rest, ``s`` = their robust spread, 1.4826 × the median absolute
  deviation, floored by the rest's typical measurement σ (the median of their 95 %
  half-widths / 1.96): a group cannot scatter less than its units can be measured;
* ``h_rest`` = 95 % half-width of ``m``: 1.96 × 1.2533 × s / √(n_rest) (the standard
  error of a median);
* ``h_unit`` = the unit's own 95 % half-width on the side facing ``m``.

A unit is **flagged** on a quantity when ``d = value − m`` is beyond both

1. the combined intervals, ``|d| > √(h_unit² + h_rest²)``: the difference is real, not
   measurement noise; and
2. :data:`SPREAD_FACTOR` × ``s``: the unit stands out from how the group's units
   scatter among themselves (a group of units that truly differ by more than their
   intervals flags only its outliers).

With ``SPREAD_FACTOR`` = 4 a unit whose errors are Gaussian and whose intervals are
honest is flagged by chance with probability 1·10⁻⁴ per quantity (measured: 24 flags in
20 000 groups of 12; a batch of 12 units × 8 quantities: ≈ 1 %). A group needs
:data:`MIN_UNITS` units to flag anyone. The intervals published include Type-B terms of
the rig, which all units share; condition 1 is therefore conservative.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from measure.batch.table import estimate_columns

#: A unit differs when it is beyond this many robust σ of the rest (and its intervals).
SPREAD_FACTOR = 4.0
#: Units a group needs before any is flagged (the rest must have two or more).
MIN_UNITS = 3
MAD_TO_SIGMA = 1.4826
MEDIAN_SE = 1.2533  # standard error of a median, in σ/√n (Gaussian)
Z95 = 1.959964

LABELS = {"focal_length_mm": "f (mm)", "alpha": "α", "c_mm": "c (mm)",
          "compression_90": "compression at 90° (%)"}


def label(column: str) -> str:
    """Heading of a quantity: ``"ri_88"`` → ``"RI at 88° (%)"``."""
    if column.startswith("ri_"):
        return f"RI at {column[3:]}° (%)"
    return LABELS.get(column, column)


def is_percent(column: str) -> bool:
    return column.startswith("ri_") or column == "compression_90"


@dataclass(frozen=True)
class Flag:
    """One unit beyond the rest of its group on one quantity."""

    unit: str
    quantity: str
    value: float
    rest_median: float
    difference: float
    threshold: float  # the larger of the two limits |d| had to pass


@dataclass(frozen=True)
class QuantitySummary:
    """One quantity over a group: the median, its 95 % interval, and the spread."""

    quantity: str
    n: int
    median: float
    median_lo95: float
    median_hi95: float
    spread: float  # robust σ (floored by the typical measurement σ)
    minimum: float
    maximum: float


@dataclass(frozen=True)
class Group:
    """The sessions of one lens model at one f-number, and how their units compare."""

    lens_model: str
    f_number: float
    units: tuple[str, ...]  # one per row of ``rows`` (a unit measured twice appears twice)
    rows: pd.DataFrame
    quantities: tuple[QuantitySummary, ...]
    flags: tuple[Flag, ...]
    compared: bool  # False with fewer than MIN_UNITS units

    @property
    def flagged_units(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(f.unit for f in self.flags))


def _robust_sigma(values: np.ndarray, half95: np.ndarray) -> float:
    mad = MAD_TO_SIGMA * float(np.median(np.abs(values - np.median(values))))
    typical = float(np.median(half95)) / Z95 if half95.size else 0.0
    return max(mad, typical)


def _half_widths(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(hi - lo), (hi - lo) / 2.0, 0.0)


def summarise(column: str, v, lo, hi) -> QuantitySummary:
    """Median, its 95 % interval and the spread of one quantity's values (1-D arrays)."""
    s = _robust_sigma(v, _half_widths(v, lo, hi))
    m = float(np.median(v))
    h = Z95 * MEDIAN_SE * s / math.sqrt(v.size)
    return QuantitySummary(column, int(v.size), m, m - h, m + h, s, float(v.min()),
                           float(v.max()))


def flag_units(column: str, units, v, lo, hi) -> list[Flag]:
    """The units beyond the rest on one quantity (the module's rule; 1-D arrays)."""
    v, lo, hi = (np.asarray(x, dtype=float) for x in (v, lo, hi))
    n = v.size
    rest = np.array([np.delete(np.arange(n), i) for i in range(n)])  # shape (n, n - 1)
    vr = v[rest]
    m = np.median(vr, axis=1)
    mad = MAD_TO_SIGMA * np.median(np.abs(vr - m[:, None]), axis=1)
    typical = np.median(_half_widths(v, lo, hi)[rest], axis=1) / Z95
    s = np.maximum(mad, typical)
    h_rest = Z95 * MEDIAN_SE * s / math.sqrt(n - 1)
    d = v - m
    h_unit = np.where(d > 0, v - lo, hi - v)
    h_unit = np.where(np.isfinite(h_unit), h_unit, 0.0)
    limit = np.maximum(np.hypot(h_unit, h_rest), SPREAD_FACTOR * s)
    return [Flag(units[i], column, float(v[i]), float(m[i]), float(d[i]), float(limit[i]))
            for i in np.flatnonzero(np.abs(d) > limit)]


def compare_group(rows: pd.DataFrame, lens_model: str, f_number: float) -> Group:
    """Summaries and flags of one group (rows of the batch table, status ignored)."""
    units = tuple(str(u) for u in rows["unit"])
    summaries, flags = [], []
    for column in estimate_columns(rows.columns):
        v = rows[column].to_numpy(float)
        keep = np.isfinite(v)
        if not keep.any():
            continue
        lo = rows[f"{column}_lo95"].to_numpy(float)[keep]
        hi = rows[f"{column}_hi95"].to_numpy(float)[keep]
        summaries.append(summarise(column, v[keep], lo, hi))
        if keep.sum() >= MIN_UNITS:
            flags += flag_units(column, [u for u, k in zip(units, keep, strict=True) if k],
                            v[keep], lo, hi)
    return Group(lens_model, f_number, units, rows.reset_index(drop=True), tuple(summaries),
                 tuple(flags), len(units) >= MIN_UNITS)


def compare_units(table: pd.DataFrame) -> list[Group]:
    """Every lens model × f-number group of a batch table, in the table's order.

    Sessions without a lens model form the group "(no lens model)"; sessions that gave
    no estimate at all (a bad session) are left out (``batch.html`` lists them apart).
    """
    has_value = table[estimate_columns(table.columns)].notna().any(axis=1)
    measured = table[has_value]
    models = measured["lens_model"].fillna("(no lens model)")
    groups = []
    for (model, f_number), rows in measured.groupby([models, measured["f_number"]],
                                                    sort=False, dropna=False):
        groups.append(compare_group(rows, str(model), float(f_number)))
    return groups
