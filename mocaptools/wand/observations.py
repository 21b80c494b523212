"""The observations of a wand calibration: the ground frame, the wand, their first placing.

This module owns what turns a session's blobs into the bundle adjustment's
observations: the ground frame's markers found in every camera while it lies
on the floor (:func:`find_ground`, :class:`GroundSightings`), the wand's
sightings grouped into time steps and the steps the fit uses
(:func:`wand_steps`), the wand's first poses triangulated from the start's
cameras (:func:`triangulate_poses`), and each camera's observations as rows of
:class:`~mocaptools.calibration.correspondences.Matches` that name their point
by the fit's index (:func:`sighting_matches`, :func:`predicted_matches`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..calibration.correspondences import (FrameBlobs, Matches, match_blobs, predict_control_points,
                                           turned_by_offset, vote_offset)
from ..rig import RigCamera
from ..triangulation.rays import ray_point
from .bundle import WandPoses
from .finding import WandSightings, predict_wand

__all__ = ["GROUND_GATE_PX", "GroundSightings", "find_ground", "voted_camera", "ground_until", "wand_steps",
           "triangulate_poses", "sighting_matches", "predicted_matches", "concat_matches"]

GROUND_GATE_PX = 10.0        # the first matching of the ground frame, after the voted offset
_SEARCH_PX = 80.0            # how far the nominal rig's predictions may be off
_MIN_GROUND_VOTES = 20


@dataclass(frozen=True)
class GroundSightings:
    """The ground frame's markers seen by one camera.

    Attributes
    ----------
    matches : Matches
        ``point`` is the ground frame's marker (an index into ``WandSpec.ground_world``).
    camera : RigCamera
        The camera whose predictions were matched.
    """

    matches: Matches
    camera: RigCamera


def voted_camera(cam: RigCamera, frames: FrameBlobs, ground_world: np.ndarray) -> tuple[RigCamera, int]:
    """``cam`` with its home pose turned by the image offset its predictions of the ground frame are off by,
    and the votes of that offset (0: the ground frame was never near its predictions)."""
    voted = vote_offset(predict_control_points(cam, frames, ground_world), frames, _SEARCH_PX)
    if voted.votes < _MIN_GROUND_VOTES:
        return cam, int(voted.votes)
    return turned_by_offset(cam, voted.offset_px), int(voted.votes)


def find_ground(cam: RigCamera, frames: FrameBlobs, ground_world: np.ndarray, gate_px: float,
                before_frame: int | None = None) -> Matches:
    """The ground frame's markers matched to ``cam``'s predictions within ``gate_px``.

    Parameters
    ----------
    cam : RigCamera
    frames : FrameBlobs
    ground_world : ndarray, shape (k, 3)
    gate_px : float
    before_frame : int, optional
        Only frames before this one (the ground frame lies there only at first).

    Returns
    -------
    Matches
    """
    predicted = predict_control_points(cam, frames, ground_world)
    if before_frame is not None:
        predicted[before_frame:] = np.nan
    return match_blobs(predicted, frames, gate_px)


def ground_until(step_of: dict, ground: dict, n_steps: int, step_ns: np.ndarray, window_s: float = 0.25) -> int:
    """The first time step after the ground frame was taken away.

    Parameters
    ----------
    step_of : dict of str to ndarray
        By camera, each frame's step.
    ground : dict of str to Matches
        By camera, the ground frame's matches in all frames.
    n_steps : int
    step_ns : ndarray, shape (n_steps,)
    window_s : float
        The smoothing window: the frame counts as there while, over this long,
        at least half the steps see two or more of its markers (all cameras together).

    Returns
    -------
    int
        0 when it was never seen.
    """
    count = np.zeros(n_steps)
    for cam_id, m in ground.items():
        if len(m):
            np.add.at(count, step_of[cam_id][m.frame], 1)
    present = count >= 2
    if not present.any():
        return 0
    period_s = float(np.median(np.diff(step_ns))) * 1e-9 if n_steps > 1 else 1.0
    width = max(1, int(round(window_s / period_s)))
    smooth = np.convolve(present.astype(float), np.ones(width) / width, mode="same")
    seen = np.flatnonzero(smooth >= 0.5)
    if not len(seen):
        return 0
    gone = np.flatnonzero((smooth < 0.2) & (np.arange(n_steps) > seen[0]))
    return int(gone[0]) if len(gone) else n_steps


def wand_steps(sightings: dict, step_of: dict, n_steps: int, max_steps: int, min_views: int = 2) -> np.ndarray:
    """The time steps the fit uses: those at least ``min_views`` cameras saw the wand in, at most
    ``max_steps`` of them spread evenly over the session.

    Returns
    -------
    ndarray of int
        Step indices, increasing.
    """
    views = np.zeros(n_steps, int)
    for cam_id, s in sightings.items():
        views[np.unique(step_of[cam_id][s.frame])] += 1
    steps = np.flatnonzero(views >= min_views)
    if len(steps) > max_steps:
        steps = steps[np.unique(np.round(np.linspace(0, len(steps) - 1, max_steps)).astype(int))]
    return steps


def triangulate_poses(cameras: dict, frames: dict, sightings: dict, step_of: dict, steps: np.ndarray,
                      along_m: np.ndarray, ground_world: np.ndarray) -> WandPoses:
    """The wand's poses at ``steps``, each marker triangulated from the rays of the cameras that saw it.

    Parameters
    ----------
    cameras : dict of str to RigCamera
        The start.
    frames : dict of str to FrameBlobs
    sightings : dict of str to WandSightings
    step_of : dict of str to ndarray
    steps : ndarray of int
        The fit's steps.
    along_m : ndarray, shape (n,)
    ground_world : ndarray, shape (k, 3)

    Returns
    -------
    WandPoses
        The first end at its triangulated place, the direction towards the last end's.
    """
    n = len(along_m)
    index = {int(s): i for i, s in enumerate(steps)}
    origins = [[] for _ in steps]
    rays = [[] for _ in steps]
    for cam_id, s in sightings.items():
        cam, fb = cameras[cam_id], frames[cam_id]
        if not len(s):
            continue
        pan_rad, tilt_rad = cam.joint_angles(*fb.readings_at(int(cam.joint_time_offset_ns)))
        o, d = cam.rays_world(s.uv_px, pan_rad[s.frame], tilt_rad[s.frame])      # (m, 3), (m, n, 3)
        for row, f in enumerate(s.frame):
            i = index.get(int(step_of[cam_id][f]))
            if i is not None:
                origins[i].append(o[row])
                rays[i].append(d[row])
    origin = np.zeros((len(steps), 3))
    direction = np.zeros((len(steps), 3))
    for i in range(len(steps)):
        o = np.array(origins[i])
        d = np.array(rays[i])                                                     # (views, n, 3)
        ends = [_nearest(o, d[:, j]) for j in (0, n - 1)]
        v = ends[1] - ends[0]
        norm = np.linalg.norm(v)
        direction[i] = v / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
        # the first end placed so that the wand's middle stays where the ends' middle was
        origin[i] = 0.5 * (ends[0] + ends[1]) - 0.5 * (along_m[-1] - along_m[0]) * direction[i]
    return WandPoses(origin, direction, np.asarray(along_m, float), np.asarray(ground_world, float))


def _nearest(origins: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """The point nearest the rays (:func:`mocaptools.triangulation.rays.ray_point`); where they do not fix
    one (all parallel), the least-squares solution of least norm."""
    try:
        return ray_point(origins, rays)
    except np.linalg.LinAlgError:
        P = np.eye(3)[None] - rays[:, :, None] * rays[:, None, :]
        return np.linalg.lstsq(P.sum(axis=0), np.einsum("nij,nj->i", P, origins), rcond=None)[0]


def sighting_matches(s: WandSightings, frames: FrameBlobs, step_of: np.ndarray, steps: np.ndarray) -> Matches:
    """A camera's wand sightings at the fit's steps as observations, ``point`` the fit's index
    (``step index * n + marker``)."""
    n = s.uv_px.shape[1] if len(s) else 0
    lookup = np.full(int(step_of.max()) + 1 if len(step_of) else 1, -1)
    lookup[steps[steps < len(lookup)]] = np.flatnonzero(steps < len(lookup))
    i = lookup[step_of[s.frame]] if len(s) else np.zeros(0, int)
    used = i >= 0
    frame = np.repeat(s.frame[used], n)
    point = (i[used][:, None] * n + np.arange(n)[None, :]).ravel()
    uv_px = s.uv_px[used].reshape(-1, 2)
    blob = s.blobs[used].ravel()
    return Matches(frame, point, uv_px, frames.pan_rad[frame], frames.tilt_rad[frame], blob)


def predicted_matches(cam: RigCamera, frames: FrameBlobs, step_of: np.ndarray, steps: np.ndarray,
                      poses: WandPoses, gate_px: float) -> Matches:
    """The blobs of ``frames`` nearest the wand's markers as ``cam`` predicts them at the fit's steps.

    Returns
    -------
    Matches
        ``point`` the fit's index.
    """
    n = len(poses.along_m)
    lookup = np.full(max(int(step_of.max()) + 1 if len(step_of) else 1, int(steps.max()) + 1 if len(steps) else 1),
                     -1)
    lookup[steps] = np.arange(len(steps))
    i = lookup[step_of]
    markers = np.full((len(frames), n, 3), np.nan)
    markers[i >= 0] = poses.markers_world()[i[i >= 0]]
    m = match_blobs(predict_wand(cam, frames, markers), frames, gate_px)
    return Matches(m.frame, i[m.frame] * n + m.point, m.uv_px, m.pan_rad, m.tilt_rad, m.blob)


def concat_matches(parts: list) -> Matches:
    """The rows of several :class:`Matches`, in order."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return Matches(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                       np.zeros(0, int))
    return Matches(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                     ("frame", "point", "uv_px", "pan_rad", "tilt_rad")),
                   np.concatenate([p.blob if p.blob is not None else np.full(len(p), -1) for p in parts]))
