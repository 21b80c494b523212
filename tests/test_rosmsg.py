"""Tests of mocaptools.rosmsg: the message definitions, CDR encoding and decoding, and the
decoders' errors on messages too short or malformed for what they declare."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from mocaptools.errors import RecordingError
from mocaptools.rosmsg import (
    DEFINITIONS,
    HEADER_MSG,
    IMAGE_DEFINITION,
    IMAGE_MSG,
    IMAGE_SCHEMA,
    JOINT_STATE_DEFINITION,
    JOINT_STATE_MSG,
    JOINT_STATE_SCHEMA,
    MSG_SEPARATOR,
    TIME_MSG,
    CdrWriter,
    decode_image,
    decode_joint_state,
    decode_stamp,
    encode_image,
    encode_joint_state,
)

WHERE = "s.mcap: topic '/cam1/image_raw'"


def test_definitions_are_ros2_bag_records():
    tail = MSG_SEPARATOR + "MSG: std_msgs/Header\n" + HEADER_MSG + MSG_SEPARATOR + "MSG: builtin_interfaces/Time\n"
    assert IMAGE_DEFINITION == IMAGE_MSG + tail + TIME_MSG
    assert JOINT_STATE_DEFINITION == JOINT_STATE_MSG + tail + TIME_MSG
    assert DEFINITIONS == {IMAGE_SCHEMA: IMAGE_DEFINITION, JOINT_STATE_SCHEMA: JOINT_STATE_DEFINITION}
    assert "uint32 nanosec" in TIME_MSG and "builtin_interfaces/Time stamp" in HEADER_MSG


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("step", [None, 9])
def test_image_round_trip(big_endian, step):
    image = np.arange(42, dtype=np.uint8).reshape(6, 7)
    data = b"pad" + encode_image(-1_500_000_000, image, step=step, frame_id="cam1", big_endian=big_endian)
    assert data[3:5] == (b"\x00\x00" if big_endian else b"\x00\x01")
    stamp, got = decode_image(data, 3, len(data), WHERE)
    assert stamp == -1_500_000_000 == decode_stamp(data, 3, len(data), WHERE)
    np.testing.assert_array_equal(got, image)
    assert got.shape == (6, 7) and not got.flags.writeable


@pytest.mark.parametrize("big_endian", [False, True])
def test_joint_state_round_trip(big_endian):
    data = encode_joint_state(123_456_789_012, ["pan", "tilt_joint"], [0.5, -1.25], [1.0, 2.0],
                              frame_id="stage", big_endian=big_endian)
    stamp, names, position = decode_joint_state(data, 0, len(data), WHERE)
    assert (stamp, names, position) == (123_456_789_012, ["pan", "tilt_joint"], (0.5, -1.25))
    again = decode_joint_state(data, 0, len(data), WHERE)
    assert again[1] is names                       # the same names, decoded once
    empty = encode_joint_state(7, [], [])
    assert decode_joint_state(empty, 0, len(empty), WHERE) == (7, [], ())


def test_cdr_writer_aligns_after_the_header():
    out = CdrWriter()
    out.pack("B", 1, alignment=1)
    out.float64_sequence([2.5])
    assert bytes(out.buf) == b"\x00\x01\x00\x00" + b"\x01\x00\x00\x00" + b"\x01\x00\x00\x00" + struct.pack("<d", 2.5)
    out = CdrWriter(big_endian=True)
    out.string("ab")
    assert bytes(out.buf) == b"\x00\x00\x00\x00" + b"\x00\x00\x00\x03ab\x00"
    with pytest.raises(RecordingError, match=r"Expected a stamp within the int32 seconds range of ROS time, "
                                             r"got 2147483648000000000 ns"):
        CdrWriter().header(2**31 * 10**9, "")


@pytest.mark.parametrize("data, match", [
    (b"\x00\x01", r"expected a CDR message of at least 4 bytes, got 2"),
    (b"\x01\x01\x00\x00" + bytes(20), r"expected CDR encapsulation 0x0000 or 0x0001 .*got 0x0101"),
    (b"\x00\x01\x00\x00\x01\x00", r"message ends inside the header stamp"),
    (encode_image(1, np.zeros((2, 3), np.uint8))[:12], r"message ends inside header\.frame_id"),
    (encode_image(1, np.zeros((2, 3), np.uint8))[:16], r"header\.frame_id of 1 bytes runs past the end of the "
                                                      r"message \(0 left\)"),
    (encode_image(1, np.zeros((2, 3), np.uint8))[:-1], r"image data of 6 bytes runs past the end of the message"),
    (encode_image(1, np.zeros((2, 3), np.uint8), encoding="bgr8"), r"expected image encoding 'mono8' or '8UC1', "
                                                                     r"got 'bgr8'"),
    (encode_image(1, np.zeros((2, 3), np.uint8), frame_id=b"\xff\xfe"), r"header\.frame_id is not UTF-8"),
])
def test_image_decoding_errors(data, match):
    with pytest.raises(RecordingError, match=rf"^s\.mcap: topic '/cam1/image_raw': {match}"):
        decode_image(data, 0, len(data), WHERE)


@pytest.mark.parametrize("data, match", [
    (encode_joint_state(1, ["a", "b"], [1.0]), r"expected as many positions as joint names \(2\), got 1"),
    (encode_joint_state(1, ["a"], [1.0])[:-12], r"1 joint positions run past the end of the message"),
    (encode_joint_state(1, [b"\xc3"], [1.0]), r"a joint name is not UTF-8"),
    (encode_joint_state(1, ["a"], [1.0])[:20], r"message ends before the joint names"),
    (b"\x00\x01\x00\x00" + bytes(8) + struct.pack("<I", 1) + bytes(4) + struct.pack("<I", 10**6),
     r"1000000 joint names cannot fit in the 0 bytes left of the message"),
])
def test_joint_state_decoding_errors(data, match):
    with pytest.raises(RecordingError, match=rf"^s\.mcap: topic '/cam1/image_raw': {match}"):
        decode_joint_state(data, 0, len(data), WHERE)
