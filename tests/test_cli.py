import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from mocaptools import __version__
from mocaptools.cli import main
from mocaptools.rig import load_rig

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


@pytest.mark.slow
def test_demo_runs_every_stage(runner, tmp_path):
    result = runner.invoke(main, ["demo", str(tmp_path / "demo"), "--calibration-seconds", "6",
                                  "--capture-seconds", "0.05", "--walk-seconds", "3", "--seed", "2"])
    assert result.exit_code == 0, result.output
    out = result.output

    def value(label):
        return out.split(label)[1].split("\n")[0].strip()

    # the summary: calibration close to the truth, reconstruction accurate, coverage and motors measured
    assert float(value("calibration model error vs truth (px)").split()[1].rstrip(",")) < 0.2
    # "0.756 (refined rig: 0.990)": the capture reconstructed with the calibrated rig and the refined one
    rmse_mm, refined = value("reconstruction RMSE vs truth (mm)").split(" (refined rig: ")
    assert float(rmse_mm) < 1.0 and float(refined.rstrip(")")) < 2.0
    # the true offsets are 0.5-3 ms: calibrated from the moves between held poses, each is known far better
    offsets = value("encoder time offsets vs truth (us)").replace(",", "").split()
    assert float(offsets[1]) < 500 and float(offsets[5]) < 2000
    # "95.24 % / 0.000 % (refined rig: ...)": most true markers found, hardly a ghost (the glints left out)
    recall, ghosts = value("reconstruction recall / ghosts").split(" (refined")[0].split(" / ")
    assert float(recall.rstrip(" %")) > 90 and float(ghosts.rstrip(" %")) < 1
    assert float(value("coverage ratio, fixed recording").split()[0]) > 0
    assert "the paper: 2.364" in out and "lag" in value("motor tracking RMS error (deg)")
    assert "total" in out and "wall time per stage" in out
    demo = tmp_path / "demo"
    assert load_rig(demo / "calibration" / "fitted_rig.json").ids == [f"cam{i}" for i in range(1, 7)]
    assert (demo / "capture" / "markers.csv").stat().st_size > 0
    assert {"with_fixed_recording", "counterfactual"} <= set(json.loads((demo / "coverage.json").read_text()))
    for name in ("fig3_coverage", "fig4_motors", "calibration_residuals"):
        for suffix in ("png", "pdf"):
            assert (demo / "figures" / f"{name}.{suffix}").stat().st_size > 5_000


def test_info_on_a_truncated_recording_says_what_was_lost(runner, tmp_path, capture_session):
    data = capture_session.recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = runner.invoke(main, ["info", str(cut)])
    assert result.exit_code == 0, result.output
    assert "damaged: truncated after byte" in result.output
    assert "capture session" in result.output
    assert cut.read_bytes() == data[: len(data) * 2 // 3]          # the input is never modified
