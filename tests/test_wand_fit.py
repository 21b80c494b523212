"""The wand calibration end to end (mocaptools.wand.fit, mocaptools.wand.calibrate_wand_recording) on one
short realistic simulated wand session (6 cameras, 4 s at 25 fps, seed 0) against its truth: every
camera near the true one, the encoders' time offsets and gains, the wand's length measured, the world
frame (the true wand reconstructed with the fitted rig), the report and the rig file.

The bounds are those a 4 s session supports (about two to three times what the fit achieves on it);
the accuracy targets of a 60 s session are the benchmark's."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from mocaptools import simulation as sim
from mocaptools.calibration import model_error_px
from mocaptools.calibration.report import CalibrationResult
from mocaptools.recording import Recording
from mocaptools.rig import Rig, load_rig
from mocaptools.wand import MAX_STEPS, WandReport, calibrate_wand, calibrate_wand_recording, load_wand

SECONDS, FPS = 4.0, 25.0


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return sim.simulate_wand(tmp_path_factory.mktemp("wand"), seed=0, fps=FPS, seconds=SECONDS)


@pytest.fixture(scope="module")
def result(session) -> CalibrationResult:
    """The calibration with the defaults (the rig and the wand from the recording's attachments)."""
    return calibrate_wand_recording(session.recording)


@pytest.fixture(scope="module")
def capped(session) -> CalibrationResult:
    """A calibration with fewer steps than the session has and the 8-term lens (given files)."""
    return calibrate_wand_recording(session.recording, session.nominal_rig, session.extra["wand_json"],
                                    max_steps=60, lens_terms=8, static_reflections=False)


@pytest.fixture(scope="module")
def truth(session) -> dict:
    facts = json.loads(session.truth_json.read_text())
    markers = pd.read_csv(session.truth)
    wand = np.stack([g.set_index("marker").loc[list(sim.WAND_MARKER_NAMES), ["x", "y", "z"]].to_numpy()
                     for _, g in markers.groupby("step")])
    return dict(facts=facts, wand=wand, angles=pd.read_csv(session.truth_angles), rig=load_rig(session.true_rig),
                nominal=load_rig(session.nominal_rig), joints=Recording(session.recording).joint_states())


def _readings(joints: dict, cam, stamps_ns: np.ndarray) -> tuple:
    """The raw readings of ``cam``'s joints at ``stamps_ns`` plus its encoders' time offset."""
    t_ns = (stamps_ns + cam.joint_time_offset_ns).astype(float)
    return tuple(np.interp(t_ns, joints[j].t_ns.astype(float), joints[j].position) for j in (cam.pan_joint,
                                                                                                 cam.tilt_joint))


def _reconstruct(rig: Rig, truth: dict) -> np.ndarray:
    """The wand's markers (n_steps, 3, 3) triangulated with ``rig`` from their true projections at the
    recorded readings (NaN where fewer than two cameras see one)."""
    wand = truth["wand"]
    A = np.zeros(wand.shape + (3,))
    b = np.zeros(wand.shape)
    views = np.zeros(wand.shape[:2], int)
    for true_cam in truth["rig"]:
        rows = truth["angles"][truth["angles"]["camera"] == true_cam.id].sort_values("step")
        steps, stamps = rows["step"].to_numpy(), rows["stamp_ns"].to_numpy()
        uv, seen = true_cam.sees(wand[steps], *true_cam.joint_angles(*_readings(truth["joints"], true_cam, stamps)))
        cam = rig[true_cam.id]
        origin, rays = cam.rays_world(uv, *cam.joint_angles(*_readings(truth["joints"], cam, stamps)))
        P = np.eye(3) - rays[..., :, None] * rays[..., None, :]                  # (m, 3, 3, 3)
        P[~seen] = 0.0
        np.add.at(A, steps, P)
        np.add.at(b, steps, np.einsum("mjik,mk->mji", P, origin))
        np.add.at(views, steps, seen.astype(int))
    out = np.full(wand.shape, np.nan)
    ok = views >= 2
    out[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return out


def _rigid(points: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, float]:
    """The shift (3,) of the centroid and the turn (deg) of the rigid motion that best takes ``reference``
    onto ``points``."""
    pc, qc = points.mean(axis=0), reference.mean(axis=0)
    U, _, Vt = np.linalg.svd((points - pc).T @ (reference - qc))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return pc - qc, math.degrees(Rotation.from_matrix(Vt.T @ D @ U.T).magnitude())


def _flat(value, path: str = "") -> dict:
    """A JSON document as {path: leaf}."""
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in _flat(item, f"{path}/{key}").items()}
    if isinstance(value, list):
        return {k: v for i, item in enumerate(value) for k, v in _flat(item, f"{path}[{i}]").items()}
    return {path: value}


def _assert_same(loaded: dict, written: dict) -> None:
    """Two rig documents alike: the same keys and values, floats to 1e-14."""
    loaded, written = _flat(loaded), _flat(written)
    assert loaded.keys() == written.keys()
    for key, value in written.items():
        if isinstance(value, float):
            assert math.isclose(loaded[key], value, rel_tol=1e-14, abs_tol=1e-15), key
        else:
            assert loaded[key] == value, key


def _visited(truth: dict, cam_id: str) -> tuple:
    rows = truth["angles"][truth["angles"]["camera"] == cam_id]
    return (rows["pan_rad"].min(), rows["pan_rad"].max()), (rows["tilt_rad"].min(), rows["tilt_rad"].max())


# -- the cameras ----------------------------------------------------------------------------

def test_every_camera_is_near_the_true_one(result, truth):
    assert result.uncalibrated == {} and set(result.fits) == {c.id for c in truth["rig"]}
    whole, nominal = [], []
    for true_cam in truth["rig"]:
        fitted = result.rig[true_cam.id]
        pan_range, tilt_range = _visited(truth, true_cam.id)
        visited = model_error_px(true_cam, fitted, n=5000, pan_range=pan_range, tilt_range=tilt_range)
        # where the session took the stage: about 0.06-0.23 px
        assert np.median(visited) < 0.5, (true_cam.id, np.median(visited))
        assert np.percentile(visited, 99) < 3.0, (true_cam.id, np.percentile(visited, 99))
        # over the joints' whole range (extrapolated; about 0.15-1.9 px)
        whole.append(np.median(model_error_px(true_cam, fitted, n=5000)))
        nominal.append(np.median(model_error_px(true_cam, truth["nominal"][true_cam.id], n=2000)))
        assert result.fits[true_cam.id].rms_px < 0.1
    assert max(whole) < 4.0 and np.median(whole) < 1.5, np.round(whole, 3)
    assert min(nominal) > 5.0                                         # the start was far off


def test_the_encoders_time_offsets_and_gains(result, truth):
    offset_ms, gain, gain_nominal = [], [], []
    for true_cam in truth["rig"]:
        fitted = result.rig[true_cam.id]
        assert result.fits[true_cam.id].model["time_offset"] == "fitted"
        offset_ms.append(abs(fitted.joint_time_offset_ns - true_cam.joint_time_offset_ns) * 1e-6)
        gain.extend(np.abs(np.subtract(fitted.joint_scale, true_cam.joint_scale)))
        gain_nominal.extend(np.abs(np.subtract(truth["nominal"][true_cam.id].joint_scale, true_cam.joint_scale)))
    # true offsets of 0.5-2.9 ms from a nominal 0; fitted within about 0.08-0.38 ms
    assert max(offset_ms) < 0.8 and np.median(offset_ms) < 0.25, np.round(offset_ms, 3)
    # gains off by 1-3e-3 in the nominal rig; fitted within about 3e-4 (at most 5.5e-3, a short tilt sweep)
    assert np.median(gain) < 1e-3 < np.median(gain_nominal), (np.median(gain), np.median(gain_nominal))
    assert max(gain) < 1.1e-2, np.round(gain, 5)


def test_the_wand_length_and_the_world_frame(result, truth):
    report = result.wand
    assert isinstance(report, WandReport)
    assert report.length_m == pytest.approx(0.5, abs=1e-12)
    assert abs(report.measured_mean_m - 0.5) < 0.1e-3, report.measured_mean_m
    assert report.measured_std_m < 0.35e-3 and report.measured_steps >= 80, report
    # the true wand reconstructed with the fitted rig: the world frame and the scale are the truth's
    fitted = _reconstruct(result.rig, truth)
    ok = np.isfinite(fitted[..., 0]).all(axis=1)
    assert ok.mean() > 0.9
    error_m = np.linalg.norm(fitted[ok] - truth["wand"][ok], axis=2)
    assert np.median(error_m) < 0.5e-3 and np.percentile(error_m, 95) < 1.5e-3, np.percentile(error_m, [50, 95])
    shift_m, turn_deg = _rigid(fitted[ok].reshape(-1, 3), truth["wand"][ok].reshape(-1, 3))
    assert np.linalg.norm(shift_m) < 0.8e-3 and turn_deg < 0.05, (shift_m, turn_deg)
    length_m = np.linalg.norm(fitted[ok, -1] - fitted[ok, 0], axis=1)
    assert abs(length_m.mean() - 0.5) < 0.05e-3 and length_m.std() < 0.1e-3
    # the nominal rig's, for scale: centimetres off
    start = _reconstruct(truth["nominal"], truth)
    assert np.nanmedian(np.linalg.norm(start - truth["wand"], axis=2)) > 10e-3
    # the cameras' home positions: within millimetres, centred on the truth's
    home = np.array([result.rig[c.id].stage.t_world_cam_home - c.stage.t_world_cam_home for c in truth["rig"]])
    home_nominal = np.array([truth["nominal"][c.id].stage.t_world_cam_home - c.stage.t_world_cam_home
                             for c in truth["rig"]])
    assert np.median(np.linalg.norm(home, axis=1)) < 8e-3 < np.median(np.linalg.norm(home_nominal, axis=1))
    assert np.linalg.norm(home.mean(axis=0)) < 6e-3


def test_the_ground_frame_is_found_until_it_was_taken_away(result, truth):
    report = result.wand
    true_until_s = (truth["facts"]["wand"]["ground_until_ns"] - sim.EPOCH_NS) * 1e-9
    assert abs(report.ground_until_s - true_until_s) < 0.2, (report.ground_until_s, true_until_s)
    assert report.ground_observations > 0.5 * 4 * len(truth["rig"]) * truth["facts"]["wand"]["ground_steps"]
    assert report.ground_rms_px < 0.1
    assert report.steps <= report.steps_seen <= int(SECONDS * FPS) and report.steps >= 80


# -- the report and the rig file ------------------------------------------------------------

def test_the_rig_holds_the_report(result, session):
    calibration = result.rig.extra["calibration"]
    assert calibration["method"] == "wand" and calibration["recording"] == str(session.recording)
    wand = calibration["wand"]
    assert set(wand) == {"length_mm", "measured_length_mm", "steps_used", "steps_seen", "ground_frame"}
    assert wand["length_mm"] == 500.0
    assert set(wand["measured_length_mm"]) == {"mean", "std", "steps"}
    assert wand["measured_length_mm"]["mean"] == pytest.approx(result.wand.measured_mean_m * 1e3, abs=1e-4)
    assert wand["measured_length_mm"]["steps"] == result.wand.measured_steps
    assert wand["steps_used"] == result.wand.steps and wand["steps_seen"] == result.wand.steps_seen
    assert set(wand["ground_frame"]) == {"observations", "rms_px", "seen_until_s"}
    assert wand["ground_frame"]["observations"] == result.wand.ground_observations
    stages = result.wand.stage_s                                  # printed, not in the file: they vary
    assert {"detection", "finding", "coarse", "matching", "model", "adjustment"} <= set(stages)
    assert all(v >= 0 for v in stages.values())
    assert "static_reflections" in result.rig.extra
    assert json.loads(json.dumps(result.rig.extra, allow_nan=False)) == result.rig.extra    # plain JSON
    for cam in result.rig:
        assert cam.extra["calibration"]["method"] == "wand", cam.id
    lines = result.wand.lines()
    assert len(lines) == 2 and lines[0].startswith("wand: 500.00 mm long") and "ground frame" in lines[1]
    assert result.stages_line().startswith("stages: detection ") and result.stage_s is result.wand.stage_s


def test_the_written_rig_loads_back(result, tmp_path):
    path = tmp_path / "rig.json"
    result.rig.save(path)
    again = load_rig(path)
    # the same, up to the last bit of the axes' directions (made unit on loading)
    _assert_same(again.to_dict(), result.rig.to_dict())
    _assert_same(Rig.from_json(result.rig.to_json()).to_dict(), result.rig.to_dict())
    points = np.array([[1.0, 0.5, 1.2], [-0.5, 1.0, 0.4]])
    for cam in result.rig:
        assert np.allclose(again[cam.id].project(points, 0.1, -0.05), cam.project(points, 0.1, -0.05), atol=1e-9)


def test_the_given_files_and_the_cap_on_steps(capped, truth):
    assert capped.wand.steps == 60 < MAX_STEPS
    assert all(len(capped.rig[c.id].intrinsics.dist) == 8 for c in truth["rig"])
    assert "static_reflections" not in capped.rig.extra
    # fewer steps, yet the rig reconstructs the true wand
    fitted = _reconstruct(capped.rig, truth)
    ok = np.isfinite(fitted[..., 0]).all(axis=1)
    length_m = np.linalg.norm(fitted[ok, -1] - fitted[ok, 0], axis=1)
    assert abs(length_m.mean() - 0.5) < 0.1e-3 and length_m.std() < 0.2e-3
    assert np.median(np.linalg.norm(fitted[ok] - truth["wand"][ok], axis=2)) < 1e-3


def test_steps_seen_counts_the_steps_beyond_the_cap(capped, result):
    assert capped.wand.steps_seen == result.wand.steps_seen > capped.wand.steps


def test_the_measured_length_with_an_eight_term_lens(capped):
    assert abs(capped.wand.measured_mean_m - 0.5) < 0.1e-3 and capped.wand.measured_std_m < 0.35e-3


def test_the_rigs_report_is_the_results(result):
    assert result.rig.extra["calibration"]["wand"] == result.wand.to_json()


def test_bad_options_are_refused(session):
    recording = Recording(session.recording)
    with pytest.raises(ValueError, match="lens_terms"):
        calibrate_wand(recording, load_rig(session.nominal_rig), load_wand(session.extra["wand_json"]),
                       lens_terms=7)
