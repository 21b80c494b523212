"""The workflow layer: each command's outputs from a session's path, against the truth and the CLI."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from mocaptools.calibration import model_error_px
from mocaptools.cli import main
from mocaptools.errors import MocapError, OutputError
from mocaptools.recording import Recording
from mocaptools.rig import load_rig
from mocaptools.workflows import (calibrate_outputs, coverage_outputs, motors_outputs, refine_outputs, track_motors,
                                  write_coverage)

JOINTS = sorted(f"cam{i}_{axis}" for i in range(1, 7) for axis in ("pan", "tilt"))


@pytest.mark.slow
def test_calibrate_outputs_writes_a_rig_near_the_truth_with_its_report_and_table(calibration_session, tmp_path):
    rig_path, report, table = tmp_path / "rig.json", tmp_path / "residuals.png", tmp_path / "calibration.txt"
    result = calibrate_outputs(calibration_session.recording, rig_path, report=[report, tmp_path / "residuals.pdf"],
                               table=table, workers=2)
    truth, written = load_rig(calibration_session.true_rig), load_rig(rig_path)
    assert written.ids == truth.ids == result.rig.ids
    for true_cam in truth:
        error = model_error_px(true_cam, written[true_cam.id], n=2000)
        assert np.median(error) < 0.1, true_cam.id
        assert np.linalg.norm(written[true_cam.id].stage.t_world_cam_home - true_cam.stage.t_world_cam_home) < 0.01
    assert report.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "residuals.pdf").read_bytes()[:5] == b"%PDF-"
    assert table.read_text() == result.table() + "\n"
    assert not list(tmp_path.glob(".*.part"))


def test_calibrate_outputs_checks_its_outputs_before_any_work(tmp_path):
    missing = tmp_path / "no such folder" / "rig.json"
    with pytest.raises(OutputError, match="the folder .* does not exist"):
        calibrate_outputs(tmp_path / "none.mcap", missing)
    with pytest.raises(OutputError, match="cannot draw a figure as 'txt'"):
        calibrate_outputs(tmp_path / "none.mcap", tmp_path / "rig.json", report=tmp_path / "residuals.txt")
    assert list(tmp_path.iterdir()) == []


def test_motors_outputs_writes_the_figure_and_statistics_of_every_joint(capture_session, tmp_path):
    result = motors_outputs(capture_session.recording, tmp_path / "motors.png")
    assert result.files == (str(tmp_path / "motors.png"), str(tmp_path / "motors.json"), str(tmp_path / "motors.csv"))
    assert (tmp_path / "motors.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stats = json.loads((tmp_path / "motors.json").read_text())
    assert [row["joint"] for row in stats] == [row.joint for row in result.rows] == JOINTS
    lines = (tmp_path / "motors.csv").read_text().splitlines()
    assert lines[0].startswith("joint,n_samples,rms_error_deg") and [line.split(",")[0] for line in lines[1:]] == JOINTS
    # the measured angles are the recording's
    states = Recording(capture_session.recording).joint_states()
    for name in JOINTS:
        np.testing.assert_array_equal(result.states[name].position, states[name].position)
        assert stats[JOINTS.index(name)]["n_samples"] == len(states[name].t_ns)


def test_motors_outputs_are_those_of_the_command(capture_session, tmp_path):
    motors_outputs(capture_session.recording, tmp_path / "lib.png")
    result = CliRunner().invoke(main, ["motors", str(capture_session.recording), "-o", str(tmp_path / "cli.png")])
    assert result.exit_code == 0, result.output
    for suffix in ("json", "csv"):
        assert (tmp_path / f"lib.{suffix}").read_bytes() == (tmp_path / f"cli.{suffix}").read_bytes()
    assert result.output.endswith(f"wrote {tmp_path / 'cli.png'}, {tmp_path / 'cli.json'}, {tmp_path / 'cli.csv'}\n")
    assert track_motors(capture_session.recording).table() in result.output


def test_motors_outputs_without_statistics_and_in_several_formats(capture_session, tmp_path):
    figures = [tmp_path / "fig.png", tmp_path / "fig.pdf"]
    result = motors_outputs(capture_session.recording, figures, statistics=False)
    assert result.files == tuple(map(str, figures))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.pdf", "fig.png"]


def test_motors_outputs_check_every_output_first(capture_session, tmp_path):
    with pytest.raises(OutputError, match="cannot draw a figure as 'json'"):
        motors_outputs(capture_session.recording, tmp_path / "motors.json")
    (tmp_path / "motors.csv").mkdir()
    with pytest.raises(OutputError, match="motors.csv: cannot write the output: it is a folder"):
        motors_outputs(capture_session.recording, tmp_path / "motors.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["motors.csv"]


def test_track_motors_names_a_recording_without_commands(tmp_path, rng):
    from recording_sessions import write_rig_session

    path = tmp_path / "nocommands.mcap"
    write_rig_session(path, rng, seconds=0.05)
    with pytest.raises(MocapError, match=r"nocommands.mcap: no joint is both commanded and measured"):
        track_motors(path)


def test_coverage_outputs_write_the_report_and_figure_of_the_command(capture_session, tmp_path):
    points = coverage_outputs(capture_session.recording, capture_session.true_rig, tmp_path / "coverage.json",
                              figure=tmp_path / "coverage.png", workers=1)
    report = json.loads((tmp_path / "coverage.json").read_text())
    assert report == json.loads(json.dumps(points.report))
    assert report["fixed_mode"].startswith("counterfactual") and report["ratio"] >= 1.0
    assert report["tracked"]["n_points"] == len(points.tracked_xy)
    assert (tmp_path / "coverage.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = CliRunner().invoke(main, ["coverage", str(capture_session.recording), "--rig",
                                       str(capture_session.true_rig), "-o", str(tmp_path / "cli.json"),
                                       "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "cli.json").read_bytes() == (tmp_path / "coverage.json").read_bytes()
    write_coverage(points, tmp_path / "again.json")
    assert (tmp_path / "again.json").read_bytes() == (tmp_path / "coverage.json").read_bytes()


def test_coverage_outputs_check_the_outputs_before_the_rig(capture_session, tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        coverage_outputs(capture_session.recording, tmp_path / "no rig.json", tmp_path / "none" / "coverage.json")
    with pytest.raises(MocapError, match="no rig.json"):
        coverage_outputs(capture_session.recording, tmp_path / "no rig.json", tmp_path / "coverage.json")
    assert list(tmp_path.iterdir()) == []


def test_refine_outputs_checks_the_output_first_and_writes_the_refined_rig(capture_session, tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        refine_outputs(capture_session.recording, capture_session.true_rig, tmp_path / "none" / "rig.json")
    result = refine_outputs(capture_session.recording, load_rig(capture_session.true_rig), tmp_path / "rig.json",
                            max_steps=20)
    assert load_rig(tmp_path / "rig.json").ids == result.rig.ids == load_rig(capture_session.true_rig).ids
