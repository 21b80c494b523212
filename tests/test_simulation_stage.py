"""The simulated stages (mocaptools.simulation.stage): aiming, the servo, the calibration's motions, the encoders."""

import math

import numpy as np
import pandas as pd
import pytest

from mocaptools import simulation as sim
from mocaptools.pantilt import encoder_angle
from mocaptools.recording import Recording
from mocaptools.rig import load_rig
from simulated_sessions import DEG, frames_by_step, read_true_angles, read_truth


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


def test_calibration_grid_comes_to_its_poses_from_both_sides():
    # what shows the gears' play: from one side only it is a constant that the home pose takes up
    for n_poses in (12, 45, 200):
        pan, tilt = sim.calibration_grid(n_poses)
        for seq in (pan, tilt):
            steps = np.sign(np.diff(seq))
            steps = steps[steps != 0]
            assert np.count_nonzero(steps > 0) >= len(steps) // 3 and np.count_nonzero(steps < 0) >= len(steps) // 3
        # every pose of the grid, once
        assert len({(round(p, 9), round(t, 9)) for p, t in zip(pan, tilt)}) == len(pan)


def test_encoder_readings_invert_the_encoder_model(rng):
    harmonics = ((1, 1.2e-4, -0.7e-4), (2, 2e-5, 1e-5))
    angles = rng.uniform(-1.6, 1.6, 200)
    readings = sim.encoder_readings(angles, 1.0023, harmonics)
    np.testing.assert_allclose(encoder_angle(readings, 1.0023, harmonics), angles, atol=1e-15)


@pytest.fixture(scope="module")
def tracking_session(tmp_path_factory):
    """A capture that tracks the subject: 3 cameras, 0.6 s at 20 fps, every departure on."""
    return sim.simulate_capture(tmp_path_factory.mktemp("tracking"), seed=4, fps=20.0, seconds=0.6, n_cameras=3)


def test_joint_states_through_the_true_encoder_model_give_the_true_angles(tracking_session):
    files = tracking_session
    rig = load_rig(files.true_rig)
    truth = read_truth(files)
    angles = read_true_angles(files)
    joints = Recording(files.recording).joint_states()
    for cam in rig:
        assert 500_000 <= cam.joint_time_offset_ns <= 3_000_000
        assert all(0.001 <= abs(s - 1) <= 0.003 for s in cam.joint_scale)
        for joint in ("pan", "tilt"):
            (k, c, s), = cam.joint_harmonics[joint]
            assert k == 1 and 0.002 * DEG <= math.hypot(c, s) <= 0.01 * DEG
        backlash = truth["cameras"][cam.id]["backlash_rad"]
        assert all(0.002 * DEG <= b <= 0.006 * DEG for b in backlash)
        stamps = np.array(sorted(t for (cid, t) in angles if cid == cam.id))
        true = np.array([angles[(cam.id, t)][:2] for t in stamps])
        pan_js, tilt_js = joints[cam.pan_joint], joints[cam.tilt_joint]
        at = stamps + cam.joint_time_offset_ns
        readings = (np.interp(at, pan_js.t_ns, pan_js.position), np.interp(at, tilt_js.t_ns, tilt_js.position))
        got = np.stack(cam.joint_angles(*readings), axis=1)
        bound = 4 * sim.JOINT_NOISE_RAD + 0.5 * np.array(backlash) + 2e-6
        assert np.all(np.abs(got - true) <= bound)
        # the readings themselves are off by far more: gain, eccentricity and the late stamps
        raw = np.stack([np.interp(stamps, pan_js.t_ns, pan_js.position),
                        np.interp(stamps, tilt_js.t_ns, tilt_js.position)], axis=1)
        assert np.abs(raw - true).mean() > 2 * np.abs(got - true).mean()


def test_recording_steps_with_the_true_rig_give_the_true_angles(tracking_session):
    angles = read_true_angles(tracking_session)
    truth = read_truth(tracking_session)
    for _, frame in frames_by_step(tracking_session):
        pan, tilt = angles[(frame.camera, frame.stamp_ns)][:2]
        half = 0.5 * np.array(truth["cameras"][frame.camera]["backlash_rad"])
        assert abs(frame.pan_rad - pan) <= half[0] + 4 * sim.JOINT_NOISE_RAD
        assert abs(frame.tilt_rad - tilt) <= half[1] + 4 * sim.JOINT_NOISE_RAD


def test_fixed_capture_holds_every_stage_at_home(tmp_path):
    files = sim.simulate_capture(tmp_path, seed=2, fps=50.0, seconds=0.1, fixed=True, n_cameras=2)
    rig = load_rig(files.true_rig)
    joints = Recording(files.recording).joint_states()
    for cam in rig:
        pan, tilt = cam.joint_angles(joints[cam.pan_joint].position, joints[cam.tilt_joint].position)
        for series, angle in ((joints[cam.pan_joint], pan), (joints[cam.tilt_joint], tilt)):
            assert np.abs(angle).max() < 6 * sim.JOINT_NOISE_RAD          # at home, through the encoder model
            assert np.std(series.position) > 0                             # encoder noise is there
    angles = pd.read_csv(files.truth_angles)
    assert np.abs(angles[["pan_rad", "tilt_rad"]].to_numpy()).max() < 1e-12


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


def test_sweeping_calibration_moves_during_every_exposure(tmp_path):
    files = sim.simulate_calibration(tmp_path, seed=3, fps=5.0, seconds=12.0, n_cameras=2, sweep=True)
    truth = read_truth(files)
    assert truth["sweep"] is True
    angles = pd.read_csv(files.truth_angles)
    for cam_id, entry in truth["cameras"].items():
        rows = angles[angles["camera"] == cam_id]
        t_s = (rows["stamp_ns"].to_numpy() - sim.EPOCH_NS) / 1e9
        for joint in ("pan", "tilt"):
            knots = np.array(entry["sweep_knots"][joint])
            speeds = np.abs(np.diff(knots[:, 1]) / np.diff(knots[:, 0]))
            lo, hi = sim.SWEEP_PAN_RAD_S if joint == "pan" else sim.SWEEP_TILT_RAD_S
            assert np.all((speeds >= lo) & (speeds <= hi))
            # passes at constant speeds: the stage follows its pass's speed at nearly every frame
            pass_speed = speeds[np.searchsorted(knots[:, 0], t_s) - 1]
            rate = np.abs(rows[f"{joint}_rate_rad_s"].to_numpy())
            assert np.mean(np.abs(rate - pass_speed) < 0.03) > 0.75
            # and several speeds both ways
            inside = (knots[1:, 0] > t_s[0]) & (knots[:-1, 0] < t_s[-1])
            assert np.ptp(speeds[inside]) > 0.03
        assert np.ptp(rows["pan_rad"]) > 60 * DEG and np.ptp(rows["tilt_rad"]) > 30 * DEG
        assert np.any(np.diff(np.sign(rows["tilt_rate_rad_s"])) != 0)
    recording = Recording(files.recording)
    for name, series in recording.joint_states().items():
        speed = np.abs(np.diff(series.position)) / np.diff(series.t_ns) * 1e9
        assert np.median(speed) > 0.15


def test_backlash_play_lags_by_half_the_width_and_holds_on_reversal():
    half = 0.01
    reading = np.concatenate([np.linspace(0.0, 0.1, 101), np.linspace(0.1, 0.05, 51)[1:]])
    out = sim.backlash_play(reading, half)
    rising = slice(20, 101)
    np.testing.assert_allclose(out[rising], reading[rising] - half, atol=1e-15)
    # reversed: the output stays put until the input has crossed the dead band (2 * half), then trails it
    back = reading[101:]
    stays = back > 0.1 - 2 * half
    np.testing.assert_allclose(out[101:][stays], 0.1 - half, atol=1e-15)
    np.testing.assert_allclose(out[101:][~stays], back[~stays] + half, atol=1e-15)


def test_sweep_commands_are_linear_between_their_knots():
    sweep = sim.SweepCommands.random(2, 10.0, np.random.default_rng(1))
    assert len(sweep.knots) == 2 and all(len(per_cam) == 2 for per_cam in sweep.knots)
    knots = sweep.knots[1][0]                                          # camera 2, pan
    assert knots[0, 0] == -1.0 and knots[-1, 0] >= 11.0
    t_s = 0.5 * (knots[1:3, 0] + knots[2:4, 0])
    commands = sweep(sim.EPOCH_NS + np.round(t_s * 1e9).astype(np.int64))
    assert commands.shape == (2, 4)
    np.testing.assert_allclose(commands[:, 2], 0.5 * (knots[1:3, 1] + knots[2:4, 1]), atol=1e-8)


def test_grid_commands_hold_each_pose_after_a_smooth_move():
    grid = sim.calibration_grid(12)
    offsets_rad = np.array([[0.01, -0.02]])
    dwell_ns = 2_000_000_000           # long enough for the moves within the controller's speed
    commands = sim.GridCommands(grid, offsets_rad, sim.EPOCH_NS, dwell_s=dwell_ns / 1e9)
    t_ns = sim.EPOCH_NS + np.arange(0, len(grid.pan_rad) * dwell_ns, 2_000_000, dtype=np.int64)
    angles = commands(t_ns)
    pose = (t_ns - sim.EPOCH_NS) // dwell_ns
    held = ((t_ns - sim.EPOCH_NS) % dwell_ns) > 0.8 * dwell_ns        # the end of each dwell
    np.testing.assert_allclose(angles[held, 0], np.clip(0.98 * grid.pan_rad[pose[held]] + 0.01, *sim.PAN_RANGE_RAD))
    np.testing.assert_allclose(angles[held, 1], np.clip(0.98 * grid.tilt_rad[pose[held]] - 0.02, *sim.TILT_RANGE_RAD))
    speed = np.abs(np.diff(angles, axis=0)) / 0.002
    assert speed.max() <= sim.MOVE_SPEED * 1.01 and speed.max() > 0.5 * sim.MOVE_SPEED
