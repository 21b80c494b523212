"""Control points (FORMAT.md section 3): surveyed markers, CSV ``id,x,y,z`` in metres.

This module owns the control point file: its parsing and validation
(:func:`parse_control_points`, :func:`load_control_points`) and the points it holds
(:class:`ControlPoints`). A bad file is a :class:`~mocaptools.errors.ControlPointsError`
that names the file and, where it can, the line.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass

import numpy as np

from .errors import ControlPointsError
from .files import read_input

__all__ = ["ControlPoints", "load_control_points", "parse_control_points"]


@dataclass(frozen=True)
class ControlPoints:
    """Surveyed points.

    Attributes
    ----------
    ids : tuple of str
        Each point's id, unique.
    points_world : ndarray, shape (n, 3)
        Their positions in the world frame, metres.
    """

    ids: tuple[str, ...]
    points_world: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


def parse_control_points(text: str | bytes, source: str = "control points") -> ControlPoints:
    """Parse and validate control point CSV text.

    Parameters
    ----------
    text : str or bytes
        CSV with a header naming at least ``id``, ``x``, ``y`` and ``z`` (in any
        order; other columns are ignored), then one point a row. Bytes are UTF-8,
        with or without a byte order mark.
    source : str
        What the text is, for the messages (a file name).

    Returns
    -------
    ControlPoints
        In the file's order.

    Raises
    ------
    ControlPointsError
        If the text is not UTF-8 or not CSV, lacks a column, has no rows, or a row
        has an empty or repeated id or coordinates that are not finite numbers.
    """
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise ControlPointsError(f"{source}: expected UTF-8 CSV text, got undecodable bytes") from None
    try:
        return _parse(text, source)
    except csv.Error as exc:
        raise ControlPointsError(f"{source}: not a CSV file: {exc}") from None


def _parse(text: str, source: str) -> ControlPoints:
    """:func:`parse_control_points` of decoded text (``csv.Error`` passes through)."""
    reader = csv.DictReader(io.StringIO(text))
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in ("id", "x", "y", "z") if c not in header]
    if missing:
        got = ",".join(header) or "nothing"
        raise ControlPointsError(f"{source}: expected a header with id,x,y,z, got {got[:80]!r}")
    reader.fieldnames = header
    ids: list[str] = []
    seen: set[str] = set()
    rows = []
    for row in reader:
        line = reader.line_num
        cid = (row.get("id") or "").strip()
        if not cid:
            raise ControlPointsError(f"{source}: line {line}: empty id")
        if cid in seen:
            raise ControlPointsError(f"{source}: line {line}: id {cid[:40]!r} appears twice")
        try:
            point_m = [float(row[c]) for c in ("x", "y", "z")]
        except (TypeError, ValueError):
            got = [str(row.get(c))[:20] for c in ("x", "y", "z")]
            raise ControlPointsError(f"{source}: line {line}: expected numbers for x, y, z of {cid[:40]!r}, "
                                     f"got {got}") from None
        if not all(math.isfinite(v) for v in point_m):
            raise ControlPointsError(f"{source}: line {line}: coordinates of {cid[:40]!r} are not finite")
        ids.append(cid)
        seen.add(cid)
        rows.append(point_m)
    if not rows:
        raise ControlPointsError(f"{source}: no control points")
    return ControlPoints(tuple(ids), np.array(rows, dtype=float))


def load_control_points(path: str | os.PathLike) -> ControlPoints:
    """Read a control point CSV file (see :func:`parse_control_points`).

    Parameters
    ----------
    path : str or path-like
        The file.

    Returns
    -------
    ControlPoints

    Raises
    ------
    ControlPointsError
        If the file cannot be read (missing, not a regular file, too large) or is
        not a valid control point file; the message names it.
    """
    return parse_control_points(read_input(path, ControlPointsError, "control points"), str(path))
