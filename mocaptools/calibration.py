"""Calibrate pan-tilt cameras from a calibration session.

Every camera's intrinsics (fx, fy, cx, cy and OpenCV's lens model of 5, 8, 12
or 14 terms), home pose, both stage axes (direction and position), both joint
gains, and where the session determines them the encoders' once-a-revolution
errors and their time offset, come from one session in which the stages sweep
their range while surveyed control points stay still. Nobody labels which blob
is which control point; the method finds out.

Correspondences
---------------
A per-frame PnP cannot be relied on: narrow lenses see one to three control
points in many frames. Instead every frame is predicted from one camera model
that holds for the whole session, and the model and the correspondences are
refined together, coarse to fine:

1. *Voting.* With the nominal rig every control point is projected into every
   frame (at that frame's stage angles). The nominal home orientation is off by
   up to 3 deg, which moves all predictions by nearly the same image offset in
   every frame (the error is fixed to the camera). Every (blob, prediction)
   pair closer than ``search_px`` votes for its offset in a 2-D histogram over
   all frames; the peak is the offset, turned into a rotation of the home pose.
2. *Gated matching.* In each frame a blob and a predicted point are matched when
   each is the other's nearest, they are closer than the gate, and the second
   nearest prediction is clearly farther (no ambiguous pairs). Spurious blobs,
   reflections of the room and points out of view simply stay unmatched.
3. *Fit and tighten.* A robust fit of a growing set of parameters (orientation
   and focal length; then position and radial distortion; then everything)
   improves the predictions, and the gate shrinks (24, 8, 3, 1.5 px) until the
   matches settle.

The fit
-------
Maximum likelihood on the reprojection error of all of a camera's observations
at all stage poses at once. The gauge freedoms are removed by the
parametrisation: an axis direction moves by two angles in the plane
perpendicular to it (its length is not a parameter), its point by two offsets
perpendicular to it (a point may slide along its axis). The joints' model is
``scale r + c1 (cos r - 1) + s1 (sin r - r)`` for a reading ``r``: the harmonics'
constant and linear parts belong to the geometry and the gain, so they are taken
out of the fit and put back, exactly, in the rig file's form (FORMAT.md section
2); a weak Gaussian prior (``HARMONIC_PRIOR_RAD``) keeps them from trading
against the gain over a short range. The encoders' time offset
(``joint_time_offset_ns``) is fitted when the stages turned during at least a
fifth of the exposures (a continuous sweep, or the moves between held poses),
the readings interpolated afresh from the joint states at every trial offset,
together with each joint's backlash (``backlash * side``, the side of the gears'
play from :func:`mocaptools.pantilt.gear_sides`; a nuisance under the prior
``BACKLASH_PRIOR_RAD``, reported but not written to the rig, which has no key for
it); otherwise the frames taken while a stage turned are left out. The coarse stages
use a Huber loss; the final stage rejects residuals beyond five robust standard
deviations and solves plain least squares (the maximum likelihood estimate for
Gaussian image noise). The cameras are independent given the surveyed points,
so each camera is its own small problem and cameras are fitted in parallel
processes.

Model selection
---------------
The richest model the session determines, by the Bayesian information
criterion: starting from 5 lens terms, 8, 12 and 14 are tried in turn (each from
the best so far); then the encoders' harmonics. The report gives the model chosen and
every candidate's BIC relative to it.

Report
------
Per camera: RMS reprojection error (px, and mm at the markers' depth),
observations used and rejected, each parameter's standard deviation from the
covariance ``sigma^2 (J^T J)^-1``, the 99th percentile of the fitted
projection's own standard deviation where the session observed
(``projection_std_px``), the model chosen, and warnings naming what the data
do not determine. Lens coefficients are not warned about one by one (a rich
lens model's coefficients are correlated while its projection is well
determined): the projection's standard deviation speaks for them.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import logging
import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from .camera import Intrinsics, distort_point_at
from .controlpoints import ControlPoints
from .detection import detect
from .errors import CalibrationError
from .pantilt import Axis, PanTilt, gear_sides, perpendicular_basis, rotation_about_line, rotation_matrix
from .parallel import one_blas_thread, process_pool
from .progress import ProgressFn
from .recording import Recording, joint_mapping
from .rig import Rig, RigCamera

log = logging.getLogger(__name__)

__all__ = [
    "FrameBlobs", "Matches", "CameraFit", "CalibrationResult", "collect_blobs", "find_correspondences",
    "fit_camera", "calibrate", "model_error_px", "PARAMETER_NAMES",
]

LENS_TERMS = (5, 8, 12, 14)         # OpenCV's lens models, by number of distortion coefficients
_LENS_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")
PARAMETER_NAMES = (
    ("fx", "fy", "cx", "cy") + _LENS_NAMES
    + ("home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z",
       "pan_dir_a", "pan_dir_b", "pan_point_a", "pan_point_b",
       "tilt_dir_a", "tilt_dir_b", "tilt_point_a", "tilt_point_b",
       "pan_scale", "tilt_scale", "pan_c1", "pan_s1", "tilt_c1", "tilt_s1", "time_offset_ms",
       "pan_backlash", "tilt_backlash")
)
_INDEX = {name: i for i, name in enumerate(PARAMETER_NAMES)}
_LENS = slice(4, 18)
_HOME = slice(18, 24)
_HARMONICS = ("pan_c1", "pan_s1", "tilt_c1", "tilt_s1")
_BACKLASH = ("pan_backlash", "tilt_backlash")
_STAGES = (
    # (gate px, free parameters, Huber scale px)
    (24.0, ("fx", "home_rx", "home_ry", "home_rz"), 6.0),
    (8.0, ("fx", "fy", "home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z", "k1"), 2.0),
    (3.0, "all", 0.7),
    (1.5, "all", 0.3),
)
MIN_OBSERVATIONS = 30
MOVING_RAD_S = 0.03          # a stage turning faster than this at a frame moved during its exposure
FAST_RAD_S = 2.0             # frames of a stage turning faster are left out (long motion-blurred streaks)


# -- observations ------------------------------------------------------------------

@dataclass
class FrameBlobs:
    """One camera's blobs in every frame of the session.

    ``pan_rad`` and ``tilt_rad`` are the raw joint readings (no gains or
    harmonics) interpolated at each frame's stamp plus the reference rig's
    ``joint_time_offset_ns``; ``joints``, when known, holds the whole series of
    both joints' readings, so that the fit can read them at another offset.
    """

    camera: str
    pan_rad: np.ndarray                   # (n_frames,) joint readings
    tilt_rad: np.ndarray                  # (n_frames,)
    uv_px: list = field(default_factory=list)    # n_frames arrays of shape (k, 2)
    stamps_ns: Optional[np.ndarray] = None       # (n_frames,) the frames' header stamps
    joints: Optional[tuple] = None                # (pan, tilt) JointSeries of the raw readings
    offset_ns: int = 0                            # the time offset pan_rad and tilt_rad were read at

    def __len__(self) -> int:
        return len(self.pan_rad)

    def speeds_rad_s(self, offset_ns: Optional[int] = None) -> np.ndarray:
        """How fast each frame's stage turned at ``stamp + offset_ns`` (by default the
        frames' own offset; both joints), shape (n_frames,); zeros without joint series."""
        if self.joints is None or self.stamps_ns is None:
            return np.zeros(len(self))
        t = (self.stamps_ns + (self.offset_ns if offset_ns is None else offset_ns)).astype(float)
        rates = []
        for s in self.joints:
            ts = s.t_ns.astype(float)
            if len(ts) < 2:
                return np.zeros(len(self))
            rates.append(np.interp(t, 0.5 * (ts[1:] + ts[:-1]), np.diff(s.position) / (np.diff(ts) * 1e-9)))
        return np.hypot(*rates)

    @functools.cached_property
    def joint_sides(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """The side of each joint's gears' play at every state of its series (see
        :func:`mocaptools.pantilt.gear_sides`), or None without joint series."""
        if self.joints is None:
            return None
        return tuple(gear_sides(s.t_ns, s.position) for s in self.joints)

    def sides_at(self, offset_ns: int) -> np.ndarray:
        """The side of each joint's play at each frame's ``stamp + offset_ns`` (that of the
        nearest state), shape (2, n_frames); zeros without joint series."""
        sides = self.joint_sides
        if sides is None or self.stamps_ns is None:
            return np.zeros((2, len(self)))
        t = self.stamps_ns + offset_ns
        out = np.zeros((2, len(self)))
        for j, (series, side) in enumerate(zip(self.joints, sides)):
            if not len(series.t_ns):
                continue
            i = np.clip(np.searchsorted(series.t_ns, t), 1, max(len(series.t_ns) - 1, 1))
            before = np.maximum(i - 1, 0)
            nearest = np.where(np.abs(series.t_ns[np.minimum(i, len(series.t_ns) - 1)] - t)
                               < np.abs(t - series.t_ns[before]), np.minimum(i, len(series.t_ns) - 1), before)
            out[j] = side[nearest]
        return out

    def readings_at(self, offset_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """The frames' readings interpolated at ``stamp + offset_ns`` (as read, without joint series)."""
        if offset_ns == self.offset_ns or self.joints is None or self.stamps_ns is None \
                or not all(len(s.t_ns) for s in self.joints):
            return self.pan_rad, self.tilt_rad
        t = (self.stamps_ns + offset_ns).astype(float)
        return tuple(np.interp(t, s.t_ns.astype(float), s.position) for s in self.joints)


def collect_blobs(recording: Recording, rig: Rig, progress: ProgressFn = None,
                  workers: int = 2) -> dict[str, FrameBlobs]:
    """Detect the blobs of every frame of every camera of ``rig`` in ``recording``.

    Detection runs in a thread pool (its compiled kernels release the GIL) with a bounded
    number of frames in flight. Each camera's joint series are read too (a
    calibration session is short), for the fit of the encoders' time offset.
    """
    cams = joint_mapping(rig, raw=True)     # the raw readings: gains 1, no harmonics, the same time offsets
    pans: dict[str, list] = {c.id: [] for c in cams}
    tilts: dict[str, list] = {c.id: [] for c in cams}
    stamps: dict[str, list] = {c.id: [] for c in cams}
    blobs: dict[str, list] = {c.id: [] for c in cams}
    total = None
    done = 0
    with concurrent.futures.ThreadPoolExecutor(max(1, workers)) as pool:
        pending: list = []

        def drain(limit: int) -> None:
            nonlocal done
            while len(pending) > limit:
                cam_id, pan, tilt, stamp, future = pending.pop(0)
                pans[cam_id].append(pan)
                tilts[cam_id].append(tilt)
                stamps[cam_id].append(stamp)
                blobs[cam_id].append(future.result().uv_px)
                done += 1
                if progress is not None and done % 50 == 0:
                    progress(done, total or done)

        for step in recording.steps(cams):
            for cam_id, frame in step.frames.items():
                pending.append((cam_id, frame.pan_rad, frame.tilt_rad, frame.stamp_ns,
                                pool.submit(detect, frame.image)))
            drain(8 * max(1, workers))
        drain(0)
    series = recording.joint_states()
    out = {}
    for c in cams:
        joints = None
        if c.pan_joint in series and c.tilt_joint in series:
            joints = (series[c.pan_joint], series[c.tilt_joint])
        out[c.id] = FrameBlobs(c.id, np.array(pans[c.id], float), np.array(tilts[c.id], float), blobs[c.id],
                               np.array(stamps[c.id], dtype=np.int64), joints, int(c.joint_time_offset_ns))
    return out


@dataclass(frozen=True)
class Matches:
    """Which blob is which control point: one row per observation."""

    frame: np.ndarray         # (m,) frame index
    point: np.ndarray         # (m,) control point index
    uv_px: np.ndarray         # (m, 2)
    pan_rad: np.ndarray       # (m,) readings
    tilt_rad: np.ndarray      # (m,)
    blob: Optional[np.ndarray] = None     # (m,) index of the blob in its frame

    def __len__(self) -> int:
        return len(self.frame)

    def subset(self, keep: np.ndarray) -> "Matches":
        return Matches(self.frame[keep], self.point[keep], self.uv_px[keep], self.pan_rad[keep],
                       self.tilt_rad[keep], None if self.blob is None else self.blob[keep])


def _predict(cam: RigCamera, frames: FrameBlobs, points_world: np.ndarray) -> np.ndarray:
    """Projections of every control point in every frame, (n_frames, n_points, 2); NaN when unseen."""
    pan, tilt = cam.joint_angles(*frames.readings_at(int(cam.joint_time_offset_ns)))
    uv, seen = cam.sees(points_world, pan, tilt, margin_px=-4.0)
    uv[~seen] = np.nan
    return uv


def _vote_offset(predicted: np.ndarray, frames: FrameBlobs, search_px: float, bin_px: float = 2.0):
    """The image offset most (blob - prediction) pairs agree on, and its support."""
    diffs = []
    for uv_pred, uv_obs in zip(predicted, frames.uv_px):
        ok = np.isfinite(uv_pred[:, 0])
        if not ok.any() or len(uv_obs) == 0:
            continue
        d = uv_obs[:, None, :] - uv_pred[None, ok, :]
        d = d.reshape(-1, 2)
        diffs.append(d[np.all(np.abs(d) < search_px, axis=1)])
    if not diffs:
        return np.zeros(2), 0
    d = np.concatenate(diffs)
    n_bins = int(2 * search_px / bin_px)
    hist, ue, ve = np.histogram2d(d[:, 0], d[:, 1], bins=n_bins, range=[[-search_px, search_px]] * 2)
    # smooth by a 5 x 5 box so that a slightly spread peak still wins
    k = 2
    padded = np.pad(hist, k)
    smooth = sum(padded[i:i + n_bins, j:j + n_bins] for i in range(2 * k + 1) for j in range(2 * k + 1))
    i, j = np.unravel_index(np.argmax(smooth), smooth.shape)
    centre = np.array([(ue[i] + ue[i + 1]) / 2, (ve[j] + ve[j + 1]) / 2])
    near = np.all(np.abs(d - centre) < 3 * bin_px * (k + 0.5), axis=1)
    return (d[near].mean(axis=0) if near.any() else centre), int(smooth[i, j])


def _match(predicted: np.ndarray, frames: FrameBlobs, gate_px: float, ratio: float = 2.0) -> Matches:
    """Mutual-nearest, gated, unambiguous blob-to-prediction pairs in every frame."""
    rows_f, rows_p, rows_b = [], [], []
    for f, (uv_pred, uv_obs) in enumerate(zip(predicted, frames.uv_px)):
        ok = np.flatnonzero(np.isfinite(uv_pred[:, 0]))
        if len(ok) == 0 or len(uv_obs) == 0:
            continue
        dist = np.linalg.norm(uv_obs[:, None, :] - uv_pred[None, ok, :], axis=2)   # (k, n_ok)
        best_p = np.argmin(dist, axis=1)
        d1 = dist[np.arange(len(uv_obs)), best_p]
        best_b = np.argmin(dist, axis=0)
        if dist.shape[1] > 1:
            d2 = np.partition(dist, 1, axis=1)[:, 1]
        else:
            d2 = np.full(len(uv_obs), np.inf)
        # the second-nearest blob of the chosen point must be far too (no two blobs for one point)
        if dist.shape[0] > 1:
            d2b = np.partition(dist, 1, axis=0)[1, best_p]
        else:
            d2b = np.full(len(uv_obs), np.inf)
        keep = (d1 < gate_px) & (best_b[best_p] == np.arange(len(uv_obs))) & (d2 > ratio * d1) \
            & (d2b > ratio * d1)
        for b in np.flatnonzero(keep):
            rows_f.append(f)
            rows_p.append(ok[best_p[b]])
            rows_b.append(b)
    frame = np.array(rows_f, dtype=int)
    blob = np.array(rows_b, dtype=int)
    uv = np.array([frames.uv_px[f][b] for f, b in zip(frame, blob)], float).reshape(-1, 2)
    return Matches(frame, np.array(rows_p, dtype=int), uv, frames.pan_rad[frame], frames.tilt_rad[frame], blob)


# -- the camera model as a parameter vector ----------------------------------------



class _Readings:
    """One camera's joint readings at its observations, at any encoder time offset.

    Without joint series (or with the offset at its reference value) the readings
    are those of the frames; otherwise they are interpolated afresh at
    ``stamp + reference offset + d``, as the recording's reader does. ``side``
    (2, m) is the side of each joint's gears' play at each observation.
    """

    def __init__(self, frames: FrameBlobs, m: Matches, ref_offset_ns: int):
        self.pan, self.tilt = m.pan_rad, m.tilt_rad
        self.exact_at_zero = ref_offset_ns == frames.offset_ns      # the frames' readings are those at d = 0
        self.speed = frames.speeds_rad_s(ref_offset_ns)[m.frame]
        self.side = frames.sides_at(ref_offset_ns)[:, m.frame]
        self.series = frames.joints if frames.stamps_ns is not None and frames.joints is not None \
            and min(len(s.t_ns) for s in frames.joints) >= 2 else None
        self.t_ns = None if self.series is None else (frames.stamps_ns[m.frame] + ref_offset_ns).astype(float)

    def at(self, offset_ms: float) -> tuple[np.ndarray, np.ndarray]:
        if self.series is None or (offset_ms == 0.0 and self.exact_at_zero):
            return self.pan, self.tilt
        t = self.t_ns + offset_ms * 1e6
        (tp, p), (tq, q) = self._float_series
        return np.interp(t, tp, p), np.interp(t, tq, q)

    def angles(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The joint model's angles (:func:`_joint_model`) at the observations for parameters ``x``."""
        return _joint_model(x, *self.at(float(x[_INDEX["time_offset_ms"]])), self.side)

    @functools.cached_property
    def _float_series(self):
        return tuple((s.t_ns.astype(float), s.position) for s in self.series)


def _joint_model(x: np.ndarray, pan_reading: np.ndarray, tilt_reading: np.ndarray,
                 side: Optional[np.ndarray] = None):
    """The angles of the fit's joint model: gains and once-a-revolution harmonics
    whose constant and linear parts are taken out (they are the geometry's and the
    gain's), ``scale r + c1 (cos r - 1) + s1 (sin r - r)``, plus, given the sides of
    the gears' play (2, m), ``backlash * side`` (half the play; the rig file holds
    no backlash: it is a nuisance of the fit)."""
    i = _INDEX["pan_scale"]
    sp, st, pc, ps, tc, ts = x[i], x[i + 1], x[i + 2], x[i + 3], x[i + 4], x[i + 5]
    pan = sp * pan_reading
    tilt = st * tilt_reading
    if pc or ps:
        pan = pan + pc * (np.cos(pan_reading) - 1.0) + ps * (np.sin(pan_reading) - pan_reading)
    if tc or ts:
        tilt = tilt + tc * (np.cos(tilt_reading) - 1.0) + ts * (np.sin(tilt_reading) - tilt_reading)
    if side is not None:
        pb, tb = x[_INDEX["pan_backlash"]], x[_INDEX["tilt_backlash"]]
        if pb:
            pan = pan + pb * side[0]
        if tb:
            tilt = tilt + tb * side[1]
    return pan, tilt


class _Model:
    """Maps the parameter vector (PARAMETER_NAMES) to a camera around a reference camera.

    The fit's joint model (:func:`_joint_model`) differs from the rig file's by
    the harmonics' constant and linear parts; :meth:`camera` turns a solution into
    the file's form exactly (the constant becomes a turn of the geometry).
    """

    def __init__(self, ref: RigCamera, lens_terms: int = 14):
        self.ref = ref
        st = ref.stage
        self.pan_basis = perpendicular_basis(st.pan_axis.direction)
        self.tilt_basis = perpendicular_basis(st.tilt_axis.direction)
        intr = ref.intrinsics
        self.x0 = np.zeros(len(PARAMETER_NAMES))
        dist = np.zeros(14)
        given = np.asarray(intr.dist, float).ravel()
        dist[:given.size] = given
        self.x0[:4] = [intr.fx, intr.fy, intr.cx, intr.cy]
        self.x0[_LENS] = dist
        self.x0[_INDEX["pan_scale"]:_INDEX["pan_scale"] + 2] = ref.joint_scale

    def geometry(self, x: np.ndarray, lens_terms: int = 14) -> RigCamera:
        """The camera of the fit's own joint model (gains 1, no harmonics)."""
        st = self.ref.stage
        i = _INDEX["pan_dir_a"]
        R_home = st.R_world_cam_home @ Rotation.from_rotvec(x[18:21]).as_matrix()
        pan_dir = st.pan_axis.direction + x[i:i + 2] @ self.pan_basis
        tilt_dir = st.tilt_axis.direction + x[i + 4:i + 6] @ self.tilt_basis
        stage = PanTilt(
            pan_axis=Axis(pan_dir, st.pan_axis.point + x[i + 2:i + 4] @ self.pan_basis),
            tilt_axis=Axis(tilt_dir, st.tilt_axis.point + x[i + 6:i + 8] @ self.tilt_basis),
            R_world_cam_home=R_home,
            t_world_cam_home=st.t_world_cam_home + x[21:24],
        )
        dist = x[_LENS][:lens_terms]
        return self.ref.replace(intrinsics=Intrinsics(x[0], x[1], x[2], x[3], dist), stage=stage,
                                joint_scale=(1.0, 1.0), joint_harmonics={"pan": (), "tilt": ()})

    def camera(self, x: np.ndarray, lens_terms: int = 14) -> RigCamera:
        """The fitted camera in the rig file's form."""
        cam = self.geometry(x, lens_terms)
        st = cam.stage
        i = _INDEX["pan_scale"]
        sp, stl, pc, ps, tc, ts = (float(v) for v in x[i:i + 6])
        # the file's angle is the fit's plus c1: turn the geometry back by c1 (tilt first, then pan)
        R_t, t_t = rotation_about_line(st.tilt_axis.direction, st.tilt_axis.point, -tc)
        R_home, t_home = R_t @ st.R_world_cam_home, R_t @ st.t_world_cam_home + t_t
        R_p, t_p = rotation_about_line(st.pan_axis.direction, st.pan_axis.point, -pc)
        tilt_axis = Axis(R_p @ st.tilt_axis.direction, R_p @ st.tilt_axis.point + t_p)
        stage = PanTilt(st.pan_axis, tilt_axis, R_p @ R_home, R_p @ t_home + t_p)
        harmonics = {"pan": ((1, pc, ps),) if (pc or ps) else (), "tilt": ((1, tc, ts),) if (tc or ts) else ()}
        offset = int(self.ref.joint_time_offset_ns) + int(round(float(x[_INDEX["time_offset_ms"]]) * 1e6))
        return cam.replace(stage=stage, joint_scale=(sp - ps, stl - ts), joint_harmonics=harmonics,
                           joint_time_offset_ns=offset)

    def stage_table(self, x: np.ndarray) -> np.ndarray:
        """The geometry as the kernel's row: pan axis (direction, point), tilt axis
        (direction, point), R_world_cam_home (row-major) and t_world_cam_home, shape (24,)."""
        st = self.ref.stage
        i = _INDEX["pan_dir_a"]
        R_home = st.R_world_cam_home @ _rotvec_matrix(x[18:21])
        pan_dir = st.pan_axis.direction + x[i:i + 2] @ self.pan_basis
        tilt_dir = st.tilt_axis.direction + x[i + 4:i + 6] @ self.tilt_basis
        return np.concatenate([
            pan_dir / np.linalg.norm(pan_dir), st.pan_axis.point + x[i + 2:i + 4] @ self.pan_basis,
            tilt_dir / np.linalg.norm(tilt_dir), st.tilt_axis.point + x[i + 6:i + 8] @ self.tilt_basis,
            R_home.ravel(), st.t_world_cam_home + x[21:24]])

    def normalised(self, x: np.ndarray, readings: _Readings, points_world: np.ndarray) -> np.ndarray:
        """The observed points' ideal normalised image coordinates, shape (m, 2) (NaN behind the camera)."""
        pan, tilt = readings.angles(x)
        out = np.empty((len(points_world), 2))
        _normalised_kernel(self.stage_table(x), np.ascontiguousarray(pan, float), np.ascontiguousarray(tilt, float),
                           points_world, out)
        return out

    @staticmethod
    def lens_residuals(x: np.ndarray, xy_ideal: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
        """Reprojection residuals (2m,) of points given by their ideal normalised coordinates."""
        out = np.empty(2 * len(uv_px))
        _lens_kernel(np.ascontiguousarray(x[:18]), xy_ideal, uv_px, out)
        return out

    def residuals(self, x: np.ndarray, readings: _Readings, points_world: np.ndarray,
                  uv_px: np.ndarray) -> np.ndarray:
        """Reprojection residuals (2m,), u and v of each observation in turn."""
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


@dataclass(frozen=True)
class _Options:
    """What a fit may free: the lens model, k3, gains, harmonics, the time offset."""

    lens_terms: int = 5
    fit_k3: bool = True
    fit_scale: bool = True
    harmonics: bool = False
    offset: bool = False


def _free_mask(free: str | Sequence[str], options: _Options) -> np.ndarray:
    mask = np.zeros(len(PARAMETER_NAMES), bool)
    if free == "all":
        mask[:4] = True
        mask[4:4 + options.lens_terms] = True
        mask[_INDEX["k3"]] = options.fit_k3
        mask[_HOME] = True
        mask[_INDEX["pan_dir_a"]:_INDEX["tilt_point_b"] + 1] = True
        mask[_INDEX["pan_scale"]] = mask[_INDEX["tilt_scale"]] = options.fit_scale
        for name in _HARMONICS:
            mask[_INDEX[name]] = options.harmonics
        mask[_INDEX["time_offset_ms"]] = options.offset
        for name in _BACKLASH:
            mask[_INDEX[name]] = options.offset
    else:
        mask[[_INDEX[n] for n in free if n != "time_offset_ms" or options.offset]] = True
    return mask


# a Gaussian prior on the encoders' harmonics (radians): real eccentricities and gear errors
# are hundredths of a degree at most; the prior keeps a range that hardly determines them
# (a tilt stage's quarter turn) from trading them against the gains
HARMONIC_PRIOR_RAD = 1e-3
# and one on the backlashes (half the play, radians): a few thousandths of a degree in real
# stages; without it a joint that always came from the same side trades its backlash against
# the home pose, and a sweep of few speeds against the time offset
BACKLASH_PRIOR_RAD = 1e-4
_PRIOR = np.array([_INDEX[n] for n in _HARMONICS + _BACKLASH])
_PRIOR_SIGMA = np.array([HARMONIC_PRIOR_RAD] * len(_HARMONICS) + [BACKLASH_PRIOR_RAD] * len(_BACKLASH))

# finite-difference steps (times max(1, |x|))
_STEP = np.array([1e-4] * 4 + [1e-7] * 14 + [1e-8] * 3 + [1e-7] * 3 + [1e-8] * 2 + [1e-7] * 2
                 + [1e-8] * 2 + [1e-7] * 2 + [1e-8] * 2 + [1e-8] * 4 + [1e-3] + [1e-8] * 2)


@dataclass
class _Solution:
    fun: np.ndarray      # (2m + 4,) residuals at the solution (the observations', then the prior's)
    jac: np.ndarray      # (2m + 4, n_free) Jacobian at the solution
    iterations: int

    @property
    def residuals_px(self) -> np.ndarray:
        """The observations' residuals, shape (m, 2)."""
        return self.fun[:len(self.fun) - len(_PRIOR)].reshape(-1, 2)


def _observation_jacobian(model: _Model, x: np.ndarray, free: np.ndarray, readings: _Readings,
                          points_world: np.ndarray, uv_px: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The reprojection residuals' Jacobian (2m, len(free)) at ``x`` by forward differences
    (``r`` the residuals at ``x``); the intrinsics (the first 18 parameters) act after the
    points are in the camera frame, so their columns reuse the ideal normalised points."""
    xy_ideal = model.normalised(x, readings, points_world)
    J = np.empty((len(r), len(free)))
    for k, j in enumerate(free):
        h = _STEP[j] * max(1.0, abs(x[j]))
        probe = x.copy()
        probe[j] += h
        if j < 18:
            J[:, k] = (model.lens_residuals(probe, xy_ideal, uv_px) - r) / h
        else:
            J[:, k] = (model.residuals(probe, readings, points_world, uv_px) - r) / h
    return J


def _solve(model: _Model, x: np.ndarray, mask: np.ndarray, m: Matches, readings: _Readings,
           points_world: np.ndarray, huber_px: Optional[float], max_iterations: int = 40
           ) -> tuple[np.ndarray, _Solution]:
    """Levenberg-Marquardt on the free parameters, Huber loss per observation by IRLS.

    The problem is small (a few dozen parameters), so the normal equations are
    solved directly; the Jacobian is taken by forward differences.
    """
    pts = np.ascontiguousarray(points_world[m.point], dtype=float)
    uv_obs = np.ascontiguousarray(m.uv_px, dtype=float)
    free = np.flatnonzero(mask)

    def residuals(full):
        return np.concatenate([model.residuals(full, readings, pts, uv_obs), full[_PRIOR] / _PRIOR_SIGMA])

    def weights(r):
        if huber_px is None:
            return np.ones(len(r))
        norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
        w = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-300))
        return np.repeat(w, 2)

    def cost(r):
        if huber_px is None:
            return 0.5 * float(r @ r)
        norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
        return float(np.sum(np.where(norm <= huber_px, 0.5 * norm ** 2, huber_px * (norm - 0.5 * huber_px))))

    prior_rows = np.zeros((len(_PRIOR), len(free)))
    for row, (j, sigma) in enumerate(zip(_PRIOR, _PRIOR_SIGMA)):
        prior_rows[row, free == j] = 1.0 / sigma

    def jacobian(full, r):
        return np.vstack([_observation_jacobian(model, full, free, readings, pts, uv_obs, r[:-len(_PRIOR)]),
                          prior_rows])

    r = residuals(x)
    current = cost(r)
    lam = 1e-3
    J = jacobian(x, r)
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        w = weights(r)
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        accepted = False
        for _ in range(12):
            damped = A + lam * np.diag(np.maximum(np.diag(A), 1e-12))
            try:
                step = np.linalg.solve(damped, -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = x.copy()
            trial[free] += step
            r_trial = residuals(trial)
            c_trial = cost(r_trial)
            if c_trial < current:
                accepted = True
                gain = current - c_trial
                x, r, current = trial, r_trial, c_trial
                lam = max(lam / 5, 1e-9)
                break
            lam *= 8
        if not accepted or gain < 1e-12 * max(current, 1e-12):
            break
        J = jacobian(x, r)
    return x, _Solution(r, jacobian(x, r) if huber_px is None else J, iteration)




# -- fitting one camera ------------------------------------------------------------

@dataclass
class CameraFit:
    """A fitted camera and its report."""

    camera: RigCamera
    n_frames: int
    n_observations: int
    n_rejected: int                 # outliers
    rms_px: float
    rms_mm: float
    std: dict
    warnings: list
    residuals_px: np.ndarray        # (n, 2) of the observations used
    pan_rad: np.ndarray             # (n,) readings
    tilt_rad: np.ndarray            # (n,)
    method: str = "ours"
    n_moving: int = 0               # left out: taken while the stage turned (too fast, or offset unknown)
    model: dict = field(default_factory=dict)     # the model chosen and why

    def report(self) -> dict:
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


# the standard deviations above which a parameter counts as not determined by the data
# (fx, fy, cx, cy and the home rotation trade against each other and against a rich lens's
# terms; what they do together is the projection, whose own standard deviation is limited)
_STD_LIMITS = {
    "home_position_mm": (5.0, "mm"),
    "pan_axis_direction_deg": (0.1, "deg"), "pan_axis_point_mm": (5.0, "mm"),
    "tilt_axis_direction_deg": (0.1, "deg"), "tilt_axis_point_mm": (5.0, "mm"),
    "pan_scale": (1e-3, ""), "tilt_scale": (1e-3, ""), "time_offset_ms": (0.5, "ms"),
    "projection_std_px": (0.05, "px"),      # its 99th percentile
}


def _covariance(result: _Solution, n_obs: int) -> np.ndarray:
    """sigma^2 (J^T J)^-1 over the free parameters at the solution (pseudo-inverse)."""
    J = result.jac
    dof = max(2 * n_obs - J.shape[1], 1)
    sigma2 = float(np.sum(result.residuals_px ** 2)) / dof
    # scale the columns so that the singular values compare parameters of any unit
    norms = np.linalg.norm(J, axis=0)
    norms[norms == 0] = 1.0
    _, s, vt = np.linalg.svd(J / norms, full_matrices=False)
    s_inv = np.where(s > s[0] * 1e-10, 1.0 / np.maximum(s, 1e-300), 1e10)
    cov = (vt.T * s_inv ** 2) @ vt * sigma2
    return cov / norms[:, None] / norms[None, :]


class _FixedReadings(_Readings):
    """Readings that do not depend on the time offset (sample points of the model)."""

    def __init__(self, pan: np.ndarray, tilt: np.ndarray):
        self.pan, self.tilt = pan, tilt
        self.series, self.t_ns, self.exact_at_zero = None, None, True
        self.speed = np.zeros(len(pan))
        self.side = np.zeros((2, len(pan)))


def _projection_std_px(model: _Model, x: np.ndarray, mask: np.ndarray, cov: np.ndarray, readings: _Readings,
                       lens_terms: int, n: int = 600, seed: int = 0) -> np.ndarray:
    """The standard deviation (px) of the fitted projection, from the parameters'
    covariance: the model's own error bar, at points spread over the whole image,
    depths 2-8 m and the range of joint readings the session visited."""
    rng = np.random.default_rng(seed)
    cam = model.camera(x, lens_terms)
    pan = rng.uniform(readings.pan.min(), readings.pan.max(), n)
    tilt = rng.uniform(readings.tilt.min(), readings.tilt.max(), n)
    uv = np.stack([rng.uniform(-0.5, cam.width - 0.5, n), rng.uniform(-0.5, cam.height - 0.5, n)], axis=1)
    angles = _joint_model(x, pan, tilt)
    origin, rays = model.geometry(x, lens_terms).rays_world(uv[:, None, :], *angles)
    depth = rng.uniform(2.0, 8.0, n)
    R, _ = model.geometry(x, lens_terms).world_from_cam(*angles)
    along = depth / np.einsum("ni,ni->n", rays[:, 0, :], R[:, :, 2])
    pts = np.ascontiguousarray(origin + rays[:, 0, :] * along[:, None])
    fixed = _FixedReadings(pan, tilt)
    J = _observation_jacobian(model, x, np.flatnonzero(mask), fixed, pts, uv, model.residuals(x, fixed, pts, uv))
    var = np.einsum("ij,jk,ik->i", J, cov, J).reshape(-1, 2).sum(axis=1)
    return np.sqrt(np.maximum(var, 0.0))


def _standard_deviations(cov: np.ndarray, mask: np.ndarray) -> dict:
    """Per parameter (in readable units) from the covariance of the free parameters."""
    full = np.zeros((len(PARAMETER_NAMES), len(PARAMETER_NAMES)))
    idx = np.flatnonzero(mask)
    full[np.ix_(idx, idx)] = cov
    var = np.diag(full)

    def group(names, scale):
        return float(np.sqrt(sum(var[_INDEX[n]] for n in names)) * scale)

    std = {n: float(np.sqrt(var[_INDEX[n]])) for n in ("fx", "fy", "cx", "cy") + _LENS_NAMES
           if mask[_INDEX[n]]}
    std["home_rotation_deg"] = group(("home_rx", "home_ry", "home_rz"), 180 / math.pi)
    std["home_position_mm"] = group(("home_x", "home_y", "home_z"), 1000.0)
    for axis in ("pan", "tilt"):
        std[f"{axis}_axis_direction_deg"] = group((f"{axis}_dir_a", f"{axis}_dir_b"), 180 / math.pi)
        std[f"{axis}_axis_point_mm"] = group((f"{axis}_point_a", f"{axis}_point_b"), 1000.0)
    for n in ("pan_scale", "tilt_scale", "time_offset_ms") + _HARMONICS:
        if mask[_INDEX[n]]:
            std[n] = float(np.sqrt(var[_INDEX[n]]))
    for n in _BACKLASH:
        if mask[_INDEX[n]]:
            std[f"{n}_deg"] = float(np.sqrt(var[_INDEX[n]]) * 180 / math.pi)
    return std


def _warnings(cam_id: str, std: dict, m: Matches, readings: _Readings) -> list[str]:
    notes = []
    for name, value in std.items():
        if name not in _STD_LIMITS:
            continue        # lens coefficients and harmonics: their projection's std speaks for them
        limit, unit = _STD_LIMITS[name]
        if name == "projection_std_px" and (not np.isfinite(value) or value > limit):
            notes.append(f"{cam_id}: the fitted projection is uncertain by {value:.3g} px (99th percentile over "
                         f"the image and the joint range visited; limit {limit:g} px): the session does not "
                         f"determine the lens and the pose well enough (more frames or control points in view)")
        elif not np.isfinite(value) or value > limit:
            notes.append(f"{cam_id}: {name} is not determined by the data (std {value:.3g}{' ' + unit if unit else ''}"
                         f", limit {limit:g})")
    for axis, angles, wanted in (("pan", readings.pan, 30.0), ("tilt", readings.tilt, 20.0)):
        span = math.degrees(float(np.ptp(angles))) if len(angles) else 0.0
        if span < wanted:
            notes.append(f"{cam_id}: the observations cover only {span:.1f} deg of {axis}; "
                         f"the {axis} axis needs a wider sweep (>= {wanted:g} deg)")
    return notes


def _bic(result: _Solution, n_free: int) -> float:
    """The Bayesian information criterion of a least-squares solution (Gaussian errors)."""
    n = len(result.fun)
    rss = max(float(result.fun @ result.fun), 1e-300)
    return n * math.log(rss / n) + n_free * math.log(n)


def fit_camera(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints, *, fit_k3: bool = True,
               fit_scale: bool = True, lens_terms: Optional[int] = None, harmonics: Optional[bool] = None,
               search_px: float = 80.0) -> CameraFit:
    """Find the correspondences and fit one camera (see the module docstring).

    Parameters
    ----------
    lens_terms : {5, 8, 12, 14}, optional
        The lens model; by default the one the session supports best (least BIC).
    harmonics : bool, optional
        Whether to fit the encoders' once-a-revolution errors; by default when
        the session supports them (BIC) and the gains are fitted.

    Raises
    ------
    CalibrationError
        If too few control points are matched to fit the camera.
    """
    if lens_terms is not None and lens_terms not in LENS_TERMS:
        raise ValueError(f"Expected lens_terms in {LENS_TERMS}, got {lens_terms!r}.")
    with one_blas_thread():
        return _fit_camera(nominal, frames, points, fit_k3, fit_scale, lens_terms, harmonics, search_px)


def _fit_camera(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints, fit_k3: bool, fit_scale: bool,
                lens_terms: Optional[int], harmonics: Optional[bool], search_px: float) -> CameraFit:
    points_world = points.points_world
    cam = nominal
    predicted = _predict(cam, frames, points_world)
    offset, support = _vote_offset(predicted, frames, search_px)
    if support == 0:
        raise CalibrationError(f"{nominal.id}: only 0 control point observations matched in {len(frames)} frames "
                               f"(need at least {MIN_OBSERVATIONS}): no control point is in view in any of them")
    # the voted offset as a rotation of the home pose (the error is fixed to the camera)
    f = cam.intrinsics.fx
    target = np.array([offset[0] / f, offset[1] / f, 1.0])
    axis = np.cross([0.0, 0.0, 1.0], target)
    if np.linalg.norm(axis) > 1e-12:
        # a point predicted on the optical axis is seen along `target`: the camera turned the other way
        turn = rotation_matrix(axis, -math.atan(np.linalg.norm(target[:2])))
        st = cam.stage
        cam = cam.replace(stage=PanTilt(st.pan_axis, st.tilt_axis, st.R_world_cam_home @ turn,
                                        st.t_world_cam_home))
    log.debug("%s: voted offset (%.1f, %.1f) px from %d votes", nominal.id, offset[0], offset[1], support)

    model = _Model(cam)
    x = model.x0.copy()
    ref_offset = int(cam.joint_time_offset_ns)
    # the encoders' time offset: fitted when the stages turned during enough exposures; otherwise
    # the frames taken while a stage turned are left out (their angles depend on the offset)
    fit_offset = frames.joints is not None and frames.stamps_ns is not None \
        and float(np.mean(frames.speeds_rad_s() > MOVING_RAD_S)) >= 0.2
    options = _Options(lens_terms=lens_terms or 5, fit_k3=fit_k3, fit_scale=fit_scale,
                       harmonics=bool(harmonics), offset=fit_offset)
    matches = None
    result = None
    mask = None
    for gate, free, huber in _STAGES:
        for _ in range(3):
            predicted = _predict(model.camera(x), frames, points_world)
            new = _match(predicted, frames, gate)
            if len(new) < MIN_OBSERVATIONS:
                raise CalibrationError(
                    f"{nominal.id}: only {len(new)} control point observations matched in {len(frames)} frames "
                    f"(need at least {MIN_OBSERVATIONS})")
            same = matches is not None and len(new) == len(matches) and np.array_equal(new.frame, matches.frame) \
                and np.array_equal(new.point, matches.point)
            matches = new
            mask = _free_mask(free, options)
            x, result = _solve(model, x, mask, matches, _Readings(frames, matches, ref_offset), points_world,
                               huber, max_iterations=15)
            if same:
                break

    readings = _Readings(frames, matches, ref_offset)
    keep_moving = readings.speed <= (FAST_RAD_S if fit_offset else MOVING_RAD_S)

    # final: reject outliers, then maximum likelihood (plain least squares) on the rest
    residual = np.linalg.norm(result.residuals_px, axis=1)
    sigma = 1.4826 * np.median(residual[keep_moving] if keep_moving.any() else residual) \
        / math.sqrt(2 * math.log(2)) + 1e-9   # Rayleigh median -> sigma
    keep = (residual < max(5.0 * sigma * math.sqrt(2), 0.05)) & keep_moving
    used = matches.subset(keep)
    if len(used) < MIN_OBSERVATIONS:
        raise CalibrationError(f"{nominal.id}: only {len(used)} control point observations left after "
                               f"rejecting outliers (need at least {MIN_OBSERVATIONS})")
    used_readings = _Readings(frames, used, ref_offset)
    mask = _free_mask("all", options)
    x, result = _solve(model, x, mask, used, used_readings, points_world, None)

    # the model: the richest the session determines, by the information criterion: the lens
    # models in turn while each improves it, then the encoders' harmonics
    best = (_bic(result, int(mask.sum())), options, x, result, mask)
    tried = {(options.lens_terms, options.harmonics): best[0]}

    def attempt(trial: _Options) -> bool:
        nonlocal best
        trial_mask = _free_mask("all", trial)
        start = best[2].copy()
        start[4 + trial.lens_terms:18] = 0.0          # the terms of a poorer lens model
        if not trial.harmonics:
            start[[_INDEX[n] for n in _HARMONICS]] = 0.0
        x_t, res_t = _solve(model, start, trial_mask, used, used_readings, points_world, None, max_iterations=20)
        bic = _bic(res_t, int(trial_mask.sum()))
        tried[(trial.lens_terms, trial.harmonics)] = bic
        if bic < best[0]:
            best = (bic, trial, x_t, res_t, trial_mask)
            return True
        return False

    if lens_terms is None:
        for terms in LENS_TERMS[1:]:
            attempt(dataclasses.replace(best[1], lens_terms=terms))
    if harmonics is None and fit_scale:
        attempt(dataclasses.replace(best[1], harmonics=True))
    _, options, x, result, mask = best
    model_report = {
        "lens_terms": options.lens_terms,
        "joint_harmonics": options.harmonics,
        "joint_scale": options.fit_scale,
        "time_offset": "fitted" if fit_offset else "kept (the stages held still during the exposures)",
        **({"backlash_deg": [round(math.degrees(float(x[_INDEX[n]])), 5) for n in _BACKLASH]} if fit_offset else {}),
        "criterion": "BIC (lower is better), relative to the model chosen",
        "delta_bic": {f"{t} terms{' + harmonics' if h else ''}": round(b - best[0], 1)
                      for (t, h), b in sorted(tried.items())},
    }
    if options.lens_terms > 5 or options.harmonics:
        log.info("%s: chose a %d-term lens%s (BIC)", nominal.id, options.lens_terms,
                 " and encoder harmonics" if options.harmonics else "")

    fitted = model.camera(x, options.lens_terms)
    r = result.residuals_px
    rms_px, rms_mm = _rms(model, x, used, used_readings, points_world, r)
    cov = _covariance(result, len(used))
    std = _standard_deviations(cov, mask)
    projection_std = _projection_std_px(model, x, mask, cov, used_readings, options.lens_terms)
    std["projection_std_px"] = float(np.percentile(projection_std, 99))
    return CameraFit(
        camera=fitted,
        n_frames=len(frames),
        n_observations=len(used),
        n_rejected=int(np.count_nonzero(~keep & keep_moving)),
        n_moving=int(np.count_nonzero(~keep_moving)),
        rms_px=rms_px,
        rms_mm=rms_mm,
        std=std,
        warnings=_warnings(nominal.id, std, used, used_readings),
        residuals_px=r,
        pan_rad=used.pan_rad,
        tilt_rad=used.tilt_rad,
        model=model_report,
    )


def _rms(model: _Model, x: np.ndarray, m: Matches, readings: _Readings, points_world: np.ndarray,
         r: np.ndarray) -> tuple[float, float]:
    """RMS of residuals ``r`` (m, 2) in px, and in mm at each marker's depth."""
    camera = model.geometry(x)
    pan, tilt = readings.angles(x)
    R, t = camera.stage.cam_from_world(pan, tilt)
    depth = np.einsum("nij,nj->ni", R, points_world[m.point])[:, 2] + t[:, 2]
    mm = np.linalg.norm(r, axis=1) * depth / camera.intrinsics.fx * 1000.0
    return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))), float(np.sqrt(np.mean(mm ** 2)))


def find_correspondences(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints) -> Matches:
    """The matched observations of one camera, as the fit ends with them."""
    fit = fit_camera(nominal, frames, points)
    predicted = _predict(fit.camera, frames, points.points_world)
    return _match(predicted, frames, 1.5)


def _fit_paper(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints) -> CameraFit:
    """The paper's method on the correspondences our method finds (raw readings: the
    paper's model has no joint gains)."""
    from .paper_method import fit_paper

    m = find_correspondences(nominal, frames, points)
    pts = points.points_world[m.point]
    camera, info = fit_paper(nominal, m.pan_rad, m.tilt_rad, pts, m.uv_px)
    uv = camera.project(pts[:, None, :], m.pan_rad, m.tilt_rad)[:, 0, :]
    r = uv - m.uv_px
    pan, tilt = camera.joint_angles(m.pan_rad, m.tilt_rad)
    R, t = camera.stage.cam_from_world(pan, tilt)
    depth = np.einsum("nij,nj->ni", R, pts)[:, 2] + t[:, 2]
    mm = np.linalg.norm(r, axis=1) * depth / camera.intrinsics.fx * 1000.0
    rms_px, rms_mm = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))), float(np.sqrt(np.mean(mm ** 2)))
    return CameraFit(camera, len(frames), len(m), 0, rms_px, rms_mm, {}, [], r, m.pan_rad, m.tilt_rad,
                     method="paper")


def _fit_one(args) -> CameraFit:
    method, nominal, frames, points, options = args
    if method == "paper":
        with one_blas_thread():
            return _fit_paper(nominal, frames, points)
    return fit_camera(nominal, frames, points, **options)


# -- a whole session -----------------------------------------------------------------

@dataclass
class CalibrationResult:
    rig: Rig
    fits: dict[str, CameraFit]

    def table(self) -> str:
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
        for fit in self.fits.values():
            lines.extend(f"warning: {w}" for w in fit.warnings)
        return "\n".join(lines)


def calibrate_recording(path, rig_path=None, points_path=None, **options) -> CalibrationResult:
    """:func:`calibrate` a recording; the nominal rig and the control points default to
    its ``rig.json`` and ``control_points.csv`` attachments."""
    from .controlpoints import load_control_points, parse_control_points
    from .rig import load_rig

    recording = Recording(path)
    if rig_path is not None:
        nominal = load_rig(rig_path)
    elif "rig.json" in recording.attachments:
        nominal = Rig.from_json(recording.attachments["rig.json"], f"{recording.path} (attachment rig.json)")
    else:
        raise CalibrationError(f"{recording.path}: has no rig.json attachment; give the nominal rig with --rig")
    if points_path is not None:
        points = load_control_points(points_path)
    elif "control_points.csv" in recording.attachments:
        points = parse_control_points(recording.attachments["control_points.csv"],
                                      f"{recording.path} (attachment control_points.csv)")
    else:
        raise CalibrationError(f"{recording.path}: has no control_points.csv attachment; give the control "
                               f"points with --points")
    return calibrate(recording, nominal, points, **options)


def calibrate(recording: Recording, nominal: Rig, points: ControlPoints, *, method: str = "ours",
              fit_k3: bool = True, fit_scale: bool = True, lens_terms: Optional[int] = None,
              harmonics: Optional[bool] = None, static_reflections: bool = True, workers: int = 2,
              progress: ProgressFn = None) -> CalibrationResult:
    """Calibrate every camera of ``nominal`` from a calibration session.

    Parameters
    ----------
    recording : Recording
    nominal : Rig
        The rig as designed; the starting point.
    points : ControlPoints
        The surveyed control points.
    method : {"ours", "paper"}
        Our maximum-likelihood fit, or the paper's algebraic method (a baseline).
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

    Returns
    -------
    CalibrationResult
        The fitted rig (with each camera's report under the ``calibration`` key)
        and the fits.
    """
    if method not in ("ours", "paper"):
        raise ValueError(f"Expected method 'ours' or 'paper', got {method!r}.")
    nominal.check_recorded(recording.cameras, str(recording.path))
    blobs = collect_blobs(recording, nominal, progress=progress, workers=workers)
    if recording.truncation is not None:
        log.warning("%s: %s; calibrating from the complete part", recording.path, recording.truncation)
    options = {"fit_k3": fit_k3, "fit_scale": fit_scale, "lens_terms": lens_terms, "harmonics": harmonics}
    jobs = [(method, cam, blobs[cam.id], points, options) for cam in nominal]
    try:
        if workers > 1 and len(jobs) > 1:
            with process_pool(min(workers, len(jobs))) as pool:
                fits = list(pool.map(_fit_one, jobs))
        else:
            fits = [_fit_one(job) for job in jobs]
    except CalibrationError as exc:
        message = str(exc) if str(exc).startswith(f"{recording.path}:") else f"{recording.path}: {exc}"
        kind = recording.metadata.get("session", {}).get("kind")
        if kind and kind != "calibration":
            message += (f" (the recording is a {kind} session; calibrate needs a calibration "
                        f"session whose control points stay still in view)")
        raise CalibrationError(message) from None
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
        from .reflections import blobs_off_control_points, find_static_reflections, reflections_to_json

        unmatched = blobs_off_control_points(rig, blobs, points.points_world)
        found = find_static_reflections(rig, blobs, unmatched, control_points_world=points.points_world)
        extra["static_reflections"] = reflections_to_json(found)
        rig = Rig(tuple(cameras), extra)
    return CalibrationResult(rig, {fit.camera.id: fit for fit in fits})


# -- comparing a fitted rig with the truth ---------------------------------------------

def model_error_px(truth: RigCamera, fitted: RigCamera, n: int = 20000, depth_m=(2.0, 8.0),
                   pan_range=(-math.pi / 2, math.pi / 2), tilt_range=(-math.pi / 4, math.pi / 4),
                   seed: int = 0) -> np.ndarray:
    """Pixel distance between the true and the fitted projection of points spread
    over both joints' ranges, the whole image and depths ``depth_m``.

    Joint readings are drawn uniformly; each camera applies its own joint model
    (gains and harmonics).

    Returns
    -------
    ndarray, shape (n,)
    """
    rng = np.random.default_rng(seed)
    pan = rng.uniform(*pan_range, n)
    tilt = rng.uniform(*tilt_range, n)
    uv = np.stack([rng.uniform(-0.5, truth.width - 0.5, n), rng.uniform(-0.5, truth.height - 0.5, n)], axis=1)
    depth = rng.uniform(*depth_m, n)
    pan_true, tilt_true = truth.joint_angles(pan, tilt)
    origin, rays = truth.rays_world(uv[:, None, :], pan_true, tilt_true)
    R, _ = truth.world_from_cam(pan_true, tilt_true)
    z_world = R[:, :, 2]                         # the optical axis
    along = depth / np.einsum("ni,ni->n", rays[:, 0, :], z_world)
    points = origin + rays[:, 0, :] * along[:, None]
    uv_fit = fitted.project(points[:, None, :], *fitted.joint_angles(pan, tilt))[:, 0, :]
    return np.linalg.norm(uv_fit - uv, axis=1)
