"""The C3D and TRC outputs read by the tools their users have: OpenSim (TRC), py-c3d
(a reader that follows the C3D specification for the fourth word of a point), and
``mocap reconstruct`` end to end, with what the C3D word is made of checked against
the geometry of the rig."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from mocaptools.camera import project, unproject
from mocaptools.cli import main
from mocaptools.errors import MocapError
from mocaptools.markerfiles import open_points_writer
from mocaptools.reconstruction import match_steps, reconstruct
from mocaptools.triangulation import CameraDetections, StepDetections
from mocaptools.rig import load_rig

RATE_HZ = 100.0
PERIOD_NS = 10_000_000


def gappy_rows(rng, n_frames=30, tracks=(0, 1, 4)):
    """Tracked rows in which the last track is often missing (the rows OpenSim's
    tokenizer rejected when a missing cell was empty), some rows filled."""
    tracks = np.asarray(tracks)
    frame, track = np.meshgrid(np.arange(n_frames), tracks, indexing="ij")
    keep = rng.random(frame.shape) >= np.where(track == tracks[-1], 0.6, 0.1)
    frame, track = frame[keep], track[keep]
    n = frame.size
    filled = rng.random(n) < 0.1
    xyz = rng.uniform(-2.5, 2.5, (n, 3))
    return pd.DataFrame({"time_ns": 5 * 10**17 + frame * PERIOD_NS, "frame": frame, "track": track,
                         "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "filled": filled,
                         "residual_mm": np.where(filled, np.nan, rng.uniform(0.05, 4.0, n)),
                         "cameras": np.where(filled, 0, rng.integers(1, 128, n))})


def write(path, rows, **options):
    with open_points_writer(path, rate_hz=RATE_HZ, **options) as writer:
        writer.write(rows)


def dense(rows, n_frames, tracks, factor, up="z"):
    """(frames, tracks, 3) coordinates times ``factor`` in the file's axes, NaN where absent."""
    out = np.full((n_frames, len(tracks), 3), np.nan)
    xyz = rows[["x", "y", "z"]].to_numpy() * factor
    if up == "y":
        xyz = np.stack([xyz[:, 0], xyz[:, 2], -xyz[:, 1]], axis=-1)
    out[rows["frame"].to_numpy(), np.searchsorted(tracks, rows["track"].to_numpy())] = xyz
    return out


# ------------------------------------------------------------------ OpenSim
@pytest.fixture(scope="module")
def opensim():
    """OpenSim's Python package, its log kept out of the working folder (``opensim.log``)."""
    module = pytest.importorskip("opensim")
    module.Logger.removeFileSink()
    module.Logger.setLevelString("Warn")
    return module


def opensim_markers(opensim, path):
    """OpenSim's readings of a TRC file: ``TimeSeriesTableVec3`` (labels, times,
    values (frames, markers, 3), metadata) and ``MarkerData`` (values, units)."""
    table = opensim.TimeSeriesTableVec3(str(path))
    n, m = table.getNumRows(), table.getNumColumns()
    values = np.array([[list(table.getRowAtIndex(i)[j].to_numpy()) for j in range(m)] for i in range(n)])
    marker_data = opensim.MarkerData(str(path))
    legacy = np.array([[list(marker_data.getFrame(i).getMarker(j).to_numpy()) for j in range(m)]
                       for i in range(marker_data.getNumFrames())])
    return {"labels": list(table.getColumnLabels()), "times": np.array(table.getIndependentColumn()),
            "values": values, "units": table.getTableMetaDataAsString("Units"),
            "rate": float(table.getTableMetaDataAsString("DataRate")),
            "marker_data": legacy, "marker_data_units": marker_data.getUnits().getAbbreviation()}


@pytest.mark.parametrize("units, factor, up", [("m", 1.0, "z"), ("mm", 1000.0, "z"), ("m", 1.0, "y")])
def test_opensim_reads_the_trc(opensim, tmp_path, rng, units, factor, up):
    tracks = np.array([0, 1, 4])
    rows = gappy_rows(rng, tracks=tracks)
    assert (~rows.groupby("frame")["track"].max().eq(4)).sum() >= 5   # rows whose last marker is missing
    path = tmp_path / "markers.trc"
    write(path, rows, units=units, up=up)
    expected = dense(rows, 30, tracks, factor, up)
    adapter_table = opensim.TRCFileAdapter().read(str(path))["markers"]
    assert (adapter_table.getNumRows(), adapter_table.getNumColumns()) == (30, 3)
    got = opensim_markers(opensim, path)
    assert got["labels"] == ["T0000", "T0001", "T0004"]
    assert got["units"] == units and got["marker_data_units"] == units and got["rate"] == RATE_HZ
    np.testing.assert_allclose(got["times"], np.arange(30) * 0.01, atol=1e-9)
    for values in (got["values"], got["marker_data"]):
        np.testing.assert_array_equal(np.isnan(values), np.isnan(expected))
        np.testing.assert_allclose(values, expected, rtol=0, atol=5.1e-7 * factor)


# -------------------------------------------------------------------- py-c3d
def read_py_c3d(path):
    """py-c3d's frames: (points (frames, n, 5), labels, scale)."""
    c3d = pytest.importorskip("c3d")
    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")    # "no analog data found"
        reader = c3d.Reader(handle)
        frames = np.stack([points for _, points, _ in reader.read_frames(copy=True)])
        return frames, [label.strip() for label in reader.point_labels], float(reader.point_scale)


@pytest.mark.parametrize("up", ["z", "y"])
def test_py_c3d_reads_residuals_and_cameras(tmp_path, rng, up):
    tracks = np.array([0, 1, 4])
    rows = gappy_rows(rng, tracks=tracks)
    path = tmp_path / "markers.c3d"
    write(path, rows, up=up)
    frames, labels, scale = read_py_c3d(path)
    assert labels == ["T0000", "T0001", "T0004"] and scale < 0
    expected = dense(rows, 30, tracks, 1000.0, up)
    absent = np.isnan(expected[..., 0])
    fi, ti = rows["frame"].to_numpy(), np.searchsorted(tracks, rows["track"].to_numpy())
    filled = np.zeros_like(absent)
    filled[fi, ti] = rows["filled"].to_numpy()
    measured = ~absent & ~filled
    residual, cameras = frames[..., 3], frames[..., 4]
    assert (residual[absent] == -1).all()
    assert (residual[filled] == 0).all() and (cameras[filled] == 0).all()
    truth_mm = np.full(absent.shape, np.nan)
    truth_mm[fi, ti] = rows["residual_mm"].to_numpy()
    truth_cameras = np.zeros(absent.shape)
    truth_cameras[fi, ti] = rows["cameras"].to_numpy()
    step_mm = abs(scale)
    assert np.abs(residual[measured] - truth_mm[measured]).max() <= 0.5 * step_mm + 1e-6
    np.testing.assert_array_equal(cameras[measured], truth_cameras[measured])
    np.testing.assert_allclose(frames[..., :3][~absent], expected[~absent], rtol=1e-6, atol=1e-3)


# ---------------------------------------------------- what the word is made of
def test_match_steps_gives_each_point_its_ray_distance_and_cameras(studio, rng):
    """``residual_mm`` is the RMS distance of a point's rays from it, ``cameras`` the
    rig's cameras whose rays it used; checked against rays made here from the rig."""
    rig = studio.true_rig
    cameras = list(rig)
    centre = np.array([0.0, 0.0, 1.0])
    markers_world = centre + rng.uniform(-0.6, 0.6, (12, 3))
    entries, seen = [], np.zeros((len(cameras), len(markers_world)), bool)
    uv_of = {}
    for c, cam in enumerate(cameras):
        R_world_cam, t_world_cam = cam.world_from_cam(0.0, 0.0)
        uv_px = project((markers_world - t_world_cam) @ R_world_cam, cam.intrinsics)
        inside = np.isfinite(uv_px).all(axis=1) & (uv_px[:, 0] > 2) & (uv_px[:, 0] < cam.width - 3) \
            & (uv_px[:, 1] > 2) & (uv_px[:, 1] < cam.height - 3)
        seen[c] = inside
        uv_px = uv_px + rng.normal(0.0, 0.05, uv_px.shape)       # a little detection noise
        uv_of[cam.id] = uv_px
        if c in (1, 4):
            entries.append(CameraDetections(cam, 0.0, 0.0, uv_px[inside]))
        else:    # frames may come in any camera order
            entries.insert(0, CameraDetections(cam, 0.0, 0.0, uv_px[inside]))
    assert (seen.sum(axis=0) >= 3).all()
    piece = match_steps([StepDetections(10**18, tuple(entries))], rig, min_views=3, gate_px=1.5)
    assert len(piece.markers_world) == len(markers_world)
    for xyz, n_views, residual_mm, mask in zip(piece.markers_world, piece.n_views, piece.residual_mm,
                                               piece.cameras):
        m = int(np.argmin(np.linalg.norm(markers_world - xyz, axis=1)))
        assert np.linalg.norm(markers_world[m] - xyz) < 2e-3
        used = [c for c in range(len(cameras)) if mask >> c & 1]
        assert len(used) == n_views and set(used) <= set(np.flatnonzero(seen[:, m]))
        distances = []
        for c in used:
            R_world_cam, t_world_cam = cameras[c].world_from_cam(0.0, 0.0)
            ray_world = R_world_cam @ unproject(uv_of[cameras[c].id][m], cameras[c].intrinsics)
            offset = xyz - t_world_cam
            distances.append(np.linalg.norm(offset - (offset @ ray_world) * ray_world))
        assert residual_mm == pytest.approx(1000.0 * np.sqrt(np.mean(np.square(distances))), rel=1e-9)
        assert 0 < residual_mm < 1.0


# ------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def outputs(capture_session, tmp_path_factory):
    """``mocap reconstruct`` of one capture to CSV (world frame) and to C3D and TRC, Y up."""
    folder = tmp_path_factory.mktemp("readers")
    runner = CliRunner()
    for name, extra in (("m.csv", []), ("m.c3d", ["--up", "y"]), ("m.trc", ["--up", "y"]),
                        ("z.c3d", [])):
        result = runner.invoke(main, ["reconstruct", str(capture_session.recording), "--rig",
                                      str(capture_session.true_rig), "-o", str(folder / name),
                                      "--fill-gaps", "5", "--workers", "1", *extra])
        assert result.exit_code == 0, result.output
    return folder, pd.read_csv(folder / "m.csv")


def test_reconstruct_c3d_y_up_with_residuals_and_cameras(outputs, capture_session):
    folder, markers = outputs
    frames, labels, scale = read_py_c3d(folder / "m.c3d")
    point = np.array([labels.index(f"T{t:04d}") for t in markers["track"]])
    got = frames[markers["frame"].to_numpy(), point]
    mapped_mm = 1000.0 * np.stack([markers["x"], markers["z"], -markers["y"]], axis=-1)
    np.testing.assert_allclose(got[:, :3], mapped_mm, rtol=0, atol=1e-3)   # the CSV's 6 decimals
    measured = ~markers["filled"].to_numpy()
    assert measured.all() or (got[~measured, 3] == 0).all()
    # every camera of this rig (six) has its bit: as many bits as views
    bits = np.array([bin(int(c)).count("1") for c in got[:, 4]])
    np.testing.assert_array_equal(bits[measured], markers["n_views"].to_numpy()[measured])
    assert (got[measured, 4] < 1 << len(load_rig(capture_session.true_rig))).all()
    # residuals in mm: a fraction of a millimetre at this accuracy, larger with the pixel residual
    residual_mm = got[measured, 3]
    assert (residual_mm >= abs(scale)).all() and np.median(residual_mm) < 1.0
    assert np.corrcoef(residual_mm, markers["residual_px"].to_numpy()[measured])[0, 1] > 0.5


def test_reconstruct_trc_y_up_read_by_opensim(opensim, outputs):
    folder, markers = outputs
    read = opensim_markers(opensim, folder / "m.trc")
    labels, got = read["labels"], read["values"]
    assert read["units"] == "m"
    expected = np.full(got.shape, np.nan)
    point = np.array([labels.index(f"T{t:04d}") for t in markers["track"]])
    expected[markers["frame"].to_numpy(), point] = np.stack([markers["x"], markers["z"], -markers["y"]], axis=-1)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1.1e-6)


def test_reconstruct_up_z_is_the_world_frame(outputs):
    folder, markers = outputs
    frames, labels, _ = read_py_c3d(folder / "z.c3d")
    point = np.array([labels.index(f"T{t:04d}") for t in markers["track"]])
    got = frames[markers["frame"].to_numpy(), point, :3]
    np.testing.assert_allclose(got, 1000.0 * markers[["x", "y", "z"]].to_numpy(), rtol=0, atol=1e-3)


def test_bad_up_axis_at_the_cli_and_in_the_library(capture_session, tmp_path):
    result = CliRunner().invoke(main, ["reconstruct", str(capture_session.recording), "--rig",
                                       str(capture_session.true_rig), "-o", str(tmp_path / "m.trc"),
                                       "--up", "x"])
    assert result.exit_code == 2 and "--up" in result.output
    with pytest.raises(MocapError, match="up axis `up` to be 'z'"):
        reconstruct(capture_session.recording, load_rig(capture_session.true_rig), tmp_path / "m.trc", up="Y")
    assert list(tmp_path.iterdir()) == []
