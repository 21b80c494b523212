"""The point nearest a few world rays, in least squares: for single points outside the step-by-step matcher.

This module owns the small, plain triangulation of one point from its rays
(origin and unit direction each, world frame): unweighted or weighted
(:func:`ray_point`), and weighted by the inverse square of the point's depth
along each ray, which makes an equal pixel error in every camera count equally
(:func:`depth_weighted_ray_point`). The static reflections of a calibration and
the wand's calibration use it; the reconstruction's compiled solvers are in
:mod:`mocaptools.triangulation.solver`.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

__all__ = ["ray_point", "depth_weighted_ray_point"]


def ray_point(origins_world: np.ndarray, directions_world: np.ndarray,
              weights: Optional[np.ndarray] = None) -> np.ndarray:
    """The point whose (weighted) squared distances from the rays sum least.

    Parameters
    ----------
    origins_world : ndarray, shape (n, 3)
        The rays' origins, metres.
    directions_world : ndarray, shape (n, 3)
        Their unit directions.
    weights : ndarray, shape (n,), optional
        Each ray's weight; ones by default.

    Returns
    -------
    ndarray, shape (3,)

    Raises
    ------
    numpy.linalg.LinAlgError
        If the rays do not fix a point (all parallel).
    """
    o, d = origins_world, directions_world
    w = np.ones(len(o)) if weights is None else weights
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]          # (n, 3, 3) projectors across the ray
    A = np.einsum("n,nij->ij", w, P)
    b = np.einsum("n,nij,nj->i", w, P, o)
    return np.linalg.solve(A, b)


def depth_weighted_ray_point(origins_world: np.ndarray, directions_world: np.ndarray, start_world: np.ndarray,
                             passes: int, min_depth_m: float) -> np.ndarray:
    """:func:`ray_point` with each ray weighted by the inverse square of the point's depth along it, the
    depths taken at the point of the pass before (``start_world`` first): nearly the maximum-likelihood
    point for equal pixel noise in every camera.

    Parameters
    ----------
    origins_world, directions_world : ndarray, shape (n, 3)
        The rays.
    start_world : ndarray, shape (3,)
        Where the first pass takes the depths.
    passes : int
        Weighted solves.
    min_depth_m : float
        Depths below this (or behind a ray's origin) count as this.

    Returns
    -------
    ndarray, shape (3,)
        The last pass's point; the pass before's where the rays fix none.
    """
    position = start_world
    for _ in range(passes):
        depth = np.maximum(np.einsum("ni,ni->n", position - origins_world, directions_world), min_depth_m)
        try:
            position = ray_point(origins_world, directions_world, 1.0 / depth ** 2)
        except np.linalg.LinAlgError:
            break
    return position
