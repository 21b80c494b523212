"""MCAP records: the layout of the records the reader parses.

This module owns the byte layout of the MCAP format (magic, opcodes, record
headers) and the parsing of the records :mod:`mocaptools.mcapfile` needs beyond
messages and chunks: schema and channel records, attachment and metadata records,
and the summary section (schemas, channels, attachment, metadata and chunk
indexes, statistics) as a :class:`Summary`. Every field is read through
:class:`Cursor`, which checks it against the end of its record; a record too short
for what it declares raises :class:`ValueError` or :class:`struct.error`, which
the reader turns into an error naming the file and the byte, or into not using
the summary.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

__all__ = [
    "MAGIC",
    "FOOTER_SIZE",
    "OP_HEADER",
    "OP_FOOTER",
    "OP_SCHEMA",
    "OP_CHANNEL",
    "OP_MESSAGE",
    "OP_CHUNK",
    "OP_MESSAGE_INDEX",
    "OP_CHUNK_INDEX",
    "OP_ATTACHMENT",
    "OP_ATTACHMENT_INDEX",
    "OP_STATISTICS",
    "OP_METADATA",
    "OP_METADATA_INDEX",
    "OP_DATA_END",
    "RECORD_HEAD",
    "CHUNK_HEAD",
    "MESSAGE_HEAD_SIZE",
    "U16",
    "U32",
    "U64",
    "Channel",
    "Cursor",
    "Summary",
    "attachment_name",
    "parse_attachment",
    "parse_channel",
    "parse_metadata",
    "parse_schema",
    "parse_summary",
]

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_ATTACHMENT = 0x09
OP_ATTACHMENT_INDEX = 0x0A
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_DATA_END = 0x0F
FOOTER_SIZE = 9 + 20  # opcode, length, summary_start, summary_offset_start, crc

RECORD_HEAD = struct.Struct("<BQ")      # opcode, length of the body
U16 = struct.Struct("<H")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")
CHUNK_HEAD = struct.Struct("<QQQII")   # start, end, uncompressed size, crc, compression len
MESSAGE_HEAD_SIZE = 22                  # channel id, sequence, log time, publish time


@dataclass
class Channel:
    """A channel record.

    Attributes
    ----------
    id : int
        Channel id.
    topic : str
        Its topic.
    schema_name : str
        Name of its schema; ``""`` where the schema is unknown.
    message_encoding : str
        Its message encoding (``cdr`` in a recording).
    """

    id: int
    topic: str
    schema_name: str
    message_encoding: str


class Cursor:
    """Bounds-checked reads of MCAP record fields from a buffer.

    Parameters
    ----------
    buf : buffer
        Holds the record.
    p, e : int
        Where its fields start and where the record ends in ``buf``.
    what : str
        The record, named by the :class:`ValueError` raised on a field past ``e``.
    """

    __slots__ = ("buf", "p", "e", "what")

    def __init__(self, buf, p: int, e: int, what: str):
        self.buf, self.p, self.e, self.what = buf, p, e, what

    def take(self, n: int):
        """The position of the next ``n`` bytes, which the cursor then passes."""
        if n < 0 or self.p + n > self.e:
            raise ValueError(f"{self.what} ends early")
        start = self.p
        self.p += n
        return start

    def u16(self) -> int:
        """The next field as an unsigned 16-bit little-endian integer; ValueError past the record's end."""
        return U16.unpack_from(self.buf, self.take(2))[0]

    def u32(self) -> int:
        """The next field as an unsigned 32-bit little-endian integer; ValueError past the record's end."""
        return U32.unpack_from(self.buf, self.take(4))[0]

    def u64(self) -> int:
        """The next field as an unsigned 64-bit little-endian integer; ValueError past the record's end."""
        return U64.unpack_from(self.buf, self.take(8))[0]

    def raw(self, n: int) -> bytes:
        """The next ``n`` bytes, copied.

        Parameters
        ----------
        n : int
            How many bytes to read.

        Returns
        -------
        bytes
            The ``n`` bytes at the cursor, which then passes them.

        Raises
        ------
        ValueError
            If ``n`` is negative or the record ends before ``n`` bytes.
        """
        start = self.take(n)
        return bytes(self.buf[start : start + n])

    def string(self) -> str:
        """A string: its uint32 length, then UTF-8 (invalid bytes replaced)."""
        return self.raw(self.u32()).decode("utf-8", "replace")

    def string_map(self) -> dict[str, str]:
        """A map of strings: its uint32 length in bytes, then key and value strings."""
        n = self.u32()
        end = self.p + n
        if end > self.e:
            raise ValueError(f"{self.what} ends early")
        out = {}
        while self.p < end:
            key = self.string()
            out[key] = self.string()
        return out


def parse_schema(buf, s: int, e: int) -> tuple[int, str, str]:
    """``(id, name, encoding)`` of the schema record whose body is ``buf[s:e]``.

    Parameters
    ----------
    buf : buffer
        Holds the record (bytes, bytearray or memoryview).
    s, e : int
        Where the record's body starts and ends in ``buf``, bytes.

    Returns
    -------
    id : int
        The schema id.
    name : str
        The schema name.
    encoding : str
        The schema encoding (``ros2msg`` in a recording).

    Raises
    ------
    ValueError
        If the body ends before its fields do.
    """
    c = Cursor(buf, s, e, "schema record")
    sid = c.u16()
    name = c.string()
    encoding = c.string()
    return sid, name, encoding


def parse_channel(buf, s: int, e: int) -> tuple[int, int, str, str]:
    """``(id, schema id, topic, message encoding)`` of the channel record whose body is ``buf[s:e]``.

    Parameters
    ----------
    buf : buffer
        Holds the record (bytes, bytearray or memoryview).
    s, e : int
        Where the record's body starts and ends in ``buf``, bytes.

    Returns
    -------
    id : int
        The channel id.
    schema_id : int
        The id of its schema (0 for none).
    topic : str
        Its topic.
    message_encoding : str
        Its message encoding (``cdr`` in a recording).

    Raises
    ------
    ValueError
        If the body ends before its fields do.
    """
    c = Cursor(buf, s, e, "channel record")
    cid = c.u16()
    sid = c.u16()
    topic = c.string()
    encoding = c.string()
    return cid, sid, topic, encoding


def parse_attachment(body) -> tuple[str, bytes]:
    """``(name, data)`` of the attachment record ``body`` (without its record header)."""
    c = Cursor(body, 0, len(body), "attachment record")
    c.u64()
    c.u64()
    name = c.string()
    c.string()
    return name, c.raw(c.u64())


def attachment_name(head) -> str:
    """The name of the attachment whose record body starts with ``head``."""
    c = Cursor(head, 0, len(head), "attachment record")
    c.u64(), c.u64()
    return c.string()


def parse_metadata(body) -> tuple[str, dict[str, str]]:
    """``(name, map)`` of the metadata record ``body`` (without its record header)."""
    c = Cursor(body, 0, len(body), "metadata record")
    name = c.string()
    return name, c.string_map()


@dataclass
class Summary:
    """What the summary section of a file says.

    Attributes
    ----------
    schemas : dict of int to (str, str)
        Schema id to name and encoding.
    channels : dict of int to (int, str, str)
        Channel id to schema id, topic and message encoding.
    attachment_index, metadata_index : list of (int, int, str)
        Offset, length and name of each attachment or metadata record.
    stats : (int, int, int) or None
        Counts of channels, attachments and metadata records, from the statistics.
    log_span : (int, int) or None
        The first and last message log time, from the statistics.
    chunks : list of (int, int)
        Offset and uncompressed size of each chunk, from the chunk index.
    """

    schemas: dict[int, tuple[str, str]] = field(default_factory=dict)
    channels: dict[int, tuple[int, str, str]] = field(default_factory=dict)  # id -> sid, topic, enc
    attachment_index: list[tuple[int, int, str]] = field(default_factory=list)
    metadata_index: list[tuple[int, int, str]] = field(default_factory=list)
    stats: tuple[int, int, int] | None = None  # channel, attachment, metadata counts
    log_span: tuple[int, int] | None = None    # first and last message log time
    chunks: list[tuple[int, int]] = field(default_factory=list)  # chunk index: offset, uncompressed size

    @property
    def channels_complete(self) -> bool:
        """Whether :attr:`channels` lists every channel of the file."""
        if self.stats is not None:
            return self.stats[0] == len(self.channels)
        return bool(self.channels)

    @property
    def attachments_complete(self) -> bool:
        """Whether :attr:`attachment_index` lists every attachment of the file."""
        if self.stats is not None:
            return self.stats[1] == len(self.attachment_index)
        return bool(self.attachment_index)

    @property
    def metadata_complete(self) -> bool:
        """Whether :attr:`metadata_index` lists every metadata record of the file."""
        if self.stats is not None:
            return self.stats[2] == len(self.metadata_index)
        return bool(self.metadata_index)


def parse_summary(data) -> Summary:
    """The :class:`Summary` of the records of a summary section, ``data``.

    Raises
    ------
    ValueError, struct.error
        On a record running past the section or too short for its fields.
    """
    summary = Summary()
    p, n = 0, len(data)
    while p < n:
        op, length = RECORD_HEAD.unpack_from(data, p)
        s, e = p + 9, p + 9 + length
        if e > n:
            raise ValueError("summary record runs past the footer")
        if op == OP_SCHEMA:
            sid, name, enc = parse_schema(data, s, e)
            summary.schemas[sid] = (name, enc)
        elif op == OP_CHANNEL:
            cid, sid, topic, enc = parse_channel(data, s, e)
            summary.channels[cid] = (sid, topic, enc)
        elif op == OP_ATTACHMENT_INDEX:
            c = Cursor(data, s, e, "attachment index")
            offset, rec_len = c.u64(), c.u64()
            c.u64(), c.u64(), c.u64()
            summary.attachment_index.append((offset, rec_len, c.string()))
        elif op == OP_METADATA_INDEX:
            c = Cursor(data, s, e, "metadata index")
            offset, rec_len = c.u64(), c.u64()
            summary.metadata_index.append((offset, rec_len, c.string()))
        elif op == OP_CHUNK_INDEX:
            # start and end time, offset, length, message index offsets, their length,
            # compression, compressed and uncompressed size
            q = s + 36 + U32.unpack_from(data, s + 32)[0] + 8
            q += 4 + U32.unpack_from(data, q)[0] + 8
            if q + 8 > e:
                raise ValueError("chunk index record ends early")
            summary.chunks.append((U64.unpack_from(data, s + 16)[0], U64.unpack_from(data, q)[0]))
        elif op == OP_STATISTICS:
            c = Cursor(data, s, e, "statistics")
            c.u64()
            c.u16()
            summary.stats = (c.u32(), c.u32(), c.u32())
            c.u32()
            summary.log_span = (c.u64(), c.u64())
        p = e
    return summary
