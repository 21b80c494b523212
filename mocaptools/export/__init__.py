"""``mocap export``: a session as an MCAP that Foxglove and ROS 2 tools open: poses, markers, detections.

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
  14-term model; :func:`~mocaptools.export.messages.camera_info_distortion`
  tells what ROS tools and Foxglove make of it);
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
(:func:`~mocaptools.export.writer.offered_qos_profiles`): reliable, ``/tf_static``
transient local (latched) and every other topic volatile, so ``ros2 bag play``
offers them as the live publishers did.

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
(:func:`~mocaptools.export.scene.track_color`); spheres and trails live 0.1 s
(:data:`~mocaptools.export.scene.MARKER_LIFETIME_NS`) unless the next array
replaces them, so markers that stop coming vanish.

Everything streams: two time steps of frames (the one written and the next, whose
stamp bounds the markers rows nearest to the first), one chunk of rows of the
markers (of the file, or of the reconstruction's spool: the recording is read once
to reconstruct, then once to export) and the trails (``trail_s`` of positions per
track in view) are held at a time, so memory does not grow with the session's
length. The output is written beside its path and renamed when complete
(:func:`mocaptools.files.atomic_path`).

The package: :func:`export_view` and :class:`ViewExportSummary` here;
:mod:`~mocaptools.export.schemas` (the message types and their definitions),
:mod:`~mocaptools.export.messages` (the records and their CDR),
:mod:`~mocaptools.export.scene` (the tf tree, topics, markers and annotations),
:mod:`~mocaptools.export.markers` (the markers, from a file or the reconstruction,
one time step at a time) and :mod:`~mocaptools.export.writer` (the MCAP and the
messages of each time step, in order).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

from ..errors import MocapError
from ..files import atomic_path
from ..progress import ProgressFn
from ..recording import Recording
from ..rig import Rig
from .markers import MarkersFileSteps, MarkerSteps, reconstructed_steps
from .writer import StepCounts, StepMessages, ViewWriter, write_steps

__all__ = ["ViewExportSummary", "export_view"]

_COMPRESSIONS = ("zstd", "lz4", "none")


@dataclass
class ViewExportSummary:
    """What :func:`export_view` wrote.

    Attributes
    ----------
    output : str
        The file written.
    n_cameras, n_steps, n_frames, n_detections : int
        Cameras of the rig; time steps, frames and detected blobs exported.
    n_marker_steps, n_markers : int
        Markers arrays written and the markers in them.
    n_messages : int
        Messages in the file.
    markers_source : str
        Where the markers came from (the file, or the reconstruction and its ``min_views``).
    with_images : bool
        Whether the frames were copied.
    duration_s : float
        Time from the first frame to the last time step, seconds of recording.
    wall_s : float
        How long the export took, seconds.
    truncation : str or None
        How the recording was cut short, if it was (the complete part is exported).
    topics : list of str
        The topics of the file, sorted.
    """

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


def export_view(recording_path, rig, output, *, markers_path=None, with_images: bool = False,
                trail_s: float = 0.5, min_views: int = 3, gate_px: float = 1.0, compression: str = "zstd",
                progress: ProgressFn = None) -> ViewExportSummary:
    """Export a session as an MCAP for Foxglove and ROS 2 tools (see the package docstring).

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
        ``marker``) in time order. Default: the markers of the reconstruction.
    with_images : bool
        Also copy the frames (``sensor_msgs/msg/Image``, ``mono8``, on their
        recorded topics, ``frame_id`` the optical frame, pixels unchanged).
    trail_s : float
        Length of the marker trails, seconds (0: none).
    min_views, gate_px : int, float
        For the reconstruction (as ``mocap reconstruct``), without ``markers_path``.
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
    if compression not in _COMPRESSIONS:
        raise MocapError(f"Expected compression 'zstd', 'lz4' or 'none', got {compression!r}.")
    if not (isinstance(trail_s, (int, float)) and math.isfinite(trail_s) and trail_s >= 0):
        raise MocapError(f"Expected `trail_s` >= 0 seconds, got {trail_s!r}.")
    recording = Recording(recording_path)
    rig_path = None
    if not isinstance(rig, Rig):
        from ..rig import load_rig

        rig_path, rig = rig, load_rig(rig)
    _check_paths(recording, [markers_path, rig_path], output)
    rig.check_recorded(recording.cameras, str(recording.path))
    with contextlib.ExitStack() as scratch:      # the markers file, or the reconstruction and its spool
        markers, source = _markers(recording, rig, output, markers_path, min_views, gate_px, scratch)
        view = StepMessages(rig, markers, trail_s=trail_s, with_images=with_images)
        with atomic_path(output) as tmp:
            metadata = {"recording": os.path.basename(str(recording.path)), "markers": source,
                        "with_images": str(bool(with_images)).lower(), "trail_s": repr(float(trail_s))}
            out = _write_view(tmp, compression, recording, rig, view, metadata, progress)
            _progress_done(progress, recording, view.counts)
    return _summary(output, rig, recording, view.counts, out, source, with_images, time.perf_counter() - started)


def _markers(recording: Recording, rig: Rig, output: Path, markers_path, min_views: int, gate_px: float,
             scratch: contextlib.ExitStack) -> tuple[MarkerSteps, str]:
    """The export's markers, and where they come from (``markers_source``)."""
    if markers_path is not None:
        markers = MarkersFileSteps(markers_path)
        scratch.callback(markers.close)
        return markers, f"from {markers_path}, tracks from {markers.ids_from}"
    if len(rig) < min_views:
        raise MocapError(f"the rig has {len(rig)} camera(s), fewer than min_views = {min_views}: no marker "
                         "could be reconstructed; give {markers_path} or a smaller {min_views}.",
                         ["markers_path", "min_views"])
    markers = reconstructed_steps(recording, rig, output, min_views, gate_px, scratch)
    return markers, f"reconstructed here, min_views {min_views}"


def _write_view(path: Path, compression: str, recording: Recording, rig: Rig, view: StepMessages,
                metadata: dict[str, str], progress: ProgressFn) -> ViewWriter:
    """Write the whole MCAP to ``path``: every time step's messages, then the export's metadata."""
    with open(path, "wb") as stream:
        out = ViewWriter(stream, compression)
        write_steps(out, recording, rig, view, progress)
        markers = view.markers
        if isinstance(markers, MarkersFileSteps) and view.counts.matched == 0:
            have = markers.t_range
            rows = f"its {markers.n_rows} rows span {have[0]} to {have[1]} ns" if have else "it has no rows"
            raise MocapError(f"{markers.path}: no markers row lies at a time step of {recording.path} "
                             f"(the steps span {view.counts.first_ns} to {view.counts.last_ns} ns; {rows}).")
        out.writer.add_metadata("mocaptools_export", metadata)
        out.writer.finish()
        stream.flush()
        os.fsync(stream.fileno())
    return out


def _progress_done(progress: ProgressFn, recording: Recording, counts: StepCounts) -> None:
    """The last call of ``progress``: all of the time span, or every time step."""
    if progress is None:
        return
    span = recording.time_span_ns()
    if span is not None and span[1] > span[0]:
        progress(1000, 1000)
    else:
        progress(counts.n_steps, 0)


def _summary(output: Path, rig: Rig, recording: Recording, counts: StepCounts, out: ViewWriter, source: str,
             with_images: bool, wall_s: float) -> ViewExportSummary:
    """The summary of a finished export, from the counts of its time steps and its writer."""
    return ViewExportSummary(
        str(output), n_cameras=len(rig), n_steps=counts.n_steps, n_frames=counts.n_frames,
        n_detections=counts.n_detections, n_marker_steps=counts.n_marker_steps, n_markers=counts.n_markers,
        n_messages=out.n, markers_source=source, with_images=with_images,
        duration_s=(counts.last_ns - counts.first_ns) / 1e9, wall_s=wall_s,
        truncation=str(recording.truncation) if recording.truncation else None, topics=sorted(out.channels))


def _check_paths(recording: Recording, inputs: Sequence, output: Path) -> None:
    """Raise if ``output`` would overwrite an input or the recording, or cannot be a file."""
    try:
        target = output.resolve()
    except OSError as exc:
        raise MocapError(f"{output}: cannot use as the output: {exc}") from None
    for given in inputs:
        if given is not None and Path(given).exists() and Path(given).resolve() == target:
            raise MocapError(f"{output}: the output would overwrite an input; choose another {{output}}.",
                             ["output"])
    if recording.path.resolve() == target:
        raise MocapError(f"{output}: the output would overwrite the recording; choose another {{output}}.",
                         ["output"])
    if output.is_dir():
        raise MocapError(f"{output}: expected an output file, got a folder.")
    if not output.parent.is_dir():
        raise MocapError(f"{output}: the folder {output.parent} does not exist.")
