"""A simulated tracking motion-capture studio, with ground truth.

The studio follows the paper's prototype: six pan-tilt stages hung from a 3 m
ceiling around a 10 m x 8 m room, each carrying a 512 x 528 mono8 camera (up to
262 frames/s) with a pan range of 180 deg and a tilt range of 90 deg. At home
(both joints 0) every camera looks at the middle of the room.

The true rig differs from the nominal (designed) one by build tolerances: each
axis tilted by up to 1 deg and moved by about a centimetre, the home orientation
off by up to 3 deg and the home position by up to 3 cm, the focal length by up
to 3 %, the principal point by a few pixels, and a real lens distortion. The
true rig depends on the seed alone, so a calibration and a capture session
simulated with one seed come from the same studio.

Sessions:

- calibration: surveyed control points on the floor and on stands; every stage
  sweeps a grid over its whole range and holds at each pose.
- capture: a subject wearing 33 markers walks and turns over the whole studio;
  the stages track the subject through a controller (commands at 500 Hz) and a
  servo with lag, rate and acceleration limits; the measured angles (1 kHz)
  carry encoder noise. ``fixed=True`` holds every stage at home.

Images are rendered per frame: each marker is a blob sized by its distance
(pixel-integrated Gaussian), on a dark background with read noise; markers on
the far side of the body are not seen, markers at the image edge are cut, and
spurious reflections appear now and then. Frames of one instant carry stamps
that differ by tens of microseconds between cameras.

Ground truth beside each recording: ``true_rig.json`` (and ``nominal_rig.json``)
and, for captures, ``truth_markers.csv`` with every marker's true position per
time step and how many cameras see it.
"""

from __future__ import annotations

import csv
import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from scipy.special import erf

from .camera import Intrinsics
from .files import atomic_write
from .pantilt import Axis, PanTilt, rotation_matrix
from .rig import Rig, RigCamera

log = logging.getLogger(__name__)

__all__ = [
    "Studio", "SessionFiles", "make_studio", "simulate_calibration", "simulate_capture",
    "render_blobs", "aim", "shifted_copy", "MARKER_NAMES", "IMAGE_WIDTH", "IMAGE_HEIGHT",
]

IMAGE_WIDTH, IMAGE_HEIGHT = 512, 528
MAX_FPS = 262.0
PAN_RANGE_RAD = (-math.pi / 2, math.pi / 2)
TILT_RANGE_RAD = (-math.pi / 4, math.pi / 4)
NOMINAL_FOCAL_PX = 600.0
CEILING_M = 3.0
ROOM_HALF_M = (5.0, 4.0)            # the room is 10 m x 8 m
WALK_HALF_M = (3.6, 2.6)            # where the subject walks
EPOCH_NS = 1_700_000_000_000_000_000
JOINT_RATE_HZ = 1000.0
COMMAND_RATE_HZ = 500.0
BACKGROUND_DN = 12.0
READ_NOISE_DN = 2.0
SPURIOUS_PER_FRAME = 0.03
CAMERA_SKEW_NS = 20_000             # per-camera stamp offset, up to +-20 us
JOINT_NOISE_RAD = 2e-5              # encoder noise, 1 sigma
BODY_MARKER_DIAMETER_M = 0.019
CONTROL_MARKER_DIAMETER_M = 0.025
PSF_SIGMA_PX = 0.6

ProgressFn = Optional[Callable[[int, int], None]]


# -- the studio ------------------------------------------------------------------

@dataclass(frozen=True)
class Studio:
    """The room: the true and nominal rigs, joint ranges and control points."""

    true_rig: Rig
    nominal_rig: Rig
    control_ids: tuple[str, ...]
    control_points_world: np.ndarray      # (n, 3)
    pan_range_rad: tuple[float, float] = PAN_RANGE_RAD
    tilt_range_rad: tuple[float, float] = TILT_RANGE_RAD

    def control_points_csv(self) -> str:
        out = io.StringIO()
        out.write("id,x,y,z\n")
        for cid, (x, y, z) in zip(self.control_ids, self.control_points_world):
            out.write(f"{cid},{x:.6f},{y:.6f},{z:.6f}\n")
        return out.getvalue()


def _look_rotation(forward: np.ndarray) -> np.ndarray:
    """R_world_cam of an upright camera looking along ``forward`` (x right, y down)."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _tilted(direction: np.ndarray, rng: np.random.Generator, max_rad: float) -> np.ndarray:
    """``direction`` tilted by a random angle up to ``max_rad`` in a random plane."""
    other = rng.standard_normal(3)
    other -= other.dot(direction) * direction
    return rotation_matrix(other, rng.uniform(0.0, max_rad)) @ direction


def _random_rotation(rng: np.random.Generator, max_rad: float) -> np.ndarray:
    return rotation_matrix(rng.standard_normal(3), rng.uniform(0.0, max_rad))


def _nominal_camera(index: int, mount: np.ndarray) -> RigCamera:
    cam_id = f"cam{index + 1}"
    aim_point = np.array([0.0, 0.0, 0.9])
    pan_point = mount.copy()
    tilt_point = mount + np.array([0.0, 0.0, -0.08])
    forward = aim_point - tilt_point
    R_home = _look_rotation(forward)
    t_home = tilt_point + 0.06 * R_home[:, 2] + 0.02 * R_home[:, 1]
    stage = PanTilt(
        pan_axis=Axis(np.array([0.0, 0.0, 1.0]), pan_point),
        tilt_axis=Axis(R_home[:, 0].copy(), tilt_point),
        R_world_cam_home=R_home,
        t_world_cam_home=t_home,
    )
    intrinsics = Intrinsics(NOMINAL_FOCAL_PX, NOMINAL_FOCAL_PX, (IMAGE_WIDTH - 1) / 2, (IMAGE_HEIGHT - 1) / 2)
    return RigCamera(cam_id, f"/{cam_id}/image_raw", IMAGE_WIDTH, IMAGE_HEIGHT, intrinsics, stage,
                     f"{cam_id}_pan", f"{cam_id}_tilt")


def _true_camera(nominal: RigCamera, rng: np.random.Generator) -> RigCamera:
    deg = math.pi / 180
    st = nominal.stage
    pan_axis = Axis(_tilted(st.pan_axis.direction, rng, 1.0 * deg),
                    st.pan_axis.point + np.append(rng.normal(0, 0.01, 2), 0.0))
    tilt_axis = Axis(_tilted(st.tilt_axis.direction, rng, 1.0 * deg),
                     st.tilt_axis.point + rng.normal(0, 0.008, 3))
    R_home = _random_rotation(rng, 3.0 * deg) @ st.R_world_cam_home
    t_home = st.t_world_cam_home + rng.uniform(-0.03, 0.03, 3)
    fx = NOMINAL_FOCAL_PX * (1 + rng.uniform(-0.03, 0.03))
    intrinsics = Intrinsics(
        fx=fx,
        fy=fx * (1 + rng.normal(0, 0.002)),
        cx=nominal.intrinsics.cx + rng.uniform(-4, 4),
        cy=nominal.intrinsics.cy + rng.uniform(-4, 4),
        dist=[rng.uniform(-0.22, -0.08), rng.uniform(0.0, 0.12), rng.normal(0, 5e-4),
              rng.normal(0, 5e-4), rng.uniform(-0.02, 0.02)],
    )
    return nominal.replace(intrinsics=intrinsics, stage=PanTilt(pan_axis, tilt_axis, R_home, t_home))


def make_studio(seed: int = 0, n_cameras: int = 6) -> Studio:
    """The studio for ``seed``: true and nominal rigs and the control points.

    Parameters
    ----------
    seed : int
        The studio depends on this alone.
    n_cameras : int
        Stages on the ceiling, at most 6 (four corners, two mid-sides).
    """
    if not 1 <= n_cameras <= 6:
        raise ValueError(f"Expected 1 to 6 cameras, got {n_cameras}.")
    rng = np.random.default_rng([seed, 1])
    hx, hy = ROOM_HALF_M[0] - 0.2, ROOM_HALF_M[1] - 0.2
    mounts = np.array([[-hx, -hy], [hx, hy], [hx, -hy], [-hx, hy], [0.0, -hy], [0.0, hy]])[:n_cameras]
    nominal = [_nominal_camera(i, np.array([x, y, CEILING_M])) for i, (x, y) in enumerate(mounts)]
    true = [_true_camera(cam, rng) for cam in nominal]

    # control points: a floor grid and markers on stands of several heights
    gx, gy = np.meshgrid(np.linspace(-4.0, 4.0, 6), np.linspace(-3.0, 3.0, 5))
    floor = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    floor[:, :2] += rng.uniform(-0.3, 0.3, (len(floor), 2))
    n_stands = 10
    stands_xy = np.stack([rng.uniform(-4.0, 4.0, n_stands), rng.uniform(-3.0, 3.0, n_stands)], axis=1)
    stand_points = []
    for xy in stands_xy:
        for z in (0.7, 1.4, 2.1):
            stand_points.append([xy[0] + rng.normal(0, 0.03), xy[1] + rng.normal(0, 0.03), z + rng.normal(0, 0.02)])
    points = np.concatenate([floor, np.array(stand_points)])
    ids = tuple(f"F{i:02d}" for i in range(len(floor))) + tuple(f"S{i:02d}" for i in range(len(stand_points)))
    return Studio(Rig(tuple(true)), Rig(tuple(nominal)), ids, points)


# -- stage control -----------------------------------------------------------------

def aim(cam: RigCamera, targets_world: np.ndarray, pan_range=PAN_RANGE_RAD, tilt_range=TILT_RANGE_RAD,
        iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles that put each target on the camera's optical axis.

    Newton's method on the target's normalised image coordinates, started from
    the angles an ideal stage would need; the result is clipped to the ranges.

    Parameters
    ----------
    cam : RigCamera
        The model the controller uses (usually the nominal rig's camera).
    targets_world : ndarray, shape (n, 3)

    Returns
    -------
    pan_rad, tilt_rad : ndarray, shape (n,)
    """
    targets = np.atleast_2d(np.asarray(targets_world, dtype=float))
    st = cam.stage
    forward = st.R_world_cam_home[:, 2]
    to_target = targets - st.t_world_cam_home
    pan = np.arctan2(to_target[:, 1], to_target[:, 0]) - math.atan2(forward[1], forward[0])
    pan = (pan + math.pi) % (2 * math.pi) - math.pi
    elevation = np.arctan2(to_target[:, 2], np.hypot(to_target[:, 0], to_target[:, 1]))
    tilt = elevation - math.atan2(forward[2], math.hypot(forward[0], forward[1]))

    def residual(p, t):
        R, tr = st.cam_from_world(p, t)
        pc = np.einsum("nij,nj->ni", R, targets) + tr
        return pc[:, :2] / pc[:, 2:3]

    h = 1e-6
    for _ in range(iterations):
        r = residual(pan, tilt)
        jp = (residual(pan + h, tilt) - r) / h
        jt = (residual(pan, tilt + h) - r) / h
        J = np.stack([jp, jt], axis=-1)
        det = np.linalg.det(J)
        ok = np.abs(det) > 1e-12
        step = np.zeros_like(r)
        step[ok] = np.linalg.solve(J[ok], r[ok][..., None])[..., 0]
        pan, tilt = pan - step[:, 0], tilt - step[:, 1]
    return np.clip(pan, *pan_range), np.clip(tilt, *tilt_range)


@dataclass(frozen=True)
class Servo:
    """Second-order position loop with velocity and acceleration limits."""

    natural_hz: float = 9.0
    damping: float = 0.85
    max_velocity: float = 6.0          # rad/s
    max_acceleration: float = 60.0     # rad/s^2
    rate_hz: float = 4000.0


def run_servo(commands: np.ndarray, servo: Servo, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Simulate the stage angles following zero-order-held commands.

    Parameters
    ----------
    commands : ndarray, shape (n_steps, n_joints)
        The command in force at each servo step (``servo.rate_hz``).
    lower, upper : ndarray, shape (n_joints,)

    Returns
    -------
    ndarray, shape (n_steps, n_joints)
        The true angles at each servo step.
    """
    dt = 1.0 / servo.rate_hz
    wn = 2 * math.pi * servo.natural_hz
    theta = commands[0].copy()
    omega = np.zeros_like(theta)
    out = np.empty_like(commands)
    for i, cmd in enumerate(commands):
        accel = np.clip(wn * wn * (cmd - theta) - 2 * servo.damping * wn * omega,
                        -servo.max_acceleration, servo.max_acceleration)
        omega = np.clip(omega + accel * dt, -servo.max_velocity, servo.max_velocity)
        theta = np.clip(theta + omega * dt, lower, upper)
        omega[(theta == lower) | (theta == upper)] = 0.0
        out[i] = theta
    return out


# -- the subject -----------------------------------------------------------------

# name, position in the body frame (x forward, y left, z up; origin on the floor
# under the pelvis), outward surface normal, limb ("" rigid, or the swinging limb)
_BODY = [
    ("HEAD_TOP", (0.00, 0.00, 1.76), (0, 0, 1), ""),
    ("HEAD_F", (0.10, 0.00, 1.66), (1, 0, 0.3), ""),
    ("HEAD_B", (-0.10, 0.00, 1.66), (-1, 0, 0.3), ""),
    ("HEAD_L", (0.00, 0.08, 1.64), (0, 1, 0.3), ""),
    ("HEAD_R", (0.00, -0.08, 1.64), (0, -1, 0.3), ""),
    ("C7", (-0.09, 0.00, 1.46), (-1, 0, 0.2), ""),
    ("CLAV", (0.08, 0.00, 1.42), (1, 0, 0.2), ""),
    ("STRN", (0.11, 0.00, 1.28), (1, 0, 0), ""),
    ("T10", (-0.12, 0.00, 1.16), (-1, 0, 0), ""),
    ("L_SHO", (0.00, 0.19, 1.45), (0, 0.7, 0.7), ""),
    ("R_SHO", (0.00, -0.19, 1.45), (0, -0.7, 0.7), ""),
    ("L_ELB", (-0.02, 0.23, 1.16), (0, 1, 0), "L_ARM"),
    ("R_ELB", (-0.02, -0.23, 1.16), (0, -1, 0), "R_ARM"),
    ("L_WRI", (0.00, 0.25, 0.90), (0, 1, 0), "L_ARM"),
    ("R_WRI", (0.00, -0.25, 0.90), (0, -1, 0), "R_ARM"),
    ("L_HAND", (0.04, 0.25, 0.82), (0.5, 1, 0), "L_ARM"),
    ("R_HAND", (0.04, -0.25, 0.82), (0.5, -1, 0), "R_ARM"),
    ("L_ASIS", (0.11, 0.12, 1.00), (1, 0.3, 0), ""),
    ("R_ASIS", (0.11, -0.12, 1.00), (1, -0.3, 0), ""),
    ("L_PSIS", (-0.10, 0.06, 1.03), (-1, 0.2, 0), ""),
    ("R_PSIS", (-0.10, -0.06, 1.03), (-1, -0.2, 0), ""),
    ("L_THI", (0.07, 0.13, 0.72), (1, 0.6, 0), "L_LEG"),
    ("R_THI", (0.07, -0.13, 0.72), (1, -0.6, 0), "R_LEG"),
    ("L_KNE", (0.00, 0.14, 0.50), (0, 1, 0), "L_LEG"),
    ("R_KNE", (0.00, -0.14, 0.50), (0, -1, 0), "R_LEG"),
    ("L_TIB", (0.06, 0.12, 0.30), (1, 0.6, 0), "L_LEG"),
    ("R_TIB", (0.06, -0.12, 0.30), (1, -0.6, 0), "R_LEG"),
    ("L_ANK", (0.00, 0.13, 0.08), (0, 1, 0), "L_LEG"),
    ("R_ANK", (0.00, -0.13, 0.08), (0, -1, 0), "R_LEG"),
    ("L_HEE", (-0.09, 0.10, 0.04), (-1, 0, 0), "L_LEG"),
    ("R_HEE", (-0.09, -0.10, 0.04), (-1, 0, 0), "R_LEG"),
    ("L_TOE", (0.15, 0.10, 0.03), (1, 0, 0.5), "L_LEG"),
    ("R_TOE", (0.15, -0.10, 0.03), (1, 0, 0.5), "R_LEG"),
]
MARKER_NAMES = tuple(m[0] for m in _BODY)
_BODY_POS = np.array([m[1] for m in _BODY], dtype=float)
_BODY_NORMAL = np.array([m[2] for m in _BODY], dtype=float)
_BODY_NORMAL /= np.linalg.norm(_BODY_NORMAL, axis=1, keepdims=True)
_LIMBS = {"L_ARM": ((0.0, 0.19, 1.45), 1.0), "R_ARM": ((0.0, -0.19, 1.45), -1.0),
          "L_LEG": ((0.0, 0.10, 0.95), -1.0), "R_LEG": ((0.0, -0.10, 0.95), 1.0)}
_LIMB_OF = [m[3] for m in _BODY]


@dataclass(frozen=True)
class Walk:
    """A smooth path over the studio floor (a Lissajous figure) and a gait."""

    phase_x: float
    phase_y: float
    period_x_s: float = 26.0
    period_y_s: float = 17.0
    stride_m: float = 1.4

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Walk":
        return cls(rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi))

    def root(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Floor position (n, 2), heading (n,) and walked distance (n,) at times t_s."""
        wx, wy = 2 * math.pi / self.period_x_s, 2 * math.pi / self.period_y_s
        ax, ay = WALK_HALF_M
        x = ax * np.sin(wx * t_s + self.phase_x)
        y = ay * np.sin(wy * t_s + self.phase_y)
        vx = ax * wx * np.cos(wx * t_s + self.phase_x)
        vy = ay * wy * np.cos(wy * t_s + self.phase_y)
        heading = np.arctan2(vy, vx)
        # the distance walked: integral of the speed (closed form is elliptic; use a fine sum)
        grid = np.linspace(0.0, max(float(np.max(t_s)), 1e-3), 4000)
        sp = np.hypot(ax * wx * np.cos(wx * grid + self.phase_x), ay * wy * np.cos(wy * grid + self.phase_y))
        dist = np.concatenate([[0.0], np.cumsum(0.5 * (sp[1:] + sp[:-1]) * np.diff(grid))])
        return np.stack([x, y], axis=1), heading, np.interp(t_s, grid, dist)

    def markers(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Marker positions and outward normals in the world frame.

        Returns
        -------
        markers_world : ndarray, shape (n, 33, 3)
        normals_world : ndarray, shape (n, 33, 3)
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        xy, heading, dist = self.root(t_s)
        gait = 2 * math.pi * dist / self.stride_m
        pos = np.broadcast_to(_BODY_POS, (len(t_s),) + _BODY_POS.shape).copy()
        nrm = np.broadcast_to(_BODY_NORMAL, pos.shape).copy()
        for limb, (pivot, sign) in _LIMBS.items():
            idx = [i for i, name in enumerate(_LIMB_OF) if name == limb]
            amplitude = 0.35 if limb.endswith("LEG") else 0.3
            R = rotation_matrix([0.0, 1.0, 0.0], sign * amplitude * np.sin(gait))  # (n, 3, 3)
            pivot = np.asarray(pivot)
            pos[:, idx] = np.einsum("nij,nmj->nmi", R, pos[:, idx] - pivot) + pivot
            nrm[:, idx] = np.einsum("nij,nmj->nmi", R, nrm[:, idx])
        pos[:, :, 2] += 0.02 * np.cos(2 * gait)[:, None]     # the body bobs twice a stride
        R_body = rotation_matrix([0.0, 0.0, 1.0], heading)    # (n, 3, 3)
        markers = np.einsum("nij,nmj->nmi", R_body, pos)
        markers[:, :, :2] += xy[:, None, :]
        return markers, np.einsum("nij,nmj->nmi", R_body, nrm)


# -- images ----------------------------------------------------------------------

def render_blobs(image: np.ndarray, uv_px: np.ndarray, sigma_px: np.ndarray, peak_dn: np.ndarray) -> None:
    """Add pixel-integrated Gaussian blobs to a float image, in place.

    Parameters
    ----------
    image : ndarray, shape (h, w), float32
    uv_px : ndarray, shape (n, 2)
        Blob centres (OpenCV pixel convention); blobs cut by the border are clipped.
    sigma_px : ndarray, shape (n,)
    peak_dn : ndarray, shape (n,)
        The amplitude of the Gaussian (its value at the centre before pixel integration).
    """
    h, w = image.shape
    for (u, v), s, a in zip(uv_px, sigma_px, peak_dn):
        r = int(math.ceil(4 * s)) + 1
        u0, u1 = max(int(round(u)) - r, 0), min(int(round(u)) + r + 1, w)
        v0, v1 = max(int(round(v)) - r, 0), min(int(round(v)) + r + 1, h)
        if u0 >= u1 or v0 >= v1:
            continue
        k = 1.0 / (math.sqrt(2) * s)
        eu = erf((np.arange(u0, u1 + 1) - 0.5 - u) * k)
        ev = erf((np.arange(v0, v1 + 1) - 0.5 - v) * k)
        scale = a * 2 * math.pi * s * s / 4.0   # flux times 1/4 from the two erf halves
        image[v0:v1, u0:u1] += (scale * np.outer(np.diff(ev), np.diff(eu))).astype(np.float32)


def _blob_sigma(diameter_m: float, depth_m: np.ndarray, focal_px: float) -> np.ndarray:
    radius_px = 0.5 * diameter_m * focal_px / depth_m
    return np.sqrt((0.5 * radius_px) ** 2 + PSF_SIGMA_PX ** 2)


def _render_frame(rng: np.random.Generator, cam: RigCamera, points_world: np.ndarray, visible: np.ndarray,
                  pan: float, tilt: float, diameter_m: float) -> np.ndarray:
    """One mono8 frame of ``cam`` at the true angles, with noise and spurious blobs."""
    image = rng.standard_normal((cam.height, cam.width), dtype=np.float32)
    image *= READ_NOISE_DN
    image += BACKGROUND_DN
    R, t = cam.stage.cam_from_world(pan, tilt)
    pts_cam = points_world[visible] @ R.T + t
    if len(pts_cam):
        uv = cam.project(points_world[visible], pan, tilt)
        depth = pts_cam[:, 2]
        sigma = _blob_sigma(diameter_m, depth, cam.intrinsics.fx)
        peak = np.clip(230.0 * (4.0 / depth) ** 0.5, 120, 250) * rng.uniform(0.85, 1.0, len(depth))
        render_blobs(image, uv, sigma, peak)
    if rng.random() < SPURIOUS_PER_FRAME:
        n = rng.integers(1, 3)
        uv = np.stack([rng.uniform(0, cam.width - 1, n), rng.uniform(0, cam.height - 1, n)], axis=1)
        render_blobs(image, uv, rng.uniform(0.8, 2.5, n), rng.uniform(60, 240, n))
    np.clip(image, 0, 255, out=image)
    return np.rint(image).astype(np.uint8)


def _visible(cam: RigCamera, points_world: np.ndarray, pan, tilt, normals_world=None, margin_px=0.0):
    """Which points ``cam`` sees: in its field, centre inside the image, surface facing it.

    ``points_world`` (..., n, 3) with angles (...,); returns bool (..., n).
    """
    _, seen = cam.sees(points_world, pan, tilt, margin_px)
    if normals_world is not None:
        _, t = cam.world_from_cam(pan, tilt)
        to_cam = t[..., None, :] - points_world
        seen &= np.einsum("...i,...i->...", to_cam, normals_world) > 0
    return seen


# -- sessions --------------------------------------------------------------------

@dataclass(frozen=True)
class SessionFiles:
    """What a simulation wrote."""

    recording: Path
    true_rig: Path
    nominal_rig: Path
    truth: Optional[Path]            # truth_markers.csv (captures) or control_points.csv
    n_frames: int
    n_steps: int
    seconds: float
    extra: dict = field(default_factory=dict)


def _joint_names(rig: Rig) -> list[str]:
    return [j for cam in rig for j in (cam.pan_joint, cam.tilt_joint)]


def _timeline(seconds: float, fps: float, rng: np.random.Generator, n_cams: int):
    n_steps = max(1, int(round(seconds * fps)))
    step_ns = EPOCH_NS + np.round(np.arange(n_steps) * 1e9 / fps).astype(np.int64)
    skew = rng.integers(-CAMERA_SKEW_NS, CAMERA_SKEW_NS + 1, n_cams)
    jitter = np.rint(rng.normal(0, 2000, (n_steps, n_cams))).astype(np.int64)
    frame_ns = step_ns[:, None] + skew[None, :] + jitter
    return step_ns, frame_ns


def _servo_grid(t_start_ns: int, t_end_ns: int, servo: Servo) -> np.ndarray:
    dt_ns = int(round(1e9 / servo.rate_hz))
    return np.arange(t_start_ns, t_end_ns + dt_ns, dt_ns, dtype=np.int64)


def _stage_motion(rig: Rig, command_fn, t_start_ns: int, t_end_ns: int, rng: np.random.Generator,
                  servo: Servo = Servo()):
    """Commands, true angles and measured angles of every joint.

    ``command_fn(t_ns) -> (n, n_joints)`` gives the commanded angles at command ticks.
    """
    n_joints = 2 * len(rig)
    lower = np.tile([PAN_RANGE_RAD[0], TILT_RANGE_RAD[0]], len(rig))
    upper = np.tile([PAN_RANGE_RAD[1], TILT_RANGE_RAD[1]], len(rig))
    cmd_ns = np.arange(t_start_ns, t_end_ns + 1, int(1e9 / COMMAND_RATE_HZ), dtype=np.int64)
    commands = np.clip(command_fn(cmd_ns), lower, upper)
    grid_ns = _servo_grid(t_start_ns, t_end_ns, servo)
    held = commands[np.clip(np.searchsorted(cmd_ns, grid_ns, side="right") - 1, 0, len(cmd_ns) - 1)]
    true = run_servo(held, servo, lower, upper)
    meas_ns = np.arange(t_start_ns, t_end_ns + 1, int(1e9 / JOINT_RATE_HZ), dtype=np.int64)
    meas_ns = meas_ns + rng.integers(-3000, 3001, len(meas_ns))
    meas_ns.sort()
    measured = np.stack([np.interp(meas_ns, grid_ns, true[:, j]) for j in range(n_joints)], axis=1)
    measured += rng.normal(0, JOINT_NOISE_RAD, measured.shape)

    def true_at(t_ns: np.ndarray) -> np.ndarray:
        t_ns = np.asarray(t_ns)
        return np.stack([np.interp(t_ns, grid_ns, true[:, j]) for j in range(n_joints)], axis=-1)

    return (cmd_ns, commands), (meas_ns, measured), true_at


def _write_session(path: Path, rig_true: Rig, kind: str, seed: int, frame_ns: np.ndarray,
                   render: Callable[[int, int], np.ndarray], commands, measured, attachments: dict,
                   progress: ProgressFn, compression: str) -> int:
    """Write frames, joint commands and joint states in receive-time order."""
    from .recording import RecordingWriter

    names = _joint_names(rig_true)
    n_steps, n_cams = frame_ns.shape
    cmd_ns, cmd = commands
    meas_ns, meas = measured
    # receive times: frames arrive 3 ms after mid-exposure, joint messages 0.5 ms after
    events = [(int(t) + 3_000_000, 0, k) for k, t in enumerate(frame_ns.max(axis=1))]
    events += [(int(t) + 500_000, 1, i) for i, t in enumerate(meas_ns)]
    events += [(int(t) + 500_000, 2, i) for i, t in enumerate(cmd_ns)]
    events.sort()
    total = n_steps * n_cams
    done = 0
    with RecordingWriter(path, compression=compression) as writer:
        writer.add_metadata("session", {"kind": kind, "simulator": "mocaptools", "seed": str(seed),
                                        "cameras": str(n_cams)})
        for name, (data, media) in attachments.items():
            writer.attach(name, data, media)
        for log_ns, what, i in events:
            if what == 0:
                for c, cam in enumerate(rig_true):
                    writer.write_image(cam.image_topic, int(frame_ns[i, c]), render(i, c),
                                       frame_id=cam.id, log_time_ns=log_ns + c * 1000)
                done += n_cams
                if progress is not None:
                    progress(done, total)
            elif what == 1:
                writer.write_joint_state("/stage/joint_states", int(meas_ns[i]), names, meas[i],
                                         log_time_ns=log_ns)
            else:
                writer.write_joint_state("/stage/joint_commands", int(cmd_ns[i]), names, cmd[i],
                                         log_time_ns=log_ns)
    return total


def _write_rigs(out_dir: Path, studio: Studio) -> tuple[Path, Path]:
    true_path, nominal_path = out_dir / "true_rig.json", out_dir / "nominal_rig.json"
    studio.true_rig.save(true_path)
    studio.nominal_rig.save(nominal_path)
    return true_path, nominal_path


def _check_fps(fps: float) -> None:
    if not 0 < fps <= MAX_FPS:
        raise ValueError(f"Expected 0 < fps <= {MAX_FPS:g} (the cameras' top rate), got {fps:g}.")


def calibration_grid(n_poses: int) -> tuple[np.ndarray, np.ndarray]:
    """Pan and tilt of a serpentine grid of about ``n_poses`` poses over the whole range."""
    n_tilt = max(2, int(round(math.sqrt(n_poses / 1.8))))
    n_pan = max(2, n_poses // n_tilt)
    pans = np.linspace(*PAN_RANGE_RAD, n_pan)
    tilts = np.linspace(*TILT_RANGE_RAD, n_tilt)
    pan_seq, tilt_seq = [], []
    for i, tilt in enumerate(tilts):
        row = pans if i % 2 == 0 else pans[::-1]
        pan_seq.extend(row)
        tilt_seq.extend([tilt] * len(row))
    return np.array(pan_seq), np.array(tilt_seq)


def simulate_calibration(out_dir, seed: int = 0, fps: float = 20.0, seconds: float = 22.5,
                         n_cameras: int = 6, dwell_s: float = 0.5, compression: str = "zstd",
                         progress: ProgressFn = None) -> SessionFiles:
    """Simulate a calibration session into ``out_dir``.

    Every stage sweeps a serpentine grid over its whole range (``seconds / dwell_s``
    poses) and holds each pose for most of ``dwell_s``; the control points stay
    still. Writes ``calibration.mcap`` (nominal rig and control points attached),
    ``true_rig.json``, ``nominal_rig.json`` and ``control_points.csv``.
    """
    _check_fps(fps)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    studio = make_studio(seed, n_cameras)
    rng = np.random.default_rng([seed, 2])
    rig = studio.true_rig
    n_poses = max(4, int(seconds / dwell_s))
    pan_seq, tilt_seq = calibration_grid(n_poses)
    n_poses = len(pan_seq)
    seconds = n_poses * dwell_s
    step_ns, frame_ns = _timeline(seconds, fps, rng, len(rig))
    t0, t1 = int(step_ns[0]) - 50_000_000, int(step_ns[-1]) + 50_000_000
    # each camera runs the grid with its own small offset (stages are independent)
    offsets = rng.uniform(-0.05, 0.05, (len(rig), 2))

    def commands(t_ns):
        k = np.clip(((t_ns - step_ns[0]) / (dwell_s * 1e9)).astype(int), 0, n_poses - 1)
        cols = []
        for c in range(len(rig)):
            cols.append(np.clip(pan_seq[k] * 0.98 + offsets[c, 0], *PAN_RANGE_RAD))
            cols.append(np.clip(tilt_seq[k] * 0.98 + offsets[c, 1], *TILT_RANGE_RAD))
        return np.stack(cols, axis=1)

    cmds, meas, true_at = _stage_motion(rig, commands, t0, t1, rng)
    points = studio.control_points_world
    cams = list(rig)

    def render(i, c):
        cam = cams[c]
        pan, tilt = true_at(frame_ns[i, c])[2 * c: 2 * c + 2]
        seen = _visible(cam, points, pan, tilt, margin_px=-3.0)
        return _render_frame(rng, cam, points, seen, pan, tilt, CONTROL_MARKER_DIAMETER_M)

    true_path, nominal_path = _write_rigs(out_dir, studio)
    points_path = out_dir / "control_points.csv"
    with atomic_write(points_path) as stream:
        stream.write(studio.control_points_csv())
    attachments = {
        "rig.json": (studio.nominal_rig.to_json().encode(), "application/json"),
        "control_points.csv": (studio.control_points_csv().encode(), "text/csv"),
    }
    recording = out_dir / "calibration.mcap"
    n_frames = _write_session(recording, rig, "calibration", seed, frame_ns, render,
                              cmds, meas, attachments, progress, compression)
    log.info("calibration session: %d frames, %d poses, %.1f s", n_frames, n_poses, seconds)
    return SessionFiles(recording, true_path, nominal_path, points_path, n_frames, len(step_ns), seconds,
                        {"n_poses": n_poses})


def simulate_capture(out_dir, seed: int = 0, fps: float = MAX_FPS, seconds: float = 1.0,
                     fixed: bool = False, n_cameras: int = 6, start_s: Optional[float] = None,
                     compression: str = "zstd", progress: ProgressFn = None) -> SessionFiles:
    """Simulate a capture session into ``out_dir``.

    A subject walks a Lissajous path over the studio; the stages aim at the
    pelvis through the controller (nominal rig, 10 ms latency) and the servo, or
    stay at home with ``fixed``. Writes ``capture.mcap`` (nominal rig attached),
    ``true_rig.json``, ``nominal_rig.json`` and ``truth_markers.csv`` (columns
    ``step, time_ns, marker, x, y, z, n_views``).
    """
    _check_fps(fps)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    studio = make_studio(seed, n_cameras)
    rng = np.random.default_rng([seed, 3, int(fixed)])
    walk = Walk.random(np.random.default_rng([seed, 4]))
    if start_s is None:
        start_s = float(np.random.default_rng([seed, 5]).uniform(0, 26.0))
    rig = studio.true_rig
    step_ns, frame_ns = _timeline(seconds, fps, rng, len(rig))
    t0, t1 = int(step_ns[0]) - 50_000_000, int(step_ns[-1]) + 50_000_000

    def t_s(t_ns):
        return start_s + (np.asarray(t_ns) - EPOCH_NS) / 1e9

    def commands(t_ns):
        if fixed:
            return np.zeros((len(t_ns), 2 * len(rig)))
        root, _, _ = walk.root(t_s(t_ns) - 0.010)       # the tracker's latency
        target = np.concatenate([root, np.full((len(t_ns), 1), 1.0)], axis=1)
        cols = []
        for cam in studio.nominal_rig:
            pan, tilt = aim(cam, target)
            cols += [pan, tilt]
        return np.stack(cols, axis=1)

    cmds, meas, true_at = _stage_motion(rig, commands, t0, t1, rng)
    cams = list(rig)
    n_markers = len(MARKER_NAMES)

    # truth at each time step: positions and how many cameras see each marker
    markers_step, normals_step = walk.markers(t_s(step_ns))
    angles_step = true_at(step_ns)
    n_views = np.zeros((len(step_ns), n_markers), dtype=int)
    for c, cam in enumerate(cams):
        n_views += _visible(cam, markers_step, angles_step[:, 2 * c], angles_step[:, 2 * c + 1], normals_step)

    def render(i, c):
        cam = cams[c]
        t = frame_ns[i, c]
        pts, nrm = walk.markers(t_s([t]))
        pan, tilt = true_at(t)[2 * c: 2 * c + 2]
        seen = _visible(cam, pts[0], pan, tilt, nrm[0], margin_px=-3.0)
        return _render_frame(rng, cam, pts[0], seen, pan, tilt, BODY_MARKER_DIAMETER_M)

    true_path, nominal_path = _write_rigs(out_dir, studio)
    truth_path = out_dir / "truth_markers.csv"
    with atomic_write(truth_path, newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["step", "time_ns", "marker", "x", "y", "z", "n_views"])
        for k in range(len(step_ns)):
            for m in range(n_markers):
                x, y, z = markers_step[k, m]
                writer.writerow([k, int(step_ns[k]), MARKER_NAMES[m], f"{x:.6f}", f"{y:.6f}", f"{z:.6f}",
                                 int(n_views[k, m])])
    attachments = {"rig.json": (studio.nominal_rig.to_json().encode(), "application/json")}
    recording = out_dir / "capture.mcap"
    n_frames = _write_session(recording, rig, "capture", seed, frame_ns, render,
                              cmds, meas, attachments, progress, compression)
    log.info("capture session: %d frames, %.2f s, fixed=%s", n_frames, seconds, fixed)
    return SessionFiles(recording, true_path, nominal_path, truth_path, n_frames, len(step_ns), seconds,
                        {"fixed": fixed, "start_s": start_s,
                         "visible_3plus": float(np.mean(n_views >= 3))})


def shifted_copy(src, dst, seconds: int = 0, *, metadata: bool = True, attachments: bool = True) -> Path:
    """Copy a recording with every stamp (and log time) moved by whole ``seconds``.

    Simulated sessions all start at the same instant (``EPOCH_NS``); an archive
    of sessions recorded at different times, a capture after its calibration,
    is made of shifted copies. ``metadata`` and ``attachments`` say whether to
    keep those.
    """
    import struct

    from mcap.reader import make_reader

    from .recording import RecordingWriter

    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as f, RecordingWriter(dst) as out:
        reader = make_reader(f)
        if metadata:
            for record in reader.iter_metadata():
                out.add_metadata(record.name, record.metadata)
        if attachments:
            for attachment in reader.iter_attachments():
                out.attach(attachment.name, attachment.data, attachment.media_type)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            data = bytearray(message.data)
            (sec,) = struct.unpack_from("<i", data, 4)           # header.stamp.sec, after the CDR header
            struct.pack_into("<i", data, 4, sec + seconds)
            out.write_message(channel.topic, schema.name, bytes(data), message.log_time + seconds * 10**9)
    return dst
