"""The fit's camera model (mocaptools.calibration.model): the parameter vector maps to the rig file's
camera exactly, its compiled residuals are the camera's projection, and the joints' readings
follow the encoders' time offset."""

import numpy as np

from mocaptools.calibration.model import (PARAMETER_INDEX, PARAMETER_NAMES, CameraModel, FitOptions, JointReadings,
                                   free_mask, joint_model)
from mocaptools.calibration.correspondences import FrameBlobs, Matches, StageSeries
from mocaptools.recording import JointSeries


def _points_in_view(cam, pan_rad, tilt_rad, rng, depth_m=(2.0, 6.0)):
    """A world point in view of ``cam`` at each pose (the file's joint model)."""
    n = len(pan_rad)
    uv_px = np.stack([rng.uniform(50, cam.width - 50, n), rng.uniform(50, cam.height - 50, n)], axis=1)
    origin_world, rays_world = cam.rays_world(uv_px[:, None, :], *cam.joint_angles(pan_rad, tilt_rad))
    return origin_world + rays_world[:, 0, :] * rng.uniform(*depth_m, n)[:, None]


def test_parameter_vector_names_every_parameter_once():
    assert len(PARAMETER_NAMES) == len(set(PARAMETER_NAMES)) == 41
    assert PARAMETER_INDEX["k1"] == 4 and PARAMETER_INDEX["home_rx"] == 18 and PARAMETER_INDEX["tilt_backlash"] == 40


def test_the_reference_parameters_are_the_reference_camera(studio, rng):
    cam = studio.true_rig["cam3"].replace(joint_harmonics={"pan": (), "tilt": ()})
    model = CameraModel(cam)
    pan, tilt = rng.uniform(-1.0, 1.0, 40), rng.uniform(-0.5, 0.5, 40)
    points_world = _points_in_view(cam, pan, tilt, rng)
    again = model.camera(model.x0, len(cam.intrinsics.dist))
    np.testing.assert_allclose(again.project(points_world[:, None, :], *again.joint_angles(pan, tilt)),
                               cam.project(points_world[:, None, :], *cam.joint_angles(pan, tilt)), atol=1e-9)
    assert again.joint_time_offset_ns == cam.joint_time_offset_ns


def test_residuals_are_the_rig_file_cameras_projection(studio, rng):
    # harmonics, gains, the home pose and the axes moved: the fit's joint model (constant and
    # linear parts of the harmonics taken out) and the file's form see the same pixels
    cam = studio.true_rig["cam2"].replace(joint_harmonics={"pan": (), "tilt": ()})
    model = CameraModel(cam)
    x = model.x0.copy()
    for name, value in {"pan_c1": 3e-3, "pan_s1": -2e-3, "tilt_c1": -1e-3, "tilt_s1": 4e-3, "home_ry": 2e-3,
                        "home_z": 0.01, "pan_dir_a": 1e-3, "tilt_point_b": 0.005, "fx": 3.0, "k2": 0.01}.items():
        x[PARAMETER_INDEX[name]] += value
    pan, tilt = rng.uniform(-1.2, 1.2, 60), rng.uniform(-0.6, 0.6, 60)
    points_world = np.ascontiguousarray(_points_in_view(cam, pan, tilt, rng))
    fixed = JointReadings.fixed(pan, tilt)
    projected_px = model.residuals(x, fixed, points_world, np.zeros((60, 2))).reshape(-1, 2)
    fitted = model.camera(x)
    expected_px = fitted.project(points_world[:, None, :], *fitted.joint_angles(pan, tilt))[:, 0, :]
    np.testing.assert_allclose(projected_px, expected_px, atol=1e-6)
    # and the geometry of the fit's own joint model sees them at the fit's angles
    geometry = model.geometry(x)
    np.testing.assert_allclose(geometry.project(points_world[:, None, :], *joint_model(x, pan, tilt))[:, 0, :],
                               expected_px, atol=1e-6)


def test_a_point_behind_the_camera_is_a_large_residual(studio):
    cam = studio.true_rig["cam1"]
    model = CameraModel(cam)
    R_world_cam, t_world_cam = cam.stage.world_from_cam(np.zeros(1), np.zeros(1))
    behind_world = np.ascontiguousarray(t_world_cam - 2.0 * R_world_cam[:, :, 2])
    fixed = JointReadings.fixed(np.zeros(1), np.zeros(1))
    assert np.isnan(model.normalised(model.x0, fixed, behind_world)).all()
    assert model.residuals(model.x0, fixed, behind_world, np.zeros((1, 2))).tolist() == [1e3, 1e3]


def test_free_mask():
    names = np.array(PARAMETER_NAMES)
    everything = free_mask("all", FitOptions(lens_terms=8, fit_k3=False, offset=True))
    assert set(names[everything]) == set(PARAMETER_NAMES) - {"k3", "s1", "s2", "s3", "s4", "tau_x", "tau_y", "pan_c1",
                                                             "pan_s1", "tilt_c1", "tilt_s1"}
    held = free_mask("all", FitOptions(fit_scale=False, harmonics=True))
    assert not held[PARAMETER_INDEX["pan_scale"]] and held[PARAMETER_INDEX["tilt_c1"]]
    assert not held[PARAMETER_INDEX["time_offset_ms"]] and not held[PARAMETER_INDEX["pan_backlash"]]
    assert list(names[free_mask(("fx", "time_offset_ms"), FitOptions())]) == ["fx"]
    assert list(names[free_mask(("fx", "time_offset_ms"), FitOptions(offset=True))]) == ["fx", "time_offset_ms"]


def test_joint_model_with_backlash():
    x = np.zeros(len(PARAMETER_NAMES))
    x[PARAMETER_INDEX["pan_scale"]], x[PARAMETER_INDEX["tilt_scale"]] = 1.01, 0.99
    x[PARAMETER_INDEX["pan_backlash"]] = 1e-4
    r = np.array([0.5, -0.5])
    pan, tilt = joint_model(x, r, r, side=np.array([[1.0, -1.0], [1.0, 1.0]]))
    np.testing.assert_allclose(pan, 1.01 * r + [1e-4, -1e-4])
    np.testing.assert_allclose(tilt, 0.99 * r)


def test_readings_follow_the_time_offset():
    t_ns = np.arange(0, 2_000_000_001, 10_000_000, dtype=np.int64)          # 100 Hz for 2 s
    pan = JointSeries(t_ns, 0.5 * t_ns * 1e-9, "/joints")                  # 0.5 rad/s
    tilt = JointSeries(t_ns, np.full(len(t_ns), 0.1), "/joints")
    stamps_ns = np.array([500_000_000, 1_000_000_000, 1_500_000_000], dtype=np.int64)
    offset_ns = 2_000_000
    frames = FrameBlobs("cam1", 0.5 * (stamps_ns + offset_ns) * 1e-9, np.full(3, 0.1), [np.zeros((0, 2))] * 3,
                        stamps_ns, StageSeries(pan, tilt), offset_ns)
    matches = Matches(np.array([0, 2]), np.array([0, 0]), np.zeros((2, 2)), frames.pan_rad[[0, 2]],
                      frames.tilt_rad[[0, 2]])
    readings = JointReadings.of(frames, matches, offset_ns)
    assert readings.at(0.0).pan_rad is matches.pan_rad                      # as read
    np.testing.assert_allclose(readings.at(3.0).pan_rad, 0.5 * (stamps_ns[[0, 2]] + offset_ns + 3e6) * 1e-9)
    np.testing.assert_allclose(readings.speed_rad_s, 0.5)
    x = np.zeros(len(PARAMETER_NAMES))
    x[PARAMETER_INDEX["pan_scale"]] = x[PARAMETER_INDEX["tilt_scale"]] = 1.0
    x[PARAMETER_INDEX["time_offset_ms"]] = -1.0
    np.testing.assert_allclose(readings.angles(x).pan_rad, 0.5 * (stamps_ns[[0, 2]] + offset_ns - 1e6) * 1e-9)
    # without the series the readings are those of the frames at any offset
    still = JointReadings.of(FrameBlobs("cam1", frames.pan_rad, frames.tilt_rad, frames.uv_px), matches, offset_ns)
    assert still.series is None and still.at(3.0).pan_rad is matches.pan_rad
    assert readings.side.shape == (2, 2) and still.side.tolist() == [[0.0, 0.0], [0.0, 0.0]]


def test_fixed_readings_do_not_move():
    fixed = JointReadings.fixed(np.array([0.1, 0.2]), np.array([0.0, 0.3]))
    assert fixed.at(5.0).pan_rad.tolist() == [0.1, 0.2]
    assert fixed.speed_rad_s.tolist() == [0.0, 0.0] and fixed.side.shape == (2, 2)
