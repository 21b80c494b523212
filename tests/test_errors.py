"""Library messages name parameters; the command line names its flags."""

import pickle

from mocaptools.errors import CalibrationError, MocapError, name_inputs


def test_message_names_the_parameter_and_the_caller_its_own_name():
    exc = CalibrationError("x.mcap: has no rig.json attachment; give the nominal rig with {rig_path}", ["rig_path"])
    assert str(exc) == "x.mcap: has no rig.json attachment; give the nominal rig with `rig_path`"
    assert exc.naming({"rig_path": "--rig"}) == "x.mcap: has no rig.json attachment; give the nominal rig with --rig"


def test_only_listed_fields_are_replaced():
    exc = MocapError("{a}/{odd}.mcap: give {a}", ["a"])
    assert str(exc) == "`a`/{odd}.mcap: give `a`"
    assert exc.naming({}) == str(exc)
    assert MocapError("plain {text}").naming({"text": "--text"}) == "plain {text}"
    assert name_inputs("{a} or {b}", ["a", "b"], {"b": "--b"}) == "`a` or --b"


def test_errors_cross_processes_whole():
    exc = pickle.loads(pickle.dumps(CalibrationError("give {rig_path}", ["rig_path"])))
    assert type(exc) is CalibrationError
    assert exc.naming({"rig_path": "--rig"}) == "give --rig"


def test_an_error_said_of_a_file_keeps_its_type_and_its_fields():
    exc = CalibrationError("give the nominal rig with {rig_path}", ["rig_path"]).within("calibrate")
    assert type(exc) is CalibrationError
    assert str(exc) == "calibrate: give the nominal rig with `rig_path`"
    assert exc.naming({"rig_path": "--rig"}) == "calibrate: give the nominal rig with --rig"
    assert str(MocapError("2 points").within("walk.mcap")) == "walk.mcap: 2 points"


def test_an_error_renamed_for_a_caller_keeps_its_type_and_its_other_fields():
    exc = CalibrationError("give {rig_path} or {points_path}; {rig_path}s", ["rig_path", "points_path"])
    renamed = exc.renamed("rig_path", "nominal_rig")
    assert type(renamed) is CalibrationError and renamed.inputs == ("nominal_rig", "points_path")
    assert renamed.naming({"nominal_rig": "--nominal-rig", "points_path": "--points"}) == (
        "give --nominal-rig or --points; --nominal-rigs")
    assert exc.renamed("wand_path", "wand") is exc
