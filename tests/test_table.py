"""measure.table.Columns: a run's tables without pandas, written as pandas writes them."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from measure.table import Columns


def _edges_like(n: int, seed: int) -> Columns:
    rng = np.random.default_rng(seed)
    k = rng.integers(-90, 90, n).astype(float)
    k[rng.random(n) < 0.2] = np.nan
    theta = rng.uniform(0, 100, n) * 10.0 ** rng.integers(-14, 3, n)
    theta[rng.random(n) < 0.1] = np.nan
    theta[:2] = [np.inf, -np.inf]
    return Columns({"k": k, "theta_deg": theta,
                    "sigma_px": rng.uniform(0, 1, n).astype(np.float32),
                    "used": rng.random(n) < 0.5,
                    "image": np.array(["m 1.jpg", 'a,"b".jpg', "c.dng"] * n)[:n],
                    "count": rng.integers(0, 10**6, n)}, integer={"k"})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_csv_is_byte_for_byte_what_pandas_writes(seed):
    t = _edges_like(400, seed)
    assert t.to_csv() == t.to_frame().to_csv(index=False, float_format="%.10g")


def test_frame_has_the_columns_in_order_and_integers_with_missing_values():
    t = _edges_like(50, 3)
    f = t.to_frame()
    assert list(f.columns) == list(t.columns) == ["k", "theta_deg", "sigma_px", "used",
                                                   "image", "count"]
    assert str(f["k"].dtype) == "Int64"
    assert f["k"].isna().to_numpy().tolist() == np.isnan(t["k"]).tolist()
    np.testing.assert_array_equal(f["theta_deg"].to_numpy(), t["theta_deg"])


def test_rows_and_concat_keep_columns_and_integer_columns():
    t = _edges_like(30, 4)
    u = Columns.concat([t.rows(t["used"]), t.rows(~t["used"])])
    assert len(u) == len(t) and u.columns == t.columns and u.integer == {"k"}
    assert sorted(u["count"].tolist()) == sorted(t["count"].tolist())
    with pytest.raises(ValueError, match="columns differ"):
        Columns.concat([t, Columns({"k": np.zeros(1)})])


def test_columns_of_different_lengths_are_refused():
    with pytest.raises(ValueError, match="one length"):
        Columns({"a": np.zeros(3), "b": np.zeros(2)})


def test_empty_table_writes_its_header():
    t = Columns.empty(["k", "theta_deg"], integer=["k"])
    assert len(t) == 0 and t.to_csv() == "k,theta_deg\n"
    assert t.to_csv() == t.to_frame().to_csv(index=False, float_format="%.10g")


def test_module_imports_no_pandas():
    code = "import sys, measure.table; print('pandas' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"


def test_a_frame_round_trips_and_rows_select_as_on_a_frame():
    t = _edges_like(60, 5)
    back = Columns.from_frame(t.to_frame())
    assert back.columns == t.columns and back.integer == {"k"}
    assert back.to_csv() == t.to_csv()
    assert Columns.from_frame(t) is t
    sel = t[t["used"]]
    assert len(sel) == int(t["used"].sum()) and sel.columns == t.columns
    assert t.with_columns(x_px=np.arange(60.0)).columns[-1] == "x_px"
