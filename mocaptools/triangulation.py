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
   cameras that agree, then the mean distance. Where the markers of the
   previous frames are predicted to be now (constant velocity), those
   predictions are the first candidates; only the rays they leave over are
   intersected pair by pair, which keeps matching fast and ghosts rare.
3. *Greedy selection.* The best candidate takes its rays; candidates that
   relied on a taken ray lose that view and are re-ranked. A candidate is
   accepted while it keeps at least ``min_views`` views. Because real markers
   are seen by more cameras than chance intersections, and every ray is used
   once, ghosts (points from wrongly matched rays) need three chance agreements
   and stay rare. Two markers in line with one camera make one blob there: in a
   last pass, pairs of the rays still free may borrow a taken ray, so the
   marker behind keeps that view.

Triangulation
-------------
The linear (DLT) solution of each accepted point's views starts Gauss-Newton
iterations on the reprojection error in the ideal (undistorted) image, each view
weighted by its focal length, for all points of the step at once. Residuals
are then measured through the full lens model; the step's own residuals set the
scale of the noise, and a view beyond six robust standard deviations is dropped
(while enough views remain) and a point whose RMS residual is beyond it is
rejected: a ray of a neighbouring marker that slipped into a point shows there.
Each point is solved from its own views alone, so after a drop only the points
that lost a view are triangulated again.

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
        """Each camera's ``fx, fy, cx, cy, k1, k2, p1, p2, k3``, shape (c, 9); `views_of_steps` sets it."""
        return _lens_table(self.cameras)


def _lens_table(cameras: Sequence[RigCamera]) -> np.ndarray:
    """Rows ``fx, fy, cx, cy, k1, k2, p1, p2, k3`` (OpenCV's model, as :func:`mocaptools.camera.project`)."""
    return np.array([[c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx, c.intrinsics.cy, *c.intrinsics.dist]
                     for c in cameras], dtype=float).reshape(-1, 9)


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
    lens = np.empty((n_frames, 9))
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
def _solve3(A, b, out) -> bool:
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
        _solve3(A3, b3, X[i])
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
            if _solve3(A3, m[i], step):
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

    ``lens`` rows are ``fx, fy, cx, cy, k1, k2, p1, p2, k3`` (OpenCV's model, as
    :func:`mocaptools.camera.project`); NaN for a point not in front of the camera.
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
        x, y = xc / zc, yc / zc
        fx, fy, cx, cy, k1, k2, p1, p2, k3 = lens[c]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        out[n] = math.hypot(fx * xd + cx - uv_px[j, 0], fy * yd + cy - uv_px[j, 1])
    return out


# -- matching ------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _pairs_kernel(centres, rays, ray_camera, free, focal, gate_px, min_depth_m, n_cams):
    """Midpoints of pairs of free rays from different cameras that nearly meet, (m, 3).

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
                    if not free[j]:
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
def _match_kernel(centres, rays, ray_camera, R_cw, t_cw, xy_ideal, uv_px, lens, predicted, min_views, gate_px,
                  ceiling_px, min_depth_m):
    """`match_and_triangulate` on arrays, its steps as the module docstring tells.

    Returns
    -------
    xyz : ndarray, shape (p, 3)
    n_views : ndarray, shape (p,) int
    residual_px : ndarray, shape (p,)
    rays : ndarray, shape (sum(n_views),) int
        The points' rays, point after point.
    """
    n_rays, n_cams = len(rays), len(centres)
    focal = 0.5 * (lens[:, 0] + lens[:, 1])
    used = np.zeros(n_rays, dtype=np.bool_)
    no_ray = np.zeros(n_rays, dtype=np.bool_)
    nothing = (np.full((0, n_cams), -1, dtype=np.int64), np.zeros(0, dtype=np.int64))
    by_prediction = pairwise = overlapping = nothing
    if len(predicted):
        # first the markers expected from the previous frames, then what is left
        ray, dist = _support_kernel(predicted, centres, rays, ray_camera, ~used, focal, gate_px, n_cams)
        by_prediction = _greedy_kernel(ray, dist, used, no_ray, 0, min_views)
    X = _pairs_kernel(centres, rays, ray_camera, ~used, focal, gate_px, min_depth_m, n_cams)
    if len(X):
        ray, dist = _support_kernel(X, centres, rays, ray_camera, ~used, focal, gate_px, n_cams)
        pairwise = _greedy_kernel(ray, dist, used, no_ray, 0, min_views)
        # a marker hidden behind another in one camera shares that camera's blob
        X = _pairs_kernel(centres, rays, ray_camera, ~used, focal, gate_px, min_depth_m, n_cams)
        if len(X) and used.any():
            shared = used.copy()
            ray, dist = _support_kernel(X, centres, rays, ray_camera, ~no_ray, focal, gate_px, n_cams)
            overlapping = _greedy_kernel(ray, dist, used, shared, 2, min_views)
    chosen = np.concatenate((by_prediction[0], pairwise[0], overlapping[0]))
    counts = np.concatenate((by_prediction[1], pairwise[1], overlapping[1]))
    n_points = len(counts)

    # triangulate all chosen points at once; drop views that stand out; keep the good points.
    # A point is triangulated from its own views alone, so after a drop only the points that
    # lost a view are triangulated again.
    xyz = np.zeros((n_points, 3))
    res = np.full((n_points, n_cams), np.inf)        # each view's residual, px (inf behind the camera)
    again = np.ones(n_points, dtype=np.bool_)
    limit = ceiling_px
    for attempt in range(3):
        which = np.flatnonzero(again)
        n_pairs = 0
        for k in which:
            n_pairs += counts[k]
        point_of = np.empty(n_pairs, dtype=np.int64)
        ray_of = np.empty(n_pairs, dtype=np.int64)
        n = 0
        for w in range(len(which)):
            for v in range(counts[which[w]]):
                point_of[n] = w
                ray_of[n] = chosen[which[w], v]
                n += 1
        X = _triangulate_kernel(point_of, ray_of, len(which), ray_camera, R_cw, t_cw, xy_ideal, focal, 4)
        pix = _residuals_kernel(X, point_of, ray_of, ray_camera, R_cw, t_cw, lens, uv_px)
        n = 0
        for w in range(len(which)):
            k = which[w]
            xyz[k] = X[w]
            for v in range(counts[k]):
                res[k, v] = np.inf if np.isnan(pix[n]) else pix[n]
                n += 1
        n_all = 0
        for k in range(n_points):
            n_all += counts[k]
        every = np.empty(n_all)
        n = 0
        for k in range(n_points):
            for v in range(counts[k]):
                every[n] = res[k, v]
                n += 1
        limit = _residual_limit(every, ceiling_px)
        if attempt == 2:
            break
        again[:] = False
        for k in range(n_points):
            if counts[k] == 0 or not counts[k] > min_views:
                continue
            worst = 0
            for v in range(1, counts[k]):
                if res[k, v] > res[k, worst]:
                    worst = v
            if not res[k, worst] <= limit:
                for v in range(worst, counts[k] - 1):
                    chosen[k, v] = chosen[k, v + 1]
                counts[k] -= 1
                chosen[k, counts[k]] = -1
                again[k] = True
        if not again.any():
            break
    ok = np.zeros(n_points, dtype=np.bool_)
    rms = np.empty(n_points)
    n_kept_rays = 0
    for k in range(n_points):
        total = 0.0
        for v in range(counts[k]):
            total += res[k, v] ** 2
        rms[k] = math.sqrt(total / counts[k]) if counts[k] > 0 else np.nan
        ok[k] = np.isfinite(rms[k]) and rms[k] <= limit and counts[k] >= min_views
        if ok[k]:
            n_kept_rays += counts[k]
    kept_rays = np.empty(n_kept_rays, dtype=np.int64)
    n = 0
    for k in range(n_points):
        if ok[k]:
            kept_rays[n:n + counts[k]] = chosen[k, :counts[k]]
            n += counts[k]
    return xyz[ok], counts[ok], rms[ok], kept_rays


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
        gathered first, before the rest are matched pair by pair.
    max_residual_px : float, optional
        The largest residual accepted (default ``gate_px``). Within it, a view
        farther from its point than six robust standard deviations of the
        step's residuals is dropped (while ``min_views`` remain), and a point
        whose RMS residual exceeds that is rejected.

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
