"""Refine's results: the refined rig, each camera's report and the printed table.

The output rig is the input one with, per camera, the offset, gains and axis
directions the capture determined (the others kept); each camera's report
(:class:`CameraRefinement`, stored under its ``calibration.refine`` key) says
which were kept and why. This module owns those records, :class:`RefineResult`
and :func:`refine_result`, which builds them from the final fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..pantilt import Axis, PanTilt
from ..rig import Rig, RigCamera
from .bundle import Fit, rms_px
from .determinacy import DESCRIPTIONS, LIMITS, MIN_CAMERA_VIEWS, MIN_SPEED_DEG_S, Determinacy
from .model import BACKLASHES, COLUMNS, OFFSET, PARAMETERS, AxisDirections, StageModel
from .observations import Observations

__all__ = ["CameraRefinement", "RefineResult", "refine_result"]


@dataclass
class CameraRefinement:
    """What refine found for one camera.

    ``offset_ns``, ``joint_scale`` and the axes are the output rig's (the input's
    where not determined); the ``*_std`` are the fit's standard deviations (None
    where the data held nothing to estimate them from); ``backlash_deg`` is each
    joint's fitted play (full width, pan then tilt; 0 where not fitted), which the
    rig file cannot hold; ``determined`` says which parameters the capture
    determined (the others were kept).

    Attributes
    ----------
    camera : str
    offset_ns, input_offset_ns : int
        The output's and the input's joint time offset.
    offset_std_ns : float or None
    joint_scale, input_joint_scale : tuple of float
        Pan and tilt gains.
    joint_scale_std : list of float or None
    axis_correction_deg : dict of str to float
        Per axis (``pan``, ``tilt``), the angle from the input's direction to the output's.
    axis_std_deg : dict of str to float or None
    rms_px_before, rms_px_after : float
        The RMS reprojection error of the camera's views with the input's parameters and the output's.
    views : int
        The camera's views of reconstructed markers.
    rms_speed_deg_s : float
        The stage's RMS joint speed.
    determined : dict of str to bool
        Per parameter (`model.PARAMETERS`).
    warnings : list of str
    backlash_deg : list of float
    backlash_std_deg : list of float or None
    """

    camera: str
    offset_ns: int
    input_offset_ns: int
    offset_std_ns: Optional[float]
    joint_scale: tuple
    input_joint_scale: tuple
    joint_scale_std: list
    axis_correction_deg: dict
    axis_std_deg: dict
    rms_px_before: float
    rms_px_after: float
    views: int
    rms_speed_deg_s: float
    determined: dict
    warnings: list = field(default_factory=list)
    backlash_deg: list = field(default_factory=lambda: [0.0, 0.0])
    backlash_std_deg: list = field(default_factory=lambda: [None, None])

    def report(self, recording: str, session_warnings: tuple = ()) -> dict:
        """The ``refine`` block stored under the camera's ``calibration`` key.

        Parameters
        ----------
        recording : str
            The capture session's path.
        session_warnings : tuple of str
            The warnings about the whole session, after the camera's own.

        Returns
        -------
        dict
            JSON-ready; numbers rounded to 4 or 5 significant digits.
        """
        def rounded(value, digits):
            return None if value is None or not math.isfinite(value) else float(f"{value:.{digits}g}")

        return {
            "recording": recording,
            "offset_ns": int(self.offset_ns),
            "input_offset_ns": int(self.input_offset_ns),
            "offset_std_ns": rounded(self.offset_std_ns, 4),
            "joint_scale": [float(s) for s in self.joint_scale],
            "input_joint_scale": [float(s) for s in self.input_joint_scale],
            "joint_scale_std": [rounded(s, 4) for s in self.joint_scale_std],
            "axis_correction_deg": {k: rounded(v, 4) for k, v in self.axis_correction_deg.items()},
            "axis_std_deg": {k: rounded(v, 4) for k, v in self.axis_std_deg.items()},
            "rms_px_before": rounded(self.rms_px_before, 5),
            "rms_px_after": rounded(self.rms_px_after, 5),
            "views": int(self.views),
            "rms_speed_deg_s": rounded(self.rms_speed_deg_s, 4),
            "backlash_deg": [rounded(b, 4) for b in self.backlash_deg],
            "backlash_std_deg": [rounded(b, 4) for b in self.backlash_std_deg],
            "determined": dict(self.determined),
            "warnings": list(self.warnings) + list(session_warnings),
        }


def _number(value, fmt: str, scale: float = 1.0) -> str:
    """``value * scale`` in ``fmt``, or a right-aligned ``-`` where it is None or not finite."""
    if value is None or not math.isfinite(value):
        return "-".rjust(int(fmt.split(".")[0]))
    return format(value * scale, fmt)


def _table_row(cam: CameraRefinement, axes: bool) -> str:
    """One camera's row of `RefineResult.table` (``*`` after a value kept at the input's)."""
    det = cam.determined

    def kept(key):
        return " " if det.get(key) else "*"

    num = _number
    line = (f"{cam.camera:<8} {cam.views:7d} {num(cam.rms_px_before, '13.4f')} "
            f"{num(cam.rms_px_after, '7.4f')}  {cam.offset_ns / 1e6:+9.4f}{kept('offset')} "
            f"{num(cam.offset_std_ns, '7.4f', 1e-6)} {cam.input_offset_ns / 1e6:+8.4f}  "
            f"{cam.joint_scale[0]:9.6f}{kept('pan_scale')} {num(cam.joint_scale_std[0], '7.1e')}  "
            f"{cam.joint_scale[1]:9.6f}{kept('tilt_scale')} {num(cam.joint_scale_std[1], '7.1e')}  "
            f"{num(cam.backlash_deg[0] if det.get('pan_backlash') else None, '13.2f', 1e3)} "
            f"{num(cam.backlash_deg[1] if det.get('tilt_backlash') else None, '6.2f', 1e3)}")
    if axes:
        line += (f"  {cam.axis_correction_deg['pan']:11.4f}{kept('pan_axis')} "
                 f"{cam.axis_correction_deg['tilt']:6.4f}{kept('tilt_axis')}")
    return line


@dataclass
class RefineResult:
    """The refined rig (each camera's report under ``calibration.refine``) and the per-camera results.

    Attributes
    ----------
    rig : Rig
    cameras : dict of str to CameraRefinement
    recording : str
    n_steps_read, n_steps_used : int
        The session's time steps, and those kept.
    n_points, n_views : int
        The reconstructed markers (points of time steps) and their views in the final fit.
    duration_s : float
    warnings : list of str
        About the whole session.
    wall_s : float
    """

    rig: Rig
    cameras: dict
    recording: str
    n_steps_read: int
    n_steps_used: int
    n_points: int
    n_views: int
    duration_s: float
    warnings: list
    wall_s: float = 0.0

    def table(self) -> str:
        """The report as text: one row per camera, then the warnings.

        Returns
        -------
        str
        """
        axes = any(cam.determined.get("pan_axis") or cam.determined.get("tilt_axis") or
                   cam.axis_std_deg.get("pan") is not None for cam in self.cameras.values())
        head = (f"{'camera':<8} {'views':>7} {'RMS px before':>13} {'after':>7}  {'offset ms':>10} {'std':>7} "
                f"{'input':>8}  {'pan gain':>10} {'std':>7}  {'tilt gain':>10} {'std':>7}  "
                f"{'backlash pan':>13} {'tilt':>6}" + (f"  {'axes deg pan':>12} {'tilt':>7}" if axes else ""))
        lines = [f"{self.recording}: {self.n_steps_used} of {self.n_steps_read} time steps "
                 f"({self.duration_s:.2f} s), {self.n_points} markers, {self.n_views} views", head]
        lines.extend(_table_row(cam, axes) for cam in self.cameras.values())
        lines.append("* not determined by the capture: kept at the input rig's value; backlash (mdeg, the play "
                     "of the joints' gears) is fitted alongside but a rig file cannot hold it")
        # the cameras' warnings, those saying the same of several cameras once
        said: dict[str, list] = {}
        for cam in self.cameras.values():
            for w in cam.warnings:
                said.setdefault(w.removeprefix(f"{cam.camera}: "), []).append(cam.camera)
        lines.extend(f"warning: {', '.join(cams)}: {text}" for text, cams in said.items())
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


# -- from the fit to the result -----------------------------------------------------------

def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b))))


def _finite(value) -> Optional[float]:
    value = float(value)
    return value if math.isfinite(value) else None


def _kept_reason(c: int, key: str, state: Determinacy, speed_deg_s: np.ndarray) -> str:
    """Why parameter ``key`` of camera ``c``, asked for, is not determined."""
    what, scale, unit = DESCRIPTIONS[key]
    value, limit = state.std[key][c] * scale, LIMITS[key] * scale
    if key == "offset" and not state.tried[c, OFFSET]:
        return f"the stage barely turns: RMS joint speed {speed_deg_s[c]:.2f} deg/s, below {MIN_SPEED_DEG_S:g}"
    if (c, key) in state.why_held:
        return state.why_held[(c, key)]
    if math.isfinite(value):
        unit = f" {unit}" if unit else ""
        return f"std {value:.3g}{unit}, limit {limit:g}{unit}"
    return "the capture holds nothing to estimate it from"


def _camera_notes(c: int, cam: RigCamera, n_views: int, offset_change_ms: float, outside: float,
                  determined: dict, state: Determinacy, speed_deg_s: np.ndarray) -> list:
    """Camera ``c``'s warnings: an offset moved beyond its joint windows, too few views, the parameters
    not determined, an undetermined backlash.

    ``outside`` is the fraction of the camera's frames whose readings lie beyond their windows.
    """
    notes = []
    if determined["offset"] and outside > 0.01:
        notes.append(f"{cam.id}: the joint time offset moved by {offset_change_ms:+.2f} ms, beyond the joint states "
                     f"kept around the frames: refining the output rig again would check it")
    if n_views < MIN_CAMERA_VIEWS:
        notes.append(f"{cam.id}: only {n_views} views of reconstructed markers (need {MIN_CAMERA_VIEWS}): "
                     f"every value kept at the input's")
    else:
        for key in PARAMETERS:
            asked = key == "offset" or state.tried[c, COLUMNS[key][0]]
            if determined[key] or key.endswith("backlash") or not asked:
                continue            # determined, a nuisance, or not asked for
            notes.append(f"{cam.id}: {DESCRIPTIONS[key][0]} is not determined by the capture "
                         f"({_kept_reason(c, key, state, speed_deg_s)}): kept at the input's")
    if (determined["offset"] and state.tried[c, BACKLASHES[0]]
            and not (determined["pan_backlash"] and determined["tilt_backlash"])):
        notes.append(f"{cam.id}: the backlash of the joints is not determined by the capture (a longer one, "
                     f"with the stages turning both ways, would determine it): any backlash shifts the time "
                     f"offset found by about half of it over the joint's speed")
    return notes


def _refined_stage(cam: RigCamera, determined: dict, u_pan: np.ndarray, u_tilt: np.ndarray) -> PanTilt:
    """The camera's stage with the axis directions ``u_pan``, ``u_tilt`` (world frame) where determined."""
    st = cam.stage
    pan_axis = Axis(u_pan, st.pan_axis.point) if determined["pan_axis"] else st.pan_axis
    tilt_axis = Axis(u_tilt, st.tilt_axis.point) if determined["tilt_axis"] else st.tilt_axis
    return PanTilt(pan_axis, tilt_axis, st.R_world_cam_home, st.t_world_cam_home)


@dataclass(frozen=True)
class _FinalErrors:
    """What every camera's report reads of the final fit."""

    before_px: np.ndarray         # (n, 2) the views' errors with the input's parameters (points refitted)
    after_px: np.ndarray          # (n, 2) with the refined ones
    axes: AxisDirections          # the refined axis directions
    outside: np.ndarray           # (f,) frames whose readings lie beyond their joint windows


@dataclass(frozen=True)
class _RefinedCamera:
    report: CameraRefinement
    stage: PanTilt                # with the axis directions that were determined


def _camera_refinement(c: int, cam: RigCamera, model: StageModel, fit: Fit, state: Determinacy,
                       speed_deg_s: np.ndarray, errors: _FinalErrors) -> _RefinedCamera:
    """Camera ``c``'s report and its refined stage."""
    theta = fit.theta
    mine = fit.bundle.views.camera == c
    n_views = int(mine.sum())
    determined = {key: bool(state.free[c, COLUMNS[key][0]]) for key in PARAMETERS}
    frames = model.frames_of[c]
    outside = float(np.mean(errors.outside[frames])) if len(frames) else 0.0
    notes = _camera_notes(c, cam, n_views, theta[c, OFFSET], outside, determined, state, speed_deg_s)
    offset = cam.joint_time_offset_ns + (int(round(theta[c, OFFSET] * 1e6)) if determined["offset"] else 0)
    backlash = [math.degrees(2 * theta[c, BACKLASHES[j]]) if determined[f"{joint}_backlash"] else 0.0
                for j, joint in enumerate(("pan", "tilt"))]
    gains = tuple(float(theta[c, 1 + j]) if determined[key] else float(cam.joint_scale[j])
                  for j, key in enumerate(("pan_scale", "tilt_scale")))
    st = cam.stage
    stage = _refined_stage(cam, determined, errors.axes.pan[c], errors.axes.tilt[c])
    std = state.std
    report = CameraRefinement(
        camera=cam.id, offset_ns=offset, input_offset_ns=cam.joint_time_offset_ns,
        offset_std_ns=_finite(std["offset"][c]), joint_scale=gains, input_joint_scale=tuple(cam.joint_scale),
        joint_scale_std=[_finite(std["pan_scale"][c]), _finite(std["tilt_scale"][c])],
        axis_correction_deg={"pan": _angle_deg(stage.pan_axis.direction, st.pan_axis.direction),
                             "tilt": _angle_deg(stage.tilt_axis.direction, st.tilt_axis.direction)},
        axis_std_deg={"pan": _finite(std["pan_axis"][c]), "tilt": _finite(std["tilt_axis"][c])},
        rms_px_before=rms_px(errors.before_px[mine]), rms_px_after=rms_px(errors.after_px[mine]), views=n_views,
        rms_speed_deg_s=float(speed_deg_s[c]), determined=determined, warnings=notes, backlash_deg=backlash,
        backlash_std_deg=[_finite(2 * std["pan_backlash"][c]), _finite(2 * std["tilt_backlash"][c])])
    return _RefinedCamera(report, stage)


def refine_result(model: StageModel, obs: Observations, fit: Fit, state: Determinacy, speed_deg_s: np.ndarray,
                  source: str, session_warnings: list) -> RefineResult:
    """The refined rig and each camera's `CameraRefinement`, from the final fit.

    Parameters
    ----------
    model : StageModel
    obs : Observations
    fit : Fit
        The final fit.
    state : Determinacy
        What it determined.
    speed_deg_s : ndarray, shape (c,)
        Each stage's RMS joint speed.
    source : str
        The capture session's path.
    session_warnings : list of str
        The warnings about the whole session (stored in every camera's report too).

    Returns
    -------
    RefineResult
        Its ``wall_s`` is left at 0.
    """
    bundle, theta = fit.bundle, fit.theta
    X0 = bundle.triangulate(model.theta0, fit.points_world, iterations=8)
    errors = _FinalErrors(before_px=bundle.residuals(model.theta0, X0),
                          after_px=bundle.residuals(theta, fit.points_world),
                          axes=model.directions(theta), outside=model.readings(theta).outside)
    cameras, refined = [], {}
    for c, cam in enumerate(model.rig):
        done = _camera_refinement(c, cam, model, fit, state, speed_deg_s, errors)
        result = done.report
        extra = dict(cam.extra)
        calibration = dict(extra["calibration"]) if isinstance(extra.get("calibration"), dict) else {}
        calibration["refine"] = result.report(source, tuple(session_warnings))
        extra["calibration"] = calibration
        unchanged = not any(result.determined.values())
        cameras.append(cam.replace(extra=extra) if unchanged else
                       cam.replace(joint_time_offset_ns=result.offset_ns, joint_scale=result.joint_scale,
                                   stage=done.stage, extra=extra))
        refined[cam.id] = result
    rig = Rig(tuple(cameras), model.rig.extra, model.rig.source)
    return RefineResult(rig, refined, source, obs.n_steps_read, len(obs.step_index), bundle.views.n_points,
                        len(bundle.views), obs.duration_s, session_warnings)
