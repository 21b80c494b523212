"""What a calibration reports: each camera's fit and the session's table.

This module owns the results of a calibration and how they are told:
:class:`CameraFit` (a fitted camera and its report, written to the rig file under
``calibration``), :class:`CalibrationResult` (the fitted rig and every camera's
fit, with the table ``mocap calibrate`` prints), and the statistics behind a
report: the RMS reprojection error in pixels and in millimetres at the markers'
depth (:func:`reprojection_rms`), each parameter's standard deviation from the
covariance (:func:`standard_deviations`), the fitted projection's own standard
deviation where the session observed (:func:`projection_std_px`), and the
warnings naming what the data do not determine (:func:`fit_warnings`).

Lens coefficients are not warned about one by one (a rich lens model's
coefficients are correlated while its projection is well determined): the
projection's standard deviation speaks for them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import numpy as np

from ..rig import Rig, RigCamera
from .model import (BACKLASH_NAMES, HARMONIC_NAMES, LENS_NAMES, PARAMETER_INDEX, PARAMETER_NAMES, CameraModel,
                    JointReadings, joint_model)
from .solver import observation_jacobian

__all__ = ["CameraFit", "CalibrationResult", "ReprojectionRms", "StdLimit", "STD_LIMITS", "reprojection_rms",
           "standard_deviations", "projection_std_px", "fit_warnings"]


@dataclass
class CameraFit:
    """A fitted camera and its report.

    Attributes
    ----------
    camera : RigCamera
        The fitted camera, in the rig file's form.
    n_frames : int
        The session's frames of the camera.
    n_observations : int
        Control point observations the final fit used.
    n_rejected : int
        Outliers left out.
    rms_px, rms_mm : float
        RMS reprojection error, pixels and millimetres at the markers' depth.
    std : dict of str to float
        Standard deviations by parameter (:func:`standard_deviations`) and
        ``projection_std_px``.
    warnings : list of str
        What the data do not determine.
    residuals_px : ndarray, shape (n, 2)
        Projected minus observed, of the observations used.
    pan_rad, tilt_rad : ndarray, shape (n,)
        Their raw joint readings.
    method : {"ours", "paper", "wand"}
        The fit.
    n_moving : int
        Observations left out because the stage turned during the exposure (too
        fast, or with the time offset not fitted).
    model : dict
        The model chosen and why (:meth:`mocaptools.calibration.selection.ModelSelection.report`).
    """

    camera: RigCamera
    n_frames: int
    n_observations: int
    n_rejected: int
    rms_px: float
    rms_mm: float
    std: dict
    warnings: list
    residuals_px: np.ndarray
    pan_rad: np.ndarray
    tilt_rad: np.ndarray
    method: str = "ours"
    n_moving: int = 0
    model: dict = field(default_factory=dict)

    def report(self) -> dict:
        """The report as the rig file's camera holds it under ``calibration`` (JSON types)."""
        out = {
            "method": self.method,
            "rms_px": round(self.rms_px, 5),
            "rms_mm": round(self.rms_mm, 4),
            "observations": self.n_observations,
            "rejected": self.n_rejected,
            "left_out_moving": self.n_moving,
            "frames": self.n_frames,
            "std": {k: float(f"{v:.4g}") for k, v in self.std.items()},
            "warnings": list(self.warnings),
        }
        if self.model:
            out["model"] = self.model
        return out


@dataclass
class CalibrationResult:
    """A calibrated session.

    Attributes
    ----------
    rig : Rig
        The fitted rig (each camera's report under its ``calibration`` key).
    fits : dict of str to CameraFit
        By camera id, in the rig's order (the cameras fitted).
    wand : WandReport, optional
        A wand calibration's report (:class:`mocaptools.wand.WandReport`).
    uncalibrated : dict of str to list of str
        The cameras left as in the nominal rig, each with the warnings that say why.
    stage_s : dict of str to float
        The wall time of each stage of the calibration, seconds.
    """

    rig: Rig
    fits: dict[str, CameraFit]
    wand: Optional[object] = None
    uncalibrated: dict = field(default_factory=dict)
    stage_s: dict = field(default_factory=dict)

    def stages_line(self) -> str:
        """The stages' wall times, as ``mocap calibrate`` prints them (in no output file: they differ
        from run to run)."""
        return "stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.stage_s.items())

    def table(self) -> str:
        """One line per camera, then each camera's model and the warnings (what ``mocap calibrate`` prints)."""
        head = (f"{'camera':<8} {'rms px':>8} {'rms mm':>8} {'obs':>6} {'rejected':>8} {'moving':>6} {'frames':>6}  "
                f"{'lens':>4} {'harm':>4} {'pan gain':>9} {'tilt gain':>9} {'offset ms':>9} {'std ms':>7} "
                f"{'proj std px':>11}")
        lines = [head]
        for cam_id, fit in self.fits.items():
            std, cam = fit.std, fit.camera
            model = fit.model or {}
            lines.append(f"{cam_id:<8} {fit.rms_px:8.4f} {fit.rms_mm:8.3f} {fit.n_observations:6d} "
                         f"{fit.n_rejected:8d} {fit.n_moving:6d} {fit.n_frames:6d}  "
                         f"{len(cam.intrinsics.dist):4d} {'yes' if model.get('joint_harmonics') else 'no':>4} "
                         f"{cam.joint_scale[0]:9.5f} {cam.joint_scale[1]:9.5f} "
                         f"{cam.joint_time_offset_ns / 1e6:9.3f} {std.get('time_offset_ms', float('nan')):7.3f} "
                         f"{std.get('projection_std_px', float('nan')):11.4f}")
        for cam_id, fit in self.fits.items():
            if fit.model:
                others = ", ".join(f"{name} {delta:+.1f}" for name, delta in fit.model["delta_bic"].items() if delta)
                lines.append(f"model: {cam_id}: {fit.model['lens_terms']}-term lens"
                             f"{' and encoder harmonics' if fit.model['joint_harmonics'] else ''}, the least BIC"
                             f"{' (others: ' + others + ')' if others else ''}; time offset {fit.model['time_offset']}")
        if self.wand is not None:
            lines.extend(self.wand.lines())
        for fit in self.fits.values():
            lines.extend(f"warning: {w}" for w in fit.warnings)
        for notes in self.uncalibrated.values():
            lines.extend(f"warning: {w}" for w in notes)
        return "\n".join(lines)


class ReprojectionRms(NamedTuple):
    """The RMS of reprojection residuals.

    Attributes
    ----------
    rms_px : float
        Pixels.
    rms_mm : float
        Millimetres at each marker's depth.
    """

    rms_px: float
    rms_mm: float


def reprojection_rms(camera: RigCamera, pan_rad: np.ndarray, tilt_rad: np.ndarray, points_world: np.ndarray,
                     r: np.ndarray) -> ReprojectionRms:
    """The RMS of residuals in pixels, and in millimetres at each marker's depth.

    Parameters
    ----------
    camera : RigCamera
        The camera whose stage poses give the depths.
    pan_rad, tilt_rad : ndarray, shape (m,)
        Its stage angles at the observations (through the joint model).
    points_world : ndarray, shape (m, 3)
        The point of each observation, world frame, metres.
    r : ndarray, shape (m, 2)
        The residuals, pixels.

    Returns
    -------
    ReprojectionRms
    """
    R_cam_world, t_cam_world = camera.stage.cam_from_world(pan_rad, tilt_rad)
    depth_m = np.einsum("nij,nj->ni", R_cam_world, points_world)[:, 2] + t_cam_world[:, 2]
    mm = np.linalg.norm(r, axis=1) * depth_m / camera.intrinsics.fx * 1000.0
    return ReprojectionRms(float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))), float(np.sqrt(np.mean(mm ** 2))))


class StdLimit(NamedTuple):
    """The standard deviation above which a parameter counts as not determined by the data."""

    limit: float
    unit: str


# (fx, fy, cx, cy and the home rotation trade against each other and against a rich lens's
# terms; what they do together is the projection, whose own standard deviation is limited)
STD_LIMITS = {
    "home_position_mm": StdLimit(5.0, "mm"),
    "pan_axis_direction_deg": StdLimit(0.1, "deg"), "pan_axis_point_mm": StdLimit(5.0, "mm"),
    "tilt_axis_direction_deg": StdLimit(0.1, "deg"), "tilt_axis_point_mm": StdLimit(5.0, "mm"),
    "pan_scale": StdLimit(1e-3, ""), "tilt_scale": StdLimit(1e-3, ""), "time_offset_ms": StdLimit(0.5, "ms"),
    "projection_std_px": StdLimit(0.05, "px"),      # its 99th percentile
}


def projection_std_px(model: CameraModel, x: np.ndarray, mask: np.ndarray, cov: np.ndarray,
                      readings: JointReadings, lens_terms: int, n: int = 600, seed: int = 0) -> np.ndarray:
    """The standard deviation of the fitted projection, from the parameters' covariance.

    The model's own error bar, at points spread over the whole image, depths
    2-8 m and the range of joint readings the session visited.

    Parameters
    ----------
    model : CameraModel
    x : ndarray, shape (len(PARAMETER_NAMES),)
        The solution.
    mask : ndarray of bool, shape (len(PARAMETER_NAMES),)
        Its free parameters.
    cov : ndarray, shape (n_free, n_free)
        Their covariance (:func:`mocaptools.calibration.solver.covariance`).
    readings : JointReadings
        The readings of the observations (their range is sampled).
    lens_terms : int
        The lens model.
    n : int
        Sample points.
    seed : int

    Returns
    -------
    ndarray, shape (n,)
        Pixels.
    """
    rng = np.random.default_rng(seed)
    cam = model.camera(x, lens_terms)
    pan_reading = rng.uniform(readings.pan_rad.min(), readings.pan_rad.max(), n)
    tilt_reading = rng.uniform(readings.tilt_rad.min(), readings.tilt_rad.max(), n)
    uv_px = np.stack([rng.uniform(-0.5, cam.width - 0.5, n), rng.uniform(-0.5, cam.height - 0.5, n)], axis=1)
    angles = joint_model(x, pan_reading, tilt_reading)
    origin_world, rays_world = model.geometry(x, lens_terms).rays_world(uv_px[:, None, :], *angles)
    depth_m = rng.uniform(2.0, 8.0, n)
    R_world_cam, _ = model.geometry(x, lens_terms).world_from_cam(*angles)
    along = depth_m / np.einsum("ni,ni->n", rays_world[:, 0, :], R_world_cam[:, :, 2])
    points_world = np.ascontiguousarray(origin_world + rays_world[:, 0, :] * along[:, None])
    fixed = JointReadings.fixed(pan_reading, tilt_reading)
    J = observation_jacobian(model, x, np.flatnonzero(mask), fixed, points_world, uv_px,
                             model.residuals(x, fixed, points_world, uv_px))
    var = np.einsum("ij,jk,ik->i", J, cov, J).reshape(-1, 2).sum(axis=1)
    return np.sqrt(np.maximum(var, 0.0))


def standard_deviations(cov: np.ndarray, mask: np.ndarray) -> dict:
    """Each parameter's standard deviation, in readable units, from the covariance.

    Parameters
    ----------
    cov : ndarray, shape (n_free, n_free)
        The free parameters' covariance.
    mask : ndarray of bool, shape (len(PARAMETER_NAMES),)
        The free parameters.

    Returns
    -------
    dict of str to float
        The intrinsics and lens terms (pixels, unitless) and the gains, time
        offset (ms) and harmonics (rad) that were free; the home rotation (deg)
        and position (mm) and each axis's direction (deg) and point (mm) as
        groups; the backlashes in degrees (``pan_backlash_deg``).
    """
    full = np.zeros((len(PARAMETER_NAMES), len(PARAMETER_NAMES)))
    idx = np.flatnonzero(mask)
    full[np.ix_(idx, idx)] = cov
    var = np.diag(full)
    index = PARAMETER_INDEX

    def group(names, scale):
        return float(np.sqrt(sum(var[index[n]] for n in names)) * scale)

    std = {n: float(np.sqrt(var[index[n]])) for n in ("fx", "fy", "cx", "cy") + LENS_NAMES if mask[index[n]]}
    std["home_rotation_deg"] = group(("home_rx", "home_ry", "home_rz"), 180 / math.pi)
    std["home_position_mm"] = group(("home_x", "home_y", "home_z"), 1000.0)
    for axis in ("pan", "tilt"):
        std[f"{axis}_axis_direction_deg"] = group((f"{axis}_dir_a", f"{axis}_dir_b"), 180 / math.pi)
        std[f"{axis}_axis_point_mm"] = group((f"{axis}_point_a", f"{axis}_point_b"), 1000.0)
    for n in ("pan_scale", "tilt_scale", "time_offset_ms") + HARMONIC_NAMES:
        if mask[index[n]]:
            std[n] = float(np.sqrt(var[index[n]]))
    for n in BACKLASH_NAMES:
        if mask[index[n]]:
            std[f"{n}_deg"] = float(np.sqrt(var[index[n]]) * 180 / math.pi)
    return std


def fit_warnings(cam_id: str, std: dict, readings: JointReadings) -> list[str]:
    """What the data do not determine.

    Parameters
    ----------
    cam_id : str
        The camera, named in each warning.
    std : dict of str to float
        :func:`standard_deviations` and ``projection_std_px``; those of
        :data:`STD_LIMITS` are checked.
    readings : JointReadings
        The readings of the observations used: a pan sweep under 30 deg or a tilt sweep under 20 deg is named.

    Returns
    -------
    list of str
    """
    notes = []
    for name, value in std.items():
        if name not in STD_LIMITS:
            continue        # lens coefficients and harmonics: their projection's std speaks for them
        limit, unit = STD_LIMITS[name]
        if name == "projection_std_px" and (not np.isfinite(value) or value > limit):
            notes.append(f"{cam_id}: the fitted projection is uncertain by {value:.3g} px (99th percentile over "
                         f"the image and the joint range visited; limit {limit:g} px): the session does not "
                         f"determine the lens and the pose well enough (more frames or control points in view)")
        elif not np.isfinite(value) or value > limit:
            notes.append(f"{cam_id}: {name} is not determined by the data (std {value:.3g}{' ' + unit if unit else ''}"
                         f", limit {limit:g})")
    for axis, readings_rad, wanted_deg in (("pan", readings.pan_rad, 30.0), ("tilt", readings.tilt_rad, 20.0)):
        span_deg = math.degrees(float(np.ptp(readings_rad))) if len(readings_rad) else 0.0
        if span_deg < wanted_deg:
            notes.append(f"{cam_id}: the observations cover only {span_deg:.1f} deg of {axis}; "
                         f"the {axis} axis needs a wider sweep (>= {wanted_deg:g} deg)")
    return notes
