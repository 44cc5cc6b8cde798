"""The array helpers (:mod:`mocapd.daemon.core.arrays`)."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.daemon.core.arrays import distinct_rows


@pytest.mark.parametrize("seed", range(6))
def test_distinct_rows_are_numpys_unique_rows_each_where_it_first_comes(seed):
    rng = np.random.default_rng(seed)
    rows = rng.integers(-1, 4, size=(int(rng.integers(1, 200)), int(rng.integers(1, 9))))
    unique, first = np.unique(rows, axis=0, return_index=True)
    got = distinct_rows(rows)
    np.testing.assert_array_equal(rows[got], unique)
    np.testing.assert_array_equal(got, first)


def test_no_rows_have_no_distinct_ones():
    assert distinct_rows(np.zeros((0, 8), int)).tolist() == []
