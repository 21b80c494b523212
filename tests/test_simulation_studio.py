"""The simulated studio (mocaptools.simulation.studio): build tolerances, the realism switches, the lens."""

import math

import cv2
import numpy as np

from mocaptools import simulation as sim
from mocaptools.camera import project
from mocaptools.rig import load_rig
from simulated_sessions import DEG, DEPARTURES, angle_between, read_truth, without


def test_true_rig_differs_from_nominal_by_build_tolerances(studio):
    assert len(studio.true_rig) == 6
    for true, nominal in zip(studio.true_rig, studio.nominal_rig):
        ts, ns = true.stage, nominal.stage
        assert 0 < angle_between(ts.pan_axis.direction, ns.pan_axis.direction) <= 1.0 * DEG
        assert 0 < angle_between(ts.tilt_axis.direction, ns.tilt_axis.direction) <= 1.0 * DEG
        dR = ts.R_world_cam_home @ ns.R_world_cam_home.T
        assert 0 < math.acos((np.trace(dR) - 1) / 2) <= 3.0 * DEG
        assert 0 < np.linalg.norm(ts.t_world_cam_home - ns.t_world_cam_home) <= 0.06
        assert abs(true.intrinsics.fx / nominal.intrinsics.fx - 1) <= 0.03
        assert 0 < abs(true.intrinsics.cx - nominal.intrinsics.cx) <= 4
        # a real barrel lens: the image's corner shows a ray further out than a pinhole would
        corner = np.array([[0.0, 0.0]])
        ray = true.rays_world(corner)[1][0] @ ts.R_world_cam_home        # home pose: back to the camera frame
        pinhole = (corner[0] - [true.intrinsics.cx, true.intrinsics.cy]) / [true.intrinsics.fx, true.intrinsics.fy]
        assert np.hypot(*ray[:2] / ray[2]) > 1.03 * np.hypot(*pinhole)
        # the axes are offset by centimetres from each other and from the optical centre
        axis_gap = np.linalg.norm(np.cross(ts.tilt_axis.point - ts.pan_axis.point, ts.pan_axis.direction))
        assert 0.005 < axis_gap < 0.2
        centre_gap = np.linalg.norm(np.cross(ts.t_world_cam_home - ts.tilt_axis.point, ts.tilt_axis.direction))
        assert 0.02 < centre_gap < 0.2
        assert (true.width, true.height) == (512, 528)
        assert ts.t_world_cam_home[2] > 2.5                            # on the ceiling


def test_studio_depends_on_the_seed_alone():
    a, b, c = sim.make_studio(4), sim.make_studio(4), sim.make_studio(5)
    assert a.true_rig.to_dict() == b.true_rig.to_dict()
    assert a.true_rig.to_dict() != c.true_rig.to_dict()
    np.testing.assert_array_equal(a.control_points_world, b.control_points_world)
    np.testing.assert_array_equal(a.glints_world, b.glints_world)
    assert [hw.to_dict() for hw in a.hardware] == [hw.to_dict() for hw in b.hardware]


def test_realism_is_on_by_default_and_ideal_turns_it_all_off():
    assert all(sim.Realism().to_dict().values())
    assert not any(sim.Realism.ideal().to_dict().values())
    assert list(sim.Realism().to_dict()) == list(DEPARTURES)


def test_each_switch_turns_off_exactly_its_departure():
    full = sim.make_studio(3)
    rig_full = full.true_rig.to_dict()
    for name in DEPARTURES:
        studio = sim.make_studio(3, realism=without(name))
        rig = studio.true_rig.to_dict()
        for cam_full, cam, hw_full, hw in zip(rig_full["cameras"], rig["cameras"], full.hardware, studio.hardware):
            changed = {k for k in cam_full if cam_full[k] != cam[k]}
            hw_changed = {k for k, v in hw_full.to_dict().items() if hw.to_dict()[k] != v}
            if name == "lens":
                assert changed == {"intrinsics"} and hw_changed == set()
                assert len(cam["intrinsics"]["dist"]) == 5 and len(cam_full["intrinsics"]["dist"]) == 12
                assert {k: v for k, v in cam["intrinsics"].items() if k != "dist"} == \
                    {k: v for k, v in cam_full["intrinsics"].items() if k != "dist"}
            elif name == "encoders":
                assert changed == {"joint_scale", "joint_time_offset_ns", "joint_harmonics"}
                assert (cam["joint_scale"], cam["joint_time_offset_ns"]) == ([1.0, 1.0], 0)
                assert cam["joint_harmonics"] == {"pan": [], "tilt": []}
                assert hw_changed == {"backlash_rad"} and hw.backlash_rad == (0.0, 0.0)
            else:
                assert changed == set()
                expected = {"blobs": {"psf_sigma_px", "gain_dn_per_e"}, "blur": {"exposure_s"},
                            "background": {"pixel_defects", "background"}}[name]
                assert hw_changed == expected
        if name == "background":
            assert len(studio.glints_world) == 0 and len(full.glints_world) >= 6
        else:
            np.testing.assert_array_equal(studio.glints_world, full.glints_world)
        np.testing.assert_array_equal(studio.control_points_world, full.control_points_world)
    # the parts every switch leaves alone are the ideal studio's
    ideal = sim.make_studio(3, realism=sim.Realism.ideal()).true_rig.to_dict()
    for cam_full, cam in zip(rig_full["cameras"], ideal["cameras"]):
        same = {"R_world_cam_home", "t_world_cam_home", "pan_axis", "tilt_axis"}
        assert {k: cam_full[k] for k in same} == {k: cam[k] for k in same}


def test_true_lens_has_twelve_terms_beyond_the_best_five_term_fit(calibration_session):
    rig = load_rig(calibration_session.true_rig)
    truth = read_truth(calibration_session)
    rng = np.random.default_rng(0)
    for cam in rig:
        assert len(cam.intrinsics.dist) == 12
        # the rig's projection is OpenCV's 12-term model
        points = np.column_stack([rng.uniform(-1.5, 1.5, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(2, 8, 50)])
        expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), cam.intrinsics.matrix, cam.intrinsics.dist)
        np.testing.assert_allclose(project(points, cam.intrinsics), expected[:, 0], atol=1e-6)
        departure = sim.lens_departure_px(cam)
        assert 0.1 <= max(departure.corners_px) <= 0.3
        assert departure.rms_px < 0.15
        np.testing.assert_allclose(truth["cameras"][cam.id]["lens_departure_px"], departure.corners_px, atol=1e-6)
    ideal_lens = sim.make_studio(3, realism=without("lens")).true_rig
    for cam in ideal_lens:
        assert max(sim.lens_departure_px(cam).corners_px) < 1e-6
