import numpy as np
import pytest
from multiview_scene import LONG_LENSES, scene, with_lens  # noqa: F401 - scene is a fixture

from mocaptools.triangulation import solver as ps
from mocaptools.triangulation.views import make_views


def test_triangulate_is_least_squares_in_pixels(scene, rng):
    cams, pans, tilts, markers = scene
    uvs = [cam.sees(markers[:1], p, t)[0] for cam, p, t in zip(cams, pans, tilts)]
    views = make_views(cams, pans, tilts, uvs)
    n = len(views.rays_world)
    xyz, residual = ps.triangulate(views, np.zeros(n, int), np.arange(n), 1)
    np.testing.assert_allclose(xyz[0], markers[0], atol=1e-9)
    assert residual.max() < 1e-6


@pytest.mark.parametrize("n", [5, 12, 14])


def test_residuals_kernel_is_the_projection_through_the_lens(scene, rng, n):
    from mocaptools.camera import project

    cams, pans, tilts, markers = scene
    if n != 5:
        cams = with_lens(cams, LONG_LENSES[n])
    views = make_views(cams, pans, tilts, [np.zeros((0, 2))] * len(cams))
    n_pairs = 400
    X = markers[rng.integers(0, len(markers), 50)] + rng.normal(0, 0.05, (50, 3))
    point_of = rng.integers(0, len(X), n_pairs)
    ray_camera = rng.integers(0, len(cams), n_pairs)
    uv = rng.uniform(0, 500, (n_pairs, 2))
    got = ps.lens_residuals(X, point_of, np.arange(n_pairs), ray_camera, views.R_cam_world, views.t_cam_world,
                                views.lens, uv)
    points_cam = np.einsum("nij,nj->ni", views.R_cam_world[ray_camera], X[point_of]) + views.t_cam_world[ray_camera]
    expected = np.array([np.hypot(*(project(p, cams[c].intrinsics) - q))
                         for p, c, q in zip(points_cam, ray_camera, uv)])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    behind = (views.centres_world[0] - 5.0 * views.R_cam_world[0, 2])[None, :]   # 5 m behind camera 0
    zero = np.zeros(1, np.int64)
    assert np.isnan(ps.lens_residuals(behind, zero, zero, zero, views.R_cam_world, views.t_cam_world,
                                          views.lens, uv[:1])[0])


def test_solve3x3_solves_and_tells_a_singular_system(rng):
    A = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    b = rng.normal(size=3)
    out = np.empty(3)
    assert ps.solve3x3(A, b, out)
    np.testing.assert_allclose(out, np.linalg.solve(A, b), rtol=1e-12)
    singular = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]])
    assert not ps.solve3x3(singular, b, out)
    assert not out.any()


def test_ideal_residuals_are_nan_behind_the_camera(scene):
    cams, pans, tilts, _ = scene
    views = make_views(cams[:1], pans[:1], tilts[:1], [np.array([[320.0, 240.0]])])
    behind = views.centres_world - 5.0 * views.R_cam_world[0, 2][None, :]
    zero = np.zeros(1, np.int64)
    got = ps.ideal_residuals(behind, zero, zero, zero, views.R_cam_world, views.t_cam_world, views.xy_ideal,
                             views.focal_px)
    assert np.isnan(got[0])
