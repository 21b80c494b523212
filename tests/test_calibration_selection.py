"""Model selection (mocaptools.calibration.selection): the lens model and the encoders' harmonics the
session determines, by the Bayesian information criterion, on exact synthetic observations."""

import numpy as np
import pytest
from calibration_data import synthetic_blobs
from calibration_data import synthetic_studio as make_synthetic_studio

from mocaptools.calibration import model_error_px
from mocaptools.calibration.selection import bic
from mocaptools.calibration.solver import Solution
from mocaptools.calibration.camerafit import fit_camera


@pytest.fixture(scope="module")
def synthetic_studio():
    return make_synthetic_studio()


def test_bic_rewards_a_better_fit_and_charges_each_parameter():
    rng = np.random.default_rng(0)
    fun = rng.normal(0, 1.0, 200)
    solution = Solution(np.zeros(3), fun, np.zeros((200, 3)), 1)
    n, rss = 200, float(fun @ fun)
    assert bic(solution, 3) == pytest.approx(n * np.log(rss / n) + 3 * np.log(n))
    assert bic(solution, 4) - bic(solution, 3) == pytest.approx(np.log(n))
    assert bic(Solution(np.zeros(3), fun / 2, np.zeros((200, 3)), 1), 3) < bic(solution, 3)
    assert np.isfinite(bic(Solution(np.zeros(3), np.zeros(200), np.zeros((200, 3)), 1), 3))   # an exact fit


def test_the_lens_model_is_the_richest_the_session_determines(synthetic_studio):
    studio, points = synthetic_studio
    true, nominal = studio.true_rig["cam5"], studio.nominal_rig["cam5"]
    assert len(true.intrinsics.dist) == 12                        # the realistic studio's lens
    blobs = synthetic_blobs(true, points.points_world)
    fit = fit_camera(nominal, blobs, points)
    assert fit.model["lens_terms"] == 12 and len(fit.camera.intrinsics.dist) == 12
    assert fit.model["delta_bic"]["5 terms"] > 10                 # and the report says why
    error = model_error_px(true, fit.camera, n=5000)
    assert np.median(error) < 0.01 and np.percentile(error, 99) < 0.03
    five = fit_camera(nominal, blobs, points, lens_terms=5)
    assert np.percentile(model_error_px(true, five.camera, n=5000), 99) > 1.25 * np.percentile(error, 99)
    assert fit.warnings == []                                     # nothing here is undetermined


def test_a_five_term_lens_stays_five_terms(synthetic_studio):
    studio, points = synthetic_studio
    true = studio.true_rig["cam2"]
    intr = true.intrinsics
    five = true.replace(intrinsics=type(intr)(intr.fx, intr.fy, intr.cx, intr.cy, intr.dist[:5]))
    fit = fit_camera(studio.nominal_rig["cam2"], synthetic_blobs(five, points.points_world), points)
    assert fit.model["lens_terms"] == 5 and not fit.model["joint_harmonics"]


def test_encoder_harmonics_are_fitted_when_they_matter(synthetic_studio):
    studio, points = synthetic_studio
    true = studio.true_rig["cam4"].replace(joint_harmonics={"pan": [[1, 4e-4, -6e-4]], "tilt": []})
    blobs = synthetic_blobs(true, points.points_world, n_poses=300)
    fit = fit_camera(studio.nominal_rig["cam4"], blobs, points)
    assert fit.model["joint_harmonics"]
    error = model_error_px(true, fit.camera, n=5000)
    assert np.median(error) < 0.02 and np.percentile(error, 99) < 0.2   # the camera sees little beyond +-50 deg
    (k, c, _), = fit.camera.joint_harmonics["pan"]
    assert k == 1 and abs(c - 4e-4) < 1e-4                  # (the sine part trades against the gain)
    without = fit_camera(studio.nominal_rig["cam4"], blobs, points, harmonics=False)
    assert np.median(model_error_px(true, without.camera, n=5000)) > 2 * np.median(error)
