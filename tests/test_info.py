"""``mocap info``: what a recording holds (mocaptools.info)."""

import math

import numpy as np
import pytest
from click.testing import CliRunner

from mocaptools.cli import main
from mocaptools.errors import RecordingError
from mocaptools.info import CameraSummary, JointSummary, SessionSummary, summarize
from mocaptools.recording import JointSeries, Recording


def test_summarize_describes_cameras_joints_and_attachments(capture_session):
    summary = summarize(capture_session.recording)
    recording = Recording(capture_session.recording)
    assert isinstance(summary, SessionSummary) and summary.kind == "capture"
    assert list(summary.cameras) == list(recording.cameras) == [f"cam{i}" for i in range(1, 7)]
    frames = {}
    for frame in recording.frames():
        frames.setdefault(frame.camera, []).append(frame)
    for cam_id, cam in summary.cameras.items():
        assert cam.topic == recording.cameras[cam_id] and cam.n_frames == len(frames[cam_id])
        assert (cam.first_ns, cam.last_ns) == (frames[cam_id][0].stamp_ns, frames[cam_id][-1].stamp_ns)
        assert (cam.height, cam.width) == frames[cam_id][0].image.shape
        assert cam.fps == pytest.approx(100.0, rel=0.05)          # the session's 100 fps
    states, commands = recording.joint_states(), recording.joint_commands()
    assert list(summary.joint_states) == list(states) and list(summary.joint_commands) == list(commands)
    for name, joint in summary.joint_states.items():
        assert joint.n_samples == len(states[name].t_ns) and joint.topic == states[name].topic
        assert joint.min_rad == states[name].position.min() and joint.max_rad == states[name].position.max()
    assert summary.attachments == {name: len(data) for name, data in recording.attachments.items()}
    assert summary.truncation is None and summary.size_bytes == capture_session.recording.stat().st_size
    stamps = [c.first_ns for c in summary.cameras.values()] + [c.last_ns for c in summary.cameras.values()]
    assert summary.duration_s == (max(stamps) - min(stamps)) / 1e9


def test_the_text_has_a_line_per_camera_and_joint(capture_session):
    summary = summarize(capture_session.recording)
    lines = str(summary).splitlines()
    assert lines[0].startswith(f"{capture_session.recording}: capture session, ")
    assert len(lines) == 1 + len(summary.cameras) + len(summary.joint_states) + len(summary.joint_commands) + 1
    assert any(" cam1_pan " in line and " measured " in line for line in lines)
    assert any(" cam1_pan " in line and " commanded " in line for line in lines)
    assert lines[-1].startswith("  attachments: ")


def test_rates_of_a_single_sample_or_frame_are_nan():
    assert math.isnan(CameraSummary("/c/image_raw", 1, 5, 5, 8, 6).fps)
    one = JointSummary.of(JointSeries(np.array([3], np.int64), np.array([0.5]), "/stage/joint_states"))
    assert one.n_samples == 1 and math.isnan(one.rate_hz) and one.min_rad == one.max_rad == 0.5
    two = JointSummary.of(JointSeries(np.array([0, 10**8], np.int64), np.array([0.0, -1.0]), "/j"))
    assert two.rate_hz == pytest.approx(10.0) and (two.min_rad, two.max_rad) == (-1.0, 0.0)


def test_a_missing_recording_is_an_error(tmp_path):
    with pytest.raises(RecordingError, match="none.mcap: no such recording"):
        summarize(tmp_path / "none.mcap")


def test_info_on_a_truncated_recording_says_what_was_lost(tmp_path, capture_session):
    data = capture_session.recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = CliRunner().invoke(main, ["info", str(cut)])
    assert result.exit_code == 0, result.output
    assert "damaged: truncated after byte" in result.output
    assert "capture session" in result.output
    assert cut.read_bytes() == data[: len(data) * 2 // 3]          # the input is never modified
    assert summarize(cut).truncation.startswith("truncated after byte")
