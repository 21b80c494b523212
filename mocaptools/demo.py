"""The demo (``mocap demo``): simulate a studio, then run every stage of the pipeline on it.

:func:`run_demo` simulates the sessions, runs each command's flow on them
(:mod:`mocaptools.workflows`; :func:`mocaptools.reconstruction.reconstruct`),
scores the results against the simulator's truth, and returns the summary it
prints.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from .calibration import model_error_px
from .coverage import PAPER_RATIO
from .evaluation import score_markers
from .files import atomic_write
from .progress import ProgressFn
from .reconstruction import reconstruct
from .rig import load_rig
from .simulation import simulate_calibration, simulate_capture
from .workflows import calibrate_outputs, coverage_outputs, motors_outputs, refine_outputs

__all__ = ["run_demo"]

GHOST_RADIUS_M = 0.02       # a reconstructed point farther than this from every true marker is a ghost


class _Clock:
    """The wall time of each stage, in order (a stage may run several times)."""

    def __init__(self):
        self.stages: list[tuple[str, float]] = []

    def run(self, name, fn, *args, **kwargs):
        """``fn(*args, **kwargs)``, its wall time added to stage ``name``."""
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        self.stages.append((name, time.perf_counter() - start))
        return out


def run_demo(out_dir, seed: int = 0, calibration_seconds: float = 22.5, capture_seconds: float = 1.0,
             walk_seconds: float = 26.0, workers: int = 2, progress: ProgressFn = None) -> str:
    """Simulate the default (realistic) studio, then calibrate, refine, reconstruct,
    compare coverage, plot.

    Sessions: a calibration sweep; a short capture at the full 262 fps (scored
    against the truth, reconstructed with the calibrated rig and with the rig
    refine makes from the tracked walk); a long walk at 10 fps, once tracked and
    once with fixed cameras (for coverage and the motors).

    Parameters
    ----------
    out_dir : str or Path
        Where the sessions and every output go (created).
    seed : int
        Studio and session seed.
    calibration_seconds, capture_seconds, walk_seconds : float
        Lengths of the calibration sweep, the short capture and each walk.
    workers : int
        Worker processes.
    progress : callable, optional
        ``progress(done, total)`` while the sessions are simulated.

    Returns
    -------
    str
        The summary table, for printing.
    """
    out = Path(out_dir)
    clock = _Clock()
    cal = clock.run("simulate calibration", simulate_calibration, out / "calibration", seed=seed,
                    seconds=calibration_seconds, progress=progress)
    cap = clock.run("simulate capture", simulate_capture, out / "capture", seed=seed, seconds=capture_seconds,
                    progress=progress)
    walk = clock.run("simulate walks", simulate_capture, out / "walk", seed=seed, fps=10.0, seconds=walk_seconds,
                     progress=progress)
    fixed = clock.run("simulate walks", simulate_capture, out / "walk-fixed", seed=seed, fps=10.0,
                      seconds=walk_seconds, fixed=True, progress=progress)

    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    result = clock.run("calibrate", calibrate_outputs, cal.recording, out / "calibration" / "fitted_rig.json",
                       report=[figures / "calibration_residuals.png", figures / "calibration_residuals.pdf"],
                       workers=workers)
    truth = load_rig(cal.true_rig)
    model = np.concatenate([model_error_px(c, result.rig[c.id], n=5000) for c in truth])
    rms = np.array([f.rms_px for f in result.fits.values()])

    # the encoders' timing and gains from an ordinary session: the tracked walk
    refined = clock.run("refine", refine_outputs, walk.recording, result.rig,
                        out / "calibration" / "refined_rig.json")

    def offset_error_us(rig):
        return max(abs(rig[c.id].joint_time_offset_ns - c.joint_time_offset_ns) / 1e3 for c in truth)

    # the main figures use the calibrated rig; the refined one is scored beside it
    markers = out / "capture" / "markers.csv"
    with_refined = out / "capture" / "markers_refined.csv"
    summary = clock.run("reconstruct", reconstruct, cap.recording, result.rig, markers, workers=workers)
    clock.run("reconstruct", reconstruct, cap.recording, refined.rig, with_refined, workers=workers)
    truth_markers = pd.read_csv(cap.truth)
    score = score_markers(pd.read_csv(markers), truth_markers, radius_m=GHOST_RADIUS_M)
    score_refined = score_markers(pd.read_csv(with_refined), truth_markers, radius_m=GHOST_RADIUS_M)

    walk_markers, fixed_markers = out / "walk" / "markers.csv", out / "walk-fixed" / "markers.csv"
    clock.run("reconstruct walks", reconstruct, walk.recording, result.rig, walk_markers, workers=workers)
    clock.run("reconstruct walks", reconstruct, fixed.recording, result.rig, fixed_markers, workers=workers)
    with_fixed = clock.run("coverage", coverage_outputs, walk.recording, result.rig, markers_path=walk_markers,
                           fixed_markers_path=fixed_markers,
                           figure=[figures / "fig3_coverage.png", figures / "fig3_coverage.pdf"]).report
    counterfactual = clock.run("coverage", coverage_outputs, walk.recording, result.rig,
                               markers_path=walk_markers).report
    with atomic_write(out / "coverage.json") as stream:
        json.dump({"with_fixed_recording": with_fixed, "counterfactual": counterfactual}, stream, indent=2)

    tracking = clock.run("motors and figures", motors_outputs, walk.recording,
                         [figures / "fig4_motors.png", figures / "fig4_motors.pdf"], statistics=False)
    motors = tracking.rows

    lags = [m.lag_ms for m in motors if np.isfinite(m.lag_ms)]
    rows = [
        ("calibration RMS (px, per camera)", f"{rms.min():.4f} - {rms.max():.4f}"),
        ("calibration model error vs truth (px)", f"median {np.median(model):.4f}, p99 {np.percentile(model, 99):.4f}"),
        ("encoder time offsets vs truth (us)", f"calibrated {offset_error_us(result.rig):.0f} at most, "
                                               f"refined {offset_error_us(refined.rig):.0f} at most"),
        ("reconstruction RMSE vs truth (mm)", f"{score.rmse_mm:.3f} (refined rig: {score_refined.rmse_mm:.3f})"),
        ("reconstruction recall / ghosts", f"{100 * score.recall:.2f} % / {100 * score.ghost_fraction:.3f} % "
                                           f"(refined rig: {100 * score_refined.recall:.2f} % / "
                                           f"{100 * score_refined.ghost_fraction:.3f} %)"),
        ("coverage ratio, fixed recording", f"{with_fixed['ratio']:.3f} (the paper: {PAPER_RATIO})"),
        ("coverage ratio, counterfactual", f"{counterfactual['ratio']:.3f}"),
        ("motor tracking RMS error (deg)", f"{max(m.rms_error_deg for m in motors):.3f} at most, "
                                           f"lag {np.median(lags):.1f} ms (median)"),
    ]
    tables = {"calibration": result.table(), "refine (the tracked walk)": refined.table(),
              "motors (the tracked walk)": tracking.table()}
    return _summary_text(out, seed, rows, clock, summary, tables, figures)


def _summary_text(out: Path, seed: int, rows: list[tuple[str, str]], clock: _Clock, summary, tables: dict,
                  figures: Path) -> str:
    """The demo's summary: the scores (``rows``), the wall time per stage, the
    reconstruction's summary and the stages' tables."""
    width = max(len(k) for k, _ in rows)
    lines = [f"mocap demo in {out}/ (seed {seed})", ""]
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    lines += ["", "  wall time per stage:"]
    totals: dict[str, float] = {}
    for name, seconds in clock.stages:
        totals[name] = totals.get(name, 0.0) + seconds
    lines += [f"    {name:<22} {seconds:6.1f} s" for name, seconds in totals.items()]
    lines += [f"    {'total':<22} {sum(totals.values()):6.1f} s", "", f"  {summary}", ""]
    for title, table in tables.items():
        lines += [f"  {title}:", *("    " + line for line in table.splitlines()), ""]
    lines += [f"  figures in {figures}/: fig3_coverage, fig4_motors, calibration_residuals (.png, .pdf)"]
    return "\n".join(lines)
