"""Pan-tilt stage kinematics as a product of exponentials.

Each joint is a rotation about a line in space (a zero-pitch screw axis, as in
Lynch & Park, *Modern Robotics*, ``FKinSpace``). With ``Rot(L, a)`` the rotation
by angle ``a`` (right-hand rule about ``L.direction``) about the line ``L``
through ``L.point``, the camera pose is (FORMAT.md section 2)::

    world_from_cam(pan, tilt) = Rot(pan_axis, pan) @ Rot(tilt_axis, tilt) @ world_from_cam_home

Both axes are given in world coordinates at pan = tilt = 0; the tilt axis is
carried by the pan stage, which the order of the product expresses. Unlike
Denavit-Hartenberg parameters this has no singularity when the axes are nearly
parallel, intersect or are offset from each other and from the optical centre.

Poses are ``(R, t)`` pairs with ``p_world = R @ p_cam + t``, vectorised over
leading (time) dimensions: ``R`` has shape ``(..., 3, 3)``, ``t`` ``(..., 3)``.

The joint angles are the encoders' readings ``r`` through each joint's model
(:func:`encoder_angle`, FORMAT.md section 2): a gain and the harmonics of errors
that repeat k times a revolution (eccentricity, gear errors)::

    angle = scale * r + sum_k (c_k cos(k r) + s_k sin(k r))
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Iterable, Optional

import numpy as np

from .errors import ShapeError

REVERSAL_SIGMAS = 10.0          # the readings' mean back this many of its sigmas from its extreme: the joint turned
SMOOTH_STATES = 16              # the joint states of that running mean
_LAG = (SMOOTH_STATES - 1) // 2  # how many states the running mean trails the readings by
NOISE_STATES = 256              # the joint states the readings' noise is measured on

__all__ = ["Axis", "PanTilt", "JointHistory", "gear_sides", "rotation_matrix", "rotation_about_line", "skew", "perpendicular_basis", "encoder_angle",
           "encoder_angle_derivative"]


def encoder_angle(reading_rad, scale: float = 1.0, harmonics: Iterable = ()) -> np.ndarray:
    """A joint's angle from its encoder reading: gain plus harmonic errors.

    Parameters
    ----------
    reading_rad : float or ndarray, shape (...)
        Encoder readings, radians.
    scale : float
        The joint's gain.
    harmonics : sequence of (k, c_k, s_k)
        Error terms, radians, each repeating ``k`` times a revolution (k = 1, 2, ...).

    Returns
    -------
    ndarray, shape (...)
        ``scale * r + sum_k (c_k cos(k r) + s_k sin(k r))``, radians.
    """
    r = np.asarray(reading_rad, dtype=float)
    angle = scale * r
    for k, c, s in _terms(harmonics):
        angle = angle + (c * np.cos(k * r) + s * np.sin(k * r))
    return angle


def encoder_angle_derivative(reading_rad, scale: float = 1.0, harmonics: Iterable = ()) -> np.ndarray:
    """The derivative of :func:`encoder_angle` with respect to the reading, shape (...).

    ``scale + sum_k k (s_k cos(k r) - c_k sin(k r))``; positive where the map is
    monotone (any realistic encoder: the harmonics are small).

    Parameters
    ----------
    reading_rad : float or ndarray, shape (...)
        Encoder readings, radians.
    scale : float
        The joint's gain.
    harmonics : sequence of (k, c_k, s_k)
        Error terms, radians, each repeating ``k`` times a revolution (k = 1, 2, ...).

    Returns
    -------
    ndarray, shape (...)
        ``d angle / d reading`` at each reading, dimensionless (radians per radian).

    Raises
    ------
    ShapeError
        If ``harmonics`` is not a sequence of ``(k, c_k, s_k)`` numbers.
    """
    r = np.asarray(reading_rad, dtype=float)
    slope = np.full(r.shape, float(scale))
    for k, c, s in _terms(harmonics):
        slope = slope + k * (s * np.cos(k * r) - c * np.sin(k * r))
    return slope


def _terms(harmonics: Iterable) -> list[tuple[float, float, float]]:
    try:
        return [(float(k), float(c), float(s)) for k, c, s in harmonics]
    except (TypeError, ValueError):
        raise ShapeError(f"Expected `harmonics` as a sequence of (k, c_k, s_k), got {harmonics!r:.80}.") from None


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix of ``v``, shape (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    zero = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([zero, -v[..., 2], v[..., 1]], axis=-1),
            np.stack([v[..., 2], zero, -v[..., 0]], axis=-1),
            np.stack([-v[..., 1], v[..., 0], zero], axis=-1),
        ],
        axis=-2,
    )


def rotation_matrix(direction: np.ndarray, angle_rad) -> np.ndarray:
    """Rotation by ``angle_rad`` about ``direction`` (Rodrigues' formula).

    Parameters
    ----------
    direction : ndarray, shape (3,) or (..., 3)
        Rotation axis; it is normalised here.
    angle_rad : float or ndarray, shape (...)
        Rotation angle, right-hand rule.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    direction = np.asarray(direction, dtype=float)
    norm = np.linalg.norm(direction, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ShapeError("Expected a non-zero rotation axis direction, got [0, 0, 0].")
    k = skew(direction / norm)
    angle = np.asarray(angle_rad, dtype=float)[..., None, None]
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def rotation_about_line(direction, point, angle_rad) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion rotating space by ``angle_rad`` about a line.

    Parameters
    ----------
    direction : ndarray, shape (3,)
        Direction of the line (any length).
    point : ndarray, shape (3,)
        Any point on the line.
    angle_rad : float or ndarray, shape (...)
        Rotation angle, right-hand rule about ``direction``.

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
    t : ndarray, shape (..., 3)
        ``p' = R @ p + t``; points on the line stay where they are.
    """
    point = np.asarray(point, dtype=float)
    R = rotation_matrix(direction, angle_rad)
    return R, point - R @ point


@dataclass(frozen=True)
class Axis:
    """A rotation axis: a line through ``point`` along unit ``direction``."""

    direction: np.ndarray
    point: np.ndarray

    def __post_init__(self):
        direction = np.asarray(self.direction, dtype=float).reshape(3)
        norm = np.linalg.norm(direction)
        if not np.isfinite(norm) or norm == 0:
            raise ShapeError(f"Expected a finite non-zero axis direction, got {direction.tolist()}.")
        object.__setattr__(self, "direction", direction / norm)
        object.__setattr__(self, "point", np.asarray(self.point, dtype=float).reshape(3))

    def closest_point(self, to: np.ndarray) -> np.ndarray:
        """The point of the axis nearest to ``to`` (the axis's canonical point for ``to``)."""
        to = np.asarray(to, dtype=float)
        return self.point + np.dot(to - self.point, self.direction) * self.direction


@dataclass(frozen=True)
class PanTilt:
    """A camera on a pan-tilt stage: both axes and the home pose, world frame."""

    pan_axis: Axis
    tilt_axis: Axis
    R_world_cam_home: np.ndarray
    t_world_cam_home: np.ndarray

    def world_from_cam(self, pan_rad, tilt_rad) -> tuple[np.ndarray, np.ndarray]:
        """Camera pose for joint angles, vectorised over time.

        Parameters
        ----------
        pan_rad, tilt_rad : float or ndarray, shape (...)
            Joint angles (the readings already through the joint model, :func:`encoder_angle`).

        Returns
        -------
        R_world_cam : ndarray, shape (..., 3, 3)
        t_world_cam : ndarray, shape (..., 3)
            The camera centre in the world is ``t_world_cam``.
        """
        pan_rad, tilt_rad = np.broadcast_arrays(np.asarray(pan_rad, float), np.asarray(tilt_rad, float))
        R_pan, t_pan = rotation_about_line(self.pan_axis.direction, self.pan_axis.point, pan_rad)
        R_tilt, t_tilt = rotation_about_line(self.tilt_axis.direction, self.tilt_axis.point, tilt_rad)
        R_home = np.asarray(self.R_world_cam_home, float)
        t_home = np.asarray(self.t_world_cam_home, float)
        R = R_pan @ R_tilt @ R_home
        t_tilted = (R_tilt @ t_home[:, None])[..., 0] + t_tilt
        t = (R_pan @ t_tilted[..., None])[..., 0] + t_pan
        return R, t

    def cam_from_world(self, pan_rad, tilt_rad) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`world_from_cam`: ``p_cam = R @ p_world + t``."""
        R, t = self.world_from_cam(pan_rad, tilt_rad)
        R_inv = np.swapaxes(R, -1, -2)
        return R_inv, -(R_inv @ t[..., None])[..., 0]


def perpendicular_basis(direction: np.ndarray) -> np.ndarray:
    """Two unit vectors perpendicular to unit ``direction`` and to each other, shape (2, 3):
    the plane in which a fitted axis direction moves (its length is no parameter)."""
    helper = np.eye(3)[np.argmin(np.abs(direction))]
    e1 = np.cross(direction, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(direction, e1)])


class JointHistory:
    """The recent states of one joint: stamps, raw readings and the side of the gears' play.

    The side is the direction of the joint's last motion (+1 up, -1 down; 0 before
    its first motion, where the play's side is unknown and the middle of it the
    best guess): backlash makes the reading lag the angle by half the play in that
    direction. It is tracked on the readings' running mean over ``SMOOTH_STATES``
    states: the joint has turned once that mean is ``REVERSAL_SIGMAS`` times its own
    noise back from its extreme, and the states from where the mean last left the
    extreme (the end of a rest there, not the rest's noisiest state) take the new
    side. The mean sees a stage's last small settling swing (a few hundred
    microradians, well beyond the play, yet only ten or so sigmas of the raw
    readings) and still no noise at rest. The noise comes from the second
    differences of the first ``NOISE_STATES`` states (robustly: a smooth motion adds
    little to them).
    """

    __slots__ = ("t", "p", "m", "side", "head", "way", "extremes", "reversal")

    def __init__(self) -> None:
        self.t: list[int] = []
        self.p: list[float] = []
        self.m: list[float] = []         # running mean of the last SMOOTH_STATES readings
        self.side: list[int] = []
        self.head = 0
        self.way = 0
        self.reversal = math.inf
        # (index, running mean) of the extreme in the direction of motion; before the first
        # motion, of the lowest and of the highest
        self.extremes: list = []

    def add(self, t: int, p: float) -> None:
        """Append one joint state and update the side of the gears' play.

        A state stamped as the last one replaces its reading; one stamped earlier is ignored
        (stamps going backwards are for the caller to raise).

        Parameters
        ----------
        t : int
            The state's stamp, nanoseconds.
        p : float
            The joint's raw encoder reading, radians.
        """
        if len(self.t) > self.head and t <= self.t[-1]:
            if t == self.t[-1]:
                self.p[-1] = p           # equal stamps keep the last sample, as Recording does
                self.m[-1] = self._mean()
            return                       # stamps going backwards are the assembler's error to raise
        i = len(self.p)
        self.t.append(t)
        self.p.append(p)
        m = self._mean()
        self.m.append(m)
        self.side.append(self.way)
        if not self.extremes:
            self.extremes = [(i, m), (i, m)]
            return
        if i == NOISE_STATES:
            y = np.array(self.p)
            noise = 1.4826 * float(np.median(np.abs(y[2:] - 2 * y[1:-1] + y[:-2]))) / math.sqrt(6)
            self.reversal = REVERSAL_SIGMAS * max(noise, 1e-9) / math.sqrt(SMOOTH_STATES)
        if self.way == 0:
            (lo, m_lo), (hi, m_hi) = self.extremes
            if m < m_lo:
                self.extremes[0] = (i, m)
            elif m > m_hi:
                self.extremes[1] = (i, m)
            if m - m_lo > self.reversal:
                self._turn(lo, 1)
            elif m_hi - m > self.reversal:
                self._turn(hi, -1)
        else:
            at, m_at = self.extremes[0]
            if self.way * (m - m_at) > 0:
                self.extremes[0] = (i, m)                    # further the same way
            elif abs(m - m_at) > self.reversal:
                self._turn(at, -self.way)

    def _mean(self) -> float:
        recent = self.p[max(len(self.p) - SMOOTH_STATES, self.head):]
        return math.fsum(recent) / len(recent)

    def _turn(self, at: int, way: int) -> None:
        """The joint turned at running-mean index ``at`` and has gone ``way`` since: the
        states from where the mean last left the extreme (the end of a rest there; the
        mean trails the readings by ``_LAG`` states) take the new side."""
        n = len(self.p)
        m_at = self.m[at]
        left = next(k for k in range(n - 1, at - 1, -1) if abs(self.m[k] - m_at) <= 0.5 * self.reversal)
        start = max(left - _LAG + 1, self.head)
        self.side[start:n] = [way] * (n - start)
        self.way = way
        best = max(range(max(at, self.head), n), key=lambda k: way * self.m[k])
        self.extremes = [(best, self.m[best])]

    def after(self, q: int) -> int:
        """How many states lie after ``q``."""
        return len(self.t) - bisect.bisect_right(self.t, q, self.head)

    def settled(self, q: int) -> bool:
        """Whether the side at ``q`` can change no more (the joint has turned or moved on since)."""
        return self.way != 0 and self.extremes[0][0] - _LAG >= bisect.bisect_right(self.t, q, self.head)

    def window(self, q: int, k: int) -> Optional[tuple[np.ndarray, np.ndarray, int]]:
        """The ``k`` states around ``q`` (half after it where there are) and the side at ``q``,
        or None if fewer states are held."""
        n = len(self.t) - self.head
        if n < k:
            return None
        i = bisect.bisect_right(self.t, q, self.head)
        lo = min(max(i - k // 2, self.head), len(self.t) - k)
        nearest = i if i < len(self.t) and (i == self.head or self.t[i] - q < q - self.t[i - 1]) else i - 1
        return (np.array(self.t[lo:lo + k], dtype=np.int64), np.array(self.p[lo:lo + k], dtype=float),
                self.side[max(nearest, self.head)])

    def trim(self, cutoff: int, keep: int) -> None:
        """Forget the states older than ``cutoff`` (keeping ``keep`` of them)."""
        i = bisect.bisect_left(self.t, cutoff, self.head) - keep
        if i > self.head:
            self.head = i
            if self.head > 4096 and self.head * 2 > len(self.t):
                del self.t[:self.head]
                del self.p[:self.head]
                del self.m[:self.head]
                del self.side[:self.head]
                self.extremes = [(j - self.head, v) for j, v in self.extremes]
                self.head = 0


def gear_sides(t_ns: np.ndarray, position: np.ndarray) -> np.ndarray:
    """The side of the gears' play at each state of a whole joint series, shape (n,)
    of -1, 0, +1 (see :class:`JointHistory`).

    Parameters
    ----------
    t_ns : ndarray of int64, shape (n,)
        The states' stamps, nanoseconds, increasing.
    position : ndarray of float, shape (n,)
        The joint's raw encoder readings, radians.

    Returns
    -------
    ndarray of float, shape (n,)
        -1 (last moved down), +1 (up) or 0 (before the first motion) at each state. A state
        not stamped after the one before it is left out, so the result is then shorter.
    """
    history = JointHistory()
    for t, p in zip(t_ns.tolist(), position.tolist()):
        history.add(t, p)
    return np.array(history.side, dtype=float)
