"""Refine's bundle adjustment: the reprojection errors, the markers eliminated, the robust fit.

The cost is the sum of the squared reprojection errors of all views, in pixels
(the error in the ideal image mapped by the lens's Jacobian at the blob); each
view sees its marker moved by the marker's velocity over the few tens of
microseconds between its frame's stamp and the step's. The markers' positions
are nuisance parameters, eliminated by variable projection: for given camera
parameters every marker is triangulated (Gauss-Newton on its own views), and
the Levenberg-Marquardt step of the camera parameters solves the reduced normal
equations, the Schur complement of the markers' 3 x 3 blocks, built with
analytic derivatives in compiled kernels. Views beyond ``REJECT_SIGMAS`` robust
standard deviations of their camera's errors are rejected and the fit repeated.

The kernels walk over the views point by point (a point's views are consecutive,
in camera order). A view of point ``X`` (world frame) in frame ``f`` of camera
``c``: the point moved by its velocity to the frame's stamp, ``Xf = X + V dt``,
is brought back through the pan and the tilt into the home pose,

    y_pan = R_pan_world (Xf - a_pan)              (the pan link's frame, about a_pan)
    z_tilt = R_tilt_pan (y_pan + a_pan - a_tilt)  (the tilt link's frame, about a_tilt)
    p_cam = R_cam_tilt (z_tilt + a_tilt - t_home) (the camera's frame)

with ``R_pan_world = Rot(pan axis, -pan)``, ``R_tilt_pan = Rot(tilt axis, -tilt)``
and ``R_cam_tilt = R_world_cam_home^T`` (the home pose), projected, ``x = (p0 /
p2, p1 / p2)``, and compared with the blob in the ideal image through the lens's
Jacobian there: ``e = lens (x - xy)``, pixels.

This module owns those kernels, :class:`Bundle` (the views and their errors,
triangulation and reduced normal equations for given parameters),
:func:`levenberg_marquardt` and :func:`robust_fit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from numba import njit

from ..pantilt import rotation_matrix
from ..triangulation import solve3x3
from .matching import Views, ViewSubset
from .model import N_PARAMS, AxisDirections, StageModel

__all__ = ["Bundle", "FramePoses", "NormalEquations", "Fit", "levenberg_marquardt", "reject_outliers",
           "robust_fit", "rms_px", "MIN_POINTS", "REJECT_SIGMAS"]

MIN_POINTS = 30                  # the fewest markers (points of time steps) refine works with
REJECT_SIGMAS = 5.0              # views farther than this many robust standard deviations are rejected


# -- the kernels -----------------------------------------------------------------------

@njit(cache=True, nogil=True, inline="always")
def _view(n, X, V, frame, cam, dt, xy, lens, R_pan_world, R_tilt_pan, R_cam_tilt, pan_point, tilt_point, t_home,
          w_world, y_pan, z1_pan, z_tilt, p_cam, P):
    """One view's vectors (into ``w_world, y_pan, z1_pan, z_tilt, p_cam``), its error and the Jacobian
    of the error by ``p_cam`` (into ``P``, 2 x 3); returns ``(e0, e1, ok)``, not ok behind the camera."""
    f, c = frame[n], cam[n]
    for i in range(3):
        w_world[i] = X[i] + V[i] * dt[n] - pan_point[c, i]
    for i in range(3):
        y_pan[i] = (R_pan_world[f, i, 0] * w_world[0] + R_pan_world[f, i, 1] * w_world[1]
                    + R_pan_world[f, i, 2] * w_world[2])
    for i in range(3):
        z1_pan[i] = y_pan[i] + pan_point[c, i] - tilt_point[c, i]
    for i in range(3):
        z_tilt[i] = R_tilt_pan[f, i, 0] * z1_pan[0] + R_tilt_pan[f, i, 1] * z1_pan[1] + R_tilt_pan[f, i, 2] * z1_pan[2]
    q0 = z_tilt[0] + tilt_point[c, 0] - t_home[c, 0]
    q1 = z_tilt[1] + tilt_point[c, 1] - t_home[c, 1]
    q2 = z_tilt[2] + tilt_point[c, 2] - t_home[c, 2]
    for i in range(3):
        p_cam[i] = R_cam_tilt[c, i, 0] * q0 + R_cam_tilt[c, i, 1] * q1 + R_cam_tilt[c, i, 2] * q2
    if not p_cam[2] > 1e-3:
        return 0.0, 0.0, False
    zi = 1.0 / p_cam[2]
    px, py = p_cam[0] * zi, p_cam[1] * zi
    dx, dy = px - xy[n, 0], py - xy[n, 1]
    for r in range(2):
        P[r, 0] = lens[n, r, 0] * zi
        P[r, 1] = lens[n, r, 1] * zi
        P[r, 2] = -(lens[n, r, 0] * px + lens[n, r, 1] * py) * zi
    return lens[n, 0, 0] * dx + lens[n, 0, 1] * dy, lens[n, 1, 0] * dx + lens[n, 1, 1] * dy, True


@njit(cache=True, nogil=True)
def _residuals_kernel(starts, X, V, frame, cam, dt, xy, lens, R_pan_world, R_tilt_pan, R_cam_tilt, pan_point,
                      tilt_point, t_home):
    """Every view's error, px, shape (n, 2); NaN behind the camera."""
    n_views = len(frame)
    e = np.empty((n_views, 2))
    w, y, z1, z, p = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    P = np.empty((2, 3))
    for k in range(len(starts) - 1):
        for n in range(starts[k], starts[k + 1]):
            e0, e1, ok = _view(n, X[k], V[k], frame, cam, dt, xy, lens, R_pan_world, R_tilt_pan, R_cam_tilt,
                               pan_point, tilt_point, t_home, w, y, z1, z, p, P)
            e[n, 0] = e0 if ok else np.nan
            e[n, 1] = e1 if ok else np.nan
    return e


@njit(cache=True, nogil=True)
def _triangulate_kernel(starts, X, V, frame, cam, dt, xy, lens, R_pan_world, R_tilt_pan, R_cam_world, R_cam_tilt,
                        pan_point, tilt_point, t_home, iterations):
    """Gauss-Newton on each point's views from ``X`` (updated in place)."""
    w, y, z1, z, p = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    P = np.empty((2, 3))
    J = np.empty((2, 3))
    C = np.empty((3, 3))
    b = np.empty(3)
    step = np.empty(3)
    for k in range(len(starts) - 1):
        for _ in range(iterations):
            C[:] = 0.0
            b[:] = 0.0
            for n in range(starts[k], starts[k + 1]):
                e0, e1, ok = _view(n, X[k], V[k], frame, cam, dt, xy, lens, R_pan_world, R_tilt_pan, R_cam_tilt,
                                   pan_point, tilt_point, t_home, w, y, z1, z, p, P)
                if not ok:
                    continue
                f = frame[n]
                for r in range(2):
                    for j in range(3):
                        J[r, j] = (P[r, 0] * R_cam_world[f, 0, j] + P[r, 1] * R_cam_world[f, 1, j]
                                   + P[r, 2] * R_cam_world[f, 2, j])
                for i in range(3):
                    b[i] += J[0, i] * e0 + J[1, i] * e1
                    for j in range(3):
                        C[i, j] += J[0, i] * J[0, j] + J[1, i] * J[1, j]
            if not solve3x3(C, b, step):
                break
            for i in range(3):
                X[k, i] -= step[i]
            if abs(step[0]) + abs(step[1]) + abs(step[2]) < 1e-10:
                break


@njit(cache=True, nogil=True, inline="always")
def _joint_derivatives(f, c, u_pan, u_tilt, y_pan, z_tilt, R_cam_pan, R_cam_tilt, a, dpan, dtilt):
    """``d p_cam / d pan = R_cam_pan (-u_pan x y_pan)`` and ``d p_cam / d tilt = R_cam_tilt (-u_tilt x z_tilt)``
    (into ``dpan``, ``dtilt``; ``a`` is scratch)."""
    a[0] = -(u_pan[c, 1] * y_pan[2] - u_pan[c, 2] * y_pan[1])
    a[1] = -(u_pan[c, 2] * y_pan[0] - u_pan[c, 0] * y_pan[2])
    a[2] = -(u_pan[c, 0] * y_pan[1] - u_pan[c, 1] * y_pan[0])
    for i in range(3):
        dpan[i] = R_cam_pan[f, i, 0] * a[0] + R_cam_pan[f, i, 1] * a[1] + R_cam_pan[f, i, 2] * a[2]
    a[0] = -(u_tilt[c, 1] * z_tilt[2] - u_tilt[c, 2] * z_tilt[1])
    a[1] = -(u_tilt[c, 2] * z_tilt[0] - u_tilt[c, 0] * z_tilt[2])
    a[2] = -(u_tilt[c, 0] * z_tilt[1] - u_tilt[c, 1] * z_tilt[0])
    for i in range(3):
        dtilt[i] = R_cam_tilt[c, i, 0] * a[0] + R_cam_tilt[c, i, 1] * a[1] + R_cam_tilt[c, i, 2] * a[2]


@njit(cache=True, nogil=True, inline="always")
def _axis_derivatives(f, c, angle, u_pan, du_pan, u_tilt, du_tilt, w_world, z1_pan, R_cam_pan, R_cam_tilt, a, dp):
    """``d p_cam`` by the axes' direction angles (into ``dp``'s columns 3-6; ``a`` is scratch).

    The derivative of ``Rot(u, -angle) v`` along ``du`` is
    ``(du x v) sin(-angle) + (1 - cos angle) (du (u.v) + u (du.v))``.
    """
    for axis in range(2):
        s = -math.sin(angle[f, axis])
        oc = 1.0 - math.cos(angle[f, axis])
        for kk in range(2):
            if axis == 0:
                d0, d1, d2 = du_pan[c, kk, 0], du_pan[c, kk, 1], du_pan[c, kk, 2]
                u0, u1, u2 = u_pan[c, 0], u_pan[c, 1], u_pan[c, 2]
                v0, v1, v2 = w_world[0], w_world[1], w_world[2]
            else:
                d0, d1, d2 = du_tilt[c, kk, 0], du_tilt[c, kk, 1], du_tilt[c, kk, 2]
                u0, u1, u2 = u_tilt[c, 0], u_tilt[c, 1], u_tilt[c, 2]
                v0, v1, v2 = z1_pan[0], z1_pan[1], z1_pan[2]
            uv = u0 * v0 + u1 * v1 + u2 * v2
            dv = d0 * v0 + d1 * v1 + d2 * v2
            a[0] = (d1 * v2 - d2 * v1) * s + oc * (d0 * uv + u0 * dv)
            a[1] = (d2 * v0 - d0 * v2) * s + oc * (d1 * uv + u1 * dv)
            a[2] = (d0 * v1 - d1 * v0) * s + oc * (d2 * uv + u2 * dv)
            col = 3 + 2 * axis + kk
            for i in range(3):
                if axis == 0:
                    dp[i, col] = R_cam_pan[f, i, 0] * a[0] + R_cam_pan[f, i, 1] * a[1] + R_cam_pan[f, i, 2] * a[2]
                else:
                    dp[i, col] = (R_cam_tilt[c, i, 0] * a[0] + R_cam_tilt[c, i, 1] * a[1]
                                  + R_cam_tilt[c, i, 2] * a[2])


@njit(cache=True, nogil=True, inline="always")
def _add_view(nv, f, c, e0, e1, P, R_cam_world, dp, JX, Jt, ev, cv, b, C, g, S):
    """View ``nv`` of the point: its Jacobians by the point (``JX``) and by its camera's parameters
    (``Jt``), and their sums into the point's ``C``, ``b`` and the full ``S``, ``g``."""
    m = N_PARAMS
    for r in range(2):
        for j in range(3):
            JX[nv, r, j] = (P[r, 0] * R_cam_world[f, 0, j] + P[r, 1] * R_cam_world[f, 1, j]
                            + P[r, 2] * R_cam_world[f, 2, j])
        for j in range(m):
            Jt[nv, r, j] = P[r, 0] * dp[0, j] + P[r, 1] * dp[1, j] + P[r, 2] * dp[2, j]
    ev[nv, 0], ev[nv, 1] = e0, e1
    cv[nv] = c
    for i in range(3):
        b[i] += JX[nv, 0, i] * e0 + JX[nv, 1, i] * e1
        for j in range(3):
            C[i, j] += JX[nv, 0, i] * JX[nv, 0, j] + JX[nv, 1, i] * JX[nv, 1, j]
    base = c * m
    for i in range(m):
        g[base + i] += Jt[nv, 0, i] * e0 + Jt[nv, 1, i] * e1
        for j in range(m):
            S[base + i, base + j] += Jt[nv, 0, i] * Jt[nv, 0, j] + Jt[nv, 1, i] * Jt[nv, 1, j]


@njit(cache=True, nogil=True, inline="always")
def _cholesky_inverse(C, L, Li):
    """``C = L L^T`` (``C``'s diagonal nudged by 1e-12, in place), then ``Li = L^-1``."""
    for i in range(3):
        C[i, i] += 1e-12
    L[0, 0] = math.sqrt(C[0, 0])
    L[1, 0] = C[1, 0] / L[0, 0]
    L[2, 0] = C[2, 0] / L[0, 0]
    L[1, 1] = math.sqrt(max(C[1, 1] - L[1, 0] ** 2, 1e-300))
    L[2, 1] = (C[2, 1] - L[2, 0] * L[1, 0]) / L[1, 1]
    L[2, 2] = math.sqrt(max(C[2, 2] - L[2, 0] ** 2 - L[2, 1] ** 2, 1e-300))
    Li[0, 0] = 1.0 / L[0, 0]
    Li[1, 1] = 1.0 / L[1, 1]
    Li[2, 2] = 1.0 / L[2, 2]
    Li[1, 0] = -L[1, 0] * Li[0, 0] / L[1, 1]
    Li[2, 1] = -L[2, 1] * Li[1, 1] / L[2, 2]
    Li[2, 0] = -(L[2, 0] * Li[0, 0] + L[2, 1] * Li[1, 0]) / L[2, 2]


@njit(cache=True, nogil=True, inline="always")
def _eliminate_point(nv, cv, JX, Jt, Li, b, lb, W, g, S):
    """Subtract the point's Schur terms: ``W = L^-1 J_X^T J_t`` per view,
    ``S -= W_u^T W_v`` over its pairs of views (the upper blocks) and ``g -= W_u^T L^-1 b``."""
    m = N_PARAMS
    for i in range(3):
        lb[i] = Li[i, 0] * b[0] + Li[i, 1] * b[1] + Li[i, 2] * b[2]
    for v in range(nv):
        for i in range(3):
            for j in range(m):
                total = 0.0
                for q in range(3):
                    total += Li[i, q] * (JX[v, 0, q] * Jt[v, 0, j] + JX[v, 1, q] * Jt[v, 1, j])
                W[v, i, j] = total
    for u in range(nv):
        bu = cv[u] * m
        for j in range(m):
            g[bu + j] -= W[u, 0, j] * lb[0] + W[u, 1, j] * lb[1] + W[u, 2, j] * lb[2]
        for v in range(u, nv):             # the upper triangle of blocks; mirrored afterwards
            bv = cv[v] * m
            for i in range(m):
                w0, w1, w2 = W[u, 0, i], W[u, 1, i], W[u, 2, i]
                for j in range(m):
                    S[bu + i, bv + j] -= w0 * W[v, 0, j] + w1 * W[v, 1, j] + w2 * W[v, 2, j]


@njit(cache=True, nogil=True)
def _normal_kernel(starts, X, V, frame, cam, dt, xy, lens, R_pan_world, R_tilt_pan, R_cam_world, R_cam_pan,
                   R_cam_tilt, pan_point, tilt_point, t_home, u_pan, du_pan, u_tilt, du_tilt, angle,
                   d_angle_d_offset, reading, side, n_cams, max_views):
    """The reduced normal equations ``S`` (9 c, 9 c), gradient ``g`` (9 c,) and errors ``e`` (n, 2).

    Per point, with ``J_X`` and ``J_t`` the Jacobians of its views' errors by the point and by
    the camera parameters, ``C = sum J_X^T J_X = L L^T`` and ``W = L^-1 J_X^T J_t`` per view:
    ``S += sum J_t^T J_t - sum_(u, v) W_u^T W_v`` and ``g += sum J_t^T e - sum W_u^T L^-1 b``.
    """
    m = N_PARAMS
    S = np.zeros((n_cams * m, n_cams * m))
    g = np.zeros(n_cams * m)
    e = np.empty((len(frame), 2))
    w, y, z1, z, p = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    P = np.empty((2, 3))
    dp = np.empty((3, m))
    JX = np.empty((max_views, 2, 3))
    Jt = np.empty((max_views, 2, m))
    W = np.empty((max_views, 3, m))
    ev = np.empty((max_views, 2))
    cv = np.empty(max_views, dtype=np.int64)
    C = np.empty((3, 3))
    L = np.zeros((3, 3))
    Li = np.zeros((3, 3))
    b = np.empty(3)
    lb = np.empty(3)
    a = np.empty(3)
    dpan = np.empty(3)
    dtilt = np.empty(3)
    for k in range(len(starts) - 1):
        C[:] = 0.0
        b[:] = 0.0
        nv = 0
        for n in range(starts[k], starts[k + 1]):
            e0, e1, ok = _view(n, X[k], V[k], frame, cam, dt, xy, lens, R_pan_world, R_tilt_pan, R_cam_tilt,
                               pan_point, tilt_point, t_home, w, y, z1, z, p, P)
            if not ok:
                e[n, 0] = np.nan
                e[n, 1] = np.nan
                continue
            e[n, 0], e[n, 1] = e0, e1
            f, c = frame[n], cam[n]
            _joint_derivatives(f, c, u_pan, u_tilt, y, z, R_cam_pan, R_cam_tilt, a, dpan, dtilt)
            for i in range(3):          # the columns of theta: offset, gains, backlashes
                dp[i, 0] = dpan[i] * d_angle_d_offset[f, 0] + dtilt[i] * d_angle_d_offset[f, 1]
                dp[i, 1] = dpan[i] * reading[f, 0]
                dp[i, 2] = dtilt[i] * reading[f, 1]
                dp[i, 7] = dpan[i] * side[f, 0]
                dp[i, 8] = dtilt[i] * side[f, 1]
            _axis_derivatives(f, c, angle, u_pan, du_pan, u_tilt, du_tilt, w, z1, R_cam_pan, R_cam_tilt, a, dp)
            _add_view(nv, f, c, e0, e1, P, R_cam_world, dp, JX, Jt, ev, cv, b, C, g, S)
            nv += 1
        if nv == 0:
            continue
        _cholesky_inverse(C, L, Li)
        _eliminate_point(nv, cv, JX, Jt, Li, b, lb, W, g, S)
    # each point's views are in camera order (one view per camera), so the pairs above filled the
    # blocks (c_u, c_v) with c_u <= c_v: complete the lower ones from the upper
    for bu in range(n_cams):
        for bv in range(bu + 1, n_cams):
            for i in range(m):
                for j in range(m):
                    S[bv * m + j, bu * m + i] = S[bu * m + i, bv * m + j]
    return S, g, e


# -- the bundle --------------------------------------------------------------------------

@dataclass(frozen=True)
class FramePoses:
    """Per frame, the stage's rotations for given parameters and what the derivatives need (C-contiguous).

    Attributes
    ----------
    R_pan_world : ndarray, shape (f, 3, 3)
        The pan link's frame from the world's, ``Rot(pan axis, -pan)``.
    R_tilt_pan : ndarray, shape (f, 3, 3)
        The tilt link's from the pan link's, ``Rot(tilt axis, -tilt)``.
    R_cam_pan : ndarray, shape (f, 3, 3)
        The camera's from the pan link's.
    R_cam_world : ndarray, shape (f, 3, 3)
        The camera's from the world's.
    axes : AxisDirections
    angle_rad : ndarray, shape (f, 2)
    d_angle_d_offset : ndarray, shape (f, 2)
        The joint angles' derivatives by the offset change, rad/ms.
    reading_rad : ndarray, shape (f, 2)
    side : ndarray, shape (f, 2)
        The side of the gears' play.
    """

    R_pan_world: np.ndarray
    R_tilt_pan: np.ndarray
    R_cam_pan: np.ndarray
    R_cam_world: np.ndarray
    axes: AxisDirections
    angle_rad: np.ndarray
    d_angle_d_offset: np.ndarray
    reading_rad: np.ndarray
    side: np.ndarray


@dataclass(frozen=True)
class NormalEquations:
    """The reduced (Schur complement) normal equations of the camera parameters.

    Attributes
    ----------
    normal : ndarray, shape (9 c, 9 c)
    gradient : ndarray, shape (9 c,)
        The reduced gradient (half the cost's).
    errors_px : ndarray, shape (n, 2)
        The views' errors.
    """

    normal: np.ndarray
    gradient: np.ndarray
    errors_px: np.ndarray


class Bundle:
    """Residuals, triangulation and reduced normal equations of the views for parameters ``theta``.

    Parameters
    ----------
    model : StageModel
    views : Views
    """

    def __init__(self, model: StageModel, views: Views):
        self.model = model
        self.views = views
        v = views
        self.starts = np.concatenate([[0], np.flatnonzero(np.diff(v.point)) + 1, [len(v)]]).astype(np.int64) \
            if len(v) else np.zeros(1, dtype=np.int64)
        c = np.ascontiguousarray
        self._view_arrays = (c(v.frame, np.int64), c(v.camera, np.int64), c(v.dt_s, float), c(v.xy_ideal, float),
                             c(v.lens_jacobian, float))
        self._stage_arrays = (c(model.R_cam_world_home), c(model.pan_point_world), c(model.tilt_point_world),
                              c(model.t_world_cam_home))
        self.max_views = int(np.max(np.diff(self.starts), initial=1))

    def poses(self, theta: np.ndarray) -> FramePoses:
        """Per frame, the rotations of ``theta`` and what the derivatives need.

        Parameters
        ----------
        theta : ndarray, shape (c, 9)

        Returns
        -------
        FramePoses
        """
        m = self.model
        readings = m.readings(theta)
        angles = m.angles(theta, readings)
        axes = m.directions(theta)
        cam_f = m.obs.frame_camera
        R_pan_world = rotation_matrix(axes.pan[cam_f], -angles.angle_rad[:, 0])          # (f, 3, 3)
        R_tilt_pan = rotation_matrix(axes.tilt[cam_f], -angles.angle_rad[:, 1])
        R_cam_pan = m.R_cam_world_home[cam_f] @ R_tilt_pan
        R_cam_world = R_cam_pan @ R_pan_world
        c = np.ascontiguousarray
        return FramePoses(c(R_pan_world), c(R_tilt_pan), c(R_cam_pan), c(R_cam_world),
                          AxisDirections(c(axes.pan), c(axes.d_pan), c(axes.tilt), c(axes.d_tilt)),
                          c(angles.angle_rad), c(angles.d_angle_d_reading * readings.rate_rad_per_ms),
                          c(readings.reading_rad), c(angles.side))

    def _checked(self, points_world: np.ndarray) -> np.ndarray:
        """A copy of the points as the kernels need it, checked against the views (the kernels do not
        check bounds)."""
        X = np.array(points_world, dtype=float)
        if X.shape != (self.views.n_points, 3) or self.views.velocity_m_s.shape != X.shape:
            raise ValueError(f"Expected points and velocities of shape ({self.views.n_points}, 3), got {X.shape} "
                             f"and {self.views.velocity_m_s.shape}.")
        return X

    def _velocity(self) -> np.ndarray:
        return np.ascontiguousarray(self.views.velocity_m_s, float)

    def residuals(self, theta: np.ndarray, points_world: np.ndarray) -> np.ndarray:
        """Each view's reprojection error.

        Parameters
        ----------
        theta : ndarray, shape (c, 9)
        points_world : ndarray, shape (p, 3)

        Returns
        -------
        ndarray, shape (n, 2)
            Pixels; NaN behind its camera.
        """
        pose = self.poses(theta)
        return _residuals_kernel(self.starts, self._checked(points_world), self._velocity(), *self._view_arrays,
                                 pose.R_pan_world, pose.R_tilt_pan, *self._stage_arrays)

    def triangulate(self, theta: np.ndarray, points_world: np.ndarray, iterations: int = 4) -> np.ndarray:
        """The points minimising their views' errors for ``theta`` (Gauss-Newton from ``points_world``).

        Parameters
        ----------
        theta : ndarray, shape (c, 9)
        points_world : ndarray, shape (p, 3)
            The start (not changed).
        iterations : int

        Returns
        -------
        ndarray, shape (p, 3)
            World frame, metres.
        """
        pose = self.poses(theta)
        R_cam_tilt, pan_point, tilt_point, t_home = self._stage_arrays
        X = self._checked(points_world)
        _triangulate_kernel(self.starts, X, self._velocity(), *self._view_arrays, pose.R_pan_world,
                            pose.R_tilt_pan, pose.R_cam_world, R_cam_tilt, pan_point, tilt_point, t_home,
                            int(iterations))
        return X

    def cost(self, theta: np.ndarray, points_world: np.ndarray) -> float:
        """The sum of the views' squared errors, px^2 (an error behind its camera counts as 1000 px).

        Parameters
        ----------
        theta : ndarray, shape (c, 9)
        points_world : ndarray, shape (p, 3)

        Returns
        -------
        float
        """
        e = self.residuals(theta, points_world)
        e = np.where(np.isfinite(e), e, 1e3)
        return float(np.sum(e * e))

    def normal_equations(self, theta: np.ndarray, points_world: np.ndarray) -> NormalEquations:
        """The reduced (Schur complement) normal equations of the camera parameters.

        Parameters
        ----------
        theta : ndarray, shape (c, 9)
        points_world : ndarray, shape (p, 3)

        Returns
        -------
        NormalEquations
        """
        pose = self.poses(theta)
        R_cam_tilt, pan_point, tilt_point, t_home = self._stage_arrays
        axes = pose.axes
        S, g, e = _normal_kernel(self.starts, self._checked(points_world), self._velocity(), *self._view_arrays,
                                 pose.R_pan_world, pose.R_tilt_pan, pose.R_cam_world, pose.R_cam_pan, R_cam_tilt,
                                 pan_point, tilt_point, t_home, axes.pan, axes.d_pan, axes.tilt, axes.d_tilt,
                                 pose.angle_rad, pose.d_angle_d_offset, pose.reading_rad, pose.side,
                                 self.model.n_cams, self.max_views)
        return NormalEquations(S, g, e)


# -- the fit ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Fit:
    """A solution of the bundle adjustment.

    Attributes
    ----------
    theta : ndarray, shape (c, 9)
        The camera parameters.
    points_world : ndarray, shape (p, 3)
        The markers, world frame, metres.
    normal : ndarray, shape (k, k)
        The reduced normal matrix of the ``k`` free parameters there (in ``theta.ravel()``'s order).
    errors_px : ndarray, shape (n, 2)
        The views' residuals there.
    bundle : Bundle
        The views fitted.
    """

    theta: np.ndarray
    points_world: np.ndarray
    normal: np.ndarray
    errors_px: np.ndarray
    bundle: Bundle


def levenberg_marquardt(bundle: Bundle, theta: np.ndarray, points_world: np.ndarray, free: np.ndarray,
                        max_iterations: int = 30) -> Fit:
    """Levenberg-Marquardt on the free camera parameters, the points eliminated.

    Parameters
    ----------
    bundle : Bundle
    theta : ndarray, shape (c, 9)
        The start.
    points_world : ndarray, shape (p, 3)
        The points' start (triangulated again first).
    free : ndarray of bool, shape (c, 9)
        The parameters fitted; the others stay at ``theta``'s.
    max_iterations : int

    Returns
    -------
    Fit
    """
    index = np.flatnonzero(free.ravel())
    X = bundle.triangulate(theta, points_world)
    cost = bundle.cost(theta, X)
    lam = 1e-4
    eq = bundle.normal_equations(theta, X)
    for _ in range(max_iterations if len(index) else 0):
        S_f, g_f = eq.normal[np.ix_(index, index)], eq.gradient[index]
        scale = np.sqrt(np.maximum(np.diag(S_f), 1e-30))
        S_n = S_f / scale[:, None] / scale[None, :]
        accepted, gain = False, 0.0
        for _ in range(10):
            try:
                step = -np.linalg.solve(S_n + lam * np.eye(len(index)), g_f / scale) / scale
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = theta.copy()
            trial.flat[index] += step
            X_trial = bundle.triangulate(trial, X)
            c_trial = bundle.cost(trial, X_trial)
            if c_trial < cost:
                accepted, gain = True, cost - c_trial
                theta, X, cost = trial, X_trial, c_trial
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        if not accepted:
            break
        eq = bundle.normal_equations(theta, X)
        if gain < 1e-10 * cost:
            break
    return Fit(theta, X, eq.normal[np.ix_(index, index)], eq.errors_px, bundle)


def _rayleigh_sigma(norms: np.ndarray) -> float:
    """The per-axis standard deviation of 2D errors from the median of their lengths (Rayleigh)."""
    return float(np.median(norms)) / math.sqrt(2 * math.log(2)) if len(norms) else 0.0


def reject_outliers(bundle: Bundle, errors_px: np.ndarray) -> Optional[ViewSubset]:
    """The views within ``REJECT_SIGMAS`` robust standard deviations of their camera's errors.

    Each camera is judged by its own noise, so that one camera off keeps its views.

    Parameters
    ----------
    bundle : Bundle
    errors_px : ndarray, shape (n, 2)
        The bundle's views' errors (NaN behind a camera: rejected).

    Returns
    -------
    ViewSubset or None
        The views kept, without points left with fewer than two; None if no view is rejected.
    """
    norm = np.linalg.norm(errors_px, axis=1)
    finite = np.isfinite(norm)
    keep = finite.copy()
    camera = bundle.views.camera
    for c in range(bundle.model.n_cams):
        mine = finite & (camera == c)
        keep[mine] = norm[mine] <= REJECT_SIGMAS * _rayleigh_sigma(norm[mine])
    if keep.all():
        return None
    return bundle.views.subset(keep)


def robust_fit(model: StageModel, views: Views, theta: np.ndarray, points_world: np.ndarray, free: np.ndarray,
               rounds: int = 6) -> Fit:
    """`levenberg_marquardt` on the views within ``REJECT_SIGMAS`` robust standard deviations, then
    the views beyond them at the solution rejected, until none are.

    Parameters
    ----------
    model : StageModel
    views : Views
    theta : ndarray, shape (c, 9)
        The start.
    points_world : ndarray, shape (p, 3)
        The points' start, one per point of ``views``.
    free : ndarray of bool, shape (c, 9)
    rounds : int
        At most this many fits.

    Returns
    -------
    Fit
        The last solution, with the bundle of the views it kept.
    """
    bundle = Bundle(model, views)
    X = bundle.triangulate(theta, points_world, iterations=6)
    for _ in range(2):                     # gross outliers (ghosts, blobs of two markers) first
        subset = reject_outliers(bundle, bundle.residuals(theta, X))
        if subset is None:
            break
        bundle, X = Bundle(model, subset.views), X[subset.alive]
        if bundle.views.n_points < MIN_POINTS:
            break
        X = bundle.triangulate(theta, X, iterations=6)
    for i in range(rounds):
        fit = levenberg_marquardt(bundle, theta, X, free)
        theta, X = fit.theta, fit.points_world
        if i == rounds - 1:
            break
        subset = reject_outliers(bundle, fit.errors_px)
        if subset is None or subset.views.n_points < MIN_POINTS:
            break
        bundle, X = Bundle(model, subset.views), X[subset.alive]
    return fit


def rms_px(errors_px: np.ndarray) -> float:
    """The root mean square of the finite errors' lengths.

    Parameters
    ----------
    errors_px : ndarray, shape (n, 2)

    Returns
    -------
    float
        Pixels; NaN without a finite error.
    """
    norm2 = np.sum(errors_px * errors_px, axis=1)
    norm2 = norm2[np.isfinite(norm2)]
    return float(np.sqrt(np.mean(norm2))) if len(norm2) else float("nan")
