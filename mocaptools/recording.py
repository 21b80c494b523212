"""Recorded sessions in MCAP: write them, and stream them back (FORMAT.md section 1).

A session is one MCAP file (profile ``ros2``, message encoding ``cdr``, schema
encoding ``ros2msg``) holding grayscale frames on ``/<cam>/image_raw``
(``sensor_msgs/msg/Image``) and stage angles on topics ending in ``joint_states``
(measured) or ``joint_command(s)`` (commanded), both ``sensor_msgs/msg/JointState``.
A rosbag2 folder (``metadata.yaml`` beside one ``.mcap``) stands for its file.

Reading streams the file one record (one chunk) at a time and never holds the
whole file. A file whose end is damaged (the capture crashed before the footer was
written) gives back every complete message before the damage; what was lost is
reported in :attr:`Recording.truncation` and in one logged warning.

Damaged and hostile files. The reader never trusts a size it has not checked
against the file, and never lets one decide how much memory it takes:

- A file is *whole* when it ends in a footer and the closing magic; otherwise it
  is *truncated*. In a truncated file, damage in the last record (the one the
  end of the file cuts, or the last chunk, after which only message indexes
  follow) is truncation: a warning and :attr:`Recording.truncation`; complete
  messages of a cut chunk are still given back. Any damage elsewhere, and any
  damage at all in a whole file, raises :class:`RecordingError` naming the file
  and the byte: a record running past the end of the file, an invalid opcode, a
  chunk whose CRC does not match (every chunk's CRC is checked), a chunk that
  does not decompress to exactly the size it declares.
- Sizes are bounded: a chunk may declare at most 1 GiB uncompressed and a record
  hold at most 1 GiB (more is an error, and nothing of that size is allocated);
  decompression never produces more than the declared size (a zstd or lz4 frame
  that expands beyond it is an error, not a memory bomb). Attachments larger
  than 64 MiB are not loaded (warned); a summary section larger than 256 MiB,
  or one whose CRC does not match, or an index in it pointing outside the file,
  is ignored and the data section is scanned; a summary whose log times span
  more than a week is not used to cut the session in pieces. :meth:`Recording.steps`
  holds at most 100 000 frames waiting for their joint states (more is an error).
- Messages: an invalid image (encoding, ``step < width``, data length not
  ``step * height``), a CDR buffer too short for what it declares, a non-finite
  joint position, or stamps going backwards within a topic (a joint, for joint
  states) raise :class:`RecordingError` naming the file and the topic. A frame
  repeating the previous stamp of its topic is a duplicate: it is skipped and
  counted in one warning. A joint sample repeating a stamp replaces the earlier
  one.
- Only regular files are read (a FIFO or device would block or never end).

:class:`RecordingWriter` writes such files, for the simulator and for tests; its
low-level helpers (:func:`encode_image`, :func:`encode_joint_state`,
:meth:`RecordingWriter.write_message`) can also write invalid content on purpose.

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

import bisect
import logging
import math
import os
import struct
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from stat import S_ISREG
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .errors import RecordingError
from .files import temporary_beside

try:    # the same CRC-32, computed some 15 times faster (chunk CRCs are a share of reading)
    from isal.isal_zlib import crc32 as _crc32
except ImportError:     # pragma: no cover - a platform without isal's wheels
    from zlib import crc32 as _crc32

__all__ = [
    "IMAGE_SCHEMA",
    "JOINT_STATE_SCHEMA",
    "IMAGE_DEFINITION",
    "JOINT_STATE_DEFINITION",
    "Frame",
    "JointSeries",
    "Recording",
    "RecordingWriter",
    "TimeStep",
    "Truncation",
    "encode_image",
    "encode_joint_state",
]

logger = logging.getLogger(__name__)

IMAGE_SCHEMA = "sensor_msgs/msg/Image"
JOINT_STATE_SCHEMA = "sensor_msgs/msg/JointState"
IMAGE_ENCODINGS = ("mono8", "8UC1")

_SEPARATOR = "=" * 80 + "\n"

_TIME_MSG = """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.
# e.g.
# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}
# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}
uint32 nanosec
"""

_HEADER_MSG = """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
"""

_IMAGE_MSG = """\
# This message contains an uncompressed image
# (0, 0) is at top-left corner of image

std_msgs/Header header # Header timestamp should be acquisition time of image
                             # Header frame_id should be optical frame of camera
                             # origin of frame should be optical center of cameara
                             # +x should point to the right in the image
                             # +y should point down in the image
                             # +z should point into to plane of the image
                             # If the frame_id here and the frame_id of the CameraInfo
                             # message associated with the image conflict
                             # the behavior is undefined

uint32 height                # image height, that is, number of rows
uint32 width                 # image width, that is, number of columns

# The legal values for encoding are in file include/sensor_msgs/image_encodings.hpp
# If you want to standardize a new string format, join
# ros-users@lists.ros.org and send an email proposing a new encoding.

string encoding       # Encoding of pixels -- channel meaning, ordering, size
                      # taken from the list of strings in include/sensor_msgs/image_encodings.hpp

uint8 is_bigendian    # is this data bigendian?
uint32 step           # Full row length in bytes
uint8[] data          # actual matrix data, size is (step * rows)
"""

_JOINT_STATE_MSG = """\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.

std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort
"""


def _concatenated(main: str) -> str:
    return (
        main
        + _SEPARATOR
        + "MSG: std_msgs/Header\n"
        + _HEADER_MSG
        + _SEPARATOR
        + "MSG: builtin_interfaces/Time\n"
        + _TIME_MSG
    )


#: Message definition of ``sensor_msgs/msg/Image`` as ``ros2 bag record`` stores it.
IMAGE_DEFINITION = _concatenated(_IMAGE_MSG)
#: Message definition of ``sensor_msgs/msg/JointState`` as ``ros2 bag record`` stores it.
JOINT_STATE_DEFINITION = _concatenated(_JOINT_STATE_MSG)
_DEFINITIONS = {IMAGE_SCHEMA: IMAGE_DEFINITION, JOINT_STATE_SCHEMA: JOINT_STATE_DEFINITION}

# Margin by which a frame may lie outside the span of its joint states and still be
# given the nearest angle.
_MARGIN_NS = 5_000_000
# How far behind the newest stamp seen so far a message may still arrive in file order.
_LAG_NS = 250_000_000
# How often (in stream time) joint samples no frame can need any more are dropped.
_TRIM_NS = 10_000_000
# How long frames wait for a joint that has never been seen before that is an error.
_MISSING_JOINT_NS = 2_000_000_000

# ----------------------------------------------------------------------------- MCAP

_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER = 0x01
_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
_OP_CHUNK_INDEX = 0x08
_OP_ATTACHMENT = 0x09
_OP_ATTACHMENT_INDEX = 0x0A
_OP_STATISTICS = 0x0B
_OP_METADATA = 0x0C
_OP_METADATA_INDEX = 0x0D
_OP_DATA_END = 0x0F
_FOOTER_SIZE = 9 + 20  # opcode, length, summary_start, summary_offset_start, crc

_REC = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_WARNED: set[tuple[str, int, int]] = set()
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len
_MSG_HEAD = struct.Struct("<HIQQ")
_SALVAGE_LIMIT = 1 << 28  # largest damaged chunk tail we try to salvage, bytes
_MAX_RECORD_BYTES = 1 << 30       # the most a record may hold, or a chunk declare uncompressed
_ONE_SHOT_BYTES = 1 << 26         # chunks up to this size are decompressed in one call, bigger ones in pieces
_PIECE_BYTES = 1 << 24            # the pieces of a big or cut chunk's decompression
_MAX_ATTACHMENT_BYTES = 1 << 26   # larger attachments are not loaded
_MAX_SUMMARY_BYTES = 1 << 28      # a larger summary section is not used
_MAX_FRAMES_HELD = 100_000        # frames steps() may hold waiting for joint states
_MAX_SPAN_NS = 7 * 86_400 * 10**9  # time_span_ns() gives up on summaries spanning more (a week)
_PROBES_BACK = 32                 # chunks frames() looks at before a window's first one, to place every camera

# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Truncation:
    """What was lost at the end of a damaged recording.

    Attributes
    ----------
    valid_bytes : int
        Bytes from the start of the file that hold complete records.
    lost_bytes : int
        Bytes after those that could not be read as records (complete messages in a
        cut chunk are still given back).
    """

    valid_bytes: int
    lost_bytes: int

    def __str__(self) -> str:
        return (
            f"truncated after byte {self.valid_bytes}: "
            f"{self.lost_bytes} bytes at the end could not be read"
        )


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


@dataclass
class Frame:
    """One camera frame.

    Attributes
    ----------
    camera : str
        Camera id.
    topic : str
        Image topic.
    stamp_ns : int
        Header stamp (mid-exposure time).
    image : ndarray of uint8, shape (height, width), or None
        Read-only view of the pixels (rows cropped from ``step`` to ``width``);
        None for frames of :meth:`Recording.assemble_steps` made from events
        with a hook.
    pan_rad, tilt_rad : float
        Stage angles at the stamp, filled by :meth:`Recording.steps`; NaN otherwise.
    data : any
        What the hook of :meth:`Recording.step_events` made of the image, if any.
    """

    camera: str
    topic: str
    stamp_ns: int
    image: np.ndarray = field(repr=False)
    pan_rad: float = math.nan
    tilt_rad: float = math.nan
    data: Any = field(default=None, repr=False)


@dataclass
class TimeStep:
    """The frames of several cameras that belong to one instant.

    Attributes
    ----------
    stamp_ns : int
        Median of the frames' stamps.
    frames : dict of str to Frame
        Camera id to frame; cameras without a frame at this instant are absent.
    index : int
        0, 1, 2, ... in order of the time steps.
    """

    stamp_ns: int
    frames: dict[str, Frame]
    index: int


# ----------------------------------------------------------------------------- CDR out


class _CdrOut:
    """Builds a CDR buffer (XCDR1, alignment relative to after the 4-byte header)."""

    __slots__ = ("buf", "e")

    def __init__(self, big_endian: bool = False):
        self.buf = bytearray(b"\x00\x00\x00\x00" if big_endian else b"\x00\x01\x00\x00")
        self.e = ">" if big_endian else "<"

    def align(self, n: int) -> None:
        pad = (-(len(self.buf) - 4)) % n
        if pad:
            self.buf += b"\x00" * pad

    def pack(self, fmt: str, *values: Any, alignment: int = 4) -> None:
        self.align(alignment)
        self.buf += struct.pack(self.e + fmt, *values)

    def string(self, value: str | bytes) -> None:
        data = (value.encode() if isinstance(value, str) else bytes(value)) + b"\x00"
        self.pack("I", len(data))
        self.buf += data

    def header(self, stamp_ns: int, frame_id: str) -> None:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        if not -(2**31) <= sec < 2**31:
            raise RecordingError(
                f"Expected a stamp within the int32 seconds range of ROS time, got {stamp_ns} ns."
            )
        self.pack("iI", sec, nanosec)
        self.string(frame_id)

    def float64_sequence(self, values: Any) -> None:
        array = np.asarray(values, dtype=np.float64).reshape(-1)
        self.pack("I", array.size)
        if array.size:
            self.align(8)
            self.buf += array.astype(self.e + "f8").tobytes()


def encode_image(
    stamp_ns: int,
    image: np.ndarray | None = None,
    *,
    height: int | None = None,
    width: int | None = None,
    encoding: str = "mono8",
    step: int | None = None,
    data: bytes | None = None,
    frame_id: str = "",
    is_bigendian: int = 0,
    big_endian: bool = False,
) -> bytes:
    """Serialise a ``sensor_msgs/msg/Image`` as CDR.

    Nothing is checked, so invalid messages can be written on purpose.

    Parameters
    ----------
    stamp_ns : int
        Header stamp.
    image : ndarray of uint8, shape (height, width), optional
        Pixels. Rows are padded with zeros to ``step`` bytes.
    height, width : int, optional
        Override the image shape written in the message.
    encoding : str
        The ``encoding`` field.
    step : int, optional
        Row length in bytes; default ``width``.
    data : bytes, optional
        Written as the ``data`` field instead of the pixels of ``image``.
    frame_id : str
        Header frame id.
    is_bigendian : int
        The ``is_bigendian`` field.
    big_endian : bool
        Use big-endian CDR encapsulation.

    Returns
    -------
    bytes
        The CDR message, encapsulation header included.
    """
    if image is not None:
        image = np.atleast_2d(np.asarray(image))
        h, w = image.shape[:2]
    else:
        h = w = 0
    height = h if height is None else int(height)
    width = w if width is None else int(width)
    step = width if step is None else int(step)
    if data is None:
        if image is None:
            data = b""
        else:
            pixels = np.ascontiguousarray(image, dtype=np.uint8).reshape(h, -1)
            if step == pixels.shape[1]:
                data = pixels.tobytes()
            else:
                rows = np.zeros((h, max(step, 0)), dtype=np.uint8)
                n = min(step, pixels.shape[1])
                rows[:, :n] = pixels[:, :n]
                data = rows.tobytes()
    out = _CdrOut(big_endian)
    out.header(stamp_ns, frame_id)
    out.pack("II", height, width)
    out.string(encoding)
    out.pack("B", is_bigendian, alignment=1)
    out.pack("II", step, len(data))
    return bytes(out.buf) + bytes(data)


def encode_joint_state(
    stamp_ns: int,
    names: Sequence[str],
    position: Any,
    velocity: Any = (),
    effort: Any = (),
    *,
    frame_id: str = "",
    big_endian: bool = False,
) -> bytes:
    """Serialise a ``sensor_msgs/msg/JointState`` as CDR.

    Nothing is checked, so invalid messages can be written on purpose.

    Parameters
    ----------
    stamp_ns : int
        Header stamp.
    names : sequence of str, shape (n,)
        Joint names.
    position, velocity, effort : array_like of float
        The three arrays; ``velocity`` and ``effort`` may be empty.
    frame_id : str
        Header frame id.
    big_endian : bool
        Use big-endian CDR encapsulation.

    Returns
    -------
    bytes
        The CDR message, encapsulation header included.
    """
    out = _CdrOut(big_endian)
    out.header(stamp_ns, frame_id)
    out.pack("I", len(names))
    for name in names:
        out.string(name)
    out.float64_sequence(position)
    out.float64_sequence(velocity)
    out.float64_sequence(effort)
    return bytes(out.buf)


# ----------------------------------------------------------------------------- writer


class RecordingWriter:
    """Write a recording as ``ros2 bag record -s mcap`` would.

    The file is written beside ``path`` under a temporary name and renamed to
    ``path`` by :meth:`close`; leaving the ``with`` block by an exception removes
    it, so the output appears whole or not at all.

    Parameters
    ----------
    path : str or Path
        Output ``.mcap`` file.
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    chunk_size : int
        Chunk size in bytes (uncompressed) before a chunk is closed.
    use_chunking : bool
        Group messages in chunks; if False they go straight into the data section.
    index : bool
        Write the summary section (schemas, channels, statistics and indexes). If
        False the file has no summary at all.

    Examples
    --------
    >>> with RecordingWriter("session.mcap") as writer:  # doctest: +SKIP
    ...     writer.write_image("/cam1/image_raw", 0, np.zeros((528, 512), np.uint8))
    ...     writer.write_joint_state("/stage/joint_states", 0, ["cam1_pan"], [0.1])
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        use_chunking: bool = True,
        index: bool = True,
    ):
        from mcap.writer import CompressionType, IndexType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in kinds:
            raise RecordingError(
                f"Expected compression 'zstd', 'lz4' or 'none' for {path}, got {compression!r}."
            )
        self.path = Path(path)
        fd, self._tmp = temporary_beside(self.path)
        self._file = os.fdopen(fd, "wb")
        options: dict[str, Any] = {}
        if not index:
            options = dict(
                index_types=IndexType.NONE,
                repeat_channels=False,
                repeat_schemas=False,
                use_statistics=False,
                use_summary_offsets=False,
            )
        self._writer = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=kinds[compression],
            use_chunking=use_chunking,
            **options,
        )
        self._writer.start(profile="ros2", library="mocaptools")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[int, int] = {}
        self._open = True

    # -- context manager
    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> None:
        """Finish the file and move it to ``path``."""
        if not self._open:
            return
        self._open = False
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self._tmp, self.path)
        except BaseException:
            self._file.close()
            self._tmp.unlink(missing_ok=True)
            raise

    def abort(self) -> None:
        """Drop the file being written; ``path`` is left untouched."""
        if not self._open:
            return
        self._open = False
        self._file.close()
        self._tmp.unlink(missing_ok=True)

    # -- low level
    def _channel(self, topic: str, schema_name: str, message_encoding: str) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != schema_name:
                raise RecordingError(
                    f"{self.path}: topic {topic!r} was opened with schema {known[1]!r}, "
                    f"got a message of {schema_name!r}."
                )
            return known[0]
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            definition = _DEFINITIONS.get(schema_name, "")
            schema_id = self._writer.register_schema(
                schema_name, "ros2msg", definition.encode()
            )
            self._schemas[schema_name] = schema_id
        channel_id = self._writer.register_channel(topic, message_encoding, schema_id)
        self._channels[topic] = (channel_id, schema_name)
        self._sequence[channel_id] = 0
        return channel_id

    def write_message(
        self,
        topic: str,
        schema_name: str,
        data: bytes,
        log_time_ns: int,
        *,
        message_encoding: str = "cdr",
    ) -> None:
        """Write an already serialised message (valid or not).

        Parameters
        ----------
        topic : str
            Topic; its channel is created on first use.
        schema_name : str
            Schema of the topic; Image and JointState get their real definitions,
            other names an empty one.
        data : bytes
            Serialised message.
        log_time_ns : int
            MCAP log and publish time.
        message_encoding : str
            Channel message encoding.
        """
        if not self._open:
            raise RecordingError(f"{self.path}: the writer is closed.")
        channel_id = self._channel(topic, schema_name, message_encoding)
        sequence = self._sequence[channel_id]
        self._sequence[channel_id] = sequence + 1
        self._writer.add_message(
            channel_id, int(log_time_ns), data, int(log_time_ns), sequence
        )

    # -- messages
    def write_image(
        self,
        topic: str,
        stamp_ns: int,
        image: np.ndarray,
        *,
        frame_id: str = "",
        encoding: str = "mono8",
        step: int | None = None,
        data: bytes | None = None,
        log_time_ns: int | None = None,
    ) -> None:
        """Write one frame as ``sensor_msgs/msg/Image``.

        Parameters
        ----------
        topic : str
            Image topic, e.g. ``/cam1/image_raw``.
        stamp_ns : int
            Header stamp (mid-exposure time).
        image : ndarray of uint8, shape (height, width)
            Pixels.
        frame_id : str
            Header frame id.
        encoding : str
            Encoding field (not checked).
        step : int, optional
            Row length in bytes, default ``width``; rows are zero padded.
        data : bytes, optional
            Raw ``data`` field instead of the pixels (may be invalid on purpose).
        log_time_ns : int, optional
            MCAP log time; default ``stamp_ns``.
        """
        image = np.asarray(image)
        if image.ndim != 2 or image.dtype != np.uint8:
            raise RecordingError(
                f"{self.path}: topic {topic!r}: expected an image of shape (height, width) "
                f"and dtype uint8, got shape {image.shape} and dtype {image.dtype}."
            )
        message = encode_image(
            stamp_ns, image, encoding=encoding, step=step, data=data, frame_id=frame_id
        )
        self.write_message(
            topic, IMAGE_SCHEMA, message, stamp_ns if log_time_ns is None else log_time_ns
        )

    def write_joint_state(
        self,
        topic: str,
        stamp_ns: int,
        names: Sequence[str],
        position: Any,
        velocity: Any = (),
        effort: Any = (),
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """Write one ``sensor_msgs/msg/JointState``.

        Parameters
        ----------
        topic : str
            Topic, ending in ``joint_states`` (measured) or ``joint_commands``.
        stamp_ns : int
            Header stamp (measurement or command time).
        names : sequence of str, shape (n,)
            Joint names.
        position : array_like of float, shape (n,)
            Positions.
        velocity, effort : array_like of float, shape (n,) or (0,)
            Optional.
        log_time_ns : int, optional
            MCAP log time; default ``stamp_ns``.
        """
        message = encode_joint_state(stamp_ns, list(names), position, velocity, effort)
        self.write_message(
            topic,
            JOINT_STATE_SCHEMA,
            message,
            stamp_ns if log_time_ns is None else log_time_ns,
        )

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """Add an attachment (e.g. ``rig.json``, ``control_points.csv``)."""
        if not self._open:
            raise RecordingError(f"{self.path}: the writer is closed.")
        self._writer.add_attachment(0, 0, name, media_type, bytes(data))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (e.g. ``session`` with ``kind``)."""
        if not self._open:
            raise RecordingError(f"{self.path}: the writer is closed.")
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})


# ----------------------------------------------------------------------------- CDR in


def _cdr_start(buf, s: int, e: int, where: str) -> str:
    if e - s < 4:
        raise RecordingError(f"{where}: expected a CDR message of at least 4 bytes, got {e - s}.")
    kind = buf[s + 1]
    if buf[s] != 0 or kind > 1:
        raise RecordingError(
            f"{where}: expected CDR encapsulation 0x0000 or 0x0001 (plain big- or "
            f"little-endian CDR), got 0x{buf[s]:02x}{kind:02x}."
        )
    return "<" if kind == 1 else ">"


def _cdr_string(buf, p: int, e: int, o: int, end: str, where: str, what: str) -> tuple[str, int]:
    p = o + ((p - o + 3) & ~3)
    if p + 4 > e:
        raise RecordingError(f"{where}: message ends inside {what}.")
    (n,) = struct.unpack_from(end + "I", buf, p)
    p += 4
    if p + n > e:
        raise RecordingError(
            f"{where}: {what} of {n} bytes runs past the end of the message ({e - p} left)."
        )
    raw = bytes(buf[p : p + n])
    if raw.endswith(b"\x00"):
        raw = raw[:-1]
    try:
        return raw.decode(), p + n
    except UnicodeDecodeError:
        raise RecordingError(f"{where}: {what} is not UTF-8: {raw[:40]!r}.") from None


def _cdr_stamp(buf, s: int, e: int, where: str) -> int:
    end = _cdr_start(buf, s, e, where)
    if s + 12 > e:
        raise RecordingError(f"{where}: message ends inside the header stamp.")
    sec, nanosec = struct.unpack_from(end + "iI", buf, s + 4)
    return sec * 1_000_000_000 + nanosec


def _decode_image(buf, s: int, e: int, where: str) -> tuple[int, np.ndarray]:
    end = _cdr_start(buf, s, e, where)
    o = s + 4
    if o + 8 > e:
        raise RecordingError(f"{where}: message ends inside the header stamp.")
    sec, nanosec = struct.unpack_from(end + "iI", buf, o)
    _, p = _cdr_string(buf, o + 8, e, o, end, where, "header.frame_id")
    p = o + ((p - o + 3) & ~3)
    if p + 8 > e:
        raise RecordingError(f"{where}: message ends before height and width.")
    height, width = struct.unpack_from(end + "II", buf, p)
    encoding, p = _cdr_string(buf, p + 8, e, o, end, where, "encoding")
    p += 1  # is_bigendian
    p = o + ((p - o + 3) & ~3)
    if p + 8 > e:
        raise RecordingError(f"{where}: message ends before step and data.")
    step, size = struct.unpack_from(end + "II", buf, p)
    p += 8
    if encoding not in IMAGE_ENCODINGS:
        raise RecordingError(
            f"{where}: expected image encoding 'mono8' or '8UC1', got {encoding!r}."
        )
    if width <= 0 or height <= 0:
        raise RecordingError(
            f"{where}: expected a positive image width and height, got {width} x {height}."
        )
    if step < width:
        raise RecordingError(f"{where}: expected step >= width ({width}), got step {step}.")
    if size != step * height:
        raise RecordingError(
            f"{where}: expected {step * height} bytes of image data "
            f"(step {step} x height {height}), got {size}."
        )
    if p + size > e:
        raise RecordingError(
            f"{where}: image data of {size} bytes runs past the end of the message "
            f"({e - p} left)."
        )
    image = np.frombuffer(buf, dtype=np.uint8, count=size, offset=p).reshape(height, step)
    if step != width:
        image = image[:, :width]
    return sec * 1_000_000_000 + nanosec, image


# the joint names of the last joint state decoded, by count, alignment and byte order:
# the same in every message of a topic, so decoded once
_NAMES_SEEN: dict[tuple, tuple[bytes, list[str]]] = {}


def _decode_joint_state(buf, s: int, e: int, where: str) -> tuple[int, list[str], tuple]:
    end = _cdr_start(buf, s, e, where)
    o = s + 4
    if o + 8 > e:
        raise RecordingError(f"{where}: message ends inside the header stamp.")
    sec, nanosec = struct.unpack_from(end + "iI", buf, o)
    _, p = _cdr_string(buf, o + 8, e, o, end, where, "header.frame_id")
    p = o + ((p - o + 3) & ~3)
    if p + 4 > e:
        raise RecordingError(f"{where}: message ends before the joint names.")
    (n,) = struct.unpack_from(end + "I", buf, p)
    p += 4
    if n > (e - p) // 4:
        raise RecordingError(
            f"{where}: {n} joint names cannot fit in the {e - p} bytes left of the message."
        )
    key = (n, (p - o) % 8, end)
    known = _NAMES_SEEN.get(key)
    if known is not None and p + len(known[0]) <= e and buf[p:p + len(known[0])] == known[0]:
        names, p = known[1], p + len(known[0])      # the names of the message before, byte for byte
    else:
        start = p
        names = []
        for _ in range(n):
            name, p = _cdr_string(buf, p, e, o, end, where, "a joint name")
            names.append(name)
        if len(_NAMES_SEEN) >= 64:
            _NAMES_SEEN.clear()
        _NAMES_SEEN[key] = (bytes(buf[start:p]), names)
    p = o + ((p - o + 3) & ~3)
    if p + 4 > e:
        raise RecordingError(f"{where}: message ends before the joint positions.")
    (m,) = struct.unpack_from(end + "I", buf, p)
    p += 4
    if m:
        p = o + ((p - o + 7) & ~7)
    if p + 8 * m > e:
        raise RecordingError(
            f"{where}: {m} joint positions run past the end of the message ({e - p} bytes left)."
        )
    if m != n:
        raise RecordingError(
            f"{where}: expected as many positions as joint names ({n}), got {m}."
        )
    position = struct.unpack_from(f"{end}{m}d", buf, p)
    return sec * 1_000_000_000 + nanosec, names, position


# ----------------------------------------------------------------------------- reading


@dataclass
class _Channel:
    id: int
    topic: str
    schema_name: str
    message_encoding: str
    kind: str | None  # "image", "state", "command" or None

    @property
    def camera(self) -> str:
        return _camera_id(self.topic)


def _camera_id(topic: str) -> str:
    parts = [p for p in topic.split("/") if p]
    return parts[0] if parts else topic


def _topic_kind(topic: str) -> str | None:
    if topic.endswith("image_raw"):
        return "image"
    if topic.endswith("joint_states"):
        return "state"
    if topic.endswith("joint_command") or topic.endswith("joint_commands"):
        return "command"
    return None


class _Cursor:
    """Bounds-checked reads of MCAP record fields from a buffer."""

    __slots__ = ("buf", "p", "e", "what")

    def __init__(self, buf, p: int, e: int, what: str):
        self.buf, self.p, self.e, self.what = buf, p, e, what

    def take(self, n: int):
        if n < 0 or self.p + n > self.e:
            raise ValueError(f"{self.what} ends early")
        start = self.p
        self.p += n
        return start

    def u16(self) -> int:
        return _U16.unpack_from(self.buf, self.take(2))[0]

    def u32(self) -> int:
        return _U32.unpack_from(self.buf, self.take(4))[0]

    def u64(self) -> int:
        return _U64.unpack_from(self.buf, self.take(8))[0]

    def raw(self, n: int) -> bytes:
        start = self.take(n)
        return bytes(self.buf[start : start + n])

    def string(self) -> str:
        return self.raw(self.u32()).decode("utf-8", "replace")

    def string_map(self) -> dict[str, str]:
        n = self.u32()
        end = self.p + n
        if end > self.e:
            raise ValueError(f"{self.what} ends early")
        out = {}
        while self.p < end:
            key = self.string()
            out[key] = self.string()
        return out


def _parse_schema(buf, s: int, e: int) -> tuple[int, str, str]:
    c = _Cursor(buf, s, e, "schema record")
    sid = c.u16()
    name = c.string()
    encoding = c.string()
    return sid, name, encoding


def _parse_channel(buf, s: int, e: int) -> tuple[int, int, str, str]:
    c = _Cursor(buf, s, e, "channel record")
    cid = c.u16()
    sid = c.u16()
    topic = c.string()
    encoding = c.string()
    return cid, sid, topic, encoding


@dataclass
class _Summary:
    schemas: dict[int, tuple[str, str]] = field(default_factory=dict)
    channels: dict[int, tuple[int, str, str]] = field(default_factory=dict)  # id -> sid, topic, enc
    attachment_index: list[tuple[int, int, str]] = field(default_factory=list)
    metadata_index: list[tuple[int, int, str]] = field(default_factory=list)
    stats: tuple[int, int, int] | None = None  # channel, attachment, metadata counts
    log_span: tuple[int, int] | None = None    # first and last message log time
    chunks: list[tuple[int, int]] = field(default_factory=list)  # chunk index: offset, uncompressed size

    @property
    def channels_complete(self) -> bool:
        if self.stats is not None:
            return self.stats[0] == len(self.channels)
        return bool(self.channels)

    @property
    def attachments_complete(self) -> bool:
        if self.stats is not None:
            return self.stats[1] == len(self.attachment_index)
        return bool(self.attachment_index)

    @property
    def metadata_complete(self) -> bool:
        if self.stats is not None:
            return self.stats[2] == len(self.metadata_index)
        return bool(self.metadata_index)


_PARTIAL = "partial"
_TOO_BIG = "too big"


class Recording:
    """A recorded session, read as a stream (FORMAT.md section 1).

    Parameters
    ----------
    path : str or Path
        A ``.mcap`` file, or a rosbag2 folder (``metadata.yaml`` beside exactly one
        ``.mcap`` file).

    Attributes
    ----------
    path : Path
        The ``.mcap`` file actually read.
    truncation : Truncation or None
        Set once a read reached a damaged end (no footer, a record cut short or
        corrupt at the end); None while the file has read whole.

    Raises
    ------
    RecordingError
        If the path is missing, is not MCAP, or is a folder that is not a rosbag2
        folder with one ``.mcap`` file.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = self._resolve(Path(path))
        self.truncation: Truncation | None = None
        try:
            stat = self.path.stat()
            if not S_ISREG(stat.st_mode):
                raise RecordingError(f"{self.path}: expected an MCAP recording, got something that is not "
                                     f"a regular file.")
            self._size = stat.st_size
            with open(self.path, "rb") as f:
                magic = f.read(len(_MAGIC))
                tail = b""
                if self._size >= 2 * len(_MAGIC) + _FOOTER_SIZE:
                    f.seek(self._size - _FOOTER_SIZE - len(_MAGIC))
                    tail = f.read(_FOOTER_SIZE + len(_MAGIC))
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot read the recording: {exc.strerror or exc}.") from None
        # whole: the file ends in a footer and the closing magic; damage inside it is an error
        self._whole = (len(tail) == _FOOTER_SIZE + len(_MAGIC) and tail.endswith(_MAGIC)
                       and _REC.unpack_from(tail) == (_OP_FOOTER, 20))
        if not magic:
            raise RecordingError(f"{self.path}: expected an MCAP recording, got an empty file.")
        if magic != _MAGIC:
            raise RecordingError(
                f"{self.path}: expected an MCAP recording starting with {_MAGIC!r}, "
                f"got {magic!r}."
            )
        self._summary_cache: _Summary | None | bool = False
        self._offsets_cache: tuple[int, int] | None | bool = False
        self._cameras: dict[str, str] | None = None
        self._attachments: dict[str, bytes] | None = None
        self._metadata: dict[str, dict[str, str]] | None = None
        self._warned = False
        self._steps_stats: dict[str, int] = {}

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

    # ------------------------------------------------------------------ damage

    def _damaged(self, pos: int, reason: str) -> None:
        if self.truncation is None:
            self.truncation = Truncation(valid_bytes=pos, lost_bytes=self._size - pos)
        if not self._warned:
            self._warned = True
            key = (str(self.path), self._size, pos)
            if key not in _WARNED:          # one warning per damaged file, however often it is opened
                _WARNED.add(key)
                logger.warning("%s: %s (%s)", self.path, self.truncation, reason)

    # ------------------------------------------------------------------ summary

    def _summary(self) -> _Summary | None:
        if self._summary_cache is False:
            try:
                self._summary_cache = self._read_summary()
            except (ValueError, struct.error, OSError) as exc:
                logger.debug("%s: summary section not used: %s", self.path, exc)
                self._summary_cache = None
        return self._summary_cache  # type: ignore[return-value]

    def _read_summary(self) -> _Summary | None:
        size = self._size
        if size < 8 + _FOOTER_SIZE + 8:
            return None
        with open(self.path, "rb") as f:
            f.seek(size - _FOOTER_SIZE - 8)
            tail = f.read(_FOOTER_SIZE + 8)
            if tail[-8:] != _MAGIC:
                return None
            op, length, start, _offsets, crc = struct.unpack_from("<BQQQI", tail)
            if op != _OP_FOOTER or length != 20 or start == 0:
                return None
            footer_pos = size - _FOOTER_SIZE - 8
            if not 8 < start <= footer_pos or footer_pos - start > _MAX_SUMMARY_BYTES:
                return None
            f.seek(start)
            data = f.read(footer_pos - start)
        if crc:
            check = _crc32(data)
            check = _crc32(tail[:25], check)
            if check != crc:
                raise ValueError("summary CRC mismatch")
        summary = _Summary()
        p, n = 0, len(data)
        while p < n:
            op, length = _REC.unpack_from(data, p)
            s, e = p + 9, p + 9 + length
            if e > n:
                raise ValueError("summary record runs past the footer")
            if op == _OP_SCHEMA:
                sid, name, enc = _parse_schema(data, s, e)
                summary.schemas[sid] = (name, enc)
            elif op == _OP_CHANNEL:
                cid, sid, topic, enc = _parse_channel(data, s, e)
                summary.channels[cid] = (sid, topic, enc)
            elif op == _OP_ATTACHMENT_INDEX:
                c = _Cursor(data, s, e, "attachment index")
                offset, rec_len = c.u64(), c.u64()
                c.u64(), c.u64(), c.u64()
                summary.attachment_index.append((offset, rec_len, c.string()))
            elif op == _OP_METADATA_INDEX:
                c = _Cursor(data, s, e, "metadata index")
                offset, rec_len = c.u64(), c.u64()
                summary.metadata_index.append((offset, rec_len, c.string()))
            elif op == _OP_CHUNK_INDEX:
                # start and end time, offset, length, message index offsets, their length,
                # compression, compressed and uncompressed size
                q = s + 36 + _U32.unpack_from(data, s + 32)[0] + 8
                q += 4 + _U32.unpack_from(data, q)[0] + 8
                if q + 8 > e:
                    raise ValueError("chunk index record ends early")
                summary.chunks.append((_U64.unpack_from(data, s + 16)[0], _U64.unpack_from(data, q)[0]))
            elif op == _OP_STATISTICS:
                c = _Cursor(data, s, e, "statistics")
                c.u64()
                c.u16()
                summary.stats = (c.u32(), c.u32(), c.u32())
                c.u32()
                summary.log_span = (c.u64(), c.u64())
            p = e
        return summary

    def _known_channels(self) -> dict[int, _Channel] | None:
        """Channels from a complete summary, or None when the file must be scanned."""
        summary = self._summary()
        if summary is None or not summary.channels_complete:
            return None
        out = {}
        for cid, (sid, topic, enc) in summary.channels.items():
            name = summary.schemas.get(sid, ("", ""))[0]
            out[cid] = _Channel(cid, topic, name, enc, _topic_kind(topic))
        return out

    # ------------------------------------------------------------------ records

    def _records(self, f, wanted: frozenset[int], span: tuple[int, int | None] | None = None,
                 scratch: "_Scratch | None" = None) -> Iterator[tuple[int, int, Any, Any]]:
        """Top-level records of the data section, or of its byte range ``span``
        (from :meth:`spans`: it starts and ends on records). With ``scratch``,
        chunk bodies are read into its buffer, which the next chunk overwrites.

        Yields ``(opcode, position, body, last)``: ``body`` is None for records not
        in ``wanted``. ``last`` is ``_PARTIAL`` for a chunk cut short by the end of
        the file (``body`` then holds what is left of it); otherwise a function
        telling whether the record is the last one of a damaged file (only message
        indexes, then the end of the file or damage, follow it).
        """
        size = self._size
        pos, stop = span if span is not None else (len(_MAGIC), None)
        f.seek(pos)
        head = f.read(9)
        while True:
            if stop is not None and pos >= stop:
                if pos > stop:
                    raise RecordingError(f"{self.path}: the summary's chunk index points inside a record "
                                         f"(byte {stop}).")
                return
            if len(head) < 9:
                reason = "no footer" if not head else "a record header is cut short"
                if self._whole:
                    raise RecordingError(f"{self.path}: the records end at byte {pos} without reaching "
                                         f"the footer: {reason}.")
                self._damaged(pos, reason)
                return
            op, length = _REC.unpack(head)
            end = pos + 9 + length
            if op == 0 or end > size:
                reason = ("invalid record opcode 0" if op == 0 else
                          f"a record of {length} bytes runs past the end of the file")
                if self._whole:
                    raise RecordingError(f"{self.path}: record at byte {pos} is corrupt: {reason} "
                                         f"({size} bytes).")
                if op == _OP_CHUNK and op in wanted and size - pos - 9 <= _SALVAGE_LIMIT:
                    yield op, pos, f.read(size - pos - 9), _PARTIAL
                self._damaged(pos, reason)
                return
            if op == _OP_FOOTER or op == _OP_DATA_END:
                return
            if op in wanted:
                if op == _OP_ATTACHMENT and length > _MAX_ATTACHMENT_BYTES:
                    body, too_big = f.read(1 << 16), True   # enough for its name
                    f.seek(end)
                elif length > _MAX_RECORD_BYTES:
                    raise RecordingError(
                        f"{self.path}: record at byte {pos} declares {length} bytes, more than the "
                        f"{_MAX_RECORD_BYTES >> 30} GiB a record may hold."
                    )
                else:
                    body, too_big = (f.read(length) if scratch is None or op != _OP_CHUNK
                                     else scratch.read(f, "body", length)), False
            else:
                f.seek(end)
                body, too_big = None, False
            head = f.read(9)
            yield op, pos, body, (_TOO_BIG if too_big else self._last_check(f, end, head))
            pos = end

    def _last_check(self, f, end: int, head: bytes) -> Callable[[], bool]:
        """A function telling whether nothing but message indexes and damage follow ``end``."""

        def last() -> bool:
            pos, nxt = end, head
            saved = f.tell()
            try:
                while True:
                    if len(nxt) < 9:
                        return True
                    op, length = _REC.unpack(nxt)
                    if op == 0 or pos + 9 + length > self._size:
                        return True
                    if op != _OP_MESSAGE_INDEX:
                        return False
                    pos += 9 + length
                    f.seek(pos)
                    nxt = f.read(9)
            finally:
                f.seek(saved)

        return last

    def _chunk_records(self, body, pos: int, last, scratch: "_Scratch | None" = None) -> tuple[Any, bool]:
        """Decompressed records of one chunk, and whether they are complete (into
        ``scratch``'s buffer, where given, which the next chunk overwrites).

        A corrupt chunk at the end of the file counts as damage; elsewhere it raises.
        """
        partial = last is _PARTIAL
        try:
            start, end, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
            p = _CHUNK_HEAD.size
            compression = bytes(body[p : p + clen]).decode("utf-8", "replace")
            p += clen
            (rlen,) = _U64.unpack_from(body, p)
            p += 8
        except struct.error:
            if partial or (not self._whole and last()):
                self._damaged(pos, "a chunk header is cut short")
                return b"", False
            raise RecordingError(f"{self.path}: chunk at byte {pos} has a malformed header.") from None
        view = memoryview(body)[p : p + rlen]
        if compression not in ("", "zstd", "lz4"):
            if partial or (not self._whole and last()):
                self._damaged(pos, f"the last chunk has unknown compression {compression!r}")
                return b"", False
            raise RecordingError(
                f"{self.path}: chunk at byte {pos}: expected compression 'zstd', 'lz4' or "
                f"none, got {compression!r}."
            )
        if partial:
            data = _salvage(view, compression, usize)
            self._damaged(pos, "the last chunk is cut short")
            return data, False
        if len(view) != rlen:
            data, reason = b"", "chunk records run past the chunk"
        else:
            data, reason = _decompress(view, compression, usize, scratch)
            if not reason and crc:
                check = _crc32(data)
                if check != crc:
                    reason = f"CRC mismatch (the chunk declares {crc:#010x}, its records give {check:#010x})"
        if reason:
            if not self._whole and last():
                self._damaged(pos, f"the last chunk is corrupt: {reason}")
                return b"", False
            raise RecordingError(f"{self.path}: chunk at byte {pos} is corrupt: {reason}.")
        return data, True

    def _log_offsets(self) -> tuple[int, int] | None:
        """The range of (log_time - header stamp) over the first messages, or None.

        The log time is another clock (the receive time), which may run at
        another rate than the stamps or out of order: it is only used for the
        estimate of :meth:`time_span_ns`, never to select or synchronise.
        """
        if self._offsets_cache is False:
            offsets = []
            kinds = ("image", "state", "command")
            for channel, buf, s, e in self._messages(lambda ch: ch.kind in kinds):
                try:
                    stamp = _cdr_stamp(buf, s, e, "")
                except RecordingError:
                    continue
                offsets.append(_U64.unpack_from(buf, s - 22 + 6)[0] - stamp)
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
        summary = self._summary()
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
        summary = self._summary()
        if not self._whole or summary is None or not summary.chunks or self._known_channels() is None:
            return None
        chunks = sorted(summary.chunks)
        cuts, total = [], 0
        for (offset, _), (_, usize) in zip(chunks[1:], chunks[:-1]):
            total += usize
            if total >= size:
                cuts.append(offset)
                total = 0
        with open(self.path, "rb") as f:
            for offset in cuts:
                f.seek(offset)
                head = f.read(9)
                if not len(_MAGIC) < offset < self._size or len(head) < 9 or head[0] != _OP_CHUNK:
                    logger.debug("%s: chunk index not used: no chunk at byte %d", self.path, offset)
                    return None
        edges = [len(_MAGIC)] + cuts + [None]
        return list(zip(edges[:-1], edges[1:]))

    def _window_span(self, channel_ids: frozenset[int], start_ns: int) -> tuple[int, None] | None:
        """The data section from a chunk before which no message of ``channel_ids``
        is stamped at or after ``start_ns`` (a span for :meth:`_messages`), or None
        where the file must be read from its start.

        Sound wherever stamps never go backwards within a channel (where they do
        the reader raises): a message of a channel stamped before ``start_ns``
        means that every message of that channel before it is too. Chunks of the
        summary's chunk index are decompressed, by bisection, to find the first
        one holding a wanted message stamped at or after ``start_ns``, then, for
        every channel, a chunk at or before it holding one of its messages stamped
        before ``start_ns``; reading starts at the earliest of those. Log times
        are not looked at. None too when the file is damaged, its summary lacks
        the channels or the chunk index, or a channel shows no message before
        ``start_ns`` near that chunk.
        """
        summary = self._summary()
        if (not channel_ids or not self._whole or summary is None or not summary.chunks
                or self._known_channels() is None):
            return None
        offsets = sorted({offset for offset, _ in summary.chunks})
        before: dict[int, int] = {}         # channel -> the last chunk probed holding one of its messages stamped before
        probed: set[int] = set()

        def probe(i: int) -> bool | None:
            """Whether chunk ``i`` holds a wanted message stamped at or after ``start_ns``
            (None: the chunk index does not point at a chunk)."""
            probed.add(i)
            pos = offsets[i]
            f.seek(pos)
            head = f.read(9)
            if not len(_MAGIC) < pos < self._size or len(head) < 9 or head[0] != _OP_CHUNK:
                logger.debug("%s: chunk index not used: no chunk at byte %d", self.path, pos)
                return None
            length = _REC.unpack(head)[1]
            if pos + 9 + length > self._size or length > _MAX_RECORD_BYTES:
                logger.debug("%s: chunk index not used: the chunk at byte %d runs past the file", self.path, pos)
                return None
            data, _ = self._chunk_records(scratch.read(f, "body", length), pos, lambda: False, scratch)
            after = False
            p, n = 0, len(data)
            while p + 9 <= n:
                op, rlen = _REC.unpack_from(data, p)
                s = p + 9
                p = s + rlen
                if op != _OP_MESSAGE or p > n or rlen < 22:
                    continue
                cid = _U16.unpack_from(data, s)[0]
                if cid not in channel_ids:
                    continue
                try:
                    stamp = _cdr_stamp(data, s + 22, p, "")
                except RecordingError:
                    continue                # read whole, it raises there if it is wanted
                if stamp < start_ns:
                    before[cid] = max(before.get(cid, -1), i)
                else:
                    after = True
            return after

        scratch = _Scratch.take()
        try:
            with open(self.path, "rb") as f:
                lo, hi = -1, len(offsets)     # a chunk holding no wanted stamp at or after start_ns; one holding one
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    after = probe(mid)
                    if after is None:
                        return None
                    if after:
                        hi = mid
                    else:
                        lo = mid
                i = min(hi, len(offsets) - 1) + 1
                while len(before) < len(channel_ids) and i > 0 and hi - i < _PROBES_BACK:
                    i -= 1
                    if i not in probed and probe(i) is None:
                        return None
        finally:
            scratch.give_back()
        if len(before) < len(channel_ids):
            return None
        first = min(before.values())
        return (offsets[first], None) if first > 0 else None

    def _messages(
        self, select: Callable[[_Channel], bool],
        span: tuple[int, int | None] | None = None, reuse: bool = False,
    ) -> Iterator[tuple[_Channel, Any, int, int]]:
        """Stream the messages of the channels that ``select`` accepts, in file order.

        Yields ``(channel, buffer, start, end)`` with the CDR message in
        ``buffer[start:end]``. Every chunk is read and no message is left out by
        time: which messages a window wants is told by their header stamps, which
        only the messages hold (a chunk's log times say nothing about them). With
        ``span`` (from :meth:`spans` or :meth:`_window_span`), only the records
        from its start to its end (None: the end of the data section) are read. With
        ``reuse``, every chunk is read and decompressed into the same buffers: a
        message's buffer is only good until the next message is asked for.
        """
        scratch = _Scratch.take() if reuse else None
        try:
            yield from self._read_messages(select, span, scratch)
        finally:
            if scratch is not None:
                scratch.give_back()

    def _read_messages(self, select, span, scratch) -> Iterator[tuple[_Channel, Any, int, int]]:
        schemas: dict[int, str] = {}
        channels: dict[int, _Channel] = {}
        chosen: dict[int, _Channel | None] = {}
        summary = self._summary()
        if summary is not None:
            schemas = {sid: name for sid, (name, _) in summary.schemas.items()}
            for cid, (sid, topic, enc) in summary.channels.items():
                channels[cid] = _Channel(cid, topic, schemas.get(sid, ""), enc, _topic_kind(topic))

        def add_channel(buf, s, e, pos):
            try:
                cid, sid, topic, enc = _parse_channel(buf, s, e)
            except (ValueError, struct.error):
                raise RecordingError(f"{self.path}: malformed channel record near byte {pos}.") from None
            channels[cid] = _Channel(cid, topic, schemas.get(sid, ""), enc, _topic_kind(topic))
            chosen.pop(cid, None)

        def add_schema(buf, s, e, pos):
            try:
                sid, name, _ = _parse_schema(buf, s, e)
            except (ValueError, struct.error):
                raise RecordingError(f"{self.path}: malformed schema record near byte {pos}.") from None
            schemas[sid] = name

        def pick(cid):
            channel = channels.get(cid)
            if channel is not None and not select(channel):
                channel = None
            chosen[cid] = channel
            return channel

        wanted = frozenset((_OP_CHUNK, _OP_MESSAGE, _OP_CHANNEL, _OP_SCHEMA))
        unpack_rec = _REC.unpack_from
        unpack_u16 = _U16.unpack_from
        with open(self.path, "rb") as f:
            for op, pos, body, last in self._records(f, wanted, span, scratch):
                if op == _OP_CHUNK:
                    data, whole = self._chunk_records(body, pos, last, scratch)
                    p, n = 0, len(data)
                    while p + 9 <= n:
                        rop, rlen = unpack_rec(data, p)
                        s = p + 9
                        p = s + rlen
                        if p > n:
                            if whole:
                                raise RecordingError(
                                    f"{self.path}: chunk at byte {pos}: a record of {rlen} "
                                    f"bytes runs past the end of the chunk."
                                )
                            break
                        if rop == _OP_MESSAGE:
                            if rlen < 22:
                                raise RecordingError(
                                    f"{self.path}: chunk at byte {pos}: message record of "
                                    f"{rlen} bytes is shorter than its 22-byte header."
                                )
                            cid = unpack_u16(data, s)[0]
                            channel = chosen[cid] if cid in chosen else pick(cid)
                            if channel is not None:
                                yield channel, data, s + 22, p
                        elif rop == _OP_CHANNEL:
                            add_channel(data, s, p, pos)
                        elif rop == _OP_SCHEMA:
                            add_schema(data, s, p, pos)
                    del data
                elif op == _OP_MESSAGE:
                    if len(body) < 22:
                        raise RecordingError(
                            f"{self.path}: message record at byte {pos} of {len(body)} bytes "
                            f"is shorter than its 22-byte header."
                        )
                    cid = unpack_u16(body, 0)[0]
                    channel = chosen[cid] if cid in chosen else pick(cid)
                    if channel is not None:
                        yield channel, body, 22, len(body)
                elif op == _OP_CHANNEL:
                    add_channel(body, 0, len(body), pos)
                elif op == _OP_SCHEMA:
                    add_schema(body, 0, len(body), pos)

    def _check_channel(self, channel: _Channel, schema_name: str) -> None:
        where = f"{self.path}: topic {channel.topic!r}"
        if channel.schema_name != schema_name:
            raise RecordingError(
                f"{where}: expected schema {schema_name!r}, got {channel.schema_name!r}."
            )
        if channel.message_encoding != "cdr":
            raise RecordingError(
                f"{where}: expected message encoding 'cdr', got {channel.message_encoding!r}."
            )

    def _scan_top(self) -> None:
        """Read attachments, metadata and top-level channels without decompressing."""
        attachments: dict[str, bytes] = {}
        metadata: dict[str, dict[str, str]] = {}
        wanted = frozenset((_OP_ATTACHMENT, _OP_METADATA))
        with open(self.path, "rb") as f:
            for op, pos, body, last in self._records(f, wanted):
                try:
                    if last is _TOO_BIG:
                        _warn_big_attachment(self.path, pos, body)
                    elif op == _OP_ATTACHMENT:
                        name, data = _parse_attachment(body)
                        attachments[name] = data
                    elif op == _OP_METADATA:
                        c = _Cursor(body, 0, len(body), "metadata record")
                        name = c.string()
                        metadata[name] = c.string_map()
                except (ValueError, struct.error) as exc:
                    raise RecordingError(
                        f"{self.path}: malformed record at byte {pos}: {exc}."
                    ) from None
        self._attachments = attachments
        self._metadata = metadata

    def _read_indexed(self, index: list[tuple[int, int, str]], opcode: int) -> list[Any] | None:
        out = []
        with open(self.path, "rb") as f:
            for offset, length, _name in index:
                limit = _MAX_ATTACHMENT_BYTES if opcode == _OP_ATTACHMENT else _MAX_RECORD_BYTES
                if not (len(_MAGIC) <= offset and offset + length <= self._size and length <= limit + 9):
                    return None     # the data section is scanned instead
                f.seek(offset)
                record = f.read(length)
                if len(record) != length or length < 9 or record[0] != opcode:
                    return None
                out.append(record[9:])
        return out

    # ------------------------------------------------------------------ public

    @property
    def attachments(self) -> dict[str, bytes]:
        """Attachments by name (e.g. ``rig.json``, ``control_points.csv``)."""
        if self._attachments is None:
            summary = self._summary()
            bodies = None
            if summary is not None and summary.attachments_complete:
                bodies = self._read_indexed(summary.attachment_index, _OP_ATTACHMENT)
            if bodies is None:
                self._scan_top()
            else:
                try:
                    self._attachments = dict(_parse_attachment(b) for b in bodies)
                except (ValueError, struct.error):
                    self._scan_top()
        return self._attachments  # type: ignore[return-value]

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (e.g. ``{"session": {"kind": "calibration"}}``)."""
        if self._metadata is None:
            summary = self._summary()
            bodies = None
            if summary is not None and summary.metadata_complete:
                bodies = self._read_indexed(summary.metadata_index, _OP_METADATA)
            if bodies is None:
                self._scan_top()
            else:
                out = {}
                try:
                    for body in bodies:
                        c = _Cursor(body, 0, len(body), "metadata record")
                        name = c.string()
                        out[name] = c.string_map()
                    self._metadata = out
                except (ValueError, struct.error):
                    self._scan_top()
        return self._metadata  # type: ignore[return-value]

    @property
    def cameras(self) -> dict[str, str]:
        """Camera id to image topic, sorted by id.

        Image topics are those ending in ``image_raw``; the id is the first segment
        of the topic. Without a summary section the whole file is scanned once.
        """
        if self._cameras is None:
            channels = self._known_channels()
            if channels is None:
                found: dict[int, _Channel] = {}

                def collect(channel: _Channel) -> bool:
                    found[channel.id] = channel
                    return False

                for _ in self._messages(collect):
                    pass
                channels = found
            self._cameras = self._camera_map(channels.values())
        return self._cameras

    def _camera_map(self, channels: Iterable[_Channel], check: bool = True) -> dict[str, str]:
        out: dict[str, str] = {}
        for channel in channels:
            if channel.kind != "image":
                continue
            if check:
                self._check_channel(channel, IMAGE_SCHEMA)
            cam = channel.camera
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
        known = self._known_channels()
        topics_known: set[str] | None = None
        if known is not None:
            cams = self._camera_map(known.values(), check=False)
            if ids is not None:
                self._require_cameras(ids, cams)
            topics_known = {cams[i] for i in (ids if ids is not None else cams)}
        seen: set[str] = set()
        checked: set[int] = set()

        def select(channel: _Channel) -> bool:
            if channel.kind != "image" or (wanted_ids is not None and channel.camera not in wanted_ids):
                return False
            if channel.id not in checked:
                self._check_channel(channel, IMAGE_SCHEMA)
                checked.add(channel.id)
            return True

        span = None
        if start_ns is not None and known is not None:
            span = self._window_span(frozenset(
                cid for cid, channel in known.items()
                if channel.kind == "image" and (wanted_ids is None or channel.camera in wanted_ids)), start_ns)
        last: dict[int, int] = {}
        done: set[str] = set()
        repeated: dict[str, int] = {}
        try:
            for channel, buf, s, e in self._messages(select, span):
                topic = channel.topic
                where = f"{self.path}: topic {topic!r}"
                seen.add(channel.camera)
                stamp = _cdr_stamp(buf, s, e, where)
                if not _new_stamp(where, channel.id, stamp, last, repeated, topic):
                    continue
                if start_ns is not None and stamp < start_ns:
                    continue
                if end_ns is not None and stamp > end_ns:
                    done.add(topic)
                    if topics_known is not None and done >= topics_known:
                        return
                    continue
                stamp, image = _decode_image(buf, s, e, where)
                yield Frame(camera=channel.camera, topic=topic, stamp_ns=stamp, image=image)
            if ids is not None and known is None:
                self._require_cameras(ids, {i: "" for i in seen}, scanned=True)
        finally:
            _warn_repeated(self.path, repeated)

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

        def select(channel: _Channel) -> bool:
            if channel.kind != kind:
                return False
            if channel.id not in checked:
                self._check_channel(channel, JOINT_STATE_SCHEMA)
                checked.add(channel.id)
            return True

        series: dict[str, tuple[str, list[int], list[float]]] = {}
        last: dict[str, int] = {}
        # every chunk is read, whatever the window (samples of different joints on one topic need
        # not come in order of their stamps); each message is decoded at once, so buffers are reused
        for channel, buf, s, e in self._messages(select, reuse=True):
            where = f"{self.path}: topic {channel.topic!r}"
            stamp, names, position = _decode_joint_state(buf, s, e, where)
            inside = (start_ns is None or stamp >= start_ns) and (end_ns is None or stamp <= end_ns)
            for name, value in zip(names, position):
                _check_sample(where, name, stamp, value, last)
                entry = series.get(name)
                if entry is None:
                    entry = series[name] = (channel.topic, [], [])
                elif entry[0] != channel.topic:
                    raise RecordingError(
                        f"{self.path}: joint {name!r} appears on two topics, "
                        f"{entry[0]!r} and {channel.topic!r}."
                    )
                if not inside:
                    continue
                t, p = entry[1], entry[2]
                if t and t[-1] == stamp:
                    p[-1] = value
                else:
                    t.append(stamp)
                    p.append(value)
        return {
            name: JointSeries(
                t_ns=np.asarray(t, dtype=np.int64), position=np.asarray(p, dtype=np.float64), topic=topic
            )
            for name, (topic, t, p) in sorted(series.items())
        }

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
        cameras: Sequence[Any],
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
        ``joint_scale`` and, where the camera has them, ``joint_harmonics``. Frames are held only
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
        cameras : sequence of camera objects
            Each with ``id``, ``image_topic``, ``pan_joint``, ``tilt_joint``,
            ``joint_scale`` (pan, tilt) and ``joint_time_offset_ns``, and optionally
            ``joint_harmonics`` (``{"pan": [(k, c_k, s_k), ...], "tilt": [...]}``, radians;
            none when absent).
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

    def step_events(self, cameras: Sequence[Any], span: tuple[int, int | None] | None = None,
                    hook: Callable[[np.ndarray], Any] | None = None,
                    start_ns: int | None = None) -> Iterator[tuple]:
        """The messages :meth:`steps` is made of, decoded, in file order: the first
        half of it, which :meth:`assemble_steps` completes.

        With ``span`` (one of :meth:`spans`), only that part of the file is read,
        so that the parts can be read apart (in other processes) and their events
        put together in order. Yields ``(topic, stamp_ns, image, data)`` for a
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

        def select(channel: _Channel) -> bool:
            if channel.topic in by_topic:
                schema = IMAGE_SCHEMA
            elif channel.kind == "state":
                schema = JOINT_STATE_SCHEMA
            else:
                return False
            if channel.id not in checked:
                self._check_channel(channel, schema)
                checked.add(channel.id)
                where[channel.topic] = f"{self.path}: topic {channel.topic!r}"
            return True

        for channel, buf, s, e in self._messages(select, span, reuse=hook is not None):
            topic = channel.topic
            if topic in by_topic:
                if start_ns is not None:
                    stamp = _cdr_stamp(buf, s, e, where[topic])
                    if stamp < start_ns:
                        yield topic, stamp, None, None
                        continue
                stamp, image = _decode_image(buf, s, e, where[topic])
                yield (topic, stamp, None, hook(image)) if hook is not None else (topic, stamp, image, None)
            else:
                yield (topic, *_decode_joint_state(buf, s, e, where[topic]))

    def assemble_steps(self, cameras: Sequence[Any], events: Iterable[tuple], start_ns: int | None = None,
                       end_ns: int | None = None, tolerance_ns: int | None = None) -> Iterator[TimeStep]:
        """Time steps from the :meth:`step_events` of the whole file, in order:
        the second half of :meth:`steps` (same parameters). A frame's
        ``data`` is what the events' hook made of its image."""
        specs, by_topic = self._step_specs(cameras)
        if not specs:
            return
        known = self._known_channels()
        assembler = _StepAssembler(self.path, specs, tolerance_ns)
        self._steps_stats = assembler.stats
        stop_after = None
        if end_ns is not None:
            stop_after = end_ns + max(abs(s.offset) for s in specs) + _LAG_NS
        last_frame: dict[str, int] = {}
        last_joint: dict[str, int] = {}
        joint_topic: dict[str, str] = {}
        seen_topics: set[str] = set()
        repeated: dict[str, int] = {}
        wheres: dict[str, str] = {}
        joints, missing = assembler.joints, assembler.missing_since
        now = None
        try:
            for topic, stamp, a, b in events:
                spec = by_topic.get(topic)
                where = wheres.get(topic) or wheres.setdefault(topic, f"{self.path}: topic {topic!r}")
                if spec is None:
                    for name, value in zip(a, b):
                        _check_sample(where, name, stamp, value, last_joint)
                        other = joint_topic.setdefault(name, topic)
                        if other != topic:
                            raise RecordingError(
                                f"{self.path}: joint {name!r} appears on two topics, "
                                f"{other!r} and {topic!r}."
                            )
                        buffer = joints.get(name)
                        if buffer is not None:
                            buffer.add(stamp, value)
                            if missing:
                                missing.pop(name, None)
                else:
                    seen_topics.add(topic)
                    if not _new_stamp(where, topic, stamp, last_frame, repeated, topic):
                        continue
                    if (start_ns is None or stamp >= start_ns) and (end_ns is None or stamp <= end_ns):
                        assembler.add_frame(Frame(camera=spec.id, topic=topic, stamp_ns=stamp, image=a, data=b),
                                            spec)
                if now is None or stamp > now:
                    now = stamp
                yield from assembler.advance(now)
                if stop_after is not None and now > stop_after and assembler.idle():
                    break
            if known is None:
                for spec in specs:
                    if spec.topic not in seen_topics:
                        raise RecordingError(
                            f"{self.path}: camera {spec.id!r} has no image topic in the recording "
                            f"(expected {spec.topic!r})."
                        )
            yield from assembler.finish()
        finally:
            _warn_repeated(self.path, repeated)

    def _step_specs(self, cameras: Sequence[Any]) -> tuple[list[_CamSpec], dict[str, _CamSpec]]:
        """The cameras' specs and the specs by image topic, checked against the summary."""
        specs = [_CamSpec.of(cam) for cam in cameras]
        by_topic: dict[str, _CamSpec] = {}
        for spec in specs:
            if spec.topic in by_topic:
                raise RecordingError(
                    f"{self.path}: cameras {by_topic[spec.topic].id!r} and {spec.id!r} "
                    f"share the image topic {spec.topic!r}."
                )
            by_topic[spec.topic] = spec
        known = self._known_channels()
        if known is not None and specs:
            topics = {c.topic: c for c in known.values()}
            for spec in specs:
                if spec.topic not in topics:
                    raise RecordingError(
                        f"{self.path}: camera {spec.id!r} has no image topic in the recording "
                        f"(expected {spec.topic!r})."
                    )
                self._check_channel(topics[spec.topic], IMAGE_SCHEMA)
        return specs, by_topic


def _new_stamp(where: str, key, stamp: int, last: dict, repeated: dict, topic: str) -> bool:
    """Whether a frame's stamp is newer than the last of its topic (``last[key]``, then
    updated). A repeated stamp is a duplicate, counted in ``repeated``; an older one is
    an error."""
    previous = last.get(key)
    if previous is not None and stamp <= previous:
        if stamp < previous:
            raise RecordingError(f"{where}: stamps go backwards: {previous} ns, then {stamp} ns.")
        repeated[topic] = repeated.get(topic, 0) + 1
        return False
    last[key] = stamp
    return True


def _warn_big_attachment(path: Path, pos: int, head) -> None:
    c = _Cursor(head, 0, len(head), "attachment record")
    try:
        c.u64(), c.u64()
        name = repr(c.string())
    except (ValueError, struct.error):
        name = "(name unreadable)"
    logger.warning("%s: attachment %s at byte %d is not loaded: larger than %d MiB", path, name, pos,
                   _MAX_ATTACHMENT_BYTES >> 20)


def _parse_attachment(body) -> tuple[str, bytes]:
    c = _Cursor(body, 0, len(body), "attachment record")
    c.u64()
    c.u64()
    name = c.string()
    c.string()
    return name, c.raw(c.u64())


def _warn_repeated(path: Path, repeated: Mapping[str, int]) -> None:
    if repeated:
        detail = ", ".join(f"{n} on {topic!r}" for topic, n in sorted(repeated.items()))
        logger.warning("%s: skipped %d frames repeating the stamp of the frame before them (duplicates): %s",
                       path, sum(repeated.values()), detail)


def _check_sample(where: str, name: str, stamp: int, value: float, last: dict[str, int]) -> None:
    if not math.isfinite(value):
        raise RecordingError(f"{where}: joint {name!r}: expected a finite position, got {value}.")
    previous = last.get(name)
    if previous is not None and stamp < previous:
        raise RecordingError(
            f"{where}: joint {name!r}: stamps go backwards: {previous} ns, then {stamp} ns."
        )
    last[name] = stamp


class _Scratch:
    """Buffers that one read reuses chunk after chunk (a new buffer per chunk costs
    its pages afresh), and its zstd decompressor. Reads one after another in a
    thread take the same (:meth:`take`, :meth:`give_back`); reads at the same
    time each have their own."""

    _free = threading.local()

    def __init__(self) -> None:
        self.buffers: dict[str, bytearray] = {}
        self.decompressor = None

    @classmethod
    def take(cls) -> "_Scratch":
        free = cls._free.__dict__.setdefault("list", [])
        return free.pop() if free else cls()

    def give_back(self) -> None:
        free = self._free.__dict__.setdefault("list", [])
        if len(free) < 2:
            free.append(self)

    def view(self, name: str, n: int) -> memoryview:
        buffer = self.buffers.get(name)
        if buffer is None or len(buffer) < n:
            buffer = self.buffers[name] = bytearray(max(n, 2 * len(buffer or b"")))
        return memoryview(buffer)[:n]

    def read(self, f, name: str, n: int) -> memoryview:
        """The next ``n`` bytes of ``f`` (fewer at its end)."""
        out = self.view(name, n)
        return out[: f.readinto(out)].toreadonly()

    def zstd(self):
        if self.decompressor is None:
            import zstandard

            self.decompressor = zstandard.ZstdDecompressor()
        return self.decompressor


def _piece_reader(view, compression: str) -> Callable[[int], bytes]:
    """``read(n)``: the next at most ``n`` bytes of the decompressed ``view`` (b"" at its end)."""
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().stream_reader(view, read_across_frames=False).read
    import lz4.frame

    decompressor = lz4.frame.LZ4FrameDecompressor()
    state = {"input": view}

    def read(n: int) -> bytes:
        if decompressor.eof:
            return b""
        data, state["input"] = state["input"], b""
        return decompressor.decompress(data, max_length=n)

    return read


def _read_pieces(read: Callable[[int], bytes], limit: int, piece: int = _PIECE_BYTES) -> Any:
    """Up to ``limit`` bytes from ``read``, taken in pieces: memory follows what comes, not ``limit``.

    Returns a read-only buffer (bytes or a read-only memoryview).
    """
    out = bytearray()
    while len(out) < limit:
        data = read(min(piece, limit - len(out)))
        if not data:
            break
        out += data
    return memoryview(out).toreadonly()


# what zstandard and lz4 raise on corrupt data
_CODEC_ERRORS: tuple[type[BaseException], ...] = (RuntimeError, ValueError)
try:
    import zstandard as _zstandard

    _CODEC_ERRORS += (_zstandard.ZstdError,)
except ImportError:  # pragma: no cover - a dependency
    pass


def _decompress(view, compression: str, usize: int, scratch: "_Scratch | None" = None) -> tuple[Any, str]:
    """A whole chunk's records and ``""``, or what is wrong with them and ``b""``.

    Never allocates more than ``usize`` (checked against the 1 GiB bound first) nor
    produces more: a frame that declares another size, or expands beyond
    ``usize``, is corrupt. With ``scratch``, a zstd chunk is decompressed into its
    buffer (a view of which is returned), sparing the pages of a new one.
    """
    if compression == "":
        if len(view) != usize:
            return b"", f"expected {usize} bytes uncompressed, got {len(view)}"
        return view, ""
    if usize > _MAX_RECORD_BYTES:
        return b"", (f"it declares {usize} bytes uncompressed, more than the "
                     f"{_MAX_RECORD_BYTES >> 30} GiB a chunk may hold")
    try:
        if compression == "zstd":
            import zstandard

            declared = zstandard.frame_content_size(view)
            if declared != -1 and declared != usize:
                return b"", f"its zstd frame declares {declared} bytes uncompressed, the chunk {usize}"
            if usize <= _ONE_SHOT_BYTES and scratch is not None:
                out = scratch.view("data", usize + 1)
                reader = scratch.zstd().stream_reader(view, read_across_frames=False)
                n = 0
                while n <= usize:
                    k = reader.readinto(out[n:])
                    if not k:
                        break
                    n += k
                data = out[:n].toreadonly()
            elif usize <= _ONE_SHOT_BYTES:
                try:
                    data = zstandard.ZstdDecompressor().decompress(view, max_output_size=usize)
                except zstandard.ZstdError:
                    if declared != -1:
                        raise
                    # without its size in the frame: say whether it expands beyond the chunk's
                    data = _read_pieces(_piece_reader(view, compression), usize + 1)
                    if len(data) <= usize:
                        raise
            else:
                data = _read_pieces(_piece_reader(view, compression), usize + 1)
        else:
            import lz4.frame

            declared = lz4.frame.get_frame_info(view)["content_size"]
            if declared and declared != usize:
                return b"", f"its lz4 frame declares {declared} bytes uncompressed, the chunk {usize}"
            if usize <= _ONE_SHOT_BYTES:
                decompressor = lz4.frame.LZ4FrameDecompressor()
                data = decompressor.decompress(view, max_length=usize + 1)
                if len(data) <= usize and not decompressor.eof:
                    return b"", f"its lz4 frame is incomplete ({len(data)} of {usize} bytes)"
            else:
                data = _read_pieces(_piece_reader(view, compression), usize + 1)
    except _CODEC_ERRORS as exc:
        return b"", f"{compression} data is corrupt ({exc})"
    if len(data) > usize:
        return b"", f"its {compression} data expands beyond the {usize} bytes it declares"
    if len(data) != usize:
        return b"", f"expected {usize} bytes uncompressed, got {len(data)}"
    return data, ""


def _salvage(view: memoryview, compression: str, usize: int) -> bytes | memoryview:
    """As much of a cut chunk's records as can be decompressed from what is left (at most
    ``usize``; nothing from a chunk declaring more than a chunk may hold)."""
    if usize > _MAX_RECORD_BYTES:
        return b""
    if compression == "":
        return view[:usize]
    out = bytearray()
    try:
        read = _piece_reader(view, compression)
        while len(out) < usize:
            data = read(min(1 << 16, usize - len(out)))   # small pieces: an error loses little
            if not data:
                break
            out += data
    except _CODEC_ERRORS:  # a damaged tail ends the salvage
        pass
    return memoryview(out).toreadonly()


# ----------------------------------------------------------------------------- steps


@dataclass(frozen=True)
class _CamSpec:
    id: str
    topic: str
    joints: tuple[str, str]
    scale: tuple[float, float]
    offset: int
    #: ``(pan terms, tilt terms)``, each a tuple of ``(k, c_k, s_k)``; ``()`` when the camera has none.
    harmonics: tuple = ()

    @classmethod
    def of(cls, cam: Any) -> "_CamSpec":
        try:
            scale = tuple(float(v) for v in cam.joint_scale)
            spec = cls(
                id=str(cam.id),
                topic=str(cam.image_topic),
                joints=(str(cam.pan_joint), str(cam.tilt_joint)),
                scale=scale,  # type: ignore[arg-type]
                offset=int(cam.joint_time_offset_ns),
            )
        except (AttributeError, TypeError, ValueError) as exc:
            raise RecordingError(
                "Expected cameras with id, image_topic, pan_joint, tilt_joint, "
                f"joint_scale and joint_time_offset_ns, got {cam!r}: {exc}."
            ) from None
        if len(scale) != 2:
            raise RecordingError(
                f"camera {spec.id!r}: expected joint_scale of 2 values (pan, tilt), got {len(scale)}."
            )
        harmonics = getattr(cam, "joint_harmonics", None)
        if harmonics:
            try:
                terms = tuple(tuple((float(h), float(c), float(s)) for h, c, s in harmonics.get(joint, ()))
                              for joint in ("pan", "tilt"))
            except (AttributeError, TypeError, ValueError) as exc:
                raise RecordingError(
                    f"camera {spec.id!r}: expected joint_harmonics as {{'pan': [(k, c_k, s_k), ...], "
                    f"'tilt': [...]}}, got {harmonics!r:.80}: {exc}."
                ) from None
            if any(terms):
                spec = cls(spec.id, spec.topic, spec.joints, spec.scale, spec.offset, terms)
        return spec


class _JointBuffer:
    __slots__ = ("t", "p", "head", "first", "dropped")

    def __init__(self) -> None:
        self.t: list[int] = []
        self.p: list[float] = []
        self.head = 0
        self.first: tuple[int, float] | None = None
        self.dropped = False

    def add(self, t: int, p: float) -> None:
        if len(self.t) > self.head and self.t[-1] == t:
            self.p[-1] = p
            if self.first[0] == t:
                self.first = (t, p)
        else:
            if self.first is None:
                self.first = (t, p)
            self.t.append(t)
            self.p.append(p)

    def __len__(self) -> int:
        return len(self.t) - self.head

    def trim(self, cutoff: int) -> None:
        """Drop samples older than the last one at or before ``cutoff``."""
        i = bisect.bisect_right(self.t, cutoff, self.head) - 1
        if i > self.head:
            self.head = i
            self.dropped = True
            if self.head > 512 and self.head * 2 > len(self.t):
                del self.t[: self.head]
                del self.p[: self.head]
                self.head = 0


_WAIT = object()


class _Pending:
    __slots__ = ("frame", "spec", "q", "angles", "skip", "group")

    def __init__(self, frame: Frame, spec: _CamSpec):
        self.frame = frame
        self.spec = spec
        self.q = frame.stamp_ns + spec.offset
        self.angles: list[float | None] = [None, None]
        self.skip: str | None = None
        self.group: _Group | None = None

    @property
    def done(self) -> bool:
        return self.skip is not None or (self.angles[0] is not None and self.angles[1] is not None)


class _Group:
    __slots__ = ("ref", "members", "closed")

    def __init__(self, ref: int):
        self.ref = ref
        self.members: dict[str, _Pending] = {}
        self.closed = False


class _StepAssembler:
    """State of :meth:`Recording.steps`: groups frames and gives them angles."""

    def __init__(self, path: Path, specs: list[_CamSpec], tolerance_ns: int | None):
        self.path = path
        self.specs = specs
        self.order = {spec.id: i for i, spec in enumerate(specs)}
        self.fixed_tol = None if tolerance_ns is None else int(tolerance_ns)
        self.min_offset = min(0, min(spec.offset for spec in specs))
        self.joints: dict[str, _JointBuffer] = {
            j: _JointBuffer() for spec in specs for j in spec.joints
        }
        self.unresolved: list[_Pending] = []
        self.unassigned: list[_Pending] = []
        self.groups: list[_Group] = []
        self.last_stamp: dict[str, int] = {}
        self.periods: deque[int] = deque()      # the last 63 frame periods, oldest first
        self.ranked: list[int] = []             # the same, sorted
        self.period: float | None = None        # their median
        self.next_trim: int | None = None
        self.tol: float | None = self.fixed_tol
        self.held = 0
        self.index = 0
        self.last_emitted: int | None = None
        self.missing_since: dict[str, tuple[int, str]] = {}
        self.skipped: dict[str, int] = {}
        self.stats = {"max_frames_held": 0, "max_joint_samples": 0, "max_groups": 0}

    # -- input
    def add_frame(self, frame: Frame, spec: _CamSpec) -> None:
        previous = self.last_stamp.get(spec.id)
        if previous is not None and frame.stamp_ns > previous:
            period = frame.stamp_ns - previous
            if len(self.periods) == 63:
                del self.ranked[bisect.bisect_left(self.ranked, self.periods.popleft())]
            self.periods.append(period)
            bisect.insort(self.ranked, period)
            ranked, mid = self.ranked, len(self.ranked) // 2
            self.period = ranked[mid] if len(ranked) % 2 else (ranked[mid - 1] + ranked[mid]) / 2
            if self.fixed_tol is None:
                self.tol = 0.4 * self.period
        self.last_stamp[spec.id] = frame.stamp_ns
        pending = _Pending(frame, spec)
        self.held += 1
        if self.held > _MAX_FRAMES_HELD:
            raise RecordingError(
                f"{self.path}: more than {_MAX_FRAMES_HELD} frames wait at once for the joint states "
                f"around their stamps (frames within {_LAG_NS / 1e9:g} s of stream time, at "
                f"{frame.stamp_ns} ns); the stamps cannot be those of a camera."
            )
        self.unresolved.append(pending)
        self.unassigned.append(pending)
        self.stats["max_frames_held"] = max(self.stats["max_frames_held"], self.held)

    def idle(self) -> bool:
        return self.held == 0

    # -- processing
    def _skip(self, pending: _Pending, reason: str) -> None:
        pending.skip = reason
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def _angle(self, pending: _Pending, k: int, now: int, final: bool) -> Any:
        name = pending.spec.joints[k]
        buffer = self.joints[name]
        q = pending.q
        if buffer.first is None:
            if final or now > q + _LAG_NS:
                since = self.missing_since.get(name)
                if since is None or q < since[0]:
                    self.missing_since[name] = (q, pending.spec.id)
                return "before the first joint state"
            return _WAIT
        first_t, first_p = buffer.first
        if q < first_t:
            return first_p if first_t - q <= _MARGIN_NS else "before the first joint state"
        t, p, head = buffer.t, buffer.p, buffer.head
        if q < t[head]:
            return "arrived too late in the file"
        if t[-1] >= q:
            i = bisect.bisect_left(t, q, head)
            if t[i] == q:
                return p[i]
            t0, t1 = t[i - 1], t[i]
            return p[i - 1] + (p[i] - p[i - 1]) * ((q - t0) / (t1 - t0))
        if final or now > q + _LAG_NS:
            return p[-1] if q - t[-1] <= _MARGIN_NS else "after the last joint state"
        return _WAIT

    def _resolve(self, now: int, final: bool) -> None:
        keep = []
        for pending in self.unresolved:
            for k in (0, 1):
                if pending.angles[k] is None:
                    value = self._angle(pending, k, now, final)
                    if value is _WAIT:
                        continue
                    if isinstance(value, str):
                        self._skip(pending, value)
                        break
                    angle = value * pending.spec.scale[k]
                    if pending.spec.harmonics:
                        for h, c, s in pending.spec.harmonics[k]:
                            angle += c * math.cos(h * value) + s * math.sin(h * value)
                    pending.angles[k] = angle
            if not pending.done:
                keep.append(pending)
        self.unresolved = keep

    def _assign(self, final: bool) -> None:
        tol = self.tol
        if tol is None:
            if not final:
                return
            tol = math.inf
        for pending in self.unassigned:
            stamp = pending.frame.stamp_ns
            cam = pending.spec.id
            best, best_d = None, None
            for group in self.groups:
                if group.closed or cam in group.members:
                    continue
                d = abs(group.ref - stamp)
                if d <= tol and (best_d is None or d < best_d):
                    best, best_d = group, d
            if best is None:
                if self.last_emitted is not None and stamp <= self.last_emitted:
                    if pending.skip is None:
                        self._skip(pending, "arrived too late in the file")
                    self.held -= 1
                    continue
                best = _Group(stamp)
                refs = [g.ref for g in self.groups]
                self.groups.insert(bisect.bisect_right(refs, stamp), best)
            best.members[cam] = pending
            pending.group = best
        self.unassigned = []
        self.stats["max_groups"] = max(self.stats["max_groups"], len(self.groups))

    def _close(self, now: int, final: bool) -> None:
        tol = self.tol if self.tol is not None else math.inf
        wait = _LAG_NS
        if self.period is not None:
            wait = min(_LAG_NS, 10 * self.period)
        for group in self.groups:
            if group.closed:
                continue
            if final or now > group.ref + wait:
                group.closed = True
                continue
            limit = group.ref + tol
            for spec in self.specs:
                if spec.id in group.members:
                    continue
                last = self.last_stamp.get(spec.id)
                if last is None or last <= limit:
                    break
            else:
                group.closed = True

    def _emit(self) -> Iterator[TimeStep]:
        while self.groups:
            group = self.groups[0]
            if not group.closed or not all(m.done for m in group.members.values()):
                return
            self.groups.pop(0)
            self.held -= len(group.members)
            members = sorted(
                (m for m in group.members.values() if m.skip is None),
                key=lambda m: self.order[m.spec.id],
            )
            self.last_emitted = max(self.last_emitted or group.ref, group.ref)
            if not members:
                continue
            frames = {}
            for m in members:
                m.frame.pan_rad, m.frame.tilt_rad = float(m.angles[0]), float(m.angles[1])
                frames[m.spec.id] = m.frame
            stamps = sorted(m.frame.stamp_ns for m in members)
            mid = len(stamps) // 2
            stamp = stamps[mid] if len(stamps) % 2 else (stamps[mid - 1] + stamps[mid]) // 2
            yield TimeStep(stamp_ns=stamp, frames=frames, index=self.index)
            self.index += 1

    def _trim(self, now: int) -> None:
        needed: dict[str, int] = {}
        for pending in self.unresolved:
            for k in (0, 1):
                if pending.angles[k] is None:
                    name = pending.spec.joints[k]
                    if name not in needed or pending.q < needed[name]:
                        needed[name] = pending.q
        horizon = now - _LAG_NS - _MARGIN_NS + self.min_offset
        total = 0
        for name, buffer in self.joints.items():
            cutoff = min(horizon, needed.get(name, horizon))
            if len(buffer) > 1:
                buffer.trim(cutoff)
            total += len(buffer)
        self.stats["max_joint_samples"] = max(self.stats["max_joint_samples"], total)

    def _check_missing(self, now: int) -> None:
        for name, (since, cam) in self.missing_since.items():
            if self.joints[name].first is None and now - since > _MISSING_JOINT_NS:
                raise RecordingError(
                    f"{self.path}: camera {cam!r}: joint {name!r} has no measured state: "
                    f"no topic ending in 'joint_states' named it within "
                    f"{_MISSING_JOINT_NS / 1e9:g} s of stream time."
                )

    def advance(self, now: int, final: bool = False) -> Iterator[TimeStep]:
        self._resolve(now, final)
        self._check_missing(now)
        self._assign(final)
        self._close(now, final)
        yield from self._emit()
        if self.next_trim is None or now >= self.next_trim:
            self._trim(now)
            self.next_trim = now + _TRIM_NS

    def finish(self) -> Iterator[TimeStep]:
        now = max(self.last_stamp.values(), default=0)
        for buffer in self.joints.values():
            if buffer.t:
                now = max(now, buffer.t[-1])
        yield from self.advance(now, final=True)
        for spec in self.specs:
            for name in spec.joints:
                if self.joints[name].first is None:
                    raise RecordingError(
                        f"{self.path}: camera {spec.id!r}: joint {name!r} never appears "
                        f"in a topic ending in 'joint_states'."
                    )
        if self.skipped:
            total = sum(self.skipped.values())
            reasons = ", ".join(f"{n} {r}" for r, n in sorted(self.skipped.items()))
            logger.warning(
                "%s: skipped %d frames that could not be given stage angles (more than "
                "%g ms outside the span of their joint states): %s",
                self.path,
                total,
                _MARGIN_NS / 1e6,
                reasons,
            )
