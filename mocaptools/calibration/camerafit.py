"""Fitting one pan-tilt camera of a calibration session, coarse to fine.

This module owns the fit of one camera from its blobs and the surveyed control
points (:func:`fit_camera`): the nominal home orientation corrected by the voted
image offset, then the correspondences and the model refined together, then the
outliers rejected, the final maximum-likelihood fit, the model selection and the
report (:class:`mocaptools.calibration.report.CameraFit`). It also fits a camera by the
paper's method on the correspondences ours finds (:func:`fit_camera_paper`).

Coarse to fine
--------------
A robust fit of a growing set of parameters (:data:`STAGES`: orientation and
focal length; then position and radial distortion; then everything) improves the
predictions, and the gate of the matching shrinks (24, 8, 3, 1.5 px) until the
matches settle. The coarse stages use a Huber loss; the final stage rejects
residuals beyond five robust standard deviations and solves plain least squares.

The encoders' time offset (``joint_time_offset_ns``) is fitted when the stages
turned during at least a fifth of the exposures (a continuous sweep, or the moves
between held poses), with each joint's backlash; otherwise the frames taken while
a stage turned are left out.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ..controlpoints import ControlPoints
from ..errors import CalibrationError
from ..parallel import one_blas_thread
from ..rig import RigCamera
from .correspondences import FrameBlobs, Matches, match_blobs, predict_control_points, turned_by_offset, vote_offset
from .model import LENS_TERMS, CameraModel, FitOptions, JointReadings, free_mask
from .report import CameraFit, fit_warnings, projection_std_px, reprojection_rms, standard_deviations
from .selection import Candidate, ModelSelection, select_model
from .solver import Solution, covariance, solve

log = logging.getLogger(__name__)

__all__ = ["MIN_OBSERVATIONS", "MOVING_RAD_S", "FAST_RAD_S", "MatchingStage", "STAGES", "fit_camera",
           "outlier_limit_px", "find_correspondences", "fit_camera_paper"]

MIN_OBSERVATIONS = 30
MOVING_RAD_S = 0.03          # a stage turning faster than this at a frame moved during its exposure
FAST_RAD_S = 2.0             # frames of a stage turning faster are left out (long motion-blurred streaks)


@dataclass(frozen=True)
class MatchingStage:
    """One stage of the coarse-to-fine fit.

    Attributes
    ----------
    gate_px : float
        The matching's gate.
    free : "all" or tuple of str
        The parameters fitted (:func:`mocaptools.calibration.model.free_mask`).
    huber_px : float
        The Huber loss's scale.
    """

    gate_px: float
    free: str | Sequence[str]
    huber_px: float


STAGES = (
    MatchingStage(24.0, ("fx", "home_rx", "home_ry", "home_rz"), 6.0),
    MatchingStage(8.0, ("fx", "fy", "home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z", "k1"), 2.0),
    MatchingStage(3.0, "all", 0.7),
    MatchingStage(1.5, "all", 0.3),
)


@dataclass(frozen=True)
class _CoarseFit:
    """The matches and the robust fit at the end of the coarse-to-fine stages."""

    matches: Matches
    solution: Solution


@dataclass(frozen=True)
class _Inliers:
    """The observations the final fit uses."""

    matches: Matches
    readings: JointReadings
    n_rejected: int          # outliers
    n_moving: int            # taken while the stage turned


def fit_camera(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints, *, fit_k3: bool = True,
               fit_scale: bool = True, lens_terms: Optional[int] = None, harmonics: Optional[bool] = None,
               search_px: float = 80.0) -> CameraFit:
    """Find the correspondences and fit one camera (see the module docstring).

    Parameters
    ----------
    nominal : RigCamera
        The camera as designed; the start.
    frames : FrameBlobs
        Its blobs in every frame of the session.
    points : ControlPoints
        The surveyed control points.
    fit_k3 : bool
        Fit the k3 distortion coefficient (else hold it at its nominal value).
    fit_scale : bool
        Fit both joints' gains.
    lens_terms : {5, 8, 12, 14}, optional
        The lens model; by default the one the session supports best (least BIC).
    harmonics : bool, optional
        Whether to fit the encoders' once-a-revolution errors; by default when
        the session supports them (BIC) and the gains are fitted.
    search_px : float
        How far the nominal rig's predictions may be off, pixels.

    Returns
    -------
    CameraFit

    Raises
    ------
    CalibrationError
        If too few control points are matched to fit the camera.
    """
    if lens_terms is not None and lens_terms not in LENS_TERMS:
        raise ValueError(f"Expected lens_terms in {LENS_TERMS}, got {lens_terms!r}.")
    with one_blas_thread():
        return _fit_camera(nominal, frames, points, fit_k3, fit_scale, lens_terms, harmonics, search_px)


def _voted_camera(nominal: RigCamera, frames: FrameBlobs, points_world: np.ndarray, search_px: float) -> RigCamera:
    """``nominal`` with its home pose turned by the image offset its predictions are off by."""
    cam = nominal
    voted = vote_offset(predict_control_points(cam, frames, points_world), frames, search_px)
    if voted.votes == 0:
        raise CalibrationError(f"{nominal.id}: only 0 control point observations matched in {len(frames)} frames "
                               f"(need at least {MIN_OBSERVATIONS}): no control point is in view in any of them")
    cam = turned_by_offset(cam, voted.offset_px)
    log.debug("%s: voted offset (%.1f, %.1f) px from %d votes", nominal.id, voted.offset_px[0], voted.offset_px[1],
              voted.votes)
    return cam


def _too_few(cam_id: str, n: int, n_frames: int) -> CalibrationError:
    """The error of a camera with only ``n`` control point observations matched."""
    return CalibrationError(f"{cam_id}: only {n} control point observations matched in {n_frames} frames "
                            f"(need at least {MIN_OBSERVATIONS})")


def _coarse_to_fine(cam_id: str, model: CameraModel, frames: FrameBlobs, points_world: np.ndarray,
                    options: FitOptions, ref_offset_ns: int) -> _CoarseFit:
    """The matches and the robust fit at the end of :data:`STAGES`."""
    x = model.x0.copy()
    matches = None
    solution = None
    for stage in STAGES:
        for _ in range(3):
            new = match_blobs(predict_control_points(model.camera(x), frames, points_world), frames, stage.gate_px)
            if len(new) < MIN_OBSERVATIONS:
                raise _too_few(cam_id, len(new), len(frames))
            same = matches is not None and len(new) == len(matches) and np.array_equal(new.frame, matches.frame) \
                and np.array_equal(new.point, matches.point)
            matches = new
            solution = solve(model, x, free_mask(stage.free, options), matches,
                             JointReadings.of(frames, matches, ref_offset_ns), points_world, stage.huber_px,
                             max_iterations=15)
            x = solution.x
            if same:
                break
    return _CoarseFit(matches, solution)


def outlier_limit_px(residual_px: np.ndarray) -> float:
    """The residual beyond which an observation is an outlier: five robust standard deviations of its
    two coordinates (from the median of the residuals' lengths, Rayleigh-distributed), at least 0.05 px.

    Parameters
    ----------
    residual_px : ndarray, shape (m,)
        The lengths of the residuals that set the scale, pixels.

    Returns
    -------
    float
        Pixels.
    """
    sigma_px = 1.4826 * np.median(residual_px) / math.sqrt(2 * math.log(2)) + 1e-9   # Rayleigh median -> sigma
    return max(5.0 * sigma_px * math.sqrt(2), 0.05)


def _inliers(cam_id: str, coarse: _CoarseFit, frames: FrameBlobs, ref_offset_ns: int, fit_offset: bool) -> _Inliers:
    """The observations within five robust standard deviations, taken while the stage held
    still enough."""
    matches, solution = coarse.matches, coarse.solution
    readings = JointReadings.of(frames, matches, ref_offset_ns)
    keep_moving = readings.speed_rad_s <= (FAST_RAD_S if fit_offset else MOVING_RAD_S)
    residual_px = np.linalg.norm(solution.residuals_px, axis=1)
    keep = (residual_px < outlier_limit_px(residual_px[keep_moving] if keep_moving.any() else residual_px)) \
        & keep_moving
    used = matches.subset(keep)
    if len(used) < MIN_OBSERVATIONS:
        raise CalibrationError(f"{cam_id}: only {len(used)} control point observations left after "
                               f"rejecting outliers (need at least {MIN_OBSERVATIONS})")
    return _Inliers(used, JointReadings.of(frames, used, ref_offset_ns),
                    n_rejected=int(np.count_nonzero(~keep & keep_moving)),
                    n_moving=int(np.count_nonzero(~keep_moving)))


def _fit_camera(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints, fit_k3: bool, fit_scale: bool,
                lens_terms: Optional[int], harmonics: Optional[bool], search_px: float) -> CameraFit:
    points_world = points.points_world
    cam = _voted_camera(nominal, frames, points_world, search_px)
    model = CameraModel(cam)
    ref_offset_ns = int(cam.joint_time_offset_ns)
    # the encoders' time offset: fitted when the stages turned during enough exposures; otherwise
    # the frames taken while a stage turned are left out (their angles depend on the offset)
    fit_offset = frames.joints is not None and frames.stamps_ns is not None \
        and float(np.mean(frames.speeds_rad_s() > MOVING_RAD_S)) >= 0.2
    options = FitOptions(lens_terms=lens_terms or 5, fit_k3=fit_k3, fit_scale=fit_scale,
                         harmonics=bool(harmonics), offset=fit_offset)
    coarse = _coarse_to_fine(nominal.id, model, frames, points_world, options, ref_offset_ns)
    # final: reject outliers, then maximum likelihood (plain least squares) on the rest
    inliers = _inliers(nominal.id, coarse, frames, ref_offset_ns, fit_offset)
    mask = free_mask("all", options)
    first = Candidate.of(options, solve(model, coarse.solution.x, mask, inliers.matches, inliers.readings, points_world,
                                        None), mask)
    # the model: the richest the session determines, by the information criterion
    selection = select_model(model, first, inliers.matches, inliers.readings, points_world,
                             lens_terms=lens_terms, harmonics=harmonics)
    chosen = selection.chosen.options
    if chosen.lens_terms > 5 or chosen.harmonics:
        log.info("%s: chose a %d-term lens%s (BIC)", nominal.id, chosen.lens_terms,
                 " and encoder harmonics" if chosen.harmonics else "")
    return _report(nominal.id, model, selection, inliers, points_world, len(frames))


def _report(cam_id: str, model: CameraModel, selection: ModelSelection, inliers: _Inliers,
            points_world: np.ndarray, n_frames: int) -> CameraFit:
    """The fit of the model chosen, with its statistics."""
    chosen = selection.chosen
    x, solution, mask, lens_terms = chosen.solution.x, chosen.solution, chosen.mask, chosen.options.lens_terms
    used, readings = inliers.matches, inliers.readings
    r = solution.residuals_px
    rms = reprojection_rms(model.geometry(x), *readings.angles(x), points_world[used.point], r)
    cov = covariance(solution, len(used))
    std = standard_deviations(cov, mask)
    std["projection_std_px"] = float(np.percentile(projection_std_px(model, x, mask, cov, readings, lens_terms), 99))
    return CameraFit(
        camera=model.camera(x, lens_terms),
        n_frames=n_frames,
        n_observations=len(used),
        n_rejected=inliers.n_rejected,
        n_moving=inliers.n_moving,
        rms_px=rms.rms_px,
        rms_mm=rms.rms_mm,
        std=std,
        warnings=fit_warnings(cam_id, std, readings),
        residuals_px=r,
        pan_rad=used.pan_rad,
        tilt_rad=used.tilt_rad,
        model=selection.report(),
    )


def find_correspondences(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints) -> Matches:
    """The matched observations of one camera, as the fit ends with them.

    Parameters
    ----------
    nominal : RigCamera
        The camera as designed.
    frames : FrameBlobs
        Its blobs.
    points : ControlPoints
        The surveyed control points.

    Returns
    -------
    Matches
        The blobs within 1.5 px of the fitted camera's predictions.
    """
    fit = fit_camera(nominal, frames, points)
    return match_blobs(predict_control_points(fit.camera, frames, points.points_world), frames, 1.5)


def fit_camera_paper(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints) -> CameraFit:
    """Fit one camera by the paper's method on the correspondences our method finds.

    The readings are raw: the paper's model has no joint gains.

    Parameters
    ----------
    nominal : RigCamera
        The camera as designed.
    frames : FrameBlobs
        Its blobs.
    points : ControlPoints
        The surveyed control points.

    Returns
    -------
    CameraFit
        With ``method`` "paper", no standard deviations, warnings or model.
    """
    from .paper_method import fit_paper

    m = find_correspondences(nominal, frames, points)
    points_seen = points.points_world[m.point]
    camera = fit_paper(nominal, m.pan_rad, m.tilt_rad, points_seen, m.uv_px).camera
    uv_px = camera.project(points_seen[:, None, :], m.pan_rad, m.tilt_rad)[:, 0, :]
    r = uv_px - m.uv_px
    rms = reprojection_rms(camera, *camera.joint_angles(m.pan_rad, m.tilt_rad), points_seen, r)
    return CameraFit(camera, len(frames), len(m), 0, rms.rms_px, rms.rms_mm, {}, [], r, m.pan_rad, m.tilt_rad,
                     method="paper")
