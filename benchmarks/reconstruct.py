"""Speed, memory and accuracy of `mocap reconstruct` on simulated captures.

For each length (default 4 s and 16 s; 6 cameras at 262 fps) a capture is
simulated, then `mocap reconstruct` runs on it with the true rig (in a
subprocess whose whole process tree is sampled for its resident memory) and
a bare single-threaded read of every message of the same file (mcap's
StreamReader, decoding nothing) is timed in the same run. Prints the medians
of --repeat runs: wall time, the ratio to real time (recording length / wall),
the ratio of the wall time to the bare read, peak RSS, and the accuracy
against the truth (RMSE, recall, ghosts). "read bound" is the ratio to real
time of the bare read shared perfectly among the workers: what reconstruct
would reach if reading cost nothing but the read itself, and detecting,
matching and writing nothing.

    python benchmarks/reconstruct.py [--seconds 4 16] [--repeat 3] [--workers 2] [--compression zstd|lz4]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pandas as pd

from mocaptools.evaluation import score_markers
from mocaptools.simulation import simulate_capture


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


def run_reconstruct(recording: Path, rig: Path, out: Path, workers: int) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB) of the whole process tree."""
    mocap = shutil.which("mocap", path=str(Path(sys.executable).parent)) or "mocap"
    start = time.perf_counter()
    proc = subprocess.Popen([mocap, "reconstruct", str(recording), "--rig", str(rig), "-o", str(out),
                             "--workers", str(workers)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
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
        raise SystemExit(f"mocap reconstruct failed: {err.decode()}")
    return wall, peak[0] / 1024


def bare_read(recording: Path) -> float:
    from mcap.stream_reader import StreamReader

    start = time.perf_counter()
    n = 0
    with open(recording, "rb") as f:
        for record in StreamReader(f).records:
            n += 1
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, nargs="+", default=[4.0, 16.0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compression", choices=["zstd", "lz4"], default="zstd",
                        help="the simulated recording's chunk compression")
    args = parser.parse_args()
    print(f"{'capture':>8} {'frames':>7} {'MB':>6} {'wall s':>7} {'x real time':>11} {'bare read s':>11} "
          f"{'wall/read':>9} {'read bound':>10} {'peak RSS MB':>11}  accuracy (true rig)")
    for seconds in args.seconds:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            files = simulate_capture(tmp / "session", seed=args.seed, seconds=seconds, compression=args.compression)
            walls, reads, peaks = [], [], []
            for i in range(args.repeat):
                wall, peak = run_reconstruct(files.recording, files.true_rig, tmp / "markers.csv", args.workers)
                walls.append(wall)
                peaks.append(peak)
                reads.append(bare_read(files.recording))
            score = score_markers(pd.read_csv(tmp / "markers.csv"), pd.read_csv(files.truth))
            wall, read = statistics.median(walls), statistics.median(reads)
            size = files.recording.stat().st_size / 1e6
            print(f"{seconds:7.1f}s {files.n_frames:7d} {size:6.0f} {wall:7.2f} {seconds / wall:11.2f} {read:11.2f} "
                  f"{wall / read:9.2f} {seconds * args.workers / read:9.2f}x {max(peaks):11.0f}  {score}")
    print(f"{args.compression} chunks; medians of {args.repeat} runs; real time for 6 cameras at 262 fps is 1,572 frames/s; "
          f"goals: >= 3x real time, wall/read <= 1.0, peak RSS flat in the length and < 1 GB")


if __name__ == "__main__":
    main()
