"""Damaged and hostile inputs through the command line (issue 7).

Every bad input of every command: exit status 1, one line ``error: ...`` naming the
file and what is wrong, no traceback, no output (not even a temporary file), and
the inputs unchanged. A truncated recording is read up to its last complete
message with a warning saying how much was lost. Decompression bombs run under an
address-space limit. The small valid inputs come from ``tests/fuzzing.py``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mocaptools.cli import main

import fuzzing as fuzz


SIDE, T0_NS, PERIOD_NS = fuzz.SIDE, fuzz.T0_NS, fuzz.PERIOD_NS


# ----------------------------------------------------------------------------- inputs


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    """A small calibration session that calibrates (2 cameras, 6 s at 10 fps)."""
    from mocaptools.simulation import simulate_calibration

    return simulate_calibration(tmp_path_factory.mktemp("calibration"), seed=3, fps=10.0, seconds=6.0, n_cameras=2)


def edited_session(path: Path, change) -> Path:
    """The tiny session with ``change(kind, i, k, fields)`` applied to its messages."""
    return fuzz.write_tiny_session(path, edit=change)


def image_change(step: int, camera: int, change):
    def edit(kind, i, k, fields):
        if kind == "image" and (i, k) == (step, camera):
            change(fields)
        return fields

    return edit


def state_change(index: int, change):
    def edit(kind, i, k, fields):
        if kind == "state" and i == index:
            change(fields)
        return fields

    return edit


def chunks_of(data: bytes) -> list[tuple[int, int]]:
    return [(s, e) for op, s, e in fuzz.top_records(data) if op == fuzz.OP_CHUNK]


def rebuilt_chunk(data: bytes, which: int, **kwargs) -> bytes:
    """``data`` with chunk ``which`` written again (records changed by ``change``, other fields given)."""
    s, e = chunks_of(data)[which]
    layout = fuzz.chunk_layout(data, s, e)
    records = bytearray(fuzz.decompress(layout.compression, data[layout.records_at: layout.records_end]))
    change = kwargs.pop("change", None)
    if change is not None:
        change(records)
    if "compression" in kwargs:
        layout = fuzz.replace_compression(layout, kwargs.pop("compression"))
    return data[:s] + fuzz.chunk_record(layout, data, bytes(records), **kwargs) + data[e:]


def set_u64(data: bytes, offset: int, value: int) -> bytes:
    out = bytearray(data)
    struct.pack_into("<Q", out, offset, value)
    return bytes(out)


def middle_chunk(data: bytes) -> tuple[int, int]:
    found = chunks_of(data)
    return found[len(found) // 2]


def flip_pixel(records: bytearray) -> None:
    records[len(records) // 2] ^= 0x40        # inside an image's pixels


def _bad_crc(data):
    old_crc = struct.unpack_from("<I", data, fuzz.chunk_layout(data, *middle_chunk(data)).crc_at)[0]
    return rebuilt_chunk(data, len(chunks_of(data)) // 2, change=flip_pixel, crc=old_crc)


def _length(value):
    def damage(data):
        s, _ = middle_chunk(data)
        return set_u64(data, s + 1, value)

    return damage


def _usize(value):
    def damage(data):
        s, e = middle_chunk(data)
        return set_u64(data, fuzz.chunk_layout(data, s, e).usize_at, value)

    return damage


def _bomb(compression, usize=None):
    def damage(data):
        which = len(chunks_of(data)) // 2
        s, e = chunks_of(data)[which]
        layout = fuzz.chunk_layout(data, s, e)
        records = fuzz.decompress(layout.compression, data[layout.records_at: layout.records_end])
        return data[:s] + fuzz.chunk_record(fuzz.replace_compression(layout, compression), data, records,
                                            payload=fuzz.bomb(compression),
                                            usize=len(records) if usize is None else usize) + data[e:]

    return damage


def _zeroed(data):
    s, e = middle_chunk(data)
    return data[:s] + bytes(e - s) + data[e:]


def _compression(data):
    s, e = middle_chunk(data)
    layout = fuzz.chunk_layout(data, s, e)
    out = bytearray(data)
    out[layout.clen_at + 4: layout.clen_at + 8] = b"gzip"    # "zstd" -> "gzip", same length
    return bytes(out)


# name -> (how the file is made, what the error says, commands that read what is damaged)
ALL = ("info", "calibrate", "reconstruct", "coverage", "motors", "figures")
FRAMES = ("info", "calibrate", "reconstruct", "coverage", "figures")          # motors reads no image
STEPS = ("calibrate", "reconstruct", "coverage", "figures")                   # frames with their angles

RECORDING_CASES = {
    "not MCAP": (b"PK\x03\x04 a zip file, not a recording" + bytes(100),
                 r"expected an MCAP recording starting with", ALL),
    "empty file": (b"", r"expected an MCAP recording, got an empty file", ALL),
    "bad CRC mid-file": (_bad_crc, r"chunk at byte \d+ is corrupt: CRC mismatch", ALL),
    "record longer than the file": (_length(10**12),
                                    r"record at byte \d+ is corrupt: a record of 1000000000000 bytes runs past", ALL),
    "record length 2**64-1": (_length(2**64 - 1), r"record at byte \d+ is corrupt: a record of \d+ bytes runs past",
                              ALL),
    "zeroed chunk": (_zeroed, r"record at byte \d+ is corrupt: invalid record opcode 0", ALL),
    "unknown compression": (_compression, r"chunk at byte \d+: expected compression 'zstd', 'lz4' or none, got 'gzip'",
                            ALL),
    "chunk declares 2**62 bytes": (_usize(2**62), r"declares 4611686018427387904 bytes uncompressed, more than the 1 GiB",
                                   ALL),
    "chunk size not the frame's": (_usize(12345), r"its zstd frame declares \d+ bytes uncompressed, the chunk 12345", ALL),
    "zstd bomb": (_bomb("zstd"), r"chunk at byte \d+ is corrupt: its zstd data expands beyond the \d+ bytes", ALL),
    "zstd bomb declaring 2**62": (_bomb("zstd", 2**62), r"more than the 1 GiB a chunk may hold", ALL),
    "lz4 bomb": (_bomb("lz4"), r"chunk at byte \d+ is corrupt: its lz4 data expands beyond the \d+ bytes", ALL),
    "image data length": (image_change(3, 1, lambda f: f.update(data=f["image"].tobytes()[:-7])),
                          rf"topic '/cam2/image_raw': expected {SIDE * SIDE} bytes of image data \(step {SIDE} x height "
                          rf"{SIDE}\), got {SIDE * SIDE - 7}", FRAMES),
    "image encoding": (image_change(3, 1, lambda f: f.update(encoding="rgb8")),
                       r"topic '/cam2/image_raw': expected image encoding 'mono8' or '8UC1', got 'rgb8'", FRAMES),
    "step < width": (image_change(2, 0, lambda f: f.update(step=SIDE - 1)),
                     rf"topic '/cam1/image_raw': expected step >= width \({SIDE}\), got step {SIDE - 1}", FRAMES),
    "NaN angle": (state_change(30, lambda f: f["position"].__setitem__(3, math.nan)),
                  r"topic '/stage/joint_states': joint 'cam2_tilt': expected a finite position, got nan", ALL),
    "infinite angle": (state_change(31, lambda f: f["position"].__setitem__(0, -math.inf)),
                       r"joint 'cam1_pan': expected a finite position, got -inf", ALL),
    "image stamps backwards": (image_change(4, 2, lambda f: f.update(stamp_ns=T0_NS + PERIOD_NS)),
                               rf"topic '/cam3/image_raw': stamps go backwards: {T0_NS + 3 * PERIOD_NS + 40_000} ns, "
                               rf"then {T0_NS + PERIOD_NS} ns", FRAMES),
    "joint stamps backwards": (state_change(40, lambda f: f.update(stamp_ns=T0_NS)),
                               r"topic '/stage/joint_states': joint 'cam1_pan': stamps go backwards", ALL),
    "camera without joint states": (
        lambda kind, i, k, f: (f if kind != "state" else
                               dict(f, names=f["names"][:4], position=f["position"][:4])),
        r"camera 'cam3': joint 'cam3_pan' (never appears|has no measured state)", STEPS),
}


def make_recording(folder: Path, case: str, corpus) -> Path:
    how = RECORDING_CASES[case][0]
    path = folder / "bad.mcap"
    if isinstance(how, bytes):
        path.write_bytes(how)
    elif how.__code__.co_argcount == 1:
        path.write_bytes(how(corpus.data["zstd.mcap"]))
    else:
        edited_session(path, how)
    return path


def command(name: str, recording: Path, rig: Path, out: Path) -> list[str]:
    return {
        "info": ["info", recording],
        "calibrate": ["calibrate", recording, "-o", out / "rig.json", "--workers", "1"],
        "reconstruct": ["reconstruct", recording, "--rig", rig, "-o", out / "markers.csv", "--workers", "1"],
        "coverage": ["coverage", recording, "--rig", rig, "-o", out / "coverage.json", "--workers", "1"],
        "motors": ["motors", recording, "-o", out / "motors.png"],
        "figures": ["figures", "--capture", recording, "--rig", rig, "-o", out / "figures", "--workers", "1"],
    }[name]


def digests(paths) -> dict[str, str]:
    return {str(p): hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths if Path(p).is_file()}


def run(args, inputs=()) -> tuple[int, str, str]:
    """Run ``mocap ARGS`` in-process; check the inputs are left unchanged."""
    before = digests(inputs)
    result = CliRunner().invoke(main, [str(a) for a in args])
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception          # a bug: let pytest show its traceback
    assert digests(inputs) == before, "a command modified its input"
    return result.exit_code, result.stdout, result.stderr


def assert_error(code: int, stdout: str, stderr: str, names: str, match: str) -> str:
    """Exit 1, stderr exactly one line ``error: ...`` naming ``names`` and matching ``match``."""
    assert code == 1, (code, stdout, stderr)
    assert "Traceback" not in stdout + stderr
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert names in lines[0], f"the error does not name {names}: {lines[0]}"
    assert re.search(match, lines[0]), f"{match!r} not in {lines[0]!r}"
    return lines[0]


def assert_nothing_written(out: Path) -> None:
    left = sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
    assert left == [], f"a failed command left output behind: {left}"


# ----------------------------------------------------------------------------- bad recordings


@pytest.mark.parametrize("case", list(RECORDING_CASES))
def test_bad_recording_is_one_line_error_for_every_command(case, corpus, tmp_path):
    _, match, failing = RECORDING_CASES[case]
    path = make_recording(tmp_path, case, corpus)
    with fuzz.memory_limit(512 << 20):       # a bomb would raise MemoryError, not an error line
        for name in ALL:
            out = tmp_path / f"out-{name}"
            out.mkdir()
            code, stdout, stderr = run(command(name, path, corpus.rig, out), [path, corpus.rig])
            if name in failing:
                assert_error(code, stdout, stderr, "bad.mcap", match)
                assert_nothing_written(out)
            else:
                assert code == 0, (name, stdout, stderr)        # the damage is in what it does not read


def test_the_undamaged_inputs_read_whole(corpus, tmp_path):
    """The base of every damage above reads whole, without a warning: what fails is the damage."""
    for name in ("zstd.mcap", "lz4.mcap", "none.mcap", "no-chunks.mcap", "no-index.mcap"):
        code, stdout, stderr = run(["info", corpus.recordings[name.removesuffix(".mcap")]])
        assert code == 0 and "damaged" not in stdout and stderr == "", (name, stdout, stderr)


def test_duplicated_frame_stamps_are_skipped_with_a_warning(tmp_path, corpus, caplog):
    """A frame repeating the previous stamp of its camera is a duplicate (documented in
    mocaptools.recording): skipped, counted in one warning, never a time step twice."""
    path = edited_session(tmp_path / "dup.mcap",
                          image_change(4, 0, lambda f: f.update(stamp_ns=T0_NS + 3 * PERIOD_NS)))
    out = tmp_path / "out"
    out.mkdir()
    with caplog.at_level(logging.WARNING):
        code, stdout, stderr = run(command("reconstruct", path, corpus.rig, out), [path])
    assert code == 0, stderr
    assert "points in 8 time steps (23 frames" in stdout          # step 4 without cam1
    warnings = [r.getMessage() for r in caplog.records if "duplicates" in r.getMessage()]
    assert len(warnings) == 1 and "dup.mcap: skipped 1 frames repeating the stamp" in warnings[0]
    assert "1 on '/cam1/image_raw'" in warnings[0]
    code, stdout, _ = run(["info", path])
    assert code == 0 and "cam1     /cam1/image_raw              7 frames" in stdout


def test_bad_crc_in_the_last_chunk_of_a_truncated_file_is_truncation(corpus, tmp_path, caplog):
    data = corpus.data["zstd.mcap"]
    last = len(chunks_of(data)) - 1
    s, e = chunks_of(data)[last]
    old_crc = struct.unpack_from("<I", data, fuzz.chunk_layout(data, s, e).crc_at)[0]
    damaged = rebuilt_chunk(data, last, change=flip_pixel, crc=old_crc)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(damaged[: chunks_of(damaged)[last][1]])              # no footer: truncated there
    with caplog.at_level(logging.WARNING):
        code, stdout, stderr = run(["info", cut], [cut])
    assert code == 0, stderr
    assert f"damaged: truncated after byte {s}" in stdout
    assert any("the last chunk is corrupt: CRC mismatch" in r.getMessage() for r in caplog.records)
    # the same chunk in the whole file is an error
    whole = tmp_path / "whole.mcap"
    whole.write_bytes(damaged)
    assert_error(*run(["info", whole]), "whole.mcap", rf"chunk at byte {s} is corrupt: CRC mismatch")


def test_memory_stays_small_on_bombs(corpus, tmp_path):
    """A 16 kB file of a 256 MiB zstd bomb (and its lz4 cousin) is refused without the memory."""
    import resource

    for compression in ("zstd", "lz4"):
        path = tmp_path / f"{compression}.mcap"
        path.write_bytes(_bomb(compression)(corpus.data["zstd.mcap"]))
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        with fuzz.memory_limit(128 << 20):
            assert_error(*run(["info", path]), path.name, "expands beyond")
        assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000     # kB


def test_a_bomb_in_the_cut_last_chunk_is_not_salvaged_into_memory(corpus, tmp_path, caplog):
    """Salvaging a cut chunk decompresses at most what it declares, in small pieces."""
    data = corpus.data["zstd.mcap"]
    s, e = chunks_of(data)[-1]
    layout = fuzz.chunk_layout(data, s, e)
    records = fuzz.decompress("zstd", data[layout.records_at: layout.records_end])
    for usize in (2**40, 1 << 20):
        bombed = fuzz.chunk_record(layout, data, records, payload=fuzz.bomb("zstd"), usize=usize)
        cut = tmp_path / f"cut-{usize}.mcap"
        cut.write_bytes(data[:s] + bombed[:-100])        # the last chunk a bomb, the file cut inside it
        with fuzz.memory_limit(128 << 20), caplog.at_level(logging.WARNING):
            code, stdout, stderr = run(["info", cut], [cut])
        assert code == 0 and f"damaged: truncated after byte {s}" in stdout, stderr


def test_a_summary_index_that_lies_about_lengths(corpus, tmp_path):
    """An attachment index claiming 2**62 bytes (summary CRC zeroed) is not read: the data
    section is scanned instead."""
    data = bytearray(corpus.data["zstd.mcap"])
    footer = len(data) - 8 - 29
    start = struct.unpack_from("<Q", data, footer + 9)[0]
    struct.pack_into("<I", data, footer + 25, 0)
    pos = start
    while pos < footer:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x0A:
            struct.pack_into("<Q", data, pos + 9 + 8, 2**62)
        pos += 9 + length
    path = tmp_path / "index.mcap"
    path.write_bytes(bytes(data))
    with fuzz.memory_limit(128 << 20):
        code, stdout, stderr = run(["info", path], [path])
    assert code == 0 and "attachments: rig.json" in stdout, stderr


def _limited(seconds: int, address_space: int):
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (address_space, address_space))
        resource.setrlimit(resource.RLIMIT_CPU, (seconds, seconds))

    return limit


def test_a_summary_spanning_centuries_does_not_cut_the_session_in_countless_pieces(corpus, tmp_path):
    """Statistics claiming the last message was logged in 2116 (CRC made to match) would have
    reconstruct cut the session in a billion pieces: the span is not trusted beyond a week."""
    from mocaptools.recording import Recording

    data = bytearray(corpus.data["zstd.mcap"])
    end = [f for f in fuzz.summary_fields(bytes(data)) if f.label == "statistics message_end_time"][0]
    struct.pack_into("<Q", data, end.offset, 2**62)
    fuzz.fix_summary_crc(data)
    path = tmp_path / "span.mcap"
    path.write_bytes(bytes(data))
    assert Recording(path).time_span_ns() is None
    assert Recording(corpus.recordings["zstd"]).time_span_ns() is not None
    mocap = shutil.which("mocap", path=str(Path(sys.executable).parent)) or shutil.which("mocap")
    result = subprocess.run([mocap, "reconstruct", str(path), "--rig", str(corpus.rig), "-o", str(tmp_path / "m.csv"),
                             "--workers", "2"], capture_output=True, text=True, timeout=600,
                            preexec_fn=_limited(300, 4 << 30))      # hang guards: it takes seconds
    assert result.returncode == 0 and "24 points in 8 time steps" in result.stdout, result.stderr


def test_big_attachments_are_not_loaded(corpus, tmp_path, monkeypatch, caplog):
    from mocaptools import recording

    monkeypatch.setattr(recording, "_MAX_ATTACHMENT_BYTES", 1000)     # rig.json is 1.3 kB
    for layout in ("zstd", "no-index"):
        with caplog.at_level(logging.WARNING):
            attachments = recording.Recording(corpus.recordings[layout]).attachments
        assert list(attachments) == ["control_points.csv"]
        assert any("attachment 'rig.json' at byte" in r.getMessage() and "is not loaded" in r.getMessage()
                   for r in caplog.records)


def test_frames_waiting_for_joint_states_are_bounded(tmp_path, monkeypatch):
    """Frames whose joint states never come are not held without bound."""
    from mocaptools import recording
    from mocaptools.rig import Rig

    path = edited_session(tmp_path / "late.mcap",
                          lambda kind, i, k, f: None if kind == "state" and f["stamp_ns"] > T0_NS else f)
    rig = Rig.from_dict(fuzz.tiny_rig_dict())
    monkeypatch.setattr(recording, "_MAX_FRAMES_HELD", 10)
    with pytest.raises(recording.RecordingError, match=r"late\.mcap: more than 10 frames wait at once"):
        list(recording.Recording(path).steps(list(rig)))


# ----------------------------------------------------------------------------- bad rig files

def _rig_with(change):
    data = fuzz.tiny_rig_dict()
    change(data)
    return json.dumps(data)


RIG_CASES = {
    "not JSON": ("{'format': 'mocaptools-rig', cameras: [", r"not valid JSON"),
    "not JSON at all": (b"\x89PNG\r\n\x1a\n" + bytes(50), r"not valid JSON"),
    "nested too deeply": ("[" * 100_000 + "]" * 100_000, r"nested too deeply"),
    "no cameras key": (_rig_with(lambda d: d.pop("cameras")), r"key 'cameras': expected a non-empty list"),
    "missing intrinsics": (_rig_with(lambda d: d["cameras"][1].pop("intrinsics")),
                           r"camera 'cam2': key 'intrinsics': expected an object"),
    "missing width": (_rig_with(lambda d: d["cameras"][0].pop("width")),
                      r"camera 'cam1': key 'width': expected a positive integer, got null"),
    "missing tilt axis point": (_rig_with(lambda d: d["cameras"][2]["tilt_axis"].pop("point")),
                                r"camera 'cam3': key 'tilt_axis.point': expected a list of 3 numbers"),
    "zero axis direction": (_rig_with(lambda d: d["cameras"][0]["pan_axis"].update(direction=[0, 0, 0])),
                            r"camera 'cam1': key 'pan_axis.direction': expected a non-zero direction"),
    "NaN axis direction": (_rig_with(lambda d: d["cameras"][1]["tilt_axis"].update(direction=[math.nan, 0, 1])),
                           r"camera 'cam2': key 'tilt_axis.direction': expected finite numbers, got \[NaN"),
    "infinite axis direction": (_rig_with(lambda d: d["cameras"][1]["pan_axis"].update(direction=[0, 0, math.inf])),
                                r"key 'pan_axis.direction': expected finite numbers, got \[0, 0, Infinity\]"),
    "huge axis direction": (_rig_with(lambda d: d["cameras"][1]["pan_axis"].update(direction=[1e300, 1e300, 0])),
                            r"key 'pan_axis.direction': expected a non-zero direction of reasonable length"),
    "integer too large for a float": (_rig_with(lambda d: d["cameras"][0].update(t_world_cam_home=[10**400, 0, 2])),
                                      r"key 't_world_cam_home': expected finite numbers"),
    "names a camera the recording lacks": (_rig_with(lambda d: d["cameras"][2].update(id="cam9",
                                                                                     image_topic="/cam9/image_raw")),
                                           r"the cameras of rig .*rig\.json do not match the recording's: rig "
                                           r"camera\(s\) cam9 have no image topic in it \(it has cam1, cam2, cam3\)"),
}


@pytest.mark.parametrize("case", list(RIG_CASES))
@pytest.mark.parametrize("name", ["calibrate", "reconstruct", "coverage", "figures"])
def test_bad_rig_is_one_line_error(case, name, corpus, tmp_path):
    text, match = RIG_CASES[case]
    rig = tmp_path / "rig.json"
    rig.write_bytes(text if isinstance(text, bytes) else text.encode())
    recording = corpus.recordings["zstd"]
    out = tmp_path / "out"
    out.mkdir()
    args = command(name, recording, rig, out)
    if name == "calibrate":
        args += ["--rig", rig]
    code, stdout, stderr = run(args, [rig, recording])
    assert_error(code, stdout, stderr, "rig.json", match)
    assert_nothing_written(out)


def test_inputs_that_are_not_regular_files(corpus, calibration, tmp_path):
    """A FIFO would block the read forever and /dev/zero never end: both are refused at once."""
    fifo = tmp_path / "rig.json"
    os.mkfifo(fifo)
    out = tmp_path / "out"
    out.mkdir()
    recording = corpus.recordings["zstd"]
    for rig in (fifo, Path("/dev/zero"), tmp_path):
        code, stdout, stderr = run(command("reconstruct", recording, rig, out))
        assert_error(code, stdout, stderr, str(rig), r"cannot read rig file: not a regular file")
    code, stdout, stderr = run(["coverage", recording, "--rig", corpus.rig, "--markers", fifo, "-o",
                                out / "c.json"])
    assert_error(code, stdout, stderr, "rig.json", r"cannot read the markers: not a regular file")
    code, stdout, stderr = run(["calibrate", calibration.recording, "--points", "/dev/zero", "-o", out / "r.json"])
    assert_error(code, stdout, stderr, "/dev/zero", r"cannot read control points: not a regular file")
    assert_nothing_written(out)


def test_a_huge_rig_file_is_refused_without_reading_it_all(corpus, tmp_path):
    rig = tmp_path / "rig.json"
    with open(rig, "wb") as stream:
        stream.truncate(65 << 20)            # sparse: 65 MiB of zeros
    assert_error(*run(command("reconstruct", corpus.recordings["zstd"], rig, tmp_path)), "rig.json",
                 r"cannot read rig file: larger than 64 MiB")


def test_recording_that_is_not_a_regular_file(corpus, tmp_path):
    fifo = tmp_path / "live.mcap"
    os.mkfifo(fifo)
    assert_error(*run(["info", fifo]), "live.mcap", r"not a regular file")


# ----------------------------------------------------------------------------- bad control points and markers

POINTS_CASES = {
    "no header": ("p1,0,0,0\np2,1,1,1\n", r"expected a header with id,x,y,z, got 'p1,0,0,0'"),
    "missing column": ("id,x,y\np1,0,0\n", r"expected a header with id,x,y,z, got 'id,x,y'"),
    "not a number": ("id,x,y,z\np1,0,0,0\np2,1,one,1\n", r"line 3: expected numbers for x, y, z of 'p2'"),
    "short row": ("id,x,y,z\np1,0,0,0\np2,1\n", r"line 3: expected numbers for x, y, z of 'p2'"),
    "NaN": ("id,x,y,z\np1,0,0,0\np2,nan,0,0\n", r"line 3: coordinates of 'p2' are not finite"),
    "infinite": ("id,x,y,z\np1,1e999,0,0\n", r"line 2: coordinates of 'p1' are not finite"),
    "empty id": ("id,x,y,z\np1,0,0,0\n,1,1,1\n", r"line 3: empty id"),
    "duplicate id": ("id,x,y,z\np1,0,0,0\n\np1,1,1,1\n", r"line 4: id 'p1' appears twice"),
    "no rows": ("id,x,y,z\n", r"no control points"),
    "not text": (b"\xff\xfe\x00\x01binary", r"expected UTF-8 CSV text"),
    "field too large": ("id,x,y,z\n\"" + "1" * 200_000 + "\",0,0,0\n", r"not a CSV file: field larger than"),
    "line break in the header": ('id,x,y,"z\nz"\np1,0,0,0\n', r"expected a header with id,x,y,z, got 'id,x,y,z\\nz'"),
    "carriage return in a field": ("id,x,y,z\np1,0,0\r,0\n", r"not a CSV file: new-line character seen"),
}


@pytest.mark.parametrize("case", list(POINTS_CASES))
def test_bad_control_points_are_one_line_error(case, calibration, tmp_path):
    text, match = POINTS_CASES[case]
    points = tmp_path / "points.csv"
    points.write_bytes(text if isinstance(text, bytes) else text.encode())
    out = tmp_path / "out"
    out.mkdir()
    code, stdout, stderr = run(["calibrate", calibration.recording, "--points", points, "-o", out / "rig.json",
                                "--workers", "1"], [points, calibration.recording])
    assert_error(code, stdout, stderr, "points.csv", match)
    assert_nothing_written(out)


def test_many_control_points_parse_quickly(tmp_path):
    """The duplicate check is a set, not a scan of the list: 200 000 points parse in about a
    second, where a scan would make 2e10 comparisons (hours). The limit is a hang guard, a
    hundred times what it takes, not a speed requirement."""
    import time

    from mocaptools.controlpoints import parse_control_points

    text = "id,x,y,z\n" + "".join(f"p{i},{i},0,0\n" for i in range(200_000))
    started = time.perf_counter()
    assert len(parse_control_points(text)) == 200_000
    assert time.perf_counter() - started < 100


MARKERS_CASES = {
    "not CSV": (b"\x00\x01\x02\xff", r"cannot read the markers|expected the markers file"),
    "missing column": ("time_ns,x,y\n1,0,0\n", r"to have columns \['time_ns', 'x', 'y', 'z'\], missing \['z'\]"),
    "not a number": ("time_ns,x,y,z\n1,0,0,0\n2,0,abc,0\n", r"line 3: column 'y': expected a finite number, got 'abc'"),
    "NaN": ("time_ns,x,y,z\n1,0,0,0\n2,nan,0,0\n", r"line 3: column 'x': expected a finite number"),
    "empty": ("", r"cannot read the markers: No columns to parse"),
    "n_views not a number": ("time_ns,x,y,z,n_views\n1,0,0,0,3\n2,1,1,0,x\n", r"line 3: column 'n_views'"),
    "n_views infinite": ("time_ns,x,y,z,n_views\n1,0,0,0,3\n2,1,1,0,inf\n", r"line 3: column 'n_views'"),
    "filled not a flag": ("time_ns,x,y,z,filled\n1,0,0,0,False\n2,1,1,0,maybe\n", r"line 3: column 'filled'"),
    "integer beyond float": ("time_ns,x,y,z\n1,0,0,0\n2," + "9" * 400 + ",0,0\n", r"line 3: column 'x'"),
}


@pytest.mark.parametrize("case", list(MARKERS_CASES))
def test_bad_markers_are_one_line_error(case, corpus, tmp_path):
    text, match = MARKERS_CASES[case]
    markers = tmp_path / "markers.csv"
    markers.write_bytes(text if isinstance(text, bytes) else text.encode())
    out = tmp_path / "out"
    out.mkdir()
    code, stdout, stderr = run(["coverage", corpus.recordings["zstd"], "--rig", corpus.rig, "--markers", markers,
                                "-o", out / "coverage.json"], [markers])
    assert_error(code, stdout, stderr, "markers.csv", match)
    assert_nothing_written(out)


# ----------------------------------------------------------------------------- outputs


@pytest.mark.parametrize("name", ["calibrate", "reconstruct", "coverage", "motors", "calibrate --report",
                                  "coverage --figure"])
def test_output_in_a_missing_folder_is_an_error_before_any_work(name, corpus, calibration, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    missing = tmp_path / "no" / "such" / "folder"
    recording = calibration.recording if name.startswith("calibrate") else corpus.recordings["zstd"]
    args = command(name.split()[0], recording, corpus.rig, missing)
    if " --" in name:                          # the main output is fine, the second one is not
        args = command(name.split()[0], recording, corpus.rig, out)
        args += [name.split()[1], missing / "figure.png"]
    code, stdout, stderr = run(args, [recording])
    assert_error(code, stdout, stderr, str(missing), r"cannot write the output: the folder .* does not exist")
    assert_nothing_written(out)
    assert not (tmp_path / "no").exists()


def test_output_that_is_a_folder_or_a_bad_figure_type(corpus, tmp_path):
    recording = corpus.recordings["zstd"]
    code, _, stderr = run(["coverage", recording, "--rig", corpus.rig, "-o", tmp_path])
    assert code == 2 and "is a directory" in stderr                        # bad usage, caught by click
    out = tmp_path / "out"
    out.mkdir()
    assert_error(*run(["motors", recording, "-o", out / "motors.xyz"]), "motors.xyz",
                 r"cannot draw a figure as 'xyz'; expected one of .*png")
    assert_error(*run(["motors", recording, "-o", out / "motors.json"]), "motors.json",   # its statistics' name
                 r"cannot draw a figure as 'json'")
    figures_file = out / "figures"
    figures_file.write_text("a file")
    code, _, stderr = run(command("figures", recording, corpus.rig, out))
    assert code == 2 and "is a file" in stderr                              # bad usage, caught by click
    from mocaptools.errors import OutputError
    from mocaptools.figures import paper_figures

    with pytest.raises(OutputError, match=r"figures: cannot write the figures: it is a file, not a folder"):
        paper_figures(figures_file, capture=recording, rig_path=corpus.rig)
    assert sorted(p.name for p in out.iterdir()) == ["figures"] and figures_file.read_text() == "a file"


def test_every_command_writes_atomically_and_leaves_inputs_alone(corpus, calibration, tmp_path):
    """Each command on good input: outputs whole, no temporary file left, inputs unchanged."""
    out = tmp_path / "out"
    out.mkdir()
    inputs = [*corpus.recordings.values(), corpus.rig, corpus.points, corpus.markers, calibration.recording]
    runs = [command(name, corpus.recordings["zstd"], corpus.rig, out) for name in ALL if name != "calibrate"]
    runs.append(["calibrate", calibration.recording, "-o", out / "rig.json", "--report", out / "residuals.png",
                 "--workers", "1"])
    runs.append(["coverage", corpus.recordings["no-index"], "--rig", corpus.rig, "--markers", corpus.markers,
                 "-o", out / "coverage2.json", "--figure", out / "fig3.pdf"])
    for args in runs:
        code, stdout, stderr = run(args, inputs)
        assert code == 0, (args, stdout, stderr)
    names = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert not [n for n in names if n.endswith(".part") or n.startswith(".")], names
    assert {"markers.csv", "coverage.json", "motors.png", "motors.json", "motors.csv", "rig.json", "residuals.png",
            "coverage2.json", "fig3.pdf", "figures/fig3_coverage.png", "figures/fig4_motors.pdf"} <= set(names)


def test_a_command_failing_while_writing_leaves_nothing_and_keeps_the_old_output(corpus, tmp_path, monkeypatch):
    import matplotlib.figure

    out = tmp_path / "out"
    out.mkdir()
    old = out / "motors.png"
    old.write_bytes(b"the previous figure")

    def broken_savefig(self, fname, **kwargs):
        Path(fname).write_bytes(b"half a PN")
        raise OSError(28, "No space left on device")        # as a write() fails: no file name

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken_savefig)
    code, stdout, stderr = run(["motors", corpus.recordings["zstd"], "-o", old])
    line = assert_error(code, stdout, stderr, "motors.png", r"cannot write the output: No space left on device")
    assert ".part" not in line                              # the output is named, not its temporary file
    assert sorted(p.name for p in out.iterdir()) == ["motors.png"] and old.read_bytes() == b"the previous figure"


def test_a_failed_calibration_keeps_an_existing_rig(calibration, tmp_path):
    out = tmp_path / "rig.json"
    out.write_text("{}")
    bad_points = tmp_path / "points.csv"
    bad_points.write_text("id,x,y,z\np1,0,0,zero\n")
    code, stdout, stderr = run(["calibrate", calibration.recording, "--points", bad_points, "-o", out,
                                "--workers", "1"])
    assert_error(code, stdout, stderr, "points.csv", "expected numbers")
    assert out.read_text() == "{}" and sorted(p.name for p in tmp_path.iterdir()) == ["points.csv", "rig.json"]


# ----------------------------------------------------------------------------- truncation


def _offsets(data: bytes, n: int) -> list[int]:
    """``n`` cut points over the data section: spread out, plus record boundaries and their neighbours."""
    records = fuzz.top_records(data)
    summary = [s for op, s, _ in records if op == fuzz.OP_DATA_END][0]
    spread = np.linspace(8, summary, n).astype(int).tolist()
    edges = [x for op, s, e in records[1:6] for x in (s, s + 9, e - 1) if x < summary]
    return sorted(set(spread + edges + [summary - 1]))


def _check_truncated(code, stdout, stderr, caplog, path: Path) -> str:
    """Exit 0 with the loss reported, or 1 with one error line naming the file (too little left)."""
    assert "Traceback" not in stdout + stderr
    if code == 1:
        lines = stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and path.name in lines[0], stderr
        return "error"
    assert code == 0, (code, stdout, stderr)
    lost = [r.getMessage() for r in caplog.records if "truncated after byte" in r.getMessage()]
    assert lost and re.search(rf"{path.name}: truncated after byte \d+: \d+ bytes at the end could not be read",
                              lost[0]), lost
    return "ok"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["info", "reconstruct", "coverage", "motors", "figures"])
def test_truncated_recording_at_many_offsets(name, corpus, tmp_path, caplog):
    data = corpus.data["zstd.mcap"]
    offsets = _offsets(data, 12 if name in ("motors", "figures") else 30)      # those two draw a figure per cut
    outcomes = {}
    for n in offsets:
        cut = tmp_path / f"cut-{n}.mcap"        # a new name each time: each file warns once per process
        cut.write_bytes(data[:n])
        out = tmp_path / f"out-{n}"
        out.mkdir()
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            code, stdout, stderr = run(command(name, cut, corpus.rig, out), [cut])
        outcomes[n] = _check_truncated(code, stdout, stderr, caplog, cut)
        if outcomes[n] == "error":
            assert_nothing_written(out)
        if name == "info" and code == 0:
            assert "damaged: truncated after byte" in stdout
        if name == "reconstruct" and code == 0:
            assert "warning: truncated after byte" in stdout
    # a cut in the second half leaves enough to work with; the earliest leave nothing
    assert all(outcome == "ok" for n, outcome in outcomes.items() if n > len(data) // 2), outcomes
    if name == "info":
        assert set(outcomes.values()) == {"ok"}


def test_truncated_recording_gives_back_every_complete_message(corpus, tmp_path):
    """Cut anywhere, the steps read are exactly the first steps of the whole file."""
    from mocaptools.recording import Recording
    from mocaptools.rig import Rig

    rig = Rig.from_dict(fuzz.tiny_rig_dict())
    for layout in ("zstd", "none", "no-chunks"):
        data = corpus.data[f"{layout}.mcap"]
        whole = [(s.stamp_ns, {c: f.image.tobytes() for c, f in s.frames.items()})
                 for s in Recording(corpus.recordings[layout]).steps(list(rig))]
        for n in _offsets(data, 15):
            cut = tmp_path / f"{layout}-{n}.mcap"
            cut.write_bytes(data[:n])
            try:
                got = [(s.stamp_ns, {c: f.image.tobytes() for c, f in s.frames.items()})
                       for s in Recording(cut).steps(list(rig))]
            except Exception as exc:            # the cut may take a camera's frames or joints: named
                assert type(exc).__name__ == "RecordingError", exc
                assert re.search(r"never appears|has no image topic", str(exc)), exc
                continue
            # the last step read may lack the cameras whose frames were cut
            assert [s for s, _ in got[:-1]] == [s for s, _ in whole[: len(got) - 1]]
            for (_, frames), (_, full) in zip(got[:-1], whole):
                assert frames == full


@pytest.mark.parametrize("fraction", [0.97, 0.6, 0.3, 0.02])
def test_calibrate_a_truncated_session(fraction, calibration, tmp_path, caplog):
    data = calibration.recording.read_bytes()
    cut = tmp_path / f"cut-{fraction}.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    out = tmp_path / "out"
    out.mkdir()
    with caplog.at_level(logging.WARNING):
        code, stdout, stderr = run(["calibrate", cut, "-o", out / "rig.json", "--workers", "1"], [cut])
    outcome = _check_truncated(code, stdout, stderr, caplog, cut)
    assert any("calibrating from the complete part" in r.getMessage() for r in caplog.records)
    if fraction >= 0.97:
        assert outcome == "ok" and (out / "rig.json").is_file()
    elif fraction <= 0.02:
        assert outcome == "error"
    # in between (the first 60 % or 30 % of 12 poses: the rows go up over every other tilt first)
    # a camera may have too few control points in view
    if outcome == "error":
        assert re.search(r"cam\d: only \d+ control point observations .*\(need at least \d+\)", stderr), stderr
        assert_nothing_written(out)


def test_the_installed_command_warns_on_stderr(corpus, tmp_path):
    """Out of process: the loss is reported on stderr, the output still written."""
    data = corpus.data["zstd.mcap"]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    mocap = shutil.which("mocap", path=str(Path(sys.executable).parent)) or shutil.which("mocap")
    result = subprocess.run([mocap, "reconstruct", str(cut), "--rig", str(corpus.rig), "-o",
                             str(tmp_path / "m.csv"), "--workers", "1"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert re.search(r"WARNING: .*cut\.mcap: truncated after byte \d+: \d+ bytes at the end could not be read",
                     result.stderr)
    assert (tmp_path / "m.csv").is_file() and "Traceback" not in result.stderr
