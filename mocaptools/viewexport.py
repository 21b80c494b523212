"""A session as an MCAP that Foxglove and ROS 2 tools open: poses, markers, detections.

:func:`export_view` streams a recording (FORMAT.md section 1) and a rig (section 2)
into one MCAP file (profile ``ros2``, message encoding ``cdr``, schema encoding
``ros2msg`` with the full concatenated message definitions, as ``ros2 bag record``
writes them). Every message's MCAP ``log_time`` and ``publish_time`` equal the
``header.stamp`` (or ``timestamp``) of its data, so the export shares the
recording's clock:

- ``/tf_static`` (``tf2_msgs/msg/TFMessage``): ``world -> <cam>_base`` and
  ``<cam>_tilt -> <cam>_optical``, once;
- ``/tf`` (``tf2_msgs/msg/TFMessage``): ``<cam>_base -> <cam>_pan`` and
  ``<cam>_pan -> <cam>_tilt`` at every frame;
- ``/<cam>/camera_info`` (``sensor_msgs/msg/CameraInfo``): the rig's intrinsics, at
  every frame; a 5-term lens as ``plumb_bob``, 8, 12 and 14 terms as
  ``rational_polynomial`` with all the lens's values in ``d`` (ROS names no 12- or
  14-term model; :func:`camera_info_distortion` tells what ROS tools and Foxglove
  make of it);
- ``/<cam>/detections`` (``foxglove_msgs/msg/ImageAnnotations`` of foxglove_msgs 3.2.5
  and later): per frame, the detected blobs (circles), the markers reprojected
  (points, ``metadata`` ``markers_time_ns``: the stamp of the markers drawn) and a
  caption; the message's ``timestamp`` is the frame's stamp and its ``metadata``
  holds ``camera``, ``blobs``, ``markers``, ``pan_rad`` and ``tilt_rad``;
- ``/markers`` (``visualization_msgs/msg/MarkerArray``): per time step, a DELETEALL,
  one sphere per marker (``ns`` ``markers``, ``id`` its track) and a trail per
  track (``ns`` ``trails``, a LINE_STRIP);
- the image topic of each camera (``sensor_msgs/msg/Image``), with ``with_images``
  only: the frames, pixels unchanged.

Every channel carries ``offered_qos_profiles`` metadata as ``ros2 bag record`` writes it
(:func:`offered_qos_profiles`): reliable, ``/tf_static`` transient local (latched) and
every other topic volatile, so ``ros2 bag play`` offers them as the live publishers did.

The transform tree follows the stage kinematics (FORMAT.md section 2,
:mod:`mocaptools.pantilt`). With ``T(p)`` a translation and ``R_L(a)`` the pure
rotation by ``a`` about the direction of axis ``L``::

    world_from_optical = T(pan.point) · R_pan(pan) · T(tilt.point - pan.point) · R_tilt(tilt)
                         · T(-tilt.point) · world_from_cam_home
                       = world_from_base · base_from_pan · pan_from_tilt · tilt_from_optical

``<cam>_base`` sits on the pan axis with the world's orientation, ``<cam>_pan``
turns with the pan stage about its origin, ``<cam>_tilt`` sits on the tilt axis
and turns with the tilt stage, and ``<cam>_optical`` is the camera's OpenCV optical
frame (x right, y down, z forward), the ``frame_id`` of its images and camera info.
The angles are the recording's measured joint states interpolated at each frame's
stamp plus ``joint_time_offset_ns``, times ``joint_scale``
(:meth:`mocaptools.recording.Recording.steps`).

Pixels in the annotations follow Foxglove's convention, whose origin is the
top-left *corner* of the top-left pixel: a blob at OpenCV pixel ``(u, v)``
(FORMAT.md, origin at the pixel's centre) is drawn at ``(u + 0.5, v + 0.5)``.

Markers come from a markers file (:class:`mocaptools.points.MarkersFile`: the CSV of
``mocap reconstruct``, or any CSV with ``time_ns``, ``x``, ``y``, ``z``; the track of a
row is its ``track`` column, else its ``marker`` label, else the rows are linked into
tracks here), or, without one, from the reconstruction
(:func:`mocaptools.reconstruction.reconstruct_points`: exactly the rows ``mocap
reconstruct`` writes with the same rig, ``min_views`` and ``gate_px``, the fixed
reflections of the room left out, no gap filling, the positions to the micrometre as
its CSV holds them). Rows are matched to the nearest time step (for the
reprojections) and published at their own ``time_ns``. Each track has one colour
(:func:`track_color`); spheres and trails live 0.1 s (``MARKER_LIFETIME_NS``) unless
the next array replaces them, so markers that stop coming vanish.

Everything streams: two time steps of frames (the one written and the next, whose
stamp bounds the markers rows nearest to the first), one chunk of rows of the
markers (of the file, or of the reconstruction's spool: the recording is read once
to reconstruct, then once to export) and the trails (``trail_s`` of positions per
track in view) are held at a time, so memory does not grow with the session's
length. The output is written beside its path and renamed when complete
(:func:`mocaptools.files.atomic_path`).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import os
import struct
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple, Optional, Sequence

import numpy as np

from .errors import MocapError
from .files import atomic_path
from .points import MarkersFile, PointTable
from .progress import ProgressFn
from .recording import Recording
from .rig import Rig, RigCamera
from .rosmsg import HEADER_MSG, IMAGE_DEFINITION, IMAGE_SCHEMA, MSG_SEPARATOR, TIME_MSG, CdrWriter, encode_image

log = logging.getLogger(__name__)

__all__ = [
    "WORLD_FRAME",
    "MARKERS_TOPIC",
    "TF_SCHEMA",
    "CAMERA_INFO_SCHEMA",
    "MARKER_ARRAY_SCHEMA",
    "IMAGE_ANNOTATIONS_SCHEMA",
    "CameraFrames",
    "Transform",
    "Marker",
    "CircleAnnotation",
    "PointsAnnotation",
    "TextAnnotation",
    "ViewExportSummary",
    "camera_frames",
    "camera_topics",
    "static_transforms",
    "stage_transforms",
    "track_color",
    "message_definition",
    "encode_tf_message",
    "encode_camera_info",
    "encode_marker_array",
    "encode_image_annotations",
    "offered_qos_profiles",
    "export_view",
]

WORLD_FRAME = "world"
MARKERS_TOPIC = "/markers"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"

TF_SCHEMA = "tf2_msgs/msg/TFMessage"
CAMERA_INFO_SCHEMA = "sensor_msgs/msg/CameraInfo"
MARKER_ARRAY_SCHEMA = "visualization_msgs/msg/MarkerArray"
IMAGE_ANNOTATIONS_SCHEMA = "foxglove_msgs/msg/ImageAnnotations"


# ----------------------------------------------------------------------------- definitions

_XYZ = "float64 x\nfloat64 y\nfloat64 z\n"
_RGBA64 = "float64 r\nfloat64 g\nfloat64 b\nfloat64 a\n"

# The .msg texts of ROS 2 Humble / Jazzy (comments dropped; Header and Time as rosmsg.py
# stores them) and of foxglove_msgs 3.2.5 and later (foxglove-sdk's ros/src/foxglove_msgs/ros2,
# where ImageAnnotations starts with a timestamp and it and every annotation end with a
# KeyValuePair[] metadata). Type names are fully qualified.
_MSG = {
    "builtin_interfaces/Time": TIME_MSG,
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": HEADER_MSG,
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    "geometry_msgs/Vector3": _XYZ,
    "geometry_msgs/Point": _XYZ,
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id # the frame id of the child frame\n"
        "geometry_msgs/Transform transform\n"
    ),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\n"
        "uint32 height\nuint32 width\n"
        "string distortion_model\n"
        "float64[] d\n"
        "float64[9]  k # 3x3 row-major matrix\n"
        "float64[9]  r # 3x3 row-major matrix\n"
        "float64[12] p # 3x4 row-major matrix\n"
        "uint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi\n"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "visualization_msgs/UVCoordinate": "float32 u\nfloat32 v\n",
    "visualization_msgs/MeshFile": "string filename\nuint8[] data\n",
    "visualization_msgs/Marker": (
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n"
        "int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n"
        "int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n"
        "int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n"
        "std_msgs/Header header\n"
        "string ns\n"
        "int32 id\n"
        "int32 type\n"
        "int32 action\n"
        "geometry_msgs/Pose pose\n"
        "geometry_msgs/Vector3 scale\n"
        "std_msgs/ColorRGBA color\n"
        "builtin_interfaces/Duration lifetime\n"
        "bool frame_locked\n"
        "geometry_msgs/Point[] points\n"
        "std_msgs/ColorRGBA[] colors\n"
        "string texture_resource\n"
        "sensor_msgs/CompressedImage texture\n"
        "visualization_msgs/UVCoordinate[] uv_coordinates\n"
        "string text\n"
        "string mesh_resource\n"
        "visualization_msgs/MeshFile mesh_file\n"
        "bool mesh_use_embedded_materials\n"
    ),
    "visualization_msgs/MarkerArray": "visualization_msgs/Marker[] markers\n",
    "foxglove_msgs/Color": _RGBA64,
    "foxglove_msgs/Point2": "float64 x\nfloat64 y\n",
    "foxglove_msgs/KeyValuePair": "string key\nstring value\n",
    "foxglove_msgs/CircleAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "foxglove_msgs/Point2 position\n"
        "float64 diameter\n"
        "float64 thickness\n"
        "foxglove_msgs/Color fill_color\n"
        "foxglove_msgs/Color outline_color\n"
        "foxglove_msgs/KeyValuePair[] metadata\n"
    ),
    "foxglove_msgs/PointsAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "uint8 UNKNOWN=0\nuint8 POINTS=1\nuint8 LINE_LOOP=2\nuint8 LINE_STRIP=3\nuint8 LINE_LIST=4\n"
        "uint8 type\n"
        "foxglove_msgs/Point2[] points\n"
        "foxglove_msgs/Color outline_color\n"
        "foxglove_msgs/Color[] outline_colors\n"
        "foxglove_msgs/Color fill_color\n"
        "float64 thickness\n"
        "foxglove_msgs/KeyValuePair[] metadata\n"
    ),
    "foxglove_msgs/TextAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "foxglove_msgs/Point2 position\n"
        "string text\n"
        "float64 font_size\n"
        "foxglove_msgs/Color text_color\n"
        "foxglove_msgs/Color background_color\n"
        "foxglove_msgs/KeyValuePair[] metadata\n"
    ),
    "foxglove_msgs/ImageAnnotations": (
        "builtin_interfaces/Time timestamp\n"
        "foxglove_msgs/CircleAnnotation[] circles\n"
        "foxglove_msgs/PointsAnnotation[] points\n"
        "foxglove_msgs/TextAnnotation[] texts\n"
        "foxglove_msgs/KeyValuePair[] metadata\n"
    ),
}


def _dependencies(name: str) -> list[str]:
    """The complex field types of a message, in order of first use."""
    out = []
    for line in _MSG[name].splitlines():
        words = line.split("#", 1)[0].split()
        if len(words) < 2 or "=" in line.split("#", 1)[0]:
            continue
        kind = words[0].split("[", 1)[0]
        if "/" in kind and kind not in out:
            out.append(kind)
    return out


def message_definition(schema_name: str) -> str:
    """The concatenated message definition of a schema, as ``ros2 bag record`` stores it.

    The message's own text, then every type it depends on (depth first, each once)
    after a line of 80 ``=`` and ``MSG: package/Type``.

    Parameters
    ----------
    schema_name : str
        For example ``tf2_msgs/msg/TFMessage``; ``sensor_msgs/msg/Image`` too.

    Raises
    ------
    MocapError
        For a type this module does not write.
    """
    if schema_name == IMAGE_SCHEMA:
        return IMAGE_DEFINITION
    short = schema_name.replace("/msg/", "/")
    if short not in _MSG:
        known = ", ".join(sorted(n.replace("/", "/msg/", 1) for n in _MSG))
        raise MocapError(f"Expected one of the message types {known}, got {schema_name!r}.")
    order: list[str] = []

    def visit(name: str) -> None:
        for dep in _dependencies(name):
            if dep not in order and dep != short:
                order.append(dep)
                visit(dep)

    visit(short)
    return _MSG[short] + "".join(MSG_SEPARATOR + f"MSG: {dep}\n" + _MSG[dep] for dep in order)


# ----------------------------------------------------------------------------- CDR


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
        return bytes(self.buf)


def _sec_nanosec(stamp_ns: int) -> tuple[int, int]:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise MocapError(f"Expected a stamp within the int32 seconds range of ROS time, got {stamp_ns} ns.")
    return sec, nanosec


# ----------------------------------------------------------------------------- frames


class CameraFrames(NamedTuple):
    """The tf frame ids of one camera, from the world down to its optical frame."""

    base: str
    pan: str
    tilt: str
    optical: str


def camera_frames(camera_id: str) -> CameraFrames:
    """``<cam>_base``, ``<cam>_pan``, ``<cam>_tilt`` and ``<cam>_optical``."""
    return CameraFrames(f"{camera_id}_base", f"{camera_id}_pan", f"{camera_id}_tilt", f"{camera_id}_optical")


class _Topics(NamedTuple):
    image: str
    camera_info: str
    detections: str


def camera_topics(camera: RigCamera) -> _Topics:
    """A camera's topics in the export: ``(image, camera_info, detections)``.

    The image keeps its recorded topic (``image_topic`` of the rig); the others are
    ``/<cam>/camera_info`` and ``/<cam>/detections``.
    """
    return _Topics(camera.image_topic, f"/{camera.id}/camera_info", f"/{camera.id}/detections")


@dataclass(frozen=True, eq=False)
class Transform:
    """One ``geometry_msgs/msg/TransformStamped``: ``p_parent = R(rotation) @ p_child + translation``.

    Attributes
    ----------
    stamp_ns : int
    parent, child : str
        ``header.frame_id`` and ``child_frame_id``.
    translation : ndarray, shape (3,)
        Metres; the child's origin in the parent frame.
    rotation_xyzw : ndarray, shape (4,)
        Unit quaternion ``(x, y, z, w)``.
    """

    stamp_ns: int
    parent: str
    child: str
    translation: np.ndarray
    rotation_xyzw: np.ndarray


def _quaternion_about(direction: np.ndarray, angle_rad: float) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` of the rotation by ``angle_rad`` about unit ``direction``."""
    half = 0.5 * float(angle_rad)
    return np.array([*(np.asarray(direction, float) * math.sin(half)), math.cos(half)])


def _quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Quaternion ``(x, y, z, w)``, ``w >= 0``, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    k = int(np.argmax([trace, R[0, 0], R[1, 1], R[2, 2]]))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


_IDENTITY_XYZW = np.array([0.0, 0.0, 0.0, 1.0])


def static_transforms(camera: RigCamera, stamp_ns: int = 0) -> list[Transform]:
    """The two fixed links of a camera: ``world -> <cam>_base`` and ``<cam>_tilt -> <cam>_optical``.

    ``<cam>_base`` is at the pan axis's point with the world's orientation;
    ``tilt_from_optical`` is ``T(-tilt.point) · world_from_cam_home``.
    """
    frames = camera_frames(camera.id)
    stage = camera.stage
    return [
        Transform(int(stamp_ns), WORLD_FRAME, frames.base, stage.pan_axis.point.copy(), _IDENTITY_XYZW.copy()),
        Transform(int(stamp_ns), frames.tilt, frames.optical,
                  np.asarray(stage.t_world_cam_home, float) - stage.tilt_axis.point,
                  _quaternion_from_matrix(stage.R_world_cam_home)),
    ]


def stage_transforms(camera: RigCamera, stamp_ns: int, pan_rad: float, tilt_rad: float) -> list[Transform]:
    """The two moving links of a camera at given angles (joint scale already applied).

    ``<cam>_base -> <cam>_pan``: the rotation by ``pan_rad`` about the pan axis's
    direction; ``<cam>_pan -> <cam>_tilt``: the tilt axis's point (relative to the
    pan axis's) and the rotation by ``tilt_rad`` about its direction. Composed with
    :func:`static_transforms` they give :meth:`RigCamera.world_from_cam`.
    """
    frames = camera_frames(camera.id)
    stage = camera.stage
    return [
        Transform(int(stamp_ns), frames.base, frames.pan, np.zeros(3),
                  _quaternion_about(stage.pan_axis.direction, pan_rad)),
        Transform(int(stamp_ns), frames.pan, frames.tilt, stage.tilt_axis.point - stage.pan_axis.point,
                  _quaternion_about(stage.tilt_axis.direction, tilt_rad)),
    ]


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
        out.f64(*np.asarray(tf.translation, float).reshape(3), *np.asarray(tf.rotation_xyzw, float).reshape(4))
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


def encode_camera_info(stamp_ns: int, camera: RigCamera, frame_id: str | None = None) -> bytes:
    """Serialise a camera's ``sensor_msgs/msg/CameraInfo`` as CDR.

    ``k`` is the rig's camera matrix, ``d`` its distortion coefficients as the rig
    gives them (:func:`camera_info_distortion`), ``r`` the identity, ``p`` ``[K | 0]``;
    binning and ROI zero (the whole image at full resolution).

    Parameters
    ----------
    stamp_ns : int
        Header stamp.
    camera : RigCamera
    frame_id : str, optional
        Default the camera's optical frame, ``<cam>_optical``.
    """
    intr = camera.intrinsics
    K = intr.matrix
    P = np.hstack([K, np.zeros((3, 1))])
    out = _Cdr()
    out.header(stamp_ns, camera_frames(camera.id).optical if frame_id is None else frame_id)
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

ARROW, CUBE, SPHERE, CYLINDER, LINE_STRIP, LINE_LIST, CUBE_LIST, SPHERE_LIST, POINTS = range(9)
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
    position : ndarray, shape (3,)
        ``pose.position``, metres (the orientation is the identity).
    scale : ndarray, shape (3,)
        Sphere diameters, or the line width in ``scale[0]``.
    color_rgba : ndarray, shape (4,)
        In [0, 1].
    points : ndarray, shape (n, 3)
        Vertices of a line strip, in ``frame_id``.
    lifetime_ns : int
        0: until deleted.
    """

    stamp_ns: int
    frame_id: str = WORLD_FRAME
    ns: str = ""
    id: int = 0
    type: int = SPHERE
    action: int = ADD
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    color_rgba: np.ndarray = field(default_factory=lambda: np.ones(4))
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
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
        buf += _MARKER_BODY.pack(*np.asarray(m.position, float).reshape(3), *_IDENTITY_XYZW,
                                 *np.asarray(m.scale, float).reshape(3), *np.asarray(m.color_rgba, float).reshape(4),
                                 *_sec_nanosec(m.lifetime_ns), 0)
        out.f64_rows(np.asarray(m.points, float).reshape(-1, 3))
        out.u32(0)                                      # colors
        buf += _MARKER_TAIL                             # texture_resource .. mesh_use_embedded_materials
    return out.bytes_of()


def track_color(track_id: int) -> np.ndarray:
    """A colour per track id, ``(r, g, b, a)`` in [0, 1]: hues a golden angle apart.

    Parameters
    ----------
    track_id : int

    Returns
    -------
    ndarray, shape (4,)
    """
    import colorsys

    hue = (int(track_id) * 0.618033988749895) % 1.0
    return np.array([*colorsys.hsv_to_rgb(hue, 0.75, 0.95), 1.0])


# ----------------------------------------------------------------------------- annotations


KeyValues = Sequence[tuple[str, str]]
"""``foxglove_msgs/msg/KeyValuePair[]`` as ``(key, value)`` string pairs, keys unique."""


@dataclass(frozen=True, eq=False)
class CircleAnnotation:
    """A ``foxglove_msgs/msg/CircleAnnotation``; ``position_px`` in Foxglove pixels (corner origin)."""

    stamp_ns: int
    position_px: np.ndarray
    diameter_px: float
    thickness_px: float = 1.5
    fill_rgba: np.ndarray = field(default_factory=lambda: np.zeros(4))
    outline_rgba: np.ndarray = field(default_factory=lambda: np.array([0.2, 1.0, 0.3, 1.0]))
    metadata: KeyValues = ()


@dataclass(frozen=True, eq=False)
class PointsAnnotation:
    """A ``foxglove_msgs/msg/PointsAnnotation``; ``points_px`` shape (n, 2), Foxglove pixels.

    ``type``: 1 points, 2 line loop, 3 line strip, 4 line list.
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
    """A ``foxglove_msgs/msg/TextAnnotation``; ``position_px`` is the bottom-left of the text."""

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


def _annotations_metadata(cam_id: str, frame, n_blobs: int, n_markers: int) -> KeyValues:
    """The ``metadata`` of a camera's ImageAnnotations: what its caption says, in full precision."""
    return (("camera", cam_id), ("blobs", str(n_blobs)), ("markers", str(n_markers)),
            ("pan_rad", repr(float(frame.pan_rad))), ("tilt_rad", repr(float(frame.tilt_rad))))


# ----------------------------------------------------------------------------- marker sources


class _Group(NamedTuple):
    """The markers of one time step: stamp, track ids (n,), positions (n, 3), world frame, metres."""

    t_ns: int
    ids: np.ndarray
    xyz: np.ndarray


class _MarkerSteps:
    """Point tables in time order, grouped by ``time_ns``: the markers of one time step
    at a time (a time step may straddle two tables). Tables without tracks are
    linked into tracks here (:class:`mocaptools.tracking.Tracker`)."""

    ids_from = "track"

    def __init__(self, tables: Iterable[PointTable]):
        self._tracker = None
        self._groups = self._iter_groups(iter(tables))
        self._next: _Group | None = next(self._groups, None)

    def _iter_groups(self, tables: Iterator[PointTable]) -> Iterator[_Group]:
        held = None            # (t, xyz, ids) of the rows of the last stamp seen, which may go on
        frame = 0
        for table in tables:
            if not len(table):
                continue
            t, xyz, ids = table.time_ns, table.markers_world, table.track
            if held is not None:
                t = np.concatenate([held[0], t])
                xyz = np.concatenate([held[1], xyz])
                ids = None if ids is None else np.concatenate([held[2], ids])
            starts = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])
            ends = np.r_[starts[1:], len(t)]
            for s, e in zip(starts[:-1].tolist(), ends[:-1].tolist()):
                yield self._group(int(t[s]), xyz[s:e], None if ids is None else ids[s:e], frame)
                frame += 1
            s = int(starts[-1])
            held = (t[s:], xyz[s:], None if ids is None else ids[s:])
        if held is not None:
            yield self._group(int(held[0][0]), held[1], held[2], frame)

    def _group(self, t_ns: int, xyz: np.ndarray, ids: np.ndarray | None, frame: int) -> _Group:
        if ids is None:
            if self._tracker is None:
                from .tracking import Tracker

                self._tracker = Tracker()
            ids = self._tracker.update(frame, t_ns, xyz)
        return _Group(t_ns, np.asarray(ids, np.int64), np.asarray(xyz, float))

    def take(self, before_ns: float) -> list[_Group]:
        """The groups not yet taken whose stamp is before ``before_ns``."""
        out = []
        while self._next is not None and self._next.t_ns < before_ns:
            out.append(self._next)
            self._next = next(self._groups, None)
        return out


class _MarkersFile(_MarkerSteps):
    """The rows of a markers file (:class:`mocaptools.points.MarkersFile`), streamed
    in chunks and grouped by ``time_ns``."""

    _CHUNK_ROWS = MarkersFile.CHUNK_ROWS

    def __init__(self, path):
        self._file = MarkersFile(path, chunk_rows=self._CHUNK_ROWS)
        self.path = self._file.path
        self.ids_from = self._file.track_source or "linked here"
        super().__init__(self._file)

    @property
    def n_rows(self) -> int:
        return self._file.n_rows

    def close(self) -> None:
        self._file.close()

    @property
    def t_range(self) -> tuple[int, int] | None:
        return self._file.t_range_ns


def _reconstructed(recording: Recording, rig: Rig, output: Path, min_views: int, gate_px: float,
                   scratch) -> _MarkerSteps:
    """The points of ``mocap reconstruct`` (:func:`mocaptools.reconstruction.reconstruct_points`:
    the fixed reflections of the room left out, no gap filling), to the micrometre as its
    markers CSV holds them; the reconstruction waits in a spool beside ``output``, which
    ``scratch`` (an ExitStack) removes when it closes. The recording is read here, whole,
    before the export's own pass over it."""
    from .files import check_output
    from .reconstruction import reconstruct_points

    check_output(output)
    points = scratch.enter_context(reconstruct_points(recording, rig, min_views=min_views, gate_px=gate_px,
                                                      spool_dir=output.parent))
    return _MarkerSteps(table.to_micrometres() for table in points)


class _Trails:
    """The last ``trail_ns`` of positions of every track, for LINE_STRIP trails."""

    def __init__(self, trail_ns: int):
        self.trail_ns = int(trail_ns)
        self.tracks: dict[int, deque] = {}

    def update(self, group: _Group) -> dict[int, np.ndarray]:
        """Add a group; the trails, shape (k, 3) with k >= 2, of the tracks in it."""
        if self.trail_ns <= 0:
            return {}
        oldest = group.t_ns - self.trail_ns
        for i, p in zip(group.ids.tolist(), group.xyz):
            self.tracks.setdefault(i, deque()).append((group.t_ns, p))
        for i in list(self.tracks):
            trail = self.tracks[i]
            while trail and trail[0][0] < oldest:
                trail.popleft()
            if not trail:
                del self.tracks[i]
        out = {}
        for i in group.ids.tolist():
            trail = self.tracks.get(i)
            if trail is not None and len(trail) >= 2:
                out[i] = np.array([p for _, p in trail])
        return out


MARKER_DIAMETER_M = 0.03
TRAIL_WIDTH_M = 0.006
#: Spheres and trails disappear this long after their stamp unless a newer array replaces them
#: (every array starts with DELETEALL), so markers that stop coming do not linger.
MARKER_LIFETIME_NS = 100_000_000


def _markers_message(group: _Group, trails: dict[int, np.ndarray]) -> bytes:
    markers = [Marker(group.t_ns, action=DELETEALL)]
    for i, p in zip(group.ids.tolist(), group.xyz):
        markers.append(Marker(group.t_ns, ns="markers", id=i & 0x7FFFFFFF, type=SPHERE, position=p,
                              scale=np.full(3, MARKER_DIAMETER_M), color_rgba=track_color(i),
                              lifetime_ns=MARKER_LIFETIME_NS))
    for i, points in trails.items():
        color = track_color(i)
        color[3] = 0.8
        markers.append(Marker(group.t_ns, ns="trails", id=i & 0x7FFFFFFF, type=LINE_STRIP,
                              scale=np.array([TRAIL_WIDTH_M, 0.0, 0.0]), color_rgba=color, points=points,
                              lifetime_ns=MARKER_LIFETIME_NS))
    return encode_marker_array(markers)


# ----------------------------------------------------------------------------- QoS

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


# ----------------------------------------------------------------------------- export


@dataclass
class ViewExportSummary:
    """What :func:`export_view` wrote."""

    output: str
    n_cameras: int = 0
    n_steps: int = 0
    n_frames: int = 0
    n_detections: int = 0
    n_marker_steps: int = 0
    n_markers: int = 0
    n_messages: int = 0
    markers_source: str = ""
    with_images: bool = False
    duration_s: float = 0.0
    wall_s: float = 0.0
    truncation: Optional[str] = None
    topics: list = field(default_factory=list)

    def __str__(self) -> str:
        text = (f"{self.output}: {self.n_frames} frames of {self.n_cameras} cameras in {self.n_steps} time steps "
                f"({self.duration_s:.2f} s of recording){', images included' if self.with_images else ''}, "
                f"{self.n_detections} detections, {self.n_markers} markers in {self.n_marker_steps} time steps "
                f"({self.markers_source}); {self.n_messages} messages; {self.wall_s:.1f} s wall")
        if self.truncation:
            text += f"\nwarning: {self.truncation}; exported the complete part"
        return text


class _Out:
    """The MCAP writer: schemas and channels on first use, sequence numbers per channel."""

    def __init__(self, stream, compression: str):
        from mcap.writer import CompressionType, Writer

        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self.writer = Writer(stream, chunk_size=1 << 20, compression=kind[compression])
        from . import __version__

        self.writer.start(profile="ros2", library=f"mocaptools {__version__} viewexport")
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, list[int]] = {}
        self.n = 0

    def write(self, topic: str, schema: str, data: bytes, stamp_ns: int) -> None:
        channel = self.channels.get(topic)
        if channel is None:
            sid = self.schemas.get(schema)
            if sid is None:
                sid = self.writer.register_schema(schema, "ros2msg", message_definition(schema).encode())
                self.schemas[schema] = sid
            qos = {"offered_qos_profiles": offered_qos_profiles(topic)}
            channel = self.channels[topic] = [self.writer.register_channel(topic, "cdr", sid, qos), 0]
        self.writer.add_message(channel[0], int(stamp_ns), data, int(stamp_ns), channel[1])
        channel[1] += 1
        self.n += 1


def _check_paths(recording: Recording, inputs: Sequence, output: Path) -> None:
    try:
        target = output.resolve()
    except OSError as exc:
        raise MocapError(f"{output}: cannot use as the output: {exc}") from None
    for given in inputs:
        if given is not None and Path(given).exists() and Path(given).resolve() == target:
            raise MocapError(f"{output}: the output would overwrite an input; choose another -o.")
    if recording.path.resolve() == target:
        raise MocapError(f"{output}: the output would overwrite the recording; choose another -o.")
    if output.is_dir():
        raise MocapError(f"{output}: expected an output file, got a folder.")
    if not output.parent.is_dir():
        raise MocapError(f"{output}: the folder {output.parent} does not exist.")


def _seen(cam: RigCamera, points_world: np.ndarray, pan_rad: float, tilt_rad: float,
          field_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`RigCamera.sees` with the camera's field radius computed once."""
    from .camera import project

    R_cam_world, t_cam_world = cam.stage.cam_from_world(pan_rad, tilt_rad)
    points_cam = points_world @ R_cam_world.T + t_cam_world
    uv = project(points_cam, cam.intrinsics)
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.hypot(points_cam[:, 0], points_cam[:, 1]) / z
    return uv, (z > 0) & (radius < field_radius) & cam.in_image(uv)


def _cell(stamp: int, previous: Optional[int], following: Optional[int]) -> tuple[int, int]:
    """The stamps nearer to ``stamp`` than to the neighbouring time steps: ``[lo, hi)``, integer ns.

    At the ends of the session the cell is as wide on the open side as on the other
    (5 ms either side for a single time step).
    """
    before = None if previous is None else (stamp - previous) // 2
    after = None if following is None else (following - stamp + 1) // 2
    if before is None:
        before = after if after is not None else 5_000_000
    if after is None:
        after = before
    return stamp - before, stamp + after


def export_view(recording_path, rig, output, *, markers_path=None, with_images: bool = False,
                trail_s: float = 0.5, min_views: int = 3, gate_px: float = 1.0, compression: str = "zstd",
                progress: ProgressFn = None) -> ViewExportSummary:
    """Export a session as an MCAP for Foxglove and ROS 2 tools (see the module docstring).

    Parameters
    ----------
    recording_path : str or Path
        The recording (a ``.mcap`` file or a rosbag2 folder).
    rig : Rig, or str or Path of a rig file
        The rig whose kinematics and intrinsics give the poses and camera infos
        (normally the calibrated one); every camera must be in the recording.
    output : str or Path
        The ``.mcap`` to write; it appears whole or not at all.
    markers_path : str or Path, optional
        A markers CSV (``time_ns``, ``x``, ``y``, ``z``, optional ``track`` or
        ``marker``) in time order. Default: reconstruct the markers on the fly.
    with_images : bool
        Also copy the frames (``sensor_msgs/msg/Image``, ``mono8``, on their
        recorded topics, ``frame_id`` the optical frame, pixels unchanged).
    trail_s : float
        Length of the marker trails, seconds (0: none).
    min_views, gate_px : int, float
        For the reconstruction on the fly (as ``mocap reconstruct``).
    compression : {"zstd", "lz4", "none"}
        Chunk compression of the output.
    progress : callable, optional
        ``progress(done, total)``, with ``total`` 1000 (parts per thousand of the
        recording's time span) or 0 when the span is unknown (``done`` then counts
        time steps).

    Returns
    -------
    ViewExportSummary

    Raises
    ------
    MocapError
        On an unreadable or unusable recording, rig or markers file (for example a
        rig camera missing from the recording, markers out of time order or outside
        the recording's time steps), or an output that would overwrite an input.
    """
    started = time.perf_counter()
    output = Path(output)
    if compression not in ("zstd", "lz4", "none"):
        raise MocapError(f"Expected compression 'zstd', 'lz4' or 'none', got {compression!r}.")
    if not (isinstance(trail_s, (int, float)) and math.isfinite(trail_s) and trail_s >= 0):
        raise MocapError(f"Expected `trail_s` >= 0 seconds, got {trail_s!r}.")
    recording = Recording(recording_path)
    rig_path = None
    if not isinstance(rig, Rig):
        from .rig import load_rig

        rig_path, rig = rig, load_rig(rig)
    _check_paths(recording, [markers_path, rig_path], output)
    rig.check_recorded(recording.cameras, str(recording.path))
    with contextlib.ExitStack() as scratch:      # the markers file, or the reconstruction and its spool
        if markers_path is None:
            if len(rig) < min_views:
                raise MocapError(f"the rig has {len(rig)} camera(s), fewer than min_views = {min_views}: no marker "
                                 f"could be reconstructed; give --markers or a smaller --min-views.")
            markers = _reconstructed(recording, rig, output, min_views, gate_px, scratch)
            source = f"reconstructed here, min_views {min_views}"
        else:
            markers = _MarkersFile(markers_path)
            scratch.callback(markers.close)
            source = f"from {markers_path}, tracks from {markers.ids_from}"
        summary = ViewExportSummary(str(output), n_cameras=len(rig), markers_source=source, with_images=with_images)
        view = _StepMessages(rig, markers, summary, trail_s=trail_s, with_images=with_images)
        with atomic_path(output) as tmp:
            with open(tmp, "wb") as stream:
                out = _Out(stream, compression)
                _write_steps(out, recording, rig, view, progress)
                if markers_path is not None and view.matched == 0:
                    have = markers.t_range
                    rows = (f"its {markers.n_rows} rows span {have[0]} to {have[1]} ns" if have
                            else "it has no rows")
                    raise MocapError(f"{markers.path}: no markers row lies at a time step of {recording.path} "
                                     f"(the steps span {view.first_ns} to {view.last_ns} ns; {rows}).")
                out.writer.add_metadata("mocaptools_export", {
                    "recording": os.path.basename(str(recording.path)), "markers": source,
                    "with_images": str(bool(with_images)).lower(), "trail_s": repr(float(trail_s))})
                out.writer.finish()
                stream.flush()
                os.fsync(stream.fileno())
            if progress is not None:
                span = recording.time_span_ns()
                if span is not None and span[1] > span[0]:
                    progress(1000, 1000)
                else:
                    progress(summary.n_steps, 0)
    summary.n_messages = out.n
    summary.topics = sorted(out.channels)
    summary.truncation = str(recording.truncation) if recording.truncation else None
    summary.duration_s = (view.last_ns - view.first_ns) / 1e9
    summary.wall_s = time.perf_counter() - started
    return summary


def _write_steps(out: _Out, recording: Recording, rig: Rig, view: "_StepMessages", progress: ProgressFn) -> None:
    """Every time step's messages, in order of their stamps within each step."""
    span = recording.time_span_ns()
    steps = recording.steps(list(rig))
    current = next(steps, None)
    if current is None:
        raise MocapError(f"{recording.path}: no time step holds frames of the rig's cameras.")
    previous = None
    for following in itertools.chain(steps, [None]):
        for stamp, topic, schema, data in view.messages(current, previous,
                                                        None if following is None else following.stamp_ns):
            out.write(topic, schema, data, stamp)
        if progress is not None and view.summary.n_steps % 8 == 1:
            if span is not None and span[1] > span[0]:
                done = round(1000 * (current.stamp_ns - span[0]) / (span[1] - span[0]))
                progress(min(max(done, 0), 1000), 1000)
            else:
                progress(view.summary.n_steps, 0)
        previous, current = current.stamp_ns, following


class _StepMessages:
    """The messages of the export, one time step at a time (:meth:`messages`)."""

    def __init__(self, rig: Rig, markers: _MarkerSteps, summary: ViewExportSummary, *, trail_s: float,
                 with_images: bool):
        cams = list(rig)
        self.rig = rig
        self.markers = markers
        self.summary = summary
        self.with_images = with_images
        self.trails = _Trails(round(trail_s * 1e9))
        self.topics = {cam.id: camera_topics(cam) for cam in cams}
        self.statics = [tf for cam in cams for tf in static_transforms(cam)]
        self.field_radius = {cam.id: cam.field_radius() for cam in cams}
        self.first_ns: Optional[int] = None
        self.last_ns: Optional[int] = None
        #: Time steps whose cell holds a markers group.
        self.matched = 0

    def messages(self, step, previous: Optional[int], following: Optional[int]) -> list:
        """``(stamp_ns, topic, schema, data)`` of one time step, and of the markers groups
        that come before the next, sorted by stamp."""
        from .detection import detect

        batch = []
        if self.first_ns is None:
            first = self.first_ns = min(f.stamp_ns for f in step.frames.values())
            batch.append((first, TF_STATIC_TOPIC, TF_SCHEMA,
                          encode_tf_message([replace(tf, stamp_ns=first) for tf in self.statics])))
        self.last_ns = step.stamp_ns
        lo, hi = _cell(step.stamp_ns, previous, following)
        detections = {cam_id: detect(frame.image) for cam_id, frame in step.frames.items()}
        groups = self.markers.take(math.inf if following is None else hi)
        inside = [g for g in groups if lo <= g.t_ns < hi]
        here = min(inside, key=lambda g: abs(g.t_ns - step.stamp_ns)) if inside else None
        self.matched += here is not None
        for group in groups:
            batch.append((group.t_ns, MARKERS_TOPIC, MARKER_ARRAY_SCHEMA,
                          _markers_message(group, self.trails.update(group))))
            self.summary.n_marker_steps += 1
            self.summary.n_markers += len(group.ids)
        for cam_id, frame in step.frames.items():
            batch += self._frame_messages(cam_id, frame, detections[cam_id], here)
        self.summary.n_steps += 1
        batch.sort(key=lambda m: m[0])
        return batch

    def _frame_messages(self, cam_id: str, frame, blobs, here: Optional[_Group]) -> list:
        """A frame's transforms, camera info, annotations (with the markers ``here``
        reprojected) and, with images, its image."""
        cam = self.rig[cam_id]
        t = frame.stamp_ns
        topics = self.topics[cam_id]
        batch = [(t, TF_TOPIC, TF_SCHEMA, encode_tf_message(stage_transforms(cam, t, frame.pan_rad, frame.tilt_rad))),
                 (t, topics.camera_info, CAMERA_INFO_SCHEMA, encode_camera_info(t, cam))]
        circles = [CircleAnnotation(t, uv + 0.5, max(8.0, 6.0 * float(s))) for uv, s in zip(blobs.uv_px, blobs.size_px)]
        points = []
        n_seen = 0
        if here is not None and len(here.xyz):
            uv, seen = _seen(cam, here.xyz, frame.pan_rad, frame.tilt_rad, self.field_radius[cam_id])
            n_seen = int(seen.sum())
            if n_seen:
                points.append(PointsAnnotation(t, uv[seen] + 0.5, metadata=(("markers_time_ns", str(here.t_ns)),)))
        caption = (f"{cam_id}  {len(blobs)} blobs, {n_seen} markers  pan {math.degrees(frame.pan_rad):.1f} deg  "
                   f"tilt {math.degrees(frame.tilt_rad):.1f} deg")
        texts = [TextAnnotation(t, np.array([6.0, 18.0]), caption)]
        batch.append((t, topics.detections, IMAGE_ANNOTATIONS_SCHEMA,
                      encode_image_annotations(circles, points, texts, stamp_ns=t,
                                               metadata=_annotations_metadata(cam_id, frame, len(blobs), n_seen))))
        if self.with_images:
            batch.append((t, topics.image, IMAGE_SCHEMA,
                          encode_image(t, frame.image, frame_id=camera_frames(cam_id).optical)))
        self.summary.n_frames += 1
        self.summary.n_detections += len(blobs)
        return batch
