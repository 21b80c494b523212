"""Exceptions of mocaptools.

Every error a user can act on is a :class:`MocapError`. The command line turns it
into a one-line ``error: ...`` and exit status 1; any other exception is a bug.
"""


class MocapError(Exception):
    """Root of every error caused by bad or unusable input."""


class RecordingError(MocapError):
    """A recording that cannot be read as FORMAT.md section 1 describes."""


class RigError(MocapError):
    """A rig file that does not follow FORMAT.md section 2."""


class ControlPointsError(MocapError):
    """A control point file that does not follow FORMAT.md section 3."""


class CalibrationError(MocapError):
    """A calibration that the data cannot support."""


class OutputError(MocapError):
    """An output file that cannot be written (its folder is missing, not writable, ...)."""


class ShapeError(MocapError, ValueError):
    """An array argument of the wrong shape."""
