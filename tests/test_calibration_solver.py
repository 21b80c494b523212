"""The maximum-likelihood fit (mocaptools.calibration.solver): Levenberg-Marquardt recovers a camera
from exact observations, robustly with outliers under the Huber loss, and its covariance scales
with the noise."""

import numpy as np
import pytest

from mocaptools.calibration.model import PARAMETER_INDEX, CameraModel, FitOptions, JointReadings, free_mask
from mocaptools.calibration.solver import covariance, solve
from mocaptools.calibration.correspondences import Matches

FREE = ("fx", "fy", "home_rx", "home_ry", "home_rz", "pan_dir_a", "pan_dir_b")


def _observations(studio, rng, n=300, noise_px=0.0):
    cam = studio.true_rig["cam4"].replace(joint_harmonics={"pan": (), "tilt": ()})
    model = CameraModel(cam)
    pan, tilt = rng.uniform(-1.0, 1.0, n), rng.uniform(-0.5, 0.5, n)
    uv_px = np.stack([rng.uniform(50, cam.width - 50, n), rng.uniform(50, cam.height - 50, n)], axis=1)
    origin_world, rays_world = cam.rays_world(uv_px[:, None, :], *cam.joint_angles(pan, tilt))
    points_world = origin_world + rays_world[:, 0, :] * rng.uniform(2.0, 6.0, n)[:, None]
    # each observation its own "control point"
    matches = Matches(np.arange(n), np.arange(n), uv_px + rng.normal(0, noise_px, (n, 2)) if noise_px else uv_px,
                      pan, tilt)
    return model, matches, JointReadings.fixed(pan, tilt), points_world


def _perturbed(model):
    x = model.x0.copy()
    for name, value in {"fx": 15.0, "fy": -10.0, "home_rx": 4e-3, "home_rz": -3e-3, "pan_dir_b": 2e-3}.items():
        x[PARAMETER_INDEX[name]] += value
    return x


def test_recovers_the_camera_from_exact_observations(studio, rng):
    model, matches, readings, points_world = _observations(studio, rng)
    mask = free_mask(FREE, FitOptions())
    start = _perturbed(model)
    solution = solve(model, start, mask, matches, readings, points_world, None)
    np.testing.assert_allclose(solution.x[mask], model.x0[mask], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(solution.x[~mask], start[~mask])          # the rest held
    assert np.abs(solution.residuals_px).max() < 1e-5
    assert solution.residuals_px.shape == (len(matches), 2)
    assert solution.jac.shape == (2 * len(matches) + 6, int(mask.sum()))
    assert 1 <= solution.iterations <= 40


def test_the_huber_loss_keeps_outliers_from_pulling_the_fit(studio, rng):
    model, matches, readings, points_world = _observations(studio, rng)
    uv_px = matches.uv_px.copy()
    uv_px[::10] += rng.uniform(20, 40, (len(uv_px[::10]), 2))             # 10 % gross outliers
    spoilt = Matches(matches.frame, matches.point, uv_px, matches.pan_rad, matches.tilt_rad)
    mask = free_mask(FREE, FitOptions())
    robust = solve(model, _perturbed(model), mask, spoilt, readings, points_world, 0.5)
    plain = solve(model, _perturbed(model), mask, spoilt, readings, points_world, None)
    fx = PARAMETER_INDEX["fx"]
    assert abs(robust.x[fx] - model.x0[fx]) < 0.1 < 0.5 < abs(plain.x[fx] - model.x0[fx])
    inliers = np.ones(len(matches), bool)
    inliers[::10] = False
    # the inliers' residuals: a few hundredths of a pixel against pixels
    robust_px, plain_px = (np.median(np.linalg.norm(s.residuals_px[inliers], axis=1)) for s in (robust, plain))
    assert robust_px < 0.1 and plain_px > 20 * robust_px


def test_covariance_scales_with_the_noise(studio, rng):
    stds = []
    for noise_px in (0.1, 0.4):
        model, matches, readings, points_world = _observations(studio, np.random.default_rng(5), noise_px=noise_px)
        mask = free_mask(FREE, FitOptions())
        solution = solve(model, model.x0.copy(), mask, matches, readings, points_world, None)
        cov = covariance(solution, len(matches))
        assert cov.shape == (len(FREE), len(FREE))
        np.testing.assert_allclose(cov, cov.T, rtol=1e-9, atol=1e-300)
        assert (np.linalg.eigvalsh(cov) > -1e-12 * np.abs(cov).max()).all()
        stds.append(np.sqrt(np.diag(cov)))
    assert stds[1] / stds[0] == pytest.approx(np.full(len(FREE), 4.0), rel=0.05)
