"""Tests of mocaptools.recording: write -> read round trips, independent writers,
damaged files, bad content, and the time steps with interpolated stage angles."""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocaptools.errors import RecordingError
from mocaptools.recording import (
    IMAGE_DEFINITION,
    IMAGE_SCHEMA,
    JOINT_STATE_SCHEMA,
    Recording,
    RecordingWriter,
    Truncation,
    encode_image,
    encode_joint_state,
)

PERIOD_NS = 3_816_794  # 262 fps
JOINTS = [f"cam{c}_{axis}" for c in (1, 2, 3) for axis in ("pan", "tilt")]


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@dataclass
class Cam:
    """Stands for a rig camera: the attributes steps() reads."""

    id: str
    image_topic: str = ""
    pan_joint: str = ""
    tilt_joint: str = ""
    joint_scale: tuple = (1.0, 1.0)
    joint_time_offset_ns: int = 0

    def __post_init__(self):
        self.image_topic = self.image_topic or f"/{self.id}/image_raw"
        self.pan_joint = self.pan_joint or f"{self.id}_pan"
        self.tilt_joint = self.tilt_joint or f"{self.id}_tilt"


def angle(name: str, t_ns) -> np.ndarray:
    """A linear ramp per joint: exact under linear interpolation."""
    k = JOINTS.index(name) if name in JOINTS else 7
    return 0.1 * (k + 1) + (0.5 - 0.07 * k) * (np.asarray(t_ns, dtype=np.float64) * 1e-9)


def write_session(path, rng, n_frames=12, cameras=3, shape=(6, 8), **options):
    """A small session; returns what was written, in file order per kind."""
    frames, states, commands = [], {}, {}
    events = []
    for i in range(n_frames):
        for c in range(1, cameras + 1):
            stamp = 1_000_000_000 + i * PERIOD_NS + (c - 2) * 20_000
            events.append((stamp + 1_000, 0, c, stamp))
    for j in range(int(n_frames * PERIOD_NS / 1e6) + 3):
        stamp = 1_000_000_000 - 1_000_000 + j * 1_000_000
        events.append((stamp + 500, 1, 0, stamp))
        if j % 10 == 0:
            events.append((stamp + 700, 2, 0, stamp))
    events.sort()
    with RecordingWriter(path, **options) as writer:
        writer.attach("rig.json", b'{"format": "mocaptools-rig"}', "application/json")
        writer.attach("control_points.csv", b"id,x,y,z\np1,0,0,0\n", "text/csv")
        writer.add_metadata("session", {"kind": "calibration", "operator": "x"})
        for log_time, kind, c, stamp in events:
            if kind == 0:
                image = rng.integers(0, 256, shape, dtype=np.uint8)
                step = shape[1] + 3 if c == 2 else None
                writer.write_image(f"/cam{c}/image_raw", stamp, image, step=step, log_time_ns=log_time,
                                   frame_id=f"cam{c}")
                frames.append((f"cam{c}", f"/cam{c}/image_raw", stamp, image))
            elif kind == 1:
                names = JOINTS[: 2 * cameras]
                writer.write_joint_state("/stage/joint_states", stamp, names,
                                         [angle(n, stamp) for n in names], log_time_ns=log_time)
                for n in names:
                    states.setdefault(n, []).append((stamp, float(angle(n, stamp))))
            else:
                writer.write_joint_state("/stage/joint_commands", stamp, ["cam1_pan"], [0.25],
                                         velocity=[1.0], effort=[0.0], log_time_ns=log_time)
                commands.setdefault("cam1_pan", []).append((stamp, 0.25))
    return frames, states, commands


def assert_frames(got, expected):
    assert len(got) == len(expected)
    for frame, (cam, topic, stamp, image) in zip(got, expected):
        assert (frame.camera, frame.topic, frame.stamp_ns) == (cam, topic, stamp)
        assert frame.image.dtype == np.uint8
        np.testing.assert_array_equal(frame.image, image)
        assert math.isnan(frame.pan_rad) and math.isnan(frame.tilt_rad)


def assert_joints(got, expected):
    assert sorted(got) == sorted(expected)
    for name, samples in expected.items():
        t, p = zip(*samples)
        assert got[name].t_ns.dtype == np.int64 and got[name].position.dtype == np.float64
        np.testing.assert_array_equal(got[name].t_ns, t)
        np.testing.assert_array_equal(got[name].position, p)


def cut(src: Path, dst: Path, n: int) -> Path:
    dst.write_bytes(src.read_bytes()[:n])
    return dst


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"compression": "lz4"},
        {"compression": "none"},
        {"use_chunking": False},
        {"index": False},
        {"compression": "lz4", "index": False, "chunk_size": 300},
    ],
    ids=["zstd", "lz4", "none", "no-chunks", "no-index", "lz4-small-chunks-no-index"],
)
def test_round_trip(tmp_path, rng, options):
    path = tmp_path / "s.mcap"
    frames, states, commands = write_session(path, rng, **options)
    rec = Recording(path)
    assert rec.path == path
    assert rec.cameras == {"cam1": "/cam1/image_raw", "cam2": "/cam2/image_raw", "cam3": "/cam3/image_raw"}
    assert rec.attachments == {
        "rig.json": b'{"format": "mocaptools-rig"}',
        "control_points.csv": b"id,x,y,z\np1,0,0,0\n",
    }
    assert rec.metadata == {"session": {"kind": "calibration", "operator": "x"}}
    assert_frames(list(rec.frames()), frames)
    assert_joints(rec.joint_states(), states)
    assert_joints(rec.joint_commands(), commands)
    assert rec.joint_states()["cam1_pan"].topic == "/stage/joint_states"
    assert rec.truncation is None


def test_frames_select_cameras_and_window(tmp_path, rng):
    path = tmp_path / "s.mcap"
    frames, states, _ = write_session(path, rng)
    rec = Recording(path)
    start, end = frames[6][2], frames[20][2]
    want = [f for f in frames if f[0] in ("cam1", "cam3") and start <= f[2] <= end]
    assert_frames(list(rec.frames(["cam3", "cam1"], start_ns=start, end_ns=end)), want)
    assert_frames(list(rec.frames("cam2")), [f for f in frames if f[0] == "cam2"])
    got = rec.joint_states(start_ns=start, end_ns=end)
    assert_joints(got, {n: [s for s in v if start <= s[0] <= end] for n, v in states.items()})


def test_window_uses_header_stamp_not_log_time(tmp_path):
    path = tmp_path / "s.mcap"
    image = np.full((2, 3), 7, np.uint8)
    with RecordingWriter(path) as w:
        for i in range(5):
            w.write_image("/cam1/image_raw", i * 100, image, log_time_ns=10_000 - i)
            w.write_joint_state("/joint_states", i * 100, ["a"], [float(i)], log_time_ns=10_000 + i)
    rec = Recording(path)
    assert [f.stamp_ns for f in rec.frames(start_ns=100, end_ns=300)] == [100, 200, 300]
    assert rec.joint_states(start_ns=150)["a"].t_ns.tolist() == [200, 300, 400]


def test_image_is_cropped_view_and_8uc1(tmp_path):
    path = tmp_path / "s.mcap"
    image = np.arange(12, dtype=np.uint8).reshape(3, 4)
    with RecordingWriter(path) as w:
        w.write_image("/cam1/image_raw", 5, image, step=7, encoding="8UC1")
    (frame,) = Recording(path).frames()
    np.testing.assert_array_equal(frame.image, image)
    assert frame.image.shape == (3, 4) and not frame.image.flags.writeable


def test_mcap_ros2_decodes_our_files(tmp_path, rng):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = tmp_path / "s.mcap"
    frames, states, _ = write_session(path, rng)
    images, joints = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, _message, msg in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            if schema.name == IMAGE_SCHEMA:
                assert schema.data.decode() == IMAGE_DEFINITION
                assert "MSG: std_msgs/Header" in schema.data.decode()
                pixels = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)
                images.append((channel.topic, msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                               msg.encoding, msg.header.frame_id, pixels[:, : msg.width]))
            elif channel.topic == "/stage/joint_states":
                joints.append((msg.name, list(msg.position)))
    assert len(images) == len(frames)
    for (topic, stamp, encoding, frame_id, pixels), (cam, topic2, stamp2, image) in zip(
        sorted(images, key=lambda x: (x[1], x[0])), sorted(frames, key=lambda x: (x[2], x[1]))
    ):
        assert (topic, stamp, encoding, frame_id) == (topic2, stamp2, "mono8", cam)
        np.testing.assert_array_equal(pixels, image)
    assert joints[0][0] == JOINTS and len(joints) == len(states["cam1_pan"])


def test_big_endian_cdr(tmp_path):
    path = tmp_path / "s.mcap"
    image = np.arange(20, dtype=np.uint8).reshape(4, 5)
    with RecordingWriter(path) as w:
        w.write_message("/cam1/image_raw", IMAGE_SCHEMA,
                        encode_image(123_456_789_012, image, step=6, frame_id="f", big_endian=True), 1)
        w.write_message("/joint_states", JOINT_STATE_SCHEMA,
                        encode_joint_state(42, ["a", "bb"], [1.5, -2.25], big_endian=True), 2)
    rec = Recording(path)
    (frame,) = rec.frames()
    assert frame.stamp_ns == 123_456_789_012
    np.testing.assert_array_equal(frame.image, image)
    joints = rec.joint_states()
    assert joints["a"].position.tolist() == [1.5] and joints["bb"].position.tolist() == [-2.25]
    assert joints["bb"].t_ns.tolist() == [42]


@pytest.mark.parametrize("version", [8, 9])
def test_rosbags_written_folder(tmp_path, rng, version):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    Image = store.types["sensor_msgs/msg/Image"]
    JointState = store.types["sensor_msgs/msg/JointState"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]

    def header(stamp):
        return Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="x")

    folder = tmp_path / "bag"
    frames, states = [], {}
    with Writer(folder, version=version, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {c: writer.add_connection(f"/cam{c}/image_raw", Image.__msgtype__, typestore=store)
                 for c in (1, 2)}
        jconn = writer.add_connection("/joint_states", JointState.__msgtype__, typestore=store)
        other = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        for i in range(40):
            stamp = 2_000_000_000 + i * PERIOD_NS
            for c in (1, 2):
                image = rng.integers(0, 256, (5, 7), dtype=np.uint8)
                step = 8 if c == 2 else 7
                data = np.zeros((5, step), np.uint8)
                data[:, :7] = image
                msg = Image(header=header(stamp + c), height=5, width=7, encoding="mono8",
                            is_bigendian=0, step=step, data=data.reshape(-1))
                writer.write(conns[c], stamp + 10, store.serialize_cdr(msg, Image.__msgtype__))
                frames.append((f"cam{c}", f"/cam{c}/image_raw", stamp + c, image))
            names = ["cam1_pan", "cam1_tilt", "cam2_pan", "cam2_tilt"]
            position = np.array([angle(n, stamp) for n in names])
            msg = JointState(header=header(stamp), name=names, position=position,
                             velocity=np.array([], np.float64), effort=np.array([], np.float64))
            writer.write(jconn, stamp + 5, store.serialize_cdr(msg, JointState.__msgtype__,
                                                               little_endian=bool(i % 2)))
            for n, p in zip(names, position):
                states.setdefault(n, []).append((stamp, float(p)))
            String = store.types["std_msgs/msg/String"]
            writer.write(other, stamp + 6, store.serialize_cdr(String(data="hi"), "std_msgs/msg/String"))
    rec = Recording(folder)
    assert rec.path.parent == folder and rec.path.suffix == ".mcap"
    assert rec.cameras == {"cam1": "/cam1/image_raw", "cam2": "/cam2/image_raw"}
    assert rec.attachments == {}
    assert_frames(list(rec.frames()), frames)
    assert_joints(rec.joint_states(), states)
    steps = list(rec.steps([Cam("cam1"), Cam("cam2")]))
    assert len(steps) == 40 and all(len(s.frames) == 2 for s in steps)
    f = steps[7].frames["cam2"]
    assert f.pan_rad == pytest.approx(float(angle("cam2_pan", f.stamp_ns)), rel=1e-12)


# ----------------------------------------------------------------------------- bad files


def test_not_mcap(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello world, not mcap at all")
    with pytest.raises(RecordingError, match=r"bad\.mcap.*expected an MCAP"):
        Recording(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match=r"empty\.mcap.*empty file"):
        Recording(empty)
    with pytest.raises(RecordingError, match=r"missing\.mcap.*no such"):
        Recording(tmp_path / "missing.mcap")
    folder = tmp_path / "folder"
    folder.mkdir()
    with pytest.raises(RecordingError, match=r"folder.*without metadata\.yaml"):
        Recording(folder)


def test_rosbag2_folder_needs_one_mcap(tmp_path, rng):
    folder = tmp_path / "bag"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    with pytest.raises(RecordingError, match=r"bag.*exactly one \.mcap.*got 0"):
        Recording(folder)
    write_session(folder / "bag_0.mcap", rng, n_frames=2)
    frames = list(Recording(folder).frames())
    assert len(frames) == 6
    write_session(folder / "bag_1.mcap", rng, n_frames=2)
    with pytest.raises(RecordingError, match=r"got 2 \(bag_0\.mcap, bag_1\.mcap\)"):
        Recording(folder)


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


def bad_image_file(tmp_path, **kwargs):
    path = tmp_path / "bad.mcap"
    with RecordingWriter(path) as w:
        w.write_image("/cam1/image_raw", 1, np.zeros((4, 5), np.uint8))
        w.write_message("/cam1/image_raw", IMAGE_SCHEMA, encode_image(2, **kwargs), 2)
    return Recording(path)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(image=np.zeros((4, 5), np.uint8), encoding="rgb8"),
         r"bad\.mcap: topic '/cam1/image_raw': expected image encoding 'mono8' or '8UC1', got 'rgb8'"),
        (dict(image=np.zeros((4, 5), np.uint8), step=4, data=bytes(16)),
         r"topic '/cam1/image_raw': expected step >= width \(5\), got step 4"),
        (dict(image=np.zeros((4, 5), np.uint8), data=bytes(19)),
         r"topic '/cam1/image_raw': expected 20 bytes of image data \(step 5 x height 4\), got 19"),
        (dict(height=0, width=5, data=b""), r"expected a positive image width and height, got 5 x 0"),
        (dict(height=3, width=0, data=b""), r"expected a positive image width and height, got 0 x 3"),
    ],
)
def test_bad_images(tmp_path, kwargs, match):
    rec = bad_image_file(tmp_path, **kwargs)
    with pytest.raises(RecordingError, match=match):
        list(rec.frames())


def test_bad_cdr(tmp_path):
    path = tmp_path / "bad.mcap"
    with RecordingWriter(path) as w:
        w.write_message("/cam1/image_raw", IMAGE_SCHEMA, b"\x00\x07\x00\x00" + bytes(40), 1)
        w.write_message("/cam2/image_raw", IMAGE_SCHEMA, encode_image(1, np.zeros((4, 5), np.uint8))[:30], 1)
        w.write_message("/joint_states", JOINT_STATE_SCHEMA, encode_joint_state(1, ["a"], [1.0])[:-12], 1)
    rec = Recording(path)
    with pytest.raises(RecordingError, match=r"topic '/cam1/image_raw': expected CDR encapsulation.*got 0x0007"):
        list(rec.frames("cam1"))
    with pytest.raises(RecordingError, match=r"topic '/cam2/image_raw'.*(past the end|ends)"):
        list(rec.frames("cam2"))
    with pytest.raises(RecordingError, match=r"topic '/joint_states'.*past the end"):
        rec.joint_states()


def test_wrong_schema_and_encoding(tmp_path):
    path = tmp_path / "bad.mcap"
    with RecordingWriter(path) as w:
        w.write_message("/cam1/image_raw", "sensor_msgs/msg/CompressedImage", b"\x00\x01\x00\x00", 1)
        w.write_message("/arm/joint_states", JOINT_STATE_SCHEMA, b"{}", 1, message_encoding="json")
    rec = Recording(path)
    with pytest.raises(RecordingError, match=r"topic '/cam1/image_raw': expected schema "
                                             r"'sensor_msgs/msg/Image', got 'sensor_msgs/msg/CompressedImage'"):
        list(rec.frames())
    with pytest.raises(RecordingError, match=r"topic '/arm/joint_states': expected message encoding 'cdr', got 'json'"):
        rec.joint_states()


def joint_file(tmp_path, messages, topic="/stage/joint_states"):
    path = tmp_path / "j.mcap"
    with RecordingWriter(path) as w:
        for stamp, names, position in messages:
            w.write_message(topic, JOINT_STATE_SCHEMA, encode_joint_state(stamp, names, position), stamp)
    return Recording(path)


def test_bad_joint_states(tmp_path):
    rec = joint_file(tmp_path, [(1, ["a", "b"], [1.0])])
    with pytest.raises(RecordingError, match=r"j\.mcap: topic '/stage/joint_states': expected as many "
                                             r"positions as joint names \(2\), got 1"):
        rec.joint_states()
    for bad in (math.nan, math.inf, -math.inf):
        rec = joint_file(tmp_path, [(1, ["a", "cam1_pan"], [1.0, bad])])
        with pytest.raises(RecordingError, match=r"topic '/stage/joint_states': joint 'cam1_pan': expected a finite"):
            rec.joint_states()
    rec = joint_file(tmp_path, [(1, ["a"], [1.0]), (2, ["a"], [1.0]), (1, ["a"], [1.0])])
    with pytest.raises(RecordingError, match=r"joint 'a': stamps go backwards: 2 ns, then 1 ns"):
        rec.joint_states()
    rec = joint_file(tmp_path, [(1, ["a"], [1.0]), (1, ["a"], [2.0])], topic="/joint_commands")
    assert rec.joint_commands()["a"].position.tolist() == [2.0]  # equal stamps keep the last
    # a joint may go back in time relative to another joint of the same topic
    rec = joint_file(tmp_path, [(5, ["a"], [1.0]), (3, ["b"], [2.0]), (6, ["a", "b"], [3.0, 4.0])])
    got = rec.joint_states()
    assert got["a"].t_ns.tolist() == [5, 6] and got["b"].t_ns.tolist() == [3, 6]


def test_joint_on_two_topics(tmp_path):
    path = tmp_path / "two.mcap"
    with RecordingWriter(path) as w:
        w.write_joint_state("/a/joint_states", 1, ["cam1_pan"], [0.0])
        w.write_joint_state("/b/joint_states", 2, ["cam1_pan"], [0.0])
    with pytest.raises(RecordingError, match=r"joint 'cam1_pan' appears on two topics, '/a/joint_states' and "
                                             r"'/b/joint_states'"):
        Recording(path).joint_states()


def test_joint_names_decoded_per_message(tmp_path):
    """Names are decoded once and reused while the next message repeats them byte
    for byte: messages naming other joints, as many or of other lengths, read right."""
    path = tmp_path / "names.mcap"
    sets = [["p1", "t1"], ["p2", "t2"], ["p1", "t1"], ["pan_3", "tilt_3"], ["p2", "t2"], ["p4"]]
    with RecordingWriter(path) as w:
        for i, names in enumerate(sets * 3):
            w.write_joint_state("/stage/joint_states", 1000 + i, names, [float(i)] * len(names))
    series = Recording(path).joint_states()
    assert sorted(series) == ["p1", "p2", "p4", "pan_3", "t1", "t2", "tilt_3"]
    for names in sets:
        stamps = [1000 + i for i, other in enumerate(sets * 3) if other == names]
        for name in names:
            assert series[name].t_ns.tolist() == stamps
            assert series[name].position.tolist() == [float(t - 1000) for t in stamps]


def test_image_stamps_backwards(tmp_path):
    path = tmp_path / "b.mcap"
    with RecordingWriter(path) as w:
        for stamp in (100, 200, 200, 150):
            w.write_image("/cam1/image_raw", stamp, np.zeros((2, 2), np.uint8))
    with pytest.raises(RecordingError, match=r"b\.mcap: topic '/cam1/image_raw': stamps go backwards: "
                                             r"200 ns, then 150 ns"):
        list(Recording(path).frames())


def test_unknown_camera(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_session(path, rng, n_frames=2)
    with pytest.raises(RecordingError, match=r"camera 'cam9' has no image topic"):
        list(Recording(path).frames(["cam1", "cam9"]))
    with pytest.raises(RecordingError, match=r"camera 'cam9' has no image topic"):
        list(Recording(path).steps([Cam("cam1"), Cam("cam9")]))
    path = tmp_path / "noindex.mcap"
    write_session(path, rng, n_frames=2, index=False)
    with pytest.raises(RecordingError, match=r"camera 'cam9' has no image topic"):
        list(Recording(path).frames(["cam9"]))
    with pytest.raises(RecordingError, match=r"camera 'cam9' has no image topic"):
        list(Recording(path).steps([Cam("cam9")]))


def test_unknown_content_is_ignored(tmp_path, rng):
    path = tmp_path / "s.mcap"
    with RecordingWriter(path) as w:
        w.write_message("/chatter", "std_msgs/msg/String", b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00", 1)
        w.write_message("/weird", "", b"anything", 2, message_encoding="json")
        w.add_metadata("other", {"z": "1"})
        w.add_metadata("session", {"kind": "capture", "extra": "y"})
        w.write_image("/cam1/image_raw", 3, np.ones((2, 2), np.uint8))
        w.write_joint_state("/joint_states", 3, ["cam1_pan", "unrelated"], [0.0, 9.0])
    rec = Recording(path)
    assert rec.cameras == {"cam1": "/cam1/image_raw"}
    assert rec.metadata["session"]["kind"] == "capture"
    assert [f.stamp_ns for f in rec.frames()] == [3]
    assert sorted(rec.joint_states()) == ["cam1_pan", "unrelated"]
    data = bytearray(path.read_bytes())
    # an unknown record opcode (0x80) at the start of the data section is skipped
    record = struct.pack("<BQ", 0x80, 3) + b"abc"
    header_len = 9 + struct.unpack_from("<Q", data, 9)[0]
    patched = tmp_path / "patched.mcap"
    patched.write_bytes(bytes(data[: 8 + header_len]) + record + bytes(data[8 + header_len:]))
    rec = Recording(patched)  # offsets in the summary are now wrong: must not matter for messages
    assert [f.stamp_ns for f in rec.frames()] == [3]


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
    return sum(1 for _ in Recording(path)._messages(lambda channel: True))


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
        with caplog.at_level(logging.WARNING, logger="mocaptools.recording"):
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


# ----------------------------------------------------------------------------- steps


def write_rig_session(path, rng, *, seconds=0.3, cameras=("cam1", "cam2", "cam3"), joint_rate=1000,
                      jitter_ns=40_000, drop=(), joint_names=None, joint_span=None, shape=(4, 4),
                      frame_lag_ns=3_000_000, **options):
    """Frames at 262 fps with per-camera stamp jitter, joints as linear ramps."""
    n = int(seconds * 1e9 / PERIOD_NS)
    names = joint_names if joint_names is not None else [f"{c}_{a}" for c in cameras for a in ("pan", "tilt")]
    events, truth = [], {}
    t0 = 10_000_000_000
    image = np.zeros(shape, np.uint8)
    for i in range(n):
        for c in cameras:
            if (i, c) in drop:
                continue
            stamp = t0 + i * PERIOD_NS + int(rng.integers(-jitter_ns, jitter_ns + 1))
            events.append((stamp + frame_lag_ns, 0, c, stamp))
            truth[(i, c)] = stamp
    lo, hi = joint_span or (t0 - 10_000_000, t0 + int(seconds * 1e9) + 10_000_000)
    step = int(1e9 / joint_rate)
    for stamp in range(lo, hi, step):
        events.append((stamp + 200_000, 1, None, stamp))
    events.sort()
    with RecordingWriter(path, **options) as w:
        for log_time, kind, c, stamp in events:
            if kind == 0:
                w.write_image(f"/{c}/image_raw", stamp, image, log_time_ns=log_time)
            else:
                w.write_joint_state("/stage/joint_states", stamp, names,
                                    [angle(nm, stamp) for nm in names], log_time_ns=log_time)
    return truth


def test_steps_group_jittered_frames(tmp_path, rng):
    path = tmp_path / "s.mcap"
    drop = {(5, "cam2"), (9, "cam1"), (9, "cam3"), (20, "cam1")}
    truth = write_rig_session(path, rng, drop=drop)
    cams = [Cam("cam3"), Cam("cam1"), Cam("cam2")]
    steps = list(Recording(path).steps(cams))
    n = max(i for i, _ in truth) + 1
    assert [s.index for s in steps] == list(range(n))
    for i, step in enumerate(steps):
        want = {c: truth[(i, c)] for c in ("cam3", "cam1", "cam2") if (i, c) in truth}
        assert list(step.frames) == list(want)  # cameras in the order given
        assert {c: f.stamp_ns for c, f in step.frames.items()} == want
        stamps = sorted(want.values())
        assert step.stamp_ns == int(np.median(stamps)) or step.stamp_ns == (stamps[0] + stamps[-1]) // 2
        for c, f in step.frames.items():
            assert f.camera == c and f.topic == f"/{c}/image_raw"


def test_steps_interpolation_scale_and_offset(tmp_path, rng):
    path = tmp_path / "s.mcap"
    truth = write_rig_session(path, rng, cameras=("cam1", "cam2"), joint_rate=777)
    cams = [Cam("cam1"), Cam("cam2", joint_scale=(2.0, -0.5), joint_time_offset_ns=1_234_567)]
    steps = list(Recording(path).steps(cams))
    assert len(steps) == max(i for i, _ in truth) + 1
    for step in steps:
        f1, f2 = step.frames["cam1"], step.frames["cam2"]
        assert f1.pan_rad == pytest.approx(float(angle("cam1_pan", f1.stamp_ns)), rel=1e-12, abs=1e-12)
        assert f1.tilt_rad == pytest.approx(float(angle("cam1_tilt", f1.stamp_ns)), rel=1e-12, abs=1e-12)
        q = f2.stamp_ns + 1_234_567
        assert f2.pan_rad == pytest.approx(2.0 * float(angle("cam2_pan", q)), rel=1e-12, abs=1e-12)
        assert f2.tilt_rad == pytest.approx(-0.5 * float(angle("cam2_tilt", q)), rel=1e-12, abs=1e-12)


@dataclass
class HarmonicCam(Cam):
    """A camera object with an encoder model beyond the gains."""

    joint_harmonics: dict = None


PAN_TERMS = [(1, 2.5e-3, -1.5e-3), (3, -4e-4, 6e-4)]
TILT_TERMS = [(2, 1e-3, 2e-3)]


def test_steps_map_readings_through_gains_and_harmonics(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, cameras=("cam1", "cam2"), joint_rate=777)
    cams = [HarmonicCam("cam1", joint_harmonics={"pan": [], "tilt": []}),        # empty: none
            HarmonicCam("cam2", joint_scale=(2.0, -0.5), joint_time_offset_ns=1_234_567,
                        joint_harmonics={"pan": PAN_TERMS, "tilt": TILT_TERMS})]
    steps = list(Recording(path).steps(cams))
    assert len(steps) > 10
    for step in steps:
        f1, f2 = step.frames["cam1"], step.frames["cam2"]
        assert f1.pan_rad == pytest.approx(float(angle("cam1_pan", f1.stamp_ns)), rel=1e-12, abs=1e-12)
        q = f2.stamp_ns + 1_234_567
        pan, tilt = float(angle("cam2_pan", q)), float(angle("cam2_tilt", q))
        want_pan = 2.0 * pan + sum(c * math.cos(k * pan) + s * math.sin(k * pan) for k, c, s in PAN_TERMS)
        want_tilt = -0.5 * tilt + sum(c * math.cos(k * tilt) + s * math.sin(k * tilt) for k, c, s in TILT_TERMS)
        assert f2.pan_rad == pytest.approx(want_pan, rel=1e-12, abs=1e-12)
        assert f2.tilt_rad == pytest.approx(want_tilt, rel=1e-12, abs=1e-12)
        assert abs(f2.pan_rad - 2.0 * pan) > 1e-6 or abs(f2.tilt_rad + 0.5 * tilt) > 1e-6   # the terms count


def test_steps_angles_are_the_rig_cameras_joint_angles(tmp_path, rng):
    from mocaptools.rig import Rig

    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, cameras=("cam1",), joint_rate=777)
    entry = {"id": "cam1", "width": 8, "height": 6,
             "intrinsics": {"fx": 10.0, "fy": 10.0, "cx": 3.5, "cy": 2.5, "dist": [0.0] * 12},
             "R_world_cam_home": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t_world_cam_home": [0.0, 0.0, 2.8],
             "pan_axis": {"direction": [0, 0, 1], "point": [0.0, 0.0, 2.9]},
             "tilt_axis": {"direction": [1, 0, 0], "point": [0.0, 0.0, 2.85]},
             "joint_scale": [1.004, 0.996], "joint_time_offset_ns": -250_000,
             "joint_harmonics": {"pan": [[1, 2.5e-4, -1.25e-4], [2, 3e-5, 4e-5]], "tilt": [[1, -4e-4, 1e-4]]}}
    cam = Rig.from_dict({"format": "mocaptools-rig", "version": 1, "cameras": [entry]})["cam1"]
    frames = [step.frames["cam1"] for step in Recording(path).steps([cam])]
    assert len(frames) > 10
    q = np.array([f.stamp_ns for f in frames]) - 250_000
    pan, tilt = cam.joint_angles(angle("cam1_pan", q), angle("cam1_tilt", q))
    np.testing.assert_allclose([f.pan_rad for f in frames], pan, rtol=0, atol=1e-12)
    np.testing.assert_allclose([f.tilt_rad for f in frames], tilt, rtol=0, atol=1e-12)


def test_steps_reject_malformed_harmonics(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, cameras=("cam1",))
    with pytest.raises(RecordingError, match=r"camera 'cam1': expected joint_harmonics as .*'pan'"):
        list(Recording(path).steps([HarmonicCam("cam1", joint_harmonics={"pan": [(1, 0.1)]})]))
    with pytest.raises(RecordingError, match=r"camera 'cam1': expected joint_harmonics"):
        list(Recording(path).steps([HarmonicCam("cam1", joint_harmonics=[(1, 0.1, 0.0)])]))


def test_steps_custom_joint_names_and_tolerance(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, cameras=("cam1", "cam2"), joint_names=["p1", "t1", "p2", "t2"], jitter_ns=0)
    cams = [Cam("cam1", pan_joint="p1", tilt_joint="t1"), Cam("cam2", pan_joint="p2", tilt_joint="t2")]
    steps = list(Recording(path).steps(cams, tolerance_ns=1_000))
    assert all(len(s.frames) == 2 for s in steps)
    f = steps[3].frames["cam2"]
    assert f.pan_rad == pytest.approx(float(angle("p2", f.stamp_ns)))
    # equal stamps share a time step even with a 1 ns tolerance
    steps = list(Recording(path).steps(cams, tolerance_ns=1))
    assert all(len(s.frames) == 2 for s in steps)
    # stamps tens of us apart do not
    path = tmp_path / "jitter.mcap"
    truth = write_rig_session(path, rng, cameras=("cam1", "cam2"), jitter_ns=50_000)
    steps = list(Recording(path).steps([Cam("cam1"), Cam("cam2")], tolerance_ns=1))
    distinct = len(set(truth.values()))
    assert len(steps) == distinct and sorted(s.stamp_ns for s in steps) == [s.stamp_ns for s in steps]


def test_steps_negative_time_offset(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, seconds=1.0, cameras=("cam1",))
    steps = list(Recording(path).steps([Cam("cam1", joint_time_offset_ns=-400_000_000)]))
    first_joint = 10_000_000_000 - 10_000_000
    truth = [10_000_000_000 + i * PERIOD_NS for i in range(int(1e9 / PERIOD_NS))]
    # frames whose stamp - 0.4 s lies more than 5 ms before the first joint state are skipped
    assert len(steps) == sum(1 for t in truth if t - 400_000_000 >= first_joint - 5_000_000)
    for step in steps:
        f = step.frames["cam1"]
        q = max(f.stamp_ns - 400_000_000, first_joint)  # within 5 ms before: the first angle
        assert f.pan_rad == pytest.approx(float(angle("cam1_pan", q)), rel=1e-12)


def test_steps_window(tmp_path, rng):
    path = tmp_path / "s.mcap"
    truth = write_rig_session(path, rng, seconds=0.5)
    start, end = truth[(10, "cam1")] - 1_000_000, truth[(30, "cam1")] + 1_000_000
    steps = list(Recording(path).steps([Cam("cam1"), Cam("cam2")], start_ns=start, end_ns=end))
    assert [s.index for s in steps] == list(range(len(steps)))
    assert all(start <= f.stamp_ns <= end for s in steps for f in s.frames.values())
    assert len(steps) == 21


def test_steps_skip_frames_outside_joint_span(tmp_path, rng, caplog):
    path = tmp_path / "s.mcap"
    t0 = 10_000_000_000
    # joint states only cover frames 10..40 (plus 3 ms, inside the 5 ms margin)
    truth = write_rig_session(path, rng, seconds=0.2, cameras=("cam1",), jitter_ns=0,
                              joint_span=(t0 + 10 * PERIOD_NS + 3_000_000, t0 + 40 * PERIOD_NS - 3_000_000))
    with caplog.at_level(logging.WARNING, logger="mocaptools.recording"):
        steps = list(Recording(path).steps([Cam("cam1")]))
    kept = [s.frames["cam1"].stamp_ns for s in steps]
    assert kept == [truth[(i, "cam1")] for i in range(10, 41)]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    total = max(i for i, _ in truth) + 1
    assert len(warnings) == 1 and f"skipped {total - 31} frames" in warnings[0]
    first = steps[0].frames["cam1"]
    assert first.pan_rad == pytest.approx(float(angle("cam1_pan", t0 + 10 * PERIOD_NS + 3_000_000)))


def test_steps_missing_joint(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, seconds=3.0, cameras=("cam1", "cam2"),
                      joint_names=["cam1_pan", "cam1_tilt", "cam2_pan"], joint_rate=200)
    got = []
    with pytest.raises(RecordingError, match=r"s\.mcap: camera 'cam2': joint 'cam2_tilt'"):
        for step in Recording(path).steps([Cam("cam1"), Cam("cam2")]):
            got.append(step)
    # raised after about 2 s of stream time, not at the end of the 3 s recording
    assert 0 < len(got) < 0.85 * 3.0 * 262
    assert all(list(s.frames) == ["cam1"] for s in got)
    path2 = tmp_path / "short.mcap"
    write_rig_session(path2, rng, seconds=0.1, cameras=("cam1",), joint_names=["cam1_pan"])
    with pytest.raises(RecordingError, match=r"camera 'cam1': joint 'cam1_tilt' never appears"):
        list(Recording(path2).steps([Cam("cam1")]))


@pytest.mark.parametrize("index", [True, False])
def test_steps_buffers_stay_bounded(tmp_path, rng, index):
    stats = []
    for seconds in (2.0, 8.0):
        path = tmp_path / f"long-{seconds}.mcap"
        write_rig_session(path, rng, seconds=seconds, cameras=("cam1", "cam2"), shape=(2, 2),
                          chunk_size=50_000, index=index)
        rec = Recording(path)
        n = sum(1 for _ in rec.steps([Cam("cam1"), Cam("cam2")]))
        assert n == int(seconds * 1e9 / PERIOD_NS)
        stats.append(dict(rec._steps_stats))
    short, long = stats
    assert long["max_frames_held"] <= 12 and long["max_groups"] <= 6
    # joint samples are kept for about 0.26 s of stream time: 4 joints at 1 kHz
    assert long["max_joint_samples"] <= 4 * 300
    assert long["max_joint_samples"] <= short["max_joint_samples"] + 8
    assert long["max_frames_held"] <= short["max_frames_held"] + 2


# ----------------------------------------------------------------------------- windows by stamp

T0_NS = 50_000_000_000
LOG0_NS = 1_700_000_000_000_000_000     # the log clock's epoch: another clock than the stamps'
WINDOW_CAMS = ("cam1", "cam2", "cam3")


def _shuffled_in_blocks(times, rng, block=16):
    out = np.array(times)
    for i in range(0, len(out), block):
        out[i : i + block] = rng.permutation(out[i : i + block])
    return out


LOG_CLOCKS = {
    "slower": lambda t, rng: LOG0_NS + ((t - T0_NS) * 0.9).astype(np.int64),
    "faster": lambda t, rng: LOG0_NS + ((t - T0_NS) * 1.1).astype(np.int64),
    "shuffled-in-chunks": lambda t, rng: LOG0_NS + _shuffled_in_blocks(t - T0_NS, rng),
    "shuffled": lambda t, rng: LOG0_NS + rng.permutation(t - T0_NS),
    "backwards": lambda t, rng: LOG0_NS + (t.max() - t),
}


def write_window_session(path, rng, log_clock, *, seconds=1.0, cameras=WINDOW_CAMS, fps=100, joint_rate=500,
                         lead_ns=None, chunk_size=2_000, order="received", **options):
    """Frames and joint states in the order a recorder receives them (a frame 3 ms after its stamp, a
    joint state 0.2 ms after), logged at ``log_clock(receive times, rng)``. ``lead_ns`` sets cameras'
    stamps ahead of when they are received; ``order="by topic"`` writes every topic in turn.

    Returns the frames ``[(camera, stamp, image)]`` and the joint samples ``{name: [(stamp, value)]}``,
    in file order."""
    lead_ns = lead_ns or {}
    period = 1_000_000_000 // fps
    names = [f"{c}_{axis}" for c in cameras for axis in ("pan", "tilt")]
    events = []
    for i in range(int(seconds * fps)):
        for k, cam in enumerate(cameras):
            stamp = T0_NS + i * period + k * 30_000 + lead_ns.get(cam, 0)
            events.append((stamp - lead_ns.get(cam, 0) + 3_000_000, 0, cam, stamp))
    step = 1_000_000_000 // joint_rate
    for stamp in range(T0_NS - 20_000_000, T0_NS + int(seconds * 1e9) + 20_000_000, step):
        events.append((stamp + 200_000, 1, None, stamp))
    if order == "by topic":
        events.sort(key=lambda e: (e[1], str(e[2]), e[0]))
    else:
        events.sort()
    log_times = log_clock(np.array([e[0] for e in events], dtype=np.int64), rng)
    frames, joints = [], {}
    with RecordingWriter(path, chunk_size=chunk_size, **options) as writer:
        for (_, kind, cam, stamp), log_time in zip(events, log_times):
            if kind == 0:
                image = rng.integers(0, 256, (3, 5), dtype=np.uint8)
                writer.write_image(f"/{cam}/image_raw", stamp, image, log_time_ns=int(log_time))
                frames.append((cam, stamp, image))
            else:
                values = [float(angle(n, stamp)) for n in names]
                writer.write_joint_state("/stage/joint_states", stamp, names, values, log_time_ns=int(log_time))
                for n, v in zip(names, values):
                    joints.setdefault(n, []).append((stamp, v))
    return frames, joints


def full_read(path):
    """Every frame and joint sample of the file, in file order, by the mcap library's own reader."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    frames, joints = [], {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if channel.topic.endswith("image_raw"):
                image = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, : msg.width]
                frames.append((channel.topic.split("/")[1], stamp, image, message.log_time))
            else:
                for name, value in zip(msg.name, msg.position):
                    joints.setdefault(name, []).append((stamp, value, message.log_time))
    return frames, joints


def inside(stamp, start, end):
    return (start is None or stamp >= start) and (end is None or stamp <= end)


def windows_of(frames, seconds):
    """Windows of interest: late (the end of a capture), middle, end only, bounds on stamps exactly,
    before and after everything."""
    stamps = sorted(stamp for _, stamp, _ in frames)
    at = [T0_NS + int(x * seconds * 1e9) for x in (0.9, 0.3, 0.6, 0.5)]
    return [(at[0], None), (at[1], at[2]), (None, at[3]),
            (stamps[len(stamps) // 3], stamps[2 * len(stamps) // 3]), (stamps[-1], None), (None, stamps[0]),
            (T0_NS - 10**9, None), (T0_NS + 10**10, None), (None, None)]


def check_frames_and_joints(rec, frames, joints, start, end):
    """frames() and joint_states() of the window are the messages of the file stamped in it, in file order."""
    got = [(f.camera, f.stamp_ns, f.image) for f in rec.frames(start_ns=start, end_ns=end)]
    want = [f for f in frames if inside(f[1], start, end)]
    assert [g[:2] for g in got] == [w[:2] for w in want]
    assert all(np.array_equal(g[2], w[2]) for g, w in zip(got, want))
    got = [(f.camera, f.stamp_ns) for f in rec.frames(["cam3", "cam2"], start_ns=start, end_ns=end)]
    assert got == [w[:2] for w in want if w[0] in ("cam3", "cam2")]
    states = rec.joint_states(start_ns=start, end_ns=end)
    want = {n: [(t, p) for t, p in v if inside(t, start, end)] for n, v in joints.items()}
    assert {n: list(zip(s.t_ns.tolist(), s.position.tolist())) for n, s in states.items()} == want


@pytest.mark.parametrize("clock", list(LOG_CLOCKS))
def test_windows_are_chosen_by_stamp_whatever_the_log_clock(tmp_path, rng, clock):
    """Log clocks slower or faster than the stamps, or out of order within and across chunks: every
    window of frames(), joint_states() and steps() holds exactly the messages stamped in it."""
    path = tmp_path / "s.mcap"
    frames, joints = write_window_session(path, rng, LOG_CLOCKS[clock], seconds=3.0, fps=50, joint_rate=200)
    # the file is what the test says: by the mcap library, the same messages, logged on that clock
    read_frames, read_joints = full_read(path)
    assert [(c, t) for c, t, _, _ in read_frames] == [(c, t) for c, t, _ in frames]
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(read_frames, frames))
    assert {n: [(t, p) for t, p, _ in v] for n, v in read_joints.items()} == joints
    log_times = np.array([lt for _, _, _, lt in read_frames], dtype=np.int64)
    stamps = np.array([t for _, t, _ in frames], dtype=np.int64)
    rec = Recording(path)
    assert len(rec._summary().chunks) > 40
    if clock in ("slower", "faster"):
        rate = np.polyfit(stamps - T0_NS, log_times - LOG0_NS, 1)[0]
        assert rate == pytest.approx(0.9 if clock == "slower" else 1.1, abs=1e-3)
    else:
        assert np.any(np.diff(log_times) < 0)
    cams = [Cam(c) for c in WINDOW_CAMS]
    full = [(f.camera, f.stamp_ns, f.pan_rad, f.tilt_rad) for s in rec.steps(cams) for f in s.frames.values()]
    assert len(full) == len(frames)
    for start, end in windows_of(frames, 3.0):
        check_frames_and_joints(rec, frames, joints, start, end)
        got = sorted((f.camera, f.stamp_ns, f.pan_rad, f.tilt_rad)
                     for s in Recording(path).steps(cams, start_ns=start, end_ns=end) for f in s.frames.values())
        assert got == sorted(f for f in full if inside(f[1], start, end))
        for cam, stamp, pan, tilt in got:
            assert pan == pytest.approx(float(angle(f"{cam}_pan", stamp)), rel=1e-12, abs=1e-12)
            assert tilt == pytest.approx(float(angle(f"{cam}_tilt", stamp)), rel=1e-12, abs=1e-12)


def test_the_late_window_of_a_slow_log_clock_loses_nothing(tmp_path, rng):
    """The last second of 5 s logged at 0.9 times the stamps' rate: its 50 frames and 510 joint states."""
    path = tmp_path / "s.mcap"
    frames, joints = write_window_session(path, rng, LOG_CLOCKS["slower"], seconds=5.0, cameras=("cam1",),
                                          fps=50, joint_rate=500, chunk_size=4_000)
    start = T0_NS + 4_000_000_000
    rec = Recording(path)
    assert len([f for f in rec.frames(start_ns=start)]) == 50 == sum(1 for f in frames if f[1] >= start)
    assert len(rec.joint_states(start_ns=start)["cam1_pan"].t_ns) == 510 == \
        sum(1 for t, _ in joints["cam1_pan"] if t >= start)
    assert sum(1 for s in rec.steps([Cam("cam1")], start_ns=start)) == 50


@pytest.mark.parametrize("case", ["camera clock ahead", "topics in turn", "camera stops early"])
def test_windows_where_cameras_are_out_of_step_with_the_file(tmp_path, rng, case):
    """Stamps only go forward within a topic: a camera stamping 2 s ahead of its arrival, a file
    holding each topic in turn, a camera that stops half way, read by windows as by a full read."""
    path = tmp_path / "s.mcap"
    options = {"camera clock ahead": {"lead_ns": {"cam2": 2_000_000_000}}, "topics in turn": {"order": "by topic"},
               "camera stops early": {}}[case]
    frames, joints = write_window_session(path, rng, LOG_CLOCKS["slower"], seconds=3.0, fps=50, joint_rate=100,
                                          **options)
    if case == "camera stops early":
        path2 = tmp_path / "stops.mcap"
        with RecordingWriter(path2, chunk_size=600) as writer:
            for cam, stamp, image in frames:
                if cam != "cam3" or stamp < T0_NS + 1_000_000_000:
                    writer.write_image(f"/{cam}/image_raw", stamp, image, log_time_ns=stamp)
        path, joints = path2, {}
        frames = [f for f in frames if f[0] != "cam3" or f[1] < T0_NS + 1_000_000_000]
    rec = Recording(path)
    assert len(rec._summary().chunks) > 30
    for start in (T0_NS + k * 250_000_000 for k in range(-1, 22)):
        check_frames_and_joints(rec, frames, joints, start, None)
    check_frames_and_joints(rec, frames, joints, T0_NS + 2_000_000_000, T0_NS + 2_600_000_000)


def test_joint_states_window_where_joints_share_a_topic_out_of_stamp_order(tmp_path):
    """Two publishers on one topic, one 0.6 s behind the other: each joint's stamps go forward, the
    topic's do not; a window still holds every sample stamped in it."""
    path = tmp_path / "s.mcap"
    events = [(t + 600_000_000, "pan", t) for t in range(T0_NS, T0_NS + 2 * 10**9, 2_000_000)]
    events += [(t, "tilt", t) for t in range(T0_NS, T0_NS + 2 * 10**9, 2_000_000)]
    events.sort()
    with RecordingWriter(path, chunk_size=1_000) as writer:
        for receive, joint, stamp in events:
            writer.write_joint_state("/stage/joint_states", stamp, [f"cam1_{joint}"], [stamp * 1e-9],
                                     log_time_ns=receive)
    rec = Recording(path)
    assert len(rec._summary().chunks) > 100
    for start in (T0_NS + 900_000_000, T0_NS + 1_500_000_000, T0_NS + 1_999_000_000):
        got = rec.joint_states(start_ns=start)
        for joint in ("pan", "tilt"):
            want = [t for t in range(T0_NS, T0_NS + 2 * 10**9, 2_000_000) if t >= start]
            assert got[f"cam1_{joint}"].t_ns.tolist() == want


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), chunk_size=st.integers(300, 5_000), rate=st.floats(0.5, 2.0),
       shuffle=st.sampled_from(["none", "in chunks", "all"]), lead_ms=st.integers(-300, 300),
       start_ms=st.integers(-100, 700), length_ms=st.one_of(st.none(), st.integers(0, 400)))
def test_windows_hypothesis(tmp_path_factory, seed, chunk_size, rate, shuffle, lead_ms, start_ms, length_ms):
    rng = np.random.default_rng(seed)

    def clock(t, rng):
        log = LOG0_NS + ((t - T0_NS) * rate).astype(np.int64)
        return {"none": log, "in chunks": _shuffled_in_blocks(log, rng), "all": rng.permutation(log)}[shuffle]

    path = tmp_path_factory.mktemp("w") / "s.mcap"
    frames, joints = write_window_session(path, rng, clock, seconds=0.6, fps=50, joint_rate=200,
                                          chunk_size=chunk_size, lead_ns={"cam2": lead_ms * 1_000_000})
    start = T0_NS + start_ms * 1_000_000
    end = None if length_ms is None else start + length_ms * 1_000_000
    check_frames_and_joints(Recording(path), frames, joints, start, end)


@pytest.mark.parametrize("options", [{"index": False}, {"use_chunking": False}, {"compression": "lz4"}],
                         ids=["no-index", "no-chunks", "lz4"])
def test_windows_without_a_summary_or_chunks(tmp_path, rng, options):
    path = tmp_path / "s.mcap"
    frames, joints = write_window_session(path, rng, LOG_CLOCKS["shuffled"], seconds=0.5, **options)
    rec = Recording(path)
    for start, end in windows_of(frames, 0.5):
        check_frames_and_joints(rec, frames, joints, start, end)


def test_a_late_window_of_frames_skips_the_early_chunks(tmp_path, rng, monkeypatch):
    """With a summary, frames() passes over the chunks whose frames are all stamped before the window
    (stamps go forward within a topic), and reads the window exactly as a full pass does."""
    path = tmp_path / "long.mcap"
    frames, _ = write_window_session(path, rng, LOG_CLOCKS["shuffled"], seconds=20.0, fps=50, joint_rate=100,
                                     chunk_size=8_000)
    calls = []
    original = Recording._chunk_records

    def counting(self, *args):
        calls.append(1)
        return original(self, *args)

    monkeypatch.setattr(Recording, "_chunk_records", counting)
    start = T0_NS + 16_000_000_000
    late = [(f.camera, f.stamp_ns, f.image) for f in Recording(path).frames(start_ns=start)]
    want = [f for f in frames if f[1] >= start]
    assert [g[:2] for g in late] == [w[:2] for w in want]
    assert all(np.array_equal(g[2], w[2]) for g, w in zip(late, want))
    n_chunks = len(calls)
    calls.clear()
    assert sum(1 for _ in Recording(path).frames()) == len(frames)
    assert n_chunks < 0.4 * len(calls)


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
    n_chunks = len(recording._summary().chunks)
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
