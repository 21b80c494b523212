"""refine_bundle: the reprojection errors, triangulation, reduced normal equations and fits of refine."""

import numpy as np
import pytest

import refine_synthetic
from mocaptools.refine.bundle import Bundle, levenberg_marquardt, reject_outliers, rms_px, robust_fit
from mocaptools.refine.model import N_PARAMS, StageModel


@pytest.fixture(scope="module")
def bundle(refine_problem):
    return Bundle(StageModel(refine_problem.rig, refine_problem.obs), refine_problem.views)


def _perturbed(theta):
    theta = theta.copy()
    rng = np.random.default_rng(2)
    theta[:, 0] += rng.normal(0, 0.3, len(theta))
    theta[:, 1:3] += rng.normal(0, 1e-4, (len(theta), 2))
    theta[:, 3:7] += rng.normal(0, 1e-4, (len(theta), 4))
    theta[:, 7:9] += rng.normal(0, 1e-5, (len(theta), 2))
    return theta


def test_residuals_vanish_at_the_truth(bundle, refine_problem):
    e = bundle.residuals(refine_problem.theta_true, refine_problem.points_world)
    assert e.shape == (len(refine_problem.views), 2) and np.abs(e).max() < 1e-6
    assert bundle.cost(refine_problem.theta_true, refine_problem.points_world) < 1e-12
    moved = refine_problem.points_world + [0.002, 0.0, 0.0]
    assert rms_px(bundle.residuals(refine_problem.theta_true, moved)) > 0.1


def test_triangulate_recovers_the_points(bundle, refine_problem):
    start = refine_problem.points_world + np.random.default_rng(0).normal(0, 0.01, refine_problem.points_world.shape)
    before = start.copy()
    X = bundle.triangulate(refine_problem.theta_true, start, iterations=10)
    assert np.array_equal(start, before)                        # the start is not changed
    assert np.allclose(X, refine_problem.points_world, atol=1e-7, rtol=0)


def test_points_of_the_wrong_shape_are_an_error(bundle, refine_problem):
    with pytest.raises(ValueError, match=r"Expected points and velocities of shape \(40, 3\), got \(39, 3\)"):
        bundle.residuals(refine_problem.theta_true, refine_problem.points_world[:-1])


def test_reduced_normal_equations_against_numeric_jacobians(bundle, refine_problem):
    theta = _perturbed(refine_problem.theta_true)
    X = bundle.triangulate(theta, refine_problem.points_world, iterations=20)   # the points' gradient vanishes
    eq = bundle.normal_equations(theta, X)
    e = bundle.residuals(theta, X)
    assert np.allclose(eq.errors_px, e, atol=1e-12, rtol=0) and rms_px(e) > 0.05

    def column(f, h):
        return ((f(h) - f(-h)) / (2 * h)).ravel()

    n_cams = len(theta)
    J_t = np.zeros((e.size, n_cams * N_PARAMS))
    for i in range(n_cams * N_PARAMS):
        def shifted(h, i=i):
            t = theta.copy()
            t.flat[i] += h
            return bundle.residuals(t, X)
        J_t[:, i] = column(shifted, 1e-6)
    J_X = np.zeros((e.size, X.size))
    for i in range(X.size):
        def moved(h, i=i):
            x = X.copy()
            x.flat[i] += h
            return bundle.residuals(theta, x)
        J_X[:, i] = column(moved, 1e-7)
    r = e.ravel()
    C = J_X.T @ J_X
    S = J_t.T @ J_t - J_t.T @ J_X @ np.linalg.solve(C, J_X.T @ J_t)
    g = J_t.T @ r - J_t.T @ J_X @ np.linalg.solve(C, J_X.T @ r)
    scale = np.sqrt(np.maximum(np.diag(S), 1e-12))
    assert np.allclose(eq.normal / scale[:, None] / scale[None, :], S / scale[:, None] / scale[None, :], atol=1e-4)
    assert np.allclose(eq.gradient, g, atol=1e-4 * np.abs(g).max())
    assert np.allclose(eq.normal, eq.normal.T)


def test_levenberg_marquardt_recovers_the_offsets(bundle, refine_problem):
    free = np.zeros_like(refine_problem.theta_true, dtype=bool)
    free[:, 0] = True
    fit = levenberg_marquardt(bundle, bundle.model.theta0, refine_problem.points_world + 0.003, free)
    assert np.allclose(fit.theta[:, 0], refine_problem.theta_true[:, 0], atol=1e-4, rtol=0)
    assert np.array_equal(fit.theta[:, 1:], bundle.model.theta0[:, 1:])          # the others stay
    assert fit.normal.shape == (3, 3) and rms_px(fit.errors_px) < 1e-4 and fit.bundle is bundle
    assert np.allclose(fit.points_world, refine_problem.points_world, atol=1e-6, rtol=0)


def test_robust_fit_rejects_a_gross_outlier(studio):
    problem = refine_synthetic.make_problem(studio.true_rig.select(["cam1", "cam2", "cam3"]), noise_px=0.02)
    views = problem.views
    bad = 7
    views.xy_ideal[bad] += 20.0 / problem.rig["cam2"].intrinsics.fx      # 20 px off
    model = StageModel(problem.rig, problem.obs)
    free = np.zeros_like(problem.theta_true, dtype=bool)
    free[:, 0] = True
    fit = robust_fit(model, views, model.theta0, problem.points_world, free)
    kept = fit.bundle.views
    assert problem.views.blob[bad] not in kept.blob and len(kept) >= len(views) - 3
    assert np.allclose(fit.theta[:, 0], problem.theta_true[:, 0], atol=0.05, rtol=0)
    assert rms_px(fit.errors_px) < 0.05


def test_reject_outliers_keeps_all_within_the_noise(bundle, refine_problem):
    e = np.random.default_rng(3).normal(0, 0.1, (len(refine_problem.views), 2))
    assert reject_outliers(bundle, np.clip(e, -0.3, 0.3)) is None
    e[5] = [10.0, 0.0]
    e[9] = np.nan                                            # behind its camera
    subset = reject_outliers(bundle, e)
    assert subset is not None and len(subset.views) == len(refine_problem.views) - 2
    assert subset.alive.all()                                # each point keeps two views
