"""The first run after a fresh install, against later runs: `pip install .`, `mocap demo`, every command.

In a new virtual environment (in a temporary folder) the project is
installed from a clean copy of the tree (``--tree``, default this checkout:
no ``build/``, caches or egg-info), as a new user would: ``pip install .``.
Then, in that order and timed on the wall clock:

1. ``mocap demo`` (the README's first command) on its defaults;
2. a sequence of every command on small sessions it simulates itself
   (``mocap simulate`` calibration, capture, walk and wand; ``calibrate``,
   ``calibrate --wand``, ``reconstruct``, ``refine``, ``coverage``,
   ``motors``, ``export``, ``figures``, ``info``), run twice: the first run
   and a later one.

Before the sequence's first run, whatever numba cache file the demo wrote
into the install is removed, so that the sequence starts from the install as
it came. After each step the script counts the cache files written into the
install: a kernel the install did not carry compiled there.

With ``--baseline`` (the default) the same is done in a second environment
installed with ``MOCAPTOOLS_PRECOMPILE=0`` (the kernels compile on first use,
as before the wheel carried them): the ratios against it are measured in the
same run.

Printed: install time, the demo's wall time against its goal (2 minutes),
each command's first and later wall time and their ratio (goal: no command
more than 1.5 x slower on its first run), and the cache files each step
compiled. About 10 minutes with the baseline, 5 without.

    python benchmarks/firstrun.py [--tree DIR] [--no-baseline] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEMO_GOAL_S = 120.0
FIRST_RUN_GOAL = 1.5
_PATTERNS = shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", "venv", ".ci", "*.nbi", "*.nbc",
                                   ".pytest_cache", ".hypothesis")


def _ignored(folder: str, names: list[str]) -> set[str]:
    """What a clean checkout lacks: build products, caches, and the links a work tree adds."""
    return set(_PATTERNS(folder, names)) | {n for n in names if os.path.islink(os.path.join(folder, n))}


def _sequence(root: Path) -> list[tuple[str, list[str]]]:
    """Every command, on small sessions under ``root``: (name, argv after ``mocap``)."""
    cal, cap, walk, wand, out = root / "cal", root / "cap", root / "walk", root / "wand", root / "out"
    return [
        ("simulate calibration", ["simulate", "calibration", str(cal), "--seconds", "6"]),
        ("simulate capture", ["simulate", "capture", str(cap), "--seconds", "0.5"]),
        ("simulate walk", ["simulate", "capture", str(walk), "--seconds", "4", "--fps", "10"]),
        ("simulate wand", ["simulate", "wand", str(wand), "--seconds", "4", "--fps", "25"]),
        ("calibrate", ["calibrate", str(cal / "calibration.mcap"), "-o", str(out / "rig.json")]),
        ("calibrate --wand", ["calibrate", str(wand / "wand.mcap"), "-o", str(out / "wand_rig.json")]),
        ("reconstruct", ["reconstruct", str(cap / "capture.mcap"), "--rig", str(out / "rig.json"),
                         "-o", str(out / "markers.csv")]),
        ("refine", ["refine", str(walk / "capture.mcap"), "--rig", str(out / "rig.json"),
                    "-o", str(out / "refined.json")]),
        ("coverage", ["coverage", str(walk / "capture.mcap"), "--rig", str(out / "rig.json"),
                      "-o", str(out / "coverage.json")]),
        ("motors", ["motors", str(walk / "capture.mcap"), "-o", str(out / "motors.png")]),
        ("export", ["export", str(cap / "capture.mcap"), "--rig", str(out / "rig.json"),
                    "--markers", str(out / "markers.csv"), "-o", str(out / "view.mcap")]),
        ("figures", ["figures", "--capture", str(walk / "capture.mcap"), "--rig", str(out / "rig.json"),
                     "-o", str(out / "figures")]),
        ("info", ["info", str(cap / "capture.mcap")]),
    ]


class Install:
    """A fresh virtual environment with the project installed into it."""

    def __init__(self, home: Path, source: Path, precompile: bool):
        self.home = home
        self.venv = home / "venv"
        env = dict(os.environ)
        for name in list(env):
            if name.startswith("NUMBA_CACHE") or name in ("PYTHONPATH", "VIRTUAL_ENV"):
                del env[name]
        env["MPLBACKEND"] = "Agg"
        if not precompile:
            env["MOCAPTOOLS_PRECOMPILE"] = "0"
        self.env = env
        subprocess.run([sys.executable, "-m", "venv", str(self.venv)], check=True)
        pip = [str(self.venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
        subprocess.run(pip + ["--upgrade", "pip"], check=True, env=env, stdout=subprocess.DEVNULL)
        start = time.perf_counter()
        subprocess.run(pip + [str(source)], check=True, env=env, cwd=home, stdout=subprocess.DEVNULL)
        self.install_s = time.perf_counter() - start
        self.package = Path(subprocess.check_output(
            [str(self.venv / "bin" / "python"), "-c", "import mocaptools, os; print(os.path.dirname(mocaptools.__file__))"],
            env=env, cwd=home, text=True).strip())
        self.shipped = set(self.cache_files())

    def cache_files(self) -> list[Path]:
        """numba's cache files in the installed package."""
        return [p for p in self.package.rglob("*") if p.suffix in (".nbi", ".nbc")]

    def compiled(self) -> set[Path]:
        """The cache files written since the install."""
        return set(self.cache_files()) - self.shipped

    def forget_compiled(self) -> None:
        """Remove the cache files written since the install (back to the install as it came)."""
        for path in self.compiled():
            path.unlink()

    def run(self, argv: list[str]) -> float:
        """``mocap ARGV``'s wall time, s; raises if it fails."""
        start = time.perf_counter()
        done = subprocess.run([str(self.venv / "bin" / "mocap"), *argv], env=self.env, cwd=self.home,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"mocap {' '.join(argv)} failed: {done.stderr.strip()[-500:]}")
        return time.perf_counter() - start


def measure(home: Path, source: Path, precompile: bool) -> dict:
    """Install, the demo, then the sequence twice; the wall times and the cache files compiled."""
    label = "kernels in the wheel" if precompile else "MOCAPTOOLS_PRECOMPILE=0"
    print(f"\n[{label}] installing into {home / 'venv'} ...", flush=True)
    install = Install(home, source, precompile)
    print(f"  pip install .: {install.install_s:.1f} s ({len(install.shipped)} cache files shipped)", flush=True)
    demo_s = install.run(["demo", str(home / "demo")])
    demo_compiled = len(install.compiled())
    print(f"  mocap demo: {demo_s:.1f} s (cache files it compiled: {demo_compiled})", flush=True)
    install.forget_compiled()
    rows = {}
    for attempt in ("first", "later"):
        root = home / attempt
        (root / "out").mkdir(parents=True)
        for name, argv in _sequence(root):
            before = len(install.compiled())
            seconds = install.run(argv)
            rows.setdefault(name, {})[attempt] = seconds
            rows[name][f"{attempt}_compiled"] = len(install.compiled()) - before
    return {"install_s": install.install_s, "shipped": len(install.shipped), "demo_s": demo_s,
            "demo_compiled": demo_compiled, "rows": rows}


def report(result: dict, baseline: dict | None) -> list[bool]:
    """Print the table; the targets' outcomes."""
    print(f"\npip install .: {result['install_s']:.1f} s"
          + (f" (baseline {baseline['install_s']:.1f} s)" if baseline else ""))
    demo_ok = result["demo_s"] <= DEMO_GOAL_S
    print(f"mocap demo, first run after the install: {result['demo_s']:.1f} s"
          + (f" (baseline {baseline['demo_s']:.1f} s)" if baseline else "")
          + f"; goal <= {DEMO_GOAL_S:.0f} s: {'PASS' if demo_ok else 'FAIL'}")
    head = f"{'command':<22} {'first s':>8} {'later s':>8} {'first/later':>11} {'compiled':>8}"
    if baseline:
        head += f" {'base first':>10} {'base ratio':>10}"
    print("\n" + head)
    worst = 0.0
    for name, row in result["rows"].items():
        ratio = row["first"] / row["later"]
        worst = max(worst, ratio)
        line = f"{name:<22} {row['first']:8.2f} {row['later']:8.2f} {ratio:11.2f} {row['first_compiled']:8d}"
        if baseline:
            base = baseline["rows"][name]
            line += f" {base['first']:10.2f} {base['first'] / base['later']:10.2f}"
        print(line)
    ratio_ok = worst <= FIRST_RUN_GOAL
    print(f"\nworst first/later: {worst:.2f}; goal <= {FIRST_RUN_GOAL}: {'PASS' if ratio_ok else 'FAIL'}")
    return [demo_ok, ratio_ok]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1],
                        help="the project's tree to install (default: this checkout)")
    parser.add_argument("--no-baseline", dest="baseline", action="store_false",
                        help="skip the environment installed without the compiled kernels")
    parser.add_argument("--keep", type=Path, help="work here and keep it (default: a temporary folder, removed)")
    args = parser.parse_args(argv)
    print(f"machine: {os.cpu_count()} cores; load {os.getloadavg()[0]:.2f}", flush=True)
    work = args.keep or Path(tempfile.mkdtemp(prefix="mocaptools-firstrun-"))
    try:
        source = work / "source"
        shutil.copytree(args.tree, source, ignore=_ignored)
        result = measure(work / "wheel", source, precompile=True)
        baseline = None
        if args.baseline:                   # a copy of its own: nothing of the first build in its build folder
            shutil.rmtree(source)
            shutil.copytree(args.tree, source, ignore=_ignored)
            baseline = measure(work / "baseline", source, precompile=False)
        outcomes = report(result, baseline)
        print(f"\nload at the end {os.getloadavg()[0]:.2f}; {sum(outcomes)} of {len(outcomes)} targets met")
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
