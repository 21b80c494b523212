"""The simulated studio: its rigs, control points, lamps and hardware, made from a seed.

This module owns the room and everything in it that stays put over a session:
the nominal (designed) rig of up to twelve stages (six on the ceiling, six more
lower on the walls), the true rig that departs from
it by build tolerances (and, with :class:`Realism`, a 12-term lens and the
encoders' gains, eccentricity and time offset), each camera's hardware truth
(:class:`CameraHardware`: exposure, optics, noise, backlash, pixel defects,
background), the surveyed control points, and the glints fixed in the room
(lamps on the walls, fittings near the ceiling, the tops of light stands). The
constants of the studio and of its cameras are here too.

Each departure draws from its own random stream of the seed, so a switch of
:class:`Realism` leaves the other parts of the studio alone.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np

from .. import camera
from ..camera import Intrinsics
from ..controlpoints import ControlPoints
from ..imaging import BackgroundParams, PixelDefects
from ..pantilt import Axis, PanTilt, rotation_matrix
from ..rig import Rig, RigCamera

__all__ = [
    "Realism", "CameraHardware", "Studio", "Glints", "LensDeparture", "make_studio", "lens_departure_px",
    "IMAGE_WIDTH", "IMAGE_HEIGHT", "MAX_FPS", "PAN_RANGE_RAD", "TILT_RANGE_RAD", "EPOCH_NS", "MAX_CAMERAS",
    "WALL_MOUNT_M", "stage_mounts",
]

IMAGE_WIDTH, IMAGE_HEIGHT = 512, 528
MAX_FPS = 262.0
PAN_RANGE_RAD = (-math.pi / 2, math.pi / 2)
TILT_RANGE_RAD = (-math.pi / 4, math.pi / 4)
NOMINAL_FOCAL_PX = 600.0
CEILING_M = 3.0
WALL_MOUNT_M = 2.4                  # the height of the second ring of stages (cameras 7 to 12)
MAX_CAMERAS = 12
ROOM_HALF_M = (5.0, 4.0)            # the room is 10 m x 8 m
EPOCH_NS = 1_700_000_000_000_000_000   # the instant every simulated session starts
BACKGROUND_DN = 12.0                # the flat background (``background`` off)
READ_NOISE_DN = 2.0
DEG = math.pi / 180

PSF_SIGMA_PX = 0.6                  # the ideal blobs' optical blur
PSF_SIGMA_RANGE_PX = (0.45, 0.65)   # the optics' blur (``blobs``)
GAIN_DN_PER_E = 0.08                # 12.5 electrons per DN (``blobs``)

# motion blur (``blur``)
EXPOSURE_RANGE_S = (0.001, 0.002)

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
        """The five switches by name, in field order (``truth.json``'s ``realism``)."""
        return {f.name: bool(getattr(self, f.name)) for f in fields(self)}


# -- the hardware's truth ------------------------------------------------------------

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
        Sigma of the Gaussian read noise, DN.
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
        """The camera's entry of ``truth.json`` (without its lens departure and sweep knots)."""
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
class Glints:
    """Bright things fixed in the room (``background``): lamps, shiny fittings, light stands.

    Attributes
    ----------
    points_world : ndarray, shape (m, 3)
        Their positions in the world frame, metres.
    diameter_m : ndarray, shape (m,)
        Each one's diameter, metres (imaged as a disk of that size).
    surface_dn : ndarray, shape (m,)
        Each one's surface brightness, DN, whatever its distance.
    """

    points_world: np.ndarray
    diameter_m: np.ndarray
    surface_dn: np.ndarray

    @classmethod
    def none(cls) -> "Glints":
        """No glints (the studio without ``background``)."""
        return cls(np.zeros((0, 3)), np.zeros(0), np.zeros(0))


@dataclass(frozen=True)
class Studio:
    """The room: the true and nominal rigs, joint ranges, control points, the hardware's truth.

    Attributes
    ----------
    true_rig, nominal_rig : Rig
        The studio as built and as designed (what the controllers aim with).
    control_ids : tuple of str
        The control points' ids, ``F00..`` on the floor, ``S00..`` on stands.
    control_points_world : ndarray, shape (n, 3)
        The control points in the world frame, metres.
    pan_range_rad, tilt_range_rad : tuple of float
        The joints' ranges.
    realism : Realism
        The departures of real hardware the studio has.
    hardware : tuple of CameraHardware
        Per camera of ``true_rig``, in order.
    glints_world : ndarray, shape (m, 3)
        Glints fixed in the room (:class:`Glints`), metres; none without ``background``.
    glint_diameter_m, glint_surface_dn : ndarray, shape (m,)
        Their diameters (metres) and surface brightness (DN).
    """

    true_rig: Rig
    nominal_rig: Rig
    control_ids: tuple[str, ...]
    control_points_world: np.ndarray
    pan_range_rad: tuple[float, float] = PAN_RANGE_RAD
    tilt_range_rad: tuple[float, float] = TILT_RANGE_RAD
    realism: Realism = Realism.ideal()
    hardware: tuple[CameraHardware, ...] = ()
    glints_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    glint_diameter_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    glint_surface_dn: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def glints(self) -> Glints:
        """The glints as one record."""
        return Glints(self.glints_world, self.glint_diameter_m, self.glint_surface_dn)

    def control_points_csv(self) -> str:
        """The control points as ``control_points.csv`` holds them (``id,x,y,z``, metres)."""
        out = io.StringIO()
        out.write("id,x,y,z\n")
        for cid, (x, y, z) in zip(self.control_ids, self.control_points_world):
            out.write(f"{cid},{x:.6f},{y:.6f},{z:.6f}\n")
        return out.getvalue()


# -- the rigs ----------------------------------------------------------------------

def _R_world_cam_looking_along(forward_world: np.ndarray) -> np.ndarray:
    """R_world_cam of an upright camera looking along ``forward_world`` (x right, y down)."""
    z = forward_world / np.linalg.norm(forward_world)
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
    """A rotation about a random axis by a random angle up to ``max_rad``."""
    return rotation_matrix(rng.standard_normal(3), rng.uniform(0.0, max_rad))


def _nominal_camera(index: int, mount_world: np.ndarray) -> RigCamera:
    """The designed camera ``cam{index + 1}`` hung at ``mount_world``, looking at the room's middle at home."""
    cam_id = f"cam{index + 1}"
    aim_point = np.array([0.0, 0.0, 0.9])
    pan_point = mount_world.copy()
    tilt_point = mount_world + np.array([0.0, 0.0, -0.08])
    R_world_cam_home = _R_world_cam_looking_along(aim_point - tilt_point)
    t_world_cam_home = tilt_point + 0.06 * R_world_cam_home[:, 2] + 0.02 * R_world_cam_home[:, 1]
    stage = PanTilt(
        pan_axis=Axis(np.array([0.0, 0.0, 1.0]), pan_point),
        tilt_axis=Axis(R_world_cam_home[:, 0].copy(), tilt_point),
        R_world_cam_home=R_world_cam_home,
        t_world_cam_home=t_world_cam_home,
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


def _signs(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random signs, +1 or -1."""
    return np.where(rng.random(n) < 0.5, -1.0, 1.0)


def _encoder_truth(seed: int, index: int) -> dict:
    """The true encoder model of camera ``index`` (``encoders``): the rig entry's joint fields."""
    enc = np.random.default_rng([seed, 12, index])
    gains = 1.0 + _signs(enc, 2) * enc.uniform(*JOINT_GAIN_ERROR_RANGE, 2)
    harmonics = {}
    for joint in ("pan", "tilt"):
        amplitude, phase = enc.uniform(*ECCENTRICITY_RANGE_RAD), enc.uniform(0.0, 2 * math.pi)
        harmonics[joint] = ((1, amplitude * math.cos(phase), amplitude * math.sin(phase)),)
    return {"joint_scale": (float(gains[0]), float(gains[1])),
            "joint_time_offset_ns": int(enc.integers(*JOINT_OFFSET_RANGE_NS, endpoint=True)),
            "joint_harmonics": harmonics}


def _true_camera(nominal: RigCamera, rng: np.random.Generator, realism: Realism, seed: int,
                 index: int) -> RigCamera:
    """The camera as built: ``nominal`` moved by build tolerances drawn from ``rng``."""
    st = nominal.stage
    pan_axis = Axis(_tilted(st.pan_axis.direction, rng, 1.0 * DEG),
                    st.pan_axis.point + np.append(rng.normal(0, 0.01, 2), 0.0))
    tilt_axis = Axis(_tilted(st.tilt_axis.direction, rng, 1.0 * DEG),
                     st.tilt_axis.point + rng.normal(0, 0.008, 3))
    R_world_cam_home = _random_rotation(rng, 3.0 * DEG) @ st.R_world_cam_home
    t_world_cam_home = st.t_world_cam_home + rng.uniform(-0.03, 0.03, 3)
    fx = NOMINAL_FOCAL_PX * (1 + rng.uniform(-0.03, 0.03))
    fy = fx * (1 + rng.normal(0, 0.002))
    cx = nominal.intrinsics.cx + rng.uniform(-4, 4)
    cy = nominal.intrinsics.cy + rng.uniform(-4, 4)
    dist = [rng.uniform(-0.22, -0.08), rng.uniform(0.0, 0.12), rng.normal(0, 5e-4),
            rng.normal(0, 5e-4), rng.uniform(-0.02, 0.02)]
    if realism.lens:
        dist = _twelve_term_lens(np.array(dist), np.random.default_rng([seed, 11, index]))
    changes = _encoder_truth(seed, index) if realism.encoders else {}
    return nominal.replace(intrinsics=Intrinsics(fx, fy, cx, cy, dist),
                           stage=PanTilt(pan_axis, tilt_axis, R_world_cam_home, t_world_cam_home), **changes)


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


# -- what else is in the room --------------------------------------------------------

def _glints(rng: np.random.Generator) -> Glints:
    """Bright things fixed in the room: lamps on the walls, fittings near the ceiling, on stands."""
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
    diameter_m = rng.uniform(0.008, 0.03, n)
    surface_dn = rng.uniform(1500.0, 5000.0, n)
    return Glints(np.array(points), diameter_m, surface_dn)


def _control_points(rng: np.random.Generator) -> ControlPoints:
    """The surveyed control points: a floor grid and markers on stands of several heights."""
    gx, gy = np.meshgrid(np.linspace(-4.0, 4.0, 6), np.linspace(-3.0, 3.0, 5))
    floor = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    floor[:, :2] += rng.uniform(-0.3, 0.3, (len(floor), 2))
    n_stands = 10
    stands_xy = np.stack([rng.uniform(-4.0, 4.0, n_stands), rng.uniform(-3.0, 3.0, n_stands)], axis=1)
    stand_points = []
    for xy in stands_xy:
        for z in (0.7, 1.4, 2.1):
            stand_points.append([xy[0] + rng.normal(0, 0.03), xy[1] + rng.normal(0, 0.03), z + rng.normal(0, 0.02)])
    points_world = np.concatenate([floor, np.array(stand_points)])
    ids = tuple(f"F{i:02d}" for i in range(len(floor))) + tuple(f"S{i:02d}" for i in range(len(stand_points)))
    return ControlPoints(ids, points_world)


def stage_mounts(n_cameras: int = 6) -> np.ndarray:
    """Where the stages of a studio of ``n_cameras`` hang, shape (n_cameras, 3), world frame, metres.

    Cameras 1 to 6 on the ceiling (``CEILING_M``), 20 cm in from the walls: the
    four corners, then the middles of the long walls; cameras 7 to 12 a ring
    lower (``WALL_MOUNT_M``), on the walls between them: the quarter points of
    the long walls, then the middles of the short ones. Each camera looks at the
    room's middle at home.

    Raises
    ------
    ValueError
        If ``n_cameras`` is not 1 to ``MAX_CAMERAS``.
    """
    if not 1 <= n_cameras <= MAX_CAMERAS:
        raise ValueError(f"Expected 1 to {MAX_CAMERAS} cameras, got {n_cameras}.")
    hx, hy = ROOM_HALF_M[0] - 0.2, ROOM_HALF_M[1] - 0.2
    ceiling = [[-hx, -hy], [hx, hy], [hx, -hy], [-hx, hy], [0.0, -hy], [0.0, hy]]
    walls = [[-hx / 2, -hy], [hx / 2, hy], [hx / 2, -hy], [-hx / 2, hy], [-hx, 0.0], [hx, 0.0]]
    mounts = [[x, y, CEILING_M] for x, y in ceiling] + [[x, y, WALL_MOUNT_M] for x, y in walls]
    return np.array(mounts[:n_cameras])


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
        Stages, 1 to ``MAX_CAMERAS`` (:func:`stage_mounts`). The build
        tolerances of cameras 7 to 12 come from streams of their own, so the
        first six cameras, the control points and everything else are those
        of the 6-camera studio.
    realism : Realism
        The departures of real hardware.

    Returns
    -------
    Studio

    Raises
    ------
    ValueError
        If ``n_cameras`` is not 1 to ``MAX_CAMERAS``.
    """
    mounts = stage_mounts(n_cameras)
    rng = np.random.default_rng([seed, 1])
    nominal = [_nominal_camera(i, mount_world) for i, mount_world in enumerate(mounts)]
    true = [_true_camera(cam, rng if i < 6 else np.random.default_rng([seed, 1, i]), realism, seed, i)
            for i, cam in enumerate(nominal)]
    control = _control_points(rng)
    hardware = tuple(_hardware(cam, realism, seed, i) for i, cam in enumerate(true))
    glints = _glints(np.random.default_rng([seed, 16])) if realism.background else Glints.none()
    return Studio(Rig(tuple(true)), Rig(tuple(nominal)), control.ids, control.points_world, realism=realism,
                  hardware=hardware,
                  glints_world=glints.points_world, glint_diameter_m=glints.diameter_m,
                  glint_surface_dn=glints.surface_dn)


# -- the lens's departure from the 5-term model -------------------------------------

@dataclass(frozen=True)
class LensDeparture:
    """How far a camera's lens departs from the best 5-term lens (:func:`lens_departure_px`).

    Attributes
    ----------
    corners_px : list of float
        The residual at the four corner pixels (top left, top right, bottom
        left, bottom right), pixels.
    max_px, rms_px : float
        The largest and the RMS residual over the grid of the fit, pixels.
    fit : Intrinsics
        The fitted 5-term intrinsics.
    """

    corners_px: list
    max_px: float
    rms_px: float
    fit: Intrinsics


def lens_departure_px(cam: RigCamera, n: int = 41) -> LensDeparture:
    """How far a camera's lens departs from the best 5-term lens.

    Fits a pinhole with OpenCV's 5 terms (fx, fy, cx, cy, k1, k2, p1, p2, k3; least
    squares over a grid of ``n x n`` pixels covering the image) to the camera's
    projection and measures what is left.

    Parameters
    ----------
    cam : RigCamera
        The camera whose lens to measure.
    n : int
        The fit's grid has ``n x n`` pixels.

    Returns
    -------
    LensDeparture
        The residuals at the corners and over the grid, and the fitted lens.
    """
    from scipy.optimize import least_squares

    intr = cam.intrinsics
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, n), np.linspace(0, cam.height - 1, n))
    uv_px = np.stack([u.ravel(), v.ravel()], axis=1)
    rays_cam = camera.unproject(uv_px, intr)
    xy_normalised = rays_cam[:, :2] / rays_cam[:, 2:]

    def model(p):
        d = camera.distort(xy_normalised, p[4:])
        return np.stack([p[0] * d[:, 0] + p[2], p[1] * d[:, 1] + p[3]], axis=1)

    p0 = np.concatenate([[intr.fx, intr.fy, intr.cx, intr.cy], intr.dist[:5]])
    fit = least_squares(lambda p: (model(p) - uv_px).ravel(), p0, method="lm", x_scale="jac")
    residual_px = np.linalg.norm(model(fit.x) - uv_px, axis=1)
    corner_index = [0, n - 1, n * (n - 1), n * n - 1]
    return LensDeparture(corners_px=residual_px[corner_index].tolist(), max_px=float(residual_px.max()),
                         rms_px=float(np.sqrt(np.mean(residual_px ** 2))),
                         fit=Intrinsics(*fit.x[:4], dist=fit.x[4:]))
