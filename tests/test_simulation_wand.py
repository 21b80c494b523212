"""The simulated wand session (mocaptools.simulation.wand and ``mocap simulate wand``): its files and
``wand.json``, the wand's rigidity, height and directions, the ground frame in the frames while it lies
there, the stages following the wand, one studio per seed, determinism, the batch's verdict."""

import itertools
import json
import math

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from mocaptools import simulation as sim
from mocaptools.archive import session_kind
from mocaptools.batch import run_batch
from mocaptools.cli import main
from mocaptools.detection import detect_centres
from mocaptools.recording import Recording
from mocaptools.rig import Rig, load_rig
from mocaptools.simulation.sessions import TRACKING_LATENCY_S
from simulated_sessions import read_true_angles, read_truth

SEED = 4
FPS = 20.0
SECONDS = 2.5
GROUND_S = 1.0
N_CAMERAS = 3


@pytest.fixture(scope="module")
def wand_session(tmp_path_factory):
    return sim.simulate_wand(tmp_path_factory.mktemp("wand"), seed=SEED, fps=FPS, seconds=SECONDS,
                             n_cameras=N_CAMERAS, ground_s=GROUND_S)


def _wand_positions(truth: pd.DataFrame) -> np.ndarray:
    """(n_steps, 3, 3): the wand's markers per step, in WAND_M's order."""
    wand = truth[truth["marker"].isin(sim.WAND_MARKER_NAMES)]
    return np.stack([g.set_index("marker").loc[list(sim.WAND_MARKER_NAMES), ["x", "y", "z"]].to_numpy()
                     for _, g in wand.groupby("step")])


def test_wand_json_matches_the_format(wand_session):
    recording = Recording(wand_session.recording)
    text = recording.attachments["wand.json"]
    assert text == (wand_session.recording.parent / "wand.json").read_bytes()
    content = json.loads(text)
    assert set(content) == {"format", "version", "wand_m", "ground_frame_m"}
    assert content["format"] == "mocaptools-wand" and content["version"] == 1
    wand_m = np.array(content["wand_m"])
    assert wand_m.shape == (3, 3)
    assert np.allclose(wand_m, [[0, 0, 0], [0.12, 0, 0], [0.50, 0, 0]])
    assert np.linalg.matrix_rank(wand_m[1:] - wand_m[0], tol=1e-12) == 1                 # collinear
    gaps = np.diff(wand_m[:, 0])
    assert not math.isclose(gaps[0], gaps[1])                                             # ends told apart
    ground = content["ground_frame_m"]
    assert list(ground) == ["origin", "x1", "x2", "y1"]
    points = np.array(list(ground.values()))
    assert np.allclose(points[:, 2], 0.007)                                               # on the floor
    assert np.linalg.matrix_rank(points[1:] - points[0], tol=1e-9) == 2                   # not collinear
    assert points[0].tolist() == [0.0, 0.0, 0.007] and points[1, 1] == points[2, 1] == 0 and points[3, 0] == 0
    nominal = Rig.from_json(recording.attachments["rig.json"])
    assert nominal.to_dict() == load_rig(wand_session.nominal_rig).to_dict()


def test_session_is_a_wand_session(wand_session):
    recording = Recording(wand_session.recording)
    assert recording.metadata["session"]["kind"] == "wand"
    assert sorted(recording.cameras) == [f"cam{i}" for i in range(1, N_CAMERAS + 1)]
    assert wand_session.recording.name == "wand.mcap"
    assert wand_session.n_steps == int(SECONDS * FPS) and wand_session.n_frames == N_CAMERAS * wand_session.n_steps
    facts = read_truth(wand_session)
    assert facts["kind"] == "wand" and facts["seed"] == SEED and facts["realism"] == sim.Realism().to_dict()
    assert facts["marker_diameter_m"] == 0.014 and len(facts["marker_reflectivity"]) == 7
    assert facts["wand"]["ground_steps"] == wand_session.extra["ground_steps"] == int(GROUND_S * FPS)
    assert len(pd.read_csv(wand_session.truth_angles)) == wand_session.n_frames
    assert session_kind(recording) == ("wand", "session metadata")
    result = CliRunner().invoke(main, ["info", str(wand_session.recording)])
    assert result.exit_code == 0, result.output
    assert "wand session" in result.output and "wand.json" in result.output


def test_wand_stays_rigid_and_within_the_heights(wand_session):
    truth = pd.read_csv(wand_session.truth)
    assert list(truth.columns) == ["step", "time_ns", "marker", "x", "y", "z", "n_views"]
    markers = _wand_positions(truth)
    assert len(markers) == wand_session.n_steps
    for i, j in itertools.combinations(range(3), 2):
        distance = np.linalg.norm(markers[:, i] - markers[:, j], axis=-1)
        assert np.abs(distance - abs(sim.WAND_M[i, 0] - sim.WAND_M[j, 0])).max() < 1e-9
    assert truth["z"].between(0.0, 2.2).all()
    assert markers[..., 2].min() >= 0.1 and markers[..., 2].max() <= 2.2
    assert truth["n_views"].between(0, N_CAMERAS).all()


def test_wave_covers_the_volume_and_every_direction():
    for seed in range(3):
        wave = sim.WandWave.random(np.random.default_rng([seed, 21]))
        t_s = np.arange(0.0, 60.0, 0.01)
        markers = wave.markers_world(t_s)
        z = markers[..., 2]
        assert z.min() >= sim.WAND_HEIGHT_M[0] and z.max() <= sim.WAND_HEIGHT_M[1]
        assert z.min() < 0.3 and z.max() > 2.0                                            # low and high
        assert np.ptp(markers[..., 0]) > 5.0 and np.ptp(markers[..., 1]) > 3.5             # all over the floor
        direction = wave.direction_world(np.arange(0.0, 20.0, 0.05))
        assert np.allclose(np.linalg.norm(direction, axis=-1), 1.0)
        octants = {tuple(d) for d in (direction > 0).astype(int)}
        assert len(octants) == 8
        assert np.abs(direction[:, 2]).max() > 0.9                                        # near vertical too
        step_m = np.linalg.norm(np.diff(markers, axis=0), axis=-1)
        assert step_m.max() < 0.05                                                        # smooth: < 5 m/s


def test_ground_frame_only_at_first_and_seen_where_it_projects(wand_session):
    truth = pd.read_csv(wand_session.truth)
    n_ground = wand_session.extra["ground_steps"]
    ground = truth[truth["marker"].isin(sim.GROUND_FRAME_NAMES)]
    assert sorted(ground["step"].unique()) == list(range(n_ground))
    assert (ground.groupby("step").size() == 4).all()
    assert (ground["n_views"] >= 2).mean() > 0.8                                          # in view at the start
    rig = load_rig(wand_session.true_rig)
    angles = read_true_angles(wand_session)
    points = sim.ground_frame_m(0.014)
    wand_by_step = _wand_positions(truth)
    recording = Recording(wand_session.recording)
    checked_on = checked_off = 0
    for step in recording.steps(list(rig)):
        for cam_id, frame in step.frames.items():
            cam = rig[cam_id]
            pan, tilt = angles[(cam_id, frame.stamp_ns)][:2]
            uv, seen = cam.sees(points, pan, tilt, margin_px=6.0)
            uv_wand, _ = cam.sees(wand_by_step[step.index], pan, tilt)
            apart = np.array([np.min(np.linalg.norm(np.concatenate([uv_wand, np.delete(uv, i, 0)]) - uv[i], axis=1))
                              > 10.0 for i in range(len(uv))])
            centres = detect_centres(frame.image)
            for i in np.flatnonzero(seen & apart):
                nearest = np.min(np.linalg.norm(centres - uv[i], axis=1), initial=np.inf)
                if step.index < n_ground:
                    assert nearest < 0.5, (step.index, cam_id, i, nearest)
                    checked_on += 1
                else:
                    assert nearest > 3.0, (step.index, cam_id, i, nearest)             # taken away
                    checked_off += 1
    assert checked_on > 0.5 * 4 * N_CAMERAS * n_ground and checked_off > 0


def test_stages_follow_the_wand(wand_session):
    truth = pd.read_csv(wand_session.truth)
    centres = _wand_positions(truth)[:, [0, 2]].mean(axis=1)                              # the wand's middle
    rig = load_rig(wand_session.true_rig)
    angles = pd.read_csv(wand_session.truth_angles)
    inside = []
    for cam in rig:
        rows = angles[angles["camera"] == cam.id].sort_values("step")
        _, seen = cam.sees(centres[:, None, :], rows["pan_rad"].to_numpy(), rows["tilt_rad"].to_numpy())
        inside.append(seen[:, 0].mean())
    assert np.median(inside) > 0.9 and min(inside) > 0.6
    assert wand_session.extra["visible_3plus"] > 0.5


def test_offsets_sweep_the_wand_over_the_image():
    studio = sim.make_studio(SEED, N_CAMERAS)
    wave = sim.WandWave.random(np.random.default_rng([SEED, 21]))
    offsets = sim.AimOffsets.random(N_CAMERAS, np.random.default_rng([SEED, 22]))
    t_ns = sim.EPOCH_NS + np.arange(0, 30 * 10**9, 10**8, dtype=np.int64)
    tracking = sim.WandTracking(studio.nominal_rig, wave, offsets)
    commands = tracking(t_ns)
    t_s = (t_ns - sim.EPOCH_NS) / 1e9
    centres = wave.centre_world(t_s)
    tracked = wave.centre_world(t_s - TRACKING_LATENCY_S)                                  # the tracker is late
    for c, cam in enumerate(studio.nominal_rig):
        pan_rad, tilt_rad = sim.aim(cam, tracked)
        off_rad = np.abs(np.stack([commands[:, 2 * c] - pan_rad, commands[:, 2 * c + 1] - tilt_rad]))
        assert off_rad.max() <= sim.AIM_OFFSET_MAX_RAD + 1e-12
        assert (off_rad.max(axis=1) > 0.9 * sim.AIM_OFFSET_MAX_RAD).all()                  # both joints
        uv, seen = cam.sees(centres[:, None, :], commands[:, 2 * c], commands[:, 2 * c + 1])
        assert seen.mean() > 0.95
        assert np.ptp(uv[seen[:, 0], 0, 0]) > 380 and np.ptp(uv[seen[:, 0], 0, 1]) > 380    # across the image


def test_same_seed_same_files_and_the_studio_of_the_calibration(tmp_path):
    a = sim.simulate_wand(tmp_path / "a", seed=7, fps=10.0, seconds=0.5, n_cameras=2, ground_s=0.2)
    b = sim.simulate_wand(tmp_path / "b", seed=7, fps=10.0, seconds=0.5, n_cameras=2, ground_s=0.2)
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir())
    assert {"wand.mcap", "wand.json", "true_rig.json", "nominal_rig.json", "truth.json", "truth_angles.csv",
            "truth_markers.csv"} <= set(names)
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert a.extra == {**b.extra, "wand_json": a.extra["wand_json"]}
    cal = sim.simulate_calibration(tmp_path / "cal", seed=7, fps=2.0, seconds=2.0, n_cameras=2)
    assert a.true_rig.read_text() == cal.true_rig.read_text()
    assert a.nominal_rig.read_text() == cal.nominal_rig.read_text()
    assert read_truth(a)["cameras"] == read_truth(cal)["cameras"]


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="fps <= 262"):
        sim.simulate_wand(tmp_path, fps=500.0)
    with pytest.raises(ValueError, match="marker diameter"):
        sim.simulate_wand(tmp_path, marker_diameter_m=0.0)
    with pytest.raises(ValueError, match="ground frame"):
        sim.simulate_wand(tmp_path, ground_s=0.0)
    with pytest.raises(ValueError, match="aim offset"):
        sim.simulate_wand(tmp_path, aim_offset_max_rad=1.0)


def _run(*args):
    return CliRunner().invoke(main, ["simulate", *map(str, args)])


def test_cli_and_batch(tmp_path):
    archive = tmp_path / "archive"
    result = _run("wand", archive / "wand", "--fps", "10", "--seconds", "0.3", "--cameras", "1", "--no-background",
                  "--marker-mm", "19")
    assert result.exit_code == 0, result.output
    assert result.output.startswith("wand: ") and "real hardware: blobs, blur, lens, encoders);" in result.output
    facts = json.loads((archive / "wand" / "truth.json").read_text())
    assert facts["kind"] == "wand" and facts["marker_diameter_m"] == 0.019 and not facts["realism"]["background"]
    assert json.loads((archive / "wand" / "wand.json").read_text())["ground_frame_m"]["origin"][2] == 0.0095
    assert _run("wand", tmp_path / "x", "--sweep").exit_code == 2
    assert _run("wand", tmp_path / "x", "--fixed").exit_code == 2
    assert not (tmp_path / "x").exists()
    # told by its wand.json when it has no metadata
    bare = sim.shifted_copy(archive / "wand" / "wand.mcap", tmp_path / "bare.mcap", metadata=False)
    assert session_kind(Recording(bare)) == ("wand", "wand.json attachment")
    # the batch calibrates it as a wand session; one this short (one camera, 0.3 s) fails with the calibration's error
    report = run_batch(archive, tmp_path / "out", jobs=1)
    (row,) = report.sessions
    assert row.kind == "wand" and row.status == "failed" and row.error.startswith("calibrate: ")
    assert "ground frame was never seen" in row.error
    result = CliRunner().invoke(main, ["batch", str(archive), "-o", str(tmp_path / "out2")])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "failed: wand/wand.mcap: calibrate: " in result.output
