"""refine_model: the joint readings, angles and axis directions of refine's parameters, against exact values."""

import numpy as np
import pytest

from mocaptools.refine.model import AXES, COLUMNS, N_PARAMS, PARAMETERS, StageModel, rms_speed_deg_s


@pytest.fixture(scope="module")
def model(refine_problem):
    return StageModel(refine_problem.rig, refine_problem.obs)


def test_parameter_columns_cover_theta_once():
    columns = sorted(c for key in PARAMETERS for c in COLUMNS[key])
    assert columns == list(range(N_PARAMS)) and AXES == COLUMNS["pan_axis"] + COLUMNS["tilt_axis"]


def test_theta0_is_the_input_rig(model, refine_problem):
    assert model.theta0.shape == (3, N_PARAMS)
    assert np.array_equal(model.theta0[:, 1:3], [cam.joint_scale for cam in refine_problem.rig])
    assert not model.theta0[:, [0, 3, 4, 5, 6, 7, 8]].any()


def test_readings_of_linear_joint_states_at_any_offset(model, refine_problem):
    # the joint states move linearly: the quadratic through them is the line itself
    obs = refine_problem.obs
    theta = model.theta0.copy()
    theta[:, 0] = [0.5, -2.0, 6.0]
    readings = model.readings(theta)
    d = theta[obs.frame_camera, 0][:, None]
    r0 = obs.window_rad[..., 0] - refine_problem.rate_rad_per_ms * obs.window_ms[..., 0]
    assert np.allclose(readings.reading_rad, r0 + refine_problem.rate_rad_per_ms * d, atol=1e-12, rtol=0)
    assert np.allclose(readings.rate_rad_per_ms, refine_problem.rate_rad_per_ms, atol=1e-12, rtol=0)
    assert not readings.outside.any()
    theta[1, 0] = 8.0                           # beyond the window's last state, 7.5 ms after the frame
    assert np.array_equal(model.readings(theta).outside, obs.frame_camera == 1)


def test_angles_are_the_joint_model_plus_backlash(model, refine_problem):
    theta = model.theta0.copy()
    theta[:, 7:9] = [[1e-4, -2e-4], [0.0, 3e-4], [5e-5, 0.0]]
    readings = model.readings(theta)
    angles = model.angles(theta, readings)
    obs = refine_problem.obs
    for f, c in enumerate(obs.frame_camera):
        cam = list(refine_problem.rig)[c]
        pan, tilt = cam.joint_angles(*readings.reading_rad[f])
        expected = np.array([pan, tilt]) + theta[c, 7:9] * obs.side[f]
        assert np.allclose(angles.angle_rad[f], expected, atol=1e-15, rtol=0)
        h = 1e-6
        plus, minus = (np.array(cam.joint_angles(*(readings.reading_rad[f] + s))) for s in (h, -h))
        assert np.allclose(angles.d_angle_d_reading[f], (plus - minus) / (2 * h), atol=1e-8, rtol=0)
    assert np.array_equal(angles.side, obs.side.astype(float))


def test_axis_directions_and_their_derivatives(model, refine_problem):
    theta = model.theta0.copy()
    axes0 = model.directions(theta)
    for cam, pan, tilt in zip(refine_problem.rig, axes0.pan, axes0.tilt):
        assert np.allclose(pan, cam.stage.pan_axis.direction) and np.allclose(tilt, cam.stage.tilt_axis.direction)
    theta[:, 3:7] = np.random.default_rng(1).normal(0, 1e-3, (3, 4))
    axes = model.directions(theta)
    assert np.allclose(np.linalg.norm(axes.pan, axis=1), 1) and np.allclose(np.linalg.norm(axes.tilt, axis=1), 1)
    h = 1e-7
    for col, (name, k) in zip(AXES, [("pan", 0), ("pan", 1), ("tilt", 0), ("tilt", 1)]):
        plus, minus = theta.copy(), theta.copy()
        plus[:, col] += h
        minus[:, col] -= h
        numeric = (getattr(model.directions(plus), name) - getattr(model.directions(minus), name)) / (2 * h)
        assert np.allclose(getattr(axes, f"d_{name}")[:, k], numeric, atol=1e-7, rtol=0)
    # the camera with those axes keeps its points and home pose
    cam = model.camera(0, theta)
    assert np.allclose(cam.stage.pan_axis.direction, axes.pan[0])
    assert np.array_equal(cam.stage.pan_axis.point, list(refine_problem.rig)[0].stage.pan_axis.point)


def test_rms_speed_of_known_rates(model, refine_problem):
    obs = refine_problem.obs
    speed2 = np.sum(refine_problem.rate_rad_per_ms ** 2, axis=1) * 1e6
    expected = [np.degrees(np.sqrt(np.mean(speed2[obs.frame_camera == c]))) for c in range(3)]
    assert np.allclose(rms_speed_deg_s(model), expected, rtol=1e-9)
