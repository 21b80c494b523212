"""The simulated wand session: a wand waved through the volume, a ground frame on the floor at first.

This module owns the wand session (FORMAT.md section 5): the wand (three
markers at unequal spacing along a 0.5 m bar, :data:`WAND_M`), the ground frame
(an L of four markers lying on the floor, :func:`ground_frame_m`), the motion
of the wand as a person waves it (:class:`WandWave`: a smooth path over the
whole volume, heights 0.1-2.2 m, turning through every direction), the stages'
controller (:class:`WandTracking`: the capture's tracking of the wand's centre,
each camera aiming off it by a slowly varying angle of up to
``AIM_OFFSET_MAX_RAD``, so that the wand crosses the whole image), and
:func:`simulate_wand`, which writes ``wand.mcap`` (nominal rig and
``wand.json`` attached) and its truth through :mod:`.sessions`.

The ground frame lies on the floor for the session's first ``ground_s``
seconds and is taken away between two time steps; the frames after it do not
show it, and the truth lists it only while it lies there.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..files import atomic_write
from ..progress import ProgressFn
from ..rig import Rig
from .frames import FrameRenderer, visible
from .sessions import (BODY_MARKER_DIAMETER_M, IDEAL_BODY_BLOB_DIAMETER_M, REFLECTIVITY_RANGE, TRACKING_LATENCY_S,
                       SessionFiles, Timeline, backlash_of, check_fps, truth_dict, with_exposure, write_session,
                       write_truth_markers)
from .stage import StageMotion, aim, stage_motion
from .studio import DEG, EPOCH_NS, Realism, Studio, make_studio
from .subject import PointsAt

log = logging.getLogger(__name__)

__all__ = ["WAND_M", "WAND_MARKER_NAMES", "GROUND_FRAME_NAMES", "GROUND_FRAME_S", "AIM_OFFSET_MAX_RAD",
           "WAND_HEIGHT_M", "ground_frame_m", "wand_json", "Swing", "WandWave", "AimOffsets", "WandTracking",
           "WandPositions", "simulate_wand"]

#: The wand's markers in its own frame (x along the bar), metres: unequal spacing, 0.5 m long.
WAND_M = np.array([[0.0, 0.0, 0.0], [0.12, 0.0, 0.0], [0.50, 0.0, 0.0]])
WAND_MARKER_NAMES = ("WAND_0", "WAND_1", "WAND_2")
#: The ground frame's markers, as ``wand.json`` names them: the origin, two along x, one along y.
GROUND_FRAME_NAMES = ("origin", "x1", "x2", "y1")
_GROUND_FRAME_XY_M = np.array([[0.0, 0.0], [0.20, 0.0], [0.60, 0.0], [0.0, 0.40]])
GROUND_FRAME_S = 3.0                # the ground frame lies on the floor this long
AIM_OFFSET_MAX_RAD = 20.0 * DEG     # how far off the wand each stage aims, at most, in pan and in tilt
_OFFSET_RAMP_S = 2.0                # the offsets grow to their full size over this long, after the ground frame
WAND_HEIGHT_M = (0.1, 2.2)          # the wand's markers stay between these heights

# the wave: where the person walks (half extents over the floor), the arm's reach, the wand's tilt
_WALK_HALF_M = (3.1, 2.1)
_ARM_M = 0.4
_MAX_ELEVATION_RAD = 1.4


def ground_frame_m(marker_diameter_m: float) -> np.ndarray:
    """The ground frame's markers in the world frame (:data:`GROUND_FRAME_NAMES`'s order), metres.

    Parameters
    ----------
    marker_diameter_m : float
        The markers' diameter: they lie on the floor, their centres one radius above it.

    Returns
    -------
    ndarray, shape (4, 3)
    """
    z = np.full((len(_GROUND_FRAME_XY_M), 1), 0.5 * marker_diameter_m)
    return np.concatenate([_GROUND_FRAME_XY_M, z], axis=1)


def wand_json(marker_diameter_m: float) -> str:
    """``wand.json`` (FORMAT.md section 5) for :data:`WAND_M` and the ground frame of markers of this diameter."""
    ground = {name: [float(v) for v in p] for name, p in zip(GROUND_FRAME_NAMES, ground_frame_m(marker_diameter_m))}
    lines = ["{", ' "format": "mocaptools-wand",', ' "version": 1,', f' "wand_m": {json.dumps(WAND_M.tolist())},',
             f' "ground_frame_m": {json.dumps(ground)}', "}"]
    return "\n".join(lines) + "\n"


# -- the wave ----------------------------------------------------------------------

@dataclass(frozen=True)
class Swing:
    """A smooth bounded oscillation: ``amplitude * sin(rate * t + phase + depth * sin(mod_rate * t + mod_phase))``.

    The phase modulation makes its speed vary while it still reaches both
    extremes, ``+-amplitude``, every cycle.

    Attributes
    ----------
    amplitude : float
    rate_rad_s, phase_rad : float
        The carrier's angular rate and phase.
    depth_rad, mod_rate_rad_s, mod_phase_rad : float
        The phase modulation's depth, angular rate and phase.
    """

    amplitude: float
    rate_rad_s: float
    phase_rad: float
    depth_rad: float = 0.0
    mod_rate_rad_s: float = 0.0
    mod_phase_rad: float = 0.0

    @classmethod
    def random(cls, rng: np.random.Generator, amplitude: float, period_s: tuple[float, float],
               phase_rad: Optional[float] = None) -> "Swing":
        """A swing of ``amplitude`` with a period drawn from ``period_s`` (and a random modulation)."""
        rate = 2 * math.pi / rng.uniform(*period_s)
        phase = rng.uniform(0, 2 * math.pi) if phase_rad is None else phase_rad
        return cls(amplitude, rate, phase, rng.uniform(0.3, 0.8), rate * rng.uniform(0.25, 0.45),
                   rng.uniform(0, 2 * math.pi))

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """Its value at ``t_s`` (...), seconds."""
        t_s = np.asarray(t_s, dtype=float)
        return self.amplitude * np.sin(self.rate_rad_s * t_s + self.phase_rad
                                       + self.depth_rad * np.sin(self.mod_rate_rad_s * t_s + self.mod_phase_rad))


@dataclass(frozen=True)
class WandWave:
    """How a person waves the wand: its centre's path and its direction over time.

    The person walks over the studio (a slow swing per floor axis, starting
    at the middle of the room, over the ground frame) and swings the wand with
    the arm (faster swings of ``_ARM_M``); the centre's height swings between
    bounds that keep every marker within :data:`WAND_HEIGHT_M`. The wand's
    direction turns about the vertical all the time (its azimuth runs on,
    wobbling) while its elevation swings between -80 and +80 deg, so it points
    in every direction within seconds.

    Attributes
    ----------
    walk_x, walk_y, arm_x, arm_y, height : Swing
        The centre's motion: ``x = walk_x + arm_x``, ``y = walk_y + arm_y``,
        ``z = mid + height`` (metres).
    azimuth_rad_s, azimuth_phase_rad : float
        The direction's azimuth: ``azimuth_phase_rad + azimuth_rad_s * t + azimuth_wobble(t)``.
    azimuth_wobble, elevation : Swing
        The azimuth's wobble and the elevation (radians).
    """

    walk_x: Swing
    walk_y: Swing
    arm_x: Swing
    arm_y: Swing
    height: Swing
    azimuth_rad_s: float
    azimuth_phase_rad: float
    azimuth_wobble: Swing
    elevation: Swing

    @classmethod
    def random(cls, rng: np.random.Generator) -> "WandWave":
        """A wave drawn from ``rng``."""
        half_length_m = _half_length_m()
        low, high = WAND_HEIGHT_M[0] + half_length_m, WAND_HEIGHT_M[1] - half_length_m
        return cls(
            walk_x=Swing.random(rng, _WALK_HALF_M[0], (18.0, 26.0), 0.0),
            walk_y=Swing.random(rng, _WALK_HALF_M[1], (13.0, 19.0), 0.0),
            arm_x=Swing.random(rng, _ARM_M, (1.8, 3.2)),
            arm_y=Swing.random(rng, _ARM_M, (2.1, 3.7)),
            height=Swing.random(rng, 0.5 * (high - low), (3.0, 5.5)),
            azimuth_rad_s=float(rng.choice([-1.0, 1.0]) * 2 * math.pi / rng.uniform(5.0, 8.0)),
            azimuth_phase_rad=float(rng.uniform(0, 2 * math.pi)),
            azimuth_wobble=Swing.random(rng, 1.0, (2.5, 4.0)),
            elevation=Swing.random(rng, _MAX_ELEVATION_RAD, (3.5, 6.0)),
        )

    def centre_world(self, t_s: np.ndarray) -> np.ndarray:
        """The wand's centre (midway between its end markers) at ``t_s`` (n,), world frame, metres, shape (n, 3)."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        half_length_m = _half_length_m()
        mid = 0.5 * (WAND_HEIGHT_M[0] + WAND_HEIGHT_M[1])
        height = np.clip(mid + self.height.at(t_s), WAND_HEIGHT_M[0] + half_length_m,
                         WAND_HEIGHT_M[1] - half_length_m)
        return np.stack([self.walk_x.at(t_s) + self.arm_x.at(t_s), self.walk_y.at(t_s) + self.arm_y.at(t_s),
                         height], axis=-1)

    def direction_world(self, t_s: np.ndarray) -> np.ndarray:
        """The wand's unit direction (from its first marker to its last) at ``t_s`` (n,), shape (n, 3)."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        azimuth = self.azimuth_phase_rad + self.azimuth_rad_s * t_s + self.azimuth_wobble.at(t_s)
        elevation = self.elevation.at(t_s)
        return np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                         np.sin(elevation)], axis=-1)

    def markers_world(self, t_s: np.ndarray) -> np.ndarray:
        """The wand's markers (:data:`WAND_M`'s order) at ``t_s`` (n,), world frame, metres, shape (n, 3, 3)."""
        along_m = WAND_M[:, 0] - 0.5 * (WAND_M[0, 0] + WAND_M[-1, 0])
        return self.centre_world(t_s)[:, None, :] + along_m[None, :, None] * self.direction_world(t_s)[:, None, :]


def _half_length_m() -> float:
    """Half the wand's length: how far its markers are from its centre at most."""
    return 0.5 * float(WAND_M[-1, 0] - WAND_M[0, 0])


# -- the stages ----------------------------------------------------------------------

@dataclass(frozen=True)
class AimOffsets:
    """Each stage's slowly varying aim offset: ``max_rad * (p(t), q(t))`` on (pan, tilt).

    ``p`` and ``q`` swing between -1 and 1, each camera's at its own rates, so
    that the offsets sweep a square over the session and the wand crosses the
    whole image, corners included (a lens is only determined where the wand has
    been). For the first ``quiet_s`` (while the ground frame lies on the floor
    and the wand is waved over it) the stages aim at the wand itself, then the
    offsets grow to their full size over ``_OFFSET_RAMP_S``.

    Attributes
    ----------
    pan, tilt : tuple of Swing
        Per camera: ``p(t)`` and ``q(t)`` (amplitude 1).
    max_rad : float
        The largest offset of each joint.
    quiet_s : float
        No offset before this time, seconds from the session's start.
    """

    pan: tuple[Swing, ...]
    tilt: tuple[Swing, ...]
    max_rad: float = AIM_OFFSET_MAX_RAD
    quiet_s: float = 0.0

    @classmethod
    def random(cls, n_cams: int, rng: np.random.Generator, max_rad: float = AIM_OFFSET_MAX_RAD,
               quiet_s: float = 0.0) -> "AimOffsets":
        """Offsets for ``n_cams`` stages drawn from ``rng``, none for the first ``quiet_s``."""
        pan = tuple(Swing.random(rng, 1.0, (7.0, 10.0)) for _ in range(n_cams))
        tilt = tuple(Swing.random(rng, 1.0, (10.5, 14.0)) for _ in range(n_cams))
        return cls(pan, tilt, max_rad, quiet_s)

    def at(self, c: int, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera ``c``'s (pan, tilt) offsets at ``t_s`` (n,), radians, each shape (n,)."""
        t_s = np.asarray(t_s, dtype=float)
        scale = self.max_rad * np.clip((t_s - self.quiet_s) / _OFFSET_RAMP_S, 0.0, 1.0)
        return scale * self.pan[c].at(t_s), scale * self.tilt[c].at(t_s)


@dataclass(frozen=True)
class WandTracking:
    """The wand session's controller: each stage aims at the wand's centre through the nominal rig, off by
    its :class:`AimOffsets`; the tracker is late by ``TRACKING_LATENCY_S``, as the capture's.

    Attributes
    ----------
    nominal_rig : Rig
        What the controller aims with.
    wave : WandWave
        The wand's motion.
    offsets : AimOffsets
        Each stage's aim offset.
    """

    nominal_rig: Rig
    wave: WandWave
    offsets: AimOffsets

    def __call__(self, t_ns: np.ndarray) -> np.ndarray:
        """The commanded angles at ``t_ns`` (n,), shape (n, 2 * n_cams)."""
        t_s = (np.asarray(t_ns) - EPOCH_NS) / 1e9
        targets_world = self.wave.centre_world(t_s - TRACKING_LATENCY_S)
        cols = []
        for c, cam in enumerate(self.nominal_rig):
            pan_rad, tilt_rad = aim(cam, targets_world)
            pan_off, tilt_off = self.offsets.at(c, t_s)
            cols += [pan_rad + pan_off, tilt_rad + tilt_off]
        return np.stack(cols, axis=1)


# -- what the cameras see ------------------------------------------------------------

@dataclass(frozen=True)
class WandPositions:
    """The :data:`~.subject.PositionsFn` of a wand session: the wand's markers, then the ground frame's.

    The ground frame's markers are NaN (nowhere: not seen) in frames stamped at
    or after ``ground_until_ns``; a frame's whole exposure follows its stamp.

    Attributes
    ----------
    wave : WandWave
    ground_world : ndarray, shape (4, 3)
        The ground frame's markers, metres.
    ground_until_ns : int
        When it is taken away.
    """

    wave: WandWave
    ground_world: np.ndarray
    ground_until_ns: int

    def __call__(self, t_ns: np.ndarray, delta_ns: np.ndarray) -> PointsAt:
        """The markers at ``t_ns + delta_ns`` (both (n,), nanoseconds), shape (n, 7, 3)."""
        t_ns = np.asarray(t_ns)
        wand = self.wave.markers_world((t_ns - EPOCH_NS + np.asarray(delta_ns)) / 1e9)
        ground = np.broadcast_to(self.ground_world, (len(t_ns),) + self.ground_world.shape).copy()
        ground[t_ns >= self.ground_until_ns] = np.nan
        return PointsAt(np.concatenate([wand, ground], axis=1), None)


def _ground_steps(timeline: Timeline, fps: float, ground_s: float) -> int:
    """The time steps with the ground frame on the floor: those of the first ``ground_s`` (at least one)."""
    return int(min(len(timeline.step_ns), max(1, math.ceil(ground_s * fps - 1e-9))))


def _write_truth_markers(path: Path, studio: Studio, step_ns: np.ndarray, positions: WandPositions,
                         motion: StageMotion) -> np.ndarray:
    """``truth_markers.csv``: per step the wand's markers and, while it lies there, the ground frame's
    (metres, full precision), and how many true cameras see each; returns the wand's view counts (n_steps, 3)."""
    points_world = positions(step_ns, np.zeros(len(step_ns), dtype=np.int64)).points_world     # (n, 7, 3)
    present = ~np.isnan(points_world[..., 0])
    angles_rad = motion.angles_at(step_ns)
    n_views = np.zeros(present.shape, dtype=int)
    for c, cam in enumerate(studio.true_rig):
        n_views += visible(cam, np.nan_to_num(points_world), angles_rad[:, 2 * c], angles_rad[:, 2 * c + 1])
    write_truth_markers(path, step_ns, WAND_MARKER_NAMES + GROUND_FRAME_NAMES, points_world, n_views, present=present,
                        full_precision=True)
    return n_views[:, :len(WAND_MARKER_NAMES)]


def _check_arguments(fps: float, ground_s: float, marker_diameter_m: Optional[float],
                     aim_offset_max_rad: float) -> None:
    """Raise ValueError for an argument of :func:`simulate_wand` out of its range."""
    check_fps(fps)
    if marker_diameter_m is not None and not 0 < marker_diameter_m <= 0.2:
        raise ValueError(f"Expected a marker diameter of 0 to 0.2 m, got {marker_diameter_m:g}.")
    if not 0 <= aim_offset_max_rad <= 30 * DEG:
        raise ValueError(f"Expected an aim offset of 0 to 30 deg, got {math.degrees(aim_offset_max_rad):g} deg.")
    if not ground_s > 0:
        raise ValueError(f"Expected the ground frame to lie there for a positive time, got {ground_s:g} s.")


def simulate_wand(out_dir, seed: int = 0, fps: float = 100.0, seconds: float = 60.0, n_cameras: int = 6,
                  ground_s: float = GROUND_FRAME_S, compression: str = "zstd", progress: ProgressFn = None, *,
                  realism: Realism = Realism(), marker_diameter_m: Optional[float] = None,
                  exposure_s: Optional[float] = None, aim_offset_max_rad: float = AIM_OFFSET_MAX_RAD) -> SessionFiles:
    """Simulate a wand session into ``out_dir``.

    A person waves the wand (:data:`WAND_M`) all over the volume in every
    direction (:class:`WandWave`); the stages track its centre through the
    capture's controller, servo and encoders, each aiming off it by up to
    ``aim_offset_max_rad`` (:class:`WandTracking`); the ground frame lies on the
    floor for the first ``ground_s``. Writes ``wand.mcap`` (session kind
    ``wand``; nominal rig and ``wand.json`` attached), ``wand.json``, the rigs,
    ``truth_markers.csv`` (``step, time_ns, marker, x, y, z, n_views``: the
    markers ``WAND_0..2`` at every step, the ground frame's ``origin, x1, x2,
    y1`` while it lies there), ``truth.json`` (kind ``wand``; the seven markers'
    reflectivity in that order; ``wand``: the geometry, ``ground_until_ns``)
    and ``truth_angles.csv``.

    Parameters
    ----------
    out_dir : path-like
        The folder to write (made if missing).
    seed : int
        The studio's and the session's seed: the studio is that of
        :func:`~.sessions.simulate_calibration` and :func:`~.sessions.simulate_capture` with this seed.
    fps : float
        Frame rate, at most ``MAX_FPS``.
    seconds : float
        The session's length.
    n_cameras : int
        Stages, 1 to 12 (:func:`~.studio.make_studio`).
    ground_s : float
        How long the ground frame lies on the floor (at least one time step).
    compression : str
        The recording's chunk compression.
    progress : ProgressFn, optional
        Called with (frames written, frames in all).
    realism : Realism
        The departures of real hardware (all by default).
    marker_diameter_m : float, optional
        The wand's and ground frame's markers' diameter; None: 14 mm, as the
        captures' body markers (19 mm, the ideal blobs' size, without ``realism.blobs``).
    exposure_s : float, optional
        Every camera's exposure (motion blur), instead of its own 1-2 ms.
    aim_offset_max_rad : float
        How far off the wand each stage aims at most in pan and in tilt
        (:class:`AimOffsets`), up to 30 deg; at 20 deg the wand crosses the
        whole image, corners included. No offset while the ground frame lies there.

    Returns
    -------
    SessionFiles
        ``truth`` is ``truth_markers.csv``; ``extra`` holds ``realism``,
        ``marker_diameter_m``, ``ground_s``, ``ground_steps`` (the steps with the
        ground frame), ``visible_3plus`` (the fraction of wand markers and
        steps seen by three cameras or more) and ``wand_json`` (its path).

    Raises
    ------
    ValueError
        If ``fps``, ``n_cameras``, ``ground_s``, ``marker_diameter_m``, ``exposure_s`` or
        ``aim_offset_max_rad`` is out of range.
    """
    _check_arguments(fps, ground_s, marker_diameter_m, aim_offset_max_rad)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    studio = with_exposure(make_studio(seed, n_cameras, realism), exposure_s)
    rng = np.random.default_rng([seed, 20])
    wave = WandWave.random(np.random.default_rng([seed, 21]))
    offsets = AimOffsets.random(len(studio.true_rig), np.random.default_rng([seed, 22]), aim_offset_max_rad,
                                 quiet_s=ground_s)
    if marker_diameter_m is None:
        marker_diameter_m = BODY_MARKER_DIAMETER_M if realism.blobs else IDEAL_BODY_BLOB_DIAMETER_M
    rig = studio.true_rig
    timeline = Timeline.random(seconds, fps, rng, len(rig))
    ground_steps = _ground_steps(timeline, fps, ground_s)
    ground_until_ns = int(EPOCH_NS + round((ground_steps - 0.5) * 1e9 / fps))    # between two steps
    positions = WandPositions(wave, ground_frame_m(marker_diameter_m), ground_until_ns)
    motion = stage_motion(rig, WandTracking(studio.nominal_rig, wave, offsets), timeline.motion_start_ns,
                          timeline.motion_end_ns, rng, backlash_rad=backlash_of(studio))
    n_markers = len(WAND_MARKER_NAMES) + len(GROUND_FRAME_NAMES)
    reflectivity = np.random.default_rng([seed, 23]).uniform(*REFLECTIVITY_RANGE, n_markers)
    render = FrameRenderer(studio, rng, timeline.frame_ns, motion.angles_at, positions, marker_diameter_m,
                           reflectivity)

    markers_path = out_dir / "truth_markers.csv"
    wand_views = _write_truth_markers(markers_path, studio, timeline.step_ns, positions, motion)
    wand_text = wand_json(marker_diameter_m)
    wand_path = out_dir / "wand.json"
    with atomic_write(wand_path) as stream:
        stream.write(wand_text)
    truth = truth_dict(studio, "wand", seed, marker_diameter_m, reflectivity)
    truth["wand"] = {"wand_m": WAND_M.tolist(), "marker_names": list(WAND_MARKER_NAMES),
                     "ground_frame_m": json.loads(wand_text)["ground_frame_m"], "ground_until_ns": ground_until_ns,
                     "ground_steps": ground_steps, "aim_offset_max_rad": aim_offset_max_rad}
    extra = {"realism": realism.to_dict(), "marker_diameter_m": marker_diameter_m, "ground_s": ground_s,
             "ground_steps": ground_steps, "visible_3plus": float(np.mean(wand_views >= 3)),
             "wand_json": str(wand_path)}
    files = write_session(out_dir, markers_path, studio, truth, timeline, render, motion,
                          {"wand.json": (wand_text.encode(), "application/json")}, progress, compression, seconds,
                          extra)
    log.info("wand session: %d frames, %.2f s, ground frame for %d steps", files.n_frames, seconds, ground_steps)
    return files
