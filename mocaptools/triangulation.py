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
weighted by its focal length, vectorised over all points of the step. Residuals
are then measured through the full lens model; the step's own residuals set the
scale of the noise, and a view beyond six robust standard deviations is dropped
(while enough views remain) and a point whose RMS residual is beyond it is
rejected: a ray of a neighbouring marker that slipped into a point shows there.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Optional, Sequence

import math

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
        return np.array([0.5 * (c.intrinsics.fx + c.intrinsics.fy) for c in self.cameras])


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
    counts = np.array([len(uv) for uv in uvs], dtype=int)
    ray_start = np.concatenate([[0], np.cumsum(counts)])
    uv_all = np.concatenate(uvs) if uvs else np.zeros((0, 2))
    frame_of_ray = np.repeat(np.arange(n_frames), counts)
    R_wc = np.empty((n_frames, 3, 3))
    t_wc = np.empty((n_frames, 3))
    rays_cam = np.empty((len(uv_all), 3))
    by_camera: dict[str, list[int]] = {}
    for k, frame in enumerate(frames):
        by_camera.setdefault(frame[0].id, []).append(k)
    for ks in by_camera.values():
        cam = frames[ks[0]][0]
        ks = np.array(ks)
        R_wc[ks], t_wc[ks] = cam.world_from_cam(np.array([frames[k][1] for k in ks], dtype=float),
                                                 np.array([frames[k][2] for k in ks], dtype=float))
        rows = np.isin(frame_of_ray, ks)
        rays_cam[rows] = _camera.unproject(uv_all[rows], cam.intrinsics)
    rays_world = np.einsum("nij,nj->ni", R_wc[frame_of_ray], rays_cam)
    xy_ideal = rays_cam[:, :2] / rays_cam[:, 2:3]
    R_cw = np.ascontiguousarray(np.swapaxes(R_wc, 1, 2))
    t_cw = -np.einsum("nij,nj->ni", R_cw, t_wc)
    out, f0 = [], 0
    for step in steps:
        f1 = f0 + len(step)
        r0, r1 = ray_start[f0], ray_start[f1]
        out.append(StepViews([f[0] for f in step], R_cw[f0:f1], t_cw[f0:f1], t_wc[f0:f1],
                             frame_of_ray[r0:r1] - f0, rays_world[r0:r1], xy_ideal[r0:r1], uv_all[r0:r1]))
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
    return _triangulate_kernel(np.asarray(point_of, dtype=np.int64), np.asarray(ray_of, dtype=np.int64),
                               int(n_points), views.ray_camera.astype(np.int64), views.R_cam_world,
                               views.t_cam_world, views.xy_ideal, views.focal_px, int(iterations))


@njit(cache=True, nogil=True)
def _reprojection(R, t, X, x_obs, y_obs, f):
    """A view's ideal-image residual (px), its Jacobian (2, 3) w.r.t. the point, and the depth."""
    xc = R[0, 0] * X[0] + R[0, 1] * X[1] + R[0, 2] * X[2] + t[0]
    yc = R[1, 0] * X[0] + R[1, 1] * X[1] + R[1, 2] * X[2] + t[1]
    zc = R[2, 0] * X[0] + R[2, 1] * X[1] + R[2, 2] * X[2] + t[2]
    x, y = xc / zc, yc / zc
    J = np.empty((2, 3))
    for k in range(3):      # d x / d Xc = (1/z) [[1, 0, -x], [0, 1, -y]], times R
        J[0, k] = f * (R[0, k] - x * R[2, k]) / zc
        J[1, k] = f * (R[1, k] - y * R[2, k]) / zc
    return f * (x - x_obs), f * (y - y_obs), J, zc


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
def _triangulate_kernel(point_of, ray_of, n_points, ray_camera, R_cw, t_cw, xy_ideal, focal, iterations):
    M = np.zeros((n_points, 4, 4))
    a = np.empty(4)
    for n in range(len(ray_of)):
        j = ray_of[n]
        c = ray_camera[j]
        for row in range(2):
            for k in range(3):
                a[k] = xy_ideal[j, row] * R_cw[c, 2, k] - R_cw[c, row, k]
            a[3] = xy_ideal[j, row] * t_cw[c, 2] - t_cw[c, row]
            M[point_of[n]] += np.outer(a, a)
    X = np.zeros((n_points, 3))
    for i in range(n_points):          # the DLT with the point's fourth coordinate 1
        _solve3(M[i, :3, :3], -M[i, :3, 3], X[i])
    for _ in range(iterations):
        A = np.zeros((n_points, 3, 3))
        g = np.zeros((n_points, 3))
        for n in range(len(ray_of)):
            j = ray_of[n]
            c = ray_camera[j]
            i = point_of[n]
            rx, ry, J, _ = _reprojection(R_cw[c], t_cw[c], X[i], xy_ideal[j, 0], xy_ideal[j, 1], focal[c])
            A[i] += J.T @ J
            g[i] += J[0] * rx + J[1] * ry
        step = np.empty(3)
        for i in range(n_points):
            for k in range(3):
                A[i, k, k] += 1e-9
            if _solve3(A[i], g[i], step):
                X[i] -= step
    residual = np.empty(len(ray_of))
    for n in range(len(ray_of)):
        j = ray_of[n]
        c = ray_camera[j]
        rx, ry, _, z = _reprojection(R_cw[c], t_cw[c], X[point_of[n]], xy_ideal[j, 0], xy_ideal[j, 1], focal[c])
        residual[n] = math.hypot(rx, ry) if z > 0 else np.nan
    return X, residual


def _pixel_residuals(views: StepViews, X: np.ndarray, point_of: np.ndarray, ray_of: np.ndarray) -> np.ndarray:
    """Distances between each view's blob and the point projected through the full lens model."""
    lens = np.array([[c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx, c.intrinsics.cy, *c.intrinsics.dist]
                     for c in views.cameras]).reshape(-1, 9)
    return _residuals_kernel(np.ascontiguousarray(X, dtype=float), point_of.astype(np.int64),
                             ray_of.astype(np.int64), views.ray_camera.astype(np.int64), views.R_cam_world,
                             views.t_cam_world, lens, views.uv_px)


@njit(cache=True, nogil=True)
def _residuals_kernel(X, point_of, ray_of, ray_camera, R_cw, t_cw, lens, uv_px):
    """`_pixel_residuals`; ``lens`` rows are ``fx, fy, cx, cy, k1, k2, p1, p2, k3`` (OpenCV's model, as
    :func:`mocaptools.camera.project`); NaN for a point not in front of the camera."""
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

def _pair_candidates(views: StepViews, gate_px: float, free: np.ndarray, min_depth_m: float = 0.3) -> np.ndarray:
    """Midpoints of pairs of free rays from different cameras that nearly meet, (m, 3).

    Two rays (camera centres ``Ca, Cb``, unit directions ``Da, Db``) meet
    closest at depths ``s, t`` along them; the pair is a candidate when both
    depths exceed ``min_depth_m`` and half the gap between the two closest
    points, seen from the nearer camera, is within ``gate_px``. Candidates come
    in the order of the camera pairs, then of the rays.
    """
    return _pairs_kernel(views.centres_world, views.rays_world, views.ray_camera.astype(np.int64), free,
                         views.focal_px, float(gate_px), float(min_depth_m), len(views.cameras))


@njit(cache=True, nogil=True)
def _pairs_kernel(centres, rays, ray_camera, free, focal, gate_px, min_depth_m, n_cams):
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


def _support(views: StepViews, X: np.ndarray, gate_px: float, free: np.ndarray):
    """For every candidate and camera, the nearest free ray and its reprojection distance.

    The distance of a ray from a point is the angle between the ray and the
    direction to the point, in pixels of that camera (``tan * focal``); rays
    pointing away from the point do not count. Ties go to the first ray.

    Returns
    -------
    ray : ndarray, shape (m, c) int, -1 where no ray is within the gate
    dist : ndarray, shape (m, c)
    """
    return _support_kernel(np.ascontiguousarray(X, dtype=float), views.centres_world, views.rays_world,
                           views.ray_camera.astype(np.int64), free, views.focal_px, float(gate_px),
                           len(views.cameras))


@njit(cache=True, nogil=True)
def _support_kernel(X, centres, rays, ray_camera, free, focal, gate_px, n_cams):
    m = len(X)
    ray = np.full((m, n_cams), -1, dtype=np.int64)
    dist = np.full((m, n_cams), np.inf)
    for i in range(m):
        for j in range(len(rays)):
            if not free[j]:
                continue
            c = ray_camera[j]
            vx, vy, vz = X[i, 0] - centres[c, 0], X[i, 1] - centres[c, 1], X[i, 2] - centres[c, 2]
            along = vx * rays[j, 0] + vy * rays[j, 1] + vz * rays[j, 2]
            if not along > 0:
                continue
            err = math.sqrt(max(vx * vx + vy * vy + vz * vz - along * along, 0.0)) / along * focal[c]
            if err < dist[i, c]:
                dist[i, c] = err
                ray[i, c] = j
    for i in range(m):
        for c in range(n_cams):
            if not dist[i, c] < gate_px:
                ray[i, c] = -1
                dist[i, c] = np.inf
    return ray, dist


def _greedy(ray: np.ndarray, dist: np.ndarray, used: np.ndarray, min_views: int,
            shared: Optional[np.ndarray] = None) -> list[np.ndarray]:
    """Take candidates best first (most views, then smallest mean distance), each ray once.

    ``used`` is updated in place. A candidate that lost views to a better one is
    re-ranked with what it has left. Rays marked in ``shared`` (taken by points
    already accepted) may be used again, by candidates that also claim at least
    two rays of their own: two markers that overlap in one camera share its blob.
    """
    if shared is None:
        shared = np.zeros_like(used)
    own_needed = 2 if shared.any() else 0
    n_views = (ray >= 0).sum(axis=1)
    mean = np.where(ray >= 0, dist, 0).sum(axis=1) / np.maximum(n_views, 1)
    heap = [(-int(n_views[i]), float(mean[i]), int(i)) for i in np.flatnonzero(n_views >= min_views)]
    heapq.heapify(heap)
    chosen = []
    while heap:
        _, _, i = heapq.heappop(heap)
        rays_i = ray[i][ray[i] >= 0]
        free = rays_i[~used[rays_i] | shared[rays_i]]
        if np.count_nonzero(~shared[free]) < own_needed:
            continue
        if len(free) < len(rays_i):
            if len(free) >= min_views:
                keep = np.isin(ray[i], free)
                ray[i][~keep] = -1
                dist[i][~keep] = np.inf
                heapq.heappush(heap, (-len(free), float(dist[i][keep].mean()), int(i)))
            continue
        used[free] = True
        chosen.append(free)
    return chosen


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
    used = np.zeros(len(views.rays_world), bool)
    chosen: list[np.ndarray] = []
    if predicted_world is not None and len(predicted_world):
        # first the markers expected from the previous frames, then what is left
        pred = np.asarray(predicted_world, float).reshape(-1, 3)
        chosen += _greedy(*_support(views, pred, gate_px, ~used), used, min_views)
    X = _pair_candidates(views, gate_px, ~used)
    if len(X):
        chosen += _greedy(*_support(views, X, gate_px, ~used), used, min_views)
        # a marker hidden behind another in one camera shares that camera's blob
        X = _pair_candidates(views, gate_px, ~used)
        if len(X) and used.any():
            shared = used.copy()
            everything = np.ones_like(used)
            chosen += _greedy(*_support(views, X, gate_px, everything), used, min_views, shared=shared)
    if not chosen:
        return Points.empty()

    # triangulate all chosen points at once; drop views that stand out; keep the good points
    for attempt in range(3):
        counts = np.array([len(r) for r in chosen])
        point_of = np.repeat(np.arange(len(chosen)), counts)
        ray_of = np.concatenate(chosen)
        xyz, _ = triangulate(views, point_of, ray_of, len(chosen))
        pix = _pixel_residuals(views, xyz, point_of, ray_of)
        limit = _residual_limit(pix, gate_px if max_residual_px is None else max_residual_px)
        res = np.where(np.isnan(pix), np.inf, pix)
        starts = np.cumsum(counts) - counts
        drop = np.flatnonzero((counts > min_views) & ~(np.maximum.reduceat(res, starts) <= limit))
        if len(drop) == 0 or attempt == 2:
            break
        for k in drop:
            chosen[k] = np.delete(chosen[k], int(np.argmax(res[starts[k]:starts[k] + counts[k]])))
    rms = np.sqrt(np.bincount(point_of, res ** 2, minlength=len(chosen)) / counts)
    ok = np.isfinite(rms) & (rms <= limit) & (counts >= min_views)
    return Points(xyz[ok], counts[ok], rms[ok], [r for r, k in zip(chosen, ok) if k])


def _residual_limit(residual_px: np.ndarray, ceiling_px: float, floor_px: float = 0.05) -> float:
    """How far a view may lie from its point: six robust standard deviations of this step's
    residuals (the noise of detection and calibration), within ``[floor_px, ceiling_px]``."""
    finite = residual_px[np.isfinite(residual_px)]
    if len(finite) < 8:
        return ceiling_px
    sigma = 1.4826 * float(np.median(finite))
    return float(min(ceiling_px, max(6.0 * sigma, floor_px)))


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
    previous = np.asarray(previous, float).reshape(-1, 3)
    before = np.asarray(before, float).reshape(-1, 3)
    if len(previous) == 0 or len(before) == 0:
        return previous.copy()
    D = np.linalg.norm(previous[:, None, :] - before[None, :, :], axis=2)
    j = np.argmin(D, axis=1)
    paired = D[np.arange(len(previous)), j] < max_step_m
    out = previous.copy()
    out[paired] += previous[paired] - before[j[paired]]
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

