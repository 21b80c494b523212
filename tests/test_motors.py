import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from mocaptools.cli import main
from mocaptools.errors import MocapError
from mocaptools.motors import estimate_lag_s, held, joint_tracking
from mocaptools.recording import JointSeries, RecordingWriter


def _series(t_s, position, topic="/stage/joint_states"):
    return JointSeries(np.round(np.asarray(t_s) * 1e9).astype(np.int64), np.asarray(position, float), topic)


@pytest.mark.parametrize("delay_s", [0.0, 0.0123, 0.047])
def test_lag_against_a_known_delay(delay_s, rng):
    t_cmd = np.arange(0, 6, 1 / 500)
    t_meas = np.arange(0.2, 6, 1 / 1000)
    signal = lambda t: 0.6 * np.sin(1.3 * t) + 0.2 * np.sin(4.1 * t + 1)   # noqa: E731
    command = _series(t_cmd, signal(t_cmd))
    measured = _series(t_meas, signal(t_meas - delay_s) + rng.normal(0, 2e-5, len(t_meas)))
    assert estimate_lag_s(command, measured) == pytest.approx(delay_s, abs=3e-4)


def test_statistics_of_a_known_motion():
    t = np.arange(0, 2, 1 / 1000)
    command = _series(t, 0.5 * t)
    measured = _series(t, 0.5 * t + 0.01)                          # 0.01 rad ahead, speed 0.5 rad/s
    row = joint_tracking({"cam1_pan": measured}, {"cam1_pan": command})[0]
    assert row.rms_error_deg == pytest.approx(math.degrees(0.01), rel=1e-6)
    assert row.max_speed_deg_s == pytest.approx(math.degrees(0.5), rel=1e-3)
    limits = {"cam1_pan": (-1.0, 0.5)}
    outside = joint_tracking({"cam1_pan": measured}, {"cam1_pan": command}, limits)[0]
    assert outside.time_outside_s == pytest.approx(2 - 0.98, abs=2e-3)   # above 0.5 rad from t = 0.98 s
    np.testing.assert_array_equal(held(command, command.t_ns), command.position)


def test_no_commanded_joint_is_an_error():
    with pytest.raises(MocapError, match="no joint is both commanded and measured"):
        joint_tracking({"a": _series([0, 1], [0, 0])}, {})


def test_cli_on_a_simulated_capture(capture_session, tmp_path):
    out = tmp_path / "fig4.png"
    result = CliRunner().invoke(main, ["motors", str(capture_session.recording), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "cam6_tilt" in result.output and "lag ms" in result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    rows = json.loads((tmp_path / "fig4.json").read_text())
    assert len(rows) == 12
    assert (tmp_path / "fig4.csv").read_text().startswith("joint,n_samples,rms_error_deg")
    # the simulated servo (9 Hz, damping 0.85) trails its command by about 2 zeta / omega = 30 ms
    lags = [r["lag_ms"] for r in rows if math.isfinite(r["lag_ms"])]
    assert lags and 15 < np.median(lags) < 45


def test_cli_without_commands_is_an_error(tmp_path):
    path = tmp_path / "states_only.mcap"
    with RecordingWriter(path) as writer:
        for k in range(10):
            writer.write_joint_state("/joint_states", 1_000_000 * k, ["cam1_pan"], [0.0])
    result = CliRunner().invoke(main, ["motors", str(path), "-o", str(tmp_path / "f.png")])
    assert result.exit_code == 1 and "no joint is both commanded and measured" in result.output
    assert not (tmp_path / "f.png").exists()
