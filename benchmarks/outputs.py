"""Digests of every output of every ``mocap`` command, to show that a change of the code changes none.

Runs the command line of one code tree on small fixed-seed simulated sessions and
records the SHA-256 of every file each command writes, of its stdout and stderr,
and its exit status. Two such records, from two trees run on the very same input
files, compare output by output:

    python benchmarks/outputs.py [--tree PATH] [--sessions DIR] --out BASE.json
    python benchmarks/outputs.py --tree OTHER --compare BASE.json [--out OTHER.json]
    python benchmarks/outputs.py --from OTHER.json --compare BASE.json     (no run)
    python benchmarks/outputs.py --list                                    (the steps)

``--tree PATH`` is the code tree to run: every command is
``python -m mocaptools.cli ...`` with ``PYTHONPATH=PATH`` (the tree must hold
``mocaptools/cli``, in a worktree a symbolic link to ``cli/``); default: the tree
holding this script. ``--compare`` prints every output that differs (with the
changed lines of a differing stdout or stderr) and exits 1 if any does; it also
prints, and never fails on, whether the 3D markers of ``mocap export`` (step
``export``, decoded from its ``/markers`` spheres) equal the rows of ``mocap
reconstruct``'s ``markers.csv`` (step ``reconstruct-csv``): the same
``(time_ns, track)`` pairs, positions equal to the CSV's precision (``%.6f``:
within 0.5 um). ``--skip STEP ...`` / ``--only STEP ...`` choose the steps (a step
not run is reported as skipped, not counted as a difference); ``--jobs N`` runs N
commands at once (default 2; steps that share an output folder run in order);
``--keep`` keeps the work folder. The first run in a fresh tree also compiles its
numba kernels (minutes on a busy machine): its outputs are the same.

Inputs. The sessions (``--sessions``, default ``/tmp/outputs_sessions``) are
simulated once, by the tree of the first run, and reused by every later run, so
that all trees read the same bytes; the record holds their digests, and a
comparison of records made from different inputs says so. Beside the simulated
sessions the folder holds inputs made from them once by the same tree: a rig
calibrated from ``cal`` and the markers reconstructed with it from ``cap``,
``small``, ``walk`` and ``walk-fixed`` (the commands that take a rig or a markers
file read these, so that a change in one command does not spread into the inputs
of the others), ``walk`` cut off at 60 % of its bytes, and a batch archive:
``studio/`` with the calibration, captures that start after it (copies with
their stamps shifted by whole minutes), a rosbag2 folder and a capture cut off;
``orphan/`` with a capture and no calibration (it fails); every file's
modification time set to 2023-11-14 22:13:20 UTC (batch manifests record it).
Commands run in a fresh work folder holding a link ``sessions`` to the sessions
folder, with relative paths, except the batch archive, given by its absolute path
in the sessions folder: the rig a batch calibrates records its recording's
absolute path, and the manifests of the captures its digest, so records compare
only when made with the same sessions folder. Every command with ``--workers`` or
``--jobs`` gets 2.

What is normalised before hashing, and nothing else (each entry of the record
lists the rules that changed it):

- ``wall``: wall-clock times in stdout. ``mocap reconstruct`` (and the
  reconstruction line of ``mocap demo``): the ``X s wall, Yx real time`` of its
  summary; ``mocap export``: the ``X s wall`` at its summary's end; ``mocap
  batch``: the ``wall s`` column of its table (the values and the column's
  padding) and the ``in X s`` of its last line; ``mocap demo``: the seconds of
  the lines under ``wall time per stage:``; ``mocap calibrate``: its
  ``stages: ...`` line.
- ``wall_s``: the values of the ``wall_s`` column of a batch's ``summary.csv``
  (only when the CSV re-serialises to its exact bytes; else nothing).
- ``pdf-date``: the value of ``/CreationDate`` in PDF files (matplotlib writes
  the time of writing there).
- ``abspath``: the absolute paths of the work folder, the sessions folder and the
  tree, wherever they occur (stdout, stderr, any file), replaced by ``<WORK>``,
  ``<SESSIONS>``, ``<TREE>``. Only ``mocap batch`` writes them today: the
  ``wrote .../summary.csv`` of its stdout, the recordings named in its warnings,
  and ``calibration.recording`` in the rig it calibrates.

Not normalised: PNG files (matplotlib's carry only a ``Software`` text chunk),
MCAP files (every log and publish time is a message stamp, attachments carry
times 0, no write time anywhere), batch manifests (their only times are the
fixed modification times of the inputs and recording durations), C3D, TRC,
Parquet, JSON and CSV outputs, the durations of recordings in any report. Every
``.mcap`` output also gets a digest of its decoded content (``messages_sha256``:
header, schemas, channels with their metadata, every message's topic, times,
sequence and bytes, metadata and attachment records; independent of chunking and
compression), which the comparison shows beside a differing byte digest.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import difflib
import fcntl
import hashlib
import io
import json
import os
import platform
import re
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

FORMAT = "mocaptools-outputs"
VERSION = 1
DEFAULT_SESSIONS = Path(tempfile.gettempdir()) / "outputs_sessions"
STEP_TIMEOUT_S = 3600     # a hang guard: a busy machine makes the demo take 15 min and more
#: The modification time of every archive file (batch manifests record it).
ARCHIVE_MTIME_S = 1_700_000_000
#: Bumped whenever the sessions below change, so that a stale cache is rebuilt.
SESSIONS_VERSION = 1

#: ``mocap simulate`` arguments of every cached session (3 cameras of the seed-1 studio).
SIMULATED = {
    "cal": ["calibration", "--seed", "1", "--fps", "4", "--seconds", "6", "--cameras", "3"],
    "sweep": ["calibration", "--seed", "1", "--fps", "4", "--seconds", "6", "--cameras", "3", "--sweep"],
    # 150 time steps: more than one reconstruction batch (128 steps), several 32 MB read spans
    "cap": ["capture", "--seed", "1", "--fps", "100", "--seconds", "1.5", "--cameras", "3"],
    "walk": ["capture", "--seed", "1", "--fps", "10", "--seconds", "4", "--cameras", "3"],
    "walk-fixed": ["capture", "--seed", "1", "--fps", "10", "--seconds", "4", "--cameras", "3", "--fixed"],
    "small": ["capture", "--seed", "1", "--fps", "50", "--seconds", "0.3", "--cameras", "3"],
}
RIG = "sessions/rig.json"
CAP, WALK, FIXED = "sessions/cap/capture.mcap", "sessions/walk/capture.mcap", "sessions/walk-fixed/capture.mcap"
CAL, SWEEP = "sessions/cal/calibration.mcap", "sessions/sweep/calibration.mcap"
SMALL = "sessions/small/capture.mcap"
DAMAGED = "sessions/damaged/capture.mcap"
ARCHIVE = "sessions/archive"
MARKERS = {name: f"sessions/markers/{name}.csv" for name in ("cap", "small", "walk", "walk-fixed")}
COMMANDS = ("batch", "calibrate", "coverage", "demo", "export", "figures", "info", "motors", "reconstruct", "refine",
            "simulate")


# ----------------------------------------------------------------------------- hashing

def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def mcap_messages_sha256(path: Path) -> Optional[str]:
    """The digest of an MCAP file's decoded content (see the module docstring), or None if unreadable."""
    from mcap.reader import make_reader

    digest = hashlib.sha256()

    def add(*parts) -> None:
        for part in parts:
            data = part if isinstance(part, bytes) else repr(part).encode()
            digest.update(struct.pack("<Q", len(data)) + data)

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            header = reader.get_header()
            add("header", header.profile, header.library)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                add("message", channel.topic, channel.message_encoding, sorted(channel.metadata.items()),
                    schema.name if schema else None, schema.encoding if schema else None,
                    schema.data if schema else b"", message.log_time, message.publish_time, message.sequence,
                    message.data)
            for record in reader.iter_metadata():
                add("metadata", record.name, sorted(record.metadata.items()))
            for record in reader.iter_attachments():
                add("attachment", record.name, record.media_type, record.log_time, record.create_time, record.data)
    except Exception:           # a damaged or foreign file: its byte digest stands alone
        return None
    return digest.hexdigest()


# ----------------------------------------------------------------------------- normalisation

_RECONSTRUCT_WALL = re.compile(r"; [0-9.]+ s wall, [0-9.]+x real time")
_EXPORT_WALL = re.compile(r"(\d+ messages); [0-9.]+ s wall$", re.M)
_CALIBRATE_STAGES = re.compile(r"^stages: .*$", re.M)
_BATCH_TOTAL = re.compile(r"(\d+ sessions: .* failed) in [0-9.]+ s;")
_BATCH_HEADER = re.compile(r"\s+wall s\s+calibration$")
_BATCH_ROW = re.compile(r"\s+\S+\s+(\S+)$")
_DEMO_STAGE = re.compile(r"^(    .{22} ) *[0-9.]+ s$")
_PDF_DATE = re.compile(rb"/CreationDate \(D:[0-9]{14}[^)]*\)")


@dataclass
class Normaliser:
    """Replaces what legitimately changes from run to run; notes which rules changed something."""

    paths: dict[str, str]                       # absolute path -> placeholder
    applied: list[str] = field(default_factory=list)

    def _note(self, rule: str, before, after) -> None:
        if before != after and rule not in self.applied:
            self.applied.append(rule)

    def abspaths(self, data: bytes) -> bytes:
        out = data
        for path, placeholder in sorted(self.paths.items(), key=lambda kv: -len(kv[0])):
            out = out.replace(path.encode(), placeholder.encode())
        self._note("abspath", data, out)
        return out

    def stdout(self, command: str, text: str) -> str:
        before = text
        if command in ("reconstruct", "demo"):
            text = _RECONSTRUCT_WALL.sub("; <wall> s wall, <speed>x real time", text)
        if command == "export":
            text = _EXPORT_WALL.sub(r"\1; <wall> s wall", text)
        if command == "calibrate":
            text = _CALIBRATE_STAGES.sub("stages: <wall>", text)
        if command == "batch":
            text = batch_table(text)
        if command == "demo":
            text = demo_stages(text)
        self._note("wall", before, text)
        return text

    def file(self, rel: str, data: bytes) -> bytes:
        data = self.abspaths(data)
        if rel.endswith(".pdf"):
            out = _PDF_DATE.sub(b"/CreationDate (D:<date>)", data)
            self._note("pdf-date", data, out)
            data = out
        if rel.endswith("summary.csv"):
            out = summary_csv(data)
            self._note("wall_s", data, out)
            data = out
        return data


def batch_table(text: str) -> str:
    """``mocap batch``'s table with its ``wall s`` column (values and padding) and total time replaced."""
    lines = text.split("\n")
    total = next((i for i, line in enumerate(lines) if _BATCH_TOTAL.search(line)), None)
    if total is None or not lines or not _BATCH_HEADER.search(lines[0]):
        return text
    n = int(lines[total].split()[0])
    lines[0] = _BATCH_HEADER.sub("  wall s  calibration", lines[0])
    for i in range(1, min(1 + n, len(lines))):
        lines[i] = _BATCH_ROW.sub(r"  <wall_s>  \1", lines[i])
    lines[total] = _BATCH_TOTAL.sub(r"\1 in <wall> s;", lines[total])
    return "\n".join(lines)


def demo_stages(text: str) -> str:
    """``mocap demo``'s stdout with the seconds under ``wall time per stage:`` replaced."""
    lines = text.split("\n")
    try:
        i = lines.index("  wall time per stage:") + 1
    except ValueError:
        return text
    while i < len(lines) and lines[i].strip():
        lines[i] = _DEMO_STAGE.sub(r"\1<wall> s", lines[i])
        i += 1
    return "\n".join(lines)


def summary_csv(data: bytes) -> bytes:
    """A batch ``summary.csv`` with its ``wall_s`` values replaced, if it re-serialises exactly."""
    text = data.decode("utf-8", "surrogateescape")
    rows = list(csv.reader(io.StringIO(text, newline="")))

    def write(rows) -> str:
        out = io.StringIO()
        csv.writer(out, lineterminator="\n").writerows(rows)
        return out.getvalue()

    if not rows or "wall_s" not in rows[0] or write(rows) != text:
        return data
    column = rows[0].index("wall_s")
    for row in rows[1:]:
        if len(row) > column and row[column]:
            row[column] = "<wall_s>"
    return write(rows).encode("utf-8", "surrogateescape")


# ----------------------------------------------------------------------------- the sessions

def shifted_copy(src: Path, dst: Path, seconds: int, *, keep_records: bool = True) -> None:
    """Copy an MCAP recording with every header stamp and log time moved by whole ``seconds``.

    Every message of a simulated recording starts with a ``std_msgs/Header``, whose
    ``stamp.sec`` follows the 4-byte CDR encapsulation. ``keep_records``: also copy
    the metadata and attachment records (a rosbag2 recording has none).
    """
    from mcap.reader import make_reader
    from mcap.writer import Writer

    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        header = reader.get_header()
        writer = Writer(g)
        writer.start(profile=header.profile, library=header.library)
        if keep_records:
            for record in reader.iter_metadata():
                writer.add_metadata(record.name, record.metadata)
            for record in reader.iter_attachments():
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                      record.data)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in channels:
                sid = 0
                if schema is not None:
                    if schema.id not in schemas:
                        schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                    sid = schemas[schema.id]
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid,
                                                               dict(channel.metadata))
            data = bytearray(message.data)
            (sec,) = struct.unpack_from("<i", data, 4)
            struct.pack_into("<i", data, 4, sec + seconds)
            writer.add_message(channels[channel.id], message.log_time + seconds * 10**9, bytes(data),
                               message.publish_time + seconds * 10**9, message.sequence)
        writer.finish()


def cut_copy(src: Path, dst: Path, fraction: float = 0.6) -> None:
    """The first ``fraction`` of the bytes of ``src``: a recording cut off (no summary, a chunk cut short)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    data = src.read_bytes()
    dst.write_bytes(data[:int(len(data) * fraction)])


def build_archive(root: Path) -> None:
    """A batch archive: one studio folder (a calibration, captures after it, a rosbag2 folder,
    a truncated capture) and a folder with a capture and no calibration."""
    studio = root / "archive" / "studio"
    studio.mkdir(parents=True)
    shutil.copyfile(root / "cal" / "calibration.mcap", studio / "calibration.mcap")
    shifted_copy(root / "walk" / "capture.mcap", studio / "walk00.mcap", 600)
    shifted_copy(root / "small" / "capture.mcap", studio / "bag" / "bag_0.mcap", 1800, keep_records=False)
    (studio / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n")
    shifted_copy(root / "small" / "capture.mcap", root / "archive" / "cut.part", 2400)
    cut_copy(root / "archive" / "cut.part", studio / "cut.mcap")
    (root / "archive" / "cut.part").unlink()
    shifted_copy(root / "small" / "capture.mcap", root / "archive" / "orphan" / "capture.mcap", 3000)
    for path in sorted((root / "archive").rglob("*")):
        if path.is_file():
            os.utime(path, (ARCHIVE_MTIME_S, ARCHIVE_MTIME_S))


def session_spec() -> dict:
    return {"version": SESSIONS_VERSION, "simulated": SIMULATED, "archive_mtime_s": ARCHIVE_MTIME_S}


def tree_files(root: Path, skip: tuple[str, ...] = ()) -> list[Path]:
    """Every file under ``root`` (symbolic links to files included, not followed into folders), sorted."""
    found = []
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        for name in sorted(files):
            path = Path(folder) / name
            if path.relative_to(root).as_posix() not in skip:
                found.append(path)
    return found


def session_digests(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): file_sha256(p)
            for p in tree_files(root, skip=("sessions.json", ".lock"))}


def build_sessions(root: Path, runner: "Runner") -> None:
    """Simulate the sessions and make the derived inputs into ``root`` (emptied first)."""
    for path in sorted(root.iterdir()) if root.exists() else ():
        if path.name != ".lock":
            shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    for name, args in SIMULATED.items():
        runner.check(["simulate", args[0], f"sessions/{name}", *args[1:]])
    runner.check(["calibrate", CAL, "-o", RIG, "--workers", "2"])
    (root / "markers").mkdir()
    for name, markers in MARKERS.items():
        runner.check(["reconstruct", f"sessions/{name}/capture.mcap", "--rig", RIG, "-o", markers, "--workers", "2"])
    cut_copy(root / "walk" / "capture.mcap", root / "damaged" / "capture.mcap")
    build_archive(root)


@contextlib.contextmanager
def locked(root: Path):
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def ensure_sessions(root: Path, runner: "Runner") -> dict:
    """The cached sessions (built by ``runner``'s tree when missing or stale): their record."""
    with locked(root):
        index = root / "sessions.json"
        try:
            record = json.loads(index.read_text())
        except (OSError, ValueError):
            record = None
        if record is None or record.get("spec") != session_spec():
            log(f"simulating the sessions into {root} with {runner.tree} (once)")
            build_sessions(root, runner)
            record = {"spec": session_spec(), "made_by": runner.tree_info(), "files": session_digests(root)}
            index.write_text(json.dumps(record, indent=2) + "\n")
        return record


# ----------------------------------------------------------------------------- running commands

def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class Runner:
    """Runs ``python -m mocaptools.cli`` of one tree in one work folder."""

    def __init__(self, tree: Path, work: Path):
        self.tree = tree
        self.work = work
        self.env = dict(os.environ, PYTHONPATH=str(tree))

    def run(self, argv: list[str], timeout: float = STEP_TIMEOUT_S) -> tuple[Optional[int], bytes, bytes, float]:
        started = time.perf_counter()
        try:
            done = subprocess.run([sys.executable, "-m", "mocaptools.cli", *argv], cwd=self.work, env=self.env,
                                  stdin=subprocess.DEVNULL, capture_output=True, timeout=timeout)
            status, stdout, stderr = done.returncode, done.stdout, done.stderr
        except subprocess.TimeoutExpired as exc:
            status, stdout, stderr = None, exc.stdout or b"", (exc.stderr or b"") + b"\n[timed out]"
        return status, stdout, stderr, time.perf_counter() - started

    def check(self, argv: list[str]) -> None:
        status, stdout, stderr, _ = self.run(argv)
        if status != 0:
            sys.exit(f"mocap {' '.join(argv)} failed ({status}):\n{stdout.decode()}{stderr.decode()}")

    def tree_info(self) -> dict:
        def git(*args) -> str:
            done = subprocess.run(["git", "-C", str(self.tree), *args], capture_output=True, text=True)
            return done.stdout.strip() if done.returncode == 0 else ""

        return {"path": str(self.tree), "commit": git("rev-parse", "HEAD"),
                "changed_files": len(git("status", "--porcelain").splitlines())}

    def check_tree(self) -> None:
        if not (self.tree / "mocaptools" / "cli").exists():
            sys.exit(f"{self.tree}: expected a code tree with mocaptools/cli (a link to cli/), found none")
        done = subprocess.run([sys.executable, "-c", "import mocaptools; print(mocaptools.__file__)"],
                              env=self.env, cwd=self.work, capture_output=True, text=True)
        where = Path(done.stdout.strip() or "?").resolve()
        if not where.is_relative_to(self.tree.resolve()):
            sys.exit(f"PYTHONPATH={self.tree} imports mocaptools from {where}, not from the tree")


# ----------------------------------------------------------------------------- the steps

@dataclass(frozen=True)
class Step:
    """One command; its outputs are every file under ``outputs`` (default ``out/<name>``) after it ran."""

    name: str
    argv: tuple[str, ...]
    outputs: str = ""

    @property
    def folder(self) -> str:
        return self.outputs or f"out/{self.name}"


def _o(name: str, file: str) -> str:
    return f"out/{name}/{file}"


def steps() -> list[Step]:
    """Every command that writes outputs, with the options that change them.

    ``<SESSIONS>`` in an argument stands for the sessions folder's absolute path.
    """
    s: list[Step] = []

    def add(name: str, *argv: str, outputs: str = "") -> None:
        s.append(Step(name, tuple(argv), outputs))

    for group in (_fitting_steps, _reconstruction_steps, _other_steps):
        group(add)
    return s


def _fitting_steps(add) -> None:
    # calibration: the rig, the table, the residuals
    add("calibrate", "calibrate", CAL, "-o", _o("calibrate", "rig.json"), "--report",
        _o("calibrate", "residuals.png"), "--workers", "2")
    add("calibrate-sweep", "calibrate", SWEEP, "-o", _o("calibrate-sweep", "rig.json"), "--report",
        _o("calibrate-sweep", "residuals.png"), "--workers", "2")
    add("calibrate-paper", "calibrate", CAL, "--method", "paper", "-o", _o("calibrate-paper", "rig.json"),
        "--report", _o("calibrate-paper", "residuals.png"), "--workers", "2")
    add("calibrate-options", "calibrate", CAL, "--rig", "sessions/cal/nominal_rig.json", "--points",
        "sessions/cal/control_points.csv", "--lens", "8", "--harmonics", "on", "--no-reflections",
        "-o", _o("calibrate-options", "rig.json"), "--workers", "2")
    add("calibrate-fixed-gains", "calibrate", CAL, "--lens", "5", "--harmonics", "off", "--no-k3",
        "--no-joint-scale", "-o", _o("calibrate-fixed-gains", "rig.json"), "--workers", "2")
    # refine
    add("refine", "refine", WALK, "--rig", RIG, "-o", _o("refine", "rig.json"))
    add("refine-axes", "refine", WALK, "--rig", RIG, "--axes", "--max-steps", "30", "--min-views", "2",
        "--gate-px", "1.5", "-o", _o("refine-axes", "rig.json"))


def _reconstruction_steps(add) -> None:
    # reconstruct: the long capture (several batches and read spans) to CSV, with the matching
    # options; the short one to every other format, both up axes, the static reflections kept
    add("reconstruct-csv", "reconstruct", CAP, "--rig", RIG, "-o", _o("reconstruct-csv", "markers.csv"),
        "--workers", "2")
    add("reconstruct-options", "reconstruct", CAP, "--rig", RIG, "--min-views", "2", "--gate-px", "1.5",
        "--fill-gaps", "3", "-o", _o("reconstruct-options", "markers.csv"), "--workers", "2")
    for fmt in ("parquet", "c3d", "trc"):
        add(f"reconstruct-{fmt}", "reconstruct", SMALL, "--rig", RIG, "-o", _o(f"reconstruct-{fmt}", f"markers.{fmt}"),
            "--workers", "2")
    add("reconstruct-c3d-up-y", "reconstruct", SMALL, "--rig", RIG, "--up", "y",
        "-o", _o("reconstruct-c3d-up-y", "markers.c3d"), "--workers", "2")
    add("reconstruct-keep-static-csv", "reconstruct", SMALL, "--rig", RIG, "--keep-static",
        "-o", _o("reconstruct-keep-static-csv", "markers.csv"), "--workers", "2")
    add("reconstruct-keep-static-trc", "reconstruct", WALK, "--rig", RIG, "--fill-gaps", "2", "--keep-static",
        "--up", "y", "-o", _o("reconstruct-keep-static-trc", "markers.trc"), "--workers", "2")
    add("reconstruct-damaged", "reconstruct", DAMAGED, "--rig", RIG, "-o", _o("reconstruct-damaged", "markers.csv"),
        "--workers", "2")
    add("reconstruct-rosbag2", "reconstruct", f"{ARCHIVE}/studio/bag", "--rig", RIG,
        "-o", _o("reconstruct-rosbag2", "markers.csv"), "--workers", "2")
    # coverage: counterfactual, against a fixed recording, from given markers
    add("coverage", "coverage", WALK, "--rig", RIG, "-o", _o("coverage", "coverage.json"), "--figure",
        _o("coverage", "coverage.png"), "--workers", "2")
    add("coverage-fixed", "coverage", WALK, "--rig", RIG, "--fixed", FIXED, "--trim", "0.05",
        "-o", _o("coverage-fixed", "coverage.json"), "--figure", _o("coverage-fixed", "coverage.pdf"),
        "--workers", "2")
    add("coverage-markers", "coverage", WALK, "--rig", RIG, "--markers", MARKERS["walk"], "--fixed", FIXED,
        "--fixed-markers", MARKERS["walk-fixed"], "-o", _o("coverage-markers", "coverage.json"), "--workers", "2")
    # motors
    add("motors", "motors", WALK, "-o", _o("motors", "motors.png"))
    add("motors-pdf", "motors", FIXED, "-o", _o("motors-pdf", "motors.pdf"))
    # export: reconstructed on the fly (compared with reconstruct-csv), from files, with images
    add("export", "export", CAP, "--rig", RIG, "-o", _o("export", "view.mcap"))
    add("export-markers", "export", SMALL, "--rig", RIG, "--markers", MARKERS["small"], "--with-images",
        "--trail-s", "0", "-o", _o("export-markers", "view.mcap"))
    add("export-truth", "export", SMALL, "--rig", RIG, "--markers", "sessions/small/truth_markers.csv",
        "--trail-s", "1.5", "-o", _o("export-truth", "view.mcap"))
    add("export-min-views", "export", SMALL, "--rig", RIG, "--min-views", "2",
        "-o", _o("export-min-views", "view.mcap"))
    # info
    for name, path in (("cal", CAL), ("cap", CAP), ("damaged", DAMAGED), ("rosbag2", f"{ARCHIVE}/studio/bag")):
        add(f"info-{name}", "info", path)


def _other_steps(add) -> None:
    # figures
    add("figures", "figures", "--calibration", CAL, "--capture", WALK, "--fixed", FIXED, "-o", "out/figures",
        "--workers", "2")
    # batch: a fresh run, a resumed one (all skipped), one with other options into the same folder;
    # the archive by absolute path, as the calibrated rig.json records its recording's path
    archive = "<SESSIONS>/archive"
    add("batch", "batch", archive, "-o", "out/batch", "--jobs", "2", "--c3d", "--trc")
    add("batch-resume", "batch", archive, "-o", "out/batch", "--jobs", "2", "--c3d", "--trc", outputs="out/batch")
    add("batch-rig-up-y", "batch", archive, "-o", "out/batch", "--jobs", "2", "--trc", "--up", "y",
        "--rig", RIG, "--min-views", "2", outputs="out/batch")
    # simulate (the sessions above are simulated once; these by every tree)
    add("simulate-sweep-ideal", "simulate", "calibration", "out/simulate-sweep-ideal", "--seed", "2", "--fps", "2",
        "--seconds", "3", "--cameras", "2", "--sweep", "--ideal")
    add("simulate-capture-options", "simulate", "capture", "out/simulate-capture-options", "--seed", "2",
        "--fps", "30", "--seconds", "0.1", "--cameras", "2", "--fixed", "--marker-mm", "20", "--no-blur",
        "--no-lens")
    # errors (exit 1, one line on stderr)
    add("error-calibrate-capture", "calibrate", CAP, "-o", _o("error-calibrate-capture", "rig.json"))
    add("error-export-min-views", "export", CAP, "--rig", RIG, "--min-views", "4",
        "-o", _o("error-export-min-views", "view.mcap"))
    add("error-reconstruct-rig", "reconstruct", CAP, "--rig", CAL, "-o", _o("error-reconstruct-rig", "markers.csv"))
    # the command line itself
    for command in ("", *COMMANDS):
        add(f"help-{command or 'mocap'}", *([command] if command else []), "--help")
    add("version", "--version")
    # the demo, as its test runs it (about a fifth of the run)
    add("demo", "demo", "out/demo", "--seed", "2", "--calibration-seconds", "6", "--capture-seconds", "0.05",
        "--walk-seconds", "1.5")


def text_entry(data: bytes) -> dict:
    return {"sha256": sha256(data), "text": data.decode("utf-8", "backslashreplace")}


def run_step(step: Step, runner: Runner, sessions: Path, paths: dict[str, str]) -> dict:
    folder = runner.work / step.folder
    folder.mkdir(parents=True, exist_ok=True)
    status, stdout, stderr, wall = runner.run([a.replace("<SESSIONS>", str(sessions)) for a in step.argv])
    entry: dict = {"argv": list(step.argv), "exit": status, "wall_s": round(wall, 1)}
    for name, data in (("stdout", stdout), ("stderr", stderr)):
        norm = Normaliser(paths)
        text = norm.abspaths(data).decode("utf-8", "surrogateescape")
        data = norm.stdout(step.argv[0], text).encode("utf-8", "surrogateescape") if name == "stdout" else \
            text.encode("utf-8", "surrogateescape")
        entry[name] = dict(text_entry(data), **({"normalised": norm.applied} if norm.applied else {}))
    files = {}
    for path in tree_files(folder):
        rel = path.relative_to(runner.work).as_posix()
        norm = Normaliser(paths)
        data = norm.file(rel, path.read_bytes())
        item: dict = {"sha256": sha256(data), "bytes": path.stat().st_size}
        if norm.applied:
            item["normalised"] = norm.applied
        if rel.endswith(".mcap"):
            item["messages_sha256"] = mcap_messages_sha256(path)
        files[rel] = item
    entry["files"] = files
    return entry


def run_steps(todo: list[Step], runner: Runner, sessions: Path, paths: dict[str, str], jobs: int) -> dict:
    """Run the steps, ``jobs`` at a time; steps that share an output folder run in order, one after another.

    The longest (the demo, then the batch runs) start first. Returns each step's entry by name.
    """
    chains: dict[str, list[Step]] = {}
    for step in todo:
        chains.setdefault(step.folder, []).append(step)
    order = sorted(chains.values(), key=lambda chain: (chain[0].name != "demo", len(chain) == 1))
    entries: dict = {}

    def run_chain(chain: list[Step]) -> None:
        for step in chain:
            entry = entries[step.name] = run_step(step, runner, sessions, paths)
            log(f"[{len(entries)}/{len(todo)}] {step.name}: exit {entry['exit']}, {len(entry['files'])} files, "
                f"{entry['wall_s']} s")

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for future in [pool.submit(run_chain, chain) for chain in order]:
            future.result()
    return entries


# ----------------------------------------------------------------------------- export vs reconstruct

def export_markers(path: Path) -> list[tuple[int, int, float, float, float]]:
    """The spheres of the ``/markers`` topic of an export: ``(time_ns, id, x, y, z)``, sorted."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rows = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, _channel, _message, decoded in reader.iter_decoded_messages(topics=["/markers"]):
            for m in decoded.markers:
                if m.ns == "markers" and m.action == 0:
                    t = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                    p = m.pose.position
                    rows.append((t, m.id, p.x, p.y, p.z))
    return sorted(rows)


def csv_markers(path: Path) -> list[tuple[int, int, float, float, float]]:
    with open(path, newline="") as f:
        rows = [(int(r["time_ns"]), int(r["track"]), float(r["x"]), float(r["y"]), float(r["z"]))
                for r in csv.DictReader(f)]
    return sorted(rows)


def export_vs_reconstruct(work: Path) -> dict:
    """Whether the export's markers (``out/export``) equal ``markers.csv`` (``out/reconstruct-csv``)."""
    try:
        exported = export_markers(work / "out/export/view.mcap")
        written = csv_markers(work / "out/reconstruct-csv/markers.csv")
    except Exception as exc:
        return {"equal": None, "why": f"cannot read: {type(exc).__name__}: {exc}"}
    keys_e, keys_w = [r[:2] for r in exported], [r[:2] for r in written]
    result = {"export_rows": len(exported), "csv_rows": len(written)}
    if keys_e != keys_w:
        e, w = set(keys_e), set(keys_w)
        result.update(equal=False, why=f"(time_ns, track) pairs differ: {len(e - w)} only in the export, "
                                       f"{len(w - e)} only in markers.csv, {len(e & w)} in both")
        return result
    worst = max((abs(a - b) for re_, rw in zip(exported, written) for a, b in zip(re_[2:], rw[2:])), default=0.0)
    result.update(equal=worst <= 0.5e-6 + 1e-12, max_abs_diff_m=worst,
                  why="same (time_ns, track) pairs; largest position difference "
                      f"{worst:.3g} m (the CSV's precision: 0.5e-6 m)")
    return result


# ----------------------------------------------------------------------------- comparison

def compare(base: dict, new: dict) -> int:
    """Print every output of ``new`` that differs from ``base``; the number of differences."""
    found: list[str] = []
    if base.get("sessions") != new.get("sessions"):
        found.append("inputs: the two runs did not read the same sessions (see 'sessions'); the rest is moot")
    if None is not base.get("sessions_folder") != new.get("sessions_folder") is not None:
        print(f"note: other sessions folders ({base.get('sessions_folder')} vs {new.get('sessions_folder')}): the "
              f"batch rig records its recording's absolute path, so the batch manifests differ")
    if base.get("inputs_modified") or new.get("inputs_modified"):
        found.append("inputs: a command of one run modified the sessions folder")
    skipped = set(base.get("skipped", [])) | set(new.get("skipped", []))
    names = list(base["steps"]) + [n for n in new["steps"] if n not in base["steps"]]
    n_outputs, not_run = 0, []
    for name in names:
        a, b = base["steps"].get(name), new["steps"].get(name)
        if a is None or b is None:
            if name in skipped:
                not_run.append(name)
            else:
                found.append(f"{name}: run only in the {'new' if a is None else 'base'} record")
            continue
        n_outputs += 3 + len(set(a["files"]) | set(b["files"]))
        found += compare_step(name, a, b)
    for line in found:
        print(line if line.startswith("    ") else f"differs: {line}")
    if not_run:
        print(f"skipped (not compared): {', '.join(not_run)}")
    n = sum(not line.startswith("    ") for line in found)
    print(f"{n} difference(s) among {n_outputs} outputs (exit statuses, stdout, stderr, files) "
          f"of {len(names) - len(not_run)} steps")
    return n


def compare_step(name: str, a: dict, b: dict) -> list[str]:
    """The differences of one step's two entries (lines starting with four spaces detail the one before)."""
    found = []
    if a["argv"] != b["argv"]:
        found.append(f"{name}: other arguments: {a['argv']} vs {b['argv']}")
    if a["exit"] != b["exit"]:
        found.append(f"{name}: exit status {a['exit']} vs {b['exit']}")
    for stream in ("stdout", "stderr"):
        if a[stream]["sha256"] != b[stream]["sha256"]:
            found.append(f"{name}: {stream}:")
            lines = difflib.unified_diff(a[stream]["text"].splitlines(), b[stream]["text"].splitlines(),
                                         "base", "new", lineterm="", n=0)
            found += [f"    {line}" for line in list(lines)[2:42]]
    for rel in sorted(set(a["files"]) | set(b["files"])):
        fa, fb = a["files"].get(rel), b["files"].get(rel)
        if fa is None or fb is None:
            found.append(f"{name}: {rel} written only in the {'new' if fa is None else 'base'} run")
        elif fa["sha256"] != fb["sha256"]:
            note = ""
            if "messages_sha256" in fa:
                same = fa["messages_sha256"] is not None and fa["messages_sha256"] == fb.get("messages_sha256")
                note = " (bytes differ, decoded MCAP content equal)" if same else " (decoded MCAP content differs)"
            found.append(f"{name}: {rel}: sha256 {fa['sha256'][:12]} ({fa['bytes']} bytes) vs "
                         f"{fb['sha256'][:12]} ({fb['bytes']} bytes){note}")
    return found


def print_markers_line(record: dict) -> None:
    m = record.get("export_vs_reconstruct", {})
    print(f"export markers equal reconstruct markers.csv: {m.get('equal')} "
          f"({m.get('export_rows')} vs {m.get('csv_rows')} rows; {m.get('why')})")


# ----------------------------------------------------------------------------- main

def collect(tree: Path, sessions: Path, work: Path, skip: set[str], jobs: int) -> dict:
    started = time.perf_counter()
    runner = Runner(tree, work)
    work.mkdir(parents=True, exist_ok=True)
    (work / "sessions").symlink_to(sessions.resolve(), target_is_directory=True)
    runner.check_tree()
    made = ensure_sessions(sessions, runner)
    paths = {str(work.resolve()): "<WORK>", str(work): "<WORK>", str(sessions.resolve()): "<SESSIONS>",
             str(sessions.absolute()): "<SESSIONS>", str(tree.resolve()): "<TREE>", str(tree.absolute()): "<TREE>"}
    inputs = session_digests(sessions)
    if inputs != made["files"]:
        sys.exit(f"{sessions}: the sessions do not match their record (sessions.json): remove the folder")
    record = {"format": FORMAT, "version": VERSION, "tree": runner.tree_info(),
              "sessions_folder": str(sessions.resolve()), "sessions": inputs,
              "sessions_made_by": made.get("made_by"), "skipped": sorted(skip),
              "python": sys.version.split()[0], "machine": platform.machine(), "steps": {}}
    todo = [s for s in steps() if s.name not in skip]
    entries = run_steps(todo, runner, sessions.resolve(), paths, jobs)
    record["steps"] = {step.name: entries[step.name] for step in todo}
    if session_digests(sessions) != inputs:
        log("warning: a command modified the sessions folder (its inputs)")
        record["inputs_modified"] = True
    record["export_vs_reconstruct"] = export_vs_reconstruct(work)
    record["wall_s"] = round(time.perf_counter() - started, 1)
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n\n".join(__doc__.split("\n\n")[1:3]))
    parser.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1],
                        help="the code tree to run (PYTHONPATH) [default: the tree of this script]")
    parser.add_argument("--sessions", type=Path, default=DEFAULT_SESSIONS,
                        help=f"the cached input sessions [default: {DEFAULT_SESSIONS}]")
    parser.add_argument("--out", type=Path, help="write the digests to this JSON file")
    parser.add_argument("--compare", type=Path, metavar="BASE.json", help="compare with these digests")
    parser.add_argument("--from", dest="from_", type=Path, metavar="FILE.json",
                        help="take the digests from this file instead of running")
    parser.add_argument("--skip", nargs="+", default=[], metavar="STEP", help="steps to leave out")
    parser.add_argument("--only", nargs="+", default=[], metavar="STEP", help="run only these steps")
    parser.add_argument("--jobs", type=int, default=2, help="commands run at once [default: 2]")
    parser.add_argument("--work", type=Path, help="the work folder (must not exist) [default: a new temporary one]")
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    parser.add_argument("--list", action="store_true", help="list the steps and exit")
    args = parser.parse_args()
    if args.list:
        for step in steps():
            print(f"{step.name:28} mocap {' '.join(step.argv)}")
        return
    names = [s.name for s in steps()]
    unknown = (set(args.skip) | set(args.only)) - set(names)
    if unknown:
        parser.error(f"no such step: {', '.join(sorted(unknown))}")
    if args.only:
        args.skip = [name for name in names if name not in args.only]
    if args.from_:
        record = json.loads(args.from_.read_text())
    else:
        work = args.work or Path(tempfile.mkdtemp(prefix="outputs_work_"))
        if args.work:
            work.mkdir(parents=True)
        try:
            record = collect(args.tree.absolute(), args.sessions.absolute(), work, set(args.skip), args.jobs)
        finally:
            if args.keep:
                log(f"kept the work folder {work}")
            else:
                shutil.rmtree(work, ignore_errors=True)
        log(f"{len(record['steps'])} steps in {record['wall_s']} s")
    if args.out:
        args.out.write_text(json.dumps(record, indent=1, sort_keys=False) + "\n")
    status = 0
    if args.compare:
        status = 1 if compare(json.loads(args.compare.read_text()), record) else 0
    print_markers_line(record)
    sys.exit(status)


if __name__ == "__main__":
    main()
