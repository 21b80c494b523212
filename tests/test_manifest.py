"""Fingerprints and manifests: what a session's outputs depend on, and whether they are whole."""

from __future__ import annotations

import hashlib
import json
import os

from mocaptools import __version__
from mocaptools.manifest import (MANIFEST, MANIFEST_FORMAT, clear_outputs, complete_manifest, file_sha256,
                                 inputs_digest, motors_current, read_manifest, recording_fingerprint,
                                 remove_temporaries, sha256_hex, write_manifest)
from mocaptools.sessions import MOTORS_OUTPUTS, Session

MIB = 1 << 20


def test_a_recording_fingerprint_is_its_size_time_and_ends(tmp_path):
    path = tmp_path / "walk.mcap"
    data = bytearray(os.urandom(3 * MIB))
    path.write_bytes(data)
    os.utime(path, ns=(10**18, 10**18))
    first = recording_fingerprint(path)
    ends = hashlib.blake2b(bytes(data[:MIB]) + bytes(data[-MIB:]), digest_size=16).hexdigest()
    assert first == {"bytes": 3 * MIB, "mtime_ns": 10**18, "head_tail_blake2b": ends}
    data[MIB + 5] ^= 0xFF                                     # the middle: not hashed
    path.write_bytes(data)
    os.utime(path, ns=(10**18, 10**18))
    assert recording_fingerprint(path) == first
    data[5] ^= 0xFF                                           # the head: hashed
    path.write_bytes(data)
    os.utime(path, ns=(10**18, 10**18))
    assert recording_fingerprint(path)["head_tail_blake2b"] != ends
    small = tmp_path / "small.mcap"
    small.write_bytes(b"abc" * 1000)                          # all of it, once
    expected = hashlib.blake2b(b"abc" * 1000, digest_size=16).hexdigest()
    assert recording_fingerprint(small)["head_tail_blake2b"] == expected


def test_a_rosbag2_fingerprint_has_every_visible_file(tmp_path):
    bag = tmp_path / "bag"
    (bag / "sub").mkdir(parents=True)
    (bag / "bag_0.mcap").write_bytes(b"x")
    (bag / "metadata.yaml").write_text("y")
    (bag / ".lock").write_text("z")
    assert sorted(recording_fingerprint(bag)) == ["bag_0.mcap", "metadata.yaml"]


def test_digests_are_canonical():
    assert sha256_hex(b"abc") == hashlib.sha256(b"abc").hexdigest()
    assert inputs_digest({"b": 1, "a": [1, 2]}) == inputs_digest({"a": [1, 2], "b": 1}) \
        == sha256_hex(b'{"a":[1,2],"b":1}')


def session_with_outputs(out, names=("markers.csv", "coverage.json")):
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        (out / name).write_text(f"{name}\n")
    session = Session("day1/walk.mcap", "/archive/day1/walk.mcap", "capture", calibration="day1/cal.mcap")
    inputs = {"kind": "capture", "recording": {"bytes": 1}, "mocaptools": __version__}
    write_manifest(out, session, inputs, names, {"markers": 7})
    return inputs


def test_a_manifest_records_its_inputs_and_every_output(tmp_path):
    out = tmp_path / "walk"
    inputs = session_with_outputs(out)
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["format"] == MANIFEST_FORMAT and manifest["session"] == "day1/walk.mcap"
    assert manifest["calibration"] == "day1/cal.mcap" and manifest["results"] == {"markers": 7}
    assert manifest["fingerprint"] == inputs_digest(inputs) and manifest["inputs"] == inputs
    assert manifest["outputs"]["markers.csv"] == {"bytes": 12, "sha256": file_sha256(out / "markers.csv")}
    assert read_manifest(out) == manifest


def test_a_manifest_holds_only_with_its_fingerprint_and_its_outputs_whole(tmp_path):
    out = tmp_path / "walk"
    fingerprint = inputs_digest(session_with_outputs(out))
    assert complete_manifest(out, fingerprint, ["markers.csv"]) is not None
    assert complete_manifest(out, "other", ["markers.csv"]) is None
    assert complete_manifest(out, fingerprint, ["markers.csv", "markers.trc"]) is None      # not listed
    (out / "coverage.json").write_text("{}")                                              # another size
    assert complete_manifest(out, fingerprint, ["markers.csv"]) is None
    (out / "coverage.json").unlink()
    assert complete_manifest(out, fingerprint, ["markers.csv"]) is None
    (out / MANIFEST).write_text(json.dumps({"format": "something else"}))
    assert read_manifest(out) is None
    (out / MANIFEST).write_text("{not json")
    assert read_manifest(out) is None and read_manifest(tmp_path / "missing") is None


def test_motors_outputs_hold_for_the_same_recording_and_version(tmp_path):
    out = tmp_path / "walk"
    session_with_outputs(out, ("markers.csv",) + MOTORS_OUTPUTS)
    assert motors_current(out, {"bytes": 1})
    assert not motors_current(out, {"bytes": 2})
    (out / "motors.png").write_text("")
    assert not motors_current(out, {"bytes": 1})
    assert not motors_current(tmp_path / "missing", {"bytes": 1})


def test_clearing_removes_the_manifest_the_outputs_and_temporaries_only(tmp_path):
    out = tmp_path / "walk"
    session_with_outputs(out, ("markers.csv", "coverage.json", "motors.png"))
    (out / ".markers.csv.x1.part").write_text("")
    (out / "notes.txt").write_text("mine")
    clear_outputs(out, keep=("motors.png",))
    assert sorted(p.name for p in out.iterdir()) == ["motors.png", "notes.txt"]


def test_temporaries_are_removed_anywhere_under_the_output_folder(tmp_path):
    (tmp_path / "a/b").mkdir(parents=True)
    for name in ("a/.x.part", "a/b/.y.z.part", "a/keep.part", "a/.keep", "top.csv"):
        (tmp_path / name).write_text("")
    remove_temporaries(tmp_path)
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file()) \
        == ["a/.keep", "a/keep.part", "top.csv"]
