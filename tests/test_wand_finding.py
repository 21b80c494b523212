"""Finding the wand (mocaptools.wand.finding): the candidate sets of one frame among clutter, in the
wand's order; what is refused (other spacings, off the line, too short, seen end-on, crowded frames); the
time steps of the cameras' frames; the wand's sightings in a simulated session against its truth; the
confirmation by the frames either side; the markers a camera predicts."""

import numpy as np
import pandas as pd
import pytest

from mocaptools import simulation as sim
from mocaptools.calibration.correspondences import FrameBlobs, collect_blobs
from mocaptools.recording import Recording
from mocaptools.rig import load_rig
from mocaptools.wand import load_wand
from mocaptools.wand.finding import (MAX_BLOBS, MAX_DEPTH_RATIO, MIN_IMAGE_LENGTH_PX, find_wand, frame_steps,
                                     predict_wand, wand_candidates)

RATIOS = (sim.WAND_M[1:-1, 0] - sim.WAND_M[0, 0]) / (sim.WAND_M[-1, 0] - sim.WAND_M[0, 0])   # [0.24]
WIDTH, HEIGHT = 512, 528


def _rows(candidates: np.ndarray) -> set:
    return {tuple(int(i) for i in row) for row in candidates}


def _pinhole_px(points_cam: np.ndarray, f_px: float = 600.0) -> np.ndarray:
    """An ideal pinhole (no lens) centred in the image: (..., 3) camera frame -> (..., 2) pixels."""
    return f_px * points_cam[..., :2] / points_cam[..., 2:] + np.array([WIDTH / 2, HEIGHT / 2])


def _segment(first_cam, last_cam) -> np.ndarray:
    """The wand's markers (3, 3), camera frame, at their fractions of the segment ``first_cam`` - ``last_cam``."""
    first_cam, last_cam = np.asarray(first_cam, float), np.asarray(last_cam, float)
    fractions = np.concatenate([[0.0], RATIOS, [1.0]])
    return first_cam + fractions[:, None] * (last_cam - first_cam)


def _with_clutter(uv_wand: np.ndarray, n_clutter: int, rng: np.random.Generator):
    """The wand's blobs shuffled among uniform clutter; the blobs and where the wand's markers went."""
    clutter = rng.uniform([0, 0], [WIDTH, HEIGHT], (n_clutter, 2))
    blobs = np.concatenate([uv_wand, clutter])
    order = rng.permutation(len(blobs))
    where = np.argsort(order)[:len(uv_wand)]             # blob index of each wand marker
    return blobs[order], tuple(int(i) for i in where)


# -- one frame --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def studio_views():
    """The wand as the true cameras of a simulated studio see it, aimed near its centre: (uv (3, 2), depth
    ratio of its ends) of every view whose markers are all in the image."""
    studio = sim.make_studio(0)
    rng = np.random.default_rng(5)
    wave = sim.WandWave.random(np.random.default_rng([0, 21]))
    t_s = np.arange(0.0, 40.0, 0.2)
    markers = wave.markers_world(t_s)                                        # (n, 3, 3)
    views = []
    for cam in studio.true_rig:
        targets = wave.centre_world(t_s) + rng.normal(0.0, 0.3, (len(t_s), 3))
        pan_rad, tilt_rad = sim.aim(cam, targets)
        uv, seen = cam.sees(markers, pan_rad, tilt_rad)
        R, t = cam.stage.cam_from_world(pan_rad, tilt_rad)
        depth = np.einsum("nij,nkj->nki", R, markers)[..., 2] + t[:, None, 2]
        for k in np.flatnonzero(seen.all(axis=1)):
            views.append((uv[k], depth[k, 0] / depth[k, -1]))
    assert len(views) > 500
    return views


def test_a_projected_wand_among_clutter_is_found_first_end_first(studio_views):
    rng = np.random.default_rng(11)
    clean = [(uv, rho) for uv, rho in studio_views
             if 1 / 1.5 < rho < 1.5 and np.linalg.norm(uv[-1] - uv[0]) > 2 * MIN_IMAGE_LENGTH_PX]
    assert len(clean) > 300
    found = reversed_found = 0
    for uv, _ in clean:
        blobs, wand = _with_clutter(uv, 8, rng)
        rows = _rows(wand_candidates(blobs, RATIOS))
        found += wand in rows
        reversed_found += wand[::-1] in rows
    assert found == len(clean)
    assert reversed_found == 0


def test_the_mirrored_wand_and_other_spacings_are_told_apart(studio_views):
    rng = np.random.default_rng(12)
    clean = [uv for uv, rho in studio_views[:300]
             if 1 / 1.5 < rho < 1.5 and np.linalg.norm(uv[-1] - uv[0]) > 2 * MIN_IMAGE_LENGTH_PX]
    for uv in clean:
        blobs, wand = _with_clutter(uv, 6, rng)
        # the same wand described from its other end: found last end first
        mirrored = _rows(wand_candidates(blobs, 1.0 - RATIOS))
        assert wand[::-1] in mirrored and wand not in mirrored
        # a wand whose middle marker is at its middle: not this one, in either order
        middle = _rows(wand_candidates(blobs, np.array([0.5])))
        assert wand not in middle and wand[::-1] not in middle


def test_the_depth_ratio_tells_the_first_end_and_bounds_the_view():
    # the first end farther than the last (its part of the image the shorter), or nearer: first end first
    for rho in (1.5, 1.25, 1.0, 0.8, 1 / 1.5):
        wand = _segment([-0.3, 0.1, 1.5 * rho], [0.2, -0.05, 1.5])
        assert np.isclose(wand[0, 2] / wand[-1, 2], rho)
        uv = _pinhole_px(wand)
        assert _rows(wand_candidates(uv, RATIOS)) == {(0, 1, 2)}, rho
        assert _rows(wand_candidates(uv[::-1], RATIOS)) == {(2, 1, 0)}, rho
    # pointing nearly at the camera: the ends' depths differ by more than MAX_DEPTH_RATIO
    for rho in (1.2 * MAX_DEPTH_RATIO, 1 / (1.2 * MAX_DEPTH_RATIO)):
        assert len(wand_candidates(_pinhole_px(_segment([-0.3, 0.1, 1.5 * rho], [0.2, -0.05, 1.5])), RATIOS)) == 0
    # far away: its image shorter than MIN_IMAGE_LENGTH_PX
    far = _pinhole_px(_segment([0.0, 0.0, 30.0], [0.5, 0.0, 30.0]))
    assert np.linalg.norm(far[-1] - far[0]) < MIN_IMAGE_LENGTH_PX
    assert len(wand_candidates(far, RATIOS)) == 0
    near = _pinhole_px(_segment([0.0, 0.0, 8.0], [0.5, 0.0, 8.0]))
    assert _rows(wand_candidates(near, RATIOS)) == {(0, 1, 2)}


def test_collinear_clutter_with_the_wrong_spacing_is_rejected():
    a, b = np.array([100.0, 120.0]), np.array([300.0, 180.0])
    normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)

    def line(*fractions, off_px=0.0):
        return np.array([a + s * (b - a) for s in fractions]) + np.array([0, off_px, 0])[:len(fractions), None] \
            * normal

    for s in (0.5, 0.6, 0.1, 0.4, 0.9):
        assert len(wand_candidates(line(0.0, s, 1.0), RATIOS)) == 0, s
    assert _rows(wand_candidates(line(0.0, 0.24, 1.0), RATIOS)) == {(0, 1, 2)}
    assert _rows(wand_candidates(line(0.24, 1.0, 0.0), RATIOS)) == {(2, 0, 1)}    # whatever the blobs' order
    assert _rows(wand_candidates(line(1.0, 0.76, 0.0), RATIOS)) == {(0, 1, 2)}
    # the middle blob off the line through the ends
    assert _rows(wand_candidates(line(0.0, 0.24, 1.0, off_px=0.2), RATIOS)) == {(0, 1, 2)}
    assert len(wand_candidates(line(0.0, 0.24, 1.0, off_px=2.0), RATIOS)) == 0
    # a four-marker wand: both inner markers must fit one depth ratio
    ratios4 = np.array([0.2, 0.55])
    four = np.array([a + s * (b - a) for s in (0.0, 0.2, 0.55, 1.0)])
    assert _rows(wand_candidates(four, ratios4)) == {(0, 1, 2, 3)}
    wrong = np.array([a + s * (b - a) for s in (0.0, 0.2, 0.75, 1.0)])
    assert len(wand_candidates(wrong, ratios4)) == 0
    # too few blobs, or too many to search
    assert wand_candidates(line(0.0, 0.24), RATIOS).shape == (0, 3)
    crowded = np.concatenate([line(0.0, 0.24, 1.0), np.random.default_rng(1).uniform(0, 500, (MAX_BLOBS - 2, 2))])
    assert wand_candidates(crowded, RATIOS).shape == (0, 3)
    assert (0, 1, 2) in _rows(wand_candidates(crowded[:MAX_BLOBS], RATIOS))


# -- time steps -------------------------------------------------------------------------------

def _frames(camera: str, stamps_ns, uv_px=None) -> FrameBlobs:
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    n = len(stamps_ns)
    return FrameBlobs(camera, np.zeros(n), np.zeros(n), uv_px if uv_px is not None else [np.zeros((0, 2))] * n,
                      stamps_ns)


def test_frame_steps_group_the_cameras_frames_stamped_within_half_a_period():
    rng = np.random.default_rng(3)
    period_ns = 40_000_000
    t0 = 1_700_000_000_000_000_000
    n_steps = 50
    truth = {}
    frames = {}
    for c, lag_ns in enumerate((0, 6_000_000, 12_000_000)):              # each camera's lag, < half a period
        steps = np.arange(n_steps)
        if c == 1:
            steps = np.delete(steps, [7, 8, 30])                          # frames dropped
        if c == 2:
            steps = steps[steps >= 3]                                     # starts late
        stamps = t0 + steps * period_ns + lag_ns + rng.integers(-500_000, 500_000, len(steps))
        frames[f"cam{c + 1}"] = _frames(f"cam{c + 1}", stamps)
        truth[f"cam{c + 1}"] = steps
    step_ns, step_of = frame_steps(frames)
    assert len(step_ns) == n_steps
    for cam_id, steps in truth.items():
        assert np.array_equal(step_of[cam_id], steps), cam_id
    earliest = np.full(n_steps, np.iinfo(np.int64).max)
    for cam_id, steps in truth.items():
        np.minimum.at(earliest, steps, frames[cam_id].stamps_ns)
    assert np.array_equal(step_ns, earliest)
    assert np.all(np.diff(step_ns) > 0)
    # a frame more than half a period from the frames before and after it: a step of its own
    gap = {"a": _frames("a", [0, 40, 80, 160, 200, 240]), "b": _frames("b", [1, 41, 81, 125, 161, 201, 241])}
    steps_ns, of = frame_steps(gap)
    assert of["a"].tolist() == [0, 1, 2, 4, 5, 6] and of["b"].tolist() == [0, 1, 2, 3, 4, 5, 6]
    assert steps_ns.tolist() == [0, 40, 80, 125, 160, 200, 240]
    empty_ns, empty_of = frame_steps({"a": _frames("a", [])})
    assert len(empty_ns) == 0 and len(empty_of["a"]) == 0


# -- a simulated session ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A short wand session (3 cameras, 2 s at 25 fps, the ground frame for 0.6 s), its blobs, the true rig
    and, by camera, each frame's true wand and ground frame markers and true joint angles."""
    files = sim.simulate_wand(tmp_path_factory.mktemp("wand"), seed=0, fps=25.0, seconds=2.0, n_cameras=3,
                              ground_s=0.6)
    recording = Recording(files.recording)
    frames = collect_blobs(recording, load_rig(files.nominal_rig), workers=1)
    true_rig = load_rig(files.true_rig)
    spec = load_wand(files.extra["wand_json"])
    markers = pd.read_csv(files.truth)
    by_step = {s: g.set_index("marker") for s, g in markers.groupby("step")}
    angles = pd.read_csv(files.truth_angles)
    truth = {}
    for cam_id, fb in frames.items():
        rows = angles[angles["camera"] == cam_id].set_index("stamp_ns").loc[fb.stamps_ns]
        steps = rows["step"].to_numpy()
        wand = np.stack([by_step[s].loc[list(sim.WAND_MARKER_NAMES), ["x", "y", "z"]].to_numpy() for s in steps])
        ground = [by_step[s].loc[list(spec.ground_ids), ["x", "y", "z"]].to_numpy()
                  if set(spec.ground_ids) <= set(by_step[s].index) else None for s in steps]
        truth[cam_id] = dict(step=steps, wand=wand, ground=ground, pan_rad=rows["pan_rad"].to_numpy(),
                             tilt_rad=rows["tilt_rad"].to_numpy())
    return files, frames, true_rig, spec, truth


def _ground_blobs(cam, fb: FrameBlobs, truth: dict, gate_px: float = 2.0) -> dict:
    """By frame, the blobs within ``gate_px`` of the ground frame's true projections."""
    out = {}
    for f, ground in enumerate(truth["ground"]):
        if ground is None or not len(fb.uv_px[f]):
            continue
        uv = cam.project(ground, truth["pan_rad"][f], truth["tilt_rad"][f])
        near = np.linalg.norm(fb.uv_px[f][:, None] - uv[None], axis=2).min(axis=1) < gate_px
        out[f] = set(np.flatnonzero(near).tolist())
    return out


def test_find_wand_finds_the_true_markers_in_most_frames(session):
    files, frames, true_rig, spec, truth = session
    assert np.allclose(spec.middle_ratios, RATIOS)
    found = total = 0
    for cam_id, fb in frames.items():
        cam, tr = true_rig[cam_id], truth[cam_id]
        uv_true, seen = cam.sees(tr["wand"], tr["pan_rad"], tr["tilt_rad"])
        assert seen.all(axis=1).mean() > 0.9
        sightings = find_wand(fb, spec.middle_ratios, _ground_blobs(cam, fb, tr))
        assert len(sightings) >= 0.6 * len(fb), cam_id
        assert sightings.uv_px.shape == (len(sightings), 3, 2) and sightings.blobs.shape == (len(sightings), 3)
        assert set(sightings.frame) <= set(range(1, len(fb) - 1))       # confirmed by the frames either side
        for f, blobs, uv in zip(sightings.frame, sightings.blobs, sightings.uv_px):
            assert np.array_equal(fb.uv_px[f][blobs], uv)
        miss_px = np.linalg.norm(sightings.uv_px - uv_true[sightings.frame], axis=2).max(axis=1)
        assert np.mean(miss_px < 0.5) >= 0.98, (cam_id, np.sort(miss_px)[-5:])
        # the same with the joints' readings and the camera's own encoder model, as the fit reads them
        pan_rad, tilt_rad = cam.joint_angles(*fb.readings_at(int(cam.joint_time_offset_ns)))
        uv_read = cam.project(tr["wand"], pan_rad, tilt_rad)
        assert np.mean(np.linalg.norm(sightings.uv_px - uv_read[sightings.frame], axis=2).max(axis=1) < 0.5) >= 0.98
        found += len(sightings)
        total += len(fb)
    assert found >= 0.8 * total


def test_the_ground_frames_line_makes_frames_ambiguous_unless_excluded(session):
    # origin, x1, x2 lie on a line at 0, 1/3 and 1 of it: seen at a slant, spaced as the wand's markers
    files, frames, true_rig, spec, truth = session
    plain_found = kept_found = plain_ambiguous = kept_ambiguous = 0
    for cam_id, fb in frames.items():
        cam, tr = true_rig[cam_id], truth[cam_id]
        uv_true = cam.project(tr["wand"], tr["pan_rad"], tr["tilt_rad"])
        exclude = _ground_blobs(cam, fb, tr)
        assert len(exclude) >= 10
        plain = find_wand(fb, spec.middle_ratios)
        kept = find_wand(fb, spec.middle_ratios, exclude)
        for f, blobs in zip(kept.frame, kept.blobs):
            assert not set(blobs.tolist()) & exclude.get(int(f), set())
        assert np.all(np.linalg.norm(kept.uv_px - uv_true[kept.frame], axis=2).max(axis=1) < 0.5)
        # after the ground frame was taken away, the exclusions change nothing
        later = {f for f in range(1, len(fb)) if tr["ground"][f - 1] is None}
        assert set(plain.frame) & later == set(kept.frame) & later
        plain_found += len(plain)
        kept_found += len(kept)
        plain_ambiguous += plain.ambiguous
        kept_ambiguous += kept.ambiguous
    assert plain_ambiguous > kept_ambiguous and plain_found < kept_found


def test_find_wand_needs_the_frames_either_side():
    rng = np.random.default_rng(8)
    a, b = np.array([100.0, 100.0]), np.array([180.0, 130.0])
    n_frames = 7
    stamps = np.arange(n_frames) * 40_000_000
    stamps[5:] += 40_000_000                                              # a frame lost before frame 5
    uv = []
    for f in range(n_frames):
        shift = np.array([3.0, 1.0]) * f
        wand = np.array([a + s * (b - a) for s in (0.0, 0.24, 1.0)]) + shift
        clutter = rng.uniform(300, 500, (4, 2))
        if f == 2:                                                        # a chance line, in this frame only
            clutter = np.array([[300.0, 400.0], [300.0 + 0.24 * 150, 400.0 + 0.24 * 20], [450.0, 420.0],
                                [480.0, 300.0]])
        uv.append(np.concatenate([clutter, wand])[::-1] if f % 2 else np.concatenate([clutter, wand]))
    fb = _frames("cam", stamps, uv)
    assert len(wand_candidates(fb.uv_px[2], RATIOS)) == 2                  # the wand and the chance line
    s = find_wand(fb, RATIOS)
    # frames 0 and 6 lack a neighbour; 4 and 5 lie next to the gap
    assert s.frame.tolist() == [1, 2, 3] and s.ambiguous == 0
    for f, blobs in zip(s.frame, s.blobs):
        expected = np.array([4, 5, 6]) if f % 2 == 0 else np.array([2, 1, 0])
        assert np.array_equal(blobs, expected), f
        assert np.allclose(s.uv_px[s.frame.tolist().index(f)], fb.uv_px[f][expected])
    # the wand's blobs excluded in a frame: it is not seen there, nor confirmed next to it
    s = find_wand(fb, RATIOS, exclude={2: {4}})
    assert s.frame.tolist() == [] and s.ambiguous == 0


def test_predict_wand_projects_the_placed_markers(session):
    files, frames, true_rig, spec, truth = session
    cam_id = "cam1"
    cam, fb, tr = true_rig[cam_id], frames[cam_id], truth[cam_id]
    markers = tr["wand"].copy()
    markers[::4] = np.nan                                                 # not placed
    markers[1::4, 2] = np.nan                                             # the last marker only
    predicted = predict_wand(cam, fb, markers)
    assert predicted.shape == (len(fb), 3, 2)
    assert np.isnan(predicted[::4]).all() and np.isnan(predicted[1::4, 2]).all()
    pan_rad, tilt_rad = cam.joint_angles(*fb.readings_at(int(cam.joint_time_offset_ns)))
    expected, seen = cam.sees(tr["wand"], pan_rad, tilt_rad, margin_px=-4.0)
    placed = np.isfinite(markers[..., 0]) & seen
    assert placed.sum() > 0.5 * placed.size
    assert np.allclose(predicted[placed], expected[placed], atol=1e-9)
    assert np.isnan(predicted[~placed]).all()
    # where the wand was found, the prediction lies on its markers
    sightings = find_wand(fb, spec.middle_ratios, _ground_blobs(cam, fb, tr))
    full = predict_wand(cam, fb, tr["wand"])
    miss = np.linalg.norm(full[sightings.frame] - sightings.uv_px, axis=2).max(axis=1)
    assert np.mean(miss < 0.5) >= 0.98
