"""What the tests of the simulation modules read from a simulated session's files: its truth,
its frames in step order, and a few measures of the blobs in them."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pandas as pd

from mocaptools import simulation as sim
from mocaptools.recording import Recording
from mocaptools.rig import load_rig

DEG = math.pi / 180
DEPARTURES = ("blobs", "blur", "lens", "encoders", "background")
QUIET = sim.Realism(background=False)          # no glints or defects near the blobs measured


def angle_between(a, b):
    """The angle (rad) between two directions, either sign."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.acos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))


def read_truth(files) -> dict:
    """The session's ``truth.json``."""
    return json.loads(files.truth_json.read_text())


def read_true_angles(files) -> dict:
    """(camera, stamp_ns) -> (pan, tilt, pan rate, tilt rate)."""
    table = pd.read_csv(files.truth_angles)
    return {(row.camera, int(row.stamp_ns)): (row.pan_rad, row.tilt_rad, row.pan_rate_rad_s, row.tilt_rate_rad_s)
            for row in table.itertuples()}


def read_marker_positions(files) -> dict:
    """step -> (33, 3) true marker positions."""
    truth = pd.read_csv(files.truth)
    return {step: group.set_index("marker").loc[list(sim.MARKER_NAMES), ["x", "y", "z"]].to_numpy()
            for step, group in truth.groupby("step")}


def frames_by_step(files):
    """(step, frame) in step order, frames of one step in camera order."""
    recording = Recording(files.recording)
    for step in recording.steps(list(load_rig(files.true_rig))):
        for frame in step.frames.values():
            yield step.index, frame


def depth_m(cam, points_world, pan, tilt):
    """Depths (n,) of points (n, 3) in the camera frame at the angles, metres."""
    R, t = cam.stage.cam_from_world(pan, tilt)
    return (points_world @ R.T + t)[:, 2]


def isolated(uv, min_gap_px):
    """Which image points (n, 2) lie at least ``min_gap_px`` from every other."""
    gaps = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + np.eye(len(uv)) * 1e9
    return np.min(np.nan_to_num(gaps, nan=1e9), axis=1) >= min_gap_px


def patch_around(image, u, v, r):
    """The (2r + 1)^2 patch about the pixel nearest (u, v), the median of its border, that pixel."""
    u0, v0 = int(round(u)), int(round(v))
    patch = image[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1].astype(float)
    ring = np.concatenate([patch[0], patch[-1], patch[1:-1, 0], patch[1:-1, -1]])
    return patch, float(np.median(ring)), (u0, v0)


def without(name):
    """Every departure of real hardware but ``name``."""
    return dataclasses.replace(sim.Realism(), **{name: False})
