"""The simulated frames: what each camera shows at each stamp, drawn as a mono8 image.

This module owns the step from the studio's geometry to its pictures: which
points a frame shows (:class:`FrameViews`: in the camera's field and image,
facing it, and their paths over the exposure for motion blur), the background
level of each camera over a session (:class:`BackgroundLevel`), and the drawing
of one frame (:func:`render_frame`: markers, glints, an occasional spurious
reflection, noise and pixel defects), either as :mod:`mocaptools.imaging`'s
flat-top disks (``Realism.blobs``) or as the ideal pixel-integrated Gaussian
blobs of :func:`render_blobs`. :class:`FrameRenderer` puts them together for a
session.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Optional

import numpy as np
from scipy.special import erf

from .. import camera
from ..imaging import BackgroundParams, background_field, expose, render_disks
from ..rig import Rig, RigCamera
from .studio import BACKGROUND_DN, EPOCH_NS, PSF_SIGMA_PX, READ_NOISE_DN, CameraHardware, Studio
from .subject import PositionsFn, still_positions

__all__ = ["render_blobs", "ShownPoints", "NOTHING_SHOWN", "BackgroundLevel", "Reflectors", "render_frame",
           "visible", "FrameViews", "FrameRenderer"]

SPURIOUS_PER_FRAME = 0.03

# image formation (``blobs``)
SURFACE_DN_AT_1M = 20000.0          # a marker's surface brightness times depth**2: 200 DN at 10 m, 800 DN at 5 m
HALO_FRACTION = 0.02
HALO_SIGMA_PX = 4.0

# motion blur (``blur``)
BLUR_STEP_PX = 0.25                 # one instant of the exposure per quarter pixel of path
MAX_BLUR_SAMPLES = 16


# -- the ideal blobs ------------------------------------------------------------------

def render_blobs(image: np.ndarray, uv_px: np.ndarray, sigma_px: np.ndarray, peak_dn: np.ndarray) -> None:
    """Add pixel-integrated Gaussian blobs to a float image, in place (the ideal markers).

    Parameters
    ----------
    image : ndarray, shape (h, w), float32
        The image, DN; modified in place.
    uv_px : ndarray, shape (n, 2)
        Blob centres (OpenCV pixel convention); blobs cut by the border are clipped.
    sigma_px : ndarray, shape (n,)
        Each blob's sigma, pixels.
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


def _blob_sigma_px(diameter_m: float, depth_m: np.ndarray, focal_px: float) -> np.ndarray:
    """The sigma of the ideal blob of a marker of ``diameter_m`` at ``depth_m``."""
    radius_px = 0.5 * diameter_m * focal_px / depth_m
    return np.sqrt((0.5 * radius_px) ** 2 + PSF_SIGMA_PX ** 2)


# -- what a frame shows ---------------------------------------------------------------

@dataclass(frozen=True)
class ShownPoints:
    """The points a frame shows: which, their centres over the exposure, their depths.

    Attributes
    ----------
    index : ndarray, shape (n,), int64
        Into the session's points.
    uv_px : ndarray, shape (n, k, 2)
        Each one's image centre at ``k`` equally spaced instants of the exposure.
    depth_m : ndarray, shape (n,)
        Each one's depth in the camera frame at the stamp, metres.
    """

    index: np.ndarray
    uv_px: np.ndarray
    depth_m: np.ndarray


NOTHING_SHOWN = ShownPoints(np.zeros(0, dtype=np.int64), np.zeros((0, 1, 2)), np.zeros(0))


class BackgroundLevel:
    """A camera's background level over a session: :func:`imaging.background_field`, made
    once as its still part and its glow, whose brightness alone drifts (the formula of
    :class:`imaging.BackgroundParams`), so a frame costs one multiply-add.

    Parameters
    ----------
    cam : RigCamera
        The camera (its image size).
    params : BackgroundParams or None
        The background; None: flat at ``BACKGROUND_DN``.
    """

    def __init__(self, cam: RigCamera, params: Optional[BackgroundParams]):
        self.params = params
        if params is not None:
            shape = (cam.height, cam.width)
            self.still = background_field(shape, 0.0, replace(params, glow_dn=0.0))
            self.glow = background_field(shape, 0.0, replace(params, level_dn=0.0, drift=0.0, glow_dn=1.0))

    def at(self, t_s: float):
        """The level at ``t_s``: ``BACKGROUND_DN`` when flat, else an (h, w) float32 array, DN."""
        p = self.params
        if p is None:
            return BACKGROUND_DN
        glow = p.glow_dn * (1.0 + p.drift * math.sin(2.0 * math.pi * t_s / p.drift_period_s + p.drift_phase_rad))
        out = self.glow * np.float32(glow)
        out += self.still
        return out


@dataclass(frozen=True)
class Reflectors:
    """The bright things of a session, as they are drawn: the markers and the glints.

    Attributes
    ----------
    marker_diameter_m : float
        The session's markers' diameter.
    marker_reflectivity : ndarray, shape (n_markers,)
        A factor of each marker's surface brightness.
    glint_diameter_m, glint_surface_dn : ndarray, shape (n_glints,)
        Each glint's diameter (metres) and surface brightness (DN).
    """

    marker_diameter_m: float
    marker_reflectivity: np.ndarray
    glint_diameter_m: np.ndarray
    glint_surface_dn: np.ndarray


def _disk_frame(rng: np.random.Generator, cam: RigCamera, hw: CameraHardware, background_dn,
                markers: ShownPoints, glints: ShownPoints, reflectors: Reflectors) -> np.ndarray:
    """A frame of blurred flat-top disks with shot noise (``Realism.blobs``)."""
    h, w = cam.height, cam.width
    fx = cam.intrinsics.fx
    signal = np.zeros((h, w), dtype=np.float32)
    if len(markers.index):
        depth_m = markers.depth_m
        render_disks(signal, markers.uv_px, 0.5 * reflectors.marker_diameter_m * fx / depth_m,
                     SURFACE_DN_AT_1M * reflectors.marker_reflectivity[markers.index] / depth_m ** 2, hw.psf_sigma_px,
                     halo_fraction=HALO_FRACTION, halo_sigma_px=HALO_SIGMA_PX)
    if len(glints.index):
        render_disks(signal, glints.uv_px, 0.5 * reflectors.glint_diameter_m[glints.index] * fx / glints.depth_m,
                     reflectors.glint_surface_dn[glints.index], hw.psf_sigma_px,
                     halo_fraction=HALO_FRACTION, halo_sigma_px=HALO_SIGMA_PX)
    if rng.random() < SPURIOUS_PER_FRAME:
        n = rng.integers(1, 3)
        uv_px = np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], axis=1)
        render_disks(signal, uv_px, rng.uniform(0.5, 1.5, n), rng.uniform(150, 600, n), hw.psf_sigma_px)
    return expose(signal, rng, read_noise_dn=hw.read_noise_dn, gain_dn_per_e=hw.gain_dn_per_e,
                  background_dn=background_dn)


def _blob_frame(rng: np.random.Generator, cam: RigCamera, background_dn, markers: ShownPoints,
                glints: ShownPoints, reflectors: Reflectors) -> np.ndarray:
    """A frame of the ideal Gaussian blobs with Gaussian read noise."""
    h, w = cam.height, cam.width
    fx = cam.intrinsics.fx
    image = rng.standard_normal((h, w), dtype=np.float32)
    image *= READ_NOISE_DN
    image += background_dn
    if len(markers.index):
        depth_m = markers.depth_m
        sigma_px = _blob_sigma_px(reflectors.marker_diameter_m, depth_m, fx)
        peak_dn = np.clip(230.0 * (4.0 / depth_m) ** 0.5, 120, 250) * rng.uniform(0.85, 1.0, len(depth_m))
        _render_blob_paths(image, markers.uv_px, sigma_px, peak_dn)
    if len(glints.index):
        depth_m = glints.depth_m
        sigma_px = np.sqrt((0.25 * reflectors.glint_diameter_m[glints.index] * fx / depth_m) ** 2 + PSF_SIGMA_PX ** 2)
        peak_dn = np.clip(reflectors.glint_surface_dn[glints.index] / 10, 120, 250)
        _render_blob_paths(image, glints.uv_px, sigma_px, peak_dn)
    if rng.random() < SPURIOUS_PER_FRAME:
        n = rng.integers(1, 3)
        uv_px = np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], axis=1)
        render_blobs(image, uv_px, rng.uniform(0.8, 2.5, n), rng.uniform(60, 240, n))
    np.clip(image, 0, 255, out=image)
    return np.rint(image).astype(np.uint8)


def render_frame(rng: np.random.Generator, cam: RigCamera, hw: CameraHardware, blobs: bool, background_dn,
                 markers: ShownPoints, reflectors: Reflectors, glints: ShownPoints = NOTHING_SHOWN) -> np.ndarray:
    """One mono8 frame of ``cam``: markers, glints, an occasional spurious reflection, noise, defects.

    Parameters
    ----------
    rng : numpy.random.Generator
        The source of every random number of the frame.
    cam : RigCamera
        The true camera.
    hw : CameraHardware
        Its hardware truth.
    blobs : bool
        Flat-top disks with shot noise (``Realism.blobs``); else the ideal Gaussian blobs.
    background_dn : float or ndarray, shape (h, w)
        The background level, DN.
    markers, glints : ShownPoints
        What the frame shows of the session's markers and of the glints.
    reflectors : Reflectors
        Their sizes and brightness.

    Returns
    -------
    ndarray, shape (h, w), uint8
    """
    if blobs:
        image = _disk_frame(rng, cam, hw, background_dn, markers, glints, reflectors)
    else:
        image = _blob_frame(rng, cam, background_dn, markers, glints, reflectors)
    if hw.defects is not None:
        hw.defects.apply(image)
    return image


def visible(cam: RigCamera, points_world: np.ndarray, pan_rad, tilt_rad, normals_world=None,
            margin_px: float = 0.0) -> np.ndarray:
    """Which points ``cam`` sees: in its field, centre inside the image, surface facing it.

    Parameters
    ----------
    cam : RigCamera
        The true camera.
    points_world : ndarray, shape (..., n, 3)
        Points in the world frame, metres.
    pan_rad, tilt_rad : ndarray, shape (...)
        The stage's angles.
    normals_world : ndarray, shape (..., n, 3), optional
        The points' outward normals; None: seen from every side.
    margin_px : float
        How far inside the image's border the centre must be.

    Returns
    -------
    ndarray, shape (..., n), bool
    """
    _, seen = cam.sees(points_world, pan_rad, tilt_rad, margin_px)
    if normals_world is not None:
        _, t_world_cam = cam.world_from_cam(pan_rad, tilt_rad)
        to_cam = t_world_cam[..., None, :] - points_world
        seen &= np.einsum("...i,...i->...", to_cam, normals_world) > 0
    return seen


@dataclass(frozen=True)
class _Projection:
    """Points projected into one camera at some instants."""

    uv_px: np.ndarray           # (n, m, 2)
    points_cam: np.ndarray      # (n, m, 3), metres
    points_world: np.ndarray    # (n, m, 3), metres
    normals_world: Optional[np.ndarray]   # (n, m, 3) or None
    angles_rad: np.ndarray      # (n, 2): pan and tilt


class FrameViews:
    """What each camera shows in a session's frames, computed for a chunk of time steps at once.

    For every frame: the points in view at its stamp (in front, in the lens's
    field, inside the image ``margin_px`` beyond its border, facing the camera
    when the points have normals), each one's depth, and its centre at ``k``
    instants over the camera's exposure (``k`` from the longest path in the
    frame, one instant per ``BLUR_STEP_PX``, 1 to ``MAX_BLUR_SAMPLES``), each
    projected with the true angles at its instant.

    Parameters
    ----------
    rig : Rig
        The true rig.
    hardware : tuple of CameraHardware
        Per camera (the exposures).
    frame_ns : ndarray, shape (n_steps, n_cams)
        The frames' stamps (mid-exposure).
    angles_at : callable
        ``angles_at(t_ns (n,), joints) -> (n, len(joints))``: the true joint angles.
    positions : PositionsFn
        Where the points are.
    margin_px : float
        How far beyond the image's border a centre may lie (negative: beyond).
    """

    CHUNK_STEPS = 64

    def __init__(self, rig: Rig, hardware: tuple[CameraHardware, ...], frame_ns: np.ndarray,
                 angles_at: Callable, positions: PositionsFn, margin_px: float = -3.0):
        self.cams = list(rig)
        self.exposure_ns = [int(round(hw.exposure_s * 1e9)) for hw in hardware]
        self.field_radius = [cam.field_radius() for cam in self.cams]
        self.frame_ns = frame_ns
        self.angles_at = angles_at
        self.positions = positions
        self.margin_px = margin_px
        self._start = -self.CHUNK_STEPS - 1
        self._chunk: list[list[ShownPoints]] = []

    def __call__(self, step: int, c: int) -> ShownPoints:
        """What camera ``c`` shows at time step ``step``."""
        if not self._start <= step < self._start + self.CHUNK_STEPS:
            self._start = step - step % self.CHUNK_STEPS
            stop = min(self._start + self.CHUNK_STEPS, len(self.frame_ns))
            self._chunk = [self._frames(j, self.frame_ns[self._start:stop, j]) for j in range(len(self.cams))]
        return self._chunk[c][step - self._start]

    def _project(self, c: int, t_ns: np.ndarray, delta_ns: np.ndarray) -> _Projection:
        cam = self.cams[c]
        points_world, normals_world = self.positions(t_ns, delta_ns)
        angles_rad = self.angles_at(t_ns + delta_ns, (2 * c, 2 * c + 1))
        R_cam_world, t_cam_world = cam.stage.cam_from_world(angles_rad[:, 0], angles_rad[:, 1])
        points_cam = np.einsum("nij,nmj->nmi", R_cam_world, points_world) + t_cam_world[:, None, :]
        return _Projection(camera.project(points_cam, cam.intrinsics), points_cam, points_world, normals_world,
                           angles_rad)

    def _seen(self, c: int, at: _Projection) -> np.ndarray:
        """Which points camera ``c`` shows at the projection's instants, shape (n, m)."""
        cam = self.cams[c]
        z = at.points_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            radius = np.hypot(at.points_cam[..., 0], at.points_cam[..., 1]) / z
        seen = (z > 0) & (radius < self.field_radius[c]) & cam.in_image(at.uv_px, self.margin_px)
        if at.normals_world is not None:
            _, t_world_cam = cam.world_from_cam(at.angles_rad[:, 0], at.angles_rad[:, 1])
            seen &= np.einsum("nmi,nmi->nm", t_world_cam[:, None, :] - at.points_world, at.normals_world) > 0
        return seen

    def _blur_samples(self, c: int, t_ns: np.ndarray, uv_px: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """The instants ``k`` per frame, from the longest path of a point shown, shape (n,)."""
        n = len(t_ns)
        exposure = self.exposure_ns[c]
        k = np.ones(n, dtype=np.int64)
        if exposure > 0:
            half = np.full(n, exposure // 2, dtype=np.int64)
            uv_start = self._project(c, t_ns, -half).uv_px
            uv_end = self._project(c, t_ns, half).uv_px
            length = np.linalg.norm(uv_px - uv_start, axis=-1) + np.linalg.norm(uv_end - uv_px, axis=-1)
            length = np.where(seen, np.nan_to_num(length, nan=0.0), 0.0).max(axis=1, initial=0.0)
            k = np.clip(np.ceil(length / BLUR_STEP_PX), 1, MAX_BLUR_SAMPLES).astype(np.int64)
        return k

    def _paths(self, c: int, t_ns: np.ndarray, k: np.ndarray) -> dict[int, np.ndarray]:
        """Frame -> the points' centres (k, m, 2) at its instants, for the frames of ``k > 1``."""
        paths = {}
        moving = np.flatnonzero(k > 1)
        if len(moving):
            exposure = self.exposure_ns[c]
            counts = k[moving]
            first = np.cumsum(counts) - counts
            j = np.arange(counts.sum()) - np.repeat(first, counts)
            kk = np.repeat(counts, counts)
            delta = np.rint(exposure * ((j + 0.5) / kk - 0.5)).astype(np.int64)
            uv_k = self._project(c, np.repeat(t_ns[moving], counts), delta).uv_px       # (sum k, m, 2)
            for f, a, count in zip(moving, first, counts):
                paths[f] = uv_k[a:a + count]
        return paths

    def _frames(self, c: int, t_ns: np.ndarray) -> list[ShownPoints]:
        n = len(t_ns)
        at = self._project(c, t_ns, np.zeros(n, dtype=np.int64))
        seen = self._seen(c, at)
        paths = self._paths(c, t_ns, self._blur_samples(c, t_ns, at.uv_px, seen))
        z = at.points_cam[..., 2]
        out = []
        for f in range(n):
            index = np.flatnonzero(seen[f])
            if not len(index):
                out.append(NOTHING_SHOWN)
                continue
            path = paths[f][:, index].transpose(1, 0, 2) if f in paths else at.uv_px[f, index][:, None, :]
            out.append(ShownPoints(index, np.ascontiguousarray(path), z[f, index]))
        return out


class FrameRenderer:
    """The frames of a session: ``renderer(step, c)`` draws camera ``c``'s frame of time step ``step``.

    Parameters
    ----------
    studio : Studio
        The studio (true rig, hardware, glints, realism).
    rng : numpy.random.Generator
        The source of the frames' random numbers, drawn in the order the frames are drawn.
    frame_ns : ndarray, shape (n_steps, n_cams)
        The frames' stamps.
    angles_at : callable
        The true joint angles (:meth:`StageMotion.angles_at`).
    positions : PositionsFn
        Where the session's markers are.
    marker_diameter_m : float
        Their diameter.
    marker_reflectivity : ndarray, shape (n_markers,)
        A factor of each one's surface brightness.
    """

    def __init__(self, studio: Studio, rng: np.random.Generator, frame_ns: np.ndarray, angles_at: Callable,
                 positions: PositionsFn, marker_diameter_m: float, marker_reflectivity: np.ndarray):
        rig = studio.true_rig
        self.studio = studio
        self.rng = rng
        self.frame_ns = frame_ns
        self.cams = list(rig)
        self.views = FrameViews(rig, studio.hardware, frame_ns, angles_at, positions)
        glints = studio.glints
        self.glint_views = None
        if len(glints.points_world):
            self.glint_views = FrameViews(rig, studio.hardware, frame_ns, angles_at,
                                          still_positions(glints.points_world))
        self.backgrounds = [BackgroundLevel(cam, hw.background) for cam, hw in zip(self.cams, studio.hardware)]
        self.reflectors = Reflectors(marker_diameter_m, marker_reflectivity, glints.diameter_m, glints.surface_dn)

    def __call__(self, step: int, c: int) -> np.ndarray:
        """Camera ``c``'s mono8 frame of time step ``step``, shape (h, w)."""
        glints = self.glint_views(step, c) if self.glint_views is not None else NOTHING_SHOWN
        background_dn = self.backgrounds[c].at((self.frame_ns[step, c] - EPOCH_NS) / 1e9)
        return render_frame(self.rng, self.cams[c], self.studio.hardware[c], self.studio.realism.blobs,
                            background_dn, self.views(step, c), self.reflectors, glints)
