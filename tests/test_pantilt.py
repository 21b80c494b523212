import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocaptools.errors import ShapeError
from mocaptools.pantilt import (
    Axis,
    PanTilt,
    encoder_angle,
    encoder_angle_derivative,
    gear_sides,
    rotation_about_line,
    rotation_matrix,
)


@pytest.fixture
def stage(rng):
    R_home = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
    return PanTilt(
        pan_axis=Axis(np.array([0.01, -0.02, 1.0]), np.array([1.0, 2.0, 3.0])),
        tilt_axis=Axis(np.array([1.0, 0.015, 0.01]), np.array([1.02, 2.01, 2.9])),
        R_world_cam_home=R_home,
        t_world_cam_home=np.array([1.05, 2.03, 2.85]),
    )


def test_rotation_matrix_matches_scipy(rng):
    axes = rng.normal(size=(50, 3))
    angles = rng.uniform(-4, 4, 50)
    unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    expected = Rotation.from_rotvec(unit * angles[:, None]).as_matrix()
    np.testing.assert_allclose(rotation_matrix(axes, angles), expected, atol=1e-12)


def test_home_pose_at_zero_angles(stage):
    R, t = stage.world_from_cam(0.0, 0.0)
    np.testing.assert_allclose(R, stage.R_world_cam_home, atol=1e-15)
    np.testing.assert_allclose(t, stage.t_world_cam_home, atol=1e-15)


def test_points_on_the_axis_stay_fixed(stage, rng):
    for axis in (stage.pan_axis, stage.tilt_axis):
        on_axis = axis.point + rng.uniform(-3, 3, (10, 1)) * axis.direction
        R, t = rotation_about_line(axis.direction, axis.point, 0.83)
        np.testing.assert_allclose(on_axis @ R.T + t, on_axis, atol=1e-12)


def test_tilt_turns_the_camera_about_the_tilt_axis(stage, rng):
    # a point rigidly attached to the camera that lies on the tilt axis does not move under tilt
    p_world = stage.tilt_axis.point + 0.3 * stage.tilt_axis.direction
    p_cam = stage.R_world_cam_home.T @ (p_world - stage.t_world_cam_home)
    R, t = stage.world_from_cam(np.zeros(7), rng.uniform(-0.8, 0.8, 7))
    np.testing.assert_allclose(np.einsum("nij,j->ni", R, p_cam) + t, np.tile(p_world, (7, 1)), atol=1e-12)


def test_the_pan_stage_carries_the_tilt_axis(stage):
    pan = 0.9
    R_pan, t_pan = rotation_about_line(stage.pan_axis.direction, stage.pan_axis.point, pan)
    moved_point = R_pan @ stage.tilt_axis.point + t_pan
    p_cam = stage.cam_from_world(pan, 0.0)
    p_cam = p_cam[0] @ moved_point + p_cam[1]
    # at this pan, tilting keeps the moved tilt axis fixed in the world
    R, t = stage.world_from_cam(np.full(5, pan), np.linspace(-0.7, 0.7, 5))
    np.testing.assert_allclose(np.einsum("nij,j->ni", R, p_cam) + t, np.tile(moved_point, (5, 1)), atol=1e-12)


def test_pose_is_the_product_of_the_two_rotations(stage, rng):
    pan, tilt = rng.uniform(-1.5, 1.5, 20), rng.uniform(-0.7, 0.7, 20)
    R, t = stage.world_from_cam(pan, tilt)
    assert R.shape == (20, 3, 3) and t.shape == (20, 3)
    for i in range(20):
        Rp, tp = rotation_about_line(stage.pan_axis.direction, stage.pan_axis.point, pan[i])
        Rt, tt = rotation_about_line(stage.tilt_axis.direction, stage.tilt_axis.point, tilt[i])
        np.testing.assert_allclose(R[i], Rp @ Rt @ stage.R_world_cam_home, atol=1e-12)
        np.testing.assert_allclose(t[i], Rp @ (Rt @ stage.t_world_cam_home + tt) + tp, atol=1e-12)
        np.testing.assert_allclose(R[i].T @ R[i], np.eye(3), atol=1e-12)


def test_cam_from_world_inverts_world_from_cam(stage, rng):
    pan, tilt = rng.uniform(-1.5, 1.5, 9), rng.uniform(-0.7, 0.7, 9)
    R, t = stage.world_from_cam(pan, tilt)
    Ri, ti = stage.cam_from_world(pan, tilt)
    p = rng.normal(size=3)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", Ri, np.einsum("nij,j->ni", R, p) + t) + ti, np.tile(p, (9, 1)),
                               atol=1e-12)


def test_zero_direction_is_rejected():
    with pytest.raises(ShapeError, match="non-zero axis direction"):
        Axis(np.zeros(3), np.zeros(3))
    with pytest.raises(ShapeError, match="non-zero rotation axis"):
        rotation_matrix(np.zeros(3), 1.0)


HARMONICS = ((1, 2.5e-4, -1.25e-4), (2, 3e-5, 4e-5), (90, -1e-6, 7e-7))


def test_encoder_angle_without_harmonics_is_the_gain():
    r = np.linspace(-3.0, 3.0, 7)
    np.testing.assert_array_equal(encoder_angle(r, 1.003), 1.003 * r)
    np.testing.assert_array_equal(encoder_angle(r), r)
    assert encoder_angle(0.25, -0.5) == -0.125


def test_encoder_angle_adds_each_harmonic(rng):
    r = rng.uniform(-math.pi, math.pi, (4, 5))
    got = encoder_angle(r, 0.998, HARMONICS)
    assert got.shape == (4, 5)
    for (i, j), reading in np.ndenumerate(r):
        expected = 0.998 * reading + sum(c * math.cos(k * reading) + s * math.sin(k * reading) for k, c, s in HARMONICS)
        assert got[i, j] == pytest.approx(expected, abs=1e-15)
    # errors that repeat k times a revolution: a full turn of the reading adds the gain's full turn
    np.testing.assert_allclose(encoder_angle(r + 2 * math.pi, 0.998, HARMONICS) - got, 0.998 * 2 * math.pi, atol=1e-12)


def test_encoder_angle_derivative_is_the_slope(rng):
    r = rng.uniform(-math.pi, math.pi, 50)
    h = 1e-6
    numeric = (encoder_angle(r + h, 1.01, HARMONICS) - encoder_angle(r - h, 1.01, HARMONICS)) / (2 * h)
    np.testing.assert_allclose(encoder_angle_derivative(r, 1.01, HARMONICS), numeric, atol=1e-8)
    np.testing.assert_array_equal(encoder_angle_derivative(r, 1.01), np.full(50, 1.01))


def test_encoder_angle_rejects_malformed_harmonics():
    with pytest.raises(ShapeError, match=r"`harmonics` as a sequence of \(k, c_k, s_k\), got \[\(1, 0.001\)\]"):
        encoder_angle(0.3, 1.0, [(1, 1e-3)])
    with pytest.raises(ShapeError, match="`harmonics` as a sequence"):
        encoder_angle_derivative(0.3, 1.0, [(1, "a", 0.0)])


def test_the_side_of_the_play_follows_the_joint():
    rng = np.random.default_rng(0)
    angle = np.concatenate([np.zeros(400), np.linspace(0, 0.05, 1000), np.linspace(0.05, 0.0, 1000)[1:],
                            np.zeros(3000)])
    t_ns = np.arange(len(angle), dtype=np.int64) * 1_000_000
    side = gear_sides(t_ns, angle + rng.normal(0, 2e-5, len(angle)))
    assert np.all(side[450:1350] == 1) and np.all(side[1450:2350] == -1)
    assert np.all(side[2450:] == -1)                 # resting after moving down: the play stays on that side
    assert np.count_nonzero(np.diff(side)) <= 2      # noise at rest turns nothing
    assert np.all(side[:390] == 0)                   # before the first motion the side is unknown


def test_a_settling_swing_turns_the_side_and_rest_does_not():
    # a move up that overshoots and swings back by 0.2 mrad (ten raw noise sigmas, five times the
    # play) before resting for 5 s: the play ends on the downward side
    rng = np.random.default_rng(1)
    swing = 2e-4 * np.sin(np.linspace(0, np.pi / 2, 60))
    angle = np.concatenate([np.zeros(300), np.linspace(0, 0.05, 500), 0.05 + 2e-4 - swing, np.full(5000, 0.05)])
    half_play = 4e-5
    reading = np.empty_like(angle)
    held = angle[0]
    for i, a in enumerate(angle):
        held = min(max(held, a - half_play), a + half_play)
        reading[i] = held
    t_ns = np.arange(len(angle), dtype=np.int64) * 1_000_000
    side = gear_sides(t_ns, reading + rng.normal(0, 2e-5, len(angle)))
    assert np.all(side[350:780] == 1)
    assert np.all(side[900:] == -1)
    assert np.count_nonzero(np.diff(side[900:])) == 0
