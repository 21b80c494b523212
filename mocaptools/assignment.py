"""The linear assignment problem: rows paired with columns at the least summed cost.

:func:`linear_sum_assignment` takes the same arguments as, and gives the pairs
of, :func:`scipy.optimize.linear_sum_assignment` (minimisation), so that the
tracker does not import ``scipy.optimize``, which brings scipy.fft,
scipy.constants and the linear programming code along: 0.14 s of a
reconstruction's start-up. The solver is the shortest
augmenting path algorithm (Jonker and Volgenant; for rectangular matrices as in
D. F. Crouse, On implementing 2D rectangular assignment algorithms, IEEE
Transactions on Aerospace and Electronic Systems 52(4), 2016): each row in
turn is joined to the assignment by a Dijkstra search over the columns with
reduced costs, the dual variables keeping those costs non-negative. It is
compiled with numba (``cache=True``).

An optimal assignment need not be unique: where several reach the least cost,
this one and scipy's may pick different ones.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .errors import ShapeError

__all__ = ["linear_sum_assignment"]


@njit(cache=True, nogil=True)
def _shortest_augmenting_paths(cost: np.ndarray) -> np.ndarray:
    """The column of each row of a finite, non-negative ``cost`` (n, m), n <= m."""
    n, m = cost.shape
    u = np.zeros(n)
    v = np.zeros(m)
    col_of = np.full(n, -1, np.int64)
    row_of = np.full(m, -1, np.int64)
    distance = np.empty(m)
    previous = np.empty(m, np.int64)
    settled = np.empty(m, np.bool_)
    reached = np.empty(n, np.bool_)
    for start in range(n):
        distance[:] = np.inf
        settled[:] = False
        reached[:] = False
        row, shortest, end = start, 0.0, -1
        while end < 0:
            reached[row] = True
            nearest, nearest_col = np.inf, -1
            for col in range(m):
                if settled[col]:
                    continue
                through = shortest + cost[row, col] - u[row] - v[col]
                if through < distance[col]:
                    distance[col] = through
                    previous[col] = row
                # among equals, a free column: the path can end there
                if distance[col] < nearest or (distance[col] == nearest and row_of[col] < 0):
                    nearest, nearest_col = distance[col], col
            shortest = nearest
            settled[nearest_col] = True
            if row_of[nearest_col] < 0:
                end = nearest_col
            else:
                row = row_of[nearest_col]
        u[start] += shortest
        for r in range(n):
            if reached[r] and r != start:
                u[r] += shortest - distance[col_of[r]]
        for col in range(m):
            if settled[col]:
                v[col] -= shortest - distance[col]
        col = end
        while True:             # flip the path's pairs, from its end back to the new row
            row = previous[col]
            row_of[col] = row
            col, col_of[row] = col_of[row], col
            if row == start:
                break
    return col_of


def linear_sum_assignment(cost) -> tuple[np.ndarray, np.ndarray]:
    """The pairs of rows and columns of ``cost`` with the least summed cost, each row and
    each column in at most one pair (as many pairs as the smaller side).

    Parameters
    ----------
    cost : array_like, shape (n, m)
        Finite costs.

    Returns
    -------
    rows, cols : ndarray of intp
        The pairs, by row in increasing order.

    Raises
    ------
    ShapeError
        If ``cost`` is not a 2-D array of finite numbers.
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 2:
        raise ShapeError(f"expected a cost matrix of shape (n, m), got shape {cost.shape}")
    if not np.isfinite(cost).all():
        raise ShapeError("expected finite costs")
    n, m = cost.shape
    if n == 0 or m == 0:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    tall = n > m
    work = cost.T if tall else cost
    cols = _shortest_augmenting_paths(np.ascontiguousarray(work - work.min()))
    if not tall:
        return np.arange(n, dtype=np.intp), cols.astype(np.intp)
    order = np.argsort(cols, kind="stable")
    return cols[order].astype(np.intp), order.astype(np.intp)
