"""Tables of reconstructed points, and the one reader of markers files.

:class:`PointTable` is what the reconstruction hands on
(:func:`mocaptools.reconstruction.reconstruct_points`): the points of consecutive
time steps, one row per point, in frame order, with their tracks, views,
residuals and flags. ``mocap reconstruct``'s writers, coverage and the export
all take it; a markers file read back gives the same record.

:class:`MarkersFile` reads a markers CSV (the CSV of ``mocap reconstruct``, or any
CSV with ``time_ns``, ``x``, ``y``, ``z``) in chunks of rows, as point tables,
with one set of rules for every command that reads one:

- ``time_ns`` integer nanoseconds, the rows in time order;
- ``x``, ``y``, ``z`` finite numbers (metres, world frame);
- ``n_views`` and ``track``, where present, integers; ``filled`` and ``static``,
  where present, ``true``/``false`` (or ``1``/``0``);
- a row's track is its ``track``, else its ``marker`` label (numbered 0, 1, ...
  in order of first appearance), else unknown; other columns are ignored.

A cell that breaks a rule is a :class:`mocaptools.errors.MocapError` naming the
file, the line and the column. Positions in a markers CSV are written to the
micrometre (:mod:`mocaptools.export`); :meth:`PointTable.to_micrometres` gives a
reconstruction's points exactly as its markers CSV reads back, so that a
command gives the same result from the one as from the other.
"""

from __future__ import annotations

import itertools
import math
import stat
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from .errors import MocapError

__all__ = ["PointTable", "MarkersFile", "MICROMETRES_PER_M"]

#: A markers CSV holds positions in metres with 6 decimals: micrometres.
MICROMETRES_PER_M = 1e6
#: Columns a markers file must have.
REQUIRED_COLUMNS = ("time_ns", "x", "y", "z")
_TRUE, _FALSE = ("true", "1", "1.0"), ("false", "0", "0.0")


@dataclass(frozen=True, eq=False)
class PointTable:
    """Reconstructed points of consecutive time steps, one row per point, in time (frame) order.

    Attributes
    ----------
    time_ns : ndarray of int64, shape (n,)
        The stamp of each point's time step.
    markers_world : ndarray of float64, shape (n, 3)
        Positions in the world frame, metres.
    frame : ndarray of int64, shape (n,), or None
        The index of each point's time step in the session (None: not known).
    track : ndarray of int64, shape (n,), or None
        Each point's trajectory (None: not linked).
    n_views : ndarray of int64, shape (n,), or None
        The cameras each point was seen by (0 for a filled gap).
    residual_px : ndarray of float64, shape (n,), or None
        Largest reprojection distance of a view, pixels (NaN for a filled gap).
    residual_mm : ndarray of float64, shape (n,), or None
        RMS distance of the point's rays from it, millimetres (NaN for a filled gap).
    cameras : ndarray of int64, shape (n,), or None
        Bit i set if the rig's i-th camera saw the point.
    filled : ndarray of bool, shape (n,)
        Rows that fill a gap of a track (not measured).
    static : ndarray of bool, shape (n,)
        Rows of fixed reflections of the room (:mod:`mocaptools.reflections`).
    """

    time_ns: np.ndarray
    markers_world: np.ndarray
    frame: Optional[np.ndarray] = None
    track: Optional[np.ndarray] = None
    n_views: Optional[np.ndarray] = None
    residual_px: Optional[np.ndarray] = None
    residual_mm: Optional[np.ndarray] = None
    cameras: Optional[np.ndarray] = None
    filled: Optional[np.ndarray] = None
    static: Optional[np.ndarray] = None

    def __post_init__(self):
        n = len(self.time_ns)
        if self.filled is None:
            object.__setattr__(self, "filled", np.zeros(n, bool))
        if self.static is None:
            object.__setattr__(self, "static", np.zeros(n, bool))
        markers_world = np.asarray(self.markers_world)
        if markers_world.shape != (n, 3):
            raise MocapError(f"Expected `markers_world` to have shape ({n}, 3), got {markers_world.shape}.")

    def __len__(self) -> int:
        return len(self.time_ns)

    @classmethod
    def from_frame(cls, rows) -> "PointTable":
        """A table of the columns of ``mocap reconstruct`` (FORMAT.md section 4).

        Parameters
        ----------
        rows : DataFrame
            ``time_ns``, ``x``, ``y``, ``z`` and, optionally, ``frame``, ``track``,
            ``n_views``, ``residual_px``, ``residual_mm``, ``cameras``, ``filled``
            and ``static``.
        """
        def column(name, dtype):
            return rows[name].to_numpy(dtype) if name in rows else None

        return cls(time_ns=rows["time_ns"].to_numpy(np.int64),
                   markers_world=np.column_stack([rows[axis].to_numpy(float) for axis in "xyz"]).reshape(-1, 3),
                   frame=column("frame", np.int64), track=column("track", np.int64),
                   n_views=column("n_views", np.int64), residual_px=column("residual_px", float),
                   residual_mm=column("residual_mm", float), cameras=column("cameras", np.int64),
                   filled=column("filled", bool), static=column("static", bool))

    def to_frame(self):
        """The rows as a DataFrame with the columns of ``mocap reconstruct`` (those known)."""
        import pandas as pd

        columns = {"time_ns": self.time_ns, "frame": self.frame, "track": self.track,
                   "x": self.markers_world[:, 0], "y": self.markers_world[:, 1], "z": self.markers_world[:, 2],
                   "n_views": self.n_views, "residual_px": self.residual_px, "filled": self.filled,
                   "static": self.static, "residual_mm": self.residual_mm, "cameras": self.cameras}
        return pd.DataFrame({name: values for name, values in columns.items() if values is not None})

    def measured(self) -> np.ndarray:
        """The rows of markers measured (not filled in, not static), shape (n,) bool."""
        return ~(self.filled | self.static)

    def to_micrometres(self) -> "PointTable":
        """The table with its positions rounded to the micrometre: exactly the values of
        its markers CSV as :class:`MarkersFile` reads them back (a negative position
        that rounds to 0 is 0)."""
        scaled = np.rint(np.abs(self.markers_world) * MICROMETRES_PER_M)
        rounded = scaled / MICROMETRES_PER_M
        negative = (self.markers_world < 0) & (scaled > 0)
        return replace(self, markers_world=np.where(negative, -rounded, rounded))


class MarkersFile:
    """A markers CSV, read in chunks of rows as :class:`PointTable` (module docstring).

    The header and the first chunk are read and checked when the file is opened;
    iterate once for the tables, each checked as it is read, so that memory does
    not grow with the file. Use it as a context manager (or :meth:`close` it) to
    close the file when the tables are not all read.

    Parameters
    ----------
    path : str or Path
    chunk_rows : int
        Rows per table.

    Attributes
    ----------
    path : Path
    columns : list of str
        The file's header.
    track_source : {"track", "marker"} or None
        The column the tracks come from, None when the file has neither.
    n_rows : int
        The rows read so far.
    t_range_ns : tuple of int, or None
        The first and last ``time_ns`` read so far.

    Raises
    ------
    MocapError
        For a file that cannot be read, lacks a required column or breaks a rule.
    """

    CHUNK_ROWS = 65_536

    def __init__(self, path, chunk_rows: int = CHUNK_ROWS):
        import pandas as pd

        self.path = Path(path)
        self.n_rows = 0
        self.t_range_ns: Optional[tuple[int, int]] = None
        self._labels: dict[str, int] = {}
        try:
            if not stat.S_ISREG(self.path.stat().st_mode):
                raise MocapError(f"{self.path}: cannot read the markers: not a regular file")
            self._reader = pd.read_csv(self.path, chunksize=chunk_rows)
        except (OSError, ValueError) as exc:
            raise self._unreadable(exc) from None
        except RecursionError:  # pragma: no cover - pandas on pathological input
            raise MocapError(f"{self.path}: cannot read the markers: nested too deeply") from None
        try:
            self._first = next(iter(self._reader), None)
            self._check_header()
            self._tables: Optional[Iterator[PointTable]] = self._read()
            self._pending = next(self._tables, None)      # the first chunk is checked at once
        except BaseException as exc:
            self.close()
            if isinstance(exc, (OSError, ValueError)) and not isinstance(exc, MocapError):
                raise self._unreadable(exc) from None
            raise

    def _check_header(self) -> None:
        self.columns = [] if self._first is None else [str(c) for c in self._first.columns]
        missing = [c for c in REQUIRED_COLUMNS if c not in self.columns]
        if missing:
            raise MocapError(f"Expected the markers file {self.path} to have columns {list(REQUIRED_COLUMNS)}, "
                             f"missing {missing}; got {self.columns}.")
        self.track_source = "track" if "track" in self.columns else "marker" if "marker" in self.columns else None

    def __iter__(self) -> Iterator[PointTable]:
        if self._tables is None:
            raise MocapError(f"{self.path}: the markers of a file are read once; open it again to read them again")
        tables, pending = self._tables, self._pending
        self._tables = self._pending = None
        if pending is not None:
            return itertools.chain([pending], tables)
        return tables

    def close(self) -> None:
        """Close the file (iterating to its end closes it too)."""
        self._reader.close()

    def __enter__(self) -> "MarkersFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _unreadable(self, exc: BaseException) -> MocapError:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc).strip()
        return MocapError(f"{self.path}: cannot read the markers: {reason}")

    def _chunks(self):
        if self._first is not None:
            yield self._first
        self._first = None
        try:
            yield from self._reader
        except (OSError, ValueError) as exc:
            raise self._unreadable(exc) from None

    def _read(self) -> Iterator[PointTable]:
        line = 2                        # of the first row: the header is line 1
        for chunk in self._chunks():
            if len(chunk):
                table = self._table(chunk, line)
                line += len(chunk)
                self.n_rows += len(chunk)
                yield table

    def _fail(self, line: int, column: str, expected: str, value) -> MocapError:
        return MocapError(f"{self.path}: line {line}: column {column!r}: expected {expected}, "
                          f"got {str(value)[:40]!r}")

    def _numbers(self, chunk, name: str, line: int, integer: bool = False) -> np.ndarray:
        import pandas as pd

        raw = chunk[name]
        try:
            values = pd.to_numeric(raw, errors="coerce").to_numpy(float)
        except OverflowError:       # an integer beyond the float range: convert cell by cell
            values = raw.map(_as_float).to_numpy(float)
        bad = ~np.isfinite(values)
        if integer:
            bad |= ~bad & (values != np.round(values))
        if bad.any():
            i = int(np.argmax(bad))
            raise self._fail(line + i, name, "an integer" if integer else "a finite number", raw.iloc[i])
        return values

    def _stamps(self, chunk, line: int) -> np.ndarray:
        raw = chunk["time_ns"]
        if raw.dtype.kind == "i" or (raw.dtype.kind == "u" and int(raw.max()) < 2**63):
            return raw.to_numpy(np.int64)
        self._numbers(chunk, "time_ns", line, integer=True)     # the first cell that is no integer
        raise MocapError(f"{self.path}: column 'time_ns': expected integer nanoseconds (int64), got values "
                         f"of type {raw.dtype} (e.g. {str(raw.iloc[0])[:40]!r})")

    def _flags(self, chunk, name: str, line: int) -> Optional[np.ndarray]:
        if name not in chunk:
            return None
        flags = chunk[name]
        if flags.dtype == bool:
            return flags.to_numpy(bool)
        lowered = flags.astype(str).str.strip().str.lower()
        known = lowered.isin(_TRUE + _FALSE).to_numpy()
        if not known.all():
            i = int(np.argmax(~known))
            raise self._fail(line + i, name, "true or false", flags.iloc[i])
        return lowered.isin(_TRUE).to_numpy()

    def _table(self, chunk, line: int) -> PointTable:
        t_ns = self._stamps(chunk, line)
        back = np.flatnonzero(np.diff(t_ns) < 0)
        last = None if self.t_range_ns is None else self.t_range_ns[1]
        if len(back) or (last is not None and t_ns[0] < last):
            i = int(back[0]) + 1 if len(back) else 0
            before = int(t_ns[i - 1]) if i else last
            raise MocapError(f"{self.path}: line {line + i}: expected rows in time order (as mocap reconstruct "
                             f"writes them), got time_ns {int(t_ns[i])} after {before}")
        markers_world = np.stack([self._numbers(chunk, axis, line) for axis in "xyz"], axis=1)
        n_views = (self._numbers(chunk, "n_views", line, integer=True).astype(np.int64)
                   if "n_views" in chunk else None)
        if self.track_source == "track":
            track = self._numbers(chunk, "track", line, integer=True).astype(np.int64)
        elif self.track_source == "marker":
            track = np.array([self._labels.setdefault(str(v), len(self._labels)) for v in chunk["marker"]],
                             dtype=np.int64)
        else:
            track = None
        table = PointTable(time_ns=t_ns, markers_world=markers_world, track=track, n_views=n_views,
                           filled=self._flags(chunk, "filled", line), static=self._flags(chunk, "static", line))
        self.t_range_ns = (int(t_ns[0]) if self.t_range_ns is None else self.t_range_ns[0], int(t_ns[-1]))
        return table


def _as_float(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        return math.nan
