"""The demo: simulate a studio, then run every stage of the pipeline on it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import pandas as pd

from .calibration import calibrate_recording, model_error_px
from .evaluation import score_markers
from .reconstruction import reconstruct
from .plots import calibration_report
from .recording import Recording
from .rig import Rig, load_rig
from .simulation import ProgressFn, simulate_calibration, simulate_capture

__all__ = ["run_demo"]


def _summarise(path: Path, rig: Rig) -> str:
    recording = Recording(path)
    n_steps = 0
    n_frames = 0
    pans = []
    for step in recording.steps(list(rig)):
        n_steps += 1
        n_frames += len(step.frames)
        pans.extend(frame.pan_rad for frame in step.frames.values())
    joints = recording.joint_states()
    commands = recording.joint_commands()
    kind = recording.metadata.get("session", {}).get("kind", "?")
    span = np.degrees(np.ptp(pans)) if pans else 0.0
    return (f"  {path.name}: {kind}, {len(recording.cameras)} cameras, {n_steps} time steps, "
            f"{n_frames} frames, {len(joints)} joints measured, {len(commands)} commanded, "
            f"pan span {span:.0f} deg, attachments: {', '.join(sorted(recording.attachments)) or 'none'}")


def run_demo(out_dir, seed: int = 0, calibration_seconds: float = 22.5, capture_seconds: float = 1.0,
             workers: int = 2, progress: ProgressFn = None) -> str:
    """Simulate a calibration and a capture session in ``out_dir``, calibrate, reconstruct, report.

    Returns
    -------
    str
        A short report of what was made and how well it worked, for printing.
    """
    out_dir = Path(out_dir)
    calibration = simulate_calibration(out_dir / "calibration", seed=seed, seconds=calibration_seconds,
                                       progress=progress)
    capture = simulate_capture(out_dir / "capture", seed=seed, seconds=capture_seconds, progress=progress)
    nominal = load_rig(calibration.nominal_rig)
    lines = [f"demo in {out_dir}/ (seed {seed})",
             _summarise(calibration.recording, nominal),
             _summarise(capture.recording, nominal),
             f"  ground truth: {calibration.true_rig}, {calibration.truth}, {capture.truth}",
             ""]

    result = calibrate_recording(calibration.recording, workers=workers)
    fitted_path = out_dir / "calibration" / "fitted_rig.json"
    figure_path = out_dir / "calibration" / "residuals.png"
    result.rig.save(fitted_path)
    calibration_report(result.fits, figure_path)
    truth = load_rig(calibration.true_rig)
    model = np.concatenate([model_error_px(cam, result.rig[cam.id], n=5000) for cam in truth])
    start = np.concatenate([model_error_px(cam, nominal[cam.id], n=5000) for cam in truth])
    lines += ["calibration (mocap calibrate):", result.table(),
              f"  model error against the true rig: median {np.median(model):.4f} px, "
              f"99th percentile {np.percentile(model, 99):.4f} px (the nominal rig: median {np.median(start):.1f} px)",
              f"  wrote {fitted_path} and {figure_path}", ""]

    markers_path = out_dir / "capture" / "markers.csv"
    summary = reconstruct(capture.recording, result.rig, markers_path, workers=workers)
    score = score_markers(pd.read_csv(markers_path), pd.read_csv(capture.truth))
    lines += ["reconstruction (mocap reconstruct, with the fitted rig):", f"  {summary}",
              f"  against the truth: {score}"]
    return "\n".join(lines)
