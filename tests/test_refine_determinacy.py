"""refine_determinacy: standard deviations from the reduced normal equations, and holding what they do not determine."""

import numpy as np
import pytest

import refine_synthetic
from mocaptools.refine.bundle import robust_fit
from mocaptools.refine.determinacy import (LIMITS, Determinacy, FitStart, hold_undetermined, standard_deviations,
                                           variances)
from mocaptools.refine.model import N_PARAMS, PARAMETERS, StageModel


def _free(columns):
    free = np.zeros((1, N_PARAMS), dtype=bool)
    free[0, columns] = True
    return free


def test_variances_of_independent_parameters():
    e = np.full((20, 2), 0.5)                        # sum of squares 10
    free = _free([0, 1, 2])
    var = variances(np.diag([4.0, 1.0, 0.25]), e, n_points=5, free=free)
    sigma2 = 10.0 / (40 - 15 - 3)
    assert np.allclose(var[0, :3], sigma2 / np.array([4.0, 1.0, 0.25]))
    assert np.isnan(var[0, 3:]).all()


def test_parameters_the_data_do_not_touch_or_tell_apart_are_unknown():
    e = np.full((20, 2), 0.5)
    var = variances(np.diag([4.0, 0.0]), e, n_points=5, free=_free([0, 1]))
    assert np.isfinite(var[0, 0]) and var[0, 1] == np.inf
    var = variances(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 2.0]]), e, n_points=5,
                    free=_free([0, 1, 2]))
    assert var[0, 0] == np.inf and var[0, 1] == np.inf and np.isfinite(var[0, 2])
    assert np.isnan(variances(np.zeros((0, 0)), e, 5, _free([]))).all()


def test_standard_deviations_in_report_units():
    var = np.full((2, N_PARAMS), 1e-6)
    std = standard_deviations(var)
    assert set(std) == set(PARAMETERS) == set(LIMITS)
    assert std["offset"] == pytest.approx([1000.0, 1000.0])                     # 1e-3 ms = 1000 ns
    assert std["pan_scale"] == pytest.approx([1e-3, 1e-3])
    assert std["pan_axis"] == pytest.approx(np.degrees([np.sqrt(2e-6)] * 2))   # both angles together
    assert std["tilt_backlash"] == pytest.approx(np.degrees([1e-3] * 2))


def test_a_still_stage_has_its_offset_held(studio):
    problem = refine_synthetic.make_problem(studio.true_rig.select(["cam1", "cam2", "cam3"]), noise_px=0.01,
                                            still=(2,))
    model = StageModel(problem.rig, problem.obs)
    free = np.zeros((3, N_PARAMS), dtype=bool)
    free[:, 0] = True
    state = Determinacy.of(free)
    start = FitStart(model.theta0, problem.points_world, problem.views)
    fit = hold_undetermined(model, robust_fit(model, problem.views, model.theta0, problem.points_world, free),
                            state, start, [0])
    assert state.free is free and free[:2, 0].all() and not free[2, 0]
    assert state.tried[:, 0].all()
    assert state.std["offset"][2] > LIMITS["offset"] and (state.std["offset"][:2] < LIMITS["offset"]).all()
    assert fit.theta[2, 0] == 0.0                                # held at the input's
    assert np.allclose(fit.theta[:2, 0], problem.theta_true[:2, 0], atol=0.05, rtol=0)
    assert fit.normal.shape == (2, 2) and not state.why_held
