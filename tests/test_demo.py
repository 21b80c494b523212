"""``mocap demo``: every stage of the pipeline on a simulated studio (mocaptools.demo)."""

import json

import pytest
from click.testing import CliRunner

from mocaptools.cli import main
from mocaptools.rig import load_rig


@pytest.fixture
def runner():
    return CliRunner()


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
