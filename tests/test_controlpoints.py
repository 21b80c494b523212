"""Control point files (mocaptools.controlpoints, FORMAT.md section 3): parsing, and every bad
file a ControlPointsError that names the file and the line. The command line's handling of the
same files is in test_hardening.py."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.controlpoints import ControlPoints, load_control_points, parse_control_points
from mocaptools.errors import ControlPointsError, MocapError


def test_parses_ids_and_points_in_metres():
    points = parse_control_points("id,x,y,z\nP1,1.5,-2,0.25\n P2 ,0,0,3e-1\n")
    assert isinstance(points, ControlPoints) and len(points) == 2
    assert points.ids == ("P1", "P2")                              # ids stripped
    np.testing.assert_array_equal(points.points_world, [[1.5, -2.0, 0.25], [0.0, 0.0, 0.3]])
    assert points.points_world.dtype == np.float64 and points.points_world.shape == (2, 3)


def test_bytes_are_utf8_with_or_without_a_byte_order_mark():
    text = "id,x,y,z\nPoint é,1,2,3\n"
    for data in (text.encode(), b"\xef\xbb\xbf" + text.encode()):
        assert parse_control_points(data).ids == ("Point é",)


@pytest.mark.parametrize("text, match", [
    ("id,x,y\nA,1,2\n", r"^points.csv: expected a header with id,x,y,z, got 'id,x,y'$"),
    ("", r"^points.csv: expected a header with id,x,y,z, got 'nothing'$"),
    ("id,x,y,z\nA,1,2,zz\n", r"^points.csv: line 2: expected numbers for x, y, z of 'A', got \['1', '2', 'zz'\]$"),
    ("id,x,y,z\nA,1,2\n", r"line 2: expected numbers for x, y, z of 'A', got \['1', '2', 'None'\]$"),
    ("id,x,y,z\nA,1,2,3\nA,1,2,3\n", r"^points.csv: line 3: id 'A' appears twice$"),
    ("id,x,y,z\n,1,2,3\n", r"^points.csv: line 2: empty id$"),
    ("id,x,y,z\n", r"^points.csv: no control points$"),
    ("id,x,y,z\nA,1,2,nan\n", r"^points.csv: line 2: coordinates of 'A' are not finite$"),
    ("id,x,y,z\nA,1,-inf,0\n", r"line 2: coordinates of 'A' are not finite$"),
    (b"id,x,y,z\n\xff\xfe,1,2,3\n", r"^points.csv: expected UTF-8 CSV text, got undecodable bytes$"),
    ("id,x,y,z\nA,1,2\r,3\n", r"^points.csv: not a CSV file: new-line character seen"),
])
def test_control_point_errors(text, match):
    with pytest.raises(ControlPointsError, match=match):
        parse_control_points(text, "points.csv")


def test_control_points_ignore_unknown_columns(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("note,id,z,y,x\nfloor,P1,0.0,2.0,1.0\n")
    points = load_control_points(path)
    assert points.ids == ("P1",) and points.points_world.tolist() == [[1.0, 2.0, 0.0]]


def test_a_file_that_cannot_be_read_names_itself(tmp_path):
    with pytest.raises(ControlPointsError, match=r"missing.csv: cannot read control points"):
        load_control_points(tmp_path / "missing.csv")
    with pytest.raises(ControlPointsError, match=r"cannot read control points: not a regular file"):
        load_control_points(tmp_path)
    bad = tmp_path / "bad.csv"
    bad.write_text("id,x,y,z\np1,0,0\n")
    with pytest.raises(ControlPointsError, match=r"bad.csv: line 2: expected numbers"):
        load_control_points(bad)


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.text(max_size=200), st.binary(max_size=200),
                 st.lists(st.lists(st.sampled_from(["id", "x", "y", "z", "p1", "1", "-2.5", "nan", "", '"', "\n"]),
                                   max_size=5), max_size=5)
                 .map(lambda rows: "id,x,y,z\n" + "\n".join(",".join(r) for r in rows))))
def test_any_text_parses_or_is_a_control_points_error(text):
    try:
        points = parse_control_points(text, "fuzz.csv")
    except ControlPointsError as exc:
        assert str(exc).startswith("fuzz.csv: ") and isinstance(exc, MocapError)
    else:
        assert len(points) >= 1 and points.points_world.shape == (len(points), 3)
        assert np.isfinite(points.points_world).all() and len(set(points.ids)) == len(points)
