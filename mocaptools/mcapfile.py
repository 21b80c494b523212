"""The MCAP container reader: records, chunks, summary, damage, spans; streaming.

This module owns the reading of an MCAP file below its messages' encoding:
:class:`McapFile` streams the messages of chosen channels in file order, one record
(one chunk) at a time, never holding the whole file, and reads the attachments,
metadata records and summary section. It knows nothing of ROS or of the topics
of a session (:mod:`mocaptools.recording` does).

Damaged and hostile files. The reader never trusts a size it has not checked
against the file, and never lets one decide how much memory it takes:

- A file is *whole* when it ends in a footer and the closing magic; otherwise it
  is *truncated*. In a truncated file, damage in the last record (the one the end
  of the file cuts, or the last chunk, after which only message indexes follow) is
  truncation: one logged warning per damaged file and :attr:`McapFile.truncation`;
  complete messages of a cut chunk are still given back. Any damage elsewhere, and
  any damage at all in a whole file, raises :class:`RecordingError` naming the
  file and the byte: a record running past the end of the file, an invalid
  opcode, a chunk whose CRC does not match (every chunk's CRC is checked), a chunk
  that does not decompress to exactly the size it declares.
- Sizes are bounded: a chunk may declare at most 1 GiB uncompressed and a record
  hold at most 1 GiB (more is an error, and nothing of that size is allocated);
  decompression never produces more than the declared size
  (:mod:`mocaptools.mcapchunks`). Attachments larger than ``max_attachment_bytes``
  are not loaded (warned); a summary section larger than 256 MiB, or one whose CRC
  does not match, or an index in it pointing outside the file, is ignored and the
  data section is scanned.
- Only regular files are read (a FIFO or device would block or never end).

Spans. A whole file with a summary can be cut at chunks into byte ranges read
apart (:meth:`McapFile.spans`), and a window of a channel's messages found by
bisection over the chunks, by their stamps (:meth:`McapFile.window_span`).
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from pathlib import Path
from stat import S_ISREG
from typing import Any, Callable, Iterator

from .errors import RecordingError
from .mcapchunks import MAX_RECORD_BYTES, Scratch, crc32, decompress, salvage
from .mcaprecords import (
    CHUNK_HEAD,
    FOOTER_SIZE,
    MAGIC,
    MESSAGE_HEAD_SIZE,
    OP_ATTACHMENT,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    RECORD_HEAD,
    U16,
    U64,
    Channel,
    Summary,
    attachment_name,
    parse_attachment,
    parse_channel,
    parse_metadata,
    parse_schema,
    parse_summary,
)

__all__ = ["MAX_ATTACHMENT_BYTES", "Channel", "McapFile", "Summary", "Truncation", "log_time_ns"]

logger = logging.getLogger(__name__)

#: Attachments larger than this (bytes) are not loaded, by default.
MAX_ATTACHMENT_BYTES = 1 << 26
_SALVAGE_LIMIT = 1 << 28          # largest damaged chunk tail we try to salvage, bytes
_MAX_SUMMARY_BYTES = 1 << 28      # a larger summary section is not used
_PROBES_BACK = 32                 # chunks window_span() looks at before a window's first one, to place every channel
_WARNED: set[tuple[str, int, int]] = set()
_PARTIAL = "partial"
_TOO_BIG = "too big"


@dataclass(frozen=True)
class Truncation:
    """What was lost at the end of a damaged recording.

    Attributes
    ----------
    valid_bytes : int
        Bytes from the start of the file that hold complete records.
    lost_bytes : int
        Bytes after those that could not be read as records (complete messages in a
        cut chunk are still given back).
    """

    valid_bytes: int
    lost_bytes: int

    def __str__(self) -> str:
        return (
            f"truncated after byte {self.valid_bytes}: "
            f"{self.lost_bytes} bytes at the end could not be read"
        )


def log_time_ns(buf, start: int) -> int:
    """The log time of the message whose data :meth:`McapFile.messages` gave at ``buf[start:]``.

    Parameters
    ----------
    buf : buffer
        The buffer :meth:`McapFile.messages` yielded (bytes, bytearray or memoryview).
    start : int
        Where the message's data starts in ``buf``; its record header lies just before.

    Returns
    -------
    int
        The message record's log time (uint64, little-endian), nanoseconds.
    """
    return U64.unpack_from(buf, start - MESSAGE_HEAD_SIZE + 6)[0]


class McapFile:
    """One MCAP file, read as a stream (see the module's notes on damage).

    Parameters
    ----------
    path : Path
        The ``.mcap`` file.
    max_attachment_bytes : int
        Larger attachments are not loaded (a warning names them).

    Attributes
    ----------
    path : Path
        The file.
    size : int
        Its size in bytes when it was opened.
    whole : bool
        Whether it ends in a footer and the closing magic (damage inside it is then
        an error, never truncation).
    truncation : Truncation or None
        Set once a read reached a damaged end; None while the file has read whole.

    Raises
    ------
    RecordingError
        If the file cannot be read, is not a regular file, is empty, or does not
        start with the MCAP magic.
    """

    def __init__(self, path: Path, *, max_attachment_bytes: int = MAX_ATTACHMENT_BYTES):
        self.path = path
        self.max_attachment_bytes = int(max_attachment_bytes)
        self.truncation: Truncation | None = None
        try:
            stat = self.path.stat()
            if not S_ISREG(stat.st_mode):
                raise RecordingError(f"{self.path}: expected an MCAP recording, got something that is not "
                                     f"a regular file.")
            self.size = stat.st_size
            with open(self.path, "rb") as f:
                magic = f.read(len(MAGIC))
                tail = b""
                if self.size >= 2 * len(MAGIC) + FOOTER_SIZE:
                    f.seek(self.size - FOOTER_SIZE - len(MAGIC))
                    tail = f.read(FOOTER_SIZE + len(MAGIC))
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot read the recording: {exc.strerror or exc}.") from None
        # whole: the file ends in a footer and the closing magic; damage inside it is an error
        self.whole = (len(tail) == FOOTER_SIZE + len(MAGIC) and tail.endswith(MAGIC)
                      and RECORD_HEAD.unpack_from(tail) == (OP_FOOTER, 20))
        if not magic:
            raise RecordingError(f"{self.path}: expected an MCAP recording, got an empty file.")
        if magic != MAGIC:
            raise RecordingError(
                f"{self.path}: expected an MCAP recording starting with {MAGIC!r}, "
                f"got {magic!r}."
            )
        self._summary_cache: Summary | None | bool = False
        self._attachments: dict[str, bytes] | None = None
        self._metadata: dict[str, dict[str, str]] | None = None
        self._warned = False

    def _damaged(self, pos: int, reason: str) -> None:
        if self.truncation is None:
            self.truncation = Truncation(valid_bytes=pos, lost_bytes=self.size - pos)
        if not self._warned:
            self._warned = True
            key = (str(self.path), self.size, pos)
            if key not in _WARNED:          # one warning per damaged file, however often it is opened
                _WARNED.add(key)
                logger.warning("%s: %s (%s)", self.path, self.truncation, reason)

    # ------------------------------------------------------------------ summary

    def summary(self) -> Summary | None:
        """The summary section, or None where there is none or it cannot be used
        (read once; a damaged or oversized one is not used, and logged at debug level)."""
        if self._summary_cache is False:
            try:
                self._summary_cache = self._read_summary()
            except (ValueError, struct.error, OSError) as exc:
                logger.debug("%s: summary section not used: %s", self.path, exc)
                self._summary_cache = None
        return self._summary_cache  # type: ignore[return-value]

    def _read_summary(self) -> Summary | None:
        size = self.size
        if size < 8 + FOOTER_SIZE + 8:
            return None
        with open(self.path, "rb") as f:
            f.seek(size - FOOTER_SIZE - 8)
            tail = f.read(FOOTER_SIZE + 8)
            if tail[-8:] != MAGIC:
                return None
            op, length, start, _offsets, crc = struct.unpack_from("<BQQQI", tail)
            if op != OP_FOOTER or length != 20 or start == 0:
                return None
            footer_pos = size - FOOTER_SIZE - 8
            if not 8 < start <= footer_pos or footer_pos - start > _MAX_SUMMARY_BYTES:
                return None
            f.seek(start)
            data = f.read(footer_pos - start)
        if crc:
            check = crc32(data)
            check = crc32(tail[:25], check)
            if check != crc:
                raise ValueError("summary CRC mismatch")
        return parse_summary(data)

    def channels(self) -> dict[int, Channel] | None:
        """Channels from a complete summary, or None when the file must be scanned."""
        summary = self.summary()
        if summary is None or not summary.channels_complete:
            return None
        out = {}
        for cid, (sid, topic, enc) in summary.channels.items():
            name = summary.schemas.get(sid, ("", ""))[0]
            out[cid] = Channel(cid, topic, name, enc)
        return out

    # ------------------------------------------------------------------ records

    def _records(self, f, wanted: frozenset[int], span: tuple[int, int | None] | None = None,
                 scratch: "Scratch | None" = None) -> Iterator[tuple[int, int, Any, Any]]:
        """Top-level records of the data section, or of its byte range ``span``
        (from :meth:`spans`: it starts and ends on records). With ``scratch``,
        chunk bodies are read into its buffer, which the next chunk overwrites.

        Yields ``(opcode, position, body, last)``: ``body`` is None for records not
        in ``wanted``. ``last`` is ``_PARTIAL`` for a chunk cut short by the end of
        the file (``body`` then holds what is left of it); otherwise a function
        telling whether the record is the last one of a damaged file (only message
        indexes, then the end of the file or damage, follow it).
        """
        size = self.size
        pos, stop = span if span is not None else (len(MAGIC), None)
        f.seek(pos)
        head = f.read(9)
        while True:
            if stop is not None and pos >= stop:
                if pos > stop:
                    raise RecordingError(f"{self.path}: the summary's chunk index points inside a record "
                                         f"(byte {stop}).")
                return
            if len(head) < 9:
                reason = "no footer" if not head else "a record header is cut short"
                if self.whole:
                    raise RecordingError(f"{self.path}: the records end at byte {pos} without reaching "
                                         f"the footer: {reason}.")
                self._damaged(pos, reason)
                return
            op, length = RECORD_HEAD.unpack(head)
            end = pos + 9 + length
            if op == 0 or end > size:
                reason = ("invalid record opcode 0" if op == 0 else
                          f"a record of {length} bytes runs past the end of the file")
                if self.whole:
                    raise RecordingError(f"{self.path}: record at byte {pos} is corrupt: {reason} "
                                         f"({size} bytes).")
                if op == OP_CHUNK and op in wanted and size - pos - 9 <= _SALVAGE_LIMIT:
                    yield op, pos, f.read(size - pos - 9), _PARTIAL
                self._damaged(pos, reason)
                return
            if op == OP_FOOTER or op == OP_DATA_END:
                return
            if op in wanted:
                if op == OP_ATTACHMENT and length > self.max_attachment_bytes:
                    body, too_big = f.read(1 << 16), True   # enough for its name
                    f.seek(end)
                elif length > MAX_RECORD_BYTES:
                    raise RecordingError(
                        f"{self.path}: record at byte {pos} declares {length} bytes, more than the "
                        f"{MAX_RECORD_BYTES >> 30} GiB a record may hold."
                    )
                else:
                    body, too_big = (f.read(length) if scratch is None or op != OP_CHUNK
                                     else scratch.read(f, "body", length)), False
            else:
                f.seek(end)
                body, too_big = None, False
            head = f.read(9)
            yield op, pos, body, (_TOO_BIG if too_big else self._last_check(f, end, head))
            pos = end

    def _last_check(self, f, end: int, head: bytes) -> Callable[[], bool]:
        """A function telling whether nothing but message indexes and damage follow ``end``."""

        def last() -> bool:
            pos, nxt = end, head
            saved = f.tell()
            try:
                while True:
                    if len(nxt) < 9:
                        return True
                    op, length = RECORD_HEAD.unpack(nxt)
                    if op == 0 or pos + 9 + length > self.size:
                        return True
                    if op != OP_MESSAGE_INDEX:
                        return False
                    pos += 9 + length
                    f.seek(pos)
                    nxt = f.read(9)
            finally:
                f.seek(saved)

        return last

    def _chunk_records(self, body, pos: int, last, scratch: "Scratch | None" = None) -> tuple[Any, bool]:
        """Decompressed records of one chunk, and whether they are complete (into
        ``scratch``'s buffer, where given, which the next chunk overwrites).

        A corrupt chunk at the end of the file counts as damage; elsewhere it raises.
        """
        partial = last is _PARTIAL
        try:
            start, end, usize, crc, clen = CHUNK_HEAD.unpack_from(body, 0)
            p = CHUNK_HEAD.size
            compression = bytes(body[p : p + clen]).decode("utf-8", "replace")
            p += clen
            (rlen,) = U64.unpack_from(body, p)
            p += 8
        except struct.error:
            if partial or (not self.whole and last()):
                self._damaged(pos, "a chunk header is cut short")
                return b"", False
            raise RecordingError(f"{self.path}: chunk at byte {pos} has a malformed header.") from None
        view = memoryview(body)[p : p + rlen]
        if compression not in ("", "zstd", "lz4"):
            if partial or (not self.whole and last()):
                self._damaged(pos, f"the last chunk has unknown compression {compression!r}")
                return b"", False
            raise RecordingError(
                f"{self.path}: chunk at byte {pos}: expected compression 'zstd', 'lz4' or "
                f"none, got {compression!r}."
            )
        if partial:
            data = salvage(view, compression, usize)
            self._damaged(pos, "the last chunk is cut short")
            return data, False
        if len(view) != rlen:
            data, reason = b"", "chunk records run past the chunk"
        else:
            data, reason = decompress(view, compression, usize, scratch)
            if not reason and crc:
                check = crc32(data)
                if check != crc:
                    reason = f"CRC mismatch (the chunk declares {crc:#010x}, its records give {check:#010x})"
        if reason:
            if not self.whole and last():
                self._damaged(pos, f"the last chunk is corrupt: {reason}")
                return b"", False
            raise RecordingError(f"{self.path}: chunk at byte {pos} is corrupt: {reason}.")
        return data, True

    def spans(self, size: int = 32 << 20) -> list[tuple[int, int | None]] | None:
        """The data section cut at chunks into byte ranges of about ``size``
        uncompressed bytes each, to be read apart, in other processes (each
        record lies in exactly one range; see :meth:`messages`); None where the file must be read in
        one pass: it is damaged or cut short, or its summary lacks the channels
        or the chunk index.
        """
        summary = self.summary()
        if not self.whole or summary is None or not summary.chunks or self.channels() is None:
            return None
        chunks = sorted(summary.chunks)
        cuts, total = [], 0
        for (offset, _), (_, usize) in zip(chunks[1:], chunks[:-1]):
            total += usize
            if total >= size:
                cuts.append(offset)
                total = 0
        with open(self.path, "rb") as f:
            for offset in cuts:
                f.seek(offset)
                head = f.read(9)
                if not len(MAGIC) < offset < self.size or len(head) < 9 or head[0] != OP_CHUNK:
                    logger.debug("%s: chunk index not used: no chunk at byte %d", self.path, offset)
                    return None
        edges = [len(MAGIC)] + cuts + [None]
        return list(zip(edges[:-1], edges[1:]))

    def window_span(self, channel_ids: frozenset[int], start_ns: int,
                    stamp: Callable[[Any, int, int, str], int]) -> tuple[int, None] | None:
        """The data section from a chunk before which no message of ``channel_ids``
        is stamped at or after ``start_ns`` (a span for :meth:`messages`), or None
        where the file must be read from its start.

        Sound wherever stamps never go backwards within a channel (where they do
        the reader raises): a message of a channel stamped before ``start_ns``
        means that every message of that channel before it is too. Chunks of the
        summary's chunk index are decompressed, by bisection, to find the first
        one holding a wanted message stamped at or after ``start_ns``, then, for
        every channel, a chunk at or before it holding one of its messages stamped
        before ``start_ns``; reading starts at the earliest of those. Log times
        are not looked at. None too when the file is damaged, its summary lacks
        the channels or the chunk index, or a channel shows no message before
        ``start_ns`` near that chunk.

        ``stamp(buf, start, end, where)`` is the header stamp of the message in
        ``buf[start:end]``; it raises :class:`RecordingError` on a message it cannot
        read (which is then passed over: read whole, it raises there if it is wanted).
        """
        summary = self.summary()
        if (not channel_ids or not self.whole or summary is None or not summary.chunks
                or self.channels() is None):
            return None
        offsets = sorted({offset for offset, _ in summary.chunks})
        before: dict[int, int] = {}         # channel -> the last chunk probed holding one of its messages stamped before
        probed: set[int] = set()
        scratch = Scratch.take()
        try:
            with open(self.path, "rb") as f:

                def probe(i: int) -> bool | None:
                    probed.add(i)
                    return self._probe(f, scratch, offsets[i], i, channel_ids, start_ns, stamp, before)

                lo, hi = -1, len(offsets)     # a chunk holding no wanted stamp at or after start_ns; one holding one
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    after = probe(mid)
                    if after is None:
                        return None
                    if after:
                        hi = mid
                    else:
                        lo = mid
                i = min(hi, len(offsets) - 1) + 1
                while len(before) < len(channel_ids) and i > 0 and hi - i < _PROBES_BACK:
                    i -= 1
                    if i not in probed and probe(i) is None:
                        return None
        finally:
            scratch.give_back()
        if len(before) < len(channel_ids):
            return None
        first = min(before.values())
        return (offsets[first], None) if first > 0 else None

    def _probe(self, f, scratch: Scratch, pos: int, i: int, channel_ids: frozenset[int], start_ns: int,
               stamp: Callable[[Any, int, int, str], int], before: dict[int, int]) -> bool | None:
        """Whether the chunk at ``pos`` (the ``i``-th) holds a wanted message stamped at or after
        ``start_ns`` (None: the chunk index does not point at a chunk); ``before`` is told the
        channels it holds a message of stamped before."""
        f.seek(pos)
        head = f.read(9)
        if not len(MAGIC) < pos < self.size or len(head) < 9 or head[0] != OP_CHUNK:
            logger.debug("%s: chunk index not used: no chunk at byte %d", self.path, pos)
            return None
        length = RECORD_HEAD.unpack(head)[1]
        if pos + 9 + length > self.size or length > MAX_RECORD_BYTES:
            logger.debug("%s: chunk index not used: the chunk at byte %d runs past the file", self.path, pos)
            return None
        data, _ = self._chunk_records(scratch.read(f, "body", length), pos, lambda: False, scratch)
        after = False
        p, n = 0, len(data)
        while p + 9 <= n:
            op, rlen = RECORD_HEAD.unpack_from(data, p)
            s = p + 9
            p = s + rlen
            if op != OP_MESSAGE or p > n or rlen < 22:
                continue
            cid = U16.unpack_from(data, s)[0]
            if cid not in channel_ids:
                continue
            try:
                t = stamp(data, s + 22, p, "")
            except RecordingError:
                continue                # read whole, it raises there if it is wanted
            if t < start_ns:
                before[cid] = max(before.get(cid, -1), i)
            else:
                after = True
        return after

    def messages(
        self, select: Callable[[Channel], bool],
        span: tuple[int, int | None] | None = None, reuse: bool = False,
    ) -> Iterator[tuple[Channel, Any, int, int]]:
        """Stream the messages of the channels that ``select`` accepts, in file order.

        Yields ``(channel, buffer, start, end)`` with the message's data in
        ``buffer[start:end]``. Every chunk is read and no message is left out by
        time: which messages a window wants is told by their header stamps, which
        only the messages hold (a chunk's log times say nothing about them). With
        ``span`` (from :meth:`spans` or :meth:`window_span`), only the records
        from its start to its end (None: the end of the data section) are read. With
        ``reuse``, every chunk is read and decompressed into the same buffers: a
        message's buffer is only good until the next message is asked for.
        ``select`` is asked once per channel.

        Raises
        ------
        RecordingError
            On damage that is not truncation (see the module's notes), or a
            malformed schema, channel or message record.
        """
        scratch = Scratch.take() if reuse else None
        try:
            yield from self._read_messages(select, span, scratch)
        finally:
            if scratch is not None:
                scratch.give_back()

    def _read_messages(self, select, span, scratch) -> Iterator[tuple[Channel, Any, int, int]]:
        table = _ChannelTable(self.path, self.summary(), select)
        chosen, pick = table.chosen, table.pick
        add_channel, add_schema = table.add_channel, table.add_schema
        wanted = frozenset((OP_CHUNK, OP_MESSAGE, OP_CHANNEL, OP_SCHEMA))
        unpack_rec = RECORD_HEAD.unpack_from
        unpack_u16 = U16.unpack_from
        with open(self.path, "rb") as f:
            for op, pos, body, last in self._records(f, wanted, span, scratch):
                if op == OP_CHUNK:
                    data, whole = self._chunk_records(body, pos, last, scratch)
                    p, n = 0, len(data)
                    while p + 9 <= n:
                        rop, rlen = unpack_rec(data, p)
                        s = p + 9
                        p = s + rlen
                        if p > n:
                            if whole:
                                raise RecordingError(
                                    f"{self.path}: chunk at byte {pos}: a record of {rlen} "
                                    f"bytes runs past the end of the chunk."
                                )
                            break
                        if rop == OP_MESSAGE:
                            if rlen < 22:
                                raise RecordingError(
                                    f"{self.path}: chunk at byte {pos}: message record of "
                                    f"{rlen} bytes is shorter than its 22-byte header."
                                )
                            cid = unpack_u16(data, s)[0]
                            channel = chosen[cid] if cid in chosen else pick(cid)
                            if channel is not None:
                                yield channel, data, s + 22, p
                        elif rop == OP_CHANNEL:
                            add_channel(data, s, p, pos)
                        elif rop == OP_SCHEMA:
                            add_schema(data, s, p, pos)
                    del data
                elif op == OP_MESSAGE:
                    if len(body) < 22:
                        raise RecordingError(
                            f"{self.path}: message record at byte {pos} of {len(body)} bytes "
                            f"is shorter than its 22-byte header."
                        )
                    cid = unpack_u16(body, 0)[0]
                    channel = chosen[cid] if cid in chosen else pick(cid)
                    if channel is not None:
                        yield channel, body, 22, len(body)
                elif op == OP_CHANNEL:
                    add_channel(body, 0, len(body), pos)
                elif op == OP_SCHEMA:
                    add_schema(body, 0, len(body), pos)

    def _scan_top(self) -> None:
        """Read attachments and metadata without decompressing."""
        attachments: dict[str, bytes] = {}
        metadata: dict[str, dict[str, str]] = {}
        wanted = frozenset((OP_ATTACHMENT, OP_METADATA))
        with open(self.path, "rb") as f:
            for op, pos, body, last in self._records(f, wanted):
                try:
                    if last is _TOO_BIG:
                        self._warn_big_attachment(pos, body)
                    elif op == OP_ATTACHMENT:
                        name, data = parse_attachment(body)
                        attachments[name] = data
                    elif op == OP_METADATA:
                        name, values = parse_metadata(body)
                        metadata[name] = values
                except (ValueError, struct.error) as exc:
                    raise RecordingError(
                        f"{self.path}: malformed record at byte {pos}: {exc}."
                    ) from None
        self._attachments = attachments
        self._metadata = metadata

    def _warn_big_attachment(self, pos: int, head) -> None:
        try:
            name = repr(attachment_name(head))
        except (ValueError, struct.error):
            name = "(name unreadable)"
        logger.warning("%s: attachment %s at byte %d is not loaded: larger than %d MiB", self.path, name, pos,
                       self.max_attachment_bytes >> 20)

    def _read_indexed(self, index: list[tuple[int, int, str]], opcode: int) -> list[Any] | None:
        out = []
        with open(self.path, "rb") as f:
            for offset, length, _name in index:
                limit = self.max_attachment_bytes if opcode == OP_ATTACHMENT else MAX_RECORD_BYTES
                if not (len(MAGIC) <= offset and offset + length <= self.size and length <= limit + 9):
                    return None     # the data section is scanned instead
                f.seek(offset)
                record = f.read(length)
                if len(record) != length or length < 9 or record[0] != opcode:
                    return None
                out.append(record[9:])
        return out

    def _indexed(self, complete: bool, index: list[tuple[int, int, str]], opcode: int,
                 parse: Callable[[Any], tuple[str, Any]]) -> dict | None:
        """The records of ``index`` by name, parsed, or None where the data section must be
        scanned instead (an incomplete index, records not where it says, a record unparsable)."""
        if not complete:
            return None
        bodies = self._read_indexed(index, opcode)
        if bodies is None:
            return None
        try:
            return dict(parse(body) for body in bodies)
        except (ValueError, struct.error):
            return None

    def attachments(self) -> dict[str, bytes]:
        """Attachments by name, read once: from the summary's index where it is
        complete and sound, else by a scan of the data section.

        Raises
        ------
        RecordingError
            On a malformed attachment or metadata record met by the scan.
        """
        if self._attachments is None:
            summary = self.summary()
            found = None if summary is None else self._indexed(
                summary.attachments_complete, summary.attachment_index, OP_ATTACHMENT, parse_attachment)
            if found is None:
                self._scan_top()
            else:
                self._attachments = found
        return self._attachments  # type: ignore[return-value]

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name, read as :meth:`attachments` are."""
        if self._metadata is None:
            summary = self.summary()
            found = None if summary is None else self._indexed(
                summary.metadata_complete, summary.metadata_index, OP_METADATA, parse_metadata)
            if found is None:
                self._scan_top()
            else:
                self._metadata = found
        return self._metadata  # type: ignore[return-value]


class _ChannelTable:
    """The schemas and channels one pass over a file knows so far, and which channels it reads."""

    def __init__(self, path: Path, summary: Summary | None, select: Callable[[Channel], bool]):
        self.path = path
        self.select = select
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, Channel] = {}
        self.chosen: dict[int, Channel | None] = {}     # channel id -> the channel, None where not read
        if summary is not None:
            self.schemas = {sid: name for sid, (name, _) in summary.schemas.items()}
            for cid, (sid, topic, enc) in summary.channels.items():
                self.channels[cid] = Channel(cid, topic, self.schemas.get(sid, ""), enc)

    def add_channel(self, buf, s: int, e: int, pos: int) -> None:
        try:
            cid, sid, topic, enc = parse_channel(buf, s, e)
        except (ValueError, struct.error):
            raise RecordingError(f"{self.path}: malformed channel record near byte {pos}.") from None
        self.channels[cid] = Channel(cid, topic, self.schemas.get(sid, ""), enc)
        self.chosen.pop(cid, None)

    def add_schema(self, buf, s: int, e: int, pos: int) -> None:
        try:
            sid, name, _ = parse_schema(buf, s, e)
        except (ValueError, struct.error):
            raise RecordingError(f"{self.path}: malformed schema record near byte {pos}.") from None
        self.schemas[sid] = name

    def pick(self, cid: int) -> Channel | None:
        channel = self.channels.get(cid)
        if channel is not None and not self.select(channel):
            channel = None
        self.chosen[cid] = channel
        return channel
