"""ROS 2 messages as mocaptools reads and writes them: definitions and CDR.

This module owns the wire level of a session's messages (FORMAT.md section 1):

- the ``.msg`` texts of the types a recording holds, ``sensor_msgs/msg/Image`` and
  ``sensor_msgs/msg/JointState`` with ``std_msgs/Header`` and
  ``builtin_interfaces/Time``, concatenated as ``ros2 bag record`` stores them in a
  schema record (:data:`IMAGE_DEFINITION`, :data:`JOINT_STATE_DEFINITION`); the
  texts of Header and Time are public for writers of other types;
- :class:`CdrWriter`, a builder of CDR (XCDR1) buffers, and the encoders
  :func:`encode_image` and :func:`encode_joint_state`, which check nothing, so that
  invalid messages can be written on purpose;
- the decoders :func:`decode_stamp`, :func:`decode_image` and
  :func:`decode_joint_state`, which check every size against the buffer and raise
  :class:`~mocaptools.errors.RecordingError` naming ``where`` (the file and topic)
  on a message too short for what it declares, an unknown encapsulation, a string
  that is not UTF-8, or an image that is not mono8 of ``step * height`` bytes.

Decoders read the CDR message in ``buf[start:end]`` without copying it: an image is
a read-only view of the buffer.
"""

from __future__ import annotations

import struct
from typing import Any, Sequence

import numpy as np

from .errors import RecordingError

__all__ = [
    "IMAGE_SCHEMA",
    "JOINT_STATE_SCHEMA",
    "IMAGE_ENCODINGS",
    "MSG_SEPARATOR",
    "TIME_MSG",
    "HEADER_MSG",
    "IMAGE_MSG",
    "JOINT_STATE_MSG",
    "IMAGE_DEFINITION",
    "JOINT_STATE_DEFINITION",
    "DEFINITIONS",
    "CdrWriter",
    "encode_image",
    "encode_joint_state",
    "decode_stamp",
    "decode_image",
    "decode_joint_state",
]

#: Schema name of the frames.
IMAGE_SCHEMA = "sensor_msgs/msg/Image"
#: Schema name of the stage angles, measured and commanded.
JOINT_STATE_SCHEMA = "sensor_msgs/msg/JointState"
#: The image encodings a frame may have (8-bit grayscale).
IMAGE_ENCODINGS = ("mono8", "8UC1")

#: What stands between the ``.msg`` texts of a concatenated definition, before ``MSG: <type>``.
MSG_SEPARATOR = "=" * 80 + "\n"

#: The ``.msg`` text of ``builtin_interfaces/Time``.

TIME_MSG = """\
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

#: The ``.msg`` text of ``std_msgs/Header``.
HEADER_MSG = """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
"""

#: The ``.msg`` text of ``sensor_msgs/msg/Image``.
IMAGE_MSG = """\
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

#: The ``.msg`` text of ``sensor_msgs/msg/JointState``.
JOINT_STATE_MSG = """\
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
    """``main`` followed by the texts of the Header and Time it uses."""
    return (
        main
        + MSG_SEPARATOR
        + "MSG: std_msgs/Header\n"
        + HEADER_MSG
        + MSG_SEPARATOR
        + "MSG: builtin_interfaces/Time\n"
        + TIME_MSG
    )


#: Message definition of ``sensor_msgs/msg/Image`` as ``ros2 bag record`` stores it.
IMAGE_DEFINITION = _concatenated(IMAGE_MSG)
#: Message definition of ``sensor_msgs/msg/JointState`` as ``ros2 bag record`` stores it.
JOINT_STATE_DEFINITION = _concatenated(JOINT_STATE_MSG)
#: The definitions above by schema name.
DEFINITIONS = {IMAGE_SCHEMA: IMAGE_DEFINITION, JOINT_STATE_SCHEMA: JOINT_STATE_DEFINITION}


class CdrWriter:
    """Builds a CDR buffer (XCDR1, alignment relative to after the 4-byte header).

    Parameters
    ----------
    big_endian : bool
        Big-endian encapsulation (``0x0000``) instead of little-endian (``0x0001``).

    Attributes
    ----------
    buf : bytearray
        The message so far, encapsulation header included.
    e : str
        The :mod:`struct` byte order of the fields, ``"<"`` or ``">"``.
    """

    __slots__ = ("buf", "e")

    def __init__(self, big_endian: bool = False):
        self.buf = bytearray(b"\x00\x00\x00\x00" if big_endian else b"\x00\x01\x00\x00")
        self.e = ">" if big_endian else "<"

    def align(self, n: int) -> None:
        """Pad with zeros to a multiple of ``n`` bytes after the header."""
        pad = (-(len(self.buf) - 4)) % n
        if pad:
            self.buf += b"\x00" * pad

    def pack(self, fmt: str, *values: Any, alignment: int = 4) -> None:
        """Align to ``alignment``, then append ``values`` packed as :mod:`struct` format ``fmt``."""
        self.align(alignment)
        self.buf += struct.pack(self.e + fmt, *values)

    def string(self, value: str | bytes) -> None:
        """A CDR string: its length with the closing NUL, its UTF-8 bytes, the NUL."""
        data = (value.encode() if isinstance(value, str) else bytes(value)) + b"\x00"
        self.pack("I", len(data))
        self.buf += data

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """A ``std_msgs/Header``: the stamp as int32 seconds and uint32 nanoseconds, the frame id.

        Raises
        ------
        RecordingError
            If the seconds do not fit in an int32.
        """
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        if not -(2**31) <= sec < 2**31:
            raise RecordingError(
                f"Expected a stamp within the int32 seconds range of ROS time, got {stamp_ns} ns."
            )
        self.pack("iI", sec, nanosec)
        self.string(frame_id)

    def float64_sequence(self, values: Any) -> None:
        """A ``float64[]``: its length, then the values aligned to 8 bytes."""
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
    out = CdrWriter(big_endian)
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
    out = CdrWriter(big_endian)
    out.header(stamp_ns, frame_id)
    out.pack("I", len(names))
    for name in names:
        out.string(name)
    out.float64_sequence(position)
    out.float64_sequence(velocity)
    out.float64_sequence(effort)
    return bytes(out.buf)


# ----------------------------------------------------------------------------- decoding


def _cdr_start(buf, s: int, e: int, where: str) -> str:
    """The :mod:`struct` byte order of the CDR message ``buf[s:e]``, from its encapsulation."""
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
    """The string at ``p`` (aligned relative to ``o``) and the position after it."""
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


def decode_stamp(buf, s: int, e: int, where: str) -> int:
    """The header stamp of the CDR message ``buf[s:e]`` (any type starting with a Header).

    Parameters
    ----------
    buf : buffer
        Holds the message.
    s, e : int
        Its start (the encapsulation header) and end in ``buf``.
    where : str
        What the errors name first (the file and the topic).

    Returns
    -------
    int
        The stamp in nanoseconds.

    Raises
    ------
    RecordingError
        On an unknown encapsulation or a message ending inside the stamp.
    """
    end = _cdr_start(buf, s, e, where)
    if s + 12 > e:
        raise RecordingError(f"{where}: message ends inside the header stamp.")
    sec, nanosec = struct.unpack_from(end + "iI", buf, s + 4)
    return sec * 1_000_000_000 + nanosec


def decode_image(buf, s: int, e: int, where: str) -> tuple[int, np.ndarray]:
    """A ``sensor_msgs/msg/Image`` from the CDR message ``buf[s:e]``.

    Parameters
    ----------
    buf : buffer
        Holds the message.
    s, e : int
        Its start (the encapsulation header) and end in ``buf``.
    where : str
        What the errors name first (the file and the topic).

    Returns
    -------
    stamp_ns : int
        The header stamp.
    image : ndarray of uint8, shape (height, width)
        A read-only view of the pixels in ``buf``, rows cropped from ``step`` to ``width``.

    Raises
    ------
    RecordingError
        On a message too short for what it declares, an encoding not in
        :data:`IMAGE_ENCODINGS`, an empty image, ``step < width``, or data not of
        ``step * height`` bytes.
    """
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


def decode_joint_state(buf, s: int, e: int, where: str) -> tuple[int, list[str], tuple]:
    """The stamp, names and positions of the ``sensor_msgs/msg/JointState`` in ``buf[s:e]``.

    Velocities and efforts are not read.

    Parameters
    ----------
    buf : buffer
        Holds the message.
    s, e : int
        Its start (the encapsulation header) and end in ``buf``.
    where : str
        What the errors name first (the file and the topic).

    Returns
    -------
    stamp_ns : int
        The header stamp.
    names : list of str, shape (n,)
        The joint names (the same list object as for the message before, where its
        names are the same bytes: do not change it).
    position : tuple of float, shape (n,)
        The positions.

    Raises
    ------
    RecordingError
        On a message too short for what it declares, a name that is not UTF-8, or
        not as many positions as names.
    """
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
