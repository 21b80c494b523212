"""mocap export: the view MCAP read back with mcap_ros2, against the recording, the rig and the markers."""

from __future__ import annotations

import functools
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from mocaptools.cli import main
from mocaptools.detection import detect
from mocaptools.errors import MocapError
from mocaptools.export import export_view
from mocaptools.export.markers import MarkersFileSteps
from mocaptools.export.messages import (
    DELETEALL,
    LINE_STRIP,
    SPHERE,
    CircleAnnotation,
    PointsAnnotation,
    TextAnnotation,
    camera_info_distortion,
    encode_camera_info,
    encode_image_annotations,
)
from mocaptools.export.scene import (
    MARKER_LIFETIME_NS,
    WORLD_FRAME,
    camera_frames,
    stage_transforms,
    static_transforms,
    track_color,
)
from mocaptools.export.schemas import (
    CAMERA_INFO_SCHEMA,
    IMAGE_ANNOTATIONS_SCHEMA,
    MARKER_ARRAY_SCHEMA,
    TF_SCHEMA,
    message_definition,
)
from mocaptools.export.writer import offered_qos_profiles
from mocaptools.recording import Recording
from mocaptools.rig import Rig, load_rig

TRAIL_S = 0.05
#: foxglove_msgs' own ROS 2 definitions (foxglove-sdk), see the README there.
OFFICIAL_FOXGLOVE_MSGS = Path(__file__).parent / "data" / "foxglove_msgs"


# ----------------------------------------------------------------------------- helpers


def read_view(path):
    """Topic -> list of (mcap message, decoded message); plus the header and the summary (read once)."""
    return _read_view(str(path))


@functools.lru_cache(maxsize=4)
def _read_view(path):
    out = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            out[channel.topic].append((message, decoded))
    return dict(out), header, summary


@functools.lru_cache(maxsize=1)
def official_foxglove_types() -> dict:
    """rosbags type definitions parsed from the official foxglove_msgs .msg files."""
    from rosbags.typesys import get_types_from_msg

    types = {}
    for path in sorted(OFFICIAL_FOXGLOVE_MSGS.glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"foxglove_msgs/msg/{path.stem}"))
    assert len(types) == 7
    return types


def official_store():
    """A rosbags type store: ROS 2 Humble's types and foxglove_msgs' official ones."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(official_foxglove_types())
    return store


@functools.lru_cache(maxsize=4)
def official_detections(path) -> dict:
    """Topic -> [(log_time, ImageAnnotations)] of every /<cam>/detections message, decoded by rosbags
    with the official definitions (not the schema in the file)."""
    store = official_store()
    out = defaultdict(list)
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.name == IMAGE_ANNOTATIONS_SCHEMA:
                out[channel.topic].append((message.log_time, store.deserialize_cdr(message.data, schema.name)))
    return dict(out)


def stamp(t) -> int:
    return t.sec * 1_000_000_000 + t.nanosec


def quat_matrix(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def as_pose(tf):
    t = tf.transform.translation
    return quat_matrix(tf.transform.rotation), np.array([t.x, t.y, t.z])


def interpolated(series, t_ns: int) -> float:
    """Linear interpolation in integer time (float64 nanoseconds since 1970 would round)."""
    base = int(series.t_ns[0])
    return float(np.interp(t_ns - base, (series.t_ns - base).astype(float), series.position))


@functools.lru_cache(maxsize=2)
def frames_by_key(recording_path):
    return {(f.camera, f.stamp_ns): np.array(f.image) for f in Recording(recording_path).frames()}


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def odd_rig(capture_session, tmp_path_factory):
    """The true rig with joint gains and a joint time offset that are not the defaults."""
    rig = load_rig(capture_session.true_rig)
    cams = [cam.replace(joint_scale=(1.002 + 0.001 * i, 0.997), joint_time_offset_ns=1_500_000 - 400_000 * i)
            for i, cam in enumerate(rig)]
    path = tmp_path_factory.mktemp("rig") / "odd_rig.json"
    Rig(tuple(cams), rig.extra).save(path)
    return path


@pytest.fixture(scope="module")
def markers_csv(capture_session, tmp_path_factory):
    """The true markers as a markers file with a `track` column (the marker's index)."""
    truth = pd.read_csv(capture_session.truth)
    names = {name: i for i, name in enumerate(dict.fromkeys(truth["marker"]))}
    table = pd.DataFrame({"time_ns": truth["time_ns"], "track": truth["marker"].map(names) + 100,
                          "x": truth["x"], "y": truth["y"], "z": truth["z"]})
    path = tmp_path_factory.mktemp("markers") / "markers.csv"
    table.to_csv(path, index=False)
    return path


@pytest.fixture(scope="module")
def view_markers(capture_session, odd_rig, markers_csv, tmp_path_factory):
    """Export with --markers and --with-images, through the odd rig."""
    out = tmp_path_factory.mktemp("view") / "view.mcap"
    summary = export_view(capture_session.recording, load_rig(odd_rig), out, markers_path=markers_csv,
                             with_images=True, trail_s=TRAIL_S)
    return out, summary


@pytest.fixture(scope="module")
def view_reconstructed(capture_session, tmp_path_factory):
    """Export without markers (reconstructed on the fly), with the true rig, no images."""
    out = tmp_path_factory.mktemp("view") / "view_reconstructed.mcap"
    summary = export_view(capture_session.recording, load_rig(capture_session.true_rig), out)
    return out, summary


# ----------------------------------------------------------------------------- the file


def test_the_file_is_a_ros2_mcap_with_full_definitions(view_markers):
    path, summary = view_markers
    topics, header, info = read_view(path)
    assert header.profile == "ros2"
    assert {c.message_encoding for c in info.channels.values()} == {"cdr"}
    assert {s.encoding for s in info.schemas.values()} == {"ros2msg"}
    by_topic = {c.topic: info.schemas[c.schema_id].name for c in info.channels.values()}
    assert by_topic["/tf"] == by_topic["/tf_static"] == "tf2_msgs/msg/TFMessage"
    assert by_topic["/markers"] == "visualization_msgs/msg/MarkerArray"
    for cam in ("cam1", "cam6"):
        assert by_topic[f"/{cam}/camera_info"] == "sensor_msgs/msg/CameraInfo"
        assert by_topic[f"/{cam}/detections"] == "foxglove_msgs/msg/ImageAnnotations"
        assert by_topic[f"/{cam}/image_raw"] == "sensor_msgs/msg/Image"
    for schema in info.schemas.values():
        assert schema.data.decode() == message_definition(schema.name)
    assert sorted(summary.topics) == sorted(topics) and summary.n_messages == sum(map(len, topics.values()))
    assert len(topics["/tf_static"]) == 1


def test_message_definitions_are_those_of_ros2_humble():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    humble = get_typestore(Stores.ROS2_HUMBLE)
    for schema in (TF_SCHEMA, CAMERA_INFO_SCHEMA, MARKER_ARRAY_SCHEMA):
        text = message_definition(schema)
        assert text.count("MSG: std_msgs/Header\n") == 1 and text.count("MSG: builtin_interfaces/Time\n") == 1
        types = get_types_from_msg(text, schema)
        for name, fields in types.items():
            assert fields[1] == humble.fielddefs[name][1], name
    text = message_definition(IMAGE_ANNOTATIONS_SCHEMA)
    sections = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert sorted(sections) == sorted({"foxglove_msgs/CircleAnnotation", "builtin_interfaces/Time",
                                       "foxglove_msgs/Point2", "foxglove_msgs/Color", "foxglove_msgs/KeyValuePair",
                                       "foxglove_msgs/PointsAnnotation", "foxglove_msgs/TextAnnotation"})
    with pytest.raises(MocapError, match="geometry_msgs/msg/PoseArray"):
        message_definition("geometry_msgs/msg/PoseArray")


def test_embedded_foxglove_definitions_equal_the_official_ones(view_markers):
    """The schema text in the file, parsed, is foxglove_msgs' own ROS 2 definitions, field for field."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    official = official_foxglove_types()
    with open(view_markers[0], "rb") as f:
        schemas = {s.name: s.data.decode() for s in make_reader(f).get_summary().schemas.values()}
    embedded = get_types_from_msg(schemas[IMAGE_ANNOTATIONS_SCHEMA], IMAGE_ANNOTATIONS_SCHEMA)
    assert {n for n in embedded if n.startswith("foxglove_msgs/")} == set(official)
    for name, definition in official.items():
        assert embedded[name] == definition, name                   # constants and fields, in order
    humble = get_typestore(Stores.ROS2_HUMBLE)
    assert embedded["builtin_interfaces/msg/Time"][1] == humble.fielddefs["builtin_interfaces/msg/Time"][1]
    # the current layout: a timestamp first, metadata last, on the message and on every annotation
    fields = {name: [f for f, _ in definition[1]] for name, definition in official.items()}
    assert fields["foxglove_msgs/msg/ImageAnnotations"] == ["timestamp", "circles", "points", "texts", "metadata"]
    for kind in ("Circle", "Points", "Text"):
        assert fields[f"foxglove_msgs/msg/{kind}Annotation"][-1] == "metadata"


def test_image_annotations_decode_with_the_official_definitions():
    """Every field written, including metadata of the message and of each annotation, read back."""
    store = official_store()
    circles = [CircleAnnotation(7, np.array([1.5, 2.25]), 9.0, metadata=(("size_px", "1.5"), ("k", "v"))),
               CircleAnnotation(8, np.array([3.0, 4.0]), 10.0)]
    points = [PointsAnnotation(9, np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]), metadata=(("a", "b"),))]
    texts = [TextAnnotation(10, np.array([6.0, 18.0]), "cam1  µ", metadata=(("lang", "ü"),))]
    data = encode_image_annotations(circles, points, texts, stamp_ns=1_700_000_000_123_456_789,
                                       metadata=(("camera", "cam1"), ("blobs", "2")))
    msg = store.deserialize_cdr(data, IMAGE_ANNOTATIONS_SCHEMA)
    assert stamp(msg.timestamp) == 1_700_000_000_123_456_789
    assert [(kv.key, kv.value) for kv in msg.metadata] == [("camera", "cam1"), ("blobs", "2")]
    assert [stamp(c.timestamp) for c in msg.circles] == [7, 8]
    assert [(c.position.x, c.position.y, c.diameter) for c in msg.circles] == [(1.5, 2.25, 9.0), (3.0, 4.0, 10.0)]
    assert [[(kv.key, kv.value) for kv in c.metadata] for c in msg.circles] == [[("size_px", "1.5"), ("k", "v")], []]
    (p,) = msg.points
    assert stamp(p.timestamp) == 9 and p.type == 1 and p.thickness == 5.0
    assert [(q.x, q.y) for q in p.points] == [(1.0, 2.0), (3.0, 4.0), (5.0, 6.0)]
    assert [(kv.key, kv.value) for kv in p.metadata] == [("a", "b")]
    (t,) = msg.texts
    assert t.text == "cam1  µ" and [(kv.key, kv.value) for kv in t.metadata] == [("lang", "ü")]
    assert store.serialize_cdr(msg, IMAGE_ANNOTATIONS_SCHEMA) == data
    empty = store.deserialize_cdr(encode_image_annotations(), IMAGE_ANNOTATIONS_SCHEMA)
    assert stamp(empty.timestamp) == 0 and not (empty.circles or empty.points or empty.texts or empty.metadata)


def test_cdr_bytes_round_trip_through_rosbags(view_markers):
    """An independent CDR implementation reads and rewrites every kind of message byte for byte
    (foxglove_msgs with the official definitions)."""
    store = official_store()
    seen = set()
    with open(view_markers[0], "rb") as f:
        for schema, _channel, message in make_reader(f).iter_messages():
            if schema.name in seen and schema.name != IMAGE_ANNOTATIONS_SCHEMA:
                continue
            seen.add(schema.name)
            decoded = store.deserialize_cdr(message.data, schema.name)
            assert store.serialize_cdr(decoded, schema.name) == message.data, schema.name
    assert len(seen) == 5


# ----------------------------------------------------------------------------- QoS

#: The offered_qos_profiles of topic b_basictypes as rosbag2 on Humble wrote it (ros2/rosbag2, branch
#: humble at d256a5bad515cae54c5274edf1a870e3ee8668b2, rosbag2_py/test/resources/convert_a/metadata.yaml):
#: keep last 1, reliable, transient local, infinite durations, liveliness automatic.
ROSBAG2_HUMBLE_TRANSIENT_LOCAL = (
    "- history: 1\n  depth: 1\n  reliability: 1\n  durability: 1\n  deadline:\n    sec: 9223372036\n"
    "    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n"
    "  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  avoid_ros_namespace_conventions: false")
#: The keys rosbag2's QoS decoder reads (Humble and Jazzy alike).
QOS_KEYS = {"history", "depth", "reliability", "durability", "deadline", "lifespan", "liveliness",
            "liveliness_lease_duration", "avoid_ros_namespace_conventions"}


def test_offered_qos_profiles_text_is_what_rosbag2_writes():
    assert offered_qos_profiles("/tf_static") == ROSBAG2_HUMBLE_TRANSIENT_LOCAL
    assert offered_qos_profiles("/cam1/detections") == (
        ROSBAG2_HUMBLE_TRANSIENT_LOCAL.replace("depth: 1", "depth: 10").replace("durability: 1", "durability: 2"))


def test_every_channel_offers_qos_and_tf_static_is_latched(view_markers):
    """Parsed as YAML, and read by rosbags' rosbag2 reader straight from the .mcap (no metadata.yaml)."""
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    from rosbags.rosbag2 import Reader
    from ruamel.yaml import YAML

    with open(view_markers[0], "rb") as f:
        channels = list(make_reader(f).get_summary().channels.values())
    assert len(channels) == len(view_markers[1].topics) > 3
    for channel in channels:
        (profile,) = YAML(typ="safe").load(channel.metadata["offered_qos_profiles"])
        assert set(profile) == QOS_KEYS, channel.topic
        # numbers, which Humble's decoder requires (as<int>) and Jazzy's detects (history 0..3)
        numbers = ("history", "depth", "reliability", "durability", "liveliness")
        assert all(type(profile[k]) is int for k in numbers), channel.topic
        assert profile["history"] == 1 and profile["reliability"] == 1 and profile["liveliness"] == 1
        for key in ("deadline", "lifespan", "liveliness_lease_duration"):
            assert profile[key] == {"sec": 9223372036, "nsec": 854775807}        # RMW_DURATION_INFINITE
        assert profile["avoid_ros_namespace_conventions"] is False
        latched = channel.topic == "/tf_static"
        assert profile["durability"] == (1 if latched else 2), channel.topic  # transient local / volatile
        assert (profile["depth"] == 1) == latched, channel.topic
    with Reader(view_markers[0]) as bag:
        qos = {c.topic: c.ext.offered_qos_profiles for c in bag.connections}
    assert set(qos) == {c.topic for c in channels}
    for topic, (profile,) in qos.items():
        assert profile.history == QosHistory.KEEP_LAST and profile.reliability == QosReliability.RELIABLE
        assert profile.durability == (QosDurability.TRANSIENT_LOCAL if topic == "/tf_static"
                                      else QosDurability.VOLATILE), topic
    assert qos["/tf_static"][0].depth == 1 and qos["/tf"][0].depth == 100


# ----------------------------------------------------------------------------- poses, camera infos


def test_stage_transforms_compose_to_the_rig_kinematics(studio, rng):
    for cam in studio.true_rig:
        statics = {tf.child: tf for tf in static_transforms(cam)}
        pan, tilt = rng.uniform(-1.5, 1.5), rng.uniform(-0.8, 0.8)
        moving = {tf.child: tf for tf in stage_transforms(cam, 0, pan, tilt)}
        frames = camera_frames(cam.id)
        R, t = np.eye(3), np.zeros(3)
        for child in (frames.base, frames.pan, frames.tilt, frames.optical):
            tf = statics.get(child) or moving[child]
            x, y, z, w = tf.rotation_xyzw
            Q = quat_matrix(type("Q", (), {"x": x, "y": y, "z": z, "w": w}))
            R, t = R @ Q, R @ tf.translation_m + t
        R_true, t_true = cam.world_from_cam(pan, tilt)
        np.testing.assert_allclose(R, R_true, atol=1e-12)
        np.testing.assert_allclose(t, t_true, atol=1e-12)


def test_poses_equal_the_rig_kinematics_at_the_recorded_angles(view_markers, capture_session, odd_rig):
    topics, _, _ = read_view(view_markers[0])
    rig = load_rig(odd_rig)
    joints = Recording(capture_session.recording).joint_states()
    static = {}
    for _, msg in topics["/tf_static"]:
        for tf in msg.transforms:
            static[tf.child_frame_id] = (tf.header.frame_id, *as_pose(tf))
    moving = defaultdict(dict)          # (camera, stamp) -> child -> (parent, R, t)
    for message, msg in topics["/tf"]:
        for tf in msg.transforms:
            cam = tf.child_frame_id.split("_")[0]
            moving[(cam, stamp(tf.header.stamp))][tf.child_frame_id] = (tf.header.frame_id, *as_pose(tf))
    frames = frames_by_key(capture_session.recording)
    assert set(moving) == set(frames)
    for (cam_id, t_ns), links in moving.items():
        cam = rig[cam_id]
        chain = {**static, **links}
        frame, R, t = camera_frames(cam_id).optical, np.eye(3), np.zeros(3)
        while frame != WORLD_FRAME:                         # walk up the tree to the world
            parent, R_link, t_link = chain[frame]
            R, t = R_link @ R, R_link @ t + t_link
            frame = parent
        q = t_ns + cam.joint_time_offset_ns
        pan, tilt = cam.joint_angles(interpolated(joints[cam.pan_joint], q), interpolated(joints[cam.tilt_joint], q))
        R_true, t_true = cam.world_from_cam(pan, tilt)
        np.testing.assert_allclose(R, R_true, atol=1e-9)
        np.testing.assert_allclose(t, t_true, atol=1e-9)


def test_camera_info_equals_the_rig_intrinsics(view_markers, odd_rig):
    topics, _, _ = read_view(view_markers[0])
    tf_children = {tf.child_frame_id for _, msg in topics["/tf_static"] for tf in msg.transforms}
    for cam in load_rig(odd_rig):
        messages = topics[f"/{cam.id}/camera_info"]
        assert messages
        for _, info in messages:
            K = cam.intrinsics.matrix
            assert (info.width, info.height) == (cam.width, cam.height)
            assert info.distortion_model == ("plumb_bob" if len(cam.intrinsics.dist) == 5 else "rational_polynomial")
            np.testing.assert_array_equal(info.d, cam.intrinsics.dist)
            np.testing.assert_array_equal(np.reshape(info.k, (3, 3)), K)
            np.testing.assert_array_equal(np.reshape(info.r, (3, 3)), np.eye(3))
            np.testing.assert_array_equal(np.reshape(info.p, (3, 4)), np.hstack([K, np.zeros((3, 1))]))
            assert info.header.frame_id == f"{cam.id}_optical" and info.header.frame_id in tf_children


@pytest.mark.parametrize("dist, model", [
    ([-0.2, 0.08, 1e-4, -2e-4], "plumb_bob"),                      # 4 given: k3 = 0, 5 values
    ([-0.2, 0.08, 1e-4, -2e-4, -0.011], "plumb_bob"),
    ([1.82, 0.93, 1.1e-4, -2.3e-4, 0.048, 2.07, 1.61, 0.26], "rational_polynomial"),
    ([-0.2, 0.08, 1e-4, -2e-4, -0.011, 0.05, 0.02, 0.003, 1.2e-3, -4e-4, -9e-4, 3e-4], "rational_polynomial"),
    ([-0.2, 0.08, 1e-4, -2e-4, -0.011, 0.05, 0.02, 0.003, 1.2e-3, -4e-4, -9e-4, 3e-4, 0.004, -0.003],
     "rational_polynomial"),
])
def test_camera_info_distortion_model_and_d_for_every_lens_form(studio, dist, model):
    from rosbags.typesys import Stores, get_typestore

    from mocaptools.camera import Intrinsics

    cam = studio.true_rig["cam1"]
    i = cam.intrinsics
    cam = cam.replace(intrinsics=Intrinsics(i.fx, i.fy, i.cx, i.cy, dist))
    store = get_typestore(Stores.ROS2_HUMBLE)
    info = store.deserialize_cdr(encode_camera_info(123_456_789, cam, camera_frames(cam.id).optical),
                                 "sensor_msgs/msg/CameraInfo")
    assert info.distortion_model == model
    assert info.d.tolist() == dist + [0.0] * (5 - len(dist))      # every value, OpenCV's order
    assert camera_info_distortion(cam.intrinsics.dist)[0] == model
    np.testing.assert_array_equal(np.reshape(info.k, (3, 3)), cam.intrinsics.matrix)


# ----------------------------------------------------------------------------- markers


def test_markers_equal_the_csv_rows(view_markers, markers_csv):
    topics, _, _ = read_view(view_markers[0])
    table = pd.read_csv(markers_csv)
    rows = {t: g for t, g in table.groupby("time_ns")}
    messages = topics["/markers"]
    assert len(messages) == len(rows) == view_markers[1].n_marker_steps
    colors = {}
    n_trails = 0
    for message, msg in messages:
        t = message.log_time
        assert msg.markers[0].action == DELETEALL                      # stale markers vanish
        spheres = {m.id: m for m in msg.markers if m.ns == "markers"}
        group = rows[t]
        assert sorted(spheres) == sorted(group["track"])
        for track, x, y, z in group[["track", "x", "y", "z"]].itertuples(index=False):
            m = spheres[track]
            assert m.type == SPHERE and m.header.frame_id == "world" and stamp(m.header.stamp) == t
            assert stamp(m.lifetime) == MARKER_LIFETIME_NS
            p = m.pose.position
            assert (p.x, p.y, p.z) == (x, y, z)
            color = (m.color.r, m.color.g, m.color.b)
            assert colors.setdefault(track, color) == color
            np.testing.assert_allclose(color, track_color(track)[:3], atol=1e-6)
        for m in msg.markers:
            if m.ns != "trails":
                continue
            assert m.type == LINE_STRIP and m.id in spheres
            own = table[(table["track"] == m.id) & (table["time_ns"] >= t - round(TRAIL_S * 1e9)) & (table["time_ns"] <= t)]
            np.testing.assert_array_equal([(q.x, q.y, q.z) for q in m.points], own[["x", "y", "z"]].to_numpy())
            n_trails += 1
    assert len(set(colors.values())) == len(colors)                  # one colour per track
    assert n_trails > len(messages)


def test_markers_reconstructed_on_the_fly_lie_on_the_true_markers(view_reconstructed, capture_session):
    topics, _, _ = read_view(view_reconstructed[0])
    truth = pd.read_csv(capture_session.truth)
    truth_t = np.unique(truth["time_ns"].to_numpy())
    # glints (still reflections of the simulated studio) are points in space too; telling them
    # from markers is not the export's business
    glints = np.reshape(json.loads(capture_session.truth_json.read_text()).get("glints_world", []), (-1, 3)) \
        if getattr(capture_session, "truth_json", None) is not None else np.zeros((0, 3))
    distances = []
    for message, msg in topics["/markers"]:
        nearest = truth_t[np.argmin(np.abs(truth_t - message.log_time))]
        true_xyz = np.concatenate([truth.loc[truth["time_ns"] == nearest, ["x", "y", "z"]].to_numpy(), glints])
        for m in msg.markers:
            if m.ns == "markers":
                p = m.pose.position
                distances.append(np.min(np.linalg.norm(true_xyz - [p.x, p.y, p.z], axis=1)))
    assert len(distances) > 100 and view_reconstructed[1].n_markers == len(distances)
    assert np.median(distances) < 0.005 and np.mean(np.array(distances) < 0.02) > 0.95


def markers_of_view(path) -> pd.DataFrame:
    """The spheres of /markers: one row per marker (time_ns, track, x, y, z), in the file's order."""
    topics, _, _ = read_view(path)
    rows = []
    for message, msg in topics["/markers"]:
        for m in msg.markers:
            if m.ns == "markers":
                assert stamp(m.header.stamp) == message.log_time
                p = m.pose.position
                rows.append((message.log_time, m.id, p.x, p.y, p.z))
    return pd.DataFrame(rows, columns=["time_ns", "track", "x", "y", "z"])


def reconstructed_csv(recording, rig, folder, **options) -> pd.DataFrame:
    from mocaptools.reconstruction import reconstruct

    out = folder / "markers.csv"
    reconstruct(recording, rig, out, **options)
    return pd.read_csv(out)


def test_markers_reconstructed_here_are_those_mocap_reconstruct_writes(view_reconstructed, capture_session,
                                                                        tmp_path):
    """Every sphere, to the bit: stamp, track and position of the rows of markers.csv."""
    expected = reconstructed_csv(capture_session.recording, load_rig(capture_session.true_rig), tmp_path)
    got = markers_of_view(view_reconstructed[0])
    assert len(expected) > 100
    pd.testing.assert_frame_equal(got, expected[["time_ns", "track", "x", "y", "z"]], check_dtype=False,
                                  check_exact=True)
    assert view_reconstructed[1].n_markers == len(expected)
    assert view_reconstructed[1].n_marker_steps == expected["time_ns"].nunique()


def test_markers_reconstructed_here_follow_the_options(capture_session, odd_rig, tmp_path):
    rig = load_rig(odd_rig)
    out = tmp_path / "view.mcap"
    summary = export_view(capture_session.recording, rig, out, min_views=4, gate_px=0.8, trail_s=0)
    expected = reconstructed_csv(capture_session.recording, rig, tmp_path, min_views=4, gate_px=0.8, workers=1)
    assert expected["n_views"].min() >= 4 and len(expected) > 50
    pd.testing.assert_frame_equal(markers_of_view(out), expected[["time_ns", "track", "x", "y", "z"]],
                                  check_dtype=False, check_exact=True)
    assert summary.markers_source == "reconstructed here, min_views 4"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["markers.csv", "view.mcap"]


# ----------------------------------------------------------------------------- detections, images, clock


def test_detections_equal_detect_on_the_frames(view_markers, capture_session, odd_rig, markers_csv):
    """Decoded with the official foxglove_msgs definitions: stamps, circles, points, metadata."""
    topics = official_detections(str(view_markers[0]))
    frames = frames_by_key(capture_session.recording)
    rig = load_rig(odd_rig)
    table = pd.read_csv(markers_csv)
    steps = {s.index: s for s in Recording(capture_session.recording).steps(list(rig))}
    angles = {(c, f.stamp_ns): (f.pan_rad, f.tilt_rad) for s in steps.values() for c, f in s.frames.items()}
    step_of = {(c, f.stamp_ns): s.stamp_ns for s in steps.values() for c, f in s.frames.items()}
    times = np.unique(table["time_ns"].to_numpy())
    n_points = 0
    for cam in rig:
        messages = topics[f"/{cam.id}/detections"]
        assert len(messages) == sum(1 for c, _ in frames if c == cam.id)
        for log_time, msg in messages:
            key = (cam.id, log_time)
            assert stamp(msg.timestamp) == log_time
            assert {stamp(a.timestamp) for a in [*msg.circles, *msg.points, *msg.texts]} == {log_time}
            uv = detect(frames[key]).uv_px
            got = np.array([(c.position.x, c.position.y) for c in msg.circles]).reshape(-1, 2)
            np.testing.assert_allclose(got - 0.5, uv, atol=1e-9)         # Foxglove: corner origin
            t_markers = times[np.argmin(np.abs(times - step_of[key]))]
            xyz = table.loc[table["time_ns"] == t_markers, ["x", "y", "z"]].to_numpy()
            uv_true, seen = cam.sees(xyz, *angles[key])
            if seen.any():
                (points,) = msg.points
                got = np.array([(p.x, p.y) for p in points.points])
                np.testing.assert_allclose(got - 0.5, uv_true[seen], atol=1e-9)
                assert [(kv.key, kv.value) for kv in points.metadata] == [("markers_time_ns", str(t_markers))]
                n_points += len(got)
            else:
                assert not msg.points
            assert msg.texts[0].text.startswith(cam.id)
            assert all(not a.metadata for a in [*msg.circles, *msg.texts])
            meta = {kv.key: kv.value for kv in msg.metadata}
            assert len(meta) == len(msg.metadata)                       # keys unique
            assert meta == {"camera": cam.id, "blobs": str(len(uv)), "markers": str(int(seen.sum())),
                            "pan_rad": meta["pan_rad"], "tilt_rad": meta["tilt_rad"]}
            assert (float(meta["pan_rad"]), float(meta["tilt_rad"])) == angles[key]
    assert n_points > 100


def test_reprojected_markers_fall_on_detections(view_reconstructed):
    """The markers reconstructed here, drawn back into the images, sit on their blobs.

    Every marker is drawn where it projects, also in the cameras that cannot see it
    (hidden by the body), so only most of them have a blob beneath.
    """
    topics, _, _ = read_view(view_reconstructed[0])
    gaps = []
    for topic in [t for t in topics if t.endswith("/detections")]:
        for _, msg in topics[topic]:
            circles = np.array([(c.position.x, c.position.y) for c in msg.circles]).reshape(-1, 2)
            for points in msg.points:
                for p in points.points:
                    gaps.append(np.min(np.hypot(*(circles - [p.x, p.y]).T)))
    assert len(gaps) > 100 and np.median(gaps) < 0.1 and np.mean(np.array(gaps) < 0.5) > 0.5


def test_timestamps_are_on_the_recording_clock(view_markers, capture_session):
    topics, _, _ = read_view(view_markers[0])
    frames = frames_by_key(capture_session.recording)
    first = min(t for _, t in frames)
    for topic, messages in topics.items():
        for message, msg in messages:
            t = message.log_time
            assert message.publish_time == t, topic
            if topic in ("/tf", "/tf_static"):
                stamps = [stamp(tf.header.stamp) for tf in msg.transforms]
            elif topic == "/markers":
                stamps = [stamp(m.header.stamp) for m in msg.markers]
            elif topic.endswith("/detections"):
                stamps = [stamp(a.timestamp) for a in [msg, *msg.circles, *msg.points, *msg.texts]]
            else:
                stamps = [stamp(msg.header.stamp)]
            assert stamps and set(stamps) == {t}, topic
            if topic.endswith(("/camera_info", "/detections", "/image_raw")):
                assert (topic.split("/")[1], t) in frames, topic
    assert topics["/tf_static"][0][0].log_time == first


def test_images_are_copied_bit_exact(view_markers, capture_session):
    topics, _, _ = read_view(view_markers[0])
    frames = frames_by_key(capture_session.recording)
    n = 0
    for topic in [t for t in topics if t.endswith("/image_raw")]:
        cam = topic.split("/")[1]
        for message, msg in topics[topic]:
            image = frames[(cam, message.log_time)]
            assert msg.encoding == "mono8" and msg.header.frame_id == f"{cam}_optical"
            assert (msg.height, msg.width) == image.shape
            data = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, : msg.width]
            np.testing.assert_array_equal(data, image)
            n += 1
    assert n == len(frames)


# ----------------------------------------------------------------------------- the markers file


def test_markers_file_streams_in_chunks_and_groups_across_them(markers_csv, monkeypatch):
    monkeypatch.setattr(MarkersFileSteps, "CHUNK_ROWS", 7)     # a group straddles most chunk edges
    source = MarkersFileSteps(markers_csv)
    groups = source.take(np.inf)
    table = pd.read_csv(markers_csv)
    expected = list(table.groupby("time_ns"))
    assert [g.time_ns for g in groups] == [t for t, _ in expected]
    for g, (_, rows) in zip(groups, expected):
        np.testing.assert_array_equal(g.track, rows["track"])
        np.testing.assert_array_equal(g.markers_world, rows[["x", "y", "z"]])
    assert source.n_rows == len(table)


def test_markers_file_labels_and_linking(capture_session, tmp_path):
    source = MarkersFileSteps(capture_session.truth)               # `marker` names, no `track`
    assert source.ids_from == "marker"
    groups = source.take(np.inf)
    assert all(np.array_equal(g.track, np.arange(len(g.track))) for g in groups)
    truth = pd.read_csv(capture_session.truth)
    path = tmp_path / "bare.csv"
    truth[["time_ns", "x", "y", "z"]].to_csv(path, index=False)
    linked = MarkersFileSteps(path).take(np.inf)                   # linked into tracks here
    assert [len(g.track) for g in linked] == [len(g.track) for g in groups]
    assert all(np.array_equal(a.track, b.track) for a, b in zip(linked[1:], linked[:-1]))


@pytest.mark.parametrize("text, match", [
    ("a,b\n1,2\n", r"to have columns \['time_ns', 'x', 'y', 'z'\], missing \['time_ns', 'x', 'y', 'z'\]"),
    ("time_ns,x,y,z\n10,0,0,0\n5,0,0,0\n", "line 3: expected rows in time order"),
    ("time_ns,x,y,z\n10,0,zero,0\n", "line 2: column 'y': expected a finite number"),
    ("time_ns,x,y,z\n1.5,0,0,0\n", "line 2: column 'time_ns': expected an integer"),
])
def test_markers_file_errors(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(MocapError, match=match):
        MarkersFileSteps(path).take(np.inf)


# ----------------------------------------------------------------------------- command line


def test_cli_export_writes_the_view(capture_session, tmp_path):
    out = tmp_path / "view.mcap"
    result = CliRunner().invoke(main, ["export", str(capture_session.recording), "--rig",
                                       str(capture_session.true_rig), "-o", str(out), "--trail-s", "0"])
    assert result.exit_code == 0, result.output
    assert "frames of 6 cameras" in result.output and "reconstructed here" in result.output
    topics, _, _ = read_view(out)
    assert "/markers" in topics and not any(t.endswith("image_raw") for t in topics)
    assert not any(m.ns == "trails" for _, msg in topics["/markers"] for m in msg.markers)
    assert [p.name for p in tmp_path.iterdir()] == ["view.mcap"]
    assert CliRunner().invoke(main, ["export", "--help"]).exit_code == 0


def _bad_inputs(case, session, tmp_path):
    args = [str(session.recording), "--rig", str(session.true_rig)]
    if case == "markers without columns":
        (tmp_path / "m.csv").write_text("a,b\n1,2\n")
        args += ["--markers", str(tmp_path / "m.csv")]
    elif case == "markers outside the recording":
        table = pd.read_csv(session.truth)
        table["time_ns"] += 3_600_000_000_000
        table.to_csv(tmp_path / "m.csv", index=False)
        args += ["--markers", str(tmp_path / "m.csv")]
    elif case == "rig camera not recorded":
        rig = load_rig(session.true_rig)
        cams = list(rig)
        cams[0] = cams[0].replace(id="cam9", image_topic="/cam9/image_raw", pan_joint="p9", tilt_joint="t9")
        Rig(tuple(cams)).save(tmp_path / "rig.json")
        args[2] = str(tmp_path / "rig.json")
    elif case == "not a recording":
        (tmp_path / "notes.mcap").write_text("hello")
        args[0] = str(tmp_path / "notes.mcap")
    elif case == "output is the recording":
        return args, session.recording
    elif case == "output is the rig":
        return args, session.true_rig
    return args, tmp_path / "out" / "view.mcap"


@pytest.mark.parametrize("case", ["markers without columns", "markers outside the recording",
                                  "rig camera not recorded", "not a recording", "output is the recording",
                                  "output is the rig"])
def test_cli_bad_input_exits_1_with_one_error_line_and_no_output(capture_session, tmp_path, case):
    (tmp_path / "out").mkdir()
    args, out = _bad_inputs(case, capture_session, tmp_path)
    inputs = (capture_session.recording, capture_session.true_rig)
    before = [(p.stat().st_size, p.stat().st_mtime_ns) for p in inputs]
    result = CliRunner().invoke(main, ["export", *args, "-o", str(out)])
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    assert "Traceback" not in result.output
    assert not list((tmp_path / "out").iterdir())
    assert [(p.stat().st_size, p.stat().st_mtime_ns) for p in inputs] == before
    assert not list(capture_session.recording.parent.glob("*.part"))


def test_too_few_cameras_to_reconstruct_names_the_parameters_and_the_cli_its_flags(capture_session, tmp_path):
    rig = Rig(tuple(list(load_rig(capture_session.true_rig))[:2]))
    with pytest.raises(MocapError, match=r"fewer than min_views = 3: .*; give `markers_path` or a smaller "
                                         r"`min_views`\.$"):
        export_view(capture_session.recording, rig, tmp_path / "view.mcap")
    rig.save(tmp_path / "rig.json")
    result = CliRunner().invoke(main, ["export", str(capture_session.recording), "--rig", str(tmp_path / "rig.json"),
                                       "-o", str(tmp_path / "view.mcap")])
    assert result.exit_code == 1
    assert result.stderr.endswith("; give --markers or a smaller --min-views.\n"), result.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["rig.json"]


def test_an_output_over_the_recording_names_the_parameter_and_the_cli_its_flag(capture_session, tmp_path):
    recording = capture_session.recording
    before = (recording.stat().st_size, recording.stat().st_mtime_ns)
    with pytest.raises(MocapError, match=r"would overwrite the recording; choose another `output`\.$"):
        export_view(recording, load_rig(capture_session.true_rig), recording)
    result = CliRunner().invoke(main, ["export", str(recording), "--rig", str(capture_session.true_rig),
                                       "-o", str(recording)])
    assert result.exit_code == 1
    assert result.stderr.endswith("would overwrite the recording; choose another -o.\n"), result.stderr
    assert (recording.stat().st_size, recording.stat().st_mtime_ns) == before
