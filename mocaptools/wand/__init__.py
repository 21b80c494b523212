"""Calibrate pan-tilt cameras from a wand session: no surveyed control points.

A wand session (FORMAT.md section 5) records a rigid wand of three or more
collinear markers at unequal spacing waved through the volume while the stages
follow it, and an L-shaped ground frame lying on the floor for the first
seconds. Every camera's intrinsics, lens, home pose, both axes, joint gains and
encoders' time offset come from one bundle adjustment together with the wand's
pose at every time step used; the wand's marker distances are its constraints
and the ground frame fixes the world's origin, axes and scale. Nobody labels
which blob is which marker.

This package owns the wand calibration (:func:`calibrate_wand_recording`,
:func:`calibrate_wand`). Its stages have their own modules:

- :mod:`mocaptools.wand.wandfile`: ``wand.json``, parsed and validated;
- :mod:`mocaptools.wand.finding`: the time steps, and the wand's image in a frame
  (collinear blobs spaced as its markers, confirmed by the frames either side);
- :mod:`mocaptools.wand.observations`: the ground frame found with the nominal rig,
  the steps used, the wand's first poses, the observations of each camera;
- :mod:`mocaptools.wand.bundle`: the bundle adjustment (Levenberg-Marquardt with the
  wand's poses eliminated by the Schur complement);
- :mod:`mocaptools.wand.fit`: the stages, coarse to fine, the model selection and the
  report (:class:`WandReport`).

The result is a :class:`~mocaptools.calibration.report.CalibrationResult`, as a
control-point calibration's, and the rig written has the same form.
"""

from __future__ import annotations

from ..errors import CalibrationError
from ..recording import Recording
from .fit import MAX_STEPS, MIN_WAND_STEPS, WandReport, calibrate_wand
from .wandfile import WandSpec, load_wand, parse_wand

__all__ = ["WandSpec", "WandReport", "load_wand", "parse_wand", "calibrate_wand", "calibrate_wand_recording",
           "wand_spec_of", "MAX_STEPS", "MIN_WAND_STEPS"]


def wand_spec_of(recording: Recording, wand_path=None) -> WandSpec:
    """The wand file given, else the recording's ``wand.json`` attachment.

    Raises
    ------
    WandError
        If the file is not a valid wand file.
    CalibrationError
        If none was given and the recording has no such attachment (the
        message names the parameter ``{wand_path}``).
    """
    if wand_path is not None:
        return load_wand(wand_path)
    if "wand.json" in recording.attachments:
        return parse_wand(recording.attachments["wand.json"], f"{recording.path} (attachment wand.json)")
    raise CalibrationError(f"{recording.path}: has no wand.json attachment; give the wand with {{wand_path}}",
                           ["wand_path"])


def calibrate_wand_recording(path, rig_path=None, wand_path=None, **options):
    """:func:`calibrate_wand` a recording.

    Parameters
    ----------
    path : str or path-like
        The wand session.
    rig_path : str or path-like, optional
        The nominal rig; by default the recording's ``rig.json`` attachment.
    wand_path : str or path-like, optional
        The wand file; by default the recording's ``wand.json`` attachment.
    **options
        Passed to :func:`calibrate_wand`.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        If an attachment is missing and not given, or the session cannot be calibrated.
    WandError, RigError
        If the wand file or the rig file is bad.
    """
    from ..calibration import nominal_rig_of

    recording = path if isinstance(path, Recording) else Recording(path, keep_joints=True)
    nominal = nominal_rig_of(recording, rig_path)
    return calibrate_wand(recording, nominal, wand_spec_of(recording, wand_path), **options)
