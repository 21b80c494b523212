"""The motion of what the cameras look at: the walking subjects' markers, and points that stay still.

This module owns the subjects: 33 markers on a body (positions and outward
normals in the body frame, the limbs that swing), the walk (:class:`Walk`: a
Lissajous path over the studio floor with a gait), a group of up to three
subjects walking together (:class:`GroupWalk`, :func:`subject_walks`,
:func:`marker_names`), and the positions functions (:data:`PositionsFn`)
through which the image formation asks where the session's points are at any
instant: :class:`WalkPositions` for one subject, :class:`SubjectsPositions`
for all of a session's, :func:`still_positions` for control points and glints.

A group
-------
Several subjects walk as a group, so that they never collide and all stay in
the studio: the group's centre follows a Lissajous path like the lone
subject's, over the walking area shrunk by ``GROUP_RADIUS_M[1]``; each subject
keeps its own place around the centre (``2 pi i / n`` apart, the formation
turning once in ``GROUP_SPIN_PERIOD_S``) at its own distance, which sways
within ``GROUP_RADIUS_M`` at its own period; each walks with its own stride,
facing the way it moves. Pelvises stay within ``WALK_HALF_M`` and at least
``2 GROUP_RADIUS_M[0] sin(pi / n)`` apart (1.39 m for three). The bodies do not
hide one another's markers (a marker is hidden only by its own body's side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Optional

import numpy as np

from ..pantilt import rotation_matrix
from .studio import EPOCH_NS

__all__ = ["MARKER_NAMES", "WALK_HALF_M", "MAX_SUBJECTS", "GROUP_RADIUS_M", "GROUP_SPIN_PERIOD_S", "Walk",
           "GroupWalk", "WalkPlace", "PointsAt", "PositionsFn", "still_positions", "WalkPositions",
           "SubjectsPositions", "subject_walks", "marker_names"]

WALK_HALF_M = (3.6, 2.6)            # where the subject walks
MAX_SUBJECTS = 3
GROUP_RADIUS_M = (0.8, 1.2)         # a subject of a group from the group's centre, at least and at most
GROUP_SPIN_PERIOD_S = 60.0          # the group's formation turns once in this long

# name, position in the body frame (x forward, y left, z up; origin on the floor
# under the pelvis), outward surface normal, limb ("" rigid, or the swinging limb)
_BODY = [
    ("HEAD_TOP", (0.00, 0.00, 1.76), (0, 0, 1), ""),
    ("HEAD_F", (0.10, 0.00, 1.66), (1, 0, 0.3), ""),
    ("HEAD_B", (-0.10, 0.00, 1.66), (-1, 0, 0.3), ""),
    ("HEAD_L", (0.00, 0.08, 1.64), (0, 1, 0.3), ""),
    ("HEAD_R", (0.00, -0.08, 1.64), (0, -1, 0.3), ""),
    ("C7", (-0.09, 0.00, 1.46), (-1, 0, 0.2), ""),
    ("CLAV", (0.08, 0.00, 1.42), (1, 0, 0.2), ""),
    ("STRN", (0.11, 0.00, 1.28), (1, 0, 0), ""),
    ("T10", (-0.12, 0.00, 1.16), (-1, 0, 0), ""),
    ("L_SHO", (0.00, 0.19, 1.45), (0, 0.7, 0.7), ""),
    ("R_SHO", (0.00, -0.19, 1.45), (0, -0.7, 0.7), ""),
    ("L_ELB", (-0.02, 0.23, 1.16), (0, 1, 0), "L_ARM"),
    ("R_ELB", (-0.02, -0.23, 1.16), (0, -1, 0), "R_ARM"),
    ("L_WRI", (0.00, 0.25, 0.90), (0, 1, 0), "L_ARM"),
    ("R_WRI", (0.00, -0.25, 0.90), (0, -1, 0), "R_ARM"),
    ("L_HAND", (0.04, 0.25, 0.82), (0.5, 1, 0), "L_ARM"),
    ("R_HAND", (0.04, -0.25, 0.82), (0.5, -1, 0), "R_ARM"),
    ("L_ASIS", (0.11, 0.12, 1.00), (1, 0.3, 0), ""),
    ("R_ASIS", (0.11, -0.12, 1.00), (1, -0.3, 0), ""),
    ("L_PSIS", (-0.10, 0.06, 1.03), (-1, 0.2, 0), ""),
    ("R_PSIS", (-0.10, -0.06, 1.03), (-1, -0.2, 0), ""),
    ("L_THI", (0.07, 0.13, 0.72), (1, 0.6, 0), "L_LEG"),
    ("R_THI", (0.07, -0.13, 0.72), (1, -0.6, 0), "R_LEG"),
    ("L_KNE", (0.00, 0.14, 0.50), (0, 1, 0), "L_LEG"),
    ("R_KNE", (0.00, -0.14, 0.50), (0, -1, 0), "R_LEG"),
    ("L_TIB", (0.06, 0.12, 0.30), (1, 0.6, 0), "L_LEG"),
    ("R_TIB", (0.06, -0.12, 0.30), (1, -0.6, 0), "R_LEG"),
    ("L_ANK", (0.00, 0.13, 0.08), (0, 1, 0), "L_LEG"),
    ("R_ANK", (0.00, -0.13, 0.08), (0, -1, 0), "R_LEG"),
    ("L_HEE", (-0.09, 0.10, 0.04), (-1, 0, 0), "L_LEG"),
    ("R_HEE", (-0.09, -0.10, 0.04), (-1, 0, 0), "R_LEG"),
    ("L_TOE", (0.15, 0.10, 0.03), (1, 0, 0.5), "L_LEG"),
    ("R_TOE", (0.15, -0.10, 0.03), (1, 0, 0.5), "R_LEG"),
]
MARKER_NAMES = tuple(m[0] for m in _BODY)
_MARKERS_BODY = np.array([m[1] for m in _BODY], dtype=float)
_NORMALS_BODY = np.array([m[2] for m in _BODY], dtype=float)
_NORMALS_BODY /= np.linalg.norm(_NORMALS_BODY, axis=1, keepdims=True)
# limb: its pivot in the body frame (metres) and the sign of its swing
_LIMBS = {"L_ARM": ((0.0, 0.19, 1.45), 1.0), "R_ARM": ((0.0, -0.19, 1.45), -1.0),
          "L_LEG": ((0.0, 0.10, 0.95), -1.0), "R_LEG": ((0.0, -0.10, 0.95), 1.0)}
_LIMB_OF = [m[3] for m in _BODY]


class PointsAt(NamedTuple):
    """Points at some instants, and their outward normals when they have any.

    Attributes
    ----------
    points_world : ndarray, shape (n, m, 3)
        Positions in the world frame, metres, per instant and point.
    normals_world : ndarray, shape (n, m, 3), or None
        Unit outward normals in the world frame (a point faces the cameras on
        that side); None for points seen from every side.
    """

    points_world: np.ndarray
    normals_world: Optional[np.ndarray]


class WalkPlace(NamedTuple):
    """Where the walking subject is (:meth:`Walk.root`).

    Attributes
    ----------
    floor_xy_m : ndarray, shape (n, 2)
        The pelvis's position over the floor, world frame, metres.
    heading_rad : ndarray, shape (n,)
        The walking direction, about the world's z axis from its x axis.
    distance_m : ndarray, shape (n,)
        The distance walked since the walk's time 0.
    """

    floor_xy_m: np.ndarray
    heading_rad: np.ndarray
    distance_m: np.ndarray


@dataclass(frozen=True)
class Walk:
    """A smooth path over the studio floor (a Lissajous figure) and a gait.

    Attributes
    ----------
    phase_x, phase_y : float
        The phases of the path's two sinusoids, radians.
    period_x_s, period_y_s : float
        Their periods, seconds.
    stride_m : float
        The distance walked over one gait cycle (the limbs' swing).
    """

    phase_x: float
    phase_y: float
    period_x_s: float = 26.0
    period_y_s: float = 17.0
    stride_m: float = 1.4

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Walk":
        """A walk with random phases (two draws of ``rng``)."""
        return cls(rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi))

    def _speed(self, t_s: np.ndarray) -> np.ndarray:
        wx, wy = 2 * math.pi / self.period_x_s, 2 * math.pi / self.period_y_s
        ax, ay = WALK_HALF_M
        return np.hypot(ax * wx * np.cos(wx * t_s + self.phase_x), ay * wy * np.cos(wy * t_s + self.phase_y))

    def root(self, t_s: np.ndarray) -> WalkPlace:
        """Floor position, heading and walked distance at times ``t_s`` (n,), seconds.

        The distance is a trapezoid sum of the speed on 4000 steps up to the
        latest of ``t_s``, so it depends on all of ``t_s`` (see :meth:`distance_alone`).
        """
        floor_xy_m, heading_rad = self._place(t_s)
        # the distance walked: integral of the speed (closed form is elliptic; use a fine sum)
        grid = np.linspace(0.0, max(float(np.max(t_s)), 1e-3), 4000)
        sp = self._speed(grid)
        distance_m = np.concatenate([[0.0], np.cumsum(0.5 * (sp[1:] + sp[:-1]) * np.diff(grid))])
        return WalkPlace(floor_xy_m, heading_rad, np.interp(t_s, grid, distance_m))

    def floor_xy_m(self, t_s: np.ndarray) -> np.ndarray:
        """The pelvis's position over the floor at times ``t_s`` (n,), shape (n, 2), world frame, metres
        (:meth:`root`'s ``floor_xy_m``, without the walked distance)."""
        return self._place(np.asarray(t_s, dtype=float))[0]

    def _place(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Floor position (n, 2), metres, and heading (n,), radians, at ``t_s``."""
        wx, wy = 2 * math.pi / self.period_x_s, 2 * math.pi / self.period_y_s
        ax, ay = WALK_HALF_M
        x = ax * np.sin(wx * t_s + self.phase_x)
        y = ay * np.sin(wy * t_s + self.phase_y)
        vx = ax * wx * np.cos(wx * t_s + self.phase_x)
        vy = ay * wy * np.cos(wy * t_s + self.phase_y)
        return np.stack([x, y], axis=1), np.arctan2(vy, vx)

    def distance_alone(self, t_s: np.ndarray) -> np.ndarray:
        """The walked distance at each time as :meth:`root` gives it for that time alone.

        Parameters
        ----------
        t_s : ndarray, shape (n,)
            Times, seconds.

        Returns
        -------
        ndarray, shape (n,)
            Metres.
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        out = np.empty(len(t_s))
        for start in range(0, len(t_s), 256):            # rows of 4000: bounded memory
            t = t_s[start:start + 256]
            grid = np.linspace(0.0, np.maximum(t, 1e-3), 4000, axis=-1)
            sp = self._speed(grid)
            total = np.cumsum(0.5 * (sp[:, 1:] + sp[:, :-1]) * np.diff(grid, axis=-1), axis=-1)[:, -1]
            out[start:start + len(t)] = total
            for i in np.flatnonzero(t < 1e-3):           # before the grid's end: interpolate on it
                out[start + i] = self.root(t[i:i + 1]).distance_m[0]
        return out

    def markers(self, t_s: np.ndarray) -> PointsAt:
        """Marker positions and outward normals in the world frame at times ``t_s`` (n,), seconds.

        Returns
        -------
        PointsAt
            ``points_world`` and ``normals_world`` of shape (n, 33, 3), in the
            order of :data:`MARKER_NAMES`.
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        place = self.root(t_s)
        return self._body(place.floor_xy_m, place.heading_rad, place.distance_m)

    def markers_near(self, t_s: np.ndarray, delta_s: np.ndarray,
                     distance_m: Optional[np.ndarray] = None) -> PointsAt:
        """:meth:`markers` at ``t_s + delta_s``, each as if asked at ``t_s`` alone, then moved on.

        The walked distance is :meth:`distance_alone` at ``t_s`` (or
        ``distance_m``, its value) plus the distance over ``delta_s`` (a midpoint
        rule: exact to ~1e-11 m over milliseconds), so ``delta_s = 0`` gives
        exactly ``markers([t])``.

        Parameters
        ----------
        t_s, delta_s : ndarray, shape (n,)
            Times and their offsets, seconds.
        distance_m : ndarray, shape (n,), optional
            :meth:`distance_alone` at ``t_s``, when known.

        Returns
        -------
        PointsAt
            As :meth:`markers`.
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        delta_s = np.broadcast_to(np.asarray(delta_s, dtype=float), t_s.shape)
        if distance_m is None:
            base, inverse = np.unique(t_s, return_inverse=True)
            distance_m = self.distance_alone(base)[inverse]
        walked_m = np.array(distance_m, dtype=float)
        at_s = t_s
        moved = delta_s != 0
        if np.any(moved):
            walked_m[moved] += delta_s[moved] * self._speed(t_s[moved] + 0.5 * delta_s[moved])
            at_s = t_s + delta_s
        floor_xy_m, heading_rad = self._place(at_s)
        return self._body(floor_xy_m, heading_rad, walked_m)

    def _body(self, floor_xy_m: np.ndarray, heading_rad: np.ndarray, distance_m: np.ndarray) -> PointsAt:
        """The markers of the body placed at ``floor_xy_m`` facing ``heading_rad``, limbs swung for ``distance_m``."""
        gait_rad = 2 * math.pi * distance_m / self.stride_m
        markers_body = np.broadcast_to(_MARKERS_BODY, (len(distance_m),) + _MARKERS_BODY.shape).copy()
        normals_body = np.broadcast_to(_NORMALS_BODY, markers_body.shape).copy()
        for limb, (pivot, sign) in _LIMBS.items():
            idx = [i for i, name in enumerate(_LIMB_OF) if name == limb]
            amplitude = 0.35 if limb.endswith("LEG") else 0.3
            R_swing = rotation_matrix([0.0, 1.0, 0.0], sign * amplitude * np.sin(gait_rad))  # (n, 3, 3)
            pivot = np.asarray(pivot)
            markers_body[:, idx] = np.einsum("nij,nmj->nmi", R_swing, markers_body[:, idx] - pivot) + pivot
            normals_body[:, idx] = np.einsum("nij,nmj->nmi", R_swing, normals_body[:, idx])
        markers_body[:, :, 2] += 0.02 * np.cos(2 * gait_rad)[:, None]     # the body bobs twice a stride
        R_world_body = rotation_matrix([0.0, 0.0, 1.0], heading_rad)    # (n, 3, 3)
        markers_world = np.einsum("nij,nmj->nmi", R_world_body, markers_body)
        markers_world[:, :, :2] += floor_xy_m[:, None, :]
        return PointsAt(markers_world, np.einsum("nij,nmj->nmi", R_world_body, normals_body))


@dataclass(frozen=True)
class GroupWalk(Walk):
    """One subject of a group walking together (the module's docstring: *A group*).

    The group's centre follows the Lissajous path of :class:`Walk` (``phase_x``,
    ``phase_y``, the periods) over ``half_m``; the subject keeps its place
    around it: at the angle ``place_rad + 2 pi t / spin_period_s`` and the
    distance ``radius_m + sway_m sin(2 pi t / sway_period_s + sway_phase)``.
    It faces the way it moves; its limbs swing with its own ``stride_m``.

    Attributes
    ----------
    half_m : tuple of float
        The half extent of the centre's path, x and y, metres.
    place_rad : float
        The subject's angle around the centre at the walk's time 0, radians.
    radius_m, sway_m : float
        Its mean distance from the centre and the amplitude of the distance's sway, metres.
    sway_period_s, sway_phase : float
        The sway's period (seconds) and phase (radians).
    spin_period_s : float
        The formation turns once in this long (negative: clockwise), seconds.
    """

    half_m: tuple = (WALK_HALF_M[0] - GROUP_RADIUS_M[1], WALK_HALF_M[1] - GROUP_RADIUS_M[1])
    place_rad: float = 0.0
    radius_m: float = 1.0
    sway_m: float = 0.0
    sway_period_s: float = 10.0
    sway_phase: float = 0.0
    spin_period_s: float = GROUP_SPIN_PERIOD_S

    @classmethod
    def group(cls, path_rng: np.random.Generator, rng: np.random.Generator, n: int) -> tuple["GroupWalk", ...]:
        """``n`` subjects walking together.

        Parameters
        ----------
        path_rng : numpy.random.Generator
            The centre's path: two draws, as :meth:`Walk.random` makes a lone subject's.
        rng : numpy.random.Generator
            The formation (its first angle, the way it turns) and each subject's
            distance, sway and stride.
        n : int
            Subjects.

        Returns
        -------
        tuple of GroupWalk
        """
        phase_x, phase_y = path_rng.uniform(0, 2 * math.pi), path_rng.uniform(0, 2 * math.pi)
        first_rad = rng.uniform(0, 2 * math.pi)
        spin_s = GROUP_SPIN_PERIOD_S * (1.0 if rng.random() < 0.5 else -1.0)
        middle_m = 0.5 * (GROUP_RADIUS_M[0] + GROUP_RADIUS_M[1])
        most_sway_m = 0.5 * (GROUP_RADIUS_M[1] - GROUP_RADIUS_M[0])
        walks = []
        for i in range(n):
            sway_m = rng.uniform(0.3, 1.0) * most_sway_m
            sway_period_s = rng.uniform(7.0, 13.0)
            sway_phase = rng.uniform(0, 2 * math.pi)
            walks.append(cls(phase_x, phase_y, stride_m=float(rng.uniform(1.25, 1.55)),
                             place_rad=float(first_rad + 2 * math.pi * i / n), radius_m=middle_m,
                             sway_m=float(sway_m), sway_period_s=float(sway_period_s), sway_phase=float(sway_phase),
                             spin_period_s=spin_s))
        return tuple(walks)

    def _motion(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position (x, y) and velocity (vx, vy) over the floor at ``t_s`` (any shape), metres, m/s."""
        wx, wy = 2 * math.pi / self.period_x_s, 2 * math.pi / self.period_y_s
        ax, ay = self.half_m
        w_spin, w_sway = 2 * math.pi / self.spin_period_s, 2 * math.pi / self.sway_period_s
        angle = self.place_rad + w_spin * t_s
        radius = self.radius_m + self.sway_m * np.sin(w_sway * t_s + self.sway_phase)
        radius_rate = self.sway_m * w_sway * np.cos(w_sway * t_s + self.sway_phase)
        cos, sin = np.cos(angle), np.sin(angle)
        x = ax * np.sin(wx * t_s + self.phase_x) + radius * cos
        y = ay * np.sin(wy * t_s + self.phase_y) + radius * sin
        vx = ax * wx * np.cos(wx * t_s + self.phase_x) + radius_rate * cos - radius * w_spin * sin
        vy = ay * wy * np.cos(wy * t_s + self.phase_y) + radius_rate * sin + radius * w_spin * cos
        return x, y, vx, vy

    def _speed(self, t_s: np.ndarray) -> np.ndarray:
        _, _, vx, vy = self._motion(t_s)
        return np.hypot(vx, vy)

    def _place(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y, vx, vy = self._motion(t_s)
        return np.stack([x, y], axis=1), np.arctan2(vy, vx)


# positions(t_ns (N,), delta_ns (N,)) -> PointsAt with arrays (N, m, 3): the points at t + delta
PositionsFn = Callable[[np.ndarray, np.ndarray], PointsAt]


def still_positions(points_world: np.ndarray) -> PositionsFn:
    """The :data:`PositionsFn` of points that stay put and are seen from every side.

    Parameters
    ----------
    points_world : ndarray, shape (m, 3)
        The points in the world frame, metres.
    """
    def positions(t_ns, delta_ns):
        return PointsAt(np.broadcast_to(points_world, (len(t_ns),) + points_world.shape), None)
    return positions


@dataclass
class WalkPositions:
    """The :data:`PositionsFn` of a walk's markers over a session.

    The walk's time ``start_s`` is the session's first instant ``EPOCH_NS``. The
    walked distance at each stamp asked for is computed once (what
    :meth:`Walk.distance_alone` gives it) and kept, so the instants over an
    exposure move on from it as :meth:`Walk.markers_near` does.

    Attributes
    ----------
    walk : Walk
        The subject's walk.
    start_s : float
        The walk's time at ``EPOCH_NS``, seconds.
    """

    walk: Walk
    start_s: float
    _distance_at: dict = field(default_factory=dict, repr=False)    # stamp (ns) -> walked distance (m)

    def t_s(self, t_ns) -> np.ndarray:
        """The walk's time, seconds, at the stamps ``t_ns``."""
        return self.start_s + (np.asarray(t_ns) - EPOCH_NS) / 1e9

    def __call__(self, t_ns: np.ndarray, delta_ns: np.ndarray) -> PointsAt:
        """The markers at ``t_ns + delta_ns`` (both (n,), nanoseconds)."""
        missing = np.unique(t_ns[[int(t) not in self._distance_at for t in t_ns]])
        if len(missing):
            self._distance_at.update(zip(missing.tolist(), self.walk.distance_alone(self.t_s(missing)).tolist()))
        distance_m = np.array([self._distance_at[int(t)] for t in t_ns])
        return self.walk.markers_near(self.t_s(t_ns), delta_ns / 1e9, distance_m)


class SubjectsPositions:
    """The :data:`PositionsFn` of a session's subjects: their markers one subject after the other.

    Parameters
    ----------
    walks : sequence of Walk
        The subjects' walks (one: the lone subject, exactly as :class:`WalkPositions`).
    start_s : float
        The walks' time at ``EPOCH_NS``, seconds.
    """

    def __init__(self, walks, start_s: float):
        self.walks = tuple(walks)
        self.start_s = float(start_s)
        self._members = [WalkPositions(walk, start_s) for walk in self.walks]

    @property
    def n_markers(self) -> int:
        """The markers of all the subjects."""
        return len(self.walks) * len(MARKER_NAMES)

    def t_s(self, t_ns) -> np.ndarray:
        """The walks' time, seconds, at the stamps ``t_ns``."""
        return self._members[0].t_s(t_ns)

    def __call__(self, t_ns: np.ndarray, delta_ns: np.ndarray) -> PointsAt:
        """The markers at ``t_ns + delta_ns`` (both (n,), nanoseconds), shape (n, n_markers, 3)."""
        if len(self._members) == 1:
            return self._members[0](t_ns, delta_ns)
        return _joined([member(t_ns, delta_ns) for member in self._members])

    def markers(self, t_s: np.ndarray) -> PointsAt:
        """Every subject's markers at the walks' times ``t_s`` (n,) (:meth:`Walk.markers`)."""
        if len(self.walks) == 1:
            return self.walks[0].markers(t_s)
        return _joined([walk.markers(t_s) for walk in self.walks])

    def centre_xy_m(self, t_s: np.ndarray) -> np.ndarray:
        """The subjects' centroid over the floor (the mean of their pelvises) at the walks' times ``t_s`` (n,),
        shape (n, 2), world frame, metres; for one subject its pelvis's position."""
        if len(self.walks) == 1:
            return self.walks[0].floor_xy_m(t_s)
        return np.mean([walk.floor_xy_m(t_s) for walk in self.walks], axis=0)


def _joined(parts: list) -> PointsAt:
    """The points of several :class:`PointsAt` side by side (axis 1)."""
    return PointsAt(np.concatenate([p.points_world for p in parts], axis=1),
                    np.concatenate([p.normals_world for p in parts], axis=1))


def subject_walks(seed: int, n_subjects: int = 1) -> tuple[Walk, ...]:
    """The walks of a capture's subjects for ``seed``.

    One subject: :meth:`Walk.random` of the stream ``[seed, 4]``, the capture's
    walk of every earlier version. Several: a group (:meth:`GroupWalk.group`),
    its centre's path from that stream, the rest from ``[seed, 4, 1]``.

    Raises
    ------
    ValueError
        If ``n_subjects`` is not 1 to ``MAX_SUBJECTS``.
    """
    if not 1 <= n_subjects <= MAX_SUBJECTS:
        raise ValueError(f"Expected 1 to {MAX_SUBJECTS} subjects, got {n_subjects}.")
    path_rng = np.random.default_rng([seed, 4])
    if n_subjects == 1:
        return (Walk.random(path_rng),)
    return GroupWalk.group(path_rng, np.random.default_rng([seed, 4, 1]), n_subjects)


def marker_names(n_subjects: int = 1) -> tuple[str, ...]:
    """The markers' names of ``n_subjects`` subjects: :data:`MARKER_NAMES` for one; for more,
    each subject's prefixed by ``S1_``, ``S2_``, ... (``S2_HEAD_TOP``), subject after subject."""
    if n_subjects == 1:
        return MARKER_NAMES
    return tuple(f"S{i + 1}_{name}" for i in range(n_subjects) for name in MARKER_NAMES)
