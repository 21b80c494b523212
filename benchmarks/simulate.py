"""Time to simulate a capture session (the goal: 1 s, 6 cameras, 262 fps in under a minute).

    python benchmarks/simulate.py [--seconds 1] [--fps 262] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from mocaptools.simulation import simulate_capture


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--fps", type=float, default=262.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    walls = []
    for i in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            files = simulate_capture(tmp, seed=i, fps=args.fps, seconds=args.seconds)
            walls.append(time.perf_counter() - start)
            size_mb = files.recording.stat().st_size / 1e6
    wall = statistics.median(walls)
    print(f"capture {args.seconds:g} s, 6 cameras, {args.fps:g} fps: {files.n_frames} frames, {size_mb:.0f} MB")
    print(f"wall time, median of {args.repeat}: {wall:.1f} s  ({files.n_frames / wall:.0f} frames/s; "
          f"goal < 60 s per simulated second: {wall / args.seconds:.1f} s)")


if __name__ == "__main__":
    main()
