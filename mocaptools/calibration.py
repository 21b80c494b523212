"""Calibrate pan-tilt cameras from a calibration session.

Every camera's intrinsics (fx, fy, cx, cy, k1, k2, p1, p2, k3), home pose and
both stage axes (direction and position) come from one session in which the
stages sweep their range while surveyed control points stay still. Nobody
labels which blob is which control point; the method finds out.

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
   nearest prediction is clearly farther (no ambiguous pairs). Spurious blobs and
   points out of view simply stay unmatched.
3. *Fit and tighten.* A robust fit of a growing set of parameters (orientation
   and focal length; then position and radial distortion; then everything)
   improves the predictions, and the gate shrinks (24, 8, 3, 1.5 px) until the
   matches settle.

The fit
-------
Maximum likelihood on the reprojection error of all of a camera's observations
at all stage poses at once, over fx, fy, cx, cy, k1, k2, p1, p2, k3, the home
pose (rotation, position) and both axes, optionally the two joint gains. The
gauge freedoms are removed by the parametrisation: an axis direction moves by
two angles in the plane perpendicular to it (its length is not a parameter),
its point by two offsets perpendicular to it (a point may slide along its axis).
The coarse stages use a Huber loss; the final stage rejects residuals beyond
five robust standard deviations and solves plain least squares (the maximum
likelihood estimate for Gaussian image noise). The cameras are independent given
the surveyed points, so the Jacobian is block-diagonal by camera: each camera is
its own small problem and cameras are fitted in parallel processes.

Report
------
Per camera: RMS reprojection error (px, and mm at the markers' depth),
observations used and rejected, each parameter's standard deviation from the
covariance ``sigma^2 (J^T J)^-1``, and warnings naming parameters the data do not
determine.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import Intrinsics
from .controlpoints import ControlPoints
from .detection import detect
from .errors import CalibrationError
from .pantilt import Axis, PanTilt, rotation_matrix
from .parallel import process_pool
from .recording import Recording
from .rig import Rig, RigCamera

log = logging.getLogger(__name__)

__all__ = [
    "FrameBlobs", "Matches", "CameraFit", "CalibrationResult", "collect_blobs", "find_correspondences",
    "fit_camera", "calibrate", "model_error_px", "PARAMETER_NAMES",
]

PARAMETER_NAMES = (
    "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3",
    "home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z",
    "pan_dir_a", "pan_dir_b", "pan_point_a", "pan_point_b",
    "tilt_dir_a", "tilt_dir_b", "tilt_point_a", "tilt_point_b",
    "pan_scale", "tilt_scale",
)
_INDEX = {name: i for i, name in enumerate(PARAMETER_NAMES)}
_STAGES = (
    # (gate px, free parameters, Huber scale px)
    (24.0, ("fx", "home_rx", "home_ry", "home_rz"), 6.0),
    (8.0, ("fx", "fy", "home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z", "k1"), 2.0),
    (3.0, "all", 0.7),
    (1.5, "all", 0.3),
)
MIN_OBSERVATIONS = 30
ProgressFn = Optional[Callable[[int, int], None]]


# -- observations ------------------------------------------------------------------

@dataclass
class FrameBlobs:
    """One camera's blobs in every frame of the session."""

    camera: str
    pan_rad: np.ndarray                   # (n_frames,) joint readings (unscaled)
    tilt_rad: np.ndarray                  # (n_frames,)
    uv_px: list = field(default_factory=list)    # n_frames arrays of shape (k, 2)

    def __len__(self) -> int:
        return len(self.pan_rad)


@dataclass(frozen=True)
class _RawJoints:
    """A camera seen through its raw joint readings (gains 1, same time offset)."""

    id: str
    image_topic: str
    pan_joint: str
    tilt_joint: str
    joint_time_offset_ns: int
    joint_scale: tuple = (1.0, 1.0)


def collect_blobs(recording: Recording, rig: Rig, progress: ProgressFn = None,
                  workers: int = 2) -> dict[str, FrameBlobs]:
    """Detect the blobs of every frame of every camera of ``rig`` in ``recording``.

    Detection runs in a thread pool (its compiled kernels release the GIL) with a bounded
    number of frames in flight.
    """
    cams = [_RawJoints(c.id, c.image_topic, c.pan_joint, c.tilt_joint, c.joint_time_offset_ns) for c in rig]
    pans: dict[str, list] = {c.id: [] for c in cams}
    tilts: dict[str, list] = {c.id: [] for c in cams}
    blobs: dict[str, list] = {c.id: [] for c in cams}
    total = None
    done = 0
    with concurrent.futures.ThreadPoolExecutor(max(1, workers)) as pool:
        pending: list = []

        def drain(limit: int) -> None:
            nonlocal done
            while len(pending) > limit:
                cam_id, pan, tilt, future = pending.pop(0)
                pans[cam_id].append(pan)
                tilts[cam_id].append(tilt)
                blobs[cam_id].append(future.result().uv_px)
                done += 1
                if progress is not None and done % 50 == 0:
                    progress(done, total or done)

        for step in recording.steps(cams):
            for cam_id, frame in step.frames.items():
                pending.append((cam_id, frame.pan_rad, frame.tilt_rad, pool.submit(detect, frame.image)))
            drain(8 * max(1, workers))
        drain(0)
    return {c.id: FrameBlobs(c.id, np.array(pans[c.id], float), np.array(tilts[c.id], float), blobs[c.id])
            for c in cams}


@dataclass(frozen=True)
class Matches:
    """Which blob is which control point: one row per observation."""

    frame: np.ndarray         # (m,) frame index
    point: np.ndarray         # (m,) control point index
    uv_px: np.ndarray         # (m, 2)
    pan_rad: np.ndarray       # (m,) readings
    tilt_rad: np.ndarray      # (m,)

    def __len__(self) -> int:
        return len(self.frame)


def _predict(cam: RigCamera, frames: FrameBlobs, points_world: np.ndarray) -> np.ndarray:
    """Projections of every control point in every frame, (n_frames, n_points, 2); NaN when unseen."""
    s_pan, s_tilt = cam.joint_scale
    uv, seen = cam.sees(points_world, frames.pan_rad * s_pan, frames.tilt_rad * s_tilt, margin_px=-4.0)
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
    rows_f, rows_p, rows_uv = [], [], []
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
            rows_uv.append(uv_obs[b])
    frame = np.array(rows_f, dtype=int)
    return Matches(frame, np.array(rows_p, dtype=int), np.array(rows_uv, float).reshape(-1, 2),
                   frames.pan_rad[frame], frames.tilt_rad[frame])


# -- the camera model as a parameter vector ----------------------------------------

def _perpendicular_basis(direction: np.ndarray) -> np.ndarray:
    helper = np.eye(3)[np.argmin(np.abs(direction))]
    e1 = np.cross(direction, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(direction, e1)])


class _Model:
    """Maps the parameter vector (PARAMETER_NAMES) to a camera around a reference camera."""

    def __init__(self, ref: RigCamera):
        self.ref = ref
        st = ref.stage
        self.pan_basis = _perpendicular_basis(st.pan_axis.direction)
        self.tilt_basis = _perpendicular_basis(st.tilt_axis.direction)
        intr = ref.intrinsics
        self.x0 = np.zeros(len(PARAMETER_NAMES))
        self.x0[:9] = [intr.fx, intr.fy, intr.cx, intr.cy, *intr.dist]
        self.x0[23:25] = ref.joint_scale

    def camera(self, x: np.ndarray) -> RigCamera:
        st = self.ref.stage
        R_home = st.R_world_cam_home @ Rotation.from_rotvec(x[9:12]).as_matrix()
        pan_dir = st.pan_axis.direction + x[15:17] @ self.pan_basis
        tilt_dir = st.tilt_axis.direction + x[19:21] @ self.tilt_basis
        stage = PanTilt(
            pan_axis=Axis(pan_dir, st.pan_axis.point + x[17:19] @ self.pan_basis),
            tilt_axis=Axis(tilt_dir, st.tilt_axis.point + x[21:23] @ self.tilt_basis),
            R_world_cam_home=R_home,
            t_world_cam_home=st.t_world_cam_home + x[12:15],
        )
        return self.ref.replace(intrinsics=Intrinsics(x[0], x[1], x[2], x[3], x[4:9]), stage=stage,
                                joint_scale=(float(x[23]), float(x[24])))

    def residuals(self, x: np.ndarray, pan: np.ndarray, tilt: np.ndarray, points_world: np.ndarray,
                  uv_px: np.ndarray) -> np.ndarray:
        cam = self.camera(x)
        uv = cam.project(points_world[:, None, :], pan * x[23], tilt * x[24])[:, 0, :]
        r = uv - uv_px
        r[~np.isfinite(r)] = 1e3      # a point that went behind the camera
        return r.ravel()


def _free_mask(free: str | Sequence[str], fit_k3: bool, fit_scale: bool) -> np.ndarray:
    mask = np.zeros(len(PARAMETER_NAMES), bool)
    if free == "all":
        mask[:23] = True
        mask[_INDEX["k3"]] = fit_k3
        mask[23:25] = fit_scale
    else:
        mask[[_INDEX[n] for n in free]] = True
    return mask


_STEP = np.array([1e-4] * 4 + [1e-7] * 5 + [1e-8] * 3 + [1e-7] * 3 + [1e-8] * 2 + [1e-7] * 2
                 + [1e-8] * 2 + [1e-7] * 2 + [1e-8] * 2)


@dataclass
class _Solution:
    fun: np.ndarray      # (2m,) residuals at the solution
    jac: np.ndarray      # (2m, n_free) Jacobian at the solution
    iterations: int


def _solve(model: _Model, x: np.ndarray, mask: np.ndarray, m: Matches, points_world: np.ndarray,
           huber_px: Optional[float], max_iterations: int = 40) -> tuple[np.ndarray, _Solution]:
    """Levenberg-Marquardt on the free parameters, Huber loss per observation by IRLS.

    The problem is small (two dozen parameters), so the normal equations are
    solved directly; the Jacobian is taken by forward differences.
    """
    pts = points_world[m.point]
    free = np.flatnonzero(mask)

    def residuals(full):
        return model.residuals(full, m.pan_rad, m.tilt_rad, pts, m.uv_px)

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

    def jacobian(full, r):
        J = np.empty((len(r), len(free)))
        for k, j in enumerate(free):
            h = _STEP[j] * max(1.0, abs(full[j]))
            probe = full.copy()
            probe[j] += h
            J[:, k] = (residuals(probe) - r) / h
        return J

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
    n_rejected: int
    rms_px: float
    rms_mm: float
    std: dict
    warnings: list
    residuals_px: np.ndarray        # (n, 2) of the observations used
    pan_rad: np.ndarray             # (n,)
    tilt_rad: np.ndarray            # (n,)
    method: str = "ours"

    def report(self) -> dict:
        return {
            "method": self.method,
            "rms_px": round(self.rms_px, 5),
            "rms_mm": round(self.rms_mm, 4),
            "observations": self.n_observations,
            "rejected": self.n_rejected,
            "frames": self.n_frames,
            "std": {k: float(f"{v:.4g}") for k, v in self.std.items()},
            "warnings": list(self.warnings),
        }


# the standard deviations above which a parameter counts as not determined by the data
_STD_LIMITS = {
    "fx": (1.0, "px"), "fy": (1.0, "px"), "cx": (1.0, "px"), "cy": (1.0, "px"),
    "k1": (0.01, ""), "k2": (0.05, ""), "p1": (5e-4, ""), "p2": (5e-4, ""), "k3": (0.1, ""),
    "home_rotation_deg": (0.05, "deg"), "home_position_mm": (5.0, "mm"),
    "pan_axis_direction_deg": (0.1, "deg"), "pan_axis_point_mm": (5.0, "mm"),
    "tilt_axis_direction_deg": (0.1, "deg"), "tilt_axis_point_mm": (5.0, "mm"),
    "pan_scale": (1e-3, ""), "tilt_scale": (1e-3, ""),
}


def _standard_deviations(result, mask: np.ndarray, n_obs: int) -> dict:
    """Per parameter (in readable units) from sigma^2 (J^T J)^-1 at the solution."""
    J = result.jac
    dof = max(2 * n_obs - J.shape[1], 1)
    sigma2 = float(np.sum(result.fun ** 2)) / dof
    _, s, vt = np.linalg.svd(J, full_matrices=False)
    s_inv = np.where(s > s[0] * 1e-12, 1.0 / np.maximum(s, 1e-300), 1e12)
    cov = (vt.T * s_inv ** 2) @ vt * sigma2
    full = np.zeros((len(PARAMETER_NAMES), len(PARAMETER_NAMES)))
    idx = np.flatnonzero(mask)
    full[np.ix_(idx, idx)] = cov
    var = np.diag(full)

    def group(names, scale):
        return float(np.sqrt(sum(var[_INDEX[n]] for n in names)) * scale)

    std = {n: float(np.sqrt(var[_INDEX[n]])) for n in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
           if mask[_INDEX[n]]}
    std["home_rotation_deg"] = group(("home_rx", "home_ry", "home_rz"), 180 / math.pi)
    std["home_position_mm"] = group(("home_x", "home_y", "home_z"), 1000.0)
    for axis in ("pan", "tilt"):
        std[f"{axis}_axis_direction_deg"] = group((f"{axis}_dir_a", f"{axis}_dir_b"), 180 / math.pi)
        std[f"{axis}_axis_point_mm"] = group((f"{axis}_point_a", f"{axis}_point_b"), 1000.0)
    for n in ("pan_scale", "tilt_scale"):
        if mask[_INDEX[n]]:
            std[n] = float(np.sqrt(var[_INDEX[n]]))
    return std


def _warnings(cam_id: str, std: dict, m: Matches) -> list[str]:
    notes = []
    for name, value in std.items():
        limit, unit = _STD_LIMITS[name]
        if not np.isfinite(value) or value > limit:
            notes.append(f"{cam_id}: {name} is not determined by the data (std {value:.3g}{' ' + unit if unit else ''}"
                         f", limit {limit:g})")
    for axis, angles, wanted in (("pan", m.pan_rad, 30.0), ("tilt", m.tilt_rad, 20.0)):
        span = math.degrees(float(np.ptp(angles))) if len(angles) else 0.0
        if span < wanted:
            notes.append(f"{cam_id}: the observations cover only {span:.1f} deg of {axis}; "
                         f"the {axis} axis needs a wider sweep (>= {wanted:g} deg)")
    return notes


def fit_camera(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints, *, fit_k3: bool = True,
               fit_scale: bool = False, search_px: float = 80.0) -> CameraFit:
    """Find the correspondences and fit one camera (see the module docstring).

    Raises
    ------
    CalibrationError
        If too few control points are matched to fit the camera.
    """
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
            mask = _free_mask(free, fit_k3, fit_scale)
            x, result = _solve(model, x, mask, matches, points_world, huber, max_iterations=15)
            if same:
                break

    # final: reject outliers, then maximum likelihood (plain least squares) on the rest
    residual = np.linalg.norm(result.fun.reshape(-1, 2), axis=1)
    sigma = 1.4826 * np.median(residual) / math.sqrt(2 * math.log(2)) + 1e-9   # Rayleigh median -> sigma
    keep = residual < max(5.0 * sigma * math.sqrt(2), 0.05)
    used = Matches(matches.frame[keep], matches.point[keep], matches.uv_px[keep], matches.pan_rad[keep],
                   matches.tilt_rad[keep])
    if len(used) < MIN_OBSERVATIONS:
        raise CalibrationError(f"{nominal.id}: only {len(used)} control point observations left after "
                               f"rejecting outliers (need at least {MIN_OBSERVATIONS})")
    x, result = _solve(model, x, mask, used, points_world, None)
    fitted = model.camera(x)
    r = result.fun.reshape(-1, 2)
    rms_px, rms_mm = _rms(fitted, used, points_world, r)
    std = _standard_deviations(result, mask, len(used))
    return CameraFit(
        camera=fitted,
        n_frames=len(frames),
        n_observations=len(used),
        n_rejected=int(np.count_nonzero(~keep)),
        rms_px=rms_px,
        rms_mm=rms_mm,
        std=std,
        warnings=_warnings(nominal.id, std, used),
        residuals_px=r,
        pan_rad=used.pan_rad,
        tilt_rad=used.tilt_rad,
    )


def _rms(camera: RigCamera, m: Matches, points_world: np.ndarray, r: np.ndarray) -> tuple[float, float]:
    """RMS of residuals ``r`` (m, 2) in px, and in mm at each marker's depth."""
    s_pan, s_tilt = camera.joint_scale
    R, t = camera.stage.cam_from_world(m.pan_rad * s_pan, m.tilt_rad * s_tilt)
    depth = np.einsum("nij,nj->ni", R, points_world[m.point])[:, 2] + t[:, 2]
    mm = np.linalg.norm(r, axis=1) * depth / camera.intrinsics.fx * 1000.0
    return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))), float(np.sqrt(np.mean(mm ** 2)))


def find_correspondences(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints) -> Matches:
    """The matched observations of one camera, as the fit ends with them."""
    fit = fit_camera(nominal, frames, points)
    predicted = _predict(fit.camera, frames, points.points_world)
    return _match(predicted, frames, 1.5)


def _fit_paper(nominal: RigCamera, frames: FrameBlobs, points: ControlPoints) -> CameraFit:
    """The paper's method on the correspondences our method finds."""
    from .paper_method import fit_paper

    m = find_correspondences(nominal, frames, points)
    pts = points.points_world[m.point]
    camera, info = fit_paper(nominal, m.pan_rad, m.tilt_rad, pts, m.uv_px)
    uv = camera.project(pts[:, None, :], m.pan_rad, m.tilt_rad)[:, 0, :]
    r = uv - m.uv_px
    rms_px, rms_mm = _rms(camera, m, points.points_world, r)
    return CameraFit(camera, len(frames), len(m), 0, rms_px, rms_mm, {}, [], r, m.pan_rad, m.tilt_rad,
                     method="paper")


def _fit_one(args) -> CameraFit:
    method, nominal, frames, points, options = args
    if method == "paper":
        return _fit_paper(nominal, frames, points)
    return fit_camera(nominal, frames, points, **options)


# -- a whole session -----------------------------------------------------------------

@dataclass
class CalibrationResult:
    rig: Rig
    fits: dict[str, CameraFit]

    def table(self) -> str:
        head = f"{'camera':<8} {'rms px':>8} {'rms mm':>8} {'obs':>6} {'rejected':>8} {'frames':>6}  " \
               f"{'std fx px':>9} {'std pan dir deg':>15} {'std tilt dir deg':>16}"
        lines = [head]
        for cam_id, fit in self.fits.items():
            std = fit.std
            lines.append(f"{cam_id:<8} {fit.rms_px:8.4f} {fit.rms_mm:8.3f} {fit.n_observations:6d} "
                         f"{fit.n_rejected:8d} {fit.n_frames:6d}  {std.get('fx', float('nan')):9.4f} "
                         f"{std.get('pan_axis_direction_deg', float('nan')):15.4f} "
                         f"{std.get('tilt_axis_direction_deg', float('nan')):16.4f}")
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
              fit_k3: bool = True, fit_scale: bool = False, workers: int = 2,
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
    options = {"fit_k3": fit_k3, "fit_scale": fit_scale}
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
    return CalibrationResult(Rig(tuple(cameras), extra), {fit.camera.id: fit for fit in fits})


# -- comparing a fitted rig with the truth ---------------------------------------------

def model_error_px(truth: RigCamera, fitted: RigCamera, n: int = 20000, depth_m=(2.0, 8.0),
                   pan_range=(-math.pi / 2, math.pi / 2), tilt_range=(-math.pi / 4, math.pi / 4),
                   seed: int = 0) -> np.ndarray:
    """Pixel distance between the true and the fitted projection of points spread
    over both joints' ranges, the whole image and depths ``depth_m``.

    Joint readings are drawn uniformly; each camera applies its own joint gains.

    Returns
    -------
    ndarray, shape (n,)
    """
    rng = np.random.default_rng(seed)
    pan = rng.uniform(*pan_range, n)
    tilt = rng.uniform(*tilt_range, n)
    uv = np.stack([rng.uniform(-0.5, truth.width - 0.5, n), rng.uniform(-0.5, truth.height - 0.5, n)], axis=1)
    depth = rng.uniform(*depth_m, n)
    ts, fs = truth.joint_scale, fitted.joint_scale
    origin, rays = truth.rays_world(uv[:, None, :], pan * ts[0], tilt * ts[1])
    R, _ = truth.world_from_cam(pan * ts[0], tilt * ts[1])
    z_world = R[:, :, 2]                         # the optical axis
    along = depth / np.einsum("ni,ni->n", rays[:, 0, :], z_world)
    points = origin + rays[:, 0, :] * along[:, None]
    uv_fit = fitted.project(points[:, None, :], pan * fs[0], tilt * fs[1])[:, 0, :]
    return np.linalg.norm(uv_fit - uv, axis=1)
