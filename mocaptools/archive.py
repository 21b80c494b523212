"""The archive of a batch: its recordings found, told apart and paired.

**Discovery.** Every ``.mcap`` file and every rosbag2 folder (``metadata.yaml``
beside ``.mcap`` files) under the archive, hidden names and the output folder
left out, in sorted order (:func:`find_recordings`). Each is a calibration, a
wand or a capture session (:func:`session_kind`): the ``kind`` of its ``session``
metadata record, else its content (a ``control_points.csv`` attachment, or
commanded stage angles that hold still at poses spread over a wide range, make a
calibration; a ``wand.json`` attachment a wand session; anything else is a
capture). A file that cannot be read as a recording fails here.

**Pairing** (:func:`discover`). A capture takes the rig of the latest calibration
or wand session of its own folder that started (first frame stamp) at or before
it started; with ``rig`` every capture takes that rig instead. A wand session
is calibrated from its wand, as a calibration session is from its control
points, and its rig serves the captures paired with it alike. A capture with no
such session fails, and so does a calibration session without a nominal rig or
control points, or a wand session without a nominal rig or a wand file
(attached, or given for all). Each session's outputs go to
``OUT_DIR/<its path in the archive, without .mcap>/``.

A session that cannot be processed keeps its error as text (it goes into the
batch's summary); where the error says which input to give, it names it by the
parameter of :func:`discover` (```rig```, ```nominal_rig```, ```points```, ```wand```),
or as the caller's ``input_names`` call them (the command line: its flags).
"""

from __future__ import annotations

import datetime
import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Mapping, Optional, Sequence

from .errors import MocapError, name_inputs
from .sessions import KINDS, BatchOptions, Session

__all__ = ["find_recordings", "session_kind", "discover"]

#: The attachment that stands for each input a calibration or a wand session needs.
_ATTACHMENTS = {"nominal_rig": "rig.json", "points": "control_points.csv", "wand": "wand.json"}
_SWEEP_HELD = 0.3                    # a calibration sweep's commands hold still this often ...
_SWEEP_SPAN_RAD = math.radians(60)   # ... over at least this range of one joint


def find_recordings(archive, exclude: Sequence = ()) -> list[Path]:
    """Every recording under ``archive``, sorted: ``.mcap`` files and rosbag2 folders.

    A folder holding ``metadata.yaml`` and a ``.mcap`` file is a rosbag2 recording
    (not searched further). Names starting with ``.`` and the folders in
    ``exclude`` are left out; symbolic links to folders are not followed.

    Parameters
    ----------
    archive : str or os.PathLike
        The folder searched. It is not itself taken as a rosbag2 recording.
    exclude : sequence of str or os.PathLike
        Folders not searched (the batch's output folder), compared as absolute paths.

    Returns
    -------
    list of Path
        The ``.mcap`` files and rosbag2 folders found, sorted; empty where ``archive`` does
        not exist (folders that cannot be listed are skipped, not raised).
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
    calibration, a wand or a capture session, and what told.

    The ``kind`` of its ``session`` metadata record; else a ``control_points.csv``
    attachment (calibration) or a ``wand.json`` attachment (wand); else its
    commanded stage angles: a calibration sweep holds every joint still at poses
    (at least 30 % of consecutive commands equal) over a wide range (at least
    60 deg on some joint); else a capture.
    """
    import numpy as np

    kind = recording.metadata.get("session", {}).get("kind")
    if kind in KINDS:
        return kind, "session metadata"
    if "control_points.csv" in recording.attachments:
        return "calibration", "control_points.csv attachment"
    if "wand.json" in recording.attachments:
        return "wand", "wand.json attachment"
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


def _open_session(path: Path, archive: Path) -> tuple[Session, frozenset]:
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


def discover(archive, out_dir, *, rig=None, nominal_rig=None, points=None, wand=None,
             options: BatchOptions = BatchOptions(), force: bool = False,
             input_names: Optional[Mapping[str, str]] = None) -> list[Session]:
    """Find, classify and pair every session of ``archive`` (see the module docstring).

    Parameters
    ----------
    archive : path
        The archive folder.
    out_dir : path
        The output folder (left out of the search when it lies inside the archive).
    rig : path, optional
        A calibrated rig for every capture, instead of pairing.
    nominal_rig : path, optional
        Nominal rig for calibration and wand sessions without a ``rig.json``
        attachment (rosbag2 folders).
    points : path, optional
        Control points for calibration sessions without a ``control_points.csv`` attachment.
    wand : path, optional
        Wand file (FORMAT.md section 5) for wand sessions without a ``wand.json`` attachment.
    options : BatchOptions
        Given to every session.
    force : bool
        Process every session again, even those whose outputs are complete.
    input_names : mapping of str to str, optional
        What to call the parameters ``rig``, ``nominal_rig``, ``points`` and
        ``wand`` in a session's error that asks for one (the command line gives
        its flags); default the parameter's name, backquoted.

    Returns
    -------
    list of Session
        In path order; ``error`` set on those that cannot be processed.
    """
    archive = Path(os.path.abspath(archive))
    out_dir = Path(os.path.abspath(out_dir))
    found = [_open_session(p, archive) for p in find_recordings(archive, exclude=[out_dir])]
    looked = [s for s, _ in found]
    attachments = {s.path: names for s, names in found}
    names = _output_names(looked)
    calibrations: dict[str, list[Session]] = {}
    for s in looked:
        if s.calibrates:
            calibrations.setdefault(s.folder, []).append(s)
    sessions = []
    for s in looked:
        s = replace(s, out_dir=str(out_dir / names[s.path]), options=options, force=force)
        if s.calibrates:
            s = _with_inputs(s, attachments[s.path], nominal_rig=nominal_rig, points=points, wand=wand,
                             input_names=input_names)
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
                                         f"(at {_when(s.start_ns)}); give the rig with {_input('rig', input_names)}")
        sessions.append(s)
    return sessions


def _with_inputs(s: Session, has: frozenset, *, nominal_rig, points, wand,
                 input_names: Optional[Mapping[str, str]]) -> Session:
    """A calibration or wand session with the inputs given for all that it has no attachment of
    (its nominal rig, and its control points or its wand), or the error that asks for one missing."""
    if s.kind == "wand":
        given = {"nominal_rig": nominal_rig, "wand": wand}
    else:
        given = {"nominal_rig": nominal_rig, "points": points}
    s = replace(s, **{option: None if _ATTACHMENTS[option] in has else _abs(path) for option, path in given.items()})
    for option in given:
        if _ATTACHMENTS[option] not in has and getattr(s, option) is None and not s.error:
            s = replace(s, error=f"{s.path}: a {s.kind} session without a {_ATTACHMENTS[option]} attachment; "
                                 f"give it with {_input(option, input_names)}")
    return s


def _input(parameter: str, names: Optional[Mapping[str, str]]) -> str:
    """How a session's error names the parameter a caller gives (:func:`mocaptools.errors.name_inputs`)."""
    return name_inputs("{" + parameter + "}", [parameter], names)


def _abs(path) -> Optional[str]:
    return None if path is None else os.path.abspath(path)
