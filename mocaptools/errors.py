"""Exceptions of mocaptools.

Every error a user can act on is a :class:`MocapError`. The command line turns it
into a one-line ``error: ...`` and exit status 1; any other exception is a bug.

A message that tells the caller which input to give names it by the library's
parameter, as a ``{name}`` field listed in ``inputs``: the library's text shows
the parameter (```rig_path```), and a caller with other names for its inputs
(the command line's flags) shows its own with :meth:`MocapError.naming`, so that
no library message names a command-line flag.
"""

from __future__ import annotations

from typing import Mapping, Sequence

__all__ = ["MocapError", "RecordingError", "RigError", "ControlPointsError", "CalibrationError", "WandError", "OutputError",
           "ShapeError", "name_inputs"]


def name_inputs(text: str, inputs: Sequence[str], names: Mapping[str, str] | None = None) -> str:
    """``text`` with each ``{name}`` field of ``inputs`` replaced by ``names[name]``
    (default, and for a name missing from ``names``: the parameter, ```name```).

    Only the listed fields are replaced, so other braces in ``text`` (in a file
    name, say) stay as they are.

    Parameters
    ----------
    text : str
        A message, with ``{name}`` where it refers to an input.
    inputs : sequence of str
        The names of the fields to replace.
    names : mapping of str to str, optional
        How the caller calls each input (the command line: its flags, ``"--rig"``).

    Returns
    -------
    str
        ``text`` with those fields replaced.
    """
    names = names or {}
    for name in inputs:
        text = text.replace("{" + name + "}", names.get(name, f"`{name}`"))
    return text


class MocapError(Exception):
    """Root of every error caused by bad or unusable input.

    Parameters
    ----------
    message : str
        What was expected and what came. May name inputs the caller can give as
        ``{name}`` fields (see the module docstring).
    inputs : sequence of str
        The names of those fields: the library's parameters.
    """

    def __init__(self, message: str = "", inputs: Sequence[str] = ()):
        self.message = message
        self.inputs = tuple(inputs)
        super().__init__(name_inputs(message, self.inputs))

    def within(self, where: str) -> "MocapError":
        """The same error, of the same type, said of ``where`` (``"where: message"``),
        its input fields kept, so that a caller may name the file or stage it was
        about and the command line still names its flags."""
        return type(self)(f"{where}: {self.message}", self.inputs)

    def renamed(self, name: str, new: str) -> "MocapError":
        """The same error, of the same type, its input field ``name`` called ``new``: for a
        caller that passes its own parameter ``new`` as the callee's ``name``."""
        if name not in self.inputs:
            return self
        return type(self)(self.message.replace("{" + name + "}", "{" + new + "}"),
                          [new if field == name else field for field in self.inputs])

    def naming(self, names: Mapping[str, str]) -> str:
        """The message with its inputs named as ``names`` calls them (a flag per parameter)."""
        return name_inputs(self.message, self.inputs, names) if self.inputs else str(self)

    def __reduce__(self):
        return type(self), (self.message, self.inputs)


class RecordingError(MocapError):
    """A recording that cannot be read as FORMAT.md section 1 describes."""


class RigError(MocapError):
    """A rig file that does not follow FORMAT.md section 2."""


class ControlPointsError(MocapError):
    """A control point file that does not follow FORMAT.md section 3."""


class CalibrationError(MocapError):
    """A calibration that the data cannot support."""


class WandError(MocapError):
    """A wand file that does not follow FORMAT.md section 5."""


class OutputError(MocapError):
    """An output file that cannot be written (its folder is missing, not writable, ...)."""


class ShapeError(MocapError, ValueError):
    """An array argument of the wrong shape."""
