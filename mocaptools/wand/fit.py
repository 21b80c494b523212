"""The wand calibration of a whole session, coarse to fine.

This module owns the fit of every camera from a wand session
(:func:`calibrate_wand`): the ground frame found with the nominal rig, the
wand found in every camera's frames, its first poses triangulated, then the
bundle adjustment of :mod:`.bundle` in stages (the home poses and focal
lengths under a wide Huber loss; everything under a narrow one), the wand and
the ground frame matched again to the fitted cameras' predictions, the outliers
rejected, each camera's lens model and encoder harmonics chosen by the
information criterion (:mod:`mocaptools.calibration.selection`) and the final
maximum-likelihood adjustment. The result is the control-point calibration's
(:class:`~mocaptools.calibration.report.CalibrationResult`), with the wand's
report: its length measured over the session (each end marker triangulated on
its own with the fitted rig) and the ground frame's residuals.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..calibration.camerafit import FAST_RAD_S, MOVING_RAD_S, outlier_limit_px
from ..calibration.correspondences import FrameBlobs, Matches, collect_blobs
from ..calibration.model import LENS_TERMS, CameraModel, FitOptions, JointReadings, free_mask
from ..calibration.report import (CalibrationResult, CameraFit, fit_warnings, projection_std_px, reprojection_rms,
                                  standard_deviations)
from ..calibration.selection import Candidate, ModelSelection, select_model
from ..calibration.solver import solve
from ..errors import CalibrationError
from ..parallel import one_blas_thread, process_pool
from ..progress import ProgressFn
from ..recording import Recording
from ..triangulation.rays import depth_weighted_ray_point, ray_point
from ..rig import Rig, RigCamera
from .bundle import Adjustment, CameraBlock, WandPoses, adjust
from .finding import find_wand, frame_steps
from .observations import (GROUND_GATE_PX, concat_matches, find_ground, ground_until, predicted_matches,
                           sighting_matches, triangulate_poses, voted_camera, wand_steps)
from .wandfile import WandSpec

log = logging.getLogger(__name__)

__all__ = ["MAX_STEPS", "MIN_WAND_STEPS", "FEW_WAND_STEPS", "REFLECTION_FRAMES", "LENGTH_TOLERANCE",
           "MAX_HOME_SHIFT_M", "MAX_GAIN_CHANGE", "WandReport", "calibrate_wand"]

MAX_STEPS = 1500            # time steps the adjustment uses at most, spread over the session
MIN_WAND_STEPS = 30         # a camera that saw the wand in fewer steps is left nominal
FEW_WAND_STEPS = 150        # a camera that saw the wand in fewer steps is warned about
REFLECTION_FRAMES = 600     # frames of each camera searched for static reflections
LENGTH_TOLERANCE = 0.01     # the wand measured with the fitted rig is its file's length within this fraction
MAX_HOME_SHIFT_M = 0.5      # a fitted camera farther than this from its nominal home position is a failed fit
MAX_GAIN_CHANGE = 0.02      # so is one whose joint gains moved by more than this fraction (real ones: tenths of a %)
_FINAL_GATE_PX = 1.5        # the matching to the fitted cameras' predictions


@dataclass
class WandReport:
    """What a wand calibration says beyond the cameras' fits.

    Attributes
    ----------
    length_m : float
        The wand's length (its end markers' distance) in the wand file.
    measured_mean_m, measured_std_m : float
        Its length measured over the session: both end markers triangulated on
        their own with the fitted rig, at every step three or more cameras saw
        them in (NaN without such steps).
    measured_steps : int
        Those steps.
    steps : int
        Time steps the adjustment used.
    steps_seen : int
        Time steps at least two cameras saw the wand in.
    ground_observations : int
        The ground frame's observations used (all cameras).
    ground_rms_px : float
        Their RMS residual.
    ground_until_s : float
        How long, from the session's start, the ground frame lay there.
    stage_s : dict of str to float
        The stages' wall times, seconds.
    """

    length_m: float
    measured_mean_m: float
    measured_std_m: float
    measured_steps: int
    steps: int
    steps_seen: int
    ground_observations: int
    ground_rms_px: float
    ground_until_s: float
    stage_s: dict

    def to_json(self) -> dict:
        """The report as the rig file's ``calibration`` holds it (JSON types; the same for the same
        inputs: without the stages' times)."""
        return {
            "length_mm": round(self.length_m * 1e3, 4),
            "measured_length_mm": {"mean": _round(self.measured_mean_m * 1e3, 4),
                                   "std": _round(self.measured_std_m * 1e3, 4), "steps": self.measured_steps},
            "steps_used": self.steps, "steps_seen": self.steps_seen,
            "ground_frame": {"observations": self.ground_observations, "rms_px": _round(self.ground_rms_px, 5),
                             "seen_until_s": round(self.ground_until_s, 3)},
        }

    def lines(self) -> list:
        """The report as ``mocap calibrate`` prints it."""
        return [f"wand: {self.length_m * 1e3:.2f} mm long; measured over {self.measured_steps} steps: mean "
                f"{self.measured_mean_m * 1e3:.3f} mm, std {self.measured_std_m * 1e3:.3f} mm; "
                f"{self.steps} of {self.steps_seen} steps used",
                f"ground frame: {self.ground_observations} observations until {self.ground_until_s:.2f} s, "
                f"rms {self.ground_rms_px:.4f} px"]



def _round(value: float, digits: int):
    """``value`` rounded, or None when it is not finite (JSON has no NaN)."""
    return round(float(value), digits) if math.isfinite(value) else None


# -- the stages -----------------------------------------------------------------------

@dataclass(frozen=True)
class _Stage:
    """One stage of the adjustment: what it frees and its loss."""

    free: str | tuple
    huber_px: Optional[float]
    iterations: int


_COARSE = _Stage(("fx", "fy", "home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z", "k1", "k2"), 3.0, 12)
_MIDDLE = _Stage("all", 0.7, 15)


@dataclass
class _Session:
    """The observations of a session, shared by the stages."""

    frames: dict              # camera id -> FrameBlobs
    step_ns: np.ndarray
    step_of: dict             # camera id -> (n_frames,) step of each frame
    steps: np.ndarray         # the steps the adjustment uses
    ground_until: int         # the first step without the ground frame
    spec: WandSpec


def _options(frames: FrameBlobs, fit_k3: bool, fit_scale: bool, lens_terms: int, harmonics: bool) -> FitOptions:
    """The camera's model: the time offset fitted when the stage turned during a fifth of the exposures."""
    offset = frames.joints is not None and frames.stamps_ns is not None \
        and float(np.mean(frames.speeds_rad_s() > MOVING_RAD_S)) >= 0.2
    return FitOptions(lens_terms=lens_terms, fit_k3=fit_k3, fit_scale=fit_scale, harmonics=harmonics, offset=offset)


def _block(cam: RigCamera, frames: FrameBlobs, matches: Matches, free, options: FitOptions,
           x: Optional[np.ndarray] = None, model: Optional[CameraModel] = None) -> CameraBlock:
    """A camera of the adjustment, its frames taken while the stage turned too fast left out."""
    model = model or CameraModel(cam)
    ref_offset_ns = int(model.ref.joint_time_offset_ns)
    readings = JointReadings.of(frames, matches, ref_offset_ns)
    slow = readings.speed_rad_s <= FAST_RAD_S
    if not slow.all():
        matches = matches.subset(slow)
        readings = JointReadings.of(frames, matches, ref_offset_ns)
    return CameraBlock(model, model.x0.copy() if x is None else x.copy(), free_mask(free, options), matches, readings)


def _restage(blocks: dict, free, options: dict) -> dict:
    """The blocks with what ``free`` frees."""
    return {c: dataclasses.replace(b, mask=free_mask(free, options[c])) for c, b in blocks.items()}


def _adjust(blocks: dict, poses: WandPoses, stage: _Stage, options: dict) -> tuple[dict, Adjustment]:
    """One stage of the adjustment on ``blocks``."""
    staged = _restage(blocks, stage.free, options)
    ids = list(staged)
    result = adjust([staged[c] for c in ids], poses, stage.huber_px, stage.iterations)
    log.info("wand adjustment (%s): %d iterations, cost %.6g", "all" if stage.free == "all" else "coarse",
             result.iterations, result.cost)
    return dict(zip(ids, result.cameras)), result


# -- the session ----------------------------------------------------------------------

def _find_ground_frame(nominal: Rig, frames: dict, spec: WandSpec, step_ns: np.ndarray, step_of: dict
                       ) -> tuple[dict, dict, int]:
    """The cameras turned by the ground frame's voted offsets, the ground frame's matches by camera and the
    step it was taken away at (0: never seen)."""
    cameras, ground = {}, {}
    for cam in nominal:
        voted, votes = voted_camera(cam, frames[cam.id], spec.ground_world)
        cameras[cam.id] = voted
        ground[cam.id] = find_ground(voted, frames[cam.id], spec.ground_world, GROUND_GATE_PX) if votes else \
            concat_matches([])
    until = ground_until(step_of, ground, len(step_ns), step_ns)
    for cam_id, m in ground.items():
        ground[cam_id] = m.subset(step_of[cam_id][m.frame] < until) if len(m) else m
    return cameras, ground, until


def _exclusions(ground: dict) -> dict:
    """By camera, by frame, the blobs taken for the ground frame's."""
    out = {}
    for cam_id, m in ground.items():
        frames: dict = {}
        for f, b in zip(m.frame, m.blob):
            frames.setdefault(int(f), set()).add(int(b))
        out[cam_id] = frames
    return out


def _ground_rows(m: Matches, n_wand_points: int) -> Matches:
    """Ground matches with ``point`` the fit's index."""
    return Matches(m.frame, m.point + n_wand_points, m.uv_px, m.pan_rad, m.tilt_rad, m.blob)


def _reject(block: CameraBlock, residuals_px: np.ndarray, frames: FrameBlobs) -> tuple[CameraBlock, int]:
    """The block without residuals beyond five robust standard deviations, and how many were left out."""
    norm = np.linalg.norm(residuals_px, axis=1)
    keep = norm < outlier_limit_px(norm)
    m = block.matches.subset(keep)
    readings = JointReadings.of(frames, m, int(block.model.ref.joint_time_offset_ns))
    return dataclasses.replace(block, matches=m, readings=readings), int(np.count_nonzero(~keep))


def _seen_twice(blocks: dict, frames: dict, n: int, n_wand_points: int) -> dict:
    """The blocks without wand observations of steps fewer than two cameras saw."""
    views: dict = {}
    for b in blocks.values():
        wand = b.matches.point[b.matches.point < n_wand_points] // n
        for s in np.unique(wand):
            views[int(s)] = views.get(int(s), 0) + 1
    out = {}
    for c, b in blocks.items():
        p = b.matches.point
        keep = (p >= n_wand_points) | np.array([views.get(int(s), 0) >= 2 for s in p // n], bool)
        if not keep.all():
            m = b.matches.subset(keep)
            b = dataclasses.replace(b, matches=m, readings=JointReadings.of(frames[c], m,
                                                                            int(b.model.ref.joint_time_offset_ns)))
        out[c] = b
    return out


def calibrate_wand(recording: Recording, nominal: Rig, spec: WandSpec, *, fit_k3: bool = True,
                   fit_scale: bool = True, lens_terms: Optional[int] = None, harmonics: Optional[bool] = None,
                   static_reflections: bool = True, max_steps: int = MAX_STEPS, workers: int = 2,
                   progress: ProgressFn = None) -> CalibrationResult:
    """Calibrate every camera of ``nominal`` from a wand session (see the module docstring).

    Parameters
    ----------
    recording : Recording
        The wand session.
    nominal : Rig
        The rig as designed; the starting point.
    spec : WandSpec
        The wand and the ground frame.
    fit_k3, fit_scale, lens_terms, harmonics
        As for :func:`mocaptools.calibration.calibrate`.
    static_reflections : bool
        Locate the bright spots fixed in the room that neither the wand nor the
        ground frame explains (the rig's ``static_reflections``).
    max_steps : int
        Time steps the adjustment uses at most.
    workers : int
        Processes for detection and for the cameras' model selection.
    progress : ProgressFn
        Called as frames are detected.

    Returns
    -------
    CalibrationResult
        Its ``wand`` is the :class:`WandReport`; the rig's ``calibration`` holds it too.

    Raises
    ------
    CalibrationError
        If no camera saw the wand, or the ground frame was never seen.
    """
    if lens_terms is not None and lens_terms not in LENS_TERMS:
        raise ValueError(f"Expected lens_terms in {LENS_TERMS}, got {lens_terms!r}.")
    times: dict = {}
    clock = time.perf_counter()
    nominal.check_recorded(recording.cameras, str(recording.path))
    frames = collect_blobs(recording, nominal, progress=progress, workers=workers)
    if recording.truncation is not None:
        log.warning("%s: %s; calibrating from the complete part", recording.path, recording.truncation)
    times["detection"] = time.perf_counter() - clock
    with one_blas_thread():
        result, blocks = _calibrate(recording, nominal, spec, frames, times, fit_k3, fit_scale, lens_terms,
                                    harmonics, max_steps, workers)
    if static_reflections:
        clock = time.perf_counter()
        result = _with_reflections(result, frames, blocks, spec)
        times["reflections"] = time.perf_counter() - clock
    return result


def _with_reflections(result: CalibrationResult, frames: dict, blocks: dict, spec: WandSpec) -> CalibrationResult:
    """The result with the rig's ``static_reflections``: the fixed bright spots among the blobs that are
    neither the wand's (as matched) nor near the ground frame's markers, in ``REFLECTION_FRAMES`` frames
    of each camera spread over the session."""
    from ..reflections import blobs_off_control_points, find_static_reflections, reflections_to_json

    others = {}
    for c, fb in frames.items():
        keep = np.unique(np.round(np.linspace(0, len(fb) - 1, min(len(fb), REFLECTION_FRAMES))).astype(int))
        used: dict = {}
        if c in blocks:
            m = blocks[c].matches
            for f, b in zip(m.frame, m.blob):
                used.setdefault(int(f), set()).add(int(b))
        uv = [fb.uv_px[f] if f not in used else fb.uv_px[f][[b for b in range(len(fb.uv_px[f])) if b not in used[f]]]
              for f in keep]
        others[c] = dataclasses.replace(fb, pan_rad=fb.pan_rad[keep], tilt_rad=fb.tilt_rad[keep], uv_px=uv,
                                        stamps_ns=None if fb.stamps_ns is None else fb.stamps_ns[keep])
    rig = result.rig
    unmatched = blobs_off_control_points(rig, others, spec.ground_world)
    found = find_static_reflections(rig, others, unmatched, control_points_world=spec.ground_world)
    extra = dict(rig.extra)
    extra["static_reflections"] = reflections_to_json(found)
    return dataclasses.replace(result, rig=Rig(rig.cameras, extra))


def _calibrate(recording, nominal, spec, frames, times, fit_k3, fit_scale, lens_terms, harmonics, max_steps, workers):
    """:func:`calibrate_wand` once the blobs are detected; returns the result and the final blocks."""
    clock = time.perf_counter()
    where = str(recording.path)
    step_ns, step_of = frame_steps(frames)
    starts, ground, until = _find_ground_frame(nominal, frames, spec, step_ns, step_of)
    if until == 0 or sum(len(m) for m in ground.values()) < 3 * len(spec.ground_ids):
        raise CalibrationError(f"{where}: the ground frame was never seen: no camera found its markers where the "
                               f"nominal rig puts them (it must lie on the floor, in view, for the session's first "
                               f"seconds)")
    exclude = _exclusions(ground)
    sightings = {c: find_wand(frames[c], spec.middle_ratios, exclude[c]) for c in frames}
    steps = wand_steps(sightings, step_of, len(step_ns), max_steps)
    steps_seen = len(wand_steps(sightings, step_of, len(step_ns), len(step_ns)))
    if not len(steps):
        raise CalibrationError(f"{where}: no wand found: no time step in which two cameras saw "
                               f"{len(spec.along_m)} collinear blobs spaced as the wand's markers")
    times["finding"] = time.perf_counter() - clock
    clock = time.perf_counter()
    # the coarse stages on every other step
    session = _Session(frames, step_ns, step_of, steps[::2] if len(steps) >= 4 * MIN_WAND_STEPS else steps, until,
                       spec)
    warnings: dict = {c.id: [] for c in nominal}
    blocks, options = _first_blocks(nominal, starts, sightings, ground, session, warnings, fit_k3, fit_scale,
                                    lens_terms, harmonics, len(steps) / len(session.steps))
    if not blocks:
        raise CalibrationError(f"{where}: no camera saw the wand in {MIN_WAND_STEPS} time steps or more")
    poses = triangulate_poses(starts, frames, {c: sightings[c] for c in blocks}, step_of, session.steps,
                              spec.along_m, spec.ground_world)
    blocks, result = _adjust(blocks, poses, _COARSE, options)
    blocks, result = _adjust(blocks, result.poses, _MIDDLE, options)
    times["coarse"] = time.perf_counter() - clock
    clock = time.perf_counter()
    # all the steps: placed by the fitted cameras, matched again to their predictions; outliers rejected
    session = dataclasses.replace(session, steps=steps)
    fitted = {c: b.model.camera(b.x) for c, b in blocks.items()}
    poses = triangulate_poses(fitted, frames, {c: sightings[c] for c in blocks}, step_of, steps, spec.along_m,
                              spec.ground_world)
    n, n_wand_points = len(spec.along_m), len(steps) * len(spec.along_m)
    blocks = _well_matched(_matched_again(blocks, fitted, poses, session, options), frames, warnings, n,
                           n_wand_points, where)
    blocks, result = _adjust(blocks, poses, _Stage("all", 0.3, 10), options)
    rejected = {}
    for (c, b), r in zip(list(blocks.items()), result.residuals_px):
        blocks[c], rejected[c] = _reject(b, r, frames[c])
    blocks = _well_matched(blocks, frames, warnings, n, n_wand_points, where)
    times["matching"] = time.perf_counter() - clock
    clock = time.perf_counter()
    selections = _select_models(blocks, result.poses.points_world(), options, lens_terms,
                                harmonics if fit_scale else False, workers)
    for c, b in blocks.items():
        options[c] = selections[c].chosen.options
        blocks[c] = dataclasses.replace(b, x=selections[c].chosen.solution.x)
    times["model"] = time.perf_counter() - clock
    clock = time.perf_counter()
    blocks, result = _adjust(blocks, result.poses, _Stage("all", None, 30), options)
    times["adjustment"] = time.perf_counter() - clock
    out = _result(recording, nominal, spec, frames, blocks, result, options, selections, rejected, warnings,
                  steps, steps_seen, step_ns, until, times)
    _check_fit(out, nominal, spec, where)
    return out, blocks


def _well_matched(blocks: dict, frames: dict, warnings: dict, n: int, n_wand_points: int, where: str) -> dict:
    """The blocks of the cameras still matched to the wand in ``MIN_WAND_STEPS`` steps or more (the others
    left out, their warnings said), without the steps fewer than two cameras saw; CalibrationError if none is."""
    kept = {}
    for c, b in blocks.items():
        seen = len(np.unique(b.matches.point[b.matches.point < n_wand_points] // n))
        if seen < MIN_WAND_STEPS:
            warnings[c].append(f"{c}: matched the wand in only {seen} time steps once fitted (need "
                               f"{MIN_WAND_STEPS}); left as in the nominal rig, NOT calibrated")
        else:
            kept[c] = b
    if not kept:
        raise CalibrationError(f"{where}: no camera, fitted, matched the wand in {MIN_WAND_STEPS} time steps or "
                               f"more: the wand file does not describe the wand waved (its distances, in metres)")
    return _seen_twice(kept, frames, n, n_wand_points)


def _check_fit(result: CalibrationResult, nominal: Rig, spec: WandSpec, where: str) -> None:
    """CalibrationError unless the wand measured over the session with the fitted rig is the wand file's
    and every fitted camera is near its nominal home position with joint gains near the nominal ones (a
    wand file of the wrong scale fights the ground frame, and the gains give way): a fit that failed
    writes no rig."""
    report = result.wand
    tolerance_m = LENGTH_TOLERANCE * spec.length_m
    cause = ("the wand file does not describe the wand waved (its distances, in metres), or the nominal rig is not "
             "this studio's; no rig written")
    if report.measured_steps == 0 and len(result.fits) >= 3:
        raise CalibrationError(f"{where}: the wand's length could not be measured with the fitted rig (no time step "
                               f"in which three fitted cameras saw both its ends): {cause}")
    if report.measured_steps and not (abs(report.measured_mean_m - spec.length_m) <= tolerance_m
                                      and report.measured_std_m <= tolerance_m):
        raise CalibrationError(f"{where}: the wand measured with the fitted rig is {report.measured_mean_m * 1e3:.1f} "
                               f"mm long (std {report.measured_std_m * 1e3:.1f} mm over {report.measured_steps} "
                               f"steps), its wand file says {spec.length_m * 1e3:.1f} mm: {cause}")
    for c, fit in result.fits.items():
        shift_m = float(np.linalg.norm(fit.camera.stage.t_world_cam_home - nominal[c].stage.t_world_cam_home))
        if shift_m > MAX_HOME_SHIFT_M:
            raise CalibrationError(f"{where}: {c}'s fit put it {shift_m:.2f} m from its nominal home position: "
                                   f"{cause}")
        gains, nominal_gains = np.array(fit.camera.joint_scale), np.array(nominal[c].joint_scale)
        if np.abs(gains / nominal_gains - 1.0).max() > MAX_GAIN_CHANGE:
            raise CalibrationError(f"{where}: {c}'s fit needed joint gains {gains[0]:.4f}, {gains[1]:.4f} where the "
                                   f"nominal rig has {nominal_gains[0]:.4f}, {nominal_gains[1]:.4f} (more than "
                                   f"{MAX_GAIN_CHANGE:.0%} off): {cause}")


def _first_blocks(nominal: Rig, starts: dict, sightings: dict, ground: dict, session: "_Session", warnings: dict,
                  fit_k3: bool, fit_scale: bool, lens_terms: Optional[int], harmonics: Optional[bool],
                  sampled: float) -> tuple[dict, dict]:
    """The cameras of the coarse stages with their sightings at the session's steps, and their models;
    a camera that saw the wand too rarely is left out (and warned about in ``warnings``). The session's
    steps are one in ``sampled`` of the steps used."""
    n = len(session.spec.along_m)
    n_wand_points = len(session.steps) * n
    options, blocks = {}, {}
    for cam in nominal:
        frames, step_of = session.frames[cam.id], session.step_of[cam.id]
        m = concat_matches([sighting_matches(sightings[cam.id], frames, step_of, session.steps),
                            _ground_rows(ground[cam.id], n_wand_points)])
        n_steps_seen = len(np.unique(m.point[m.point < n_wand_points] // n))
        seen = round(sampled * n_steps_seen)
        if seen < MIN_WAND_STEPS:
            warnings[cam.id].append(f"{cam.id}: saw the wand in only {seen} time steps (need {MIN_WAND_STEPS}); "
                                    f"left as in the nominal rig, NOT calibrated")
            continue
        if seen < FEW_WAND_STEPS:
            warnings[cam.id].append(f"{cam.id}: saw the wand in only {seen} time steps (fewer than "
                                    f"{FEW_WAND_STEPS}): its fit rests on few observations; wave the wand longer "
                                    f"where this camera looks")
        options[cam.id] = _options(frames, fit_k3, fit_scale, lens_terms or 5, bool(harmonics))
        blocks[cam.id] = _block(starts[cam.id], frames, m, _COARSE.free, options[cam.id])
    return _seen_twice(blocks, session.frames, n, n_wand_points), options


def _matched_again(blocks: dict, cameras: dict, poses: WandPoses, session: "_Session", options: dict) -> dict:
    """The blocks with the blobs nearest the wand's and the ground frame's markers as ``cameras`` predict
    them (within ``_FINAL_GATE_PX``) at the session's steps."""
    spec = session.spec
    n_wand_points = len(session.steps) * len(spec.along_m)
    out = {}
    for c, b in blocks.items():
        frames, step_of = session.frames[c], session.step_of[c]
        ground = find_ground(cameras[c], frames, spec.ground_world, _FINAL_GATE_PX,
                             _first_frame_at(step_of, session.ground_until))
        m = concat_matches([predicted_matches(cameras[c], frames, step_of, session.steps, poses, _FINAL_GATE_PX),
                            _ground_rows(ground, n_wand_points)])
        out[c] = _block(cameras[c], frames, m, "all", options[c], x=b.x, model=b.model)
    return out


def _select_models(blocks: dict, points_world: np.ndarray, options: dict, lens_terms: Optional[int],
                   harmonics: Optional[bool], workers: int) -> dict:
    """Each camera's model by the information criterion (:func:`_select_job`), in ``workers`` processes."""
    jobs = [_SelectionJob(b, points_world, options[c], lens_terms, harmonics) for c, b in blocks.items()]
    if workers > 1 and len(jobs) > 1:
        with process_pool(min(workers, len(jobs))) as pool:
            chosen = list(pool.map(_select_job, jobs))
    else:
        chosen = [_select_job(job) for job in jobs]
    return dict(zip(blocks, chosen))


@dataclass(frozen=True)
class _SelectionJob:
    """One camera's model selection, as a worker process receives it."""

    block: CameraBlock
    points_world: np.ndarray
    options: FitOptions
    lens_terms: Optional[int]
    harmonics: Optional[bool]


def _select_job(job: _SelectionJob) -> ModelSelection:
    """The camera's model by the information criterion, its observations' points held (in a worker)."""
    b = job.block
    with one_blas_thread():
        # the adjustment has just fitted this model: a few iterations with the poses held
        first = Candidate.of(job.options, solve(b.model, b.x, b.mask, b.matches, b.readings, job.points_world,
                                                None, max_iterations=3), b.mask)
        return select_model(b.model, first, b.matches, b.readings, job.points_world, lens_terms=job.lens_terms,
                            harmonics=job.harmonics, max_iterations=8)


def _first_frame_at(step_of: np.ndarray, step: int) -> int:
    """A camera's first frame at or after ``step``."""
    later = np.flatnonzero(step_of >= step)
    return int(later[0]) if len(later) else len(step_of)


def _measured_length(blocks: dict, result: Adjustment, n: int, n_wand_points: int) -> tuple[float, float, int]:
    """The wand's length with each end triangulated on its own (:func:`_triangulated`) from the cameras that
    saw it (3 or more)."""
    rays: dict = {}
    for (c, b) in blocks.items():
        m = b.matches
        wand = m.point < n_wand_points
        ends = wand & np.isin(m.point % n, (0, n - 1))
        if not ends.any():
            continue
        pan_rad, tilt_rad = b.readings.angles(b.x)
        o, d = b.model.geometry(b.x).rays_world(m.uv_px[ends][:, None, :], pan_rad[ends], tilt_rad[ends])
        for p, oo, dd in zip(m.point[ends], o, d[:, 0]):
            rays.setdefault(int(p), []).append((oo, dd))
    lengths = []
    for step in range(n_wand_points // n):
        a, z = rays.get(step * n, []), rays.get(step * n + n - 1, [])
        if len(a) < 3 or len(z) < 3:
            continue
        lengths.append(np.linalg.norm(_triangulated(z) - _triangulated(a)))
    if not lengths:
        return math.nan, math.nan, 0
    return float(np.mean(lengths)), float(np.std(lengths)), len(lengths)


def _triangulated(rays: list) -> np.ndarray:
    """The point nearest the rays ``[(origin, unit direction), ...]``, each weighted by the inverse square
    of the point's depth along it (a pixel's error grows with depth): unweighted, then one weighted pass
    at the first's depths (:func:`mocaptools.triangulation.rays.depth_weighted_ray_point`)."""
    origins = np.array([o for o, _ in rays])
    directions = np.array([d for _, d in rays])
    return depth_weighted_ray_point(origins, directions, ray_point(origins, directions), passes=1,
                                    min_depth_m=1e-3)


def _result(recording, nominal, spec, frames, blocks, result, options, selections, rejected, warnings, steps,
            steps_seen, step_ns, until, times) -> CalibrationResult:
    """The fitted rig, each camera's fit and the wand's report."""
    n = len(spec.along_m)
    n_wand_points = len(steps) * n
    fits, cameras = {}, []
    ground_r = []
    for (c, b), r, cov in zip(blocks.items(), result.residuals_px, result.covariance):
        chosen = options[c]
        cam = b.model.camera(b.x, chosen.lens_terms)
        points_world = result.poses.points_world()[b.matches.point]
        rms = reprojection_rms(b.model.geometry(b.x), *b.readings.angles(b.x), points_world, r)
        std = standard_deviations(cov, b.mask)
        std["projection_std_px"] = float(np.percentile(
            projection_std_px(b.model, b.x, b.mask, cov, b.readings, chosen.lens_terms), 99))
        ground_r.append(r[b.matches.point >= n_wand_points])
        model_report = selections[c].report()
        fits[c] = CameraFit(cam, len(frames[c]), len(b.matches), rejected.get(c, 0), rms.rms_px, rms.rms_mm, std,
                            warnings[c] + fit_warnings(c, std, b.readings), r, b.matches.pan_rad,
                            b.matches.tilt_rad, method="wand", model=model_report)
    mean_m, std_m, measured = _measured_length(blocks, result, n, n_wand_points)
    ground_r = np.concatenate(ground_r) if ground_r else np.zeros((0, 2))
    period_ns = float(np.median(np.diff(step_ns))) if len(step_ns) > 1 else 0.0
    report = WandReport(spec.length_m, mean_m, std_m, measured, len(steps), steps_seen, len(ground_r),
                        float(np.sqrt(np.mean(np.sum(ground_r ** 2, axis=1)))) if len(ground_r) else math.nan,
                        float((until * period_ns) * 1e-9), times)
    for cam in nominal:
        if cam.id in fits:
            fit = fits[cam.id]
            extra = dict(fit.camera.extra)
            extra["calibration"] = fit.report()
            cameras.append(fit.camera.replace(extra=extra))
        else:
            extra = dict(cam.extra)
            extra["calibration"] = {"method": "wand", "calibrated": False, "warnings": warnings[cam.id]}
            cameras.append(cam.replace(extra=extra))
    extra = dict(nominal.extra)
    extra["calibration"] = {"recording": str(recording.path), "method": "wand", "wand": report.to_json()}
    return CalibrationResult(Rig(tuple(cameras), extra), fits, wand=report,
                             uncalibrated={c: w for c, w in warnings.items() if c not in fits}, stage_s=times)
