"""Static reflections: found in calibration sessions, left out of reconstructions."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from mocaptools.calibration import FrameBlobs
from mocaptools.cli import main
from mocaptools.errors import RigError
from mocaptools.evaluation import score_markers
from mocaptools.reconstruction import match_steps, reconstruct
from mocaptools.reflections import (REFLECTIONS_KEY, StaticFilter, StaticReflection, _clusters,
                                    blobs_off_control_points, find_static_reflections, rig_reflections,
                                    with_reflections)
from mocaptools.rig import Rig, load_rig
from mocaptools.simulation import calibration_grid, make_studio, simulate_capture
from mocaptools.triangulation.views import CameraDetections, StepDetections
from mocaptools.tracking import link_tracks

T0_NS = 1_700_000_000_000_000_000


# -- finding them -------------------------------------------------------------------------

def held_poses_session(rig, glints_world, rng, *, n_poses=24, frames_per_pose=5, fps=20.0, noise_px=0.05,
                       spurious_per_frame=0.3):
    """A calibration-like session of the true rig: every stage holds the poses of a grid; the
    blobs left to explain are the glints' projections (with noise), one-off spurious blobs at
    random and, in the first camera, a hot pixel (fixed in the image)."""
    pan_grid, tilt_grid = calibration_grid(n_poses)
    n = len(pan_grid) * frames_per_pose
    stamps = T0_NS + np.round(np.arange(n) * 1e9 / fps).astype(np.int64)
    blobs = {}
    for c, cam in enumerate(rig):
        offset = rng.uniform(-0.05, 0.05, 2)
        pan = np.repeat(pan_grid * 0.98 + offset[0], frames_per_pose) + rng.normal(0, 2e-5, n)
        tilt = np.repeat(tilt_grid * 0.98 + offset[1], frames_per_pose) + rng.normal(0, 2e-5, n)
        # the readings whose angles are these (the encoder model of a rig without one is the identity)
        uv, seen = cam.sees(glints_world, *cam.joint_angles(pan, tilt), margin_px=-3.0)
        hot = rng.uniform([0, 0], [cam.width - 1, cam.height - 1])
        frames = []
        for f in range(n):
            b = uv[f][seen[f]] + rng.normal(0, noise_px, (int(seen[f].sum()), 2))
            k = rng.poisson(spurious_per_frame)
            b = np.concatenate([b, rng.uniform([0, 0], [cam.width - 1, cam.height - 1], (k, 2))])
            if c == 0:
                b = np.concatenate([b, hot[None] + rng.normal(0, 0.03, (1, 2))])
            frames.append(b[rng.permutation(len(b))])
        skew = int(rng.integers(-20_000, 20_000))
        blobs[cam.id] = FrameBlobs(cam.id, pan, tilt, frames, stamps_ns=stamps + skew + rng.integers(-2000, 2000, n))
    return blobs, {cam_id: b.uv_px for cam_id, b in blobs.items()}


def ideal_rig(seed=3):
    from mocaptools.simulation import Realism

    return make_studio(seed, realism=Realism.ideal()).true_rig


def room_glints(rng, n):
    """Lamps on the walls, fittings under the ceiling, things on stands in the room."""
    walls = [[rng.choice([-4.9, 4.9]), rng.uniform(-3.5, 3.5), rng.uniform(1.0, 2.8)] for _ in range(n // 3)]
    ceiling = [[rng.uniform(-4.5, 4.5), rng.uniform(-3.5, 3.5), rng.uniform(2.6, 2.9)] for _ in range(n // 3)]
    stands = [[rng.uniform(-3, 3), rng.uniform(-2.5, 2.5), rng.uniform(0.3, 2.0)] for _ in range(n - 2 * (n // 3))]
    return np.array(walls + ceiling + stands)


def test_reflections_are_found_where_they_are_and_nothing_else(rng):
    rig = ideal_rig()
    glints = room_glints(rng, 20)
    blobs, unmatched = held_poses_session(rig, glints, rng)
    found = find_static_reflections(rig, blobs, unmatched)
    position = np.array([r.position_world for r in found])
    error = np.linalg.norm(position[:, None, :] - glints[None], axis=2)
    assert error.min(axis=1).max() < 1e-3          # every reflection found is a glint, within 1 mm
    assert error.min(axis=0).max() < 1e-3          # every glint is found
    assert len(found) == len(glints)
    assert all(r.radius_m >= 0.03 and len(r.cameras) >= 2 and r.n_observations >= 5 for r in found)


def test_spurious_blobs_and_hot_pixels_are_not_reflections(rng):
    """One-off blobs anywhere (a dozen per frame of the whole session) and a hot pixel."""
    rig = ideal_rig()
    blobs, unmatched = held_poses_session(rig, np.zeros((0, 3)), rng, spurious_per_frame=12.0)
    assert find_static_reflections(rig, blobs, unmatched) == []


def test_blobs_off_control_points_leave_out_the_control_points(rng, studio):
    rig = studio.true_rig
    glints = room_glints(rng, 6)
    blobs, _ = held_poses_session(rig, np.concatenate([glints, studio.control_points_world]), rng,
                                  spurious_per_frame=0.0)
    left = blobs_off_control_points(rig, blobs, studio.control_points_world)
    found = find_static_reflections(rig, blobs, left)
    position = np.array([r.position_world for r in found])
    assert len(found) == len(glints)
    assert np.linalg.norm(position[:, None, :] - glints[None], axis=2).min(axis=1).max() < 1e-3
    # the blobs of the control points, left in, would be "reflections" too
    assert len(find_static_reflections(rig, blobs, {k: b.uv_px for k, b in blobs.items()})) > len(glints)
    # ... unless the control points are named
    named = find_static_reflections(rig, blobs, {k: b.uv_px for k, b in blobs.items()},
                                    control_points_world=studio.control_points_world)
    assert len(named) == len(glints)


def test_the_rig_key_round_trips_and_bad_entries_name_the_key(tmp_path, studio):
    reflections = [StaticReflection([1.0, -2.0, 2.5], 0.04, 120, ("cam1", "cam3")),
                   StaticReflection([0.25, 0.5, 2.875])]
    path = tmp_path / "rig.json"
    with_reflections(studio.true_rig, reflections).save(path)
    data = json.loads(path.read_text())
    assert data[REFLECTIONS_KEY][0] == {"position": [1.0, -2.0, 2.5], "radius_m": 0.04, "observations": 120,
                                        "cameras": ["cam1", "cam3"]}
    back = rig_reflections(load_rig(path))
    assert [r.to_dict() for r in back] == [r.to_dict() for r in reflections]
    assert rig_reflections(studio.true_rig) == []
    for bad, key in (({"position": [1, 2]}, ".position"), ({"position": [0, 0, "x"]}, ".position"),
                     ({"position": [0, 0, 1], "radius_m": -1}, ".radius_m"),
                     ({"position": [0, 0, 1], "cameras": "cam1"}, ".cameras"), ("lamp", "")):
        data[REFLECTIONS_KEY] = [bad]
        path.write_text(json.dumps(data))
        with pytest.raises(RigError, match=rf"{path}: key 'static_reflections\[0\]{key}': expected"):
            rig_reflections(load_rig(path))
    data[REFLECTIONS_KEY] = {"position": [0, 0, 1]}
    path.write_text(json.dumps(data))
    with pytest.raises(RigError, match=f"{path}: key 'static_reflections': expected a list"):
        rig_reflections(load_rig(path))


# -- leaving them out ---------------------------------------------------------------------

def still_subject_session(rig, rng, *, fps=50.0, seconds=12.0, noise_px=0.05):
    """Projections of a fixed reflection and of a subject who walks in, stands still (swaying by
    millimetres) from 2 s to 9 s, and walks out; the cameras at home. The reflection is hidden
    twice (its track breaks); the subject's foot marker, planted still, is hidden at 4 s and
    7 s, so one of its tracks lies wholly inside the stand."""
    t = np.arange(int(seconds * fps)) / fps
    reflection = np.array([0.8, -0.6, 2.4])
    stand = np.array([0.0, 0.3, 0.0])
    walk = np.where(t < 2.0, t - 2.0, np.where(t > 9.0, t - 9.0, 0.0))       # metres along x
    sway = 0.003 * np.sin(2 * np.pi * 0.3 * t) * ((t >= 2.0) & (t <= 9.0))
    body = np.stack([stand + [w + s, 0.0, h] for w, s in zip(walk, sway) for h in (1.0, 1.5)]).reshape(len(t), 2, 3)
    foot = np.stack([stand + [w, 0.1, 0.02] for w in walk])
    points = np.concatenate([reflection[None, None].repeat(len(t), 0), body, foot[:, None]], axis=1)
    shown = np.ones(points.shape[:2], bool)
    shown[(t > 3.0) & (t < 3.4), 0] = False          # hidden for longer than a track waits
    shown[(t > 8.0) & (t < 8.4), 0] = False
    shown[((t > 4.0) & (t < 4.4)) | ((t > 7.0) & (t < 7.4)), 3] = False
    steps = []
    for k, tk in enumerate(t):
        entry = []
        for cam in rig:
            uv, seen = cam.sees(points[k][shown[k]], 0.0, 0.0)
            entry.append(CameraDetections(cam, 0.0, 0.0, uv[seen] + rng.normal(0, noise_px, (int(seen.sum()), 2))))
        steps.append(StepDetections(T0_NS + int(round(tk * 1e9)), tuple(entry)))
    return steps, points, shown


def tracked(steps, rig) -> pd.DataFrame:
    piece = match_steps(steps, rig)
    rows = pd.DataFrame({"time_ns": piece.stamps_ns[piece.step], "frame": piece.step,
                         "x": piece.markers_world[:, 0], "y": piece.markers_world[:, 1],
                         "z": piece.markers_world[:, 2],
                         "n_views": piece.n_views, "residual_px": piece.residual_px})
    return link_tracks(rows)


def filtered(rows, span_ns, reflections=(), keep_static=False, chunk=500):
    with StaticFilter(reflections, keep_static=keep_static) as static:
        for start in range(0, len(rows), chunk):
            static.add(rows.iloc[start:start + chunk])
        return pd.concat(list(static.rows(span_ns)), ignore_index=True), static


def nearest_point(rows, points, shown):
    """Index of the true point nearest each row, and its distance."""
    xyz = rows[["x", "y", "z"]].to_numpy()
    frames = rows["frame"].to_numpy()
    d = np.linalg.norm(xyz[:, None, :] - points[frames], axis=2)
    d[~shown[frames]] = np.inf
    return d.argmin(axis=1), d.min(axis=1)


def test_a_reflection_in_view_all_session_is_static_and_a_subject_standing_still_is_not():
    rig = ideal_rig()
    steps, points, shown = still_subject_session(rig, np.random.default_rng(5))
    rows = tracked(steps, rig)
    which, distance = nearest_point(rows, points, shown)
    assert distance.max() < 0.003
    # the foot's track between its two hidings is wholly inside the stand, and still
    foot = rows[which == 3]
    inside = foot.groupby("track")["frame"].agg(["min", "max"])
    assert ((inside["min"] >= 220) & (inside["max"] <= 350)).any()     # frames at 50 fps
    span_ns = steps[-1].stamp_ns - steps[0].stamp_ns
    kept, static = filtered(rows, span_ns, keep_static=True)
    pd.testing.assert_frame_equal(kept.drop(columns="static"), rows[kept.columns.drop("static")],
                                  check_dtype=False)
    np.testing.assert_array_equal(kept["static"], which == 0)        # the reflection, and only it
    assert static.n_static_tracks == rows[which == 0]["track"].nunique() >= 3
    out, static = filtered(rows, span_ns)
    assert not out["static"].any() and len(out) == int((which != 0).sum())
    assert sorted(out["track"].unique()) == list(range(out["track"].nunique()))    # renumbered, no gaps
    assert static.n_tracks == out["track"].nunique() and static.n_points == len(out)
    np.testing.assert_allclose(out[["x", "y", "z"]], rows[which != 0][["x", "y", "z"]])


def test_a_subject_standing_still_for_nearly_the_whole_capture_is_static_only_then():
    """The rule: a place held still over 80 % of the session (or 10 s) is static; the
    same stand in a session twice as long is not."""
    rig = ideal_rig()
    steps, points, shown = still_subject_session(rig, np.random.default_rng(6))
    rows = tracked(steps, rig)
    which, _ = nearest_point(rows, points, shown)
    foot = rows[which == 3].groupby("track")["time_ns"].agg(["min", "max"])
    inside = foot[(foot["min"] >= steps[0].stamp_ns + 4.39e9) & (foot["max"] <= steps[0].stamp_ns + 7.01e9)]
    assert len(inside) == 1
    still_ns = int(inside["max"].iloc[0] - inside["min"].iloc[0])
    span_ns = steps[-1].stamp_ns - steps[0].stamp_ns
    out, _ = filtered(rows, span_ns, keep_static=True)
    assert not out["static"].to_numpy()[which != 0].any()
    out, _ = filtered(rows, int(still_ns / 0.81), keep_static=True)
    flagged = out["static"].to_numpy()
    np.testing.assert_array_equal(flagged[which != 0], rows["track"].isin(inside.index).to_numpy()[which != 0])


def test_rows_near_a_known_reflection_are_static_even_for_a_moment():
    rig = ideal_rig()
    steps, points, shown = still_subject_session(rig, np.random.default_rng(7), seconds=4.0)
    rows = tracked(steps, rig)
    which, _ = nearest_point(rows, points, shown)
    span_ns = steps[-1].stamp_ns - steps[0].stamp_ns
    lamp = StaticReflection(points[0, 0] + [0.004, -0.003, 0.002], radius_m=0.03)
    # the reflection is seen for a third of the session only: no longer "all session"
    short = rows[(which != 0) | (rows["frame"] < 70)]
    out, _ = filtered(short, span_ns, keep_static=True)
    assert not out["static"][which[short.index] == 0].all()
    out, _ = filtered(short, span_ns, reflections=[lamp], keep_static=True)
    np.testing.assert_array_equal(out["static"], which[short.index] == 0)
    # a marker walking through a reflection's radius loses those rows only, not its track
    far = StaticReflection(points[50, 1], radius_m=0.03)
    out, static = filtered(rows, span_ns, reflections=[lamp, far])
    passing = np.linalg.norm(rows[["x", "y", "z"]].to_numpy() - far.position_world, axis=1) <= 0.03
    assert 1 <= passing.sum() <= 4
    expected = rows[(which != 0) & ~passing]
    assert static.n_static_rows == int((which == 0).sum() + passing.sum())
    np.testing.assert_allclose(out[["x", "y", "z"]], expected[["x", "y", "z"]])
    assert out["track"].nunique() == expected["track"].nunique()


# -- on realistic sessions ------------------------------------------------------------------

@pytest.fixture(scope="module")
def realistic_capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("reflections_capture")
    return simulate_capture(out, seed=3, fps=100.0, seconds=0.5)


@pytest.fixture(scope="module")
def calibrated_rig(calibration_session, tmp_path_factory):
    from mocaptools.calibration import calibrate_recording

    path = tmp_path_factory.mktemp("reflections_rig") / "rig.json"
    calibrate_recording(calibration_session.recording, workers=2).rig.save(path)
    return path


def glints_of(session) -> np.ndarray:
    return np.array(json.loads((session.recording.parent / "truth.json").read_text())["glints_world"])


def near_glint(rows: pd.DataFrame, glints: np.ndarray, radius_m: float = 0.02) -> np.ndarray:
    xyz = rows[["x", "y", "z"]].to_numpy()
    return np.linalg.norm(xyz[:, None, :] - glints[None], axis=2).min(axis=1) < radius_m


def test_calibration_finds_the_glints_of_a_realistic_session(calibrated_rig, calibration_session):
    glints = glints_of(calibration_session)
    found = rig_reflections(load_rig(calibrated_rig))
    error = np.linalg.norm(np.array([r.position_world for r in found])[:, None] - glints[None], axis=2)
    assert error.min(axis=1).max() < 0.015          # each within 15 mm of a glint (the fitted rig's error)
    assert len(found) >= len(glints) - 1 and len(np.unique(error.argmin(axis=1))) == len(found)


def test_realistic_capture_reconstructs_no_reflection_by_default(calibrated_rig, realistic_capture, tmp_path):
    glints = glints_of(realistic_capture)
    truth = pd.read_csv(realistic_capture.truth)
    runner = CliRunner()
    outputs = {}
    for keep in (False, True):
        out = tmp_path / f"m{int(keep)}.csv"
        result = runner.invoke(main, ["reconstruct", str(realistic_capture.recording), "--rig", str(calibrated_rig),
                                      "-o", str(out)] + (["--keep-static"] if keep else []))
        assert result.exit_code == 0, result.output
        assert "rows of static reflections " + ("flagged" if keep else "left out") in result.output
        outputs[keep] = pd.read_csv(out)
    default, kept = outputs[False], outputs[True]
    assert not near_glint(default, glints).any() and not default["static"].any()
    near = near_glint(kept, glints)
    assert near.mean() > 0.05                        # reflections are a good part of what is seen
    assert kept["static"][near].all() and near_glint(kept[kept["static"]], glints, 0.04).all()
    rest = kept[~kept["static"]].reset_index(drop=True)
    columns = ["time_ns", "frame", "x", "y", "z", "n_views", "residual_px"]
    pd.testing.assert_frame_equal(rest[columns], default[columns])
    score = score_markers(default, truth)
    assert score.recall >= 0.97 and score.ghost_fraction <= 0.005


def test_the_true_rig_holds_the_glints_as_its_reflections(realistic_capture, tmp_path):
    """The simulator's true rig holds every value a rig file can: its reflections are the glints, and
    with them a reconstruction leaves the glints out as one with a calibrated rig does."""
    rig = load_rig(realistic_capture.true_rig)
    glints = glints_of(realistic_capture)
    known = rig_reflections(rig)
    assert len(glints) > 0 and len(known) == len(glints)
    np.testing.assert_array_equal(np.array([r.position_world for r in known]), np.round(glints, 6))
    assert not rig_reflections(load_rig(realistic_capture.nominal_rig))
    out = tmp_path / "m.csv"
    summary = reconstruct(realistic_capture.recording, rig, out, keep_static=True)
    rows = pd.read_csv(out)
    assert summary.n_static == int(rows["static"].sum()) > 0
    assert rows["static"][near_glint(rows, glints)].all()
    score = score_markers(rows, pd.read_csv(realistic_capture.truth))
    assert score.recall >= 0.97 and score.ghost_fraction <= 0.005


def test_points_that_stay_put_all_capture_are_flagged_without_known_reflections(realistic_capture, tmp_path):
    """A rig that knows no reflection: what the capture holds still throughout is flagged,
    and it is glints, not the subject."""
    true_rig = load_rig(realistic_capture.true_rig)
    rig = Rig(true_rig.cameras, {k: v for k, v in true_rig.extra.items() if k != REFLECTIONS_KEY}, true_rig.source)
    assert rig_reflections(rig) == []
    out = tmp_path / "m.csv"
    summary = reconstruct(realistic_capture.recording, rig, out, keep_static=True)
    rows = pd.read_csv(out)
    assert summary.n_static == int(rows["static"].sum()) > 0
    assert near_glint(rows[rows["static"]], glints_of(realistic_capture)).all()


def test_a_bad_reflections_key_is_an_input_error(realistic_capture, tmp_path):
    data = json.loads(realistic_capture.true_rig.read_text())
    data[REFLECTIONS_KEY] = [{"position": [0, 0]}]
    (tmp_path / "rig.json").write_text(json.dumps(data))
    result = CliRunner().invoke(main, ["reconstruct", str(realistic_capture.recording), "--rig",
                                       str(tmp_path / "rig.json"), "-o", str(tmp_path / "m.csv")])
    assert result.exit_code == 1 and "static_reflections[0].position" in result.output
    assert not (tmp_path / "m.csv").exists()


def test_static_rows_are_points_of_their_own_in_c3d(realistic_capture, calibrated_rig, tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    out = tmp_path / "m.c3d"
    reconstruct(realistic_capture.recording, load_rig(calibrated_rig), out, keep_static=True)
    labels = list(ezc3d.c3d(str(out))["parameters"]["POINT"]["LABELS"]["value"])
    assert any(label.startswith("S") for label in labels) and any(label.startswith("T") for label in labels)
    reconstruct(realistic_capture.recording, load_rig(calibrated_rig), out)
    labels = list(ezc3d.c3d(str(out))["parameters"]["POINT"]["LABELS"]["value"])
    assert all(label.startswith("T") for label in labels)
    assert labels == [f"T{k:04d}" for k in range(len(labels))]



def _scipy_clusters(points, radius_m, min_size):
    """The groups as scipy makes them: its k-d tree's pairs, its graph's components."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(radius_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points)))
    label = connected_components(graph, directed=False)[1]
    sizes = np.bincount(label)
    big = np.flatnonzero(sizes >= min_size)
    big = big[np.lexsort((big, -sizes[big]))]
    return [np.flatnonzero(label == k) for k in big]


def test_groups_of_points_are_scipys_groups_in_the_same_order():
    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(1, 300))
        points = rng.normal(size=(n, 3)) * rng.choice([0.01, 0.1, 1.0])
        if trial % 3 == 0:          # dense clumps, as a reflection's points are
            points = np.repeat(rng.normal(size=(n // 40 + 1, 3)), 40, axis=0)[:n] + rng.normal(size=(n, 3)) * 0.003
        if trial % 5 == 0:          # on a grid: distances equal to the radius, and equal sizes
            points = np.round(points, 2)
        radius_m, min_size = float(rng.choice([0.005, 0.02, 0.1])), int(rng.integers(1, 4))
        ours, theirs = _clusters(points, radius_m, min_size), _scipy_clusters(points, radius_m, min_size)
        assert len(ours) == len(theirs) and all(np.array_equal(a, b) for a, b in zip(ours, theirs)), trial
    # chains, their points numbered in any order, and two chains side by side
    for order in (np.arange(3000), np.arange(3000)[::-1], rng.permutation(3000)):
        points = np.zeros((3000, 3))
        points[order, 0] = np.arange(3000) * 0.015
        points[order[1500:], 1] = 0.5
        ours, theirs = _clusters(points, 0.02, 1), _scipy_clusters(points, 0.02, 1)
        assert len(ours) == 2 and all(np.array_equal(a, b) for a, b in zip(ours, theirs))
    # points too far apart for the grid's keys take scipy's way: the same groups
    far = np.array([[0.0, 0, 0], [1e8, 0, 0], [0, 1e8, -1e8], [0.01, 0, 0], [1e8, 0.015, 0]])
    assert [list(g) for g in _clusters(far, 0.02, 1)] == [[0, 3], [1, 4], [2]]
    assert _clusters(np.zeros((0, 3)), 0.02, 1) == []


def test_near_a_reflection_is_within_the_radius_of_the_nearest():
    reflections = [StaticReflection([0, 0, 0], 0.05), StaticReflection([0.06, 0, 0], 0.01),
                   StaticReflection([1, 1, 1], 0.03)]
    points = np.array([[0.02, 0, 0],       # within the first
                       [0.04, 0, 0],       # within the first's radius, but the second is nearer: not near
                       [0.055, 0, 0],      # within the second
                       [1, 1, 1.029],      # within the third
                       [1, 1, 1.031],
                       [5, 5, 5]])
    with StaticFilter(reflections) as f:
        np.testing.assert_array_equal(f.near(points), [True, False, True, True, False, False])
    with StaticFilter() as f:
        assert f.near(points).tolist() == [False] * 6 and f.near(np.zeros((0, 3))).shape == (0,)
