"""mocap figures with a wand session as the calibration session: it is calibrated from the wand,
and its residual figure draws every camera's residuals and says what the wand measured."""

from __future__ import annotations

import json

import matplotlib
import numpy as np
import pytest
from click.testing import CliRunner

from mocaptools import simulation as sim
from mocaptools.cli import main
from mocaptools.figures import paper_figures
from mocaptools.plots import calibration_report
from mocaptools.rig import load_rig

SEED = 2


@pytest.fixture(scope="module")
def wand_session(tmp_path_factory):
    return sim.simulate_wand(tmp_path_factory.mktemp("wand"), seed=SEED, fps=25.0, seconds=4.0)


@pytest.fixture(scope="module")
def figures(wand_session, tmp_path_factory):
    """The figures of the wand session (its one calibration)."""
    out = tmp_path_factory.mktemp("figures") / "out"
    return paper_figures(out, calibration=wand_session.recording), out


def test_a_wand_session_is_calibrated_from_its_wand(figures, wand_session):
    result, out = figures
    assert [p.name for p in result.files] == ["calibration_residuals.png", "calibration_residuals.pdf"]
    assert {p.name for p in out.iterdir()} == {"rig.json", "calibration_residuals.png", "calibration_residuals.pdf"}
    calibrated = result.calibration
    assert calibrated.wand is not None and not calibrated.uncalibrated
    assert {fit.method for fit in calibrated.fits.values()} == {"wand"}
    assert list(calibrated.fits) == [cam.id for cam in load_rig(wand_session.true_rig)]
    assert all(0 < fit.rms_px < 0.2 and len(fit.residuals_px) == fit.n_observations > 0
               for fit in calibrated.fits.values())
    # the wand measured as long as it is (truth.json holds its geometry)
    truth = json.loads(wand_session.truth_json.read_text())
    wand_m = np.asarray(truth["wand"]["wand_m"])
    length_m = float(np.linalg.norm(wand_m[-1] - wand_m[0]))
    assert calibrated.wand.length_m == pytest.approx(length_m, abs=1e-9)
    assert calibrated.wand.measured_mean_m == pytest.approx(length_m, abs=0.5e-3)
    assert calibrated.wand.measured_std_m < 1e-3
    assert json.loads((out / "rig.json").read_text())["calibration"]["method"] == "wand"


def test_the_residual_figure_says_what_the_wand_measured(figures, tmp_path):
    result, out = figures
    calibrated = result.calibration
    wand = calibrated.wand
    # the figure written is the wand's: it differs from the cameras' residuals alone
    with_wand, without = tmp_path / "with.png", tmp_path / "without.png"
    calibration_report(calibrated.fits, with_wand, wand=wand)
    calibration_report(calibrated.fits, without)
    assert (out / "calibration_residuals.png").read_bytes() == with_wand.read_bytes() != without.read_bytes()
    assert (out / "calibration_residuals.pdf").read_bytes()[:5] == b"%PDF-"
    # its text: every camera's residuals, the wand's length measured and the ground frame's residual
    svg = tmp_path / "report.svg"
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        calibration_report(calibrated.fits, svg, wand=wand, uncalibrated=["cam9"])
    text = svg.read_text()
    for cam_id, fit in calibrated.fits.items():
        assert f"{cam_id} (wand): rms {fit.rms_px:.3f} px, {fit.n_observations} obs" in text
    assert (f"wand {wand.length_m * 1e3:.2f} mm; measured over {wand.measured_steps} steps: mean "
            f"{wand.measured_mean_m * 1e3:.3f} mm, std {wand.measured_std_m * 1e3:.3f} mm") in text
    assert f"ground frame: rms {wand.ground_rms_px:.4f} px over {wand.ground_observations} observations" in text
    assert "left as in the nominal rig, not calibrated: cam9" in text
    # a control-point figure has no such title
    plain = tmp_path / "plain.svg"
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        calibration_report(calibrated.fits, plain)
    assert "measured over" not in plain.read_text() and "nominal rig" not in plain.read_text()


def test_the_command_line_takes_a_wand_session_as_the_calibration_session():
    result = CliRunner().invoke(main, ["figures", "--help"])
    assert result.exit_code == 0 and "A calibration session or a wand session" in " ".join(result.output.split())


def test_a_session_without_attachments_takes_them_from_the_command_line(figures, wand_session, tmp_path):
    """A wand session recorded without its nominal rig and wand file: figures names the flag that
    gives the nominal rig, then calibrates it from --nominal-rig and --wand as from its attachments."""
    bare = sim.shifted_copy(wand_session.recording, tmp_path / "bare.mcap", metadata=False, attachments=False)
    runner = CliRunner()
    result = runner.invoke(main, ["figures", "--calibration", str(bare), "--wand", wand_session.extra["wand_json"],
                                  "-o", str(tmp_path / "none")])
    assert result.exit_code == 1
    assert f"error: {bare}: has no rig.json attachment; give the nominal rig with --nominal-rig\n" in result.output
    assert not (tmp_path / "none").exists()
    out = tmp_path / "out"
    result = runner.invoke(main, ["figures", "--calibration", str(bare), "--nominal-rig", str(wand_session.nominal_rig),
                                  "--wand", wand_session.extra["wand_json"], "-o", str(out)])
    assert result.exit_code == 0, result.output
    bare_rig, own_rig = (json.loads((where / "rig.json").read_text()) for where in (out, figures[1]))
    assert bare_rig["calibration"].pop("recording") == str(bare)
    own_rig["calibration"].pop("recording")
    assert bare_rig == own_rig


@pytest.mark.parametrize("args, message", [
    (["--capture", "c.mcap", "--wand", "w.json"], "--nominal-rig, --points and --wand are for --calibration"),
    (["--calibration", "c.mcap", "--points", "p.csv", "--wand", "w.json"], "give --points (control points) or --wand"),
])
def test_calibration_inputs_need_a_calibration_session(args, message, tmp_path):
    result = CliRunner().invoke(main, ["figures", *args, "-o", str(tmp_path / "out")])
    assert result.exit_code == 2 and message in result.output
