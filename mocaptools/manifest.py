"""What a batch session's outputs depend on, and the record that they are whole.

A session's ``manifest.json`` (:data:`MANIFEST`, written last by
:func:`write_manifest`) records the fingerprint of everything its outputs depend
on, and the size and SHA-256 of every output written. The fingerprint is the
digest (:func:`inputs_digest`) of a dictionary of inputs: the recording
(:func:`recording_fingerprint`: size, modification time and a hash of its first
and last MiB; every file of a rosbag2 folder), the rig a capture was
reconstructed with and the nominal rig and control point files a calibration
used (their SHA-256), the options that change outputs and the mocaptools
version. A later run skips a session whose manifest matches
(:func:`complete_manifest`); a capture whose recording is unchanged keeps its
motors outputs, which depend on nothing else (:func:`motors_current`).

Kill safety. Every file is written to a temporary name and renamed into place;
a session's old manifest is removed before any of its outputs is touched
(:func:`clear_outputs`), so outputs count only with a manifest that matches
them, and a run deletes the temporary files (``.*.part``) a killed one left
(:func:`remove_temporaries`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path
from typing import Optional, Sequence

from . import __version__
from .sessions import CALIBRATION_OUTPUTS, CAPTURE_OUTPUTS, MARKER_OUTPUTS, MOTORS_OUTPUTS, Session

__all__ = [
    "MANIFEST", "MANIFEST_FORMAT", "MANIFEST_VERSION", "recording_fingerprint", "sha256_hex", "file_sha256",
    "inputs_digest", "read_manifest", "complete_manifest", "motors_current", "clear_outputs", "write_manifest",
    "remove_temporaries",
]

#: The per-session manifest, written last.
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "mocaptools-batch-session"
MANIFEST_VERSION = 1

_HEAD_TAIL_BYTES = 1 << 20           # hashed at each end of a recording for its fingerprint


def _file_fingerprint(path: Path) -> dict:
    """Size, modification time and a hash of the first and last MiB of a file."""
    st = path.stat()
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        digest.update(f.read(_HEAD_TAIL_BYTES))
        if st.st_size > 2 * _HEAD_TAIL_BYTES:
            f.seek(st.st_size - _HEAD_TAIL_BYTES)
        digest.update(f.read())
    return {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "head_tail_blake2b": digest.hexdigest()}


def recording_fingerprint(path: Path) -> dict:
    """The fingerprint of a ``.mcap`` file, or of every file of a rosbag2 folder.

    Parameters
    ----------
    path : Path
        The recording: a ``.mcap`` file or a rosbag2 folder.

    Returns
    -------
    dict
        ``{"bytes", "mtime_ns", "head_tail_blake2b"}`` of the file, or one such
        dictionary per file name of the folder (hidden names left out).
    """
    if path.is_dir():
        return {p.name: _file_fingerprint(p) for p in sorted(path.iterdir()) if p.is_file()
                and not p.name.startswith(".")}
    return _file_fingerprint(path)


def sha256_hex(data: bytes) -> str:
    """The SHA-256 of ``data``, in hexadecimal."""
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: Path) -> str:
    """The SHA-256 of the file at ``path``, in hexadecimal (read in blocks of 1 MiB)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def inputs_digest(inputs: dict) -> str:
    """The fingerprint of a session's ``inputs``: the SHA-256 of their canonical JSON."""
    return sha256_hex(json.dumps(inputs, sort_keys=True, separators=(",", ":")).encode())


def read_manifest(out: Path) -> Optional[dict]:
    """The manifest in the session folder ``out``, or None when there is none or it is not one."""
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        return None
    return manifest


def complete_manifest(out: Path, fingerprint: str, expected: Sequence[str]) -> Optional[dict]:
    """The manifest, when it matches ``fingerprint``, lists every output of ``expected``,
    and every output it lists is there whole.

    Parameters
    ----------
    out : Path
        The session's output folder, holding :data:`MANIFEST`.
    fingerprint : str
        The digest of the session's inputs now (:func:`inputs_digest`).
    expected : sequence of str
        The file names (in ``out``) the session must have produced.

    Returns
    -------
    dict or None
        The parsed manifest; None where there is none, it is not one, its fingerprint differs,
        an expected output is not listed, or a listed output is missing or not of its listed size.
    """
    manifest = read_manifest(out)
    if manifest is None or manifest.get("fingerprint") != fingerprint:
        return None
    try:
        if not set(expected) <= set(manifest["outputs"]):
            return None
        for name, meta in manifest["outputs"].items():
            if (out / name).stat().st_size != meta["bytes"]:
                return None
    except (OSError, KeyError, TypeError, AttributeError):
        return None
    return manifest


def motors_current(out: Path, recording: dict) -> bool:
    """Whether the motors outputs in ``out`` were made from this recording by this version
    (they depend on nothing else), as its manifest says.

    ``recording`` is the recording's :func:`recording_fingerprint`.

    Parameters
    ----------
    out : Path
        The session's output folder, holding :data:`MANIFEST`.
    recording : dict
        The recording's fingerprint now, compared with the one the manifest lists.

    Returns
    -------
    bool
        True where the manifest lists this recording and this mocaptools version, and every
        output of :data:`MOTORS_OUTPUTS` is there with its listed size.
    """
    manifest = read_manifest(out)
    if manifest is None or manifest.get("inputs", {}).get("recording") != recording \
            or manifest.get("inputs", {}).get("mocaptools") != __version__:
        return False
    try:
        return all((out / name).stat().st_size == manifest["outputs"][name]["bytes"] for name in MOTORS_OUTPUTS)
    except (OSError, KeyError, TypeError, AttributeError):
        return False


def clear_outputs(out: Path, keep: Sequence[str] = ()) -> None:
    """Remove a session's manifest (first), then its outputs but ``keep``, and temporary files.

    Parameters
    ----------
    out : Path
        The session's output folder. Files that are not there are no error.
    keep : sequence of str
        File names (in ``out``) left in place: a capture's current motors outputs, and the
        markers its early step detected (:data:`~mocaptools.sessions.DETECTED`).

    Raises
    ------
    OSError
        If a file that is there cannot be removed.
    """
    (out / MANIFEST).unlink(missing_ok=True)
    for name in CALIBRATION_OUTPUTS + CAPTURE_OUTPUTS + MARKER_OUTPUTS:
        if name not in keep:
            (out / name).unlink(missing_ok=True)
    for path in out.glob(".*.part"):
        if path.name not in keep:
            path.unlink(missing_ok=True)


def write_manifest(out: Path, session: Session, inputs: dict, outputs: Sequence[str], results: dict) -> None:
    """Write the manifest of ``session`` into its folder ``out``, atomically (last of its files).

    Parameters
    ----------
    out : Path
        The session's output folder.
    session : Session
    inputs : dict
        What its outputs depend on (their digest is the fingerprint).
    outputs : sequence of str
        The names of the outputs written, each recorded with its size and SHA-256.
    results : dict
        The summary's numbers, for a later run that skips the session.
    """
    from .files import atomic_write

    manifest = {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION,
        "session": session.path, "kind": session.kind, "calibration": session.calibration,
        "fingerprint": inputs_digest(inputs), "inputs": inputs,
        "outputs": {name: {"bytes": (out / name).stat().st_size, "sha256": file_sha256(out / name)}
                    for name in outputs},
        "results": results,
    }
    with atomic_write(out / MANIFEST) as stream:
        stream.write(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def remove_temporaries(out_dir: Path) -> None:
    """Delete the temporary files (``.*.part``) a killed run left behind anywhere under ``out_dir``."""
    for folder, _dirs, files in os.walk(out_dir):
        for name in files:
            if name.startswith(".") and name.endswith(".part"):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(folder, name))
