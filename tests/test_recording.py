"""Tests of mocaptools.recording: write -> read round trips, independent writers,
bad content, and windows of frames, joint states and time steps chosen by stamp."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocaptools.errors import RecordingError
from mocaptools.mcapfile import McapFile
from mocaptools.recording import (
    IMAGE_DEFINITION,
    IMAGE_SCHEMA,
    JOINT_STATE_SCHEMA,
    Recording,
    RecordingWriter,
    encode_image,
    encode_joint_state,
)
from recording_sessions import (
    JOINTS,
    PERIOD_NS,
    Cam,
    angle,
    assert_frames,
    assert_joints,
    write_session,
)
from recording_sessions import rng  # noqa: F401 - a fixture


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
    assert len(rec.mcap.summary().chunks) > 40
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
    assert len(rec.mcap.summary().chunks) > 30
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
    assert len(rec.mcap.summary().chunks) > 100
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
    original = McapFile._chunk_records

    def counting(self, *args):
        calls.append(1)
        return original(self, *args)

    monkeypatch.setattr(McapFile, "_chunk_records", counting)
    start = T0_NS + 16_000_000_000
    late = [(f.camera, f.stamp_ns, f.image) for f in Recording(path).frames(start_ns=start)]
    want = [f for f in frames if f[1] >= start]
    assert [g[:2] for g in late] == [w[:2] for w in want]
    assert all(np.array_equal(g[2], w[2]) for g, w in zip(late, want))
    n_chunks = len(calls)
    calls.clear()
    assert sum(1 for _ in Recording(path).frames()) == len(frames)
    assert n_chunks < 0.4 * len(calls)


def test_the_recording_names_are_importable_from_recording():
    """The names a session's readers and writers use, from the modules that own them."""
    import mocaptools.recording as recording
    from mocaptools import mcapfile, recordingwriter, rosmsg, timesteps

    assert all(hasattr(recording, name) for name in recording.__all__)
    assert (recording.Frame, recording.TimeStep, recording.CameraJoints) == (timesteps.Frame, timesteps.TimeStep,
                                                                            timesteps.CameraJoints)
    assert (recording.encode_image, recording.IMAGE_DEFINITION) == (rosmsg.encode_image, rosmsg.IMAGE_DEFINITION)
    assert (recording.Truncation, recording.RecordingWriter) == (mcapfile.Truncation, recordingwriter.RecordingWriter)


# ----------------------------------------------------------------------------- joints kept by a step assembly

def _same_series(got, expected):
    assert list(got) == list(expected)
    for name in expected:
        assert got[name].topic == expected[name].topic
        assert got[name].t_ns.dtype == np.int64 and got[name].position.dtype == np.float64
        np.testing.assert_array_equal(got[name].t_ns, expected[name].t_ns)
        np.testing.assert_array_equal(got[name].position, expected[name].position)


def test_kept_joints_are_those_a_read_gives_without_reading_the_file_again(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_session(path, rng, n_frames=12)
    plain = Recording(path)
    states, commands = plain.joint_states(), plain.joint_commands()
    t = states["cam1_pan"].t_ns
    window = plain.joint_states(int(t[3]), int(t[-4])), plain.joint_commands(start_ns=int(t[20]))
    kept = Recording(path, keep_joints=True)
    assert len(list(kept.steps([Cam("cam1"), Cam("cam2")]))) == 12
    path.write_bytes(b"")            # nothing left to read: the kept series are all there is
    _same_series(kept.joint_states(), states)
    _same_series(kept.joint_commands(), commands)
    _same_series(kept.joint_states(int(t[3]), int(t[-4])), window[0])
    _same_series(kept.joint_commands(start_ns=int(t[20])), window[1])


def test_without_keep_joints_or_a_whole_assembly_the_file_is_read(tmp_path, rng):
    path = tmp_path / "s.mcap"
    write_session(path, rng, n_frames=12)
    for rec in (Recording(path), Recording(path, keep_joints=True)):
        steps = rec.steps([Cam("cam1")])
        next(steps)                  # an assembly stopped early keeps nothing
        steps.close()
        path_bytes = path.read_bytes()
        path.write_bytes(b"")
        with pytest.raises(RecordingError, match="s.mcap: the records end at byte 8"):
            rec.joint_states()
        path.write_bytes(path_bytes)


def test_a_joint_message_a_read_rejects_is_not_kept(tmp_path):
    """A bad command does not fail the assembly (which does not use commands), and
    joint_commands() then reads the file and raises as it would have."""
    path = tmp_path / "s.mcap"
    with RecordingWriter(path) as writer:
        for i in range(40):
            stamp = 1_000_000_000 + i * 1_000_000
            if i % 4 == 0:
                writer.write_image("/cam1/image_raw", stamp, np.zeros((4, 4), np.uint8))
            writer.write_joint_state("/stage/joint_states", stamp, ["cam1_pan", "cam1_tilt"], [0.1, 0.2])
            writer.write_joint_state("/stage/joint_commands", stamp, ["cam1_pan"], [math.nan if i == 7 else 0.0])
    kept = Recording(path, keep_joints=True)
    assert len(list(kept.steps([Cam("cam1")]))) == 10
    _same_series(kept.joint_states(), Recording(path).joint_states())
    with pytest.raises(RecordingError, match=r"joint 'cam1_pan': expected a finite position, got nan"):
        kept.joint_commands()
