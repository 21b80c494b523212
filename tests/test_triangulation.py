import numpy as np
import pytest
from multiview_scene import LONG_LENSES, observe, pair, scene, with_lens  # noqa: F401 - scene is a fixture

from mocaptools import triangulation as tri


def test_exact_rays_give_back_the_points(scene, rng):
    cams, pans, tilts, markers = scene
    views = tri.make_views(cams, pans, tilts, observe(cams, pans, tilts, markers, rng))
    points = tri.match_and_triangulate(views, min_views=3)
    dist, which = pair(points, markers)
    assert len(points) == 30 and len(set(which)) == 30
    assert dist.max() < 1e-7
    assert np.all(points.residual_px < 1e-5) and np.all(points.n_views >= 3)


def test_noise_spurious_blobs_and_missing_views(scene, rng):
    cams, pans, tilts, markers = scene
    drop = rng.random((len(cams), len(markers))) < 0.3               # each view missing with p = 0.3
    uvs = observe(cams, pans, tilts, markers, rng, noise_px=0.05, drop=drop)
    uvs = [np.concatenate([uv, rng.uniform(0, 500, (5, 2))]) for uv in uvs]   # spurious blobs
    views = tri.make_views(cams, pans, tilts, uvs)
    points = tri.match_and_triangulate(views, min_views=3, gate_px=1.0)
    dist, which = pair(points, markers)
    seen_by = (~drop).sum(axis=0)
    ghosts = dist > 0.01
    assert ghosts.sum() == 0
    assert len(set(which[~ghosts])) >= 0.97 * (seen_by >= 3).sum()
    assert np.sqrt(np.mean(dist ** 2)) < 0.002                        # 0.05 px noise at ~6 m


def test_min_views_is_respected(scene, rng):
    cams, pans, tilts, markers = scene
    uvs = observe(cams[:3], pans[:3], tilts[:3], markers, rng)
    views = tri.make_views(cams[:3], pans[:3], tilts[:3], uvs)
    assert len(tri.match_and_triangulate(views, min_views=4)) == 0
    two = tri.make_views(cams[:2], pans[:2], tilts[:2], uvs[:2])
    assert len(tri.match_and_triangulate(two, min_views=3)) == 0
    pts = tri.match_and_triangulate(two, min_views=2)
    assert len(pts) > 10 and np.all(pts.n_views == 2)


def test_empty_step():
    assert len(tri.match_and_triangulate(tri.make_views([], [], [], []))) == 0


def test_predict_positions_is_constant_velocity():
    previous = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]])
    before = np.array([[1.0, 0.01, 1.0], [0.0, -0.02, 1.0], [2.5, 0.0, 1.0]])
    np.testing.assert_allclose(tri.predict_positions(previous, before),
                               [[0.0, 0.02, 1.0], [1.0, -0.01, 1.0], [2.0, 0.0, 1.0]], atol=1e-15)
    np.testing.assert_array_equal(tri.predict_positions(previous, np.zeros((0, 3))), previous)
    assert tri.predict_positions(np.zeros((0, 3)), before).shape == (0, 3)


def test_matcher_follows_moving_markers(scene, rng):
    cams, pans, tilts, markers = scene
    velocity = rng.normal(0, 0.003, markers.shape)                    # metres per step
    matcher = tri.StepMatcher(min_views=3, gate_px=1.0)
    steps = [[tri.CameraDetections(*frame) for frame in
              zip(cams, pans, tilts, observe(cams, pans, tilts, markers + k * velocity, rng, noise_px=0.05))]
             for k in range(6)]
    for k, views in enumerate(tri.views_of_steps(steps)):
        points = matcher(views)
        dist, which = pair(points, markers + k * velocity)
        assert len(points) == 30 and len(set(which)) == 30
        assert dist.max() < 0.005


def test_marker_hidden_behind_another_shares_the_blob(scene, rng):
    cams, pans, tilts, markers = scene
    front = markers[0]
    _, centre_world = cams[0].world_from_cam(pans[0], tilts[0])
    behind = centre_world + 1.2 * (front - centre_world)               # on camera 0's ray through `front`
    two = np.stack([front, behind])
    uvs = []
    for i, (cam, pan, tilt) in enumerate(zip(cams, pans, tilts)):
        uv, seen = cam.sees(two, pan, tilt)
        seen[1] &= i < 3                                                # `behind` is seen by cameras 0, 1, 2
        uvs.append(uv[:1] if i == 0 else uv[seen])                      # one blob for both in camera 0
    assert all(cam.sees(two, p, t)[1].all() for cam, p, t in zip(cams[:3], pans, tilts))
    views = tri.make_views(cams, pans, tilts, uvs)
    points = tri.match_and_triangulate(views, min_views=3)
    dist, which = pair(points, two)
    assert len(points) == 2 and set(which) == {0, 1} and dist.max() < 1e-6
    blob = np.flatnonzero(views.ray_camera == 0)
    assert all(blob[0] in rays for rays in points.rays)
    seen_front = sum(bool(cam.sees(front[None], p, t)[1][0]) for cam, p, t in zip(cams, pans, tilts))
    assert sorted(points.n_views.tolist()) == [3, seen_front]


@pytest.mark.parametrize("n", [12, 14])


def test_exact_rays_through_a_long_lens_give_back_the_points(scene, rng, n):
    cams, pans, tilts, markers = scene
    cams = with_lens(cams, LONG_LENSES[n])
    views = tri.make_views(cams, pans, tilts, observe(cams, pans, tilts, markers, rng))
    points = tri.match_and_triangulate(views, min_views=3)
    dist, which = pair(points, markers)
    assert len(points) == 30 and len(set(which)) == 30
    assert dist.max() < 1e-7
    assert np.all(points.residual_px < 1e-5)


def _project(cams, pans, tilts, c, X):
    return cams[c].sees(np.atleast_2d(X), pans[c], tilts[c])[0]


def _along_ray(cams, pans, tilts, c, X, distance_m):
    """``X`` moved ``distance_m`` along camera ``c``'s ray through it: the same pixel in ``c``."""
    _, centre = cams[c].world_from_cam(pans[c], tilts[c])
    return X + distance_m * (X - centre) / np.linalg.norm(X - centre)


def test_a_track_takes_its_views_when_the_pairs_are_taken(scene, rng):
    # marker 0 is seen by cameras 0, 1, 2 only, and two reflections seen by four cameras lie on its
    # rays of cameras 0 and 1: pair by pair they would take those rays first. Its track predicts it
    # where cameras 0 and 1 see it, but beyond the gate in camera 2: the two rays it gathers,
    # triangulated, find the third
    cams, pans, tilts, markers = scene
    drop = np.zeros((len(cams), len(markers)), bool)
    drop[3:, 0] = True
    uvs = observe(cams, pans, tilts, markers, rng, noise_px=0.02, drop=drop)
    for c in (0, 1):
        reflection = _along_ray(cams, pans, tilts, c, markers[0], 0.5)
        assert all(cam.sees(reflection[None], p, t)[1][0] for cam, p, t in zip(cams[3:], pans[3:], tilts[3:]))
        for k in (3, 4, 5):
            uvs[k] = np.concatenate([uvs[k], _project(cams, pans, tilts, k, reflection)])
    predicted = _along_ray(cams, pans, tilts, 0, markers[0], 0.0155)
    shift_px = [np.linalg.norm(_project(cams, pans, tilts, c, predicted) - _project(cams, pans, tilts, c, markers[0]))
                for c in range(3)]
    assert shift_px[0] < 1e-6 and shift_px[1] < 0.8 and shift_px[2] > 1.5
    views = tri.make_views(cams, pans, tilts, uvs)
    points = tri.match_and_triangulate(views, min_views=3,
                                       predicted_world=np.concatenate([predicted[None], markers[1:]]))
    dist, which = pair(points, markers)
    found = dist < 0.002
    assert set(which[found]) == set(range(len(markers)))
    mine = np.flatnonzero(found & (which == 0))
    assert len(mine) == 1 and points.n_views[mine[0]] == 3
    assert sorted(views.ray_camera[points.rays[mine[0]]].tolist()) == [0, 1, 2]


def test_marker_seen_by_three_cameras_outlives_a_wrong_candidate(scene, rng):
    # marker 0 is seen by cameras 0, 1, 2 only; the stale prediction of a marker gone lies near
    # its rays in cameras 0 and 1 and on a stray blob in camera 3, and takes those three rays
    # first. That point fails the residual test: the rays it took go back, and marker 0 is found
    cams, pans, tilts, markers = scene
    drop = np.zeros((len(cams), len(markers)), bool)
    drop[3:, 0] = True
    uvs = observe(cams, pans, tilts, markers, rng, noise_px=0.02, drop=drop)
    stale = _along_ray(cams, pans, tilts, 0, markers[0], 0.0155)
    uvs[3] = np.concatenate([uvs[3], _project(cams, pans, tilts, 3, stale)])
    views = tri.make_views(cams, pans, tilts, uvs)
    points = tri.match_and_triangulate(views, min_views=3, predicted_world=np.concatenate([markers[1:], stale[None]]))
    dist, which = pair(points, markers)
    assert np.all(dist < 0.002) and len(points) == len(markers) and set(which) == set(range(len(markers)))
    stray = np.flatnonzero(views.ray_camera == 3)[-1]
    assert not any(stray in rays for rays in points.rays)
    assert points.n_views[which == 0].tolist() == [3]


@pytest.mark.parametrize("seed", [0, 3, 5])


def test_no_ghost_nor_second_point_from_leftover_rays(scene, seed):
    # views missing, views off by 0.7 px (dropped as beyond the residual limit, their rays given
    # back), stray blobs, tracks for half the markers: every marker seen by three cameras is
    # found once, and the rays left over make nothing
    cams, pans, tilts, markers = scene
    rng = np.random.default_rng(seed)
    drop = rng.random((len(cams), len(markers))) < 0.3
    uvs = []
    for i, (cam, pan, tilt) in enumerate(zip(cams, pans, tilts)):
        uv, seen = cam.sees(markers, pan, tilt)
        uv = uv[seen & ~drop[i]] + rng.normal(0, 0.02, ((seen & ~drop[i]).sum(), 2))
        off = rng.random(len(uv)) < 0.2
        angle = rng.uniform(0, 2 * np.pi, off.sum())
        uv[off] += 0.7 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        uv = np.concatenate([uv, rng.uniform(0, 500, (20, 2))])
        uvs.append(uv[rng.permutation(len(uv))])
    views = tri.make_views(cams, pans, tilts, uvs)
    predicted = markers[rng.random(len(markers)) < 0.5] + rng.normal(0, 0.002, (1, 3))
    points = tri.match_and_triangulate(views, min_views=3, predicted_world=predicted)
    dist, which = pair(points, markers)
    assert np.all(dist < 0.01)                                        # no ghost
    assert len(set(which)) == len(which)                              # one point per marker
    assert set(which) == set(np.flatnonzero((~drop).sum(axis=0) >= 3))
    for rays in points.rays:
        assert len(set(views.ray_camera[rays])) == len(rays)          # one ray per camera


def test_points_and_no_points():
    points = tri.Points(np.ones((2, 3)), np.array([3, 4]), np.zeros(2), [np.arange(3), np.arange(4)])
    assert len(points) == 2
    assert len(tri.Points.empty()) == 0 and tri.Points.empty().markers_world.shape == (0, 3)


def test_the_names_of_the_modules_below_are_given_here():
    from mocaptools.triangulation import matching, solver as pointsolver, views as stepviews

    assert tri.views_of_steps is stepviews.views_of_steps and tri.StepViews is stepviews.StepViews
    assert tri.solve3x3 is pointsolver.solve3x3 and tri.triangulate is pointsolver.triangulate
    assert tri.lens_residuals is pointsolver.lens_residuals and tri.residual_limit is matching.residual_limit
