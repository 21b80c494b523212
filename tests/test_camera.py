import cv2
import numpy as np
import pytest

from mocaptools.camera import (
    Intrinsics,
    distort,
    distort_point,
    distort_point_at,
    project,
    tilt_matrix,
    undistort,
    unproject,
)
from mocaptools.errors import ShapeError

LENS = Intrinsics(612.0, 609.5, 258.2, 261.7, [-0.18, 0.09, 4e-4, -3e-4, -0.01])

# Realistic lenses of each of OpenCV's forms for a 512 x 528 image (corners at a
# normalised radius of about 0.85): a barrel lens; the same with a rational
# denominator; a rational fit as cv2.calibrateCamera(CALIB_RATIONAL_MODEL) gives
# them (large coefficients that nearly cancel); thin prism; tilted sensor.
_BASE = [-0.18, 0.09, 4e-4, -3e-4, -0.01]
LENSES = {
    "5": _BASE,
    "8": _BASE + [0.05, 0.02, 0.003],
    "8-calibrated": [1.82, 0.93, 1.1e-4, -2.3e-4, 0.048, 2.07, 1.61, 0.26],
    "12": _BASE + [0.05, 0.02, 0.003, 1.2e-3, -4e-4, -9e-4, 3e-4],
    "14": _BASE + [0.05, 0.02, 0.003, 1.2e-3, -4e-4, -9e-4, 3e-4, 0.004, -0.003],
}
WIDTH, HEIGHT = 512, 528


def _intrinsics(name: str) -> Intrinsics:
    return Intrinsics(430.0, 431.5, 255.5, 263.5, LENSES[name])


def _points(rng, n=500, half_width=0.45):
    xy = rng.uniform(-half_width, half_width, (n, 2))
    z = rng.uniform(1.5, 9.0, n)
    return np.column_stack([xy * z[:, None], z])


def _image_grid(n=41):
    """Pixels over the whole image, border and corners included."""
    u, v = np.meshgrid(np.linspace(-0.5, WIDTH - 0.5, n), np.linspace(-0.5, HEIGHT - 0.5, n))
    return np.column_stack([u.ravel(), v.ravel()])


def _cv_undistort(uv, intr):
    """OpenCV's undistortPoints iterated to convergence (its default stops after 5 steps)."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-13)
    return cv2.undistortPoints(uv[:, None, :], intr.matrix, intr.dist, None, None, None, criteria)[:, 0, :]


def test_project_matches_opencv(rng):
    pts = _points(rng)
    expected, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), LENS.matrix, LENS.dist)
    np.testing.assert_allclose(project(pts, LENS), expected[:, 0, :], atol=1e-9)


@pytest.mark.parametrize("name", LENSES)
def test_project_matches_opencv_for_every_form_over_the_image(name, rng):
    intr = _intrinsics(name)
    rays = unproject(_image_grid(), intr)               # points seen all over the image, corners too
    pts = np.concatenate([rays * rng.uniform(1.0, 9.0, (len(rays), 1)), _points(rng, half_width=0.6)])
    expected, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), intr.matrix, intr.dist)
    np.testing.assert_allclose(project(pts, intr), expected[:, 0, :], rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", LENSES)
def test_unproject_matches_opencv_over_the_whole_image(name):
    intr = _intrinsics(name)
    uv = _image_grid()
    rays = unproject(uv, intr)
    xy = rays[:, :2] / rays[:, 2:]
    np.testing.assert_allclose(xy, _cv_undistort(uv, intr), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(project(rays, intr), uv, rtol=0, atol=1e-9)     # and back: the same pixels


@pytest.mark.parametrize("name", LENSES)
def test_undistort_inverts_distort_over_the_image(name, rng):
    dist = LENSES[name]
    xy = undistort(rng.uniform(-0.62, 0.62, (2000, 2)), dist)            # ideal points of the whole image
    np.testing.assert_allclose(undistort(distort(xy, dist), dist), xy, rtol=0, atol=1e-12)


def test_undistort_inverts_distort_over_the_image_5_terms(rng):
    xy = rng.uniform(-0.5, 0.5, (1000, 2))
    np.testing.assert_allclose(undistort(distort(xy, LENS.dist), LENS.dist), xy, atol=1e-12)


def test_project_then_unproject_returns_the_ray(rng):
    pts = _points(rng)
    rays = unproject(project(pts, LENS), LENS)
    np.testing.assert_allclose(rays, pts / np.linalg.norm(pts, axis=1, keepdims=True), atol=1e-11)


@pytest.mark.parametrize("name", LENSES)
def test_compiled_scalar_model_is_distort(name, rng):
    intr = _intrinsics(name)
    xy = rng.uniform(-0.7, 0.7, (50, 2))
    expected = distort(xy, intr.dist)
    got = np.array([distort_point(x, y, intr.dist14) for x, y in xy])
    np.testing.assert_array_equal(got, expected)
    row = np.concatenate([[intr.fx, intr.fy, intr.cx, intr.cy], intr.dist14])     # a lens table's row
    np.testing.assert_array_equal(np.array([distort_point_at(x, y, row, 4) for x, y in xy]), expected)


def test_tilt_is_opencvs_homography():
    np.testing.assert_array_equal(tilt_matrix(0.0, 0.0), np.eye(3))
    tau_x, tau_y = 0.01, -0.02
    M = tilt_matrix(tau_x, tau_y)
    xd = np.array([0.3, -0.2])
    lens14 = [0.0] * 12 + [tau_x, tau_y]                   # tilt alone: a homography of the ideal point
    h = M @ np.array([*xd, 1.0])
    np.testing.assert_allclose(distort(xd, lens14), h[:2] / h[2], atol=1e-15)
    expected, _ = cv2.projectPoints(np.array([[*xd, 1.0]]), np.zeros(3), np.zeros(3), np.eye(3), np.array(lens14))
    np.testing.assert_allclose(h[:2] / h[2], expected[0, 0], atol=1e-14)


def test_vectorised_over_leading_dimensions(rng):
    for intr in (LENS, _intrinsics("14")):
        pts = _points(rng, 24).reshape(2, 3, 4, 3)
        uv = project(pts, intr)
        assert uv.shape == (2, 3, 4, 2)
        np.testing.assert_allclose(uv.reshape(-1, 2), project(pts.reshape(-1, 3), intr))
        assert unproject(uv, intr).shape == (2, 3, 4, 3)
        assert distort(np.zeros(2), intr.dist).shape == (2,)
        assert undistort(np.zeros((0, 2)), intr.dist).shape == (0, 2)


def test_points_behind_the_camera_are_nan():
    for intr in (LENS, _intrinsics("12")):
        uv = project(np.array([[0.1, 0.1, -2.0], [0.0, 0.0, 0.0], [0.1, 0.1, 2.0]]), intr)
        assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all()


def test_nan_pixels_stay_nan():
    rays = unproject(np.array([[np.nan, 10.0], [100.0, 200.0]]), _intrinsics("8"))
    assert np.isnan(rays[0]).all() and np.isfinite(rays[1]).all()


def test_no_distortion_is_the_pinhole(rng):
    intr = Intrinsics(500.0, 500.0, 256.0, 256.0, [0.0] * 14)
    uv = rng.uniform(0, 512, (20, 2))
    rays = unproject(uv, intr)
    np.testing.assert_allclose(rays[:, :2] / rays[:, 2:], (uv - 256.0) / 500.0, atol=1e-15)


def test_shape_errors():
    with pytest.raises(ShapeError, match=r"`points_cam` to have shape \(\.\.\., 3\), got \(5, 2\)"):
        project(np.zeros((5, 2)), LENS)
    with pytest.raises(ShapeError, match=r"`uv_px` to have shape \(\.\.\., 2\), got \(4, 3\)"):
        unproject(np.zeros((4, 3)), LENS)
    with pytest.raises(ShapeError, match=r"`xy` to have shape \(\.\.\., 2\), got \(3,\)"):
        distort(np.zeros(3), LENS.dist)
    for n in (1, 3, 6, 7, 9, 13, 15):
        with pytest.raises(ShapeError, match=f"4, 5, 8, 12 or 14 coefficients, got {n}"):
            Intrinsics(1.0, 1.0, 0.0, 0.0, [0.1] * n)
    with pytest.raises(ShapeError, match="4, 5, 8, 12 or 14 coefficients, got 6"):
        distort(np.zeros(2), [0.0] * 6)


def test_four_coefficients_mean_k3_zero():
    assert Intrinsics(1.0, 1.0, 0.0, 0.0, [0.1, 0.2, 0.3, 0.4]).dist.tolist() == [0.1, 0.2, 0.3, 0.4, 0.0]


@pytest.mark.parametrize("n", [5, 8, 12, 14])
def test_dist_keeps_its_length_and_pads_to_14(n):
    given = np.arange(1, n + 1) * 1e-3
    intr = Intrinsics(1.0, 1.0, 0.0, 0.0, given)
    np.testing.assert_array_equal(intr.dist, given)
    np.testing.assert_array_equal(intr.dist14, np.concatenate([given, np.zeros(14 - n)]))
    with pytest.raises(ValueError):
        intr.dist[0] = 1.0                                 # read-only: dist14 cannot go stale
    assert len(Intrinsics(1.0, 1.0, 0.0, 0.0).dist) == 5
