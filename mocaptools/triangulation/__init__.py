"""Multi-view matching of unlabelled markers and their triangulation, step by step.

The stage of the pipeline that turns the views of a time step (camera poses and
rays, :mod:`mocaptools.triangulation.views`) into 3D points: :func:`match_and_triangulate`
matches one step's rays across cameras and triangulates them (the matcher,
:mod:`mocaptools.triangulation.matching`; the solvers, :mod:`mocaptools.triangulation.solver`), and
:class:`StepMatcher` runs it over consecutive steps, each seeded with the
markers of the steps before it predicted forward (:func:`predict_positions`).

This module owns that stage's interface, :class:`Points` (what a step gives),
and the prediction; it also gives the names of the modules below it that callers
use (:class:`StepViews`, :func:`views_of_steps`, :func:`triangulate`,
:func:`solve3x3`, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from numba import njit

from .matching import match_step, residual_limit
from .solver import lens_residuals, solve3x3, triangulate
from .views import CameraDetections, StepDetections, StepViews, lens_table, make_views, views_of_steps

__all__ = ["StepViews", "CameraDetections", "StepDetections", "Points", "StepMatcher", "make_views", "views_of_steps",
           "match_and_triangulate", "predict_positions", "triangulate", "solve3x3", "lens_table", "lens_residuals",
           "residual_limit"]


@dataclass(frozen=True, eq=False)
class Points:
    """Triangulated points of one time step.

    Attributes
    ----------
    markers_world : ndarray, shape (p, 3)
        Positions in the world frame, metres.
    n_views : ndarray of int, shape (p,)
        The cameras each point is seen by.
    residual_px : ndarray, shape (p,)
        RMS reprojection distance over the point's views, pixels.
    rays : list of ndarray of int
        Each point's rays (indices into the step's :class:`StepViews` rays), in camera order.
    """

    markers_world: np.ndarray
    n_views: np.ndarray
    residual_px: np.ndarray
    rays: list

    def __len__(self) -> int:
        return len(self.markers_world)

    @classmethod
    def empty(cls) -> "Points":
        """No points."""
        return cls(np.zeros((0, 3)), np.zeros(0, int), np.zeros(0), [])


def match_and_triangulate(views: StepViews, *, min_views: int = 3, gate_px: float = 1.0,
                          predicted_world: Optional[np.ndarray] = None,
                          max_residual_px: Optional[float] = None) -> Points:
    """Match the unlabelled rays of one time step across cameras and triangulate.

    The passes and the checks are those of :mod:`mocaptools.triangulation.matching`.

    Parameters
    ----------
    views : StepViews
    min_views : int
        The fewest cameras a point must be seen by.
    gate_px : float
        The largest reprojection distance for a ray to count as a view of a point.
    predicted_world : ndarray, shape (q, 3), optional
        Where markers of the previous frames are expected now (world frame,
        metres); their views are
        gathered first (two within ``gate_px`` are enough: the point they give
        gathers the rest), before the rest are matched pair by pair.
    max_residual_px : float, optional
        The largest residual accepted (default ``gate_px``). Within it, a view
        farther from its point than six robust standard deviations of the
        step's residuals is dropped (while ``min_views`` remain), and a point
        whose RMS residual exceeds that is rejected; but a predicted marker
        whose rays no other point takes is kept up to ``max_residual_px``.

    Returns
    -------
    Points
    """
    if len(views.rays_world) == 0 or len(views.cameras) < min_views:
        return Points.empty()
    predicted = _NO_POINTS if predicted_world is None else \
        np.ascontiguousarray(predicted_world, dtype=float).reshape(-1, 3)
    markers_world, n_views, residual, rays = match_step(
        _floats(views.centres_world), _floats(views.rays_world), np.ascontiguousarray(views.ray_camera, np.int64),
        _floats(views.R_cam_world), _floats(views.t_cam_world), _floats(views.xy_ideal), _floats(views.uv_px),
        _floats(views.lens), predicted, int(min_views), float(gate_px),
        float(gate_px if max_residual_px is None else max_residual_px), _MIN_DEPTH_M)
    if len(markers_world) == 0:
        return Points.empty()
    ends = np.cumsum(n_views).tolist()
    return Points(markers_world, n_views, residual, [rays[e - n:e] for e, n in zip(ends, n_views.tolist())])


_NO_POINTS = np.zeros((0, 3))
_MIN_DEPTH_M = 0.3                # the nearest a pair of rays may meet in front of a camera


def _floats(array: np.ndarray) -> np.ndarray:
    """``array`` as contiguous float64."""
    return np.ascontiguousarray(array, dtype=float)


def predict_positions(previous: np.ndarray, before: np.ndarray, max_step_m: float = 0.03) -> np.ndarray:
    """Where the points of the previous time step are expected now (constant velocity).

    Each previous point is paired with the nearest point of the step before it,
    within ``max_step_m``; unpaired points are predicted to stay where they were.

    Parameters
    ----------
    previous : ndarray, shape (p, 3)
        The points of the previous time step, world frame, metres.
    before : ndarray, shape (q, 3)
        Those of the step before it.
    max_step_m : float
        The farthest a point may have moved in one step, metres.

    Returns
    -------
    ndarray, shape (p, 3)
        World frame, metres.
    """
    previous = np.ascontiguousarray(previous, dtype=float).reshape(-1, 3)
    before = np.ascontiguousarray(before, dtype=float).reshape(-1, 3)
    if len(previous) == 0 or len(before) == 0:
        return previous.copy()
    return _predict_kernel(previous, before, float(max_step_m))


@njit(cache=True, nogil=True)
def _predict_kernel(previous, before, max_step_m):
    """`predict_positions` on arrays (compiled)."""
    out = previous.copy()
    for p in range(len(previous)):
        nearest, best = 0, np.inf
        for q in range(len(before)):
            dx, dy, dz = previous[p, 0] - before[q, 0], previous[p, 1] - before[q, 1], previous[p, 2] - before[q, 2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            if d < best:
                nearest, best = q, d
        if best < max_step_m:
            for k in range(3):
                out[p, k] += previous[p, k] - before[nearest, k]
    return out


class StepMatcher:
    """`match_and_triangulate` over consecutive time steps, each matched with the
    markers of the two steps before it predicted forward (`predict_positions`).

    Parameters
    ----------
    min_views, gate_px
        As for `match_and_triangulate`.

    Attributes
    ----------
    previous, before : ndarray, shape (p, 3)
        The points of the last two steps matched, world frame, metres (set both to
        an empty array to start afresh).
    """

    def __init__(self, min_views: int = 3, gate_px: float = 1.0):
        self.min_views = int(min_views)
        self.gate_px = float(gate_px)
        self.previous = self.before = np.zeros((0, 3))

    def __call__(self, views: StepViews) -> Points:
        """The points of the next time step.

        Parameters
        ----------
        views : StepViews

        Returns
        -------
        Points
        """
        points = match_and_triangulate(views, min_views=self.min_views, gate_px=self.gate_px,
                                       predicted_world=predict_positions(self.previous, self.before))
        self.previous, self.before = points.markers_world, self.previous
        return points
