import cv2
import numpy as np
import pytest

from mocaptools.camera import Intrinsics, distort, project, undistort, unproject
from mocaptools.errors import ShapeError

LENS = Intrinsics(612.0, 609.5, 258.2, 261.7, [-0.18, 0.09, 4e-4, -3e-4, -0.01])


def _points(rng, n=500):
    xy = rng.uniform(-0.45, 0.45, (n, 2))
    z = rng.uniform(1.5, 9.0, n)
    return np.column_stack([xy * z[:, None], z])


def test_project_matches_opencv(rng):
    pts = _points(rng)
    expected, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), LENS.matrix, LENS.dist)
    np.testing.assert_allclose(project(pts, LENS), expected[:, 0, :], atol=1e-9)


def test_project_then_unproject_returns_the_ray(rng):
    pts = _points(rng)
    rays = unproject(project(pts, LENS), LENS)
    np.testing.assert_allclose(rays, pts / np.linalg.norm(pts, axis=1, keepdims=True), atol=1e-11)


def test_undistort_inverts_distort_over_the_image(rng):
    xy = rng.uniform(-0.5, 0.5, (1000, 2))
    np.testing.assert_allclose(undistort(distort(xy, LENS.dist), LENS.dist), xy, atol=1e-12)


def test_vectorised_over_leading_dimensions(rng):
    pts = _points(rng, 24).reshape(2, 3, 4, 3)
    uv = project(pts, LENS)
    assert uv.shape == (2, 3, 4, 2)
    np.testing.assert_allclose(uv.reshape(-1, 2), project(pts.reshape(-1, 3), LENS))
    assert unproject(uv, LENS).shape == (2, 3, 4, 3)


def test_points_behind_the_camera_are_nan():
    uv = project(np.array([[0.1, 0.1, -2.0], [0.0, 0.0, 0.0], [0.1, 0.1, 2.0]]), LENS)
    assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all()


def test_shape_errors():
    with pytest.raises(ShapeError, match=r"`points_cam` to have shape \(\.\.\., 3\), got \(5, 2\)"):
        project(np.zeros((5, 2)), LENS)
    with pytest.raises(ShapeError, match=r"`uv_px` to have shape \(\.\.\., 2\), got \(4, 3\)"):
        unproject(np.zeros((4, 3)), LENS)
    with pytest.raises(ShapeError, match="4 or 5 coefficients, got 3"):
        Intrinsics(1.0, 1.0, 0.0, 0.0, [0.1, 0.2, 0.3])


def test_four_coefficients_mean_k3_zero():
    assert Intrinsics(1.0, 1.0, 0.0, 0.0, [0.1, 0.2, 0.3, 0.4]).dist.tolist() == [0.1, 0.2, 0.3, 0.4, 0.0]
