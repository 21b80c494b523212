"""Tests of mocaptools.mcapchunks: chunk decompression bounded by the declared size,
salvage of a cut chunk, the reused buffers, the CRC."""

from __future__ import annotations

import io
import zlib

import lz4.frame
import numpy as np
import pytest
import zstandard

from mocaptools.mcapchunks import MAX_RECORD_BYTES, Scratch, crc32, decompress, salvage

RECORDS = bytes(range(256)) * 40


def compressed(compression: str, data: bytes = RECORDS, *, with_size: bool = True) -> bytes:
    if compression == "zstd":
        return zstandard.ZstdCompressor(write_content_size=with_size).compress(data)
    return lz4.frame.compress(data, store_size=with_size)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
@pytest.mark.parametrize("with_scratch", [False, True])
def test_decompress_gives_exactly_the_declared_size(compression, with_scratch):
    scratch = Scratch() if with_scratch else None
    data, reason = decompress(compressed(compression), compression, len(RECORDS), scratch)
    assert reason == "" and bytes(data) == RECORDS
    data, reason = decompress(compressed(compression), compression, len(RECORDS) + 1, scratch)
    assert data == b"" and f"declares {len(RECORDS)} bytes uncompressed" in reason
    data, reason = decompress(compressed(compression, with_size=False), compression, len(RECORDS) - 10, scratch)
    assert data == b"" and reason == f"its {compression} data expands beyond the {len(RECORDS) - 10} bytes it declares"
    data, reason = decompress(b"\x00" * 40, compression, len(RECORDS), scratch)
    assert data == b"" and reason.startswith(f"{compression} data is corrupt")


def test_decompress_bounds_before_allocating():
    data, reason = decompress(compressed("zstd"), "zstd", MAX_RECORD_BYTES + 1)
    assert data == b"" and reason == (f"it declares {MAX_RECORD_BYTES + 1} bytes uncompressed, more than the "
                                      f"1 GiB a chunk may hold")
    assert decompress(RECORDS, "", len(RECORDS)) == (RECORDS, "")
    assert decompress(RECORDS, "", 5) == (b"", f"expected 5 bytes uncompressed, got {len(RECORDS)}")


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
def test_salvage_gives_back_a_prefix_of_a_cut_chunk(compression):
    data = np.random.default_rng(0).integers(0, 16, 1 << 20, dtype=np.uint8).tobytes()   # many blocks
    whole = compressed(compression, data) if compression else data
    got = bytes(salvage(memoryview(whole[: len(whole) * 3 // 4]), compression, len(data)))
    assert len(got) > 0 and data.startswith(got)
    assert salvage(memoryview(whole), compression, MAX_RECORD_BYTES + 1) == b""


def test_scratch_is_reused_and_reads_into_its_buffer():
    first = Scratch.take()
    first.give_back()
    assert Scratch.take() is first
    view = first.read(io.BytesIO(b"abcdef"), "body", 4)
    assert bytes(view) == b"abcd" and view.readonly
    assert bytes(first.read(io.BytesIO(b"xy"), "body", 4)) == b"xy"     # fewer at the end
    first.give_back()


def test_crc32_is_zlibs():
    assert crc32(RECORDS) == zlib.crc32(RECORDS)
    assert crc32(RECORDS[100:], crc32(RECORDS[:100])) == zlib.crc32(RECORDS)
