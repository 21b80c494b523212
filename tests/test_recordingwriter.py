"""Tests of mocaptools.recordingwriter: files appear whole or not at all, bad arguments."""

from __future__ import annotations

import numpy as np
import pytest

from mocaptools.errors import RecordingError
from mocaptools.recording import JOINT_STATE_DEFINITION, JOINT_STATE_SCHEMA, Recording, RecordingWriter


def test_writer_output_whole_or_not_at_all(tmp_path):
    path = tmp_path / "out.mcap"
    with pytest.raises(ZeroDivisionError):
        with RecordingWriter(path) as w:
            w.write_image("/cam1/image_raw", 1, np.zeros((2, 2), np.uint8))
            1 / 0
    assert list(tmp_path.iterdir()) == []
    path.write_bytes(b"old")
    with pytest.raises(RecordingError, match="compression"):
        RecordingWriter(path, compression="gzip")
    with pytest.raises(RecordingError, match=r"shape \(height, width\).*got shape \(2, 2, 3\)"):
        with RecordingWriter(path) as w:
            w.write_image("/cam1/image_raw", 1, np.zeros((2, 2, 3), np.uint8))
    assert path.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap"]


def test_writer_errors_name_the_file_and_topic(tmp_path):
    path = tmp_path / "out.mcap"
    w = RecordingWriter(path)
    w.write_image("/cam1/image_raw", 1, np.zeros((2, 2), np.uint8))
    with pytest.raises(RecordingError, match=r"out\.mcap: topic '/cam1/image_raw' was opened with schema "
                                             r"'sensor_msgs/msg/Image', got a message of 'sensor_msgs/msg/JointState'"):
        w.write_joint_state("/cam1/image_raw", 2, ["a"], [0.0])
    w.close()
    w.close()                                   # closing twice does nothing
    for late in (lambda: w.write_message("/x", "std_msgs/msg/String", b"", 3), lambda: w.attach("a", b""),
                 lambda: w.add_metadata("m", {})):
        with pytest.raises(RecordingError, match=r"out\.mcap: the writer is closed"):
            late()
    rec = Recording(path)
    assert [f.stamp_ns for f in rec.frames()] == [1]


def test_writer_keeps_definitions_sequences_and_metadata_as_text(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "out.mcap"
    with RecordingWriter(path, compression="lz4", chunk_size=100) as w:
        for i in range(3):
            w.write_joint_state("/stage/joint_states", 10 + i, ["a"], [float(i)], log_time_ns=20 + i)
        w.write_message("/chatter", "std_msgs/msg/String", b"\x00\x01\x00\x00", 5)
        w.add_metadata("session", {"kind": "capture", "n": 3})
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = [(s.name, s.data, c.topic, m.sequence, m.log_time, m.publish_time)
                    for s, c, m in reader.iter_messages(log_time_order=False)]
        (metadata,) = reader.iter_metadata()
    assert [m[3:] for m in messages] == [(0, 20, 20), (1, 21, 21), (2, 22, 22), (0, 5, 5)]
    assert messages[0][:2] == (JOINT_STATE_SCHEMA, JOINT_STATE_DEFINITION.encode()) and messages[3][1] == b""
    assert metadata.metadata == {"kind": "capture", "n": "3"}
