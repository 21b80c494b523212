"""Model selection of a camera fit: the richest model the session determines.

This module owns the choice of a camera's model by the Bayesian information
criterion (:func:`bic`): starting from the fit of 5 lens terms, 8, 12 and 14 are
tried in turn, each from the best so far, then the encoders' once-a-revolution
harmonics (:func:`select_model`). The result (:class:`ModelSelection`) keeps the
model chosen and every candidate's criterion, and says so in the report
(:meth:`ModelSelection.report`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .correspondences import Matches
from .model import (BACKLASH_NAMES, HARMONIC_NAMES, LENS, LENS_TERMS, PARAMETER_INDEX, CameraModel, FitOptions,
                    JointReadings, free_mask)
from .solver import Solution, solve

__all__ = ["bic", "Candidate", "ModelSelection", "select_model"]


def bic(solution: Solution, n_free: int) -> float:
    """The Bayesian information criterion of a least-squares solution (Gaussian errors).

    Parameters
    ----------
    solution : Solution
    n_free : int
        Its free parameters.

    Returns
    -------
    float
        Lower is better.
    """
    n = len(solution.fun)
    rss = max(float(solution.fun @ solution.fun), 1e-300)
    return n * math.log(rss / n) + n_free * math.log(n)


@dataclass(frozen=True)
class Candidate:
    """A model tried, and its fit.

    Attributes
    ----------
    options : FitOptions
        The model.
    solution : Solution
        Its fit of every parameter the model frees.
    mask : ndarray of bool, shape (len(PARAMETER_NAMES),)
        Those parameters.
    bic : float
        Its criterion.
    """

    options: FitOptions
    solution: Solution
    mask: np.ndarray
    bic: float

    @classmethod
    def of(cls, options: FitOptions, solution: Solution, mask: np.ndarray) -> "Candidate":
        """The candidate of a solution (its criterion computed)."""
        return cls(options, solution, mask, bic(solution, int(mask.sum())))


@dataclass(frozen=True)
class ModelSelection:
    """The model chosen, and every model tried.

    Attributes
    ----------
    chosen : Candidate
        The least criterion.
    bic_by_model : dict of (int, bool) to float
        The criterion of each model tried, by (lens terms, harmonics).
    """

    chosen: Candidate
    bic_by_model: dict

    def report(self) -> dict:
        """The choice as a camera's report holds it (``model``: JSON types)."""
        options, x = self.chosen.options, self.chosen.solution.x
        return {
            "lens_terms": options.lens_terms,
            "joint_harmonics": options.harmonics,
            "joint_scale": options.fit_scale,
            "time_offset": "fitted" if options.offset else "kept (the stages held still during the exposures)",
            **({"backlash_deg": [round(math.degrees(float(x[PARAMETER_INDEX[n]])), 5)
                                 for n in BACKLASH_NAMES]} if options.offset else {}),
            "criterion": "BIC (lower is better), relative to the model chosen",
            "delta_bic": {f"{t} terms{' + harmonics' if h else ''}": round(b - self.chosen.bic, 1)
                          for (t, h), b in sorted(self.bic_by_model.items())},
        }


def select_model(model: CameraModel, first: Candidate, m: Matches, readings: JointReadings,
                 points_world: np.ndarray, *, lens_terms: Optional[int], harmonics: Optional[bool],
                 max_iterations: int = 20) -> ModelSelection:
    """The richest model the session determines, by the information criterion.

    The lens models in turn (while each improves the criterion, each from the
    best so far), then the encoders' harmonics (where the gains are fitted).

    Parameters
    ----------
    model : CameraModel
    first : Candidate
        The fit of the model to start from (:attr:`FitOptions.lens_terms` of the
        given or the poorest lens).
    m : Matches
        The observations (outliers left out).
    readings : JointReadings
        Their joints.
    points_world : ndarray, shape (n_points, 3)
        The control points, world frame, metres.
    lens_terms : {5, 8, 12, 14}, optional
        Given: the lens model is not selected.
    harmonics : bool, optional
        Given: whether to fit harmonics is not selected.
    max_iterations : int
        Of each candidate's fit (from the best so far).

    Returns
    -------
    ModelSelection
    """
    best = first
    tried = {(first.options.lens_terms, first.options.harmonics): first.bic}

    def attempt(trial: FitOptions) -> None:
        nonlocal best
        trial_mask = free_mask("all", trial)
        start = best.solution.x.copy()
        start[LENS.start + trial.lens_terms:LENS.stop] = 0.0          # the terms of a poorer lens model
        if not trial.harmonics:
            start[[PARAMETER_INDEX[n] for n in HARMONIC_NAMES]] = 0.0
        candidate = Candidate.of(trial, solve(model, start, trial_mask, m, readings, points_world, None,
                                              max_iterations=max_iterations), trial_mask)
        tried[(trial.lens_terms, trial.harmonics)] = candidate.bic
        if candidate.bic < best.bic:
            best = candidate

    if lens_terms is None:
        for terms in LENS_TERMS[1:]:
            attempt(dataclasses.replace(best.options, lens_terms=terms))
    if harmonics is None and first.options.fit_scale:
        attempt(dataclasses.replace(best.options, harmonics=True))
    return ModelSelection(best, tried)
