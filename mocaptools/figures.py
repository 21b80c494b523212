"""The paper's figures from one's own sessions: Fig. 3 (coverage), Fig. 4 (motors)
and the calibration residuals, each as PNG and vector PDF."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from .calibration import CalibrationResult, calibrate_recording
from .coverage import coverage as coverage_of
from .errors import MocapError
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
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = PaperFigures()
    rig: Optional[Rig] = load_rig(rig_path) if rig_path is not None else None
    if calibration is not None:
        result.calibration = calibrate_recording(calibration, workers=workers)
        result.calibration.rig.save(out_dir / "rig.json")
        rig = rig or result.calibration.rig
        _both(lambda p: calibration_report(result.calibration.fits, p), out_dir, "calibration_residuals",
              result.files)
    if capture is not None:
        if rig is None:
            raise MocapError("a capture needs a rig: give a calibration session or --rig")
        recording = Recording(capture)
        states, commands = recording.joint_states(), recording.joint_commands()
        result.motors = joint_tracking(states, commands)
        _both(lambda p: motors_figure(states, commands, p), out_dir, "fig4_motors", result.files)
        fig3 = [out_dir / "fig3_coverage.png", out_dir / "fig3_coverage.pdf"]
        report = coverage_of(capture, rig, markers_path=markers_path, fixed_path=fixed,
                             fixed_markers_path=fixed_markers_path, workers=workers, figure_path=fig3)
        result.files += fig3
        result.coverage = report
        with atomic_write(out_dir / "coverage.json") as stream:
            json.dump(report, stream, indent=2)
        with atomic_write(out_dir / "motors.json") as stream:
            json.dump([r.to_dict() for r in result.motors], stream, indent=2)
    return result
