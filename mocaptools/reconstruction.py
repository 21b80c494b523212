"""Reconstruct 3D markers and trajectories from a capture session, streamed.

Per time step: the frames of all cameras grouped by stamp, each frame's stage
angles interpolated at its own stamp (joint gains and time offset applied), each
camera's pose from the rig, the markers detected and undistorted into rays, then
matched across cameras and triangulated (:mod:`mocaptools.triangulation`). The
points are linked into tracks (:mod:`mocaptools.tracking`); the fixed
reflections of the room (those the rig's calibration found, and points that
stay put for the whole session) are left out or flagged
(:mod:`mocaptools.reflections`, which holds the rows in a spool on disk until
the session's end decides).

This is the one reconstruction of the package: :func:`reconstruct_points` gives
the session's points as a stream of :class:`mocaptools.points.PointTable`
(:class:`PointStream`), which :func:`reconstruct` writes
(:mod:`mocaptools.export`) and coverage (:mod:`mocaptools.coverage`) and the
view export (:mod:`mocaptools.viewexport`) read, so that all of them see the
same points for the same recording, rig and options.

Speed: worker processes read the file in spans of whole chunks (each chunk is
decompressed once, by one of them) and detect the markers in their frames; the
main process puts the frames of all spans together into time steps, in file
order, and hands the steps back to the workers in batches to match and
triangulate, then links the tracks in order. At most a few spans and batches
are at work at a time, so memory does not grow with the session's length. A
recording without a summary (a truncated one) is read in one pass in the main
process.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Mapping, Optional, Sequence

import numpy as np

from .errors import MocapError
from .parallel import process_pool
from .points import PointTable
from .progress import ProgressFn
from .recording import Recording
from .reflections import StaticFilter, rig_reflections
from .scanning import SPAN_BYTES, centres, closing, of_topics, ordered_results, scan_events
from .rig import Rig, RigCamera
from .triangulation import CameraDetections, Points, StepDetections, StepMatcher, StepViews, views_of_steps

log = logging.getLogger(__name__)

__all__ = ["Piece", "PointStream", "ReconstructionSummary", "match_steps", "pieces", "reconstruct",
           "reconstruct_points"]

_SPAN_BYTES = SPAN_BYTES  # the uncompressed bytes of the file one worker task reads and detects
_BATCH_STEPS = 128        # the time steps one worker task matches
_WARM_STEPS = 8           # the time steps before a batch matched again to seed its predictions
_VIEW_STEPS = 32          # time steps whose poses and rays are computed together


@dataclass
class Piece:
    """The points of consecutive time steps as matched, before they are linked into tracks.

    Attributes
    ----------
    stamps_ns : ndarray of int64, shape (s,)
        Every time step's stamp, points or not.
    step : ndarray of int, shape (p,)
        Each point's time step: an index into ``stamps_ns``.
    markers_world : ndarray, shape (p, 3)
        Positions in the world frame, metres.
    n_views : ndarray of int, shape (p,)
    residual_px : ndarray, shape (p,)
        Largest reprojection distance of a point's views, pixels.
    n_frames : int
        The frames of the time steps.
    residual_mm : ndarray, shape (p,)
        RMS distance of a point's rays from it, millimetres.
    cameras : ndarray of int64, shape (p,)
        Bit i set if the rig's i-th camera saw the point.
    """

    stamps_ns: np.ndarray
    step: np.ndarray
    markers_world: np.ndarray
    n_views: np.ndarray
    residual_px: np.ndarray
    n_frames: int = 0
    residual_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cameras: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _load_kernels(rig: Rig, min_views: int) -> None:
    """Detect and match once on made-up data, so that the compiled kernels (and
    numba's own set-up, which imports scipy.linalg) are loaded here, once,
    before the workers are forked, instead of in each of them."""
    image = np.zeros((16, 16), np.uint8)
    image[7:10, 7:10] = 200
    cameras = list(rig)[:min_views]
    step = [CameraDetections(cam, 0.0, 0.0, centres(image) + (cam.width / 2, cam.height / 2)) for cam in cameras]
    StepMatcher(min_views)(views_of_steps([step])[0])


def match_steps(steps: Sequence[StepDetections], rig: Rig, *, warm: int = 0, min_views: int = 3,
                gate_px: float = 1.0) -> Piece:
    """Match and triangulate consecutive time steps.

    Parameters
    ----------
    steps : sequence of StepDetections
        The time steps, with the markers each camera detected.
    rig : Rig
        The cameras (those of the steps are the rig's).
    warm : int
        The first ``warm`` steps are matched only to seed the predictions of
        those after them.
    min_views, gate_px
        As for :func:`mocaptools.triangulation.match_and_triangulate`.

    Returns
    -------
    Piece
        The points of the steps after the first ``warm``.
    """
    steps = list(steps)
    stamps, steps_of, markers_world, views_n, residual = [], [], [], [], []
    matcher = StepMatcher(min_views, gate_px)
    spread = _RaySpread(rig)
    n_frames = 0
    for i in range(0, len(steps), _VIEW_STEPS):
        batch = steps[i:i + _VIEW_STEPS]
        for k, (step, step_views) in enumerate(zip(batch, views_of_steps(batch)), start=i):
            points = matcher(step_views)
            if k < warm:
                continue
            steps_of.append(np.full(len(points), len(stamps)))
            stamps.append(step.stamp_ns)
            markers_world.append(points.markers_world)
            views_n.append(points.n_views)
            residual.append(points.residual_px)
            spread.add(points, step_views)
            n_frames += step.n_frames
    residual_mm, cameras = spread.result()
    return Piece(
        stamps_ns=np.array(stamps, dtype=np.int64),
        step=np.concatenate(steps_of) if steps_of else np.zeros(0, int),
        markers_world=np.concatenate(markers_world) if markers_world else np.zeros((0, 3)),
        n_views=np.concatenate(views_n) if views_n else np.zeros(0, int),
        residual_px=np.concatenate(residual) if residual else np.zeros(0),
        n_frames=n_frames,
        residual_mm=residual_mm,
        cameras=cameras,
    )


class _RaySpread:
    """The points of consecutive time steps with their rays; :meth:`result` gives, in
    the order they were added, each point's RMS distance from its rays (mm) and the
    rig's cameras that saw it (int64, bit i for the rig's i-th camera, of the first 63),
    computed for all of them at once."""

    def __init__(self, rig: Rig):
        self._bit = {cam.id: (1 << i if i < 63 else 0) for i, cam in enumerate(rig)}
        self._rays: list = []          # every point's ray indices into its step's rays
        self._steps: list = []         # per step: its first ray, and the rays its points use
        self._markers_world, self._ray_camera, self._directions, self._centres, self._bits = [], [], [], [], []
        self._n_rays = self._n_cams = 0

    def add(self, points: Points, views: StepViews) -> None:
        """The points of one time step, and the views they were matched from."""
        if not len(points):
            return
        self._rays.extend(points.rays)
        self._steps.append((self._n_rays, int(points.n_views.sum())))
        self._markers_world.append(points.markers_world)
        self._ray_camera.append(views.ray_camera + self._n_cams)
        self._directions.append(views.rays_world)
        self._centres.append(views.centres_world)
        self._bits.extend(self._bit[cam.id] for cam in views.cameras)
        self._n_rays += len(views.ray_camera)
        self._n_cams += len(views.cameras)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """Each point's RMS distance from its rays (mm) and the bits of the cameras that saw it."""
        if not self._rays:
            return np.zeros(0), np.zeros(0, np.int64)
        n_views = np.array([len(r) for r in self._rays])
        first_ray, n_used = np.array(self._steps).T
        ray = np.concatenate(self._rays) + np.repeat(first_ray, n_used)
        owner = np.repeat(np.arange(len(n_views)), n_views)
        camera = np.concatenate(self._ray_camera)[ray]
        offset_world = np.concatenate(self._markers_world)[owner] - np.concatenate(self._centres)[camera]
        direction = np.concatenate(self._directions)[ray]                  # unit vectors
        along = np.einsum("ij,ij->i", offset_world, direction)
        across = offset_world - along[:, None] * direction
        squared = np.einsum("ij,ij->i", across, across)
        residual_mm = 1000.0 * np.sqrt(np.bincount(owner, squared, len(n_views)) / n_views)
        bits = np.array(self._bits, np.int64)[camera]
        return residual_mm, np.bitwise_or.reduceat(bits, np.cumsum(n_views) - n_views)


def _match_job(args) -> Piece:
    """A worker's part of matching: `match_steps` of one batch."""
    steps, rig, warm, options = args
    return match_steps(steps, rig, warm=warm, **options)


def _batches(steps: Iterator, cameras: Mapping[str, RigCamera], size: int) -> Iterator[tuple[list, int]]:
    """The time steps as ``(steps, warm)`` batches of StepDetections for `match_steps`:
    ``size`` steps each, after the last `_WARM_STEPS` of the batch before. Each
    frame's blob centres are its ``data``; ``cameras`` holds the rig's cameras by id."""
    previous: list = []
    batch: list = []
    for step in steps:
        batch.append(StepDetections(step.stamp_ns, tuple(
            CameraDetections(cameras[cam], frame.pan_rad, frame.tilt_rad, frame.data)
            for cam, frame in step.frames.items())))
        if len(batch) == size:
            yield previous + batch, len(previous)
            previous, batch = batch[-_WARM_STEPS:], []
    if batch or not previous:
        yield previous + batch, len(previous)


def pieces(recording: Recording, rig: Rig, *, min_views: int = 3, gate_px: float = 1.0, workers: int = 2,
           span_bytes: int = _SPAN_BYTES, batch_steps: int = _BATCH_STEPS,
           events: Optional[Iterable[tuple]] = None) -> Iterator[Piece]:
    """The session's points in pieces of ``batch_steps`` time steps, in order.

    With ``workers`` > 1, worker processes read the file's spans of about
    ``span_bytes`` (`Recording.spans`: every chunk is read once) and detect
    the markers, the calling process puts the frames together into time steps,
    and the workers match the steps batch by batch. With one worker, or a
    recording that must be read in one pass (a truncated one), the calling
    process reads. The batches depend on the recording alone, so the output
    does not depend on ``workers``. The workers start at once, before the first
    piece is asked for, so the caller's own set-up overlaps theirs.

    Parameters
    ----------
    recording : Recording
        The session; every camera of ``rig`` must have an image topic in it.
    rig : Rig
        The cameras the points are triangulated with.
    min_views : int
        The fewest cameras a point must be seen by.
    gate_px : float
        The largest reprojection distance for a ray to count as a view of a point, pixels.
    workers : int
        The processes that read, detect and match; 1 or less: the calling process alone.
    span_bytes : int
        About how many uncompressed bytes of the file one worker task reads.
    batch_steps : int
        The time steps of each piece (the last piece may hold fewer).
    events : iterable of tuple, optional
        The recording's step events, each frame's data its blob centres, as read
        earlier (:meth:`Recording.camera_events` with
        :func:`mocaptools.scanning.centres`, spooled by
        :func:`mocaptools.scanning.spool_events`): the recording is not read
        again for them. Frames of cameras not in ``rig`` are left out.

    Returns
    -------
    iterator of Piece
        The pieces in time order (world frame, metres). Stop asking early and the workers are
        shut down when the iterator is closed or collected.

    Raises
    ------
    RigError
        At once, if a rig camera has no image topic in ``recording``.
    RecordingError
        While iterating, on damage in the recording.
    """
    rig.check_recorded(recording.cameras, str(recording.path))
    cameras = list(rig)
    options = {"min_views": min_views, "gate_px": gate_px}
    if workers > 1:
        _load_kernels(rig, min_views)
    pool = process_pool(workers) if workers > 1 else None
    if events is None:
        events = scan_events(recording, cameras, pool, span_bytes)
    else:
        events = of_topics(events, {cam.image_topic for cam in cameras})
    batches = _batches(recording.assemble_steps(cameras, events), {cam.id: cam for cam in cameras}, batch_steps)
    jobs = ((steps, rig, warm, options) for steps, warm in batches)
    if pool is None:
        return map(_match_job, jobs)
    return closing(pool, ordered_results(pool, _match_job, jobs, workers, collections.deque()))


def _warn_uncalibrated(rig: Rig) -> None:
    """Warn of the rig's cameras its calibration left as in the nominal rig (``"calibrated": false``)."""
    left = [cam.id for cam in rig
            if isinstance(cam.extra.get("calibration"), dict) and cam.extra["calibration"].get("calibrated") is False]
    if left:
        one = len(left) == 1
        log.warning("the rig's %s %s NOT calibrated (left as in the nominal rig by its calibration): %s rays "
                    "are only as good as the design", ", ".join(left), "is" if one else "are",
                    "its" if one else "their")


def _check_min_views(min_views: int) -> None:
    if min_views < 2:
        raise MocapError(f"min_views must be at least 2, got {min_views}")


def _check_rig_size(rig: Rig, min_views: int) -> None:
    if len(rig) < min_views:
        raise MocapError(f"the rig has {len(rig)} camera(s), fewer than min_views = {min_views}: "
                         f"no marker could be reconstructed")


class PointStream:
    """The reconstructed points of one session, in frame order: iterate it once for
    :class:`mocaptools.points.PointTable` (made by :func:`reconstruct_points`).

    The recording is read while the first table is asked for: the fixed
    reflections are known only at the session's end, so the tracked rows wait in
    a spool on disk until then, and the tables come from it, a bounded number of
    rows each (:class:`mocaptools.reflections.StaticFilter`). Memory does not
    grow with the session's length. Use it as a context manager (or
    :meth:`close` it), so that the worker processes and the spool go also when
    the tables are not all read.

    Attributes
    ----------
    recording : Recording
    rate_hz : float
        The rate of the time steps (the median step of the first ones; 1 Hz for a
        session of a single time step).
    first_ns, last_ns : int
        The stamps of the first and the last time step (``last_ns`` final once the
        recording has been read).
    n_steps, n_frames : int
        The time steps and frames read so far.
    n_points, n_tracks, n_static, n_filled : int
        Measured rows, tracks, rows of static reflections (left out or flagged) and
        gap rows filled of the tables given so far (``n_tracks`` once the first is).
    keep_static : bool
    """

    def __init__(self, recording: Recording, rig: Rig, name: str, *, min_views: int, gate_px: float,
                 fill_gaps: int, keep_static: bool, workers: int, batch_steps: int, span_bytes: int,
                 spool_dir, progress: ProgressFn, reflections: list, events: Optional[Iterable[tuple]] = None):
        self.recording = recording
        self.keep_static = bool(keep_static)
        self.n_steps = self.n_frames = self.n_points = self.n_tracks = self.n_static = self.n_filled = 0
        self._fill_gaps = fill_gaps
        self._spool_dir = spool_dir
        self._progress = progress
        self._reflections = reflections
        self._iterator: Optional[Iterator] = None
        self._pieces = pieces(recording, rig, min_views=min_views, gate_px=gate_px, workers=workers,
                              batch_steps=batch_steps, span_bytes=span_bytes, events=events)
        try:
            self._leading = self._first_steps(name)
        except BaseException:
            self.close()
            raise

    def _first_steps(self, name: str) -> list:
        """The pieces up to the first with time steps (a session may start with seconds of
        joint states only), and from it the rate and the first stamp."""
        leading = []
        for piece in self._pieces:
            leading.append(piece)
            if len(piece.stamps_ns):
                break
        else:
            raise MocapError(f"{name}: no time step holds frames of the rig's cameras")
        first = leading[-1].stamps_ns
        # files such as C3D need a rate; a single step gets a nominal 1 Hz
        self.rate_hz = 1e9 / float(np.median(np.diff(first))) if len(first) > 1 else 1.0
        span = self.recording.time_span_ns()
        self._estimated_steps = int((span[1] - span[0]) / 1e9 * self.rate_hz) if span and self.rate_hz else 0
        self.first_ns, self.last_ns = int(first[0]), int(first[-1])
        return leading

    def __iter__(self) -> Iterator[PointTable]:
        if self._iterator is not None:
            raise MocapError("the points of a reconstruction are read once; reconstruct again to read them again")
        self._iterator = self._tables()
        return self._iterator

    def _rows(self) -> Iterator:
        """The pieces as tables of matched rows, numbered by time step, for the tracker."""
        import pandas as pd

        leading, self._leading = self._leading, []
        for piece in itertools.chain(leading, self._pieces):
            frames = self.n_steps + piece.step
            self.n_steps += len(piece.stamps_ns)
            self.n_frames += piece.n_frames
            if len(piece.stamps_ns):
                self.last_ns = int(piece.stamps_ns[-1])
            if self._progress is not None:
                self._progress(self.n_steps, max(self._estimated_steps, self.n_steps))
            markers_world = piece.markers_world
            yield pd.DataFrame({
                "time_ns": piece.stamps_ns[piece.step], "frame": frames.astype(np.int64),
                "x": markers_world[:, 0], "y": markers_world[:, 1], "z": markers_world[:, 2],
                "n_views": piece.n_views.astype(np.int64), "residual_px": piece.residual_px,
                "residual_mm": piece.residual_mm, "cameras": piece.cameras})

    def _tables(self) -> Iterator[PointTable]:
        from .tracking import link_chunks

        with StaticFilter(self._reflections, keep_static=self.keep_static, spool_dir=self._spool_dir) as static:
            for rows in link_chunks(self._rows(), fill_gaps=self._fill_gaps):
                static.add(rows)
            for rows in static.rows(self.last_ns - self.first_ns):
                table = PointTable.from_frame(rows)
                self.n_filled += int(table.filled.sum())
                self.n_points, self.n_tracks, self.n_static = static.n_points, static.n_tracks, static.n_static_rows
                yield table
            self.n_points, self.n_tracks, self.n_static = static.n_points, static.n_tracks, static.n_static_rows

    @property
    def duration_s(self) -> float:
        """From the first time step to the last read so far, seconds."""
        return (self.last_ns - self.first_ns) / 1e9

    def close(self) -> None:
        """Stop: the worker processes and the spool go (a second call does nothing)."""
        for generator in (self._iterator, self._pieces):
            close = getattr(generator, "close", None)
            if close is not None:
                close()

    def __enter__(self) -> "PointStream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def reconstruct_points(recording, rig: Rig, *, min_views: int = 3, gate_px: float = 1.0, fill_gaps: int = 0,
                       keep_static: bool = False, workers: int = 2, batch_steps: int = _BATCH_STEPS,
                       span_bytes: int = _SPAN_BYTES, spool_dir=None, progress: ProgressFn = None,
                       events: Optional[Iterable[tuple]] = None) -> PointStream:
    """The points of a capture session, streamed as :class:`mocaptools.points.PointTable`.

    The worker processes start, and the recording is read up to its first time
    step (so that the rate is known, and a recording without any fails here).
    The parameters are those of :func:`reconstruct`, whose output holds exactly
    the rows of these tables (CSV: the positions to the micrometre,
    :meth:`mocaptools.points.PointTable.to_micrometres`).

    Parameters
    ----------
    recording : str or Path, or Recording
        The recording (a ``.mcap`` file or a rosbag2 folder), or one already open
        (whose catalogue and summary are then read once for all its readers).
    rig : Rig
    spool_dir : str or Path, optional
        Where the tracked rows wait for the session's end (an anonymous temporary
        file; default the system's).
    progress : callable, optional
        ``progress(steps_done, steps_expected)`` after each batch of time steps.
    events : iterable of tuple, optional
        The step events with blob centres, read earlier (see :func:`pieces`).

    Returns
    -------
    PointStream

    Raises
    ------
    MocapError
        On bad options, a rig too small for ``min_views``, a rig camera missing
        from the recording, an unreadable recording or one without time steps.
    """
    _check_min_views(min_views)
    _check_rig_size(rig, min_views)
    _warn_uncalibrated(rig)
    reflections = rig_reflections(rig)
    name = str(recording.path) if isinstance(recording, Recording) else recording
    if not isinstance(recording, Recording):
        recording = Recording(recording)
    return PointStream(recording, rig, name, min_views=min_views, gate_px=gate_px, fill_gaps=fill_gaps,
                       keep_static=keep_static, workers=workers, batch_steps=batch_steps, span_bytes=span_bytes,
                       spool_dir=spool_dir, progress=progress, reflections=reflections, events=events)


@dataclass
class ReconstructionSummary:
    """What :func:`reconstruct` wrote."""

    output: str
    n_steps: int = 0
    n_frames: int = 0
    n_points: int = 0
    n_tracks: int = 0
    n_filled: int = 0
    n_static: int = 0
    keep_static: bool = False
    duration_s: float = 0.0
    wall_s: float = 0.0
    truncation: Optional[str] = None

    def __str__(self) -> str:
        text = (f"{self.output}: {self.n_points} points in {self.n_steps} time steps ({self.n_frames} frames, "
                f"{self.duration_s:.2f} s of recording), {self.n_tracks} tracks"
                + (f", {self.n_filled} gap rows filled" if self.n_filled else "")
                + (f", {self.n_static} rows of static reflections "
                   f"{'flagged (static)' if self.keep_static else 'left out'}" if self.n_static else "")
                + f"; {self.wall_s:.1f} s wall, {self.duration_s / max(self.wall_s, 1e-9):.2f}x real time")
        if self.truncation:
            text += f"\nwarning: {self.truncation}; reconstructed the complete part"
        return text


def reconstruct(path, rig: Rig, output, *, min_views: int = 3, gate_px: float = 1.0, fill_gaps: int = 0,
                keep_static: bool = False, workers: int = 2, batch_steps: int = _BATCH_STEPS,
                span_bytes: int = _SPAN_BYTES, up: str = "z", progress: ProgressFn = None,
                on_points: Optional[Callable[[PointTable], None]] = None,
                events: Optional[Iterable[tuple]] = None) -> ReconstructionSummary:
    """Reconstruct a capture session into ``output`` (``.csv``, ``.c3d``, ``.trc`` or ``.parquet``).

    Parameters
    ----------
    path : str or Path, or Recording
        The recording (a ``.mcap`` file or a rosbag2 folder), or one already open.
    rig : Rig
        The calibrated rig.
    output : str or Path, or a sequence of them
        The output file, its format chosen by its extension; or several, all
        written from the one pass over the recording with the same rows (for
        example ``["markers.csv", "markers.c3d", "markers.trc"]``). Each appears
        whole or not at all: on an error none is left half written (those not
        yet in place are not written at all).
    min_views : int
        The fewest cameras a marker must be seen by.
    gate_px : float
        The largest reprojection distance of a view.
    fill_gaps : int
        Fill track gaps of up to this many frames (rows marked ``filled``).
    keep_static : bool
        Keep the rows of static reflections (marked ``static``) instead of leaving
        them out: points near a reflection of the rig's ``static_reflections``,
        and tracks that stay put for the whole session
        (:mod:`mocaptools.reflections`).
    workers : int
        Worker processes.
    batch_steps : int
        The time steps matched as one task (each batch's predictions are seeded
        by the steps before it). The output depends on it, not on ``workers``.
    span_bytes : int
        About how many uncompressed bytes of the file one worker task reads.
    up : {"z", "y"}
        Up axis of a ``.c3d`` or ``.trc`` output: ``"y"`` writes world ``(x, y, z)``
        as ``(x, z, -y)`` (:func:`mocaptools.export.open_points_writer`); CSV and
        Parquet stay in the world frame.
    progress : callable, optional
        ``progress(steps_done, steps_expected)``.
    on_points : callable, optional
        Called with every :class:`mocaptools.points.PointTable` as it is written,
        so that other analyses of the session (coverage,
        :class:`mocaptools.coverage.MarkerCollector`) share its one reading.
        An exception it raises leaves no output.
    events : iterable of tuple, optional
        The recording's step events with blob centres, read earlier (see :func:`pieces`).
    """
    _check_min_views(min_views)
    if up not in ("z", "y"):
        raise MocapError(f"expected the up axis `up` to be 'z' (the world frame) or 'y' (world (x, y, z) "
                         f"written as (x, z, -y)), got {up!r}")
    _check_rig_size(rig, min_views)
    outputs = _outputs(output)
    started = time.perf_counter()
    points = reconstruct_points(path, rig, min_views=min_views, gate_px=gate_px, fill_gaps=fill_gaps,
                                keep_static=keep_static, workers=workers, batch_steps=batch_steps,
                                span_bytes=span_bytes, spool_dir=os.path.dirname(os.path.abspath(outputs[0])),
                                progress=progress, events=events)
    from .markerfiles import open_points_writer

    with points, contextlib.ExitStack() as files:
        # an error anywhere, also in finishing one of the outputs, discards those not yet in place
        writers = [files.enter_context(open_points_writer(name, rate_hz=points.rate_hz, up=up)) for name in outputs]
        for table in points:
            rows = table.to_frame()
            for writer in writers:
                writer.write(rows)
            if on_points is not None:
                on_points(table)
    recording = points.recording
    return ReconstructionSummary(
        ", ".join(map(str, outputs)), n_steps=points.n_steps, n_frames=points.n_frames, n_points=points.n_points,
        n_tracks=points.n_tracks, n_filled=points.n_filled, n_static=points.n_static,
        keep_static=points.keep_static, duration_s=points.duration_s, wall_s=time.perf_counter() - started,
        truncation=str(recording.truncation) if recording.truncation else None)


def _outputs(output) -> list:
    """``reconstruct``'s ``output`` as a list of paths: one path, or a sequence of distinct ones."""
    if isinstance(output, (str, os.PathLike)):
        return [output]
    try:
        outputs = list(output)
    except TypeError:
        raise MocapError(f"expected the output to be a path or a sequence of paths, got {output!r}") from None
    if not outputs or not all(isinstance(name, (str, os.PathLike)) for name in outputs):
        raise MocapError(f"expected the outputs to be one or more paths, got {outputs!r}")
    resolved = [os.path.realpath(name) for name in outputs]
    twice = sorted({str(name) for name, real in zip(outputs, resolved) if resolved.count(real) > 1})
    if twice:
        raise MocapError(f"expected distinct output files, got the same file more than once: {', '.join(twice)}")
    return outputs
