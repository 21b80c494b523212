"""What a calibration reports (mocaptools.calibration.report): honest standard deviations, the
warnings, the report in the rig file and the printed table."""

import math

import numpy as np
import pytest
from calibration_data import synthetic_blobs
from calibration_data import synthetic_studio as make_synthetic_studio

from mocaptools.calibration.model import JointReadings
from mocaptools.calibration.report import CalibrationResult, CameraFit, fit_warnings, reprojection_rms
from mocaptools.calibration.camerafit import fit_camera
from mocaptools.rig import Rig


@pytest.fixture(scope="module")
def synthetic_studio():
    return make_synthetic_studio()


def test_standard_deviations_match_the_scatter_of_the_errors(synthetic_studio):
    # the covariance is honest: where the model is the true one, the true errors are within a few
    # standard deviations, over several noise draws
    studio, points = synthetic_studio
    true, nominal = studio.true_rig["cam1"], studio.nominal_rig["cam1"]
    for seed in (1, 2):
        blobs = synthetic_blobs(true, points.points_world, n_poses=120, noise_px=0.05, seed=seed)
        fit = fit_camera(nominal, blobs, points, lens_terms=12, harmonics=False)
        cam, std = fit.camera, fit.std
        assert abs(cam.intrinsics.fx - true.intrinsics.fx) < 5 * std["fx"]
        assert abs(cam.intrinsics.cx - true.intrinsics.cx) < 5 * std["cx"]
        for i, (a, b) in enumerate(zip(cam.joint_scale, true.joint_scale)):
            assert abs(a - b) < 5 * std[("pan_scale", "tilt_scale")[i]]


def _fit(camera, **fields):
    values = dict(camera=camera, n_frames=60, n_observations=400, n_rejected=3, rms_px=0.041234, rms_mm=0.1234,
                  std={"fx": 0.123456, "projection_std_px": 0.0123}, warnings=[], residuals_px=np.zeros((400, 2)),
                  pan_rad=np.zeros(400), tilt_rad=np.zeros(400))
    values.update(fields)
    return CameraFit(**values)


def test_report_and_table(synthetic_studio):
    studio, _ = synthetic_studio
    cam = studio.true_rig["cam1"]
    model = {"lens_terms": 8, "joint_harmonics": False, "joint_scale": True, "time_offset": "fitted",
             "criterion": "BIC", "delta_bic": {"5 terms": 12.3, "8 terms": 0.0, "12 terms": 4.0}}
    fit = _fit(cam, n_moving=2, model=model, warnings=["cam1: something"])
    report = fit.report()
    assert report == {"method": "ours", "rms_px": 0.04123, "rms_mm": 0.1234, "observations": 400, "rejected": 3,
                      "left_out_moving": 2, "frames": 60, "std": {"fx": 0.1235, "projection_std_px": 0.0123},
                      "warnings": ["cam1: something"], "model": model}
    assert "model" not in _fit(cam).report()
    lines = CalibrationResult(Rig((cam,)), {"cam1": fit}).table().splitlines()
    assert lines[0].split()[:3] == ["camera", "rms", "px"]
    assert lines[1].split()[:8] == ["cam1", "0.0412", "0.123", "400", "3", "2", "60",
                                    str(len(cam.intrinsics.dist))]
    assert lines[1].split()[-2:] == ["nan", "0.0123"]               # no time offset fitted: no std
    assert lines[2] == "model: cam1: 8-term lens, the least BIC (others: 5 terms +12.3, 12 terms +4.0); " \
                       "time offset fitted"
    assert lines[3] == "warning: cam1: something"


def test_warnings_name_what_is_not_determined():
    readings = JointReadings.fixed(np.radians(np.linspace(-40, 40, 50)), np.radians(np.linspace(-5, 5, 50)))
    notes = fit_warnings("cam4", {"fx": 50.0, "pan_scale": 2e-3, "tilt_scale": 1e-4, "projection_std_px": 0.2},
                         readings)
    assert notes[0] == "cam4: pan_scale is not determined by the data (std 0.002, limit 0.001)"
    assert notes[1].startswith("cam4: the fitted projection is uncertain by 0.2 px")
    assert notes[2] == "cam4: the observations cover only 10.0 deg of tilt; the tilt axis needs a wider sweep " \
                       "(>= 20 deg)"
    assert len(notes) == 3                                          # fx: the projection speaks for it


def test_reprojection_rms_in_pixels_and_millimetres(synthetic_studio):
    studio, _ = synthetic_studio
    cam = studio.true_rig["cam2"]
    pan, tilt = np.zeros(2), np.zeros(2)
    R_world_cam, t_world_cam = cam.stage.world_from_cam(pan, tilt)
    points_world = t_world_cam + R_world_cam[:, :, 2] * np.array([[2.0], [4.0]])    # 2 m and 4 m ahead
    rms = reprojection_rms(cam, pan, tilt, points_world, np.array([[3.0, 4.0], [0.0, 0.0]]))
    assert rms.rms_px == pytest.approx(math.sqrt(25 / 2))
    assert rms.rms_mm == pytest.approx(math.sqrt((5 * 2.0 / cam.intrinsics.fx * 1000) ** 2 / 2))
