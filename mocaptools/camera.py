"""Pinhole camera with OpenCV lens distortion: project and unproject.

The model is OpenCV's (``cv2.projectPoints``) with ``dist = [k1, k2, p1, p2, k3]``.
A point ``(X, Y, Z)`` in the camera's optical frame (x right, y down, z forward)
goes to ``x = X / Z``, ``y = Y / Z``, is distorted::

    r2 = x**2 + y**2
    radial = 1 + k1 r2 + k2 r2**2 + k3 r2**3
    xd = x radial + 2 p1 x y + p2 (r2 + 2 x**2)
    yd = y radial + p1 (r2 + 2 y**2) + 2 p2 x y

and lands on the pixel ``u = fx xd + cx``, ``v = fy yd + cy``, with (0, 0) the
centre of the top-left pixel. Everything is vectorised over leading dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ShapeError

__all__ = ["Intrinsics", "project", "unproject", "distort", "undistort"]


def _dist5(dist) -> np.ndarray:
    coeffs = np.zeros(5)
    given = np.asarray(dist, dtype=float).ravel()
    if given.size not in (0, 4, 5):
        raise ShapeError(f"Expected `dist` to have 4 or 5 coefficients, got {given.size}.")
    coeffs[: given.size] = given
    return coeffs


@dataclass(frozen=True)
class Intrinsics:
    """Focal lengths and principal point in pixels, and distortion coefficients."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        object.__setattr__(self, "dist", _dist5(self.dist))

    @property
    def matrix(self) -> np.ndarray:
        """The 3 x 3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def _check_last(name: str, array: np.ndarray, size: int) -> None:
    if array.ndim == 0 or array.shape[-1] != size:
        raise ShapeError(f"Expected `{name}` to have shape (..., {size}), got {array.shape}.")


def distort(xy: np.ndarray, dist) -> np.ndarray:
    """Apply lens distortion to normalised image coordinates.

    Parameters
    ----------
    xy : ndarray, shape (..., 2)
        Ideal normalised coordinates ``(X / Z, Y / Z)``.
    dist : array_like, shape (5,) or (4,)
        ``[k1, k2, p1, p2, k3]``.

    Returns
    -------
    ndarray, shape (..., 2)
        Distorted normalised coordinates.
    """
    xy = np.asarray(xy, dtype=float)
    _check_last("xy", xy, 2)
    k1, k2, p1, p2, k3 = _dist5(dist)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort(xy_distorted: np.ndarray, dist, iterations: int = 20) -> np.ndarray:
    """Invert :func:`distort` by Gauss-Newton iterations (exact to ~1e-12).

    Parameters
    ----------
    xy_distorted : ndarray, shape (..., 2)
        Distorted normalised coordinates.
    dist : array_like, shape (5,) or (4,)
        ``[k1, k2, p1, p2, k3]``.
    iterations : int
        Upper bound on the Gauss-Newton steps; it stops early once converged.

    Returns
    -------
    ndarray, shape (..., 2)
        Ideal normalised coordinates.
    """
    target = np.asarray(xy_distorted, dtype=float)
    _check_last("xy_distorted", target, 2)
    k1, k2, p1, p2, k3 = _dist5(dist)
    if not np.any([k1, k2, p1, p2, k3]):
        return target.copy()
    xy = target.copy()
    for _ in range(iterations):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - target[..., 0]
        ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - target[..., 1]
        jxx = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        jxy = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        jyx = jxy
        jyy = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        det = jxx * jyy - jxy * jyx
        dx = (jyy * ex - jxy * ey) / det
        dy = (jxx * ey - jyx * ex) / det
        xy[..., 0] -= dx
        xy[..., 1] -= dy
        if np.nanmax(np.abs(dx), initial=0.0) < 1e-14 and np.nanmax(np.abs(dy), initial=0.0) < 1e-14:
            break
    return xy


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
    xy = distort(xy, intrinsics.dist)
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
    xd = np.stack(
        [(uv_px[..., 0] - intrinsics.cx) / intrinsics.fx, (uv_px[..., 1] - intrinsics.cy) / intrinsics.fy],
        axis=-1,
    )
    xy = undistort(xd, intrinsics.dist)
    rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)
