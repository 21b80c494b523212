"""Speed, memory and accuracy of `mocap reconstruct` on simulated captures, against the read floor.

For each compression of the chunks (default zstd, lz4 and none) and each
length (default 4 s and 16 s) a capture of the realistic studio (every
departure of real hardware on; ``--ideal``: the ideal studio) is simulated
with 6 cameras at 262 fps, or taken from the cache (``--cache``). Then, in
the same run, ``--repeat`` times each:

- ``mocap reconstruct --workers N`` with the true rig, in a subprocess whose
  whole process tree is sampled for its resident memory (wall time, CPU time
  of the tree, peak RSS);
- the bare read: mcap's own reader (``StreamReader``) going single-threaded
  through every record of the same file, decompressing every chunk and
  decoding nothing.

Printed per run (medians of the repeats): the bare read; the read floor, that
read divided by the workers (the read shared perfectly among them: what
reconstruct would take if reading were all it did, and perfectly parallel);
reconstruct's wall time; wall / floor; the real-time factor (recording length
/ wall); peak RSS; the accuracy against the truth (RMSE, recall, ghosts).

Then the CPU time per frame of each stage, measured once per run without
changing the library: each stage is replicated single-threaded in this
process on the same file, with the library's own calls, and timed on its own
with ``time.process_time``:

- decompression: the bare read's CPU (mcap's reader; nothing subtracted);
- parsing: the project's CDR decoders (``rosmsg.decode_image``,
  ``decode_joint_state``) on the bytes of every frame and joint state;
- detection: ``detection.detect_centres`` on every frame;
- assembly: ``Recording.assemble_steps`` (frames into time steps, the stage
  angles interpolated at every frame's stamp);
- matching: ``reconstruction.match_steps`` on the batches of time steps as
  reconstruct cuts them (each after the last steps of the one before);
- tracking: ``tracking.link_chunks`` on the matched points (their tables made
  as reconstruct makes them);
- filter: ``reflections.StaticFilter``, the fixed reflections left out (its
  spool on disk) and the tables of the output made;
- writing: the markers CSV (``markerfiles.open_points_writer``);
- start-up: the CPU of ``mocap reconstruct`` on a tiny recording (2 time
  steps), the kernels cached, spread over the run's frames;

with, for comparison, ``reconstruct`` (the CPU time of the subprocess tree per
frame), ``rest`` (reconstruct less the stages and start-up: the parallel
plumbing, and the project's reader where it costs more than mcap's) and ``own
read`` (the project's reader, ``McapFile.messages``, decompressing every
chunk). ``same`` says whether the replicated stages wrote exactly the markers
file reconstruct wrote (so that they did the work reconstruct does).

Then the runs at scale (``--no-scale`` leaves them out, ``--scale-only`` runs them
alone): captures of ``--scale-seconds`` (default 4 s) in the first compression
given, of 1 subject (33 markers) with 6 cameras, 3 subjects (99 markers,
``simulate_capture(n_subjects=3)``: a group walking together, the stages
tracking its centroid) with 6 cameras, and 3 subjects with 12 cameras (the
second ring of stages on the walls), each measured as above (the first is the
default run of that length and compression when there is one). Printed per
run: the blobs per image (detected, over all frames); reconstruct's CPU per
frame beyond the read (the CPU of the subprocess tree less the bare read's and
the start-up's, over the frames) and, against the 1-subject run, its ratio per
frame and per blob per image; the same for the replicated stages after the read
(parsing to writing); recall, ghosts and peak RSS.

Last, the targets, PASS or FAIL from the medians of this run: on 16 s
captures wall <= 1.25 x the floor for each compression and >= 1.5 x real time
for lz4 and none; on 4 s captures wall <= 1.5 x the floor; start-up (wall of
``mocap reconstruct`` on the tiny recording) <= 0.5 s; detection no more CPU
per frame than zstd decompression; at scale, for 3 subjects with 6 and with 12
cameras against 1 subject with 6: the CPU per frame beyond the read, per blob
per image, <= 1.5 x (it grows at most linearly with the blobs, with that
margin), and per frame, <= 1.5 x (the stricter reading of the goal: at 2.7 x
the blobs, half as much again), recall no more than 0.5 points lower and ghosts no more than 0.5
points higher; and the peak RSS of every run below 1 GB (10^9 bytes). A target
whose run was not made is SKIPped. The exit status is 0 whether the targets
pass or fail (1 only if a run could not be measured).

    python benchmarks/reconstruct.py [--seconds 4 16] [--compression zstd lz4 none] [--repeat 3]
                                     [--workers 2] [--seed 0] [--ideal] [--cache DIR] [--quick]
                                     [--no-scale | --scale-only] [--scale-seconds 4]

A 16 s capture is about 25,000 frames: 3.4 GB with zstd, 6 GB with lz4, 7 GB
uncompressed; the cache of the default runs needs about 20 GB (the captures at
scale 2.6 GB more: 4 s of 3 subjects, 0.85 GB with 6 cameras and 1.7 GB with 12).
On two cores the default run takes about 10 minutes with the captures cached,
25 without (simulating them); the runs at scale add about 2 minutes, and 6
more the first time (simulating them).
"""

from __future__ import annotations

import argparse
import filecmp
import inspect
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from mcap.records import Channel, Message  # noqa: E402
from mcap.stream_reader import StreamReader  # noqa: E402

from mocaptools.detection import detect_centres  # noqa: E402
from mocaptools.evaluation import score_markers  # noqa: E402
from mocaptools.markerfiles import open_points_writer  # noqa: E402
from mocaptools.points import PointTable  # noqa: E402
from mocaptools.reconstruction import match_steps, reconstruct_points  # noqa: E402
from mocaptools.recording import Recording  # noqa: E402
from mocaptools.reflections import StaticFilter, rig_reflections  # noqa: E402
from mocaptools.rig import Rig, load_rig  # noqa: E402
from mocaptools.rosmsg import decode_image, decode_joint_state  # noqa: E402
from mocaptools.simulation import IMAGE_HEIGHT, IMAGE_WIDTH, MAX_FPS, Realism, simulate_capture  # noqa: E402
from mocaptools.tracking import link_chunks  # noqa: E402
from mocaptools.triangulation import CameraDetections, StepDetections  # noqa: E402

N_CAMERAS = 6
FPS = MAX_FPS
COMPRESSIONS = ("zstd", "lz4", "none")
TINY_STEPS = 2              # time steps of the start-up recording
#: The simulator's files a cached capture must have been made with: 2 since the true rig holds the
#: glints as its static_reflections (an older capture's true rig makes ghosts of them).
CACHE_VERSION = 2
BATCH_STEPS = inspect.signature(reconstruct_points).parameters["batch_steps"].default
WARM_STEPS = 8              # steps of the batch before that reconstruct matches again to seed a batch
WARM_EVENTS = 1000          # events the stages after detection run on, untimed, before they are timed
DECODE_BATCH = 64           # messages decoded, then detected, between two readings of the CPU clock
FILE_FRACTION = {"zstd": 0.55, "lz4": 0.95, "none": 1.0}   # about the file's size / the raw frames' bytes
STAGES = ("decompression", "parsing", "detection", "assembly", "matching", "tracking", "filter", "writing")
TARGETS = {"floor_16": 1.25, "floor_4": 1.5, "real_time_16": 1.5, "startup_s": 0.5}
SCALE_RUNS = ((1, 6), (3, 6), (3, 12))     # (subjects, cameras) of the runs at scale; the first is the reference
SCALE_TARGETS = {"per_blob": 1.5, "per_frame": 1.5, "recall_pp": 0.5, "ghosts_pp": 0.5, "peak_bytes": 1e9}


# -- the captures ---------------------------------------------------------------------

@dataclass(frozen=True)
class Capture:
    """A simulated capture in the cache."""

    folder: Path
    seconds: float
    compression: str
    n_frames: int
    n_subjects: int = 1
    n_cameras: int = N_CAMERAS

    @property
    def recording(self) -> Path:
        return self.folder / "capture.mcap"

    @property
    def true_rig(self) -> Path:
        return self.folder / "true_rig.json"

    @property
    def truth(self) -> Path:
        return self.folder / "truth_markers.csv"

    @property
    def label(self) -> str:
        at_scale = self.n_subjects > 1 or self.n_cameras != N_CAMERAS
        return f"{self.seconds:g} s {self.compression}" + (f" {self.n_subjects}x{self.n_cameras}" if at_scale else "")

    @property
    def scale_label(self) -> str:
        return f"{self.n_subjects} subject{'s' if self.n_subjects > 1 else ''}, {self.n_cameras} cameras"


def cached_capture(cache: Path, seed: int, seconds: float, compression: str, ideal: bool,
                   steps: Optional[int] = None, n_subjects: int = 1,
                   n_cameras: int = N_CAMERAS) -> Optional[Capture]:
    """The capture of these options from ``cache``, simulated there first if missing (into a
    ``.partial`` folder renamed when complete); None, said, if the disk lacks room."""
    n_steps = steps if steps is not None else max(1, int(round(seconds * FPS)))
    seconds = n_steps / FPS if steps is not None else seconds
    name = (f"capture-seed{seed}-{f'{n_steps}steps' if steps is not None else f'{seconds:g}s'}-{n_cameras}x"
            f"{FPS:g}fps-{compression}-{'ideal' if ideal else 'realistic'}"
            + (f"-{n_subjects}subjects" if n_subjects > 1 else ""))
    folder = cache / name
    facts = folder / "bench.json"
    if facts.is_file():
        known = json.loads(facts.read_text())
        if known.get("cache_version") == CACHE_VERSION:
            return Capture(folder, seconds, compression, known["n_frames"], n_subjects, n_cameras)
        print(f"{name} in {cache} was simulated by an older version: simulating it again", file=sys.stderr)
        shutil.rmtree(folder)
    cache.mkdir(parents=True, exist_ok=True)
    need = n_steps * n_cameras * IMAGE_WIDTH * IMAGE_HEIGHT * FILE_FRACTION[compression]
    free = shutil.disk_usage(cache).free
    if free < 1.1 * need + (1 << 30):
        print(f"skipped {seconds:g} s {compression}: the capture needs about {need / 1e9:.1f} GB in {cache}, "
              f"{free / 1e9:.1f} GB free", flush=True)
        return None
    partial = cache / (name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    print(f"simulating {name} in {cache} ...", file=sys.stderr, flush=True)
    started = time.perf_counter()
    files = simulate_capture(partial, seed=seed, fps=FPS, seconds=seconds, n_cameras=n_cameras,
                             compression=compression, realism=Realism.ideal() if ideal else Realism(),
                             progress=_progress_printer(), n_subjects=n_subjects)
    (partial / "bench.json").write_text(json.dumps({"n_frames": files.n_frames, "n_steps": files.n_steps,
                                                    "seconds": seconds, "compression": compression,
                                                    "realism": files.extra["realism"], "seed": seed,
                                                    "n_subjects": n_subjects, "n_cameras": n_cameras,
                                                    "cache_version": CACHE_VERSION}))
    os.replace(partial, folder)
    print(f"  simulated in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return Capture(folder, seconds, compression, files.n_frames, n_subjects, n_cameras)


def _progress_printer():
    shown = [-1]

    def progress(done: int, total: int) -> None:
        tenth = 10 * done // max(total, 1)
        if tenth != shown[0] and total > 20_000:
            shown[0] = tenth
            print(f"  {10 * tenth} %", file=sys.stderr, flush=True)
    return progress


# -- reconstruct and the bare read -----------------------------------------------------------

@dataclass(frozen=True)
class ReconstructRun:
    wall_s: float
    cpu_s: float        # user + system of the whole process tree
    peak_mb: float      # peak RSS of the whole process tree


def _tree_rss_kb(pid: int) -> int:
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1])
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_reconstruct(recording: Path, rig: Path, out: Path, workers: int, *,
                    write_bytecode: bool = False) -> ReconstructRun:
    """``mocap reconstruct`` of this tree in a subprocess; raises RuntimeError if it fails.
    ``write_bytecode``: with Python free to write the modules' ``.pyc`` files (whatever
    ``PYTHONDONTWRITEBYTECODE`` says), as an installation writes them."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    if write_bytecode:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    command = [sys.executable, "-m", "mocaptools.cli", "reconstruct", str(recording), "--rig", str(rig),
               "-o", str(out), "--workers", str(workers)]
    cpu = _children_cpu_s()
    start = time.perf_counter()
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    peak = [0]

    def sample():
        while proc.poll() is None:
            peak[0] = max(peak[0], _tree_rss_kb(proc.pid))
            time.sleep(0.05)

    thread = threading.Thread(target=sample)
    thread.start()
    _, err = proc.communicate()
    thread.join()
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"mocap reconstruct {recording} failed: {err.decode().strip()}")
    return ReconstructRun(wall, _children_cpu_s() - cpu, peak[0] / 1024)


def bare_read(recording: Path) -> tuple[float, float]:
    """Wall and CPU seconds of mcap's reader going through every record, decompressing, decoding nothing."""
    start, cpu = time.perf_counter(), time.process_time()
    with open(recording, "rb") as f:
        for _ in StreamReader(f).records:
            pass
    return time.perf_counter() - start, time.process_time() - cpu


def own_read(recording: Path) -> float:
    """CPU seconds of the project's reader giving every message of the file (every chunk decompressed)."""
    mcap = Recording(recording).mcap
    cpu = time.process_time()
    for _ in mcap.messages(lambda channel: True, reuse=True):
        pass
    return time.process_time() - cpu


# -- the stages, replicated --------------------------------------------------------------

def read_and_detect(recording: Path, rig: Rig, cpu: dict) -> tuple[list, int]:
    """The events `Recording.step_events` gives with the detection hook (frames of the rig's cameras
    with their blob centres, joint states), from mcap's reader; the CPU of parsing and of detection
    added to ``cpu``. Returns the events and the frames."""
    image_topics = {cam.image_topic for cam in rig}
    channels: dict[int, str] = {}
    where: dict[str, str] = {}
    events: list = []
    batch: list = []
    warm = [False]

    def flush():
        start = time.process_time()
        decoded = [(topic, *(decode_image if topic in image_topics else decode_joint_state)(data, 0, len(data),
                                                                                           where[topic]))
                   for topic, data in batch]
        cpu["parsing"] += time.process_time() - start
        if not warm[0]:
            first = next((d for d in decoded if d[0] in image_topics), None)
            if first is not None:
                detect_centres(first[2])         # the kernels for read-only frames, loaded untimed
                warm[0] = True
        start = time.process_time()
        events.extend((topic, stamp, None, detect_centres(payload[0])) if topic in image_topics
                      else (topic, stamp, *payload) for topic, stamp, *payload in decoded)
        cpu["detection"] += time.process_time() - start
        batch.clear()

    with open(recording, "rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, Channel):
                channels[record.id] = record.topic
                where[record.topic] = f"{recording}: topic {record.topic!r}"
            elif isinstance(record, Message):
                topic = channels[record.channel_id]
                if topic in image_topics or topic.endswith("joint_states"):
                    batch.append((topic, record.data))
                    if len(batch) >= DECODE_BATCH:
                        flush()
    flush()
    return events, sum(1 for event in events if event[0] in image_topics)


def batches(steps: list, rig: Rig) -> list[tuple[list, int]]:
    """The time steps as reconstruct matches them: ``(steps, warm)``, ``BATCH_STEPS`` each after the
    last ``WARM_STEPS`` of the batch before, the blob centres of each frame as its detections."""
    cameras = {cam.id: cam for cam in rig}
    detections = [StepDetections(step.stamp_ns, tuple(
        CameraDetections(cameras[cam], frame.pan_rad, frame.tilt_rad, frame.data)
        for cam, frame in step.frames.items())) for step in steps]
    out = []
    for i in range(0, max(len(detections), 1), BATCH_STEPS):
        warm = min(i, WARM_STEPS)
        out.append((detections[i - warm:i + BATCH_STEPS], warm))
    return out


def piece_rows(pieces: list) -> list[pd.DataFrame]:
    """The matched points of the pieces as the tables reconstruct gives the tracker."""
    rows, n_steps = [], 0
    for piece in pieces:
        frames = n_steps + piece.step
        n_steps += len(piece.stamps_ns)
        markers_world = piece.markers_world
        rows.append(pd.DataFrame({
            "time_ns": piece.stamps_ns[piece.step], "frame": frames.astype(np.int64),
            "x": markers_world[:, 0], "y": markers_world[:, 1], "z": markers_world[:, 2],
            "n_views": piece.n_views.astype(np.int64), "residual_px": piece.residual_px,
            "residual_mm": piece.residual_mm, "cameras": piece.cameras}))
    return rows


@dataclass
class Stages:
    """CPU seconds of each stage over the whole capture, whether they wrote reconstruct's file, and
    the blobs detected in all the frames."""

    cpu: dict
    n_frames: int
    same: Optional[bool] = None
    n_blobs: int = 0

    @property
    def blobs_per_image(self) -> float:
        return self.n_blobs / max(self.n_frames, 1)


def _timed(cpu: dict, stage: str, fn, *args):
    start = time.process_time()
    out = fn(*args)
    cpu[stage] += time.process_time() - start
    return out


def after_detection(recording: Recording, rig: Rig, events: list, out: Path, cpu: dict) -> None:
    """The stages after detection, each timed on its own into ``cpu``: assembly, matching, tracking,
    the static filter and writing ``out``."""
    steps = _timed(cpu, "assembly", lambda: list(recording.assemble_steps(list(rig), events)))
    pieces = _timed(cpu, "matching", lambda: [match_steps(s, rig, warm=warm) for s, warm in batches(steps, rig)])
    linked = _timed(cpu, "tracking", lambda: list(link_chunks(piece_rows(pieces), fill_gaps=0)))
    stamped = [piece.stamps_ns for piece in pieces if len(piece.stamps_ns)] or [np.zeros(1, np.int64)]
    first = stamped[0]
    rate_hz = 1e9 / float(np.median(np.diff(first))) if len(first) > 1 else 1.0
    span_ns = int(stamped[-1][-1]) - int(first[0])

    def static_filter():
        with StaticFilter(rig_reflections(rig), keep_static=False, spool_dir=out.parent) as static:
            for rows in linked:
                static.add(rows)
            return [PointTable.from_frame(rows) for rows in static.rows(span_ns)]

    tables = _timed(cpu, "filter", static_filter)

    def write():
        with open_points_writer(out, rate_hz=rate_hz) as writer:
            for table in tables:
                writer.write(table.to_frame())

    _timed(cpu, "writing", write)


def stage_times(capture: Capture, rig: Rig, out: Path, reference: Path) -> Stages:
    """Every stage of reconstruct after the read, replicated single-threaded and timed on its own;
    the stages after detection first run untimed on the first events, so that what a process loads
    once (kernels, lazy imports) counts in the start-up only."""
    cpu = dict.fromkeys(STAGES[1:], 0.0)
    events, n_frames = read_and_detect(capture.recording, rig, cpu)
    recording = Recording(capture.recording)
    after_detection(recording, rig, events[:WARM_EVENTS], out.with_name("warm-up.csv"), dict(cpu))
    after_detection(recording, rig, events, out, cpu)
    same = filecmp.cmp(out, reference, shallow=False) if reference.is_file() else None
    image_topics = {cam.image_topic for cam in rig}
    n_blobs = sum(len(event[3]) for event in events if event[0] in image_topics)
    return Stages(cpu, n_frames, same, n_blobs)


# -- one run -------------------------------------------------------------------------------

@dataclass
class Startup:
    wall_s: float
    cpu_s: float


@dataclass
class Result:
    capture: Capture
    bare_s: float
    bare_cpu_s: float
    wall_s: float
    cpu_s: float
    peak_mb: float
    score: object
    stages: Stages
    own_read_s: float
    workers: int

    @property
    def floor_s(self) -> float:
        return self.bare_s / self.workers


def measure_startup(cache: Path, args) -> Optional[Startup]:
    """``mocap reconstruct`` on a tiny recording: one run to load (or compile) the kernels and to
    compile the tree's modules to bytecode (as ``pip install`` does; without it, a tree run with
    ``PYTHONDONTWRITEBYTECODE`` set compiles every module from source in every run, 0.2 s), then
    the median of at least three."""
    tiny = cached_capture(cache, args.seed, 0.0, args.compression[0], args.ideal, steps=TINY_STEPS)
    if tiny is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "markers.csv"
        run_reconstruct(tiny.recording, tiny.true_rig, out, args.workers, write_bytecode=True)
        runs = [run_reconstruct(tiny.recording, tiny.true_rig, out, args.workers)
                for _ in range(max(3, args.repeat))]
    return Startup(statistics.median(r.wall_s for r in runs), statistics.median(r.cpu_s for r in runs))


def measure(capture: Capture, args) -> Result:
    """The repeats of reconstruct and of the bare read, then the stages once."""
    rig = load_rig(capture.true_rig)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        markers = tmp / "markers.csv"
        bare_read(capture.recording)                 # the file into the page cache where it fits
        runs, reads = [], []
        for _ in range(args.repeat):
            runs.append(run_reconstruct(capture.recording, capture.true_rig, markers, args.workers))
            reads.append(bare_read(capture.recording))
        score = score_markers(pd.read_csv(markers), pd.read_csv(capture.truth))
        stages = stage_times(capture, rig, tmp / "stages.csv", markers)
        own = own_read(capture.recording)
    return Result(capture, statistics.median(r[0] for r in reads), statistics.median(r[1] for r in reads),
                  statistics.median(r.wall_s for r in runs), statistics.median(r.cpu_s for r in runs),
                  max(r.peak_mb for r in runs), score, stages, own, args.workers)


# -- printing -------------------------------------------------------------------------------

HEADER = (f"{'capture':>14} {'frames':>7} {'MB':>6} {'bare read s':>11} {'floor s':>8} {'wall s':>7} "
          f"{'wall/floor':>10} {'x real time':>11} {'peak RSS MB':>11} {'RMSE mm':>8} {'recall %':>8} "
          f"{'ghosts %':>8}")


def print_row(r: Result) -> None:
    size = r.capture.recording.stat().st_size / 1e6
    s = r.score
    print(f"{r.capture.label:>14} {r.capture.n_frames:7d} {size:6.0f} {r.bare_s:11.2f} {r.floor_s:8.2f} "
          f"{r.wall_s:7.2f} {r.wall_s / r.floor_s:10.2f} {r.capture.seconds / r.wall_s:11.2f} {r.peak_mb:11.0f} "
          f"{s.rmse_mm:8.3f} {100 * s.recall:8.2f} {100 * s.ghost_fraction:8.3f}", flush=True)


def per_frame_us(r: Result, startup: Optional[Startup]) -> dict:
    """The CPU per frame of each stage and of the comparisons, microseconds (None: not measured)."""
    n = r.capture.n_frames
    us = {"decompression": 1e6 * r.bare_cpu_s / n}
    us |= {stage: 1e6 * r.stages.cpu[stage] / n for stage in STAGES[1:]}
    us["start-up"] = 1e6 * startup.cpu_s / n if startup else None
    us["sum"] = sum(v for v in us.values() if v is not None)
    us["reconstruct"] = 1e6 * r.cpu_s / n
    us["rest"] = us["reconstruct"] - us["sum"]
    us["own read"] = 1e6 * r.own_read_s / n
    return us


def print_stages(results: list, startup: Optional[Startup]) -> None:
    names = list(STAGES) + ["start-up", "sum", "reconstruct", "rest", "own read"]
    short = {"decompression": "decomp", "assembly": "assemble", "reconstruct": "reconstr"}
    print("\nCPU per frame by stage, microseconds (each stage replicated single-threaded in the benchmark; "
          "'same': its markers file equals reconstruct's)")
    print(f"{'capture':>14} " + " ".join(f"{short.get(n, n):>9}" for n in names) + f" {'same':>5}")
    for r in results:
        us = per_frame_us(r, startup)
        cells = " ".join(f"{us[n]:9.1f}" if us[n] is not None else f"{'-':>9}" for n in names)
        same = {True: "yes", False: "NO", None: "-"}[r.stages.same]
        print(f"{r.capture.label:>14} {cells} {same:>5}")


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def target_lines(results: list, startup: Optional[Startup], args) -> list[str]:
    """The issue's targets, from the medians of this run."""
    by = {(r.capture.seconds, r.capture.compression): r for r in results}
    lines = []
    for seconds, limit in ((16.0, TARGETS["floor_16"]), (4.0, TARGETS["floor_4"])):
        for compression in COMPRESSIONS:
            r = by.get((seconds, compression))
            what = f"{seconds:g} s {compression}: wall <= {limit} x the read floor"
            lines.append(f"SKIP  {what} (not run)" if r is None else
                         f"{_verdict(r.wall_s <= limit * r.floor_s)}  {what}: {r.wall_s:.2f} s against "
                         f"{r.floor_s:.2f} s, {r.wall_s / r.floor_s:.2f} x")
    for compression in ("lz4", "none"):
        r = by.get((16.0, compression))
        what = f"16 s {compression}: >= {TARGETS['real_time_16']} x real time"
        lines.append(f"SKIP  {what} (not run)" if r is None else
                     f"{_verdict(r.capture.seconds / r.wall_s >= TARGETS['real_time_16'])}  {what}: "
                     f"{r.capture.seconds / r.wall_s:.2f} x")
    what = f"start-up of mocap reconstruct on a {TINY_STEPS}-step recording <= {TARGETS['startup_s']} s wall"
    lines.append(f"SKIP  {what} (not measured)" if startup is None else
                 f"{_verdict(startup.wall_s <= TARGETS['startup_s'])}  {what}: {startup.wall_s:.2f} s")
    zstd = [r for r in results if r.capture.compression == "zstd"]
    what = "detection CPU per frame <= zstd decompression CPU per frame"
    if not zstd:
        lines.append(f"SKIP  {what} (no zstd run)")
    for r in zstd:
        us = per_frame_us(r, startup)
        lines.append(f"{_verdict(us['detection'] <= us['decompression'])}  {what}, {r.capture.label}: "
                     f"{us['detection']:.0f} us against {us['decompression']:.0f} us")
    return lines


# -- the runs at scale -------------------------------------------------------------------------

def beyond_read_us(r: Result, startup: Optional[Startup]) -> float:
    """Reconstruct's CPU per frame beyond the bare read and the start-up (when measured), microseconds."""
    return 1e6 * (r.cpu_s - r.bare_cpu_s - (startup.cpu_s if startup else 0.0)) / r.capture.n_frames


def stages_us(r: Result) -> float:
    """The replicated stages after the read (parsing to writing), CPU per frame, microseconds."""
    return 1e6 * sum(r.stages.cpu[stage] for stage in STAGES[1:]) / r.stages.n_frames


def per_blob_ratio(value: float, r: Result, base_value: float, base: Result) -> float:
    """``value`` (of run ``r``) per blob per image, against ``base_value`` (of run ``base``) per blob per image."""
    return (value / r.stages.blobs_per_image) / (base_value / base.stages.blobs_per_image)


def every_run(results: list, scale: list) -> list:
    """The default runs, then the runs at scale that are not among them."""
    return results + [r for r in scale if all(r is not q for q in results)]


SCALE_HEADER = (f"{'run':>23} {'frames':>6} {'blobs/image':>11} {'wall s':>7} {'x real time':>11} "
                f"{'beyond read us':>14} {'x frame':>7} {'x blob':>6} {'stages us':>9} {'x blob':>6} "
                f"{'recall %':>8} {'ghosts %':>8} {'peak RSS MB':>11}")


def print_scale(scale: list, startup: Optional[Startup]) -> None:
    """The runs at scale, each against the first (1 subject, 6 cameras)."""
    base = scale[0]
    base_us, base_stages = beyond_read_us(base, startup), stages_us(base)
    for r in scale:
        us, st, blobs = beyond_read_us(r, startup), stages_us(r), r.stages.blobs_per_image
        per_blob, stages_per_blob = per_blob_ratio(us, r, base_us, base), per_blob_ratio(st, r, base_stages, base)
        print(f"{r.capture.scale_label:>23} {r.capture.n_frames:6d} {blobs:11.1f} {r.wall_s:7.2f} "
              f"{r.capture.seconds / r.wall_s:11.2f} {us:14.1f} {us / base_us:7.2f} {per_blob:6.2f} {st:9.1f} "
              f"{stages_per_blob:6.2f} {100 * r.score.recall:8.2f} {100 * r.score.ghost_fraction:8.3f} "
              f"{r.peak_mb:11.0f}", flush=True)


def scale_target_lines(scale: list, results: list, startup: Optional[Startup]) -> list[str]:
    """Point 3's targets: each run at scale against the first (1 subject, 6 cameras), and the peak RSS of
    every run."""
    lines = []
    base = scale[0] if scale and scale[0].capture.n_subjects == 1 else None
    if base is None or len(scale) < 2:
        return ["SKIP  CPU per frame beyond the read at scale, recall, ghosts (no runs at scale)"]
    base_us, base_blobs = beyond_read_us(base, startup), base.stages.blobs_per_image
    for r in scale[1:]:
        us, blobs = beyond_read_us(r, startup), r.stages.blobs_per_image
        per_blob = per_blob_ratio(us, r, base_us, base)
        name = r.capture.scale_label
        lines.append(f"{_verdict(per_blob <= SCALE_TARGETS['per_blob'])}  {name}: CPU per frame beyond the read, "
                     f"per blob per image, <= {SCALE_TARGETS['per_blob']} x that of {base.capture.scale_label}: "
                     f"{per_blob:.2f} x ({us:.0f} us against {base_us:.0f} us per frame, {us / base_us:.2f} x, at "
                     f"{blobs / base_blobs:.2f} x the blobs)")
        lines.append(f"{_verdict(us / base_us <= SCALE_TARGETS['per_frame'])}  {name}: CPU per frame beyond the "
                     f"read <= {SCALE_TARGETS['per_frame']} x that of {base.capture.scale_label} (at "
                     f"{blobs / base_blobs:.2f} x the blobs): {us / base_us:.2f} x")
        recall, base_recall = 100 * r.score.recall, 100 * base.score.recall
        lines.append(f"{_verdict(recall >= base_recall - SCALE_TARGETS['recall_pp'])}  {name}: recall >= that of "
                     f"{base.capture.scale_label} less {SCALE_TARGETS['recall_pp']} points: {recall:.2f} % "
                     f"against {base_recall:.2f} %")
        ghosts, base_ghosts = 100 * r.score.ghost_fraction, 100 * base.score.ghost_fraction
        lines.append(f"{_verdict(ghosts <= base_ghosts + SCALE_TARGETS['ghosts_pp'])}  {name}: ghosts <= those of "
                     f"{base.capture.scale_label} plus {SCALE_TARGETS['ghosts_pp']} points: {ghosts:.3f} % "
                     f"against {base_ghosts:.3f} %")
    worst = max(every_run(results, scale), key=lambda r: r.peak_mb)
    limit_mb = SCALE_TARGETS["peak_bytes"] / 2 ** 20
    lines.append(f"{_verdict(worst.peak_mb < limit_mb)}  peak RSS < 1 GB ({limit_mb:.0f} MB) on every run: "
                 f"{worst.peak_mb:.0f} MB at most ({worst.capture.label})")
    return lines


def machine() -> str:
    """The processor, the cores this process may use and Python's version."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    return f"{model}, {len(os.sched_getaffinity(0))} cores, Python {platform.python_version()}"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, nargs="+", help="capture lengths [default: 4 16]")
    parser.add_argument("--compression", nargs="+", choices=COMPRESSIONS,
                        help="chunk compressions [default: zstd lz4 none]")
    parser.add_argument("--repeat", type=int, help="runs of reconstruct and of the bare read [default: 3]")
    parser.add_argument("--workers", type=int, default=2, help="reconstruct's --workers [default: 2]")
    parser.add_argument("--seed", type=int, default=0, help="the simulation's seed [default: 0]")
    parser.add_argument("--ideal", action="store_true", help="the ideal studio instead of the realistic one")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "mocaptools-bench-reconstruct",
                        help="where the simulated captures are kept [default: %(default)s]")
    parser.add_argument("--quick", action="store_true",
                        help="for development: 1 s, zstd, one repeat (unless given)")
    parser.add_argument("--no-scale", dest="scale", action="store_false",
                        help="leave out the runs at scale (3 subjects; 12 cameras)")
    parser.add_argument("--scale-only", action="store_true", help="only the runs at scale (and the start-up)")
    parser.add_argument("--scale-seconds", type=float,
                        help="the length of the captures at scale [default: 4; 1 with --quick]")
    args = parser.parse_args(argv)
    args.seconds = args.seconds or ([1.0] if args.quick else [4.0, 16.0])
    args.compression = args.compression or (["zstd"] if args.quick else list(COMPRESSIONS))
    args.repeat = args.repeat or (1 if args.quick else 3)
    args.scale_seconds = args.scale_seconds or (1.0 if args.quick else 4.0)
    if args.scale_only and not args.scale:
        parser.error("--scale-only and --no-scale exclude each other")
    if args.repeat < 1 or args.workers < 1 or min(args.seconds) <= 0 or args.scale_seconds <= 0:
        parser.error("expected --repeat and --workers of at least 1 and positive --seconds and --scale-seconds")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    studio = "ideal" if args.ideal else "realistic"
    print(f"mocap reconstruct --workers {args.workers} on simulated captures of the {studio} studio "
          f"({N_CAMERAS} cameras at {FPS:g} fps), medians of {args.repeat} run(s); cache {args.cache}")
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f} at the start", flush=True)
    failed = False
    try:
        startup = measure_startup(args.cache, args)
    except RuntimeError as error:
        print(f"error: start-up: {error}", file=sys.stderr)
        startup, failed = None, True
    if startup:
        print(f"start-up (a {TINY_STEPS}-step recording, kernels and bytecode cached): {startup.wall_s:.2f} s wall, "
              f"{startup.cpu_s:.2f} s CPU", flush=True)
    print(HEADER, flush=True)
    results, scale = [], []
    # (seconds, compression, subjects, cameras) and whether the run is one at scale
    runs = [] if args.scale_only else [((seconds, compression, 1, N_CAMERAS), False) for seconds in args.seconds
                                       for compression in args.compression]
    if args.scale:
        runs += [((args.scale_seconds, args.compression[0], subjects, cameras), True)
                 for subjects, cameras in SCALE_RUNS]
    measured = {}
    for run, at_scale in runs:
        seconds, compression, subjects, cameras = run
        if run not in measured:
            capture = cached_capture(args.cache, args.seed, seconds, compression, args.ideal, n_subjects=subjects,
                                     n_cameras=cameras)
            if capture is None:
                continue
            try:
                measured[run] = measure(capture, args)
            except RuntimeError as error:
                print(f"error: {capture.label}: {error}", file=sys.stderr)
                failed = True
                continue
            print_row(measured[run])
        if at_scale:
            scale.append(measured[run])
        else:
            results.append(measured[run])
    if results or scale:
        print_stages(every_run(results, scale), startup)
    if scale:
        print(f"\nruns at scale ({args.scale_seconds:g} s {args.compression[0]} captures; beyond read: reconstruct's "
              f"CPU per frame less the bare read's and the start-up's; stages: the replicated stages after the read; "
              f"x frame, x blob: against the first run, per frame and per blob per image)")
        print(SCALE_HEADER)
        print_scale(scale, startup)
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end; floor: the bare read / {args.workers} workers; x real time: the recording's length / wall; "
          f"real time is {N_CAMERAS * FPS:,.0f} frames/s")
    print(f"targets (for the realistic studio{'; this run is of the ideal one' if args.ideal else ''}):")
    for line in target_lines(results, startup, args):
        print("  " + line)
    if args.scale:
        for line in scale_target_lines(scale, results, startup):
            print("  " + line)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
