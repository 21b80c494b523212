"""Streaming writers for tracked 3D markers: CSV, C3D, TRC and Parquet.

:func:`open_points_writer` picks the writer from the output's extension. Every
writer takes chunks of tracked rows (the columns of ``mocap reconstruct``, FORMAT.md
section 4, plus ``track`` and ``filled`` from :mod:`mocaptools.tracking`) in frame
order, and holds a bounded amount of them in memory, whatever the session's length.
Its output appears whole or not at all: it is written to a hidden temporary file
beside the target and renamed onto it by :meth:`PointsWriter.close`; an exception
inside the ``with`` block leaves neither the target nor a temporary file.

============  =================================================================
extension     content
============  =================================================================
``.csv``      ``time_ns,frame,track,x,y,z,n_views,residual_px,filled,static``, one
              row per point, metres (``%.6f``: micrometres), written as chunks come.
``.parquet``  the same columns, one row group per chunk (needs pyarrow).
``.c3d``      the standard motion-capture file (Intel, floating point, mm): one
              point per track, labelled ``T0000``, ``T0001``, ...; every frame
              from the first to the last; the fourth word of each point as the
              C3D specification has it (below). Frame counts past 65535 are in
              ``TRIAL:ACTUAL_START_FIELD``/``ACTUAL_END_FIELD`` and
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
``POINT:X_SCREEN`` / ``POINT:Y_SCREEN`` (the axes to the right and up on screen:
``+X``, and ``+Z`` or ``+Y``), which C3D viewers use to orient their 3-D view.

The C3D point's fourth word. The file stores floating-point data, so the fourth
word is a float whose value is a signed 16-bit integer (c3d.org, "3D Data -
Floating-point Format"): -1 for a point absent from the frame; 0 for a point
that was not measured (a gap filled by tracking); for a measured point, the
low byte holds its residual, the RMS distance of its rays from the point in mm
(``residual_mm``) divided by ``|POINT:SCALE|`` and rounded, kept within 1-255
(1 also when no residual is known), and bits 0-6 of the high byte the cameras
that saw it (``cameras``: bit i for the rig's i-th camera; the spec's seven
bits hold the rig's first seven cameras, views of later ones are not recorded
in the word). A spec reader (py-c3d, BTK/Mokka, Vicon) gets the residual in mm
as ``(word & 0xFF) * |POINT:SCALE|`` and the cameras as ``(word >> 8) & 0x7F``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pandas as pd

from . import __version__
from .errors import MocapError
from .files import atomic_path
from .tables import require_columns

__all__ = ["COLUMNS", "SUFFIXES", "PointsWriter", "open_points_writer"]

logger = logging.getLogger(__name__)

#: Columns of the CSV and Parquet outputs, in order.
COLUMNS = ("time_ns", "frame", "track", "x", "y", "z", "n_views", "residual_px", "filled", "static")
_REQUIRED = ("time_ns", "frame", "track", "x", "y", "z")
_UNITS = {"m": 1.0, "mm": 1000.0}
#: Per up axis, the world axis and sign of each of the C3D and TRC files' x, y, z.
_UP_AXES = {"z": ((0, 1.0), (1, 1.0), (2, 1.0)), "y": ((0, 1.0), (2, 1.0), (1, -1.0))}

#: One spooled row of the C3D and TRC writers; ``point`` is ``2 * track + static``,
#: ``xyz`` in the file's axes (see `_UP_AXES`), ``cameras`` the C3D word's seven bits.
_SPOOL = np.dtype([("frame", "<i8"), ("point", "<i8"), ("xyz", "<f8", (3,)), ("filled", "?"),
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
        n = len(rows)
        if n == 0:
            return None

        def column(name, dtype, default):
            if name not in rows.columns:
                return np.full(n, default, dtype=dtype)
            values = rows[name]
            if default is not None and values.isna().any():
                values = values.fillna(default)
            try:
                return values.to_numpy(dtype=dtype)
            except (TypeError, ValueError):
                raise MocapError(
                    f"{self.path}: expected column `{name}` of {np.dtype(dtype).name}, "
                    f"got {values.dtype}."
                ) from None

        table = {
            "time_ns": column("time_ns", np.int64, None),
            "frame": column("frame", np.int64, None),
            "track": column("track", np.int64, None),
            "x": column("x", np.float64, None),
            "y": column("y", np.float64, None),
            "z": column("z", np.float64, None),
            "n_views": column("n_views", np.int64, 0),
            "residual_px": column("residual_px", np.float64, np.nan),
            "filled": column("filled", bool, False),
            "static": column("static", bool, False),
            "residual_mm": column("residual_mm", np.float64, np.nan),
            "cameras": column("cameras", np.int64, 0),
        }
        order = np.lexsort((table["track"], table["frame"]))
        if not (order == np.arange(n)).all():
            table = {k: v[order] for k, v in table.items()}
        frame = table["frame"]
        if self._last_frame is not None and frame[0] < self._last_frame:
            raise MocapError(
                f"{self.path}: expected chunks in frame order, got frame {frame[0]} after "
                f"frame {self._last_frame}."
            )
        xyz_ok = np.isfinite(table["x"]) & np.isfinite(table["y"]) & np.isfinite(table["z"])
        if not xyz_ok.all():
            bad = int(np.flatnonzero(~xyz_ok)[0])
            raise MocapError(
                f"{self.path}: expected finite x, y, z, got {np.count_nonzero(~xyz_ok)} rows "
                f"with NaN or inf (first: frame {frame[bad]}, track {table['track'][bad]})."
            )
        if self._one_per_track:
            track = table["track"]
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
        self._last_frame = int(frame[-1])
        return table

    _one_per_track: ClassVar[bool] = False

    def _open(self) -> None:
        raise NotImplementedError

    def _write(self, table: dict[str, np.ndarray]) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def _discard(self) -> None:
        """Release open files after a failure (the temporary file is removed)."""


# --------------------------------------------------------------- text rows
_POW10 = 10 ** np.arange(19, dtype=np.int64)
#: Bytes of text assembled at a time by :func:`_format_rows`.
_TEXT_BYTES = 2 << 20


def _digits(values: np.ndarray, min_digits: int) -> tuple[np.ndarray, np.ndarray]:
    """Decimal digits of non-negative integers.

    Returns ``chars`` (n, w) uint8 ASCII digits, right-aligned, and ``keep`` (n, w)
    bool, false for the leading zeros beyond ``min_digits``.
    """
    width = max(min_digits, len(str(int(values.max()))) if values.size else 1)
    chars = ((values[:, None] // _POW10[:width][::-1]) % 10).astype(np.uint8)
    chars += ord("0")
    n_digits = 1 + (values[:, None] >= _POW10[1:width]).sum(axis=1)
    keep = np.arange(width) >= (width - np.maximum(n_digits, min_digits))[:, None]
    return chars, keep


def _text_column(values: np.ndarray, decimals: int | None,
                 missing: bytes = b"") -> list[tuple[np.ndarray, np.ndarray]]:
    """The (chars, keep) pieces of one column: integers (``decimals`` None), booleans
    (``True``/``False``) or fixed-point floats (``'%.{decimals}f'``, ``missing`` if not
    finite)."""
    n = len(values)
    if values.dtype == bool:
        true, false = np.frombuffer(b"True ", np.uint8), np.frombuffer(b"False", np.uint8)
        chars = np.where(values[:, None], true, false)
        keep = np.ones((n, 5), bool)
        keep[:, 4] = ~values
        return [(chars, keep)]
    if decimals is None:
        values = values.astype(np.int64, copy=False)
        chars, keep = _digits(np.abs(values), 1)
        negative, finite = values < 0, None
    else:
        finite = np.isfinite(values)
        scaled = np.rint(np.abs(np.where(finite, values, 0.0)) * 10.0**decimals).astype(np.int64)
        chars, keep = _digits(scaled, decimals + 1)
        negative = (values < 0) & (scaled > 0)
    sign = (np.full((n, 1), ord("-"), np.uint8), negative[:, None])
    if decimals:
        split = chars.shape[1] - decimals
        dot = (np.full((n, 1), ord("."), np.uint8), np.ones((n, 1), bool))
        whole = (chars[:, :split], keep[:, :split])
        pieces = [sign, whole, dot, (chars[:, split:], keep[:, split:])]
    else:
        pieces = [sign, (chars, keep)]
    if finite is not None and not finite.all():
        pieces = [(c, k & finite[:, None]) for c, k in pieces]
        if missing:
            text = np.frombuffer(missing, np.uint8)
            pieces.append((np.broadcast_to(text, (n, len(text))),
                           np.broadcast_to(~finite[:, None], (n, len(text)))))
    return pieces


def _format_rows(columns: list[tuple[np.ndarray, int | None]], sep: str,
                 missing: bytes = b"") -> Iterator[bytes]:
    """Delimited text rows, ``\\n``-terminated, a few megabytes at a time.

    ``columns`` holds ``(values (n,), decimals)`` per column; see :func:`_text_column`.
    The same text as ``'%d'`` / ``'%.{decimals}f'`` formatting (except that -0 is
    written 0), vectorised over rows; a float that is not finite is written
    ``missing`` (default: an empty cell).
    """
    n = len(columns[0][0]) if columns else 0
    step = max(1, _TEXT_BYTES // (24 * max(1, len(columns))))
    for start in range(0, n, step):
        stop = min(n, start + step)
        pieces: list[tuple[np.ndarray, np.ndarray]] = []
        always = np.ones((stop - start, 1), bool)
        for i, (values, decimals) in enumerate(columns):
            pieces += _text_column(np.asarray(values[start:stop]), decimals, missing)
            end = ord(sep) if i < len(columns) - 1 else ord("\n")
            pieces.append((np.full((stop - start, 1), end, np.uint8), always))
        chars = np.concatenate([c for c, _ in pieces], axis=1)
        keep = np.concatenate([k for _, k in pieces], axis=1)
        yield chars[keep].tobytes()


# ---------------------------------------------------------------------- CSV
class _CsvWriter(PointsWriter):
    suffix = ".csv"

    #: Decimals per column (None: integer or boolean).
    _DECIMALS: ClassVar[dict[str, int]] = {"x": 6, "y": 6, "z": 6, "residual_px": 6}

    def _open(self) -> None:
        self._stream = open(self._tmp, "wb")
        self._stream.write((",".join(COLUMNS) + "\n").encode())

    def _write(self, table):
        columns = [(table[name], self._DECIMALS.get(name)) for name in COLUMNS]
        for text in _format_rows(columns, ","):
            self._stream.write(text)

    def _finish(self):
        self._stream.close()

    def _discard(self):
        self._stream.close()


# ------------------------------------------------------------------ Parquet
class _ParquetWriter(PointsWriter):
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
            values = table["xyz"[axis]]
            rows["xyz"][:, i] = values if sign > 0 else -values
            self._max_abs_m = max(self._max_abs_m, float(values.max()), -float(values.min()))
        rows["filled"] = table["filled"]
        rows["residual_mm"] = table["residual_mm"]
        rows["cameras"] = table["cameras"] & _C3D_CAMERA_BITS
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
        n_tracks = len(self._points)
        prev_stamp = None
        for (f0, f1, rows, _), (_, _, stamps, next_stamp) in zip(rows_iter, stamp_iter):
            n = f1 - f0
            xyz = np.zeros((n, n_tracks, 3))
            present = np.zeros((n, n_tracks), bool)
            filled = np.zeros((n, n_tracks), bool)
            residual_mm = np.full((n, n_tracks), np.nan, np.float32)
            cameras = np.zeros((n, n_tracks), np.uint8)
            fi = rows["frame"] - f0
            ti = np.searchsorted(self._points, rows["point"])
            xyz[fi, ti] = rows["xyz"]
            present[fi, ti] = True
            filled[fi, ti] = rows["filled"]
            residual_mm[fi, ti] = rows["residual_mm"]
            cameras[fi, ti] = rows["cameras"]
            known = [s for s in (prev_stamp, stamps, next_stamp) if s is not None and len(s)]
            known = np.concatenate(known)
            rel = (known["time_ns"] - self._first_time_ns).astype(float)
            frames = np.arange(f0, f1)
            times = np.round(np.interp(frames, known["frame"], rel)).astype(np.int64)
            times += self._first_time_ns
            exact = np.searchsorted(stamps["frame"], frames)
            hit = exact < len(stamps)
            hit[hit] = stamps["frame"][exact[hit]] == frames[hit]
            times[hit] = stamps["time_ns"][exact[hit]]
            if len(stamps):
                prev_stamp = stamps[-1:]
            yield _Block(f0, xyz, present, filled, residual_mm, cameras, times)

    def _assemble(self, out) -> None:
        raise NotImplementedError


@dataclass(frozen=True)
class _Block:
    """Consecutive frames of a C3D or TRC file, every point in every frame.

    Attributes
    ----------
    first_frame : int
    xyz_m : ndarray, shape (f, n_points, 3)
        Metres, in the file's axes (zero where absent).
    present, filled : ndarray, shape (f, n_points) bool
    residual_mm : ndarray, shape (f, n_points) float32
        NaN where absent or unknown.
    cameras : ndarray, shape (f, n_points) uint8
        The C3D word's camera bits.
    times_ns : ndarray, shape (f,) int64
        Interpolated for frames without rows.
    """

    first_frame: int
    xyz_m: np.ndarray
    present: np.ndarray
    filled: np.ndarray
    residual_mm: np.ndarray
    cameras: np.ndarray
    times_ns: np.ndarray


def _point_keys(table: dict[str, np.ndarray]) -> np.ndarray:
    """Each row's point of a C3D or TRC file: ``2 * track + static``."""
    return 2 * table["track"] + table["static"]


def _point_labels(points: np.ndarray) -> list[str]:
    """``T`` and the track for a track's point, ``S`` and the track for its static rows."""
    return [f"{'S' if key & 1 else 'T'}{key >> 1:04d}" for key in points.tolist()]


def _spool_blocks(stream, dtype: np.dtype, first: int, last: int, per_block: int):
    """Read a frame-ordered spool back as blocks of ``per_block`` frames.

    Yields ``(f0, f1, rows, next_row)``: the rows with ``f0 <= frame < f1`` and the
    first row after them (or None), reading ``_READ_ROWS`` rows at a time.
    """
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
        yield f0, f1, carry[:cut], (carry[cut:cut + 1] if cut < len(carry) else None)
        carry = carry[cut:].copy()  # not a view: frees what was read before
        f0 = f1


# ---------------------------------------------------------------------- C3D
def _c3d_entry(name: str, group: int, body: bytes, last: bool = False) -> bytes:
    """One group (``group`` < 0) or parameter entry of the C3D parameter section."""
    raw = name.upper().encode("ascii")
    # The offset counts from its own first byte to the next entry.
    offset = 0 if last else 2 + len(body)
    return struct.pack("<bb", len(raw), group) + raw + struct.pack("<h", offset) + body


def _c3d_desc(text: str) -> bytes:
    raw = text.encode("ascii")[:127]
    return struct.pack("<B", len(raw)) + raw


def _c3d_param(kind: str, value, desc: str = "") -> bytes:
    """Body of a parameter: type, dimensions, data and description."""
    if kind == "char":
        strings = [value] if isinstance(value, str) else list(value)
        width = max((len(s) for s in strings), default=0)
        data = b"".join(s.encode("ascii").ljust(width) for s in strings)
        dims = [width] if isinstance(value, str) else [width, len(strings)]
        head = struct.pack("<bB", -1, len(dims)) + bytes(dims)
    else:
        code, fmt = {"int16": (2, "<h"), "uint16": (2, "<H"), "float": (4, "<f")}[kind]
        values = np.atleast_1d(np.asarray(value, dtype=float))
        scalar = np.ndim(value) == 0
        dims = [] if scalar else [len(values)]
        head = struct.pack("<bB", code, len(dims)) + bytes(dims)
        if kind != "float":
            values = values.astype(np.int64)
        data = b"".join(struct.pack(fmt, v) for v in values.tolist())
    return head + data + _c3d_desc(desc)


#: The camera bits of a point's fourth word: bits 0-6 of its high byte (bit 7 is the sign).
_C3D_CAMERA_BITS = 0x7F
#: The parameter section's length is a byte: at most 255 blocks of 512 bytes.
_C3D_MAX_PARAMETER_BLOCKS = 255


def _c3d_parameters(
    points: np.ndarray, n_frames: int, first_c3d: int, rate_hz: float, scale: float, data_start: int,
    up: str = "z",
) -> bytes:
    """The C3D parameter section (whole 512-byte blocks) for ``points`` (keys, `_point_keys`)."""
    n_tracks = len(points)
    last_c3d = first_c3d + n_frames - 1
    labels = _point_labels(points)
    descriptions = ["static reflection" if key & 1 else "" for key in points.tolist()]
    entries: list[tuple[str, int, bytes]] = []

    def group(gid: int, name: str, desc: str) -> None:
        entries.append((name, -gid, _c3d_desc(desc)))

    def param(gid: int, name: str, kind: str, value, desc: str = "") -> None:
        entries.append((name, gid, _c3d_param(kind, value, desc)))

    group(1, "POINT", "3-D point parameters")
    param(1, "USED", "int16", n_tracks, "number of points per frame")
    param(1, "FRAMES", "uint16", min(n_frames, 0xFFFF), "number of frames")
    param(1, "LONG_FRAMES", "float", float(n_frames), "number of frames")
    param(1, "DATA_START", "int16", data_start, "first block of 3-D data")
    param(1, "SCALE", "float", scale, "negative: floating-point data")
    param(1, "RATE", "float", rate_hz, "frame rate, Hz")
    param(1, "UNITS", "char", "mm", "length unit")
    param(1, "X_SCREEN", "char", "+X", "axis to the right on screen")
    param(1, "Y_SCREEN", "char", "+Z" if up == "z" else "+Y", "axis up on screen")
    # Dimensions are bytes: 255 labels per parameter, then LABELS2, LABELS3, ...
    for i in range(0, max(n_tracks, 1), 255):
        suffix = "" if i == 0 else str(i // 255 + 1)
        part = labels[i:i + 255]
        param(1, "LABELS" + suffix, "char", part, "point labels")
        param(1, "DESCRIPTIONS" + suffix, "char", descriptions[i:i + 255], "point descriptions")
    group(2, "ANALOG", "analog data parameters")
    param(2, "USED", "int16", 0, "number of analog channels")
    param(2, "RATE", "float", 0.0, "analog sample rate")
    param(2, "GEN_SCALE", "float", 1.0, "general scale")
    param(2, "SCALE", "float", [], "channel scales")
    param(2, "OFFSET", "int16", [], "channel offsets")
    param(2, "LABELS", "char", [], "channel labels")
    param(2, "DESCRIPTIONS", "char", [], "channel descriptions")
    param(2, "UNITS", "char", [], "channel units")
    group(3, "TRIAL", "trial parameters")
    # 32-bit frame numbers as two 16-bit words, low word first.
    param(3, "ACTUAL_START_FIELD", "uint16", [first_c3d & 0xFFFF, first_c3d >> 16], "first frame")
    param(3, "ACTUAL_END_FIELD", "uint16", [last_c3d & 0xFFFF, last_c3d >> 16], "last frame")
    param(3, "CAMERA_RATE", "float", rate_hz, "frame rate, Hz")
    group(4, "MANUFACTURER", "writer of this file")
    param(4, "COMPANY", "char", "mocaptools")
    param(4, "SOFTWARE", "char", "mocaptools")
    param(4, "VERSION_LABEL", "char", __version__)
    body = b"".join(
        _c3d_entry(name, gid, data, last=(i == len(entries) - 1))
        for i, (name, gid, data) in enumerate(entries)
    )
    n_blocks = -(-(4 + len(body)) // 512)
    # Parameter header: first parameter at byte 1 after it, key 0x50, blocks, Intel.
    section = struct.pack("<BBBB", 1, 0x50, min(n_blocks, 255), 84) + body
    return section.ljust(n_blocks * 512, b"\0")


def _c3d_header(n_points: int, first_c3d: int, n_frames: int, scale: float, data_start: int,
                rate_hz: float) -> bytes:
    """The 512-byte C3D header block (16-bit words, Intel byte order)."""
    header = bytearray(512)
    last_c3d = first_c3d + n_frames - 1 if n_frames else 0
    struct.pack_into("<BB", header, 0, 2, 0x50)  # word 1: parameters at block 2, key
    struct.pack_into(
        "<HHHHHfHHf", header, 2,
        n_points,  # word 2: points per frame
        0,  # word 3: analog measurements per frame
        min(first_c3d, 0xFFFF),  # word 4: first frame (1-based); TRIAL holds 32-bit ones
        min(last_c3d, 0xFFFF),  # word 5: last frame
        0,  # word 6: largest interpolation gap
        scale,  # words 7-8: negative = floating-point data
        data_start,  # word 9: first block of the data section
        0,  # word 10: analog samples per frame
        rate_hz,  # words 11-12: frame rate
    )
    struct.pack_into("<H", header, 2 * 149, 12345)  # word 150: 4-character event labels
    return bytes(header)


class _C3dWriter(_SpoolingWriter):
    suffix = ".c3d"

    def _write(self, table):
        points = np.union1d(self._points, _point_keys(table))
        grew_large = len(points) > len(self._points) and len(points) > 10000
        if grew_large and (
            len(points) > 32767
            or len(_c3d_parameters(points, 0, 1, self.rate_hz, -1.0, 0, self.up))
            > 512 * _C3D_MAX_PARAMETER_BLOCKS
        ):
            raise MocapError(
                f"{self.path}: too many tracks for a C3D file, got {len(points)} (at most "
                f"about 20000 fit); drop short tracks (min_length) or write .csv or .parquet."
            )
        super()._write(table)

    def _assemble(self, out) -> None:
        n_tracks = len(self._points)
        n_frames = self._n_frames
        first_c3d = (self._first_frame + 1) if n_frames else 1  # C3D counts from 1
        max_mm = self._max_abs_m * 1000.0
        # C3D asks for a real scale even in floating point (it scales the residual).
        scale = -(max_mm / 32000.0) if max_mm > 0 else -1.0
        layout = (self._points, n_frames, first_c3d, self.rate_hz, scale)
        data_start = 2 + len(_c3d_parameters(*layout, 0, self.up)) // 512
        section = _c3d_parameters(*layout, data_start, self.up)
        out.write(_c3d_header(n_tracks, first_c3d, n_frames, scale, data_start, self.rate_hz))
        out.write(section)

        written = 0
        for part in self._dense_blocks(72):
            block = np.empty(part.present.shape + (4,), "<f4")
            block[..., :3] = part.xyz_m * 1000.0
            block[..., 3] = _c3d_fourth_word(part, abs(scale))
            out.write(block.tobytes())
            written += block.nbytes
        out.write(b"\0" * (-written % 512))


def _c3d_fourth_word(part: _Block, scale_mm: float) -> np.ndarray:
    """The fourth word of every point of a block, as the float a floating-point C3D file holds.

    Its value is a 16-bit integer (module docstring): -1 absent, 0 filled, else
    ``cameras << 8 | residual``, the residual in units of ``scale_mm`` (|POINT:SCALE|)
    rounded and kept within 1-255 (1 when unknown). Shape (f, n_points) float32.
    """
    units = part.residual_mm.astype(np.float64) / scale_mm
    with np.errstate(invalid="ignore"):
        residual = np.where(np.isfinite(units), np.clip(np.rint(units), 1.0, 255.0), 1.0)
    measured = residual + 256.0 * part.cameras
    word = np.where(part.present, np.where(part.filled, 0.0, measured), -1.0)
    return word.astype(np.float32)


# ---------------------------------------------------------------------- TRC
class _TrcWriter(_SpoolingWriter):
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
            coords = np.where(part.present[..., None], part.xyz_m * factor, np.nan)
            coords = coords.reshape(n, 3 * n_tracks)
            columns = [(np.arange(row_number, row_number + n), None),
                       ((part.times_ns - self._first_time_ns) * 1e-9, 6)]
            columns += [(coords[:, j], decimals) for j in range(3 * n_tracks)]
            # A missing marker is NaN, not empty: OpenSim's reader drops empty trailing cells.
            for chunk in _format_rows(columns, "\t", missing=b"NaN"):
                out.write(chunk)
            row_number += n


_WRITERS: dict[str, type[PointsWriter]] = {
    w.suffix: w for w in (_C3dWriter, _CsvWriter, _ParquetWriter, _TrcWriter)
}
#: Extensions :func:`open_points_writer` knows.
SUFFIXES = tuple(sorted(_WRITERS))
