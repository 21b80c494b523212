"""Compile the kernels ahead of time, so that no command compiles on its first run.

The numeric kernels are numba functions cached on disk (``cache=True``): the
first call of each with a new signature compiles it (seconds each; about a
minute and a half for all of them on two cores), later runs load it from
``__pycache__`` beside the source in milliseconds. :func:`compile_kernels`
runs every pipeline once on tiny simulated sessions (a calibration, a wand
session, captures of the realistic and the ideal studio), so that the cache
holds every signature the commands use: simulate, calibrate (control points
and wand), refine, reconstruct, coverage and motors.

The wheel is built with this run on its own copy of the package
(``setup.py``), so ``pip install .`` installs the compiled kernels with the
code. Numba keys its cache by the source's contents, numba's version and the
processor: an install moved to another processor, or a numba upgraded since,
compiles again on first use, which ``python -m mocaptools.precompile`` does
ahead of time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["compile_kernels", "main"]


def compile_kernels(work_dir, workers: int = 2, log=print) -> float:
    """Run every pipeline once on tiny simulated sessions in ``work_dir``.

    Parameters
    ----------
    work_dir : str or Path
        Scratch folder for the sessions and outputs (created; left in place).
    workers : int
        Worker processes, as the commands use them (their kernels load from the
        cache the parent writes).
    log : callable
        ``log(text)`` after each stage.

    Returns
    -------
    float
        The wall time, s.
    """
    from .calibration import calibrate_recording
    from .demo import run_demo
    from .reconstruction import reconstruct
    from .rig import load_rig
    from .simulation import Realism, simulate_capture, simulate_wand

    work = Path(work_dir)
    start = time.perf_counter()

    def stage(name, fn, *args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        log(f"  {name}: {time.perf_counter() - t0:.1f} s")
        return out

    stage("demo pipeline", run_demo, work / "demo", calibration_seconds=6.0, capture_seconds=0.1,
          walk_seconds=2.0, workers=workers)
    wand = stage("simulate wand", simulate_wand, work / "wand", seed=3, fps=25.0, seconds=4.0)
    stage("calibrate wand", calibrate_recording, wand.recording, wand.nominal_rig, wand_path=wand.extra["wand_json"],
          workers=workers)
    ideal = stage("simulate ideal capture", simulate_capture, work / "ideal", seed=3, fps=100.0, seconds=0.1,
                  realism=Realism.ideal())
    rig = load_rig(ideal.true_rig)
    markers = work / "ideal" / "markers.csv"
    stage("reconstruct ideal capture", reconstruct, ideal.recording, rig, markers, workers=workers)
    return time.perf_counter() - start


def main(argv=None) -> int:
    """``python -m mocaptools.precompile [DIR]``: compile every kernel into numba's cache."""
    parser = argparse.ArgumentParser(prog="python -m mocaptools.precompile", description=__doc__.splitlines()[0])
    parser.add_argument("work_dir", nargs="?", help="scratch folder (default: a temporary one, removed after)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    print("compiling the kernels (about a minute and a half on two cores)", flush=True)
    if args.work_dir:
        seconds = compile_kernels(args.work_dir, args.workers)
    else:
        with tempfile.TemporaryDirectory(prefix="mocaptools-precompile-") as tmp:
            seconds = compile_kernels(tmp, args.workers)
    print(f"compiled in {seconds:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
