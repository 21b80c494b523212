"""What refine reads of a capture session: the kept time steps, their frames, blobs and joint states.

The session is read once, streamed (:meth:`Recording.step_events` and
:meth:`Recording.assemble_steps`, the markers detected by
:func:`mocaptools.detection.detect_centres`), with the cameras reading their raw
joint readings (gain 1, no harmonics) at each frame's stamp plus the input rig's
offset. At most ``max_steps`` time steps are kept, spread evenly over the session
(in runs of three consecutive steps: every run while they fit, then every
second, fourth, ... one), each with every camera's blob centres and, per joint,
the ``JOINT_WINDOW`` joint states around the frame, so that memory does not grow
with the session's length. Each joint's side of the gears' play (the direction
of its last motion) is tracked on the whole stream of its states
(:class:`mocaptools.pantilt.JointHistory`).

This module owns that reading (:func:`collect_observations`) and its product,
the :class:`Observations` arrays every later stage of refine works on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from ..pantilt import JointHistory
from ..progress import ProgressFn
from ..recording import Recording, joint_mapping
from ..rig import Rig

__all__ = ["Observations", "JointWindow", "collect_observations", "MAX_STEPS", "JOINT_WINDOW"]

MAX_STEPS = 3000                 # time steps kept, spread over the session
JOINT_WINDOW = 16                # joint states kept around each frame, per joint
_RUN = 3                         # time steps are kept in runs of this many consecutive ones (for velocities)
_SIDE_WAIT_NS = 500_000_000      # a frame waits at most this long for its joints' states and sides
_HISTORY_NS = 1_500_000_000      # joint states kept behind the newest one while reading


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
        """The number of frames kept, ``f``."""
        return len(self.frame_camera)


@dataclass(frozen=True)
class JointWindow:
    """One frame's joint states around its reading time, pan then tilt.

    Attributes
    ----------
    stamps_ms : ndarray, shape (2, k)
        The states' stamps, ms after the frame's reading time (its stamp plus the
        input rig's offset).
    readings_rad : ndarray, shape (2, k)
        Their raw readings.
    side : ndarray of int, shape (2,)
        Each joint's side of the gears' play at the reading time (+1, -1 or 0).
    """

    stamps_ms: np.ndarray
    readings_rad: np.ndarray
    side: np.ndarray


@dataclass
class _KeptFrame:
    camera: int
    stamp_ns: int
    read_ns: int                     # the stamp plus the input's offset: where its joints are read
    uv_px: np.ndarray
    window: Optional[JointWindow] = None   # once its joint states are known
    dropped: bool = False


@dataclass
class _KeptStep:
    index: int
    stamp_ns: int
    frames: list


def _centres(image: np.ndarray) -> np.ndarray:
    from ..detection import detect_centres

    return detect_centres(image)


class _Collector:
    """One read of a session: the joints' histories, the kept steps, the frames waiting for their joint states."""

    def __init__(self, cameras: list, max_steps: int):
        self.cameras = cameras
        self.max_steps = max_steps
        self.order = {cam.id: i for i, cam in enumerate(cameras)}
        self.joints = {name: JointHistory() for cam in cameras for name in (cam.pan_joint, cam.tilt_joint)}
        self.joint_names = [(cam.pan_joint, cam.tilt_joint) for cam in cameras]
        self.offsets_ns = [int(cam.joint_time_offset_ns) for cam in cameras]
        self.image_topics = {cam.image_topic for cam in cameras}
        self.newest_ns: Optional[int] = None   # the newest joint state's stamp
        self.kept: list[_KeptStep] = []
        self.pending: list[_KeptFrame] = []    # frames waiting for the joint states after them
        self.stride = 1
        self.n_steps = 0
        self.first_stamp_ns: Optional[int] = None
        self.last_stamp_ns: Optional[int] = None

    def events(self, recording: Recording) -> Iterator[tuple]:
        """The recording's step events, the joint states recorded into the histories on the way."""
        for event in recording.step_events(self.cameras, hook=_centres):
            if event[0] not in self.image_topics:                     # a joint state
                _, stamp, names, values = event
                for name, value in zip(names, values):
                    history = self.joints.get(name)
                    if history is not None:
                        history.add(stamp, value)
                if self.newest_ns is None or stamp > self.newest_ns:
                    self.newest_ns = stamp
            yield event

    def add(self, step) -> None:
        """Count a time step, keep it if it falls on the stride, and thin the kept ones beyond ``max_steps``."""
        self.n_steps += 1
        if self.first_stamp_ns is None:
            self.first_stamp_ns = step.stamp_ns
        self.last_stamp_ns = step.stamp_ns
        if (step.index // _RUN) % self.stride:
            return
        frames = []
        for cam_id, frame in step.frames.items():
            c = self.order[cam_id]
            entry = _KeptFrame(c, frame.stamp_ns, frame.stamp_ns + self.offsets_ns[c],
                               np.asarray(frame.data, dtype=float).reshape(-1, 2))
            frames.append(entry)
            self.pending.append(entry)
        self.kept.append(_KeptStep(step.index, step.stamp_ns, frames))
        if len(self.kept) > self.max_steps:
            self.stride *= 2
            for s in self.kept:
                if (s.index // _RUN) % self.stride:
                    for entry in s.frames:
                        entry.dropped = True
            self.kept = [s for s in self.kept if (s.index // _RUN) % self.stride == 0]

    def settle(self, final: bool) -> None:
        """Give the waiting frames whose joint states are all in (all of them if ``final``) their windows."""
        done = 0
        for frame in self.pending:
            if frame.dropped:
                done += 1
                continue
            pan, tilt = (self.joints[name] for name in self.joint_names[frame.camera])
            if not final and not self.newest_ns - frame.read_ns > _SIDE_WAIT_NS:
                # wait for the states after the frame, and for its joints' sides to settle
                if min(pan.after(frame.read_ns), tilt.after(frame.read_ns)) < JOINT_WINDOW // 2:
                    break
                if not (pan.settled(frame.read_ns) and tilt.settled(frame.read_ns)):
                    break
            windows = [history.window(frame.read_ns, JOINT_WINDOW) for history in (pan, tilt)]
            if windows[0] is not None and windows[1] is not None:
                frame.window = JointWindow(np.stack([(w[0] - frame.read_ns) / 1e6 for w in windows]),
                                           np.stack([w[1] for w in windows]), np.array([w[2] for w in windows]))
            done += 1
        del self.pending[:done]

    def trim(self) -> None:
        """Forget the joint states no waiting frame needs (every 64 steps)."""
        if self.newest_ns is None or self.n_steps % 64:
            return
        cutoff = self.newest_ns - _HISTORY_NS
        if self.pending:
            cutoff = min(cutoff, min(f.read_ns for f in self.pending) - 100_000_000)
        for history in self.joints.values():
            history.trim(cutoff, JOINT_WINDOW)

    def expected_steps(self, span_ns: Optional[tuple]) -> int:
        """The session's number of time steps judged from its time span and the steps so far (0: not yet)."""
        if span_ns and self.n_steps > 10 and self.last_stamp_ns > self.first_stamp_ns:
            step_ns = (self.last_stamp_ns - self.first_stamp_ns) / (self.n_steps - 1)
            return int((span_ns[1] - span_ns[0]) / step_ns)
        return 0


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

    Returns
    -------
    Observations

    Raises
    ------
    ValueError
        If ``max_steps`` is below 2.
    RecordingError
        On a recording that cannot be read, or whose joints have no measured states.
    """
    if max_steps < 2:
        raise ValueError(f"Expected max_steps of at least 2, got {max_steps}.")
    cameras = joint_mapping(rig, raw=True)      # the raw readings: gains 1, no harmonics, the same time offsets
    reader = _Collector(cameras, max_steps)
    span_ns = recording.time_span_ns()
    expected = 0
    for step in recording.assemble_steps(cameras, reader.events(recording)):
        reader.add(step)
        reader.settle(final=False)
        reader.trim()
        if progress is not None and reader.n_steps % 50 == 0:
            expected = expected or reader.expected_steps(span_ns)
            progress(reader.n_steps, max(expected, reader.n_steps) if expected else 0)
    reader.settle(final=True)
    return _pack(reader, [cam.id for cam in cameras], recording)


def _pack(reader: _Collector, camera_ids: list, recording: Recording) -> Observations:
    """The kept steps as arrays; frames without joint windows are left out."""
    step_index, step_stamp, step_start = [], [], [0]
    frame_camera, frame_stamp, windows_ms, windows_rad, sides, blob_counts, blobs = [], [], [], [], [], [], []
    for s in reader.kept:
        frames = [f for f in s.frames if f.window is not None]
        if not frames:
            continue
        step_index.append(s.index)
        step_stamp.append(s.stamp_ns)
        for f in frames:
            frame_camera.append(f.camera)
            frame_stamp.append(f.stamp_ns)
            windows_ms.append(f.window.stamps_ms)
            windows_rad.append(f.window.readings_rad)
            sides.append(f.window.side)
            blob_counts.append(len(f.uv_px))
            blobs.append(f.uv_px)
        step_start.append(len(frame_camera))
    k = JOINT_WINDOW
    n_steps = reader.n_steps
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
        duration_s=(reader.last_stamp_ns - reader.first_stamp_ns) / 1e9 if n_steps else 0.0,
        truncation=str(recording.truncation) if recording.truncation else None,
    )
