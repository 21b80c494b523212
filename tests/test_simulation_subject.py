"""The simulated subject (mocaptools.simulation.subject): the walk, the body's markers, positions over time."""

import numpy as np

from mocaptools import simulation as sim


def test_the_walk_keeps_the_body_upright_inside_the_studio():
    walk = sim.Walk.random(np.random.default_rng([3, 4]))
    t_s = np.linspace(0.0, 40.0, 400)
    markers_world, normals_world = walk.markers(t_s)
    assert markers_world.shape == normals_world.shape == (400, len(sim.MARKER_NAMES), 3)
    np.testing.assert_allclose(np.linalg.norm(normals_world, axis=-1), 1.0, atol=1e-12)
    place = walk.root(t_s)
    assert np.all(np.abs(place.floor_xy_m) <= np.array(sim.WALK_HALF_M) + 1e-12)
    assert np.all(np.diff(place.distance_m) > 0)                       # always walking
    head = markers_world[:, sim.MARKER_NAMES.index("HEAD_TOP")]
    toes = markers_world[:, [sim.MARKER_NAMES.index("L_TOE"), sim.MARKER_NAMES.index("R_TOE")]]
    assert np.all((head[:, 2] > 1.7) & (head[:, 2] < 1.8)) and np.all(toes[..., 2] < 0.2)
    # the head rides over the pelvis's floor position
    assert np.all(np.linalg.norm(head[:, :2] - place.floor_xy_m, axis=1) < 1e-9)


def test_markers_near_with_no_offset_are_the_markers_asked_alone():
    walk = sim.Walk.random(np.random.default_rng([5, 4]))
    t_s = np.array([0.0005, 1.25, 7.5, 7.5])
    near = walk.markers_near(t_s, np.zeros(4))
    for i, t in enumerate(t_s):
        alone = walk.markers([t])
        np.testing.assert_array_equal(near.points_world[i], alone.points_world[0])
        np.testing.assert_array_equal(near.normals_world[i], alone.normals_world[0])
    # a millisecond on: the markers have moved on by the walking speed, ~1 mm
    moved = walk.markers_near(t_s, np.full(4, 1e-3)).points_world - near.points_world
    assert np.all(np.linalg.norm(moved, axis=-1).max(axis=1) < 0.01)
    np.testing.assert_allclose(walk.markers_near(t_s, np.full(4, 1e-3)).points_world,
                               walk.markers_near(t_s + 1e-3, np.zeros(4)).points_world, atol=1e-6)


def test_walk_positions_are_the_walk_at_the_session_clock():
    walk = sim.Walk.random(np.random.default_rng([6, 4]))
    positions = sim.WalkPositions(walk, start_s=4.0)
    t_ns = sim.EPOCH_NS + np.array([0, 5_000_000, 5_000_000, 250_000_000], dtype=np.int64)
    delta_ns = np.array([0, 0, 1_000_000, -500_000], dtype=np.int64)
    got = positions(t_ns, delta_ns)
    expected = walk.markers_near(4.0 + (t_ns - sim.EPOCH_NS) / 1e9, delta_ns / 1e9)
    np.testing.assert_array_equal(got.points_world, expected.points_world)
    np.testing.assert_array_equal(positions(t_ns, delta_ns).points_world, got.points_world)   # from its cache


def test_still_points_stay_put_and_face_every_way():
    points_world = np.array([[0.0, 1.0, 2.0], [3.0, -1.0, 0.5]])
    at = sim.still_positions(points_world)(np.arange(3, dtype=np.int64), np.zeros(3, dtype=np.int64))
    assert at.points_world.shape == (3, 2, 3) and at.normals_world is None
    np.testing.assert_array_equal(at.points_world[2], points_world)
