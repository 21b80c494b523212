"""The parallel first pass over a recording: the same time steps and blobs as one pass in one process."""

import numpy as np

from mocaptools.calibration import collect_blobs
from mocaptools.detection import detect_centres
from mocaptools.recording import Recording, joint_mapping
from mocaptools.rig import load_rig
from mocaptools.scanning import detected_steps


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
