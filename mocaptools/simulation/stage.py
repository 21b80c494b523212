"""The simulated stages: what the controllers command, how the servos follow, what the encoders read.

This module owns the motion of the pan-tilt stages in a session: the
controllers' programs (:func:`aim` at a target through the nominal rig, the
calibration's serpentine grid of poses :class:`GridCommands` and its
continuous sweeps :class:`SweepCommands`), the servo (:class:`Servo`,
:func:`run_servo`: a second-order loop with rate and acceleration limits), and
the encoders (:func:`encoder_readings`, the inverse of the rig's joint model,
and the gears' play). :func:`stage_motion` runs them all into a
:class:`StageMotion`: commands, true angles and rates, and joint states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional, Sequence

import numpy as np
from numba import njit

from ..pantilt import encoder_angle, encoder_angle_derivative
from ..rig import Rig, RigCamera
from .studio import EPOCH_NS, PAN_RANGE_RAD, TILT_RANGE_RAD

__all__ = ["PanTiltAngles", "aim", "Servo", "run_servo", "encoder_readings", "backlash_play", "CommandFn",
           "GridCommands", "SweepCommands", "calibration_grid", "StageMotion", "stage_motion", "JOINT_NOISE_RAD"]

JOINT_RATE_HZ = 1000.0              # joint states
COMMAND_RATE_HZ = 500.0             # joint commands
JOINT_NOISE_RAD = 2e-5              # encoder noise, 1 sigma
MOVE_SPEED = 4.0                    # rad/s, peak of a calibration session's move from pose to pose
MOVE_ACCELERATION = 40.0            # rad/s^2, peak of that move

# calibration sweeps
SWEEP_PAN_RAD_S = (0.15, 0.6)
SWEEP_TILT_RAD_S = (0.1, 0.4)

# commands(t_ns (n,)) -> (n, n_joints): the commanded angles (rad) of every joint, pan and tilt per camera
CommandFn = Callable[[np.ndarray], np.ndarray]


class PanTiltAngles(NamedTuple):
    """Pan and tilt angles of one stage.

    Attributes
    ----------
    pan_rad, tilt_rad : ndarray, shape (n,)
    """

    pan_rad: np.ndarray
    tilt_rad: np.ndarray


# -- the controllers ----------------------------------------------------------------

def aim(cam: RigCamera, targets_world: np.ndarray, pan_range=PAN_RANGE_RAD, tilt_range=TILT_RANGE_RAD,
        iterations: int = 6) -> PanTiltAngles:
    """Joint angles that put each target on the camera's optical axis.

    Newton's method on the target's normalised image coordinates, started from
    the angles an ideal stage would need; the result is clipped to the ranges.

    Parameters
    ----------
    cam : RigCamera
        The model the controller uses (usually the nominal rig's camera).
    targets_world : ndarray, shape (n, 3)
        Targets in the world frame, metres.
    pan_range, tilt_range : tuple of float
        The joints' ranges, radians.
    iterations : int
        Newton steps.

    Returns
    -------
    PanTiltAngles
        ``pan_rad, tilt_rad``, shape (n,).
    """
    targets_world = np.atleast_2d(np.asarray(targets_world, dtype=float))
    st = cam.stage
    forward_world = st.R_world_cam_home[:, 2]
    to_target = targets_world - st.t_world_cam_home
    pan = np.arctan2(to_target[:, 1], to_target[:, 0]) - math.atan2(forward_world[1], forward_world[0])
    pan = (pan + math.pi) % (2 * math.pi) - math.pi
    elevation = np.arctan2(to_target[:, 2], np.hypot(to_target[:, 0], to_target[:, 1]))
    tilt = elevation - math.atan2(forward_world[2], math.hypot(forward_world[0], forward_world[1]))

    def normalised(p, t):
        R_cam_world, t_cam_world = st.cam_from_world(p, t)
        targets_cam = np.einsum("nij,nj->ni", R_cam_world, targets_world) + t_cam_world
        return targets_cam[:, :2] / targets_cam[:, 2:3]

    h = 1e-6
    for _ in range(iterations):
        r = normalised(pan, tilt)
        jp = (normalised(pan + h, tilt) - r) / h
        jt = (normalised(pan, tilt + h) - r) / h
        J = np.stack([jp, jt], axis=-1)
        det = np.linalg.det(J)
        ok = np.abs(det) > 1e-12
        step = np.zeros_like(r)
        step[ok] = np.linalg.solve(J[ok], r[ok][..., None])[..., 0]
        pan, tilt = pan - step[:, 0], tilt - step[:, 1]
    return PanTiltAngles(np.clip(pan, *pan_range), np.clip(tilt, *tilt_range))


def calibration_grid(n_poses: int) -> PanTiltAngles:
    """Pan and tilt of a serpentine grid of about ``n_poses`` poses over the whole range.

    The rows are taken up over every other tilt, then down over the ones between,
    so that each joint comes to its poses from both sides (what shows the gears'
    play: from one side only, it is a constant the home pose takes up).

    Parameters
    ----------
    n_poses : int
        About how many poses.

    Returns
    -------
    PanTiltAngles
        The poses in order, radians.
    """
    n_tilt = max(2, int(round(math.sqrt(n_poses / 1.8))))
    n_pan = max(2, n_poses // n_tilt)
    pans = np.linspace(*PAN_RANGE_RAD, n_pan)
    tilts = np.linspace(*TILT_RANGE_RAD, n_tilt)
    tilts = np.concatenate([tilts[0::2], tilts[1::2][::-1]])
    pan_seq, tilt_seq = [], []
    for i, tilt in enumerate(tilts):
        row = pans if i % 2 == 0 else pans[::-1]
        pan_seq.extend(row)
        tilt_seq.extend([tilt] * len(row))
    return PanTiltAngles(np.array(pan_seq), np.array(tilt_seq))


@dataclass(frozen=True)
class GridCommands:
    """A :data:`CommandFn`: every stage runs the calibration grid, holding each pose.

    The stage moves from pose to pose as stage controllers do (a minimum-jerk
    profile within ``MOVE_SPEED`` and ``MOVE_ACCELERATION``, not a step, which
    would make the servo overshoot and creep back within the gears' play) and
    holds each pose for the rest of ``dwell_s``.

    Attributes
    ----------
    grid : PanTiltAngles
        The poses (:func:`calibration_grid`), shrunk to 98 % before the offsets.
    offsets_rad : ndarray, shape (n_cams, 2)
        Each camera's own offset of the grid (pan, tilt): the stages are independent.
    start_ns : int
        When the first pose is held.
    dwell_s : float
        How long each pose lasts, the move to it included.
    """

    grid: PanTiltAngles
    offsets_rad: np.ndarray
    start_ns: int
    dwell_s: float

    def __call__(self, t_ns: np.ndarray) -> np.ndarray:
        """The commanded angles at ``t_ns`` (n,), shape (n, 2 * n_cams)."""
        n_poses = len(self.grid.pan_rad)
        u = (t_ns - self.start_ns) / (self.dwell_s * 1e9)
        k = np.clip(u.astype(int), 0, n_poses - 1)
        before = np.maximum(k - 1, 0)
        cols = []
        for offset in self.offsets_rad:
            for seq, offset_rad, limits in ((self.grid.pan_rad, offset[0], PAN_RANGE_RAD),
                                            (self.grid.tilt_rad, offset[1], TILT_RANGE_RAD)):
                pose = np.clip(seq * 0.98 + offset_rad, *limits)
                move = pose[k] - pose[before]
                # minimum jerk (at rest at both ends), within the controller's speed and acceleration
                duration = np.minimum(np.maximum(np.sqrt(5.774 * np.abs(move) / MOVE_ACCELERATION),
                                                 1.875 * np.abs(move) / MOVE_SPEED), 0.8 * self.dwell_s)
                s = np.clip((u - k) * self.dwell_s / np.maximum(duration, 1e-3), 0.0, 1.0)
                cols.append(pose[before] + move * s * s * s * (10.0 - 15.0 * s + 6.0 * s * s))
        return np.stack(cols, axis=1)


@dataclass(frozen=True)
class SweepCommands:
    """A :data:`CommandFn`: every joint sweeps continuously, linear between knots.

    Attributes
    ----------
    knots : list of list of ndarray
        Per camera, per joint (pan, tilt), an array (k, 2) of (seconds since
        ``EPOCH_NS``, angle rad).
    """

    knots: list

    @classmethod
    def random(cls, n_cams: int, seconds: float, rng: np.random.Generator) -> "SweepCommands":
        """Sweeps over ``seconds`` (and a second either side).

        Each joint runs from one random angle of 98 % of its range to another (at
        least 15 % of the range apart), each pass at its own constant speed (pan
        0.15-0.6 rad/s, tilt 0.1-0.4 rad/s), so that the joints reverse and change
        speed every few seconds: what tells the encoders' time offset (an angle
        error growing with the speed) from a turn of the home pose (a constant)
        and from backlash (a constant per direction).

        Parameters
        ----------
        n_cams : int
            Stages.
        seconds : float
            The session's length.
        rng : numpy.random.Generator
            The source of the passes.
        """
        ranges = [(0.98 * PAN_RANGE_RAD[0], 0.98 * PAN_RANGE_RAD[1]),
                  (0.98 * TILT_RANGE_RAD[0], 0.98 * TILT_RANGE_RAD[1])]
        knots = []
        for _ in range(n_cams):
            per_joint = []
            for (lo, hi), speeds in zip(ranges, (SWEEP_PAN_RAD_S, SWEEP_TILT_RAD_S)):
                t, angle = -1.0, rng.uniform(lo, hi)
                rows = [(t, angle)]
                while t < seconds + 1.0:
                    target = rng.uniform(lo, hi)
                    while abs(target - angle) < 0.15 * (hi - lo):
                        target = rng.uniform(lo, hi)
                    t += abs(target - angle) / rng.uniform(*speeds)
                    angle = target
                    rows.append((t, angle))
                per_joint.append(np.array(rows))
            knots.append(per_joint)
        return cls(knots)

    def __call__(self, t_ns: np.ndarray) -> np.ndarray:
        """The commanded angles at ``t_ns`` (n,), shape (n, 2 * n_cams)."""
        t_s = (np.asarray(t_ns) - EPOCH_NS) / 1e9
        return np.stack([np.interp(t_s, k[:, 0], k[:, 1]) for cam in self.knots for k in cam], axis=1)


# -- the servo ----------------------------------------------------------------------

@dataclass(frozen=True)
class Servo:
    """Second-order position loop with velocity and acceleration limits.

    Attributes
    ----------
    natural_hz : float
        The loop's natural frequency.
    damping : float
        Its damping ratio.
    max_velocity : float
        rad/s.
    max_acceleration : float
        rad/s^2.
    rate_hz : float
        The loop's rate.
    """

    natural_hz: float = 9.0
    damping: float = 0.85
    max_velocity: float = 6.0
    max_acceleration: float = 60.0
    rate_hz: float = 4000.0

    def steps_ns(self, t_start_ns: int, t_end_ns: int) -> np.ndarray:
        """The loop's steps from ``t_start_ns`` through ``t_end_ns`` (one step past it at most)."""
        dt_ns = int(round(1e9 / self.rate_hz))
        return np.arange(t_start_ns, t_end_ns + dt_ns, dt_ns, dtype=np.int64)


def run_servo(commands: np.ndarray, servo: Servo, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Simulate the stage angles following zero-order-held commands.

    Parameters
    ----------
    commands : ndarray, shape (n_steps, n_joints)
        The command in force at each servo step (``servo.rate_hz``), radians.
    servo : Servo
        The loop.
    lower, upper : ndarray, shape (n_joints,)
        The joints' limits, radians.

    Returns
    -------
    ndarray, shape (n_steps, n_joints)
        The true angles at each servo step.
    """
    dt = 1.0 / servo.rate_hz
    wn = 2 * math.pi * servo.natural_hz
    theta = commands[0].copy()
    omega = np.zeros_like(theta)
    out = np.empty_like(commands)
    for i, cmd in enumerate(commands):
        accel = np.clip(wn * wn * (cmd - theta) - 2 * servo.damping * wn * omega,
                        -servo.max_acceleration, servo.max_acceleration)
        omega = np.clip(omega + accel * dt, -servo.max_velocity, servo.max_velocity)
        theta = np.clip(theta + omega * dt, lower, upper)
        omega[(theta == lower) | (theta == upper)] = 0.0
        out[i] = theta
    return out


# -- the encoders -------------------------------------------------------------------

def encoder_readings(angle_rad, scale: float = 1.0, harmonics=(), iterations: int = 6) -> np.ndarray:
    """The encoder readings of true joint angles: the inverse of :func:`pantilt.encoder_angle`.

    Newton's method on ``scale * r + sum_k (c_k cos(k r) + s_k sin(k r)) = angle``
    (quadratic convergence from ``angle / scale``; six steps reach rounding).

    Parameters
    ----------
    angle_rad : ndarray, shape (...)
        True angles, radians.
    scale : float
        The joint's gain.
    harmonics : sequence of (k, c_k, s_k)
        The joint's harmonics (eccentricity), radians.
    iterations : int
        Newton steps.

    Returns
    -------
    ndarray, shape (...)
        Readings ``r``, radians.
    """
    angle = np.asarray(angle_rad, dtype=float)
    reading = angle / scale
    if not harmonics:
        return reading
    for _ in range(iterations):
        reading = reading - ((encoder_angle(reading, scale, harmonics) - angle)
                             / encoder_angle_derivative(reading, scale, harmonics))
    return reading


@njit(cache=True, nogil=True)
def backlash_play(reading_rad, half_width_rad):
    """The play operator: the output follows ``reading_rad`` with a lag of up to ``half_width_rad``.

    Moving one way, the output trails the input by ``half_width_rad``; on a
    reversal it stays put until the input has crossed the dead band.

    Parameters
    ----------
    reading_rad : ndarray, shape (n,)
        The input over time, radians.
    half_width_rad : float
        Half the play (the backlash's full width), radians.

    Returns
    -------
    ndarray, shape (n,)
        The output over time, radians.
    """
    out = np.empty_like(reading_rad)
    lagging = reading_rad[0]        # where the output rests within the play
    for i in range(len(reading_rad)):
        lagging = min(max(lagging, reading_rad[i] - half_width_rad), reading_rad[i] + half_width_rad)
        out[i] = lagging
    return out


# -- a session's motion -------------------------------------------------------------

@dataclass(frozen=True)
class StageMotion:
    """The stages' motion in a session: commands, joint states, the true angles.

    Joints are ordered pan, tilt per camera of the rig.

    Attributes
    ----------
    cmd_ns : ndarray, shape (n_cmd,)
        The joint commands' stamps.
    commands : ndarray, shape (n_cmd, n_joints)
        The commanded angles, radians.
    meas_ns : ndarray, shape (n_meas,)
        The joint states' stamps.
    measured : ndarray, shape (n_meas, n_joints)
        The encoders' readings, radians.
    grid_ns : ndarray, shape (n_grid,)
        The servo's steps.
    true : ndarray, shape (n_grid, n_joints)
        True angles, radians.
    rate : ndarray, shape (n_grid, n_joints)
        True angular rates, rad/s.
    """

    cmd_ns: np.ndarray
    commands: np.ndarray
    meas_ns: np.ndarray
    measured: np.ndarray
    grid_ns: np.ndarray
    true: np.ndarray
    rate: np.ndarray

    def angles_at(self, t_ns, joints: Optional[Sequence[int]] = None) -> np.ndarray:
        """True angles at ``t_ns`` (...) of ``joints`` (indices; all by default), shape (..., n_joints)."""
        return self._at(self.true, t_ns, joints)

    def rates_at(self, t_ns, joints: Optional[Sequence[int]] = None) -> np.ndarray:
        """True angular rates (rad/s) at ``t_ns`` (...) of ``joints``, shape (..., n_joints)."""
        return self._at(self.rate, t_ns, joints)

    def _at(self, table, t_ns, joints):
        t_ns = np.asarray(t_ns)
        joints = range(table.shape[1]) if joints is None else joints
        return np.stack([np.interp(t_ns, self.grid_ns, table[:, j]) for j in joints], axis=-1)


def _measured(rig: Rig, meas_ns: np.ndarray, grid_ns: np.ndarray, true: np.ndarray,
              backlash_rad: Optional[Sequence[tuple[float, float]]]) -> np.ndarray:
    """The encoders' readings at ``meas_ns`` (without noise), shape (n_meas, n_joints)."""
    if backlash_rad is None:
        return np.stack([np.interp(meas_ns, grid_ns, true[:, j]) for j in range(2 * len(rig))], axis=1)
    measured = np.empty((len(meas_ns), 2 * len(rig)))
    for c, cam in enumerate(rig):
        instant_ns = meas_ns - cam.joint_time_offset_ns
        for j, joint in enumerate(("pan", "tilt")):
            angle = np.interp(instant_ns, grid_ns, true[:, 2 * c + j])
            reading = encoder_readings(angle, cam.joint_scale[j], cam.joint_harmonics[joint])
            measured[:, 2 * c + j] = backlash_play(reading, 0.5 * backlash_rad[c][j])
    return measured


def stage_motion(rig: Rig, command_fn: CommandFn, t_start_ns: int, t_end_ns: int, rng: np.random.Generator,
                 servo: Servo = Servo(), backlash_rad: Optional[Sequence[tuple[float, float]]] = None
                 ) -> StageMotion:
    """Commands, true angles and encoder readings of every joint from ``t_start_ns`` to ``t_end_ns``.

    Parameters
    ----------
    rig : Rig
        The true rig (its encoder models).
    command_fn : CommandFn
        The commanded angles at command ticks (``COMMAND_RATE_HZ``), clipped to the ranges.
    t_start_ns, t_end_ns : int
        The span of the motion.
    rng : numpy.random.Generator
        The joint states' stamp jitter and noise.
    servo : Servo
        The loop that follows the commands.
    backlash_rad : sequence of (pan, tilt), optional
        Per camera; switches the encoder model on: a joint state stamped ``s``
        holds the reading of the angle at ``s - joint_time_offset_ns`` through
        the inverse of the rig's gains and harmonics, lagging by half the
        backlash; else the angle at ``s``.

    Returns
    -------
    StageMotion
    """
    lower = np.tile([PAN_RANGE_RAD[0], TILT_RANGE_RAD[0]], len(rig))
    upper = np.tile([PAN_RANGE_RAD[1], TILT_RANGE_RAD[1]], len(rig))
    cmd_ns = np.arange(t_start_ns, t_end_ns + 1, int(1e9 / COMMAND_RATE_HZ), dtype=np.int64)
    commands = np.clip(command_fn(cmd_ns), lower, upper)
    grid_ns = servo.steps_ns(t_start_ns, t_end_ns)
    # the command in force at each servo step (zero-order hold)
    commands_at_steps = commands[np.clip(np.searchsorted(cmd_ns, grid_ns, side="right") - 1, 0, len(cmd_ns) - 1)]
    true = run_servo(commands_at_steps, servo, lower, upper)
    meas_ns = np.arange(t_start_ns, t_end_ns + 1, int(1e9 / JOINT_RATE_HZ), dtype=np.int64)
    meas_ns = meas_ns + rng.integers(-3000, 3001, len(meas_ns))
    meas_ns.sort()
    measured = _measured(rig, meas_ns, grid_ns, true, backlash_rad)
    measured += rng.normal(0, JOINT_NOISE_RAD, measured.shape)
    rate = np.gradient(true, axis=0) * servo.rate_hz
    return StageMotion(cmd_ns, commands, meas_ns, measured, grid_ns, true, rate)
