"""``mocap calibrate`` on wand sessions (FORMAT.md sections 4 and 5): ``--wand``, the table's wand lines,
and bad input, each a one-line ``error: ...`` with exit status 1 (2 for bad usage) and no rig written, or a
warning: a wand file that is not one (given or attached), a recording without its wand file, the paper's
method, a wand the session does not hold, a ground frame where the nominal rig sees nothing, a session too
short, and a camera that never saw the wand, left as in the nominal rig and marked so, the others fitted
against the simulator's truth."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from mocaptools import simulation as sim
from mocaptools.calibration import model_error_px
from mocaptools.cli import main
from mocaptools.recordingwriter import RecordingWriter
from mocaptools.rig import load_rig
from mocaptools.rosmsg import decode_image, encode_image
from mocaptools.wand import MIN_WAND_STEPS

SEED = 3
BLANK = "cam3"          # the camera whose images are blanked


def _copy_recording(src, dst, *, blank_topic=None, attachments=None):
    """Copy an MCAP recording message by message with the project's writer: ``blank_topic``'s images all
    zeros (their stamps, shapes and everything else kept), the attachments replaced by ``attachments``
    (name -> bytes; None: kept)."""
    with open(src, "rb") as stream, RecordingWriter(dst) as writer:
        reader = make_reader(stream)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
        kept = {a.name: (a.data, a.media_type) for a in reader.iter_attachments()}
        if attachments is not None:
            kept = {name: (data, "application/json") for name, data in attachments.items()}
        for name, (data, media_type) in kept.items():
            writer.attach(name, data, media_type)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            data = message.data
            if channel.topic == blank_topic:
                stamp_ns, image = decode_image(data, 0, len(data), channel.topic)
                data = encode_image(stamp_ns, np.zeros_like(image), frame_id=BLANK)
            writer.write_message(channel.topic, schema.name, data, message.log_time,
                                 message_encoding=channel.message_encoding)
    return dst


# the simulator's wand file (FORMAT.md section 5's example)
WAND = {"format": "mocaptools-wand", "version": 1, "wand_m": [[0.0, 0.0, 0.0], [0.12, 0.0, 0.0], [0.5, 0.0, 0.0]],
        "ground_frame_m": {"origin": [0.0, 0.0, 0.007], "x1": [0.2, 0.0, 0.007], "x2": [0.6, 0.0, 0.007],
                           "y1": [0.0, 0.4, 0.007]}}


def _wand_json(**changes) -> dict:
    """The simulator's wand file with keys replaced."""
    return {**WAND, **changes}


def _write(path, content) -> str:
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return str(path)


def _calibrate(*args):
    return CliRunner().invoke(main, ["calibrate", *map(str, args)])


def _assert_one_line_error(result, *parts, exit_code=1):
    """Exit 1, one line ``error: ...`` holding ``parts`` on stderr, no traceback, nothing on stdout."""
    assert result.exit_code == exit_code, result.output
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    for part in parts:
        assert part in result.stderr, (part, result.stderr)
    assert "Traceback" not in result.output and result.stdout == ""
    assert isinstance(result.exception, SystemExit)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A wand session too short to calibrate (3 cameras, 2 s at 10 fps: fewer than MIN_WAND_STEPS steps),
    but in which the wand and the ground frame are seen: for the errors found after detection."""
    files = sim.simulate_wand(tmp_path_factory.mktemp("tiny"), seed=SEED, fps=10.0, seconds=2.0, n_cameras=3,
                              ground_s=1.0)
    assert files.n_steps < MIN_WAND_STEPS
    assert json.loads(Path(files.extra["wand_json"]).read_text()) == WAND
    return files


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A short wand session of six cameras (4 s at 25 fps)."""
    return sim.simulate_wand(tmp_path_factory.mktemp("wand"), seed=SEED, fps=25.0, seconds=4.0)


@pytest.fixture(scope="module")
def blanked(session, tmp_path_factory):
    """``session`` with every image of one camera blank: it never saw the wand (nor the ground frame)."""
    cam = load_rig(session.nominal_rig)[BLANK]
    return _copy_recording(session.recording, tmp_path_factory.mktemp("blank") / "blank.mcap",
                           blank_topic=cam.image_topic)


# -- usage and the wand file: errors before any detection ------------------------------------------

def test_help_names_the_wand():
    result = CliRunner().invoke(main, ["calibrate", "--help"])
    assert result.exit_code == 0
    assert "--wand PATH" in result.output and "wand session" in result.output and "wand.json" in result.output


def test_points_and_wand_together_is_bad_usage(tiny, tmp_path):
    out = tmp_path / "rig.json"
    result = _calibrate(tiny.recording, "--points", tiny.truth, "--wand", tiny.extra["wand_json"], "-o", out)
    assert result.exit_code == 2 and "--points" in result.stderr and "--wand" in result.stderr
    assert "not both" in result.stderr and "Traceback" not in result.output
    assert not out.exists()


def test_the_papers_method_needs_control_points(tiny, tmp_path):
    out = tmp_path / "rig.json"
    for extra in ((), ("--wand", tiny.extra["wand_json"])):
        result = _calibrate(tiny.recording, "--method", "paper", *extra, "-o", out)
        _assert_one_line_error(result, f"error: {tiny.recording}: the paper's method needs control points")
    assert not out.exists()


BAD_WANDS = [
    # what                    the file's content                                       the message
    ("two markers", _wand_json(wand_m=[[0, 0, 0], [0.5, 0, 0]]), "wand_m has 2 markers; a wand needs at least three"),
    ("not collinear", _wand_json(wand_m=[[0, 0, 0], [0.12, 0.03, 0], [0.5, 0, 0]]),
     "the wand's markers are not collinear (marker 1 lies 30.0 mm off the line"),
    ("symmetric", _wand_json(wand_m=[[0, 0, 0], [0.25, 0, 0], [0.5, 0, 0]]),
     "the wand's markers are spaced symmetrically, so its ends cannot be told apart"),
    ("bad JSON", '{"format": "mocaptools-wand", "version": 1, ', "not a JSON file"),
    ("no wand_m", {k: v for k, v in _wand_json().items() if k != "wand_m"}, "has no wand_m"),
    ("no ground", {k: v for k, v in _wand_json().items() if k != "ground_frame_m"}, "has no ground_frame_m"),
    ("ground collinear", _wand_json(ground_frame_m={"a": [0, 0, 0], "b": [0.2, 0, 0], "c": [0.6, 0, 0]}),
     "the ground frame's markers are (nearly) collinear"),
    ("ground of two", _wand_json(ground_frame_m={"a": [0, 0, 0], "b": [0.2, 0, 0]}),
     "ground_frame_m has 2 markers; the ground frame needs at least three"),
]


@pytest.mark.parametrize("what, content, message", BAD_WANDS, ids=[b[0] for b in BAD_WANDS])
def test_a_bad_wand_file_is_a_one_line_error(tiny, tmp_path, what, content, message):
    wand = _write(tmp_path / "my wand.json", content)
    out = tmp_path / "rig.json"
    result = _calibrate(tiny.recording, "--wand", wand, "-o", out)
    _assert_one_line_error(result, f"error: {wand}: {message}")
    assert not out.exists()


def test_a_missing_wand_file_is_a_one_line_error(tiny, tmp_path):
    result = _calibrate(tiny.recording, "--wand", tmp_path / "none.json", "-o", tmp_path / "rig.json")
    _assert_one_line_error(result, f"error: {tmp_path / 'none.json'}: cannot read wand file")


def test_a_bad_attached_wand_file_names_the_attachment(tiny, tmp_path):
    rig = tiny.nominal_rig.read_bytes()
    bad = json.dumps(_wand_json(wand_m=[[0, 0, 0], [0.5, 0, 0]])).encode()
    copy = _copy_recording(tiny.recording, tmp_path / "bad.mcap", attachments={"rig.json": rig, "wand.json": bad})
    result = _calibrate(copy, "-o", tmp_path / "rig.json")
    _assert_one_line_error(result, f"error: {copy} (attachment wand.json): wand_m has 2 markers")
    # a good wand file given instead of the attachment is used: the session is calibrated (and is too short)
    result = _calibrate(copy, "--wand", tiny.extra["wand_json"], "--no-reflections", "-o", tmp_path / "rig.json")
    _assert_one_line_error(result, f"error: {copy}: no camera saw the wand in {MIN_WAND_STEPS} time steps")


def test_a_wand_session_without_its_wand_file_names_the_flag(tiny, tmp_path):
    # a wand session by its metadata (session kind wand), its wand.json not attached
    copy = _copy_recording(tiny.recording, tmp_path / "bare.mcap",
                           attachments={"rig.json": tiny.nominal_rig.read_bytes()})
    out = tmp_path / "rig.json"
    result = _calibrate(copy, "-o", out)
    _assert_one_line_error(result, f"error: {copy}: has no wand.json attachment; give the wand with --wand")
    assert "wand_path" not in result.stderr
    assert not out.exists()


# -- errors after detection, on the tiny session ------------------------------------------------

def test_a_session_too_short_is_an_error(tiny, tmp_path):
    # the wand is found (the next tests' errors are not this one), but in too few steps per camera
    out = tmp_path / "rig.json"
    result = _calibrate(tiny.recording, "--no-reflections", "-o", out)
    _assert_one_line_error(result, f"error: {tiny.recording}: no camera saw the wand in {MIN_WAND_STEPS} time "
                                   f"steps or more")
    assert not out.exists()


def test_a_wand_the_session_does_not_hold_is_not_found(tiny, tmp_path):
    # a wand of other spacing (its middle marker at 0.52 of its length, the session's at 0.24)
    wand = _write(tmp_path / "other.json", _wand_json(wand_m=[[0, 0, 0], [0.26, 0, 0], [0.5, 0, 0]]))
    out = tmp_path / "rig.json"
    result = _calibrate(tiny.recording, "--wand", wand, "--no-reflections", "-o", out)
    _assert_one_line_error(result, f"error: {tiny.recording}: no wand found: no time step in which two cameras "
                                   f"saw 3 collinear blobs spaced as the wand's markers")
    assert not out.exists()


def test_a_ground_frame_never_seen_is_an_error(tiny, tmp_path):
    # the ground frame said to lie 3 m from where it lies: the nominal rig predicts it where nothing is
    moved = {k: [x + 3.0, y, z] for k, (x, y, z) in WAND["ground_frame_m"].items()}
    wand = _write(tmp_path / "moved.json", _wand_json(ground_frame_m=moved))
    out = tmp_path / "rig.json"
    result = _calibrate(tiny.recording, "--wand", wand, "--no-reflections", "-o", out)
    _assert_one_line_error(result, f"error: {tiny.recording}: the ground frame was never seen")
    assert not out.exists()


def test_a_calibration_session_has_no_ground_frame(calibration_session, tiny, tmp_path):
    # a control-point session given a wand: nothing lies where the ground frame would
    out = tmp_path / "rig.json"
    result = _calibrate(calibration_session.recording, "--wand", tiny.extra["wand_json"], "-o", out)
    _assert_one_line_error(result, f"error: {calibration_session.recording}: the ground frame was never seen")
    assert not out.exists()


def test_a_wand_file_of_the_wrong_length_writes_no_rig(session, tmp_path):
    # the session's wand, 4 % longer: the same proportions, so it is found, but no rig fits both it and the ground
    # frame
    wand = _write(tmp_path / "longer.json", _wand_json(wand_m=[[0, 0, 0], [0.1248, 0, 0], [0.52, 0, 0]]))
    out = tmp_path / "rig.json"
    result = _calibrate(session.recording, "--wand", wand, "--no-reflections", "-o", out)
    assert result.exit_code == 1 and not out.exists(), result.output
    assert result.stderr.startswith(f"error: {session.recording}: ")
    assert "the wand file does not describe the wand waved" in result.stderr and result.stderr.count("\n") == 1


# -- a camera that never saw the wand -----------------------------------------------------------

@pytest.fixture(scope="module")
def blank_calibration(session, blanked, tmp_path_factory):
    out = tmp_path_factory.mktemp("blank-rig") / "rig.json"
    result = _calibrate(blanked, "--wand", session.extra["wand_json"], "--rig", session.nominal_rig, "-o", out)
    return result, out


def test_a_camera_that_never_saw_the_wand_is_left_nominal_and_said_so(session, blank_calibration):
    result, out = blank_calibration
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output
    warning = (f"warning: {BLANK}: saw the wand in only 0 time steps (need {MIN_WAND_STEPS}); left as in the "
               f"nominal rig, NOT calibrated")
    assert warning in result.stdout.splitlines()
    assert result.stderr.splitlines()[-1] == (f"warning: 1 of 6 cameras NOT calibrated, left as in the nominal rig "
                                              f"(\"calibrated\": false in {out}): {BLANK}")
    # the table: every other camera's line, and none for the blank one
    lines = result.stdout.splitlines()
    rows = [line.split()[0] for line in lines[1:] if line.startswith("cam")]
    assert rows == [c for c in ("cam1", "cam2", "cam3", "cam4", "cam5", "cam6") if c != BLANK]
    assert f"wrote {out}" in lines
    # the rig written marks it, and holds the nominal camera unchanged
    written = json.loads(out.read_text())
    by_id = {c["id"]: c for c in written["cameras"]}
    assert by_id[BLANK]["calibration"] == {"method": "wand", "calibrated": False,
                                           "warnings": [warning.removeprefix("warning: ")]}
    nominal = {c["id"]: c for c in json.loads(session.nominal_rig.read_text())["cameras"]}
    assert {k: v for k, v in by_id[BLANK].items() if k != "calibration"} == nominal[BLANK]
    for cam_id, cam in by_id.items():
        if cam_id != BLANK:
            assert "calibrated" not in cam["calibration"] and cam["calibration"]["method"] == "wand"


def test_the_table_has_the_wands_lines_and_the_stages_times(blank_calibration):
    result, out = blank_calibration
    lines = result.stdout.splitlines()
    wand = [line for line in lines if line.startswith("wand: ")]
    assert len(wand) == 1 and wand[0].startswith("wand: 500.00 mm long; measured over ")
    mean_mm = float(wand[0].split("mean ")[1].split(" mm")[0])
    assert abs(mean_mm - 500.0) < 1.0
    assert any(line.startswith("ground frame: ") and " observations until " in line for line in lines)
    stages = [line for line in lines if line.startswith("stages: ")]
    assert len(stages) == 1
    names = [part.split()[0] for part in stages[0].removeprefix("stages: ").split(", ")]
    assert names[0] == "detection" and "adjustment" in names and "reflections" in names
    for part in stages[0].removeprefix("stages: ").split(", "):
        seconds = float(part.split()[1])
        assert math.isfinite(seconds) and seconds >= 0 and part.endswith(" s")
    report = json.loads(out.read_text())["calibration"]
    assert report["method"] == "wand" and "stage_s" not in report["wand"]             # the same for the same inputs
    assert report["wand"]["length_mm"] == 500.0


def test_the_other_cameras_are_calibrated_against_the_truth(session, blank_calibration):
    result, out = blank_calibration
    fitted, truth, nominal = load_rig(out), load_rig(session.true_rig), load_rig(session.nominal_rig)
    for cam in truth:
        if cam.id == BLANK:
            continue
        error_mm = 1000 * np.linalg.norm(fitted[cam.id].stage.t_world_cam_home - cam.stage.t_world_cam_home)
        nominal_mm = 1000 * np.linalg.norm(nominal[cam.id].stage.t_world_cam_home - cam.stage.t_world_cam_home)
        assert error_mm < 20.0 and error_mm < 0.7 * nominal_mm, (cam.id, error_mm, nominal_mm)
        fitted_px = np.median(model_error_px(cam, fitted[cam.id], n=2000))
        nominal_px = np.median(model_error_px(cam, nominal[cam.id], n=2000))
        assert fitted_px < 2.0 and fitted_px < 0.2 * nominal_px, (cam.id, fitted_px, nominal_px)
