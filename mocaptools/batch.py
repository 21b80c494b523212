"""Many sessions at once: find, pair, process in parallel, resume, summarise.

:func:`run_batch` processes every recording under an archive folder:

1. **Discovery.** Every ``.mcap`` file and every rosbag2 folder (``metadata.yaml``
   beside ``.mcap`` files) under the archive, hidden names and the output folder
   left out, in sorted order. Each is a calibration or a capture session: the
   ``kind`` of its ``session`` metadata record, else its content (a
   ``control_points.csv`` attachment, or commanded stage angles that hold still
   at poses spread over a wide range, make a calibration; anything else is a
   capture). A file that cannot be read as a recording fails here.
2. **Pairing.** A capture takes the rig of the latest calibration session of its
   own folder that started (first frame stamp) at or before it started; with
   ``rig`` every capture takes that rig instead. A capture with no such
   calibration fails.
3. **Processing**, one session per task: a calibration session is calibrated
   (``rig.json``, ``calibration.txt`` with the table ``mocap calibrate`` prints,
   ``calibration_residuals.png``); a capture is reconstructed (``markers.csv``,
   and on request ``markers.c3d`` and ``markers.trc`` from the same pass, Z-
   or Y-up: :class:`BatchOptions`), its coverage (read from ``markers.csv``)
   measured against the counterfactual fixed cameras
   (``coverage.json``) and its motors analysed (``motors.png``, ``motors.json``,
   ``motors.csv``), as the single commands would. A capture runs only once its
   calibration has finished, and uses the rig that calibration wrote; the part
   that needs no rig (motors) runs earlier, while the calibration does, so that
   no core waits idle for it (:func:`prepare_capture`). Each
   session's outputs go to ``OUT_DIR/<its path in the archive, without
   .mcap>/``, beside a ``manifest.json``. Tasks run in ``jobs`` local processes
   or on a Dask cluster (``scheduler``); each session runs in one process on one
   thread (BLAS and OpenCV threads limited to one), so that sessions do not
   fight for cores and the outputs do not depend on where they were computed.
4. **Summary**: one row per session in ``OUT_DIR/summary.csv``
   (:data:`SUMMARY_COLUMNS`).

Resuming. A session's ``manifest.json`` records the fingerprint of everything its
outputs depend on: the recording (size, modification time and a hash of its
first and last MiB; every file of a rosbag2 folder), the rig a capture was
reconstructed with (its content hash), the nominal rig and control point files
a calibration used, the options that change outputs (:meth:`BatchOptions.of`:
the marker files asked for and their up axis count only for a capture that
writes C3D or TRC files), and the mocaptools version; and the size and SHA-256
of every output written. A later run skips a session whose manifest has the
same fingerprint and lists all the outputs its options ask for, there with
their recorded sizes; any other session is processed again (a capture whose
recording is unchanged keeps its motors outputs, which depend on nothing else),
and its outputs that the options no longer ask for are removed.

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
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import hashlib
import io
import json
import logging
import math
import os
import threading
import time
import traceback
import uuid
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

from . import __version__
from .errors import MocapError
from .parallel import blas_thread_controls, process_pool

log = logging.getLogger(__name__)

__all__ = [
    "BatchOptions", "Session", "SessionResult", "BatchReport", "SUMMARY_COLUMNS", "MANIFEST", "CAPTURE_OUTPUTS",
    "MARKER_OUTPUTS",
    "find_recordings", "session_kind", "discover", "prepare_capture", "process_session", "run_batch",
    "write_summary", "default_jobs",
]

ProgressFn = Optional[Callable[[int, int], None]]

#: The per-session manifest, written last.
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "mocaptools-batch-session"
MANIFEST_VERSION = 1
#: What a calibration session writes.
CALIBRATION_OUTPUTS = ("rig.json", "calibration.txt", "calibration_residuals.png")
#: What a capture session writes (`BatchOptions.capture_outputs` adds the marker files asked
#: for); the motors part depends on the recording alone.
MOTORS_OUTPUTS = ("motors.png", "motors.json", "motors.csv")
CAPTURE_OUTPUTS = ("markers.csv", "coverage.json") + MOTORS_OUTPUTS
#: The marker files a capture writes beside ``markers.csv`` on request (`BatchOptions.c3d`, `.trc`).
MARKER_OUTPUTS = ("markers.c3d", "markers.trc")
#: The columns of ``summary.csv``; all but ``status`` and ``wall_s`` are the same
#: whether a session was processed or skipped.
SUMMARY_COLUMNS = ("path", "kind", "status", "duration_s", "markers", "rms_px", "coverage_ratio", "wall_s",
                   "error", "calibration", "note")
KINDS = ("calibration", "capture")

_HEAD_TAIL_BYTES = 1 << 20           # hashed at each end of a recording for its fingerprint
_SWEEP_HELD = 0.3                    # a calibration sweep's commands hold still this often ...
_SWEEP_SPAN_RAD = math.radians(60)   # ... over at least this range of one joint


# ----------------------------------------------------------------------------- data

@dataclass(frozen=True)
class BatchOptions:
    """The options that change a session's outputs (they are part of its fingerprint).

    Attributes
    ----------
    min_views : int
        Reconstruction and coverage: the fewest cameras a marker must be seen by.
    gate_px : float
        Reconstruction: the largest reprojection distance of a view.
    fill_gaps : int
        Reconstruction: fill track gaps of up to this many frames.
    method : {"ours", "paper"}
        Calibration method.
    fit_k3 : bool
        Calibration: fit the k3 distortion coefficient.
    joint_scale : bool
        Calibration: fit the two joint gains of every stage.
    c3d, trc : bool
        Capture: also write ``markers.c3d`` and ``markers.trc``, from the
        reconstruction that writes ``markers.csv``.
    up : {"z", "y"}
        Capture: the up axis of ``markers.c3d`` and ``markers.trc``: ``"z"`` the
        world frame, ``"y"`` world ``(x, y, z)`` written as ``(x, z, -y)``
        (OpenSim, Pose2Sim). ``markers.csv`` is always in the world frame.
    """

    min_views: int = 3
    gate_px: float = 1.0
    fill_gaps: int = 0
    method: str = "ours"
    fit_k3: bool = True
    joint_scale: bool = True
    c3d: bool = False
    trc: bool = False
    up: str = "z"

    def of(self, kind: str) -> dict:
        """The options that change the outputs of a session of ``kind`` (its fingerprint's).

        The marker files and their up axis are there only for a capture that
        writes C3D or TRC files, so that a capture that writes ``markers.csv``
        alone has the fingerprint it always had.
        """
        if kind == "calibration":
            return {"method": self.method, "fit_k3": self.fit_k3, "joint_scale": self.joint_scale}
        options = {"min_views": self.min_views, "gate_px": self.gate_px, "fill_gaps": self.fill_gaps}
        if self.c3d or self.trc:
            options.update(markers=list(self.marker_outputs()), up=self.up)
        return options

    def marker_outputs(self) -> tuple[str, ...]:
        """The marker files a capture writes: ``markers.csv`` first, then the C3D and TRC files asked for."""
        return ("markers.csv",) + tuple(name for name, wanted in zip(MARKER_OUTPUTS, (self.c3d, self.trc))
                                        if wanted)

    def capture_outputs(self) -> tuple[str, ...]:
        """Every output a capture writes with these options (`CAPTURE_OUTPUTS` and the marker files)."""
        return self.marker_outputs() + CAPTURE_OUTPUTS[1:]


@dataclass(frozen=True)
class Session:
    """One recording of the archive and what is to be done with it.

    Attributes
    ----------
    path : str
        Its path relative to the archive (POSIX separators): the name in the summary.
    recording : str
        Its absolute path (a ``.mcap`` file or a rosbag2 folder).
    kind : str
        ``calibration``, ``capture``, or ``unknown`` when it cannot be read.
    out_dir : str
        Absolute path of its output folder.
    start_ns : int or None
        Stamp of its first frame.
    error : str
        Why it cannot be processed (unreadable, no calibration); empty otherwise.
    note : str
        What to know about it (e.g. that it is truncated).
    calibration : str
        A capture's paired calibration session (its ``path``), or the rig file given.
    rig : str or None
        A capture's rig file, when given for every capture.
    nominal_rig, points : str or None
        A calibration's nominal rig and control points, when it has no attachment.
    options : BatchOptions
    force : bool
        Process it even if its outputs are complete.
    bytes : int
        Size of the recording (the biggest captures are started first).
    """

    path: str
    recording: str
    kind: str
    out_dir: str = ""
    start_ns: Optional[int] = None
    error: str = ""
    note: str = ""
    calibration: str = ""
    rig: Optional[str] = None
    nominal_rig: Optional[str] = None
    points: Optional[str] = None
    options: BatchOptions = BatchOptions()
    force: bool = False
    bytes: int = 0

    @property
    def folder(self) -> str:
        """The archive folder holding it (pairing stays within one folder)."""
        return self.path.rsplit("/", 1)[0] if "/" in self.path else ""


@dataclass
class SessionResult:
    """What became of one session: a row of the summary.

    ``rig_path`` is the rig a calibration session wrote, for its captures.
    """

    path: str
    kind: str
    status: str = "failed"
    duration_s: Optional[float] = None
    markers: Optional[int] = None
    rms_px: Optional[float] = None
    coverage_ratio: Optional[float] = None
    wall_s: float = 0.0
    error: str = ""
    calibration: str = ""
    note: str = ""
    rig_path: Optional[str] = None

    def row(self) -> dict[str, str]:
        """The summary row, formatted."""
        def number(value, digits):
            return "" if value is None else f"{value:.{digits}f}"

        return {"path": self.path, "kind": self.kind, "status": self.status,
                "duration_s": number(self.duration_s, 3), "markers": "" if self.markers is None else str(self.markers),
                "rms_px": number(self.rms_px, 5), "coverage_ratio": number(self.coverage_ratio, 4),
                "wall_s": number(self.wall_s, 2), "error": self.error, "calibration": self.calibration,
                "note": self.note}


@dataclass
class BatchReport:
    """The results of :func:`run_batch`, one per session in path order."""

    sessions: list[SessionResult]
    summary_path: Path
    wall_s: float = 0.0

    @property
    def failed(self) -> list[SessionResult]:
        return [s for s in self.sessions if s.status == "failed"]

    def counts(self) -> dict[str, int]:
        out = {"ok": 0, "skipped": 0, "failed": 0}
        for s in self.sessions:
            out[s.status] = out.get(s.status, 0) + 1
        return out

    def table(self) -> str:
        """The summary as printed: a table, then the errors and notes."""
        rows = [s.row() for s in self.sessions]
        for row, s in zip(rows, self.sessions):
            row["calibration"] = s.calibration or "-"
        columns = ("path", "kind", "status", "duration_s", "markers", "rms_px", "coverage_ratio", "wall_s",
                   "calibration")
        heads = {"duration_s": "duration s", "rms_px": "rms px", "coverage_ratio": "coverage", "wall_s": "wall s"}
        numeric = {"duration_s", "markers", "rms_px", "coverage_ratio", "wall_s"}
        widths = {c: max([len(heads.get(c, c))] + [len(r[c] or "-") for r in rows]) for c in columns}

        def line(values):
            return "  ".join(values[c].rjust(widths[c]) if c in numeric else values[c].ljust(widths[c])
                             for c in columns).rstrip()

        lines = [line({c: heads.get(c, c) for c in columns})]
        lines += [line({c: r[c] or "-" for c in columns}) for r in rows]
        lines += [f"failed: {s.path}: {s.error}" for s in self.sessions if s.error]
        lines += [f"note: {s.path}: {s.note}" for s in self.sessions if s.note]
        counts = self.counts()
        lines.append(f"{len(self.sessions)} sessions: {counts['ok']} ok, {counts['skipped']} skipped, "
                     f"{counts['failed']} failed in {self.wall_s:.1f} s; wrote {self.summary_path}")
        return "\n".join(lines)


# ----------------------------------------------------------------------------- discovery

def find_recordings(archive, exclude: Sequence = ()) -> list[Path]:
    """Every recording under ``archive``, sorted: ``.mcap`` files and rosbag2 folders.

    A folder holding ``metadata.yaml`` and a ``.mcap`` file is a rosbag2 recording
    (not searched further). Names starting with ``.`` and the folders in
    ``exclude`` are left out; symbolic links to folders are not followed.
    """
    archive = Path(archive)
    skip = {os.path.abspath(p) for p in exclude}
    found = []
    for folder, dirs, files in os.walk(archive):
        if os.path.abspath(folder) in skip:
            dirs[:] = []
            continue
        if "metadata.yaml" in files and any(f.endswith(".mcap") for f in files) and Path(folder) != archive:
            found.append(Path(folder))
            dirs[:] = []
            continue
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        found += [Path(folder) / f for f in files if f.endswith(".mcap") and not f.startswith(".")]
    return sorted(found)


def session_kind(recording) -> tuple[str, str]:
    """``(kind, why)``: whether a :class:`~mocaptools.recording.Recording` is a
    calibration or a capture session, and what told.

    The ``kind`` of its ``session`` metadata record; else a ``control_points.csv``
    attachment (calibration); else its commanded stage angles: a calibration
    sweep holds every joint still at poses (at least 30 % of consecutive commands
    equal) over a wide range (at least 60 deg on some joint); else a capture.
    """
    import numpy as np

    kind = recording.metadata.get("session", {}).get("kind")
    if kind in KINDS:
        return kind, "session metadata"
    if "control_points.csv" in recording.attachments:
        return "calibration", "control_points.csv attachment"
    commands = recording.joint_commands()
    held, span = [], 0.0
    for series in commands.values():
        if len(series.position) >= 3:
            held.append(float(np.mean(np.diff(series.position) == 0.0)))
            span = max(span, float(np.ptp(series.position)))
    if held and float(np.median(held)) >= _SWEEP_HELD and span >= _SWEEP_SPAN_RAD:
        return "calibration", "stage sweep"
    return "capture", "content (no sweep, no control points)"


def _when(t_ns: Optional[int]) -> str:
    if t_ns is None:
        return "unknown"
    stamp = datetime.datetime.fromtimestamp(t_ns / 1e9, datetime.timezone.utc)
    return stamp.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _look(path: Path, archive: Path) -> tuple[Session, frozenset]:
    """Open one recording: its session (kind, start, damage) and its attachment names."""
    from .recording import Recording

    rel = path.relative_to(archive).as_posix()
    try:
        recording = Recording(path)
        kind, _why = session_kind(recording)
        first = next(recording.frames(), None)
        note = f"{recording.truncation}; processed the complete part" if recording.truncation else ""
        size = sum(p.stat().st_size for p in path.iterdir()) if path.is_dir() else path.stat().st_size
        session = Session(rel, str(path), kind, start_ns=None if first is None else first.stamp_ns, note=note,
                          bytes=size)
        return session, frozenset(recording.attachments)
    except MocapError as exc:
        return Session(rel, str(path), "unknown", error=str(exc)), frozenset()
    except OSError as exc:
        return Session(rel, str(path), "unknown", error=f"{path}: cannot read: {exc.strerror or exc}"), frozenset()


def _output_names(sessions: list[Session]) -> dict[str, str]:
    """Each session's output folder relative to OUT_DIR: its path without ``.mcap``."""
    out, taken = {}, set()
    for s in sessions:
        name = s.path.removesuffix(".mcap")
        if name in taken:          # ``x.mcap`` beside a rosbag2 folder ``x``
            name = s.path
        taken.add(name)
        out[s.path] = name
    return out


def discover(archive, out_dir, *, rig=None, nominal_rig=None, points=None, options: BatchOptions = BatchOptions(),
             force: bool = False) -> list[Session]:
    """Find, classify and pair every session of ``archive`` (see the module docstring).

    Parameters
    ----------
    archive : path
        The archive folder.
    out_dir : path
        The output folder (left out of the search when it lies inside the archive).
    rig : path, optional
        A calibrated rig for every capture, instead of pairing.
    nominal_rig, points : path, optional
        Nominal rig and control points for calibration sessions without those
        attachments (rosbag2 folders).

    Returns
    -------
    list of Session
        In path order; ``error`` set on those that cannot be processed.
    """
    archive = Path(os.path.abspath(archive))
    out_dir = Path(os.path.abspath(out_dir))
    found = [_look(p, archive) for p in find_recordings(archive, exclude=[out_dir])]
    looked = [s for s, _ in found]
    attachments = {s.path: names for s, names in found}
    names = _output_names(looked)
    calibrations: dict[str, list[Session]] = {}
    for s in looked:
        if s.kind == "calibration":
            calibrations.setdefault(s.folder, []).append(s)
    sessions = []
    for s in looked:
        s = replace(s, out_dir=str(out_dir / names[s.path]), options=options, force=force)
        if s.kind == "calibration":
            has = attachments[s.path]
            s = replace(s, nominal_rig=None if "rig.json" in has else _abs(nominal_rig),
                        points=None if "control_points.csv" in has else _abs(points))
            for name, given, option in (("rig.json", s.nominal_rig, "--nominal-rig"),
                                        ("control_points.csv", s.points, "--points")):
                if name not in has and given is None and not s.error:
                    s = replace(s, error=f"{s.path}: a calibration session without a {name} attachment; "
                                         f"give it with {option}")
        elif s.kind == "capture" and not s.error:
            if rig is not None:
                s = replace(s, rig=_abs(rig), calibration=str(rig))
            elif s.start_ns is None:
                s = replace(s, error=f"{s.path}: has no frames, so no start time to pair it with a calibration")
            else:
                before = [c for c in calibrations.get(s.folder, []) if c.start_ns is not None
                          and c.start_ns <= s.start_ns]
                if before:
                    best = max(before, key=lambda c: (c.start_ns, c.path))
                    s = replace(s, calibration=best.path)
                else:
                    where = f"folder {s.folder!r}" if s.folder else "the archive's top folder"
                    s = replace(s, error=f"no calibration session in {where} started before this capture "
                                         f"(at {_when(s.start_ns)}); give the rig with --rig")
        sessions.append(s)
    return sessions


def _abs(path) -> Optional[str]:
    return None if path is None else os.path.abspath(path)


# ----------------------------------------------------------------------------- fingerprints

def _file_fingerprint(path: Path) -> dict:
    """Size, modification time and a hash of the first and last MiB of a file."""
    st = path.stat()
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        digest.update(f.read(_HEAD_TAIL_BYTES))
        if st.st_size > 2 * _HEAD_TAIL_BYTES:
            f.seek(st.st_size - _HEAD_TAIL_BYTES)
        digest.update(f.read())
    return {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "head_tail_blake2b": digest.hexdigest()}


def _recording_fingerprint(path: Path) -> dict:
    """The fingerprint of a ``.mcap`` file, or of every file of a rosbag2 folder."""
    if path.is_dir():
        return {p.name: _file_fingerprint(p) for p in sorted(path.iterdir()) if p.is_file()
                and not p.name.startswith(".")}
    return _file_fingerprint(path)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _digest(inputs: dict) -> str:
    return _sha256(json.dumps(inputs, sort_keys=True, separators=(",", ":")).encode())


def _read_manifest(out: Path) -> Optional[dict]:
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        return None
    return manifest


def _complete(out: Path, fingerprint: str, expected: Sequence[str]) -> Optional[dict]:
    """The manifest, when it matches ``fingerprint``, lists every output of ``expected``,
    and every output it lists is there whole."""
    manifest = _read_manifest(out)
    if manifest is None or manifest.get("fingerprint") != fingerprint:
        return None
    try:
        if not set(expected) <= set(manifest["outputs"]):
            return None
        for name, meta in manifest["outputs"].items():
            if (out / name).stat().st_size != meta["bytes"]:
                return None
    except (OSError, KeyError, TypeError, AttributeError):
        return None
    return manifest


def _clear(out: Path, keep: Sequence[str] = ()) -> None:
    """Remove a session's manifest (first), then its outputs but ``keep``, and temporary files."""
    (out / MANIFEST).unlink(missing_ok=True)
    for name in CALIBRATION_OUTPUTS + CAPTURE_OUTPUTS + MARKER_OUTPUTS:
        if name not in keep:
            (out / name).unlink(missing_ok=True)
    for path in out.glob(".*.part"):
        path.unlink(missing_ok=True)


def _write_manifest(out: Path, session: Session, inputs: dict, outputs: Sequence[str], results: dict) -> None:
    from .files import atomic_write

    manifest = {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION,
        "session": session.path, "kind": session.kind, "calibration": session.calibration,
        "fingerprint": _digest(inputs), "inputs": inputs,
        "outputs": {name: {"bytes": (out / name).stat().st_size, "sha256": _file_sha256(out / name)}
                    for name in outputs},
        "results": results,
    }
    with atomic_write(out / MANIFEST) as stream:
        stream.write(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


# ----------------------------------------------------------------------------- one session

_THREADS_LOCK = threading.Lock()
_THREADS_USERS = 0
_THREADS_SAVED: list = []
_PLOT_LOCK = threading.Lock()     # pyplot is not thread-safe (threaded Dask workers)


@contextlib.contextmanager
def _single_threaded() -> Iterator[None]:
    """Run with one OpenCV and one BLAS thread (restored when the last user leaves).

    Sessions run side by side, so their own threads would oversubscribe the
    cores; and one thread everywhere keeps the numbers the same whichever worker
    computes them.
    """
    global _THREADS_USERS
    import cv2

    with _THREADS_LOCK:
        if _THREADS_USERS == 0:
            _THREADS_SAVED[:] = [(cv2.setNumThreads, cv2.getNumThreads())]
            cv2.setNumThreads(1)
            for get, put in blas_thread_controls():
                _THREADS_SAVED.append((put, get()))
                put(1)
        _THREADS_USERS += 1
    try:
        yield
    finally:
        with _THREADS_LOCK:
            _THREADS_USERS -= 1
            if _THREADS_USERS == 0:
                for put, value in _THREADS_SAVED:
                    put(value)
                _THREADS_SAVED.clear()


@contextlib.contextmanager
def _stage(name: str) -> Iterator[None]:
    """Name the stage in the error of a failing one."""
    try:
        yield
    except MocapError as exc:
        raise MocapError(f"{name}: {exc}") from None


def _calibrate(session: Session, result: SessionResult) -> None:
    from .calibration import calibrate_recording
    from .files import atomic_write
    from .plots import calibration_report
    from .recording import Recording

    inputs = {"kind": "calibration", "recording": _recording_fingerprint(Path(session.recording)),
              "nominal_rig": None if session.nominal_rig is None else _file_sha256(Path(session.nominal_rig)),
              "points": None if session.points is None else _file_sha256(Path(session.points)),
              "options": session.options.of("calibration"), "mocaptools": __version__}
    out = Path(session.out_dir)
    result.rig_path = str(out / "rig.json")
    manifest = None if session.force else _complete(out, _digest(inputs), CALIBRATION_OUTPUTS)
    if manifest is None:
        out.mkdir(parents=True, exist_ok=True)
        _clear(out)
        options = session.options
        with _stage("calibrate"):
            fitted = calibrate_recording(session.recording, session.nominal_rig, session.points,
                                         method=options.method, fit_k3=options.fit_k3,
                                         fit_scale=options.joint_scale, workers=1)
        fitted.rig.save(out / "rig.json")
        with _PLOT_LOCK:
            calibration_report(fitted.fits, out / "calibration_residuals.png")
        with atomic_write(out / "calibration.txt") as stream:
            stream.write(fitted.table() + "\n")
        n = sum(f.n_observations for f in fitted.fits.values())
        rms = math.sqrt(sum(f.rms_px ** 2 * f.n_observations for f in fitted.fits.values()) / n) if n else None
        span = Recording(session.recording).time_span_ns()
        results = {"duration_s": None if span is None else (span[1] - span[0]) / 1e9, "rms_px": rms,
                   "markers": None, "coverage_ratio": None}
        _write_manifest(out, session, inputs, CALIBRATION_OUTPUTS, results)
        result.status = "ok"
    else:
        results = manifest["results"]
        result.status = "skipped"
    result.duration_s, result.rms_px = results["duration_s"], results["rms_px"]


def _write_motors(session: Session, out: Path) -> None:
    """``motors.png``, ``motors.json`` and ``motors.csv``, as ``mocap motors`` writes them."""
    from .motors import joint_tracking, write_tracking
    from .plots import motors_figure
    from .recording import Recording

    with _stage("motors"):
        recording = Recording(session.recording)
        states, commands = recording.joint_states(), recording.joint_commands()
        rows = joint_tracking(states, commands)
    with _PLOT_LOCK:
        motors_figure(states, commands, out / "motors.png")
    write_tracking(rows, out / "motors")


@dataclass(frozen=True)
class _Motors:
    """What the early motors step of a capture did (see :func:`prepare_capture`).

    ``status`` is ``written`` (for the recording whose fingerprint digest is
    ``recording``), ``current`` (the outputs of an earlier run still hold) or
    ``failed`` (``error`` says why).
    """

    status: str
    recording: str = ""
    error: str = ""


def _motors_current(out: Path, recording: dict) -> bool:
    """Whether the motors outputs in ``out`` were made from this recording by this version
    (they depend on nothing else), as its manifest says."""
    manifest = _read_manifest(out)
    if manifest is None or manifest.get("inputs", {}).get("recording") != recording \
            or manifest.get("inputs", {}).get("mocaptools") != __version__:
        return False
    try:
        return all((out / name).stat().st_size == manifest["outputs"][name]["bytes"] for name in MOTORS_OUTPUTS)
    except (OSError, KeyError, TypeError, AttributeError):
        return False


def prepare_capture(session: Session) -> _Motors:
    """The part of a capture that needs no rig (its motors), run while its calibration
    still runs so that no core waits idle for it.

    Writes the motors outputs unless those of an earlier run still hold; removes
    the session's manifest first, as any change to its outputs does.
    """
    _preload()
    try:
        with _single_threaded():
            recording = _recording_fingerprint(Path(session.recording))
            out = Path(session.out_dir)
            if not session.force and _motors_current(out, recording):
                return _Motors("current")
            out.mkdir(parents=True, exist_ok=True)
            _clear(out)
            _write_motors(session, out)
            return _Motors("written", _digest(recording))
    except Exception as exc:
        return _Motors("failed", error=_describe(exc, session))


def _capture(session: Session, calibration: Optional[SessionResult], motors: Optional[_Motors],
             result: SessionResult) -> None:
    from .coverage import coverage
    from .errors import RigError
    from .files import atomic_write, read_input
    from .reconstruction import reconstruct
    from .rig import Rig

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
    recording = _recording_fingerprint(Path(session.recording))
    inputs = {"kind": "capture", "recording": recording, "rig": _sha256(rig_bytes),
              "options": session.options.of("capture"), "mocaptools": __version__}
    out = Path(session.out_dir)
    options = session.options
    outputs = options.capture_outputs()
    manifest = None if session.force else _complete(out, _digest(inputs), outputs)
    if manifest is None:
        rig = Rig.from_json(rig_bytes, rig_path)
        written = motors is not None and motors.status == "written" and motors.recording == _digest(recording)
        keep = written or (not session.force and _motors_current(out, recording))
        out.mkdir(parents=True, exist_ok=True)
        _clear(out, keep=MOTORS_OUTPUTS if keep else ())
        markers = out / "markers.csv"
        with _stage("reconstruct"):
            summary = reconstruct(session.recording, rig, [out / name for name in options.marker_outputs()],
                                  min_views=options.min_views, gate_px=options.gate_px,
                                  fill_gaps=options.fill_gaps, up=options.up, workers=1)
        with _stage("coverage"):
            report = coverage(session.recording, rig, markers_path=markers, min_views=options.min_views, workers=1)
        with atomic_write(out / "coverage.json") as stream:
            json.dump(report, stream, indent=2)
        if not keep:
            _write_motors(session, out)
        results = {"duration_s": summary.duration_s, "markers": summary.n_points + summary.n_filled,
                   "rms_px": None, "coverage_ratio": report["ratio"]}
        _write_manifest(out, session, inputs, outputs, results)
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

    Also loads the native libraries whose threads :func:`_single_threaded` limits.
    """
    import cv2  # noqa: F401

    from . import calibration, coverage, motors, plots, reconstruction  # noqa: F401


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
        A capture's paired calibration, once it has run.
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
        with _single_threaded():
            if session.kind == "calibration":
                _calibrate(session, result)
            else:
                _capture(session, calibration, motors, result)
    except Exception as exc:
        result.status, result.error = "failed", _describe(exc, session)
    out = Path(session.out_dir)
    if result.status == "failed" and out.is_dir() and not (out / MANIFEST).exists():
        with contextlib.suppress(OSError):
            _clear(out)          # what a failed run wrote: whole files, but not a session's outputs
            for _ in Path(session.path).parts:     # and the folders made for it, when left empty
                out.rmdir()
                out = out.parent
    result.wall_s = time.perf_counter() - started
    log.info("%s: %s in %.1f s%s", session.path, result.status, result.wall_s,
             f": {result.error}" if result.error else "")
    return result


# ----------------------------------------------------------------------------- runners

class _Plan:
    """What is left to run, and in which order.

    Calibrations (and captures with a given rig) are ready at once. A capture of a
    calibration still to run waits for it; with ``early`` its motors step
    (:func:`prepare_capture`) is ready at once instead, and the capture is
    released once both are done. ``ready`` holds ``(session, calibration result,
    motors result)``.
    """

    def __init__(self, sessions: list[Session], progress: ProgressFn, early: bool):
        self.total = len(sessions)
        self.results: dict[str, SessionResult] = {}
        self.progress = progress
        self.ready: deque[tuple[Session, Optional[SessionResult], Optional[_Motors]]] = deque()
        self.prepare: deque[Session] = deque()
        self.waiting: dict[str, Session] = {}          # capture path -> capture
        self.motors: dict[str, Optional[_Motors]] = {}  # capture path -> its early motors step, once done
        calibrations = {s.path for s in sessions if s.kind == "calibration"}
        for s in sorted(sessions, key=lambda s: -s.bytes):       # the biggest first: no long capture last
            if s.kind == "capture" and not s.error and s.rig is None and s.calibration in calibrations:
                self.waiting[s.path] = s
                if early:
                    self.prepare.append(s)
                else:
                    self.motors[s.path] = None
        for s in sorted(sessions, key=lambda s: (s.kind != "calibration", s.path)):
            if s.error:
                self.finish(s, process_session(s))      # fails at once, touching nothing
            elif s.path not in self.waiting:
                self.ready.append((s, None, None))
        if progress is not None:
            progress(len(self.results), self.total)

    def finish(self, session: Session, result: SessionResult) -> None:
        """A session is done."""
        self.results[session.path] = result
        if session.kind == "calibration":
            for capture in [c for c in self.waiting.values() if c.calibration == session.path]:
                self._release(capture)
        if self.progress is not None:
            self.progress(len(self.results), self.total)

    def prepared(self, capture: Session, motors: Optional[_Motors]) -> None:
        """A capture's early motors step is done (None: lost, the capture does it itself)."""
        self.motors[capture.path] = motors
        self._release(capture)

    def _release(self, capture: Session) -> None:
        calibration = self.results.get(capture.calibration)
        if calibration is not None and capture.path in self.motors and capture.path in self.waiting:
            del self.waiting[capture.path]
            self.ready.append((capture, calibration, self.motors[capture.path]))


def _run_local(plan: _Plan, jobs: int) -> None:
    """Run the plan here (``jobs`` 1) or in a pool of ``jobs`` worker processes.

    A worker that dies (killed, out of memory, a crash in a native library) breaks
    the pool and fails every task it was running; those are run again one at a
    time in a fresh pool, so that a session that kills its worker fails alone.
    """
    if jobs == 1:
        while plan.ready:
            session, calibration, motors = plan.ready.popleft()
            plan.finish(session, process_session(session, calibration, motors))
        return
    pool: Optional[ProcessPoolExecutor] = None
    running: dict[Any, tuple] = {}                # future -> task: (function, arguments)
    suspects: deque[tuple] = deque()
    died: set[tuple[str, str]] = set()
    alone: Any = None

    def submit(task: tuple) -> Any:
        nonlocal pool
        if pool is None:
            _preload()
            pool = process_pool(jobs)
        future = pool.submit(task[0], *task[1])
        running[future] = task
        return future

    def done(task: tuple, value: Any) -> None:
        function, arguments = task
        if function is prepare_capture:
            plan.prepared(arguments[0], value)
        else:
            plan.finish(arguments[0], value)

    try:
        while plan.ready or plan.prepare or running or suspects:
            if alone is None and suspects and not running:
                alone = submit(suspects.popleft())
            elif alone is None and not suspects:
                while plan.ready:                     # calibrations first, then the early steps
                    submit((process_session, plan.ready.popleft()))
                while plan.prepare:
                    submit((prepare_capture, (plan.prepare.popleft(),)))
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                task = running.pop(future)
                alone = None if future is alone else alone
                try:
                    done(task, future.result())
                except BrokenProcessPool:
                    if pool is not None:      # its workers are gone; join its thread, so the next one forks
                        pool.shutdown(wait=True, cancel_futures=True)
                        pool = None
                    function, arguments = task
                    session = arguments[0]
                    if function is prepare_capture:
                        done(task, None)               # the capture will do its motors itself
                    elif (session.path, function.__name__) not in died:
                        died.add((session.path, function.__name__))
                        suspects.append(task)
                    else:
                        done(task, SessionResult(session.path, session.kind, calibration=session.calibration,
                                                 note=session.note, error="the worker process running it "
                                                                          "died (killed, out of memory or crashed)"))
    except BaseException:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
            pool = None
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True)


def _worker_check(archive: str, out_dir: str) -> dict:
    """Run on every Dask worker: its mocaptools version and whether it sees the shared folders."""
    problems = []
    if not os.path.isdir(archive):
        problems.append(f"cannot see the archive {archive}")
    if not (os.path.isdir(out_dir) and os.access(out_dir, os.W_OK)):
        problems.append(f"cannot write to {out_dir}")
    return {"version": __version__, "problems": problems}


def _dask() -> Any:
    """The ``dask.distributed`` module, or a clear error without it."""
    try:
        import dask.distributed
    except ImportError:
        raise MocapError("--scheduler needs dask.distributed, which is not installed: "
                         "pip install 'mocaptools[dask]' (or 'dask[distributed]')") from None
    return dask.distributed


def _connect(address: str) -> Any:
    """A Dask client of the scheduler at ``address``."""
    distributed = _dask()
    try:
        return distributed.Client(address, timeout="20s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise MocapError(f"cannot connect to the Dask scheduler at {address}: {exc}") from None


def _run_dask(plan: _Plan, client: Any, address: str, archive: Path, out_dir: Path) -> None:
    """Run the plan on a Dask cluster: one task per session, each capture's depending on
    its calibration's."""
    as_completed = _dask().as_completed
    try:
        checks = client.run(_worker_check, str(archive), str(out_dir))
    except Exception as exc:         # e.g. mocaptools not installed on a worker
        raise MocapError(f"the Dask workers at {address} cannot run mocaptools: "
                         f"{type(exc).__name__}: {exc}") from None
    problems = [f"worker {w}: {p}" for w, c in sorted(checks.items()) for p in c["problems"]]
    problems += [f"worker {w}: runs mocaptools {c['version']}, this is {__version__}"
                 for w, c in sorted(checks.items()) if c["version"] != __version__]
    if problems:
        raise MocapError("the Dask workers cannot run this batch (they must share the archive and the "
                         "output folder at the same paths): " + "; ".join(problems))
    if not checks:
        log.warning("the Dask cluster at %s has no workers yet; the sessions wait for some", address)
    token = uuid.uuid4().hex[:8]
    futures: dict[str, Any] = {}
    sessions: dict[str, Session] = {}

    def submit(function, session: Session, *dependencies, priority: int) -> Any:
        key = f"mocap-batch-{token}-{function.__name__}-{session.path}"
        sessions[key] = session
        return client.submit(function, session, *dependencies, key=key, pure=False, priority=priority)

    # calibrations first, then the captures' early motors steps, then the captures depending on both
    for session, calibration, motors in plan.ready:
        futures[session.path] = submit(process_session, session, calibration, motors, priority=2)
    early = {s.path: submit(prepare_capture, s, priority=1) for s in plan.prepare}
    for capture in plan.waiting.values():
        futures[capture.path] = submit(process_session, capture, futures[capture.calibration],
                                       early.get(capture.path), priority=0)
    plan.ready.clear()
    plan.prepare.clear()
    plan.waiting.clear()
    for future in as_completed(list(futures.values()), loop=client.loop):
        session = sessions[future.key]
        try:
            result = future.result()
        except Exception as exc:      # a lost worker (KilledWorker), a cancelled task ...
            result = SessionResult(session.path, session.kind, calibration=session.calibration,
                                   note=session.note, error=f"the Dask task failed: {type(exc).__name__}: {exc}")
        plan.finish(session, result)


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


def _remove_temporaries(out_dir: Path) -> None:
    """Delete the temporary files (``.*.part``) a killed run left behind."""
    for folder, _dirs, files in os.walk(out_dir):
        for name in files:
            if name.startswith(".") and name.endswith(".part"):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(folder, name))


def write_summary(results: Sequence[SessionResult], path) -> None:
    """Write ``summary.csv`` (:data:`SUMMARY_COLUMNS`) atomically."""
    from .files import atomic_write

    text = io.StringIO()
    writer = csv.DictWriter(text, SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for r in results:
        writer.writerow(r.row())
    with atomic_write(path, newline="") as stream:
        stream.write(text.getvalue())


def default_jobs() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def run_batch(archive, out_dir, *, rig=None, nominal_rig=None, points=None,
              options: BatchOptions = BatchOptions(), jobs: Optional[int] = None, scheduler: Optional[str] = None,
              force: bool = False, progress: ProgressFn = None) -> BatchReport:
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
        calibration sessions.
    nominal_rig, points : path, optional
        Nominal rig and control points for calibration sessions that do not carry
        them as attachments.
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

    Returns
    -------
    BatchReport
        Every session's result; ``summary.csv`` is written.

    Raises
    ------
    MocapError
        When the batch cannot start (no archive, no recordings, an unusable
        ``rig``, no Dask, a busy output folder); failing sessions do not raise.
    """
    started = time.perf_counter()
    archive = Path(os.path.abspath(archive))
    out_dir = Path(os.path.abspath(out_dir))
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
    for path, what in ((nominal_rig, "nominal rig"), (points, "control points")):
        if path is not None and not Path(path).is_file():
            raise MocapError(f"{path}: no such {what} file")
    with contextlib.ExitStack() as stack:
        client = stack.enter_context(_connect(scheduler)) if scheduler is not None else None
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise MocapError(f"{out_dir}: cannot create the output folder: {exc.strerror or exc}") from None
        stack.enter_context(_locked(out_dir))
        _remove_temporaries(out_dir)
        sessions = discover(archive, out_dir, rig=rig, nominal_rig=nominal_rig, points=points, options=options,
                            force=force)
        if not sessions:
            raise MocapError(f"{archive}: no recordings found (.mcap files or rosbag2 folders)")
        jobs = 0 if client is not None else max(1, min(jobs or default_jobs(), len(sessions)))
        plan = _Plan(sessions, progress, early=jobs != 1)
        if client is not None:
            _run_dask(plan, client, scheduler, archive, out_dir)
        else:
            _run_local(plan, jobs)
        report = BatchReport([plan.results[s.path] for s in sessions], out_dir / "summary.csv")
        write_summary(report.sessions, report.summary_path)
    report.wall_s = time.perf_counter() - started
    return report
