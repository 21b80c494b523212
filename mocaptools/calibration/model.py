"""The camera model of a calibration fit as a parameter vector.

This module owns the parametrisation a fit moves in (:data:`PARAMETER_NAMES`),
what a fit may free (:class:`FitOptions`, :func:`free_mask`), the joints' model
(:func:`joint_model`), the joint readings at the observations at any encoder time
offset (:class:`JointReadings`), and the map from a parameter vector to a camera
and to reprojection residuals (:class:`CameraModel`, with its compiled kernels).

The gauge freedoms are removed by the parametrisation: an axis direction moves by
two angles in the plane perpendicular to it (its length is not a parameter), its
point by two offsets perpendicular to it (a point may slide along its axis). The
joints' model is ``scale r + c1 (cos r - 1) + s1 (sin r - r)`` for a reading
``r``: the harmonics' constant and linear parts belong to the geometry and the
gain, so they are taken out of the fit and put back, exactly, in the rig file's
form (FORMAT.md section 2, :meth:`CameraModel.camera`). The backlash of each joint
(``backlash * side``, the side of the gears' play) is a nuisance of the fit: the
rig file has no key for it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from ..camera import Intrinsics, distort_point_at
from ..pantilt import Axis, PanTilt, perpendicular_basis, rotation_about_line
from ..rig import RigCamera
from .correspondences import FrameBlobs, Matches, StageAngles, StageSeries

__all__ = ["LENS_TERMS", "LENS_NAMES", "PARAMETER_NAMES", "PARAMETER_INDEX", "INTRINSICS", "LENS", "HOME_ROTATION",
           "HOME_POSITION", "HARMONIC_NAMES", "BACKLASH_NAMES", "FitOptions", "free_mask", "joint_model",
           "JointReadings", "CameraModel"]

LENS_TERMS = (5, 8, 12, 14)         # OpenCV's lens models, by number of distortion coefficients
LENS_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")
#: The fit's parameters, in the order of the parameter vector ``x``: the intrinsics (pixels),
#: the lens's 14 terms, the home pose's rotation vector (rad) and position (m), each axis's
#: direction (2 angles, rad) and point (2 offsets, m), the joints' model (gains, harmonics,
#: rad), the encoders' time offset (ms, from the reference rig's) and the backlashes (rad).
PARAMETER_NAMES = (
    ("fx", "fy", "cx", "cy") + LENS_NAMES
    + ("home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z",
       "pan_dir_a", "pan_dir_b", "pan_point_a", "pan_point_b",
       "tilt_dir_a", "tilt_dir_b", "tilt_point_a", "tilt_point_b",
       "pan_scale", "tilt_scale", "pan_c1", "pan_s1", "tilt_c1", "tilt_s1", "time_offset_ms",
       "pan_backlash", "tilt_backlash")
)
PARAMETER_INDEX = {name: i for i, name in enumerate(PARAMETER_NAMES)}
INTRINSICS = slice(0, 4)            # fx, fy, cx, cy
LENS = slice(4, 18)                 # the lens's terms
HOME_ROTATION = slice(18, 21)       # rotation vector of the home pose, after the reference's
HOME_POSITION = slice(21, 24)       # offset of the home position, metres
HARMONIC_NAMES = ("pan_c1", "pan_s1", "tilt_c1", "tilt_s1")
BACKLASH_NAMES = ("pan_backlash", "tilt_backlash")


@dataclass(frozen=True)
class FitOptions:
    """What a fit may free.

    Attributes
    ----------
    lens_terms : {5, 8, 12, 14}
        The lens model.
    fit_k3 : bool
        Free k3.
    fit_scale : bool
        Free both joints' gains.
    harmonics : bool
        Free the encoders' once-a-revolution harmonics.
    offset : bool
        Free the encoders' time offset and the joints' backlashes.
    """

    lens_terms: int = 5
    fit_k3: bool = True
    fit_scale: bool = True
    harmonics: bool = False
    offset: bool = False


def free_mask(free: str | Sequence[str], options: FitOptions) -> np.ndarray:
    """Which parameters a fit moves.

    Parameters
    ----------
    free : "all" or sequence of str
        Every parameter ``options`` allows, or these (of :data:`PARAMETER_NAMES`;
        the time offset only where ``options.offset``).
    options : FitOptions

    Returns
    -------
    ndarray of bool, shape (len(PARAMETER_NAMES),)
    """
    mask = np.zeros(len(PARAMETER_NAMES), bool)
    index = PARAMETER_INDEX
    if free == "all":
        mask[INTRINSICS] = True
        mask[LENS.start:LENS.start + options.lens_terms] = True
        mask[index["k3"]] = options.fit_k3
        mask[HOME_ROTATION] = mask[HOME_POSITION] = True
        mask[index["pan_dir_a"]:index["tilt_point_b"] + 1] = True
        mask[index["pan_scale"]] = mask[index["tilt_scale"]] = options.fit_scale
        for name in HARMONIC_NAMES:
            mask[index[name]] = options.harmonics
        mask[index["time_offset_ms"]] = options.offset
        for name in BACKLASH_NAMES:
            mask[index[name]] = options.offset
    else:
        mask[[index[n] for n in free if n != "time_offset_ms" or options.offset]] = True
    return mask


def joint_model(x: np.ndarray, pan_reading: np.ndarray, tilt_reading: np.ndarray,
                side: Optional[np.ndarray] = None) -> StageAngles:
    """The angles of the fit's joint model for raw readings.

    ``scale r + c1 (cos r - 1) + s1 (sin r - r)``: gains and once-a-revolution
    harmonics whose constant and linear parts are taken out (they are the
    geometry's and the gain's), plus, given the sides of the gears' play,
    ``backlash * side`` (half the play).

    Parameters
    ----------
    x : ndarray, shape (len(PARAMETER_NAMES),)
        The parameters.
    pan_reading, tilt_reading : ndarray, shape (m,)
        Raw readings, radians.
    side : ndarray, shape (2, m), optional
        Each joint's side of its play (+1 or -1; 0 unknown).

    Returns
    -------
    StageAngles
        Shape (m,) each, radians.
    """
    i = PARAMETER_INDEX["pan_scale"]
    pan_scale, tilt_scale, pan_c1, pan_s1, tilt_c1, tilt_s1 = x[i], x[i + 1], x[i + 2], x[i + 3], x[i + 4], x[i + 5]
    pan_rad = pan_scale * pan_reading
    tilt_rad = tilt_scale * tilt_reading
    if pan_c1 or pan_s1:
        pan_rad = pan_rad + pan_c1 * (np.cos(pan_reading) - 1.0) + pan_s1 * (np.sin(pan_reading) - pan_reading)
    if tilt_c1 or tilt_s1:
        tilt_rad = tilt_rad + tilt_c1 * (np.cos(tilt_reading) - 1.0) + tilt_s1 * (np.sin(tilt_reading) - tilt_reading)
    if side is not None:
        pan_backlash, tilt_backlash = x[PARAMETER_INDEX["pan_backlash"]], x[PARAMETER_INDEX["tilt_backlash"]]
        if pan_backlash:
            pan_rad = pan_rad + pan_backlash * side[0]
        if tilt_backlash:
            tilt_rad = tilt_rad + tilt_backlash * side[1]
    return StageAngles(pan_rad, tilt_rad)


@dataclass
class JointReadings:
    """One camera's raw joint readings at its observations, at any encoder time offset.

    Without joint series (or with the offset at its reference value) the
    readings are those of the frames; otherwise they are interpolated afresh at
    ``stamp + reference offset + d``, as the recording's reader does.

    Attributes
    ----------
    pan_rad, tilt_rad : ndarray, shape (m,)
        The readings at the reference offset.
    side : ndarray, shape (2, m)
        The side of each joint's gears' play at each observation.
    speed_rad_s : ndarray, shape (m,)
        How fast the stage turned at each observation.
    series : StageSeries, optional
        The joints' series (None: the readings do not depend on the offset).
    t_ns : ndarray of float, shape (m,), optional
        The observations' stamps plus the reference offset.
    exact_at_zero : bool
        ``pan_rad`` and ``tilt_rad`` are the readings at ``d = 0``.
    """

    pan_rad: np.ndarray
    tilt_rad: np.ndarray
    side: np.ndarray
    speed_rad_s: np.ndarray
    series: Optional[StageSeries] = None
    t_ns: Optional[np.ndarray] = None
    exact_at_zero: bool = True

    @classmethod
    def of(cls, frames: FrameBlobs, matches: Matches, ref_offset_ns: int) -> "JointReadings":
        """The readings at the observations ``matches`` of ``frames``, around the reference
        offset ``ref_offset_ns``."""
        series = frames.joints if frames.stamps_ns is not None and frames.joints is not None \
            and min(len(s.t_ns) for s in frames.joints) >= 2 else None
        return cls(matches.pan_rad, matches.tilt_rad,
                   side=frames.sides_at(ref_offset_ns)[:, matches.frame],
                   speed_rad_s=frames.speeds_rad_s(ref_offset_ns)[matches.frame],
                   series=series,
                   t_ns=None if series is None else (frames.stamps_ns[matches.frame] + ref_offset_ns).astype(float),
                   exact_at_zero=ref_offset_ns == frames.offset_ns)

    @classmethod
    def fixed(cls, pan_rad: np.ndarray, tilt_rad: np.ndarray) -> "JointReadings":
        """Readings that do not depend on the time offset (sample points of the model)."""
        return cls(pan_rad, tilt_rad, side=np.zeros((2, len(pan_rad))), speed_rad_s=np.zeros(len(pan_rad)))

    def at(self, offset_ms: float) -> StageAngles:
        """The readings at the time offset ``offset_ms`` from the reference, shape (m,) each."""
        if self.series is None or (offset_ms == 0.0 and self.exact_at_zero):
            return StageAngles(self.pan_rad, self.tilt_rad)
        t_ns = self.t_ns + offset_ms * 1e6
        (pan_t_ns, pan), (tilt_t_ns, tilt) = self._float_series
        return StageAngles(np.interp(t_ns, pan_t_ns, pan), np.interp(t_ns, tilt_t_ns, tilt))

    def angles(self, x: np.ndarray) -> StageAngles:
        """The joint model's angles (:func:`joint_model`) at the observations for parameters ``x``."""
        return joint_model(x, *self.at(float(x[PARAMETER_INDEX["time_offset_ms"]])), self.side)

    @functools.cached_property
    def _float_series(self):
        return tuple((s.t_ns.astype(float), s.position) for s in self.series)


class CameraModel:
    """Maps the parameter vector (:data:`PARAMETER_NAMES`) to a camera around a reference camera.

    The fit's joint model (:func:`joint_model`) differs from the rig file's by
    the harmonics' constant and linear parts; :meth:`camera` turns a solution into
    the file's form exactly (the constant becomes a turn of the geometry).

    Parameters
    ----------
    ref : RigCamera
        The reference camera: ``x`` moves its geometry.

    Attributes
    ----------
    x0 : ndarray, shape (len(PARAMETER_NAMES),)
        The parameters of the reference camera.
    """

    def __init__(self, ref: RigCamera):
        self.ref = ref
        stage = ref.stage
        self.pan_basis = perpendicular_basis(stage.pan_axis.direction)
        self.tilt_basis = perpendicular_basis(stage.tilt_axis.direction)
        intr = ref.intrinsics
        self.x0 = np.zeros(len(PARAMETER_NAMES))
        dist = np.zeros(14)
        given = np.asarray(intr.dist, float).ravel()
        dist[:given.size] = given
        self.x0[INTRINSICS] = [intr.fx, intr.fy, intr.cx, intr.cy]
        self.x0[LENS] = dist
        self.x0[PARAMETER_INDEX["pan_scale"]:PARAMETER_INDEX["pan_scale"] + 2] = ref.joint_scale

    def geometry(self, x: np.ndarray, lens_terms: int = 14) -> RigCamera:
        """The camera of the fit's own joint model (gains 1, no harmonics), with ``lens_terms`` lens terms."""
        stage = self.ref.stage
        i = PARAMETER_INDEX["pan_dir_a"]
        R_world_cam_home = stage.R_world_cam_home @ Rotation.from_rotvec(x[HOME_ROTATION]).as_matrix()
        pan_dir = stage.pan_axis.direction + x[i:i + 2] @ self.pan_basis
        tilt_dir = stage.tilt_axis.direction + x[i + 4:i + 6] @ self.tilt_basis
        fitted = PanTilt(
            pan_axis=Axis(pan_dir, stage.pan_axis.point + x[i + 2:i + 4] @ self.pan_basis),
            tilt_axis=Axis(tilt_dir, stage.tilt_axis.point + x[i + 6:i + 8] @ self.tilt_basis),
            R_world_cam_home=R_world_cam_home,
            t_world_cam_home=stage.t_world_cam_home + x[HOME_POSITION],
        )
        dist = x[LENS][:lens_terms]
        return self.ref.replace(intrinsics=Intrinsics(x[0], x[1], x[2], x[3], dist), stage=fitted,
                                joint_scale=(1.0, 1.0), joint_harmonics={"pan": (), "tilt": ()})

    def camera(self, x: np.ndarray, lens_terms: int = 14) -> RigCamera:
        """The camera of parameters ``x`` in the rig file's form, with ``lens_terms`` lens terms."""
        cam = self.geometry(x, lens_terms)
        stage = cam.stage
        i = PARAMETER_INDEX["pan_scale"]
        pan_scale, tilt_scale, pan_c1, pan_s1, tilt_c1, tilt_s1 = (float(v) for v in x[i:i + 6])
        # the file's angle is the fit's plus c1: turn the geometry back by c1 (tilt first, then pan)
        R_tilt, t_tilt = rotation_about_line(stage.tilt_axis.direction, stage.tilt_axis.point, -tilt_c1)
        R_home, t_home = R_tilt @ stage.R_world_cam_home, R_tilt @ stage.t_world_cam_home + t_tilt
        R_pan, t_pan = rotation_about_line(stage.pan_axis.direction, stage.pan_axis.point, -pan_c1)
        tilt_axis = Axis(R_pan @ stage.tilt_axis.direction, R_pan @ stage.tilt_axis.point + t_pan)
        turned = PanTilt(stage.pan_axis, tilt_axis, R_pan @ R_home, R_pan @ t_home + t_pan)
        harmonics = {"pan": ((1, pan_c1, pan_s1),) if (pan_c1 or pan_s1) else (),
                     "tilt": ((1, tilt_c1, tilt_s1),) if (tilt_c1 or tilt_s1) else ()}
        offset_ns = int(self.ref.joint_time_offset_ns) + int(round(float(x[PARAMETER_INDEX["time_offset_ms"]]) * 1e6))
        return cam.replace(stage=turned, joint_scale=(pan_scale - pan_s1, tilt_scale - tilt_s1),
                           joint_harmonics=harmonics, joint_time_offset_ns=offset_ns)

    def stage_table(self, x: np.ndarray) -> np.ndarray:
        """The geometry as the kernel's row.

        Returns
        -------
        ndarray, shape (24,)
            Pan axis (unit direction, point), tilt axis (unit direction, point),
            ``R_world_cam_home`` (row-major) and ``t_world_cam_home``.
        """
        stage = self.ref.stage
        i = PARAMETER_INDEX["pan_dir_a"]
        R_world_cam_home = stage.R_world_cam_home @ _rotvec_matrix(x[HOME_ROTATION])
        pan_dir = stage.pan_axis.direction + x[i:i + 2] @ self.pan_basis
        tilt_dir = stage.tilt_axis.direction + x[i + 4:i + 6] @ self.tilt_basis
        return np.concatenate([
            pan_dir / np.linalg.norm(pan_dir), stage.pan_axis.point + x[i + 2:i + 4] @ self.pan_basis,
            tilt_dir / np.linalg.norm(tilt_dir), stage.tilt_axis.point + x[i + 6:i + 8] @ self.tilt_basis,
            R_world_cam_home.ravel(), stage.t_world_cam_home + x[HOME_POSITION]])

    def normalised(self, x: np.ndarray, readings: JointReadings, points_world: np.ndarray) -> np.ndarray:
        """The observed points' ideal normalised image coordinates.

        Parameters
        ----------
        x : ndarray, shape (len(PARAMETER_NAMES),)
        readings : JointReadings
            The joints at each observation.
        points_world : ndarray, shape (m, 3)
            The point of each observation, world frame, metres (C-contiguous).

        Returns
        -------
        ndarray, shape (m, 2)
            NaN behind the camera.
        """
        pan_rad, tilt_rad = readings.angles(x)
        out = np.empty((len(points_world), 2))
        _normalised_kernel(self.stage_table(x), np.ascontiguousarray(pan_rad, float),
                           np.ascontiguousarray(tilt_rad, float), points_world, out)
        return out

    @staticmethod
    def lens_residuals(x: np.ndarray, xy_ideal: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
        """Reprojection residuals of points given by their ideal normalised coordinates.

        Parameters
        ----------
        x : ndarray, shape (len(PARAMETER_NAMES),)
            Only the intrinsics and the lens's terms are used.
        xy_ideal : ndarray, shape (m, 2)
            :meth:`normalised`.
        uv_px : ndarray, shape (m, 2)
            The observations, pixels.

        Returns
        -------
        ndarray, shape (2 m,)
            Projected minus observed, u and v of each observation in turn; 1e3 behind the camera.
        """
        out = np.empty(2 * len(uv_px))
        _lens_kernel(np.ascontiguousarray(x[:LENS.stop]), xy_ideal, uv_px, out)
        return out

    def residuals(self, x: np.ndarray, readings: JointReadings, points_world: np.ndarray,
                  uv_px: np.ndarray) -> np.ndarray:
        """Reprojection residuals, shape (2 m,), u and v of each observation in turn
        (see :meth:`normalised` and :meth:`lens_residuals`)."""
        return self.lens_residuals(x, self.normalised(x, readings, points_world), uv_px)


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """The rotation of rotation vector ``v`` (Rodrigues), shape (3, 3)."""
    angle = math.sqrt(float(v @ v))
    if angle < 1e-300:
        return np.eye(3)
    k = v / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


@njit(cache=True, nogil=True, inline="always")
def _turn(v0, v1, v2, g, o, angle):
    """``v`` turned by ``angle`` about the line of ``g[o:o + 3]`` (unit direction) through ``g[o + 3:o + 6]``."""
    kx, ky, kz = g[o], g[o + 1], g[o + 2]
    px, py, pz = v0 - g[o + 3], v1 - g[o + 4], v2 - g[o + 5]
    c, s = math.cos(angle), math.sin(angle)
    dot = (kx * px + ky * py + kz * pz) * (1.0 - c)
    cx, cy, cz = ky * pz - kz * py, kz * px - kx * pz, kx * py - ky * px
    return (px * c + cx * s + kx * dot + g[o + 3], py * c + cy * s + ky * dot + g[o + 4],
            pz * c + cz * s + kz * dot + g[o + 5])


@njit(cache=True, nogil=True)
def _normalised_kernel(g, pan, tilt, points_world, out):
    """Ideal normalised coordinates of world points seen at stage angles (FORMAT.md's kinematics):
    ``p_cam = R_home^T (Rot_tilt^-1 Rot_pan^-1 p_world - t_home)``; NaN behind the camera."""
    for i in range(len(pan)):
        x0, x1, x2 = _turn(points_world[i, 0], points_world[i, 1], points_world[i, 2], g, 0, -pan[i])
        x0, x1, x2 = _turn(x0, x1, x2, g, 6, -tilt[i])
        d0, d1, d2 = x0 - g[21], x1 - g[22], x2 - g[23]
        z = g[14] * d0 + g[17] * d1 + g[20] * d2
        if z <= 0.0:
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            continue
        out[i, 0] = (g[12] * d0 + g[15] * d1 + g[18] * d2) / z
        out[i, 1] = (g[13] * d0 + g[16] * d1 + g[19] * d2) / z


@njit(cache=True, nogil=True)
def _lens_kernel(lens, xy_ideal, uv_px, out):
    """Projected (OpenCV's lens) minus observed pixels of ideal normalised points; 1e3 behind the camera."""
    for i in range(len(xy_ideal)):
        xn, yn = xy_ideal[i, 0], xy_ideal[i, 1]
        if xn != xn:
            out[2 * i] = 1e3
            out[2 * i + 1] = 1e3
            continue
        xd, yd = distort_point_at(xn, yn, lens, 4)
        out[2 * i] = lens[0] * xd + lens[2] - uv_px[i, 0]
        out[2 * i + 1] = lens[1] * yd + lens[3] - uv_px[i, 1]
