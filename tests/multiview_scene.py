"""A scene for the tests of the multi-view modules (stepviews, pointsolver, matching, triangulation):
six true cameras of the simulated studio aimed at 30 markers, and the blobs they see."""

import numpy as np
import pytest


@pytest.fixture
def scene(studio, rng):
    """Six true cameras aimed at a subject, 30 markers in a 1 m box around it."""
    from mocaptools.simulation import aim

    centre = np.array([0.5, -0.3, 1.0])
    markers = centre + rng.uniform(-0.4, 0.4, (30, 3)) * [1, 1, 2]
    cams, pans, tilts = [], [], []
    for cam in studio.true_rig:
        pan, tilt = aim(cam, centre[None, :])
        cams.append(cam)
        pans.append(float(pan[0]))
        tilts.append(float(tilt[0]))
    return cams, pans, tilts, markers


def observe(cams, pans, tilts, markers, rng, noise_px=0.0, drop=None):
    """Each camera's blobs of the markers it sees (``drop[camera, marker]``: hidden), in any order."""
    uvs = []
    for i, (cam, pan, tilt) in enumerate(zip(cams, pans, tilts)):
        uv, seen = cam.sees(markers, pan, tilt)
        if drop is not None:
            seen &= ~drop[i]
        uv = uv[seen] + rng.normal(0, noise_px, (seen.sum(), 2))
        uvs.append(uv[rng.permutation(len(uv))])            # unlabeled: any order
    return uvs


def pair(points, markers):
    """Each point's distance to the nearest marker, and that marker."""
    D = np.linalg.norm(points.markers_world[:, None, :] - markers[None, :, :], axis=2)
    return D.min(axis=1), D.argmin(axis=1)


LONG_LENSES = {
    12: [-0.18, 0.09, 4e-4, -3e-4, -0.01, 0.05, 0.02, 0.003, 1.2e-3, -4e-4, -9e-4, 3e-4],
    14: [-0.18, 0.09, 4e-4, -3e-4, -0.01, 0.05, 0.02, 0.003, 1.2e-3, -4e-4, -9e-4, 3e-4, 0.004, -0.003],
}


def with_lens(cams, dist):
    """The cameras with the distortion coefficients ``dist``."""
    from mocaptools.camera import Intrinsics

    return [c.replace(intrinsics=Intrinsics(c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx, c.intrinsics.cy, dist))
            for c in cams]
