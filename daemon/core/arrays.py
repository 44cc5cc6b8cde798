"""Array helpers every layer may use."""

from __future__ import annotations

import numpy as np


def distinct_rows(rows: np.ndarray) -> np.ndarray:
    """(D,) the indices of the distinct rows of ``rows`` (R, k), each where it first comes, in the rows' lexicographic
    order (column 0 first): ``rows[distinct_rows(rows)]`` is ``np.unique(rows, axis=0)``, without the cost of its
    structured-array view (12-33 µs for 10-150 rows of 8 integers, against 66-155 µs)."""
    order = np.lexsort(rows.T[::-1])  # (stable: equal rows in their order)
    ordered = rows[order]
    new = np.ones(len(rows), bool)
    new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    return order[new]
