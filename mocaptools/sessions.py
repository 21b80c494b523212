"""The records of a batch: its options, its sessions, their results and its report.

:class:`BatchOptions` are the options that change a session's outputs,
:class:`Session` one recording of the archive and what is to be done with it,
:class:`SessionResult` what became of it (a row of ``summary.csv``) and
:class:`BatchReport` the results of a whole batch. Here too are the names of the
files each kind of session writes, and the columns of the summary.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

__all__ = [
    "BatchOptions", "Session", "SessionResult", "BatchReport", "KINDS", "CALIBRATING_KINDS", "SUMMARY_COLUMNS",
    "CALIBRATION_OUTPUTS", "MOTORS_OUTPUTS", "CAPTURE_OUTPUTS", "MARKER_OUTPUTS",
]

#: The kinds of a session that can be read.
KINDS = ("calibration", "capture", "wand")
#: The kinds of a session that are calibrated into a rig for the captures paired with them: a
#: calibration session (from its control points) and a wand session (from its wand).
CALIBRATING_KINDS = ("calibration", "wand")
#: What a calibration session (or a wand session) writes.
CALIBRATION_OUTPUTS = ("rig.json", "calibration.txt", "calibration_residuals.png")
#: What a capture session writes (`BatchOptions.capture_outputs` adds the marker files asked
#: for); the motors part depends on the recording alone.
MOTORS_OUTPUTS = ("motors.png", "motors.json", "motors.csv")
CAPTURE_OUTPUTS = ("markers.csv", "coverage.json") + MOTORS_OUTPUTS
#: The marker files a capture writes beside ``markers.csv`` on request (`BatchOptions.c3d`, `.trc`).
MARKER_OUTPUTS = ("markers.c3d", "markers.trc")
#: The markers a capture's early step detected (`mocaptools.scanning.spool_events`), in its folder
#: until the capture is reconstructed from them: a temporary file, as those a killed run leaves.
DETECTED = ".detected.part"
#: The columns of ``summary.csv``; all but ``status`` and ``wall_s`` are the same
#: whether a session was processed or skipped.
SUMMARY_COLUMNS = ("path", "kind", "status", "duration_s", "markers", "rms_px", "coverage_ratio", "wall_s",
                   "error", "calibration", "note")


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

        A wand session has a calibration session's (its ``method`` must be ``"ours"``).

        The marker files and their up axis are there only for a capture that
        writes C3D or TRC files, so that a capture that writes ``markers.csv``
        alone has the fingerprint it always had.
        """
        if kind in CALIBRATING_KINDS:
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
        ``calibration``, ``capture``, ``wand``, or ``unknown`` when it cannot be read.
    out_dir : str
        Absolute path of its output folder.
    start_ns : int or None
        Stamp of its first frame.
    error : str
        Why it cannot be processed (unreadable, no calibration); empty otherwise.
    note : str
        What to know about it (e.g. that it is truncated).
    calibration : str
        A capture's paired calibration or wand session (its ``path``), or the rig file given.
    rig : str or None
        A capture's rig file, when given for every capture.
    nominal_rig, points : str or None
        A calibration's (or a wand session's) nominal rig, and a calibration's control
        points, when it has no such attachment.
    wand : str or None
        A wand session's wand file, when it has no ``wand.json`` attachment.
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
    wand: Optional[str] = None
    options: BatchOptions = BatchOptions()
    force: bool = False
    bytes: int = 0

    @property
    def folder(self) -> str:
        """The archive folder holding it (pairing stays within one folder)."""
        return self.path.rsplit("/", 1)[0] if "/" in self.path else ""

    @property
    def calibrates(self) -> bool:
        """Whether it is calibrated into a rig for captures (:data:`CALIBRATING_KINDS`)."""
        return self.kind in CALIBRATING_KINDS


@dataclass
class SessionResult:
    """What became of one session: a row of the summary.

    ``rig_path`` is the rig a calibration (or wand) session wrote, for its captures.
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
    """The results of :func:`~mocaptools.batch.run_batch`, one per session in path order."""

    sessions: list[SessionResult]
    summary_path: Path
    wall_s: float = 0.0

    @property
    def failed(self) -> list[SessionResult]:
        """The sessions that failed."""
        return [s for s in self.sessions if s.status == "failed"]

    def counts(self) -> dict[str, int]:
        """How many sessions ended in each status (``ok``, ``skipped``, ``failed``)."""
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
