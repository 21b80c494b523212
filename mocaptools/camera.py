"""Pinhole camera with OpenCV lens distortion: project and unproject.

The model is OpenCV's full one (``cv2.projectPoints``), with the coefficients
``dist = [k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y]`` of which
a lens gives the first 4, 5, 8, 12 or 14 (the others are zero). A point
``(X, Y, Z)`` in the camera's optical frame (x right, y down, z forward) goes to
``x = X / Z``, ``y = Y / Z``, is distorted::

    r2 = x**2 + y**2
    radial = (1 + k1 r2 + k2 r2**2 + k3 r2**3) / (1 + k4 r2 + k5 r2**2 + k6 r2**3)
    xd = x radial + 2 p1 x y + p2 (r2 + 2 x**2) + s1 r2 + s2 r2**2
    yd = y radial + p1 (r2 + 2 y**2) + 2 p2 x y + s3 r2 + s4 r2**2

then, for a tilted sensor, mapped by OpenCV's tilt homography
(``computeTiltProjectionMatrix``, :func:`tilt_matrix`)::

    [xt, yt, wt] = tilt_matrix(tau_x, tau_y) @ [xd, yd, 1];   xd, yd = xt / wt, yt / wt

and lands on the pixel ``u = fx xd + cx``, ``v = fy yd + cy``, with (0, 0) the
centre of the top-left pixel. Everything is vectorised over leading dimensions.

:func:`undistort` inverts the tilt exactly (a homography) and the rest by
Gauss-Newton iterations with the analytic 2 x 2 Jacobian, point by point, to
about 1e-15 in normalised coordinates. The scalar model, :func:`distort_point`, is
compiled with numba and inlined into the compiled kernels that project points
(:mod:`mocaptools.triangulation.solver`), so they and :func:`project` agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .errors import ShapeError

__all__ = ["Intrinsics", "project", "unproject", "distort", "undistort", "distort_point", "distort_point_at",
           "tilt_matrix", "DIST_LENGTHS"]

#: The numbers of distortion coefficients a lens may have (OpenCV's forms); 4 means ``k3 = 0``.
DIST_LENGTHS = (4, 5, 8, 12, 14)
_N = 14


def _dist_given(dist) -> np.ndarray:
    """The coefficients as given (4 become 5, with ``k3 = 0``); ShapeError for other lengths."""
    given = np.asarray(dist, dtype=float).ravel()
    if given.size not in (0,) + DIST_LENGTHS:
        raise ShapeError(f"Expected `dist` to have 4, 5, 8, 12 or 14 coefficients, got {given.size}.")
    if given.size < 5:
        given = np.concatenate([given, np.zeros(5 - given.size)])
    return given


def _dist14(dist) -> np.ndarray:
    """``dist`` zero-padded to the 14 coefficients of the full model, contiguous float64."""
    given = np.asarray(dist, dtype=float).ravel()
    if given.size == _N:
        return np.ascontiguousarray(given)
    coeffs = np.zeros(_N)
    coeffs[: given.size] = _dist_given(given)
    return coeffs


def _read_only(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class Intrinsics:
    """Focal lengths and principal point in pixels, and distortion coefficients.

    Attributes
    ----------
    fx, fy, cx, cy : float
        Pixels.
    dist : ndarray, shape (5,), (8,), (12,) or (14,)
        The coefficients as given (4 given become 5, with ``k3 = 0``); this is
        what a rig file holds. Read-only.
    dist14 : ndarray, shape (14,)
        The same zero-padded to the full model (what the functions use). Read-only.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    dist14: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        given = _dist_given(self.dist)              # none given: 5 zeros
        object.__setattr__(self, "dist", _read_only(given))
        object.__setattr__(self, "dist14", _read_only(_dist14(given)))

    @property
    def matrix(self) -> np.ndarray:
        """The 3 x 3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def _check_last(name: str, array: np.ndarray, size: int) -> None:
    if array.ndim == 0 or array.shape[-1] != size:
        raise ShapeError(f"Expected `{name}` to have shape (..., {size}), got {array.shape}.")


# -- the scalar model (compiled) ------------------------------------------------------

@njit(cache=True, nogil=True, inline="always")
def _tilt_coefficients(tau_x, tau_y):
    """OpenCV's ``computeTiltProjectionMatrix``: the tilt homography and its inverse, row-major."""
    c_x, s_x, c_y, s_y = math.cos(tau_x), math.sin(tau_x), math.cos(tau_y), math.sin(tau_y)
    # rot_xy = rot_y(tau_y) @ rot_x(tau_x)
    r00, r01, r02 = c_y, s_y * s_x, -s_y * c_x
    r10, r11, r12 = 0.0, c_x, s_x
    r20, r21, r22 = s_y, -c_y * s_x, c_y * c_x
    # tilt = proj_z @ rot_xy, proj_z = [[r22, 0, -r02], [0, r22, -r12], [0, 0, 1]]
    tilt = (r22 * r00 - r02 * r20, r22 * r01 - r02 * r21, r22 * r02 - r02 * r22,
            r22 * r10 - r12 * r20, r22 * r11 - r12 * r21, r22 * r12 - r12 * r22,
            r20, r21, r22)
    # inverse = rot_xy.T @ [[1 / r22, 0, r02 / r22], [0, 1 / r22, r12 / r22], [0, 0, 1]]
    inv = 1.0 / r22
    a02, a12 = r02 * inv, r12 * inv
    untilt = (r00 * inv, r10 * inv, r00 * a02 + r10 * a12 + r20,
              r01 * inv, r11 * inv, r01 * a02 + r11 * a12 + r21,
              r02 * inv, r12 * inv, r02 * a02 + r12 * a12 + r22)
    return tilt, untilt


@njit(cache=True, nogil=True, inline="always")
def _homography(x, y, m):
    """``m @ [x, y, 1]`` dehomogenised, as OpenCV applies the tilt (no division by zero)."""
    w = m[6] * x + m[7] * y + m[8]
    scale = 1.0 / w if w != 0.0 else 1.0
    return scale * (m[0] * x + m[1] * y + m[2]), scale * (m[3] * x + m[4] * y + m[5])


@njit(cache=True, nogil=True, inline="always")
def _distort_untilted(x, y, d, o):
    """The model before the tilt (radial, rational, tangential, thin prism); coefficients ``d[o:o + 12]``."""
    r2 = x * x + y * y
    radial = 1.0 + r2 * (d[o] + r2 * (d[o + 1] + r2 * d[o + 4]))
    if d[o + 5] != 0.0 or d[o + 6] != 0.0 or d[o + 7] != 0.0:
        radial /= 1.0 + r2 * (d[o + 5] + r2 * (d[o + 6] + r2 * d[o + 7]))
    xd = x * radial + 2.0 * d[o + 2] * x * y + d[o + 3] * (r2 + 2.0 * x * x)
    yd = y * radial + d[o + 2] * (r2 + 2.0 * y * y) + 2.0 * d[o + 3] * x * y
    if d[o + 8] != 0.0 or d[o + 9] != 0.0 or d[o + 10] != 0.0 or d[o + 11] != 0.0:
        xd += r2 * (d[o + 8] + r2 * d[o + 9])
        yd += r2 * (d[o + 10] + r2 * d[o + 11])
    return xd, yd


@njit(cache=True, nogil=True, inline="always")
def distort_point_at(x, y, coeffs, start):
    """:func:`distort_point` with the 14 coefficients at ``coeffs[start:start + 14]``.

    For a row of a table with other columns first (``fx, fy, cx, cy, k1, ...``:
    ``start = 4``): reading the row in place is faster in a kernel than slicing it.

    Parameters
    ----------
    x, y : float
        Ideal normalised coordinates ``(X / Z, Y / Z)``.
    coeffs : ndarray of float64, shape (n,)
        Holds the model's 14 coefficients (the order of :attr:`Intrinsics.dist14`) from ``start``.
    start : int
        Where the coefficients start in ``coeffs``; ``n >= start + 14``.

    Returns
    -------
    xd, yd : float
        Distorted normalised coordinates, as :func:`distort_point`.
    """
    xd, yd = _distort_untilted(x, y, coeffs, start)
    if coeffs[start + 12] != 0.0 or coeffs[start + 13] != 0.0:
        tilt, _ = _tilt_coefficients(coeffs[start + 12], coeffs[start + 13])
        xd, yd = _homography(xd, yd, tilt)
    return xd, yd


@njit(cache=True, nogil=True, inline="always")
def distort_point(x, y, dist):
    """Distort one ideal normalised point: the module's model, compiled, for numba kernels.

    Parameters
    ----------
    x, y : float
        Ideal normalised coordinates ``(X / Z, Y / Z)``.
    dist : ndarray, shape (14,)
        The full model's coefficients (:attr:`Intrinsics.dist14`).

    Returns
    -------
    xd, yd : float
        Distorted normalised coordinates, as :func:`distort`. A 5-term lens costs
        little more than the 5-term formula: the longer forms' terms are skipped
        while zero.

    Notes
    -----
    Numba inlines this (and :func:`distort_point_at`) into its callers; their cache
    entries do not follow edits of this module, so after changing the model clear
    the ``__pycache__`` of the modules whose kernels call it.
    """
    return distort_point_at(x, y, dist, 0)


@njit(cache=True, nogil=True)
def _distort_kernel(xy, d, out):
    tilted = d[12] != 0.0 or d[13] != 0.0
    tilt, _ = _tilt_coefficients(d[12], d[13])
    for i in range(len(xy)):
        xd, yd = _distort_untilted(xy[i, 0], xy[i, 1], d, 0)
        if tilted:
            xd, yd = _homography(xd, yd, tilt)
        out[i, 0] = xd
        out[i, 1] = yd


@njit(cache=True, nogil=True)
def _undistort_kernel(uv, fx, fy, cx, cy, d, iterations, out):
    """Gauss-Newton on the untilted model after the exact inverse of the tilt, point by point.

    The distorted points are ``((u - cx) / fx, (v - cy) / fy)`` of the rows of ``uv``,
    shape (n, 2). ``out`` is (n, 2), the ideal points, or (n, 3), their unit rays.
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7]
    s1, s2, s3, s4 = d[8], d[9], d[10], d[11]
    tilted = d[12] != 0.0 or d[13] != 0.0
    rational = k4 != 0.0 or k5 != 0.0 or k6 != 0.0
    prism = s1 != 0.0 or s2 != 0.0 or s3 != 0.0 or s4 != 0.0
    _, untilt = _tilt_coefficients(d[12], d[13])
    rays = out.shape[1] == 3
    for i in range(len(uv)):
        tx, ty = (uv[i, 0] - cx) / fx, (uv[i, 1] - cy) / fy
        if tilted:
            tx, ty = _homography(tx, ty, untilt)
        x, y = tx, ty
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)          # d radial / d r2
            if rational:
                den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
                dden = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
                dradial = (dradial - radial / den * dden) / den
                radial /= den
            ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - tx
            ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - ty
            jxx = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
            jxy = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
            jyx = jxy
            jyy = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
            if prism:
                ex += r2 * (s1 + r2 * s2)
                ey += r2 * (s3 + r2 * s4)
                gx = 2.0 * (s1 + 2.0 * s2 * r2)                      # d (s1 r2 + s2 r2^2) / d r2, times 2
                gy = 2.0 * (s3 + 2.0 * s4 * r2)
                jxx += gx * x
                jxy += gx * y
                jyx += gy * x
                jyy += gy * y
            det = jxx * jyy - jxy * jyx
            dx = (jyy * ex - jxy * ey) / det
            dy = (jxx * ey - jyx * ex) / det
            x -= dx
            y -= dy
            if abs(dx) < 1e-14 and abs(dy) < 1e-14:
                break
        if rays:
            norm = math.sqrt(x * x + y * y + 1.0)
            out[i, 0] = x / norm
            out[i, 1] = y / norm
            out[i, 2] = 1.0 / norm
        else:
            out[i, 0] = x
            out[i, 1] = y


def tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's tilted-sensor homography (``computeTiltProjectionMatrix``), shape (3, 3).

    Parameters
    ----------
    tau_x, tau_y : float
        The sensor's tilt angles about the x and y axes, radians (the last two of
        :attr:`Intrinsics.dist14`).

    Returns
    -------
    ndarray, shape (3, 3)
        The homography applied to distorted normalised points ``[x, y, 1]`` (rows are the
        output's x, y and w).
    """
    tilt, _ = _tilt_coefficients(float(tau_x), float(tau_y))
    return np.array(tilt).reshape(3, 3)


# -- arrays -----------------------------------------------------------------------------

def distort(xy: np.ndarray, dist) -> np.ndarray:
    """Apply lens distortion to normalised image coordinates.

    Parameters
    ----------
    xy : ndarray, shape (..., 2)
        Ideal normalised coordinates ``(X / Z, Y / Z)``.
    dist : array_like, shape (4,), (5,), (8,), (12,) or (14,)
        OpenCV's coefficients ``[k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y]``
        (those not given are zero).

    Returns
    -------
    ndarray, shape (..., 2)
        Distorted normalised coordinates.
    """
    xy = np.asarray(xy, dtype=float)
    _check_last("xy", xy, 2)
    d = _dist14(dist)
    flat = np.ascontiguousarray(xy.reshape(-1, 2))
    out = np.empty((len(flat), 2))
    _distort_kernel(flat, d, out)
    return out.reshape(xy.shape)


def undistort(xy_distorted: np.ndarray, dist, iterations: int = 20) -> np.ndarray:
    """Invert :func:`distort` (exact to ~1e-15 over the image of a realistic lens).

    The tilt (a homography) is inverted exactly, the rest by Gauss-Newton
    iterations with the analytic 2 x 2 Jacobian, each point until its step is
    below 1e-14.

    Parameters
    ----------
    xy_distorted : ndarray, shape (..., 2)
        Distorted normalised coordinates.
    dist : array_like, shape (4,), (5,), (8,), (12,) or (14,)
        As for :func:`distort`.
    iterations : int
        Upper bound on the Gauss-Newton steps of each point.

    Returns
    -------
    ndarray, shape (..., 2)
        Ideal normalised coordinates.
    """
    target = np.asarray(xy_distorted, dtype=float)
    _check_last("xy_distorted", target, 2)
    d = _dist14(dist)
    if not d.any():
        return target.copy()
    flat = np.ascontiguousarray(target.reshape(-1, 2))
    out = np.empty((len(flat), 2))
    _undistort_kernel(flat, 1.0, 1.0, 0.0, 0.0, d, int(iterations), out)
    return out.reshape(target.shape)


def project(points_cam: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Project points in the camera frame to pixels.

    Parameters
    ----------
    points_cam : ndarray, shape (..., 3)
        Points in the camera's optical frame, metres.
    intrinsics : Intrinsics
        The camera's pinhole and distortion parameters.

    Returns
    -------
    uv_px : ndarray, shape (..., 2)
        Pixel coordinates; NaN for points not in front of the camera (Z <= 0).
    """
    points_cam = np.asarray(points_cam, dtype=float)
    _check_last("points_cam", points_cam, 3)
    z = points_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = points_cam[..., :2] / np.where(z > 0, z, np.nan)[..., None]
    xy = distort(xy, intrinsics.dist14)
    return np.stack(
        [intrinsics.fx * xy[..., 0] + intrinsics.cx, intrinsics.fy * xy[..., 1] + intrinsics.cy],
        axis=-1,
    )


def unproject(uv_px: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Turn pixels into unit rays in the camera frame.

    Parameters
    ----------
    uv_px : ndarray, shape (..., 2)
        Pixel coordinates.
    intrinsics : Intrinsics
        The camera's pinhole and distortion parameters.

    Returns
    -------
    rays_cam : ndarray, shape (..., 3)
        Unit direction of each pixel's ray in the camera's optical frame (z > 0).
    """
    uv_px = np.asarray(uv_px, dtype=float)
    _check_last("uv_px", uv_px, 2)
    flat = np.ascontiguousarray(uv_px.reshape(-1, 2))
    rays = np.empty((len(flat), 3))
    _undistort_kernel(flat, float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
                      intrinsics.dist14, 20, rays)
    return rays.reshape(uv_px.shape[:-1] + (3,))
