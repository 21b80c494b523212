import dataclasses
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from mocaptools import calibration as cal
from mocaptools.cli import main
from mocaptools.controlpoints import load_control_points, parse_control_points
from mocaptools.errors import CalibrationError, ControlPointsError
from mocaptools.recording import Recording
from mocaptools.rig import Rig, load_rig


@pytest.fixture(scope="module")
def inputs(calibration_session):
    """The session's nominal rig, control points and every camera's blobs."""
    recording = Recording(calibration_session.recording)
    nominal = Rig.from_json(recording.attachments["rig.json"])
    points = parse_control_points(recording.attachments["control_points.csv"])
    return nominal, points, cal.collect_blobs(recording, nominal)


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


def test_correspondences_are_found_despite_a_poor_nominal_rig(calibration_session, inputs):
    # perturb the nominal rig further: focal length 5 % off
    nominal, points, all_blobs = inputs
    cam = nominal["cam2"]
    intr = cam.intrinsics
    worse = cam.replace(intrinsics=type(intr)(intr.fx * 1.05, intr.fy * 1.05, intr.cx, intr.cy, intr.dist))
    fit = cal.fit_camera(worse, all_blobs["cam2"], points)
    truth = load_rig(calibration_session.true_rig)["cam2"]
    assert np.median(cal.model_error_px(truth, fit.camera, n=3000)) < 0.1


def test_warns_about_parameters_the_data_do_not_determine(calibration_session, inputs):
    nominal, points, all_blobs = inputs
    blobs = all_blobs["cam1"]
    # keep only the frames of a narrow band of tilt: the tilt axis is not determined
    keep = np.abs(blobs.tilt_rad - np.median(blobs.tilt_rad)) < math.radians(3)
    narrow = cal.FrameBlobs("cam1", blobs.pan_rad[keep], blobs.tilt_rad[keep],
                            [b for b, k in zip(blobs.uv_px, keep) if k])
    fit = cal.fit_camera(nominal["cam1"], narrow, points)
    assert any("tilt" in w for w in fit.warnings)
    assert any("cover only" in w and "tilt" in w for w in fit.warnings)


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


@pytest.mark.parametrize("text, match", [
    ("id,x,y\nA,1,2\n", "expected a header with id,x,y,z"),
    ("id,x,y,z\nA,1,2,zz\n", "line 2: expected numbers"),
    ("id,x,y,z\nA,1,2,3\nA,1,2,3\n", "line 3: id 'A' appears twice"),
    ("id,x,y,z\n", "no control points"),
    ("id,x,y,z\nA,1,2,nan\n", "not finite"),
])
def test_control_point_errors(text, match):
    with pytest.raises(ControlPointsError, match=match):
        parse_control_points(text, "points.csv")


def test_control_points_ignore_unknown_columns(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("note,id,z,y,x\nfloor,P1,0.0,2.0,1.0\n")
    points = load_control_points(path)
    assert points.ids == ("P1",) and points.points_world.tolist() == [[1.0, 2.0, 0.0]]
    with pytest.raises(ControlPointsError, match="cannot read control points"):
        load_control_points(tmp_path / "missing.csv")


def test_joint_gains_are_fitted_by_default(calibration_session, inputs):
    nominal, points, all_blobs = inputs
    blobs = all_blobs["cam3"]
    # encoders that read 0.4 % low on pan and 0.3 % high on tilt (on top of the studio's own gains)
    pan_series, tilt_series = blobs.joints
    skewed = dataclasses.replace(
        blobs, pan_rad=blobs.pan_rad / 1.004, tilt_rad=blobs.tilt_rad / 0.997,
        joints=(dataclasses.replace(pan_series, position=pan_series.position / 1.004),
                dataclasses.replace(tilt_series, position=tilt_series.position / 0.997)))
    fit = cal.fit_camera(nominal["cam3"], skewed, points)
    truth = load_rig(calibration_session.true_rig)["cam3"]
    true_pan, true_tilt = truth.joint_scale
    pan_gain, tilt_gain = fit.camera.joint_scale
    assert abs(pan_gain - 1.004 * true_pan) < 5e-4 and abs(tilt_gain - 0.997 * true_tilt) < 5e-4
    assert "pan_scale" in fit.std and fit.std["pan_scale"] < 3e-4
    # on the skewed readings it predicts what the true camera sees at the true angles
    skewed_truth = truth.replace(joint_scale=(1.004 * true_pan, 0.997 * true_tilt))
    assert np.median(cal.model_error_px(skewed_truth, fit.camera, n=3000)) < 0.1
    # without the gains the same session is far worse: they are the error that matters
    held = cal.fit_camera(nominal["cam3"], skewed, points, fit_scale=False)
    assert np.median(cal.model_error_px(skewed_truth, held.camera, n=3000)) > \
        3 * np.median(cal.model_error_px(skewed_truth, fit.camera, n=3000))


def test_position_off_by_5_cm_still_converges(calibration_session, inputs):
    nominal, points, all_blobs = inputs
    cam = nominal["cam1"]
    st = cam.stage
    moved = cam.replace(stage=type(st)(st.pan_axis, st.tilt_axis, st.R_world_cam_home,
                                       st.t_world_cam_home + np.array([0.03, -0.03, 0.025])))
    blobs = all_blobs["cam1"]
    fit = cal.fit_camera(moved, blobs, points)
    truth = load_rig(calibration_session.true_rig)["cam1"]
    assert np.median(cal.model_error_px(truth, fit.camera, n=3000)) < 0.1


# -- the model the session determines: lens terms, harmonics, time offset -------------------

def _synthetic_blobs(cam, points_world, n_poses=200, noise_px=0.02, seed=0):
    """Exact projections of the control points, with noise, at a grid of held poses."""
    from mocaptools.simulation import calibration_grid

    rng = np.random.default_rng(seed)
    pan, tilt = calibration_grid(n_poses)
    pan, tilt = pan * 0.98, tilt * 0.98
    uv, seen = cam.sees(points_world, *cam.joint_angles(pan, tilt), margin_px=2.0)
    frames = [uv[f][seen[f]] + rng.normal(0, noise_px, (int(seen[f].sum()), 2)) for f in range(len(pan))]
    return cal.FrameBlobs(cam.id, pan, tilt, frames)


@pytest.fixture(scope="module")
def synthetic_studio():
    from mocaptools.controlpoints import ControlPoints
    from mocaptools.simulation import make_studio

    studio = make_studio(3)
    return studio, ControlPoints(studio.control_ids, studio.control_points_world)


def test_the_lens_model_is_the_richest_the_session_determines(synthetic_studio):
    studio, points = synthetic_studio
    true, nominal = studio.true_rig["cam5"], studio.nominal_rig["cam5"]
    assert len(true.intrinsics.dist) == 12                        # the realistic studio's lens
    blobs = _synthetic_blobs(true, points.points_world)
    fit = cal.fit_camera(nominal, blobs, points)
    assert fit.model["lens_terms"] == 12 and len(fit.camera.intrinsics.dist) == 12
    assert fit.model["delta_bic"]["5 terms"] > 10                 # and the report says why
    error = cal.model_error_px(true, fit.camera, n=5000)
    assert np.median(error) < 0.01 and np.percentile(error, 99) < 0.03
    five = cal.fit_camera(nominal, blobs, points, lens_terms=5)
    assert np.percentile(cal.model_error_px(true, five.camera, n=5000), 99) > 1.25 * np.percentile(error, 99)
    assert fit.warnings == []                                     # nothing here is undetermined


def test_a_five_term_lens_stays_five_terms(synthetic_studio):
    studio, points = synthetic_studio
    true = studio.true_rig["cam2"]
    intr = true.intrinsics
    five = true.replace(intrinsics=type(intr)(intr.fx, intr.fy, intr.cx, intr.cy, intr.dist[:5]))
    fit = cal.fit_camera(studio.nominal_rig["cam2"], _synthetic_blobs(five, points.points_world), points)
    assert fit.model["lens_terms"] == 5 and not fit.model["joint_harmonics"]


def test_encoder_harmonics_are_fitted_when_they_matter(synthetic_studio):
    studio, points = synthetic_studio
    true = studio.true_rig["cam4"].replace(joint_harmonics={"pan": [[1, 4e-4, -6e-4]], "tilt": []})
    blobs = _synthetic_blobs(true, points.points_world, n_poses=300)
    fit = cal.fit_camera(studio.nominal_rig["cam4"], blobs, points)
    assert fit.model["joint_harmonics"]
    error = cal.model_error_px(true, fit.camera, n=5000)
    assert np.median(error) < 0.02 and np.percentile(error, 99) < 0.2   # the camera sees little beyond +-50 deg
    (k, c, _), = fit.camera.joint_harmonics["pan"]
    assert k == 1 and abs(c - 4e-4) < 1e-4                  # (the sine part trades against the gain)
    without = cal.fit_camera(studio.nominal_rig["cam4"], blobs, points, harmonics=False)
    assert np.median(cal.model_error_px(true, without.camera, n=5000)) > 2 * np.median(error)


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
        matches = cal._match(cal._predict(fit_cam, frames, points.points_world), frames, 1.5)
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


def test_standard_deviations_match_the_scatter_of_the_errors(synthetic_studio):
    # the covariance is honest: where the model is the true one, the true errors are within a few
    # standard deviations, over several noise draws
    studio, points = synthetic_studio
    true, nominal = studio.true_rig["cam1"], studio.nominal_rig["cam1"]
    for seed in (1, 2):
        blobs = _synthetic_blobs(true, points.points_world, n_poses=120, noise_px=0.05, seed=seed)
        fit = cal.fit_camera(nominal, blobs, points, lens_terms=12, harmonics=False)
        cam, std = fit.camera, fit.std
        assert abs(cam.intrinsics.fx - true.intrinsics.fx) < 5 * std["fx"]
        assert abs(cam.intrinsics.cx - true.intrinsics.cx) < 5 * std["cx"]
        for i, (a, b) in enumerate(zip(cam.joint_scale, true.joint_scale)):
            assert abs(a - b) < 5 * std[("pan_scale", "tilt_scale")[i]]
