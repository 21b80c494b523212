"""Refine each stage's encoder timing and gains from an ordinary capture session.

A calibration session holds every pose still, so it cannot see when the
encoders measured the angles relative to the frames (``joint_time_offset_ns``),
and a sweep of a few poses sees the joint gains (``joint_scale``) only as well as
its poses spread. A capture session, with the subject moving and the stages
tracking it, sees both: with a wrong offset a turning camera is posed where it
was a little earlier or later, with a wrong gain where it would be had it turned
a little more or less, and the markers it sees no longer meet the other
cameras' rays. Refining makes the reconstructed markers consistent again.

Observations
------------
The session is read once, streamed (:meth:`Recording.step_events` and
:meth:`Recording.assemble_steps`, the markers detected by
:func:`mocaptools.detection.detect_centres`), with the cameras reading their raw
joint readings (gain 1, no harmonics) at each frame's stamp plus the input rig's
offset. At most ``max_steps`` time steps are kept, spread evenly over the session
(in runs of three consecutive steps: every run while they fit, then every
second, fourth, ... one), each with every camera's blob centres and, per joint,
the ``JOINT_WINDOW`` joint states around the frame, so that memory does not grow
with the session's length. The readings at another offset are those of a
quadratic fitted to the window (not the interpolation of two noisy states, whose
noise halves midway between them and would draw the offset towards putting the
frames there). Each joint's side of the gears' play (the direction of its last
motion) is tracked on the whole stream of its states.

The model
---------
Per camera the parameters are the change ``d`` of its time offset (both joints
of a stage share it), both gains, the directions of both axes (two angles
each, in the plane perpendicular to the input direction) and, as nuisance
parameters the rig file cannot hold, each joint's backlash (the reading lags
the angle by half the play in the direction of the last motion; unmodelled, a
turning stage's offset absorbs it). A frame's readings at ``stamp + offset + d``
go through the joint model, ``scale * r + harmonics(r) + backlash * side`` (the
input rig's harmonics, kept fixed), into the pose
``Rot(pan_axis, pan) Rot(tilt_axis, tilt) T_home`` (FORMAT.md section 2).
Intrinsics, home poses and the axes' points stay fixed; they fix the gauge.

The fit
-------
Each time step's markers are matched across cameras and triangulated with the
project's matcher (:class:`mocaptools.triangulation.StepMatcher`), first with a
wide gate (the input's errors move the rays), then, with the refined
parameters, with the ordinary one. The cost is the sum of the squared
reprojection errors of all views, in pixels (the error in the ideal image mapped
by the lens's Jacobian at the blob); each view sees its marker moved by the
marker's velocity (from the steps before and after) over the few tens of
microseconds between its frame's stamp and the step's. The markers' positions
are nuisance parameters, eliminated by variable projection: for given camera
parameters every marker is triangulated (Gauss-Newton on its own views), and
the Levenberg-Marquardt step of the camera parameters solves the reduced normal
equations, the Schur complement of the markers' 3 x 3 blocks, built with
analytic derivatives in compiled kernels. Views beyond five robust standard
deviations of their camera's errors are rejected and the fit repeated.

The fit runs in stages, each from the solution of the one before: the offsets
and gains; then the backlashes; then, if asked, the axes' directions (on the
simulated studio a capture determines them less well than a calibration does:
they are off by default).

Determinacy
-----------
A parameter's standard deviation comes from the reduced covariance
``sigma^2 S^-1``. A parameter is changed only when it is determined: the offset
when its standard deviation is below ``OFFSET_STD_LIMIT_NS`` and the stage
turns (RMS joint speed at least ``MIN_SPEED_DEG_S``), a gain below
``SCALE_STD_LIMIT``, an axis direction below ``AXIS_STD_LIMIT_DEG``, a backlash
below ``BACKLASH_STD_LIMIT_DEG``. The others are held at the input's values
(backlash at none) and the stage is fitted again without them; a stage's
parameters that make one of an earlier stage undetermined are held too (they
are confounded with it). The report says which were kept and why.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from numba import njit

from . import camera as _camera
from .errors import CalibrationError
from .pantilt import Axis, JointHistory, PanTilt, encoder_angle, encoder_angle_derivative, perpendicular_basis, rotation_matrix
from .progress import ProgressFn
from .recording import Recording, joint_mapping
from .rig import Rig, RigCamera
from .triangulation import StepMatcher, solve3x3, views_of_steps

log = logging.getLogger(__name__)

__all__ = ["Observations", "CameraRefinement", "RefineResult", "collect_observations", "refine",
           "refine_recording", "MAX_STEPS", "OFFSET_STD_LIMIT_NS", "SCALE_STD_LIMIT", "AXIS_STD_LIMIT_DEG",
           "BACKLASH_STD_LIMIT_DEG", "MIN_SPEED_DEG_S", "MIN_POINTS"]


MAX_STEPS = 3000                 # time steps kept, spread over the session
JOINT_WINDOW = 16                # joint states kept around each frame, per joint
OFFSET_STD_LIMIT_NS = 500_000    # an offset less certain than this is not determined
MIN_SPEED_DEG_S = 1.0            # a stage turning slower (RMS) determines no offset
SCALE_STD_LIMIT = 2e-4           # a joint gain less certain than this is not determined
AXIS_STD_LIMIT_DEG = 0.002       # an axis direction less certain than this is not determined
BACKLASH_STD_LIMIT_DEG = 0.0003  # a backlash less certain than this is not determined (held at none)
MIN_POINTS = 30                  # the fewest markers (points of time steps) refine works with
MIN_CAMERA_VIEWS = 50            # a camera seen in fewer views keeps all its values
REJECT_SIGMAS = 5.0              # views farther than this many robust standard deviations are rejected
WIDE_GATE_PX = 3.0               # the first matching's gate, before the parameters are refined
_POOR_FIT_PX = 0.3               # an RMS error beyond this after refining is worth a warning
_RUN = 3                         # time steps are kept in runs of this many consecutive ones (for velocities)
_SIDE_WAIT_NS = 500_000_000      # a frame waits at most this long for its joints' states and sides
_HISTORY_NS = 1_500_000_000      # joint states kept behind the newest one while reading
_N_PARAMS = 9                    # per camera: offset change (ms), 2 gains, 2 + 2 axis angles, 2 backlashes
_PARAMETERS = ("offset", "pan_scale", "tilt_scale", "pan_axis", "tilt_axis", "pan_backlash", "tilt_backlash")


# -- observations -------------------------------------------------------------------

@dataclass(frozen=True)
class Observations:
    """What refine keeps of a capture session: time steps, frames, blobs and joint states.

    Attributes
    ----------
    cameras : list of str, length c
        The rig's camera ids; ``frame_camera`` indexes them.
    step_index : ndarray of int, shape (s,)
        Each kept time step's index among all the session's time steps.
    step_stamp_ns : ndarray of int64, shape (s,)
    step_start : ndarray of int, shape (s + 1,)
        The frames of step ``i`` are ``step_start[i]:step_start[i + 1]``.
    frame_camera : ndarray of int, shape (f,)
    frame_stamp_ns : ndarray of int64, shape (f,)
    window_ms : ndarray, shape (f, 2, k)
        Per frame and joint (pan, tilt), the stamps of the ``k`` joint states
        around the frame, ms after the frame's stamp plus the input rig's offset;
        increasing.
    window_rad : ndarray, shape (f, 2, k)
        Those joint states' raw readings.
    side : ndarray of int8, shape (f, 2)
        Per frame and joint, the direction of the joint's last motion (+1, -1;
        before its first motion that motion's, 0 if it never moved): the side
        of the gears' play.
    blob_start : ndarray of int, shape (f + 1,)
        The blobs of frame ``j`` are ``uv_px[blob_start[j]:blob_start[j + 1]]``.
    uv_px : ndarray, shape (b, 2)
        Blob centres.
    n_steps_read : int
        Time steps in the session (with frames of the rig's cameras).
    duration_s : float
        From the first time step's stamp to the last's.
    truncation : str or None
        What was lost at a damaged end.
    """

    cameras: list
    step_index: np.ndarray
    step_stamp_ns: np.ndarray
    step_start: np.ndarray
    frame_camera: np.ndarray
    frame_stamp_ns: np.ndarray
    window_ms: np.ndarray
    window_rad: np.ndarray
    side: np.ndarray
    blob_start: np.ndarray
    uv_px: np.ndarray
    n_steps_read: int
    duration_s: float
    truncation: Optional[str] = None

    @property
    def n_frames(self) -> int:
        return len(self.frame_camera)


@dataclass
class _KeptFrame:
    camera: int
    stamp_ns: int
    q_ns: int                        # the stamp plus the input's offset: where its readings are read
    uv_px: np.ndarray
    window: Optional[tuple] = None   # (stamps ms (2, k), readings (2, k), sides (2,)) once known
    dropped: bool = False


@dataclass
class _KeptStep:
    index: int
    stamp_ns: int
    frames: list


def _centres(image: np.ndarray) -> np.ndarray:
    from .detection import detect_centres

    return detect_centres(image)


def collect_observations(recording: Recording, rig: Rig, *, max_steps: int = MAX_STEPS,
                         progress: ProgressFn = None) -> Observations:
    """Read a capture session once, keeping at most ``max_steps`` time steps (see the module docstring).

    Parameters
    ----------
    recording : Recording
    rig : Rig
        Its cameras' joint names and time offsets say where to read the joints.
    max_steps : int
        At most this many time steps are kept (at least half as many when the
        session has more), spread evenly over it.
    progress : callable, optional
        ``progress(steps read, steps expected or 0)``.

    Raises
    ------
    RecordingError
        On a recording that cannot be read, or whose joints have no measured states.
    """
    if max_steps < 2:
        raise ValueError(f"Expected max_steps of at least 2, got {max_steps}.")
    cameras = joint_mapping(rig, raw=True)      # the raw readings: gains 1, no harmonics, the same time offsets
    order = {cam.id: i for i, cam in enumerate(cameras)}
    joints = {name: JointHistory() for cam in cameras for name in (cam.pan_joint, cam.tilt_joint)}
    joint_names = [(cam.pan_joint, cam.tilt_joint) for cam in cameras]
    offsets = [int(cam.joint_time_offset_ns) for cam in cameras]
    image_topics = {cam.image_topic for cam in cameras}
    newest = [None]

    def events():
        for event in recording.step_events(cameras, hook=_centres):
            if event[0] not in image_topics:                     # a joint state
                _, stamp, names, values = event
                for name, value in zip(names, values):
                    history = joints.get(name)
                    if history is not None:
                        history.add(stamp, value)
                if newest[0] is None or stamp > newest[0]:
                    newest[0] = stamp
            yield event

    kept: list[_KeptStep] = []
    pending: list[_KeptFrame] = []       # frames waiting for the joint states after them
    stride = 1
    n_steps = 0
    first_stamp = last_stamp = None
    span = recording.time_span_ns()
    expected = 0

    def settle(final: bool) -> None:
        done = 0
        for frame in pending:
            if frame.dropped:
                done += 1
                continue
            pan, tilt = (joints[name] for name in joint_names[frame.camera])
            if not final and not newest[0] - frame.q_ns > _SIDE_WAIT_NS:
                # wait for the states after the frame, and for its joints' sides to settle
                if min(pan.after(frame.q_ns), tilt.after(frame.q_ns)) < JOINT_WINDOW // 2:
                    break
                if not (pan.settled(frame.q_ns) and tilt.settled(frame.q_ns)):
                    break
            windows = [history.window(frame.q_ns, JOINT_WINDOW) for history in (pan, tilt)]
            if windows[0] is not None and windows[1] is not None:
                frame.window = (np.stack([(w[0] - frame.q_ns) / 1e6 for w in windows]),
                                np.stack([w[1] for w in windows]), np.array([w[2] for w in windows]))
            done += 1
        del pending[:done]

    for step in recording.assemble_steps(cameras, events()):
        n_steps += 1
        if first_stamp is None:
            first_stamp = step.stamp_ns
        last_stamp = step.stamp_ns
        if (step.index // _RUN) % stride == 0:
            frames = []
            for cam_id, frame in step.frames.items():
                c = order[cam_id]
                entry = _KeptFrame(c, frame.stamp_ns, frame.stamp_ns + offsets[c],
                                   np.asarray(frame.data, dtype=float).reshape(-1, 2))
                frames.append(entry)
                pending.append(entry)
            kept.append(_KeptStep(step.index, step.stamp_ns, frames))
            if len(kept) > max_steps:
                stride *= 2
                for s in kept:
                    if (s.index // _RUN) % stride:
                        for entry in s.frames:
                            entry.dropped = True
                kept = [s for s in kept if (s.index // _RUN) % stride == 0]
        settle(final=False)
        if newest[0] is not None and n_steps % 64 == 0:
            cutoff = newest[0] - _HISTORY_NS
            if pending:
                cutoff = min(cutoff, min(f.q_ns for f in pending) - 100_000_000)
            for history in joints.values():
                history.trim(cutoff, JOINT_WINDOW)
        if progress is not None and n_steps % 50 == 0:
            if not expected and span and n_steps > 10 and last_stamp > first_stamp:
                expected = int((span[1] - span[0]) / ((last_stamp - first_stamp) / (n_steps - 1)))
            progress(n_steps, max(expected, n_steps) if expected else 0)
    settle(final=True)
    return _pack(kept, [cam.id for cam in cameras], n_steps, first_stamp, last_stamp, recording)


def _pack(kept: list, camera_ids: list, n_steps: int, first_stamp, last_stamp, recording) -> Observations:
    """The kept steps as arrays; frames without joint windows are left out."""
    step_index, step_stamp, step_start = [], [], [0]
    frame_camera, frame_stamp, windows_ms, windows_rad, sides, blob_counts, blobs = [], [], [], [], [], [], []
    for s in kept:
        frames = [f for f in s.frames if f.window is not None]
        if not frames:
            continue
        step_index.append(s.index)
        step_stamp.append(s.stamp_ns)
        for f in frames:
            frame_camera.append(f.camera)
            frame_stamp.append(f.stamp_ns)
            windows_ms.append(f.window[0])
            windows_rad.append(f.window[1])
            sides.append(f.window[2])
            blob_counts.append(len(f.uv_px))
            blobs.append(f.uv_px)
        step_start.append(len(frame_camera))
    k = JOINT_WINDOW
    return Observations(
        cameras=camera_ids,
        step_index=np.array(step_index, dtype=np.int64),
        step_stamp_ns=np.array(step_stamp, dtype=np.int64),
        step_start=np.array(step_start, dtype=np.int64),
        frame_camera=np.array(frame_camera, dtype=np.int64),
        frame_stamp_ns=np.array(frame_stamp, dtype=np.int64),
        window_ms=np.array(windows_ms, dtype=float).reshape(-1, 2, k),
        window_rad=np.array(windows_rad, dtype=float).reshape(-1, 2, k),
        side=np.array(sides, dtype=np.int8).reshape(-1, 2),
        blob_start=np.concatenate([[0], np.cumsum(blob_counts, dtype=np.int64)]).astype(np.int64),
        uv_px=np.concatenate(blobs) if blobs else np.zeros((0, 2)),
        n_steps_read=n_steps,
        duration_s=(last_stamp - first_stamp) / 1e9 if n_steps else 0.0,
        truncation=str(recording.truncation) if recording.truncation else None,
    )


# -- the model ----------------------------------------------------------------------



class _Model:
    """The cameras' parameters ``theta`` (c, 9) and what follows from them, frame by frame.

    ``theta[c] = (d_ms, pan gain, tilt gain, pan axis a, b, tilt axis a, b, pan backlash,
    tilt backlash)``: the change of the time offset (ms), the gains, the axis
    directions' changes in the planes perpendicular to the input directions
    (radians) and each joint's backlash, half the play (radians; the rig file
    cannot hold it: a nuisance parameter, which a turning stage's offset would
    otherwise absorb).
    """

    def __init__(self, rig: Rig, obs: Observations):
        self.rig = rig
        self.obs = obs
        cams = list(rig)
        self.n_cams = len(cams)
        self.harmonics = [(cam.joint_harmonics["pan"], cam.joint_harmonics["tilt"]) for cam in cams]
        self.pan_dir = np.array([cam.stage.pan_axis.direction for cam in cams])
        self.tilt_dir = np.array([cam.stage.tilt_axis.direction for cam in cams])
        self.pan_point = np.array([cam.stage.pan_axis.point for cam in cams])
        self.tilt_point = np.array([cam.stage.tilt_axis.point for cam in cams])
        self.pan_basis = np.array([perpendicular_basis(d) for d in self.pan_dir])       # (c, 2, 3)
        self.tilt_basis = np.array([perpendicular_basis(d) for d in self.tilt_dir])
        self.R_cam_home = np.array([np.asarray(cam.stage.R_world_cam_home, float).T for cam in cams])
        self.t_home = np.array([np.asarray(cam.stage.t_world_cam_home, float) for cam in cams])
        self.theta0 = np.zeros((self.n_cams, _N_PARAMS))
        self.theta0[:, 1:3] = [cam.joint_scale for cam in cams]
        self.frames_of = [np.flatnonzero(obs.frame_camera == c) for c in range(self.n_cams)]
        # a quadratic through each window's readings (ms), for the readings' rate of change
        t = obs.window_ms
        V = np.stack([np.ones_like(t), t, t * t], axis=-1)                                 # (f, 2, k, 3)
        A = np.einsum("fjki,fjkl->fjil", V, V)
        b = np.einsum("fjki,fjk->fji", V, obs.window_rad - obs.window_rad[..., :1])
        self.quadratic = np.linalg.solve(A + 1e-12 * np.eye(3), b[..., None])[..., 0]     # (f, 2, 3)

    # -- joints
    def readings(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each frame's raw readings at its offset changed by ``theta[:, 0]``.

        The readings are those of a quadratic fitted to the window's joint
        states, not their linear interpolation: interpolating noisy states
        halves their noise midway between two of them, which would draw the
        offset towards putting the frames there.

        Returns
        -------
        reading_rad : ndarray, shape (f, 2)
        rate_rad_per_ms : ndarray, shape (f, 2)
            Their rate of change.
        outside : ndarray of bool, shape (f,)
            Frames whose readings lie beyond their window's joint states.
        """
        obs = self.obs
        d = theta[obs.frame_camera, 0][:, None]                                            # (f, 1)
        c = self.quadratic
        reading = obs.window_rad[..., 0] + c[..., 0] + (c[..., 1] + c[..., 2] * d) * d
        rate = c[..., 1] + 2.0 * c[..., 2] * d
        t = obs.window_ms
        outside = (d < t[..., 0]) | (d > t[..., -1])
        return reading, rate, outside.any(axis=1)

    def angles(self, theta: np.ndarray, reading: np.ndarray,
               rate: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The joints' angles for readings turning at ``rate`` (rad/ms), (f, 2) each.

        ``scale * r + harmonics(r) + backlash * way``: ``way`` is the side of the
        play (`Observations.side`), so that a reading lagging the angle by
        ``backlash`` (half the play of the gears) in the direction of the last
        motion is corrected.

        Returns
        -------
        angle : ndarray, shape (f, 2)
        slope : ndarray, shape (f, 2)
            The angle's derivative by the reading.
        way : ndarray, shape (f, 2)
            The side of the play, -1, 0 or 1.
        """
        angle = np.empty_like(reading)
        slope = np.empty_like(reading)
        way = self.obs.side.astype(float)
        for c, frames in enumerate(self.frames_of):
            for j in (0, 1):
                r = reading[frames, j]
                angle[frames, j] = (encoder_angle(r, theta[c, 1 + j], self.harmonics[c][j])
                                    + theta[c, 7 + j] * way[frames, j])
                slope[frames, j] = encoder_angle_derivative(r, theta[c, 1 + j], self.harmonics[c][j])
        return angle, slope, way

    # -- axes
    def directions(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The axis directions (c, 3) and their derivatives by the two angles (c, 2, 3), pan then tilt."""
        out = []
        for direction, basis, a in ((self.pan_dir, self.pan_basis, theta[:, 3:5]),
                                    (self.tilt_dir, self.tilt_basis, theta[:, 5:7])):
            raw = direction + np.einsum("ck,ckj->cj", a, basis)
            norm = np.linalg.norm(raw, axis=1, keepdims=True)
            u = raw / norm
            du = (basis - np.einsum("cj,ckj->ck", u, basis)[..., None] * u[:, None, :]) / norm[..., None]
            out += [u, du]
        return tuple(out)

    def camera(self, c: int, theta: np.ndarray) -> RigCamera:
        """Camera ``c`` of the rig with ``theta``'s axis directions (gains and offset not applied)."""
        cam = list(self.rig)[c]
        u_pan, _, u_tilt, _ = self.directions(theta)
        st = cam.stage
        return cam.replace(stage=PanTilt(Axis(u_pan[c], st.pan_axis.point), Axis(u_tilt[c], st.tilt_axis.point),
                                         st.R_world_cam_home, st.t_world_cam_home))


# -- views: which blob is which marker -----------------------------------------------

@dataclass
class _Views:
    """The views of the matched markers, grouped by point.

    A point is a marker at one time step; its views are frames whose stamps
    differ from the step's by tens of microseconds, so each view sees the point
    moved by its velocity times that difference.
    """

    blob: np.ndarray        # (n,) index into Observations.uv_px
    frame: np.ndarray       # (n,)
    camera: np.ndarray      # (n,)
    point: np.ndarray       # (n,) 0 .. p-1, non-decreasing
    xy: np.ndarray          # (n, 2) the blob in the ideal image (normalised)
    lens: np.ndarray        # (n, 2, 2) d uv_px / d xy at the blob
    dt_s: np.ndarray        # (n,) the frame's stamp less its step's, s
    point_step: np.ndarray  # (p,) the kept step of each point
    velocity: np.ndarray    # (p, 3) each point's velocity, m/s (zero where unknown)

    @property
    def n_points(self) -> int:
        return len(self.point_step)

    def __len__(self) -> int:
        return len(self.blob)

    def subset(self, keep: np.ndarray) -> tuple["_Views", np.ndarray]:
        """The views ``keep``, without points left with fewer than two; and the points kept."""
        counts = np.bincount(self.point[keep], minlength=self.n_points)
        alive = counts >= 2
        keep = keep & alive[self.point]
        renumber = np.cumsum(alive) - 1
        views = _Views(self.blob[keep], self.frame[keep], self.camera[keep], renumber[self.point[keep]],
                       self.xy[keep], self.lens[keep], self.dt_s[keep], self.point_step[alive],
                       self.velocity[alive])
        return views, alive


def _velocities(obs: Observations, point_step: np.ndarray, X: np.ndarray, gate_m: float = 0.05) -> np.ndarray:
    """Each point's velocity from the nearest points of the time steps before and after it.

    Points of consecutive time steps nearest to each other (both ways) within
    ``gate_m`` are the same marker; a point's velocity is the central (or
    one-sided) difference of its positions. Points with neither neighbour get zero.

    Returns
    -------
    ndarray, shape (p, 3), m/s
    """
    p = len(point_step)
    nxt = np.full(p, -1)
    starts = np.searchsorted(point_step, np.arange(len(obs.step_index) + 1))
    for s in range(len(obs.step_index) - 1):
        if obs.step_index[s + 1] != obs.step_index[s] + 1:
            continue
        a0, a1, b1 = starts[s], starts[s + 1], starts[s + 2]
        if a1 == a0 or b1 == a1:
            continue
        d = np.linalg.norm(X[a0:a1, None, :] - X[None, a1:b1, :], axis=2)
        ab, ba = np.argmin(d, axis=1), np.argmin(d, axis=0)
        mutual = (ba[ab] == np.arange(a1 - a0)) & (d[np.arange(a1 - a0), ab] < gate_m)
        nxt[a0 + np.flatnonzero(mutual)] = a1 + ab[mutual]
    prv = np.full(p, -1)
    linked = nxt >= 0
    prv[nxt[linked]] = np.flatnonzero(linked)
    stamp_s = (obs.step_stamp_ns - obs.step_stamp_ns[0]) / 1e9
    t = stamp_s[point_step]
    hi = np.where(nxt >= 0, nxt, np.arange(p))
    lo = np.where(prv >= 0, prv, np.arange(p))
    span = t[hi] - t[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        v = (X[hi] - X[lo]) / span[:, None]
    return np.where((span > 0)[:, None], v, 0.0)


def _ideal_blobs(rig: Rig, obs: Observations) -> tuple[np.ndarray, np.ndarray]:
    """Every blob in its camera's ideal image (b, 2), and the lens's Jacobian there (b, 2, 2)."""
    xy = np.zeros((len(obs.uv_px), 2))
    lens = np.zeros((len(obs.uv_px), 2, 2))
    blob_frame = np.repeat(np.arange(obs.n_frames), np.diff(obs.blob_start))
    blob_camera = obs.frame_camera[blob_frame]
    h = 1e-6
    for c, cam in enumerate(rig):
        rows = np.flatnonzero(blob_camera == c)
        if len(rows) == 0:
            continue
        intr = cam.intrinsics
        rays = _camera.unproject(obs.uv_px[rows], intr)
        xy[rows] = rays[:, :2] / rays[:, 2:3]
        focal = np.array([intr.fx, intr.fy])
        for k in (0, 1):
            step = np.zeros(2)
            step[k] = h
            plus = _camera.distort(xy[rows] + step, intr.dist14)
            minus = _camera.distort(xy[rows] - step, intr.dist14)
            lens[rows, :, k] = focal * (plus - minus) / (2 * h)
    return xy, lens


def _match(model: _Model, theta: np.ndarray, ideal: tuple, *, gate_px: float,
           min_views: int) -> tuple[_Views, np.ndarray]:
    """Match and triangulate every kept time step with the cameras of ``theta``.

    Returns
    -------
    views : _Views
    xyz : ndarray, shape (p, 3)
        The matcher's points, a start for the fit.
    """
    obs = model.obs
    reading, rate, _ = model.readings(theta)
    angle, _, _ = model.angles(theta, reading, rate)
    cams = [model.camera(c, theta) for c in range(model.n_cams)]
    matcher = StepMatcher(min_views, gate_px)
    blobs, points_of, xyz, steps_of = [], [], [], []
    n_points = 0
    previous = None
    batch = 64
    for s0 in range(0, len(obs.step_index), batch):
        steps = range(s0, min(s0 + batch, len(obs.step_index)))
        entries = [[(cams[obs.frame_camera[f]], angle[f, 0], angle[f, 1],
                     obs.uv_px[obs.blob_start[f]:obs.blob_start[f + 1]])
                    for f in range(obs.step_start[s], obs.step_start[s + 1])] for s in steps]
        for s, views in zip(steps, views_of_steps(entries)):
            if previous is None or obs.step_index[s] != previous + 1:
                matcher.previous = matcher.before = np.zeros((0, 3))
            previous = obs.step_index[s]
            points = matcher(views)
            if len(points) == 0:
                continue
            base = obs.blob_start[obs.step_start[s]]
            blobs.append(base + np.concatenate(points.rays))
            points_of.append(n_points + np.repeat(np.arange(len(points)), points.n_views))
            xyz.append(points.xyz)
            steps_of.append(np.full(len(points), s))
            n_points += len(points)
    blob = np.concatenate(blobs) if blobs else np.zeros(0, dtype=np.int64)
    point = np.concatenate(points_of) if points_of else np.zeros(0, dtype=np.int64)
    blob_frame = np.searchsorted(obs.blob_start, blob, side="right") - 1
    order = np.lexsort((obs.frame_camera[blob_frame], point))     # by point, then camera (the kernels' order)
    blob, point, blob_frame = blob[order], point[order], blob_frame[order]
    point_step = np.concatenate(steps_of) if steps_of else np.zeros(0, dtype=np.int64)
    X = np.concatenate(xyz) if xyz else np.zeros((0, 3))
    dt_s = (obs.frame_stamp_ns[blob_frame] - obs.step_stamp_ns[point_step[point]]) / 1e9
    views = _Views(blob, blob_frame, obs.frame_camera[blob_frame], point, ideal[0][blob], ideal[1][blob], dt_s,
                   point_step, _velocities(obs, point_step, X))
    return views, X


# -- the bundle adjustment ------------------------------------------------------------
#
# The kernels below walk over the views point by point (a point's views are consecutive).
# A view of point X in frame f of camera c: the point moved by its velocity to the frame's
# stamp, Xf = X + V dt, is brought back through the pan and the tilt into the home pose,
#     y = Rot(pan)^-1 (Xf - a_pan),  z = Rot(tilt)^-1 (y + a_pan - a_tilt),
#     p = R_home^T (z + a_tilt - t_home),
# projected, x = (p0 / p2, p1 / p2), and compared with the blob in the ideal image through the
# lens's Jacobian there: e = lens (x - xy), pixels.

@njit(cache=True, nogil=True, inline="always")
def _view(n, X, V, frame, cam, dt, xy, lens, R_pan_inv, R_tilt_inv, R_home_t, pan_point, tilt_point, t_home,
          w, y, z1, z, p, P):
    """One view's vectors (into ``w, y, z1, z, p``), its error and the Jacobian of the error by ``p``
    (into ``P``, 2 x 3); returns ``(e0, e1, ok)``, not ok behind the camera."""
    f, c = frame[n], cam[n]
    for i in range(3):
        w[i] = X[i] + V[i] * dt[n] - pan_point[c, i]
    for i in range(3):
        y[i] = R_pan_inv[f, i, 0] * w[0] + R_pan_inv[f, i, 1] * w[1] + R_pan_inv[f, i, 2] * w[2]
    for i in range(3):
        z1[i] = y[i] + pan_point[c, i] - tilt_point[c, i]
    for i in range(3):
        z[i] = R_tilt_inv[f, i, 0] * z1[0] + R_tilt_inv[f, i, 1] * z1[1] + R_tilt_inv[f, i, 2] * z1[2]
    q0 = z[0] + tilt_point[c, 0] - t_home[c, 0]
    q1 = z[1] + tilt_point[c, 1] - t_home[c, 1]
    q2 = z[2] + tilt_point[c, 2] - t_home[c, 2]
    for i in range(3):
        p[i] = R_home_t[c, i, 0] * q0 + R_home_t[c, i, 1] * q1 + R_home_t[c, i, 2] * q2
    if not p[2] > 1e-3:
        return 0.0, 0.0, False
    zi = 1.0 / p[2]
    px, py = p[0] * zi, p[1] * zi
    dx, dy = px - xy[n, 0], py - xy[n, 1]
    for r in range(2):
        P[r, 0] = lens[n, r, 0] * zi
        P[r, 1] = lens[n, r, 1] * zi
        P[r, 2] = -(lens[n, r, 0] * px + lens[n, r, 1] * py) * zi
    return lens[n, 0, 0] * dx + lens[n, 0, 1] * dy, lens[n, 1, 0] * dx + lens[n, 1, 1] * dy, True


@njit(cache=True, nogil=True)
def _residuals_kernel(starts, X, V, frame, cam, dt, xy, lens, R_pan_inv, R_tilt_inv, R_home_t, pan_point,
                      tilt_point, t_home):
    """Every view's error, px, shape (n, 2); NaN behind the camera."""
    n_views = len(frame)
    e = np.empty((n_views, 2))
    w, y, z1, z, p = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    P = np.empty((2, 3))
    for k in range(len(starts) - 1):
        for n in range(starts[k], starts[k + 1]):
            e0, e1, ok = _view(n, X[k], V[k], frame, cam, dt, xy, lens, R_pan_inv, R_tilt_inv, R_home_t,
                               pan_point, tilt_point, t_home, w, y, z1, z, p, P)
            e[n, 0] = e0 if ok else np.nan
            e[n, 1] = e1 if ok else np.nan
    return e


@njit(cache=True, nogil=True)
def _triangulate_kernel(starts, X, V, frame, cam, dt, xy, lens, R_pan_inv, R_tilt_inv, R_cw, R_home_t,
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
                e0, e1, ok = _view(n, X[k], V[k], frame, cam, dt, xy, lens, R_pan_inv, R_tilt_inv, R_home_t,
                                   pan_point, tilt_point, t_home, w, y, z1, z, p, P)
                if not ok:
                    continue
                f = frame[n]
                for r in range(2):
                    for j in range(3):
                        J[r, j] = P[r, 0] * R_cw[f, 0, j] + P[r, 1] * R_cw[f, 1, j] + P[r, 2] * R_cw[f, 2, j]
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


@njit(cache=True, nogil=True)
def _normal_kernel(starts, X, V, frame, cam, dt, xy, lens, R_pan_inv, R_tilt_inv, R_cw, R_ht, R_home_t,
                   pan_point, tilt_point, t_home, u_pan, du_pan, u_tilt, du_tilt, angle, d_angle_d_offset,
                   reading, way, n_cams, max_views):
    """The reduced normal equations ``S`` (9 c, 9 c), gradient ``g`` (9 c,) and errors ``e`` (n, 2).

    Per point, with ``J_X`` and ``J_t`` the Jacobians of its views' errors by the point and by
    the camera parameters, ``C = sum J_X^T J_X = L L^T`` and ``W = L^-1 J_X^T J_t`` per view:
    ``S += sum J_t^T J_t - sum_(u, v) W_u^T W_v`` and ``g += sum J_t^T e - sum W_u^T L^-1 b``.
    """
    m = 9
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
            e0, e1, ok = _view(n, X[k], V[k], frame, cam, dt, xy, lens, R_pan_inv, R_tilt_inv, R_home_t,
                               pan_point, tilt_point, t_home, w, y, z1, z, p, P)
            if not ok:
                e[n, 0] = np.nan
                e[n, 1] = np.nan
                continue
            e[n, 0], e[n, 1] = e0, e1
            f, c = frame[n], cam[n]
            # d p / d pan = R_ht (-u_pan x y), d p / d tilt = R_home^T (-u_tilt x z)
            a[0] = -(u_pan[c, 1] * y[2] - u_pan[c, 2] * y[1])
            a[1] = -(u_pan[c, 2] * y[0] - u_pan[c, 0] * y[2])
            a[2] = -(u_pan[c, 0] * y[1] - u_pan[c, 1] * y[0])
            for i in range(3):
                dpan[i] = R_ht[f, i, 0] * a[0] + R_ht[f, i, 1] * a[1] + R_ht[f, i, 2] * a[2]
            a[0] = -(u_tilt[c, 1] * z[2] - u_tilt[c, 2] * z[1])
            a[1] = -(u_tilt[c, 2] * z[0] - u_tilt[c, 0] * z[2])
            a[2] = -(u_tilt[c, 0] * z[1] - u_tilt[c, 1] * z[0])
            for i in range(3):
                dtilt[i] = R_home_t[c, i, 0] * a[0] + R_home_t[c, i, 1] * a[1] + R_home_t[c, i, 2] * a[2]
            for i in range(3):
                dp[i, 0] = dpan[i] * d_angle_d_offset[f, 0] + dtilt[i] * d_angle_d_offset[f, 1]
                dp[i, 1] = dpan[i] * reading[f, 0]
                dp[i, 2] = dtilt[i] * reading[f, 1]
                dp[i, 7] = dpan[i] * way[f, 0]
                dp[i, 8] = dtilt[i] * way[f, 1]
            # the axes' directions: d/du of Rot(u, -angle) v along du is
            # (du x v) sin(-angle) + (1 - cos angle) (du (u.v) + u (du.v))
            for axis in range(2):
                s = -math.sin(angle[f, axis])
                oc = 1.0 - math.cos(angle[f, axis])
                for kk in range(2):
                    if axis == 0:
                        d0, d1, d2 = du_pan[c, kk, 0], du_pan[c, kk, 1], du_pan[c, kk, 2]
                        u0, u1, u2 = u_pan[c, 0], u_pan[c, 1], u_pan[c, 2]
                        v0, v1, v2 = w[0], w[1], w[2]
                    else:
                        d0, d1, d2 = du_tilt[c, kk, 0], du_tilt[c, kk, 1], du_tilt[c, kk, 2]
                        u0, u1, u2 = u_tilt[c, 0], u_tilt[c, 1], u_tilt[c, 2]
                        v0, v1, v2 = z1[0], z1[1], z1[2]
                    uv = u0 * v0 + u1 * v1 + u2 * v2
                    dv = d0 * v0 + d1 * v1 + d2 * v2
                    a[0] = (d1 * v2 - d2 * v1) * s + oc * (d0 * uv + u0 * dv)
                    a[1] = (d2 * v0 - d0 * v2) * s + oc * (d1 * uv + u1 * dv)
                    a[2] = (d0 * v1 - d1 * v0) * s + oc * (d2 * uv + u2 * dv)
                    col = 3 + 2 * axis + kk
                    for i in range(3):
                        if axis == 0:
                            dp[i, col] = R_ht[f, i, 0] * a[0] + R_ht[f, i, 1] * a[1] + R_ht[f, i, 2] * a[2]
                        else:
                            dp[i, col] = (R_home_t[c, i, 0] * a[0] + R_home_t[c, i, 1] * a[1]
                                          + R_home_t[c, i, 2] * a[2])
            for r in range(2):
                for j in range(3):
                    JX[nv, r, j] = P[r, 0] * R_cw[f, 0, j] + P[r, 1] * R_cw[f, 1, j] + P[r, 2] * R_cw[f, 2, j]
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
            nv += 1
        if nv == 0:
            continue
        # C = L L^T (Cholesky), then L^-1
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
            for v in range(u, nv):             # the upper triangle of blocks; mirrored below
                bv = cv[v] * m
                for i in range(m):
                    w0, w1, w2 = W[u, 0, i], W[u, 1, i], W[u, 2, i]
                    for j in range(m):
                        S[bu + i, bv + j] -= w0 * W[v, 0, j] + w1 * W[v, 1, j] + w2 * W[v, 2, j]
    # each point's views are in camera order (one view per camera), so the pairs above filled the
    # blocks (c_u, c_v) with c_u <= c_v: complete the lower ones from the upper
    for bu in range(n_cams):
        for bv in range(bu + 1, n_cams):
            for i in range(m):
                for j in range(m):
                    S[bv * m + j, bu * m + i] = S[bu * m + i, bv * m + j]
    return S, g, e


class _Bundle:
    """Residuals, triangulation and reduced normal equations of the views for parameters ``theta``."""

    def __init__(self, model: _Model, views: _Views):
        self.model = model
        self.views = views
        v = views
        self.starts = np.concatenate([[0], np.flatnonzero(np.diff(v.point)) + 1, [len(v)]]).astype(np.int64) \
            if len(v) else np.zeros(1, dtype=np.int64)
        self._arrays = (np.ascontiguousarray(v.frame, np.int64), np.ascontiguousarray(v.camera, np.int64),
                        np.ascontiguousarray(v.dt_s, float), np.ascontiguousarray(v.xy, float),
                        np.ascontiguousarray(v.lens, float))
        self.max_views = int(np.max(np.diff(self.starts), initial=1))

    def _poses(self, theta: np.ndarray) -> dict:
        """Per frame: the inverse pan and tilt rotations and what the derivatives need."""
        m = self.model
        reading, rate, _ = m.readings(theta)
        angle, slope, way = m.angles(theta, reading, rate)
        u_pan, du_pan, u_tilt, du_tilt = m.directions(theta)
        cam_f = m.obs.frame_camera
        R_pan_inv = rotation_matrix(u_pan[cam_f], -angle[:, 0])          # (f, 3, 3)
        R_tilt_inv = rotation_matrix(u_tilt[cam_f], -angle[:, 1])
        R_ht = m.R_cam_home[cam_f] @ R_tilt_inv
        R_cw = R_ht @ R_pan_inv
        c = np.ascontiguousarray
        return dict(R_pan_inv=c(R_pan_inv), R_tilt_inv=c(R_tilt_inv), R_ht=c(R_ht), R_cw=c(R_cw),
                    u_pan=c(u_pan), du_pan=c(du_pan), u_tilt=c(u_tilt), du_tilt=c(du_tilt), angle=c(angle),
                    d_angle_d_offset=c(slope * rate), reading=c(reading), way=c(way))

    def _points(self, X: np.ndarray) -> np.ndarray:
        """``X`` as the kernels need it, checked against the views (the kernels do not check bounds)."""
        X = np.array(X, dtype=float)
        if X.shape != (self.views.n_points, 3) or self.views.velocity.shape != X.shape:
            raise ValueError(f"Expected points and velocities of shape ({self.views.n_points}, 3), got {X.shape} "
                             f"and {self.views.velocity.shape}.")
        return X

    def _geometry(self):
        m = self.model
        return (np.ascontiguousarray(m.R_cam_home), np.ascontiguousarray(m.pan_point),
                np.ascontiguousarray(m.tilt_point), np.ascontiguousarray(m.t_home))

    def residuals(self, theta: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Each view's reprojection error, px, shape (n, 2); NaN behind its camera."""
        pose = self._poses(theta)
        frame, cam, dt, xy, lens = self._arrays
        R_home_t, pan_point, tilt_point, t_home = self._geometry()
        return _residuals_kernel(self.starts, self._points(X),
                                 np.ascontiguousarray(self.views.velocity, float), frame, cam, dt, xy, lens,
                                 pose["R_pan_inv"], pose["R_tilt_inv"], R_home_t, pan_point, tilt_point, t_home)

    def triangulate(self, theta: np.ndarray, X: np.ndarray, iterations: int = 4) -> np.ndarray:
        """The points minimising their views' errors for ``theta`` (Gauss-Newton from ``X``)."""
        pose = self._poses(theta)
        frame, cam, dt, xy, lens = self._arrays
        R_home_t, pan_point, tilt_point, t_home = self._geometry()
        X = self._points(X)
        _triangulate_kernel(self.starts, X, np.ascontiguousarray(self.views.velocity, float), frame, cam, dt, xy,
                            lens, pose["R_pan_inv"], pose["R_tilt_inv"], pose["R_cw"], R_home_t, pan_point,
                            tilt_point, t_home, int(iterations))
        return X

    def cost(self, theta: np.ndarray, X: np.ndarray) -> float:
        e = self.residuals(theta, X)
        e = np.where(np.isfinite(e), e, 1e3)
        return float(np.sum(e * e))

    def normal_equations(self, theta: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reduced (Schur complement) normal equations of the camera parameters.

        Returns
        -------
        S : ndarray, shape (9 c, 9 c)
        g : ndarray, shape (9 c,)
            The reduced gradient (half the cost's).
        e : ndarray, shape (n, 2)
            The views' errors, px.
        """
        pose = self._poses(theta)
        frame, cam, dt, xy, lens = self._arrays
        R_home_t, pan_point, tilt_point, t_home = self._geometry()
        return _normal_kernel(self.starts, self._points(X),
                              np.ascontiguousarray(self.views.velocity, float), frame, cam, dt, xy, lens,
                              pose["R_pan_inv"], pose["R_tilt_inv"], pose["R_cw"], pose["R_ht"], R_home_t,
                              pan_point, tilt_point, t_home, pose["u_pan"], pose["du_pan"], pose["u_tilt"],
                              pose["du_tilt"], pose["angle"], pose["d_angle_d_offset"], pose["reading"],
                              pose["way"], self.model.n_cams, self.max_views)


def _lm(bundle: _Bundle, theta: np.ndarray, X: np.ndarray, free: np.ndarray,
        max_iterations: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the free camera parameters, the points eliminated.

    Returns
    -------
    theta, X
        The solution.
    S : ndarray, shape (k, k)
        The reduced normal matrix of the ``k`` free parameters there.
    e : ndarray, shape (n, 2)
        The residuals there, px.
    """
    index = np.flatnonzero(free.ravel())
    X = bundle.triangulate(theta, X)
    cost = bundle.cost(theta, X)
    lam = 1e-4
    S, g, e = bundle.normal_equations(theta, X)
    for _ in range(max_iterations if len(index) else 0):
        S_f, g_f = S[np.ix_(index, index)], g[index]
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
        S, g, e = bundle.normal_equations(theta, X)
        if gain < 1e-10 * cost:
            break
    return theta, X, S[np.ix_(index, index)], e


def _sigma(norms: np.ndarray) -> float:
    """The per-axis standard deviation of 2D errors from the median of their lengths (Rayleigh)."""
    return float(np.median(norms)) / math.sqrt(2 * math.log(2)) if len(norms) else 0.0


def _reject(model: _Model, bundle: _Bundle, e: np.ndarray, X: np.ndarray) -> tuple:
    """The bundle without views beyond ``REJECT_SIGMAS`` robust standard deviations of their camera's
    errors (and without points left with fewer than two views), its points, and whether any view was
    rejected."""
    norm = np.linalg.norm(e, axis=1)
    finite = np.isfinite(norm)
    keep = finite.copy()
    camera = bundle.views.camera
    for c in range(model.n_cams):           # each camera by its own noise: one off camera keeps its views
        mine = finite & (camera == c)
        keep[mine] = norm[mine] <= REJECT_SIGMAS * _sigma(norm[mine])
    if keep.all():
        return bundle, X, False
    views, alive = bundle.views.subset(keep)
    return _Bundle(model, views), X[alive], True


def _robust_fit(model: _Model, views: _Views, theta: np.ndarray, X: np.ndarray, free: np.ndarray,
                rounds: int = 6) -> tuple:
    """`_lm` on the views within ``REJECT_SIGMAS`` robust standard deviations, then the views beyond
    them at the solution rejected, until none are.

    Returns
    -------
    theta, X, S, e, bundle
        The solution, its reduced normal matrix and residuals, and the bundle of the views kept.
    """
    bundle = _Bundle(model, views)
    X = bundle.triangulate(theta, X, iterations=6)
    for _ in range(2):                     # gross outliers (ghosts, blobs of two markers) first
        e = bundle.residuals(theta, X)
        bundle, X, rejected = _reject(model, bundle, e, X)
        if not rejected or bundle.views.n_points < MIN_POINTS:
            break
        X = bundle.triangulate(theta, X, iterations=6)
    for i in range(rounds):
        theta, X, S, e = _lm(bundle, theta, X, free)
        if i == rounds - 1:
            break
        smaller, X_smaller, rejected = _reject(model, bundle, e, X)
        if not rejected or smaller.views.n_points < MIN_POINTS:
            break
        bundle, X = smaller, X_smaller
    return theta, X, S, e, bundle


# -- results ---------------------------------------------------------------------------

@dataclass
class CameraRefinement:
    """What refine found for one camera.

    ``offset_ns``, ``joint_scale`` and the axes are the output rig's (the input's
    where not determined); the ``*_std`` are the fit's standard deviations (None
    where the data held nothing to estimate them from); ``backlash_deg`` is each
    joint's fitted play (full width, pan then tilt; 0 where not fitted), which the
    rig file cannot hold; ``determined`` says which parameters the capture
    determined (the others were kept).
    """

    camera: str
    offset_ns: int
    input_offset_ns: int
    offset_std_ns: Optional[float]
    joint_scale: tuple
    input_joint_scale: tuple
    joint_scale_std: list
    axis_correction_deg: dict
    axis_std_deg: dict
    rms_px_before: float
    rms_px_after: float
    views: int
    rms_speed_deg_s: float
    determined: dict
    warnings: list = field(default_factory=list)
    backlash_deg: list = field(default_factory=lambda: [0.0, 0.0])
    backlash_std_deg: list = field(default_factory=lambda: [None, None])

    def report(self, recording: str, session_warnings: tuple = ()) -> dict:
        """The ``refine`` block stored under the camera's ``calibration`` key (its warnings
        followed by those about the whole session)."""
        def rounded(value, digits):
            return None if value is None or not math.isfinite(value) else float(f"{value:.{digits}g}")

        return {
            "recording": recording,
            "offset_ns": int(self.offset_ns),
            "input_offset_ns": int(self.input_offset_ns),
            "offset_std_ns": rounded(self.offset_std_ns, 4),
            "joint_scale": [float(s) for s in self.joint_scale],
            "input_joint_scale": [float(s) for s in self.input_joint_scale],
            "joint_scale_std": [rounded(s, 4) for s in self.joint_scale_std],
            "axis_correction_deg": {k: rounded(v, 4) for k, v in self.axis_correction_deg.items()},
            "axis_std_deg": {k: rounded(v, 4) for k, v in self.axis_std_deg.items()},
            "rms_px_before": rounded(self.rms_px_before, 5),
            "rms_px_after": rounded(self.rms_px_after, 5),
            "views": int(self.views),
            "rms_speed_deg_s": rounded(self.rms_speed_deg_s, 4),
            "backlash_deg": [rounded(b, 4) for b in self.backlash_deg],
            "backlash_std_deg": [rounded(b, 4) for b in self.backlash_std_deg],
            "determined": dict(self.determined),
            "warnings": list(self.warnings) + list(session_warnings),
        }


@dataclass
class RefineResult:
    """The refined rig (each camera's report under ``calibration.refine``) and the per-camera results."""

    rig: Rig
    cameras: dict
    recording: str
    n_steps_read: int
    n_steps_used: int
    n_points: int
    n_views: int
    duration_s: float
    warnings: list
    wall_s: float = 0.0

    def table(self) -> str:
        """The report as text: one row per camera, then the warnings."""
        def num(value, fmt, scale=1.0):
            if value is None or not math.isfinite(value):
                return "-".rjust(int(fmt.split(".")[0]))
            return format(value * scale, fmt)

        axes = any(cam.determined.get("pan_axis") or cam.determined.get("tilt_axis") or
                   cam.axis_std_deg.get("pan") is not None for cam in self.cameras.values())
        head = (f"{'camera':<8} {'views':>7} {'RMS px before':>13} {'after':>7}  {'offset ms':>10} {'std':>7} "
                f"{'input':>8}  {'pan gain':>10} {'std':>7}  {'tilt gain':>10} {'std':>7}  "
                f"{'backlash pan':>13} {'tilt':>6}" + (f"  {'axes deg pan':>12} {'tilt':>7}" if axes else ""))
        lines = [f"{self.recording}: {self.n_steps_used} of {self.n_steps_read} time steps "
                 f"({self.duration_s:.2f} s), {self.n_points} markers, {self.n_views} views", head]
        for cam in self.cameras.values():
            det = cam.determined

            def kept(key):
                return " " if det.get(key) else "*"

            line = (f"{cam.camera:<8} {cam.views:7d} {num(cam.rms_px_before, '13.4f')} "
                    f"{num(cam.rms_px_after, '7.4f')}  {cam.offset_ns / 1e6:+9.4f}{kept('offset')} "
                    f"{num(cam.offset_std_ns, '7.4f', 1e-6)} {cam.input_offset_ns / 1e6:+8.4f}  "
                    f"{cam.joint_scale[0]:9.6f}{kept('pan_scale')} {num(cam.joint_scale_std[0], '7.1e')}  "
                    f"{cam.joint_scale[1]:9.6f}{kept('tilt_scale')} {num(cam.joint_scale_std[1], '7.1e')}  "
                    f"{num(cam.backlash_deg[0] if det.get('pan_backlash') else None, '13.2f', 1e3)} "
                    f"{num(cam.backlash_deg[1] if det.get('tilt_backlash') else None, '6.2f', 1e3)}")
            if axes:
                line += (f"  {cam.axis_correction_deg['pan']:11.4f}{kept('pan_axis')} "
                         f"{cam.axis_correction_deg['tilt']:6.4f}{kept('tilt_axis')}")
            lines.append(line)
        lines.append("* not determined by the capture: kept at the input rig's value; backlash (mdeg, the play "
                     "of the joints' gears) is fitted alongside but a rig file cannot hold it")
        # the cameras' warnings, those saying the same of several cameras once
        said: dict[str, list] = {}
        for cam in self.cameras.values():
            for w in cam.warnings:
                said.setdefault(w.removeprefix(f"{cam.camera}: "), []).append(cam.camera)
        lines.extend(f"warning: {', '.join(cams)}: {text}" for text, cams in said.items())
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


# -- refine -------------------------------------------------------------------------------

def _check_capture(recording: Recording) -> None:
    kind = recording.metadata.get("session", {}).get("kind")
    if kind == "calibration" or "control_points.csv" in recording.attachments:
        why = "its session kind is 'calibration'" if kind == "calibration" else "it has control points attached"
        raise CalibrationError(f"{recording.path}: expected a capture session (a subject moving, the stages "
                               f"tracking it), got a calibration session ({why}); refine needs the stages "
                               f"turning while markers move")


def _variances(S: np.ndarray, e: np.ndarray, n_points: int, free: np.ndarray) -> np.ndarray:
    """Each free parameter's variance from ``sigma^2 S^-1``, shaped like ``free`` (NaN where not free)."""
    finite = np.isfinite(e).all(axis=1)
    dof = max(2 * int(finite.sum()) - 3 * n_points - int(free.sum()), 1)
    sigma2 = float(np.sum(e[finite] ** 2)) / dof
    var = np.full(free.shape, np.nan)
    if free.any():
        # scaled to a unit diagonal; a parameter the data do not touch (a zero column, or one in the
        # null space of the rest) has an infinite variance
        diag = np.diag(S)
        touched = diag > 1e-300
        scale = np.sqrt(np.where(touched, diag, 1.0))
        w, V = np.linalg.eigh(np.where(np.outer(touched, touched), S / scale[:, None] / scale[None, :], 0.0))
        null = w <= 1e-12 * max(float(w.max(initial=0.0)), 1e-300)
        inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, w))
        var_n = (V ** 2) @ inv
        unknown = ~touched | ((V[:, null] ** 2).sum(axis=1) > 1e-9)
        var.flat[np.flatnonzero(free.ravel())] = np.where(unknown, np.inf, var_n / scale ** 2 * sigma2)
    return var


def _stds(var: np.ndarray) -> dict:
    """Per camera (c,), the standard deviations in report units: offset ns, gains, axis directions deg."""
    return {
        "offset": np.sqrt(var[:, 0]) * 1e6,
        "pan_scale": np.sqrt(var[:, 1]),
        "tilt_scale": np.sqrt(var[:, 2]),
        "pan_axis": np.degrees(np.sqrt(var[:, 3] + var[:, 4])),
        "tilt_axis": np.degrees(np.sqrt(var[:, 5] + var[:, 6])),
        "pan_backlash": np.degrees(np.sqrt(var[:, 7])),
        "tilt_backlash": np.degrees(np.sqrt(var[:, 8])),
    }


_COLUMNS = {"offset": [0], "pan_scale": [1], "tilt_scale": [2], "pan_axis": [3, 4], "tilt_axis": [5, 6],
            "pan_backlash": [7], "tilt_backlash": [8]}
_LIMITS = {"offset": OFFSET_STD_LIMIT_NS, "pan_scale": SCALE_STD_LIMIT, "tilt_scale": SCALE_STD_LIMIT,
           "pan_axis": AXIS_STD_LIMIT_DEG, "tilt_axis": AXIS_STD_LIMIT_DEG,
           "pan_backlash": BACKLASH_STD_LIMIT_DEG, "tilt_backlash": BACKLASH_STD_LIMIT_DEG}
_WHAT = {"offset": ("the joint time offset", 1e-6, "ms"), "pan_scale": ("the pan gain", 1.0, ""),
         "tilt_scale": ("the tilt gain", 1.0, ""), "pan_axis": ("the pan axis direction", 1.0, "deg"),
         "tilt_axis": ("the tilt axis direction", 1.0, "deg"), "pan_backlash": ("the pan backlash", 1.0, "deg"),
         "tilt_backlash": ("the tilt backlash", 1.0, "deg")}
_AXES = [3, 4, 5, 6]


def _settle(model: _Model, fit: tuple, free: np.ndarray, std: dict, start: tuple, stage: list,
            why: dict) -> tuple:
    """Hold the parameters of a stage that the capture does not determine (at the input's values,
    backlash at none) and fit again, until nothing more is held.

    ``fit`` is `_robust_fit`'s result for ``free``, started from ``start`` (parameters,
    points, views), where each new fit starts too. ``stage`` lists the columns this
    stage added: only they are held; where one of an earlier stage is no longer
    determined with them, the camera's new ones are held instead (they are confounded
    with it). ``free`` (updated in place), ``std`` (each parameter's last standard
    deviation while free) and ``why`` ((camera, parameter) to the reason it was held,
    where that is not its own standard deviation) are updated.
    """
    theta, X, S, e, bundle = fit
    while True:
        now = _stds(_variances(S, e, bundle.views.n_points, free))
        held = np.zeros_like(free)
        for key, columns in _COLUMNS.items():
            was_free = free[:, columns[0]]
            std[key] = np.where(was_free, now[key], std[key])
            bad = was_free & ~(now[key] <= _LIMITS[key])
            held[np.ix_(bad, columns if columns[0] in stage else stage)] = True
            if columns[0] not in stage:
                for c in np.flatnonzero(bad):
                    for other, cols in _COLUMNS.items():
                        if cols[0] in stage and free[c, cols[0]]:
                            why[(c, other)] = f"it cannot be told apart from {_WHAT[key][0]}"
        held &= free
        if not held.any():
            return theta, X, S, e, bundle
        log.debug("refine: held %s", {key: np.flatnonzero(held[:, cols[0]]).tolist()
                                      for key, cols in _COLUMNS.items() if held[:, cols[0]].any()})
        free &= ~held
        theta, X, S, e, bundle = _robust_fit(model, start[2], np.where(free, start[0], model.theta0), start[1],
                                             free)


def refine(recording: Recording, rig: Rig, *, min_views: int = 3, gate_px: float = 1.0,
           max_steps: int = MAX_STEPS, fit_axes: bool = False, progress: ProgressFn = None) -> RefineResult:
    """Refine every camera's joint time offset, joint gains and axis directions from a capture session.

    Parameters
    ----------
    recording : Recording
        A capture session (not a calibration session).
    rig : Rig
        The calibrated rig; every camera must be in the recording.
    min_views : int
        The fewest cameras a marker must be seen by to be used.
    gate_px : float
        The matching gate once the parameters are refined (the first matching
        uses at least ``WIDE_GATE_PX``).
    max_steps : int
        At most this many time steps are used, spread over the session.
    fit_axes : bool
        Also correct the axes' directions where the capture determines them (off by
        default: see the module docstring).
    progress : callable, optional
        ``progress(steps read, steps expected or 0)`` while reading.

    Returns
    -------
    RefineResult
        The refined rig: each camera's offset, gains and axis directions where
        determined, everything else as in ``rig``, and the report.

    Raises
    ------
    CalibrationError
        If the recording is a calibration session, or too few markers are reconstructed.
    RigError, RecordingError
        If a camera of the rig is not in the recording, or the recording cannot be read
        (its joints without measured states, say).
    """
    started = time.perf_counter()
    if min_views < 2:
        raise ValueError(f"Expected min_views of at least 2, got {min_views}.")
    _check_capture(recording)
    rig.check_recorded(recording.cameras, str(recording.path))
    source = str(recording.path)
    warnings: list[str] = []
    known = {cam.id for cam in rig} | {cam.image_topic for cam in rig}
    ignored = [c for c, topic in recording.cameras.items() if c not in known and topic not in known]
    if ignored:
        warnings.append(f"camera(s) {', '.join(ignored)} of the recording are not in the rig: not used")
    obs = collect_observations(recording, rig, max_steps=max_steps, progress=progress)
    if obs.truncation:
        log.warning("%s: %s; refining from the complete part", source, obs.truncation)
        warnings.append(f"the recording is damaged ({obs.truncation}); refined from the complete part")
    model = _Model(rig, obs)
    ideal = _ideal_blobs(rig, obs)
    n_cams = model.n_cams
    speed = _rms_speed(model)

    def too_few(n_points: int) -> CalibrationError:
        return CalibrationError(
            f"{source}: only {n_points} markers were reconstructed in {len(obs.step_index)} time steps "
            f"(need at least {MIN_POINTS}) with the rig{' ' + rig.source if rig.source else ''}; refine needs "
            f"markers seen by at least {min_views} cameras at once")

    # the fit in stages, each from the solution of the one before: the time offsets and gains (the
    # markers matched again as they improve); then the backlashes; then, if asked, the axes
    free = np.zeros((n_cams, _N_PARAMS), dtype=bool)
    free[:, 0:3] = True
    free[speed < MIN_SPEED_DEG_S, 0] = False
    theta = model.theta0.copy()
    for gate in (max(WIDE_GATE_PX, gate_px), gate_px, gate_px):
        views, matched = _match(model, theta, ideal, gate_px=gate, min_views=min_views)
        if views.n_points < MIN_POINTS:
            raise too_few(views.n_points)
        free[np.bincount(views.camera, minlength=n_cams) < MIN_CAMERA_VIEWS] = False
        previous = theta
        fit = _robust_fit(model, views, theta, matched, free)
        theta, X, bundle = fit[0], fit[1], fit[4]
        if bundle.views.n_points < MIN_POINTS:
            raise too_few(bundle.views.n_points)
        moved = _largest_shift_px(bundle, previous, theta, X)
        log.info("refine: gate %.2f px, %d markers, %d views, predictions moved by up to %.3f px", gate,
                 bundle.views.n_points, len(bundle.views), moved)
        if gate == gate_px and moved < 0.05:
            break
    seen = np.bincount(bundle.views.camera, minlength=n_cams) >= MIN_CAMERA_VIEWS
    tried = free.copy()
    std = {key: np.full(n_cams, np.nan) for key in _PARAMETERS}
    why: dict = {}
    fit = _settle(model, fit, free, std, (model.theta0, matched, views), [0, 1, 2], why)
    for columns in ([7, 8], _AXES if fit_axes else []):
        if not columns:
            continue
        free[np.ix_(seen, columns)] = True
        tried |= free
        start = (fit[0], fit[1], fit[4].views)
        fit = _settle(model, _robust_fit(model, start[2], start[0], start[1], free), free, std, start, columns,
                      why)
        log.info("refine: with %s: RMS %.4f px over %d views", "the backlashes" if 7 in columns else "the axes",
                 _rms(fit[3]), len(fit[4].views))
    theta, X, S, e, bundle = fit

    rms = _rms(fit[3])
    if rms > _POOR_FIT_PX:
        warnings.append(f"the markers fit the refined rig poorly (RMS {rms:.2f} px over {len(bundle.views)} views): "
                        f"is the rig this studio's calibrated one?")
    rig_out, cameras = _results(model, bundle, theta, X, tried, free, std, why, speed, source, warnings)
    return RefineResult(rig_out, cameras, source, obs.n_steps_read, len(obs.step_index), bundle.views.n_points,
                        len(bundle.views), obs.duration_s, warnings, time.perf_counter() - started)


def _largest_shift_px(bundle: _Bundle, before: np.ndarray, after: np.ndarray, X: np.ndarray) -> float:
    """How far the markers' predictions moved from one parameter set to another, px (99th percentile)."""
    e0 = bundle.residuals(before, X)
    e1 = bundle.residuals(after, X)
    shift = np.linalg.norm(e1 - e0, axis=1)
    shift = shift[np.isfinite(shift)]
    return float(np.percentile(shift, 99)) if len(shift) else 0.0


def _rms_speed(model: _Model) -> np.ndarray:
    """Each camera's RMS joint speed (pan and tilt together) over its frames with blobs, deg/s, shape (c,)."""
    _, rate, _ = model.readings(np.zeros_like(model.theta0))
    speed2 = np.sum(rate ** 2, axis=1) * 1e6                       # (rad/s)^2
    seen = np.diff(model.obs.blob_start) > 0
    out = np.zeros(model.n_cams)
    for c, frames in enumerate(model.frames_of):
        frames = frames[seen[frames]]
        if len(frames):
            out[c] = math.degrees(math.sqrt(float(np.mean(speed2[frames]))))
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b))))


def _rms(e: np.ndarray) -> float:
    norm2 = np.sum(e * e, axis=1)
    norm2 = norm2[np.isfinite(norm2)]
    return float(np.sqrt(np.mean(norm2))) if len(norm2) else float("nan")


def _finite(value) -> Optional[float]:
    value = float(value)
    return value if math.isfinite(value) else None


def _results(model: _Model, bundle: _Bundle, theta: np.ndarray, X: np.ndarray, tried: np.ndarray,
             free: np.ndarray, std: dict, why: dict, speed: np.ndarray, source: str,
             session_warnings: list) -> tuple[Rig, dict]:
    """The refined rig and each camera's `CameraRefinement`."""
    views = bundle.views
    e_after = bundle.residuals(theta, X)
    e_before = bundle.residuals(model.theta0, bundle.triangulate(model.theta0, X, iterations=8))
    u_pan, _, u_tilt, _ = model.directions(theta)
    _, _, outside = model.readings(theta)
    cameras, refined = [], {}
    for c, cam in enumerate(model.rig):
        mine = views.camera == c
        n_views = int(mine.sum())
        determined = {key: bool(free[c, _COLUMNS[key][0]]) for key in _PARAMETERS}
        notes = []
        frames = model.frames_of[c]
        if determined["offset"] and len(frames) and np.mean(outside[frames]) > 0.01:
            notes.append(f"{cam.id}: the joint time offset moved by {theta[c, 0]:+.2f} ms, beyond the joint states "
                         f"kept around the frames: refining the output rig again would check it")
        if n_views < MIN_CAMERA_VIEWS:
            notes.append(f"{cam.id}: only {n_views} views of reconstructed markers (need {MIN_CAMERA_VIEWS}): "
                         f"every value kept at the input's")
        else:
            for key in _PARAMETERS:
                asked = key == "offset" or tried[c, _COLUMNS[key][0]]
                if determined[key] or key.endswith("backlash") or not asked:
                    continue            # determined, a nuisance, or not asked for
                what, scale, unit = _WHAT[key]
                value, limit = std[key][c] * scale, _LIMITS[key] * scale
                if key == "offset" and not tried[c, 0]:
                    reason = (f"the stage barely turns: RMS joint speed {speed[c]:.2f} deg/s, below "
                              f"{MIN_SPEED_DEG_S:g}")
                elif (c, key) in why:
                    reason = why[(c, key)]
                elif math.isfinite(value):
                    unit = f" {unit}" if unit else ""
                    reason = f"std {value:.3g}{unit}, limit {limit:g}{unit}"
                else:
                    reason = "the capture holds nothing to estimate it from"
                notes.append(f"{cam.id}: {what} is not determined by the capture ({reason}): kept at the input's")
        if determined["offset"] and tried[c, 7] and not (determined["pan_backlash"] and determined["tilt_backlash"]):
            notes.append(f"{cam.id}: the backlash of the joints is not determined by the capture (a longer one, "
                         f"with the stages turning both ways, would determine it): any backlash shifts the time "
                         f"offset found by about half of it over the joint's speed")
        offset = cam.joint_time_offset_ns + (int(round(theta[c, 0] * 1e6)) if determined["offset"] else 0)
        backlash = [math.degrees(2 * theta[c, 7 + j]) if determined[f"{joint}_backlash"] else 0.0
                    for j, joint in enumerate(("pan", "tilt"))]
        gains = tuple(float(theta[c, 1 + j]) if determined[key] else float(cam.joint_scale[j])
                      for j, key in enumerate(("pan_scale", "tilt_scale")))
        st = cam.stage
        pan_axis = Axis(u_pan[c], st.pan_axis.point) if determined["pan_axis"] else st.pan_axis
        tilt_axis = Axis(u_tilt[c], st.tilt_axis.point) if determined["tilt_axis"] else st.tilt_axis
        stage = PanTilt(pan_axis, tilt_axis, st.R_world_cam_home, st.t_world_cam_home)
        pan_dir, tilt_dir = pan_axis.direction, tilt_axis.direction
        result = CameraRefinement(
            camera=cam.id, offset_ns=offset, input_offset_ns=cam.joint_time_offset_ns,
            offset_std_ns=_finite(std["offset"][c]), joint_scale=gains, input_joint_scale=tuple(cam.joint_scale),
            joint_scale_std=[_finite(std["pan_scale"][c]), _finite(std["tilt_scale"][c])],
            axis_correction_deg={"pan": _angle_deg(pan_dir, st.pan_axis.direction),
                                 "tilt": _angle_deg(tilt_dir, st.tilt_axis.direction)},
            axis_std_deg={"pan": _finite(std["pan_axis"][c]), "tilt": _finite(std["tilt_axis"][c])},
            rms_px_before=_rms(e_before[mine]), rms_px_after=_rms(e_after[mine]), views=n_views,
            rms_speed_deg_s=float(speed[c]), determined=determined, warnings=notes, backlash_deg=backlash,
            backlash_std_deg=[_finite(2 * std["pan_backlash"][c]), _finite(2 * std["tilt_backlash"][c])])
        extra = dict(cam.extra)
        calibration = dict(extra["calibration"]) if isinstance(extra.get("calibration"), dict) else {}
        calibration["refine"] = result.report(source, tuple(session_warnings))
        extra["calibration"] = calibration
        unchanged = not any(determined.values())
        cameras.append(cam.replace(extra=extra) if unchanged else
                       cam.replace(joint_time_offset_ns=offset, joint_scale=gains, stage=stage, extra=extra))
        refined[cam.id] = result
    return Rig(tuple(cameras), model.rig.extra, model.rig.source), refined


def refine_recording(path, rig: Rig, **options) -> RefineResult:
    """:func:`refine` the capture session at ``path`` (a ``.mcap`` file or a rosbag2 folder)."""
    return refine(Recording(path), rig, **options)
