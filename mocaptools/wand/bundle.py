"""The wand calibration's bundle adjustment: every camera and every pose of the wand at once.

This module owns the joint fit of a wand session (:func:`adjust`): every
camera's parameters (those of :mod:`mocaptools.calibration.model`: intrinsics,
lens, home pose, both axes, joint gains and harmonics, encoders' time offset
and backlashes) together with the wand's pose at every time step used, on the
reprojection error of the wand's markers and of the ground frame's.

The wand
--------
A wand is rigid and straight: its markers lie at fixed distances ``along_m``
from its first end, so a time step's pose is five numbers, the first end's
position (3) and the direction (2 angles in the plane perpendicular to it).
The distances are thus exact constraints, and they fix the scale. The ground
frame's markers are fixed points of the world frame: their observations fix
the origin and the axes (and the scale again).

The solver
----------
Levenberg-Marquardt on the normal equations, with the wand's poses eliminated
by the Schur complement: each pose couples only with the cameras that saw it,
so the reduced system is that of the cameras alone (a few hundred
parameters), whatever the number of time steps. A camera's Jacobian is taken
by forward differences as in the control-point fit
(:func:`mocaptools.calibration.solver.observation_jacobian`); a point's by
forward differences of its three coordinates. The weak priors of the
control-point fit on the encoders' harmonics and the joints' backlashes apply.
A Huber loss per observation (by iteratively reweighted least squares) serves
the coarse stages; plain least squares the last. The cameras' covariance is
``sigma^2 S^-1`` of the reduced system (the poses marginalised).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from ..calibration.correspondences import Matches
from ..calibration.model import CameraModel, JointReadings
from ..calibration.solver import _PRIOR, _PRIOR_SIGMA, observation_jacobian

log = logging.getLogger(__name__)

__all__ = ["WandPoses", "CameraBlock", "Adjustment", "adjust"]

_POINT_STEP_M = 1e-6       # the forward-difference step of a point's coordinate


@dataclass
class WandPoses:
    """The wand at every time step of the fit, and the fixed points of the ground frame.

    An observation names its point by one index: ``step * n + marker`` for
    the wand's markers (``n`` of them), ``n_steps * n + g`` for the ground
    frame's marker ``g``.

    Attributes
    ----------
    origin_world : ndarray, shape (n_steps, 3)
        The wand's first end marker at each step, world frame, metres.
    direction_world : ndarray, shape (n_steps, 3)
        Its unit direction, from the first end to the last.
    along_m : ndarray, shape (n,)
        The markers' distances along the wand from its first end, metres.
    ground_world : ndarray, shape (k, 3)
        The ground frame's markers, world frame, metres.
    """

    origin_world: np.ndarray
    direction_world: np.ndarray
    along_m: np.ndarray
    ground_world: np.ndarray

    @property
    def n_steps(self) -> int:
        """Time steps."""
        return len(self.origin_world)

    def markers_world(self) -> np.ndarray:
        """The wand's markers at every step, shape (n_steps, n, 3), metres."""
        return self.origin_world[:, None, :] + self.along_m[None, :, None] * self.direction_world[:, None, :]

    def points_world(self) -> np.ndarray:
        """Every point by its index (the wand's markers step by step, then the ground frame's), shape
        (n_steps * n + k, 3)."""
        return np.concatenate([self.markers_world().reshape(-1, 3), self.ground_world])

    def moved(self, delta: np.ndarray) -> "WandPoses":
        """The poses moved by ``delta`` (n_steps, 5): the origin's offset, then the direction's two angles
        in its :meth:`bases`."""
        bases = self.bases()
        direction = self.direction_world + np.einsum("sk,skj->sj", delta[:, 3:], bases)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        return replace(self, origin_world=self.origin_world + delta[:, :3], direction_world=direction)

    def bases(self) -> np.ndarray:
        """Each direction's perpendicular plane, shape (n_steps, 2, 3): as
        :func:`mocaptools.pantilt.perpendicular_basis` makes it, for every step at once."""
        d = self.direction_world
        helper = np.eye(3)[np.argmin(np.abs(d), axis=1)]
        e1 = np.cross(d, helper)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        return np.stack([e1, np.cross(d, e1)], axis=1)

    def subset(self, steps: np.ndarray) -> "WandPoses":
        """The poses of ``steps`` only (indices)."""
        return replace(self, origin_world=self.origin_world[steps], direction_world=self.direction_world[steps])


@dataclass
class CameraBlock:
    """One camera in the fit: its model, parameters and observations.

    Attributes
    ----------
    model : CameraModel
    x : ndarray, shape (len(PARAMETER_NAMES),)
        Its parameters.
    mask : ndarray of bool, shape (len(PARAMETER_NAMES),)
        Those the fit moves.
    matches : Matches
        Its observations; ``point`` indexes :meth:`WandPoses.points_world`.
    readings : JointReadings
        Their joints.
    """

    model: CameraModel
    x: np.ndarray
    mask: np.ndarray
    matches: Matches
    readings: JointReadings

    @property
    def n_free(self) -> int:
        """Parameters moved."""
        return int(self.mask.sum())

    def residuals(self, x: np.ndarray, points_world: np.ndarray) -> np.ndarray:
        """Its reprojection residuals at parameters ``x`` and points ``points_world`` (by index), shape (2 m,)."""
        seen = np.ascontiguousarray(points_world[self.matches.point])
        return self.model.residuals(x, self.readings, seen, self.matches.uv_px)


@dataclass
class Adjustment:
    """The solution of :func:`adjust`.

    Attributes
    ----------
    cameras : list of CameraBlock
        With the solution's parameters.
    poses : WandPoses
    residuals_px : list of ndarray, shape (m, 2)
        Each camera's residuals, projected minus observed.
    covariance : list of ndarray, shape (n_free, n_free)
        Each camera's parameters' covariance (the poses marginalised).
    iterations : int
    cost : float
        The final cost (half the sum of squared residuals, or the Huber loss).
    """

    cameras: list
    poses: WandPoses
    residuals_px: list
    covariance: list
    iterations: int
    cost: float


def _weights(r: np.ndarray, huber_px: Optional[float]) -> np.ndarray:
    """The IRLS weights of the Huber loss per observation, repeated for u and v (ones without it)."""
    if huber_px is None:
        return np.ones(len(r))
    norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
    return np.repeat(np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-300)), 2)


def _cost(r: np.ndarray, huber_px: Optional[float]) -> float:
    """The Huber loss per observation of residuals ``r`` (half the sum of squares without it)."""
    if huber_px is None:
        return 0.5 * float(r @ r)
    norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
    return float(np.sum(np.where(norm <= huber_px, 0.5 * norm ** 2, huber_px * (norm - 0.5 * huber_px))))


def _total_cost(cameras: list, xs: list, points_world: np.ndarray, huber_px: Optional[float]) -> float:
    """Every camera's loss plus the priors'."""
    total = 0.0
    for cam, x in zip(cameras, xs):
        total += _cost(cam.residuals(x, points_world), huber_px)
        prior = x[_PRIOR] / _PRIOR_SIGMA
        total += 0.5 * float(prior @ prior)
    return total


@dataclass
class _Normal:
    """The normal equations of one iteration."""

    U: list            # per camera, (n_free, n_free)
    g_cam: list        # per camera, (n_free,)
    V: np.ndarray      # (n_steps, 5, 5)
    g_pose: np.ndarray  # (n_steps, 5)
    W: np.ndarray      # (n_steps, n_cam_free, 5)


def _point_jacobian(cam: CameraBlock, x: np.ndarray, points_world: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The residuals' derivative by each observation's point, shape (2 m, 3)."""
    seen = np.ascontiguousarray(points_world[cam.matches.point])
    out = np.empty((len(r), 3))
    for k in range(3):
        probe = seen.copy()
        probe[:, k] += _POINT_STEP_M
        out[:, k] = (cam.model.residuals(x, cam.readings, probe, cam.matches.uv_px) - r) / _POINT_STEP_M
    return out


def _normal_equations(cameras: list, poses: WandPoses, huber_px: Optional[float]) -> _Normal:
    """The weighted normal equations of every camera and pose at the current solution."""
    n = len(poses.along_m)
    n_wand = poses.n_steps * n
    points_world = poses.points_world()
    bases = poses.bases()
    offsets = np.concatenate([[0], np.cumsum([c.n_free for c in cameras])])
    V = np.zeros((poses.n_steps, 5, 5))
    g_pose = np.zeros((poses.n_steps, 5))
    W = np.zeros((poses.n_steps, offsets[-1], 5))
    U, g_cam = [], []
    for c, cam in enumerate(cameras):
        free = np.flatnonzero(cam.mask)
        r = cam.residuals(cam.x, points_world)
        w = _weights(r, huber_px)
        Jc = observation_jacobian(cam.model, cam.x, free, cam.readings,
                                  np.ascontiguousarray(points_world[cam.matches.point]), cam.matches.uv_px, r)
        prior_at = np.flatnonzero(np.isin(free, _PRIOR))
        A = Jc.T @ (Jc * w[:, None])
        g = Jc.T @ (w * r)
        for k in prior_at:
            sigma = _PRIOR_SIGMA[list(_PRIOR).index(free[k])]
            A[k, k] += 1.0 / sigma ** 2
            g[k] += cam.x[free[k]] / sigma ** 2
        U.append(A)
        g_cam.append(g)
        # the wand's rows: their pose's Jacobian, accumulated step by step
        point = np.repeat(cam.matches.point, 2)
        rows = np.flatnonzero(point < n_wand)
        if not len(rows):
            continue
        Jp = _point_jacobian(cam, cam.x, points_world, r)[rows]
        step, marker = point[rows] // n, point[rows] % n
        s = poses.along_m[marker][:, None]
        Jpose = np.concatenate([Jp, s * np.einsum("rk,rjk->rj", Jp, bases[step])], axis=1)     # (rows, 5)
        wr = w[rows]
        order = np.argsort(step, kind="stable")
        step, Jpose, wr, rr, Jcr = step[order], Jpose[order], wr[order], r[rows][order], Jc[rows][order]
        starts = np.flatnonzero(np.concatenate([[True], np.diff(step) > 0]))
        at = step[starts]
        V[at] += np.add.reduceat(np.einsum("ri,rj->rij", Jpose * wr[:, None], Jpose), starts, axis=0)
        g_pose[at] += np.add.reduceat(Jpose * (wr * rr)[:, None], starts, axis=0)
        W[at, offsets[c]:offsets[c + 1]] += np.add.reduceat(np.einsum("ri,rj->rij", Jcr * wr[:, None], Jpose),
                                                            starts, axis=0)
    return _Normal(U, g_cam, V, g_pose, W)


def _solve_step(normal: _Normal, lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The damped step of the cameras (all free parameters, concatenated) and of the poses (n_steps, 5),
    and the reduced system (for the covariance at ``lam`` 0)."""
    sizes = [len(g) for g in normal.g_cam]
    total = int(sum(sizes))
    S = np.zeros((total, total))
    at = 0
    for A, size in zip(normal.U, sizes):
        S[at:at + size, at:at + size] = A + lam * np.diag(np.maximum(np.diag(A), 1e-12))
        at += size
    g = np.concatenate(normal.g_cam) if total else np.zeros(0)
    V = normal.V + lam * np.einsum("sii->si", normal.V)[:, :, None] * np.eye(5)[None] + 1e-12 * np.eye(5)[None]
    try:
        Vinv = np.linalg.inv(V)
    except np.linalg.LinAlgError:                                    # a pose its observations do not fix
        Vinv = np.linalg.pinv(V, hermitian=True)
    Y = normal.W @ Vinv                                                  # (n_steps, total, 5)
    n_steps = len(V)
    S -= Y.transpose(1, 0, 2).reshape(total, n_steps * 5) @ normal.W.transpose(1, 0, 2).reshape(total, n_steps * 5).T
    rhs = -(g - np.einsum("sij,sj->i", Y, normal.g_pose))
    try:
        d_cam = np.linalg.solve(S, rhs)
    except np.linalg.LinAlgError:
        d_cam = np.linalg.lstsq(S, rhs, rcond=None)[0]
    d_pose = -np.einsum("sij,sj->si", Vinv, normal.g_pose + np.einsum("sij,i->sj", normal.W, d_cam))
    return d_cam, d_pose, S


def _split(cameras: list, d_cam: np.ndarray) -> list:
    """The cameras' parameters moved by the concatenated step ``d_cam``."""
    xs, at = [], 0
    for cam in cameras:
        x = cam.x.copy()
        free = np.flatnonzero(cam.mask)
        x[free] += d_cam[at:at + len(free)]
        at += len(free)
        xs.append(x)
    return xs


def _covariances(cameras: list, poses: WandPoses, S: np.ndarray) -> list:
    """Each camera's covariance ``sigma^2 S^-1`` (its block), sigma from the residuals."""
    points_world = poses.points_world()
    n_obs = sum(len(c.matches) for c in cameras)
    n_free = S.shape[0] + 5 * poses.n_steps
    rss = sum(float(np.sum(c.residuals(c.x, points_world) ** 2)) for c in cameras)
    sigma2 = rss / max(2 * n_obs - n_free, 1)
    scale = np.sqrt(np.maximum(np.diag(S), 1e-300))
    inv = np.linalg.pinv(S / scale[:, None] / scale[None, :], rcond=1e-12, hermitian=True) / scale[:, None] \
        / scale[None, :]
    out, at = [], 0
    for cam in cameras:
        out.append(sigma2 * inv[at:at + cam.n_free, at:at + cam.n_free])
        at += cam.n_free
    return out


def adjust(cameras: list, poses: WandPoses, huber_px: Optional[float], max_iterations: int = 30,
           progress=None) -> Adjustment:
    """Levenberg-Marquardt on every camera's free parameters and every wand pose at once.

    Parameters
    ----------
    cameras : list of CameraBlock
        The start, and what each camera frees.
    poses : WandPoses
        The start of the wand's poses, and the ground frame.
    huber_px : float, optional
        The Huber loss's scale per observation, pixels; None for plain least squares.
    max_iterations : int
    progress : callable, optional
        Called with (iteration, cost) after each iteration.

    Returns
    -------
    Adjustment
        Its covariances are taken at the solution (with the weights of its loss).
    """
    cameras = [replace(c, x=c.x.copy()) for c in cameras]
    current = _total_cost(cameras, [c.x for c in cameras], poses.points_world(), huber_px)
    lam = 1e-3
    iteration = 0
    normal = _normal_equations(cameras, poses, huber_px)
    for iteration in range(1, max_iterations + 1):
        accepted = False
        for _ in range(10):
            d_cam, d_pose, _S = _solve_step(normal, lam)
            xs = _split(cameras, d_cam)
            trial = poses.moved(d_pose)
            cost = _total_cost(cameras, xs, trial.points_world(), huber_px)
            if cost < current:
                gain = current - cost
                for cam, x in zip(cameras, xs):
                    cam.x = x
                poses, current, accepted = trial, cost, True
                lam = max(lam / 5, 1e-9)
                break
            lam *= 8
        if progress is not None:
            progress(iteration, current)
        log.debug("wand adjustment: iteration %d, cost %.6g, lambda %.1g", iteration, current, lam)
        if not accepted or gain < 1e-10 * max(current, 1e-12):
            break
        normal = _normal_equations(cameras, poses, huber_px)
    _, _, S = _solve_step(_normal_equations(cameras, poses, huber_px), 0.0)
    points_world = poses.points_world()
    residuals = [c.residuals(c.x, points_world).reshape(-1, 2) for c in cameras]
    return Adjustment(cameras, poses, residuals, _covariances(cameras, poses, S), iteration, current)
