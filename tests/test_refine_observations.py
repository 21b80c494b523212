"""refine_observations: what refine keeps of a capture session, read once and bounded."""

import numpy as np
import pytest

from mocaptools.recording import Recording
from mocaptools.refine.observations import JOINT_WINDOW, collect_observations
from mocaptools.rig import load_rig


@pytest.fixture(scope="module")
def observations(capture_session):
    recording = Recording(capture_session.recording)
    return collect_observations(recording, load_rig(capture_session.true_rig), max_steps=12)


def test_time_steps_are_kept_in_bounded_number_spread_over_the_session(observations, capture_session):
    # the shared short capture (conftest.py): 25 time steps, at most 12 kept
    obs = observations
    assert obs.n_steps_read == capture_session.n_steps
    assert 6 <= len(obs.step_index) <= 12
    assert obs.step_index[0] == 0 and obs.step_index[-1] > 0.8 * capture_session.n_steps
    assert np.all(np.diff(obs.step_index) > 0)
    assert obs.window_ms.shape == (obs.n_frames, 2, JOINT_WINDOW)
    # each frame's joint states surround its stamp
    assert np.all(obs.window_ms[:, :, 0] < 0) and np.all(obs.window_ms[:, :, -1] > 0)


def test_steps_are_kept_in_runs_of_consecutive_ones(observations):
    # velocities need a step's neighbours: the kept steps come in runs of three
    index = observations.step_index
    assert np.all(index // 3 == np.repeat(np.unique(index // 3), 3)[:len(index)])


def test_the_arrays_index_each_other(observations, capture_session):
    obs = observations
    n_steps = len(obs.step_index)
    assert obs.step_start[0] == 0 and obs.step_start[-1] == obs.n_frames and len(obs.step_start) == n_steps + 1
    assert obs.blob_start[0] == 0 and obs.blob_start[-1] == len(obs.uv_px) and len(obs.blob_start) == obs.n_frames + 1
    assert obs.cameras == load_rig(capture_session.true_rig).ids
    for s in range(n_steps):
        frames = slice(obs.step_start[s], obs.step_start[s + 1])
        # a step's frames are stamped within a frame period of the step, one per camera
        assert np.all(np.abs(obs.frame_stamp_ns[frames] - obs.step_stamp_ns[s]) < 10_000_000)
        assert len(set(obs.frame_camera[frames])) == obs.step_start[s + 1] - obs.step_start[s]
    assert np.all(np.diff(obs.window_ms, axis=2) > 0)
    assert set(np.unique(obs.side)) <= {-1, 0, 1}
    assert obs.duration_s == pytest.approx(0.25, abs=0.02) and obs.truncation is None


def test_max_steps_below_two_is_an_error(capture_session):
    with pytest.raises(ValueError, match="max_steps of at least 2, got 1"):
        collect_observations(Recording(capture_session.recording), load_rig(capture_session.true_rig), max_steps=1)
