"""Tests of mocaptools.mcaprecords: the bounds-checked cursor and the summary section of a
file, against what the mcap library reads of it."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from mocaptools.mcaprecords import (
    FOOTER_SIZE,
    MAGIC,
    OP_CHANNEL,
    RECORD_HEAD,
    Cursor,
    parse_channel,
    parse_metadata,
    parse_summary,
)
from mocaptools.recording import RecordingWriter


def test_cursor_reads_fields_within_the_record():
    buf = struct.pack("<HIQ", 7, 3, 2**40) + b"abc" + struct.pack("<I", 2) + b"xy"
    c = Cursor(buf, 0, len(buf), "test record")
    assert (c.u16(), c.u32(), c.u64(), c.raw(3), c.string()) == (7, 3, 2**40, b"abc", "xy")
    with pytest.raises(ValueError, match="test record ends early"):
        c.u16()
    with pytest.raises(ValueError, match="test record ends early"):
        Cursor(buf, 0, 5, "test record").u64()
    with pytest.raises(ValueError, match="metadata record ends early"):
        parse_metadata(struct.pack("<I", 1) + b"n" + struct.pack("<I", 100))


def test_the_summary_of_a_written_file(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "s.mcap"
    with RecordingWriter(path, chunk_size=500) as w:
        for i in range(40):
            w.write_image("/cam1/image_raw", 1_000 + i, np.full((4, 6), i, np.uint8), log_time_ns=2_000 + i)
        w.attach("rig.json", b"{}", "application/json")
        w.add_metadata("session", {"kind": "capture"})
    data = path.read_bytes()
    start = struct.unpack_from("<Q", data, len(data) - FOOTER_SIZE - len(MAGIC) + 9)[0]
    summary = parse_summary(data[start: len(data) - FOOTER_SIZE - len(MAGIC)])
    with open(path, "rb") as f:
        theirs = make_reader(f).get_summary()
    assert summary.chunks == sorted((c.chunk_start_offset, c.uncompressed_size) for c in theirs.chunk_indexes)
    assert {cid: (sid, topic) for cid, (sid, topic, _) in summary.channels.items()} == {
        c.id: (c.schema_id, c.topic) for c in theirs.channels.values()}
    assert [name for _, _, name in summary.attachment_index] == ["rig.json"]
    assert [name for _, _, name in summary.metadata_index] == ["session"]
    assert summary.log_span == (2_000, 2_039) and summary.stats == (1, 1, 1)
    assert summary.channels_complete and summary.attachments_complete and summary.metadata_complete
    # the channel record itself, where the summary repeats it
    p = start
    while RECORD_HEAD.unpack_from(data, p)[0] != OP_CHANNEL:
        p += 9 + RECORD_HEAD.unpack_from(data, p)[1]
    length = RECORD_HEAD.unpack_from(data, p)[1]
    assert parse_channel(data, p + 9, p + 9 + length)[2:] == ("/cam1/image_raw", "cdr")
    with pytest.raises(ValueError, match="summary record runs past the footer"):
        parse_summary(data[start: len(data) - FOOTER_SIZE - len(MAGIC) - 1])
