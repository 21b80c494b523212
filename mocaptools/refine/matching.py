"""Which blob is which marker: refine's views of the markers matched across cameras.

Each kept time step's markers are matched across cameras and triangulated with
the project's matcher (:class:`mocaptools.triangulation.StepMatcher`) for given
camera parameters. A matched marker at one time step is a *point*; its *views*
are its blobs, each in a frame whose stamp differs from the step's by a few tens
of microseconds, over which the point moves by its velocity (from the points of
the steps before and after).

This module owns the matching (:func:`match`), its product (:class:`Views`) and
what the bundle adjustment needs of each blob: its position in the camera's
ideal image and the lens's Jacobian there (:func:`ideal_blobs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import camera as _camera
from ..rig import Rig
from ..triangulation import CameraDetections, StepMatcher, views_of_steps
from .model import StageModel
from .observations import Observations

__all__ = ["Views", "ViewSubset", "IdealBlobs", "Matching", "ideal_blobs", "velocities_m_s", "match"]

_MATCH_BATCH = 64               # time steps matched per call of views_of_steps


@dataclass
class Views:
    """The views of the matched markers, grouped by point.

    A point is a marker at one time step; its views are frames whose stamps
    differ from the step's by tens of microseconds, so each view sees the point
    moved by its velocity times that difference.

    Attributes
    ----------
    blob : ndarray of int, shape (n,)
        Each view's blob, an index into `Observations.uv_px`.
    frame : ndarray of int, shape (n,)
    camera : ndarray of int, shape (n,)
    point : ndarray of int, shape (n,)
        ``0 .. p-1``, non-decreasing; within a point, the views are in camera order.
    xy_ideal : ndarray, shape (n, 2)
        The blob in the camera's ideal (normalised, undistorted) image.
    lens_jacobian : ndarray, shape (n, 2, 2)
        ``d uv_px / d xy_ideal`` at the blob.
    dt_s : ndarray, shape (n,)
        The frame's stamp less its step's, s.
    point_step : ndarray of int, shape (p,)
        The kept step of each point.
    velocity_m_s : ndarray, shape (p, 3)
        Each point's velocity in the world frame, m/s (zero where unknown).
    """

    blob: np.ndarray
    frame: np.ndarray
    camera: np.ndarray
    point: np.ndarray
    xy_ideal: np.ndarray
    lens_jacobian: np.ndarray
    dt_s: np.ndarray
    point_step: np.ndarray
    velocity_m_s: np.ndarray

    @property
    def n_points(self) -> int:
        """The number of points, ``p``."""
        return len(self.point_step)

    def __len__(self) -> int:
        return len(self.blob)

    def subset(self, keep: np.ndarray) -> "ViewSubset":
        """The views ``keep``, without points left with fewer than two.

        Parameters
        ----------
        keep : ndarray of bool, shape (n,)

        Returns
        -------
        ViewSubset
        """
        counts = np.bincount(self.point[keep], minlength=self.n_points)
        alive = counts >= 2
        keep = keep & alive[self.point]
        renumber = np.cumsum(alive) - 1
        views = Views(self.blob[keep], self.frame[keep], self.camera[keep], renumber[self.point[keep]],
                      self.xy_ideal[keep], self.lens_jacobian[keep], self.dt_s[keep], self.point_step[alive],
                      self.velocity_m_s[alive])
        return ViewSubset(views, alive)


@dataclass(frozen=True)
class ViewSubset:
    """Some of the views of a `Views`, and which of its points they keep.

    Attributes
    ----------
    views : Views
    alive : ndarray of bool, shape (p,)
        The points of the original views that are kept (renumbered in order in ``views``).
    """

    views: Views
    alive: np.ndarray


@dataclass(frozen=True)
class IdealBlobs:
    """Every blob of the observations in its camera's ideal image.

    Attributes
    ----------
    xy_ideal : ndarray, shape (b, 2)
        Normalised, undistorted image coordinates.
    lens_jacobian : ndarray, shape (b, 2, 2)
        ``d uv_px / d xy_ideal`` there.
    """

    xy_ideal: np.ndarray
    lens_jacobian: np.ndarray


@dataclass(frozen=True)
class Matching:
    """The markers matched at every kept time step.

    Attributes
    ----------
    views : Views
    points_world : ndarray, shape (p, 3)
        The matcher's points, world frame, metres: a start for the fit.
    """

    views: Views
    points_world: np.ndarray


def velocities_m_s(obs: Observations, point_step: np.ndarray, points_world: np.ndarray,
                   gate_m: float = 0.05) -> np.ndarray:
    """Each point's velocity from the nearest points of the time steps before and after it.

    Points of consecutive time steps nearest to each other (both ways) within
    ``gate_m`` are the same marker; a point's velocity is the central (or
    one-sided) difference of its positions. Points with neither neighbour get zero.

    Parameters
    ----------
    obs : Observations
    point_step : ndarray of int, shape (p,)
        Each point's kept step, non-decreasing.
    points_world : ndarray, shape (p, 3)
        World frame, metres.
    gate_m : float

    Returns
    -------
    ndarray, shape (p, 3)
        World frame, m/s.
    """
    X = points_world
    p = len(point_step)
    nxt = np.full(p, -1)
    starts = np.searchsorted(point_step, np.arange(len(obs.step_index) + 1))
    for s in range(len(obs.step_index) - 1):
        if obs.step_index[s + 1] != obs.step_index[s] + 1:
            continue
        a0, a1, b1 = starts[s], starts[s + 1], starts[s + 2]
        if a1 == a0 or b1 == a1:
            continue
        d = np.linalg.norm(X[a0:a1, None, :] - X[None, a1:b1, :], axis=2)
        ab, ba = np.argmin(d, axis=1), np.argmin(d, axis=0)
        mutual = (ba[ab] == np.arange(a1 - a0)) & (d[np.arange(a1 - a0), ab] < gate_m)
        nxt[a0 + np.flatnonzero(mutual)] = a1 + ab[mutual]
    prv = np.full(p, -1)
    linked = nxt >= 0
    prv[nxt[linked]] = np.flatnonzero(linked)
    stamp_s = (obs.step_stamp_ns - obs.step_stamp_ns[0]) / 1e9
    t = stamp_s[point_step]
    hi = np.where(nxt >= 0, nxt, np.arange(p))
    lo = np.where(prv >= 0, prv, np.arange(p))
    span = t[hi] - t[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        v = (X[hi] - X[lo]) / span[:, None]
    return np.where((span > 0)[:, None], v, 0.0)


def ideal_blobs(rig: Rig, obs: Observations) -> IdealBlobs:
    """Every blob in its camera's ideal image, and the lens's Jacobian there (central differences).

    Parameters
    ----------
    rig : Rig
    obs : Observations

    Returns
    -------
    IdealBlobs
    """
    xy = np.zeros((len(obs.uv_px), 2))
    lens = np.zeros((len(obs.uv_px), 2, 2))
    blob_frame = np.repeat(np.arange(obs.n_frames), np.diff(obs.blob_start))
    blob_camera = obs.frame_camera[blob_frame]
    h = 1e-6
    for c, cam in enumerate(rig):
        rows = np.flatnonzero(blob_camera == c)
        if len(rows) == 0:
            continue
        intr = cam.intrinsics
        rays = _camera.unproject(obs.uv_px[rows], intr)
        xy[rows] = rays[:, :2] / rays[:, 2:3]
        focal = np.array([intr.fx, intr.fy])
        for k in (0, 1):
            step = np.zeros(2)
            step[k] = h
            plus = _camera.distort(xy[rows] + step, intr.dist14)
            minus = _camera.distort(xy[rows] - step, intr.dist14)
            lens[rows, :, k] = focal * (plus - minus) / (2 * h)
    return IdealBlobs(xy, lens)


def match(model: StageModel, theta: np.ndarray, ideal: IdealBlobs, *, gate_px: float,
          min_views: int) -> Matching:
    """Match and triangulate every kept time step with the cameras of ``theta``.

    Parameters
    ----------
    model : StageModel
    theta : ndarray, shape (c, 9)
    ideal : IdealBlobs
        Of ``model.obs``.
    gate_px : float
        The matcher's gate.
    min_views : int
        The fewest cameras a marker must be seen by.

    Returns
    -------
    Matching
    """
    obs = model.obs
    angle_rad = model.angles(theta, model.readings(theta)).angle_rad
    cams = [model.camera(c, theta) for c in range(model.n_cams)]
    matcher = StepMatcher(min_views, gate_px)
    blobs, points_of, markers_world, steps_of = [], [], [], []
    n_points = 0
    previous = None
    for s0 in range(0, len(obs.step_index), _MATCH_BATCH):
        steps = range(s0, min(s0 + _MATCH_BATCH, len(obs.step_index)))
        entries = [[CameraDetections(cams[obs.frame_camera[f]], angle_rad[f, 0], angle_rad[f, 1],
                                     obs.uv_px[obs.blob_start[f]:obs.blob_start[f + 1]])
                    for f in range(obs.step_start[s], obs.step_start[s + 1])] for s in steps]
        for s, step_views in zip(steps, views_of_steps(entries)):
            if previous is None or obs.step_index[s] != previous + 1:
                matcher.previous = matcher.before = np.zeros((0, 3))
            previous = obs.step_index[s]
            points = matcher(step_views)
            if len(points) == 0:
                continue
            base = obs.blob_start[obs.step_start[s]]
            blobs.append(base + np.concatenate(points.rays))
            points_of.append(n_points + np.repeat(np.arange(len(points)), points.n_views))
            markers_world.append(points.markers_world)
            steps_of.append(np.full(len(points), s))
            n_points += len(points)
    return _views_of_matches(obs, ideal, blobs, points_of, markers_world, steps_of)


def _views_of_matches(obs: Observations, ideal: IdealBlobs, blobs: list, points_of: list, markers_world: list,
                      steps_of: list) -> Matching:
    """The matched blobs of every step as `Views`, ordered by point, then camera (the kernels' order)."""
    blob = np.concatenate(blobs) if blobs else np.zeros(0, dtype=np.int64)
    point = np.concatenate(points_of) if points_of else np.zeros(0, dtype=np.int64)
    blob_frame = np.searchsorted(obs.blob_start, blob, side="right") - 1
    order = np.lexsort((obs.frame_camera[blob_frame], point))
    blob, point, blob_frame = blob[order], point[order], blob_frame[order]
    point_step = np.concatenate(steps_of) if steps_of else np.zeros(0, dtype=np.int64)
    points_world = np.concatenate(markers_world) if markers_world else np.zeros((0, 3))
    dt_s = (obs.frame_stamp_ns[blob_frame] - obs.step_stamp_ns[point_step[point]]) / 1e9
    views = Views(blob, blob_frame, obs.frame_camera[blob_frame], point, ideal.xy_ideal[blob],
                  ideal.lens_jacobian[blob], dt_s, point_step, velocities_m_s(obs, point_step, points_world))
    return Matching(views, points_world)
