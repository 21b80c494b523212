"""Calibrate pan-tilt cameras from a calibration session.

Every camera's intrinsics (fx, fy, cx, cy and OpenCV's lens model of 5, 8, 12
or 14 terms), home pose, both stage axes (direction and position), both joint
gains, and where the session determines them the encoders' once-a-revolution
errors and their time offset, come from one session in which the stages sweep
their range while surveyed control points stay still. Nobody labels which blob
is which control point; the method finds out.

This module owns a whole session: the nominal rig and the control points of a
recording (:func:`calibrate_recording`), the fit of every camera in parallel
processes and the fitted rig with its reports and static reflections
(:func:`calibrate`), and the comparison of a fitted camera with the truth
(:func:`model_error_px`). The cameras are independent given the surveyed
points, so each camera is its own small problem. The stages of a camera's fit
have their own modules:

- :mod:`mocaptools.calibration.correspondences`: the blobs of every frame, and which blob is
  which control point (voting for the nominal rig's image offset, gated matching);
- :mod:`mocaptools.calibration.camerafit`: one camera's fit, coarse to fine, and the paper's
  method on its correspondences;
- :mod:`mocaptools.calibration.model`: the camera and its joints as a parameter vector;
- :mod:`mocaptools.calibration.solver`: the maximum-likelihood fit (Levenberg-Marquardt
  on the reprojection error, the priors, the covariance);
- :mod:`mocaptools.calibration.selection`: the lens model and the encoders' harmonics, by
  the Bayesian information criterion;
- :mod:`mocaptools.calibration.report`: the results, their statistics and warnings, and
  the printed table.

Report
------
Per camera: RMS reprojection error (px, and mm at the markers' depth),
observations used and rejected, each parameter's standard deviation from the
covariance ``sigma^2 (J^T J)^-1``, the 99th percentile of the fitted
projection's own standard deviation where the session observed
(``projection_std_px``), the model chosen and every candidate's BIC relative to
it, and warnings naming what the data do not determine.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..controlpoints import ControlPoints, load_control_points, parse_control_points
from ..errors import CalibrationError
from ..parallel import one_blas_thread, process_pool
from ..progress import ProgressFn
from ..recording import Recording
from ..rig import Rig, RigCamera, load_rig
from .camerafit import FAST_RAD_S, MIN_OBSERVATIONS, MOVING_RAD_S, find_correspondences, fit_camera, fit_camera_paper
from .correspondences import FrameBlobs, Matches, collect_blobs
from .model import LENS_TERMS, PARAMETER_NAMES
from .report import CalibrationResult, CameraFit
from .solver import BACKLASH_PRIOR_RAD, HARMONIC_PRIOR_RAD

log = logging.getLogger(__name__)

__all__ = [
    "FrameBlobs", "Matches", "CameraFit", "CalibrationResult", "collect_blobs", "find_correspondences",
    "fit_camera", "calibrate", "calibrate_recording", "is_wand_session", "nominal_rig_of", "model_error_px",
    "PARAMETER_NAMES", "LENS_TERMS",
    "MIN_OBSERVATIONS", "MOVING_RAD_S", "FAST_RAD_S", "HARMONIC_PRIOR_RAD", "BACKLASH_PRIOR_RAD",
]


def is_wand_session(recording: Recording, points_path=None, wand_path=None) -> bool:
    """Whether ``recording`` is calibrated from a wand: a wand file is given, or no control points are
    and the recording is a wand session (its ``session.kind``, or a ``wand.json`` attachment without
    ``control_points.csv``)."""
    if wand_path is not None:
        return True
    if points_path is not None:
        return False
    kind = recording.metadata.get("session", {}).get("kind")
    if kind in ("wand", "calibration"):
        return kind == "wand"
    return "wand.json" in recording.attachments and "control_points.csv" not in recording.attachments


def nominal_rig_of(recording: Recording, rig_path=None) -> Rig:
    """The nominal rig given, else the recording's ``rig.json`` attachment.

    Raises
    ------
    RigError
        If the rig file is bad.
    CalibrationError
        If none was given and the recording has no such attachment (the message
        names the parameter ``{rig_path}``).
    """
    if rig_path is not None:
        return load_rig(rig_path)
    if "rig.json" in recording.attachments:
        return Rig.from_json(recording.attachments["rig.json"], f"{recording.path} (attachment rig.json)")
    raise CalibrationError(f"{recording.path}: has no rig.json attachment; give the nominal rig with {{rig_path}}",
                           ["rig_path"])


def calibrate_recording(path, rig_path=None, points_path=None, wand_path=None, **options) -> CalibrationResult:
    """:func:`calibrate` a recording, or calibrate it from a wand (:func:`mocaptools.wand.calibrate_wand`)
    when it is a wand session (:func:`is_wand_session`).

    Parameters
    ----------
    path : str or path-like
        The calibration session.
    rig_path : str or path-like, optional
        The nominal rig; by default the recording's ``rig.json`` attachment.
    points_path : str or path-like, optional
        The control points; by default the recording's ``control_points.csv`` attachment.
    wand_path : str or path-like, optional
        The wand file of a wand session; by default its ``wand.json`` attachment.
    **options
        Passed to :func:`calibrate` (or to the wand's calibration: all but ``method``, which must be ``ours``).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        If the recording lacks an attachment that was not given (the message
        names the parameter, ``{rig_path}`` or ``{points_path}``), or cannot be
        calibrated.
    """
    recording = Recording(path, keep_joints=True)
    if is_wand_session(recording, points_path, wand_path):
        from ..wand import calibrate_wand_recording

        if options.pop("method", "ours") != "ours":
            raise CalibrationError(f"{recording.path}: the paper's method needs control points; a wand session "
                                   f"is calibrated by the bundle adjustment only")
        return calibrate_wand_recording(recording, rig_path, wand_path, **options)
    nominal = nominal_rig_of(recording, rig_path)
    if points_path is not None:
        points = load_control_points(points_path)
    elif "control_points.csv" in recording.attachments:
        points = parse_control_points(recording.attachments["control_points.csv"],
                                      f"{recording.path} (attachment control_points.csv)")
    else:
        raise CalibrationError(f"{recording.path}: has no control_points.csv attachment; give the control "
                               f"points with {{points_path}}", ["points_path"])
    return calibrate(recording, nominal, points, **options)


@dataclass(frozen=True)
class CameraJob:
    """The fit of one camera, as a worker process receives it.

    Attributes
    ----------
    method : {"ours", "paper"}
    nominal : RigCamera
    frames : FrameBlobs
    points : ControlPoints
    options : dict
        Keyword arguments of :func:`mocaptools.calibration.camerafit.fit_camera` (ours only).
    """

    method: str
    nominal: RigCamera
    frames: FrameBlobs
    points: ControlPoints
    options: dict


def fit_job(job: CameraJob) -> CameraFit:
    """Run one :class:`CameraJob` (in a worker process)."""
    if job.method == "paper":
        with one_blas_thread():
            return fit_camera_paper(job.nominal, job.frames, job.points)
    return fit_camera(job.nominal, job.frames, job.points, **job.options)


def _fit_cameras(recording: Recording, jobs: list[CameraJob], workers: int) -> list[CameraFit]:
    """Every camera's fit, in parallel processes; an error names the recording (and its kind
    when it is not a calibration session)."""
    try:
        if workers > 1 and len(jobs) > 1:
            with process_pool(min(workers, len(jobs))) as pool:
                return list(pool.map(fit_job, jobs))
        return [fit_job(job) for job in jobs]
    except CalibrationError as exc:
        message = exc.message if str(exc).startswith(f"{recording.path}:") else f"{recording.path}: {exc.message}"
        kind = recording.metadata.get("session", {}).get("kind")
        if kind and kind != "calibration":
            message += (f" (the recording is a {kind} session; calibrate needs a calibration "
                        f"session whose control points stay still in view)")
        raise CalibrationError(message, exc.inputs) from None


def calibrate(recording: Recording, nominal: Rig, points: ControlPoints, *, method: str = "ours",
              fit_k3: bool = True, fit_scale: bool = True, lens_terms: Optional[int] = None,
              harmonics: Optional[bool] = None, static_reflections: bool = True, workers: int = 2,
              progress: ProgressFn = None) -> CalibrationResult:
    """Calibrate every camera of ``nominal`` from a calibration session.

    Parameters
    ----------
    recording : Recording
        The calibration session.
    nominal : Rig
        The rig as designed; the starting point.
    points : ControlPoints
        The surveyed control points.
    method : {"ours", "paper"}
        Our maximum-likelihood fit, or the paper's algebraic method (a baseline).
    fit_k3 : bool
        Fit the k3 distortion coefficient (else hold it at its nominal value).
    fit_scale : bool
        Fit the two joint gains of every stage.
    lens_terms : {5, 8, 12, 14}, optional
        The lens model; by default each camera's is chosen by the BIC.
    harmonics : bool, optional
        Fit the encoders' once-a-revolution errors; by default where the BIC says so.
    static_reflections : bool
        Locate the bright spots fixed in the room that no control point explains
        (the rig's ``static_reflections``, left out of reconstructions).
    workers : int
        Processes for the per-camera fits and threads for detection.
    progress : ProgressFn
        Called as frames are detected.

    Returns
    -------
    CalibrationResult
        The fitted rig (with each camera's report under the ``calibration`` key),
        the fits and the stages' wall times.

    Raises
    ------
    CalibrationError
        If a camera cannot be fitted (the message names the recording).
    """
    if method not in ("ours", "paper"):
        raise ValueError(f"Expected method 'ours' or 'paper', got {method!r}.")
    nominal.check_recorded(recording.cameras, str(recording.path))
    stage_s: dict = {}
    clock = time.perf_counter()
    blobs = collect_blobs(recording, nominal, progress=progress, workers=workers)
    if recording.truncation is not None:
        log.warning("%s: %s; calibrating from the complete part", recording.path, recording.truncation)
    stage_s["detection"] = time.perf_counter() - clock
    clock = time.perf_counter()
    options = {"fit_k3": fit_k3, "fit_scale": fit_scale, "lens_terms": lens_terms, "harmonics": harmonics}
    fits = _fit_cameras(recording, [CameraJob(method, cam, blobs[cam.id], points, options) for cam in nominal],
                        workers)
    stage_s["fit"] = time.perf_counter() - clock
    cameras = []
    for fit in fits:
        extra = dict(fit.camera.extra)
        extra["calibration"] = fit.report()
        cameras.append(fit.camera.replace(extra=extra))
    extra = dict(nominal.extra)
    extra["calibration"] = {"recording": str(recording.path), "method": method,
                            "control_points": len(points)}
    rig = Rig(tuple(cameras), extra)
    if static_reflections and method == "ours":
        from ..reflections import blobs_off_control_points, find_static_reflections, reflections_to_json

        clock = time.perf_counter()
        unmatched = blobs_off_control_points(rig, blobs, points.points_world)
        found = find_static_reflections(rig, blobs, unmatched, control_points_world=points.points_world)
        extra["static_reflections"] = reflections_to_json(found)
        rig = Rig(tuple(cameras), extra)
        stage_s["reflections"] = time.perf_counter() - clock
    return CalibrationResult(rig, {fit.camera.id: fit for fit in fits}, stage_s=stage_s)


# -- comparing a fitted rig with the truth ---------------------------------------------

def model_error_px(truth: RigCamera, fitted: RigCamera, n: int = 20000, depth_m=(2.0, 8.0),
                   pan_range=(-math.pi / 2, math.pi / 2), tilt_range=(-math.pi / 4, math.pi / 4),
                   seed: int = 0) -> np.ndarray:
    """Pixel distance between the true and the fitted projection of points spread
    over both joints' ranges, the whole image and depths ``depth_m``.

    Joint readings are drawn uniformly; each camera applies its own joint model
    (gains and harmonics).

    Parameters
    ----------
    truth, fitted : RigCamera
        The true and the fitted camera.
    n : int
        Sample points.
    depth_m : (float, float)
        The range of depths along the true optical axis, metres.
    pan_range, tilt_range : (float, float)
        The ranges of joint readings, radians.
    seed : int

    Returns
    -------
    ndarray, shape (n,)
        Pixels.
    """
    rng = np.random.default_rng(seed)
    pan_reading = rng.uniform(*pan_range, n)
    tilt_reading = rng.uniform(*tilt_range, n)
    uv_px = np.stack([rng.uniform(-0.5, truth.width - 0.5, n), rng.uniform(-0.5, truth.height - 0.5, n)], axis=1)
    depth = rng.uniform(*depth_m, n)
    pan_true, tilt_true = truth.joint_angles(pan_reading, tilt_reading)
    origin_world, rays_world = truth.rays_world(uv_px[:, None, :], pan_true, tilt_true)
    R_world_cam, _ = truth.world_from_cam(pan_true, tilt_true)
    z_world = R_world_cam[:, :, 2]                         # the optical axis
    along = depth / np.einsum("ni,ni->n", rays_world[:, 0, :], z_world)
    points_world = origin_world + rays_world[:, 0, :] * along[:, None]
    uv_fit_px = fitted.project(points_world[:, None, :], *fitted.joint_angles(pan_reading, tilt_reading))[:, 0, :]
    return np.linalg.norm(uv_fit_px - uv_px, axis=1)
