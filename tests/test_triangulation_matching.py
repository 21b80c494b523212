import numpy as np
import pytest
from multiview_scene import observe, pair, scene  # noqa: F401 - scene is a fixture

from mocaptools.triangulation import matching
from mocaptools import triangulation as tri


def test_views_a_triangulated_point_predicts_are_taken(scene, rng):
    # predictions 8 mm off gather only some of each marker's views; the points they give
    # take the rest (and no second point is made of the views left over)
    cams, pans, tilts, markers = scene
    views = tri.make_views(cams, pans, tilts, observe(cams, pans, tilts, markers, rng, noise_px=0.02))
    offsets = rng.normal(0, 1, markers.shape)
    predicted = markers + 0.008 * offsets / np.linalg.norm(offsets, axis=1, keepdims=True)
    gathered = matching._support_kernel(predicted, views.centres_world, views.rays_world,
                                   views.ray_camera.astype(np.int64), np.ones(len(views.rays_world), bool),
                                   views.focal_px, 1.0, len(cams))[0]
    assert (gathered >= 0).sum() < 0.9 * gathered.size           # the predictions alone miss views
    points = tri.match_and_triangulate(views, min_views=3, predicted_world=predicted)
    dist, which = pair(points, markers)
    assert len(points) == len(markers) and set(which) == set(range(len(markers))) and dist.max() < 0.002
    assert np.all(points.n_views == len(cams))


def test_residual_limit_is_six_robust_sigmas_within_its_bounds():
    residual_px = np.full(20, 0.02)
    assert matching.residual_limit(residual_px, 1.0) == pytest.approx(6.0 * 1.4826 * 0.02, rel=1e-12)
    assert matching.residual_limit(residual_px[:7], 1.0) == 1.0          # too few to tell the noise
    assert matching.residual_limit(np.full(20, 0.5), 1.0) == 1.0
    assert matching.residual_limit(np.full(20, 1e-4), 1.0) == 0.05
    with_inf = np.concatenate([np.full(20, 0.02), [np.inf, np.nan]])
    assert matching.residual_limit(with_inf, 1.0) == pytest.approx(6.0 * 1.4826 * 0.02, rel=1e-12)


def test_match_step_gives_each_point_its_rays_in_camera_order(scene, rng):
    cams, pans, tilts, markers = scene
    views = tri.make_views(cams, pans, tilts, observe(cams, pans, tilts, markers, rng, noise_px=0.02))
    f = np.ascontiguousarray
    markers_world, n_views, residual_px, rays = matching.match_step(
        f(views.centres_world), f(views.rays_world), f(views.ray_camera, np.int64), f(views.R_cam_world),
        f(views.t_cam_world), f(views.xy_ideal), f(views.uv_px), f(views.lens), np.zeros((0, 3)), 3, 1.0, 1.0, 0.3)
    assert len(markers_world) == len(n_views) == len(residual_px) == len(markers)
    assert n_views.sum() == len(rays) and len(set(rays.tolist())) == len(rays)
    start = 0
    for n in n_views:
        cameras = views.ray_camera[rays[start:start + n]]
        assert np.all(np.diff(cameras) > 0)
        start += n
