"""The markers the export draws, one time step at a time.

This module owns the export's source of markers: point tables in time order
(:class:`mocaptools.points.PointTable`), from a markers file
(:class:`MarkersFileSteps`, which reads it with :class:`mocaptools.points.MarkersFile`)
or from the one reconstruction (:func:`reconstructed_steps`,
:func:`mocaptools.reconstruction.reconstruct_points`), grouped by ``time_ns`` into
:class:`MarkerGroup` s (:class:`MarkerSteps`). Tables without tracks are linked
into tracks here (:class:`mocaptools.tracking.Tracker`).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Optional

import numpy as np

from ..points import MarkersFile, PointTable
from ..recording import Recording
from ..rig import Rig

__all__ = ["MarkerGroup", "MarkerSteps", "MarkersFileSteps", "reconstructed_steps"]


@dataclass(frozen=True, eq=False)
class MarkerGroup:
    """The markers of one time step.

    Attributes
    ----------
    time_ns : int
        Their stamp.
    track : ndarray of int64, shape (n,)
        The track of each marker.
    markers_world : ndarray of float64, shape (n, 3)
        Positions in the world frame, metres.
    """

    time_ns: int
    track: np.ndarray
    markers_world: np.ndarray


@dataclass(frozen=True, eq=False)
class _Rows:
    """Rows of one or more tables: stamps (n,), positions (n, 3) in the world frame, tracks (n,) or None."""

    time_ns: np.ndarray
    markers_world: np.ndarray
    track: Optional[np.ndarray]

    def __getitem__(self, part: slice) -> "_Rows":
        return _Rows(self.time_ns[part], self.markers_world[part], None if self.track is None else self.track[part])

    def then(self, table: PointTable) -> "_Rows":
        """These rows followed by a table's."""
        track = None if table.track is None else np.concatenate([self.track, table.track])
        return _Rows(np.concatenate([self.time_ns, table.time_ns]),
                     np.concatenate([self.markers_world, table.markers_world]), track)


class MarkerSteps:
    """Point tables in time order, grouped by ``time_ns``: the markers of one time step at a time.

    A time step may straddle two tables. Tables without tracks are linked into
    tracks here (:class:`mocaptools.tracking.Tracker`).

    Parameters
    ----------
    tables : iterable of PointTable
        In time order.

    Attributes
    ----------
    ids_from : str
        Where the tracks come from (``"track"``; a markers file says more).
    """

    ids_from = "track"

    def __init__(self, tables: Iterable[PointTable]):
        self._tracker = None
        self._groups = self._iter_groups(iter(tables))
        self._next: MarkerGroup | None = next(self._groups, None)

    def _iter_groups(self, tables: Iterator[PointTable]) -> Iterator[MarkerGroup]:
        last_stamp = None       # the rows of the last stamp seen, which may go on in the next table
        frame = 0
        for table in tables:
            if not len(table):
                continue
            rows = (_Rows(table.time_ns, table.markers_world, table.track) if last_stamp is None
                    else last_stamp.then(table))
            t = rows.time_ns
            starts = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])
            ends = np.r_[starts[1:], len(t)]
            for s, e in zip(starts[:-1].tolist(), ends[:-1].tolist()):
                yield self._group(rows[s:e], frame)
                frame += 1
            last_stamp = rows[int(starts[-1]):]
        if last_stamp is not None:
            yield self._group(last_stamp, frame)

    def _group(self, rows: _Rows, frame: int) -> MarkerGroup:
        t_ns = int(rows.time_ns[0])
        track = rows.track
        if track is None:
            if self._tracker is None:
                from ..tracking import Tracker

                self._tracker = Tracker()
            track = self._tracker.update(frame, t_ns, rows.markers_world)
        return MarkerGroup(t_ns, np.asarray(track, np.int64), np.asarray(rows.markers_world, float))

    def take(self, before_ns: float) -> list[MarkerGroup]:
        """The groups not yet taken whose stamp is before ``before_ns``.

        Parameters
        ----------
        before_ns : float
            A stamp, nanoseconds (``math.inf``: all that are left).

        Returns
        -------
        list of MarkerGroup
            In time order.
        """
        out = []
        while self._next is not None and self._next.time_ns < before_ns:
            out.append(self._next)
            self._next = next(self._groups, None)
        return out


class MarkersFileSteps(MarkerSteps):
    """The rows of a markers file (:class:`mocaptools.points.MarkersFile`), streamed in
    chunks and grouped by ``time_ns``.

    Parameters
    ----------
    path : str or Path
        The markers CSV.

    Attributes
    ----------
    path : Path
    ids_from : str
        ``track``, ``marker`` (the file's column the tracks come from) or
        ``linked here``.
    """

    CHUNK_ROWS = MarkersFile.CHUNK_ROWS

    def __init__(self, path):
        self._file = MarkersFile(path, chunk_rows=self.CHUNK_ROWS)
        self.path = self._file.path
        self.ids_from = self._file.track_source or "linked here"
        super().__init__(self._file)

    @property
    def n_rows(self) -> int:
        """Rows read so far."""
        return self._file.n_rows

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    @property
    def t_range(self) -> tuple[int, int] | None:
        """The first and last ``time_ns`` read so far, or None before any row."""
        return self._file.t_range_ns


def reconstructed_steps(recording: Recording, rig: Rig, output: Path, min_views: int, gate_px: float,
                        scratch: contextlib.ExitStack) -> MarkerSteps:
    """The points of ``mocap reconstruct``, to the micrometre as its markers CSV holds them.

    :func:`mocaptools.reconstruction.reconstruct_points` with the fixed reflections
    of the room left out and no gap filling. The recording is read here, whole,
    before the export's own pass over it.

    Parameters
    ----------
    recording : Recording
    rig : Rig
    output : Path
        The export's output: the reconstruction waits in a spool in its folder.
    min_views : int
        The fewest cameras a point must be seen by.
    gate_px : float
        The matching gate, pixels.
    scratch : contextlib.ExitStack
        Removes the spool when it closes.

    Returns
    -------
    MarkerSteps
    """
    from ..files import check_output
    from ..reconstruction import reconstruct_points

    check_output(output)
    points = scratch.enter_context(reconstruct_points(recording, rig, min_views=min_views, gate_px=gate_px,
                                                      spool_dir=output.parent))
    return MarkerSteps(table.to_micrometres() for table in points)
