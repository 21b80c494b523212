"""The records the export writes as ROS 2 messages, and their CDR.

This module owns the content of the export's messages: the records
(:class:`Transform`, :class:`Marker`, :class:`CircleAnnotation`,
:class:`PointsAnnotation`, :class:`TextAnnotation`) and the encoders that turn
them into little-endian CDR (XCDR1, encapsulation header included), byte for
byte as a ROS 2 publisher would: :func:`encode_tf_message`,
:func:`encode_camera_info`, :func:`encode_marker_array` and
:func:`encode_image_annotations`. Their definitions are
:mod:`mocaptools.export.schemas`'; what the export draws with them is
:mod:`mocaptools.export.scene`'.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..errors import MocapError
from ..rig import RigCamera
from ..rosmsg import CdrWriter

__all__ = [
    "IDENTITY_XYZW", "ARROW", "CUBE", "SPHERE", "CYLINDER", "LINE_STRIP", "LINE_LIST", "CUBE_LIST", "SPHERE_LIST",
    "POINTS", "ADD", "DELETE", "DELETEALL", "KeyValues", "Transform", "Marker", "CircleAnnotation",
    "PointsAnnotation", "TextAnnotation", "encode_tf_message", "camera_info_distortion", "encode_camera_info",
    "encode_marker_array", "encode_image_annotations",
]

#: The identity rotation as a quaternion ``(x, y, z, w)``.
IDENTITY_XYZW = np.array([0.0, 0.0, 0.0, 1.0])


class _Cdr(CdrWriter):
    """Little-endian CDR with the field helpers the messages here need."""

    __slots__ = ()

    def f64(self, *values: float) -> None:
        self.pack(f"{len(values)}d", *values, alignment=8)

    def f32(self, *values: float) -> None:
        self.pack(f"{len(values)}f", *values, alignment=4)

    def u32(self, *values: int) -> None:
        self.pack(f"{len(values)}I", *values)

    def i32(self, *values: int) -> None:
        self.pack(f"{len(values)}i", *values)

    def u8(self, value: int) -> None:
        self.pack("B", int(value), alignment=1)

    def time(self, stamp_ns: int) -> None:
        self.pack("iI", *_sec_nanosec(stamp_ns))

    def time_f64(self, stamp_ns: int, *values: float) -> None:
        """A Time, then float64 fields (aligned to 8), in one pack."""
        self.align(4)
        pad = "4x" if (len(self.buf) - 4 + 8) % 8 else ""
        self.buf += struct.pack(f"<iI{pad}{len(values)}d", *_sec_nanosec(stamp_ns), *values)

    def f64_rows(self, rows: np.ndarray) -> None:
        """A sequence of structs of float64 fields: length, then the rows packed."""
        rows = np.asarray(rows, dtype="<f8")
        self.u32(len(rows))
        if len(rows):
            self.align(8)
            self.buf += rows.tobytes()

    def key_values(self, pairs: Sequence[tuple[str, str]]) -> None:
        """A ``foxglove_msgs/KeyValuePair[]``: length, then each key and value string."""
        self.u32(len(pairs))
        for key, value in pairs:
            self.string(str(key))
            self.string(str(value))

    def bytes_of(self) -> bytes:
        """The message built so far."""
        return bytes(self.buf)


def _sec_nanosec(stamp_ns: int) -> tuple[int, int]:
    """A ``builtin_interfaces/Time`` (or Duration): whole seconds (int32) and nanoseconds."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise MocapError(f"Expected a stamp within the int32 seconds range of ROS time, got {stamp_ns} ns.")
    return sec, nanosec


# ----------------------------------------------------------------------------- transforms


@dataclass(frozen=True, eq=False)
class Transform:
    """One ``geometry_msgs/msg/TransformStamped``: ``p_parent = R(rotation_xyzw) @ p_child + translation_m``.

    Attributes
    ----------
    stamp_ns : int
    parent, child : str
        ``header.frame_id`` and ``child_frame_id``.
    translation_m : ndarray, shape (3,)
        The child's origin in the parent frame, metres.
    rotation_xyzw : ndarray, shape (4,)
        Unit quaternion ``(x, y, z, w)``.
    """

    stamp_ns: int
    parent: str
    child: str
    translation_m: np.ndarray
    rotation_xyzw: np.ndarray


def encode_tf_message(transforms: Sequence[Transform]) -> bytes:
    """Serialise a ``tf2_msgs/msg/TFMessage`` as CDR.

    Parameters
    ----------
    transforms : sequence of Transform, shape (n,)

    Returns
    -------
    bytes
        The CDR message, encapsulation header included.
    """
    out = _Cdr()
    out.u32(len(transforms))
    for tf in transforms:
        out.header(tf.stamp_ns, tf.parent)
        out.string(tf.child)
        out.f64(*np.asarray(tf.translation_m, float).reshape(3), *np.asarray(tf.rotation_xyzw, float).reshape(4))
    return out.bytes_of()


def camera_info_distortion(dist) -> tuple[str, np.ndarray]:
    """A lens's ``distortion_model`` and ``d`` for ``sensor_msgs/msg/CameraInfo``.

    ROS names two models of OpenCV's: ``plumb_bob`` (``[k1, k2, p1, p2, k3]``) and
    ``rational_polynomial`` (``+ k4, k5, k6``). A 5-term lens is ``plumb_bob`` with
    its 5 values, an 8-term one ``rational_polynomial`` with its 8. ROS has no name
    for the 12-term (thin prism) and 14-term (tilted sensor) forms: they go out as
    ``rational_polynomial`` with all 12 or 14 values in ``d``, OpenCV's order.
    ``image_geometry``'s ``PinholeCameraModel`` accepts that model name and hands
    ``d`` of any length to OpenCV (``undistortPoints``, ``initUndistortRectifyMap``,
    ``projectPoints``), which reads the thin prism and tilt terms, so ROS tools use
    the full lens. Foxglove's camera model reads ``d[0:8]`` of
    ``rational_polynomial`` and ignores what follows: it draws with the lens
    without its (small) thin prism and tilt terms.

    Parameters
    ----------
    dist : array_like, shape (5,), (8,), (12,) or (14,)
        :attr:`mocaptools.camera.Intrinsics.dist` (4 given coefficients are 5 there).

    Returns
    -------
    distortion_model : str
    d : ndarray, shape (5,), (8,), (12,) or (14,)
    """
    d = np.asarray(dist, dtype=float).ravel()
    return ("plumb_bob" if len(d) <= 5 else "rational_polynomial"), d


def encode_camera_info(stamp_ns: int, camera: RigCamera, frame_id: str) -> bytes:
    """Serialise a camera's ``sensor_msgs/msg/CameraInfo`` as CDR.

    ``k`` is the rig's camera matrix, ``d`` its distortion coefficients as the rig
    gives them (:func:`camera_info_distortion`), ``r`` the identity, ``p`` ``[K | 0]``;
    binning and ROI zero (the whole image at full resolution).

    Parameters
    ----------
    stamp_ns : int
        Header stamp.
    camera : RigCamera
    frame_id : str
        The camera's optical frame (:func:`mocaptools.export.scene.camera_frames`).

    Returns
    -------
    bytes
        The CDR message, encapsulation header included.
    """
    intr = camera.intrinsics
    K = intr.matrix
    P = np.hstack([K, np.zeros((3, 1))])
    out = _Cdr()
    out.header(stamp_ns, frame_id)
    out.u32(int(camera.height), int(camera.width))
    model, d = camera_info_distortion(intr.dist)
    out.string(model)
    out.float64_sequence(d)
    out.f64(*K.ravel())
    out.f64(*np.eye(3).ravel())
    out.f64(*P.ravel())
    out.u32(0, 0)                 # binning
    out.u32(0, 0, 0, 0)           # roi: offsets and size 0 = the whole image
    out.u8(0)                     # roi.do_rectify
    return out.bytes_of()


# ----------------------------------------------------------------------------- markers

#: ``visualization_msgs/msg/Marker`` types.
ARROW, CUBE, SPHERE, CYLINDER, LINE_STRIP, LINE_LIST, CUBE_LIST, SPHERE_LIST, POINTS = range(9)
#: ``visualization_msgs/msg/Marker`` actions.
ADD, DELETE, DELETEALL = 0, 2, 3


@dataclass(frozen=True, eq=False)
class Marker:
    """The fields of a ``visualization_msgs/msg/Marker`` this module sets (the rest empty).

    Attributes
    ----------
    stamp_ns : int
    frame_id : str
    ns : str
    id : int
        int32.
    type : int
        ``SPHERE`` (2), ``LINE_STRIP`` (4), ...
    action : int
        ``ADD`` (0), ``DELETE`` (2), ``DELETEALL`` (3).
    position_m : ndarray, shape (3,)
        ``pose.position`` in ``frame_id``, metres (the orientation is the identity).
    scale_m : ndarray, shape (3,)
        Sphere diameters, or the line width in ``scale_m[0]``, metres.
    color_rgba : ndarray, shape (4,)
        In [0, 1].
    points_m : ndarray, shape (n, 3)
        Vertices of a line strip, in ``frame_id``, metres.
    lifetime_ns : int
        0: until deleted.
    """

    stamp_ns: int
    frame_id: str
    ns: str = ""
    id: int = 0
    type: int = SPHERE
    action: int = ADD
    position_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale_m: np.ndarray = field(default_factory=lambda: np.ones(3))
    color_rgba: np.ndarray = field(default_factory=lambda: np.ones(4))
    points_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    lifetime_ns: int = 0


_MARKER_BODY = struct.Struct("<10d4fiIB")


def _marker_tail() -> bytes:
    """The empty fields after ``colors``; they hold 4-byte items only, so from any 4-aligned offset."""
    out = _Cdr()
    out.string("")                                      # texture_resource
    out.header(0, "")                                   # texture: header,
    out.string("")                                      # format,
    out.u32(0)                                          # data
    out.u32(0)                                          # uv_coordinates
    out.string("")                                      # text
    out.string("")                                      # mesh_resource
    out.string("")                                      # mesh_file.filename
    out.u32(0)                                          # mesh_file.data
    out.u8(0)                                           # mesh_use_embedded_materials
    return bytes(out.buf[4:])


_MARKER_TAIL = _marker_tail()


def encode_marker_array(markers: Sequence[Marker]) -> bytes:
    """Serialise a ``visualization_msgs/msg/MarkerArray`` (ROS 2 Humble and later) as CDR.

    Parameters
    ----------
    markers : sequence of Marker, shape (n,)

    Returns
    -------
    bytes
        The CDR message, encapsulation header included.
    """
    out = _Cdr()
    out.u32(len(markers))
    buf = out.buf
    for m in markers:
        out.header(m.stamp_ns, m.frame_id)
        out.string(m.ns)
        out.i32(int(m.id), int(m.type), int(m.action))
        out.align(8)
        # pose (position, identity orientation), scale, color, lifetime, frame_locked: no padding inside
        buf += _MARKER_BODY.pack(*np.asarray(m.position_m, float).reshape(3), *IDENTITY_XYZW,
                                 *np.asarray(m.scale_m, float).reshape(3), *np.asarray(m.color_rgba, float).reshape(4),
                                 *_sec_nanosec(m.lifetime_ns), 0)
        out.f64_rows(np.asarray(m.points_m, float).reshape(-1, 3))
        out.u32(0)                                      # colors
        buf += _MARKER_TAIL                             # texture_resource .. mesh_use_embedded_materials
    return out.bytes_of()



# ----------------------------------------------------------------------------- annotations


KeyValues = Sequence[tuple[str, str]]
"""``foxglove_msgs/msg/KeyValuePair[]`` as ``(key, value)`` string pairs, keys unique."""


@dataclass(frozen=True, eq=False)
class CircleAnnotation:
    """A ``foxglove_msgs/msg/CircleAnnotation``.

    Attributes
    ----------
    stamp_ns : int
    position_px : ndarray, shape (2,)
        The centre, Foxglove pixels (origin at the top-left corner of the image).
    diameter_px, thickness_px : float
        Pixels.
    fill_rgba, outline_rgba : ndarray, shape (4,)
        In [0, 1].
    metadata : KeyValues
    """

    stamp_ns: int
    position_px: np.ndarray
    diameter_px: float
    thickness_px: float = 1.5
    fill_rgba: np.ndarray = field(default_factory=lambda: np.zeros(4))
    outline_rgba: np.ndarray = field(default_factory=lambda: np.array([0.2, 1.0, 0.3, 1.0]))
    metadata: KeyValues = ()


@dataclass(frozen=True, eq=False)
class PointsAnnotation:
    """A ``foxglove_msgs/msg/PointsAnnotation``.

    Attributes
    ----------
    stamp_ns : int
    points_px : ndarray, shape (n, 2)
        Foxglove pixels (origin at the top-left corner of the image).
    type : int
        1 points, 2 line loop, 3 line strip, 4 line list.
    outline_rgba, fill_rgba : ndarray, shape (4,)
        In [0, 1].
    thickness_px : float
        Diameter of a point, or width of a line, pixels.
    metadata : KeyValues
    """

    stamp_ns: int
    points_px: np.ndarray
    type: int = 1
    outline_rgba: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.35, 0.9, 1.0]))
    fill_rgba: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.35, 0.9, 1.0]))
    thickness_px: float = 5.0
    metadata: KeyValues = ()


@dataclass(frozen=True, eq=False)
class TextAnnotation:
    """A ``foxglove_msgs/msg/TextAnnotation``.

    Attributes
    ----------
    stamp_ns : int
    position_px : ndarray, shape (2,)
        The bottom-left of the text, Foxglove pixels.
    text : str
    font_size_px : float
    text_rgba, background_rgba : ndarray, shape (4,)
        In [0, 1].
    metadata : KeyValues
    """

    stamp_ns: int
    position_px: np.ndarray
    text: str
    font_size_px: float = 12.0
    text_rgba: np.ndarray = field(default_factory=lambda: np.ones(4))
    background_rgba: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 0.6]))
    metadata: KeyValues = ()


def encode_image_annotations(circles: Sequence[CircleAnnotation] = (), points: Sequence[PointsAnnotation] = (),
                             texts: Sequence[TextAnnotation] = (), *, stamp_ns: int = 0,
                             metadata: KeyValues = ()) -> bytes:
    """Serialise a ``foxglove_msgs/msg/ImageAnnotations`` (foxglove_msgs 3.2.5 and later) as CDR.

    Parameters
    ----------
    circles, points, texts : sequences of CircleAnnotation, PointsAnnotation, TextAnnotation
    stamp_ns : int
        The message's ``timestamp`` (0: unset, Foxglove then uses each annotation's).
    metadata : sequence of (str, str)
        The message's ``metadata`` key/value pairs.

    Returns
    -------
    bytes
        The CDR message, encapsulation header included.
    """
    out = _Cdr()
    out.time(stamp_ns)
    out.u32(len(circles))
    for c in circles:
        out.time_f64(c.stamp_ns, *np.asarray(c.position_px, float).reshape(2), float(c.diameter_px),
                     float(c.thickness_px), *np.asarray(c.fill_rgba, float).reshape(4),
                     *np.asarray(c.outline_rgba, float).reshape(4))
        out.key_values(c.metadata)
    out.u32(len(points))
    for p in points:
        out.time(p.stamp_ns)
        out.u8(p.type)
        out.f64_rows(np.asarray(p.points_px, float).reshape(-1, 2))
        out.f64(*np.asarray(p.outline_rgba, float).reshape(4))
        out.u32(0)                                      # outline_colors
        out.f64(*np.asarray(p.fill_rgba, float).reshape(4), float(p.thickness_px))
        out.key_values(p.metadata)
    out.u32(len(texts))
    for t in texts:
        out.time_f64(t.stamp_ns, *np.asarray(t.position_px, float).reshape(2))
        out.string(t.text)
        out.f64(float(t.font_size_px), *np.asarray(t.text_rgba, float).reshape(4),
                *np.asarray(t.background_rgba, float).reshape(4))
        out.key_values(t.metadata)
    out.key_values(metadata)
    return out.bytes_of()
