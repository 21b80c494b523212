"""Multi-view matching of unlabeled markers and their triangulation.

The cameras move every frame, so the epipolar geometry does too: everything
here works from one time step's camera poses and rays.

Matching
--------
1. *Pair candidates.* For every pair of cameras, every pair of rays is
   intersected (the closest points of two lines). A pair whose gap would show
   as less than ``gate_px`` in both images, in front of both cameras, gives a
   candidate point.
2. *Support.* Every candidate collects, in every camera, the nearest ray within
   ``gate_px`` of it (the reprojection distance). Its score is the number of
   cameras that agree, then the mean distance.
3. *Greedy selection.* The best candidate takes its rays; candidates that
   relied on a taken ray lose that view and are re-ranked. A candidate is
   accepted while it keeps at least ``min_views`` views. Because real markers
   are seen by more cameras than chance intersections, and every ray is used
   once, ghosts (points from wrongly matched rays) need three chance agreements
   and stay rare.
4. *Every view a point predicts.* Each accepted point is triangulated at once
   and checked (below); then it takes, in each camera where it has no view, the
   nearest free ray within ``gate_px`` of it: views the candidate's first
   estimate missed. Rays a point gives up (a view dropped, a point rejected)
   are free again.

The passes, each selecting, triangulating, checking and extending as above:

- the markers of the previous frames, predicted where they are now (constant
  velocity), are the first candidates. Two rays within the gate of a
  prediction are enough to start: their point, triangulated, gathers the
  rest. A predicted marker whose residual is beyond the step's limit (a blob
  off by more than the noise) is held back, and comes back at the end if no
  other point took any of its rays (within ``max_residual_px``);
- the rays left over are intersected pair by pair;
- if rays were given back since, a second pass pairs them with the free rays:
  a marker whose rays a rejected candidate took first is found there;
- two markers in line with one camera make one blob there: pairs of the rays
  still free may borrow a ray of a point, so the marker behind keeps that view
  (such a point needs two rays no other point holds, and a ray a point dropped
  is none of its own).

Triangulation
-------------
The linear (DLT) solution of each point's views starts Gauss-Newton iterations
on the reprojection error in the ideal (undistorted) image, each view weighted
by its focal length. Residuals are then measured through the full lens model;
the residuals of the step's points, as first solved, set the scale of the
noise: while a point has a view beyond six robust standard deviations, and
more than ``min_views`` views, it loses the view whose removal leaves the
smallest RMS residual (a ray of a neighbouring marker pulls the least-squares
point towards itself, so it need not be the view with the largest residual);
a point whose RMS residual is beyond the limit is rejected. Each point is
solved from its own views alone.

A step's matching and triangulation run in one compiled kernel
(`_match_kernel`); `views_of_steps` prepares the rays of many steps at once.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Optional, Sequence

import numpy as np
from numba import njit

from . import camera as _camera
from .camera import distort_point_at
from .rig import RigCamera

__all__ = ["StepViews", "Points", "StepMatcher", "make_views", "views_of_steps", "match_and_triangulate",
           "predict_positions", "triangulate"]


@dataclass(frozen=True)
class StepViews:
    """The rays of one time step.

    Attributes
    ----------
    cameras : list of RigCamera, length c
    R_cam_world : ndarray, shape (c, 3, 3)
    t_cam_world : ndarray, shape (c, 3)
    centres_world : ndarray, shape (c, 3)
    ray_camera : ndarray, shape (r,) int
        Which camera each ray belongs to (rays sorted by camera).
    rays_world : ndarray, shape (r, 3)
        Unit directions.
    xy_ideal : ndarray, shape (r, 2)
        Undistorted normalised image coordinates of each ray's blob.
    uv_px : ndarray, shape (r, 2)
        The blob centres.
    """

    cameras: list
    R_cam_world: np.ndarray
    t_cam_world: np.ndarray
    centres_world: np.ndarray
    ray_camera: np.ndarray
    rays_world: np.ndarray
    xy_ideal: np.ndarray
    uv_px: np.ndarray

    @property
    def focal_px(self) -> np.ndarray:
        """Each camera's mean focal length ``(fx + fy) / 2``, px, shape (c,)."""
        return 0.5 * (self._lens[:, 0] + self._lens[:, 1])

    @cached_property
    def _lens(self) -> np.ndarray:
        """Each camera's ``fx, fy, cx, cy`` and 14 distortion terms, shape (c, 18); `views_of_steps` sets it."""
        return _lens_table(self.cameras)


_LENS_COLUMNS = 4 + 14


def _lens_table(cameras: Sequence[RigCamera]) -> np.ndarray:
    """Rows ``fx, fy, cx, cy`` and OpenCV's 14 distortion coefficients
    ``k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y`` (zero where a lens has
    fewer), the model of :func:`mocaptools.camera.project`; shape (c, 18)."""
    return np.array([[c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx, c.intrinsics.cy, *c.intrinsics.dist14]
                     for c in cameras], dtype=float).reshape(-1, _LENS_COLUMNS)


def make_views(cameras: Sequence[RigCamera], pan_rad: Sequence[float], tilt_rad: Sequence[float],
               uv_px: Sequence[np.ndarray]) -> StepViews:
    """Camera poses and world rays of one time step.

    Parameters
    ----------
    cameras : sequence of RigCamera
    pan_rad, tilt_rad : sequence of float
        Each camera's stage angles at its frame's stamp (joint gains applied).
    uv_px : sequence of ndarray, shape (k_i, 2)
        Each camera's blob centres.
    """
    return views_of_steps([list(zip(cameras, pan_rad, tilt_rad, uv_px))])[0]


def views_of_steps(steps: Sequence[Sequence[tuple]]) -> list[StepViews]:
    """`make_views` for consecutive time steps at once, several times faster per step.

    Each camera's poses and rays for all the steps come from one vectorised
    call of its kinematics and its lens model.

    Parameters
    ----------
    steps : sequence of sequences of ``(RigCamera, pan_rad, tilt_rad, uv_px)``
        Per time step, per camera seen in it: the camera, its angles and its
        blob centres, shape (k, 2).

    Returns
    -------
    list of StepViews
        One per step.
    """
    frames = [frame for step in steps for frame in step]
    n_frames = len(frames)
    uvs = [np.asarray(f[3], dtype=float).reshape(-1, 2) for f in frames]
    counts = np.array([len(uv) for uv in uvs], dtype=np.int64)
    ray_start = np.concatenate([[0], np.cumsum(counts)])
    uv_all = np.concatenate(uvs) if uvs else np.zeros((0, 2))
    frame_of_ray = np.repeat(np.arange(n_frames), counts)
    by_camera: dict[str, list[int]] = {}
    for k, frame in enumerate(frames):
        by_camera.setdefault(frame[0].id, []).append(k)
    group_of_frame = np.empty(n_frames, dtype=np.int64)
    for g, ks in enumerate(by_camera.values()):
        group_of_frame[ks] = g
    group_of_ray = group_of_frame[frame_of_ray]
    R_wc = np.empty((n_frames, 3, 3))
    t_wc = np.empty((n_frames, 3))
    lens = np.empty((n_frames, _LENS_COLUMNS))
    rays_cam = np.empty((len(uv_all), 3))
    for g, ks in enumerate(by_camera.values()):
        cam = frames[ks[0]][0]
        ks = np.array(ks)
        R_wc[ks], t_wc[ks] = cam.world_from_cam(np.array([frames[k][1] for k in ks], dtype=float),
                                                 np.array([frames[k][2] for k in ks], dtype=float))
        lens[ks] = _lens_table([cam])
        rows = group_of_ray == g
        rays_cam[rows] = _camera.unproject(uv_all[rows], cam.intrinsics)
    rays_world = np.einsum("nij,nj->ni", R_wc[frame_of_ray], rays_cam)
    xy_ideal = rays_cam[:, :2] / rays_cam[:, 2:3]
    R_cw = np.ascontiguousarray(np.swapaxes(R_wc, 1, 2))
    t_cw = -np.einsum("nij,nj->ni", R_cw, t_wc)
    out, f0 = [], 0
    for step in steps:
        f1 = f0 + len(step)
        r0, r1 = ray_start[f0], ray_start[f1]
        views = StepViews([f[0] for f in step], R_cw[f0:f1], t_cw[f0:f1], t_wc[f0:f1],
                          frame_of_ray[r0:r1] - f0, rays_world[r0:r1], xy_ideal[r0:r1], uv_all[r0:r1])
        object.__setattr__(views, "_lens", lens[f0:f1])      # the cached_property, filled for the batch
        out.append(views)
        f0 = f1
    return out


@dataclass(frozen=True)
class Points:
    """Triangulated points of one time step."""

    xyz: np.ndarray            # (p, 3) world, metres
    n_views: np.ndarray        # (p,)
    residual_px: np.ndarray    # (p,) RMS reprojection distance over the views
    rays: list                 # p arrays of the ray indices used

    def __len__(self) -> int:
        return len(self.xyz)

    @classmethod
    def empty(cls) -> "Points":
        return cls(np.zeros((0, 3)), np.zeros(0, int), np.zeros(0), [])


# -- triangulation -------------------------------------------------------------------

def triangulate(views: StepViews, point_of: np.ndarray, ray_of: np.ndarray, n_points: int,
                iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate points from their views: DLT, then Gauss-Newton on the reprojection error.

    The error is measured in the ideal (undistorted) image, in pixels of each
    view's focal length.

    Parameters
    ----------
    views : StepViews
    point_of : ndarray, shape (n,)
        For each (point, view) pair, the point's index in ``range(n_points)``.
    ray_of : ndarray, shape (n,)
        The ray of each pair.
    n_points : int

    Returns
    -------
    xyz : ndarray, shape (n_points, 3)
    residual_px : ndarray, shape (n,)
        Each pair's distance in the ideal image, px (NaN behind a camera).
    """
    point_of = np.ascontiguousarray(point_of, dtype=np.int64)
    ray_of = np.ascontiguousarray(ray_of, dtype=np.int64)
    ray_camera = np.ascontiguousarray(views.ray_camera, dtype=np.int64)
    R_cw = np.ascontiguousarray(views.R_cam_world, dtype=float)
    t_cw = np.ascontiguousarray(views.t_cam_world, dtype=float)
    xy_ideal = np.ascontiguousarray(views.xy_ideal, dtype=float)
    focal = np.ascontiguousarray(views.focal_px, dtype=float)
    X = _triangulate_kernel(point_of, ray_of, int(n_points), ray_camera, R_cw, t_cw, xy_ideal, focal,
                            int(iterations))
    return X, _ideal_residuals_kernel(X, point_of, ray_of, ray_camera, R_cw, t_cw, xy_ideal, focal)


@njit(cache=True, nogil=True)
def solve3x3(A, b, out) -> bool:
    """``A x = b`` for a 3 x 3 system by Cramer's rule into ``out``; False (and
    ``out`` zero) when ``A`` is singular to working precision."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    scale = abs(A[0, 0]) + abs(A[1, 1]) + abs(A[2, 2])
    if not abs(det) > 1e-14 * scale ** 3:
        out[:] = 0.0
        return False
    c10 = A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]
    c11 = A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]
    c12 = A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]
    c20 = A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]
    c21 = A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]
    c22 = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    out[0] = (c00 * b[0] + c10 * b[1] + c20 * b[2]) / det
    out[1] = (c01 * b[0] + c11 * b[1] + c21 * b[2]) / det
    out[2] = (c02 * b[0] + c12 * b[1] + c22 * b[2]) / det
    return True


@njit(cache=True, nogil=True)
def _fill_symmetric(S, row, out):
    """The 3 x 3 symmetric matrix whose upper triangle is ``S[row]`` (``00 01 02 11 12 22``) into ``out``."""
    out[0, 0], out[0, 1], out[0, 2] = S[row, 0], S[row, 1], S[row, 2]
    out[1, 0], out[1, 1], out[1, 2] = S[row, 1], S[row, 3], S[row, 4]
    out[2, 0], out[2, 1], out[2, 2] = S[row, 2], S[row, 4], S[row, 5]


@njit(cache=True, nogil=True)
def _triangulate_kernel(point_of, ray_of, n_points, ray_camera, R_cw, t_cw, xy_ideal, focal, iterations):
    """The points of `triangulate`, shape (n_points, 3).

    The normal equations are symmetric, so only their upper triangles are
    accumulated (rows ``00 01 02 11 12 22``), in scalars: no array is made per view.
    """
    M = np.zeros((n_points, 6))            # the DLT's normal matrix, its 3 x 3 block ...
    m = np.zeros((n_points, 3))            # ... and its last column, less its corner
    for n in range(len(ray_of)):
        j = ray_of[n]
        c = ray_camera[j]
        i = point_of[n]
        for row in range(2):
            u = xy_ideal[j, row]
            a0 = u * R_cw[c, 2, 0] - R_cw[c, row, 0]
            a1 = u * R_cw[c, 2, 1] - R_cw[c, row, 1]
            a2 = u * R_cw[c, 2, 2] - R_cw[c, row, 2]
            a3 = u * t_cw[c, 2] - t_cw[c, row]
            M[i, 0] += a0 * a0
            M[i, 1] += a0 * a1
            M[i, 2] += a0 * a2
            M[i, 3] += a1 * a1
            M[i, 4] += a1 * a2
            M[i, 5] += a2 * a2
            m[i, 0] += a0 * a3
            m[i, 1] += a1 * a3
            m[i, 2] += a2 * a3
    X = np.zeros((n_points, 3))
    A3 = np.empty((3, 3))
    b3 = np.empty(3)
    for i in range(n_points):          # the DLT with the point's fourth coordinate 1
        _fill_symmetric(M, i, A3)
        b3[0], b3[1], b3[2] = -m[i, 0], -m[i, 1], -m[i, 2]
        solve3x3(A3, b3, X[i])
    step = np.empty(3)
    for _ in range(iterations):
        M[:] = 0.0                     # now J^T J ...
        m[:] = 0.0                     # ... and J^T r
        for n in range(len(ray_of)):
            j = ray_of[n]
            c = ray_camera[j]
            i = point_of[n]
            R = R_cw[c]
            xc = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t_cw[c, 0]
            yc = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t_cw[c, 1]
            zc = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t_cw[c, 2]
            x, y = xc / zc, yc / zc
            f = focal[c]
            rx, ry = f * (x - xy_ideal[j, 0]), f * (y - xy_ideal[j, 1])
            # d x / d Xc = (1/z) [[1, 0, -x], [0, 1, -y]], times R
            jx0 = f * (R[0, 0] - x * R[2, 0]) / zc
            jx1 = f * (R[0, 1] - x * R[2, 1]) / zc
            jx2 = f * (R[0, 2] - x * R[2, 2]) / zc
            jy0 = f * (R[1, 0] - y * R[2, 0]) / zc
            jy1 = f * (R[1, 1] - y * R[2, 1]) / zc
            jy2 = f * (R[1, 2] - y * R[2, 2]) / zc
            M[i, 0] += jx0 * jx0 + jy0 * jy0
            M[i, 1] += jx0 * jx1 + jy0 * jy1
            M[i, 2] += jx0 * jx2 + jy0 * jy2
            M[i, 3] += jx1 * jx1 + jy1 * jy1
            M[i, 4] += jx1 * jx2 + jy1 * jy2
            M[i, 5] += jx2 * jx2 + jy2 * jy2
            m[i, 0] += jx0 * rx + jy0 * ry
            m[i, 1] += jx1 * rx + jy1 * ry
            m[i, 2] += jx2 * rx + jy2 * ry
        for i in range(n_points):
            _fill_symmetric(M, i, A3)
            for k in range(3):
                A3[k, k] += 1e-9
            if solve3x3(A3, m[i], step):
                X[i, 0] -= step[0]
                X[i, 1] -= step[1]
                X[i, 2] -= step[2]
    return X


@njit(cache=True, nogil=True)
def _ideal_residuals_kernel(X, point_of, ray_of, ray_camera, R_cw, t_cw, xy_ideal, focal):
    """Each (point, view) pair's distance in the ideal image, px; NaN behind the camera."""
    residual = np.empty(len(ray_of))
    for n in range(len(ray_of)):
        j, i = ray_of[n], point_of[n]
        c = ray_camera[j]
        R, t = R_cw[c], t_cw[c]
        xc = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0]
        yc = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1]
        zc = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2]
        x, y = xc / zc, yc / zc
        residual[n] = math.hypot(focal[c] * (x - xy_ideal[j, 0]), focal[c] * (y - xy_ideal[j, 1])) \
            if zc > 0 else np.nan
    return residual


@njit(cache=True, nogil=True)
def _residuals_kernel(X, point_of, ray_of, ray_camera, R_cw, t_cw, lens, uv_px):
    """Distances (px) between each view's blob and the point projected through the full lens model.

    ``lens`` rows are ``fx, fy, cx, cy`` and the 14 distortion coefficients (`_lens_table`;
    OpenCV's model, as :func:`mocaptools.camera.project`); NaN for a point not in front
    of the camera.
    """
    out = np.empty(len(ray_of))
    for n in range(len(ray_of)):
        j, i = ray_of[n], point_of[n]
        c = ray_camera[j]
        R, t = R_cw[c], t_cw[c]
        xc = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0]
        yc = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1]
        zc = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2]
        if not zc > 0:
            out[n] = np.nan
            continue
        row = lens[c]
        xd, yd = distort_point_at(xc / zc, yc / zc, row, 4)
        fx, fy, cx, cy = row[0], row[1], row[2], row[3]
        out[n] = math.hypot(fx * xd + cx - uv_px[j, 0], fy * yd + cy - uv_px[j, 1])
    return out


# -- matching ------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _pairs_kernel(centres, rays, ray_camera, free, fresh, focal, gate_px, min_depth_m, n_cams):
    """Midpoints of pairs of free rays from different cameras that nearly meet, (m, 3);
    at least one of the two rays of each pair is ``fresh``.

    Two rays (camera centres ``Ca, Cb``, unit directions ``Da, Db``) meet
    closest at depths ``s, t`` along them; the pair is a candidate when both
    depths exceed ``min_depth_m`` and half the gap between the two closest
    points, seen from the nearer camera, is within ``gate_px``. Candidates come
    in the order of the camera pairs, then of the rays.
    """
    starts = np.zeros(n_cams + 1, dtype=np.int64)
    for j in range(len(ray_camera)):
        starts[ray_camera[j] + 1] += 1
    starts = np.cumsum(starts)                       # rays are sorted by camera
    n_max = 0
    for a in range(n_cams):
        for b in range(a + 1, n_cams):
            n_max += (starts[a + 1] - starts[a]) * (starts[b + 1] - starts[b])
    out = np.empty((n_max, 3))
    k = 0
    for a in range(n_cams):
        for b in range(a + 1, n_cams):
            wx, wy, wz = centres[a, 0] - centres[b, 0], centres[a, 1] - centres[b, 1], centres[a, 2] - centres[b, 2]
            for i in range(starts[a], starts[a + 1]):
                if not free[i]:
                    continue
                ax, ay, az = rays[i, 0], rays[i, 1], rays[i, 2]
                d = ax * wx + ay * wy + az * wz
                for j in range(starts[b], starts[b + 1]):
                    if not free[j] or not (fresh[i] or fresh[j]):
                        continue
                    bx, by, bz = rays[j, 0], rays[j, 1], rays[j, 2]
                    bb = ax * bx + ay * by + az * bz
                    denom = 1.0 - bb * bb
                    if not denom > 1e-9:
                        continue
                    e = bx * wx + by * wy + bz * wz
                    s = (bb * e - d) / denom
                    t = (e - bb * d) / denom
                    if not (s > min_depth_m and t > min_depth_m):
                        continue
                    pax, pay, paz = centres[a, 0] + s * ax, centres[a, 1] + s * ay, centres[a, 2] + s * az
                    pbx, pby, pbz = centres[b, 0] + t * bx, centres[b, 1] + t * by, centres[b, 2] + t * bz
                    gap = math.sqrt((pax - pbx) ** 2 + (pay - pby) ** 2 + (paz - pbz) ** 2)
                    if 0.5 * gap * max(focal[a] / s, focal[b] / t) < gate_px:
                        out[k, 0], out[k, 1], out[k, 2] = 0.5 * (pax + pbx), 0.5 * (pay + pby), 0.5 * (paz + pbz)
                        k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def _support_kernel(X, centres, rays, ray_camera, free, focal, gate_px, n_cams):
    """For every candidate and camera, the nearest free ray and its reprojection distance.

    The distance of a ray from a point is the angle between the ray and the
    direction to the point, in pixels of that camera (``tan * focal``); rays
    pointing away from the point do not count. Ties go to the first ray.

    Returns
    -------
    ray : ndarray, shape (m, c) int, -1 where no ray is within the gate
    dist : ndarray, shape (m, c)
    """
    m = len(X)
    ray = np.full((m, n_cams), -1, dtype=np.int64)
    dist = np.full((m, n_cams), np.inf)
    # a ray surely beyond the gate (a margin above it for rounding) is passed over without its
    # square root and division: only rays within the gate count, so the result is the same
    beyond = np.empty(n_cams)
    for c in range(n_cams):
        beyond[c] = (gate_px / focal[c]) ** 2 * (1.0 + 1e-6)
    v = np.empty((n_cams, 4))                        # the point from each camera, and its squared length
    for i in range(m):
        for c in range(n_cams):
            vx, vy, vz = X[i, 0] - centres[c, 0], X[i, 1] - centres[c, 1], X[i, 2] - centres[c, 2]
            v[c, 0], v[c, 1], v[c, 2], v[c, 3] = vx, vy, vz, vx * vx + vy * vy + vz * vz
        for j in range(len(rays)):
            if not free[j]:
                continue
            c = ray_camera[j]
            along = v[c, 0] * rays[j, 0] + v[c, 1] * rays[j, 1] + v[c, 2] * rays[j, 2]
            if not along > 0:
                continue
            across2 = v[c, 3] - along * along
            if across2 > beyond[c] * along * along:
                continue
            err = math.sqrt(max(across2, 0.0)) / along * focal[c]
            if err < dist[i, c]:
                dist[i, c] = err
                ray[i, c] = j
    for i in range(m):
        for c in range(n_cams):
            if not dist[i, c] < gate_px:
                ray[i, c] = -1
                dist[i, c] = np.inf
    return ray, dist


@njit(cache=True, nogil=True)
def _greedy_kernel(ray, dist, used, shared, own_needed, min_views):
    """Take candidates best first (most views, then smallest mean distance), each ray once.

    ``ray, dist`` are `_support_kernel`'s; ``used`` is updated in place. A
    candidate that lost views to a better one is re-ranked with what it has
    left. Rays marked in ``shared`` (taken by points already accepted) may be
    used again, by candidates that also claim at least ``own_needed`` rays of
    their own: two markers that overlap in one camera share its blob.

    Returns
    -------
    chosen : ndarray, shape (k, c) int
        Each accepted point's rays in camera order, then -1.
    n_views : ndarray, shape (k,) int
    """
    m, n_cams = ray.shape
    heap = [(0.0, 0.0, 0.0)]           # (-views, mean distance, candidate): the first is the best
    heap.pop()
    for i in range(m):
        n, total = 0, 0.0
        for c in range(n_cams):
            if ray[i, c] >= 0:
                n += 1
                total += dist[i, c]
        if n >= min_views:
            heap.append((-float(n), total / max(n, 1), float(i)))
    heapq.heapify(heap)
    chosen = np.full((m, n_cams), -1, dtype=np.int64)
    n_views = np.zeros(m, dtype=np.int64)
    k = 0
    free = np.empty(n_cams, dtype=np.int64)
    while len(heap):
        i = int(heapq.heappop(heap)[2])
        n_rays = n_free = n_own = 0
        for c in range(n_cams):
            j = ray[i, c]
            if j < 0:
                continue
            n_rays += 1
            if not used[j] or shared[j]:
                free[n_free] = j
                n_free += 1
                if not shared[j]:
                    n_own += 1
        if n_own < own_needed:
            continue
        if n_free < n_rays:
            if n_free >= min_views:
                total = 0.0
                for c in range(n_cams):
                    j = ray[i, c]
                    if j < 0:
                        continue
                    if used[j] and not shared[j]:
                        ray[i, c] = -1
                        dist[i, c] = np.inf
                    else:
                        total += dist[i, c]
                heapq.heappush(heap, (-float(n_free), total / max(n_free, 1), float(i)))
            continue
        for v in range(n_free):
            used[free[v]] = True
            chosen[k, v] = free[v]
        n_views[k] = n_free
        k += 1
    return chosen[:k], n_views[:k]


@njit(cache=True, nogil=True)
def _residual_limit(residual_px, ceiling_px, floor_px=0.05):
    """How far a view may lie from its point: six robust standard deviations of this step's
    residuals (the noise of detection and calibration), within ``[floor_px, ceiling_px]``."""
    finite = residual_px[np.isfinite(residual_px)]
    if len(finite) < 8:
        return ceiling_px
    sigma = 1.4826 * np.median(finite)
    return min(ceiling_px, max(6.0 * sigma, floor_px))


@njit(cache=True, nogil=True)
def _solve_points(which, view, ray_camera, R_cw, t_cw, xy_ideal, focal, lens, uv_px, xyz, res):
    """Triangulate the points ``which`` from their views into ``xyz``, their residuals into ``res``.

    ``view[p, c]`` is point ``p``'s ray in camera ``c`` (-1: none); ``res[p, c]``
    becomes that view's distance through the full lens (px; inf behind the
    camera, and where there is no view).
    """
    n_pairs = 0
    for w in range(len(which)):
        for c in range(view.shape[1]):
            if view[which[w], c] >= 0:
                n_pairs += 1
    point_of = np.empty(n_pairs, dtype=np.int64)
    ray_of = np.empty(n_pairs, dtype=np.int64)
    n = 0
    for w in range(len(which)):
        for c in range(view.shape[1]):
            if view[which[w], c] >= 0:
                point_of[n] = w
                ray_of[n] = view[which[w], c]
                n += 1
    X = _triangulate_kernel(point_of, ray_of, len(which), ray_camera, R_cw, t_cw, xy_ideal, focal, 4)
    pix = _residuals_kernel(X, point_of, ray_of, ray_camera, R_cw, t_cw, lens, uv_px)
    for w in range(len(which)):
        xyz[which[w]] = X[w]
        res[which[w]] = np.inf
    for n in range(n_pairs):
        p = which[point_of[n]]
        res[p, ray_camera[ray_of[n]]] = np.inf if np.isnan(pix[n]) else pix[n]


@njit(cache=True, nogil=True)
def _residuals_of(which, view, res):
    """The finite residuals of the views of the points ``which``, shape (n,)."""
    n = 0
    for w in range(len(which)):
        for c in range(view.shape[1]):
            if view[which[w], c] >= 0 and np.isfinite(res[which[w], c]):
                n += 1
    out = np.empty(n)
    n = 0
    for w in range(len(which)):
        for c in range(view.shape[1]):
            if view[which[w], c] >= 0 and np.isfinite(res[which[w], c]):
                out[n] = res[which[w], c]
                n += 1
    return out


@njit(cache=True, nogil=True)
def _rms(res, view, p):
    """The RMS residual of point ``p`` over its views and their number (NaN without views)."""
    total, n = 0.0, 0
    for c in range(view.shape[1]):
        if view[p, c] >= 0:
            total += res[p, c] ** 2
            n += 1
    return (math.sqrt(total / n) if n else np.nan), n


@njit(cache=True, nogil=True)
def _prune(which, view, xyz, res, alive, n_users, dropped, limit, leeway, min_views, ray_camera, R_cw, t_cw, xy_ideal,
           focal, lens, uv_px):
    """Check the points ``which`` against the residual ``limit``.

    While a point has a view beyond the limit and more than ``min_views``
    views, it loses the view whose removal leaves the smallest RMS residual
    (each leave-one-out solution is computed: a wrong ray pulls the least-squares
    point towards itself, so it need not be the view with the largest
    residual). A point whose RMS residual is beyond the limit, or with fewer
    than ``min_views`` views, is rejected. The rays of dropped views and
    rejected points are given back (``n_users``). Returns whether any was.
    """
    n_cams = view.shape[1]
    released = False
    cams = np.empty(n_cams, dtype=np.int64)
    for w in range(len(which)):
        p = which[w]
        if not alive[p]:
            continue
        while True:
            n, worst = 0, 0.0
            for c in range(n_cams):
                if view[p, c] >= 0:
                    cams[n] = c
                    n += 1
                    if not res[p, c] <= worst:
                        worst = res[p, c]
            if worst <= limit or n <= min_views:
                break
            # every solution without one of the views, as n points of n - 1 views
            point_of = np.empty(n * (n - 1), dtype=np.int64)
            ray_of = np.empty(n * (n - 1), dtype=np.int64)
            k = 0
            for left_out in range(n):
                for v in range(n):
                    if v != left_out:
                        point_of[k] = left_out
                        ray_of[k] = view[p, cams[v]]
                        k += 1
            X = _triangulate_kernel(point_of, ray_of, n, ray_camera, R_cw, t_cw, xy_ideal, focal, 4)
            pix = _residuals_kernel(X, point_of, ray_of, ray_camera, R_cw, t_cw, lens, uv_px)
            best, best_cost = 0, np.inf
            for left_out in range(n):
                cost = 0.0
                for k in range(left_out * (n - 1), (left_out + 1) * (n - 1)):
                    cost += pix[k] ** 2 if not np.isnan(pix[k]) else np.inf
                if cost < best_cost:
                    best, best_cost = left_out, cost
            c = cams[best]
            n_users[view[p, c]] -= 1
            dropped[view[p, c]] = True
            released = True
            view[p, c] = -1
            xyz[p] = X[best]
            res[p] = np.inf
            for k in range(best * (n - 1), (best + 1) * (n - 1)):
                res[p, ray_camera[ray_of[k]]] = np.inf if np.isnan(pix[k]) else pix[k]
        rms, n = _rms(res, view, p)
        if not (rms <= max(limit, leeway[p]) and n >= min_views):
            alive[p] = False
            for c in range(n_cams):
                if view[p, c] >= 0:
                    n_users[view[p, c]] -= 1
                    released = True
    return released


@njit(cache=True, nogil=True)
def _keep_own_rays(which, view, alive, n_users, dropped):
    """Reject the points ``which`` that hold fewer than two rays of their own: held by no
    other point and dropped by none (a point that shares a blob with another must be
    seen apart from it in two cameras)."""
    for w in range(len(which)):
        p = which[w]
        if not alive[p]:
            continue
        own = 0
        for c in range(view.shape[1]):
            if view[p, c] >= 0 and n_users[view[p, c]] == 1 and not dropped[view[p, c]]:
                own += 1
        if own < 2:
            alive[p] = False
            for c in range(view.shape[1]):
                if view[p, c] >= 0:
                    n_users[view[p, c]] -= 1


@njit(cache=True, nogil=True)
def _extend(which, view, xyz, alive, n_users, dropped, centres, rays, starts, focal, gate_px):
    """Give the points ``which``, in their cameras without a view, the nearest free ray
    within ``gate_px`` of the point (as `_support_kernel` measures), but for rays
    some point has dropped as beyond the residual limit. Returns the points that
    gained a view."""
    n_cams = view.shape[1]
    gained = np.zeros(len(which), dtype=np.bool_)
    for w in range(len(which)):
        p = which[w]
        if not alive[p]:
            continue
        for c in range(n_cams):
            if view[p, c] >= 0:
                continue
            vx, vy, vz = xyz[p, 0] - centres[c, 0], xyz[p, 1] - centres[c, 1], xyz[p, 2] - centres[c, 2]
            v2 = vx * vx + vy * vy + vz * vz
            nearest, best = -1, gate_px
            for j in range(starts[c], starts[c + 1]):
                if n_users[j] > 0 or dropped[j]:
                    continue
                along = vx * rays[j, 0] + vy * rays[j, 1] + vz * rays[j, 2]
                if not along > 0:
                    continue
                err = math.sqrt(max(v2 - along * along, 0.0)) / along * focal[c]
                if err < best:
                    nearest, best = j, err
            if nearest >= 0:
                view[p, c] = nearest
                n_users[nearest] += 1
                gained[w] = True
    return which[gained]


@njit(cache=True, nogil=True)
def _match_kernel(centres, rays, ray_camera, R_cw, t_cw, xy_ideal, uv_px, lens, predicted, min_views, gate_px,
                  ceiling_px, min_depth_m):
    """`match_and_triangulate` on arrays, its steps as the module docstring tells.

    Returns
    -------
    xyz : ndarray, shape (p, 3)
    n_views : ndarray, shape (p,) int
    residual_px : ndarray, shape (p,)
    rays : ndarray, shape (sum(n_views),) int
        The points' rays, point after point, each point's in camera order.
    """
    n_rays, n_cams = len(rays), len(centres)
    focal = 0.5 * (lens[:, 0] + lens[:, 1])
    starts = np.zeros(n_cams + 1, dtype=np.int64)
    for j in range(n_rays):
        starts[ray_camera[j] + 1] += 1
    starts = np.cumsum(starts)                       # rays are sorted by camera
    # the points found so far: each one's ray per camera (-1: none), position and residuals
    capacity = 8
    view = np.full((capacity, n_cams), -1, dtype=np.int64)
    xyz = np.zeros((capacity, 3))
    res = np.full((capacity, n_cams), np.inf)
    alive = np.zeros(capacity, dtype=np.bool_)
    leeway = np.zeros(capacity)                     # an RMS residual a point may have beyond the step's limit
    fallback = np.zeros(capacity, dtype=np.bool_)   # a predicted marker held back (beyond the limit)
    borrower = np.zeros(capacity, dtype=np.bool_)   # a point that may share rays with others
    n_points = 0
    n_users = np.zeros(n_rays, dtype=np.int64)      # how many points hold each ray
    dropped = np.zeros(n_rays, dtype=np.bool_)      # rays a point gave up as beyond the limit
    first = np.zeros(0)                             # the residuals of every point as first solved
    held = np.zeros(n_rays, dtype=np.bool_)         # rays held by a point during the first pass of pairs
    limit = ceiling_px
    released = False
    for stage in range(4):
        # 0: the predictions (seeds of two rays are enough: their point, triangulated,
        # gathers the rest); 1: pairs of free rays; 2: pairs of the rays given back
        # since; 3: pairs of free rays that may borrow a ray of a point (two markers
        # in line with one camera make one blob there)
        if stage == 0 and len(predicted) == 0:
            continue
        if stage == 2 and not released:
            continue
        free = n_users == 0
        if stage == 0:
            ray, dist = _support_kernel(predicted, centres, rays, ray_camera, free, focal, gate_px, n_cams)
            chosen, counts = _greedy_kernel(ray, dist, ~free, np.zeros(n_rays, dtype=np.bool_), 0,
                                            min(2, min_views))
        else:
            if stage == 3:
                if not (n_users > 0).any():
                    continue                         # no ray to borrow
                free = free & ~dropped               # a ray a point dropped is none of its own for a borrower
            # the second pass pairs only rays given back since the first: other pairs would be the same
            fresh = free & held if stage == 2 else free
            X = _pairs_kernel(centres, rays, ray_camera, free, fresh, focal, gate_px, min_depth_m, n_cams)
            if len(X) == 0:
                continue
            if stage < 3:
                ray, dist = _support_kernel(X, centres, rays, ray_camera, free, focal, gate_px, n_cams)
                chosen, counts = _greedy_kernel(ray, dist, ~free, np.zeros(n_rays, dtype=np.bool_), 0, min_views)
            else:
                ray, dist = _support_kernel(X, centres, rays, ray_camera, np.ones(n_rays, dtype=np.bool_), focal,
                                            gate_px, n_cams)
                chosen, counts = _greedy_kernel(ray, dist, ~free, ~free, 2, min_views)
        if len(counts) == 0:
            continue
        if n_points + len(counts) > capacity:
            capacity = 2 * (n_points + len(counts))
            view = np.concatenate((view, np.full((capacity - len(view), n_cams), -1, dtype=np.int64)))
            xyz = np.concatenate((xyz, np.zeros((capacity - len(xyz), 3))))
            res = np.concatenate((res, np.full((capacity - len(res), n_cams), np.inf)))
            alive = np.concatenate((alive, np.zeros(capacity - len(alive), dtype=np.bool_)))
            leeway = np.concatenate((leeway, np.zeros(capacity - len(leeway))))
            fallback = np.concatenate((fallback, np.zeros(capacity - len(fallback), dtype=np.bool_)))
            borrower = np.concatenate((borrower, np.zeros(capacity - len(borrower), dtype=np.bool_)))
        new = np.arange(n_points, n_points + len(counts))
        for i in range(len(counts)):
            p = n_points + i
            alive[p] = True
            for v in range(counts[i]):
                j = chosen[i, v]
                view[p, ray_camera[j]] = j
                n_users[j] += 1
        n_points += len(counts)
        if stage == 1:
            held |= n_users > 0
        _solve_points(new, view, ray_camera, R_cw, t_cw, xy_ideal, focal, lens, uv_px, xyz, res)
        first = np.concatenate((first, _residuals_of(new[counts >= min_views], view, res)))
        limit = _residual_limit(first, ceiling_px)
        # seeds of two rays wait for the views their point gathers
        full = new[counts >= min_views]
        released = _prune(full, view, xyz, res, alive, n_users, dropped, limit, leeway, min_views, ray_camera, R_cw,
                          t_cw, xy_ideal, focal, lens, uv_px)
        if stage < 3:
            # every view the triangulated points predict: the nearest free ray in their other cameras
            gained = _extend(new, view, xyz, alive, n_users, dropped, centres, rays, starts, focal, gate_px)
            if stage == 1:
                held |= n_users > 0
            if len(gained):
                _solve_points(gained, view, ray_camera, R_cw, t_cw, xy_ideal, focal, lens, uv_px, xyz, res)
            if len(gained) or len(full) < len(new):
                released |= _prune(new, view, xyz, res, alive, n_users, dropped, limit, leeway, min_views,
                                   ray_camera, R_cw, t_cw, xy_ideal, focal, lens, uv_px)
        else:
            borrower[new] = True
            _keep_own_rays(new, view, alive, n_users, dropped)
        if stage == 0:
            # a predicted marker beyond the limit (a blob off by more than the noise) comes back
            # at the end, if no point has taken any of its rays by then
            for p in new:
                rms, n = _rms(res, view, p)
                fallback[p] = not alive[p] and rms <= ceiling_px and n >= min_views
    for p in range(n_points):
        if fallback[p]:
            free = True
            for c in range(n_cams):
                if view[p, c] >= 0 and n_users[view[p, c]] > 0:
                    free = False
            if free:
                alive[p] = True
                leeway[p] = ceiling_px
                for c in range(n_cams):
                    if view[p, c] >= 0:
                        n_users[view[p, c]] += 1
    if n_points:
        _prune(np.arange(n_points), view, xyz, res, alive, n_users, dropped, limit, leeway, min_views, ray_camera, R_cw,
               t_cw, xy_ideal, focal, lens, uv_px)
        _keep_own_rays(np.flatnonzero(borrower[:n_points]), view, alive, n_users, dropped)
    n_kept, n_kept_rays = 0, 0
    for p in range(n_points):
        if alive[p]:
            n_kept += 1
            for c in range(n_cams):
                if view[p, c] >= 0:
                    n_kept_rays += 1
    out_xyz = np.empty((n_kept, 3))
    out_n = np.empty(n_kept, dtype=np.int64)
    out_rms = np.empty(n_kept)
    out_rays = np.empty(n_kept_rays, dtype=np.int64)
    k = n = 0
    for p in range(n_points):
        if not alive[p]:
            continue
        out_xyz[k] = xyz[p]
        out_rms[k], out_n[k] = _rms(res, view, p)
        for c in range(n_cams):
            if view[p, c] >= 0:
                out_rays[n] = view[p, c]
                n += 1
        k += 1
    return out_xyz, out_n, out_rms, out_rays


def match_and_triangulate(views: StepViews, *, min_views: int = 3, gate_px: float = 1.0,
                          predicted_world: Optional[np.ndarray] = None,
                          max_residual_px: Optional[float] = None) -> Points:
    """Match the unlabeled rays of one time step across cameras and triangulate.

    Parameters
    ----------
    views : StepViews
    min_views : int
        The fewest cameras a point must be seen by.
    gate_px : float
        The largest reprojection distance for a ray to count as a view of a point.
    predicted_world : ndarray, shape (q, 3), optional
        Where markers of the previous frames are expected now; their views are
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
    xyz, n_views, residual, rays = _match_kernel(
        _floats(views.centres_world), _floats(views.rays_world), np.ascontiguousarray(views.ray_camera, np.int64),
        _floats(views.R_cam_world), _floats(views.t_cam_world), _floats(views.xy_ideal), _floats(views.uv_px),
        _floats(views._lens), predicted, int(min_views), float(gate_px),
        float(gate_px if max_residual_px is None else max_residual_px), _MIN_DEPTH_M)
    if len(xyz) == 0:
        return Points.empty()
    ends = np.cumsum(n_views).tolist()
    return Points(xyz, n_views, residual, [rays[e - n:e] for e, n in zip(ends, n_views.tolist())])


_NO_POINTS = np.zeros((0, 3))
_MIN_DEPTH_M = 0.3                # the nearest a pair of rays may meet in front of a camera


def _floats(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=float)


def predict_positions(previous: np.ndarray, before: np.ndarray, max_step_m: float = 0.03) -> np.ndarray:
    """Where the points of the previous time step are expected now (constant velocity).

    Each previous point is paired with the nearest point of the step before it,
    within ``max_step_m``; unpaired points are predicted to stay where they were.

    Parameters
    ----------
    previous : ndarray, shape (p, 3)
    before : ndarray, shape (q, 3)

    Returns
    -------
    ndarray, shape (p, 3)
    """
    previous = np.ascontiguousarray(previous, dtype=float).reshape(-1, 3)
    before = np.ascontiguousarray(before, dtype=float).reshape(-1, 3)
    if len(previous) == 0 or len(before) == 0:
        return previous.copy()
    return _predict_kernel(previous, before, float(max_step_m))


@njit(cache=True, nogil=True)
def _predict_kernel(previous, before, max_step_m):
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
    """

    def __init__(self, min_views: int = 3, gate_px: float = 1.0):
        self.min_views = int(min_views)
        self.gate_px = float(gate_px)
        self.previous = self.before = np.zeros((0, 3))

    def __call__(self, views: StepViews) -> Points:
        """The points of the next time step."""
        points = match_and_triangulate(views, min_views=self.min_views, gate_px=self.gate_px,
                                       predicted_world=predict_positions(self.previous, self.before))
        self.previous, self.before = points.xyz, self.previous
        return points
