"""Which of refine's parameters a capture determines, and holding the others.

A parameter's standard deviation comes from the reduced covariance
``sigma^2 S^-1``. A parameter is changed only when it is determined: the offset
when its standard deviation is below ``OFFSET_STD_LIMIT_NS`` and the stage
turns (RMS joint speed at least ``MIN_SPEED_DEG_S``), a gain below
``SCALE_STD_LIMIT``, an axis direction below ``AXIS_STD_LIMIT_DEG``, a backlash
below ``BACKLASH_STD_LIMIT_DEG``. The others are held at the input's values
(backlash at none) and the stage of the fit is run again without them; a stage's
parameters that make one of an earlier stage undetermined are held too (they
are confounded with it).

This module owns those limits, the standard deviations (:func:`variances`,
:func:`standard_deviations`), the state of what is free (:class:`Determinacy`)
and the holding (:func:`hold_undetermined`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from .bundle import Fit, robust_fit
from .matching import Views
from .model import COLUMNS, PARAMETERS, StageModel

log = logging.getLogger(__name__)

__all__ = ["Determinacy", "FitStart", "variances", "standard_deviations", "hold_undetermined", "LIMITS",
           "DESCRIPTIONS", "OFFSET_STD_LIMIT_NS", "SCALE_STD_LIMIT", "AXIS_STD_LIMIT_DEG", "BACKLASH_STD_LIMIT_DEG",
           "MIN_SPEED_DEG_S", "MIN_CAMERA_VIEWS"]

OFFSET_STD_LIMIT_NS = 500_000    # an offset less certain than this is not determined
MIN_SPEED_DEG_S = 1.0            # a stage turning slower (RMS) determines no offset
SCALE_STD_LIMIT = 2e-4           # a joint gain less certain than this is not determined
AXIS_STD_LIMIT_DEG = 0.002       # an axis direction less certain than this is not determined
BACKLASH_STD_LIMIT_DEG = 0.0003  # a backlash less certain than this is not determined (held at none)
MIN_CAMERA_VIEWS = 50            # a camera seen in fewer views keeps all its values

#: Per parameter, the largest standard deviation (in `standard_deviations`' units) that determines it.
LIMITS = {"offset": OFFSET_STD_LIMIT_NS, "pan_scale": SCALE_STD_LIMIT, "tilt_scale": SCALE_STD_LIMIT,
          "pan_axis": AXIS_STD_LIMIT_DEG, "tilt_axis": AXIS_STD_LIMIT_DEG,
          "pan_backlash": BACKLASH_STD_LIMIT_DEG, "tilt_backlash": BACKLASH_STD_LIMIT_DEG}
#: Per parameter, how a report names it, the factor from its standard deviation's unit to the
#: report's, and that unit.
DESCRIPTIONS = {"offset": ("the joint time offset", 1e-6, "ms"), "pan_scale": ("the pan gain", 1.0, ""),
                "tilt_scale": ("the tilt gain", 1.0, ""), "pan_axis": ("the pan axis direction", 1.0, "deg"),
                "tilt_axis": ("the tilt axis direction", 1.0, "deg"),
                "pan_backlash": ("the pan backlash", 1.0, "deg"), "tilt_backlash": ("the tilt backlash", 1.0, "deg")}


@dataclass
class Determinacy:
    """What the staged fit frees, tried and held, per camera and parameter.

    Attributes
    ----------
    free : ndarray of bool, shape (c, 9)
        The columns of ``theta`` fitted (determined so far).
    tried : ndarray of bool, shape (c, 9)
        The columns that were ever freed.
    std : dict of str to ndarray, shape (c,)
        Per parameter (`model.PARAMETERS`), each camera's last standard
        deviation while it was free (NaN if never), in `standard_deviations`' units.
    why_held : dict of (int, str) to str
        (camera, parameter) to the reason it was held, where that is not its own
        standard deviation.
    """

    free: np.ndarray
    tried: np.ndarray
    std: dict
    why_held: dict = field(default_factory=dict)

    @classmethod
    def of(cls, free: np.ndarray) -> "Determinacy":
        """The state before any holding: ``free`` as tried, no standard deviation known.

        Parameters
        ----------
        free : ndarray of bool, shape (c, 9)
            Kept (and updated) by the state.

        Returns
        -------
        Determinacy
        """
        n_cams = free.shape[0]
        return cls(free, free.copy(), {key: np.full(n_cams, np.nan) for key in PARAMETERS})


@dataclass(frozen=True)
class FitStart:
    """Where a stage of the fit starts, and each of its fits again after holding parameters.

    Attributes
    ----------
    theta : ndarray, shape (c, 9)
        The parameters (a held one restarts from the input rig's value instead).
    points_world : ndarray, shape (p, 3)
        The points, one per point of ``views``.
    views : Views
    """

    theta: np.ndarray
    points_world: np.ndarray
    views: Views


def variances(normal: np.ndarray, errors_px: np.ndarray, n_points: int, free: np.ndarray) -> np.ndarray:
    """Each free parameter's variance from ``sigma^2 S^-1``.

    Parameters
    ----------
    normal : ndarray, shape (k, k)
        The reduced normal matrix ``S`` of the ``k`` free parameters.
    errors_px : ndarray, shape (n, 2)
        The residuals, for ``sigma^2``.
    n_points : int
        The points eliminated (3 degrees of freedom each).
    free : ndarray of bool, shape (c, 9)

    Returns
    -------
    ndarray, shape (c, 9)
        NaN where not free, inf where the data hold nothing to estimate it from.
    """
    finite = np.isfinite(errors_px).all(axis=1)
    dof = max(2 * int(finite.sum()) - 3 * n_points - int(free.sum()), 1)
    sigma2 = float(np.sum(errors_px[finite] ** 2)) / dof
    var = np.full(free.shape, np.nan)
    if free.any():
        # scaled to a unit diagonal; a parameter the data do not touch (a zero column, or one in the
        # null space of the rest) has an infinite variance
        S = normal
        diag = np.diag(S)
        touched = diag > 1e-300
        scale = np.sqrt(np.where(touched, diag, 1.0))
        w, V = np.linalg.eigh(np.where(np.outer(touched, touched), S / scale[:, None] / scale[None, :], 0.0))
        null = w <= 1e-12 * max(float(w.max(initial=0.0)), 1e-300)
        inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, w))
        var_n = (V ** 2) @ inv
        unknown = ~touched | ((V[:, null] ** 2).sum(axis=1) > 1e-9)
        var.flat[np.flatnonzero(free.ravel())] = np.where(unknown, np.inf, var_n / scale ** 2 * sigma2)
    return var


def standard_deviations(var: np.ndarray) -> dict:
    """Per parameter, each camera's standard deviation in report units.

    Parameters
    ----------
    var : ndarray, shape (c, 9)
        From `variances`.

    Returns
    -------
    dict of str to ndarray, shape (c,)
        The offset in ns, the gains unitless, the axis directions and backlashes in degrees.
    """
    return {
        "offset": np.sqrt(var[:, 0]) * 1e6,
        "pan_scale": np.sqrt(var[:, 1]),
        "tilt_scale": np.sqrt(var[:, 2]),
        "pan_axis": np.degrees(np.sqrt(var[:, 3] + var[:, 4])),
        "tilt_axis": np.degrees(np.sqrt(var[:, 5] + var[:, 6])),
        "pan_backlash": np.degrees(np.sqrt(var[:, 7])),
        "tilt_backlash": np.degrees(np.sqrt(var[:, 8])),
    }


def _undetermined(state: Determinacy, now: dict, stage: list) -> np.ndarray:
    """The free columns to hold now (c, 9): each parameter whose standard deviation ``now`` passes its
    limit, or, for one of an earlier stage, the camera's columns of this ``stage``. Records ``now``
    in ``state.std`` and the reasons of the latter in ``state.why_held``."""
    free = state.free
    to_hold = np.zeros_like(free)
    for key, columns in COLUMNS.items():
        was_free = free[:, columns[0]]
        state.std[key] = np.where(was_free, now[key], state.std[key])
        bad = was_free & ~(now[key] <= LIMITS[key])
        to_hold[np.ix_(bad, columns if columns[0] in stage else stage)] = True
        if columns[0] not in stage:
            for c in np.flatnonzero(bad):
                for other, cols in COLUMNS.items():
                    if cols[0] in stage and free[c, cols[0]]:
                        state.why_held[(c, other)] = f"it cannot be told apart from {DESCRIPTIONS[key][0]}"
    return to_hold & free


def hold_undetermined(model: StageModel, fit: Fit, state: Determinacy, start: FitStart, stage: list) -> Fit:
    """Hold the parameters of a stage that the capture does not determine and fit again, until nothing
    more is held.

    Held parameters go back to the input's values (backlash to none).

    Parameters
    ----------
    model : StageModel
    fit : Fit
        `robust_fit`'s result for ``state.free``, started from ``start``.
    state : Determinacy
        Updated in place.
    start : FitStart
        Where each new fit starts too.
    stage : list of int
        The columns of ``theta`` this stage added: only they are held; where one of
        an earlier stage is no longer determined with them, the camera's new ones are
        held instead (they are confounded with it).

    Returns
    -------
    Fit
        The last fit, all its free parameters determined.
    """
    while True:
        now = standard_deviations(variances(fit.normal, fit.errors_px, fit.bundle.views.n_points, state.free))
        to_hold = _undetermined(state, now, stage)
        if not to_hold.any():
            return fit
        log.debug("refine: held %s", {key: np.flatnonzero(to_hold[:, cols[0]]).tolist()
                                      for key, cols in COLUMNS.items() if to_hold[:, cols[0]].any()})
        state.free &= ~to_hold
        fit = robust_fit(model, start.views, np.where(state.free, start.theta, model.theta0), start.points_world,
                         state.free)
