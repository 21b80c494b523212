"""A simulated tracking motion-capture studio, with ground truth.

The studio follows the paper's prototype: six pan-tilt stages hung from a 3 m
ceiling around a 10 m x 8 m room, each carrying a 512 x 528 mono8 camera (up to
262 frames/s) with a pan range of 180 deg and a tilt range of 90 deg. At home
(both joints 0) every camera looks at the middle of the room.

The true rig differs from the nominal (designed) one by build tolerances: each
axis tilted by up to 1 deg and moved by about a centimetre, the home orientation
off by up to 3 deg and the home position by up to 3 cm, the focal length by up
to 3 %, the principal point by a few pixels, and a real barrel lens. The studio
depends on the seed (and the realism switches) alone, so the calibration and
capture sessions simulated with one seed come from the same studio.

Real hardware
-------------
By default the studio also has the departures of real hardware from the ideal
model, each one switched by a field of :class:`Realism` (``Realism.ideal()``:
all off, the ideal studio of Gaussian blobs, a 5-term lens, perfect encoders
and nothing bright but the markers):

- ``blobs``: markers are retroreflective spheres (body markers 14 mm, control
  points 19 mm across) imaged as flat-top disks of radius
  ``0.5 * diameter * fx / depth`` pixels, whose surface brightness falls as
  ``1 / depth**2`` (markers nearer than about 5 m saturate at 255), blurred by
  each camera's optics (a Gaussian PSF of 0.45-0.65 px), integrated over the
  pixels, with a faint halo (2 % of the light) and shot noise
  (:mod:`mocaptools.imaging`). Off: pixel-integrated Gaussian blobs
  (:func:`render_blobs`) with Gaussian read noise, as sized for 19 and 25 mm.
- ``blur``: motion blur over each camera's exposure (1-2 ms, centred on the
  frame's stamp) from the marker's motion and the camera's rotation: the image
  is the mean of the marker's images at up to 16 instants of the exposure, one
  per quarter pixel of its path, each projected with the true angles at that
  instant. Off: every point imaged at the stamp.
- ``lens``: a 12-term OpenCV lens (rational ``k4, k5, k6`` and thin prism
  ``s1 .. s4`` beyond ``k1, k2, p1, p2, k3``) whose projection departs from the
  best 5-term fit (:func:`lens_departure_px`) by 0.1-0.3 px at the image's
  corners. Off: a 5-term lens.
- ``encoders``: the stage encoders' errors. The joint states' stamps are late
  by 0.5-3 ms (``joint_time_offset_ns``, the same for both joints of a camera);
  the readings ``r`` relate to the true angles by a gain error of 0.1-0.3 %
  (``joint_scale``) and a once-a-revolution eccentricity of 0.002-0.01 deg
  (``joint_harmonics``, k = 1): ``angle = scale * r + c1 cos r + s1 sin r``;
  and by backlash of 0.002-0.006 deg (the reading lags the angle by half of it
  in the direction of the last motion). Off: the readings are the angles at the
  stamps, with noise.
- ``background``: things bright besides the markers: 6-12 glints fixed in the
  world (lamps on the walls, shiny fittings near the ceiling and on light
  stands, several seen by three or more cameras at once, so they move in the
  images as the cameras turn), 20-60 hot pixels (+30..+200 DN) and 1-5 stuck
  pixels (255) per camera at fixed positions, and a slowly varying background
  level (vignetting and a lamp's glow, 5-40 DN). Off: a flat 12 DN.

All of them but the glints and defects are invisible in the recording itself;
every true value is written beside it (below). The controllers aim with the
nominal rig: commands are what a controller wants, the servo follows them, the
encoders measure the result.

Sessions
--------
- calibration: surveyed control points on the floor and on stands; every stage
  runs a serpentine grid over its whole range and holds at each pose, or with
  ``sweep=True`` sweeps its range continuously (passes between random angles,
  each at its own constant speed of 0.1-0.6 rad/s, reversing every few seconds,
  so the cameras turn during exposures at several speeds both ways: what a
  calibration needs to see the encoders' time offset).
- capture: a subject wearing 33 markers walks and turns over the whole studio;
  the stages track the subject through a controller (commands at 500 Hz) and a
  servo with lag, rate and acceleration limits; the measured angles (1 kHz)
  carry encoder noise. ``fixed=True`` holds every stage at home.

Images: markers on the far side of the body are not seen, markers at the image
edge are cut, and spurious reflections appear now and then. Frames of one
instant carry stamps that differ by tens of microseconds between cameras.

Ground truth
------------
Beside each recording:

- ``true_rig.json`` (and ``nominal_rig.json``): the studio's true rig with every
  value a rig file can hold (the full lens, ``joint_scale``,
  ``joint_time_offset_ns``, ``joint_harmonics``);
- ``truth.json``: the rest: ``format``
  (``"mocaptools-simulation-truth"``), ``version``, ``kind``, ``seed``,
  ``realism`` (the five switches), ``sweep``, ``marker_diameter_m`` (the
  session's markers: body markers or control points), ``marker_reflectivity``
  (per marker, a factor of the surface brightness), ``brightness``
  (``surface_dn_at_1m``: a marker's surface brightness is this times its
  reflectivity over depth squared; ``halo_fraction``, ``halo_sigma_px``),
  ``glints_world`` ([x, y, z] per glint, metres), ``glint_diameter_m``,
  ``glint_surface_dn``, ``joint_noise_rad``, and ``cameras``: per camera id
  ``exposure_s`` (0 without motion blur), ``psf_sigma_px``, ``gain_dn_per_e``,
  ``read_noise_dn``, ``backlash_rad`` ([pan, tilt]), ``lens_departure_px`` (the
  true lens against its best 5-term fit at the four corners),
  ``pixel_defects`` (``rows``, ``cols``, ``values``, ``stuck``), ``background``
  (:class:`mocaptools.imaging.BackgroundParams` fields, or ``{"level_dn": 12}``
  when flat; a frame stamped ``t_ns`` has the level
  ``imaging.background_field((h, w), (t_ns - EPOCH_NS) / 1e9, background)``,
  ``EPOCH_NS`` the sessions' first instant) and, in sweeps, ``sweep_knots``
  (``{"pan": [[s, rad], ...], "tilt": ...}``: the commands, linear between
  these knots, seconds since ``EPOCH_NS``). Glints are disks of ``glint_diameter_m`` at the
  surface brightness ``glint_surface_dn`` (DN, whatever their distance);
- ``truth_angles.csv``: the true stage angles at every frame's stamp
  (mid-exposure): ``step, camera, stamp_ns, pan_rad, tilt_rad, pan_rate_rad_s,
  tilt_rate_rad_s``;
- captures: ``truth_markers.csv``, every marker's true position per time step
  and how many cameras see it; calibrations: ``control_points.csv``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from numba import njit
from scipy.special import erf

from . import camera as _camera
from .camera import Intrinsics
from .files import atomic_write
from .imaging import BackgroundParams, PixelDefects, background_field, expose, render_disks
from .pantilt import Axis, PanTilt, encoder_angle, encoder_angle_derivative, rotation_matrix
from .progress import ProgressFn
from .rig import Rig, RigCamera

log = logging.getLogger(__name__)

__all__ = [
    "Realism", "CameraHardware", "Studio", "SessionFiles", "make_studio", "simulate_calibration",
    "simulate_capture", "render_blobs", "aim", "shifted_copy", "lens_departure_px", "encoder_readings",
    "MARKER_NAMES", "IMAGE_WIDTH", "IMAGE_HEIGHT",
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
MOVE_SPEED = 4.0                    # rad/s, peak of a calibration session's move from pose to pose
MOVE_ACCELERATION = 40.0            # rad/s^2, peak of that move
BACKGROUND_DN = 12.0                # the flat background (``background`` off)
READ_NOISE_DN = 2.0
SPURIOUS_PER_FRAME = 0.03
CAMERA_SKEW_NS = 20_000             # per-camera stamp offset, up to +-20 us
JOINT_NOISE_RAD = 2e-5              # encoder noise, 1 sigma
DEG = math.pi / 180

# markers: real sizes (``blobs``) and the sizes the ideal Gaussian blobs were drawn for
BODY_MARKER_DIAMETER_M = 0.014
CONTROL_MARKER_DIAMETER_M = 0.019
IDEAL_BODY_BLOB_DIAMETER_M = 0.019
IDEAL_CONTROL_BLOB_DIAMETER_M = 0.025
PSF_SIGMA_PX = 0.6                  # the ideal blobs' optical blur

# image formation (``blobs``)
SURFACE_DN_AT_1M = 20000.0          # a marker's surface brightness times depth**2: 200 DN at 10 m, 800 DN at 5 m
REFLECTIVITY_RANGE = (0.8, 1.0)
PSF_SIGMA_RANGE_PX = (0.45, 0.65)
GAIN_DN_PER_E = 0.08                # 12.5 electrons per DN
HALO_FRACTION = 0.02
HALO_SIGMA_PX = 4.0

# motion blur (``blur``)
EXPOSURE_RANGE_S = (0.001, 0.002)
BLUR_STEP_PX = 0.25                 # one instant of the exposure per quarter pixel of path
MAX_BLUR_SAMPLES = 16

# lens (``lens``): rational terms matched to the 5-term lens up to r**6, and a thin prism
RATIONAL_RANGE = (0.2, 0.05, 0.02)  # |k4|, |k5|, |k6| at most
PRISM_RANGE = (0.0012, 0.00165)     # the size of (s1, s3): 0.1-0.3 px from the best 5-term fit
PRISM_R4 = 2e-4                     # |s2|, |s4| at most

# encoders (``encoders``)
JOINT_OFFSET_RANGE_NS = (500_000, 3_000_000)
JOINT_GAIN_ERROR_RANGE = (0.001, 0.003)
ECCENTRICITY_RANGE_RAD = (0.002 * DEG, 0.01 * DEG)
BACKLASH_RANGE_RAD = (0.002 * DEG, 0.006 * DEG)

# background (``background``)
GLINTS_RANGE = (6, 12)
HOT_PIXELS_RANGE = (20, 60)
HOT_PIXEL_DN = (30, 200)
STUCK_PIXELS_RANGE = (1, 5)

# calibration sweeps
SWEEP_PAN_RAD_S = (0.15, 0.6)
SWEEP_TILT_RAD_S = (0.1, 0.4)


# -- realism ---------------------------------------------------------------------

@dataclass(frozen=True)
class Realism:
    """Which departures of real hardware the studio has (all by default).

    Attributes
    ----------
    blobs : bool
        Markers as blurred flat-top disks with shot noise; else Gaussian blobs.
    blur : bool
        Motion blur over each camera's exposure; else instantaneous frames.
    lens : bool
        A 12-term lens (rational and thin-prism terms); else a 5-term one.
    encoders : bool
        Encoder time offset, gain, eccentricity and backlash; else ideal encoders.
    background : bool
        Glints, hot and stuck pixels and a varying background level; else a flat one.
    """

    blobs: bool = True
    blur: bool = True
    lens: bool = True
    encoders: bool = True
    background: bool = True

    @classmethod
    def ideal(cls) -> "Realism":
        """Every departure off: the ideal studio."""
        return cls(blobs=False, blur=False, lens=False, encoders=False, background=False)

    def to_dict(self) -> dict:
        return {f.name: bool(getattr(self, f.name)) for f in fields(self)}


# -- the studio ------------------------------------------------------------------

@dataclass(frozen=True)
class CameraHardware:
    """What a camera does that its rig entry cannot say (in effect with the studio's realism).

    Attributes
    ----------
    exposure_s : float
        Exposure time, centred on each frame's stamp; 0 without motion blur.
    psf_sigma_px : float
        Sigma of the optics' Gaussian blur.
    gain_dn_per_e : float
        DN per photo-electron (shot noise); 0 with the ideal blobs.
    read_noise_dn : float
    backlash_rad : tuple of float
        Pan and tilt backlash (full width); the reading lags by half of it.
    defects : PixelDefects or None
        Hot and stuck pixels.
    background : BackgroundParams or None
        The varying background level; None: flat at ``BACKGROUND_DN``.
    """

    exposure_s: float
    psf_sigma_px: float
    gain_dn_per_e: float
    read_noise_dn: float
    backlash_rad: tuple[float, float]
    defects: Optional[PixelDefects]
    background: Optional[BackgroundParams]

    def to_dict(self) -> dict:
        empty = {"rows": [], "cols": [], "values": [], "stuck": []}
        return {
            "exposure_s": float(self.exposure_s),
            "psf_sigma_px": float(self.psf_sigma_px),
            "gain_dn_per_e": float(self.gain_dn_per_e),
            "read_noise_dn": float(self.read_noise_dn),
            "backlash_rad": [float(b) for b in self.backlash_rad],
            "pixel_defects": self.defects.to_dict() if self.defects is not None else empty,
            "background": self.background.to_dict() if self.background is not None else {"level_dn": BACKGROUND_DN},
        }


@dataclass(frozen=True)
class Studio:
    """The room: the true and nominal rigs, joint ranges, control points, the hardware's truth."""

    true_rig: Rig
    nominal_rig: Rig
    control_ids: tuple[str, ...]
    control_points_world: np.ndarray      # (n, 3)
    pan_range_rad: tuple[float, float] = PAN_RANGE_RAD
    tilt_range_rad: tuple[float, float] = TILT_RANGE_RAD
    realism: Realism = Realism.ideal()
    hardware: tuple[CameraHardware, ...] = ()
    glints_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))   # (m, 3)
    glint_diameter_m: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (m,)
    glint_surface_dn: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (m,)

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


def _twelve_term_lens(dist5: np.ndarray, rng: np.random.Generator) -> list[float]:
    """A 12-term lens equal to the 5-term ``dist5`` up to r**6, plus a thin prism.

    The rational denominator ``1 + k4 r2 + k5 r4 + k6 r6`` comes with a numerator
    that is ``dist5``'s radial polynomial times it, cut after r**6, so the radial
    profile departs only from r**8 on; the prism ``(s1, s3)`` has a random
    direction and a size in ``PRISM_RANGE`` (most of the departure from the best
    5-term fit), ``s2, s4`` are small.
    """
    k1, k2, p1, p2, k3 = (float(d) for d in dist5)
    k4, k5, k6 = (rng.uniform(-a, a) for a in RATIONAL_RANGE)
    size, direction = rng.uniform(*PRISM_RANGE), rng.uniform(0.0, 2 * math.pi)
    s2, s4 = rng.uniform(-PRISM_R4, PRISM_R4, 2)
    return [k1 + k4, k2 + k1 * k4 + k5, p1, p2, k3 + k2 * k4 + k1 * k5 + k6, k4, k5, k6,
            size * math.cos(direction), float(s2), size * math.sin(direction), float(s4)]


def _true_camera(nominal: RigCamera, rng: np.random.Generator, realism: Realism, seed: int,
                 index: int) -> RigCamera:
    st = nominal.stage
    pan_axis = Axis(_tilted(st.pan_axis.direction, rng, 1.0 * DEG),
                    st.pan_axis.point + np.append(rng.normal(0, 0.01, 2), 0.0))
    tilt_axis = Axis(_tilted(st.tilt_axis.direction, rng, 1.0 * DEG),
                     st.tilt_axis.point + rng.normal(0, 0.008, 3))
    R_home = _random_rotation(rng, 3.0 * DEG) @ st.R_world_cam_home
    t_home = st.t_world_cam_home + rng.uniform(-0.03, 0.03, 3)
    fx = NOMINAL_FOCAL_PX * (1 + rng.uniform(-0.03, 0.03))
    fy = fx * (1 + rng.normal(0, 0.002))
    cx = nominal.intrinsics.cx + rng.uniform(-4, 4)
    cy = nominal.intrinsics.cy + rng.uniform(-4, 4)
    dist = [rng.uniform(-0.22, -0.08), rng.uniform(0.0, 0.12), rng.normal(0, 5e-4),
            rng.normal(0, 5e-4), rng.uniform(-0.02, 0.02)]
    if realism.lens:
        dist = _twelve_term_lens(np.array(dist), np.random.default_rng([seed, 11, index]))
    changes = {}
    if realism.encoders:
        enc = np.random.default_rng([seed, 12, index])
        gains = 1.0 + _signs(enc, 2) * enc.uniform(*JOINT_GAIN_ERROR_RANGE, 2)
        harmonics = {}
        for joint in ("pan", "tilt"):
            amplitude, phase = enc.uniform(*ECCENTRICITY_RANGE_RAD), enc.uniform(0.0, 2 * math.pi)
            harmonics[joint] = ((1, amplitude * math.cos(phase), amplitude * math.sin(phase)),)
        changes = {"joint_scale": (float(gains[0]), float(gains[1])),
                   "joint_time_offset_ns": int(enc.integers(*JOINT_OFFSET_RANGE_NS, endpoint=True)),
                   "joint_harmonics": harmonics}
    return nominal.replace(intrinsics=Intrinsics(fx, fy, cx, cy, dist),
                           stage=PanTilt(pan_axis, tilt_axis, R_home, t_home), **changes)


def _signs(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random signs, +1 or -1."""
    return np.where(rng.random(n) < 0.5, -1.0, 1.0)


def _hardware(cam: RigCamera, realism: Realism, seed: int, index: int) -> CameraHardware:
    """A camera's hardware truth: its own random streams, so each switch leaves the others alone."""
    optics = np.random.default_rng([seed, 13, index])
    exposure, psf = optics.uniform(*EXPOSURE_RANGE_S), optics.uniform(*PSF_SIGMA_RANGE_PX)
    backlash = np.random.default_rng([seed, 14, index]).uniform(*BACKLASH_RANGE_RAD, 2)
    defects = background = None
    if realism.background:
        bg = np.random.default_rng([seed, 15, index])
        n_hot = int(bg.integers(HOT_PIXELS_RANGE[0], HOT_PIXELS_RANGE[1], endpoint=True))
        n_stuck = int(bg.integers(STUCK_PIXELS_RANGE[0], STUCK_PIXELS_RANGE[1], endpoint=True))
        defects = PixelDefects.random(bg, (cam.height, cam.width), n_hot, n_stuck, hot_dn=HOT_PIXEL_DN)
        background = BackgroundParams.random(bg)
    return CameraHardware(
        exposure_s=float(exposure) if realism.blur else 0.0,
        psf_sigma_px=float(psf) if realism.blobs else PSF_SIGMA_PX,
        gain_dn_per_e=GAIN_DN_PER_E if realism.blobs else 0.0,
        read_noise_dn=READ_NOISE_DN,
        backlash_rad=(float(backlash[0]), float(backlash[1])) if realism.encoders else (0.0, 0.0),
        defects=defects,
        background=background,
    )


def _glints(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bright things fixed in the room: lamps on the walls, fittings near the ceiling, on stands.

    Returns positions (m, 3), diameters (m,) and surface brightness (m,), DN.
    """
    hx, hy = ROOM_HALF_M
    n = int(rng.integers(GLINTS_RANGE[0], GLINTS_RANGE[1], endpoint=True))
    n_lamps = max(3, n // 2)
    n_stands = max(1, (n - n_lamps) // 2)
    n_ceiling = n - n_lamps - n_stands
    points = []
    for _ in range(n_lamps):                     # on a wall, 2-2.6 m up
        wall = rng.integers(4)
        along = rng.uniform(-0.85, 0.85)
        x, y = [(along * hx, -hy), (along * hx, hy), (-hx, along * hy), (hx, along * hy)][wall]
        points.append([x, y, rng.uniform(2.0, 2.6)])
    for _ in range(n_ceiling):                   # sprinkler heads, brackets
        points.append([rng.uniform(-0.9, 0.9) * hx, rng.uniform(-0.9, 0.9) * hy, rng.uniform(2.7, 2.9)])
    for _ in range(n_stands):                    # the top of a light stand near a wall
        angle = rng.uniform(0.0, 2 * math.pi)
        points.append([0.85 * hx * math.cos(angle), 0.85 * hy * math.sin(angle), rng.uniform(1.6, 2.2)])
    diameter = rng.uniform(0.008, 0.03, n)
    surface = rng.uniform(1500.0, 5000.0, n)
    return np.array(points), diameter, surface


def make_studio(seed: int = 0, n_cameras: int = 6, realism: Realism = Realism()) -> Studio:
    """The studio for ``seed``: true and nominal rigs, control points, the hardware's truth.

    Parameters
    ----------
    seed : int
        The studio depends on this and ``realism`` alone; the parts the switches
        leave alone are the same for any switches (each departure draws from its
        own random stream), and with ``Realism.ideal()`` the studio is the ideal
        one of earlier versions.
    n_cameras : int
        Stages on the ceiling, at most 6 (four corners, two mid-sides).
    realism : Realism
        The departures of real hardware.
    """
    if not 1 <= n_cameras <= 6:
        raise ValueError(f"Expected 1 to 6 cameras, got {n_cameras}.")
    rng = np.random.default_rng([seed, 1])
    hx, hy = ROOM_HALF_M[0] - 0.2, ROOM_HALF_M[1] - 0.2
    mounts = np.array([[-hx, -hy], [hx, hy], [hx, -hy], [-hx, hy], [0.0, -hy], [0.0, hy]])[:n_cameras]
    nominal = [_nominal_camera(i, np.array([x, y, CEILING_M])) for i, (x, y) in enumerate(mounts)]
    true = [_true_camera(cam, rng, realism, seed, i) for i, cam in enumerate(nominal)]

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
    hardware = tuple(_hardware(cam, realism, seed, i) for i, cam in enumerate(true))
    extra = {}
    if realism.background:
        glints, diameter, surface = _glints(np.random.default_rng([seed, 16]))
        extra = {"glints_world": glints, "glint_diameter_m": diameter, "glint_surface_dn": surface}
    return Studio(Rig(tuple(true)), Rig(tuple(nominal)), ids, points, realism=realism, hardware=hardware,
                  **extra)


def lens_departure_px(cam: RigCamera, n: int = 41) -> dict:
    """How far a camera's lens departs from the best 5-term lens.

    Fits a pinhole with OpenCV's 5 terms (fx, fy, cx, cy, k1, k2, p1, p2, k3; least
    squares over a grid of ``n x n`` pixels covering the image) to the camera's
    projection and measures what is left.

    Returns
    -------
    dict
        ``corners_px``: the residual (px) at the four corner pixels (top left,
        top right, bottom left, bottom right); ``max_px`` and ``rms_px`` over the
        grid; ``fit``: the fitted 5-term :class:`Intrinsics`.
    """
    from scipy.optimize import least_squares

    intr = cam.intrinsics
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, n), np.linspace(0, cam.height - 1, n))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    rays = _camera.unproject(uv, intr)
    xy = rays[:, :2] / rays[:, 2:]

    def model(p):
        d = _camera.distort(xy, p[4:])
        return np.stack([p[0] * d[:, 0] + p[2], p[1] * d[:, 1] + p[3]], axis=1)

    p0 = np.concatenate([[intr.fx, intr.fy, intr.cx, intr.cy], intr.dist[:5]])
    fit = least_squares(lambda p: (model(p) - uv).ravel(), p0, method="lm", x_scale="jac")
    residual = np.linalg.norm(model(fit.x) - uv, axis=1)
    corner_index = [0, n - 1, n * (n - 1), n * n - 1]
    return {"corners_px": residual[corner_index].tolist(), "max_px": float(residual.max()),
            "rms_px": float(np.sqrt(np.mean(residual ** 2))),
            "fit": Intrinsics(*fit.x[:4], dist=fit.x[4:])}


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

    def _speed(self, t_s: np.ndarray) -> np.ndarray:
        wx, wy = 2 * math.pi / self.period_x_s, 2 * math.pi / self.period_y_s
        ax, ay = WALK_HALF_M
        return np.hypot(ax * wx * np.cos(wx * t_s + self.phase_x), ay * wy * np.cos(wy * t_s + self.phase_y))

    def root(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Floor position (n, 2), heading (n,) and walked distance (n,) at times t_s."""
        xy, heading = self._place(t_s)
        # the distance walked: integral of the speed (closed form is elliptic; use a fine sum)
        grid = np.linspace(0.0, max(float(np.max(t_s)), 1e-3), 4000)
        sp = self._speed(grid)
        dist = np.concatenate([[0.0], np.cumsum(0.5 * (sp[1:] + sp[:-1]) * np.diff(grid))])
        return xy, heading, np.interp(t_s, grid, dist)

    def _place(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        wx, wy = 2 * math.pi / self.period_x_s, 2 * math.pi / self.period_y_s
        ax, ay = WALK_HALF_M
        x = ax * np.sin(wx * t_s + self.phase_x)
        y = ay * np.sin(wy * t_s + self.phase_y)
        vx = ax * wx * np.cos(wx * t_s + self.phase_x)
        vy = ay * wy * np.cos(wy * t_s + self.phase_y)
        return np.stack([x, y], axis=1), np.arctan2(vy, vx)

    def distance_alone(self, t_s: np.ndarray) -> np.ndarray:
        """The walked distance at each time as :meth:`root` gives it for that time alone, shape (n,)."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        out = np.empty(len(t_s))
        for start in range(0, len(t_s), 256):            # rows of 4000: bounded memory
            t = t_s[start:start + 256]
            grid = np.linspace(0.0, np.maximum(t, 1e-3), 4000, axis=-1)
            sp = self._speed(grid)
            total = np.cumsum(0.5 * (sp[:, 1:] + sp[:, :-1]) * np.diff(grid, axis=-1), axis=-1)[:, -1]
            out[start:start + len(t)] = total
            for i in np.flatnonzero(t < 1e-3):           # before the grid's end: interpolate on it
                out[start + i] = self.root(t[i:i + 1])[2][0]
        return out

    def markers(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Marker positions and outward normals in the world frame.

        Returns
        -------
        markers_world : ndarray, shape (n, 33, 3)
        normals_world : ndarray, shape (n, 33, 3)
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        xy, heading, dist = self.root(t_s)
        return self._body(xy, heading, dist)

    def markers_near(self, t_s: np.ndarray, delta_s: np.ndarray,
                     distance_m: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`markers` at ``t_s + delta_s``, each as if asked at ``t_s`` alone, then moved on.

        The walked distance is :meth:`distance_alone` at ``t_s`` (or
        ``distance_m``, its value) plus the distance over ``delta_s`` (a midpoint
        rule: exact to ~1e-11 m over milliseconds), so ``delta_s = 0`` gives
        exactly ``markers([t])``.

        Parameters
        ----------
        t_s, delta_s : ndarray, shape (n,)
        distance_m : ndarray, shape (n,), optional
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        delta_s = np.broadcast_to(np.asarray(delta_s, dtype=float), t_s.shape)
        if distance_m is None:
            base, inverse = np.unique(t_s, return_inverse=True)
            distance_m = self.distance_alone(base)[inverse]
        dist = np.array(distance_m, dtype=float)
        at = t_s
        moved = delta_s != 0
        if np.any(moved):
            dist[moved] += delta_s[moved] * self._speed(t_s[moved] + 0.5 * delta_s[moved])
            at = t_s + delta_s
        xy, heading = self._place(at)
        return self._body(xy, heading, dist)

    def _body(self, xy: np.ndarray, heading: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gait = 2 * math.pi * dist / self.stride_m
        pos = np.broadcast_to(_BODY_POS, (len(dist),) + _BODY_POS.shape).copy()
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


# -- encoders --------------------------------------------------------------------

def encoder_readings(angle_rad, scale: float = 1.0, harmonics=(), iterations: int = 6) -> np.ndarray:
    """The encoder readings of true joint angles: the inverse of :func:`pantilt.encoder_angle`.

    Newton's method on ``scale * r + sum_k (c_k cos(k r) + s_k sin(k r)) = angle``
    (quadratic convergence from ``angle / scale``; six steps reach rounding).

    Parameters
    ----------
    angle_rad : ndarray, shape (...)
    scale : float
    harmonics : sequence of (k, c_k, s_k)

    Returns
    -------
    ndarray, shape (...)
        Readings ``r``, radians.
    """
    angle = np.asarray(angle_rad, dtype=float)
    reading = angle / scale
    if not harmonics:
        return reading
    for _ in range(iterations):
        reading = reading - ((encoder_angle(reading, scale, harmonics) - angle)
                             / encoder_angle_derivative(reading, scale, harmonics))
    return reading


@njit(cache=True, nogil=True)
def _backlash(reading, half_width):
    """The play operator: the output follows ``reading`` with a lag of up to ``half_width``.

    Moving one way, the output trails the input by ``half_width``; on a reversal
    it stays put until the input has crossed the dead band.
    """
    out = np.empty_like(reading)
    held = reading[0]
    for i in range(len(reading)):
        held = min(max(held, reading[i] - half_width), reading[i] + half_width)
        out[i] = held
    return out


# -- images ----------------------------------------------------------------------

def render_blobs(image: np.ndarray, uv_px: np.ndarray, sigma_px: np.ndarray, peak_dn: np.ndarray) -> None:
    """Add pixel-integrated Gaussian blobs to a float image, in place (the ideal markers).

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


def _render_blob_paths(image: np.ndarray, paths_px: np.ndarray, sigma_px: np.ndarray, peak_dn: np.ndarray) -> None:
    """Gaussian blobs along paths (n, k, 2): the mean of the k blobs."""
    n, k = paths_px.shape[:2]
    if k == 1:
        render_blobs(image, paths_px[:, 0], sigma_px, peak_dn)
    else:
        render_blobs(image, paths_px.reshape(-1, 2), np.repeat(sigma_px, k), np.repeat(peak_dn / k, k))


def _blob_sigma(diameter_m: float, depth_m: np.ndarray, focal_px: float) -> np.ndarray:
    radius_px = 0.5 * diameter_m * focal_px / depth_m
    return np.sqrt((0.5 * radius_px) ** 2 + PSF_SIGMA_PX ** 2)


@dataclass(frozen=True)
class _Shown:
    """The points a frame shows: which, their centres over the exposure, their depths."""

    index: np.ndarray       # (n,) into the session's points
    uv_px: np.ndarray       # (n, k, 2): the centre at k equally spaced instants of the exposure
    depth_m: np.ndarray     # (n,) at the stamp


_NOTHING = _Shown(np.zeros(0, dtype=np.int64), np.zeros((0, 1, 2)), np.zeros(0))


class _Background:
    """A camera's background level over a session: :func:`imaging.background_field`, made
    once as its still part and its glow, whose brightness alone drifts (the formula of
    :class:`imaging.BackgroundParams`), so a frame costs one multiply-add."""

    def __init__(self, cam: RigCamera, params: Optional[BackgroundParams]):
        self.params = params
        if params is not None:
            shape = (cam.height, cam.width)
            self.still = background_field(shape, 0.0, replace(params, glow_dn=0.0))
            self.glow = background_field(shape, 0.0, replace(params, level_dn=0.0, drift=0.0, glow_dn=1.0))

    def at(self, t_s: float):
        """The level at ``t_s``: ``BACKGROUND_DN`` when flat, else an (h, w) float32 array."""
        p = self.params
        if p is None:
            return BACKGROUND_DN
        glow = p.glow_dn * (1.0 + p.drift * math.sin(2.0 * math.pi * t_s / p.drift_period_s + p.drift_phase_rad))
        out = self.glow * np.float32(glow)
        out += self.still
        return out


def _render_frame(rng: np.random.Generator, cam: RigCamera, hw: CameraHardware, blobs: bool, background_dn,
                  markers: _Shown, marker_diameter_m: float, reflectivity: np.ndarray,
                  glints: _Shown = _NOTHING, glint_diameter_m: np.ndarray = np.zeros(0),
                  glint_surface_dn: np.ndarray = np.zeros(0)) -> np.ndarray:
    """One mono8 frame of ``cam``: markers, glints, an occasional spurious reflection, noise, defects.

    ``background_dn`` is the background level, a number or an (h, w) array.
    """
    h, w = cam.height, cam.width
    fx = cam.intrinsics.fx
    if blobs:
        signal = np.zeros((h, w), dtype=np.float32)
        if len(markers.index):
            depth = markers.depth_m
            render_disks(signal, markers.uv_px, 0.5 * marker_diameter_m * fx / depth,
                         SURFACE_DN_AT_1M * reflectivity[markers.index] / depth ** 2, hw.psf_sigma_px,
                         halo_fraction=HALO_FRACTION, halo_sigma_px=HALO_SIGMA_PX)
        if len(glints.index):
            render_disks(signal, glints.uv_px, 0.5 * glint_diameter_m[glints.index] * fx / glints.depth_m,
                         glint_surface_dn[glints.index], hw.psf_sigma_px,
                         halo_fraction=HALO_FRACTION, halo_sigma_px=HALO_SIGMA_PX)
        if rng.random() < SPURIOUS_PER_FRAME:
            n = rng.integers(1, 3)
            uv = np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], axis=1)
            render_disks(signal, uv, rng.uniform(0.5, 1.5, n), rng.uniform(150, 600, n), hw.psf_sigma_px)
        image = expose(signal, rng, read_noise_dn=hw.read_noise_dn, gain_dn_per_e=hw.gain_dn_per_e,
                       background_dn=background_dn)
    else:
        image = rng.standard_normal((h, w), dtype=np.float32)
        image *= READ_NOISE_DN
        image += background_dn
        if len(markers.index):
            depth = markers.depth_m
            sigma = _blob_sigma(marker_diameter_m, depth, fx)
            peak = np.clip(230.0 * (4.0 / depth) ** 0.5, 120, 250) * rng.uniform(0.85, 1.0, len(depth))
            _render_blob_paths(image, markers.uv_px, sigma, peak)
        if len(glints.index):
            depth = glints.depth_m
            sigma = np.sqrt((0.25 * glint_diameter_m[glints.index] * fx / depth) ** 2 + PSF_SIGMA_PX ** 2)
            _render_blob_paths(image, glints.uv_px, sigma, np.clip(glint_surface_dn[glints.index] / 10, 120, 250))
        if rng.random() < SPURIOUS_PER_FRAME:
            n = rng.integers(1, 3)
            uv = np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], axis=1)
            render_blobs(image, uv, rng.uniform(0.8, 2.5, n), rng.uniform(60, 240, n))
        np.clip(image, 0, 255, out=image)
        image = np.rint(image).astype(np.uint8)
    if hw.defects is not None:
        hw.defects.apply(image)
    return image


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


# positions(t_ns (N,), delta_ns (N,)) -> (points_world (N, m, 3), normals_world (N, m, 3) or None):
# the points at t + delta
PositionsFn = Callable[[np.ndarray, np.ndarray], tuple]


def _still(points_world: np.ndarray) -> PositionsFn:
    def positions(t_ns, delta_ns):
        return np.broadcast_to(points_world, (len(t_ns),) + points_world.shape), None
    return positions


class _Views:
    """What each camera shows in a session's frames, computed for a chunk of time steps at once.

    For every frame: the points in view at its stamp (in front, in the lens's
    field, inside the image ``margin_px`` beyond its border, facing the camera
    when the points have normals), each one's depth, and its centre at ``k``
    instants over the camera's exposure (``k`` from the longest path in the
    frame, one instant per ``BLUR_STEP_PX``, 1 to ``MAX_BLUR_SAMPLES``), each
    projected with the true angles at its instant.
    """

    CHUNK_STEPS = 64

    def __init__(self, rig: Rig, hardware: tuple[CameraHardware, ...], frame_ns: np.ndarray, angles_at,
                 positions: PositionsFn, margin_px: float = -3.0):
        self.cams = list(rig)
        self.exposure_ns = [int(round(hw.exposure_s * 1e9)) for hw in hardware]
        self.field_radius = [cam.field_radius() for cam in self.cams]
        self.frame_ns = frame_ns
        self.angles_at = angles_at
        self.positions = positions
        self.margin_px = margin_px
        self._start = -self.CHUNK_STEPS - 1
        self._chunk: list[list[_Shown]] = []

    def __call__(self, step: int, c: int) -> _Shown:
        if not self._start <= step < self._start + self.CHUNK_STEPS:
            self._start = step - step % self.CHUNK_STEPS
            stop = min(self._start + self.CHUNK_STEPS, len(self.frame_ns))
            self._chunk = [self._frames(j, self.frame_ns[self._start:stop, j]) for j in range(len(self.cams))]
        return self._chunk[c][step - self._start]

    def _project(self, c: int, t_ns: np.ndarray, delta_ns: np.ndarray):
        cam = self.cams[c]
        points, normals = self.positions(t_ns, delta_ns)
        angles = self.angles_at(t_ns + delta_ns, (2 * c, 2 * c + 1))
        R, t = cam.stage.cam_from_world(angles[:, 0], angles[:, 1])
        points_cam = np.einsum("nij,nmj->nmi", R, points) + t[:, None, :]
        return _camera.project(points_cam, cam.intrinsics), points_cam, points, normals, angles

    def _frames(self, c: int, t_ns: np.ndarray) -> list[_Shown]:
        cam, n = self.cams[c], len(t_ns)
        uv, points_cam, points, normals, angles = self._project(c, t_ns, np.zeros(n, dtype=np.int64))
        z = points_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            radius = np.hypot(points_cam[..., 0], points_cam[..., 1]) / z
        seen = (z > 0) & (radius < self.field_radius[c]) & cam.in_image(uv, self.margin_px)
        if normals is not None:
            _, centre = cam.world_from_cam(angles[:, 0], angles[:, 1])
            seen &= np.einsum("nmi,nmi->nm", centre[:, None, :] - points, normals) > 0
        exposure = self.exposure_ns[c]
        k = np.ones(n, dtype=np.int64)
        if exposure > 0:
            half = np.full(n, exposure // 2, dtype=np.int64)
            uv_start = self._project(c, t_ns, -half)[0]
            uv_end = self._project(c, t_ns, half)[0]
            length = np.linalg.norm(uv - uv_start, axis=-1) + np.linalg.norm(uv_end - uv, axis=-1)
            length = np.where(seen, np.nan_to_num(length, nan=0.0), 0.0).max(axis=1, initial=0.0)
            k = np.clip(np.ceil(length / BLUR_STEP_PX), 1, MAX_BLUR_SAMPLES).astype(np.int64)
        paths = {}
        moving = np.flatnonzero(k > 1)
        if len(moving):
            counts = k[moving]
            first = np.cumsum(counts) - counts
            j = np.arange(counts.sum()) - np.repeat(first, counts)
            kk = np.repeat(counts, counts)
            delta = np.rint(exposure * ((j + 0.5) / kk - 0.5)).astype(np.int64)
            uv_k = self._project(c, np.repeat(t_ns[moving], counts), delta)[0]       # (sum k, m, 2)
            for f, a, count in zip(moving, first, counts):
                paths[f] = uv_k[a:a + count]
        out = []
        for f in range(n):
            index = np.flatnonzero(seen[f])
            if not len(index):
                out.append(_NOTHING)
                continue
            path = paths[f][:, index].transpose(1, 0, 2) if f in paths else uv[f, index][:, None, :]
            out.append(_Shown(index, np.ascontiguousarray(path), z[f, index]))
        return out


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
    truth_json: Optional[Path] = None      # truth.json
    truth_angles: Optional[Path] = None    # truth_angles.csv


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


@dataclass(frozen=True)
class _Motion:
    """The stages' motion in a session: commands, joint states, the true angles."""

    cmd_ns: np.ndarray          # (n_cmd,)
    commands: np.ndarray        # (n_cmd, n_joints)
    meas_ns: np.ndarray         # (n_meas,)
    measured: np.ndarray        # (n_meas, n_joints): the encoders' readings
    grid_ns: np.ndarray         # (n_grid,): the servo's steps
    true: np.ndarray            # (n_grid, n_joints): true angles
    rate: np.ndarray            # (n_grid, n_joints): true angular rates, rad/s

    def angles_at(self, t_ns, joints=None) -> np.ndarray:
        """True angles at ``t_ns`` (n,) of ``joints`` (indices; all by default), shape (n, n_joints)."""
        return self._at(self.true, t_ns, joints)

    def rates_at(self, t_ns, joints=None) -> np.ndarray:
        return self._at(self.rate, t_ns, joints)

    def _at(self, table, t_ns, joints):
        t_ns = np.asarray(t_ns)
        joints = range(table.shape[1]) if joints is None else joints
        return np.stack([np.interp(t_ns, self.grid_ns, table[:, j]) for j in joints], axis=-1)


def _stage_motion(rig: Rig, command_fn, t_start_ns: int, t_end_ns: int, rng: np.random.Generator,
                  servo: Servo = Servo(), backlash_rad=None) -> _Motion:
    """Commands, true angles and encoder readings of every joint.

    ``command_fn(t_ns) -> (n, n_joints)`` gives the commanded angles at command
    ticks. ``backlash_rad`` (per camera, pan and tilt) switches the encoder
    model on: a joint state stamped ``s`` holds the reading of the angle at
    ``s - joint_time_offset_ns`` through the inverse of the rig's gains and
    harmonics, lagging by half the backlash; else the angle at ``s``.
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
    if backlash_rad is None:
        measured = np.stack([np.interp(meas_ns, grid_ns, true[:, j]) for j in range(n_joints)], axis=1)
    else:
        measured = np.empty((len(meas_ns), n_joints))
        for c, cam in enumerate(rig):
            instant_ns = meas_ns - cam.joint_time_offset_ns
            for j, joint in enumerate(("pan", "tilt")):
                angle = np.interp(instant_ns, grid_ns, true[:, 2 * c + j])
                reading = encoder_readings(angle, cam.joint_scale[j], cam.joint_harmonics[joint])
                measured[:, 2 * c + j] = _backlash(reading, 0.5 * backlash_rad[c][j])
    measured += rng.normal(0, JOINT_NOISE_RAD, measured.shape)
    rate = np.gradient(true, axis=0) * servo.rate_hz
    return _Motion(cmd_ns, commands, meas_ns, measured, grid_ns, true, rate)


def _write_session(path: Path, rig_true: Rig, kind: str, seed: int, frame_ns: np.ndarray,
                   render: Callable[[int, int], np.ndarray], motion: _Motion, attachments: dict,
                   progress: ProgressFn, compression: str) -> int:
    """Write frames, joint commands and joint states in receive-time order."""
    from .recording import RecordingWriter

    names = _joint_names(rig_true)
    n_steps, n_cams = frame_ns.shape
    cmd_ns, cmd = motion.cmd_ns, motion.commands
    meas_ns, meas = motion.meas_ns, motion.measured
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


def _truth_dict(studio: Studio, kind: str, seed: int, marker_diameter_m: float, reflectivity: np.ndarray,
               sweep: bool = False, sweep_knots: Optional[list] = None) -> dict:
    """What ``truth.json`` holds (the module's docstring lists the keys)."""
    cameras = {}
    for c, (cam, hw) in enumerate(zip(studio.true_rig, studio.hardware)):
        entry = hw.to_dict()
        entry["lens_departure_px"] = lens_departure_px(cam)["corners_px"] if studio.realism.lens else [0.0] * 4
        if sweep_knots is not None:
            entry["sweep_knots"] = {joint: [[round(float(t), 6), float(a)] for t, a in k]
                                    for joint, k in zip(("pan", "tilt"), sweep_knots[c])}
        cameras[cam.id] = entry
    return {
        "format": "mocaptools-simulation-truth",
        "version": 1,
        "kind": kind,
        "seed": int(seed),
        "realism": studio.realism.to_dict(),
        "sweep": bool(sweep),
        "marker_diameter_m": float(marker_diameter_m),
        "marker_reflectivity": [float(r) for r in reflectivity],
        "brightness": {"surface_dn_at_1m": SURFACE_DN_AT_1M if studio.realism.blobs else None,
                       "halo_fraction": HALO_FRACTION if studio.realism.blobs else 0.0,
                       "halo_sigma_px": HALO_SIGMA_PX},
        "glints_world": studio.glints_world.tolist(),
        "glint_diameter_m": studio.glint_diameter_m.tolist(),
        "glint_surface_dn": studio.glint_surface_dn.tolist(),
        "joint_noise_rad": JOINT_NOISE_RAD,
        "cameras": cameras,
    }


def _write_truth(out_dir: Path, truth: dict, rig: Rig, frame_ns: np.ndarray, motion: _Motion) -> tuple[Path, Path]:
    json_path, angles_path = out_dir / "truth.json", out_dir / "truth_angles.csv"
    with atomic_write(json_path) as stream:
        stream.write(json.dumps(truth, indent=1) + "\n")
    angles = motion.angles_at(frame_ns)        # (n_steps, n_cams, n_joints)
    rates = motion.rates_at(frame_ns)
    with atomic_write(angles_path, newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["step", "camera", "stamp_ns", "pan_rad", "tilt_rad", "pan_rate_rad_s", "tilt_rate_rad_s"])
        for k in range(len(frame_ns)):
            for c, cam in enumerate(rig):
                writer.writerow([k, cam.id, int(frame_ns[k, c]), repr(float(angles[k, c, 2 * c])),
                                 repr(float(angles[k, c, 2 * c + 1])), f"{rates[k, c, 2 * c]:.9g}",
                                 f"{rates[k, c, 2 * c + 1]:.9g}"])
    return json_path, angles_path


def _check_fps(fps: float) -> None:
    if not 0 < fps <= MAX_FPS:
        raise ValueError(f"Expected 0 < fps <= {MAX_FPS:g} (the cameras' top rate), got {fps:g}.")


def _with_exposure(studio: Studio, exposure_s: Optional[float]) -> Studio:
    """The studio with every camera's exposure set to ``exposure_s`` (None: as it is)."""
    if exposure_s is None:
        return studio
    if not studio.realism.blur:
        raise ValueError("An exposure time needs motion blur (Realism.blur); the ideal frames are instantaneous.")
    if not 0 < exposure_s <= 0.05:
        raise ValueError(f"Expected an exposure of 0 to 0.05 s, got {exposure_s:g}.")
    return replace(studio, hardware=tuple(replace(hw, exposure_s=float(exposure_s)) for hw in studio.hardware))


def calibration_grid(n_poses: int) -> tuple[np.ndarray, np.ndarray]:
    """Pan and tilt of a serpentine grid of about ``n_poses`` poses over the whole range.

    The rows are taken up over every other tilt, then down over the ones between,
    so that each joint comes to its poses from both sides (what shows the gears'
    play: from one side only, it is a constant the home pose takes up).
    """
    n_tilt = max(2, int(round(math.sqrt(n_poses / 1.8))))
    n_pan = max(2, n_poses // n_tilt)
    pans = np.linspace(*PAN_RANGE_RAD, n_pan)
    tilts = np.linspace(*TILT_RANGE_RAD, n_tilt)
    tilts = np.concatenate([tilts[0::2], tilts[1::2][::-1]])
    pan_seq, tilt_seq = [], []
    for i, tilt in enumerate(tilts):
        row = pans if i % 2 == 0 else pans[::-1]
        pan_seq.extend(row)
        tilt_seq.extend([tilt] * len(row))
    return np.array(pan_seq), np.array(tilt_seq)


def _sweep(n_cams: int, seconds: float, rng: np.random.Generator):
    """Commands of continuous sweeps: each joint runs from one random angle of 98 % of its
    range to another (at least 15 % of the range apart), each pass at its own constant
    speed (pan 0.15-0.6 rad/s, tilt 0.1-0.4 rad/s), so that the joints reverse and change
    speed every few seconds: what tells the encoders' time offset (an angle error growing
    with the speed) from a turn of the home pose (a constant) and from backlash (a constant
    per direction).

    Returns the command function and the passes' knots: per camera, per joint, an array
    (k, 2) of (seconds since ``EPOCH_NS``, angle rad); the command is linear between knots.
    """
    ranges = [(0.98 * PAN_RANGE_RAD[0], 0.98 * PAN_RANGE_RAD[1]), (0.98 * TILT_RANGE_RAD[0], 0.98 * TILT_RANGE_RAD[1])]
    knots = []
    for _ in range(n_cams):
        per_joint = []
        for (lo, hi), speeds in zip(ranges, (SWEEP_PAN_RAD_S, SWEEP_TILT_RAD_S)):
            t, angle = -1.0, rng.uniform(lo, hi)
            rows = [(t, angle)]
            while t < seconds + 1.0:
                target = rng.uniform(lo, hi)
                while abs(target - angle) < 0.15 * (hi - lo):
                    target = rng.uniform(lo, hi)
                t += abs(target - angle) / rng.uniform(*speeds)
                angle = target
                rows.append((t, angle))
            per_joint.append(np.array(rows))
        knots.append(per_joint)

    def commands(t_ns):
        t_s = (np.asarray(t_ns) - EPOCH_NS) / 1e9
        return np.stack([np.interp(t_s, k[:, 0], k[:, 1]) for cam in knots for k in cam], axis=1)

    return commands, knots


def _backlash_of(studio: Studio):
    return [hw.backlash_rad for hw in studio.hardware] if studio.realism.encoders else None


def _glint_views(studio: Studio, frame_ns: np.ndarray, motion: _Motion) -> Optional[_Views]:
    if not len(studio.glints_world):
        return None
    return _Views(studio.true_rig, studio.hardware, frame_ns, motion.angles_at, _still(studio.glints_world))


def simulate_calibration(out_dir, seed: int = 0, fps: float = 20.0, seconds: float = 22.5,
                         n_cameras: int = 6, dwell_s: float = 0.5, compression: str = "zstd",
                         progress: ProgressFn = None, *, realism: Realism = Realism(), sweep: bool = False,
                         exposure_s: Optional[float] = None) -> SessionFiles:
    """Simulate a calibration session into ``out_dir``.

    Every stage runs a serpentine grid over its whole range (``seconds / dwell_s``
    poses), moving from pose to pose as stage controllers do (a smooth
    point-to-point profile within ``MOVE_SPEED`` and ``MOVE_ACCELERATION``, not a step, which would make the servo
    overshoot and creep back within the gears' play) and holding each pose for
    the rest of ``dwell_s``; or with ``sweep`` sweeps
    continuously (passes between random angles at speeds of 0.1-0.6 rad/s,
    moving during nearly every exposure) for ``seconds``; the control points stay
    still. Writes ``calibration.mcap`` (nominal rig and control points attached),
    ``true_rig.json``, ``nominal_rig.json``, ``control_points.csv``, ``truth.json``
    and ``truth_angles.csv``.

    Parameters
    ----------
    realism : Realism
        The departures of real hardware (all by default).
    sweep : bool
        Sweep instead of holding poses.
    exposure_s : float, optional
        Every camera's exposure (motion blur), instead of its own 1-2 ms.
    """
    _check_fps(fps)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    studio = _with_exposure(make_studio(seed, n_cameras, realism), exposure_s)
    rng = np.random.default_rng([seed, 2])
    rig = studio.true_rig
    if sweep:
        n_poses = 0
    else:
        n_poses = max(4, int(seconds / dwell_s))
        pan_seq, tilt_seq = calibration_grid(n_poses)
        n_poses = len(pan_seq)
        seconds = n_poses * dwell_s
    step_ns, frame_ns = _timeline(seconds, fps, rng, len(rig))
    t0, t1 = int(step_ns[0]) - 50_000_000, int(step_ns[-1]) + 50_000_000
    # each camera runs the grid with its own small offset (stages are independent)
    offsets = rng.uniform(-0.05, 0.05, (len(rig), 2))

    def commands(t_ns):
        u = (t_ns - step_ns[0]) / (dwell_s * 1e9)
        k = np.clip(u.astype(int), 0, n_poses - 1)
        before = np.maximum(k - 1, 0)
        cols = []
        for c in range(len(rig)):
            for seq, offset, limits in ((pan_seq, offsets[c, 0], PAN_RANGE_RAD),
                                        (tilt_seq, offsets[c, 1], TILT_RANGE_RAD)):
                pose = np.clip(seq * 0.98 + offset, *limits)
                move = pose[k] - pose[before]
                # minimum jerk (at rest at both ends), within the controller's speed and acceleration
                duration = np.minimum(np.maximum(np.sqrt(5.774 * np.abs(move) / MOVE_ACCELERATION),
                                                 1.875 * np.abs(move) / MOVE_SPEED), 0.8 * dwell_s)
                s = np.clip((u - k) * dwell_s / np.maximum(duration, 1e-3), 0.0, 1.0)
                cols.append(pose[before] + move * s * s * s * (10.0 - 15.0 * s + 6.0 * s * s))
        return np.stack(cols, axis=1)

    knots = None
    if sweep:
        commands, knots = _sweep(len(rig), seconds, np.random.default_rng([seed, 2, 1]))
    motion = _stage_motion(rig, commands, t0, t1, rng, backlash_rad=_backlash_of(studio))
    points = studio.control_points_world
    cams = list(rig)
    diameter = CONTROL_MARKER_DIAMETER_M if realism.blobs else IDEAL_CONTROL_BLOB_DIAMETER_M
    reflectivity = np.random.default_rng([seed, 7]).uniform(*REFLECTIVITY_RANGE, len(points))
    views = _Views(rig, studio.hardware, frame_ns, motion.angles_at, _still(points))
    glint_views = _glint_views(studio, frame_ns, motion)

    backgrounds = [_Background(cam, hw.background) for cam, hw in zip(cams, studio.hardware)]

    def render(i, c):
        glints = glint_views(i, c) if glint_views is not None else _NOTHING
        return _render_frame(rng, cams[c], studio.hardware[c], realism.blobs,
                             backgrounds[c].at((frame_ns[i, c] - EPOCH_NS) / 1e9), views(i, c), diameter,
                             reflectivity, glints, studio.glint_diameter_m, studio.glint_surface_dn)

    true_path, nominal_path = _write_rigs(out_dir, studio)
    points_path = out_dir / "control_points.csv"
    with atomic_write(points_path) as stream:
        stream.write(studio.control_points_csv())
    truth = _truth_dict(studio, "calibration", seed, diameter, reflectivity, sweep, knots)
    truth_path, angles_path = _write_truth(out_dir, truth, rig, frame_ns, motion)
    attachments = {
        "rig.json": (studio.nominal_rig.to_json().encode(), "application/json"),
        "control_points.csv": (studio.control_points_csv().encode(), "text/csv"),
    }
    recording = out_dir / "calibration.mcap"
    n_frames = _write_session(recording, rig, "calibration", seed, frame_ns, render, motion, attachments,
                              progress, compression)
    log.info("calibration session: %d frames, %s, %.1f s", n_frames,
             "sweeping" if sweep else f"{n_poses} poses", seconds)
    return SessionFiles(recording, true_path, nominal_path, points_path, n_frames, len(step_ns), seconds,
                        {"n_poses": n_poses, "sweep": sweep, "realism": realism.to_dict()}, truth_path, angles_path)


def simulate_capture(out_dir, seed: int = 0, fps: float = MAX_FPS, seconds: float = 1.0,
                     fixed: bool = False, n_cameras: int = 6, start_s: Optional[float] = None,
                     compression: str = "zstd", progress: ProgressFn = None, *, realism: Realism = Realism(),
                     marker_diameter_m: Optional[float] = None, exposure_s: Optional[float] = None) -> SessionFiles:
    """Simulate a capture session into ``out_dir``.

    A subject walks a Lissajous path over the studio; the stages aim at the
    pelvis through the controller (nominal rig, 10 ms latency) and the servo, or
    stay at home with ``fixed``. Writes ``capture.mcap`` (nominal rig attached),
    ``true_rig.json``, ``nominal_rig.json``, ``truth_markers.csv`` (columns
    ``step, time_ns, marker, x, y, z, n_views``), ``truth.json`` and
    ``truth_angles.csv``.

    Parameters
    ----------
    realism : Realism
        The departures of real hardware (all by default).
    marker_diameter_m : float, optional
        The body markers' diameter; None: 14 mm (19 mm, the size the ideal
        Gaussian blobs are drawn for, without ``realism.blobs``). Large markers
        at close range make blobs that touch.
    exposure_s : float, optional
        Every camera's exposure (motion blur), instead of its own 1-2 ms.
    """
    _check_fps(fps)
    if marker_diameter_m is not None and not 0 < marker_diameter_m <= 0.2:
        raise ValueError(f"Expected a marker diameter of 0 to 0.2 m, got {marker_diameter_m:g}.")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    studio = _with_exposure(make_studio(seed, n_cameras, realism), exposure_s)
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

    motion = _stage_motion(rig, commands, t0, t1, rng, backlash_rad=_backlash_of(studio))
    cams = list(rig)
    n_markers = len(MARKER_NAMES)

    # truth at each time step: positions and how many cameras see each marker
    markers_step, normals_step = walk.markers(t_s(step_ns))
    angles_step = motion.angles_at(step_ns)
    n_views = np.zeros((len(step_ns), n_markers), dtype=int)
    for c, cam in enumerate(cams):
        n_views += _visible(cam, markers_step, angles_step[:, 2 * c], angles_step[:, 2 * c + 1], normals_step)

    if marker_diameter_m is None:
        marker_diameter_m = BODY_MARKER_DIAMETER_M if realism.blobs else IDEAL_BODY_BLOB_DIAMETER_M
    reflectivity = np.random.default_rng([seed, 6]).uniform(*REFLECTIVITY_RANGE, n_markers)

    distance_at: dict[int, float] = {}       # the walked distance at frame stamps, computed once

    def positions(t_ns, delta_ns):
        missing = np.unique(t_ns[[int(t) not in distance_at for t in t_ns]])
        if len(missing):
            distance_at.update(zip(missing.tolist(), walk.distance_alone(t_s(missing)).tolist()))
        distance = np.array([distance_at[int(t)] for t in t_ns])
        return walk.markers_near(t_s(t_ns), delta_ns / 1e9, distance)

    views = _Views(rig, studio.hardware, frame_ns, motion.angles_at, positions)
    glint_views = _glint_views(studio, frame_ns, motion)

    backgrounds = [_Background(cam, hw.background) for cam, hw in zip(cams, studio.hardware)]

    def render(i, c):
        glints = glint_views(i, c) if glint_views is not None else _NOTHING
        return _render_frame(rng, cams[c], studio.hardware[c], realism.blobs,
                             backgrounds[c].at((frame_ns[i, c] - EPOCH_NS) / 1e9), views(i, c), marker_diameter_m,
                             reflectivity, glints, studio.glint_diameter_m, studio.glint_surface_dn)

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
    truth = _truth_dict(studio, "capture", seed, marker_diameter_m, reflectivity)
    truth_json, angles_path = _write_truth(out_dir, truth, rig, frame_ns, motion)
    attachments = {"rig.json": (studio.nominal_rig.to_json().encode(), "application/json")}
    recording = out_dir / "capture.mcap"
    n_frames = _write_session(recording, rig, "capture", seed, frame_ns, render, motion, attachments,
                              progress, compression)
    log.info("capture session: %d frames, %.2f s, fixed=%s", n_frames, seconds, fixed)
    return SessionFiles(recording, true_path, nominal_path, truth_path, n_frames, len(step_ns), seconds,
                        {"fixed": fixed, "start_s": start_s, "visible_3plus": float(np.mean(n_views >= 3)),
                         "realism": realism.to_dict(), "marker_diameter_m": marker_diameter_m},
                        truth_json, angles_path)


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
