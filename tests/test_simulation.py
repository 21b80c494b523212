import math

import numpy as np
import pandas as pd
import pytest

from mocaptools import simulation as sim
from mocaptools.recording import Recording
from mocaptools.rig import Rig, load_rig

DEG = math.pi / 180


def _angle_between(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.acos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))


def test_true_rig_differs_from_nominal_by_build_tolerances(studio):
    assert len(studio.true_rig) == 6
    for true, nominal in zip(studio.true_rig, studio.nominal_rig):
        ts, ns = true.stage, nominal.stage
        assert 0 < _angle_between(ts.pan_axis.direction, ns.pan_axis.direction) <= 1.0 * DEG
        assert 0 < _angle_between(ts.tilt_axis.direction, ns.tilt_axis.direction) <= 1.0 * DEG
        dR = ts.R_world_cam_home @ ns.R_world_cam_home.T
        assert 0 < math.acos((np.trace(dR) - 1) / 2) <= 3.0 * DEG
        assert 0 < np.linalg.norm(ts.t_world_cam_home - ns.t_world_cam_home) <= 0.06
        assert abs(true.intrinsics.fx / nominal.intrinsics.fx - 1) <= 0.03
        assert 0 < abs(true.intrinsics.cx - nominal.intrinsics.cx) <= 4
        assert true.intrinsics.dist[0] < -0.05                         # a real barrel lens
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


def test_aim_puts_the_target_on_the_optical_axis(studio, rng):
    cam = studio.true_rig["cam3"]
    targets = np.column_stack([rng.uniform(-3, 3, 20), rng.uniform(-2, 2, 20), rng.uniform(0.5, 1.5, 20)])
    pan, tilt = sim.aim(cam, targets)
    inside = (np.abs(pan) < math.pi / 2 - 1e-6) & (np.abs(tilt) < math.pi / 4 - 1e-6)
    assert inside.sum() > 10
    R, t = cam.stage.cam_from_world(pan[inside], tilt[inside])
    p_cam = np.einsum("nij,nj->ni", R, targets[inside]) + t
    np.testing.assert_allclose(p_cam[:, :2] / p_cam[:, 2:], 0, atol=1e-9)


def test_servo_respects_its_limits():
    servo = sim.Servo()
    commands = np.zeros((4000, 2))
    commands[400:, 0] = 1.2
    commands[400:, 1] = -0.5
    theta = sim.run_servo(commands, servo, np.array([-1.5, -0.7]), np.array([1.5, 0.7]))
    velocity = np.diff(theta, axis=0) * servo.rate_hz
    assert np.abs(velocity).max() <= servo.max_velocity + 1e-9
    assert np.abs(theta[-1] - [1.2, -0.5]).max() < 1e-3                # settles on the command
    assert theta[420, 0] < 0.2                                          # and lags behind it


def test_capture_session_files_and_truth(capture_session):
    files = capture_session
    truth = pd.read_csv(files.truth)
    assert list(truth.columns) == ["step", "time_ns", "marker", "x", "y", "z", "n_views"]
    assert truth["marker"].nunique() == len(sim.MARKER_NAMES) == 33
    assert truth["step"].nunique() == files.n_steps == 25
    assert truth["n_views"].between(0, 6).all()
    assert (truth["n_views"] >= 3).mean() > 0.4                       # tracked cameras see the subject
    assert (truth["n_views"] < 6).any()                                # self-occlusion
    assert truth["z"].between(0.0, 1.9).all()
    recording = Recording(files.recording)
    assert sorted(recording.cameras) == [f"cam{i}" for i in range(1, 7)]
    assert recording.metadata["session"]["kind"] == "capture"
    nominal = Rig.from_json(recording.attachments["rig.json"])
    assert nominal.to_dict() == load_rig(files.nominal_rig).to_dict()
    assert recording.truncation is None


def _blob_centroid(image, u, v, r=3):
    u0, v0 = int(round(u)), int(round(v))
    patch = image[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1].astype(float) - sim.BACKGROUND_DN
    patch = np.clip(patch, 0, None)
    vv, uu = np.mgrid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
    return (patch * uu).sum() / patch.sum(), (patch * vv).sum() / patch.sum(), patch.max()


def test_images_show_the_markers_where_the_true_rig_projects_them(capture_session):
    files = capture_session
    rig = load_rig(files.true_rig)
    truth = pd.read_csv(files.truth)
    recording = Recording(files.recording)
    walk_steps = truth.pivot(index="step", columns="marker", values=["x", "y", "z"])
    errors, faint, checked_steps = [], 0, 0
    for step in recording.steps(list(rig)):
        checked_steps += 1
        row = walk_steps.loc[step.index]
        pts = np.stack([row["x"][list(sim.MARKER_NAMES)], row["y"][list(sim.MARKER_NAMES)],
                        row["z"][list(sim.MARKER_NAMES)]], axis=1)
        for cam_id, frame in step.frames.items():
            cam = rig[cam_id]
            assert frame.image.shape == (528, 512) and frame.image.dtype == np.uint8
            uv = cam.project(pts, frame.pan_rad, frame.tilt_rad)
            inside = cam.in_image(uv, margin_px=6)
            for u, v in uv[inside]:
                cu, cv, peak = _blob_centroid(frame.image, u, v)
                if peak < 40:     # on the far side of the body: not drawn
                    faint += 1
                    continue
                errors.append(math.hypot(cu - u, cv - v))
    assert checked_steps == files.n_steps
    errors = np.array(errors)
    assert len(errors) > 500
    # a plain centroid of a rendered blob (merged neighbours aside) sits on the true projection
    assert np.median(errors) < 0.1
    assert faint > 0


def test_stages_track_the_subject(capture_session):
    recording = Recording(capture_session.recording)
    measured = recording.joint_states()
    commanded = recording.joint_commands()
    assert set(measured) == set(commanded) == {f"cam{i}_{j}" for i in range(1, 7) for j in ("pan", "tilt")}
    for name, series in measured.items():
        assert np.all(np.diff(series.t_ns) > 0)
        assert 900 < len(series.t_ns) / ((series.t_ns[-1] - series.t_ns[0]) / 1e9) < 1100    # 1 kHz
        target = np.interp(series.t_ns, commanded[name].t_ns, commanded[name].position)
        assert np.median(np.abs(series.position - target)) < 2 * DEG


def test_fixed_capture_holds_every_stage_at_home(tmp_path):
    files = sim.simulate_capture(tmp_path, seed=2, fps=50.0, seconds=0.1, fixed=True, n_cameras=2)
    recording = Recording(files.recording)
    for series in recording.joint_states().values():
        assert np.abs(series.position).max() < 10 * sim.JOINT_NOISE_RAD
        assert np.std(series.position) > 0                             # encoder noise is there


def test_calibration_session_sweeps_the_whole_range(calibration_session, studio):
    files = calibration_session
    recording = Recording(files.recording)
    assert recording.metadata["session"]["kind"] == "calibration"
    points = recording.attachments["control_points.csv"].decode()
    assert points.splitlines()[0] == "id,x,y,z"
    assert points == files.truth.read_text()
    assert len(points.splitlines()) > 40
    for name, series in recording.joint_states().items():
        span = np.ptp(series.position)
        assert span > (150 * DEG if name.endswith("pan") else 75 * DEG)
        # the stage holds still at most of the poses
        speed = np.abs(series.position[10:] - series.position[:-10]) / (series.t_ns[10:] - series.t_ns[:-10]) * 1e9
        assert np.mean(speed < 0.02) > 0.4
    assert files.n_frames == 6 * files.n_steps == 6 * 60


def test_simulation_is_deterministic(tmp_path):
    a = sim.simulate_capture(tmp_path / "a", seed=9, fps=30.0, seconds=0.1, n_cameras=2)
    b = sim.simulate_capture(tmp_path / "b", seed=9, fps=30.0, seconds=0.1, n_cameras=2)
    assert a.truth.read_text() == b.truth.read_text()
    frames_a = [(f.stamp_ns, f.image.tobytes()) for f in Recording(a.recording).frames()]
    frames_b = [(f.stamp_ns, f.image.tobytes()) for f in Recording(b.recording).frames()]
    assert frames_a == frames_b and len(frames_a) == 6


def test_frames_of_one_instant_carry_slightly_different_stamps(capture_session):
    steps = list(Recording(capture_session.recording).steps(list(load_rig(capture_session.true_rig))))
    spread = [max(f.stamp_ns for f in s.frames.values()) - min(f.stamp_ns for f in s.frames.values())
              for s in steps]
    assert 0 < max(spread) < 100_000                                   # tens of microseconds


def test_bad_frame_rate_is_refused(tmp_path):
    with pytest.raises(ValueError, match="fps <= 262"):
        sim.simulate_capture(tmp_path, fps=500.0)
