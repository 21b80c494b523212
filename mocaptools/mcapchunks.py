"""MCAP chunk bodies: bounded decompression, CRC-32, salvage of a cut chunk.

This module owns what turns a chunk's stored records into its records, for the
container reader (:mod:`mocaptools.mcapfile`):

- :func:`decompress` gives a whole chunk's records (zstd, lz4 or uncompressed), or
  says what is wrong with them. It never allocates more than the size the chunk
  declares (at most :data:`MAX_RECORD_BYTES`) nor produces more: a frame that
  declares another size, or expands beyond the chunk's, is corrupt, not a memory
  bomb. Big chunks are decompressed in pieces, so memory follows what comes.
- :func:`salvage` gives as much of a chunk cut short by the end of the file as
  decompresses from what is left.
- :class:`Scratch` holds the buffers and the zstd decompressor that one read
  reuses chunk after chunk.
- :func:`crc32` is the CRC-32 of the MCAP specification (isal's, where installed).
"""

from __future__ import annotations

import threading
from typing import Any, Callable

try:    # the same CRC-32, computed some 15 times faster (chunk CRCs are a share of reading)
    from isal.isal_zlib import crc32
except ImportError:     # pragma: no cover - a platform without isal's wheels
    from zlib import crc32

__all__ = ["MAX_RECORD_BYTES", "Scratch", "crc32", "decompress", "salvage"]

MAX_RECORD_BYTES = 1 << 30        # the most a record may hold, or a chunk declare uncompressed
_ONE_SHOT_BYTES = 1 << 26         # chunks up to this size are decompressed in one call, bigger ones in pieces
_PIECE_BYTES = 1 << 24            # the pieces of a big or cut chunk's decompression


class Scratch:
    """Buffers that one read reuses chunk after chunk (a new buffer per chunk costs
    its pages afresh), and its zstd decompressor. Reads one after another in a
    thread take the same (:meth:`take`, :meth:`give_back`); reads at the same
    time each have their own."""

    _free = threading.local()

    def __init__(self) -> None:
        self.buffers: dict[str, bytearray] = {}
        self.decompressor = None

    @classmethod
    def take(cls) -> "Scratch":
        """A scratch this thread gave back earlier, or a new one.

        Returns
        -------
        Scratch
            Held by the caller until :meth:`give_back`.
        """
        free = cls._free.__dict__.setdefault("list", [])
        return free.pop() if free else cls()

    def give_back(self) -> None:
        """Return this scratch to the thread's free list for the next read's :meth:`take`.

        The list keeps at most two; a scratch beyond them is dropped (its buffers are freed
        with it). The caller must not use the scratch afterwards.
        """
        free = self._free.__dict__.setdefault("list", [])
        if len(free) < 2:
            free.append(self)

    def view(self, name: str, n: int) -> memoryview:
        """The first ``n`` bytes of the buffer ``name``, grown (at least doubled) where too small."""
        buffer = self.buffers.get(name)
        if buffer is None or len(buffer) < n:
            buffer = self.buffers[name] = bytearray(max(n, 2 * len(buffer or b"")))
        return memoryview(buffer)[:n]

    def read(self, f, name: str, n: int) -> memoryview:
        """The next ``n`` bytes of ``f`` (fewer at its end)."""
        out = self.view(name, n)
        return out[: f.readinto(out)].toreadonly()

    def zstd(self):
        """The zstd decompressor of this read, made on first use."""
        if self.decompressor is None:
            import zstandard

            self.decompressor = zstandard.ZstdDecompressor()
        return self.decompressor


def _piece_reader(view, compression: str) -> Callable[[int], bytes]:
    """``read(n)``: the next at most ``n`` bytes of the decompressed ``view`` (b"" at its end)."""
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().stream_reader(view, read_across_frames=False).read
    import lz4.frame

    decompressor = lz4.frame.LZ4FrameDecompressor()
    state = {"input": view}

    def read(n: int) -> bytes:
        if decompressor.eof:
            return b""
        data, state["input"] = state["input"], b""
        return decompressor.decompress(data, max_length=n)

    return read


def _read_pieces(read: Callable[[int], bytes], limit: int, piece: int = _PIECE_BYTES) -> Any:
    """Up to ``limit`` bytes from ``read``, taken in pieces: memory follows what comes, not ``limit``.

    Returns a read-only buffer (bytes or a read-only memoryview).
    """
    out = bytearray()
    while len(out) < limit:
        data = read(min(piece, limit - len(out)))
        if not data:
            break
        out += data
    return memoryview(out).toreadonly()


# what zstandard and lz4 raise on corrupt data
_CODEC_ERRORS: tuple[type[BaseException], ...] = (RuntimeError, ValueError)
try:
    import zstandard as _zstandard

    _CODEC_ERRORS += (_zstandard.ZstdError,)
except ImportError:  # pragma: no cover - a dependency
    pass


def decompress(view, compression: str, usize: int, scratch: "Scratch | None" = None) -> tuple[Any, str]:
    """A whole chunk's records and ``""``, or what is wrong with them and ``b""``.

    Never allocates more than ``usize`` (checked against the 1 GiB bound first) nor
    produces more: a frame that declares another size, or expands beyond
    ``usize``, is corrupt. With ``scratch``, a zstd chunk is decompressed into its
    buffer (a view of which is returned), sparing the pages of a new one.

    Parameters
    ----------
    view : buffer
        The chunk's stored records.
    compression : {"", "zstd", "lz4"}
        The chunk's compression.
    usize : int
        The uncompressed size the chunk declares, bytes.
    scratch : Scratch, optional
        Buffers to decompress into; the result is then good until the next chunk.

    Returns
    -------
    data : buffer
        The records (read-only), or ``b""`` when they are corrupt.
    reason : str
        What is wrong with them, or ``""``.
    """
    if compression == "":
        if len(view) != usize:
            return b"", f"expected {usize} bytes uncompressed, got {len(view)}"
        return view, ""
    if usize > MAX_RECORD_BYTES:
        return b"", (f"it declares {usize} bytes uncompressed, more than the "
                     f"{MAX_RECORD_BYTES >> 30} GiB a chunk may hold")
    try:
        if compression == "zstd":
            data, reason = _decompress_zstd(view, usize, scratch)
            if reason:
                return b"", reason
        else:
            import lz4.frame

            declared = lz4.frame.get_frame_info(view)["content_size"]
            if declared and declared != usize:
                return b"", f"its lz4 frame declares {declared} bytes uncompressed, the chunk {usize}"
            if usize <= _ONE_SHOT_BYTES:
                decompressor = lz4.frame.LZ4FrameDecompressor()
                data = decompressor.decompress(view, max_length=usize + 1)
                if len(data) <= usize and not decompressor.eof:
                    return b"", f"its lz4 frame is incomplete ({len(data)} of {usize} bytes)"
            else:
                data = _read_pieces(_piece_reader(view, compression), usize + 1)
    except _CODEC_ERRORS as exc:
        return b"", f"{compression} data is corrupt ({exc})"
    if len(data) > usize:
        return b"", f"its {compression} data expands beyond the {usize} bytes it declares"
    if len(data) != usize:
        return b"", f"expected {usize} bytes uncompressed, got {len(data)}"
    return data, ""


def _decompress_zstd(view, usize: int, scratch: "Scratch | None") -> tuple[Any, str]:
    """:func:`decompress` for a zstd chunk: the data (at most ``usize + 1`` bytes) and ``""``,
    or ``b""`` and why the frame does not fit the chunk; raises what zstandard raises."""
    import zstandard

    declared = zstandard.frame_content_size(view)
    if declared != -1 and declared != usize:
        return b"", f"its zstd frame declares {declared} bytes uncompressed, the chunk {usize}"
    if usize <= _ONE_SHOT_BYTES and scratch is not None:
        out = scratch.view("data", usize + 1)
        reader = scratch.zstd().stream_reader(view, read_across_frames=False)
        n = 0
        while n <= usize:
            k = reader.readinto(out[n:])
            if not k:
                break
            n += k
        return out[:n].toreadonly(), ""
    if usize <= _ONE_SHOT_BYTES:
        try:
            return zstandard.ZstdDecompressor().decompress(view, max_output_size=usize), ""
        except zstandard.ZstdError:
            if declared != -1:
                raise
            # without its size in the frame: say whether it expands beyond the chunk's
            data = _read_pieces(_piece_reader(view, "zstd"), usize + 1)
            if len(data) <= usize:
                raise
            return data, ""
    return _read_pieces(_piece_reader(view, "zstd"), usize + 1), ""


def salvage(view: memoryview, compression: str, usize: int) -> bytes | memoryview:
    """As much of a cut chunk's records as can be decompressed from what is left (at most
    ``usize``; nothing from a chunk declaring more than a chunk may hold).

    Parameters
    ----------
    view : memoryview
        The chunk's stored (compressed) records, as far as the file goes.
    compression : str
        The chunk's compression: ``"zstd"``, ``"lz4"`` or ``""`` (uncompressed).
    usize : int
        The chunk's declared uncompressed size, bytes.

    Returns
    -------
    bytes or memoryview
        The records decompressed before the data ran out or turned corrupt, at most ``usize``
        bytes: a slice of ``view`` where uncompressed, a read-only view otherwise; ``b""`` where
        ``usize`` exceeds :data:`MAX_RECORD_BYTES`. A decoding error in the damaged tail ends the
        salvage rather than being raised.
    """
    if usize > MAX_RECORD_BYTES:
        return b""
    if compression == "":
        return view[:usize]
    out = bytearray()
    try:
        read = _piece_reader(view, compression)
        while len(out) < usize:
            data = read(min(1 << 16, usize - len(out)))   # small pieces: an error loses little
            if not data:
                break
            out += data
    except _CODEC_ERRORS:  # a damaged tail ends the salvage
        pass
    return memoryview(out).toreadonly()

