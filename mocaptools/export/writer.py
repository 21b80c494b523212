"""The export's MCAP file: its channels, and the messages of each time step in order.

This module owns the writing of the view: :class:`ViewWriter` (an MCAP writer,
profile ``ros2``, that registers each schema and channel on first use, with the
channel's ``offered_qos_profiles``: :func:`offered_qos_profiles`), and
:class:`StepMessages` with :func:`write_steps`, which turn the recording's time
steps and the markers into messages (:class:`OutMessage`) in the order of their
stamps. What the messages say is :mod:`mocaptools.export.scene`'s.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from ..errors import MocapError
from ..progress import ProgressFn
from ..recording import Recording
from ..rig import Rig
from ..rosmsg import IMAGE_SCHEMA, encode_image
from .markers import MarkerGroup, MarkerSteps
from .messages import encode_camera_info, encode_tf_message
from .schemas import CAMERA_INFO_SCHEMA, IMAGE_ANNOTATIONS_SCHEMA, MARKER_ARRAY_SCHEMA, TF_SCHEMA, message_definition
from .scene import (
    MARKERS_TOPIC,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    Trails,
    camera_frames,
    camera_topics,
    image_annotations,
    marker_array,
    stage_transforms,
    static_transforms,
    visible_markers,
)

__all__ = ["OutMessage", "StepCounts", "ViewWriter", "StepMessages", "offered_qos_profiles", "step_cell",
           "write_steps"]

# rmw's policy values (rmw/types.h; the same numbers in Humble and Jazzy) and RMW_DURATION_INFINITE.
_KEEP_LAST, _RELIABLE, _TRANSIENT_LOCAL, _VOLATILE, _AUTOMATIC = 1, 1, 1, 2, 1
_INFINITE = "\n    sec: 9223372036\n    nsec: 854775807"
#: Depths of the publishers the export stands for: tf2_ros's static broadcaster keeps the last
#: transform message, its dynamic broadcaster 100, rclcpp's default 10.
_DEPTH = {TF_STATIC_TOPIC: 1, TF_TOPIC: 100}


def offered_qos_profiles(topic: str) -> str:
    """The ``offered_qos_profiles`` channel metadata of a topic, as ``ros2 bag record`` writes it.

    A YAML list with one profile, keep last, reliable, no deadline, lifespan or
    liveliness lease (RMW_DURATION_INFINITE), liveliness automatic: ``/tf_static``
    transient local with depth 1 (as tf2_ros's static broadcaster offers it, so that
    ``ros2 bag play`` latches it for late subscribers such as RViz), ``/tf`` volatile
    with depth 100, every other topic volatile with depth 10.

    The policies are rmw's numbers, the form rosbag2 writes up to Iron (metadata
    version 8). Jazzy's rosbag2 writes names (``keep_last``, ``transient_local``, ...)
    and reads both forms; Humble's reads numbers only, so numbers serve both. The
    durations are ``sec``/``nsec`` in both.

    Parameters
    ----------
    topic : str

    Returns
    -------
    str
        The YAML text, without a final newline (as yaml-cpp's ``Dump`` leaves it).
    """
    durability = _TRANSIENT_LOCAL if topic == TF_STATIC_TOPIC else _VOLATILE
    return (f"- history: {_KEEP_LAST}\n  depth: {_DEPTH.get(topic, 10)}\n  reliability: {_RELIABLE}\n"
            f"  durability: {durability}\n  deadline:{_INFINITE}\n  lifespan:{_INFINITE}\n"
            f"  liveliness: {_AUTOMATIC}\n  liveliness_lease_duration:{_INFINITE}\n"
            f"  avoid_ros_namespace_conventions: false")


@dataclass(frozen=True, eq=False)
class OutMessage:
    """One message of the export.

    Attributes
    ----------
    stamp_ns : int
        Its ``log_time`` and ``publish_time`` (the stamp of its data).
    topic : str
    schema : str
        Its type, for example ``tf2_msgs/msg/TFMessage``.
    data : bytes
        CDR.
    """

    stamp_ns: int
    topic: str
    schema: str
    data: bytes


class ViewWriter:
    """The MCAP writer: schemas and channels on first use, sequence numbers per channel.

    Parameters
    ----------
    stream : binary file
        Where the MCAP goes.
    compression : {"zstd", "lz4", "none"}
        Chunk compression.

    Attributes
    ----------
    writer : mcap.writer.Writer
        Started; :meth:`mcap.writer.Writer.finish` it when done.
    channels : dict of str to list
        Per topic, the channel id and the next sequence number.
    n : int
        Messages written.
    """

    def __init__(self, stream, compression: str):
        from mcap.writer import CompressionType, Writer

        from .. import __version__

        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self.writer = Writer(stream, chunk_size=1 << 20, compression=kind[compression])
        self.writer.start(profile="ros2", library=f"mocaptools {__version__} viewexport")
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, list[int]] = {}
        self.n = 0

    def write(self, message: OutMessage) -> None:
        """Add a message on its topic's channel (registered, with its schema, on first use)."""
        topic, schema, stamp_ns = message.topic, message.schema, int(message.stamp_ns)
        channel = self.channels.get(topic)
        if channel is None:
            sid = self.schemas.get(schema)
            if sid is None:
                sid = self.writer.register_schema(schema, "ros2msg", message_definition(schema).encode())
                self.schemas[schema] = sid
            qos = {"offered_qos_profiles": offered_qos_profiles(topic)}
            channel = self.channels[topic] = [self.writer.register_channel(topic, "cdr", sid, qos), 0]
        self.writer.add_message(channel[0], stamp_ns, message.data, stamp_ns, channel[1])
        channel[1] += 1
        self.n += 1


def step_cell(stamp_ns: int, previous_ns: Optional[int], following_ns: Optional[int]) -> tuple[int, int]:
    """The stamps nearer to a time step's than to the neighbouring steps': ``[lo, hi)``, integer ns.

    At the ends of the session the cell is as wide on the open side as on the other
    (5 ms either side for a single time step).

    Parameters
    ----------
    stamp_ns : int
        The time step's stamp.
    previous_ns, following_ns : int or None
        The stamps of the time steps before and after it (None at the ends).

    Returns
    -------
    lo_ns, hi_ns : int
    """
    before = None if previous_ns is None else (stamp_ns - previous_ns) // 2
    after = None if following_ns is None else (following_ns - stamp_ns + 1) // 2
    if before is None:
        before = after if after is not None else 5_000_000
    if after is None:
        after = before
    return stamp_ns - before, stamp_ns + after


@dataclass
class StepCounts:
    """What :class:`StepMessages` made so far.

    Attributes
    ----------
    n_steps, n_frames, n_detections : int
        Time steps, frames and detected blobs.
    n_marker_steps, n_markers : int
        Markers arrays and the markers in them.
    matched : int
        Time steps whose cell holds a markers group (those that reproject markers).
    first_ns, last_ns : int or None
        The first frame's stamp and the last time step's.
    """

    n_steps: int = 0
    n_frames: int = 0
    n_detections: int = 0
    n_marker_steps: int = 0
    n_markers: int = 0
    matched: int = 0
    first_ns: Optional[int] = None
    last_ns: Optional[int] = None


class StepMessages:
    """The messages of the export, one time step at a time (:meth:`messages`).

    Parameters
    ----------
    rig : Rig
    markers : MarkerSteps
        The markers, in time order.
    trail_s : float
        Length of the marker trails, seconds (0: none).
    with_images : bool
        Also copy the frames.

    Attributes
    ----------
    counts : StepCounts
    """

    def __init__(self, rig: Rig, markers: MarkerSteps, *, trail_s: float, with_images: bool):
        cams = list(rig)
        self.rig = rig
        self.markers = markers
        self.with_images = with_images
        self.counts = StepCounts()
        self.trails = Trails(round(trail_s * 1e9))
        self.topics = {cam.id: camera_topics(cam) for cam in cams}
        self.statics = [tf for cam in cams for tf in static_transforms(cam)]
        self.field_radius = {cam.id: cam.field_radius() for cam in cams}

    def messages(self, step, previous_ns: Optional[int], following_ns: Optional[int]) -> list[OutMessage]:
        """The messages of a time step, and of the markers groups that come before the next.

        Parameters
        ----------
        step : mocaptools.timesteps.TimeStep
            The time step: its ``stamp_ns`` and ``frames`` (camera id to frame).
        previous_ns, following_ns : int or None
            The stamps of the time steps before and after it (None at the ends).

        Returns
        -------
        list of OutMessage
            Sorted by stamp.
        """
        from ..detection import detect

        counts = self.counts
        batch = []
        if counts.first_ns is None:
            first = counts.first_ns = min(f.stamp_ns for f in step.frames.values())
            statics = [replace(tf, stamp_ns=first) for tf in self.statics]
            batch.append(OutMessage(first, TF_STATIC_TOPIC, TF_SCHEMA, encode_tf_message(statics)))
        counts.last_ns = step.stamp_ns
        lo, hi = step_cell(step.stamp_ns, previous_ns, following_ns)
        detections = {cam_id: detect(frame.image) for cam_id, frame in step.frames.items()}
        groups = self.markers.take(math.inf if following_ns is None else hi)
        inside = [g for g in groups if lo <= g.time_ns < hi]
        here = min(inside, key=lambda g: abs(g.time_ns - step.stamp_ns)) if inside else None
        counts.matched += here is not None
        for group in groups:
            batch.append(OutMessage(group.time_ns, MARKERS_TOPIC, MARKER_ARRAY_SCHEMA,
                                    marker_array(group, self.trails.update(group))))
            counts.n_marker_steps += 1
            counts.n_markers += len(group.track)
        for cam_id, frame in step.frames.items():
            batch += self._frame_messages(cam_id, frame, detections[cam_id], here)
        counts.n_steps += 1
        batch.sort(key=lambda m: m.stamp_ns)
        return batch

    def _frame_messages(self, cam_id: str, frame, blobs, here: Optional[MarkerGroup]) -> list[OutMessage]:
        """A frame's transforms, camera info, annotations (with the markers ``here``
        reprojected) and, with images, its image."""
        cam = self.rig[cam_id]
        t = frame.stamp_ns
        topics = self.topics[cam_id]
        optical = camera_frames(cam_id).optical
        batch = [OutMessage(t, TF_TOPIC, TF_SCHEMA,
                            encode_tf_message(stage_transforms(cam, t, frame.pan_rad, frame.tilt_rad))),
                 OutMessage(t, topics.camera_info, CAMERA_INFO_SCHEMA, encode_camera_info(t, cam, optical))]
        markers_uv_px = np.zeros((0, 2))
        if here is not None and len(here.markers_world):
            markers_uv_px = visible_markers(cam, here.markers_world, frame.pan_rad, frame.tilt_rad,
                                            self.field_radius[cam_id])
        annotations = image_annotations(cam_id, frame, blobs, markers_uv_px,
                                        here.time_ns if here is not None else 0)
        batch.append(OutMessage(t, topics.detections, IMAGE_ANNOTATIONS_SCHEMA, annotations))
        if self.with_images:
            batch.append(OutMessage(t, topics.image, IMAGE_SCHEMA, encode_image(t, frame.image, frame_id=optical)))
        self.counts.n_frames += 1
        self.counts.n_detections += len(blobs)
        return batch


def write_steps(out: ViewWriter, recording: Recording, rig: Rig, view: StepMessages, progress: ProgressFn) -> None:
    """Write every time step's messages, in order of their stamps within each step.

    Parameters
    ----------
    out : ViewWriter
    recording : Recording
    rig : Rig
        Its cameras' frames make the time steps.
    view : StepMessages
    progress : callable or None
        ``progress(done, total)``: parts per thousand of the recording's time span
        (``total`` 1000), or time steps (``total`` 0) when the span is unknown.

    Raises
    ------
    MocapError
        When no time step holds frames of the rig's cameras.
    """
    span = recording.time_span_ns()
    steps = recording.steps(list(rig))
    current = next(steps, None)
    if current is None:
        raise MocapError(f"{recording.path}: no time step holds frames of the rig's cameras.")
    previous = None
    for following in itertools.chain(steps, [None]):
        for message in view.messages(current, previous, None if following is None else following.stamp_ns):
            out.write(message)
        n_steps = view.counts.n_steps
        if progress is not None and n_steps % 8 == 1:
            if span is not None and span[1] > span[0]:
                done = round(1000 * (current.stamp_ns - span[0]) / (span[1] - span[0]))
                progress(min(max(done, 0), 1000), 1000)
            else:
                progress(n_steps, 0)
        previous, current = current.stamp_ns, following
