"""The simulator at scale (mocaptools.simulation: several subjects, up to 12 cameras) against its truth,
and the reconstruction of its sessions with the true rig."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from mocaptools import simulation as sim
from mocaptools.evaluation import score_markers
from mocaptools.reconstruction import reconstruct
from mocaptools.recording import Recording
from mocaptools.rig import load_rig

FPS, SECONDS, SEED = 100.0, 0.25, 3          # as the shared capture_session, the 1-subject 6-camera reference


@pytest.fixture(scope="module")
def crowd(tmp_path_factory):
    """Three subjects, twelve cameras."""
    return sim.simulate_capture(tmp_path_factory.mktemp("crowd"), seed=SEED, fps=FPS, seconds=SECONDS,
                                n_cameras=12, n_subjects=3)


@pytest.fixture(scope="module")
def crowd6(tmp_path_factory):
    """Three subjects, six cameras."""
    return sim.simulate_capture(tmp_path_factory.mktemp("crowd6"), seed=SEED, fps=FPS, seconds=SECONDS,
                                n_subjects=3)


def _scored(files, tmp_path):
    out = tmp_path / f"{files.recording.parent.name}.csv"
    reconstruct(files.recording, load_rig(files.true_rig), out, workers=1)
    markers, truth = pd.read_csv(out), pd.read_csv(files.truth)
    return markers, truth, score_markers(markers, truth)


def test_a_group_walks_apart_inside_the_studio():
    t_s = np.linspace(0.0, 300.0, 30001)
    for seed in range(4):
        for n in (2, 3):
            walks = sim.subject_walks(seed, n)
            assert len(walks) == n and all(isinstance(w, sim.GroupWalk) for w in walks)
            xy = np.stack([w.floor_xy_m(t_s) for w in walks])
            assert np.all(np.abs(xy) <= np.array(sim.WALK_HALF_M))
            apart = min(np.linalg.norm(xy[i] - xy[j], axis=1).min() for i in range(n) for j in range(i + 1, n))
            assert apart >= 2 * sim.GROUP_RADIUS_M[0] * math.sin(math.pi / n) - 1e-9
            # each its own gait and heading; all walk on
            assert len({w.stride_m for w in walks}) == n
            places = [w.root(t_s[:400]) for w in walks]
            assert all(np.all(np.diff(p.distance_m) > 0) for p in places)
            assert np.ptp(places[0].heading_rad - places[1].heading_rad) > 0.01
    markers_world, normals_world = walks[0].markers(t_s[:50])
    assert markers_world.shape == (50, 33, 3) and np.all(markers_world[..., 2] < 1.8)
    np.testing.assert_allclose(np.linalg.norm(normals_world, axis=-1), 1.0, atol=1e-12)


def test_one_subject_is_the_walk_of_every_earlier_version():
    (walk,) = sim.subject_walks(5, 1)
    assert walk == sim.Walk.random(np.random.default_rng([5, 4]))
    assert sim.marker_names(1) == sim.MARKER_NAMES
    names = sim.marker_names(3)
    assert len(names) == len(set(names)) == 99 and names[33] == "S2_HEAD_TOP" and names[-1] == "S3_R_TOE"
    positions = sim.SubjectsPositions([walk], start_s=2.0)
    t_ns = sim.EPOCH_NS + np.array([0, 4_000_000], dtype=np.int64)
    expected = sim.WalkPositions(walk, 2.0)(t_ns, np.zeros(2, dtype=np.int64))
    np.testing.assert_array_equal(positions(t_ns, np.zeros(2, dtype=np.int64)).points_world, expected.points_world)
    np.testing.assert_array_equal(positions.centre_xy_m(np.array([2.0])), walk.root(np.array([2.0])).floor_xy_m)


def test_twelve_cameras_keep_the_six_of_the_smaller_studio():
    six, twelve = sim.make_studio(4), sim.make_studio(4, n_cameras=12)
    assert [cam.id for cam in twelve.true_rig] == [f"cam{i}" for i in range(1, 13)]
    assert twelve.true_rig.to_dict()["cameras"][:6] == six.true_rig.to_dict()["cameras"]
    assert [hw.to_dict() for hw in twelve.hardware[:6]] == [hw.to_dict() for hw in six.hardware]
    np.testing.assert_array_equal(twelve.control_points_world, six.control_points_world)
    np.testing.assert_array_equal(twelve.glints_world, six.glints_world)
    mounts = sim.stage_mounts(12)
    np.testing.assert_array_equal(mounts[6:, 2], sim.WALL_MOUNT_M)
    assert min(np.linalg.norm(mounts[i] - mounts[j]) for i in range(12) for j in range(i)) > 2.0
    for cam in twelve.nominal_rig:                   # every camera looks at the room's middle at home
        _, seen = cam.sees(np.array([[0.0, 0.0, 0.9]]), np.array(0.0), np.array(0.0), 100.0)
        assert seen[0]


def test_bad_numbers_of_subjects_and_cameras(tmp_path):
    for n in (0, 4):
        with pytest.raises(ValueError, match="1 to 3 subjects"):
            sim.subject_walks(0, n)
        with pytest.raises(ValueError, match="1 to 3 subjects"):
            sim.simulate_capture(tmp_path / "x", seconds=0.01, n_subjects=n)
    for n in (0, 13):
        with pytest.raises(ValueError, match="1 to 12 cameras"):
            sim.make_studio(0, n_cameras=n)
    assert not (tmp_path / "x").exists()


def test_a_crowd_session_matches_its_truth(crowd):
    truth = pd.read_csv(crowd.truth)
    names = sim.marker_names(3)
    assert truth["marker"].tolist() == list(names) * crowd.n_steps
    assert truth["n_views"].between(0, 12).all() and (truth["n_views"] >= 3).mean() > 0.8
    for s in (1, 2, 3):                                # the tracked cameras see every subject
        assert (truth.loc[truth["marker"].str.startswith(f"S{s}_"), "n_views"] >= 3).mean() > 0.7
    recording = Recording(crowd.recording)
    assert sorted(recording.cameras, key=lambda c: int(c[3:])) == [f"cam{i}" for i in range(1, 13)]
    assert [cam.id for cam in load_rig(crowd.true_rig)] == [f"cam{i}" for i in range(1, 13)]
    assert crowd.n_frames == 12 * crowd.n_steps == len(pd.read_csv(crowd.truth_angles))
    facts = json.loads(crowd.truth_json.read_text())
    assert facts["n_subjects"] == 3 and len(facts["marker_reflectivity"]) == 99 and len(facts["cameras"]) == 12
    assert crowd.extra["n_subjects"] == 3
    # the subjects' pelvises (midway between the hips' markers) stay apart
    steps = truth.pivot_table(index="step", columns="marker", values=["x", "y"])
    pelvis = [np.stack([(steps[(a, f"S{s}_L_ASIS")] + steps[(a, f"S{s}_R_PSIS")]) / 2 for a in ("x", "y")], axis=1)
              for s in (1, 2, 3)]
    assert min(np.linalg.norm(pelvis[i] - pelvis[j], axis=1).min() for i in range(3) for j in range(i)) > 1.2


def test_one_subject_sessions_keep_their_truth(capture_session):
    facts = json.loads(capture_session.truth_json.read_text())
    assert "n_subjects" not in facts and len(facts["marker_reflectivity"]) == 33
    assert capture_session.extra["n_subjects"] == 1


def test_the_crowd_is_reconstructed_as_well_as_one_subject(crowd, crowd6, capture_session, tmp_path):
    _, _, alone = _scored(capture_session, tmp_path)
    for files in (crowd, crowd6):
        markers, truth, score = _scored(files, tmp_path)
        assert score.recall >= alone.recall - 0.01 and score.recall >= 0.97, files.recording
        assert score.rmse_mm <= 0.6
        # no ghosts of wrongly matched markers: a ghost is a glint of the room (a reflection the
        # static filter keeps when it is seen only part of the session, or too noisily, as alone)
        ghost = ~_found(truth, markers)
        glints_world = np.array(json.loads(files.truth_json.read_text())["glints_world"])
        to_glint_m = np.linalg.norm(markers[["x", "y", "z"]].to_numpy()[:, None] - glints_world, axis=2)
        at_glint = to_glint_m.min(axis=1) < 0.03
        assert np.count_nonzero(ghost & ~at_glint) <= 0.002 * len(markers)
        assert score.ghost_fraction <= alone.ghost_fraction + np.mean(ghost & at_glint) + 0.002
        # every subject's markers are found, not just some subjects'
        found = _found(markers, truth)
        for s in (1, 2, 3):
            mine = truth["marker"].str.startswith(f"S{s}_") & (truth["n_views"] >= 3)
            assert found[mine].mean() >= 0.95, (files.recording, s)


def _found(markers, truth, radius_m=0.01):
    """Whether a point of ``markers`` lies within ``radius_m`` of each row of ``truth``, at the nearest
    time step (either table may be the reconstruction or the truth)."""
    from scipy.spatial import cKDTree

    times = np.sort(truth["time_ns"].unique())
    step = np.abs(markers["time_ns"].to_numpy()[:, None] - times[None, :]).argmin(axis=1)
    found = np.zeros(len(truth), dtype=bool)
    for k, t in enumerate(times):
        points = markers.loc[step == k, ["x", "y", "z"]].to_numpy()
        rows = np.flatnonzero(truth["time_ns"].to_numpy() == t)
        if len(points):
            distance, _ = cKDTree(points).query(truth.iloc[rows][["x", "y", "z"]].to_numpy())
            found[rows] = distance <= radius_m
    return found
