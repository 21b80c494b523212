"""The archive of a batch: finding recordings, telling their kind, naming their output folders."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from mocaptools.archive import discover, find_recordings, session_kind
from mocaptools.sessions import BatchOptions

BAG_METADATA = "rosbag2_bagfile_information:\n  storage_identifier: mcap\n"


def touch(path: Path, text: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_recordings_are_mcap_files_and_rosbag2_folders_in_sorted_order(tmp_path):
    root = tmp_path / "archive"
    touch(root / "b/walk.mcap")
    touch(root / "a/cal.mcap")
    touch(root / "a/notes.txt")
    touch(root / "a/.hidden.mcap")
    touch(root / ".cache/x.mcap")
    touch(root / "bag/bag_0.mcap")
    touch(root / "bag/metadata.yaml", BAG_METADATA)
    touch(root / "bag/inner/deeper.mcap")                  # inside a rosbag2 folder: not searched
    touch(root / "out/done.mcap")
    touch(root / "lone/metadata.yaml", BAG_METADATA)       # no .mcap beside it: no recording
    assert find_recordings(root, exclude=[root / "out"]) == [root / "a/cal.mcap", root / "b/walk.mcap", root / "bag"]
    assert root / "out/done.mcap" in find_recordings(root)


def test_the_archive_itself_is_never_a_rosbag2_folder(tmp_path):
    touch(tmp_path / "metadata.yaml", BAG_METADATA)
    touch(tmp_path / "x.mcap")
    assert find_recordings(tmp_path) == [tmp_path / "x.mcap"]


def recording(kind=None, attachments=(), commands=None):
    """A stand-in recording: its session metadata, attachment names and commanded joint angles."""
    metadata = {"session": {"kind": kind}} if kind else {}
    series = {name: SimpleNamespace(position=np.asarray(p, dtype=float)) for name, p in (commands or {}).items()}
    return SimpleNamespace(metadata=metadata, attachments={name: b"" for name in attachments},
                           joint_commands=lambda: series)


def test_the_kind_comes_from_metadata_then_attachments_then_the_stage_sweep():
    assert session_kind(recording("capture", ["control_points.csv"])) == ("capture", "session metadata")
    assert session_kind(recording("other", ["control_points.csv"])) == ("calibration",
                                                                        "control_points.csv attachment")
    poses = np.repeat(np.radians([-40.0, -10.0, 20.0, 45.0]), 5)          # held at poses over 85 deg
    assert session_kind(recording(commands={"pan": poses, "tilt": poses})) == ("calibration", "stage sweep")
    narrow = np.repeat(np.radians([0.0, 10.0, 20.0]), 5)                    # held, but over 20 deg only
    assert session_kind(recording(commands={"pan": narrow}))[0] == "capture"
    moving = np.linspace(-math.pi / 2, math.pi / 2, 50)                     # wide, but never held
    assert session_kind(recording(commands={"pan": moving})) == ("capture", "content (no sweep, no control points)")
    assert session_kind(recording(commands={"pan": [0.0, 1.5]}))[0] == "capture"     # too short to tell


def test_unreadable_recordings_fail_with_their_error_and_get_distinct_folders(tmp_path):
    root = tmp_path / "archive"
    touch(root / "x.mcap", "not a recording")
    touch(root / "x/x_0.mcap", "nor this")                   # a rosbag2 folder ``x`` beside ``x.mcap``
    touch(root / "x/metadata.yaml", BAG_METADATA)
    out = tmp_path / "out"
    sessions = discover(root, out, options=BatchOptions(min_views=2), force=True)
    assert [s.path for s in sessions] == ["x", "x.mcap"]
    assert [s.out_dir for s in sessions] == [str(out / "x"), str(out / "x.mcap")]
    assert all(s.kind == "unknown" and s.error and s.options.min_views == 2 and s.force for s in sessions)
    assert [s.folder for s in sessions] == ["", ""]


def test_a_capture_without_calibration_asks_for_the_rig_by_the_callers_name(tmp_path):
    from recording_sessions import write_rig_session

    root = tmp_path / "archive"
    (root / "orphan").mkdir(parents=True)
    write_rig_session(root / "orphan" / "walk.mcap", np.random.default_rng(1), seconds=0.05)
    [session] = discover(root, tmp_path / "out")
    assert session.kind == "capture"
    assert session.error.startswith("no calibration session in folder 'orphan' started before this capture (at ")
    assert session.error.endswith("); give the rig with `rig`")                     # the library's parameter
    [session] = discover(root, tmp_path / "out", input_names={"rig": "--rig"})
    assert session.error.endswith("); give the rig with --rig")                     # the command line's flag
    [session] = discover(root, tmp_path / "out", rig=tmp_path / "rig.json")
    assert session.error == "" and session.rig == str(tmp_path / "rig.json")
