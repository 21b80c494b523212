"""refine_matching: refine's views of the markers, against a synthetic problem's truth."""

import numpy as np

from mocaptools import camera
from mocaptools.refine.matching import ideal_blobs, match, velocities_m_s
from mocaptools.refine.model import StageModel


def test_ideal_blobs_round_trip_and_lens_jacobian(refine_problem):
    obs, rig = refine_problem.obs, refine_problem.rig
    ideal = ideal_blobs(rig, obs)
    blob_camera = obs.frame_camera[np.repeat(np.arange(obs.n_frames), np.diff(obs.blob_start))]
    h = 1e-7
    for c, cam in enumerate(rig):
        rows = blob_camera == c
        intr = cam.intrinsics
        xy = ideal.xy_ideal[rows]
        focal, centre = np.array([intr.fx, intr.fy]), np.array([intr.cx, intr.cy])
        assert np.allclose(focal * camera.distort(xy, intr.dist14) + centre, obs.uv_px[rows], atol=1e-6, rtol=0)
        for k in (0, 1):
            step = np.zeros(2)
            step[k] = h
            plus, minus = camera.distort(xy + step, intr.dist14), camera.distort(xy - step, intr.dist14)
            numeric = focal * (plus - minus) / (2 * h)
            assert np.allclose(ideal.lens_jacobian[rows, :, k], numeric, rtol=1e-5, atol=1e-3)


def test_match_finds_every_marker_with_the_true_parameters(refine_problem):
    model = StageModel(refine_problem.rig, refine_problem.obs)
    matching = match(model, refine_problem.theta_true, ideal_blobs(refine_problem.rig, refine_problem.obs),
                     gate_px=1.0, min_views=3)
    views, truth = matching.views, refine_problem.points_world
    assert views.n_points == len(truth) and len(views) == 3 * len(truth)
    # each found point is a true one, its views its blobs, in point then camera order
    order = np.lexsort((truth[:, 2], truth[:, 1], truth[:, 0], refine_problem.views.point_step))
    found = np.lexsort((matching.points_world[:, 2], matching.points_world[:, 1], matching.points_world[:, 0],
                        views.point_step))
    assert np.allclose(matching.points_world[found], truth[order], atol=1e-3, rtol=0)
    assert np.all(np.diff(views.point) >= 0) and np.all(views.camera == np.tile([0, 1, 2], len(truth)))
    assert np.array_equal(np.sort(views.blob), np.arange(len(refine_problem.obs.uv_px)))
    assert np.array_equal(views.velocity_m_s, np.zeros((len(truth), 3)))    # no marker near in the next step
    # with the input rig's parameters (offsets off by up to 0.8 ms) a tight gate loses markers
    loose = match(model, model.theta0, ideal_blobs(refine_problem.rig, refine_problem.obs), gate_px=0.01,
                  min_views=3)
    assert loose.views.n_points < len(truth)


def test_velocities_from_the_neighbouring_steps(refine_problem):
    obs = refine_problem.obs                      # 8 consecutive steps, 10 ms apart
    v_true = np.array([[1.0, 0.0, 0.0], [0.0, -0.5, 0.2]])
    start = np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    t_s = (obs.step_stamp_ns - obs.step_stamp_ns[0]) / 1e9
    point_step = np.repeat(np.arange(len(t_s)), 2)
    points = (start[None] + t_s[:, None, None] * v_true[None]).reshape(-1, 3)
    v = velocities_m_s(obs, point_step, points)
    assert np.allclose(v, np.tile(v_true, (len(t_s), 1)), atol=1e-9)
    # a marker alone in its step, and markers too far apart to be one, have none
    v = velocities_m_s(obs, np.array([0, 1, 2]), np.array([[0.0, 0, 0], [0.5, 0, 0], [0.0, 0, 0]]))
    assert np.array_equal(v, np.zeros((3, 3)))


def test_subset_drops_points_left_with_one_view(refine_problem):
    views = refine_problem.views
    keep = np.ones(len(views), dtype=bool)
    keep[[0, 1]] = False          # point 0 keeps one view: gone
    keep[3] = False               # point 1 keeps two
    subset = views.subset(keep)
    assert not subset.alive[0] and subset.alive[1:].all()
    assert subset.views.n_points == views.n_points - 1 and len(subset.views) == len(views) - 4
    assert subset.views.point[0] == 0 and np.array_equal(subset.views.blob[:2], views.blob[4:6])
    assert np.array_equal(subset.views.point_step, views.point_step[1:])


def test_matching_is_deterministic(refine_problem):
    model = StageModel(refine_problem.rig, refine_problem.obs)
    ideal = ideal_blobs(refine_problem.rig, refine_problem.obs)
    a = match(model, refine_problem.theta_true, ideal, gate_px=1.0, min_views=3)
    b = match(model, refine_problem.theta_true, ideal, gate_px=1.0, min_views=3)
    assert np.array_equal(a.points_world, b.points_world) and np.array_equal(a.views.blob, b.views.blob)
