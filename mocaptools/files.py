"""Outputs that appear whole or not at all; inputs read with bounds.

Every output is written to a hidden temporary file beside it (``.NAME.XXXX.part``)
and renamed onto it once complete; on any error the temporary file is removed and
an existing output is left as it was. Inputs are opened read-only, must be regular
files (a FIFO or device would block or never end) and are read only up to a size
bound, so a hostile path cannot hang a command or fill the memory.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path
from typing import Iterator, Optional, Sequence, Union

from .errors import OutputError

__all__ = ["atomic_path", "atomic_write", "check_output", "temporary_beside", "read_input", "path_list", "Paths",
           "MAX_INPUT_BYTES"]

#: The largest small input (rig file, control points) read, bytes.
MAX_INPUT_BYTES = 64 << 20

#: One path, or several (the same figure in several formats, say).
Paths = Union[str, os.PathLike, Sequence[Union[str, os.PathLike]]]


def path_list(paths: Optional[Paths]) -> list:
    """``paths`` as a list: none, one path, or a sequence of them."""
    if paths is None:
        return []
    if isinstance(paths, (str, os.PathLike)):
        return [paths]
    return list(paths)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def temporary_beside(path: Path) -> tuple[int, Path]:
    """Create a hidden temporary file in ``path``'s folder: ``(fd, temporary path)``.

    It gets the permissions an ordinary new file would (``mkstemp`` makes 0600).
    """
    check_output(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the output: {exc.strerror or exc}") from None
    os.fchmod(fd, _FILE_MODE)
    return fd, Path(tmp)


def check_output(path: str | os.PathLike) -> None:
    """Raise OutputError unless ``path`` can be written: its folder exists and it is not a folder.

    Commands call it for every output before they start work, so that a typo in
    an output path fails at once and leaves nothing behind.
    """
    path = Path(path)
    parent = path.parent
    if not parent.is_dir():
        what = "does not exist" if not parent.exists() else "is not a folder"
        raise OutputError(f"{path}: cannot write the output: the folder {parent} {what}")
    if path.is_dir():
        raise OutputError(f"{path}: cannot write the output: it is a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot write the output: no permission to write in {parent}")


def read_input(path: str | os.PathLike, error: type[Exception], what: str, limit: int = MAX_INPUT_BYTES) -> bytes:
    """The bytes of an input file, at most ``limit``; otherwise ``error`` naming the file.

    Parameters
    ----------
    path : str or os.PathLike
        The input file; it must be a regular file.
    error : type of Exception
        The exception raised for any failure, called with one message (a :class:`MocapError`
        subclass, e.g. ``RigError``).
    what : str
        What the file holds, for the message (``"rig file"``).
    limit : int
        The most bytes read; a bigger file is refused.

    Returns
    -------
    bytes
        The whole content of the file.

    Raises
    ------
    error
        If ``path`` is not a regular file, cannot be opened or read, or holds more than
        ``limit`` bytes; the message names ``path`` and ``what``.
    """
    path = Path(path)
    try:
        if not stat.S_ISREG(path.stat().st_mode):
            raise error(f"{path}: cannot read {what}: not a regular file")
        with open(path, "rb") as stream:
            data = stream.read(limit + 1)
    except OSError as exc:
        raise error(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise error(f"{path}: cannot read {what}: larger than {limit >> 20} MiB")
    return data


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    fd, tmp_path = temporary_beside(path)
    os.close(fd)
    try:
        try:
            yield tmp_path
        except OSError as exc:
            if exc.filename is not None and Path(exc.filename) != tmp_path:
                raise                   # about another file
            # writing the temporary file failed (a full disk, say): name the output, not the temporary
            raise OutputError(f"{path}: cannot write the output: {exc.strerror or exc}") from None
        try:
            os.replace(tmp_path, path)
        except OSError as exc:
            raise OutputError(f"{path}: cannot write the output: {exc.strerror or exc}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **open_kwargs):
    """Open a temporary file beside ``path`` for writing; rename it onto ``path`` on success.

    Parameters
    ----------
    path : str or os.PathLike
        The output file; untouched if the ``with`` block raises.
    mode : str
        The :func:`open` mode of the temporary file, ``"w"`` or ``"wb"`` (or another writing mode).
    **open_kwargs
        Passed on to :func:`open` (``encoding``, ``newline``, ...).

    Yields
    ------
    file object
        The temporary file, open for writing; closed and renamed onto ``path`` when the block ends.

    Raises
    ------
    OutputError
        If ``path`` cannot be written (see :func:`check_output`), or writing the temporary file
        or renaming it fails.
    """
    with atomic_path(path) as tmp_path:
        with open(tmp_path, mode, **open_kwargs) as stream:
            yield stream
