"""The paper's figures from one's own sessions: Fig. 3 (coverage), Fig. 4 (motors)
and the calibration residuals, each as PNG and vector PDF."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from .calibration import CalibrationResult, calibrate_recording
from .coverage import coverage_points
from .errors import MocapError, OutputError
from .files import atomic_write
from .motors import joint_tracking
from .plots import calibration_report, motors_figure
from .recording import Recording
from .rig import Rig, load_rig

__all__ = ["PaperFigures", "paper_figures"]


@dataclass
class PaperFigures:
    files: list = field(default_factory=list)
    calibration: Optional[CalibrationResult] = None
    coverage: Optional[dict] = None
    motors: list = field(default_factory=list)


def _both(draw, out_dir: Path, name: str, files: list) -> None:
    for suffix in ("png", "pdf"):
        path = out_dir / f"{name}.{suffix}"
        draw(path)
        files.append(path)


def paper_figures(out_dir, *, calibration=None, capture=None, fixed=None, rig_path=None, markers_path=None,
                  fixed_markers_path=None, workers: int = 2) -> PaperFigures:
    """Calibrate (when a calibration session is given), then draw what the sessions allow.

    The rig for the capture is the one just calibrated, else ``rig_path``.
    Everything is computed before the first file is written, so bad input leaves
    no output (and no ``out_dir``) behind.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: cannot write the figures: it is a file, not a folder")
    result = PaperFigures()
    rig: Optional[Rig] = load_rig(rig_path) if rig_path is not None else None
    if capture is not None and rig is None and calibration is None:
        raise MocapError("a capture needs a rig: give a calibration session or --rig")
    if calibration is not None:
        result.calibration = calibrate_recording(calibration, workers=workers)
        rig = rig or result.calibration.rig
    points = None
    if capture is not None:
        recording = Recording(capture)
        states, commands = recording.joint_states(), recording.joint_commands()
        try:
            result.motors = joint_tracking(states, commands)
        except MocapError as exc:
            raise MocapError(f"{recording.path}: {exc}") from None
        points = coverage_points(capture, rig, markers_path=markers_path, fixed_path=fixed,
                                 fixed_markers_path=fixed_markers_path, workers=workers)
        result.coverage = points.report
    out_dir.mkdir(parents=True, exist_ok=True)
    if result.calibration is not None:
        result.calibration.rig.save(out_dir / "rig.json")
        _both(lambda p: calibration_report(result.calibration.fits, p), out_dir, "calibration_residuals",
              result.files)
    if points is not None:
        _both(lambda p: motors_figure(states, commands, p), out_dir, "fig4_motors", result.files)
        _both(points.draw, out_dir, "fig3_coverage", result.files)
        with atomic_write(out_dir / "coverage.json") as stream:
            json.dump(points.report, stream, indent=2)
        with atomic_write(out_dir / "motors.json") as stream:
            json.dump([r.to_dict() for r in result.motors], stream, indent=2)
    return result
