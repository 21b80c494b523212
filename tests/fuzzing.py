"""Fuzzing machinery: small valid inputs, their mutations, and a case runner.

A corpus of tiny valid inputs (recordings of 3 cameras with 64 x 64 frames in every
layout the writer has, a rig, control points, a markers table) is mutated: bit flips,
byte overwrites and zeroed runs, truncations, splices, MCAP record lengths, chunk
sizes, CRCs, string lengths and CDR fields (sequence lengths, image sizes, stamps,
angles) set to extremes, inside chunks too (decompressed, changed, compressed again
with a correct CRC so that the change reaches the parsers), decompression bombs,
and mutated JSON and CSV. Each case runs the library readers and, every few cases,
a ``mocap`` command in-process. A case passes when nothing but a MocapError
escapes the library and the command exits 0, or 1 with one ``error: ...`` line and
no traceback. Every case runs under a time limit, and the whole run under an
address-space limit, so a hang or a memory bomb is a failure too.

``tests/test_fuzz.py`` and ``tests/test_hardening.py`` use it (the corpus is the
``fuzz_corpus`` fixture of ``tests/conftest.py``); ``benchmarks/fuzz.py`` is the
long run.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import random
import resource
import signal
import struct
import sys
import time
import traceback
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from mocaptools.errors import MocapError  # noqa: E402

# ----------------------------------------------------------------------------- corpus

SIDE = 64                       # image width and height, px
PERIOD_NS = 20_000_000          # 50 fps
T0_NS = 1_000_000_000
N_STEPS = 8
CAMERAS = ("cam1", "cam2", "cam3")
MARKERS = np.array([[0.0, 0.0, 1.0], [0.45, 0.3, 1.2], [-0.35, 0.4, 0.7]])


def _look_rotation(forward: np.ndarray) -> np.ndarray:
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def tiny_rig_dict() -> dict:
    """Three 64 x 64 pan-tilt cameras 2 m up around the origin, all looking at (0, 0, 1)."""
    cameras = []
    for cam_id, (x, y) in zip(CAMERAS, ((-1.2, 0.3), (1.2, 0.3), (0.0, -1.3))):
        centre = np.array([x, y, 2.0])
        R = _look_rotation(np.array([0.0, 0.0, 1.0]) - centre)
        cameras.append({
            "id": cam_id, "image_topic": f"/{cam_id}/image_raw", "width": SIDE, "height": SIDE,
            "intrinsics": {"fx": 48.0, "fy": 48.0, "cx": 31.5, "cy": 31.5, "dist": [0.0, 0.0, 0.0, 0.0, 0.0]},
            "R_world_cam_home": R.tolist(), "t_world_cam_home": centre.tolist(),
            "pan_axis": {"direction": [0.0, 0.0, 1.0], "point": centre.tolist()},
            "tilt_axis": {"direction": R[:, 0].tolist(), "point": centre.tolist()},
            "pan_joint": f"{cam_id}_pan", "tilt_joint": f"{cam_id}_tilt",
        })
    return {"format": "mocaptools-rig", "version": 1, "cameras": cameras}


def _angles(t_ns: int) -> list[float]:
    t = (t_ns - T0_NS) * 1e-9
    return [0.02 * t, -0.01 * t, -0.015 * t, 0.012 * t, 0.01 * t, 0.015 * t]


POINTS_CSV = "id,x,y,z\n" + "".join(f"p{i},{x:.3f},{y:.3f},{z:.3f}\n" for i, (x, y, z) in enumerate(MARKERS))


def write_tiny_session(path: Path, *, compression: str = "zstd", chunk_size: int = 4096, use_chunking: bool = True,
                       index: bool = True, seed: int = 0,
                       edit: Callable[[str, int, int, dict], dict | None] | None = None) -> Path:
    """A tiny capture session: 8 time steps of 3 cameras (64 x 64 mono8, 3 markers),
    joint states at 500 Hz and commands at 250 Hz, the rig and control points attached.

    ``edit(kind, i, k, fields)``, if given, sees every message before it is written
    (``kind`` "image", "state" or "command"; ``i`` the time step or sample index; ``k``
    the camera index) and returns the fields of :func:`encode_image` or
    :func:`encode_joint_state`, changed at will, or None to drop the message.
    """
    from mocaptools.recording import (IMAGE_SCHEMA, JOINT_STATE_SCHEMA, RecordingWriter, encode_image,
                                      encode_joint_state)
    from mocaptools.rig import Rig
    from mocaptools.simulation import render_blobs

    def write(writer, topic, kind, i, k, fields, log_ns):
        if edit is not None:
            fields = edit(kind, i, k, dict(fields))
            if fields is None:
                return
        if kind == "image":
            writer.write_message(topic, IMAGE_SCHEMA, encode_image(**fields), log_ns)
        else:
            writer.write_message(topic, JOINT_STATE_SCHEMA, encode_joint_state(**fields), log_ns)

    rig = Rig.from_dict(tiny_rig_dict())
    rng = np.random.default_rng(seed)
    names = [f"{c}_{a}" for c in CAMERAS for a in ("pan", "tilt")]
    events = []
    for i in range(N_STEPS):
        for k in range(len(CAMERAS)):
            stamp = T0_NS + i * PERIOD_NS + 20_000 * k
            events.append((stamp + 3_000_000, 0, k, stamp, i))
    for j in range(0, (N_STEPS + 1) * PERIOD_NS // 2_000_000 + 10):
        stamp = T0_NS - 10_000_000 + j * 2_000_000
        events.append((stamp + 500_000, 1, 0, stamp, j))
        if j % 2 == 0:
            events.append((stamp + 400_000, 2, 0, stamp, j // 2))
    events.sort()
    with RecordingWriter(path, compression=compression, chunk_size=chunk_size, use_chunking=use_chunking,
                         index=index) as writer:
        writer.add_metadata("session", {"kind": "capture", "fuzz": "tiny"})
        writer.attach("rig.json", json.dumps(tiny_rig_dict()).encode(), "application/json")
        writer.attach("control_points.csv", POINTS_CSV.encode(), "text/csv")
        for log_ns, kind, k, stamp, i in events:
            if kind == 0:
                cam = rig.cameras[k]
                pan, tilt = _angles(stamp)[2 * k: 2 * k + 2]
                markers = MARKERS + [0.1 * (stamp - T0_NS) * 1e-9, 0.0, 0.0]
                image = rng.normal(6.0, 1.5, (SIDE, SIDE)).astype(np.float32)
                uv = cam.project(markers, pan, tilt)
                render_blobs(image, uv, np.full(len(uv), 1.1), np.full(len(uv), 200.0))
                pixels = np.rint(np.clip(image, 0, 255)).astype(np.uint8)
                write(writer, cam.image_topic, "image", i, k,
                      dict(stamp_ns=stamp, image=pixels, frame_id=cam.id), log_ns)
            elif kind == 1:
                write(writer, "/stage/joint_states", "state", i, 0,
                      dict(stamp_ns=stamp, names=names, position=_angles(stamp)), log_ns)
            else:
                write(writer, "/stage/joint_commands", "command", i, 0,
                      dict(stamp_ns=stamp, names=names, position=_angles(stamp + 5_000_000)), log_ns)
    return path


LAYOUTS = {
    "zstd": dict(compression="zstd"),
    "lz4": dict(compression="lz4"),
    "none": dict(compression="none"),
    "no-chunks": dict(use_chunking=False),
    "no-index": dict(index=False, compression="zstd"),
}


@dataclass
class Corpus:
    """Paths of the valid inputs every case starts from, and their bytes."""

    folder: Path
    recordings: dict[str, Path]
    rig: Path
    points: Path
    markers: Path
    data: dict[str, bytes] = field(default_factory=dict)


def build_corpus(folder: Path) -> Corpus:
    """Write the valid inputs into ``folder`` (about 0.3 MB in all)."""
    from mocaptools.reconstruction import reconstruct
    from mocaptools.rig import Rig

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    recordings = {name: write_tiny_session(folder / f"{name}.mcap", **options) for name, options in LAYOUTS.items()}
    rig = folder / "rig.json"
    rig.write_text(json.dumps(tiny_rig_dict(), indent=1))
    points = folder / "points.csv"
    points.write_text(POINTS_CSV)
    markers = folder / "markers.csv"
    reconstruct(recordings["zstd"], Rig.from_dict(tiny_rig_dict()), markers, min_views=2, workers=1)
    corpus = Corpus(folder, recordings, rig, points, markers)
    for path in [*recordings.values(), rig, points, markers]:
        corpus.data[path.name] = path.read_bytes()
    return corpus


# ----------------------------------------------------------------------------- MCAP structure

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 9, 12, 15


@dataclass(frozen=True)
class Field:
    """A fixed-size integer or float field at ``offset`` of a buffer."""

    offset: int
    fmt: str           # struct format: "<Q", "<I", "<i", "<H", "<d", ">I", ...
    label: str


def top_records(data: bytes) -> list[tuple[int, int, int]]:
    """``(opcode, start, end)`` of the top-level records up to the footer or damage."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if op == 0 or end > len(data):
            break
        out.append((op, pos, end))
        if op == OP_FOOTER:
            break
        pos = end
    return out


@dataclass
class ChunkLayout:
    start: int              # record start in the file
    end: int
    compression: str
    usize_at: int
    crc_at: int
    clen_at: int
    rlen_at: int
    records_at: int
    records_end: int


def chunk_layout(data: bytes, start: int, end: int) -> ChunkLayout:
    body = start + 9
    clen = struct.unpack_from("<I", data, body + 28)[0]
    compression = data[body + 32: body + 32 + clen].decode()
    rlen_at = body + 32 + clen
    rlen = struct.unpack_from("<Q", data, rlen_at)[0]
    return ChunkLayout(start, end, compression, body + 16, body + 24, body + 28, rlen_at, rlen_at + 8,
                       rlen_at + 8 + rlen)


def decompress(compression: str, payload: bytes) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(payload)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(payload)
    return bytes(payload)


def compress(compression: str, records: bytes) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor().compress(records)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress(records)
    return bytes(records)


def chunk_record(layout: ChunkLayout, data: bytes, records: bytes, *, crc: int | None = None,
                 payload: bytes | None = None, usize: int | None = None) -> bytes:
    """The chunk record of ``layout`` holding ``records`` (compressed again), its CRC correct
    unless given."""
    start_t, end_t = struct.unpack_from("<QQ", data, layout.start + 9)
    payload = compress(layout.compression, records) if payload is None else payload
    name = layout.compression.encode()
    body = (struct.pack("<QQQII", start_t, end_t, len(records) if usize is None else usize,
                        zlib.crc32(records) if crc is None else crc, len(name))
            + name + struct.pack("<Q", len(payload)) + payload)
    return struct.pack("<BQ", OP_CHUNK, len(body)) + body


def _string_fields(buf: bytes, p: int, e: int, label: str, count: int) -> tuple[list[Field], int]:
    """Fields of ``count`` MCAP strings (u32 length + bytes) from ``p``."""
    fields = []
    for k in range(count):
        if p + 4 > e:
            break
        fields.append(Field(p, "<I", f"{label} string {k} length"))
        p += 4 + struct.unpack_from("<I", buf, p)[0]
    return fields, p


def record_fields(buf: bytes, op: int, s: int, e: int, channels: dict[int, str]) -> list[Field]:
    """Length, size and CDR fields inside one record's body ``buf[s:e]``."""
    fields: list[Field] = []
    if op == OP_SCHEMA:
        fields, _ = _string_fields(buf, s + 2, e, "schema", 3)
    elif op == OP_CHANNEL:
        cid = struct.unpack_from("<H", buf, s)[0]
        fields, p = _string_fields(buf, s + 4, e, "channel", 2)
        if p + 4 <= e:
            channels[cid] = buf[s + 8: s + 8 + struct.unpack_from("<I", buf, s + 4)[0]].decode("utf-8", "replace")
            fields.append(Field(p, "<I", "channel metadata map length"))
        fields.append(Field(s, "<H", "channel id"))
        fields.append(Field(s + 2, "<H", "channel schema id"))
    elif op == OP_ATTACHMENT:
        fields, p = _string_fields(buf, s + 16, e, "attachment", 2)
        if p + 8 <= e:
            fields.append(Field(p, "<Q", "attachment data length"))
    elif op == OP_METADATA:
        fields, p = _string_fields(buf, s, e, "metadata", 1)
        if p + 4 <= e:
            fields.append(Field(p, "<I", "metadata map length"))
    elif op == OP_MESSAGE and e - s >= 22:
        cid = struct.unpack_from("<H", buf, s)[0]
        fields.append(Field(s, "<H", "message channel id"))
        fields += cdr_fields(buf, s + 22, e, channels.get(cid, ""))
    return fields


def cdr_fields(buf: bytes, s: int, e: int, topic: str) -> list[Field]:
    """The fields of an Image or JointState CDR message in ``buf[s:e]`` (little-endian as written)."""
    out: list[Field] = []
    if e - s < 16 or buf[s + 1] != 1:
        return out
    o = s + 4

    def align(p: int, n: int) -> int:
        return o + ((p - o + n - 1) & ~(n - 1))

    out += [Field(o, "<i", "header.stamp.sec"), Field(o + 4, "<I", "header.stamp.nanosec"),
            Field(o + 8, "<I", "header.frame_id length")]
    p = o + 12 + struct.unpack_from("<I", buf, o + 8)[0]
    try:
        if topic.endswith("image_raw"):
            p = align(p, 4)
            out += [Field(p, "<I", "image height"), Field(p + 4, "<I", "image width"),
                    Field(p + 8, "<I", "image encoding length")]
            p = p + 12 + struct.unpack_from("<I", buf, p + 8)[0]
            out.append(Field(p, "<B", "image is_bigendian"))
            p = align(p + 1, 4)
            out += [Field(p, "<I", "image step"), Field(p + 4, "<I", "image data length")]
        elif topic.endswith(("joint_states", "joint_commands")):
            p = align(p, 4)
            n = struct.unpack_from("<I", buf, p)[0]
            out.append(Field(p, "<I", "joint names count"))
            p += 4
            for k in range(n):
                p = align(p, 4)
                out.append(Field(p, "<I", f"joint name {k} length"))
                p += 4 + struct.unpack_from("<I", buf, p)[0]
            for what in ("position", "velocity", "effort"):
                p = align(p, 4)
                m = struct.unpack_from("<I", buf, p)[0]
                out.append(Field(p, "<I", f"joint {what} count"))
                p += 4
                if m:
                    p = align(p, 8)
                    if what == "position":
                        out += [Field(p + 8 * k, "<d", f"joint position {k}") for k in range(m)]
                    p += 8 * m
    except struct.error:
        pass
    return [f for f in out if f.offset + struct.calcsize(f.fmt) <= e]


def inner_records(buf: bytes, s: int, e: int) -> Iterator[tuple[int, int, int]]:
    """``(opcode, body start, body end)`` of the records in ``buf[s:e]``."""
    p = s
    while p + 9 <= e:
        op, length = struct.unpack_from("<BQ", buf, p)
        if p + 9 + length > e:
            return
        yield op, p + 9, p + 9 + length
        p += 9 + length


# ----------------------------------------------------------------------------- mutations

U64_EXTREMES = (0, 1, 8, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**40, 2**62, 2**63 - 1, 2**63, 2**64 - 1)
U32_EXTREMES = (0, 1, 3, 7, 255, 2**15, 2**16, 2**24, 2**31 - 1, 2**31, 2**32 - 2, 2**32 - 1)
I32_EXTREMES = (0, -1, 1, -(2**31), 2**31 - 1)
F64_EXTREMES = (math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 0.0, -0.0, 1e6)
U16_EXTREMES = (0, 1, 2, 7, 2**16 - 1)
U8_EXTREMES = (0, 1, 2, 255)


def extreme(fmt: str, rnd: random.Random, current: int | float):
    code = fmt[-1]
    if code == "d":
        return rnd.choice(F64_EXTREMES)
    pool = {"Q": U64_EXTREMES, "I": U32_EXTREMES, "i": I32_EXTREMES, "H": U16_EXTREMES, "B": U8_EXTREMES}[code]
    low, high = (-(2**31), 2**31 - 1) if code == "i" else (0, 2 ** (8 * struct.calcsize(fmt)) - 1)
    near = [v for v in (current - 1, current + 1, current * 2, current // 2) if low <= v <= high]
    return rnd.choice(pool + tuple(near))


def _set(buf: bytearray, f: Field, rnd: random.Random) -> str:
    current = struct.unpack_from(f.fmt, buf, f.offset)[0]
    value = extreme(f.fmt, rnd, current)
    struct.pack_into(f.fmt, buf, f.offset, value)
    return f"{f.label} {current!r} -> {value!r}"


def _raw(buf: bytearray, rnd: random.Random, lo: int = 0) -> str:
    """A raw change somewhere in ``buf[lo:]``: bit flip, byte overwrite or zeroed run."""
    if len(buf) <= lo:
        return "nothing to change"
    kind = rnd.choice(("flip", "flip", "bytes", "zeros", "ff"))
    at = rnd.randrange(lo, len(buf))
    if kind == "flip":
        bit = rnd.randrange(8)
        buf[at] ^= 1 << bit
        return f"bit {bit} of byte {at} flipped"
    n = min(rnd.choice((1, 2, 4, 8, 64, 1024)), len(buf) - at)
    fill = {"bytes": bytes(rnd.randrange(256) for _ in range(n)), "zeros": bytes(n), "ff": b"\xff" * n}[kind]
    buf[at: at + n] = fill
    return f"{n} bytes at {at} set to {kind}"


_BOMBS: dict[str, bytes] = {}


def bomb(compression: str) -> bytes:
    """A zstd frame of 256 MiB of zeros without its size in the header (about 8 kB), or
    an lz4 frame of 32 MiB (about 130 kB)."""
    if compression not in _BOMBS:
        zeros = bytes(1 << 20)
        if compression == "zstd":
            import zstandard

            compressor = zstandard.ZstdCompressor(level=1, write_content_size=False).compressobj()
            _BOMBS[compression] = b"".join(compressor.compress(zeros) for _ in range(256)) + compressor.flush()
        else:
            import lz4.frame

            compressor = lz4.frame.LZ4FrameCompressor(content_checksum=False)
            _BOMBS[compression] = (compressor.begin() + b"".join(compressor.compress(zeros) for _ in range(32))
                                   + compressor.flush())
    return _BOMBS[compression]


def mutate_recording(data: bytes, rnd: random.Random) -> tuple[bytes, str]:
    """One random change to a valid recording, and what it was."""
    records = top_records(data)
    chunks = [(s, e) for op, s, e in records if op == OP_CHUNK]
    kind = rnd.choice(("raw", "raw", "truncate", "truncate", "top-field", "top-field", "inner", "inner", "inner",
                       "splice", "bomb", "summary"))
    if kind in ("inner", "bomb") and not chunks:
        kind = "top-field"
    if kind == "summary" and not summary_fields(data):
        kind = "raw"
    buf = bytearray(data)
    if kind == "summary":
        what = _set(buf, rnd.choice(summary_fields(data)), rnd)
        fix_crc = rnd.random() < 0.9
        if fix_crc:
            fix_summary_crc(buf)
        return bytes(buf), f"summary: {what}{' (CRC fixed)' if fix_crc else ''}"
    if kind == "raw":
        return bytes(buf), "raw: " + _raw(buf, rnd)
    if kind == "truncate":
        if rnd.random() < 0.5:
            n = rnd.randrange(len(data) + 1)
        else:  # at or near a record boundary
            _, s, e = rnd.choice(records)
            n = max(0, min(len(data), rnd.choice((s, e, s + 9, e - 1, s + 1, e + 1)) + rnd.randint(-3, 3)))
        return data[:n], f"truncated to {n} of {len(data)} bytes"
    if kind == "splice":
        a, b = sorted(rnd.randrange(len(data)) for _ in range(2))
        if rnd.random() < 0.5:
            return data[:a] + data[b:], f"bytes {a}..{b} cut out"
        return data[:b] + data[a:b] + data[b:], f"bytes {a}..{b} repeated"
    if kind == "top-field":
        fields: list[Field] = []
        channels: dict[int, str] = {}
        for op, s, e in records:
            fields.append(Field(s + 1, "<Q", f"record 0x{op:02x} at {s}: length"))
            if op == OP_CHUNK:
                layout = chunk_layout(data, s, e)
                fields += [Field(layout.usize_at, "<Q", f"chunk at {s}: uncompressed size"),
                           Field(layout.crc_at, "<I", f"chunk at {s}: CRC"),
                           Field(layout.clen_at, "<I", f"chunk at {s}: compression length"),
                           Field(layout.rlen_at, "<Q", f"chunk at {s}: records length")]
            else:
                fields += record_fields(data, op, s + 9, e, channels)
        return bytes(buf), "field: " + _set(buf, rnd.choice(fields), rnd)
    s, e = rnd.choice(chunks)
    layout = chunk_layout(data, s, e)
    records_bytes = bytearray(decompress(layout.compression, data[layout.records_at: layout.records_end]))
    if kind == "bomb":
        which = "zstd" if layout.compression != "lz4" else "lz4"
        payload = bomb(which)
        usize = rnd.choice((len(records_bytes), 2**62, 2**64 - 1, 2**31))
        record = chunk_record(replace_compression(layout, which), data, bytes(records_bytes), payload=payload,
                              usize=usize)
        return data[:s] + record + data[e:], f"bomb: chunk at {s} holds a {which} bomb, declares {usize} bytes"
    channels = {}
    for op, rs, re in records:      # channel ids of the file (top level and other chunks)
        if op == OP_CHANNEL:
            record_fields(data, op, rs + 9, re, channels)
        elif op == OP_CHUNK:
            lay = chunk_layout(data, rs, re)
            inner = decompress(lay.compression, data[lay.records_at: lay.records_end])
            for iop, bs, be in inner_records(inner, 0, len(inner)):
                if iop == OP_CHANNEL:
                    record_fields(inner, iop, bs, be, channels)
    fields = []
    for op, bs, be in inner_records(records_bytes, 0, len(records_bytes)):
        fields.append(Field(bs - 8, "<Q", f"inner record 0x{op:02x}: length"))
        fields += record_fields(records_bytes, op, bs, be, channels)
    if fields and rnd.random() < 0.75:
        what = _set(records_bytes, rnd.choice(fields), rnd)
    else:
        what = _raw(records_bytes, rnd)
    fix_crc = rnd.random() < 0.85
    record = chunk_record(layout, data, bytes(records_bytes), crc=None if fix_crc else
                          struct.unpack_from("<I", data, layout.crc_at)[0])
    return (data[:s] + record + data[e:],
            f"inner: chunk at {s}: {what}{' (CRC fixed)' if fix_crc else ' (old CRC)'}")


_SUMMARY_LAYOUTS = {   # opcode: (offset, format, name) of the fields of the summary records
    0x08: ((0, "<Q", "chunk index message_start_time"), (8, "<Q", "chunk index message_end_time"),
           (16, "<Q", "chunk index chunk_start_offset"), (24, "<Q", "chunk index chunk_length"),
           (32, "<I", "chunk index message_index_offsets length")),
    0x0A: ((0, "<Q", "attachment index offset"), (8, "<Q", "attachment index length"),
           (40, "<I", "attachment index name length")),
    0x0D: ((0, "<Q", "metadata index offset"), (8, "<Q", "metadata index length"),
           (16, "<I", "metadata index name length")),
    0x0B: ((0, "<Q", "statistics message_count"), (8, "<H", "statistics schema_count"),
           (10, "<I", "statistics channel_count"), (14, "<I", "statistics attachment_count"),
           (18, "<I", "statistics metadata_count"), (22, "<I", "statistics chunk_count"),
           (26, "<Q", "statistics message_start_time"), (34, "<Q", "statistics message_end_time")),
    0x0E: ((0, "<B", "summary offset group opcode"), (1, "<Q", "summary offset group_start"),
           (9, "<Q", "summary offset group_length")),
}


def _footer(data: bytes) -> int | None:
    pos = len(data) - len(MAGIC) - 29
    if pos < len(MAGIC) or data[-len(MAGIC):] != MAGIC or data[pos] != OP_FOOTER:
        return None
    return pos


def summary_fields(data: bytes) -> list[Field]:
    """The fields of the summary section (and of the footer) of a whole file."""
    footer = _footer(data)
    if footer is None:
        return []
    start = struct.unpack_from("<Q", data, footer + 9)[0]
    fields = [Field(footer + 9, "<Q", "footer summary_start"), Field(footer + 17, "<Q", "footer summary_offset_start")]
    pos, channels = start, {}
    while start and pos + 9 <= footer:
        op, length = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + length > footer:
            break
        fields.append(Field(pos + 1, "<Q", f"summary record 0x{op:02x}: length"))
        for offset, fmt, name in _SUMMARY_LAYOUTS.get(op, ()):
            if offset + struct.calcsize(fmt) <= length:
                fields.append(Field(pos + 9 + offset, fmt, name))
        if op in (OP_SCHEMA, OP_CHANNEL):
            fields += record_fields(data, op, pos + 9, pos + 9 + length, channels)
        pos += 9 + length
    return fields


def fix_summary_crc(buf: bytearray) -> None:
    """Make the footer's CRC match the (changed) summary section, as a writer would."""
    footer = _footer(bytes(buf))
    if footer is None:
        return
    start = struct.unpack_from("<Q", buf, footer + 9)[0]
    if not 0 < start <= footer:
        return
    crc = zlib.crc32(bytes(buf[start:footer]))
    struct.pack_into("<I", buf, footer + 25, zlib.crc32(bytes(buf[footer: footer + 25]), crc))


def replace_compression(layout: ChunkLayout, compression: str) -> ChunkLayout:
    return ChunkLayout(layout.start, layout.end, compression, layout.usize_at, layout.crc_at, layout.clen_at,
                       layout.rlen_at, layout.records_at, layout.records_end)


_JSON_VALUES = (None, True, False, 0, -1, 1, 10**30, -(10**30), 10**400, 2**63, 1e308, -1e308, 1e-320, math.nan, math.inf, -math.inf,
                "", "x", "\n", "\u00e9\u0000", "a" * 2000, [], [0], [0, 0, 0], [[1, 0, 0]] * 3, {}, {"a": 1},
                [[[[[[[[[[1]]]]]]]]]])


def mutate_rig(text: bytes, rnd: random.Random) -> tuple[bytes, str]:
    """One random change to a valid rig file: a value, a deleted key, or raw bytes."""
    kind = rnd.choice(("value", "value", "value", "delete", "raw", "truncate", "deep"))
    if kind == "raw":
        buf = bytearray(text)
        return bytes(buf), "raw: " + _raw(buf, rnd)
    if kind == "truncate":
        n = rnd.randrange(len(text) + 1)
        return text[:n], f"truncated to {n} bytes"
    if kind == "deep":
        depth = rnd.choice((100, 10_000, 200_000))
        return b"[" * depth + b"]" * depth, f"lists nested {depth} deep"
    data = json.loads(text)
    paths: list[tuple] = []

    def walk(node, path):
        paths.append(path)
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, path + (k,))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, path + (i,))

    walk(data, ())
    path = rnd.choice(paths[1:])
    parent = data
    for k in path[:-1]:
        parent = parent[k]
    if kind == "delete" and isinstance(parent, dict):
        del parent[path[-1]]
        what = f"deleted {'.'.join(map(str, path))}"
    else:
        value = copy.deepcopy(rnd.choice(_JSON_VALUES))
        parent[path[-1]] = value
        what = f"{'.'.join(map(str, path))} = {str(value)[:40]}"
    return json.dumps(data).encode(), what


_CSV_CELLS = ("", "nan", "inf", "-inf", "1e999", "x", "0x10", "1,2", '"', "\x00", " 1 ", "1e-400", "9" * 500,
              "\u00e9", "\r", "\n")


def mutate_csv(text: bytes, rnd: random.Random) -> tuple[bytes, str]:
    """One random change to a valid CSV file: a cell, a row, the header, or raw bytes."""
    kind = rnd.choice(("cell", "cell", "cell", "row", "header", "raw", "truncate"))
    if kind == "raw":
        buf = bytearray(text)
        return bytes(buf), "raw: " + _raw(buf, rnd)
    if kind == "truncate":
        n = rnd.randrange(len(text) + 1)
        return text[:n], f"truncated to {n} bytes"
    lines = text.decode().split("\n")
    rows = [line.split(",") for line in lines]
    if kind == "header":
        header = rows[0]
        if rnd.random() < 0.5 and len(header) > 1:
            header.pop(rnd.randrange(len(header)))
            what = "a header column dropped"
        else:
            header[rnd.randrange(len(header))] = rnd.choice(_CSV_CELLS)
            what = "a header cell changed"
    elif kind == "row":
        i = rnd.randrange(1, max(2, len(rows)))
        choice = rnd.choice(("dup", "drop", "short", "long"))
        if i < len(rows):
            if choice == "dup":
                rows.insert(i, list(rows[i]))
            elif choice == "drop":
                rows.pop(i)
            elif choice == "short":
                rows[i] = rows[i][:1]
            else:
                rows[i] = rows[i] + ["1"] * 5
        what = f"row {i}: {choice}"
    else:
        i = rnd.randrange(1, max(2, len(rows)))
        if i < len(rows) and rows[i]:
            j = rnd.randrange(len(rows[i]))
            rows[i][j] = rnd.choice(_CSV_CELLS)
            what = f"cell {i},{j} = {rows[i][j][:20]!r}"
        else:
            what = "nothing"
    return "\n".join(",".join(r) for r in rows).encode(), what


# ----------------------------------------------------------------------------- running

class CaseTimeout(BaseException):
    """A case ran past its time limit (a BaseException, so no ``except Exception`` hides it)."""


@contextlib.contextmanager
def time_limit(seconds: float):
    """Raise CaseTimeout in the main thread after ``seconds`` (no limit where there is no SIGALRM)."""
    if not hasattr(signal, "setitimer") or seconds <= 0:
        yield
        return

    def expire(signum, frame):
        raise CaseTimeout(f"more than {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def address_space_bytes() -> int | None:
    """The process's current virtual size, bytes (Linux), else None."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return pages * resource.getpagesize()


@contextlib.contextmanager
def memory_limit(extra_bytes: int):
    """Limit the address space to its current size plus ``extra_bytes`` (where it can be
    measured): an allocation beyond it raises MemoryError instead of eating the machine."""
    current = address_space_bytes()
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if current is None:
        yield None
        return
    limit = current + extra_bytes
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        yield limit
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MB (ru_maxrss is kB on Linux)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024 if sys.platform != "darwin" else peak / 2**20


@dataclass
class Case:
    """One mutated input and what to run on it."""

    kind: str            # "recording", "rig", "points" or "markers"
    base: str            # the corpus file it came from
    data: bytes
    what: str            # the mutation
    command: list[str] | None = None    # a mocap command (with placeholders) or None: the library


@dataclass
class Result:
    outcome: str         # "ok", "MocapError" or "other"
    detail: str
    seconds: float


_CLI_COMMANDS = {
    "recording": (["info", "{input}"],
                  ["reconstruct", "{input}", "--rig", "{rig}", "-o", "{out}/markers.csv", "--workers", "1"],
                  ["reconstruct", "{input}", "--rig", "{rig}", "-o", "{out}/markers.csv", "--workers", "2"],
                  ["motors", "{input}", "-o", "{out}/motors.png"],
                  ["coverage", "{input}", "--rig", "{rig}", "-o", "{out}/coverage.json", "--workers", "1"],
                  ["calibrate", "{input}", "-o", "{out}/rig.json", "--workers", "1"],
                  ["figures", "--capture", "{input}", "--rig", "{rig}", "-o", "{out}/figures", "--workers", "1"]),
    "rig": (["reconstruct", "{recording}", "--rig", "{input}", "-o", "{out}/markers.csv", "--workers", "1"],
            ["coverage", "{recording}", "--rig", "{input}", "--markers", "{markers}", "-o", "{out}/coverage.json"],
            ["calibrate", "{recording}", "--rig", "{input}", "-o", "{out}/rig.json", "--workers", "1"]),
    "points": (["calibrate", "{recording}", "--points", "{input}", "-o", "{out}/rig.json", "--workers", "1"],),
    "markers": (["coverage", "{recording}", "--rig", "{rig}", "--markers", "{input}", "-o", "{out}/coverage.json"],),
}
_SUFFIX = {"recording": ".mcap", "rig": ".json", "points": ".csv", "markers": ".csv"}


def make_case(corpus: Corpus, rnd: random.Random, *, cli: bool = False, kind: str | None = None,
              commands: tuple[str, ...] | None = None) -> Case:
    """A random case: a mutated corpus file and, with ``cli``, a command to run on it
    (one of ``commands`` if given, e.g. ``("info", "reconstruct")``)."""
    if kind is None:
        kind = rnd.choices(("recording", "rig", "points", "markers"), weights=(6, 2, 1, 1))[0]
    if kind == "recording":
        base = rnd.choice(sorted(LAYOUTS)) + ".mcap"
        data, what = mutate_recording(corpus.data[base], rnd)
    elif kind == "rig":
        base = corpus.rig.name
        data, what = mutate_rig(corpus.data[base], rnd)
    else:
        base = (corpus.points if kind == "points" else corpus.markers).name
        data, what = mutate_csv(corpus.data[base], rnd)
    choices = [c for c in _CLI_COMMANDS[kind] if commands is None or c[0] in commands]
    command = list(rnd.choice(choices)) if cli and choices else None
    return Case(kind, base, data, what, command)


def _library(case: Case, path: Path, corpus: Corpus) -> list[BaseException]:
    """Run the library entry points that read ``path``; the exceptions they raised."""
    from mocaptools.controlpoints import load_control_points
    from mocaptools.coverage import coverage
    from mocaptools.recording import Recording
    from mocaptools.rig import Rig, load_rig
    from mocaptools.info import summarize

    raised: list[BaseException] = []

    def attempt(call: Callable[[], object]) -> None:
        try:
            call()
        except CaseTimeout:
            raise
        except BaseException as exc:  # noqa: BLE001 - every exception is an outcome here
            raised.append(exc)

    if case.kind == "recording":
        rig = Rig.from_dict(tiny_rig_dict())

        def frames():
            for frame in Recording(path).frames():
                frame.image.sum()

        attempt(lambda: Recording(path).cameras)
        attempt(lambda: Recording(path).attachments)
        attempt(lambda: Recording(path).metadata)
        attempt(frames)
        attempt(lambda: (Recording(path).joint_states(), Recording(path).joint_commands()))
        attempt(lambda: [s.frames for s in Recording(path).steps(list(rig))])
        attempt(lambda: [s.frames for s in Recording(path).steps(list(rig), start_ns=T0_NS + 3 * PERIOD_NS,
                                                                 end_ns=T0_NS + 5 * PERIOD_NS)])
        attempt(lambda: Recording(path).time_span_ns())
        attempt(lambda: str(summarize(path)))
    elif case.kind == "rig":
        def use_rig():
            rig = load_rig(path)
            points = MARKERS[None, :, :]
            for cam in rig:
                cam.sees(points, 0.1, -0.1)
                cam.rays_world(np.array([[1.0, 2.0]]), 0.1, -0.1)
            Rig.from_json(rig.to_json())

        attempt(use_rig)
    elif case.kind == "points":
        attempt(lambda: load_control_points(path))
    else:
        attempt(lambda: coverage(corpus.recordings["zstd"], Rig.from_dict(tiny_rig_dict()), markers_path=path))
    return raised


def run_case(case: Case, corpus: Corpus, workdir: Path, *, timeout: float = 10.0) -> Result:
    """Run one case in ``workdir`` (emptied first); classify what happened."""
    import shutil

    shutil.rmtree(workdir, ignore_errors=True)
    workdir.mkdir(parents=True)
    path = workdir / f"input{_SUFFIX[case.kind]}"
    path.write_bytes(case.data)
    out = workdir / "out"
    out.mkdir()
    started = time.perf_counter()
    try:
        with time_limit(timeout):
            if case.command is None:
                raised = _library(case, path, corpus)
                others = [exc for exc in raised if not isinstance(exc, MocapError)]
                if others:
                    exc = others[0]
                    detail = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
                    return Result("other", detail, time.perf_counter() - started)
                outcome = "MocapError" if raised else "ok"
                return Result(outcome, str(raised[0]) if raised else "", time.perf_counter() - started)
            return _cli(case, path, out, corpus, started)
    except CaseTimeout as exc:
        return Result("other", f"timeout: {exc}", time.perf_counter() - started)
    except MemoryError:
        return Result("other", "MemoryError: the address-space limit was hit", time.perf_counter() - started)


def _cli(case: Case, path: Path, out: Path, corpus: Corpus, started: float) -> Result:
    from click.testing import CliRunner

    from mocaptools.cli import main

    args = [a.format(input=path, out=out, rig=corpus.rig, recording=corpus.recordings["zstd"],
                     markers=corpus.markers) for a in case.command]
    before = path.read_bytes()
    result = CliRunner().invoke(main, args)
    seconds = time.perf_counter() - started
    stderr = result.stderr
    lines = stderr.strip().splitlines()
    left = sorted(p.name for p in out.rglob("*") if p.is_file())
    problems = []
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        exc = result.exception
        problems.append("".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
    if result.exit_code not in (0, 1):
        problems.append(f"exit status {result.exit_code}")
    if "Traceback" in result.output or "Traceback" in stderr:
        problems.append("a traceback in the output")
    if result.exit_code == 1 and not (lines and lines[-1].startswith("error: ")
                                      and sum(line.startswith("error: ") for line in lines) == 1):
        problems.append(f"exit 1 without one 'error: ...' line: {stderr[-300:]!r}")
    if result.exit_code == 1 and left:
        problems.append(f"a failed command left output behind: {left}")
    if any(name.endswith(".part") for name in left):
        problems.append(f"temporary files left behind: {left}")
    if path.read_bytes() != before:
        problems.append("the input was modified")
    if problems:
        return Result("other", f"mocap {' '.join(case.command)}: " + "; ".join(problems), seconds)
    if result.exit_code == 1:
        return Result("MocapError", lines[-1], seconds)
    return Result("ok", "", seconds)


# ----------------------------------------------------------------------------- main


def signature(detail: str) -> str:
    """What kind of failure ``detail`` is: the exception and the innermost mocaptools frame,
    else the first problem a command showed."""
    import re

    lines = detail.strip().splitlines()
    errors = [line for line in lines if re.match(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Timeout)\b", line)]
    frames = [line.strip() for line in lines if line.strip().startswith("File ") and "mocaptools" in line
              and "benchmarks" not in line]
    if errors:
        where = ""
        if frames:
            parts = frames[-1].split('"')
            if len(parts) > 2:
                where = f" at {Path(parts[1]).name}:{parts[2].split(',')[1].strip().removeprefix('line ')}"
        return f"{errors[-1].split(':')[0][:60]}{where}"
    return (lines[0] if lines else "")[:120]


def quiet_logging() -> None:
    """Keep the commands' log output (warnings on damaged files) out of the captured streams."""
    import logging

    root = logging.getLogger()
    if not root.handlers:
        root.addHandler(logging.NullHandler())
