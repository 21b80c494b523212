"""The simulated sessions: calibration and capture recordings, written with their ground truth.

This module owns a session from its options to its files: the timeline of
frame stamps, the motion program of the stages (the calibration's grid or
sweeps, the capture's tracking of the subject or stages fixed at home), the
recording (``calibration.mcap`` or ``capture.mcap``: frames, joint states and
commands in receive-time order, the nominal rig attached) and the truth beside
it (``true_rig.json``, ``nominal_rig.json``, ``truth.json``,
``truth_angles.csv`` and ``truth_markers.csv`` or ``control_points.csv``; the
package's docstring lists what they hold). :func:`shifted_copy` moves a
recording to another time, as an archive of sessions recorded at different
times needs.
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..files import atomic_write
from ..progress import ProgressFn
from ..reflections import StaticReflection, with_reflections
from ..rig import Rig
from .frames import HALO_FRACTION, HALO_SIGMA_PX, SURFACE_DN_AT_1M, FrameRenderer, visible
from .stage import JOINT_NOISE_RAD, GridCommands, StageMotion, SweepCommands, aim, calibration_grid, stage_motion
from .studio import EPOCH_NS, MAX_FPS, Studio, lens_departure_px, make_studio, Realism
from .subject import MARKER_NAMES, SubjectsPositions, marker_names, still_positions, subject_walks

log = logging.getLogger(__name__)

__all__ = ["SessionFiles", "Timeline", "simulate_calibration", "simulate_capture", "shifted_copy", "truth_dict",
           "write_session", "write_truth_markers", "check_fps", "with_exposure", "backlash_of"]

CAMERA_SKEW_NS = 20_000             # per-camera stamp offset, up to +-20 us
MOTION_MARGIN_NS = 50_000_000       # the stages move from this long before the first frame to as long after the last
TRACKING_LATENCY_S = 0.010          # the capture's controller aims where the subject was this long ago
TRACKING_HEIGHT_M = 1.0             # at the pelvis (several subjects: their centroid), this high

# markers: real sizes (``blobs``) and the sizes the ideal Gaussian blobs were drawn for
BODY_MARKER_DIAMETER_M = 0.014
CONTROL_MARKER_DIAMETER_M = 0.019
IDEAL_BODY_BLOB_DIAMETER_M = 0.019
IDEAL_CONTROL_BLOB_DIAMETER_M = 0.025
REFLECTIVITY_RANGE = (0.8, 1.0)


@dataclass(frozen=True)
class SessionFiles:
    """What a simulation wrote.

    Attributes
    ----------
    recording : Path
        ``calibration.mcap``, ``capture.mcap`` or ``wand.mcap``.
    true_rig, nominal_rig : Path
        ``true_rig.json``, ``nominal_rig.json``.
    truth : Path or None
        ``truth_markers.csv`` (captures, wand sessions) or ``control_points.csv`` (calibrations).
    n_frames : int
        Frames written, all cameras.
    n_steps : int
        Time steps (frames per camera).
    seconds : float
        The session's length.
    extra : dict
        Facts of the session: calibrations ``n_poses``, ``sweep``, ``realism``;
        captures ``fixed``, ``start_s``, ``visible_3plus`` (the fraction of
        markers and steps seen by three cameras or more), ``realism``,
        ``marker_diameter_m``, ``n_subjects``; wand sessions as :func:`~.wand.simulate_wand` says.
    truth_json : Path or None
        ``truth.json``.
    truth_angles : Path or None
        ``truth_angles.csv``.
    """

    recording: Path
    true_rig: Path
    nominal_rig: Path
    truth: Optional[Path]
    n_frames: int
    n_steps: int
    seconds: float
    extra: dict = field(default_factory=dict)
    truth_json: Optional[Path] = None
    truth_angles: Optional[Path] = None


@dataclass(frozen=True)
class Timeline:
    """A session's instants.

    Attributes
    ----------
    step_ns : ndarray, shape (n_steps,), int64
        The time steps, from ``EPOCH_NS`` at the frame rate.
    frame_ns : ndarray, shape (n_steps, n_cams), int64
        Each frame's stamp (mid-exposure): its step plus the camera's skew and a jitter.
    """

    step_ns: np.ndarray
    frame_ns: np.ndarray

    @classmethod
    def random(cls, seconds: float, fps: float, rng: np.random.Generator, n_cams: int) -> "Timeline":
        """The instants of ``seconds`` at ``fps`` (at least one step), skews and jitters drawn from ``rng``."""
        n_steps = max(1, int(round(seconds * fps)))
        step_ns = EPOCH_NS + np.round(np.arange(n_steps) * 1e9 / fps).astype(np.int64)
        skew = rng.integers(-CAMERA_SKEW_NS, CAMERA_SKEW_NS + 1, n_cams)
        jitter = np.rint(rng.normal(0, 2000, (n_steps, n_cams))).astype(np.int64)
        return cls(step_ns, step_ns[:, None] + skew[None, :] + jitter)

    @property
    def motion_start_ns(self) -> int:
        """When the stages' motion starts: ``MOTION_MARGIN_NS`` before the first step."""
        return int(self.step_ns[0]) - MOTION_MARGIN_NS

    @property
    def motion_end_ns(self) -> int:
        """When it ends: ``MOTION_MARGIN_NS`` after the last step."""
        return int(self.step_ns[-1]) + MOTION_MARGIN_NS


@dataclass(frozen=True)
class _TruthFiles:
    """The ground truth written beside every recording."""

    true_rig: Path
    nominal_rig: Path
    truth_json: Path
    truth_angles: Path


@dataclass(frozen=True)
class _MarkerTruth:
    """The subjects' true markers at each time step and how many cameras see each."""

    markers_world: np.ndarray      # (n_steps, 33 * n_subjects, 3), metres
    n_views: np.ndarray            # (n_steps, 33 * n_subjects), int


# -- the recording ------------------------------------------------------------------

def _joint_names(rig: Rig) -> list[str]:
    return [j for cam in rig for j in (cam.pan_joint, cam.tilt_joint)]


def _write_session(path: Path, rig_true: Rig, kind: str, seed: int, frame_ns: np.ndarray,
                   render: FrameRenderer, motion: StageMotion, attachments: dict,
                   progress: ProgressFn, compression: str) -> int:
    """Write frames, joint commands and joint states in receive-time order; returns the frames written."""
    from ..recording import RecordingWriter

    names = _joint_names(rig_true)
    n_steps, n_cams = frame_ns.shape
    cmd_ns, cmd = motion.cmd_ns, motion.commands
    meas_ns, meas = motion.meas_ns, motion.measured
    # receive times: frames arrive 3 ms after mid-exposure, joint messages 0.5 ms after;
    # (receive time, what: 0 frames, 1 joint states, 2 joint commands, index), sorted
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


# -- the truth ----------------------------------------------------------------------

def truth_dict(studio: Studio, kind: str, seed: int, marker_diameter_m: float, reflectivity: np.ndarray,
               sweep: bool = False, sweep_knots: Optional[list] = None) -> dict:
    """What ``truth.json`` holds (the package's docstring lists the keys).

    Parameters
    ----------
    studio : Studio
        The session's studio.
    kind : str
        The session's kind (``calibration``, ``capture``, ``wand``): its recording's name.
    seed : int
        The session's seed.
    marker_diameter_m : float
        The session's markers' diameter.
    reflectivity : ndarray, shape (n_markers,)
        A factor of each marker's surface brightness.
    sweep : bool
        Whether the stages sweep (calibrations).
    sweep_knots : list, optional
        Per camera, the sweep's (pan, tilt) knots ``[(s, rad), ...]``.

    Returns
    -------
    dict
        JSON-ready; a session may add keys of its own.
    """
    cameras = {}
    for c, (cam, hw) in enumerate(zip(studio.true_rig, studio.hardware)):
        entry = hw.to_dict()
        entry["lens_departure_px"] = lens_departure_px(cam).corners_px if studio.realism.lens else [0.0] * 4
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


def _write_truth(out_dir: Path, studio: Studio, truth: dict, frame_ns: np.ndarray,
                 motion: StageMotion) -> _TruthFiles:
    """Write the rigs, ``truth.json`` and ``truth_angles.csv`` (the true angles at every frame's stamp)."""
    files = _TruthFiles(out_dir / "true_rig.json", out_dir / "nominal_rig.json", out_dir / "truth.json",
                        out_dir / "truth_angles.csv")
    true_reflections = [StaticReflection(point, cameras=[cam.id for cam in studio.true_rig])
                        for point in studio.glints_world]
    with_reflections(studio.true_rig, true_reflections).save(files.true_rig)
    studio.nominal_rig.save(files.nominal_rig)
    with atomic_write(files.truth_json) as stream:
        stream.write(json.dumps(truth, indent=1) + "\n")
    angles = motion.angles_at(frame_ns)        # (n_steps, n_cams, n_joints)
    rates = motion.rates_at(frame_ns)
    with atomic_write(files.truth_angles, newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["step", "camera", "stamp_ns", "pan_rad", "tilt_rad", "pan_rate_rad_s", "tilt_rate_rad_s"])
        for k in range(len(frame_ns)):
            for c, cam in enumerate(studio.true_rig):
                writer.writerow([k, cam.id, int(frame_ns[k, c]), repr(float(angles[k, c, 2 * c])),
                                 repr(float(angles[k, c, 2 * c + 1])), f"{rates[k, c, 2 * c]:.9g}",
                                 f"{rates[k, c, 2 * c + 1]:.9g}"])
    return files


def write_truth_markers(path: Path, step_ns: np.ndarray, names: Sequence[str], markers_world: np.ndarray,
                        n_views: np.ndarray, *, present: Optional[np.ndarray] = None,
                        full_precision: bool = False) -> None:
    """``truth_markers.csv``: the markers' true positions and view counts per time step.

    Parameters
    ----------
    path : Path
    step_ns : ndarray of int64, shape (s,)
        The time steps' stamps.
    names : sequence of str, length m
        The markers' names.
    markers_world : ndarray, shape (s, m, 3)
        Their positions in the world frame, metres.
    n_views : ndarray of int, shape (s, m)
        How many true cameras see each.
    present : ndarray of bool, shape (s, m), optional
        The rows to write (default all).
    full_precision : bool
        Positions to the last bit (``repr``) instead of to the micrometre.
    """
    with atomic_write(path, newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["step", "time_ns", "marker", "x", "y", "z", "n_views"])
        for k in range(len(step_ns)):
            for m in (range(len(names)) if present is None else np.flatnonzero(present[k])):
                xyz = markers_world[k, m]
                coordinates = [repr(float(v)) for v in xyz] if full_precision else [f"{v:.6f}" for v in xyz]
                writer.writerow([k, int(step_ns[k]), names[m], *coordinates, int(n_views[k, m])])


def write_session(out_dir: Path, truth_path: Path, studio: Studio, truth: dict, timeline: Timeline,
                  render: FrameRenderer, motion: StageMotion, attachments: dict, progress: ProgressFn,
                  compression: str, seconds: float, extra: dict) -> SessionFiles:
    """Write the truth and the recording ``{kind}.mcap`` of a session (``truth``'s kind and seed).

    The recording has the nominal rig attached, and ``attachments``; ``truth_path``
    is the session's own truth, already written.

    Parameters
    ----------
    out_dir : Path
        The session's folder (it exists).
    truth_path : Path
        The session's own truth file (markers or control points), already written.
    studio : Studio
        The session's studio.
    truth : dict
        What ``truth.json`` holds (:func:`truth_dict`): its ``kind`` names the recording.
    timeline : Timeline
        The session's instants.
    render : FrameRenderer
        Draws the frames.
    motion : StageMotion
        The stages' motion.
    attachments : dict
        Name -> (bytes, media type): attached after ``rig.json``.
    progress : ProgressFn
        Called with (frames written, frames in all), or None.
    compression : str
        The recording's chunk compression.
    seconds : float
        The session's length.
    extra : dict
        :attr:`SessionFiles.extra`.

    Returns
    -------
    SessionFiles
    """
    written = _write_truth(out_dir, studio, truth, timeline.frame_ns, motion)
    attachments = {"rig.json": (studio.nominal_rig.to_json().encode(), "application/json"), **attachments}
    recording = out_dir / f"{truth['kind']}.mcap"
    n_frames = _write_session(recording, studio.true_rig, truth["kind"], truth["seed"], timeline.frame_ns, render,
                              motion, attachments, progress, compression)
    return SessionFiles(recording, written.true_rig, written.nominal_rig, truth_path, n_frames,
                        len(timeline.step_ns), seconds, extra, written.truth_json, written.truth_angles)


# -- checks ---------------------------------------------------------------------------

def check_fps(fps: float) -> None:
    """Raise ValueError unless ``0 < fps <= MAX_FPS``."""
    if not 0 < fps <= MAX_FPS:
        raise ValueError(f"Expected 0 < fps <= {MAX_FPS:g} (the cameras' top rate), got {fps:g}.")


def with_exposure(studio: Studio, exposure_s: Optional[float]) -> Studio:
    """The studio with every camera's exposure set to ``exposure_s`` (None: as it is)."""
    if exposure_s is None:
        return studio
    if not studio.realism.blur:
        raise ValueError("An exposure time needs motion blur (Realism.blur); the ideal frames are instantaneous.")
    if not 0 < exposure_s <= 0.05:
        raise ValueError(f"Expected an exposure of 0 to 0.05 s, got {exposure_s:g}.")
    return replace(studio, hardware=tuple(replace(hw, exposure_s=float(exposure_s)) for hw in studio.hardware))


def backlash_of(studio: Studio) -> Optional[list[tuple[float, float]]]:
    """Each camera's backlash when the encoders are real, else None (ideal encoders)."""
    return [hw.backlash_rad for hw in studio.hardware] if studio.realism.encoders else None


# -- calibration ----------------------------------------------------------------------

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
    out_dir : path-like
        The folder to write (made if missing).
    seed : int
        The studio's and the session's seed.
    fps : float
        Frame rate, at most ``MAX_FPS``.
    seconds : float
        The session's length (with a grid: rounded to whole poses).
    n_cameras : int
        Stages, 1 to 12 (:func:`~.studio.make_studio`).
    dwell_s : float
        How long each pose of the grid lasts.
    compression : str
        The recording's chunk compression.
    progress : ProgressFn, optional
        Called with (frames written, frames in all).
    realism : Realism
        The departures of real hardware (all by default).
    sweep : bool
        Sweep instead of holding poses.
    exposure_s : float, optional
        Every camera's exposure (motion blur), instead of its own 1-2 ms.

    Returns
    -------
    SessionFiles
        ``truth`` is ``control_points.csv``.

    Raises
    ------
    ValueError
        If ``fps``, ``n_cameras`` or ``exposure_s`` is out of range.
    """
    check_fps(fps)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    studio = with_exposure(make_studio(seed, n_cameras, realism), exposure_s)
    rng = np.random.default_rng([seed, 2])
    rig = studio.true_rig
    n_poses = 0
    if not sweep:
        grid = calibration_grid(max(4, int(seconds / dwell_s)))
        n_poses = len(grid.pan_rad)
        seconds = n_poses * dwell_s
    timeline = Timeline.random(seconds, fps, rng, len(rig))
    # each camera runs the grid with its own small offset (stages are independent); drawn for sweeps too
    offsets_rad = rng.uniform(-0.05, 0.05, (len(rig), 2))
    if sweep:
        commands = SweepCommands.random(len(rig), seconds, np.random.default_rng([seed, 2, 1]))
    else:
        commands = GridCommands(grid, offsets_rad, timeline.step_ns[0], dwell_s)
    motion = stage_motion(rig, commands, timeline.motion_start_ns, timeline.motion_end_ns, rng,
                          backlash_rad=backlash_of(studio))
    points_world = studio.control_points_world
    diameter_m = CONTROL_MARKER_DIAMETER_M if realism.blobs else IDEAL_CONTROL_BLOB_DIAMETER_M
    reflectivity = np.random.default_rng([seed, 7]).uniform(*REFLECTIVITY_RANGE, len(points_world))
    render = FrameRenderer(studio, rng, timeline.frame_ns, motion.angles_at, still_positions(points_world),
                           diameter_m, reflectivity)

    points_path = out_dir / "control_points.csv"
    with atomic_write(points_path) as stream:
        stream.write(studio.control_points_csv())
    truth = truth_dict(studio, "calibration", seed, diameter_m, reflectivity, sweep,
                       commands.knots if sweep else None)
    files = write_session(out_dir, points_path, studio, truth, timeline, render, motion,
                          {"control_points.csv": (studio.control_points_csv().encode(), "text/csv")}, progress,
                          compression, seconds, {"n_poses": n_poses, "sweep": sweep, "realism": realism.to_dict()})
    log.info("calibration session: %d frames, %s, %.1f s", files.n_frames,
             "sweeping" if sweep else f"{n_poses} poses", seconds)
    return files


# -- capture ------------------------------------------------------------------------

@dataclass(frozen=True)
class _TrackingCommands:
    """The capture's controller: every stage aims through the nominal rig at the subject's pelvis, or
    with several subjects at their centroid (the mean of their pelvises), ``TRACKING_HEIGHT_M`` high.

    The controller's tracker is late by ``TRACKING_LATENCY_S``; ``fixed`` holds
    every stage at home instead.
    """

    nominal_rig: Rig
    positions: SubjectsPositions
    fixed: bool

    def __call__(self, t_ns: np.ndarray) -> np.ndarray:
        """The commanded angles at ``t_ns`` (n,), shape (n, 2 * n_cams)."""
        if self.fixed:
            return np.zeros((len(t_ns), 2 * len(self.nominal_rig)))
        floor_xy_m = self.positions.centre_xy_m(self.positions.t_s(t_ns) - TRACKING_LATENCY_S)
        targets_world = np.concatenate([floor_xy_m, np.full((len(t_ns), 1), TRACKING_HEIGHT_M)], axis=1)
        cols = []
        for cam in self.nominal_rig:
            pan_rad, tilt_rad = aim(cam, targets_world)
            cols += [pan_rad, tilt_rad]
        return np.stack(cols, axis=1)


def _marker_truth(studio: Studio, positions: SubjectsPositions, step_ns: np.ndarray,
                  motion: StageMotion) -> _MarkerTruth:
    """The markers at each time step and how many of the true cameras see each (in view and facing them)."""
    markers_world, normals_world = positions.markers(positions.t_s(step_ns))
    angles_rad = motion.angles_at(step_ns)
    n_views = np.zeros((len(step_ns), positions.n_markers), dtype=int)
    for c, cam in enumerate(studio.true_rig):
        n_views += visible(cam, markers_world, angles_rad[:, 2 * c], angles_rad[:, 2 * c + 1], normals_world)
    return _MarkerTruth(markers_world, n_views)


def simulate_capture(out_dir, seed: int = 0, fps: float = MAX_FPS, seconds: float = 1.0,
                     fixed: bool = False, n_cameras: int = 6, start_s: Optional[float] = None,
                     compression: str = "zstd", progress: ProgressFn = None, *, realism: Realism = Realism(),
                     marker_diameter_m: Optional[float] = None, exposure_s: Optional[float] = None,
                     n_subjects: int = 1) -> SessionFiles:
    """Simulate a capture session into ``out_dir``.

    A subject walks a Lissajous path over the studio (``n_subjects`` > 1: a
    group of subjects walks together, :class:`~.subject.GroupWalk`); the stages
    aim at the pelvis (several subjects: at their centroid) through the
    controller (nominal rig, 10 ms latency) and the servo, or stay at home with
    ``fixed``. Writes ``capture.mcap`` (nominal rig attached),
    ``true_rig.json``, ``nominal_rig.json``, ``truth_markers.csv`` (columns
    ``step, time_ns, marker, x, y, z, n_views``; several subjects' markers
    named ``S1_HEAD_TOP``, ``S2_HEAD_TOP``, ..., :func:`~.subject.marker_names`),
    ``truth.json`` (with several subjects, ``n_subjects`` too) and
    ``truth_angles.csv``.

    With one subject and up to six cameras the session is exactly that of
    earlier versions; more subjects and cameras draw from streams of their own.

    Parameters
    ----------
    out_dir : path-like
        The folder to write (made if missing).
    seed : int
        The studio's and the session's seed.
    fps : float
        Frame rate, at most ``MAX_FPS``.
    seconds : float
        The session's length.
    fixed : bool
        Hold every stage at home instead of tracking the subject.
    n_cameras : int
        Stages, 1 to 12 (:func:`~.studio.make_studio`).
    start_s : float, optional
        The walk's time at the session's start; None: drawn from the seed (0-26 s).
    compression : str
        The recording's chunk compression.
    progress : ProgressFn, optional
        Called with (frames written, frames in all).
    realism : Realism
        The departures of real hardware (all by default).
    marker_diameter_m : float, optional
        The body markers' diameter; None: 14 mm (19 mm, the size the ideal
        Gaussian blobs are drawn for, without ``realism.blobs``). Large markers
        at close range make blobs that touch.
    exposure_s : float, optional
        Every camera's exposure (motion blur), instead of its own 1-2 ms.
    n_subjects : int
        Subjects, 1 to ``MAX_SUBJECTS`` (3), 33 markers each.

    Returns
    -------
    SessionFiles
        ``truth`` is ``truth_markers.csv``.

    Raises
    ------
    ValueError
        If ``fps``, ``n_cameras``, ``marker_diameter_m``, ``exposure_s`` or ``n_subjects`` is out of range.
    """
    check_fps(fps)
    walks = subject_walks(seed, n_subjects)
    if marker_diameter_m is not None and not 0 < marker_diameter_m <= 0.2:
        raise ValueError(f"Expected a marker diameter of 0 to 0.2 m, got {marker_diameter_m:g}.")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    studio = with_exposure(make_studio(seed, n_cameras, realism), exposure_s)
    rng = np.random.default_rng([seed, 3, int(fixed)])
    if start_s is None:
        start_s = float(np.random.default_rng([seed, 5]).uniform(0, 26.0))
    rig = studio.true_rig
    timeline = Timeline.random(seconds, fps, rng, len(rig))
    positions = SubjectsPositions(walks, start_s)
    motion = stage_motion(rig, _TrackingCommands(studio.nominal_rig, positions, fixed), timeline.motion_start_ns,
                          timeline.motion_end_ns, rng, backlash_rad=backlash_of(studio))
    marker_truth = _marker_truth(studio, positions, timeline.step_ns, motion)
    if marker_diameter_m is None:
        marker_diameter_m = BODY_MARKER_DIAMETER_M if realism.blobs else IDEAL_BODY_BLOB_DIAMETER_M
    reflectivity = np.concatenate([np.random.default_rng([seed, 6] if s == 0 else [seed, 6, s]).uniform(
        *REFLECTIVITY_RANGE, len(MARKER_NAMES)) for s in range(n_subjects)])
    render = FrameRenderer(studio, rng, timeline.frame_ns, motion.angles_at, positions, marker_diameter_m,
                           reflectivity)

    markers_path = out_dir / "truth_markers.csv"
    write_truth_markers(markers_path, timeline.step_ns, marker_names(n_subjects), marker_truth.markers_world,
                        marker_truth.n_views)
    truth = truth_dict(studio, "capture", seed, marker_diameter_m, reflectivity)
    if n_subjects > 1:
        truth["n_subjects"] = n_subjects
    extra = {"fixed": fixed, "start_s": start_s, "visible_3plus": float(np.mean(marker_truth.n_views >= 3)),
             "realism": realism.to_dict(), "marker_diameter_m": marker_diameter_m, "n_subjects": n_subjects}
    files = write_session(out_dir, markers_path, studio, truth, timeline, render, motion, {}, progress,
                          compression, seconds, extra)
    log.info("capture session: %d frames, %.2f s, %d subject(s), fixed=%s", files.n_frames, seconds, n_subjects,
             fixed)
    return files


# -- copies at other times ------------------------------------------------------------

def shifted_copy(src, dst, seconds: int = 0, *, metadata: bool = True, attachments: bool = True) -> Path:
    """Copy a recording with every stamp (and log time) moved by whole ``seconds``.

    Simulated sessions all start at the same instant (``EPOCH_NS``); an archive
    of sessions recorded at different times, a capture after its calibration,
    is made of shifted copies.

    Parameters
    ----------
    src, dst : path-like
        The recording to copy and the copy (its folder made if missing).
    seconds : int
        The shift, whole seconds (negative: earlier).
    metadata, attachments : bool
        Whether to keep the recording's metadata and attachments.

    Returns
    -------
    Path
        ``dst``.
    """
    import struct

    from mcap.reader import make_reader

    from ..recording import RecordingWriter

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
