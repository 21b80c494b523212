"""A whole calibration session: the fitted rig against the truth, its report and table, the
paper's baseline, the command line, and the errors of recordings that cannot be calibrated."""

import json
import math

import numpy as np
import pytest
from calibration_data import session_inputs
from click.testing import CliRunner

from mocaptools import calibration as cal
from mocaptools.cli import main
from mocaptools.calibration.correspondences import match_blobs, predict_control_points
from mocaptools.errors import CalibrationError
from mocaptools.recording import Recording, RecordingWriter
from mocaptools.rig import Rig, load_rig


@pytest.fixture(scope="module")
def inputs(calibration_session):
    """The session's nominal rig, control points and every camera's blobs."""
    return session_inputs(calibration_session.recording)


@pytest.fixture(scope="module")
def fitted(calibration_session):
    return cal.calibrate_recording(calibration_session.recording, workers=2)


def _angle_deg(a, b):
    return math.degrees(math.acos(np.clip(abs(np.dot(a, b)), -1, 1)))


def test_recovers_the_true_rig(fitted, calibration_session):
    truth = load_rig(calibration_session.true_rig)
    assert fitted.rig.ids == truth.ids == [f"cam{i}" for i in range(1, 7)]
    for true_cam in truth:
        cam = fitted.rig[true_cam.id]
        error = cal.model_error_px(true_cam, cam, n=5000)
        # a small session (60 frames a camera): looser than the 0.05 / 0.2 px of a full one
        assert np.median(error) < 0.1 and np.percentile(error, 99) < 0.6, true_cam.id
        assert abs(cam.intrinsics.fx / true_cam.intrinsics.fx - 1) < 2e-3
        assert _angle_deg(cam.stage.pan_axis.direction, true_cam.stage.pan_axis.direction) < 0.05
        assert _angle_deg(cam.stage.tilt_axis.direction, true_cam.stage.tilt_axis.direction) < 0.05
        assert np.linalg.norm(cam.stage.t_world_cam_home - true_cam.stage.t_world_cam_home) < 0.01
        fit = fitted.fits[true_cam.id]
        assert fit.rms_px < 0.1 and fit.n_observations > 100
        # the encoders' gains (fitted by default) and time offset (the stages move between poses)
        assert np.allclose(cam.joint_scale, true_cam.joint_scale, atol=5e-4), true_cam.id
        assert abs(cam.joint_time_offset_ns - true_cam.joint_time_offset_ns) < 0.3e6, true_cam.id
        # the fitted rig is far better than the nominal one it started from
        nominal = Rig.from_json(Recording(calibration_session.recording).attachments["rig.json"])[true_cam.id]
        assert np.median(cal.model_error_px(true_cam, nominal, n=2000)) > 100 * np.median(error)


def test_report_is_saved_in_the_rig_and_printed(fitted, tmp_path):
    path = tmp_path / "rig.json"
    fitted.rig.save(path)
    data = json.loads(path.read_text())
    report = data["cameras"][0]["calibration"]
    assert set(report) >= {"rms_px", "rms_mm", "observations", "rejected", "std", "warnings"}
    assert set(report["std"]) >= {"fx", "cx", "k1", "pan_axis_direction_deg", "tilt_axis_point_mm",
                                  "home_position_mm"}
    assert all(v > 0 for v in report["std"].values())
    assert load_rig(path).ids == fitted.rig.ids                       # still a valid rig file
    table = fitted.table()
    assert "rms px" in table and "cam3" in table


def test_paper_method_is_a_worse_baseline(calibration_session, fitted):
    paper = cal.calibrate_recording(calibration_session.recording, method="paper", workers=2)
    truth = load_rig(calibration_session.true_rig)
    for true_cam in truth:
        ours = np.median(cal.model_error_px(true_cam, fitted.rig[true_cam.id], n=2000))
        theirs = np.median(cal.model_error_px(true_cam, paper.rig[true_cam.id], n=2000))
        assert np.isfinite(theirs) and theirs > 10 * ours
        assert paper.rig[true_cam.id].extra["calibration"]["method"] == "paper"


def test_cli_calibrate_writes_rig_and_report(calibration_session, tmp_path):
    out, fig = tmp_path / "rig.json", tmp_path / "residuals.png"
    result = CliRunner().invoke(main, ["calibrate", str(calibration_session.recording), "-o", str(out),
                                       "--report", str(fig), "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert "rms px" in result.output and f"wrote {out}" in result.output
    stages = [line for line in result.output.splitlines() if line.startswith("stages: ")]
    assert len(stages) == 1 and [part.split()[0] for part in stages[0][8:].split(", ")] == \
        ["detection", "fit", "reflections"]
    assert "stage_s" not in out.read_text()                    # wall times vary: printed, not written
    assert load_rig(out).ids == [f"cam{i}" for i in range(1, 7)]
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and fig.stat().st_size > 10_000


def test_capture_session_has_no_control_points_in_view(capture_session, calibration_session, tmp_path):
    result = CliRunner().invoke(main, ["calibrate", str(capture_session.recording), "--points",
                                       str(calibration_session.truth), "-o", str(tmp_path / "rig.json")])
    assert result.exit_code == 1
    assert "error: " in result.output and "capture session" in result.output
    assert not (tmp_path / "rig.json").exists()


def test_capture_session_without_points_needs_points(capture_session, tmp_path):
    result = CliRunner().invoke(main, ["calibrate", str(capture_session.recording), "-o", str(tmp_path / "r.json")])
    assert result.exit_code == 1 and "control_points.csv" in result.output and "--points" in result.output


def test_missing_attachments_name_the_parameters(calibration_session, tmp_path):
    # the library names its parameters; the command line names its flags, with the same text
    bare = tmp_path / "bare.mcap"
    with RecordingWriter(bare) as writer:
        writer.write_joint_state("/stage/joint_states", 1_000_000_000, ["cam1_pan"], [0.0])
    with pytest.raises(CalibrationError, match=r"bare.mcap: has no rig.json attachment; "
                                               r"give the nominal rig with `rig_path`$") as info:
        cal.calibrate_recording(bare)
    assert info.value.naming({"rig_path": "--rig"}).endswith("give the nominal rig with --rig")
    with pytest.raises(CalibrationError, match=r"bare.mcap: has no control_points.csv attachment; "
                                               r"give the control points with `points_path`$"):
        cal.calibrate_recording(bare, rig_path=calibration_session.nominal_rig)
    result = CliRunner().invoke(main, ["calibrate", str(bare), "-o", str(tmp_path / "rig.json")])
    assert result.exit_code == 1
    assert f"error: {bare}: has no rig.json attachment; give the nominal rig with --rig\n" in result.output
    result = CliRunner().invoke(main, ["calibrate", str(bare), "--rig", str(calibration_session.nominal_rig),
                                       "-o", str(tmp_path / "rig.json")])
    assert result.exit_code == 1
    assert f"error: {bare}: has no control_points.csv attachment; give the control points with --points\n" \
        in result.output


def test_too_few_observations_names_the_camera_and_count(calibration_session, tmp_path):
    data = calibration_session.recording.read_bytes()
    short = tmp_path / "short.mcap"
    short.write_bytes(data[: len(data) // 12])                        # a few frames survive
    with pytest.raises(CalibrationError, match=r"cam\d: only \d+ control point observations matched in \d+ frames "
                                               r"\(need at least 30\)"):
        cal.calibrate_recording(short, rig_path=calibration_session.nominal_rig,
                                points_path=calibration_session.truth, workers=1)


def test_rig_must_match_the_recording(calibration_session, tmp_path):
    data = json.loads(calibration_session.nominal_rig.read_text())
    data["cameras"][0]["id"] = "cam7"
    data["cameras"][0]["image_topic"] = "/cam7/image_raw"
    data["cameras"][0]["pan_joint"], data["cameras"][0]["tilt_joint"] = "cam7_pan", "cam7_tilt"
    path = tmp_path / "other.json"
    path.write_text(json.dumps(data))
    result = CliRunner().invoke(main, ["calibrate", str(calibration_session.recording), "--rig", str(path),
                                       "-o", str(tmp_path / "rig.json")])
    assert result.exit_code == 1
    assert "do not match" in result.output and "cam7" in result.output


def test_no_warnings_about_what_a_good_session_determines(fitted):
    # a short session may leave the projection itself uncertain (it says so), but no parameter
    # it determines is named as undetermined: not the lens terms, the home rotation, the gains
    named = ("k1", "k2", "k3", "p1", "p2", "fx", "fy", "cx", "cy", "home_rotation")
    for fit in fitted.fits.values():
        assert not any(f"{name} is not determined" in w for w in fit.warnings for name in named), fit.warnings
        assert 0 < fit.std["projection_std_px"] < 0.5          # 60 frames a camera: tenths of a pixel
        assert set(fit.std) >= {"k1", "k2", "home_rotation_deg", "pan_scale"}     # still reported


def test_glints_and_hot_pixels_are_never_control_points(fitted, inputs, calibration_session):
    nominal, points, all_blobs = inputs
    truth = load_rig(calibration_session.true_rig)
    for true_cam in truth:
        frames = all_blobs[true_cam.id]
        fit_cam = fitted.rig[true_cam.id]
        matches = match_blobs(predict_control_points(fit_cam, frames, points.points_world), frames, 1.5)
        slow = frames.speeds_rad_s()[matches.frame] <= cal.FAST_RAD_S        # the frames the fit uses
        matches = matches.subset(slow)
        # every matched blob lies on its control point's true projection (true angles at its stamp)
        pan, tilt = frames.readings_at(true_cam.joint_time_offset_ns)
        angles = true_cam.joint_angles(pan[matches.frame], tilt[matches.frame])
        uv = true_cam.project(points.points_world[matches.point][:, None, :], *angles)[:, 0, :]
        assert np.percentile(np.linalg.norm(uv - matches.uv_px, axis=1), 99) < 0.5, true_cam.id


@pytest.mark.slow
def test_a_sweep_session_gives_the_encoder_time_offset(tmp_path):
    # passes at several speeds both ways tell the offset (an error growing with the speed) from
    # the home pose (a constant) and from backlash (a constant per direction)
    from mocaptools.simulation import simulate_calibration

    files = simulate_calibration(tmp_path, seed=5, fps=15.0, seconds=22.5, n_cameras=2, sweep=True)
    result = cal.calibrate_recording(files.recording, workers=2)
    truth = load_rig(files.true_rig)
    backlash = json.loads(files.truth_json.read_text())
    for true_cam in truth:
        fit = result.fits[true_cam.id]
        assert fit.model["time_offset"] == "fitted"
        assert abs(result.rig[true_cam.id].joint_time_offset_ns - true_cam.joint_time_offset_ns) < 0.15e6
        assert np.median(cal.model_error_px(true_cam, result.rig[true_cam.id], n=3000)) < 0.05
        # the backlash is a nuisance of the fit, reported: within a few thousandths of a degree of half the play
        half_play_deg = np.degrees(backlash["cameras"][true_cam.id]["backlash_rad"]) / 2
        assert np.all(np.abs(np.array(fit.model["backlash_deg"]) - half_play_deg) < 0.004)
