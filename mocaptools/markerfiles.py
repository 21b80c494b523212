"""Marker files: streaming writers of tracked 3D markers to CSV, C3D, TRC and Parquet.

This module owns the marker files ``mocap reconstruct`` writes: the writers behind
one interface (:class:`PointsWriter`, opened by :func:`open_points_writer` from
the output's extension), the checks of the rows they take, and the spool of the C3D
and TRC writers. The bytes of a C3D file are :mod:`mocaptools.c3d`'s, the text
rows of CSV and TRC :mod:`mocaptools.textrows`'.

Every writer takes chunks of tracked rows (the columns of ``mocap reconstruct``,
FORMAT.md section 4, plus ``track`` and ``filled`` from :mod:`mocaptools.tracking`)
in frame order, and holds a bounded amount of them in memory, whatever the
session's length. Its output appears whole or not at all: it is written to a hidden
temporary file beside the target and renamed onto it by :meth:`PointsWriter.close`;
an exception inside the ``with`` block leaves neither the target nor a temporary
file.

============  =================================================================
extension     content
============  =================================================================
``.csv``      ``time_ns,frame,track,x,y,z,n_views,residual_px,filled,static``, one
              row per point, metres (``%.6f``: micrometres), written as chunks come.
``.parquet``  the same columns, one row group per chunk (needs pyarrow).
``.c3d``      the standard motion-capture file (Intel, floating point, mm): one
              point per track, labelled ``T0000``, ``T0001``, ...; every frame
              from the first to the last; the fourth word of each point as the
              C3D specification has it (:mod:`mocaptools.c3d`). Frame counts past
              65535 are in ``TRIAL:ACTUAL_START_FIELD``/``ACTUAL_END_FIELD`` and
              ``POINT:LONG_FRAMES``.
``.trc``      the OpenSim / Pose2Sim marker table (tab separated), one marker per
              track, in ``units`` (m by default, or mm; the header's ``Units``
              says which), ``NaN`` in the three cells of a marker absent from a
              frame; ``Time`` from the frames' stamps, 0 at the first frame.
============  =================================================================

Rows flagged ``static`` (fixed reflections of the room, kept on request:
:mod:`mocaptools.reflections`) are points of their own in C3D and TRC: the static
rows of track 2 are the point ``S0002`` (its other rows, if any, stay ``T0002``),
described as "static reflection" in C3D.

C3D and TRC list every track in every frame, and the number of tracks and frames
is in their header, known only at the end: the rows are spooled to an anonymous
temporary file and the output is assembled at :meth:`PointsWriter.close`, reading
the spool back in blocks of frames (memory: one block of frames x all tracks).

Up axis. Coordinates are in the world frame of FORMAT.md (z up). With ``up="y"``
the C3D and TRC writers write world ``(x, y, z)`` as ``(x, z, -y)`` (a rotation
of -90 degrees about x: y is up, as OpenSim and Pose2Sim expect); CSV and Parquet
always stay in the world frame. C3D files name their up axis in
``POINT:X_SCREEN`` / ``POINT:Y_SCREEN``, which C3D viewers use to orient their
3-D view.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import numpy as np
import pandas as pd

from . import c3d
from .errors import MocapError
from .files import atomic_path
from .tables import require_columns
from .textrows import TextColumn, format_rows

__all__ = ["COLUMNS", "SUFFIXES", "PointsWriter", "open_points_writer"]

logger = logging.getLogger(__name__)

#: Columns of the CSV and Parquet outputs, in order.
COLUMNS = ("time_ns", "frame", "track", "x", "y", "z", "n_views", "residual_px", "filled", "static")
_REQUIRED = ("time_ns", "frame", "track", "x", "y", "z")
_UNITS = {"m": 1.0, "mm": 1000.0}
#: Per up axis, the world axis and sign of each of the C3D and TRC files' x, y, z.
_UP_AXES = {"z": ((0, 1.0), (1, 1.0), (2, 1.0)), "y": ((0, 1.0), (2, 1.0), (1, -1.0))}

#: One spooled row of the C3D and TRC writers; ``point`` is ``2 * track + static``,
#: ``position_m`` in the file's axes (see `_UP_AXES`), ``cameras`` the C3D word's seven bits.
_SPOOL = np.dtype([("frame", "<i8"), ("point", "<i8"), ("position_m", "<f8", (3,)), ("filled", "?"),
                   ("residual_mm", "<f4"), ("cameras", "u1")])
#: One spooled frame stamp of the TRC writer.
_STAMP = np.dtype([("frame", "<i8"), ("time_ns", "<i8")])
#: Bytes of dense frame data (frames x tracks) assembled at a time.
_BLOCK_BYTES = 2 << 20
#: Rows read back from a spool at a time.
_READ_ROWS = 1 << 14


def open_points_writer(
    path: str | os.PathLike, *, rate_hz: float, units: str = "m", up: str = "z"
) -> PointsWriter:
    """Open a streaming writer for tracked points, chosen by ``path``'s extension.

    Parameters
    ----------
    path : str or PathLike
        Output file: ``.csv``, ``.c3d``, ``.trc`` or ``.parquet``.
    rate_hz : float
        Frame rate, Hz (C3D ``POINT:RATE``, TRC ``DataRate``); CSV and Parquet do
        not record it and also accept 0 (unknown).
    units : {"m", "mm"}, default "m"
        Length unit of a TRC file. C3D files are always in millimetres, CSV and
        Parquet files always in metres (FORMAT.md).
    up : {"z", "y"}, default "z"
        Up axis of a C3D or TRC file: ``"z"`` writes the world frame as it is,
        ``"y"`` writes world ``(x, y, z)`` as ``(x, z, -y)`` (OpenSim, Pose2Sim).
        CSV and Parquet files are always in the world frame.

    Returns
    -------
    PointsWriter
        A context manager; :meth:`PointsWriter.write` chunks, then close it.

    Raises
    ------
    MocapError
        An unknown extension, a bad rate, unit or up axis, missing pyarrow for
        ``.parquet``, or an output that cannot be created.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    writer = _WRITERS.get(suffix)
    if writer is None:
        got = f"'{path.suffix}'" if path.suffix else "no extension"
        raise MocapError(
            f"{path}: cannot write points to {got}; expected one of {', '.join(SUFFIXES)}."
        )
    return writer(path, rate_hz=rate_hz, units=units, up=up)


class PointsWriter:
    """Base of the streaming point writers; use :func:`open_points_writer`.

    Parameters
    ----------
    path : Path
        Output file.
    rate_hz : float
        Frame rate, Hz.
    units : {"m", "mm"}
        See :func:`open_points_writer`.
    up : {"z", "y"}
        See :func:`open_points_writer`.

    Attributes
    ----------
    n_rows : int
        Rows written so far.
    """

    suffix: ClassVar[str] = ""
    #: Whether the format records the frame rate (C3D, TRC); others accept 0.
    _needs_rate: ClassVar[bool] = False
    #: Whether ``up`` turns the coordinates (C3D, TRC); others stay in the world frame.
    _turns_up: ClassVar[bool] = False

    def __init__(self, path: str | os.PathLike, *, rate_hz: float, units: str = "m",
                 up: str = "z") -> None:
        self.path = Path(path)
        try:
            rate_hz = float(rate_hz)
        except (TypeError, ValueError):
            raise MocapError(f"Expected `rate_hz` to be a number, got {rate_hz!r}.") from None
        good = rate_hz > 0 if self._needs_rate else rate_hz >= 0
        if not (math.isfinite(rate_hz) and good):
            expected = "> 0" if self._needs_rate else ">= 0 (0: unknown)"
            raise MocapError(f"{self.path}: expected `rate_hz` {expected}, got {rate_hz!r}.")
        if units not in _UNITS:
            raise MocapError(f"Expected `units` to be one of {sorted(_UNITS)}, got {units!r}.")
        if not isinstance(up, str) or up not in _UP_AXES:
            raise MocapError(
                f"{self.path}: expected the up axis `up` to be 'z' (the world frame) or 'y' "
                f"(world (x, y, z) written as (x, z, -y)), got {up!r}."
            )
        if up != "z" and not self._turns_up:
            logger.info("%s: %s files stay in the world frame (z up); up=%r applies to C3D and "
                        "TRC files only", self.path, self.suffix, up)
        self.rate_hz = rate_hz
        self.units = units
        self.up = up
        self.n_rows = 0
        self._last_frame: int | None = None
        self._last_tracks = np.empty(0, np.int64)  # tracks of the last frame written
        self._closed = False
        self._stack = contextlib.ExitStack()
        try:
            self._tmp = self._stack.enter_context(atomic_path(self.path))
        except OSError as exc:
            raise MocapError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        try:
            self._open()
        except BaseException as exc:
            self._abort(exc)
            raise

    # -------------------------------------------------------------- interface
    def write(self, rows: pd.DataFrame) -> None:
        """Add a chunk of tracked rows.

        Parameters
        ----------
        rows : DataFrame
            Columns ``time_ns``, ``frame``, ``track``, ``x``, ``y``, ``z`` (metres,
            world frame) and, optionally, ``n_views`` (default 0), ``residual_px``
            (default NaN), ``filled`` and ``static`` (default False), and for the
            fourth word of C3D points ``residual_mm`` (the RMS distance of the
            point's rays from it, mm; default NaN: unknown) and ``cameras`` (int,
            bit i set if the rig's i-th camera saw the point; default 0); other
            columns are ignored.
            Chunks come in frame order (a frame may straddle two chunks); within a
            chunk any order. C3D and TRC take at most one row per track and frame.
        """
        if self._closed:
            raise MocapError(f"{self.path}: writer is closed.")
        try:
            table = self._prepare(rows)
            if table is not None:
                self._write(table)
                self.n_rows += len(table["frame"])
        except BaseException as exc:
            self._abort(exc)
            raise

    def close(self) -> None:
        """Finish the output and move it into place (a second call does nothing)."""
        if self._closed:
            return
        try:
            self._finish()
        except BaseException as exc:
            self._abort(exc)
            raise
        self._closed = True
        try:
            self._stack.close()
        except OSError as exc:
            raise MocapError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        logger.info("wrote %d rows to %s", self.n_rows, self.path)

    def abort(self) -> None:
        """Give up: discard everything written; the target is left untouched."""
        self._abort(None)

    def __enter__(self) -> "PointsWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self._abort(exc)
        return False

    # ------------------------------------------------------------- internals
    def _abort(self, exc: BaseException | None) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._discard()
        error = exc if exc is not None else MocapError("aborted")
        # Throwing into atomic_path removes the temporary file.
        self._stack.__exit__(type(error), error, error.__traceback__)

    def _prepare(self, rows: pd.DataFrame) -> dict[str, np.ndarray] | None:
        """Check a chunk and return its columns as arrays sorted by (frame, track)."""
        require_columns(rows, _REQUIRED, f"rows for {self.path}")
        if len(rows) == 0:
            return None
        table = _columns(rows, self.path)
        order = np.lexsort((table["track"], table["frame"]))
        if not (order == np.arange(len(order))).all():
            table = {k: v[order] for k, v in table.items()}
        frame = table["frame"]
        if self._last_frame is not None and frame[0] < self._last_frame:
            raise MocapError(
                f"{self.path}: expected chunks in frame order, got frame {frame[0]} after "
                f"frame {self._last_frame}."
            )
        finite = np.isfinite(table["x"]) & np.isfinite(table["y"]) & np.isfinite(table["z"])
        if not finite.all():
            bad = int(np.flatnonzero(~finite)[0])
            raise MocapError(
                f"{self.path}: expected finite x, y, z, got {np.count_nonzero(~finite)} rows "
                f"with NaN or inf (first: frame {frame[bad]}, track {table['track'][bad]})."
            )
        if self._one_per_track:
            self._check_one_per_track(frame, table["track"])
        self._last_frame = int(frame[-1])
        return table

    def _check_one_per_track(self, frame: np.ndarray, track: np.ndarray) -> None:
        """Raise if a track comes twice in a frame, within the chunk or across the last two chunks."""
        same = (frame[1:] == frame[:-1]) & (track[1:] == track[:-1])
        if frame[0] == self._last_frame:
            first = frame == frame[0]
            again = np.isin(track[first], self._last_tracks)
        else:
            again = np.zeros(1, bool)
        if same.any() or again.any():
            i = int(np.flatnonzero(same)[0]) if same.any() else int(np.flatnonzero(again)[0])
            raise MocapError(
                f"{self.path}: expected at most one row per track and frame, got track "
                f"{track[i]} twice in frame {frame[i]}."
            )
        last = frame == frame[-1]
        if frame[-1] == self._last_frame:
            self._last_tracks = np.concatenate([self._last_tracks, track[last]])
        else:
            self._last_tracks = track[last]

    _one_per_track: ClassVar[bool] = False

    def _open(self) -> None:
        raise NotImplementedError

    def _write(self, table: dict[str, np.ndarray]) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def _discard(self) -> None:
        """Release open files after a failure (the temporary file is removed)."""


#: The columns a writer reads: name, type and the default of a missing or empty cell
#: (None: required, no default).
_COLUMN_TYPES = (
    ("time_ns", np.int64, None), ("frame", np.int64, None), ("track", np.int64, None),
    ("x", np.float64, None), ("y", np.float64, None), ("z", np.float64, None),
    ("n_views", np.int64, 0), ("residual_px", np.float64, np.nan), ("filled", bool, False),
    ("static", bool, False), ("residual_mm", np.float64, np.nan), ("cameras", np.int64, 0),
)


def _columns(rows: pd.DataFrame, path: Path) -> dict[str, np.ndarray]:
    """The columns of a chunk (`_COLUMN_TYPES`) as arrays, defaults filled in."""
    n = len(rows)
    table = {}
    for name, dtype, default in _COLUMN_TYPES:
        if name not in rows.columns:
            table[name] = np.full(n, default, dtype=dtype)
            continue
        values = rows[name]
        if default is not None and values.isna().any():
            values = values.fillna(default)
        try:
            table[name] = values.to_numpy(dtype=dtype)
        except (TypeError, ValueError):
            raise MocapError(
                f"{path}: expected column `{name}` of {np.dtype(dtype).name}, "
                f"got {values.dtype}."
            ) from None
    return table


# ---------------------------------------------------------------------- CSV
class _CsvWriter(PointsWriter):
    """The CSV of ``mocap reconstruct`` (FORMAT.md section 4), rows written as chunks come."""

    suffix = ".csv"

    #: Decimals per column (None: integer or boolean).
    _DECIMALS: ClassVar[dict[str, int]] = {"x": 6, "y": 6, "z": 6, "residual_px": 6}

    def _open(self) -> None:
        self._stream = open(self._tmp, "wb")
        self._stream.write((",".join(COLUMNS) + "\n").encode())

    def _write(self, table):
        columns = [TextColumn(table[name], self._DECIMALS.get(name)) for name in COLUMNS]
        for text in format_rows(columns, ","):
            self._stream.write(text)

    def _finish(self):
        self._stream.close()

    def _discard(self):
        self._stream.close()


# ------------------------------------------------------------------ Parquet
class _ParquetWriter(PointsWriter):
    """The CSV's columns as Parquet (pyarrow), one row group per chunk."""

    suffix = ".parquet"

    def _open(self) -> None:
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise MocapError(
                f"{self.path}: writing .parquet files needs pyarrow; install it "
                f"(pip install pyarrow) or write .csv instead."
            ) from None
        self._pa = pa
        types = {"x": pa.float64(), "y": pa.float64(), "z": pa.float64(),
                 "residual_px": pa.float64(), "filled": pa.bool_(), "static": pa.bool_()}
        self._schema = pa.schema([(name, types.get(name, pa.int64())) for name in COLUMNS])
        self._writer = pq.ParquetWriter(self._tmp, self._schema)

    def _write(self, table):
        arrays = [self._pa.array(table[name], type=field.type) for name, field in
                  zip(COLUMNS, self._schema)]
        self._writer.write_table(self._pa.Table.from_arrays(arrays, schema=self._schema))

    def _finish(self):
        self._writer.close()

    def _discard(self):
        self._writer.close()


# ----------------------------------------------------------------- spooling
class _SpoolingWriter(PointsWriter):
    """Rows go to an anonymous temporary file; the output is assembled at close."""

    _one_per_track = True
    _needs_rate = True
    _turns_up = True

    def _open(self) -> None:
        # Anonymous files beside the output: gone when closed, or if the process dies.
        prefix = f".{self.path.name}."
        self._spool = tempfile.TemporaryFile(dir=self.path.parent, prefix=prefix)
        self._stamps = tempfile.TemporaryFile(dir=self.path.parent, prefix=prefix)
        self._points = np.empty(0, np.int64)   # the points' keys, 2 * track + static, sorted
        self._first_frame: int | None = None
        self._first_time_ns: int | None = None
        self._max_abs_m = 0.0
        self._prev_stamp_frame: int | None = None

    def _write(self, table):
        n = len(table["frame"])
        rows = np.empty(n, _SPOOL)
        rows["frame"] = table["frame"]
        rows["point"] = _point_keys(table)
        for i, (axis, sign) in enumerate(_UP_AXES[self.up]):
            values = table[("x", "y", "z")[axis]]
            rows["position_m"][:, i] = values if sign > 0 else -values
            self._max_abs_m = max(self._max_abs_m, float(values.max()), -float(values.min()))
        rows["filled"] = table["filled"]
        rows["residual_mm"] = table["residual_mm"]
        rows["cameras"] = table["cameras"] & c3d.CAMERA_BITS
        self._spool.write(memoryview(rows).cast("B"))
        self._points = np.union1d(self._points, rows["point"])

        frame = table["frame"]
        starts = np.flatnonzero(np.r_[True, frame[1:] != frame[:-1]])
        if self._first_frame is None:
            self._first_frame = int(frame[0])
            self._first_time_ns = int(table["time_ns"][0])
        elif frame[0] == self._prev_stamp_frame:
            starts = starts[1:]  # this frame's stamp is spooled already
        stamps = np.empty(len(starts), _STAMP)
        stamps["frame"] = frame[starts]
        stamps["time_ns"] = table["time_ns"][starts]
        self._stamps.write(memoryview(stamps).cast("B"))
        self._prev_stamp_frame = int(frame[-1])

    def _discard(self):
        self._spool.close()
        self._stamps.close()

    def _finish(self):
        self._spool.flush()
        self._stamps.flush()
        try:
            with open(self._tmp, "wb") as out:
                self._assemble(out)
        finally:
            self._discard()

    @property
    def _n_frames(self) -> int:
        return 0 if self._first_frame is None else self._last_frame - self._first_frame + 1

    def _dense_blocks(self, bytes_per_track: int) -> Iterator[_Block]:
        """Yield the spooled rows as dense `_Block` s of consecutive frames.

        A block has about ``_BLOCK_BYTES / (bytes_per_track * n_points)`` frames.
        """
        if self._first_frame is None:
            return
        per_block = max(1, _BLOCK_BYTES // (bytes_per_track * max(1, len(self._points))))
        span = (self._first_frame, self._last_frame, per_block)
        rows_iter = _spool_blocks(self._spool, _SPOOL, *span)
        stamp_iter = _spool_blocks(self._stamps, _STAMP, *span)
        prev_stamp = None
        for rows, stamps in zip(rows_iter, stamp_iter):
            times_ns = self._frame_times(stamps, prev_stamp)
            if len(stamps.rows):
                prev_stamp = stamps.rows[-1:]
            yield self._dense_block(rows, times_ns)

    def _dense_block(self, part: _SpoolPart, times_ns: np.ndarray) -> _Block:
        """The spooled rows of frames ``[part.first_frame, part.end_frame)``, every point in every frame."""
        n = part.end_frame - part.first_frame
        n_points = len(self._points)
        points_m = np.zeros((n, n_points, 3))
        present = np.zeros((n, n_points), bool)
        filled = np.zeros((n, n_points), bool)
        residual_mm = np.full((n, n_points), np.nan, np.float32)
        cameras = np.zeros((n, n_points), np.uint8)
        rows = part.rows
        fi = rows["frame"] - part.first_frame
        ti = np.searchsorted(self._points, rows["point"])
        points_m[fi, ti] = rows["position_m"]
        present[fi, ti] = True
        filled[fi, ti] = rows["filled"]
        residual_mm[fi, ti] = rows["residual_mm"]
        cameras[fi, ti] = rows["cameras"]
        return _Block(part.first_frame, points_m, present, filled, residual_mm, cameras, times_ns)

    def _frame_times(self, stamps: _SpoolPart, prev_stamp: np.ndarray | None) -> np.ndarray:
        """The stamp of every frame of a block: its own, or interpolated between its neighbours'."""
        known = [s for s in (prev_stamp, stamps.rows, stamps.next_row) if s is not None and len(s)]
        known = np.concatenate(known)
        rel = (known["time_ns"] - self._first_time_ns).astype(float)
        frames = np.arange(stamps.first_frame, stamps.end_frame)
        times = np.round(np.interp(frames, known["frame"], rel)).astype(np.int64)
        times += self._first_time_ns
        own = stamps.rows
        exact = np.searchsorted(own["frame"], frames)
        hit = exact < len(own)
        hit[hit] = own["frame"][exact[hit]] == frames[hit]
        times[hit] = own["time_ns"][exact[hit]]
        return times

    def _assemble(self, out) -> None:
        raise NotImplementedError


@dataclass(frozen=True)
class _Block:
    """Consecutive frames of a C3D or TRC file, every point in every frame.

    Attributes
    ----------
    first_frame : int
    points_m : ndarray, shape (f, n_points, 3)
        Positions, metres, in the file's axes (zero where absent).
    present, filled : ndarray, shape (f, n_points) bool
    residual_mm : ndarray, shape (f, n_points) float32
        NaN where absent or unknown.
    cameras : ndarray, shape (f, n_points) uint8
        The C3D word's camera bits.
    times_ns : ndarray, shape (f,) int64
        Interpolated for frames without rows.
    """

    first_frame: int
    points_m: np.ndarray
    present: np.ndarray
    filled: np.ndarray
    residual_mm: np.ndarray
    cameras: np.ndarray
    times_ns: np.ndarray


@dataclass(frozen=True)
class _SpoolPart:
    """The spooled rows of frames ``first_frame <= frame < end_frame``, and the first row after them.

    Attributes
    ----------
    first_frame, end_frame : int
    rows : ndarray of the spool's dtype, shape (k,)
    next_row : ndarray, shape (1,), or None
        None at the end of the spool.
    """

    first_frame: int
    end_frame: int
    rows: np.ndarray
    next_row: Optional[np.ndarray]


def _point_keys(table: dict[str, np.ndarray]) -> np.ndarray:
    """Each row's point of a C3D or TRC file: ``2 * track + static``."""
    return 2 * table["track"] + table["static"]


def _point_labels(points: np.ndarray) -> list[str]:
    """``T`` and the track for a track's point, ``S`` and the track for its static rows."""
    return [f"{'S' if key & 1 else 'T'}{key >> 1:04d}" for key in points.tolist()]


def _spool_blocks(stream, dtype: np.dtype, first: int, last: int, per_block: int) -> Iterator[_SpoolPart]:
    """Read a frame-ordered spool back as parts of ``per_block`` frames, ``_READ_ROWS`` rows at a time."""
    stream.seek(0)
    carry = np.empty(0, dtype)
    eof = False
    f0 = first
    while f0 <= last:
        f1 = min(f0 + per_block, last + 1)
        while not eof and (not len(carry) or carry["frame"][-1] < f1):
            data = stream.read(_READ_ROWS * dtype.itemsize)
            if not data:
                eof = True
                break
            carry = np.concatenate([carry, np.frombuffer(data, dtype)])
        cut = int(np.searchsorted(carry["frame"], f1))
        yield _SpoolPart(f0, f1, carry[:cut], carry[cut:cut + 1] if cut < len(carry) else None)
        carry = carry[cut:].copy()  # not a view: frees what was read before
        f0 = f1


# ---------------------------------------------------------------------- C3D
class _C3dWriter(_SpoolingWriter):
    """The C3D file (:mod:`mocaptools.c3d`): one point per track, every frame from the first to the last."""

    suffix = ".c3d"

    def _layout(self, points: np.ndarray, n_frames: int, first_frame: int, scale: float) -> c3d.C3dLayout:
        descriptions = ["static reflection" if key & 1 else "" for key in points.tolist()]
        return c3d.C3dLayout(_point_labels(points), descriptions, n_frames, first_frame, self.rate_hz, scale,
                             self.up)

    def _write(self, table):
        points = np.union1d(self._points, _point_keys(table))
        grew_large = len(points) > len(self._points) and len(points) > 10000
        if grew_large and (
            len(points) > c3d.MAX_POINTS
            or len(c3d.parameter_section(self._layout(points, 0, 1, -1.0), 0))
            > c3d.BLOCK_BYTES * c3d.MAX_PARAMETER_BLOCKS
        ):
            raise MocapError(
                f"{self.path}: too many tracks for a C3D file, got {len(points)} (at most "
                f"about 20000 fit); drop short tracks (min_length) or write .csv or .parquet."
            )
        super()._write(table)

    def _assemble(self, out) -> None:
        n_frames = self._n_frames
        first_frame = (self._first_frame + 1) if n_frames else 1  # C3D counts from 1
        max_mm = self._max_abs_m * 1000.0
        # C3D asks for a real scale even in floating point (it scales the residual).
        scale = -(max_mm / 32000.0) if max_mm > 0 else -1.0
        layout = self._layout(self._points, n_frames, first_frame, scale)
        data_start = c3d.data_start(layout)
        out.write(c3d.header(layout, data_start))
        out.write(c3d.parameter_section(layout, data_start))

        written = 0
        for part in self._dense_blocks(72):
            word = c3d.fourth_word(part.present, part.filled, part.residual_mm, part.cameras, abs(scale))
            data = c3d.point_data(part.points_m * 1000.0, word)
            out.write(data)
            written += len(data)
        out.write(b"\0" * (-written % c3d.BLOCK_BYTES))


# ---------------------------------------------------------------------- TRC
class _TrcWriter(_SpoolingWriter):
    """The TRC marker table of OpenSim and Pose2Sim: one marker per track, every frame."""

    suffix = ".trc"

    def _assemble(self, out) -> None:
        text = io.TextIOWrapper(out, encoding="utf-8", newline="\n")
        n_tracks = len(self._points)
        n_frames = self._n_frames
        factor = _UNITS[self.units]
        labels = _point_labels(self._points)
        rate = f"{self.rate_hz:g}"
        start = (self._first_frame + 1) if n_frames else 1
        text.write(f"PathFileType\t4\t(X/Y/Z)\t{self.path.name}\n")
        text.write(
            "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
            "OrigDataStartFrame\tOrigNumFrames\n"
        )
        values = [rate, rate, n_frames, n_tracks, self.units, rate, start, n_frames]
        text.write("\t".join(map(str, values)) + "\n")
        text.write("Frame#\tTime" + "".join(f"\t{name}\t\t" for name in labels) + "\n")
        text.write("\t" + "".join(f"\tX{i}\tY{i}\tZ{i}" for i in range(1, n_tracks + 1)) + "\n")
        text.write("\n")
        text.flush()
        text.detach()
        decimals = 6 if self.units == "m" else 3  # micrometres
        row_number = 1
        for part in self._dense_blocks(72):
            n = len(part.times_ns)
            coords = np.where(part.present[..., None], part.points_m * factor, np.nan)
            coords = coords.reshape(n, 3 * n_tracks)
            columns = [TextColumn(np.arange(row_number, row_number + n), None),
                       TextColumn((part.times_ns - self._first_time_ns) * 1e-9, 6)]
            columns += [TextColumn(coords[:, j], decimals) for j in range(3 * n_tracks)]
            # A missing marker is NaN, not empty: OpenSim's reader drops empty trailing cells.
            for chunk in format_rows(columns, "\t", missing=b"NaN"):
                out.write(chunk)
            row_number += n


_WRITERS: dict[str, type[PointsWriter]] = {
    w.suffix: w for w in (_C3dWriter, _CsvWriter, _ParquetWriter, _TrcWriter)
}
#: Extensions :func:`open_points_writer` knows.
SUFFIXES = tuple(sorted(_WRITERS))
