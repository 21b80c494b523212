"""Refine each stage's encoder timing and gains from an ordinary capture session.

A calibration session holds every pose still, so it cannot see when the
encoders measured the angles relative to the frames (``joint_time_offset_ns``),
and a sweep of a few poses sees the joint gains (``joint_scale``) only as well as
its poses spread. A capture session, with the subject moving and the stages
tracking it, sees both: with a wrong offset a turning camera is posed where it
was a little earlier or later, with a wrong gain where it would be had it turned
a little more or less, and the markers it sees no longer meet the other
cameras' rays. Refining makes the reconstructed markers consistent again.

The stages, each in its module:

- :mod:`mocaptools.refine.observations`: the session read once, streamed, at
  most ``max_steps`` time steps kept with their blobs and the joint states
  around each frame (:class:`Observations`);
- :mod:`mocaptools.refine.model`: the parameters per camera (the change of its
  time offset, both gains, both axes' directions and, as nuisance parameters,
  each joint's backlash) and the readings, angles and poses they give;
- :mod:`mocaptools.refine.matching`: each time step's markers matched across
  cameras with the project's matcher (:class:`mocaptools.triangulation.StepMatcher`),
  first with a wide gate (the input's errors move the rays), then, with the
  refined parameters, with the ordinary one;
- :mod:`mocaptools.refine.bundle`: the reprojection errors, the markers
  eliminated by variable projection, Levenberg-Marquardt and the rejection of
  outlying views;
- :mod:`mocaptools.refine.determinacy`: which parameters the capture determines
  (their standard deviations against limits); the others are held at the
  input's values;
- :mod:`mocaptools.refine.report`: the refined rig, each camera's report and
  the table.

This module owns the whole (:func:`refine`): the checks of its inputs and the fit
in stages, each from the solution of the one before: the offsets and gains (the
markers matched again as they improve); then the backlashes; then, if asked,
the axes' directions (on the simulated studio a capture determines them less
well than a calibration does: they are off by default). The report says which
parameters were kept and why.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ..errors import CalibrationError
from ..progress import ProgressFn
from ..recording import Recording
from ..rig import Rig
from .bundle import MIN_POINTS, Bundle, Fit, rms_px, robust_fit
from .determinacy import (AXIS_STD_LIMIT_DEG, BACKLASH_STD_LIMIT_DEG, MIN_CAMERA_VIEWS, MIN_SPEED_DEG_S,
                          OFFSET_STD_LIMIT_NS, SCALE_STD_LIMIT, Determinacy, FitStart, hold_undetermined)
from .matching import IdealBlobs, ideal_blobs, match
from .model import AXES, BACKLASHES, N_PARAMS, OFFSET, SCALES, StageModel, rms_speed_deg_s
from .observations import MAX_STEPS, Observations, collect_observations
from .report import CameraRefinement, RefineResult, refine_result

log = logging.getLogger(__name__)

__all__ = ["Observations", "CameraRefinement", "RefineResult", "collect_observations", "refine",
           "refine_recording", "MAX_STEPS", "OFFSET_STD_LIMIT_NS", "SCALE_STD_LIMIT", "AXIS_STD_LIMIT_DEG",
           "BACKLASH_STD_LIMIT_DEG", "MIN_SPEED_DEG_S", "MIN_POINTS"]

WIDE_GATE_PX = 3.0               # the first matching's gate, before the parameters are refined
_POOR_FIT_PX = 0.3               # an RMS error beyond this after refining is worth a warning
_SETTLED_PX = 0.05               # the matching is repeated until the predictions move less than this


def _check_capture(recording: Recording) -> None:
    kind = recording.metadata.get("session", {}).get("kind")
    if kind == "calibration" or "control_points.csv" in recording.attachments:
        why = "its session kind is 'calibration'" if kind == "calibration" else "it has control points attached"
        raise CalibrationError(f"{recording.path}: expected a capture session (a subject moving, the stages "
                               f"tracking it), got a calibration session ({why}); refine needs the stages "
                               f"turning while markers move")


def _unknown_cameras(recording: Recording, rig: Rig) -> list:
    """The warnings about the recording's cameras the rig does not have."""
    known = {cam.id for cam in rig} | {cam.image_topic for cam in rig}
    ignored = [c for c, topic in recording.cameras.items() if c not in known and topic not in known]
    return [f"camera(s) {', '.join(ignored)} of the recording are not in the rig: not used"] if ignored else []


def _largest_shift_px(bundle: Bundle, before: np.ndarray, after: np.ndarray, points_world: np.ndarray) -> float:
    """How far the markers' predictions moved from one parameter set to another, px (99th percentile)."""
    e0 = bundle.residuals(before, points_world)
    e1 = bundle.residuals(after, points_world)
    shift = np.linalg.norm(e1 - e0, axis=1)
    shift = shift[np.isfinite(shift)]
    return float(np.percentile(shift, 99)) if len(shift) else 0.0


class _TooFew:
    """The error for too few reconstructed markers."""

    def __init__(self, source: str, obs: Observations, rig: Rig, min_views: int):
        self.source, self.n_steps, self.rig, self.min_views = source, len(obs.step_index), rig, min_views

    def check(self, n_points: int) -> None:
        if n_points < MIN_POINTS:
            raise CalibrationError(
                f"{self.source}: only {n_points} markers were reconstructed in {self.n_steps} time steps "
                f"(need at least {MIN_POINTS}) with the rig{' ' + self.rig.source if self.rig.source else ''}; "
                f"refine needs markers seen by at least {self.min_views} cameras at once")


def _fit_offsets_and_gains(model: StageModel, ideal: IdealBlobs, free: np.ndarray, *, gate_px: float,
                           min_views: int, too_few: _TooFew) -> tuple[Fit, FitStart]:
    """The first stage: the offsets and gains, the markers matched again (the gate from ``WIDE_GATE_PX``
    down to ``gate_px``) until their predictions settle. ``free`` loses the cameras seen too little.

    Returns the fit and where it started (the input's parameters, the last matching)."""
    theta = model.theta0.copy()
    for gate in (max(WIDE_GATE_PX, gate_px), gate_px, gate_px):
        matching = match(model, theta, ideal, gate_px=gate, min_views=min_views)
        too_few.check(matching.views.n_points)
        free[np.bincount(matching.views.camera, minlength=model.n_cams) < MIN_CAMERA_VIEWS] = False
        previous = theta
        fit = robust_fit(model, matching.views, theta, matching.points_world, free)
        theta = fit.theta
        too_few.check(fit.bundle.views.n_points)
        moved = _largest_shift_px(fit.bundle, previous, theta, fit.points_world)
        log.info("refine: gate %.2f px, %d markers, %d views, predictions moved by up to %.3f px", gate,
                 fit.bundle.views.n_points, len(fit.bundle.views), moved)
        if gate == gate_px and moved < _SETTLED_PX:
            break
    return fit, FitStart(model.theta0, matching.points_world, matching.views)


def _fit_stages(model: StageModel, ideal: IdealBlobs, speed_deg_s: np.ndarray, *, gate_px: float,
                min_views: int, fit_axes: bool, too_few: _TooFew) -> tuple[Fit, Determinacy]:
    """The fit in stages, each from the solution of the one before: the time offsets and gains; then
    the backlashes; then, if asked, the axes; each stage's undetermined parameters held."""
    free = np.zeros((model.n_cams, N_PARAMS), dtype=bool)
    free[:, [OFFSET] + SCALES] = True
    free[speed_deg_s < MIN_SPEED_DEG_S, OFFSET] = False
    fit, start = _fit_offsets_and_gains(model, ideal, free, gate_px=gate_px, min_views=min_views, too_few=too_few)
    seen = np.bincount(fit.bundle.views.camera, minlength=model.n_cams) >= MIN_CAMERA_VIEWS
    state = Determinacy.of(free)
    fit = hold_undetermined(model, fit, state, start, [OFFSET] + SCALES)
    for columns in (BACKLASHES, AXES if fit_axes else []):
        if not columns:
            continue
        state.free[np.ix_(seen, columns)] = True
        state.tried |= state.free
        start = FitStart(fit.theta, fit.points_world, fit.bundle.views)
        fit = robust_fit(model, start.views, start.theta, start.points_world, state.free)
        fit = hold_undetermined(model, fit, state, start, columns)
        log.info("refine: with %s: RMS %.4f px over %d views",
                 "the backlashes" if columns is BACKLASHES else "the axes", rms_px(fit.errors_px),
                 len(fit.bundle.views))
    return fit, state


def refine(recording: Recording, rig: Rig, *, min_views: int = 3, gate_px: float = 1.0,
           max_steps: int = MAX_STEPS, fit_axes: bool = False, progress: ProgressFn = None) -> RefineResult:
    """Refine every camera's joint time offset, joint gains and axis directions from a capture session.

    Parameters
    ----------
    recording : Recording
        A capture session (not a calibration session).
    rig : Rig
        The calibrated rig; every camera must be in the recording.
    min_views : int
        The fewest cameras a marker must be seen by to be used.
    gate_px : float
        The matching gate once the parameters are refined (the first matching
        uses at least ``WIDE_GATE_PX``).
    max_steps : int
        At most this many time steps are used, spread over the session.
    fit_axes : bool
        Also correct the axes' directions where the capture determines them (off by
        default: see the module docstring).
    progress : callable, optional
        ``progress(steps read, steps expected or 0)`` while reading.

    Returns
    -------
    RefineResult
        The refined rig: each camera's offset, gains and axis directions where
        determined, everything else as in ``rig``, and the report.

    Raises
    ------
    CalibrationError
        If the recording is a calibration session, or too few markers are reconstructed.
    RigError, RecordingError
        If a camera of the rig is not in the recording, or the recording cannot be read
        (its joints without measured states, say).
    """
    started = time.perf_counter()
    if min_views < 2:
        raise ValueError(f"Expected min_views of at least 2, got {min_views}.")
    _check_capture(recording)
    rig.check_recorded(recording.cameras, str(recording.path))
    source = str(recording.path)
    warnings = _unknown_cameras(recording, rig)
    obs = collect_observations(recording, rig, max_steps=max_steps, progress=progress)
    if obs.truncation:
        log.warning("%s: %s; refining from the complete part", source, obs.truncation)
        warnings.append(f"the recording is damaged ({obs.truncation}); refined from the complete part")
    model = StageModel(rig, obs)
    speed_deg_s = rms_speed_deg_s(model)
    fit, state = _fit_stages(model, ideal_blobs(rig, obs), speed_deg_s, gate_px=gate_px, min_views=min_views,
                             fit_axes=fit_axes, too_few=_TooFew(source, obs, rig, min_views))
    rms = rms_px(fit.errors_px)
    if rms > _POOR_FIT_PX:
        warnings.append(f"the markers fit the refined rig poorly (RMS {rms:.2f} px over {len(fit.bundle.views)} "
                        f"views): is the rig this studio's calibrated one?")
    result = refine_result(model, obs, fit, state, speed_deg_s, source, warnings)
    result.wall_s = time.perf_counter() - started
    return result


def refine_recording(path, rig: Rig, **options) -> RefineResult:
    """:func:`refine` the capture session at ``path`` (a ``.mcap`` file or a rosbag2 folder).

    Parameters
    ----------
    path : str or Path
    rig : Rig
    **options
        As :func:`refine`'s.

    Returns
    -------
    RefineResult
    """
    return refine(Recording(path), rig, **options)
