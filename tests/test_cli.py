import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from mocaptools import __version__
from mocaptools.cli import main

# the installed console script, run outside the checkout
MOCAP = shutil.which("mocap", path=str(Path(sys.executable).parent)) or shutil.which("mocap")


def _mocap(*args, cwd):
    return subprocess.run([MOCAP, *map(str, args)], capture_output=True, text=True, cwd=cwd)


@pytest.fixture
def runner():
    return CliRunner()


def test_help_and_version(runner):
    result = runner.invoke(main, ["--help"])
    assert result.exit_code == 0 and "simulate" in result.output and "demo" in result.output
    result = runner.invoke(main, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output
    for command in ("simulate", "demo", "info"):
        result = runner.invoke(main, [command, "--help"])
        assert result.exit_code == 0, command
        assert "Usage:" in result.output


def test_the_installed_command_runs(tmp_path):
    result = _mocap("--version", cwd=tmp_path)
    assert result.returncode == 0 and __version__ in result.stdout


def test_simulate_capture_writes_the_session(runner, tmp_path):
    result = runner.invoke(main, ["simulate", "capture", str(tmp_path / "s"), "--seed", "4", "--fps", "50",
                                  "--seconds", "0.1", "--cameras", "2"])
    assert result.exit_code == 0, result.output
    assert "capture.mcap (10 frames, 5 time steps" in result.output
    for name in ("capture.mcap", "true_rig.json", "nominal_rig.json", "truth_markers.csv"):
        assert (tmp_path / "s" / name).stat().st_size > 0
    assert not list((tmp_path / "s").glob("*.part"))
    result = runner.invoke(main, ["info", str(tmp_path / "s" / "capture.mcap")])
    assert result.exit_code == 0
    assert "capture session" in result.output and "cam2_tilt" in result.output and "5 frames" in result.output


def test_simulate_a_group_before_twelve_cameras(runner, tmp_path):
    result = runner.invoke(main, ["simulate", "capture", str(tmp_path / "s"), "--seed", "4", "--fps", "50",
                                  "--seconds", "0.04", "--cameras", "12", "--subjects", "3"])
    assert result.exit_code == 0, result.output
    assert "capture.mcap (24 frames, 2 time steps" in result.output
    truth = (tmp_path / "s" / "truth_markers.csv").read_text().splitlines()
    assert len(truth) == 1 + 2 * 99 and ",S3_R_TOE," in truth[-1]
    info = runner.invoke(main, ["info", str(tmp_path / "s" / "capture.mcap")]).output
    assert "cam12_tilt" in info and info.index("/cam2/image_raw") < info.index("/cam10/image_raw")
    result = runner.invoke(main, ["motors", str(tmp_path / "s" / "capture.mcap"), "-o", str(tmp_path / "m.png")])
    assert result.exit_code == 0, result.output
    joints = [line.split(",")[0] for line in (tmp_path / "m.csv").read_text().splitlines()[1:]]
    assert joints == [f"cam{i}_{axis}" for i in range(1, 13) for axis in ("pan", "tilt")]
    for kind in ("calibration", "wand"):
        result = runner.invoke(main, ["simulate", kind, str(tmp_path / kind), "--subjects", "2"])
        assert result.exit_code == 2 and "--subjects applies to capture sessions only" in result.output
    assert runner.invoke(main, ["simulate", "capture", str(tmp_path / "x"), "--subjects", "4"]).exit_code == 2
    assert runner.invoke(main, ["simulate", "capture", str(tmp_path / "x"), "--cameras", "13"]).exit_code == 2
    assert not (tmp_path / "x").exists()


def test_bad_usage_exits_2(runner, tmp_path):
    assert runner.invoke(main, ["simulate", "capture", str(tmp_path), "--fps", "500"]).exit_code == 2
    assert runner.invoke(main, ["simulate", "calibration", str(tmp_path), "--fixed"]).exit_code == 2
    assert runner.invoke(main, ["simulate", "party", str(tmp_path)]).exit_code == 2


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n\x01\x02"])
def test_bad_recording_is_one_line_error(tmp_path, content):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    result = _mocap("info", path, cwd=tmp_path)
    if content.startswith(b"\x89MCAP0\r\n"):
        # a header cut short is a truncated recording: nothing complete to read, and said so
        assert result.returncode == 0 and "damaged" in result.stdout
        return
    assert result.returncode == 1
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1
    assert "bad.mcap" in result.stderr and "Traceback" not in result.stderr


def test_missing_recording_is_an_error(tmp_path):
    result = _mocap("info", tmp_path / "none.mcap", cwd=tmp_path)
    assert result.returncode == 1 and result.stderr.startswith("error: ") and "none.mcap" in result.stderr
