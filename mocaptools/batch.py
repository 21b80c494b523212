"""Many sessions at once: the work of one session, and the batch that runs them all.

:func:`run_batch` processes every recording under an archive folder:

1. **Discovery and pairing** (:mod:`mocaptools.archive`): every ``.mcap`` file
   and rosbag2 folder under the archive, told calibration, wand or capture,
   each capture paired with the latest calibration or wand session of its
   folder that started before it (or with the rig given for all).
2. **Processing**, one session per task (:func:`process_session`): a
   calibration session is calibrated from its control points and a wand session
   from its wand (``rig.json``, ``calibration.txt`` with the table ``mocap
   calibrate`` prints, ``calibration_residuals.png``); a capture is
   reconstructed (``markers.csv``, and on request ``markers.c3d`` and
   ``markers.trc`` from the same pass, Z- or Y-up: :class:`BatchOptions`), its
   coverage measured against the counterfactual fixed cameras
   (``coverage.json``) and its motors analysed (``motors.png``, ``motors.json``,
   ``motors.csv``), as the single commands would (the flows of
   :mod:`mocaptools.workflows`). The recording is read once for all three: the
   points reconstruction writes are counted for coverage as they are written, and
   the joint states and commands read on the way (``Recording(...,
   keep_joints=True)``) serve coverage and motors. A capture runs only once its
   calibration has finished, and uses the rig that calibration wrote; the part
   that needs no rig runs earlier, while the calibration does, so that no core
   waits idle for it (:func:`prepare_capture`): in that part's own reading of
   the recording, the motors outputs, and the markers of every frame, detected
   into a temporary file from which the capture is reconstructed without
   reading the recording again.
   Each session's outputs go to ``OUT_DIR/<its path in the archive, without
   .mcap>/``, beside a ``manifest.json``. Tasks run in ``jobs`` local processes
   or on a Dask cluster (``scheduler``; :mod:`mocaptools.runners`); each session
   runs in one process on one thread (BLAS and OpenCV threads limited to one:
   :func:`mocaptools.parallel.single_threaded`), so that sessions do not fight
   for cores and the outputs do not depend on where they were computed.
3. **Summary**: one row per session in ``OUT_DIR/summary.csv``
   (:data:`SUMMARY_COLUMNS`).

Resuming (:mod:`mocaptools.manifest`). A session's ``manifest.json`` records the
fingerprint of everything its outputs depend on: the recording (size,
modification time and a hash of its first and last MiB; every file of a rosbag2
folder), the rig a capture was reconstructed with (its content hash), the
nominal rig and control point (or wand) files a calibration used, the options
that change outputs (:meth:`BatchOptions.of`: the marker files asked for and
their up axis count only for a capture that writes C3D or TRC files), and the
mocaptools version; and the size and SHA-256 of every output written. A later
run skips a session whose manifest has the same fingerprint and lists all the
outputs its options ask for, there with their recorded sizes; any other session
is processed again (a capture whose recording is unchanged keeps its motors
outputs, which depend on nothing else), and its outputs that the options no
longer ask for are removed.

Kill safety. Every file is written to a temporary name and renamed into place.
A session's old manifest is removed before any of its outputs is touched and
the new one is written last, so outputs count only with a manifest that
matches them. A run killed at any moment leaves whole files and, at most,
hidden temporary files (``.*.part``), which the next run deletes before it
starts; it then redoes the sessions without a manifest. The outputs, manifests
included, are deterministic, so a resumed run ends byte-for-byte where an
uninterrupted one would; only ``summary.csv``'s ``status`` and ``wall_s``
columns differ. One batch at a time may write to an output folder (an
exclusive lock on the folder).

Failures. A session that fails (an unreadable recording, no calibration, a
failed calibration for its captures, an error in any stage) gets status
``failed`` and its error in the summary, and leaves no outputs; the others go
on. Failed sessions are tried again by the next run.

The records (:class:`BatchOptions`, :class:`Session`, :class:`SessionResult`,
:class:`BatchReport`) live in :mod:`mocaptools.sessions`; they, the discovery
functions and the manifest's names are importable from here too.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Optional, Sequence

# the records, the discovery functions and the manifest's names are re-exported from here
from . import __version__
from .archive import discover, find_recordings, session_kind  # noqa: F401
from .errors import MocapError
from .manifest import (MANIFEST, MANIFEST_FORMAT, MANIFEST_VERSION, clear_outputs, complete_manifest,  # noqa: F401
                       file_sha256, inputs_digest, motors_current, recording_fingerprint, remove_temporaries,
                       sha256_hex, write_manifest)
from .parallel import default_jobs, single_threaded
from .runners import Plan, ProgressFn, SessionWork, connect, run_dask, run_local
from .sessions import (CALIBRATION_OUTPUTS, CAPTURE_OUTPUTS, DETECTED, KINDS, MARKER_OUTPUTS,  # noqa: F401
                       MOTORS_OUTPUTS, SUMMARY_COLUMNS, BatchOptions, BatchReport, Session, SessionResult)

log = logging.getLogger(__name__)

__all__ = [
    "BatchOptions", "Session", "SessionResult", "BatchReport", "SUMMARY_COLUMNS", "MANIFEST", "CAPTURE_OUTPUTS",
    "MARKER_OUTPUTS",
    "find_recordings", "session_kind", "discover", "prepare_capture", "process_session", "run_batch",
    "write_summary", "default_jobs",
]

# ----------------------------------------------------------------------------- one session

@contextlib.contextmanager
def _stage(name: str) -> Iterator[None]:
    """Name the stage in the error of a failing one."""
    try:
        yield
    except MocapError as exc:
        raise exc.within(name) from None


def _file_digest(path: Optional[str]) -> Optional[str]:
    """The SHA-256 of an input file given, for a fingerprint; None when none was given."""
    return None if path is None else file_sha256(Path(path))


def _calibrate(session: Session, result: SessionResult) -> None:
    """Calibrate a calibration or wand session into its folder, or skip it when its outputs
    hold; fills in ``result``."""
    from .recording import Recording
    from .workflows import calibrate_outputs

    wand = session.kind == "wand"            # calibrated from its wand, not from control points
    given = {"wand_path": session.wand} if wand else {"points_path": session.points}
    inputs = {"kind": session.kind, "recording": recording_fingerprint(Path(session.recording)),
              "nominal_rig": _file_digest(session.nominal_rig),
              ("wand" if wand else "points"): _file_digest(session.wand if wand else session.points),
              "options": session.options.of(session.kind), "mocaptools": __version__}
    out = Path(session.out_dir)
    result.rig_path = str(out / "rig.json")
    manifest = None if session.force else complete_manifest(out, inputs_digest(inputs), CALIBRATION_OUTPUTS)
    if manifest is None:
        out.mkdir(parents=True, exist_ok=True)
        clear_outputs(out)
        options = session.options
        with _stage("calibrate"):
            fitted = calibrate_outputs(session.recording, out / "rig.json", rig_path=session.nominal_rig,
                                       report=out / "calibration_residuals.png", table=out / "calibration.txt",
                                       method=options.method, fit_k3=options.fit_k3,
                                       fit_scale=options.joint_scale, workers=1, **given)
        n = sum(f.n_observations for f in fitted.fits.values())
        rms = math.sqrt(sum(f.rms_px ** 2 * f.n_observations for f in fitted.fits.values()) / n) if n else None
        span = Recording(session.recording).time_span_ns()
        results = {"duration_s": None if span is None else (span[1] - span[0]) / 1e9, "rms_px": rms,
                   "markers": None, "coverage_ratio": None}
        if fitted.uncalibrated:
            results["note"] = (f"{', '.join(fitted.uncalibrated)} left as in the nominal rig, not calibrated "
                               f"(calibration.txt says why)")
        write_manifest(out, session, inputs, CALIBRATION_OUTPUTS, results)
        result.status = "ok"
    else:
        results = manifest["results"]
        result.status = "skipped"
    result.duration_s, result.rms_px = results["duration_s"], results["rms_px"]
    result.note = "; ".join(note for note in (result.note, results.get("note", "")) if note)


def _write_motors(recording, out: Path) -> None:
    """``motors.png``, ``motors.json`` and ``motors.csv``, as ``mocap motors`` writes them,
    from ``recording`` (a path, or a Recording already open and read)."""
    from .workflows import motors_outputs

    with _stage("motors"):
        motors_outputs(recording, out / "motors.png")


@dataclass(frozen=True)
class _Motors:
    """What the early motors step of a capture did (see :func:`prepare_capture`).

    ``status`` is ``written`` (for the recording whose fingerprint digest is
    ``recording``), ``current`` (the outputs of an earlier run still hold) or
    ``failed`` (``error`` says why). With ``detected``, the markers of every
    frame were detected too, into the session folder's :data:`DETECTED` file.
    """

    status: str
    recording: str = ""
    error: str = ""
    detected: bool = False


def prepare_capture(session: Session) -> _Motors:
    """The part of a capture that needs no rig, run while its calibration still runs so
    that no core waits idle for it: its motors, and the markers of every frame.

    Writes the motors outputs unless those of an earlier run still hold; removes
    the session's manifest first, as any change to its outputs does. In the same
    reading of the recording, detects the markers into the session folder's
    :data:`DETECTED` file, from which the capture is reconstructed without
    reading the recording again (:func:`_detect_early`).
    """
    _preload()
    try:
        with single_threaded():
            recording = recording_fingerprint(Path(session.recording))
            out = Path(session.out_dir)
            if not session.force and motors_current(out, recording):
                return _Motors("current")
            out.mkdir(parents=True, exist_ok=True)
            clear_outputs(out)
            opened, detected = _detect_early(session, out)
            _write_motors(opened, out)
            return _Motors("written", inputs_digest(recording), detected=detected)
    except Exception as exc:
        return _Motors("failed", error=_describe(exc, session))


def _detect_early(session: Session, out: Path):
    """Detect the markers of every frame of a capture into ``out / DETECTED``, in a reading
    of the recording that keeps its joints for the motors outputs.

    Returns
    -------
    tuple
        The recording (the one read, or its path where that reading failed) and whether
        the markers are in ``out / DETECTED``: not where the reading failed or found
        the recording truncated; the capture then reads it itself, and says why.
    """
    from .recording import Recording
    from .scanning import centres, spool_events

    opened = Recording(session.recording, keep_joints=True)
    try:
        spool_events(opened.camera_events(centres), out / DETECTED)
    except Exception as exc:
        log.debug("%s: markers not detected early: %s", session.path, exc)
        return session.recording, False
    if opened.truncation:
        (out / DETECTED).unlink(missing_ok=True)
        return opened, False
    return opened, True


def _capture(session: Session, calibration: Optional[SessionResult], motors: Optional[_Motors],
             result: SessionResult) -> None:
    """Reconstruct a capture and measure its coverage and motors into its folder, or skip it
    when its outputs hold; fills in ``result``."""
    from .coverage import MarkerCollector, coverage_of, median_angles
    from .errors import RigError
    from .files import read_input
    from .reconstruction import reconstruct
    from .recording import Recording
    from .rig import Rig
    from .scanning import spooled_events
    from .workflows import write_coverage

    if motors is not None and motors.status == "failed":
        raise MocapError(motors.error)
    if session.rig is not None:
        rig_path = session.rig
    elif calibration is None:
        raise MocapError(f"{session.path}: no calibration to take the rig from")
    elif calibration.status == "failed" or calibration.rig_path is None:
        raise MocapError(f"its calibration {session.calibration} failed")
    else:
        rig_path = calibration.rig_path
    rig_bytes = read_input(rig_path, RigError, "rig file")
    recording = recording_fingerprint(Path(session.recording))
    inputs = {"kind": "capture", "recording": recording, "rig": sha256_hex(rig_bytes),
              "options": session.options.of("capture"), "mocaptools": __version__}
    out = Path(session.out_dir)
    options = session.options
    outputs = options.capture_outputs()
    manifest = None if session.force else complete_manifest(out, inputs_digest(inputs), outputs)
    if manifest is None:
        rig = Rig.from_json(rig_bytes, rig_path)
        written = motors is not None and motors.status == "written" and motors.recording == inputs_digest(recording)
        keep = written or (not session.force and motors_current(out, recording))
        detected = out / DETECTED if written and motors.detected and (out / DETECTED).is_file() else None
        out.mkdir(parents=True, exist_ok=True)
        clear_outputs(out, keep=(MOTORS_OUTPUTS if keep else ()) + ((DETECTED,) if detected else ()))
        # one reading of the recording (none, when its markers were detected early): the points
        # reconstructed are counted for coverage as they are written, and the joint states and
        # commands read on the way serve coverage and motors
        opened = Recording(session.recording, keep_joints=True)
        tracked = MarkerCollector(options.min_views)
        try:
            with _stage("reconstruct"):
                summary = reconstruct(opened, rig, [out / name for name in options.marker_outputs()],
                                      min_views=options.min_views, gate_px=options.gate_px,
                                      fill_gaps=options.fill_gaps, up=options.up, workers=1,
                                      on_points=tracked.add,
                                      events=None if detected is None else spooled_events(detected))
        finally:
            if detected is not None:
                detected.unlink(missing_ok=True)
        with _stage("coverage"):
            states = opened.joint_states()
            angles = median_angles(states, rig, source=str(opened.path))
            points = coverage_of(tracked.markers(), rig, angles=angles, min_views=options.min_views,
                                 source=session.recording)
        write_coverage(points, out / "coverage.json")
        report = points.report
        if not keep:
            _write_motors(opened, out)
        results = {"duration_s": summary.duration_s, "markers": summary.n_points + summary.n_filled,
                   "rms_px": None, "coverage_ratio": report["ratio"]}
        write_manifest(out, session, inputs, outputs, results)
        result.status = "ok"
    else:
        results = manifest["results"]
        result.status = "skipped"
    result.duration_s, result.markers = results["duration_s"], results["markers"]
    result.coverage_ratio = results["coverage_ratio"]


def _describe(exc: Exception, session: Session) -> str:
    """The summary's error for an exception that failed a session."""
    if isinstance(exc, MocapError):
        return str(exc)
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return f"{where}{exc.strerror or exc}"
    log.debug("%s: %s", session.path, traceback.format_exc())
    return f"internal error ({type(exc).__name__}: {exc}); this is a bug, rerun with -vv for the traceback"


def _preload() -> None:
    """Import what sessions need (once per process; before a pool forks, for all its workers).

    Also loads the native libraries whose threads :func:`~mocaptools.parallel.single_threaded` limits.
    """
    import cv2  # noqa: F401

    from . import calibration, coverage, motors, plots, reconstruction, wand, workflows  # noqa: F401


def process_session(session: Session, calibration: Optional[SessionResult] = None,
                    motors: Optional[_Motors] = None) -> SessionResult:
    """Process one session, or skip it when its outputs are complete and up to date.

    Never raises for a failing session: the error goes into the result (an
    exception that is not a :class:`MocapError` or an ``OSError`` is a bug and
    is reported as an internal error, its traceback logged at debug level).

    Parameters
    ----------
    session : Session
    calibration : SessionResult, optional
        A capture's paired calibration (or wand) session, once it has run.
    motors : optional
        What :func:`prepare_capture` did for a capture; without it the capture
        makes its motors outputs itself.
    """
    result = SessionResult(session.path, session.kind, calibration=session.calibration, note=session.note)
    if session.error:
        result.error = session.error
        return result
    _preload()
    started = time.perf_counter()
    try:
        with single_threaded():
            if session.calibrates:
                _calibrate(session, result)
            else:
                _capture(session, calibration, motors, result)
    except Exception as exc:
        result.status, result.error = "failed", _describe(exc, session)
    out = Path(session.out_dir)
    if result.status == "failed" and out.is_dir() and not (out / MANIFEST).exists():
        with contextlib.suppress(OSError):
            clear_outputs(out)          # what a failed run wrote: whole files, but not a session's outputs
            for _ in Path(session.path).parts:     # and the folders made for it, when left empty
                out.rmdir()
                out = out.parent
    result.wall_s = time.perf_counter() - started
    log.info("%s: %s in %.1f s%s", session.path, result.status, result.wall_s,
             f": {result.error}" if result.error else "")
    return result


#: What the runners run for each session.
_WORK = SessionWork(process=process_session, prepare=prepare_capture, preload=_preload)


# ----------------------------------------------------------------------------- the batch

@contextlib.contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    """Hold an exclusive lock on the output folder for the whole batch."""
    try:
        import fcntl
    except ImportError:          # not POSIX: no lock
        yield
        return
    fd = os.open(out_dir, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise MocapError(f"{out_dir}: another mocap batch is writing to this folder") from None
        except OSError:
            pass                 # a file system without locks
        yield
    finally:
        os.close(fd)


def write_summary(results: Sequence[SessionResult], path) -> None:
    """Write ``summary.csv`` (:data:`SUMMARY_COLUMNS`) atomically.

    Parameters
    ----------
    results : sequence of SessionResult
        One row each, in this order (:meth:`SessionResult.row`), after the header.
    path : str or os.PathLike
        The CSV file written; replaced whole, or left as it was on an error.

    Raises
    ------
    OutputError
        If ``path`` cannot be written.
    """
    from .files import atomic_write

    text = io.StringIO()
    writer = csv.DictWriter(text, SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for r in results:
        writer.writerow(r.row())
    with atomic_write(path, newline="") as stream:
        stream.write(text.getvalue())


def _check_request(archive: Path, out_dir: Path, *, rig, nominal_rig, points, wand, options: BatchOptions,
                   jobs: Optional[int]) -> None:
    """Refuse a batch that cannot start, before anything is written (see :func:`run_batch`)."""
    if not archive.is_dir():
        raise MocapError(f"{archive}: no such archive folder")
    if out_dir == archive:
        raise MocapError(f"{out_dir}: the output folder must not be the archive itself")
    if jobs is not None and jobs < 1:
        raise MocapError(f"jobs must be at least 1, got {jobs}")
    if options.up not in ("z", "y"):
        raise MocapError(f"expected the up axis `up` to be 'z' (the world frame) or 'y' (world (x, y, z) "
                         f"written as (x, z, -y)), got {options.up!r}")
    if rig is not None:
        from .rig import load_rig

        load_rig(rig)                         # fail now, not in every capture
    for path, what in ((nominal_rig, "nominal rig"), (points, "control points"), (wand, "wand")):
        if path is not None and not Path(path).is_file():
            raise MocapError(f"{path}: no such {what} file")
    if wand is not None:
        from .wand import load_wand

        load_wand(wand)                       # fail now, not in every wand session


def run_batch(archive, out_dir, *, rig=None, nominal_rig=None, points=None, wand=None,
              options: BatchOptions = BatchOptions(), jobs: Optional[int] = None, scheduler: Optional[str] = None,
              force: bool = False, progress: ProgressFn = None,
              input_names: Optional[Mapping[str, str]] = None) -> BatchReport:
    """Process every session of ``archive`` into ``out_dir`` (see the module docstring).

    Parameters
    ----------
    archive : path
        The archive folder: ``.mcap`` files and rosbag2 folders, at any depth.
    out_dir : path
        The output folder (created); one folder per session, mirroring the archive,
        and ``summary.csv``.
    rig : path, optional
        A calibrated rig for every capture, instead of pairing captures with
        calibration or wand sessions.
    nominal_rig : path, optional
        Nominal rig for calibration and wand sessions that do not carry it as an
        attachment (``rig.json``).
    points : path, optional
        Control points for calibration sessions that do not carry them as an
        attachment (``control_points.csv``).
    wand : path, optional
        Wand file (FORMAT.md section 5) for wand sessions that do not carry it as
        an attachment (``wand.json``).
    options : BatchOptions
    jobs : int, optional
        Sessions processed at once, locally (default: every core).
    scheduler : str, optional
        Address of a Dask scheduler: run the sessions on its workers instead,
        which must see ``archive`` and ``out_dir`` at the same paths.
    force : bool
        Process every session, even those whose outputs are complete.
    progress : callable, optional
        ``progress(done, total)`` in sessions.
    input_names : mapping of str to str, optional
        What a session's error (in the summary) calls the parameters ``rig``,
        ``nominal_rig``, ``points`` and ``wand`` when it asks for one (the command
        line: its flags); default their names, backquoted (:func:`mocaptools.archive.discover`).

    Returns
    -------
    BatchReport
        Every session's result; ``summary.csv`` is written.

    Raises
    ------
    MocapError
        When the batch cannot start (no archive, no recordings, an unusable
        ``rig`` or ``wand``, no Dask, a busy output folder); failing sessions do
        not raise.
    """
    started = time.perf_counter()
    archive = Path(os.path.abspath(archive))
    out_dir = Path(os.path.abspath(out_dir))
    _check_request(archive, out_dir, rig=rig, nominal_rig=nominal_rig, points=points, wand=wand, options=options,
                   jobs=jobs)
    with contextlib.ExitStack() as stack:
        client = stack.enter_context(connect(scheduler)) if scheduler is not None else None
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise MocapError(f"{out_dir}: cannot create the output folder: {exc.strerror or exc}") from None
        stack.enter_context(_locked(out_dir))
        remove_temporaries(out_dir)
        sessions = discover(archive, out_dir, rig=rig, nominal_rig=nominal_rig, points=points, wand=wand,
                            options=options, force=force, input_names=input_names)
        if not sessions:
            raise MocapError(f"{archive}: no recordings found (.mcap files or rosbag2 folders)")
        jobs = 0 if client is not None else max(1, min(jobs or default_jobs(), len(sessions)))
        plan = Plan(sessions, _WORK, progress, early=jobs != 1)
        if client is not None:
            run_dask(plan, client, scheduler, archive, out_dir)
        else:
            run_local(plan, jobs)
        report = BatchReport([plan.results[s.path] for s in sessions], out_dir / "summary.csv")
        write_summary(report.sessions, report.summary_path)
    report.wall_s = time.perf_counter() - started
    return report
