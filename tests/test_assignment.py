"""The assignment solver against scipy's: the same least cost, and the same pairs where they are unique."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment as scipy_assignment

from mocaptools.assignment import linear_sum_assignment
from mocaptools.errors import ShapeError


def _shapes(rng, count):
    for _ in range(count):
        yield tuple(int(k) for k in rng.integers(1, 30, 2))


def test_the_pairs_of_a_generic_cost_matrix_are_scipys():
    rng = np.random.default_rng(0)
    for shape in _shapes(rng, 600):
        cost = rng.normal(size=shape)
        rows, cols = linear_sum_assignment(cost)
        expected_rows, expected_cols = scipy_assignment(cost)
        assert rows.dtype == cols.dtype == np.intp
        assert np.array_equal(rows, expected_rows) and np.array_equal(cols, expected_cols)


def test_with_ties_the_cost_is_the_least():
    """Small integer costs have many optimal assignments: any of them has scipy's cost, and is one."""
    rng = np.random.default_rng(1)
    for shape in _shapes(rng, 600):
        cost = rng.integers(0, 4, size=shape).astype(float)
        rows, cols = linear_sum_assignment(cost)
        expected_rows, expected_cols = scipy_assignment(cost)
        assert len(rows) == min(shape) and np.all(np.diff(rows) > 0)
        assert len(set(cols.tolist())) == len(cols)
        assert cost[rows, cols].sum() == cost[expected_rows, expected_cols].sum()
    constant = np.zeros((4, 6))
    rows, cols = linear_sum_assignment(constant)
    assert rows.tolist() == [0, 1, 2, 3] and len(set(cols.tolist())) == 4


def test_the_trackers_gated_pairs_are_scipys():
    """As the tracker uses it (cost ``min(distance - gate, 0)``, the pairs within the gate kept):
    tracks near their points, with some lost and some new, the same pairs as scipy's."""
    rng = np.random.default_rng(2)
    gate = 0.05
    for shape in _shapes(rng, 400):
        tracks = rng.uniform(0.0, 1.0, size=(shape[0], 3))
        points = np.concatenate([tracks[: shape[1]] + rng.normal(scale=0.01, size=(min(shape), 3)),
                                 rng.uniform(0.0, 1.0, size=(max(0, shape[1] - shape[0]), 3))])
        distance = np.linalg.norm(tracks[:, None] - points[None], axis=2)
        cost = np.minimum(distance - gate, 0.0)

        def kept(pairs):
            return [(r, c) for r, c in zip(*pairs) if distance[r, c] < gate]

        assert kept(linear_sum_assignment(cost)) == kept(scipy_assignment(cost))


def test_empty_and_bad_cost_matrices():
    for shape in ((0, 0), (0, 3), (3, 0)):
        rows, cols = linear_sum_assignment(np.zeros(shape))
        assert rows.size == cols.size == 0
    assert [a.tolist() for a in linear_sum_assignment([[5.0]])] == [[0], [0]]
    with pytest.raises(ShapeError, match="expected a cost matrix of shape"):
        linear_sum_assignment(np.zeros(3))
    with pytest.raises(ShapeError, match="expected finite costs"):
        linear_sum_assignment([[0.0, np.nan], [1.0, 2.0]])
