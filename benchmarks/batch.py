"""Throughput of `mocap batch` with one job and with two, in the same run.

Builds an archive of small simulated sessions in a temporary folder (per day,
in a folder of its own, one calibration session and its share of --captures
captures of the same studio, different stretches of the walk; --days 1 by
default), then runs `mocap batch ARCHIVE -o OUT --jobs N` as a user would (a
fresh process, a fresh output folder each time) for N = 1 and N = 2,
alternating, --repeat times each. Prints the median wall time and sessions per
minute of each, and their ratio (the goal: >= 1.8 on two cores).

Every capture waits for its day's calibration, so the process start and the
calibrations are the serial part of the run: the bound printed after the ratio
is what two jobs could reach at best, from the jobs-1 runs' ``summary.csv``
(each session's wall time) and wall times: the start-up (the wall time outside
the sessions), then the longest day's calibration while the other core does
what runs beside it (the other days' calibrations), then the rest shared by
both cores.

    python benchmarks/batch.py [--captures 8] [--days 1] [--capture-seconds 1.0] [--fps 100] [--cameras 3]
                               [--repeat 3] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from mocaptools.simulation import shifted_copy, simulate_calibration, simulate_capture


def build_archive(root: Path, captures: int, seconds: float, fps: float, cameras: int, days: int = 1) -> Path:
    archive = root / "archive"
    cal = simulate_calibration(root / "sim/cal", seed=1, fps=4.0, seconds=6.0, n_cameras=cameras)
    for day in range(days):
        folder = archive / ("studio" if days == 1 else f"day{day + 1}")
        folder.mkdir(parents=True)
        shifted_copy(cal.recording, folder / "calibration.mcap", 86_400 * day)
    for i in range(captures):
        cap = simulate_capture(root / f"sim/cap{i}", seed=1, fps=fps, seconds=seconds, n_cameras=cameras,
                               start_s=2.0 + 2.5 * i)
        day = i % days
        folder = archive / ("studio" if days == 1 else f"day{day + 1}")
        shifted_copy(cap.recording, folder / f"walk{i:02d}.mcap", 86_400 * day + 600 * (i + 1))
    return archive


def cached_archive(args, root: Path) -> Path:
    """The archive of these options: built under ``root``, or under ``args.cache`` once."""
    options = [args.captures, args.capture_seconds, args.fps, args.cameras, args.days]
    if args.cache is None:
        return build_archive(root, *options)
    folder = args.cache / "captures{}-{:g}s-{:g}fps-cameras{}-days{}".format(*options)
    done = folder / "built.json"
    if not done.exists():
        shutil.rmtree(folder, ignore_errors=True)
        build_archive(folder, *options)
        done.write_text(json.dumps(options))
    return folder / "archive"


def two_jobs_bound(out: Path, wall_s: float) -> float:
    """The least wall time two jobs could take for the batch whose jobs-1 run wrote ``out`` in ``wall_s``:
    the start-up, the longest calibration beside the others, then the rest on both cores."""
    rows = pd.read_csv(out / "summary.csv")
    calibrating = rows["kind"].isin(["calibration", "wand"])
    startup = wall_s - rows["wall_s"].sum()
    calibrations = rows.loc[calibrating, "wall_s"]
    first = max(calibrations.max(), calibrations.sum() / 2) if len(calibrations) else 0.0
    spare = 2 * first - calibrations.sum()          # what the cores can do beside the calibrations
    rest = rows.loc[~calibrating, "wall_s"].sum()
    return startup + first + max(0.0, rest - spare) / 2


def _machine_busy_s() -> float | None:
    """CPU seconds every process of the machine has used so far (Linux), or None."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_batch(archive: Path, out: Path, jobs: int, *, write_bytecode: bool = False) -> tuple[float, float]:
    """Wall seconds and CPU seconds (the whole process tree) of one batch. ``write_bytecode``: with
    Python free to write the modules' ``.pyc`` files, as an installation writes them (whatever
    ``PYTHONDONTWRITEBYTECODE`` says)."""
    mocap = shutil.which("mocap", path=str(Path(sys.executable).parent)) or "mocap"
    env = dict(os.environ)
    if write_bytecode:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    cpu = _children_cpu_s()
    started = time.perf_counter()
    result = subprocess.run([mocap, "batch", str(archive), "-o", str(out), "--jobs", str(jobs)],
                            capture_output=True, text=True, env=env)
    wall = time.perf_counter() - started
    if result.returncode != 0:
        sys.exit(f"mocap batch --jobs {jobs} failed ({result.returncode}):\n{result.stdout}{result.stderr}")
    return wall, _children_cpu_s() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--captures", type=int, default=8)
    parser.add_argument("--capture-seconds", type=float, default=1.0)
    parser.add_argument("--fps", type=float, default=100.0)
    parser.add_argument("--cameras", type=int, default=3)
    parser.add_argument("--days", type=int, default=1, help="folders of one calibration and their captures")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--cache", type=Path, help="keep the archive under this folder, and use it again")
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    with tempfile.TemporaryDirectory(prefix="mocap-batch-bench-") as tmp:
        root = Path(tmp)
        started = time.perf_counter()
        archive = cached_archive(args, root)
        n = args.captures + args.days
        print(f"archive: {args.days} day(s) of 1 calibration (4 fps, 6 s), {args.captures} captures in all ({args.capture_seconds:g} s at "
              f"{args.fps:g} fps), {args.cameras} cameras; ready in {time.perf_counter() - started:.1f} s; "
              f"{cores} cores")
        run_batch(archive, root / "warm", 1, write_bytecode=True)     # numba's and Python's caches, page cache
        busy_others = []
        walls: dict[int, list[float]] = {1: [], 2: []}
        cpus: dict[int, list[float]] = {1: [], 2: []}
        bounds = []
        for r in range(args.repeat):
            for jobs in ((1, 2) if r % 2 == 0 else (2, 1)):
                out = root / f"out-{jobs}-{r}"
                busy = _machine_busy_s()
                wall, cpu = run_batch(archive, out, jobs)
                if busy is not None:
                    busy_others.append(max(0.0, _machine_busy_s() - busy - cpu) / wall)
                walls[jobs].append(wall)
                cpus[jobs].append(cpu)
                if jobs == 1:
                    bounds.append(wall / two_jobs_bound(out, wall))
                shutil.rmtree(out)
        rate = {}
        for jobs, times in walls.items():
            median = statistics.median(times)
            rate[jobs] = n / median * 60.0
            cores_used = statistics.median(c / w for c, w in zip(cpus[jobs], times))
            print(f"--jobs {jobs}: median {median:.2f} s over {len(times)} runs "
                  f"({', '.join(f'{t:.2f}' for t in times)}): {rate[jobs]:.1f} sessions/min; "
                  f"CPU {statistics.median(cpus[jobs]):.1f} s, {cores_used:.2f} cores busy")
        print(f"ratio --jobs 2 / --jobs 1: {rate[2] / rate[1]:.2f}x (goal >= 1.8); at most "
              f"{statistics.median(bounds):.2f}x for this archive (median over the jobs-1 runs: the start-up and "
              f"the calibrations every capture waits for, each on one core, then the rest on both)")
        others = statistics.median(busy_others) if busy_others else float("nan")
        print(f"other processes kept {others:.2f} cores busy meanwhile (median over the runs; they slow "
              f"--jobs 2, which needs both cores, more than --jobs 1)")


if __name__ == "__main__":
    main()
