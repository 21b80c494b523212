"""A small refine problem with known answers, built without a recording (for the tests of refine's stages).

Three cameras of a simulated studio's true rig see the same few markers at each of
a few time steps (every frame stamped at its step's stamp). Each frame's joint
states move linearly in time at a known rate around a random reading; the blobs
are the markers projected (with noise, if asked) at the readings ``offset_change_ms`` after the frame's
stamp, through the rig's joint model (its gains and harmonics) and a known
backlash: so the observations, read at the input rig's offset, are consistent
with ``theta_true``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocaptools.refine.matching import Views, ideal_blobs
from mocaptools.refine.model import N_PARAMS
from mocaptools.refine.observations import JOINT_WINDOW, Observations
from mocaptools.rig import Rig


@dataclass(frozen=True)
class Problem:
    rig: Rig
    obs: Observations
    views: Views                    # every marker's views, in the kernels' order
    points_world: np.ndarray        # (p, 3) the markers, one per point of views
    theta_true: np.ndarray          # (c, 9) the parameters the blobs were made with
    rate_rad_per_ms: np.ndarray     # (f, 2) each frame's joint rates


def make_problem(rig: Rig, *, n_steps: int = 8, n_points: int = 5, seed: int = 0,
                 offset_change_ms=(0.8, -0.6, 0.4), backlash_rad=(0.0, 0.0), noise_px: float = 0.0,
                 still: tuple = ()) -> Problem:
    """``still``: the cameras whose stages do not turn; ``noise_px``: the blobs' noise (standard
    deviation per axis)."""
    rng = np.random.default_rng(seed)
    cams = list(rig)
    n_cams = len(cams)
    theta = np.zeros((n_cams, N_PARAMS))
    theta[:, 0] = offset_change_ms[:n_cams]
    theta[:, 1:3] = [cam.joint_scale for cam in cams]
    theta[:, 7:9] = backlash_rad
    t_ms = np.linspace(-7.5, 7.5, JOINT_WINDOW)
    frame_camera, window_rad, rates, sides, uv, markers = [], [], [], [], [], []
    for s in range(n_steps):
        points = np.array([0.0, 0.0, 1.0]) + rng.uniform(-1.0, 1.0, (n_points, 3)) * [1.5, 1.5, 0.5]
        markers.append(points)
        for c, cam in enumerate(cams):
            r0 = rng.uniform(-0.1, 0.1, 2)
            rate = rng.uniform(-2e-3, 2e-3, 2) * (c not in still)
            side = rng.choice([-1, 1], 2)
            reading = r0 + rate * theta[c, 0]
            pan, tilt = cam.joint_angles(reading[0], reading[1])
            pan, tilt = pan + theta[c, 7] * side[0], tilt + theta[c, 8] * side[1]
            frame_camera.append(c)
            window_rad.append(r0[:, None] + rate[:, None] * t_ms[None, :])
            rates.append(rate)
            sides.append(side)
            uv.append(cam.project(points, pan, tilt) + rng.normal(0.0, noise_px, (n_points, 2)))
    n_frames = n_steps * n_cams
    stamps = np.arange(n_steps, dtype=np.int64) * 10_000_000
    obs = Observations(
        cameras=[cam.id for cam in cams], step_index=np.arange(n_steps, dtype=np.int64), step_stamp_ns=stamps,
        step_start=np.arange(0, n_frames + 1, n_cams, dtype=np.int64),
        frame_camera=np.array(frame_camera, dtype=np.int64), frame_stamp_ns=np.repeat(stamps, n_cams),
        window_ms=np.broadcast_to(t_ms, (n_frames, 2, JOINT_WINDOW)).copy(), window_rad=np.array(window_rad),
        side=np.array(sides, dtype=np.int8), blob_start=np.arange(0, n_frames * n_points + 1, n_points),
        uv_px=np.concatenate(uv), n_steps_read=n_steps, duration_s=float(stamps[-1]) / 1e9)
    # the views by point, then camera: point s * n_points + i is blob i of each of step s's frames
    point = np.repeat(np.arange(n_steps * n_points), n_cams)
    step = point // n_points
    camera = np.tile(np.arange(n_cams), n_steps * n_points)
    frame = step * n_cams + camera
    blob = frame * n_points + point % n_points
    ideal = ideal_blobs(rig, obs)
    views = Views(blob, frame, camera, point, ideal.xy_ideal[blob], ideal.lens_jacobian[blob],
                  np.zeros(len(blob)), np.arange(n_steps).repeat(n_points), np.zeros((n_steps * n_points, 3)))
    return Problem(rig, obs, views, np.concatenate(markers), theta, np.array(rates))
