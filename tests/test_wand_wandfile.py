"""The wand file (mocaptools.wand.wandfile): FORMAT.md section 5's example, valid variants (more markers,
free marker ids, markers in any order and pose), and every way a file can be bad, each a WandError that
names the file and says what was expected."""

import copy
import json
import re

import numpy as np
import pytest

from mocaptools.errors import MocapError, WandError
from mocaptools.wand import WandSpec, load_wand, parse_wand
from mocaptools.wand.wandfile import COLLINEAR_TOLERANCE_M

# FORMAT.md section 5's example, which the simulator writes
EXAMPLE = {
    "format": "mocaptools-wand",
    "version": 1,
    "wand_m": [[0.0, 0.0, 0.0], [0.12, 0.0, 0.0], [0.50, 0.0, 0.0]],
    "ground_frame_m": {"origin": [0.0, 0.0, 0.007], "x1": [0.20, 0.0, 0.007],
                       "x2": [0.60, 0.0, 0.007], "y1": [0.0, 0.40, 0.007]},
}


def _text(**changes) -> str:
    """The example with keys replaced (a value of ``...`` removes the key), as JSON text."""
    doc = copy.deepcopy(EXAMPLE)
    for key, value in changes.items():
        if value is ...:
            del doc[key]
        else:
            doc[key] = value
    return json.dumps(doc)


def _distances(along_m: np.ndarray) -> np.ndarray:
    """The sorted distances between every two of the wand's markers."""
    return np.sort(np.abs(along_m[:, None] - along_m[None, :])[np.triu_indices(len(along_m), 1)])


def test_the_format_example_parses():
    spec = parse_wand(_text(), "wand.json")
    assert isinstance(spec, WandSpec)
    np.testing.assert_allclose(spec.along_m, [0.0, 0.12, 0.50], atol=1e-15)
    assert spec.length_m == pytest.approx(0.50)
    np.testing.assert_allclose(spec.middle_ratios, [0.24])
    assert spec.ground_ids == ("origin", "x1", "x2", "y1")
    np.testing.assert_array_equal(spec.ground_world, list(EXAMPLE["ground_frame_m"].values()))


def test_load_wand_reads_a_file_and_the_simulators(tmp_path):
    path = tmp_path / "wand.json"
    path.write_text(_text())
    spec = load_wand(path)
    np.testing.assert_allclose(spec.along_m, [0.0, 0.12, 0.50], atol=1e-15)
    assert parse_wand(_text().encode(), "bytes").ground_ids == spec.ground_ids      # bytes: UTF-8
    from mocaptools.simulation import WAND_M

    assert np.allclose(WAND_M, EXAMPLE["wand_m"])


def test_markers_in_any_order_and_pose_give_the_same_wand():
    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))                      # any rotation (or reflection)
    wand = np.array(EXAMPLE["wand_m"])
    for order in ([0, 1, 2], [2, 0, 1], [1, 2, 0], [2, 1, 0]):
        moved = wand[order] @ q.T + [1.5, -2.0, 0.8]
        spec = parse_wand(_text(wand_m=moved.tolist()))
        assert spec.along_m[0] == 0.0 and np.all(np.diff(spec.along_m) > 0)
        np.testing.assert_allclose(_distances(spec.along_m), [0.12, 0.38, 0.50], atol=1e-12)
        # the first end is either end: its middle marker at 0.12 or at 0.38 of 0.5 m
        assert min(abs(spec.middle_ratios[0] - 0.24), abs(spec.middle_ratios[0] - 0.76)) < 1e-12


def test_a_wand_of_more_markers_and_a_larger_ground_frame():
    wand = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.05], [0.0, 0.0, 0.21], [0.0, 0.0, 0.6]]
    ground = {"o": [0, 0, 0], "a": [0.1, 0, 0], "b": [0.3, 0, 0], "c": [0.7, 0, 0], "d": [0, 0.5, 0]}
    spec = parse_wand(_text(wand_m=wand, ground_frame_m=ground))
    np.testing.assert_allclose(spec.along_m, [0.0, 0.05, 0.21, 0.6], atol=1e-15)
    np.testing.assert_allclose(spec.middle_ratios, [0.05 / 0.6, 0.21 / 0.6])
    assert spec.ground_ids == ("o", "a", "b", "c", "d") and spec.ground_world.shape == (5, 3)


def test_a_marker_within_the_collinear_tolerance_is_on_the_wand():
    off = 0.9 * COLLINEAR_TOLERANCE_M
    spec = parse_wand(_text(wand_m=[[0, 0, 0], [0.12, off, 0], [0.5, 0, 0]]))
    np.testing.assert_allclose(spec.along_m, [0.0, 0.12, 0.5], atol=1e-12)


def test_ground_frame_ids_are_free_strings_in_the_files_order():
    ground = {"Ursprung 0": [0, 0, 0], "ось-x": [0.4, 0, 0], "": [0, 0.3, 0], "7": [0.2, 0.2, 0]}
    spec = parse_wand(_text(ground_frame_m=ground))
    assert spec.ground_ids == ("Ursprung 0", "ось-x", "", "7")
    np.testing.assert_array_equal(spec.ground_world, [[0, 0, 0], [0.4, 0, 0], [0, 0.3, 0], [0.2, 0.2, 0]])
    # a ground frame of just three markers, off the floor and tilted, is enough
    spec = parse_wand(_text(ground_frame_m={"a": [1, 1, 0.1], "b": [1.5, 1, 0.2], "c": [1, 1.4, 0.1]}))
    assert len(spec.ground_ids) == 3


BAD = [
    # what is wrong                          the text                                       the message
    ("not JSON", "{", r"not a JSON file: Expecting property name"),
    ("not UTF-8", b"\x80\x81{", r"not a JSON file"),
    ("a list", "[1, 2]", r"expected a JSON object, got list"),
    ("null", "null", r"expected a JSON object, got NoneType"),
    ("format", _text(format="mocaptools-rig"), r"expected \"format\": \"mocaptools-wand\", got 'mocaptools-rig'"),
    ("no format", _text(format=...), r"expected \"format\": \"mocaptools-wand\", got 'None'"),
    ("version", _text(version=2), r"unsupported version '2' \(this program reads 1\)"),
    ("no version", _text(version=...), r"unsupported version 'None'"),
    ("no wand", _text(wand_m=...), r"has no wand_m$"),
    ("no ground frame", _text(ground_frame_m=...), r"has no ground_frame_m$"),
    ("wand not numbers", _text(wand_m=[["a", 0, 0], [0.1, 0, 0], [0.5, 0, 0]]),
     r"expected wand_m as \[x, y, z\] numbers, got"),
    ("wand a string", _text(wand_m="0 0.12 0.5"), r"expected wand_m as \[x, y, z\] numbers, got '0 0.12 0.5'"),
    ("wand pairs", _text(wand_m=[[0, 0], [0.12, 0], [0.5, 0]]), r"expected wand_m as \[x, y, z\] triples, got"),
    ("wand a number", _text(wand_m=0.5), r"expected wand_m as \[x, y, z\] triples, got '0.5'"),
    ("wand empty", _text(wand_m=[]), r"expected wand_m as \[x, y, z\] triples, got '\[\]'"),
    ("wand null", _text(wand_m=[[0, 0, 0], [0.12, None, 0], [0.5, 0, 0]]),
     r"wand_m has a coordinate that is not a finite number"),
    ("wand NaN", _text(wand_m=[[0, 0, 0], [0.12, float("nan"), 0], [0.5, 0, 0]]),
     r"wand_m has a coordinate that is not a finite number"),
    ("wand infinite", _text(wand_m=[[0, 0, 0], [0.12, 0, 0], [float("inf"), 0, 0]]),
     r"wand_m has a coordinate that is not a finite number"),
    ("one marker", _text(wand_m=[[0, 0, 0]]), r"wand_m has 1 marker; a wand needs at least three, collinear"),
    ("two markers", _text(wand_m=[[0, 0, 0], [0.5, 0, 0]]),
     r"wand_m has 2 markers; a wand needs at least three, collinear"),
    ("too short", _text(wand_m=[[0, 0, 0], [0.01, 0, 0], [0.03, 0, 0]]),
     r"wand_m spans only 30.0 mm; a wand is some tenths of a metre long"),
    ("not collinear", _text(wand_m=[[0, 0, 0], [0.12, 0.02, 0], [0.5, 0, 0]]),
     r"the wand's markers are not collinear \(marker 1 lies 20.0 mm off the line through its ends\)"),
    ("an L, not a wand", _text(wand_m=[[0, 0, 0], [0.5, 0, 0], [0, 0.3, 0]]),
     r"the wand's markers are not collinear \(marker \d lies \d+\.\d mm off the line through its ends\)"),
    ("markers too close", _text(wand_m=[[0, 0, 0], [0.005, 0, 0], [0.5, 0, 0]]),
     r"two of the wand's markers are 5.0 mm apart; they must be at least 10 mm apart"),
    ("a marker twice", _text(wand_m=[[0, 0, 0], [0.12, 0, 0], [0.12, 0, 0], [0.5, 0, 0]]),
     r"two of the wand's markers are 0.0 mm apart"),
    ("equal spacing", _text(wand_m=[[0, 0, 0], [0.25, 0, 0], [0.5, 0, 0]]),
     r"the wand's markers are spaced symmetrically, so its ends cannot be told apart; FORMAT.md section 5 asks "
     r"for unequal spacing"),
    ("mirror spacing", _text(wand_m=[[0, 0, 0], [0.1, 0, 0], [0.4, 0, 0], [0.5, 0, 0]]),
     r"the wand's markers are spaced symmetrically"),
    ("ground a list", _text(ground_frame_m=[[0, 0, 0], [0.2, 0, 0], [0, 0.4, 0]]),
     r"expected ground_frame_m as an object of marker ids to \[x, y, z\], got"),
    ("ground empty", _text(ground_frame_m={}),
     r"expected ground_frame_m as an object of marker ids to \[x, y, z\], got '\{\}'"),
    ("ground not numbers", _text(ground_frame_m={"a": [0, 0, 0], "b": [0.2, 0, 0], "c": "x"}),
     r"expected ground_frame_m as \[x, y, z\] numbers, got"),
    ("ground pairs", _text(ground_frame_m={"a": [0, 0], "b": [0.2, 0], "c": [0, 0.4]}),
     r"expected ground_frame_m as \[x, y, z\] triples, got"),
    ("ground NaN", _text(ground_frame_m={"a": [0, 0, 0], "b": [0.2, 0, float("nan")], "c": [0, 0.4, 0]}),
     r"ground_frame_m has a coordinate that is not a finite number"),
    ("ground one", _text(ground_frame_m={"origin": [0, 0, 0]}),
     r"ground_frame_m has 1 marker; the ground frame needs at least three, not collinear"),
    ("ground two", _text(ground_frame_m={"origin": [0, 0, 0], "x1": [0.2, 0, 0]}),
     r"ground_frame_m has 2 markers; the ground frame needs at least three, not collinear"),
    ("ground collinear", _text(ground_frame_m={"o": [0, 0, 0], "x1": [0.2, 0, 0], "x2": [0.6, 0, 0]}),
     r"the ground frame's markers are \(nearly\) collinear; they must span a plane \(an L\) to fix the world's axes"),
    ("ground nearly collinear", _text(ground_frame_m={"o": [0, 0, 0], "x": [0.6, 0, 0], "y": [0.3, 0.02, 0]}),
     r"the ground frame's markers are \(nearly\) collinear"),
]


@pytest.mark.parametrize("what, text, message", BAD, ids=[b[0] for b in BAD])
def test_a_bad_wand_file_says_what_is_wrong(what, text, message):
    with pytest.raises(WandError, match=r"^my wand.json: " + message) as info:
        parse_wand(text, "my wand.json")
    assert isinstance(info.value, MocapError) and "\n" not in str(info.value)


def test_load_wand_names_the_file(tmp_path):
    with pytest.raises(WandError, match=re.escape(f"{tmp_path / 'none.json'}: cannot read wand file")):
        load_wand(tmp_path / "none.json")
    with pytest.raises(WandError, match=re.escape(f"{tmp_path}: cannot read wand file: not a regular file")):
        load_wand(tmp_path)
    bad = tmp_path / "bad.json"
    bad.write_text(_text(wand_m=[[0, 0, 0], [0.5, 0, 0]]))
    with pytest.raises(WandError, match=re.escape(f"{bad}: wand_m has 2 markers")):
        load_wand(bad)
    assert bad.read_text() == _text(wand_m=[[0, 0, 0], [0.5, 0, 0]])       # inputs are never modified


def test_distances_not_in_metres_are_refused():
    # millimetres: a wand of 500 m, a ground frame of 600 m
    with pytest.raises(WandError, match=r"^w.json: wand_m spans 500 m; .*\(wand_m is in metres\)$"):
        parse_wand(_text(wand_m=[[0, 0, 0], [120, 0, 0], [500, 0, 0]]), "w.json")
    ground = {k: [1000 * v for v in p] for k, p in EXAMPLE["ground_frame_m"].items()}
    with pytest.raises(WandError, match=r"^w.json: ground_frame_m spans 721.1 m; .*\(ground_frame_m is in metres\)$"):
        parse_wand(_text(ground_frame_m=ground), "w.json")
