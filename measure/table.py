"""A table of named numpy columns, for the tables a run writes without importing pandas.

Importing pandas costs a fresh process about 0.5 s of CPU (0.86 s of GIL-held time in a
cold run on the project's 2-core machine, py-spy ``--gil``), and a run needs none of it:
its tables (the edges, the relative illumination) are built once, written as CSV and drawn.
So a stage builds a :class:`Columns`, the pipeline writes it with :meth:`Columns.to_csv`
(the same bytes as ``DataFrame.to_csv(index=False, float_format="%.10g")``, tested), the
report reads its arrays, and :meth:`Columns.to_frame` makes the DataFrame only for a caller
who asks for one (the stages' public ``edges`` / ``table`` attributes do so on first use).

Conventions: every column is a 1-D numpy array of one length; a missing value is NaN in a
float column; an integer column with missing values is stored as float (NaN for missing)
and named in ``integer``, so it prints as integers and becomes pandas' ``Int64``.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Columns"]

FLOAT_FORMAT = "%.10g"


@dataclass(frozen=True, eq=False)
class Columns:
    """Named 1-D columns of one length, in a fixed order.

    Parameters
    ----------
    data : mapping of str to array-like
        Column name → values; the order of the mapping is the order of the columns.
    integer : iterable of str, optional
        Float-stored columns that hold integers with missing values (NaN).
    """

    data: Mapping[str, np.ndarray]
    integer: frozenset[str] = field(default=frozenset())

    def __post_init__(self):
        cols = {str(k): np.asarray(v) for k, v in self.data.items()}
        lengths = {v.shape for v in cols.values()}
        if any(len(s) != 1 for s in lengths) or len(lengths) > 1:
            raise ValueError(f"columns must be 1-D and of one length, got shapes {lengths}")
        object.__setattr__(self, "data", cols)
        object.__setattr__(self, "integer", frozenset(self.integer) & set(cols))

    @classmethod
    def empty(cls, names: Sequence[str], integer: Iterable[str] = ()) -> Columns:
        """No rows, float columns named ``names``."""
        return cls({n: np.zeros(0) for n in names}, frozenset(integer))

    # ---------------------------------------------------------------- a DataFrame's reading
    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(self.data)

    def __len__(self) -> int:
        return next(iter(self.data.values())).size if self.data else 0

    def __iter__(self) -> Iterator[str]:  # as a DataFrame: over the column names
        return iter(self.data)

    def __contains__(self, name: object) -> bool:
        return name in self.data

    def __getitem__(self, key):
        """A column by name; any other key (a bool mask, an index array, a slice) selects
        rows, as on a DataFrame."""
        if isinstance(key, str):
            return self.data[key]
        return self.rows(key)

    def with_columns(self, **new) -> Columns:
        """This table with the columns ``new`` added (or replaced), same rows."""
        return Columns({**self.data, **new}, self.integer)

    @classmethod
    def from_frame(cls, frame) -> Columns:
        """The columns of a DataFrame (a :class:`Columns` is returned as it is); a column of
        a pandas nullable integer type becomes float with NaN, named in ``integer``."""
        if isinstance(frame, Columns):
            return frame
        data, integer = {}, set()
        for name in frame.columns:
            col = frame[name]
            if str(col.dtype) in {"Int8", "Int16", "Int32", "Int64", "UInt8", "UInt16",
                                  "UInt32", "UInt64"}:
                data[str(name)] = col.to_numpy(dtype=float, na_value=np.nan)
                integer.add(str(name))
            else:
                data[str(name)] = col.to_numpy()
        return cls(data, frozenset(integer))

    def rows(self, keep) -> Columns:
        """The rows where ``keep`` (bool or integer index array) selects them."""
        return Columns({k: v[keep] for k, v in self.data.items()}, self.integer)

    @staticmethod
    def concat(tables: Sequence[Columns]) -> Columns:
        """The rows of ``tables`` one after another (the first one's columns, which every
        table must have)."""
        names = tables[0].columns
        for t in tables[1:]:
            if t.columns != names:
                raise ValueError(f"columns differ: {names} and {t.columns}")
        data = {n: np.concatenate([t.data[n] for t in tables]) for n in names}
        return Columns(data, frozenset().union(*(t.integer for t in tables)))

    # ---------------------------------------------------------------- out
    def to_frame(self):
        """The table as a pandas DataFrame (``integer`` columns as ``Int64``)."""
        import pandas as pd

        frame = pd.DataFrame({k: v for k, v in self.data.items()})
        for name in self.integer:
            frame[name] = pd.array(
                [pd.NA if not math.isfinite(x) else int(x) for x in self.data[name]],
                dtype="Int64")
        return frame

    def to_csv(self) -> str:
        """CSV text, header first: the bytes ``DataFrame.to_csv(index=False,
        float_format="%.10g")`` writes for :meth:`to_frame` (missing values empty,
        booleans ``True``/``False``, fields quoted only where they must be)."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(self.columns)
        cells = [_cells(v, name in self.integer) for name, v in self.data.items()]
        writer.writerows(zip(*cells, strict=True))
        return buf.getvalue()


def _cells(values: np.ndarray, integer: bool) -> list[str]:
    """One column's CSV fields."""
    kind = values.dtype.kind
    if integer:
        return ["" if not math.isfinite(x) else str(int(x)) for x in values.tolist()]
    if kind == "f":
        return ["" if x != x else _float(x) for x in values.tolist()]
    if kind == "b":
        return ["True" if x else "False" for x in values.tolist()]
    if kind in "iu":
        return [str(x) for x in values.tolist()]
    return ["" if x is None or (isinstance(x, float) and x != x) else str(x)
            for x in values.tolist()]


def _float(x: float) -> str:
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return FLOAT_FORMAT % x
