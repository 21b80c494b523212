"""One camera's fit (mocaptools.calibration.camerafit) on the blobs of the shared calibration session:
it converges from a poor nominal rig, fits the joint gains, and says what the data do not
determine."""

import dataclasses
import math

import numpy as np
import pytest
from calibration_data import session_inputs

from mocaptools.calibration import model_error_px
from mocaptools.calibration.camerafit import fit_camera
from mocaptools.calibration.correspondences import FrameBlobs
from mocaptools.errors import CalibrationError
from mocaptools.rig import load_rig


@pytest.fixture(scope="module")
def inputs(calibration_session):
    """The session's nominal rig, control points and every camera's blobs."""
    return session_inputs(calibration_session.recording)


def test_correspondences_are_found_despite_a_poor_nominal_rig(calibration_session, inputs):
    # perturb the nominal rig further: focal length 5 % off
    nominal, points, all_blobs = inputs
    cam = nominal["cam2"]
    intr = cam.intrinsics
    worse = cam.replace(intrinsics=type(intr)(intr.fx * 1.05, intr.fy * 1.05, intr.cx, intr.cy, intr.dist))
    fit = fit_camera(worse, all_blobs["cam2"], points)
    truth = load_rig(calibration_session.true_rig)["cam2"]
    assert np.median(model_error_px(truth, fit.camera, n=3000)) < 0.1


def test_warns_about_parameters_the_data_do_not_determine(calibration_session, inputs):
    nominal, points, all_blobs = inputs
    blobs = all_blobs["cam1"]
    # keep only the frames of a narrow band of tilt: the tilt axis is not determined
    keep = np.abs(blobs.tilt_rad - np.median(blobs.tilt_rad)) < math.radians(3)
    narrow = FrameBlobs("cam1", blobs.pan_rad[keep], blobs.tilt_rad[keep],
                        [b for b, k in zip(blobs.uv_px, keep) if k])
    fit = fit_camera(nominal["cam1"], narrow, points)
    assert any("tilt" in w for w in fit.warnings)
    assert any("cover only" in w and "tilt" in w for w in fit.warnings)


def test_joint_gains_are_fitted_by_default(calibration_session, inputs):
    nominal, points, all_blobs = inputs
    blobs = all_blobs["cam3"]
    # encoders that read 0.4 % low on pan and 0.3 % high on tilt (on top of the studio's own gains)
    pan_series, tilt_series = blobs.joints
    skewed = dataclasses.replace(
        blobs, pan_rad=blobs.pan_rad / 1.004, tilt_rad=blobs.tilt_rad / 0.997,
        joints=(dataclasses.replace(pan_series, position=pan_series.position / 1.004),
                dataclasses.replace(tilt_series, position=tilt_series.position / 0.997)))
    fit = fit_camera(nominal["cam3"], skewed, points)
    truth = load_rig(calibration_session.true_rig)["cam3"]
    true_pan, true_tilt = truth.joint_scale
    pan_gain, tilt_gain = fit.camera.joint_scale
    assert abs(pan_gain - 1.004 * true_pan) < 5e-4 and abs(tilt_gain - 0.997 * true_tilt) < 5e-4
    assert "pan_scale" in fit.std and fit.std["pan_scale"] < 3e-4
    # on the skewed readings it predicts what the true camera sees at the true angles
    skewed_truth = truth.replace(joint_scale=(1.004 * true_pan, 0.997 * true_tilt))
    assert np.median(model_error_px(skewed_truth, fit.camera, n=3000)) < 0.1
    # without the gains the same session is far worse: they are the error that matters
    held = fit_camera(nominal["cam3"], skewed, points, fit_scale=False)
    assert np.median(model_error_px(skewed_truth, held.camera, n=3000)) > \
        3 * np.median(model_error_px(skewed_truth, fit.camera, n=3000))


def test_position_off_by_5_cm_still_converges(calibration_session, inputs):
    nominal, points, all_blobs = inputs
    cam = nominal["cam1"]
    st = cam.stage
    moved = cam.replace(stage=type(st)(st.pan_axis, st.tilt_axis, st.R_world_cam_home,
                                       st.t_world_cam_home + np.array([0.03, -0.03, 0.025])))
    blobs = all_blobs["cam1"]
    fit = fit_camera(moved, blobs, points)
    truth = load_rig(calibration_session.true_rig)["cam1"]
    assert np.median(model_error_px(truth, fit.camera, n=3000)) < 0.1


def test_no_control_point_in_view_is_an_error(inputs):
    nominal, points, all_blobs = inputs
    blobs = all_blobs["cam2"]
    empty = FrameBlobs("cam2", blobs.pan_rad, blobs.tilt_rad, [np.zeros((0, 2))] * len(blobs))
    with pytest.raises(CalibrationError, match=r"cam2: only 0 control point observations matched in \d+ frames "
                                               r"\(need at least 30\): no control point is in view"):
        fit_camera(nominal["cam2"], empty, points)
    with pytest.raises(ValueError, match=r"Expected lens_terms in \(5, 8, 12, 14\), got 6"):
        fit_camera(nominal["cam2"], blobs, points, lens_terms=6)
