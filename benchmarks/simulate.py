"""Time to simulate a capture session (the goal: 1 s, 6 cameras, 262 fps in under a minute).

By default the studio has every departure of real hardware (the library's
default); ``--ideal`` times the ideal studio, ``--no blur lens ...`` a studio
without the departures named.

    python benchmarks/simulate.py [--seconds 1] [--fps 262] [--repeat 3] [--ideal | --no DEPARTURE ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time

from mocaptools.simulation import Realism, simulate_capture

DEPARTURES = [f.name for f in dataclasses.fields(Realism)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--fps", type=float, default=262.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--ideal", action="store_true", help="every departure of real hardware off")
    parser.add_argument("--no", nargs="+", choices=DEPARTURES, default=[], metavar="DEPARTURE",
                        help=f"departures to switch off, among {', '.join(DEPARTURES)}")
    args = parser.parse_args()
    realism = Realism.ideal() if args.ideal else dataclasses.replace(Realism(), **{name: False for name in args.no})
    walls, cpus = [], []
    for i in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            start, cpu = time.perf_counter(), time.process_time()
            files = simulate_capture(tmp, seed=i, fps=args.fps, seconds=args.seconds, realism=realism)
            walls.append(time.perf_counter() - start)
            cpus.append(time.process_time() - cpu)
            size_mb = files.recording.stat().st_size / 1e6
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    on = [name for name in DEPARTURES if getattr(realism, name)]
    print(f"capture {args.seconds:g} s, 6 cameras, {args.fps:g} fps, real hardware: {', '.join(on) or 'none'}: "
          f"{files.n_frames} frames, {size_mb:.0f} MB")
    print(f"wall time, median of {args.repeat}: {wall:.1f} s  ({files.n_frames / wall:.0f} frames/s; "
          f"goal < 60 s per simulated second: {wall / args.seconds:.1f} s); CPU time {cpu:.1f} s")


if __name__ == "__main__":
    main()
