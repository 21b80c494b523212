"""Linking 3D marker points over time into trajectories (tracks).

``mocap reconstruct`` gives, per time step, a set of unlabeled 3D points. The
:class:`Tracker` gives every point a track id, frame by frame, as the points come:

1. Prediction. Each open track predicts its position at the new time step with a
   constant-velocity model from its last two observations (times from ``time_ns``,
   so missing frames and uneven rates are handled); a track seen once predicts its
   last position.
2. Assignment. A gated optimal assignment
   (:func:`mocaptools.assignment.linear_sum_assignment`) pairs tracks and points so that
   the summed gain ``gate_m - distance`` over the pairs is largest; a pair farther
   apart than ``gate_m`` is never made. This is the minimum-distance matching in
   which leaving a track and a point unpaired costs ``gate_m``.
3. Bookkeeping. A point left unpaired starts a new track; a track not seen for more
   than ``max_gap_frames`` frames ends. Track ids count up from 0 in order of
   creation and are never reused.

Gap filling (``fill_gaps=N``) replaces up to ``N`` missing frames inside a track
(between two observed frames) by interpolation: a least-squares polynomial in time
through up to 5 observations on each side of the gap, cubic when there are 4 or
more, quadratic with 3, linear with 2. The points after a gap are needed, so filled
rows come out a few frames later, from :meth:`Tracker.pop_filled`.

Everything streams: the tracker keeps, per open track, its last 5 observations and
at most one unfinished gap, plus the stamps of the last frames; its memory depends
on the number of markers in view, never on the length of the session.
:func:`link_chunks` links a stream of tables chunk by chunk; :func:`link_tracks` is
the same over one table.

Frames are counted by the ``frame`` number (FORMAT.md: 0, 1, 2, ... per time step):
a frame number that never comes counts as a frame in which no track was seen.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pandas as pd

from .assignment import linear_sum_assignment
from .errors import MocapError, ShapeError
from .tables import require_columns

__all__ = ["Tracker", "FilledRow", "link_chunks", "link_tracks"]

logger = logging.getLogger(__name__)

#: Observations kept per track: for the prediction (2) and per side of a gap (5).
_HISTORY = 5
#: Observations after a gap that a fill waits for before it is interpolated.
_AFTER = 5
#: Closed gaps queued before they are interpolated together.
_BATCH = 256
#: Columns a table given to :func:`link_tracks` must have.
_REQUIRED = ("time_ns", "x", "y", "z")


class FilledRow(NamedTuple):
    """A row that fills a gap of a track (:meth:`Tracker.pop_filled`).

    Attributes
    ----------
    frame : int
    time_ns : int
        The frame's stamp, nanoseconds.
    track : int
    marker_world : ndarray, shape (3,)
        The interpolated position, world frame, metres.
    """

    frame: int
    time_ns: int
    track: int
    marker_world: np.ndarray


@dataclass
class _Gap:
    """A gap in a track, closed by an observation, waiting for the points after it.

    Attributes
    ----------
    frames : ndarray of int64, shape (g,)
        The missing frames.
    times_ns : ndarray of int64, shape (g,)
        Their stamps.
    before_t : ndarray, shape (k,)
        The stamps of the observations before the gap, seconds.
    before_world : ndarray, shape (k, 3)
        Their positions, world frame, metres.
    """

    frames: np.ndarray
    times_ns: np.ndarray
    before_t: np.ndarray
    before_world: np.ndarray


@dataclass
class _ClosedGap:
    """A gap waiting to be interpolated, with the observations on both sides of it.

    Attributes
    ----------
    track : int
    frames, times_ns : ndarray of int64, shape (g,)
        The missing frames and their stamps.
    t_s : ndarray, shape (k,)
        The stamps of the observations, seconds since the tracker's first.
    markers_world : ndarray, shape (k, 3)
        Their positions, world frame, metres.
    """

    track: int
    frames: np.ndarray
    times_ns: np.ndarray
    t_s: np.ndarray
    markers_world: np.ndarray


class Tracker:
    """Streaming tracker: gives every 3D point a track id as its frame comes.

    Parameters
    ----------
    gate_m : float, default 0.05
        Largest distance, metres, between a track's predicted position and a point
        it is paired with.
    max_gap_frames : int, default 10
        A track not seen for more than this many consecutive frames ends; a marker
        that comes back later starts a new track.
    fill_gaps : int, default 0
        Fill gaps of up to this many frames inside a track by interpolation
        (0: no filling). Gaps longer than ``max_gap_frames`` end the track and are
        never filled.
    min_length : int, default 1
        Tracks with fewer observations are "short": :meth:`update` still gives
        their points an id at once, and :meth:`pop_short` reports them when they
        end, so that :func:`link_chunks` can drop their rows.

    Notes
    -----
    Call :meth:`update` once per frame in increasing frame order (also for frames
    without points), :meth:`pop_filled` for the rows that fill closed gaps, and
    :meth:`finish` at the end of the stream. :attr:`horizon` tells which frames
    can no longer change: no filled row and no short-track verdict will come for a
    frame before it. Filled rows and short tracks wait until they are popped, so
    pop them regularly (:func:`link_chunks` does, once per chunk).
    """

    def __init__(
        self,
        *,
        gate_m: float = 0.05,
        max_gap_frames: int = 10,
        fill_gaps: int = 0,
        min_length: int = 1,
    ) -> None:
        try:
            good_gate = bool(np.isfinite(gate_m) and gate_m > 0)
        except TypeError:
            good_gate = False
        if not good_gate:
            raise MocapError(f"Expected `gate_m` > 0 metres, got {gate_m!r}.")
        for name, value, low in (
            ("max_gap_frames", max_gap_frames, 0),
            ("fill_gaps", fill_gaps, 0),
            ("min_length", min_length, 1),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise MocapError(f"Expected `{name}` to be an integer >= {low}, got {value!r}.")
        self.gate_m = float(gate_m)
        self.max_gap_frames = int(max_gap_frames)
        self.fill_gaps = min(int(fill_gaps), self.max_gap_frames)
        self.min_length = int(min_length)

        # Open tracks, one row each.
        self._ids = np.empty(0, np.int64)
        self._first_frame = np.empty(0, np.int64)
        self._last_frame = np.empty(0, np.int64)
        self._n_obs = np.empty(0, np.int64)
        self._hist_t = np.empty((0, _HISTORY))  # seconds since the first stamp, NaN = none
        self._hist_world = np.empty((0, _HISTORY, 3))  # newest last

        self._next_id = 0
        self._frame: int | None = None
        self._t0_ns: int | None = None
        # Stamps of the last frames, for the rows that fill a gap.
        self._recent: OrderedDict[int, int] = OrderedDict()
        self._gap_after = np.empty(0, np.int64)  # observations after an open gap, -1: none
        self._gaps: dict[int, _Gap] = {}  # open gaps by track id
        self._to_fill: list[_ClosedGap] = []  # closed gaps, interpolated in batches
        self._filled: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._short: list[int] = []

    # ------------------------------------------------------------------ state
    @property
    def n_open(self) -> int:
        """Number of open (not yet ended) tracks."""
        return int(self._ids.size)

    @property
    def n_tracks(self) -> int:
        """Number of tracks created so far (the next track id)."""
        return self._next_id

    @property
    def horizon(self) -> int | float:
        """First frame whose rows may still change.

        Frames before it are settled: :meth:`pop_filled` will add no row there and
        every track seen there is either long enough or already reported by
        :meth:`pop_short`. ``+inf`` before the first frame and after
        :meth:`finish`.
        """
        if self._frame is None:
            return np.inf
        candidates = [self._frame + 1]
        if self._gaps:
            candidates.append(min(int(gap.frames[0]) for gap in self._gaps.values()))
        if self.fill_gaps and self._ids.size:
            # A track last seen within fill_gaps frames may still get filled rows.
            recent = self._last_frame[self._frame - self._last_frame <= self.fill_gaps]
            if recent.size:
                candidates.append(int(recent.min()) + 1)
        if self.min_length > 1 and self._ids.size:
            short = self._first_frame[self._n_obs < self.min_length]
            if short.size:
                candidates.append(int(short.min()))
        return min(candidates)

    # ----------------------------------------------------------------- update
    def update(self, frame: int, time_ns: int, points: np.ndarray) -> np.ndarray:
        """Give the points of one frame their track ids.

        Parameters
        ----------
        frame : int
            Frame number, larger than that of the previous call.
        time_ns : int
            The frame's stamp, nanoseconds.
        points : array_like, shape (n, 3)
            The frame's points, metres (``n`` may be 0).

        Returns
        -------
        ids : ndarray of int64, shape (n,)
            Track id of each point.
        """
        points = np.asarray(points, dtype=float)
        if points.size == 0:
            points = points.reshape(0, 3)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ShapeError(f"Expected `points` to have shape (n, 3), got {points.shape}.")
        if not np.isfinite(points).all():
            raise MocapError(f"Expected finite `points`, got NaN or inf in frame {frame}.")
        frame = int(frame)
        time_ns = int(time_ns)
        if self._frame is not None and frame <= self._frame:
            raise MocapError(
                f"Expected frames in increasing order, got frame {frame} after frame {self._frame}."
            )
        if self._t0_ns is None:
            self._t0_ns = time_ns
        self._frame = frame
        self._recent[frame] = time_ns
        while next(iter(self._recent)) < frame - self.max_gap_frames - 1:
            self._recent.popitem(last=False)
        t_s = (time_ns - self._t0_ns) * 1e-9

        self._end_tracks(frame - self._last_frame - 1 > self.max_gap_frames)
        ids = np.full(len(points), -1, dtype=np.int64)
        rows, cols = self._assign(t_s, points)
        ids[cols] = self._ids[rows]
        self._observe(rows, cols, frame, t_s, points)
        new = np.flatnonzero(ids < 0)
        if new.size:
            ids[new] = self._start_tracks(frame, t_s, points[new])
        if len(self._to_fill) >= _BATCH:
            self._interpolate()
        return ids

    def _assign(self, t_s: float, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The gated assignment of the open tracks (rows) to the points (cols) at time ``t_s``."""
        rows = cols = np.empty(0, dtype=np.intp)
        if self._ids.size and len(points):
            offset = self._predict(t_s)[:, None, :] - points[None, :, :]
            distance = np.sqrt(np.einsum("tpi,tpi->tp", offset, offset))
            rows, cols = linear_sum_assignment(np.minimum(distance - self.gate_m, 0.0))
            keep = distance[rows, cols] < self.gate_m
            rows, cols = rows[keep], cols[keep]
        return rows, cols

    def _observe(self, rows: np.ndarray, cols: np.ndarray, frame: int, t_s: float, points: np.ndarray) -> None:
        """The open tracks ``rows`` are seen at ``points[cols]``: their histories and gaps move on."""
        if self._gaps:  # a run of observations after a gap ends when a frame is missed
            contiguous = np.zeros(self._ids.size, bool)
            contiguous[rows] = self._last_frame[rows] == frame - 1
            for row in np.flatnonzero((self._gap_after >= 0) & ~contiguous).tolist():
                self._close_gap(row)
        opened = np.empty(0, dtype=np.intp)
        if self.fill_gaps and rows.size:
            missed = frame - self._last_frame[rows] - 1
            opened = rows[(missed >= 1) & (missed <= self.fill_gaps)]
            for row in opened.tolist():
                self._open_gap(row, frame)

        if rows.size:
            self._hist_t[rows, :-1] = self._hist_t[rows, 1:]
            self._hist_world[rows, :-1] = self._hist_world[rows, 1:]
            self._hist_t[rows, -1] = t_s
            self._hist_world[rows, -1] = points[cols]
            self._last_frame[rows] = frame
            self._n_obs[rows] += 1
            if self._gaps:
                growing = rows[self._gap_after[rows] >= 0]
                self._gap_after[growing] += 1
                for row in growing[self._gap_after[growing] >= _AFTER].tolist():
                    self._close_gap(row)
                self._gap_after[opened] = 1

    def _start_tracks(self, frame: int, t_s: float, markers_world: np.ndarray) -> np.ndarray:
        """New tracks for points no track took; their ids."""
        n = len(markers_world)
        new_ids = self._next_id + np.arange(n, dtype=np.int64)
        self._next_id += n
        hist_t = np.full((n, _HISTORY), np.nan)
        hist_t[:, -1] = t_s
        hist_world = np.zeros((n, _HISTORY, 3))
        hist_world[:, -1] = markers_world
        self._ids = np.concatenate([self._ids, new_ids])
        self._first_frame = np.concatenate([self._first_frame, np.full(n, frame)])
        self._last_frame = np.concatenate([self._last_frame, np.full(n, frame)])
        self._n_obs = np.concatenate([self._n_obs, np.ones(n, np.int64)])
        self._gap_after = np.concatenate([self._gap_after, np.full(n, -1)])
        self._hist_t = np.concatenate([self._hist_t, hist_t])
        self._hist_world = np.concatenate([self._hist_world, hist_world])
        return new_ids

    def _predict(self, t_s: float) -> np.ndarray:
        """Constant-velocity prediction of every open track at time ``t_s``: (T, 3)."""
        last_t = self._hist_t[:, -1]
        last = self._hist_world[:, -1]
        dt_hist = last_t - self._hist_t[:, -2]  # NaN for tracks seen once
        ok = dt_hist > 0
        velocity = np.zeros_like(last)
        velocity[ok] = (last[ok] - self._hist_world[ok, -2]) / dt_hist[ok, None]
        return last + velocity * (t_s - last_t)[:, None]

    def _open_gap(self, row: int, frame: int) -> None:
        """Record the gap that the observation at ``frame`` closes in track ``row``."""
        gap_frames = np.arange(self._last_frame[row] + 1, frame, dtype=np.int64)
        times = np.array([self._recent.get(f, -1) for f in gap_frames.tolist()], dtype=np.int64)
        unknown = times < 0
        if unknown.any():  # frames that never came: stamps interpolated
            known_frames = np.fromiter(self._recent.keys(), np.int64, len(self._recent))
            known_times = np.fromiter(self._recent.values(), np.int64, len(self._recent))
            relative = (known_times - known_times[0]).astype(float)
            offsets = np.interp(gap_frames[unknown], known_frames, relative)
            times[unknown] = known_times[0] + np.round(offsets).astype(np.int64)
        have = np.isfinite(self._hist_t[row])
        self._gaps[int(self._ids[row])] = _Gap(
            gap_frames, times, self._hist_t[row, have].copy(), self._hist_world[row, have].copy()
        )

    def _close_gap(self, row: int) -> None:
        """Queue the open gap of track ``row`` for interpolation, with the
        observations after it that are now in the track's history."""
        track = int(self._ids[row])
        gap = self._gaps.pop(track)
        n_after = int(self._gap_after[row])
        self._gap_after[row] = -1
        t_s = np.concatenate([gap.before_t, self._hist_t[row, -n_after:]])
        markers_world = np.concatenate([gap.before_world, self._hist_world[row, -n_after:]])
        self._to_fill.append(_ClosedGap(track, gap.frames, gap.times_ns, t_s, markers_world))

    def _interpolate(self) -> None:
        """Fill the queued gaps: least-squares polynomials in time, batched by degree."""
        by_degree: dict[int, list[_ClosedGap]] = {}
        for gap in self._to_fill:
            by_degree.setdefault(min(3, len(gap.t_s) - 1), []).append(gap)
        self._to_fill = []
        for degree, gaps in by_degree.items():
            n_points = max(len(gap.t_s) for gap in gaps)
            tau = np.zeros((len(gaps), n_points))
            weight = np.zeros((len(gaps), n_points))
            markers_world = np.zeros((len(gaps), n_points, 3))
            centres, scales = [], []
            for i, gap in enumerate(gaps):
                t = gap.t_s
                centre = (gap.times_ns.mean() - self._t0_ns) * 1e-9
                scale = max(float(t[-1] - t[0]), 1e-9)
                tau[i, : len(t)] = (t - centre) / scale
                weight[i, : len(t)] = 1.0
                markers_world[i, : len(t)] = gap.markers_world
                centres.append(centre)
                scales.append(scale)
            powers = np.arange(degree + 1)
            basis = tau[..., None] ** powers  # (k, m, d + 1)
            weighted = np.swapaxes(basis * weight[..., None], 1, 2)
            normal = weighted @ basis + 1e-12 * np.eye(degree + 1)  # ridge: repeated stamps
            coef = np.linalg.solve(normal, weighted @ markers_world)  # (k, d + 1, 3)
            for gap, c, centre, scale in zip(gaps, coef, centres, scales):
                at = ((gap.times_ns - self._t0_ns) * 1e-9 - centre) / scale
                tracks = np.full(len(gap.frames), gap.track, np.int64)
                self._filled.append((gap.frames, gap.times_ns, tracks, (at[:, None] ** powers) @ c))

    def _end_tracks(self, ending: np.ndarray) -> None:
        """Close the tracks where ``ending`` is true."""
        if not ending.any():
            return
        for row in np.flatnonzero(ending & (self._gap_after >= 0)).tolist():
            self._close_gap(row)
        short = ending & (self._n_obs < self.min_length)
        self._short.extend(self._ids[short].tolist())
        keep = ~ending
        self._ids = self._ids[keep]
        self._first_frame = self._first_frame[keep]
        self._last_frame = self._last_frame[keep]
        self._n_obs = self._n_obs[keep]
        self._gap_after = self._gap_after[keep]
        self._hist_t = self._hist_t[keep]
        self._hist_world = self._hist_world[keep]

    # ---------------------------------------------------------------- outputs
    def pop_filled(self) -> list[FilledRow]:
        """Rows that fill the gaps closed since the last call.

        Returns
        -------
        rows : list of FilledRow
            One per filled frame of a track. Frames come in no particular order
            across tracks.
        """
        frames, times, tracks, markers_world = self._pop_filled_arrays()
        return [
            FilledRow(int(f), int(t), int(k), p)
            for f, t, k, p in zip(frames.tolist(), times.tolist(), tracks.tolist(), markers_world)
        ]

    def _pop_filled_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`pop_filled` as arrays: frames, times_ns, tracks (m,) and markers_world (m, 3)."""
        if self._to_fill:
            self._interpolate()
        if not self._filled:
            empty = np.empty(0, np.int64)
            return empty, empty, empty, np.empty((0, 3))
        parts = list(zip(*self._filled))
        self._filled = []
        return tuple(np.concatenate(p) for p in parts)  # type: ignore[return-value]

    def pop_short(self) -> list[int]:
        """Ids of the tracks that ended since the last call with fewer than
        ``min_length`` observations (always empty when ``min_length`` is 1)."""
        short, self._short = self._short, []
        return short

    def finish(self) -> None:
        """End every open track (the stream is over): its gaps are filled with the
        observations there are, and short tracks are reported."""
        self._end_tracks(np.ones(self._ids.size, dtype=bool))
        self._frame = None
        self._recent.clear()


# ---------------------------------------------------------------------- tables
def _check_table(df: pd.DataFrame, what: str = "points table") -> pd.DataFrame:
    return require_columns(df, _REQUIRED, what)


def link_chunks(chunks: Iterable[pd.DataFrame], **tracker_options) -> Iterator[pd.DataFrame]:
    """Link a stream of point tables into tracks, chunk by chunk.

    Parameters
    ----------
    chunks : iterable of DataFrame
        Rows of ``mocap reconstruct`` (FORMAT.md section 4) in frame order: columns
        ``time_ns``, ``x``, ``y``, ``z`` (metres), usually ``frame``, ``n_views``
        and ``residual_px``; other columns are carried along. Without ``frame``,
        each distinct ``time_ns`` is the next frame. A frame may straddle chunks.
    **tracker_options
        ``gate_m``, ``max_gap_frames``, ``fill_gaps``, ``min_length`` of
        :class:`Tracker`.

    Yields
    ------
    DataFrame
        The rows with ``track`` (int64) and ``filled`` (bool) columns added, sorted
        by frame then track, in frame order across chunks. Rows filling gaps have
        ``filled`` True, ``n_views`` 0 and ``residual_px`` NaN (other columns NaN).
        Rows of tracks shorter than ``min_length`` are dropped. Memory stays
        bounded: rows are held back only until their frame is settled
        (:attr:`Tracker.horizon`).
    """
    linker = _ChunkLinker(Tracker(**tracker_options))
    for chunk in chunks:
        out = linker.add(chunk)
        if out is not None:
            yield out
    out = linker.finish()
    if out is not None:
        yield out


class _ChunkLinker:
    """The state of :func:`link_chunks`: the rows of the last frame seen (it may go on in
    the next chunk) and the linked rows not yet settled (:attr:`Tracker.horizon`)."""

    def __init__(self, tracker: Tracker):
        self.tracker = tracker
        self.held: pd.DataFrame | None = None  # rows of the last frame seen (it may go on)
        self.pending: list[pd.DataFrame] = []  # linked rows not yet settled
        self.columns: list[str] | None = None
        self.numbered = False
        self.frame_counter = {"next": 0, "last_time": None}

    def add(self, chunk: pd.DataFrame) -> pd.DataFrame | None:
        """Link a chunk; the rows settled by it (None: none)."""
        chunk = _check_table(chunk)
        if self.columns is None:
            self.columns = [c for c in chunk.columns if c not in ("track", "filled")]
            self.numbered = "frame" not in chunk.columns
            if self.numbered:
                logger.info("points table has no `frame` column: numbering its time steps")
                self.columns.append("frame")
        if ("frame" not in chunk.columns) != self.numbered:
            raise MocapError("Expected every chunk to have a `frame` column, or none.")
        chunk = chunk.drop(columns=[c for c in ("track", "filled") if c in chunk.columns])
        if not len(chunk):
            return None
        if self.numbered:
            stamps = chunk["time_ns"].to_numpy(np.int64)
            chunk = chunk.assign(frame=_number_frames(stamps, self.frame_counter))
        chunk = chunk.iloc[np.argsort(chunk["frame"].to_numpy(), kind="stable")]
        if self.held is not None:
            first = int(chunk["frame"].iloc[0])
            if first < int(self.held["frame"].iloc[0]):
                raise MocapError(
                    f"Expected chunks in frame order, got frame {first} after frame "
                    f"{int(self.held['frame'].iloc[0])}."
                )
            chunk = pd.concat([self.held, chunk], ignore_index=True)
        frames = chunk["frame"].to_numpy()
        tail = int(np.searchsorted(frames, frames[-1], side="left"))
        self.held = chunk.iloc[tail:]
        if not tail:
            return None
        self.pending.append(self._link(chunk.iloc[:tail]))
        return self._settle(final=False)

    def finish(self) -> pd.DataFrame | None:
        """The end of the stream: the rows left."""
        if self.held is not None:
            self.pending.append(self._link(self.held))
        self.tracker.finish()
        if self.columns is None:
            return None
        return self._settle(final=True)

    def _link(self, rows: pd.DataFrame) -> pd.DataFrame:
        """``rows`` (whole frames, in order) with their tracks."""
        try:
            frames = rows["frame"].to_numpy(np.int64)
            times = rows["time_ns"].to_numpy(np.int64)
            markers_world = rows[["x", "y", "z"]].to_numpy(float)
        except (TypeError, ValueError):
            raise MocapError(
                "Expected integer `frame` and `time_ns` and numeric `x`, `y`, `z`, got "
                + ", ".join(f"{c}: {rows[c].dtype}" for c in ("frame", "time_ns", "x", "y", "z"))
                + " (missing values?)."
            ) from None
        ids = np.empty(len(rows), np.int64)
        starts = np.flatnonzero(np.r_[True, frames[1:] != frames[:-1]])
        ends = np.r_[starts[1:], len(rows)]
        for s, e in zip(starts.tolist(), ends.tolist()):
            ids[s:e] = self.tracker.update(frames[s], times[s], markers_world[s:e])
        rows = rows.copy()
        rows["track"] = ids
        rows["filled"] = np.zeros(len(rows), bool)
        return rows

    def _filled_rows(self) -> pd.DataFrame | None:
        """The rows that fill the gaps closed since the last call (None: none)."""
        frames, times, tracks, markers_world = self.tracker._pop_filled_arrays()
        if not len(frames):
            return None
        fill = {"frame": frames, "time_ns": times,
                "x": markers_world[:, 0], "y": markers_world[:, 1], "z": markers_world[:, 2]}
        if "n_views" in self.columns:
            fill["n_views"] = np.zeros(len(frames), np.int64)
        if "residual_px" in self.columns:
            fill["residual_px"] = np.full(len(frames), np.nan)
        fill["track"] = tracks
        fill["filled"] = np.ones(len(frames), bool)
        return pd.DataFrame(fill)

    def _settle(self, final: bool) -> pd.DataFrame | None:
        """The pending and filled rows before the tracker's horizon (all with ``final``),
        short tracks' rows left out, sorted by frame then track (None: none)."""
        parts = [p for p in self.pending if len(p)]
        filled = self._filled_rows()
        if filled is not None:
            parts.append(filled)
        if not parts:
            self.pending = []
            return None
        buffer = pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]
        short = self.tracker.pop_short()
        if short:
            buffer = buffer[~buffer["track"].isin(short)]
        horizon = np.inf if final else self.tracker.horizon
        ready = buffer["frame"].to_numpy() < horizon
        self.pending = [buffer[~ready]] if not ready.all() else []
        out = buffer[ready]
        if not len(out):
            return None
        order = np.lexsort((out["track"].to_numpy(), out["frame"].to_numpy()))
        out = out.iloc[order].reset_index(drop=True)
        return out.reindex(columns=[*self.columns, "track", "filled"])


def _number_frames(times_ns: np.ndarray, counter: dict) -> np.ndarray:
    """Frame numbers for a table without them: each new stamp is the next frame."""
    order = np.argsort(times_ns, kind="stable")
    sorted_t = times_ns[order]
    new = np.r_[True, sorted_t[1:] != sorted_t[:-1]]
    if counter["last_time"] is not None and sorted_t[0] == counter["last_time"]:
        new[0] = False
        counter["next"] -= 1
    numbers = np.empty(len(times_ns), np.int64)
    numbers[order] = counter["next"] + np.cumsum(new) - 1
    counter["next"] = int(numbers[order[-1]]) + 1
    counter["last_time"] = int(sorted_t[-1])
    return numbers


def link_tracks(df: pd.DataFrame, **tracker_options) -> pd.DataFrame:
    """Link the points of a whole table into tracks.

    Parameters
    ----------
    df : DataFrame
        Rows of ``mocap reconstruct``; see :func:`link_chunks`.
    **tracker_options
        ``gate_m``, ``max_gap_frames``, ``fill_gaps``, ``min_length`` of
        :class:`Tracker`.

    Returns
    -------
    DataFrame
        ``df``'s rows (index reset) with ``track`` (int64) and ``filled`` (bool),
        plus the filled rows when ``fill_gaps`` > 0, sorted by frame then track.
    """
    df = _check_table(df)
    parts = list(link_chunks([df], **tracker_options))
    if parts:
        return pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]
    empty = df.iloc[:0].drop(columns=[c for c in ("track", "filled") if c in df.columns])
    empty = empty.reset_index(drop=True)
    if "frame" not in empty.columns:
        empty["frame"] = np.empty(0, np.int64)
    empty["track"] = np.empty(0, np.int64)
    empty["filled"] = np.empty(0, bool)
    return empty
