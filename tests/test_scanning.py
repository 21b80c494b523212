"""The parallel first pass over a recording: the same time steps and blobs as one pass in one process;
step events kept on disk and read back, the same as a fresh reading."""

import math

import numpy as np
import pytest

from mocaptools.calibration import collect_blobs
from mocaptools.detection import detect_centres
from mocaptools.errors import RecordingError
from mocaptools.recording import Recording, joint_mapping
from mocaptools.recordingwriter import RecordingWriter
from mocaptools.rig import load_rig
from mocaptools.scanning import centres, detected_steps, of_topics, spool_events, spooled_events


def test_detected_steps_equal_the_steps_detected_in_one_process(capture_session):
    rig = load_rig(capture_session.true_rig)
    cameras = joint_mapping(rig)
    recording = Recording(capture_session.recording)
    expected = [(step.stamp_ns, {c: (f.stamp_ns, f.pan_rad, f.tilt_rad, detect_centres(f.image))
                                 for c, f in step.frames.items()}) for step in recording.steps(cameras)]
    # small spans, so that several worker tasks read the file
    got = [(step.stamp_ns, {c: (f.stamp_ns, f.pan_rad, f.tilt_rad, f.data) for c, f in step.frames.items()})
           for step in detected_steps(Recording(capture_session.recording), cameras, workers=2, span_bytes=4 << 20)]
    assert len(got) == len(expected) > 10
    for (stamp, frames), (stamp_expected, frames_expected) in zip(got, expected):
        assert stamp == stamp_expected and frames.keys() == frames_expected.keys()
        for cam_id, (t, pan, tilt, uv) in frames.items():
            t_e, pan_e, tilt_e, uv_e = frames_expected[cam_id]
            assert (t, pan, tilt) == (t_e, pan_e, tilt_e) and np.array_equal(uv, uv_e)
            assert uv.ndim == 2 and uv.shape[1] == 2


def test_collect_blobs_keeps_the_joints_of_its_own_reading(calibration_session):
    nominal = load_rig(calibration_session.nominal_rig)
    one = collect_blobs(Recording(calibration_session.recording), nominal, workers=1)
    kept = Recording(calibration_session.recording, keep_joints=True)
    two = collect_blobs(kept, nominal, workers=2)
    assert kept.joint_states().keys() == Recording(calibration_session.recording).joint_states().keys()
    for cam_id, a in one.items():
        b = two[cam_id]
        assert np.array_equal(a.stamps_ns, b.stamps_ns) and np.array_equal(a.pan_rad, b.pan_rad)
        assert len(a.uv_px) == len(b.uv_px) > 0 and all(np.array_equal(x, y) for x, y in zip(a.uv_px, b.uv_px))
        for sa, sb in zip(a.joints, b.joints):
            assert np.array_equal(sa.t_ns, sb.t_ns) and np.array_equal(sa.position, sb.position)


def _same_events(got, expected):
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        assert a[:2] == b[:2] and len(a) == len(b) == 4
        for x, y in zip(a[2:], b[2:]):
            assert (x is None and y is None) or np.array_equal(np.asarray(x), np.asarray(y))


def test_spooled_camera_events_are_those_a_rig_of_some_cameras_reads(capture_session, tmp_path):
    """The events of every camera, spooled and read back, then cut to a rig's cameras, are the
    events that rig's reading gives (same order, same blobs, every joint state)."""
    rig = load_rig(capture_session.true_rig)
    every = Recording(capture_session.recording, keep_joints=True)
    spool = tmp_path / "events.part"
    spool_events(every.camera_events(centres), spool)
    assert len(every.cameras) == 6
    for cameras in (list(rig), list(rig)[1:4]):
        expected = list(Recording(capture_session.recording).step_events(cameras, hook=centres))
        got = list(of_topics(spooled_events(spool), {cam.image_topic for cam in cameras}))
        _same_events(got, expected)
        assert sum(event[2] is None for event in got) == len(cameras) * 25
    # the joints were kept on the way, as a plain reading gives them
    plain = Recording(capture_session.recording)
    for kept, fresh in ((every.joint_states(), plain.joint_states()),
                        (every.joint_commands(), plain.joint_commands())):
        assert kept.keys() == fresh.keys()
        for name in kept:
            assert np.array_equal(kept[name].t_ns, fresh[name].t_ns)
            assert np.array_equal(kept[name].position, fresh[name].position)


def test_a_spool_appears_whole_or_not_at_all(tmp_path):
    events = [("/cam1/image_raw", i, None, np.full((i % 3, 2), float(i))) for i in range(5000)]
    spool = tmp_path / "events.part"
    spool_events(iter(events), spool)
    _same_events(list(spooled_events(spool)), events)

    def failing():
        yield from events[:3000]
        raise RecordingError("damaged")

    with pytest.raises(RecordingError, match="damaged"):
        spool_events(failing(), tmp_path / "other.part")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["events.part"]


def test_camera_events_check_the_joints_they_keep(tmp_path):
    """A bad joint sample fails the reading with the message of joint_states()."""
    path = tmp_path / "s.mcap"
    with RecordingWriter(path) as writer:
        for i in range(8):
            stamp = 1_000_000_000 + i * 1_000_000
            writer.write_image("/cam1/image_raw", stamp, np.zeros((4, 4), np.uint8))
            writer.write_joint_state("/stage/joint_states", stamp, ["cam1_pan", "cam1_tilt"],
                                     [math.nan if i == 5 else 0.1, 0.2])
    with pytest.raises(RecordingError) as plain:
        Recording(path).joint_states()
    with pytest.raises(RecordingError) as early:
        list(Recording(path, keep_joints=True).camera_events(centres))
    assert str(early.value) == str(plain.value) and "expected a finite position, got nan" in str(plain.value)
