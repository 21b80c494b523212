"""Points from their views: least squares in the image, and the residuals.

Each point is seen by rays of some cameras of one time step (a
:class:`mocaptools.triangulation.views.StepViews`). Its linear (DLT) solution starts
Gauss-Newton iterations on the reprojection error in the ideal (undistorted)
image, each view weighted by its camera's focal length (:func:`triangulate`,
:func:`triangulate_pairs`); the residuals are measured there
(:func:`ideal_residuals`) or through the full lens model
(:func:`lens_residuals`). The 3 x 3 normal equations are solved by Cramer's rule
(:func:`solve3x3`), in scalars, so that the compiled kernels make no array per
view.

This module owns those solvers; which rays make a point is the matcher's
(:mod:`mocaptools.triangulation.matching`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..camera import distort_point_at
from .views import StepViews

__all__ = ["triangulate", "solve3x3", "triangulate_pairs", "ideal_residuals", "lens_residuals"]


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
    points_world : ndarray, shape (n_points, 3)
        The points in the world frame, metres.
    residual_px : ndarray, shape (n,)
        Each pair's distance in the ideal image, px (NaN behind a camera).
    """
    point_of = np.ascontiguousarray(point_of, dtype=np.int64)
    ray_of = np.ascontiguousarray(ray_of, dtype=np.int64)
    ray_camera = np.ascontiguousarray(views.ray_camera, dtype=np.int64)
    R_cam_world = np.ascontiguousarray(views.R_cam_world, dtype=float)
    t_cam_world = np.ascontiguousarray(views.t_cam_world, dtype=float)
    xy_ideal = np.ascontiguousarray(views.xy_ideal, dtype=float)
    focal_px = np.ascontiguousarray(views.focal_px, dtype=float)
    points_world = triangulate_pairs(point_of, ray_of, int(n_points), ray_camera, R_cam_world, t_cam_world, xy_ideal,
                                     focal_px, int(iterations))
    return points_world, ideal_residuals(points_world, point_of, ray_of, ray_camera, R_cam_world, t_cam_world,
                                         xy_ideal, focal_px)


@njit(cache=True, nogil=True)
def solve3x3(A, b, out) -> bool:
    """Solve ``A x = b`` for a 3 x 3 system by Cramer's rule, into ``out``.

    Parameters
    ----------
    A : ndarray, shape (3, 3)
    b : ndarray, shape (3,)
    out : ndarray, shape (3,)
        Where ``x`` goes (zero when ``A`` is singular).

    Returns
    -------
    bool
        False when ``A`` is singular to working precision.
    """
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
def triangulate_pairs(point_of, ray_of, n_points, ray_camera, R_cam_world, t_cam_world, xy_ideal, focal,
                      iterations):
    """The points of `triangulate`, on arrays (compiled).

    The normal equations are symmetric, so only their upper triangles are
    accumulated (rows ``00 01 02 11 12 22``), in scalars: no array is made per view.

    Parameters
    ----------
    point_of, ray_of : ndarray of int64, shape (n,)
        Each (point, view) pair's point, in ``range(n_points)``, and ray.
    n_points : int
    ray_camera : ndarray of int64, shape (r,)
        Each ray's camera.
    R_cam_world : ndarray, shape (c, 3, 3)
    t_cam_world : ndarray, shape (c, 3)
        The cameras' poses (world to optical frame; metres).
    xy_ideal : ndarray, shape (r, 2)
        Each ray's undistorted normalised image coordinates.
    focal : ndarray, shape (c,)
        Each camera's focal length, px: the weight of its views.
    iterations : int
        Gauss-Newton steps after the DLT.

    Returns
    -------
    ndarray, shape (n_points, 3)
        The points in the world frame, metres (zero for a point whose DLT is singular).
    """
    X_world = _dlt(point_of, ray_of, n_points, ray_camera, R_cam_world, t_cam_world, xy_ideal)
    for _ in range(iterations):
        _gauss_newton_step(X_world, point_of, ray_of, ray_camera, R_cam_world, t_cam_world, xy_ideal, focal)
    return X_world


@njit(cache=True, nogil=True)
def _dlt(point_of, ray_of, n_points, ray_camera, R_cam_world, t_cam_world, xy_ideal):
    """The linear (DLT) solution of each point, with its fourth coordinate 1, shape (n_points, 3)."""
    M = np.zeros((n_points, 6))            # the DLT's normal matrix, its 3 x 3 block ...
    m = np.zeros((n_points, 3))            # ... and its last column, less its corner
    for n in range(len(ray_of)):
        j = ray_of[n]
        c = ray_camera[j]
        i = point_of[n]
        for row in range(2):
            u = xy_ideal[j, row]
            a0 = u * R_cam_world[c, 2, 0] - R_cam_world[c, row, 0]
            a1 = u * R_cam_world[c, 2, 1] - R_cam_world[c, row, 1]
            a2 = u * R_cam_world[c, 2, 2] - R_cam_world[c, row, 2]
            a3 = u * t_cam_world[c, 2] - t_cam_world[c, row]
            M[i, 0] += a0 * a0
            M[i, 1] += a0 * a1
            M[i, 2] += a0 * a2
            M[i, 3] += a1 * a1
            M[i, 4] += a1 * a2
            M[i, 5] += a2 * a2
            m[i, 0] += a0 * a3
            m[i, 1] += a1 * a3
            m[i, 2] += a2 * a3
    X_world = np.zeros((n_points, 3))
    A3 = np.empty((3, 3))
    b3 = np.empty(3)
    for i in range(n_points):          # the DLT with the point's fourth coordinate 1
        _fill_symmetric(M, i, A3)
        b3[0], b3[1], b3[2] = -m[i, 0], -m[i, 1], -m[i, 2]
        solve3x3(A3, b3, X_world[i])
    return X_world


@njit(cache=True, nogil=True)
def _gauss_newton_step(X_world, point_of, ray_of, ray_camera, R_cam_world, t_cam_world, xy_ideal, focal):
    """One Gauss-Newton step of every point on its focal-weighted reprojection error, in place."""
    n_points = len(X_world)
    M = np.zeros((n_points, 6))            # J^T J ...
    m = np.zeros((n_points, 3))            # ... and J^T r
    A3 = np.empty((3, 3))
    step = np.empty(3)
    for n in range(len(ray_of)):
        j = ray_of[n]
        c = ray_camera[j]
        i = point_of[n]
        R = R_cam_world[c]
        xc = R[0, 0] * X_world[i, 0] + R[0, 1] * X_world[i, 1] + R[0, 2] * X_world[i, 2] + t_cam_world[c, 0]
        yc = R[1, 0] * X_world[i, 0] + R[1, 1] * X_world[i, 1] + R[1, 2] * X_world[i, 2] + t_cam_world[c, 1]
        zc = R[2, 0] * X_world[i, 0] + R[2, 1] * X_world[i, 1] + R[2, 2] * X_world[i, 2] + t_cam_world[c, 2]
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
            X_world[i, 0] -= step[0]
            X_world[i, 1] -= step[1]
            X_world[i, 2] -= step[2]


@njit(cache=True, nogil=True)
def ideal_residuals(X_world, point_of, ray_of, ray_camera, R_cam_world, t_cam_world, xy_ideal, focal):
    """Each (point, view) pair's distance in the ideal (undistorted) image (compiled).

    Parameters
    ----------
    X_world : ndarray, shape (p, 3)
        The points in the world frame, metres.
    point_of, ray_of, ray_camera, R_cam_world, t_cam_world, xy_ideal, focal
        As for :func:`triangulate_pairs`.

    Returns
    -------
    ndarray, shape (n,)
        Pixels of the camera's focal length; NaN behind the camera.
    """
    residual = np.empty(len(ray_of))
    for n in range(len(ray_of)):
        j, i = ray_of[n], point_of[n]
        c = ray_camera[j]
        R, t = R_cam_world[c], t_cam_world[c]
        xc = R[0, 0] * X_world[i, 0] + R[0, 1] * X_world[i, 1] + R[0, 2] * X_world[i, 2] + t[0]
        yc = R[1, 0] * X_world[i, 0] + R[1, 1] * X_world[i, 1] + R[1, 2] * X_world[i, 2] + t[1]
        zc = R[2, 0] * X_world[i, 0] + R[2, 1] * X_world[i, 1] + R[2, 2] * X_world[i, 2] + t[2]
        x, y = xc / zc, yc / zc
        residual[n] = math.hypot(focal[c] * (x - xy_ideal[j, 0]), focal[c] * (y - xy_ideal[j, 1])) \
            if zc > 0 else np.nan
    return residual


@njit(cache=True, nogil=True)
def lens_residuals(X_world, point_of, ray_of, ray_camera, R_cam_world, t_cam_world, lens, uv_px):
    """Distances between each view's blob and its point projected through the full lens model (compiled).

    Parameters
    ----------
    X_world : ndarray, shape (p, 3)
        The points in the world frame, metres.
    point_of, ray_of, ray_camera, R_cam_world, t_cam_world
        As for :func:`triangulate_pairs`.
    lens : ndarray, shape (c, 18)
        Rows ``fx, fy, cx, cy`` and the 14 distortion coefficients
        (:func:`mocaptools.triangulation.views.lens_table`; OpenCV's model, as
        :func:`mocaptools.camera.project`).
    uv_px : ndarray, shape (r, 2)
        Each ray's blob, pixels.

    Returns
    -------
    ndarray, shape (n,)
        Pixels; NaN for a point not in front of the camera.
    """
    out = np.empty(len(ray_of))
    for n in range(len(ray_of)):
        j, i = ray_of[n], point_of[n]
        c = ray_camera[j]
        R, t = R_cam_world[c], t_cam_world[c]
        xc = R[0, 0] * X_world[i, 0] + R[0, 1] * X_world[i, 1] + R[0, 2] * X_world[i, 2] + t[0]
        yc = R[1, 0] * X_world[i, 0] + R[1, 1] * X_world[i, 1] + R[1, 2] * X_world[i, 2] + t[1]
        zc = R[2, 0] * X_world[i, 0] + R[2, 1] * X_world[i, 1] + R[2, 2] * X_world[i, 2] + t[2]
        if not zc > 0:
            out[n] = np.nan
            continue
        row = lens[c]
        xd, yd = distort_point_at(xc / zc, yc / zc, row, 4)
        fx, fy, cx, cy = row[0], row[1], row[2], row[3]
        out[n] = math.hypot(fx * xd + cx - uv_px[j, 0], fy * yd + cy - uv_px[j, 1])
    return out


