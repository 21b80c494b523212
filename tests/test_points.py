"""Point tables and the one markers-file reader: values as the CSV holds them, chunks, rules, errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mocaptools.errors import MocapError
from mocaptools.markerfiles import open_points_writer
from mocaptools.points import MarkersFile, PointTable


def random_table(rng, n=5000, n_frames=400) -> PointTable:
    """Rows in the writers' order: by frame, then track."""
    frame, track = rng.integers(0, n_frames, n), rng.integers(0, 30, n)
    order = np.lexsort((track, frame))
    frame, track = frame[order], track[order]
    markers_world = rng.normal(0.0, 2.0, (n, 3))
    markers_world[:50] = rng.uniform(-1e-6, 1e-6, (50, 3))       # rounding to 0, from either side
    markers_world[50:60] = -4e-7
    filled = rng.random(n) < 0.05
    return PointTable(time_ns=5 * 10**17 + 10_000_000 * frame, markers_world=markers_world, frame=frame,
                      track=track, n_views=np.where(filled, 0, rng.integers(2, 7, n)),
                      residual_px=np.where(filled, np.nan, rng.uniform(0, 1, n)),
                      residual_mm=np.where(filled, np.nan, rng.uniform(0, 2, n)),
                      cameras=np.where(filled, 0, rng.integers(1, 64, n)), filled=filled,
                      static=rng.random(n) < 0.02)


def test_to_micrometres_is_what_the_csv_reads_back(rng, tmp_path):
    table = random_table(rng)
    path = tmp_path / "markers.csv"
    with open_points_writer(path, rate_hz=100.0) as writer:
        writer.write(table.to_frame())
    back = pd.read_csv(path)
    rounded = table.to_micrometres().markers_world
    expected = back[["x", "y", "z"]].to_numpy()
    np.testing.assert_array_equal(rounded, expected)
    np.testing.assert_array_equal(np.signbit(rounded), np.signbit(expected))     # no -0 where the CSV has 0
    assert np.abs(rounded - table.markers_world).max() <= 0.5e-6
    (read,) = list(MarkersFile(path))
    np.testing.assert_array_equal(read.markers_world, rounded)
    np.testing.assert_array_equal(read.time_ns, table.time_ns)
    np.testing.assert_array_equal(read.track, table.track)
    np.testing.assert_array_equal(read.n_views, table.n_views)
    np.testing.assert_array_equal(read.filled, table.filled)
    np.testing.assert_array_equal(read.static, table.static)
    assert read.frame is None and read.residual_px is None            # columns no reader here needs
    np.testing.assert_array_equal(read.to_micrometres().markers_world, read.markers_world)     # idempotent


def test_frame_round_trip_and_measured(rng):
    table = random_table(rng, n=300)
    back = PointTable.from_frame(table.to_frame())
    for name in ("time_ns", "markers_world", "frame", "track", "n_views", "residual_px", "residual_mm", "cameras",
                 "filled", "static"):
        np.testing.assert_array_equal(getattr(back, name), getattr(table, name), err_msg=name)
    assert list(table.to_frame().columns) == ["time_ns", "frame", "track", "x", "y", "z", "n_views", "residual_px",
                                              "filled", "static", "residual_mm", "cameras"]
    np.testing.assert_array_equal(table.measured(), ~table.filled & ~table.static)
    bare = PointTable(np.arange(3), np.zeros((3, 3)))
    assert list(bare.to_frame().columns) == ["time_ns", "x", "y", "z", "filled", "static"]
    assert not bare.filled.any() and not bare.static.any() and len(bare) == 3
    with pytest.raises(MocapError, match=r"`markers_world` to have shape \(3, 3\), got \(3, 2\)"):
        PointTable(np.arange(3), np.zeros((3, 2)))


def test_chunks_give_the_whole_file_and_labels_number_tracks(tmp_path):
    path = tmp_path / "m.csv"
    names = ["hip", "knee", "hip", "toe", "knee", "toe", "hip"]
    pd.DataFrame({"time_ns": [1, 1, 2, 2, 2, 3, 3], "marker": names, "x": np.arange(7) * 0.5,
                  "y": 0.0, "z": 1.0}).to_csv(path, index=False)
    markers = MarkersFile(path, chunk_rows=3)
    assert markers.track_source == "marker" and markers.columns == ["time_ns", "marker", "x", "y", "z"]
    tables = list(markers)
    assert [len(t) for t in tables] == [3, 3, 1] and markers.n_rows == 7 and markers.t_range_ns == (1, 3)
    np.testing.assert_array_equal(np.concatenate([t.track for t in tables]), [0, 1, 0, 2, 1, 2, 0])
    np.testing.assert_array_equal(np.concatenate([t.markers_world[:, 0] for t in tables]), np.arange(7) * 0.5)
    assert all(t.n_views is None for t in tables)
    with pytest.raises(MocapError, match="read once"):
        list(markers)


def test_a_header_alone_is_no_rows(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("time_ns,x,y,z,track\n")
    markers = MarkersFile(path)
    assert list(markers) == [] and markers.n_rows == 0 and markers.t_range_ns is None
    assert markers.track_source == "track"


BAD = {
    "missing column": ("time_ns,x,y\n1,0,0\n", r"to have columns \['time_ns', 'x', 'y', 'z'\], missing \['z'\]"),
    "empty": ("", r"cannot read the markers: No columns to parse"),
    "not text": (b"\x00\x01\x02\xff", r"cannot read the markers"),
    "time not an integer": ("time_ns,x,y,z\n1,0,0,0\n1.5,0,0,0\n", r"line 3: column 'time_ns': expected an integer, "
                                                                   r"got '1.5'"),
    "time as a float": ("time_ns,x,y,z\n10.0,0,0,0\n", r"column 'time_ns': expected integer nanoseconds"),
    "time missing": ("time_ns,x,y,z\n1,0,0,0\n,0,0,0\n", r"line 3: column 'time_ns': expected an integer"),
    "out of order": ("time_ns,x,y,z\n10,0,0,0\n5,0,0,0\n", r"line 3: expected rows in time order.*5 after 10"),
    "not a number": ("time_ns,x,y,z\n1,0,0,0\n2,0,abc,0\n", r"line 3: column 'y': expected a finite number, "
                                                            r"got 'abc'"),
    "infinite": ("time_ns,x,y,z\n1,0,0,inf\n", r"line 2: column 'z': expected a finite number"),
    "beyond float": ("time_ns,x,y,z\n1,0,0,0\n2," + "9" * 400 + ",0,0\n", r"line 3: column 'x': expected a finite "
                                                                          r"number, got '9999"),
    "views not an integer": ("time_ns,x,y,z,n_views\n1,0,0,0,3\n2,0,0,0,3.5\n", r"line 3: column 'n_views': "
                                                                                r"expected an integer"),
    "track not an integer": ("time_ns,x,y,z,track\n1,0,0,0,x\n", r"line 2: column 'track': expected an integer"),
    "flag not a flag": ("time_ns,x,y,z,static\n1,0,0,0,false\n2,0,0,0,maybe\n", r"line 3: column 'static': "
                                                                                r"expected true or false"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_markers_name_the_file_line_and_column(case, tmp_path):
    text, match = BAD[case]
    path = tmp_path / "bad.csv"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(MocapError, match=match) as error:
        list(MarkersFile(path))
    assert str(path) in str(error.value)


def test_rules_hold_across_chunks(tmp_path):
    path = tmp_path / "m.csv"
    rows = "".join(f"{t},0,0,0,{'true' if t % 2 else 'false'}\n" for t in (1, 2, 3, 4, 3))
    path.write_text("time_ns,x,y,z,filled\n" + rows)
    markers = MarkersFile(path, chunk_rows=2)                       # the step back is in the third chunk
    with pytest.raises(MocapError, match=r"line 6: expected rows in time order.*3 after 4"):
        list(markers)
    path.write_text("time_ns,x,y,z\n1,0,0,0\n2,0,0,0\n3,0,zero,0\n")
    with pytest.raises(MocapError, match=r"line 4: column 'y'"):
        list(MarkersFile(path, chunk_rows=2))


def test_a_folder_is_not_a_markers_file(tmp_path):
    with pytest.raises(MocapError, match=r"cannot read the markers: not a regular file"):
        MarkersFile(tmp_path)
    with pytest.raises(MocapError, match=r"cannot read the markers: No such file"):
        MarkersFile(tmp_path / "none.csv")
