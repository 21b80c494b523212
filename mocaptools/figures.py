"""The paper's figures from one's own sessions: Fig. 3 (coverage), Fig. 4 (motors)
and the calibration residuals (of a calibration session or a wand session), each
as PNG and vector PDF."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from .calibration import CalibrationResult, calibrate_recording
from .coverage import coverage_points
from .errors import MocapError, OutputError
from .rig import Rig, load_rig
from .workflows import MotorsTracking, track_motors, write_calibration, write_coverage

__all__ = ["PaperFigures", "paper_figures"]


@dataclass
class PaperFigures:
    """What :func:`paper_figures` made.

    Attributes
    ----------
    files : list of Path
        The figures written, in order (each as PNG, then PDF).
    calibration : CalibrationResult or None
        The calibration of the calibration (or wand) session, if one was given.
    coverage : dict or None
        The capture's coverage report (``coverage.json``), if a capture was given.
    motors : list of JointTracking
        The capture's motor tracking statistics (``motors.json``); empty without a capture.
    """

    files: list = field(default_factory=list)
    calibration: Optional[CalibrationResult] = None
    coverage: Optional[dict] = None
    motors: list = field(default_factory=list)


def _both(out_dir: Path, name: str) -> list[Path]:
    """The PNG and PDF paths of figure ``name``."""
    return [out_dir / f"{name}.{suffix}" for suffix in ("png", "pdf")]


def paper_figures(out_dir, *, calibration=None, capture=None, fixed=None, rig_path=None, markers_path=None,
                  fixed_markers_path=None, nominal_rig=None, points_path=None, wand_path=None,
                  workers: int = 2) -> PaperFigures:
    """Calibrate (when a calibration or wand session is given), then draw what the sessions allow.

    Writes into ``out_dir`` (created): with a calibration or wand session,
    ``rig.json`` and ``calibration_residuals`` (a wand session's also says what
    the wand measured: :func:`mocaptools.plots.calibration_report`); with a
    capture, ``fig4_motors`` and ``fig3_coverage`` (each figure as ``.png`` and
    ``.pdf``), ``coverage.json`` and ``motors.json``. The rig for the capture is the one just calibrated, else
    ``rig_path``. Everything is computed before the first file is written, so bad
    input leaves no output (and no ``out_dir``) behind.

    Parameters
    ----------
    out_dir : str or Path
        The output folder.
    calibration, capture, fixed : str or Path, optional
        A calibration session (control points) or a wand session, each with its
        attachments (:func:`mocaptools.calibration.calibrate_recording`); a
        tracked capture; and a fixed-camera capture to compare the capture's
        coverage with (default: the counterfactual).
    rig_path : str or Path, optional
        The rig for the capture, without a calibration session.
    markers_path, fixed_markers_path : str or Path, optional
        The markers of the capture and of the fixed capture, instead of
        reconstructing them.
    nominal_rig, points_path, wand_path : str or Path, optional
        The calibration's nominal rig, control points and wand file, for a
        calibration session without those attachments (by default, its own:
        ``rig_path``, ``points_path`` and ``wand_path`` of
        :func:`mocaptools.calibration.calibrate_recording`).
    workers : int
        Worker processes.

    Returns
    -------
    PaperFigures

    Raises
    ------
    MocapError
        If ``out_dir`` is a file, a capture has no rig, or a stage fails.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: cannot write the figures: it is a file, not a folder")
    result = PaperFigures()
    rig: Optional[Rig] = load_rig(rig_path) if rig_path is not None else None
    if capture is not None and rig is None and calibration is None:
        raise MocapError("a capture needs a rig: give a calibration session or {rig_path}", ["rig_path"])
    if calibration is not None:
        try:
            result.calibration = calibrate_recording(calibration, nominal_rig, points_path, wand_path,
                                                     workers=workers)
        except MocapError as exc:     # its nominal rig is this function's nominal_rig (rig_path is the capture's)
            raise exc.renamed("rig_path", "nominal_rig") from None
        rig = rig or result.calibration.rig
    points = motors = None
    if capture is not None:
        motors: Optional[MotorsTracking] = track_motors(capture)
        result.motors = motors.rows
        points = coverage_points(capture, rig, markers_path=markers_path, fixed_path=fixed,
                                 fixed_markers_path=fixed_markers_path, workers=workers)
        result.coverage = points.report
    out_dir.mkdir(parents=True, exist_ok=True)
    if result.calibration is not None:
        figures = _both(out_dir, "calibration_residuals")
        write_calibration(result.calibration, out_dir / "rig.json", report=figures)
        result.files += figures
    if points is not None:
        figures = _both(out_dir, "fig4_motors")
        motors.write(figures, json_path=out_dir / "motors.json")
        result.files += figures
        figures = _both(out_dir, "fig3_coverage")
        write_coverage(points, out_dir / "coverage.json", figure=figures)
        result.files += figures
    return result
