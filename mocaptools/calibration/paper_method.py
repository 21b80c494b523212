"""The paper's calibration method, kept as a reproducible baseline.

The paper (PAPER.md, "Calibration") fits one pan-tilt camera from known control
points seen at many stage poses. Instead of moving the camera it moves the
markers: every observed marker ``X`` is counter-rotated into the home frame by
the inverse of the stage motion at its pose. With the FORMAT.md kinematics
``T_world_cam(pan, tilt) = Rot(pan_axis, pan) @ Rot(tilt_axis, tilt) @ T_world_cam_home``::

    X_home = Rot(tilt_axis, tilt)^-1 @ Rot(pan_axis, pan)^-1 @ X

so the camera that sees ``X_home`` is the camera at home for every pose, and one
3 x 4 projection matrix ``P = K [R | t]`` (12 entries ``q``) explains all of them.
Each marker gives the two DLT rows ``A_i q = 0``; stacking every marker of every
pose gives ``A q = 0`` (``2 n`` rows). For given axes ``y`` the best ``q`` is the
right singular vector of ``A`` with the smallest singular value, and the cost is::

    J(y) = min_{|q| = 1} |A(y) q|^2 = sigma_min(A(y))^2

``J`` is minimised over the axes by steepest descent (forward-difference
gradient, backtracking line search), then ``P`` is decomposed into ``K``, ``R``,
``t`` (RQ decomposition), which gives the intrinsics and the home pose.

Choices made here, where the paper is silent or would not work as written:

- **Axis parametrisation.** The paper uses Denavit-Hartenberg parameters; here
  each axis is a line with its gauge freedoms removed: its direction is the
  nominal direction turned by two angles (the exponential map in the plane
  perpendicular to the nominal direction), its point the nominal point moved by
  two offsets in that plane (moving the point along the axis changes nothing).
  That is 8 parameters for the two axes.
- **Hartley normalisation, held fixed.** Image points are centred and scaled to
  a mean distance of sqrt(2), and the home-frame points (counter-rotated with the
  *nominal* axes) are centred and scaled to a mean distance of sqrt(3). The two
  similarity transforms are computed once and kept while ``y`` changes, so
  ``J(y)`` values are comparable across ``y`` (re-normalising at every ``y``
  would change the cost function under the descent).
- **No focal length in y.** The paper also puts the (dimensionless) focal
  length into ``y``. With all 12 entries of ``q`` free this is degenerate: if
  image points are normalised by a focal length ``f``, then as ``f -> infinity``
  they all shrink to the principal point, the rows ``[X, 0, -x X]`` and
  ``[0, X, -y X]`` lose their third block, and any ``q`` whose first two rows
  vanish gives ``A q -> 0``, so ``J -> 0`` without fitting anything. Here the
  focal lengths (and principal point) come out of ``q`` through the RQ
  decomposition instead.
- **No lens distortion.** The paper works on distortion-corrected image points;
  this method has no distortion model of its own and takes ``uv_px`` as they
  are. On a real lens the fit absorbs the distortion as best a pinhole can, and
  its reprojection error stays well above that of a fit with a distortion model.
- **Algebraic, not geometric.** ``J`` is not the reprojection error and steepest
  descent converges slowly; this module is the baseline that a maximum-likelihood
  fit should beat, not the recommended calibration.

The cost uses the 12 x 12 matrix ``A^T A`` (built blockwise, vectorised over the
markers) and its eigen-decomposition instead of an SVD of the ``2 n x 12``
matrix; the gradient's 8 evaluations are batched into one call.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg

from ..camera import Intrinsics
from ..errors import CalibrationError, ShapeError
from ..pantilt import Axis, PanTilt, perpendicular_basis
from ..progress import ProgressFn
from ..rig import RigCamera

log = logging.getLogger(__name__)

__all__ = ["fit_paper", "PaperFit", "decompose_projection", "Projection", "MIN_OBSERVATIONS"]

MIN_OBSERVATIONS = 6          # a DLT needs 11 equations: at least 6 points
_N_PARAMS = 8                 # per axis: 2 direction angles, 2 point offsets
_GRADIENT_STEP = 1e-6         # forward-difference step, in scaled parameter units
_ARMIJO = 1e-4                # sufficient-decrease constant of the line search
_MAX_HALVINGS = 40


# -- the parametrisation -----------------------------------------------------------

class _AxisParams:
    """An axis as 2 angles and 2 offsets about a nominal axis, vectorised over trials.

    ``direction(a) = cos|a| d0 + sin|a| (a1 e1 + a2 e2) / |a|`` and
    ``point(b) = p0 + b1 e1 + b2 e2``, with ``e1, e2`` perpendicular to ``d0``.
    """

    def __init__(self, axis: Axis):
        self.d0 = axis.direction
        self.p0 = axis.point
        self.basis = perpendicular_basis(self.d0)

    def direction(self, angles: np.ndarray) -> np.ndarray:
        """Unit directions, shape (m, 3), for ``angles`` of shape (m, 2)."""
        r = np.hypot(angles[:, 0], angles[:, 1])
        sinc = np.where(r > 1e-12, np.sin(r) / np.where(r > 1e-12, r, 1.0), 1.0 - r * r / 6.0)
        return np.cos(r)[:, None] * self.d0 + sinc[:, None] * (angles @ self.basis)

    def point(self, offsets: np.ndarray) -> np.ndarray:
        """Points, shape (m, 3), for ``offsets`` of shape (m, 2)."""
        return self.p0 + offsets @ self.basis

    def axis(self, params: np.ndarray) -> Axis:
        """The axis for one parameter vector ``[angle1, angle2, offset1, offset2]``."""
        params = np.asarray(params, float).reshape(1, 4)
        return Axis(self.direction(params[:, :2])[0], self.point(params[:, 2:])[0])


def _inverse_rotate(points: np.ndarray, direction: np.ndarray, point: np.ndarray,
                    cos_a: np.ndarray, sin_a: np.ndarray) -> np.ndarray:
    """Apply ``Rot(L, a)^-1`` (rotation by ``-a`` about line L) to points.

    Parameters
    ----------
    points : ndarray, shape (m, n, 3) or (n, 3)
        Points as rows; a single set is shared by every trial.
    direction, point : ndarray, shape (m, 3)
        Unit direction and a point of the line, one per trial.
    cos_a, sin_a : ndarray, shape (n,)
        Cosine and sine of each point's angle.

    Returns
    -------
    ndarray, shape (m, n, 3)
    """
    # Rodrigues with the angle -a, for row vectors v about unit k:
    # v' = cos a v + sin a (v x k) + (1 - cos a) (v . k) k, where v x k = v @ [k]_x
    # and (v . k) k = v @ k k^T: one batched product gives both terms.
    v = points - point[:, None, :]
    k = direction
    zero = np.zeros(len(k))
    cross = np.stack([np.stack([zero, -k[:, 2], k[:, 1]], -1),
                      np.stack([k[:, 2], zero, -k[:, 0]], -1),
                      np.stack([-k[:, 1], k[:, 0], zero], -1)], axis=-2)
    outer = k[:, :, None] * k[:, None, :]
    both = v @ np.concatenate([cross, outer], axis=-1)                      # (m, n, 6)
    c, s = cos_a[:, None], sin_a[:, None]
    return v * c + both[..., :3] * s + both[..., 3:] * (1.0 - c) + point[:, None, :]


# -- normalisation and the cost ----------------------------------------------------

class _Similarity(NamedTuple):
    """A Hartley normalisation: ``(p - centroid) * scale``."""

    centroid: np.ndarray
    scale: float


def _similarity(points: np.ndarray, target_mean_distance: float) -> _Similarity:
    """Hartley normalisation: centroid and scale so the mean distance is the target."""
    centroid = points.mean(axis=0)
    mean_distance = np.linalg.norm(points - centroid, axis=1).mean()
    if not mean_distance > 0:
        raise CalibrationError("all observations are at one point; the DLT needs spread")
    return _Similarity(centroid, target_mean_distance / mean_distance)


def _normal_matrix(points_h: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``A^T A`` of the stacked DLT rows, without forming ``A``.

    Parameters
    ----------
    points_h : ndarray, shape (m, n, 4)
        Normalised homogeneous home-frame points, one set per trial.
    uv : ndarray, shape (n, 2)
        Normalised image points.

    Returns
    -------
    ndarray, shape (m, 12, 12)
        With ``q = [p1, p2, p3]`` (rows of P), the rows of A are
        ``[X, 0, -u X]`` and ``[0, X, -v X]``.
    """
    u, v = uv[:, 0], uv[:, 1]
    weights = np.stack([np.ones_like(u), u, v, u * u + v * v])                # (4, n)
    weighted = weights[None, :, :, None] * points_h[:, None, :, :]            # (m, 4, n, 4)
    blocks = np.swapaxes(weighted, -1, -2) @ points_h[:, None, :, :]          # (m, 4, 4, 4)
    xx, ux, vx, rx = blocks[:, 0], blocks[:, 1], blocks[:, 2], blocks[:, 3]
    zero = np.zeros_like(xx)
    top = np.concatenate([xx, zero, -ux], axis=2)
    mid = np.concatenate([zero, xx, -vx], axis=2)
    bottom = np.concatenate([-ux, -vx, rx], axis=2)
    return np.concatenate([top, mid, bottom], axis=1)


@dataclass(frozen=True)
class _Observations:
    """One camera's usable observations (rows with NaN or inf dropped).

    Attributes
    ----------
    pan_rad, tilt_rad : ndarray, shape (n,)
        Stage angles, radians.
    points_world : ndarray, shape (n, 3)
        The control point of each, world frame, metres.
    uv_px : ndarray, shape (n, 2)
        Where it was seen, pixels.
    """

    pan_rad: np.ndarray
    tilt_rad: np.ndarray
    points_world: np.ndarray
    uv_px: np.ndarray


class _AlgebraicFit(NamedTuple):
    """The algebraic cost and the best projection of trial parameters.

    Attributes
    ----------
    cost : ndarray, shape (m,)
        ``J``: the smallest eigenvalue of ``A^T A`` (= sigma_min(A)^2).
    q : ndarray, shape (m, 12)
        Its unit eigenvector, the rows of the normalised P.
    """

    cost: np.ndarray
    q: np.ndarray


class _StageAxes(NamedTuple):
    """A stage's two axes."""

    pan: Axis
    tilt: Axis


class _Problem:
    """The cost J(y) of one camera's observations, vectorised over trial y's."""

    def __init__(self, nominal: RigCamera, observations: _Observations):
        self.pan_axis = _AxisParams(nominal.stage.pan_axis)
        self.tilt_axis = _AxisParams(nominal.stage.tilt_axis)
        self.cos_pan, self.sin_pan = np.cos(observations.pan_rad), np.sin(observations.pan_rad)
        self.cos_tilt, self.sin_tilt = np.cos(observations.tilt_rad), np.sin(observations.tilt_rad)
        self.points_world = points_world = observations.points_world
        self.uv_px = uv_px = observations.uv_px
        # Scale the angles by a lever arm so that a unit step of any parameter
        # moves the counter-rotated points by about the same distance (a fixed
        # diagonal change of variables; the descent stays a steepest descent).
        lever_m = np.linalg.norm(points_world - nominal.stage.pan_axis.point, axis=1).mean()
        self.scale = np.array([1.0 / lever_m, 1.0 / lever_m, 1.0, 1.0] * 2)
        # fixed Hartley normalisations: image from uv_px, world from the nominal axes
        self.uv_norm_from_px = _similarity(uv_px, math.sqrt(2.0))
        self.uv_norm = (uv_px - self.uv_norm_from_px.centroid) * self.uv_norm_from_px.scale
        home0 = self.home_points(np.zeros((1, _N_PARAMS)))[0]
        self.home_norm_from_home = _similarity(home0, math.sqrt(3.0))

    def axes(self, y: np.ndarray) -> _StageAxes:
        """Pan and tilt axes for one scaled parameter vector, shape (8,)."""
        params = np.asarray(y, float) * self.scale
        return _StageAxes(self.pan_axis.axis(params[:4]), self.tilt_axis.axis(params[4:]))

    def home_points(self, y: np.ndarray) -> np.ndarray:
        """Markers counter-rotated into the home frame, shape (m, n, 3), for y (m, 8)."""
        params = y * self.scale
        pan_d = self.pan_axis.direction(params[:, 0:2])
        pan_p = self.pan_axis.point(params[:, 2:4])
        tilt_d = self.tilt_axis.direction(params[:, 4:6])
        tilt_p = self.tilt_axis.point(params[:, 6:8])
        points = _inverse_rotate(self.points_world, pan_d, pan_p, self.cos_pan, self.sin_pan)
        return _inverse_rotate(points, tilt_d, tilt_p, self.cos_tilt, self.sin_tilt)

    def solve(self, y: np.ndarray) -> _AlgebraicFit:
        """J and the normalised q for trial parameters ``y``, shape (m, 8)."""
        similarity = self.home_norm_from_home
        home = (self.home_points(y) - similarity.centroid) * similarity.scale
        home_h = np.concatenate([home, np.ones(home.shape[:-1] + (1,))], axis=-1)
        eigenvalues, eigenvectors = np.linalg.eigh(_normal_matrix(home_h, self.uv_norm))
        return _AlgebraicFit(eigenvalues[:, 0], eigenvectors[:, :, 0])

    def cost(self, y: np.ndarray) -> np.ndarray:
        """J for trial parameters ``y``, shape (m, 8) -> (m,)."""
        return self.solve(y).cost

    def projection_matrix(self, q: np.ndarray) -> np.ndarray:
        """Undo both normalisations: the 3 x 4 P from world (home) points to pixels."""
        P_norm = q.reshape(3, 4)
        (uv_centroid, uv_scale), (x_centroid, x_scale) = self.uv_norm_from_px, self.home_norm_from_home
        T_img = np.array([[uv_scale, 0.0, -uv_scale * uv_centroid[0]],
                          [0.0, uv_scale, -uv_scale * uv_centroid[1]],
                          [0.0, 0.0, 1.0]])
        T_world = np.eye(4)
        T_world[:3, :3] *= x_scale
        T_world[:3, 3] = -x_scale * x_centroid
        return np.linalg.solve(T_img, P_norm @ T_world)


# -- decomposition ------------------------------------------------------------------

class Projection(NamedTuple):
    """A projection matrix ``K [R | t]`` in its factors.

    Attributes
    ----------
    K : ndarray, shape (3, 3)
        Upper triangular with a positive diagonal and ``K[2, 2] = 1`` (its skew
        ``K[0, 1]`` is what the data gave; a pinhole without skew ignores it).
    R_cam_world : ndarray, shape (3, 3)
        A proper rotation (determinant +1), world to camera.
    t_cam_world : ndarray, shape (3,)
        The world origin in the camera frame.
    """

    K: np.ndarray
    R_cam_world: np.ndarray
    t_cam_world: np.ndarray


def decompose_projection(P: np.ndarray) -> Projection:
    """Split a projection matrix into ``K``, ``R_cam_world`` and ``t_cam_world``.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Any non-zero multiple of ``K [R | t]``.

    Returns
    -------
    Projection
        ``(K, R_cam_world, t_cam_world)``.

    Raises
    ------
    ShapeError
        If ``P`` is not 3 x 4.
    CalibrationError
        If ``P`` is singular.
    """
    P = np.asarray(P, float)
    if P.shape != (3, 4):
        raise ShapeError(f"Expected `P` to have shape (3, 4), got {P.shape}.")
    M = P[:, :3]
    det = np.linalg.det(M)
    if not np.isfinite(det) or det == 0:
        raise CalibrationError("the projection matrix is singular; the observations do not fix a camera")
    P = P * np.sign(det)                      # det(M) > 0: then R below is proper
    K, R = scipy.linalg.rq(P[:, :3])
    signs = np.where(np.diag(K) < 0, -1.0, 1.0)
    K = K * signs                             # K @ D, D = diag(signs); D @ D = I
    R = signs[:, None] * R                    # D @ R
    t = np.linalg.solve(K, P[:, 3])
    return Projection(K / K[2, 2], R, t)


# -- the fit --------------------------------------------------------------------------

def _check_inputs(camera_id: str, pan_rad, tilt_rad, points_world, uv_px) -> _Observations:
    """The observations as arrays of the documented shapes, rows with NaN or inf dropped."""
    pan = np.asarray(pan_rad, dtype=float)
    tilt = np.asarray(tilt_rad, dtype=float)
    points = np.asarray(points_world, dtype=float)
    uv = np.asarray(uv_px, dtype=float)
    if pan.ndim != 1:
        raise ShapeError(f"Expected `pan_rad` to have shape (n,), got {pan.shape}.")
    n = pan.shape[0]
    expected = {"tilt_rad": (tilt, (n,)), "points_world": (points, (n, 3)), "uv_px": (uv, (n, 2))}
    for name, (array, shape) in expected.items():
        if array.shape != shape:
            raise ShapeError(f"Expected `{name}` to have shape {shape} (n = {n} from `pan_rad`), "
                             f"got {array.shape}.")
    finite = (np.isfinite(pan) & np.isfinite(tilt) & np.isfinite(points).all(axis=1)
              & np.isfinite(uv).all(axis=1))
    if not finite.all():
        log.info("camera %s: dropping %d of %d observations with NaN or inf", camera_id,
                 int((~finite).sum()), n)
    n_used = int(finite.sum())
    if n_used < MIN_OBSERVATIONS:
        raise CalibrationError(f"camera {camera_id!r}: the paper's method needs at least "
                               f"{MIN_OBSERVATIONS} observations, got {n_used}")
    return _Observations(pan[finite], tilt[finite], points[finite], uv[finite])


def _reprojection_rms(cam: RigCamera, observations: _Observations) -> float:
    """RMS over observations of the pixel distance between projection and observation."""
    projected_px = cam.project(observations.points_world[:, None, :], observations.pan_rad,
                               observations.tilt_rad)[:, 0, :]
    squared = np.sum((projected_px - observations.uv_px) ** 2, axis=1)
    behind = ~np.isfinite(squared)
    if behind.any():
        log.warning("camera %s: %d of %d control points fall behind the fitted camera", cam.id,
                    int(behind.sum()), len(squared))
        return math.inf
    return float(np.sqrt(squared.mean()))


@dataclass(frozen=True)
class _Descent:
    """Where the steepest descent ended."""

    y: np.ndarray            # the scaled axis parameters, shape (8,)
    cost: float              # J there
    cost_start: float        # J at the nominal axes
    steps: int               # steps taken


def _descend(problem: _Problem, iterations: int, progress: ProgressFn, camera_id: str) -> _Descent:
    """Steepest descent on J from the nominal axes (forward-difference gradient, Armijo
    backtracking); stops early where the gradient vanishes or the line search stalls."""
    y = np.zeros(_N_PARAMS)
    J = float(problem.cost(y[None])[0])
    J_start = J
    h = _GRADIENT_STEP
    step = None
    done = 0
    for done in range(1, iterations + 1):
        probes = y + h * np.eye(_N_PARAMS)
        gradient = (problem.cost(probes) - J) / h
        g2 = float(gradient @ gradient)
        if not np.isfinite(g2) or g2 == 0.0:
            done -= 1
            break
        if step is None:              # first step: aim at J -> 0 along the gradient
            step = J / g2
        step *= 2.0                   # let the step grow again after a shrink
        for _ in range(_MAX_HALVINGS):
            trial = y - step * gradient
            J_trial = float(problem.cost(trial[None])[0])
            if J_trial <= J - _ARMIJO * step * g2:
                break
            step *= 0.5
        else:
            log.debug("camera %s: line search stalled at step %d", camera_id, done)
            done -= 1
            break
        y, J = trial, J_trial
        if progress is not None:
            progress(done, iterations)
    return _Descent(y, J, J_start, done)


@dataclass(frozen=True)
class PaperFit:
    """A camera fitted by the paper's method.

    Attributes
    ----------
    camera : RigCamera
        The nominal camera with the fitted intrinsics (``dist`` zero, 5 terms),
        home pose and axes.
    cost_start, cost_end : float
        The algebraic cost ``J`` at the nominal and at the fitted axes.
    iterations : int
        Steps taken (fewer than asked if the descent stalled).
    rms_px : float
        Reprojection RMS of the fitted camera on the inputs, the root mean
        square of the 2D pixel distance; inf if points fall behind it.
    """

    camera: RigCamera
    cost_start: float
    cost_end: float
    iterations: int
    rms_px: float


def fit_paper(nominal: RigCamera, pan_rad, tilt_rad, points_world, uv_px, *, iterations: int = 500,
              progress: ProgressFn = None) -> PaperFit:
    """Calibrate one pan-tilt camera by the paper's method (algebraic DLT cost).

    Parameters
    ----------
    nominal : RigCamera
        The designed camera; its axes start the descent, its id, image size,
        joint names and encoder model are kept. Its intrinsics (whatever its lens,
        any length of ``dist``) and home pose are not used.
    pan_rad, tilt_rad : array_like, shape (n,)
        Stage angles at each observation (the readings already through the joint
        model, :meth:`mocaptools.rig.RigCamera.joint_angles`).
    points_world : array_like, shape (n, 3)
        The known control point of each observation, world frame, metres.
    uv_px : array_like, shape (n, 2)
        Where it was seen, raw pixels (no distortion correction is applied).
        Rows with a NaN anywhere are dropped.
    iterations : int
        Steepest-descent steps.
    progress : callable, optional
        Called as ``progress(done, iterations)`` after each step.

    Returns
    -------
    PaperFit

    Raises
    ------
    ShapeError
        If the arrays do not have the shapes above.
    CalibrationError
        If fewer than 6 usable observations are given, or they fix no camera.

    Notes
    -----
    Each step costs one batched evaluation of J at the 8 forward-difference
    probes plus the line search's trials (about 10 evaluations of J in all);
    with n = 2,000 observations 500 steps take about 1.6 s on one core.
    """
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"Expected `iterations` to be a non-negative integer, got {iterations!r}.")
    observations = _check_inputs(nominal.id, pan_rad, tilt_rad, points_world, uv_px)
    problem = _Problem(nominal, observations)
    descent = _descend(problem, iterations, progress, nominal.id)
    log.info("camera %s: paper method J %.4g -> %.4g in %d steps", nominal.id, descent.cost_start, descent.cost,
             descent.steps)

    q = problem.solve(descent.y[None]).q
    K, R_cam_world, t_cam_world = decompose_projection(problem.projection_matrix(q[0]))
    axes = problem.axes(descent.y)
    stage = PanTilt(axes.pan, axes.tilt, R_cam_world.T, -R_cam_world.T @ t_cam_world)
    intrinsics = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), np.zeros(5))
    camera = nominal.replace(intrinsics=intrinsics, stage=stage)
    return PaperFit(camera, descent.cost_start, descent.cost, descent.steps, _reprojection_rms(camera, observations))
