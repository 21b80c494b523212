import json

import ezc3d
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from mocaptools.calibration import calibrate_recording
from mocaptools.cli import main
from mocaptools.errors import MocapError
from mocaptools.evaluation import score_markers
from mocaptools.reconstruction import reconstruct
from mocaptools.rig import load_rig


@pytest.fixture(scope="module")
def with_true_rig(capture_session, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "markers.csv"
    summary = reconstruct(capture_session.recording, load_rig(capture_session.true_rig), out, workers=2)
    return summary, pd.read_csv(out)


def test_accuracy_with_the_true_rig(with_true_rig, capture_session):
    summary, markers = with_true_rig
    assert list(markers.columns[:4]) == ["time_ns", "frame", "track", "x"]
    assert {"y", "z", "n_views", "residual_px", "filled", "static"} <= set(markers.columns)
    assert not markers["static"].any()
    score = score_markers(markers, pd.read_csv(capture_session.truth))
    assert score.rmse_mm <= 0.5
    assert score.recall >= 0.98
    assert score.ghost_fraction <= 0.005
    assert markers["n_views"].min() >= 3 and markers["residual_px"].max() <= 1.0
    assert summary.n_steps == capture_session.n_steps and summary.n_points == len(markers)


def test_tracks_follow_markers(with_true_rig, capture_session):
    _, markers = with_true_rig
    truth = pd.read_csv(capture_session.truth)
    # every track stays on one true marker
    names = []
    for _, row in markers.iterrows():
        true = truth[truth["step"] == row["frame"]]
        d = np.linalg.norm(true[["x", "y", "z"]].to_numpy() - row[["x", "y", "z"]].to_numpy(float), axis=1)
        names.append(true["marker"].to_numpy()[np.argmin(d)])
    markers = markers.assign(marker=names)
    purity = markers.groupby("track")["marker"].agg(lambda m: m.value_counts().iloc[0] / len(m))
    assert purity.min() == 1.0
    assert markers["track"].nunique() <= 1.3 * markers["marker"].nunique()


def test_calibrated_rig_reaches_a_millimetre(calibration_session, capture_session, tmp_path):
    fitted = calibrate_recording(calibration_session.recording, workers=2)
    out = tmp_path / "markers.csv"
    reconstruct(capture_session.recording, fitted.rig, out, workers=2)
    score = score_markers(pd.read_csv(out), pd.read_csv(capture_session.truth))
    assert score.rmse_mm <= 1.0 and score.recall >= 0.97 and score.ghost_fraction <= 0.005


def test_min_views_and_outputs_through_the_cli(capture_session, tmp_path):
    runner = CliRunner()
    for name in ("m.c3d", "m.trc"):
        result = runner.invoke(main, ["reconstruct", str(capture_session.recording), "--rig",
                                      str(capture_session.true_rig), "-o", str(tmp_path / name), "--min-views", "4"])
        assert result.exit_code == 0, result.output
    c3d = ezc3d.c3d(str(tmp_path / "m.c3d"))
    assert c3d["header"]["points"]["frame_rate"] == pytest.approx(100.0, rel=1e-3)
    assert c3d["data"]["points"].shape[2] == capture_session.n_steps
    trc = (tmp_path / "m.trc").read_text().splitlines()
    assert trc[0].startswith("PathFileType") and "Frame#" in trc[3]
    result = runner.invoke(main, ["reconstruct", str(capture_session.recording), "--rig",
                                  str(capture_session.true_rig), "-o", str(tmp_path / "m4.csv"), "--min-views", "4"])
    assert pd.read_csv(tmp_path / "m4.csv")["n_views"].min() >= 4


def test_truncated_capture_reconstructs_its_complete_part(capture_session, tmp_path):
    data = capture_session.recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    result = CliRunner().invoke(main, ["reconstruct", str(cut), "--rig", str(capture_session.true_rig),
                                       "-o", str(tmp_path / "m.csv")])
    assert result.exit_code == 0, result.output
    assert "warning: truncated after byte" in result.output
    markers = pd.read_csv(tmp_path / "m.csv")
    full = pd.read_csv(capture_session.truth)
    assert 0.2 * full["step"].nunique() < markers["frame"].nunique() < 0.8 * full["step"].nunique()
    score = score_markers(markers, full)
    assert score.rmse_mm <= 0.7 and score.ghost_fraction <= 0.005      # realistic blobs, true rig


def test_bad_input(capture_session, tmp_path):
    runner = CliRunner()
    rig = json.loads(capture_session.true_rig.read_text())
    rig["cameras"][0]["id"] = "camX"
    rig["cameras"][0]["image_topic"] = "/camX/image_raw"
    (tmp_path / "other.json").write_text(json.dumps(rig))
    result = runner.invoke(main, ["reconstruct", str(capture_session.recording), "--rig", str(tmp_path / "other.json"),
                                  "-o", str(tmp_path / "m.csv")])
    assert result.exit_code == 1 and "do not match" in result.output and "camX" in result.output
    assert not (tmp_path / "m.csv").exists()
    result = runner.invoke(main, ["reconstruct", str(capture_session.recording), "--rig",
                                  str(capture_session.true_rig), "-o", str(tmp_path / "m.xyz")])
    assert result.exit_code == 1 and "error: " in result.output and ".xyz" in result.output
    result = runner.invoke(main, ["reconstruct", str(capture_session.recording), "--rig",
                                  str(capture_session.true_rig), "-o", str(tmp_path / "m.csv"), "--min-views", "1"])
    assert result.exit_code == 2
    two = load_rig(capture_session.true_rig).select(["cam1", "cam2"])
    with pytest.raises(MocapError, match=r"the rig has 2 camera\(s\), fewer than min_views = 3"):
        reconstruct(capture_session.recording, two, tmp_path / "m.csv")
    assert not (tmp_path / "m.csv").exists()
    with pytest.raises(MocapError, match="min_views must be at least 2"):
        reconstruct(capture_session.recording, load_rig(capture_session.true_rig), tmp_path / "m.csv", min_views=1)


def test_the_output_does_not_depend_on_the_workers(capture_session, tmp_path):
    """Each chunk its own span and batches of 7 time steps: the workers' spans put
    together give the one-pass read's time steps, and the batches' seeded
    predictions the same points, whatever the number of workers."""
    rig = load_rig(capture_session.true_rig)
    for keep_static in (False, True):
        outputs = []
        for workers in (1, 2):
            out = tmp_path / f"w{workers}{'_static' * keep_static}.csv"
            summary = reconstruct(capture_session.recording, rig, out, workers=workers, batch_steps=7, span_bytes=1,
                                  keep_static=keep_static)
            assert summary.n_steps == capture_session.n_steps and summary.n_points > 0
            outputs.append(out.read_bytes())
        assert outputs[0] == outputs[1]
    # batches are matched apart but linked into one set of tracks across their boundaries
    markers = pd.read_csv(tmp_path / "w1.csv")
    score = score_markers(markers, pd.read_csv(capture_session.truth))
    assert score.rmse_mm <= 0.5 and score.recall >= 0.98 and score.ghost_fraction <= 0.005


def test_several_outputs_from_one_pass_equal_single_runs(capture_session, tmp_path):
    rig = load_rig(capture_session.true_rig)
    names = ("markers.csv", "markers.c3d", "markers.trc")
    (tmp_path / "one").mkdir()
    summary = reconstruct(capture_session.recording, rig, [tmp_path / "one" / n for n in names], up="y", workers=1)
    assert summary.output == ", ".join(str(tmp_path / "one" / n) for n in names)
    for name in names:
        (tmp_path / name).mkdir()
        single = reconstruct(capture_session.recording, rig, tmp_path / name / name, up="y", workers=1)
        assert (single.n_points, single.n_tracks, single.n_steps) == (summary.n_points, summary.n_tracks,
                                                                        summary.n_steps)
    assert sorted(p.name for p in (tmp_path / "one").iterdir()) == sorted(names)     # no temporary files left
    for name in names:                # byte for byte (the TRC names its file, the same here)
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / name / name).read_bytes(), name
    c3d = ezc3d.c3d(str(tmp_path / "one/markers.c3d"))["data"]["points"]
    markers = pd.read_csv(tmp_path / "one/markers.csv")
    assert np.isfinite(c3d[0]).sum() == len(markers) == summary.n_points > 0


def test_several_outputs_are_all_or_nothing(capture_session, tmp_path):
    rig = load_rig(capture_session.true_rig)
    (tmp_path / "m.csv").write_text("an earlier output\n")
    with pytest.raises(MocapError, match=r"m\.xyz.*\.xyz"):
        reconstruct(capture_session.recording, rig, [tmp_path / "m.csv", tmp_path / "m.c3d", tmp_path / "m.xyz"],
                    workers=1)
    assert (tmp_path / "m.csv").read_text() == "an earlier output\n"
    (tmp_path / "m.csv").unlink()
    with pytest.raises(MocapError, match="the same file more than once"):
        reconstruct(capture_session.recording, rig, [tmp_path / "m.csv", tmp_path / "m.trc", tmp_path / "m.csv"])
    with pytest.raises(MocapError, match="one or more paths"):
        reconstruct(capture_session.recording, rig, [])
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- the stream of point tables


def test_the_point_stream_is_what_reconstruct_writes(with_true_rig, capture_session):
    """The tables of `reconstruct_points`, to the micrometre, are the rows of markers.csv;
    `reconstruct` hands the same tables to `on_points` as it writes them."""
    from mocaptools.points import PointTable
    from mocaptools.recording import Recording
    from mocaptools.reconstruction import reconstruct_points

    summary, markers = with_true_rig
    rig = load_rig(capture_session.true_rig)
    recording = Recording(capture_session.recording)           # an open recording serves as well as a path
    with reconstruct_points(recording, rig, workers=2) as points:
        assert points.recording is recording and points.rate_hz == pytest.approx(100.0, rel=1e-3)
        tables = list(points)
        with pytest.raises(MocapError, match="read once"):
            list(points)
    assert tables and all(isinstance(t, PointTable) for t in tables)
    assert (points.n_steps, points.n_frames, points.n_points, points.n_tracks, points.n_static) == \
        (summary.n_steps, summary.n_frames, summary.n_points, summary.n_tracks, summary.n_static)
    assert points.duration_s == summary.duration_s
    rows = pd.concat([t.to_micrometres().to_frame() for t in tables], ignore_index=True)
    for column in ("time_ns", "frame", "track", "x", "y", "z", "n_views", "filled", "static"):
        np.testing.assert_array_equal(rows[column].to_numpy(), markers[column].to_numpy(), err_msg=column)
    np.testing.assert_allclose(rows["residual_px"], markers["residual_px"], rtol=0, atol=5e-7)
    frames = np.concatenate([t.frame for t in tables])
    assert (np.diff(frames) >= 0).all()
    assert {"residual_mm", "cameras"} <= set(rows.columns) and (rows["cameras"] > 0).all()


def test_on_points_sees_the_rows_written_and_an_error_in_it_leaves_no_output(capture_session, tmp_path):
    rig = load_rig(capture_session.true_rig)
    seen = []
    out = tmp_path / "m.csv"
    summary = reconstruct(capture_session.recording, rig, out, workers=1, on_points=seen.append)
    written = pd.read_csv(out)
    assert sum(len(t) for t in seen) == len(written) == summary.n_points
    np.testing.assert_array_equal(np.concatenate([t.to_micrometres().markers_world for t in seen]),
                                  written[["x", "y", "z"]].to_numpy())

    def fail(table):
        raise MocapError("stop here")

    with pytest.raises(MocapError, match="stop here"):
        reconstruct(capture_session.recording, rig, [tmp_path / "a.csv", tmp_path / "a.c3d"], workers=2,
                    on_points=fail)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.csv"]


def test_the_stream_checks_its_options(capture_session):
    from mocaptools.reconstruction import reconstruct_points

    rig = load_rig(capture_session.true_rig)
    with pytest.raises(MocapError, match="min_views must be at least 2"):
        reconstruct_points(capture_session.recording, rig, min_views=1)
    with pytest.raises(MocapError, match=r"the rig has 2 camera\(s\), fewer than min_views = 3"):
        reconstruct_points(capture_session.recording, rig.select(["cam1", "cam2"]))


def test_a_camera_its_calibration_left_nominal_is_warned_about(capture_session, tmp_path, caplog):
    from mocaptools.rig import Rig

    rig = load_rig(capture_session.true_rig)
    cameras = [cam.replace(extra={**cam.extra, "calibration": {"method": "wand", "calibrated": False}})
               if cam.id == "cam2" else cam for cam in rig]
    path = tmp_path / "rig.json"
    Rig(tuple(cameras), rig.extra).save(path)
    with caplog.at_level("WARNING", logger="mocaptools.reconstruction"):
        reconstruct(capture_session.recording, load_rig(path), tmp_path / "m.csv", workers=1)
    warned = [r.getMessage() for r in caplog.records if "NOT calibrated" in r.getMessage()]
    assert warned == ["the rig's cam2 is NOT calibrated (left as in the nominal rig by its calibration): its "
                      "rays are only as good as the design"]
    caplog.clear()
    with caplog.at_level("WARNING", logger="mocaptools.reconstruction"):
        reconstruct(capture_session.recording, rig, tmp_path / "n.csv", workers=1)
    assert not [r for r in caplog.records if "NOT calibrated" in r.getMessage()]
