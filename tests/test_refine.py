"""mocap refine: joint time offsets and gains from capture sessions, against the simulator's truth."""

import hashlib
import json

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from mocaptools.cli import main
from mocaptools.errors import CalibrationError, RecordingError, RigError
from mocaptools.recording import RecordingWriter
from mocaptools.refine import refine_recording
from mocaptools.rig import Rig, load_rig
from mocaptools.simulation import Realism, simulate_capture

# what the input rig gets wrong, per camera: joint time offset (ns) and gain factors (pan, tilt)
OFFSET_ERRORS_NS = {"cam1": 1_500_000, "cam2": -2_000_000, "cam3": 1_000_000, "cam4": -2_000_000,
                    "cam5": 500_000, "cam6": 2_000_000}
GAIN_ERRORS = {"cam1": (1.002, 1.0), "cam2": (1.0, 0.998), "cam3": (1.002, 1.002), "cam4": (0.999, 1.0),
               "cam5": (1.0, 1.0), "cam6": (1.001, 0.999)}
# what refine guarantees on the 1.5 s, 100 fps ideal capture below: errors measured up to 0.24 ms
# and 8e-5 (the standard deviations there are 0.04-0.07 ms and 1e-5 - 4e-5)
OFFSET_TOLERANCE_NS = 400_000
GAIN_TOLERANCE = 2e-4


def _wrong(truth: Rig) -> Rig:
    return Rig(tuple(cam.replace(joint_time_offset_ns=cam.joint_time_offset_ns + OFFSET_ERRORS_NS[cam.id],
                                 joint_scale=tuple(s * g for s, g in zip(cam.joint_scale, GAIN_ERRORS[cam.id])))
                     for cam in truth), truth.extra)


def _sha(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _copy(src, dst, *, kind=None, attach=None, joints=True, seconds=0.3):
    """The first ``seconds`` of a recording, with its session kind changed, an attachment added or its
    joint states left out."""
    with open(src, "rb") as f, RecordingWriter(dst, compression="none") as out:
        reader = make_reader(f)
        for record in reader.iter_metadata():
            data = dict(record.metadata)
            if kind is not None and record.name == "session":
                data["kind"] = kind
            out.add_metadata(record.name, data)
        for attachment in reader.iter_attachments():
            out.attach(attachment.name, attachment.data, attachment.media_type)
        if attach is not None:
            out.attach(*attach)
        start = None
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            start = message.log_time if start is None else start
            if message.log_time - start > seconds * 1e9:
                break
            if joints or not channel.topic.endswith("joint_states"):
                out.write_message(channel.topic, schema.name, message.data, message.log_time)
    return dst


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """1.5 s at 100 fps, ideal encoders (offset 0, gains 1), the stages tracking."""
    out = tmp_path_factory.mktemp("refine_capture")
    return simulate_capture(out, seed=1, fps=100.0, seconds=1.5, realism=Realism.ideal())


@pytest.fixture(scope="module")
def broken(capture, tmp_path_factory):
    """Copies of the capture's start: a calibration session, one with control points, one without joint states."""
    out = tmp_path_factory.mktemp("refine_broken")
    return {"calibration kind": _copy(capture.recording, out / "kind.mcap", kind="calibration"),
            "control points": _copy(capture.recording, out / "points.mcap",
                                    attach=("control_points.csv", b"id,x,y,z\n", "text/csv")),
            "no joint states": _copy(capture.recording, out / "nojoints.mcap", joints=False)}


@pytest.fixture(scope="module")
def wrong_rig(capture, tmp_path_factory):
    path = tmp_path_factory.mktemp("refine_rig") / "wrong_rig.json"
    _wrong(load_rig(capture.true_rig)).save(path)
    return path


@pytest.fixture(scope="module")
def refined(capture, wrong_rig):
    return refine_recording(capture.recording, load_rig(wrong_rig))


def test_recovers_offsets_and_gains(refined, capture):
    truth = load_rig(capture.true_rig)
    for cam in refined.rig:
        true = truth[cam.id]
        assert abs(cam.joint_time_offset_ns - true.joint_time_offset_ns) < OFFSET_TOLERANCE_NS, cam.id
        assert np.allclose(cam.joint_scale, true.joint_scale, atol=GAIN_TOLERANCE, rtol=0), cam.id
        report = refined.cameras[cam.id]
        assert report.determined["offset"] and report.determined["pan_scale"] and report.determined["tilt_scale"]
        assert report.offset_std_ns < OFFSET_TOLERANCE_NS / 3
        assert report.rms_px_after < 0.5 * report.rms_px_before and report.rms_px_after < 0.05
        assert report.views > 500
    # everything refine does not determine is the input's
    wrong = _wrong(truth)
    for cam, before in zip(refined.rig, wrong):
        for axis in ("pan_axis", "tilt_axis"):
            for key in ("direction", "point"):
                assert np.array_equal(getattr(getattr(cam.stage, axis), key), getattr(getattr(before.stage, axis), key))
        assert np.array_equal(cam.stage.R_world_cam_home, before.stage.R_world_cam_home)
        assert np.array_equal(cam.stage.t_world_cam_home, before.stage.t_world_cam_home)
        assert cam.intrinsics.fx == before.intrinsics.fx and np.array_equal(cam.intrinsics.dist, before.intrinsics.dist)
        assert cam.joint_harmonics == before.joint_harmonics


def test_report_is_stored_in_the_rig_and_printed(refined, capture, tmp_path):
    path = tmp_path / "refined.json"
    refined.rig.save(path)
    data = json.loads(path.read_text())
    for entry in data["cameras"]:
        block = entry["calibration"]["refine"]
        assert set(block) >= {"recording", "offset_ns", "offset_std_ns", "joint_scale", "joint_scale_std",
                              "axis_correction_deg", "rms_px_before", "rms_px_after", "views", "determined",
                              "warnings"}
        assert block["offset_ns"] == entry["joint_time_offset_ns"] and block["joint_scale"] == entry["joint_scale"]
        assert block["recording"] == str(capture.recording)
    assert load_rig(path).ids == refined.rig.ids
    table = refined.table()
    assert "offset ms" in table and "cam6" in table


def test_existing_calibration_report_and_unknown_keys_are_kept(capture, wrong_rig, tmp_path):
    data = json.loads(open(wrong_rig).read())
    data["site"] = "studio A"
    for entry in data["cameras"]:
        entry["calibration"] = {"rms_px": 0.02, "method": "ours"}
        entry["serial"] = "SN-" + entry["id"]
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(data))
    out = tmp_path / "refined.json"
    result = CliRunner().invoke(main, ["refine", str(capture.recording), "--rig", str(path), "-o", str(out),
                                       "--max-steps", "60"])
    assert result.exit_code == 0, result.output
    refined = json.loads(out.read_text())
    assert refined["site"] == "studio A"
    for entry in refined["cameras"]:
        assert entry["serial"] == "SN-" + entry["id"]
        assert entry["calibration"]["rms_px"] == 0.02 and entry["calibration"]["method"] == "ours"
        assert "refine" in entry["calibration"]
    assert "wrote" in result.output and "offset ms" in result.output


def test_fixed_stages_determine_no_offset(tmp_path, wrong_rig):
    session = simulate_capture(tmp_path / "fixed", seed=1, fps=100.0, seconds=1.0, fixed=True,
                               realism=Realism.ideal())
    out = tmp_path / "refined.json"
    result = CliRunner().invoke(main, ["refine", str(session.recording), "--rig", str(wrong_rig), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "not determined" in result.output
    wrong, refined = load_rig(wrong_rig), load_rig(out)
    for cam in refined:
        assert cam.joint_time_offset_ns == wrong[cam.id].joint_time_offset_ns
        assert cam.joint_scale == wrong[cam.id].joint_scale
        block = cam.extra["calibration"]["refine"]
        assert not block["determined"]["offset"] and block["warnings"]


def _run_error(args):
    result = CliRunner().invoke(main, args)
    lines = [line for line in result.stderr.splitlines() if line.strip()] if result.stderr else []
    return result, lines


@pytest.mark.parametrize("case", ["calibration kind", "control points", "missing camera", "no joint states",
                                  "no markers"])
def test_errors_through_the_cli(case, capture, broken, wrong_rig, tmp_path):
    recording, rig_path = broken.get(case, capture.recording), wrong_rig
    expected = {"calibration kind": "calibration session", "control points": "calibration session",
                "missing camera": "cam9", "no joint states": "joint", "no markers": "markers"}[case]
    if case in ("missing camera", "no markers"):
        data = json.loads(open(wrong_rig).read())
        if case == "missing camera":
            data["cameras"][2].update(id="cam9", image_topic="/cam9/image_raw")
        else:       # two of the six cameras: no marker is seen by three of them
            data["cameras"] = data["cameras"][:2]
        rig_path = tmp_path / "rig.json"
        rig_path.write_text(json.dumps(data))
    out = tmp_path / "refined.json"
    result, lines = _run_error(["refine", str(recording), "--rig", str(rig_path), "-o", str(out)])
    assert result.exit_code == 1, result.output
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert "Traceback" not in result.output
    assert not out.exists() and not list(tmp_path.glob(".refined.json.*"))


def test_error_types(capture, broken, wrong_rig):
    rig = load_rig(wrong_rig)
    with pytest.raises(CalibrationError, match="expected a capture session"):
        refine_recording(broken["calibration kind"], rig)
    with pytest.raises(RigError, match="cam9"):
        refine_recording(capture.recording, Rig((rig["cam1"].replace(id="cam9", image_topic="/cam9/image_raw"),)))
    with pytest.raises(RecordingError, match="joint"):
        refine_recording(broken["no joint states"], rig)
    with pytest.raises(CalibrationError, match="markers"):
        refine_recording(capture.recording, rig.select(["cam1", "cam2"]))


def test_truncated_capture_is_refined_from_its_complete_part(capture, wrong_rig, tmp_path):
    data = open(capture.recording, "rb").read()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    out = tmp_path / "refined.json"
    result = CliRunner().invoke(main, ["refine", str(cut), "--rig", str(wrong_rig), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "warning:" in result.output and "truncated" in result.output
    refined, truth = load_rig(out), load_rig(capture.true_rig)
    for cam in refined:
        assert abs(cam.joint_time_offset_ns - truth[cam.id].joint_time_offset_ns) < 2 * OFFSET_TOLERANCE_NS
        block = cam.extra["calibration"]["refine"]
        assert any("truncated" in w for w in block["warnings"])


def test_inputs_are_unchanged(capture, wrong_rig, tmp_path):
    before = _sha(capture.recording), _sha(wrong_rig)
    out = tmp_path / "refined.json"
    result = CliRunner().invoke(main, ["refine", str(capture.recording), "--rig", str(wrong_rig), "-o", str(out),
                                       "--max-steps", "60"])
    assert result.exit_code == 0, result.output
    assert (_sha(capture.recording), _sha(wrong_rig)) == before


def test_help():
    result = CliRunner().invoke(main, ["refine", "--help"])
    assert result.exit_code == 0
    assert "joint_time_offset_ns" in result.output and "--rig" in result.output and "-o" in result.output


@pytest.mark.slow
def test_realistic_capture_against_the_truth(tmp_path):
    # realistic encoders: true offsets 0.5-3 ms, gains off by 0.1-0.3 %, harmonics (in the rig given) and
    # backlash (which no rig can hold); a 4 s capture at 50 fps determines offsets to some 0.1-0.7 ms
    # (10 s at 262 fps: 0.06 ms), gains to some 5e-4
    session = simulate_capture(tmp_path / "real", seed=1, fps=50.0, seconds=4.0)
    truth = load_rig(session.true_rig)
    rig = Rig(tuple(cam.replace(joint_time_offset_ns=0, joint_scale=(1.0, 1.0)) for cam in truth), truth.extra)
    result = refine_recording(session.recording, rig)
    for cam in result.rig:
        true = truth[cam.id]
        assert abs(cam.joint_time_offset_ns - true.joint_time_offset_ns) < 1_000_000, cam.id
        assert np.allclose(cam.joint_scale, true.joint_scale, atol=1e-3, rtol=0), cam.id
        assert result.cameras[cam.id].rms_px_after < 0.3 * result.cameras[cam.id].rms_px_before
