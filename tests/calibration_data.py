"""Inputs of the calibration tests (test_calibration, test_calibration_camerafit, test_calibration_selection,
test_calibration_report): the blobs of the shared calibration session, and exact synthetic
observations of a simulated studio. Each is computed once per test process."""

from __future__ import annotations

import functools

import numpy as np

from mocaptools.controlpoints import ControlPoints, parse_control_points
from mocaptools.calibration.correspondences import FrameBlobs, collect_blobs
from mocaptools.recording import Recording
from mocaptools.rig import Rig


@functools.lru_cache(maxsize=None)
def session_inputs(recording_path):
    """The session's nominal rig, control points and every camera's blobs."""
    recording = Recording(recording_path)
    nominal = Rig.from_json(recording.attachments["rig.json"])
    points = parse_control_points(recording.attachments["control_points.csv"])
    return nominal, points, collect_blobs(recording, nominal)


@functools.lru_cache(maxsize=None)
def synthetic_studio():
    """A simulated studio (seed 3) and its control points."""
    from mocaptools.simulation import make_studio

    studio = make_studio(3)
    return studio, ControlPoints(studio.control_ids, studio.control_points_world)


def synthetic_blobs(cam, points_world, n_poses=200, noise_px=0.02, seed=0) -> FrameBlobs:
    """Exact projections of the control points, with noise, at a grid of held poses."""
    from mocaptools.simulation import calibration_grid

    rng = np.random.default_rng(seed)
    pan, tilt = calibration_grid(n_poses)
    pan, tilt = pan * 0.98, tilt * 0.98
    uv, seen = cam.sees(points_world, *cam.joint_angles(pan, tilt), margin_px=2.0)
    frames = [uv[f][seen[f]] + rng.normal(0, noise_px, (int(seen[f].sum()), 2)) for f in range(len(pan))]
    return FrameBlobs(cam.id, pan, tilt, frames)
