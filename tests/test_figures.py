import json

import pytest
from click.testing import CliRunner

from mocaptools.cli import main


@pytest.mark.slow
def test_figures_from_calibration_and_capture(calibration_session, capture_session, tmp_path):
    out = tmp_path / "figs"
    result = CliRunner().invoke(main, ["figures", "--calibration", str(calibration_session.recording),
                                       "--capture", str(capture_session.recording), "-o", str(out)])
    assert result.exit_code == 0, result.output
    for name in ("calibration_residuals", "fig3_coverage", "fig4_motors"):
        png, pdf = out / f"{name}.png", out / f"{name}.pdf"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 5_000
    report = json.loads((out / "coverage.json").read_text())
    assert report["ratio"] >= 1.0 and report["fixed_mode"].startswith("counterfactual")
    assert len(json.loads((out / "motors.json").read_text())) == 12
    assert "coverage ratio" in result.output


def test_figures_needs_a_session(tmp_path):
    assert CliRunner().invoke(main, ["figures", "-o", str(tmp_path)]).exit_code == 2
    result = CliRunner().invoke(main, ["figures", "--capture", "x.mcap", "-o", str(tmp_path)])
    assert result.exit_code == 1 and "needs a rig" in result.output
