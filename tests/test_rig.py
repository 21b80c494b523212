import copy
import json
import math

import numpy as np
import pytest

from mocaptools.errors import RigError
from mocaptools.rig import Rig, load_rig

EXAMPLE = {
    "format": "mocaptools-rig",
    "version": 1,
    "cameras": [
        {
            "id": "cam1",
            "image_topic": "/cam1/image_raw",
            "width": 512, "height": 528,
            "intrinsics": {"fx": 430.0, "fy": 430.0, "cx": 255.5, "cy": 263.5, "dist": [0.0, 0.0, 0.0, 0.0, 0.0]},
            "R_world_cam_home": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            "t_world_cam_home": [0.0, 0.0, 2.8],
            "pan_axis": {"direction": [0, 0, 1], "point": [0.0, 0.0, 2.9]},
            "tilt_axis": {"direction": [1, 0, 0], "point": [0.0, 0.0, 2.85]},
            "pan_joint": "cam1_pan", "tilt_joint": "cam1_tilt",
        }
    ],
}


def _with(change):
    data = copy.deepcopy(EXAMPLE)
    change(data["cameras"][0])
    return data


def test_format_example_loads():
    rig = Rig.from_dict(EXAMPLE)
    cam = rig["cam1"]
    assert cam.width == 512 and cam.intrinsics.fx == 430.0
    assert cam.joint_scale == (1.0, 1.0) and cam.joint_time_offset_ns == 0
    R, t = cam.world_from_cam(0.0, 0.0)
    np.testing.assert_allclose(R, np.eye(3))
    np.testing.assert_allclose(t, [0, 0, 2.8])


def test_save_load_round_trip_keeps_everything(studio, tmp_path):
    rig = studio.true_rig
    data = rig.to_dict()
    data["cameras"][0]["rms_px"] = 0.04           # a calibrated rig's extra keys
    data["fitted_on"] = "calibration.mcap"
    path = tmp_path / "rig.json"
    Rig.from_dict(data).save(path)
    back = load_rig(path)
    assert back.to_dict() == json.loads(path.read_text())
    assert back["cam1"].extra["rms_px"] == 0.04 and back.extra["fitted_on"] == "calibration.mcap"
    for a, b in zip(rig, back):
        np.testing.assert_allclose(a.stage.R_world_cam_home, b.stage.R_world_cam_home, atol=1e-15)
        np.testing.assert_allclose(a.intrinsics.dist, b.intrinsics.dist)
        pts = np.array([[0.5, 0.2, 1.0], [-2.0, 1.0, 0.0]])
        np.testing.assert_allclose(a.project(pts, 0.3, -0.2), b.project(pts, 0.3, -0.2), atol=1e-12)


def test_directions_are_normalised_and_rotations_cleaned():
    rig = Rig.from_dict(_with(lambda c: c.update(
        pan_axis={"direction": [0, 0, 5], "point": [0, 0, 2.9]},
        R_world_cam_home=[[1, 0, 0], [0, 0.999999, 0], [0, 0, 1]])))
    np.testing.assert_allclose(rig["cam1"].stage.pan_axis.direction, [0, 0, 1])
    R = rig["cam1"].stage.R_world_cam_home
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)


def test_optional_keys_and_defaults():
    rig = Rig.from_dict(_with(lambda c: (c.pop("pan_joint"), c.pop("image_topic"),
                                         c.update(joint_scale=[1.01, 0.99], joint_time_offset_ns=-1500,
                                                  intrinsics={"fx": 1.0, "fy": 1.0, "cx": 0, "cy": 0,
                                                              "dist": [0.1, 0, 0, 0]}))))
    cam = rig["cam1"]
    assert cam.pan_joint == "cam1_pan" and cam.image_topic == "/cam1/image_raw"
    assert cam.joint_scale == (1.01, 0.99) and cam.joint_time_offset_ns == -1500
    assert cam.intrinsics.dist.tolist() == [0.1, 0, 0, 0, 0]


@pytest.mark.parametrize("change, match", [
    (lambda c: c["intrinsics"].pop("fx"), r"camera 'cam1': key 'intrinsics.fx': expected a positive number, got null"),
    (lambda c: c["intrinsics"].update(fy=-3), r"camera 'cam1': key 'intrinsics.fy': expected a positive number, got -3"),
    (lambda c: c["intrinsics"].update(dist=[0, 0]),
     r"key 'intrinsics.dist': expected a list of 4, 5, 8, 12 or 14 numbers, got \[0, 0\]"),
    (lambda c: c["intrinsics"].update(dist=[0.0] * 6), r"key 'intrinsics.dist': expected a list of 4, 5, 8, 12 or 14"),
    (lambda c: c["intrinsics"].update(dist=[0.0] * 13), r"key 'intrinsics.dist': expected a list of 4, 5, 8, 12 or 14"),
    (lambda c: c["intrinsics"].update(dist=[0.0] * 11 + [float("inf")]), r"key 'intrinsics.dist': expected finite"),
    (lambda c: c.update(joint_harmonics=[[1, 0.0, 0.0]]),
     r"key 'joint_harmonics': expected an object with optional lists 'pan' and 'tilt', got \[\[1"),
    (lambda c: c.update(joint_harmonics=None), r"key 'joint_harmonics': expected an object"),
    (lambda c: c.update(joint_harmonics={"pan": {"1": [0.0, 0.0]}}),
     r"key 'joint_harmonics.pan': expected a list of \[k, c_k, s_k\]"),
    (lambda c: c.update(joint_harmonics={"tilt": [[1, 0.0]]}),
     r"key 'joint_harmonics.tilt\[0\]': expected \[k, c_k, s_k\], got \[1, 0.0\]"),
    (lambda c: c.update(joint_harmonics={"pan": [[1, 0.0, 0.0], 2]}), r"key 'joint_harmonics.pan\[1\]': expected \[k"),
    (lambda c: c.update(joint_harmonics={"pan": [[0, 1e-4, 0.0]]}),
     r"key 'joint_harmonics.pan\[0\]': expected k a positive integer"),
    *[(lambda c, k=k: c.update(joint_harmonics={"pan": [[k, 1e-4, 0.0]]}),
       r"'joint_harmonics.pan\[0\]': expected k a positive integer") for k in (-2, 1.5, True, 2**60)],
    (lambda c: c.update(joint_harmonics={"tilt": [[1, float("nan"), 0.0]]}),
     r"key 'joint_harmonics.tilt\[0\]': expected c_k and s_k finite numbers"),
    (lambda c: c.update(joint_harmonics={"tilt": [[1, 0.0, "0.1"]]}),
     r"'joint_harmonics.tilt\[0\]': expected c_k and s_k finite"),
    (lambda c: c.update(R_world_cam_home=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), r"key 'R_world_cam_home': expected a rotation"),
    (lambda c: c.update(R_world_cam_home=[[1, 0], [0, 1]]), r"key 'R_world_cam_home'"),
    (lambda c: c.update(t_world_cam_home=[0, 0]), r"key 't_world_cam_home': expected a list of 3 numbers"),
    (lambda c: c.update(tilt_axis={"direction": [0, 0, 0], "point": [0, 0, 0]}), r"key 'tilt_axis.direction': expected a non-zero"),
    (lambda c: c.update(pan_axis=[0, 0, 1]), r"key 'pan_axis': expected an object"),
    (lambda c: c.update(width=0), r"key 'width': expected a positive integer, got 0"),
    (lambda c: c.update(id=""), r"camera #0: key 'id': expected a non-empty string"),
    (lambda c: c.update(joint_scale=[1.0]), r"key 'joint_scale'"),
    (lambda c: c.update(joint_time_offset_ns="5"), r"key 'joint_time_offset_ns': expected an integer"),
    (lambda c: c.update(tilt_joint="cam1_pan"), r"joint 'cam1_pan' is used twice"),
    (lambda c: c["t_world_cam_home"].__setitem__(0, float("nan")), r"key 't_world_cam_home'"),
])
def test_errors_name_camera_and_key(change, match):
    with pytest.raises(RigError, match=match):
        Rig.from_dict(_with(change), "nominal.json")


def test_top_level_errors(tmp_path):
    with pytest.raises(RigError, match="key 'format': expected 'mocaptools-rig'"):
        Rig.from_dict({**EXAMPLE, "format": "other"})
    with pytest.raises(RigError, match="key 'version': expected 1, got 2"):
        Rig.from_dict({**EXAMPLE, "version": 2})
    with pytest.raises(RigError, match="key 'cameras': expected a non-empty list"):
        Rig.from_dict({**EXAMPLE, "cameras": []})
    two = {**EXAMPLE, "cameras": [EXAMPLE["cameras"][0], EXAMPLE["cameras"][0]]}
    with pytest.raises(RigError, match="key 'id': 'cam1' is used twice"):
        Rig.from_dict(two)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(RigError, match="bad.json: not valid JSON"):
        load_rig(bad)
    with pytest.raises(RigError, match="missing.json: cannot read rig file"):
        load_rig(tmp_path / "missing.json")
    with pytest.raises(RigError, match="rig has no camera 'cam9'"):
        Rig.from_dict(EXAMPLE)["cam9"]


def test_project_and_rays_agree(studio, rng):
    cam = studio.true_rig["cam2"]
    pan, tilt = rng.uniform(-1.5, 1.5, 6), rng.uniform(-0.7, 0.7, 6)
    R, t = cam.world_from_cam(pan, tilt)
    depth = rng.uniform(2, 8, (6, 10, 1))
    dirs_cam = np.column_stack([rng.uniform(-0.3, 0.3, (60, 2)), np.ones(60)]).reshape(6, 10, 3)
    pts = t[:, None, :] + depth * np.einsum("nij,nmj->nmi", R, dirs_cam / np.linalg.norm(dirs_cam, axis=-1, keepdims=True))
    uv = cam.project(pts, pan, tilt)
    origin, rays = cam.rays_world(uv, pan, tilt)
    expected = (pts - origin[:, None, :]) / np.linalg.norm(pts - origin[:, None, :], axis=-1, keepdims=True)
    np.testing.assert_allclose(rays, expected, atol=1e-10)


def test_the_shipped_examples_load():
    from pathlib import Path

    from mocaptools.controlpoints import load_control_points

    data = Path(__file__).resolve().parents[1] / "data"
    assert load_rig(data / "example_rig.json").to_dict()["cameras"][0]["id"] == "cam1"
    assert load_rig(data / "example_rig.json")["cam1"].intrinsics.fx == EXAMPLE["cameras"][0]["intrinsics"]["fx"]
    assert len(load_control_points(data / "example_control_points.csv")) == 3


DISTS = {
    4: [-0.2, 0.08, 1e-4, -2e-4],
    5: [-0.2, 0.08, 1e-4, -2e-4, -0.011],
    8: [1.82, 0.93, 1.1e-4, -2.3e-4, 0.048, 2.07, 1.61, 0.26],
    12: [-0.2, 0.08, 1e-4, -2e-4, -0.011, 0.05, 0.02, 0.003, 1.2e-3, -4e-4, -9e-4, 3e-4],
    14: [-0.2, 0.08, 1e-4, -2e-4, -0.011, 0.05, 0.02, 0.003, 1.2e-3, -4e-4, -9e-4, 3e-4, 0.004, -0.003],
}
HARMONICS = {"pan": [[1, 2.5e-4, -1.25e-4], [2, 3e-5, 0.1 + 0.2], [180, -1e-6, 7e-7]], "tilt": [[1, -4e-4, 1e-4]]}


@pytest.mark.parametrize("n", sorted(DISTS))
def test_every_lens_form_round_trips_exactly(n, tmp_path):
    data = _with(lambda c: (c["intrinsics"].update(dist=DISTS[n]), c.update(joint_harmonics=HARMONICS)))
    rig = Rig.from_dict(data)
    saved = rig["cam1"].to_dict()
    assert saved["intrinsics"]["dist"] == DISTS[n] + ([0.0] if n == 4 else [])   # 4 given are saved as 5
    assert saved["joint_harmonics"] == HARMONICS
    path = tmp_path / "rig.json"
    rig.save(path)
    back = load_rig(path)
    assert back.to_dict() == rig.to_dict() == json.loads(path.read_text())
    assert back["cam1"].intrinsics.dist.tolist() == saved["intrinsics"]["dist"]
    assert back["cam1"].joint_harmonics == rig["cam1"].joint_harmonics
    pts = np.array([[0.5, 0.2, 1.0], [-0.3, 0.4, 1.5]])
    np.testing.assert_array_equal(back["cam1"].project(pts), rig["cam1"].project(pts))


def test_harmonics_default_to_none_and_are_saved_empty():
    cam = Rig.from_dict(EXAMPLE)["cam1"]
    assert cam.joint_harmonics == {"pan": (), "tilt": ()}
    assert cam.to_dict()["joint_harmonics"] == {"pan": [], "tilt": []}
    only_tilt = Rig.from_dict(_with(lambda c: c.update(joint_harmonics={"tilt": [[3.0, 1e-5, 0]], "roll": 1})))
    assert only_tilt["cam1"].joint_harmonics == {"pan": (), "tilt": ((3, 1e-5, 0.0),)}
    assert isinstance(only_tilt["cam1"].joint_harmonics["tilt"][0][0], int)


def test_joint_angles_are_gain_plus_harmonics():
    cam = Rig.from_dict(_with(lambda c: c.update(joint_scale=[1.002, -0.997], joint_harmonics=HARMONICS)))["cam1"]
    pan_r, tilt_r = 0.7, -1.3
    pan, tilt = cam.joint_angles(pan_r, tilt_r)
    expected_pan = (1.002 * 0.7 + 2.5e-4 * math.cos(0.7) - 1.25e-4 * math.sin(0.7)
                    + 3e-5 * math.cos(1.4) + 0.30000000000000004 * math.sin(1.4)
                    - 1e-6 * math.cos(126.0) + 7e-7 * math.sin(126.0))
    expected_tilt = -0.997 * -1.3 - 4e-4 * math.cos(-1.3) + 1e-4 * math.sin(-1.3)
    assert pan == pytest.approx(expected_pan, abs=1e-15)
    assert tilt == pytest.approx(expected_tilt, abs=1e-15)
    readings = np.linspace(-3, 3, 12).reshape(3, 4)               # vectorised, any shape
    pans, tilts = cam.joint_angles(readings, readings[0])
    assert pans.shape == (3, 4) and tilts.shape == (4,)
    assert pans[1, 2] == pytest.approx(cam.joint_angles(readings[1, 2], 0.0)[0], abs=1e-15)
    plain = Rig.from_dict(_with(lambda c: c.update(joint_scale=[1.01, 0.99])))["cam1"]
    np.testing.assert_array_equal(plain.joint_angles(readings, readings)[1], readings * 0.99)


def test_harmonics_given_in_code_are_normalised(studio):
    cam = studio.true_rig["cam1"].replace(joint_harmonics={"pan": [[1, 1e-4, 0]]})
    assert cam.joint_harmonics == {"pan": ((1, 1e-4, 0.0),), "tilt": ()}
    assert Rig.from_dict(Rig((cam,)).to_dict())["cam1"].joint_harmonics == cam.joint_harmonics
