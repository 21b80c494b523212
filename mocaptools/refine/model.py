"""The temporal and joint model refine fits: per camera, its encoders' timing, gains, backlash and axes.

Per camera the parameters ``theta[c]`` (:data:`N_PARAMS` of them, columns named
by :data:`COLUMNS`) are the change ``d`` of its time offset (ms; both joints of a
stage share it), both gains, the directions of both axes (two angles each, rad,
in the plane perpendicular to the input direction) and, as nuisance parameters
the rig file cannot hold, each joint's backlash (rad, half the play: the reading
lags the angle by half the play in the direction of the last motion;
unmodelled, a turning stage's offset absorbs it).

A frame's readings at ``stamp + offset + d`` are those of a quadratic fitted to
its window of joint states (not the interpolation of two noisy states, whose
noise halves midway between them and would draw the offset towards putting the
frames there). They go through the joint model, ``scale * r + harmonics(r) +
backlash * side`` (the input rig's harmonics, kept fixed), into the pose
``Rot(pan_axis, pan) Rot(tilt_axis, tilt) T_home`` (FORMAT.md section 2).
Intrinsics, home poses and the axes' points stay fixed; they fix the gauge.

This module owns that parameterisation (:class:`StageModel`) and what follows
from it frame by frame: readings, joint angles and axis directions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..pantilt import Axis, PanTilt, encoder_angle, encoder_angle_derivative, perpendicular_basis
from ..rig import Rig, RigCamera
from .observations import Observations

__all__ = ["StageModel", "JointReadings", "JointAngles", "AxisDirections", "rms_speed_deg_s", "N_PARAMS",
           "PARAMETERS", "COLUMNS", "OFFSET", "SCALES", "AXES", "BACKLASHES"]

N_PARAMS = 9                     # per camera: offset change (ms), 2 gains, 2 + 2 axis angles, 2 backlashes
OFFSET = 0                       # theta's column of the offset change, ms
SCALES = [1, 2]                  # the pan and tilt gains
AXES = [3, 4, 5, 6]              # the pan then tilt axis directions' two angles each, rad
BACKLASHES = [7, 8]              # the pan and tilt backlash (half the play), rad
#: The parameters as refine reports them, each with its columns of ``theta``.
PARAMETERS = ("offset", "pan_scale", "tilt_scale", "pan_axis", "tilt_axis", "pan_backlash", "tilt_backlash")
COLUMNS = {"offset": [OFFSET], "pan_scale": [1], "tilt_scale": [2], "pan_axis": [3, 4], "tilt_axis": [5, 6],
           "pan_backlash": [7], "tilt_backlash": [8]}


@dataclass(frozen=True)
class JointReadings:
    """Each frame's raw joint readings at its offset changed by ``theta[:, OFFSET]``, pan then tilt.

    Attributes
    ----------
    reading_rad : ndarray, shape (f, 2)
    rate_rad_per_ms : ndarray, shape (f, 2)
        Their rate of change.
    outside : ndarray of bool, shape (f,)
        Frames whose readings lie beyond their window's joint states.
    """

    reading_rad: np.ndarray
    rate_rad_per_ms: np.ndarray
    outside: np.ndarray


@dataclass(frozen=True)
class JointAngles:
    """Each frame's joint angles from its readings, pan then tilt.

    Attributes
    ----------
    angle_rad : ndarray, shape (f, 2)
    d_angle_d_reading : ndarray, shape (f, 2)
        The angle's derivative by the reading.
    side : ndarray, shape (f, 2)
        The side of the gears' play, -1.0, 0.0 or 1.0.
    """

    angle_rad: np.ndarray
    d_angle_d_reading: np.ndarray
    side: np.ndarray


@dataclass(frozen=True)
class AxisDirections:
    """The cameras' axis directions in the world frame and their derivatives by ``theta``'s axis angles.

    Attributes
    ----------
    pan, tilt : ndarray, shape (c, 3)
        Unit directions.
    d_pan, d_tilt : ndarray, shape (c, 2, 3)
        Their derivatives by the axis's two angles (``theta[:, 3:5]``, ``theta[:, 5:7]``), per rad.
    """

    pan: np.ndarray
    d_pan: np.ndarray
    tilt: np.ndarray
    d_tilt: np.ndarray


class StageModel:
    """The cameras' parameters ``theta`` (c, 9) and what follows from them, frame by frame.

    ``theta[c] = (d_ms, pan gain, tilt gain, pan axis a, b, tilt axis a, b, pan backlash,
    tilt backlash)``: the change of the time offset (ms), the gains, the axis
    directions' changes in the planes perpendicular to the input directions
    (radians) and each joint's backlash, half the play (radians; the rig file
    cannot hold it: a nuisance parameter, which a turning stage's offset would
    otherwise absorb).

    Parameters
    ----------
    rig : Rig
        The input rig: its gains are ``theta0``'s, its harmonics, axes and home poses stay fixed.
    obs : Observations
        The frames and joint windows the model reads.

    Attributes
    ----------
    theta0 : ndarray, shape (c, 9)
        The input rig's parameters (offset change 0, no backlash).
    frames_of : list of ndarray of int
        Each camera's frames.
    pan_direction_world, tilt_direction_world, pan_point_world, tilt_point_world : ndarray, shape (c, 3)
        The input axes, in the world frame (metres for the points).
    pan_basis_world, tilt_basis_world : ndarray, shape (c, 2, 3)
        Bases of the planes perpendicular to the input axes.
    R_cam_world_home : ndarray, shape (c, 3, 3)
        Each camera's rotation from the world frame at the stage's home pose.
    t_world_cam_home : ndarray, shape (c, 3)
        Each camera's centre at the home pose, world frame, metres.
    quadratic : ndarray, shape (f, 2, 3)
        Per frame and joint, the coefficients (1, t, t^2; t in ms) of the quadratic
        through the window's readings less its first one.
    """

    def __init__(self, rig: Rig, obs: Observations):
        self.rig = rig
        self.obs = obs
        cams = list(rig)
        self.n_cams = len(cams)
        self.harmonics = [(cam.joint_harmonics["pan"], cam.joint_harmonics["tilt"]) for cam in cams]
        self.pan_direction_world = np.array([cam.stage.pan_axis.direction for cam in cams])
        self.tilt_direction_world = np.array([cam.stage.tilt_axis.direction for cam in cams])
        self.pan_point_world = np.array([cam.stage.pan_axis.point for cam in cams])
        self.tilt_point_world = np.array([cam.stage.tilt_axis.point for cam in cams])
        self.pan_basis_world = np.array([perpendicular_basis(d) for d in self.pan_direction_world])   # (c, 2, 3)
        self.tilt_basis_world = np.array([perpendicular_basis(d) for d in self.tilt_direction_world])
        self.R_cam_world_home = np.array([np.asarray(cam.stage.R_world_cam_home, float).T for cam in cams])
        self.t_world_cam_home = np.array([np.asarray(cam.stage.t_world_cam_home, float) for cam in cams])
        self.theta0 = np.zeros((self.n_cams, N_PARAMS))
        self.theta0[:, 1:3] = [cam.joint_scale for cam in cams]
        self.frames_of = [np.flatnonzero(obs.frame_camera == c) for c in range(self.n_cams)]
        # a quadratic through each window's readings (ms), for the readings' rate of change
        t = obs.window_ms
        V = np.stack([np.ones_like(t), t, t * t], axis=-1)                                 # (f, 2, k, 3)
        A = np.einsum("fjki,fjkl->fjil", V, V)
        b = np.einsum("fjki,fjk->fji", V, obs.window_rad - obs.window_rad[..., :1])
        self.quadratic = np.linalg.solve(A + 1e-12 * np.eye(3), b[..., None])[..., 0]     # (f, 2, 3)

    def readings(self, theta: np.ndarray) -> JointReadings:
        """Each frame's raw readings at its offset changed by ``theta[:, OFFSET]`` (ms).

        The readings are those of a quadratic fitted to the window's joint
        states, not their linear interpolation: interpolating noisy states
        halves their noise midway between two of them, which would draw the
        offset towards putting the frames there.

        Parameters
        ----------
        theta : ndarray, shape (c, 9)

        Returns
        -------
        JointReadings
        """
        obs = self.obs
        d_ms = theta[obs.frame_camera, OFFSET][:, None]                                    # (f, 1)
        c = self.quadratic
        reading = obs.window_rad[..., 0] + c[..., 0] + (c[..., 1] + c[..., 2] * d_ms) * d_ms
        rate = c[..., 1] + 2.0 * c[..., 2] * d_ms
        t = obs.window_ms
        outside = (d_ms < t[..., 0]) | (d_ms > t[..., -1])
        return JointReadings(reading, rate, outside.any(axis=1))

    def angles(self, theta: np.ndarray, readings: JointReadings) -> JointAngles:
        """The joints' angles for ``readings``: ``scale * r + harmonics(r) + backlash * side``.

        ``side`` is the side of the play (`Observations.side`), so that a reading
        lagging the angle by ``backlash`` (half the play of the gears) in the
        direction of the last motion is corrected.

        Parameters
        ----------
        theta : ndarray, shape (c, 9)
        readings : JointReadings

        Returns
        -------
        JointAngles
        """
        reading = readings.reading_rad
        angle = np.empty_like(reading)
        slope = np.empty_like(reading)
        side = self.obs.side.astype(float)
        for c, frames in enumerate(self.frames_of):
            for j in (0, 1):
                r = reading[frames, j]
                angle[frames, j] = (encoder_angle(r, theta[c, 1 + j], self.harmonics[c][j])
                                    + theta[c, 7 + j] * side[frames, j])
                slope[frames, j] = encoder_angle_derivative(r, theta[c, 1 + j], self.harmonics[c][j])
        return JointAngles(angle, slope, side)

    def directions(self, theta: np.ndarray) -> AxisDirections:
        """The axis directions of ``theta`` and their derivatives by its axis angles.

        Parameters
        ----------
        theta : ndarray, shape (c, 9)

        Returns
        -------
        AxisDirections
        """
        out = []
        for direction, basis, a in ((self.pan_direction_world, self.pan_basis_world, theta[:, 3:5]),
                                    (self.tilt_direction_world, self.tilt_basis_world, theta[:, 5:7])):
            raw = direction + np.einsum("ck,ckj->cj", a, basis)
            norm = np.linalg.norm(raw, axis=1, keepdims=True)
            u = raw / norm
            du = (basis - np.einsum("cj,ckj->ck", u, basis)[..., None] * u[:, None, :]) / norm[..., None]
            out += [u, du]
        return AxisDirections(*out)

    def camera(self, c: int, theta: np.ndarray) -> RigCamera:
        """Camera ``c`` of the rig with ``theta``'s axis directions (gains and offset not applied).

        Parameters
        ----------
        c : int
        theta : ndarray, shape (c, 9)

        Returns
        -------
        RigCamera
        """
        cam = list(self.rig)[c]
        axes = self.directions(theta)
        st = cam.stage
        return cam.replace(stage=PanTilt(Axis(axes.pan[c], st.pan_axis.point), Axis(axes.tilt[c], st.tilt_axis.point),
                                         st.R_world_cam_home, st.t_world_cam_home))


def rms_speed_deg_s(model: StageModel) -> np.ndarray:
    """Each camera's RMS joint speed (pan and tilt together) over its frames with blobs.

    Parameters
    ----------
    model : StageModel

    Returns
    -------
    ndarray, shape (c,)
        deg/s, at the input rig's parameters; 0 for a camera without such frames.
    """
    rate = model.readings(np.zeros_like(model.theta0)).rate_rad_per_ms
    speed2 = np.sum(rate ** 2, axis=1) * 1e6                       # (rad/s)^2
    seen = np.diff(model.obs.blob_start) > 0
    out = np.zeros(model.n_cams)
    for c, frames in enumerate(model.frames_of):
        frames = frames[seen[frames]]
        if len(frames):
            out[c] = math.degrees(math.sqrt(float(np.mean(speed2[frames]))))
    return out
