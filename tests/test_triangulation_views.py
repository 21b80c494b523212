import numpy as np
from multiview_scene import LONG_LENSES, observe, scene, with_lens  # noqa: F401 - scene is a fixture

from mocaptools.triangulation import views as sv
from mocaptools import triangulation as tri


def test_views_of_steps_equal_make_views(scene, rng):
    cams, pans, tilts, markers = scene
    steps, single = [], []
    for k in range(3):
        p = [pan + 0.01 * k for pan in pans]
        t = [tilt - 0.005 * k for tilt in tilts]
        uvs = observe(cams, p, t, markers + 0.01 * k, rng, noise_px=0.05)
        if k == 1:
            uvs[2] = uvs[2][:0]                                        # a camera that saw nothing
        steps.append([sv.CameraDetections(*frame) for frame in zip(cams, p, t, uvs)])
        single.append(sv.make_views(cams, p, t, uvs))
    for batched, alone in zip(sv.views_of_steps(steps), single):
        for name in ("R_cam_world", "t_cam_world", "centres_world", "ray_camera", "rays_world", "xy_ideal",
                     "uv_px", "focal_px"):
            np.testing.assert_allclose(getattr(batched, name), getattr(alone, name), rtol=0, atol=1e-12)


def test_step_views_built_by_hand_match_the_same(scene, rng):
    cams, pans, tilts, markers = scene
    views = sv.make_views(cams, pans, tilts, observe(cams, pans, tilts, markers, rng, noise_px=0.05))
    by_hand = sv.StepViews(list(views.cameras), views.R_cam_world.copy(), views.t_cam_world.copy(),
                            views.centres_world.copy(), views.ray_camera.astype(np.int32), views.rays_world.copy(),
                            views.xy_ideal.copy(), views.uv_px.copy())
    np.testing.assert_array_equal(by_hand.focal_px, [0.5 * (c.intrinsics.fx + c.intrinsics.fy) for c in cams])
    a, b = tri.match_and_triangulate(views), tri.match_and_triangulate(by_hand)
    assert len(a) == len(b) == 30
    np.testing.assert_array_equal(a.markers_world, b.markers_world)
    np.testing.assert_array_equal(a.n_views, b.n_views)
    assert all(np.array_equal(r, s) for r, s in zip(a.rays, b.rays))
    for rays, n in zip(a.rays, a.n_views):                            # one ray per camera of the point
        assert len(rays) == n == len(set(views.ray_camera[rays]))


def test_lens_table_holds_the_full_model(scene):
    cams = scene[0]
    table = sv.lens_table(cams)
    assert table.shape == (len(cams), 18)
    for row, cam in zip(table, cams):
        i = cam.intrinsics
        np.testing.assert_array_equal(row[:4], [i.fx, i.fy, i.cx, i.cy])
        np.testing.assert_array_equal(row[4:4 + len(i.dist)], i.dist)
        assert not row[4 + len(i.dist):].any()
    assert sv.lens_table(with_lens(cams, LONG_LENSES[12])).shape == (len(cams), 18)


def test_a_step_and_its_cameras_give_the_same_views_as_make_views(scene, rng):
    cams, pans, tilts, markers = scene
    uvs = observe(cams, pans, tilts, markers, rng, noise_px=0.05)
    records = [sv.CameraDetections(cam, pan, tilt, uv) for cam, pan, tilt, uv in zip(cams, pans, tilts, uvs)]
    step = sv.StepDetections(10**18, tuple(records))
    assert step.n_frames == len(cams)
    views = [sv.make_views(cams, pans, tilts, uvs)] + sv.views_of_steps([records, step])
    for name in ("R_cam_world", "t_cam_world", "centres_world", "ray_camera", "rays_world", "xy_ideal", "uv_px",
                 "lens"):
        for other in views[1:]:
            np.testing.assert_array_equal(getattr(other, name), getattr(views[0], name))
    assert [c.id for c in views[2].cameras] == [c.id for c in cams]


def test_views_hold_the_camera_poses(scene):
    cams, pans, tilts, _ = scene
    views = sv.make_views(cams, pans, tilts, [np.zeros((0, 2))] * len(cams))
    for c, (cam, pan, tilt) in enumerate(zip(cams, pans, tilts)):
        R_world_cam, t_world_cam = cam.world_from_cam(pan, tilt)
        np.testing.assert_allclose(views.R_cam_world[c], R_world_cam.T, atol=1e-15)
        np.testing.assert_allclose(views.centres_world[c], t_world_cam, atol=1e-15)
        np.testing.assert_allclose(views.R_cam_world[c] @ t_world_cam + views.t_cam_world[c], 0, atol=1e-12)
    assert views.lens.shape == (len(cams), sv.LENS_COLUMNS)


def test_rays_point_at_their_blobs_markers(scene, rng):
    cams, pans, tilts, markers = scene
    uvs = [cam.sees(markers[:1], p, t)[0] for cam, p, t in zip(cams, pans, tilts)]
    views = sv.make_views(cams, pans, tilts, uvs)
    towards = markers[0] - views.centres_world[views.ray_camera]
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(views.rays_world, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(views.rays_world, towards, atol=1e-9)
