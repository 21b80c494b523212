"""The demo: simulate a studio, then run every stage of the pipeline on it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .recording import Recording
from .rig import Rig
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
             progress: ProgressFn = None) -> str:
    """Simulate a calibration and a capture session in ``out_dir`` and report on them.

    Returns
    -------
    str
        A short report of what was made, for printing.
    """
    out_dir = Path(out_dir)
    calibration = simulate_calibration(out_dir / "calibration", seed=seed, seconds=calibration_seconds,
                                       progress=progress)
    capture = simulate_capture(out_dir / "capture", seed=seed, seconds=capture_seconds, progress=progress)
    rig = Rig.from_json(calibration.nominal_rig.read_bytes(), str(calibration.nominal_rig))
    lines = [f"demo in {out_dir}/ (seed {seed})",
             _summarise(calibration.recording, rig),
             _summarise(capture.recording, rig),
             f"  ground truth: {calibration.true_rig}, {calibration.truth}, {capture.truth}"]
    return "\n".join(lines)
