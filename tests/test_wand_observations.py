"""The observations of a wand calibration (mocaptools.wand.observations), on a short simulated session
against its truth: the nominal cameras turned by the ground frame's voted offset, the ground frame's
markers matched, the step it was taken away at, the steps used, the wand's poses triangulated with the
true rig, and the observations' point indices."""

import json

import numpy as np
import pandas as pd
import pytest

from mocaptools import simulation as sim
from mocaptools.calibration.correspondences import FrameBlobs, Matches, collect_blobs
from mocaptools.recording import Recording
from mocaptools.rig import load_rig
from mocaptools.wand import load_wand
from mocaptools.wand.bundle import WandPoses
from mocaptools.wand.finding import WandSightings, find_wand, frame_steps
from mocaptools.wand.observations import (GROUND_GATE_PX, concat_matches, find_ground, ground_until,
                                          predicted_matches, sighting_matches, triangulate_poses, voted_camera,
                                          wand_steps)

FPS = 25.0
GROUND_S = 0.8


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A short wand session (3 cameras, 2 s at 25 fps, the ground frame for 0.8 s): its files, blobs, rigs,
    wand file, steps, and by camera each frame's step and true markers and angles."""
    files = sim.simulate_wand(tmp_path_factory.mktemp("wand"), seed=1, fps=FPS, seconds=2.0, n_cameras=3,
                              ground_s=GROUND_S)
    nominal = load_rig(files.nominal_rig)
    frames = collect_blobs(Recording(files.recording), nominal, workers=1)
    spec = load_wand(files.extra["wand_json"])
    markers = pd.read_csv(files.truth)
    by_step = {s: g.set_index("marker") for s, g in markers.groupby("step")}
    wand = np.stack([by_step[s].loc[list(sim.WAND_MARKER_NAMES), ["x", "y", "z"]].to_numpy()
                     for s in sorted(by_step)])
    angles = pd.read_csv(files.truth_angles)
    truth = {}
    for cam_id, fb in frames.items():
        rows = angles[angles["camera"] == cam_id].set_index("stamp_ns").loc[fb.stamps_ns]
        truth[cam_id] = dict(step=rows["step"].to_numpy(), pan_rad=rows["pan_rad"].to_numpy(),
                             tilt_rad=rows["tilt_rad"].to_numpy())
    step_ns, step_of = frame_steps(frames)
    return dict(files=files, nominal=nominal, true=load_rig(files.true_rig), frames=frames, spec=spec, wand=wand,
                truth=truth, step_ns=step_ns, step_of=step_of, facts=json.loads(files.truth_json.read_text()))


@pytest.fixture(scope="module")
def grounds(session):
    """By camera, the nominal camera turned by the vote, its votes and the ground frame's matches."""
    out = {}
    for cam in session["nominal"]:
        voted, votes = voted_camera(cam, session["frames"][cam.id], session["spec"].ground_world)
        out[cam.id] = (voted, votes, find_ground(voted, session["frames"][cam.id], session["spec"].ground_world,
                                                 GROUND_GATE_PX))
    return out


@pytest.fixture(scope="module")
def sightings(session, grounds):
    """By camera, the wand's sightings, the ground frame's blobs (as matched) left out."""
    out = {}
    for cam_id, fb in session["frames"].items():
        m = grounds[cam_id][2]
        exclude: dict = {}
        for f, b in zip(m.frame, m.blob):
            exclude.setdefault(int(f), set()).add(int(b))
        out[cam_id] = find_wand(fb, session["spec"].middle_ratios, exclude)
    return out


def _true_ground_px(session, cam_id: str) -> np.ndarray:
    """(n_frames, k, 2): the ground frame's true projections in each frame of ``cam_id``."""
    cam, tr = session["true"][cam_id], session["truth"][cam_id]
    return cam.project(session["spec"].ground_world, tr["pan_rad"], tr["tilt_rad"])


def _ground_frames(session, cam_id: str) -> np.ndarray:
    """Which frames of ``cam_id`` the ground frame lay there in."""
    return session["truth"][cam_id]["step"] < session["facts"]["wand"]["ground_steps"]


# -- the ground frame -------------------------------------------------------------------------

def test_the_voted_camera_predicts_the_ground_frame_where_it_is(session, grounds):
    for cam in session["nominal"]:
        fb = session["frames"][cam.id]
        voted, votes, _ = grounds[cam.id]
        on = _ground_frames(session, cam.id)
        assert votes >= 20, cam.id
        true_px = _true_ground_px(session, cam.id)[on]
        error = {}
        for name, c in (("nominal", cam), ("voted", voted)):
            pan_rad, tilt_rad = c.joint_angles(*fb.readings_at(int(c.joint_time_offset_ns)))
            predicted = c.project(session["spec"].ground_world, pan_rad, tilt_rad)[on]
            error[name] = float(np.nanmedian(np.linalg.norm(predicted - true_px, axis=2)))
        assert error["voted"] < 0.5 * GROUND_GATE_PX, (cam.id, error)
        assert error["voted"] < 0.5 * error["nominal"], (cam.id, error)
        # only the home pose's rotation turned
        changed = {k for k, v in voted.to_dict().items() if v != cam.to_dict()[k]}
        assert changed == {"R_world_cam_home"}, changed


def test_no_ground_frame_no_vote(session):
    cam = session["nominal"]["cam1"]
    fb = session["frames"]["cam1"]
    later = np.flatnonzero(~_ground_frames(session, "cam1"))[3:]
    without = FrameBlobs(fb.camera, fb.pan_rad[later], fb.tilt_rad[later], [fb.uv_px[f] for f in later],
                         fb.stamps_ns[later], fb.joints, fb.offset_ns)
    far = session["spec"].ground_world + np.array([0.0, 0.0, 50.0])        # nowhere near the blobs
    voted, votes = voted_camera(cam, without, far)
    assert votes < 20 and voted.to_dict() == cam.to_dict()


def test_find_ground_matches_the_true_markers(session, grounds):
    k = len(session["spec"].ground_world)
    for cam_id, (voted, _, m) in grounds.items():
        on = _ground_frames(session, cam_id)
        true_px = _true_ground_px(session, cam_id)
        assert len(m) >= 0.5 * k * on.sum(), cam_id
        assert set(m.point.tolist()) <= set(range(k))
        miss = np.linalg.norm(m.uv_px - true_px[m.frame, m.point], axis=1)
        # matched in the frames it lay there in (a blob passing near its place later, rarely), each blob on
        # its own marker
        assert np.mean(on[m.frame]) >= 0.95, cam_id
        assert np.mean(miss[on[m.frame]] < 0.5) >= 0.98, (cam_id, np.sort(miss)[-5:])
        fb = session["frames"][cam_id]
        assert np.array_equal(m.uv_px, np.array([fb.uv_px[f][b] for f, b in zip(m.frame, m.blob)]))
        # only before a frame
        cut = int(np.flatnonzero(on)[len(np.flatnonzero(on)) // 2])
        early = find_ground(voted, fb, session["spec"].ground_world, GROUND_GATE_PX, before_frame=cut)
        assert len(early) and early.frame.max() < cut
        assert set(zip(early.frame, early.point)) == {(f, p) for f, p in zip(m.frame, m.point) if f < cut}


def test_ground_until_is_the_step_the_ground_frame_was_taken_away_at(session, grounds):
    step_ns, step_of = session["step_ns"], session["step_of"]
    ground = {c: g[2] for c, g in grounds.items()}
    until = ground_until(step_of, ground, len(step_ns), step_ns)
    true_until = int(np.searchsorted(step_ns, session["facts"]["wand"]["ground_until_ns"]))
    assert true_until == session["facts"]["wand"]["ground_steps"] == int(GROUND_S * FPS)
    assert abs(until - true_until) <= 3, (until, true_until)
    # never seen: 0; seen to the end: every step
    empty = {c: m.subset(np.zeros(len(m), bool)) for c, m in ground.items()}
    assert ground_until(step_of, empty, len(step_ns), step_ns) == 0
    n = len(step_ns)
    everywhere = {c: Matches(np.repeat(np.arange(len(step_of[c])), 2), np.tile([0, 1], len(step_of[c])),
                             np.zeros((2 * len(step_of[c]), 2)), np.zeros(2 * len(step_of[c])),
                             np.zeros(2 * len(step_of[c]))) for c in ground}
    assert ground_until(step_of, everywhere, n, step_ns) == n


# -- the steps and the wand's poses -----------------------------------------------------------

def _sightings(frames: list) -> WandSightings:
    frames = np.asarray(frames, dtype=int)
    m = len(frames)
    return WandSightings(frames, np.tile([0, 1, 2], (m, 1)), np.zeros((m, 3, 2)) + frames[:, None, None], 0)


def test_wand_steps_are_those_two_cameras_saw_spread_evenly():
    step_of = {"a": np.arange(10), "b": np.arange(10), "c": np.arange(2, 12)}     # c's frame 0 is step 2
    seen = {"a": _sightings([0, 1, 2, 5, 7]), "b": _sightings([1, 2, 3, 7, 9]), "c": _sightings([1, 3, 4, 9])}
    # steps: a {0,1,2,5,7}, b {1,2,3,7,9}, c {3,5,6,11}
    assert wand_steps(seen, step_of, 12, 100).tolist() == [1, 2, 3, 5, 7]
    assert wand_steps(seen, step_of, 12, 100, min_views=3).tolist() == []
    assert wand_steps(seen, step_of, 12, 100, min_views=1).tolist() == [0, 1, 2, 3, 5, 6, 7, 9, 11]
    spread = wand_steps(seen, step_of, 12, 3, min_views=1)
    assert spread.tolist() == [0, 5, 11]                                    # first, middle, last
    assert len(wand_steps(seen, step_of, 12, 4, min_views=1)) == 4


def test_triangulate_poses_with_the_true_rig_gives_the_true_wand(session, sightings):
    step_of = session["step_of"]
    steps = wand_steps(sightings, step_of, len(session["step_ns"]), 10_000)
    assert len(steps) >= 0.8 * len(session["step_ns"])
    spec = session["spec"]
    poses = triangulate_poses({c.id: c for c in session["true"]}, session["frames"], sightings, step_of, steps,
                              spec.along_m, spec.ground_world)
    assert isinstance(poses, WandPoses) and poses.n_steps == len(steps)
    assert np.allclose(poses.along_m, spec.along_m) and np.allclose(poses.ground_world, spec.ground_world)
    assert np.allclose(np.linalg.norm(poses.direction_world, axis=1), 1.0)
    wand = session["wand"][steps]
    error_m = np.linalg.norm(poses.markers_world() - wand, axis=2)
    assert np.median(error_m) < 1e-3 and np.percentile(error_m, 95) < 1.5e-3, np.percentile(error_m, [50, 95, 100])
    true_direction = (wand[:, -1] - wand[:, 0]) / np.linalg.norm(wand[:, -1] - wand[:, 0], axis=1)[:, None]
    assert np.degrees(np.arccos(np.clip(np.sum(poses.direction_world * true_direction, axis=1), -1, 1))).max() < 0.3
    # the nominal rig's: off by centimetres
    start = triangulate_poses({c.id: c for c in session["nominal"]}, session["frames"], sightings, step_of, steps,
                              spec.along_m, spec.ground_world)
    off_m = np.median(np.linalg.norm(start.markers_world() - wand, axis=2))
    assert off_m > 10 * np.median(error_m)


# -- the observations -------------------------------------------------------------------------

def test_sighting_matches_name_the_fits_points(session, sightings):
    step_of = session["step_of"]
    all_steps = wand_steps(sightings, step_of, len(session["step_ns"]), 10_000)
    steps = all_steps[::2]                                                # every other step used
    for cam_id, s in sightings.items():
        fb = session["frames"][cam_id]
        m = sighting_matches(s, fb, step_of[cam_id], steps)
        used = np.isin(step_of[cam_id][s.frame], steps)
        assert len(m) == 3 * used.sum() > 0
        step_index, marker = m.point // 3, m.point % 3
        assert np.array_equal(steps[step_index], step_of[cam_id][m.frame])
        assert np.array_equal(marker, np.tile([0, 1, 2], used.sum()))
        assert np.array_equal(m.uv_px, s.uv_px[used].reshape(-1, 2))
        assert np.array_equal(m.blob, s.blobs[used].ravel())
        assert np.array_equal(m.pan_rad, fb.pan_rad[m.frame]) and np.array_equal(m.tilt_rad, fb.tilt_rad[m.frame])
        # the point's truth is where the blob is
        cam, tr = session["true"][cam_id], session["truth"][cam_id]
        truth_at = session["wand"][steps[step_index], marker]
        true_px = cam.project(truth_at[:, None, :], tr["pan_rad"][m.frame], tr["tilt_rad"][m.frame])[:, 0]
        assert np.mean(np.linalg.norm(true_px - m.uv_px, axis=1) < 0.5) >= 0.98
    empty = sighting_matches(_sightings([]), session["frames"]["cam1"], step_of["cam1"], steps)
    assert len(empty) == 0


def test_predicted_matches_find_the_markers_of_the_poses(session, sightings):
    step_of = session["step_of"]
    steps = wand_steps(sightings, step_of, len(session["step_ns"]), 10_000)[1::3]
    wand = session["wand"][steps]
    direction = (wand[:, -1] - wand[:, 0]) / np.linalg.norm(wand[:, -1] - wand[:, 0], axis=1)[:, None]
    poses = WandPoses(wand[:, 0], direction, session["spec"].along_m, session["spec"].ground_world)
    assert np.allclose(poses.markers_world(), wand, atol=1e-9)
    for cam in session["true"]:
        fb = session["frames"][cam.id]
        m = predicted_matches(cam, fb, step_of[cam.id], steps, poses, 1.5)
        assert len(m) > 0.8 * 3 * np.isin(step_of[cam.id], steps).sum()
        step_index, marker = m.point // 3, m.point % 3
        assert np.array_equal(steps[step_index], step_of[cam.id][m.frame])
        tr = session["truth"][cam.id]
        true_px = cam.project(wand[step_index, marker][:, None, :], tr["pan_rad"][m.frame],
                              tr["tilt_rad"][m.frame])[:, 0]
        assert np.mean(np.linalg.norm(true_px - m.uv_px, axis=1) < 0.5) >= 0.98
        assert np.array_equal(m.uv_px, np.array([fb.uv_px[f][b] for f, b in zip(m.frame, m.blob)]))
        # the same rows as the sightings of those steps, where both have them
        s = sighting_matches(sightings[cam.id], fb, step_of[cam.id], steps)
        both = set(zip(s.frame, s.point)) & set(zip(m.frame, m.point))
        assert len(both) >= 0.9 * len(s)
        blob_s = dict(zip(zip(s.frame, s.point), s.blob))
        blob_m = dict(zip(zip(m.frame, m.point), m.blob))
        assert all(blob_s[k] == blob_m[k] for k in both)


def test_concat_matches_keeps_the_rows_in_order():
    a = Matches(np.array([0, 1]), np.array([3, 4]), np.ones((2, 2)), np.zeros(2), np.ones(2), np.array([5, 6]))
    b = Matches(np.array([2]), np.array([7]), np.full((1, 2), 2.0), np.zeros(1), np.ones(1))      # no blobs
    empty = a.subset(np.zeros(2, bool))
    both = concat_matches([a, empty, b])
    assert both.frame.tolist() == [0, 1, 2] and both.point.tolist() == [3, 4, 7]
    assert both.blob.tolist() == [5, 6, -1] and both.uv_px.tolist() == [[1, 1], [1, 1], [2, 2]]
    none = concat_matches([])
    assert len(none) == 0 and none.uv_px.shape == (0, 2) and none.blob.shape == (0,)
    assert len(concat_matches([empty])) == 0
