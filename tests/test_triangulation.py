import numpy as np
import pytest

from mocaptools import triangulation as tri


@pytest.fixture
def scene(studio, rng):
    """Six true cameras aimed at a subject, 30 markers in a 1 m box around it."""
    from mocaptools.simulation import aim

    centre = np.array([0.5, -0.3, 1.0])
    markers = centre + rng.uniform(-0.4, 0.4, (30, 3)) * [1, 1, 2]
    cams, pans, tilts = [], [], []
    for cam in studio.true_rig:
        pan, tilt = aim(cam, centre[None, :])
        cams.append(cam)
        pans.append(float(pan[0]))
        tilts.append(float(tilt[0]))
    return cams, pans, tilts, markers


def _observe(cams, pans, tilts, markers, rng, noise_px=0.0, drop=None):
    uvs = []
    for i, (cam, pan, tilt) in enumerate(zip(cams, pans, tilts)):
        uv, seen = cam.sees(markers, pan, tilt)
        if drop is not None:
            seen &= ~drop[i]
        uv = uv[seen] + rng.normal(0, noise_px, (seen.sum(), 2))
        uvs.append(uv[rng.permutation(len(uv))])            # unlabeled: any order
    return uvs


def _pair(points, markers):
    D = np.linalg.norm(points.xyz[:, None, :] - markers[None, :, :], axis=2)
    return D.min(axis=1), D.argmin(axis=1)


def test_exact_rays_give_back_the_points(scene, rng):
    cams, pans, tilts, markers = scene
    views = tri.make_views(cams, pans, tilts, _observe(cams, pans, tilts, markers, rng))
    points = tri.match_and_triangulate(views, min_views=3)
    dist, which = _pair(points, markers)
    assert len(points) == 30 and len(set(which)) == 30
    assert dist.max() < 1e-7
    assert np.all(points.residual_px < 1e-5) and np.all(points.n_views >= 3)


def test_noise_spurious_blobs_and_missing_views(scene, rng):
    cams, pans, tilts, markers = scene
    drop = rng.random((len(cams), len(markers))) < 0.3               # each view missing with p = 0.3
    uvs = _observe(cams, pans, tilts, markers, rng, noise_px=0.05, drop=drop)
    uvs = [np.concatenate([uv, rng.uniform(0, 500, (5, 2))]) for uv in uvs]   # spurious blobs
    views = tri.make_views(cams, pans, tilts, uvs)
    points = tri.match_and_triangulate(views, min_views=3, gate_px=1.0)
    dist, which = _pair(points, markers)
    seen_by = (~drop).sum(axis=0)
    ghosts = dist > 0.01
    assert ghosts.sum() == 0
    assert len(set(which[~ghosts])) >= 0.97 * (seen_by >= 3).sum()
    assert np.sqrt(np.mean(dist ** 2)) < 0.002                        # 0.05 px noise at ~6 m


def test_min_views_is_respected(scene, rng):
    cams, pans, tilts, markers = scene
    uvs = _observe(cams[:3], pans[:3], tilts[:3], markers, rng)
    views = tri.make_views(cams[:3], pans[:3], tilts[:3], uvs)
    assert len(tri.match_and_triangulate(views, min_views=4)) == 0
    two = tri.make_views(cams[:2], pans[:2], tilts[:2], uvs[:2])
    assert len(tri.match_and_triangulate(two, min_views=3)) == 0
    pts = tri.match_and_triangulate(two, min_views=2)
    assert len(pts) > 10 and np.all(pts.n_views == 2)


def test_triangulate_is_least_squares_in_pixels(scene, rng):
    cams, pans, tilts, markers = scene
    uvs = [cam.sees(markers[:1], p, t)[0] for cam, p, t in zip(cams, pans, tilts)]
    views = tri.make_views(cams, pans, tilts, uvs)
    n = len(views.rays_world)
    xyz, residual = tri.triangulate(views, np.zeros(n, int), np.arange(n), 1)
    np.testing.assert_allclose(xyz[0], markers[0], atol=1e-9)
    assert residual.max() < 1e-6


def test_empty_step():
    assert len(tri.match_and_triangulate(tri.make_views([], [], [], []))) == 0


def test_views_of_steps_equal_make_views(scene, rng):
    cams, pans, tilts, markers = scene
    steps, single = [], []
    for k in range(3):
        p = [pan + 0.01 * k for pan in pans]
        t = [tilt - 0.005 * k for tilt in tilts]
        uvs = _observe(cams, p, t, markers + 0.01 * k, rng, noise_px=0.05)
        if k == 1:
            uvs[2] = uvs[2][:0]                                        # a camera that saw nothing
        steps.append(list(zip(cams, p, t, uvs)))
        single.append(tri.make_views(cams, p, t, uvs))
    for batched, alone in zip(tri.views_of_steps(steps), single):
        for name in ("R_cam_world", "t_cam_world", "centres_world", "ray_camera", "rays_world", "xy_ideal",
                     "uv_px", "focal_px"):
            np.testing.assert_allclose(getattr(batched, name), getattr(alone, name), rtol=0, atol=1e-12)


def test_step_views_built_by_hand_match_the_same(scene, rng):
    cams, pans, tilts, markers = scene
    views = tri.make_views(cams, pans, tilts, _observe(cams, pans, tilts, markers, rng, noise_px=0.05))
    by_hand = tri.StepViews(list(views.cameras), views.R_cam_world.copy(), views.t_cam_world.copy(),
                            views.centres_world.copy(), views.ray_camera.astype(np.int32), views.rays_world.copy(),
                            views.xy_ideal.copy(), views.uv_px.copy())
    np.testing.assert_array_equal(by_hand.focal_px, [0.5 * (c.intrinsics.fx + c.intrinsics.fy) for c in cams])
    a, b = tri.match_and_triangulate(views), tri.match_and_triangulate(by_hand)
    assert len(a) == len(b) == 30
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.n_views, b.n_views)
    assert all(np.array_equal(r, s) for r, s in zip(a.rays, b.rays))
    for rays, n in zip(a.rays, a.n_views):                            # one ray per camera of the point
        assert len(rays) == n == len(set(views.ray_camera[rays]))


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
    steps = [list(zip(cams, pans, tilts, _observe(cams, pans, tilts, markers + k * velocity, rng, noise_px=0.05)))
             for k in range(6)]
    for k, views in enumerate(tri.views_of_steps(steps)):
        points = matcher(views)
        dist, which = _pair(points, markers + k * velocity)
        assert len(points) == 30 and len(set(which)) == 30
        assert dist.max() < 0.005


def test_marker_hidden_behind_another_shares_the_blob(scene, rng):
    cams, pans, tilts, markers = scene
    front = markers[0]
    R_wc, t_wc = cams[0].world_from_cam(pans[0], tilts[0])
    behind = t_wc + 1.2 * (front - t_wc)                               # on camera 0's ray through `front`
    two = np.stack([front, behind])
    uvs = []
    for i, (cam, pan, tilt) in enumerate(zip(cams, pans, tilts)):
        uv, seen = cam.sees(two, pan, tilt)
        seen[1] &= i < 3                                                # `behind` is seen by cameras 0, 1, 2
        uvs.append(uv[:1] if i == 0 else uv[seen])                      # one blob for both in camera 0
    assert all(cam.sees(two, p, t)[1].all() for cam, p, t in zip(cams[:3], pans, tilts))
    views = tri.make_views(cams, pans, tilts, uvs)
    points = tri.match_and_triangulate(views, min_views=3)
    dist, which = _pair(points, two)
    assert len(points) == 2 and set(which) == {0, 1} and dist.max() < 1e-6
    blob = np.flatnonzero(views.ray_camera == 0)
    assert all(blob[0] in rays for rays in points.rays)
    seen_front = sum(bool(cam.sees(front[None], p, t)[1][0]) for cam, p, t in zip(cams, pans, tilts))
    assert sorted(points.n_views.tolist()) == [3, seen_front]
