"""Which blob is which control point (mocaptools.calibration.correspondences): the nominal rig's image
offset by voting, gated unambiguous matching, and each frame's joint readings, speed and side
of the gears' play at any encoder time offset."""

import numpy as np
import pytest

from mocaptools.calibration.correspondences import (FrameBlobs, Matches, StageSeries, VotedOffset, match_blobs,
                                        predict_control_points, vote_offset)
from mocaptools.recording import JointSeries


def _frames(uv_px):
    return FrameBlobs("cam1", np.zeros(len(uv_px)), np.zeros(len(uv_px)), [np.asarray(u, float) for u in uv_px])


def test_the_offset_most_pairs_agree_on_wins(rng):
    predicted_px = rng.uniform(100, 900, (40, 6, 2))
    predicted_px[:, 5] = np.nan                                        # out of view
    offset_px = np.array([12.3, -7.6])
    blobs = [np.concatenate([p[:4] + offset_px + rng.normal(0, 0.3, (4, 2)),     # a point missed in each frame
                             rng.uniform(100, 900, (3, 2))]) for p in predicted_px]   # and spurious blobs
    voted = vote_offset(predicted_px, _frames(blobs), search_px=80.0)
    assert isinstance(voted, VotedOffset) and voted.votes >= 40 * 4
    np.testing.assert_allclose(voted.offset_px, offset_px, atol=0.2)


def test_no_pairs_no_votes():
    predicted_px = np.full((3, 2, 2), np.nan)
    voted = vote_offset(predicted_px, _frames([[[1.0, 2.0]]] * 3), search_px=80.0)
    assert voted.votes == 0 and voted.offset_px.tolist() == [0.0, 0.0]


def test_matching_is_mutual_gated_and_unambiguous():
    predicted_px = np.array([[[100.0, 100.0], [300.0, 300.0], [500.0, 500.0], [503.0, 500.0], [700.0, 700.0],
                              [np.nan, np.nan]]])
    blobs = [[[300.4, 300.0],              # point 1: matched
              [101.0, 100.0],              # point 0: matched
              [501.4, 500.0],              # between points 2 and 3: ambiguous
              [705.0, 700.0],              # point 4, but outside a 2 px gate
              [900.0, 100.0]]]             # spurious
    frames = FrameBlobs("cam1", np.array([0.25]), np.array([-0.1]), [np.array(b) for b in blobs])
    m = match_blobs(predicted_px, frames, gate_px=2.0)
    assert isinstance(m, Matches) and len(m) == 2
    assert m.frame.tolist() == [0, 0] and m.blob.tolist() == [0, 1] and m.point.tolist() == [1, 0]
    np.testing.assert_array_equal(m.uv_px, [[300.4, 300.0], [101.0, 100.0]])
    assert m.pan_rad.tolist() == [0.25, 0.25] and m.tilt_rad.tolist() == [-0.1, -0.1]
    # two blobs for one point: neither is matched
    twice = FrameBlobs("cam1", np.zeros(1), np.zeros(1), [np.array([[299.5, 300.0], [300.5, 300.0]])])
    assert len(match_blobs(predicted_px, twice, gate_px=2.0)) == 0
    assert len(match_blobs(predicted_px, frames, gate_px=10.0)) == 3              # point 4 within the gate
    kept = m.subset(np.array([False, True]))
    assert kept.point.tolist() == [0] and kept.blob.tolist() == [1]


def test_an_empty_session_has_no_matches():
    m = match_blobs(np.zeros((2, 0, 2)), _frames([np.zeros((0, 2)), np.zeros((0, 2))]), gate_px=2.0)
    assert len(m) == 0 and m.uv_px.shape == (0, 2)


def test_predictions_are_nan_out_of_view(studio, rng):
    cam = studio.true_rig["cam1"]
    R_world_cam, t_world_cam = cam.world_from_cam(*cam.joint_angles(np.zeros(1), np.zeros(1)))
    ahead_world, behind_world = t_world_cam[0] + 3.0 * R_world_cam[0, :, 2], t_world_cam[0] - 3.0 * R_world_cam[0, :, 2]
    frames = FrameBlobs(cam.id, np.zeros(2), np.zeros(2), [np.zeros((0, 2))] * 2,
                        offset_ns=cam.joint_time_offset_ns)
    predicted_px = predict_control_points(cam, frames, np.array([ahead_world, behind_world]))
    assert predicted_px.shape == (2, 2, 2)
    np.testing.assert_allclose(predicted_px[:, 0], [cam.project(ahead_world[None], *cam.joint_angles(0.0, 0.0))[0]] * 2)
    assert np.isnan(predicted_px[:, 1]).all()


@pytest.fixture
def swept():
    """Frames of a pan joint turning at 0.5 rad/s, then back at 0.25 rad/s."""
    t_ns = np.arange(0, 4_000_000_001, 10_000_000, dtype=np.int64)
    seconds = t_ns * 1e-9
    pan_rad = np.where(seconds < 2.0, 0.5 * seconds, 1.0 - 0.25 * (seconds - 2.0))
    pan = JointSeries(t_ns, pan_rad, "/joints")
    tilt = JointSeries(t_ns, np.full(len(t_ns), 0.2), "/joints")
    stamps_ns = np.array([1_000_000_000, 3_000_000_000], dtype=np.int64)
    offset_ns = 1_000_000
    readings = np.interp((stamps_ns + offset_ns).astype(float), t_ns.astype(float), pan_rad)
    return FrameBlobs("cam1", readings, np.full(2, 0.2), [np.zeros((0, 2))] * 2, stamps_ns,
                      StageSeries(pan, tilt), offset_ns)


def test_readings_speeds_and_sides_at_an_offset(swept):
    assert swept.readings_at(swept.offset_ns).pan_rad is swept.pan_rad              # as read
    pan_rad, tilt_rad = swept.readings_at(5_000_000)
    np.testing.assert_allclose(pan_rad, [0.5 * 1.005, 1.0 - 0.25 * 1.005])
    np.testing.assert_allclose(tilt_rad, [0.2, 0.2])
    np.testing.assert_allclose(swept.speeds_rad_s(), [0.5, 0.25])
    sides = swept.sides_at(swept.offset_ns)
    assert sides.shape == (2, 2) and sides[0, 0] == -sides[0, 1] != 0                # came from either side
    # without joint series: the frames' readings, no speed, no side
    still = FrameBlobs("cam1", swept.pan_rad, swept.tilt_rad, swept.uv_px)
    assert still.readings_at(5_000_000).pan_rad is swept.pan_rad
    assert still.speeds_rad_s().tolist() == [0.0, 0.0] and still.sides_at(0).tolist() == [[0.0, 0.0], [0.0, 0.0]]
    assert still.joint_sides is None and len(still) == 2
