"""What a recording holds (``mocap info``): cameras, frame rates, joints, attachments, damage.

:func:`summarize` reads a recording and describes it as a :class:`SessionSummary`,
whose text is what ``mocap info`` prints.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from .recording import JointSeries, Recording, natural_key

__all__ = ["CameraSummary", "JointSummary", "SessionSummary", "summarize"]


@dataclass(frozen=True)
class CameraSummary:
    """The frames of one camera.

    Attributes
    ----------
    topic : str
        Its image topic.
    n_frames : int
        Frames read.
    first_ns, last_ns : int
        Header stamps of the first and the last frame, nanoseconds.
    width, height : int
        Image size of the first frame, pixels.
    """

    topic: str
    n_frames: int
    first_ns: int
    last_ns: int
    width: int
    height: int

    @property
    def fps(self) -> float:
        """Frames per second over the span of the stamps; NaN for a single frame."""
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.n_frames - 1) / span if span > 0 else float("nan")


@dataclass(frozen=True)
class JointSummary:
    """The samples of one joint.

    Attributes
    ----------
    topic : str
        The topic it was read from.
    n_samples : int
    rate_hz : float
        Samples per second over the span of their stamps; NaN for fewer than two.
    min_rad, max_rad : float
        Its smallest and largest position, radians.
    """

    topic: str
    n_samples: int
    rate_hz: float
    min_rad: float
    max_rad: float

    @classmethod
    def of(cls, series: JointSeries) -> "JointSummary":
        """The summary of a joint's series (at least one sample)."""
        span = (series.t_ns[-1] - series.t_ns[0]) / 1e9 if len(series.t_ns) > 1 else 0.0
        rate = (len(series.t_ns) - 1) / span if span > 0 else float("nan")
        return cls(series.topic, len(series.t_ns), rate, float(np.min(series.position)),
                   float(np.max(series.position)))


@dataclass(frozen=True)
class SessionSummary:
    """What a recording holds; its text (``str``) is what ``mocap info`` prints.

    Attributes
    ----------
    path : str
        The recording as given.
    size_bytes : int
        Size of its ``.mcap`` file.
    kind : str
        The ``session`` metadata's ``kind``, ``"unknown"`` without it.
    cameras : dict of str to CameraSummary
        By camera id, sorted.
    joint_states, joint_commands : dict of str to JointSummary
        Measured and commanded joints, by name, sorted.
    attachments : dict of str to int
        Attachment sizes in bytes, by name.
    metadata : dict of str to dict of str to str
        The metadata records.
    truncation : str or None
        What a damaged end lost, None for a whole file.
    duration_s : float
        From the first frame to the last, seconds.
    """

    path: str
    size_bytes: int
    kind: str
    cameras: dict[str, CameraSummary]
    joint_states: dict[str, JointSummary]
    joint_commands: dict[str, JointSummary]
    attachments: dict[str, int]
    metadata: dict[str, dict[str, str]]
    truncation: str | None = None
    duration_s: float = field(default=0.0)

    def __str__(self) -> str:
        lines = [f"{self.path}: {self.kind} session, {self.size_bytes / 1e6:.1f} MB, {self.duration_s:.2f} s"]
        for cam_id, cam in self.cameras.items():
            lines.append(f"  {cam_id:<8} {cam.topic:<22} {cam.n_frames:>7} frames  {cam.width} x {cam.height}"
                         f"  {cam.fps:7.2f} fps")
        for label, joints in (("measured", self.joint_states), ("commanded", self.joint_commands)):
            for name, joint in joints.items():
                lines.append(f"  {name:<14} {label:<9} {joint.n_samples:>7} samples {joint.rate_hz:8.1f} Hz  "
                             f"[{math.degrees(joint.min_rad):7.2f}, {math.degrees(joint.max_rad):7.2f}] deg  "
                             f"({joint.topic})")
        if self.attachments:
            lines.append("  attachments: " + ", ".join(f"{k} ({v} bytes)" for k, v in self.attachments.items()))
        if self.truncation:
            lines.append(f"  damaged: {self.truncation}")
        return "\n".join(lines)


def summarize(path: str | os.PathLike) -> SessionSummary:
    """Describe a recording: read once for its frames and once each for its measured
    and commanded joints.

    Parameters
    ----------
    path : str or Path
        A ``.mcap`` file or a rosbag2 folder.

    Returns
    -------
    SessionSummary

    Raises
    ------
    RecordingError
        If the recording cannot be read.
    """
    recording = Recording(path)
    counts: dict[str, list] = {}
    for frame in recording.frames():
        entry = counts.get(frame.camera)
        if entry is None:
            counts[frame.camera] = [frame.topic, 1, frame.stamp_ns, frame.stamp_ns, frame.image.shape]
        else:
            entry[1] += 1
            entry[3] = frame.stamp_ns
    def by_name(item):                      # cam2 before cam10
        return natural_key(item[0])

    cameras = {cam: CameraSummary(topic, n, first, last, shape[1], shape[0])
               for cam, (topic, n, first, last, shape) in sorted(counts.items(), key=by_name)}
    states = {name: JointSummary.of(s) for name, s in sorted(recording.joint_states().items(), key=by_name)}
    commands = {name: JointSummary.of(s) for name, s in sorted(recording.joint_commands().items(), key=by_name)}
    stamps = [c.first_ns for c in cameras.values()] + [c.last_ns for c in cameras.values()]
    duration = (max(stamps) - min(stamps)) / 1e9 if stamps else 0.0
    return SessionSummary(
        path=str(path),
        size_bytes=recording.path.stat().st_size,
        kind=recording.metadata.get("session", {}).get("kind", "unknown"),
        cameras=cameras,
        joint_states=states,
        joint_commands=commands,
        attachments={name: len(data) for name, data in recording.attachments.items()},
        metadata=recording.metadata,
        truncation=str(recording.truncation) if recording.truncation else None,
        duration_s=duration,
    )
