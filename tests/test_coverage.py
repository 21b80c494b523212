import itertools
import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from mocaptools import coverage as cov
from mocaptools.cli import main
from mocaptools.errors import MocapError
from mocaptools.recording import Recording
from mocaptools.reflections import StaticReflection, with_reflections
from mocaptools.rig import load_rig
from mocaptools.simulation import simulate_capture


def _brute_force(points):
    best = None
    candidates = []
    for a, b in itertools.combinations(points, 2):
        candidates.append(cov._circle_two(a, b))
    for a, b, c in itertools.combinations(points, 3):
        three = cov._circle_three(a, b, c)
        if three is not None:
            candidates.append(three)
    for cx, cy, r in candidates:
        if np.all(np.hypot(points[:, 0] - cx, points[:, 1] - cy) <= r * (1 + 1e-9) + 1e-12):
            if best is None or r < best[2]:
                best = (cx, cy, r)
    return best


@pytest.mark.parametrize("seed", range(25))
def test_circle_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(int(rng.integers(2, 14)), 2)) * rng.uniform(0.1, 5)
    circle = cov.smallest_enclosing_circle(points, seed=seed)
    cx, cy, r = _brute_force(points)
    assert circle.radius_m == pytest.approx(r, rel=1e-9, abs=1e-12)
    assert np.hypot(circle.center[0] - cx, circle.center[1] - cy) < 1e-7 * max(r, 1)
    assert np.all(np.hypot(points[:, 0] - circle.center[0], points[:, 1] - circle.center[1]) <= circle.radius_m * (1 + 1e-9))


def test_circle_edge_cases():
    assert cov.smallest_enclosing_circle(np.array([[1.0, 2.0]])).radius_m == 0.0
    line = np.column_stack([np.linspace(0, 4, 50), np.zeros(50)])
    c = cov.smallest_enclosing_circle(line)
    assert c.radius_m == pytest.approx(2.0) and c.center == pytest.approx((2.0, 0.0))
    big = np.random.default_rng(1).uniform(-3, 3, (20000, 2))
    assert cov.smallest_enclosing_circle(big).radius_m <= math.hypot(3, 3) + 1e-9
    with pytest.raises(MocapError, match="no points"):
        cov.smallest_enclosing_circle(np.zeros((0, 2)))


def test_area_stats_of_a_square():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41)), axis=-1).reshape(-1, 2)
    stats = cov.area_stats(g)
    assert stats.hull_area_m2 == pytest.approx(1.0)
    assert stats.circle.area_m2 == pytest.approx(math.pi / 2)
    assert 1.0 <= stats.cell_area_m2 <= 1.21 + 1e-9
    with_stray = np.vstack([g, [[9.0, 9.0]]])
    assert cov.area_stats(with_stray).circle.radius_m > 5
    assert cov.area_stats(with_stray, trim=0.01).circle.radius_m == pytest.approx(math.sqrt(0.5), rel=0.05)


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    """A tracked and a fixed capture of the same walk: 8 s at 10 fps."""
    base = tmp_path_factory.mktemp("walks")
    tracked = simulate_capture(base / "tracked", seed=5, fps=10.0, seconds=8.0)
    fixed = simulate_capture(base / "fixed", seed=5, fps=10.0, seconds=8.0, fixed=True)
    return tracked, fixed


@pytest.fixture(scope="module")
def known_rig(walks, tmp_path_factory):
    """The walks' true rig with the room's glints as its known static reflections, as a
    calibration of the studio gives it: without them, the glints that the tracked cameras
    see only part of the time would be reconstructed as markers and widen the circle."""
    tracked, _ = walks
    glints = json.loads(tracked.truth_json.read_text())["glints_world"]
    assert glints                                                    # the studio has some to leave out
    path = tmp_path_factory.mktemp("rig") / "rig.json"
    with_reflections(load_rig(tracked.true_rig), [StaticReflection(g) for g in glints]).save(path)
    return path


def _truth_ratio(truth_tracked, truth_fixed):
    t = truth_tracked[truth_tracked["n_views"] >= 3][["x", "y"]].to_numpy()
    f = truth_fixed[truth_fixed["n_views"] >= 3][["x", "y"]].to_numpy()
    return _enclosing_area(t) / _enclosing_area(f)


def test_ratio_with_a_fixed_recording_matches_the_truth(walks, known_rig, tmp_path):
    tracked, fixed = walks
    out = tmp_path / "coverage.json"
    fig = tmp_path / "fig3.png"
    result = CliRunner().invoke(main, ["coverage", str(tracked.recording), "--rig", str(known_rig),
                                       "--fixed", str(fixed.recording), "-o", str(out), "--figure", str(fig)])
    assert result.exit_code == 0, result.output
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and fig.stat().st_size > 20_000
    report = json.loads(out.read_text())
    assert set(report) >= {"ratio", "min_views", "tracked", "fixed"}
    assert set(report["tracked"]) >= {"area_m2", "center", "radius_m", "n_points"}
    expected = _truth_ratio(pd.read_csv(tracked.truth), pd.read_csv(fixed.truth))
    assert expected > 1.3                                            # tracking covers more floor
    assert report["ratio"] == pytest.approx(expected, rel=0.05)


def _enclosing_area(xy):
    """The area of the smallest circle around the points, by brute force over their hull's
    vertices (the circle is fixed by two or three of them), written here independently."""
    from scipy.spatial import ConvexHull

    hull = xy[ConvexHull(xy).vertices]
    candidates = [((a + b) / 2, np.hypot(*(a - b)) / 2) for a, b in itertools.combinations(hull, 2)]
    for a, b, c in itertools.combinations(hull, 3):
        d = 2 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]))
        if abs(d) > 1e-12:
            sa, sb, sc = a @ a, b @ b, c @ c
            centre = np.array([sa * (b[1] - c[1]) + sb * (c[1] - a[1]) + sc * (a[1] - b[1]),
                               sa * (c[0] - b[0]) + sb * (a[0] - c[0]) + sc * (b[0] - a[0])]) / d
            candidates.append((centre, np.hypot(*(a - centre))))
    radius = min(r for centre, r in candidates if np.all(np.hypot(*(hull - centre).T) <= r * (1 + 1e-9) + 1e-12))
    return math.pi * radius ** 2


def _views_at(rig, markers_world, angles):
    """How many of the rig's cameras, held at ``angles`` (id -> (pan, tilt)), see each point:
    in front of the camera, inside its lens's field and its image (computed here from the
    camera's pose and projection)."""
    views = np.zeros(len(markers_world), int)
    for cam in rig:
        pan, tilt = angles[cam.id]
        R_world_cam, t_world_cam = cam.world_from_cam(pan, tilt)
        points_cam = (markers_world - t_world_cam) @ R_world_cam
        uv = cam.project(markers_world, pan, tilt)
        with np.errstate(invalid="ignore", divide="ignore"):
            inside = ((points_cam[:, 2] > 0) & (np.hypot(points_cam[:, 0], points_cam[:, 1]) / points_cam[:, 2]
                                                 < cam.field_radius())
                      & (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5)
                      & (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5))
        views += inside
    return views


def test_counterfactual_ratio_matches_the_truth(walks, known_rig, tmp_path):
    """Without a fixed recording, the ratio against cameras held at their median angles
    equals the one the truth gives: the true markers, the true angles' medians, views and
    circles computed in the test. With 5 views (6 cameras held at their medians see every
    marker 3 of them saw, but lose the edges of the floor that 5 saw)."""
    tracked, _ = walks
    rig = load_rig(known_rig)
    report = cov.coverage(tracked.recording, rig, min_views=5)
    truth = pd.read_csv(tracked.truth)
    seen = truth[truth["n_views"] >= 5][["x", "y", "z"]].to_numpy()
    true_angles = pd.read_csv(tracked.truth_angles).groupby("camera")[["pan_rad", "tilt_rad"]].median()
    angles = {cam: (row.pan_rad, row.tilt_rad) for cam, row in true_angles.iterrows()}
    kept = _views_at(rig, seen, angles) >= 5
    tracked_m2, fixed_m2 = _enclosing_area(seen[:, :2]), _enclosing_area(seen[kept, :2])
    assert fixed_m2 < 0.85 * tracked_m2                              # cameras held still lose floor
    assert report["tracked"]["area_m2"] == pytest.approx(tracked_m2, rel=0.05)
    assert report["fixed"]["area_m2"] == pytest.approx(fixed_m2, rel=0.05)
    assert report["ratio"] == pytest.approx(tracked_m2 / fixed_m2, rel=0.05)
    assert report["fixed"]["n_points"] <= report["tracked"]["n_points"]
    assert report["fixed_mode"].startswith("counterfactual")


def test_markers_file_and_errors(walks, tmp_path):
    tracked, _ = walks
    runner = CliRunner()
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    result = runner.invoke(main, ["coverage", str(tracked.recording), "--rig", str(tracked.true_rig),
                                  "--markers", str(bad), "-o", str(tmp_path / "c.json")])
    assert result.exit_code == 1 and "missing" in result.output and not (tmp_path / "c.json").exists()


# ----------------------------------------------------------------------------- the markers behind a report


def test_reconstructed_on_the_fly_equals_from_the_markers_file_with_one_opening(walks, known_rig, tmp_path,
                                                                                 monkeypatch):
    """Coverage without --markers counts exactly the markers `mocap reconstruct` writes: the
    same report, to the last bit, as from its markers.csv; the recording is opened once and
    each of its joint messages decoded once (the reconstruction's reading gives the joint
    states), no markers file is written on the way."""
    import mocaptools.recording
    from mocaptools.reconstruction import reconstruct

    tracked, _ = walks
    rig = load_rig(known_rig)
    markers = tmp_path / "markers.csv"
    reconstruct(tracked.recording, rig, markers, workers=1)
    from_file = cov.coverage(tracked.recording, rig, markers_path=markers, workers=1)
    opened, decoded = [], []
    init = mocaptools.recording.Recording.__init__
    decode = mocaptools.recording.decode_joint_state

    def counting(self, path, **options):
        opened.append(path)
        init(self, path, **options)

    def counting_decode(*args):
        decoded.append(args[-1])
        return decode(*args)

    def no_file(*args, **kwargs):
        raise AssertionError("coverage wrote a markers file")

    monkeypatch.setattr(mocaptools.recording, "decode_joint_state", counting_decode)
    plain = Recording(tracked.recording)
    plain.joint_states(), plain.joint_commands()
    n_joint_messages, decoded[:] = len(decoded), []
    monkeypatch.setattr(mocaptools.recording.Recording, "__init__", counting)
    monkeypatch.setattr("mocaptools.markerfiles.open_points_writer", no_file)
    on_the_fly = cov.coverage(tracked.recording, rig, workers=1)
    assert json.dumps(on_the_fly) == json.dumps(from_file)
    assert opened == [tracked.recording]
    assert len(decoded) == n_joint_messages


def test_collector_keeps_measured_markers_seen_often_enough():
    from mocaptools.points import PointTable

    n_views = np.array([2, 3, 4, 3, 5, 0])
    table = PointTable(time_ns=np.arange(6), markers_world=np.arange(18, dtype=float).reshape(6, 3) * 0.1234567891,
                       n_views=n_views, filled=np.array([0, 0, 0, 1, 0, 1], bool),
                       static=np.array([0, 0, 0, 0, 1, 0], bool))
    collector = cov.MarkerCollector(min_views=3)
    collector.add(table)
    collector.add(PointTable(np.zeros(0, np.int64), np.zeros((0, 3)), n_views=np.zeros(0, np.int64)))
    kept = collector.markers()
    np.testing.assert_array_equal(kept.n_views, [3, 4])
    np.testing.assert_array_equal(kept.markers_world, np.round(table.markers_world[[1, 2]], 6))
    np.testing.assert_array_equal(kept.floor_xy, kept.markers_world[:, :2])
    unknown = cov.MarkerCollector(min_views=3)
    unknown.add(PointTable(time_ns=np.arange(2), markers_world=np.ones((2, 3))))
    assert unknown.markers().n_views is None and len(unknown.markers().markers_world) == 2


def test_coverage_of_gathered_markers_equals_coverage_of_files(walks, known_rig, tmp_path):
    """What a batch does with one reading of each session: collect the markers as the
    reconstruction writes them, then the report of them."""
    from mocaptools.recording import Recording
    from mocaptools.reconstruction import reconstruct

    tracked, fixed = walks
    rig = load_rig(known_rig)
    gathered = {}
    for name, session in (("tracked", tracked), ("fixed", fixed)):
        collector = cov.MarkerCollector(min_views=3)
        reconstruct(Recording(session.recording), rig, tmp_path / f"{name}.csv", workers=1, on_points=collector.add)
        gathered[name] = collector.markers()
    expected = cov.coverage(tracked.recording, rig, markers_path=tmp_path / "tracked.csv",
                            fixed_markers_path=tmp_path / "fixed.csv", trim=0.01)
    points = cov.coverage_of(gathered["tracked"], rig, fixed=gathered["fixed"], trim=0.01, source="walk")
    assert json.dumps(points.report) == json.dumps(expected)
    angles = cov.median_angles(Recording(tracked.recording).joint_states(), rig)
    counterfactual = cov.coverage_of(gathered["tracked"], rig, angles=angles, source="walk")
    assert json.dumps(counterfactual.report) == json.dumps(
        cov.coverage(tracked.recording, rig, markers_path=tmp_path / "tracked.csv"))
    with pytest.raises(MocapError, match="need the recording's joint states"):
        cov.coverage_of(gathered["tracked"], rig, source="walk")
    with pytest.raises(MocapError, match=r"^walk: no measured points"):
        cov.coverage_of(cov.CoverageMarkers(np.zeros((0, 3))), rig, angles=angles, source="walk")


@pytest.mark.parametrize("text, match", [
    ("time_ns,x,y,z\n1.5,0,0,0\n", r"line 2: column 'time_ns': expected an integer"),
    ("time_ns,x,y,z\n10,0,0,0\n5,0,0,0\n", r"line 3: expected rows in time order"),
    ("time_ns,x,y,z,n_views\n10,0,0,0,3.5\n", r"line 2: column 'n_views': expected an integer"),
])
def test_markers_files_follow_the_rules_of_every_reader(walks, tmp_path, text, match):
    """The rules of `mocap export`'s markers (mocaptools.points.MarkersFile) hold for coverage."""
    tracked, _ = walks
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    result = CliRunner().invoke(main, ["coverage", str(tracked.recording), "--rig", str(tracked.true_rig),
                                       "--markers", str(bad), "-o", str(tmp_path / "c.json")])
    assert result.exit_code == 1 and not (tmp_path / "c.json").exists()
    assert str(bad) in result.output
    assert re.search(match, result.output), result.output
