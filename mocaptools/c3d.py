"""The C3D file format, as the marker files write it: header, parameters, point data.

This module owns the bytes of a C3D file of 3-D points (Intel byte order,
floating-point data, millimetres): the 512-byte header block
(:func:`header`), the parameter section (:func:`parameter_section`: the groups
``POINT``, ``ANALOG``, ``TRIAL`` and ``MANUFACTURER``), and the frames' point
records (:func:`point_data`), each point four float32 words: x, y, z and the
fourth word (:func:`fourth_word`). What a file holds (which points, which frames)
is :class:`C3dLayout`; the streaming writer that gathers the rows is
:mod:`mocaptools.markerfiles`.

Frame counts past 65535 are in ``TRIAL:ACTUAL_START_FIELD``/``ACTUAL_END_FIELD``
(32-bit frame numbers as two 16-bit words) and ``POINT:LONG_FRAMES``. The up axis
is named in ``POINT:X_SCREEN`` / ``POINT:Y_SCREEN`` (the axes to the right and up
on screen: ``+X``, and ``+Z`` or ``+Y``), which C3D viewers use to orient their
3-D view.

The point's fourth word. The file stores floating-point data, so the fourth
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

import struct
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import __version__

__all__ = ["BLOCK_BYTES", "CAMERA_BITS", "MAX_PARAMETER_BLOCKS", "MAX_POINTS", "C3dLayout", "header",
           "parameter_section", "data_start", "fourth_word", "point_data"]

#: A C3D file is made of blocks of 512 bytes.
BLOCK_BYTES = 512
#: The camera bits of a point's fourth word: bits 0-6 of its high byte (bit 7 is the sign).
CAMERA_BITS = 0x7F
#: The parameter section's length is a byte: at most 255 blocks of 512 bytes.
MAX_PARAMETER_BLOCKS = 255
#: ``POINT:USED`` is a signed 16-bit integer.
MAX_POINTS = 32767


@dataclass(frozen=True)
class C3dLayout:
    """What the header and the parameters of a C3D file of 3-D points say.

    Attributes
    ----------
    labels : sequence of str, shape (n_points,)
        ``POINT:LABELS``, one per point, in the order of the point data.
    descriptions : sequence of str, shape (n_points,)
        ``POINT:DESCRIPTIONS``.
    n_frames : int
        Frames in the file.
    first_frame : int
        Number of the first frame, counted from 1 as C3D does.
    rate_hz : float
        Frame rate, Hz.
    scale : float
        ``POINT:SCALE``: negative for floating-point data; ``|scale|`` millimetres
        is the unit of a point's residual in its fourth word.
    up : {"z", "y"}
        The up axis on screen (``POINT:Y_SCREEN``).
    """

    labels: Sequence[str]
    descriptions: Sequence[str]
    n_frames: int
    first_frame: int
    rate_hz: float
    scale: float
    up: str = "z"

    @property
    def n_points(self) -> int:
        """Points per frame."""
        return len(self.labels)

    @property
    def last_frame(self) -> int:
        """Number of the last frame (0 when there is none)."""
        return self.first_frame + self.n_frames - 1 if self.n_frames else 0


def _entry(name: str, group: int, body: bytes, last: bool = False) -> bytes:
    """One group (``group`` < 0) or parameter entry of the parameter section."""
    raw = name.upper().encode("ascii")
    # The offset counts from its own first byte to the next entry.
    offset = 0 if last else 2 + len(body)
    return struct.pack("<bb", len(raw), group) + raw + struct.pack("<h", offset) + body


def _description(text: str) -> bytes:
    raw = text.encode("ascii")[:127]
    return struct.pack("<B", len(raw)) + raw


def _parameter(kind: str, value, desc: str = "") -> bytes:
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
    return head + data + _description(desc)


class _Entries:
    """The entries of a parameter section, in order: ``(name, group id, body)``."""

    def __init__(self) -> None:
        self.items: list[tuple[str, int, bytes]] = []

    def group(self, gid: int, name: str, desc: str) -> None:
        self.items.append((name, -gid, _description(desc)))

    def param(self, gid: int, name: str, kind: str, value, desc: str = "") -> None:
        self.items.append((name, gid, _parameter(kind, value, desc)))

    def to_bytes(self) -> bytes:
        last = len(self.items) - 1
        return b"".join(_entry(name, gid, data, last=(i == last)) for i, (name, gid, data) in enumerate(self.items))


def _point_group(out: _Entries, layout: C3dLayout, data_start: int) -> None:
    n_points, n_frames = layout.n_points, layout.n_frames
    out.group(1, "POINT", "3-D point parameters")
    out.param(1, "USED", "int16", n_points, "number of points per frame")
    out.param(1, "FRAMES", "uint16", min(n_frames, 0xFFFF), "number of frames")
    out.param(1, "LONG_FRAMES", "float", float(n_frames), "number of frames")
    out.param(1, "DATA_START", "int16", data_start, "first block of 3-D data")
    out.param(1, "SCALE", "float", layout.scale, "negative: floating-point data")
    out.param(1, "RATE", "float", layout.rate_hz, "frame rate, Hz")
    out.param(1, "UNITS", "char", "mm", "length unit")
    out.param(1, "X_SCREEN", "char", "+X", "axis to the right on screen")
    out.param(1, "Y_SCREEN", "char", "+Z" if layout.up == "z" else "+Y", "axis up on screen")
    labels, descriptions = list(layout.labels), list(layout.descriptions)
    # Dimensions are bytes: 255 labels per parameter, then LABELS2, LABELS3, ...
    for i in range(0, max(n_points, 1), 255):
        suffix = "" if i == 0 else str(i // 255 + 1)
        out.param(1, "LABELS" + suffix, "char", labels[i:i + 255], "point labels")
        out.param(1, "DESCRIPTIONS" + suffix, "char", descriptions[i:i + 255], "point descriptions")


def parameter_section(layout: C3dLayout, data_start: int) -> bytes:
    """The parameter section of a file, in whole blocks of 512 bytes.

    Parameters
    ----------
    layout : C3dLayout
        The points and frames of the file.
    data_start : int
        ``POINT:DATA_START``, the first block of the point data (:func:`data_start`).

    Returns
    -------
    bytes
        The section, from its 4-byte header to the end of its last block.
    """
    out = _Entries()
    _point_group(out, layout, data_start)
    out.group(2, "ANALOG", "analog data parameters")
    out.param(2, "USED", "int16", 0, "number of analog channels")
    out.param(2, "RATE", "float", 0.0, "analog sample rate")
    out.param(2, "GEN_SCALE", "float", 1.0, "general scale")
    out.param(2, "SCALE", "float", [], "channel scales")
    out.param(2, "OFFSET", "int16", [], "channel offsets")
    out.param(2, "LABELS", "char", [], "channel labels")
    out.param(2, "DESCRIPTIONS", "char", [], "channel descriptions")
    out.param(2, "UNITS", "char", [], "channel units")
    out.group(3, "TRIAL", "trial parameters")
    # 32-bit frame numbers as two 16-bit words, low word first.
    first, last = layout.first_frame, layout.last_frame
    out.param(3, "ACTUAL_START_FIELD", "uint16", [first & 0xFFFF, first >> 16], "first frame")
    out.param(3, "ACTUAL_END_FIELD", "uint16", [last & 0xFFFF, last >> 16], "last frame")
    out.param(3, "CAMERA_RATE", "float", layout.rate_hz, "frame rate, Hz")
    out.group(4, "MANUFACTURER", "writer of this file")
    out.param(4, "COMPANY", "char", "mocaptools")
    out.param(4, "SOFTWARE", "char", "mocaptools")
    out.param(4, "VERSION_LABEL", "char", __version__)
    body = out.to_bytes()
    n_blocks = -(-(4 + len(body)) // BLOCK_BYTES)
    # Parameter header: first parameter at byte 1 after it, key 0x50, blocks, Intel.
    section = struct.pack("<BBBB", 1, 0x50, min(n_blocks, 255), 84) + body
    return section.ljust(n_blocks * BLOCK_BYTES, b"\0")


def data_start(layout: C3dLayout) -> int:
    """The first block of the point data: after the header and the parameter section.

    Parameters
    ----------
    layout : C3dLayout

    Returns
    -------
    int
        Block number, counted from 1 (the header is block 1, the parameters start at 2).
    """
    return 2 + len(parameter_section(layout, 0)) // BLOCK_BYTES


def header(layout: C3dLayout, data_start: int) -> bytes:
    """The 512-byte header block (16-bit words, Intel byte order).

    Parameters
    ----------
    layout : C3dLayout
    data_start : int
        The first block of the point data (:func:`data_start`).

    Returns
    -------
    bytes
        512 bytes.
    """
    block = bytearray(BLOCK_BYTES)
    struct.pack_into("<BB", block, 0, 2, 0x50)  # word 1: parameters at block 2, key
    struct.pack_into(
        "<HHHHHfHHf", block, 2,
        layout.n_points,  # word 2: points per frame
        0,  # word 3: analog measurements per frame
        min(layout.first_frame, 0xFFFF),  # word 4: first frame (1-based); TRIAL holds 32-bit ones
        min(layout.last_frame, 0xFFFF),  # word 5: last frame
        0,  # word 6: largest interpolation gap
        layout.scale,  # words 7-8: negative = floating-point data
        data_start,  # word 9: first block of the data section
        0,  # word 10: analog samples per frame
        layout.rate_hz,  # words 11-12: frame rate
    )
    struct.pack_into("<H", block, 2 * 149, 12345)  # word 150: 4-character event labels
    return bytes(block)


def fourth_word(present: np.ndarray, filled: np.ndarray, residual_mm: np.ndarray, cameras: np.ndarray,
                scale_mm: float) -> np.ndarray:
    """The fourth word of points, as the float a floating-point C3D file holds.

    Its value is a 16-bit integer (module docstring): -1 absent, 0 filled, else
    ``cameras << 8 | residual``, the residual in units of ``scale_mm`` rounded and
    kept within 1-255 (1 when unknown).

    Parameters
    ----------
    present, filled : ndarray of bool, shape (...)
        Points in the frame; points filled by tracking (not measured).
    residual_mm : ndarray of float, shape (...)
        RMS distance of the point's rays from it, millimetres; NaN where unknown.
    cameras : ndarray of uint8, shape (...)
        The cameras that saw the point, bits 0-6 (:data:`CAMERA_BITS`).
    scale_mm : float
        ``|POINT:SCALE|``, millimetres.

    Returns
    -------
    ndarray of float32, shape (...)
    """
    units = residual_mm.astype(np.float64) / scale_mm
    with np.errstate(invalid="ignore"):
        residual = np.where(np.isfinite(units), np.clip(np.rint(units), 1.0, 255.0), 1.0)
    measured = residual + 256.0 * cameras
    word = np.where(present, np.where(filled, 0.0, measured), -1.0)
    return word.astype(np.float32)


def point_data(points_mm: np.ndarray, word: np.ndarray) -> bytes:
    """The point records of consecutive frames: x, y, z and the fourth word, float32 each.

    Parameters
    ----------
    points_mm : ndarray, shape (n_frames, n_points, 3)
        Positions in the file's axes, millimetres.
    word : ndarray, shape (n_frames, n_points)
        The fourth words (:func:`fourth_word`).

    Returns
    -------
    bytes
        ``16 * n_frames * n_points`` bytes.
    """
    block = np.empty(word.shape + (4,), "<f4")
    block[..., :3] = points_mm
    block[..., 3] = word
    return block.tobytes()
