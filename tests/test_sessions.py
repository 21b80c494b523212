"""The records of a batch: the options in a fingerprint, the summary row and table."""

from __future__ import annotations

from pathlib import Path

from mocaptools.sessions import (CAPTURE_OUTPUTS, SUMMARY_COLUMNS, BatchOptions, BatchReport, Session,
                                 SessionResult)


def test_marker_file_options_change_the_fingerprint_only_when_they_change_outputs():
    plain = {"min_views": 3, "gate_px": 1.0, "fill_gaps": 0}      # a markers.csv-only capture, as ever
    assert BatchOptions().of("capture") == BatchOptions(up="y").of("capture") == plain
    assert BatchOptions(c3d=True).of("capture") == {**plain, "markers": ["markers.csv", "markers.c3d"], "up": "z"}
    assert BatchOptions(trc=True, up="y").of("capture")["markers"] == ["markers.csv", "markers.trc"]
    assert BatchOptions(c3d=True, trc=True, up="y").of("calibration") == BatchOptions().of("calibration")
    assert BatchOptions(trc=True).capture_outputs() == ("markers.csv", "markers.trc", "coverage.json", "motors.png",
                                                        "motors.json", "motors.csv")
    assert BatchOptions().capture_outputs() == CAPTURE_OUTPUTS


def test_a_session_is_paired_within_its_folder():
    assert Session("day1/walk.mcap", "/a/day1/walk.mcap", "capture").folder == "day1"
    assert Session("a/b/bag", "/a/a/b/bag", "capture").folder == "a/b"
    assert Session("walk.mcap", "/a/walk.mcap", "capture").folder == ""


def test_the_summary_row_and_table():
    ok = SessionResult("day1/walk.mcap", "capture", status="ok", duration_s=1.23456, markers=42,
                       coverage_ratio=0.876543, wall_s=3.14159, calibration="day1/cal.mcap")
    failed = SessionResult("day1/bad.mcap", "unknown", error="day1/bad.mcap: expected an MCAP recording")
    noted = SessionResult("day1/cal.mcap", "calibration", status="skipped", rms_px=0.0123456, note="truncated")
    assert tuple(ok.row()) == SUMMARY_COLUMNS
    assert ok.row() == {"path": "day1/walk.mcap", "kind": "capture", "status": "ok", "duration_s": "1.235",
                        "markers": "42", "rms_px": "", "coverage_ratio": "0.8765", "wall_s": "3.14", "error": "",
                        "calibration": "day1/cal.mcap", "note": ""}
    report = BatchReport([failed, noted, ok], Path("/out/summary.csv"), wall_s=12.34)
    assert report.failed == [failed]
    assert report.counts() == {"ok": 1, "skipped": 1, "failed": 1}
    assert report.table().splitlines() == [
        "path            kind         status   duration s  markers   rms px  coverage  wall s  calibration",
        "day1/bad.mcap   unknown      failed            -        -        -         -    0.00  -",
        "day1/cal.mcap   calibration  skipped           -        -  0.01235         -    0.00  -",
        "day1/walk.mcap  capture      ok            1.235       42        -    0.8765    3.14  day1/cal.mcap",
        "failed: day1/bad.mcap: day1/bad.mcap: expected an MCAP recording",
        "note: day1/cal.mcap: truncated",
        "3 sessions: 1 ok, 1 skipped, 1 failed in 12.3 s; wrote /out/summary.csv",
    ]
