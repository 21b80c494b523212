"""Outputs written whole or not at all, outputs checked before any work, inputs read with bounds."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from mocaptools import files
from mocaptools.errors import MocapError, OutputError, RigError
from mocaptools.files import atomic_path, atomic_write, check_output, read_input, temporary_beside


def listing(folder: Path) -> list[str]:
    """Every name in ``folder``, hidden ones included."""
    return sorted(p.name for p in folder.iterdir())


def assert_one_clear_line(exc: pytest.ExceptionInfo, path: Path, what: str) -> None:
    """The error names the output first, says what is wrong on one line and hides the OSError behind it."""
    message = str(exc.value)
    assert message == f"{path}: cannot write the output: {what}"
    assert "\n" not in message and ".part" not in message
    assert exc.value.__cause__ is None and (exc.value.__context__ is None or exc.value.__suppress_context__)


# ----------------------------------------------------------------------------- atomic writes


def test_output_appears_only_when_complete(tmp_path):
    out = tmp_path / "markers.csv"
    with atomic_write(out) as stream:
        stream.write("time_ns,x\n")
        stream.flush()
        assert not out.exists()                                  # nothing under the output's name yet
        (part,) = listing(tmp_path)                              # the temporary file, hidden, beside it
        assert part.startswith(".markers.csv.") and part.endswith(".part")
        assert (tmp_path / part).read_text() == "time_ns,x\n"
        stream.write("1,2\n")
    assert listing(tmp_path) == ["markers.csv"]
    assert out.read_text() == "time_ns,x\n1,2\n"


def test_binary_mode_and_open_arguments_are_passed_on(tmp_path):
    out = tmp_path / "data.bin"
    with atomic_write(out, "wb") as stream:
        stream.write(b"\x00\xffab")
    assert out.read_bytes() == b"\x00\xffab"
    with atomic_write(tmp_path / "table.csv", newline="") as stream:
        stream.write("a\r\nb\n")
    assert (tmp_path / "table.csv").read_bytes() == b"a\r\nb\n"        # no newline translation


def test_an_exception_mid_write_leaves_no_file_and_no_temporary(tmp_path):
    out = tmp_path / "rig.json"
    with pytest.raises(ValueError, match="a bug in the middle"):
        with atomic_write(out) as stream:
            stream.write('{"cameras": [')
            raise ValueError("a bug in the middle")              # not an OSError: passes through unchanged
    assert listing(tmp_path) == []


def test_a_failure_keeps_the_existing_output_as_it_was(tmp_path):
    out = tmp_path / "rig.json"
    out.write_text("the previous rig")
    before = out.stat()
    with pytest.raises(KeyboardInterrupt):
        with atomic_write(out) as stream:
            stream.write("half a new ri")
            raise KeyboardInterrupt                              # even an interrupt
    assert listing(tmp_path) == ["rig.json"] and out.read_text() == "the previous rig"
    after = out.stat()
    assert (after.st_ino, after.st_mtime_ns, after.st_size) == (before.st_ino, before.st_mtime_ns, before.st_size)


def test_success_replaces_the_existing_output_in_one_step(tmp_path):
    out = tmp_path / "rig.json"
    out.write_text("old")
    with atomic_write(out) as stream:
        stream.write("new")
        stream.flush()
        assert out.read_text() == "old"                          # readers see the old file until the end
    assert out.read_text() == "new" and listing(tmp_path) == ["rig.json"]


def test_a_full_disk_names_the_output_not_its_temporary(tmp_path):
    out = tmp_path / "motors.png"
    out.write_bytes(b"old figure")
    with pytest.raises(OutputError) as exc:
        with atomic_path(out) as tmp:
            tmp.write_bytes(b"half a PN")
            raise OSError(28, "No space left on device")        # as write() fails: no file name
    assert_one_clear_line(exc, out, "No space left on device")
    assert listing(tmp_path) == ["motors.png"] and out.read_bytes() == b"old figure"


def test_an_error_about_the_temporary_file_names_the_output(tmp_path):
    out = tmp_path / "figure.png"
    with pytest.raises(OutputError) as exc:
        with atomic_path(out) as tmp:
            raise PermissionError(13, "Permission denied", str(tmp))
    assert_one_clear_line(exc, out, "Permission denied")
    assert listing(tmp_path) == []


def test_an_error_about_another_file_passes_through(tmp_path):
    out = tmp_path / "markers.csv"
    with pytest.raises(FileNotFoundError) as exc:
        with atomic_write(out):
            open(tmp_path / "no-such-input.csv")
    assert not isinstance(exc.value, MocapError) and exc.value.filename == str(tmp_path / "no-such-input.csv")
    assert listing(tmp_path) == []


def test_a_failed_rename_is_an_output_error_and_leaves_nothing(tmp_path, monkeypatch):
    out = tmp_path / "coverage.json"

    def no_rename(src, dst):
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(files.os, "replace", no_rename)
    with pytest.raises(OutputError) as exc:
        with atomic_write(out) as stream:
            stream.write("{}")
    assert_one_clear_line(exc, out, "Invalid cross-device link")
    assert listing(tmp_path) == []


def test_outputs_get_the_permissions_of_an_ordinary_new_file(tmp_path):
    ordinary = tmp_path / "ordinary.txt"
    ordinary.write_text("x")                                    # as open() makes a file: 0666 less the umask
    with atomic_write(tmp_path / "atomic.txt") as stream:
        stream.write("x")
    mode = stat.S_IMODE((tmp_path / "atomic.txt").stat().st_mode)
    assert mode == stat.S_IMODE(ordinary.stat().st_mode)          # not mkstemp's private 0600


def test_temporary_beside_makes_a_hidden_file_in_the_outputs_folder(tmp_path):
    out = tmp_path / "sub" / "rig.json"
    out.parent.mkdir()
    fd, tmp = temporary_beside(out)
    try:
        assert tmp.parent == out.parent and tmp.name.startswith(".rig.json.") and tmp.name.endswith(".part")
        os.write(fd, b"abc")
    finally:
        os.close(fd)
    assert tmp.read_bytes() == b"abc" and not out.exists()
    with pytest.raises(OutputError, match=r"the folder .*missing does not exist"):
        temporary_beside(tmp_path / "missing" / "rig.json")


# ----------------------------------------------------------------------------- outputs checked first


def test_check_output_accepts_a_new_or_an_existing_file(tmp_path):
    check_output(tmp_path / "new.csv")
    (tmp_path / "old.csv").write_text("kept")
    check_output(str(tmp_path / "old.csv"))                     # a str as well as a Path
    assert listing(tmp_path) == ["old.csv"] and (tmp_path / "old.csv").read_text() == "kept"


def test_check_output_in_a_missing_folder(tmp_path):
    out = tmp_path / "no" / "such" / "markers.csv"
    with pytest.raises(OutputError) as exc:
        check_output(out)
    assert_one_clear_line(exc, out, f"the folder {out.parent} does not exist")
    assert listing(tmp_path) == []                              # no folder made on the way


def test_check_output_under_a_file_taken_for_a_folder(tmp_path):
    (tmp_path / "rig.json").write_text("{}")
    out = tmp_path / "rig.json" / "markers.csv"
    with pytest.raises(OutputError) as exc:
        check_output(out)
    assert_one_clear_line(exc, out, f"the folder {out.parent} is not a folder")
    assert (tmp_path / "rig.json").read_text() == "{}"


def test_check_output_of_a_folder(tmp_path):
    (tmp_path / "figures").mkdir()
    with pytest.raises(OutputError) as exc:
        check_output(tmp_path / "figures")
    assert_one_clear_line(exc, tmp_path / "figures", "it is a folder")
    with pytest.raises(OutputError, match=r"cannot write the output: it is a folder"):
        with atomic_write(tmp_path):
            pass
    assert listing(tmp_path) == ["figures"] and listing(tmp_path / "figures") == []


def test_check_output_where_nothing_may_be_written(tmp_path):
    """A read-only folder refuses the output at once, as writing would (root may write anyway)."""
    folder = tmp_path / "readonly"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        try:
            (folder / "probe").touch()
            (folder / "probe").unlink()
            writable = True                                      # root: the permission bits do not bind
        except PermissionError:
            writable = False
        out = folder / "markers.csv"
        if writable:
            check_output(out)
            with atomic_write(out) as stream:
                stream.write("x")
            assert out.read_text() == "x"
        else:
            with pytest.raises(OutputError) as exc:
                check_output(out)
            assert_one_clear_line(exc, out, f"no permission to write in {folder}")
            with pytest.raises(OutputError, match="no permission to write in"):
                with atomic_write(out):
                    pass
            assert listing(folder) == []
    finally:
        folder.chmod(0o700)


def test_check_output_asks_for_write_and_search_permission(tmp_path, monkeypatch):
    asked = []

    def access(path, mode):
        asked.append((Path(path), mode))
        return False

    monkeypatch.setattr(files.os, "access", access)
    out = tmp_path / "coverage.json"
    with pytest.raises(OutputError) as exc:
        check_output(out)
    assert_one_clear_line(exc, out, f"no permission to write in {tmp_path}")
    assert asked == [(tmp_path, os.W_OK | os.X_OK)]


# ----------------------------------------------------------------------------- bounded inputs


def test_read_input_gives_the_bytes_up_to_the_limit(tmp_path):
    path = tmp_path / "rig.json"
    path.write_bytes(b"0123456789")
    assert read_input(path, RigError, "rig file") == b"0123456789"
    assert read_input(str(path), RigError, "rig file", limit=10) == b"0123456789"      # exactly the limit


def test_read_input_refuses_more_than_the_limit(tmp_path):
    path = tmp_path / "points.csv"
    with open(path, "wb") as stream:
        stream.truncate((2 << 20) + 1)                           # sparse: 2 MiB and a byte
    with pytest.raises(RigError) as exc:
        read_input(path, RigError, "control points", limit=2 << 20)
    assert str(exc.value) == f"{path}: cannot read control points: larger than 2 MiB"
    assert files.MAX_INPUT_BYTES == 64 << 20


def test_read_input_refuses_what_is_not_a_regular_file(tmp_path):
    with pytest.raises(RigError) as exc:
        read_input(tmp_path, RigError, "rig file")
    assert str(exc.value) == f"{tmp_path}: cannot read rig file: not a regular file"
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)                                              # would block a reader with no writer
    with pytest.raises(RigError, match=r"fifo: cannot read rig file: not a regular file"):
        read_input(fifo, RigError, "rig file")


def test_read_input_names_a_missing_file_with_the_callers_error(tmp_path):
    missing = tmp_path / "missing.json"
    with pytest.raises(OutputError) as exc:                     # whichever error the caller asks for
        read_input(missing, OutputError, "the markers")
    assert str(exc.value) == f"{missing}: cannot read the markers: No such file or directory"
    assert exc.value.__cause__ is None and exc.value.__suppress_context__      # no OSError chained
