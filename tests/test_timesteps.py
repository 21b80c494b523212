"""Tests of mocaptools.timesteps (through Recording.steps and directly): frames grouped
by stamp, stage angles interpolated and mapped through the encoder model, bounded buffers."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mocaptools.errors import RecordingError
from mocaptools.recording import CameraJoints, Recording, joint_mapping
from mocaptools.timesteps import StepAssembler, check_joint_sample, frame_is_new, warn_repeated
from recording_sessions import PERIOD_NS, Cam, angle, write_rig_session
from recording_sessions import rng  # noqa: F401 - a fixture


# ----------------------------------------------------------------------------- steps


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
    with caplog.at_level(logging.WARNING, logger="mocaptools.timesteps"):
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


# ----------------------------------------------------------------------------- the joint mapping

RIG_ENTRY = {"id": "cam1", "width": 8, "height": 6,
             "intrinsics": {"fx": 10.0, "fy": 10.0, "cx": 3.5, "cy": 2.5, "dist": [0.0] * 12},
             "R_world_cam_home": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t_world_cam_home": [0.0, 0.0, 2.8],
             "pan_axis": {"direction": [0, 0, 1], "point": [0.0, 0.0, 2.9]},
             "tilt_axis": {"direction": [1, 0, 0], "point": [0.0, 0.0, 2.85]},
             "pan_joint": "p1", "tilt_joint": "t1",
             "joint_scale": [1.004, 0.996], "joint_time_offset_ns": -250_000,
             "joint_harmonics": {"pan": [[1, 2.5e-4, -1.25e-4], [2, 3e-5, 4e-5]], "tilt": [[1, -4e-4, 1e-4]]}}


def rig_of(*entries):
    from mocaptools.rig import Rig

    return Rig.from_dict({"format": "mocaptools-rig", "version": 1, "cameras": list(entries)})


def test_camera_joints_of_a_rig_camera_and_its_raw_readings():
    rig = rig_of(RIG_ENTRY, {**RIG_ENTRY, "id": "cam2", "pan_joint": "p2", "tilt_joint": "t2",
                             "joint_harmonics": {}, "joint_time_offset_ns": 7})
    cam1, cam2 = joint_mapping(rig)
    assert cam1 == CameraJoints("cam1", "/cam1/image_raw", "p1", "t1", (1.004, 0.996), -250_000,
                                ((1.0, 2.5e-4, -1.25e-4), (2.0, 3e-5, 4e-5)), ((1.0, -4e-4, 1e-4),))
    assert (cam2.pan_harmonics, cam2.tilt_harmonics, cam2.joint_time_offset_ns) == ((), (), 7)
    assert CameraJoints.of(cam1) is cam1
    raw = joint_mapping(rig, raw=True)
    assert raw == [cam1.raw(), cam2.raw()]
    assert raw[0] == CameraJoints("cam1", "/cam1/image_raw", "p1", "t1", (1.0, 1.0), -250_000)
    assert joint_mapping([Cam("cam9")]) == [CameraJoints("cam9", "/cam9/image_raw", "cam9_pan", "cam9_tilt")]


def test_camera_joints_errors():
    with pytest.raises(RecordingError, match=r"Expected cameras with id, image_topic, pan_joint, tilt_joint, "
                                             r"joint_scale and joint_time_offset_ns, got 'cam1': .*joint_scale"):
        CameraJoints.of("cam1")
    with pytest.raises(RecordingError, match=r"camera 'cam1': expected joint_scale of 2 values \(pan, tilt\), got 3"):
        CameraJoints.of(Cam("cam1", joint_scale=(1.0, 1.0, 1.0)))
    with pytest.raises(RecordingError, match=r"camera 'cam1': expected joint_scale of 2 values \(pan, tilt\), got 1"):
        CameraJoints("cam1", "/cam1/image_raw", "p", "t", joint_scale=(1.0,))
    with pytest.raises(RecordingError, match=r"cameras 'cam1' and 'cam2' share the image topic '/cam1/image_raw'"):
        StepAssembler(Path("s.mcap"), [CameraJoints("cam1", "/cam1/image_raw", "p1", "t1"),
                                       CameraJoints("cam2", "/cam1/image_raw", "p2", "t2")])


def test_steps_give_raw_readings_with_the_raw_mapping(tmp_path, rng):
    """The raw mapping reads the joints at the stamp plus the time offset, with no gains or harmonics:
    what calibration and refinement fit the encoder model to."""
    path = tmp_path / "s.mcap"
    write_rig_session(path, rng, cameras=("cam1",), joint_names=["p1", "t1"], joint_rate=777)
    rig = rig_of(RIG_ENTRY)
    mapped = [s.frames["cam1"] for s in Recording(path).steps(list(rig))]
    raw = [s.frames["cam1"] for s in Recording(path).steps(joint_mapping(rig, raw=True))]
    assert len(raw) == len(mapped) > 10
    q = np.array([f.stamp_ns for f in raw]) - 250_000
    np.testing.assert_allclose([f.pan_rad for f in raw], angle("p1", q), rtol=0, atol=1e-12)
    np.testing.assert_allclose([f.tilt_rad for f in raw], angle("t1", q), rtol=0, atol=1e-12)
    pan, tilt = rig["cam1"].joint_angles(np.array([f.pan_rad for f in raw]), np.array([f.tilt_rad for f in raw]))
    np.testing.assert_allclose([f.pan_rad for f in mapped], pan, rtol=0, atol=1e-12)
    np.testing.assert_allclose([f.tilt_rad for f in mapped], tilt, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- the assembler alone


def joint_events(names, t_ns):
    return [("/stage/joint_states", int(t), names, tuple(float(angle(n, t)) for n in names)) for t in t_ns]


def frame_event(cam, stamp, data=None):
    return (f"/{cam}/image_raw", stamp, None, data if data is not None else stamp)


def test_step_assembler_groups_events_without_a_file():
    cams = joint_mapping([Cam("cam1"), Cam("cam2", joint_scale=(2.0, 1.0), joint_time_offset_ns=1_000_000)])
    t0 = 10_000_000_000
    joints = joint_events(["cam1_pan", "cam1_tilt", "cam2_pan", "cam2_tilt"], range(t0, t0 + 60_000_000, 1_000_000))
    frames = [frame_event(c, t0 + 5_000_000 + i * PERIOD_NS + k * 10_000)
              for i in range(10) for k, c in enumerate(("cam2", "cam1"))]
    events = sorted(joints + frames, key=lambda e: e[1])
    assembler = StepAssembler(Path("s.mcap"), cams)
    steps = list(assembler.assemble(events))
    assert [s.index for s in steps] == list(range(10))
    for i, step in enumerate(steps):
        assert list(step.frames) == ["cam1", "cam2"]          # in the order of the mapping
        f1, f2 = step.frames["cam1"], step.frames["cam2"]
        assert f1.stamp_ns == t0 + 5_000_000 + i * PERIOD_NS + 10_000 and f1.data == f1.stamp_ns
        assert f1.image is None
        assert f1.pan_rad == pytest.approx(float(angle("cam1_pan", f1.stamp_ns)), rel=1e-12)
        assert f2.pan_rad == pytest.approx(2.0 * float(angle("cam2_pan", f2.stamp_ns + 1_000_000)), rel=1e-12)
        assert step.stamp_ns == (f1.stamp_ns + f2.stamp_ns) // 2
    assert assembler.stats["max_frames_held"] >= 2
    window = list(StepAssembler(Path("s.mcap"), cams).assemble(events, start_ns=frames[4][1], end_ns=frames[9][1]))
    assert [s.stamp_ns for s in window] == [s.stamp_ns for s in steps[2:5]]
    assert list(StepAssembler(Path("s.mcap"), []).assemble(events)) == []


def test_step_assembler_errors_name_the_file():
    cams = joint_mapping([Cam("cam1")])
    t0 = 10_000_000_000
    joints = joint_events(["cam1_pan", "cam1_tilt"], range(t0, t0 + 20_000_000, 1_000_000))
    with pytest.raises(RecordingError, match=r"s\.mcap: camera 'cam1' has no image topic in the recording "
                                             r"\(expected '/cam1/image_raw'\)"):
        list(StepAssembler(Path("s.mcap"), cams).assemble(joints, require_topics=True))
    assert list(StepAssembler(Path("s.mcap"), cams).assemble(joints)) == []
    frames = [frame_event("cam1", t0 + 20_000_000 + i * 1000) for i in range(5)]
    with pytest.raises(RecordingError, match=r"s\.mcap: more than 3 frames wait at once for the joint states"):
        list(StepAssembler(Path("s.mcap"), cams, max_frames_held=3).assemble(joints[:3] + frames))
    backwards = [frame_event("cam1", t0 + 5_000_000), frame_event("cam1", t0 + 4_000_000)]
    with pytest.raises(RecordingError, match=r"s\.mcap: topic '/cam1/image_raw': stamps go backwards: "
                                             r"10005000000 ns, then 10004000000 ns"):
        list(StepAssembler(Path("s.mcap"), cams).assemble(joints[:8] + backwards))


def test_stamp_rules_within_a_topic(caplog):
    last, repeated = {}, {}
    assert frame_is_new("f: topic 'a'", "a", 5, last, repeated, "a")
    assert not frame_is_new("f: topic 'a'", "a", 5, last, repeated, "a")
    assert frame_is_new("f: topic 'a'", "a", 6, last, repeated, "a") and repeated == {"a": 1}
    with pytest.raises(RecordingError, match=r"f: topic 'a': stamps go backwards: 6 ns, then 4 ns"):
        frame_is_new("f: topic 'a'", "a", 4, last, repeated, "a")
    with caplog.at_level(logging.WARNING, logger="mocaptools.timesteps"):
        warn_repeated(Path("f.mcap"), repeated)
        warn_repeated(Path("f.mcap"), {})
    assert [r.getMessage() for r in caplog.records] == [
        "f.mcap: skipped 1 frames repeating the stamp of the frame before them (duplicates): 1 on 'a'"]
    seen = {}
    check_joint_sample("w", "j", 3, 0.5, seen)
    check_joint_sample("w", "j", 3, 0.25, seen)          # a repeated stamp: the later sample is kept
    with pytest.raises(RecordingError, match=r"w: joint 'j': stamps go backwards: 3 ns, then 2 ns"):
        check_joint_sample("w", "j", 2, 0.0, seen)
    with pytest.raises(RecordingError, match=r"w: joint 'k': expected a finite position, got nan"):
        check_joint_sample("w", "k", 9, math.nan, seen)
