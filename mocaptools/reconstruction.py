"""Reconstruct 3D markers and trajectories from a capture session, streamed.

Per time step: the frames of all cameras grouped by stamp, each frame's stage
angles interpolated at its own stamp (joint gains and time offset applied), each
camera's pose from the rig, the markers detected and undistorted into rays, then
matched across cameras and triangulated (:mod:`mocaptools.triangulation`). The
points are linked into tracks (:mod:`mocaptools.tracking`) and written as they
come (:mod:`mocaptools.export`).

Speed: the session is cut into pieces of 2 s that worker
processes reconstruct independently (each reads only its own part of the file
when the recording has a summary); the main process links the tracks and writes
in order, holding at most a few pieces at a time, so memory does not grow with
the session's length. A recording without a summary (a truncated one) is read
in one pass in the main process.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional

import numpy as np

from .errors import MocapError
from .parallel import process_pool
from .recording import Recording
from .rig import Rig
from .triangulation import StepMatcher, views_of_steps

log = logging.getLogger(__name__)

__all__ = ["Piece", "reconstruct_piece", "reconstruct", "ReconstructionSummary"]

ProgressFn = Optional[Callable[[int, int], None]]
_EDGE_NS = 1_000_000      # read this far beyond a piece so that no time step is cut in two
_BATCH_STEPS = 32         # time steps whose poses and rays are computed together
_SEGMENT_S = 2.0          # the pieces' length
_MAX_PIECES = 10_000      # a session cut into more pieces than this gets longer ones


@dataclass
class Piece:
    """The reconstruction of consecutive time steps."""

    stamps_ns: np.ndarray        # (s,) every time step's stamp, points or not
    step: np.ndarray             # (p,) index into stamps_ns of each point
    xyz: np.ndarray              # (p, 3)
    n_views: np.ndarray          # (p,)
    residual_px: np.ndarray      # (p,)
    n_frames: int = 0
    truncation: Optional[str] = None
    skipped: dict = field(default_factory=dict)


def reconstruct_piece(path, rig: Rig, start_ns: Optional[int] = None, end_ns: Optional[int] = None, *,
                      min_views: int = 3, gate_px: float = 1.0, progress: ProgressFn = None) -> Piece:
    """Reconstruct the time steps whose stamps lie in ``[start_ns, end_ns)``."""
    from .detection import detect

    recording = Recording(path)
    read_from = None if start_ns is None else start_ns - _EDGE_NS
    read_to = None if end_ns is None else end_ns + _EDGE_NS
    stamps, steps, xyz, views_n, residual = [], [], [], [], []
    matcher = StepMatcher(min_views, gate_px)
    n_frames = 0
    batch: list = []

    def match(batch) -> None:
        for stamp_ns, views in zip((b[0] for b in batch), views_of_steps([b[1] for b in batch])):
            points = matcher(views)
            k = len(stamps)
            stamps.append(stamp_ns)
            steps.append(np.full(len(points), k))
            xyz.append(points.xyz)
            views_n.append(points.n_views)
            residual.append(points.residual_px)
            if progress is not None and k % 25 == 0:
                progress(k, 0)

    for step in recording.steps(list(rig), start_ns=read_from, end_ns=read_to):
        if (start_ns is not None and step.stamp_ns < start_ns) or (end_ns is not None and step.stamp_ns >= end_ns):
            continue
        batch.append((step.stamp_ns, [(rig[cam_id], frame.pan_rad, frame.tilt_rad, detect(frame.image).uv_px)
                                      for cam_id, frame in step.frames.items()]))
        n_frames += len(step.frames)
        if len(batch) == _BATCH_STEPS:
            match(batch)
            batch = []
    match(batch)
    return Piece(
        stamps_ns=np.array(stamps, dtype=np.int64),
        step=np.concatenate(steps) if steps else np.zeros(0, int),
        xyz=np.concatenate(xyz) if xyz else np.zeros((0, 3)),
        n_views=np.concatenate(views_n) if views_n else np.zeros(0, int),
        residual_px=np.concatenate(residual) if residual else np.zeros(0),
        n_frames=n_frames,
        truncation=str(recording.truncation) if recording.truncation else None,
        skipped=dict(getattr(recording, "_steps_stats", {}) or {}),
    )


def _piece_job(args) -> Piece:
    path, rig, start, end, options = args
    return reconstruct_piece(path, rig, start, end, **options)


def _bounds(recording: Recording, segment_s: Optional[float]) -> list[tuple[Optional[int], Optional[int]]]:
    """Where to cut the session: into equal pieces of at most ``segment_s``
    (default 2 s), from the recording alone, so that the output does not
    depend on how many workers share the pieces out. A piece reads a quarter
    of a second beyond each end (messages may come that late in the file),
    which the neighbouring piece reads too. A recording without a summary (a
    truncated one) is one piece."""
    span = recording.time_span_ns()
    if span is None:
        return [(None, None)]
    first, last = span
    n = min(max(1, int(math.ceil((last - first) / 1e9 / (segment_s or _SEGMENT_S)))), _MAX_PIECES)
    cuts = [first + round(i * (last - first) / n) for i in range(1, n)]
    edges = [None] + cuts + [None]
    return list(zip(edges[:-1], edges[1:]))


def pieces(recording: Recording, rig: Rig, *, min_views: int = 3, gate_px: float = 1.0, workers: int = 2,
           segment_s: Optional[float] = None) -> Iterator[Piece]:
    """The session's pieces in time order, reconstructed by ``workers`` processes.

    The workers start at once, before the first piece is asked for, so the
    caller's own set-up overlaps theirs.
    """
    path = recording.path
    rig.check_recorded(recording.cameras, str(path))
    options = {"min_views": min_views, "gate_px": gate_px}
    bounds = _bounds(recording, segment_s)
    if len(bounds) == 1 or workers == 1:
        return (reconstruct_piece(path, rig, start, end, **options) for start, end in bounds)
    pool = process_pool(workers)
    todo = iter(bounds)
    queue = [pool.submit(_piece_job, (str(path), rig, start, end, options))
             for start, end in itertools.islice(todo, workers + 1)]
    return _in_order(pool, queue, todo, (str(path), rig, options))


def _in_order(pool, queue: list, todo: Iterator, job: tuple) -> Iterator[Piece]:
    """The results of the queued pieces in order, keeping ``len(queue)`` pieces at work."""
    path, rig, options = job
    try:
        while queue:
            piece = queue.pop(0).result()
            for start, end in itertools.islice(todo, 1):
                queue.append(pool.submit(_piece_job, (path, rig, start, end, options)))
            yield piece
    finally:
        for future in queue:
            future.cancel()
        pool.shutdown(wait=True)


@dataclass
class ReconstructionSummary:
    output: str
    n_steps: int = 0
    n_frames: int = 0
    n_points: int = 0
    n_tracks: int = 0
    n_filled: int = 0
    duration_s: float = 0.0
    wall_s: float = 0.0
    truncation: Optional[str] = None

    def __str__(self) -> str:
        text = (f"{self.output}: {self.n_points} points in {self.n_steps} time steps ({self.n_frames} frames, "
                f"{self.duration_s:.2f} s of recording), {self.n_tracks} tracks"
                + (f", {self.n_filled} gap rows filled" if self.n_filled else "")
                + f"; {self.wall_s:.1f} s wall, {self.duration_s / max(self.wall_s, 1e-9):.2f}x real time")
        if self.truncation:
            text += f"\nwarning: {self.truncation}; reconstructed the complete part"
        return text


def reconstruct(path, rig: Rig, output, *, min_views: int = 3, gate_px: float = 1.0, fill_gaps: int = 0,
                workers: int = 2, segment_s: Optional[float] = None,
                progress: ProgressFn = None) -> ReconstructionSummary:
    """Reconstruct a capture session into ``output`` (``.csv``, ``.c3d``, ``.trc`` or ``.parquet``).

    Parameters
    ----------
    path : str or Path
        The recording (a ``.mcap`` file or a rosbag2 folder).
    rig : Rig
        The calibrated rig.
    min_views : int
        The fewest cameras a marker must be seen by.
    gate_px : float
        The largest reprojection distance of a view.
    fill_gaps : int
        Fill track gaps of up to this many frames (rows marked ``filled``).
    workers : int
        Worker processes.
    segment_s : float, optional
        Longest piece the workers share out (default 2 s). The output depends
        on it (each piece starts matching afresh), not on ``workers``.
    """
    if min_views < 2:
        raise MocapError(f"min_views must be at least 2, got {min_views}")
    if len(rig) < min_views:
        raise MocapError(f"the rig has {len(rig)} camera(s), fewer than min_views = {min_views}: "
                         f"no marker could be reconstructed")
    started = time.perf_counter()
    summary = ReconstructionSummary(str(output))
    recording = Recording(path)
    stream = pieces(recording, rig, min_views=min_views, gate_px=gate_px, workers=workers, segment_s=segment_s)
    import pandas as pd     # while the workers start

    from .export import open_points_writer
    from .tracking import link_chunks

    # the first piece with time steps (a session may start with seconds of joint states only)
    leading = []
    for piece in stream:
        leading.append(piece)
        if len(piece.stamps_ns):
            break
    else:
        raise MocapError(f"{path}: no time step holds frames of the rig's cameras")
    first = leading[-1]
    # the rate of the time steps (files such as C3D need one; a single step gets a nominal 1 Hz)
    rate = 1e9 / float(np.median(np.diff(first.stamps_ns))) if len(first.stamps_ns) > 1 else 1.0
    span = recording.time_span_ns()
    estimated_steps = int((span[1] - span[0]) / 1e9 * rate) if span and rate else 0
    stamps = {"first": int(first.stamps_ns[0]), "last": int(first.stamps_ns[-1])}

    def tables():
        for piece in itertools.chain(leading, stream):
            frames = summary.n_steps + piece.step
            summary.n_steps += len(piece.stamps_ns)
            summary.n_frames += piece.n_frames
            summary.n_points += len(piece.xyz)
            summary.truncation = summary.truncation or piece.truncation
            if len(piece.stamps_ns):
                stamps["last"] = int(piece.stamps_ns[-1])
            if progress is not None:
                progress(summary.n_steps, max(estimated_steps, summary.n_steps))
            yield pd.DataFrame({
                "time_ns": piece.stamps_ns[piece.step], "frame": frames.astype(np.int64),
                "x": piece.xyz[:, 0], "y": piece.xyz[:, 1], "z": piece.xyz[:, 2],
                "n_views": piece.n_views.astype(np.int64), "residual_px": piece.residual_px})

    with open_points_writer(output, rate_hz=rate) as writer:
        for table in link_chunks(tables(), fill_gaps=fill_gaps):
            writer.write(table)
            if len(table):
                summary.n_tracks = max(summary.n_tracks, int(table["track"].max()) + 1)
                summary.n_filled += int(table["filled"].sum())
    summary.duration_s = (stamps["last"] - stamps["first"]) / 1e9
    summary.wall_s = time.perf_counter() - started
    return summary


