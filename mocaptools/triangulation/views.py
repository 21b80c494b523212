"""The views of a time step: what each camera detected, its pose, and the rays.

A time step arrives as a :class:`StepDetections`: its stamp and, per camera seen
in it, a :class:`CameraDetections` (the camera, its stage angles at its frame's
stamp and the blob centres it detected). :func:`views_of_steps` turns
consecutive steps into :class:`StepViews`: each camera's pose in the world
(:meth:`mocaptools.rig.RigCamera.world_from_cam`) and every blob undistorted
into a unit ray in the world frame (:func:`mocaptools.camera.unproject`), with
the lens table the compiled kernels project through. Each camera's poses and
rays for all the steps come from one vectorised call of its kinematics and its
lens model.

This module owns those records and that preparation; the matching of the rays
(:mod:`mocaptools.triangulation.matching`) and their triangulation
(:mod:`mocaptools.triangulation.solver`) take a :class:`StepViews`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence, Union

import numpy as np

from .. import camera as _camera
from ..rig import RigCamera

__all__ = ["CameraDetections", "StepDetections", "StepViews", "LENS_COLUMNS", "lens_table", "make_views",
           "views_of_steps"]

#: The columns of a lens table: ``fx, fy, cx, cy`` and OpenCV's 14 distortion coefficients.
LENS_COLUMNS = 4 + 14


@dataclass(frozen=True, eq=False)
class CameraDetections:
    """What one camera saw at one time step.

    Attributes
    ----------
    camera : RigCamera
        The camera (its ``id``, stage and lens).
    pan_rad, tilt_rad : float
        Its stage angles at its frame's stamp (joint gains and time offset applied), radians.
    uv_px : ndarray, shape (k, 2)
        The centres of the blobs it detected, pixels.
    """

    camera: RigCamera
    pan_rad: float
    tilt_rad: float
    uv_px: np.ndarray


@dataclass(frozen=True, eq=False)
class StepDetections:
    """The detections of all cameras at one time step.

    Attributes
    ----------
    stamp_ns : int
        The time step's stamp, nanoseconds.
    cameras : tuple of CameraDetections
        One per camera with a frame in the step, in the order the step holds them.
    """

    stamp_ns: int
    cameras: tuple

    @property
    def n_frames(self) -> int:
        """The frames of the step: one per camera seen in it."""
        return len(self.cameras)


#: A step as :func:`views_of_steps` takes it: a :class:`StepDetections`, or its cameras'
#: :class:`CameraDetections`.
StepLike = Union[StepDetections, Sequence[CameraDetections]]


@dataclass(frozen=True)
class StepViews:
    """The rays of one time step.

    Attributes
    ----------
    cameras : list of RigCamera, length c
    R_cam_world : ndarray, shape (c, 3, 3)
        Each camera's rotation from the world frame into its optical frame.
    t_cam_world : ndarray, shape (c, 3)
        The world origin in each camera's optical frame, metres.
    centres_world : ndarray, shape (c, 3)
        Each camera's centre in the world frame, metres.
    ray_camera : ndarray, shape (r,) int
        Which camera each ray belongs to (rays sorted by camera).
    rays_world : ndarray, shape (r, 3)
        Unit directions in the world frame.
    xy_ideal : ndarray, shape (r, 2)
        Undistorted normalised image coordinates of each ray's blob.
    uv_px : ndarray, shape (r, 2)
        The blob centres, pixels.
    lens : ndarray, shape (c, 18), optional
        Each camera's lens table (:func:`lens_table`); made from ``cameras`` when not given.
    """

    cameras: list
    R_cam_world: np.ndarray
    t_cam_world: np.ndarray
    centres_world: np.ndarray
    ray_camera: np.ndarray
    rays_world: np.ndarray
    xy_ideal: np.ndarray
    uv_px: np.ndarray
    lens: np.ndarray = field(default=None, repr=False)

    def __post_init__(self):
        if self.lens is None:
            object.__setattr__(self, "lens", lens_table(self.cameras))

    @property
    def focal_px(self) -> np.ndarray:
        """Each camera's mean focal length ``(fx + fy) / 2``, px, shape (c,)."""
        return 0.5 * (self.lens[:, 0] + self.lens[:, 1])


def lens_table(cameras: Sequence[RigCamera]) -> np.ndarray:
    """The lenses of cameras as rows for the compiled kernels.

    Parameters
    ----------
    cameras : sequence of RigCamera, length c

    Returns
    -------
    ndarray, shape (c, 18)
        Rows ``fx, fy, cx, cy`` and OpenCV's 14 distortion coefficients ``k1, k2, p1,
        p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y`` (zero where a lens has
        fewer), the model of :func:`mocaptools.camera.project`.
    """
    return np.array([[c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx, c.intrinsics.cy, *c.intrinsics.dist14]
                     for c in cameras], dtype=float).reshape(-1, LENS_COLUMNS)


def make_views(cameras: Sequence[RigCamera], pan_rad: Sequence[float], tilt_rad: Sequence[float],
               uv_px: Sequence[np.ndarray]) -> StepViews:
    """Camera poses and world rays of one time step.

    Parameters
    ----------
    cameras : sequence of RigCamera
    pan_rad, tilt_rad : sequence of float
        Each camera's stage angles at its frame's stamp (joint gains applied), radians.
    uv_px : sequence of ndarray, shape (k_i, 2)
        Each camera's blob centres, pixels.

    Returns
    -------
    StepViews
    """
    return views_of_steps([[CameraDetections(*frame) for frame in zip(cameras, pan_rad, tilt_rad, uv_px)]])[0]


def _frames_of(step: StepLike) -> Sequence[CameraDetections]:
    """A step's cameras."""
    return step.cameras if isinstance(step, StepDetections) else step


def views_of_steps(steps: Sequence[StepLike]) -> list[StepViews]:
    """`make_views` for consecutive time steps at once, several times faster per step.

    Each camera's poses and rays for all the steps come from one vectorised
    call of its kinematics and its lens model.

    Parameters
    ----------
    steps : sequence of StepDetections, or of sequences of CameraDetections
        Per time step, per camera seen in it: the camera, its angles and its
        blob centres, shape (k, 2).

    Returns
    -------
    list of StepViews
        One per step.
    """
    steps = [_frames_of(step) for step in steps]
    frames = [frame for step in steps for frame in step]
    n_frames = len(frames)
    uvs = [np.asarray(f.uv_px, dtype=float).reshape(-1, 2) for f in frames]
    counts = np.array([len(uv) for uv in uvs], dtype=np.int64)
    ray_start = np.concatenate([[0], np.cumsum(counts)])
    uv_all = np.concatenate(uvs) if uvs else np.zeros((0, 2))
    frame_of_ray = np.repeat(np.arange(n_frames), counts)
    R_world_cam, t_world_cam, lens, rays_cam = _poses_and_rays(frames, uv_all, frame_of_ray)
    rays_world = np.einsum("nij,nj->ni", R_world_cam[frame_of_ray], rays_cam)
    xy_ideal = rays_cam[:, :2] / rays_cam[:, 2:3]
    R_cam_world = np.ascontiguousarray(np.swapaxes(R_world_cam, 1, 2))
    t_cam_world = -np.einsum("nij,nj->ni", R_cam_world, t_world_cam)
    out, f0 = [], 0
    for step in steps:
        f1 = f0 + len(step)
        r0, r1 = ray_start[f0], ray_start[f1]
        out.append(StepViews([f.camera for f in step], R_cam_world[f0:f1], t_cam_world[f0:f1], t_world_cam[f0:f1],
                             frame_of_ray[r0:r1] - f0, rays_world[r0:r1], xy_ideal[r0:r1], uv_all[r0:r1],
                             lens[f0:f1]))
        f0 = f1
    return out


def _poses_and_rays(frames: list[CameraDetections], uv_all: np.ndarray, frame_of_ray: np.ndarray) -> tuple:
    """Every frame's pose and lens, and every blob's ray in its camera, camera by camera.

    Returns
    -------
    R_world_cam : ndarray, shape (f, 3, 3)
    t_world_cam : ndarray, shape (f, 3)
        The camera centres in the world frame, metres.
    lens : ndarray, shape (f, 18)
    rays_cam : ndarray, shape (r, 3)
        Unit rays in the camera's optical frame.
    """
    n_frames = len(frames)
    by_camera: dict[str, list[int]] = {}
    for k, frame in enumerate(frames):
        by_camera.setdefault(frame.camera.id, []).append(k)
    group_of_frame = np.empty(n_frames, dtype=np.int64)
    for g, ks in enumerate(by_camera.values()):
        group_of_frame[ks] = g
    group_of_ray = group_of_frame[frame_of_ray]
    R_world_cam = np.empty((n_frames, 3, 3))
    t_world_cam = np.empty((n_frames, 3))
    lens = np.empty((n_frames, LENS_COLUMNS))
    rays_cam = np.empty((len(uv_all), 3))
    for g, ks in enumerate(by_camera.values()):
        cam = frames[ks[0]].camera
        ks = np.array(ks)
        R_world_cam[ks], t_world_cam[ks] = cam.world_from_cam(np.array([frames[k].pan_rad for k in ks], dtype=float),
                                                             np.array([frames[k].tilt_rad for k in ks], dtype=float))
        lens[ks] = lens_table([cam])
        rows = group_of_ray == g
        rays_cam[rows] = _camera.unproject(uv_all[rows], cam.intrinsics)
    return R_world_cam, t_world_cam, lens, rays_cam
