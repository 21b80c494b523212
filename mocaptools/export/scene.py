"""What the export shows, in ROS 2 terms: each camera's tf tree, its topics, the markers.

This module owns the scene of the export: the tf frames of a camera
(:func:`camera_frames`: ``<cam>_base``, ``<cam>_pan``, ``<cam>_tilt``,
``<cam>_optical``) and the transforms between them (:func:`static_transforms`,
:func:`stage_transforms`), the topics of a camera (:func:`camera_topics`), the
markers as spheres and trails (:func:`marker_array`, :class:`Trails`, one colour
per track: :func:`track_color`), and the annotations of a camera's frame: its
blobs, the markers it sees and a caption (:func:`image_annotations`). The
messages themselves are encoded by :mod:`mocaptools.export.messages`.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from ..rig import RigCamera
from .markers import MarkerGroup
from .messages import (
    DELETEALL,
    IDENTITY_XYZW,
    LINE_STRIP,
    SPHERE,
    CircleAnnotation,
    KeyValues,
    Marker,
    PointsAnnotation,
    TextAnnotation,
    Transform,
    encode_image_annotations,
    encode_marker_array,
)

__all__ = [
    "WORLD_FRAME", "MARKERS_TOPIC", "TF_TOPIC", "TF_STATIC_TOPIC", "MARKER_DIAMETER_M", "TRAIL_WIDTH_M",
    "MARKER_LIFETIME_NS", "CameraFrames", "CameraTopics", "camera_frames", "camera_topics", "static_transforms",
    "stage_transforms", "track_color", "Trails", "marker_array", "visible_markers", "image_annotations",
]

WORLD_FRAME = "world"
MARKERS_TOPIC = "/markers"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"

MARKER_DIAMETER_M = 0.03
TRAIL_WIDTH_M = 0.006
#: Spheres and trails disappear this long after their stamp unless a newer array replaces them
#: (every array starts with DELETEALL), so markers that stop coming do not linger.
MARKER_LIFETIME_NS = 100_000_000


# ----------------------------------------------------------------------------- frames


class CameraFrames(NamedTuple):
    """The tf frame ids of one camera, from the world down to its optical frame.

    Attributes
    ----------
    base : str
        ``<cam>_base``, on the pan axis, with the world's orientation.
    pan : str
        ``<cam>_pan``, turning with the pan stage.
    tilt : str
        ``<cam>_tilt``, on the tilt axis, turning with the tilt stage.
    optical : str
        ``<cam>_optical``, the camera's OpenCV optical frame (x right, y down, z forward).
    """

    base: str
    pan: str
    tilt: str
    optical: str


def camera_frames(camera_id: str) -> CameraFrames:
    """``<cam>_base``, ``<cam>_pan``, ``<cam>_tilt`` and ``<cam>_optical``.

    Parameters
    ----------
    camera_id : str

    Returns
    -------
    CameraFrames
    """
    return CameraFrames(f"{camera_id}_base", f"{camera_id}_pan", f"{camera_id}_tilt", f"{camera_id}_optical")


class CameraTopics(NamedTuple):
    """A camera's topics in the export.

    Attributes
    ----------
    image : str
        Its recorded image topic (``image_topic`` of the rig).
    camera_info : str
        ``/<cam>/camera_info``.
    detections : str
        ``/<cam>/detections``, the image annotations.
    """

    image: str
    camera_info: str
    detections: str


def camera_topics(camera: RigCamera) -> CameraTopics:
    """A camera's topics in the export: ``(image, camera_info, detections)``.

    Parameters
    ----------
    camera : RigCamera

    Returns
    -------
    CameraTopics
    """
    return CameraTopics(camera.image_topic, f"/{camera.id}/camera_info", f"/{camera.id}/detections")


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


def static_transforms(camera: RigCamera, stamp_ns: int = 0) -> list[Transform]:
    """The two fixed links of a camera: ``world -> <cam>_base`` and ``<cam>_tilt -> <cam>_optical``.

    ``<cam>_base`` is at the pan axis's point with the world's orientation;
    ``tilt_from_optical`` is ``T(-tilt.point) · world_from_cam_home``.

    Parameters
    ----------
    camera : RigCamera
    stamp_ns : int, default 0
        The transforms' stamp.

    Returns
    -------
    list of Transform, length 2
    """
    frames = camera_frames(camera.id)
    stage = camera.stage
    return [
        Transform(int(stamp_ns), WORLD_FRAME, frames.base, stage.pan_axis.point.copy(), IDENTITY_XYZW.copy()),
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

    Parameters
    ----------
    camera : RigCamera
    stamp_ns : int
        The transforms' stamp (the frame's).
    pan_rad, tilt_rad : float
        The stage's angles.

    Returns
    -------
    list of Transform, length 2
    """
    frames = camera_frames(camera.id)
    stage = camera.stage
    return [
        Transform(int(stamp_ns), frames.base, frames.pan, np.zeros(3),
                  _quaternion_about(stage.pan_axis.direction, pan_rad)),
        Transform(int(stamp_ns), frames.pan, frames.tilt, stage.tilt_axis.point - stage.pan_axis.point,
                  _quaternion_about(stage.tilt_axis.direction, tilt_rad)),
    ]


# ----------------------------------------------------------------------------- markers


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


class Trails:
    """The last ``trail_ns`` of positions of every track, for LINE_STRIP trails.

    Parameters
    ----------
    trail_ns : int
        Length of a trail, nanoseconds (0 or less: no trails).
    """

    def __init__(self, trail_ns: int):
        self.trail_ns = int(trail_ns)
        self.tracks: dict[int, deque] = {}

    def update(self, group: MarkerGroup) -> dict[int, np.ndarray]:
        """Add a time step's markers and return the trails of its tracks.

        Parameters
        ----------
        group : MarkerGroup

        Returns
        -------
        dict of int to ndarray, shape (k, 3)
            For each track of ``group`` with at least two positions (k >= 2) in the
            last ``trail_ns``: the positions, world frame, metres, oldest first.
        """
        if self.trail_ns <= 0:
            return {}
        oldest = group.time_ns - self.trail_ns
        for i, p in zip(group.track.tolist(), group.markers_world):
            self.tracks.setdefault(i, deque()).append((group.time_ns, p))
        for i in list(self.tracks):
            trail = self.tracks[i]
            while trail and trail[0][0] < oldest:
                trail.popleft()
            if not trail:
                del self.tracks[i]
        out = {}
        for i in group.track.tolist():
            trail = self.tracks.get(i)
            if trail is not None and len(trail) >= 2:
                out[i] = np.array([p for _, p in trail])
        return out


def marker_array(group: MarkerGroup, trails: dict[int, np.ndarray]) -> bytes:
    """The ``/markers`` message of a time step: DELETEALL, a sphere per marker, a trail per track.

    Parameters
    ----------
    group : MarkerGroup
        The markers of the time step.
    trails : dict of int to ndarray, shape (k, 3)
        :meth:`Trails.update` of ``group``.

    Returns
    -------
    bytes
        The CDR of the ``visualization_msgs/msg/MarkerArray``.
    """
    t = group.time_ns
    markers = [Marker(t, WORLD_FRAME, action=DELETEALL)]
    for i, p in zip(group.track.tolist(), group.markers_world):
        markers.append(Marker(t, WORLD_FRAME, ns="markers", id=i & 0x7FFFFFFF, type=SPHERE, position_m=p,
                              scale_m=np.full(3, MARKER_DIAMETER_M), color_rgba=track_color(i),
                              lifetime_ns=MARKER_LIFETIME_NS))
    for i, points_world in trails.items():
        color = track_color(i)
        color[3] = 0.8
        markers.append(Marker(t, WORLD_FRAME, ns="trails", id=i & 0x7FFFFFFF, type=LINE_STRIP,
                              scale_m=np.array([TRAIL_WIDTH_M, 0.0, 0.0]), color_rgba=color,
                              points_m=points_world, lifetime_ns=MARKER_LIFETIME_NS))
    return encode_marker_array(markers)


# ----------------------------------------------------------------------------- annotations


def visible_markers(camera: RigCamera, markers_world: np.ndarray, pan_rad: float, tilt_rad: float,
                    field_radius: float) -> np.ndarray:
    """The pixels of the markers a camera sees: :meth:`RigCamera.sees` with its field radius given.

    Parameters
    ----------
    camera : RigCamera
    markers_world : ndarray, shape (n, 3)
        Positions in the world frame, metres.
    pan_rad, tilt_rad : float
        The stage's angles.
    field_radius : float
        :meth:`RigCamera.field_radius`, computed once per camera.

    Returns
    -------
    ndarray, shape (k, 2)
        OpenCV pixels (origin at the centre of the top-left pixel) of the markers in
        front of the camera, within its field and inside its image, in their order.
    """
    from ..camera import project

    R_cam_world, t_cam_world = camera.stage.cam_from_world(pan_rad, tilt_rad)
    markers_cam = markers_world @ R_cam_world.T + t_cam_world
    uv_px = project(markers_cam, camera.intrinsics)
    z = markers_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.hypot(markers_cam[:, 0], markers_cam[:, 1]) / z
    seen = (z > 0) & (radius < field_radius) & camera.in_image(uv_px)
    return uv_px[seen]


def image_annotations(camera_id: str, frame, blobs, markers_uv_px: np.ndarray, markers_time_ns: int) -> bytes:
    """The ``/<cam>/detections`` message of a frame: its blobs, the markers it sees, a caption.

    Pixels go out in Foxglove's convention (origin at the top-left corner of the
    image): OpenCV pixels plus 0.5.

    Parameters
    ----------
    camera_id : str
    frame : mocaptools.timesteps.Frame
        The frame: ``stamp_ns``, ``pan_rad`` and ``tilt_rad`` are used.
    blobs : mocaptools.detection.Detections
        Its blobs: ``uv_px`` (n, 2) and ``size_px`` (n,).
    markers_uv_px : ndarray, shape (k, 2)
        The markers the camera sees (:func:`visible_markers`), OpenCV pixels.
    markers_time_ns : int
        The stamp of those markers (the annotation's ``markers_time_ns``).

    Returns
    -------
    bytes
        The CDR of the ``foxglove_msgs/msg/ImageAnnotations``.
    """
    t = frame.stamp_ns
    circles = [CircleAnnotation(t, uv + 0.5, max(8.0, 6.0 * float(s))) for uv, s in zip(blobs.uv_px, blobs.size_px)]
    n_seen = len(markers_uv_px)
    points = []
    if n_seen:
        points.append(PointsAnnotation(t, markers_uv_px + 0.5, metadata=(("markers_time_ns", str(markers_time_ns)),)))
    caption = (f"{camera_id}  {len(blobs)} blobs, {n_seen} markers  pan {math.degrees(frame.pan_rad):.1f} deg  "
               f"tilt {math.degrees(frame.tilt_rad):.1f} deg")
    texts = [TextAnnotation(t, np.array([6.0, 18.0]), caption)]
    return encode_image_annotations(circles, points, texts, stamp_ns=t,
                                    metadata=_annotations_metadata(camera_id, frame, len(blobs), n_seen))


def _annotations_metadata(camera_id: str, frame, n_blobs: int, n_markers: int) -> KeyValues:
    """The ``metadata`` of a camera's ImageAnnotations: what its caption says, in full precision."""
    return (("camera", camera_id), ("blobs", str(n_blobs)), ("markers", str(n_markers)),
            ("pan_rad", repr(float(frame.pan_rad))), ("tilt_rad", repr(float(frame.tilt_rad))))
