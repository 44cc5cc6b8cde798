"""The small helpers of the rigid geometry (``stages.model.geometry``) against numpy's and scipy's own."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mocapd.daemon.stages.model.geometry import first_rows, nearest


@pytest.mark.parametrize("seed", range(5))
def test_first_rows_are_numpys_unique_rows_in_the_order_they_first_come(seed):
    rng = np.random.default_rng(seed)
    rows = rng.integers(-1, 4, size=(rng.integers(1, 200), rng.integers(1, 6)))
    _, first = np.unique(rows, axis=0, return_index=True)
    assert first_rows(rows).tolist() == sorted(first.tolist())
    assert first_rows(np.zeros((0, 3), int)).tolist() == []


@pytest.mark.parametrize("seed", range(5))
def test_nearest_is_the_k_d_trees_nearest_far_from_the_origin_and_nan_for_a_nan_query(seed):
    rng = np.random.default_rng(seed)
    offset = rng.uniform(-8000.0, 8000.0, 3)  # a lab's volume, in mm: the matrix product's squares are large
    points = offset + rng.uniform(-1000.0, 1000.0, (int(rng.integers(1, 60)), 3))
    queries = offset + rng.uniform(-1100.0, 1100.0, (300, 3))
    queries[::7] = np.nan
    dist, index = nearest(queries, points)
    ok = np.isfinite(queries).all(axis=1)
    want_dist, want_index = cKDTree(points).query(queries[ok])
    # (ties aside, which random points do not have): the same point, its distance as exact as the subtraction's
    np.testing.assert_array_equal(index[ok], want_index)
    np.testing.assert_allclose(dist[ok], want_dist, rtol=1e-12, atol=1e-9)
    assert np.isnan(dist[~ok]).all()
