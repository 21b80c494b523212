"""The wand file (FORMAT.md section 5): the wand's markers and the ground frame's.

This module owns ``wand.json``: its parsing and validation
(:func:`parse_wand`, :func:`load_wand`) and what it holds (:class:`WandSpec`).
A bad file is a :class:`~mocaptools.errors.WandError` that names the file and
what is wrong with it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from ..errors import WandError
from ..files import read_input

__all__ = ["WandSpec", "parse_wand", "load_wand", "COLLINEAR_TOLERANCE_M", "MAX_WAND_LENGTH_M", "MAX_GROUND_SPAN_M"]

#: How far a wand marker may be off the line through the wand's end markers, metres.
COLLINEAR_TOLERANCE_M = 1e-3
#: The longest wand, and the widest ground frame, a file may give: longer is not in metres.
MAX_WAND_LENGTH_M = 3.0
MAX_GROUND_SPAN_M = 20.0


@dataclass(frozen=True)
class WandSpec:
    """A wand and a ground frame.

    Attributes
    ----------
    along_m : ndarray, shape (n,)
        The wand's markers as distances along the wand from its first end
        marker, increasing, metres (only their distances matter).
    ground_ids : tuple of str
        The ground frame's marker ids.
    ground_world : ndarray, shape (k, 3)
        Their positions in the world frame, metres.
    """

    along_m: np.ndarray
    ground_ids: tuple[str, ...]
    ground_world: np.ndarray

    @property
    def length_m(self) -> float:
        """The distance between the wand's end markers, metres."""
        return float(self.along_m[-1] - self.along_m[0])

    @property
    def middle_ratios(self) -> np.ndarray:
        """The inner markers' distances from the first, as fractions of the length, shape (n - 2,)."""
        return (self.along_m[1:-1] - self.along_m[0]) / self.length_m


def _points(value, what: str, source: str) -> np.ndarray:
    """An (n, 3) array of finite floats from a JSON list of triples; else WandError."""
    try:
        points = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise WandError(f"{source}: expected {what} as [x, y, z] numbers, got {str(value)[:60]!r}") from None
    if points.ndim != 2 or points.shape[1] != 3:
        raise WandError(f"{source}: expected {what} as [x, y, z] triples, got {str(value)[:60]!r}")
    if not np.all(np.isfinite(points)):
        raise WandError(f"{source}: {what} has a coordinate that is not a finite number")
    return points


def _wand_along(wand_m: np.ndarray, source: str) -> np.ndarray:
    """The wand's markers as increasing distances along it from its first end; WandError unless
    three or more, collinear, distinct and unequally spaced."""
    if len(wand_m) < 3:
        raise WandError(f"{source}: wand_m has {len(wand_m)} marker{'s' if len(wand_m) != 1 else ''}; "
                        f"a wand needs at least three, collinear")
    # the ends: the two markers farthest apart
    d = np.linalg.norm(wand_m[:, None, :] - wand_m[None, :, :], axis=2)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    length = d[i, j]
    if length < 0.05:
        raise WandError(f"{source}: wand_m spans only {length * 1000:.1f} mm; a wand is some tenths of a metre long")
    if length > MAX_WAND_LENGTH_M:
        raise WandError(f"{source}: wand_m spans {length:.4g} m; a wand is some tenths of a metre long "
                        f"(wand_m is in metres)")
    direction = (wand_m[j] - wand_m[i]) / length
    along = (wand_m - wand_m[i]) @ direction
    off_m = np.linalg.norm(wand_m - wand_m[i] - along[:, None] * direction, axis=1)
    if off_m.max() > COLLINEAR_TOLERANCE_M:
        k = int(np.argmax(off_m))
        raise WandError(f"{source}: the wand's markers are not collinear (marker {k} lies {off_m[k] * 1000:.1f} mm "
                        f"off the line through its ends)")
    along = np.sort(along)
    gaps = np.diff(along)
    if gaps.min() < 0.01:
        raise WandError(f"{source}: two of the wand's markers are {gaps.min() * 1000:.1f} mm apart; they must be "
                        f"at least 10 mm apart to be told apart")
    if np.allclose(along, along[::-1].max() - along[::-1], atol=0.01):
        raise WandError(f"{source}: the wand's markers are spaced symmetrically, so its ends cannot be told apart; "
                        f"FORMAT.md section 5 asks for unequal spacing")
    return along


def _ground(value, source: str) -> tuple[tuple[str, ...], np.ndarray]:
    """The ground frame's ids and points; WandError unless three or more, not collinear."""
    if not isinstance(value, dict) or not value:
        raise WandError(f"{source}: expected ground_frame_m as an object of marker ids to [x, y, z], "
                        f"got {str(value)[:60]!r}")
    ids = tuple(str(k) for k in value)
    points = _points(list(value.values()), "ground_frame_m", source)
    if len(points) < 3:
        raise WandError(f"{source}: ground_frame_m has {len(points)} marker{'s' if len(points) != 1 else ''}; "
                        f"the ground frame needs at least three, not collinear")
    span_m = float(np.max(np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)))
    if span_m > MAX_GROUND_SPAN_M:
        raise WandError(f"{source}: ground_frame_m spans {span_m:.4g} m; a ground frame spans some tenths of a "
                        f"metre (ground_frame_m is in metres)")
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[1] < 0.05:
        raise WandError(f"{source}: the ground frame's markers are (nearly) collinear; they must span a plane "
                        f"(an L) to fix the world's axes")
    return ids, points


def parse_wand(text: str | bytes, source: str = "wand file") -> WandSpec:
    """Parse and validate a wand file (FORMAT.md section 5).

    Parameters
    ----------
    text : str or bytes
        The JSON text (bytes: UTF-8).
    source : str
        What the text is, for the messages (a file name).

    Returns
    -------
    WandSpec

    Raises
    ------
    WandError
        If the text is not such JSON, the wand has fewer than three markers or
        they are not collinear, distinct and unequally spaced, or the ground frame
        has fewer than three markers or they are collinear.
    """
    try:
        doc = json.loads(text)
    except (UnicodeDecodeError, ValueError) as exc:
        raise WandError(f"{source}: not a JSON file: {exc}") from None
    if not isinstance(doc, dict):
        raise WandError(f"{source}: expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") != "mocaptools-wand":
        raise WandError(f"{source}: expected \"format\": \"mocaptools-wand\", got {str(doc.get('format'))[:40]!r}")
    if doc.get("version") != 1:
        raise WandError(f"{source}: unsupported version {str(doc.get('version'))[:20]!r} (this program reads 1)")
    for key in ("wand_m", "ground_frame_m"):
        if key not in doc:
            raise WandError(f"{source}: has no {key}")
    along = _wand_along(_points(doc["wand_m"], "wand_m", source), source)
    ids, ground = _ground(doc["ground_frame_m"], source)
    if not all(math.isfinite(v) for v in along):
        raise WandError(f"{source}: wand_m is not finite")
    return WandSpec(along - along[0], ids, ground)


def load_wand(path: str | os.PathLike) -> WandSpec:
    """Read a wand file (see :func:`parse_wand`).

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    WandSpec

    Raises
    ------
    WandError
        If the file cannot be read or is not a valid wand file; the message names it.
    """
    return parse_wand(read_input(path, WandError, "wand file"), str(path))
