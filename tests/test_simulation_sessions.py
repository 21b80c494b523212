"""The simulated sessions (mocaptools.simulation.sessions and ``mocap simulate``): their files and truth,
one studio per seed, determinism, bad arguments."""

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from mocaptools import simulation as sim
from mocaptools.cli import main
from mocaptools.recording import Recording
from mocaptools.rig import Rig, load_rig
from simulated_sessions import DEG, DEPARTURES, read_truth


# the ideal simulator's session of seed 9 (30 fps, 0.1 s, 2 cameras): each frame's camera, stamp, pixel sum and
# pixels above 40 DN; each joint's first stamp, number of states, sum, first and last angle
IDEAL_FRAMES = [
    ("cam1", 1700000000000010724, 3263545, 182),
    ("cam2", 1699999999999992415, 3249427, 80),
    ("cam1", 1700000000033349000, 3264136, 187),
    ("cam2", 1700000000033321959, 3251371, 80),
    ("cam1", 1700000000066678658, 3260635, 190),
    ("cam2", 1700000000066657592, 3250838, 82),
]
IDEAL_JOINTS = {
    "cam1_pan": (1699999999949998347, 167, -5.594596640831112, -0.03089819669709984, -0.03715324482062771),
    "cam1_tilt": (1699999999949998347, 167, -12.351428940648294, -0.06886961289424039, -0.08124971978971367),
    "cam2_pan": (1699999999949998347, 167, 3.342199245942986, 0.01894369350415546, 0.021498719147559846),
    "cam2_tilt": (1699999999949998347, 167, 12.652883003772555, 0.0737040502784887, 0.07864702089584806),
}


def test_ideal_sessions_are_those_of_the_ideal_simulator(tmp_path):
    # Realism.ideal() keeps the ideal simulator's random streams and arithmetic. The compiled kernels
    # may round differently on another processor (a pixel's last DN, an angle's last bits), so
    # the frames are compared by their sums (another noise draw moves one by about 1,000 DN) and the
    # angles to 1e-9 rad; stamps and counts exactly
    files = sim.simulate_capture(tmp_path, seed=9, fps=30.0, seconds=0.1, n_cameras=2, realism=sim.Realism.ideal())
    recording = Recording(files.recording)
    frames = list(recording.frames())
    assert [(f.camera, int(f.stamp_ns)) for f in frames] == [(c, t) for c, t, _, _ in IDEAL_FRAMES]
    for f, (_, _, pixel_sum, n_bright) in zip(frames, IDEAL_FRAMES):
        assert abs(int(f.image.astype(np.int64).sum()) - pixel_sum) <= 100
        assert abs(int((f.image > 40).sum()) - n_bright) <= 2
    joints = recording.joint_states()
    assert sorted(joints) == sorted(IDEAL_JOINTS)
    for name, (first_ns, n, total, first, last) in IDEAL_JOINTS.items():
        series = joints[name]
        assert int(series.t_ns[0]) == first_ns and len(series.t_ns) == n
        np.testing.assert_allclose([np.sum(series.position), series.position[0], series.position[-1]],
                                   [total, first, last], rtol=0, atol=1e-9)


def test_capture_session_files_and_truth(capture_session):
    files = capture_session
    truth = pd.read_csv(files.truth)
    assert list(truth.columns) == ["step", "time_ns", "marker", "x", "y", "z", "n_views"]
    assert truth["marker"].nunique() == len(sim.MARKER_NAMES) == 33
    assert truth["step"].nunique() == files.n_steps == 25
    assert truth["n_views"].between(0, 6).all()
    assert (truth["n_views"] >= 3).mean() > 0.4                       # tracked cameras see the subject
    assert (truth["n_views"] < 6).any()                                # self-occlusion
    assert truth["z"].between(0.0, 1.9).all()
    recording = Recording(files.recording)
    assert sorted(recording.cameras) == [f"cam{i}" for i in range(1, 7)]
    assert recording.metadata["session"]["kind"] == "capture"
    nominal = Rig.from_json(recording.attachments["rig.json"])
    assert nominal.to_dict() == load_rig(files.nominal_rig).to_dict()
    assert recording.truncation is None
    facts = read_truth(files)
    assert facts["format"] == "mocaptools-simulation-truth" and facts["kind"] == "capture"
    assert facts["realism"] == sim.Realism().to_dict() and facts["marker_diameter_m"] == 0.014
    assert set(facts["cameras"]) == set(recording.cameras)
    for entry in facts["cameras"].values():
        assert 0.001 <= entry["exposure_s"] <= 0.002 and 0.45 <= entry["psf_sigma_px"] <= 0.65
    angles = pd.read_csv(files.truth_angles)
    assert len(angles) == files.n_frames


def test_calibration_session_sweeps_the_whole_range(calibration_session, studio):
    files = calibration_session
    recording = Recording(files.recording)
    assert recording.metadata["session"]["kind"] == "calibration"
    points = recording.attachments["control_points.csv"].decode()
    assert points.splitlines()[0] == "id,x,y,z"
    assert points == files.truth.read_text()
    assert len(points.splitlines()) > 40
    for name, series in recording.joint_states().items():
        span = np.ptp(series.position)
        assert span > (150 * DEG if name.endswith("pan") else 75 * DEG)
        # the stage holds still at its poses (moving between them smoothly)
        speed = np.abs(series.position[10:] - series.position[:-10]) / (series.t_ns[10:] - series.t_ns[:-10]) * 1e9
        assert np.mean(speed < 0.02) > 0.3
    assert files.n_frames == 6 * files.n_steps == 6 * 60
    assert read_truth(files)["sweep"] is False and read_truth(files)["marker_diameter_m"] == 0.019


def test_one_true_rig_for_calibration_and_capture(tmp_path):
    cal = sim.simulate_calibration(tmp_path / "cal", seed=8, fps=2.0, seconds=2.0, n_cameras=2)
    sweep = sim.simulate_calibration(tmp_path / "sweep", seed=8, fps=2.0, seconds=1.0, n_cameras=2, sweep=True)
    cap = sim.simulate_capture(tmp_path / "cap", seed=8, fps=10.0, seconds=0.1, n_cameras=2)
    assert cal.true_rig.read_text() == sweep.true_rig.read_text() == cap.true_rig.read_text()
    tc, ts, tp = read_truth(cal), read_truth(sweep), read_truth(cap)
    assert tc["glints_world"] == ts["glints_world"] == tp["glints_world"]
    for cam_id, entry in tp["cameras"].items():
        assert {k: v for k, v in ts["cameras"][cam_id].items() if k != "sweep_knots"} == entry
        assert tc["cameras"][cam_id] == entry


def test_simulation_is_deterministic(tmp_path):
    a = sim.simulate_capture(tmp_path / "a", seed=9, fps=30.0, seconds=0.1, n_cameras=2)
    b = sim.simulate_capture(tmp_path / "b", seed=9, fps=30.0, seconds=0.1, n_cameras=2)
    assert a.truth.read_text() == b.truth.read_text()
    assert a.truth_json.read_text() == b.truth_json.read_text()
    frames_a = [(f.stamp_ns, f.image.tobytes()) for f in Recording(a.recording).frames()]
    frames_b = [(f.stamp_ns, f.image.tobytes()) for f in Recording(b.recording).frames()]
    assert frames_a == frames_b and len(frames_a) == 6


def test_frames_of_one_instant_carry_slightly_different_stamps(capture_session):
    steps = list(Recording(capture_session.recording).steps(list(load_rig(capture_session.true_rig))))
    spread = [max(f.stamp_ns for f in s.frames.values()) - min(f.stamp_ns for f in s.frames.values())
              for s in steps]
    assert 0 < max(spread) < 100_000                                   # tens of microseconds


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="fps <= 262"):
        sim.simulate_capture(tmp_path, fps=500.0)
    with pytest.raises(ValueError, match="marker diameter"):
        sim.simulate_capture(tmp_path, marker_diameter_m=-0.01)


def _run(*args):
    return CliRunner().invoke(main, ["simulate", *map(str, args)])


def test_cli_switches(tmp_path):
    result = _run("capture", tmp_path / "ideal", "--fps", "10", "--seconds", "0.1", "--cameras", "1", "--ideal")
    assert result.exit_code == 0, result.output
    assert "real hardware: none (ideal)" in result.output
    assert not any(json.loads((tmp_path / "ideal" / "truth.json").read_text())["realism"].values())
    for name in DEPARTURES:
        out = tmp_path / name
        result = _run("capture", out, "--fps", "10", "--seconds", "0.1", "--cameras", "1", f"--no-{name}")
        assert result.exit_code == 0, result.output
        realism = json.loads((out / "truth.json").read_text())["realism"]
        assert realism == {**sim.Realism().to_dict(), name: False}
    assert len(load_rig(tmp_path / "lens" / "true_rig.json")["cam1"].intrinsics.dist) == 5
    assert len(load_rig(tmp_path / "blobs" / "true_rig.json")["cam1"].intrinsics.dist) == 12


def test_cli_marker_size_and_sweep(tmp_path):
    result = _run("capture", tmp_path / "big", "--fps", "10", "--seconds", "0.1", "--cameras", "1",
                  "--marker-mm", "40")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "big" / "truth.json").read_text())["marker_diameter_m"] == 0.04
    result = _run("calibration", tmp_path / "sweep", "--fps", "2", "--seconds", "1", "--cameras", "1", "--sweep")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "sweep" / "truth.json").read_text())["sweep"] is True
    assert _run("capture", tmp_path / "x", "--sweep").exit_code == 2
    assert _run("calibration", tmp_path / "x", "--marker-mm", "30").exit_code == 2
    assert _run("capture", tmp_path / "x", "--marker-mm", "0").exit_code == 2
    assert not (tmp_path / "x").exists()
