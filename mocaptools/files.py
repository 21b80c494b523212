"""Outputs that appear whole or not at all."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "atomic_write", "temporary_beside", "read_input"]


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def temporary_beside(path: Path) -> tuple[int, Path]:
    """Create a hidden temporary file in ``path``'s folder: ``(fd, temporary path)``.

    It gets the permissions an ordinary new file would (``mkstemp`` makes 0600).
    """
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.fchmod(fd, _FILE_MODE)
    return fd, Path(tmp)


def read_input(path: str | os.PathLike, error: type[Exception], what: str) -> bytes:
    """The bytes of an input file; an unreadable file raises ``error`` naming it."""
    path = Path(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read {what}: {exc.strerror or exc}") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    fd, tmp_path = temporary_beside(path)
    os.close(fd)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **open_kwargs):
    """Open a temporary file beside ``path`` for writing; rename it onto ``path`` on success."""
    with atomic_path(path) as tmp_path:
        with open(tmp_path, mode, **open_kwargs) as stream:
            yield stream
