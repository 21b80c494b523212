"""Tests of mocaptools.mcapfile (through Recording and directly): damaged files read up
to the damage, salvage of a cut chunk, spans read apart, and the reader's own API."""

from __future__ import annotations

import logging
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocaptools.errors import RecordingError
from mocaptools.mcapfile import McapFile, log_time_ns
from mocaptools.recording import IMAGE_SCHEMA, JOINT_STATE_SCHEMA, Recording, Truncation
from mocaptools.rosmsg import decode_stamp
from recording_sessions import Cam, cut, write_rig_session, write_session
from recording_sessions import rng  # noqa: F401 - a fixture


# ----------------------------------------------------------------------------- truncation


def message_ends(path: Path) -> list[int]:
    """File offset at which each message ends, in order (files without compression)."""
    data = path.read_bytes()
    ends, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        body = pos + 9
        if op == 0x05:
            ends.append(body + length)
        elif op == 0x06:
            clen = struct.unpack_from("<I", data, body + 28)[0]
            assert data[body + 32 : body + 32 + clen] == b""
            p = body + 32 + clen + 8
            end = p + struct.unpack_from("<Q", data, body + 32 + clen)[0]
            while p < end:
                iop, ilen = struct.unpack_from("<BQ", data, p)
                if iop == 0x05:
                    ends.append(p + 9 + ilen)
                p += 9 + ilen
        elif op in (0x02, 0x0F):
            break
        pos = body + length
    return ends


def chunks(path: Path) -> list[tuple[int, int, int]]:
    """(start, end, number of messages) of each chunk record, from the summary."""
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    data = path.read_bytes()
    out = []
    with open(path, "rb") as f:
        for index in make_reader(f).get_summary().chunk_indexes:
            start = index.chunk_start_offset
            chunk = Chunk.read(ReadDataStream(BytesIO(data[start + 9 : start + index.chunk_length])))
            n = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            out.append((start, start + index.chunk_length, n))
    return out


def count_messages(path: Path) -> int:
    return sum(1 for _ in Recording(path).mcap.messages(lambda channel: True))


def summary_start(path: Path) -> int:
    data = path.read_bytes()
    return struct.unpack_from("<Q", data, len(data) - 37 + 9)[0]


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    rng = np.random.default_rng(7)
    folder = tmp_path_factory.mktemp("sessions")
    out = {}
    for name, options in {
        "zstd": dict(chunk_size=2_000),
        "lz4": dict(chunk_size=2_000, compression="lz4"),
        "none": dict(chunk_size=2_000, compression="none"),
        "no-chunks": dict(use_chunking=False),
    }.items():
        path = folder / f"{name}.mcap"
        write_session(path, rng, n_frames=10, shape=(10, 12), **options)
        out[name] = path
    return out


def read_all(path):
    rec = Recording(path)
    frames = [(f.topic, f.stamp_ns, f.image.tobytes()) for f in rec.frames()]
    joints = {n: (s.t_ns.tolist(), s.position.tolist()) for n, s in rec.joint_states().items()}
    return rec, frames, joints


def check_cut(path: Path, dst: Path, n: int):
    """Read ``path`` cut after ``n`` bytes: a prefix of the whole, never an error."""
    _, full_frames, full_joints = read_all(path)
    rec, frames, joints = read_all(cut(path, dst, n))
    assert isinstance(rec.truncation, Truncation)
    assert rec.truncation.valid_bytes + rec.truncation.lost_bytes == n
    assert frames == full_frames[: len(frames)]
    for name, (t, p) in joints.items():
        assert t == full_joints[name][0][: len(t)] and p == full_joints[name][1][: len(p)]
    n_read = count_messages(dst)
    if path.name in ("none.mcap", "no-chunks.mcap"):
        # every message wholly before the cut comes back
        assert n_read == sum(1 for e in message_ends(path) if e <= n)
    else:
        # at least every message of the chunks wholly before the cut
        assert n_read >= sum(k for _, end, k in chunks(path) if end <= n)
    return rec, frames, joints


@pytest.mark.parametrize("kind", ["zstd", "lz4", "none", "no-chunks"])
def test_truncated_at_many_offsets(sessions, tmp_path, kind, caplog):
    path = sessions[kind]
    stop = summary_start(path)
    offsets = list(range(8, 200, 23)) + list(range(200, stop - 200, 1499)) + [stop - 40, stop - 1]
    for n in offsets:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="mocaptools.mcapfile"):
            check_cut(path, tmp_path / "cut.mcap", n)
        messages = [r.getMessage() for r in caplog.records]
        assert any("truncated after byte" in m and "could not be read" in m for m in messages)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_cut_chunk_gives_back_what_decompresses(tmp_path, rng, compression):
    path = tmp_path / "big.mcap"
    frames, _, _ = write_session(path, rng, n_frames=30, cameras=2, shape=(100, 200),
                                 compression=compression, chunk_size=1 << 20)
    (start, end, k), *_ = chunks(path)
    assert k > 40  # one big chunk of many zstd / lz4 blocks
    rec, got, _ = check_cut(path, tmp_path / "mid.mcap", start + (end - start) * 3 // 4)
    assert rec.truncation.valid_bytes == start
    assert len(got) > len(frames) // 3


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(0.0, 1.0))
def test_truncated_hypothesis(sessions, tmp_path, fraction):
    for kind in ("none", "no-chunks", "zstd"):
        path = sessions[kind]
        n = 8 + int(fraction * (summary_start(path) - 1 - 8))
        check_cut(path, tmp_path / f"h-{kind}.mcap", n)


def test_cut_after_data_end_is_whole(sessions, tmp_path):
    path = sessions["zstd"]
    _, full_frames, full_joints = read_all(path)
    rec, frames, joints = read_all(cut(path, tmp_path / "c.mcap", summary_start(path) + 10))
    assert rec.truncation is None and frames == full_frames and joints == full_joints
    assert rec.attachments["rig.json"].startswith(b"{")  # found by scanning, no summary


def test_length_past_end_of_file(sessions, tmp_path):
    path = sessions["zstd"]
    data = bytearray(path.read_bytes()[: chunks(path)[-1][1]])
    # the last chunk's length field now claims far more bytes than the file has
    with open(path, "rb") as f:
        from mcap.reader import make_reader

        last = make_reader(f).get_summary().chunk_indexes[-1]
    struct.pack_into("<Q", data, last.chunk_start_offset + 1, 10**12)
    bad = tmp_path / "long.mcap"
    bad.write_bytes(bytes(data))
    rec = Recording(bad)
    frames = list(rec.frames())
    assert rec.truncation == Truncation(last.chunk_start_offset, len(data) - last.chunk_start_offset)
    assert str(rec.truncation) == (f"truncated after byte {last.chunk_start_offset}: "
                                   f"{len(data) - last.chunk_start_offset} bytes at the end could not be read")
    _, full_frames, _ = read_all(path)
    assert len(frames) >= 1 and [f.stamp_ns for f in frames] == [f[1] for f in full_frames[: len(frames)]]


@pytest.mark.parametrize("kind", ["zstd", "lz4"])
def test_corrupt_last_chunk_is_truncation(sessions, tmp_path, kind):
    from mcap.reader import make_reader

    path = sessions[kind]
    with open(path, "rb") as f:
        indexes = make_reader(f).get_summary().chunk_indexes
    last, middle = indexes[-1], indexes[len(indexes) // 2]
    data = bytearray(path.read_bytes())
    end = last.chunk_start_offset + last.chunk_length + last.message_index_length
    tail = bytearray(data[:end])
    for i in range(last.chunk_length - 200, last.chunk_length - 20):
        tail[last.chunk_start_offset + i] ^= 0x5A
    bad = tmp_path / "corrupt-tail.mcap"
    bad.write_bytes(bytes(tail))
    rec = Recording(bad)
    frames = list(rec.frames())
    assert rec.truncation is not None and rec.truncation.valid_bytes == last.chunk_start_offset
    _, full_frames, _ = read_all(path)
    assert len(frames) > 0
    assert [(f.topic, f.stamp_ns) for f in frames] == [(f[0], f[1]) for f in full_frames[: len(frames)]]
    # the same damage inside a whole file is an error, not a truncation
    whole = bytearray(data)
    for i in range(70, middle.chunk_length - 20):
        whole[middle.chunk_start_offset + i] ^= 0x5A
    bad.write_bytes(bytes(whole))
    with pytest.raises(RecordingError, match=rf"corrupt-tail\.mcap: chunk at byte {middle.chunk_start_offset} is corrupt"):
        list(Recording(bad).frames())


def test_truncated_index_free_file_has_attachments(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_session(path, rng, n_frames=5)
    data = path.read_bytes()
    cutp = cut(path, tmp_path / "c.mcap", len(data) // 2)
    rec = Recording(cutp)
    assert rec.attachments["control_points.csv"] == b"id,x,y,z\np1,0,0,0\n"
    assert rec.metadata == {"session": {"kind": "calibration", "operator": "x"}}
    assert rec.truncation is not None


# ----------------------------------------------------------------------------- spans


@pytest.mark.parametrize("options", [{"chunk_size": 3_000}, {"chunk_size": 3_000, "compression": "lz4"},
                                     {"chunk_size": 3_000, "compression": "none"}], ids=["zstd", "lz4", "none"])
def test_spans_read_apart_give_the_one_pass_events(tmp_path, rng, options):
    """Every record lies in one span: the spans' step events, read apart and put
    together in order, are the one-pass events, whatever the spans' size, and
    assembled they are the steps of steps()."""
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, drop={(3, "cam2")}, **options)
    cams = [Cam("cam1"), Cam("cam2"), Cam("cam3")]

    def key(event):
        topic, stamp, a, b = event
        return (topic, stamp, a.tobytes() if isinstance(a, np.ndarray) else a, b)

    recording = Recording(path)
    whole = [key(e) for e in recording.step_events(cams)]
    n_chunks = len(recording.mcap.summary().chunks)
    assert n_chunks > 10 and {k[0] for k in whole} == {"/cam1/image_raw", "/cam2/image_raw", "/cam3/image_raw",
                                                       "/stage/joint_states"}
    for size in (1, 10_000, 1 << 30):
        spans = Recording(path).spans(size)
        expected = {1: (n_chunks, n_chunks), 10_000: (2, n_chunks // 2), 1 << 30: (1, 1)}[size]
        assert expected[0] <= len(spans) <= expected[1]
        assert spans[0][0] == 8 and spans[-1][1] is None
        assert all(a[1] == b[0] for a, b in zip(spans[:-1], spans[1:]))
        parts = [key(e) for span in spans for e in Recording(path).step_events(cams, span)]
        assert parts == whole
    # a hook's result travels with its frame; the image stays behind
    events = [e for span in spans for e in recording.step_events(cams, span, hook=lambda im: int(im.sum()))]
    steps = list(recording.assemble_steps(cams, events))
    expected = list(Recording(path).steps(cams))
    assert [s.stamp_ns for s in steps] == [s.stamp_ns for s in expected]
    for got, want in zip(steps, expected):
        assert list(got.frames) == list(want.frames)
        for cam, frame in got.frames.items():
            assert frame.image is None and frame.data == int(want.frames[cam].image.sum())
            assert (frame.pan_rad, frame.tilt_rad) == (want.frames[cam].pan_rad, want.frames[cam].tilt_rad)


def test_spans_need_a_whole_file_with_a_chunk_index(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, chunk_size=3_000)
    assert len(Recording(path).spans(1)) > 1
    assert Recording(cut(path, tmp_path / "cut.mcap", path.stat().st_size - 100)).spans(1) is None
    write_rig_session(tmp_path / "flat.mcap", rng, use_chunking=False)
    assert Recording(tmp_path / "flat.mcap").spans(1) is None


# ----------------------------------------------------------------------------- the reader alone


def test_mcap_file_streams_chosen_channels_with_their_log_times(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_session(path, rng, n_frames=6)
    mcap = McapFile(path)
    assert mcap.path == path and mcap.whole and mcap.size == path.stat().st_size and mcap.truncation is None
    channels = mcap.channels()
    assert sorted((c.topic, c.schema_name, c.message_encoding) for c in channels.values()) == [
        ("/cam1/image_raw", IMAGE_SCHEMA, "cdr"), ("/cam2/image_raw", IMAGE_SCHEMA, "cdr"),
        ("/cam3/image_raw", IMAGE_SCHEMA, "cdr"), ("/stage/joint_commands", JOINT_STATE_SCHEMA, "cdr"),
        ("/stage/joint_states", JOINT_STATE_SCHEMA, "cdr")]
    asked = []

    def select(channel):
        asked.append(channel.topic)
        return channel.topic == "/cam2/image_raw"

    got = [(channel.topic, decode_stamp(buf, s, e, ""), log_time_ns(buf, s)) for channel, buf, s, e
           in mcap.messages(select)]
    assert len(got) == 6 and {t for t, _, _ in got} == {"/cam2/image_raw"}
    assert all(log == stamp + 1_000 for _, stamp, log in got)      # as write_session logged them
    assert sorted(asked) == sorted(set(asked))                      # asked once per channel
    summary = mcap.summary()
    assert summary.channels_complete and summary.attachments_complete and summary.metadata_complete
    assert summary.log_span[0] < summary.log_span[1] and len(summary.chunks) >= 1
    assert mcap.attachments() == {"rig.json": b'{"format": "mocaptools-rig"}',
                                  "control_points.csv": b"id,x,y,z\np1,0,0,0\n"}
    assert mcap.metadata() == {"session": {"kind": "calibration", "operator": "x"}}


def test_mcap_file_bounds_attachments(tmp_path, rng, caplog):
    """rig.json's record holds 84 bytes, control_points.csv's 77."""
    for index in (True, False):
        path = tmp_path / f"s-{index}.mcap"
        write_session(path, rng, n_frames=2, index=index)
        with caplog.at_level(logging.WARNING, logger="mocaptools.mcapfile"):
            attachments = McapFile(path, max_attachment_bytes=80).attachments()
        assert attachments == {"control_points.csv": b"id,x,y,z\np1,0,0,0\n"}
        assert any("attachment 'rig.json' at byte" in r.getMessage() and "is not loaded" in r.getMessage()
                   for r in caplog.records)
        caplog.clear()


def test_mcap_file_window_span_finds_the_chunks_of_a_late_start(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, seconds=1.0, cameras=("cam1",), chunk_size=3_000)
    mcap = McapFile(path)
    images = frozenset(c.id for c in mcap.channels().values() if c.topic == "/cam1/image_raw")
    start = 10_000_000_000 + 800_000_000
    span = mcap.window_span(images, start, decode_stamp)
    assert span is not None and span[0] > 8 and span[1] is None
    late = [decode_stamp(buf, s, e, "") for _, buf, s, e in mcap.messages(lambda c: c.id in images, span)]
    every = [decode_stamp(buf, s, e, "") for _, buf, s, e in mcap.messages(lambda c: c.id in images)]
    assert late == every[len(every) - len(late):] and late[0] < start and len(late) < len(every) / 2
    assert mcap.window_span(images, 0, decode_stamp) is None         # from the start: no span
    assert mcap.window_span(frozenset(), start, decode_stamp) is None


def test_mcap_file_reads_only_regular_mcap_files(tmp_path):
    import os

    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    with pytest.raises(RecordingError, match=r"pipe\.mcap: expected an MCAP recording, got something that is not "
                                             r"a regular file"):
        McapFile(fifo)
    text = tmp_path / "t.mcap"
    text.write_bytes(b"not mcap")
    with pytest.raises(RecordingError, match=r"t\.mcap: expected an MCAP recording starting with"):
        McapFile(text)
    with pytest.raises(RecordingError, match=r"missing\.mcap: cannot read the recording"):
        McapFile(tmp_path / "missing.mcap")
