"""Path in, files out: the outputs of each command, made in one place for every caller.

This module owns the flows from a session's path to the files a command writes:
which outputs are checked before any work starts, which analysis makes them,
and how they are written (each whole or not at all, :mod:`mocaptools.files`).
The command line (``mocaptools.cli``), the batch (:mod:`mocaptools.batch`), the
paper's figures (:mod:`mocaptools.figures`) and the demo (:mod:`mocaptools.demo`)
call these functions instead of writing the flows themselves:

- :func:`calibrate_outputs` (``mocap calibrate``): the calibrated rig, and on
  request the residuals figure and the calibration table; :func:`write_calibration`
  writes them from a calibration already made;
- :func:`refine_outputs` (``mocap refine``): the refined rig;
- :func:`coverage_outputs` (``mocap coverage``): ``COVERAGE.json`` and the
  paper's Fig. 3; :func:`write_coverage` writes them from a coverage already
  measured;
- :func:`motors_outputs` (``mocap motors``): the paper's Fig. 4 and the tracking
  statistics as ``.json`` and ``.csv``; :func:`track_motors` reads a recording's
  joints and measures their tracking (:class:`MotorsTracking`), whose
  :meth:`MotorsTracking.write` writes the files.

The other commands already take paths and write files: ``mocap reconstruct``
(:func:`mocaptools.reconstruction.reconstruct`), ``mocap export``
(:func:`mocaptools.export.export_view`), ``mocap simulate``
(:mod:`mocaptools.simulation`), ``mocap info`` (:func:`mocaptools.info.summarize`),
``mocap batch`` (:func:`mocaptools.batch.run_batch`), ``mocap figures``
(:func:`mocaptools.figures.paper_figures`) and ``mocap demo``
(:func:`mocaptools.demo.run_demo`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

from .errors import MocapError
from .files import Paths, atomic_write, check_output, path_list

__all__ = ["MotorsTracking", "calibrate_outputs", "write_calibration", "refine_outputs", "coverage_outputs",
           "write_coverage", "track_motors", "motors_outputs"]


def _check_figures(paths: list) -> None:
    """OutputError unless every figure path can be written in its format."""
    if paths:
        from .plots import check_figure_path

        for path in paths:
            check_figure_path(path)


def _rig(rig):
    """A :class:`~mocaptools.rig.Rig` as it is, or the rig file at a path, loaded."""
    from .rig import Rig, load_rig

    return rig if isinstance(rig, Rig) else load_rig(rig)


# ----------------------------------------------------------------------------- calibration

def calibrate_outputs(recording, output, *, rig_path=None, points_path=None, wand_path=None,
                      report: Optional[Paths] = None, table=None, **options):
    """Calibrate a calibration session or a wand session and write the rig (``mocap calibrate``).

    Every output is checked before the work starts, so that a bad output path
    fails at once and leaves nothing behind.

    Parameters
    ----------
    recording : str or Path
        The calibration session or the wand session (a ``.mcap`` file or a
        rosbag2 folder).
    output : str or Path
        The calibrated rig file.
    rig_path, points_path : str or Path, optional
        The nominal rig and the control points; default the recording's
        ``rig.json`` and ``control_points.csv`` attachments.
    wand_path : str or Path, optional
        The wand file (FORMAT.md section 5): calibrate from the wand. Default:
        from the wand when the recording is a wand session
        (:func:`mocaptools.calibration.is_wand_session`), its ``wand.json``
        attachment the wand file.
    report : path or sequence of paths, optional
        Draw the residuals (:func:`mocaptools.plots.calibration_report`) once and write them to each.
    table : str or Path, optional
        Write the table of the fit (:meth:`CalibrationResult.table`) to this text file.
    **options
        Those of :func:`mocaptools.calibration.calibrate` (``method``, ``fit_k3``,
        ``fit_scale``, ``lens_terms``, ``harmonics``, ``static_reflections``,
        ``workers``, ``progress``); a wand session takes all but ``method``
        other than ``"ours"`` (:func:`mocaptools.wand.calibrate_wand`).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    MocapError
        On an output that cannot be written, or anything the calibration raises.
    """
    from .calibration import calibrate_recording

    check_output(output)
    figures = path_list(report)
    _check_figures(figures)
    if table is not None:
        check_output(table)
    result = calibrate_recording(recording, rig_path, points_path, wand_path, **options)
    write_calibration(result, output, report=figures, table=table)
    return result


def write_calibration(result, output=None, *, report: Optional[Paths] = None, table=None) -> None:
    """Write the outputs of a calibration already made, each atomically.

    Parameters
    ----------
    result : CalibrationResult
    output : str or Path, optional
        The rig file.
    report : path or sequence of paths, optional
        The residuals figure, once per path (its suffix picks the format).
    table : str or Path, optional
        The table of the fit, as ``mocap calibrate`` prints it, with a final newline.
    """
    if report is not None:
        from .plots import calibration_report

        figures = path_list(report)
        if figures:
            calibration_report(result.fits, figures, wand=result.wand, uncalibrated=list(result.uncalibrated))
    if output is not None:
        result.rig.save(output)
    if table is not None:
        with atomic_write(table) as stream:
            stream.write(result.table() + "\n")


def refine_outputs(capture, rig, output, **options):
    """Refine a rig's joint time offsets and gains from a capture session and write it (``mocap refine``).

    Parameters
    ----------
    capture : str or Path
        The capture session.
    rig : Rig, or str or Path
        The calibrated rig, or its file.
    output : str or Path
        The refined rig file (checked before the work starts).
    **options
        Those of :func:`mocaptools.refine.refine` (``min_views``, ``gate_px``,
        ``max_steps``, ``fit_axes``, ``progress``).

    Returns
    -------
    RefineResult
    """
    from .refine import refine_recording

    check_output(output)
    result = refine_recording(capture, _rig(rig), **options)
    result.rig.save(output)
    return result


# ----------------------------------------------------------------------------- coverage

def coverage_outputs(recording, rig, output=None, *, figure: Optional[Paths] = None, markers_path=None,
                     fixed_path=None, fixed_markers_path=None, min_views: int = 3, trim: float = 0.0,
                     workers: int = 2):
    """Measure tracked against fixed-camera coverage and write ``COVERAGE.json`` (``mocap coverage``).

    Parameters
    ----------
    recording : str or Path
        The tracking session.
    rig : Rig, or str or Path
        The calibrated rig, or its file (loaded after the outputs are checked).
    output : str or Path, optional
        ``COVERAGE.json`` (:func:`mocaptools.coverage.coverage`'s report).
    figure : path or sequence of paths, optional
        Draw the paper's Fig. 3 to each.
    markers_path, fixed_path, fixed_markers_path, min_views, trim, workers
        As :func:`mocaptools.coverage.coverage_points` takes them.

    Returns
    -------
    CoveragePoints
        The report and the points behind it.
    """
    from .coverage import coverage_points

    if output is not None:
        check_output(output)
    figures = path_list(figure)
    _check_figures(figures)
    points = coverage_points(recording, _rig(rig), markers_path=markers_path, fixed_path=fixed_path,
                             fixed_markers_path=fixed_markers_path, min_views=min_views, trim=trim,
                             workers=workers)
    write_coverage(points, output, figure=figures)
    return points


def write_coverage(points, output=None, *, figure: Optional[Paths] = None) -> None:
    """Write the outputs of a coverage already measured, each atomically.

    Parameters
    ----------
    points : CoveragePoints
    output : str or Path, optional
        The report as JSON (``COVERAGE.json``).
    figure : path or sequence of paths, optional
        The paper's Fig. 3, drawn once and written to each path.
    """
    figures = path_list(figure)
    if figures:
        points.draw(figures)
    if output is not None:
        with atomic_write(output) as stream:
            json.dump(points.report, stream, indent=2)


# ----------------------------------------------------------------------------- motors

@dataclass(frozen=True)
class MotorsTracking:
    """A recording's measured and commanded joints, and how well each followed its commands.

    Attributes
    ----------
    recording : str
        The recording read.
    states, commands : dict of str to JointSeries
        Measured and commanded joint angles by joint name.
    rows : list of JointTracking
        The statistics of every joint both commanded and measured, by name.
    files : tuple of str
        What :func:`motors_outputs` wrote (empty for :func:`track_motors`).
    """

    recording: str
    states: dict
    commands: dict
    rows: list
    files: tuple = field(default=())

    def table(self) -> str:
        """The statistics as ``mocap motors`` prints them."""
        from .motors import format_table

        return format_table(self.rows)

    def write(self, figure: Optional[Paths] = None, *, json_path=None, csv_path=None) -> list[str]:
        """Write the paper's Fig. 4 to each ``figure`` path and the statistics to
        ``json_path`` and ``csv_path``, each atomically; returns the paths written, in order."""
        from .motors import write_tracking_csv, write_tracking_json
        from .plots import motors_figure

        written = [os.fspath(path) for path in path_list(figure)]
        if written:
            motors_figure(self.states, self.commands, written)
        if json_path is not None:
            write_tracking_json(self.rows, json_path)
            written.append(os.fspath(json_path))
        if csv_path is not None:
            write_tracking_csv(self.rows, csv_path)
            written.append(os.fspath(csv_path))
        return written


def track_motors(recording) -> MotorsTracking:
    """Read a recording's measured and commanded joints and measure their tracking.

    Parameters
    ----------
    recording : str or Path, or Recording
        The session, or one already open (whose kept joint states are then used:
        ``Recording(..., keep_joints=True)`` after a reconstruction).

    Returns
    -------
    MotorsTracking

    Raises
    ------
    MocapError
        If the recording cannot be read, or no joint is both commanded and
        measured (naming the recording).
    """
    from .motors import joint_tracking
    from .recording import Recording

    opened = recording if isinstance(recording, Recording) else Recording(recording)
    states, commands = opened.joint_states(), opened.joint_commands()
    try:
        rows = joint_tracking(states, commands)
    except MocapError as exc:
        raise exc.within(opened.path) from None
    return MotorsTracking(str(opened.path), states, commands, rows)


def motors_outputs(recording, figure: Paths, *, statistics: bool = True) -> MotorsTracking:
    """Draw the paper's Fig. 4 of a recording and write its tracking statistics (``mocap motors``).

    Every output is checked before the recording is read.

    Parameters
    ----------
    recording : str or Path, or Recording
        See :func:`track_motors`.
    figure : path or sequence of paths
        The figure (png, pdf or svg), once per path.
    statistics : bool
        Also write the statistics beside the first figure, as ``.json`` and
        ``.csv`` (its path with those suffixes).

    Returns
    -------
    MotorsTracking
        With ``files``: the figures, then the statistics files.
    """
    figures = path_list(figure)
    if not figures:
        raise MocapError("expected at least one figure path for the motors, got none")
    _check_figures(figures)          # a .json or .csv figure (which its statistics would overwrite) too
    stem = Path(figures[0]).with_suffix("")
    stats = (f"{stem}.json", f"{stem}.csv") if statistics else (None, None)
    for path in stats:
        if path is not None:
            check_output(path)
    tracking = track_motors(recording)
    files = tracking.write(figures, json_path=stats[0], csv_path=stats[1])
    return replace(tracking, files=tuple(files))
