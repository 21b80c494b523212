"""Linking 3D points into tracks: ids, gap filling, streaming, errors."""

from __future__ import annotations

import pickle

import numpy as np
import pandas as pd
import pytest

from mocaptools.errors import MocapError, ShapeError
from mocaptools.tracking import Tracker, link_chunks, link_tracks

FPS = 262.0

# Body-frame markers of a walker: forward x, left y, up z (m), swing amplitude
# along x (m) and phase. Arms swing against the leg of the same side.
_BODY = np.array([
    [0.08, 0.06, 1.68, 0, 0], [0.08, -0.06, 1.68, 0, 0], [-0.08, 0.06, 1.66, 0, 0],
    [-0.08, -0.06, 1.66, 0, 0],  # head
    [0.0, 0.20, 1.45, 0, 0], [0.0, -0.20, 1.45, 0, 0],  # shoulders
    [0.12, 0.07, 1.30, 0, 0], [-0.12, 0.0, 1.32, 0, 0],  # chest, back
    [0.0, 0.26, 1.12, 0.10, np.pi], [0.0, -0.26, 1.12, 0.10, 0],  # elbows
    [0.03, 0.23, 0.88, 0.22, np.pi], [0.03, -0.23, 0.88, 0.22, 0],  # wrists
    [0.05, 0.25, 0.78, 0.28, np.pi], [0.05, -0.25, 0.78, 0.28, 0],  # hands
    [0.10, 0.12, 1.00, 0, 0], [0.10, -0.12, 1.00, 0, 0], [-0.10, 0.08, 1.02, 0, 0],
    [-0.10, -0.08, 1.02, 0, 0],  # pelvis
    [0.05, 0.15, 0.75, 0.10, 0], [0.05, -0.15, 0.75, 0.10, np.pi],  # thighs
    [0.08, 0.10, 0.50, 0.18, 0], [0.08, -0.10, 0.50, 0.18, np.pi],  # knees
    [0.04, 0.12, 0.30, 0.26, 0], [0.04, -0.12, 0.30, 0.26, np.pi],  # shanks
    [0.0, 0.06, 0.09, 0.33, 0], [0.0, -0.06, 0.09, 0.33, np.pi],  # ankles
    [-0.06, 0.07, 0.06, 0.33, 0], [-0.06, -0.07, 0.06, 0.33, np.pi],  # heels
    [0.14, 0.07, 0.04, 0.36, 0], [0.14, -0.07, 0.04, 0.36, np.pi],  # toes
])
HAND, THIGH = 12, 18  # the left hand swings past the left thigh, ~10 cm apart


def walker(n_frames: int, fps: float = FPS, seed: int = 0) -> np.ndarray:
    """True positions (n_frames, 30, 3) of 30 markers on a person walking a circle.

    1.4 m/s along a 3 m radius, 0.95 steps/s; feet reach ~3.6 m/s, hands pass the
    thighs ~10 cm apart, markers on one segment stay 6-30 cm apart.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / fps
    radius, speed, step_hz = 3.0, 1.4, 0.95
    angle = speed / radius * t + rng.uniform(0, 2 * np.pi)
    root = np.stack([radius * np.cos(angle), radius * np.sin(angle),
                     0.02 * np.sin(4 * np.pi * step_hz * t)], axis=-1)
    forward = np.stack([-np.sin(angle), np.cos(angle), 0 * t], axis=-1)
    left = np.stack([-np.cos(angle), -np.sin(angle), 0 * t], axis=-1)
    x, y, z, amplitude, phase = _BODY.T
    cycle = 2 * np.pi * step_hz * t[:, None] + phase
    along = x + amplitude * np.sin(cycle)
    lift = 0.1 * amplitude * (1 + np.cos(cycle)) * (z < 0.4)
    markers = root[:, None] + along[..., None] * forward[:, None] + y[:, None] * left[:, None]
    markers[..., 2] += z + lift
    return markers


def observe(truth, rng, *, p_drop=0.03, n_bursts=0, ghost_rate=0.0, noise_m=3e-4):
    """Per frame: shuffled noisy points with dropouts and ghosts.

    Returns a list of ``(points (n, 3), marker (n,))`` with marker -1 for ghosts.
    """
    n_frames, n_markers, _ = truth.shape
    seen = rng.random((n_frames, n_markers)) >= p_drop
    for _ in range(n_bursts):  # occlusions of 2-8 frames
        m, f, length = rng.integers(n_markers), rng.integers(n_frames), rng.integers(2, 9)
        seen[f:f + length, m] = False
    frames = []
    for f in range(n_frames):
        marker = np.flatnonzero(seen[f])
        points = truth[f, marker] + rng.normal(0, noise_m, (len(marker), 3))
        n_ghosts = rng.poisson(ghost_rate)
        ghosts = truth[f].mean(axis=0) + rng.uniform(-1, 1, (n_ghosts, 3))
        points = np.vstack([points, ghosts])
        marker = np.r_[marker, np.full(n_ghosts, -1)]
        order = rng.permutation(len(points))
        frames.append((points[order], marker[order]))
    return frames


def run_tracker(frames, tracker, fps=FPS):
    """Track ``frames`` from :func:`observe`; observed (marker, track) pairs."""
    markers, tracks = [], []
    for f, (points, marker) in enumerate(frames):
        ids = tracker.update(f, round(f * 1e9 / fps), points)
        assert ids.shape == (len(points),)
        markers.append(marker)
        tracks.append(ids)
    return np.concatenate(markers), np.concatenate(tracks)


def id_stability(markers, tracks):
    """(fraction of observations on their marker's dominant track, id switches)."""
    on_dominant, switches, total = 0, 0, 0
    for m in np.unique(markers[markers >= 0]):
        own = tracks[markers == m]
        on_dominant += np.unique(own, return_counts=True)[1].max()
        switches += np.count_nonzero(np.diff(own))
        total += len(own)
    return on_dominant / total, switches


def as_table(frames, fps=FPS):
    rows = []
    for f, (points, marker) in enumerate(frames):
        rows.append(pd.DataFrame({"time_ns": round(f * 1e9 / fps), "frame": f, "x": points[:, 0],
                                  "y": points[:, 1], "z": points[:, 2], "n_views": 4,
                                  "residual_px": 0.2, "marker": marker}))
    return pd.concat(rows, ignore_index=True)


# --------------------------------------------------------------- identities
def test_walker_has_close_crossings():
    truth = walker(600)
    gap = np.linalg.norm(truth[:, HAND] - truth[:, THIGH], axis=-1)
    assert 0.09 < gap.min() < 0.12 and gap.max() > 0.3


@pytest.mark.parametrize("fps", [262.0, 120.0])
def test_ids_stable_through_dropouts_ghosts_and_crossings(rng, fps):
    truth = walker(round(3000 * fps / FPS), fps=fps)
    frames = observe(truth, rng, p_drop=0.03, n_bursts=40, ghost_rate=0.1)
    markers, tracks = run_tracker(frames, Tracker(), fps=fps)
    fraction, switches = id_stability(markers, tracks)
    assert fraction >= 0.99
    assert switches <= 5
    for m in (HAND, THIGH):  # the crossing pair keeps its ids
        own = tracks[markers == m]
        assert np.unique(own, return_counts=True)[1].max() / len(own) >= 0.99
    # Ghosts never take over a marker's track.
    real_tracks = {np.bincount(tracks[markers == m] - tracks.min()).argmax() + tracks.min()
                   for m in range(truth.shape[1])}
    assert not np.isin(tracks[markers < 0], list(real_tracks)).any()


def test_ids_count_up_from_zero_and_are_never_reused(rng):
    tracker = Tracker(max_gap_frames=2)
    spread = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    first = tracker.update(0, 0, rng.uniform(0, 1, (4, 3)) + spread)
    assert sorted(first.tolist()) == [0, 1, 2, 3]
    seen = set(first.tolist())
    for f in range(1, 40):
        points = rng.uniform(-10, 10, (rng.integers(0, 4), 3))  # far apart: always new
        ids = tracker.update(f, f * 1000, points)
        assert not seen & set(ids.tolist())
        assert (ids >= tracker.n_tracks - len(ids)).all()
        seen |= set(ids.tolist())
    assert seen == set(range(tracker.n_tracks))


def test_marker_back_after_long_gap_gets_new_track():
    truth = walker(400)[:, :3]
    tracker = Tracker(max_gap_frames=10)
    ids = {}
    for f in range(400):
        keep = np.ones(3, bool)
        if 100 <= f < 111:  # marker 0 away 11 frames (> max_gap_frames)
            keep[0] = False
        if 200 <= f < 210:  # marker 1 away 10 frames (= max_gap_frames)
            keep[1] = False
        out = tracker.update(f, round(f * 1e9 / FPS), truth[f, keep])
        for m, i in zip(np.flatnonzero(keep), out):
            ids.setdefault(m, []).append(int(i))
    assert len(set(ids[0])) == 2 and ids[0][-1] > max(ids[0][:100])  # a new, larger id
    assert ids[0][-1] == 3  # the first id created after 0, 1, 2
    assert len(set(ids[1])) == 1 and len(set(ids[2])) == 1


def test_constant_velocity_follows_fast_motion():
    """3 m/s at 262 fps is 11 mm a frame: prediction keeps the track even across gaps."""
    t = np.arange(300) / FPS
    xyz = np.stack([3.0 * t, 0.1 * np.sin(2 * np.pi * t), 1 + 0 * t], axis=-1)
    tracker = Tracker(gate_m=0.02, max_gap_frames=10)
    ids = [tracker.update(f, round(t[f] * 1e9), xyz[f:f + 1]) for f in range(300) if f % 7]
    assert len(np.unique(np.concatenate(ids))) == 1


def test_empty_frames(rng):
    tracker = Tracker(max_gap_frames=3)
    a = tracker.update(0, 0, np.zeros((1, 3)))
    assert tracker.update(1, 10, np.empty((0, 3))).shape == (0,)
    assert tracker.update(2, 20, []).dtype == np.int64
    assert tracker.update(3, 30, np.zeros((1, 3))).tolist() == a.tolist()
    for f in range(4, 9):
        tracker.update(f, f * 10, np.empty((0, 3)))
    assert tracker.n_open == 0


# ---------------------------------------------------------------- gap filling
def test_gaps_filled_accurately_and_marked(rng):
    n_frames, fill = 3000, 6
    truth = walker(n_frames, seed=3)
    seen = np.ones(truth.shape[:2], bool)
    gaps = []  # (marker, first missing frame, length)
    for m in range(truth.shape[1]):
        f = 20 + int(rng.integers(0, 30))
        while f < n_frames - 40:
            length = int(rng.integers(1, 13))
            seen[f:f + length, m] = False
            gaps.append((m, f, length))
            f += length + int(rng.integers(15, 50))
    frame, marker = np.nonzero(seen)
    xyz = truth[frame, marker] + rng.normal(0, 3e-4, (len(frame), 3))
    table = pd.DataFrame({"time_ns": np.round(frame * 1e9 / FPS).astype(np.int64), "frame": frame,
                          "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "n_views": 3,
                          "residual_px": 0.3, "marker": marker})
    out = link_tracks(table, fill_gaps=fill, max_gap_frames=10)

    observed = out[~out["filled"]]
    assert len(observed) == len(table)
    assert (observed["n_views"] == 3).all()
    track_marker = observed.groupby("track")["marker"].agg(lambda s: int(s.mode()[0]))
    filled = out[out["filled"]]
    assert len(filled) == sum(length for _, _, length in gaps if length <= fill)
    assert (filled["n_views"] == 0).all() and filled["residual_px"].isna().all()
    fm = track_marker.loc[filled["track"]].to_numpy()
    error = np.linalg.norm(filled[["x", "y", "z"]].to_numpy() - truth[filled["frame"], fm], axis=-1)
    assert error.max() < 0.002
    np.testing.assert_array_equal(filled["time_ns"], np.round(filled["frame"] * 1e9 / FPS))

    got = set(zip(fm.tolist(), filled["frame"].tolist()))
    for m, f, length in gaps:
        inside = {(m, g) for g in range(f, f + length)}
        if length <= fill:
            assert inside <= got
        else:
            assert not inside & got  # longer gaps stay gaps
    # Sorted by frame then track.
    key = out["frame"].to_numpy() * 10**6 + out["track"].to_numpy()
    assert (np.diff(key) > 0).all()


def test_pop_filled_streams_after_the_gap():
    tracker = Tracker(fill_gaps=3)
    velocity = np.array([0.5, -0.2, 0.1])  # m/s, straight line: exact interpolation
    times = np.round(np.arange(30) * 1e9 / FPS).astype(np.int64)
    for f in range(30):
        if f in (10, 11, 12):
            tracker.update(f, times[f], np.empty((0, 3)))
            continue
        tracker.update(f, times[f], (velocity * times[f] * 1e-9)[None])
        rows = tracker.pop_filled()
        if f < 10:
            assert rows == [] and tracker.horizon == f + 1
        elif f < 17:  # waits for 5 observations after the gap
            assert rows == [] and tracker.horizon == 10
        elif f == 17:
            assert [r[:3] for r in rows] == [(g, int(times[g]), 0) for g in (10, 11, 12)]
            for g, _, _, xyz in rows:
                np.testing.assert_allclose(xyz, velocity * times[g] * 1e-9, atol=1e-9)
        else:
            assert rows == []
    assert tracker.horizon == 30


def test_fill_uses_frames_missing_from_the_stream():
    """Frames that never come still count, and their stamps are interpolated."""
    tracker = Tracker(fill_gaps=4)
    frames = [0, 1, 2, 3, 6, 7, 8, 9, 10, 11]  # frames 4, 5 never come
    for f in frames:
        tracker.update(f, 1000 * f, np.array([[0.001 * f, 0.0, 0.0]]))
    tracker.finish()
    rows = tracker.pop_filled()
    assert [(r[0], r[1], r[2]) for r in rows] == [(4, 4000, 0), (5, 5000, 0)]
    np.testing.assert_allclose([r[3][0] for r in rows], [0.004, 0.005], atol=1e-12)


def test_finish_fills_with_what_there_is():
    tracker = Tracker(fill_gaps=2)
    for f, x in [(0, 0.0), (1, 0.01), (3, 0.03)]:  # one point after the gap
        tracker.update(f, f * 10, np.array([[x, 0.0, 0.0]]))
    assert tracker.pop_filled() == []
    tracker.finish()
    [(frame, time_ns, track, xyz)] = tracker.pop_filled()
    assert (frame, time_ns, track) == (2, 20, 0)
    np.testing.assert_allclose(xyz, [0.02, 0, 0], atol=1e-12)


# ------------------------------------------------------------------ tables
def test_link_tracks_table(rng):
    truth = walker(500)
    frames = observe(truth, rng, p_drop=0.05, ghost_rate=0.05)
    table = as_table(frames)
    out = link_tracks(table)
    assert list(out.columns) == [*table.columns, "track", "filled"]
    assert out["track"].dtype == np.int64 and out["filled"].dtype == bool
    assert not out["filled"].any()
    assert len(out) == len(table)
    fraction, _ = id_stability(out["marker"].to_numpy(), out["track"].to_numpy())
    assert fraction >= 0.99
    key = out["frame"].to_numpy() * 10**6 + out["track"].to_numpy()
    assert (np.diff(key) > 0).all()


def test_link_chunks_matches_link_tracks(rng):
    truth = walker(800)
    table = as_table(observe(truth, rng, p_drop=0.05, n_bursts=20, ghost_rate=0.1))
    whole = link_tracks(table, fill_gaps=4, min_length=3)
    bounds = np.sort(rng.choice(len(table), 25, replace=False))  # chunks split frames
    chunks = [table.iloc[a:b] for a, b in zip(np.r_[0, bounds], np.r_[bounds, len(table)])]
    parts = list(link_chunks(chunks, fill_gaps=4, min_length=3))
    assert len(parts) > 5  # rows come out as they settle, not all at the end
    streamed = pd.concat(parts, ignore_index=True)
    pd.testing.assert_frame_equal(streamed, whole)


def test_min_length_drops_ghost_tracks(rng):
    truth = walker(400)
    table = as_table(observe(truth, rng, p_drop=0.02, ghost_rate=0.3))
    out = link_tracks(table, min_length=5)
    assert (out["marker"] >= 0).all()  # ghosts are single points: all gone
    assert (out.groupby("track").size() >= 5).all()
    assert (table["marker"] >= 0).sum() - len(out) < 10


def test_link_tracks_without_frame_column(rng):
    truth = walker(100)[:, :5]
    rows = [pd.DataFrame({"time_ns": 10**15 + f * 3_816_794, "x": truth[f, :, 0],
                          "y": truth[f, :, 1], "z": truth[f, :, 2]}) for f in range(100)]
    out = link_tracks(pd.concat(rows, ignore_index=True))
    assert out["frame"].tolist() == np.repeat(np.arange(100), 5).tolist()
    assert out.groupby("frame")["track"].apply(list).map(tuple).nunique() == 1


def test_link_tracks_empty_table():
    integers = pd.Series([], dtype=np.int64)
    empty = pd.DataFrame({"time_ns": integers, "frame": integers, "x": [], "y": [], "z": [],
                          "n_views": integers, "residual_px": []})
    out = link_tracks(empty, fill_gaps=3)
    assert out.empty
    assert list(out.columns) == [*empty.columns, "track", "filled"]
    assert out["track"].dtype == np.int64 and out["filled"].dtype == bool
    assert list(link_chunks([])) == []
    assert list(link_chunks([empty, empty])) == []


def test_link_tracks_frame_without_points(rng):
    """A frame with no rows (an empty frame) counts as missed by every track."""
    table = pd.DataFrame({"time_ns": [0, 10, 30, 40], "frame": [0, 1, 3, 4],
                          "x": [0.0, 0.001, 0.003, 0.004], "y": 0.0, "z": 1.0})
    out = link_tracks(table, fill_gaps=1)
    assert out["frame"].tolist() == [0, 1, 2, 3, 4]
    assert out["filled"].tolist() == [False, False, True, False, False]
    assert out["time_ns"].tolist() == [0, 10, 20, 30, 40]
    assert out["track"].nunique() == 1


# ------------------------------------------------------------------ memory
def test_state_stays_bounded_on_a_long_run(rng):
    """20,000 frames with ghosts and gaps: the tracker's state does not grow."""
    n_frames = 20_000
    truth = walker(n_frames)
    tracker = Tracker(fill_gaps=5, min_length=2)
    sizes, n_open = {}, []
    for f in range(n_frames):
        points = truth[f]
        points = points[rng.random(len(points)) >= 0.05] + rng.normal(0, 3e-4, (1, 3))
        points = np.vstack([points, rng.uniform(-4, 4, (rng.poisson(0.3), 3))])
        tracker.update(f, round(f * 1e9 / FPS), points)
        if f % 50 == 0:
            tracker.pop_filled()
            tracker.pop_short()
        n_open.append(tracker.n_open)
        if f in (1_999, 19_999):
            sizes[f] = len(pickle.dumps(tracker))
    assert tracker.n_tracks > 1_000  # many tracks came and went
    assert max(n_open) < 60
    assert sizes[19_999] < 1.5 * sizes[1_999]


# ------------------------------------------------------------------ errors
@pytest.mark.parametrize("points", [np.zeros((4, 2)), np.zeros(3), np.zeros((2, 3, 1))])
def test_update_rejects_bad_shapes(points):
    with pytest.raises(ShapeError, match=r"shape \(n, 3\), got"):
        Tracker().update(0, 0, points)


def test_update_rejects_bad_input():
    tracker = Tracker()
    tracker.update(5, 50, np.zeros((1, 3)))
    with pytest.raises(MocapError, match="increasing order, got frame 5 after frame 5"):
        tracker.update(5, 60, np.zeros((1, 3)))
    with pytest.raises(MocapError, match="finite"):
        tracker.update(6, 60, np.array([[np.nan, 0, 0]]))


@pytest.mark.parametrize("options, match", [
    ({"gate_m": 0}, "gate_m"), ({"max_gap_frames": -1}, "max_gap_frames"),
    ({"fill_gaps": 1.5}, "fill_gaps"), ({"min_length": 0}, "min_length"),
])
def test_bad_options(options, match):
    with pytest.raises(MocapError, match=match):
        Tracker(**options)


def test_link_tracks_bad_tables():
    with pytest.raises(MocapError, match=r"missing \['z'\]"):
        link_tracks(pd.DataFrame({"time_ns": [0], "x": [0.0], "y": [0.0]}))
    with pytest.raises(MocapError, match="DataFrame"):
        link_tracks(np.zeros((3, 4)))
    late = pd.DataFrame({"time_ns": [0, 10], "frame": [4, 5], "x": 0.0, "y": 0.0, "z": 0.0})
    with pytest.raises(MocapError, match="frame order"):
        list(link_chunks([late, late.assign(frame=[1, 2])]))
