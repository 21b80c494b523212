"""The paper's calibration method (algebraic DLT cost over the stage axes).

Observations come straight from the simulator's true rig (no images): each
control point projected at each pose of a calibration grid, kept where it lies
in front of the camera and inside the image, plus 0.05 px of Gaussian noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocaptools.camera import Intrinsics
from mocaptools.errors import CalibrationError, ShapeError
from mocaptools.calibration.paper_method import decompose_projection, fit_paper
from mocaptools.simulation import calibration_grid

NOISE_PX = 0.05


def observations(cam, points_world, rng, n_poses=30, noise_px=NOISE_PX):
    """Matched observations of ``cam``: pan, tilt (n,), points (n, 3), uv (n, 2).

    Besides "in front and inside the image", points must lie inside the lens's
    field of view (ideal normalised radius < 1, 45 deg off axis): the simulated
    distortion polynomial folds back beyond that, so points far outside the view
    would otherwise land inside the image.
    """
    pan, tilt = calibration_grid(n_poses)
    uv = cam.project(points_world, pan, tilt)                           # (poses, points, 2)
    R, t = cam.stage.cam_from_world(pan, tilt)
    points_cam = np.einsum("pij,mj->pmi", R, points_world) + t[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.hypot(points_cam[..., 0], points_cam[..., 1]) / points_cam[..., 2]
    seen = np.isfinite(uv[..., 0]) & cam.in_image(uv) & (points_cam[..., 2] > 0) & (radius < 1.0)
    pose, point = np.nonzero(seen)
    uv_px = uv[pose, point] + rng.normal(0.0, noise_px, (len(pose), 2))
    return pan[pose], tilt[pose], points_world[point], uv_px


def without_distortion(cam):
    i = cam.intrinsics
    return cam.replace(intrinsics=Intrinsics(i.fx, i.fy, i.cx, i.cy, [0.0] * 5))


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def test_recovers_a_pinhole_rig_from_the_nominal_one(studio, rng):
    # achieved (seed 7, 6 cameras, ~160 observations each): rms ~0.07 px (the
    # noise floor, 0.05 px * sqrt 2), focal within 0.02 %, centre within 1 mm,
    # axis directions within 0.01 deg
    for true, nominal in zip(studio.true_rig, studio.nominal_rig):
        true = without_distortion(true)
        data = observations(true, studio.control_points_world, rng)
        fit = fit_paper(nominal, *data)
        fitted = fit.camera

        assert fit.iterations == 500
        assert fit.cost_end < fit.cost_start
        assert fit.rms_px < 0.5
        assert fit.rms_px < 2.5 * NOISE_PX
        got, want = fitted.intrinsics, true.intrinsics
        assert got.fx == pytest.approx(want.fx, rel=0.01)
        assert got.fy == pytest.approx(want.fy, rel=0.01)
        assert abs(got.cx - want.cx) < 1.0 and abs(got.cy - want.cy) < 1.0
        np.testing.assert_array_equal(got.dist, np.zeros(5))
        st, ts = fitted.stage, true.stage
        assert np.linalg.norm(st.t_world_cam_home - ts.t_world_cam_home) < 0.03
        R_error = Rotation.from_matrix(st.R_world_cam_home.T @ ts.R_world_cam_home)
        assert np.degrees(R_error.magnitude()) < 0.3
        assert np.linalg.det(st.R_world_cam_home) == pytest.approx(1.0)
        assert angle_deg(st.pan_axis.direction, ts.pan_axis.direction) < 0.3
        assert angle_deg(st.tilt_axis.direction, ts.tilt_axis.direction) < 0.3
        # the fit improved on the nominal camera by far
        assert angle_deg(nominal.stage.pan_axis.direction, ts.pan_axis.direction) > 2 * angle_deg(
            st.pan_axis.direction, ts.pan_axis.direction)
        # everything but the fitted parameters is the nominal camera's
        assert (fitted.id, fitted.pan_joint, fitted.width) == (nominal.id, nominal.pan_joint, nominal.width)


def test_lens_distortion_is_not_modelled(studio, rng):
    # achieved (seed 7): rms 1.4 to 3.8 px, against ~0.07 px without distortion
    for index in (0, 3):
        true, nominal = studio.true_rig.cameras[index], studio.nominal_rig.cameras[index]
        data = observations(true, studio.control_points_world, rng)
        fit = fit_paper(nominal, *data, iterations=200)
        assert np.isfinite(fit.rms_px)
        assert fit.cost_end < fit.cost_start
        assert fit.rms_px > 0.5            # clearly above a distortion-aware fit


def test_progress_and_zero_iterations(studio, rng):
    true, nominal = without_distortion(studio.true_rig.cameras[1]), studio.nominal_rig.cameras[1]
    data = observations(true, studio.control_points_world, rng)
    calls = []
    fit = fit_paper(nominal, *data, iterations=7, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(k, 7) for k in range(1, 8)]
    assert fit.iterations == 7

    fit = fit_paper(nominal, *data, iterations=0)
    assert fit.iterations == 0 and fit.cost_end == fit.cost_start
    np.testing.assert_allclose(fit.camera.stage.pan_axis.direction, nominal.stage.pan_axis.direction)
    np.testing.assert_allclose(fit.camera.stage.tilt_axis.point, nominal.stage.tilt_axis.point)


def test_rows_with_nan_are_dropped(studio, rng):
    true, nominal = without_distortion(studio.true_rig.cameras[2]), studio.nominal_rig.cameras[2]
    pan, tilt, points, uv = observations(true, studio.control_points_world, rng)
    clean = fit_paper(nominal, pan, tilt, points, uv, iterations=20)
    uv_nan = np.concatenate([uv, np.full((3, 2), np.nan)])
    dirty = fit_paper(nominal, np.append(pan, [0.1, 0.2, 0.3]), np.append(tilt, [0.0] * 3),
                      np.concatenate([points, points[:3]]), uv_nan, iterations=20)
    summary = [(f.cost_start, f.cost_end, f.iterations, f.rms_px, f.camera.intrinsics.fx) for f in (clean, dirty)]
    assert summary[1] == pytest.approx(summary[0])


def test_decompose_projection_round_trip(rng):
    K = np.array([[612.0, 0.0, 250.0], [0.0, 608.0, 270.0], [0.0, 0.0, 1.0]])
    R = Rotation.from_rotvec(rng.normal(0, 1.0, 3)).as_matrix()
    t = np.array([0.3, -1.2, 4.0])
    for scale in (1.0, -3.7, 0.01):
        K_got, R_got, t_got = decompose_projection(scale * K @ np.column_stack([R, t]))
        np.testing.assert_allclose(K_got, K, atol=1e-9)
        np.testing.assert_allclose(R_got, R, atol=1e-12)
        np.testing.assert_allclose(t_got, t, atol=1e-12)
    projection = decompose_projection(K @ np.column_stack([R, t]))
    np.testing.assert_allclose(projection.R_cam_world @ [0.0, 0.0, 1.0] + projection.t_cam_world, R[:, 2] + t,
                               atol=1e-12)
    with pytest.raises(ShapeError, match=r"shape \(3, 4\)"):
        decompose_projection(np.eye(3))
    with pytest.raises(CalibrationError, match="singular"):
        decompose_projection(np.zeros((3, 4)))


def test_too_few_observations(studio, rng):
    true, nominal = without_distortion(studio.true_rig.cameras[0]), studio.nominal_rig.cameras[0]
    pan, tilt, points, uv = observations(true, studio.control_points_world, rng)
    with pytest.raises(CalibrationError, match=r"'cam1'.*at least 6 observations, got 5"):
        fit_paper(nominal, pan[:5], tilt[:5], points[:5], uv[:5])
    uv_nan = uv[:7].copy()
    uv_nan[:2] = np.nan                          # 7 rows, 5 usable
    with pytest.raises(CalibrationError, match="got 5"):
        fit_paper(nominal, pan[:7], tilt[:7], points[:7], uv_nan)


@pytest.mark.parametrize("which, bad, pattern", [
    ("uv", lambda a: a[:, :1], r"`uv_px` to have shape \(10, 2\).*got \(10, 1\)"),
    ("points", lambda a: a[:9], r"`points_world` to have shape \(10, 3\).*got \(9, 3\)"),
    ("tilt", lambda a: a[:, None], r"`tilt_rad` to have shape \(10,\).*got \(10, 1\)"),
    ("pan", lambda a: a[None], r"`pan_rad` to have shape \(n,\), got \(1, 10\)"),
])
def test_mismatched_shapes(studio, rng, which, bad, pattern):
    true, nominal = studio.true_rig.cameras[0], studio.nominal_rig.cameras[0]
    pan, tilt, points, uv = (a[:10] for a in observations(true, studio.control_points_world, rng))
    args = {"pan": pan, "tilt": tilt, "points": points, "uv": uv}
    args[which] = bad(args[which])
    with pytest.raises(ShapeError, match=pattern):
        fit_paper(nominal, args["pan"], args["tilt"], args["points"], args["uv"])


def test_bad_iterations(studio, rng):
    true, nominal = studio.true_rig.cameras[0], studio.nominal_rig.cameras[0]
    data = observations(true, studio.control_points_world, rng)
    with pytest.raises(ValueError, match="non-negative integer"):
        fit_paper(nominal, *data, iterations=-1)
