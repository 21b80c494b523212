"""The maximum-likelihood fit of one camera: Levenberg-Marquardt on its reprojection error.

This module owns the objective and its solver: the reprojection residuals of all
of a camera's observations at all stage poses at once (:class:`CameraModel`),
the weak Gaussian priors on the encoders' harmonics and the joints' backlashes,
a Huber loss by iteratively reweighted least squares for the coarse stages
(plain least squares, the maximum likelihood estimate for Gaussian image noise,
for the final one), the forward-difference Jacobian (:func:`observation_jacobian`),
the solver (:func:`solve`, whose result is a :class:`Solution`) and the
parameters' covariance ``sigma^2 (J^T J)^-1`` (:func:`covariance`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .correspondences import Matches
from .model import BACKLASH_NAMES, HARMONIC_NAMES, LENS, PARAMETER_INDEX, CameraModel, JointReadings

__all__ = ["HARMONIC_PRIOR_RAD", "BACKLASH_PRIOR_RAD", "Solution", "observation_jacobian", "solve", "covariance"]

# a Gaussian prior on the encoders' harmonics (radians): real eccentricities and gear errors
# are hundredths of a degree at most; the prior keeps a range that hardly determines them
# (a tilt stage's quarter turn) from trading them against the gains
HARMONIC_PRIOR_RAD = 1e-3
# and one on the backlashes (half the play, radians): a few thousandths of a degree in real
# stages; without it a joint that always came from the same side trades its backlash against
# the home pose, and a sweep of few speeds against the time offset
BACKLASH_PRIOR_RAD = 1e-4
_PRIOR = np.array([PARAMETER_INDEX[n] for n in HARMONIC_NAMES + BACKLASH_NAMES])
_PRIOR_SIGMA = np.array([HARMONIC_PRIOR_RAD] * len(HARMONIC_NAMES) + [BACKLASH_PRIOR_RAD] * len(BACKLASH_NAMES))

# finite-difference steps (times max(1, |x|)), by parameter
_STEP = np.array([1e-4] * 4 + [1e-7] * 14 + [1e-8] * 3 + [1e-7] * 3 + [1e-8] * 2 + [1e-7] * 2
                 + [1e-8] * 2 + [1e-7] * 2 + [1e-8] * 2 + [1e-8] * 4 + [1e-3] + [1e-8] * 2)


@dataclass
class Solution:
    """A least-squares solution.

    Attributes
    ----------
    x : ndarray, shape (len(PARAMETER_NAMES),)
        The parameters.
    fun : ndarray, shape (2 m + 6,)
        The residuals at ``x``: the observations' (pixels, u and v in turn), then
        the priors' (in their standard deviations).
    jac : ndarray, shape (2 m + 6, n_free)
        The Jacobian of ``fun`` over the free parameters at ``x``.
    iterations : int
        Iterations taken.
    """

    x: np.ndarray
    fun: np.ndarray
    jac: np.ndarray
    iterations: int

    @property
    def residuals_px(self) -> np.ndarray:
        """The observations' residuals, shape (m, 2), pixels."""
        return self.fun[:len(self.fun) - len(_PRIOR)].reshape(-1, 2)


def observation_jacobian(model: CameraModel, x: np.ndarray, free: np.ndarray, readings: JointReadings,
                         points_world: np.ndarray, uv_px: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The reprojection residuals' Jacobian at ``x``, by forward differences.

    The intrinsics and the lens act after the points are in the camera frame, so
    their columns reuse the ideal normalised points.

    Parameters
    ----------
    model : CameraModel
    x : ndarray, shape (len(PARAMETER_NAMES),)
    free : ndarray of int, shape (n_free,)
        The parameters to differentiate by (indices).
    readings : JointReadings
        The joints at each observation.
    points_world : ndarray, shape (m, 3)
        The point of each observation, world frame, metres.
    uv_px : ndarray, shape (m, 2)
        The observations, pixels.
    r : ndarray, shape (2 m,)
        The residuals at ``x`` (:meth:`CameraModel.residuals`).

    Returns
    -------
    ndarray, shape (2 m, n_free)
    """
    xy_ideal = model.normalised(x, readings, points_world)
    J = np.empty((len(r), len(free)))
    for k, j in enumerate(free):
        h = _STEP[j] * max(1.0, abs(x[j]))
        probe = x.copy()
        probe[j] += h
        if j < LENS.stop:
            J[:, k] = (model.lens_residuals(probe, xy_ideal, uv_px) - r) / h
        else:
            J[:, k] = (model.residuals(probe, readings, points_world, uv_px) - r) / h
    return J


def _huber_weights(r: np.ndarray, huber_px: Optional[float]) -> np.ndarray:
    """IRLS weights, shape (len(r),), of the Huber loss per observation (ones without it)."""
    if huber_px is None:
        return np.ones(len(r))
    norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
    w = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-300))
    return np.repeat(w, 2)


def _huber_cost(r: np.ndarray, huber_px: Optional[float]) -> float:
    """The Huber loss of residuals ``r`` per observation (half the sum of squares without it)."""
    if huber_px is None:
        return 0.5 * float(r @ r)
    norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
    return float(np.sum(np.where(norm <= huber_px, 0.5 * norm ** 2, huber_px * (norm - 0.5 * huber_px))))


def _prior_rows(free: np.ndarray) -> np.ndarray:
    """The priors' rows of the Jacobian over the free parameters, shape (6, n_free)."""
    rows = np.zeros((len(_PRIOR), len(free)))
    for row, (j, sigma) in enumerate(zip(_PRIOR, _PRIOR_SIGMA)):
        rows[row, free == j] = 1.0 / sigma
    return rows


def solve(model: CameraModel, x: np.ndarray, mask: np.ndarray, m: Matches, readings: JointReadings,
          points_world: np.ndarray, huber_px: Optional[float], max_iterations: int = 40) -> Solution:
    """Levenberg-Marquardt on the free parameters, Huber loss per observation by IRLS.

    The problem is small (a few dozen parameters), so the normal equations are
    solved directly; the Jacobian is taken by forward differences.

    Parameters
    ----------
    model : CameraModel
    x : ndarray, shape (len(PARAMETER_NAMES),)
        The start.
    mask : ndarray of bool, shape (len(PARAMETER_NAMES),)
        The free parameters (:func:`mocaptools.calibration.model.free_mask`).
    m : Matches
        The observations.
    readings : JointReadings
        The joints at each observation.
    points_world : ndarray, shape (n_points, 3)
        The control points, world frame, metres.
    huber_px : float, optional
        The Huber loss's scale, pixels; None for plain least squares.
    max_iterations : int

    Returns
    -------
    Solution
        Its Jacobian is taken afresh at the solution for plain least squares.
    """
    points_seen = np.ascontiguousarray(points_world[m.point], dtype=float)
    uv_obs = np.ascontiguousarray(m.uv_px, dtype=float)
    free = np.flatnonzero(mask)
    prior_rows = _prior_rows(free)

    def residuals(full):
        return np.concatenate([model.residuals(full, readings, points_seen, uv_obs), full[_PRIOR] / _PRIOR_SIGMA])

    def jacobian(full, r):
        return np.vstack([observation_jacobian(model, full, free, readings, points_seen, uv_obs, r[:-len(_PRIOR)]),
                          prior_rows])

    r = residuals(x)
    current = _huber_cost(r, huber_px)
    lam = 1e-3
    J = jacobian(x, r)
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        w = _huber_weights(r, huber_px)
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        accepted = False
        for _ in range(12):
            damped = A + lam * np.diag(np.maximum(np.diag(A), 1e-12))
            try:
                step = np.linalg.solve(damped, -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = x.copy()
            trial[free] += step
            r_trial = residuals(trial)
            c_trial = _huber_cost(r_trial, huber_px)
            if c_trial < current:
                accepted = True
                gain = current - c_trial
                x, r, current = trial, r_trial, c_trial
                lam = max(lam / 5, 1e-9)
                break
            lam *= 8
        if not accepted or gain < 1e-12 * max(current, 1e-12):
            break
        J = jacobian(x, r)
    return Solution(x, r, jacobian(x, r) if huber_px is None else J, iteration)


def covariance(solution: Solution, n_obs: int) -> np.ndarray:
    """The free parameters' covariance at the solution, ``sigma^2 (J^T J)^-1``.

    Parameters
    ----------
    solution : Solution
    n_obs : int
        Observations (each two residuals).

    Returns
    -------
    ndarray, shape (n_free, n_free)
        By the pseudo-inverse (of the column-scaled Jacobian, so that parameters
        of any unit compare).
    """
    J = solution.jac
    dof = max(2 * n_obs - J.shape[1], 1)
    sigma2 = float(np.sum(solution.residuals_px ** 2)) / dof
    # scale the columns so that the singular values compare parameters of any unit
    norms = np.linalg.norm(J, axis=0)
    norms[norms == 0] = 1.0
    _, s, vt = np.linalg.svd(J / norms, full_matrices=False)
    s_inv = np.where(s > s[0] * 1e-10, 1.0 / np.maximum(s, 1e-300), 1e10)
    cov = (vt.T * s_inv ** 2) @ vt * sigma2
    return cov / norms[:, None] / norms[None, :]
