import numpy as np
import pytest

from mocaptools import triangulation as tri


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


def _observe(cams, pans, tilts, markers, rng, noise_px=0.0, drop=None):
    uvs = []
    for i, (cam, pan, tilt) in enumerate(zip(cams, pans, tilts)):
        uv, seen = cam.sees(markers, pan, tilt)
        if drop is not None:
            seen &= ~drop[i]
        uv = uv[seen] + rng.normal(0, noise_px, (seen.sum(), 2))
        uvs.append(uv[rng.permutation(len(uv))])            # unlabeled: any order
    return uvs


def _pair(points, markers):
    D = np.linalg.norm(points.xyz[:, None, :] - markers[None, :, :], axis=2)
    return D.min(axis=1), D.argmin(axis=1)


def test_exact_rays_give_back_the_points(scene, rng):
    cams, pans, tilts, markers = scene
    views = tri.make_views(cams, pans, tilts, _observe(cams, pans, tilts, markers, rng))
    points = tri.match_and_triangulate(views, min_views=3)
    dist, which = _pair(points, markers)
    assert len(points) == 30 and len(set(which)) == 30
    assert dist.max() < 1e-7
    assert np.all(points.residual_px < 1e-5) and np.all(points.n_views >= 3)


def test_noise_spurious_blobs_and_missing_views(scene, rng):
    cams, pans, tilts, markers = scene
    drop = rng.random((len(cams), len(markers))) < 0.3               # each view missing with p = 0.3
    uvs = _observe(cams, pans, tilts, markers, rng, noise_px=0.05, drop=drop)
    uvs = [np.concatenate([uv, rng.uniform(0, 500, (5, 2))]) for uv in uvs]   # spurious blobs
    views = tri.make_views(cams, pans, tilts, uvs)
    points = tri.match_and_triangulate(views, min_views=3, gate_px=1.0)
    dist, which = _pair(points, markers)
    seen_by = (~drop).sum(axis=0)
    ghosts = dist > 0.01
    assert ghosts.sum() == 0
    assert len(set(which[~ghosts])) >= 0.97 * (seen_by >= 3).sum()
    assert np.sqrt(np.mean(dist ** 2)) < 0.002                        # 0.05 px noise at ~6 m


def test_min_views_is_respected(scene, rng):
    cams, pans, tilts, markers = scene
    uvs = _observe(cams[:3], pans[:3], tilts[:3], markers, rng)
    views = tri.make_views(cams[:3], pans[:3], tilts[:3], uvs)
    assert len(tri.match_and_triangulate(views, min_views=4)) == 0
    two = tri.make_views(cams[:2], pans[:2], tilts[:2], uvs[:2])
    assert len(tri.match_and_triangulate(two, min_views=3)) == 0
    pts = tri.match_and_triangulate(two, min_views=2)
    assert len(pts) > 10 and np.all(pts.n_views == 2)


def test_triangulate_is_least_squares_in_pixels(scene, rng):
    cams, pans, tilts, markers = scene
    uvs = [cam.sees(markers[:1], p, t)[0] for cam, p, t in zip(cams, pans, tilts)]
    views = tri.make_views(cams, pans, tilts, uvs)
    n = len(views.rays_world)
    xyz, residual = tri.triangulate(views, np.zeros(n, int), np.arange(n), 1)
    np.testing.assert_allclose(xyz[0], markers[0], atol=1e-9)
    assert residual.max() < 1e-6


def test_empty_step():
    assert len(tri.match_and_triangulate(tri.make_views([], [], [], []))) == 0
