"""refine_report: each camera's stored report and the printed table."""

import math

from mocaptools.refine.report import CameraRefinement, RefineResult
from mocaptools.rig import Rig

DETERMINED = {"offset": True, "pan_scale": True, "tilt_scale": False, "pan_axis": False, "tilt_axis": False,
              "pan_backlash": True, "tilt_backlash": False}


def _camera(name="cam1", **changes):
    values = dict(camera=name, offset_ns=2_345_678, input_offset_ns=1_000_000, offset_std_ns=41234.567,
                  joint_scale=(1.0012345678, 0.999), input_joint_scale=(1.0, 0.999),
                  joint_scale_std=[1.23456e-5, None], axis_correction_deg={"pan": 0.0, "tilt": 0.0},
                  axis_std_deg={"pan": None, "tilt": None}, rms_px_before=0.4123456, rms_px_after=0.0212345,
                  views=1234, rms_speed_deg_s=12.34567, determined=dict(DETERMINED),
                  warnings=[f"{name}: the tilt gain is not determined by the capture (std 0.001, limit 0.0002): "
                            f"kept at the input's"],
                  backlash_deg=[0.0123456, 0.0], backlash_std_deg=[0.00123456, math.nan])
    values.update(changes)
    return CameraRefinement(**values)


def test_report_rounds_and_leaves_out_what_is_not_finite():
    block = _camera().report("walk.mcap", ("the recording is damaged",))
    assert block["recording"] == "walk.mcap" and block["offset_ns"] == 2_345_678
    assert block["offset_std_ns"] == 41230.0 and block["joint_scale_std"] == [1.235e-5, None]
    assert block["joint_scale"] == [1.0012345678, 0.999]                         # the rig's values, not rounded
    assert block["rms_px_before"] == 0.41235 and block["rms_px_after"] == 0.021234
    assert block["backlash_deg"] == [0.01235, 0.0] and block["backlash_std_deg"] == [0.001235, None]
    assert block["axis_std_deg"] == {"pan": None, "tilt": None}
    assert block["warnings"][-1] == "the recording is damaged" and len(block["warnings"]) == 2
    assert block["determined"] == DETERMINED


def _result(cameras, warnings=()):
    return RefineResult(Rig(()), {cam.camera: cam for cam in cameras}, "walk.mcap", 500, 300, 4000, 12000, 5.0,
                        list(warnings))


def test_table_marks_kept_values_and_says_shared_warnings_once():
    table = _result([_camera("cam1"), _camera("cam2", determined={**DETERMINED, "offset": False})],
                    ["the recording is damaged"]).table()
    lines = table.splitlines()
    assert lines[0] == "walk.mcap: 300 of 500 time steps (5.00 s), 4000 markers, 12000 views"
    assert "axes deg pan" not in lines[1]                  # no axis asked for: no axis columns
    cam1, cam2 = lines[2], lines[3]
    assert cam1.split()[:6] == ["cam1", "1234", "0.4123", "0.0212", "+2.3457", "0.0412"]
    assert "+2.3457*" in cam2 and "+2.3457*" not in cam1
    assert "0.999000*" in cam1 and "12.35" in cam1          # the tilt gain kept; the pan backlash in mdeg
    assert lines[-2] == ("warning: cam1, cam2: the tilt gain is not determined by the capture (std 0.001, "
                         "limit 0.0002): kept at the input's")
    assert lines[-1] == "warning: the recording is damaged"


def test_table_shows_the_axes_when_asked():
    cam = _camera(axis_std_deg={"pan": 0.001, "tilt": 0.003}, axis_correction_deg={"pan": 0.0125, "tilt": 0.0})
    lines = _result([cam]).table().splitlines()
    assert lines[1].endswith("axes deg pan    tilt") and lines[2].endswith("0.0125* 0.0000*")
