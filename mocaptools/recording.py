"""Recorded sessions in MCAP: the catalogue of a session, and its streams (FORMAT.md section 1).

A session is one MCAP file (profile ``ros2``, message encoding ``cdr``, schema
encoding ``ros2msg``) holding grayscale frames on ``/<cam>/image_raw``
(``sensor_msgs/msg/Image``) and stage angles on topics ending in ``joint_states``
(measured) or ``joint_command(s)`` (commanded), both ``sensor_msgs/msg/JointState``.
A rosbag2 folder (``metadata.yaml`` beside one ``.mcap``) stands for its file.

This module owns :class:`Recording`: opening a session, what it holds (its
cameras and topics, attachments, metadata) and its streams (frames, joint states
and commands, time steps), with the rules FORMAT.md sets for its topics. The rooms
below it:

- :mod:`mocaptools.mcapfile` reads the MCAP container (records, chunks, summary,
  damage and salvage, spans), streaming and bounded;
- :mod:`mocaptools.rosmsg` holds the ROS 2 message definitions and their CDR;
- :mod:`mocaptools.timesteps` groups frames into time steps and gives them stage
  angles from the rig's joint mapping (:class:`CameraJoints`);
- :mod:`mocaptools.recordingwriter` writes sessions (:class:`RecordingWriter`).

Their public names used with recordings are importable from here too.

Reading streams the file one record (one chunk) at a time and never holds the
whole file. A file whose end is damaged (the capture crashed before the footer was
written) gives back every complete message before the damage; what was lost is
reported in :attr:`Recording.truncation` and in one logged warning. Damage
elsewhere, and any damage in a file that has its footer, raises
:class:`RecordingError` naming the file and the byte; sizes are bounded
(:mod:`mocaptools.mcapfile` says how). Attachments larger than 64 MiB are not
loaded (warned); a summary whose log times span more than a week is not used to
cut the session in pieces. :meth:`Recording.steps` holds at most 100 000 frames
waiting for their joint states (more is an error).

Messages: an invalid image (encoding, ``step < width``, data length not ``step *
height``), a CDR buffer too short for what it declares, a non-finite joint
position, or stamps going backwards within a topic (a joint, for joint states)
raise :class:`RecordingError` naming the file and the topic. A frame repeating the
previous stamp of its topic is a duplicate: it is skipped and counted in one
warning. A joint sample repeating a stamp replaces the earlier one.

Times are integer nanoseconds of the ``header.stamp`` clock; ``log_time`` is never
used for selection or synchronisation (it may run slower or faster than the stamps,
or out of order: a re-recorded ``ros2 bag play --rate``, simulated time, drift).

Windows (``start_ns``, ``end_ns``) hold exactly the messages whose header stamps
lie in them, as a full read would give them. The stamps are only in the messages,
so a window is chosen message by message and the file before it is still read:
:meth:`Recording.joint_states`, :meth:`Recording.joint_commands` and
:meth:`Recording.steps` read every chunk (the samples of different joints on one
topic need not come in order of their stamps, so no chunk can be known to hold
none after a start without reading it). :meth:`Recording.frames` passes over the
chunks before a start that provably hold no wanted frame at or after it: stamps
never go backwards within an image topic, so a frame of a camera stamped before
the start shows that every earlier frame of that camera is too; chunks are
decompressed by bisection to find such a frame of every camera (with the summary's
chunk index; otherwise the file is read from its start). Reading stops early after
an end only where stamps show nothing more can come: in :meth:`Recording.frames`
once every camera's stamps passed it, in :meth:`Recording.steps` once the stream
time is 0.25 s (and the largest joint time offset) past it and no frame waits, as
messages later than that are not waited for.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .errors import RecordingError
from .mcapfile import MAX_ATTACHMENT_BYTES, Channel, McapFile, Truncation, log_time_ns
from .recordingwriter import RecordingWriter
from .rosmsg import (
    IMAGE_DEFINITION,
    IMAGE_ENCODINGS,
    IMAGE_SCHEMA,
    JOINT_STATE_DEFINITION,
    JOINT_STATE_SCHEMA,
    decode_joint_state,
    decode_stamp,
    encode_image,
    encode_joint_state,
)
from .rosmsg import decode_image as _decode_image    # one name here, which a test of failures can replace
from .timesteps import (
    MAX_FRAMES_HELD,
    CameraJoints,
    Frame,
    StepAssembler,
    TimeStep,
    cameras_by_topic,
    check_joint_sample,
    frame_is_new,
    joint_mapping,
    warn_repeated,
)

__all__ = [
    "IMAGE_SCHEMA",
    "JOINT_STATE_SCHEMA",
    "IMAGE_DEFINITION",
    "JOINT_STATE_DEFINITION",
    "IMAGE_ENCODINGS",
    "CameraJoints",
    "Frame",
    "JointSeries",
    "Recording",
    "RecordingWriter",
    "TimeStep",
    "Truncation",
    "encode_image",
    "encode_joint_state",
    "joint_mapping",
    "natural_key",
]

logger = logging.getLogger(__name__)

# The bounds a Recording applies, read where they apply (module attributes, so that they can be lowered).
_MAX_ATTACHMENT_BYTES = MAX_ATTACHMENT_BYTES    # larger attachments are not loaded
_MAX_FRAMES_HELD = MAX_FRAMES_HELD              # frames steps() may hold waiting for joint states
_MAX_SPAN_NS = 7 * 86_400 * 10**9  # time_span_ns() gives up on summaries spanning more (a week)


@dataclass(frozen=True)
class JointSeries:
    """The samples of one joint, sorted by time.

    Attributes
    ----------
    t_ns : ndarray of int64, shape (n,)
        Header stamps, strictly increasing.
    position : ndarray of float64, shape (n,)
        Joint positions (radians for the stages).
    topic : str
        Topic the joint was read from.
    """

    t_ns: np.ndarray
    position: np.ndarray
    topic: str


def natural_key(name: str) -> tuple:
    """The sort key that orders names by their numbers: ``cam2`` before ``cam10``, ``cam2_pan`` before
    ``cam2_tilt`` and ``cam10_pan``."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name))


def _camera_id(topic: str) -> str:
    """The camera of an image topic: its first segment."""
    parts = [p for p in topic.split("/") if p]
    return parts[0] if parts else topic


def _topic_kind(topic: str) -> str | None:
    """``"image"``, ``"state"`` (measured joints), ``"command"`` (commanded joints) or None."""
    if topic.endswith("image_raw"):
        return "image"
    if topic.endswith("joint_states"):
        return "state"
    if topic.endswith("joint_command") or topic.endswith("joint_commands"):
        return "command"
    return None


class _JointSamples:
    """The samples of joints as they are read, by joint name: the one rule of
    :meth:`Recording.joint_states` and :meth:`Recording.joint_commands` for
    putting samples together (equal stamps of a joint keep the last sample).

    With ``check``, every sample is checked (:func:`check_joint_sample`, and a
    joint on two topics) and a bad one raises :class:`RecordingError`; without,
    a joint on two topics stops the gathering instead (``broken``): the reader
    that checks raises the error.
    """

    __slots__ = ("path", "check", "series", "last", "broken")

    def __init__(self, path: Path, check: bool = True):
        self.path = path
        self.check = check
        self.series: dict[str, tuple[str, list[int], list[float]]] = {}
        self.last: dict[str, int] = {}
        self.broken = False

    def add(self, where: str, topic: str, stamp: int, names: Sequence[str], positions: Sequence[float],
            inside: bool = True) -> None:
        """Add one joint state message; ``inside`` False: check it, but keep none of its samples."""
        if self.broken:
            return
        series = self.series
        for name, value in zip(names, positions):
            if self.check:
                check_joint_sample(where, name, stamp, value, self.last)
            entry = series.get(name)
            if entry is None:
                entry = series[name] = (topic, [], [])
            elif entry[0] != topic:
                if not self.check:
                    self.broken = True
                    return
                raise RecordingError(
                    f"{self.path}: joint {name!r} appears on two topics, "
                    f"{entry[0]!r} and {topic!r}."
                )
            if not inside:
                continue
            t, p = entry[1], entry[2]
            if t and t[-1] == stamp:
                p[-1] = value
            else:
                t.append(stamp)
                p.append(value)

    def result(self) -> dict[str, JointSeries]:
        """The series gathered, sorted by joint name."""
        return {
            name: JointSeries(
                t_ns=np.asarray(t, dtype=np.int64), position=np.asarray(p, dtype=np.float64), topic=topic
            )
            for name, (topic, t, p) in sorted(self.series.items())
        }


def _window(series: dict[str, JointSeries], start_ns: int | None, end_ns: int | None) -> dict[str, JointSeries]:
    """``series`` cut to the samples stamped in ``[start_ns, end_ns]`` (every joint kept)."""
    if start_ns is None and end_ns is None:
        return dict(series)
    out = {}
    for name, s in series.items():
        lo = 0 if start_ns is None else int(np.searchsorted(s.t_ns, start_ns, side="left"))
        hi = len(s.t_ns) if end_ns is None else int(np.searchsorted(s.t_ns, end_ns, side="right"))
        out[name] = JointSeries(t_ns=s.t_ns[lo:hi].copy(), position=s.position[lo:hi].copy(), topic=s.topic)
    return out


class Recording:
    """A recorded session, read as a stream (FORMAT.md section 1).

    Parameters
    ----------
    path : str or Path
        A ``.mcap`` file, or a rosbag2 folder (``metadata.yaml`` beside exactly one
        ``.mcap`` file).
    keep_joints : bool
        Keep the joint samples that a step assembly of the whole file reads
        (:meth:`steps`, or :meth:`assemble_steps` of the events of every span), so
        that :meth:`joint_states` (and, where this process read the file itself,
        :meth:`joint_commands`) afterwards give them without reading the file
        again. They are what those methods would read; a joint message those would
        reject is not kept, and the methods then read the file and raise as usual.
        Without it, nothing is kept and memory does not grow with the recording.

    Attributes
    ----------
    path : Path
        The ``.mcap`` file actually read.
    mcap : McapFile
        Its container reader.

    Raises
    ------
    RecordingError
        If the path is missing, is not MCAP, or is a folder that is not a rosbag2
        folder with one ``.mcap`` file.
    """

    def __init__(self, path: str | os.PathLike, *, keep_joints: bool = False):
        self.path = self._resolve(Path(path))
        self.mcap = McapFile(self.path, max_attachment_bytes=_MAX_ATTACHMENT_BYTES)
        self._offsets_cache: tuple[int, int] | None | bool = False
        self._cameras: dict[str, str] | None = None
        self._steps_stats: dict[str, int] = {}
        self._keep_joints = bool(keep_joints)
        self._kept: dict[str, dict[str, JointSeries]] = {}     # "state", "command": the series read whole

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r})"

    @staticmethod
    def _resolve(path: Path) -> Path:
        if not path.exists():
            raise RecordingError(f"{path}: no such recording (file or rosbag2 folder).")
        if not path.is_dir():
            return path
        if not (path / "metadata.yaml").is_file():
            raise RecordingError(
                f"{path}: expected a .mcap file or a rosbag2 folder with metadata.yaml, "
                f"got a folder without metadata.yaml."
            )
        found = sorted(p for p in path.glob("*.mcap") if p.is_file())
        if len(found) != 1:
            names = ", ".join(p.name for p in found) or "none"
            raise RecordingError(
                f"{path}: expected exactly one .mcap file beside metadata.yaml, "
                f"got {len(found)} ({names})."
            )
        return found[0]

    @property
    def truncation(self) -> Truncation | None:
        """What a read found lost at a damaged end (no footer, a record cut short or corrupt
        at the end); None while the file has read whole."""
        return self.mcap.truncation

    # ------------------------------------------------------------------ extent

    def _log_offsets(self) -> tuple[int, int] | None:
        """The range of (log_time - header stamp) over the first messages, or None.

        The log time is another clock (the receive time), which may run at
        another rate than the stamps or out of order: it is only used for the
        estimate of :meth:`time_span_ns`, never to select or synchronise.
        """
        if self._offsets_cache is False:
            offsets = []
            kinds = ("image", "state", "command")
            for channel, buf, s, e in self.mcap.messages(lambda ch: _topic_kind(ch.topic) in kinds):
                try:
                    stamp = decode_stamp(buf, s, e, "")
                except RecordingError:
                    continue
                offsets.append(log_time_ns(buf, s) - stamp)
                if len(offsets) >= 64:
                    break
            self._offsets_cache = (min(offsets), max(offsets)) if offsets else None
        return self._offsets_cache

    def time_span_ns(self) -> tuple[int, int] | None:
        """About the first and last header stamp, from the summary; None without one.

        Taken from the summary's log times less the log-to-stamp offset of the
        first messages, so good to a few milliseconds where the log clock runs
        with the stamps (one running slower or faster scales the span): enough
        for progress and an estimate of the length, never to select frames. None
        too when the summary's log times run backwards or span more than a week
        (no session does; a damaged or hostile summary would have the session cut
        in countless pieces).
        """
        summary = self.mcap.summary()
        offsets = self._log_offsets() if summary is not None and summary.log_span else None
        if offsets is None:
            return None
        first, last = summary.log_span
        if not 0 <= last - first <= _MAX_SPAN_NS:
            # contradicts itself, or longer than any session: not used to cut the session in pieces
            logger.debug("%s: log time span %d..%d ns not used", self.path, first, last)
            return None
        return first - offsets[1], last - offsets[0]

    def spans(self, size: int = 32 << 20) -> list[tuple[int, int | None]] | None:
        """The data section cut at chunks into byte ranges of about ``size``
        uncompressed bytes each, for :meth:`step_events` to read apart (each
        record lies in exactly one range); None where the file must be read in
        one pass: it is damaged or cut short, or its summary lacks the channels
        or the chunk index.
        """
        return self.mcap.spans(size)

    # ------------------------------------------------------------------ catalogue

    def _check_channel(self, channel: Channel, schema_name: str) -> None:
        where = f"{self.path}: topic {channel.topic!r}"
        if channel.schema_name != schema_name:
            raise RecordingError(
                f"{where}: expected schema {schema_name!r}, got {channel.schema_name!r}."
            )
        if channel.message_encoding != "cdr":
            raise RecordingError(
                f"{where}: expected message encoding 'cdr', got {channel.message_encoding!r}."
            )

    @property
    def attachments(self) -> dict[str, bytes]:
        """Attachments by name (e.g. ``rig.json``, ``control_points.csv``)."""
        return self.mcap.attachments()

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (e.g. ``{"session": {"kind": "calibration"}}``)."""
        return self.mcap.metadata()

    @property
    def cameras(self) -> dict[str, str]:
        """Camera id to image topic, sorted by id.

        Image topics are those ending in ``image_raw``; the id is the first segment
        of the topic. Without a summary section the whole file is scanned once.
        """
        if self._cameras is None:
            channels = self.mcap.channels()
            if channels is None:
                found: dict[int, Channel] = {}

                def collect(channel: Channel) -> bool:
                    found[channel.id] = channel
                    return False

                for _ in self.mcap.messages(collect):
                    pass
                channels = found
            self._cameras = self._camera_map(channels.values())
        return self._cameras

    def _camera_map(self, channels: Iterable[Channel], check: bool = True) -> dict[str, str]:
        out: dict[str, str] = {}
        for channel in channels:
            if _topic_kind(channel.topic) != "image":
                continue
            if check:
                self._check_channel(channel, IMAGE_SCHEMA)
            cam = _camera_id(channel.topic)
            if cam in out and out[cam] != channel.topic:
                raise RecordingError(
                    f"{self.path}: camera {cam!r} has two image topics, "
                    f"{out[cam]!r} and {channel.topic!r}."
                )
            out[cam] = channel.topic
        return dict(sorted(out.items()))

    def frames(
        self,
        cameras: Iterable[str] | str | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[Frame]:
        """Stream the frames, in file order.

        Parameters
        ----------
        cameras : iterable of str, optional
            Camera ids; default every camera.
        start_ns, end_ns : int, optional
            Keep frames whose header stamp lies in ``[start_ns, end_ns]``, every one of
            them whatever the log times; chunks before ``start_ns`` are passed over
            only where the stamps show they hold none (see the module's notes).

        Yields
        ------
        Frame
            With ``pan_rad`` and ``tilt_rad`` NaN.

        Raises
        ------
        RecordingError
            On a camera without an image topic (at once when the file has a summary,
            else once the stream ended), on invalid images, or on stamps going
            backwards within a topic.
        """
        ids = None if cameras is None else ([cameras] if isinstance(cameras, str) else list(cameras))
        wanted_ids = None if ids is None else set(ids)
        known = self.mcap.channels()
        topics_known: set[str] | None = None
        if known is not None:
            cams = self._camera_map(known.values(), check=False)
            if ids is not None:
                self._require_cameras(ids, cams)
            topics_known = {cams[i] for i in (ids if ids is not None else cams)}
        seen: set[str] = set()
        checked: set[int] = set()

        def select(channel: Channel) -> bool:
            if _topic_kind(channel.topic) != "image" or (wanted_ids is not None
                                                         and _camera_id(channel.topic) not in wanted_ids):
                return False
            if channel.id not in checked:
                self._check_channel(channel, IMAGE_SCHEMA)
                checked.add(channel.id)
            return True

        span = None
        if start_ns is not None and known is not None:
            span = self._frames_span(known, wanted_ids, start_ns)
        last: dict[int, int] = {}
        done: set[str] = set()
        repeated: dict[str, int] = {}
        try:
            for channel, buf, s, e in self.mcap.messages(select, span):
                topic = channel.topic
                where = f"{self.path}: topic {topic!r}"
                camera = _camera_id(topic)
                seen.add(camera)
                stamp = decode_stamp(buf, s, e, where)
                if not frame_is_new(where, channel.id, stamp, last, repeated, topic):
                    continue
                if start_ns is not None and stamp < start_ns:
                    continue
                if end_ns is not None and stamp > end_ns:
                    done.add(topic)
                    if topics_known is not None and done >= topics_known:
                        return
                    continue
                stamp, image = _decode_image(buf, s, e, where)
                yield Frame(camera=camera, topic=topic, stamp_ns=stamp, image=image)
            if ids is not None and known is None:
                self._require_cameras(ids, {i: "" for i in seen}, scanned=True)
        finally:
            warn_repeated(self.path, repeated)

    def _frames_span(self, known: Mapping[int, Channel], wanted_ids: set[str] | None,
                     start_ns: int) -> tuple[int, None] | None:
        """Where :meth:`frames` from ``start_ns`` starts reading (see :meth:`McapFile.window_span`)."""
        return self.mcap.window_span(frozenset(
            cid for cid, channel in known.items()
            if _topic_kind(channel.topic) == "image"
            and (wanted_ids is None or _camera_id(channel.topic) in wanted_ids)), start_ns, decode_stamp)

    def _require_cameras(self, ids: Iterable[str], cams: Mapping[str, str], scanned: bool = False) -> None:
        for cam in ids:
            if cam not in cams:
                have = ", ".join(sorted(cams)) or "none"
                raise RecordingError(
                    f"{self.path}: camera {cam!r} has no image topic in the recording "
                    f"(cameras with frames{' seen' if scanned else ''}: {have})."
                )

    def _joints(
        self, kind: str, start_ns: int | None, end_ns: int | None
    ) -> dict[str, JointSeries]:
        checked: set[int] = set()

        def select(channel: Channel) -> bool:
            if _topic_kind(channel.topic) != kind:
                return False
            if channel.id not in checked:
                self._check_channel(channel, JOINT_STATE_SCHEMA)
                checked.add(channel.id)
            return True

        if kind in self._kept:
            return _window(self._kept[kind], start_ns, end_ns)
        samples = _JointSamples(self.path)
        # every chunk is read, whatever the window (samples of different joints on one topic need
        # not come in order of their stamps); each message is decoded at once, so buffers are reused
        for channel, buf, s, e in self.mcap.messages(select, reuse=True):
            where = f"{self.path}: topic {channel.topic!r}"
            stamp, names, position = decode_joint_state(buf, s, e, where)
            inside = (start_ns is None or stamp >= start_ns) and (end_ns is None or stamp <= end_ns)
            samples.add(where, channel.topic, stamp, names, position, inside)
        return samples.result()

    def joint_states(
        self, start_ns: int | None = None, end_ns: int | None = None
    ) -> dict[str, JointSeries]:
        """Measured joint angles (topics ending in ``joint_states``), by joint name.

        Parameters
        ----------
        start_ns, end_ns : int, optional
            Keep samples whose header stamp lies in ``[start_ns, end_ns]``, every one of
            them whatever the log times (the whole file is read).

        Returns
        -------
        dict of str to JointSeries
            Sorted by joint name. Equal stamps of a joint keep the last sample.
            Without reading the file again where a step assembly kept them
            (``keep_joints``).
        """
        return self._joints("state", start_ns, end_ns)

    def joint_commands(
        self, start_ns: int | None = None, end_ns: int | None = None
    ) -> dict[str, JointSeries]:
        """Commanded joint angles (topics ending in ``joint_command(s)``), by joint name.

        See :meth:`joint_states`.
        """
        return self._joints("command", start_ns, end_ns)

    def steps(
        self,
        cameras: Sequence[CameraJoints | Any],
        start_ns: int | None = None,
        end_ns: int | None = None,
        tolerance_ns: int | None = None,
    ) -> Iterator[TimeStep]:
        """Stream time steps: the frames of several cameras at one instant, with angles.

        The file is read once. Frames are grouped by nearest stamp: a frame joins the
        open time step nearest to it within ``tolerance_ns`` that has no frame of its
        camera yet. Each frame's ``pan_rad`` and ``tilt_rad`` are its camera's
        measured joints (topics ending in ``joint_states``) interpolated linearly at
        ``stamp + joint_time_offset_ns``, then mapped through the encoder model
        (FORMAT.md section 2): ``scale * r + sum_k (c_k cos(k r) + s_k sin(k r))`` with
        ``joint_scale`` and, where the camera has them, its harmonics. Frames are held only
        until joint samples on both sides of their stamp have arrived, and joint
        samples only as long as pending frames may need them, so memory does not grow
        with the length of the recording.

        Frames whose stamp lies more than 5 ms outside the span of their joint
        states (or inside a gap of more than 0.25 s) get no angles: they are skipped,
        counted, and reported in one warning at the end. Messages may arrive in the
        file up to 0.25 s of stream time (the newest stamp read so far) after others
        with the same stamp; frames arriving later than that are skipped too.

        Parameters
        ----------
        cameras : sequence of CameraJoints or camera objects
            The rig's joint mapping of each camera (:func:`joint_mapping`; with
            ``raw=True`` for the raw readings), or objects with its fields, as rig
            cameras have them (:meth:`CameraJoints.of`): ``id``, ``image_topic``,
            ``pan_joint``, ``tilt_joint``, ``joint_scale`` (pan, tilt),
            ``joint_time_offset_ns`` and optionally ``joint_harmonics`` (``{"pan":
            [(k, c_k, s_k), ...], "tilt": [...]}``, radians; none when absent).
        start_ns, end_ns : int, optional
            Keep frames whose header stamp lies in ``[start_ns, end_ns]``, whatever the log
            times (the file before ``start_ns`` is read too: its joint states may be needed).
        tolerance_ns : int, optional
            Largest stamp difference within a time step; default 0.4 times the median
            frame period seen so far.

        Yields
        ------
        TimeStep
            In order of time; ``frames`` lists cameras in the order given.

        Raises
        ------
        RecordingError
            If a camera has no image topic in the recording, or one of its joints
            never appears (raised once frames have waited 2 s of stream time for it,
            or at the end), or on invalid messages.
        """
        return self.assemble_steps(cameras, self.step_events(cameras, start_ns=start_ns),
                                   start_ns, end_ns, tolerance_ns)

    def step_events(self, cameras: Sequence[CameraJoints | Any], span: tuple[int, int | None] | None = None,
                    hook: Callable[[np.ndarray], Any] | None = None,
                    start_ns: int | None = None) -> Iterator[tuple]:
        """The messages :meth:`steps` is made of, decoded, in file order: the first
        half of it, which :meth:`assemble_steps` completes.

        With ``span`` (one of :meth:`spans`), only that part of the file is read,
        so that the parts can be read apart (in other processes) and their events
        put together in order. Read whole here (no ``span``) by a recording that
        keeps its joints (``keep_joints``), the joint commands read on the way are
        kept too (:meth:`joint_commands`). Yields ``(topic, stamp_ns, image, data)`` for a
        frame of one of the ``cameras`` (``image`` None and ``data`` what
        ``hook`` made of it, where there is a hook: the image the hook gets is
        then good only during the call), ``(topic, stamp_ns, names, positions)``
        for a joint state. With ``start_ns``, a frame stamped before it comes as
        ``(topic, stamp_ns, None, None)``: its image is neither decoded nor given
        to the hook (:meth:`assemble_steps` with that ``start_ns`` needs only its
        stamp). Every message is read whatever ``start_ns``: a window is chosen by
        the stamps, message by message.
        """
        _, by_topic = self._step_specs(cameras)
        checked: set[int] = set()
        where: dict[str, str] = {}
        commands = _JointSamples(self.path) if self._keep_joints and span is None else None

        def select(channel: Channel) -> bool:
            if channel.topic in by_topic:
                schema = IMAGE_SCHEMA
            elif _topic_kind(channel.topic) == "state":
                schema = JOINT_STATE_SCHEMA
            elif commands is not None and _topic_kind(channel.topic) == "command":
                try:
                    self._check_channel(channel, JOINT_STATE_SCHEMA)
                except RecordingError:          # joint_commands() reads the file and says so
                    commands.broken = True
                    return False
                where[channel.topic] = f"{self.path}: topic {channel.topic!r}"
                return True
            else:
                return False
            if channel.id not in checked:
                self._check_channel(channel, schema)
                checked.add(channel.id)
                where[channel.topic] = f"{self.path}: topic {channel.topic!r}"
            return True

        for channel, buf, s, e in self.mcap.messages(select, span, reuse=hook is not None):
            topic = channel.topic
            if commands is not None and topic not in by_topic and _topic_kind(topic) == "command":
                if not commands.broken:
                    try:
                        commands.add(where[topic], topic, *decode_joint_state(buf, s, e, where[topic]))
                    except RecordingError:      # joint_commands() reads the file and says so
                        commands.broken = True
                continue
            if topic in by_topic:
                if start_ns is not None:
                    stamp = decode_stamp(buf, s, e, where[topic])
                    if stamp < start_ns:
                        yield topic, stamp, None, None
                        continue
                stamp, image = _decode_image(buf, s, e, where[topic])
                yield (topic, stamp, None, hook(image)) if hook is not None else (topic, stamp, image, None)
            else:
                yield (topic, *decode_joint_state(buf, s, e, where[topic]))
        if commands is not None and not commands.broken:
            self._kept["command"] = commands.result()

    def assemble_steps(self, cameras: Sequence[CameraJoints | Any], events: Iterable[tuple],
                       start_ns: int | None = None, end_ns: int | None = None,
                       tolerance_ns: int | None = None) -> Iterator[TimeStep]:
        """Time steps from the :meth:`step_events` of the whole file, in order:
        the second half of :meth:`steps` (same parameters). A frame's
        ``data`` is what the events' hook made of its image."""
        mapping, _ = self._step_specs(cameras)
        if not mapping:
            return
        require_topics = self.mcap.channels() is None
        assembler = StepAssembler(self.path, mapping, tolerance_ns, max_frames_held=_MAX_FRAMES_HELD)
        self._steps_stats = assembler.stats
        if self._keep_joints:
            events = self._keeping_states(events, {cam.image_topic for cam in mapping})
        yield from assembler.assemble(events, start_ns, end_ns, require_topics=require_topics)

    def camera_events(self, hook: Callable[[np.ndarray], Any]) -> Iterator[tuple]:
        """:meth:`step_events` of every camera of the recording (:attr:`cameras`), in one pass of the
        whole file, each frame's ``data`` what ``hook`` made of its image: what a reconstruction with any
        rig of these cameras reads (:func:`mocaptools.scanning.of_topics` keeps those of its cameras).

        A recording that keeps its joints (``keep_joints``) keeps the joint states and the commands
        read on the way, each sample checked as :meth:`joint_states` checks them.

        Raises
        ------
        RecordingError
            While iterating, on damage in the recording or a bad joint sample.
        """
        cameras = [CameraJoints(cam, topic, "", "") for cam, topic in self.cameras.items()]
        events = self.step_events(cameras, hook=hook)
        return self._keeping_states(events, set(self.cameras.values()), check=True) if self._keep_joints else events

    def _keeping_states(self, events: Iterable[tuple], image_topics: set[str],
                        check: bool = False) -> Iterator[tuple]:
        """``events`` as they are, their joint states kept once every one has passed; checked
        with ``check``, else not (the assembly checks them, and raises on a bad one)."""
        states = _JointSamples(self.path, check=check)
        for event in events:
            if event[0] not in image_topics:
                states.add(f"{self.path}: topic {event[0]!r}" if check else "", *event)
            yield event
        if not states.broken:
            self._kept["state"] = states.result()

    def _step_specs(self, cameras: Sequence[CameraJoints | Any]) -> tuple[list[CameraJoints],
                                                                            dict[str, CameraJoints]]:
        """The cameras' joint mapping and the mapping by image topic, checked against the summary."""
        mapping = joint_mapping(cameras)
        by_topic = cameras_by_topic(self.path, mapping)
        known = self.mcap.channels()
        if known is not None and mapping:
            topics = {c.topic: c for c in known.values()}
            for cam in mapping:
                if cam.image_topic not in topics:
                    raise RecordingError(
                        f"{self.path}: camera {cam.id!r} has no image topic in the recording "
                        f"(expected {cam.image_topic!r})."
                    )
                self._check_channel(topics[cam.image_topic], IMAGE_SCHEMA)
        return mapping, by_topic
